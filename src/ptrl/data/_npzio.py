"""npz files with a JSON header: the one on-disk container for datasets, queries and preferences.

The header is stored as a 0-d unicode array under `__header__`, so `np.load(..., allow_pickle=False)`
reads everything (no pickle, no code execution). It carries `format` and `schema_version`; a reader
checks both before touching the arrays, so a file from another tool or a future version fails with
a `SchemaError` instead of being misread.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ptrl.errors import DataError, SchemaError
from ptrl.io import json_default, atomic_path

HEADER_KEY = "__header__"


def write_npz(path: str | Path, header: dict[str, Any], arrays: dict[str, np.ndarray], *,
              compress: bool = True) -> Path:
    """Write `arrays` plus `header` to `path` atomically (temp file + rename)."""
    path = Path(path)
    payload = {HEADER_KEY: np.array(json.dumps(header, default=json_default))}
    for name, arr in arrays.items():
        if arr is None:
            continue
        if name == HEADER_KEY:
            raise ValueError(f"array name {HEADER_KEY!r} is reserved")
        payload[name] = np.asarray(arr)
    with atomic_path(path, suffix=".npz") as tmp:
        (np.savez_compressed if compress else np.savez)(tmp, **payload)
    return path


def read_npz(path: str | Path, fmt: str, supported_versions: tuple[int, ...]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a file written by `write_npz`; check that it is `fmt` at a supported schema version."""
    path = Path(path)
    if not path.is_file():
        raise DataError("file not found", file=path, expected=f"a {fmt} .npz file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise DataError(f"not a readable npz file ({exc})", file=path, expected=f"a {fmt} .npz file") from exc
    if HEADER_KEY not in arrays:
        raise SchemaError("no JSON header; not written by ptrl", file=path, field=HEADER_KEY,
                          expected=f"a {fmt} file (schema versions {list(supported_versions)})")
    try:
        header = json.loads(str(arrays.pop(HEADER_KEY)))
    except json.JSONDecodeError as exc:
        raise SchemaError(f"header is not valid JSON ({exc})", file=path, field=HEADER_KEY) from exc
    if header.get("format") != fmt:
        raise SchemaError("wrong file kind", file=path, field="format", found=header.get("format"), expected=fmt)
    version = header.get("schema_version")
    if version not in supported_versions:
        raise SchemaError("unsupported schema version", file=path, field="schema_version", found=version,
                          expected=f"one of {list(supported_versions)}")
    return header, arrays


def require(arrays: dict[str, np.ndarray], name: str, path: str | Path) -> np.ndarray:
    """Fetch a mandatory array, or say which one is missing."""
    if name not in arrays:
        raise DataError("missing array", file=path, field=name, expected=f"keys including {name!r}",
                        found=sorted(arrays))
    return arrays[name]

"""One strict reader for TOML configs and `--set key.path=value` overrides (pipeline, train-reward, pebble).

Values of `--set` use TOML's value syntax (`iql.steps=2000`, `seeds=[0, 1]`, `teacher.spec="oracle"`),
and a bare word is a string (`teacher.spec=oracle`). `build_dataclass` turns nested tables into
dataclasses strictly: an unknown key or a value of the wrong type is a ConfigError that names the file,
the dotted key and what was expected.
"""
from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ptrl.errors import ConfigError


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed file; a ConfigError naming it when it cannot be read or is not TOML."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read the config ({exc.strerror})", file=path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML ({exc})", file=path) from None


def parse_override(item: str) -> tuple[list[str], Any]:
    """'iql.steps=2000' → (['iql', 'steps'], 2000); a value that is not TOML is a bare string."""
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError("an override must look like key.path=value", field="--set", found=repr(item),
                          expected="e.g. iql.steps=2000")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word is a string: teacher.spec=oracle
    return key.strip().split("."), value


def apply_override(data: dict[str, Any], item: str, file: str | Path | None = None) -> None:
    """Set one `key.path=value` in nested dicts, creating tables on the way."""
    parts, value = parse_override(item)
    node = data
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError("cannot set a key below a value", file=file, field=".".join(parts),
                              found=type(node).__name__)
    node[parts[-1]] = value


def apply_overrides(data: dict[str, Any], items: Iterable[str], file: str | Path | None = None) -> dict[str, Any]:
    for item in items:
        apply_override(data, item, file)
    return data


def build_dataclass(cls: type, data: Any, prefix: str = "", file: str | Path | None = None,
                    skip: Iterable[str] = ()) -> Any:
    """`cls(**data)` with nested dataclasses built too; unknown keys and wrong types raise ConfigError.

    `prefix` is the dotted path of `data` in the file (for messages); fields named in `skip` cannot
    be set from a file (they are filled in by the loader, e.g. the folder paths resolve against).
    """
    where = prefix.rstrip(".") or "<top level>"
    if not isinstance(data, Mapping):
        raise ConfigError("expected a table", file=file, field=where, found=type(data).__name__,
                          expected=f"a table of {cls.__name__} keys")
    hints = typing.get_type_hints(cls)
    skip = set(skip)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError("unknown key", file=file, field=prefix + unknown[0], found=repr(unknown[0]),
                          expected=f"one of {sorted(fields)}")
    kwargs = {name: coerce(hints[name], value, prefix + name, file) for name, value in data.items()}
    return cls(**kwargs)


def coerce(tp: Any, value: Any, key: str, file: str | Path | None = None) -> Any:
    """`value` checked against the annotation `tp` (bool, int, float, str, list[...], dict, dataclass, X | None)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return coerce(inner[0], value, key, file)
        for member in inner:  # X | Y: the first member the value fits (int | list[int] takes 3 and [3])
            try:
                return coerce(member, value, key, file)
            except ConfigError:
                pass
        raise ConfigError("wrong type", file=file, field=key, found=repr(value),
                          expected=" or ".join(str(m).replace("typing.", "") if typing.get_origin(m) else m.__name__
                                               for m in inner))
    if dataclasses.is_dataclass(tp):
        return build_dataclass(tp, value, key + ".", file)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError("wrong type", file=file, field=key, found=repr(value), expected="a list")
        return [coerce(args[0], v, f"{key}[{i}]", file) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError("wrong type", file=file, field=key, found=repr(value), expected="a table")
        return dict(value)
    ok = {bool: lambda v: isinstance(v, bool),
          int: lambda v: isinstance(v, int) and not isinstance(v, bool),
          float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
          str: lambda v: isinstance(v, str)}.get(tp, lambda v: True)
    if not ok(value):
        raise ConfigError("wrong type", file=file, field=key, found=repr(value), expected=getattr(tp, "__name__", tp))
    return float(value) if tp is float else value

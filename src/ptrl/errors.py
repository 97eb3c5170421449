"""Errors ptrl raises on bad input.

Every message names where the problem is (file, field), what was found and what was expected, so a
user can fix the input without reading ptrl's source.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path


class PtrlError(Exception):
    """Base class of every error ptrl raises on bad input or bad configuration."""

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        field: str | None = None,
        found: object = None,
        expected: object = None,
    ) -> None:
        self.file = None if file is None else str(file)
        self.field = field
        self.found = found
        self.expected = expected
        parts = []
        if self.file is not None:
            parts.append(f"{self.file}")
        if field is not None:
            parts.append(f"field '{field}'")
        where = (": ".join(parts) + ": ") if parts else ""
        detail = ""
        if found is not None:
            detail += f"; found {found}"
        if expected is not None:
            detail += f"; expected {expected}"
        super().__init__(f"{where}{message}{detail}")


class DataError(PtrlError):
    """A dataset, query set or preference file is malformed or does not fit its dataset."""


class SchemaError(DataError):
    """A file on disk has an unknown or unsupported schema version or layout."""


class ConfigError(PtrlError):
    """A configuration value is out of range or inconsistent with the data."""


def reject_unknown_fields(cls: type, d: Mapping[str, object], what: str) -> None:
    """ConfigError naming the first key of `d` that is not a field of the dataclass `cls`
    (a typo in a config file must not be dropped silently)."""
    names = sorted(f.name for f in dataclasses.fields(cls))
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ConfigError(f"unknown {what}", field=unknown[0], found=unknown,
                          expected=f"fields of {cls.__name__}: {names}")


class CheckpointError(PtrlError):
    """A checkpoint is missing, incomplete, or was written by an incompatible model."""

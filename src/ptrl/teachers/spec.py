"""The teacher spec grammar: a short string such as "oracle:ties=equal" (`make_teacher` is in `registry`).

Grammar: `name[:key=value[,key=value...]]`. Values are parsed as int, float, bool or str. The
teacher's own `spec` property writes the canonical form back, which is what PreferenceSet records.
"""
from __future__ import annotations

from typing import Any

from ptrl.errors import ConfigError


def parse_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """'stochastic:beta=1,gamma=0.9' -> ('stochastic', {'beta': 1, 'gamma': 0.9})."""
    name, _, rest = spec.strip().partition(":")
    options: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError("teacher options are key=value pairs", field="teacher", found=repr(spec),
                              expected="name[:key=value,...], e.g. 'stochastic:beta=1.0'")
        options[key.strip()] = _parse_value(value.strip())
    return name.strip(), options


def format_options(name: str, options: dict[str, Any]) -> str:
    """Canonical spec: options in the given order, omitted when empty."""
    if not options:
        return name
    return name + ":" + ",".join(f"{k}={_format_value(v)}" for k, v in options.items())


def _parse_value(v: str) -> Any:
    low = v.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def _format_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)

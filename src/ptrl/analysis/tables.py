"""Results tables the way the paper reports them: mean ± standard deviation over seeds (Table 1).

The official `visualize.py` takes pandas' `std` (ddof = 1, the sample standard deviation) across
seeds of the last evaluation point; we do the same. With one seed the spread is undefined and the
table says so ("n/a") rather than printing a misleading ± 0.
"""
from __future__ import annotations

import csv
import dataclasses
import html
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ptrl.errors import ConfigError

#: Display names of the methods, in the paper's column order (Table 1: IQL with the task reward,
#: MR, NMR, PT).
METHOD_LABELS: dict[str, str] = {
    "task-reward": "IQL with task reward",
    "mr": "MR",
    "nmr": "NMR",
    "pt": "PT",
}


@dataclasses.dataclass(frozen=True)
class Summary:
    """One cell of the table: the values of one (row, column) group over seeds."""
    row: str
    column: str
    values: tuple[float, ...]
    missing: int = 0  # runs of this cell that failed (the table marks the cell)

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if self.values else math.nan

    @property
    def std(self) -> float:
        """Sample standard deviation (ddof = 1, as pandas and the official plots); NaN for n < 2."""
        return float(np.std(self.values, ddof=1)) if self.n >= 2 else math.nan

    def format(self, digits: int = 1) -> str:
        mark = f" ({self.missing} missing)" if self.missing else ""
        if not self.values:
            return "–" + mark
        if math.isnan(self.std):
            return f"{self.mean:.{digits}f} ± n/a{mark}"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}{mark}"


def summarize(
    records: Iterable[Mapping[str, Any]],
    value: str,
    row: str = "task",
    column: str = "method",
) -> list[Summary]:
    """Group `records` (one dict per run, e.g. {"task", "method", "seed", value}) into table cells.

    Order: rows and columns in first-seen order, except that known methods follow the paper's order.
    Records whose `value` is missing or None are left out (a run that has not finished yet).
    """
    groups: dict[tuple[str, str], list[float]] = {}
    for i, rec in enumerate(records):
        for key in (row, column):
            if key not in rec:
                raise ConfigError("a result record lacks a grouping key", field=key,
                                  found=f"record {i} with keys {sorted(rec)}", expected=f"a '{key}' entry")
        v = rec.get(value)
        if v is None:
            continue
        groups.setdefault((str(rec[row]), str(rec[column])), []).append(float(v))
    rows = _ordered([r for r, _ in groups])
    cols = _ordered([c for _, c in groups], preferred=list(METHOD_LABELS))
    return [Summary(r, c, tuple(groups[(r, c)])) for r in rows for c in cols if (r, c) in groups]


def _ordered(names: Sequence[str], preferred: Sequence[str] = ()) -> list[str]:
    seen = list(dict.fromkeys(names))
    first = [p for p in preferred if p in seen]
    return first + [n for n in seen if n not in first]


def to_markdown(summaries: Sequence[Summary], digits: int = 1, row_title: str = "task") -> str:
    """A wide table like the paper's Table 1: one row per task, one column per method."""
    rows = _ordered([s.row for s in summaries])
    cols = _ordered([s.column for s in summaries], preferred=list(METHOD_LABELS))
    cell = {(s.row, s.column): s for s in summaries}
    header = [row_title] + [METHOD_LABELS.get(c, c) for c in cols]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * len(cols)) + "|"]
    for r in rows:
        cells = [cell[(r, c)].format(digits) if (r, c) in cell else "–" for c in cols]
        lines.append("| " + " | ".join([r] + cells) + " |")
    seeds = sorted({s.n for s in summaries})
    lines.append("")
    lines.append(f"mean ± standard deviation (ddof = 1) over {'/'.join(map(str, seeds))} seed(s) per cell.")
    return "\n".join(lines) + "\n"


def to_csv(summaries: Sequence[Summary], value: str = "value") -> str:
    """Long format, one line per cell: row, column, n, mean, std and the per-seed values."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["task", "method", "n", f"{value}_mean", f"{value}_std", "values"])
    for s in summaries:
        w.writerow([s.row, s.column, s.n, _num(s.mean), _num(s.std), " ".join(_num(v) for v in s.values)])
    return buf.getvalue()


def to_html(summaries: Sequence[Summary], digits: int = 1, row_title: str = "task") -> str:
    """The same wide table as `to_markdown`, as an HTML <table> for the report."""
    rows = _ordered([s.row for s in summaries])
    cols = _ordered([s.column for s in summaries], preferred=list(METHOD_LABELS))
    cell = {(s.row, s.column): s for s in summaries}
    out = [f"<table class='results'><thead><tr><th>{html.escape(row_title)}</th>"]
    out += [f"<th>{html.escape(METHOD_LABELS.get(c, c))}</th>" for c in cols]
    out.append("</tr></thead><tbody>")
    for r in rows:
        out.append(f"<tr><td>{html.escape(r)}</td>")
        for c in cols:
            s = cell.get((r, c))
            text = s.format(digits) if s else "–"
            title = f" title='n = {s.n}: {', '.join(f'{v:.{digits}f}' for v in s.values)}'" if s else ""
            out.append(f"<td{title}>{html.escape(text)}</td>")
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _num(x: float) -> str:
    return "" if math.isnan(x) else f"{x:.6g}"

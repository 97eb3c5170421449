"""Per-evaluation metric records: JSONL and CSV always, TensorBoard when it is installed.

The trainer keeps the full history in its training state; on resume `MetricsLog.restart(history)`
rewrites both files from that history, so a killed run never leaves duplicated or orphaned rows.
"""
from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ptrl.io import json_default, write_text_atomic

#: CSV columns, in order (a record's other keys go to JSONL only).
CSV_COLUMNS = ("epoch", "step", "lr", "train_loss", "train_accuracy", "val_loss", "val_accuracy", "val_ece",
               "val_n", "steps_per_s", "wall_s", "best_epoch", "is_best")


class MetricsLog:
    """Appends one record per evaluation to metrics.jsonl / metrics.csv (and TensorBoard)."""

    def __init__(self, out_dir: str | Path, extra_sink: Callable[[dict[str, Any]], None] | None = None,
                 tensorboard: bool = True) -> None:
        self.out_dir = Path(out_dir)
        self.jsonl = self.out_dir / "metrics.jsonl"
        self.csv = self.out_dir / "metrics.csv"
        self.extra_sink = extra_sink
        self._tb_enabled = tensorboard
        self._tb: Any = None

    def restart(self, history: Sequence[dict[str, Any]]) -> None:
        """Rewrite both files to exactly `history` (empty for a fresh run)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.jsonl, "".join(_json_line(r) for r in history))
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(CSV_COLUMNS)
        for r in history:
            writer.writerow(_csv_row(r))
        write_text_atomic(self.csv, buf.getvalue())
        last_step = int(history[-1]["step"]) if history else 0
        self._open_tensorboard(purge_step=last_step + 1 if history else None)

    def log(self, record: dict[str, Any]) -> None:
        with open(self.jsonl, "a") as f:
            f.write(_json_line(record))
        with open(self.csv, "a", newline="") as f:
            csv.writer(f).writerow(_csv_row(record))
        if self._tb is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                    self._tb.add_scalar(f"reward/{key}", value, global_step=int(record["step"]))
            self._tb.flush()
        if self.extra_sink is not None:
            self.extra_sink(dict(record))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def _open_tensorboard(self, purge_step: int | None) -> None:
        if not self._tb_enabled or self._tb is not None:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is an optional extra (pip install 'ptrl[tensorboard]')
            return
        self._tb = SummaryWriter(log_dir=str(self.out_dir / "tensorboard"), purge_step=purge_step)


def _json_line(record: dict[str, Any]) -> str:
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()}
    return json.dumps(clean, default=json_default) + "\n"


def _csv_row(record: dict[str, Any]) -> list[Any]:
    row = []
    for c in CSV_COLUMNS:
        v = record.get(c)
        row.append("" if v is None else (f"{v:.6g}" if isinstance(v, float) else v))
    return row

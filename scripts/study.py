"""Normalisation study and Table 1 on this machine: one pipeline run per (task, normalisation).

    python scripts/study.py configs/table1-cpu.toml --out runs/table1-cpu \
        --normalize minmax,official,shifted [--set iql.steps=20000]

The config has a `[common]` table (any `ptrl pipeline` config) and one `[tasks.<name>]` table per
task with the keys that differ (task, dataset.path, teacher.spec, ...). Each (task, normalisation)
is an ordinary resumable pipeline run in OUT/<task>/<normalisation>/; runs after the first of a task
start from a copy of the first one's folder, so the queries, labels and reward models are shared and
only relabelling, IQL and evaluation run again (the stage keys show which). Run it again to resume.
Writes OUT/study.md: normalised score, episode length and reward statistics per cell, mean ± std
over seeds; the rows for the first normalisation are the Table 1 of docs/results.md.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tomllib
from pathlib import Path

import numpy as np

from ptrl.pipeline import config_from_dict, run_pipeline
from ptrl.pipeline import _apply_override  # noqa: PLC2701  (the pipeline's own --set grammar)


def merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def cell_rows(run_dir: Path) -> list[dict]:
    """One row per (method, seed): score, episode length, reward statistics, held-out accuracy."""
    rows = []
    for res in sorted(run_dir.glob("evaluate/*/seed*/done.json")):
        method, seed = res.parts[-3], res.parts[-2]
        info = json.loads(res.read_text())["info"]
        rel = json.loads((run_dir / f"relabel/{method}/{seed}/done.json").read_text())["info"]
        reward = run_dir / f"reward/{method}/{seed}/done.json"
        acc = json.loads(reward.read_text())["info"] if reward.exists() else {}
        rows.append({"method": method, "seed": seed, "score": info["normalized_mean"],
                     "length": info.get("length_mean"), "reward_mean": rel["mean"], "reward_min": rel["min"],
                     "acc": acc.get("heldout_accuracy"), "loss": acc.get("heldout_loss")})
    return rows


def pm(values: list[float], digits: int = 1) -> str:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    return "—" if v.size == 0 else f"{v.mean():.{digits}f} ± {v.std():.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--normalize", default="minmax,official,shifted")
    ap.add_argument("--tasks", default="", help="comma-separated subset of the config's tasks")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--table-only", action="store_true", help="only rewrite OUT/study.md from finished runs")
    args = ap.parse_args()
    raw = tomllib.loads(args.config.read_text())
    tasks = raw["tasks"] if not args.tasks else {t: raw["tasks"][t] for t in args.tasks.split(",")}
    norms = args.normalize.split(",")
    if not args.table_only:
        for norm in norms:  # every task at one normalisation before the next, so the first finishes first
            for name, over in tasks.items():
                data = merge(raw["common"], over)
                for item in args.overrides:
                    _apply_override(data, item, args.config)
                data.setdefault("relabel", {})["normalize"] = norm
                config = config_from_dict(data, file=args.config)
                config.base_dir = str(args.config.resolve().parent)
                config.validate(file=args.config)
                run_dir = args.out / name / norm
                first = args.out / name / norms[0]
                if norm != norms[0] and not run_dir.exists() and first.exists():
                    shutil.copytree(first, run_dir, ignore=shutil.ignore_patterns("report.html", "report_files"))
                print(f"== {name} / {norm} → {run_dir}", file=sys.stderr, flush=True)
                run_pipeline(config, run_dir)
    lines = ["| task | normalisation | method | score (mean ± std) | episode length | reward mean | reward min | seeds |",
             "|---|---|---|---|---|---|---|---|"]
    for name in tasks:
        for norm in norms:
            run_dir = args.out / name / norm
            if not run_dir.exists():
                continue
            rows = cell_rows(run_dir)
            for method in sorted({r["method"] for r in rows}):
                if method == "task-reward" and norm != norms[0]:
                    continue  # the same runs in every normalisation's folder
                rs = [r for r in rows if r["method"] == method]
                label = "task reward (IQL recipe)" if method == "task-reward" else norm
                lines.append(f"| {name} | {label} | {method} | {pm([r['score'] for r in rs])} | "
                             f"{pm([r['length'] for r in rs], 0)} | {pm([r['reward_mean'] for r in rs], 3)} | "
                             f"{pm([r['reward_min'] for r in rs], 3)} | {len(rs)} |")
    out = args.out / "study.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

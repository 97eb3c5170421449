"""The feedback-efficiency figure: one column per study folder of `feedback_efficiency.py`.

Top row: held-out preference accuracy against labels, per sampler (mean over seeds × members, band
± the std of the seeds' means). Bottom row, for folders that have IQL agents (iql.json): the
D4RL-normalised score against labels, with IQL on the task reward as a grey band.

    python benchmarks/feedback_figure.py /tmp/fe/hopper-hopper-human /tmp/fe/walker2d-walker2d-human \\
        --out docs/feedback-efficiency.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

COLOURS = {"uniform": "#7f7f7f", "disagreement": "#1f77b4", "entropy": "#2ca02c", "importance": "#d62728",
           "importance-cut": "#9467bd"}


def accuracy_curves(results: list[dict[str, Any]]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """sampler -> (labels, mean, std over seeds) of the held-out accuracy."""
    out = {}
    for s in dict.fromkeys(r["sampler"] for r in results):
        rows = [r for r in results if r["sampler"] == s]
        counts = sorted({int(n) for r in rows for n in r["curve"]})
        per_seed = np.array([[np.mean(r["curve"][str(n)] if str(n) in r["curve"] else r["curve"][n])
                              for n in counts] for r in rows])  # (seeds, counts)
        out[s] = (np.array(counts), per_seed.mean(0), per_seed.std(0))
    return out


def iql_curves(rows: list[dict[str, Any]], samplers: list[str]) -> dict[str, tuple[np.ndarray, ...]]:
    """sampler -> (labels, mean, std over seeds) of the normalised score; round 1 is every sampler's."""
    out = {}
    counts = sorted({r["labels"] for r in rows if r["who"] != "task-reward"})
    for s in samplers:
        cells = [[r["normalized"] for r in rows if r["labels"] == n and r["who"] in (s, "round1")] for n in counts]
        out[s] = (np.array(counts), np.array([np.mean(c) for c in cells]), np.array([np.std(c) for c in cells]))
    task = [r["normalized"] for r in rows if r["who"] == "task-reward"]
    out["task reward"] = (np.array(counts), np.full(len(counts), np.mean(task)), np.full(len(counts), np.std(task)))
    return out


def draw(ax: Any, curves: dict[str, tuple[np.ndarray, ...]], ylabel: str, title: str) -> None:
    for name, (x, mean, std) in curves.items():
        c = COLOURS.get(name, "#444444")
        style = {"ls": "--", "lw": 1.0} if name == "task reward" else {"marker": "o", "ms": 3, "lw": 1.5}
        ax.plot(x, mean, color=c, label=name, **style)
        ax.fill_between(x, mean - std, mean + std, color=c, alpha=0.15)
    ax.set_xscale("log")
    ax.minorticks_off()
    ax.set_xticks(list(next(iter(curves.values()))[0]))
    ax.set_xticklabels([str(int(v)) for v in next(iter(curves.values()))[0]])
    ax.set_xlabel("labels")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("studies", nargs="+", help="OUT folders of feedback_efficiency.py")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    folders = [Path(f) for f in args.studies]
    with_iql = any((f / "iql.json").exists() for f in folders)
    fig = Figure(figsize=(3.4 * len(folders), 5.6 if with_iql else 2.9), dpi=120, layout="constrained")
    axes = fig.subplots(2 if with_iql else 1, len(folders), squeeze=False)
    for j, folder in enumerate(folders):
        results = json.loads((folder / "results.json").read_text())
        name = folder.name.replace("-", " · ", 1)
        draw(axes[0, j], accuracy_curves(results), "held-out accuracy", name)
        if with_iql:
            path = folder / "iql.json"
            if path.exists():
                samplers = list(dict.fromkeys(r["sampler"] for r in results))
                draw(axes[1, j], iql_curves(json.loads(path.read_text()), samplers), "IQL, D4RL-normalised",
                     f"{name}: IQL")
            else:
                axes[1, j].set_axis_off()
    fig.savefig(args.out)
    print(args.out)


if __name__ == "__main__":
    main()

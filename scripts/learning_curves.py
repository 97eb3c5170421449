"""Held-out accuracy of reward models against the number of training queries (docs/results.md).

    python scripts/learning_curves.py --dataset ../shared/datasets/hopper-v5-sac-medium-replay.hdf5 \
        --teachers oracle,hopper-human --models pt,mr,nmr --sizes 100,300,1000,3000 --seeds 0,1,2 \
        --length 100 --preset cpu --out runs/curves-hopper --jobs 2

One pool of queries (the largest size) and one separate test set are sampled once and labelled by
each teacher; the cell (teacher, model, size, seed) trains on the first `size` queries of the pool in
a seed-specific order, with the preset's settings (a model may carry overrides: `pt@max_steps=600`
is PT at the cpu preset with 600 updates). Each cell is scored on the test set with tie-honest
metrics: accuracy on non-ties, the share of ties, and the preference loss on all labels (for scale:
predicting 0.5 everywhere gives log 2 = 0.693). Results append to OUT/cells.jsonl as cells finish,
so a killed run continues; OUT/curves.md and OUT/curves.png are rewritten at the end.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import shutil
import time
from pathlib import Path

import numpy as np


def parse_model(spec: str) -> tuple[str, dict]:
    """'pt@max_steps=600,lr_peak=3e-4' → ('pt', {'max_steps': 600, 'lr_peak': 0.0003})."""
    from ptrl.teachers.spec import parse_spec

    kind, _, rest = spec.partition("@")
    return kind, (parse_spec("x:" + rest)[1] if rest else {})


def run_cell(args: dict) -> dict:
    import torch

    torch.set_num_threads(1)
    from ptrl.analysis.segments import score_segments
    from ptrl.checkpoint import load_reward_model
    from ptrl.data import load_dataset
    from ptrl.data.preferences import PreferenceSet
    from ptrl.training import train_reward_model
    from ptrl.training.loss import preference_metrics
    from ptrl.training.presets import get_preset

    ds = load_dataset(args["dataset"])
    pool = PreferenceSet.load(args["pool"], dataset=ds)
    test = PreferenceSet.load(args["test"], dataset=ds)
    order = np.random.default_rng(1000 + args["seed"]).permutation(len(pool))
    prefs = pool.subset(np.sort(order[:args["size"]]))
    kind, train_over = parse_model(args["model"])
    preset = get_preset(kind, args["preset"])
    model = preset.build(ds.observation_dim, ds.action_dim, generator=torch.Generator().manual_seed(args["seed"]))
    config = preset.train.replace(progress=False, **train_over)
    work = Path(args["work"])
    t0 = time.perf_counter()
    result = train_reward_model(model, prefs, ds, config, work, seed=args["seed"])
    best = load_reward_model(result.best_checkpoint)
    s0 = score_segments(best, ds, test.starts_0, test.segment_length, clip_actions=config.clip_actions).score
    s1 = score_segments(best, ds, test.starts_1, test.segment_length, clip_actions=config.clip_actions).score
    m = preference_metrics(s0, s1, test.labels)
    shutil.rmtree(work, ignore_errors=True)
    return {**{k: args[k] for k in ("teacher", "model", "size", "seed")}, "accuracy": m["accuracy"],
            "tie_share": m["tie_share"], "loss": m["loss"], "loss_nontie": m["loss_nontie"],
            "steps": result.steps, "best_epoch": result.best_epoch, "seconds": round(time.perf_counter() - t0, 1)}


def summarise(out: Path, teachers: list[str], models: list[str], sizes: list[int]) -> str:
    cells = [json.loads(line) for line in (out / "cells.jsonl").read_text().splitlines() if line.strip()]
    lines = ["| teacher | model | " + " | ".join(f"{n} queries" for n in sizes) + " |",
             "|---|---|" + "---|" * len(sizes)]
    stats: dict = {}
    for t in teachers:
        for m in models:
            row = []
            for n in sizes:
                v = [c for c in cells if c["teacher"] == t and c["model"] == m and c["size"] == n]
                acc = np.array([c["accuracy"] for c in v])
                loss = np.array([c["loss"] for c in v])
                stats[(t, m, n)] = (acc, loss)
                row.append("—" if not v else f"{acc.mean():.3f} ± {acc.std():.3f} (loss {loss.mean():.3f}, n={len(v)})")
            lines.append(f"| {t} | {m} | " + " | ".join(row) + " |")
    ties = {t: np.mean([c["tie_share"] for c in cells if c["teacher"] == t]) for t in teachers
            if any(c["teacher"] == t for c in cells)}
    text = "\n".join(lines) + "\n\nTie share of the test labels: " + \
        ", ".join(f"{t} {v:.3f}" for t, v in ties.items()) + "\n"
    (out / "curves.md").write_text(text)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(teachers), figsize=(5 * len(teachers), 3.6), squeeze=False)
    for ax, t in zip(axes[0], teachers):
        for m in models:
            xs = [n for n in sizes if stats[(t, m, n)][0].size]
            if not xs:
                continue
            mu = [stats[(t, m, n)][0].mean() for n in xs]
            sd = [stats[(t, m, n)][0].std() for n in xs]
            ax.errorbar(xs, mu, yerr=sd, marker="o", capsize=3, label=m)
        ax.set_xscale("log")
        ax.set_xlabel("training queries")
        ax.set_ylabel("held-out accuracy (non-ties)")
        ax.set_title(f"teacher: {t}")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--teachers", default="oracle,hopper-human")
    ap.add_argument("--models", default="pt,mr,nmr")
    ap.add_argument("--sizes", default="100,300,1000,3000")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--test", type=int, default=1000, help="test queries (never trained on)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    from ptrl import make_teacher, sample_queries
    from ptrl.data import load_dataset

    teachers, models = args.teachers.split(","), args.models.split(",")
    sizes, seeds = [int(x) for x in args.sizes.split(",")], [int(x) for x in args.seeds.split(",")]
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(args.dataset)
    queries = sample_queries(ds, max(sizes) + args.test, segment_length=args.length, rng=np.random.default_rng(0))
    for t in teachers:  # pool and test labelled together, so a relative tie rule sees one set
        if not (out / f"{t}-pool.npz").exists():
            labelled = make_teacher(t).label(ds, queries, np.random.default_rng(0))
            labelled.subset(np.arange(args.test, len(queries))).save(out / f"{t}-pool.npz")
            labelled.subset(np.arange(args.test)).save(out / f"{t}-test.npz")
    done = set()
    if (out / "cells.jsonl").exists():
        for line in (out / "cells.jsonl").read_text().splitlines():
            c = json.loads(line)
            done.add((c["teacher"], c["model"], c["size"], c["seed"]))
    # largest sizes last, models interleaved: partial results cover every model
    todo = [{"teacher": t, "model": m, "size": n, "seed": s, "dataset": args.dataset, "preset": args.preset,
             "pool": str(out / f"{t}-pool.npz"), "test": str(out / f"{t}-test.npz"),
             "work": str(out / "work" / f"{t}-{m}-{n}-{s}")}
            for n in sizes for s in seeds for t in teachers for m in models if (t, m, n, s) not in done]
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with cf.ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_cell, job): job for job in todo}
        for fut in cf.as_completed(futures):
            cell = fut.result()
            with open(out / "cells.jsonl", "a") as f:
                f.write(json.dumps(cell) + "\n")
            print(json.dumps(cell), flush=True)
    print(summarise(out, teachers, models, sizes))


if __name__ == "__main__":
    main()

"""Feedback efficiency of the offline query samplers: held-out preference accuracy against labels.

Each (sampler, seed) is the pipeline's query rounds (`ptrl.pipeline.rounds`) on one dataset with a
scripted teacher (`--teacher`, the oracle by default): round 1 asks `--per-round` uniform queries, each later round `--per-round` more chosen
by the sampler from a uniform pool of 10 · per_round, scored by the previous round's PT ensemble
(`--members` models). Every round's models are scored on the same held-out queries, so one run gives
the whole curve; the last point is the models trained on every label. No IQL (reward models only).

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/feedback_efficiency.py --out /tmp/feedback \\
        --dataset $DATA/hopper-v5-sac-medium-replay.hdf5 --seeds 0 1 --workers 2

($DATA: the folder of the shipped datasets, as in the README; `--task walker2d --teacher walker2d-human`
for the other task and the human-like teacher.)

Stages are cached like any pipeline run, so a killed study resumes; the table goes to OUT/table.md.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

SAMPLERS = ("uniform", "disagreement", "entropy", "importance", "importance-cut")


def study_config(args: argparse.Namespace, sampler: str, seed: int) -> dict[str, Any]:
    train = {"max_steps": args.steps, "eval_every": 10, "progress": False}
    sizes = args.sizes or [args.per_round] * args.rounds
    per_round: int | list[int] = sizes[1:] if len(set(sizes)) > 1 else sizes[0]
    return {
        "name": f"feedback-{sampler}-seed{seed}", "task": args.task, "methods": ["pt"], "seeds": [0],
        "dataset": {"path": str(Path(args.dataset).resolve())},
        "queries": {"num_queries": sum(sizes), "segment_length": args.segment_length,
                    "heldout": args.heldout, "seed": seed, "sampler": sampler, "rounds": len(sizes),
                    "per_round": per_round, "members": args.members, "diversity": args.diversity},
        "teacher": {"spec": args.teacher, "seed": seed},
        "reward": {"preset": "cpu", "pt": {"model": {"embed_dim": args.embed_dim, "pref_attn_dim": args.embed_dim,
                                                     "max_timestep": max(1000, args.segment_length)},
                                           "train": train}},
        "device": "cpu",
    }


def one_run(args: argparse.Namespace, sampler: str, seed: int) -> dict[str, Any]:
    """The rounds, then the members trained on every label: accuracy per number of labels."""
    import torch

    from ptrl.pipeline import config_from_dict
    from ptrl.pipeline.cache import Stages
    from ptrl.pipeline.rounds import rounds_teacher_stage
    from ptrl.pipeline.stages import dataset_stage, queries_stage, reward_stage
    from ptrl.pipeline.tasks import dataset_loader

    torch.set_num_threads(1)
    config = config_from_dict(study_config(args, sampler, seed)).validate()
    run_dir = Path(args.out) / sampler / f"seed{seed}"
    stages = Stages(run_dir, log=lambda m: print(f"{sampler}/seed{seed} {m}", file=sys.stderr, flush=True))
    ref, _ = dataset_stage(config, stages)
    dataset = dataset_loader(ref)
    teacher = rounds_teacher_stage(config, stages, ref, queries_stage(config, stages, ref, dataset), dataset)
    final = [reward_stage(config, stages, "pt", m, teacher["key"], dataset) for m in config.member_seeds()]
    curve = {h["labelled"]: h["models"]["heldout_accuracy"] for h in teacher["info"]["rounds"] if "models" in h}
    curve[teacher["info"]["rounds"][-1]["labelled"]] = [d["info"]["heldout_accuracy"] for d in final]
    cpu = sum(json.loads(p.read_text()).get("cpu_seconds", 0.0) for p in run_dir.glob("**/done.json"))
    return {"sampler": sampler, "seed": seed, "curve": curve, "cpu_seconds": cpu}


def table(results: list[dict[str, Any]], samplers: list[str]) -> str:
    """Mean held-out accuracy over seeds × members, ± the std of the seeds' means, per label count."""
    counts = sorted({n for r in results for n in r["curve"]})
    lines = ["| sampler | " + " | ".join(f"{n} labels" for n in counts) + " |",
             "|---|" + "---|" * len(counts)]
    for s in samplers:
        rows = [r for r in results if r["sampler"] == s]
        cells = []
        for n in counts:
            per_seed = [float(np.mean(r["curve"][n])) for r in rows if n in r["curve"]]
            cells.append(f"{np.mean(per_seed):.3f} ± {np.std(per_seed):.3f}" if per_seed else "—")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--dataset", default=str(Path(__file__).resolve().parents[2] / "shared/datasets/"
                                            "hopper-v5-sac-medium-replay.hdf5"))
    p.add_argument("--task", default="hopper", help="ptrl task of the dataset (hopper, walker2d, ...)")
    p.add_argument("--teacher", default="oracle", help="teacher spec, e.g. oracle or walker2d-human")
    p.add_argument("--samplers", nargs="+", default=list(SAMPLERS), choices=SAMPLERS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--per-round", type=int, default=50)
    p.add_argument("--sizes", nargs="+", type=int, default=None,
                   help="each round's size instead of --rounds × --per-round, e.g. 50 50 100 300 (50/100/200/500 labels)")
    p.add_argument("--segment-length", type=int, default=50)
    p.add_argument("--heldout", type=int, default=300)
    p.add_argument("--members", type=int, default=3)
    p.add_argument("--diversity", type=int, default=0)
    p.add_argument("--steps", type=int, default=200, help="PT training updates per model")
    p.add_argument("--embed-dim", type=int, default=64)
    p.add_argument("--workers", type=int, default=1)
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    jobs = [(s, k) for k in args.seeds for s in args.samplers]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            results = list(pool.map(one_run, [args] * len(jobs), *zip(*jobs)))
    else:
        results = [one_run(args, s, k) for s, k in jobs]
    text = table(results, args.samplers)
    cpu = sum(r["cpu_seconds"] for r in results)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    (out / "table.md").write_text(text)
    print(text)
    print(f"{len(jobs)} runs, {cpu / 60:.1f} CPU minutes in stages", file=sys.stderr)


if __name__ == "__main__":
    main()

"""Feedback efficiency of the offline query samplers: held-out preference accuracy against labels.

Each (sampler, seed) is the pipeline's query rounds (`ptrl.pipeline.rounds`) on one dataset with a
scripted teacher (`--teacher`, the oracle by default): round 1 asks uniform queries, each later round
more chosen by the sampler from a uniform pool of 10 × the round's size, scored by the previous
round's PT ensemble (`--members` models). Round sizes: `--rounds` × `--per-round`, or a schedule
(`--sizes 50 50 100 300`: 50, 100, 200, 500 labels). Every round's models are scored on the same
held-out queries, so one run gives the whole curve; the last point is the models trained on every label.

With `--iql-steps N --iql-at 50 200 500`, member 0 of the models at those label counts relabels the
dataset and IQL trains N updates on it (the pipeline's relabel / iql / evaluate stages), as does IQL
on the task reward, one agent per seed; the D4RL-normalised scores are a second table.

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
        "iql": {"steps": args.iql_steps or 1, "eval_interval": args.iql_steps or 1, "eval_episodes": 0,
                "batched": False},
        "evaluate": {"episodes": args.iql_episodes},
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


def iql_jobs(args: argparse.Namespace) -> list[tuple[str, int, int]]:
    """(who, seed, labels) of the IQL agents. Round 1 is the same uniform queries and models for every
    sampler, so its point is one agent per seed ("round1"); "task-reward" is IQL on the true reward."""
    sizes = args.sizes or [args.per_round] * args.rounds
    totals = list(np.cumsum(sizes))
    jobs = []
    for seed in args.seeds:
        jobs.append(("task-reward", seed, 0))
        for n in args.iql_at:
            if n not in totals:
                raise SystemExit(f"--iql-at {n}: not a label count of the rounds (they reach {totals})")
            jobs += [("round1", seed, n)] if n == totals[0] else [(s, seed, n) for s in args.samplers]
    return jobs


def one_iql(args: argparse.Namespace, who: str, seed: int, labels: int) -> dict[str, Any]:
    """Relabel with member 0 of the models trained on `labels` labels, train IQL, evaluate: the
    pipeline's own relabel / iql / evaluate stages, in OUT/iql/<who>/seed<k>/labels<n> (resumable)."""
    import torch

    from ptrl.envs.registry import get_task
    from ptrl.pipeline import config_from_dict
    from ptrl.pipeline.cache import Stages
    from ptrl.pipeline.rounds import round_name
    from ptrl.pipeline.stages import dataset_stage, evaluate_stage, iql_stage, relabel_stage
    from ptrl.pipeline.tasks import dataset_loader

    torch.set_num_threads(1)
    sampler = args.samplers[0] if who in ("round1", "task-reward") else who
    config = config_from_dict(study_config(args, sampler, seed)).validate()
    stages = Stages(Path(args.out) / "iql" / who / f"seed{seed}" / f"labels{labels}",
                    log=lambda m: print(f"iql {who}/seed{seed}/{labels} {m}", file=sys.stderr, flush=True))
    ref, _ = dataset_stage(config, stages)
    dataset, task = dataset_loader(ref), get_task(config.task)
    reward = None
    if who != "task-reward":
        run_dir = Path(args.out) / sampler / f"seed{seed}"
        totals = list(np.cumsum(config.queries.round_sizes()))
        r = totals.index(labels) + 1
        stage = "reward/pt/seed0" if r == len(totals) else round_name(r, "reward", "pt", 0)
        done = json.loads((run_dir / stage / "done.json").read_text())
        # relabel_stage reads info.checkpoint relative to its own run folder; an absolute path points
        # it at the study run's model (Path("/x") / "/abs" is "/abs"), and the key ties the stage to it
        reward = {"key": done["key"], "info": {"checkpoint": str((run_dir / done["info"]["checkpoint"]).resolve())}}
    method = "task-reward" if reward is None else "pt"
    relabelled = relabel_stage(config, stages, method, seed, ref, reward, task, dataset)
    agent = iql_stage(config, stages, method, seed, relabelled, task, dataset)
    score = evaluate_stage(config, stages, method, seed, agent, task)["info"]
    return {"who": who, "seed": seed, "labels": labels, "normalized": score.get("normalized_mean"),
            "return": score.get("return_mean"), "corr_with_task_reward": relabelled["info"]["corr_with_task_reward"]}


def iql_table(rows: list[dict[str, Any]], samplers: list[str]) -> str:
    """D4RL-normalised score, mean ± std over seeds; round 1 (shared) fills every sampler's first column."""
    counts = sorted({r["labels"] for r in rows if r["who"] != "task-reward"})
    lines = ["| reward | " + " | ".join(f"{n} labels" for n in counts) + " |", "|---|" + "---|" * len(counts)]

    def cell(sel: list[dict[str, Any]]) -> str:
        v = [r["normalized"] for r in sel]
        c = [r["corr_with_task_reward"] for r in sel if r["corr_with_task_reward"] is not None]
        return f"{np.mean(v):.1f} ± {np.std(v):.1f} (r {np.mean(c):.2f})" if v else "—"

    for s in samplers:
        cells = [cell([r for r in rows if r["labels"] == n and r["who"] in (s, "round1")]) for n in counts]
        lines.append(f"| PT, {s} | " + " | ".join(cells) + " |")
    task = [r for r in rows if r["who"] == "task-reward"]
    lines.append("| task reward | " + " | ".join([cell(task)] * len(counts)) + " |")
    return "\n".join(lines) + "\n"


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
                   help="each round's size instead of --rounds × --per-round; 50 50 100 300: 50/100/200/500 labels")
    p.add_argument("--segment-length", type=int, default=50)
    p.add_argument("--heldout", type=int, default=300)
    p.add_argument("--members", type=int, default=3)
    p.add_argument("--diversity", type=int, default=0)
    p.add_argument("--steps", type=int, default=200, help="PT training updates per model")
    p.add_argument("--embed-dim", type=int, default=64)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--iql-steps", type=int, default=0, help="> 0: also train IQL on the relabelled data (updates)")
    p.add_argument("--iql-at", nargs="+", type=int, default=[], help="label counts whose models IQL uses")
    p.add_argument("--iql-episodes", type=int, default=10, help="evaluation episodes per IQL agent")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    jobs = [(s, k) for k in args.seeds for s in args.samplers]
    results = parallel(one_run, args, jobs)
    text = table(results, args.samplers)
    cpu = sum(r["cpu_seconds"] for r in results)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    if args.iql_steps:
        rows = parallel(one_iql, args, iql_jobs(args))
        (out / "iql.json").write_text(json.dumps(rows, indent=1, default=str) + "\n")
        text += (f"\nIQL ({args.iql_steps} updates, {args.iql_episodes} episodes; "
                 "r: correlation of the relabelled reward with the task reward)\n\n")
        text += iql_table(rows, args.samplers)
    (out / "table.md").write_text(text)
    print(text)
    print(f"{len(jobs)} runs, {cpu / 60:.1f} CPU minutes in the reward-model stages", file=sys.stderr)


def parallel(fn: Any, args: argparse.Namespace, jobs: list[tuple]) -> list[dict[str, Any]]:
    """fn(args, *job) for every job, on `--workers` processes (in order)."""
    if args.workers <= 1:
        return [fn(args, *j) for j in jobs]
    with ProcessPoolExecutor(args.workers) as pool:
        return list(pool.map(fn, [args] * len(jobs), *zip(*jobs)))


if __name__ == "__main__":
    main()

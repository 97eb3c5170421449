"""Run a pipeline job: the shared stages once, then every (method, seed) chain, then the results table.

Chains run in this process or in `workers` spawned processes (one torch thread each); either way each
stage is skipped when its `done.json` key matches (`ptrl.pipeline.cache`), so a killed job resumes.
With `iql.batched` (the default) the chains run up to their relabelled rewards, then every chain's
IQL agent trains in one K-agent update in this process (`train_iql_batched`), then each is evaluated.
"""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import dataclasses
import io
import multiprocessing as mp
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ptrl.analysis.tables import summarize, to_csv, to_markdown
from ptrl.envs.registry import get_task
from ptrl.io import write_json_atomic, write_text_atomic
from ptrl.layout import DatasetRef, RunLayout
from ptrl.pipeline.cache import StageRecord, Stages, now
from ptrl.pipeline.config import LEARNED_METHODS, PipelineConfig, config_from_dict
from ptrl.pipeline.stages import (dataset_stage, evaluate_stage, iql_stage, iql_stages_batched, queries_stage,
                                  relabel_stage, reward_stage, teacher_stage)

__all__ = ["PipelineResult", "package_versions", "run_pipeline", "write_results_table"]

#: Relative cost of a method's chain, for scheduling parallel workers (PT's training dominates).
_COST_RANK = {"pt": 3, "nmr": 2, "mr": 1, "task-reward": 0}


@dataclasses.dataclass
class PipelineResult:
    """What `run_pipeline` did: every stage record, the per-run results and the table."""

    run_dir: Path
    records: list[StageRecord]
    results: list[dict[str, Any]]
    table_markdown: str

    @property
    def ran(self) -> list[str]:
        return [r.stage for r in self.records if r.ran]

    @property
    def skipped(self) -> list[str]:
        return [r.stage for r in self.records if not r.ran]


def run_pipeline(config: PipelineConfig, run_dir: str | Path, *,
                 log: Callable[[str], None] | None = None) -> PipelineResult:
    """Run (or resume) the whole job in `run_dir`; see the module docstring for what lands where."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    stages = Stages(run_dir, log)
    _set_threads(config, parallel=False)
    write_json_atomic(RunLayout(run_dir).manifest, _run_manifest(config, fingerprints=None))

    ref, dataset_info = dataset_stage(config, stages)
    cache: dict[str, Any] = {}

    def dataset():
        if "ds" not in cache:
            cache["ds"] = ref.load()
        return cache["ds"]

    queries_done = queries_stage(config, stages, ref, dataset)
    teacher_done = teacher_stage(config, stages, queries_done, dataset)
    fingerprints = {"dataset": ref.fingerprint, "dataset_path": ref.path, "dataset_summary": dataset_info,
                    "queries_key": queries_done["key"], "teacher_key": teacher_done["key"]}
    write_json_atomic(RunLayout(run_dir).manifest, _run_manifest(config, fingerprints))

    jobs = [(m, s) for s in config.seeds for m in config.methods]
    batched = config.iql.batched and len(jobs) > 1
    heads = _run_chains(config, stages, run_dir, jobs, ref, teacher_done["key"], dataset,
                        upto="relabel" if batched else "evaluate")
    if batched:  # every chain's agent in one K-agent update, then the evaluations
        with _threads_for_batched(config):
            iql_dones = iql_stages_batched(config, stages, jobs, [h["relabel"] for h in heads], get_task(config.task),
                                           dataset, progress=sys.stderr.isatty())
        heads = [_chain_tail(config, stages, m, s, h, iql_done) for (m, s), h, iql_done in zip(jobs, heads, iql_dones)]
    results = [h["record"] for h in heads]

    table = write_results_table(run_dir, results)
    write_json_atomic(RunLayout(run_dir).manifest, _run_manifest(config, fingerprints))
    return PipelineResult(run_dir, stages.records, results, table)


def _run_chains(config: PipelineConfig, stages: Stages, run_dir: Path, jobs: list[tuple[str, int]], ref: DatasetRef,
                teacher_key: str, dataset: Callable[[], Any], upto: str) -> list[dict[str, Any]]:
    """Every (method, seed) chain up to stage `upto`, here or in `config.workers` processes; in job order."""
    if config.workers > 1 and len(jobs) > 1:
        return _chains_in_pool(config, stages, run_dir, jobs, ref, teacher_key, upto)
    return [_chain(config, stages, m, s, ref, teacher_key, dataset, progress=sys.stderr.isatty(), upto=upto)
            for m, s in jobs]


def _chains_in_pool(config: PipelineConfig, stages: Stages, run_dir: Path, jobs: list[tuple[str, int]],
                    ref: DatasetRef, teacher_key: str, upto: str) -> list[dict[str, Any]]:
    config_dict = config.to_dict()
    with cf.ProcessPoolExecutor(max_workers=min(config.workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
        # The longest chains first (PT trains longest), so the last worker to finish is not a PT
        # chain that started late; results keep the config's order.
        order = sorted(range(len(jobs)), key=lambda i: _COST_RANK.get(jobs[i][0], 0), reverse=True)
        futures: list[Any] = [None] * len(jobs)
        for i in order:
            m, s = jobs[i]
            futures[i] = pool.submit(_chain_in_worker, config_dict, str(run_dir), m, s, ref, teacher_key, upto)
        # Workers draw no bars of their own (several processes would fight over one line); one
        # bar here counts finished (method, seed) chains, and each stage logs when it starts and ends.
        bar = _bar(len(futures), "chains")
        try:
            for fut in cf.as_completed(futures):
                fut.result()
                if bar is not None:
                    bar.update(1)
        except BaseException:
            for fut in futures:  # chains not started yet are dropped; running ones finish their stage
                fut.cancel()
            raise
        finally:
            if bar is not None:
                bar.close()
        out = []
        for fut in futures:
            records, head = fut.result()
            stages.records.extend(records)
            out.append(head)
        return out


@contextlib.contextmanager
def _threads_for_batched(config: PipelineConfig) -> Iterator[None]:
    """The K-agent IQL runs in this process: give it the cores the workers had (one group per thread)."""
    before = torch.get_num_threads()
    n = config.torch_threads or (config.workers if config.workers > 1 else before)
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _set_threads(config: PipelineConfig, parallel: bool) -> None:
    n = config.torch_threads or (1 if parallel or config.workers > 1 else 0)
    if n:
        torch.set_num_threads(n)


def _chain_in_worker(config_dict: dict[str, Any], run_dir: str, method: str, seed: int, ref: DatasetRef,
                     teacher_key: str, upto: str) -> tuple[list[StageRecord], dict[str, Any]]:
    """One (method, seed) chain in a worker process (spawned: it rebuilds everything it needs)."""
    config = config_from_dict({k: v for k, v in config_dict.items() if k != "base_dir"})
    config.base_dir = config_dict.get("base_dir", "")
    _set_threads(config, parallel=True)
    stages = Stages(Path(run_dir), log=lambda msg: print(f"{msg}", file=sys.stderr, flush=True))
    cache: dict[str, Any] = {}

    def dataset():
        if "ds" not in cache:
            cache["ds"] = ref.load()
        return cache["ds"]

    head = _chain(config, stages, method, seed, ref, teacher_key, dataset, progress=False, upto=upto)
    return stages.records, head


def _bar(total: int, desc: str) -> Any:
    if not sys.stderr.isatty():
        return None
    return tqdm(total=total, desc=desc, unit="chain", dynamic_ncols=True)


def _chain(config: PipelineConfig, stages: Stages, method: str, seed: int, ref: DatasetRef,
           teacher_key: str, dataset: Callable[[], Any], progress: bool = False,
           upto: str = "evaluate") -> dict[str, Any]:
    """reward → relabel (→ IQL → evaluate, unless `upto="relabel"`) for one method and seed.

    Returns the chain's stage results so far: {"reward", "relabel"} and, when run to the end,
    "record" (the table row)."""
    task = get_task(config.task)
    reward_done = None
    if method in LEARNED_METHODS:
        reward_done = reward_stage(config, stages, method, seed, teacher_key, dataset, progress)
    head = {"reward": reward_done, "relabel": relabel_stage(config, stages, method, seed, ref, reward_done, task,
                                                            dataset)}
    if upto == "relabel":
        return head
    iql_done = iql_stage(config, stages, method, seed, head["relabel"], task, dataset, progress)
    return _chain_tail(config, stages, method, seed, head, iql_done)


def _chain_tail(config: PipelineConfig, stages: Stages, method: str, seed: int, head: Mapping[str, Any],
                iql_done: Mapping[str, Any]) -> dict[str, Any]:
    """The final evaluation of a chain whose agent is trained, and its table row."""
    eval_done = evaluate_stage(config, stages, method, seed, iql_done, get_task(config.task))
    info, reward_done = eval_done["info"], head["reward"]
    record = {"task": config.task, "method": method, "seed": seed, "run": f"{method}/seed{seed}",
              "normalized_score": info.get("normalized_mean"), "return": info.get("return_mean"),
              "heldout_accuracy": None if reward_done is None else reward_done["info"].get("heldout_accuracy"),
              "iql_steps": config.iql.steps}
    return {**head, "record": record}


def write_results_table(run_dir: str | Path, results: Sequence[Mapping[str, Any]]) -> str:
    """results.md (Table-1 layout: D4RL-normalised score, raw return, held-out accuracy) and results.csv."""
    layout = RunLayout(run_dir)
    score = summarize(results, "normalized_score")
    raw = summarize(results, "return")
    acc = summarize([r for r in results if r.get("heldout_accuracy") is not None], "heldout_accuracy")
    md = ["## D4RL-normalised score (final evaluation)", "", to_markdown(score), "## Raw return", "",
          to_markdown(raw)]
    if acc:
        md += ["## Preference accuracy on held-out queries", "", to_markdown(acc, digits=3)]
    text = "\n".join(md)
    write_text_atomic(layout.results_md, text)
    write_text_atomic(layout.results_csv, to_csv(score, "normalized_score"))
    write_text_atomic(layout.results_all_csv, _records_csv(results))
    return text


def _records_csv(results: Sequence[Mapping[str, Any]]) -> str:
    keys = ["task", "method", "seed", "normalized_score", "return", "heldout_accuracy", "iql_steps"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in results:
        w.writerow({k: r.get(k) for k in keys})
    return buf.getvalue()


# ---------------------------------------------------------------------- manifest
def package_versions() -> dict[str, str | None]:
    """Versions of the packages whose behaviour decides the numbers."""
    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for name in ("ptrl", "torch", "numpy", "gymnasium", "mujoco", "h5py"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _run_manifest(config: PipelineConfig, fingerprints: Mapping[str, Any] | None) -> dict[str, Any]:
    return {"config": config.to_dict(), "seeds": list(config.seeds), "methods": list(config.methods),
            "versions": package_versions(), "fingerprints": dict(fingerprints or {}),
            "written_at": now(), "command": sys.argv}

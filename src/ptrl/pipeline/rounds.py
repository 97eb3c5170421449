"""Query rounds: query → label → retrain, R times, before the (method, seed) chains train on all labels.

With `[queries] rounds = R > 1` the shared stages become (docs/pipeline.md, "Query rounds"):

    queries                          round 1: uniform queries (+ the held-out set)
    rounds/1/teacher                 their labels
    rounds/r/reward/<sel>/seed<k>    the selector's models on the labels of rounds 1..r (r < R)
    rounds/r/queries                 r ≥ 2: a uniform pool scored by round r−1's models, the best kept
    rounds/r/teacher                 their labels, appended to round r−1's (rounds 1..r)
    teacher                          rounds 1..R: what every chain's reward model trains on

Each is an ordinary stage with its own key and done.json, so a killed run resumes at the round and
stage it was in. With `teacher.spec = "app"` each round's queries are a project of the labelling app
("<name>-round<r>"); the round's teacher stage waits for them (or stops with LabelTimeout, and a
re-run continues once people have labelled the round).
"""
from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ptrl.checkpoint import load_reward_model
from ptrl.data.preferences import PreferenceSet
from ptrl.data.queries import QuerySet, sample_queries
from ptrl.device import resolve_device
from ptrl.io import atomic_path
from ptrl.layout import DatasetRef, RunLayout
from ptrl.pipeline.cache import Stages
from ptrl.pipeline.config import PipelineConfig
from ptrl.pipeline.stages import (
    label_split,
    make_stage_teacher,
    reward_overrides,
    reward_stage,
    save_labels,
    teacher_key_inputs,
)
from ptrl.training.active import select_pairs
from ptrl.training.presets import get_preset

__all__ = ["round_name", "rounds_teacher_stage"]


def round_name(r: int, stage: str, method: str | None = None, seed: int | None = None) -> str:
    """'rounds/2/queries', or 'rounds/1/reward/pt/seed0' for a round's reward model."""
    return f"rounds/{r}/{stage}" + (f"/{method}/seed{seed}" if method is not None else "")


def rounds_teacher_stage(config: PipelineConfig, stages: Stages, ref: DatasetRef, queries_done: Mapping[str, Any],
                         dataset: Callable[[], Any], progress: bool = False) -> dict[str, Any]:
    """Every round's stages in order, then the `teacher` stage holding all R rounds' labels."""
    q = config.queries
    sizes = q.round_sizes()
    teacher_done = _first_teacher(config, stages, queries_done, dataset)
    history = [_round_entry(1, teacher_done, None)]
    for r in range(2, q.rounds + 1):
        models = _round_models(config, stages, r - 1, teacher_done, dataset, progress)
        history[-1]["models"] = _model_summary(models)
        chosen = _round_queries(config, stages, ref, r, sizes[r - 1], teacher_done, models, dataset)
        teacher_done = _round_teacher(config, stages, r, chosen, teacher_done, dataset)
        history.append(_round_entry(r, teacher_done, chosen))
    return _final_teacher(config, stages, teacher_done, history)


def _first_teacher(config: PipelineConfig, stages: Stages, queries_done: Mapping[str, Any],
                   dataset: Callable[[], Any]) -> dict[str, Any]:
    """Round 1: the teacher's labels of the uniform queries and the held-out set."""
    layout = RunLayout(stages.run_dir)
    inputs = {"queries": queries_done["key"], **teacher_key_inputs(config), "round": 1}

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        teacher = make_stage_teacher(config, stages.run_dir)
        train, heldout = label_split(teacher, dataset(), layout.queries("train"), layout.queries("heldout"),
                                     np.random.default_rng(config.teacher.seed), f"{config.name}-round1")
        return {**save_labels(folder, teacher.spec, train, heldout), "round": 1, "labelled": len(train)}

    return stages.run(round_name(1, "teacher"), inputs, run)


def _round_models(config: PipelineConfig, stages: Stages, r: int, teacher_done: Mapping[str, Any],
                  dataset: Callable[[], Any], progress: bool) -> list[dict[str, Any]]:
    """The selector's reward models (one per member seed) on the labels of rounds 1..r."""
    folder = stages.run_dir / round_name(r, "teacher")
    held = stages.run_dir / round_name(1, "teacher") / "heldout.npz"
    method = config.selector()
    return [reward_stage(config, stages, method, seed, teacher_done["key"], dataset, progress,
                         name=round_name(r, "reward", method, seed), labels=(folder / "train.npz", held))
            for seed in config.member_seeds()]


def _model_summary(models: list[Mapping[str, Any]]) -> dict[str, Any]:
    acc = [m["info"].get("heldout_accuracy") for m in models]
    acc = [a for a in acc if a is not None and np.isfinite(a)]
    return {"stages": [m["stage"] for m in models], "heldout_accuracy": acc,
            "heldout_accuracy_mean": float(np.mean(acc)) if acc else None}


def _round_queries(config: PipelineConfig, stages: Stages, ref: DatasetRef, r: int, num: int,
                   teacher_done: Mapping[str, Any], models: list[Mapping[str, Any]],
                   dataset: Callable[[], Any]) -> dict[str, Any]:
    """Round r's queries: `pool` uniform candidates (10 · num by default) scored by round r−1's models,
    the best `num` kept."""
    q = config.queries
    method = config.selector()
    inputs = {"dataset": ref.fingerprint, "round": r, **q.key_inputs(), "num": num, "pool_size": q.pool_size(num),
              "previous": teacher_done["key"], "models": [m["key"] for m in models], "selector": method}
    labelled = stages.run_dir / round_name(r - 1, "teacher") / "train.npz"

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        ds = dataset()
        pool = sample_queries(ds, q.pool_size(num), q.segment_length, rng=np.random.default_rng([q.seed, r]))
        nets = [_load(stages.run_dir / m["info"]["checkpoint"], config.device) for m in models]
        old = PreferenceSet.load(labelled, dataset=ds)
        sel = select_pairs(q.sampler, nets, ds, pool.starts_0, pool.starts_1, num, q.segment_length,
                           diversity=q.diversity, labelled=(old.starts_0, old.starts_1),
                           clip_actions=_clip(config, method))
        meta = {"sampler": q.sampler, "round": r, "selector": method, "diversity": q.diversity,
                "project": f"{config.name}-round{r}", **sel.summary()}
        QuerySet(sel.starts_0, sel.starts_1, q.segment_length, ds.fingerprint, meta).save(folder / "train.npz")
        with atomic_path(folder / "pool_scores.npy", suffix=".npy") as tmp:
            np.save(tmp, sel.pool_scores)
        return {**meta, "queries": len(sel.starts_0)}

    return stages.run(round_name(r, "queries"), inputs, run)


def _load(checkpoint: Path, device: str) -> torch.nn.Module:
    return load_reward_model(checkpoint).to(resolve_device(device))


def _clip(config: PipelineConfig, method: str) -> float | None:
    """The action clipping the selector's models were trained with (their inputs when scoring)."""
    _, train_over = reward_overrides(config, method)
    return train_over.get("clip_actions", get_preset(method, config.reward.preset).train.clip_actions)


def _round_teacher(config: PipelineConfig, stages: Stages, r: int, queries_done: Mapping[str, Any],
                   previous: Mapping[str, Any], dataset: Callable[[], Any]) -> dict[str, Any]:
    """Round r's labels, appended to rounds 1..r−1's: train.npz holds every label so far."""
    inputs = {"queries": queries_done["key"], "previous": previous["key"], **teacher_key_inputs(config), "round": r}
    before = stages.run_dir / previous["stage"]

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        ds = dataset()
        teacher = make_stage_teacher(config, stages.run_dir)
        new = teacher.label(ds, QuerySet.load(stages.run_dir / queries_done["stage"] / "train.npz", dataset=ds),
                            np.random.default_rng([config.teacher.seed, r]))
        new.save(folder / "round.npz")
        old = PreferenceSet.load(before / "train.npz", dataset=ds)
        train = PreferenceSet.concatenate([old, new], teacher=teacher.spec)
        info = save_labels(folder, teacher.spec, train, None)
        return {**info, "round": r, "labelled": len(train), "this_round": _counts(new)}

    return stages.run(round_name(r, "teacher"), inputs, run)


def _counts(prefs: PreferenceSet) -> dict[str, int]:
    y = np.asarray(prefs.labels)
    return {"first": int((y == 0).sum()), "second": int((y == 1).sum()), "equal": int((y == 0.5).sum()),
            "queries": int(y.size)}


def _round_entry(r: int, teacher_done: Mapping[str, Any], chosen: Mapping[str, Any] | None) -> dict[str, Any]:
    info = teacher_done["info"]
    entry: dict[str, Any] = {"round": r, "labelled": info["labelled"]}
    if chosen is not None:
        entry["selection"] = {k: chosen["info"].get(k) for k in ("sampler", "pool", "queries",
                                                                  "score_mean_selected", "score_mean_pool")}
    return entry


def _final_teacher(config: PipelineConfig, stages: Stages, last: Mapping[str, Any],
                   history: list[dict[str, Any]]) -> dict[str, Any]:
    """`teacher`: the labels of every round and round 1's held-out labels, where the chains read them."""
    inputs = {"rounds": last["key"], "num_rounds": config.queries.rounds}
    first = stages.run_dir / round_name(1, "teacher")

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        _copy(stages.run_dir / last["stage"] / "train.npz", folder / "train.npz")
        info: dict[str, Any] = {"teacher": last["info"]["teacher"], "train": last["info"]["train"]}
        if (first / "heldout.npz").exists():
            _copy(first / "heldout.npz", folder / "heldout.npz")
            info["heldout"] = stages.done(round_name(1, "teacher"))["info"].get("heldout")  # type: ignore[index]
        return {**info, "rounds": history}

    return stages.run("teacher", inputs, run)


def _copy(src: Path, dst: Path) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


"""The whole experiment of the paper as one resumable job: dataset → queries → teacher → reward model
→ relabel → IQL → evaluate, for several methods × seeds, then a Table-1-style results table.

A `PipelineConfig` (a TOML file, see `configs/*.toml`) describes the job; `run_pipeline(config,
run_dir)` executes it. Every stage writes its outputs and then, last and atomically, a `done.json`
into `RUN_DIR/<stage>/[<method>/seed<k>/]`. `done.json` holds the stage's *key*: a hash of its own
configuration and of the keys of the stages it reads from. A stage whose `done.json` key matches is
skipped, so re-running a finished job does nothing, a killed job continues with the stage it was
in, and changing e.g. the IQL steps re-runs only IQL and evaluation.

Layout of RUN_DIR::

    run.json                       resolved config, seeds, package versions, data fingerprints
    dataset/done.json              the dataset's fingerprint and summary (collected data lives here)
    queries/{queries,heldout}.npz  the training queries and held-out queries (for accuracy and plots)
    teacher/{train,heldout}.npz    PreferenceSets from the teacher
    reward/<m>/seed<k>/            reward-model checkpoint, training log, held-out accuracy
    relabel/<m>/seed<k>/           rewards.npy: the normalised rewards IQL trains on
    iql/<m>/seed<k>/               IQL policy and its evaluation curve (curve.csv)
    evaluate/<m>/seed<k>/          result.json: final raw return and normalised score
    results.md, results.csv        mean ± std over seeds per method (the paper's Table 1)

Methods: "pt", "mr", "nmr" (learned rewards) and "task-reward" (IQL on the true reward with the
standard IQL normalisation, the paper's reference column).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ptrl.errors import ConfigError, PtrlError
from ptrl.io import write_json_atomic, write_text_atomic

LEARNED_METHODS = ("pt", "mr", "nmr")
METHODS = (*LEARNED_METHODS, "task-reward")
#: Relative cost of a method's chain, for scheduling parallel workers (PT's training dominates).
_COST_RANK = {"pt": 3, "nmr": 2, "mr": 1, "task-reward": 0}


# ====================================================================== configuration
@dataclasses.dataclass
class CollectSpec:
    """How to make a dataset with `ptrl collect` when no file is given (issue #4's D4RL recipe)."""

    task: str = "hopper"
    kind: str = "medium-replay"
    steps: int = 20_000
    seed: int = 0
    options: dict[str, Any] = dataclasses.field(default_factory=dict)  # passed on to ptrl.collect


@dataclasses.dataclass
class DatasetConfig:
    """Where the offline dataset comes from.

    `path`: a D4RL-layout hdf5 / Minari folder / ptrl npz; relative paths are resolved against the
    config file's folder. `collect`: a dataset spec made with `ptrl collect` into RUN_DIR/dataset/
    when `path` is empty or does not exist (so a config can prefer a shipped file and fall back).
    `flatten`: "none" keeps every row; "d4rl-qlearning" is `d4rl.qlearning_dataset`'s row layout
    (what the official IQL code trains on and the released label indices point into).
    """

    path: str = ""
    collect: CollectSpec | None = None
    flatten: str = "none"


@dataclasses.dataclass
class QueriesConfig:
    """Segment-pair queries shown to the teacher."""

    num_queries: int = 500  # paper §5.1 / released human labels: 500 queries for hopper-medium-replay
    segment_length: int = 100  # paper §5.1: H = 100
    heldout: int = 100  # ptrl addition: extra queries never trained on, for accuracy and Figure 3
    seed: int = 0  # one query set for all seeds, as the paper's single human-labelled set


@dataclasses.dataclass
class TeacherConfig:
    """Who answers the queries: a `ptrl.teachers.make_teacher` spec, or an existing PreferenceSet."""

    spec: str = "oracle"
    seed: int = 0
    preferences: str = ""  # path to a PreferenceSet file (e.g. imported human labels); skips sampling


@dataclasses.dataclass
class RewardConfig:
    """Reward-model training: a `ptrl.training` preset plus per-method overrides.

    `preset` "paper" are the paper's sizes; "cpu" trains in minutes here. `pt`, `mr`, `nmr` are
    tables of keyword overrides given to `train_reward_model` for that method only.
    """

    preset: str = "paper"
    pt: dict[str, Any] = dataclasses.field(default_factory=dict)
    mr: dict[str, Any] = dataclasses.field(default_factory=dict)
    nmr: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class RelabelConfig:
    """How the learned reward replaces the dataset reward (pt_official.md §4.1–§4.2)."""

    mode: str = "last"  # official --label_mode default
    diff: bool = False  # official --use_diff default
    window: int = 0  # 0: the model's training segment length (ptrl default; the code's flag says 25)
    # ptrl.relabel.normalize method: "official" (train_offline.py's per-domain scale), "paper",
    # "minmax", "shifted" or "none"; the default is chosen by the study in docs/results.md.
    # TOML `true` / `false` (the older boolean key) mean "official" / "none".
    normalize: str = "minmax"


@dataclasses.dataclass
class IQLStageConfig:
    """Offline RL with IQL; `overrides` go to `IQLConfig.for_domain(domain)` (e.g. batch_size)."""

    steps: int = 1_000_000  # official --max_steps
    eval_interval: int = 5_000  # official README, MuJoCo
    eval_episodes: int = 10  # official README, MuJoCo
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class EvaluateConfig:
    """The final evaluation of each trained policy (deterministic, as `evaluation.evaluate`)."""

    episodes: int = 10  # official --eval_episodes (MuJoCo)
    seed: int = 10_000  # offset added to the run's seed so evaluation never reuses training seeds


@dataclasses.dataclass
class ReportConfig:
    """What `ptrl report` shows for chosen held-out segments (Figure 3 and videos)."""

    segments: int = 3  # this many highest- and this many lowest-return held-out segments
    video: bool = True  # render MP4s with the w_t rim when the dataset has qpos/qvel
    video_size: int = 256


@dataclasses.dataclass
class PipelineConfig:
    """The whole job. Defaults are the paper's (Hopper, 500 queries, H = 100, 1M IQL steps, 8 seeds)."""

    name: str = "pt-iql"
    task: str = "hopper"
    methods: list[str] = dataclasses.field(default_factory=lambda: ["task-reward", "mr", "nmr", "pt"])
    seeds: list[int] = dataclasses.field(default_factory=lambda: list(range(8)))  # paper: 8 runs
    workers: int = 1  # (method, seed) chains run in this many processes, one torch thread each
    torch_threads: int = 0  # 0: torch's default when workers == 1, else 1
    dataset: DatasetConfig = dataclasses.field(default_factory=DatasetConfig)
    queries: QueriesConfig = dataclasses.field(default_factory=QueriesConfig)
    teacher: TeacherConfig = dataclasses.field(default_factory=TeacherConfig)
    reward: RewardConfig = dataclasses.field(default_factory=RewardConfig)
    relabel: RelabelConfig = dataclasses.field(default_factory=RelabelConfig)
    iql: IQLStageConfig = dataclasses.field(default_factory=IQLStageConfig)
    evaluate: EvaluateConfig = dataclasses.field(default_factory=EvaluateConfig)
    report: ReportConfig = dataclasses.field(default_factory=ReportConfig)
    base_dir: str = ""  # folder relative paths resolve against (the config file's); set by load_config

    def validate(self, file: str | Path | None = None) -> PipelineConfig:
        """Check values that the types alone do not; raise ConfigError naming the key."""
        from ptrl.envs.registry import get_task

        try:
            get_task(self.task)
        except ConfigError as exc:
            raise ConfigError(str(exc), file=file) from None
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ConfigError("unknown method", file=file, field="methods", found=bad or "[]",
                              expected=f"a non-empty list from {list(METHODS)}")
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError("a method is listed twice", file=file, field="methods", found=self.methods)
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError("seeds must be a non-empty list of distinct integers", file=file, field="seeds",
                              found=self.seeds)
        for key, value, lo in (("workers", self.workers, 1), ("queries.num_queries", self.queries.num_queries, 1),
                               ("queries.segment_length", self.queries.segment_length, 1),
                               ("queries.heldout", self.queries.heldout, 0), ("iql.steps", self.iql.steps, 1),
                               ("iql.eval_interval", self.iql.eval_interval, 1),
                               ("iql.eval_episodes", self.iql.eval_episodes, 0),
                               ("evaluate.episodes", self.evaluate.episodes, 1),
                               ("relabel.window", self.relabel.window, 0), ("report.segments", self.report.segments, 0),
                               ("torch_threads", self.torch_threads, 0)):
            if value < lo:
                raise ConfigError("value too small", file=file, field=key, found=value, expected=f">= {lo}")
        if self.relabel.mode not in ("last", "mean"):
            raise ConfigError("unknown relabel mode", file=file, field="relabel.mode", found=self.relabel.mode,
                              expected="'last' or 'mean'")
        from ptrl.relabel.normalize import check_method

        check_method(self.relabel.normalize, field="relabel.normalize")
        if self.dataset.flatten not in ("none", "d4rl-qlearning", "d4rl-qlearning-antmaze"):
            raise ConfigError("unknown flattening", file=file, field="dataset.flatten", found=self.dataset.flatten,
                              expected="'none', 'd4rl-qlearning' or 'd4rl-qlearning-antmaze'")
        if not self.dataset.path and self.dataset.collect is None:
            raise ConfigError("no dataset: give a path or a collect table", file=file, field="dataset",
                              expected="dataset.path = '...' or [dataset.collect]")
        return self

    def resolve_path(self, p: str) -> Path:
        path = Path(os.path.expanduser(p))
        return path if path.is_absolute() or not self.base_dir else Path(self.base_dir) / path

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> PipelineConfig:
    """Read a TOML config into a validated PipelineConfig; unknown keys raise ConfigError naming them.

    `overrides` are "key.path=value" strings (TOML values, e.g. "iql.steps=2000", "seeds=[0]") applied
    on top, as `ptrl pipeline CONFIG --set ...` does.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read the config ({exc.strerror})", file=path) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML ({exc})", file=path) from None
    for item in overrides:
        apply_override(data, item, path)
    config = config_from_dict(data, file=path)
    config.base_dir = str(path.resolve().parent)
    return config.validate(file=path)


def config_from_dict(data: Mapping[str, Any], file: str | Path | None = None) -> PipelineConfig:
    """Build a PipelineConfig from nested dicts (a parsed TOML file), strictly: no unknown keys."""
    relabel = data.get("relabel")
    if isinstance(relabel, Mapping) and isinstance(relabel.get("normalize"), bool):  # the older boolean key
        data = {**data, "relabel": {**relabel, "normalize": "official" if relabel["normalize"] else "none"}}
    return _build(PipelineConfig, data, "", file)


def apply_override(data: dict[str, Any], item: str, file: Path) -> None:
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError("an override must look like key.path=value", field="--set", found=repr(item),
                          expected="e.g. iql.steps=2000")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word is a string: teacher.spec=oracle
    node = data
    parts = key.strip().split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError("cannot set a key below a value", file=file, field=key, found=type(node).__name__)
    node[parts[-1]] = value


def _build(cls: type, data: Any, prefix: str, file: str | Path | None) -> Any:
    where = prefix.rstrip(".") or "<top level>"
    if not isinstance(data, Mapping):
        raise ConfigError("expected a table", file=file, field=where, found=type(data).__name__,
                          expected=f"a table of {cls.__name__} keys")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "base_dir"}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError("unknown key", file=file, field=prefix + unknown[0], found=repr(unknown[0]),
                          expected=f"one of {sorted(fields)}")
    kwargs = {name: _coerce(hints[name], value, prefix + name, file) for name, value in data.items()}
    return cls(**kwargs)


def _coerce(tp: Any, value: Any, key: str, file: str | Path | None) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(inner[0], value, key, file)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key + ".", file)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError("wrong type", file=file, field=key, found=repr(value), expected="a list")
        return [_coerce(args[0], v, f"{key}[{i}]", file) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError("wrong type", file=file, field=key, found=repr(value), expected="a table")
        return dict(value)
    ok = {bool: lambda v: isinstance(v, bool),
          int: lambda v: isinstance(v, int) and not isinstance(v, bool),
          float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
          str: lambda v: isinstance(v, str)}.get(tp, lambda v: True)
    if not ok(value):
        raise ConfigError("wrong type", file=file, field=key, found=repr(value), expected=tp.__name__)
    return float(value) if tp is float else value


# ====================================================================== stages and their done markers
@dataclasses.dataclass(frozen=True)
class StageRecord:
    """What happened to one stage in this invocation (tests and the CLI summary read these)."""

    stage: str  # e.g. "reward/pt/seed0"
    ran: bool  # False: skipped, its done.json key matched
    seconds: float


def stage_key(inputs: Mapping[str, Any]) -> str:
    """The stage's identity: sha256 of its canonical JSON inputs (own config + upstream keys)."""
    blob = json.dumps(inputs, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


class Stages:
    """Runs stages under RUN_DIR, skipping those whose done.json key matches.

    A stage's folder also gets `started.json` with the key when it begins, so a stage function can
    tell a resumable half-finished attempt (same key: continue from its checkpoint) from outputs of
    a different configuration (cleared first).
    """

    def __init__(self, run_dir: Path, log: Callable[[str], None] | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.records: list[StageRecord] = []

    def done(self, name: str) -> dict[str, Any] | None:
        path = self.run_dir / name / "done.json"
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    def run(self, name: str, inputs: Mapping[str, Any], fn: Callable[[Path, bool], Mapping[str, Any]]) -> dict[str, Any]:
        """Run `fn(folder, resume)` unless done with the same key; return the stage's info dict.

        `fn` writes its outputs into `folder` and returns JSON-able info (numbers downstream stages
        and the report need); `resume` is True when an interrupted attempt with the same key exists.
        """
        key = stage_key(inputs)
        folder = self.run_dir / name
        previous = self.done(name)
        if previous is not None and previous.get("key") == key:
            self.records.append(StageRecord(name, False, 0.0))
            return previous
        started = folder / "started.json"
        resume = False
        if folder.exists():
            try:
                resume = previous is None and json.loads(started.read_text()).get("key") == key
            except (OSError, ValueError):
                resume = False
            if not resume:
                shutil.rmtree(folder)
        folder.mkdir(parents=True, exist_ok=True)
        write_json_atomic(started, {"stage": name, "key": key, "started_at": _now()})
        self.log(f"[{name}] {'resuming' if resume else 'running'}")
        t0, c0 = time.perf_counter(), time.process_time()
        info = dict(fn(folder, resume))
        seconds = time.perf_counter() - t0
        # CPU seconds too: on a shared machine they say what the stage costs, wall time says how busy it was.
        record = {"stage": name, "key": key, "inputs": dict(inputs), "info": info, "seconds": round(seconds, 3),
                  "cpu_seconds": round(time.process_time() - c0, 3), "finished_at": _now()}
        write_json_atomic(folder / "done.json", record)
        self.records.append(StageRecord(name, True, seconds))
        self.log(f"[{name}] done in {seconds:.1f} s")
        return record


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# ====================================================================== the job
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


@dataclasses.dataclass(frozen=True)
class _DatasetRef:
    """How a worker process gets the same dataset: a file, a flattening and the expected fingerprint."""

    path: str
    flatten: str
    fingerprint: str


def run_pipeline(config: PipelineConfig, run_dir: str | Path, *,
                 log: Callable[[str], None] | None = None) -> PipelineResult:
    """Run (or resume) the whole job in `run_dir`; see the module docstring for what lands where."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    stages = Stages(run_dir, log)
    _set_threads(config, parallel=False)
    write_json_atomic(run_dir / "run.json", _run_manifest(config, fingerprints=None))

    ref, dataset_info = _dataset_stage(config, stages)
    cache: dict[str, Any] = {}

    def dataset():
        if "ds" not in cache:
            cache["ds"] = _load_dataset(ref)
        return cache["ds"]

    queries_done = _queries_stage(config, stages, ref, dataset)
    teacher_done = _teacher_stage(config, stages, queries_done, dataset)
    fingerprints = {"dataset": ref.fingerprint, "dataset_path": ref.path, "dataset_summary": dataset_info,
                    "queries_key": queries_done["key"], "teacher_key": teacher_done["key"]}
    write_json_atomic(run_dir / "run.json", _run_manifest(config, fingerprints))

    jobs = [(m, s) for s in config.seeds for m in config.methods]
    config_dict = config.to_dict()
    results: list[dict[str, Any]] = []
    if config.workers > 1 and len(jobs) > 1:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=min(config.workers, len(jobs)),
                                    mp_context=mp.get_context("spawn")) as pool:
            # The longest chains first (PT trains longest), so the last worker to finish is not a PT
            # chain that started late; results keep the config's order.
            order = sorted(range(len(jobs)), key=lambda i: _COST_RANK.get(jobs[i][0], 0), reverse=True)
            futures = [None] * len(jobs)
            for i in order:
                m, s = jobs[i]
                futures[i] = pool.submit(_chain_in_worker, config_dict, str(run_dir), m, s, ref, teacher_done["key"])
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
            for fut in futures:
                records, result = fut.result()
                stages.records.extend(records)
                results.append(result)
    else:
        for m, s in jobs:
            results.append(_chain(config, stages, m, s, ref, teacher_done["key"], dataset,
                                  progress=sys.stderr.isatty()))

    table = write_results_table(run_dir, results)
    write_json_atomic(run_dir / "run.json", _run_manifest(config, fingerprints))
    return PipelineResult(run_dir, stages.records, results, table)


def _set_threads(config: PipelineConfig, parallel: bool) -> None:
    import torch

    n = config.torch_threads or (1 if parallel or config.workers > 1 else 0)
    if n:
        torch.set_num_threads(n)


def _chain_in_worker(config_dict: dict[str, Any], run_dir: str, method: str, seed: int, ref: _DatasetRef,
                     teacher_key: str) -> tuple[list[StageRecord], dict[str, Any]]:
    """One (method, seed) chain in a worker process (spawned: it rebuilds everything it needs)."""
    config = config_from_dict({k: v for k, v in config_dict.items() if k != "base_dir"})
    config.base_dir = config_dict.get("base_dir", "")
    _set_threads(config, parallel=True)
    stages = Stages(Path(run_dir), log=lambda msg: print(f"{msg}", file=sys.stderr, flush=True))
    cache: dict[str, Any] = {}

    def dataset():
        if "ds" not in cache:
            cache["ds"] = _load_dataset(ref)
        return cache["ds"]

    result = _chain(config, stages, method, seed, ref, teacher_key, dataset, progress=False)
    return stages.records, result


def _bar(total: int, desc: str) -> Any:
    if not sys.stderr.isatty():
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="chain", dynamic_ncols=True)


def _chain(config: PipelineConfig, stages: Stages, method: str, seed: int, ref: _DatasetRef,
           teacher_key: str, dataset: Callable[[], Any], progress: bool = False) -> dict[str, Any]:
    """reward → relabel → IQL → evaluate for one method and seed; returns the table record."""
    from ptrl.envs.registry import get_task

    task = get_task(config.task)
    where = f"{method}/seed{seed}"
    reward_done = None
    if method in LEARNED_METHODS:
        reward_done = _reward_stage(config, stages, method, seed, teacher_key, dataset, progress)
    relabel_done = _relabel_stage(config, stages, method, seed, ref, reward_done, task, dataset)
    iql_done = _iql_stage(config, stages, method, seed, relabel_done, task, dataset, progress)
    eval_done = _evaluate_stage(config, stages, method, seed, iql_done, task)
    info = eval_done["info"]
    return {"task": config.task, "method": method, "seed": seed, "run": where,
            "normalized_score": info.get("normalized_mean"), "return": info.get("return_mean"),
            "heldout_accuracy": None if reward_done is None else reward_done["info"].get("heldout_accuracy"),
            "iql_steps": config.iql.steps}


def write_results_table(run_dir: str | Path, results: Sequence[Mapping[str, Any]]) -> str:
    """results.md (Table-1 layout: D4RL-normalised score, raw return, held-out accuracy) and results.csv."""
    from ptrl.analysis.tables import summarize, to_csv, to_markdown

    run_dir = Path(run_dir)
    score = summarize(results, "normalized_score")
    raw = summarize(results, "return")
    acc = summarize([r for r in results if r.get("heldout_accuracy") is not None], "heldout_accuracy")
    md = ["## D4RL-normalised score (final evaluation)", "", to_markdown(score), "## Raw return", "",
          to_markdown(raw)]
    if acc:
        md += ["## Preference accuracy on held-out queries", "", to_markdown(acc, digits=3)]
    text = "\n".join(md)
    write_text_atomic(run_dir / "results.md", text)
    write_text_atomic(run_dir / "results.csv", to_csv(score, "normalized_score"))
    write_text_atomic(run_dir / "results_all.csv", _records_csv(results))
    return text


def _records_csv(results: Sequence[Mapping[str, Any]]) -> str:
    import csv
    import io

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
    from importlib import metadata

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
            "written_at": _now(), "command": sys.argv}


# ====================================================================== the stages
def _dataset_stage(config: PipelineConfig, stages: Stages) -> tuple[_DatasetRef, dict[str, Any]]:
    """Find (or collect) the dataset and record its fingerprint."""
    cfg = config.dataset
    path = config.resolve_path(cfg.path) if cfg.path else None
    if path is not None and path.exists():
        st = path.stat()
        inputs = {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                  "flatten": cfg.flatten}

        def load(folder: Path, resume: bool) -> dict[str, Any]:
            ds = _load_dataset(_DatasetRef(str(path.resolve()), cfg.flatten, ""))
            return {"path": str(path.resolve()), "fingerprint": ds.fingerprint, "summary": _summary(ds)}

        done = stages.run("dataset", inputs, load)
    elif cfg.collect is not None:
        spec = dataclasses.asdict(cfg.collect)

        def collect(folder: Path, resume: bool) -> dict[str, Any]:
            out = _collect(cfg.collect, folder)
            ds = _load_dataset(_DatasetRef(str(out), cfg.flatten, ""))
            return {"path": str(out), "fingerprint": ds.fingerprint, "summary": _summary(ds),
                    "collected": spec, "missing_path": str(path) if path is not None else None}

        done = stages.run("dataset", {"collect": spec, "flatten": cfg.flatten}, collect)
    else:
        raise ConfigError("the dataset file does not exist and no [dataset.collect] fallback is given",
                          field="dataset.path", found=str(path), expected="an existing file or a collect table")
    info = done["info"]
    return _DatasetRef(info["path"], cfg.flatten, info["fingerprint"]), info["summary"]


def _summary(ds: Any) -> dict[str, Any]:
    s = ds.summary()
    s.pop("metadata", None)
    return s


def _load_dataset(ref: _DatasetRef) -> Any:
    """Load the dataset and refuse it if it is not the one the run's stages were computed from."""
    from ptrl.data import load_dataset
    from ptrl.errors import DataError

    ds = load_dataset(ref.path, flatten=ref.flatten)
    if ref.fingerprint and ds.fingerprint != ref.fingerprint:
        raise DataError("the dataset changed since this run used it; start a new RUN_DIR or delete "
                        "RUN_DIR/dataset to redo every stage", file=ref.path, field="fingerprint",
                        found=ds.fingerprint[:16] + "…", expected=ref.fingerprint[:16] + "…")
    return ds


def _collect(spec: CollectSpec, folder: Path) -> Path:
    """Make the dataset with `ptrl.collect` (SAC for locomotion, the planner for mazes) into `folder`."""
    from ptrl.collect import LocomotionCollectConfig, MazeCollectConfig, collect
    from ptrl.envs.registry import get_task

    cls = LocomotionCollectConfig if get_task(spec.task).domain == "locomotion" else MazeCollectConfig
    try:
        cfg = cls(task=spec.task, kind=spec.kind, steps=spec.steps, seed=spec.seed, **spec.options)
    except TypeError as exc:
        raise ConfigError(f"unknown collect option ({exc})", field="dataset.collect.options",
                          found=sorted(spec.options)) from None
    out = folder / f"{spec.task}-{spec.kind}-{spec.steps}.hdf5"
    collect(cfg, out, work_dir=folder / "work")
    return out


def _queries_stage(config: PipelineConfig, stages: Stages, ref: _DatasetRef,
                   dataset: Callable[[], Any]) -> dict[str, Any]:
    """Training and held-out queries, one set for all seeds (the paper labels one set once)."""
    from ptrl.data.queries import QuerySet, sample_queries

    q = config.queries
    inputs = {"dataset": ref.fingerprint, **dataclasses.asdict(q), "preferences": _prefs_input(config)}

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        ds = dataset()
        if config.teacher.preferences:
            prefs = _load_preferences(config, ds)
            train, heldout = _split_preferences(prefs, q.heldout, q.seed)
            QuerySet(train.starts_0, train.starts_1, train.segment_length, ds.fingerprint,
                     {"from": str(prefs_path(config))}).save(folder / "train.npz")
            QuerySet(heldout.starts_0, heldout.starts_1, heldout.segment_length, ds.fingerprint,
                     {"from": str(prefs_path(config))}).save(folder / "heldout.npz")
            return {"train": len(train), "heldout": len(heldout), "segment_length": train.segment_length}
        rng = np.random.default_rng(q.seed)
        train = sample_queries(ds, q.num_queries, q.segment_length, rng=rng)
        train.save(folder / "train.npz")
        if q.heldout:
            sample_queries(ds, q.heldout, q.segment_length, rng=rng).save(folder / "heldout.npz")
        return {"train": q.num_queries, "heldout": q.heldout, "segment_length": q.segment_length}

    return stages.run("queries", inputs, run)


def prefs_path(config: PipelineConfig) -> Path:
    return config.resolve_path(config.teacher.preferences)


def _prefs_input(config: PipelineConfig) -> dict[str, Any] | None:
    if not config.teacher.preferences:
        return None
    p = prefs_path(config)
    st = p.stat() if p.exists() else None
    return {"path": str(p), "size": st.st_size if st else None, "mtime_ns": st.st_mtime_ns if st else None}


def _load_preferences(config: PipelineConfig, ds: Any) -> Any:
    from ptrl.data.preferences import PreferenceSet

    return PreferenceSet.load(prefs_path(config), dataset=ds)


def _split_preferences(prefs: Any, heldout: int, seed: int) -> tuple[Any, Any]:
    """A seeded random split of a given PreferenceSet into training and held-out queries."""
    from ptrl.errors import DataError

    m = len(prefs.labels)
    if heldout >= m:
        raise DataError("fewer labelled queries than queries.heldout asks to hold out", field="queries.heldout",
                        found=f"{m} labelled, heldout = {heldout}", expected=f"heldout < {m}")
    order = np.random.default_rng(seed).permutation(m)
    return prefs.subset(np.sort(order[heldout:])), prefs.subset(np.sort(order[:heldout]))


def _teacher_stage(config: PipelineConfig, stages: Stages, queries_done: Mapping[str, Any],
                   dataset: Callable[[], Any]) -> dict[str, Any]:
    """Label the training and held-out queries (or take the labels of a given PreferenceSet)."""
    from ptrl.data.queries import QuerySet
    from ptrl.teachers import make_teacher

    t = config.teacher
    inputs = {"queries": queries_done["key"], **dataclasses.asdict(t), "preferences": _prefs_input(config)}
    qdir = stages.run_dir / "queries"

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        ds = dataset()
        if t.preferences:
            train, heldout = _split_preferences(_load_preferences(config, ds), config.queries.heldout,
                                                config.queries.seed)
            teacher_spec = train.teacher
        else:
            teacher = make_teacher(t.spec)
            teacher_spec = teacher.spec
            rng = np.random.default_rng(t.seed)
            train = teacher.label(ds, QuerySet.load(qdir / "train.npz", dataset=ds), rng)
            heldout = None
            if (qdir / "heldout.npz").exists():
                heldout = teacher.label(ds, QuerySet.load(qdir / "heldout.npz", dataset=ds), rng)
        train.save(folder / "train.npz")
        info = {"teacher": teacher_spec, "train": _label_counts(train.labels)}
        if heldout is not None:
            heldout.save(folder / "heldout.npz")
            info["heldout"] = _label_counts(heldout.labels)
        return info

    return stages.run("teacher", inputs, run)


def _label_counts(labels: np.ndarray) -> dict[str, int]:
    from ptrl.data.preferences import SKIP

    y = np.asarray(labels)
    return {"first": int((y == 0).sum()), "second": int((y == 1).sum()), "equal": int((y == 0.5).sum()),
            "skipped": int((y == SKIP).sum())}


def _reward_overrides(config: PipelineConfig, method: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """[reward.<method>] may hold two tables: `model` (architecture) and `train` (TrainConfig fields)."""
    table = dict(getattr(config.reward, method))
    unknown = [k for k in table if k not in ("model", "train")]
    if unknown:
        raise ConfigError("unknown key", field=f"reward.{method}.{unknown[0]}", found=repr(unknown[0]),
                          expected="'model' or 'train' (tables of overrides)")
    for k in ("model", "train"):
        if not isinstance(table.get(k, {}), Mapping):
            raise ConfigError("wrong type", field=f"reward.{method}.{k}", found=repr(table[k]), expected="a table")
    return dict(table.get("model", {})), dict(table.get("train", {}))


def _reward_stage(config: PipelineConfig, stages: Stages, method: str, seed: int, teacher_key: str,
                  dataset: Callable[[], Any], progress: bool = False) -> dict[str, Any]:
    """Train one reward model (PT / MR / NMR) on the teacher's labels; score the held-out queries."""
    model_over, train_over = _reward_overrides(config, method)
    inputs = {"teacher": teacher_key, "method": method, "seed": seed, "preset": config.reward.preset,
              "model": model_over, "train": train_over}
    tdir = stages.run_dir / "teacher"

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        from ptrl.analysis.segments import score_segments
        from ptrl.checkpoint import load_reward_model
        from ptrl.data.preferences import PreferenceSet
        from ptrl.training.loss import preference_metrics

        ds = dataset()
        prefs = PreferenceSet.load(tdir / "train.npz", dataset=ds)
        model, train_config = _build_reward_model(config.reward.preset, method, ds, seed, model_over, train_over)
        if "progress" not in train_over:  # not part of the key: it changes nothing the stage produces
            train_config = train_config.replace(progress=progress)
        result = _train(model, prefs, ds, train_config, folder / "train", seed, resume)
        info: dict[str, Any] = {"checkpoint": str(Path(result.best_checkpoint).relative_to(stages.run_dir)),
                                "metrics_csv": str((folder / "train" / "metrics.csv").relative_to(stages.run_dir)),
                                "best_epoch": result.best_epoch, "steps": result.steps, "epochs": result.epochs,
                                "train_seconds": round(result.wall_time_s, 2),
                                "best_metrics": _plain(result.best_metrics),
                                "final_metrics": _plain(result.final_metrics)}
        if (tdir / "heldout.npz").exists():
            held = PreferenceSet.load(tdir / "heldout.npz", dataset=ds)
            best = load_reward_model(result.best_checkpoint)
            clip = train_config.clip_actions
            s0 = score_segments(best, ds, held.starts_0, held.segment_length, clip_actions=clip).score
            s1 = score_segments(best, ds, held.starts_1, held.segment_length, clip_actions=clip).score
            np.savez(folder / "heldout_scores.npz", score_0=s0, score_1=s1, labels=held.labels)
            m = preference_metrics(s0, s1, held.labels)
            info.update(heldout_accuracy=m["accuracy"], heldout_loss=m["loss"], heldout_ece=m["ece"],
                        heldout_n=m["n_nontie"], heldout_tie_share=m["tie_share"],
                        heldout_loss_nontie=m["loss_nontie"])
        return info

    return stages.run(f"reward/{method}/seed{seed}", inputs, run)


def _plain(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if isinstance(v, (int, float, str, bool, type(None)))}


def _build_reward_model(preset_name: str, method: str, ds: Any, seed: int, model_over: dict[str, Any],
                        train_over: dict[str, Any]) -> tuple[Any, Any]:
    """The preset's freshly initialised model (init drawn from `seed`) and TrainConfig, with overrides."""
    import torch

    from ptrl.training.config import TrainConfig
    from ptrl.training.presets import get_preset

    try:
        preset = get_preset(method, preset_name)
    except ConfigError as exc:
        raise ConfigError(str(exc), field="reward.preset") from None
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(train_over) - names)
    if unknown:
        raise ConfigError("unknown key", field=f"reward.{method}.train.{unknown[0]}", found=repr(unknown[0]),
                          expected=f"a TrainConfig field: {sorted(names)}")
    train_config = preset.train.replace(**train_over)
    generator = torch.Generator().manual_seed(int(seed))
    try:
        model = preset.build(ds.observation_dim, ds.action_dim, generator=generator, **model_over)
    except TypeError as exc:
        raise ConfigError(f"bad model override ({exc})", field=f"reward.{method}.model",
                          found=sorted(model_over)) from None
    return model, train_config


def _train(model: Any, prefs: Any, ds: Any, train_config: Any, out_dir: Path, seed: int, resume: bool) -> Any:
    from ptrl.training import train_reward_model

    return train_reward_model(model, prefs, ds, train_config, out_dir, seed=seed, resume=resume)


def _relabel_stage(config: PipelineConfig, stages: Stages, method: str, seed: int, ref: _DatasetRef,
                   reward_done: Mapping[str, Any] | None, task: Any, dataset: Callable[[], Any]) -> dict[str, Any]:
    """Rewards IQL trains on: the model's relabelled r̂ (normalised per domain), or the task reward."""
    r = config.relabel
    inputs: dict[str, Any] = {"dataset": ref.fingerprint, "method": method, "domain": task.domain,
                              "max_episode_steps": task.max_episode_steps}
    if reward_done is not None:
        inputs.update(reward=reward_done["key"], **dataclasses.asdict(r))

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        ds = dataset()
        t0 = time.perf_counter()
        if reward_done is None:
            rewards = _task_reward(ds, task)
            how = "task reward, standard IQL normalisation"
        else:
            from ptrl.checkpoint import load_reward_model

            ckpt = stages.run_dir / reward_done["info"]["checkpoint"]
            model = load_reward_model(ckpt)
            rewards = _relabel(model, ds, r, ckpt, config.queries.segment_length, stages.run_dir / "cache")
            rewards = _normalize(rewards, ds, task, r.normalize)
            how = f"relabelled ({r.mode}{', diff' if r.diff else ''}), normalised: {r.normalize}"
        seconds = time.perf_counter() - t0
        rewards = np.asarray(rewards, dtype=np.float32)
        np.save(folder / "rewards.npy", rewards)
        corr = float(np.corrcoef(rewards, ds.rewards)[0, 1]) if rewards.std() > 0 and ds.rewards.std() > 0 else None
        return {"rewards": "rewards.npy", "how": how, "seconds": round(seconds, 2),
                "transitions_per_s": round(len(ds) / max(seconds, 1e-9), 1),
                "mean": float(rewards.mean()), "std": float(rewards.std()), "min": float(rewards.min()),
                "max": float(rewards.max()), "corr_with_task_reward": corr}

    return stages.run(f"relabel/{method}/seed{seed}", inputs, run)


def _relabel(model: Any, ds: Any, r: RelabelConfig, checkpoint: Path, segment_length: int,
             cache_dir: Path) -> np.ndarray:
    """r̂ per transition; the window defaults to the model's training segment length (paper §4)."""
    from ptrl.relabel import relabel, window_from_checkpoint

    window = r.window or window_from_checkpoint(checkpoint) or segment_length
    return relabel(model, ds, window, mode=r.mode, diff=r.diff, cache_dir=cache_dir)


def _normalize(rewards: np.ndarray, ds: Any, task: Any, method: str) -> np.ndarray:
    from ptrl.relabel import normalize

    return normalize(rewards, ds, task.domain, max_episode_steps=task.max_episode_steps, method=method)


def _task_reward(ds: Any, task: Any) -> np.ndarray:
    """The paper's reference column: true rewards as the standard IQL scripts scale them (§4.2).

    Locomotion r / (R_max − R_min) · 1000 (no +0.5: that offset is for learned rewards only);
    AntMaze r − 1; Adroit and robomimic unchanged.
    """
    from ptrl.relabel.normalize import normalize

    if task.domain in ("locomotion", "maze2d"):
        return normalize(ds.rewards, ds, "locomotion", max_episode_steps=1000, method="official", final=False)
    if task.domain == "antmaze":
        return (ds.rewards - 1.0).astype(np.float32)
    return ds.rewards.astype(np.float32)


def _iql_stage(config: PipelineConfig, stages: Stages, method: str, seed: int, relabel_done: Mapping[str, Any],
               task: Any, dataset: Callable[[], Any], progress: bool = False) -> dict[str, Any]:
    """Train IQL on the dataset with the relabelled rewards; keeps the evaluation curve."""
    c = config.iql
    inputs = {"relabel": relabel_done["key"], "seed": seed, "task": task.name, **dataclasses.asdict(c)}
    rdir = stages.run_dir / f"relabel/{method}/seed{seed}"

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        ds = dataset().with_rewards(np.load(rdir / "rewards.npy"))
        return _train_iql(ds, task, c, seed, folder, resume, progress)

    return stages.run(f"iql/{method}/seed{seed}", inputs, run)


def _train_iql(ds: Any, task: Any, c: IQLStageConfig, seed: int, folder: Path, resume: bool,
               progress: bool) -> dict[str, Any]:
    from ptrl.rl.iql import IQLConfig, train_iql

    try:
        iql_config = IQLConfig.for_domain(task.domain, **{**c.overrides, "max_steps": c.steps})
    except TypeError as exc:
        raise ConfigError(f"unknown IQL option ({exc})", field="iql.overrides", found=sorted(c.overrides),
                          expected="IQLConfig fields") from None
    evaluate_during = c.eval_episodes > 0
    result = train_iql(ds, iql_config, task=task if evaluate_during else None, out_dir=folder, seed=seed,
                       eval_every=c.eval_interval if evaluate_during else None, eval_episodes=c.eval_episodes,
                       resume=resume, progress=progress)
    final = result.final or {}
    return {"policy": ".", "curve": "eval.csv", "steps": result.steps, "resumed_from": result.resumed_from,
            "evaluations": len(result.evaluations),
            "last_eval_normalized": final.get("normalized_mean"), "last_eval_return": final.get("return_mean")}


def _evaluate_stage(config: PipelineConfig, stages: Stages, method: str, seed: int, iql_done: Mapping[str, Any],
                    task: Any) -> dict[str, Any]:
    """The final score: N deterministic episodes of the trained policy in the real environment."""
    e = config.evaluate
    inputs = {"iql": iql_done["key"], **dataclasses.asdict(e), "seed_used": e.seed + seed}
    idir = stages.run_dir / f"iql/{method}/seed{seed}"

    def run(folder: Path, resume: bool) -> dict[str, Any]:
        return _evaluate(idir, task, e.episodes, e.seed + seed, folder)

    return stages.run(f"evaluate/{method}/seed{seed}", inputs, run)


def _evaluate(iql_dir: Path, task: Any, episodes: int, seed: int, folder: Path) -> dict[str, Any]:
    from ptrl.rl.evaluate import evaluate
    from ptrl.rl.iql import load_policy

    policy, _ = load_policy(iql_dir)
    res = evaluate(policy, task, episodes=episodes, seed=seed)
    return {k: (list(map(float, v)) if isinstance(v, (list, tuple, np.ndarray)) else v) for k, v in res.items()
            if isinstance(v, (int, float, str, bool, type(None), list, tuple, np.ndarray))}

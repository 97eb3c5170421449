"""The files of a pipeline run folder, named in one place: the pipeline writes them, the report reads them.

    run.json                           resolved config, seeds, package versions, data fingerprints
    dataset/done.json                  the dataset's fingerprint and summary (collected data lives here)
    queries/{train,heldout}.npz        the training and held-out queries
    teacher/{train,heldout}.npz        the teacher's PreferenceSets
    reward/<m>/seed<k>/                train/ (checkpoints, metrics.csv), heldout_scores.npz
    relabel/<m>/seed<k>/rewards.npy    the normalised rewards IQL trains on
    iql/<m>/seed<k>/                   IQL policy and its evaluation curve (eval.csv)
    evaluate/<m>/seed<k>/              the final evaluation (in done.json)
    results.md, results.csv, results_all.csv, report.html
    cache/                             relabelling caches shared by the chains

Every stage folder ends with a `done.json` (docs/pipeline.md, "Resuming"); `RunLayout.done` reads it.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from ptrl.data import load_dataset
from ptrl.data.episodes import EpisodeDataset
from ptrl.errors import DataError

#: Stages run once per job, and stages run once per (method, seed) chain, in order.
SHARED_STAGES = ("dataset", "queries", "teacher")
CHAIN_STAGES = ("reward", "relabel", "iql", "evaluate")


@dataclasses.dataclass(frozen=True)
class DatasetRef:
    """How any process gets the run's dataset: a file, a flattening and the expected fingerprint."""

    path: str
    flatten: str
    fingerprint: str

    def load(self) -> EpisodeDataset:
        """Load the dataset and refuse it if it is not the one the run's stages were computed from."""
        ds = load_dataset(self.path, flatten=self.flatten)
        if self.fingerprint and ds.fingerprint != self.fingerprint:
            raise DataError("the dataset changed since this run used it; start a new RUN_DIR or delete "
                            "RUN_DIR/dataset to redo every stage", file=self.path, field="fingerprint",
                            found=ds.fingerprint[:16] + "…", expected=self.fingerprint[:16] + "…")
        return ds


@dataclasses.dataclass(frozen=True)
class RunLayout:
    """Paths inside one run folder (see the module docstring for the tree)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def manifest(self) -> Path:
        return self.root / "run.json"

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    @property
    def report(self) -> Path:
        return self.root / "report.html"

    @property
    def results_md(self) -> Path:
        return self.root / "results.md"

    @property
    def results_csv(self) -> Path:
        return self.root / "results.csv"

    @property
    def results_all_csv(self) -> Path:
        return self.root / "results_all.csv"

    def stage_name(self, stage: str, method: str | None = None, seed: int | None = None) -> str:
        """'teacher', or 'reward/pt/seed0' for a chain stage: the name done.json and the logs use."""
        if stage in CHAIN_STAGES:
            if method is None or seed is None:
                raise ValueError(f"stage {stage!r} belongs to a (method, seed) chain: give both")
            return f"{stage}/{method}/seed{seed}"
        return stage

    def stage(self, stage: str, method: str | None = None, seed: int | None = None) -> Path:
        return self.root / self.stage_name(stage, method, seed)

    def done(self, stage: str, method: str | None = None, seed: int | None = None) -> dict[str, Any] | None:
        """The stage's done.json, or None when the stage has not finished (or the file is unreadable)."""
        try:
            return json.loads((self.stage(stage, method, seed) / "done.json").read_text())
        except (OSError, ValueError):
            return None

    def queries(self, split: str) -> Path:
        return self.root / "queries" / f"{split}.npz"

    def labels(self, split: str) -> Path:
        return self.root / "teacher" / f"{split}.npz"

    def reward_train(self, method: str, seed: int) -> Path:
        return self.stage("reward", method, seed) / "train"

    def heldout_scores(self, method: str, seed: int) -> Path:
        return self.stage("reward", method, seed) / "heldout_scores.npz"

    def rewards(self, method: str, seed: int) -> Path:
        return self.stage("relabel", method, seed) / "rewards.npy"

    def read_manifest(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.manifest.read_text())
        except (OSError, ValueError):
            return None

    def dataset_ref(self, manifest: dict[str, Any] | None = None) -> DatasetRef | None:
        """The dataset recorded in run.json (None before the dataset stage has run)."""
        manifest = manifest if manifest is not None else self.read_manifest()
        fp = (manifest or {}).get("fingerprints") or {}
        if not fp.get("dataset_path"):
            return None
        flatten = (manifest or {}).get("config", {}).get("dataset", {}).get("flatten", "none")
        return DatasetRef(fp["dataset_path"], flatten, fp.get("dataset", ""))

"""Which segment pairs to ask about: uniform, or the most uncertain of a uniform pool (B-Pref)."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ptrl.data.episodes import EpisodeDataset
from ptrl.data.queries import QuerySet
from ptrl.errors import ConfigError
from ptrl.rl.pebble.config import SAMPLERS
from ptrl.training.active import disagreement_scores, entropy_scores, preference_probs, top_indices
from ptrl.training.ensemble import RewardEnsemble

# The scores are shared with the offline pipeline's query rounds (`ptrl.training.active`); kept importable here.
__all__ = ["disagreement_scores", "entropy_scores", "preference_probs", "sample_pairs", "select_queries",
           "top_indices", "valid_starts"]


def valid_starts(dataset: EpisodeDataset, segment_length: int, min_row: int = 0) -> np.ndarray:
    """Rows r ≥ min_row whose segment [r, r+H) stays inside r's episode."""
    rows = np.arange(len(dataset), dtype=np.int64)
    ends = dataset.episode_ends[dataset.episode_index]
    return rows[(rows + segment_length <= ends) & (rows >= min_row)]


def sample_pairs(dataset: EpisodeDataset, num: int, segment_length: int, rng: np.random.Generator,
                 min_row: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`num` pairs of segment starts, each uniform over the valid starts (independent segments)."""
    ok = valid_starts(dataset, segment_length, min_row)
    if ok.size == 0:
        raise ConfigError("no segment of this length fits in the replay buffer", field="segment_length",
                          found=segment_length, expected=f"episodes longer than H from row {min_row} on")
    return ok[rng.integers(0, ok.size, num)], ok[rng.integers(0, ok.size, num)]


def select_queries(sampler: str, ensemble: RewardEnsemble | None, dataset: EpisodeDataset, num: int,
                   segment_length: int, rng: np.random.Generator, *, pool_factor: int = 10,
                   min_row: int = 0, metadata: Mapping[str, Any] | None = None) -> QuerySet:
    """M queries: uniform, or the top M of pool_factor·M uniform candidates by ensemble
    disagreement / entropy (B-Pref's `disagreement_sampling` / `entropy_sampling`)."""
    if sampler not in SAMPLERS:
        raise ConfigError("unknown query sampler", field="sampler", found=repr(sampler), expected=SAMPLERS)
    meta: dict[str, Any] = {"sampler": sampler, "min_row": int(min_row), **dict(metadata or {})}
    if sampler == "uniform":
        s0, s1 = sample_pairs(dataset, num, segment_length, rng, min_row)
    else:
        if ensemble is None:
            raise ConfigError("this sampler needs the reward ensemble", field="sampler", found=sampler)
        c0, c1 = sample_pairs(dataset, num * pool_factor, segment_length, rng, min_row)
        probs = preference_probs(ensemble.segment_scores(dataset, c0), ensemble.segment_scores(dataset, c1))
        scores = disagreement_scores(probs) if sampler == "disagreement" else entropy_scores(probs)
        keep = top_indices(scores, num)
        s0, s1 = c0[keep], c1[keep]
        meta.update(pool=int(num * pool_factor), score_mean_selected=float(scores[keep].mean()),
                    score_mean_pool=float(scores.mean()))
    return QuerySet(s0, s1, segment_length, dataset_fingerprint=dataset.fingerprint, metadata=meta)

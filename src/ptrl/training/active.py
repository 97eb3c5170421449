"""Which segment pairs to ask a teacher about next, given reward models trained on the labels so far.

Online (PEBBLE, `ptrl.rl.pebble.queries`) and offline (the pipeline's rounds, `ptrl.pipeline.rounds`)
share these scores, so both rank a candidate pool the same way:

- "disagreement": std over the ensemble of P(σ¹ ≻ σ⁰) (B-Pref's `disagreement_sampling`);
- "entropy": binary entropy of the ensemble-mean P(σ¹ ≻ σ⁰);
- "importance": PT's importance weights w_t. A pair scores high when the models cannot tell its two
  segments apart (entropy of the mean) AND each segment's weight concentrates on one event (1 − the
  normalised entropy of w): the teacher is asked to compare two decisive events, not two stretches of
  uneventful motion;
- "importance-cut": every candidate segment is re-cut so that its highest-weight step sits in the
  middle (the event in full view), then the re-cut pairs are ranked by entropy;
- "uniform": the pool's first pairs (the pool is drawn uniformly).

`diversity` > 0 keeps the top `diversity · num` pairs by score and picks `num` of them by greedy
k-center on segment-pair embeddings, with the already labelled pairs as the initial centres (B-Pref's
`kcenter_*_sampling`). MR and NMR have no importance weights: the weight samplers refuse them.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ptrl.data.episodes import EpisodeDataset
from ptrl.data.queries import segment_arrays
from ptrl.errors import ConfigError

__all__ = ["SAMPLERS", "WEIGHT_SAMPLERS", "MemberOutputs", "Selection", "disagreement_scores", "entropy_scores",
           "importance_scores", "kcenter_greedy", "member_outputs", "pair_embeddings", "preference_probs",
           "rank_pairs", "recut_starts", "select_pairs", "top_indices", "weight_concentration"]

SAMPLERS = ("uniform", "disagreement", "entropy", "importance", "importance-cut")
#: Samplers that read PT's importance weights (a model with preference attention).
WEIGHT_SAMPLERS = ("importance", "importance-cut")


# ---------------------------------------------------------------------- scores
def preference_probs(score_0: np.ndarray, score_1: np.ndarray) -> np.ndarray:
    """P(σ¹ ≻ σ⁰) = sigmoid(ℓ¹ − ℓ⁰), elementwise over (E, P) member scores."""
    return 1.0 / (1.0 + np.exp(-(np.asarray(score_1, np.float64) - np.asarray(score_0, np.float64))))


def disagreement_scores(probs: np.ndarray) -> np.ndarray:
    """(P,) std over the ensemble (axis 0) of each pair's preference probability (B-Pref disagreement)."""
    return np.asarray(probs, np.float64).std(axis=0)


def entropy_scores(probs: np.ndarray) -> np.ndarray:
    """(P,) binary entropy of the ensemble-mean preference probability. (B-Pref's code averages the
    members' entropies instead; the entropy of the mean also counts disagreement as uncertainty.)"""
    p = np.clip(np.asarray(probs, np.float64).mean(axis=0), 1e-12, 1 - 1e-12)
    return -(p * np.log(p) + (1 - p) * np.log(1 - p))


def weight_concentration(weights: np.ndarray) -> np.ndarray:
    """(...,) 1 − H(w)/log H over the last axis: 0 for uniform weights, 1 for all weight on one step."""
    w = np.asarray(weights, np.float64)
    h = w.shape[-1]
    if h < 2:
        return np.zeros(w.shape[:-1])
    w = np.clip(w / np.maximum(w.sum(axis=-1, keepdims=True), 1e-12), 1e-12, 1.0)
    return np.clip(1.0 + (w * np.log(w)).sum(axis=-1) / np.log(h), 0.0, 1.0)


def importance_scores(probs: np.ndarray, weights_0: np.ndarray, weights_1: np.ndarray) -> np.ndarray:
    """(P,) entropy of the mean prediction × the members' mean of c(w⁰)·c(w¹) (c: `weight_concentration`);
    probs (E, P), weights (E, P, H)."""
    both = (weight_concentration(weights_0) * weight_concentration(weights_1)).mean(axis=0)
    return entropy_scores(probs) * both


def top_indices(scores: np.ndarray, num: int) -> np.ndarray:
    """Indices of the `num` highest scores, highest first (ties: the earlier candidate)."""
    return np.argsort(-np.asarray(scores), kind="stable")[:num]


# ---------------------------------------------------------------------- models
@dataclasses.dataclass(frozen=True)
class MemberOutputs:
    """What E reward models say about M segments: scores (E, M) and PT's weights (E, M, H), else None."""

    scores: np.ndarray
    weights: np.ndarray | None = None


@torch.inference_mode()
def member_outputs(models: Sequence[torch.nn.Module], dataset: EpisodeDataset, starts: np.ndarray,
                   segment_length: int, *, clip_actions: float | None = 0.999, batch_size: int = 256) -> MemberOutputs:
    """Run every model (eval mode, on its own device) on the segments [start, start + H), fed as the
    trainer feeds them (timesteps 1..H, no padding, actions clipped)."""
    starts = np.asarray(starts, np.int64).reshape(-1)
    scores = np.empty((len(models), starts.size))
    weights: list[np.ndarray | None] = []
    for e, model in enumerate(models):
        was_training = model.training
        model.eval()
        dev = next(model.parameters()).device
        w_e: list[np.ndarray] = []
        try:
            for i in range(0, starts.size, batch_size):
                seg = segment_arrays(dataset, starts[i:i + batch_size], segment_length)
                act = seg["actions"] if clip_actions is None else np.clip(seg["actions"], -clip_actions, clip_actions)
                out = model(torch.as_tensor(seg["observations"], dtype=torch.float32, device=dev),
                            torch.as_tensor(act, dtype=torch.float32, device=dev),
                            torch.as_tensor(seg["timesteps"], dtype=torch.long, device=dev), None)
                scores[e, i:i + batch_size] = out.score.float().cpu().numpy()
                if out.weights is not None:
                    w_e.append(out.weights.float().cpu().numpy())
        finally:
            model.train(was_training)
        weights.append(np.concatenate(w_e) if w_e and starts.size else None)
    has = bool(weights) and all(w is not None for w in weights)  # one member without weights: none
    return MemberOutputs(scores, np.stack(weights) if has else None)  # type: ignore[arg-type]


def recut_starts(dataset: EpisodeDataset, starts: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(M,) new starts that put each segment's highest-weight step (weights (M, H)) in the middle,
    moved as little as needed to stay inside the segment's episode."""
    starts = np.asarray(starts, np.int64)
    h = np.asarray(weights).shape[-1]
    peak = np.argmax(weights, axis=-1)
    ep = dataset.episode_index[starts]
    lo, hi = dataset.episode_starts[ep], dataset.episode_ends[ep] - h
    return np.clip(starts + peak - h // 2, lo, hi).astype(np.int64)


def pair_embeddings(dataset: EpisodeDataset, starts_0: np.ndarray, starts_1: np.ndarray,
                    segment_length: int) -> np.ndarray:
    """(P, 4·(ds + da)) per-pair features for k-center: mean and std over time of each segment's
    observation-action rows, σ⁰'s then σ¹'s (B-Pref uses the raw flattened segments)."""
    def feats(starts: np.ndarray) -> np.ndarray:
        seg = segment_arrays(dataset, starts, segment_length)
        x = np.concatenate([seg["observations"], seg["actions"]], axis=-1).astype(np.float64)
        return np.concatenate([x.mean(axis=1), x.std(axis=1)], axis=-1)

    return np.concatenate([feats(starts_0), feats(starts_1)], axis=-1)


def kcenter_greedy(points: np.ndarray, k: int, centers: np.ndarray | None = None) -> np.ndarray:
    """Indices of `k` points chosen farthest-first: each pick maximises its distance to the nearest
    centre so far (`centers`: already chosen points, e.g. labelled pairs; none: start at point 0)."""
    x = np.asarray(points, np.float64)
    k = min(int(k), len(x))
    if k <= 0:
        return np.empty(0, np.int64)
    if centers is not None and len(centers):
        c = np.asarray(centers, np.float64)
        nearest = np.sqrt(((x[:, None, :] - c[None, :, :]) ** 2).sum(-1)).min(axis=1)
        chosen: list[int] = []
    else:
        chosen = [0]
        nearest = np.sqrt(((x - x[0]) ** 2).sum(-1))
    while len(chosen) < k:
        nearest[chosen] = -np.inf  # never pick a point twice (duplicates sit at distance 0 too)
        i = int(np.argmax(nearest))
        chosen.append(i)
        nearest = np.minimum(nearest, np.sqrt(((x - x[i]) ** 2).sum(-1)))
    return np.asarray(chosen, np.int64)


# ---------------------------------------------------------------------- selection
def rank_pairs(sampler: str, out_0: MemberOutputs, out_1: MemberOutputs) -> np.ndarray:
    """(P,) the sampler's score of each pair (higher: ask first); "uniform" scores all pairs 0."""
    if sampler not in SAMPLERS:
        raise ConfigError("unknown query sampler", field="queries.sampler", found=repr(sampler), expected=SAMPLERS)
    probs = preference_probs(out_0.scores, out_1.scores)
    if sampler == "uniform":
        return np.zeros(probs.shape[1])
    if sampler == "disagreement":
        if probs.shape[0] < 2:
            raise ConfigError("disagreement needs an ensemble of at least two reward models",
                              field="queries.members", found=probs.shape[0], expected=">= 2")
        return disagreement_scores(probs)
    if sampler == "entropy" or sampler == "importance-cut":  # importance-cut: ranked after re-cutting
        return entropy_scores(probs)
    if out_0.weights is None or out_1.weights is None:
        raise ConfigError("this sampler reads PT's importance weights; the reward model has none (MR, NMR, or PT "
                          "without preference attention)", field="queries.sampler", found=sampler,
                          expected=f"a sampler not in {WEIGHT_SAMPLERS}, or PT as the selector")
    return importance_scores(probs, out_0.weights, out_1.weights)


@dataclasses.dataclass(frozen=True)
class Selection:
    """The chosen pairs, their scores, and how they compare with the pool (for the stage's info)."""

    starts_0: np.ndarray
    starts_1: np.ndarray
    scores: np.ndarray  # (num,) the chosen pairs' scores
    pool_scores: np.ndarray  # (P,) every candidate's score

    def summary(self) -> dict[str, Any]:
        return {"pool": int(self.pool_scores.size), "selected": int(self.scores.size),
                "score_mean_selected": float(self.scores.mean()) if self.scores.size else None,
                "score_mean_pool": float(self.pool_scores.mean()) if self.pool_scores.size else None}


def select_pairs(sampler: str, models: Sequence[torch.nn.Module], dataset: EpisodeDataset, cand_0: np.ndarray,
                 cand_1: np.ndarray, num: int, segment_length: int, *, diversity: int = 0,
                 labelled: tuple[np.ndarray, np.ndarray] | None = None,
                 clip_actions: float | None = 0.999) -> Selection:
    """`num` of the candidate pairs (cand_0[i], cand_1[i]): the top by the sampler's score, or with
    `diversity` > 0 a k-center choice among the top `diversity · num` (module docstring)."""
    if sampler not in SAMPLERS:
        raise ConfigError("unknown query sampler", field="queries.sampler", found=repr(sampler), expected=SAMPLERS)
    c0, c1 = np.asarray(cand_0, np.int64), np.asarray(cand_1, np.int64)
    if num > c0.size:
        raise ConfigError("the candidate pool is smaller than the number of queries to pick", field="queries.pool",
                          found=c0.size, expected=f">= {num}")
    if sampler == "uniform":
        scores = np.zeros(c0.size)
    else:
        if not models:
            raise ConfigError("this sampler needs trained reward models", field="queries.sampler", found=sampler)
        out0, out1 = (member_outputs(models, dataset, c, segment_length, clip_actions=clip_actions) for c in (c0, c1))
        if sampler == "importance-cut":
            if out0.weights is None or out1.weights is None:
                rank_pairs("importance", out0, out1)  # raises the weights error
            c0, c1 = recut_starts(dataset, c0, out0.weights.mean(0)), recut_starts(dataset, c1, out1.weights.mean(0))
            out0, out1 = (member_outputs(models, dataset, c, segment_length, clip_actions=clip_actions)
                          for c in (c0, c1))
        scores = rank_pairs(sampler, out0, out1)
    order = top_indices(scores, max(num, int(diversity) * num) if diversity > 0 else num)
    if diversity > 0:
        emb = pair_embeddings(dataset, c0[order], c1[order], segment_length)
        old = None if labelled is None or not len(labelled[0]) else pair_embeddings(dataset, *labelled, segment_length)
        both = emb if old is None else np.concatenate([emb, old])
        mu, sd = both.mean(0), both.std(0) + 1e-8  # one scale for every feature
        order = order[kcenter_greedy((emb - mu) / sd, num, None if old is None else (old - mu) / sd)]
    return Selection(c0[order], c1[order], scores[order], scores)

"""The preference loss and the metrics the trainer logs.

Labels follow `ptrl.data.preferences`: y = 1 means the SECOND segment σ¹ is preferred, y = 0 the first
(σ⁰), y = 0.5 a tie, y = SKIP (−1) a skipped query that carries no information.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

#: Label value of a skipped query (same constant as `ptrl.data.preferences.SKIP`).
SKIP = -1.0
#: Number of equal-width probability bins for the expected calibration error.
ECE_BINS = 10


def preference_targets(labels: torch.Tensor) -> torch.Tensor:
    """(B,) labels y → (B, 2) soft targets [1 − y, y]; (B, 2) targets pass through unchanged."""
    if labels.ndim == 2:
        return labels
    return torch.stack([1.0 - labels, labels], dim=-1)


def preference_loss(
    score_0: torch.Tensor, score_1: torch.Tensor, labels: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    """Soft-label cross-entropy of the Bradley–Terry model over the two segment scores.

    score_0, score_1: (B,) segment scores ℓ(σ⁰), ℓ(σ¹). labels: (B,) y or (B, 2) targets.
    Loss per pair: −Σ_j y_j log softmax([ℓ⁰, ℓ¹])_j, as `jax_utils.cross_ent_loss` in the official
    code; a tie [0.5, 0.5] is just a soft target. Skipped pairs (y = SKIP) are excluded: the mean runs
    over the remaining pairs (0 when none remain, so an all-skipped batch gives no gradient).
    """
    logits = torch.stack([score_0, score_1], dim=-1)  # (B, 2)
    if labels.ndim == 1:
        keep = labels != SKIP
        targets = preference_targets(torch.where(keep, labels, torch.zeros_like(labels)))
    else:
        keep = torch.ones(labels.shape[0], dtype=torch.bool, device=labels.device)
        targets = labels
    per_pair = -(targets.to(logits.dtype) * F.log_softmax(logits, dim=-1)).sum(-1)  # (B,)
    per_pair = per_pair * keep
    if reduction == "none":
        return per_pair
    if reduction == "sum":
        return per_pair.sum()
    return per_pair.sum() / keep.sum().clamp_min(1)


def preference_metrics(score_0: np.ndarray, score_1: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """Loss, accuracy on non-tie labels and ECE for one set of pairs (skipped pairs ignored).

    Ties are counted honestly: `accuracy` is over non-ties only (a tie has no right side), `tie_share`
    says how many labels that leaves out, `loss` is the preference loss over all labels (a model that
    predicts 0.5 for a tie gets that tie's minimum, log 2), and `loss_nontie` / `loss_tie` split it.

    `prob` is P(σ¹ ≻ σ⁰) = sigmoid(ℓ¹ − ℓ⁰). Accuracy counts a non-tie pair as right when the model
    prefers the labelled segment (prob > 0.5 for y = 1, < 0.5 for y = 0; exactly 0.5 counts half).
    ECE bins prob into 10 equal-width bins and averages |mean prob − mean y| weighted by bin size; ties
    enter with outcome 0.5 because 0.5 is what the loss asks the model to predict for them.
    """
    s0 = np.asarray(score_0, dtype=np.float64)
    s1 = np.asarray(score_1, dtype=np.float64)
    y = np.asarray(labels, dtype=np.float64)
    keep = y != SKIP
    s0, s1, y = s0[keep], s1[keep], y[keep]
    n = int(y.size)
    if n == 0:
        return {"loss": float("nan"), "accuracy": float("nan"), "ece": float("nan"), "n": 0, "n_nontie": 0,
                "tie_share": float("nan"), "loss_nontie": float("nan"), "loss_tie": float("nan")}
    d = s1 - s0
    # log softmax of [s0, s1]: log p1 = −softplus(−d), log p0 = −softplus(d)
    per_pair = (1 - y) * np.logaddexp(0.0, d) + y * np.logaddexp(0.0, -d)
    loss = float(np.mean(per_pair))
    prob = 0.5 * (1.0 + np.tanh(0.5 * d))  # stable sigmoid
    nontie = (y == 0.0) | (y == 1.0)
    if nontie.any():
        pred = np.where(prob > 0.5, 1.0, np.where(prob < 0.5, 0.0, 0.5))
        hit = np.where(pred == 0.5, 0.5, (pred == y).astype(np.float64))
        accuracy = float(hit[nontie].mean())
    else:
        accuracy = float("nan")
    return {
        "loss": loss,
        "accuracy": accuracy,
        "ece": expected_calibration_error(prob, y),
        "n": n,
        "n_nontie": int(nontie.sum()),
        "tie_share": float(1.0 - nontie.mean()),
        "loss_nontie": float(per_pair[nontie].mean()) if nontie.any() else float("nan"),
        "loss_tie": float(per_pair[~nontie].mean()) if (~nontie).any() else float("nan"),
    }


def expected_calibration_error(prob: np.ndarray, outcome: np.ndarray, bins: int = ECE_BINS) -> float:
    """ECE = Σ_b (n_b / n) · |mean(prob in b) − mean(outcome in b)| over equal-width bins of [0, 1]."""
    prob = np.asarray(prob, dtype=np.float64)
    outcome = np.asarray(outcome, dtype=np.float64)
    if prob.size == 0:
        return float("nan")
    idx = np.minimum((prob * bins).astype(np.int64), bins - 1)  # prob = 1 goes in the last bin
    total = 0.0
    for b in range(bins):
        sel = idx == b
        if sel.any():
            total += sel.sum() * abs(prob[sel].mean() - outcome[sel].mean())
    return float(total / prob.size)

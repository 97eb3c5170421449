"""What a trained reward model says about given segments: score, r̂_t and (PT) w_t.

Used for held-out preference accuracy (pipeline) and for Figure 3 (report). Segments are fed the
way training fed them: timesteps 1..H, no padding, actions clipped as the trainer clips them.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ptrl.data.episodes import EpisodeDataset
from ptrl.data.queries import segment_arrays


@dataclasses.dataclass(frozen=True)
class SegmentOutputs:
    """score (M,) segment score; rewards (M,H) r̂_t; weights (M,H) w_t or None (MR, NMR)."""

    score: np.ndarray
    rewards: np.ndarray
    weights: np.ndarray | None


@torch.inference_mode()
def score_segments(model: torch.nn.Module, dataset: EpisodeDataset, starts: np.ndarray, segment_length: int,
                   *, batch_size: int = 256, clip_actions: float | None = 0.999) -> SegmentOutputs:
    """Run `model` on the segments [start, start + H) of `dataset` in eval mode, in batches.

    clip_actions: the trainer's clipping (official main L144 clips to ±0.999 before segmenting), so
    scores here are the ones the model was trained to produce.
    """
    was_training = model.training
    model.eval()
    dev = next(model.parameters()).device  # the segments go where the model is
    starts = np.asarray(starts, dtype=np.int64).reshape(-1)
    scores, rewards, weights = [], [], []
    try:
        for i in range(0, starts.size, batch_size):
            seg = segment_arrays(dataset, starts[i:i + batch_size], segment_length)
            act = seg["actions"]
            if clip_actions is not None:
                act = np.clip(act, -clip_actions, clip_actions)
            out = model(torch.as_tensor(seg["observations"], dtype=torch.float32, device=dev),  # (B, H, ds)
                        torch.as_tensor(act, dtype=torch.float32, device=dev),  # (B, H, da)
                        torch.as_tensor(seg["timesteps"], dtype=torch.long, device=dev),  # (B, H)
                        None)
            scores.append(out.score.float().cpu().numpy())
            rewards.append(out.rewards.float().cpu().numpy())
            if out.weights is not None:
                weights.append(out.weights.float().cpu().numpy())
    finally:
        model.train(was_training)
    return SegmentOutputs(np.concatenate(scores), np.concatenate(rewards),
                          np.concatenate(weights) if weights else None)

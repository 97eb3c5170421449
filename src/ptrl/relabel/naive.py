"""The reference relabeller: one full forward pass per window, as the official code runs it.

Slow (about 200 windows/s at paper size on 2 cores) and kept as the ground truth the fast paths are
tested against. It runs the model's own `forward` on the left-padded, masked windows in float32; with
`diff=True` it also runs the first H−1 steps of every window, exactly as `use_diff` does.
"""
from __future__ import annotations

import numpy as np
import torch

from ptrl.data.episodes import EpisodeDataset
from ptrl.models.base import RewardModel
from ptrl.relabel.windows import Mode, build_windows, relabel_actions


@torch.no_grad()
def window_rewards(model: RewardModel, windows: dict[str, np.ndarray], batch_size: int = 256) -> np.ndarray:
    """r̂ (B,H) of the model on windows from `build_windows`, times the mask (as the code does)."""
    out = []
    B = windows["mask"].shape[0]
    for s in range(0, B, batch_size):
        sl = slice(s, s + batch_size)
        dev = next(model.parameters()).device
        mask = torch.from_numpy(windows["mask"][sl]).to(dev)
        res = model(*(torch.from_numpy(windows[k][sl]).to(dev) for k in ("observations", "actions", "timesteps")),
                    mask)
        out.append((res.rewards.float() * mask).cpu().numpy())
    return np.concatenate(out, axis=0) if out else np.zeros((0, windows["mask"].shape[1]), np.float32)


def relabel_naive(
    model: RewardModel,
    dataset: EpisodeDataset,
    window: int,
    mode: Mode = "last",
    diff: bool = False,
    *,
    rows: np.ndarray | None = None,
    clip_actions: bool = True,
    batch_size: int = 256,
) -> np.ndarray:
    """Official semantics, full-window forward passes; rewards of `rows` (default all) in order."""
    was_training = model.training
    model.eval()
    try:
        acts = relabel_actions(dataset, clip_actions)
        rows = np.arange(len(dataset), dtype=np.int64) if rows is None else np.asarray(rows, dtype=np.int64)
        out = np.zeros(rows.shape[0], dtype=np.float32)
        step = max(batch_size * 16, 1)
        for s in range(0, rows.shape[0], step):
            r = rows[s:s + step]
            win = build_windows(dataset, window, r, actions=acts)
            out[s:s + step] = _reduce(model, win, mode, diff, batch_size)
        return out
    finally:
        model.train(was_training)


def _reduce(model: RewardModel, win: dict[str, np.ndarray], mode: Mode, diff: bool, batch_size: int) -> np.ndarray:
    r = window_rewards(model, win, batch_size)  # (B, H), zero at pads
    m = win["mask"]
    cur = r[:, -1] if mode == "last" else (r.sum(1) / m.sum(1) if not diff else r.sum(1))
    if not diff:
        return cur
    if r.shape[1] < 2:  # H = 1: the previous window is empty
        return cur
    prev_win = {k: v[:, :-1] for k, v in win.items()}
    rp = window_rewards(model, prev_win, batch_size)
    prev = rp[:, -1] if mode == "last" else rp.sum(1)
    return cur - prev

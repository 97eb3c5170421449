"""A FIFO replay buffer for SAC runs longer than their replay memory (the ant controller's 3M steps).

ptrl's `ReplayBuffer` is append-only because it doubles as a dataset (medium-replay); SB3's SAC
instead overwrites its oldest transitions once `buffer_size` is reached, which this does.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ptrl.errors import CheckpointError
from ptrl.io import atomic_path


class FifoBuffer:
    """obs, act, rew, next_obs, done in a ring of `capacity` rows; `sample` gives SAC's batch dict."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.capacity, self.size, self.pos = int(capacity), 0, 0
        self.obs = np.empty((self.capacity, obs_dim), np.float32)
        self.next_obs = np.empty((self.capacity, obs_dim), np.float32)
        self.act = np.empty((self.capacity, act_dim), np.float32)
        self.rew = np.empty(self.capacity, np.float32)
        self.done = np.empty(self.capacity, np.float32)

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray, done: bool) -> None:
        i = self.pos
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i] = obs, act, rew, next_obs, done
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, size=batch_size)
        return {"obs": torch.from_numpy(self.obs[idx]), "act": torch.from_numpy(self.act[idx]),
                "rew": torch.from_numpy(self.rew[idx]), "next_obs": torch.from_numpy(self.next_obs[idx]),
                "done": torch.from_numpy(self.done[idx])}

    def save(self, path: Path) -> None:
        n = self.size
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, obs=self.obs[:n], next_obs=self.next_obs[:n], act=self.act[:n], rew=self.rew[:n],
                     done=self.done[:n], meta=np.array([self.capacity, self.size, self.pos], np.int64))

    def load(self, path: Path) -> None:
        try:
            z = np.load(path)
            cap, n, pos = (int(x) for x in z["meta"])
            for k in ("obs", "next_obs", "act", "rew", "done"):
                getattr(self, k)[:n] = z[k]
        except (OSError, KeyError, ValueError) as exc:
            raise CheckpointError(f"cannot read the replay buffer ({exc})", file=path) from exc
        if cap != self.capacity:
            raise CheckpointError("replay buffer capacity differs", file=path, field="sac.buffer_size",
                                  found=cap, expected=self.capacity)
        self.size, self.pos = n, pos

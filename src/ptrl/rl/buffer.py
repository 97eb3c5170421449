"""Replay buffer that is also a dataset: transitions in arrival order, with MuJoCo state and
episode boundaries, so SAC's buffer can be exported as a D4RL-style dataset (medium-replay) and its
rewards replaced by a learned reward model (PEBBLE relabelling).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ptrl.data.episodes import EpisodeDataset
from ptrl.errors import CheckpointError, ConfigError
from ptrl.io import atomic_path

_COLUMNS = ("observations", "actions", "rewards", "env_rewards", "next_observations", "terminals",
            "timeouts", "qpos", "qvel", "goals")


class ReplayBuffer:
    """Append-only transition store (no wrap-around: rows stay in arrival order).

    `rewards` is what SAC learns from; `env_rewards` keeps the environment's reward, so relabelling
    (`set_rewards`) never loses the ground truth that datasets and evaluation need.
    qpos / qvel are the state *before* the step. Arrays are allocated lazily by numpy (np.empty does
    not touch memory until rows are written), so a 1M-row buffer costs only what it holds.
    """
    def __init__(self, obs_dim: int, act_dim: int, capacity: int = 1_000_000, *, nq: int = 0, nv: int = 0,
                 goal_dim: int = 0) -> None:
        if capacity <= 0:
            raise ConfigError("buffer capacity must be positive", field="capacity", found=capacity, expected="> 0")
        self.capacity = int(capacity)
        self.obs_dim, self.act_dim, self.nq, self.nv, self.goal_dim = obs_dim, act_dim, nq, nv, goal_dim
        c = self.capacity
        self.observations = np.empty((c, obs_dim), np.float32)
        self.actions = np.empty((c, act_dim), np.float32)
        self.rewards = np.empty(c, np.float32)
        self.env_rewards = np.empty(c, np.float32)
        self.next_observations = np.empty((c, obs_dim), np.float32)
        self.terminals = np.empty(c, bool)
        self.timeouts = np.empty(c, bool)
        self.qpos = np.empty((c, nq), np.float64) if nq else None
        self.qvel = np.empty((c, nv), np.float64) if nv else None
        self.goals = np.empty((c, goal_dim), np.float32) if goal_dim else None
        self.size = 0
        self._starts: list[int] = []
        self._episode_open = False

    # ------------------------------------------------------------------ writing
    def add(self, obs: np.ndarray, act: np.ndarray, reward: float, next_obs: np.ndarray, terminal: bool,
            timeout: bool, *, qpos: np.ndarray | None = None, qvel: np.ndarray | None = None,
            goal: np.ndarray | None = None, env_reward: float | None = None) -> int:
        """Append one transition; returns its row. An episode ends at a terminal or timeout."""
        i = self.size
        if i >= self.capacity:
            raise ConfigError("replay buffer is full", field="capacity", found=self.capacity,
                              expected="a capacity at least the number of environment steps")
        if not self._episode_open:
            self._starts.append(i)
            self._episode_open = True
        self.observations[i] = obs
        self.actions[i] = act
        self.rewards[i] = reward
        self.env_rewards[i] = reward if env_reward is None else env_reward
        self.next_observations[i] = next_obs
        self.terminals[i] = terminal
        self.timeouts[i] = timeout
        if self.qpos is not None:
            self.qpos[i] = qpos
            self.qvel[i] = qvel
        if self.goals is not None:
            self.goals[i] = goal
        self.size = i + 1
        if terminal or timeout:
            self._episode_open = False
        return i

    def end_episode(self) -> None:
        """Close the open episode without a terminal/timeout flag (e.g. a collection was cut)."""
        self._episode_open = False

    def set_rewards(self, rewards: np.ndarray | Callable[[dict[str, np.ndarray]], np.ndarray]) -> None:
        """Replace every stored training reward: an (size,) array or a function of the columns."""
        if callable(rewards):
            rewards = rewards(self.columns())
        rewards = np.asarray(rewards, np.float32).reshape(-1)
        if rewards.shape != (self.size,):
            raise ConfigError("relabelled rewards must have one value per stored transition", field="rewards",
                              found=rewards.shape, expected=(self.size,))
        self.rewards[: self.size] = rewards

    # ------------------------------------------------------------------ reading
    @property
    def episode_starts(self) -> np.ndarray:
        return np.asarray(self._starts, np.int64)

    def __len__(self) -> int:
        return self.size

    def columns(self, end: int | None = None) -> dict[str, np.ndarray]:
        """Views of the filled rows [0, end)."""
        n = self.size if end is None else min(int(end), self.size)
        return {k: getattr(self, k)[:n] for k in _COLUMNS if getattr(self, k) is not None}

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """Uniform minibatch as float32 tensors: obs, act, rew, next_obs, done (terminal only)."""
        idx = rng.integers(0, self.size, size=batch_size)
        return {
            "obs": torch.from_numpy(self.observations[idx]),
            "act": torch.from_numpy(self.actions[idx]),
            "rew": torch.from_numpy(self.rewards[idx]),
            "next_obs": torch.from_numpy(self.next_observations[idx]),
            "done": torch.from_numpy(self.terminals[idx].astype(np.float32)),
        }

    def episode_returns(self, env_reward: bool = True) -> np.ndarray:
        """Returns of the closed episodes (the open one is left out)."""
        starts = self.episode_starts
        ends = np.append(starts[1:], self.size)
        if self._episode_open:
            starts, ends = starts[:-1], ends[:-1]
        r = (self.env_rewards if env_reward else self.rewards)[: self.size].astype(np.float64)
        return np.array([r[s:e].sum() for s, e in zip(starts, ends)])

    def to_dataset(self, end: int | None = None, *, use_relabelled: bool = False,
                   metadata: dict[str, Any] | None = None, action_low: np.ndarray | None = None,
                   action_high: np.ndarray | None = None, source: str = "<replay buffer>"):
        """The rows [0, end) as an `EpisodeDataset` (env rewards unless `use_relabelled`).

        The last row is flagged as a timeout when it does not end an episode itself, as D4RL
        files flag their cut last episode.
        """
        n = self.size if end is None else min(int(end), self.size)
        cols = self.columns(n)
        timeouts = cols["timeouts"].copy()
        if n and not cols["terminals"][n - 1]:
            timeouts[n - 1] = True
        starts = self.episode_starts
        starts = starts[starts < n]
        return EpisodeDataset(
            observations=cols["observations"].copy(), actions=cols["actions"].copy(),
            rewards=(cols["rewards"] if use_relabelled else cols["env_rewards"]).copy(),
            terminals=cols["terminals"].copy(), timeouts=timeouts, episode_starts=starts,
            next_observations=cols["next_observations"].copy(),
            qpos=None if self.qpos is None else cols["qpos"].copy(),
            qvel=None if self.qvel is None else cols["qvel"].copy(),
            goals=None if self.goals is None else cols["goals"].copy(),
            action_low=action_low, action_high=action_high, metadata=dict(metadata or {}), source=source,
        )

    # ------------------------------------------------------------------ checkpoint
    def truncate(self, n: int) -> None:
        """Keep the first n rows, which end at an episode boundary (checkpoints are taken at episode ends)."""
        self.size = int(n)
        self._starts = [s for s in self._starts if s < n]
        self._episode_open = False

    def save(self, path: str | Path) -> None:
        """Atomic .npz of the filled rows and the episode bookkeeping."""
        arrays = {k: v for k, v in self.columns().items()}
        arrays["episode_starts"] = self.episode_starts
        arrays["meta"] = np.array([self.capacity, self.obs_dim, self.act_dim, self.nq, self.nv, self.goal_dim,
                                   int(self._episode_open)], np.int64)
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> ReplayBuffer:
        try:
            z = np.load(path)
            cap, ds, da, nq, nv, dg, open_ = (int(x) for x in z["meta"])
        except (OSError, KeyError, ValueError) as exc:
            raise CheckpointError(f"cannot read replay buffer ({exc})", file=path) from exc
        buf = cls(ds, da, cap, nq=nq, nv=nv, goal_dim=dg)
        n = int(z["observations"].shape[0])
        for k in _COLUMNS:
            if getattr(buf, k) is not None:
                getattr(buf, k)[:n] = z[k]
        buf.size = n
        buf._starts = [int(s) for s in z["episode_starts"]]
        buf._episode_open = bool(open_)
        return buf

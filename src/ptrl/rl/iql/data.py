"""The dataset as IQL trains on it: one float32 table [s | a | r | mask | s'] and the r̂_{t−1} feature."""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ptrl.data.episodes import EpisodeDataset
from ptrl.errors import DataError
from ptrl.rl.iql.config import IQLConfig


# ============================================================================ dataset → transition table
def previous_rewards(dataset: EpisodeDataset, rewards: np.ndarray | None = None) -> np.ndarray:
    """(N,) r̂_{t−1} within each episode, 0 at the episode's first row (paper appendix F)."""
    r = dataset.rewards if rewards is None else np.asarray(rewards, dtype=np.float32)
    if r.shape != (len(dataset),):
        raise DataError("reward array does not match the dataset", field="rewards",
                        found=f"shape {r.shape}", expected=f"({len(dataset)},)")
    prev = np.zeros(len(dataset), dtype=np.float32)
    prev[1:] = r[:-1]
    prev[dataset.episode_starts] = 0.0
    return prev


@dataclasses.dataclass
class TransitionTable:
    """All trainable transitions as one float32 table (M, W) with columns [s | a | r | mask | s'].

    One `index_select` per batch gathers every column, and (s, a) is a contiguous column range, so
    the critic reads it as a view. `rows` maps table rows back to dataset rows.
    """
    table: torch.Tensor   # (M, 2·ds + da + 2)
    rows: np.ndarray      # (M,) dataset row of each table row
    obs_dim: int          # ds, including the r̂_{t−1} feature when augmented
    act_dim: int

    def sample(self, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        """Uniform with replacement, as the official `Dataset.sample` (np.random.randint)."""
        idx = torch.randint(self.table.shape[0], (batch_size,), generator=generator)  # CPU generator: same draws on any device
        return self.table.index_select(0, idx.to(self.table.device, non_blocking=True))  # (B, W)

    def __len__(self) -> int:
        return int(self.table.shape[0])


def transition_table(dataset: EpisodeDataset, config: IQLConfig,
                     feature_rewards: np.ndarray | None = None, device: str | torch.device = "cpu") -> TransitionTable:
    """Build the IQL training table from an episode dataset whose rewards IQL should learn from.

    The rewards are taken wholesale from `dataset.rewards` (the pipeline passes relabelled,
    normalised rewards). s' is `next_observations` when stored, else the next row of the same
    episode; an episode's last row without a stored s' is dropped unless it is terminal (its s' is
    then never read, since mask = 0). With `config.goal_conditioned`, s ⊕ g and s' ⊕ g (g = goals[t]).
    With `config.augment_prev_reward`, (…) ⊕ r̂_{t−1} and
    s' ⊕ r̂_t, where r̂ is `feature_rewards` (default: `dataset.rewards`). The table lives on
    `device` (the whole dataset resident on the GPU: 1M Hopper rows are ~120 MB).
    """
    n = len(dataset)
    obs = dataset.observations
    terminals = dataset.terminals
    last = np.zeros(n, dtype=bool)
    last[dataset.episode_ends - 1] = True
    if dataset.next_observations is not None:
        next_obs = dataset.next_observations
        keep = np.ones(n, dtype=bool)
    else:
        next_obs = np.empty_like(obs)
        next_obs[:-1] = obs[1:]
        next_obs[last] = obs[last]  # only read with mask 0 (terminal rows); the rest are dropped
        keep = ~last | terminals
    rows = np.flatnonzero(keep)
    if rows.size == 0:
        raise DataError("no usable transitions (no next observations and no terminal rows)",
                        file=dataset.source, field="next_observations")
    actions = np.clip(dataset.actions, -config.action_clip, config.action_clip)
    masks = 1.0 - terminals.astype(np.float32)
    rewards = dataset.rewards.astype(np.float32)
    if config.goal_conditioned:
        if dataset.goals is None:
            raise DataError("goal_conditioned IQL needs a dataset with goals", file=dataset.source, field="goals",
                            expected="a goals column (infos/goal)")
        obs = np.concatenate([obs, dataset.goals], axis=1)
        next_obs = np.concatenate([next_obs, dataset.goals], axis=1)  # the goal of this transition
    if config.augment_prev_reward:
        feat = rewards if feature_rewards is None else np.asarray(feature_rewards, dtype=np.float32)
        prev = previous_rewards(dataset, feat)
        obs = np.concatenate([obs, prev[:, None]], axis=1)
        next_obs = np.concatenate([next_obs, feat[:, None]], axis=1)
    cols = [obs[rows], actions[rows], rewards[rows, None], masks[rows, None], next_obs[rows]]
    table = torch.from_numpy(np.ascontiguousarray(np.concatenate(cols, axis=1), dtype=np.float32)).to(device)
    return TransitionTable(table=table, rows=rows, obs_dim=int(obs.shape[1]), act_dim=int(actions.shape[1]))



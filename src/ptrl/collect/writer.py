"""Write a collected dataset in the D4RL hdf5 layout (what `ptrl.data.load_d4rl_hdf5` reads).

Keys as in D4RL files: observations, actions, rewards, next_observations, terminals, timeouts,
infos/qpos, infos/qvel (MuJoCo state before the step), infos/goal (mazes). File attributes hold the
generation config (JSON) and the fingerprint of the EpisodeDataset the file loads back as.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ptrl.data.episodes import EpisodeDataset
from ptrl.data.loaders import save_npz
from ptrl.io import atomic_path


def write_d4rl_hdf5(dataset: EpisodeDataset, path: str | Path, config: dict[str, Any] | None = None) -> Path:
    """Atomically write `dataset` (flat rows, file order = row order) to a D4RL-layout hdf5."""
    path = Path(path)
    with atomic_path(path, suffix=".tmp.hdf5") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("observations", data=dataset.observations)
            f.create_dataset("actions", data=dataset.actions)
            f.create_dataset("rewards", data=dataset.rewards)
            f.create_dataset("terminals", data=dataset.terminals)
            f.create_dataset("timeouts", data=dataset.timeouts)
            if dataset.next_observations is not None:
                f.create_dataset("next_observations", data=dataset.next_observations)
            if dataset.qpos is not None:
                f.create_dataset("infos/qpos", data=dataset.qpos)
                f.create_dataset("infos/qvel", data=dataset.qvel)
            if dataset.goals is not None:
                f.create_dataset("infos/goal", data=dataset.goals)
            if dataset.action_low is not None:
                f.attrs["action_low"] = dataset.action_low
                f.attrs["action_high"] = dataset.action_high
            f.attrs["generator"] = "ptrl collect"
            f.attrs["config"] = json.dumps(config or {}, default=str)
            f.attrs["metadata"] = json.dumps(dict(dataset.metadata), default=str)
            f.attrs["fingerprint"] = dataset.fingerprint
            f.attrs["transitions"] = len(dataset)
            f.attrs["episodes"] = dataset.num_episodes
            rets = dataset.episode_returns
            f.attrs["return_mean"] = float(np.mean(rets))
            f.attrs["return_min"] = float(np.min(rets))
            f.attrs["return_max"] = float(np.max(rets))
    return path


def write_dataset(dataset: EpisodeDataset, path: str | Path, config: dict[str, Any] | None = None) -> Path:
    """By extension: .hdf5/.h5 → D4RL layout, .npz → ptrl's npz (config kept in the metadata)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        return save_npz(dataset.replace(metadata={**dataset.metadata, "config": config or {}}), path)
    return write_d4rl_hdf5(dataset, path, config)

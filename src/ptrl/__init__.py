"""ptrl: Preference Transformer as real software.

The names below are the public API; everything else may change. They are imported lazily
(PEP 562) so that `import ptrl` stays light: torch, gymnasium and MuJoCo load only when a name
that needs them is first used.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from ptrl._version import __version__

if TYPE_CHECKING:  # what IDEs and type checkers see; at run time each name loads on first use (below)
    from ptrl.checkpoint import load_reward_model, save_reward_model
    from ptrl.data import (SKIP, EpisodeDataset, PreferenceSet, QuerySet, load_d4rl_hdf5, load_dataset, load_minari,
                           sample_queries)
    from ptrl.envs import get_task
    from ptrl.models import LSTMReward, MLPReward, PreferenceTransformer, PTConfig, RewardModel, build_model
    from ptrl.pipeline import PipelineConfig, load_config, run_pipeline
    from ptrl.rl import IQLConfig, evaluate, train_iql
    from ptrl.teachers import Teacher, make_teacher
    from ptrl.training import TrainConfig, train_reward_model

_EXPORTS: dict[str, str] = {
    # data
    "EpisodeDataset": "ptrl.data",
    "load_dataset": "ptrl.data",
    "load_d4rl_hdf5": "ptrl.data",
    "load_minari": "ptrl.data",
    "QuerySet": "ptrl.data",
    "sample_queries": "ptrl.data",
    "PreferenceSet": "ptrl.data",
    "SKIP": "ptrl.data",
    # teachers
    "make_teacher": "ptrl.teachers",
    "Teacher": "ptrl.teachers",
    # reward models
    "PreferenceTransformer": "ptrl.models",
    "PTConfig": "ptrl.models",
    "MLPReward": "ptrl.models",
    "LSTMReward": "ptrl.models",
    "build_model": "ptrl.models",
    "RewardModel": "ptrl.models",
    # training and checkpoints
    "TrainConfig": "ptrl.training",
    "train_reward_model": "ptrl.training",
    "load_reward_model": "ptrl.checkpoint",
    "save_reward_model": "ptrl.checkpoint",
    # relabelling: `ptrl.relabel` is the module (ptrl.relabel.relabel, ptrl.relabel.normalize);
    # a top-level function of the same name would shadow it.
    # tasks
    "get_task": "ptrl.envs",
    # offline RL and the whole job
    "IQLConfig": "ptrl.rl",
    "train_iql": "ptrl.rl",
    "evaluate": "ptrl.rl",
    "PipelineConfig": "ptrl.pipeline",
    "load_config": "ptrl.pipeline",
    "run_pipeline": "ptrl.pipeline",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ptrl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)

"""Reward-model training: preference loss, official optimisers, resumable loop, presets."""
from ptrl.training import presets
from ptrl.training.config import TrainConfig
from ptrl.training.ensemble import RewardEnsemble
from ptrl.training.loss import expected_calibration_error, preference_loss, preference_metrics
from ptrl.training.optim import make_optimizer, make_schedule
from ptrl.training.schedule import Constant, WarmupCosine
from ptrl.training.step import PairBatch, evaluate_pairs, make_pairs, optimizer_step
from ptrl.training.trainer import RewardTrainer, TrainResult, train_reward_model

__all__ = [
    "Constant",
    "PairBatch",
    "RewardEnsemble",
    "RewardTrainer",
    "TrainConfig",
    "TrainResult",
    "WarmupCosine",
    "evaluate_pairs",
    "expected_calibration_error",
    "make_optimizer",
    "make_pairs",
    "make_schedule",
    "optimizer_step",
    "preference_loss",
    "preference_metrics",
    "presets",
    "train_reward_model",
]

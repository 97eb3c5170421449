"""Named model + training settings: `paper`, `official` and `cpu`, for each of pt, mr, nmr.

- `paper`: the network sizes and optimiser the paper states (App. C): PT d = 256, 1 layer, 4 heads,
  dropout 0.1, the fast attention path (the exact path's function, fewer operations; checkpoints
  load with either), batch 256, 10k gradient steps, AdamW lr 1e-4, betas (0.9, 0.99), wd 1e-4, linear
  warmup over 5 % of the steps then cosine decay. The paper names the peak (1e-4) but not the start
  or end of the schedule; ptrl keeps the official code's shape (start = end = peak / 10), so the
  schedule is 1e-5 → 1e-4 over the first 500 updates, then a cosine back to 1e-5 at update 10 000.
  MR and NMR: the paper's sizes and learning rates (MR Adam 3e-4, NMR Adam 1e-3), 10k steps.
- `official`: what the official code runs (README command): paper sizes, the code's optimiser
  (PT AdamW β2 0.999, lr 1e-4 → 1e-3 over 10 % → cosine to 1e-4) and n_epochs 10 000 passes.
- `cpu`: small enough to train in minutes on a 2-core CPU (see docs/training.md for measured times):
  PT d = 64, 1 layer, 2 heads, the models' fast training attention path; MR 64-64; NMR with widths divided by 2–4;
  200 (PT), 600 (MR), 300 (NMR) updates; the code's optimisers otherwise.
Model fields not named keep the ptrl defaults of the model's config dataclass (`ptrl.models`).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch

from ptrl.errors import ConfigError
from ptrl.models import build_model
from ptrl.training.config import TrainConfig

KINDS = ("pt", "mr", "nmr")


@dataclasses.dataclass(frozen=True)
class Preset:
    """A model config (without obs/act dims, which come from the dataset) and a TrainConfig."""
    kind: str
    name: str
    model: Mapping[str, Any]
    train: TrainConfig
    note: str = ""

    def model_config(self, obs_dim: int, act_dim: int, **overrides: Any) -> dict[str, Any]:
        return {**self.model, "obs_dim": int(obs_dim), "act_dim": int(act_dim), **overrides}

    def build(self, obs_dim: int, act_dim: int, *, generator: torch.Generator | None = None,
              **overrides: Any) -> torch.nn.Module:
        """A freshly initialised model of this preset (init drawn from `generator`)."""

        return build_model(self.kind, self.model_config(obs_dim, act_dim, **overrides), generator=generator)


_PAPER_STEPS = 10_000  # paper App. C: 10K gradient steps

PRESETS: dict[tuple[str, str], Preset] = {
    ("pt", "paper"): Preset(
        "pt", "paper",
        {"embed_dim": 256, "n_layer": 1, "n_head": 4, "pref_attn_dim": 256,
         "embd_dropout": 0.1, "attn_dropout": 0.1, "resid_dropout": 0.1, "attention": "fast"},
        TrainConfig(optimizer="adamw", lr=1e-5, lr_peak=1e-4, lr_end=1e-5, warmup_fraction=0.05,
                    beta1=0.9, beta2=0.99, weight_decay=1e-4, max_steps=_PAPER_STEPS, batch_size=256),
        "paper App. C; schedule start/end = peak/10 (not stated in the paper, the code's shape); the fast "
        "attention path (the same function as the exact one, ~1.7x faster per step; docs/fidelity.md M6)"),
    ("mr", "paper"): Preset(
        "mr", "paper", {"hidden": (256, 256)},
        TrainConfig.for_model("mr", max_steps=_PAPER_STEPS), "paper: 2×256 MLP, lr 3e-4"),
    ("nmr", "paper"): Preset(
        "nmr", "paper", {"pre_hidden": (256, 128, 128), "lstm_hidden": 128, "post_hidden": (128, 64, 64)},
        TrainConfig.for_model("nmr", max_steps=_PAPER_STEPS), "paper: Early et al. LSTM, doubled widths"),
    ("pt", "official"): Preset(
        "pt", "official", {"embed_dim": 256, "n_layer": 1, "n_head": 4, "pref_attn_dim": 256},
        TrainConfig.for_model("pt", epochs=10_000), "README command (n_epochs 10000), code optimiser"),
    ("mr", "official"): Preset(
        "mr", "official", {"hidden": (256, 256)}, TrainConfig.for_model("mr", epochs=10_000), "README command"),
    ("nmr", "official"): Preset(
        "nmr", "official", {}, TrainConfig.for_model("nmr", epochs=10_000), "README command"),
    ("pt", "cpu"): Preset(
        "pt", "cpu",
        {"embed_dim": 64, "n_layer": 1, "n_head": 2, "pref_attn_dim": 64,
         "embd_dropout": 0.1, "attn_dropout": 0.1, "resid_dropout": 0.1, "attention": "fast"},
        TrainConfig.for_model("pt", max_steps=200, eval_every=5), "minutes on 2 CPU cores"),
    ("mr", "cpu"): Preset(
        "mr", "cpu", {"hidden": (64, 64)}, TrainConfig.for_model("mr", max_steps=600, eval_every=5),
        "minutes on 2 CPU cores"),
    ("nmr", "cpu"): Preset(
        "nmr", "cpu", {"pre_hidden": (64, 64, 64), "lstm_hidden": 64, "post_hidden": (64, 32, 32)},
        TrainConfig.for_model("nmr", max_steps=300, eval_every=5), "minutes on 2 CPU cores"),
}


def get_preset(kind: str, name: str) -> Preset:
    """The preset `name` ("paper", "official", "cpu") of model `kind` ("pt", "mr", "nmr")."""
    if kind not in KINDS:
        raise ConfigError("unknown reward model kind", field="model", found=kind, expected=f"one of {list(KINDS)}")
    names = sorted({n for _, n in PRESETS})
    if (kind, name) not in PRESETS:
        raise ConfigError("unknown preset", field="preset", found=name, expected=f"one of {names}")
    return PRESETS[(kind, name)]


def preset_names() -> list[str]:
    return sorted({n for _, n in PRESETS})

"""`TrainConfig`: every knob of reward-model training, with the official code's values as defaults.

Sources: `JaxPref/new_preference_reward_main.py` (loop, eval, selection), `JaxPref/PrefTransformer.py`
(PT optimiser and schedule), `JaxPref/MR.py` / `JaxPref/NMR.py` (baseline optimisers); see
docs/training.md. Use `TrainConfig.for_model(kind)` for the per-model official
optimiser, or `ptrl.training.presets` for the `paper` and `cpu` presets.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Literal

from ptrl.errors import ConfigError, reject_unknown_fields

Validation = Literal["heldout", "train_tail"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How to fit a reward model to a preference set.

    Learning rate: `schedule="warmup_cosine"` ramps linearly from `lr` to `lr_peak` over
    int(epochs · warmup_fraction · batches_per_epoch) updates, then follows a cosine down to `lr_end`
    (default: `lr`) at the last update (optax.warmup_cosine_decay_schedule); `"constant"` keeps `lr`.
    """

    # --- optimiser (official PT: optax.adamw(schedule) with optax defaults, PrefTransformer.py L50–83)
    optimizer: Literal["adamw", "adam"] = "adamw"
    lr: float = 1e-4  # code trans_lr: start and end of the schedule
    lr_peak: float = 1e-3  # code: 10 · trans_lr
    lr_end: float | None = None  # None = lr (code: end_value=trans_lr)
    schedule: Literal["warmup_cosine", "constant"] = "warmup_cosine"
    warmup_fraction: float = 0.1  # code: warmup_steps = int(n_epochs · 0.1 · interval)
    beta1: float = 0.9  # optax default
    beta2: float = 0.999  # optax default (the paper states 0.99; see the `paper` preset)
    eps: float = 1e-8  # optax default, added to sqrt(v̂)
    weight_decay: float = 1e-4  # optax.adamw default, applied to EVERY parameter (mask=None)
    # --- loop (new_preference_reward_main.py)
    epochs: int = 10_000  # README command --n_epochs 10000 (flag default 2000)
    max_steps: int | None = None  # if set: epochs = ceil(max_steps / batches_per_epoch) (paper: 10k steps)
    batch_size: int = 256  # code --batch_size 256
    eval_every: int = 5  # code eval_period = 5, evaluated at epoch 0 too
    min_delta: float = 1e-3  # flax EarlyStopping(min_delta=1e-3): improvement needed to save `best`
    selection: Literal["val_loss", "train_loss"] = "val_loss"  # code: train loss on AntMaze only
    # --- validation
    validation: Validation = "heldout"  # ptrl: a true held-out split; "train_tail" = the code's subset
    val_fraction: float = 0.1  # code: num_query · 0.1 eval queries
    # --- data
    clip_actions: float | None = 0.999  # main L144 clips actions to ±0.999 before segmenting
    # --- engineering
    checkpoint_every_steps: int | None = None  # training state also every N updates (always every epoch)
    precision: Literal["fp32", "bf16", "auto"] = "fp32"  # bf16 = CPU autocast; auto = bf16 where fast (ptrl.precision)
    num_threads: int | None = None  # torch.set_num_threads during training; None = leave as is
    # Data-parallel update over this many single-threaded worker threads (each takes a slice of the
    # batch; gradients are summed): ~1.4x faster than 2 OpenMP threads on 2 cores (BENCHMARKS.md).
    # The same update in exact arithmetic, but dropout masks then depend on thread timing, so a run
    # is not bit-reproducible (resume-identity holds for workers=1, the default).
    workers: int = 1
    eval_batch_size: int = 1024
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        _check(self.optimizer in ("adamw", "adam"), "optimizer", self.optimizer, "'adamw' or 'adam'")
        _check(isinstance(self.workers, int) and self.workers >= 1, "workers", self.workers, "an integer ≥ 1")
        _check(self.schedule in ("warmup_cosine", "constant"), "schedule", self.schedule,
               "'warmup_cosine' or 'constant'")
        _check(self.lr > 0, "lr", self.lr, "> 0")
        _check(self.lr_peak > 0, "lr_peak", self.lr_peak, "> 0")
        _check(0.0 <= self.warmup_fraction <= 1.0, "warmup_fraction", self.warmup_fraction, "in [0, 1]")
        _check(self.epochs >= 1, "epochs", self.epochs, ">= 1")
        _check(self.max_steps is None or self.max_steps >= 1, "max_steps", self.max_steps, ">= 1 or None")
        _check(self.batch_size >= 1, "batch_size", self.batch_size, ">= 1")
        _check(self.eval_every >= 1, "eval_every", self.eval_every, ">= 1")
        _check(self.validation in ("heldout", "train_tail"), "validation", self.validation,
               "'heldout' or 'train_tail'")
        _check(0.0 < self.val_fraction < 1.0, "val_fraction", self.val_fraction, "in (0, 1)")
        _check(self.selection in ("val_loss", "train_loss"), "selection", self.selection,
               "'val_loss' or 'train_loss'")
        _check(self.precision in ("fp32", "bf16", "auto"), "precision", self.precision, "'fp32', 'bf16' or 'auto'")
        _check(self.checkpoint_every_steps is None or self.checkpoint_every_steps >= 1,
               "checkpoint_every_steps", self.checkpoint_every_steps, ">= 1 or None")
        _check(self.clip_actions is None or self.clip_actions > 0, "clip_actions", self.clip_actions,
               "> 0 or None")

    @classmethod
    def for_model(cls, kind: str, **overrides: Any) -> TrainConfig:
        """The official optimiser of each model: PT AdamW + warmup/cosine, MR Adam 3e-4, NMR Adam 1e-3."""
        if kind == "pt":
            base: dict[str, Any] = {}
        elif kind == "mr":  # JaxPref/MR.py: optax.adam(3e-4)
            base = {"optimizer": "adam", "lr": 3e-4, "schedule": "constant", "weight_decay": 0.0}
        elif kind == "nmr":  # JaxPref/NMR.py: optax.adam(1e-3)
            base = {"optimizer": "adam", "lr": 1e-3, "schedule": "constant", "weight_decay": 0.0}
        else:
            raise ConfigError("unknown reward model kind", field="kind", found=kind,
                              expected="'pt', 'mr' or 'nmr'")
        return cls(**{**base, **overrides})

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        reject_unknown_fields(cls, d, "training option")
        return cls(**d)

    @property
    def resolved_lr_end(self) -> float:
        return self.lr if self.lr_end is None else self.lr_end


def _check(ok: bool, field: str, found: object, expected: str) -> None:
    if not ok:
        raise ConfigError("invalid training option", field=field, found=found, expected=expected)

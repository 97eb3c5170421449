"""PEBBLE's settings: one dataclass with the paper's / B-Pref's values as defaults, and named sizes."""
from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any

from ptrl.envs.registry import TaskSpec, get_task
from ptrl.errors import ConfigError, reject_unknown_fields
from ptrl.rl.sac import SACConfig

SAMPLERS = ("uniform", "disagreement", "entropy")


@dataclasses.dataclass
class PebbleConfig:
    """One PEBBLE run. Defaults: the PT paper's Hopper backflip / B-Pref PEBBLE (module docstring)."""

    # --- environment
    task: str = "hopper"
    episode_steps: int = 1000             # Hopper-v5 limit
    terminate_when_unhealthy: bool = False  # a flip leaves the healthy angle range; PEBBLE's DMC hopper never ends early
    # --- schedule (paper: 10k pre-training, then feedback every 10k steps, 3 × 100 queries)
    total_steps: int = 40_000
    seed_steps: int = 1_000               # B-Pref num_seed_steps: uniform random actions, no updates
    unsup_steps: int = 9_000              # entropy-maximising SAC; seed + unsup = 10k (paper)
    feedback_every: int = 10_000          # paper
    num_queries: int = 100                # paper: 100 per stage
    max_feedback: int = 300               # paper: 300 queries in all
    segment_length: int = 100             # paper: H = 100 (3-second clips)
    teacher: str = "backflip"             # make_teacher spec, or "human" (the labelling app)
    criterion: str | None = None          # teacher whose criterion is reported (default: the teacher; "backflip" for humans on hopper)
    # --- query selection (B-Pref)
    sampler: str = "uniform"              # uniform | disagreement | entropy
    ensemble_size: int | None = None      # None: 1 for uniform, 3 for disagreement / entropy (B-Pref)
    pool_factor: int = 10                 # B-Pref large_batch: candidates = pool_factor · M
    query_recent_steps: int | None = None  # draw segments only from the most recent N transitions (None: all)
    # --- reward model (paper: PT, 3 layers, 8 heads, 100 epochs per stage)
    reward_model: str = "pt"              # pt | mr | nmr
    model: dict[str, Any] = dataclasses.field(default_factory=lambda: {"n_layer": 3, "n_head": 8})
    reward_epochs: int = 100
    reward_batch_size: int = 256          # official PT batch
    # --- agent
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    entropy_k: int = 5                    # PEBBLE / B-Pref topK
    entropy_c: float = 1.0                # r_int = log(c + ‖s − s^k‖)
    reset_updates: int = 100              # B-Pref reset_update: SAC updates right after the critic reset
    # --- bookkeeping
    seed: int = 0
    eval_every: int = 5_000               # env steps; 0 = only at the end
    eval_episodes: int = 5
    checkpoint_every: int = 5_000         # env steps (written at the next episode end), plus every stage
    video: bool = True                    # render the final policy into the report
    progress: bool = True
    device: str = "cpu"                   # auto | cpu | cuda[:N]: SAC and the reward models (ptrl.device)

    def __post_init__(self) -> None:
        if isinstance(self.sac, Mapping):
            self.sac = SACConfig(**self.sac)
        self.model = dict(self.model)
        positive = ("episode_steps", "total_steps", "feedback_every", "num_queries", "max_feedback",
                    "segment_length", "reward_epochs", "reward_batch_size", "pool_factor", "entropy_k",
                    "eval_episodes")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError("must be positive", field=name, found=getattr(self, name), expected=">= 1")
        for name in ("seed_steps", "unsup_steps", "reset_updates", "eval_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ConfigError("must be >= 0", field=name, found=getattr(self, name), expected=">= 0")
        if self.sampler not in SAMPLERS:
            raise ConfigError("unknown query sampler", field="sampler", found=repr(self.sampler), expected=SAMPLERS)
        if self.reward_model not in ("pt", "mr", "nmr"):
            raise ConfigError("unknown reward model", field="reward_model", found=repr(self.reward_model),
                              expected="'pt', 'mr' or 'nmr'")
        if self.ensemble_size is not None and self.ensemble_size < 1:
            raise ConfigError("ensemble needs at least one model", field="ensemble_size", found=self.ensemble_size)
        if self.sampler != "uniform" and self.members < 2:
            raise ConfigError("disagreement / entropy sampling needs an ensemble", field="ensemble_size",
                              found=self.members, expected=">= 2 (B-Pref: 3)")
        if self.segment_length > self.episode_steps:
            raise ConfigError("segments must fit in an episode", field="segment_length", found=self.segment_length,
                              expected=f"<= episode_steps ({self.episode_steps})")
        if self.first_feedback > self.total_steps:
            raise ConfigError("the run ends before the first feedback", field="total_steps", found=self.total_steps,
                              expected=f">= seed_steps + unsup_steps ({self.first_feedback})")

    @property
    def members(self) -> int:
        return self.ensemble_size if self.ensemble_size is not None else (1 if self.sampler == "uniform" else 3)

    @property
    def first_feedback(self) -> int:
        return max(self.seed_steps + self.unsup_steps, 1)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PebbleConfig:
        reject_unknown_fields(cls, d, "PEBBLE option")
        d = dict(d)
        if isinstance(d.get("sac"), Mapping):
            d["sac"] = SACConfig(**d["sac"])
        return cls(**d)


def _small_sac(**kw: Any) -> SACConfig:
    return SACConfig(**{"learning_starts": 0, **kw})


#: Named sizes. "paper": the paper's schedule (hours of CPU per 10k steps with a 3-layer PT);
#: "small": the same loop at ~1/5 size, fits a loaded 2-core CPU in well under an hour;
#: "tiny": seconds, for tests.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": dict(episode_steps=250, total_steps=8_000, seed_steps=500, unsup_steps=1_500, feedback_every=2_000,
                  num_queries=50, max_feedback=150, segment_length=50,
                  model={"embed_dim": 64, "n_layer": 1, "n_head": 4, "pref_attn_dim": 64, "attention": "fast"},
                  reward_epochs=100, eval_every=1_000, eval_episodes=2, checkpoint_every=1_000),
    "tiny": dict(episode_steps=50, total_steps=300, seed_steps=50, unsup_steps=50, feedback_every=100,
                 num_queries=6, max_feedback=18, segment_length=10,
                 model={"embed_dim": 16, "n_layer": 1, "n_head": 2, "pref_attn_dim": 16, "max_timestep": 64,
                        "attention": "fast"},
                 reward_epochs=3, reward_batch_size=8, sac=SACConfig(hidden=(32, 32), batch_size=32),
                 reset_updates=5, eval_every=0, eval_episodes=1, checkpoint_every=100, video=False, progress=False),
}


def pebble_preset(name: str, **overrides: Any) -> PebbleConfig:
    """A preset ("paper", "small", "tiny") with field overrides; `sac` may be a dict of SACConfig fields."""
    if name not in PRESETS:
        raise ConfigError("unknown PEBBLE preset", field="preset", found=repr(name), expected=sorted(PRESETS))
    base = copy.deepcopy(PRESETS[name])
    sac_over = overrides.pop("sac", None)
    model_over = overrides.pop("model", None)
    if model_over is not None:
        base["model"] = {**base.get("model", {"n_layer": 3, "n_head": 8}), **dict(model_over)}
    if sac_over is not None:
        sac = base.get("sac", SACConfig())
        base["sac"] = dataclasses.replace(sac, **(sac_over if isinstance(sac_over, Mapping) else dataclasses.asdict(sac_over)))
    return PebbleConfig(**{**base, **overrides})


def task_spec(cfg: PebbleConfig) -> TaskSpec:
    """The registry task with this run's episode length and termination rule."""
    spec = get_task(cfg.task)
    kwargs = dict(spec.make_kwargs)
    if spec.gym_id.startswith(("Hopper", "Walker2d")):
        kwargs["terminate_when_unhealthy"] = cfg.terminate_when_unhealthy
    return dataclasses.replace(spec, max_episode_steps=cfg.episode_steps, make_kwargs=kwargs)

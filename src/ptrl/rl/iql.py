"""Implicit Q-Learning (Kostrikov et al. 2021) as the Preference Transformer code runs it.

One readable file in the CORL layout: config, dataset preparation, networks, the update, the
training loop with checkpoints. Numerics follow the official IQL code that PT ships
(`ikostrikov/implicit_q_learning`, `learner.py`, `critic.py`, `actor.py`, `policy.py`, `common.py`,
`configs/*.py`; docs/fidelity.md lists where ptrl departs from it):

- V: expectile regression of min(Q1, Q2) of the *target* critic on V(s).
- Q: TD regression on r + γ · mask · V(s'), with the V *just updated* in the same step
  (`update_order="official"`, learner.py's order: V first, then actor and critic read the new V).
  `update_order="joint"` uses the pre-update V (CORL's order) so all three losses share one backward.
- π: advantage-weighted regression, weights exp(β · (Q_target − V)) clipped at 100, on a Gaussian with
  a tanh'd mean and a state-independent log-std clipped to [−5, 2].
- All Dense layers orthogonal(√2), biases 0 (common.py `default_init`); log-stds start at 0; the
  target critic starts equal to the critic. Adam 3e-4 everywhere; the actor's lr follows
  optax.cosine_decay_schedule(3e-4, max_steps) (to 0).
- masks = 1 − terminals (true terminals only; timeouts are not terminal); actions clipped to ±(1 − 1e-5).

Speed on a CPU (see benchmarks/iql.py): the twin critics are one stacked-weight ensemble (one batched
matmul per layer), each batch is one `index_select` from a preallocated table whose columns
[s | a | r | mask | s'] make (s, a) a view, losses that are disjoint share one backward, and Adam
is the fused kernel. Use one torch thread per process.

`IQLConfig(precision="bf16")` runs the forward and backward of the three *trained* networks under
CPU bf16 autocast (bf16 GEMM inputs, fp32 accumulation; ≈ 2× the fp32 GEMM rate on AVX512-BF16),
with fp32 master weights, gradients, Adam state and losses. The no-grad forwards that make the
targets (target critic → V's regression target and the AWR weights; V(s') in the TD target; the
re-evaluated V in the official order) stay fp32, because exp(β · advantage) amplifies their
rounding. Default "fp32" (the official numerics); see BENCHMARKS.md for speed and the learning check.
`precision="auto"` is bf16 on CPUs with bf16 units (AMX / AVX512-BF16) and fp32 elsewhere, where
emulated bf16 is ~12x slower than fp32 (`ptrl.precision`).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F
from tqdm.auto import tqdm

from ptrl.data.episodes import EpisodeDataset
from ptrl.errors import CheckpointError, ConfigError, DataError, reject_unknown_fields
from ptrl.io import atomic_path, write_json_atomic
from ptrl.precision import PRECISIONS, resolve_precision
from ptrl.rl.evaluate import evaluate

CHECKPOINT_NAME = "checkpoint.pt"
AGENT_WEIGHTS = "agent.safetensors"
AGENT_JSON = "agent.json"
_FORMAT = "ptrl-iql-v1"


# ============================================================================ configuration
@dataclasses.dataclass
class IQLConfig:
    """IQL hyperparameters. Defaults: official IQL `configs/mujoco_config.py` (= PT's locomotion runs)."""
    expectile: float = 0.7            # τ of the expectile loss (mujoco 0.7, antmaze 0.9, adroit 0.7)
    temperature: float = 3.0          # β of the AWR weights (mujoco 3.0, antmaze 10.0, adroit 0.5)
    dropout: float | None = None      # actor dropout (adroit 0.1, others none)
    discount: float = 0.99            # γ
    tau: float = 0.005                # Polyak rate of the target critic
    batch_size: int = 256
    hidden_dims: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    opt_decay_schedule: str = "cosine"   # actor lr: "cosine" (to 0 over the decay steps) or "none"
    actor_decay_steps: int | None = None  # None → max_steps (PT's train_offline passes max_steps)
    max_steps: int = 1_000_000        # --max_steps of train_offline.py
    max_weight: float = 100.0         # exp-advantage clip (actor.py)
    log_std_min: float = -5.0         # learner.py passes log_std_min=-5; policy.py LOG_STD_MAX = 2
    log_std_max: float = 2.0
    action_clip: float = 1.0 - 1e-5   # D4RLDataset clips actions to ±(1 − 1e-5) (dataset_utils.py)
    update_order: str = "official"    # "official" (V first, as learner.py) or "joint" (CORL order, 1 backward)
    precision: str = "fp32"           # "fp32" (official), "bf16" (trained nets' GEMMs in bf16, see IQL) or "auto"
    augment_prev_reward: bool = False  # paper appendix F: state ⊕ r̂_{t−1}
    goal_conditioned: bool = False    # mazes: state ⊕ dataset.goals (D4RL and the official code: False)
    domain: str = "locomotion"

    def __post_init__(self) -> None:
        self.hidden_dims = tuple(int(h) for h in self.hidden_dims)
        for name in ("batch_size", "max_steps", "actor_lr", "critic_lr", "value_lr", "max_weight"):
            if getattr(self, name) <= 0:
                raise ConfigError("must be positive", field=name, found=getattr(self, name), expected="> 0")
        if not 0.0 < self.expectile < 1.0:
            raise ConfigError("expectile must lie in (0, 1)", field="expectile", found=self.expectile)
        if not 0.0 < self.tau <= 1.0 or not 0.0 <= self.discount <= 1.0:
            raise ConfigError("tau must be in (0, 1] and discount in [0, 1]", field="tau/discount",
                              found=(self.tau, self.discount))
        if self.dropout is not None and not 0.0 <= self.dropout < 1.0:
            raise ConfigError("dropout must be None or in [0, 1)", field="dropout", found=self.dropout)
        if self.opt_decay_schedule not in ("cosine", "none"):
            raise ConfigError("unknown schedule", field="opt_decay_schedule", found=self.opt_decay_schedule,
                              expected="'cosine' or 'none'")
        if self.update_order not in ("official", "joint"):
            raise ConfigError("unknown update order", field="update_order", found=self.update_order,
                              expected="'official' or 'joint'")
        if self.precision not in PRECISIONS:
            raise ConfigError("unknown precision", field="precision", found=self.precision,
                              expected="'fp32', 'bf16' or 'auto' (bf16 where the CPU has bf16 units)")
        if self.log_std_min >= self.log_std_max:
            raise ConfigError("log_std_min must be below log_std_max", field="log_std_min",
                              found=(self.log_std_min, self.log_std_max))

    @classmethod
    def for_domain(cls, domain: str, **overrides: Any) -> IQLConfig:
        """The official per-domain settings (configs/{mujoco,antmaze,adroit}_config.py).

        robomimic uses the adroit config (PT's robomimic README); maze2d has no IQL config of its
        own and gets the mujoco one.
        """
        table = {
            "locomotion": dict(expectile=0.7, temperature=3.0, dropout=None),
            "maze2d": dict(expectile=0.7, temperature=3.0, dropout=None),
            "antmaze": dict(expectile=0.9, temperature=10.0, dropout=None),
            "adroit": dict(expectile=0.7, temperature=0.5, dropout=0.1),
            "robomimic": dict(expectile=0.7, temperature=0.5, dropout=0.1),
        }
        if domain not in table:
            raise ConfigError("unknown domain", field="domain", found=repr(domain), expected=sorted(table))
        return cls(**{**table[domain], "domain": domain, **overrides})

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_dims"] = list(self.hidden_dims)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> IQLConfig:
        reject_unknown_fields(cls, d, "IQL config fields")
        return cls(**dict(d))

    @property
    def decay_steps(self) -> int:
        return int(self.actor_decay_steps or self.max_steps)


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
        idx = torch.randint(self.table.shape[0], (batch_size,), generator=generator)
        return self.table.index_select(0, idx)  # (B, W)

    def __len__(self) -> int:
        return int(self.table.shape[0])


def transition_table(dataset: EpisodeDataset, config: IQLConfig,
                     feature_rewards: np.ndarray | None = None) -> TransitionTable:
    """Build the IQL training table from an episode dataset whose rewards IQL should learn from.

    The rewards are taken wholesale from `dataset.rewards` (the pipeline passes relabelled,
    normalised rewards). s' is `next_observations` when stored, else the next row of the same
    episode; an episode's last row without a stored s' is dropped unless it is terminal (its s' is
    then never read, since mask = 0). With `config.goal_conditioned`, s ⊕ g and s' ⊕ g (g = goals[t]).
    With `config.augment_prev_reward`, (…) ⊕ r̂_{t−1} and
    s' ⊕ r̂_t, where r̂ is `feature_rewards` (default: `dataset.rewards`).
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
    table = torch.from_numpy(np.ascontiguousarray(np.concatenate(cols, axis=1), dtype=np.float32))
    return TransitionTable(table=table, rows=rows, obs_dim=int(obs.shape[1]), act_dim=int(actions.shape[1]))


# ============================================================================ networks
def _orthogonal(shape: tuple[int, int], gain: float, generator: torch.Generator) -> torch.Tensor:
    """Orthogonal init of an (out, in) weight, as flax `orthogonal(scale)` on the (in, out) kernel."""
    w = torch.empty(shape)
    nn.init.orthogonal_(w, gain=gain, generator=generator)
    return w


class IQLMLP(nn.Module):
    """ReLU MLP, every layer orthogonal(√2) with zero bias (the official common.py `MLP` / `default_init`).

    `activate_final` keeps the ReLU (and dropout) after the last layer, as the policy trunk does.
    Dropout draws its mask from an explicit generator so runs (and resumed runs) repeat exactly.
    """
    def __init__(self, dims: list[int], generator: torch.Generator, activate_final: bool = False,
                 dropout: float | None = None) -> None:
        super().__init__()
        self.weights = nn.ParameterList(nn.Parameter(_orthogonal((o, i), math.sqrt(2), generator))
                                        for i, o in zip(dims[:-1], dims[1:]))
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(o)) for o in dims[1:])
        self.activate_final = activate_final
        self.dropout = dropout

    def forward(self, x: torch.Tensor, dropout_generator: torch.Generator | None = None) -> torch.Tensor:
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = F.linear(x, w, b)
            if i + 1 < n or self.activate_final:
                x = x.relu_()
                if self.dropout and dropout_generator is not None:  # training only
                    keep = torch.rand(x.shape, generator=dropout_generator) >= self.dropout
                    x = x * keep / (1.0 - self.dropout)
        return x


class IQLCriticEnsemble(nn.Module):
    """E critics Q_e(s, a) with stacked weights: one batched matmul per hidden layer → (E, B).

    Hidden weights are (E, in, out) for `baddbmm`; the 1-wide output layer is an elementwise
    multiply-and-sum, because a batched matmul with one output column is ~10× slower on a CPU.
    """
    def __init__(self, in_dim: int, hidden: tuple[int, ...], generator: torch.Generator, ensemble: int = 2) -> None:
        super().__init__()
        dims = [in_dim, *hidden]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([_orthogonal((o, i), math.sqrt(2), generator).t() for _ in range(ensemble)]))
            for i, o in zip(dims[:-1], dims[1:]))  # (E, in, out)
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(ensemble, 1, o)) for o in dims[1:])
        self.out_weight = nn.Parameter(
            torch.stack([_orthogonal((1, hidden[-1]), math.sqrt(2), generator) for _ in range(ensemble)]))  # (E, 1, h)
        self.out_bias = nn.Parameter(torch.zeros(ensemble, 1))

    def forward(self, sa: torch.Tensor) -> torch.Tensor:
        x = torch.matmul(sa, self.weights[0]).add_(self.biases[0]).relu_()  # (E, B, h): input shared
        for w, b in zip(self.weights[1:], self.biases[1:]):
            x = torch.baddbmm(b, x, w).relu_()  # (E, B, h)
        # under bf16 autocast x is bf16: multiply in bf16 (no fp32 copy of x), accumulate in fp32
        return (x * self.out_weight.to(x.dtype)).sum(-1, dtype=torch.float32) + self.out_bias  # (E, B)


class GaussianPolicy(nn.Module):
    """N(tanh(μ(s)), exp(log σ)) with a state-independent log σ clipped to [min, max] (policy.py with
    `state_dependent_std=False, tanh_squash_distribution=False`). The deterministic action is tanh(μ)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], generator: torch.Generator,
                 dropout: float | None, log_std_min: float, log_std_max: float) -> None:
        super().__init__()
        self.trunk = IQLMLP([obs_dim, *hidden], generator, activate_final=True, dropout=dropout)
        self.mean = IQLMLP([hidden[-1], act_dim], generator)  # orthogonal(√2) as `default_init()`
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action tanh(μ(s)) (B, da)."""
        return torch.tanh(self.mean(self.trunk(obs)))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor,
                 dropout_generator: torch.Generator | None = None) -> torch.Tensor:
        """log π(a|s) (B,) of the diagonal Gaussian."""
        mean = torch.tanh(self.mean(self.trunk(obs, dropout_generator)).float())  # (B, da), fp32 under autocast
        log_std = self.log_std.clamp(self.log_std_min, self.log_std_max)  # (da,)
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * actions.shape[-1]


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Elementwise |τ − 1(diff < 0)| · diff² (critic.py `loss`, diff = Q − V)."""
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff.square()


def cosine_lr(base_lr: float, step: int, decay_steps: int) -> float:
    """optax.cosine_decay_schedule(base_lr, decay_steps, alpha=0) at update count `step`."""
    frac = min(step, decay_steps) / decay_steps
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * frac))


# ============================================================================ flat parameters and Adam
class FlatParameters:
    """A module's parameters re-pointed into one contiguous buffer, and their grads into another.

    Autograd accumulates into an existing `.grad` in place, so after `backward` all gradients sit in
    `grad`; Adam and the Polyak average then touch one tensor per network instead of one per layer,
    which is most of the per-step Python cost of a 256-wide MLP on a CPU.
    """
    def __init__(self, module: nn.Module, with_grad: bool = True) -> None:
        params = list(module.parameters())
        total = sum(p.numel() for p in params)
        self.data = torch.empty(total)
        self.grad = torch.zeros(total) if with_grad else None
        offset = 0
        for p in params:
            k = p.numel()
            self.data[offset:offset + k].copy_(p.detach().reshape(-1))
            p.data = self.data[offset:offset + k].view_as(p)
            if self.grad is not None:
                p.grad = self.grad[offset:offset + k].view_as(p)
            offset += k

    def zero_grad(self) -> None:
        self.grad.zero_()


class FlatAdam:
    """Adam (β = (0.9, 0.999), ε = 1e-8: torch and optax defaults, same update) over flat buffers.

    Uses the fused kernel behind `torch.optim.Adam(fused=True)`, called once per group, without the
    optimiser's per-parameter bookkeeping. Same arithmetic (tested against torch.optim.Adam).
    """
    def __init__(self, flats: list[FlatParameters], betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.flats, self.betas, self.eps = flats, betas, eps
        self.exp_avg = [torch.zeros_like(f.data) for f in flats]
        self.exp_avg_sq = [torch.zeros_like(f.data) for f in flats]
        self.steps = [torch.zeros(()) for _ in flats]

    def step(self, lr: float) -> None:
        params, grads = [f.data for f in self.flats], [f.grad for f in self.flats]
        torch._foreach_add_(self.steps, 1.0)
        if hasattr(torch, "_fused_adam_"):
            torch._fused_adam_(params, grads, self.exp_avg, self.exp_avg_sq, [], self.steps, lr=lr,
                               beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps,
                               amsgrad=False, maximize=False)
            return
        b1, b2 = self.betas
        for p, g, m, v, t in zip(params, grads, self.exp_avg, self.exp_avg_sq, self.steps):
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            n = float(t)
            denom = (v.sqrt() / math.sqrt(1 - b2**n)).add_(self.eps)
            p.addcdiv_(m, denom, value=-lr / (1 - b1**n))

    def state_dict(self) -> dict[str, Any]:
        return {"exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "steps": self.steps}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for dst, src in zip(self.exp_avg + self.exp_avg_sq + self.steps,
                            list(state["exp_avg"]) + list(state["exp_avg_sq"]) + list(state["steps"])):
            dst.copy_(src)


# ============================================================================ the learner
class IQL:
    """Networks, optimisers and the update. `update(batch)` is one gradient step on all networks."""
    def __init__(self, obs_dim: int, act_dim: int, config: IQLConfig, seed: int = 0, compile: bool = False) -> None:
        """`compile=True` runs the two loss functions through `torch.compile` (fuses the elementwise
        work; ~10 % fewer CPU-seconds per update here, after ~10 s (fp32) to ~1 min (bf16) of
        compilation). Same math. `config.precision` picks fp32 or bf16 GEMMs (module docstring);
        `self.precision` is the one in use ("auto" resolved for this machine)."""
        self.config, self.obs_dim, self.act_dim = config, int(obs_dim), int(act_dim)
        init = torch.Generator().manual_seed(int(seed))
        h = config.hidden_dims
        self.actor = GaussianPolicy(obs_dim, act_dim, h, init, config.dropout, config.log_std_min,
                                    config.log_std_max)
        self.critic = IQLCriticEnsemble(obs_dim + act_dim, h, init)
        self.target_critic = IQLCriticEnsemble(obs_dim + act_dim, h, init).requires_grad_(False)
        self.target_critic.load_state_dict(self.critic.state_dict())  # same key → same init
        self.value = IQLMLP([obs_dim, *h, 1], init)
        self._value = FlatParameters(self.value)
        self._critic = FlatParameters(self.critic)
        self._actor = FlatParameters(self.actor)
        self._target = FlatParameters(self.target_critic, with_grad=False)
        self.value_optimizer = FlatAdam([self._value])
        self.critic_optimizer = FlatAdam([self._critic])
        self.actor_optimizer = FlatAdam([self._actor])
        self.dropout_generator = torch.Generator().manual_seed(int(seed) + 1) if config.dropout else None
        self.step = 0
        self.precision = resolve_precision(config.precision)
        bf16 = self.precision == "bf16"
        self._trained_precision = lambda: torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
        self._value_fn = torch.compile(self._value_loss) if compile else self._value_loss
        self._rest_fn = torch.compile(self._critic_actor_losses) if compile else self._critic_actor_losses

    def actor_lr(self) -> float:
        cfg = self.config
        if cfg.opt_decay_schedule == "cosine":
            return cosine_lr(cfg.actor_lr, self.step, cfg.decay_steps)
        return cfg.actor_lr

    # -------------------------------------------------------------- update
    def _value_loss(self, s: torch.Tensor, sa: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """V's expectile loss on min(Q1, Q2) of the target critic (critic.py `update_v`)."""
        with torch.no_grad():  # fp32 in both precisions: a target, and it feeds exp(β · advantage)
            q_target = self.target_critic(sa).amin(0)  # (B,) min of the twin target critics
        with self._trained_precision():
            v = self.value(s).squeeze(-1).float()  # (B,)
        return expectile_loss(q_target - v, self.config.expectile).mean(), q_target, v

    def _critic_actor_losses(self, batch: torch.Tensor, q_target: torch.Tensor,
                             v: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """TD loss of the twin critics and the AWR loss of the actor (critic.py `update_q`, actor.py)."""
        cfg, ds, da = self.config, self.obs_dim, self.act_dim
        s, a, sa = batch[:, :ds], batch[:, ds:ds + da], batch[:, :ds + da]
        r, mask, s_next = batch[:, ds + da], batch[:, ds + da + 1], batch[:, ds + da + 2:]
        with torch.no_grad():  # targets and AWR weights: fp32 forwards in both precisions
            if cfg.update_order == "official":  # actor and critic read the updated V (learner.py)
                v_both = self.value(torch.cat([s, s_next])).squeeze(-1)  # (2B,)
                v_new, v_next = v_both[: s.shape[0]], v_both[s.shape[0]:]
            else:
                v_new, v_next = v.detach(), self.value(s_next).squeeze(-1)
            weights = torch.exp((q_target - v_new) * cfg.temperature).clamp(max=cfg.max_weight)  # (B,)
            td_target = r + cfg.discount * mask * v_next  # (B,)
        with self._trained_precision():
            q = self.critic(sa).float()  # (2, B)
            log_prob = self.actor.log_prob(s, a, self.dropout_generator)  # (B,) fp32 (see GaussianPolicy)
        critic_loss = (q - td_target).square().mean(1).sum()  # mean (q1−y)² + mean (q2−y)²
        actor_loss = -(weights * log_prob).mean()
        return critic_loss, actor_loss, q.detach().mean(), (q_target - v_new).mean()

    def update(self, batch: torch.Tensor, metrics: bool = False) -> dict[str, float]:
        """One IQL step on a packed batch (B, W) = [s | a | r | mask | s'] (see `TransitionTable`)."""
        cfg, ds, da = self.config, self.obs_dim, self.act_dim
        value_loss, q_target, v = self._value_fn(batch[:, :ds], batch[:, :ds + da])
        self._value.zero_grad()
        if cfg.update_order == "official":
            value_loss.backward()
            self.value_optimizer.step(cfg.value_lr)
        critic_loss, actor_loss, q_mean, adv_mean = self._rest_fn(batch, q_target, v)
        self._critic.zero_grad()
        self._actor.zero_grad()
        if cfg.update_order == "official":
            (critic_loss + actor_loss).backward()  # disjoint parameters: one backward
        else:
            (critic_loss + actor_loss + value_loss).backward()
            self.value_optimizer.step(cfg.value_lr)
        self.critic_optimizer.step(cfg.critic_lr)
        self.actor_optimizer.step(self.actor_lr())
        self._target.data.lerp_(self._critic.data, cfg.tau)  # Polyak: θ' ← (1 − τ) θ' + τ θ
        self.step += 1
        if not metrics:
            return {}
        return {"value_loss": value_loss.item(), "critic_loss": critic_loss.item(),
                "actor_loss": actor_loss.item(), "v": v.mean().item(), "q": q_mean.item(),
                "adv": adv_mean.item(), "actor_lr": self.actor_lr()}

    # -------------------------------------------------------------- acting
    @torch.no_grad()
    def act(self, observations: np.ndarray) -> np.ndarray:
        """Deterministic action (temperature 0: the tanh'd mean), clipped to [−1, 1] (evaluation.py)."""
        x = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        a = self.actor(x.unsqueeze(0) if x.ndim == 1 else x).clamp_(-1.0, 1.0).numpy()
        return a[0] if x.ndim == 1 else a

    def policy(self) -> IQLPolicy:
        return IQLPolicy(self.actor, augment_prev_reward=self.config.augment_prev_reward,
                         goal_conditioned=self.config.goal_conditioned)

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "target_critic": self.target_critic.state_dict(), "value": self.value.state_dict(),
            "value_optimizer": self.value_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "dropout_generator": None if self.dropout_generator is None else self.dropout_generator.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for name in ("actor", "critic", "target_critic", "value"):
            getattr(self, name).load_state_dict(state[name])  # copies into the flat buffers
        for name in ("value_optimizer", "critic_optimizer", "actor_optimizer"):
            getattr(self, name).load_state_dict(state[name])
        if self.dropout_generator is not None and state.get("dropout_generator") is not None:
            self.dropout_generator.set_state(state["dropout_generator"])
        self.step = int(state["step"])


class IQLPolicy:
    """The deterministic evaluation policy: numpy obs (ds,) → action (da,) in [−1, 1].

    With `augment_prev_reward`, the observation it expects is s_t ⊕ r̂_{t−1}; `ptrl.rl.evaluate`
    appends r̂_{t−1} from an online reward model (see `evaluate(..., online_reward=)`).
    """
    def __init__(self, actor: GaussianPolicy, augment_prev_reward: bool = False,
                 goal_conditioned: bool = False) -> None:
        self.actor = actor.eval()
        self.augment_prev_reward = augment_prev_reward
        self.goal_conditioned = goal_conditioned

    @torch.no_grad()
    def __call__(self, observation: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(observation, dtype=np.float32)).unsqueeze(0)
        return self.actor(x).clamp_(-1.0, 1.0)[0].numpy()


# ============================================================================ saving the agent
def save_agent(path: str | Path, agent: IQL, extra: Mapping[str, Any] | None = None) -> Path:
    """Write the policy as `agent.safetensors` + `agent.json` in folder `path` (portable, no pickle)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().clone() for k, v in agent.actor.state_dict().items()}  # unshare the flat buffer
    with atomic_path(path / AGENT_WEIGHTS) as tmp:
        save_file(tensors, str(tmp))
    write_json_atomic(path / AGENT_JSON, {"format": _FORMAT, "obs_dim": agent.obs_dim, "act_dim": agent.act_dim,
                                          "step": agent.step, "config": agent.config.to_dict(),
                                          **dict(extra or {})})
    return path


def load_policy(path: str | Path) -> tuple[IQLPolicy, dict[str, Any]]:
    """Load a saved IQL policy from a run folder (or its `agent.json`); returns (policy, metadata)."""
    path = Path(path)
    folder = path.parent if path.name in (AGENT_JSON, AGENT_WEIGHTS) else path
    meta_file, weights_file = folder / AGENT_JSON, folder / AGENT_WEIGHTS
    if not meta_file.is_file() or not weights_file.is_file():
        raise CheckpointError("no saved IQL agent here", file=folder,
                              found=sorted(p.name for p in folder.iterdir()) if folder.is_dir() else "no folder",
                              expected=f"{AGENT_JSON} and {AGENT_WEIGHTS} (written by train_iql)")
    meta = json.loads(meta_file.read_text())
    if meta.get("format") != _FORMAT:
        raise CheckpointError("unknown agent format", file=meta_file, field="format", found=meta.get("format"),
                              expected=_FORMAT)
    config = IQLConfig.from_dict(meta["config"])
    actor = GaussianPolicy(meta["obs_dim"], meta["act_dim"], config.hidden_dims, torch.Generator(),
                           config.dropout, config.log_std_min, config.log_std_max)
    try:
        actor.load_state_dict(load_file(str(weights_file)))
    except RuntimeError as exc:
        raise CheckpointError(f"weights do not fit the saved config ({exc})", file=weights_file) from exc
    return IQLPolicy(actor, augment_prev_reward=config.augment_prev_reward,
                     goal_conditioned=config.goal_conditioned), meta


# ============================================================================ training loop
@dataclasses.dataclass
class IQLResult:
    """What `train_iql` leaves behind: the agent, its evaluations and where the files are."""
    agent: IQL
    out_dir: Path
    steps: int
    evaluations: list[dict[str, Any]]
    final: dict[str, Any] | None
    resumed_from: int = 0


def train_iql(
    dataset: EpisodeDataset,
    config: IQLConfig,
    *,
    task: Any = None,
    out_dir: str | Path,
    seed: int = 0,
    eval_every: int | None = 5000,
    eval_episodes: int = 10,
    logger: logging.Logger | None = None,
    resume: bool = True,
    feature_rewards: np.ndarray | None = None,
    online_reward: Callable[[], Any] | None = None,
    checkpoint_every: int = 10_000,
    log_every: int = 1000,
    progress: bool = True,
    stop_at: int | None = None,
    compile: bool = False,
) -> IQLResult:
    """Train IQL on `dataset` (rewards used as they are) for `config.max_steps` updates.

    `task` (a ptrl task name or TaskSpec) enables evaluation every `eval_every` steps and at the end
    (official: 5000 steps, 10 episodes on MuJoCo). `out_dir` receives `train.jsonl` (losses every
    `log_every` steps), `eval.jsonl` / `eval.csv`, `checkpoint.pt` (everything needed to continue:
    networks, optimisers, schedule step, RNG states; written atomically every `checkpoint_every`
    steps and at each evaluation) and the final policy `agent.safetensors` + `agent.json`.
    With `resume`, a matching checkpoint in `out_dir` is continued and gives the same parameters as
    an uninterrupted run. For `config.augment_prev_reward`, `feature_rewards` is the r̂ array the
    state is augmented with (default `dataset.rewards`) and `online_reward` is a factory returning
    an `OnlineReward` for evaluation (see `ptrl.rl.evaluate`). `stop_at` ends this call early at that
    step (checkpointed, no final evaluation), for time-boxed sessions; calling again resumes.
    `compile` passes through to `IQL` (torch.compile of the losses).
    """
    log = logger or logging.getLogger("ptrl.iql")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if config.augment_prev_reward and task is not None and (eval_every or eval_episodes) and online_reward is None:
        raise ConfigError("the r̂_{t−1}-augmented policy needs an online reward model for evaluation",
                          field="online_reward", expected="a factory returning an OnlineReward (or task=None)")
    data = transition_table(dataset, config, feature_rewards)
    agent = IQL(data.obs_dim, data.act_dim, config, seed=seed, compile=compile)
    sampler = torch.Generator().manual_seed(int(seed) + 2)
    fingerprint = dataset.fingerprint
    evaluations: list[dict[str, Any]] = []
    ckpt_path = out / CHECKPOINT_NAME
    resumed_from = 0
    if resume and ckpt_path.is_file():
        state = _load_checkpoint(ckpt_path, config, fingerprint, seed)
        agent.load_state_dict(state["agent"])
        sampler.set_state(state["sampler"])
        evaluations = list(state["evaluations"])
        resumed_from = agent.step
        _truncate_logs(out, agent.step)
        log.info("resuming IQL from step %d (%s)", agent.step, ckpt_path)
    elif not resume:
        for name in ("train.jsonl", "eval.jsonl", "eval.csv"):
            (out / name).unlink(missing_ok=True)
    log.info("IQL precision: %s%s", agent.precision, " (auto)" if config.precision == "auto" else "")
    write_json_atomic(out / "config.json", {"iql": config.to_dict(), "precision_in_use": agent.precision,
                                            "seed": seed, "dataset": dataset.source,
                                            "dataset_fingerprint": fingerprint, "transitions": len(data),
                                            "task": _task_name(task), "eval_every": eval_every,
                                            "eval_episodes": eval_episodes})

    def save_checkpoint() -> None:
        state = {"format": _FORMAT, "config": config.to_dict(), "seed": int(seed),
                 "dataset_fingerprint": fingerprint, "agent": agent.state_dict(),
                 "sampler": sampler.get_state(), "evaluations": evaluations}
        with atomic_path(ckpt_path) as tmp:
            torch.save(state, tmp)

    def run_eval() -> dict[str, Any]:
        res = evaluate(agent.policy(), task, episodes=eval_episodes, seed=int(seed) * 10_000 + agent.step,
                       online_reward=online_reward() if online_reward is not None else None)
        rec = {"step": agent.step, **{k: v for k, v in res.items() if not isinstance(v, list)}}
        evaluations.append(rec)
        _append_jsonl(out / "eval.jsonl", rec)
        _append_csv(out / "eval.csv", rec)
        log.info("IQL step %d: return %.1f ± %.1f, normalised %.1f", agent.step, res["return_mean"],
                 res["return_std"], res["normalized_mean"])
        agent.actor.train()
        return res

    bar = None
    if progress:
        bar = tqdm(total=config.max_steps, initial=agent.step, desc="IQL", unit="step", dynamic_ncols=True)
    t0, s0 = time.perf_counter(), agent.step
    agent.actor.train()
    end = config.max_steps if stop_at is None else min(int(stop_at), config.max_steps)
    while agent.step < end:
        want = (agent.step + 1) % log_every == 0
        m = agent.update(data.sample(config.batch_size, sampler), metrics=want)
        if want:
            rate = (agent.step - s0) / max(time.perf_counter() - t0, 1e-9)
            _append_jsonl(out / "train.jsonl", {"step": agent.step, **m, "updates_per_s": rate})
            if bar is not None:
                bar.set_postfix(v=f"{m['value_loss']:.3g}", q=f"{m['critic_loss']:.3g}", pi=f"{m['actor_loss']:.3g}")
        if bar is not None:
            bar.update(1)
        done = agent.step >= config.max_steps
        if task is not None and eval_every and agent.step % eval_every == 0 and not done:
            run_eval()
            save_checkpoint()
        elif agent.step % checkpoint_every == 0 or done or agent.step == end:
            save_checkpoint()
    if bar is not None:
        bar.close()
    if agent.step < config.max_steps:  # stopped early: resumable, not finished
        return IQLResult(agent=agent, out_dir=out, steps=agent.step, evaluations=evaluations, final=None,
                         resumed_from=resumed_from)
    final = None
    if task is not None and eval_episodes:
        if evaluations and evaluations[-1]["step"] == agent.step:
            final = evaluations[-1]
        else:
            run_eval()
            final = evaluations[-1]
            save_checkpoint()
    save_agent(out, agent, extra={"dataset_fingerprint": fingerprint, "seed": int(seed), "task": _task_name(task),
                                  "final_evaluation": final})
    return IQLResult(agent=agent, out_dir=out, steps=agent.step, evaluations=evaluations, final=final,
                     resumed_from=resumed_from)


def _task_name(task: Any) -> str | None:
    return None if task is None else (task if isinstance(task, str) else getattr(task, "name", str(task)))


def _load_checkpoint(path: Path, config: IQLConfig, fingerprint: str, seed: int) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated or foreign file
        raise CheckpointError(f"cannot read the IQL checkpoint ({exc})", file=path) from exc
    if state.get("format") != _FORMAT:
        raise CheckpointError("not an IQL checkpoint", file=path, field="format", found=state.get("format"),
                              expected=_FORMAT)
    saved = {"precision": "fp32", **state["config"]}  # checkpoints from before `precision` existed
    if saved != config.to_dict():
        diff = {k: (saved.get(k), v) for k, v in config.to_dict().items() if saved.get(k) != v}
        raise CheckpointError("checkpoint was written with another IQL config (use a new out_dir or resume=False)",
                              file=path, field="config", found={k: a for k, (a, _) in diff.items()},
                              expected={k: b for k, (_, b) in diff.items()})
    if state["dataset_fingerprint"] != fingerprint:
        raise CheckpointError("checkpoint was trained on another dataset", file=path, field="dataset_fingerprint",
                              found=state["dataset_fingerprint"][:12], expected=fingerprint[:12])
    if int(state["seed"]) != int(seed):
        raise CheckpointError("checkpoint was trained with another seed", file=path, field="seed",
                              found=state["seed"], expected=seed)
    return state


def _append_jsonl(path: Path, record: Mapping[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(dict(record)) + "\n")


def _append_csv(path: Path, record: Mapping[str, Any]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(record))
        if new:
            w.writeheader()
        w.writerow(dict(record))


def _truncate_logs(out: Path, step: int) -> None:
    """Drop log rows written after the checkpoint being resumed (they will be written again)."""
    for name in ("train.jsonl", "eval.jsonl"):
        p = out / name
        if p.exists():
            rows = [ln for ln in p.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
            with atomic_path(p) as tmp:
                tmp.write_text("".join(r + "\n" for r in rows))
    p = out / "eval.csv"
    if p.exists():
        with open(p, newline="") as f:
            rows = list(csv.DictReader(f))
        keep = [r for r in rows if int(r["step"]) <= step]
        with atomic_path(p) as tmp, open(tmp, "w", newline="") as f:
            if keep:
                w = csv.DictWriter(f, fieldnames=list(keep[0]))
                w.writeheader()
                w.writerows(keep)

"""The IQL learner: networks, optimisers and one update; the policy it acts with; saving it."""
from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ptrl.device import resolve_device
from ptrl.errors import CheckpointError
from ptrl.io import atomic_path, write_json_atomic
from ptrl.precision import resolve_precision
from ptrl.rl.iql.config import AGENT_JSON, AGENT_WEIGHTS, FORMAT, IQLConfig
from ptrl.rl.iql.networks import (
    IQLMLP,
    FlatAdam,
    FlatParameters,
    GaussianPolicy,
    IQLCriticEnsemble,
    cosine_lr,
    expectile_loss,
)


# ============================================================================ the learner
class IQL:
    """Networks, optimisers and the update. `update(batch)` is one gradient step on all networks."""
    def __init__(self, obs_dim: int, act_dim: int, config: IQLConfig, seed: int = 0, compile: bool = False,
                 device: str | torch.device = "cpu") -> None:
        """`compile=True` runs the two loss functions through `torch.compile` (fuses the elementwise
        work; ~10 % fewer CPU-seconds per update here, after ~10 s (fp32) to ~1 min (bf16) of
        compilation). Same math. `config.precision` picks fp32 or bf16 GEMMs (module docstring);
        `self.precision` is the one in use ("auto" resolved for this machine). The networks are
        initialised on the CPU from the seed (the same numbers on every device), then moved to `device`."""
        self.config, self.obs_dim, self.act_dim = config, int(obs_dim), int(act_dim)
        init = torch.Generator().manual_seed(int(seed))
        h = config.hidden_dims
        self.actor = GaussianPolicy(obs_dim, act_dim, h, init, config.dropout, config.log_std_min,
                                    config.log_std_max)
        self.critic = IQLCriticEnsemble(obs_dim + act_dim, h, init)
        self.target_critic = IQLCriticEnsemble(obs_dim + act_dim, h, init).requires_grad_(False)
        self.target_critic.load_state_dict(self.critic.state_dict())  # same key → same init
        self.value = IQLMLP([obs_dim, *h, 1], init)
        self.device = torch.device(device)
        for net in (self.actor, self.critic, self.target_critic, self.value):
            net.to(self.device)
        self._value = FlatParameters(self.value)
        self._critic = FlatParameters(self.critic)
        self._actor = FlatParameters(self.actor)
        self._target = FlatParameters(self.target_critic, with_grad=False)
        self.value_optimizer = FlatAdam([self._value])
        self.critic_optimizer = FlatAdam([self._critic])
        self.actor_optimizer = FlatAdam([self._actor])
        self.dropout_generator = torch.Generator().manual_seed(int(seed) + 1) if config.dropout else None
        self.step = 0
        self.precision = resolve_precision(config.precision, self.device)
        bf16 = self.precision == "bf16"
        self._trained_precision = lambda: torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16)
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
        x = torch.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
        a = self.actor(x.unsqueeze(0) if x.ndim == 1 else x).clamp_(-1.0, 1.0).cpu().numpy()
        return a[0] if x.ndim == 1 else a

    def policy(self) -> IQLPolicy:
        """A CPU copy of the actor for one-observation-at-a-time environment steps (no device round trips)."""
        actor = self.actor if self.device.type == "cpu" else copy.deepcopy(self.actor).cpu()
        return IQLPolicy(actor, augment_prev_reward=self.config.augment_prev_reward,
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
        self.device = next(actor.parameters()).device
        self.augment_prev_reward = augment_prev_reward
        self.goal_conditioned = goal_conditioned

    @torch.no_grad()
    def __call__(self, observation: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(observation, dtype=np.float32), device=self.device).unsqueeze(0)
        return self.actor(x).clamp_(-1.0, 1.0)[0].cpu().numpy()


# ============================================================================ saving the agent
def save_agent(path: str | Path, agent: IQL, extra: Mapping[str, Any] | None = None) -> Path:
    """Write the policy as `agent.safetensors` + `agent.json` in folder `path` (portable, no pickle)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().clone() for k, v in agent.actor.state_dict().items()}  # unshare the flat buffer
    with atomic_path(path / AGENT_WEIGHTS) as tmp:
        save_file(tensors, str(tmp))
    write_json_atomic(path / AGENT_JSON, {"format": FORMAT, "obs_dim": agent.obs_dim, "act_dim": agent.act_dim,
                                          "step": agent.step, "config": agent.config.to_dict(),
                                          **dict(extra or {})})
    return path


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> tuple[IQLPolicy, dict[str, Any]]:
    """Load a saved IQL policy from a run folder (or its `agent.json`) onto `device`; (policy, metadata)."""
    path = Path(path)
    folder = path.parent if path.name in (AGENT_JSON, AGENT_WEIGHTS) else path
    meta_file, weights_file = folder / AGENT_JSON, folder / AGENT_WEIGHTS
    if not meta_file.is_file() or not weights_file.is_file():
        raise CheckpointError("no saved IQL agent here", file=folder,
                              found=sorted(p.name for p in folder.iterdir()) if folder.is_dir() else "no folder",
                              expected=f"{AGENT_JSON} and {AGENT_WEIGHTS} (written by train_iql)")
    meta = json.loads(meta_file.read_text())
    if meta.get("format") != FORMAT:
        raise CheckpointError("unknown agent format", file=meta_file, field="format", found=meta.get("format"),
                              expected=FORMAT)
    config = IQLConfig.from_dict(meta["config"])
    actor = GaussianPolicy(meta["obs_dim"], meta["act_dim"], config.hidden_dims, torch.Generator(),
                           config.dropout, config.log_std_min, config.log_std_max)
    try:
        actor.load_state_dict(load_file(str(weights_file)))
    except RuntimeError as exc:
        raise CheckpointError(f"weights do not fit the saved config ({exc})", file=weights_file) from exc
    return IQLPolicy(actor.to(resolve_device(device)), augment_prev_reward=config.augment_prev_reward,
                     goal_conditioned=config.goal_conditioned), meta



"""Soft Actor-Critic (Haarnoja et al. 2018, automatic entropy tuning), in one readable file.

Used to make D4RL-style datasets (`ptrl collect`) and, later, by PEBBLE (its rewards may come from
the replay buffer after relabelling instead of from the environment).

Each update follows Stable-Baselines3's order, the yardstick SAC run behind the Hopper datasets (BENCHMARKS.md): the critic
step first, then the actor loss on the *updated* critic, together with the temperature loss (α for
both targets is read before its step, as SB3 does). Speed on a CPU comes from fewer Python/kernel
calls per update, not from threads: twin critics are one batched ensemble (`EnsembleCritic`), the
actor loss reads the critic through detached weights, and one Adam holds every parameter (Adam is
per-parameter and skips parameters without a gradient, so this equals SB3's three optimisers).
Use one torch thread per process (`torch.set_num_threads(1)`).
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import json
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ptrl.device import resolve_device
from ptrl.envs.make import episode_seed, make_env, mujoco_state
from ptrl.envs.registry import get_task
from ptrl.errors import CheckpointError, ConfigError
from ptrl.io import atomic_path, write_json_atomic
from ptrl.rl.buffer import ReplayBuffer
from ptrl.rl.checkpoint import load_run_checkpoint, save_run_checkpoint
from ptrl.rl.networks import EnsembleCritic, TanhGaussianPolicy
from ptrl.rl.rollout import rollout


@dataclasses.dataclass
class SACConfig:
    """Defaults: Stable-Baselines3 2.x SAC / Haarnoja et al. (2018b) Table 1."""
    lr: float = 3e-4                 # Adam, actor, critics and temperature
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005               # Polyak factor of the target critics
    hidden: tuple[int, ...] = (256, 256)
    num_critics: int = 2             # clipped double-Q
    init_alpha: float = 1.0          # SB3 "auto" starts at 1.0
    target_entropy: float | None = None  # None → −|A| (Haarnoja et al.)
    learning_starts: int = 100       # SB3 default (CORL / rlkit use 5000–10000 random steps)
    buffer_size: int = 1_000_000
    update_every: int = 1            # env steps between update blocks (SB3 train_freq)
    updates_per_block: int = 1       # gradient steps per block (SB3 gradient_steps); ratio 1:1
    squash_eps: float = 1e-6         # SB3's ε in log(1 − tanh(u)² + ε); 0 = the exact Jacobian

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        for name in ("lr", "batch_size", "buffer_size", "update_every", "updates_per_block"):
            if getattr(self, name) <= 0:
                raise ConfigError("must be positive", field=name, found=getattr(self, name), expected="> 0")
        if not 0 < self.tau <= 1 or not 0 <= self.gamma <= 1:
            raise ConfigError("tau must be in (0, 1] and gamma in [0, 1]", field="tau/gamma",
                              found=(self.tau, self.gamma))


class SAC:
    """The agent: policy, twin critics with targets, learned temperature α."""
    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig | None = None, *,
                 action_low: np.ndarray | None = None, action_high: np.ndarray | None = None,
                 seed: int = 0, device: str | torch.device = "cpu") -> None:
        """Networks are initialised on the CPU (the same numbers everywhere), then moved to `device`;
        the policy's noise comes from a CPU generator, so a GPU run draws the CPU run's noise."""
        self.config = cfg = config or SACConfig()
        self.device = resolve_device(device)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        torch.manual_seed(seed)  # parameter init only; sampling uses self.generator
        self.actor = TanhGaussianPolicy(obs_dim, act_dim, cfg.hidden, action_low, action_high,
                                        squash_eps=cfg.squash_eps)
        self.critic = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.num_critics)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.critic_target.to(self.device)
        self.log_alpha = torch.nn.Parameter(torch.tensor(float(np.log(cfg.init_alpha)), device=self.device))
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        self.optimizer = torch.optim.Adam(
            [*self.actor.parameters(), *self.critic.parameters(), self.log_alpha], lr=cfg.lr, foreach=True)
        self.generator = torch.Generator().manual_seed(seed)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.num_updates = 0

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.exp())

    # ------------------------------------------------------------------ acting
    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) for one observation (ds,) or a batch (B, ds)."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
        single = x.ndim == 1
        a, _ = self.actor(x.unsqueeze(0) if single else x, deterministic=deterministic, with_log_prob=False,
                          generator=self.generator)
        a = a.cpu().numpy()
        return a[0] if single else a

    # ------------------------------------------------------------------ learning
    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One gradient step on obs (B, ds), act (B, da), rew (B,), next_obs (B, ds), done (B,)."""
        cfg = self.config
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        obs, act, rew, next_obs, done = batch["obs"], batch["act"], batch["rew"], batch["next_obs"], batch["done"]
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_act, next_logp = self.actor(next_obs, generator=self.generator)
            next_q = self.critic_target(next_obs, next_act).min(0).values - alpha * next_logp  # (B,)
            target = rew + cfg.gamma * (1.0 - done) * next_q  # (B,)
        pi_act, logp = self.actor(obs, generator=self.generator)  # (B, da), (B,)
        q = self.critic(obs, act)  # (E, B)
        critic_loss = 0.5 * (q - target).pow(2).mean(1).sum()  # SB3: ½ Σ_e MSE_e
        self.optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.optimizer.step()  # critic only: the other parameters have no gradient
        q_pi = self.critic(obs, pi_act, detach=True).min(0).values  # updated critic, no critic gradients
        actor_loss = (alpha * logp - q_pi).mean()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.optimizer.zero_grad(set_to_none=True)
        (actor_loss + alpha_loss).backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, cfg.tau)
        self.num_updates += 1
        return {"critic_loss": float(critic_loss.detach()), "actor_loss": float(actor_loss.detach()), "alpha": float(alpha),
                "entropy": float(-logp.detach().mean())}

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
                "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                "num_updates": self.num_updates, "config": dataclasses.asdict(self.config),
                "obs_dim": self.obs_dim, "act_dim": self.act_dim}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])

    def save_policy(self, path: str | Path) -> None:
        """The actor alone (for rollouts of a 'medium' or 'expert' policy), atomically."""
        with atomic_path(path) as tmp:
            torch.save({"actor": self.actor.state_dict(), "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                        "hidden": self.config.hidden}, tmp)


def load_policy(path: str | Path) -> TanhGaussianPolicy:
    """A saved actor (see `SAC.save_policy`)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        pol = TanhGaussianPolicy(state["obs_dim"], state["act_dim"], tuple(state["hidden"]))
        pol.load_state_dict(state["actor"])
    except (OSError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"cannot load SAC policy ({exc})", file=path) from exc
    return pol.eval()


# ---------------------------------------------------------------------- training loop
@dataclasses.dataclass
class SACState:
    """What a SAC run has done so far (checkpointed as a dict beside the agent and the buffer)."""

    step: int = 0
    episodes: int = 0
    curve: list[tuple] = dataclasses.field(default_factory=list)  # curve.csv rows
    evals: list[tuple] = dataclasses.field(default_factory=list)  # eval.csv rows
    cut_step: int | None = None  # env step at which the stop_return cut was reached
    wall: float = 0.0
    done: bool = False


@dataclasses.dataclass
class SACRunConfig:
    """How long to train and what to record (the agent's own settings live in SACConfig)."""
    task: str = "hopper"
    total_steps: int = 300_000           # the SB3 yardstick's budget (BENCHMARKS.md, SAC yardstick)
    seed: int = 0
    checkpoint_every: int = 10_000       # env steps; written at the next episode end
    eval_every: int = 0                  # env steps; 0 = no separate deterministic evaluation
    eval_episodes: int = 5
    stop_return: float | None = None     # record the cut when mean of last `stop_window` returns ≥ this
    stop_window: int = 10
    stop_at_cut: bool = False            # end training at the cut (medium-replay collection)
    progress: bool = True
    device: str = "cpu"                  # auto | cpu | cuda[:N] (ptrl.device); checkpoints load on any


_EVAL_HEADER = ("env_steps", "eval_return_mean", "eval_return_std")


def train_sac(cfg: SACRunConfig, sac_cfg: SACConfig | None = None, run_dir: str | Path | None = None, *,
              reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], float] | None = None,
              on_episode: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train SAC on `cfg.task`, resuming from `run_dir/checkpoint` if one exists.

    Writes to run_dir: `curve.csv` (env_steps, episode_return, episode_length, wall_s, alpha),
    `eval.csv`, `checkpoint/` (agent + buffer + RNG, written at episode ends), `policy_cut.pt`
    (actor at the stop_return cut), `policy_final.pt`, `result.json`. `reward_fn(obs, act, next_obs)`
    replaces the environment reward for learning (env rewards are still stored and logged).
    Returns the result dict (also in result.json); `buffer` holds the ReplayBuffer.
    """
    torch.set_num_threads(1)
    sac_cfg = sac_cfg or SACConfig()
    run = Path(run_dir) if run_dir is not None else None
    env = make_env(cfg.task)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    qpos0, qvel0 = mujoco_state(env)
    agent = SAC(obs_dim, act_dim, sac_cfg, action_low=low, action_high=high, seed=cfg.seed, device=cfg.device)
    buffer = ReplayBuffer(obs_dim, act_dim, min(sac_cfg.buffer_size, cfg.total_steps),
                          nq=qpos0.size, nv=qvel0.size)
    rng = np.random.default_rng(cfg.seed)
    st = SACState()
    if run is not None and (run / "checkpoint" / "state.pt").exists():
        st, buffer = _load_checkpoint(run / "checkpoint", agent, rng)
        _rewrite_csv(run / "curve.csv", st.curve)
        _rewrite_csv(run / "eval.csv", st.evals, header=_EVAL_HEADER)
    if run is not None:
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run / "config.json", {"train": dataclasses.asdict(cfg), "sac": dataclasses.asdict(sac_cfg)})
        if not (run / "curve.csv").exists():
            _rewrite_csv(run / "curve.csv", [])
        if cfg.eval_every and not (run / "eval.csv").exists():
            _rewrite_csv(run / "eval.csv", [], header=_EVAL_HEADER)
    recent = deque((r for _, r, *_ in st.curve[-cfg.stop_window:]), maxlen=cfg.stop_window)
    obs, _ = env.reset(seed=episode_seed(cfg.seed, st.episodes))
    ep_ret, ep_len, last_ckpt = 0.0, 0, st.step
    metrics: dict[str, float] = {}
    t0 = time.perf_counter() - st.wall
    step = st.step
    finished = st.done and (step >= cfg.total_steps or (cfg.stop_at_cut and st.cut_step is not None))
    bar = None if finished else _progress(cfg, st.step)
    while step < cfg.total_steps and not finished:
        qpos, qvel = mujoco_state(env)
        if step < sac_cfg.learning_starts:
            act = rng.uniform(low, high).astype(np.float32)
        else:
            act = agent.act(obs)
        next_obs, rew, term, trunc, _ = env.step(act)
        train_rew = float(rew) if reward_fn is None else float(reward_fn(obs, act, next_obs))
        buffer.add(obs, act, train_rew, next_obs, term, trunc, qpos=qpos, qvel=qvel, env_reward=float(rew))
        step += 1
        ep_ret += float(rew)
        ep_len += 1
        if step >= sac_cfg.learning_starts and step % sac_cfg.update_every == 0:
            for _ in range(sac_cfg.updates_per_block):
                metrics = agent.update(buffer.sample(sac_cfg.batch_size, rng))
        if term or trunc:
            wall = time.perf_counter() - t0
            row = (step, round(ep_ret, 3), ep_len, round(wall, 1), round(metrics.get("alpha", 1.0), 5))
            st.curve.append(row)
            recent.append(ep_ret)
            if run is not None:
                with open(run / "curve.csv", "a", newline="") as f:
                    csv.writer(f).writerow(row)
            st.episodes += 1
            if on_episode is not None:
                on_episode({"step": step, "return": ep_ret, "length": ep_len})
            if bar is not None:
                bar.set_postfix(ret=f"{ep_ret:.0f}", avg10=f"{np.mean(recent):.0f}", alpha=f"{metrics.get('alpha', 1):.3f}")
            if (cfg.stop_return is not None and st.cut_step is None and len(recent) == cfg.stop_window
                    and np.mean(recent) >= cfg.stop_return):
                st.cut_step = step
                if run is not None:
                    agent.save_policy(run / "policy_cut.pt")
            obs, _ = env.reset(seed=episode_seed(cfg.seed, st.episodes))
            ep_ret, ep_len = 0.0, 0
            if cfg.eval_every and step // cfg.eval_every > (step - row[2]) // cfg.eval_every:
                m, s = evaluate_policy(agent, cfg.task, cfg.eval_episodes, seed=10_000 + step)
                st.evals.append((step, round(m, 2), round(s, 2)))
                if run is not None:
                    with open(run / "eval.csv", "a", newline="") as f:
                        csv.writer(f).writerow(st.evals[-1])
            if st.cut_step is not None and cfg.stop_at_cut:
                break
            if run is not None and step - last_ckpt >= cfg.checkpoint_every:
                st.step, st.wall = step, time.perf_counter() - t0
                _save_checkpoint(run / "checkpoint", agent, rng, buffer, st)
                last_ckpt = step
        else:
            obs = next_obs
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    buffer.end_episode()
    if not finished:
        st.step, st.wall = step, time.perf_counter() - t0
        if run is not None:  # final state, so a caller killed after training does not train again
            st.done = True
            _save_checkpoint(run / "checkpoint", agent, rng, buffer, st)
    result = {"task": cfg.task, "env_steps": step, "episodes": st.episodes, "updates": agent.num_updates,
              "wall_s": round(st.wall, 1), "cut_step": st.cut_step,
              "last10_return": float(np.mean([r for _, r, *_ in st.curve[-10:]])) if st.curve else None}
    if run is not None:
        agent.save_policy(run / "policy_final.pt")
        write_json_atomic(run / "result.json", result)
    env.close()
    return {**result, "buffer": buffer, "agent": agent}


def evaluate_policy(agent: SAC, task: str, episodes: int = 5, seed: int = 0,
                    deterministic: bool = True) -> tuple[float, float]:
    """Mean and std of the return over `episodes` episodes of `ptrl.rl.rollout` (deterministic by default)."""
    returns = rollout(agent, get_task(task), episodes, seed, deterministic=deterministic).episode_returns
    return float(np.mean(returns)), float(np.std(returns))


# ---------------------------------------------------------------------- checkpoint helpers
def _save_checkpoint(folder: Path, agent: SAC, rng: np.random.Generator, buffer: ReplayBuffer,
                     st: SACState) -> None:
    save_run_checkpoint(folder, buffer, {"agent": agent.state_dict(), "rng": rng.bit_generator.state,
                                         "st": dataclasses.asdict(st)})


def _load_checkpoint(folder: Path, agent: SAC, rng: np.random.Generator) -> tuple[SACState, ReplayBuffer]:
    state, buffer = load_run_checkpoint(folder, "SAC")
    agent.load_state_dict(state["agent"])
    rng.bit_generator.state = state["rng"]
    st = SACState(**state["st"])
    st.curve = [tuple(r) for r in st.curve]
    st.evals = [tuple(r) for r in st.evals]
    return st, buffer


def _rewrite_csv(path: Path, rows: list, header=("env_steps", "episode_return", "episode_length", "wall_s", "alpha")) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)


def _progress(cfg: SACRunConfig, initial: int):
    if not cfg.progress:
        return None

    return tqdm(total=cfg.total_steps, initial=initial, desc=f"SAC {cfg.task}", unit="step", mininterval=2.0)


def load_result(run_dir: str | Path) -> dict[str, Any]:
    return json.loads((Path(run_dir) / "result.json").read_text())

"""Policy episodes recorded as a dataset, MuJoCo state included (SAC's evaluations, PEBBLE's criterion
scores, videos, reports). Episode e is reset with `episode_seed(seed, e)`."""
from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ptrl.data.episodes import EpisodeDataset
from ptrl.envs.make import episode_seed, make_env, mujoco_state
from ptrl.envs.registry import TaskSpec
from ptrl.rl.buffer import ReplayBuffer

__all__ = ["Agent", "rollout"]


class Agent(Protocol):
    """What a rollout needs of an agent (SAC has it)."""

    obs_dim: int
    act_dim: int

    def act(self, obs: np.ndarray, deterministic: bool = False) -> Any: ...


def rollout(agent: Agent, spec: TaskSpec, episodes: int, seed: int, *, deterministic: bool = True) -> EpisodeDataset:
    """Policy episodes with MuJoCo state, as a dataset (env rewards in `rewards`)."""
    env = make_env(spec)
    q0, v0 = mujoco_state(env)
    buf = ReplayBuffer(agent.obs_dim, agent.act_dim, episodes * spec.max_episode_steps, nq=q0.size, nv=v0.size)
    for e in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, e))
        done = False
        while not done:
            qpos, qvel = mujoco_state(env)
            act = agent.act(obs, deterministic=deterministic)
            nxt, r, term, trunc, _ = env.step(act)
            buf.add(obs, act, float(r), nxt, bool(term), bool(trunc), qpos=qpos, qvel=qvel)
            done = term or trunc
            obs = nxt
        buf.end_episode()
    env.close()
    return buf.to_dataset(source="<pebble evaluation>")

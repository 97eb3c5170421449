"""The episode loop of every policy evaluation: `episode_steps` runs one episode step by step.

`rollout` records policy episodes as a dataset, MuJoCo state included (SAC's evaluations, PEBBLE's
criterion scores, videos, reports; episode e reset with `episode_seed(seed, e)`); `ptrl.rl.evaluate`
scores a policy on the task (episode i reset with the official seed + i). Training loops (SAC,
PEBBLE) keep their own loops, because they learn between steps.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import numpy as np

from ptrl.data.episodes import EpisodeDataset
from ptrl.envs.make import episode_seed, make_env, mujoco_state
from ptrl.envs.registry import TaskSpec
from ptrl.rl.buffer import ReplayBuffer

__all__ = ["Agent", "Step", "episode_steps", "rollout"]


@dataclasses.dataclass
class Step:
    """One environment step: the observation acted on, the action, and what the environment returned."""

    obs: Any
    action: np.ndarray
    reward: float
    next_obs: Any
    terminated: bool
    truncated: bool
    info: dict[str, Any]


def episode_steps(env: Any, act: Callable[[Any], np.ndarray], reset_seed: int,
                  max_steps: int | None = None) -> Iterator[Step]:
    """Reset with `reset_seed`, then step `act(obs)` until the episode ends (or `max_steps` steps)."""
    obs, _ = env.reset(seed=int(reset_seed))
    t = 0
    while max_steps is None or t < max_steps:
        action = act(obs)
        nxt, reward, terminated, truncated, info = env.step(action)
        yield Step(obs, action, float(reward), nxt, bool(terminated), bool(truncated), info)
        t += 1
        if terminated or truncated:
            return
        obs = nxt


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
    state: list[tuple[np.ndarray, np.ndarray]] = []

    def act(obs: Any) -> np.ndarray:
        state.append(mujoco_state(env))  # the state the action is taken in
        return agent.act(obs, deterministic=deterministic)

    for e in range(episodes):
        for step in episode_steps(env, act, episode_seed(seed, e)):
            qpos, qvel = state.pop()
            buf.add(step.obs, step.action, step.reward, step.next_obs, step.terminated, step.truncated,
                    qpos=qpos, qvel=qvel)
        buf.end_episode()
    env.close()
    return buf.to_dataset(source="<pebble evaluation>")

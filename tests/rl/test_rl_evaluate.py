"""Evaluation in the real environment: deterministic episodes, D4RL-normalised score, success, r̂ in the loop."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ptrl.envs.registry import get_task
from ptrl.errors import ConfigError
from ptrl.rl.evaluate import RewardModelInLoop, evaluate, flatten_observation
from ptrl.rl.iql import IQL, IQLConfig


def test_hopper_short_episodes_finite_and_normalised_formula():
    agent = IQL(11, 3, IQLConfig(hidden_dims=(32, 32)), seed=0)
    res = evaluate(agent.policy(), "hopper", episodes=2, seed=0, max_episode_steps=50)
    assert res["episodes"] == 2 and len(res["returns"]) == 2
    assert all(np.isfinite(res["returns"])) and all(1 <= n <= 50 for n in res["lengths"])
    spec = get_task("hopper")
    expected = [100 * (r - spec.ref_min_score) / (spec.ref_max_score - spec.ref_min_score) for r in res["returns"]]
    np.testing.assert_allclose(res["normalized"], expected)
    assert res["normalized_mean"] == pytest.approx(np.mean(expected))
    assert res["return_std"] == pytest.approx(np.std(res["returns"]))
    assert res["success_rate"] is None  # Hopper reports no success
    again = evaluate(agent.policy(), "hopper", episodes=2, seed=0, max_episode_steps=50)
    assert again["returns"] == res["returns"]  # deterministic policy, seeded resets


def test_actions_are_clipped_and_any_callable_works():
    seen = []

    def wild(obs):
        seen.append(obs.shape)
        return np.full(3, 7.0)  # outside the action space: must be clipped to 1

    res = evaluate(wild, "hopper", episodes=1, seed=1, max_episode_steps=5)
    assert seen[0] == (11,) and np.isfinite(res["return_mean"])


def test_flatten_observation_layouts():
    ob = {"observation": np.arange(4.0), "achieved_goal": np.zeros(2), "desired_goal": np.array([7.0, 8.0])}
    np.testing.assert_array_equal(flatten_observation(ob), np.arange(4.0, dtype=np.float32))
    np.testing.assert_array_equal(flatten_observation(ob, goal_conditioned=True), [0, 1, 2, 3, 7, 8])
    assert flatten_observation(np.ones((1, 3))).shape == (3,)
    with pytest.raises(ConfigError, match="dict observation without the expected keys"):
        flatten_observation({"obs": np.zeros(2)})


class _SumReward(torch.nn.Module):
    """A stand-in reward model with the RewardModel call signature: r̂_t = Σ_window a (records windows)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = []

    def forward(self, observations, actions, timesteps, mask=None):
        from ptrl.models.base import RewardOutput

        self.calls.append((observations.shape[1], timesteps.tolist()))
        r = actions.sum(-1).cumsum(1)  # (1, L)
        return RewardOutput(score=r[:, -1], rewards=r, weights=None, attention=None)


def test_prev_reward_policy_gets_r_hat_of_the_previous_step():
    model = _SumReward()
    feed = RewardModelInLoop(model, window=3, transform=lambda r: 10.0 * r)
    inputs = []

    class Policy:
        augment_prev_reward = True

        def __call__(self, obs):
            inputs.append(obs.copy())
            return np.full(3, 0.1)

    evaluate(Policy(), "hopper", episodes=2, seed=0, max_episode_steps=5, online_reward=feed)
    assert inputs[0].shape == (12,) and inputs[0][-1] == 0.0  # r̂_{−1} = 0 at the episode start
    # window sums of a = 0.3 per step, capped at 3 steps, then ×10
    np.testing.assert_allclose([x[-1] for x in inputs[1:5]], [3.0, 6.0, 9.0, 9.0], rtol=1e-5)
    assert inputs[5][-1] == 0.0  # reset at the second episode
    assert [c[0] for c in model.calls[:4]] == [1, 2, 3, 3] and model.calls[3][1] == [[1, 2, 3]]
    with pytest.raises(ConfigError, match="needs an online reward model"):
        evaluate(Policy(), "hopper", episodes=1)


def test_episode_steps_stops_at_the_end_or_the_cap():
    """The shared episode loop: reset with the given seed, one Step per env step, stop at the end."""
    from ptrl.envs.make import make_env
    from ptrl.rl.rollout import episode_steps

    env = make_env("hopper")
    try:
        steps = list(episode_steps(env, lambda obs: np.zeros(3, np.float32), reset_seed=3))
        assert steps and (steps[-1].terminated or steps[-1].truncated)
        assert not any(s.terminated or s.truncated for s in steps[:-1])
        np.testing.assert_array_equal(steps[1].obs, steps[0].next_obs)
        again = list(episode_steps(env, lambda obs: np.zeros(3, np.float32), reset_seed=3))
        assert [s.reward for s in again] == [s.reward for s in steps]  # the reset seed decides the episode
        assert len(list(episode_steps(env, lambda obs: np.zeros(3, np.float32), reset_seed=3, max_steps=5))) == 5
    finally:
        env.close()

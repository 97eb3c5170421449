"""Task registry: D4RL reference scores (d4rl/infos.py), domains, and clear errors."""
from __future__ import annotations

import pytest

from ptrl.envs import get_task, list_tasks
from ptrl.envs.make import make_env, mujoco_state
from ptrl.errors import ConfigError


@pytest.mark.parametrize("name, lo, hi", [
    ("hopper", -20.272305, 3234.3), ("walker2d", 1.629008, 4592.3), ("halfcheetah", -280.178953, 12135.0),
    ("pointmaze-umaze", 23.85, 161.86), ("pointmaze-medium", 13.13, 277.39), ("pointmaze-large", 6.7, 273.99),
    ("antmaze-medium", 0.0, 1.0),
])
def test_d4rl_reference_scores(name, lo, hi):
    spec = get_task(name)
    assert (spec.ref_min_score, spec.ref_max_score) == (lo, hi)
    assert spec.normalized_score(lo) == pytest.approx(0.0)
    assert spec.normalized_score(hi) == pytest.approx(100.0)


def test_domains_and_limits():
    assert get_task("walker2d").gym_id == "Walker2d-v5" and get_task("walker2d").max_episode_steps == 1000
    assert get_task("pointmaze-large").max_episode_steps == 800
    assert {t.domain for t in list_tasks()} >= {"locomotion", "antmaze", "maze2d", "robomimic"}


def test_unknown_task_lists_known_ones():
    with pytest.raises(ConfigError, match="unknown task.*hopper"):
        get_task("hoper")


def test_robosuite_tasks_are_registered_with_their_robomimic_settings():
    lift, can = get_task("lift"), get_task("can")
    assert get_task("pickplacecan") is can  # robosuite's own name is an alias
    assert (lift.domain, lift.max_episode_steps, lift.ref_min_score, lift.ref_max_score) == ("robomimic", 500, 0, 1)
    assert can.normalized_score(1.0) == 100.0  # the score is the success rate in %


@pytest.mark.parametrize("name, nq, obs", [("hopper", 6, 11), ("walker2d", 9, 17)])
def test_envs_make_and_expose_state(name, nq, obs):
    env = make_env(name)
    o, _ = env.reset(seed=0)
    qpos, qvel = mujoco_state(env)
    assert o.shape == (obs,) and qpos.shape == (nq,) and qvel.shape == (nq,)
    assert env.spec.max_episode_steps == 1000
    env.close()

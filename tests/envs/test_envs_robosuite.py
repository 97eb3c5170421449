"""robosuite Lift / Can through Gymnasium: robomimic's observation, seeded resets, MuJoCo state, success."""
from __future__ import annotations

import numpy as np
import pytest

from ptrl.data import robomimic
from ptrl.envs.make import make_env, mujoco_state, set_mujoco_state
from ptrl.envs.robosuite import ROBOMIMIC_OBS_KEYS, robomimic_obs
from ptrl.errors import ConfigError


@pytest.fixture(scope="module")
def lift():
    env = make_env("lift")
    yield env
    env.close()


def test_observation_is_robomimics_keys_in_order(lift):
    obs, info = lift.reset(seed=0)
    raw = lift.unwrapped.robosuite_env._get_observations(force_update=True)
    assert obs.shape == (49,) == lift.observation_space.shape and info == {"success": False}
    np.testing.assert_array_equal(obs[:10], raw["object-state"])
    np.testing.assert_array_equal(obs[-4:], np.r_[raw["robot0_gripper_qpos"], raw["robot0_gripper_qvel"]])
    assert robomimic_obs(raw).shape == (49,) and ROBOMIMIC_OBS_KEYS == robomimic.ROBOMIMIC_OBS_KEYS
    with pytest.raises(ConfigError, match="without a renderer"):
        lift.unwrapped.render()
    assert lift.action_space.shape == (7,) and lift.spec.max_episode_steps == 500


def test_a_seed_fixes_the_episode(lift):
    a, _ = lift.reset(seed=3)
    b, _ = lift.reset(seed=4)
    c, _ = lift.reset(seed=3)
    np.testing.assert_array_equal(a, c)
    assert not np.array_equal(a[:3], b[:3])  # the cube's placement is drawn from the seed


def test_state_round_trip_and_success_ends_the_episode(lift):
    lift.reset(seed=1)
    for _ in range(5):
        lift.step(lift.action_space.sample())
    qpos, qvel = mujoco_state(lift)
    rs = lift.unwrapped.robosuite_env
    set_mujoco_state(lift, qpos + 0.0, np.zeros_like(qvel))
    np.testing.assert_array_equal(mujoco_state(lift)[0], qpos)
    # lift the cube by hand, 10 cm above the table: robosuite calls that a success, reward 1, and the episode ends
    cube = rs.sim.model.get_joint_qpos_addr(rs.cube.joints[0])[0]
    qpos = qpos.copy()
    qpos[cube + 2] += 0.1
    set_mujoco_state(lift, qpos, np.zeros_like(qvel))
    _, reward, terminated, truncated, info = lift.step(np.zeros(7))
    assert (reward, terminated, truncated, info["success"]) == (1.0, True, False, True)


def test_can_has_its_own_object_block():
    env = make_env("can")
    obs, _ = env.reset(seed=0)
    raw = env.unwrapped.robosuite_env._get_observations(force_update=True)
    assert obs.shape == (53,)
    np.testing.assert_array_equal(obs[7:10], raw["Can_pos"])  # robosuite puts can→gripper first
    env.close()


@pytest.mark.parametrize("env_name", sorted(robomimic.MODEL_DIMS))
def test_the_reader_knows_each_scenes_state_size(env_name):
    env = make_env(robomimic.TASK_OF_ENV[env_name])
    m = env.unwrapped.model
    assert (m.nq, m.nv) == robomimic.MODEL_DIMS[env_name]
    env.close()

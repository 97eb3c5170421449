"""robosuite's Lift and PickPlaceCan as Gymnasium environments, seen as robomimic sees them.

The paper's robosuite rows train on robomimic's low-dimensional datasets. There the observation is
the concatenation of nine keys in a fixed order (the official `qlearning_robosuite_dataset`):
the object state, then the arm's joint positions, their cosines and sines, joint velocities, the
end-effector position and quaternion, and the gripper's finger positions and velocities
(`ROBOMIMIC_OBS_KEYS`; 49 numbers for Lift, 53 for Can). The reward is robosuite's sparse success
reward (1 on the step the task is solved) and an episode ends on success, as robomimic's rollouts do;
the time limit (horizon 500) is Gymnasium's TimeLimit from `ptrl.envs.make_env`.

`reset(seed=s)` reseeds robosuite's own generator, which draws the object placement and the
robot's initial joint noise, so an episode is a function of its seed. The model itself is drawn
once, from a fixed seed (robosuite sizes Lift's cube at random when it builds the model), so every
instance of a task is the same robot scene. The MuJoCo state is exposed as
`model` / `data` / `set_state(qpos, qvel)` like Gymnasium's MuJoCo environments, so datasets store
qpos/qvel and `ptrl.envs.render` can draw any stored row. `render()` shows the two cameras robomimic
records, the front `agentview` above the wrist camera `robot0_eye_in_hand` (docs/tasks.md).
"""
from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np

import ptrl.envs.gl  # noqa: F401  (MUJOCO_GL / PYOPENGL_PLATFORM before robosuite picks its own)
from ptrl.errors import ConfigError

CAMERAS = ("agentview", "robot0_eye_in_hand")
MODEL_SEED = 0  # the seed of robosuite's model-time draws (object sizes)
#: The official reader's observation keys, in order (ptrl.data.robomimic reads files with the same
#: tuple; envs and data sit side by side, so each holds it and a test checks they agree).
ROBOMIMIC_OBS_KEYS = ("object", "robot0_joint_pos", "robot0_joint_pos_cos", "robot0_joint_pos_sin",
                      "robot0_joint_vel", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos",
                      "robot0_gripper_qvel")
GYM_IDS = {"Lift": "ptrl/Lift-v0", "PickPlaceCan": "ptrl/PickPlaceCan-v0"}


def _quiet_robosuite() -> None:
    """Drop robosuite's import-time notes (robots and IK solvers ptrl does not use) and its INFO line
    per controller load; its errors still show. A filter on the logger survives robosuite's own setup."""
    log = logging.getLogger("robosuite_logs")
    if not any(getattr(f, "_ptrl", False) for f in log.filters):
        def keep(record: logging.LogRecord) -> bool:
            return record.levelno >= logging.ERROR

        keep._ptrl = True  # type: ignore[attr-defined]
        log.addFilter(keep)


def robomimic_obs(obs: dict[str, np.ndarray], keys: tuple[str, ...] = ROBOMIMIC_OBS_KEYS) -> np.ndarray:
    """One flat float64 vector of robosuite's observation dict, in robomimic's key order."""
    return np.concatenate([np.asarray(obs["object-state" if k == "object" else k], np.float64).ravel()
                           for k in keys])


class RobosuiteEnv(gym.Env):
    """A robosuite manipulation task with robomimic's flat low-dim observation and sparse reward."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str, robots: str = "Panda", control_freq: int = 20, render_mode: str | None = None,
                 width: int = 256, height: int = 256, cameras: tuple[str, ...] = CAMERAS) -> None:
        _quiet_robosuite()
        import robosuite

        self.task, self.render_mode, self.width, self.height, self.cameras = task, render_mode, width, height, cameras
        # ignore_done: Gymnasium's TimeLimit ends episodes; hard_reset=False keeps one MjModel for the
        # env's life, so stored states and cached renderers stay valid across resets.
        # robosuite draws some object sizes (Lift's cube: 2.0-2.2 cm) from its generator when it builds
        # the model; a fixed seed there makes every env instance the same scene (resets reseed it)
        self._env = robosuite.make(task, robots=robots, control_freq=control_freq, has_renderer=False,
                                   has_offscreen_renderer=render_mode is not None, use_camera_obs=False,
                                   reward_shaping=False, ignore_done=True, hard_reset=False, horizon=10**9,
                                   seed=MODEL_SEED)
        obs = self._env.reset()
        dim = robomimic_obs(obs).shape[0]
        low, high = self._env.action_spec
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float64)
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32), np.asarray(high, np.float32))

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:  # robosuite's samplers hold this very Generator, so reseed it in place
            self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        obs = self._env.reset()
        return robomimic_obs(obs), {"success": False}

    def step(self, action: np.ndarray):
        obs, reward, _, info = self._env.step(np.asarray(action, np.float64))
        success = bool(self._env._check_success())
        return robomimic_obs(obs), float(reward), success, False, {**info, "success": success}

    def render(self) -> np.ndarray:
        """(len(cameras)·height, width, 3) uint8: the cameras stacked top to bottom."""
        if self.render_mode is None:
            raise ConfigError("this environment was made without a renderer", field="render_mode", found=None,
                              expected="make_env(task, render=True)")
        return render_cameras(self._env.sim, self.cameras, self.width, self.height)

    def close(self) -> None:
        self._env.close()

    # ------------------------------------------------------------------ MuJoCo state (as Gymnasium's MujocoEnv)
    @property
    def model(self):
        return self._env.sim.model._model

    @property
    def data(self):
        return self._env.sim.data._data

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        sim = self._env.sim
        sim.data.qpos[:] = qpos
        sim.data.qvel[:] = qvel
        sim.forward()

    @property
    def robosuite_env(self) -> Any:
        """The wrapped robosuite environment (object positions, bins, the success check)."""
        return self._env


def render_cameras(sim, cameras: tuple[str, ...], width: int, height: int) -> np.ndarray:
    """Render each camera (robosuite draws upside down) and stack them; leaves no context current.

    robosuite makes its EGL context current once, in the thread that created it; ptrl renders from
    worker threads, so each render makes the context current and releases it afterwards.
    """
    ctx = sim._render_context_offscreen.gl_ctx
    ctx.make_current()
    try:
        views = [sim.render(camera_name=c, width=width, height=height)[::-1] for c in cameras]
    finally:
        _release(ctx)
    return np.ascontiguousarray(np.concatenate(views, axis=0), dtype=np.uint8)


def _release(ctx) -> None:
    if type(ctx).__name__ == "EGLGLContext":
        from robosuite.renderers.context import egl_context

        egl = egl_context.EGL
        egl.eglMakeCurrent(egl_context.EGL_DISPLAY, egl.EGL_NO_SURFACE, egl.EGL_NO_SURFACE, egl.EGL_NO_CONTEXT)


def register() -> None:
    """Register `ptrl/Lift-v0` and `ptrl/PickPlaceCan-v0` with Gymnasium (idempotent)."""
    for task, gym_id in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(gym_id, entry_point=RobosuiteEnv, kwargs={"task": task})

"""Do the shipped datasets' transitions replay the same under this mujoco? (issue #16: one mujoco for
Gymnasium's v5 tasks and robosuite.)

For the first episodes of each dataset: set the env to the stored (qpos_t, qvel_t), step the stored
action a_t, and compare the next state with the stored (qpos_{t+1}, qvel_{t+1}). Prints one JSON line:
mujoco and gymnasium versions, and per dataset the largest absolute difference and the transitions
checked. Optionally checks that robosuite's Lift and PickPlaceCan make, reset and step.

    python benchmarks/mujoco_replay.py DATA_DIR [--episodes 3] [--robosuite]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def replay(path: Path, gym_id: str, episodes: int) -> dict:
    import gymnasium as gym

    from ptrl.data import load_d4rl_hdf5

    ds = load_d4rl_hdf5(path)
    env = gym.make(gym_id).unwrapped
    env.reset(seed=0)
    worst, n, off = 0.0, 0, 0
    for e in range(min(episodes, len(ds.episode_starts))):
        lo, hi = int(ds.episode_starts[e]), int(ds.episode_ends[e])
        for t in range(lo, hi - 1):
            env.set_state(ds.qpos[t], ds.qvel[t])
            env.step(ds.actions[t])
            q, v = env.data.qpos.copy(), env.data.qvel.copy()
            d = max(float(np.abs(q - ds.qpos[t + 1]).max()), float(np.abs(v - ds.qvel[t + 1]).max()))
            worst, n, off = max(worst, d), n + 1, off + (d > 1e-5)
    env.close()
    return {"max_abs_diff": worst, "transitions": n, "over_1e-5": off}


def robosuite_check() -> dict:
    out = {}
    try:
        import robosuite
    except Exception as exc:  # noqa: BLE001
        return {"import": f"{type(exc).__name__}: {exc}"[:300]}
    out["version"] = robosuite.__version__
    for task in ("Lift", "PickPlaceCan"):
        try:
            env = robosuite.make(task, robots="Panda", has_renderer=False, has_offscreen_renderer=False,
                                 use_camera_obs=False, horizon=50)
            env.reset()
            t = time.perf_counter()
            for _ in range(50):
                env.step(np.zeros(env.action_dim))
            out[task] = {"ok": True, "steps_per_s": round(50 / (time.perf_counter() - t), 1)}
            env.close()
        except Exception as exc:  # noqa: BLE001
            out[task] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"[:300]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--robosuite", action="store_true")
    a = ap.parse_args()
    import gymnasium
    import mujoco

    res = {"mujoco": mujoco.__version__, "gymnasium": gymnasium.__version__}
    for name, gym_id in (("hopper-v5-sac-medium-replay.hdf5", "Hopper-v5"),
                         ("walker2d-v5-sac-medium-replay.hdf5", "Walker2d-v5")):
        if (a.data / name).exists():
            res[name] = replay(a.data / name, gym_id, a.episodes)
    if a.robosuite:
        res["robosuite"] = robosuite_check()
    print(json.dumps(res))


if __name__ == "__main__":
    main()

"""Speed of the pieces that dominate dataset generation and labelling: env steps, policy rollouts,
SAC updates, rendering. `python benchmarks/env_speed.py [--json]` (one torch thread, a few seconds each).

Prints /proc/loadavg before and after, since on a shared machine the numbers depend on the load.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def _load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split(" ")[0]
    except OSError:
        return "?"


def env_steps_per_s(task: str = "hopper", seconds: float = 3.0) -> float:
    from ptrl.envs.make import make_env

    env = make_env(task)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(rng.uniform(low, high))
        n += 1
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0)


def rollout_rows_per_s(num_envs: int, rows: int = 4000) -> float:
    """Collection speed with a 256×256 SAC policy, `num_envs` envs per batched forward."""
    import tempfile

    import torch

    from ptrl.collect.locomotion import LocomotionCollectConfig, rollouts
    from ptrl.rl.networks import TanhGaussianPolicy

    torch.manual_seed(0)
    pol = TanhGaussianPolicy(11, 3).eval()
    cfg = LocomotionCollectConfig(kind="medium", steps=rows, num_envs=num_envs, progress=False,
                                  checkpoint_every=10**9)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        rollouts("hopper", pol, rows, seed=0, work=Path(d), cfg=cfg, meta={})
        return rows / (time.perf_counter() - t0)


def sac_updates_per_s(n: int = 300) -> float:
    from ptrl.rl.buffer import ReplayBuffer
    from ptrl.rl.sac import SAC

    rng = np.random.default_rng(0)
    buf = ReplayBuffer(11, 3, 10_000)
    for _ in range(5000):
        buf.add(rng.normal(size=11), rng.uniform(-1, 1, 3), 1.0, rng.normal(size=11), False, False)
    agent = SAC(11, 3)
    for _ in range(20):
        agent.update(buf.sample(256, rng))
    t0 = time.perf_counter()
    for _ in range(n):
        agent.update(buf.sample(256, rng))
    return n / (time.perf_counter() - t0)


def sac_env_steps_per_s(steps: int = 1500) -> float:
    """The full training loop (1 update per env step, after 100 random steps)."""
    from ptrl.rl.sac import SACConfig, SACRunConfig, train_sac

    t0 = time.perf_counter()
    train_sac(SACRunConfig(total_steps=steps, progress=False), SACConfig(), None)
    return steps / (time.perf_counter() - t0)


def render_fps(size: int, frames: int = 60) -> tuple[float, float]:
    """(frames/s rendered from stored states, seconds to encode them as H.264)."""
    import tempfile

    from ptrl.envs import render
    from ptrl.envs.make import make_env, mujoco_state

    env = make_env("hopper")
    env.reset(seed=0)
    states = []
    for _ in range(frames):
        states.append(mujoco_state(env))
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    render.render_state("hopper", *states[0], width=size, height=size)  # context + first frame
    t0 = time.perf_counter()
    imgs = np.stack([render.render_state("hopper", q, v, width=size, height=size) for q, v in states])
    fps = frames / (time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as d:
        t1 = time.perf_counter()
        render.write_mp4(imgs, Path(d) / "x.mp4")
        enc = time.perf_counter() - t1
    return fps, enc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--skip-render", action="store_true")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    res: dict[str, object] = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
                              "torch_threads": 1, "load_before": _load()}
    res["hopper_env_steps_per_s"] = round(env_steps_per_s("hopper"), 0)
    res["walker2d_env_steps_per_s"] = round(env_steps_per_s("walker2d"), 0)
    res["pointmaze_medium_env_steps_per_s"] = round(env_steps_per_s("pointmaze-medium"), 0)
    res["rollout_rows_per_s_1env"] = round(rollout_rows_per_s(1), 0)
    res["rollout_rows_per_s_8envs"] = round(rollout_rows_per_s(8), 0)
    res["sac_updates_per_s"] = round(sac_updates_per_s(), 1)
    res["sac_train_env_steps_per_s"] = round(sac_env_steps_per_s(), 1)
    if not args.skip_render:
        for size in (480, 256):
            fps, enc = render_fps(size)
            res[f"render_fps_{size}"] = round(fps, 1)
            res[f"encode_s_60_frames_{size}"] = round(enc, 2)
    res["load_after"] = _load()
    print(json.dumps(res, indent=None if args.json else 2))


if __name__ == "__main__":
    main()

"""Does `IQLConfig(precision="bf16")` learn what fp32 learns? Same seed, same batches, real data.

Trains IQL twice on hopper medium-replay with the true rewards scaled by the IQL recipe
(`normalize_true_rewards`), fp32 then bf16, from the same init and the same batch sequence
(official order; cosine schedule over 1M steps, stopped early), then compares the loss curves,
min(Q1, Q2) and V on 4,096 held-out table rows, the deterministic actions, and a short evaluation.

    python benchmarks/iql_precision_check.py --steps 6000 --json /tmp/iql_precision.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ptrl.data import load_dataset
from ptrl.rl.evaluate import evaluate
from ptrl.relabel.normalize import normalize_true_rewards
from ptrl.rl.iql import IQL, IQLConfig, transition_table

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets" / "hopper-v5-sac-medium-replay.hdf5"


def train(ds, precision: str, steps: int, sampler_seed: int = 2) -> dict:
    cfg = IQLConfig(precision=precision)
    t = transition_table(ds, cfg)
    held = torch.randint(len(t), (4096,), generator=torch.Generator().manual_seed(123))
    agent = IQL(t.obs_dim, t.act_dim, cfg, seed=0)
    g = torch.Generator().manual_seed(sampler_seed)
    curve, c0 = [], time.process_time()
    for i in range(steps):
        m = agent.update(t.sample(cfg.batch_size, g), metrics=(i + 1) % 250 == 0)
        if m:
            curve.append({"step": i + 1, **m})
    cpu = time.process_time() - c0
    with torch.no_grad():
        b = t.table[held]
        s, sa = b[:, :t.obs_dim], b[:, :t.obs_dim + t.act_dim]
        q, v, pi = agent.critic(sa).amin(0), agent.value(s).squeeze(-1), agent.actor(s)
    ev = evaluate(agent.policy(), "hopper", episodes=5, seed=100)
    return {"curve": curve, "q": q.tolist(), "v": v.tolist(), "pi": pi.tolist(), "cpu_s": round(cpu, 1),
            "eval_return": ev["return_mean"], "eval_return_std": ev["return_std"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--dataset", default=str(DATA))
    p.add_argument("--json", default=None, help="write all curves and held-out values here")
    a = p.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(a.dataset)
    ds = ds.with_rewards(normalize_true_rewards(ds, "locomotion"))
    res = {prec: train(ds, prec, a.steps) for prec in ("fp32", "bf16")}
    f, b = res["fp32"], res["bf16"]
    for k in ("q", "v"):
        x, y = np.array(f[k]), np.array(b[k])
        print(f"held-out {k.upper()}: fp32 mean {x.mean():.3f}, bf16 mean {y.mean():.3f}, "
              f"mean |diff| {np.abs(x - y).mean():.3f}, corr {np.corrcoef(x, y)[0, 1]:.5f}")
    print(f"actions: mean |diff| {np.abs(np.array(f['pi']) - np.array(b['pi'])).mean():.4f}")
    print(f"eval return (5 episodes): fp32 {f['eval_return']:.1f} ± {f['eval_return_std']:.1f}, "
          f"bf16 {b['eval_return']:.1f} ± {b['eval_return_std']:.1f}; CPU s fp32 {f['cpu_s']}, bf16 {b['cpu_s']}")
    keys = ("value_loss", "critic_loss", "actor_loss", "v", "q", "adv")
    for cf, cb in zip(f["curve"], b["curve"]):
        if cf["step"] % 1000 == 0:
            print(cf["step"], "  ".join(f"{k} {cf[k]:.4g}/{cb[k]:.4g}" for k in keys))
    if a.json:
        Path(a.json).write_text(json.dumps(res))


if __name__ == "__main__":
    main()

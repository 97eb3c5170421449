"""Speed of every stage on a CUDA GPU, against the paper-scale targets (issue #13, BENCHMARKS.md "GPU").

    python benchmarks/gpu_speed.py --device cuda      # one JSON line; also $OUT/gpu_speed.json if $OUT is set

Measures, each after a warm-up, with the GPU synchronised around the timed region:
- PT at paper size (d 256, 1 layer, 4 heads, 256 pairs of H = 100; the trainer's `optimizer_step`), fp32 and
  bf16 autocast: seconds per step and the projected minutes for 10k steps (target ≤ 5);
- relabelling a 1M-transition dataset (episodes of 1000) with the paper-size PT on the fast exact path:
  windows/s and seconds for 1M (target ≤ 10);
- IQL updates/s of one agent and agent-updates/s of K agents in one stacked update, and the projected
  minutes for K × 1M steps (target for K = 8: ≤ 10);
- SAC updates/s (256-wide, batch 256).
Runs on the CPU too (`--device cpu`, small sizes with `--quick`), which is how its code is tested here.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ptrl.data.episodes import EpisodeDataset
from ptrl.device import resolve_device
from ptrl.models import build_model
from ptrl.relabel import relabel
from ptrl.rl.iql import IQL, BatchedTable, GroupedIQL, IQLConfig, transition_table
from ptrl.rl.sac import SAC
from ptrl.training import TrainConfig, make_optimizer, optimizer_step
from ptrl.training.step import PairBatch

OBS, ACT = 11, 3


def _timed(fn: Callable[[], object], n: int, device: torch.device) -> float:
    """Seconds per call of `fn`, over n calls after one untimed call."""
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    for _ in range(n):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t) / n


def pt_step(device: torch.device, precision: str, pairs: int, steps: int) -> float:
    """Seconds per optimiser step of the paper-size PT (`pt/paper` preset, dropout on)."""
    model = build_model("pt", {"obs_dim": OBS, "act_dim": ACT, "embed_dim": 256, "n_layer": 1, "n_head": 4,
                               "pref_attn_dim": 256, "embd_dropout": 0.1, "attn_dropout": 0.1,
                               "resid_dropout": 0.1, "attention": "fast"},
                        generator=torch.Generator().manual_seed(0)).to(device).train()
    opt = make_optimizer(model, TrainConfig.for_model("pt"))
    g = torch.Generator().manual_seed(0)
    t = torch.arange(1, 101).repeat(pairs, 1)
    batch = PairBatch(torch.randn(pairs, 100, OBS, generator=g), torch.rand(pairs, 100, ACT, generator=g) * 2 - 1, t,
                      torch.randn(pairs, 100, OBS, generator=g), torch.rand(pairs, 100, ACT, generator=g) * 2 - 1, t,
                      (torch.rand(pairs, generator=g) > 0.5).float()).to(device)
    return _timed(lambda: optimizer_step(model, opt, batch, 1e-4, precision=precision), steps, device)


def relabel_speed(device: torch.device, rows: int) -> float:
    """Seconds to relabel `rows` transitions (window 100, mode last) with a paper-size one-layer PT."""
    rng = np.random.default_rng(0)
    ds = EpisodeDataset.from_arrays(rng.standard_normal((rows, OBS)).astype(np.float32),
                                    rng.uniform(-1, 1, (rows, ACT)).astype(np.float32),
                                    np.zeros(rows, np.float32), np.zeros(rows, bool),
                                    episode_starts=np.arange(0, rows, 1000))
    model = build_model("pt", {"obs_dim": OBS, "act_dim": ACT, "embed_dim": 256, "n_layer": 1, "n_head": 4,
                               "pref_attn_dim": 256}, generator=torch.Generator().manual_seed(0)).to(device)
    relabel(model, ds, 100, device=device)  # warm-up (tables, kernels)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    relabel(model, ds, 100, device=device)
    return time.perf_counter() - t


def iql_rates(device: torch.device, agents: int, updates: int) -> dict[str, float]:
    """Updates/s of one IQL agent and agent-updates/s of `agents` stacked agents (one group)."""
    rng = np.random.default_rng(0)
    n = 100_000
    ds = EpisodeDataset.from_arrays(rng.standard_normal((n, OBS)).astype(np.float32),
                                    rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                                    rng.standard_normal(n).astype(np.float32), rng.random(n) < 0.01,
                                    next_observations=rng.standard_normal((n, OBS)).astype(np.float32),
                                    episode_starts=np.arange(0, n, 1000))
    out: dict[str, float] = {}
    for precision in ("fp32", "bf16"):
        cfg = IQLConfig(precision=precision)
        base = transition_table(ds, cfg, device=device)
        single, g = IQL(base.obs_dim, base.act_dim, cfg, device=device), torch.Generator().manual_seed(0)
        out[f"iql_single_{precision}_updates_per_s"] = 1.0 / _timed(
            lambda: single.update(base.sample(256, g)), updates, device)
        grouped = GroupedIQL(base.obs_dim, base.act_dim, cfg, list(range(agents)), device=device, groups=1)
        rewards = torch.from_numpy(rng.standard_normal((agents, len(base))).astype(np.float32)).to(device)
        tables = [BatchedTable(base.table, rewards, base.obs_dim, base.act_dim)]
        samplers = grouped.split([torch.Generator().manual_seed(s) for s in range(agents)])
        per = _timed(lambda: grouped.run(tables, samplers, 10, 256), max(1, updates // 10), device) / 10
        out[f"iql_k{agents}_{precision}_agent_updates_per_s"] = agents / per
    return out


def sac_rate(device: torch.device, updates: int) -> float:
    sac = SAC(17, 6, seed=0, device=device)
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.randn(256, 17, generator=g), "act": torch.rand(256, 6, generator=g) * 2 - 1,
             "rew": torch.randn(256, generator=g), "next_obs": torch.randn(256, 17, generator=g),
             "done": torch.zeros(256)}
    return 1.0 / _timed(lambda: sac.update(batch), updates, device)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="auto")
    ap.add_argument("--agents", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a check that the code runs, not a figure)")
    a = ap.parse_args()
    dev = resolve_device(a.device)
    quick = a.quick
    rows = 20_000 if quick else 1_000_000
    res: dict[str, object] = {"device": str(dev), "name": torch.cuda.get_device_name(dev) if dev.type == "cuda"
                              else "cpu", "torch": torch.__version__, "quick": quick}
    for precision in ("fp32", "bf16"):
        s = pt_step(dev, precision, 16 if quick else 256, 2 if quick else 20)
        res[f"pt_paper_{precision}_s_per_step"] = round(s, 5)
        res[f"pt_paper_{precision}_10k_steps_min"] = round(s * 10_000 / 60, 2)
    seconds = relabel_speed(dev, rows)
    res.update(relabel_rows=rows, relabel_s=round(seconds, 3), relabel_windows_per_s=round(rows / seconds, 1),
               relabel_1m_s=round(seconds * 1_000_000 / rows, 2))
    rates = iql_rates(dev, a.agents, 20 if quick else 300)
    res.update({k: round(v, 1) for k, v in rates.items()})
    best = max(rates[f"iql_k{a.agents}_fp32_agent_updates_per_s"], rates[f"iql_k{a.agents}_bf16_agent_updates_per_s"])
    res[f"iql_k{a.agents}_1m_steps_min"] = round(a.agents * 1_000_000 / best / 60, 1)
    res["sac_updates_per_s"] = round(sac_rate(dev, 20 if quick else 300), 1)
    res["targets"] = {"pt_10k_steps_min": 5, "relabel_1m_s": 10, f"iql_k{a.agents}_1m_steps_min": 10}
    line = json.dumps(res)
    print(line)
    if os.environ.get("OUT"):
        Path(os.environ["OUT"], "gpu_speed.json").write_text(line + "\n")


if __name__ == "__main__":
    main()

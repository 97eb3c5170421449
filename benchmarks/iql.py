"""IQL updates per second: ptrl.rl.iql against a straightforward CORL-style PyTorch IQL.

Both run in this process, on the same synthetic data (Hopper sizes: ds = 11, da = 3, 100k rows),
with the same network sizes (MLP 256-256, batch 256), alternating in rounds so a change in machine
load hits both. Reports wall-clock updates/s and process CPU time per update, per thread count.
The baseline always runs in fp32; ours in each `--precision` (IQLConfig.precision).

    python benchmarks/iql.py                 # 1 and 2 threads, both update orders, fp32 and bf16
    python benchmarks/iql.py --json          # one JSON line (1 thread unless --threads)
    python benchmarks/iql.py --threads 1 --order official --precision bf16 --compile
    python benchmarks/iql.py --json --agents 8   # K agents in one batched update vs the pipeline's way

With `--agents K`: agent-updates per second of K agents trained as one stacked network
(`GroupedIQL`: one process using every core, one stacked group per core) against today's path as the pipeline runs it: one
single-agent `IQL` per worker process, `--workers` of them (default: one per core, one torch thread
each), fp32. Rounds alternate between the two. `max_param_diff_vs_single` is the largest parameter
difference between agent 0 of the batch and a single-agent run with the same seed and reward after
200 updates (same device, same precision).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _iql_baseline import BaselineIQL, ReplayBuffer  # noqa: E402

from ptrl.data.episodes import EpisodeDataset  # noqa: E402
from ptrl.device import resolve_device  # noqa: E402
from ptrl.rl.iql import IQL, BatchedTable, GroupedIQL, IQLConfig, transition_table  # noqa: E402

OBS, ACT, ROWS, BATCH = 11, 3, 100_000, 256


def _data(seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((ROWS, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (ROWS, ACT)).astype(np.float32)
    rew = rng.standard_normal(ROWS).astype(np.float32)
    nxt = rng.standard_normal((ROWS, OBS)).astype(np.float32)
    term = rng.random(ROWS) < 0.01
    ds = EpisodeDataset.from_arrays(obs, act, rew, term, next_observations=nxt,
                                    episode_starts=np.arange(0, ROWS, 1000))
    return ds


def _timed(fn, n: int) -> tuple[float, float]:
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return time.perf_counter() - t, time.process_time() - c


def run(threads: int, rounds: int, per_round: int, update_order: str, compile: bool = False,
        precision: str = "fp32") -> dict:
    torch.set_num_threads(threads)
    ds = _data()
    cfg = IQLConfig(update_order=update_order, precision=precision)
    table = transition_table(ds, cfg)
    ours = IQL(table.obs_dim, table.act_dim, cfg, seed=0, compile=compile)
    g_ours = torch.Generator().manual_seed(0)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
    buf = ReplayBuffer(t(ds.observations), t(ds.actions), t(ds.rewards), t(ds.next_observations),
                       t(ds.terminals.astype(np.float32)))
    base = BaselineIQL(OBS, ACT)
    g_base = torch.Generator().manual_seed(0)
    step_ours = lambda: ours.update(table.sample(BATCH, g_ours))  # noqa: E731
    step_base = lambda: base.train(buf.sample(BATCH, g_base))  # noqa: E731
    _timed(step_ours, 30), _timed(step_base, 30)  # warm-up (allocator, MKL, compilation)
    acc = {"ours": [0.0, 0.0], "base": [0.0, 0.0]}
    for _ in range(rounds):
        for name, fn in (("ours", step_ours), ("base", step_base)):
            w, c = _timed(fn, per_round)
            acc[name][0] += w
            acc[name][1] += c
    n = rounds * per_round
    return {
        "threads": threads, "update_order": update_order, "precision": precision, "compile": compile, "updates": n,
        "ours_updates_per_s": round(n / acc["ours"][0], 1),
        "baseline_updates_per_s": round(n / acc["base"][0], 1),
        "speedup": round(acc["base"][0] / acc["ours"][0], 3),
        "ours_cpu_ms_per_update": round(1e3 * acc["ours"][1] / n, 3),
        "baseline_cpu_ms_per_update": round(1e3 * acc["base"][1] / n, 3),
    }


# ---------------------------------------------------------------------- K agents: batched vs workers
def _single_worker(conn, per_round: int, seed: int) -> None:
    """One pipeline-style worker: a single-agent IQL at one torch thread, timed on command."""
    torch.set_num_threads(1)
    table = transition_table(_data(), IQLConfig())
    agent, g = IQL(table.obs_dim, table.act_dim, IQLConfig(), seed=seed), torch.Generator().manual_seed(seed)
    _timed(lambda: agent.update(table.sample(BATCH, g)), 30)
    conn.send("ready")
    while conn.recv() == "go":
        conn.send(_timed(lambda: agent.update(table.sample(BATCH, g)), per_round)[0])


def _batched(k: int, precision: str, device: str, groups: int | None = None, compile: bool = False):
    """K agents as `GroupedIQL` (default groups: one per torch thread on a CPU), their tables and samplers."""
    ds, cfg = _data(), IQLConfig(precision=precision)
    base = transition_table(ds, cfg, device=device)
    rewards = torch.from_numpy(np.random.default_rng(1).standard_normal((k, len(base))).astype(np.float32))
    rewards[0] = base.table[:, base.obs_dim + base.act_dim].cpu()  # agent 0 learns the dataset's own reward
    agents = GroupedIQL(base.obs_dim, base.act_dim, cfg, list(range(k)), device=device, groups=groups,
                        compile=compile)
    tables = [BatchedTable(base.table, part.to(device), base.obs_dim, base.act_dim)
              for part in map(torch.stack, agents.split(list(rewards)))]
    return agents, tables, agents.split([torch.Generator().manual_seed(s + 2) for s in range(k)])


def _param_diff(precision: str, device: str, steps: int = 200) -> dict:
    """Agent 0 of a 4-agent batch against a single-agent run with its seed and reward, after `steps`
    updates; and, as the yardstick of float rounding, the single run against itself at another
    torch thread count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    base = transition_table(_data(), IQLConfig(precision=precision), device=device)

    def single(n_threads: int) -> IQL:
        torch.set_num_threads(n_threads)
        agent, g = IQL(base.obs_dim, base.act_dim, IQLConfig(precision=precision), seed=0, device=device), \
            torch.Generator().manual_seed(2)
        for _ in range(steps):
            agent.update(base.sample(BATCH, g))
        return agent

    def diff(a: IQL, b: IQL) -> float:
        return max(float((x.data.cpu() - y.data.cpu()).abs().max()) for x, y in
                   zip((a._actor, a._critic, a._value), (b._actor, b._critic, b._value)))

    torch.set_num_threads(1)
    agents, tables, samplers = _batched(4, precision, device, groups=1)
    agents.run(tables, samplers, steps, BATCH)
    one, two = single(1), single(2)
    torch.set_num_threads(threads)
    return {"max_param_diff_vs_single": diff(agents.agent(0), one), "single_1_vs_2_threads_diff": diff(one, two)}


def run_agents(k: int, workers: int, rounds: int, per_round: int, precision: str, device: str,
               groups: int | None = None, compile: bool = False) -> dict:
    import multiprocessing as mp

    dev = str(resolve_device(device))
    torch.set_num_threads(workers)  # the batched process gets every core the workers get
    ctx = mp.get_context("spawn")
    pipes, procs = [], []
    for w in range(workers):
        mine, theirs = ctx.Pipe()
        proc = ctx.Process(target=_single_worker, args=(theirs, per_round, w), daemon=True)
        proc.start()
        pipes.append(mine)
        procs.append(proc)
    for pipe in pipes:
        assert pipe.recv() == "ready"
    agents, tables, samplers = _batched(k, precision, dev, groups, compile)
    step = lambda: agents.run(tables, samplers, 10, BATCH)  # noqa: E731  (10 updates per call)
    _timed(step, 1)
    wall = {"batched": 0.0, "baseline": 0.0}
    batched_rounds = max(1, per_round // 10)
    for _ in range(rounds):
        t = time.perf_counter()
        for pipe in pipes:
            pipe.send("go")
        for pipe in pipes:
            pipe.recv()
        wall["baseline"] += time.perf_counter() - t
        wall["batched"] += _timed(step, batched_rounds)[0] if dev == "cpu" else _timed_cuda(step, batched_rounds)
    for pipe in pipes:
        pipe.send("stop")
    for proc in procs:
        proc.join(timeout=30)
    agents.close()
    batched_rate = rounds * batched_rounds * 10 * k / wall["batched"]
    baseline_rate = rounds * per_round * workers / wall["baseline"]
    return {"agents": k, "groups": len(agents.groups), "compile": compile, "workers": workers, "precision": agents.precision,
            "device": dev, "threads": torch.get_num_threads(),
            "batched_agent_updates_per_s": round(batched_rate, 1),
            "baseline_agent_updates_per_s": round(baseline_rate, 1),
            "ratio": round(batched_rate / baseline_rate, 3),
            "single_gflops_per_worker": round(baseline_rate / workers * update_flops() / 1e9, 1),
            "gemm_gflops_one_thread": round(gemm_gflops(1), 1),
            **_param_diff(precision, dev), "cpu": _cpu_model(), "load": [round(x, 2) for x in os.getloadavg()]}


def update_flops(ds: int = OBS, da: int = ACT, h: int = 256, batch: int = BATCH) -> float:
    """FLOPs (2 per multiply-add) of one official-order IQL update with two hidden layers of width h."""
    mlp = lambda i, o: i * h + h * h + h * o  # noqa: E731  multiply-adds per sample of an i → h → h → o MLP
    forward = 2 * mlp(ds + da, 1) + mlp(ds, 1) + 2 * mlp(ds, 1) + 2 * mlp(ds + da, 1) + mlp(ds, da)
    backward_one = lambda i, o: i * h + 2 * h * h + 2 * h * o  # noqa: E731  no input gradient for the first layer
    backward = backward_one(ds, 1) + 2 * backward_one(ds + da, 1) + backward_one(ds, da)
    return 2.0 * batch * (forward + backward)


def gemm_gflops(threads: int = 1) -> float:
    """fp32 GEMM rate of this CPU on IQL's layer shape: (16 × 256 × 256) @ (16 × 256 × 256) batched."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    a, b = torch.randn(16, 256, 256), torch.randn(16, 256, 256)
    wall, _ = _timed(lambda: torch.bmm(a, b), 5)
    wall, _ = _timed(lambda: torch.bmm(a, b), 40)
    torch.set_num_threads(before)
    return 40 * 16 * 2 * 256**3 / wall / 1e9


def _timed_cuda(fn, n: int) -> float:
    torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    torch.cuda.synchronize()
    return time.perf_counter() - t


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument("--threads", type=int, nargs="*", default=None, help="torch thread counts (default 1 2)")
    p.add_argument("--order", choices=["official", "joint", "both"], default="both")
    p.add_argument("--compile", action="store_true", help="also time ours with torch.compile (≈1 min compile)")
    p.add_argument("--precision", choices=["fp32", "bf16", "both"], default="both",
                   help="ours' IQLConfig.precision (the baseline is always fp32)")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--per-round", type=int, default=100)
    p.add_argument("--agents", type=int, default=0, help="K agents in one batched update vs the pipeline's workers")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="baseline worker processes (--agents)")
    p.add_argument("--device", default="cpu", help="device of the batched agents (--agents)")
    p.add_argument("--groups", type=int, default=None, help="stacked groups of the batched agents (default: per thread)")
    a = p.parse_args()
    if a.agents:
        precision = "auto" if a.precision == "both" else a.precision
        r = run_agents(a.agents, a.workers, a.rounds, a.per_round, precision, a.device, a.groups, a.compile)
        print(json.dumps(r) if a.json else "\n".join(f"{key:>28}: {v}" for key, v in r.items()))
        return
    threads = a.threads or ([1] if a.json else [1, 2])
    orders = ["official", "joint"] if a.order == "both" else [a.order]
    load_before = os.getloadavg()
    variants = [False, True] if a.compile else [False]
    precisions = ["fp32", "bf16"] if a.precision == "both" else [a.precision]
    results = [run(th, a.rounds, a.per_round, o, c, pr) for th in threads for o in orders for pr in precisions
               for c in variants]
    load = {"before": [round(x, 2) for x in load_before], "after": [round(x, 2) for x in os.getloadavg()]}
    if a.json:
        r = results[0]
        print(json.dumps({**r, "load": load, "all": results if len(results) > 1 else None}))
        return
    print(f"load average before {load['before']}, after {load['after']}")
    print(f"{'threads':>7} {'order':>8} {'prec':>5} {'compile':>7} {'ours/s':>8} {'base/s':>8} {'speedup':>8} {'ours ms cpu':>12} {'base ms cpu':>12}")
    for r in results:
        print(f"{r['threads']:>7} {r['update_order']:>8} {r['precision']:>5} {str(r['compile']):>7} {r['ours_updates_per_s']:>8} {r['baseline_updates_per_s']:>8} "
              f"{r['speedup']:>8} {r['ours_cpu_ms_per_update']:>12} {r['baseline_cpu_ms_per_update']:>12}")


if __name__ == "__main__":
    main()

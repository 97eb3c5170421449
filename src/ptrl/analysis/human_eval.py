"""People judge trained agents (the paper's Figure 4): rollouts of two methods' agents side by side.

For every pair of methods, every seed and every rollout index, one comparison shows agent A's and
agent B's rollout, both reset with the same seed. Which one is left is random and nothing names the
method. A person (or a scripted judge, the task's human-like criterion) picks the better one,
"equal", or skips when both fail. The comparisons are ordinary queries of the labelling app: the
rollouts form a small dataset with MuJoCo states for the videos, and each segment is the first H
steps of one rollout. A rollout that ends earlier is padded with its last state, so the fall is what
the viewer sees. Results: each method's win rate against each other method, with a 95 % Wilson
interval, as CSV and as a figure (docs/labelling.md, "Judging agents").
"""
from __future__ import annotations

import csv
import dataclasses
import html
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ptrl.analysis.page import Section, img
from ptrl.data.episodes import EpisodeDataset
from ptrl.data.loaders import load_dataset, save_npz
from ptrl.data.preferences import SKIP, PreferenceSet
from ptrl.data.queries import QuerySet
from ptrl.envs.make import make_env, mujoco_state
from ptrl.envs.registry import get_task
from ptrl.errors import ConfigError
from ptrl.io import write_json_atomic, write_text_atomic
from ptrl.layout import RunLayout
from ptrl.rl.evaluate import flatten_observation
from ptrl.rl.iql import load_policy
from ptrl.rl.rollout import episode_steps

__all__ = ["Comparisons", "build_comparisons", "win_rates", "wilson", "write_results"]

FOLDER = "human-eval"


@dataclasses.dataclass
class Comparisons:
    """The rollout dataset, the queries over it, and who is behind each side of each query."""

    dataset: EpisodeDataset
    queries: QuerySet
    sides: list[tuple[str, str]]  # (method on the left = σ⁰, method on the right = σ¹) per query
    rollouts: list[dict[str, Any]]  # one per episode of `dataset`: method, seed, rollout, length, return

    settings: dict[str, Any] = dataclasses.field(default_factory=dict)

    def save(self, folder: Path) -> tuple[Path, Path]:
        folder.mkdir(parents=True, exist_ok=True)
        data = save_npz(self.dataset, folder / "rollouts.npz")
        q = self.queries.save(folder / "queries.npz")
        write_json_atomic(folder / "comparisons.json", {"sides": self.sides, "rollouts": self.rollouts,
                                                        "settings": self.settings})
        return data, q

    @classmethod
    def load(cls, folder: Path, settings: dict[str, Any]) -> Comparisons | None:
        """The comparisons saved in `folder` if they were made with these settings (people's answers
        refer to them), else None."""
        try:
            meta = json.loads((folder / "comparisons.json").read_text())
        except (OSError, ValueError):
            return None
        if meta.get("settings") != settings:
            return None
        dataset = load_dataset(folder / "rollouts.npz")
        return cls(dataset, QuerySet.load(folder / "queries.npz", dataset=dataset),
                   [tuple(x) for x in meta["sides"]], meta["rollouts"], settings)


def _roll(policy: Any, spec: Any, reset_seed: int, horizon: int) -> dict[str, np.ndarray]:
    """One deterministic episode of `policy`, at most `horizon` steps, MuJoCo state per step."""
    env = make_env(spec)
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "qpos", "qvel")}
    done = False

    def act(obs: Any) -> np.ndarray:
        q, v = mujoco_state(env)
        rows["qpos"].append(q)
        rows["qvel"].append(v)
        x = flatten_observation(obs)
        rows["obs"].append(x)
        a = np.clip(np.asarray(policy(x), np.float32), -1.0, 1.0)
        rows["act"].append(a)
        return a

    try:
        for step in episode_steps(env, act, reset_seed, horizon):
            rows["rew"].append(step.reward)
            done = step.terminated
    finally:
        env.close()
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["terminated"] = np.asarray(done)
    return out


def build_comparisons(run_dir: str | Path, methods: Sequence[str], *, rollouts: int = 5, horizon: int = 200,
                      seed: int = 0) -> Comparisons:
    """Roll out every (method, seed) agent of a pipeline run and pair the methods' rollouts; the
    comparisons already in RUN_DIR/human-eval/ when they were made with the same settings."""
    run_dir = Path(run_dir)
    settings = {"methods": list(methods), "rollouts": int(rollouts), "horizon": int(horizon), "seed": int(seed)}
    saved = Comparisons.load(run_dir / FOLDER, settings)
    if saved is not None:
        return saved
    layout = RunLayout(run_dir)
    manifest = json.loads(layout.manifest.read_text())
    spec = get_task(manifest["config"]["task"])
    seeds = list(manifest["seeds"])
    missing = [f"{m}/seed{s}" for m in methods for s in seeds if not (layout.stage("iql", m, s) / "agent.json").exists()]
    if len(methods) < 2 or missing:
        raise ConfigError("need at least two methods with trained agents for every seed", file=run_dir,
                          field="methods", found=missing or list(methods),
                          expected="methods of a finished `ptrl pipeline` run (e.g. pt,mr,nmr)")
    episodes, info = [], []
    for m in methods:
        for s in seeds:
            policy, _ = load_policy(layout.stage("iql", m, s))
            for r in range(rollouts):
                ep = _roll(policy, spec, 20_000 + 1000 * int(s) + r, horizon)  # the same resets for every method
                episodes.append(ep)
                info.append({"method": m, "seed": int(s), "rollout": r, "length": int(len(ep["rew"])),
                             "return": float(ep["rew"].sum()), "fell": bool(ep["terminated"])})
    dataset, starts = _as_dataset(episodes, horizon, spec.name)
    index = {(d["method"], d["seed"], d["rollout"]): i for i, d in enumerate(info)}
    rng = np.random.default_rng(seed)
    s0, s1, sides = [], [], []
    for a_i, a in enumerate(methods):
        for b in methods[a_i + 1:]:
            for s in seeds:
                for r in range(rollouts):
                    pair = [(a, index[(a, int(s), r)]), (b, index[(b, int(s), r)])]
                    if rng.random() < 0.5:  # which one is left: random, so position tells nothing
                        pair.reverse()
                    s0.append(starts[pair[0][1]])
                    s1.append(starts[pair[1][1]])
                    sides.append((pair[0][0], pair[1][0]))
    queries = QuerySet(np.asarray(s0), np.asarray(s1), horizon, dataset.fingerprint,
                       metadata={"kind": "agent comparison", "run_dir": str(run_dir), "methods": list(methods)})
    return Comparisons(dataset, queries, sides, info, settings)


def _as_dataset(episodes: list[dict[str, np.ndarray]], horizon: int, task: str) -> tuple[EpisodeDataset, list[int]]:
    """One dataset of H rows per rollout; rows after an early end repeat the last state (actions 0)."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "act", "rew", "qpos", "qvel")}
    starts, row = [], 0
    for ep in episodes:
        n = len(ep["rew"])
        pad = horizon - n
        starts.append(row)
        for k in cols:
            x = ep[k]
            if pad > 0:
                fill = np.zeros_like(x[-1:]) if k in ("act", "rew") else x[-1:]
                x = np.concatenate([x, np.repeat(fill, pad, axis=0)])
            cols[k].append(x[:horizon])
        row += horizon
    n_rows = row
    timeouts = np.zeros(n_rows, bool)
    timeouts[np.asarray(starts) + horizon - 1] = True
    ds = EpisodeDataset.from_arrays(
        np.concatenate(cols["obs"]).astype(np.float32), np.concatenate(cols["act"]).astype(np.float32),
        np.concatenate(cols["rew"]).astype(np.float32), np.zeros(n_rows, bool), timeouts=timeouts,
        qpos=np.concatenate(cols["qpos"]), qvel=np.concatenate(cols["qvel"]),
        episode_starts=np.asarray(starts), metadata={"task": task, "kind": "agent rollouts"},
        source=f"<{task} rollouts for human evaluation>")
    return ds, starts


def wilson(wins: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion (ties counted as half a win)."""
    if n == 0:
        return math.nan, math.nan
    p = wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def win_rates(comparisons: Comparisons, labels: PreferenceSet) -> list[dict[str, Any]]:
    """Per method pair (A, B): A's wins, B's wins, ties, skips, A's win rate (ties half) with its interval."""
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(comparisons.queries.starts_0,
                                                                  comparisons.queries.starts_1))}
    tallies: dict[tuple[str, str], dict[str, int]] = {}
    for s0, s1, y in zip(labels.starts_0, labels.starts_1, labels.labels):
        i = index.get((int(s0), int(s1)))
        if i is None:
            raise ConfigError("a label is for no comparison of this evaluation", field="labels",
                              found=(int(s0), int(s1)), expected="labels of the queries in human-eval/queries.npz")
        left, right = comparisons.sides[i]
        a, b = sorted((left, right))
        t = tallies.setdefault((a, b), {"a": 0, "b": 0, "equal": 0, "skip": 0})
        if y == SKIP:
            t["skip"] += 1
        elif y == 0.5:
            t["equal"] += 1
        else:
            winner = right if y == 1.0 else left
            t["a" if winner == a else "b"] += 1
    rows = []
    for (a, b), t in sorted(tallies.items()):
        n = t["a"] + t["b"] + t["equal"]
        wins = t["a"] + 0.5 * t["equal"]
        lo, hi = wilson(wins, n)
        rows.append({"method_a": a, "method_b": b, "a_wins": t["a"], "b_wins": t["b"], "equal": t["equal"],
                     "skipped": t["skip"], "judged": n, "a_win_rate": wins / n if n else math.nan,
                     "ci95_low": lo, "ci95_high": hi})
    return rows


def write_results(folder: Path, rows: list[dict[str, Any]], judge: str) -> tuple[Path, Path]:
    """human-eval/results.csv and results.png (a bar per method pair, like the paper's Figure 4)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    keys = list(rows[0]) if rows else ["method_a", "method_b"]
    lines = [",".join(["judge", *keys])] + [",".join([judge, *(f"{r[k]:.4f}" if isinstance(r[k], float) else
                                                                str(r[k]) for k in keys)]) for r in rows]
    csv_path = folder / "results.csv"
    write_text_atomic(csv_path, "\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(6, 0.6 + 0.5 * max(1, len(rows))))
    for i, r in enumerate(rows):
        ax.barh(i, r["a_win_rate"], color="#4c72b0")
        ax.errorbar(r["a_win_rate"], i, xerr=[[r["a_win_rate"] - r["ci95_low"]], [r["ci95_high"] - r["a_win_rate"]]],
                    color="black", capsize=3)
        ax.text(1.01, i, f"n={r['judged']}", va="center", fontsize=8)
    ax.axvline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_yticks(range(len(rows)), [f"{r['method_a'].upper()} vs {r['method_b'].upper()}" for r in rows])
    ax.set_xlim(0, 1)
    ax.set_xlabel(f"win rate of the first method (ties half), 95 % interval; judge: {judge}")
    fig.tight_layout()
    png = folder / "results.png"
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(png)
    return csv_path, png


def report_section(run_dir: Path) -> Section | None:
    """The report's "People judge the agents" block (Figure 4), when RUN_DIR/human-eval has results."""
    folder = Path(run_dir) / FOLDER
    if not (folder / "results.csv").exists() or not (folder / "results.png").exists():
        return None
    rows = list(csv.DictReader(io.StringIO((folder / "results.csv").read_text())))
    body = img((folder / "results.png").read_bytes(), "win rates of the methods' agents")
    body += ("<table><tr><th>judge</th><th>A</th><th>B</th><th>A wins</th><th>B wins</th><th>equal</th>"
             "<th>skipped</th><th>A's win rate [95 %]</th></tr>")
    for r in rows:
        rate = f"{100 * float(r['a_win_rate']):.0f} % [{100 * float(r['ci95_low']):.0f}, " \
               f"{100 * float(r['ci95_high']):.0f}]" if r["judged"] != "0" else "–"
        body += "<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in (
            r["judge"], r["method_a"], r["method_b"], r["a_wins"], r["b_wins"], r["equal"], r["skipped"], rate)) + "</tr>"
    body += ("</table><p class='note'>Rollouts of two methods' agents from the same start, side by side, "
             "anonymised and in random order; ties count half, skips (both failed) not at all "
             "(`ptrl evaluate-humans`, docs/labelling.md).</p>")
    return Section("People judge the agents (Figure 4)", body, "human-eval")

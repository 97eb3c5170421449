"""`ptrl pebble`'s report: report.md with plots of the teacher's criterion and the torso's rotations,
the stage and evaluation tables, what the reward model learned, and a video of the final policy."""
from __future__ import annotations

import csv
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ptrl.io import atomic_path
from ptrl.rl.pebble.config import PebbleConfig, task_spec
from ptrl.rl.rollout import rollout
from ptrl.rl.sac import SAC
from ptrl.teachers.backflip import full_rotations, rotations, upright

__all__ = ["is_pebble_run", "write_report"]


def is_pebble_run(run_dir: str | Path) -> bool:
    """A folder `run_pebble` wrote (its config.json is a PebbleConfig), not a pipeline run (run.json)."""
    run = Path(run_dir)
    if (run / "run.json").exists() or not (run / "config.json").is_file():
        return False
    try:
        cfg = json.loads((run / "config.json").read_text())
    except ValueError:
        return False
    return isinstance(cfg, dict) and {"feedback_every", "unsup_steps", "sampler"} <= set(cfg)


def write_report(run_dir: str | Path, *, video: bool = True, task: str | None = None,
                 log: Callable[[str], None] | None = None) -> Path:
    """report.md + PNG plots (+ final_policy.mp4) from a run folder's logs and final policy."""
    import matplotlib

    matplotlib.use("Agg")  # before pyplot, so no display is needed
    import matplotlib.pyplot as plt

    run = Path(run_dir)
    cfg = PebbleConfig.from_dict(json.loads((run / "config.json").read_text()))
    stages = json.loads((run / "stages.json").read_text()) if (run / "stages.json").exists() else []
    episodes = _read_csv(run / "episodes.csv")
    evals = _read_csv(run / "evals.csv")
    result = json.loads((run / "result.json").read_text()) if (run / "result.json").exists() else {}

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    ax = axes[0]
    if episodes:
        ax.plot([e["step"] for e in episodes], [e["criterion"] for e in episodes], ".", alpha=0.5, label="training episodes")
    if evals:
        ax.plot([e["step"] for e in evals], [e["criterion_mean"] for e in evals], "o-", label="evaluation (deterministic)")
    for s in stages:
        ax.axvline(s["step"], color="grey", ls=":", lw=1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"criterion of '{cfg.criterion or cfg.teacher}' per episode")
    ax.set_title("teacher's criterion (dotted: feedback stages)")
    ax.legend(fontsize=8)
    ax = axes[1]
    if episodes and episodes[0].get("rotations") not in (None, ""):
        ax.plot([e["step"] for e in episodes], [e["rotations"] for e in episodes], ".", alpha=0.6)
        ax.set_ylabel("backward rotations per episode (turns)")
    ax.set_xlabel("environment steps")
    ax.set_title("torso rotations")
    for s in stages:
        ax.axvline(s["step"], color="grey", ls=":", lw=1)
    fig.tight_layout()
    fig.savefig(run / "report.png", dpi=110)
    plt.close(fig)

    lines = [f"# PEBBLE run: {cfg.task}, teacher {cfg.teacher}", "",
             f"{result.get('env_steps', '?')} env steps, {len(stages)} feedback stages, "
             f"{sum(s['queries'] for s in stages)} labels, wall {result.get('wall_s', '?')} s; "
             f"reward model {cfg.reward_model} {cfg.model}, sampler {cfg.sampler}, ensemble {cfg.members}, "
             f"H = {cfg.segment_length}, episodes of {cfg.episode_steps} steps.", "",
             "![criterion and rotations](report.png)", "", "## Stages", "",
             "| stage | step | labels (total) | σ¹ / σ⁰ / tie | train acc | criterion (episodes since last stage) "
             "| rotations (since last) | stage s |", "|---|---|---|---|---|---|---|---|"]
    for s in stages:
        acc = "" if s.get("train_accuracy") is None else f"{s['train_accuracy']:.3f}"
        crit = "" if s.get("criterion_mean_since_last") is None else f"{s['criterion_mean_since_last']:.3f}"
        rot = "" if s.get("rotations_mean_since_last") is None else f"{s['rotations_mean_since_last']:.3f}"
        lines.append(f"| {s['stage']} | {s['step']} | {s['queries']} ({s['labels_total']}) | {s['prefer_second']} / "
                     f"{s['prefer_first']} / {s['ties']} | {acc} | {crit} | {rot} | {s['stage_s']} |")
    lines += ["", "## Evaluations (deterministic policy)", "",
              "| step | after stage | env return | criterion mean | criterion max | rotations mean | full rotations per episode | landed |",
              "|---|---|---|---|---|---|---|---|"]
    for e in evals:
        lines.append(f"| {e['step']} | {e['stage']} | {e['return_mean']} | {e['criterion_mean']} | {e['criterion_max']} | "
                     f"{e.get('rotations_mean', '')} | {e.get('full_rotations', '')} | {e.get('landed', '')} |")
    if episodes and episodes[0].get("rotations") not in (None, ""):
        lines += ["", "## Rotations per training episode, by phase", ""]
        phases: dict[Any, list[dict]] = {}
        for e in episodes:
            key = "pretrain" if e["phase"] == "pretrain" else f"after stage {sum(s['step'] < e['step'] for s in stages)}"
            phases.setdefault(key, []).append(e)
        lines += ["| phase | episodes | mean rotations | max rotations | episodes with ≥1 full turn | landed |", "|---|---|---|---|---|---|"]
        for key, es in phases.items():
            rot = [float(e["rotations"]) for e in es]
            lines.append(f"| {key} | {len(es)} | {np.mean(rot):.3f} | {np.max(rot):.3f} | "
                         f"{sum(int(e['full_rotations']) >= 1 for e in es)} | {sum(bool(e['landed']) for e in es)} |")
    if cfg.task == "hopper" and (run / "checkpoint" / "state.pt").exists():
        lines += ["", "## What the reward model learned", "", *_reward_vs_spin(run)]
    if video and (run / "policy_final.pt").exists():
        lines += ["", "## Final policy", ""]
        try:
            cap, mp4 = run / "final_policy.txt", run / "final_policy.mp4"
            fresh = cap.exists() and mp4.exists() and mp4.stat().st_mtime >= (run / "policy_final.pt").stat().st_mtime
            lines.append(cap.read_text().strip() if fresh else _final_video(run, cfg, task))
        except Exception as exc:  # noqa: BLE001  (a report without video is still a report)
            lines.append(f"(no video: {exc})")
            if log:
                log(f"video failed: {exc}")
    path = run / "report.md"
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    return path


def _reward_vs_spin(run: Path) -> list[str]:
    """The latest learned reward of every buffer transition against the torso's angular velocity
    (Hopper observation[7] = qvel[2], negative = turning backwards), by quintile."""
    state = torch.load(run / "checkpoint" / "state.pt", map_location="cpu", weights_only=False)
    n = int(state["buffer_size"])
    obs = np.load(run / "checkpoint" / "buffer.npz")["observations"][:n]
    r = np.asarray(state["buffer_rewards"][:n], np.float64)
    spin = obs[:, 7].astype(np.float64)
    edges = (-np.inf, -8.0, -4.0, -1.0, 1.0, np.inf)  # fixed bins: observations clip qvel at ±10
    out = [f"Correlation of the learned reward with the torso's angular velocity over all {n} buffer "
           f"transitions: {np.corrcoef(r, spin)[0, 1]:.3f} (negative = backward turning is rewarded).", "",
           "| torso angular velocity (rad/s, < 0 = backwards) | transitions | mean learned reward |", "|---|---|---|"]
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (spin > lo) & (spin <= hi)
        mean = f"{r[sel].mean():.3f}" if sel.any() else "—"
        out.append(f"| ({lo:g}, {hi:g}] | {int(sel.sum())} | {mean} |")
    return out


def _final_video(run: Path, cfg: PebbleConfig, task: str | None) -> str:
    from ptrl.envs.render import render_segment, write_mp4  # picks the OpenGL backend: only when a video is made

    state = torch.load(run / "policy_final.pt", map_location="cpu", weights_only=True)
    agent = SAC(int(state["obs_dim"]), int(state["act_dim"]), dataclasses.replace(cfg.sac, hidden=tuple(state["hidden"])))
    agent.actor.load_state_dict(state["actor"])
    ds = rollout(agent, task_spec(cfg), 1, seed=99_999)
    frames = render_segment(task or cfg.task, ds, 0, len(ds), width=320, height=320)
    write_mp4(frames, run / "final_policy.mp4")
    angle = ds.qpos[:, 2]
    caption = (f"[final_policy.mp4](final_policy.mp4): one deterministic episode, {len(ds)} steps, "
               f"{rotations(angle, 'back'):.2f} backward turns ({full_rotations(angle, 'back')} full), "
               f"ends upright: {upright(angle[-1], ds.qpos[-1, 1])}.")
    with atomic_path(run / "final_policy.txt") as tmp:
        Path(tmp).write_text(caption + "\n")
    return caption


def _read_csv(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        d: dict[str, Any] = {}
        for k, v in r.items():
            if v in ("True", "False"):  # csv writes Python booleans
                d[k] = v == "True"
                continue
            try:
                d[k] = json.loads(v.replace("True", "true").replace("False", "false"))
            except (ValueError, TypeError, AttributeError):
                d[k] = v
        out.append(d)
    return out

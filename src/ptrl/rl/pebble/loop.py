"""The PEBBLE loop: act and store, update SAC, and at feedback stages query → label → train → relabel.

State that must survive a restart is one `PebbleState`; `run_dir/checkpoint/` holds it with the
agent, the reward ensemble, every RNG and the replay buffer, written at episode ends (docs/pebble.md).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ptrl.data.episodes import EpisodeDataset
from ptrl.data.preferences import SKIP, PreferenceSet
from ptrl.data.queries import segment_arrays
from ptrl.envs.make import episode_seed, make_env, mujoco_state
from ptrl.errors import ConfigError
from ptrl.io import atomic_path, write_json_atomic
from ptrl.rl.buffer import ReplayBuffer
from ptrl.rl.checkpoint import load_run_checkpoint, save_run_checkpoint
from ptrl.rl.entropy import RunningStd, state_entropy_reward
from ptrl.rl.networks import EnsembleCritic
from ptrl.rl.pebble.config import PebbleConfig, task_spec
from ptrl.rl.pebble.queries import select_queries
from ptrl.rl.rollout import rollout
from ptrl.rl.sac import SAC
from ptrl.teachers import default_criterion, make_teacher, task_statistics
from ptrl.training.ensemble import RewardEnsemble

__all__ = ["PebbleState", "all_labels", "episode_stats", "reset_critic", "run_pebble", "sac_update"]


def _no_labels() -> dict[str, list]:
    return {"s0": [], "s1": [], "y": [], "stage": [], "annotators": [], "timestamps": []}


@dataclasses.dataclass
class PebbleState:
    """Everything of a run that is not a network, an RNG or the buffer (checkpointed as a dict)."""

    step: int = 0                   # environment steps so far
    episodes: int = 0
    wall: float = 0.0               # seconds of training so far, over restarts
    feedback_started: bool = False  # False while the agent still maximises state entropy
    next_feedback: int = 0          # env step of the next feedback stage
    next_eval: int = 0
    last_ckpt: int = 0
    done: bool = False
    stage_pending: bool = False     # a stage was asked for but not finished (resume redoes it)
    labels: dict[str, list] = dataclasses.field(default_factory=_no_labels)  # every label so far, by column
    stages: list[dict[str, Any]] = dataclasses.field(default_factory=list)   # stages.json rows
    evals: list[dict[str, Any]] = dataclasses.field(default_factory=list)    # evals.csv rows
    episode_log: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # episodes.csv rows

    @classmethod
    def fresh(cls, cfg: PebbleConfig) -> PebbleState:
        return cls(next_feedback=cfg.first_feedback, next_eval=cfg.eval_every or cfg.total_steps)


def episode_stats(dataset: EpisodeDataset, criterion: Callable[[Mapping[str, np.ndarray]], float] | None,
                  extra: Callable[[Mapping[str, np.ndarray]], dict[str, Any]] | None) -> list[dict[str, float]]:
    """Per episode: env return, length, the criterion on the whole episode, and the task's own
    statistics (`ptrl.teachers.task_statistics`: rotations on Hopper)."""
    out = []
    for e in range(dataset.num_episodes):
        s, n = int(dataset.episode_starts[e]), int(dataset.episode_lengths[e])
        seg = {k: v[0] for k, v in segment_arrays(dataset, np.array([s]), n).items()}
        row: dict[str, float] = {"return": float(seg["rewards"].sum()), "length": n}
        row["criterion"] = float(criterion(seg)) if criterion is not None else row["return"]
        if extra is not None:
            row.update(extra(seg))
        out.append(row)
    return out


_EPISODE_FIELDS = ("episode", "step", "phase", "return", "length", "criterion", "rotations", "full_rotations", "landed")
_EVAL_FIELDS = ("step", "stage", "return_mean", "criterion_mean", "criterion_max", "rotations_mean", "full_rotations",
                "landed")


@dataclasses.dataclass
class _Parts:
    """The objects one run works with (built once; the checkpoint restores their state)."""

    cfg: PebbleConfig
    run: Path
    spec: Any            # the TaskSpec with this run's episode length
    env: Any
    agent: SAC
    ensemble: RewardEnsemble
    buffer: ReplayBuffer
    rng: np.random.Generator
    ent_stats: RunningStd
    low: np.ndarray      # action bounds
    high: np.ndarray
    teacher: Any
    criterion: Callable[[Mapping[str, np.ndarray]], float] | None  # what the report tracks per episode
    extra: Callable[[Mapping[str, np.ndarray]], dict[str, Any]] | None  # the task's own episode statistics
    say: Callable[[str], None]


def run_pebble(cfg: PebbleConfig, run_dir: str | Path, *, teacher: Any = None, stop_after_stages: int | None = None,
               log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) PEBBLE; everything is written under `run_dir` (see docs/pebble.md).

    teacher: any object with `label(dataset, queries, rng) -> PreferenceSet` (default:
    `make_teacher(cfg.teacher)`); for `cfg.teacher == "human"` pass the labelling app's teacher,
    `ptrl.label.teacher.make_app_teacher(run_dir, cfg.task)` (what `ptrl pebble --teacher human` does).
    stop_after_stages: return right after that many feedback stages (tests).
    Returns the result dict (also result.json) plus `buffer`, `agent` and `ensemble`.
    """
    torch.set_num_threads(1)
    p = _build(cfg, Path(run_dir), teacher, log or (lambda msg: None))
    st = PebbleState.fresh(cfg)
    ckpt = p.run / "checkpoint"
    if (ckpt / "state.pt").exists():
        st, p.buffer = _load_checkpoint(ckpt, p.agent, p.ensemble, p.rng, p.ent_stats)
        p.say(f"resumed from {ckpt} at step {st.step} (stage {len(st.stages)}, {len(st.labels['y'])} labels)")
    if st.done:
        p.env.close()
        return {**_result(cfg, st), "buffer": p.buffer, "agent": p.agent, "ensemble": p.ensemble}
    bar = (tqdm(total=cfg.total_steps, initial=st.step, desc=f"PEBBLE {cfg.task}", unit="step", mininterval=2.0)
           if cfg.progress else None)
    t0 = time.perf_counter() - st.wall
    pending = bool(st.stage_pending)  # killed while a stage was being labelled / trained: redo it first
    while st.step < cfg.total_steps or pending:
        if pending:
            pending = False
        else:
            _run_episode(p, st, bar)
        # ---------------------------------------------------------------- episode end
        stage_due = (st.step >= st.next_feedback and len(st.labels["y"]) < cfg.max_feedback)
        if stage_due:
            st.wall = time.perf_counter() - t0
            st.stage_pending = True
            _save_checkpoint(ckpt, p.agent, p.ensemble, p.rng, p.ent_stats, p.buffer, st)  # before asking anyone
            _stage(cfg, p.run, st, p.agent, p.ensemble, p.buffer, p.teacher, p.rng, p.low, p.high, p.say)
            st.next_feedback += cfg.feedback_every
            st.stage_pending = False
        if (cfg.eval_every and st.step >= st.next_eval) or st.step >= cfg.total_steps:
            _evaluate(cfg, p.run, st, p.agent, p.spec, p.criterion, p.extra)
            while st.next_eval <= st.step and cfg.eval_every:
                st.next_eval += cfg.eval_every
        if stage_due or st.step - st.last_ckpt >= max(cfg.checkpoint_every, 1) or st.step >= cfg.total_steps:
            st.wall = time.perf_counter() - t0
            st.done = st.step >= cfg.total_steps
            st.last_ckpt = st.step
            _save_checkpoint(ckpt, p.agent, p.ensemble, p.rng, p.ent_stats, p.buffer, st)
        if stop_after_stages is not None and len(st.stages) >= stop_after_stages:
            break
    if bar is not None:
        bar.close()
    p.env.close()
    st.wall = time.perf_counter() - t0
    result = _result(cfg, st)
    if st.step >= cfg.total_steps:
        p.agent.save_policy(p.run / "policy_final.pt")
        write_json_atomic(p.run / "result.json", result)
    return {**result, "buffer": p.buffer, "agent": p.agent, "ensemble": p.ensemble}


def _build(cfg: PebbleConfig, run: Path, teacher: Any, say: Callable[[str], None]) -> _Parts:
    """Environment, agent, reward ensemble, buffer and teacher of a fresh run (config checked first)."""
    run.mkdir(parents=True, exist_ok=True)
    if teacher is None and cfg.teacher == "human":
        raise ConfigError("human labels come through the labelling app: pass its teacher object", field="teacher",
                          found="'human' without teacher=...",
                          expected="run_pebble(cfg, run_dir, teacher=ptrl.label.teacher.make_app_teacher(run_dir, task))")
    teacher = teacher if teacher is not None else make_teacher(cfg.teacher)
    crit_spec = cfg.criterion or (None if cfg.teacher == "human" else cfg.teacher) or default_criterion(cfg.task)
    criterion = getattr(make_teacher(crit_spec), "criterion", None) if crit_spec else None
    spec = task_spec(cfg)
    _write_config(run, cfg)
    env = make_env(spec)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    q0, v0 = mujoco_state(env)
    sac_cfg = dataclasses.replace(cfg.sac, buffer_size=cfg.total_steps)
    agent = SAC(obs_dim, act_dim, sac_cfg, action_low=low, action_high=high, seed=cfg.seed, device=cfg.device)
    ensemble = RewardEnsemble(cfg.reward_model, cfg.model, obs_dim, act_dim, cfg.members, cfg.segment_length,
                              seed=cfg.seed, batch_size=cfg.reward_batch_size, device=cfg.device)
    buffer = ReplayBuffer(obs_dim, act_dim, cfg.total_steps, nq=q0.size, nv=v0.size)
    return _Parts(cfg, run, spec, env, agent, ensemble, buffer, np.random.default_rng(cfg.seed), RunningStd(),
                  low, high, teacher, criterion, task_statistics(cfg.task), say)


def _run_episode(p: _Parts, st: PebbleState, bar: Any) -> None:
    """One environment episode: act, store, reward online (the window of up to H steps), update SAC."""
    cfg, env, buffer, H = p.cfg, p.env, p.buffer, p.cfg.segment_length
    obs, _ = env.reset(seed=episode_seed(cfg.seed, st.episodes))
    ep_start = buffer.size
    while True:
        step = st.step
        qpos, qvel = mujoco_state(env)
        act = p.rng.uniform(p.low, p.high).astype(np.float32) if step < cfg.seed_steps else p.agent.act(obs)
        nxt, r, term, trunc, _ = env.step(act)
        last = step + 1 >= cfg.total_steps
        row = buffer.add(obs, act, 0.0, nxt, bool(term), bool(trunc or last), qpos=qpos, qvel=qvel, env_reward=float(r))
        if p.ensemble.trained:
            lo = max(ep_start, row - H + 1)
            buffer.rewards[row] = p.ensemble.online_reward(buffer.observations[lo:row + 1], buffer.actions[lo:row + 1])
        st.step = step + 1
        if st.step > cfg.seed_steps and buffer.size >= p.agent.config.batch_size:
            sac_update(p.agent, buffer, p.rng, p.ent_stats, cfg, intrinsic=not st.feedback_started)
        if bar is not None:
            bar.update(1)
        if term or trunc or last:
            break
        obs = nxt
    st.episodes += 1
    _log_episode(p.run, st, buffer, ep_start, p.criterion, p.extra)
    if bar is not None and st.episode_log:
        e = st.episode_log[-1]
        bar.set_postfix(stage=len(st.stages), crit=f"{e['criterion']:.2f}", rot=e.get("rotations", ""))


def sac_update(agent: SAC, buffer: ReplayBuffer, rng: np.random.Generator, ent_stats: RunningStd,
                cfg: PebbleConfig, *, intrinsic: bool) -> dict[str, float]:
    """One SAC step; during pre-training the batch reward is the normalised k-NN state entropy of
    the batch states against every state in the buffer (B-Pref `update_state_ent`)."""
    batch = buffer.sample(agent.config.batch_size, rng)
    if intrinsic:
        ref = torch.from_numpy(buffer.observations[: buffer.size])
        r = state_entropy_reward(batch["obs"], ref, cfg.entropy_k, cfg.entropy_c)  # (B,)
        ent_stats.update(r)
        batch["rew"] = (r / max(ent_stats.std, 1e-8)).float()
    return agent.update(batch)


def reset_critic(agent: SAC, seed: int) -> None:
    """Fresh critic and target weights and a fresh Adam state for them (PEBBLE's reset after
    pre-training: the Q-values of the intrinsic reward would mislead the new reward's learning)."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        fresh = EnsembleCritic(agent.obs_dim, agent.act_dim, agent.config.hidden, agent.config.num_critics)
    agent.critic.load_state_dict(fresh.state_dict())
    agent.critic_target.load_state_dict(fresh.state_dict())
    for p in agent.critic.parameters():
        agent.optimizer.state.pop(p, None)


def _stage(cfg, run, st, agent, ensemble, buffer, teacher, rng, low, high, say) -> None:
    """Query → label → train on all labels → relabel the whole buffer (→ reset the critic once)."""
    t_stage = time.perf_counter()
    k = len(st.stages) + 1
    sdir = run / f"stage_{k:02d}"
    sdir.mkdir(exist_ok=True)
    dataset = buffer.to_dataset(action_low=low, action_high=high, source=f"{run}/buffer@{st.step}")
    labels = st.labels
    num = min(cfg.num_queries, cfg.max_feedback - len(labels["y"]))
    min_row = max(0, buffer.size - cfg.query_recent_steps) if cfg.query_recent_steps else 0
    sampler = cfg.sampler if ensemble.trained else "uniform"  # B-Pref: the first batch is uniform
    queries = select_queries(sampler, ensemble, dataset, num, cfg.segment_length, rng, pool_factor=cfg.pool_factor,
                             min_row=min_row, metadata={"stage": k, "step": st.step})
    queries.save(sdir / "queries.npz")
    t_label = time.perf_counter()
    prefs = teacher.label(dataset, queries, rng)
    label_s = time.perf_counter() - t_label
    prefs.save(sdir / "prefs.npz")
    labels["s0"] += prefs.starts_0.tolist()
    labels["s1"] += prefs.starts_1.tolist()
    labels["y"] += prefs.labels.tolist()
    labels["stage"] += [k] * len(prefs)
    labels["annotators"] += (prefs.annotators.tolist() if prefs.annotators is not None else [""] * len(prefs))
    labels["timestamps"] += (prefs.timestamps.tolist() if prefs.timestamps is not None else [time.time()] * len(prefs))
    everything = all_labels(st, cfg.segment_length, dataset, getattr(teacher, "spec", "unknown"))
    everything.save(run / "labels.npz")
    t_train = time.perf_counter()
    fit = ensemble.train(dataset, everything, cfg.reward_epochs, rng) if everything.valid.any() else {}
    train_s = time.perf_counter() - t_train
    first = not st.feedback_started
    if first:
        reset_critic(agent, cfg.seed + 7919)
    t_rel = time.perf_counter()
    if ensemble.trained:  # (a batch of nothing but skips leaves an untrained model: keep the rewards)
        buffer.set_rewards(ensemble.relabel(dataset))
    relabel_s = time.perf_counter() - t_rel
    st.feedback_started = True
    if first:
        for _ in range(cfg.reset_updates):
            sac_update(agent, buffer, rng, RunningStd(), cfg, intrinsic=False)
    ensemble.save(run / "reward_model", {"stage": k, "step": st.step, "labels": len(labels["y"])})
    recent = [e for e in st.episode_log if e["step"] > (st.stages[-1]["step"] if st.stages else 0)]
    y = prefs.labels
    rec = {"stage": k, "step": st.step, "queries": len(prefs), "labels_total": len(labels["y"]), "sampler": sampler,
           "prefer_second": int((y == 1).sum()), "prefer_first": int((y == 0).sum()), "ties": int((y == 0.5).sum()),
           "skipped": int((y == SKIP).sum()), "train_loss": fit.get("loss"), "train_accuracy": fit.get("accuracy"),
           "criterion_mean_since_last": float(np.mean([e["criterion"] for e in recent])) if recent else None,
           "rotations_mean_since_last": (float(np.mean([e["rotations"] for e in recent]))
                                         if recent and "rotations" in recent[0] else None),
           "reward_mean": float(buffer.rewards[: buffer.size].mean()), "label_s": round(label_s, 1),
           "train_s": round(train_s, 1), "relabel_s": round(relabel_s, 1),
           "stage_s": round(time.perf_counter() - t_stage, 1)}
    st.stages.append(rec)
    write_json_atomic(run / "stages.json", st.stages)
    say(f"stage {k} at step {st.step}: {len(prefs)} labels ({len(labels['y'])} total), "
        f"train acc {rec['train_accuracy']}, {rec['stage_s']} s")


def all_labels(st: PebbleState, segment_length: int, dataset: EpisodeDataset, teacher: str) -> PreferenceSet:
    """Every label so far as one PreferenceSet over the current buffer (rows never move: the buffer
    is append-only, so earlier stages' starts index the same transitions)."""
    lab = st.labels
    return PreferenceSet(np.asarray(lab["s0"], np.int64), np.asarray(lab["s1"], np.int64), segment_length,
                         np.asarray(lab["y"], np.float64), annotators=np.asarray(lab["annotators"], str),
                         timestamps=np.asarray(lab["timestamps"], np.float64), teacher=teacher,
                         dataset_fingerprint=dataset.fingerprint, metadata={"stage": list(lab["stage"])})


def _log_episode(run: Path, st: PebbleState, buffer: ReplayBuffer, ep_start: int, criterion, extra) -> None:
    cols = buffer.columns()
    sl = slice(ep_start, buffer.size)
    seg = {"observations": cols["observations"][sl], "actions": cols["actions"][sl], "rewards": cols["env_rewards"][sl],
           "terminals": cols["terminals"][sl], "timesteps": np.arange(1, buffer.size - ep_start + 1),
           "next_observations": cols["next_observations"][sl], "qpos": cols["qpos"][sl], "qvel": cols["qvel"][sl]}
    row: dict[str, Any] = {"episode": st.episodes, "step": st.step,
                           "phase": "reward" if st.feedback_started else "pretrain",
                           "return": round(float(seg["rewards"].sum()), 3), "length": int(buffer.size - ep_start)}
    row["criterion"] = round(float(criterion(seg)) if criterion is not None else row["return"], 4)
    if extra is not None:
        row.update({k: v for k, v in extra(seg).items() if k in _EPISODE_FIELDS})
    st.episode_log.append(row)
    _append_csv(run / "episodes.csv", _EPISODE_FIELDS, row)


def _evaluate(cfg, run, st, agent, spec, criterion, extra) -> None:
    ds = rollout(agent, spec, cfg.eval_episodes, seed=10_000 + st.step)
    rows = episode_stats(ds, criterion, extra)
    rec = {"step": st.step, "stage": len(st.stages), "return_mean": round(float(np.mean([r["return"] for r in rows])), 3),
           "criterion_mean": round(float(np.mean([r["criterion"] for r in rows])), 4),
           "criterion_max": round(float(np.max([r["criterion"] for r in rows])), 4)}
    if rows and "rotations" in rows[0]:
        rec.update(rotations_mean=round(float(np.mean([r["rotations"] for r in rows])), 4),
                   full_rotations=[int(r["full_rotations"]) for r in rows], landed=[bool(r["landed"]) for r in rows])
    st.evals.append(rec)
    _append_csv(run / "evals.csv", _EVAL_FIELDS, rec)


def _append_csv(path: Path, fields: Sequence[str], row: Mapping[str, Any]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(fields)
        w.writerow([json.dumps(row[k]) if isinstance(row.get(k), list) else row.get(k, "") for k in fields])


def _rewrite_logs(run: Path, st: PebbleState) -> None:
    """On resume: the CSV logs hold exactly the checkpoint's rows (a killed run may have appended more)."""
    for name, fields, rows in (("episodes.csv", _EPISODE_FIELDS, st.episode_log), ("evals.csv", _EVAL_FIELDS, st.evals)):
        with atomic_path(run / name) as tmp:
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(fields)
                for r in rows:
                    w.writerow([json.dumps(r[k]) if isinstance(r.get(k), list) else r.get(k, "") for k in fields])
    write_json_atomic(run / "stages.json", st.stages)


def _write_config(run: Path, cfg: PebbleConfig) -> None:
    path = run / "config.json"
    new = cfg.to_dict()
    if path.exists():
        old = json.loads(path.read_text())
        free = {"progress", "video", "eval_every", "eval_episodes", "checkpoint_every", "device"}
        diff = sorted(k for k in new if k not in free and json.dumps(old.get(k), default=str) != json.dumps(new[k], default=str))
        if diff:
            raise ConfigError("this run folder was started with other settings", file=path, field=diff[0],
                              found=new[diff[0]], expected=old.get(diff[0]))
    write_json_atomic(path, new)


def _result(cfg: PebbleConfig, st: PebbleState) -> dict[str, Any]:
    return {"task": cfg.task, "teacher": cfg.teacher, "env_steps": st.step, "episodes": st.episodes,
            "stages": len(st.stages), "labels": len(st.labels["y"]), "wall_s": round(st.wall, 1),
            "stage_log": st.stages, "evals": st.evals}


# ------------------------------------------------------------------------------- checkpoint
def _save_checkpoint(folder: Path, agent, ensemble, rng, ent_stats, buffer, st) -> None:
    save_run_checkpoint(folder, buffer, {
        "agent": agent.state_dict(), "ensemble": ensemble.state_dict(), "rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(), "entropy": ent_stats.state_dict(), "st": dataclasses.asdict(st),
        "cuda_rng": torch.cuda.get_rng_state(agent.device) if agent.device.type == "cuda" else None,
        "buffer_rewards": buffer.rewards[: buffer.size].copy()})


def _load_checkpoint(folder: Path, agent, ensemble, rng, ent_stats) -> tuple[PebbleState, ReplayBuffer]:
    state, buffer = load_run_checkpoint(folder, "PEBBLE")
    buffer.rewards[: buffer.size] = state["buffer_rewards"]  # the relabelled rewards as they were at the state
    agent.load_state_dict(state["agent"])
    ensemble.load_state_dict(state["ensemble"])
    rng.bit_generator.state = state["rng"]
    torch.set_rng_state(state["torch_rng"])
    if agent.device.type == "cuda" and state.get("cuda_rng") is not None:  # dropout masks of the PT ensemble
        torch.cuda.set_rng_state(state["cuda_rng"], agent.device)
    ent_stats.load_state_dict(state["entropy"])
    st = PebbleState(**state["st"])
    _rewrite_logs(folder.parent, st)
    return st, buffer

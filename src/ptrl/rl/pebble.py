"""PEBBLE (Lee, Smith & Abbeel 2021) with Preference Transformer rewards, in one readable file.

Online preference-based RL as the PT paper's Hopper backflip (Kim et al. 2023, §5.4): SAC first
maximises a k-NN state-entropy reward to collect diverse behaviour (unsupervised pre-training);
then, every `feedback_every` steps, M segment pairs are drawn from the replay buffer, labelled by a
teacher (scripted, or humans through the labelling app), the reward model is trained on all labels
so far, the WHOLE replay buffer is relabelled with it (`ptrl.relabel`, exact windows inside each
episode), and SAC continues on the relabelled buffer. The critic is reset once, after pre-training,
as PEBBLE does. New transitions get the current model's reward online: for a non-Markovian PT, the
reward of step t uses its window of up to H previous steps in the current episode, exactly the
window `ptrl.relabel.relabel` gives it later.

Stage boundaries and checkpoints fall on episode ends, so no episode is ever half-relabelled and a
killed run resumes from `run_dir/checkpoint/` with buffer, agent, reward models, labels and every RNG
as they were. Human labels live in the app's database, so a resumed run finds them again.

Sources of the defaults: the PT paper (pt_official.md "What the paper itself states": 10k steps of
pre-training, feedback every 10k steps, 100 queries per stage, 300 in all, PT with 3 layers / 8
heads, 100 epochs per stage) and B-Pref's PEBBLE code (peers.md §1.4: 1000 random seed steps,
k = 5, running-std normalisation, candidate pool 10× M for the disagreement / entropy samplers, an
ensemble of 3, first batch uniform, 100 agent updates right after the critic reset).
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

import ptrl.teachers.backflip  # noqa: F401  (registers the "backflip" teacher)
from ptrl.data.episodes import EpisodeDataset
from ptrl.data.preferences import SKIP, PreferenceSet
from ptrl.data.queries import QuerySet, segment_arrays
from ptrl.errors import CheckpointError, ConfigError, PtrlError, reject_unknown_fields
from ptrl.io import atomic_path, write_json_atomic
from ptrl.rl.buffer import ReplayBuffer
from ptrl.rl.entropy import RunningStd, state_entropy_reward
from ptrl.rl.networks import EnsembleCritic
from ptrl.rl.sac import SAC, SACConfig, _episode_seed
from ptrl.teachers.backflip import full_rotations, rotations, torso_angle_and_height, upright

SAMPLERS = ("uniform", "disagreement", "entropy")
#: Actions reach the reward model clipped to ±(1 − 1e-5), as `ptrl.relabel` feeds them.
_RELABEL_CLIP = 1.0 - 1e-5


# =============================================================================== config
@dataclasses.dataclass
class PebbleConfig:
    """One PEBBLE run. Defaults: the PT paper's Hopper backflip / B-Pref PEBBLE (module docstring)."""

    # --- environment
    task: str = "hopper"
    episode_steps: int = 1000             # Hopper-v5 limit
    terminate_when_unhealthy: bool = False  # a flip leaves the healthy angle range; PEBBLE's DMC hopper never ends early
    # --- schedule (paper: 10k pre-training, then feedback every 10k steps, 3 × 100 queries)
    total_steps: int = 40_000
    seed_steps: int = 1_000               # B-Pref num_seed_steps: uniform random actions, no updates
    unsup_steps: int = 9_000              # entropy-maximising SAC; seed + unsup = 10k (paper)
    feedback_every: int = 10_000          # paper
    num_queries: int = 100                # paper: 100 per stage
    max_feedback: int = 300               # paper: 300 queries in all
    segment_length: int = 100             # paper: H = 100 (3-second clips)
    teacher: str = "backflip"             # make_teacher spec, or "human" (the labelling app)
    criterion: str | None = None          # teacher whose criterion is reported (default: the teacher; "backflip" for humans on hopper)
    # --- query selection (B-Pref)
    sampler: str = "uniform"              # uniform | disagreement | entropy
    ensemble_size: int | None = None      # None: 1 for uniform, 3 for disagreement / entropy (B-Pref)
    pool_factor: int = 10                 # B-Pref large_batch: candidates = pool_factor · M
    query_recent_steps: int | None = None  # draw segments only from the most recent N transitions (None: all)
    # --- reward model (paper: PT, 3 layers, 8 heads, 100 epochs per stage)
    reward_model: str = "pt"              # pt | mr | nmr
    model: dict[str, Any] = dataclasses.field(default_factory=lambda: {"n_layer": 3, "n_head": 8})
    reward_epochs: int = 100
    reward_batch_size: int = 256          # official PT batch
    # --- agent
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    entropy_k: int = 5                    # PEBBLE / B-Pref topK
    entropy_c: float = 1.0                # r_int = log(c + ‖s − s^k‖)
    reset_updates: int = 100              # B-Pref reset_update: SAC updates right after the critic reset
    # --- bookkeeping
    seed: int = 0
    eval_every: int = 5_000               # env steps; 0 = only at the end
    eval_episodes: int = 5
    checkpoint_every: int = 5_000         # env steps (written at the next episode end), plus every stage
    video: bool = True                    # render the final policy into the report
    progress: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.sac, Mapping):
            self.sac = SACConfig(**self.sac)
        self.model = dict(self.model)
        positive = ("episode_steps", "total_steps", "feedback_every", "num_queries", "max_feedback",
                    "segment_length", "reward_epochs", "reward_batch_size", "pool_factor", "entropy_k",
                    "eval_episodes")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError("must be positive", field=name, found=getattr(self, name), expected=">= 1")
        for name in ("seed_steps", "unsup_steps", "reset_updates", "eval_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ConfigError("must be >= 0", field=name, found=getattr(self, name), expected=">= 0")
        if self.sampler not in SAMPLERS:
            raise ConfigError("unknown query sampler", field="sampler", found=repr(self.sampler), expected=SAMPLERS)
        if self.reward_model not in ("pt", "mr", "nmr"):
            raise ConfigError("unknown reward model", field="reward_model", found=repr(self.reward_model),
                              expected="'pt', 'mr' or 'nmr'")
        if self.ensemble_size is not None and self.ensemble_size < 1:
            raise ConfigError("ensemble needs at least one model", field="ensemble_size", found=self.ensemble_size)
        if self.sampler != "uniform" and self.members < 2:
            raise ConfigError("disagreement / entropy sampling needs an ensemble", field="ensemble_size",
                              found=self.members, expected=">= 2 (B-Pref: 3)")
        if self.segment_length > self.episode_steps:
            raise ConfigError("segments must fit in an episode", field="segment_length", found=self.segment_length,
                              expected=f"<= episode_steps ({self.episode_steps})")
        if self.first_feedback > self.total_steps:
            raise ConfigError("the run ends before the first feedback", field="total_steps", found=self.total_steps,
                              expected=f">= seed_steps + unsup_steps ({self.first_feedback})")

    @property
    def members(self) -> int:
        return self.ensemble_size if self.ensemble_size is not None else (1 if self.sampler == "uniform" else 3)

    @property
    def first_feedback(self) -> int:
        return max(self.seed_steps + self.unsup_steps, 1)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PebbleConfig:
        reject_unknown_fields(cls, d, "PEBBLE option")
        d = dict(d)
        if isinstance(d.get("sac"), Mapping):
            d["sac"] = SACConfig(**d["sac"])
        return cls(**d)


def _small_sac(**kw: Any) -> SACConfig:
    return SACConfig(**{"learning_starts": 0, **kw})


#: Named sizes. "paper": the paper's schedule (hours of CPU per 10k steps with a 3-layer PT);
#: "small": the same loop at ~1/5 size, fits a loaded 2-core CPU in well under an hour;
#: "tiny": seconds, for tests.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": dict(episode_steps=250, total_steps=8_000, seed_steps=500, unsup_steps=1_500, feedback_every=2_000,
                  num_queries=50, max_feedback=150, segment_length=50,
                  model={"embed_dim": 64, "n_layer": 1, "n_head": 4, "pref_attn_dim": 64, "attention": "fast"},
                  reward_epochs=100, eval_every=1_000, eval_episodes=2, checkpoint_every=1_000),
    "tiny": dict(episode_steps=50, total_steps=300, seed_steps=50, unsup_steps=50, feedback_every=100,
                 num_queries=6, max_feedback=18, segment_length=10,
                 model={"embed_dim": 16, "n_layer": 1, "n_head": 2, "pref_attn_dim": 16, "max_timestep": 64,
                        "attention": "fast"},
                 reward_epochs=3, reward_batch_size=8, sac=SACConfig(hidden=(32, 32), batch_size=32),
                 reset_updates=5, eval_every=0, eval_episodes=1, checkpoint_every=100, video=False, progress=False),
}


def pebble_preset(name: str, **overrides: Any) -> PebbleConfig:
    """A preset ("paper", "small", "tiny") with field overrides; `sac` may be a dict of SACConfig fields."""
    if name not in PRESETS:
        raise ConfigError("unknown PEBBLE preset", field="preset", found=repr(name), expected=sorted(PRESETS))
    base = copy.deepcopy(PRESETS[name])
    sac_over = overrides.pop("sac", None)
    model_over = overrides.pop("model", None)
    if model_over is not None:
        base["model"] = {**base.get("model", {"n_layer": 3, "n_head": 8}), **dict(model_over)}
    if sac_over is not None:
        sac = base.get("sac", SACConfig())
        base["sac"] = dataclasses.replace(sac, **(sac_over if isinstance(sac_over, Mapping) else dataclasses.asdict(sac_over)))
    return PebbleConfig(**{**base, **overrides})


def task_spec(cfg: PebbleConfig):
    """The registry task with this run's episode length and termination rule."""
    from ptrl.envs.registry import get_task

    spec = get_task(cfg.task)
    kwargs = dict(spec.make_kwargs)
    if spec.gym_id.startswith(("Hopper", "Walker2d")):
        kwargs["terminate_when_unhealthy"] = cfg.terminate_when_unhealthy
    return dataclasses.replace(spec, max_episode_steps=cfg.episode_steps, make_kwargs=kwargs)


# =============================================================================== reward ensemble
class RewardEnsemble:
    """E reward models of one kind, each with its own Adam state, trained on the same labels in
    different random orders (B-Pref); the reward is the ensemble mean."""

    def __init__(self, kind: str, model_config: Mapping[str, Any], obs_dim: int, act_dim: int, members: int,
                 segment_length: int, *, seed: int, batch_size: int = 256) -> None:
        from ptrl.models import build_model
        from ptrl.training import TrainConfig, make_optimizer

        self.kind, self.segment_length, self.batch_size = kind, int(segment_length), int(batch_size)
        cfg = {**dict(model_config), "obs_dim": obs_dim, "act_dim": act_dim}
        if kind == "pt":
            cfg.setdefault("max_timestep", max(1000, self.segment_length))
        self.model_config = cfg
        self.train_config = TrainConfig.for_model(kind, batch_size=batch_size, progress=False)
        self.models = [build_model(kind, cfg, generator=torch.Generator().manual_seed(seed * 1000 + e))
                       for e in range(members)]
        for m in self.models:
            m.segment_length = self.segment_length
            m.eval()  # rewards and query scores are always computed without dropout; only `train` switches
        self.optimizers = [make_optimizer(m, self.train_config) for m in self.models]
        self.trained = False

    # -------------------------------------------------------------- training
    def train(self, dataset: EpisodeDataset, prefs: PreferenceSet, epochs: int,
              rng: np.random.Generator) -> dict[str, float]:
        """`epochs` passes over all labelled pairs per member (warm start: the models keep what
        earlier stages taught them); returns the mean training loss / accuracy after training."""
        from ptrl.training import evaluate_pairs, make_pairs, make_schedule, optimizer_step
        from ptrl.training.optim import batches_per_epoch

        pairs, _ = make_pairs(dataset, prefs, clip_actions=self.train_config.clip_actions)
        n = len(pairs)
        nb = batches_per_epoch(n, self.batch_size)
        out: list[dict[str, float]] = []
        for model, opt in zip(self.models, self.optimizers):
            schedule = make_schedule(self.train_config, epochs, nb)
            model.train()
            count = 0
            for _ in range(epochs):
                perm = rng.permutation(n)
                for b in range(nb):
                    optimizer_step(model, opt, pairs.index(perm[b * self.batch_size:(b + 1) * self.batch_size]),
                                   schedule(count))
                    count += 1
            model.eval()
            out.append(evaluate_pairs(model, pairs))
        self.trained = True
        keys = [k for k in out[0] if isinstance(out[0][k], (int, float))]
        mean = {}
        for k in keys:  # accuracy is NaN when every label is a tie: report None, not a warning
            vals = [o[k] for o in out if o[k] is not None and np.isfinite(o[k])]
            mean[k] = float(np.mean(vals)) if vals else None
        return mean

    # -------------------------------------------------------------- rewards
    def relabel(self, dataset: EpisodeDataset) -> np.ndarray:
        """(N,) ensemble-mean `ptrl.relabel.relabel` of every transition (window H, mode "last")."""
        from ptrl.relabel import relabel

        return np.mean([relabel(m, dataset, window=self.segment_length) for m in self.models], axis=0,
                       dtype=np.float64).astype(np.float32)

    @torch.no_grad()
    def online_reward(self, observations: np.ndarray, actions: np.ndarray) -> float:
        """Reward of the LAST step of an episode prefix (n, ds)/(n, da) with n ≤ H, as relabel
        computes it: the causal sequence of the window's real steps, timesteps 1..n, r̂ at step n."""
        obs = torch.from_numpy(np.ascontiguousarray(observations, np.float32))[None]  # (1, n, ds)
        act = torch.from_numpy(np.clip(actions, -_RELABEL_CLIP, _RELABEL_CLIP).astype(np.float32))[None]
        if self.kind == "mr":
            obs, act = obs[:, -1:], act[:, -1:]
            vals = [float(m(obs, act, None, None).rewards[0, -1]) for m in self.models]
        else:
            n = obs.shape[1]
            ts = torch.arange(1, n + 1, dtype=torch.int64)[None]
            mask = torch.ones(1, n)
            vals = [float(m(obs, act, ts, mask).rewards[0, -1]) for m in self.models]
        return float(np.mean(vals))

    @torch.no_grad()
    def segment_scores(self, dataset: EpisodeDataset, starts: np.ndarray, batch: int = 256) -> np.ndarray:
        """(E, M) segment scores ℓ(σ) of every member (what the Bradley–Terry model compares)."""
        seg = segment_arrays(dataset, starts, self.segment_length)
        clip = self.train_config.clip_actions
        obs = torch.from_numpy(np.ascontiguousarray(seg["observations"], np.float32))
        act = torch.from_numpy(np.clip(seg["actions"], -clip, clip).astype(np.float32))
        ts = torch.from_numpy(seg["timesteps"].astype(np.int64))
        out = np.empty((len(self.models), len(starts)))
        for e, m in enumerate(self.models):
            m.eval()
            for s in range(0, len(starts), batch):
                out[e, s:s + batch] = m(obs[s:s + batch], act[s:s + batch], ts[s:s + batch], None).score.float().numpy()
        return out

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {"models": [m.state_dict() for m in self.models], "optimizers": [o.state_dict() for o in self.optimizers],
                "trained": self.trained}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for m, s in zip(self.models, state["models"]):
            m.load_state_dict(s)
            m.eval()
        for o, s in zip(self.optimizers, state["optimizers"]):
            o.load_state_dict(s)
        self.trained = bool(state["trained"])

    def save(self, folder: Path, extra: dict[str, Any]) -> list[Path]:
        """One `ptrl.checkpoint` folder per member (loadable with `ptrl.load_reward_model`)."""
        from ptrl.checkpoint import save_reward_model

        return [save_reward_model(folder / f"member_{e}", m, {**extra, "segment_length": self.segment_length})
                for e, m in enumerate(self.models)]


# =============================================================================== query selection
def valid_starts(dataset: EpisodeDataset, segment_length: int, min_row: int = 0) -> np.ndarray:
    """Rows r ≥ min_row whose segment [r, r+H) stays inside r's episode."""
    rows = np.arange(len(dataset), dtype=np.int64)
    ends = dataset.episode_ends[dataset.episode_index]
    return rows[(rows + segment_length <= ends) & (rows >= min_row)]


def sample_pairs(dataset: EpisodeDataset, num: int, segment_length: int, rng: np.random.Generator,
                 min_row: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`num` pairs of segment starts, each uniform over the valid starts (independent segments)."""
    ok = valid_starts(dataset, segment_length, min_row)
    if ok.size == 0:
        raise ConfigError("no segment of this length fits in the replay buffer", field="segment_length",
                          found=segment_length, expected=f"episodes longer than H from row {min_row} on")
    return ok[rng.integers(0, ok.size, num)], ok[rng.integers(0, ok.size, num)]


def preference_probs(score_0: np.ndarray, score_1: np.ndarray) -> np.ndarray:
    """P(σ¹ ≻ σ⁰) = sigmoid(ℓ¹ − ℓ⁰), elementwise over (E, P) member scores."""
    return 1.0 / (1.0 + np.exp(-(np.asarray(score_1, np.float64) - np.asarray(score_0, np.float64))))


def disagreement_scores(probs: np.ndarray) -> np.ndarray:
    """(P,) std over the ensemble (axis 0) of each pair's preference probability (B-Pref disagreement)."""
    return np.asarray(probs, np.float64).std(axis=0)


def entropy_scores(probs: np.ndarray) -> np.ndarray:
    """(P,) binary entropy of the ensemble-mean preference probability. (B-Pref's code averages the
    members' entropies instead; the entropy of the mean also counts disagreement as uncertainty.)"""
    p = np.clip(np.asarray(probs, np.float64).mean(axis=0), 1e-12, 1 - 1e-12)
    return -(p * np.log(p) + (1 - p) * np.log(1 - p))


def top_indices(scores: np.ndarray, num: int) -> np.ndarray:
    """Indices of the `num` highest scores, highest first (ties: the earlier candidate)."""
    return np.argsort(-np.asarray(scores), kind="stable")[:num]


def select_queries(sampler: str, ensemble: RewardEnsemble | None, dataset: EpisodeDataset, num: int,
                   segment_length: int, rng: np.random.Generator, *, pool_factor: int = 10,
                   min_row: int = 0, metadata: Mapping[str, Any] | None = None) -> QuerySet:
    """M queries: uniform, or the top M of pool_factor·M uniform candidates by ensemble
    disagreement / entropy (B-Pref's `disagreement_sampling` / `entropy_sampling`)."""
    if sampler not in SAMPLERS:
        raise ConfigError("unknown query sampler", field="sampler", found=repr(sampler), expected=SAMPLERS)
    meta: dict[str, Any] = {"sampler": sampler, "min_row": int(min_row), **dict(metadata or {})}
    if sampler == "uniform":
        s0, s1 = sample_pairs(dataset, num, segment_length, rng, min_row)
    else:
        if ensemble is None:
            raise ConfigError("this sampler needs the reward ensemble", field="sampler", found=sampler)
        c0, c1 = sample_pairs(dataset, num * pool_factor, segment_length, rng, min_row)
        probs = preference_probs(ensemble.segment_scores(dataset, c0), ensemble.segment_scores(dataset, c1))
        scores = disagreement_scores(probs) if sampler == "disagreement" else entropy_scores(probs)
        keep = top_indices(scores, num)
        s0, s1 = c0[keep], c1[keep]
        meta.update(pool=int(num * pool_factor), score_mean_selected=float(scores[keep].mean()),
                    score_mean_pool=float(scores.mean()))
    return QuerySet(s0, s1, segment_length, dataset_fingerprint=dataset.fingerprint, metadata=meta)


# =============================================================================== human teacher
class LabelTimeout(PtrlError):
    """The humans did not finish a batch in time; the run can be resumed (labels are kept)."""


@dataclasses.dataclass
class AppTeacher:
    """Humans through the labelling app: each stage's queries become a project in the app's DB,
    an app server shows them (started here unless `serve=False`), and `label` returns once every
    query has `k` labels (polling the DB every `poll_s` seconds, at most `timeout_s`).

    Re-opening the same queries finds the same project (content key), so labels given before a
    crash are kept. Tokens: the first admin and, when the DB has no annotator yet, one annotator
    are created and their login links printed (and written to `tokens_file` if set).
    """

    db: str = "sqlite:///labels.db"
    project_prefix: str = "pebble"
    task: str = "hopper"
    k: int = 1
    serve: bool = True
    host: str = "127.0.0.1"
    port: int = 8000
    timeout_s: float = 7 * 24 * 3600.0
    poll_s: float = 2.0
    videos: bool = True
    video_dir: Path | None = None
    instructions: str | None = None
    tokens_file: Path | None = None
    log: Callable[[str], None] = print
    spec: str = "human"

    def label(self, dataset: EpisodeDataset, queries: QuerySet,
              rng: np.random.Generator | None = None) -> PreferenceSet:
        from ptrl.label import store
        from ptrl.label.db import Database
        from ptrl.label.export import export_preferences
        from ptrl.label.instructions import default_instructions

        database = Database(self.db)
        stage = int(queries.metadata.get("stage", 0))
        name = f"{self.project_prefix}-stage{stage}"
        project = store.open_project(
            database, name=name, task=self.task, starts_0=queries.starts_0, starts_1=queries.starts_1,
            segment_length=queries.segment_length, dataset_fingerprint=dataset.fingerprint,
            instructions=self.instructions or default_instructions(self.task), k=self.k)
        tokens = {}
        admin = store.ensure_admin(database)
        if admin:
            tokens["admin"] = admin
        if not any(not a.is_admin for a in store.list_annotators(database)):
            tokens["annotator1"] = store.add_annotator(database, "annotator1")[1]
        server = self._start_server(database, project, dataset) if self.serve else None
        base = f"http://{self.host}:{self.port}"
        self.log(f"PEBBLE stage {stage}: {len(queries)} queries waiting in project {name!r} ({self.db})")
        if server is not None:
            self.log(f"  label at {base}/  (annotators log in once with {base}/login?token=<their token>)")
        else:
            self.log(f"  serve them with the labelling app on this database (project {name!r})")
        for who, tok in tokens.items():
            self.log(f"  new {who} login: {base}/login?token={tok}")
        if tokens and self.tokens_file is not None:
            old = json.loads(Path(self.tokens_file).read_text()) if Path(self.tokens_file).exists() else {}
            write_json_atomic(self.tokens_file, {**old, **tokens})
        try:
            self._wait(database, project.id, len(queries))
        finally:
            if server is not None:
                server[0].should_exit = True
                server[1].join(timeout=10)
        prefs = export_preferences(database, project.id, majority=True)
        labels = np.full(len(queries), SKIP)
        stamps = np.full(len(queries), time.time())
        annot = np.full(len(queries), "", dtype=object)
        for i, q in enumerate(prefs.metadata["query_index"]):
            labels[q], stamps[q], annot[q] = prefs.labels[i], prefs.timestamps[i], prefs.annotators[i]
        return PreferenceSet.from_queries(queries, labels, "human", annotators=annot.astype(str), timestamps=stamps,
                                          metadata={"project": name, "db": self.db})

    def _wait(self, database, project_id: int, num: int) -> None:
        from sqlalchemy import func, select

        from ptrl.label.schema import Label, Query

        deadline = time.monotonic() + self.timeout_s
        while True:
            with database.session() as s:
                per_query = dict(s.execute(select(Query.idx, func.count(Label.id)).join(Label, Label.query_id == Query.id)
                                           .where(Query.project_id == project_id).group_by(Query.idx)).all())
            done = sum(c >= self.k for c in per_query.values())
            if done >= num:
                return
            if time.monotonic() > deadline:
                raise LabelTimeout(f"only {done} of {num} queries labelled after {self.timeout_s:.0f} s; "
                                   "resume the run to keep waiting (labels are kept)", field="labels",
                                   found=done, expected=num)
            time.sleep(self.poll_s)

    def _start_server(self, database, project, dataset: EpisodeDataset):
        import uvicorn

        from ptrl.label.app import AppConfig, create_app
        from ptrl.label.videos import RenderedVideos

        videos = None
        if self.videos:
            root = self.video_dir or Path("video-cache")
            videos = RenderedVideos(root, self.task, dataset)
        app = create_app(database, project, videos, config=AppConfig(autosave_s=0), dataset=dataset)
        server = uvicorn.Server(uvicorn.Config(app, host=self.host, port=self.port, log_level="warning"))
        thread = threading.Thread(target=server.run, name="ptrl-pebble-app", daemon=True)
        thread.start()
        t0 = time.monotonic()
        while not server.started and thread.is_alive() and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        if not server.started:
            raise ConfigError("the labelling app did not start", field="port", found=self.port,
                              expected="a free port on " + self.host)
        return server, thread


# =============================================================================== episode statistics
def episode_stats(dataset: EpisodeDataset, criterion: Callable[[Mapping[str, np.ndarray]], float] | None,
                  hopper: bool) -> list[dict[str, float]]:
    """Per episode: env return, length, the criterion on the whole episode, and (Hopper) rotations."""
    out = []
    for e in range(dataset.num_episodes):
        s, n = int(dataset.episode_starts[e]), int(dataset.episode_lengths[e])
        seg = {k: v[0] for k, v in segment_arrays(dataset, np.array([s]), n).items()}
        row: dict[str, float] = {"return": float(seg["rewards"].sum()), "length": n}
        row["criterion"] = float(criterion(seg)) if criterion is not None else row["return"]
        if hopper:
            angle, height = torso_angle_and_height(seg)
            row.update(rotations=round(rotations(angle, "back"), 4), rotations_any=round(rotations(angle, "any"), 4),
                       full_rotations=full_rotations(angle, "back"), landed=bool(upright(angle[-1], height[-1])))
        out.append(row)
    return out


def rollout(agent: SAC, spec, episodes: int, seed: int, *, deterministic: bool = True) -> EpisodeDataset:
    """Policy episodes with MuJoCo state, as a dataset (for criterion scores and video)."""
    from ptrl.envs.make import make_env, mujoco_state

    env = make_env(spec)
    q0, v0 = mujoco_state(env)
    buf = ReplayBuffer(agent.obs_dim, agent.act_dim, episodes * spec.max_episode_steps, nq=q0.size, nv=v0.size)
    for e in range(episodes):
        obs, _ = env.reset(seed=_episode_seed(seed, e))
        done = False
        while not done:
            qpos, qvel = mujoco_state(env)
            act = agent.act(obs, deterministic=deterministic)
            nxt, r, term, trunc, _ = env.step(act)
            buf.add(obs, act, float(r), nxt, bool(term), bool(trunc), qpos=qpos, qvel=qvel)
            done = term or trunc
            obs = nxt
        buf.end_episode()
    env.close()
    return buf.to_dataset(source="<pebble evaluation>")


# =============================================================================== the loop
_EPISODE_FIELDS = ("episode", "step", "phase", "return", "length", "criterion", "rotations", "full_rotations", "landed")
_EVAL_FIELDS = ("step", "stage", "return_mean", "criterion_mean", "criterion_max", "rotations_mean", "full_rotations",
                "landed")


def run_pebble(cfg: PebbleConfig, run_dir: str | Path, *, teacher: Any = None, stop_after_stages: int | None = None,
               log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) PEBBLE; everything is written under `run_dir` (see docs/pebble.md).

    teacher: a Teacher object (default: `make_teacher(cfg.teacher)`, or an `AppTeacher` for "human").
    stop_after_stages: return right after that many feedback stages (tests).
    Returns the result dict (also result.json) plus `buffer`, `agent` and `ensemble`.
    """
    from ptrl.envs.make import make_env, mujoco_state
    from ptrl.teachers import make_teacher

    torch.set_num_threads(1)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    say = log or (lambda msg: None)
    if teacher is None and cfg.teacher == "human":
        from ptrl.teachers.backflip import BACKFLIP_INSTRUCTIONS

        flip = cfg.task == "hopper" and (cfg.criterion or "backflip").startswith("backflip")
        teacher = AppTeacher(task=cfg.task, db=f"sqlite:///{run.resolve() / 'labels.db'}", video_dir=run / "video-cache",
                             tokens_file=run / "tokens.json", instructions=BACKFLIP_INSTRUCTIONS if flip else None)
    elif teacher is None:
        teacher = make_teacher(cfg.teacher)
    crit_spec = cfg.criterion or (None if cfg.teacher == "human" else cfg.teacher)
    if crit_spec is None and cfg.task == "hopper":
        crit_spec = "backflip"
    criterion = getattr(make_teacher(crit_spec), "criterion", None) if crit_spec else None
    hopper = cfg.task == "hopper"
    spec = task_spec(cfg)
    _write_config(run, cfg)

    env = make_env(spec)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    q0, v0 = mujoco_state(env)
    sac_cfg = dataclasses.replace(cfg.sac, buffer_size=cfg.total_steps)
    agent = SAC(obs_dim, act_dim, sac_cfg, action_low=low, action_high=high, seed=cfg.seed)
    ensemble = RewardEnsemble(cfg.reward_model, cfg.model, obs_dim, act_dim, cfg.members, cfg.segment_length,
                              seed=cfg.seed, batch_size=cfg.reward_batch_size)
    rng = np.random.default_rng(cfg.seed)
    ent_stats = RunningStd()
    buffer = ReplayBuffer(obs_dim, act_dim, cfg.total_steps, nq=q0.size, nv=v0.size)
    st = _fresh_state(cfg)
    ckpt = run / "checkpoint"
    if (ckpt / "state.pt").exists():
        st, buffer = _load_checkpoint(ckpt, agent, ensemble, rng, ent_stats)
        say(f"resumed from {ckpt} at step {st['step']} (stage {len(st['stages'])}, {len(st['labels']['y'])} labels)")
    if st.get("done"):
        env.close()
        return {**_result(cfg, st), "buffer": buffer, "agent": agent, "ensemble": ensemble}

    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_steps, initial=st["step"], desc=f"PEBBLE {cfg.task}", unit="step", mininterval=2.0)
    t0 = time.perf_counter() - st["wall"]
    H = cfg.segment_length

    def _run_episode() -> None:
        """One environment episode: act, store, reward online, update."""
        obs, _ = env.reset(seed=_episode_seed(cfg.seed, st["episodes"]))
        ep_start = buffer.size
        while True:  # one episode
            step = st["step"]
            qpos, qvel = mujoco_state(env)
            if step < cfg.seed_steps:
                act = rng.uniform(low, high).astype(np.float32)
            else:
                act = agent.act(obs)
            nxt, r, term, trunc, _ = env.step(act)
            last = step + 1 >= cfg.total_steps
            row = buffer.add(obs, act, 0.0, nxt, bool(term), bool(trunc or last), qpos=qpos, qvel=qvel, env_reward=float(r))
            if ensemble.trained:
                lo = max(ep_start, row - H + 1)
                buffer.rewards[row] = ensemble.online_reward(buffer.observations[lo:row + 1], buffer.actions[lo:row + 1])
            st["step"] = step + 1
            if st["step"] > cfg.seed_steps and buffer.size >= sac_cfg.batch_size:
                _sac_update(agent, buffer, rng, ent_stats, cfg, intrinsic=not st["feedback_started"])
            if bar is not None:
                bar.update(1)
            if term or trunc or last:
                break
            obs = nxt
        st["episodes"] += 1
        _log_episode(run, st, buffer, ep_start, criterion, hopper)
        if bar is not None and st["episode_log"]:
            e = st["episode_log"][-1]
            bar.set_postfix(stage=len(st["stages"]), crit=f"{e['criterion']:.2f}", rot=e.get("rotations", ""))

    pending = bool(st.get("stage_pending"))  # killed while a stage was being labelled / trained: redo it first
    while st["step"] < cfg.total_steps or pending:
        if pending:
            pending = False
        else:
            _run_episode()
        # ---------------------------------------------------------------- episode end
        stage_due = (st["step"] >= st["next_feedback"] and len(st["labels"]["y"]) < cfg.max_feedback)
        if stage_due:
            st["wall"] = time.perf_counter() - t0
            st["stage_pending"] = True
            _save_checkpoint(ckpt, agent, ensemble, rng, ent_stats, buffer, st)  # before asking anyone
            _stage(cfg, run, st, agent, ensemble, buffer, teacher, rng, low, high, say)
            st["next_feedback"] += cfg.feedback_every
            st["stage_pending"] = False
        eval_due = cfg.eval_every and st["step"] >= st["next_eval"]
        if eval_due or st["step"] >= cfg.total_steps:
            _evaluate(cfg, run, st, agent, spec, criterion, hopper)
            while st["next_eval"] <= st["step"] and cfg.eval_every:
                st["next_eval"] += cfg.eval_every
        if stage_due or st["step"] - st["last_ckpt"] >= max(cfg.checkpoint_every, 1) or st["step"] >= cfg.total_steps:
            st["wall"] = time.perf_counter() - t0
            st["done"] = st["step"] >= cfg.total_steps
            st["last_ckpt"] = st["step"]
            _save_checkpoint(ckpt, agent, ensemble, rng, ent_stats, buffer, st)
        if stop_after_stages is not None and len(st["stages"]) >= stop_after_stages:
            break
    if bar is not None:
        bar.close()
    env.close()
    st["wall"] = time.perf_counter() - t0
    result = _result(cfg, st)
    if st["step"] >= cfg.total_steps:
        agent.save_policy(run / "policy_final.pt")
        write_json_atomic(run / "result.json", result)
    return {**result, "buffer": buffer, "agent": agent, "ensemble": ensemble}


def _fresh_state(cfg: PebbleConfig) -> dict[str, Any]:
    return {"step": 0, "episodes": 0, "wall": 0.0, "feedback_started": False, "next_feedback": cfg.first_feedback,
            "next_eval": cfg.eval_every or cfg.total_steps, "last_ckpt": 0, "done": False,
            "labels": {"s0": [], "s1": [], "y": [], "stage": [], "annotators": [], "timestamps": []},
            "stages": [], "evals": [], "episode_log": []}


def _sac_update(agent: SAC, buffer: ReplayBuffer, rng: np.random.Generator, ent_stats: RunningStd,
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
    k = len(st["stages"]) + 1
    sdir = run / f"stage_{k:02d}"
    sdir.mkdir(exist_ok=True)
    dataset = buffer.to_dataset(action_low=low, action_high=high, source=f"{run}/buffer@{st['step']}")
    labels = st["labels"]
    num = min(cfg.num_queries, cfg.max_feedback - len(labels["y"]))
    min_row = max(0, buffer.size - cfg.query_recent_steps) if cfg.query_recent_steps else 0
    sampler = cfg.sampler if ensemble.trained else "uniform"  # B-Pref: the first batch is uniform
    queries = select_queries(sampler, ensemble, dataset, num, cfg.segment_length, rng, pool_factor=cfg.pool_factor,
                             min_row=min_row, metadata={"stage": k, "step": st["step"]})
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
    first = not st["feedback_started"]
    if first:
        reset_critic(agent, cfg.seed + 7919)
    t_rel = time.perf_counter()
    if ensemble.trained:  # (a batch of nothing but skips leaves an untrained model: keep the rewards)
        buffer.set_rewards(ensemble.relabel(dataset))
    relabel_s = time.perf_counter() - t_rel
    st["feedback_started"] = True
    if first:
        for _ in range(cfg.reset_updates):
            _sac_update(agent, buffer, rng, RunningStd(), cfg, intrinsic=False)
    ensemble.save(run / "reward_model", {"stage": k, "step": st["step"], "labels": len(labels["y"])})
    recent = [e for e in st["episode_log"] if e["step"] > (st["stages"][-1]["step"] if st["stages"] else 0)]
    y = prefs.labels
    rec = {"stage": k, "step": st["step"], "queries": len(prefs), "labels_total": len(labels["y"]), "sampler": sampler,
           "prefer_second": int((y == 1).sum()), "prefer_first": int((y == 0).sum()), "ties": int((y == 0.5).sum()),
           "skipped": int((y == SKIP).sum()), "train_loss": fit.get("loss"), "train_accuracy": fit.get("accuracy"),
           "criterion_mean_since_last": float(np.mean([e["criterion"] for e in recent])) if recent else None,
           "rotations_mean_since_last": (float(np.mean([e["rotations"] for e in recent]))
                                         if recent and "rotations" in recent[0] else None),
           "reward_mean": float(buffer.rewards[: buffer.size].mean()), "label_s": round(label_s, 1),
           "train_s": round(train_s, 1), "relabel_s": round(relabel_s, 1),
           "stage_s": round(time.perf_counter() - t_stage, 1)}
    st["stages"].append(rec)
    write_json_atomic(run / "stages.json", st["stages"])
    say(f"stage {k} at step {st['step']}: {len(prefs)} labels ({len(labels['y'])} total), "
        f"train acc {rec['train_accuracy']}, {rec['stage_s']} s")


def all_labels(st: dict[str, Any], segment_length: int, dataset: EpisodeDataset, teacher: str) -> PreferenceSet:
    """Every label so far as one PreferenceSet over the current buffer (rows never move: the buffer
    is append-only, so earlier stages' starts index the same transitions)."""
    lab = st["labels"]
    return PreferenceSet(np.asarray(lab["s0"], np.int64), np.asarray(lab["s1"], np.int64), segment_length,
                         np.asarray(lab["y"], np.float64), annotators=np.asarray(lab["annotators"], str),
                         timestamps=np.asarray(lab["timestamps"], np.float64), teacher=teacher,
                         dataset_fingerprint=dataset.fingerprint, metadata={"stage": list(lab["stage"])})


def _log_episode(run: Path, st: dict[str, Any], buffer: ReplayBuffer, ep_start: int, criterion, hopper: bool) -> None:
    cols = buffer.columns()
    sl = slice(ep_start, buffer.size)
    seg = {"observations": cols["observations"][sl], "actions": cols["actions"][sl], "rewards": cols["env_rewards"][sl],
           "terminals": cols["terminals"][sl], "timesteps": np.arange(1, buffer.size - ep_start + 1),
           "next_observations": cols["next_observations"][sl], "qpos": cols["qpos"][sl], "qvel": cols["qvel"][sl]}
    row: dict[str, Any] = {"episode": st["episodes"], "step": st["step"],
                           "phase": "reward" if st["feedback_started"] else "pretrain",
                           "return": round(float(seg["rewards"].sum()), 3), "length": int(buffer.size - ep_start)}
    row["criterion"] = round(float(criterion(seg)) if criterion is not None else row["return"], 4)
    if hopper:
        angle, height = torso_angle_and_height(seg)
        row.update(rotations=round(rotations(angle, "back"), 4), full_rotations=full_rotations(angle, "back"),
                   landed=bool(upright(angle[-1], height[-1])))
    st["episode_log"].append(row)
    _append_csv(run / "episodes.csv", _EPISODE_FIELDS, row)


def _evaluate(cfg, run, st, agent, spec, criterion, hopper) -> None:
    ds = rollout(agent, spec, cfg.eval_episodes, seed=10_000 + st["step"])
    rows = episode_stats(ds, criterion, hopper)
    rec = {"step": st["step"], "stage": len(st["stages"]), "return_mean": round(float(np.mean([r["return"] for r in rows])), 3),
           "criterion_mean": round(float(np.mean([r["criterion"] for r in rows])), 4),
           "criterion_max": round(float(np.max([r["criterion"] for r in rows])), 4)}
    if hopper:
        rec.update(rotations_mean=round(float(np.mean([r["rotations"] for r in rows])), 4),
                   full_rotations=[int(r["full_rotations"]) for r in rows], landed=[bool(r["landed"]) for r in rows])
    st["evals"].append(rec)
    _append_csv(run / "evals.csv", _EVAL_FIELDS, rec)


def _append_csv(path: Path, fields: Sequence[str], row: Mapping[str, Any]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(fields)
        w.writerow([json.dumps(row[k]) if isinstance(row.get(k), list) else row.get(k, "") for k in fields])


def _rewrite_logs(run: Path, st: dict[str, Any]) -> None:
    """On resume: the CSV logs hold exactly the checkpoint's rows (a killed run may have appended more)."""
    for name, fields, rows in (("episodes.csv", _EPISODE_FIELDS, st["episode_log"]), ("evals.csv", _EVAL_FIELDS, st["evals"])):
        with atomic_path(run / name) as tmp:
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(fields)
                for r in rows:
                    w.writerow([json.dumps(r[k]) if isinstance(r.get(k), list) else r.get(k, "") for k in fields])
    write_json_atomic(run / "stages.json", st["stages"])


def _write_config(run: Path, cfg: PebbleConfig) -> None:
    path = run / "config.json"
    new = cfg.to_dict()
    if path.exists():
        old = json.loads(path.read_text())
        free = {"progress", "video", "eval_every", "eval_episodes", "checkpoint_every"}
        diff = sorted(k for k in new if k not in free and json.dumps(old.get(k), default=str) != json.dumps(new[k], default=str))
        if diff:
            raise ConfigError("this run folder was started with other settings", file=path, field=diff[0],
                              found=new[diff[0]], expected=old.get(diff[0]))
    write_json_atomic(path, new)


def _result(cfg: PebbleConfig, st: dict[str, Any]) -> dict[str, Any]:
    return {"task": cfg.task, "teacher": cfg.teacher, "env_steps": st["step"], "episodes": st["episodes"],
            "stages": len(st["stages"]), "labels": len(st["labels"]["y"]), "wall_s": round(st["wall"], 1),
            "stage_log": st["stages"], "evals": st["evals"]}


# =============================================================================== checkpoint
def _save_checkpoint(folder: Path, agent, ensemble, rng, ent_stats, buffer, st) -> None:
    """Buffer first, then state.pt naming the buffer size (a crash in between leaves the previous
    state.pt, whose buffer prefix the new buffer.npz still holds: checked and cut on load)."""
    folder.mkdir(parents=True, exist_ok=True)
    buffer.save(folder / "buffer.npz")
    with atomic_path(folder / "state.pt") as tmp:
        torch.save({"agent": agent.state_dict(), "ensemble": ensemble.state_dict(), "rng": rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "entropy": ent_stats.state_dict(), "st": st,
                    "buffer_size": buffer.size, "buffer_rewards": buffer.rewards[: buffer.size].copy()}, tmp)


def _load_checkpoint(folder: Path, agent, ensemble, rng, ent_stats) -> tuple[dict[str, Any], ReplayBuffer]:
    try:
        state = torch.load(folder / "state.pt", map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise CheckpointError(f"cannot read PEBBLE checkpoint ({exc})", file=folder / "state.pt") from exc
    buffer = ReplayBuffer.load(folder / "buffer.npz")
    n = int(state["buffer_size"])
    if buffer.size < n:
        raise CheckpointError("replay buffer is shorter than the checkpoint says", file=folder / "buffer.npz",
                              field="buffer_size", found=buffer.size, expected=n)
    if buffer.size > n:  # a newer buffer.npz next to an older state.pt: drop the newer rows
        buffer.size = n
        buffer._starts = [s for s in buffer._starts if s < n]
        buffer._episode_open = False
    buffer.rewards[:n] = state["buffer_rewards"]
    agent.load_state_dict(state["agent"])
    ensemble.load_state_dict(state["ensemble"])
    rng.bit_generator.state = state["rng"]
    torch.set_rng_state(state["torch_rng"])
    ent_stats.load_state_dict(state["entropy"])
    st = state["st"]
    _rewrite_logs(folder.parent, st)
    return st, buffer


# =============================================================================== report
def write_report(run_dir: str | Path, *, video: bool = True, task: str | None = None,
                 log: Callable[[str], None] | None = None) -> Path:
    """report.md + PNG plots (+ final_policy.mp4) from a run folder's logs and final policy."""
    import matplotlib

    matplotlib.use("Agg")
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
    from ptrl.envs.render import render_segment, write_mp4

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

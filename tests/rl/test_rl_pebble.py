"""PEBBLE on a tiny budget: pre-training reward, one query/label/train/relabel stage, online PT
rewards, samplers, critic reset, resume after SIGKILL, and the pause-for-humans path via the app."""
from __future__ import annotations

import copy
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ptrl.data.preferences import PreferenceSet
from ptrl.errors import ConfigError
from ptrl.relabel import relabel
from ptrl.rl.buffer import ReplayBuffer
from ptrl.rl.entropy import RunningStd, knn_distance, state_entropy_reward
from ptrl.analysis.pebble_report import write_report
from ptrl.label.teacher import AppTeacher
from ptrl.rl.pebble import (
    disagreement_scores,
    entropy_scores,
    pebble_preset,
    reset_critic,
    run_pebble,
    sample_pairs,
    select_queries,
    sac_update,
    top_indices,
)
from ptrl.rl.sac import SAC, SACConfig
from ptrl.training.ensemble import RewardEnsemble

REPO = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------ the intrinsic reward
def test_knn_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(300, 7)).astype(np.float32)
    idx = rng.integers(0, 300, 40)
    x = ref[idx]
    got = knn_distance(torch.from_numpy(x), torch.from_numpy(ref), k=5, chunk=64).numpy()
    for i, row in enumerate(x):
        d = np.sort(np.sqrt(((ref.astype(np.float64) - row) ** 2).sum(1)))
        assert d[0] == 0.0  # the state itself
        assert got[i] == pytest.approx(d[5], rel=1e-5)  # 5th neighbour other than itself
    outside = rng.normal(size=(10, 7)).astype(np.float32)
    got = knn_distance(torch.from_numpy(outside), torch.from_numpy(ref), k=3, self_included=False).numpy()
    for i, row in enumerate(outside):
        assert got[i] == pytest.approx(np.sort(np.linalg.norm(ref - row, axis=1))[2], rel=1e-5)
    r = state_entropy_reward(torch.from_numpy(x), torch.from_numpy(ref), k=5, c=1.0).numpy()
    np.testing.assert_allclose(r, np.log(1.0 + knn_distance(torch.from_numpy(x), torch.from_numpy(ref), 5).numpy()), rtol=1e-6)
    with pytest.raises(ConfigError, match="k-NN"):
        knn_distance(torch.from_numpy(x), torch.from_numpy(ref[:5]), k=5)


def test_running_std_is_the_std_of_everything_seen():
    rng = np.random.default_rng(1)
    stats = RunningStd(epsilon=0.0 + 1e-12)
    chunks = [rng.normal(3.0, 2.0, size=n) for n in (5, 100, 37)]
    for c in chunks:
        stats.update(c)
    allv = np.concatenate(chunks)
    assert stats.mean == pytest.approx(allv.mean(), rel=1e-6)
    assert stats.std == pytest.approx(allv.std(), rel=1e-6)


def test_pretraining_batch_reward_is_the_normalised_knn_entropy():
    rng = np.random.default_rng(2)
    buf = ReplayBuffer(4, 2, 200)
    for i in range(120):
        buf.add(rng.normal(size=4), rng.uniform(-1, 1, 2), 0.0, rng.normal(size=4), False, i % 40 == 39)
    seen = []

    class Recording(SAC):
        def update(self, batch):  # the real update, with the batch kept for the check
            seen.append({k: v.clone() for k, v in batch.items()})
            return super().update(batch)

    agent = Recording(4, 2, SACConfig(hidden=(8,), batch_size=16))
    cfg = pebble_preset("tiny")
    stats = RunningStd()
    replay = copy.deepcopy(rng)
    sac_update(agent, buf, rng, stats, cfg, intrinsic=True)
    idx = replay.integers(0, buf.size, size=16)  # the rows the update drew
    obs = buf.observations[idx].astype(np.float64)
    ref = buf.observations[: buf.size].astype(np.float64)
    brute = np.array([np.log(1.0 + np.sort(np.linalg.norm(ref - o, axis=1))[5]) for o in obs])
    expected_std = RunningStd()
    expected_std.update(brute)
    np.testing.assert_allclose(seen[0]["obs"].numpy(), buf.observations[idx])
    np.testing.assert_allclose(seen[0]["rew"].numpy(), brute / expected_std.std, rtol=1e-5)
    sac_update(agent, buf, rng, stats, cfg, intrinsic=False)  # after pre-training: the buffer's rewards
    assert torch.equal(seen[1]["rew"], torch.zeros(16))


def test_reset_critic_gives_fresh_weights_and_adam_state():
    agent = SAC(4, 2, SACConfig(hidden=(8,), batch_size=8))
    batch = {"obs": torch.randn(8, 4), "act": torch.rand(8, 2) * 2 - 1, "rew": torch.randn(8),
             "next_obs": torch.randn(8, 4), "done": torch.zeros(8)}
    agent.update(batch)
    before_actor = [p.clone() for p in agent.actor.parameters()]
    reset_critic(agent, seed=5)
    other = SAC(4, 2, SACConfig(hidden=(8,), batch_size=8))
    reset_critic(other, seed=5)
    for a, b, t in zip(agent.critic.parameters(), other.critic.parameters(), agent.critic_target.parameters()):
        assert torch.equal(a, b) and torch.equal(a, t)
        assert a not in agent.optimizer.state
    assert all(torch.equal(a, b) for a, b in zip(before_actor, agent.actor.parameters()))  # the policy is kept
    agent.update(batch)  # and training goes on


# ------------------------------------------------------------------ one stage, relabelling
def test_pretraining_then_one_stage_relabels_the_whole_buffer(tmp_path):
    cfg = pebble_preset("tiny")
    res = run_pebble(cfg, tmp_path / "run", stop_after_stages=1)
    buf, ens = res["buffer"], res["ensemble"]
    assert res["stages"] == 1 and res["labels"] == cfg.num_queries
    assert buf.size == cfg.first_feedback  # pre-training filled the buffer up to the first feedback
    assert len(buf.episode_starts) == cfg.first_feedback // cfg.episode_steps
    assert np.abs(buf.env_rewards[: buf.size]).sum() > 0  # env rewards kept beside the learned ones
    dataset = buf.to_dataset()
    expected = relabel(ens.models[0], dataset, window=cfg.segment_length)
    np.testing.assert_array_equal(buf.rewards[: buf.size], expected)  # exactly ptrl.relabel on the export
    assert np.std(expected) > 0
    labels = PreferenceSet.load(tmp_path / "run" / "labels.npz")
    stage = PreferenceSet.load(tmp_path / "run" / "stage_01" / "prefs.npz")
    np.testing.assert_array_equal(labels.labels, stage.labels)
    assert stage.teacher == "backflip:tie_margin=0.02"
    from ptrl.teachers import make_teacher

    again = make_teacher("backflip").label(dataset, stage.queries)
    np.testing.assert_array_equal(again.labels, stage.labels)  # the teacher's labels, as stored
    for s in np.r_[stage.starts_0, stage.starts_1]:  # segments inside one episode
        ep = dataset.episode_index[s]
        assert s + cfg.segment_length <= dataset.episode_ends[ep]


def test_online_pt_reward_equals_the_relabelled_window(tmp_path):
    cfg = pebble_preset("tiny")
    res = run_pebble(cfg, tmp_path / "run", stop_after_stages=1)
    ens, ds = res["ensemble"], res["buffer"].to_dataset()
    H = cfg.segment_length
    full = ens.relabel(ds)
    for t in [0, 1, H - 2, H - 1, H, 37, 49, 50, 51, 99]:  # episode starts at 0 and 50
        start = int(ds.episode_starts[ds.episode_index[t]])
        lo = max(start, t - H + 1)
        got = ens.online_reward(ds.observations[lo:t + 1], ds.actions[lo:t + 1])
        assert got == pytest.approx(float(full[t]), abs=2e-5)


def test_full_tiny_run_writes_logs_and_report(tmp_path):
    cfg = pebble_preset("tiny", sampler="disagreement", total_steps=250)
    res = run_pebble(cfg, tmp_path / "run")
    run = tmp_path / "run"
    assert res["stages"] == 2 and res["labels"] == 2 * cfg.num_queries  # stages at steps 100 and 200
    assert [s["sampler"] for s in res["stage_log"]] == ["uniform", "disagreement"]  # first batch uniform (B-Pref)
    assert len(res["ensemble"].models) == 3
    for name in ("episodes.csv", "evals.csv", "stages.json", "result.json", "policy_final.pt",
                 "reward_model/member_2/model.json"):
        assert (run / name).exists(), name
    from ptrl.checkpoint import load_reward_model

    assert load_reward_model(run / "reward_model" / "member_0").kind == "pt"
    report = write_report(run, video=False).read_text()
    assert "| 2 | 200 |" in report and "rotations" in report
    again = run_pebble(cfg, run)  # finished run: nothing to redo
    assert again["env_steps"] == 250 and again["stages"] == 2


def test_config_mismatch_on_resume_names_the_field(tmp_path):
    run_pebble(pebble_preset("tiny"), tmp_path / "run", stop_after_stages=1)
    with pytest.raises(ConfigError, match="other settings") as exc:
        run_pebble(pebble_preset("tiny", num_queries=4), tmp_path / "run")
    assert exc.value.field == "num_queries"


# ------------------------------------------------------------------ samplers
def test_disagreement_and_entropy_scores_on_a_constructed_example():
    probs = np.array([[0.5, 0.9, 0.1, 0.5], [0.5, 0.1, 0.1, 0.5], [0.5, 0.5, 0.1, 0.5]])  # (E=3, P=4)
    dis = disagreement_scores(probs)
    np.testing.assert_allclose(dis, [0.0, np.std([0.9, 0.1, 0.5]), 0.0, 0.0], atol=1e-12)
    assert top_indices(dis, 1).tolist() == [1]
    ent = entropy_scores(probs)
    assert top_indices(ent, 3).tolist() == [0, 1, 3]  # mean p = 0.5 → maximal entropy; 0.1 is the surest
    assert ent[2] < ent[0]


def test_disagreement_sampler_picks_the_pairs_the_members_disagree_on_most():
    rng = np.random.default_rng(3)
    buf = ReplayBuffer(3, 1, 400)
    for i in range(400):
        buf.add(rng.normal(size=3), rng.uniform(-1, 1, 1), 0.0, rng.normal(size=3), False, i % 100 == 99)
    ds = buf.to_dataset()
    ens = RewardEnsemble("mr", {"hidden": ()}, 3, 1, members=2, segment_length=10, seed=0)
    with torch.no_grad():  # member 0 rewards obs[0], member 1 penalises it: they disagree on Δ mean obs[0]
        for sign, m in zip((1.0, -1.0), ens.models):
            lin = m.net[0]
            lin.weight.zero_()
            lin.weight[0, 0] = sign
            lin.bias.zero_()
    replay = copy.deepcopy(rng)
    q = select_queries("disagreement", ens, ds, 5, 10, rng, pool_factor=10)
    c0, c1 = sample_pairs(ds, 50, 10, replay)
    mean0 = lambda s: np.array([ds.observations[a:a + 10, 0].mean() for a in s])  # noqa: E731
    gap = np.abs(mean0(c1) - mean0(c0))
    best = np.argsort(-gap, kind="stable")[:5]
    np.testing.assert_array_equal(q.starts_0, c0[best])
    np.testing.assert_array_equal(q.starts_1, c1[best])
    assert q.metadata["sampler"] == "disagreement" and q.metadata["pool"] == 50
    u = select_queries("uniform", None, ds, 7, 10, np.random.default_rng(0))
    assert len(u) == 7 and all(s % 100 <= 90 for s in np.r_[u.starts_0, u.starts_1])  # inside episodes
    with pytest.raises(ConfigError, match="sampler"):
        select_queries("k-center", ens, ds, 5, 10, rng)


def test_disagreement_needs_an_ensemble():
    with pytest.raises(ConfigError, match="ensemble") as exc:
        pebble_preset("tiny", sampler="entropy", ensemble_size=1)
    assert exc.value.field == "ensemble_size"
    assert pebble_preset("tiny", sampler="entropy").members == 3
    assert pebble_preset("tiny").members == 1


# ------------------------------------------------------------------ resume after SIGKILL
_CHILD = """
import sys
from ptrl.rl.pebble import pebble_preset, run_pebble
run_pebble(pebble_preset("tiny", total_steps=400), sys.argv[1])
"""


@pytest.mark.slow
def test_resume_after_sigkill_finishes_like_an_uninterrupted_run(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(run)], env=env, cwd=REPO)
    t0 = time.monotonic()
    while not (run / "stage_02" / "prefs.npz").exists():  # killed after two stages, mid-run
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() - t0 < 240
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (run / "result.json").exists()
    cfg = pebble_preset("tiny", total_steps=400)
    resumed = run_pebble(cfg, run)
    straight = run_pebble(cfg, tmp_path / "straight")
    assert resumed["stages"] == straight["stages"] == 3  # max_feedback 18 = 3 stages of 6
    assert resumed["labels"] == straight["labels"] == 18
    assert resumed["env_steps"] == 400 and resumed["buffer"].size == 400
    a, b = resumed["buffer"], straight["buffer"]
    np.testing.assert_array_equal(a.episode_starts, b.episode_starts)
    for col in ("observations", "actions", "env_rewards", "qpos"):  # the same transitions, in order
        np.testing.assert_array_equal(getattr(a, col)[:400], getattr(b, col)[:400])
    np.testing.assert_allclose(a.rewards[:400], b.rewards[:400], atol=1e-6)
    la = PreferenceSet.load(run / "labels.npz")
    lb = PreferenceSet.load(tmp_path / "straight" / "labels.npz")
    np.testing.assert_array_equal(la.starts_0, lb.starts_0)
    np.testing.assert_array_equal(la.labels, lb.labels)
    episodes = (run / "episodes.csv").read_text().splitlines()
    assert len(episodes) == 1 + 400 // cfg.episode_steps  # no duplicated rows from the killed part


# ------------------------------------------------------------------ humans through the app
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_app(client, thread, out: dict, timeout: float = 120) -> None:
    """Poll until the PEBBLE loop's labelling app answers; fail if the loop thread died first."""
    import httpx

    t0 = time.monotonic()
    while True:
        assert thread.is_alive(), out.get("error")
        assert time.monotonic() - t0 < timeout
        try:
            if client.get("/api/me").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)



def test_loop_pauses_for_humans_and_resumes_with_their_labels(tmp_path):
    import httpx

    from ptrl.label import add_annotator
    from ptrl.label.db import Database

    db_url = f"sqlite:///{tmp_path / 'labels.db'}"
    _, token = add_annotator(Database(db_url), "alice")
    port = _free_port()
    messages: list[str] = []
    teacher = AppTeacher(db=db_url, project_prefix="flip", port=port, videos=False, poll_s=0.05, timeout_s=120,
                         log=messages.append)
    cfg = pebble_preset("tiny", teacher="human", criterion="backflip")
    out: dict = {}

    def loop() -> None:
        try:
            out["result"] = run_pebble(cfg, tmp_path / "run", teacher=teacher, stop_after_stages=1)
        except BaseException as exc:  # noqa: BLE001  (reported by the assertion below)
            out["error"] = exc

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"}, timeout=10)
    _wait_for_app(client, th, out)  # the loop pauses: the app comes up with the stage's queries
    me = client.get("/api/me").json()
    assert me["project"] == "flip-stage1" and me["progress"]["total"] == cfg.num_queries
    assert "result" not in out  # still waiting for labels
    choices = ["right", "left", "equal", "right", "right", "left"]
    seen = []
    for choice in choices:
        q = client.get("/api/next").json()["query"]
        seen.append((q["index"], q["start_0"], q["start_1"]))
        assert client.post("/api/labels", json={"query_id": q["id"], "choice": choice}).status_code == 200
    th.join(timeout=120)
    assert not th.is_alive() and "error" not in out, out.get("error")
    res = out["result"]
    assert res["stages"] == 1 and res["labels"] == 6
    prefs = PreferenceSet.load(tmp_path / "run" / "labels.npz")
    value = {"right": 1.0, "left": 0.0, "equal": 0.5}
    for (idx, s0, s1), choice in zip(seen, choices):
        assert (prefs.starts_0[idx], prefs.starts_1[idx]) == (s0, s1)
        assert prefs.labels[idx] == value[choice]  # the humans' labels, in query order
        assert prefs.annotators[idx] == "alice"
    assert any("flip-stage1" in m for m in messages) and any(f"127.0.0.1:{port}" in m for m in messages)
    assert any("admin login" in m for m in messages)  # first admin created and its link printed
    assert res["stage_log"][0]["train_accuracy"] is not None  # the model was trained on them
    ds = res["buffer"].to_dataset()
    np.testing.assert_array_equal(res["buffer"].rewards[: len(ds)],
                                  relabel(res["ensemble"].models[0], ds, window=cfg.segment_length))


def test_a_crash_while_labelling_redoes_that_stage_on_resume(tmp_path):
    """The checkpoint written before asking the teacher marks the stage pending; the resumed run
    runs it first (same queries, same labels), then continues exactly as an uninterrupted run."""
    from ptrl.teachers import make_teacher

    class CrashOnSecondBatch:
        spec = "backflip:tie_margin=0.02"

        def __init__(self) -> None:
            self.inner, self.calls = make_teacher("backflip"), 0

        def label(self, dataset, queries, rng=None):
            self.calls += 1
            if self.calls == 2:
                raise KeyboardInterrupt  # e.g. Ctrl-C while the humans label
            return self.inner.label(dataset, queries, rng)

    cfg = pebble_preset("tiny", total_steps=250)
    with pytest.raises(KeyboardInterrupt):
        run_pebble(cfg, tmp_path / "crashed", teacher=CrashOnSecondBatch())
    resumed = run_pebble(cfg, tmp_path / "crashed")
    straight = run_pebble(cfg, tmp_path / "straight")
    assert [s["step"] for s in resumed["stage_log"]] == [s["step"] for s in straight["stage_log"]] == [100, 200]
    np.testing.assert_array_equal(resumed["buffer"].observations[:250], straight["buffer"].observations[:250])
    np.testing.assert_array_equal(resumed["buffer"].rewards[:250], straight["buffer"].rewards[:250])


@pytest.mark.slow
def test_human_app_serves_videos_of_the_buffer_segments(tmp_path):
    """The app the loop starts renders each query's clips from the replay buffer's MuJoCo states."""
    import httpx

    from ptrl.label import add_annotator
    from ptrl.label.db import Database

    db_url = f"sqlite:///{tmp_path / 'labels.db'}"
    _, token = add_annotator(Database(db_url), "bob")
    port = _free_port()
    teacher = AppTeacher(db=db_url, port=port, video_dir=tmp_path / "videos", poll_s=0.05, timeout_s=300,
                         log=lambda _m: None)
    out: dict = {}
    th = threading.Thread(target=lambda: out.update(r=run_pebble(pebble_preset("tiny", teacher="human"), tmp_path / "run",
                                                                   teacher=teacher, stop_after_stages=1)), daemon=True)
    th.start()
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"}, timeout=120)
    _wait_for_app(client, th, out)
    q = client.get("/api/next").json()["query"]
    video = client.get(q["videos"][1])
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
    assert video.content[4:8] == b"ftyp" and len(video.content) > 1000
    while True:  # the loop closes the app once the last label is in, so stop asking after it
        progress = client.post("/api/labels", json={"query_id": q["id"], "choice": "equal"}).json()["progress"]
        if progress["project_done"] >= progress["project_total"]:
            break
        q = client.get("/api/next").json()["query"]
    th.join(timeout=120)
    assert out["r"]["labels"] == 6


def test_cli_runs_a_tiny_preset_and_writes_the_report(tmp_path):
    from typer.testing import CliRunner

    from ptrl.cli import app

    run = tmp_path / "run"
    res = CliRunner().invoke(app, ["pebble", "-o", str(run), "--preset", "tiny", "--teacher", "backflip",
                                   "--total-steps", "200", "--no-video"])
    assert res.exit_code == 0, res.output
    assert "200 steps, 2 stages, 12 labels" in res.output and "deprecated" not in res.output
    report = (run / "report.md").read_text()
    assert "PEBBLE run: hopper, teacher backflip" in report and "## Stages" in report
    (run / "report.md").unlink()
    res = CliRunner().invoke(app, ["report", str(run), "--no-video"])  # the same command as for pipeline runs
    assert res.exit_code == 0, res.output
    assert "## Stages" in (run / "report.md").read_text()
    res = CliRunner().invoke(app, ["pebble", "--run-dir", str(run), "--preset", "tiny", "--sampler", "k-center"])
    assert "--run-dir is deprecated" in res.stderr
    assert res.exit_code != 0 and "sampler" in str(res.exception)

"""The pipeline end to end on a tiny synthetic dataset: every stage runs, a finished run resumes by
skipping everything, a changed config re-runs only the stages it affects, and the report is one page."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ptrl.data import EpisodeDataset, save_npz
from ptrl.pipeline import config_from_dict, run_pipeline

STAGES_PER_CHAIN = {"pt": ("reward", "relabel", "iql", "evaluate"), "mr": ("reward", "relabel", "iql", "evaluate"),
                    "task-reward": ("relabel", "iql", "evaluate")}


def tiny_dataset(path: Path, n: int = 2000) -> Path:
    """n transitions with Hopper's dimensions (11 / 3), episodes of 100 steps, rewards that depend
    on the observation (so teachers and reward models have something to learn)."""
    rng = np.random.default_rng(0)
    ep = 100
    obs = rng.normal(size=(n, 11)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    rew = (obs[:, 0] + 0.5 * act[:, 0] + 0.1 * np.repeat(np.arange(n // ep), ep)).astype(np.float32)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[ep - 1::ep] = True
    ds = EpisodeDataset.from_arrays(obs, act, rew, np.zeros(n, dtype=bool), timeouts=timeouts, source="tiny")
    return save_npz(ds, path)


def tiny_config(data: Path, **changes) -> dict:
    cfg = {
        "name": "tiny", "task": "hopper", "methods": ["mr", "pt", "task-reward"], "seeds": [0],
        "dataset": {"path": str(data)},
        "queries": {"num_queries": 20, "segment_length": 10, "heldout": 8, "seed": 0},
        "teacher": {"spec": "oracle", "seed": 0},
        "reward": {"preset": "cpu",
                   "pt": {"model": {"embed_dim": 16, "n_head": 1, "pref_attn_dim": 16, "max_timestep": 20},
                          "train": {"max_steps": 4, "batch_size": 8, "eval_every": 1, "progress": False}},
                   "mr": {"model": {"hidden": [16, 16]},
                          "train": {"max_steps": 4, "batch_size": 8, "eval_every": 1, "progress": False}}},
        "iql": {"steps": 50, "eval_interval": 50, "eval_episodes": 0,
                "overrides": {"hidden_dims": [32, 32], "batch_size": 32}},
        "evaluate": {"episodes": 1},
        "report": {"segments": 1, "video": True},
    }
    for key, value in changes.items():
        node = cfg
        *head, last = key.split(".")
        for h in head:
            node = node[h]
        node[last] = value
    return cfg


def run(cfg: dict, run_dir: Path):
    return run_pipeline(config_from_dict(cfg), run_dir, log=lambda m: None)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    data = tiny_dataset(root / "tiny.npz")
    run_dir = root / "run"
    result = run(tiny_config(data), run_dir)
    return data, run_dir, result


def test_every_stage_runs_and_writes_done_markers(finished):
    data, run_dir, result = finished
    expected = ["dataset", "queries", "teacher"] + [f"{s}/{m}/seed0" for m in ("mr", "pt", "task-reward")
                                                     for s in STAGES_PER_CHAIN[m]]
    assert sorted(result.ran) == sorted(expected)
    assert result.skipped == []
    for stage in expected:
        done = json.loads((run_dir / stage / "done.json").read_text())
        assert done["stage"] == stage and len(done["key"]) == 64
    assert np.load(run_dir / "relabel/pt/seed0/rewards.npy").shape == (2000,)
    assert (run_dir / "iql/pt/seed0/agent.safetensors").exists()


def test_run_records_config_versions_and_fingerprints(finished):
    data, run_dir, result = finished
    manifest = json.loads((run_dir / "run.json").read_text())
    assert manifest["seeds"] == [0]
    assert manifest["config"]["queries"]["segment_length"] == 10
    for pkg in ("ptrl", "torch", "numpy", "gymnasium", "mujoco"):
        assert manifest["versions"][pkg], pkg
    from ptrl.data import load_dataset

    assert manifest["fingerprints"]["dataset"] == load_dataset(data).fingerprint


def test_results_table_has_every_method(finished):
    data, run_dir, result = finished
    md = (run_dir / "results.md").read_text()
    header = md.splitlines()[2]
    assert header == "| task | IQL with task reward | MR | PT |"
    csv_lines = (run_dir / "results.csv").read_text().splitlines()
    assert csv_lines[0] == "task,method,n,normalized_score_mean,normalized_score_std,values"
    assert [ln.split(",")[1] for ln in csv_lines[1:]] == ["task-reward", "mr", "pt"]
    rec = {r["method"]: r for r in result.results}
    assert all(np.isfinite(rec[m]["normalized_score"]) for m in rec)
    assert rec["task-reward"]["heldout_accuracy"] is None
    from ptrl.training.loss import preference_metrics

    with np.load(run_dir / "reward" / "pt" / "seed0" / "heldout_scores.npz") as z:  # the table's number, recomputed
        m = preference_metrics(z["score_0"], z["score_1"], z["labels"])
    assert m["n_nontie"] > 0 and rec["pt"]["heldout_accuracy"] == pytest.approx(m["accuracy"])


def test_finished_run_skips_every_stage(finished):
    data, run_dir, _ = finished
    stamps = {p: p.stat().st_mtime_ns for p in run_dir.glob("**/done.json")}
    again = run(tiny_config(data), run_dir)
    assert again.ran == []
    assert len(again.skipped) == len(stamps)
    assert {p: p.stat().st_mtime_ns for p in run_dir.glob("**/done.json")} == stamps


def test_changed_config_reruns_only_affected_stages(tmp_path):
    data = tiny_dataset(tmp_path / "tiny.npz")
    cfg = tiny_config(data, methods=["mr"])
    run(cfg, tmp_path / "run")
    # IQL length: only IQL and evaluation run again
    more = run(tiny_config(data, methods=["mr"], **{"iql.steps": 60}), tmp_path / "run")
    assert sorted(more.ran) == ["evaluate/mr/seed0", "iql/mr/seed0"]
    # a different teacher seed: labels, and everything downstream of them
    teach = run(tiny_config(data, methods=["mr"], **{"iql.steps": 60, "teacher.spec": "oracle:ties=equal"}),
                tmp_path / "run")
    assert sorted(teach.ran) == ["evaluate/mr/seed0", "iql/mr/seed0", "relabel/mr/seed0", "reward/mr/seed0",
                                 "teacher"]
    # a lost done marker (a stage killed before it finished): only that stage runs again
    (tmp_path / "run/relabel/mr/seed0/done.json").unlink()
    redo = run(tiny_config(data, methods=["mr"], **{"iql.steps": 60, "teacher.spec": "oracle:ties=equal"}),
               tmp_path / "run")
    assert redo.ran == ["relabel/mr/seed0"]
    # an IQL stage interrupted after its last checkpoint continues from it instead of starting over
    (tmp_path / "run/iql/mr/seed0/done.json").unlink()
    lines: list[str] = []
    cont = run_pipeline(config_from_dict(tiny_config(data, methods=["mr"], **{"iql.steps": 60,
                                                                              "teacher.spec": "oracle:ties=equal"})),
                        tmp_path / "run", log=lines.append)
    assert cont.ran == ["iql/mr/seed0"] and "[iql/mr/seed0] resuming" in lines
    assert json.loads((tmp_path / "run/iql/mr/seed0/done.json").read_text())["info"]["resumed_from"] == 60


def test_report_is_one_page_with_table_and_images(finished):
    from ptrl.analysis.report import write_report

    data, run_dir, _ = finished
    path = write_report(run_dir)
    page = path.read_text()
    assert path == run_dir / "report.html"
    assert "<table class='results'>" in page and "<th>PT</th>" in page and "<th>MR</th>" in page
    assert page.count("src='data:image/png;base64,") >= 4  # accuracy, agreement, ≥ 2 Figure-3 panels
    assert "stores no MuJoCo state (qpos/qvel)" in page  # the synthetic data cannot be rendered
    assert "Rewards IQL trained on" in page and "<th>mean length</th>" in page
    assert "<th>episode-length check</th>" in page  # every evaluated run is checked against the task-reward one
    assert "<section id='rounds'>" not in page  # one uniform draw: no query rounds to show
    for row in ("IQL with task reward</b>: IQL for", "PT</b>: IQL for", "MR</b>: IQL for"):  # each row explained
        assert row in page
    assert "<script" not in page and "http://" not in page and "https://" not in page  # self-contained


@pytest.mark.slow
def test_parallel_workers_give_the_serial_results(tmp_path):
    """Chains in worker processes write the same stages and numbers as the serial run (same seeds)."""
    data = tiny_dataset(tmp_path / "tiny.npz")
    serial = run(tiny_config(data, methods=["mr", "task-reward"], torch_threads=1), tmp_path / "serial")
    parallel = run(tiny_config(data, methods=["mr", "task-reward"], torch_threads=1, workers=2), tmp_path / "par")
    assert sorted(parallel.ran) == sorted(serial.ran)
    for stage in ("relabel/mr/seed0", "relabel/task-reward/seed0"):
        np.testing.assert_array_equal(np.load(tmp_path / "serial" / stage / "rewards.npy"),
                                      np.load(tmp_path / "par" / stage / "rewards.npy"))
    assert [r["return"] for r in parallel.results] == [r["return"] for r in serial.results]
    assert run(tiny_config(data, methods=["mr", "task-reward"], torch_threads=1, workers=2),
               tmp_path / "par").ran == []


def test_given_preference_file_replaces_sampling_and_teacher(tmp_path):
    """teacher.preferences (e.g. labels exported from the labelling app): its queries are used, a seeded
    part of them is held out, and nothing is sampled or labelled anew."""
    from ptrl.data import PreferenceSet, load_dataset, sample_queries
    from ptrl.teachers import make_teacher

    data = tiny_dataset(tmp_path / "tiny.npz")
    ds = load_dataset(data)
    prefs = make_teacher("oracle").label(ds, sample_queries(ds, 30, 10, rng=5), np.random.default_rng(0))
    prefs.save(tmp_path / "human.npz")
    cfg = tiny_config(data, methods=["mr"], **{"teacher.preferences": str(tmp_path / "human.npz"),
                                               "queries.heldout": 5})
    result = run(cfg, tmp_path / "run")
    assert "evaluate/mr/seed0" in result.ran
    train = PreferenceSet.load(tmp_path / "run/teacher/train.npz")
    held = PreferenceSet.load(tmp_path / "run/teacher/heldout.npz")
    assert (len(train.labels), len(held.labels)) == (25, 5)
    pairs = set(zip(prefs.starts_0.tolist(), prefs.starts_1.tolist(), prefs.labels.tolist()))
    got = set(zip(np.concatenate([train.starts_0, held.starts_0]).tolist(),
                  np.concatenate([train.starts_1, held.starts_1]).tolist(),
                  np.concatenate([train.labels, held.labels]).tolist()))
    assert got == pairs
    done = json.loads((tmp_path / "run/teacher/done.json").read_text())
    assert done["info"]["teacher"] == prefs.teacher


def test_batched_iql_gives_the_per_chain_results(tmp_path):
    """The chains' agents trained as one K-agent update: same stages, same keys, the same scores
    to float tolerance as one `train_iql` per chain; `computed_with` names the stages trained together."""
    data = tiny_dataset(tmp_path / "tiny.npz")
    kw = dict(methods=["mr", "task-reward"], seeds=[0, 1], torch_threads=1)
    alone = run(tiny_config(data, **kw, **{"iql.batched": False}), tmp_path / "alone")
    together = run(tiny_config(data, **kw), tmp_path / "together")
    assert sorted(together.ran) == sorted(alone.ran)
    for stage in ("iql/mr/seed0", "iql/task-reward/seed1", "evaluate/mr/seed1"):
        a, b = (json.loads((tmp_path / d / stage / "done.json").read_text()) for d in ("alone", "together"))
        assert a["key"] == b["key"]
    done = json.loads((tmp_path / "together/iql/mr/seed1/done.json").read_text())
    assert sorted(done["computed_with"]) == ["iql/mr/seed0", "iql/mr/seed1", "iql/task-reward/seed0",
                                             "iql/task-reward/seed1"]
    for a, b in zip(alone.results, together.results):
        assert (a["method"], a["seed"]) == (b["method"], b["seed"])
        assert b["return"] == pytest.approx(a["return"], rel=1e-3)
    # the same folders finish either way: the per-chain trainer skips what the batched one did
    assert run(tiny_config(data, **kw, **{"iql.batched": False}), tmp_path / "together").ran == []


def test_batched_iql_reruns_only_the_stage_that_lost_its_marker(tmp_path):
    data = tiny_dataset(tmp_path / "tiny.npz")
    cfg = tiny_config(data, methods=["mr", "task-reward"], torch_threads=1)
    run(cfg, tmp_path / "run")
    (tmp_path / "run/iql/task-reward/seed0/done.json").unlink()
    lines: list[str] = []
    again = run_pipeline(config_from_dict(cfg), tmp_path / "run", log=lines.append)
    assert again.ran == ["iql/task-reward/seed0"] and "[iql/task-reward/seed0] resuming" in lines
    info = json.loads((tmp_path / "run/iql/task-reward/seed0/done.json").read_text())
    assert info["info"]["resumed_from"] == 50 and "computed_with" not in info

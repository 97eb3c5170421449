"""People judge trained agents (Figure 4): comparisons built from a pipeline run, answered by a
scripted judge and through the labelling app, win rates with intervals."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from ptrl.analysis.human_eval import build_comparisons, wilson, win_rates
from ptrl.data.preferences import PreferenceSet
from ptrl.errors import ConfigError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipeline"))
from test_pipeline_run import tiny_config, tiny_dataset  # noqa: E402


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    from ptrl.pipeline import run_pipeline
    from ptrl.pipeline.config import config_from_dict

    root = tmp_path_factory.mktemp("humans")
    data = tiny_dataset(root / "tiny.npz")
    cfg = config_from_dict(tiny_config(data, methods=["mr", "task-reward"], seeds=[0, 1], torch_threads=1))
    run_pipeline(cfg, root / "run", log=lambda m: None)
    return root / "run"


def test_wilson_interval_known_values():
    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert all(np.isnan(wilson(0, 0)))


def test_comparisons_pair_every_seed_and_rollout_anonymously(trained_run):
    comps = build_comparisons(trained_run, ["mr", "task-reward"], rollouts=3, horizon=30, seed=0)
    assert len(comps.sides) == 2 * 3 and len(comps.rollouts) == 2 * 2 * 3  # 1 pair × 2 seeds × 3 rollouts
    assert comps.dataset.has_state and len(comps.dataset) == 12 * 30
    assert {tuple(sorted(s)) for s in comps.sides} == {("mr", "task-reward")}
    lefts = [s[0] for s in comps.sides]
    assert 0 < lefts.count("mr") < len(lefts)  # the side is random, so it tells nothing
    by_start = {30 * i: r for i, r in enumerate(comps.rollouts)}
    for (left, right), s0, s1 in zip(comps.sides, comps.queries.starts_0, comps.queries.starts_1):
        a, b = by_start[int(s0)], by_start[int(s1)]
        assert (a["method"], b["method"]) == (left, right) and (a["seed"], a["rollout"]) == (b["seed"], b["rollout"])
    again = build_comparisons(trained_run, ["mr", "task-reward"], rollouts=3, horizon=30, seed=0)
    comps.save(trained_run / "human-eval")
    reloaded = build_comparisons(trained_run, ["mr", "task-reward"], rollouts=3, horizon=30, seed=0)
    np.testing.assert_array_equal(reloaded.queries.starts_0, comps.queries.starts_0)
    np.testing.assert_allclose(again.dataset.qpos, comps.dataset.qpos)  # rollouts repeat exactly
    with pytest.raises(ConfigError, match="two methods"):
        build_comparisons(trained_run, ["pt", "mr"], rollouts=1, horizon=10)


def test_win_rates_count_wins_ties_and_skips(trained_run):
    comps = build_comparisons(trained_run, ["mr", "task-reward"], rollouts=3, horizon=30, seed=0)
    # label: mr always wins, except one equal and one skip
    y = np.array([0.0 if left == "mr" else 1.0 for left, _ in comps.sides])
    y[0], y[1] = 0.5, -1.0
    labels = PreferenceSet(comps.queries.starts_0, comps.queries.starts_1, 30, y, teacher="test")
    (row,) = win_rates(comps, labels)
    assert (row["method_a"], row["method_b"]) == ("mr", "task-reward")
    assert (row["a_wins"], row["b_wins"], row["equal"], row["skipped"], row["judged"]) == (4, 0, 1, 1, 5)
    assert row["a_win_rate"] == pytest.approx(4.5 / 5) and row["ci95_low"] < 0.9 < row["ci95_high"]


def test_scripted_judge_through_the_cli_and_people_through_the_app(trained_run, tmp_path):
    from ptrl.cli import app
    from ptrl.label import store
    from ptrl.label.app import AppConfig, create_app
    from ptrl.label.db import Database

    res = CliRunner().invoke(app, ["evaluate-humans", str(trained_run), "--methods", "mr,task-reward",
                                   "--rollouts", "2", "--horizon", "30", "--judge", "hopper-human"])
    assert res.exit_code == 0, res.output
    assert "mr vs task-reward" in res.output and (trained_run / "human-eval/results.png").exists()
    assert (trained_run / "human-eval/results.csv").read_text().startswith("judge,method_a")
    # people: the same comparisons as a labelling project, answered over the API, collected by the CLI
    comps = build_comparisons(trained_run, ["mr", "task-reward"], rollouts=2, horizon=30)
    db_url = f"sqlite:///{tmp_path / 'labels.db'}"
    db = Database(db_url)
    project = store.open_project(db, name=f"agents-{trained_run.name}", task="hopper",
                                 starts_0=comps.queries.starts_0, starts_1=comps.queries.starts_1, segment_length=30,
                                 dataset_fingerprint=comps.dataset.fingerprint, instructions="which agent is better?")
    _, token = store.add_annotator(db, "ann")
    with TestClient(create_app(db, project, None, config=AppConfig(autosave_s=0))) as c:
        h = {"Authorization": f"Bearer {token}"}
        while (q := c.get("/api/next", headers=h).json()["query"]) is not None:
            left = comps.sides[q["index"]][0]
            c.post("/api/labels", json={"query_id": q["id"], "choice": "left" if left == "mr" else "right"}, headers=h)
    res = CliRunner().invoke(app, ["evaluate-humans", str(trained_run), "--methods", "mr,task-reward",
                                   "--rollouts", "2", "--horizon", "30", "--collect", "--db", db_url])
    assert res.exit_code == 0, res.output
    assert "mr wins 100 %" in res.output
    assert (trained_run / "human-eval/results.csv").read_text().splitlines()[1].startswith("human,mr,task-reward,4,0")


def test_the_report_shows_the_judgements(trained_run):
    from ptrl.analysis.report import write_report

    res = CliRunner().invoke(__import__("ptrl.cli", fromlist=["app"]).app,
                             ["evaluate-humans", str(trained_run), "--methods", "mr,task-reward", "--rollouts", "2",
                              "--horizon", "30", "--judge", "hopper-human"])
    assert res.exit_code == 0, res.output
    page = write_report(trained_run, video=False).read_text()
    assert "People judge the agents (Figure 4)" in page and "<td>hopper-human</td>" in page

"""Query rounds in the offline pipeline (`ptrl.pipeline.rounds`) on a tiny synthetic dataset: each
round adds the configured number of labels, a run killed mid-round resumes to the files of an
uninterrupted run, the default (one uniform round) keeps every stage key of the code before rounds
existed, the config refuses what cannot work, and people label round by round through the app's DB."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from test_pipeline_run import tiny_dataset as run_tiny_dataset  # noqa: I001  (tests/pipeline is on sys.path)

from ptrl.data import PreferenceSet
from ptrl.errors import ConfigError
from ptrl.pipeline import config_from_dict, run_pipeline
from ptrl.pipeline import rounds as rounds_module

#: The stage keys of `config(data)` (one uniform round, methods pt and mr, seed 0) computed by the
#: pipeline as committed before query rounds were added: the defaults must reproduce them.
KEYS_BEFORE_ROUNDS = {  # "dataset" is left out: its key holds the file's path and mtime
    "evaluate/mr/seed0": "6df1f3f1ef9bf717cb8badb18e0eceb1a86e49cf38e19b5ea4b004cf8e7288f5",
    "evaluate/pt/seed0": "9360d3d975a4a969b8336f387d2d3e4d75d0e816a2625eb744f1fa5e84425f02",
    "iql/mr/seed0": "2468edd8a827bb6463076fa7604c86af2c12b12ce7f9cde01eaeb26156a89a16",
    "iql/pt/seed0": "5fd449fb722595e7ec639fffa0b3866a263b5b6ae5f556fc50559e7ae66ca77b",
    "queries": "2b38e6554557e0c44dad199c7fcf135285ec7fe23300cfc330727de5e8669653",
    "relabel/mr/seed0": "f7feff8e7f6167a81ca48db25fb1c43e1f1d7bab63383b5c69e717afe918e14d",
    "relabel/pt/seed0": "34333dfec3ce889bb9d9cce4843314e0646ffbcdc699f5822e6db00413d667c0",
    "reward/mr/seed0": "c6ac50bd9b203c5322807759cd0f7e9dfcaa1b100dce2601e99515d95db4e461",
    "reward/pt/seed0": "19461fdba2284f1929bc2739faf361bc023d3c06c50bdc86ade34099cb882a04",
    "teacher": "64be3f94a57deecd7b021a344ac484d4b48e4f81d7a5841e94c380d26d523fc3",
}


def tiny_dataset(path: Path) -> Path:
    """1,600 rows of test_pipeline_run's tiny dataset (16 episodes), the size the recorded keys above were made with."""
    return run_tiny_dataset(path, n=1600)


def config(data: Path, **queries) -> dict:
    train = {"max_steps": 4, "batch_size": 8, "eval_every": 1, "progress": False}
    return {
        "name": "tiny", "task": "hopper", "methods": ["pt", "mr"], "seeds": [0],
        "dataset": {"path": str(data)},
        "queries": {"num_queries": 20, "segment_length": 10, "heldout": 8, "seed": 0, **queries},
        "teacher": {"spec": "oracle", "seed": 0},
        "reward": {"preset": "cpu",
                   "pt": {"model": {"embed_dim": 16, "n_head": 1, "pref_attn_dim": 16, "max_timestep": 20},
                          "train": train},
                   "mr": {"model": {"hidden": [16, 16]}, "train": train}},
        "iql": {"steps": 10, "eval_interval": 10, "eval_episodes": 0,
                "overrides": {"hidden_dims": [16, 16], "batch_size": 16}},
        "evaluate": {"episodes": 1},
        "report": {"segments": 1, "video": False},
    }


def run(cfg: dict, run_dir: Path):
    return run_pipeline(config_from_dict(cfg).validate(), run_dir, log=lambda m: None)


def keys(run_dir: Path) -> dict[str, str]:
    return {p.parent.relative_to(run_dir).as_posix(): json.loads(p.read_text())["key"]
            for p in run_dir.glob("**/done.json")}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return tiny_dataset(tmp_path_factory.mktemp("rounds") / "tiny.npz")


ROUNDS = {"rounds": 3, "per_round": 4, "sampler": "entropy", "pool": 20, "members": 2}


def test_each_round_adds_its_labels(data, tmp_path):
    result = run(config(data, **ROUNDS), tmp_path / "run")
    assert not result.failures
    labelled = [json.loads((tmp_path / f"run/rounds/{r}/teacher/done.json").read_text())["info"]["labelled"]
                for r in (1, 2, 3)]
    assert labelled == [12, 16, 20]  # round 1 takes num_queries − 2 · per_round
    for r in (2, 3):
        info = json.loads((tmp_path / f"run/rounds/{r}/queries/done.json").read_text())["info"]
        assert info["queries"] == 4 and info["pool"] == 20 and info["sampler"] == "entropy"
        assert info["score_mean_selected"] >= info["score_mean_pool"]
    final = PreferenceSet.load(tmp_path / "run/teacher/train.npz")
    assert len(final) == 20
    r3 = PreferenceSet.load(tmp_path / "run/rounds/3/teacher/train.npz")
    assert np.array_equal(final.starts_0, r3.starts_0) and np.array_equal(final.labels, r3.labels)
    r1 = PreferenceSet.load(tmp_path / "run/rounds/1/teacher/train.npz")
    assert np.array_equal(final.starts_0[:12], r1.starts_0)  # later rounds append
    # round models exist for rounds 1 and 2 (two members each); round 3's are the chains' models
    assert sorted(p.parent.relative_to(tmp_path / "run").as_posix()
                  for p in (tmp_path / "run/rounds").glob("*/reward/*/*/done.json")) == [
        f"rounds/{r}/reward/pt/seed{s}" for r in (1, 2) for s in (0, 1)]
    teacher = json.loads((tmp_path / "run/teacher/done.json").read_text())["info"]
    assert [h["labelled"] for h in teacher["rounds"]] == [12, 16, 20]
    assert sum(teacher["train"].values()) == 20
    assert (tmp_path / "run/reward/mr/seed0/done.json").exists()

    from ptrl.analysis.report import write_report

    page = write_report(tmp_path / "run", video=False).read_text()
    section = page[page.index("<section id='rounds'>"):]
    section = section[:section.index("</section>")]
    assert "held-out accuracy after each round" in section and "data:image/png;base64," in section
    cells = re.findall(r"<tr><td>(\d)</td><td>(\d+)</td>", section)
    assert cells == [("1", "12"), ("2", "16"), ("3", "20")]
    round2 = json.loads((tmp_path / "run/rounds/2/teacher/done.json").read_text())["info"]["this_round"]
    assert f"<td>{round2['first']} / {round2['second']} / {round2['equal']}</td>" in section
    final = json.loads((tmp_path / "run/reward/pt/seed0/done.json").read_text())["info"]["heldout_accuracy"]
    assert f"<td>{final:.3f}</td></tr></table>" in section  # round 3's accuracy: the chain's model on every label


def test_killed_mid_round_resumes_to_the_same_files(data, tmp_path, monkeypatch):
    cfg = config(data, **{**ROUNDS, "sampler": "importance"})
    whole = run(cfg, tmp_path / "whole")
    assert not whole.failures

    calls = {"n": 0}
    real = rounds_module.select_pairs

    def dies_in_round_3(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("killed while choosing round 3's queries")
        return real(*args, **kwargs)

    monkeypatch.setattr(rounds_module, "select_pairs", dies_in_round_3)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, tmp_path / "killed")
    assert (tmp_path / "killed/rounds/2/teacher/done.json").exists()
    assert not (tmp_path / "killed/rounds/3/queries/done.json").exists()
    monkeypatch.setattr(rounds_module, "select_pairs", real)

    resumed = run(cfg, tmp_path / "killed")
    assert {"rounds/1/teacher", "rounds/2/queries", "rounds/2/teacher"} <= set(resumed.skipped)
    assert "rounds/3/queries" in resumed.ran
    assert keys(tmp_path / "killed").keys() == keys(tmp_path / "whole").keys()
    for stage in ("rounds/3/queries", "teacher", "reward/pt/seed0", "relabel/pt/seed0"):
        assert keys(tmp_path / "killed")[stage] == keys(tmp_path / "whole")[stage], stage
    for f in ("teacher/train.npz", "teacher/heldout.npz", "rounds/3/queries/train.npz"):
        a, b = np.load(tmp_path / "whole" / f), np.load(tmp_path / "killed" / f)
        for k in ("starts_0", "starts_1", *(("labels",) if "teacher" in f else ())):
            assert np.array_equal(a[k], b[k]), (f, k)
    assert np.array_equal(np.load(tmp_path / "whole/relabel/pt/seed0/rewards.npy"),
                          np.load(tmp_path / "killed/relabel/pt/seed0/rewards.npy"))


def test_a_growing_schedule_sizes_each_round_and_its_pool(data, tmp_path):
    """per_round = [2, 6]: rounds of 12, 2 and 6 labels; each round's default pool is 10 × its size."""
    cfg = config(data, rounds=3, per_round=[2, 6], sampler="entropy", members=1)
    assert config_from_dict(cfg).validate().queries.round_sizes() == [12, 2, 6]
    result = run(cfg, tmp_path / "run")
    assert not result.failures
    labelled = [json.loads((tmp_path / f"run/rounds/{r}/teacher/done.json").read_text())["info"]["labelled"]
                for r in (1, 2, 3)]
    assert labelled == [12, 14, 20]
    pools = [json.loads((tmp_path / f"run/rounds/{r}/queries/done.json").read_text())["info"]["pool"] for r in (2, 3)]
    assert pools == [20, 60]


@pytest.mark.parametrize("per_round, expected", [([4], "2 sizes (rounds = 3)"), ([4, 0], "sizes >= 1"),
                                                  ("many", "int or list[int]")])
def test_a_bad_schedule_names_the_key(data, per_round, expected):
    with pytest.raises(ConfigError) as err:
        config_from_dict(config(data, rounds=3, per_round=per_round)).validate()
    assert err.value.field == "queries.per_round"
    assert expected in str(err.value)


def test_defaults_keep_the_stage_keys_of_before(data, tmp_path):
    result = run(config(data), tmp_path / "run")
    assert not list((tmp_path / "run").glob("rounds"))
    got = keys(tmp_path / "run")
    assert set(got) == {"dataset", *KEYS_BEFORE_ROUNDS}
    for stage, key in KEYS_BEFORE_ROUNDS.items():
        assert got[stage] == key, stage
    explicit = run(config(data, sampler="uniform", rounds=1, per_round=0, pool=0), tmp_path / "explicit")
    assert keys(tmp_path / "explicit") == {k: v for k, v in got.items() if k != "dataset"} | {
        "dataset": keys(tmp_path / "explicit")["dataset"]}
    assert result.ran and sorted(explicit.ran) == sorted(result.ran)


@pytest.mark.parametrize("queries, methods, field", [
    ({"sampler": "entropy"}, ["pt"], "queries.rounds"),  # a sampler needs rounds ≥ 2
    ({"rounds": 2, "sampler": "importance"}, ["mr", "nmr"], "queries.selector"),  # MR/NMR have no weights
    ({"rounds": 2, "sampler": "importance", "selector": "mr"}, ["pt", "mr"], "queries.selector"),
    ({"rounds": 2, "sampler": "disagreement"}, ["pt"], "queries.members"),  # one seed: no ensemble
    ({"rounds": 5, "per_round": 5}, ["pt"], "queries.per_round"),  # 4 × 5 leaves round 1 nothing
    ({"rounds": 3, "per_round": [10, 10]}, ["pt"], "queries.per_round"),  # likewise as a schedule
    ({"rounds": 2, "per_round": 5, "pool": 3}, ["pt"], "queries.pool"),
    ({"rounds": 2, "sampler": "best"}, ["pt"], "queries.sampler"),
    ({"rounds": 2}, ["task-reward"], "methods"),
])
def test_config_refuses_rounds_that_cannot_work(data, queries, methods, field):
    cfg = config(data, **queries)
    cfg["methods"] = methods
    with pytest.raises(ConfigError) as err:
        config_from_dict(cfg).validate()
    assert err.value.field == field


def test_people_label_round_by_round_in_the_app(data, tmp_path):
    """teacher.spec = "app" without waiting (timeout 0): each run stops at the first unlabelled round
    with LabelTimeout; once people have labelled it in the app's DB, the next run goes on."""
    from ptrl.label import store
    from ptrl.label.db import Database
    from ptrl.label.teacher import LabelTimeout

    cfg = config(data, rounds=2, per_round=5, sampler="entropy", pool=10)
    cfg["methods"] = ["pt"]
    cfg["teacher"] = {"spec": "app", "seed": 0, "app": {"serve": False, "timeout_s": 0, "poll_s": 0.01,
                                                         "videos": False}}
    run_dir = tmp_path / "run"
    db = Database(f"sqlite:///{(run_dir / 'labels.db').resolve()}")
    person = None

    def label_project(name: str) -> int:
        nonlocal person
        if person is None:
            person = store.add_annotator(db, "person")[0]
        project = store.get_project(db, name)
        queue = store.next_queries(db, project.id, person.id, depth=project.num_queries)
        for qid, idx, *_ in queue:
            store.write_label(db, project.id, person.id, qid, "left" if idx % 2 else "right")
        return len(queue)

    with pytest.raises(LabelTimeout):
        run(cfg, run_dir)
    assert [p.name for p in store.list_projects(db)] == ["tiny-round1"]
    assert label_project("tiny-round1") == 15
    with pytest.raises(LabelTimeout):  # round 1's held-out queries are their own project
        run(cfg, run_dir)
    assert label_project("tiny-round1-heldout") == 8
    with pytest.raises(LabelTimeout):  # round 1 labelled: its models train, round 2 waits for people
        run(cfg, run_dir)
    assert (run_dir / "rounds/1/reward/pt/seed0/done.json").exists()
    assert "tiny-round2" in [p.name for p in store.list_projects(db)]
    assert label_project("tiny-round2") == 5
    result = run(cfg, run_dir)
    assert not result.failures
    final = PreferenceSet.load(run_dir / "teacher/train.npz")
    assert len(final) == 20 and final.teacher == "human"
    assert np.array_equal(final.labels[15:], [1.0 if i % 2 == 0 else 0.0 for i in range(5)])

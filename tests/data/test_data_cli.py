"""The data-stage CLI on tiny data and once on a real dataset (via typer's CliRunner)."""
from __future__ import annotations

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from ptrl.cli.data import register
from ptrl.data import PreferenceSet, QuerySet, load_npz, save_npz
from ptrl.errors import DataError, PtrlError

runner = CliRunner()


@pytest.fixture(scope="module")
def app():
    a = typer.Typer()
    register(a)
    return a


@pytest.fixture
def tiny_npz(tmp_path, tiny_factory):
    ds = tiny_factory(lengths=(30, 25, 40, 35))
    save_npz(ds, tmp_path / "tiny.npz")
    return tmp_path / "tiny.npz", ds


def _ok(app, args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, (res.output, res.exception)
    return res.output


@pytest.mark.parametrize("group", [["data"], ["data", "info"], ["data", "convert"], ["queries", "sample"],
                                   ["label", "scripted"], ["prefs", "info"], ["prefs", "convert"]])
def test_every_command_has_help(app, group):
    out = _ok(app, [*group, "--help"])
    assert "Usage" in out and len(out) > 200


def test_pipeline_on_tiny_data(app, tiny_npz, tmp_path):
    path, ds = tiny_npz
    out = _ok(app, ["data", "info", path])
    assert "transitions: 130" in out and "episodes: 4" in out and ds.fingerprint in out
    out = _ok(app, ["queries", "sample", "-d", path, "--num-queries", 20, "--segment-length", 10, "--seed", 3,
                    "-o", tmp_path / "q.npz"])
    assert "20 queries, H=10" in out and "deprecated" not in out
    q = QuerySet.load(tmp_path / "q.npz", dataset=ds)
    assert q.metadata["seed"] == 3
    out = _ok(app, ["label", "scripted", tmp_path / "q.npz", "--dataset", path, "--teacher", "equal:eps=0.05", "--out",
                    tmp_path / "p.npz"])
    assert "20 labels by bpref:eps_equal=0.05" in out
    p = PreferenceSet.load(tmp_path / "p.npz", dataset=ds)
    assert p.teacher == "bpref:eps_equal=0.05" and len(p) == 20
    out = _ok(app, ["prefs", "info", tmp_path / "p.npz", "--dataset", path])
    assert "dataset_check: ok" in out and "teacher: bpref:eps_equal=0.05" in out
    _ok(app, ["prefs", "convert", tmp_path / "p.npz", tmp_path / "pt", "--from", "ptrl", "--to", "official-pt"])
    _ok(app, ["prefs", "convert", tmp_path / "pt", tmp_path / "back.npz", "--from", "official-pt", "--to", "ptrl",
              "--segment-length", 10, "-d", path])
    back = PreferenceSet.load(tmp_path / "back.npz", dataset=ds)
    np.testing.assert_array_equal(back.labels, p.labels)
    _ok(app, ["prefs", "convert", tmp_path / "back.npz", tmp_path / "f.npz", "--from", "ptrl", "--to", "ipl",
              "--dataset", path])
    _ok(app, ["prefs", "convert", tmp_path / "f.npz", tmp_path / "uni", "--from", "ipl", "--to", "uni-rlhf",
              "--dataset", path])
    _ok(app, ["data", "convert", path, tmp_path / "copy.npz"])
    assert load_npz(tmp_path / "copy.npz").fingerprint == ds.fingerprint


def test_old_spellings_still_work_with_a_deprecation_note(app, tiny_npz, tmp_path):
    path, ds = tiny_npz
    res = CliRunner().invoke(app, ["queries", "sample", str(path), "--num", "7", "--length", "10",
                                                   "--out", str(tmp_path / "q.npz")])
    assert res.exit_code == 0, res.output
    assert "7 queries, H=10" in res.stdout
    for old, new in (("a positional DATASET", "--dataset/-d"), ("--num", "--num-queries"),
                     ("--length", "--segment-length")):
        assert f"note: {old} is deprecated and will be removed in the next release; use {new}" in res.stderr
    res = CliRunner().invoke(app, ["label", "scripted", str(path), str(tmp_path / "q.npz"),
                                                   "--out", str(tmp_path / "p.npz")])
    assert res.exit_code == 0 and "a positional DATASET is deprecated" in res.stderr
    assert len(PreferenceSet.load(tmp_path / "p.npz", dataset=ds)) == 7
    res = runner.invoke(app, ["queries", "sample", "--out", str(tmp_path / "x.npz")])
    assert res.exit_code != 0 and "missing --dataset/-d" in res.output


def test_cli_errors_are_ptrl_errors(app, tiny_npz, tmp_path):
    path, _ = tiny_npz
    res = runner.invoke(app, ["queries", "sample", str(path), "--num", "5", "--length", "500", "--out",
                              str(tmp_path / "q.npz")])
    assert isinstance(res.exception, DataError) and "no episode is long enough" in str(res.exception)
    assert not (tmp_path / "q.npz").exists()
    res = runner.invoke(app, ["prefs", "convert", str(path), str(tmp_path / "x"), "--from", "ipl", "--to", "ptrl"])
    assert isinstance(res.exception, PtrlError) and "give the dataset" in str(res.exception)
    res = runner.invoke(app, ["label", "scripted", str(path), str(path), "--out", str(tmp_path / "p.npz")])
    assert isinstance(res.exception, PtrlError) and "wrong file kind" in str(res.exception)


def test_cli_on_real_dataset(app, datasets_dir, tmp_path):
    d = datasets_dir / "hopper-v5-sac-medium-replay.hdf5"
    out = _ok(app, ["data", "info", d])
    assert "transitions: 69927" in out and "episodes: 511" in out
    _ok(app, ["queries", "sample", "-d", d, "--num-queries", 100, "--seed", 0, "-o", tmp_path / "q.npz"])
    out = _ok(app, ["label", "scripted", tmp_path / "q.npz", "-d", d, "--teacher", "oracle", "-o", tmp_path / "p.npz"])
    assert "100 labels by oracle" in out and "equal (y=0.5) 0" in out
    out = _ok(app, ["prefs", "info", tmp_path / "p.npz", "--dataset", d])
    assert "agreement_with_true_return: 1" in out

"""`ptrl relabel`: the CLI writes exactly what `ptrl.relabel.relabel` (+ normalize) computes."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ptrl.checkpoint import save_reward_model
from ptrl.cli import app
from ptrl.data import EpisodeDataset
from ptrl.data.loaders import load_npz
from ptrl.models import PreferenceTransformer, PTConfig
from ptrl.relabel import normalize, relabel
from ptrl.relabel.normalize import DEFAULT_METHOD


@pytest.fixture()
def tiny(tmp_path):
    rng = np.random.default_rng(0)
    n = 60
    terminals = np.zeros(n)
    terminals[[19, 44]] = 1
    ds = EpisodeDataset.from_arrays(observations=rng.normal(size=(n, 4)), actions=rng.uniform(-1, 1, (n, 2)),
                                    rewards=rng.normal(size=n), terminals=terminals)
    from ptrl.data.loaders import save_npz

    save_npz(ds, tmp_path / "d.npz")
    torch.manual_seed(0)
    model = PreferenceTransformer(PTConfig(obs_dim=4, act_dim=2, embed_dim=16, n_head=2, pref_attn_dim=8)).eval()
    save_reward_model(tmp_path / "ckpt", model, extra={"segment_length": 8})
    return ds, model, tmp_path


def test_relabel_cli_npy_and_npz_match_library(tiny):
    ds, model, tmp = tiny
    runner = CliRunner()
    res = runner.invoke(app, ["relabel", str(tmp / "ckpt"), str(tmp / "d.npz"), "--out", str(tmp / "r.npy"),
                              "--no-progress"])
    assert res.exit_code == 0, res.output
    expected = relabel(model, ds, 8)
    np.testing.assert_allclose(np.load(tmp / "r.npy"), expected, atol=1e-6)

    res = runner.invoke(app, ["relabel", str(tmp / "ckpt"), str(tmp / "d.npz"), "--out", str(tmp / "rel.npz"),
                              "--task", "hopper", "--no-progress"])
    assert res.exit_code == 0, res.output
    out = load_npz(tmp / "rel.npz")
    np.testing.assert_allclose(out.rewards, normalize(expected, ds, "locomotion"), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(out.observations, ds.observations)
    assert out.metadata["relabel_window"] == 8 and out.metadata["normalised_for"] == "locomotion"
    assert out.metadata["normalisation"] == DEFAULT_METHOD

    res = runner.invoke(app, ["relabel", str(tmp / "ckpt"), str(tmp / "d.npz"), "--out", str(tmp / "off.npy"),
                              "--task", "hopper", "--normalize", "official", "--no-progress"])
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(np.load(tmp / "off.npy"), normalize(expected, ds, "locomotion", method="official"),
                               rtol=1e-5, atol=1e-5)
    res = runner.invoke(app, ["relabel", str(tmp / "ckpt"), str(tmp / "d.npz"), "--out", str(tmp / "x.npy"),
                              "--task", "hopper", "--normalize", "zscore", "--no-progress"])
    assert res.exit_code != 0 and "field '--normalize': unknown reward normalisation" in str(res.exception or res.output)


def test_relabel_cli_refuses_unknown_output_type(tiny):
    _, _, tmp = tiny
    res = CliRunner().invoke(app, ["relabel", str(tmp / "ckpt"), str(tmp / "d.npz"), "--out", str(tmp / "r.csv")])
    assert res.exit_code != 0
    assert "--out" in str(res.exception) and ".npy" in str(res.exception)
    assert not (tmp / "r.csv").exists()

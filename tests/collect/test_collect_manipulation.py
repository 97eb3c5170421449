"""Scripted robosuite operators and robomimic-layout datasets: success, resume, file layout, reading back."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from ptrl.collect import ManipulationCollectConfig, collect
from ptrl.collect.manipulation import MH_OPERATORS, PROFICIENT, operators_for, record_demo
from ptrl.data import load_dataset
from ptrl.data.robomimic import load_robomimic_hdf5
from ptrl.envs.make import make_env
from ptrl.errors import ConfigError


@pytest.fixture(scope="module")
def lift_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("lift") / "lift-mh.hdf5"
    result = collect(ManipulationCollectConfig(task="lift", kind="mh", demos=4, checkpoint_every=2, progress=False), out)
    return out, result


@pytest.mark.parametrize("task", ["lift", "can"])
def test_the_proficient_operator_succeeds_and_lingers(task):
    env = make_env(task)
    demo = record_demo(env, task, PROFICIENT, seed=0, horizon=500)
    dims = 1 + env.unwrapped.model.nq + env.unwrapped.model.nv
    env.close()
    assert demo is not None
    success = demo["rewards"] > 0
    first = int(np.argmax(success))
    # a person presses "done" a moment after success: 3-12 more steps, every one still a success
    assert 3 <= len(success) - 1 - first <= 12 and success[first:].all()
    assert demo["dones"][-1] == 1 and (demo["dones"][:first] == 0).all()
    assert demo["states"].shape[1] == dims


def test_mh_has_six_operators_in_blocks_of_skill():
    ops = operators_for("mh", 300)
    assert [ops[i].name for i in (0, 50, 100, 150, 200, 299)] == [o.name for o in MH_OPERATORS]
    assert MH_OPERATORS[0].noise < MH_OPERATORS[-1].noise and MH_OPERATORS[0].gain > MH_OPERATORS[-1].gain
    assert operators_for("ph", 3) == [PROFICIENT] * 3
    with pytest.raises(ConfigError, match="kind"):
        operators_for("expert", 3)


def test_file_is_robomimic_layout(lift_file):
    out, result = lift_file
    with h5py.File(out) as f:
        assert sorted(f["data"].keys()) == ["demo_0", "demo_1", "demo_2", "demo_3"]
        g = f["data/demo_0"]
        assert {"obs", "next_obs", "actions", "rewards", "dones", "states"} <= set(g.keys())
        np.testing.assert_array_equal(g["next_obs/robot0_eef_pos"][:-1], g["obs/robot0_eef_pos"][1:])
        assert f["data"].attrs["total"] == result["transitions"]
        assert [m.decode() for m in f["mask/valid"][:]] == ["demo_0"]
        # 4 demos over 6 operators: one each, so the two better operators made demos 0 and 1
        assert [m.decode() for m in f["mask/better_operator_2"][:]] == ["demo_1"]
        assert [m.decode() for m in f["mask/better"][:]] == ["demo_0", "demo_1"]
    assert result["episodes"] == 4 and result["has_state"]


def test_reading_back_rows_states_and_the_official_flattening(lift_file):
    out, _ = lift_file
    ds = load_dataset(out)
    assert ds.observations.shape[1] == 49 and ds.metadata["task"] == "lift" and ds.num_episodes == 4
    with h5py.File(out) as f:
        st = f["data/demo_0/states"][:]
        n0 = len(st)
        np.testing.assert_array_equal(ds.qpos[:n0], st[:, 1:17])
        obj = f["data/demo_1/obs/object"][:]
    np.testing.assert_allclose(ds.observations[n0:n0 + len(obj), :10], obj, rtol=1e-6)
    flat = load_robomimic_hdf5(out, flatten="robomimic-qlearning")
    assert len(flat) == len(ds) - 4  # each demo's last step dropped, as the official reader does
    assert flat.terminals.sum() == ds.terminals.sum() - 4


def test_a_killed_collection_resumes_to_the_same_file(tmp_path, lift_file):
    out, _ = lift_file
    cfg = dict(task="lift", kind="mh", demos=4, checkpoint_every=2, progress=False)
    part = tmp_path / "part.hdf5"
    collect(ManipulationCollectConfig(**{**cfg, "demos": 2}), tmp_path / "two.hdf5", work_dir=tmp_path / "w2")
    # a run asked for 4 demos sees the 2-demo work folder's config differ: refused, nothing overwritten
    with pytest.raises(ConfigError, match="another collection"):
        collect(ManipulationCollectConfig(**cfg), part, work_dir=tmp_path / "w2")
    # interrupt after the first checkpoint (2 demos), then rerun the same command
    import ptrl.collect.manipulation as m

    calls = {"n": 0}
    real = m.record_demo

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    m.record_demo = dying
    try:
        with pytest.raises(KeyboardInterrupt):
            collect(ManipulationCollectConfig(**cfg), part, work_dir=tmp_path / "w4")
    finally:
        m.record_demo = real
    assert not part.exists()
    collect(ManipulationCollectConfig(**cfg), part, work_dir=tmp_path / "w4")
    a, b = load_dataset(out), load_dataset(part)
    assert a.fingerprint == b.fingerprint


def test_bad_requests_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="task"):
        ManipulationCollectConfig(task="hopper")
    with pytest.raises(ConfigError, match="hdf5"):
        collect(ManipulationCollectConfig(task="lift", demos=1, progress=False), tmp_path / "x.npz")

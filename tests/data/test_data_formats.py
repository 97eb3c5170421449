from __future__ import annotations

import pickle

import numpy as np
import pytest

from ptrl.data import SKIP, PreferenceSet, sample_queries
from ptrl.data.formats import (read_ipl, read_official_pt, read_uni_rlhf, write_ipl, write_official_pt,
                               write_uni_rlhf)
from ptrl.errors import DataError


def _official_folder(path, s0, s1, labels, suffix=""):
    """Write a folder exactly as the official preprocess scripts do (pickled int32 arrays, list labels)."""
    path.mkdir(parents=True)
    with open(path / f"indices_num{len(s0)}{suffix}", "wb") as f:
        pickle.dump(np.asarray(s0, np.int32), f)
    with open(path / f"indices_2_num{len(s1)}{suffix}", "wb") as f:
        pickle.dump(np.asarray(s1, np.int32), f)
    with open(path / "label_human", "wb") as f:
        pickle.dump(list(labels), f)
    return path


def _prefs(tiny, skip=False):
    q = sample_queries(tiny, 6, 5, rng=0)
    labels = np.array([0, 1, 0.5, 1, 0, SKIP if skip else 1])
    return PreferenceSet.from_queries(q, labels, "oracle")


# ---------------------------------------------------------------- official PT
def test_official_pt_label_mapping_and_file_roles(tmp_path):
    folder = _official_folder(tmp_path / "hopper-medium-replay-v2", [10, 20, 30, 40], [11, 21, 31, 41], [0, 1, -1])
    p = read_official_pt(folder, 100)
    # indices_num -> first segment, indices_2_num -> second; 0 -> y=0, 1 -> y=1, -1 -> 0.5
    assert p.starts_0.tolist() == [10, 20, 30] and p.starts_1.tolist() == [11, 21, 31]  # first len(labels)
    assert p.labels.tolist() == [0.0, 1.0, 0.5]
    assert p.segment_length == 100 and p.metadata["stored_indices"] == 4 and p.metadata["env"] == folder.name


def test_official_pt_h_from_suffix(tmp_path):
    folder = _official_folder(tmp_path / "Lift_ph", [1, 2], [3, 4], [1, 0], suffix="_q50")
    assert read_official_pt(folder).segment_length == 50
    with pytest.raises(DataError, match=r"indices_num2_q50: field 'segment_length': H differs from the file names"):
        read_official_pt(folder, 100)


def test_official_pt_roundtrip(tmp_path, tiny):
    p = _prefs(tiny)
    write_official_pt(p, tmp_path / "out")
    names = sorted(x.name for x in (tmp_path / "out").iterdir())
    assert names == ["indices_2_num6_q5", "indices_num6_q5", "label_human"]  # the official sorted order
    back = read_official_pt(tmp_path / "out", 5, dataset=tiny)
    np.testing.assert_array_equal(back.starts_0, p.starts_0)
    np.testing.assert_array_equal(back.starts_1, p.starts_1)
    np.testing.assert_array_equal(back.labels, p.labels)
    with open(tmp_path / "out" / "label_human", "rb") as f:
        assert pickle.load(f) == [0, 1, -1, 1, 0, 1]


def test_official_pt_skipped_refused_or_dropped(tmp_path, tiny):
    p = _prefs(tiny, skip=True)
    with pytest.raises(DataError, match=r"field 'labels': this format has no 'skipped' label; found 1 skipped"):
        write_official_pt(p, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    write_official_pt(p, tmp_path / "out", skipped="drop")
    assert len(read_official_pt(tmp_path / "out", 5)) == 5


def test_official_pt_refuses_existing_label_files(tmp_path, tiny):
    p = _prefs(tiny)
    write_official_pt(p, tmp_path / "out")
    with pytest.raises(DataError, match="folder already holds label files"):
        write_official_pt(p, tmp_path / "out")
    write_official_pt(p.subset(slice(0, 3)), tmp_path / "out", overwrite=True)
    assert len(list((tmp_path / "out").iterdir())) == 3
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "README").write_text("x")
    with pytest.raises(DataError, match="must hold only the label files"):
        write_official_pt(p, tmp_path / "other")
    assert sorted(x.name for x in (tmp_path / "other").iterdir()) == ["README"]


def test_official_pt_bad_label_value(tmp_path):
    folder = _official_folder(tmp_path / "e", [1, 2], [3, 4], [0, 2])
    with pytest.raises(DataError, match=r"label_human: field 'labels': label outside the allowed values; found 2 at query 1"):
        read_official_pt(folder, 100)


def test_official_pt_wrong_file_set(tmp_path):
    folder = _official_folder(tmp_path / "e", [1, 2], [3, 4], [0, 1])
    (folder / "notes.txt").write_text("x")
    with pytest.raises(DataError, match=r"e: field 'files': expected exactly three files"):
        read_official_pt(folder, 100)


def test_official_pt_fewer_indices_than_labels(tmp_path):
    folder = _official_folder(tmp_path / "e", [1], [3], [0, 1])
    with pytest.raises(DataError, match=r"indices_num1: field 'starts_0': fewer start indices than labels"):
        read_official_pt(folder, 100)


def test_official_pt_refuses_code_in_pickle(tmp_path):
    folder = _official_folder(tmp_path / "e", [1], [3], [0])

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    (folder / "label_human").write_bytes(pickle.dumps(Evil()))
    with pytest.raises(DataError, match=r"label_human: field 'labels': not a readable label pickle \(refusing to load builtins.print\)"):
        read_official_pt(folder, 100)


def test_official_pt_indices_outside_dataset(tmp_path, tiny):
    folder = _official_folder(tmp_path / "e", [1, 500], [3, 4], [0, 1])
    with pytest.raises(DataError, match=r"e: field 'starts_0': segment start out of range"):
        read_official_pt(folder, 5, dataset=tiny)


# ---------------------------------------------------------------- Uni-RLHF / Clean-Offline-RLHF
def test_uni_rlhf_roundtrip_and_names(tmp_path, tiny):
    p = _prefs(tiny)
    write_uni_rlhf(p, tmp_path / "hopper-medium-replay-v2_human_labels", domain="mujoco", env="hopper-medium-replay-v2",
                  tag="abc123")
    names = sorted(x.name for x in (tmp_path / "hopper-medium-replay-v2_human_labels").iterdir())
    suffix = "domain_mujoco_env_hopper-medium-replay-v2_num_6_len_5_abc123.pkl"
    assert names == [f"human_label_{suffix}", f"indices_1_{suffix}", f"indices_2_{suffix}"]  # their sorted order
    back = read_uni_rlhf(tmp_path / "hopper-medium-replay-v2_human_labels", dataset=tiny)
    np.testing.assert_array_equal(back.labels, p.labels)
    np.testing.assert_array_equal(back.starts_0, p.starts_0)
    np.testing.assert_array_equal(back.starts_1, p.starts_1)
    assert back.segment_length == 5 and back.metadata["env"] == "hopper-medium-replay-v2"


def test_uni_rlhf_fake_labels_soft(tmp_path, tiny):
    p = _prefs(tiny)
    write_uni_rlhf(p, tmp_path / "f", kind="fake_label", tag="t")
    back = read_uni_rlhf(tmp_path / "f")
    np.testing.assert_array_equal(back.labels, p.labels)
    assert back.teacher == "scripted:uni-rlhf"


def test_uni_rlhf_two_sets_need_a_choice(tmp_path, tiny):
    write_uni_rlhf(_prefs(tiny), tmp_path / "f", tag="a")
    write_uni_rlhf(_prefs(tiny).subset(slice(0, 4)), tmp_path / "g", tag="b")
    for x in (tmp_path / "g").iterdir():
        x.rename(tmp_path / "f" / x.name)
    with pytest.raises(DataError, match=r"f: field 'files': need exactly one label set"):
        read_uni_rlhf(tmp_path / "f")
    assert len(read_uni_rlhf(tmp_path / "f", num=4)) == 4


def test_uni_rlhf_missing_indices_file(tmp_path, tiny):
    write_uni_rlhf(_prefs(tiny), tmp_path / "f", tag="a")
    next((tmp_path / "f").glob("indices_2_*")).unlink()
    with pytest.raises(DataError, match=r"field 'files': incomplete label set"):
        read_uni_rlhf(tmp_path / "f")


# ---------------------------------------------------------------- IPL / CPL
def test_ipl_roundtrip_by_matching(tmp_path, tiny):
    p = _prefs(tiny, skip=True)
    write_ipl(p, tmp_path / "feedback.npz", tiny)
    with np.load(tmp_path / "feedback.npz") as z:
        assert z["obs_1"].shape == (6, 5, 4) and z["action_2"].shape == (6, 5, 2)
        np.testing.assert_array_equal(z["label"], p.labels.astype(np.float32))
        np.testing.assert_allclose(z["reward_1"], tiny.rewards[p.starts_0[:, None] + np.arange(5)].sum(1), rtol=1e-6)
        data = {k: z[k] for k in z.files if not k.startswith("ptrl_")}  # a genuine IPL file has no start rows
    np.savez_compressed(tmp_path / "plain.npz", **data)
    for f in ("feedback.npz", "plain.npz"):
        back = read_ipl(tmp_path / f, tiny)
        np.testing.assert_array_equal(back.starts_0, p.starts_0)
        np.testing.assert_array_equal(back.starts_1, p.starts_1)
        np.testing.assert_array_equal(back.labels, p.labels)


def test_ipl_segment_not_in_dataset(tmp_path, tiny):
    write_ipl(_prefs(tiny), tmp_path / "f.npz", tiny)
    with np.load(tmp_path / "f.npz") as z:
        data = {k: z[k] for k in z.files if not k.startswith("ptrl_")}
    data["obs_2"][3, 2, 0] += 1.0
    np.savez(tmp_path / "g.npz", **data)
    with pytest.raises(DataError, match=r"g.npz: field 'obs_2': segment not found in the dataset; found query 3"):
        read_ipl(tmp_path / "g.npz", tiny)


def test_ipl_missing_key_and_wrong_shape(tmp_path, tiny):
    write_ipl(_prefs(tiny), tmp_path / "f.npz", tiny)
    with np.load(tmp_path / "f.npz") as z:
        data = {k: z[k] for k in z.files}
    np.savez(tmp_path / "a.npz", **{k: v for k, v in data.items() if k != "action_1"})
    with pytest.raises(DataError, match=r"a.npz: field 'action_1': missing array"):
        read_ipl(tmp_path / "a.npz", tiny)
    np.savez(tmp_path / "b.npz", **{**data, "obs_1": data["obs_1"][:, :, :3]})
    with pytest.raises(DataError, match=r"b.npz: field 'obs_1': wrong shape; found \(6, 5, 3\)"):
        read_ipl(tmp_path / "b.npz", tiny)


def test_ipl_bad_label(tmp_path, tiny):
    write_ipl(_prefs(tiny), tmp_path / "f.npz", tiny)
    with np.load(tmp_path / "f.npz") as z:
        data = {k: z[k] for k in z.files}
    data["label"][0] = 0.7
    np.savez(tmp_path / "c.npz", **data)
    with pytest.raises(DataError, match=r"c.npz: field 'labels': label outside \{0, 0.5, 1, skip\}; found 0.7"):
        read_ipl(tmp_path / "c.npz", tiny)


@pytest.mark.parametrize("protocol", [0, 3, 4])
def test_official_pt_reads_numpy1_style_pickles(tmp_path, protocol):
    # The released folders were pickled by numpy 1.x, whose arrays reference numpy.core.multiarray.
    folder = tmp_path / "walker2d-medium-replay-v2"
    folder.mkdir()
    for name, obj in (("indices_num2", np.array([5, 6], np.int32)), ("indices_2_num2", np.array([7, 8], np.int32)),
                      ("label_human", [1, -1])):
        raw = pickle.dumps(obj, protocol=protocol)
        if protocol < 4:
            raw = raw.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
        (folder / name).write_bytes(raw)
    p = read_official_pt(folder, 100)
    assert p.starts_0.tolist() == [5, 6] and p.starts_1.tolist() == [7, 8] and p.labels.tolist() == [1.0, 0.5]

"""Rendering stored segments: playable H.264 MP4 whose frames are the restored states."""
from __future__ import annotations

import numpy as np
import pytest

from ptrl.data.episodes import EpisodeDataset
from ptrl.errors import DataError

render = pytest.importorskip("ptrl.envs.render")
_OK, _WHY = render.gl_available()
pytestmark = pytest.mark.render
needs_gl = pytest.mark.skipif(not _OK, reason=f"no offscreen OpenGL here: {_WHY}")


@pytest.fixture(scope="module")
def hopper(datasets_dir):
    from ptrl.data import load_d4rl_hdf5

    return load_d4rl_hdf5(datasets_dir / "hopper-v5-sac-medium.hdf5")


@needs_gl
def test_segment_mp4_is_h264_and_first_frame_is_the_restored_state(hopper, tmp_path):
    import imageio.v2 as imageio

    start = 200
    path = render.render_segment_mp4("hopper", hopper, start, 100, tmp_path / "seg.mp4", width=240, height=240)
    info = render.probe_video(path)
    assert (info["codec"], info["pix_fmt"], info["width"], info["height"]) == ("h264", "yuv420p", 240, 240)
    assert info["faststart"]
    reader = imageio.get_reader(path)
    assert reader.count_frames() == 100
    first = reader.get_data(0).astype(np.float64)
    direct = render.render_state("hopper", hopper.qpos[start], hopper.qvel[start], width=240, height=240)
    assert np.abs(first - direct).mean() < 4.0  # H.264 at crf 23 loses a little (mostly on the checkerboard)

    def blocks(img):  # 8x8 block means: codec noise averages out, pose differences stay
        return img.astype(np.float64).reshape(30, 8, 30, 8, 3).mean(axis=(1, 3))

    diffs = [np.abs(blocks(first) - blocks(render.render_state("hopper", hopper.qpos[start + k],
                                                                hopper.qvel[start + k], width=240, height=240))).mean()
             for k in (0, 2, 5, 20)]
    assert int(np.argmin(diffs)) == 0, diffs
    assert diffs[0] < 0.5 * diffs[1], diffs


@needs_gl
def test_frames_depend_only_on_the_row(hopper):
    a = render.render_segment("hopper", hopper, 500, 3, width=96, height=96)
    render.render_state("hopper", hopper.qpos[0], hopper.qvel[0], width=96, height=96)
    b = render.render_segment("hopper", hopper, 500, 3, width=96, height=96)
    np.testing.assert_array_equal(a, b)


@needs_gl
def test_pair_cache_and_rim(hopper, tmp_path):
    cache = render.VideoCache(tmp_path, width=96, height=96)
    p1 = cache.segment("hopper", hopper, 0, 10)
    mtime = p1.stat().st_mtime_ns
    assert cache.segment("hopper", hopper, 0, 10) == p1 and p1.stat().st_mtime_ns == mtime
    assert hopper.fingerprint[:16] in str(p1)
    pair = cache.pair("hopper", hopper, 0, 50, 10)
    assert render.probe_video(pair)["width"] == 2 * 96 + render.SEPARATOR_WIDTH
    w = np.linspace(0.0, 2.0, 10)
    frames = render.render_segment("hopper", hopper, 0, 10, width=96, height=96, rim_weights=w)
    assert frames[0, 0, 0].tolist() == [0, 0, 0]
    assert frames[-1, 0, 0].tolist() == list(render.RIM_COLOR)
    assert cache.path_for("hopper", hopper, 0, 10, rim_weights=w) != p1


def test_no_state_is_a_clear_error_with_a_plot_fallback(tmp_path):
    rng = np.random.default_rng(0)
    ds = EpisodeDataset.from_arrays(rng.normal(size=(50, 11)), rng.uniform(-1, 1, (50, 3)), np.ones(50),
                                    np.zeros(50, bool), source="nostate.npz")
    with pytest.raises(DataError, match="nostate.npz.*no MuJoCo state.*plot_segment_png"):
        render.render_segment("hopper", ds, 0, 10)
    png = render.plot_segment_png(ds, 5, 20, tmp_path / "seg.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(DataError, match="segment outside the dataset"):
        render.plot_segment_png(ds, 40, 20, tmp_path / "bad.png")


def test_wrong_model_state_is_rejected(hopper):
    ds = hopper.replace(qpos=np.zeros((len(hopper), 9)), qvel=np.zeros((len(hopper), 9)))
    with pytest.raises(DataError, match=r"does not fit the task's model.*\(6, 6\)"):
        render.render_segment("hopper", ds, 0, 5)


@needs_gl
def test_render_from_worker_threads_matches_main_thread(hopper):
    import concurrent.futures as cf

    main = render.render_state("hopper", hopper.qpos[300], hopper.qvel[300], width=64, height=64)
    with cf.ThreadPoolExecutor(2) as ex:
        outs = list(ex.map(lambda k: render.render_state("hopper", hopper.qpos[k], hopper.qvel[k], width=64,
                                                         height=64), [300, 300, 10]))
    np.testing.assert_array_equal(outs[0], main)
    np.testing.assert_array_equal(outs[1], main)
    assert np.abs(outs[2].astype(int) - main).mean() > 1.0


@needs_gl
def test_robosuite_frames_show_both_cameras_from_any_thread():
    import concurrent.futures as cf

    from ptrl.envs.make import make_env, mujoco_state

    env = make_env("lift")
    env.reset(seed=0)
    states = [mujoco_state(env)]
    for _ in range(15):
        env.step(np.r_[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0])  # the arm rises
    states.append(mujoco_state(env))
    env.close()
    main = render.render_state("lift", *states[0], height=64)
    assert main.shape == (64, 32, 3)  # agentview above the wrist camera, each 32 × 32
    with cf.ThreadPoolExecutor(2) as ex:
        outs = list(ex.map(lambda s: render.render_state("lift", *s, height=64), [states[0], states[1]]))
    np.testing.assert_array_equal(outs[0], main)
    assert np.abs(outs[1][32:].astype(int) - main[32:]).mean() > 1.0  # the wrist view moved with the arm

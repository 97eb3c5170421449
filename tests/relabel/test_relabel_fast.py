"""Fast relabelling paths equal the naive full-window computation (tiny random models)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ptrl.data import EpisodeDataset
from ptrl.errors import ConfigError, DataError
from ptrl.models import build_model
from ptrl.relabel import normalize, relabel, relabel_naive
from ptrl.relabel.fast_pt import FastPT, supports_fast
from ptrl.relabel.windows import needed_pairs, window_starts

H = 8
# episodes shorter than H, exactly H, H+1, and long; one single-step episode
LENGTHS = [3, 8, 9, 1, 20, 5, 17]


def make_dataset(lengths=LENGTHS, obs_dim=5, act_dim=2, seed=0) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    terminals = np.zeros(n, bool)
    terminals[np.cumsum(lengths) - 1] = True
    return EpisodeDataset.from_arrays(
        observations=rng.normal(size=(n, obs_dim)) * 2, actions=rng.uniform(-1.3, 1.3, (n, act_dim)),
        rewards=rng.normal(size=n), terminals=terminals)


def random_model(kind: str, seed: int = 0, **cfg) -> torch.nn.Module:
    base = {"obs_dim": 5, "act_dim": 2}
    if kind == "pt":
        base.update(embed_dim=32, n_head=4, pref_attn_dim=16, max_timestep=50)
    if kind == "nmr":
        base.update(pre_hidden=(16, 16), lstm_hidden=8, post_hidden=(16,))
    if kind == "mr":
        base.update(hidden=(16, 16))
    model = build_model(kind, {**base, **cfg}, generator=torch.Generator().manual_seed(seed)).eval()
    with torch.no_grad():  # move LayerNorms and biases off 1/0 so every term of the decomposition matters
        g = torch.Generator().manual_seed(seed + 1)
        for p in model.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    return model


MODES = [("last", False), ("last", True), ("mean", False), ("mean", True)]


@pytest.mark.parametrize("weighted_sum", [True, False])
@pytest.mark.parametrize("n_layer", [1, 3])
@pytest.mark.parametrize("mode, diff", MODES)
def test_pt_fast_equals_naive(weighted_sum, n_layer, mode, diff):
    ds = make_dataset()
    model = random_model("pt", n_layer=n_layer, weighted_sum=weighted_sum)
    fast = relabel(model, ds, H, mode, diff, chunk=7)  # small chunks: chunk edges inside episodes
    ref = relabel_naive(model, ds, H, mode, diff)
    assert fast.shape == (len(ds),)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-5)
    assert np.abs(ref).max() > 0.1  # not a degenerate all-zero model


def test_fast_pt_kernel_pairs_match_naive_at_every_position():
    """FastPT on arbitrary (i, w0) pairs = r̂ at that step of the naive window."""
    ds = make_dataset()
    model = random_model("pt", seed=3)
    qi, qw = needed_pairs(ds, H, "mean", False)
    r = FastPT(model, H).rewards(ds.observations, np.clip(ds.actions, -1 + 1e-5, 1 - 1e-5), qi, qw, chunk=5)
    w0, _ = window_starts(ds, H)
    # the longest window of each start: naive r̂ at every real step
    from ptrl.relabel.naive import window_rewards
    from ptrl.relabel.windows import build_windows
    win = build_windows(ds, H)
    rr = window_rewards(model, win)
    for t in range(len(ds)):
        n = int(win["mask"][t].sum())
        for m in range(n):
            i = t - n + 1 + m
            j = np.flatnonzero((qi == i) & (qw == w0[t]))
            assert j.size == 1
            assert abs(r[j[0]] - rr[t, H - n + m]) < 1e-5


def test_fast_path_is_float_close_not_bitwise_identical():
    """Guard against the fast path silently falling back to the naive one."""
    ds = make_dataset()
    model = random_model("pt")
    assert supports_fast(model)  # a one-layer PT: relabel takes the fast path for it
    fast, naive = relabel(model, ds, H), relabel_naive(model, ds, H)
    assert not np.array_equal(fast, naive)
    np.testing.assert_allclose(fast, naive, rtol=1e-4, atol=1e-5)


def test_window_longer_than_every_episode():
    ds = make_dataset([3, 4, 2])
    model = random_model("pt")
    np.testing.assert_allclose(relabel(model, ds, 50), relabel_naive(model, ds, 50), atol=1e-5)


def test_window_one_is_markovian_in_the_window():
    ds = make_dataset()
    model = random_model("pt")
    np.testing.assert_allclose(relabel(model, ds, 1, "last", True), relabel_naive(model, ds, 1, "last", True), atol=1e-5)


@pytest.mark.parametrize("mode, diff", MODES)
def test_nmr_honours_the_mask(mode, diff):
    ds = make_dataset()
    model = random_model("nmr")
    fast = relabel(model, ds, H, mode, diff)
    np.testing.assert_allclose(fast, relabel_naive(model, ds, H, mode, diff), atol=1e-5)
    # an episode's first reward is r̂ of the lone first step: no zero pads were read before it
    first = int(ds.episode_starts[2])
    o = torch.from_numpy(ds.observations[first:first + 1])[None]
    a = torch.from_numpy(np.clip(ds.actions[first:first + 1], -1 + 1e-5, 1 - 1e-5))[None]
    if mode == "last" and not diff:
        assert abs(fast[first] - float(model(o, a).rewards[0, 0].detach())) < 1e-5


def test_mr_relabels_single_transitions():
    ds = make_dataset()
    model = random_model("mr")
    out = relabel(model, ds, H)
    acts = np.clip(ds.actions, -1 + 1e-5, 1 - 1e-5)
    ref = model(torch.from_numpy(ds.observations)[:, None], torch.from_numpy(acts)[:, None]).rewards[:, 0]
    np.testing.assert_allclose(out, ref.detach().numpy(), atol=1e-6)
    np.testing.assert_array_equal(out, relabel(model, ds, None, "mean", True))  # window/mode do not apply


def test_clip_actions_option_changes_the_input():
    ds = make_dataset()
    model = random_model("pt")
    assert np.abs(ds.actions).max() > 1
    a, b = relabel(model, ds, H), relabel(model, ds, H, clip_actions=False)
    assert not np.allclose(a, b)
    np.testing.assert_allclose(b, relabel_naive(model, ds, H, clip_actions=False), atol=1e-5)


def test_window_defaults_to_the_models_segment_length():
    ds = make_dataset()
    model = random_model("pt")
    with pytest.raises(ConfigError, match="window length not given"):
        relabel(model, ds)
    model.segment_length = H
    np.testing.assert_array_equal(relabel(model, ds), relabel(model, ds, H))


def test_bad_inputs_raise_named_errors():
    ds = make_dataset(obs_dim=4)
    with pytest.raises(DataError, match="obs dim 4, act dim 2.*expected obs dim 5"):
        relabel(random_model("pt"), ds, H)
    with pytest.raises(ConfigError, match="unknown relabel mode"):
        relabel(random_model("pt"), make_dataset(), H, mode="max")
    with pytest.raises(ConfigError, match="longer than the model's timestep table"):
        relabel(random_model("pt"), make_dataset(), 51)
    with pytest.raises(ConfigError, match="positive integer"):
        relabel(random_model("pt"), make_dataset(), 0)


def test_model_left_in_training_mode_is_relabelled_deterministically():
    ds = make_dataset()
    model = random_model("pt").train()
    a, b = relabel(model, ds, H), relabel(model, ds, H)
    np.testing.assert_array_equal(a, b)
    assert model.training  # restored


# ---------------------------------------------------------------------- normalisation options
def test_normalize_domains_and_paper_formula():
    ds = make_dataset()
    r = ds.rewards.astype(np.float64)
    R = np.add.reduceat(r, ds.episode_starts)
    spread = R.max() - R.min()
    np.testing.assert_allclose(normalize(r, ds, "adroit", method="official"), r / spread * 1000, rtol=1e-6)
    np.testing.assert_allclose(normalize(r, ds, "robomimic", 500, method="official"), r / spread * 500, rtol=1e-6)
    np.testing.assert_allclose(normalize(r, ds, "maze2d", 300, method="official"), r / spread * 300, rtol=1e-6)
    np.testing.assert_allclose(normalize(r, ds, "locomotion", method="official"), r / spread * 1000 + 0.5, rtol=1e-6)
    np.testing.assert_allclose(normalize(r, ds, "locomotion", formula="paper"), 1000 * (r - R.max()) / spread,
                               rtol=1e-6)
    # antmaze: every episode's return is shifted by exactly −R_min, so returns span [0, T] before the −1
    out = normalize(r, ds, "antmaze", method="official", final=False).astype(np.float64)
    ret = np.add.reduceat(out, ds.episode_starts)
    assert abs(ret.min()) < 1e-3 and abs(ret.max() - 1000) < 1e-3


def test_normalize_errors():
    ds = make_dataset()
    with pytest.raises(ConfigError, match="unknown normalisation domain"):
        normalize(ds.rewards, ds, "mujoco")
    with pytest.raises(DataError, match="do not match the dataset"):
        normalize(ds.rewards[:-1], ds, "locomotion")
    with pytest.raises(DataError, match="all episode returns are equal"):
        normalize(np.zeros(len(ds)), ds, "locomotion", method="official")


def test_parallel_workers_give_the_same_rewards():
    ds = make_dataset()
    model = random_model("pt")
    one = relabel(model, ds, H, "last", True, chunk=4)
    before = torch.get_num_threads()
    np.testing.assert_array_equal(relabel(model, ds, H, "last", True, chunk=4, threads=1, workers=2), one)
    np.testing.assert_array_equal(relabel(model, ds, H, "last", True, chunk=4, workers=3), one)
    assert torch.get_num_threads() == before  # the call's thread setting does not leak


def test_window_from_checkpoint_reads_the_training_segment_length(tmp_path):
    from ptrl.checkpoint import load_reward_model, save_reward_model
    from ptrl.relabel import window_from_checkpoint

    model = random_model("pt")
    save_reward_model(tmp_path / "ck", model, extra={"preferences": {"segment_length": H}})
    assert window_from_checkpoint(tmp_path / "ck") == H
    loaded = load_reward_model(tmp_path / "ck")
    loaded.segment_length = window_from_checkpoint(tmp_path / "ck")
    ds = make_dataset()
    np.testing.assert_array_equal(relabel(loaded, ds), relabel(model, ds, H))
    save_reward_model(tmp_path / "bare", model)
    assert window_from_checkpoint(tmp_path / "bare") is None


def test_a_loaded_checkpoint_relabels_with_its_training_window(tmp_path):
    """`relabel(load_reward_model(path), ds)` reads the window H from the checkpoint."""
    from ptrl.checkpoint import load_reward_model, save_reward_model

    ds = make_dataset()
    model = random_model("pt")
    save_reward_model(tmp_path / "ckpt", model, {"preferences": {"segment_length": H}})
    loaded = load_reward_model(tmp_path / "ckpt")
    assert loaded.segment_length == H
    np.testing.assert_array_equal(relabel(loaded, ds), relabel(model, ds, H))
    save_reward_model(tmp_path / "bare", model)
    with pytest.raises(ConfigError, match="window"):
        relabel(load_reward_model(tmp_path / "bare"), ds)

"""Active query selection (`ptrl.training.active`) on constructed cases whose right answer is known:
an ensemble that disagrees on some pairs only, models that cannot tell some pairs apart, points whose
spread-out subset is obvious, and a PT whose importance weights are set by hand."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ptrl.data import EpisodeDataset
from ptrl.errors import ConfigError
from ptrl.models import build_model
from ptrl.training.active import (
    MemberOutputs,
    kcenter_greedy,
    member_outputs,
    rank_pairs,
    recut_starts,
    select_pairs,
    weight_concentration,
)

EP, H = 20, 8  # episode length, segment length


def dataset(obs: np.ndarray) -> EpisodeDataset:
    """Episodes of EP steps over the given (N, 2) observations; one action dimension."""
    n = len(obs)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[EP - 1::EP] = True
    return EpisodeDataset.from_arrays(obs.astype(np.float32), np.zeros((n, 1), np.float32), np.zeros(n, np.float32),
                                      np.zeros(n, dtype=bool), timeouts=timeouts, source="constructed")


def linear_mr(w0: float, w1: float) -> torch.nn.Module:
    """An MR model with r̂(s, a) = w0·s[0] + w1·s[1] exactly (no hidden layer)."""
    model = build_model("mr", {"obs_dim": 2, "act_dim": 1, "hidden": ()})
    with torch.no_grad():
        (layer,) = [m for m in model.modules() if isinstance(m, torch.nn.Linear)]
        layer.weight.copy_(torch.tensor([[w0, w1, 0.0]]))
        layer.bias.zero_()
    return model


def starts_in(episodes: np.ndarray, offset: int = 0) -> np.ndarray:
    return np.asarray(episodes) * EP + offset


# ---------------------------------------------------------------------- ensemble scores
def test_disagreement_picks_the_pairs_the_ensemble_disagrees_on():
    """Members share w0 and differ in w1: they agree exactly wherever s[1] = 0 (episodes 0-9) and
    disagree where s[1] varies (episodes 10-19). Only pairs inside the second half may be picked."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(20 * EP, 2))
    obs[:10 * EP, 1] = 0.0
    ds = dataset(obs)
    ensemble = [linear_mr(1.0, a) for a in (-3.0, 0.0, 3.0)]
    agree = (starts_in(rng.integers(0, 10, 30), 2), starts_in(rng.integers(0, 10, 30), 5))
    disagree = (starts_in(rng.integers(10, 20, 6), 1), starts_in(rng.integers(10, 20, 6), 3))
    c0, c1 = np.concatenate([agree[0], disagree[0]]), np.concatenate([agree[1], disagree[1]])
    order = np.random.default_rng(1).permutation(c0.size)  # the disagreed pairs anywhere in the pool
    c0, c1 = c0[order], c1[order]
    sel = select_pairs("disagreement", ensemble, ds, c0, c1, 6, H)
    assert sorted(zip(sel.starts_0.tolist(), sel.starts_1.tolist())) == sorted(zip(disagree[0].tolist(),
                                                                                   disagree[1].tolist()))
    assert sel.scores.min() > sel.pool_scores[np.isin(order, np.arange(30))].max()
    uniform = select_pairs("uniform", ensemble, ds, c0, c1, 6, H)  # the control: the pool's first six
    assert np.array_equal(uniform.starts_0, c0[:6])


def test_disagreement_on_injected_member_scores_and_needs_two_members():
    s0 = np.zeros((3, 5))
    s1 = np.array([[0.0, 2.0, 0.1, -2.0, 0.0], [0.0, -2.0, 0.1, 2.0, 0.0], [0.0, 0.0, 0.1, 0.0, 0.0]])
    scores = rank_pairs("disagreement", MemberOutputs(s0), MemberOutputs(s1))
    assert set(np.argsort(-scores)[:2]) == {1, 3} and scores[0] == scores[2] == scores[4] == 0
    with pytest.raises(ConfigError, match="at least two"):
        rank_pairs("disagreement", MemberOutputs(s0[:1]), MemberOutputs(s1[:1]))


def test_entropy_picks_the_pairs_the_models_cannot_tell_apart():
    """r̂ = 5·s[0] with s[0] constant per episode: pairs of two episodes with the same value have
    P = 1/2 (the highest entropy); every other pair differs by ≥ 5 in score."""
    values = np.concatenate([np.zeros(10), np.arange(1, 11)])
    obs = np.zeros((20 * EP, 2))
    obs[:, 0] = np.repeat(values, EP)
    ds = dataset(obs)
    ensemble = [linear_mr(5.0, 0.0), linear_mr(5.0, 0.0)]
    rng = np.random.default_rng(0)
    tied = (starts_in(rng.integers(0, 10, 5)), starts_in(rng.integers(0, 10, 5), 4))
    apart = (starts_in(rng.integers(0, 10, 40)), starts_in(rng.integers(10, 20, 40), 4))
    c0, c1 = np.concatenate([apart[0], tied[0]]), np.concatenate([apart[1], tied[1]])
    sel = select_pairs("entropy", ensemble, ds, c0, c1, 5, H)
    assert sorted(sel.starts_0.tolist()) == sorted(tied[0].tolist())
    assert np.allclose(sel.scores, np.log(2))
    assert sel.summary()["score_mean_selected"] > sel.summary()["score_mean_pool"]


# ---------------------------------------------------------------------- diversity
def test_kcenter_picks_spread_out_points():
    rng = np.random.default_rng(0)
    corners = np.array([[10.0, 10.0], [-10.0, 10.0], [10.0, -10.0], [-10.0, -10.0]])
    points = np.concatenate([rng.normal(scale=0.1, size=(1, 2)), rng.normal(scale=0.1, size=(40, 2)), corners])
    picked = kcenter_greedy(points, 5)
    assert picked[0] == 0 and set(picked[1:].tolist()) == {41, 42, 43, 44}
    # with the corners already labelled, the next pick is the cluster point farthest from them
    again = kcenter_greedy(points[:41], 1, centers=corners)
    dist = np.sqrt(((points[:41, None] - corners[None]) ** 2).sum(-1)).min(1)
    assert again.tolist() == [int(np.argmax(dist))]
    assert len(set(kcenter_greedy(np.zeros((6, 2)), 4).tolist())) == 4  # duplicates: still distinct picks


def test_diversity_spreads_a_round_over_the_pool():
    """Two identical pairs repeated and three distinct ones: k-center never asks the same pair twice."""
    obs = np.zeros((20 * EP, 2))
    obs[:, 0] = np.repeat(np.arange(20.0), EP)
    ds = dataset(obs)
    c0 = starts_in([0, 0, 0, 0, 5, 10, 15])
    c1 = starts_in([1, 1, 1, 1, 6, 11, 16])
    sel = select_pairs("uniform", [], ds, c0, c1, 4, H, diversity=2)
    pairs = list(zip(sel.starts_0.tolist(), sel.starts_1.tolist()))
    assert len(set(pairs)) == 4


# ---------------------------------------------------------------------- importance weights
def hand_set_pt() -> torch.nn.Module:
    """A PT whose importance weights peak at the step with the largest s[0] and are uniform when s[0] is
    flat: blocks zeroed (the residual stream is the embedding), x_t[0] increasing in s_t[0], key
    k_t = 50·x_t[0] against a constant query; r̂ = 0, so every pair has P = 1/2."""
    pt = build_model("pt", {"obs_dim": 2, "act_dim": 1, "embed_dim": 8, "n_head": 1, "pref_attn_dim": 2,
                            "max_timestep": 20, "embd_dropout": 0.0, "attn_dropout": 0.0, "resid_dropout": 0.0})
    with torch.no_grad():
        for p in pt.blocks.parameters():
            p.zero_()
        pt.embed_timestep.weight.zero_()
        pt.embed_action.weight.zero_()
        pt.embed_action.bias.zero_()
        pt.embed_state.weight.zero_()
        pt.embed_state.weight[0, 0] = 1.0
        pt.embed_state.bias.copy_(torch.tensor([0.0, 10, -10, 10, -10, 10, -10, 0]))
        pt.pref.weight.zero_()
        pt.pref.bias.zero_()
        pt.pref.bias[0] = 1.0  # q = (1, 0)
        pt.pref.weight[2, 0] = 50.0  # k[0] = 50 · x[0]
    return pt.eval()


def spiky_dataset() -> EpisodeDataset:
    """s[0] = 0 except a spike of 5 at step 10 of episodes 0-9."""
    obs = np.zeros((20 * EP, 2))
    obs[starts_in(np.arange(10), 10), 0] = 5.0
    return dataset(obs)


def test_hand_set_pt_weights_peak_where_constructed():
    ds, pt = spiky_dataset(), hand_set_pt()
    out = member_outputs([pt], ds, np.array([0 * EP + 7, 15 * EP + 3]), H)
    assert out.weights.shape == (1, 2, H)
    assert int(np.argmax(out.weights[0, 0])) == 3 and out.weights[0, 0, 3] > 0.99  # the spike, row 10
    assert np.allclose(out.weights[0, 1], 1 / H, atol=1e-5)  # flat: uniform weights
    c = weight_concentration(out.weights[0])
    assert c[0] > 0.9 and c[1] < 1e-4


def test_importance_picks_pairs_whose_segments_each_hinge_on_an_event():
    ds, pt = spiky_dataset(), hand_set_pt()
    rng = np.random.default_rng(0)
    both = (starts_in(rng.integers(0, 10, 4), 5), starts_in(rng.integers(0, 10, 4), 8))  # spikes in both
    one = (starts_in(rng.integers(0, 10, 10), 6), starts_in(rng.integers(10, 20, 10), 2))  # spike in σ⁰ only
    none = (starts_in(rng.integers(10, 20, 20), 1), starts_in(rng.integers(10, 20, 20), 4))
    c0, c1 = (np.concatenate([x[k] for x in (one, none, both)]) for k in (0, 1))
    sel = select_pairs("importance", [pt], ds, c0, c1, 4, H)
    assert sorted(sel.starts_0.tolist()) == sorted(both[0].tolist())
    entropy = select_pairs("entropy", [pt], ds, c0, c1, 4, H)  # the control: r̂ = 0 ties every pair
    assert np.array_equal(entropy.starts_0, c0[:4])


def test_importance_cut_centres_the_event_and_stays_in_the_episode():
    ds, pt = spiky_dataset(), hand_set_pt()
    starts = starts_in(np.array([0, 1, 2]), np.array([9, 3, 10]))  # spike at offsets 1, 7, 0
    out = member_outputs([pt], ds, starts, H)
    new = recut_starts(ds, starts, out.weights[0])
    assert (new + H // 2 == starts_in(np.array([0, 1, 2]), 10)).all()  # the spike (row 10) in the middle
    edge = recut_starts(ds, np.array([0]), np.eye(H)[[0]])  # peak at step 0 of episode 0: cannot move left
    assert edge.tolist() == [0]
    late = recut_starts(ds, np.array([EP - H]), np.eye(H)[[H - 1]])  # peak at the episode's last step
    assert late.tolist() == [EP - H]
    c0 = starts_in(np.array([0, 1]), np.array([9, 3]))
    c1 = starts_in(np.array([3, 4]), np.array([10, 6]))
    sel = select_pairs("importance-cut", [pt], ds, c0, c1, 2, H)
    assert set((sel.starts_0 % EP).tolist()) == {10 - H // 2} and set((sel.starts_1 % EP).tolist()) == {10 - H // 2}


def test_weight_samplers_refuse_models_without_weights():
    ds = spiky_dataset()
    c = starts_in(np.arange(4))
    for sampler in ("importance", "importance-cut"):
        with pytest.raises(ConfigError, match="importance weights"):
            select_pairs(sampler, [linear_mr(1.0, 0.0)], ds, c, c + EP * 4, 2, H)
    with pytest.raises(ConfigError, match="unknown query sampler"):
        select_pairs("best", [linear_mr(1.0, 0.0)], ds, c, c, 2, H)

"""IQL: official numerics (expectile loss, init, schedule, update order), fused critic, data table, resume."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from ptrl.data.episodes import EpisodeDataset
from ptrl.errors import CheckpointError, ConfigError
from ptrl.relabel.normalize import normalize_true_rewards
from ptrl.rl.iql import (
    IQL,
    FlatAdam,
    FlatParameters,
    IQLConfig,
    IQLCriticEnsemble,
    IQLMLP,
    cosine_lr,
    expectile_loss,
    load_policy,
    previous_rewards,
    train_iql,
    transition_table,
)

TINY = dict(hidden_dims=(32, 32), batch_size=64)


def _dataset(n: int = 600, ds: int = 4, da: int = 2, seed: int = 0, next_obs: bool = True) -> EpisodeDataset:
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, ds)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, da)).astype(np.float32)
    rew = (obs[:, 0] - act[:, 0] ** 2).astype(np.float32)
    term = np.zeros(n, bool)
    term[99::150] = True  # some true terminals
    return EpisodeDataset.from_arrays(obs, act, rew, term,
                                      next_observations=rng.standard_normal((n, ds)).astype(np.float32) if next_obs
                                      else None, episode_starts=np.arange(0, n, 50))


# ----------------------------------------------------------------------------- config
def test_for_domain_official_values():
    loc, ant, adr, robo = (IQLConfig.for_domain(d) for d in ("locomotion", "antmaze", "adroit", "robomimic"))
    assert (loc.expectile, loc.temperature, loc.dropout) == (0.7, 3.0, None)
    assert (ant.expectile, ant.temperature, ant.dropout) == (0.9, 10.0, None)
    assert (adr.expectile, adr.temperature, adr.dropout) == (0.7, 0.5, 0.1)
    assert (robo.expectile, robo.temperature, robo.dropout) == (0.7, 0.5, 0.1)
    assert (loc.discount, loc.tau, loc.batch_size, loc.hidden_dims, loc.max_steps) == (0.99, 0.005, 256, (256, 256),
                                                                                       1_000_000)
    assert (loc.actor_lr, loc.critic_lr, loc.value_lr, loc.max_weight) == (3e-4, 3e-4, 3e-4, 100.0)
    assert (loc.log_std_min, loc.log_std_max, loc.action_clip) == (-5.0, 2.0, 1 - 1e-5)
    assert IQLConfig.for_domain("antmaze", max_steps=10).max_steps == 10
    assert IQLConfig.from_dict(ant.to_dict()) == ant


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="unknown domain"):
        IQLConfig.for_domain("atari")
    with pytest.raises(ConfigError, match="expectile"):
        IQLConfig(expectile=1.0)
    with pytest.raises(ConfigError, match="unknown update order"):
        IQLConfig(update_order="fast")
    with pytest.raises(ConfigError, match="unknown IQL config fields"):
        IQLConfig.from_dict({"expectiles": 0.7})
    with pytest.raises(ConfigError, match="unknown precision"):
        IQLConfig(precision="fp16")


# ----------------------------------------------------------------------------- pieces
def test_expectile_loss_matches_hand_formula():
    diff = torch.tensor([-2.0, -0.5, 0.0, 0.3, 1.5])
    tau = 0.7
    hand = [(1 - tau) * 4.0, (1 - tau) * 0.25, (1 - tau) * 0.0, tau * 0.09, tau * 2.25]
    torch.testing.assert_close(expectile_loss(diff, tau), torch.tensor(hand))
    # the minimiser of the mean expectile loss over a sample is its τ-expectile: the weighted balance holds
    x = torch.tensor([0.0, 1.0, 5.0])
    v = torch.tensor(1.0, requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.05)
    for _ in range(2000):
        opt.zero_grad()
        expectile_loss(x - v, 0.9).mean().backward()
        opt.step()
    d = x - v.detach()
    assert abs(float((torch.where(d > 0, 0.9, 0.1) * d).sum())) < 1e-4


def test_cosine_schedule_is_optax_cosine_decay():
    assert cosine_lr(3e-4, 0, 100) == pytest.approx(3e-4)
    assert cosine_lr(3e-4, 50, 100) == pytest.approx(1.5e-4)
    assert cosine_lr(3e-4, 100, 100) == pytest.approx(0.0, abs=1e-12)
    assert cosine_lr(3e-4, 150, 100) == pytest.approx(0.0, abs=1e-12)  # optax clamps at decay_steps
    assert cosine_lr(3e-4, 25, 100) == pytest.approx(3e-4 * 0.5 * (1 + math.cos(math.pi / 4)))


def test_fused_twin_critic_equals_two_separate_critics():
    g = torch.Generator().manual_seed(0)
    critic = IQLCriticEnsemble(6, (16, 16), g)
    sa = torch.randn(10, 6)
    q = critic(sa)  # (2, B)
    for e in range(2):
        h = sa
        for w, b in zip(critic.weights, critic.biases):
            h = torch.relu(h @ w[e] + b[e])
        ref = h @ critic.out_weight[e, 0] + critic.out_bias[e]
        torch.testing.assert_close(q[e], ref, rtol=1e-6, atol=1e-6)
    # gradients match too
    q.sum().backward()
    w0 = critic.weights[0].detach().clone().requires_grad_(True)
    h = torch.relu(sa @ w0[1] + critic.biases[0][1].detach())
    for w, b in zip(critic.weights[1:], critic.biases[1:]):
        h = torch.relu(h @ w[1].detach() + b[1].detach())
    (h @ critic.out_weight[1, 0].detach()).sum().backward()
    torch.testing.assert_close(critic.weights[0].grad[1], w0.grad[1])


def test_orthogonal_init_as_official_common_py():
    g = torch.Generator().manual_seed(0)
    mlp = IQLMLP([8, 32, 32, 1], g)
    w = mlp.weights[1]  # (out, in) square: orthogonal · √2
    torch.testing.assert_close(w @ w.t(), 2.0 * torch.eye(32), atol=1e-5, rtol=0)
    assert all(float(b.detach().abs().max()) == 0.0 for b in mlp.biases)
    agent = IQL(4, 2, IQLConfig(**TINY))
    assert float(agent.actor.log_std.detach().abs().max()) == 0.0
    for a, b in zip(agent.critic.parameters(), agent.target_critic.parameters()):
        assert torch.equal(a, b)  # target starts equal to the critic


def test_flat_adam_equals_torch_adam():
    torch.manual_seed(0)
    net = IQLMLP([3, 8, 1], torch.Generator().manual_seed(1))
    ref = IQLMLP([3, 8, 1], torch.Generator().manual_seed(1))
    flat = FlatParameters(net)
    adam = FlatAdam([flat])
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
    for step in range(5):
        x = torch.randn(16, 3)
        flat.zero_grad()
        net(x).square().mean().backward()
        adam.step(1e-2)
        ref_opt.zero_grad()
        ref(x).square().mean().backward()
        ref_opt.step()
    for a, b in zip(net.parameters(), ref.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- data table
def test_transition_table_masks_clipping_and_rewards():
    ds = _dataset()
    ds = ds.replace(actions=np.where(np.arange(len(ds))[:, None] == 3, 1.0, ds.actions).astype(np.float32))
    cfg = IQLConfig(**TINY)
    t = transition_table(ds, cfg)
    W = t.table.numpy()
    assert len(t) == len(ds) and W.shape[1] == 4 + 2 + 1 + 1 + 4
    np.testing.assert_array_equal(W[:, 6], ds.rewards)  # rewards taken wholesale
    np.testing.assert_array_equal(W[:, 7], 1.0 - ds.terminals)  # masks = 1 − terminals
    assert W[3, 4] == np.float32(1 - 1e-5)  # actions clipped to ±(1 − 1e-5)
    np.testing.assert_array_equal(W[:, 8:], ds.next_observations)


def test_transition_table_without_next_observations_drops_truncated_ends():
    ds = _dataset(next_obs=False)
    t = transition_table(ds, IQLConfig(**TINY))
    ends = ds.episode_ends - 1
    expected_dropped = [e for e in ends if not ds.terminals[e]]
    assert len(t) == len(ds) - len(expected_dropped)
    row = int(np.flatnonzero(t.rows == 10)[0])
    np.testing.assert_array_equal(t.table[row, 8:].numpy(), ds.observations[11])  # s' = next row


def test_prev_reward_augmentation_shifts_within_episodes():
    ds = _dataset()
    prev = previous_rewards(ds)
    starts = ds.episode_starts
    assert (prev[starts] == 0).all()
    inner = np.setdiff1d(np.arange(len(ds)), starts)
    np.testing.assert_array_equal(prev[inner], ds.rewards[inner - 1])
    t = transition_table(ds, IQLConfig(augment_prev_reward=True, **TINY))
    assert t.obs_dim == ds.observation_dim + 1
    W = t.table.numpy()
    np.testing.assert_array_equal(W[:, 4], prev)  # s ⊕ r̂_{t−1}
    np.testing.assert_array_equal(W[:, -1], ds.rewards)  # s' ⊕ r̂_t
    feat = np.arange(len(ds), dtype=np.float32)  # a separate feature array
    W2 = transition_table(ds, IQLConfig(augment_prev_reward=True, **TINY), feature_rewards=feat).table.numpy()
    assert W2[51, 4] == 50.0 and W2[50, 4] == 0.0  # row 50 starts an episode


def test_true_reward_normalisation_recipe():
    ds = _dataset()
    r = normalize_true_rewards(ds, "locomotion")
    spread = ds.episode_returns.max() - ds.episode_returns.min()
    np.testing.assert_allclose(r, ds.rewards / spread * 1000.0, rtol=1e-5)
    np.testing.assert_allclose(normalize_true_rewards(ds, "antmaze"), ds.rewards - 1.0, rtol=1e-6)
    np.testing.assert_array_equal(normalize_true_rewards(ds, "adroit"), ds.rewards)


# ----------------------------------------------------------------------------- learning and resume
@pytest.mark.parametrize("order,precision", [("official", "fp32"), ("joint", "fp32"), ("official", "bf16")])
def test_losses_decrease_on_a_tiny_dataset(order, precision):
    torch.set_num_threads(1)
    ds = _dataset()
    cfg = IQLConfig(update_order=order, max_steps=400, opt_decay_schedule="none", precision=precision, **TINY)
    t = transition_table(ds, cfg)
    agent = IQL(t.obs_dim, t.act_dim, cfg, seed=0)
    g = torch.Generator().manual_seed(0)
    s, a = t.table[:, :4], t.table[:, 4:6]
    with torch.no_grad():
        nll_before = -agent.actor.log_prob(s, a).mean().item()
    first = [agent.update(t.sample(64, g), metrics=True) for _ in range(20)]
    for _ in range(360):
        agent.update(t.sample(64, g))
    last = [agent.update(t.sample(64, g), metrics=True) for _ in range(20)]
    mean = lambda ms, k: np.mean([m[k] for m in ms])  # noqa: E731
    assert mean(last, "critic_loss") < 0.5 * mean(first, "critic_loss")
    assert mean(last, "value_loss") < mean(first, "value_loss")
    with torch.no_grad():  # AWR is weighted behaviour cloning: the data's NLL falls
        assert -agent.actor.log_prob(s, a).mean().item() < nll_before - 0.1


def test_official_order_uses_the_updated_value():
    ds = _dataset()
    t = transition_table(ds, IQLConfig(**TINY))
    batch = t.sample(64, torch.Generator().manual_seed(0))
    a = IQL(t.obs_dim, t.act_dim, IQLConfig(update_order="official", **TINY), seed=0)
    b = IQL(t.obs_dim, t.act_dim, IQLConfig(update_order="joint", **TINY), seed=0)
    a.update(batch)
    b.update(batch)
    # same V step in both orders, different critic step (official reads the new V)
    for p, q in zip(a.value.parameters(), b.value.parameters()):
        torch.testing.assert_close(p, q)
    assert not all(torch.equal(p, q) for p, q in zip(a.critic.parameters(), b.critic.parameters()))


def test_resume_matches_an_uninterrupted_run(tmp_path):
    torch.set_num_threads(1)
    ds = _dataset()
    cfg = IQLConfig(max_steps=60, dropout=0.1, **TINY)  # dropout: its generator must resume too
    full = train_iql(ds, cfg, out_dir=tmp_path / "full", seed=3, eval_every=None, progress=False, log_every=10)
    half = dict(cfg.to_dict(), max_steps=60)
    # run to step 30 with a checkpoint there, then continue in a new call
    part = train_iql(ds, cfg, out_dir=tmp_path / "part", seed=3, eval_every=None, progress=False, log_every=10,
                     checkpoint_every=1000, stop_at=30)
    assert part.steps == 30
    resumed = train_iql(ds, IQLConfig.from_dict(half), out_dir=tmp_path / "part", seed=3, eval_every=None,
                        progress=False, log_every=10)
    assert resumed.resumed_from == 30 and resumed.steps == 60
    for name in ("actor", "critic", "target_critic", "value"):
        for p, q in zip(getattr(full.agent, name).parameters(), getattr(resumed.agent, name).parameters()):
            assert torch.equal(p, q), name
    lines = (tmp_path / "part" / "train.jsonl").read_text().splitlines()
    assert [json.loads(ln)["step"] for ln in lines] == [10, 20, 30, 40, 50, 60]
    policy, meta = load_policy(tmp_path / "part")
    x = ds.observations[:1]
    # same weights; only memory alignment differs (flat-buffer views vs fresh tensors), so ≤ 1 ulp
    np.testing.assert_allclose(policy(x[0]), full.agent.act(x[0]), rtol=1e-6, atol=1e-7)
    assert meta["step"] == 60


@pytest.mark.parametrize("order", ["official", "joint"])
def test_bf16_update_stays_close_to_fp32(order):
    """bf16 GEMMs in the trained nets only: same losses to bf16 rounding, fp32 master weights, and the
    no-grad targets (target critic, re-evaluated V) bit-identical to the fp32 path at the same weights."""
    torch.set_num_threads(1)
    ds = _dataset()
    t = transition_table(ds, IQLConfig(**TINY))
    a = IQL(t.obs_dim, t.act_dim, IQLConfig(update_order=order, **TINY), seed=0)
    b = IQL(t.obs_dim, t.act_dim, IQLConfig(update_order=order, precision="bf16", **TINY), seed=0)
    batch = t.sample(64, torch.Generator().manual_seed(0))
    _, qa, _ = a._value_loss(batch[:, :4], batch[:, :6])
    _, qb, _ = b._value_loss(batch[:, :4], batch[:, :6])
    assert torch.equal(qa, qb) and qb.dtype == torch.float32  # targets stay fp32
    init = {name: [p.detach().clone() for p in getattr(a, name).parameters()] for name in ("actor", "critic", "value")}
    g = torch.Generator().manual_seed(1)
    ma, mb = [], []
    for _ in range(20):
        batch = t.sample(64, g)
        ma.append(a.update(batch, metrics=True))
        mb.append(b.update(batch, metrics=True))
    for k in ("value_loss", "critic_loss", "actor_loss", "v", "q"):
        np.testing.assert_allclose([m[k] for m in mb], [m[k] for m in ma], rtol=0.05, atol=0.02, err_msg=k)
    for name in ("actor", "critic", "value"):
        for p, q, p0 in zip(getattr(a, name).parameters(), getattr(b, name).parameters(), init[name]):
            assert q.dtype == torch.float32
            # bf16 follows fp32's path: its weights sit within 15 % of the distance fp32 travelled (measured:
            # ≤ 4.4 %); a run that learned something else (another seed) is ~100 % away
            assert (p - q).norm() <= 0.15 * (p - p0).norm(), name
    assert not all(torch.equal(p, q) for p, q in zip(a.critic.parameters(), b.critic.parameters()))


def test_checkpoint_from_before_precision_resumes(tmp_path):
    ds = _dataset()
    cfg = IQLConfig(max_steps=10, **TINY)
    train_iql(ds, cfg, out_dir=tmp_path, seed=0, eval_every=None, progress=False, stop_at=5)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    del state["config"]["precision"]  # as written before the field existed
    torch.save(state, tmp_path / "checkpoint.pt")
    assert train_iql(ds, cfg, out_dir=tmp_path, seed=0, eval_every=None, progress=False).resumed_from == 5
    with pytest.raises(CheckpointError, match="another IQL config"):
        train_iql(ds, IQLConfig(max_steps=10, precision="bf16", **TINY), out_dir=tmp_path, seed=0, eval_every=None,
                  progress=False)


def test_resume_refuses_another_config(tmp_path):
    ds = _dataset()
    train_iql(ds, IQLConfig(max_steps=5, **TINY), out_dir=tmp_path, seed=0, eval_every=None, progress=False)
    with pytest.raises(CheckpointError, match="another IQL config"):
        train_iql(ds, IQLConfig(max_steps=5, expectile=0.8, **TINY), out_dir=tmp_path, seed=0, eval_every=None,
                  progress=False)
    with pytest.raises(CheckpointError, match="no saved IQL agent"):
        load_policy(tmp_path / "missing")


@pytest.mark.slow
def test_smoke_hopper_medium_replay_true_rewards(datasets_dir, tmp_path):
    """2,000 IQL steps on real Hopper data with the IQL reward recipe, then 2 evaluation episodes."""
    from ptrl.data.loaders import load_dataset

    torch.set_num_threads(1)
    ds = load_dataset(datasets_dir / "hopper-v5-sac-medium-replay.hdf5")
    ds = ds.with_rewards(normalize_true_rewards(ds, "locomotion"))
    cfg = IQLConfig.for_domain("locomotion", max_steps=2000)
    res = train_iql(ds, cfg, task="hopper", out_dir=tmp_path, seed=0, eval_every=None, eval_episodes=2,
                    progress=False)
    assert res.steps == 2000 and res.final is not None
    assert np.isfinite(res.final["return_mean"]) and np.isfinite(res.final["normalized_mean"])
    assert (tmp_path / "agent.safetensors").is_file() and (tmp_path / "eval.csv").is_file()


def test_cli_train_iql_then_evaluate(tmp_path):
    from typer.testing import CliRunner

    from ptrl.cli import app
    from ptrl.data.loaders import save_npz

    ds = _dataset(n=300, ds=11, da=3)
    save_npz(ds, tmp_path / "tiny.npz")
    np.save(tmp_path / "r.npy", np.linspace(0, 1, len(ds), dtype=np.float32))
    runner = CliRunner()
    out = tmp_path / "run"
    res = runner.invoke(app, ["train-iql", "--dataset", str(tmp_path / "tiny.npz"), "--rewards", str(tmp_path / "r.npy"),
                              "--task", "hopper", "--steps", "20", "--out", str(out), "--eval-every", "0",
                              "--eval-episodes", "1"])
    assert res.exit_code == 0, res.output
    assert "hopper after 20 steps" in res.output
    assert "rewards: relabelled, normalised with 'minmax' (mean 0.500, min 0.000, max 1.000)" in res.output
    off = runner.invoke(app, ["train-iql", "--dataset", str(tmp_path / "tiny.npz"), "--rewards", str(tmp_path / "r.npy"),
                              "--task", "hopper", "--steps", "1", "--out", str(tmp_path / "off"), "--eval-every", "0",
                              "--eval-episodes", "0", "--normalize", "official"])
    assert off.exit_code == 0 and "normalised with 'official'" in off.output, off.output
    bad = runner.invoke(app, ["train-iql", "--dataset", str(tmp_path / "tiny.npz"), "--task", "hopper", "--steps", "1",
                              "--out", str(tmp_path / "x"), "--normalize", "minmax"])
    assert bad.exit_code != 0 and "normalisation is for relabelled rewards" in str(bad.exception)
    bad = runner.invoke(app, ["train-iql", "--dataset", str(tmp_path / "tiny.npz"), "--rewards", str(tmp_path / "r.npy"),
                              "--task", "hopper", "--steps", "1", "--out", str(tmp_path / "x"), "--normalize", "zscore"])
    assert bad.exit_code != 0 and "field '--normalize': unknown normalisation" in str(bad.exception)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["iql"]["expectile"] == 0.7 and cfg["iql"]["max_steps"] == 20
    res = runner.invoke(app, ["evaluate", str(out), "--episodes", "1", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output.strip().splitlines()[-1])["episodes"] == 1
    bad = runner.invoke(app, ["train-iql", "--dataset", str(tmp_path / "tiny.npz"), "--rewards", str(tmp_path / "r.npy"),
                              "--task", "nope", "--steps", "1", "--out", str(out)])
    assert bad.exit_code != 0 and "unknown task" in str(bad.exception)
    out16 = tmp_path / "run-bf16"
    res = runner.invoke(app, ["train-iql", "--dataset", str(tmp_path / "tiny.npz"), "--rewards", str(tmp_path / "r.npy"),
                              "--task", "hopper", "--steps", "5", "--out", str(out16), "--eval-every", "0",
                              "--eval-episodes", "1", "--precision", "bf16"])
    assert res.exit_code == 0, res.output
    cfg16 = json.loads((out16 / "config.json").read_text())
    assert cfg16["iql"]["precision"] == "bf16" and cfg16["precision_in_use"] == "bf16"
    auto = json.loads((out / "config.json").read_text())  # the default: auto, resolved for this CPU
    from ptrl.precision import resolve_precision

    assert auto["iql"]["precision"] == "auto" and auto["precision_in_use"] == resolve_precision("auto")


@pytest.mark.slow
@pytest.mark.parametrize("order,precision", [("official", "fp32"), ("joint", "fp32"), ("official", "bf16")])
def test_compiled_update_matches_eager(order, precision):
    torch.set_num_threads(1)
    ds = _dataset()
    cfg = IQLConfig(update_order=order, precision=precision, **TINY)
    tol = dict(rtol=1e-4, atol=1e-5) if precision == "fp32" else dict(rtol=0.0, atol=5 * 3e-4)  # bf16: ≤ 5 lr
    t = transition_table(ds, cfg)
    eager, comp = IQL(t.obs_dim, t.act_dim, cfg, seed=0), IQL(t.obs_dim, t.act_dim, cfg, seed=0, compile=True)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        batch = t.sample(64, g)
        eager.update(batch)
        comp.update(batch)
    for p, q in zip(eager.critic.parameters(), comp.critic.parameters()):
        torch.testing.assert_close(p, q, **tol)
    for p, q in zip(eager.actor.parameters(), comp.actor.parameters()):
        torch.testing.assert_close(p, q, **tol)

"""SAC: the math of its pieces, learning on a tiny problem, relabelling, and exact resume."""
from __future__ import annotations


import numpy as np
import pytest
import torch

from ptrl.errors import ConfigError
from ptrl.rl.buffer import ReplayBuffer
from ptrl.rl.networks import EnsembleCritic, TanhGaussianPolicy, mlp
from ptrl.rl.sac import SAC, SACConfig, SACRunConfig, train_sac


def test_mlp_shape_and_layers():
    net = mlp(5, 2, hidden=(8, 8))
    assert [type(m).__name__ for m in net] == ["Linear", "ReLU", "Linear", "ReLU", "Linear"]
    assert net(torch.zeros(3, 5)).shape == (3, 2)


def test_ensemble_critic_equals_separate_mlps():
    torch.manual_seed(0)
    crit = EnsembleCritic(4, 2, hidden=(16, 16), ensemble=2)
    obs, act = torch.randn(7, 4), torch.randn(7, 2)
    q = crit(obs, act)
    x = torch.cat([obs, act], -1)
    for e in range(2):
        h = x
        for i, layer in enumerate(crit.layers):
            h = h @ layer.weight[e] + layer.bias[e]
            if i < 2:
                h = torch.relu(h)
        torch.testing.assert_close(q[e], h[:, 0])


def test_detached_critic_gives_no_critic_gradients():
    crit = EnsembleCritic(4, 2, hidden=(8,))
    act = torch.randn(3, 2, requires_grad=True)
    crit(torch.randn(3, 4), act, detach=True).sum().backward()
    assert act.grad is not None and all(p.grad is None for p in crit.parameters())


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    torch.manual_seed(0)
    pol = TanhGaussianPolicy(3, 2, hidden=(16,), action_low=[-2.0, 0.0], action_high=[2.0, 1.0])
    obs = torch.randn(5, 3)
    g = torch.Generator().manual_seed(1)
    a, logp = pol(obs, generator=g)
    mean, log_std = pol.trunk(obs).chunk(2, -1)
    scale = torch.tensor([2.0, 0.5])
    bias = torch.tensor([0.0, 0.5])
    y = (a - bias) / scale
    u = torch.atanh(y.clamp(-1 + 1e-6, 1 - 1e-6))
    base = torch.distributions.Normal(mean, log_std.clamp(-20, 2).exp()).log_prob(u).sum(-1)
    expected = base - torch.log(scale * (1 - y.pow(2))).sum(-1)
    torch.testing.assert_close(logp, expected, rtol=1e-3, atol=1e-3)
    assert ((a >= torch.tensor([-2.0, 0.0])) & (a <= torch.tensor([2.0, 1.0]))).all()


def test_sb3_log_prob_epsilon():
    """squash_eps > 0 is SB3's form: log N(u) − Σ log(1 − tanh(u)² + ε), bounded for saturated actions."""
    torch.manual_seed(0)
    pol = TanhGaussianPolicy(3, 2, hidden=(16,), squash_eps=1e-6)
    with torch.no_grad():
        pol.trunk[-1].bias[:2] = 30.0  # saturate: tanh(u) rounds to 1 in float32
    obs = torch.randn(4, 3)
    a, logp = pol(obs, generator=torch.Generator().manual_seed(1))
    mean, log_std = pol.trunk(obs).chunk(2, -1)
    u = mean + log_std.clamp(-20, 2).exp() * torch.randn(mean.shape, generator=torch.Generator().manual_seed(1))
    base = torch.distributions.Normal(mean, log_std.clamp(-20, 2).exp()).log_prob(u).sum(-1)
    torch.testing.assert_close(logp, base - torch.log(1 - torch.tanh(u).pow(2) + 1e-6).sum(-1))
    assert (a == 1).all() and torch.isfinite(logp).all()


def _sb3_style_update(ag: SAC, opts: dict, batch: dict) -> None:
    """Stable-Baselines3's SAC.train step, written out: three Adams; α, then critic, then actor."""
    cfg = ag.config
    alpha = ag.log_alpha.detach().exp()
    with torch.no_grad():
        next_act, next_logp = ag.actor(batch["next_obs"], generator=ag.generator)
        next_q = ag.critic_target(batch["next_obs"], next_act).min(0).values - alpha * next_logp
        target = batch["rew"] + cfg.gamma * (1 - batch["done"]) * next_q
    pi_act, logp = ag.actor(batch["obs"], generator=ag.generator)
    alpha_loss = -(ag.log_alpha * (logp + ag.target_entropy).detach()).mean()
    opts["alpha"].zero_grad()
    alpha_loss.backward()
    opts["alpha"].step()
    q = ag.critic(batch["obs"], batch["act"])
    critic_loss = 0.5 * sum(torch.nn.functional.mse_loss(q[e], target) for e in range(q.shape[0]))
    opts["critic"].zero_grad()
    critic_loss.backward()
    opts["critic"].step()
    actor_loss = (alpha * logp - ag.critic(batch["obs"], pi_act).min(0).values).mean()
    opts["actor"].zero_grad()
    actor_loss.backward()
    opts["actor"].step()
    with torch.no_grad():
        for p, tp in zip(ag.critic.parameters(), ag.critic_target.parameters()):
            tp.mul_(1 - cfg.tau).add_(cfg.tau * p)


def test_one_adam_update_equals_the_three_optimiser_order_written_out():
    """One Adam and two backward passes give the parameters of SB3's update order (three Adams; α,
    critic, then an actor that sees the updated critic), written out here on ptrl's own networks.
    The comparison with SB3 itself is `benchmarks/sac_sb3_step.py` (SB3 is not a test dependency)."""
    import copy

    rng = np.random.default_rng(0)
    buf = ReplayBuffer(4, 2, 500)
    for _ in range(500):
        buf.add(rng.normal(size=4), rng.uniform(-1, 1, 2), rng.normal(), rng.normal(size=4), rng.random() < 0.1, False)
    ours = SAC(4, 2, SACConfig(hidden=(16, 16), batch_size=32, lr=1e-2), seed=3)
    ref = copy.deepcopy(ours)
    lr = ref.config.lr
    opts = {"actor": torch.optim.Adam(ref.actor.parameters(), lr=lr),
            "critic": torch.optim.Adam(ref.critic.parameters(), lr=lr),
            "alpha": torch.optim.Adam([ref.log_alpha], lr=lr)}
    for _ in range(5):
        batch = buf.sample(32, rng)
        ours.update(batch)
        _sb3_style_update(ref, opts, batch)
    for name in ("actor", "critic", "critic_target"):
        for p, q in zip(getattr(ours, name).parameters(), getattr(ref, name).parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours.log_alpha.detach(), ref.log_alpha.detach())


def test_sac_learns_a_one_step_bandit():
    """Reward −(a − 0.5)²: the deterministic action must move to 0.5."""
    rng = np.random.default_rng(0)
    agent = SAC(1, 1, SACConfig(hidden=(32, 32), batch_size=64, lr=3e-3), seed=0)
    buf = ReplayBuffer(1, 1, 5000)
    for _ in range(2000):
        a = rng.uniform(-1, 1, 1)
        buf.add(np.zeros(1), a, -float((a[0] - 0.5) ** 2), np.zeros(1), True, False)
    for _ in range(600):
        m = agent.update(buf.sample(64, rng))
    assert abs(agent.act(np.zeros(1), deterministic=True)[0] - 0.5) < 0.15
    assert m["alpha"] < 1.0  # temperature is learned


def test_buffer_relabel_and_export():
    buf = ReplayBuffer(2, 1, 10, nq=2, nv=2)
    for t in range(7):
        buf.add(np.full(2, t), np.zeros(1), 1.0, np.full(2, t + 1), t == 2, False, qpos=np.zeros(2), qvel=np.zeros(2))
    buf.set_rewards(lambda cols: cols["observations"][:, 0] * 10)
    assert buf.rewards[:7].tolist() == [0, 10, 20, 30, 40, 50, 60]
    assert buf.env_rewards[:7].tolist() == [1.0] * 7
    ds = buf.to_dataset()
    assert ds.episode_starts.tolist() == [0, 3] and bool(ds.timeouts[-1]) and ds.rewards.sum() == 7
    assert buf.to_dataset(use_relabelled=True).rewards.sum() == 210
    with pytest.raises(ConfigError, match="one value per stored transition"):
        buf.set_rewards(np.zeros(3))
    full = ReplayBuffer(1, 1, 1)
    full.add(np.zeros(1), np.zeros(1), 0.0, np.zeros(1), False, False)
    with pytest.raises(ConfigError, match="replay buffer is full"):
        full.add(np.zeros(1), np.zeros(1), 0.0, np.zeros(1), False, False)


TINY = SACConfig(hidden=(32, 32), batch_size=32, learning_starts=100)


class _Stop(Exception):
    pass


@pytest.mark.slow
def test_resume_reproduces_an_uninterrupted_run(tmp_path):
    cfg = SACRunConfig(task="hopper", total_steps=500, seed=3, checkpoint_every=100, progress=False)
    straight = train_sac(cfg, TINY, tmp_path / "a")

    def crash(info):
        if info["step"] >= 320:
            raise _Stop

    with pytest.raises(_Stop):
        train_sac(cfg, TINY, tmp_path / "b", on_episode=crash)
    assert (tmp_path / "b" / "checkpoint" / "state.pt").exists()
    resumed = train_sac(cfg, TINY, tmp_path / "b")
    a, b = straight["buffer"], resumed["buffer"]
    assert a.size == b.size == 500
    for name in ("observations", "actions", "env_rewards", "terminals", "qpos"):
        np.testing.assert_array_equal(getattr(a, name)[:500], getattr(b, name)[:500], err_msg=name)
    for pa, pb in zip(straight["agent"].actor.parameters(), resumed["agent"].actor.parameters()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
    def episodes(run):  # (env_steps, return, length) per episode; wall time differs
        return [line.split(",")[:3] for line in (tmp_path / run / "curve.csv").read_text().splitlines()]

    assert episodes("b") == episodes("a") and len(episodes("a")) > 5


def test_reward_fn_replaces_the_training_reward(tmp_path):
    out = train_sac(SACRunConfig(total_steps=150, progress=False), TINY, None, reward_fn=lambda o, a, n: 7.0)
    buf = out["buffer"]
    assert np.all(buf.rewards[:150] == 7.0) and not np.all(buf.env_rewards[:150] == 7.0)


def test_run_checkpoint_cuts_a_newer_buffer_and_refuses_a_shorter_one(tmp_path):
    """A crash between buffer.npz and state.pt leaves a longer buffer: loading cuts it to the state's size."""
    from ptrl.errors import CheckpointError
    from ptrl.rl.checkpoint import load_run_checkpoint, save_run_checkpoint

    buf = ReplayBuffer(3, 1, 20)
    rng = np.random.default_rng(0)
    for t in range(10):
        buf.add(rng.normal(size=3), [0.5], float(t), rng.normal(size=3), t in (3, 9), False)
    save_run_checkpoint(tmp_path, buf, {"step": 10})
    state, back = load_run_checkpoint(tmp_path, "SAC")
    assert state["step"] == 10 and back.size == 10
    np.testing.assert_array_equal(back.rewards[:10], buf.rewards[:10])
    for t in range(10, 14):  # the buffer moves on and is saved, the state is not (the crash)
        buf.add(rng.normal(size=3), [0.5], float(t), rng.normal(size=3), t == 13, False)
    buf.save(tmp_path / "buffer.npz")
    state, back = load_run_checkpoint(tmp_path, "SAC")
    assert back.size == 10 and list(back.episode_starts) == [0, 4]
    small = ReplayBuffer(3, 1, 20)
    small.add(rng.normal(size=3), [0.5], 0.0, rng.normal(size=3), True, False)
    small.save(tmp_path / "buffer.npz")
    with pytest.raises(CheckpointError, match="shorter than the checkpoint"):
        load_run_checkpoint(tmp_path, "SAC")

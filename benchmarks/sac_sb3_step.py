"""Is `ptrl.rl.sac.SAC.update` Stable-Baselines3's `SAC.train` step? Checked number for number.

SB3 is not a ptrl dependency; put it beside the venv for this check only:

    pip install --target /tmp/sb3lib --no-deps stable-baselines3==2.9.2 pandas cloudpickle \\
        python-dateutil pytz tzdata
    PYTHONPATH=/tmp/sb3lib python benchmarks/sac_sb3_step.py

Both agents start from SB3's initial weights (copied into ptrl's fused layout), see the same
minibatches and the same Gaussian noise (SB3 draws it for π(s) then π(s′), ptrl for π(s′) then π(s)),
and take `--steps` updates; the script prints the largest parameter difference after each.
Differences of ~1e-7 are float rounding: Adam's first steps are ≈ lr·sign(g), so an element whose
gradient is ~0 can move by a fraction of lr = 3e-4 on either side.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

import ptrl.rl.networks as nets
from ptrl.rl.sac import SAC, SACConfig


def _copy_sb3_into(model, ours: SAC) -> None:
    a = model.actor
    with torch.no_grad():
        for i in (0, 2):
            ours.actor.trunk[i].weight.copy_(a.latent_pi[i].weight)
            ours.actor.trunk[i].bias.copy_(a.latent_pi[i].bias)
        ours.actor.trunk[4].weight.copy_(torch.cat([a.mu.weight, a.log_std.weight]))
        ours.actor.trunk[4].bias.copy_(torch.cat([a.mu.bias, a.log_std.bias]))
        for theirs, mine in ((model.critic, ours.critic), (model.critic_target, ours.critic_target)):
            for e, q in enumerate(theirs.q_networks):
                linears = [m for m in q if isinstance(m, torch.nn.Linear)]
                for lin, layer in zip(linears, mine.layers):
                    layer.weight[e].copy_(lin.weight.T)
                    layer.bias[e, 0].copy_(lin.bias)
        ours.log_alpha.copy_(model.log_ent_coef.detach()[0])


def _max_diff(model, ours: SAC) -> float:
    theirs = [*model.actor.latent_pi.parameters(), *model.actor.mu.parameters(), *model.actor.log_std.parameters()]
    mine = [p.detach() for p in ours.actor.trunk.parameters()]
    theirs = [p.detach() for p in theirs]
    d = [float((mine[0] - theirs[0]).abs().max()), float((mine[2] - theirs[2]).abs().max()),
         float((mine[4] - torch.cat([theirs[4], theirs[6]])).abs().max())]
    for crit, mcrit in ((model.critic, ours.critic), (model.critic_target, ours.critic_target)):
        for e, q in enumerate(crit.q_networks):
            linears = [m for m in q if isinstance(m, torch.nn.Linear)]
            d += [float((layer.weight[e] - lin.weight.T).abs().max()) for lin, layer in zip(linears, mcrit.layers)]
    d.append(abs(float(ours.log_alpha.detach()) - float(model.log_ent_coef.detach()[0])))
    return max(d)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args()
    import gymnasium as gym
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    torch.set_num_threads(1)
    model = SB3SAC("MlpPolicy", gym.make("Hopper-v5"), seed=0, device="cpu")
    model.set_logger(configure(None, []))
    ours = SAC(11, 3, SACConfig(), seed=0)
    _copy_sb3_into(model, ours)
    print(f"after copying SB3's initial weights: max |Δ| = {_max_diff(model, ours):.1e}")

    sb3_noise: list[torch.Tensor] = []
    ours_noise: list[torch.Tensor] = []
    torch.distributions.Normal.rsample = lambda self, shape=torch.Size(): self.loc + self.scale * sb3_noise.pop(0)
    randn = torch.randn
    rng, B = np.random.default_rng(0), args.batch
    for step in range(1, args.steps + 1):
        obs = torch.tensor(rng.normal(size=(B, 11)), dtype=torch.float32)
        act = torch.tensor(rng.uniform(-1, 1, (B, 3)), dtype=torch.float32)
        rew = torch.tensor(rng.normal(1.0, 1.0, B), dtype=torch.float32)
        nxt = torch.tensor(rng.normal(size=(B, 11)), dtype=torch.float32)
        done = torch.tensor((rng.random(B) < 0.05).astype(np.float32))
        e_pi, e_next = randn(B, 3), randn(B, 3)
        sb3_noise[:] = [e_pi, e_next]
        model.replay_buffer.sample = lambda bs, env=None: ReplayBufferSamples(obs, act, nxt, done[:, None], rew[:, None])
        model.train(gradient_steps=1, batch_size=B)
        ours_noise[:] = [e_next, e_pi]
        nets.torch.randn = lambda *a, **k: ours_noise.pop(0)
        try:
            ours.update({"obs": obs, "act": act, "rew": rew, "next_obs": nxt, "done": done})
        finally:
            nets.torch.randn = randn
        print(f"update {step}: max |Δ parameter| = {_max_diff(model, ours):.1e}")


if __name__ == "__main__":
    main()

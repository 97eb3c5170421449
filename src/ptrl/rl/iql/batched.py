"""K independent IQL agents as one stacked network: every layer one batched matmul over the agent axis.

Agent k is exactly `IQL(obs_dim, act_dim, config, seed=seeds[k])`: its networks start from that
learner's initialisation, it reads its own batch (drawn from its own generator by
`BatchedTable.sample`) and its own rewards, and its losses are summed with the others', which leaves
each agent's gradient its own (the parameters are disjoint). Adam and the Polyak average are
elementwise, so one fused call over all K agents is K separate updates. The result is agent k's
trajectory of parameters to float tolerance (the batched GEMMs round differently; tested in
tests/rl/test_rl_iql_batched.py). What it buys is fewer, larger kernels: one Python-level update
drives K agents (BENCHMARKS.md, "K IQL agents in one update").

Shapes: K agents, E = 2 twin critics, B batch, ds/da observation/action widths.
"""
from __future__ import annotations

import concurrent.futures as cf
import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from ptrl.errors import ConfigError
from ptrl.precision import resolve_precision
from ptrl.rl.iql.config import IQLConfig
from ptrl.rl.iql.learner import IQL
from ptrl.rl.iql.networks import FlatAdam, FlatParameters, cosine_lr, expectile_loss

View = Callable[[torch.Tensor], torch.Tensor]  # stacked parameter-shaped tensor → agent k's part


# ============================================================================ stacked networks
def _out_layer(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """A 1-wide output layer as multiply-and-sum ((K, B, h) · (K, h, 1) → (K, B, 1)); bmm with one
    output column is ~10× slower on a CPU. Under bf16 autocast it multiplies in bf16, sums in fp32."""
    return (x * w.transpose(1, 2).to(x.dtype)).sum(-1, keepdim=True, dtype=torch.float32) + b


class StackedMLP(nn.Module):
    """K `IQLMLP`s: weights (K, in, out), biases (K, 1, out); x (K, B, in) → (K, B, out)."""

    def __init__(self, k: int, dims: list[int], activate_final: bool = False, dropout: float | None = None) -> None:
        super().__init__()
        self.weights = nn.ParameterList(nn.Parameter(torch.zeros(k, i, o)) for i, o in zip(dims[:-1], dims[1:]))
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(k, 1, o)) for o in dims[1:])
        self.activate_final, self.dropout = activate_final, dropout

    def forward(self, x: torch.Tensor, dropout_generators: Sequence[torch.Generator] | None = None) -> torch.Tensor:
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = _out_layer(x, w, b) if w.shape[-1] == 1 else torch.baddbmm(b, x, w)
            if i + 1 < n or self.activate_final:
                x = x.relu_()
                if self.dropout and dropout_generators is not None:  # training only; agent k's own mask stream
                    keep = torch.stack([torch.rand(x.shape[1:], generator=g) for g in dropout_generators])
                    x = x * (keep.to(x.device) >= self.dropout) / (1.0 - self.dropout)
        return x

    def view(self, name: str, k: int) -> View:
        """Agent k's part of parameter `name`, shaped as in `IQLMLP` (weights (out, in), biases (out,))."""
        return (lambda t: t[k].t()) if name.startswith("weights") else (lambda t: t[k, 0])


class StackedCritics(nn.Module):
    """K `IQLCriticEnsemble`s of E critics as K·E stacked critics; sa (K, B, in) → Q (K, E, B)."""

    def __init__(self, k: int, in_dim: int, hidden: tuple[int, ...], ensemble: int = 2) -> None:
        super().__init__()
        dims, ke = [in_dim, *hidden], k * ensemble
        self.weights = nn.ParameterList(nn.Parameter(torch.zeros(ke, i, o)) for i, o in zip(dims[:-1], dims[1:]))
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(ke, 1, o)) for o in dims[1:])
        self.out_weight = nn.Parameter(torch.zeros(ke, 1, hidden[-1]))
        self.out_bias = nn.Parameter(torch.zeros(ke, 1))
        self.k, self.ensemble = k, ensemble

    def forward(self, sa: torch.Tensor) -> torch.Tensor:
        x = sa.repeat_interleave(self.ensemble, dim=0)  # (K·E, B, in): agent k's input for each of its critics
        for w, b in zip(self.weights, self.biases):
            x = torch.baddbmm(b, x, w).relu_()  # (K·E, B, h)
        q = (x * self.out_weight.to(x.dtype)).sum(-1, dtype=torch.float32) + self.out_bias  # (K·E, B)
        return q.view(self.k, self.ensemble, -1)  # (K, E, B)

    def view(self, name: str, k: int) -> View:
        """Agent k's part of any parameter: its E rows, shaped as in `IQLCriticEnsemble`."""
        rows = slice(k * self.ensemble, (k + 1) * self.ensemble)
        return lambda t: t[rows]


class StackedPolicy(nn.Module):
    """K `GaussianPolicy`s: trunk, mean layer and log σ (K, da), in that order (the single policy's)."""

    def __init__(self, k: int, obs_dim: int, act_dim: int, hidden: tuple[int, ...], dropout: float | None,
                 log_std_min: float, log_std_max: float) -> None:
        super().__init__()
        self.trunk = StackedMLP(k, [obs_dim, *hidden], activate_final=True, dropout=dropout)
        self.mean = StackedMLP(k, [hidden[-1], act_dim])
        self.log_std = nn.Parameter(torch.zeros(k, act_dim))
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic actions tanh(μ(s)) (K, B, da) for observations (K, B, ds)."""
        return torch.tanh(self.mean(self.trunk(obs)))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor,
                 dropout_generators: Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """log π(a|s) (K, B) of each agent's diagonal Gaussian."""
        mean = torch.tanh(self.mean(self.trunk(obs, dropout_generators)).float())  # (K, B, da)
        log_std = self.log_std.clamp(self.log_std_min, self.log_std_max)[:, None]  # (K, 1, da)
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * actions.shape[-1]

    def view(self, name: str, k: int) -> View:
        if name == "log_std":
            return lambda t: t[k]
        part, rest = name.split(".", 1)
        return getattr(self, part).view(rest, k)


def _split(flat: torch.Tensor, module: nn.Module) -> dict[str, torch.Tensor]:
    """Views of a flat buffer (parameters or Adam moments) shaped like `module`'s parameters, by name
    (`FlatParameters` lays them out in `parameters()` order)."""
    out, offset = {}, 0
    for name, p in module.named_parameters():
        out[name] = flat[offset:offset + p.numel()].view_as(p)
        offset += p.numel()
    return out


def _exchange(stacked: nn.Module, stacked_flat: torch.Tensor, single: nn.Module, single_flat: torch.Tensor,
              k: int, into_stack: bool) -> None:
    """Copy agent k's part of a stacked buffer to the single agent's buffer, or back."""
    small = _split(single_flat, single)  # the stacked and single modules name their parameters alike
    for name, big in _split(stacked_flat, stacked).items():
        part = stacked.view(name, k)(big)
        (part if into_stack else small[name]).copy_(small[name] if into_stack else part)


# ============================================================================ the batched table
class BatchedTable:
    """One transition table [s | a | r | mask | s'] shared by K agents, each with its own reward column.

    `sample` draws agent k's batch indices from generator k exactly as `TransitionTable.sample`
    does, so agent k sees the batches a single-agent run with the same generator sees.
    """

    def __init__(self, table: torch.Tensor, rewards: torch.Tensor, obs_dim: int, act_dim: int) -> None:
        self.table, self.rewards = table, rewards  # (M, W), (K, M)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.reward_col = obs_dim + act_dim

    def sample(self, batch_size: int, generators: Sequence[torch.Generator]) -> torch.Tensor:
        idx = torch.stack([torch.randint(self.table.shape[0], (batch_size,), generator=g) for g in generators])
        idx = idx.to(self.table.device, non_blocking=True)  # (K, B)
        batch = self.table.index_select(0, idx.reshape(-1)).view(len(generators), batch_size, -1)  # (K, B, W)
        batch[:, :, self.reward_col] = self.rewards.gather(1, idx)
        return batch

    def __len__(self) -> int:
        return int(self.table.shape[0])


# ============================================================================ the learner
class BatchedIQL:
    """K IQL learners with stacked weights; `update(batch)` is one step of every agent (K, B, W)."""

    def __init__(self, obs_dim: int, act_dim: int, config: IQLConfig, seeds: Sequence[int],
                 device: str | torch.device = "cpu", compile: bool = False) -> None:
        """`compile=True` runs the two loss functions through `torch.compile`, as `IQL(compile=True)`."""
        if not seeds:
            raise ConfigError("need at least one agent", field="seeds", found=list(seeds))
        self.config, self.obs_dim, self.act_dim = config, int(obs_dim), int(act_dim)
        self.seeds, self.k, h = [int(s) for s in seeds], len(seeds), config.hidden_dims
        self.actor = StackedPolicy(self.k, obs_dim, act_dim, h, config.dropout, config.log_std_min,
                                   config.log_std_max)
        self.critic = StackedCritics(self.k, obs_dim + act_dim, h)
        self.target_critic = StackedCritics(self.k, obs_dim + act_dim, h).requires_grad_(False)
        self.value = StackedMLP(self.k, [obs_dim, *h, 1])
        self.device = torch.device(device)
        for net in self._nets():
            net.to(self.device)
        self._flats = [FlatParameters(self.actor), FlatParameters(self.critic),
                       FlatParameters(self.target_critic, with_grad=False), FlatParameters(self.value)]
        self._actor, self._critic, self._target, self._value = self._flats
        self.value_optimizer = FlatAdam([self._value])
        self.critic_optimizer = FlatAdam([self._critic])
        self.actor_optimizer = FlatAdam([self._actor])
        self.dropout_generators: list[torch.Generator] | None = [] if config.dropout else None
        for k, seed in enumerate(self.seeds):  # agent k starts where IQL(seed=seeds[k]) starts
            single = IQL(obs_dim, act_dim, config, seed=seed)
            if self.dropout_generators is not None:
                self.dropout_generators.append(torch.Generator())
            self.load_agent(k, single)
        self.step = 0
        self.precision = resolve_precision(config.precision, self.device)
        self._autocast = lambda: torch.autocast(self.device.type, dtype=torch.bfloat16,
                                                enabled=self.precision == "bf16")
        self._value_fn = torch.compile(self._value_loss) if compile else self._value_loss
        self._rest_fn = torch.compile(self._critic_actor_losses) if compile else self._critic_actor_losses

    def _nets(self) -> tuple[nn.Module, ...]:
        return self.actor, self.critic, self.target_critic, self.value

    def actor_lr(self) -> float:
        cfg = self.config
        return cosine_lr(cfg.actor_lr, self.step, cfg.decay_steps) if cfg.opt_decay_schedule == "cosine" \
            else cfg.actor_lr

    # -------------------------------------------------------------- update (the same steps as IQL.update)
    def _value_loss(self, s: torch.Tensor, sa: torch.Tensor) -> tuple[torch.Tensor, ...]:
        with torch.no_grad():
            q_target = self.target_critic(sa).amin(1)  # (K, B)
        with self._autocast():
            v = self.value(s).squeeze(-1).float()  # (K, B)
        per_agent = expectile_loss(q_target - v, self.config.expectile).mean(1)  # (K,)
        return per_agent, q_target, v

    def _critic_actor_losses(self, batch: torch.Tensor, q_target: torch.Tensor,
                             v: torch.Tensor) -> tuple[torch.Tensor, ...]:
        cfg, ds, da = self.config, self.obs_dim, self.act_dim
        s, a, sa = batch[..., :ds], batch[..., ds:ds + da], batch[..., :ds + da]
        r, mask, s_next = batch[..., ds + da], batch[..., ds + da + 1], batch[..., ds + da + 2:]
        with torch.no_grad():
            if cfg.update_order == "official":  # actor and critic read the updated V
                v_both = self.value(torch.cat([s, s_next], dim=1)).squeeze(-1)  # (K, 2B)
                v_new, v_next = v_both[:, : s.shape[1]], v_both[:, s.shape[1]:]
            else:
                v_new, v_next = v.detach(), self.value(s_next).squeeze(-1)
            weights = torch.exp((q_target - v_new) * cfg.temperature).clamp(max=cfg.max_weight)  # (K, B)
            td_target = r + cfg.discount * mask * v_next  # (K, B)
        with self._autocast():
            q = self.critic(sa).float()  # (K, E, B)
            log_prob = self.actor.log_prob(s, a, self.dropout_generators)  # (K, B)
        critic_loss = (q - td_target[:, None]).square().mean(2).sum(1)  # (K,)
        actor_loss = -(weights * log_prob).mean(1)  # (K,)
        return critic_loss, actor_loss, q.detach().mean((1, 2)), (q_target - v_new).mean(1)

    def update(self, batch: torch.Tensor, metrics: bool = False) -> list[dict[str, float]]:
        """One IQL step of every agent on its packed batch (K, B, W); per-agent metrics when asked."""
        cfg, ds, da = self.config, self.obs_dim, self.act_dim
        value_loss, q_target, v = self._value_fn(batch[..., :ds], batch[..., :ds + da])
        self._value.zero_grad()
        if cfg.update_order == "official":
            value_loss.sum().backward()  # Σ over agents: each agent's gradient is its own loss's
            self.value_optimizer.step(cfg.value_lr)
        critic_loss, actor_loss, q_mean, adv_mean = self._rest_fn(batch, q_target, v)
        self._critic.zero_grad()
        self._actor.zero_grad()
        total = critic_loss.sum() + actor_loss.sum()
        if cfg.update_order == "official":
            total.backward()
        else:
            (total + value_loss.sum()).backward()
            self.value_optimizer.step(cfg.value_lr)
        self.critic_optimizer.step(cfg.critic_lr)
        self.actor_optimizer.step(self.actor_lr())
        self._target.data.lerp_(self._critic.data, cfg.tau)
        self.step += 1
        if not metrics:
            return []
        cols = [t.detach().float().cpu().tolist() for t in (value_loss, critic_loss, actor_loss, v.mean(1),
                                                              q_mean, adv_mean)]
        lr = self.actor_lr()
        return [{"value_loss": vl, "critic_loss": cl, "actor_loss": al, "v": vv, "q": qq, "adv": ad, "actor_lr": lr}
                for vl, cl, al, vv, qq, ad in zip(*cols)]

    # -------------------------------------------------------------- acting
    @torch.no_grad()
    def act(self, observations: np.ndarray) -> np.ndarray:
        """Deterministic actions (K, n, da) in [−1, 1] for observations (K, n, ds): one forward for all."""
        x = torch.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
        return self.actor(x).clamp_(-1.0, 1.0).cpu().numpy()

    # -------------------------------------------------------------- one agent in and out
    def _pairs(self, single: IQL) -> list[tuple[nn.Module, FlatParameters, nn.Module, FlatParameters]]:
        return [(self.actor, self._actor, single.actor, single._actor),
                (self.critic, self._critic, single.critic, single._critic),
                (self.target_critic, self._target, single.target_critic, single._target),
                (self.value, self._value, single.value, single._value)]

    def _optimizers(self, single: IQL) -> list[tuple[FlatAdam, nn.Module, FlatAdam, nn.Module]]:
        return [(self.actor_optimizer, self.actor, single.actor_optimizer, single.actor),
                (self.critic_optimizer, self.critic, single.critic_optimizer, single.critic),
                (self.value_optimizer, self.value, single.value_optimizer, single.value)]

    def load_agent(self, k: int, single: IQL) -> None:
        """Make agent k a copy of `single` (networks, Adam moments, dropout stream; the step is shared by all)."""
        self._move(k, single, into_stack=True)
        if self.dropout_generators is not None and single.dropout_generator is not None:
            self.dropout_generators[k].set_state(single.dropout_generator.get_state())

    def agent(self, k: int) -> IQL:
        """Agent k as a single-agent CPU `IQL` (networks, Adam state, step): what `train_iql` saves."""
        single = IQL(self.obs_dim, self.act_dim, self.config, seed=self.seeds[k])
        self._move(k, single, into_stack=False)
        single.step = self.step
        if self.dropout_generators is not None:
            single.dropout_generator.set_state(self.dropout_generators[k].get_state())
        return single

    def _move(self, k: int, single: IQL, into_stack: bool) -> None:
        with torch.no_grad():
            for big, big_flat, small, small_flat in self._pairs(single):
                _exchange(big, big_flat.data, small, small_flat.data, k, into_stack)
            for big, big_net, small, small_net in self._optimizers(single):
                for buf_big, buf_small in zip(big.exp_avg + big.exp_avg_sq, small.exp_avg + small.exp_avg_sq):
                    _exchange(big_net, buf_big, small_net, buf_small, k, into_stack)
                for t_big, t_small in zip(big.steps, small.steps):  # the Adam step count all agents share
                    (t_big if into_stack else t_small).copy_(t_small if into_stack else t_big)


# ============================================================================ groups of stacked agents
class GroupedIQL:
    """K agents as G `BatchedIQL` groups, each group stepped by its own thread.

    On a CPU, agent-parallel work (one group per core, one torch thread each) keeps every core in
    large GEMMs, where one group with intra-op threads splits each op and waits on the slowest half
    (BENCHMARKS.md, "K IQL agents in one update"). On a GPU one group (G = 1) is best: one launch per
    layer for all K agents. Agent i is agent j of group g; groups are contiguous slices of `seeds`.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: IQLConfig, seeds: Sequence[int],
                 device: str | torch.device = "cpu", groups: int | None = None, compile: bool = False) -> None:
        device = torch.device(device)
        k = len(seeds)
        g = groups or (min(k, torch.get_num_threads()) if device.type == "cpu" else 1)
        if not 1 <= g <= max(k, 1):
            raise ConfigError("groups must lie between 1 and the number of agents", field="groups", found=g,
                              expected=f"1 … {k}")
        bounds = [round(i * k / g) for i in range(g + 1)]
        self.groups = [BatchedIQL(obs_dim, act_dim, config, seeds[a:b], device=device, compile=compile)
                       for a, b in zip(bounds[:-1], bounds[1:])]
        self.slots = [(gi, j) for gi, grp in enumerate(self.groups) for j in range(grp.k)]
        self.bounds = bounds
        self.config, self.seeds, self.device = config, [int(s) for s in seeds], device
        self._pool = cf.ThreadPoolExecutor(max_workers=g) if g > 1 else None

    @property
    def step(self) -> int:
        return self.groups[0].step

    @step.setter
    def step(self, value: int) -> None:
        for grp in self.groups:
            grp.step = int(value)

    @property
    def precision(self) -> str:
        return self.groups[0].precision

    def split(self, items: Sequence) -> list[list]:
        """Per-agent items (samplers, rewards) cut into the groups' slices."""
        return [list(items[a:b]) for a, b in zip(self.bounds[:-1], self.bounds[1:])]

    def run(self, tables: Sequence[BatchedTable], samplers: Sequence[Sequence[torch.Generator]], steps: int,
            batch_size: int, metrics: bool = False) -> list[dict[str, float]]:
        """`steps` updates of every group (in parallel on a CPU); per-agent metrics of the last one if asked."""
        def work(gi: int) -> list[dict[str, float]]:
            grp, out = self.groups[gi], []
            for s in range(steps):
                out = grp.update(tables[gi].sample(batch_size, samplers[gi]), metrics=metrics and s == steps - 1)
            return out

        if self._pool is None:
            return work(0)
        threads = torch.get_num_threads()
        torch.set_num_threads(max(1, threads // len(self.groups)))  # the groups are the parallelism
        try:
            return [m for part in self._pool.map(work, range(len(self.groups))) for m in part]
        finally:
            torch.set_num_threads(threads)

    def act(self, observations: np.ndarray) -> np.ndarray:
        """Deterministic actions (K, n, da) for observations (K, n, ds), group by group."""
        return np.concatenate([grp.act(observations[a:b]) for grp, a, b in
                               zip(self.groups, self.bounds[:-1], self.bounds[1:])])

    def agent(self, i: int) -> IQL:
        gi, j = self.slots[i]
        return self.groups[gi].agent(j)

    def load_agent(self, i: int, single: IQL) -> None:
        gi, j = self.slots[i]
        self.groups[gi].load_agent(j, single)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

"""IQL's networks (orthogonal init, stacked twin critics), its losses, and a flat-parameter Adam."""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F


# ============================================================================ networks
def _orthogonal(shape: tuple[int, int], gain: float, generator: torch.Generator) -> torch.Tensor:
    """Orthogonal init of an (out, in) weight, as flax `orthogonal(scale)` on the (in, out) kernel."""
    w = torch.empty(shape)
    nn.init.orthogonal_(w, gain=gain, generator=generator)
    return w


class IQLMLP(nn.Module):
    """ReLU MLP, every layer orthogonal(√2) with zero bias (the official common.py `MLP` / `default_init`).

    `activate_final` keeps the ReLU (and dropout) after the last layer, as the policy trunk does.
    Dropout draws its mask from an explicit generator so runs (and resumed runs) repeat exactly.
    """
    def __init__(self, dims: list[int], generator: torch.Generator, activate_final: bool = False,
                 dropout: float | None = None) -> None:
        super().__init__()
        self.weights = nn.ParameterList(nn.Parameter(_orthogonal((o, i), math.sqrt(2), generator))
                                        for i, o in zip(dims[:-1], dims[1:]))
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(o)) for o in dims[1:])
        self.activate_final = activate_final
        self.dropout = dropout

    def forward(self, x: torch.Tensor, dropout_generator: torch.Generator | None = None) -> torch.Tensor:
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = F.linear(x, w, b)
            if i + 1 < n or self.activate_final:
                x = x.relu_()
                if self.dropout and dropout_generator is not None:  # training only
                    keep = torch.rand(x.shape, generator=dropout_generator).to(x.device) >= self.dropout
                    x = x * keep / (1.0 - self.dropout)
        return x


class IQLCriticEnsemble(nn.Module):
    """E critics Q_e(s, a) with stacked weights: one batched matmul per hidden layer → (E, B).

    Hidden weights are (E, in, out) for `baddbmm`; the 1-wide output layer is an elementwise
    multiply-and-sum, because a batched matmul with one output column is ~10× slower on a CPU.
    """
    def __init__(self, in_dim: int, hidden: tuple[int, ...], generator: torch.Generator, ensemble: int = 2) -> None:
        super().__init__()
        dims = [in_dim, *hidden]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([_orthogonal((o, i), math.sqrt(2), generator).t() for _ in range(ensemble)]))
            for i, o in zip(dims[:-1], dims[1:]))  # (E, in, out)
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(ensemble, 1, o)) for o in dims[1:])
        self.out_weight = nn.Parameter(
            torch.stack([_orthogonal((1, hidden[-1]), math.sqrt(2), generator) for _ in range(ensemble)]))  # (E, 1, h)
        self.out_bias = nn.Parameter(torch.zeros(ensemble, 1))

    def forward(self, sa: torch.Tensor) -> torch.Tensor:
        x = torch.matmul(sa, self.weights[0]).add_(self.biases[0]).relu_()  # (E, B, h): input shared
        for w, b in zip(self.weights[1:], self.biases[1:]):
            x = torch.baddbmm(b, x, w).relu_()  # (E, B, h)
        # under bf16 autocast x is bf16: multiply in bf16 (no fp32 copy of x), accumulate in fp32
        return (x * self.out_weight.to(x.dtype)).sum(-1, dtype=torch.float32) + self.out_bias  # (E, B)


class GaussianPolicy(nn.Module):
    """N(tanh(μ(s)), exp(log σ)) with a state-independent log σ clipped to [min, max] (policy.py with
    `state_dependent_std=False, tanh_squash_distribution=False`). The deterministic action is tanh(μ)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], generator: torch.Generator,
                 dropout: float | None, log_std_min: float, log_std_max: float) -> None:
        super().__init__()
        self.trunk = IQLMLP([obs_dim, *hidden], generator, activate_final=True, dropout=dropout)
        self.mean = IQLMLP([hidden[-1], act_dim], generator)  # orthogonal(√2) as `default_init()`
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action tanh(μ(s)) (B, da)."""
        return torch.tanh(self.mean(self.trunk(obs)))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor,
                 dropout_generator: torch.Generator | None = None) -> torch.Tensor:
        """log π(a|s) (B,) of the diagonal Gaussian."""
        mean = torch.tanh(self.mean(self.trunk(obs, dropout_generator)).float())  # (B, da), fp32 under autocast
        log_std = self.log_std.clamp(self.log_std_min, self.log_std_max)  # (da,)
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * actions.shape[-1]


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Elementwise |τ − 1(diff < 0)| · diff² (critic.py `loss`, diff = Q − V)."""
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff.square()


def cosine_lr(base_lr: float, step: int, decay_steps: int) -> float:
    """optax.cosine_decay_schedule(base_lr, decay_steps, alpha=0) at update count `step`."""
    frac = min(step, decay_steps) / decay_steps
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * frac))


# ============================================================================ flat parameters and Adam
class FlatParameters:
    """A module's parameters re-pointed into one contiguous buffer, and their grads into another.

    Autograd accumulates into an existing `.grad` in place, so after `backward` all gradients sit in
    `grad`; Adam and the Polyak average then touch one tensor per network instead of one per layer,
    which is most of the per-step Python cost of a 256-wide MLP on a CPU.
    """
    def __init__(self, module: nn.Module, with_grad: bool = True) -> None:
        params = list(module.parameters())
        total = sum(p.numel() for p in params)
        device = params[0].device
        self.data = torch.empty(total, device=device)
        self.grad = torch.zeros(total, device=device) if with_grad else None
        offset = 0
        for p in params:
            k = p.numel()
            self.data[offset:offset + k].copy_(p.detach().reshape(-1))
            p.data = self.data[offset:offset + k].view_as(p)
            if self.grad is not None:
                p.grad = self.grad[offset:offset + k].view_as(p)
            offset += k

    def zero_grad(self) -> None:
        self.grad.zero_()


class FlatAdam:
    """Adam (β = (0.9, 0.999), ε = 1e-8: torch and optax defaults, same update) over flat buffers.

    Uses the fused kernel behind `torch.optim.Adam(fused=True)`, called once per group, without the
    optimiser's per-parameter bookkeeping. Same arithmetic (tested against torch.optim.Adam).
    """
    def __init__(self, flats: list[FlatParameters], betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.flats, self.betas, self.eps = flats, betas, eps
        self.exp_avg = [torch.zeros_like(f.data) for f in flats]
        self.exp_avg_sq = [torch.zeros_like(f.data) for f in flats]
        self.steps = [torch.zeros((), device=f.data.device) for f in flats]  # fused Adam wants them beside the data

    def step(self, lr: float) -> None:
        params, grads = [f.data for f in self.flats], [f.grad for f in self.flats]
        torch._foreach_add_(self.steps, 1.0)
        if hasattr(torch, "_fused_adam_"):
            torch._fused_adam_(params, grads, self.exp_avg, self.exp_avg_sq, [], self.steps, lr=lr,
                               beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps,
                               amsgrad=False, maximize=False)
            return
        b1, b2 = self.betas
        for p, g, m, v, t in zip(params, grads, self.exp_avg, self.exp_avg_sq, self.steps):
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            n = float(t)
            denom = (v.sqrt() / math.sqrt(1 - b2**n)).add_(self.eps)
            p.addcdiv_(m, denom, value=-lr / (1 - b1**n))

    def state_dict(self) -> dict[str, Any]:
        return {"exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "steps": self.steps}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for dst, src in zip(self.exp_avg + self.exp_avg_sq + self.steps,
                            list(state["exp_avg"]) + list(state["exp_avg_sq"]) + list(state["steps"])):
            dst.copy_(src)



"""workers > 1: the data-parallel update is the same update as the single-threaded one."""
from __future__ import annotations

import pytest
import torch
from training_fixtures import ACT, OBS, H, tiny_pt_config

from ptrl.errors import ConfigError
from ptrl.models import build_model
from ptrl.training import TrainConfig
from ptrl.training.loss import SKIP
from ptrl.training.optim import make_optimizer
from ptrl.training.step import PairBatch, optimizer_step


def _batch(n: int = 9) -> PairBatch:
    g = torch.Generator().manual_seed(3)
    t = torch.arange(1, H + 1).repeat(n, 1)
    labels = torch.tensor([0.0, 1.0, 0.5, SKIP, 1.0, 0.0, SKIP, 1.0, 0.5])[:n]
    return PairBatch(torch.randn(n, H, OBS, generator=g), torch.rand(n, H, ACT, generator=g) * 2 - 1, t,
                     torch.randn(n, H, OBS, generator=g), torch.rand(n, H, ACT, generator=g) * 2 - 1, t, labels)


@pytest.mark.parametrize("kind", ["pt", "mr"])
@pytest.mark.parametrize("workers", [2, 3])
def test_parallel_update_equals_single_update(kind, workers):
    cfg = ({**tiny_pt_config(), "embd_dropout": 0.0, "attn_dropout": 0.0, "resid_dropout": 0.0}
           if kind == "pt" else {"obs_dim": OBS, "act_dim": ACT})
    models = [build_model(kind, cfg, generator=torch.Generator().manual_seed(0)).train() for _ in range(2)]
    opts = [make_optimizer(m, TrainConfig.for_model(kind)) for m in models]
    batch = _batch()
    # One update: the loss, scores and gradients (left in .grad) must agree; parameters after Adam are
    # not compared, since Adam turns float noise on exact-zero-gradient entries into lr-sized steps.
    # Those entries (e.g. the output bias) are float noise of ~1e-8 either way: absolute floor 1e-6.
    l1, a0, a1 = optimizer_step(models[0], opts[0], batch, 1e-3)
    l2, b0, b1 = optimizer_step(models[1], opts[1], batch, 1e-3, workers=workers)
    assert l2 == pytest.approx(l1, rel=1e-6, abs=1e-7)
    torch.testing.assert_close(b0, a0, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(b1, a1, rtol=1e-6, atol=1e-7)
    for (name, p), q in zip(models[0].named_parameters(), models[1].parameters()):
        assert (p.grad is None) == (q.grad is None), name
        if p.grad is not None:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=max(1e-6 * float(p.grad.abs().max()), 1e-6),
                                       msg=name)


def test_workers_must_be_positive():
    with pytest.raises(ConfigError, match="workers"):
        TrainConfig(workers=0)


def test_fast_bf16_update_with_workers_equals_one_worker():
    """The benchmarked combination (fast attention, bf16, workers=2) is the same update as workers=1,
    up to bf16 rounding of the half-batches."""
    cfg = {**tiny_pt_config(), "embd_dropout": 0.0, "attn_dropout": 0.0, "resid_dropout": 0.0, "attention": "fast"}
    models = [build_model("pt", cfg, generator=torch.Generator().manual_seed(0)).train() for _ in range(2)]
    opts = [make_optimizer(m, TrainConfig.for_model("pt")) for m in models]
    batch = _batch()
    l1, a0, a1 = optimizer_step(models[0], opts[0], batch, 1e-3, precision="bf16")
    l2, b0, b1 = optimizer_step(models[1], opts[1], batch, 1e-3, precision="bf16", workers=2)
    assert l2 == pytest.approx(l1, rel=1e-2)
    torch.testing.assert_close(b0, a0, rtol=2e-2, atol=2e-2)
    torch.testing.assert_close(b1, a1, rtol=2e-2, atol=2e-2)
    fp32 = build_model("pt", cfg, generator=torch.Generator().manual_seed(0)).train()
    l32, _, _ = optimizer_step(fp32, make_optimizer(fp32, TrainConfig.for_model("pt")), batch, 1e-3)
    assert l1 != l32 and l1 == pytest.approx(l32, rel=5e-2)  # bf16 really ran, and stayed close to fp32
    for (name, p), q in zip(models[0].named_parameters(), models[1].parameters()):
        if p.grad is not None:
            scale = float(p.grad.abs().max())
            torch.testing.assert_close(q.grad, p.grad, rtol=5e-2, atol=max(5e-2 * scale, 1e-5), msg=name)

"""The trainer's schedule and optimiser against golden `optim` (3 official AdamW steps of pt_small)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from ptrl.training import TrainConfig, make_optimizer, make_schedule, optimizer_step
from ptrl.training.schedule import WarmupCosine, official_warmup_steps
from ptrl.training.step import PairBatch


@pytest.fixture(scope="module")
def optim(golden_dir):
    arrays = dict(np.load(golden_dir / "optim.npz"))
    meta = json.loads((golden_dir / "optim.json").read_text())
    return arrays, meta


@pytest.mark.parametrize("name", ["N100_B256_E50", "N500_B256_E50"])
def test_schedule_matches_official_at_every_step(optim, name):
    arrays, _ = optim
    g = {k.split("/")[-1]: arrays[f"schedule/{name}/{k.split('/')[-1]}"] for k in arrays if k.startswith(f"schedule/{name}/")}
    n_queries = int(name.split("_")[0][1:])
    epochs = int(name.split("_E")[1])
    cfg = TrainConfig.for_model("pt", epochs=epochs)
    # the official interval int(N/B)+1 equals ceil(N/B) here (B does not divide N)
    num_batches = math.ceil(n_queries / 256)
    assert num_batches == int(g["interval"])
    sched = make_schedule(cfg, epochs, num_batches)
    assert isinstance(sched, WarmupCosine)
    assert sched.warmup_steps == int(g["warmup_steps"]) == official_warmup_steps(epochs, num_batches, 0.1)
    assert sched.total_steps == int(g["total_steps"])
    ours = np.array([sched(int(k)) for k in g["count"]])
    np.testing.assert_allclose(ours, g["lr"], rtol=1e-6, atol=0)
    assert sched(0) == pytest.approx(1e-4) and sched(sched.warmup_steps) == pytest.approx(1e-3)
    assert sched(sched.total_steps) == pytest.approx(1e-4)


def _strip(arrays, prefix):
    return {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix + "params/")}


def test_three_optimizer_steps_match_official(optim, device):
    from ptrl.models import flax_gradients, from_flax

    arrays, meta = optim
    config = meta["config"]
    assert config["resid_pdrop"] == config["attn_pdrop"] == config["embd_pdrop"] == 0.0
    model = from_flax("pt", _strip(arrays, "init/"), config).to(device).train()  # training=True path, dropout 0
    cfg = TrainConfig.for_model("pt", epochs=50)
    opt = make_optimizer(model, cfg)
    sched = make_schedule(cfg, epochs=50, num_batches=1)  # schedule/N100_B256_E50: interval 1
    assert (sched.warmup_steps, sched.total_steps) == (config["warmup_steps"], config["total_steps"])
    f = lambda k: torch.from_numpy(arrays[k])  # noqa: E731
    batch = PairBatch(f("states"), f("actions"), f("timesteps").long(), f("states_2"), f("actions_2"),
                      f("timesteps_2").long(), f("labels")[:, 1].clone()).to(device)
    exact_zero = meta["exact_zero_gradient_entries"]["nomask"]
    # positions of the exact-zero entries in torch layout: mark them NaN in Flax layout and map through
    marked = {k: v.copy() for k, v in _strip(arrays, "init/").items()}
    for key, (lo, hi) in exact_zero.items():
        marked[key][..., lo:hi] = np.nan
    skip = {k: torch.isnan(v) for k, v in from_flax("pt", marked, config).state_dict().items()}
    assert sum(int(m.sum()) for m in skip.values()) == sum(hi - lo for lo, hi in exact_zero.values())

    for n in (1, 2, 3):
        lr = sched(n - 1)  # update n uses lr[n-1]
        assert lr == pytest.approx(float(arrays[f"step{n}/lr"]), rel=1e-5)
        loss, _, _ = optimizer_step(model, opt, batch, lr)
        assert loss == pytest.approx(float(arrays[f"step{n}/loss"]), abs=1e-5)
        grads = flax_gradients(model)
        for key, ref in _strip(arrays, f"step{n}/grad/").items():
            ours = grads[key]
            tol = 1e-4 * max(float(np.abs(ref).max()), 1e-12)
            if key in exact_zero:
                lo, hi = exact_zero[key]
                np.testing.assert_allclose(ours[..., lo:hi], ref[..., lo:hi], atol=1e-6, rtol=0, err_msg=key)
                ours, ref = np.delete(ours, np.s_[lo:hi], -1), np.delete(ref, np.s_[lo:hi], -1)
            np.testing.assert_allclose(ours, ref, atol=tol, rtol=0, err_msg=f"step{n} grad {key}")
        want = from_flax("pt", _strip(arrays, f"step{n}/"), config).state_dict()
        worst = 0.0
        for name, p in model.state_dict().items():
            keep = ~skip[name]
            diff = (p.cpu() - want[name]).abs()[keep]
            worst = max(worst, float(diff.max()) if diff.numel() else 0.0)
        assert worst < 1e-5, f"step{n}: params differ by {worst:.3g} away from the exact-zero entries"

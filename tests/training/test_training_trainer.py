"""The training loop end to end on tiny data: learning, splits, logs, checkpoints, resume checks."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from training_fixtures import ACT, OBS, H, tiny_dataset, tiny_prefs, tiny_pt_config

import ptrl.checkpoint as ckpt
from ptrl.errors import CheckpointError, ConfigError, DataError
from ptrl.models import build_model
from ptrl.training import TrainConfig, presets, train_reward_model
from ptrl.training.step import split_indices
from ptrl.training.trainer import RewardTrainer


@pytest.fixture(scope="module")
def data():
    ds = tiny_dataset()
    return ds, tiny_prefs(ds)


def _mr(seed=0):
    return build_model("mr", {"obs_dim": OBS, "act_dim": ACT, "hidden": (16, 16)},
                       generator=torch.Generator().manual_seed(seed))


def _cfg(**kw):
    base = dict(batch_size=16, epochs=10, eval_every=2, progress=False, lr=3e-3)
    return TrainConfig.for_model("mr", **{**base, **kw})


def test_mr_learns_and_writes_logs_and_checkpoints(data, tmp_path):
    ds, prefs = data
    res = train_reward_model(_mr(), prefs, ds, _cfg(epochs=30), tmp_path, seed=0)
    epochs_logged = [r["epoch"] for r in res.history]
    assert epochs_logged == [0, *range(2, 31, 2)]  # epoch 0 before training, then every 2
    # 60 queries − 2 skipped = 58; int(5.8) = 5 held out → 53 train → ceil(53/16) = 4 batches per epoch
    assert res.steps == 30 * 4 and res.history[0]["val_n"] == 5
    assert res.final_metrics["val_accuracy"] >= 0.8
    assert res.final_metrics["val_loss"] < res.history[0]["val_loss"]
    for key in ("lr", "val_ece", "steps_per_s", "train_loss", "train_accuracy"):
        assert np.isfinite(res.final_metrics[key]), key
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == epochs_logged
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [int(r["epoch"]) for r in rows] == epochs_logged
    # best = the first epoch > 0 whose val loss beat the best so far by more than min_delta
    assert res.best_checkpoint == tmp_path / "best" and res.best_epoch is not None
    best = min((r for r in res.history if r["is_best"]), key=lambda r: r["val_loss"])
    assert res.best_epoch == best["epoch"]
    info = ckpt.read_model_info(res.best_checkpoint)
    assert info["kind"] == "mr" and info["obs_dim"] == OBS and info["act_dim"] == ACT
    assert info["dataset_fingerprint"] == ds.fingerprint
    assert info["preferences"]["teacher"] == "oracle" and info["preferences"]["num_used"] == 58
    assert info["train_config"]["lr"] == 3e-3 and info["epoch"] == res.best_epoch
    assert info["ptrl_version"] and info["torch_version"] == torch.__version__


def test_train_config_selects_official_validation_subset():
    cfg = TrainConfig(validation="train_tail")
    tr, va = split_indices(100, cfg, np.random.default_rng(0))
    assert np.array_equal(tr, np.arange(100)) and np.array_equal(va, np.arange(90, 100))
    tr, va = split_indices(100, TrainConfig(), np.random.default_rng(0))
    assert len(va) == 10 and len(tr) == 90 and not set(tr) & set(va)
    tr2, va2 = split_indices(100, TrainConfig(), np.random.default_rng(0))
    assert np.array_equal(va, va2)


def test_heldout_pairs_are_never_trained_on(data, tmp_path):
    ds, prefs = data
    t = RewardTrainer(_mr(), prefs, ds, _cfg(), tmp_path, seed=3)
    split = set(t.query_index[t.train_idx]) & set(t.query_index[t.val_idx])
    assert not split and len(t.train_idx) + len(t.val_idx) == int(prefs.valid.sum())
    # actions are clipped to ±0.999 like the official main
    assert float(t.pairs.actions_0.abs().max()) <= 0.999 + 1e-7


def test_pt_checkpoint_round_trip_needs_nothing_else(data, tmp_path):
    ds, prefs = data
    model = build_model("pt", tiny_pt_config(), generator=torch.Generator().manual_seed(0))
    res = train_reward_model(model, prefs, ds, TrainConfig(batch_size=16, epochs=3, eval_every=1, progress=False),
                             tmp_path, seed=0)
    loaded = ckpt.load_reward_model(res.final_checkpoint)
    assert type(loaded) is type(model) and not loaded.training
    for (k, a), (k2, b) in zip(res.model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    x = torch.randn(2, H, OBS), torch.randn(2, H, ACT), torch.arange(1, H + 1).repeat(2, 1)
    res.model.eval()
    assert torch.equal(res.model(*x).score, loaded(*x).score)
    assert ckpt.read_model_info(res.final_checkpoint)["config"]["embed_dim"] == 16


def test_load_reward_model_errors(tmp_path):
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        ckpt.load_reward_model(tmp_path / "nope")
    folder = ckpt.save_reward_model(tmp_path / "m", _mr())
    (folder / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="does not match model.json"):
        ckpt.load_reward_model(folder)
    folder = ckpt.save_reward_model(tmp_path / "m2", _mr())
    info = json.loads((folder / "model.json").read_text())
    info["config"]["hidden"] = [32, 32]
    (folder / "model.json").write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match="weights do not fit"):
        ckpt.load_reward_model(folder)
    (folder / "model.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        ckpt.load_reward_model(folder)
    (folder / "model.json").unlink()
    with pytest.raises(CheckpointError, match="model.json is missing"):
        ckpt.load_reward_model(folder)
    folder = ckpt.save_reward_model(tmp_path / "m3", _mr())
    info = json.loads((folder / "model.json").read_text())
    info["kind"] = "gpt5"
    (folder / "model.json").write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match="cannot rebuild"):
        ckpt.load_reward_model(folder)


def test_resume_of_finished_run_is_a_no_op_and_foreign_state_is_refused(data, tmp_path):
    ds, prefs = data
    a = train_reward_model(_mr(), prefs, ds, _cfg(epochs=4), tmp_path, seed=0)
    b = train_reward_model(_mr(seed=9), prefs, ds, _cfg(epochs=4), tmp_path, seed=0)  # resumes: done
    assert b.resumed_from_step == a.steps
    for p, q in zip(a.model.parameters(), b.model.parameters()):
        assert torch.equal(p, q)
    with pytest.raises(CheckpointError, match="different run") as exc:
        train_reward_model(_mr(), prefs, ds, _cfg(epochs=4), tmp_path, seed=1)
    assert "field 'seed'" in str(exc.value)
    with pytest.raises(CheckpointError, match=r"field 'config.lr': .*found 0.003; expected 0.001"):
        train_reward_model(_mr(), prefs, ds, _cfg(epochs=4, lr=1e-3), tmp_path, seed=0)
    c = train_reward_model(_mr(), prefs, ds, _cfg(epochs=4), tmp_path, seed=1, resume=False)
    assert c.resumed_from_step is None


def test_bad_inputs_raise_clear_errors(data, tmp_path):
    ds, prefs = data
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ConfigError, match="unknown preset"):
        presets.get_preset("pt", "gpu-farm")
    skipped = type(prefs)(prefs.starts_0, prefs.starts_1, prefs.segment_length, np.full(len(prefs), -1.0))
    with pytest.raises(DataError, match="every query of the preference set is skipped"):
        train_reward_model(_mr(), skipped, ds, _cfg(), tmp_path, seed=0)
    other = tiny_dataset(seed=5)
    with pytest.raises(DataError, match="labelled on a different dataset"):
        train_reward_model(_mr(), prefs, other, _cfg(), tmp_path, seed=0)


def test_schedule_resolves_max_steps_to_whole_epochs(data, tmp_path):
    ds, prefs = data
    t = RewardTrainer(_mr(), prefs, ds, _cfg(max_steps=10), tmp_path, seed=0)
    assert t.num_batches == 4 and t.epochs == 3 and t.total_steps == 12


def test_presets_build_every_model():
    for kind in presets.KINDS:
        for name in presets.preset_names():
            p = presets.get_preset(kind, name)
            m = p.build(11, 3, generator=torch.Generator().manual_seed(0))
            assert m.kind == kind and m.config.obs_dim == 11
    paper = presets.get_preset("pt", "paper").train
    assert (paper.beta2, paper.lr_peak, paper.warmup_fraction, paper.max_steps) == (0.99, 1e-4, 0.05, 10_000)


def test_paper_preset_schedule_is_documented_one():
    from ptrl.training import make_schedule
    from ptrl.training.optim import batches_per_epoch, resolve_epochs

    cfg = presets.get_preset("pt", "paper").train
    nb = batches_per_epoch(900, cfg.batch_size)
    epochs = resolve_epochs(cfg, 900)
    s = make_schedule(cfg, epochs, nb)
    assert (nb, epochs, s.warmup_steps, s.total_steps) == (4, 2500, 500, 10_000)
    assert s(0) == pytest.approx(1e-5) and s(500) == pytest.approx(1e-4) and s(10_000) == pytest.approx(1e-5)
    assert s(5250) == pytest.approx(5.5e-5)


def test_best_falls_back_to_final_when_nothing_beats_epoch_0(data, tmp_path):
    ds, prefs = data
    res = train_reward_model(_mr(), prefs, ds, _cfg(epochs=2, lr=1e-9, eval_every=1), tmp_path, seed=0)
    assert res.best_epoch is None and res.best_checkpoint == res.final_checkpoint
    assert not (tmp_path / "best").exists()
    assert not any(r["is_best"] for r in res.history)

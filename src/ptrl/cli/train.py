"""`ptrl train-reward`: fit a PT / MR / NMR reward model to a preference file."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from ptrl.cli import options as opt
from ptrl.configfile import parse_override
from ptrl.errors import ConfigError


def register(app: typer.Typer) -> None:
    app.command("train-reward")(train_reward)


def train_reward(
    model: Annotated[
        str,
        typer.Option(
            "--model",
            "-m",
            help="Reward model: pt (Preference Transformer), mr (Markovian MLP) or nmr (non-Markovian LSTM).",
        ),
    ],
    dataset: Annotated[
        Path,
        typer.Option(
            "--dataset",
            "-d",
            help="Trajectory dataset the preferences index: .npz (ptrl), .hdf5 (D4RL layout) or a Minari folder.",
        ),
    ],
    prefs: Annotated[
        Path,
        typer.Option("--prefs", "-p", help="Preference file (.npz written by ptrl's teachers or the labelling app)."),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            "-o",
            help="Run folder: best/ and final/ checkpoints, metrics.jsonl/csv, "
            "state/ for resuming. Re-running with the same folder resumes.",
        ),
    ],
    preset: Annotated[
        str,
        typer.Option(
            help="Sizes and optimiser: 'paper' (paper App. C: d 256, 1 layer, 4 heads, "
            "10k steps), 'official' (the official code's README run) or 'cpu' "
            "(small, minutes on 2 cores)."
        ),
    ] = "cpu",
    seed: Annotated[int, typer.Option(help="Seed of the model init, validation split, shuffling and dropout.")] = 0,
    epochs: Annotated[
        int, typer.Option(help="Number of passes over the training pairs (overrides the preset's step budget).")
    ] = None,
    max_steps: Annotated[
        int, typer.Option("--max-steps", help="Optimiser updates (rounded up to whole epochs).")
    ] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Query pairs per update (official: 256).")] = None,
    lr: Annotated[
        float, typer.Option(help="Base learning rate (PT: start/end of warmup-cosine; MR/NMR: constant).")
    ] = None,
    eval_every: Annotated[int, typer.Option("--eval-every", help="Evaluate every k epochs (official: 5).")] = None,
    validation: Annotated[
        str,
        typer.Option(
            help="'heldout' (a true 10% split, default) or 'train_tail' "
            "(the official code: last 10% of the training queries)."
        ),
    ] = None,
    precision: Annotated[
        str,
        typer.Option(
            help="'fp32' (default), 'bf16' (CPU autocast for training) or 'auto' (bf16 where the CPU has bf16 units)."
        ),
    ] = None,
    threads: Annotated[int, typer.Option(help="torch threads during training (default: torch's choice).")] = None,
    flatten: Annotated[
        str,
        typer.Option(
            help="Row layout for .hdf5 datasets: none | d4rl-qlearning | "
            "d4rl-qlearning-antmaze (must match how the preferences were made)."
        ),
    ] = "none",
    set_: Annotated[
        list[str],
        typer.Option(
            "--set",
            help="Override one field: model.<field>=<value> or "
            "train.<field>=<value> (TOML values, as `ptrl pipeline --set`), "
            "e.g. --set model.n_layer=2 (repeatable).",
        ),
    ] = [],
    resume: Annotated[bool, typer.Option("--resume/--no-resume", help="Continue an interrupted run in --out.")] = True,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")] = True,
    device: Annotated[str, opt.device(" Every training pair is kept on the device.")] = "auto",
) -> None:
    """Train a reward model on labelled segment pairs and write self-describing checkpoints.

    Example: ptrl train-reward --model pt --dataset hopper.hdf5 --prefs prefs.npz --preset cpu --out runs/pt
    Load the result in Python with ptrl.load_reward_model("runs/pt/best").
    """
    import torch

    from ptrl.data.loaders import load_dataset
    from ptrl.data.preferences import PreferenceSet
    from ptrl.device import resolve_device
    from ptrl.training import presets, train_reward_model

    resolve_device(device)  # a bad spelling or a missing GPU fails before any data is read
    p = presets.get_preset(model, preset)
    model_over, train_over = _parse_sets(set_)
    flags = {
        "epochs": epochs,
        "max_steps": max_steps,
        "batch_size": batch_size,
        "lr": lr,
        "eval_every": eval_every,
        "validation": validation,
        "precision": precision,
        "num_threads": threads,
        "device": device,
    }
    train_over.update({k: v for k, v in flags.items() if v is not None})
    if epochs is not None and max_steps is None:
        train_over["max_steps"] = None  # an explicit epoch count replaces the preset's step budget
    train_over["progress"] = progress
    known = {f.name for f in dataclasses.fields(p.train)}
    bad = sorted(set(train_over) - known)
    if bad:
        raise ConfigError("unknown training option", field=f"train.{bad[0]}", expected=f"one of {sorted(known)}")
    cfg = p.train.replace(**train_over)

    kwargs = {"flatten": flatten} if dataset.suffix.lower() in (".hdf5", ".h5") else {}
    ds = load_dataset(dataset, **kwargs)
    pset = PreferenceSet.load(prefs, dataset=ds)
    net = p.build(ds.observation_dim, ds.action_dim, generator=torch.Generator().manual_seed(seed), **model_over)
    t0 = time.perf_counter()
    res = train_reward_model(net, pset, ds, cfg, out, seed=seed, resume=resume)
    typer.echo(
        json.dumps(
            {
                "best_checkpoint": str(res.best_checkpoint),
                "final_checkpoint": str(res.final_checkpoint),
                "best_epoch": res.best_epoch,
                "steps": res.steps,
                "epochs": res.epochs,
                "val_accuracy_best": res.best_metrics.get("val_accuracy"),
                "val_loss_best": res.best_metrics.get("val_loss"),
                "val_accuracy_final": res.final_metrics.get("val_accuracy"),
                "wall_s": round(time.perf_counter() - t0, 1),
            }
        )
    )


def _parse_sets(items: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """`--set model.n_layer=2` / `--set train.lr=3e-4`: the same TOML value grammar as `ptrl pipeline --set`."""
    model: dict[str, Any] = {}
    train: dict[str, Any] = {}
    for item in items:
        parts, value = parse_override(item)
        if len(parts) != 2 or parts[0] not in ("model", "train") or not parts[1]:
            raise ConfigError(
                "bad --set", field="--set", found=item, expected="model.<field>=<value> or train.<field>=<value>"
            )
        if isinstance(value, list):
            value = tuple(value)
        (model if parts[0] == "model" else train)[parts[1]] = value
    return model, train

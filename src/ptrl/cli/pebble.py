"""`ptrl pebble`: online preference-based RL (PEBBLE) with PT rewards, e.g. the Hopper backflip."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ptrl.cli import options as opt


def register(app: typer.Typer) -> None:
    @app.command("pebble")
    def pebble(
        out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Run folder (created; an existing one is resumed from its checkpoint).")] = None,
        run_dir: Annotated[Optional[Path], opt.old("--run-dir")] = None,
        task: Annotated[str, typer.Option(help="ptrl task name (hopper for the backflip).")] = "hopper",
        teacher: Annotated[str, typer.Option(help="Scripted teacher spec (backflip, oracle, hopper-human, "
                                                  "stochastic:beta=1, ...) or 'human' for the labelling app.")] = "backflip",
        preset: Annotated[str, typer.Option(help="paper (the paper's 10k/10k/100-query schedule, 3-layer PT), "
                                                 "small (~10 min on a 2-core CPU) or tiny (seconds, smoke test).")] = "small",
        total_steps: Annotated[Optional[int], typer.Option(help="Override: environment steps in all.")] = None,
        seed_steps: Annotated[Optional[int], typer.Option(help="Override: random-action steps at the start.")] = None,
        unsup_steps: Annotated[Optional[int], typer.Option(help="Override: entropy pre-training steps after them "
                                                                "(first feedback at seed + unsup steps).")] = None,
        feedback_every: Annotated[Optional[int], typer.Option(help="Override: steps between feedback stages.")] = None,
        num_queries: Annotated[Optional[int], typer.Option(help="Override: queries per stage.")] = None,
        max_feedback: Annotated[Optional[int], typer.Option(help="Override: labels in all (no stage after this).")] = None,
        segment_length: Annotated[Optional[int], typer.Option(help="Override: segment length H.")] = None,
        episode_steps: Annotated[Optional[int], typer.Option(help="Override: episode length.")] = None,
        reward_model: Annotated[Optional[str], typer.Option(help="Override: pt, mr or nmr.")] = None,
        sampler: Annotated[Optional[str], typer.Option(help="Override: uniform, disagreement or entropy.")] = None,
        ensemble_size: Annotated[Optional[int], typer.Option(help="Override: reward models in the ensemble.")] = None,
        query_recent_steps: Annotated[Optional[int], typer.Option(help="Draw query segments only from the most recent N transitions.")] = None,
        reward_epochs: Annotated[Optional[int], typer.Option(help="Override: epochs per stage.")] = None,
        criterion: Annotated[Optional[str], typer.Option(help="Teacher whose criterion the report tracks "
                                                              "(default: the teacher; backflip for humans).")] = None,
        seed: Annotated[int, typer.Option(help="Seed of everything (env, agent, queries, models).")] = 0,
        db: Annotated[Optional[str], typer.Option(help="Human teacher: labelling database URL "
                                                       "(default: sqlite in the run folder).")] = None,
        host: Annotated[str, typer.Option(help="Human teacher: address the app listens on.")] = "127.0.0.1",
        port: Annotated[int, typer.Option(help="Human teacher: port of the app.")] = 8000,
        label_timeout: Annotated[float, typer.Option(help="Human teacher: seconds to wait for one batch.")] = 7 * 24 * 3600.0,
        video: Annotated[bool, typer.Option("--video/--no-video", help="Render the final policy into the report.")] = True,
        report_only: Annotated[bool, typer.Option(help="Only (re)write report.md of an existing run.")] = False,
        device: Annotated[str, opt.device(" SAC and the reward models; the environment steps on the CPU.")] = "auto",
    ) -> None:
        """Train SAC with PEBBLE: entropy pre-training, then query → label → train PT → relabel the buffer.

        Example (the paper's backflip at a size this machine runs):
            ptrl pebble --task hopper --teacher backflip --preset small --out runs/backflip
        Humans instead of the script: --teacher human (the app starts on --port and prints login links;
        training waits for each batch). Killed runs resume when started again with the same --out.
        """
        run_dir = opt.prefer(out, run_dir, "--run-dir", "--out/-o")
        if run_dir is None:
            raise typer.BadParameter("missing --out/-o (the run folder)")
        from ptrl.analysis.pebble_report import write_report
        from ptrl.label.teacher import make_app_teacher
        from ptrl.rl.pebble import pebble_preset, run_pebble

        if report_only:
            typer.echo(str(write_report(run_dir, video=video, log=typer.echo)))
            return
        overrides = {k: v for k, v in dict(total_steps=total_steps, seed_steps=seed_steps, unsup_steps=unsup_steps,
                                           feedback_every=feedback_every,
                                           num_queries=num_queries, max_feedback=max_feedback,
                                           segment_length=segment_length, episode_steps=episode_steps,
                                           reward_model=reward_model, sampler=sampler, ensemble_size=ensemble_size,
                                           query_recent_steps=query_recent_steps,
                                           reward_epochs=reward_epochs, criterion=criterion).items() if v is not None}
        if reward_model is not None and reward_model != "pt":
            overrides["model"] = {}
        cfg = pebble_preset(preset, task=task, teacher=teacher, seed=seed, video=video, progress=True, device=device,
                            **overrides)
        human = None
        if teacher == "human":
            human = make_app_teacher(run_dir, task, criterion=criterion, db=db, host=host, port=port,
                                     timeout_s=label_timeout, log=typer.echo)
        result = run_pebble(cfg, run_dir, teacher=human, log=typer.echo)
        report = write_report(run_dir, video=video, log=typer.echo)
        typer.echo(f"{result['env_steps']} steps, {result['stages']} stages, {result['labels']} labels, "
                   f"{result['wall_s']} s; report: {report}")

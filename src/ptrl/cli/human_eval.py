"""`ptrl evaluate-humans RUN_DIR`: people (or a scripted judge) compare the trained agents' rollouts."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

INSTRUCTIONS = """Two agents try the same task, each in its own video, started from the same state.
Pick the agent that does the task better. If they are about as good, press "equal".
If both fail, skip: the comparison then counts for neither."""


def register(app: typer.Typer) -> None:
    app.command("evaluate-humans")(evaluate_humans)


def evaluate_humans(
    run_dir: Annotated[Path, typer.Argument(help="A finished `ptrl pipeline` run folder.")],
    methods: Annotated[str, typer.Option(help="Comma-separated methods to compare, every pair (pt,mr,nmr).")] = "pt,mr,nmr",
    rollouts: Annotated[int, typer.Option(help="Rollouts per (method, seed); the paper: 5 × 8 seeds = 40 sets.")] = 5,
    horizon: Annotated[int, typer.Option(help="Steps shown per rollout (an earlier fall is held still).")] = 200,
    judge: Annotated[Optional[str], typer.Option(help="Answer with a scripted judge instead of people "
                                                      "(e.g. hopper-human: the task's human-like criterion).")] = None,
    serve: Annotated[bool, typer.Option("--serve", help="Serve the comparisons to people in the labelling app.")] = False,
    collect: Annotated[bool, typer.Option("--collect", help="Read people's answers from --db and write the results.")] = False,
    db: Annotated[Optional[str], typer.Option(help="Labelling database (default: sqlite in RUN_DIR/human-eval/).")] = None,
    host: Annotated[str, typer.Option(help="--serve: address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="--serve: TCP port.")] = 8000,
    seed: Annotated[int, typer.Option(help="Seed of the left/right order.")] = 0,
) -> None:
    """Render rollouts of each method's agents, pair them (anonymised, random sides), and get judgements.

    Results (win rate of each method against each other, 95 % interval) land in
    RUN_DIR/human-eval/results.csv and results.png, and the run's report shows them."""
    import numpy as np

    from ptrl.analysis.human_eval import FOLDER, build_comparisons, win_rates, write_results
    from ptrl.errors import ConfigError

    if sum(map(bool, (judge, serve, collect))) != 1:
        raise ConfigError("say how the comparisons are answered", field="--judge/--serve/--collect",
                          expected="exactly one of --judge SPEC, --serve, --collect")
    folder = run_dir / FOLDER
    db = db or f"sqlite:///{folder / 'labels.db'}"
    names = [m.strip() for m in methods.split(",") if m.strip()]
    comps = build_comparisons(run_dir, names, rollouts=rollouts, horizon=horizon, seed=seed)
    data, queries = comps.save(folder)
    typer.echo(f"{len(comps.sides)} comparisons of {', '.join(names)} ({len(comps.rollouts)} rollouts) in {folder}")
    if serve:
        from ptrl.label.server import ServeConfig
        from ptrl.label.server import serve as run_server

        (folder / "instructions.txt").write_text(INSTRUCTIONS)
        run_server(ServeConfig(dataset=data, queries=queries, prefs_out=folder / "labels.npz", db=db, host=host,
                               port=port, project=f"agents-{run_dir.name}", instructions=folder / "instructions.txt",
                               task=comps.dataset.metadata.get("task", "hopper")))
        return
    if judge:
        from ptrl.teachers import make_teacher

        labels = make_teacher(judge).label(comps.dataset, comps.queries, np.random.default_rng(seed))
        who = judge
    else:
        from ptrl.label.server import export_project

        labels = export_project(db, folder / "labels.npz", project=f"agents-{run_dir.name}")
        who = "human"
    rows = win_rates(comps, labels)
    csv_path, png = write_results(folder, rows, who)
    for r in rows:
        typer.echo(f"{r['method_a']} vs {r['method_b']}: {r['method_a']} wins {100 * r['a_win_rate']:.0f} % "
                   f"[{100 * r['ci95_low']:.0f}, {100 * r['ci95_high']:.0f}] of {r['judged']} "
                   f"({r['skipped']} skipped)")
    typer.echo(f"results: {csv_path}, {png}")

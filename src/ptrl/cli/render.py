"""`ptrl render`: MP4 videos of stored dataset segments (MuJoCo state restored frame by frame)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ptrl.cli import options as opt


def register(app: typer.Typer) -> None:
    render_app = typer.Typer(help="Render dataset segments as browser-playable H.264 MP4 (needs qpos/qvel in "
                                  "the dataset; without them `plot` draws the observations instead).",
                             no_args_is_help=True)
    render_app.command("segment")(segment)
    render_app.command("pair")(pair)
    render_app.command("plot")(plot)
    app.add_typer(render_app, name="render")


def _load(dataset: Path):
    from ptrl.data.loaders import load_dataset

    return load_dataset(dataset)


def segment(
    dataset: Annotated[Path, typer.Option("--dataset", "-d", help="Dataset (.hdf5 D4RL layout with infos/qpos, or ptrl .npz).")],
    start: Annotated[int, typer.Option(help="First row of the segment.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .mp4.")],
    segment_length: Annotated[int, typer.Option("--segment-length", help="Number of frames (rows).")] = 100,
    length: Annotated[Optional[int], opt.old("--length")] = None,
    task: Annotated[str, typer.Option(help="ptrl task whose model renders the state.")] = "hopper",
    size: Annotated[int, typer.Option(help="Width = height in pixels.")] = 480,
    fps: Annotated[int, typer.Option(help="Frames per second of the video.")] = 30,
) -> None:
    """Render rows [start, start+length) of a dataset to one MP4."""
    from ptrl.envs.render import render_segment_mp4

    length = opt.prefer(segment_length, length, "--length", "--segment-length")
    path = render_segment_mp4(task, _load(dataset), start, length, out, width=size, height=size, fps=fps)
    typer.echo(str(path))


def pair(
    dataset: Annotated[Path, typer.Option("--dataset", "-d", help="Dataset (.hdf5 D4RL layout with infos/qpos, or ptrl .npz).")],
    start0: Annotated[int, typer.Option(help="First row of the left segment (σ⁰).")],
    start1: Annotated[int, typer.Option(help="First row of the right segment (σ¹).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .mp4.")],
    segment_length: Annotated[int, typer.Option("--segment-length", help="Frames per segment.")] = 100,
    length: Annotated[Optional[int], opt.old("--length")] = None,
    task: Annotated[str, typer.Option(help="ptrl task whose model renders the state.")] = "hopper",
    size: Annotated[int, typer.Option(help="Width = height of each half in pixels.")] = 480,
    labels: Annotated[Optional[str], typer.Option(help="Comma-separated labels burnt into the halves, e.g. 'A,B'.")] = "A,B",
) -> None:
    """Render two segments side by side (left σ⁰, right σ¹) into one MP4."""
    from ptrl.envs.render import render_pair_mp4

    length = opt.prefer(segment_length, length, "--length", "--segment-length")
    lab = None if not labels else tuple(labels.split(",", 1))
    typer.echo(str(render_pair_mp4(task, _load(dataset), start0, start1, length, out, width=size, height=size,
                                   labels=lab)))


def plot(
    dataset: Annotated[Path, typer.Option("--dataset", "-d", help="Any dataset (qpos/qvel not needed).")],
    start: Annotated[int, typer.Option(help="First row of the segment.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .png.")],
    segment_length: Annotated[int, typer.Option("--segment-length", help="Number of rows.")] = 100,
    length: Annotated[Optional[int], opt.old("--length")] = None,
) -> None:
    """Plot a segment's observations and rewards over time (the fallback when no state is stored)."""
    from ptrl.envs.render import plot_segment_png

    length = opt.prefer(segment_length, length, "--length", "--segment-length")
    typer.echo(str(plot_segment_png(_load(dataset), start, length, out)))

"""Option spellings every command shares, and the deprecation path of the old ones.

One convention: `--out/-o` for what a command writes, `--dataset/-d` for the dataset it reads,
`--segment-length` for H and `--num-queries` for M. Old spellings (`--length`, `--num`, `--run-dir`,
a positional DATASET) still work for one release and print a one-line deprecation notice.
"""

from __future__ import annotations

from typing import Any

import typer


def out(help: str) -> Any:  # noqa: A002
    """`Annotated[Path, out("...")]`: what the command writes."""
    return typer.Option("--out", "-o", help=help)


def dataset(help: str) -> Any:  # noqa: A002
    """`Annotated[Path, dataset("...")]`: the dataset the command reads."""
    return typer.Option("--dataset", "-d", help=help)


def segment_length(help: str = "Segment length H (the paper: 100).") -> Any:  # noqa: A002
    return typer.Option("--segment-length", help=help)


def num_queries(help: str) -> Any:  # noqa: A002
    return typer.Option("--num-queries", help=help)


def device(default_note: str = "") -> Any:
    """`Annotated[str, device()]`: where the command computes (`ptrl.device`)."""
    return typer.Option("--device", help=f"auto (CUDA when present, else CPU), cpu, cuda or cuda:N.{default_note}")


def old(name: str) -> Any:
    """A hidden option under a deprecated name (give it the default None); pass its value through `prefer`."""
    return typer.Option(name, hidden=True)


def prefer(new_value: Any, old_value: Any, old_name: str, new_name: str) -> Any:
    """`new_value`, unless the deprecated spelling was given: then its value, with a notice on stderr."""
    if old_value is None:
        return new_value
    typer.secho(
        f"note: {old_name} is deprecated and will be removed in the next release; use {new_name}",
        err=True,
        fg=typer.colors.YELLOW,
    )
    return old_value

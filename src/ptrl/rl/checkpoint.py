"""The checkpoint of an online run: `buffer.npz` and `state.pt` in one folder (SAC and PEBBLE).

The buffer is written first, then `state.pt`, which names the buffer's size. A crash between the two
leaves the previous `state.pt` beside a newer, longer buffer: loading cuts the buffer back to the size
the state names (the rows match, since the buffer is append-only). A buffer shorter than that is refused.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ptrl.errors import CheckpointError
from ptrl.io import atomic_path
from ptrl.rl.buffer import ReplayBuffer

STATE_FILE, BUFFER_FILE = "state.pt", "buffer.npz"


def save_run_checkpoint(folder: str | Path, buffer: ReplayBuffer, state: dict[str, Any]) -> None:
    """Buffer first, then `state` (plus the buffer size) as state.pt, each written atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    buffer.save(folder / BUFFER_FILE)
    with atomic_path(folder / STATE_FILE) as tmp:
        torch.save({**state, "buffer_size": buffer.size}, tmp)


def load_run_checkpoint(folder: str | Path, what: str) -> tuple[dict[str, Any], ReplayBuffer]:
    """(the saved state dict, the buffer cut to the size the state names); `what` names the run kind in errors."""
    folder = Path(folder)
    try:
        state = torch.load(folder / STATE_FILE, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise CheckpointError(f"cannot read {what} checkpoint ({exc})", file=folder / STATE_FILE) from exc
    buffer = ReplayBuffer.load(folder / BUFFER_FILE)
    n = int(state["buffer_size"])
    if buffer.size < n:
        raise CheckpointError("replay buffer is shorter than the checkpoint says", file=folder / BUFFER_FILE,
                              field="buffer_size", found=buffer.size, expected=n)
    if buffer.size > n:  # a newer buffer.npz beside an older state.pt: drop the newer rows
        buffer.truncate(n)
    return state, buffer

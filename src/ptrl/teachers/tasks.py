"""What online runs know about a task beyond its reward: the criterion they track by default and the
per-episode statistics they log (PEBBLE's Hopper runs count backward rotations and landings)."""
from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ptrl.teachers.backflip import full_rotations, rotations, torso_angle_and_height, upright

EpisodeStats = Callable[[Mapping[str, np.ndarray]], dict[str, Any]]


def rotation_stats(segment: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Backward (and any-direction) rotations of an episode, full backward turns, landed upright."""
    angle, height = torso_angle_and_height(segment)
    return {"rotations": round(rotations(angle, "back"), 4), "rotations_any": round(rotations(angle, "any"), 4),
            "full_rotations": full_rotations(angle, "back"), "landed": bool(upright(angle[-1], height[-1]))}


#: task → (default criterion teacher spec, per-episode statistics)
_TASKS: dict[str, tuple[str | None, EpisodeStats | None]] = {
    "hopper": ("backflip", rotation_stats),  # the paper's PEBBLE task (§5.4)
}


def default_criterion(task: str) -> str | None:
    """The teacher spec whose criterion a run on `task` reports when none is named."""
    return _TASKS.get(task, (None, None))[0]


def task_statistics(task: str) -> EpisodeStats | None:
    """Extra per-episode numbers a run on `task` logs (None: only return, length and criterion)."""
    return _TASKS.get(task, (None, None))[1]

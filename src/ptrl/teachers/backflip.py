"""The scripted "backflip" teacher: a non-Markovian criterion on Hopper's torso pitch.

The paper's last experiment (Kim et al. 2023, §5.4) teaches Hopper a double backflip from 300 human
labels. To test that loop without a person, this criterion scores ONE segment from its whole angle
trajectory: how far the torso turned backwards (in full turns) and whether the segment ends with the
hopper upright on its foot. Neither is a sum of per-step rewards: rotations are an unwrapped angle
*difference* and the landing bonus looks only at the last step, conditioned on the turn before it.

Sign convention: Hopper's `rooty` hinge (qpos[2], observation[1]) rotates about +y, so a positive
angle tips the top of the torso forward (+x, the walking direction) and a backflip makes qpos[2]
decrease. `direction="back"` counts only backward turning, `"any"` counts |change|.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ptrl.errors import ConfigError, DataError
from ptrl.teachers.criteria import CriterionTeacher

TWO_PI = 2.0 * math.pi
#: What the labelling app tells humans in the backflip experiment (the same criterion, in words).
BACKFLIP_INSTRUCTIONS = """Teach the hopper a BACKFLIP.
Prefer the clip in which the body turns further round backwards (head going back and down, over the top).
A clip that finishes a full turn and lands upright on its foot beats one that is still spinning or lying down.
Two full backward turns (a double backflip) is the goal; forward falls and standing still are worse.
Choose 'equal' when the two clips are about the same, 'skip' when you cannot tell."""
#: Hopper-v5's healthy torso height (healthy_z_range lower bound): below it the hopper is down.
HOPPER_MIN_HEIGHT = 0.7


def torso_angle_and_height(segment: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(angle (H,), height (H,)) from qpos[:, 2] / qpos[:, 1], else observations[:, 1] / [:, 0]
    (Hopper's observation is qpos[1:] ++ qvel)."""
    qpos = segment.get("qpos")
    if qpos is not None and qpos.shape[-1] >= 3:
        return np.asarray(qpos[:, 2], np.float64), np.asarray(qpos[:, 1], np.float64)
    obs = segment.get("observations")
    if obs is None or obs.shape[-1] < 2:
        raise DataError("the backflip criterion needs Hopper's torso angle", field="qpos/observations",
                        expected="qpos (H, ≥3) or Hopper observations (H, 11)")
    return np.asarray(obs[:, 1], np.float64), np.asarray(obs[:, 0], np.float64)


def rotations(angle: np.ndarray, direction: str = "back") -> float:
    """Turns of the torso between the first and last step: unwrapped angle change / 2π (≥ 0).

    "back": −change (only a backward net turn counts, a forward one gives 0); "any": |change|.
    """
    a = np.unwrap(np.asarray(angle, np.float64))
    change = float(a[-1] - a[0]) if a.size else 0.0
    if direction == "back":
        return max(0.0, -change) / TWO_PI
    if direction == "any":
        return abs(change) / TWO_PI
    raise ConfigError("unknown rotation direction", field="direction", found=repr(direction),
                      expected="'back' or 'any'")


def full_rotations(angle: np.ndarray, direction: str = "back") -> int:
    """Completed turns: floor of `rotations` (what "a double backflip" counts as 2)."""
    return int(math.floor(rotations(angle, direction) + 1e-9))


def upright(angle_end: float, height_end: float, angle_tolerance: float = 0.5,
            min_height: float = HOPPER_MIN_HEIGHT) -> bool:
    """Torso within ±angle_tolerance rad of vertical (angle mod 2π) and high enough off the ground."""
    wrapped = (float(angle_end) + math.pi) % TWO_PI - math.pi  # (−π, π]
    return abs(wrapped) <= angle_tolerance and float(height_end) >= min_height


def backflip_score(segment: Mapping[str, np.ndarray], *, direction: str = "back", landing_bonus: float = 0.5,
                   angle_tolerance: float = 0.5, min_height: float = HOPPER_MIN_HEIGHT,
                   max_rotations: float | None = None) -> float:
    """rotations (continuous, in turns) + landing_bonus · [upright at the last step].

    Continuous turns, not the floor, so that a segment that gets further round is preferred even
    before the first full flip is done; `max_rotations` caps the count (e.g. 2 for "a double
    backflip, no more"). The landing bonus (half a turn by default) makes a finished flip that lands
    beat one that is still spinning or lying down.
    """
    angle, height = torso_angle_and_height(segment)
    turns = rotations(angle, direction)
    if max_rotations is not None:
        turns = min(turns, float(max_rotations))
    landed = upright(angle[-1], height[-1], angle_tolerance, min_height)
    return turns + landing_bonus * float(landed)


def backflip_teacher(tie_margin: float = 0.02, **options: Any) -> CriterionTeacher:
    """`make_teacher("backflip[:tie_margin=..,direction=back|any,landing_bonus=..,angle_tolerance=..,
    min_height=..,max_rotations=..]")`: y = 1 when σ¹ scores higher by more than tie_margin turns."""
    allowed = {"direction", "landing_bonus", "angle_tolerance", "min_height", "max_rotations"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ConfigError("unknown backflip teacher option", field=unknown[0], found=unknown,
                          expected=sorted(allowed | {"tie_margin"}))
    if options.get("direction", "back") not in ("back", "any"):
        raise ConfigError("unknown rotation direction", field="direction", found=repr(options["direction"]),
                          expected="'back' or 'any'")
    return CriterionTeacher(functools.partial(backflip_score, **options), tie_margin, name="backflip",
                            options=options)

"""Default instructions shown above the two videos, one text per task family.

The criteria follow the Preference Transformer paper's account of what its human teachers were told
(Kim et al., ICLR 2023, appendix C): locomotion: the agent that moves forward further and runs
better, falls and unsteady landings ranked lower; mazes: progress toward the goal, flipping,
hovering or moving away ranked lower; robosuite: grasping first, and if nearly tied, how far the
object moved. The appendix text itself was not at hand offline, so the
wording is ours, not a quotation. A project replaces it with `ptrl serve --instructions FILE`.
"""
from __future__ import annotations

from ptrl.errors import ConfigError

LOCOMOTION = """\
Watch both clips to the end, then pick the one where the robot runs better.
- Better = it moves forward (to the right; the camera follows the robot, so watch the floor pass by) further and faster.
- At similar distance, prefer the clip that stays upright and moves smoothly; wasted energy (flailing legs, violent jumps that go nowhere) counts against it.
- Falling over, a torso tilting toward the floor, or an unsteady landing ranks a clip lower, even if it moved further before the fall.
- Press "equal" only when you honestly cannot tell them apart; press "skip" when a clip does not play or you cannot judge it.
"""

HOPPER = "Hopper: a one-legged robot that should hop forward.\n" + LOCOMOTION
WALKER2D = "Walker2d: a two-legged robot that should walk or run forward.\n" + LOCOMOTION
HALFCHEETAH = "HalfCheetah: a two-legged robot that should run forward.\n" + LOCOMOTION

MAZE = """\
Watch both clips to the end, then pick the one where the agent gets closer to the goal (the red marker).
- Better = more progress along the maze toward the goal; reaching it is best.
- Moving away from the goal, hovering or circling in place, running into walls, or (for the ant) flipping onto its back ranks a clip lower.
- Press "equal" only when both make the same progress; press "skip" when a clip does not play or you cannot judge it.
"""

ANTMAZE = "AntMaze: a four-legged ant that should walk through the maze to the goal.\n" + MAZE
POINTMAZE = "PointMaze: a ball that should roll through the maze to the goal.\n" + MAZE

MANIPULATION = """\
Each clip shows two cameras: the front view on top, the camera on the robot's wrist below.
Watch both clips to the end, then pick the one where the robot does better with the {object}.
- First priority: grasping. Prefer the clip in which the gripper holds the {object} (closed around it) for longer.
- If both grasp about equally (or neither grasps), prefer the clip in which the {object} moved further.
- Knocking the {object} over, pushing it away or dropping it ranks a clip lower.
- Press "equal" only when both clips are alike on both counts; press "skip" when a clip does not play or you cannot judge it.
"""

LIFT = "Lift: a robot arm that should pick up the red cube and lift it.\n" + MANIPULATION.format(object="cube")
CAN = "Can: a robot arm that should pick up the can and place it in its bin.\n" + MANIPULATION.format(object="can")

GENERIC = """\
Watch both clips to the end and pick the one that does the task better. Press "equal" when you cannot tell them apart and "skip" when you cannot judge a pair.
"""

_BY_TASK = {"hopper": HOPPER, "walker2d": WALKER2D, "halfcheetah": HALFCHEETAH, "lift": LIFT, "can": CAN,
            "pickplacecan": CAN}


def default_instructions(task: str) -> str:
    """The default instruction text of a ptrl task name (e.g. 'hopper', 'antmaze-medium')."""
    if not isinstance(task, str) or not task:
        raise ConfigError("task name must be a non-empty string", field="task", found=repr(task))
    if task in _BY_TASK:
        return _BY_TASK[task]
    if task.startswith("antmaze"):
        return ANTMAZE
    if task.startswith("pointmaze") or task.startswith("maze2d"):
        return POINTMAZE
    return GENERIC


SHORTCUTS = (
    ("← or 1", "left better"),
    ("→ or 2", "right better"),
    ("= or 3", "equal"),
    ("s", "skip"),
    ("u or Backspace", "undo"),
    ("r", "replay"),
)

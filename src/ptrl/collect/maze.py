"""PointMaze datasets in the D4RL style: a grid planner picks the next cell, a PD controller steers.

D4RL (wiki "Tasks"; Fu et al. 2020): maze2d data is a planner's waypoints followed by a PD
controller towards randomly chosen goals; for the maze tasks, **diverse** = random goal locations
from random starts and **play** = hand-picked goal locations from hand-picked starts. Here each
episode is one env episode (the task's step limit, flagged as a timeout); whenever the current
goal is reached (distance ≤ 0.45, gymnasium-robotics' success radius) the next goal is drawn, so
`goals` (infos/goal) changes within an episode and is stored per step, as in D4RL.

Planner: breadth-first search over the free cells of the env's own maze map (4-neighbour moves),
precomputed as a distance-to-goal table per goal cell; the controller aims at the centre of the
next cell on a shortest path and at the goal itself inside the goal cell. Controller:
a = clip(kp·(target − pos) − kd·vel, −1, 1), kp 10, kd 1 (D4RL's waypoint controller gains).
"""
from __future__ import annotations

import dataclasses
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ptrl.data.episodes import EpisodeDataset
from ptrl.envs.make import episode_seed, make_env, mujoco_state
from ptrl.envs.registry import get_task
from ptrl.errors import CheckpointError, ConfigError
from ptrl.io import atomic_path
from ptrl.rl.buffer import ReplayBuffer

MAZE_KINDS = ("diverse", "play")

#: Hand-picked (row, col) cells of the `play` variant: corners, dead ends and junctions of each
#: gymnasium-robotics map (D4RL does not publish its picks for maze2d; these are ours).
PLAY_CELLS: dict[str, list[tuple[int, int]]] = {
    "umaze": [(1, 1), (1, 3), (3, 1), (3, 3)],
    "medium": [(1, 1), (1, 6), (6, 1), (6, 6), (3, 3), (4, 6), (2, 4)],
    "large": [(1, 1), (1, 10), (7, 1), (7, 10), (3, 4), (5, 6), (7, 6), (1, 4)],
}


@dataclasses.dataclass
class MazeCollectConfig:
    task: str = "pointmaze-medium"
    kind: str = "diverse"
    steps: int = 1_000_000       # D4RL maze2d-medium holds 2M rows; large 4M
    seed: int = 0
    kp: float = 10.0             # D4RL waypoint controller p_gain
    kd: float = 1.0              # D4RL d_gain −1 on velocity
    action_noise: float = 0.0    # std of Gaussian action noise (D4RL's --noisy used 0.5)
    goal_radius: float = 0.45    # gymnasium-robotics sparse-reward radius
    checkpoint_every: int = 50_000
    progress: bool = True

    def __post_init__(self) -> None:
        if self.kind not in MAZE_KINDS:
            raise ConfigError("unknown dataset kind for a maze task", field="kind", found=self.kind,
                              expected=MAZE_KINDS)
        if self.steps <= 0:
            raise ConfigError("steps must be positive", field="steps", found=self.steps)


class GridPlanner:
    """Shortest paths on a maze map (1 = wall, anything else = free), by BFS from each goal cell."""
    def __init__(self, maze_map: list[list[Any]]) -> None:
        self.free = np.array([[c != 1 and c != "1" for c in row] for row in maze_map], bool)
        self.cells = [tuple(int(x) for x in rc) for rc in np.argwhere(self.free)]
        self._dist: dict[tuple[int, int], np.ndarray] = {}

    def distances(self, goal: tuple[int, int]) -> np.ndarray:
        """(rows, cols) BFS steps to `goal` (−1 for walls and unreachable cells)."""
        if goal not in self._dist:
            if not self.free[goal]:
                raise ConfigError("goal cell is a wall", field="goal_cell", found=goal)
            d = np.full(self.free.shape, -1, np.int64)
            d[goal] = 0
            q = deque([goal])
            while q:
                r, c = q.popleft()
                for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                    if 0 <= nr < d.shape[0] and 0 <= nc < d.shape[1] and self.free[nr, nc] and d[nr, nc] < 0:
                        d[nr, nc] = d[r, c] + 1
                        q.append((nr, nc))
            self._dist[goal] = d
        return self._dist[goal]

    def next_cell(self, cell: tuple[int, int], goal: tuple[int, int]) -> tuple[int, int]:
        """The neighbour of `cell` one step closer to `goal` (the cell itself at the goal)."""
        d = self.distances(goal)
        if cell == goal or d[cell] <= 0:
            return cell
        r, c = cell
        for nb in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nb[0] < d.shape[0] and 0 <= nb[1] < d.shape[1] and d[nb] == d[cell] - 1:
                return nb
        return cell

    def path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
        out = [start]
        while out[-1] != goal:
            nxt = self.next_cell(out[-1], goal)
            if nxt == out[-1]:
                raise ConfigError("goal not reachable", field="goal_cell", found=goal, expected=f"reachable from {start}")
            out.append(nxt)
        return out


def _maze_size(task: str) -> str:
    return task.split("-", 1)[1]


def collect_maze(cfg: MazeCollectConfig, work: Path) -> EpisodeDataset:
    """`cfg.steps` rows of planner + PD-controller episodes; resumable from `work`."""
    spec = get_task(cfg.task)
    if spec.domain != "maze2d":
        raise ConfigError("the planner collects PointMaze tasks only", field="task", found=cfg.task,
                          expected="pointmaze-umaze|medium|large")
    env = make_env(spec)
    u = env.unwrapped
    maze = u.maze
    planner = GridPlanner(maze.maze_map)
    cells = PLAY_CELLS[_maze_size(cfg.task)] if cfg.kind == "play" else planner.cells
    for c in cells:
        if not planner.free[c]:
            raise ConfigError("hand-picked play cell is a wall", field="PLAY_CELLS", found=c)
    q0, v0 = mujoco_state(env)
    buf = ReplayBuffer(4, 2, cfg.steps + spec.max_episode_steps + 1, nq=q0.size, nv=v0.size, goal_dim=2)
    rng = np.random.default_rng(cfg.seed)
    started, goals_reached = 0, 0
    ckpt_state, ckpt_buf = work / "state.pt", work / "buffer.npz"
    if ckpt_state.exists():
        try:
            st = torch.load(ckpt_state, weights_only=False)
        except (OSError, RuntimeError, EOFError) as exc:
            raise CheckpointError(f"cannot read maze checkpoint ({exc})", file=ckpt_state) from exc
        buf = ReplayBuffer.load(ckpt_buf)
        if buf.size != st["rows"]:
            raise CheckpointError("maze buffer and state are from different points", file=work, field="rows",
                                  found=buf.size, expected=st["rows"])
        rng.bit_generator.state, started, goals_reached = st["rng"], st["started"], st["goals_reached"]
    work.mkdir(parents=True, exist_ok=True)
    bar = None
    if cfg.progress:
        bar = tqdm(total=cfg.steps, initial=min(buf.size, cfg.steps), desc=f"collect {cfg.task} {cfg.kind}",
                   unit="row", mininterval=2.0)

    def cell_of(xy: np.ndarray) -> tuple[int, int]:
        return tuple(int(x) for x in maze.cell_xy_to_rowcol(xy))

    def draw_goal(exclude: tuple[int, int]) -> tuple[tuple[int, int], np.ndarray]:
        choices = [c for c in cells if c != exclude]
        gc = choices[int(rng.integers(len(choices)))]
        xy = maze.cell_rowcol_to_xy(np.array(gc)) + rng.uniform(-0.25, 0.25, 2) * maze.maze_size_scaling
        return gc, xy

    last_ckpt = buf.size
    while buf.size < cfg.steps:
        start = cells[int(rng.integers(len(cells)))]
        gcell, goal = draw_goal(start)
        ob, _ = env.reset(seed=episode_seed(cfg.seed, started),
                          options={"reset_cell": np.array(start), "goal_cell": np.array(gcell)})
        started += 1
        u.goal = goal
        u.update_target_site_pos()
        rows, done, ret = [], False, 0.0
        while not done:
            pos, vel = ob["observation"][:2], ob["observation"][2:]
            cell = cell_of(pos)
            nxt = planner.next_cell(cell, gcell)
            target = goal if cell == gcell else maze.cell_rowcol_to_xy(np.array(nxt))
            act = cfg.kp * (target - pos) - cfg.kd * vel
            if cfg.action_noise:
                act = act + cfg.action_noise * rng.standard_normal(2)
            act = np.clip(act, -1.0, 1.0).astype(np.float32)
            qpos, qvel = mujoco_state(env)
            g_now = u.goal.copy()
            ob2, r, term, trunc, _ = env.step(act)
            rows.append((ob["observation"], act, float(r), ob2["observation"], bool(term), bool(trunc), qpos, qvel,
                         g_now))
            ret += float(r)
            done = term or trunc
            ob = ob2
            if np.linalg.norm(ob["achieved_goal"] - u.goal) <= cfg.goal_radius and not done:
                goals_reached += 1
                gcell, goal = draw_goal(gcell)
                u.goal = goal
                u.update_target_site_pos()
        for (o, a, r, n, te, tr, qp, qv, g) in rows:
            buf.add(o, a, r, n, te, tr, qpos=qp, qvel=qv, goal=g)
        if bar is not None:
            bar.update(min(len(rows), max(cfg.steps - bar.n, 0)))
            bar.set_postfix(ret=f"{ret:.0f}", goals=goals_reached)
        if buf.size - last_ckpt >= cfg.checkpoint_every and buf.size < cfg.steps:
            buf.save(ckpt_buf)
            with atomic_path(ckpt_state) as tmp:
                torch.save({"rows": buf.size, "rng": rng.bit_generator.state, "started": started,
                            "goals_reached": goals_reached}, tmp)
            last_ckpt = buf.size
    if bar is not None:
        bar.close()
    env.close()
    meta = {"task": cfg.task, "gym_id": spec.gym_id, "kind": cfg.kind, "episodes_started": started,
            "goals_reached": goals_reached, "controller": {"kp": cfg.kp, "kd": cfg.kd, "noise": cfg.action_noise},
            "cells": [list(c) for c in cells] if cfg.kind == "play" else "all free cells"}
    return buf.to_dataset(end=cfg.steps, metadata=meta, action_low=-np.ones(2, np.float32),
                          action_high=np.ones(2, np.float32), source=f"ptrl collect {cfg.task} {cfg.kind}")

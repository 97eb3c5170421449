"""Scripted operators for robosuite Lift and Can: robomimic-style `ph` and `mh` demonstrations.

robomimic's datasets were teleoperated by people: `ph` by one proficient operator (200 demos for Lift
and Can), `mh` by six operators of three skill levels, "better", "okay" and "worse", 50 demos each
(300). ptrl has no teleoperators, so a scripted controller plays them. It is a waypoint machine over
the end-effector (robosuite's OSC pose controller takes a clipped position/rotation delta):

  Lift: hover over the cube, turn the wrist to the cube's yaw, descend, close, lift.
  Can:  hover over the can, descend, close, lift above the bin walls, carry it over its quadrant,
        lower, open, and back up (success needs the gripper away from the can).

An `Operator` turns that plan into a person: Gaussian action noise, hesitations (the arm stops for a
few steps), a slower or faster hand, and an aiming error drawn per demo that can make a grasp miss,
after which the operator goes back and tries again. As in robomimic, only successful demos are kept
(failed attempts are counted in the file's attributes) and a demo goes on for a few steps after
success, as a person presses "done" a moment later. Docs: docs/tasks.md, "Robosuite".
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ptrl.data.robomimic import ROBOMIMIC_OBS_KEYS
from ptrl.envs.make import episode_seed, make_env
from ptrl.errors import ConfigError
from ptrl.io import atomic_path

MANIPULATION_KINDS = ("ph", "mh")
#: robomimic's sizes: Lift and Can, ph 200 demos, mh 300 (6 operators × 50).
DEMOS = {"ph": 200, "mh": 300}
HOVER = 0.08          # m above the object before descending
LIFT_TO = 0.15        # m above the grasp height (Lift)
#: steps a phase may take before the operator moves on regardless (blocked by the can, the bin wall)
PATIENCE = {"descend": 40, "carry": 150, "lower": 40}
KI = 0.1              # integral gain, per step, relative to the operator's proportional gain
CARRY_Z = 1.02        # m, the carrying height over the bins (walls top out near 0.9)
RELEASE_Z = 0.93      # m, where the can is let go over its quadrant


@dataclasses.dataclass(frozen=True)
class Operator:
    """How one (scripted) person moves: the knobs of skill."""

    name: str
    noise: float          # std of Gaussian noise on the position/rotation action
    hesitate: float       # chance per step of stopping for a few steps
    pause: tuple[int, int]  # (min, max) steps of a hesitation
    gain: float           # proportional gain on the position error (m → action units); speed of the hand
    aim: float            # std (m) of the per-attempt aiming error at the grasp
    linger: tuple[int, int] = (3, 12)  # steps recorded after success


PROFICIENT = Operator("proficient", noise=0.05, hesitate=0.0, pause=(0, 0), gain=12.0, aim=0.002)
#: mh: two operators per skill level, as robomimic's better / okay / worse.
MH_OPERATORS = (
    Operator("better_operator_1", noise=0.08, hesitate=0.005, pause=(2, 6), gain=11.0, aim=0.003),
    Operator("better_operator_2", noise=0.10, hesitate=0.01, pause=(2, 8), gain=10.0, aim=0.004),
    Operator("okay_operator_1", noise=0.15, hesitate=0.02, pause=(3, 10), gain=8.0, aim=0.006),
    Operator("okay_operator_2", noise=0.18, hesitate=0.02, pause=(3, 12), gain=7.0, aim=0.007),
    Operator("worse_operator_1", noise=0.22, hesitate=0.04, pause=(4, 15), gain=5.5, aim=0.009),
    Operator("worse_operator_2", noise=0.25, hesitate=0.05, pause=(5, 20), gain=5.0, aim=0.010),
)


def operators_for(kind: str, demos: int) -> list[Operator]:
    """The operator of each demo: one proficient person (ph), or six in equal blocks (mh)."""
    if kind not in MANIPULATION_KINDS:
        raise ConfigError("unknown dataset kind for a robosuite task", field="kind", found=kind,
                          expected=MANIPULATION_KINDS)
    if kind == "ph":
        return [PROFICIENT] * demos
    per = -(-demos // len(MH_OPERATORS))
    return [MH_OPERATORS[i // per] for i in range(demos)]


class ScriptedOperator:
    """The waypoint plan for one demo, executed the way `operator` would; call `act` every step."""

    def __init__(self, task: str, env, operator: Operator, rng: np.random.Generator) -> None:
        if task not in ("lift", "can"):
            raise ConfigError("no scripted operator for this task", field="task", found=task, expected=("lift", "can"))
        self.task, self.env, self.op, self.rng = task, env.unwrapped.robosuite_env, operator, rng
        self.phase, self.t_phase, self.paused = "hover", 0, 0
        self.down = self._eef_rot()  # the start orientation (gripper pointing down) is held throughout
        self.grasp_z, self.err_sum = 0.0, np.zeros(3)
        self._new_aim()

    # ------------------------------------------------------------------ state read from the simulator
    def _eef_pos(self) -> np.ndarray:
        r = self.env.robots[0]
        return np.array(self.env.sim.data.site_xpos[r.eef_site_id["right"]])

    def _eef_rot(self) -> Rotation:
        r = self.env.robots[0]
        return Rotation.from_matrix(np.array(self.env.sim.data.site_xmat[r.eef_site_id["right"]]).reshape(3, 3))

    def _object(self) -> tuple[np.ndarray, Rotation]:
        e = self.env
        body = e.cube_body_id if self.task == "lift" else e.obj_body_id[e.obj_to_use]  # the others are parked away
        quat_wxyz = np.array(e.sim.data.body_xquat[body])
        return np.array(e.sim.data.body_xpos[body]), Rotation.from_quat(quat_wxyz[[1, 2, 3, 0]])

    def _target_bin(self) -> np.ndarray:
        e = self.env
        return np.array(e.target_bin_placements[e.object_to_id[e.obj_to_use.lower()]])

    def _new_aim(self) -> None:
        self.aim = self.rng.normal(0.0, self.op.aim, 3) * np.array([1.0, 1.0, 0.5])

    # ------------------------------------------------------------------ the plan
    def _goal(self) -> tuple[np.ndarray, float, str | None]:
        """(position target, gripper command −1 open / +1 closed, the next phase once reached or None)."""
        obj, _ = self._object()
        grip = obj + self.aim
        p = self.phase
        if p == "hover":
            return grip + [0, 0, HOVER], -1.0, "descend"
        if p == "descend":
            return grip + [0, 0, -0.005 if self.task == "lift" else 0.01], -1.0, "close"
        if p == "close":
            return self._eef_pos(), 1.0, None
        if p == "lift":
            return np.r_[grip[:2], self.grasp_z + LIFT_TO] if self.task == "lift" else np.r_[grip[:2], CARRY_Z], 1.0, None
        if p == "carry":
            return np.r_[self._target_bin()[:2], CARRY_Z], 1.0, "lower"
        if p == "lower":
            return np.r_[self._target_bin()[:2], RELEASE_Z], 1.0, "open"
        if p == "open":
            return self._eef_pos(), -1.0, None
        if p == "retreat":
            return np.r_[self._eef_pos()[:2], CARRY_Z], -1.0, None
        raise AssertionError(p)

    def _rotation_action(self) -> np.ndarray:
        """Axis-angle (world = base frame here) towards the held-down orientation, turned to the
        object's yaw for Lift (a cube is symmetric under quarter turns, so the nearest one)."""
        target = self.down
        if self.task == "lift" and self.phase in ("hover", "descend"):
            _, rot = self._object()
            yaw, cur = _yaw(rot), _yaw(self.down)
            d = (yaw - cur + np.pi / 4) % (np.pi / 2) - np.pi / 4
            target = Rotation.from_euler("z", d) * self.down
        err = (target * self._eef_rot().inv()).as_rotvec()
        return np.clip(err / 0.5 * 2.0, -1, 1)

    def act(self) -> np.ndarray:
        goal, gripper, after = self._goal()
        eef = self._eef_pos()
        err = goal - eef
        self.t_phase += 1
        if self.paused > 0:
            self.paused -= 1
            return np.r_[np.zeros(6), gripper]
        if self.op.hesitate > 0 and self.rng.random() < self.op.hesitate:
            self.paused = int(self.rng.integers(self.op.pause[0], self.op.pause[1] + 1))
        self._advance(err, after)
        # the OSC is a spring: under the can's weight it settles short of the goal, so an integral
        # term (as a hand keeps pushing) closes the gap; it restarts with every phase
        self.err_sum = np.clip(self.err_sum + err, -0.5, 0.5)
        pos = np.clip(self.op.gain * err + KI * self.op.gain * self.err_sum, -1, 1)
        rot = self._rotation_action()
        noise = self.rng.normal(0.0, self.op.noise, 6)
        return np.r_[np.clip(np.r_[pos + noise[:3], rot + noise[3:]], -1, 1), gripper]

    def _advance(self, err: np.ndarray, after: str | None) -> None:
        p = self.phase
        tol = 0.01 if p in ("hover", "descend") else 0.03  # precise at the grasp, rough over the bin
        close_enough = np.linalg.norm(err[:2]) < tol and abs(err[2]) < 1.5 * tol
        if after is not None and (close_enough or self.t_phase > PATIENCE.get(p, 10**9)):
            self._enter(after)  # there, or near enough that a person would go on anyway
        elif p == "close" and self.t_phase >= 10:
            self.grasp_z = float(self._eef_pos()[2])
            self._enter("lift")
        elif p == "lift":
            obj, _ = self._object()
            if self._eef_pos()[2] > self.grasp_z + 0.06 and obj[2] < self.grasp_z + 0.02:  # missed: try again
                self._new_aim()
                self._enter("hover")
            elif self.task == "can" and abs(err[2]) < 0.02:
                self._enter("carry")
        elif p == "carry" and self.task == "can":
            obj, _ = self._object()
            if obj[2] < 0.9:  # dropped on the way: go back for it
                self._new_aim()
                self._enter("hover")
        elif p == "open" and self.t_phase >= 8:
            self._enter("retreat")

    def _enter(self, phase: str) -> None:
        self.phase, self.t_phase, self.err_sum = phase, 0, np.zeros(3)


def _yaw(rot: Rotation) -> float:
    """Heading of the body's x axis in the table plane (no Euler decomposition: a tipped cube is fine)."""
    m = rot.as_matrix()
    return float(np.arctan2(m[1, 0], m[0, 0]))


# ---------------------------------------------------------------------- collecting demos
@dataclasses.dataclass
class ManipulationCollectConfig:
    """`ptrl collect --task lift|can --kind ph|mh`: robomimic-sized scripted demonstrations."""

    task: str = "lift"
    kind: str = "ph"
    demos: int = 0               # 0: robomimic's size (ph 200, mh 300)
    seed: int = 0
    horizon: int = 500           # an attempt that has not succeeded by then is discarded (robomimic keeps successes)
    max_attempts: int = 20       # per demo, before the collection stops with an error
    checkpoint_every: int = 20   # demos
    progress: bool = True

    def __post_init__(self) -> None:
        operators_for(self.kind, 1)  # validates kind
        if self.task not in ("lift", "can"):
            raise ConfigError("no scripted operator for this task", field="task", found=self.task,
                              expected=("lift", "can"))
        if self.demos == 0:
            self.demos = DEMOS[self.kind]
        if self.demos < 1:
            raise ConfigError("demos must be >= 1", field="demos", found=self.demos)


def record_demo(env, task: str, operator: Operator, seed: int, horizon: int) -> dict[str, np.ndarray] | None:
    """One attempt from reset(seed): per-step robosuite observation keys, actions, states, rewards and
    robomimic's dones (done_mode 2: success, or the last step); None if it never succeeded."""
    rs = env.unwrapped.robosuite_env
    env.reset(seed=seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    op = ScriptedOperator(task, env, operator, rng)
    obs = rs._get_observations(force_update=True)
    rows: dict[str, list] = {k: [] for k in ("actions", "states", "rewards", "success")}
    keys = ["object-state" if k == "object" else k for k in ROBOMIMIC_OBS_KEYS]
    seen: dict[str, list] = {k: [] for k in keys}
    extra = None
    for _ in range(horizon):
        for k in keys:
            seen[k].append(np.asarray(obs[k], np.float64).copy())
        rows["states"].append(rs.sim.get_state().flatten().copy())
        action = op.act()
        obs, reward, _, _ = rs.step(action)
        success = bool(rs._check_success())
        rows["actions"].append(action)
        rows["rewards"].append(float(reward))
        rows["success"].append(success)
        if success and extra is None:
            extra = int(rng.integers(operator.linger[0], operator.linger[1] + 1))
        elif extra is not None:
            extra -= 1
        if extra is not None and extra <= 0:
            break
    if extra is None:
        return None
    final_obs = {k: np.asarray(obs[k], np.float64).copy() for k in keys}
    demo = {f"obs/{'object' if k == 'object-state' else k}": np.stack(v) for k, v in seen.items()}
    for k in keys:  # next_obs: the observation after each step, as robomimic stores it
        name = "object" if k == "object-state" else k
        demo[f"next_obs/{name}"] = np.concatenate([demo[f"obs/{name}"][1:], final_obs[k][None]])
    demo["actions"] = np.stack(rows["actions"])
    demo["states"] = np.stack(rows["states"])
    demo["rewards"] = np.asarray(rows["rewards"], np.float64)
    dones = np.asarray(rows["success"], np.int64)
    dones[-1] = 1
    demo["dones"] = dones
    return demo


def collect_manipulation(cfg: ManipulationCollectConfig, work) -> tuple[list[dict[str, np.ndarray]], dict]:
    """All demos (resuming from `work/demos.npz`) and the collection's attributes (operators, attempts)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    ckpt = work / "demos.npz"
    conf = json_config(cfg)
    demos: list[dict[str, np.ndarray]] = []
    attempts: list[int] = []
    if ckpt.exists():
        with np.load(ckpt, allow_pickle=False) as z:
            if str(z["config"]) != conf:
                raise ConfigError("the work folder holds demos of another collection", field="work_dir",
                                  found=str(z["config"]), expected=conf)
            attempts = z["attempts"].tolist()
            for i in range(len(attempts)):
                names = [n for n in z.files if n.startswith(f"d{i}:")]
                demos.append({n.split(":", 1)[1]: z[n] for n in names})
    ops = operators_for(cfg.kind, cfg.demos)
    env = make_env(cfg.task)
    bar = tqdm(total=cfg.demos, initial=len(demos), desc=f"{cfg.task}-{cfg.kind}", unit="demo", disable=not cfg.progress)
    while len(demos) < cfg.demos:
        i = len(demos)
        for attempt in range(cfg.max_attempts):
            demo = record_demo(env, cfg.task, ops[i], episode_seed(cfg.seed, i * cfg.max_attempts + attempt),
                               cfg.horizon)
            if demo is not None:
                break
        else:
            raise ConfigError(f"demo {i} by {ops[i].name} failed {cfg.max_attempts} times in a row",
                              field="max_attempts", found=cfg.max_attempts)
        demos.append(demo)
        attempts.append(attempt + 1)
        bar.update(1)
        bar.set_postfix(steps=len(demo["actions"]), attempts=attempt + 1)
        if len(demos) % cfg.checkpoint_every == 0 or len(demos) == cfg.demos:
            arrays = {f"d{k}:{n}": v for k, d in enumerate(demos) for n, v in d.items()}
            with atomic_path(ckpt, suffix=".tmp.npz") as tmp:
                np.savez(tmp, config=np.array(conf), attempts=np.asarray(attempts), **arrays)
    bar.close()
    env.close()
    return demos, {"operators": [o.name for o in ops], "attempts": attempts}


def json_config(cfg: ManipulationCollectConfig) -> str:
    d = dataclasses.asdict(cfg)
    d.pop("progress")
    d.pop("checkpoint_every")
    return json.dumps(d, sort_keys=True)

"""robomimic's hdf5 layout: read it (a user's robomimic file or ptrl's own) and write it.

Layout (robomimic docs, "Dataset Structure"): `data/` holds one group per demonstration,
`demo_<i>/` with `obs/<key>` and `next_obs/<key>` (T, ·), `actions` (T, 7), `rewards` (T,),
`dones` (T,) and `states` (T, 1 + nq + nv): MuJoCo's flattened state, time then qpos then qvel.
`data.attrs["env_args"]` is JSON naming the robosuite env and its kwargs; `data.attrs["total"]` counts
the transitions; `mask/<name>` lists demo names (train/valid, and mh's operator groups).

Reading follows the official PT robomimic reader (docs/tasks.md, "Robosuite"): demos are taken in
h5py's key order ("demo_0, demo_1, demo_10, …", which the released label indices rely on), the
observation is `ROBOMIMIC_OBS_KEYS` concatenated, and with `flatten="robomimic-qlearning"` each
demo's last step is dropped as that reader does. States give qpos/qvel, so every row can be rendered.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ptrl.data.episodes import EpisodeDataset
from ptrl.errors import DataError
from ptrl.io import atomic_path

ROBOMIMIC_FLATTEN = ("none", "robomimic-qlearning")
#: The official reader's observation: these robomimic keys, concatenated in this order.
ROBOMIMIC_OBS_KEYS = ("object", "robot0_joint_pos", "robot0_joint_pos_cos", "robot0_joint_pos_sin",
                      "robot0_joint_vel", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos",
                      "robot0_gripper_qvel")
#: robosuite env name → ptrl task
TASK_OF_ENV = {"Lift": "lift", "PickPlaceCan": "can"}
#: (nq, nv) of those scenes with the Panda arm, for robomimic files that do not say (tests/envs checks them)
MODEL_DIMS = {"Lift": (16, 15), "PickPlaceCan": (37, 33)}


def is_robomimic_file(path: str | Path) -> bool:
    """A `data/` group of `demo_*` groups and no D4RL `observations` array."""
    with h5py.File(path, "r") as f:
        return "observations" not in f and isinstance(f.get("data"), h5py.Group) and any(
            k.startswith("demo_") for k in f["data"].keys())


def demo_names(f: h5py.File) -> list[str]:
    """Demo groups in h5py's iteration order, the order the official reader concatenates them in."""
    return [k for k in f["data"].keys() if k.startswith("demo_")]


def load_robomimic_hdf5(path: str | Path, flatten: str = "none", *,
                        obs_keys: Sequence[str] | None = None) -> EpisodeDataset:
    """One EpisodeDataset row per step, one episode per demo; see the module docstring for the order."""
    path = Path(path)
    keys = tuple(obs_keys or ROBOMIMIC_OBS_KEYS)
    if flatten not in ROBOMIMIC_FLATTEN:
        raise DataError("unknown flatten mode for a robomimic file", file=path, field="flatten", found=flatten,
                        expected=ROBOMIMIC_FLATTEN)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next_obs", "actions", "rewards", "dones", "states")}
    starts, timeouts = [], []
    with h5py.File(path, "r") as f:
        env_args = _json_attr(f["data"], "env_args", path)
        ptrl_meta = _json_attr(f["data"], "ptrl", path) if "ptrl" in f["data"].attrs else {}
        names = demo_names(f)
        if not names:
            raise DataError("no demonstrations", file=path, field="data/demo_*", found="none")
        n = 0
        for name in names:
            g = f["data"][name]
            for part in ("obs", "next_obs"):
                missing = [k for k in keys if k not in g.get(part, {})]
                if missing:
                    raise DataError("observation keys missing", file=path, field=f"data/{name}/{part}",
                                    found=f"no {missing}", expected=list(keys))
            obs = np.concatenate([np.asarray(g["obs"][k], np.float64).reshape(len(g["actions"]), -1) for k in keys], 1)
            nxt = np.concatenate([np.asarray(g["next_obs"][k], np.float64).reshape(len(obs), -1) for k in keys], 1)
            t = len(obs) - 1 if flatten == "robomimic-qlearning" else len(obs)
            if t < 1:
                continue
            starts.append(n)
            n += t
            cols["obs"].append(obs[:t])
            cols["next_obs"].append(nxt[:t])
            cols["actions"].append(np.asarray(g["actions"])[:t])
            cols["rewards"].append(np.asarray(g["rewards"])[:t])
            cols["dones"].append(np.asarray(g["dones"])[:t].astype(bool))
            cols["states"].append(np.asarray(g["states"])[:t] if "states" in g else None)
            to = np.zeros(t, bool)
            to[-1] = not cols["dones"][-1][-1]  # a demo cut before its done ends by time
            timeouts.append(to)
    nq, nv = _state_dims(env_args, ptrl_meta, path)
    states = cols["states"]
    qpos = qvel = None
    if all(s is not None for s in states) and nq is not None:
        st = np.concatenate(states)
        if st.shape[1] != 1 + nq + nv:
            raise DataError("states do not fit the robot's model", file=path, field="data/demo_*/states",
                            found=st.shape[1], expected=f"1 + nq + nv = {1 + nq + nv}")
        qpos, qvel = st[:, 1:1 + nq], st[:, 1 + nq:]
    env_name = env_args.get("env_name", "")
    actions = np.concatenate(cols["actions"]).astype(np.float32)
    osc = actions.shape[1] == 7  # robosuite's OSC pose + gripper action is normalised to [-1, 1]
    return EpisodeDataset(
        observations=np.concatenate(cols["obs"]).astype(np.float32),
        actions=actions,
        rewards=np.concatenate(cols["rewards"]).astype(np.float32),
        terminals=np.concatenate(cols["dones"]), timeouts=np.concatenate(timeouts),
        episode_starts=np.asarray(starts, np.int64),
        next_observations=np.concatenate(cols["next_obs"]).astype(np.float32), qpos=qpos, qvel=qvel,
        action_low=-np.ones(7, np.float32) if osc else None, action_high=np.ones(7, np.float32) if osc else None,
        metadata={"format": "robomimic-hdf5", "flatten": flatten, "env_args": env_args, "obs_keys": list(keys),
                  "task": TASK_OF_ENV.get(env_name, ptrl_meta.get("task")), "demos": len(starts), **ptrl_meta},
        source=str(path))


def _json_attr(group: h5py.Group, name: str, path: Path) -> dict[str, Any]:
    raw = group.attrs.get(name)
    if raw is None:
        raise DataError("attribute missing", file=path, field=f"data.attrs['{name}']", expected="a JSON string")
    try:
        return json.loads(raw)
    except (TypeError, ValueError) as exc:
        raise DataError("attribute is not JSON", file=path, field=f"data.attrs['{name}']",
                        found=str(raw)[:60]) from exc


def _state_dims(env_args: dict, meta: dict, path: Path) -> tuple[int | None, int | None]:
    """(nq, nv): ptrl writes them; for another robomimic file, the known Panda scenes'."""
    if "nq" in meta and "nv" in meta:
        return int(meta["nq"]), int(meta["nv"])
    # an env ptrl does not know: no qpos/qvel, so no video (plots still work)
    return MODEL_DIMS.get(env_args.get("env_name", ""), (None, None))


def write_robomimic_hdf5(demos: Sequence[dict[str, np.ndarray]], path: str | Path, *, env_args: dict,
                         masks: dict[str, Sequence[int]] | None = None, meta: dict | None = None) -> Path:
    """Atomically write demos (dicts of `obs/<key>`, `next_obs/<key>`, actions, rewards, dones, states)."""
    path = Path(path)
    with atomic_path(path, suffix=".tmp.hdf5") as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            total = 0
            for i, demo in enumerate(demos):
                g = data.create_group(f"demo_{i}")
                for name, arr in demo.items():
                    g.create_dataset(name, data=arr)
                g.attrs["num_samples"] = len(demo["actions"])
                total += len(demo["actions"])
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(env_args)
            data.attrs["ptrl"] = json.dumps(meta or {}, default=str)
            for name, idx in (masks or {}).items():
                f.create_dataset(f"mask/{name}", data=np.array([f"demo_{i}".encode() for i in idx]))
    return path

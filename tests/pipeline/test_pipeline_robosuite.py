"""The pipeline on a robosuite task: collect scripted demos, label with the appendix-C teacher, train,
relabel with the robomimic scale, IQL with the robomimic settings, success-rate evaluation."""
from __future__ import annotations

import json

from test_pipeline_run import run, tiny_config  # noqa: I001  (tests/pipeline is on sys.path)


def test_lift_runs_end_to_end_from_collection(tmp_path):
    cfg = tiny_config(tmp_path / "absent.hdf5", task="lift", methods=["mr", "task-reward"])
    cfg["dataset"] = {"collect": {"task": "lift", "kind": "ph", "seed": 0, "options": {"demos": 3, "progress": False}}}
    cfg["teacher"] = {"spec": "lift-human", "seed": 0}
    cfg["queries"] = {"num_queries": 6, "segment_length": 10, "heldout": 4, "seed": 0}
    cfg["relabel"] = {"normalize": "official"}
    cfg["report"] = {"segments": 0, "video": False}
    result = run(cfg, tmp_path / "run")
    done = json.loads((tmp_path / "run" / "dataset" / "done.json").read_text())
    assert done["info"]["summary"]["episodes"] == 3 and done["info"]["summary"]["observation_dim"] == 49
    assert done["info"]["path"].endswith("lift-ph-3.hdf5")
    iql = json.loads((tmp_path / "run" / "iql" / "mr" / "seed0" / "config.json").read_text())
    assert (iql["iql"]["expectile"], iql["iql"]["temperature"], iql["iql"]["dropout"]) == (0.7, 0.5, 0.1)
    rows = {r["method"]: r for r in result.results}
    assert set(rows) == {"mr", "task-reward"}
    for r in rows.values():  # one rollout: the success rate is 0 or 100
        assert r["normalized_score"] in (0.0, 100.0)

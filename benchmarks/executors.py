"""Wall time of one 2 methods × 2 seeds pipeline run: the local executor against a local Ray.

    python benchmarks/executors.py [--iql-steps 3000] [--json]

The job: Hopper-sized synthetic data (2,000 transitions), MR and the task reward, seeds 0 and 1, a
tiny MR, IQL with 32-wide networks (the pipeline's batched IQL, one task), 1 evaluation episode
each. `local` runs it with `workers = 2`; `ray` starts a local Ray with 2 CPUs (timed apart) and
runs the same config. The results tables must be equal; Ray's overhead is the difference.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "pipeline"))
from test_pipeline_run import tiny_config, tiny_dataset  # noqa: E402

from ptrl.pipeline import run_pipeline  # noqa: E402
from ptrl.pipeline.config import config_from_dict  # noqa: E402
from ptrl.pipeline.executors import LocalExecutor, RayExecutor  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iql-steps", type=int, default=3000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="ptrl-executors-"))
    data = tiny_dataset(root / "tiny.npz")
    cfg = config_from_dict(tiny_config(data, methods=["mr", "task-reward"], seeds=[0, 1], workers=2,
                                       **{"iql.steps": a.iql_steps, "iql.eval_interval": a.iql_steps}))
    quiet = lambda m: None  # noqa: E731
    t = time.perf_counter()
    run_pipeline(cfg, root / "local", executor=LocalExecutor(2, log=quiet), log=quiet)
    local_s = time.perf_counter() - t
    t = time.perf_counter()
    ray_ex = RayExecutor(num_cpus=2, log=quiet)
    start_s = time.perf_counter() - t
    t = time.perf_counter()
    run_pipeline(cfg, root / "ray", executor=ray_ex, log=quiet)
    ray_s = time.perf_counter() - t
    ray_ex.shutdown()
    same = (root / "local/results_all.csv").read_text() == (root / "ray/results_all.csv").read_text()
    res = {"iql_steps": a.iql_steps, "local_s": round(local_s, 2), "ray_start_s": round(start_s, 2),
           "ray_run_s": round(ray_s, 2), "ray_overhead_s": round(ray_s - local_s, 2), "same_table": same}
    print(json.dumps(res) if a.json else "\n".join(f"{k:>16}: {v}" for k, v in res.items()))


if __name__ == "__main__":
    main()

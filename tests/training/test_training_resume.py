"""A run killed with SIGKILL and resumed ends with exactly the parameters of an uninterrupted run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

CHILD = Path(__file__).resolve().parent / "resume_child.py"


def _child(out: Path, sleep_s: float) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, str(CHILD), str(out), str(sleep_s)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait(proc: subprocess.Popen) -> None:
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0 and "DONE" in out, err[-3000:]


@pytest.mark.slow
def test_sigkill_then_resume_gives_identical_parameters(tmp_path):
    ref_dir, run_dir = tmp_path / "uninterrupted", tmp_path / "killed"
    ref = _child(ref_dir, 0.0)
    _wait(ref)

    victim = _child(run_dir, 0.15)
    jsonl = run_dir / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline:  # kill once a few epochs are done, well before the end
        if jsonl.is_file() and len(jsonl.read_text().splitlines()) >= 5:
            break
        time.sleep(0.02)
    os.kill(victim.pid, signal.SIGKILL)
    victim.communicate(timeout=60)
    assert victim.returncode == -signal.SIGKILL
    assert not (run_dir / "final").exists(), "the child finished before it was killed: test proves nothing"
    assert (run_dir / "state" / "train_state.pt").is_file()

    _wait(_child(run_dir, 0.0))  # resume from the last state file

    a = load_file(str(ref_dir / "final" / "model.safetensors"))
    b = load_file(str(run_dir / "final" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ra = [json.loads(x) for x in (ref_dir / "metrics.jsonl").read_text().splitlines()]
    rb = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rb] == [r["epoch"] for r in ra] == list(range(17))
    assert [r["val_loss"] for r in rb] == [r["val_loss"] for r in ra]
    assert [r["best_epoch"] for r in rb] == [r["best_epoch"] for r in ra]

#!/usr/bin/env bash
# The GPU check (issue #13): on a CUDA machine, the golden tests on CUDA, then the speed of every stage
# against the paper-scale targets. Prints one JSON line and writes it to $OUT/gpu_check.json when OUT is
# set. About 3–6 minutes on one H100-class GPU; needs torch with CUDA, numpy, h5py, safetensors, tqdm,
# pytest (no environment simulator: the speed figures use synthetic data).
#
# The golden fixtures live beside the checkout (../shared/golden); a machine that receives only the
# repository gets them in .gpu/golden (ignored by git):
#     mkdir -p .gpu && cp -r ../shared/golden .gpu/ && grep -qx '/.gpu/' .git/info/exclude || echo /.gpu/ >> .git/info/exclude
#     bash benchmarks/gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] && [ -z "${PYTHON:-}" ] && PY=.venv/bin/python
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
[ -d .gpu/golden ] && export PTRL_SHARED="$PWD/.gpu"
OUT_DIR=${OUT:-}
DEVICE=${GPU_CHECK_DEVICE:-cuda}   # GPU_CHECK_DEVICE=cpu GPU_CHECK_QUICK=1: try the script itself on a CPU
QUICK=${GPU_CHECK_QUICK:+--quick}

if [ "$DEVICE" != cpu ]; then
    "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: this check is for a GPU machine')" || exit 2
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true

# 1. golden numerics on CUDA (models, relabelling, optimiser steps) and the K-agent trajectory test
t0=$(date +%s)
PTRL_TEST_DEVICE=$DEVICE "$PY" -m pytest -q -p no:cacheprovider -o addopts="" \
    tests/models/test_models_golden.py tests/relabel/test_relabel_golden.py tests/training/test_training_golden.py \
    "tests/rl/test_rl_iql_batched.py::test_agent_k_follows_the_single_agent_trajectory" 2>&1 | tee /tmp/gpu_golden.log
golden_rc=${PIPESTATUS[0]}
golden_summary=$(tail -n 1 /tmp/gpu_golden.log)
t1=$(date +%s)

# 2. speed of every stage on the GPU (one JSON line)
speed=$("$PY" benchmarks/gpu_speed.py --device "$DEVICE" --agents 8 $QUICK | tail -n 1)
speed_rc=$?
[ -n "$speed" ] || speed='{}'
t2=$(date +%s)

line=$("$PY" - "$golden_rc" "$golden_summary" "$speed" "$((t1 - t0))" "$((t2 - t1))" <<'EOF'
import json, sys
rc, summary, speed, t_golden, t_speed = sys.argv[1:]
print(json.dumps({"golden_tests": {"exit_code": int(rc), "summary": summary, "seconds": int(t_golden)},
                  "speed": json.loads(speed), "speed_seconds": int(t_speed)}))
EOF
)
echo "$line"
[ -n "$OUT_DIR" ] && echo "$line" > "$OUT_DIR/gpu_check.json" && cp /tmp/gpu_golden.log "$OUT_DIR/gpu_golden.log"
[ "$golden_rc" -eq 0 ] && [ "$speed_rc" -eq 0 ]

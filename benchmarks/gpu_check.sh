#!/usr/bin/env bash
# GPU checks for warpmuscle: is a CUDA device visible to Warp, the tests marked `cuda`, and the
# simulator benchmark on the GPU.
#
# Run from anywhere:  bash benchmarks/gpu_check.sh
# Outputs go to ${OUT:-/tmp}: pytest_cuda.log, bench_cuda.txt, bench_cuda.json.
# Python: $PYTHON if set, else .venv/bin/python if present, else python.
# On a machine without a CUDA device it prints "no CUDA device found: GPU checks skipped" and exits 0;
# otherwise it exits non-zero if the cuda tests or the benchmark fail (pytest's exit code 5, no
# tests collected, counts as success).

set -u
cd "$(dirname "$0")/.."
OUT_DIR="${OUT:-/tmp}"
mkdir -p "$OUT_DIR"

if [ -n "${PYTHON:-}" ]; then
    PY="$PYTHON"
elif [ -x .venv/bin/python ]; then
    PY=.venv/bin/python
else
    PY=python
fi

# (a) is a CUDA device visible?
n=$("$PY" -c "import warp as wp; wp.config.quiet = True; print(wp.get_cuda_device_count())" 2>/dev/null | tail -n 1)
if ! [[ "$n" =~ ^[0-9]+$ ]]; then
    echo "could not run Warp with $PY (is warp-lang installed?)" >&2
    exit 1
fi
echo "CUDA devices visible to Warp: $n"
if [ "$n" -eq 0 ]; then
    echo "no CUDA device found: GPU checks skipped"
    exit 0
fi
command -v nvidia-smi > /dev/null && nvidia-smi -L
"$PY" -c "import warp as wp; wp.init(); print('warp', wp.__version__, [str(d) for d in wp.get_cuda_devices()])"

status=0

# (b) the tests marked cuda
echo "== pytest -m cuda"
"$PY" -m pytest -m cuda -q 2>&1 | tee "$OUT_DIR/pytest_cuda.log"
rc=${PIPESTATUS[0]}
if [ "$rc" -eq 5 ]; then
    echo "pytest -m cuda: no tests marked cuda were collected (exit 5): OK"
elif [ "$rc" -ne 0 ]; then
    echo "pytest -m cuda FAILED (exit $rc)"
    status=$rc
fi

# (c) the simulator benchmark on the GPU (numpy / PyBullet columns still run on the CPU, for the ratios)
echo "== benchmark_simulator.py --quick --device cuda"
"$PY" benchmarks/benchmark_simulator.py --quick --device cuda --json "$OUT_DIR/bench_cuda.json" 2>&1 \
    | tee "$OUT_DIR/bench_cuda.txt"
rc=${PIPESTATUS[0]}
if [ "$rc" -ne 0 ]; then
    echo "benchmark FAILED (exit $rc)"
    [ "$status" -eq 0 ] && status=$rc
fi

echo "outputs in $OUT_DIR: pytest_cuda.log bench_cuda.txt bench_cuda.json"
exit "$status"

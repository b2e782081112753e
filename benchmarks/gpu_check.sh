#!/usr/bin/env bash
# GPU checks for warpmuscle: is a CUDA device visible to Warp, the tests marked `cuda`, the
# simulator benchmark on the GPU, and the real job: the whole default study (`warpmuscle run`) on
# the CPU and with --device cuda, their moment arms compared (every `moment_arm` dataset; fibres by
# their mean per frame) within TOL_CM (default 0.1 cm RMS per dataset: float32 atomics sum in a
# different order on the GPU and the contacts amplify it, so bit equality is not expected).
#
# Run from anywhere:  bash benchmarks/gpu_check.sh        (STUDY=0 skips the study; TOL_CM=0.1)
# Outputs go to ${OUT:-/tmp}: pytest_cuda.log, bench_cuda.txt, bench_cuda.json, study_cpu.h5,
# study_cuda.h5, study_compare.txt (with the wall time of each run).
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

# (d) the default study on the CPU and on CUDA, moment arms compared
if [ "${STUDY:-1}" != "0" ]; then
    echo "== warpmuscle run (default study): cpu, then cuda"
    WM="$(dirname "$PY")/warpmuscle"
    [ -x "$WM" ] || WM="$PY -m warpmuscle.cli"
    CACHE="$OUT_DIR/study_cache"
    for dev in cpu cuda; do
        rm -f "$OUT_DIR/study_$dev.h5"
        t0=$SECONDS
        $WM run --device "$dev" --output "$OUT_DIR/study_$dev.h5" --cache-dir "$CACHE" > "$OUT_DIR/study_$dev.log" 2>&1
        rc=$?
        echo "study on $dev: exit $rc, wall $((SECONDS - t0)) s" | tee -a "$OUT_DIR/study_compare.txt"
        # a non-zero exit with a written file means the study finished but flagged something (for
        # example unsettled frames); no file means it failed
        if [ ! -f "$OUT_DIR/study_$dev.h5" ]; then
            echo "study on $dev FAILED (exit $rc, no output); log: $OUT_DIR/study_$dev.log"
            [ "$rc" -eq 0 ] && rc=1
            [ "$status" -eq 0 ] && status=$rc
        fi
    done
    "$PY" benchmarks/compare_moment_arms.py "$OUT_DIR/study_cpu.h5" "$OUT_DIR/study_cuda.h5" \
        --tol-cm "${TOL_CM:-0.1}" 2>&1 | tee -a "$OUT_DIR/study_compare.txt"
    rc=${PIPESTATUS[0]}
    if [ "$rc" -ne 0 ]; then
        echo "CPU and CUDA moment arms differ by more than ${TOL_CM:-0.1} cm RMS (or a run is missing)"
        [ "$status" -eq 0 ] && status=$rc
    fi
fi

echo "outputs in $OUT_DIR: pytest_cuda.log bench_cuda.txt bench_cuda.json study_*.h5 study_compare.txt"
exit "$status"

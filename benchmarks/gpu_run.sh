#!/usr/bin/env bash
# One device call: environment, the GPU benchmark of this tree (and of an older tree in .old/,
# if present, for a same-machine ratio), then the closed-loop tests on the GPU.
# Writes JSON and logs under $OUT (or ./gpu_out). BATCHES=... chooses the batch sizes.
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
ROOT=$PWD
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv | tee "$OUT/gpu.txt"
python -c "import jax, numpy; print('jax', jax.__version__, 'numpy', numpy.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"
run_bench() {  # tree label
  (cd "$1" && PYTHONPATH=$1 timeout 240 python -m benchmarks --json --skip-baselines --rtol 1e-6 \
     --loop unrolled --batches "${BATCHES:-65536,262144}" > "$OUT/bench_$2.json" 2> "$OUT/bench_$2.log")
  tail -n 2 "$OUT/bench_$2.log"
}
run_bench "$ROOT" current
[ -d "$ROOT/.old/smrlc_jax" ] && run_bench "$ROOT/.old" old
if python -c "import pytest" 2>/dev/null; then
  PYTHONPATH=$ROOT timeout ${TEST_TIMEOUT:-200} python -m pytest -q -x -p no:cacheprovider tests/test_sim.py \
    > "$OUT/pytest_gpu.log" 2>&1; tail -n 3 "$OUT/pytest_gpu.log"
else
  echo "pytest not installed on this machine: GPU tests skipped" | tee "$OUT/pytest_gpu.log"
fi

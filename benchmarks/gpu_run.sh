#!/usr/bin/env bash
# One device call: environment, then the GPU benchmarks in several loop layouts, then the
# closed-loop tests on the GPU. Writes JSON and logs under $OUT (or ./gpu_out).
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export PYTHONPATH=$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv | tee "$OUT/gpu.txt"
python -c "import jax, numpy; print('jax', jax.__version__, 'numpy', numpy.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"
for cfg in "unrolled 1" "unrolled 4" "rolled 1"; do
  set -- $cfg
  timeout 240 python -m benchmarks --json --skip-baselines --rtol 1e-6 --loop "$1" --unroll "$2" \
    --batches ${BATCHES:-65536} > "$OUT/bench_$1_$2.json" 2> "$OUT/bench_$1_$2.log"
  tail -n 3 "$OUT/bench_$1_$2.log"
done

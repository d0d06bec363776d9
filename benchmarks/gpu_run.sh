#!/usr/bin/env bash
# One device call: environment, then the GPU steps named in STEPS (default: all), each under its
# own timeout, writing JSON and logs under $OUT (or ./gpu_out).
#   f64    the kernel and XLA in float64 and float32 at F64_BATCH, each against float64 XLA
#   xla    the XLA closed-loop benchmark of this tree (and of an older tree in .old/, if present,
#          for a same-machine ratio); BATCHES=... chooses the batch sizes
#   fused  the Pallas kernel: self-check against simulate on the GPU, then its benchmark against
#          the XLA path in the same process (FUSED_BATCHES, FUSED_BS)
#   mjx    the MJX plant against the analytic plant (needs mujoco + mujoco-mjx: carry the wheels
#          in WHEELS=dir, installed into /tmp/site)
#   scale  rollout-steps/s against batch, N and joints
#   grad   the tuning loss's value-and-gradient against its forward (GRAD_BATCH: a batch or a comma
#          list, default 4096; GRAD_VARIANTS: default forward mode then reverse mode;
#          GRAD_LOOP=auto|rolled|unrolled; GRAD_PERIODS, default 10)
#   mc     `smrlc sweep` of data/sweeps/rtz_circle_mc.toml (every disturbance of the file) at
#          MC_SAMPLES (default 262144) with --backend fused, then xla, in one process each
#   fgrad  the tuning loss's value and gradient through the fused kernel against its forward and
#          XLA's forward and reverse modes (benchmarks/bench_fused_grad.py; FGRAD_MODES,
#          FGRAD_BATCH default 16384, FGRAD_XLA_BATCH default 4096, FGRAD_TIMEOUT)
#   tune16k  end to end: `smrlc tune` of tuning/configs/rtz_circle_robust.toml with 16 384 training
#          and 16 384 held-out robots, 40 steps and the random search (TUNE_TIMEOUT), timed
#          (writes tuned.toml: the GPU image lacks tomli_w; carry its wheel, e.g.
#          `pip download tomli_w --no-deps -d results/whl_tomli`, and set WHEELS=results/whl_tomli)
#   tests  tests/test_sim.py and tests/test_fused.py on the GPU (TESTS=... to choose)
# Example: STEPS="fused mjx" WHEELS=results/whl312 bash benchmarks/gpu_run.sh
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
ROOT=$PWD
STEPS=${STEPS:-"fused xla mjx scale tests"}
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv | tee "$OUT/gpu.txt"
python -c "import jax, numpy; print('jax', jax.__version__, 'numpy', numpy.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"
if [ -n "${WHEELS:-}" ] && [ -d "$WHEELS" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site "$WHEELS"/*.whl > "$OUT/wheels.log" 2>&1 && export PYTHONPATH=/tmp/site
  tail -n 2 "$OUT/wheels.log"
fi
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH}
has() { case " $STEPS " in *" $1 "*) return 0;; *) return 1;; esac; }
stamp() { echo "== $1 $(date +%T)"; }

run_bench() {  # tree label
  (cd "$1" && PYTHONPATH=$1${PYTHONPATH:+:$PYTHONPATH} timeout 240 python -m benchmarks --json --skip-baselines --rtol 1e-6 \
     --loop unrolled --batches "${BATCHES:-65536,262144}" > "$OUT/bench_$2.json" 2> "$OUT/bench_$2.log")
  tail -n 2 "$OUT/bench_$2.log"
}
if has fused; then
  stamp fused-selftest
  timeout "${SELFTEST_TIMEOUT:-200}" python -m benchmarks.bench_fused --selftest --json > "$OUT/fused_selftest.json" 2> "$OUT/fused_selftest.log"
  echo "rc=$?"; tail -n 15 "$OUT/fused_selftest.log"
  stamp fused-bench
  timeout "${FUSED_TIMEOUT:-360}" python -m benchmarks.bench_fused --json --periods 2 \
    --batches "${FUSED_BATCHES:-65536,262144}" --block-size "${FUSED_BS:-128,256}" \
    > "$OUT/bench_fused.json" 2> "$OUT/bench_fused.log"
  echo "rc=$?"; tail -n 15 "$OUT/bench_fused.log"; head -c 3000 "$OUT/bench_fused.json"; echo
fi
if has mc; then
  for be in ${MC_BACKENDS:-fused xla}; do
    stamp "mc-sweep-$be"
    timeout "${MC_TIMEOUT:-300}" python -m smrlc_jax sweep --config data/sweeps/rtz_circle_mc.toml \
      --samples "${MC_SAMPLES:-262144}" --backend "$be" --out "/tmp/mc_$be" --force --no-plots \
      --quiet > "$OUT/mc_$be.log" 2>&1
    echo "rc=$?"; tail -n 4 "$OUT/mc_$be.log"
    python -c "import json,sys; s=json.load(open('/tmp/mc_$be/summary.json')); json.dump(s['provenance'], sys.stdout, indent=1)" > "$OUT/mc_$be.json" 2>&1
    head -c 1500 "$OUT/mc_$be.json"; echo
  done
fi
if has f64; then
  stamp fused-float64-check
  timeout "${F64_TIMEOUT:-200}" python -m benchmarks.bench_fused --json --periods 2 --block-size 128 \
    --float64-check "${F64_BATCH:-65536}" > "$OUT/fused_f64.json" 2> "$OUT/fused_f64.log"
  echo "rc=$?"; tail -n 6 "$OUT/fused_f64.log"
fi
if has xla; then
  stamp xla
  run_bench "$ROOT" current
  [ -d "$ROOT/.old/smrlc_jax" ] && run_bench "$ROOT/.old" old
fi
if has mjx; then
  stamp mjx
  timeout "${MJX_TIMEOUT:-300}" python -m benchmarks.bench_mjx --batches "${MJX_BATCHES:-1,4096,65536}" --threads 1,16 \
    --out "$OUT/bench_mjx_gpu.json" > "$OUT/bench_mjx.log" 2>&1
  echo "rc=$?"; tail -n 25 "$OUT/bench_mjx.log"
fi
if has scale; then
  stamp scale
  timeout "${SCALE_TIMEOUT:-300}" python -m benchmarks.bench_scale --json --sweeps "${SCALE_SWEEPS:-batch,N,joints}" --out "$OUT/scale" > "$OUT/scale_gpu.json" 2> "$OUT/scale.log"
  echo "rc=$?"; tail -n 25 "$OUT/scale.log"
fi
if has grad; then
  gbs=${GRAD_BATCH:-4096}
  for gb in ${gbs//,/ }; do  # one batch or a comma list, each its own run
    stamp "grad batch $gb"
    timeout "${GRAD_TIMEOUT:-240}" python -m benchmarks.bench_grad --batch "$gb" --periods "${GRAD_PERIODS:-10}" \
      --repeats 3 --variants "${GRAD_VARIANTS:-forward,default}" --loop "${GRAD_LOOP:-auto}" \
      --out "$OUT/bench_grad_gpu_b$gb.json" > "$OUT/bench_grad_b$gb.log" 2>&1
    echo "rc=$?"; tail -n 6 "$OUT/bench_grad_b$gb.log"
  done
fi
if has fgrad; then
  stamp fgrad
  timeout "${FGRAD_TIMEOUT:-500}" python -m benchmarks.bench_fused_grad --json \
    --modes "${FGRAD_MODES:-check,fused_forward,fused,forward,xla_forward,reverse}" \
    --batch "${FGRAD_BATCH:-16384}" --xla-batch "${FGRAD_XLA_BATCH:-4096}" --repeats "${FGRAD_REPEATS:-2}" \
    > "$OUT/bench_fused_grad.json" 2> "$OUT/bench_fused_grad.log"
  echo "rc=$?"; grep -v '"grad_' "$OUT/bench_fused_grad.log" | tail -n 20 | cut -c1-900
fi
if has tune16k; then
  stamp tune16k
  python - <<'PY'
import re
s = open("tuning/configs/rtz_circle_robust.toml").read()
s = re.sub(r"(?m)^train = .*$", "train = 16384", s)
s = re.sub(r"(?m)^heldout = .*$", "heldout = 16384", s)
open("tuning/configs/_gpu_robust_16k.toml", "w").write(s)
PY
  t0=$SECONDS
  timeout "${TUNE_TIMEOUT:-400}" python -m smrlc_jax tune --config tuning/configs/_gpu_robust_16k.toml \
    --out /tmp/tune16k --force --quiet > "$OUT/tune16k.log" 2>&1
  echo "rc=$? wall $((SECONDS - t0)) s"; tail -n 25 "$OUT/tune16k.log"
  cp /tmp/tune16k/summary.json "$OUT/tune16k_summary.json" 2>/dev/null
fi
if has tests; then
  stamp tests
  if python -c "import pytest" 2>/dev/null; then
    timeout "${TEST_TIMEOUT:-200}" python -m pytest -q -x -p no:cacheprovider ${TESTS:-tests/test_fused.py tests/test_sim.py} \
      > "$OUT/pytest_gpu.log" 2>&1; tail -n 3 "$OUT/pytest_gpu.log"
  else
    echo "pytest not installed on this machine: GPU tests skipped" | tee "$OUT/pytest_gpu.log"
  fi
fi
stamp done

"""What each disturbance model costs in the fused kernel (GPU; interpret mode elsewhere).

The paper's SMRLC experiment (rtz_circle, float32), a batch of rollouts whose every plant
parameter varies (as a Monte-Carlo sweep's samples do), then the models of
``data/sweeps/rtz_circle_mc.toml`` added one at a time: rollout-steps/s and compile time of each
variant, in one process (the same machine and compiler for all rows).

    python -m benchmarks.bench_fused_models --batch 65536 --periods 1 --json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax import config
from smrlc_jax.disturbance import Disturbance, StribeckParams, with_stribeck
from smrlc_jax.fused import simulate_fused


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def _inputs(cfg, B, models: set):
    """(plant, params, nominal, disturbance, keys) with every plant field per rollout."""
    rng = np.random.default_rng(0)
    base = cfg.plant_params
    n = cfg.experiment.plant.n_dof

    def per(x):
        x = np.asarray(x, np.float32)
        return jnp.asarray(x * rng.lognormal(0.0, 0.05, (B,) + x.shape).astype(np.float32))

    params = type(base)(*[per(x) for x in base])
    plant = cfg.experiment.plant
    if "stribeck" in models:
        plant = with_stribeck(plant)
        params = StribeckParams(
            params, jnp.asarray(rng.uniform(0, 0.5, (B, n)), jnp.float32), jnp.full((n,), 0.02)
        )
    d = {}
    if "q0" in models:
        d["q0_offset"] = jnp.asarray(rng.normal(0, 1e-3, (B, n)), jnp.float32)
    if "periodic" in models:
        d["periodic_cos"] = jnp.asarray(rng.uniform(0, 1, (B, 3, n)), jnp.float32)
        d["periodic_sin"] = jnp.asarray(rng.uniform(0, 1, (B, 3, n)), jnp.float32)
    if "torque_noise" in models:
        d["torque_noise_std"] = jnp.asarray([0.1, 1.0, 1.0], jnp.float32)
    if "steps" in models:
        d["step_times"] = jnp.asarray(rng.uniform(0, 10, (B, 1)), jnp.float32)
        d["step_torques"] = jnp.asarray(rng.normal(0, 1, (B, 1, n)), jnp.float32)
    if "quantization" in models:
        d["quantization"] = jnp.asarray([6e-6, 1e-6, 1e-6], jnp.float32)
    keys = jax.random.split(jax.random.key(0), B)
    return plant, params, Disturbance(**d) if d else None, keys


VARIANTS = [
    ("params_per_rollout", set()),
    ("+stribeck", {"stribeck"}),
    ("+torque_noise", {"torque_noise"}),
    ("+periodic", {"periodic"}),
    ("+steps_q0_quant", {"steps", "q0", "quantization"}),
    (
        "all_of_rtz_circle_mc",
        {"stribeck", "torque_noise", "periodic", "steps", "q0", "quantization"},
    ),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument("--periods", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--variants", default=None, help="comma-separated names (default: all)")
    ap.add_argument("--inner", default="unrolled,loop", help="unrolled, loop or both (comma)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    import dataclasses

    cfg = config.load(None, experiment={"periods": args.periods})
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "jax": jax.__version__,
        "device": jax.devices()[0].device_kind,
        "dtype": "float32",
        "batch": args.batch,
        "periods": args.periods,
        "variants": {},
    }
    want = None if args.variants is None else set(args.variants.split(","))
    for name, models in VARIANTS:
        if want is not None and name not in want:
            continue
        plant, params, dist, keys = _inputs(cfg, args.batch, models)
        exp = dataclasses.replace(cfg.experiment, plant=plant)
        for inner in args.inner.split(","):
            unroll = inner == "unrolled"

            def run(p, d, k, exp=exp, unroll=unroll):
                return simulate_fused(exp, cfg.gains, p, None, d, k, unroll_inner=unroll).metrics

            fn = jax.jit(run)
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params, dist, keys))
            compile_s = time.perf_counter() - t0
            best = float("inf")
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(params, dist, keys))
                best = min(best, time.perf_counter() - t0)
            rate = args.batch * exp.periods * exp.steps_per_period / best
            key = f"{name}/{inner}"
            out["variants"][key] = {
                "rollout_steps_per_s": rate,
                "run_s": best,
                "compile_s": compile_s,
            }
            _log(f"{key}: {rate:.3g} rollout-steps/s, first call (compile) {compile_s:.1f} s")
    print(json.dumps(out) if args.json else "done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Gradient cost and memory of the tuning loss: the default circle, 10 periods × 10 000 steps.

    python benchmarks/bench_grad.py [--batch 64] [--periods 10] [--repeats 3] [--no-remat]
                                    [--out benchmarks/results/bench_grad.json]

Runs the forward pass and the value-and-gradient of the simulated tuning loss (``tune.objective``:
batch-mean last-period RMS error of the R-θ-Z robot on the spatial circle, boundary-layer
surrogate at δ = 0.01, a Monte-Carlo batch of friction samples, free Λ, Γ, K, Q, K_L) each in a
fresh child process, so that each one's peak resident memory (``ru_maxrss``, which includes the
Python interpreter, JAX and the compiled programs) is its own. Also reports XLA's own estimate
of the compiled gradient program's memory (argument + output + temporaries) and the compile and
run times (medians of ``--repeats`` runs after compiling), and the gradient's cost as a multiple
of the forward pass. ``remat`` (``jax.checkpoint`` of every block of learning steps) is on unless
``--no-remat``. Results: printed, and written as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _child(mode: str, batch: int, periods: int, repeats: int, remat: bool) -> dict:
    import dataclasses

    import jax
    import numpy as np

    from smrlc_jax import config, tune
    from smrlc_jax.disturbance import spec_from_dict

    cfg = config.load(None, experiment={"periods": periods})
    exp = dataclasses.replace(cfg.experiment, remat=remat)
    spec = spec_from_dict(
        {"plant": {"b": {"dist": "lognormal", "median": 1.0, "sigma": 0.1}}},
        plant=exp.plant,
        horizon=periods * exp.T,
    )
    bexp, batch_ = tune.make_batch(
        exp, cfg.plant_params, cfg.nominal_params, spec, n_samples=batch, seed=0
    )
    param = tune.make_parametrization(cfg.gains, ["Lambda", "Gamma", "K", "Q", "K_L"])
    problem = tune.Problem(
        exp, cfg.gains, param, tune.Loss("simulated"), tune.Surrogate(), batch_, bexp
    )
    theta = problem.theta0()
    delta = 0.01

    def loss(th):
        gains = problem.param.to_gains(th, problem.gains)
        sim = gains._replace(delta=gains.delta * 0 + delta)
        # Problem.train_exp always checkpoints; --no-remat runs the same loss with it off.
        run = problem.train_exp if remat else dataclasses.replace(problem.train_exp, remat=False)
        value, _, _ = tune.loss_of_gains(
            problem.loss, run, gains, problem.batch, reaching=exp.reaching, sim_gains=sim
        )
        return value

    fn = jax.jit(loss if mode == "forward" else jax.value_and_grad(loss))
    t0 = time.perf_counter()
    compiled = fn.lower(theta).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    xla_bytes = None
    if mem is not None:
        parts = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes")
        xla_bytes = int(sum(getattr(mem, p, 0) or 0 for p in parts))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(theta))
        times.append(time.perf_counter() - t)
    out = jax.device_get(compiled(theta))
    value = out if mode == "forward" else out[0]
    return {
        "mode": mode,
        "batch": batch,
        "periods": periods,
        "steps_per_period": exp.steps_per_period,
        "remat": remat,
        "dtype": exp.dtype,
        "compile_s": compile_s,
        "run_s_median": float(np.median(times)),
        "run_s_all": times,
        "loss": float(value),
        "xla_bytes": xla_bytes,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "rollout_steps_per_s": batch * periods * exp.steps_per_period / float(np.median(times)),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--periods", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-remat", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_grad.json"))
    ap.add_argument("--child", choices=["forward", "grad"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    remat = not args.no_remat
    if args.child:
        print(json.dumps(_child(args.child, args.batch, args.periods, args.repeats, remat)))
        return 0
    runs = {}
    for mode in ("forward", "grad"):
        cmd = [sys.executable, __file__, "--child", mode, "--batch", str(args.batch)]
        cmd += ["--periods", str(args.periods), "--repeats", str(args.repeats)]
        cmd += ["--no-remat"] if not remat else []
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=os.environ)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        runs[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
        runs[mode]["process_wall_s"] = time.perf_counter() - t
        r = runs[mode]
        print(
            f"{mode:8s} batch {r['batch']} × {r['periods']} periods × {r['steps_per_period']} "
            f"steps, remat {r['remat']}: compile {r['compile_s']:.1f} s, "
            f"run {r['run_s_median']:.2f} s "
            f"(median of {len(r['run_s_all'])}), peak RSS {r['peak_rss_bytes'] / 2**20:.0f} MiB, "
            f"XLA estimate {(r['xla_bytes'] or 0) / 2**20:.0f} MiB"
        )
    multiple = runs["grad"]["run_s_median"] / runs["forward"]["run_s_median"]
    import jax

    result = {
        "benchmark": "value-and-gradient of the tuning loss (tune.objective), default circle",
        "runs": runs,
        "gradient_cost_multiple": multiple,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "load_average_at_end": os.getloadavg(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"gradient = {multiple:.1f} × forward; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

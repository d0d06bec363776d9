"""The tuning loss's value and gradient through the fused kernel against its forward and XLA.

    python -m benchmarks.bench_fused_grad [--config tuning/configs/rtz_circle_robust.toml]
        [--batch 16384] [--periods 10] [--repeats 3] [--modes fused_forward,fused,forward,reverse]
        [--xla-batch 4096] [--check-batch 256] [--check-periods 2] [--json]

The loss is the tuning config's (default: the robust R-θ-Z tune, CVaR of the last-period RMS
error with the saturation penalty, the friction and payload Monte-Carlo batch), at the
surrogate's first width, as ``tune`` differentiates it (``tune.value_and_grad``), with
``train_periods`` = --periods. Modes, each compiled once then timed ``--repeats`` times:

- ``fused_forward``: the loss alone on the fused kernel (the reference of the ratios);
- ``fused``: value and gradient, reverse mode through the fused kernel (``fused_adjoint``);
- ``forward``, ``reverse``: value and gradient of the XLA program in forward mode (one tangent
  per free gain entry) and in reverse mode (remat), at ``--xla-batch`` (they are slow);
- ``xla_forward``: the loss alone on XLA at ``--xla-batch``;
- ``check``: the fused gradient against XLA's reverse mode at ``--check-batch`` and
  ``--check-periods`` on this device (largest difference over the largest entry).

Throughput is rollout-steps/s: batch × periods × steps per period / seconds (best of the
repeats). Memory: XLA's temporary and output sizes of each compiled program
(``memory_analysis``), and the reverse pass's own buffers per rollout
(``fused_adjoint.memory_per_rollout``). Printed, and written as JSON with the device and versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time


def _problem(config: str, batch: int, periods: int, gradient: str, backend: str):
    from smrlc_jax import cli_tune

    setup = cli_tune.read_setup(config)
    setup = dataclasses.replace(setup, n_train=batch, n_heldout=0, train_periods=periods,
                                gradient=gradient)  # fmt: skip
    problem, _ = cli_tune.build(setup, backend=backend)
    return problem


def _mem(compiled) -> dict:
    m = compiled.memory_analysis()
    if m is None:
        return {}
    return {
        "temp_bytes": int(getattr(m, "temp_size_in_bytes", 0) or 0),
        "output_bytes": int(getattr(m, "output_size_in_bytes", 0) or 0),
        "argument_bytes": int(getattr(m, "argument_size_in_bytes", 0) or 0),
    }


def run_mode(config, mode, batch, periods, repeats) -> dict:
    import jax

    from smrlc_jax import tune
    from smrlc_jax.fused_adjoint import memory_per_rollout

    gradient = {"fused": "fused", "forward": "forward", "reverse": "reverse"}.get(mode, "reverse")
    backend = "fused" if mode.startswith("fused") else "xla"
    problem = _problem(config, batch, periods, gradient, backend)
    theta = problem.theta0()
    delta = problem.surrogate.delta(0, 40) if problem.uses_surrogate else None
    if mode in ("fused_forward", "xla_forward"):
        if mode == "fused_forward":
            obs = lambda g: tune.observe_fused(
                problem.train_exp, g, problem.batch, problem.loss.simulated.torque_stats
            )
        else:
            obs = lambda g: tune.observe(
                problem.train_exp, g, problem.batch, problem.loss.simulated.torque_stats
            )

        def f(th):
            gains, sim = tune._gains_pair(problem, th, delta)
            return tune._loss_of_observation(problem, gains, obs(sim))[0]

    else:
        f = tune.value_and_grad(problem, delta)
    fj = jax.jit(f)
    t0 = time.perf_counter()
    compiled = fj.lower(theta).compile()
    compile_s = time.perf_counter() - t0
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = compiled(theta)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    exp = problem.train_exp
    steps = batch * exp.periods * exp.steps_per_period
    value = out[0] if isinstance(out, tuple) else out
    res = {
        "mode": mode,
        "gradient_mode": problem.gradient_mode
        if mode not in ("fused_forward", "xla_forward")
        else None,
        "batch": batch,
        "periods": exp.periods,
        "steps_per_period": exp.steps_per_period,
        "dtype": exp.dtype,
        "compile_s": compile_s,
        "times_s": times,
        "best_s": min(times),
        "rollout_steps_per_s": steps / min(times),
        "loss": float(value),
        **_mem(compiled),
    }
    if mode == "fused":
        g = out[1]
        res["grad_norm"] = float(sum(float((v * v).sum()) for v in g.values()) ** 0.5)
        stats = problem.loss.simulated.torque_stats
        res["adjoint_values_per_rollout"] = memory_per_rollout(exp, stats)
    return res


def check(config, batch, periods) -> dict:
    """The fused gradient against XLA's reverse mode on the same batch (this device, dtype)."""
    import numpy as np

    from smrlc_jax import tune

    out = {}
    for gradient in ("fused", "reverse"):
        problem = _problem(
            config, batch, periods, gradient, "fused" if gradient == "fused" else "xla"
        )
        theta = problem.theta0()
        delta = problem.surrogate.delta(0, 40) if problem.uses_surrogate else None
        v, g = tune.value_and_grad(problem, delta)(theta)
        out[gradient] = (float(v), {k: np.asarray(x) for k, x in g.items()})
    (vf, gf), (vr, gr) = out["fused"], out["reverse"]
    scale = max(float(np.max(np.abs(x))) for x in gr.values())
    err = max(float(np.max(np.abs(gf[k] - gr[k]))) for k in gr) / scale
    return {
        "mode": "check",
        "batch": batch,
        "periods": periods,
        "loss_fused": vf,
        "loss_xla": vr,
        "grad_max_abs_diff_over_max_abs": err,
        "grad_fused": {k: v.tolist() for k, v in gf.items()},
        "grad_xla": {k: v.tolist() for k, v in gr.items()},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tuning/configs/rtz_circle_robust.toml")
    p.add_argument("--batch", type=int, default=16384)
    p.add_argument("--xla-batch", type=int, default=4096)
    p.add_argument("--periods", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--modes", default="fused_forward,fused,xla_forward,forward,reverse")
    p.add_argument("--check-batch", type=int, default=256)
    p.add_argument("--check-periods", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    import jax

    from smrlc_jax import __version__

    dev = jax.devices()[0]
    record = {
        "date": time.strftime("%Y-%m-%d"),
        "device": getattr(dev, "device_kind", str(dev)),
        "platform": dev.platform,
        "jax": jax.__version__,
        "smrlc_jax": __version__,
        "python": platform.python_version(),
        "config": args.config,
        "results": [],
    }
    for mode in args.modes.split(","):
        b = args.batch if mode.startswith("fused") else args.xla_batch
        if mode == "check":
            b = args.check_batch
        print(f"== {mode} batch {b}", file=sys.stderr, flush=True)
        try:
            if mode == "check":
                r = check(args.config, b, args.check_periods)
            else:
                r = run_mode(args.config, mode, b, args.periods, args.repeats)
        except Exception as err:  # noqa: BLE001 - one mode failing must not lose the others
            r = {"mode": mode, "batch": b, "error": f"{type(err).__name__}: {err}"[:2000]}
        print(json.dumps(r), file=sys.stderr, flush=True)
        record["results"].append(r)
    by = {r["mode"]: r for r in record["results"] if "best_s" in r}
    if "fused" in by and "fused_forward" in by:
        record["fused_gradient_over_fused_forward"] = (
            by["fused"]["best_s"] / by["fused_forward"]["best_s"]
        )
    for m in ("forward", "reverse"):
        if m in by and "fused" in by:
            record[f"fused_speedup_over_xla_{m}"] = (
                by["fused"]["rollout_steps_per_s"] / by[m]["rollout_steps_per_s"]
            )
    print(json.dumps(record, indent=1) if args.json else record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

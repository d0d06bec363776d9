"""Gradient cost and memory of the tuning loss: the default circle, 10 periods × 10 000 steps.

    python -m benchmarks.bench_grad [--batch 64] [--periods 10] [--repeats 5]
        [--variants default,period+block,block+acceleration] [--periods-list 2,5,10,20]
        [--no-remat] [--none-max-periods 5] [--loop auto|rolled|unrolled] [--split]
        [--out benchmarks/results/bench_grad.json]

The loss is what ``tune`` differentiates (``tune.loss_of_gains`` on ``Problem.train_exp``):
batch-mean last-period RMS error of the R-θ-Z robot on the spatial circle, boundary-layer
surrogate at δ = 0.01 (the training law when the user's law is sgn), a Monte-Carlo batch of
friction samples, free Λ, Γ, K, Q, K_L. Each variant is a value of ``Experiment.remat``:
``default`` (``remat=True`` = ``sim.default_remat(plant)``, what ``tune`` uses in reverse mode),
``period+block`` (what ``remat=True`` meant for MJX and planar2 before), ``block+acceleration``,
any other levels joined by '+', ``none`` (``remat=False``: every step's
residuals stored; ``--no-remat`` adds it), and ``forward`` (forward mode,
``smrlc_jax.derivatives.value_and_grad_forward``: one tangent per gain entry, nothing stored). A suffix sets how the batch is vmapped: ``@vmap`` one
vmap over all samples, ``@g64`` groups of 64 one after another; none: what ``tune`` uses
(``tune.gradient_group()``: groups of 8 on the CPU, one vmap on accelerators).

Per variant, one fresh child process compiles the jitted forward of the loss and its jitted
``jax.value_and_grad``, runs them alternately ``--repeats`` times (so both see the same machine
load) and reports the best and the median of each, the gradient's cost as a multiple of the
forward (best over best; and over the best forward of all, one vmap over the batch, from a
separate forward-only child), XLA's estimate of the gradient program's temporary memory
(``compiled.memory_analysis()``) and the process's peak resident memory (``ru_maxrss``: it
includes the interpreter, JAX and both compiled programs; a forward-only child gives the
baseline). ``--split`` also times the two halves of a reverse-mode gradient apart: ``jax.vjp``'s
forward (the primal, storing what the pullback needs) and the pullback (recomputation under the
checkpoints, then the transposed program). ``--periods-list`` adds a table of memory against the number of periods (one
gradient run per point). Results: printed, and written as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VARIANTS = ("default", "period+block", "block+acceleration")


def _remat(variant: str):
    v = variant.partition("@")[0]
    return {"none": False, "default": True, "forward": False}.get(v, v)


def _mode(variant: str) -> str:
    """'forward' (forward-mode over the 15 gain entries, nothing checkpointed) or 'reverse'."""
    return "forward" if variant.partition("@")[0] == "forward" else "reverse"


def _group(variant: str):
    """Samples per vmapped group: '@vmap' one vmap, '@gN' groups of N, else what tune uses."""
    from smrlc_jax import tune

    g = variant.partition("@")[2]
    if g == "vmap":
        return None
    return int(g[1:]) if g.startswith("g") else tune.gradient_group()


def _label(res: dict) -> str:
    v = res["variant"].partition("@")[0]
    levels = "+".join(res["remat_levels"])
    label = {"default": f"True = {levels}", "none": "False", "forward": "forward mode"}.get(v, v)
    return label + f" (group {res.get('group') or 'all'})"


EXPERIMENT: str | None = None  # --experiment: an experiment TOML instead of the default circle


def _problem(batch: int, periods: int, loop: str = "auto"):
    from smrlc_jax import config, tune
    from smrlc_jax.disturbance import spec_from_dict

    cfg = config.load(EXPERIMENT, experiment={"periods": periods})
    exp = dataclasses.replace(cfg.experiment, loop=loop)
    spec = spec_from_dict(
        {"plant": {"b": {"dist": "lognormal", "median": 1.0, "sigma": 0.1}}},
        plant=exp.plant,
        horizon=periods * exp.T,
    )
    bexp, batch_ = tune.make_batch(
        exp, cfg.plant_params, cfg.nominal_params, spec, n_samples=batch, seed=0
    )
    param = tune.make_parametrization(cfg.gains, ["Lambda", "Gamma", "K", "Q", "K_L"])
    return tune.Problem(
        exp, cfg.gains, param, tune.Loss("simulated"), tune.Surrogate(), batch_, bexp
    )


def _loss(problem, variant: str, delta: float = 0.01):
    from smrlc_jax import tune

    run = dataclasses.replace(problem.train_exp, remat=_remat(variant))

    def loss(th):
        gains = problem.param.to_gains(th, problem.gains)
        sim = gains._replace(delta=gains.delta * 0 + delta)
        value, _, _ = tune.loss_of_gains(
            problem.loss,
            run,
            gains,
            problem.batch,
            reaching=problem.experiment.reaching,
            sim_gains=sim,
            group=_group(variant),
        )
        return value

    return loss, run


def _xla_temp(compiled) -> int | None:
    mem = compiled.memory_analysis()
    return None if mem is None else int(getattr(mem, "temp_size_in_bytes", 0) or 0)


def _rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _child(
    mode: str,
    variant: str,
    batch: int,
    periods: int,
    repeats: int,
    loop: str = "auto",
    split: bool = False,
) -> dict:
    import jax
    import numpy as np

    from smrlc_jax import derivatives, sim

    problem = _problem(batch, periods, loop)
    theta = problem.theta0()
    loss, run = _loss(problem, variant)
    out = {
        "mode": mode,
        "variant": variant,
        "remat": _remat(variant),
        "gradient_mode": _mode(variant),
        "group": _group(variant),
        "remat_levels": [x for x in sim.REMAT_LEVELS if x in run.remat_levels],
        "batch": batch,
        "periods": periods,
        "steps_per_period": run.steps_per_period,
        "dtype": run.dtype,
        "reaching": run.reaching,
        "loop": "rolled" if run.rolled else "unrolled",
    }
    t0 = time.perf_counter()
    fwd = jax.jit(loss).lower(theta).compile()
    out["forward_compile_s"] = time.perf_counter() - t0
    if mode == "forward":
        times = []
        jax.block_until_ready(fwd(theta))
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(fwd(theta))
            times.append(time.perf_counter() - t)
        out.update(forward_s=times, loss=float(fwd(theta)), peak_rss_bytes=_rss())
        return out
    t0 = time.perf_counter()
    grad = jax.jit(derivatives.value_and_grad(loss, _mode(variant))).lower(theta).compile()
    out["grad_compile_s"] = time.perf_counter() - t0
    out["grad_xla_temp_bytes"] = _xla_temp(grad)
    out["peak_rss_after_compile_bytes"] = _rss()
    value, g = grad(theta)  # warm-up (and the values)
    out["loss"] = float(value)
    out["grad_K"] = np.asarray(g["K"]).tolist()
    split = split and _mode(variant) == "reverse" and mode == "grad"
    if split:  # the reverse pass in its two halves: jax.vjp's forward, then the pullback
        lin = jax.jit(lambda th: jax.vjp(loss, th)).lower(theta).compile()
        value, pullback = lin(theta)
        bwd = jax.jit(lambda f, ct: f(ct)).lower(pullback, jax.numpy.ones_like(value)).compile()
        jax.block_until_ready(bwd(pullback, jax.numpy.ones_like(value)))
    f_times, g_times, l_times, b_times = [], [], [], []
    for _ in range(repeats if mode == "grad" else 1):
        if mode == "grad":
            t = time.perf_counter()
            jax.block_until_ready(fwd(theta))
            f_times.append(time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(grad(theta))
        g_times.append(time.perf_counter() - t)
        if split:
            t = time.perf_counter()
            value, pullback = jax.block_until_ready(lin(theta))
            l_times.append(time.perf_counter() - t)
            ct = jax.numpy.ones_like(value)
            t = time.perf_counter()
            jax.block_until_ready(bwd(pullback, ct))
            b_times.append(time.perf_counter() - t)
            del pullback
    out.update(forward_s=f_times, grad_s=g_times, peak_rss_bytes=_rss())
    if split:
        out.update(linearize_s=l_times, pullback_s=b_times)
    return out


def _spawn(mode, variant, batch, periods, repeats, loop="auto", split=False) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.bench_grad", "--child", mode, "--variant", variant]
    cmd += ["--batch", str(batch), "--periods", str(periods), "--repeats", str(repeats)]
    cmd += ["--loop", loop] + (["--split"] if split else [])
    cmd += ["--experiment", EXPERIMENT] if EXPERIMENT else []
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=os.environ)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"child {mode} {variant} P={periods} failed ({proc.returncode})")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["process_wall_s"] = time.perf_counter() - t
    return res


def _cpu_model() -> str:
    from smrlc_jax.results import cpu_model

    return cpu_model()


def _mib(x) -> str:
    return "—" if x is None else f"{x / 2**20:.0f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--periods", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--variants",
        default=",".join(DEFAULT_VARIANTS),
        help="comma-separated Experiment.remat values (default = True, none = False)",
    )
    ap.add_argument("--no-remat", action="store_true", help="also run remat = False ('none')")
    ap.add_argument(
        "--periods-list",
        default="",
        help="comma-separated period counts for the memory-against-steps table",
    )
    ap.add_argument(
        "--none-max-periods",
        type=int,
        default=5,
        help="in the memory table, run 'none' (about 0.4 GB per period at batch 64) up to here",
    )
    ap.add_argument(
        "--loop",
        choices=["auto", "rolled", "unrolled"],
        default="auto",
        help="Experiment.loop for forward and gradient (auto: rolled on the CPU, unrolled on GPU)",
    )
    ap.add_argument(
        "--split",
        action="store_true",
        help="also time the reverse pass's halves: jax.vjp's forward (linearize) and the pullback",
    )
    ap.add_argument(
        "--experiment",
        help="experiment TOML (e.g. data/experiments/rtz_circle_mjx.toml; default: the "
        "embedded default circle); its plant needs a friction parameter b",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_grad.json"))
    ap.add_argument("--child", choices=["forward", "grad", "memory"], help=argparse.SUPPRESS)
    ap.add_argument("--variant", default="default", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    global EXPERIMENT
    EXPERIMENT = str(Path(args.experiment).resolve()) if args.experiment else None
    if args.child:
        res = _child(
            args.child, args.variant, args.batch, args.periods, args.repeats, args.loop, args.split
        )
        print(json.dumps(res))
        return 0
    variants = [v for v in args.variants.split(",") if v]
    if args.no_remat and "none" not in variants:
        variants.append("none")

    import jax

    load0 = os.getloadavg()[0]
    base = _spawn("forward", "default@vmap", args.batch, args.periods, args.repeats, args.loop)
    f_best = min(base["forward_s"])
    S = base["steps_per_period"]
    print(
        f"value_and_grad of the tuning loss ({args.experiment or 'default circle'}): batch {args.batch}, {args.periods} periods × {S} "
        f"steps, {base['dtype']}, reaching {base['reaching']}, loop {base['loop']}; "
        f"jax {jax.__version__}, {jax.devices()[0].platform} ({_cpu_model()}, "
        f"{os.cpu_count()} cores), load average {load0:.1f}\n"
        f"forward alone (one vmap): best {f_best:.3f} s, peak RSS "
        f"{_mib(base['peak_rss_bytes'])} MiB",
        flush=True,
    )
    rows = []
    print(
        f"{'remat':36s} {'forward s':>9s} {'grad s':>8s} {'grad/fwd':>8s} {'(median)':>8s} "
        f"{'grad/best fwd':>13s} "
        f"{'XLA temp MiB':>12s} {'RSS compiled':>12s} {'peak RSS MiB':>12s} {'compile s':>9s}"
    )
    for v in variants:
        r = _spawn("grad", v, args.batch, args.periods, args.repeats, args.loop, args.split)
        f, g = min(r["forward_s"]), min(r["grad_s"])
        med = (
            sorted(r["grad_s"])[len(r["grad_s"]) // 2]
            / sorted(r["forward_s"])[len(r["forward_s"]) // 2]
        )
        r["grad_over_forward"] = g / f
        r["grad_over_forward_median"] = med
        r["grad_over_best_forward"] = g / f_best
        rows.append(r)
        print(
            f"{_label(r):36s} {f:9.3f} {g:8.3f} {g / f:8.1f} {med:8.1f} {g / f_best:13.1f} "
            f"{_mib(r['grad_xla_temp_bytes']):>12s} {_mib(r['peak_rss_after_compile_bytes']):>12s} "
            f"{_mib(r['peak_rss_bytes']):>12s} {r['grad_compile_s']:9.1f}",
            flush=True,
        )
        if "linearize_s" in r:
            r["linearize_over_forward"] = min(r["linearize_s"]) / f
            r["pullback_over_forward"] = min(r["pullback_s"]) / f
            print(
                f"{'':36s} split: jax.vjp forward {r['linearize_over_forward']:.2f}× the forward, "
                f"pullback {r['pullback_over_forward']:.2f}×",
                flush=True,
            )
    memory = []
    plist = [int(p) for p in args.periods_list.split(",") if p]
    if plist:
        print(f"\nmemory against the number of steps (batch {args.batch}, {S} steps per period)")
        print(
            f"{'periods':>7s} {'steps':>8s} {'remat':36s} {'XLA temp MiB':>12s} "
            f"{'RSS compiled':>12s} {'peak RSS MiB':>12s} {'grad s (1 run)':>14s}"
        )
        for P in plist:
            fwd = _spawn("forward", "default", args.batch, P, 1, args.loop)
            memory.append(fwd)
            print(
                f"{P:7d} {P * S:8d} {'(forward only)':36s} {'—':>12s} {'—':>12s} "
                f"{_mib(fwd['peak_rss_bytes']):>12s} {min(fwd['forward_s']):14.2f}",
                flush=True,
            )
            for v in variants:
                if v == "none" and P > args.none_max_periods:
                    print(f"{P:7d} {P * S:8d} {v:36s} skipped (> --none-max-periods)")
                    continue
                r = _spawn("memory", v, args.batch, P, 1, args.loop)
                memory.append(r)
                print(
                    f"{P:7d} {P * S:8d} {_label(r):36s} {_mib(r['grad_xla_temp_bytes']):>12s} "
                    f"{_mib(r['peak_rss_after_compile_bytes']):>12s} "
                    f"{_mib(r['peak_rss_bytes']):>12s} {r['grad_s'][0]:14.2f}",
                    flush=True,
                )
    result = {
        "benchmark": "value-and-gradient of the tuning loss (tune.loss_of_gains), default circle",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "experiment": args.experiment,
        "forward_only": base,
        "variants": rows,
        "memory_vs_periods": memory,
        "host": platform.node(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average_at_end": os.getloadavg(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The fused Pallas kernel (``smrlc_jax.fused``) against the XLA path, in one invocation.

    python -m benchmarks.bench_fused --selftest             # small comparisons, any backend
    python -m benchmarks.bench_fused --batches 65536,262144 --periods 2 --block-size 128,256 --json
    python -m benchmarks.bench_fused --batches 8 --periods 1 --json    # CPU smoke (interpret mode)

The paper's experiment (data/experiments/rtz_circle.toml: R-θ-Z, SMRLC, nodal law N = 100,
Δt = 1 ms, 4 semi-implicit Euler substeps, a = 5, sgn reaching), float32, the batch being a
friction scale s ∈ [0.5, 1.5] (b and F_c per rollout, as ``python -m benchmarks``). Per batch:
the XLA path (``jax.jit(jax.vmap(simulate))``, loop 'unrolled' on a GPU) and the fused kernel
for each block size (and tanh variant) run the same rollouts; their metrics are compared (max
relative difference per metric, against float32 tolerances: both are float32 runs whose sgn
chattering amplifies last-bit differences) and each is timed: compile_s is the first call
minus the best of ``--repeats`` further calls, rollout-steps/s = batch × steps / best.
On a CPU the kernel runs in Pallas' interpret mode (a smoke test, not a benchmark).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import time_compiled
from smrlc_jax import config
from smrlc_jax.fused import default_interpret, simulate_fused
from smrlc_jax.sim import simulate

# Float32 agreement (fused vs XLA, both float32), max relative difference over rollouts and
# periods. The simulator's float32 runs sit ~4e-3 from float64 on per-joint max/rms errors and
# ~1e-4 on the end-effector error (tests/test_sim.py, tests/test_fused.py); allow that from
# both sides with margin. max|u| and rms s move with single sgn(s) flips (u jumps by 2Q), so
# they get more room.
F32_RTOL = {
    "max_abs_error": 2e-2,
    "rms_error": 2e-2,
    "rms_s": 5e-2,
    "max_abs_torque": 5e-2,
    "ee_max_error": 2e-3,
}
F64_RTOL = 1e-8  # float64 kernel vs float64 XLA (GPU: each compiler contracts FMAs its own way)
COMPARED = tuple(F32_RTOL)


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def _setup(periods, dtype="float32", loop="auto", **sections):
    cfg = config.load(experiment={"periods": periods, "dtype": dtype}, **sections)
    return cfg, dataclasses.replace(cfg.experiment, loop=loop)


def _friction_batch(cfg, batch):
    """Plant parameters with b and F_c scaled per rollout (the rest shared), and vmap axes."""
    s = jnp.linspace(0.5, 1.5, batch)[:, None]
    p = cfg.plant_params
    params = p._replace(b=jnp.asarray(p.b) * s, Fc=jnp.asarray(p.Fc) * s)
    axes = type(p)(*[0 if f in ("b", "Fc") else None for f in p._fields])
    return params, axes


def _xla_fn(cfg, exp, axes):
    def run(p):
        res = jax.vmap(
            lambda pi: simulate(exp, cfg.gains, pi, cfg.nominal_params), in_axes=(axes,)
        )(p)
        return res.metrics, res.diverged

    return jax.jit(run)


def _fused_fn(cfg, exp, **kw):
    def run(p):
        res = simulate_fused(exp, cfg.gains, p, cfg.nominal_params, **kw)
        return res.metrics, res.diverged

    return jax.jit(run)


_time = time_compiled


def _rel_diff(a, b):
    """Max over entries of |a − b| / |b| (entries where both are 0 count as 0)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.abs(a - b)
    scale = np.abs(b)
    r = np.where(d == 0, 0.0, d / np.where(scale == 0, 1.0, scale))
    return float(np.max(r)) if r.size else 0.0


def compare(out, ref, rtol):
    """Max relative differences per metric (and their 99th percentiles over rollouts), the
    number of rollouts whose diverged flags differ, and whether all are within ``rtol``."""
    (met, div), (met_r, div_r) = out, ref
    d = {name: _rel_diff(getattr(met, name), getattr(met_r, name)) for name in COMPARED}
    for name in COMPARED:
        a = np.asarray(getattr(met, name), np.float64)
        b = np.asarray(getattr(met_r, name), np.float64)
        r = np.abs(a - b) / np.where(b == 0, 1.0, np.abs(b))
        d[f"{name}_p99"] = float(np.percentile(r.reshape(r.shape[0], -1).max(axis=1), 99))
    d["diverged_mismatch"] = int(np.sum(np.asarray(div) != np.asarray(div_r)))
    tol = rtol if isinstance(rtol, dict) else dict.fromkeys(COMPARED, rtol)
    ok = d["diverged_mismatch"] == 0 and all(d[n] <= tol[n] for n in COMPARED)
    d["agree"] = bool(ok)
    return d


SPREAD_FACTOR = 1.5  # a float32 run may sit this much farther from float64 than XLA's float32


def compare_spread(out, ref64, xla32_vs_64):
    """The kernel's float32 run against the float64 XLA run, judged by how far XLA's own float32
    run is from it: per metric, max relative distance ≤ SPREAD_FACTOR × XLA's (+ 1e-6), and the
    same for the 99th percentile over rollouts. Sgn chattering makes both float32 runs drift
    from float64 by up to ~20 % on single rollouts at 65 536 of them (H100, 2026-12-14), so a
    direct float32-to-float32 tolerance says little; this criterion still fails for a kernel
    that is wrong by more than float32 rounding explains. xla32_vs_64: ``compare`` of XLA's
    float32 run with ``ref64``."""
    d, d_x = compare(out, ref64, F32_RTOL), xla32_vs_64
    ok = d["diverged_mismatch"] <= d_x["diverged_mismatch"]
    for n in COMPARED:
        for k in (n, f"{n}_p99"):
            ok = ok and d[k] <= SPREAD_FACTOR * d_x[k] + 1e-6
    return {"vs_float64": d, "xla_float32_vs_float64": d_x, "agree": bool(ok)}


def selftest(block_size=32):
    """Fused kernel vs XLA on the default backend: the small experiment of the tests in float32
    and float64, and the paper's experiment for one period in float32. Returns (ok, report)."""
    report, ok = {}, True
    small = {
        "timing": {"dt": 0.002, "substeps": 2},
        "trajectory": {"T": 2.0, "v_max": 0.4},
        "learning": {"N": 20},
    }
    batch = block_size + 8  # padding, two programs
    cases = [
        ("small_f32", 2, "float32", small, {}),
        ("small_f64", 2, "float64", small, {}),
        ("paper_f32", 1, "float32", {}, {}),
    ]
    for name, periods, dtype, sections, kw in cases:
        t0 = time.perf_counter()
        with jax.enable_x64(dtype == "float64"):
            cfg, exp = _setup(periods, dtype, **sections)
            params, axes = _friction_batch(cfg, batch)
            ref = jax.tree_util.tree_map(np.asarray, _xla_fn(cfg, exp, axes)(params))
            out = jax.tree_util.tree_map(
                np.asarray, _fused_fn(cfg, exp, block_size=block_size, **kw)(params)
            )
            d = compare(out, ref, F64_RTOL if dtype == "float64" else F32_RTOL)
        d["wall_s"] = time.perf_counter() - t0
        report[name] = d
        ok = ok and d["agree"]
        _log(
            f"selftest {name}: "
            + ", ".join(
                f"{k} {v:.2e}" if isinstance(v, float) else f"{k} {v}" for k, v in d.items()
            )
        )
    return ok, report


def float64_check(batch, periods, block_size, loop):
    """Where float32 runs disagree, which is off? The paper's experiment at ``batch``: XLA and
    the kernel in float64 and float32, each float32 run compared with the float64 XLA run, and
    the float64 kernel with it (the kernel's correctness at this batch). Returns the report."""
    runs = {}
    for dtype in ("float64", "float32"):
        with jax.enable_x64(dtype == "float64"):
            cfg, exp = _setup(periods, dtype, loop=loop)
            params, axes = _friction_batch(cfg, batch)
            for name, fn in (
                ("xla", _xla_fn(cfg, exp, axes)),
                ("fused", _fused_fn(cfg, exp, block_size=block_size)),
            ):
                runs[f"{name}_{dtype}"] = jax.tree_util.tree_map(np.asarray, fn(params))
    ref = runs["xla_float64"]
    report = {
        "batch": batch,
        "periods": periods,
        "block_size": block_size,
        "fused_float64_vs_xla_float64": compare(runs["fused_float64"], ref, F64_RTOL),
        "xla_float32_vs_xla_float64": compare(runs["xla_float32"], ref, F32_RTOL),
        "fused_float32_vs_xla_float64": compare(runs["fused_float32"], ref, F32_RTOL),
        "fused_float32_vs_xla_float32": compare(
            runs["fused_float32"], runs["xla_float32"], F32_RTOL
        ),
    }
    for k, d in report.items():
        if isinstance(d, dict):
            _log(
                f"f64 check {k}: "
                + ", ".join(f"{n} {d[n]:.2e}" for n in COMPARED)
                + f", p99 max_abs_error {d['max_abs_error_p99']:.2e}, agree {d['agree']}"
            )
    return report


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_fused")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes")
    ap.add_argument("--periods", type=int, default=None, help="periods per rollout (default 2)")
    ap.add_argument("--block-size", default="128", help="comma-separated block sizes (powers of 2)")
    ap.add_argument("--num-warps", type=int, default=None, help="Triton warps (default BS/32)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-xla", action="store_true", help="time the fused kernel only")
    ap.add_argument("--selftest", action="store_true", help="only the small comparisons")
    ap.add_argument(
        "--reference",
        choices=["float64", "float32"],
        default="float64",
        help="agreement against the float64 XLA run, judged by XLA float32's own distance "
        "(default), or directly against XLA float32 with fixed tolerances",
    )
    ap.add_argument(
        "--float64-check",
        type=int,
        default=None,
        metavar="BATCH",
        help="only: XLA and kernel in float64 and float32 at BATCH, each against float64 XLA",
    )
    ap.add_argument(
        "--json", action="store_true", help="one JSON object on stdout (logs on stderr)"
    )
    args = ap.parse_args(argv)
    backend = jax.default_backend()
    dev = jax.devices()[0]
    interpret = default_interpret()
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "jax": jax.__version__,
        "backend": backend,
        "device": getattr(dev, "device_kind", str(dev)),
        "interpret": interpret,
        "dtype": "float32",
        "methods": {},
        "agreement": {},
    }
    _log(f"device {out['device']} ({backend}), jax {jax.__version__}, interpret mode {interpret}")
    if args.selftest:
        ok, out["selftest"] = selftest()
        out["selftest_ok"] = ok
        print(json.dumps(out) if args.json else ("selftest passed" if ok else "selftest FAILED"))
        return 0 if ok else 1
    periods = args.periods or 2
    if args.float64_check:
        loop = "auto" if backend == "cpu" else "unrolled"
        bs = int(args.block_size.split(",")[0])
        out["float64_check"] = float64_check(args.float64_check, periods, bs, loop)
        print(json.dumps(out) if args.json else "done")
        return 0 if out["float64_check"]["fused_float64_vs_xla_float64"]["agree"] else 1
    default_batches = [8] if interpret else [65536, 262144]
    batches = [int(b) for b in args.batches.split(",")] if args.batches else default_batches
    block_sizes = [int(b) for b in args.block_size.split(",")]
    tanhs = ["native"]  # the kernel evaluates the shared step (smrlc_jax.step): jnp.tanh
    loop = "auto" if backend == "cpu" else "unrolled"
    cfg, exp = _setup(periods, loop=loop)
    steps_per_rollout = periods * exp.steps_per_period
    out.update(
        periods=periods,
        steps_per_rollout=steps_per_rollout,
        xla_loop=exp.loop,
        num_warps=args.num_warps,
    )
    all_ok = True
    for batch in batches:
        params, axes = _friction_batch(cfg, batch)
        steps = batch * steps_per_rollout
        ref = ref64 = None
        if not args.skip_xla and args.reference == "float64":
            with jax.enable_x64(True):
                cfg64, exp64 = _setup(periods, "float64", loop=loop)
                p64, _ = _friction_batch(cfg64, batch)
                ref64 = jax.tree_util.tree_map(np.asarray, _xla_fn(cfg64, exp64, axes)(p64))
        if not args.skip_xla:
            t, ref = _time(_xla_fn(cfg, exp, axes), params, steps, args.repeats)
            xla_vs_64 = None if ref64 is None else compare(ref, ref64, F32_RTOL)
            out["methods"][f"xla/{batch}"] = t
            _log(
                f"xla batch {batch}: {t['rollout_steps_per_s']:.3g} rollout-steps/s, "
                f"compile {t['compile_s']:.1f} s"
            )
        for bs in block_sizes:
            for th in tanhs:
                key = f"fused_bs{bs}" + ("" if th == "native" else f"_{th}")
                fn = _fused_fn(
                    cfg,
                    exp,
                    block_size=bs,
                    num_warps=args.num_warps,
                )
                try:
                    t, res = _time(fn, params, steps, args.repeats)
                except Exception as e:  # report and go on with the other variants
                    out["methods"][f"{key}/{batch}"] = {"error": f"{type(e).__name__}: {e}"[:2000]}
                    _log(f"{key} batch {batch}: FAILED {type(e).__name__}: {str(e)[:500]}")
                    all_ok = False
                    continue
                out["methods"][f"{key}/{batch}"] = t
                msg = (
                    f"{key} batch {batch}: {t['rollout_steps_per_s']:.3g} rollout-steps/s, "
                    f"compile {t['compile_s']:.1f} s"
                )
                if ref is not None:
                    d = compare(res, ref, F32_RTOL)
                    msg += "; vs xla f32 (max rel): " + ", ".join(
                        f"{k} {d[k]:.2e}" for k in COMPARED
                    )
                    if ref64 is not None:
                        d = dict(vs_xla_float32=d, **compare_spread(res, ref64, xla_vs_64))
                        e, ex = d["vs_float64"], d["xla_float32_vs_float64"]
                        msg += (
                            f"; max_abs_error vs f64 {e['max_abs_error']:.2e} "
                            f"(xla f32 {ex['max_abs_error']:.2e})"
                        )
                    out["agreement"][f"{key}/{batch}"] = d
                    all_ok = all_ok and d["agree"]
                    msg += f", agree {d['agree']}"
                    x = out["methods"][f"xla/{batch}"]["rollout_steps_per_s"]
                    t["speedup_vs_xla"] = t["rollout_steps_per_s"] / x
                _log(msg)
    out["all_ok"] = all_ok
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out["methods"].items():
            if "error" in v:
                print(f"{k:32s} FAILED")
            else:
                print(
                    f"{k:32s} {v['rollout_steps_per_s']:10.3g} rollout-steps/s   "
                    f"compile {v['compile_s']:6.1f} s"
                )
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())

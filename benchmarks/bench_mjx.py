"""The MJX plant against the analytic plant and MuJoCo's own C rollout, R-θ-Z robot (issue 7).

    python benchmarks/bench_mjx.py [--batches 1,1024] [--periods 1] [--open-steps 2000]
                                   [--threads 1,2] [--repeats 3] [--dtype float32]
                                   [--out benchmarks/results/bench_mjx.json]

Two workloads, each at batch 1 and a large batch, compile time apart (the first call is timed as
compile + run, the best of the next ``repeats`` calls as the run):

1. closed loop: the paper's SMRLC experiment (default circle, Δt = 1 ms, 4 semi-implicit Euler
   substeps, nodal law, N = 100, a = 5), vmapped over a friction scale, on the analytic plant and
   on the MJX plant built from data/models/rtz.xml. rollout-steps/s = batch × Δt-steps / s.
2. open loop (the plant alone): the same ZOH integration under a fixed torque sequence
   u(t) = G + A sin(2π f t) from slightly different initial states, on the analytic plant, the
   MJX plant, a raw ``mjx.step`` loop (MuJoCo's Euler step at h = Δt/4, no project code), and
   ``mujoco.rollout`` (the C engine, threaded, float64). The smooth Coulomb term is off in all
   four (the C engine has none; b q̇ stays). Units: Δt-steps/s (each is 4 physics steps of h).

The MJX variants (raw ``mjx.step`` too) are compiled with the options the project uses for MJX
plants (``smrlc_jax.compile_options``: on the CPU, XLA's fusion emitters off); ``--plain-jit``
compiles everything with XLA's defaults instead, for the comparison.

Before timing, the open-loop end states of the JAX variants are checked against the C rollout.
Prints a markdown table and writes JSON with the machine, versions and load average.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
from mujoco import rollout  # noqa: E402

from smrlc_jax import config  # noqa: E402
from smrlc_jax.compile_options import plant_compiler_options  # noqa: E402
from smrlc_jax.plants import RTZ  # noqa: E402
from smrlc_jax.plants import mjx as pmjx  # noqa: E402
from smrlc_jax.plants.integrate import step  # noqa: E402
from smrlc_jax.sim import simulate  # noqa: E402

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

MODEL = ROOT / "data" / "models" / "rtz.xml"
SUBSTEPS = 4
DT = 1e-3


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


PLAIN_JIT = False  # --plain-jit: XLA's defaults for every variant (the plants' options ignored)


def _options(plant):
    """The XLA options the project compiles ``plant``'s programs with (None with --plain-jit)."""
    return None if PLAIN_JIT else plant_compiler_options(plant)


def _timed(fn, args, repeats):
    """(compile_s, best run_s, output) of a jitted fn: first call = compile + run."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return max(first - best, 0.0), best, out


# --- 1. closed loop ---------------------------------------------------------------------------


def closed_loop(kind, batch, periods, dtype, repeats):
    cfg = config.load(experiment={"periods": periods, "dtype": dtype})
    exp = cfg.experiment
    if kind == "mjx":
        plant = pmjx.make_mjx_plant(MODEL)
        exp = dataclasses.replace(exp, plant=plant)
        base = plant.default_params()
    else:
        base = cfg.plant_params
    scales = jnp.linspace(0.5, 1.5, batch)

    def run(scales):
        def one(s):
            p = base._replace(b=jnp.asarray(base.b) * s, Fc=jnp.asarray(base.Fc) * s)
            return simulate(exp, cfg.gains, p).metrics.ee_max_error

        return jax.vmap(one)(scales)

    run = jax.jit(run, compiler_options=_options(exp.plant))
    compile_s, run_s, out = _timed(run, (scales,), repeats)
    steps = batch * periods * exp.steps_per_period
    return dict(
        workload="closed loop (SMRLC)",
        variant=f"{kind} plant",
        batch=batch,
        rollout_steps_per_s=steps / run_s,
        compile_s=compile_s,
        run_s=run_s,
        ee_last_mm=float(np.asarray(out)[0, -1] * 1e3),
    )


# --- 2. open loop -----------------------------------------------------------------------------


def _controls(steps):
    """(steps, 3) torques u = G + A sin(2π f t), t at Δt (N·m, N, N)."""
    t = np.arange(steps) * DT
    amp, freq = np.array([1.0, 5.0, 10.0]), np.array([0.5, 0.7, 0.9])
    return np.array([0.0, 0.0, 4.0 * 9.81]) + amp * np.sin(2 * np.pi * freq * t[:, None])


def _initial(batch):
    """(batch, 3) q0 and zero q̇0: the circle's start, spread by up to ±1 cm / ±0.01 rad."""
    spread = np.linspace(-0.01, 0.01, batch)[:, None] if batch > 1 else np.zeros((1, 1))
    return np.array([1.249, 0.316, 0.1]) + spread * np.ones(3)


def _open_loop_row(run, q0, repeats, batch, steps, variant):
    """Time ``run(q0)``; return its result row and the final (q, q̇) for the agreement check."""
    compile_s, run_s, out = _timed(run, (q0,), repeats)
    row = dict(
        workload="open loop (plant only)",
        variant=variant,
        batch=batch,
        rollout_steps_per_s=batch * steps / run_s,
        compile_s=compile_s,
        run_s=run_s,
    )
    return row, np.concatenate([np.asarray(out[0]), np.asarray(out[1])], axis=1)


def open_loop_jax(kind, batch, steps, dtype, repeats):
    if kind == "analytic":
        plant, p = RTZ, RTZ.default_params()
    else:
        plant = pmjx.make_mjx_plant(MODEL)
        p = plant.default_params()
    p = p._replace(Fc=0 * jnp.asarray(p.Fc))
    us = jnp.asarray(_controls(steps), dtype)
    q0 = jnp.asarray(_initial(batch), dtype)

    def run(q0):
        def one(q):
            def body(c, u):
                return step(plant, p, c[0], c[1], u, DT, SUBSTEPS), None

            return jax.lax.scan(body, (q, jnp.zeros_like(q)), us)[0]

        return jax.vmap(one)(q0)

    run = jax.jit(run, compiler_options=_options(plant))

    return _open_loop_row(run, q0, repeats, batch, steps, f"{kind} plant, ZOH {SUBSTEPS} substeps")


def open_loop_mjx_step(batch, steps, dtype, repeats):
    """Raw MJX: ``mjx.step`` (MuJoCo's Euler, eulerdamp off as in the model) at h = Δt/4."""
    m = mujoco.MjModel.from_xml_path(str(MODEL))
    mx = mjx.put_model(m, impl="jax")
    dx = mjx.make_data(mx, impl="jax")
    us = jnp.repeat(jnp.asarray(_controls(steps), dtype), SUBSTEPS, axis=0)
    q0 = jnp.asarray(_initial(batch), dtype)

    def run(q0):
        def one(q):
            d = dx.replace(qpos=q)

            def body(d, u):
                return mjx.step(mx, d.replace(ctrl=u)), None

            d = jax.lax.scan(body, d, us)[0]
            return d.qpos, d.qvel

        return jax.vmap(one)(q0)

    run = jax.jit(run, compiler_options=_options(pmjx.make_mjx_plant(MODEL)))

    return _open_loop_row(run, q0, repeats, batch, steps, f"raw mjx.step, h = Δt/{SUBSTEPS}")


def open_loop_c(batch, steps, nthread, repeats):
    """``mujoco.rollout`` (C engine, float64) with ``nthread`` MjData; h = Δt/4 from the model."""
    m = mujoco.MjModel.from_xml_path(str(MODEL))
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(m, spec)
    d = mujoco.MjData(m)
    x0 = np.zeros((batch, nstate))
    for i, q in enumerate(_initial(batch)):
        d.qpos[:], d.qvel[:] = q, 0.0
        mujoco.mj_getState(m, d, x0[i], spec)
    ctrl = np.repeat(_controls(steps), SUBSTEPS, axis=0)[None]
    kw = dict(control_spec=mujoco.mjtState.mjSTATE_CTRL, persistent_pool=nthread > 1)
    best = np.inf
    t0 = time.perf_counter()
    state, _ = rollout.rollout(m, datas, x0, ctrl, **kw)
    first = time.perf_counter() - t0
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = rollout.rollout(m, datas, x0, ctrl, **kw)
        best = min(best, time.perf_counter() - t0)
    # FULLPHYSICS = (time, qpos, qvel, act, ...): the end state's q and q̇
    end = state[:, -1, 1 : 1 + 2 * m.nq]
    return dict(
        workload="open loop (plant only)",
        variant=f"mujoco.rollout (C), {nthread} thread{'s' if nthread > 1 else ''}",
        batch=batch,
        rollout_steps_per_s=batch * steps / best,
        compile_s=0.0,
        run_s=best,
        first_call_s=first,
    ), end


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", default="1,256")
    ap.add_argument("--periods", type=int, default=1, help="closed-loop periods of 10 s")
    ap.add_argument("--open-steps", type=int, default=2000, help="open-loop Δt-steps")
    ap.add_argument("--threads", default=f"1,{os.cpu_count()}")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--skip-closed", action="store_true")
    ap.add_argument(
        "--plain-jit",
        action="store_true",
        help="compile every variant with XLA's defaults, ignoring the MJX plant's CPU options",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_mjx.json"))
    args = ap.parse_args(argv)
    global PLAIN_JIT
    PLAIN_JIT = args.plain_jit
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    batches = [int(b) for b in args.batches.split(",")]
    threads = sorted({int(t) for t in args.threads.split(",")})
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        load_average_start=os.getloadavg(),
        jax=jax.__version__,
        mujoco=mujoco.__version__,
        backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()],
        dtype=args.dtype,
        mjx_compiler_options=_options(pmjx.make_mjx_plant(MODEL)),
    )
    rows = []

    # agreement first: JAX variants against the C rollout at batch 1
    _, c_end = open_loop_c(1, args.open_steps, 1, 0)
    check = {}
    for label, (_, end) in {
        "analytic": open_loop_jax("analytic", 1, args.open_steps, args.dtype, 0),
        "mjx plant": open_loop_jax("mjx", 1, args.open_steps, args.dtype, 0),
        "raw mjx.step": open_loop_mjx_step(1, args.open_steps, args.dtype, 0),
    }.items():
        check[label] = float(np.max(np.abs(end - c_end)))
    meta["open_loop_end_state_max_abs_diff_vs_C"] = check
    _log(f"end state vs C rollout after {args.open_steps} Δt-steps: {check}")

    for b in batches:
        if not args.skip_closed:
            for kind in ("analytic", "mjx"):
                rows.append(closed_loop(kind, b, args.periods, args.dtype, args.repeats))
                _log(str(rows[-1]))
        for kind in ("analytic", "mjx"):
            rows.append(open_loop_jax(kind, b, args.open_steps, args.dtype, args.repeats)[0])
            _log(str(rows[-1]))
        rows.append(open_loop_mjx_step(b, args.open_steps, args.dtype, args.repeats)[0])
        _log(str(rows[-1]))
        for t in threads:
            rows.append(open_loop_c(b, args.open_steps, t, args.repeats)[0])
            _log(str(rows[-1]))
    meta["load_average_end"] = os.getloadavg()

    print("| workload | variant | batch | rollout-steps/s | compile s | run s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['workload']} | {r['variant']} | {r['batch']} | "
            f"{r['rollout_steps_per_s']:.3g} | {r['compile_s']:.1f} | {r['run_s']:.3g} |"
        )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    _log(f"wrote {args.out}")


if __name__ == "__main__":
    main()

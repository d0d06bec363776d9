"""Throughput of the SMRLC closed loop against the alternatives, in one invocation.

    python -m benchmarks --quick --json     # < 1 min on a 2-core CPU; JSON on stdout only
    python -m benchmarks                    # the full run (CPU or GPU): batches, N, joints

Same closed loop everywhere: the paper's R-θ-Z robot on the default circle (Δt = 1 ms,
4 semi-implicit Euler substeps, SMRLC with the nodal law, N = 100, a = 5), the batch being a
friction scale. rollout-steps/s = batch × Δt-steps / wall time, compile time apart (the first
call is timed as compile_s, the best of the next ``repeats`` calls as the run). Before any
timing, the NumPy loop, the vectorised NumPy loop and smrlc_jax are checked to agree. On a CPU
of several cores, the largest batches also run with the CPU split into one device per core and
the batch over them (``smrlc_jax_<n>cpu/<batch>``, in a child process; what ``smrlc sweep``
does), its first sample checked against the one-device run; ``--no-cores`` skips it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import numpy_reference as npref
from benchmarks.timing import time_compiled
from smrlc_jax import config
from smrlc_jax.cli import cpu_cores
from smrlc_jax.sim import simulate
from smrlc_jax.trajectory import reference


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def _np(params):
    return {k: np.asarray(v, np.float64) for k, v in params._asdict().items()}


def _setup(periods, N=100, dtype="float32", **exp_kw):
    cfg = config.load(experiment={"periods": periods, "dtype": dtype}, learning={"N": N})
    exp = dataclasses.replace(cfg.experiment, **exp_kw)
    return cfg, exp


def bench_jax(cfg, exp, batch, repeats=2, devices=None):
    """smrlc_jax, vmapped over a batch of friction scales; with ``devices``, the batch split over
    them (a 1-D mesh; XLA partitions the vmap, the samples never meet, so no communication)."""
    scales = jnp.linspace(0.5, 1.5, batch)
    params = jax.vmap(
        lambda s: cfg.plant_params._replace(b=cfg.plant_params.b * s, Fc=cfg.plant_params.Fc * s)
    )(scales)
    if devices is not None:
        mesh = jax.sharding.Mesh(np.array(devices), ("samples",))
        params = jax.device_put(
            params, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("samples"))
        )

    @jax.jit
    def run(p):
        res = jax.vmap(lambda pi: simulate(exp, cfg.gains, pi, cfg.nominal_params))(p)
        return res.metrics.ee_max_error, res.diverged

    steps = batch * exp.periods * exp.steps_per_period
    timing, out = time_compiled(run, params, steps, repeats)
    return {**timing, "ee_last_mm": float(out[0][0, -1] * 1e3)}


def _np_inputs(cfg, exp):
    ref = reference(exp.path, exp.plant, exp.dt)
    tables = npref.learning_tables(
        "nodal", exp.T, exp.dt, exp.a, exp.learning.N, exp.learning.kernel_slope
    )
    gains = {k: np.asarray(v) for k, v in cfg.gains._asdict().items()}
    kw = dict(
        controller="smrlc",
        law_tables=tables,
        periods=exp.periods,
        dt=exp.dt,
        a=exp.a,
        substeps=exp.substeps,
    )
    return ref, gains, kw


def bench_numpy_loop(cfg, exp):
    ref, gains, kw = _np_inputs(cfg, exp)
    t0 = time.perf_counter()
    out = npref.simulate_loop(
        ref.q, ref.qd, ref.qdd, _np(cfg.plant_params), _np(cfg.nominal_params), gains, **kw
    )
    wall = time.perf_counter() - t0
    return {
        "rollout_steps_per_s": exp.periods * exp.steps_per_period / wall,
        "compile_s": 0.0,
        "run_s": wall,
        "ee_last_mm": float(out["ee_max_error_mm"][-1]),
    }


def bench_numpy_vectorised(cfg, exp, batch):
    ref, gains, kw = _np_inputs(cfg, exp)
    s = np.linspace(0.5, 1.5, batch)
    p = _np(cfg.plant_params)
    p["b"], p["Fc"] = s[:, None] * p["b"], s[:, None] * p["Fc"]
    t0 = time.perf_counter()
    out = npref.simulate_vectorised(ref.q, ref.qd, ref.qdd, p, _np(cfg.nominal_params), gains, **kw)
    wall = time.perf_counter() - t0
    return {
        "rollout_steps_per_s": batch * exp.periods * exp.steps_per_period / wall,
        "compile_s": 0.0,
        "run_s": wall,
        "ee_last_mm": float(out["ee_max_error_mm"][0, -1]),
    }


def bench_python_control(cfg, exp, horizon_s, reaching="boundary"):
    """python-control's input_output_response on the continuous-time SMC loop (no learning)."""
    try:
        import control as ct
    except ImportError:
        return None
    from smrlc_jax.plants import RTZ

    p, nom, g = (
        _np(cfg.plant_params),
        _np(cfg.nominal_params),
        {k: np.asarray(v) for k, v in cfg.gains._asdict().items()},
    )
    path = exp.path
    qf = lambda t: np.asarray(RTZ.inverse_kinematics(path.position(jnp.asarray(t))))
    ref = reference(path, exp.plant, exp.dt)

    def table(t):
        k = int(round(t / exp.dt)) % ref.q.shape[0]
        return ref.q[k], ref.qd[k], ref.qdd[k]

    def M(par, q):
        return np.array(
            [
                par["I1"] + par["I2"] + (par["M3"] + par["M4"]) * q[1] ** 2,
                par["M3"] + par["M4"],
                par["M4"] + par["m_z_extra"],
            ]
        )

    def bias(par, q, qd):
        m34 = par["M3"] + par["M4"]
        return np.array(
            [2 * m34 * q[1] * qd[1] * qd[0], -m34 * q[1] * qd[0] ** 2, par["M4"] * par["g"]]
        )

    fr = lambda par, qd: par["b"] * qd + par["Fc"] * np.tanh(qd / par["v_s"])

    def rhs(t, x, u, params):
        q, qd, xi = x[:3], x[3:6], x[6:9]
        q_d, qd_d, qdd_d = table(t)
        e, ed = q - q_d, qd - qd_d
        s = ed + g["Lambda"] * e + g["Gamma"] * xi
        sw = np.sign(s) if reaching == "sign" else s / (np.abs(s) + g["delta"])
        tau = (
            M(nom, q) * (-g["Q"] * sw - g["K"] * s - g["Lambda"] * ed - g["Gamma"] * e + qdd_d)
            + bias(nom, q, qd)
            + fr(nom, qd)
        )
        qdd = (tau - bias(p, q, qd) - fr(p, qd)) / M(p, q)
        return np.concatenate([qd, qdd, e])

    sys_ = ct.nlsys(rhs, None, inputs=0, states=9, outputs=9)
    del qf
    t = np.arange(0, horizon_s, exp.dt)
    x0 = np.concatenate([ref.q[0], ref.qd[0], np.zeros(3)])
    t0 = time.perf_counter()
    ct.input_output_response(sys_, t, 0, x0)
    wall = time.perf_counter() - t0
    return {
        "rollout_steps_per_s": len(t) / wall,
        "compile_s": 0.0,
        "run_s": wall,
        "reaching": reaching,
    }


def check_agreement(rtol=1e-9):
    """NumPy loop, vectorised NumPy and smrlc_jax (float64) agree on a 1-period run (rms e)."""
    with jax.enable_x64(True):
        cfg, exp = _setup(1, dtype="float64")
        res = jax.jit(lambda p: simulate(exp, cfg.gains, p, cfg.nominal_params))(cfg.plant_params)
        jx = np.asarray(res.metrics.rms_error)
    ref, gains, kw = _np_inputs(cfg, exp)
    lp = npref.simulate_loop(
        ref.q, ref.qd, ref.qdd, _np(cfg.plant_params), _np(cfg.nominal_params), gains, **kw
    )
    p = _np(cfg.plant_params)
    p["b"], p["Fc"] = np.stack([p["b"]] * 2), np.stack([p["Fc"]] * 2)
    vec = npref.simulate_vectorised(ref.q, ref.qd, ref.qdd, p, _np(cfg.nominal_params), gains, **kw)
    ref_rms = lp["rms_error"]
    err_loop = float(np.max(np.abs(jx - ref_rms) / np.abs(ref_rms)))
    err_vec = float(np.max(np.abs(vec["rms_error"][0] - ref_rms) / np.abs(ref_rms)))
    ok = err_loop < rtol and err_vec < rtol
    return {"jax_vs_numpy_loop_rel": err_loop, "numpy_vectorised_vs_loop_rel": err_vec, "agree": ok}


def bench_jax_cores(batch, periods, loop, unroll, cores):
    """``bench_jax`` with the CPU as ``cores`` devices and the batch split over them, in a child
    process (the CPU is split before JAX starts; the parent keeps one device)."""
    cmd = [
        sys.executable,
        "-m",
        "benchmarks",
        "--child-cores",
        str(cores),
        "--batches",
        str(batch),
        "--periods",
        str(periods),
        "--loop",
        loop,
        "--unroll",
        str(unroll),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        _log(f"cores child failed: {proc.stderr[-2000:]}")
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks")
    ap.add_argument(
        "--quick", action="store_true", help="small run, under a minute on a 2-core CPU"
    )
    ap.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout (logs on stderr)"
    )
    ap.add_argument("--batches", default=None, help="comma-separated jax batch sizes")
    ap.add_argument("--periods", type=int, default=None)
    ap.add_argument("--loop", default="auto", choices=["auto", "rolled", "unrolled"])
    ap.add_argument("--unroll", type=int, default=1, help="scan unroll of the learning-step loop")
    ap.add_argument("--rtol", type=float, default=1e-9, help="agreement tolerance (float64)")
    ap.add_argument("--skip-baselines", action="store_true", help="only smrlc_jax (e.g. on a GPU)")
    ap.add_argument("--scale", action="store_true", help="also vary N (25, 100, 400)")
    ap.add_argument("--no-cores", action="store_true", help="skip the batch over all CPU cores")
    ap.add_argument("--child-cores", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_cores:  # one bench_jax over the CPU split into that many devices: JSON out
        jax.config.update("jax_num_cpu_devices", args.child_cores)
        cfg, exp = _setup(args.periods, loop=args.loop, unroll=args.unroll)
        r = bench_jax(cfg, exp, int(args.batches), devices=jax.devices())
        print(json.dumps({**r, "devices": jax.device_count()}))
        return 0
    backend = jax.default_backend()
    dev = jax.devices()[0]
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "jax": jax.__version__,
        "backend": backend,
        "device": getattr(dev, "device_kind", str(dev)),
        "dtype": "float32",
        "methods": {},
    }
    _log(f"device {out['device']} ({backend}), jax {jax.__version__}")
    out["agreement"] = check_agreement(args.rtol)
    _log(f"agreement: {out['agreement']}")
    if not out["agreement"]["agree"]:
        _log("the implementations disagree: timings would compare different things; stopping")
        print(json.dumps(out))
        return 1
    quick = args.quick
    periods = args.periods or (1 if quick else 2)
    cfg, exp = _setup(periods, loop=args.loop, unroll=args.unroll)
    out["loop"], out["unroll"], out["periods"] = exp.loop, exp.unroll, periods
    m = out["methods"]
    if backend == "cpu" and not args.skip_baselines:
        m["numpy_loop/1"] = bench_numpy_loop(*_setup(1 if quick else periods))
        _log(f"numpy loop: {m['numpy_loop/1']['rollout_steps_per_s']:.3g}")
        for b in [64] if quick else [64, 1024]:
            m[f"numpy_vectorised/{b}"] = (
                bench_numpy_vectorised(*_setup(1), b)
                if quick
                else bench_numpy_vectorised(cfg, exp, b)
            )
            _log(f"numpy vectorised {b}: {m[f'numpy_vectorised/{b}']['rollout_steps_per_s']:.3g}")
        for reach in ["boundary"] if quick else ["boundary", "sign"]:
            r = bench_python_control(
                cfg, exp, 0.5 if quick else (2.0 if reach == "boundary" else 0.2), reach
            )
            if r is not None:
                m[f"python_control_smc_{reach}/1"] = r
                _log(f"python-control ({reach}): {r['rollout_steps_per_s']:.3g}")
    default_batches = (
        [1, 1024]
        if quick
        else ([1, 64, 1024, 4096] if backend == "cpu" else [1024, 16384, 65536, 262144])
    )
    batches = [int(b) for b in args.batches.split(",")] if args.batches else default_batches
    for b in batches:
        m[f"smrlc_jax/{b}"] = bench_jax(cfg, exp, b)
        _log(
            f"smrlc_jax batch {b}: {m[f'smrlc_jax/{b}']['rollout_steps_per_s']:.3g} steps/s, compile {m[f'smrlc_jax/{b}']['compile_s']:.1f} s"
        )
    cores = cpu_cores()
    if backend == "cpu" and cores > 1 and not args.no_cores:
        for b in [x for x in batches if x >= 64 * cores][-2:]:
            r = bench_jax_cores(b, periods, args.loop, args.unroll, cores)
            if r is not None:
                one = m[f"smrlc_jax/{b}"]["ee_last_mm"]  # the same first sample, one device
                r["ee_last_rel_to_one_device"] = abs(r["ee_last_mm"] - one) / abs(one)
                m[f"smrlc_jax_{cores}cpu/{b}"] = r
                _log(
                    f"smrlc_jax batch {b} over {cores} CPU devices: {r['rollout_steps_per_s']:.3g} steps/s"
                )
    if args.scale:
        bs = batches[-1]
        for N in (25, 100, 400):
            c2, e2 = _setup(periods, N=N, loop=args.loop, unroll=args.unroll)
            m[f"smrlc_jax_N{N}/{bs}"] = bench_jax(c2, e2, bs)
            _log(f"N={N} batch {bs}: {m[f'smrlc_jax_N{N}/{bs}']['rollout_steps_per_s']:.3g}")
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in m.items():
            print(
                f"{k:36s} {v['rollout_steps_per_s']:10.3g} rollout-steps/s   compile {v['compile_s']:6.1f} s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Long horizons (issue 10): 1000 periods of the paper's experiment under noise, per learning law.

    python -m benchmarks.long_horizon                      # 1000 periods, 4 seeds, every variant
    python -m benchmarks.long_horizon --periods 50 --seeds 2 --variants plain,leakage --json
    python -m benchmarks.long_horizon --save lh.json   # markdown on stdout, JSON in lh.json

The paper's experiment (R-θ-Z robot, default circle, T = 10 s, Δt = 1 ms, SMRLC with the nodal
law and the paper's gains) runs for ``--periods`` periods under

- white measurement noise, ``--meas-noise`` std on every joint (rad or m; 1e-5 by default, an
  encoder of a few µrad);
- white torque noise, ``--torque-noise`` std per joint (N·m or N; 0.1, 0.5, 1.0 by default:
  about 7 % of each joint's Coulomb friction), a new draw every Δt;
- three torque steps that switch on at 15 %, 45 % and 75 % of the horizon plus 0.37 T (not on a
  period boundary) and stay on: non-repeating, so the learning has to re-learn after each.

for the plain law and each robust modification of ``LearningLaw`` (``VARIANTS``). The noise seeds
are batched with ``jax.vmap`` (one compiled program per variant and horizon). Reported per
variant, as the mean over the seeds (and the max over seeds where it says so):

- ee max error (mm) of periods 1, 10, 100, 1000 (those within the horizon), the best period and
  the mean of the last 100 periods;
- the trend: least-squares slope of the per-period ee max error over the last 200 periods
  (mm per 100 periods) with its standard error: a slope many standard errors above 0 means the
  error grows again;
- coefficient drift: max |Ĉ| per joint at the end of periods 10, 100, ... and P, and the relative
  change max|Ĉ(P) − Ĉ(100)| / max|Ĉ(100)|. ``simulate`` returns only the final coefficients, so
  the coefficients at period c come from a run of c periods with the same seeds: the same
  arithmetic as the first c periods of the long run (checked: ``prefix_max_diff_mm``);
- wall time of the long run (compile apart) and rollout-steps/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time

import jax
import numpy as np

from smrlc_jax import config
from smrlc_jax.disturbance import Disturbance
from smrlc_jax.sim import simulate

VARIANTS: dict[str, dict] = {
    "plain": {},
    "leakage": {"leakage": 1e-3},
    "dead_zone": {"dead_zone": 0.01},
    "projection": {"projection": 150.0},
    "lowpass": {"lowpass_hz": 2.0},
}
"""Robust options of ``LearningLaw`` per variant, and why these values:

- leakage σ = 1e-3 1/s: a forgetting time 1/σ = 1000 s = 100 periods, twenty times the ~5
  periods the plain law needs to converge, so that the learned feedforward loses only
  ~exp(−σT) ≈ 1 % per period (the steady-state bias this costs is small) while any slow random
  walk of the coefficients is pulled back on a 100-period scale.
- dead zone d = 0.01 (units of s, rad/s or m/s): just under the standard deviation of s that
  the measurement noise alone causes (the finite difference of 1e-5 rad noise at Δt = 1 ms gives
  √2·1e-5/1e-3 ≈ 0.014). With the sign reaching law |s| itself stays at that level, so a wider
  zone stops the learning early: in a 20-period trial d = 0.02 left 0.42 mm at period 20 against
  0.36 mm for the plain law (0.03 left 0.75 mm at period 10), d = 0.01 0.38 mm.
- projection c_max = 150: the largest coefficient the law learns without noise in 1000 periods
  (150 on Z: gravity, friction and the torque steps; ``plain_noise_free``), i.e. the tightest
  bound a designer who knows the ideal coefficients could set: it binds only where the noise
  pushes a coefficient beyond them (200 never bound). The option is one scalar for all joints,
  so for θ (|Ĉ| ≈ 6) it does nothing.
- low-pass f_c = 2 Hz on ŵ_d: the first zero of the kernel's spectrum (span 1 s), so it takes
  out only what the kernel already attenuates; it filters the feedforward, not the coefficients.
"""

CONTROLS: dict[str, dict] = {"plain_noise_free": {}}
"""Variants run without the noise (torque steps only, one seed: nothing is random): they tell
noise-driven drift of the coefficients from the slow learning and the re-learning after steps
that happen without noise too."""

STEP_FRACTIONS = (0.15, 0.45, 0.75)
STEP_TORQUES = ((0.3, 2.0, 4.0), (-0.5, -3.0, 2.0), (0.2, 1.0, -5.0))
"""Torque steps (N·m, N, N): each switches on at its fraction of the horizon + 0.37 T, stays on."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def disturbance(
    periods: int, T: float, meas_noise: float, torque_noise: tuple[float, ...]
) -> Disturbance:
    """The long-horizon disturbance: measurement noise, white torque noise and torque steps."""
    times = [f * periods * T + 0.37 * T for f in STEP_FRACTIONS]
    keep = [i for i, t in enumerate(times) if t < periods * T]
    fields = {}
    if meas_noise > 0:
        fields["meas_noise_std"] = np.full(3, meas_noise)
    if any(x > 0 for x in torque_noise):
        fields["torque_noise_std"] = np.asarray(torque_noise, np.float64)
    if keep:
        fields["step_times"] = np.asarray([times[i] for i in keep])
        fields["step_torques"] = np.asarray([STEP_TORQUES[i] for i in keep])
    return Disturbance(**fields)


@functools.partial(jax.jit, static_argnums=0)
def _batch(exp, gains, params, nominal, dist, keys):
    res = jax.vmap(lambda k: simulate(exp, gains, params, nominal, dist, k))(keys)
    return res.metrics.ee_max_error, res.coeffs, res.diverged


def _compiled(exp, *args):
    t0 = time.perf_counter()
    f = _batch.lower(exp, *args).compile()
    return f, time.perf_counter() - t0


def _slope(y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of y over its index and its standard error (per index step)."""
    x = np.arange(len(y), dtype=np.float64)
    if len(y) < 3:
        return float("nan"), float("nan")
    A = np.stack([x, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    resid = y - A @ coef
    se = np.sqrt(resid @ resid / (len(y) - 2) / np.sum((x - x.mean()) ** 2))
    return float(coef[0]), float(se)


def checkpoints(periods: int) -> list[int]:
    """Periods at which the coefficients are taken: 10, 100, ... below P, and P."""
    out, c = [], 10
    while c < periods:
        out.append(c)
        c *= 10
    return out + [periods]


def run_variant(cfg, name: str, law_kw: dict, *, periods: int, dist, keys) -> dict:
    """One variant over ``periods`` periods, batched over ``keys``; see the module docstring."""
    exp = dataclasses.replace(
        cfg.experiment,
        periods=periods,
        learning=dataclasses.replace(cfg.experiment.learning, **law_kw),
    )
    args = (cfg.gains, cfg.plant_params, cfg.nominal_params, dist, keys)
    f, compile_s = _compiled(exp, *args)
    t0 = time.perf_counter()
    ee, coeffs, diverged = jax.block_until_ready(f(*args))
    wall = time.perf_counter() - t0
    ee = np.asarray(ee, np.float64) * 1e3  # (seeds, P) mm
    coef_at = {periods: np.asarray(coeffs, np.float64)}  # (seeds, M, n)
    prefix_diff = 0.0
    for c in checkpoints(periods)[:-1]:
        fc, cs = _compiled(dataclasses.replace(exp, periods=c), *args)
        compile_s += cs
        ee_c, coeffs_c, _ = jax.block_until_ready(fc(*args))
        coef_at[c] = np.asarray(coeffs_c, np.float64)
        prefix_diff = max(prefix_diff, float(np.nanmax(np.abs(np.asarray(ee_c) * 1e3 - ee[:, :c]))))
    mean = np.nanmean(ee, axis=0)
    tail = mean[-min(200, periods) :]
    slope, se = _slope(tail)
    cmax = {c: np.max(np.abs(v), axis=1).mean(axis=0) for c, v in coef_at.items()}  # (n,)
    ref = 100 if 100 in coef_at else min(coef_at)
    drift = np.max(np.abs(coef_at[periods] - coef_at[ref]), axis=1) / np.maximum(
        np.max(np.abs(coef_at[ref]), axis=1), 1e-30
    )  # (seeds, n)
    marks = [p for p in (1, 10, 100, 1000) if p <= periods]
    steps = keys.shape[0] * periods * exp.steps_per_period
    return {
        "variant": name,
        "law": law_kw,
        "periods": periods,
        "seeds": int(keys.shape[0]),
        "diverged": int(np.sum(np.asarray(diverged))),
        "ee_max_mm": {str(p): float(mean[p - 1]) for p in marks},
        "ee_max_mm_worst_seed": {str(p): float(np.nanmax(ee[:, p - 1])) for p in marks},
        "ee_best_mm": float(np.nanmin(mean)),
        "ee_best_period": int(np.nanargmin(mean)) + 1,
        "ee_last100_mean_mm": float(np.mean(mean[-min(100, periods) :])),
        "tail_periods": len(tail),
        "tail_slope_mm_per_100": 100 * slope,
        "tail_slope_se_mm_per_100": 100 * se,
        "coef_max_abs": {str(c): v.tolist() for c, v in sorted(cmax.items())},
        "coef_change_rel": {
            "from": ref,
            "to": periods,
            "per_joint_max_over_seeds": np.max(drift, 0).tolist(),
        },
        "prefix_max_diff_mm": prefix_diff,
        "wall_s": wall,
        "compile_s": compile_s,
        "rollout_steps_per_s": steps / wall,
        "per_period_ee_mm": mean.tolist(),
    }


def long_horizon(
    *,
    periods: int = 1000,
    seeds: int = 4,
    variants: tuple[str, ...] = (*VARIANTS, *CONTROLS),
    meas_noise: float = 1e-5,
    torque_noise: tuple[float, ...] = (0.1, 0.5, 1.0),
    dtype: str = "float32",
    seed: int = 0,
    overrides: dict | None = None,
    log=_log,
) -> dict:
    """Run every variant; return a JSON-able dict (``environment`` and ``results``)."""
    unknown = [v for v in variants if v not in VARIANTS and v not in CONTROLS]
    if unknown:
        raise ValueError(
            f"unknown variant(s) {unknown}; allowed: {list(VARIANTS) + list(CONTROLS)}"
        )
    ov = {k: dict(v) for k, v in (overrides or {}).items()}
    ov.setdefault("experiment", {})["dtype"] = dtype
    cfg = config.load(None, **ov)
    dist = disturbance(periods, cfg.experiment.T, meas_noise, tuple(torque_noise))
    quiet = disturbance(periods, cfg.experiment.T, 0.0, (0.0,) * len(torque_noise))
    keys = jax.random.split(jax.random.key(seed), seeds)
    out = {"environment": environment(dtype), "setup": _setup(cfg, periods, seeds, dist, seed)}
    out["results"] = []
    for name in variants:
        if name in CONTROLS:
            r = run_variant(cfg, name, CONTROLS[name], periods=periods, dist=quiet, keys=keys[:1])
        else:
            r = run_variant(cfg, name, VARIANTS[name], periods=periods, dist=dist, keys=keys)
        log(
            f"{name:>10}: ee {r['ee_max_mm']} mm, tail slope {r['tail_slope_mm_per_100']:+.4f}"
            f" ± {r['tail_slope_se_mm_per_100']:.4f} mm/100 periods, max|C| {r['coef_max_abs']},"
            f" {r['wall_s']:.1f} s (+{r['compile_s']:.1f} s compile)"
        )
        out["results"].append(r)
    return out


def environment(dtype: str) -> dict:
    from smrlc_jax.results import cpu_model, git_commit

    dev = jax.devices()[0]
    cpu = cpu_model()
    return {
        "date": time.strftime("%Y-%m-%d"),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "load_avg": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "dtype": dtype,
        "git_commit": git_commit(),
    }


def _setup(cfg, periods, seeds, dist, seed) -> dict:
    exp = cfg.experiment
    return {
        "config": cfg.name,
        "periods": periods,
        "T": exp.T,
        "dt": exp.dt,
        "steps_per_period": exp.steps_per_period,
        "seeds": seeds,
        "seed": seed,
        "disturbance": {
            k: np.asarray(v).tolist() for k, v in dist._asdict().items() if v is not None
        },
    }


def _fmt(v, spec=".3f"):
    return "—" if v is None or not np.isfinite(v) else format(v, spec)


def markdown(out: dict) -> str:
    """A RESULTS.md section for one run."""
    env, st, res = out["environment"], out["setup"], out["results"]
    P = st["periods"]
    marks = [p for p in (1, 10, 100, 1000) if p <= P]
    d = st["disturbance"]
    lines = [
        f"## Long horizon: {P} periods under noise and torque steps (issue 10), {env['date']}",
        "",
        f"`python -m benchmarks.long_horizon --periods {P} --seeds {st['seeds']}`: the paper's "
        f"experiment ({st['config']}, T = {st['T']} s, Δt = {st['dt']} s, {st['steps_per_period']}"
        f" steps/period), {env['dtype']}, jax {env['jax']}, {env['device']} ({env['cpu']}, "
        f"{env['cpu_count']} cores, load average {_fmt(env['load_avg'], '.1f')} at the start: "
        f"shared and noisy), commit {env['git_commit']}. Disturbance: measurement noise std "
        f"{d.get('meas_noise_std', 'off')}, white torque noise std "
        f"{d.get('torque_noise_std', 'off')}, torque steps {d.get('step_torques', [])} at "
        f"{[round(t, 1) for t in d.get('step_times', [])]} s. Means over {st['seeds']} noise "
        "seeds (vmapped); `plain_noise_free` has the torque steps alone (one run). ee max error "
        "per period in mm.",
        "",
        "| variant | option | "
        + " | ".join(f"ee P{p}" for p in marks)
        + " | best (period) | mean last 100 | slope last 200 [mm/100 P] | diverged | wall [s] |",
        "|---" * (len(marks) + 7) + "|",
    ]
    for r in res:
        opt = ", ".join(f"{k} = {v:g}" for k, v in r["law"].items()) or "—"
        cells = [r["variant"], opt] + [_fmt(r["ee_max_mm"][str(p)]) for p in marks]
        cells += [
            f"{_fmt(r['ee_best_mm'])} ({r['ee_best_period']})",
            _fmt(r["ee_last100_mean_mm"]),
            f"{r['tail_slope_mm_per_100']:+.4f} ± {r['tail_slope_se_mm_per_100']:.4f}",
            f"{r['diverged']}/{r['seeds']}",
            f"{r['wall_s']:.0f} (+{r['compile_s']:.0f} compile)",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    cps = sorted({int(c) for r in res for c in r["coef_max_abs"]})
    lines += [
        "",
        "Coefficient drift: max |Ĉ| per joint (θ N·m / R N / Z N) at the end of period c, and the"
        " relative change max|Ĉ(P) − Ĉ(100)| / max|Ĉ(100)| (worst seed).",
        "",
        "| variant | " + " | ".join(f"max abs C, P{c}" for c in cps) + " | rel. change |",
        "|---" * (len(cps) + 2) + "|",
    ]
    for r in res:
        cells = [r["variant"]]
        for c in cps:
            v = r["coef_max_abs"].get(str(c))
            cells.append("—" if v is None else " / ".join(f"{x:.2f}" for x in v))
        ch = r["coef_change_rel"]["per_joint_max_over_seeds"]
        cells.append(" / ".join(f"{x:.3f}" for x in ch))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.long_horizon", description=__doc__)
    ap.add_argument("--periods", type=int, default=1000, help="periods per run (1000)")
    ap.add_argument("--seeds", type=int, default=4, help="noise seeds, vmapped (4)")
    ap.add_argument("--seed", type=int, default=0, help="root seed (0)")
    ap.add_argument(
        "--variants",
        default=",".join([*VARIANTS, *CONTROLS]),
        help=f"comma-separated from {[*VARIANTS, *CONTROLS]}",
    )
    ap.add_argument("--meas-noise", type=float, default=1e-5, help="rad or m std (1e-5)")
    ap.add_argument(
        "--torque-noise", default="0.1,0.5,1.0", help="N·m / N std per joint (0.1,0.5,1.0)"
    )
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the markdown")
    ap.add_argument("--save", metavar="PATH", help="also write the JSON results to PATH")
    args = ap.parse_args(argv)
    if args.periods < 1 or args.seeds < 1:
        ap.error("--periods and --seeds must be ≥ 1")
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    tn = tuple(float(x) for x in args.torque_noise.split(","))
    try:
        out = long_horizon(
            periods=args.periods,
            seeds=args.seeds,
            variants=tuple(v.strip() for v in args.variants.split(",")),
            meas_noise=args.meas_noise,
            torque_noise=tn,
            dtype=args.dtype,
            seed=args.seed,
        )
    except ValueError as err:
        ap.error(str(err))
    except TypeError as err:
        if args.meas_noise > 0 and "NoneType" in str(err):
            _log(
                f"error: {err}: this version of smrlc_jax/sim.py cannot simulate measurement noise "
                "(measure(q0, None) in simulate); run with --meas-noise 0, or fix sim.py"
            )
            return 1
        raise
    if args.save:
        from smrlc_jax.results import write_json

        write_json(args.save, out)
    print(json.dumps(out, indent=1) if args.json else markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

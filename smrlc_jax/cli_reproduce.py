"""``smrlc reproduce``: the paper's experiments, its figures, and a verdict on each of its claims.

Runs the circle and the square (``data/reproduce.toml`` names their experiment files) with
SMRLC (sgn, and the boundary layer of Eq. 36), the literal and the torque-normalised SMC, and
PD; draws the figures that correspond to the paper's Figs. 8-14 and a per-period max-error plot;
evaluates the claims of docs/theory.md §6 (``smrlc_jax.claims``); writes ``claims.json``,
``claims.md``, ``summary.json`` and ``figures/*.png`` into the output folder.

``--sensitivity`` re-runs everything with each group of assumed parameters (friction, masses,
the SMC's model error, Δt) scaled by the plan's factor either way and reports which claims keep
their verdict (``sensitivity.json``, ``sensitivity.md``). Parameter variants share one compiled,
vmapped simulation per run; each Δt is compiled anew.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

OUT_DEFAULT = "results/reproduce"

RUNS = {
    "smrlc": ("smrlc", {"reaching": "sign"}),
    "smrlc_boundary": ("smrlc", {"reaching": "boundary"}),
    "smc_literal": ("smc", {"smc_scaling": "literal"}),
    "smc_normalized": ("smc", {"smc_scaling": "normalized"}),
    "pd": ("pd", {}),
}
"""Run label → (controller, [controller] overrides); ``claims.evaluate`` reads these labels."""

LABELS = {
    "smrlc": "SMRLC (Eq. 20, sgn)",
    "smrlc_boundary": "SMRLC, boundary layer (Eq. 36)",
    "smc_literal": "SMC, literal (Eqs. 37-39)",
    "smc_normalized": "SMC, torque-normalised",
    "pd": "PD",
}

_PLANE_AXES = {"xy": (0, 1), "yz": (1, 2), "xz": (0, 2)}


def add_arguments(p) -> None:
    p.add_argument("--out", default=OUT_DEFAULT, help=f"output folder (default {OUT_DEFAULT})")
    p.add_argument("--force", action="store_true", help="replace results already in the folder")
    p.add_argument(
        "--periods", type=int, help="periods per run (default: the experiment files', 10)"
    )
    p.add_argument("--dtype", choices=["float32", "float64"], help="floating-point precision")
    p.add_argument(
        "--sensitivity",
        action="store_true",
        help="also vary the assumed friction, masses, SMC model error and Δt (slower)",
    )
    p.add_argument("--jobs", type=int, help="simulations compiled in parallel (default: CPU count)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from smrlc_jax.cli import add_backend_argument

    add_backend_argument(p)


def read_plan() -> dict:
    """``data/reproduce.toml``: the experiment files and the sensitivity plan."""
    from smrlc_jax import config

    return config.read_toml(config.DATA_DIR / "reproduce.toml")


def read_paper() -> dict:
    """``data/paper/liu_lee_2000.toml``: the paper's numbers, claims and figure captions."""
    from smrlc_jax import config

    return config.read_toml(config.DATA_DIR / "paper" / "liu_lee_2000.toml")


def run_configs(plan: dict, *, periods=None, dtype=None, dt=None) -> dict:
    """{trajectory: {run label: Config}} for every run of the reproduction."""
    from smrlc_jax import config

    out = {}
    for name, rel in plan["trajectories"].items():
        ex = {k: v for k, v in (("periods", periods), ("dtype", dtype)) if v is not None}
        tm = {"dt": dt} if dt is not None else {}
        out[name] = {
            label: config.load(
                config.DATA_DIR / rel,
                experiment={**ex, "controller": ctrl},
                controller=dict(ct),
                timing=tm,
            )
            for label, (ctrl, ct) in RUNS.items()
        }
    return out


def param_variants(params, nominal, sens: dict) -> dict:
    """{variant: (true params, SMC's nominal params, description)}, ``baseline`` first.

    Friction and mass groups scale the robot and the SMC's model together; ``model_error``
    scales the nominal model's deviation from the robot (clipped at zero); see
    ``data/reproduce.toml``.
    """
    from smrlc_jax.config import ConfigError

    f = float(sens["factor"])
    for group in ("friction", "masses", "model_error"):
        bad = sorted(set(sens[group]) - set(params._fields))
        if bad:
            raise ConfigError(
                f"[sensitivity].{group} names {bad}; "
                f"the plant's parameters are {list(params._fields)}"
            )
    out = {"baseline": (params, nominal, "the defaults of the experiment files")}
    scales = ((1 / f, f"/{f:g}"), (f, f"*{f:g}"))

    def scaled(p, keys, s):
        return p._replace(**{k: np.asarray(getattr(p, k), dtype=np.float64) * s for k in keys})

    for group in ("friction", "masses"):
        keys = sens[group]
        for s, tag in scales:
            desc = f"{group} ({', '.join(keys)}) of the robot and of the SMC's model × {s:g}"
            out[group + tag] = (scaled(params, keys, s), scaled(nominal, keys, s), desc)
    keys = sens["model_error"]
    for s, tag in scales:
        nom = nominal._replace(
            **{
                k: np.maximum(
                    0.0,
                    np.asarray(getattr(params, k))
                    + s * (np.asarray(getattr(nominal, k)) - np.asarray(getattr(params, k))),
                )
                for k in keys
            }
        )
        desc = (
            f"the SMC's model error × {s:g} "
            f"(nominal = true + {s:g}·(nominal − true) for {', '.join(keys)})"
        )
        out["model_error" + tag] = (params, nom, desc)
    return out


@functools.cache
def _batched(exp):
    """``simulate`` for one Experiment, vmapped over (true, nominal) params; compiled once."""
    import jax

    from smrlc_jax.compile_options import plant_compiler_options
    from smrlc_jax.sim import simulate

    return jax.jit(
        jax.vmap(functools.partial(simulate, exp), in_axes=(None, 0, 0, None, None)),
        compiler_options=plant_compiler_options(exp.plant),
    )


def _simulate_batch(cfg, param_sets: list[tuple]):
    """One config over stacked (true, nominal) parameter sets → NumPy (metrics, diverged, trace)."""
    import jax

    exp = dataclasses.replace(cfg.experiment, trace=True)
    stack = lambda trees: jax.tree_util.tree_map(
        lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees
    )
    params = stack([p for p, _ in param_sets])
    nominal = stack([nom for _, nom in param_sets])
    res = _batched(exp)(cfg.gains, params, nominal, cfg.disturbance, jax.random.key(cfg.seed))
    return jax.device_get((res.metrics, res.diverged, res.trace))


def _ee_error(exp, q: np.ndarray):
    """End-effector error at every step, in float64: q (P, S, n) → (‖FK(q) − FK(q_d)‖ (P, S) in m,
    FK(q) (P, S, 3), FK(q_d) (S, 3))."""
    import jax
    import jax.numpy as jnp

    from smrlc_jax import trajectory as traj

    ref = traj.reference(exp.path, exp.plant, exp.dt)
    fk = jax.vmap(exp.plant.forward_kinematics)
    with jax.enable_x64(True):
        p_d = np.asarray(fk(jnp.asarray(ref.q, dtype=jnp.float64)))
        p = np.asarray(fk(jnp.asarray(q.reshape(-1, q.shape[-1]), dtype=jnp.float64)))
    p = p.reshape(q.shape[:2] + p.shape[-1:])
    return np.linalg.norm(p - p_d[None], axis=-1), p, p_d


def _corner_times(path) -> tuple[float, ...]:
    from smrlc_jax import trajectory as traj

    if isinstance(path, traj.Square):
        return tuple(k * path.T / 4 for k in range(4))
    return ()


def _run_data(exp, met, diverged, tr, i):
    """(RunData for the claims, full traces for the figures) of batch member i."""
    from smrlc_jax.claims import RunData

    q = np.asarray(tr.q[i])
    ee, p, p_d = _ee_error(exp, q)
    rd = RunData(
        joint_names=tuple(exp.plant.joint_names),
        dt=exp.dt,
        T=exp.T,
        max_abs_error=np.asarray(met.max_abs_error[i], dtype=np.float64),
        rms_s=np.asarray(met.rms_s[i], dtype=np.float64),
        ee_error=ee,
        e=np.asarray(tr.e[i]),
        u=np.asarray(tr.u[i]),
        diverged=bool(diverged[i]),
        corner_times=_corner_times(exp.path),
    )
    full = {"p": p, "p_d": p_d, "s": np.asarray(tr.s[i]), "plane": exp.path.plane}
    return rd, full


def _sim_result(met, diverged, i):
    from smrlc_jax.sim import Metrics, SimResult

    return SimResult(Metrics(*(np.asarray(x[i]) for x in met)), bool(diverged[i]), None, None)


def simulate_all(jobs: list[tuple], n_jobs: int | None = None, *, quiet: bool = True) -> list:
    """Run (config, variants) jobs, several compiling at once (XLA compiles outside the GIL),
    with a progress bar over the jobs unless ``quiet``; Ctrl-C stops at once
    (``interrupt.call``: nothing has been written yet)."""
    from smrlc_jax import interrupt
    from smrlc_jax import trajectory as traj
    from smrlc_jax.progress import Progress

    workers = max(1, min(len(jobs), n_jobs or os.cpu_count() or 1))
    refs = {(c.experiment.path, c.experiment.plant, c.experiment.dt) for c, _ in jobs}
    with ThreadPoolExecutor(max_workers=workers) as pool:
        tables = lambda: list(pool.map(lambda key: traj.reference(*key), refs))
        interrupt.call(tables)  # each table once, in parallel
        futures = [pool.submit(_simulate_batch, *job) for job in jobs]
        out = []
        with Progress(len(jobs), "reproduce", "run", quiet=quiet) as bar:
            for f in futures:
                out.append(interrupt.call(f.result, tick=bar.tick))
                bar.update(1)
        return out


def check_memory(jobs: list[tuple], periods: int) -> None:
    """Refuse (``UsageError``, exit 2) jobs whose full-rate traces cannot fit in the available
    memory, before any compute (``limits``; every run keeps its trace for the claims)."""
    from smrlc_jax import limits
    from smrlc_jax.cli import UsageError

    ests = [
        limits.simulation(
            dataclasses.replace(cfg.experiment, trace=True),
            runs=len(sets),
            host_record=False,
            trace_copies=limits.REPRODUCE_TRACE_COPIES,
        )
        for cfg, sets in jobs
    ]
    try:
        limits.check_fits(limits.combine(ests), what="reproduce", periods=periods)
    except limits.TooLarge as err:
        raise UsageError(str(err)) from None


def _magnification(desired: np.ndarray, measured: np.ndarray) -> float | None:
    """A 1-2-5 factor that makes the typical error (the 90th percentile over the period) about
    a tenth of the path's size, or None when that needs less than ×2. Sized on the largest
    error instead, one start-up excursion would leave the rest (a square's corners, claim 6)
    too small to see; the largest is then magnified to a fraction of the path, still visible."""
    err = float(np.percentile(np.linalg.norm(measured - desired, axis=-1), 90))
    size = float(np.max(np.ptp(desired, axis=0)))
    if not (np.isfinite(err) and err > 0):
        return None
    k = 0.1 * size / err
    if k < 2:
        return None
    e10 = 10 ** np.floor(np.log10(k))
    return float(max(m for m in (1, 2, 5) if m * e10 <= k) * e10)


def make_figures(fig_dir: Path, runs: dict, full: dict, paper: dict) -> list[Path]:
    """The figures of the reproduction from the baseline runs; returns the written paths."""
    from smrlc_jax import plots

    cap = paper["figures"]
    files = []
    c = runs["circle"]
    iz, iR = c["smrlc"].joint("Z"), c["smrlc"].joint("R")

    def signal(name, label, field, idx, scale):  # (P·S,) over the whole run
        x = runs[name][label].e if field == "e" else full[name][label]["s"]
        return scale * np.asarray(x)[..., idx].reshape(-1)

    def smc_vs_smrlc(name, field, idx, scale):
        return [
            (
                "(a) sliding mode control",
                {
                    LABELS[k]: signal(name, k, field, idx, scale)
                    for k in ("smc_literal", "smc_normalized")
                },
            ),
            ("(b) the present method", {LABELS["smrlc"]: signal(name, "smrlc", field, idx, scale)}),
        ]

    def t_all(r):
        return np.arange(r.e.shape[0] * r.e.shape[1]) * r.dt

    for name, fig_no in (("circle", "8"), ("square", "12")):
        r = runs[name]["smrlc"]
        files.append(
            plots.time_series(
                t_all(r),
                smc_vs_smrlc(name, "e", iz, 1e3),
                fig_dir / f"fig{int(fig_no):02d}_{name}_z_error.png",
                ylabel="e_Z (mm)",
                title=f"Fig. {fig_no} ({name}): {cap[fig_no]}\n(a) and (b) on one y-scale",
                period=r.T,
                sharey=True,
            )
        )
    files.append(
        plots.time_series(
            t_all(c["smrlc"]),
            smc_vs_smrlc("circle", "s", iR, 1e3),
            fig_dir / "fig09_circle_sliding_R.png",
            ylabel="s_R (mm/s)",
            title=f"Fig. 9 (circle): {cap['9']}\n(a) and (b) on one y-scale",
            period=c["smrlc"].T,
            sharey=True,
        )
    )
    for name, first, fifth in (("circle", "10", "11"), ("square", "13", "14")):
        f = full[name]["smrlc"]
        ax = _PLANE_AXES[f["plane"]]
        labels = tuple(f"{'XYZ'[i]} (m)" for i in ax)
        P = f["p"].shape[0]
        d = f["p_d"][:, ax]
        magnify = _magnification(d, f["p"][0][:, ax])  # the same for both, so they compare
        rd = runs[name]["smrlc"]
        t_in = np.arange(d.shape[0]) * rd.dt
        corners = [int(round(tc / rd.dt)) % d.shape[0] for tc in rd.corner_times]
        shown = (
            f"; middle: error ×{magnify:g}; right: error at true scale"
            if magnify
            else "; right: error at true scale"
        )
        for fig_no, period in ((first, 1), (fifth, min(5, P))):
            m = f["p"][period - 1][:, ax]
            note = (
                ""
                if (fig_no == first or period == 5)
                else f" (only {P} periods run: period {period})"
            )
            files.append(
                plots.path_tracking(
                    d,
                    m,
                    fig_dir / f"fig{fig_no}_{name}_{f['plane']}_period{period}.png",
                    axis_labels=labels,
                    title=f"Fig. {fig_no}: {cap[fig_no]}{note}\nSMRLC, period {period}{shown}",
                    magnify=magnify,
                    t=t_in,
                    marks=corners,
                )
            )
    files.append(
        plots.per_period(
            [
                (name, {LABELS[k]: 1e3 * np.max(r.ee_error, axis=1) for k, r in tr.items()})
                for name, tr in runs.items()
            ],
            fig_dir / "per_period_max_error.png",
            ylabel="max end-effector error (mm)",
            title="Per-period max end-effector error of every controller",
        )
    )
    r, rb = c["smrlc"], c["smrlc_boundary"]
    S = r.u.shape[1]
    win = slice(int(0.2 * S), int(0.3 * S))
    t_win = np.arange(S)[win] * r.dt
    files.append(
        plots.time_series(
            t_win,
            [
                ("sgn(s) (Eq. 20)", {LABELS["smrlc"]: r.u[-1, win, iR]}),
                (
                    "boundary layer s/(|s| + δ) (Eq. 36)",
                    {LABELS["smrlc_boundary"]: rb.u[-1, win, iR]},
                ),
            ],
            fig_dir / "boundary_layer_torque_R.png",
            ylabel="u_R (N)",
            title="Circle, last period: R-axis force with and without the boundary layer "
            "(claim 9)\nboth panels on one y-range, which covers both",
            xlabel="t within the period (s)",
            sharey=True,
        )
    )
    return files


def _verdict(rec) -> str:
    if rec["passed"]:
        return "PASS"
    return "n/e" if not rec["evaluable"] else "FAIL"


def format_claims(records: list[dict]) -> str:
    """The short table the command prints."""
    lines = [f"{'id':<3} {'':5} claim (paper) — measured"]
    for r in records:
        lines.append(f"{r['id']:<3} {_verdict(r):5} {r['claim']} — {r['summary']}")
    n = sum(r["passed"] for r in records)
    lines.append(f"{n} of {len(records)} rows pass: the paper's 9 claims, claim 7 in two (n/e: not evaluable with this many periods)")
    return "\n".join(lines)


def _evaluate(cfgs, results, i, paper):
    """Claims for batch member i of one group of runs, plus (runs, full traces) for figures.

    cfgs: {trajectory: {label: Config}}; results: {(trajectory, label): simulation output}.
    """
    from smrlc_jax.claims import evaluate

    runs, full = {}, {}
    for name, labels in cfgs.items():
        runs[name], full[name] = {}, {}
        for label, cfg in labels.items():
            met, div, tr = results[(name, label)]
            exp = dataclasses.replace(cfg.experiment, trace=True)
            runs[name][label], full[name][label] = _run_data(exp, met, div, tr, i)
    return evaluate(runs, paper), runs, full


def _sensitivity(groups, results, variants, paper, records) -> tuple[list[dict], dict, dict]:
    """Claims under every variant: robustness rows, descriptions and the records per variant."""
    from smrlc_jax import claims as cl

    verdicts, desc = {"baseline": records}, {"baseline": variants["baseline"][2]}
    for i, v in enumerate(list(variants)[1:], start=1):
        verdicts[v] = _evaluate(groups["base"], results["base"], i, paper)[0]
        desc[v] = variants[v][2]
    for tag, cfgs in groups.items():
        if tag != "base":
            verdicts[tag] = _evaluate(cfgs, results[tag], 0, paper)[0]
            desc[tag] = f"sampling time Δt = {cfgs['circle']['smrlc'].experiment.dt * 1e3:g} ms"
    return cl.robustness(verdicts), desc, verdicts


def run(args) -> int:
    import jax

    from smrlc_jax import claims as cl
    from smrlc_jax.cli import UsageError, backend_choice
    from smrlc_jax.results import (
        check_writable,
        provenance,
        simulation_record,
        write_atomic,
        write_json,
    )

    t0 = time.perf_counter()
    if args.periods is not None and args.periods < 1:
        raise UsageError(f"--periods {args.periods} must be ≥ 1 (the paper's claims need 10)")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs {args.jobs} must be ≥ 1")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {str(out)!r} is a file; give a folder")
    check_writable(out, force=args.force, is_dir=True)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)

    plan, paper = read_plan(), read_paper()
    groups = {"base": run_configs(plan, periods=args.periods, dtype=args.dtype)}
    base = groups["base"]["circle"]["smrlc"]
    # The claims read full-rate traces (the start of period 1, the corners, the end point), which
    # only the XLA backend returns: 'fused' is refused here, 'auto' records why it is XLA.
    choice = backend_choice(
        dataclasses.replace(base.experiment, trace=True), base.disturbance, 1, args.backend
    )
    P = base.experiment.periods
    sens = plan["sensitivity"]
    variants = {"baseline": (base.plant_params, base.nominal_params, "the experiment files")}
    if args.sensitivity:
        variants = param_variants(base.plant_params, base.nominal_params, sens)
        if sens.get("dt", False):
            f = float(sens["factor"])
            for s, tag in ((1 / f, f"/{f:g}"), (f, f"*{f:g}")):
                dt = base.experiment.dt * s
                groups["dt" + tag] = run_configs(
                    plan, periods=args.periods, dtype=args.dtype, dt=dt
                )
    n_var = len(variants) + len(groups) - 2
    sens_txt = f"; sensitivity: {n_var} variants" if args.sensitivity else ""
    print(f"reproduce: circle and square × {', '.join(RUNS)}, {P} periods each{sens_txt}")
    if P < 10:
        print(f"note: {P} periods; claims that need more periods are reported as not evaluable")

    keys, jobs = [], []
    param_sets = [(p, nom) for p, nom, _ in variants.values()]
    for tag, cfgs in groups.items():
        for name, labels in cfgs.items():
            for label, cfg in labels.items():
                keys.append((tag, name, label))
                jobs.append(
                    (cfg, param_sets if tag == "base" else [(cfg.plant_params, cfg.nominal_params)])
                )
    check_memory(jobs, P)
    results = {tag: {} for tag in groups}
    runs_out = simulate_all(jobs, args.jobs, quiet=args.quiet)
    for (tag, name, label), res in zip(keys, runs_out, strict=True):
        results[tag][(name, label)] = res
    t_sim = time.perf_counter() - t0

    records, runs, full = _evaluate(groups["base"], results["base"], 0, paper)
    figures = make_figures(out / "figures", runs, full, paper)
    written = [
        write_json(out / "claims.json", records),
        write_atomic(out / "claims.md", cl.claims_markdown(records)),
    ]
    if args.sensitivity:
        rows, desc, verdicts = _sensitivity(groups, results, variants, paper, records)
        sens_out = {"descriptions": desc, "robustness": rows, "claims": verdicts}
        written.append(write_json(out / "sensitivity.json", sens_out))
        written.append(write_atomic(out / "sensitivity.md", cl.robustness_markdown(rows, desc)))
    else:  # a --force run must not leave an older sensitivity report beside new claims
        for stale in ("sensitivity.json", "sensitivity.md"):
            (out / stale).unlink(missing_ok=True)

    run_records = []
    for name, labels in groups["base"].items():
        for label, cfg in labels.items():
            met, div, _ = results["base"][(name, label)]
            rec = simulation_record(cfg, _sim_result(met, div, 0))
            run_records.append(
                {"trajectory": name, "run": label, "description": LABELS[label], **rec}
            )
    wall = time.perf_counter() - t0
    summary = {
        "command": "smrlc reproduce",
        "periods": P,
        "sensitivity": bool(args.sensitivity),
        "provenance": provenance(
            config={n: labels["smrlc"].resolved for n, labels in groups["base"].items()},
            seed=base.seed,
        )
        | {
            "backend": choice.backend,
            "backend_requested": choice.requested,
            "backend_reason": choice.reason,
        },
        "plan": plan,
        "paper_data": "data/paper/liu_lee_2000.toml",
        "runs": run_records,
        "claims": {
            "passed": sum(r["passed"] for r in records),
            "total": len(records),
            "file": "claims.json",
        },
        "files": sorted(str(p.relative_to(out)) for p in [*written, *figures]),
        "wall_s": {"simulation": t_sim, "total": wall},
    }
    write_json(out / "summary.json", summary)

    print(format_claims(records))
    if args.sensitivity:
        robust = [r["id"] for r in rows if r["robust"]]
        fragile = [f"{r['id']} ({', '.join(r['flips'])})" for r in rows if not r["robust"]]
        print(
            f"sensitivity: same verdict under every variant: {', '.join(robust) or 'none'}; "
            f"verdict changes: {'; '.join(fragile) or 'none'}"
        )
    print(
        f"wrote {out}/: claims.md, claims.json, summary.json"
        + (", sensitivity.md, sensitivity.json" if args.sensitivity else "")
        + f", figures/ ({len(figures)} PNG) in {wall:.0f} s"
    )
    return 0

"""How the cost of the SMRLC closed loop grows (issue 8, "Scale"): rollout-steps/s against the batch,
the number of shape functions N and the number of joints, in one run.

    python -m benchmarks.bench_scale                 # full run (CPU: 5-8 min on 2 cores)
    python -m benchmarks.bench_scale --quick         # smoke run, < 2 min on a 2-core CPU
    python -m benchmarks.bench_scale --json          # one JSON object on stdout, logs on stderr
    python -m benchmarks.bench_scale --plot a.json b.json [--png benchmarks/scale.png]
                                                     # re-plot saved runs, one line per file

Sweeps (rollout-steps/s = batch × Δt-steps / wall time of the best of ``--repeats`` calls, or of
up to 4× as many while they take < 2 s in all; the compile time, ``jit(...).lower().compile()``,
and one warm-up call are apart):

1. batch: 1, 4, 16, ..., up to ``--max-batch`` (CPU 16 384; GPU until XLA reports
   RESOURCE_EXHAUSTED, recorded as 'OOM', or until one call would exceed ``--point-seconds``),
   the paper's experiment on the analytic R-θ-Z plant (rtz_circle.toml), N = 100;
2. N = 25, 100, 400 at a fixed batch (CPU 256, GPU 65 536), nodal law, recording the learning
   layout (window B, block length R, shift) of each N; each N also with the paper's own period
   (T = 10 s, kernel span 1 s, one period) as a check of what the short period below changes;
3. joints: the MJX plants from data/models/rtz.xml (3 joints) and data/models/arm6.xml (6 joints,
   PUMA 560), both on a joint-space periodic path (``joint_cosine``, as arm6_joint_mjx.toml) and
   both with the end-effector site as forward kinematics (rtz.xml's analytic-kinematics hint is
   removed so that the only difference is the joint count), and the analytic R-θ-Z plant on the
   same 3-joint path for reference. Skipped with a message when MJX cannot be imported.

Settings (every row): Δt = 1 ms, a = 5, 4 semi-implicit Euler substeps, SMRLC, nodal law,
sgn reaching, one-sample delay, float32; the batch is a friction scale s ∈ [0.5, 1.5] (b and F_c
times s). The period is shortened to ``--period`` T (default 5 s) and run for ``--periods``
periods (default 1: 5 000 steps per rollout); the experiment is time-scaled with it (circle speed
× 10/T, kernel span T/10, the paper's 1 s at T = 10 s), so the learning layout per N is the
paper's to within two nodes: window B = 6 / 12 / 45 at T = 5 s against 6 / 12 / 43 at T = 10 s
(block length R = 40 / 10 / 10 against 80 / 20 / 10). Gains are the config files'.

XLA's CPU fusion emitters (the default in jax 0.10) make the 6-joint MJX plant step ~400× slower
than with the older emitters (batch 256: 157 against 62 000 Δt-steps/s, plant alone) and its
compile take minutes, growing with the batch; the 3-joint model suffers far less. By default
(``--cpu-fusion-emitters plant``) each program is compiled as the project compiles it: with its
plant's own options (``smrlc_jax.compile_options``: fusion emitters off for MJX plants on the
CPU, XLA's defaults for the analytic plants). ``off`` sets ``--xla_cpu_use_fusion_emitters=false``
in XLA_FLAGS for every program, ``default`` compiles every program with XLA's defaults; the
choice is recorded in the output and affects only the CPU backend.

Writes JSON and a markdown table to ``--out`` (default benchmarks/results/, git-ignored) and the
plot (three panels) to ``--png`` (default: benchmarks/scale.png for a full run, else into --out).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "data" / "experiments"
MODELS = ROOT / "data" / "models"
RESULTS = ROOT / "benchmarks" / "results"
PLOT = ROOT / "benchmarks" / "scale.png"
NO_FUSION_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
PLANT_OPTIONS = True  # compile each plant with its own options (--cpu-fusion-emitters plant)

DT, A, SUBSTEPS = 1e-3, 5, 4
N_VALUES = (25, 100, 400)
PAPER_T = 10.0
MIN_TIMED_S = 2.0


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def _cpu_model() -> str:
    from smrlc_jax.results import cpu_model

    return cpu_model()


def _loadavg() -> list[float]:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return list(os.getloadavg())


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        return out.stdout.strip() + ("+" if dirty.stdout.strip() else "") or None
    except (OSError, subprocess.SubprocessError):
        return None


def _is_oom(err: BaseException) -> bool:
    msg = str(err)
    return any(k in msg for k in ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory", "OOM"))


# --- experiments -------------------------------------------------------------------------------


def _raw(file: str, T: float, periods: int, dtype: str, N: int | None = None) -> dict:
    """A config file's tables, time-scaled to period T (speeds × T₀/T, kernel span × T/T₀)."""
    from smrlc_jax import config

    raw = config.read_toml(EXPERIMENTS / file)
    k = float(raw["trajectory"].get("T", PAPER_T)) / T
    raw["experiment"].update(periods=periods, dtype=dtype)
    raw["timing"].update(dt=DT, a=A, substeps=SUBSTEPS, integrator="semi_implicit_euler")
    raw["trajectory"]["T"] = T
    if "v_max" in raw["trajectory"]:
        raw["trajectory"]["v_max"] = raw["trajectory"]["v_max"] * k
    lr = raw.setdefault("learning", {})
    lr["kernel_slope"] = float(lr.get("kernel_slope", 2.0)) * k
    lr.pop("kernel_span", None)
    if N is not None:
        lr["N"] = N
    return raw


LOOP = ["auto"]  # --loop, set by main


def _config(raw: dict, name: str):
    import dataclasses

    from smrlc_jax import config

    cfg = config.from_dict(raw, name=name, base_dir=EXPERIMENTS)
    if LOOP[0] != "auto":
        cfg = dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment, loop=LOOP[0]))
    return cfg


def _rtz_joint_path(T: float) -> dict:
    """A joint_cosine path with the joint excursions of the paper's circle (analytic IK)."""
    from smrlc_jax import trajectory as traj
    from smrlc_jax.plants import RTZ

    cfg = _config(_raw("rtz_circle.toml", PAPER_T, 1, "float32"), "rtz_circle")
    q = traj.reference(cfg.experiment.path, RTZ, DT).q
    lo, hi = q.min(axis=0), q.max(axis=0)
    return dict(
        kind="joint_cosine",
        T=T,
        q0=[round(float(x), 4) for x in lo],
        amplitude=[round(float(x), 4) for x in hi - lo],
    )


def _mjx_site_plant(model: str):
    """The MJX plant of a model with its end-effector site as forward kinematics."""
    from smrlc_jax.plants import mjx as pmjx

    text = (MODELS / model).read_text()
    stripped = re.sub(r"\s*<text\s+name=\"smrlc_kinematics\"[^>]*/>", "", text)
    name = f"{Path(model).stem}_mjx_site_fk"
    return pmjx.make_mjx_plant(stripped, name=name), stripped != text


def _layout(exp) -> dict:
    lay = exp.learning_layout()
    return dict(B=int(lay.B), R=int(lay.R), n_blocks=int(lay.n_blocks), shift=int(lay.shift))


# --- timing ------------------------------------------------------------------------------------


def prepare(cfg, exp, batch: int):
    """Compile ``batch`` rollouts of ``exp`` (friction scales 0.5-1.5) and run them once.

    Returns (row, call): ``call()`` runs the compiled batch once more and returns (seconds,
    outputs); call is None when XLA ran out of device memory (row status 'OOM')."""
    import jax
    import jax.numpy as jnp

    from smrlc_jax.compile_options import plant_compiler_options
    from smrlc_jax.sim import simulate

    dtype = jnp.dtype(exp.dtype)
    base, nominal, gains = cfg.plant_params, cfg.nominal_params, cfg.gains
    steps = exp.periods * exp.steps_per_period

    def run(scales):
        def one(s):
            p = base._replace(b=jnp.asarray(base.b, dtype) * s, Fc=jnp.asarray(base.Fc, dtype) * s)
            res = simulate(exp, gains, p, nominal)
            return res.metrics.ee_max_error[-1], res.diverged

        ee, div = jax.vmap(one)(scales)
        return ee[0], jnp.max(ee), jnp.sum(div)

    row = dict(batch=batch, steps_per_rollout=steps, loop="rolled" if exp.rolled else "unrolled")
    try:
        scales = jnp.linspace(0.5, 1.5, batch, dtype=dtype)
        t0 = time.perf_counter()
        opts = plant_compiler_options(exp.plant) if PLANT_OPTIONS else None
        compiled = jax.jit(run, compiler_options=opts).lower(scales).compile()
        row["compile_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(scales))
        row["warmup_s"] = time.perf_counter() - t0
    except Exception as err:  # XLA reports exhausted device memory as a runtime error
        if not _is_oom(err):
            raise
        scales = compiled = None
        gc.collect()
        jax.clear_caches()
        row.update(status="OOM", error=str(err).strip().splitlines()[0][:300])
        return row, None

    def call():
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(scales))
        return time.perf_counter() - t0, out

    row.update(status="ok", times_s=[], rounds_best_s=[])
    return row, call


def time_round(row: dict, call, repeats: int, budget: float) -> None:
    """One round of timed calls: ``repeats`` of them, or up to 4× as many while they take less
    than MIN_TIMED_S in all (on a shared machine a short call is easily preempted), stopping
    before the next call would pass ``budget`` seconds (always at least one call)."""
    import jax

    times, start = [], time.perf_counter()
    for i in range(4 * max(repeats, 1)):
        dt, out = call()
        times.append(dt)
        elapsed = time.perf_counter() - start
        if elapsed + dt > budget or (i + 1 >= repeats and elapsed > MIN_TIMED_S):
            break
    row["times_s"] += times
    row["rounds_best_s"].append(min(times))
    best = min(row["times_s"])
    row.update(
        rollout_steps_per_s=row["batch"] * row["steps_per_rollout"] / best,
        run_s=best,
        timed_calls=len(row["times_s"]),
        ee_last_mm=float(np.asarray(out[0])) * 1e3,
        ee_last_max_mm=float(np.asarray(out[1])) * 1e3,
        diverged=int(np.asarray(out[2])),
    )
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        row["device_peak_bytes_so_far"] = int(stats["peak_bytes_in_use"])  # process-wide peak


def measure(args, pending: list, info: dict, cfg, exp, batch: int) -> dict:
    """Compile, warm up and time round 1 of one point; keep it for the later rounds."""
    row, call = prepare(cfg, exp, batch)
    row = dict(info, **row)
    if call is not None:
        time_round(row, call, args.repeats, args.point_seconds / args.rounds - row["warmup_s"])
        if args.rounds > 1:
            pending.append((row, call))
    _log(_fmt(row))
    return row


def later_rounds(args, pending: list) -> None:
    """Rounds 2.. over every point, so that each point's best is drawn from several moments of
    a shared machine's load rather than from one."""
    for k in range(2, args.rounds + 1):
        _log(f"round {k} of {args.rounds}")
        for row, call in pending:
            try:
                time_round(row, call, args.repeats, args.point_seconds / args.rounds)
            except Exception as err:
                if not _is_oom(err):
                    raise
                row["error"] = f"round {k}: {str(err).strip().splitlines()[0][:300]}"
            _log(_fmt(row))
    pending.clear()


def _fmt(row: dict) -> str:
    if row["status"] != "ok":
        return f"{row['sweep']} {row.get('plant')} batch {row['batch']}: {row['status']}"
    return (
        f"{row['sweep']:7s} {row['plant']:22s} J={row['joints']} N={row['N']:3d} B={row['B']:2d} "
        f"batch {row['batch']:7d}: {row['rollout_steps_per_s']:.3g} steps/s "
        f"(run {row['run_s']:.3g} s, compile {row['compile_s']:.1f} s, diverged {row['diverged']})"
    )


def sweep_batch(args, rows, pending):
    batches = []
    b = 1
    while b <= args.max_batch:
        batches.append(b)
        b *= 16 if args.quick else 4
    if batches[-1] != args.max_batch:
        batches.append(args.max_batch)
    cfg = _config(_raw("rtz_circle.toml", args.period, args.periods, args.dtype), "rtz_circle")
    info = dict(
        sweep="batch",
        plant="rtz (analytic)",
        joints=3,
        N=cfg.experiment.learning.N,
        T=args.period,
        **_layout(cfg.experiment),
    )
    last = None
    for b in batches:
        if last is not None and last["run_s"] * b / last["batch"] * 2 > args.point_seconds:
            rows.append(
                dict(
                    info,
                    batch=b,
                    status="stopped",
                    error=f"one call would take ~{last['run_s'] * b / last['batch']:.0f} s "
                    f"(--point-seconds {args.point_seconds:g})",
                )
            )
            _log(_fmt(rows[-1]))
            break
        r = measure(args, pending, info, cfg, cfg.experiment, b)
        rows.append(r)
        if r["status"] != "ok":
            break
        last = r


def sweep_N(args, rows, pending):
    for N in N_VALUES:
        variants = [("N", args.period, args.periods), ("N_paper_T", PAPER_T, 1)]
        for label, T, periods in variants[:1] if args.quick and N != 100 else variants:
            cfg = _config(_raw("rtz_circle.toml", T, periods, args.dtype, N=N), "rtz_circle")
            info = dict(
                sweep=label, plant="rtz (analytic)", joints=3, N=N, T=T, **_layout(cfg.experiment)
            )
            rows.append(measure(args, pending, info, cfg, cfg.experiment, args.batch))


def sweep_joints(args, rows, pending, meta):
    import dataclasses

    path = _rtz_joint_path(args.period)
    raw = _raw("rtz_circle.toml", args.period, args.periods, args.dtype)
    raw["trajectory"] = dict(path)
    cfg = _config(raw, "rtz_joint")
    cases = [("rtz (analytic)", cfg, cfg.experiment)]
    try:
        with contextlib.redirect_stdout(sys.stderr):
            from smrlc_jax.plants import mjx as pmjx  # noqa: F401
    except Exception as err:  # ImportError, or a broken MuJoCo wheel
        meta["joints_skipped"] = f"MJX plants skipped: cannot import MuJoCo MJX ({err!r})"
        _log(meta["joints_skipped"])
    else:
        raw = _raw("rtz_circle_mjx.toml", args.period, args.periods, args.dtype)
        raw["trajectory"] = dict(path)
        cfg3 = _config(raw, "rtz_joint_mjx")
        plant3, stripped = _mjx_site_plant("rtz.xml")
        exp3 = dataclasses.replace(cfg3.experiment, plant=plant3)
        raw6 = _raw("arm6_joint_mjx.toml", args.period, args.periods, args.dtype)
        cfg6 = _config(raw6, "arm6_joint_mjx")
        plant6, _ = _mjx_site_plant("arm6.xml")
        exp6 = dataclasses.replace(cfg6.experiment, plant=plant6)
        cases = [("mjx rtz.xml", cfg3, exp3), ("mjx arm6.xml", cfg6, exp6), *cases]
        meta["joints_paths"] = {"3": path, "6": raw6["trajectory"]}
        meta["rtz_xml_kinematics_hint_removed"] = stripped
    for plant, c, exp in cases:
        info = dict(
            sweep="joints",
            plant=plant,
            joints=exp.plant.n_dof,
            N=exp.learning.N,
            T=args.period,
            **_layout(exp),
        )
        rows.append(measure(args, pending, info, c, exp, args.batch))


# --- output ------------------------------------------------------------------------------------


def markdown(data: dict) -> str:
    m = data["meta"]
    s = m["settings"]
    head = (
        f"`python -m benchmarks.bench_scale {' '.join(m['argv'])}` on {m['date']}: "
        f"{m['device_label']}, jax {m['jax']}, {m['dtype']}, loop {m['loop']}, "
        f"XLA_FLAGS `{m['xla_flags'] or '(none)'}`, load average {m['load_average_start']} → "
        f"{m['load_average_end']}. Δt = {s['dt']} s, a = {s['a']}, {s['substeps']} substeps, "
        f"T = {s['T']} s × {s['periods']} periods ({s['steps_per_rollout']} steps per rollout; "
        f"the N_paper_T rows: T = 10 s × 1), kernel span T/10; run = the best of {s.get('rounds', 1)} "
        f"round(s) over all points of ≥ {s['repeats']} timed calls each (spread: slowest round's best "
        "/ fastest round's best).\n\n"
    )
    lines = [
        "| sweep | plant | joints | N | window B | batch | steps/rollout | rollout-steps/s | compile [s] | run [s] | spread | diverged | status |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        ok = r["status"] == "ok"
        rate = f"{r['rollout_steps_per_s']:.3g}" if ok else "–"
        comp = f"{r['compile_s']:.1f}" if "compile_s" in r else "–"
        run = f"{r['run_s']:.3g}" if ok else "–"
        status = r["status"] if ok else f"{r['status']}: {r.get('error', '')}"
        rb = r.get("rounds_best_s") or []
        spread = f"{max(rb) / min(rb):.2f}" if len(rb) > 1 else "–"
        lines.append(
            f"| {r['sweep']} | {r['plant']} | {r['joints']} | {r['N']} | {r['B']} | {r['batch']} | "
            f"{r.get('steps_per_rollout', '')} | {rate} | {comp} | {run} | {spread} | "
            f"{r.get('diverged', '–')} | {status} |"
        )
    tail = f"\n\n{m['joints_skipped']}" if m.get("joints_skipped") else ""
    return head + "\n".join(lines) + tail + "\n"


def merge(datasets: list[dict]) -> list[dict]:
    """One dataset per device (label, dtype, jax, CPU emitter setting): the rows of runs split by
    --sweeps are joined; where two runs have the same sweep, the later file's rows win."""
    groups: dict[tuple, dict] = {}
    for d in datasets:
        m = d["meta"]
        key = (
            m["device_label"],
            m["dtype"],
            m["jax"],
            m.get("backend"),
            m.get("cpu_fusion_emitters"),
        )
        if key not in groups:
            groups[key] = dict(meta=dict(m), rows=list(d["rows"]))
            continue
        g = groups[key]
        new = {r["sweep"] for r in d["rows"]}
        g["rows"] = [r for r in g["rows"] if r["sweep"] not in new] + list(d["rows"])
        if "joints" in new:
            g["meta"]["joints_skipped"] = m.get("joints_skipped")
    return list(groups.values())


def plot(datasets: list[dict], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    labels, labelled_B = [], False
    for i, data in enumerate(datasets):
        m, rows, c = data["meta"], data["rows"], colors[i % len(colors)]
        s = m["settings"]
        label = f"{m['device_label']} ({m['dtype']}, jax {m['jax']}, {m['date'][:10]})"
        if m.get("cpu_fusion_emitters") == "off" and m.get("backend") == "cpu":
            label += ", XLA CPU fusion emitters off"
        elif m.get("cpu_fusion_emitters") == "plant" and m.get("backend") == "cpu":
            label += ", MJX: XLA CPU fusion emitters off"
        labels.append(label)
        short = m["device_label"]
        if m.get("backend") == "cpu" and m.get("cpu_fusion_emitters") == "default":
            short += ", XLA default emitters"
        ok = lambda r, sw: r["sweep"] == sw and r["status"] == "ok"
        # 1. batch
        ax = axes[0]
        br = [r for r in rows if ok(r, "batch")]
        if br:
            ax.loglog(
                [r["batch"] for r in br],
                [r["rollout_steps_per_s"] for r in br],
                "o-",
                color=c,
                label=short,
            )
        for r in rows:
            if r["sweep"] == "batch" and r["status"] != "ok" and br:
                ax.plot([r["batch"]], [br[-1]["rollout_steps_per_s"]], "x", color=c, ms=10, mew=2)
                ax.annotate(
                    r["status"],
                    (r["batch"], br[-1]["rollout_steps_per_s"]),
                    textcoords="offset points",
                    xytext=(4, -14),
                    color=c,
                    fontsize=8,
                )
        # 2. N
        ax = axes[1]
        for sw, style, extra in (
            ("N", "o-", f"T = {s['T']:g} s"),
            ("N_paper_T", "^--", "T = 10 s"),
        ):
            nr = [r for r in rows if ok(r, sw)]
            if nr:
                ax.loglog(
                    [r["N"] for r in nr],
                    [r["rollout_steps_per_s"] for r in nr],
                    style,
                    color=c,
                    label=f"{short}, {extra}, batch {nr[0]['batch']}",
                )
                if sw == "N" and not labelled_B:
                    labelled_B = True
                    for r in nr:
                        ax.annotate(
                            f"B={r['B']}",
                            (r["N"], r["rollout_steps_per_s"]),
                            textcoords="offset points",
                            xytext=(4, 6),
                            fontsize=8,
                        )
        # 3. joints
        ax = axes[2]
        mj = sorted(
            (r for r in rows if ok(r, "joints") and r["plant"].startswith("mjx")),
            key=lambda r: r["joints"],
        )
        if mj:
            ax.semilogy(
                [r["joints"] for r in mj],
                [r["rollout_steps_per_s"] for r in mj],
                "o-",
                color=c,
                label=f"{short}, MJX, batch {mj[0]['batch']}",
            )
        for r in mj:
            ax.annotate(
                f"{r['rollout_steps_per_s']:.2g}",
                (r["joints"], r["rollout_steps_per_s"]),
                textcoords="offset points",
                xytext=(6, 4) if i % 2 == 0 else (-44, 4),
                color=c,
                fontsize=8,
            )
        an = [r for r in rows if ok(r, "joints") and not r["plant"].startswith("mjx")]
        if an:
            ax.semilogy(
                [r["joints"] for r in an],
                [r["rollout_steps_per_s"] for r in an],
                "s",
                color=c,
                ms=9,
                mfc="none",
                mew=2,
                label=f"{short}, analytic R-θ-Z, batch {an[0]['batch']}",
            )
        if m.get("joints_skipped"):
            ax.text(
                0.02,
                0.02 + 0.06 * i,
                f"{m['device_label']}: MJX skipped",
                color=c,
                transform=ax.transAxes,
                fontsize=8,
            )
    s = datasets[0]["meta"]["settings"]
    axes[0].set(
        xlabel="batch (rollouts)", ylabel="rollout-steps/s", title="batch (analytic R-θ-Z, N = 100)"
    )
    axes[1].set(
        xlabel="N (shape functions)",
        ylabel="rollout-steps/s",
        title="N (analytic R-θ-Z, nodal law; B = window)",
    )
    axes[1].set_xticks(list(N_VALUES), [str(n) for n in N_VALUES])
    axes[1].xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    axes[2].set(
        xlabel="joints",
        ylabel="rollout-steps/s",
        xlim=(2, 7),
        title="joints (joint-space path, N = 100)",
    )
    axes[2].set_xticks([3, 6])
    for ax, loc in zip(axes, ("best", "best", "center right"), strict=True):
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc=loc)
    fig.suptitle(
        f"SMRLC closed loop, rollout-steps/s (compile apart, best timed call): Δt = {s['dt'] * 1e3:g} ms, "
        f"a = {s['a']}, {s['substeps']} substeps, T = {s['T']:g} s × {s['periods']} periods "
        f"(kernel span T/10), friction-scale batch",
        fontsize=10,
    )
    fig.text(0.5, 0.005, " | ".join(labels), ha="center", fontsize=7)
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)


# --- main --------------------------------------------------------------------------------------


def _parser():
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_scale", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--quick", action="store_true", help="smoke run, < 2 min on a 2-core CPU")
    ap.add_argument(
        "--json", action="store_true", help="one JSON object on stdout (logs on stderr)"
    )
    ap.add_argument("--device-label", default=None, help="name of the device in table and plot")
    ap.add_argument("--out", default=str(RESULTS), help="folder for the JSON and markdown")
    ap.add_argument("--png", default=None, help=f"plot path (default {PLOT.relative_to(ROOT)})")
    ap.add_argument("--plot", nargs="+", metavar="JSON", help="only plot these saved runs")
    ap.add_argument(
        "--max-batch",
        type=int,
        default=None,
        help="largest batch of sweep 1 (CPU 16384; GPU 4^14, stops at OOM before)",
    )
    ap.add_argument(
        "--batch", type=int, default=None, help="batch of sweeps 2-3 (CPU 256, GPU 65536)"
    )
    ap.add_argument("--period", type=float, default=5.0, help="period T (s), kernel span T/10")
    ap.add_argument("--periods", type=int, default=None, help="periods per rollout (default 1)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls, best kept (3; quick 1)")
    ap.add_argument(
        "--point-seconds",
        type=float,
        default=None,
        help="time budget of one measurement (default 120 s)",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=None,
        help="timing rounds over all points, best kept (CPU 3, GPU and quick 1)",
    )
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--loop", default="auto", choices=["auto", "rolled", "unrolled"])
    ap.add_argument("--sweeps", default="batch,N,joints", help="comma-separated subset")
    ap.add_argument(
        "--cpu-fusion-emitters",
        default="plant",
        choices=["plant", "off", "default"],
        help=f"'plant': each plant's own options; 'off' adds {NO_FUSION_EMITTERS} to XLA_FLAGS; "
        "'default': XLA's defaults everywhere (CPU backend only)",
    )
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.plot:
        png = Path(args.png) if args.png else PLOT
        plot(merge([json.loads(Path(p).read_text()) for p in args.plot]), png)
        _log(f"wrote {png}")
        return 0
    global PLANT_OPTIONS
    PLANT_OPTIONS = args.cpu_fusion_emitters == "plant"
    if args.cpu_fusion_emitters == "off":
        from smrlc_jax.xla_flags import backends_initialised

        if backends_initialised():
            _log(
                "note: jax was imported before this script set XLA_FLAGS; the flag applies only if "
                "no backend has been started yet"
            )
        flags = os.environ.get("XLA_FLAGS", "")
        if NO_FUSION_EMITTERS not in flags:
            os.environ["XLA_FLAGS"] = (flags + " " + NO_FUSION_EMITTERS).strip()
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    backend = jax.default_backend()
    dev = jax.devices()[0]
    gpu = backend != "cpu"
    q = args.quick
    args.max_batch = args.max_batch or (1024 if q else (4**14 if gpu else 16384))
    args.batch = args.batch or (16 if q else (65536 if gpu else 256))
    args.periods = args.periods or 1
    args.repeats = args.repeats or (1 if q else 3)
    args.rounds = args.rounds or (1 if q or gpu else 3)
    args.point_seconds = args.point_seconds or 120.0
    sweeps = {s.strip() for s in args.sweeps.split(",") if s.strip()}
    unknown = sweeps - {"batch", "N", "joints"}
    if unknown:
        _log(f"unknown sweep(s) {sorted(unknown)}; allowed: batch, N, joints")
        return 2
    cpu_model = _cpu_model()
    kind = getattr(dev, "device_kind", str(dev))
    label = args.device_label or (f"CPU {cpu_model} ×{os.cpu_count()}" if not gpu else kind)
    versions = {}
    for mod in ("jaxlib", "mujoco", "numpy"):
        with contextlib.suppress(Exception), contextlib.redirect_stdout(sys.stderr):
            versions[mod] = __import__(mod).__version__
    from smrlc_jax.sim import Experiment  # noqa: F401  (fails early outside the repository)

    LOOP[0] = loop = args.loop
    if loop == "auto":
        loop = "rolled" if backend == "cpu" else "unrolled"
    meta = dict(
        date=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        argv=list(sys.argv[1:] if argv is None else argv),
        git=_git_commit(),
        jax=jax.__version__,
        versions=versions,
        python=platform.python_version(),
        backend=backend,
        device=kind,
        device_label=label,
        devices=[str(d) for d in jax.devices()],
        cpu_model=cpu_model,
        cpus=os.cpu_count(),
        dtype=args.dtype,
        loop=loop,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        cpu_fusion_emitters=args.cpu_fusion_emitters,
        xla_client_env={k: v for k, v in os.environ.items() if k.startswith("XLA_PYTHON_CLIENT")},
        load_average_start=_loadavg(),
        settings=dict(
            dt=DT,
            a=A,
            substeps=SUBSTEPS,
            integrator="semi_implicit_euler",
            T=args.period,
            periods=args.periods,
            steps_per_rollout=int(round(args.period / DT)) * args.periods,
            kernel_span=args.period / 10,
            controller="smrlc",
            law="nodal",
            reaching="sign",
            repeats=args.repeats,
            rounds=args.rounds,
            point_seconds=args.point_seconds,
            max_batch=args.max_batch,
            batch_N_joints=args.batch,
            batch_variable="friction scale 0.5-1.5 (b, Fc)",
        ),
    )
    _log(
        f"{label} ({backend}), jax {jax.__version__}, {args.dtype}, loop {loop}, "
        f"XLA_FLAGS {meta['xla_flags']!r}, load {meta['load_average_start']}"
    )
    rows: list[dict] = []
    t_start = time.perf_counter()
    stdout = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):  # nothing but the JSON on stdout
        pending: list = []
        if "batch" in sweeps:
            sweep_batch(args, rows, pending)
        if "N" in sweeps:
            sweep_N(args, rows, pending)
        if "joints" in sweeps:
            sweep_joints(args, rows, pending, meta)
        later_rounds(args, pending)
    meta["load_average_end"] = _loadavg()
    meta["wall_s"] = time.perf_counter() - t_start
    data = dict(meta=meta, rows=rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "scale_" + re.sub(r"[^A-Za-z0-9]+", "_", f"{backend}_{label}").strip("_").lower()
    stem += "_quick" if q else ""
    full = sweeps == {"batch", "N", "joints"}
    if not full:
        stem += "_" + "-".join(sorted(sweeps))
    if backend == "cpu" and args.cpu_fusion_emitters == "default":
        stem += "_emitters-default"
    (out / f"{stem}.json").write_text(json.dumps(data, indent=1))
    table = markdown(data)
    (out / f"{stem}.md").write_text(table)
    # only a full run writes benchmarks/scale.png unless --png says otherwise
    png = Path(args.png) if args.png else (PLOT if full and not q else out / f"{stem}.png")
    plot([data], png)
    _log(f"wrote {out / stem}.json, .md and {png} ({meta['wall_s']:.0f} s)")
    if args.json:
        print(json.dumps(data), file=stdout)
    else:
        print(table, file=stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The chain plant (closed-form CRBA + RNEA of a MuJoCo model) against the MJX plant of the same
model and, for the R-θ-Z robot, the hand-written analytic plant (issue 26).

    python -m benchmarks.bench_chain [--models rtz,arm6] [--batches 1,256] [--dtype float32]
                                     [--period 1.0] [--repeats 2] [--no-mjx-options]
                                     [--out benchmarks/results/bench_chain_<dtype>.json]

One dtype per run (x64 is switched on only for float64: an MJX plant traced in float32 with x64
on leaks a tracer from its cached device model, ``plants/mjx.py``).

Workload: the closed loop of the experiment files (SMRLC, Δt = 1 ms; rtz: ``rtz_circle_mjx.toml``,
the paper's circle, 4 substeps; arm6: ``arm6_joint_mjx.toml``, the PUMA 560 on a joint-space
path, 2 substeps), one period shortened to ``--period`` s (the path, the kernel span and the
shape functions scaled with it), vmapped over a friction scale (b and F_c × 0.5 … 1.5). For rtz
the analytic plant runs ``rtz_circle.toml``, the same experiment with the same true and nominal
parameters in RTZParams (rtz.xml repeats them). Every variant is compiled with the options its
plant names (``smrlc_jax.compile_options``: the MJX plant turns XLA's CPU fusion emitters off,
the chain and analytic plants name none); the chain plant is also timed with the MJX plant's
options (``--no-mjx-options`` skips that row).

rollout-steps/s = batch × Δt-steps / s of the best of ``--repeats`` calls after the first (the
first call's excess is the compile time). Ratios are within one run (same load). Before the
table the script checks that the chain and MJX plants gave the same per-period max |e| (max
relative difference, in the JSON). Prints a markdown table; writes JSON with the machine,
versions, load averages and the options.
"""

from __future__ import annotations

import argparse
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

from benchmarks.bench_mjx import _timed  # noqa: E402
from smrlc_jax import config  # noqa: E402
from smrlc_jax.compile_options import plant_compiler_options  # noqa: E402
from smrlc_jax.plants import mjx as pmjx  # noqa: E402
from smrlc_jax.sim import simulate  # noqa: E402

EXPERIMENTS = ROOT / "data" / "experiments"
FILES = {"rtz": "rtz_circle_mjx", "arm6": "arm6_joint_mjx"}
ANALYTIC = {"rtz": "rtz_circle"}  # the same experiment on the closed-form plant (its parameters)


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def _config(model: str, plant: str, dtype: str, period: float):
    """The model's experiment file on ``plant`` ('mjx', 'chain' or an analytic name), one
    period of ``period`` s (kernel span T/10 as the file's 1 s of 10 s)."""
    import tomllib

    file = FILES[model] if plant in ("mjx", "chain") else ANALYTIC[model]
    raw = tomllib.loads((EXPERIMENTS / f"{file}.toml").read_text())
    ex = raw["experiment"]
    ex.update(periods=1, dtype=dtype, plant=plant)
    T0 = raw["trajectory"].get("T", 10.0)
    scale = period / T0
    raw["trajectory"]["T"] = period
    if "v_max" in raw["trajectory"]:
        raw["trajectory"]["v_max"] = raw["trajectory"]["v_max"] / scale
    lr = raw.setdefault("learning", {})
    slope = lr.get("kernel_slope", 2.0) / scale
    lr["kernel_slope"] = slope
    lr.pop("kernel_span", None)
    return config.from_dict(raw, name=file, base_dir=EXPERIMENTS)


def closed_loop(cfg, batch, repeats, options="plant"):
    """One row: options 'plant' (the plant's own, ``plant_compiler_options``) or 'mjx' (the MJX
    plants' CPU options, whatever the plant)."""
    exp, base = cfg.experiment, cfg.plant_params
    scales = jnp.linspace(0.5, 1.5, batch)

    def run(scales):
        def one(s):
            p = base._replace(b=jnp.asarray(base.b) * s, Fc=jnp.asarray(base.Fc) * s)
            return simulate(exp, cfg.gains, p).metrics.max_abs_error

        return jax.vmap(one)(scales)

    if options == "mjx":
        opts = dict(pmjx.CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else None
    else:
        opts = plant_compiler_options(exp.plant)
    compile_s, run_s, out = _timed(jax.jit(run, compiler_options=opts), (scales,), repeats)
    steps = batch * exp.periods * exp.steps_per_period
    return (
        dict(
            plant=exp.plant.name,
            options=", ".join(f"{k}={v}" for k, v in opts.items()) if opts else "XLA defaults",
            batch=batch,
            dtype=exp.dtype,
            rollout_steps_per_s=steps / run_s,
            compile_s=compile_s,
            run_s=run_s,
        ),
        np.asarray(out),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default="rtz,arm6")
    ap.add_argument("--batches", default="1,256")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--period", type=float, default=1.0, help="s; 1000 steps of 1 ms")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-mjx-options", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = str(ROOT / "benchmarks" / "results" / f"bench_chain_{args.dtype}.json")
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    meta = dict(
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        load_average_start=os.getloadavg(),
        jax=jax.__version__,
        mujoco=mujoco.__version__,
        python=platform.python_version(),
        backend=jax.default_backend(),
        args=vars(args),
        agreement={},
    )
    rows = []
    for model in args.models.split(","):
        for dtype in (args.dtype,):
            plants = ["chain", "mjx"] + (["rtz"] if model == "rtz" else [])
            cfgs = {p: _config(model, p, dtype, args.period) for p in plants}
            for b in (int(x) for x in args.batches.split(",")):
                outs = {}
                for p in plants:
                    row, outs[p] = closed_loop(cfgs[p], b, args.repeats)
                    rows.append(dict(model=model, **row))
                    _log(str(rows[-1]))
                if not args.no_mjx_options:
                    row, _ = closed_loop(cfgs["chain"], b, args.repeats, options="mjx")
                    rows.append(dict(model=model, **row))
                    _log(str(rows[-1]))
                rel = np.max(np.abs(outs["chain"] - outs["mjx"]) / np.abs(outs["mjx"]))
                meta["agreement"][f"{model} {dtype} batch {b}"] = float(rel)
    meta["load_average_end"] = os.getloadavg()

    def ratio(r):
        """r's steps/s over the MJX plant's (same model, dtype, batch; its own options)."""
        ref = [
            x["rollout_steps_per_s"]
            for x in rows
            if (x["model"], x["dtype"], x["batch"]) == (r["model"], r["dtype"], r["batch"])
            and x["plant"].startswith("mjx")
        ]
        return r["rollout_steps_per_s"] / ref[0]

    print("| model | plant | options | dtype | batch | rollout-steps/s | × MJX | compile s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['model']} | {r['plant']} | {r['options']} | {r['dtype']} | {r['batch']} | "
            f"{r['rollout_steps_per_s']:.3g} | {ratio(r):.3g} | {r['compile_s']:.1f} |"
        )
    print(f"\nchain vs MJX, per-period max |e|, max relative difference: {meta['agreement']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    _log(f"wrote {args.out}")


if __name__ == "__main__":
    main()

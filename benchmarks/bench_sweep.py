"""Throughput of Monte-Carlo sweeps (``smrlc_jax.montecarlo``), compile time apart.

    python -m benchmarks.bench_sweep                          # batch scan, 1 period, CPU cores
    python -m benchmarks.bench_sweep --cpu-devices 1          # the same on one CPU device
    python -m benchmarks.bench_sweep --full                   # + the whole configured sweep
    python -m benchmarks.bench_sweep --batches 4096,16384 --full   # on a GPU

The workload is a sweep config (default ``data/sweeps/rtz_circle_mc.toml``: the paper's
circle, every disturbance and mismatch model on). For each batch (samples per compiled call,
rounded up to whole ``montecarlo.GROUP``s per device) the program is compiled once
(``compile_s``), then run ``--repeats`` times on fresh samples; the best run gives samples/s and
rollout-steps/s (samples × Δt-steps / wall time), and rollout-steps per CPU-second of the
process (robust to other load on the machine; an idle machine gives wall ≈ CPU time / cores
used). ``--full`` runs the configured sweep end to end (all samples, all periods, every grid
point) and reports its wall time with compile apart. The machine's load average is recorded:
the 2-core CPU of the project is shared, and its timings are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_sweep", description=__doc__)
    ap.add_argument("--config", default=None, help="sweep TOML (default rtz_circle_mc.toml)")
    ap.add_argument("--periods", type=int, default=1, help="periods in the batch scan (default 1)")
    ap.add_argument("--batches", default="16,64,256,512,1024", help="comma-separated batch sizes")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--group", type=int, default=None, help="samples vmapped together")
    ap.add_argument("--cpu-devices", type=int, default=None, help="default: one per core")
    ap.add_argument("--full", action="store_true", help="also run the configured sweep")
    ap.add_argument("--dtype", choices=["float32", "float64"], default=None)
    ap.add_argument("--json", action="store_true", help="JSON on stdout")
    args = ap.parse_args(argv)

    import jax

    n_cpu = args.cpu_devices or len(os.sched_getaffinity(0))
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        jax.config.update("jax_num_cpu_devices", n_cpu)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)

    import numpy as np

    from smrlc_jax import montecarlo as mc
    from smrlc_jax import sweep

    path = args.config or sweep.SWEEPS_DIR / "rtz_circle_mc.toml"
    exp_over = {"periods": args.periods} | ({"dtype": args.dtype} if args.dtype else {})
    scan_cfg = _with_overrides(sweep, path, exp_over)
    exp = scan_cfg.base.experiment
    b = scan_cfg.base
    dev = jax.devices()[0]
    load_before = _load()
    rows = []
    for batch in [int(x) for x in args.batches.split(",")]:
        t0 = time.perf_counter()
        runner = mc.Runner(
            exp, scan_cfg.spec, mc._as_arrays((b.gains, mc.Amplitudes(), b.plant_params,
                                               b.nominal_params, jax.random.key(0)), exp.dtype),
            chunk=batch, group=args.group,
        )  # fmt: skip
        compile_s = time.perf_counter() - t0
        steps = exp.periods * exp.steps_per_period
        best, best_cpu = np.inf, np.inf
        for r in range(args.repeats + 1):  # the first call also moves data: not timed
            seed = r
            t0, c0 = time.perf_counter(), time.process_time()
            next(mc.iter_chunks(runner, b.gains, b.plant_params, b.nominal_params,
                                n_samples=runner.chunk, seed=seed))  # fmt: skip
            if r:
                best = min(best, time.perf_counter() - t0)
                best_cpu = min(best_cpu, time.process_time() - c0)
        row = {
            "batch": runner.chunk,
            "group": runner.group,
            "compile_s": round(compile_s, 2),
            "run_s": round(best, 4),
            "cpu_s": round(best_cpu, 4),
            "samples_per_s": runner.chunk / best,
            "rollout_steps_per_s": runner.chunk * steps / best,
            "rollout_steps_per_cpu_s": runner.chunk * steps / best_cpu,
        }
        rows.append(row)
        _log(
            f"batch {row['batch']:>6}: compile {compile_s:6.1f} s, run {best:7.3f} s, "
            f"{row['samples_per_s']:9.3g} samples/s ({exp.periods} period(s)), "
            f"{row['rollout_steps_per_s']:9.3g} rollout-steps/s "
            f"({row['rollout_steps_per_cpu_s']:.3g} per CPU-second)"
        )
    out = {
        "workload": str(path),
        "periods": exp.periods,
        "steps_per_period": exp.steps_per_period,
        "dtype": exp.dtype,
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "devices": jax.device_count(),
        "group": mc.GROUP,
        "load_average_before": load_before,
        "jax": jax.__version__,
        "host": platform.node(),
        "batch_scan": rows,
    }
    if args.full:
        cfg = _with_overrides(sweep, path, {"dtype": args.dtype} if args.dtype else {})
        t0 = time.perf_counter()
        runner = sweep.make_runner(cfg)
        compile_s = time.perf_counter() - t0
        n = sweep.n_chunks(cfg, runner) * len(cfg.points())
        done = [0]

        def tick(p, c, batch):
            done[0] += 1
            _log(f"  chunk {done[0]}/{n} ({time.perf_counter() - t0:.0f} s)")

        t0 = time.perf_counter()
        batches = sweep.run(cfg, runner, on_chunk=tick)
        wall = time.perf_counter() - t0
        samples = cfg.samples * len(cfg.points())
        e = cfg.base.experiment
        div = int(sum(x.diverged.sum() for x in batches))
        out["full"] = {
            "samples": samples,
            "periods": e.periods,
            "chunk": runner.chunk,
            "compile_s": round(compile_s, 2),
            "wall_s": round(wall, 2),
            "samples_per_s": samples / wall,
            "rollout_steps_per_s": samples * e.periods * e.steps_per_period / wall,
            "diverged": div,
        }
        _log(
            f"full sweep: {samples} samples × {e.periods} periods in {wall:.1f} s "
            f"(+ {compile_s:.1f} s compile), chunk {runner.chunk}, {div} diverged"
        )
    out["load_average_after"] = _load()
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


def _with_overrides(sweep, path, experiment: dict):
    """The sweep config with extra [overrides.experiment] entries."""
    from pathlib import Path

    from smrlc_jax import config as config_mod

    p = Path(path)
    raw = config_mod.read_toml(p)
    raw.setdefault("overrides", {}).setdefault("experiment", {}).update(experiment)
    return sweep.from_dict(raw, base_dir=p.resolve().parent, name=p.stem)


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


if __name__ == "__main__":
    sys.exit(main())

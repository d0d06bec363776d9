"""The tuning loss with its samples split over the CPU's cores (``tune.Problem.devices``,
``smrlc_jax.sample_split``) against one device, in the same process.

    python -m benchmarks.bench_split [--batches 8,16,32,64] [--periods 10] [--repeats 5]
        [--cpu-devices N] [--out benchmarks/results/bench_split.json]

The loss is bench_grad's (the default circle, 10 000 steps a period, a Monte-Carlo batch of
friction samples, free Λ, Γ, K, Q, K_L, surrogate δ = 0.01). The process splits the CPU into
``--cpu-devices`` devices (default: one per core) before JAX starts. Per batch it builds the
problem on one device and split over all, compiles both (the split's first call compiles one
program per device), then alternates them ``--repeats`` times so both see the same load: the
reverse-mode value and gradient (``tune.value_and_grad``) and the forward value
(``tune.objective_value``). Reports the medians, the speed-up one/split, and the split's loss
and gradient against one device's (relative differences: float32 rounding of differently
vectorised shares). Printed, and written as JSON with the provenance.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rel(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30)))


def measure(batch: int, periods: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from benchmarks.bench_grad import _problem
    from smrlc_jax import tune

    one = _problem(batch, periods)
    split = dataclasses.replace(one, devices=jax.local_devices())
    theta = one.theta0()
    fns = {}
    for name, p in (("one", one), ("split", split)):
        fns[f"grad_{name}"] = lambda p=p: tune.value_and_grad(p, 0.01)(theta)
        fns[f"forward_{name}"] = lambda p=p: tune.objective_value(p, theta, 0.01)[0]
    out = {"batch": batch, "periods": periods, "devices": len(split.devices)}
    sp = split.sample_split()
    out["shares"] = list(sp[0].sizes) if sp else [batch]
    vals = {}
    for k, f in fns.items():
        t = time.perf_counter()
        vals[k] = jax.block_until_ready(f())
        out[f"{k}_first_s"] = time.perf_counter() - t
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t)
    for k, v in times.items():
        out[f"{k}_s"] = v
        out[f"{k}_median_s"] = float(np.median(v))
    for w in ("grad", "forward"):
        out[f"{w}_speedup"] = out[f"{w}_one_median_s"] / out[f"{w}_split_median_s"]
    (v1, g1), (v2, g2) = vals["grad_one"], vals["grad_split"]
    out["loss"] = float(v1)
    out["loss_rel_diff"] = _rel(v2, v1)
    out["grad_max_rel_diff"] = max(_rel(g2[k], g1[k]) for k in g1)
    out["forward_rel_diff"] = _rel(vals["forward_split"], vals["forward_one"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="8,16,32,64")
    ap.add_argument("--periods", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cpu-devices", type=int, help="default: one per core")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_split.json"))
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from smrlc_jax.cli import cpu_cores, use_cpu_cores

    use_cpu_cores(args.cpu_devices)
    import jax

    from smrlc_jax.results import cpu_model, provenance, write_json

    rows = []
    for b in (int(x) for x in args.batches.split(",")):
        r = measure(b, args.periods, args.repeats)
        rows.append(r)
        print(
            f"batch {b:5d} shares {r['shares']}: value+grad one {r['grad_one_median_s']:.3f} s, "
            f"split {r['grad_split_median_s']:.3f} s ({r['grad_speedup']:.2f}×); forward one "
            f"{r['forward_one_median_s']:.3f} s, split {r['forward_split_median_s']:.3f} s "
            f"({r['forward_speedup']:.2f}×); loss rel {r['loss_rel_diff']:.1e}, grad rel "
            f"{r['grad_max_rel_diff']:.1e}",
            flush=True,
        )
    res = {
        "benchmark": "bench_split",
        "date": time.strftime("%Y-%m-%d"),
        "cpu": cpu_model(),
        "cpu_devices": jax.local_device_count(),
        "cores_available": cpu_cores(),
        "dtype": "float32",
        "rows": rows,
        "provenance": provenance(),
    }
    write_json(Path(args.out), res)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Forward-only ``tune.observe`` of the default circle: one vmap against groups of G samples.

    python -m benchmarks.bench_groups [--batches 8,16,32,64,128,256] [--groups 8,16,64]
        [--periods 2] [--repeats 5] [--out benchmarks/results/bench_groups.json]

Each cell is the best of ``--repeats`` calls after a first (compiling) one, in milliseconds
(``benchmarks.timing.time_compiled``; the JSON adds rollout-steps/s); '—' where the
group is not smaller than the batch. The batch is the friction Monte-Carlo of
``benchmarks/bench_grad.py``. This is what ``tune.forward_group`` (and ``GRADIENT_GROUP_CPU``
for the gradient) were chosen from: benchmarks/RESULTS.md, "Forward-only evaluations in groups".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from benchmarks.timing import time_compiled

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="8,16,32,64,128,256")
    ap.add_argument("--groups", default="8,16,64")
    ap.add_argument("--periods", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_groups.json"))
    args = ap.parse_args(argv)

    import jax

    from benchmarks.bench_grad import _problem
    from smrlc_jax import tune
    from smrlc_jax.results import cpu_model

    batches = [int(b) for b in args.batches.split(",") if b]
    groups = [int(g) for g in args.groups.split(",") if g]
    print(
        f"tune.observe forward, default circle, {args.periods} periods, best of {args.repeats} "
        f"(ms); jax {jax.__version__}, {jax.devices()[0].platform} ({cpu_model()}, "
        f"{os.cpu_count()} cores)"
    )
    print(
        f"{'batch':>6s} {'one vmap':>9s} "
        + " ".join(f"{'groups of ' + str(g):>12s}" for g in groups)
    )
    rows = []
    for n in batches:
        problem = _problem(n, args.periods)
        exp, gains, batch = problem.eval_exp(args.periods), problem.gains, problem.batch
        row = {"batch": n}
        for g in [None] + groups:
            if g is not None and g >= n:
                row[str(g)] = None
                continue
            fn = lambda b, g=g, e=exp, k=gains: tune.observe(e, k, b, False, g).metrics.rms_error
            steps = n * args.periods * exp.steps_per_period
            timing, _ = time_compiled(fn, batch, steps, args.repeats)
            key = "vmap" if g is None else str(g)
            row[key] = timing["run_s"] * 1e3
            row[key + "_rollout_steps_per_s"] = timing["rollout_steps_per_s"]
        rows.append(row)
        cells = [row["vmap"]] + [row[str(g)] for g in groups]
        print(
            f"{n:6d} "
            + " ".join(
                f"{'—' if c is None else f'{c:.1f}':>{w}s}"
                for c, w in zip(cells, [9] + [12] * len(groups), strict=True)
            ),
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "forward-only tune.observe: one vmap against groups (ms)",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "periods": args.periods,
        "dtype": "float32",
        "rows": rows,
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "cpu": cpu_model(),
    }
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

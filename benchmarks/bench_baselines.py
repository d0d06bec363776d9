"""Gradient tuning against its baselines at equal compute: ``smrlc tune`` with
``[tune.baseline].methods = ["random", "cmaes", "bo"]`` on the three tuning configs of
``tuning/configs/`` over several seeds.

    python -m benchmarks.bench_baselines [--configs sim,bound,robust] [--seeds 0,1,2]
        [--steps 12] [--train-periods P] [--full] [--work DIR]
        [--out benchmarks/results/bench_baselines.json]

Each (config, seed) is one ``smrlc tune`` run, in this process (compiled programs shared), of
the shipped config with ``[tune.batch].seed = seed`` (the training and held-out batches are
drawn from it; the baselines' seed is the tune's default, seed + 1), the three baselines and
``budget = "compute"``: every baseline gets round(steps × the measured cost of a gradient step)
forward passes of the training loss. The default sizes run on a 2-core CPU in about 12
minutes: the config's steps cut to ``--steps`` (the training horizon stays the experiment's 10
periods unless ``--train-periods`` cuts it; the held-out evaluation always runs the 10);
``--full`` runs the configs as shipped (steps 40/200/40). ``--work`` keeps every run's output
folder (default: a temporary folder, removed). Writes one JSON with, per run, each method's
compute, best training loss and held-out loss (summary.json's ``baselines``), the per-config
ranking over the seeds, and the provenance; prints a table.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "sim": "tuning/configs/rtz_circle_sim.toml",
    "bound": "tuning/configs/rtz_circle_bound.toml",
    "robust": "tuning/configs/rtz_circle_robust.toml",
}
METHODS = ("gradient", "random", "cmaes", "bo")


def tuning_config(name: str, seed: int, *, steps: int | None, train_periods: int | None) -> dict:
    """The shipped tuning config ``name`` for one run: batch seed, all three baselines at the
    compute budget, and (unless None) fewer steps and a shorter training horizon."""
    path = ROOT / CONFIGS[name]
    raw = tomllib.loads(path.read_text())
    t = copy.deepcopy(raw["tune"])
    t["experiment"] = str((path.parent / t["experiment"]).resolve())
    t["name"] = f"{path.stem}_seed{seed}"
    t.setdefault("batch", {})["seed"] = seed
    t["baseline"] = {k: v for k, v in t.get("baseline", {}).items() if k != "seed"}
    t["baseline"] |= {"methods": ["random", "cmaes", "bo"], "budget": "compute"}
    if steps is not None:
        t["steps"] = min(steps, t.get("steps", steps))
    if train_periods is not None and t.get("loss", "simulated") != "bound":
        t["train_periods"] = train_periods
    return {"tune": t}


def run_one(name: str, seed: int, work: Path, **sizes) -> dict:
    """One ``smrlc tune`` (quiet) and its summary.json's figures per method."""
    import tomli_w

    from smrlc_jax.cli import main

    raw = tuning_config(name, seed, **sizes)
    cfg = work / f"{name}_{seed}.toml"
    cfg.write_text(tomli_w.dumps(raw))
    out = work / f"{name}_{seed}"
    t0 = time.perf_counter()
    rc = main(["tune", "--config", str(cfg), "--out", str(out), "--quiet", "--force"])
    if rc != 0:
        raise RuntimeError(f"smrlc tune exited {rc} on {name} seed {seed}")
    s = json.loads((out / "summary.json").read_text())
    bl = s["baselines"]
    key = bl["report_batch"]
    row = {
        "config": name,
        "seed": seed,
        "steps": s["steps"],
        "train_periods": raw["tune"].get("train_periods"),
        "gradient_cost_multiple": s["gradient_cost_multiple"],
        "budget_forward_passes": bl["budget_forward_passes"],
        "report_batch": key,
        "loss_before": {b: s["evaluations"][b]["before"]["loss"] for b in s["evaluations"]},
        "wall_s": time.perf_counter() - t0,
        "methods": {},
    }
    tags = {"gradient": "after", "random": "random_search", "cmaes": "cmaes", "bo": "bo"}
    for m in METHODS:
        r, ev = bl[m], s["evaluations"][key][tags[m]]
        row["methods"][m] = {
            "compute_forward_passes": r["compute_forward_passes"],
            "training_loss": r["training_loss"],
            "heldout_loss": r[f"{key}_loss"],
            "heldout_diverged": f"{ev['diverged']}/{ev['samples']}",
            "wall_s": r.get("wall_s", s["wall_s"]["tune"] if m == "gradient" else None),
        }
    return row


def ranking(rows: list[dict]) -> dict:
    """Per config: each method's held-out loss (median and range over the seeds), how often it
    wins, and the gradient's loss over the best baseline's (median over seeds)."""
    import numpy as np

    out = {}
    for name in dict.fromkeys(r["config"] for r in rows):
        rs = [r for r in rows if r["config"] == name]
        held = {m: np.array([r["methods"][m]["heldout_loss"] for r in rs]) for m in METHODS}
        wins = {m: 0 for m in METHODS}
        for i in range(len(rs)):
            wins[min(METHODS, key=lambda m, i=i: held[m][i])] += 1
        best_bl = np.min([held[m] for m in METHODS[1:]], axis=0)
        out[name] = {
            "seeds": [r["seed"] for r in rs],
            "heldout_median": {m: float(np.median(v)) for m, v in held.items()},
            "heldout_min": {m: float(v.min()) for m, v in held.items()},
            "heldout_max": {m: float(v.max()) for m, v in held.items()},
            "wins": wins,
            "gradient_over_best_baseline": [float(x) for x in held["gradient"] / best_bl],
            "before_median": float(np.median([r["loss_before"][r["report_batch"]] for r in rs])),
        }
    return out


def table(rank: dict) -> str:
    lines = [
        f"{'config':>7} {'before':>8} "
        + " ".join(f"{m:>22}" for m in METHODS)
        + "  wins (g/r/c/b)  gradient ÷ best baseline"
    ]
    for name, r in rank.items():
        cells = [
            f"{r['heldout_median'][m]:.4g} [{r['heldout_min'][m]:.3g}-{r['heldout_max'][m]:.3g}]"
            for m in METHODS
        ]
        ratio = ", ".join(f"{x:.3f}" for x in r["gradient_over_best_baseline"])
        wins = "/".join(str(r["wins"][m]) for m in METHODS)
        lines.append(
            f"{name:>7} {r['before_median']:>8.4g} "
            + " ".join(f"{c:>22}" for c in cells)
            + f"  {wins:>14}  {ratio}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default="sim,bound,robust", help=f"of {sorted(CONFIGS)}")
    p.add_argument("--seeds", default="0,1,2", help="batch seeds, comma-separated")
    p.add_argument("--steps", type=int, default=12, help="gradient steps (cut from the config's)")
    p.add_argument("--train-periods", type=int, help="training horizon, periods (default: all)")
    p.add_argument("--work", help="keep the runs' output folders here (default: temporary)")
    p.add_argument("--full", action="store_true", help="the configs as shipped (overrides both)")
    p.add_argument("--out", default="benchmarks/results/bench_baselines.json")
    a = p.parse_args(argv)
    names = a.configs.split(",")
    bad = [n for n in names if n not in CONFIGS]
    if bad:
        p.error(f"--configs: unknown {bad}; allowed: {sorted(CONFIGS)}")
    seeds = [int(s) for s in a.seeds.split(",")]
    sizes = {"steps": None, "train_periods": None} if a.full else {
        "steps": a.steps, "train_periods": a.train_periods}  # fmt: skip

    import jax

    from smrlc_jax import baselines
    from smrlc_jax.results import provenance, write_json

    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def record(rows, done):
        result = {
            "benchmark": "bench_baselines",
            "argv": sys.argv[1:] if argv is None else list(argv),
            "sizes": sizes,
            "complete": done,
            "device": str(jax.devices()[0]),
            "runs": rows,
            "ranking": ranking(rows),
            "provenance": provenance() | baselines.versions(("cmaes", "bo")),
        }
        write_json(out, result)
        return result

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_baselines_") as tmp:
        if a.work:
            tmp = a.work
            Path(tmp).mkdir(parents=True, exist_ok=True)
        for name in names:
            for seed in seeds:
                row = run_one(name, seed, Path(tmp), **sizes)
                rows.append(row)
                m = row["methods"]
                print(
                    f"{name} seed {seed}: budget {row['budget_forward_passes']} forward passes "
                    f"({row['steps']} steps × {row['gradient_cost_multiple']:.2f}); held-out "
                    + ", ".join(f"{k} {v['heldout_loss']:.4g}" for k, v in m.items())
                    + f" ({row['wall_s']:.0f} s)",
                    flush=True,
                )
                record(rows, False)  # after every run: an interrupted benchmark keeps its rows
    result = record(rows, True)
    print(table(result["ranking"]))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

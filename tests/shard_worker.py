"""The tuning loss with its samples split over CPU devices, for tests/test_tune_shards.py.

    python tests/shard_worker.py TMPDIR

In one process with the CPU as 2 devices (``smrlc_jax.cli.use_cpu_cores(2)``, before any JAX
computation): ``tune.observe`` of 19 samples split over the 2 devices and on one; the
objective's value and gradient in reverse and forward mode, split and not; and ``smrlc tune
--cpu-devices 2`` on a tiny config (16 training samples). Prints one JSON line of what it saw.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smrlc_jax import cli  # noqa: E402

cli.use_cpu_cores(2)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from smrlc_jax import tune  # noqa: E402


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30))) if a.size else 0.0


def main(tmp: Path) -> dict:
    from tests.test_tune import _small_problem, _tiny_tuning

    out = {"devices": jax.local_device_count()}
    prob = _small_problem(tune.Loss("simulated"), n=19)
    out["shards"] = tune.sample_shards(prob.batch.size)
    gains = prob.param.to_gains(prob.theta0(), prob.gains)
    one = tune.observe(prob.train_exp, gains, prob.batch, False, 4, 1)
    two = tune.observe(prob.train_exp, gains, prob.batch, False, 4, 2)
    leaves = zip(jax.tree_util.tree_leaves(two), jax.tree_util.tree_leaves(one), strict=True)
    out["observe_shapes_equal"] = all(a.shape == b.shape for a, b in leaves)
    out["observe_max_rel"] = max(
        _rel(a, b)
        for a, b in zip(jax.tree_util.tree_leaves(two), jax.tree_util.tree_leaves(one))
        if a.dtype != bool
    )
    out["observe_rms_error_first"] = float(np.asarray(two.metrics.rms_error)[0, -1, 0])
    real = tune.sample_shards
    for mode in ("reverse", "forward"):
        p = dataclasses.replace(prob, gradient=mode)
        (v2, g2) = tune.value_and_grad(p)(p.theta0())
        tune.sample_shards = lambda n, n_devices=None: 1
        (v1, g1) = tune.value_and_grad(p)(p.theta0())
        tune.sample_shards = real
        out[f"{mode}_value_rel"] = _rel(v2, v1)
        out[f"{mode}_grad_max_rel"] = max(_rel(g2[k], g1[k]) for k in g1)
        out[f"{mode}_grad_nonzero"] = all(np.all(np.asarray(g1[k]) != 0) for k in g1)
    cfg_path, _ = _tiny_tuning(
        tmp, steps=2, batch={"train": 16, "heldout": 2}, baseline={"budget": "evaluations"}
    )
    argv = ["tune", "--config", str(cfg_path), "--out", str(tmp / "out"), "--quiet"]
    out["cli_rc"] = cli.main(argv + ["--no-baseline", "--cpu-devices", "2"])
    summary = json.loads((tmp / "out" / "summary.json").read_text())
    out["cli_shards"] = summary["sample_shards"]
    out["cli_devices"] = summary["devices"]
    out["cli_loss_after"] = summary["evaluations"]["train"]["after"]["loss"]
    return out


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))

"""The tuning loss with its samples over two CPU devices, for tests/test_sample_split.py.

    python tests/split_worker.py TMPDIR

In one process with the CPU as 2 devices (``smrlc_jax.cli.use_cpu_cores(2)``, before any JAX
computation, as ``smrlc tune`` does): the reverse-mode value and gradient of 17 samples split
8 + 9 over the devices against one device, and ``smrlc tune --cpu-devices 2`` on a tiny config
with 16 training samples. Prints one JSON line of what it saw.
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
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30)))


def main(tmp: Path) -> dict:
    from tests.test_tune import _small_problem, _tiny_tuning

    one = _small_problem(tune.Loss("simulated"), n=17)
    two = dataclasses.replace(one, devices=jax.local_devices())
    split, _ = two.sample_split()
    out = {"devices": [str(d) for d in split.devices], "sizes": list(split.sizes)}
    v1, g1 = tune.value_and_grad(one)(one.theta0())
    v2, g2 = tune.value_and_grad(two)(two.theta0())
    out["value_rel"] = _rel(v2, v1)
    out["grad_max_rel"] = max(_rel(g2[k], g1[k]) for k in g1)
    out["grad_nonzero"] = all(bool(np.all(np.asarray(g1[k]) != 0)) for k in g1)
    cfg_path, _ = _tiny_tuning(tmp, steps=2, batch={"train": 16, "heldout": 2})
    argv = ["tune", "--config", str(cfg_path), "--out", str(tmp / "out"), "--quiet"]
    out["cli_rc"] = cli.main(argv + ["--no-baseline", "--cpu-devices", "2"])
    summary = json.loads((tmp / "out" / "summary.json").read_text())
    out["cli_sample_devices"] = summary["sample_devices"]
    out["cli_loss_after"] = summary["evaluations"]["train"]["after"]["loss"]
    return out


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))

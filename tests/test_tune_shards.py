"""The tuning loss with its samples split over several devices (``tune.sample_shards``,
``tune.observe(..., shards=)``, ``smrlc tune --cpu-devices``): the same per-sample results and
the same loss and gradient as on one device, to float32 rounding. The 2-device runs happen in a
subprocess (tests/shard_worker.py), whose CPU is split before JAX starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from smrlc_jax import tune
from smrlc_jax.cli import main
from tests.test_tune import GROUPED_RTOL_F32

ROOT = Path(__file__).resolve().parents[1]


def test_sample_shards_rule():
    # at least SAMPLES_PER_SHARD_MIN (8) samples per device, never more devices than there are
    assert tune.SAMPLES_PER_SHARD_MIN == 8
    assert [tune.sample_shards(n, 2) for n in (1, 7, 8, 15, 16, 64)] == [1, 1, 1, 1, 2, 2]
    assert [tune.sample_shards(n, 16) for n in (16, 24, 64, 1000)] == [2, 3, 8, 16]
    assert tune.sample_shards(64, 1) == 1
    assert [tune.shard_size(n, s) for n, s in ((16, 2), (19, 2), (64, 3))] == [8, 10, 22]


def test_cpu_devices_must_be_positive(capsys):
    assert main(["tune", "--config", "no-such.toml", "--cpu-devices", "0"]) == 2
    assert "--cpu-devices = 0 must be ≥ 1" in capsys.readouterr().err


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("shards")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "shard_worker.py"), str(tmp)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_observation_split_over_two_devices_equals_one(two_devices):
    r = two_devices
    assert r["devices"] == 2 and r["shards"] == 2  # 19 samples: 10 + 9 (one padded copy)
    assert r["observe_shapes_equal"]
    assert r["observe_rms_error_first"] > 0
    assert r["observe_max_rel"] <= GROUPED_RTOL_F32


@pytest.mark.parametrize("mode", ["reverse", "forward"])
def test_loss_and_gradient_split_over_two_devices_equal_one(two_devices, mode):
    r = two_devices
    assert r[f"{mode}_grad_nonzero"]
    assert r[f"{mode}_value_rel"] <= GROUPED_RTOL_F32
    # the gradient's sum over the two devices' samples is taken in another order
    assert r[f"{mode}_grad_max_rel"] <= 1e-4


def test_tune_command_splits_the_training_samples(two_devices):
    r = two_devices
    assert r["cli_rc"] == 0
    assert r["cli_shards"] == 2 and r["cli_devices"] == ["cpu:0", "cpu:1"]
    assert 0 < r["cli_loss_after"] < float("inf")

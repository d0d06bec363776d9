"""The long-horizon benchmark (benchmarks/long_horizon.py), shortened: the paper's experiment for
20 periods instead of 1000, every variant. Slow (about 2 minutes on a 2-core CPU, most of it
compiling two programs per variant): ``pytest -m slow tests/test_long_horizon.py``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import long_horizon as lh

pytestmark = pytest.mark.slow

PERIODS = 20
PREFIX_ATOL_MM = 1e-4
"""A run of c periods against the first c periods of the long run (mm, float32): the same
arithmetic compiled for another scan length; observed ≤ 1.2e-7 mm over 1000 periods."""


def _check(out: dict, variants) -> None:
    res = {r["variant"]: r for r in out["results"]}
    assert list(res) == list(variants)
    for name, r in res.items():
        assert r["diverged"] == 0, name
        ee = np.asarray(r["per_period_ee_mm"])
        assert ee.shape == (PERIODS,) and np.all(np.isfinite(ee)), name
        assert ee[-1] < 0.3 * ee[0], name  # the learning works under every option
        assert r["prefix_max_diff_mm"] < PREFIX_ATOL_MM, name
        assert set(r["coef_max_abs"]) == {"10", str(PERIODS)}
    if "projection" in res:
        c_max = lh.VARIANTS["projection"]["projection"]
        assert max(res["projection"]["coef_max_abs"][str(PERIODS)]) <= c_max * (1 + 1e-6)
    md = lh.markdown(out)
    for name in variants:
        assert f"| {name} |" in md
    json.dumps(out)


def test_long_horizon_shortened_without_measurement_noise():
    variants = (*lh.VARIANTS, *lh.CONTROLS)
    out = lh.long_horizon(periods=PERIODS, seeds=2, variants=variants, meas_noise=0.0)
    _check(out, variants)


def test_long_horizon_shortened_with_measurement_noise():
    out = lh.long_horizon(periods=PERIODS, seeds=2, variants=("plain", "leakage"))
    _check(out, ("plain", "leakage"))


def test_benchmark_command_line(tmp_path, capsys):
    save = tmp_path / "lh.json"
    argv = ["--periods", "3", "--seeds", "1", "--variants", "plain", "--meas-noise", "0"]
    assert lh.main([*argv, "--save", str(save)]) == 0
    assert "| plain |" in capsys.readouterr().out
    assert json.loads(save.read_text())["results"][0]["periods"] == 3
    with pytest.raises(SystemExit):
        lh.main(["--variants", "magic"])

"""Sweep configs, statistics and the ``smrlc sweep`` command (bad input, outputs, resume)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from smrlc_jax import cli, cli_sweep, sweep
from smrlc_jax.montecarlo import Batch
from smrlc_jax.sim import Metrics
from tests.conftest import SMALL
from tests.test_montecarlo import SPEC

SAMPLES = 20
CHUNK = 16  # rounded up to one group of 128: one chunk per grid point, four in all


def _toml_value(v) -> str:
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def _is_table(v) -> bool:
    return isinstance(v, dict) and "dist" not in v


def _small_sweep(**tables) -> str:
    """A sweep TOML on conftest's small experiment with test_montecarlo's models (so that a
    session running both compiles the chunk program once); ``tables`` replace or add tables."""
    t = {
        "sweep": {"experiment": "rtz_circle", "samples": SAMPLES, "seed": 1, "chunk": CHUNK},
        **{f"overrides.{k}": v for k, v in SMALL.items()},
        "grid": {"gains.K": [0.5, 1.0], "disturbance.torque": [0.0, 2.0]},
        **{f"montecarlo.{k}": v for k, v in SPEC.items() if _is_table(v)},
        "montecarlo": {k: v for k, v in SPEC.items() if not _is_table(v)},
        "bound": {"convention": "sound", "L0": 2.0, "L1": 0.1, "L2": 0.1},
    }  # fmt: skip
    t.update(tables)
    lines = []
    for name, table in t.items():
        if table is None:
            continue
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _sweep(config: Path, out: Path, *extra: str) -> int:
    argv = ["sweep", "--config", str(config), "--out", str(out), "--quiet", "--cpu-devices", "1"]
    return cli.main(argv + list(extra))


def _outside_provenance(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    s.pop("provenance")
    return s


@pytest.fixture(scope="module")
def config_path(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("cfg"), _small_sweep())


@pytest.fixture(scope="module")
def reference(config_path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "out"
    assert _sweep(config_path, out) == 0
    return out


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "tables, extra, message",
    [
        ({"montecarlo": {"payload": {"dist": "beta", "a": 1, "b": 2}}}, [], "unknown distribution"),
        ({"montecarlo": {"q0_offset": {"dist": "normal", "mean": 0, "std": -0.1}}}, [], "≥ 0"),
        ({"grid": {"gains.K": []}}, [], "is empty"),
        ({"grid": {"gains.Kp": [1.0]}}, [], "unknown gain"),
        ({"grid": {"disturbance.torque": [-1.0]}}, [], "≥ 0"),
        ({}, ["--samples", "0"], "--samples = 0"),
        ({}, ["--chunk", "50"], "larger than the 20 samples"),
        ({"sweep": {"experiment": "nowhere.toml"}}, [], "no such file"),
        ({"bound": {"L0": 1.0}}, [], "needs L1"),
        ({"extra": {"a": 1}}, [], "unknown section"),
    ],
)
def test_bad_input_exits_2(tmp_path, capsys, tables, extra, message):
    config = _write(tmp_path, _small_sweep(**tables))
    assert _sweep(config, tmp_path / "out", *extra) == 2
    err = capsys.readouterr().err
    assert message in err and "error" in err


def test_resume_without_partial_results_exits_2(tmp_path, config_path, capsys):
    assert _sweep(config_path, tmp_path / "out", "--resume") == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_load_resolves_and_overrides(config_path):
    cfg = sweep.load(config_path, samples=8, seed=5)
    assert (cfg.samples, cfg.seed, cfg.chunk) == (8, 5, 8)  # the file's chunk, capped
    assert cfg.base.experiment.periods == SMALL["experiment"]["periods"]
    assert cfg.grid_shape == (2, 2) and len(cfg.points()) == 4
    assert cfg.fingerprint() != sweep.load(config_path).fingerprint()
    for p in ("rtz_circle_mc.toml", "rtz_circle_grid.toml"):
        ex = sweep.load(sweep.SWEEPS_DIR / p)
        assert ex.samples >= 128 and ex.base.experiment.periods == 10


@pytest.mark.slow  # a sweep of its own; the offset in ε is checked by test_cli_bound and test_theorem
def test_bound_of_a_boundary_layer_sweep_includes_the_layer_offset(tmp_path):
    """ε of the sweep's bound is max(0, L0 − q_m)²/(2k_m) + Σ q_i δ_i under the boundary layer
    (docs/theory.md §5), and the same number as ``smrlc bound`` gives for these constants."""
    from smrlc_jax import bound_inputs

    over = {f"overrides.{k}": v for k, v in SMALL.items()}
    over["overrides.controller"] = {"reaching": "boundary"}
    over["grid"] = {"gains.delta": [1.0, 3.0]}
    over["bound"] = {"convention": "sound", "L0": 2.0, "L1": 0.1, "L2": 0.1, "lambda_max_M": 5.0}
    cfg = sweep.load(_write(tmp_path, _small_sweep(**over)))
    assert cfg.base.experiment.reaching == "boundary"
    sign = bound_inputs.evaluate(
        cfg.base.gains,
        bound_inputs.illustrative(),
        reaching="sign",
        joint_units=cfg.base.experiment.plant.joint_units,
    )
    for point in cfg.points():
        gains, _ = sweep.point_inputs(cfg, point)
        rep = sweep.theorem_bound(cfg, gains)
        Q, d, K = (np.asarray(x, np.float64) for x in (gains.Q, gains.delta, gains.K))
        offset = float(np.sum(Q * d))
        assert offset > 0.01
        closed = max(0.0, 2.0 - Q.min()) ** 2 / (2 * K.min()) + offset
        assert rep["epsilon"] == pytest.approx(closed, rel=1e-12)
        assert rep["inputs"]["layer_offset"]["value"] == pytest.approx(offset, rel=1e-12)
        assert rep["ultimate_bound"] > sign["ultimate_bound"]  # ε is larger, all else equal
        assert {rep["inputs"][k]["source"] for k in bound_inputs.CONSTANTS} == {"given"}


def test_point_inputs_scale_gains_and_amplitudes(config_path):
    cfg = sweep.load(config_path)
    point = cfg.points()[1]  # K × 0.5, torque × 2
    gains, amp = sweep.point_inputs(cfg, point)
    np.testing.assert_allclose(gains.K, 0.5 * np.asarray(cfg.base.gains.K))
    np.testing.assert_allclose(gains.Q, cfg.base.gains.Q)
    assert (amp.periodic, amp.steps, amp.torque_noise, amp.mismatch) == (2.0, 2.0, 2.0, 1.0)
    assert sweep.reference_point(cfg) == 2  # K × 1, torque × 0: nearest to all ones


# --- statistics ------------------------------------------------------------------------------


def test_statistics_exclude_diverged_and_count_them():
    rng = np.random.default_rng(0)
    v = rng.random((10, 3))
    div = np.zeros(10, bool)
    div[[2, 7]] = True
    v[2] = np.nan
    v[7] = 1e9  # beyond every threshold, but diverged: left out
    st = sweep.statistics(v, div)
    keep = v[~div]
    assert (st["n"], st["diverged"]) == (8, 2)
    np.testing.assert_allclose(st["p50"], np.median(keep, axis=0))
    np.testing.assert_allclose(st["max"], keep.max(axis=0))
    np.testing.assert_allclose(st["mean"], keep.mean(axis=0))
    none = sweep.statistics(v, np.ones(10, bool))
    assert none["n"] == 0 and none["diverged"] == 10 and none["p95"] is None


def test_summary_counts_diverged_samples(config_path):
    cfg = sweep.load(config_path, samples=4)
    P, n = cfg.base.experiment.periods, 3
    batches = []
    for k in range(len(cfg.points())):
        e = np.full((4, P, n), 1e-3 * (k + 1), np.float32)
        e[0] = np.nan
        m = Metrics(e, e, e, e, np.full((4, P), 1e-3, np.float32))
        batches.append(Batch(m, np.array([True, False, False, k == 3]), np.arange(4)))
    s = sweep.summarize(cfg, batches)
    assert [p["diverged"] for p in s["points"]] == [1, 1, 1, 2] and s["diverged"] == 5
    last = s["points"][3]
    assert last["max_abs_error"]["theta"]["n"] == 2 and last["ee_max_error_mm"]["diverged"] == 2
    np.testing.assert_allclose(last["max_abs_error"]["R"]["max"], [4e-3] * P, rtol=1e-6)
    assert last["bound"]["ultimate_bound"] is not None and last["bound"]["last_period_n"] == 2


# --- the command -----------------------------------------------------------------------------


def test_outputs(reference):
    s = json.loads((reference / "summary.json").read_text())
    assert (s["samples"], s["grid_points"], s["grid"]["shape"]) == (SAMPLES, 4, [2, 2])
    for p in s["points"]:
        for stats in [p["ee_max_error_mm"], p["joint_error_norm"], *p["max_abs_error"].values()]:
            assert stats["n"] + stats["diverged"] == SAMPLES
            assert {"mean", "p5", "p50", "p95", "max"} <= set(stats)
            assert len(stats["p50"]) == SMALL["experiment"]["periods"]
        assert p["bound"]["convention"] == "sound"
    prov = s["provenance"]
    assert {"compile_s", "run_s", "samples_per_s", "rollout_steps_per_s", "jax", "host"} <= set(
        prov
    )
    z = np.load(reference / "samples.npz")
    assert z["max_abs_error"].shape == (2, 2, SAMPLES, SMALL["experiment"]["periods"], 3)
    assert z["diverged"].shape == (2, 2, SAMPLES) and z["grid/gains.K"].tolist() == [0.5, 1.0]
    assert z["plant/b"].shape == (SAMPLES, 3) and z["plant/M4"].shape == (SAMPLES,)
    assert z["plant/stribeck_ratio"].shape == (SAMPLES, 3)
    assert z["disturbance/step_torques"].shape == (SAMPLES, 2, 3)
    for f in ("fan_chart.png", "histogram.png", "heatmap.png"):
        assert (reference / f).stat().st_size > 1000
    assert not (reference / cli_sweep.PARTIAL).exists()


def test_same_seed_same_summary_other_seed_other(reference, config_path, tmp_path):
    assert _sweep(config_path, tmp_path / "again", "--no-plots") == 0
    assert _outside_provenance(tmp_path / "again") == _outside_provenance(reference)
    assert _sweep(config_path, tmp_path / "seed2", "--no-plots", "--seed", "2") == 0
    other = _outside_provenance(tmp_path / "seed2")
    assert other["points"] != _outside_provenance(reference)["points"]


def test_existing_results_are_not_replaced(reference, config_path, capsys):
    assert _sweep(config_path, reference) == 2
    assert "--force" in capsys.readouterr().err


def test_interrupt_keeps_chunks_and_resume_finishes(
    reference, config_path, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "interrupted"
    calls = {"n": 0}
    update = cli_sweep._Progress.update

    def interrupt_third(self, rate):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        update(self, rate)

    monkeypatch.setattr(cli_sweep._Progress, "update", interrupt_third)
    assert _sweep(config_path, out) == 130
    err = capsys.readouterr().err
    assert "3 of 4 chunks done" in err and "--resume" in err
    assert len(list((out / cli_sweep.PARTIAL).glob("p*_c*.npz"))) == 3
    monkeypatch.setattr(cli_sweep._Progress, "update", update)
    assert _sweep(config_path, out) == 2  # neither --resume nor --force
    assert "--resume" in capsys.readouterr().err
    assert _sweep(config_path, out, "--resume", "--seed", "9") == 2  # another seed: refused
    assert _sweep(config_path, out, "--resume") == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["provenance"]["chunks_resumed"] == 3
    assert _outside_provenance(out) == _outside_provenance(reference)

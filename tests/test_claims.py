"""The claims evaluator on synthetic per-period data: each criterion passes where the paper's
statement holds and fails where it does not (no simulation here)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from smrlc_jax import claims as cl
from smrlc_jax import config

PAPER = tomllib.loads((config.DATA_DIR / "paper" / "liu_lee_2000.toml").read_text())
RECORD_KEYS = {"id", "criterion", "measured", "checks", "passed", "evaluable", "summary"}
LEARNING = 1e-3 * np.array([3.6, 1.3, 0.93, 0.72, 0.54, 0.45, 0.39, 0.36, 0.35, 0.34])
FLAT = np.full(10, 0.9e-3)


def _ok(rec, passed):
    assert RECORD_KEYS <= set(rec)
    assert isinstance(rec["passed"], bool) and rec["passed"] is passed, rec
    return rec


def test_claim_1_learning_falls_and_smc_flat():
    _ok(cl.claim_1(LEARNING, {"smc": FLAT}), True)
    _ok(cl.claim_1(FLAT, {"smc": FLAT}), False)  # no learning
    rising = FLAT * np.linspace(1, 2, 10)
    rec = _ok(cl.claim_1(LEARNING, {"smc": rising}), False)  # SMC that changes
    assert rec["checks"] == {"smrlc_falls": True, "smrlc_monotone": True, "smc_flat": False}
    rebound = LEARNING.copy()
    rebound[3] = 1.1 * rebound[2]
    _ok(cl.claim_1(rebound, {"smc": FLAT}), False)


def test_claim_2_largest_error_at_start():
    err = np.full((3, 1000), 1e-4)
    err[0, 50] = 3e-3  # t = 0.05 s of a 1 s period
    _ok(cl.claim_2(err, dt=1e-3, T=1.0), True)
    err[0, 50], err[0, 600] = 1e-4, 3e-3  # middle of period 1
    _ok(cl.claim_2(err, dt=1e-3, T=1.0), False)
    err[0, 600], err[2, 10] = 1e-4, 3e-3  # start of a later period
    rec = _ok(cl.claim_2(err, dt=1e-3, T=1.0), False)
    assert rec["measured"]["period"] == 3


def test_claim_3_sliding_variable_shrinks():
    _ok(cl.claim_3(np.geomspace(1e-2, 1e-4, 10)), True)
    _ok(cl.claim_3(np.full(10, 1e-2)), False)


def test_claim_4_levels_off_after_five_periods():
    _ok(cl.claim_4({"circle": LEARNING, "square": LEARNING}), True)
    linear = np.linspace(3e-3, 0.3e-3, 10)  # keeps improving at the same pace
    rec = _ok(cl.claim_4({"circle": LEARNING, "square": linear}), False)
    assert rec["checks"] == {"circle_levels_off": True, "square_levels_off": False}
    _ok(cl.claim_4({"circle": FLAT}), False)  # no reduction at all: NaN share, fails


def test_claim_5_square_band_from_paper_data():
    band = PAPER["results"]["square_error_band_mm"]
    _ok(cl.claim_5(LEARNING, band), True)
    _ok(cl.claim_5(LEARNING + 1.5e-3, band), False)


def test_claim_6_errors_at_corners():
    T, dt = 10.0, 1e-3
    t = np.arange(10000) * dt
    corners = (0.0, 2.5, 5.0, 7.5)
    d = np.min(np.abs(((t[:, None] - np.array(corners) + T / 2) % T) - T / 2), axis=1)
    at_corners = 1e-4 + 5e-4 * np.exp(-((d / 0.1) ** 2))
    _ok(cl.claim_6(at_corners, dt, T, corners), True)
    mid_side = at_corners + 6e-4 * np.exp(-(((t - 1.25) / 0.1) ** 2))
    _ok(cl.claim_6(mid_side, dt, T, corners), False)
    three = at_corners * np.where(np.abs(t - 5.0) < 0.6, 0.1, 1.0)  # no peak at one corner
    _ok(cl.claim_6(three, dt, T, corners), False)


def test_claim_7_ids_and_verdicts():
    better = _ok(cl.claim_7({"circle": LEARNING}, {"circle": FLAT}, "normalized"), True)
    worse = _ok(cl.claim_7({"circle": LEARNING}, {"circle": FLAT / 5}, "literal"), False)
    assert (better["id"], worse["id"]) == ("7b", "7a")


def test_claim_8_pd_comparable_and_endpoint():
    pd = {"circle": np.full(10, 5e-3)}
    gap = {"circle": np.full(10, 4e-3)}
    _ok(cl.claim_8(pd, {"circle": LEARNING}, gap), True)
    _ok(cl.claim_8(pd, {"circle": LEARNING / 3}, gap), False)  # PD 4× worse: not comparable
    _ok(cl.claim_8(pd, {"circle": LEARNING}, {"circle": np.full(10, 1e-5)}), False)  # closes


def test_claim_9_boundary_layer():
    names = ("theta", "R", "Z")
    sign, bl = {"c": np.array([0.7, 0.6, 0.5])}, {"c": np.array([0.03, 0.02, 0.04])}
    _ok(cl.claim_9(sign, bl, {"c": 3e-4}, {"c": 3.5e-4}, names), True)
    _ok(cl.claim_9(sign, bl, {"c": 3e-4}, {"c": 6e-4}, names), False)  # tracking much worse
    _ok(
        cl.claim_9(sign, {"c": np.array([0.03, 0.5, 0.04])}, {"c": 3e-4}, {"c": 3e-4}, names), False
    )


def test_too_few_periods_is_not_evaluable():
    rec = _ok(cl.claim_4({"circle": LEARNING[:3]}), False)
    assert rec["evaluable"] is False and "not evaluable" in rec["summary"]


def test_nan_fails():
    _ok(cl.claim_5(np.full(10, np.nan), 1.5), False)
    _ok(cl.claim_3(np.full(10, np.nan)), False)


def test_chattering_measure():
    P, S = 2, 1000
    smooth = np.sin(np.linspace(0, 2 * np.pi, S))[None, :, None] * np.ones((P, 1, 1))
    switching = smooth + np.where(np.arange(S) % 2, 1.0, -1.0)[None, :, None]
    assert cl.chattering(smooth).shape == (P, 1)
    np.testing.assert_allclose(cl.chattering(switching), 2.0, rtol=1e-2)  # ±1 switching: Δu = 2
    assert np.all(cl.chattering(smooth) < 0.01)


def _synthetic_runs(P=10, S=1000, good=True):
    """RunData for every run the evaluator reads, shaped like a reproduction's."""
    names, T, dt = ("theta", "R", "Z"), 1.0, 1e-3
    t = np.arange(S) * dt
    corners = tuple(k * T / 4 for k in range(4))
    d = np.min(np.abs(((t[:, None] - np.array(corners) + T / 2) % T) - T / 2), axis=1)
    shape = 0.2 + np.exp(-((d / 0.02) ** 2))  # peaks at corners, max 1.2 at t = 0

    def run(scale, chatter, corner_times=()):
        scale = np.asarray(scale, dtype=np.float64)
        ee = scale[:, None] * shape[None, :] / 1.2
        e = np.repeat(ee[:, :, None], 3, axis=2)
        u = chatter * np.where(np.arange(S) % 2, 1.0, -1.0)[None, :, None] * np.ones((P, 1, 3))
        return cl.RunData(
            names,
            dt,
            T,
            e.max(axis=1),
            np.repeat(scale[:, None], 3, 1),
            ee,
            e,
            u,
            False,
            corner_times,
        )

    learn = LEARNING[:P] if good else np.full(P, 1e-3)
    out = {}
    for path in ("circle", "square"):
        ct = corners if path == "square" else ()
        out[path] = {
            "smrlc": run(learn, 1.0, ct),
            "smrlc_boundary": run(1.1 * learn, 0.05, ct),
            "smc_literal": run(np.full(P, 0.2e-3), 1.0, ct),
            "smc_normalized": run(np.full(P, 0.9e-3), 1.0, ct),
            "pd": run(np.full(P, 5e-3), 0.0, ct),
        }
    return out


def test_evaluate_records_schema_and_order():
    records = cl.evaluate(_synthetic_runs(), PAPER)
    assert [r["id"] for r in records] == ["1", "2", "3", "4", "5", "6", "7a", "7b", "8", "9"]
    for r in records:
        assert {"id", "claim", "criterion", "measured", "passed", "where"} <= set(r)
        assert isinstance(r["passed"], bool)
    verdict = {r["id"]: r["passed"] for r in records}
    assert verdict["7a"] is False and verdict["7b"] is True  # 0.34 mm vs 0.2 and 0.9 mm
    assert verdict["1"] and verdict["4"] and verdict["5"] and verdict["9"]
    assert "literal" in records[6]["claim"] and "normalised" in records[7]["claim"]
    text = cl.claims_markdown(records)
    assert text.count("\n| ") == len(records) + 1 and "**FAIL**" in text


def test_evaluate_without_learning_fails_learning_claims():
    verdict = {r["id"]: r["passed"] for r in cl.evaluate(_synthetic_runs(good=False), PAPER)}
    assert not verdict["1"] and not verdict["4"]


def test_diverged_run_fails_its_claims():
    runs = _synthetic_runs()
    runs["square"]["smrlc"] = runs["square"]["smrlc"]._replace(diverged=True)
    verdict = {r["id"]: r["passed"] for r in cl.evaluate(runs, PAPER)}
    assert not verdict["5"] and not verdict["6"] and verdict["2"]


def test_robustness():
    base = [{"id": "1", "claim": "a", "passed": True}, {"id": "2", "claim": "b", "passed": False}]
    flip = [{"id": "1", "claim": "a", "passed": True}, {"id": "2", "claim": "b", "passed": True}]
    rows = cl.robustness({"baseline": base, "x*2": base, "x/2": flip})
    assert [r["robust"] for r in rows] == [True, False]
    assert rows[1]["flips"] == ["x/2"]
    md = cl.robustness_markdown(rows, {"x*2": "x doubled", "x/2": "x halved"})
    assert "| 2 | ✗ | ✗ | ✓ | no (flips: x/2) |" in md


@pytest.mark.parametrize("name", [n for n in dir(cl) if n.isupper()])
def test_thresholds_are_positive_numbers(name):
    value = getattr(cl, name)
    assert isinstance(value, float) and np.isfinite(value) and value > 0

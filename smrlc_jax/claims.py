"""The paper's experimental claims (docs/theory.md §6) as pure functions of simulation results.

Liu & Lee (2000) state their experimental results in words, with one hard number (the square's
±1.5 mm). Each ``claim_*`` function below reads one claim as a numerical criterion on NumPy
arrays and returns a claim record:

    {"id", "criterion", "measured": {name: number}, "checks": {name: bool}, "passed": bool,
     "evaluable": bool, "summary": short text}

``evaluate`` feeds the functions from the runs of a reproduction and adds the claim's text and
its place in the paper (``data/paper/liu_lee_2000.toml``, read by the caller and passed in as
``paper``). A claim is ``passed`` when it is evaluable and every check holds; a claim that needs
more periods than were run is not evaluable (and not passed). NaN (a diverged run) fails.

The paper's words are read through the named thresholds below. They were fixed before the
first reproduction was run and are not tuned to make claims pass; a claim that simulation does
not reproduce is a finding. Errors are in m inside, reported in mm (keys ending ``_mm``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

FALL_RATIO_MAX = 0.5
"""Claim 1: "falls": SMRLC's max |e_Z| in period 5 is at most half of that in period 1."""

MONOTONE_TOL = 0.02
"""Claim 1: and each of periods 2..5 is at most 2 % above the one before it (no rebound)."""

FLAT_SPREAD_MAX = 0.10
"""Claim 1: "stays the same": SMC's (max − min)/max of the per-period max |e_Z| is ≤ 10 %."""

START_FRACTION = 0.10
"""Claim 2: "at the start of period 1": the run's largest |e_Z| lies in period 1, in its first
10 % (1 s of the 10 s circle, which covers the 0.76 s acceleration ramp)."""

SHRINK_RATIO_MAX = 0.5
"""Claim 3: "shrinks": the RMS of SMRLC's R-axis sliding variable in the last period is at most
half of that in period 1."""

LEVEL_OFF_FRACTION = 0.9
"""Claim 4: "no significant improvement after five periods": at least 90 % of the reduction of
the max |e_Z| from period 1 to the last period has happened by period 5."""

CORNER_WINDOW_FRACTION = 0.2
"""Claim 6: a corner's window is ±0.2 of a side's duration around the corner (±0.5 s on the 10 s
square: its deceleration into and acceleration out of the corner)."""

CORNER_PEAK_RATIO_MIN = 1.5
"""Claim 6: "concentrate at the four corners": in the last period, the smallest of the four
corner peaks of the end-effector error is at least 1.5 × the largest error away from corners."""

COMPARABLE_FACTOR = 2.0
"""Claim 8: "comparable": PD's max end-effector error in period 1 is within a factor 2 (either
way) of SMRLC's in period 1."""

ENDPOINT_GAP_MIN = 1e-3
"""Claim 8: "the departure and arrival points do not coincide": PD's end-effector error at the
end of every period, where the desired path returns to its start, is at least 1 mm (m); 1 % of
the 0.1 m paths, about the smallest gap one can see in plots like Figs. 10-14."""

CHATTER_RATIO_MAX = 0.5
"""Claim 9: "reduces chattering": with the boundary layer, the chattering measure (``chattering``)
of the last period is at most half of that with sgn, on every axis."""

SIMILAR_TRACKING_MAX = 1.25
"""Claim 9: "at similar tracking": with the boundary layer, the last period's max end-effector
error is at most 1.25 × that with sgn."""


class RunData(NamedTuple):
    """One simulation as the claims see it (NumPy; P periods, S steps per period, n joints).

    max_abs_error, rms_s: (P, n) per-period metrics (``smrlc_jax.Metrics``), rad or m;
    ee_error: (P, S) end-effector error ‖FK(q) − FK(q_d)‖ at every step (m); e, u: (P, S, n)
    joint error and applied torque at every step; corner_times: the path's corners in [0, T)
    (s), empty for smooth paths.
    """

    joint_names: tuple[str, ...]
    dt: float
    T: float
    max_abs_error: np.ndarray
    rms_s: np.ndarray
    ee_error: np.ndarray
    e: np.ndarray
    u: np.ndarray
    diverged: bool = False
    corner_times: tuple[float, ...] = ()

    def joint(self, name: str) -> int:
        return self.joint_names.index(name)


def chattering(u: np.ndarray) -> np.ndarray:
    """Chattering of a torque: RMS of its first difference Δu(k) = u(k) − u(k−1) within each period.

    u: (P, S, n) at full rate → (P, n), in N·m or N per sample. A smooth torque changes by
    O(Δt) per sample; switching of sgn(s) changes it by up to 2Q, so this measure is dominated by
    the switching part (it is a high-pass filter with gain 2 at the Nyquist frequency).
    """
    u = np.asarray(u, dtype=np.float64)
    return np.sqrt(np.mean(np.diff(u, axis=1) ** 2, axis=1))


def arrival_gap(ee_error: np.ndarray) -> np.ndarray:
    """End-effector error at the last step of each period, where the desired path returns to its
    start (both paths are at rest there): ee_error (P, S) → (P,) (m)."""
    return np.asarray(ee_error)[:, -1]


def _mm(x):
    return float(np.asarray(x, dtype=np.float64) * 1e3)


def _rel_spread(x):
    x = np.asarray(x, dtype=np.float64)
    return float((np.max(x) - np.min(x)) / np.max(x))


def _record(cid, criterion, measured, checks, summary, evaluable=True):
    checks = {k: bool(v) for k, v in checks.items()}
    return {
        "id": cid,
        "criterion": criterion,
        "measured": measured,
        "checks": checks,
        "passed": bool(evaluable and checks and all(checks.values())),
        "evaluable": bool(evaluable),
        "summary": summary,
    }


def _too_few(cid, criterion, need, got):
    return _record(
        cid,
        criterion,
        {"periods": got},
        {},
        f"not evaluable: needs ≥ {need} periods, ran {got}",
        False,
    )


def claim_1(smrlc_z: np.ndarray, smc_z: Mapping[str, np.ndarray], *, n_learn: int = 5) -> dict:
    """Circle: SMRLC's per-period max |e_Z| falls over periods 1..n_learn; SMC's stays the same.

    smrlc_z: (P,) per-period max |e_Z| of SMRLC (m); smc_z: {variant: (P,)} for each SMC.
    """
    crit = (
        f"SMRLC: E_{n_learn}/E_1 ≤ {FALL_RATIO_MAX} and each of periods 2..{n_learn} ≤ "
        f"(1 + {MONOTONE_TOL}) × the one before; every SMC: (max − min)/max over all periods ≤ "
        f"{FLAT_SPREAD_MAX} (E_p: max |e_Z| in period p)"
    )
    E = np.asarray(smrlc_z, dtype=np.float64)
    if E.shape[0] < n_learn:
        return _too_few("1", crit, n_learn, E.shape[0])
    ratio = float(E[n_learn - 1] / E[0])
    steps = E[1:n_learn] / E[: n_learn - 1]
    spreads = {k: _rel_spread(v) for k, v in smc_z.items()}
    checks = {
        "smrlc_falls": ratio <= FALL_RATIO_MAX,
        "smrlc_monotone": np.all(steps <= 1 + MONOTONE_TOL),
    }
    checks.update({f"{k}_flat": s <= FLAT_SPREAD_MAX for k, s in spreads.items()})
    measured = {
        "smrlc_max_error_z_mm": [_mm(x) for x in E],
        f"smrlc_ratio_period{n_learn}_to_1": ratio,
        "smrlc_max_step_ratio": float(np.max(steps)) if steps.size else None,
        **{f"{k}_spread": s for k, s in spreads.items()},
        **{f"{k}_max_error_z_mm": [_mm(x) for x in v] for k, v in smc_z.items()},
    }
    smc_txt = ", ".join(f"{k} spread {100 * s:.1f} %" for k, s in spreads.items())
    return _record("1", crit, measured, checks, f"SMRLC E{n_learn}/E1 = {ratio:.2f}; {smc_txt}")


def claim_2(err: np.ndarray, dt: float, T: float) -> dict:
    """The largest error of the run is at the start of period 1.

    err: (P, S) |e_Z| of SMRLC on the circle at every step (m).
    """
    crit = f"argmax of |e_Z| over the whole run in period 1 at t ≤ {START_FRACTION} T"
    err = np.asarray(err, dtype=np.float64)
    P, S = err.shape
    if P < 2:
        return _too_few("2", crit, 2, P)
    p, k = divmod(int(np.nanargmax(err)), S)
    t = k * dt
    checks = {"in_period_1": p == 0, "at_start": t <= START_FRACTION * T}
    measured = {
        "period": p + 1,
        "t_s": t,
        "max_error_z_mm": _mm(err[p, k]),
        "window_s": START_FRACTION * T,
    }
    return _record(
        "2",
        crit,
        measured,
        checks,
        f"max |e_Z| {_mm(err[p, k]):.2f} mm in period {p + 1} at t = {t:.2f} s",
    )


def claim_3(
    rms_s_R: np.ndarray, smc_rms_s_R: Mapping[str, np.ndarray] | None = None, *, n_learn: int = 5
) -> dict:
    """The sliding variable shrinks with learning (Fig. 9): rms s_R, last period vs the first.

    rms_s_R: (P,) per-period RMS of SMRLC's R-axis sliding variable (m/s); smc_rms_s_R: the
    same for the SMCs (reported, not judged).
    """
    crit = f"SMRLC: rms s_R in the last period ≤ {SHRINK_RATIO_MAX} × rms s_R in period 1"
    s = np.asarray(rms_s_R, dtype=np.float64)
    if s.shape[0] < n_learn:
        return _too_few("3", crit, n_learn, s.shape[0])
    ratio = float(s[-1] / s[0])
    measured = {"smrlc_rms_s_R": s.tolist(), "ratio_last_to_first": ratio}
    for k, v in (smc_rms_s_R or {}).items():
        measured[f"{k}_rms_s_R"] = np.asarray(v, dtype=np.float64).tolist()
    return _record(
        "3",
        crit,
        measured,
        {"shrinks": ratio <= SHRINK_RATIO_MAX},
        f"rms s_R last/first = {ratio:.3f}",
    )


def claim_4(series: Mapping[str, np.ndarray], *, n_learn: int = 5) -> dict:
    """No significant improvement after n_learn periods, on every trajectory.

    series: {trajectory: (P,) per-period max |e_Z| of SMRLC (m)}.
    """
    crit = (
        f"on each path, (E_1 − E_{n_learn})/(E_1 − E_P) ≥ {LEVEL_OFF_FRACTION} "
        f"(the share of the total reduction achieved by period {n_learn})"
    )
    P = min(np.asarray(v).shape[0] for v in series.values())
    if P <= n_learn:
        return _too_few("4", crit, n_learn + 1, P)
    checks, measured, parts = {}, {}, []
    for name, v in series.items():
        E = np.asarray(v, dtype=np.float64)
        total = E[0] - E[-1]
        frac = float((E[0] - E[n_learn - 1]) / total) if total > 0 else float("nan")
        checks[f"{name}_levels_off"] = frac >= LEVEL_OFF_FRACTION
        measured[f"{name}_share_by_period{n_learn}"] = frac
        measured[f"{name}_ratio_last_to_period{n_learn}"] = float(E[-1] / E[n_learn - 1])
        parts.append(f"{name} {100 * frac:.0f} %")
    return _record(
        "4", crit, measured, checks, f"share of reduction by period {n_learn}: " + ", ".join(parts)
    )


def claim_5(square_z: np.ndarray, band_mm: float, *, n_learn: int = 5) -> dict:
    """Square: the error reduces to within ±band_mm (max |e_Z| from period n_learn on).

    square_z: (P,) per-period max |e_Z| of SMRLC on the square (m).
    """
    crit = f"SMRLC on the square: max |e_Z| over periods {n_learn}..P ≤ {band_mm} mm"
    E = np.asarray(square_z, dtype=np.float64)
    if E.shape[0] < n_learn:
        return _too_few("5", crit, n_learn, E.shape[0])
    worst = _mm(np.max(E[n_learn - 1 :]))
    measured = {
        "max_error_z_mm_after_learning": worst,
        "band_mm": band_mm,
        "period1_max_error_z_mm": _mm(E[0]),
    }
    return _record(
        "5", crit, measured, {"within_band": worst <= band_mm}, f"{worst:.3f} mm vs ±{band_mm} mm"
    )


def claim_6(
    ee_last: np.ndarray,
    dt: float,
    T: float,
    corner_times,
    *,
    n_corners: int = 4,
    periods: int | None = None,
    n_learn: int = 5,
) -> dict:
    """Square: the residual (last-period) end-effector errors peak at each of the corners.

    ee_last: (S,) end-effector error of SMRLC in the last period (m); corner_times: the
    corners' times in [0, T) (s); periods: how many periods were run (for evaluability).
    """
    crit = (
        f"last period: min over the {n_corners} corners of the max error within ±"
        f"{CORNER_WINDOW_FRACTION} × (T/{n_corners}) of the corner ≥ {CORNER_PEAK_RATIO_MIN} × the "
        "max error elsewhere"
    )
    if periods is not None and periods < n_learn:
        return _too_few("6", crit, n_learn, periods)
    corners = np.asarray(corner_times, dtype=np.float64)
    if corners.shape != (n_corners,):
        return _record(
            "6",
            crit,
            {"corners": corners.tolist()},
            {},
            f"not evaluable: path has {corners.size} corners",
            False,
        )
    ee = np.asarray(ee_last, dtype=np.float64)
    t = np.arange(ee.shape[0]) * dt
    d = np.abs(((t[:, None] - corners[None, :] + T / 2) % T) - T / 2)
    inside = d <= CORNER_WINDOW_FRACTION * T / n_corners
    peaks = np.array([np.max(ee[inside[:, i]]) for i in range(n_corners)])
    away = float(np.max(ee[~inside.any(axis=1)]))
    ratio = float(np.min(peaks) / away)
    measured = {
        "corner_peaks_mm": [_mm(x) for x in peaks],
        "max_away_mm": _mm(away),
        "ratio": ratio,
    }
    return _record(
        "6",
        crit,
        measured,
        {"peaks_at_corners": ratio >= CORNER_PEAK_RATIO_MIN},
        f"smallest corner peak / max elsewhere = {ratio:.2f}",
    )


def claim_7(
    smrlc_z: Mapping[str, np.ndarray],
    smc_z: Mapping[str, np.ndarray],
    variant: str,
    *,
    n_learn: int = 5,
) -> dict:
    """SMRLC outperforms SMC: after learning, SMRLC's max |e_Z| is below the SMC's, on each path.

    smrlc_z, smc_z: {trajectory: (P,) per-period max |e_Z| (m)}; variant: which SMC
    ('literal' or 'normalized'), which sets the record's id (7a, 7b).
    """
    cid = {"literal": "7a", "normalized": "7b"}.get(variant, f"7-{variant}")
    crit = f"on each path, SMRLC's max |e_Z| in the last period < SMC ({variant})'s"
    P = min(np.asarray(v).shape[0] for v in smrlc_z.values())
    if P < n_learn:
        return _too_few(cid, crit, n_learn, P)
    checks, measured, parts = {}, {}, []
    for name in smrlc_z:
        a, b = float(np.asarray(smrlc_z[name])[-1]), float(np.asarray(smc_z[name])[-1])
        checks[f"{name}_smrlc_better"] = a < b
        measured[f"{name}_smrlc_mm"], measured[f"{name}_smc_mm"] = _mm(a), _mm(b)
        parts.append(f"{name} {_mm(a):.3f} vs {_mm(b):.3f} mm")
    return _record(cid, crit, measured, checks, f"SMRLC vs SMC {variant}: " + ", ".join(parts))


def claim_8(
    pd_ee: Mapping[str, np.ndarray],
    smrlc_ee: Mapping[str, np.ndarray],
    pd_gap: Mapping[str, np.ndarray],
) -> dict:
    """PD is comparable to SMRLC's first period, and its end point does not return to its start.

    pd_ee, smrlc_ee: {trajectory: (P,) per-period max end-effector error (m)}; pd_gap:
    {trajectory: (P,) PD's end-effector error at the end of each period (m), ``arrival_gap``}.
    """
    crit = (
        f"on each path, 1/{COMPARABLE_FACTOR} ≤ PD's max ee error in period 1 / SMRLC's ≤ "
        f"{COMPARABLE_FACTOR}, and PD's ee error at the end of every period ≥ "
        f"{ENDPOINT_GAP_MIN * 1e3} mm"
    )
    checks, measured, parts = {}, {}, []
    for name in pd_ee:
        ratio = float(np.asarray(pd_ee[name])[0] / np.asarray(smrlc_ee[name])[0])
        gap = float(np.min(pd_gap[name]))
        checks[f"{name}_comparable"] = 1 / COMPARABLE_FACTOR <= ratio <= COMPARABLE_FACTOR
        checks[f"{name}_endpoint_gap"] = gap >= ENDPOINT_GAP_MIN
        measured[f"{name}_pd_to_smrlc_period1"] = ratio
        measured[f"{name}_pd_min_endpoint_gap_mm"] = _mm(gap)
        parts.append(f"{name} ratio {ratio:.2f}, gap {_mm(gap):.2f} mm")
    return _record("8", crit, measured, checks, "PD/SMRLC period 1: " + ", ".join(parts))


def claim_9(
    chatter_sign: Mapping[str, np.ndarray],
    chatter_boundary: Mapping[str, np.ndarray],
    ee_sign: Mapping[str, float],
    ee_boundary: Mapping[str, float],
    joint_names: tuple[str, ...],
    *,
    periods: int | None = None,
    n_learn: int = 5,
) -> dict:
    """The boundary layer reduces chattering at similar tracking (Eq. 36 vs Eq. 20).

    chatter_*: {trajectory: (n,) ``chattering`` of the last period}; ee_*: {trajectory: max
    end-effector error of the last period (m)}; periods: how many were run. Chattering
    happens once s stays near the sliding surface, i.e. after learning: fewer than n_learn
    periods are not evaluable.
    """
    crit = (
        f"on each path and every axis, chattering (RMS of Δu per sample, last period) with the "
        f"boundary layer ≤ {CHATTER_RATIO_MAX} × with sgn, and its last-period max ee error ≤ "
        f"{SIMILAR_TRACKING_MAX} × sgn's"
    )
    if periods is not None and periods < n_learn:
        return _too_few("9", crit, n_learn, periods)
    checks, measured, parts = (
        {},
        {"chattering_measure": "RMS of u(k) − u(k−1) over the last period"},
        [],
    )
    for name in chatter_sign:
        r = np.asarray(chatter_boundary[name], dtype=np.float64) / np.asarray(
            chatter_sign[name], dtype=np.float64
        )
        tr = float(ee_boundary[name] / ee_sign[name])
        checks[f"{name}_less_chattering"] = np.all(r <= CHATTER_RATIO_MAX)
        checks[f"{name}_similar_tracking"] = tr <= SIMILAR_TRACKING_MAX
        measured[f"{name}_chattering_sign"] = dict(
            zip(joint_names, np.asarray(chatter_sign[name], dtype=np.float64).tolist(), strict=True)
        )
        measured[f"{name}_chattering_boundary"] = dict(
            zip(
                joint_names,
                np.asarray(chatter_boundary[name], dtype=np.float64).tolist(),
                strict=True,
            )
        )
        measured[f"{name}_chattering_ratio_max"] = float(np.max(r))
        measured[f"{name}_tracking_ratio"] = tr
        parts.append(f"{name} Δu ratio ≤ {np.max(r):.2f}, tracking ×{tr:.2f}")
    return _record("9", crit, measured, checks, ", ".join(parts))


def _ok(runs: Mapping[str, RunData]) -> bool:
    return not any(r.diverged for r in runs.values())


def evaluate(runs: Mapping[str, Mapping[str, RunData]], paper: Mapping) -> list[dict]:
    """Every claim of docs/theory.md §6 on the runs of a reproduction.

    runs: {trajectory: {run: RunData}} with trajectories 'circle' and 'square' and runs
    'smrlc', 'smrlc_boundary', 'smc_literal', 'smc_normalized', 'pd'; paper: the parsed
    ``data/paper/liu_lee_2000.toml`` (its [results] numbers and [claims] texts are used).
    Returns the claim records in the paper's order, with "claim" and "where" added.
    """
    res = paper["results"]
    n_learn = int(res["no_improvement_after_period"])
    c, sq = runs["circle"], runs["square"]
    iz, iR = c["smrlc"].joint("Z"), c["smrlc"].joint("R")
    z = {name: {k: r.max_abs_error[:, iz] for k, r in tr.items()} for name, tr in runs.items()}
    ee = {name: {k: np.max(r.ee_error, axis=1) for k, r in tr.items()} for name, tr in runs.items()}
    paths = tuple(runs)
    smc = {
        "smc_literal": z["circle"]["smc_literal"],
        "smc_normalized": z["circle"]["smc_normalized"],
    }

    def last(tr, k):
        return {p: v[k][-1] for p, v in tr.items()}

    records = [
        (claim_1(z["circle"]["smrlc"], smc, n_learn=n_learn), (c,)),
        (claim_2(np.abs(c["smrlc"].e[..., iz]), c["smrlc"].dt, c["smrlc"].T), (c,)),
        (
            claim_3(c["smrlc"].rms_s[:, iR], {k: c[k].rms_s[:, iR] for k in smc}, n_learn=n_learn),
            (c,),
        ),
        (claim_4({p: z[p]["smrlc"] for p in paths}, n_learn=n_learn), (c, sq)),
        (claim_5(z["square"]["smrlc"], float(res["square_error_band_mm"]), n_learn=n_learn), (sq,)),
        (
            claim_6(
                sq["smrlc"].ee_error[-1],
                sq["smrlc"].dt,
                sq["smrlc"].T,
                sq["smrlc"].corner_times,
                n_corners=int(res["square_corners"]),
                periods=sq["smrlc"].ee_error.shape[0],
                n_learn=n_learn,
            ),
            (sq,),
        ),
    ]
    for variant in ("literal", "normalized"):
        rec = claim_7(
            {p: z[p]["smrlc"] for p in paths},
            {p: z[p][f"smc_{variant}"] for p in paths},
            variant,
            n_learn=n_learn,
        )
        records.append((rec, (c, sq)))
    records.append(
        (
            claim_8(
                {p: ee[p]["pd"] for p in paths},
                {p: ee[p]["smrlc"] for p in paths},
                {p: arrival_gap(runs[p]["pd"].ee_error) for p in paths},
            ),
            (c, sq),
        )
    )
    records.append(
        (
            claim_9(
                {p: chattering(runs[p]["smrlc"].u[-1:])[0] for p in paths},
                {p: chattering(runs[p]["smrlc_boundary"].u[-1:])[0] for p in paths},
                last(ee, "smrlc"),
                last(ee, "smrlc_boundary"),
                c["smrlc"].joint_names,
                periods=c["smrlc"].u.shape[0],
                n_learn=n_learn,
            ),
            (c, sq),
        )
    )
    out = []
    for rec, used in records:
        base = rec["id"].rstrip("ab").split("-")[0]
        text = paper["claims"][base]
        if base == "7":
            variant = {"7a": "literal", "7b": "torque-normalised"}.get(rec["id"], rec["id"][2:])
            text = {**text, "text": f"{text['text'].rstrip('.')} ({variant} SMC)."}
        if not all(_ok(u) for u in used):
            rec = {**rec, "passed": False, "summary": "a run diverged: " + rec["summary"]}
        out.append(
            {
                "id": rec["id"],
                "claim": text["text"],
                "where": text["where"],
                **{k: v for k, v in rec.items() if k != "id"},
            }
        )
    return out


def robustness(verdicts: Mapping[str, list[dict]], baseline: str = "baseline") -> list[dict]:
    """Which claims keep their verdict when the assumed parameters vary.

    verdicts: {variant: claim records (``evaluate``)}, one variant named ``baseline``. Returns
    one row per claim: id, the baseline verdict, {variant: passed}, ``robust`` (the verdict is
    the same in every variant) and ``flips`` (the variants that change it).
    """
    base = verdicts[baseline]
    rows = []
    for i, rec in enumerate(base):
        by = {v: bool(recs[i]["passed"]) for v, recs in verdicts.items()}
        flips = [v for v, p in by.items() if p != rec["passed"]]
        rows.append(
            {
                "id": rec["id"],
                "claim": rec["claim"],
                "baseline": bool(rec["passed"]),
                "by_variant": by,
                "robust": not flips,
                "flips": flips,
            }
        )
    return rows


def claims_markdown(
    records: list[dict], *, title: str = "Claims of Liu & Lee (2000) in simulation"
) -> str:
    """A Markdown table of claim records: id, claim, criterion, measured, result."""
    n = sum(r["passed"] for r in records)
    lines = [
        f"# {title}",
        "",
        f"{n} of {len(records)} rows pass (the paper's 9 claims; claim 7 in two rows). "
        "Thresholds: `smrlc_jax/claims.py`; numbers in `claims.json`.",
        "",
        "| id | claim (paper) | criterion | measured | result |",
        "|---|---|---|---|---|",
    ]
    for r in records:
        verdict = "PASS" if r["passed"] else ("not evaluable" if not r["evaluable"] else "**FAIL**")
        cells = [r["id"], f"{r['claim']} ({r['where']})", r["criterion"], r["summary"], verdict]
        lines.append("| " + " | ".join(str(x).replace("|", "\\|") for x in cells) + " |")
    return "\n".join(lines) + "\n"


def robustness_markdown(rows: list[dict], descriptions: Mapping[str, str]) -> str:
    """A Markdown table of ``robustness`` rows: one column per variant, ✓ pass, ✗ fail."""
    variants = list(rows[0]["by_variant"]) if rows else []
    lines = [
        "# Sensitivity of the claims to the assumed parameters",
        "",
        "Each column re-runs the reproduction with one group of assumed values scaled "
        "(✓ pass, ✗ fail). A claim is robust when its verdict is the same in every column.",
        "",
        "| id | " + " | ".join(variants) + " | robust |",
        "|---|" + "---|" * len(variants) + "---|",
    ]
    for r in rows:
        marks = ["✓" if r["by_variant"][v] else "✗" for v in variants]
        rob = "yes" if r["robust"] else "no (flips: " + ", ".join(r["flips"]) + ")"
        lines.append(f"| {r['id']} | " + " | ".join(marks) + f" | {rob} |")
    lines += ["", "Variants:", ""] + [f"- `{k}`: {v}" for k, v in descriptions.items()]
    return "\n".join(lines) + "\n"

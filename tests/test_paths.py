"""Paths from data (smrlc_jax/paths.py): the periodic cubic spline, Cartesian IK, bad input."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import config, paths
from smrlc_jax.plants import PLANAR2, RTZ
from smrlc_jax.trajectory import Circle, JointCosine, reference
from smrlc_jax.validate import ConfigError

ROOT = Path(__file__).resolve().parents[1]
BASE = tomllib.loads((ROOT / "data" / "experiments" / "rtz_circle.toml").read_text())
COSINE = JointCosine(T=2.0, q0=(1.0, 0.3, 0.1), amplitude=(0.4, 0.1, 0.05))


def _waypoints(K=12, n=3, seed=0):
    """K waypoints at irregular times over T = 2 s and the closing row: (t (K+1,), q (K+1, n))."""
    k1, k2 = jax.random.split(jax.random.key(seed))
    with jax.enable_x64(True):
        gaps = 0.5 + np.asarray(jax.random.uniform(k1, (K,), jnp.float64))
        q = np.asarray(jax.random.normal(k2, (K, n), jnp.float64))
    t = np.concatenate([[0.0], np.cumsum(gaps)])
    t *= 2.0 / t[-1]
    return t, np.concatenate([q, q[:1]])


def _cosine_rows(K, path=COSINE):
    t = np.linspace(0.0, path.T, K + 1)
    with jax.enable_x64(True):
        q = np.asarray(jax.jit(jax.vmap(path.joints))(jnp.asarray(t)))
    return t, q


def _csv(file: Path, header, t, cols) -> Path:
    rows = [",".join(header)] + [
        ",".join(repr(float(x)) for x in (ti, *ci)) for ti, ci in zip(t, cols, strict=True)
    ]
    file.write_text("\n".join(rows) + "\n")
    return file


def _load(tmp_path, trajectory: dict, plant="rtz", **sections):
    raw = {k: dict(v) for k, v in BASE.items()}
    raw["trajectory"] = trajectory
    raw["experiment"]["plant"] = plant
    if plant == "planar2":
        raw["gains"] = {k: v[:2] for k, v in raw["gains"].items()}
        raw.pop("plant"), raw.pop("nominal")
    raw.update(sections)
    return config.from_dict(raw, base_dir=tmp_path)


# --- the spline -------------------------------------------------------------------------------


def test_cyclic_tridiagonal_solves_the_dense_system():
    K = 7
    lower, upper = np.linspace(0.5, 1.5, K), np.linspace(2.0, 1.0, K)
    diag = 2 * (lower + upper)
    rhs = np.arange(2 * K, dtype=np.float64).reshape(K, 2) ** 1.5
    A = np.diag(diag) + np.diag(lower[1:], -1) + np.diag(upper[:-1], 1)
    A[0, -1], A[-1, 0] = lower[0], upper[-1]
    np.testing.assert_allclose(
        paths.cyclic_tridiagonal(lower, diag, upper, rhs), np.linalg.solve(A, rhs), rtol=1e-13
    )


def test_spline_through_waypoints_periodic_and_c2():
    t, q = _waypoints()
    sp = paths.spline_path(t, q)
    at = sp.tabulate(t[:-1])
    np.testing.assert_allclose(at[0], q[:-1], atol=1e-13)  # through every waypoint
    # continuity at every knot, the wrap included: the end of interval i−1 (i−1 = K−1 at the
    # wrap) against the start of interval i, for q, q̇, q̈
    c, h = sp.coefficients, np.diff(t)[:, None]
    end = (
        c[:, 0] + h * (c[:, 1] + h * (c[:, 2] + h * c[:, 3])),
        c[:, 1] + h * (2 * c[:, 2] + 3 * h * c[:, 3]),
        2 * c[:, 2] + 6 * h * c[:, 3],
    )
    for k in range(3):
        np.testing.assert_allclose(np.roll(end[k], 1, axis=0), at[k], atol=1e-11)
    # finite differences across the wrap t = T ≡ 0 give q̇(0) and q̈(0) up to the terms of the
    # jerks j⁺, j⁻ on either side, (j⁺ + j⁻) δ²/12 and (j⁺ − j⁻) δ/6: a jump in q̇ or q̈ would
    # add a term growing as 1/δ
    jp, jm = 6 * c[0, 3], 6 * c[-1, 3]
    for d in (1e-2, 1e-3):
        qm, q0, qp = sp.tabulate(np.asarray([sp.T - d, 0.0, d]))[0]
        np.testing.assert_allclose((qp - qm) / (2 * d) - at[1][0], (jp + jm) * d**2 / 12, atol=1e-9)
        np.testing.assert_allclose(
            (qp - 2 * q0 + qm) / d**2 - at[2][0], (jp - jm) * d / 6, atol=1e-7
        )
    # the JAX evaluation (joints, differentiated by jvp) is the NumPy one
    ts = np.linspace(-0.3, 2.3, 41)
    with jax.enable_x64(True):
        jvp = jax.jit(jax.vmap(lambda x: jax.jvp(sp.joints, (x,), (jnp.ones_like(x),))))
        qj, qdj = jvp(jnp.asarray(ts))
    np.testing.assert_allclose(np.asarray(qj), sp.tabulate(ts)[0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(qdj), sp.tabulate(ts)[1], atol=1e-11)
    scipy_interp = pytest.importorskip("scipy.interpolate")  # an independent periodic spline
    ref = scipy_interp.CubicSpline(t, q, bc_type="periodic")
    for k in range(3):
        np.testing.assert_allclose(sp.tabulate(ts)[k], ref(np.mod(ts, 2.0), k), atol=1e-10)


def test_extremes_are_the_peaks():
    t, q = _waypoints(K=9, n=2, seed=1)
    sp = paths.spline_path(t, q)
    v, tv, a, ta = sp.extremes()
    dense = np.sort(np.concatenate([np.linspace(0.0, sp.T, 20_001), t]))
    _, qd, qdd = sp.tabulate(dense)
    np.testing.assert_allclose(v, np.abs(qd).max(axis=0), rtol=1e-6)
    np.testing.assert_allclose(a, np.abs(qdd).max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(np.abs(sp.tabulate(tv)[1]).diagonal(), v, rtol=1e-12)
    np.testing.assert_allclose(np.abs(sp.tabulate(ta)[2]).diagonal(), a, rtol=1e-12)


def test_converges_to_a_closed_form_at_the_cubic_spline_orders():
    """q, q̇, q̈ of JointCosine's samples: errors fall 16×, 8×, 4× as the points double."""
    dense = np.linspace(0.0, COSINE.T, 2001)
    exact = reference(COSINE, RTZ, 1e-3)
    errs = []
    for K in (16, 32, 64):
        got = paths.spline_path(*_cosine_rows(K)).tabulate(dense[:-1])
        errs.append([np.max(np.abs(g - e)) for g, e in zip(got, exact[:3], strict=True)])
    order = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    assert np.all(order[:, 0] > 3.9) and np.all(order[:, 1] > 2.9) and np.all(order[:, 2] > 1.9)
    assert errs[-1][0] < 1e-7  # q within 0.1 µrad at 32 points per second


def test_joint_csv_rebuilds_joint_cosine(tmp_path):
    """The whole reader: a CSV of JointCosine's samples → the reference tables of JointCosine."""
    t, q = _cosine_rows(64)
    _csv(tmp_path / "p.csv", ["t", "theta", "R", "Z"], t, q)
    cfg = _load(tmp_path, {"kind": "joint_csv", "file": "p.csv"}, timing={"dt": 1e-3})
    got, exact = reference(cfg.experiment.path, RTZ, 1e-3), reference(COSINE, RTZ, 1e-3)
    for g, e, tol in zip(got[:3], exact[:3], (1e-7, 1e-5, 2e-3), strict=True):
        np.testing.assert_allclose(g, e, atol=tol)
    tr = cfg.resolved["trajectory"]
    assert tr["file"] == str(tmp_path / "p.csv") and tr["T"] == 2.0 and len(tr["sha256"]) == 64
    again = config.from_dict(cfg.resolved, base_dir="/")  # the record's config reads back
    assert again.experiment.path == cfg.experiment.path
    (tmp_path / "p.csv").write_text((tmp_path / "p.csv").read_text() + "\n# edited\n")
    with pytest.raises(ConfigError, match="the file changed since"):
        config.from_dict(cfg.resolved, base_dir="/")


def test_blend_closes_the_end_into_the_start(tmp_path):
    t, q = _cosine_rows(40)
    q = q + np.outer(t, [0.01, 0.0, -0.002])  # a drift: the last row misses the first
    _csv(tmp_path / "p.csv", ["t", "q1", "q2", "q3"], t, q)
    with pytest.raises(ConfigError, match=r"does not repeat the first \(gap theta 0.02 rad, R 0 m"):
        _load(tmp_path, {"kind": "joint_csv", "file": "p.csv"})
    cfg = _load(tmp_path, {"kind": "joint_csv", "file": "p.csv", "close": "blend", "blend": 0.25})
    sp = cfg.experiment.path
    pts = np.asarray(sp.points)
    np.testing.assert_array_equal(pts[:31], q[:31])  # before the last quarter: the data
    np.testing.assert_array_equal(pts[-1], q[0])
    np.testing.assert_allclose(dict(sp.info)["closing_gap"]["theta"], 0.02, rtol=1e-12)
    assert np.max(np.abs(pts - q)) <= 0.02 + 1e-15


def test_T_closes_rows_that_stop_before_the_period(tmp_path):
    """Rows at t_k = k·Δ, k < K (a logged period): T repeats the first row at t = T."""
    t, q = _cosine_rows(50)
    _csv(tmp_path / "p.csv", ["t", "q1", "q2", "q3"], t[:-1], q[:-1])
    cfg = _load(tmp_path, {"kind": "joint_csv", "file": "p.csv", "T": 2.0})
    np.testing.assert_array_equal(np.asarray(cfg.experiment.path.points), q)
    assert cfg.experiment.path.T == 2.0


def test_cartesian_ik_recovers_the_circle(tmp_path):
    """DLS along the built-in circle's points: the joints of its analytic IK, and the spline of
    them its reference within the interpolation error."""
    circle = Circle()
    t = np.linspace(0.0, circle.T, 401)
    with jax.enable_x64(True):
        p = np.array(jax.jit(jax.vmap(circle.position))(jnp.asarray(t)))
        q_exact = np.asarray(jax.jit(jax.vmap(RTZ.inverse_kinematics))(jnp.asarray(p)))
    p[-1] = p[0]  # the trapezoid's end lands on the start up to rounding
    _csv(tmp_path / "c.csv", ["t", "x", "y", "z"], t, p)
    cfg = _load(tmp_path, {"kind": "cartesian_csv", "file": "c.csv"})
    np.testing.assert_allclose(
        np.asarray(cfg.experiment.path.points)[:-1], q_exact[:-1], atol=1e-10
    )
    info = dict(cfg.experiment.path.info)
    assert info["ik_max_residual_m"] < 1e-12 and 0.1 < info["ik_min_singular_value"] < 1
    got, exact = reference(cfg.experiment.path, RTZ, 1e-3), reference(circle, RTZ, 1e-3)
    # the spline's interpolation error: h = 25 ms, the trapezoid's jump in acceleration ≈ 0.1 m/s²
    np.testing.assert_allclose(got.q, exact.q, atol=1e-5)


def test_dls_from_q0_without_the_analytic_ik():
    """Started 0.2 rad off (as from a q0 key), the first row's iterations find the planar arm's
    elbow-down joints, and the warm start keeps them along a circle."""
    t = np.linspace(0.0, 10.0, 401)
    circle2 = Circle(center=(0.45, 0.2, 0.0), plane="xy")
    with jax.enable_x64(True):
        p2 = np.array(jax.jit(jax.vmap(circle2.position))(jnp.asarray(t)))[:, :2]
        q2 = np.asarray(jax.jit(jax.vmap(PLANAR2.inverse_kinematics))(jnp.asarray(p2)))
    p2[-1] = p2[0]
    q, res, _ = paths.cartesian_to_joints(
        PLANAR2, t, p2, list(range(2, 403)), q0=q2[0] + 0.2, ik_tol=1e-9, sigma_min=0.01, label="c"
    )
    np.testing.assert_allclose(q[:-1], q2[:-1], atol=1e-10)
    assert res < 1e-12


def _planar3(q):
    """A planar arm of three 0.3 m links: (x, y) of its tip (3 joints for 2 coordinates)."""
    a = jnp.cumsum(q)
    return 0.3 * jnp.stack([jnp.sum(jnp.cos(a)), jnp.sum(jnp.sin(a))])


class _Planar3:
    name, n_dof, joint_names, joint_units = "planar3", 3, ("q1", "q2", "q3"), ("rad",) * 3
    forward_kinematics, inverse_kinematics = staticmethod(_planar3), None
    velocity_limit = None


def test_redundant_ik_takes_the_solution_nearest_q0_and_closes():
    """More joints than coordinates: each row's joints have no null-space component of q − q0,
    so the first point solved again after one loop gives the first row's joints (plain
    warm-started DLS ends this loop 9.8 mrad away)."""
    q0 = np.array([0.3, 1.2, 1.2])  # the loop stays within 0.52-0.72 m of the base (reach 0.9)
    with jax.enable_x64(True):
        x0 = np.asarray(_planar3(jnp.asarray(q0)))
    s = np.linspace(0.0, 2 * np.pi, 65)
    p = x0[None, :] + 0.1 * np.stack([np.sin(s), 1 - np.cos(s)], axis=1)
    p[-1] = p[0]
    q, res, _ = paths.cartesian_to_joints(
        _Planar3, s, p, list(range(65)), q0=q0, ik_tol=1e-9, sigma_min=0.01, label="c"
    )
    assert res < 1e-12
    np.testing.assert_allclose(q[-1], q[0], atol=1e-10)  # the loop closes in joint space
    with jax.enable_x64(True):
        J = np.asarray(jax.vmap(jax.jacfwd(_planar3))(jnp.asarray(q)))
    V0 = np.linalg.svd(J, full_matrices=True)[2][:, 2:]  # (rows, 1, 3): the null directions
    assert np.max(np.abs(np.einsum("rkn,rn->rk", V0, q - q0))) < 1e-9


# --- bad input --------------------------------------------------------------------------------

GOOD_JOINT = (
    "t,q1,q2,q3\n0,1,0.3,0.1\n0.5,1.1,0.3,0.1\n1,1.2,0.32,0.1\n1.5,1.1,0.31,0.1\n2,1,0.3,0.1\n"
)

BAD_JOINT = [
    ("t,q1,q2\n0,1,0.3\n1,1.1,0.3\n2,1,0.3\n", {},
     "2 joint column(s) (q1,q2), but plant 'rtz' has 3 joints; give t,q1,q2,q3 (or t,theta,R,Z)"),
    ("q1,q2,q3\n1,0.3,0.1\n", {}, "missing column t"),
    ("t,q1,q2,q4\n0,1,0.3,0.1\n", {}, "missing column(s) q3 (unknown: q4)"),
    ("t,theta,R,z\n0,1,0.3,0.1\n", {}, "missing column(s) Z (unknown: z)"),
    (GOOD_JOINT.replace("1.5,", "0.4,"), {},
     "times must increase: line 5 has t = 0.4 s after t = 1 s on line 4"),
    (GOOD_JOINT.replace("1.2,0.32", "nan,0.32"), {}, "line 4, column q1 is nan: give finite numbers"),
    (GOOD_JOINT.replace("0.31", "inf"), {}, "line 5, column q2 is inf"),
    (GOOD_JOINT.replace("0.31", "abc"), {}, "line 5, column q2: 'abc' is not a number"),
    (GOOD_JOINT.replace("0.32,0.1", "0.32"), {}, "line 4 has 3 values, the header 4 columns"),
    ("t,q1,q2,q3\n0,1,0.3,0.1\n1,1.1,0.3,0.1\n2,1,0.3,0.1\n", {},
     "2 waypoint(s) per period; give at least 4"),
    ("t,q1,q2,q3\n0,1,0.3,0.1\n", {}, "1 waypoint(s); give at least 4"),
    ("# nothing\n", {}, "the file is empty"),
    (GOOD_JOINT.replace(",", ";"), {}, "the header 't;q1;q2;q3' is one column: separate the columns by commas"),
    ("\ufeff" + GOOD_JOINT, {"v_max": 0.001}, "joint theta reaches"),  # the BOM is not in 't'
    (GOOD_JOINT.replace("0,1,0.3,0.1", "0,1,,0.1", 1), {}, "line 2, column q2: '' is not a number"),
    (GOOD_JOINT, {"v_max": [1.0, 0.01, 1.0]},
     "[trajectory].v_max: joint R reaches |q̇| = 0.0"),
    (GOOD_JOINT, {"a_max": 0.1}, "[trajectory].a_max: joint theta reaches |q̈| = 1.2 rad/s² at t = 0 s, above its limit 0.1"),
    (GOOD_JOINT, {"v_max": [1.0, 1.0]}, "[trajectory].v_max has 2 entries; give 3"),
    (GOOD_JOINT, {"T": 1.0}, "[trajectory].T = 1 s is shorter than the rows' span 2 s"),
    (GOOD_JOINT, {"close": "loop"}, "[trajectory].close = 'loop'; allowed: ['exact', 'blend']"),
    (GOOD_JOINT, {"blend": 0.1}, '[trajectory].blend is only for close = "blend"'),
    (GOOD_JOINT, {"T": 3.0, "close": "blend"}, "leave out T or close"),
    (GOOD_JOINT, {"q0": [0, 0, 0]}, "unknown key(s) [trajectory].q0"),
    (GOOD_JOINT, {"sha256": "0" * 64}, "the file changed since the config was written"),
]  # fmt: skip


@pytest.mark.parametrize("text, keys, message", BAD_JOINT, ids=range(len(BAD_JOINT)))
def test_bad_joint_csv(tmp_path, text, keys, message):
    (tmp_path / "p.csv").write_text(text)
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, {"kind": "joint_csv", "file": "p.csv", **keys})
    assert message in str(err.value)


def test_bad_file_keys(tmp_path):
    with pytest.raises(ConfigError, match=r"\[trajectory\].file 'nope.csv': no such file \("):
        _load(tmp_path, {"kind": "joint_csv", "file": "nope.csv"})
    with pytest.raises(ConfigError, match=r"\[trajectory\].file is missing"):
        _load(tmp_path, {"kind": "joint_csv"})
    with pytest.raises(ConfigError, match=r"allowed: \['circle', 'square', 'joint_cosine', "):
        _load(tmp_path, {"kind": "csv"})


def _line(center, direction, n=40, T=2.0):
    """Rows out and back along a line: p(t) = center + direction·sin(2πt/T)."""
    t = np.linspace(0.0, T, n + 1)
    s = np.sin(2 * np.pi * t / T)
    s[-1] = 0.0
    return t, np.asarray(center)[None, :] + s[:, None] * np.asarray(direction)[None, :]


def test_bad_cartesian_csv(tmp_path):
    def bad(header, t, p, message, plant="rtz", **keys):
        _csv(tmp_path / "c.csv", header, t, p)
        with pytest.raises(ConfigError) as err:
            _load(tmp_path, {"kind": "cartesian_csv", "file": "c.csv", **keys}, plant=plant)
        assert message in str(err.value), str(err.value)

    t, p = _line([0.1, 0.3, 0.1], [0.0, 0.05, 0.0])
    quat = np.concatenate([p, np.ones((len(t), 1))], axis=1)
    bad(["t", "x", "y", "z", "qw"], t, quat, "column(s) qw: orientations need a robot with six "
        "or more joints, plant 'rtz' has 3; give positions (t,x,y,z)")  # fmt: skip
    bad(["t", "x", "y"], t, p[:, :2], "missing column(s) z; give t,x,y,z")
    bad(["t", "x", "y", "z"], t, p, "unknown column(s) z (the end effector of plant 'planar2' "
        "has 2 coordinates); give t,x,y", plant="planar2")  # fmt: skip
    # the arm's reach is 0.8 m: the line from (0.5, 0) out to x = 0.9 m leaves it at x = 0.8
    t2, p2 = _line([0.5, 0.0], [0.4, 0.0])
    bad(["t", "x", "y"], t2, p2, "(0.823607, 0) m at t = 0.3 s (line 8) is outside the workspace of plant "
        "'planar2': the inverse kinematics leaves a residual of", plant="planar2")  # fmt: skip
    # through R = 0.1 − 0.095 = 5 mm of the θ axis: σ_min(J) = R < sigma_min = 0.01
    t3, p3 = _line([0.1, 0.0, 0.1], [-0.095, 0.0, 0.0])
    bad(["t", "x", "y", "z"], t3, p3, "(0.00964963, 0, 0.1) m at t = 0.4 s (line 10) is near a "
        "singularity of plant 'rtz': the Jacobian's smallest singular value is 0.00964963")  # fmt: skip
    # a circle around the θ axis: θ gains 2π in one period
    s = np.linspace(0.0, 2 * np.pi, 41)
    p4 = np.stack([0.3 * np.cos(s), 0.3 * np.sin(s), 0.1 + 0 * s], axis=1)
    p4[-1] = p4[0]
    bad(["t", "x", "y", "z"], s, p4, "the joint path does not close: after one period joint theta "
        "is 6.28319 rad from where it started")  # fmt: skip


def test_cli_bad_csv_exits_2_and_writes_nothing(tmp_path, capsys):
    from smrlc_jax.cli import main

    (tmp_path / "p.csv").write_text(GOOD_JOINT.replace("1.5,", "0.4,"))
    raw = {k: dict(v) for k, v in BASE.items()}
    raw["trajectory"] = {"kind": "joint_csv", "file": "p.csv"}
    import tomli_w

    (tmp_path / "c.toml").write_bytes(tomli_w.dumps(raw).encode())
    out = tmp_path / "o.json"
    assert main(["simulate", "--config", str(tmp_path / "c.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("smrlc simulate: error: [trajectory].file 'p.csv': times must increase")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["c.toml", "p.csv"]


# --- the shipped examples ---------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    "name", ["rtz_taught_csv", "rtz_figure_eight_csv", "ur5_circle_csv", "ur5_circle_pose_csv"]
)
def test_shipped_example_runs_and_the_error_falls(tmp_path, name, capsys):
    """``smrlc simulate`` on the shipped configs (3 periods): the end-effector error falls period
    to period, and the record carries what reading the data found."""
    from smrlc_jax.cli import main

    if name.startswith("ur5"):
        pytest.importorskip("mujoco")  # the chain plant reads the URDF through MuJoCo

    out = tmp_path / "o.json"
    cfg = ROOT / "data" / "experiments" / f"{name}.toml"
    argv = ["simulate", "--config", str(cfg), "--periods", "3", "--out", str(out), "--no-figures"]
    assert main([*argv, "--quiet"]) == 0, capsys.readouterr().err
    assert f"path: {name.replace('_csv', '')}" in capsys.readouterr().out
    rec = json.loads(out.read_text())
    ee = rec["per_period"]["ee_max_error_mm"]
    assert ee[0] > ee[1] > ee[2] and ee[2] < 0.5 * ee[0], ee
    assert rec["trajectory"]["waypoints"] >= 10 and rec["config"]["trajectory"]["kind"] in (
        "joint_csv",
        "cartesian_csv",
    )
    if rec["config"]["trajectory"]["kind"] == "cartesian_csv":
        assert rec["trajectory"]["ik_max_residual_m"] < 1e-9
    if name.endswith("pose_csv"):
        assert rec["trajectory"]["ik_max_orientation_residual_rad"] < 1e-9
        assert rec["config"]["trajectory"]["orientation_weight"] == 0.1
    assert main(["show", str(out)]) == 0
    assert f"path: {name.replace('_csv', '')}.csv, " in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["arm6_joint_chain", "ur5_joint_mjx"])
def test_cartesian_rows_on_a_six_joint_arm_from_q0(tmp_path, name):
    """MuJoCo arms without analytic IK (as plant = "chain"): an 8 cm circle around the end
    effector at q0, solved from the q0 key. Six joints for three coordinates: the joints are the
    solutions nearest q0 (no null-space component of q − q0), so the loop closes (the UR5's
    wrist drifted 6.5 mrad around it without the null-space step)."""
    pytest.importorskip("mujoco")
    file = ROOT / "data" / "experiments" / f"{name}.toml"
    raw = tomllib.loads(file.read_text())
    raw["experiment"]["plant"] = "chain"
    raw["experiment"]["model"] = str((file.parent / raw["experiment"]["model"]).resolve())
    q0 = raw["trajectory"]["q0"]
    plant = config.from_dict(raw, base_dir=file.parent).experiment.plant
    with jax.enable_x64(True):
        x0 = np.asarray(plant.forward_kinematics(jnp.asarray(q0, jnp.float64)))
    t = np.linspace(0.0, 10.0, 201)
    s = 2 * np.pi * t / 10.0
    p = x0[None, :] + 0.08 * np.stack([np.sin(s), 1 - np.cos(s), 0 * s], axis=1)
    p[-1] = p[0]
    _csv(tmp_path / "c.csv", ["t", "x", "y", "z"], t, p)
    raw["trajectory"] = {"kind": "cartesian_csv", "file": str(tmp_path / "c.csv"), "q0": q0}
    path = config.from_dict(raw, base_dir=file.parent).experiment.path
    info = dict(path.info)
    assert info["ik_max_residual_m"] < 1e-12 and info["ik_min_singular_value"] > 0.1
    q = np.asarray(path.points)
    with jax.enable_x64(True):
        x = np.asarray(jax.vmap(plant.forward_kinematics)(jnp.asarray(q)))
        J = np.asarray(jax.vmap(jax.jacfwd(plant.forward_kinematics))(jnp.asarray(q)))
    np.testing.assert_allclose(x, p, atol=1e-12)
    V0 = np.linalg.svd(J, full_matrices=True)[2][:, 3:]  # (rows, 3, 6): the null spaces
    assert np.max(np.abs(np.einsum("rkn,rn->rk", V0, q - np.asarray(q0)))) < 1e-9

"""Cartesian paths with orientations (smrlc_jax/paths.py): quaternion rows, the 6-vector DLS IK,
the plants' site rotation (Plant.site_rotation) against MuJoCo's C engine, bad input."""

from __future__ import annotations

import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import config, paths
from smrlc_jax.plants import RTZ
from smrlc_jax.validate import ConfigError

ROOT = Path(__file__).resolve().parents[1]
HEADER = ["t", "x", "y", "z", "qw", "qx", "qy", "qz"]


# --- a small spatial arm in plain JAX (no MuJoCo, a cheap compile) ---------------------------


def _axis_rotation(axis: int, a):
    c, s = jnp.cos(a), jnp.sin(a)
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    i, j = (axis + 1) % 3, (axis + 2) % 3
    rows = [[one if r == c_ == axis else zero for c_ in range(3)] for r in range(3)]
    rows[i][i], rows[j][j], rows[j][i], rows[i][j] = c, c, s, -s
    return jnp.stack([jnp.stack(r) for r in rows])


_AXES6 = (2, 1, 1, 0, 1, 0)  # z, y, y, x, y, x: an anthropomorphic arm with a spherical wrist
_LINKS6 = ((0, 0, 0.1), (0.4, 0, 0), (0.35, 0, 0), (0, 0, 0), (0, 0, 0), (0.08, 0, 0))


def _arm_pose(q, axes=_AXES6, links=_LINKS6):
    """(R (3, 3), p (3,) m) of the tool of a serial arm: joint k turns about its frame's
    coordinate axis axes[k], then the link offset links[k] (m) in the turned frame."""
    R, p = jnp.eye(3, dtype=q.dtype), jnp.zeros(3, q.dtype)
    for k, (ax, off) in enumerate(zip(axes, links, strict=True)):
        R = R @ _axis_rotation(ax, q[k])
        p = p + R @ jnp.asarray(off, q.dtype)
    return R, p


def _fk6(q):
    return _arm_pose(q)[1]


def _rot6(q):
    return _arm_pose(q)[0]


_AXES7, _LINKS7 = (2, 1, 2, 1, 2, 1, 0), ((0, 0, 0.1), (0, 0, 0), (0.4, 0, 0), (0, 0, 0),
                                           (0.35, 0, 0), (0, 0, 0), (0.08, 0, 0))  # fmt: skip


def _fk7(q):
    return _arm_pose(q, _AXES7, _LINKS7)[1]


def _rot7(q):
    return _arm_pose(q, _AXES7, _LINKS7)[0]


class _Arm6:
    name, n_dof = "arm6", 6
    joint_names, joint_units = tuple(f"q{i + 1}" for i in range(6)), ("rad",) * 6
    forward_kinematics, site_rotation = staticmethod(_fk6), staticmethod(_rot6)
    inverse_kinematics = velocity_limit = None


class _Arm7(_Arm6):
    name, n_dof = "arm7", 7
    joint_names, joint_units = tuple(f"q{i + 1}" for i in range(7)), ("rad",) * 7
    forward_kinematics, site_rotation = staticmethod(_fk7), staticmethod(_rot7)


class _Arm6NoRotation(_Arm6):
    name, site_rotation = "arm6-positions", None


Q_START = np.array([0.2, -0.6, 1.2, 0.3, 0.7, -0.2])


def _joint_loop(q_mid, rows=101, amp=0.25, seed=0):
    """A closed joint path q(t) = q_mid + amp·a ⊙ sin(2πt/T) + amp·b ⊙ (1 − cos(2πt/T)), T = 2 s,
    a, b ~ U(−1, 1) per joint from ``jax.random.key(seed)``: (t (rows,), q (rows, n))."""
    k1, k2 = jax.random.split(jax.random.key(seed))
    n = q_mid.shape[0]
    with jax.enable_x64(True):
        a = np.asarray(jax.random.uniform(k1, (n,), jnp.float64, -1.0, 1.0))
        b = np.asarray(jax.random.uniform(k2, (n,), jnp.float64, -1.0, 1.0))
    t = np.linspace(0.0, 2.0, rows)
    s = 2 * np.pi * t / 2.0
    q = q_mid + amp * (np.sin(s)[:, None] * a + (1 - np.cos(s))[:, None] * b)
    q[-1] = q[0]
    return t, q


def _poses(fk, rot, q):
    """(p (rows, 3) m, R (rows, 3, 3)) of the joints q (rows, n), float64."""
    with jax.enable_x64(True):
        qa = jnp.asarray(q, jnp.float64)
        return tuple(np.asarray(x) for x in jax.jit(jax.vmap(lambda x: (fk(x), rot(x))))(qa))


def _quaternions(R):
    """Unit quaternions (w, x, y, z) (rows, 4) of rotation matrices (rows, 3, 3), w ≥ 0 (Shepperd's
    method through the largest of w, x, y, z)."""
    out = []
    for M in R:
        tr = np.trace(M)
        c = [1 + tr, 1 + 2 * M[0, 0] - tr, 1 + 2 * M[1, 1] - tr, 1 + 2 * M[2, 2] - tr]
        k = int(np.argmax(c))
        r = 2 * np.sqrt(c[k])
        if k == 0:
            v = [r / 4, (M[2, 1] - M[1, 2]) / r, (M[0, 2] - M[2, 0]) / r, (M[1, 0] - M[0, 1]) / r]
        elif k == 1:
            v = [(M[2, 1] - M[1, 2]) / r, r / 4, (M[0, 1] + M[1, 0]) / r, (M[0, 2] + M[2, 0]) / r]
        elif k == 2:
            v = [(M[0, 2] - M[2, 0]) / r, (M[0, 1] + M[1, 0]) / r, r / 4, (M[1, 2] + M[2, 1]) / r]
        else:
            v = [(M[1, 0] - M[0, 1]) / r, (M[0, 2] + M[2, 0]) / r, (M[1, 2] + M[2, 1]) / r, r / 4]
        v = np.asarray(v)
        out.append(v if v[0] >= 0 else -v)
    return np.asarray(out)


def _csv(file: Path, header, t, cols) -> Path:
    rows = [",".join(header)] + [
        ",".join(repr(float(x)) for x in (ti, *ci)) for ti, ci in zip(t, cols, strict=True)
    ]
    file.write_text("\n".join(rows) + "\n")
    return file


# --- rotations --------------------------------------------------------------------------------


def test_quaternions_rotation_vectors_and_their_inverses():
    """Random unit quaternions: orthonormal matrices of determinant 1, the same for q and −q and
    for any scale of q (normalised when read); log ∘ exp is the identity for angles below π."""
    k1, k2 = jax.random.split(jax.random.key(3))
    with jax.enable_x64(True):
        quat = np.asarray(jax.random.normal(k1, (64, 4), jnp.float64))
        w = np.asarray(jax.random.normal(k2, (64, 3), jnp.float64))
    lines = list(range(64))
    R = paths.quaternion_matrices(quat, lines, "q")
    np.testing.assert_allclose(np.einsum("rji,rjk->rik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    np.testing.assert_allclose(paths.quaternion_matrices(-3.0 * quat, lines, "q"), R, atol=1e-15)
    unit = quat / np.linalg.norm(quat, axis=1)[:, None]
    np.testing.assert_allclose(_quaternions(R), unit * np.sign(unit[:, :1]), atol=1e-13)
    w = w / np.linalg.norm(w, axis=1)[:, None] * np.linspace(0.0, 3.0, 64)[:, None]  # |w| < π
    back = paths.rotation_vector(np.stack([paths.rotation_exp(x) for x in w]))
    np.testing.assert_allclose(back, w, atol=1e-12)


def test_close_rotations_exact_blend_and_T():
    """A last orientation 0.05 rad off the first: refused with close = "exact", blended into the
    first over the window (rows before it unchanged, the blend a rotation about the gap's axis)
    with close = "blend"; with a longer T the first orientation is repeated at T."""
    t = np.linspace(0.0, 2.0, 21)
    g = np.array([0.03, -0.04, 0.0])  # |g| = 0.05 rad
    R = np.stack([paths.rotation_exp([0.0, 0.0, 0.3 * np.sin(np.pi * x)]) for x in t])
    R[-1] = paths.rotation_exp(-g) @ R[0]  # so that log(R_0 R_lastᵀ) = g
    kw = dict(blend=0.25, tol=1e-6, label="c")
    with pytest.raises(ConfigError, match=r"differ by 0.05 rad; close_tol = 1e-06"):
        paths.close_rotations(t, R, T=None, close="exact", **kw)
    Rb, angle = paths.close_rotations(t, R, T=None, close="blend", **kw)
    assert abs(angle - 0.05) < 1e-14 and np.array_equal(Rb[-1], Rb[0])
    np.testing.assert_array_equal(Rb[:16], R[:16])  # the window is t > 1.5 s
    s = paths.smoothstep((t[16:-1] - 1.5) / 0.5)
    turn = paths.rotation_vector(np.einsum("rij,rkj->rik", Rb[16:-1], R[16:-1]))
    np.testing.assert_allclose(turn, s[:, None] * g, atol=1e-15)
    RT, gap = paths.close_rotations(t, R, T=3.0, close="exact", **kw)
    assert gap is None and RT.shape == (22, 3, 3) and np.array_equal(RT[-1], R[0])


# --- the IK on poses from known joints ----------------------------------------------------------


def test_pose_ik_recovers_known_joints(tmp_path):
    """Poses from a closed joint loop of a 6-joint arm: the IK, started 0.05 rad off, gives back
    the joints (six joints, six coordinates: locally one solution) and the poses to rounding;
    rows out of reach are refused; the same rows as a file (one compiled program for all)."""
    t, q = _joint_loop(Q_START)
    p, R = _poses(_fk6, _rot6, q)
    q_ik, res, res_rad, sig = paths.pose_to_joints(
        _Arm6, t, p, R, list(range(2, 2 + len(t))), q0=Q_START + 0.05, ik_tol=1e-9,
        ik_tol_rad=1e-9, sigma_min=0.01, weight=0.1, label="c",
    )  # fmt: skip
    np.testing.assert_allclose(q_ik, q, atol=1e-10)
    assert res < 1e-12 and res_rad < 1e-12 and 0.01 < sig < 1, (res, res_rad, sig)
    p2, R2 = _poses(_fk6, _rot6, q_ik)
    np.testing.assert_allclose(p2, p, atol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    # the same rows, from row 40 on 2 m higher: out of the arm's 0.93 m reach (the same program)
    far = p.copy()
    far[40:-1] += np.array([0.0, 0.0, 2.0])
    with pytest.raises(ConfigError, match=r"the pose at \(.*\) m, t = 0.8 s \(line 42\) is "
                       r"outside the workspace of plant 'arm6': the inverse kinematics leaves a "
                       r"residual of .* m and .* rad \(ik_tol = 1e-09 m, ik_tol_rad = 1e-09 rad"):  # fmt: skip
        paths.pose_to_joints(
            _Arm6, t, far, R, list(range(2, 2 + len(t))), q0=Q_START + 0.05, ik_tol=1e-9,
            ik_tol_rad=1e-9, sigma_min=0.01, weight=0.1, label="c",
        )  # fmt: skip
    # the wrist 2 mrad from straight (axes 4 and 6 nearly aligned): refused as near a singularity
    q_s = q.copy()
    q_s[:, 4] = 0.002
    p_s, R_s = _poses(_fk6, _rot6, q_s)
    with pytest.raises(ConfigError, match=r"t = 0 s \(line 2\) is near a singularity of plant "
                       r"'arm6': the 6 × 6 Jacobian's smallest singular value is 0.000125"):  # fmt: skip
        paths.pose_to_joints(
            _Arm6, t, p_s, R_s, list(range(2, 2 + len(t))), q0=q_s[0] + 0.01, ik_tol=1e-6,
            ik_tol_rad=1e-5, sigma_min=0.01, weight=0.1, label="c",
        )  # fmt: skip
    _check_pose_file(tmp_path, t, q, p, R)


@pytest.mark.slow
def test_pose_ik_seven_joints_takes_the_nearest_solution_and_closes():
    """Seven joints for six coordinates: every pose reached, and the null-space step keeps the
    joints free of drift, so the loop's joints close."""
    q_mid = np.array([0.1, 0.5, 0.2, -1.0, 0.3, 0.6, 0.1])
    t, q = _joint_loop(q_mid, amp=0.2, seed=1)
    p, R = _poses(_fk7, _rot7, q)
    q_ik, res, res_rad, _ = paths.pose_to_joints(
        _Arm7, t, p, R, list(range(len(t))), q0=q_mid, ik_tol=1e-9, ik_tol_rad=1e-9,
        sigma_min=0.0, weight=0.1, label="c",
    )  # fmt: skip
    assert res < 1e-12 and res_rad < 1e-12, (res, res_rad)
    np.testing.assert_allclose(q_ik[-1], q_ik[0], atol=1e-10)
    p2, R2 = _poses(_fk7, _rot7, q_ik)
    np.testing.assert_allclose(p2, p, atol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)


def _check_pose_file(tmp_path, t, q, p, R):
    """A pose file read as [trajectory] (quaternions of either sign, one row scaled): the spline's
    joints are the known ones; the record has both residuals and the resolved table the keys."""
    quat = _quaternions(R)
    quat[1::2] *= -1.0  # the sign of a quaternion names no other orientation
    quat[3] *= 2.5  # normalised when read
    _csv(tmp_path / "c.csv", HEADER, t, np.concatenate([p, quat], axis=1))
    table = {"file": "c.csv", "q0": (Q_START + 0.05).tolist(), "ik_tol_rad": 1e-9}
    path, resolved = paths.from_table("cartesian_csv", table, _Arm6, tmp_path)
    np.testing.assert_allclose(np.asarray(path.points), q, atol=1e-10)
    info = dict(path.info)
    assert info["ik_max_residual_m"] < 1e-12 and info["ik_max_orientation_residual_rad"] < 1e-12
    assert info["closing_gap"]["orientation_rad"] < 1e-15
    assert resolved["orientation_weight"] == paths.ORIENTATION_WEIGHT
    assert resolved["ik_tol_rad"] == 1e-9
    assert " rad, smallest singular value " in paths.summary(info)


@pytest.mark.slow
def test_position_only_rows_unchanged(tmp_path):
    """t,x,y,z on the same 6-joint arm: the position IK as before (the joints of
    ``cartesian_to_joints``, bit for bit), no orientation in the record or the resolved table."""
    t, q = _joint_loop(Q_START)
    p, _ = _poses(_fk6, _rot6, q)
    _csv(tmp_path / "c.csv", HEADER[:4], t, p)
    path, resolved = paths.from_table(
        "cartesian_csv", {"file": "c.csv", "q0": Q_START.tolist()}, _Arm6, tmp_path
    )
    q_pos, _, _ = paths.cartesian_to_joints(
        _Arm6, t, p, list(range(len(t))), q0=Q_START.tolist(), ik_tol=1e-6, sigma_min=0.01,
        label="c",
    )  # fmt: skip
    assert np.array_equal(np.asarray(path.points)[:-1], q_pos[:-1])
    assert "ik_max_orientation_residual_rad" not in dict(path.info)
    assert not {"orientation_weight", "ik_tol_rad"} & set(resolved)


# --- bad input --------------------------------------------------------------------------------


def test_bad_pose_csv(tmp_path):
    t, q = _joint_loop(Q_START, rows=21)
    p, R = _poses(_fk6, _rot6, q)
    good = np.concatenate([p, _quaternions(R)], axis=1)

    def bad(header, cols, message, plant=_Arm6, **keys):
        _csv(tmp_path / "c.csv", header, t, cols)
        table = {"file": "c.csv", "q0": Q_START.tolist(), **keys}
        with pytest.raises(ConfigError) as err:
            paths.from_table("cartesian_csv", table, plant, tmp_path)
        assert message in str(err.value), str(err.value)

    zero = good.copy()
    zero[5, 3:] = 0.0
    bad(HEADER, zero, "line 7: the quaternion (qw, qx, qy, qz) = (0, 0, 0, 0) has norm 0: give a "
        "unit quaternion")  # fmt: skip
    bad(HEADER[:7], good[:, :6], "missing column(s) qz of the quaternion; give "
        "t,x,y,z,qw,qx,qy,qz (or positions alone, t,x,y,z)")  # fmt: skip
    bad([*HEADER[:4], "roll", "pitch", "yaw"], good[:, :6], "column(s) roll,pitch,yaw: "
        "orientations are read as a unit quaternion; give t,x,y,z,qw,qx,qy,qz")  # fmt: skip
    bad(HEADER, good, "plant 'arm6-positions' has no orientation kinematics (site_rotation",
        plant=_Arm6NoRotation)  # fmt: skip
    bad(HEADER[:4], good[:, :3], "[trajectory].orientation_weight is only for rows with "
        "orientations", orientation_weight=0.2)  # fmt: skip
    turned = good.copy()
    turned[-1, 3:] = _quaternions(_poses(_fk6, _rot6, (q[-1] + [0, 0, 0, 0, 0, 0.01])[None])[1])
    bad(HEADER, turned, "the last row's orientation does not repeat the first (they differ by 0.01 "
        "rad; close_tol = 1e-06)")  # fmt: skip


def test_orientation_on_a_three_joint_robot(tmp_path):
    """The R-θ-Z robot (3 joints) cannot hold an orientation: the error says so and what to give."""
    t = np.linspace(0.0, 2.0, 21)
    p = np.stack([0.3 + 0.02 * np.sin(np.pi * t), 0.1 + 0 * t, 0.1 + 0 * t], axis=1)
    p[-1] = p[0]
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    _csv(tmp_path / "c.csv", HEADER, t, np.concatenate([p, quat], axis=1))
    with pytest.raises(ConfigError, match=r"column\(s\) qw,qx,qy,qz: orientations need a robot "
                       r"with six or more joints, plant 'rtz' has 3; give positions \(t,x,y,z\)"):  # fmt: skip
        paths.from_table("cartesian_csv", {"file": "c.csv"}, RTZ, tmp_path)


# --- the plants' site rotation against MuJoCo's C engine --------------------------------------


def _ur5(kind: str):
    pytest.importorskip("mujoco")
    if kind == "chain":
        from smrlc_jax.plants.chain import describe, make_chain_plant

        plant = make_chain_plant(ROOT / "data" / "models" / "ur5.urdf", actuators="motors")
        return plant, describe(plant).info
    from smrlc_jax.plants.mjx import describe, make_mjx_plant

    plant = make_mjx_plant(ROOT / "data" / "models" / "ur5.urdf", actuators="motors")
    return plant, describe(plant)


def _check_site_frame(plant, info, n_states=8):
    import mujoco

    m = info.mj_model
    d = mujoco.MjData(m)
    with jax.enable_x64(True):
        q = jax.random.uniform(jax.random.key(7), (n_states, m.nq), jnp.float64, -np.pi, np.pi)
        R = np.asarray(jax.jit(jax.vmap(plant.site_rotation))(q))
        x = np.asarray(jax.jit(jax.vmap(plant.forward_kinematics))(q))
    for k, qk in enumerate(np.asarray(q)):
        d.qpos[:] = qk
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(R[k], d.site_xmat[info.site].reshape(3, 3), rtol=0, atol=1e-12)
        np.testing.assert_allclose(x[k], d.site_xpos[info.site], rtol=0, atol=1e-12)


@pytest.mark.slow
def test_chain_site_rotation_matches_mujoco():
    """The UR5's chain plant: the site frame (and position) at random states equal site_xmat
    (site_xpos) after mj_forward to 1e-12 in float64 (3-7 s on 2 busy cores, the URDF included)."""
    _check_site_frame(*_ur5("chain"))


@pytest.mark.slow
def test_mjx_site_rotation_matches_mujoco():
    """The same through the MJX plant (site_xmat of mjx.kinematics; 17 s on 2 busy cores)."""
    _check_site_frame(*_ur5("mjx"))


@pytest.mark.slow
def test_ur5_pose_ik_recovers_known_joints(tmp_path):
    """The UR5 as plant = "chain" (ur5_circle_pose_csv.toml), poses of a joint loop around its q0:
    the file's IK gives back the joints and the poses."""
    file = ROOT / "data" / "experiments" / "ur5_circle_pose_csv.toml"
    raw = tomllib.loads(file.read_text())
    raw["experiment"]["model"] = str((file.parent / raw["experiment"]["model"]).resolve())
    q0 = np.asarray(raw["trajectory"]["q0"])
    plant, _ = _ur5("chain")
    t, q = _joint_loop(q0, rows=201, amp=0.2, seed=2)
    t = 5.0 * t  # T = 10 s
    p, R = _poses(plant.forward_kinematics, plant.site_rotation, q)
    _csv(tmp_path / "c.csv", HEADER, t, np.concatenate([p, _quaternions(R)], axis=1))
    raw["trajectory"].update(file=str(tmp_path / "c.csv"), q0=(q0 + 0.05).tolist())
    raw["trajectory"].pop("v_max")
    path = config.from_dict(raw, base_dir=file.parent).experiment.path
    info = dict(path.info)
    assert info["ik_max_residual_m"] < 1e-12 and info["ik_max_orientation_residual_rad"] < 1e-12
    np.testing.assert_allclose(np.asarray(path.points), q, atol=1e-9)

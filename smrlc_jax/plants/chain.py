"""Serial arms from a MuJoCo model, in closed form: the fast path for the user's own robot.

    M(q) q̈ + C(q, q̇) q̇ + G(q) + f(q̇) = gear ⊙ u        (Eq. 1)

``make_chain_plant(model)`` reads the same MJCF (or URDF, or compiled ``mujoco.MjModel``) as
``plants/mjx.py``, with the same checks and the same parameters (``MJXParams``), and returns a
``Plant`` whose functions are written out over the links when traced instead of running MJX:

- M(q) (n, n) by the composite-rigid-body algorithm (CRBA), joint armature on the diagonal;
- C(q, q̇) q̇ + G(q) (n,) by the recursive Newton-Euler algorithm (RNEA) with q̈ = 0, G(q) by the
  RNEA with q̇ = 0 (gravity enters as an upward acceleration of the base);
- f(q̇) = b ⊙ q̇ + F_c ⊙ tanh(q̇/v_s) (the project's friction: b is the model's joint damping, F_c
  and v_s the custom numerics ``smrlc_coulomb`` and ``smrlc_v_s``);
- q̈ = M⁻¹(τ − C q̇ − G − f) with τ = gear ⊙ gain ⊙ u through the model's control, force and
  joint-force ranges where it sets them (what MJX's actuation does), by the unrolled Cholesky
  (``base.solve_spd``); the kinematics is evaluated once for M and the bias.

Every quantity is a Python list of scalars: the model's constants (body poses, joint axes,
centres of mass, inertia axes) are Python numbers folded at trace time, so multiplications by
their zeros and ones are not emitted, and the traced values (q, q̇, the parameters) are scalars
under ``jax.vmap`` or, in the per-joint form (``smrlc_jax.joints``), one (block,) array of
rollouts each. The same code therefore runs under XLA and in the fused Pallas kernel
(``Plant.per_joint``), in float32 and float64. Its programs compile with XLA's defaults, as the
analytic plants' do (XLA's CPU fusion emitters off, which MJX plants need, gave the same or lower
steps/s here: benchmarks/RESULTS.md, "Chain plant").

Frames: the spatial vectors are those of R. Featherstone, *Rigid Body Dynamics Algorithms*
(Springer 2008), ch. 2-3 (motion (ω, v) with v the velocity of the point at the frame's origin,
force (n, f) with n the moment about that origin), each expressed in its link's body frame as
MuJoCo compiled it (``body_pos``, ``body_quat``; hinge axis and anchor ``jnt_axis``, ``jnt_pos``
in the child body; angles and offsets from ``qpos0``). Bodies without a joint are welded to
their parent: their inertia is added to the link they hang on (or dropped when they hang on the
world).

Supported: a serial chain of hinge and slide joints (each joint's parent joint is the previous
one, at most one joint per body), the models ``plants/mjx.py`` accepts without constraints.
Refused with ``MJCFError`` naming the joint or body: trees of joints, two joints in a body,
ball and free joints (by the MJX loader), contacts, limits and other constraints
(``allow_constraints`` is the MJX plant's).

Tests: tests/test_chain.py (against MJX and MuJoCo's C engine to 1e-12 in float64, against the
closed-form R-θ-Z and two-link plants); speed: benchmarks/bench_chain.py, benchmarks/RESULTS.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Mapping
from dataclasses import dataclass

import jax.numpy as jnp
import mujoco
import numpy as np

from smrlc_jax import joints as J
from smrlc_jax.joints import solve_spd
from smrlc_jax.plants import mjx as pmjx
from smrlc_jax.plants.base import Plant, christoffel_coriolis, viscous_coulomb
from smrlc_jax.plants.mjx import MJCFError, MJXParams

__all__ = ["MJCFError", "MJXParams", "describe", "make_chain_plant", "plant_from_config"]

_SNAP = 1e-14
"""Constants of the model within this of 0 or ±1 are taken as exactly 0 or ±1 (the rotation
matrices of quaternions such as (1, 1, 0, 0)/√2 have entries of 1e-16 instead of 0): a change
below the float64 rounding of the entries, and one multiplication fewer each."""


# --- scalar arithmetic with the model's constants folded -------------------------------------


def _const(x) -> float:
    """A model constant as a Python float (so it stays weakly typed), snapped to 0 / ±1."""
    x = float(x)
    for v in (0.0, 1.0, -1.0):
        if abs(x - v) < _SNAP:
            return v
    return x


def _is_num(x) -> bool:
    return isinstance(x, int | float)


def _mul(a, b):
    """a·b, with a Python 0 giving 0 and a Python ±1 the other factor (no operation emitted)."""
    if _is_num(a) and _is_num(b):
        return a * b
    if _is_num(b):
        a, b = b, a
    if _is_num(a):
        if a == 0:
            return 0.0
        if a == 1:
            return b
        if a == -1:
            return -b
    return a * b


def _add(a, b):
    if _is_num(a) and a == 0:
        return b
    if _is_num(b) and b == 0:
        return a
    return a + b


def _sub(a, b):
    if _is_num(b) and b == 0:
        return a
    if _is_num(a) and a == 0:
        return -b
    return a - b


def _sum(xs):
    out = 0.0
    for x in xs:
        out = _add(out, x)
    return out


def _dot(a, b):
    return _sum(_mul(x, y) for x, y in zip(a, b, strict=True))


def _vadd(a, b):
    return [_add(x, y) for x, y in zip(a, b, strict=True)]


def _vsub(a, b):
    return [_sub(x, y) for x, y in zip(a, b, strict=True)]


def _scale(s, a):
    return [_mul(s, x) for x in a]


def _cross(a, b):
    return [
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    ]


def _mv(E, x):
    """E x for a 3 × 3 E (nested lists)."""
    return [_dot(row, x) for row in E]


def _mtv(E, x):
    """Eᵀ x."""
    return [_sum(_mul(E[k][j], x[k]) for k in range(3)) for j in range(3)]


def _mm(A, B):
    return [[_sum(_mul(A[i][k], B[k][j]) for k in range(3)) for j in range(3)] for i in range(3)]


def _is_zero(v) -> bool:
    return all(_is_num(x) and x == 0 for x in v)


# --- the chain as read from the model ---------------------------------------------------------


@dataclass(frozen=True)
class Link:
    """One moving link: a jointed body, with the bodies welded to it lumped in. Constants (Python
    floats) in the link's body frame; ``parent``: the previous link's body frame (or the world).

    R0 (3 × 3) and t0 (3,) m: the body frame before the joint moves it, in the parent frame;
    axis (3,) unit and anchor (3,) m: the joint's axis and, for a hinge, its point; q0 (rad or
    m): the joint coordinate at which the body is at (R0, t0) (MuJoCo's qpos0);
    bodies: (index into ``MJXParams.body_mass``, centre of mass c (3,) m, inertia axes Q (3 × 3))
    per lumped body, c and Q in the link frame."""

    joint: int
    hinge: bool
    R0: tuple
    t0: tuple
    axis: tuple
    anchor: tuple
    q0: float
    bodies: tuple


@dataclass(frozen=True, eq=False)
class ChainModel:
    """What a chain plant was built from: the MJX loader's ``MJXModel`` and the links.

    site: (link index, position (3,) m in that link's frame) of the end-effector site, or None
    (site on the world: a constant position, or no site); gain (n,): the actuators' fixed gains;
    ctrl_range, force_range, qfrc_range: (lo, hi) per joint (±inf where the model sets none);
    site_axes: the site frame's axes (3 × 3, columns) in the frame of its link (of the world
    when ``site_world`` is set), or None without a site."""

    info: pmjx.MJXModel
    links: tuple[Link, ...]
    site: tuple | None
    site_world: tuple | None
    gravity_direction: tuple
    gain: tuple
    ctrl_range: tuple
    force_range: tuple
    qfrc_range: tuple
    site_axes: tuple | None = None


_DESCRIPTIONS: dict[Plant, ChainModel] = {}


def describe(plant: Plant) -> ChainModel:
    """The ``ChainModel`` behind a plant built by ``make_chain_plant``."""
    try:
        return _DESCRIPTIONS[plant]
    except KeyError:
        raise ValueError(f"plant {plant.name!r} was not built by make_chain_plant") from None


def make_chain_plant(
    model: str | os.PathLike | mujoco.MjModel,
    *,
    kinematics: str | None = None,
    end_effector: str = pmjx.END_EFFECTOR,
    actuators: str = "model",
    name: str | None = None,
) -> Plant:
    """A closed-form ``Plant`` of a serial arm: ``model`` an MJCF (or URDF) path, an MJCF string
    (starting with '<'), or a compiled ``mujoco.MjModel``.

    kinematics, end_effector, actuators: as for ``plants.mjx.make_mjx_plant`` (borrowed analytic
    FK/IK or the site's position; 'motors' for one plain motor per joint, which a URDF needs). Parameters: ``MJXParams`` with the model's defaults (the MJX plant's, so
    mismatch and sweeps that act on them work on both). Raises ``MJCFError`` naming the problem;
    the same model and options give the same plant object.
    """
    if isinstance(model, mujoco.MjModel):
        if actuators != "model":
            raise MJCFError("actuators = 'motors' needs the model's file, not a compiled MjModel")
        info = _inspect_compiled(model, kinematics, end_effector)
    else:
        mjx_plant = pmjx.make_mjx_plant(
            model, kinematics=kinematics, end_effector=end_effector, actuators=actuators
        )
        info = pmjx.describe(mjx_plant)
    return _from_info(info, name)


def from_mjx(plant: Plant, name: str | None = None) -> Plant:
    """The chain plant of the model behind an MJX plant (``make_mjx_plant``), same options."""
    return _from_info(pmjx.describe(plant), name)


def plant_from_config(table: Mapping, *, base_dir: str | os.PathLike) -> Plant:
    """The plant of a config's [experiment] table with plant = 'chain': the keys of
    ``plants.mjx.plant_from_config`` (``model``, ``kinematics``, ``actuators``) but no
    constraints."""
    if "model" not in table:
        raise MJCFError(
            "[experiment].model is missing: plant = 'chain' needs the robot's MJCF (or URDF) "
            "file, e.g. model = '../models/arm6.xml' (relative to the config file)"
        )
    if table.get("allow_constraints", False) is True:
        raise MJCFError(
            "[experiment].allow_constraints = true is only for plant = 'mjx': the chain plant has "
            "no constraint solver (contacts, limits); use plant = 'mjx' to simulate them"
        )
    mjx_plant = pmjx.plant_from_config(table, base_dir=base_dir)
    try:
        return from_mjx(mjx_plant)
    except MJCFError as err:
        raise MJCFError(f"[experiment].model: {err}") from None


def _inspect_compiled(m: mujoco.MjModel, kinematics, end_effector) -> pmjx.MJXModel:
    """The MJX loader's checks on a compiled model (fingerprint: the SHA-256 of its MJB)."""
    buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    info = pmjx._inspect(
        m,
        label="MjModel",
        where=None,
        text="",
        kinematics=kinematics,
        end_effector=end_effector,
        allow_constraints=False,
    )
    return dataclasses.replace(info, sha256=hashlib.sha256(buf.tobytes()).hexdigest())


_BUILT: dict[tuple, Plant] = {}


def _from_info(info: pmjx.MJXModel, name: str | None) -> Plant:
    key = (info.sha256, info.source, info.kinematics, info.site, name)
    if key not in _BUILT:
        chain = _read_chain(info)
        model_name = bytes(info.mj_model.names).split(b"\0")[0].decode() or "model"
        plant = _plant(chain, name or f"chain:{model_name}")
        _DESCRIPTIONS[plant] = chain
        _BUILT[key] = plant
    return _BUILT[key]


def _quat_mat(quat) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, np.float64))
    return out.reshape(3, 3)


def _c3(v) -> tuple:
    return tuple(_const(x) for x in v)


def _c33(A) -> tuple:
    return tuple(tuple(_const(x) for x in row) for row in A)


def _read_chain(info: pmjx.MJXModel) -> ChainModel:
    """The links of the model's chain, or ``MJCFError`` naming what makes it no chain."""
    m = info.mj_model
    label = info.source
    obj = mujoco.mjtObj
    bname = lambda b: mujoco.mj_id2name(m, obj.mjOBJ_BODY, b) or f"body{b}"
    jname = info.joint_names

    def fail(msg):
        raise MJCFError(f"{label}: {msg}")

    if info.has_constraints:
        fail(
            "the model has constraints (contacts, limits, equality or friction loss): the chain "
            "plant has no constraint solver; use plant = 'mjx' with allow_constraints"
        )
    for b in range(1, m.nbody):
        if m.body_jntnum[b] > 1:
            js = [jname[m.body_jntadr[b] + k] for k in range(m.body_jntnum[b])]
            fail(
                f"body {bname(b)!r} has {m.body_jntnum[b]} joints {js}: the chain plant needs at "
                "most one joint per body (use plant = 'mjx', or one body per joint)"
            )
    for j in range(m.njnt):
        if int(m.dof_parentid[j]) != j - 1:
            parent = "the world" if m.dof_parentid[j] < 0 else f"joint {jname[m.dof_parentid[j]]!r}"
            prev = jname[j - 1]
            fail(
                f"joint {jname[j]!r} hangs on {parent}, not on the previous joint {prev!r}: the "
                "joints form a tree, and the chain plant needs a serial chain (use plant = 'mjx')"
            )

    # Each body's pose in the frame of the link it is welded to (or of the world): (R, t, link).
    pose: dict[int, tuple[np.ndarray, np.ndarray, int]] = {0: (np.eye(3), np.zeros(3), -1)}
    link_body: list[int] = []
    link_of_body = {0: -1}
    for b in range(1, m.nbody):
        Rp, tp, lp = pose[int(m.body_parentid[b])]
        R = Rp @ _quat_mat(m.body_quat[b])
        t = tp + Rp @ m.body_pos[b]
        if m.body_jntnum[b]:
            link_body.append(b)
            link_of_body[b] = len(link_body) - 1
            pose[b] = (np.eye(3), np.zeros(3), len(link_body) - 1)
            pose[-b] = (R, t, lp)  # the body frame before its joint, in the parent link's frame
        else:
            link_of_body[b] = lp
            pose[b] = (R, t, lp)
    lumped: list[list] = [[] for _ in link_body]
    for b in range(1, m.nbody):
        R, t, lk = pose[b]
        if lk < 0:
            continue  # welded to the world: no joint moves it
        Q = R @ _quat_mat(m.body_iquat[b])
        c = t + R @ m.body_ipos[b]
        lumped[lk].append((b - 1, _c3(c), _c33(Q)))
    links = []
    for k, b in enumerate(link_body):
        j = int(m.body_jntadr[b])
        R0, t0, lp = pose[-b]
        if lp != k - 1:  # the dof check above makes this hold; kept as the invariant it is
            fail(f"joint {jname[j]!r} is not on the chain")
        hinge = m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        links.append(
            Link(
                joint=j,
                hinge=bool(hinge),
                R0=_c33(R0),
                t0=_c3(t0),
                axis=_c3(m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j])),
                anchor=_c3(m.jnt_pos[j]) if hinge else (0.0, 0.0, 0.0),
                q0=float(m.qpos0[m.jnt_qposadr[j]]),
                bodies=tuple(lumped[k]),
            )
        )
    site = site_world = site_axes = None
    if info.site >= 0:
        sb = int(m.site_bodyid[info.site])
        R, t, lk = pose[sb]
        x = t + R @ m.site_pos[info.site]
        site_axes = _c33(R @ _quat_mat(m.site_quat[info.site]))
        if lk < 0:
            site_world = _c3(x)
        else:
            site = (lk, _c3(x))
    n = m.njnt
    a_of = info.actuator_of_joint
    inf = float("inf")

    def ranges(limited, rng):
        return tuple(
            (float(rng[i, 0]), float(rng[i, 1])) if limited[i] else (-inf, inf) for i in range(n)
        )

    clamp_ctrl = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
    gdir = tuple(float(x) for x in info.gravity_direction)
    if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
        gdir = (0.0, 0.0, 0.0)
    return ChainModel(
        info=info,
        links=tuple(links),
        site=site,
        site_world=site_world,
        gravity_direction=_c3(gdir),
        gain=tuple(float(m.actuator_gainprm[a, 0]) for a in a_of),
        ctrl_range=ranges(m.actuator_ctrllimited[a_of] & clamp_ctrl, m.actuator_ctrlrange[a_of]),
        force_range=ranges(m.actuator_forcelimited[a_of], m.actuator_forcerange[a_of]),
        qfrc_range=ranges(m.jnt_actfrclimited, m.jnt_actfrcrange),
        site_axes=site_axes,
    )


# --- kinematics, CRBA, RNEA -------------------------------------------------------------------


def _rotation(axis, theta):
    """Rotation by θ about a unit axis (3 × 3 lists): c I + s [a]× + (1 − c) a aᵀ."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    k = [i for i, x in enumerate(axis) if x != 0]
    if len(k) == 1:  # ± a coordinate axis: the closed form, no (1 − c) terms
        i = k[0]
        sg = axis[i]
        R = [[0.0] * 3 for _ in range(3)]
        R[i][i] = 1.0
        j, l = (i + 1) % 3, (i + 2) % 3
        R[j][j], R[l][l] = c, c
        R[l][j], R[j][l] = _mul(sg, s), _mul(-sg, s)
        return R
    omc = 1.0 - c
    skew = [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]]
    return [
        [
            _add(_add(c if i == j else 0.0, _mul(skew[i][j], s)), _mul(axis[i] * axis[j], omc))
            for j in range(3)
        ]
        for i in range(3)
    ]


def _joint_transforms(chain: ChainModel, q):
    """Per link (E, r): E (3 × 3) the link frame's axes in its parent frame, r (3,) its origin."""
    out = []
    for lk in chain.links:
        x = _sub(q[lk.joint], lk.q0) if lk.q0 else q[lk.joint]
        R0 = [list(r) for r in lk.R0]
        if lk.hinge:
            Ra = _rotation(lk.axis, x)
            E = _mm(R0, Ra)
            r = list(lk.t0)
            if not _is_zero(lk.anchor):
                r = _vadd(r, _mv(R0, _vsub(list(lk.anchor), _mv(Ra, list(lk.anchor)))))
        else:
            E = R0
            r = _vadd(list(lk.t0), _scale(x, _mv(R0, list(lk.axis))))
        out.append((E, r))
    return out


def _motion_axis(lk: Link):
    """S (ω, v): the link's motion per unit joint speed, in its frame."""
    a = list(lk.axis)
    if lk.hinge:
        return a, _cross(list(lk.anchor), a)
    return [0.0, 0.0, 0.0], a


def _to_child(E, r, m):
    """A motion vector (ω, v) of the parent frame in the child frame: (Eᵀω, Eᵀ(v + ω × r))."""
    w, v = m
    return _mtv(E, w), _mtv(E, _vadd(v, _cross(w, r)))


def _to_parent(E, r, f):
    """A force (n, f) of the child frame in the parent frame: (E n + r × E f, E f)."""
    n, fo = f
    fp = _mv(E, fo)
    return _vadd(_mv(E, n), _cross(r, fp)), fp


def _cross_motion(a, b):
    """a ×m b for motion vectors: (ω × ω', ω × v' + v × ω')."""
    w, v = a
    w2, v2 = b
    return _cross(w, w2), _vadd(_cross(w, v2), _cross(v, w2))


def _cross_force(a, f):
    """a ×* f for a motion a and a force f: (ω × n + v × f, ω × f)."""
    w, v = a
    n, fo = f
    return _vadd(_cross(w, n), _cross(v, fo)), _cross(w, fo)


def _link_inertia(p, lk: Link):
    """(m, h, I): mass (kg), first moment m c (kg m) and inertia about the link origin (3 × 3,
    kg m²) of the link and its lumped bodies, in the link frame. I = Σ Q diag(I_b) Qᵀ + m(|c|²1 − c cᵀ)."""
    m_tot, h, I = 0.0, [0.0] * 3, [[0.0] * 3 for _ in range(3)]
    for b, c, Q in lk.bodies:
        mb = p.body_mass[b]
        Ib = [p.body_inertia[b][k] for k in range(3)]
        m_tot = _add(m_tot, mb)
        h = _vadd(h, _scale(mb, list(c)))
        cc = sum(x * x for x in c)
        for i in range(3):
            for j in range(i, 3):
                rot = _sum(_mul(Q[i][k] * Q[j][k], Ib[k]) for k in range(3))
                shift = _mul((cc if i == j else 0.0) - c[i] * c[j], mb)
                I[i][j] = _add(I[i][j], _add(rot, shift))
    for i in range(3):
        for j in range(i):
            I[i][j] = I[j][i]
    return m_tot, h, I


def _inertia_times(inertia, mv):
    """The momentum (n, f) = (I ω + h × v, m v − h × ω) of a motion (ω, v)."""
    m, h, I = inertia
    w, v = mv
    return _vadd(_mv(I, w), _cross(h, v)), _vsub(_scale(m, v), _cross(h, w))


def _inertia_to_parent(E, r, inertia):
    """A rigid-body inertia (m, h, I) of the child frame in the parent frame:
    h' = E h + m r; I' = E I Eᵀ − (r hᵣᵀ + hᵣ rᵀ) + 2 (hᵣ·r) 1 − m (r rᵀ − |r|² 1), hᵣ = E h."""
    m, h, I = inertia
    hr = _mv(E, h)
    hp = _vadd(hr, _scale(m, r))
    EI = _mm(E, I)
    hr_r = _dot(hr, r)
    rr = _dot(r, r)
    Ip = [[0.0] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(i, 3):
            rot = _sum(_mul(EI[i][k], E[j][k]) for k in range(3))
            cross = _add(_mul(r[i], hr[j]), _mul(hr[i], r[j]))
            par = _mul(m, _sub(rr if i == j else 0.0, _mul(r[i], r[j])))
            diag = _mul(2.0, hr_r) if i == j else 0.0
            Ip[i][j] = _add(_sub(rot, cross), _add(diag, par))
    for i in range(3):
        for j in range(i):
            Ip[i][j] = Ip[j][i]
    return m, hp, Ip


def _inertia_add(a, b):
    return (
        _add(a[0], b[0]),
        _vadd(a[1], b[1]),
        [[_add(a[2][i][j], b[2][i][j]) for j in range(3)] for i in range(3)],
    )


def _crba(chain: ChainModel, p, X, inertias):
    """M(q) (n × n nested lists) by the composite-rigid-body algorithm, armature on the diagonal."""
    n = len(chain.links)
    S = [_motion_axis(lk) for lk in chain.links]
    Ic = list(inertias)
    for k in reversed(range(1, n)):
        Ic[k - 1] = _inertia_add(Ic[k - 1], _inertia_to_parent(*X[k], Ic[k]))
    M = [[None] * n for _ in range(n)]
    for k in range(n):
        F = _inertia_times(Ic[k], S[k])
        M[k][k] = _add(_dot(S[k][0], F[0]), _dot(S[k][1], F[1]))
        M[k][k] = _add(M[k][k], p.armature[chain.links[k].joint])
        for j in reversed(range(k)):
            F = _to_parent(*X[j + 1], F)
            M[k][j] = M[j][k] = _add(_dot(S[j][0], F[0]), _dot(S[j][1], F[1]))
    return M


def _rnea(chain: ChainModel, p, X, inertias, qd):
    """C(q, q̇) q̇ + G(q) (n scalars) by recursive Newton-Euler with q̈ = 0 (q̇ None: G alone).

    The base accelerates upward at g (Featherstone's a₀ = −g), so the link forces carry gravity."""
    n = len(chain.links)
    g_world = _scale(p.g, [-x for x in chain.gravity_direction])  # −g⃗ = g × (−direction)
    v, a = ([0.0] * 3, [0.0] * 3), ([0.0] * 3, g_world)
    forces = []
    for k, lk in enumerate(chain.links):
        E, r = X[k]
        v = _to_child(E, r, v)
        a = _to_child(E, r, a)
        if qd is not None:
            w_s, v_s = _motion_axis(lk)
            vJ = (_scale(qd[lk.joint], w_s), _scale(qd[lk.joint], v_s))
            v = (_vadd(v[0], vJ[0]), _vadd(v[1], vJ[1]))
            cx = _cross_motion(v, vJ)
            a = (_vadd(a[0], cx[0]), _vadd(a[1], cx[1]))
        f = _inertia_times(inertias[k], a)
        if qd is not None:
            gyro = _cross_force(v, _inertia_times(inertias[k], v))
            f = (_vadd(f[0], gyro[0]), _vadd(f[1], gyro[1]))
        forces.append(f)
    tau = [None] * n
    for k in reversed(range(n)):
        w_s, v_s = _motion_axis(chain.links[k])
        tau[k] = _add(_dot(w_s, forces[k][0]), _dot(v_s, forces[k][1]))
        if k > 0:
            fp = _to_parent(*X[k], forces[k])
            forces[k - 1] = (_vadd(forces[k - 1][0], fp[0]), _vadd(forces[k - 1][1], fp[1]))
    return tau


def _world_axes(X, link, A):
    """Axes A (3 × 3, columns) given in link ``link``'s frame, in world coordinates."""
    for k in reversed(range(link + 1)):
        A = _mm(X[k][0], A)
    return A


def _world_position(chain: ChainModel, X, link, x):
    """A point x (3,) of link ``link``'s frame in world coordinates."""
    for k in reversed(range(link + 1)):
        E, r = X[k]
        x = _vadd(_mv(E, x), r)
    return x


# --- the plant ---------------------------------------------------------------------------------


_PER_JOINT_FIELDS = ("armature", "b", "Fc", "gear")
"""The ``MJXParams`` fields with one entry per joint (the body fields are indexed by body)."""


def _per_joint(n, p, *xs):
    """(p, xs) in the per-joint form: each (…, n) array of ``xs`` and of ``p``'s per-joint fields
    as the ``Joints`` of its n slices (a ``Joints`` as it is).

    The array form of every function goes through it: the plant's code then emits only scalar
    arithmetic, which XLA fuses, where building the (n, n) M(q) and (n,) vectors with
    ``base.vec`` and slicing them again in the Cholesky emitted hundreds of small operations (the
    PUMA arm's plant alone, batch 1, float32: 3.4× the steps/s; benchmarks/RESULTS.md)."""
    split = lambda x: J.split(x, n)
    p = p._replace(**{f: split(getattr(p, f)) for f in _PER_JOINT_FIELDS})
    return p, [split(x) for x in xs]


def _vector(entries, as_array: bool, ref):
    """Per-joint entries as a ``Joints`` (Python numbers kept) or an (n,) array; all of them
    constants (G without gravity): zeros of ``ref``'s shape and type."""
    if all(_is_num(x) for x in entries):
        entries = [jnp.zeros_like(ref) + x for x in entries]
    v = J.Joints(entries)
    return J.stack(v) if as_array else v


def _matrix(rows, as_array: bool):
    """Rows of per-joint entries as a tuple of ``Joints`` rows (``joints.mat_like``) or an (n, n)
    array."""
    if as_array:
        return jnp.stack([J.stack(J.Joints(r)) for r in rows], axis=-2)
    return tuple(J.Joints(r) for r in rows)


def _clip(x, lo, hi):
    if lo == -np.inf and hi == np.inf:
        return x
    return jnp.clip(x, lo, hi)


def _plant(chain: ChainModel, name: str) -> Plant:
    info = chain.info
    m = info.mj_model
    n = m.njnt
    numerics = pmjx._numerics(m)
    defaults = dict(
        body_mass=np.array(m.body_mass[1:]),
        body_inertia=np.array(m.body_inertia[1:]),
        armature=np.array(m.dof_armature),
        b=np.array(m.dof_damping),
        Fc=numerics.get(pmjx.COULOMB_NUMERIC, np.zeros(n)),
        v_s=np.asarray(numerics.get(pmjx.VS_NUMERIC, [pmjx.DEFAULT_V_S])[0]),
        gear=np.array(m.actuator_gear[info.actuator_of_joint, 0]),
        g=np.asarray(np.linalg.norm(m.opt.gravity)),
    )

    def default_params() -> MJXParams:
        return MJXParams(**{k: jnp.asarray(v) for k, v in defaults.items()})

    def parts(p, q):
        X = _joint_transforms(chain, q)
        return X, [_link_inertia(p, lk) for lk in chain.links]

    def mass_matrix(p, q):
        """M(q) (n, n) (kg m², kg m or kg) by the CRBA, armature included."""
        arr = not J.is_joints(q)
        p, (q,) = _per_joint(n, p, q)
        return _matrix(_crba(chain, p, *parts(p, q)), arr)

    def bias(p, q, qd):
        """C(q, q̇) q̇ + G(q) (n,) (N·m or N) by the RNEA with q̈ = 0."""
        arr = not J.is_joints(q)
        p, (q, qd) = _per_joint(n, p, q, qd)
        return _vector(_rnea(chain, p, *parts(p, q), qd), arr, q[0])

    def gravity(p, q):
        """G(q) (n,) (N·m or N) by the RNEA with q̇ = q̈ = 0."""
        arr = not J.is_joints(q)
        p, (q,) = _per_joint(n, p, q)
        return _vector(_rnea(chain, p, *parts(p, q), None), arr, q[0])

    def friction(p, qd):
        return viscous_coulomb(p.b, p.Fc, p.v_s, qd)

    def joint_force(p, u):
        """τ = gear ⊙ gain ⊙ u (per joint) through the model's ranges (ctrl, actuator force,
        joint)."""
        out = []
        for j in range(n):
            uc = _clip(u[j], *chain.ctrl_range[j])
            force = _clip(_mul(chain.gain[j], uc), *chain.force_range[j])
            out.append(_clip(p.gear[j] * force, *chain.qfrc_range[j]))
        return J.Joints(out)

    def acceleration(p, q, qd, u):
        """q̈ (n,) = M⁻¹(τ(u) − C q̇ − G − f(q̇)); the kinematics once for M and the bias."""
        arr = not J.is_joints(q)
        p, (q, qd, u) = _per_joint(n, p, q, qd, u)
        X, inertias = parts(p, q)
        M = _matrix(_crba(chain, p, X, inertias), False)
        c_g = _vector(_rnea(chain, p, X, inertias, qd), False, q[0])
        qdd = solve_spd(M, joint_force(p, u) - c_g - friction(p, qd))
        return J.stack(qdd) if arr else qdd

    fk, ik, rot = None, None, None
    if info.kinematics is None and chain.site_axes is not None:
        axes = [list(r) for r in chain.site_axes]

        def rot(q):
            """The end-effector site's axes (3, 3) (columns, world coordinates) at q (n,): its
            frame from the same link transforms as the position."""
            q = jnp.asarray(q)
            if chain.site is None:
                A = axes
            else:
                A = _world_axes(_joint_transforms(chain, J.split(q, n)), chain.site[0], axes)
            zero = jnp.zeros_like(q[0])
            return jnp.stack([jnp.stack([zero + x for x in row]) for row in A])

    if info.kinematics is not None:
        fk = pmjx.KINEMATICS[info.kinematics].forward_kinematics
        ik = pmjx.KINEMATICS[info.kinematics].inverse_kinematics
    elif chain.site is not None:
        link, x_site = chain.site

        def fk(q):
            """End-effector site position (3,) in m (the chain's forward kinematics)."""
            arr = not J.is_joints(q)
            q = J.split(q, n)
            X = _joint_transforms(chain, q)
            return _vector(_world_position(chain, X, link, list(x_site)), arr, q[0])

    elif chain.site_world is not None:
        x_world = list(chain.site_world)

        def fk(q):
            """The end-effector site (3,) m: on a body welded to the world, a constant."""
            return _vector(x_world, not J.is_joints(q), q[0])

    return Plant(
        name=name,
        joint_names=info.joint_names,
        joint_units=info.joint_units,
        mass_matrix=mass_matrix,
        coriolis=christoffel_coriolis(mass_matrix),
        gravity=gravity,
        friction=friction,
        default_params=default_params,
        forward_kinematics=fk,
        inverse_kinematics=ik,
        bias_fn=bias,
        acceleration_fn=acceleration,
        per_joint=True,
        site_rotation=rot,
        velocity_limit=info.velocity_limit,
    )

"""Any MJCF robot through MuJoCo MJX, behind the same ``Plant`` interface as the analytic plants.

    M(q) q̈ + C(q, q̇) q̇ + G(q) + f(q̇) = gear ⊙ u        (Eq. 1)

``make_mjx_plant(path_or_xml)`` compiles the model once with MuJoCo's C compiler and returns a
``Plant`` whose functions run MJX's smooth-dynamics stages on it: M(q) by the composite rigid body
algorithm (``kinematics``, ``com_pos``, ``crb``, ``full_m``), the bias C q̇ + G by recursive
Newton-Euler (``com_vel``, ``rne``), the damping (``passive``) and the actuator forces
(``transmission``, ``fwd_actuation``). q̈ solves M q̈ = Σ forces with the project's unrolled Cholesky
(``base.solve_spd``): that is what ``mjx.forward`` computes for a model without constraints, minus
the stages whose results are unused (sensors, cameras, collision) and with a solve that XLA fuses
into the step instead of a LAPACK call per substep; models with constraints (``allow_constraints``)
go through ``mjx.forward`` and its solver. Integration is the project's own zero-order hold
(``plants/integrate.py``), not the model's timestep and integrator, so ``simulate``, ``run_batch``
and the tuning code need no special case.

What a user may sweep or differentiate lives in ``MJXParams`` (a traced pytree; its defaults are
read from the model), written into the MJX model on every call rather than baked into it: link
masses and inertias, joint armature, viscous damping, Coulomb friction, actuator gear, gravity.

Friction (matching the analytic plants): f(q̇) = b ⊙ q̇ + F_c ⊙ tanh(q̇/v_s). The viscous part is
MuJoCo's joint ``damping`` (a passive force). MuJoCo's ``frictionloss`` is a constraint with a
hard, set-valued force, not a tanh, so models must set it to 0; F_c and v_s come from the custom
numerics ``smrlc_coulomb`` (one per joint) and ``smrlc_v_s``, and the plant adds −F_c ⊙ tanh(q̇/v_s)
as an applied generalized force (``qfrc_applied``).

Input u (n,), in joint order: the control of the one actuator that drives each joint (a plain
``<motor>``); the joint force is gear ⊙ gain ⊙ u. Our models use gear = gain = 1, so u is the
joint torque (N·m) or force (N) like the analytic plants; a gear other than 1 in the true plant
is an actuator-gain error the controller does not know (a disturbance in u is scaled with it).

Checked when the model is built (``MJCFError``, naming the element and the fix): every joint is a
hinge (rad) or slide (m), driven by exactly one joint motor; no tendons, springs, gravity
compensation or fluid forces (they are outside Eq. 1); and, unless ``allow_constraints``, no
contacts, joint limits, equality constraints or friction loss. Those are forces of MuJoCo's
constraint solver: not smooth, so gradients through them are unreliable, and outside Eq. 1 (M, the
bias and the friction would not give q̈). Our models disable contacts (``<flag contact=
"disable"/>``, every geom ``contype = conaffinity = 0``); the robots here need none.

URDF files (``.urdf``, or a string whose root element is ``<robot>``) compile through MuJoCo's URDF
importer (its defaults: visual geoms discarded, static links fused into their parents); collision
meshes MuJoCo cannot read (a missing file, or a format other than STL, OBJ or MSH) are dropped
with a note, since the dynamics use only the links' ``<inertial>``; a site ``end_effector`` is
added at the tip link of a serial chain that has none. A URDF has no actuators, so it needs
``actuators="motors"``.

``actuators="motors"`` (``[experiment].actuators = "motors"``) adapts a model to the conventions
above instead of refusing it: its actuators (position servos, motors with a gear, none at all)
are replaced by one plain motor of gear 1 per hinge or slide joint, contacts are disabled, joint
limits removed, a joint's ``frictionloss`` becomes its Coulomb level F_c (``smrlc_coulomb``) and
the model's integrator becomes Euler without ``eulerdamp`` (so that ``mj_step`` is one substep of
the project's; the plant integrates with the experiment's Δt either way). The torque limits the
model states (a joint's ``actuatorfrcrange``, which MuJoCo reads from a URDF's ``<limit effort>``,
else the replaced actuator's force or control range times its gear) are not applied inside the
plant (a clamp there is not smooth) but returned as ``describe(plant).effort_limit``: the
config takes them as ``[controller].torque_limit`` unless it gives its own. Every change is one
line of ``describe(plant).notes``, printed on stderr when a config loads the model.

Kinematics: MJCF has no inverse kinematics. ``kinematics="rtz"`` (or the custom text
``smrlc_kinematics``) borrows forward and inverse kinematics from an analytic plant, after checking
its forward kinematics against the model's ``end_effector`` site at random joint positions; without
it the forward kinematics is that site through MJX and paths must be joint-space (``JointCosine``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import io
import os
import sys
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from smrlc_jax.joints import solve_spd
from smrlc_jax.plants import planar2, rtz
from smrlc_jax.plants.base import Plant, christoffel_coriolis, viscous_coulomb

# mujoco.mjx prints a line on import when the optional Warp backend is absent; we use only the
# JAX implementation, so that line is noise on a CLI's stdout.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

KINEMATICS = {"rtz": rtz.RTZ, "planar2": planar2.PLANAR2}
"""Analytic plants whose forward and inverse kinematics an MJX plant may borrow, by name."""

CONFIG_KEYS = ("model", "kinematics", "allow_constraints", "actuators")
"""Keys of a config's [experiment] table that ``plant_from_config`` reads (with plant = 'mjx')."""

# XLA's CPU fusion emitters (jaxlib 0.10's default) make MJX programs ~400× slower to run and
# ~80× slower to compile for the 6-joint arm (benchmarks/RESULTS.md): off for MJX plants.
CPU_COMPILER_OPTIONS = (("xla_cpu_use_fusion_emitters", False),)
COULOMB_NUMERIC = "smrlc_coulomb"
VS_NUMERIC = "smrlc_v_s"
KINEMATICS_TEXT = "smrlc_kinematics"
DEFAULT_V_S = 0.01
ACTUATORS = ("model", "motors")
"""``actuators``: 'model' keeps the model's (they must be plain joint motors), 'motors' replaces
them by one plain motor of gear 1 per hinge or slide joint."""
MESH_FORMATS = (".stl", ".obj", ".msh")  # mesh files MuJoCo 3 reads without a plugin
END_EFFECTOR = "end_effector"
_FK_CHECK_TOL = 1e-9  # m: the analytic and MJCF end effectors must agree to this (float64)


class MJCFError(ValueError):
    """A model file that cannot be used: missing, malformed, or outside what the plant supports."""


class MJXParams(NamedTuple):
    """Traced parameters of an MJX plant (SI), defaults read from the model.

    body_mass (B,) kg and body_inertia (B, 3) kg m² (principal, about the centre of mass) of the
    model's bodies except the world, in ``describe(plant).body_names`` order; per joint (n,):
    armature (kg m² or kg, reflected rotor inertia), b (viscous, N·m·s/rad or N·s/m), Fc (Coulomb,
    N·m or N), gear (joint force per unit of u); v_s () tanh speed (rad/s or m/s); g () gravity
    magnitude (m/s², along the model's gravity direction).
    """

    body_mass: jnp.ndarray
    body_inertia: jnp.ndarray
    armature: jnp.ndarray
    b: jnp.ndarray
    Fc: jnp.ndarray
    v_s: jnp.ndarray
    gear: jnp.ndarray
    g: jnp.ndarray


@dataclass(frozen=True, eq=False)
class MJXModel:
    """What a plant was built from: the compiled C model and the maps read from it.

    actuator_of_joint (n,): the actuator that drives each joint; joint_of_actuator (n,) its
    inverse (u[joint_of_actuator] is MuJoCo's ctrl); site: the end-effector site id or −1;
    notes: what ``actuators="motors"`` or the URDF import changed or assumed, one line each;
    effort_limit (n,): the model's torque (N·m) or force (N) limit per joint, in joint order, where
    ``actuators="motors"`` found one for every joint (else None); velocity_limit (n,): a URDF's
    ``<limit velocity>`` per joint (rad/s or m/s) where every joint has one (MuJoCo's compiled
    model keeps none), else None.
    """

    mj_model: mujoco.MjModel
    source: str
    sha256: str
    joint_names: tuple[str, ...]
    joint_units: tuple[str, ...]
    body_names: tuple[str, ...]
    actuator_of_joint: np.ndarray
    joint_of_actuator: np.ndarray
    gravity_direction: np.ndarray
    site: int
    kinematics: str | None
    has_constraints: bool
    notes: tuple[str, ...] = ()
    effort_limit: tuple[float, ...] | None = None
    velocity_limit: tuple[float, ...] | None = None


_DESCRIPTIONS: dict[Plant, MJXModel] = {}


def describe(plant: Plant) -> MJXModel:
    """The ``MJXModel`` behind a plant built by ``make_mjx_plant``."""
    try:
        return _DESCRIPTIONS[plant]
    except KeyError:
        raise ValueError(f"plant {plant.name!r} was not built by make_mjx_plant") from None


def make_mjx_plant(
    model: str | os.PathLike,
    *,
    kinematics: str | None = None,
    end_effector: str = END_EFFECTOR,
    allow_constraints: bool = False,
    actuators: str = "model",
    name: str | None = None,
) -> Plant:
    """A ``Plant`` from an MJCF or URDF file path, or an MJCF or URDF string (one that starts
    with '<').

    kinematics: name in ``KINEMATICS`` whose FK/IK to use (default: the model's custom text
    ``smrlc_kinematics``, else none); end_effector: site for the forward kinematics;
    allow_constraints: accept contacts, limits, equality and friction loss (simulation only: M,
    the bias and the friction then do not account for all of q̈, and gradients are unreliable);
    actuators: 'model' (the model's own plain motors) or 'motors' (replace them, see the module
    docstring). Raises ``MJCFError`` naming the problem. The same model and options give the same plant object
    (so experiments on it compare equal and share their compilation).
    """
    if actuators not in ACTUATORS:
        raise MJCFError(f"actuators = {actuators!r}; allowed: {list(ACTUATORS)}")
    text, where = _read(model)
    return _build(text, where, kinematics, end_effector, allow_constraints, actuators, name)


def plant_from_config(table: Mapping, *, base_dir: str | os.PathLike) -> Plant:
    """The plant of a config's [experiment] table with plant = 'mjx'.

    Reads ``model`` (path, relative to ``base_dir``, normally the config file's folder), and the
    optional ``kinematics`` (string), ``allow_constraints`` (bool) and ``actuators`` ('model' or
    'motors'). Raises ``MJCFError`` with the key in the message. Prints the model's ``notes`` on
    stderr, once per plant.
    """
    if "model" not in table:
        raise MJCFError(
            "[experiment].model is missing: plant = 'mjx' needs the MJCF file, e.g. "
            "model = '../models/rtz.xml' (relative to the config file)"
        )
    path = table["model"]
    if not isinstance(path, str) or not path.strip():
        raise MJCFError(f"[experiment].model = {path!r} must be a path to an MJCF file")
    kin = table.get("kinematics")
    if kin is not None and kin not in KINEMATICS:
        raise MJCFError(f"[experiment].kinematics = {kin!r}; allowed: {sorted(KINEMATICS)}")
    allow = table.get("allow_constraints", False)
    if not isinstance(allow, bool):
        raise MJCFError(f"[experiment].allow_constraints = {allow!r} must be true or false")
    acts = table.get("actuators", "model")
    if acts not in ACTUATORS:
        raise MJCFError(f"[experiment].actuators = {acts!r}; allowed: {list(ACTUATORS)}")
    p = Path(path)
    if not p.is_absolute():
        p = Path(base_dir) / p
    try:
        plant = make_mjx_plant(p.resolve(), kinematics=kin, allow_constraints=allow, actuators=acts)
    except MJCFError as err:
        raise MJCFError(f"[experiment].model: {err}") from None
    if plant not in _NOTED:
        _NOTED.add(plant)
        for note in describe(plant).notes:
            print(f"smrlc: note: {Path(path).name}: {note}", file=sys.stderr)
    return plant


_NOTED: set[Plant] = set()


def _read(model) -> tuple[str, str | None]:
    """(MJCF text, file path or None for a string)."""
    if isinstance(model, str) and model.lstrip().startswith("<"):
        return model, None
    p = Path(model)
    kind = "URDF" if p.suffix.lower() == ".urdf" else "MJCF"
    if not p.is_file():
        raise MJCFError(f"{kind} file {str(p)!r} does not exist")
    try:
        return p.read_text(), str(p.resolve())
    except (OSError, UnicodeDecodeError) as err:
        raise MJCFError(f"{kind} file {str(p)!r} cannot be read: {err}") from None


def urdf_velocity_limits(text: str, joint_names) -> tuple[float, ...] | None:
    """The ``<limit velocity="...">`` of each named joint of a URDF (rad/s or m/s), in the given
    order; None unless every joint has a positive one."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError:
        return None
    found = {}
    for joint in root.iter("joint"):
        lim = joint.find("limit")
        if lim is not None and lim.get("velocity") is not None:
            try:
                found[joint.get("name")] = float(lim.get("velocity"))
            except ValueError:
                continue
    vals = [found.get(n) for n in joint_names]
    if any(v is None or not v > 0 for v in vals):
        return None
    return tuple(vals)


def _is_urdf(text: str) -> bool:
    """Whether the XML's root element is a URDF ``<robot>`` (malformed XML: False, MuJoCo's
    parser then says what is wrong)."""
    try:
        return ET.fromstring(text).tag == "robot"
    except ET.ParseError:
        return False


@functools.lru_cache(maxsize=32)
def _build(text, where, kinematics, end_effector, allow_constraints, actuators, name) -> Plant:
    urdf = _is_urdf(text)
    label = where or ("URDF string" if urdf else "MJCF string")
    notes, effort = (), None
    try:
        if urdf or actuators == "motors":
            spec = (
                mujoco.MjSpec.from_string(text) if where is None else mujoco.MjSpec.from_file(where)
            )
            notes, effort = _adapt(spec, urdf, actuators == "motors", end_effector)
            m = spec.compile()
        elif where is None:
            m = mujoco.MjModel.from_xml_string(text)
        else:
            m = mujoco.MjModel.from_xml_path(where)
    except ValueError as err:
        msg = " ".join(str(err).split())
        hint = ""
        if urdf and "inertia must satisfy" in msg:
            hint = (
                " (a link's inertia is not physical; fix its <inertial>, or add <mujoco><compiler "
                'balanceinertia="true"/></mujoco> to the URDF to let MuJoCo adjust it)'
            )
        raise MJCFError(f"{label} is not a valid MuJoCo model: {msg}{hint}") from None
    info = _inspect(m, label, where, text, kinematics, end_effector, allow_constraints, actuators)
    velocity = urdf_velocity_limits(text, info.joint_names) if urdf else None
    info = dataclasses.replace(
        info, notes=tuple(notes), effort_limit=effort, velocity_limit=velocity
    )
    model_name = bytes(m.names).split(b"\0")[0].decode() or "model"  # <mujoco model="...">
    plant = _plant(m, info, name or f"mjx:{model_name}")
    _DESCRIPTIONS[plant] = info
    return plant


def _limited(flag, rng, autolimits) -> bool:
    """Whether an MjSpec ``limited``-style flag (with its range) is on after compilation."""
    if flag == mujoco.mjtLimited.mjLIMITED_AUTO:
        return bool(autolimits) and rng[0] < rng[1]
    return flag == mujoco.mjtLimited.mjLIMITED_TRUE


def _actuator_kind(a) -> str:
    """'motor', 'position servo', 'velocity servo' or 'general actuator' (an MjsActuator)."""
    G, B, D = mujoco.mjtGain, mujoco.mjtBias, mujoco.mjtDyn
    if a.dyntype != D.mjDYN_NONE or a.gaintype != G.mjGAIN_FIXED:
        return "general actuator"
    if a.biastype == B.mjBIAS_NONE:
        return "motor"
    if a.biastype == B.mjBIAS_AFFINE and a.biasprm[0] == 0:
        if a.biasprm[1] < 0:
            return "position servo"
        if a.biasprm[1] == 0 and a.biasprm[2] < 0:
            return "velocity servo"
    return "general actuator"


def _fmt(values) -> str:
    return "(" + ", ".join(f"{v:g}" for v in values) + ")"


def _adapt(spec, urdf: bool, motors: bool, end_effector: str) -> tuple[list[str], tuple | None]:
    """Edit a parsed model (MjSpec) in place: the URDF import's mesh and site fixes, and with
    ``motors`` the conventions of this module (see its docstring). Returns (notes, the effort
    limit per joint in joint order or None)."""
    notes: list[str] = []
    if urdf:
        _drop_unreadable_meshes(spec, notes)
        if not any(s.name == end_effector for s in spec.sites):
            _add_tip_site(spec, end_effector, notes)
    if not motors:
        return notes, None
    J, mjTrn = mujoco.mjtJoint, mujoco.mjtTrn
    auto = spec.compiler.autolimits
    driven = [j for j in spec.joints if j.type in (J.mjJNT_HINGE, J.mjJNT_SLIDE)]
    limit: dict[str, float] = {}
    for j in driven:  # the joint's own actuator force range (a URDF's <limit effort>)
        if _limited(j.actfrclimited, j.actfrcrange, auto):
            limit[j.name] = float(min(abs(j.actfrcrange[0]), abs(j.actfrcrange[1])))
        j.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
    removed = []
    for a in list(spec.actuators):
        removed.append(f"{a.name or '(unnamed)'} ({_actuator_kind(a)})")
        if a.trntype == mjTrn.mjTRN_JOINT and a.target not in limit:
            gear = abs(float(a.gear[0]))
            if _limited(a.forcelimited, a.forcerange, auto):
                limit[a.target] = gear * float(min(abs(a.forcerange[0]), abs(a.forcerange[1])))
            elif _actuator_kind(a) == "motor" and _limited(a.ctrllimited, a.ctrlrange, auto):
                lo, hi = (abs(float(x)) for x in a.ctrlrange)
                limit[a.target] = gear * abs(float(a.gainprm[0])) * min(lo, hi)
        spec.delete(a)
    for j in driven:
        spec.add_actuator(
            name=j.name,
            target=j.name,
            trntype=mjTrn.mjTRN_JOINT,
            ctrllimited=mujoco.mjtLimited.mjLIMITED_FALSE,
            forcelimited=mujoco.mjtLimited.mjLIMITED_FALSE,
        )
    what = f"replaced the model's actuators {removed}" if removed else "the model has no actuators"
    notes.append(
        f"{what}: added one plain motor of gear 1 per joint ({len(driven)}), "
        "so u is the joint torque (N·m) or force (N)"
    )
    ranges = []
    for j in driven:
        if _limited(j.limited, j.range, auto):
            ranges.append(f"{j.name} [{j.range[0]:g}, {j.range[1]:g}]")
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    if ranges:
        notes.append(
            "joint limits removed (MuJoCo enforces them by constraint forces, outside Eq. 1); "
            "keep the trajectory inside the ranges: " + ", ".join(ranges)
        )
    opt = spec.option
    if spec.geoms and not opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        notes.append('contacts disabled (<flag contact="disable"/>)')
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    order = [
        mujoco.mj_id2name(spec.compile(), mujoco.mjtObj.mjOBJ_JOINT, i)
        for i in range(len(spec.joints))
    ]
    by_name = {j.name: j for j in spec.joints}
    loss = np.array([float(by_name[n].frictionloss) for n in order])
    have = {n.name for n in spec.numerics}
    if np.any(loss > 0):
        if COULOMB_NUMERIC in have:
            notes.append(
                f"frictionloss {_fmt(loss)} set to 0; the model's {COULOMB_NUMERIC} is used"
            )
        else:
            spec.add_numeric(name=COULOMB_NUMERIC, data=loss.tolist(), size=len(loss))
            notes.append(
                f"frictionloss {_fmt(loss)} moved to the smooth Coulomb friction F_c "
                f"({COULOMB_NUMERIC}), tanh speed v_s = "
                + ("the model's" if VS_NUMERIC in have else f"{DEFAULT_V_S:g} (assumed)")
            )
        for j in spec.joints:
            j.frictionloss = 0.0
    elif COULOMB_NUMERIC not in have:
        notes.append(f"no Coulomb friction given ({COULOMB_NUMERIC}): F_c = 0 assumed")
    notes.append(
        f"integrator Euler without eulerdamp; the model's timestep ({opt.timestep:g} s) is used "
        "only by mj_step, the plant integrates with the experiment's dt and substeps"
    )
    if len(limit) == len(driven) and driven:
        effort = tuple(limit[n] for n in order)
        notes.append(
            f"torque limits from the model {_fmt(effort)}: the default of "
            "[controller].torque_limit (|u| ≤ u_max, applied by the controller, not the plant)"
        )
        return notes, effort
    if limit:
        notes.append(
            f"torque limits for some joints only ({sorted(limit)}): not used; give "
            "[controller].torque_limit for every joint"
        )
    return notes, None


def _drop_unreadable_meshes(spec, notes: list[str]) -> None:
    """Delete meshes (and the geoms that use them) whose file is missing or in a format MuJoCo
    does not read: a URDF's collision meshes are not needed for the dynamics. A ROS
    ``package://<package>/<path>`` (which MuJoCo does not resolve) is looked for as <path> beside
    the URDF and one folder up (the usual <package>/urdf, <package>/meshes layout)."""
    base = Path(spec.modelfiledir or ".") / (spec.meshdir or "")
    dropped = []
    for mesh in list(spec.meshes):
        f, why = _mesh_file(mesh.file, base, spec.strippath), None
        if f.suffix.lower() not in MESH_FORMATS:
            why = f"format {f.suffix or '(none)'} not read by MuJoCo"
        elif not f.is_file():
            why = "file missing"
        if why is None:
            mesh.file = str(f.resolve())
            continue
        users = [g for g in spec.geoms if g.meshname == mesh.name]
        for g in users:
            spec.delete(g)
        dropped.append(f"{mesh.file} ({why}; {len(users)} geom{'s' * (len(users) != 1)})")
        spec.delete(mesh)
    if dropped:
        notes.append(
            "dropped meshes MuJoCo cannot read (the dynamics use the links' <inertial>): "
            + ", ".join(dropped)
        )


def _mesh_file(name: str, base: Path, strippath: bool) -> Path:
    """Where a mesh's file is (the first candidate that exists, else the plain one)."""
    if name.startswith("package://"):
        rest = Path(*Path(name[len("package://") :]).parts[1:])
        candidates = [base / rest, base.parent / rest, base / rest.name]
    else:
        candidates = [base / (Path(name).name if strippath else name)]
    return next((c for c in candidates if c.is_file()), candidates[0])


def _add_tip_site(spec, end_effector: str, notes: list[str]) -> None:
    """A site at the origin of the tip link of a serial chain (the one body without children);
    none where the tree branches."""
    leaves = [b for b in spec.bodies if b.name != "world" and not b.bodies]
    if len(leaves) != 1 or any(len(b.bodies) > 1 for b in spec.bodies):
        notes.append(
            f"no {end_effector!r} site added (the tree branches): the plant has no forward "
            "kinematics; paths must be joint-space"
        )
        return
    leaves[0].add_site(name=end_effector)
    notes.append(f"site {end_effector!r} added at the origin of the tip link {leaves[0].name!r}")


def _name(m, obj, i) -> str:
    return mujoco.mj_id2name(m, obj, i) or ""


def _inspect(
    m, label, where, text, kinematics, end_effector, allow_constraints, actuators="model"
) -> MJXModel:
    """Read joint order, actuator map and units from the model; reject what Eq. 1 cannot hold."""
    J = mujoco.mjtJoint
    obj = mujoco.mjtObj

    def fail(msg):
        raise MJCFError(f"{label}: {msg}")

    motors_hint = (
        ""
        if actuators == "motors"
        else ', or set [experiment].actuators = "motors" (make_mjx_plant(..., actuators="motors")) to '
        "replace the model's actuators by one torque motor per joint"
    )

    jnames = [_name(m, obj.mjOBJ_JOINT, j) or f"joint{j}" for j in range(m.njnt)]
    if m.njnt == 0:
        fail("the model has no joints")
    units = []
    for j in range(m.njnt):
        t = m.jnt_type[j]
        if t == J.mjJNT_FREE or t == J.mjJNT_BALL:
            kind = "free" if t == J.mjJNT_FREE else "ball"
            fail(
                f"joint {jnames[j]!r} is a {kind} joint; the plant needs one coordinate per joint "
                "(hinge or slide): a floating or ball-jointed robot cannot be driven joint by joint"
            )
        units.append("rad" if t == J.mjJNT_HINGE else "m")
    # One coordinate per joint in MuJoCo's order: q[j] is qpos[j] and q̇[j] is qvel[j].
    assert m.nq == m.nv == m.njnt and list(m.jnt_qposadr) == list(range(m.njnt))

    act_of_joint = -np.ones(m.njnt, dtype=int)
    for a in range(m.nu):
        aname = _name(m, obj.mjOBJ_ACTUATOR, a) or f"actuator{a}"
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            fail(
                f"actuator {aname!r} does not act on a joint (only joint motors are supported)"
                + motors_hint
            )
        plain = (
            m.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_NONE
            and m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
            and m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
        )
        if not plain:
            fail(
                f"actuator {aname!r} is not a plain motor (it has dynamics, a bias or a "
                "non-fixed gain, e.g. a position servo): the controller commands forces; use <motor>"
                + motors_hint
            )
        j = int(m.actuator_trnid[a, 0])
        if act_of_joint[j] >= 0:
            other = _name(m, obj.mjOBJ_ACTUATOR, act_of_joint[j]) or f"actuator{act_of_joint[j]}"
            fail(f"joint {jnames[j]!r} is driven by two actuators, {other!r} and {aname!r}")
        act_of_joint[j] = a
    for j in range(m.njnt):
        if act_of_joint[j] < 0:
            fail(
                f"joint {jnames[j]!r} is not driven by any actuator: every joint is controlled, "
                f'so add <motor joint="{jnames[j]}"/> to <actuator>' + motors_hint
            )
    joint_of_act = np.argsort(act_of_joint)

    def nonzero(arr, what, fix):
        for j in np.flatnonzero(np.any(np.reshape(arr, (m.njnt, -1)) != 0, axis=1)):
            fail(f"joint {jnames[j]!r} has {what}: {fix}")

    nonzero(m.jnt_stiffness, "a spring (stiffness ≠ 0)", "springs are not part of Eq. 1; remove it")
    if hasattr(m, "dof_dampingpoly"):
        nonzero(m.dof_dampingpoly, "polynomial damping", "use linear damping only")
    if m.ntendon:
        fail("the model has tendons; only joint-space robots are supported")
    for b in np.flatnonzero(m.body_gravcomp):
        fail(f"body {_name(m, obj.mjOBJ_BODY, b)!r} has gravity compensation (gravcomp ≠ 0)")
    if m.opt.density or m.opt.viscosity or np.any(m.opt.wind):
        fail("fluid forces (density, viscosity or wind ≠ 0) are not part of Eq. 1")

    contacts_on = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT)
    colliding = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    problems = []
    if contacts_on and (colliding or m.npair):
        gname = _name(m, obj.mjOBJ_GEOM, colliding[0]) if colliding else "(a contact pair)"
        problems.append(
            f"contacts are enabled (geom {gname or colliding[0]!r} can collide): add "
            '<flag contact="disable"/> to <option> or set contype="0" conaffinity="0"'
        )
    for j in np.flatnonzero(m.jnt_limited):
        problems.append(f'joint {jnames[j]!r} has limits: set limited="false"')
    for j in np.flatnonzero(m.dof_frictionloss):
        problems.append(
            f"joint {jnames[j]!r} has frictionloss = {m.dof_frictionloss[j]:g} (a constraint): "
            f'set frictionloss="0" and give the Coulomb level in <numeric name="{COULOMB_NUMERIC}"/>'
        )
    if m.neq:
        problems.append("the model has equality constraints: remove them")
    if problems and not allow_constraints:
        fail(
            problems[0] + ". MJX's constraint forces are not smooth, so gradients through them "
            "are unreliable, and they are outside Eq. 1 (pass allow_constraints=True, or "
            "[experiment].allow_constraints = true, to simulate them without gradients)"
        )

    numerics = _numerics(m)
    if COULOMB_NUMERIC in numerics and numerics[COULOMB_NUMERIC].shape != (m.njnt,):
        fail(
            f'<numeric name="{COULOMB_NUMERIC}"> has {numerics[COULOMB_NUMERIC].size} values; '
            f"give one per joint ({m.njnt}: {jnames})"
        )
    if VS_NUMERIC in numerics and (
        numerics[VS_NUMERIC].shape != (1,) or numerics[VS_NUMERIC][0] <= 0
    ):
        fail(f'<numeric name="{VS_NUMERIC}"> must be one speed > 0 (rad/s or m/s)')

    if kinematics is None:
        tid = mujoco.mj_name2id(m, obj.mjOBJ_TEXT, KINEMATICS_TEXT)
        if tid >= 0:
            kinematics = _text(m, tid)
    if kinematics is not None and kinematics not in KINEMATICS:
        fail(f"kinematics {kinematics!r} is unknown; allowed: {sorted(KINEMATICS)}")
    site = mujoco.mj_name2id(m, obj.mjOBJ_SITE, end_effector)
    if kinematics is not None:
        _check_kinematics(m, KINEMATICS[kinematics], site, end_effector, tuple(units), fail)

    g = np.asarray(m.opt.gravity, dtype=np.float64)
    gnorm = float(np.linalg.norm(g))
    return MJXModel(
        mj_model=m,
        source=where or "<string>",
        sha256=hashlib.sha256(text.encode()).hexdigest(),
        joint_names=tuple(jnames),
        joint_units=tuple(units),
        body_names=tuple(_name(m, obj.mjOBJ_BODY, b) or f"body{b}" for b in range(1, m.nbody)),
        actuator_of_joint=act_of_joint,
        joint_of_actuator=joint_of_act,
        gravity_direction=g / gnorm if gnorm > 0 else np.array([0.0, 0.0, -1.0]),
        site=site,
        kinematics=kinematics,
        has_constraints=bool(problems),
    )


def _numerics(m) -> dict[str, np.ndarray]:
    """The model's custom numerics by name."""
    return {
        _name(m, mujoco.mjtObj.mjOBJ_NUMERIC, i): np.array(
            m.numeric_data[m.numeric_adr[i] : m.numeric_adr[i] + m.numeric_size[i]]
        )
        for i in range(m.nnumeric)
    }


def _text(m, tid) -> str:
    start = m.text_adr[tid]
    raw = bytes(m.text_data[start : start + m.text_size[tid]])
    return raw.split(b"\0")[0].decode()


def _check_kinematics(m, analytic: Plant, site, site_name, units, fail):
    """The analytic forward kinematics must match the model's site at random joint positions."""
    if analytic.n_dof != m.njnt or analytic.joint_units != units:
        fail(
            f"kinematics {analytic.name!r} is for joints {list(analytic.joint_units)}, "
            f"the model has {list(units)}"
        )
    if site < 0:
        fail(f"kinematics {analytic.name!r} needs a site named {site_name!r} at the end effector")
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        fk = jax.jit(analytic.forward_kinematics)
        for _ in range(5):
            q = rng.uniform(-1.0, 1.0, m.njnt) + np.where(np.asarray(units) == "m", 1.5, 0.0)
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            x = np.asarray(fk(jnp.asarray(q)))
            err = np.max(np.abs(d.site_xpos[site][: x.size] - x))
            if err > _FK_CHECK_TOL:
                fail(
                    f"kinematics {analytic.name!r} does not match site {site_name!r}: "
                    f"|Δx| = {err:.3g} m at q = {np.round(q, 3).tolist()}"
                )


def _plant(m: mujoco.MjModel, info: MJXModel, name: str) -> Plant:
    n = m.njnt
    act_of_joint = info.actuator_of_joint
    joint_of_act = info.joint_of_actuator
    gdir = info.gravity_direction
    # Index arrays are made in the trace as int32: a NumPy int64 index cached from an x64 trace
    # breaks a later trace without x64 (lax.add of int64 and int32 in JAX's indexing).
    identity = bool(np.all(joint_of_act == np.arange(n)))
    numerics = _numerics(m)
    defaults = dict(
        body_mass=np.array(m.body_mass[1:]),
        body_inertia=np.array(m.body_inertia[1:]),
        armature=np.array(m.dof_armature),
        b=np.array(m.dof_damping),
        Fc=numerics.get(COULOMB_NUMERIC, np.zeros(n)),
        v_s=np.asarray(numerics.get(VS_NUMERIC, [DEFAULT_V_S])[0]),
        gear=np.array(m.actuator_gear[act_of_joint, 0]),
        g=np.asarray(np.linalg.norm(m.opt.gravity)),
    )

    def default_params() -> MJXParams:
        return MJXParams(**{k: jnp.asarray(v) for k, v in defaults.items()})

    @functools.cache
    def device_model(dtype: str, x64: bool):
        # Built once per float type and x64 mode (its integer width must match the trace's),
        # outside any trace, from the C model.
        with jax.ensure_compile_time_eval(), jax.enable_x64(x64):
            mx = mjx.put_model(m, impl="jax")
            dx = mjx.make_data(mx, impl="jax")
        return _cast(mx, dtype), _cast(dx, dtype)

    def device(dtype):
        x64 = jax.dtypes.canonicalize_dtype(jnp.int64) == jnp.int64
        return device_model(jnp.dtype(dtype).name, x64)

    def model_with(p: MJXParams, dtype):
        mx, dx = device(dtype)
        cast = lambda x: jnp.asarray(x, dtype)
        mx = mx.replace(
            body_mass=jnp.concatenate([mx.body_mass[:1], cast(p.body_mass)]),
            body_inertia=jnp.concatenate([mx.body_inertia[:1], cast(p.body_inertia)]),
            dof_armature=cast(p.armature),
            dof_damping=cast(p.b),
            actuator_gear=mx.actuator_gear.at[jnp.asarray(act_of_joint, jnp.int32), 0].set(
                cast(p.gear)
            ),
            opt=mx.opt.replace(gravity=cast(p.g) * jnp.asarray(gdir, dtype)),
        )
        return mx, dx

    def position_stage(p, q):
        mx, dx = model_with(p, q.dtype)
        d = dx.replace(qpos=q)
        for stage in (mjx.kinematics, mjx.com_pos, mjx.crb, mjx.transmission):
            d = stage(mx, d)
        return mx, d

    def velocity_stage(mx, d, qd):
        d = d.replace(qvel=qd)
        for stage in (mjx.com_vel, mjx.passive, mjx.rne):
            d = stage(mx, d)
        return d

    def mass_matrix(p, q):
        """M(q) (n, n): MJX's composite rigid body algorithm, armature included."""
        mx, d = position_stage(p, q)
        # MJX makes some intermediates in the default float type (float64 under x64): cast back.
        return mjx.full_m(mx, d).astype(q.dtype)

    def bias(p, q, qd):
        """C(q, q̇) q̇ + G(q) (n,): MJX's recursive Newton-Euler (``qfrc_bias``)."""
        mx, d = position_stage(p, q)
        return velocity_stage(mx, d, qd).qfrc_bias.astype(q.dtype)

    def gravity(p, q):
        return bias(p, q, jnp.zeros_like(q))

    def friction(p, qd):
        return viscous_coulomb(p.b, p.Fc, p.v_s, qd)

    def acceleration(p, q, qd, u):
        """q̈ (n,) = M⁻¹(gear ⊙ u − C q̇ − G − b ⊙ q̇ − F_c ⊙ tanh(q̇/v_s)) from MJX's stages."""
        coulomb = jnp.asarray(p.Fc, q.dtype) * jnp.tanh(qd / jnp.asarray(p.v_s, q.dtype))
        ctrl = u if identity else u[jnp.asarray(joint_of_act, jnp.int32)]
        if info.has_constraints:
            mx, dx = model_with(p, q.dtype)
            d = dx.replace(qpos=q, qvel=qd, ctrl=ctrl, qfrc_applied=-coulomb)
            return mjx.forward(mx, d).qacc.astype(q.dtype)
        mx, d = position_stage(p, q)
        d = mjx.fwd_actuation(mx, velocity_stage(mx, d, qd).replace(ctrl=ctrl))
        force = d.qfrc_actuator + d.qfrc_passive - d.qfrc_bias - coulomb
        return solve_spd(mjx.full_m(mx, d), force).astype(q.dtype)

    fk, ik, rot = None, None, None
    if info.kinematics is not None:
        fk = KINEMATICS[info.kinematics].forward_kinematics
        ik = KINEMATICS[info.kinematics].inverse_kinematics
    elif info.site >= 0:
        site = info.site

        def fk(q):
            """End-effector site position (3,) in m (MJX forward kinematics)."""
            mx, dx = device(q.dtype)
            return mjx.kinematics(mx, dx.replace(qpos=q)).site_xpos[site].astype(q.dtype)

        def rot(q):
            """End-effector site axes (3, 3) (columns, world coordinates; MJX's site_xmat)."""
            mx, dx = device(q.dtype)
            xmat = mjx.kinematics(mx, dx.replace(qpos=q)).site_xmat[site]
            return jnp.reshape(xmat, (3, 3)).astype(q.dtype)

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
        cpu_compiler_options=CPU_COMPILER_OPTIONS,
        site_rotation=rot,
        velocity_limit=info.velocity_limit,
    )


def _cast(tree, dtype: str):
    """Floating leaves of an MJX pytree to ``dtype`` (integers and static numpy fields stay)."""

    def f(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(f, tree)

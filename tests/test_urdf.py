"""URDF models and ``actuators = "motors"`` (smrlc_jax.plants.mjx): the UR5 URDF against UR's
published DH parameters and masses, the actuator replacement on models with position servos and
with none, refusals with the file and the joint named, the CLI on the UR5 (slow), and M(q) and
the bias forces against Pinocchio (the ``check`` extra). Needs the [mjx] extra."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

from smrlc_jax import config  # noqa: E402
from smrlc_jax.cli import main  # noqa: E402
from smrlc_jax.plants import mjx as pmjx  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "data" / "models"
EXPERIMENTS = ROOT / "data" / "experiments"
UR5 = MODELS / "ur5.urdf"

UR5_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
UR5_MASS = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)  # kg, ROS universal_robot ur5 (README)
UR5_EFFORT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # N·m, the URDF's <limit effort>
UR5_DH = [  # (d, a, α) m, m, rad: Universal Robots' published standard DH parameters of the UR5
    (0.089159, 0.0, np.pi / 2),
    (0.0, -0.425, 0.0),
    (0.0, -0.39225, 0.0),
    (0.10915, 0.0, np.pi / 2),
    (0.09465, 0.0, -np.pi / 2),
    (0.0823, 0.0, 0.0),
]
DH_ATOL = 1e-9  # m: the URDF's flange against the DH chain (float64, C engine)
C_ENGINE_RTOL = 1e-12  # the adapted model against the original one (same C engine)
PIN_RTOL = 1e-10  # the plant's M, C q̇ + G and G against Pinocchio's (float64), relative to max|·|


def _ur5():
    return pmjx.make_mjx_plant(UR5, actuators="motors")


def _dh_flange(q):
    """Position (3,) of DH frame {6} (the tool flange) in the DH base frame."""
    T = np.eye(4)
    for (d, a, al), qi in zip(UR5_DH, q, strict=True):
        c, s, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
        T = T @ np.array(
            [[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return T[:3, 3]


# --- the UR5 URDF ------------------------------------------------------------------------------


def test_ur5_urdf_compiles_with_its_joints_masses_and_effort_limits():
    plant = _ur5()
    info = pmjx.describe(plant)
    m = info.mj_model
    assert plant.joint_names == UR5_JOINTS and plant.joint_units == ("rad",) * 6
    # base_link (fixed to the world) and ee_link (massless, fixed) are fused by MuJoCo
    assert info.body_names == (
        "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
        "wrist_3_link",
    )  # fmt: skip
    np.testing.assert_allclose(m.body_mass[1:], UR5_MASS, rtol=1e-12)
    assert info.effort_limit == UR5_EFFORT
    assert m.nu == 6 and np.all(m.actuator_gear[:, 0] == 1) and not np.any(m.jnt_limited)
    assert not np.any(m.jnt_actfrclimited) and not np.any(m.actuator_forcelimited)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    notes = "\n".join(info.notes)
    for part in (
        "the model has no actuators: added one plain motor of gear 1 per joint (6)",
        "joint limits removed",
        "elbow_joint [-3.14159, 3.14159]",
        "F_c = 0 assumed",
        "torque limits from the model (150, 150, 150, 28, 28, 28)",
        "site 'end_effector' added at the origin of the tip link 'ee_link'",
    ):
        assert part in notes, notes


def test_ur5_urdf_flange_is_the_published_dh_chain():
    """The end-effector site (the URDF's ee_link) at random q is UR's DH frame {6}, turned by π
    about z (the ROS base_link faces the other way from UR's base frame)."""
    info = pmjx.describe(_ur5())
    m, d = info.mj_model, mujoco.MjData(info.mj_model)
    for q in np.random.default_rng(0).uniform(-np.pi, np.pi, (8, 6)):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(
            d.site_xpos[info.site], np.diag([-1.0, -1.0, 1.0]) @ _dh_flange(q), atol=DH_ATOL
        )


def test_ur5_config_loads_with_the_model_torque_limits(capsys):
    cfg = config.load(EXPERIMENTS / "ur5_joint_mjx.toml")
    assert cfg.experiment.plant is _ur5()
    assert cfg.experiment.torque_limit == UR5_EFFORT
    assert cfg.resolved["experiment"]["actuators"] == "motors"
    assert cfg.resolved["controller"]["torque_limit"] == list(UR5_EFFORT)
    own = tomllib.loads((EXPERIMENTS / "ur5_joint_mjx.toml").read_text())
    own["controller"]["torque_limit"] = 100.0  # the config's own limit wins
    cfg2 = config.from_dict(own, base_dir=EXPERIMENTS)
    assert cfg2.experiment.torque_limit == (100.0,) * 6
    # the reference stays inside the URDF's joint ranges
    info = pmjx.describe(cfg.experiment.plant)
    from smrlc_jax import trajectory

    ref = trajectory.reference(cfg.experiment.path, cfg.experiment.plant, cfg.experiment.dt)
    lo, hi = (np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi]) * s
              for s in (1, -1))  # fmt: skip
    assert np.all(ref.q > lo) and np.all(ref.q < hi)
    assert info.kinematics is None and cfg.experiment.plant.forward_kinematics is not None


# --- actuators = "motors" on MJCF models --------------------------------------------------------

_ARM6 = (MODELS / "arm6.xml").read_text()


def _arm6_with_servos():
    """arm6.xml with joints 1-3 driven by position servos (a gear and a force range on j2) and
    joints 4-6 by no actuator at all."""
    xml = _ARM6
    old = xml[xml.index("<actuator>") : xml.index("</actuator>")]
    new = (
        '<actuator><position name="s1" joint="j1" kp="500"/>'
        '<position name="s2" joint="j2" kp="800" gear="2" forcelimited="true" forcerange="-40 40"/>'
        '<velocity name="s3" joint="j3" kv="10"/>'
    )
    return xml.replace(old, new)


def test_motors_replace_position_servos_and_fill_undriven_joints():
    xml = _arm6_with_servos()
    with pytest.raises(
        pmjx.MJCFError, match=r"actuator 's1' is not a plain motor.*actuators = \"motors\""
    ):
        pmjx.make_mjx_plant(xml)
    plant = pmjx.make_mjx_plant(xml, actuators="motors")
    info = pmjx.describe(plant)
    m = info.mj_model
    assert m.nu == 6 and all(
        pmjx._name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) == j for a, j in enumerate(plant.joint_names)
    )
    assert np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_NONE)
    assert np.all(m.actuator_gear[:, 0] == 1) and np.all(m.actuator_gainprm[:, 0] == 1)
    notes = "\n".join(info.notes)
    assert "replaced the model's actuators ['s1 (position servo)', 's2 (position servo)', " in notes
    assert "'s3 (velocity servo)']" in notes
    assert "torque limits for some joints only (['j2'])" in notes  # 2 × 40 N·m, not used
    assert info.effort_limit is None
    # the same robot: mj_forward of the adapted model with ctrl = u is arm6.xml's
    ref = mujoco.MjModel.from_xml_string(_ARM6)
    d, dr = mujoco.MjData(m), mujoco.MjData(ref)
    rng = np.random.default_rng(1)
    for _ in range(4):
        q, qd, u = rng.uniform(-2, 2, (3, 6))
        for mm, dd in ((m, d), (ref, dr)):
            dd.qpos[:], dd.qvel[:], dd.ctrl[:] = q, qd, u
            mujoco.mj_forward(mm, dd)
        np.testing.assert_allclose(d.qacc, dr.qacc, rtol=C_ENGINE_RTOL, atol=1e-12)


_BARE = """<mujoco model="bare"><compiler angle="radian" autolimits="true"/>
  <worldbody><geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="l1" pos="0 0 0.5"><joint name="a" axis="0 1 0" range="-1 1" frictionloss="0.7"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
      <body name="l2" pos="0.3 0 0"><joint name="b" type="slide" axis="1 0 0" range="0 0.2"
          actuatorfrcrange="-30 30"/>
        <geom type="box" size="0.05 0.05 0.05" mass="0.5"/></body></body></worldbody></mujoco>"""


def test_motors_on_a_model_without_actuators_with_limits_contacts_and_frictionloss():
    with pytest.raises(pmjx.MJCFError, match="joint 'a' is not driven by any actuator"):
        pmjx.make_mjx_plant(_BARE)
    plant = pmjx.make_mjx_plant(_BARE, actuators="motors")
    info = pmjx.describe(plant)
    m = info.mj_model
    assert plant.joint_units == ("rad", "m") and m.nu == 2 and not info.has_constraints
    assert not np.any(m.jnt_limited) and not np.any(m.dof_frictionloss)
    p = plant.default_params()
    np.testing.assert_allclose(np.asarray(p.Fc), [0.7, 0.0])
    assert float(p.v_s) == pytest.approx(pmjx.DEFAULT_V_S)
    notes = "\n".join(info.notes)
    assert "the model has no actuators: added one plain motor of gear 1 per joint (2)" in notes
    assert "a [-1, 1], b [0, 0.2]" in notes and "contacts disabled" in notes
    assert "frictionloss (0.7, 0) moved to the smooth Coulomb friction F_c" in notes
    assert "v_s = 0.01 (assumed)" in notes
    assert "torque limits for some joints only (['b'])" in notes and info.effort_limit is None
    assert info.site < 0 and plant.forward_kinematics is None  # MJCF: no site is added


# --- refusals ---------------------------------------------------------------------------------


def _urdf(joints: str, links: str = "", extra_link: str = "") -> str:
    inertial = '<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'  # fmt: skip
    return (
        f'<robot name="r"><link name="base"/><link name="l1">{inertial}{extra_link}</link>'
        f"{links}{joints}</robot>"
    )


_HINGE = (
    '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>'
    '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="5" velocity="1"/></joint>'
)


def _tetrahedron_stl(path: Path) -> None:
    """A binary STL of a 0.1 m tetrahedron (a mesh MuJoCo reads)."""
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], np.float32)
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    body = b"".join(
        np.zeros(3, np.float32).tobytes() + v[list(f)].tobytes() + b"\0\0" for f in faces
    )
    path.write_bytes(b"\0" * 80 + np.uint32(len(faces)).tobytes() + body)


def test_urdf_meshes_mujoco_cannot_read_are_dropped_with_a_note(tmp_path):
    (tmp_path / "meshes").mkdir()  # a ROS package: <package>/meshes beside the URDF's folder
    _tetrahedron_stl(tmp_path / "meshes" / "tet.stl")
    collision = (
        '<collision><geometry><mesh filename="package://r/meshes/tet.stl"/></geometry></collision>'
        '<collision><geometry><mesh filename="package://r/meshes/missing.stl"/></geometry></collision>'
        '<collision><geometry><mesh filename="package://r/meshes/arm.dae"/></geometry></collision>'
        '<visual><geometry><mesh filename="package://r/meshes/arm.dae"/></geometry></visual>'
    )
    (tmp_path / "urdf").mkdir()
    path = tmp_path / "urdf" / "r.urdf"
    path.write_text(_urdf(_HINGE, extra_link=collision))
    plant = pmjx.make_mjx_plant(path, actuators="motors")
    info = pmjx.describe(plant)
    notes = "\n".join(info.notes)
    assert "dropped meshes MuJoCo cannot read (the dynamics use the links' <inertial>)" in notes
    assert "missing.stl (file missing; 1 geom)" in notes
    assert "arm.dae (format .dae not read by MuJoCo; 1 geom)" in notes
    assert "tet.stl" not in notes and info.mj_model.ngeom == 1  # the STL is kept
    assert "contacts disabled" in notes and info.effort_limit == (5.0,)


@pytest.mark.parametrize(
    "text,message",
    [
        ("<robot name='r'><link name='l1'></robot>", "is not a valid MuJoCo model"),
        (
            _urdf(_HINGE.replace('link="l1"', 'link="l9"')),
            "is not a valid MuJoCo model",
        ),
        (
            _urdf(
                '<joint name="float" type="floating"><parent link="base"/><child link="l1"/></joint>'
            ),
            "joint 'float' is a free joint",
        ),
        (
            _urdf(_HINGE).replace(
                'ixx="0.01" iyy="0.01" izz="0.01"', 'ixx="0.01" iyy="0.01" izz="0.5"'
            ),
            'balanceinertia="true"',
        ),
    ],
)
def test_bad_urdf_is_refused_with_the_file_and_the_reason(tmp_path, text, message):
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(pmjx.MJCFError) as err:
        pmjx.make_mjx_plant(path, actuators="motors")
    assert message in str(err.value) and str(path.resolve()) in str(err.value)


def test_urdf_without_actuators_motors_is_refused_with_the_hint():
    with pytest.raises(pmjx.MJCFError) as err:
        pmjx.make_mjx_plant(UR5)
    assert "joint 'shoulder_pan_joint' is not driven by any actuator" in str(err.value)
    assert 'set [experiment].actuators = "motors"' in str(err.value)
    with pytest.raises(
        pmjx.MJCFError, match=r"actuators = 'servos'; allowed: \['model', 'motors'\]"
    ):
        pmjx.make_mjx_plant(UR5, actuators="servos")


@pytest.mark.parametrize(
    "change,message",
    [
        ({"model": "../models/missing.urdf"}, "URDF file"),
        (
            {"actuators": "servos"},
            "[experiment].actuators = 'servos'; allowed: ['model', 'motors']",
        ),
        ({"actuators": "model"}, "joint 'shoulder_pan_joint' is not driven by any actuator"),
        ({"model": "BAD"}, "is not a valid MuJoCo model"),
    ],
)
def test_bad_urdf_config_exits_2_and_writes_nothing(tmp_path, capsys, change, message):
    tomli_w = pytest.importorskip("tomli_w")
    raw = tomllib.loads((EXPERIMENTS / "ur5_joint_mjx.toml").read_text())
    raw["experiment"]["model"] = str(UR5)
    if change.get("model") == "BAD":
        (tmp_path / "bad.urdf").write_text("<robot name='r'><link name='a'/><joint/></robot>")
        change = {"model": str(tmp_path / "bad.urdf")}
    elif "model" in change:
        change = {"model": str(EXPERIMENTS / change["model"])}
    raw["experiment"].update(change)
    path = tmp_path / "c.toml"
    path.write_text(tomli_w.dumps(raw))
    out = tmp_path / "out"
    assert main(["simulate", "--config", str(path), "--out", str(out / "o.json")]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


# --- the CLI on the UR5 (slow: an MJX closed loop of 6 joints compiles for about a minute) --------

TINY = {  # 3 periods of 1 s at 1 kHz, one substep, 10 shape functions, smaller motions
    "experiment": {"periods": 3},
    "timing": {"dt": 0.001, "substeps": 1},
    "trajectory": {"T": 1.0, "amplitude": [0.1, 0.08, 0.1, 0.1, 0.1, 0.1]},
    "learning": {"N": 10, "kernel_slope": 10.0, "kernel_span": 0.2},
}


def _tiny_ur5(tmp_path, **sections) -> Path:
    tomli_w = pytest.importorskip("tomli_w")
    raw = tomllib.loads((EXPERIMENTS / "ur5_joint_mjx.toml").read_text())
    raw["experiment"]["model"] = str(UR5)
    for changes in (TINY, sections):
        for sec, table in changes.items():
            raw.setdefault(sec, {}).update(table)
    path = tmp_path / "ur5_tiny.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


@pytest.mark.slow
def test_cli_simulate_on_the_ur5(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(pmjx, "_NOTED", set())  # the notes print once per plant and process
    cfg = _tiny_ur5(tmp_path)
    out = tmp_path / "sim.json"
    assert (
        main(["simulate", "--config", str(cfg), "--out", str(out), "--no-figures", "--quiet"]) == 0
    )
    assert "note: ur5.urdf: the model has no actuators" in capsys.readouterr().err
    rec = json.loads(out.read_text())
    assert rec["config"]["controller"]["torque_limit"] == list(UR5_EFFORT)
    e = np.asarray(rec["per_period"]["max_abs_error"])
    assert e.shape == (3, 6) and np.all(np.isfinite(e)) and not rec["diverged"]
    assert np.all(e < 0.01), e  # rad: it tracks
    u = np.asarray(rec["per_period"]["max_abs_torque"])
    assert np.all(u <= np.asarray(UR5_EFFORT) + 1e-6)


@pytest.mark.slow
def test_cli_sweep_on_the_ur5(tmp_path):
    cfg = _tiny_ur5(tmp_path, experiment={"periods": 2})
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(
        f'[sweep]\nexperiment = "{cfg}"\nsamples = 4\nseed = 0\n'
        '[montecarlo.plant]\nbody_mass = { dist = "lognormal", median = 1.0, sigma = 0.1 }\n'
        "[montecarlo.torque_noise]\nstd = [0.1, 0.1, 0.1, 0.05, 0.05, 0.01]\n"
    )
    out = tmp_path / "sweep"
    argv = ["sweep", "--config", str(sweep), "--out", str(out), "--quiet", "--cpu-devices", "1"]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 4, summary.keys()


@pytest.mark.slow
def test_cli_tune_on_the_ur5(tmp_path):
    """Tuning on the UR5 URDF through its closed-form chain plant (plants/chain.py, the same
    model and parameters): the gradient through the MJX loop compiles for about 13 minutes on 2
    busy cores, the chain plant's in a fraction of that (simulate and sweep above run MJX)."""
    tomli_w = pytest.importorskip("tomli_w")
    cfg = _tiny_ur5(  # one 0.5 s period, learning every step: the gradient's program is the
        # smallest
        tmp_path,
        experiment={"periods": 1, "plant": "chain"},
        timing={"a": 1},
        trajectory={"T": 0.5},
        learning={"N": 5, "kernel_slope": 20.0, "kernel_span": 0.1},
    )
    raw = {
        "tune": {
            "experiment": str(cfg),
            "loss": "simulated",
            "steps": 2,
            "gains": {"free": ["K", "K_L"]},
            "batch": {"train": 1, "heldout": 0},  # the experiment's one plant
            "surrogate": {"delta_start": 0.05, "delta_end": 0.01, "anneal": 0.3},
            "optimizer": {"learning_rate": 0.1, "patience": 0},
            "baseline": {"random_search": False},
        }
    }
    path = tmp_path / "tune.toml"
    path.write_text(tomli_w.dumps(raw))
    out = tmp_path / "tuned"
    assert main(["tune", "--config", str(path), "--out", str(out), "--quiet"]) == 0
    history = json.loads((out / "history.json").read_text())
    assert len(history) == 2 and all(np.isfinite(h["loss"]) for h in history)
    tuned = config.load(out / "tuned.toml")
    assert tuned.experiment.plant.name.startswith("chain")
    assert tuned.experiment.plant.joint_names == UR5_JOINTS
    assert tuned.experiment.torque_limit == UR5_EFFORT


@pytest.mark.slow  # 3 periods of 4 s at 1 kHz × 2 substeps of the 6-joint MJX arm
def test_smrlc_learns_on_the_ur5():
    """ur5_joint_mjx.toml with 4 s periods and 40 shape functions: the joints that carry the
    gravity load (shoulder lift, elbow, wrist 1) lower their max error period after period, to
    ≤ 0.3 of period 1's by period 3; no joint diverges or saturates."""
    from smrlc_jax.sim import simulate_jit

    raw = tomllib.loads((EXPERIMENTS / "ur5_joint_mjx.toml").read_text())
    raw["experiment"]["periods"] = 3
    raw["trajectory"]["T"] = 4.0
    raw["learning"]["N"] = 40
    cfg = config.from_dict(raw, base_dir=EXPERIMENTS)
    res = simulate_jit(cfg.experiment, cfg.gains, cfg.plant_params)
    e = np.asarray(res.metrics.max_abs_error)  # (P, 6)
    assert not bool(res.diverged)
    assert np.all(np.diff(e[:, 1:4], axis=0) < 0), e
    assert np.all(e[-1, 1:4] <= 0.3 * e[0, 1:4]), e[-1] / e[0]
    assert np.all(np.asarray(res.metrics.max_abs_torque) < 0.99 * np.asarray(UR5_EFFORT))


# --- M(q) and the bias forces against Pinocchio (the `check` extra) ---------------------------


@pytest.mark.slow  # M and the bias of the 6-joint MJX plant compile for 0.5-2 minutes on 2 cores
def test_ur5_dynamics_match_pinocchio_float64():
    """The plant's M(q), C(q, q̇) q̇ + G(q) and G(q) (MJX) against Pinocchio's CRBA, nonlinear
    effects and generalized gravity on the same URDF, at random states. G is the plant's bias at
    q̇ = 0 (what ``plant.gravity`` is for an MJX plant), from the same compiled program. Measured:
    about 3e-15 relative (max |Δ| / max |·| over the states)."""
    pin = pytest.importorskip(
        "pinocchio", reason="Pinocchio is not installed: pip install -e '.[check]'"
    )
    plant = _ur5()
    model = pin.buildModelFromUrdf(str(UR5))
    data = model.createData()
    assert tuple(model.names)[1:] == plant.joint_names
    rng = np.random.default_rng(7)
    q = rng.uniform(-np.pi, np.pi, (6, 6))
    qd = rng.uniform(-2.0, 2.0, (6, 6))
    with jax.enable_x64(True):
        p = plant.default_params()
        f = jax.jit(jax.vmap(lambda q, qd: (plant.mass_matrix(p, q), plant.bias(p, q, qd))))
        M, bias = (np.asarray(x) for x in f(jnp.asarray(q), jnp.asarray(qd)))
        _, G = (np.asarray(x) for x in f(jnp.asarray(q), jnp.zeros_like(jnp.asarray(qd))))
    worst = {}
    for i in range(len(q)):
        upper = pin.crba(model, data, q[i]).copy()  # the upper triangle
        want = dict(
            M=np.triu(upper) + np.triu(upper, 1).T,
            bias=pin.nonLinearEffects(model, data, q[i], qd[i]).copy(),
            G=pin.computeGeneralizedGravity(model, data, q[i]).copy(),
        )
        for k, got in (("M", M[i]), ("bias", bias[i]), ("G", G[i])):
            rel = np.max(np.abs(got - want[k])) / np.max(np.abs(want[k]))
            worst[k] = max(worst.get(k, 0.0), rel)
    assert all(v < PIN_RTOL for v in worst.values()), worst


def test_urdf_velocity_limits_bound_paths_from_data(tmp_path):
    """A URDF's <limit velocity> (which MuJoCo's compiled model drops) is the plant's
    velocity_limit, on the MJX and the chain plant alike, and the default speed limit of a path
    from data: a path too fast for it is refused naming the model's limit; v_max overrides."""
    from smrlc_jax import paths
    from smrlc_jax.plants.chain import make_chain_plant
    from smrlc_jax.validate import ConfigError

    want = (3.15, 3.15, 3.15, 3.2, 3.2, 3.2)  # data/models/ur5.urdf
    assert _ur5().velocity_limit == want
    plant = make_chain_plant(UR5, actuators="motors")
    assert plant.velocity_limit == want
    t = np.linspace(0.0, 2.0, 17)
    q = 0.6 * np.sin(2 * np.pi * t / 2.0)[:, None] * np.ones(6)  # peak 0.6·π ≈ 1.9 rad/s
    slow = _csv_rows(tmp_path / "slow.csv", plant.joint_names, t, q)
    spline, resolved = paths.from_table("joint_csv", {"file": slow.name}, plant, tmp_path)
    assert "v_max" not in resolved  # the model's limit is not written into the config
    assert dict(spline.info)["velocity_limit_from_model"] == list(want)
    fast = _csv_rows(tmp_path / "fast.csv", plant.joint_names, t, 3 * q)  # ≈ 5.7 rad/s
    with pytest.raises(ConfigError, match=r"above its limit 3\.15 rad/s \(the model.s velocity limit\); slow the path"):
        paths.from_table("joint_csv", {"file": fast.name}, plant, tmp_path)
    paths.from_table("joint_csv", {"file": fast.name, "v_max": 10.0}, plant, tmp_path)


def _csv_rows(file, names, t, q):
    rows = ["t," + ",".join(names)]
    rows += [",".join(repr(float(x)) for x in (ti, *qi)) for ti, qi in zip(t, q, strict=True)]
    file.write_text("\n".join(rows) + "\n")
    return file

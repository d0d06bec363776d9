"""MJX plant: against the analytic plants, MuJoCo's C engine and the PUMA 560 DH table; traced
parameters; gradients of a closed-loop rollout against finite differences; the 6-DOF arm learns;
bad models are rejected with a message naming the element. Needs the [mjx] extra."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

from smrlc_jax import config  # noqa: E402
from smrlc_jax.plants import PLANAR2, PLANTS, RTZ  # noqa: E402
from smrlc_jax.plants import mjx as pmjx  # noqa: E402
from smrlc_jax.plants.integrate import step  # noqa: E402
from smrlc_jax.sim import simulate, simulate_jit  # noqa: E402
from tests.conftest import SMALL, small_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "data" / "models"
EXPERIMENTS = ROOT / "data" / "experiments"

ANALYTIC_RTOL_F64 = 1e-10  # MJX against the closed forms (M, C q̇ + G, q̈, one Δt): float64; the
# R-θ-Z model's carriage and stage carry 2e-12 kg m² of inertia that J(R) lacks (5e-12 relative)
ANALYTIC_ATOL_F64 = 1e-10  # same, absolute, in SI units of each quantity
C_ENGINE_RTOL_F64 = 1e-9  # MJX against mj_forward / mj_step on the same model (float64)
C_ENGINE_ATOL_F64 = 1e-9
DH_ATOL_F64 = 1e-11  # arm6.xml against the PUMA 560 DH table evaluated in NumPy (float64)
SKEW_ATOL_F64 = 1e-10  # Ṁ − 2C skew-symmetric (Condition 2), N·m·s, float64
CLOSED_LOOP_RTOL_F64 = 1e-7  # per-period errors, MJX against analytic plant, float64
GRAD_FD_RTOL_F64 = 1e-5  # ∇ of a closed-loop loss against central differences, float64
FD_STEP = 1e-5  # relative step of the finite differences


def _plant(name):
    return pmjx.make_mjx_plant(MODELS / f"{name}.xml")


def _states(n_dof, n=8, seed=0, slides=()):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.5, 1.5, (n, n_dof))
    for j in slides:
        q[:, j] = rng.uniform(0.1, 0.6, n)
    qd = rng.uniform(-2.0, 2.0, (n, n_dof))
    u = rng.uniform(-20.0, 20.0, (n, n_dof))
    return q, qd, u


def _close(a, b, rtol, atol, what):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol, err_msg=what)


# --- against the analytic plants -------------------------------------------------------------


@pytest.mark.parametrize("name,analytic,slides", [("rtz", RTZ, (1,)), ("planar2", PLANAR2, ())])
def test_matches_analytic_plant_float64(name, analytic, slides):
    """M(q), C q̇ + G, Christoffel C, friction, q̈ and one ZOH interval (Δt = 1 ms, 4 substeps)."""
    plant = _plant(name)
    with jax.enable_x64(True):
        p, pa = plant.default_params(), analytic.default_params()
        q, qd, u = (jnp.asarray(x) for x in _states(plant.n_dof, slides=slides))

        def quantities(pl, pp, q, qd, u):
            return dict(
                M=pl.mass_matrix(pp, q),
                bias=pl.bias(pp, q, qd),
                C=pl.coriolis(pp, q, qd),
                G=pl.gravity(pp, q),
                f=pl.friction(pp, qd),
                qdd=pl.acceleration(pp, q, qd, u),
                step=jnp.concatenate(step(pl, pp, q, qd, u, 1e-3, 4)),
            )

        got = jax.jit(jax.vmap(lambda *x: quantities(plant, p, *x)))(q, qd, u)
        want = jax.vmap(lambda *x: quantities(analytic, pa, *x))(q, qd, u)
    for k in want:
        _close(got[k], want[k], ANALYTIC_RTOL_F64, ANALYTIC_ATOL_F64, k)


def test_mjx_rtz_circle_matches_analytic_closed_loop_float64():
    """The conftest circle (3 periods) on both plants: the same per-period errors and torques."""
    with jax.enable_x64(True):
        ana = small_config(experiment={"dtype": "float64"})
        mj = _load("rtz_circle_mjx", small=True, experiment={"dtype": "float64"})
        ra = simulate_jit(ana.experiment, ana.gains, ana.plant_params)
        rm = simulate_jit(mj.experiment, mj.gains, mj.plant_params)
    assert mj.experiment.plant.name == "mjx:rtz"
    for k in ("max_abs_error", "rms_error", "rms_s", "max_abs_torque", "ee_max_error"):
        _close(getattr(rm.metrics, k), getattr(ra.metrics, k), CLOSED_LOOP_RTOL_F64, 1e-12, k)


# --- against MuJoCo's C engine ---------------------------------------------------------------


def _full_m(m, d):
    M = np.zeros((m.nv, m.nv))
    if hasattr(d, "qM"):  # mujoco 3.x
        mujoco.mj_fullM(m, M, d.qM)
    else:  # mujoco 4.x
        mujoco.mj_fullM(m, d, M)
    return M


@pytest.mark.parametrize("name", ["rtz", "planar2", "arm6"])
def test_matches_c_engine_float64(name):
    """mj_forward's M, qfrc_bias and qacc and one mj_step (the model's timestep) on the same state,
    with ctrl = u and the plant's smooth Coulomb force as qfrc_applied."""
    plant = _plant(name)
    info = pmjx.describe(plant)
    m = info.mj_model
    d = mujoco.MjData(m)
    qs, qds, us = _states(plant.n_dof, n=4, seed=3, slides=(1,) if name == "rtz" else ())
    with jax.enable_x64(True):
        p = plant.default_params()
        M_j = jax.jit(plant.mass_matrix)
        b_j = jax.jit(plant.bias)
        a_j = jax.jit(plant.acceleration)
        s_j = jax.jit(lambda p, q, qd, u: step(plant, p, q, qd, u, m.opt.timestep, 1))
        for q, qd, u in zip(qs, qds, us, strict=True):
            d.qpos[:], d.qvel[:] = q, qd
            d.ctrl[:] = u[info.joint_of_actuator]
            d.qfrc_applied[:] = -np.asarray(p.Fc) * np.tanh(qd / float(p.v_s))
            mujoco.mj_forward(m, d)
            args = (jnp.asarray(q), jnp.asarray(qd))
            _close(M_j(p, args[0]), _full_m(m, d), C_ENGINE_RTOL_F64, C_ENGINE_ATOL_F64, "M")
            _close(b_j(p, *args), d.qfrc_bias, C_ENGINE_RTOL_F64, C_ENGINE_ATOL_F64, "bias")
            qacc = a_j(p, *args, jnp.asarray(u))
            _close(qacc, d.qacc, C_ENGINE_RTOL_F64, C_ENGINE_ATOL_F64, "qacc")
            q1, qd1 = s_j(p, *args, jnp.asarray(u))
            mujoco.mj_step(m, d)
            _close(q1, d.qpos, C_ENGINE_RTOL_F64, C_ENGINE_ATOL_F64, "mj_step qpos")
            _close(qd1, d.qvel, C_ENGINE_RTOL_F64, C_ENGINE_ATOL_F64, "mj_step qvel")


# --- the 6-DOF arm against its published parameters ------------------------------------------

PUMA_DH = [  # (d, a, α), Corke's Puma560 (standard DH), data/models/README.md
    (0.672, 0.0, np.pi / 2),
    (0.0, 0.4318, 0.0),
    (0.15005, 0.0203, -np.pi / 2),
    (0.4318, 0.0, np.pi / 2),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.0, 0.0),
]
PUMA_MASS = [0.001, 17.4, 4.8, 0.82, 0.34, 0.09]
PUMA_COM = [
    (0, 0, 0),
    (-0.3638, 0.006, 0.2275),
    (-0.0203, -0.0141, 0.070),
    (0, 0.019, 0),
    (0, 0, 0),
    (0, 0, 0.032),
]
PUMA_INERTIA = [
    (0.175, 0.35, 0.175),
    (0.13, 0.524, 0.539),
    (0.066, 0.086, 0.020),
    (1.8e-3, 1.3e-3, 1.8e-3),
    (0.3e-3, 0.4e-3, 0.3e-3),
    (0.15e-3, 0.15e-3, 0.04e-3),
]
PUMA_ARMATURE = [0.784, 2.325, 0.5769, 0.1908, 0.1707, 0.1941]


def _puma_dh(q):
    """M(q), G(q), wrist-centre position from the DH table: Σ m Jvᵀ Jv + Jωᵀ R I Rᵀ Jω + armature."""
    T, frames = np.eye(4), [np.eye(4)]
    for (d, a, al), qi in zip(PUMA_DH, q, strict=True):
        c, s, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
        T = T @ np.array(
            [[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d], [0, 0, 0, 1]]
        )
        frames.append(T)
    M, G, g = np.diag(PUMA_ARMATURE), np.zeros(6), np.array([0.0, 0.0, -9.81])
    for i in range(6):
        R, o = frames[i + 1][:3, :3], frames[i + 1][:3, 3]
        pc = o + R @ np.asarray(PUMA_COM[i])
        Jv, Jw = np.zeros((3, 6)), np.zeros((3, 6))
        for j in range(i + 1):
            z, oj = frames[j][:3, 2], frames[j][:3, 3]
            Jv[:, j], Jw[:, j] = np.cross(z, pc - oj), z
        M = M + PUMA_MASS[i] * Jv.T @ Jv + Jw.T @ R @ np.diag(PUMA_INERTIA[i]) @ R.T @ Jw
        G = G - PUMA_MASS[i] * Jv.T @ g
    return M, G, frames[-1][:3, 3]


def test_arm6_matches_puma560_dh_table_float64():
    plant = _plant("arm6")
    qs = np.random.default_rng(4).uniform(-np.pi, np.pi, (6, 6))
    with jax.enable_x64(True):
        p = plant.default_params()
        f = jax.jit(
            jax.vmap(
                lambda q: (plant.mass_matrix(p, q), plant.gravity(p, q), plant.forward_kinematics(q))
            )
        )
        M, G, x = f(jnp.asarray(qs))
    for i, q in enumerate(qs):
        M_ref, G_ref, x_ref = _puma_dh(q)
        _close(M[i], M_ref, 0, DH_ATOL_F64, "M")
        _close(G[i], G_ref, 0, DH_ATOL_F64, "G")
        _close(x[i], x_ref, 0, DH_ATOL_F64, "wrist centre")
    assert plant.joint_units == ("rad",) * 6 and plant.inverse_kinematics is None


def test_condition2_skew_symmetry_arm6_float64():
    """Ṁ − 2C is skew-symmetric for the Christoffel C of the MJX arm (Condition 2)."""
    plant = _plant("arm6")
    q, qd, _ = _states(6, n=4, seed=5)
    with jax.enable_x64(True):
        p = plant.default_params()

        def N(q, qd):
            Mdot = jax.jvp(lambda x: plant.mass_matrix(p, x), (q,), (qd,))[1]
            return Mdot - 2 * plant.coriolis(p, q, qd)

        Ns = jax.jit(jax.vmap(N))(jnp.asarray(q), jnp.asarray(qd))
    np.testing.assert_allclose(Ns + jnp.swapaxes(Ns, 1, 2), 0.0, atol=SKEW_ATOL_F64)


# --- parameters are traced -------------------------------------------------------------------


def test_parameters_are_traced_not_baked_in():
    """One compilation serves every parameter value; vmap over masses equals a Python loop."""
    plant = _plant("rtz")
    with jax.enable_x64(True):
        p = plant.default_params()
        q, qd, u = jnp.array([0.2, 0.4, 0.1]), jnp.array([0.3, -0.2, 0.1]), jnp.array([1.0, 2, 50])
        acc = jax.jit(plant.acceleration)
        M = jax.jit(plant.mass_matrix)
        a0, M0 = acc(p, q, qd, u), M(p, q)
        heavy = p._replace(body_mass=p.body_mass.at[3].add(1.0))  # M4 + 1 kg
        np.testing.assert_allclose(M(heavy, q) - M0, np.diag([q[1] ** 2, 1.0, 1.0]), atol=1e-12)
        # gear × 2 doubles the response to u; b and F_c reach q̈ through the traced values
        zero = jnp.zeros(3)
        d0 = acc(p, q, qd, u) - acc(p, q, qd, zero)
        g2 = p._replace(gear=2 * p.gear)
        np.testing.assert_allclose(acc(g2, q, qd, u) - acc(g2, q, qd, zero), 2 * d0, rtol=1e-12)
        no_friction = p._replace(b=0 * p.b, Fc=0 * p.Fc)
        friction_acc = acc(p, q, qd, zero) - acc(no_friction, q, qd, zero)
        np.testing.assert_allclose(
            friction_acc, -np.linalg.solve(M0, plant.friction(p, qd)), rtol=1e-10
        )
        assert acc._cache_size() == 1 and M._cache_size() == 1
        masses = jnp.linspace(3.0, 5.0, 4)
        batch = jax.vmap(lambda m4: acc(p._replace(body_mass=p.body_mass.at[3].set(m4)), q, qd, u))
        loop = [acc(p._replace(body_mass=p.body_mass.at[3].set(m4)), q, qd, u) for m4 in masses]
        np.testing.assert_allclose(batch(masses), np.stack(loop), rtol=1e-12)
    assert not np.allclose(a0, acc(heavy, q, qd, u))


# --- gradients of a closed-loop rollout ------------------------------------------------------


def test_grad_of_closed_loop_rollout_matches_finite_differences_float64():
    """d(loss)/d(K scale) and d(loss)/d(M4) through a short SMRLC rollout on the MJX plant.

    One 0.5 s period at 500 Hz, boundary-layer reaching (a smooth loop); loss = Σ rms e."""
    cfg = _load(
        "rtz_circle_mjx",
        experiment={"periods": 1, "dtype": "float64"},
        timing={"dt": 0.002, "substeps": 1},
        trajectory={"T": 0.5, "v_max": 1.6},
        learning={"N": 10, "kernel_slope": 8.0, "kernel_span": 0.25},
        controller={"reaching": "boundary"},
    )
    with jax.enable_x64(True):
        exp, gains, p = cfg.experiment, cfg.gains, cfg.plant_params

        def loss(x):
            kscale, m4 = x[0], x[1]
            g = gains._replace(K=gains.K * kscale)
            pp = p._replace(body_mass=jnp.asarray(p.body_mass).at[3].set(m4))
            return jnp.sum(simulate(exp, g, pp).metrics.rms_error)

        x0 = jnp.array([1.0, 4.0])
        grad = jax.jit(jax.grad(loss))(x0)
        f = jax.jit(loss)
        fd = []
        for i in range(2):
            h = FD_STEP * x0[i]
            e = jnp.zeros(2).at[i].set(h)
            fd.append((f(x0 + e) - f(x0 - e)) / (2 * h))
    assert np.all(np.abs(np.asarray(grad)) > 0)
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=GRAD_FD_RTOL_F64)


# --- the 6-DOF arm learns (Conclusion 7) -----------------------------------------------------


def test_arm6_learns_with_the_same_shape_functions_on_every_joint():
    """SMRLC on the PUMA arm (arm6_joint_mjx.toml shortened to 4 s periods at 500 Hz): every
    joint's per-period max error falls period after period, to ≤ 0.7 of period 1's by period 4."""
    cfg = _load(
        "arm6_joint_mjx",
        experiment={"periods": 4},
        timing={"dt": 0.002, "substeps": 1},
        trajectory={"T": 4.0},
        learning={"N": 40},
    )
    res = simulate_jit(cfg.experiment, cfg.gains, cfg.plant_params)
    e = np.asarray(res.metrics.max_abs_error)  # (P, 6)
    assert not bool(res.diverged)
    assert np.all(np.diff(e, axis=0) < 0), e
    assert np.all(e[-1] <= 0.7 * e[0]), e[-1] / e[0]


# --- bad input -------------------------------------------------------------------------------

_RTZ_XML = (MODELS / "rtz.xml").read_text()


@pytest.mark.parametrize(
    "edits,message",
    [
        ([('<motor name="Z" joint="Z" gear="1"/>', "")], "joint 'Z' is not driven by any actuator"),
        (
            [('<joint name="theta" type="hinge"', '<joint name="theta" type="ball"')],
            "joint 'theta' is a ball joint",
        ),
        (
            [
                (
                    "<worldbody>",
                    '<worldbody><body name="base"><freejoint name="float"/>'
                    '<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body>',
                )
            ],
            "joint 'float' is a free joint",
        ),
        (
            [
                ('<flag contact="disable"', '<flag contact="enable"'),
                ('contype="0" conaffinity="0"', 'contype="1" conaffinity="1"'),
            ],
            "contacts are enabled (geom 'floor' can collide)",
        ),
        ([('damping="20"', 'damping="20" limited="true" range="0 1"')], "joint 'R' has limits"),
        ([('damping="60"', 'damping="60" frictionloss="15"')], "frictionloss = 15"),
        ([('damping="60"', 'damping="60" stiffness="10"')], "joint 'Z' has a spring"),
        (
            [('<motor name="R" joint="R" gear="1"/>', '<position name="R" joint="R" kp="10"/>')],
            "actuator 'R' is not a plain motor",
        ),
        (
            [('<motor name="R" joint="R" gear="1"/>', '<motor name="R" joint="theta"/>')],
            "joint 'theta' is driven by two actuators",
        ),
        ([('data="1.5 8 15"', 'data="1.5 8"')], "has 2 values; give one per joint"),
        ([('data="rtz"', 'data="planar2"')], "kinematics 'planar2' is for joints"),
        ([("<worldbody>", "<worldbody><bogus/>")], "is not a valid MuJoCo model"),
    ],
)
def test_bad_models_are_rejected_naming_the_element(edits, message):
    """Each edit of rtz.xml breaks one rule; the message names the element and the fix."""
    xml = _RTZ_XML
    for old, new in edits:
        assert old in xml
        xml = xml.replace(old, new, 1)
    with pytest.raises(pmjx.MJCFError) as err:
        pmjx.make_mjx_plant(xml)
    assert message in str(err.value)


_DROP_XML = """<mujoco model="drop"><option timestep="0.001"/>
  <worldbody><geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="box"><joint name="z" type="slide" axis="0 0 1"/>
      <geom type="box" size="0.1 0.1 0.1" mass="2"/></body></worldbody>
  <actuator><motor joint="z"/></actuator></mujoco>"""
CONTACT_ATOL = 1e-4  # m/s²: MJX's constraint solver against the C engine's, on a resting box


def test_constraints_only_when_allowed_and_then_through_mjx_forward():
    """A box on a floor: rejected by default; with allow_constraints its q̈ is MuJoCo's (the
    contact holds it up), and above the floor it falls at g."""
    with pytest.raises(pmjx.MJCFError, match="contacts are enabled"):
        pmjx.make_mjx_plant(_DROP_XML)
    plant = pmjx.make_mjx_plant(_DROP_XML, allow_constraints=True)
    assert pmjx.describe(plant).has_constraints
    m = pmjx.describe(plant).mj_model
    d = mujoco.MjData(m)
    p = plant.default_params()
    acc = jax.jit(plant.acceleration)
    for z, expect in ((1.0, -9.81), (0.099, None)):
        d.qpos[:] = z
        mujoco.mj_forward(m, d)
        got = float(acc(p, jnp.array([z]), jnp.zeros(1), jnp.zeros(1))[0])
        np.testing.assert_allclose(got, d.qacc[0], atol=CONTACT_ATOL)
        if expect is not None:
            np.testing.assert_allclose(got, expect, rtol=1e-6)
    assert abs(d.qacc[0]) < 1.0  # resting on the floor


def test_missing_file_and_malformed_xml(tmp_path):
    with pytest.raises(pmjx.MJCFError, match="does not exist"):
        pmjx.make_mjx_plant(tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(pmjx.MJCFError, match="is not a valid MuJoCo model"):
        pmjx.make_mjx_plant(bad)
    with pytest.raises(pmjx.MJCFError, match=r"\[experiment\].model is missing"):
        pmjx.plant_from_config({"plant": "mjx"}, base_dir=tmp_path)
    with pytest.raises(pmjx.MJCFError, match=r"\[experiment\].model: .*does not exist"):
        pmjx.plant_from_config({"model": "nope.xml"}, base_dir=tmp_path)


def test_same_model_gives_the_same_plant():
    assert _plant("rtz") is _plant("rtz")
    assert _plant("rtz") is pmjx.make_mjx_plant(str(MODELS / "rtz.xml"))
    assert pmjx.describe(_plant("rtz")).joint_names == ("theta", "R", "Z")


# --- experiment files through the config ----------------------------------------------------


def _load(name, small=False, **sections):
    """An MJX experiment file as a ``Config``, with conftest's SMALL (if ``small``) and then
    ``sections`` merged per table.

    With the config's own plant = 'mjx' support, that path; before it, the plant from
    ``plant_from_config`` registered under its name for the load (the rest is the same code).
    """
    raw = tomllib.loads((EXPERIMENTS / f"{name}.toml").read_text())
    for changes in (SMALL if small else {}, sections):
        for sec, table in changes.items():
            raw.setdefault(sec, {}).update(table)
    if _CONFIG_HAS_MJX:
        return config.from_dict(raw, name=name, base_dir=EXPERIMENTS)
    ex = raw["experiment"]
    plant = pmjx.plant_from_config(ex, base_dir=EXPERIMENTS)
    for k in pmjx.CONFIG_KEYS:
        ex.pop(k, None)
    ex["plant"] = plant.name
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(PLANTS, plant.name, plant)
        return config.from_dict(copy.deepcopy(raw), name=name)


_CONFIG_HAS_MJX = "model" in config.SECTIONS["experiment"]


@pytest.mark.skipif(not _CONFIG_HAS_MJX, reason="config.py does not read [experiment].model yet")
@pytest.mark.parametrize(
    "name,joints",
    [("rtz_circle_mjx", 3), ("planar2_circle_mjx", 2), ("arm6_joint_mjx", 6)],
)
def test_experiment_files_load_through_config(name, joints):
    cfg = config.load(EXPERIMENTS / f"{name}.toml")
    assert cfg.experiment.plant.n_dof == joints
    assert cfg.experiment.plant is pmjx.plant_from_config(
        {"model": f"../models/{name.split('_')[0]}.xml"}, base_dir=EXPERIMENTS
    )
    assert cfg.resolved["experiment"]["model"].endswith(f"{name.split('_')[0]}.xml")


@pytest.mark.skipif(not _CONFIG_HAS_MJX, reason="config.py does not read [experiment].model yet")
@pytest.mark.parametrize(
    "change,message",
    [
        ({"model": "../models/missing.xml"}, "does not exist"),
        ({"model": "../models/README.md"}, "is not a valid MuJoCo model"),
        ({"q0": [0.0, 0.0, 0.0], "amplitude": [0.1, 0.1, 0.1]}, "q0 has 3 entries"),
    ],
)
def test_bad_mjx_config_exits_2(tmp_path, capsys, change, message):
    from smrlc_jax.cli import main

    raw = tomllib.loads((EXPERIMENTS / "arm6_joint_mjx.toml").read_text())
    raw["experiment"]["model"] = str(EXPERIMENTS / raw["experiment"]["model"])
    for k, v in change.items():
        sec = "experiment" if k == "model" else "trajectory"
        raw[sec][k] = str(EXPERIMENTS / v) if k == "model" else v
    tomli_w = pytest.importorskip("tomli_w")
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(raw))
    assert main(["simulate", "--config", str(path), "--out", str(tmp_path / "o.json")]) == 2
    assert message in capsys.readouterr().err

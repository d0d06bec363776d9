"""MJX plant: against the analytic plants, MuJoCo's C engine and the PUMA 560 DH table; traced
parameters; gradients of a closed-loop rollout against finite differences; the 6-DOF arm learns;
bad models are rejected with a message naming the element. Needs the [mjx] extra."""

from __future__ import annotations

import copy
import functools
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
C_ENGINE_RTOL_F64 = 1e-10  # MJX against mj_forward / mj_step on the same model (float64)
C_ENGINE_ATOL_F64 = 1e-10
DH_ATOL_F64 = 1e-11  # arm6.xml against the PUMA 560 DH table evaluated in NumPy (float64)
SKEW_ATOL_F64 = 1e-10  # Ṁ − 2C skew-symmetric (Condition 2), N·m·s, float64
CLOSED_LOOP_RTOL_F64 = 1e-7  # per-period errors, MJX against analytic plant, float64
GRAD_FD_RTOL_F64 = 1e-7  # ∇ of a closed-loop loss against central differences, float64
FD_STEP = 1e-5  # relative step of the finite differences


def _plant(name):
    return pmjx.make_mjx_plant(MODELS / f"{name}.xml")


N_STATES = 8  # states per check (one shape: one compilation per model for all checks)


def _states(n_dof, n=N_STATES, seed=0, slides=()):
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


ZOH_SUBSTEPS = 4


def _quantities(pl, p, q, qd, u, h):
    """Everything the plant interface gives at one state (float64); zoh: (q, q̇) after one
    control interval of ZOH_SUBSTEPS substeps of h (the model's timestep) with u held."""
    out = dict(
        M=pl.mass_matrix(p, q),
        bias=pl.bias(p, q, qd),  # C q̇ + G; gravity(p, q) is bias(p, q, 0) in the MJX plant
        f=pl.friction(p, qd),
        qdd=pl.acceleration(p, q, qd, u),
        zoh=jnp.concatenate(step(pl, p, q, qd, u, ZOH_SUBSTEPS * h, ZOH_SUBSTEPS)),
    )
    if pl.forward_kinematics is not None:
        out["x"] = pl.forward_kinematics(q)
    return out


@functools.cache
def _compiled(name):
    """(plant, jitted vmap of ``_quantities`` over states) for a model: one compilation shared
    by the tests against the analytic plants, the C engine and the DH table."""
    plant = _plant(name)
    h = float(pmjx.describe(plant).mj_model.opt.timestep)
    with jax.enable_x64(True):
        f = jax.jit(jax.vmap(lambda p, *x: _quantities(plant, p, *x, h), in_axes=(None, 0, 0, 0)))
    return plant, f


def _evaluate(name, states):
    plant, f = _compiled(name)
    with jax.enable_x64(True):
        p = plant.default_params()
        return jax.tree_util.tree_map(np.asarray, f(p, *(jnp.asarray(x) for x in states)))


@pytest.mark.parametrize(
    "name,analytic,slides",
    [("rtz", RTZ, (1,)), pytest.param("planar2", PLANAR2, (), marks=pytest.mark.slow)],
)  # planar2: its own MJX program (~6 s of CPU); the C engine checks it in the default suite
def test_matches_analytic_plant_float64(name, analytic, slides):
    """M(q), C q̇ + G, friction, q̈, the end effector and one ZOH interval (Δt = 1 ms in 4
    substeps) at random states."""
    states = _states(analytic.n_dof, slides=slides)
    got = _evaluate(name, states)
    with jax.enable_x64(True):
        pa = analytic.default_params()
        want = jax.vmap(lambda *x: _quantities(analytic, pa, *x, 2.5e-4))(  # Δt = 1 ms
            *(jnp.asarray(x) for x in states)
        )
    for k in want:
        _close(got[k], want[k], ANALYTIC_RTOL_F64, ANALYTIC_ATOL_F64, k)


@pytest.mark.slow  # ~14 s of CPU; the plant's quantities and one ZOH interval are checked above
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


def test_mjx_programs_compile_without_cpu_fusion_emitters():
    """MJX plants name their CPU compiler options (fusion emitters off); simulate_jit uses them
    on the CPU, analytic plants keep the plain jit (no compilation: the choice only)."""
    from smrlc_jax.compile_options import plant_compiler_options

    mj = _load("rtz_circle_mjx", small=True, experiment={"dtype": "float64", "periods": 1})
    ana = small_config()
    assert plant_compiler_options(ana.experiment.plant) is None
    assert simulate_jit.jit_for(ana.experiment) is simulate_jit._plain
    assert plant_compiler_options(mj.experiment.plant, "gpu") is None
    assert plant_compiler_options(mj.experiment.plant, "cpu") == {
        "xla_cpu_use_fusion_emitters": False
    }
    assert simulate_jit.jit_for(mj.experiment) is not simulate_jit._plain


@pytest.mark.slow  # three compilations of an MJX closed loop
def test_mjx_programs_with_and_without_cpu_options_agree():
    """With and without the CPU compiler options, and inside a user's own jax.jit (where JAX
    allows no options), the float64 results agree."""
    mj = _load("rtz_circle_mjx", small=True, experiment={"dtype": "float64", "periods": 1})
    with jax.enable_x64(True):
        args = (mj.experiment, mj.gains, mj.plant_params)
        with_opts = simulate_jit(*args).metrics
        plain = jax.jit(simulate, static_argnums=0)(*args).metrics
        nested = jax.jit(lambda g: simulate_jit(mj.experiment, g, mj.plant_params))(mj.gains)
    for k in ("max_abs_error", "rms_error", "rms_s", "max_abs_torque"):
        _close(getattr(with_opts, k), getattr(plain, k), 1e-12, 1e-15, k)
        _close(getattr(nested.metrics, k), getattr(plain, k), 1e-12, 1e-15, k)


# --- against MuJoCo's C engine ---------------------------------------------------------------


def _full_m(m, d):
    M = np.zeros((m.nv, m.nv))
    if hasattr(d, "qM"):  # mujoco 3.x
        mujoco.mj_fullM(m, M, d.qM)
    else:  # mujoco 4.x
        mujoco.mj_fullM(m, d, M)
    return M


@pytest.mark.parametrize(
    "name",
    # planar2 (~16 s of CPU, its MJX program) and arm6 (a minute to compile): slow suite
    [
        "rtz",
        pytest.param("planar2", marks=pytest.mark.slow),
        pytest.param("arm6", marks=pytest.mark.slow),
    ],
)
def test_matches_c_engine_float64(name):
    """mj_forward's M, qfrc_bias, qacc and site, and one control interval as ZOH_SUBSTEPS
    mj_steps of the model's timestep, on the same states, with ctrl = u and the plant's smooth
    Coulomb force as qfrc_applied."""
    plant, _ = _compiled(name)
    info = pmjx.describe(plant)
    m = info.mj_model
    d = mujoco.MjData(m)
    states = _states(plant.n_dof, seed=3, slides=(1,) if name == "rtz" else ())
    got = _evaluate(name, states)
    with jax.enable_x64(True):
        Fc, v_s = (np.asarray(x) for x in plant.default_params()[4:6])

    def coulomb(d):
        d.qfrc_applied[:] = -Fc * np.tanh(d.qvel / v_s)

    for i, (q, qd, u) in enumerate(zip(*states, strict=True)):
        d.qpos[:], d.qvel[:] = q, qd
        d.ctrl[:] = u[info.joint_of_actuator]
        coulomb(d)
        mujoco.mj_forward(m, d)
        want = dict(M=_full_m(m, d), bias=d.qfrc_bias.copy(), qdd=d.qacc.copy())
        if info.site >= 0:
            want["x"] = d.site_xpos[info.site][: got["x"].shape[1]].copy()
        for _ in range(ZOH_SUBSTEPS):  # u held, the friction of the current velocity
            coulomb(d)
            mujoco.mj_step(m, d)
        want["zoh"] = np.concatenate([d.qpos, d.qvel])
        for k, v in want.items():
            _close(got[k][i], v, C_ENGINE_RTOL_F64, C_ENGINE_ATOL_F64, k)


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


@pytest.mark.slow  # the 6-DOF MJX program (~8 s of CPU)
def test_arm6_matches_puma560_dh_table_float64():
    """M(q), G(q) and the wrist centre at random q (its own small program: M, the bias at q̇ = 0
    and the site, a third of the compilation of ``_quantities``)."""
    qs = np.random.default_rng(4).uniform(-np.pi, np.pi, (N_STATES, 6))
    plant = _plant("arm6")
    with jax.enable_x64(True):
        p = plant.default_params()
        f = jax.jit(
            jax.vmap(
                lambda q: dict(
                    M=plant.mass_matrix(p, q),
                    bias=plant.bias(p, q, jnp.zeros_like(q)),
                    x=plant.forward_kinematics(q),
                )
            )
        )
        got = jax.tree_util.tree_map(np.asarray, f(jnp.asarray(qs)))
    for i, q in enumerate(qs):
        M_ref, G_ref, x_ref = _puma_dh(q)
        _close(got["M"][i], M_ref, 0, DH_ATOL_F64, "M")
        _close(got["bias"][i], G_ref, 0, DH_ATOL_F64, "G (the bias at q̇ = 0)")
        _close(got["x"][i], x_ref, 0, DH_ATOL_F64, "wrist centre")
    assert plant.joint_units == ("rad",) * 6 and plant.inverse_kinematics is None


@pytest.mark.slow  # the Christoffel C by autodiff through MJX compiles for minutes
@pytest.mark.parametrize("name,analytic", [("rtz", RTZ), ("planar2", PLANAR2), ("arm6", None)])
def test_christoffel_coriolis_float64(name, analytic):
    """C from MJX's M(q) by autodiff: equals the closed form, and Ṁ − 2C is skew (Condition 2)."""
    plant = _plant(name)
    q, qd, _ = _states(plant.n_dof, seed=5, slides=(1,) if name == "rtz" else ())
    with jax.enable_x64(True):
        p = plant.default_params()
        q, qd = jnp.asarray(q), jnp.asarray(qd)

        def N(q, qd):
            Mdot = jax.jvp(lambda x: plant.mass_matrix(p, x), (q,), (qd,))[1]
            C = plant.coriolis(p, q, qd)
            return Mdot - 2 * C, C

        Ns, C = jax.jit(jax.vmap(N))(q, qd)
        if analytic is not None:
            pa = analytic.default_params()
            C_ref = jax.vmap(lambda a, b: analytic.coriolis(pa, a, b))(q, qd)
            _close(C, C_ref, ANALYTIC_RTOL_F64, ANALYTIC_ATOL_F64, "C")
    np.testing.assert_allclose(Ns + jnp.swapaxes(Ns, 1, 2), 0.0, atol=SKEW_ATOL_F64)


# --- parameters are traced -------------------------------------------------------------------


@pytest.mark.slow  # ~7 s of CPU; the closed loop above checks the MJX plant numerically
def test_parameters_are_traced_not_baked_in():
    """New masses, gear, damping and Coulomb levels reach M and q̈ with no recompilation; vmap
    over the mass equals a Python loop."""
    plant, f = _compiled("rtz")
    with jax.enable_x64(True):
        q, qd, u = (jnp.asarray(x) for x in _states(3, slides=(1,)))
        p = plant.default_params()
        base, base0 = f(p, q, qd, u), f(p, q, qd, 0 * u)
        compiled = f._cache_size()
        heavy = p._replace(body_mass=p.body_mass.at[3].add(1.0))  # M4 + 1 kg: J, m_R, m_Z + 1
        dM = f(heavy, q, qd, u)["M"] - base["M"]
        np.testing.assert_allclose(
            dM,
            jax.vmap(jnp.diag)(jnp.stack([q[:, 1] ** 2, 1 + 0 * q[:, 1], 1 + 0 * q[:, 1]], axis=1)),
            atol=1e-12,
        )
        g2 = p._replace(gear=2 * p.gear)  # twice the joint force per unit of u
        np.testing.assert_allclose(
            f(g2, q, qd, u)["qdd"] - f(g2, q, qd, 0 * u)["qdd"],
            2 * (base["qdd"] - base0["qdd"]),
            rtol=1e-10,
        )
        frictionless = f(p._replace(b=0 * p.b, Fc=0 * p.Fc), q, qd, 0 * u)["qdd"]
        np.testing.assert_allclose(
            base0["qdd"] - frictionless,
            -jnp.linalg.solve(base["M"], base["f"][..., None])[..., 0],
            rtol=1e-10,
        )
        assert f._cache_size() == compiled
        masses = jnp.linspace(3.0, 5.0, 4)
        with_m4 = lambda m4: p._replace(body_mass=p.body_mass.at[3].set(m4))
        batch = jax.jit(jax.vmap(lambda m4: plant.acceleration(with_m4(m4), q[0], qd[0], u[0])))
        loop = [f(with_m4(m4), q, qd, u)["qdd"][0] for m4 in masses]
        np.testing.assert_allclose(batch(masses), np.stack(loop), rtol=1e-12)


# --- gradients of a closed-loop rollout ------------------------------------------------------


@pytest.mark.slow  # ~17 s of CPU (float64 MJX step and its VJP); test_sim checks the loop's gradient
def test_grad_of_one_plant_step_matches_finite_differences_float64():
    """d/d(u scale) and d/d(M4) of a weighted sum of (q, q̇) after one step of the MJX plant
    (one substep of the model's timestep) at random states: the small version of the
    closed-loop gradient check below (four substeps compile five times longer)."""
    plant = _plant("rtz")
    h = float(pmjx.describe(plant).mj_model.opt.timestep)
    q, qd, u = _states(3, seed=6, slides=(1,))
    with jax.enable_x64(True):
        p = plant.default_params()
        q, qd, u = jnp.asarray(q), jnp.asarray(qd), jnp.asarray(u)
        w = jnp.arange(1.0, 7.0)

        def loss(x):
            pp = p._replace(body_mass=jnp.asarray(p.body_mass).at[3].set(x[1]))
            one = lambda a, b, c: w @ jnp.concatenate(step(plant, pp, a, b, x[0] * c, h, 1))
            return jnp.sum(jax.vmap(one)(q, qd, u))

        x0 = jnp.array([1.0, 4.0])
        f = jax.jit(jax.value_and_grad(loss))
        grad = f(x0)[1]
        fd = []
        for i in range(2):
            e = jnp.zeros(2).at[i].set(FD_STEP * x0[i])
            fd.append((f(x0 + e)[0] - f(x0 - e)[0]) / (2 * FD_STEP * x0[i]))
    assert np.all(np.abs(np.asarray(grad)) > 0)
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=GRAD_FD_RTOL_F64)


@pytest.mark.slow  # a minute and a half to compile; the one-step gradient above is the quick one
def test_grad_of_closed_loop_rollout_matches_finite_differences_float64():
    """d(loss)/d(K scale) and d(loss)/d(M4) through a short SMRLC rollout on the MJX plant.

    One 0.5 s period at 500 Hz, boundary-layer reaching (a smooth loop); loss = Σ rms e."""
    cfg = _load(
        "rtz_circle_mjx",
        experiment={"periods": 1, "dtype": "float64"},
        timing={"dt": 0.002, "substeps": 1, "a": 1},  # a = 1: half the code of a = 5 to compile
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
        f = jax.jit(jax.value_and_grad(loss))  # one compilation: the values serve the FD too
        grad = f(x0)[1]
        fd = []
        for i in range(2):
            h = FD_STEP * x0[i]
            e = jnp.zeros(2).at[i].set(h)
            fd.append((f(x0 + e)[0] - f(x0 - e)[0]) / (2 * h))
    assert np.all(np.abs(np.asarray(grad)) > 0)
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=GRAD_FD_RTOL_F64)


# --- the 6-DOF arm learns (Conclusion 7) -----------------------------------------------------


@pytest.mark.slow  # 4 periods of 2000 steps of the 6-DOF arm: a minute and a half
def test_arm6_learns_with_the_same_shape_functions_on_every_joint():
    """SMRLC on the PUMA arm (arm6_joint_mjx.toml shortened to 4 s periods at 500 Hz): every
    joint's per-period max error falls period after period, to ≤ 0.6 of period 1's by period 4."""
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
    assert np.all(e[-1] <= 0.6 * e[0]), e[-1] / e[0]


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


@pytest.mark.slow  # MJX forward with its constraint solver: a program of its own (~6 s of CPU)
def test_constraints_only_when_allowed_and_then_through_mjx_forward():
    """A box on a floor: rejected by default; with allow_constraints its q̈ is MuJoCo's: free
    fall above the floor, pushed back up when it sinks in."""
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
    assert d.qacc[0] > 0  # 1 mm into the floor: the contact pushes the box back up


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
        ({"q0": [0.0, 0.0, 0.0], "amplitude": [0.1, 0.1, 0.1]}, "trajectory gives 3 joints, plant"),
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

"""Chain plant (``plants/chain.py``): M(q), the bias, G and q̈ against MuJoCo's C engine and MJX
to 1e-12 in float64, against the closed-form R-θ-Z and two-link plants; M symmetric positive
definite; float32 against float64; a closed loop against the MJX plant; the fused kernel
against XLA; the config's plant = 'chain'; bad models refused naming the joint. Needs the
[mjx] extra."""

from __future__ import annotations

import dataclasses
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
from smrlc_jax.compile_options import plant_compiler_options  # noqa: E402
from smrlc_jax.plants import PLANAR2, RTZ, chain  # noqa: E402
from smrlc_jax.plants import mjx as pmjx  # noqa: E402
from smrlc_jax.sim import simulate_jit  # noqa: E402
from tests.conftest import SMALL  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "data" / "models"
EXPERIMENTS = ROOT / "data" / "experiments"
FILES = {
    "rtz": ("rtz.xml", {}),
    "planar2": ("planar2.xml", {}),
    "arm6": ("arm6.xml", {}),
    "ur5": ("ur5.urdf", {"actuators": "motors"}),
}

# Every case the shipped models do not exercise: a tilted hinge axis with its anchor off the
# body origin, a tilted slide, joint references (qpos0 ≠ 0), rotated inertial frames, a body
# welded between two links and one welded to the world (dropped), the site on a welded body, a
# gear ≠ 1, a gain ≠ 1 and a control range (clamped by the C engine at |u| > 5), gravity off-axis.
_ODD_XML = """<mujoco model="odd">
  <compiler angle="radian" autolimits="false"/>
  <option gravity="0.5 -1 -9.81"><flag contact="disable"/></option>
  <default><joint limited="false"/></default>
  <custom><numeric name="smrlc_coulomb" data="0.1 0.2 0.05"/></custom>
  <worldbody>
    <body name="base" pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
      <body name="side" pos="0 0.3 0">
        <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
      </body>
      <body name="l1" pos="0.05 0 0.1" quat="0.8 0.2 -0.1 0.4">
        <joint name="a" type="hinge" axis="0.3 0.5 0.8" pos="0.02 -0.03 0.04" ref="0.3"
               damping="0.2" armature="0.05"/>
        <inertial pos="0.1 0.02 -0.03" quat="0.7 0.3 0.2 0.1" mass="1.3"
                  diaginertia="0.03 0.02 0.015"/>
        <body name="w1" pos="0.2 0.05 0" quat="0.6 0 0.8 0">
          <inertial pos="0.01 0 0.02" mass="0.4" diaginertia="0.004 0.003 0.002"/>
          <body name="l2" pos="0.1 0 0.05">
            <joint name="b" type="slide" axis="1 0.2 -0.3" ref="0.1" damping="1"/>
            <inertial pos="0 0.05 0" quat="0.5 0.5 0.5 0.5" mass="0.8"
                      diaginertia="0.01 0.008 0.006"/>
            <body name="l3" pos="0 0.1 0.1" euler="0.3 0.2 0.1">
              <joint name="c" type="hinge" axis="0 1 0" pos="0 0 0.05"/>
              <inertial pos="0.05 0 0" mass="0.5" diaginertia="0.002 0.003 0.004"/>
              <body name="tool" pos="0.1 0 0" quat="0.9 0 0 0.3">
                <inertial pos="0 0 0.01" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
                <site name="end_effector" pos="0.02 0.01 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="a" gear="2"/>
    <general joint="b" gear="1" gainprm="1.5"/>
    <motor joint="c" gear="0.5" ctrllimited="true" ctrlrange="-5 5"/>
  </actuator>
</mujoco>"""
FILES["odd"] = (_ODD_XML, {})

TOL_F64 = 1e-12  # float64, per quantity: |Δ| ≤ TOL_F64 · max |reference| (SI units)
F32_TOL = 1e-4  # float32 against float64, per quantity, same form (measured: 2e-6 on arm6)
CLOSED_LOOP_RTOL_F64 = 1e-9  # per-period metrics, chain against MJX plant, float64
FUSED_F64_RTOL = 1e-10  # the fused kernel against vmap(simulate), float64 (tests/test_fused.py)
N_STATES = 8


def _plant(name):
    file, kw = FILES[name]
    return chain.make_chain_plant(file if file.startswith("<") else MODELS / file, **kw)


def _states(plant, n=N_STATES, seed=0):
    """Random (q, q̇, u), each (n, n_dof): hinges in (−π, π) rad, slides in (0.1, 0.6) m."""
    rng = np.random.default_rng(seed)
    d = plant.n_dof
    slide = np.asarray(plant.joint_units) == "m"
    q = np.where(slide, rng.uniform(0.1, 0.6, (n, d)), rng.uniform(-np.pi, np.pi, (n, d)))
    return q, rng.uniform(-2.0, 2.0, (n, d)), rng.uniform(-20.0, 20.0, (n, d))


def _quantities(pl, p, q, qd, u):
    out = dict(
        M=pl.mass_matrix(p, q),
        bias=pl.bias(p, q, qd),
        G=pl.gravity(p, q),
        f=pl.friction(p, qd),
        qdd=pl.acceleration(p, q, qd, u),
    )
    if pl.forward_kinematics is not None:
        out["x"] = pl.forward_kinematics(q)
    return out


@functools.cache
def _compiled(name, dtype="float64"):
    """A jitted vmap of ``_quantities`` over states, the parameters an argument (one
    compilation per model and dtype for every check)."""
    plant = _plant(name)
    f = jax.vmap(lambda p, *x: _quantities(plant, p, *x), in_axes=(None, 0, 0, 0))
    return plant, jax.jit(f, compiler_options=plant_compiler_options(plant))


def _evaluate(name, states, params=None, dtype="float64"):
    plant, f = _compiled(name, dtype)
    with jax.enable_x64(dtype == "float64"):
        p = plant.default_params() if params is None else params
        cast = lambda x: jnp.asarray(x, dtype)
        out = f(jax.tree_util.tree_map(cast, p), *(cast(x) for x in states))
        return jax.tree_util.tree_map(np.asarray, out)


@functools.cache
def _default_results(name):
    """(states, float64 results) at the default parameters, shared by the checks below."""
    states = _states(_plant(name))
    return states, _evaluate(name, states)


def _close(got, want, tol, what):
    got, want = np.asarray(got), np.asarray(want)
    scale = max(float(np.max(np.abs(want))), 1e-300)
    err = float(np.max(np.abs(got - want)))
    assert err <= tol * scale, f"{what}: max |Δ| = {err:.3g}, {err / scale:.3g} of max |ref|"


def _full_m(m, d):
    M = np.zeros((m.nv, m.nv))
    if hasattr(d, "qM"):  # mujoco 3.x before 3.3
        mujoco.mj_fullM(m, M, d.qM)
    else:
        mujoco.mj_fullM(m, d, M)
    return M


def _c_engine(plant, states):
    """MuJoCo's mj_forward on the same states: M, qfrc_bias, G (qfrc_bias at q̇ = 0), qacc
    (ctrl = u, the plant's smooth Coulomb force as qfrc_applied) and the end-effector site."""
    info = chain.describe(plant).info
    m = info.mj_model
    d = mujoco.MjData(m)
    with jax.enable_x64(True):
        p = plant.default_params()
        Fc, v_s = np.asarray(p.Fc), float(p.v_s)
    out = {k: [] for k in ("M", "bias", "G", "qdd", "x")}
    for q, qd, u in zip(*states, strict=True):
        d.qpos[:], d.qvel[:] = q, qd
        d.ctrl[:] = u[info.joint_of_actuator]
        d.qfrc_applied[:] = -Fc * np.tanh(qd / v_s)
        mujoco.mj_forward(m, d)
        out["M"].append(_full_m(m, d))
        out["bias"].append(d.qfrc_bias.copy())
        out["qdd"].append(d.qacc.copy())
        out["x"].append(d.site_xpos[info.site].copy() if info.site >= 0 else np.zeros(3))
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        out["G"].append(d.qfrc_bias.copy())
    return {k: np.stack(v) for k, v in out.items()}


# --- against MuJoCo's C engine and MJX --------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "rtz",
        "planar2",
        "odd",  # every geometric case of the chain code; the PUMA and the UR5 add only joints
        pytest.param("arm6", marks=pytest.mark.slow),
        pytest.param("ur5", marks=pytest.mark.slow),
    ],
)
def test_matches_c_engine_float64(name):
    """M(q), C q̇ + G, G, q̈ and the end-effector site against mj_forward at random states."""
    plant = _plant(name)
    states, got = _default_results(name)
    want = _c_engine(plant, states)
    keys = ["M", "bias", "G", "qdd"]
    if chain.describe(plant).info.kinematics is None and plant.forward_kinematics is not None:
        keys.append("x")  # the site's own position (rtz, planar2 borrow the analytic FK)
    for k in keys:
        _close(got[k], want[k], TOL_F64, k)


@pytest.mark.parametrize("name", ["rtz", "odd"])
def test_mass_matrix_symmetric_positive_definite(name):
    _, got = _default_results(name)
    M = got["M"]
    np.testing.assert_array_equal(M, np.swapaxes(M, 1, 2))  # CRBA fills both triangles alike
    assert np.all(np.linalg.eigvalsh(M) > 0)


@pytest.mark.parametrize(
    "name",
    # MJX compiles for a minute or more; the C engine tests above are the quick equivalent
    [pytest.param(n, marks=pytest.mark.slow) for n in ("rtz", "planar2", "arm6", "ur5")],
)
def test_matches_mjx_float64(name):
    """The same quantities from the MJX plant of the same model, same states."""
    from tests import test_mjx

    plant = _plant(name)
    states, got = _default_results(name)
    if name in ("rtz", "planar2"):
        want = test_mjx._evaluate(name, states)  # M, bias, f, qdd, x (its compiled function)
    else:
        file, kw = FILES[name]
        mj = pmjx.make_mjx_plant(MODELS / file, **kw)
        with jax.enable_x64(True):
            p = mj.default_params()
            f = jax.jit(
                jax.vmap(lambda *x: _quantities(mj, p, *x)),
                compiler_options=plant_compiler_options(mj),
            )
            want = jax.tree_util.tree_map(np.asarray, f(*(jnp.asarray(x) for x in states)))
    assert plant.default_params()._fields == pmjx.MJXParams._fields
    for k in ("M", "bias", "f", "qdd") + (("G",) if "G" in want else ()):
        _close(got[k], want[k], TOL_F64, k)


# --- against the closed-form plants ---------------------------------------------------------


def _no_tiny_inertias(p):
    """rtz.xml's carriage and stage carry 1e-12 kg m² (MuJoCo needs > 0) that the closed form
    lacks; the chain plant takes 0 (they are parameters), and then both are the same robot."""
    return p._replace(body_inertia=jnp.where(p.body_inertia < 1e-9, 0.0, p.body_inertia))


@pytest.mark.parametrize("name,analytic", [("rtz", RTZ), ("planar2", PLANAR2)])
def test_matches_closed_form_plants_float64(name, analytic):
    """M, C q̇ + G, G, f and q̈ of the chain of rtz.xml / planar2.xml against rtz.py /
    planar2.py; and 1 kg more on the Z stage (a traced parameter, no recompilation) against
    M4 + 1 in the closed form."""
    states, _ = _default_results(name)
    plant, f = _compiled(name)
    with jax.enable_x64(True):
        p = _no_tiny_inertias(plant.default_params())
        got = _evaluate(name, states, p)
        pa = analytic.default_params()
        ref = jax.jit(jax.vmap(lambda p, *x: _quantities(analytic, p, *x), in_axes=(None, 0, 0, 0)))
        on = lambda p: jax.tree_util.tree_map(np.asarray, ref(p, *(jnp.asarray(x) for x in states)))
        want = on(pa)
        for k in ("M", "bias", "G", "f", "qdd"):
            _close(got[k], want[k], TOL_F64, k)
        if name == "rtz":
            compiled = f._cache_size()
            heavy = _evaluate(name, states, p._replace(body_mass=p.body_mass.at[3].add(1.0)))
            want = on(pa._replace(M4=pa.M4 + 1.0))
            for k in ("M", "bias", "qdd"):
                _close(heavy[k], want[k], TOL_F64, f"{k} (M4 + 1 kg)")
            assert f._cache_size() == compiled


@pytest.mark.parametrize("name", ["planar2", pytest.param("arm6", marks=pytest.mark.slow)])
def test_float32_close_to_float64(name):
    """In float32, every quantity within F32_TOL of float64 (of its largest entry)."""
    states, want = _default_results(name)
    got = _evaluate(name, states, dtype="float32")
    for k in ("M", "bias", "G", "qdd", "x"):
        assert got[k].dtype == np.float32
        _close(got[k], want[k], F32_TOL, k)


@pytest.mark.slow  # a gradient of the 6-joint step: ~1 min to compile on 2 busy cores
def test_grad_of_one_step_matches_finite_differences_float64():
    """d/d(u scale) and d/d(link-2 mass) of a weighted sum of (q, q̇) after one 1 ms step (2
    substeps) of the PUMA's chain plant at random states, against central differences."""
    from smrlc_jax.plants.integrate import step

    plant = _plant("arm6")
    q, qd, u = _states(plant, n=4, seed=6)
    with jax.enable_x64(True):
        p = plant.default_params()
        q, qd, u = jnp.asarray(q), jnp.asarray(qd), jnp.asarray(u)
        w = jnp.arange(1.0, 13.0)

        def loss(x):
            pp = p._replace(body_mass=p.body_mass.at[1].set(x[1]))
            one = lambda a, b, c: w @ jnp.concatenate(step(plant, pp, a, b, x[0] * c, 1e-3, 2))
            return jnp.sum(jax.vmap(one)(q, qd, u))

        x0 = jnp.array([1.0, 17.4])
        f = jax.jit(jax.value_and_grad(loss), compiler_options=plant_compiler_options(plant))
        grad = np.asarray(f(x0)[1])
        fd = []
        for i in range(2):
            h = 1e-5 * x0[i]
            e = jnp.zeros(2).at[i].set(h)
            fd.append(float((f(x0 + e)[0] - f(x0 - e)[0]) / (2 * h)))
    assert np.all(np.abs(grad) > 0)
    np.testing.assert_allclose(grad, fd, rtol=1e-7)


# --- closed loop and the fused kernel ---------------------------------------------------------


def _load(name, plant=None, small=True, **sections):
    """An experiment file (with conftest's SMALL if ``small``, then ``sections``) as a
    ``Config``; ``plant`` replaces its [experiment].plant."""
    raw = tomllib.loads((EXPERIMENTS / f"{name}.toml").read_text())
    for changes in (SMALL if small else {}, sections):
        for sec, table in changes.items():
            raw.setdefault(sec, {}).update(table)
    if plant is not None:
        raw["experiment"]["plant"] = plant
    return config.from_dict(raw, name=name, base_dir=EXPERIMENTS)


def _assert_same_metrics(a, b, rtol):
    for k in ("max_abs_error", "rms_error", "rms_s", "max_abs_torque", "ee_max_error"):
        x, y = np.asarray(getattr(a.metrics, k)), np.asarray(getattr(b.metrics, k))
        np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=k)


def test_closed_loop_matches_closed_form_float64():
    """The conftest circle (3 periods of 1000 steps, SMRLC) on the chain of rtz.xml, its 1e-12
    kg m² zeroed, and on rtz.py (the conftest run): the same per-period errors and torques to
    rounding."""
    from tests.conftest import small_config

    with jax.enable_x64(True):
        ch = _load("rtz_circle_mjx", plant="chain", experiment={"dtype": "float64"})
        ana = small_config(experiment={"dtype": "float64"})
        # SMRLC uses no model: the nominal parameters are not passed (tests/test_mjx.py's run)
        rc = simulate_jit(ch.experiment, ch.gains, _no_tiny_inertias(ch.plant_params))
        ra = simulate_jit(ana.experiment, ana.gains, ana.plant_params)
    _assert_same_metrics(rc, ra, CLOSED_LOOP_RTOL_F64)
    assert not bool(rc.diverged)


@pytest.mark.slow  # the MJX closed loop: a minute or more to compile
def test_closed_loop_matches_mjx_float64():
    """The same circle on rtz.xml through the chain and the MJX plants: the same per-period
    errors and torques to rounding."""
    with jax.enable_x64(True):
        ch = _load("rtz_circle_mjx", plant="chain", experiment={"dtype": "float64"})
        mj = _load("rtz_circle_mjx", experiment={"dtype": "float64"})
        assert ch.experiment.plant is chain.from_mjx(mj.experiment.plant)
        rc = simulate_jit(ch.experiment, ch.gains, ch.plant_params)
        rm = simulate_jit(mj.experiment, mj.gains, mj.plant_params)
    _assert_same_metrics(rc, rm, CLOSED_LOOP_RTOL_F64)
    assert not bool(rc.diverged)


@pytest.mark.slow  # the kernel in interpret mode: ~10 s on 2 busy cores
def test_fused_kernel_matches_xla_float64():
    """The chain plant of rtz.xml in the fused kernel (interpret mode on a CPU) against
    vmap(simulate), a batch of 3 over the friction in blocks of 2, 2 periods."""
    from smrlc_jax.fused import check_supported, simulate_fused
    from tests.test_fused import BLOCK, _assert_close, _params, _reference

    cfg = _load("rtz_circle_mjx", plant="chain", experiment={"periods": 2})
    check_supported(cfg.experiment)
    with jax.enable_x64(True):
        exp = dataclasses.replace(cfg.experiment, dtype="float64")
        params = _params(cfg)
        ref = _reference(exp, cfg.gains, params, cfg.nominal_params)
        res = simulate_fused(exp, cfg.gains, params, cfg.nominal_params, block_size=BLOCK)
        _assert_close(res, ref, FUSED_F64_RTOL)


def _cross_lowering_available():
    from tests.test_fused import _cross_lowering_available as available

    return available()


@pytest.mark.slow  # lowering the 6-joint kernel: ~6 s on 2 busy cores
@pytest.mark.skipif(not _cross_lowering_available(), reason="needs a GPU or jaxlib ≤ 0.10.2")
def test_fused_kernel_of_the_puma_lowers_to_triton():
    """The kernel of arm6_joint_chain.toml lowers to Triton IR (cross-lowering for CUDA without
    a GPU: every primitive of the chain's per-joint code has a Triton rule)."""
    from smrlc_jax import fused
    from tests.test_fused import _params

    cfg = _load("arm6_joint_chain", small=False, experiment={"periods": 1})
    opt = fused.FusedOptions(block_size=128, interpret=False)
    lowered = fused._simulate_fused.trace(
        cfg.experiment, opt, cfg.gains, _params(cfg, 200), cfg.nominal_params, None, None, None
    ).lower(lowering_platforms=("cuda",))
    assert "triton" in lowered.as_text()


# --- loading: config, compiled models, bad models ------------------------------------------


def test_config_plant_chain():
    """arm6_joint_chain.toml is arm6_joint_mjx.toml on the chain plant of the same file; a URDF
    with actuators = 'motors' gets the model's effort limits as the torque limit."""
    cfg = config.load(EXPERIMENTS / "arm6_joint_chain.toml")
    assert cfg.experiment.plant is _plant("arm6")
    assert cfg.experiment.plant.name == "chain:arm6"
    assert cfg.resolved["experiment"]["plant"] == "chain"
    assert cfg.resolved["experiment"]["model"] == str(MODELS / "arm6.xml")
    mj = config.load(EXPERIMENTS / "arm6_joint_mjx.toml")
    assert all(np.array_equal(a, b) for a, b in zip(cfg.gains, mj.gains, strict=True))
    ur5 = chain.plant_from_config(
        {"model": "../models/ur5.urdf", "actuators": "motors"}, base_dir=EXPERIMENTS
    )
    assert ur5 is _plant("ur5")
    assert chain.describe(ur5).info.effort_limit == (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)


def test_compiled_model_gives_the_same_chain():
    """make_chain_plant of a compiled MjModel: the same links, joints and parameters as of its
    file; the same file gives the same plant object."""
    from_file = _plant("arm6")
    m = mujoco.MjModel.from_xml_path(str(MODELS / "arm6.xml"))
    from_model = chain.make_chain_plant(m)
    assert chain.describe(from_model).links == chain.describe(from_file).links
    assert from_model.joint_names == from_file.joint_names
    for a, b in zip(from_model.default_params(), from_file.default_params(), strict=True):
        np.testing.assert_array_equal(a, b)
    assert chain.make_chain_plant(str(MODELS / "arm6.xml")) is from_file


_TREE = """<mujoco model="tree"><option gravity="0 0 -9.81"/>
  <worldbody><body name="base"><joint name="j0" axis="0 0 1"/>
    <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
    <body name="left" pos="0.1 0 0"><joint name="jl" axis="0 1 0"/>
      <inertial pos="0.1 0 0" mass="1" diaginertia="1 1 1"/></body>
    <body name="right" pos="-0.1 0 0"><joint name="jr" axis="0 1 0"/>
      <inertial pos="-0.1 0 0" mass="1" diaginertia="1 1 1"/></body>
  </body></worldbody>
  <actuator><motor joint="j0"/><motor joint="jl"/><motor joint="jr"/></actuator></mujoco>"""
_TWO_JOINTS = """<mujoco model="two"><worldbody><body name="b">
    <joint name="ja" axis="0 0 1"/><joint name="jb" axis="0 1 0"/>
    <inertial pos="0.1 0 0" mass="1" diaginertia="1 1 1"/></body></worldbody>
  <actuator><motor joint="ja"/><motor joint="jb"/></actuator></mujoco>"""


@pytest.mark.parametrize(
    "xml,message",
    [
        (_TREE, "joint 'jr' hangs on joint 'j0', not on the previous joint 'jl'"),
        (_TWO_JOINTS, "body 'b' has 2 joints ['ja', 'jb']"),
        (
            (MODELS / "rtz.xml")
            .read_text()
            .replace('<joint name="theta" type="hinge"', '<joint name="theta" type="ball"'),
            "joint 'theta' is a ball joint",
        ),
    ],
)
def test_bad_models_are_refused_naming_the_joint(xml, message):
    with pytest.raises(chain.MJCFError) as err:
        chain.make_chain_plant(xml)
    assert message in str(err.value)


def test_constraints_are_for_the_mjx_plant():
    with pytest.raises(chain.MJCFError, match="allow_constraints = true is only for plant = 'mjx'"):
        chain.plant_from_config(
            {"model": "../models/rtz.xml", "allow_constraints": True}, base_dir=EXPERIMENTS
        )
    with pytest.raises(chain.MJCFError, match=r"\[experiment\].model is missing: plant = 'chain'"):
        chain.plant_from_config({}, base_dir=EXPERIMENTS)

"""The fused Pallas kernel (``smrlc_jax.fused``) against ``jax.vmap(simulate)``.

On a CPU the kernel runs in Pallas' interpret mode (the same kernel body, evaluated by XLA);
its Triton lowering is checked by lowering it for CUDA without a GPU (no compilation). On a GPU
the same tests run the Triton kernel.
Float64 runs agree to rounding (FUSED_F64_RTOL). Float32 runs do not agree to a few ulps: the
sgn reaching law turns last-bit differences (each compiler fuses multiply-adds differently)
into chattering that differs from step to step, so both float32 runs sit at the float32
distance from the float64 truth (FUSED_F32_RTOL, the tolerance the simulator's own float32
test uses against float64, with margin).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax.batching import DIST_RANKS
from smrlc_jax.disturbance import Disturbance, StribeckParams, with_stribeck
from smrlc_jax.fused import check_supported, default_interpret, simulate_fused
from smrlc_jax.plants import PLANTS
from smrlc_jax.sim import simulate
from tests.conftest import small_config

INTERPRET = default_interpret()  # CPU: interpret mode (XLA evaluates the kernel); GPU: Triton
# float64 kernel vs float64 simulate: rounding only (Triton and XLA contract FMAs differently,
# and the sgn chattering amplifies that, hence the looser bound on a GPU)
FUSED_F64_RTOL = 1e-10 if INTERPRET else 1e-8
FUSED_F32_RTOL = 1e-2  # float32 kernel vs float64 simulate (float32 simulate: ~4e-3 here)
BATCH = 3  # not a multiple of the block size: padding is exercised
BLOCK = 2  # two programs


def _params(cfg, batch=BATCH):
    """The plant batched over a friction scale (b and Fc per rollout, the rest shared)."""
    s = jnp.linspace(0.6, 1.4, batch)[:, None]
    p = cfg.plant_params
    return p._replace(b=jnp.asarray(p.b) * s, Fc=jnp.asarray(p.Fc) * s)


def _reference(exp, gains, params, nominal, gains_axis=None, nominal_axis=None, init=None):
    """``jax.vmap(simulate)`` over the batched leaves (axis 0) of the inputs."""
    base = exp.plant.default_params()
    p_axes = type(params)(
        *[0 if np.ndim(x) > np.ndim(y) else None for x, y in zip(params, base, strict=True)]
    )
    f = jax.vmap(
        lambda g, p, n, c: simulate(exp, g, p, n, init_coeffs=c),
        in_axes=(gains_axis, p_axes, nominal_axis, None if init is None else 0),
    )
    return jax.jit(f)(gains, params, nominal, init)


def _assert_close(res, ref, rtol, fields=None):
    for name in fields or ref.metrics._fields:
        np.testing.assert_allclose(
            np.asarray(getattr(res.metrics, name)),
            np.asarray(getattr(ref.metrics, name)),
            rtol=rtol,
            atol=0,
            err_msg=name,
        )
    np.testing.assert_array_equal(np.asarray(res.diverged), np.asarray(ref.diverged))


@pytest.fixture(scope="module")
def base():
    return small_config(experiment={"periods": 2})


@pytest.fixture(scope="module")
def ref64(base):
    with jax.enable_x64(True):
        exp = dataclasses.replace(base.experiment, dtype="float64")
        res = _reference(exp, base.gains, _params(base), base.nominal_params)
        return jax.tree_util.tree_map(np.asarray, res)


def test_float64_matches_simulate(base, ref64):
    with jax.enable_x64(True):
        exp = dataclasses.replace(base.experiment, dtype="float64")
        res = simulate_fused(exp, base.gains, _params(base), base.nominal_params, block_size=BLOCK)
        assert res.metrics.max_abs_error.shape == (BATCH, exp.periods, 3)
        assert res.coeffs.shape == ref64.coeffs.shape
        _assert_close(res, ref64, FUSED_F64_RTOL)
        scale = np.max(np.abs(ref64.coeffs))
        np.testing.assert_allclose(res.coeffs, ref64.coeffs, rtol=0, atol=FUSED_F64_RTOL * scale)


def test_float32_matches_simulate(base, ref64):
    res = simulate_fused(
        base.experiment, base.gains, _params(base), base.nominal_params, block_size=BLOCK
    )
    assert res.metrics.max_abs_error.dtype == jnp.float32
    _assert_close(res, ref64, FUSED_F32_RTOL)
    scale = np.max(np.abs(ref64.coeffs))
    np.testing.assert_allclose(res.coeffs, ref64.coeffs, rtol=0, atol=FUSED_F32_RTOL * scale)


VARIANTS = {
    # the model-based SMC with a batched nominal model
    "smc_literal": dict(
        sections=dict(experiment={"controller": "smc"}, controller={"smc_scaling": "literal"}),
        kernel={},
        batch_nominal=True,
        rtol=FUSED_F64_RTOL,
    ),
    # boundary layer, no delay, RK4, every robust-learning option, a torque limit, per-rollout
    # gains, initial coefficients, and the band written out (band_unroll) instead of looped over
    "smrlc_robust_rk4": dict(
        sections=dict(
            timing={"a": 2, "substeps": 1, "integrator": "rk4", "delay": False},
            learning={"leakage": 0.05, "dead_zone": 1e-3, "projection": 20.0, "lowpass_hz": 5.0},
            controller={"reaching": "boundary", "torque_limit": [20.0, 60.0, 120.0]},
        ),
        kernel=dict(band_unroll=16),
        batch_gains=True,
        init_coeffs=True,
        rtol=FUSED_F64_RTOL,
    ),
    "pd_a1": dict(
        sections=dict(experiment={"controller": "pd"}, timing={"a": 1, "substeps": 1}),
        kernel={},
        rtol=FUSED_F64_RTOL,
    ),
}


# In the slow suite: smc_literal (pd_a1 keeps a controller without learning, and a = 1, here)
# and smrlc_robust_rk4 (the robust terms and RK4; test_sim checks them on the XLA loop).
SLOW_VARIANTS = ("smc_literal", "smrlc_robust_rk4")  # ~8 and ~12 s of CPU


@pytest.mark.parametrize(
    "name", [pytest.param(v, marks=pytest.mark.slow) if v in SLOW_VARIANTS else v for v in VARIANTS]
)
def test_options_float64(name):
    v = VARIANTS[name]
    cfg = small_config(
        experiment={"periods": 2, **v["sections"].get("experiment", {})},
        **{k: t for k, t in v["sections"].items() if k != "experiment"},
    )
    with jax.enable_x64(True):
        exp = dataclasses.replace(cfg.experiment, dtype="float64")
        params = _params(cfg)
        gains, nominal, g_axes, n_axes = cfg.gains, cfg.nominal_params, None, None
        if v.get("batch_gains"):
            s = jnp.linspace(0.8, 1.2, BATCH)[:, None]
            gains = gains._replace(K_L=jnp.asarray(gains.K_L) * s, K=jnp.asarray(gains.K) * s)
            g_axes = type(gains)(*[None] * len(gains))._replace(K=0, K_L=0)
        if v.get("batch_nominal"):
            nominal = jax.vmap(
                lambda m: nominal._replace(M4=nominal.M4 * m, b=jnp.asarray(nominal.b) * m)
            )(jnp.linspace(0.9, 1.1, BATCH))
            n_axes = 0
        kw = {}
        if v.get("init_coeffs"):
            from smrlc_jax.control.learning import tables

            M = tables(exp.learning, exp.T, exp.dt, exp.a)[0].shape[1]
            c0 = 0.1 * jnp.cos(jnp.arange(M * 3.0)).reshape(M, 3)
            kw["init_coeffs"] = c0 * jnp.linspace(1.0, 2.0, BATCH)[:, None, None]
        ref = _reference(exp, gains, params, nominal, g_axes, n_axes, kw.get("init_coeffs"))
        res = simulate_fused(exp, gains, params, nominal, block_size=BLOCK, **v["kernel"], **kw)
        _assert_close(res, ref, v["rtol"])
        scale = max(float(np.max(np.abs(ref.coeffs))), 1e-30)
        np.testing.assert_allclose(res.coeffs, ref.coeffs, rtol=0, atol=v["rtol"] * scale)


def _user_plant():
    """A Lagrangian plant from a user's M(q) that is not marked per-joint (the default)."""
    from smrlc_jax.plants import rtz
    from smrlc_jax.plants.base import lagrangian_plant

    return lagrangian_plant(
        name="user_rtz",
        joint_names=("theta", "R", "Z"),
        joint_units=("rad", "m", "m"),
        mass_matrix=rtz.mass_matrix,
        potential=rtz.potential,
        friction=rtz.friction,
        default_params=rtz.default_params,
    )


@pytest.mark.parametrize(
    "plant_name", ["rtz_lagrangian", pytest.param("planar2_lagrangian", marks=pytest.mark.slow)]
)
def test_lagrangian_plants_float64(plant_name):
    """The autodiff plants (C from M(q) by Christoffel symbols, G = ∇U) in the kernel: one JVP
    per joint in place of the Jacobian; equal to vmap(simulate) to rounding."""
    from smrlc_jax import config

    path = None if plant_name.startswith("rtz") else "data/experiments/planar2_circle.toml"
    sections = {} if path is None else dict(timing={"dt": 0.002, "substeps": 2}, learning={"N": 20})
    cfg = (
        small_config(experiment={"periods": 2})
        if path is None
        else config.load(path, experiment={"periods": 2}, **sections)
    )
    with jax.enable_x64(True):
        exp = dataclasses.replace(cfg.experiment, dtype="float64", plant=PLANTS[plant_name])
        params = _params(cfg)
        ref = _reference(exp, cfg.gains, params, cfg.nominal_params)
        res = simulate_fused(exp, cfg.gains, params, cfg.nominal_params, block_size=BLOCK)
        _assert_close(res, ref, FUSED_F64_RTOL)


def test_unsupported_options_are_named(base):
    exp = base.experiment
    user = dataclasses.replace(exp, plant=_user_plant())
    with pytest.raises(ValueError, match="backend='fused'.*plant = 'user_rtz'"):
        check_supported(user)
    with pytest.raises(ValueError, match=r"trace = True"):
        check_supported(dataclasses.replace(exp, trace=True))
    many = Disturbance(step_times=jnp.arange(100.0), step_torques=jnp.zeros((100, 3)))
    with pytest.raises(ValueError, match="100 torque steps"):
        simulate_fused(exp, base.gains, _params(base), disturbance=many)
    with pytest.raises(ValueError, match="block_size = 3"):
        simulate_fused(exp, base.gains, _params(base), block_size=3)
    check_supported(exp)  # the paper's options pass
    check_supported(dataclasses.replace(exp, plant=PLANTS["planar2"]))


def _cross_lowering_available():
    """Lowering for CUDA without a GPU runs the Triton lowering rules but compiles nothing
    with jaxlib ≤ 0.10.2 (later jaxlibs compile during lowering, which needs the CUDA plugin)."""
    try:
        from jax._src.lib import version
    except ImportError:  # pragma: no cover
        return False
    return jax.default_backend() == "gpu" or tuple(version) <= (0, 10, 2)


@pytest.mark.skipif(not _cross_lowering_available(), reason="needs a GPU or jaxlib ≤ 0.10.2")
@pytest.mark.parametrize("controller", ["smrlc", "smc"])
def test_triton_lowering(base, controller):
    """The kernel lowers to Triton IR (every primitive has a Triton rule; no captured
    constants; power-of-two shapes), at the paper's band width and block sizes."""
    from smrlc_jax import fused

    exp = dataclasses.replace(base.experiment, controller=controller)
    opt = fused.FusedOptions(block_size=128, interpret=False)
    lowered = fused._simulate_fused.trace(
        exp, opt, base.gains, _params(base, 200), base.nominal_params, None, None, None
    ).lower(lowering_platforms=("cuda",))
    assert "triton" in lowered.as_text()


def test_bench_fused_float64_referenced_agreement_can_fail():
    """bench_fused's float32 verdict (distance to float64 within 1.5× of XLA float32's own):
    passes a run as far from float64 as XLA's, fails one twice as far or with a diverged flip."""
    from benchmarks.bench_fused import F32_RTOL, compare, compare_spread
    from smrlc_jax.sim import Metrics

    rng = np.random.default_rng(0)
    ref = Metrics(*(np.full((64, 2, 3), 1.0) for _ in range(4)), np.full((64, 2), 1.0))
    noise = rng.uniform(-1, 1, (64, 2, 3))

    def shifted(eps):
        return Metrics(*(1.0 + eps * noise for _ in range(4)), 1.0 + eps * noise[..., 0])

    div = np.zeros(64, bool)
    xla32 = (shifted(0.01), div)
    xla_vs_64 = compare(xla32, (ref, div), F32_RTOL)
    assert compare_spread((shifted(0.01), div), (ref, div), xla_vs_64)["agree"]
    assert not compare_spread((shifted(0.02), div), (ref, div), xla_vs_64)["agree"]
    flipped = div.copy()
    flipped[3] = True
    assert not compare_spread((shifted(0.01), flipped), (ref, div), xla_vs_64)["agree"]


def _all_disturbances(n, batch, J_steps=2, H=2):
    """Every disturbance and sensor model of ``smrlc_jax.disturbance``, batched over rollouts."""
    r = np.linspace(0.5, 1.5, batch)
    col = r[:, None]
    return Disturbance(
        q0_offset=jnp.asarray(1e-3 * col * np.ones(n)),
        periodic_cos=jnp.asarray(r[:, None, None] * np.full((H, n), 0.3)),
        periodic_sin=jnp.asarray(r[:, None, None] * np.full((H, n), -0.2)),
        torque_noise_std=jnp.asarray(np.full(n, 0.2)),
        step_times=jnp.asarray(col * np.linspace(0.7, 2.5, J_steps)),
        step_torques=jnp.asarray(r[:, None, None] * np.full((J_steps, n), 0.5)),
        meas_noise_std=jnp.asarray(np.full(n, 1e-5)),
        quantization=jnp.asarray(np.full(n, 1e-6)),
    )


def _vmap_all(exp, gains, params, nominal, dist, keys):
    """``jax.vmap(simulate)`` over every input that has a batch axis (axis 0)."""
    base = exp.plant.default_params()
    p_axes = jax.tree_util.tree_map(
        lambda x, y: 0 if np.ndim(x) > np.ndim(y) else None, params, base
    )
    d_axes = Disturbance(
        **{
            f: (None if v is None else (0 if np.ndim(v) > DIST_RANKS[f] else None))
            for f, v in dist._asdict().items()
        }
    )
    f = jax.vmap(
        lambda p, d, k: simulate(exp, gains, p, nominal, d, k), in_axes=(p_axes, d_axes, 0)
    )
    return jax.tree_util.tree_map(np.asarray, jax.jit(f)(params, dist, keys))


@pytest.mark.parametrize("plant_name", ["rtz", pytest.param("planar2", marks=pytest.mark.slow)])
def test_every_disturbance_float64(plant_name):
    """Stribeck friction, mass changes, q0 offset, periodic torque, torque steps, white torque
    noise, measurement noise and quantisation: the kernel equals vmap(simulate), the noise draws
    included (same key, step and joint in both).

    The quantised sensor is judged in encoder counts: the two compilers round some products
    differently in the last bit (FMA contraction), and rounding to the encoder's resolution turns
    such a difference into a jump of one count, so agreement to rounding is not defined there.
    Without it, every metric agrees to FUSED_F64_RTOL."""
    if plant_name == "rtz":
        cfg = small_config(experiment={"periods": 2})
    else:
        from smrlc_jax import config

        cfg = config.load(
            "data/experiments/planar2_circle.toml",
            experiment={"periods": 2},
            timing={"dt": 0.002, "substeps": 2},
            learning={"N": 20},
        )
    with jax.enable_x64(True):
        plant = with_stribeck(cfg.experiment.plant)
        exp = dataclasses.replace(cfg.experiment, dtype="float64", plant=plant)
        n = plant.n_dof
        base = cfg.plant_params
        params = StribeckParams(
            base._replace(b=jnp.asarray(base.b) * jnp.linspace(0.6, 1.4, BATCH)[:, None]),
            jnp.asarray(np.linspace(0.1, 0.5, BATCH)[:, None] * np.ones(n)),
            jnp.full((n,), 0.02),
        )
        nominal = StribeckParams(base, jnp.zeros(n), jnp.ones(n))
        full = _all_disturbances(n, BATCH)
        dist = full._replace(quantization=None)
        keys = jax.random.split(jax.random.key(3), BATCH)
        ref = _vmap_all(exp, cfg.gains, params, nominal, dist, keys)
        res = simulate_fused(exp, cfg.gains, params, nominal, dist, keys, block_size=BLOCK)
        _assert_close(res, ref, FUSED_F64_RTOL)
        scale = max(float(np.max(np.abs(ref.coeffs))), 1e-30)
        np.testing.assert_allclose(res.coeffs, ref.coeffs, rtol=0, atol=FUSED_F64_RTOL * scale)
        # the disturbances act: the same runs with every one of them zero (the same compiled
        # kernel, zeros for values) differ by far more than the tolerance
        zero = jax.tree_util.tree_map(lambda x: np.zeros_like(np.asarray(x)), dist)
        quiet = simulate_fused(exp, cfg.gains, params, nominal, zero, keys, block_size=BLOCK)
        assert np.max(
            np.abs(np.asarray(quiet.metrics.rms_error) - ref.metrics.rms_error)
        ) > 1e-3 * (np.max(ref.metrics.rms_error))


def test_noise_draws_the_same_per_step_and_per_block():
    """noise.normal of one (key, step, joint) equals the XLA driver's block draw, and the draws
    are standard normal (mean, variance, tails) and independent across streams and joints."""
    from smrlc_jax import noise

    k0, k1 = noise.key_words(jax.random.key(11))
    block = np.asarray(
        noise.normal_block(k0, k1, jnp.uint32(1000), (50, 4, 3), noise.TORQUE, 3, jnp.float32)
    )
    one = np.asarray(
        noise.normal(k0, k1, jnp.uint32(1000 + 7 * 4 + 2), noise.TORQUE, 1, 3, jnp.float32)
    )
    assert block[7, 2, 1] == one
    z = np.asarray(
        noise.normal_block(k0, k1, jnp.uint32(0), (40000, 3), noise.MEASUREMENT, 3, jnp.float32)
    )
    assert abs(z.mean()) < 0.02 and abs(z.var() - 1) < 0.02
    assert 0.0021 < np.mean(np.abs(z) > 3) < 0.0033  # P(|z| > 3) = 0.0027, ± 4σ of sampling
    t = np.asarray(
        noise.normal_block(k0, k1, jnp.uint32(0), (40000, 3), noise.TORQUE, 3, jnp.float32)
    )
    assert abs(np.corrcoef(z[:, 0], t[:, 0])[0, 1]) < 0.02
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 0.02


@pytest.mark.skipif(not _cross_lowering_available(), reason="needs a GPU or jaxlib ≤ 0.10.2")
@pytest.mark.parametrize("plant_name", ["rtz", "planar2"])
def test_triton_lowering_every_disturbance(base, plant_name):
    """With every disturbance, the Stribeck plant and the in-kernel noise generator (uint32
    arithmetic), the kernel still lowers to Triton."""
    from smrlc_jax import config, fused

    plant = with_stribeck(PLANTS[plant_name])
    n = plant.n_dof
    exp = dataclasses.replace(base.experiment, plant=plant)
    if plant_name == "planar2":
        exp = dataclasses.replace(
            config.load("data/experiments/planar2_circle.toml").experiment, plant=plant
        )
    p0 = PLANTS[plant_name].default_params()
    params = StribeckParams(p0, jnp.full((200, n), 0.3), jnp.full((n,), 0.02))
    dist = _all_disturbances(n, 200)
    keys = jax.random.split(jax.random.key(0), 200)
    gains = (
        base.gains
        if plant_name == "rtz"
        else config.load("data/experiments/planar2_circle.toml").gains
    )
    opt = fused.FusedOptions(block_size=128, interpret=False)
    lowered = fused._simulate_fused.trace(exp, opt, gains, params, None, dist, keys, None).lower(
        lowering_platforms=("cuda",)
    )
    assert "triton" in lowered.as_text()


@pytest.mark.skipif(not _cross_lowering_available(), reason="needs a GPU or jaxlib ≤ 0.10.2")
def test_triton_lowering_lagrangian(base):
    """The autodiff plant (JVPs of M(q) and U(q) in the kernel body) lowers to Triton."""
    from smrlc_jax import fused

    exp = dataclasses.replace(base.experiment, plant=PLANTS["rtz_lagrangian"], controller="smc")
    opt = fused.FusedOptions(block_size=128, interpret=False)
    lowered = fused._simulate_fused.trace(
        exp, opt, base.gains, _params(base, 200), base.nominal_params, None, None, None
    ).lower(lowering_platforms=("cuda",))
    assert "triton" in lowered.as_text()


@pytest.mark.slow
def test_every_disturbance_float32_within_the_float32_spread():
    """Float32 with every disturbance but quantisation: the kernel's distance from the float64
    XLA run is at most 1.5× (plus 10⁻³) XLA float32's own, metric by metric (the sgn law's
    chattering amplifies float32 rounding alike in both)."""
    cfg = small_config(experiment={"periods": 2})
    plant = with_stribeck(cfg.experiment.plant)
    n = plant.n_dof
    base = cfg.plant_params
    keys = jax.random.split(jax.random.key(5), BATCH)

    def inputs():
        params = StribeckParams(
            base._replace(b=jnp.asarray(base.b) * jnp.linspace(0.6, 1.4, BATCH)[:, None]),
            jnp.asarray(np.linspace(0.1, 0.5, BATCH)[:, None] * np.ones(n)),
            jnp.full((n,), 0.02),
        )
        nominal = StribeckParams(base, jnp.zeros(n), jnp.ones(n))
        return params, nominal, _all_disturbances(n, BATCH)._replace(quantization=None)

    with jax.enable_x64(True):
        exp64 = dataclasses.replace(cfg.experiment, dtype="float64", plant=plant)
        ref = _vmap_all(exp64, cfg.gains, *inputs(), keys)
    exp = dataclasses.replace(cfg.experiment, plant=plant)
    xla32 = _vmap_all(exp, cfg.gains, *inputs(), keys)
    fused32 = simulate_fused(exp, cfg.gains, *inputs(), keys, block_size=BLOCK)
    for name in ref.metrics._fields:
        r = np.asarray(getattr(ref.metrics, name), np.float64)
        d_x = np.max(np.abs(np.asarray(getattr(xla32.metrics, name)) - r) / np.abs(r))
        d_f = np.max(np.abs(np.asarray(getattr(fused32.metrics, name)) - r) / np.abs(r))
        assert d_f <= 1.5 * d_x + 1e-3, (name, d_f, d_x)


def test_inner_steps_written_out_float64(base, ref64):
    """``unroll_inner=True`` (the steps between learning instants written out; the default is a
    loop) computes the same runs."""
    with jax.enable_x64(True):
        exp = dataclasses.replace(base.experiment, dtype="float64")
        res = simulate_fused(
            exp,
            base.gains,
            _params(base),
            base.nominal_params,
            block_size=BLOCK,
            unroll_inner=False,
        )
        _assert_close(res, ref64, FUSED_F64_RTOL)


@pytest.mark.skipif(not _cross_lowering_available(), reason="needs a GPU or jaxlib ≤ 0.10.2")
def test_triton_lowering_inner_steps_written_out(base):
    from smrlc_jax import fused

    opt = fused.FusedOptions(block_size=128, interpret=False, unroll_inner=True)
    lowered = fused._simulate_fused.trace(
        base.experiment, opt, base.gains, _params(base, 200), base.nominal_params, None, None, None
    ).lower(lowering_platforms=("cuda",))
    assert "triton" in lowered.as_text()

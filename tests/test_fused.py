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

from smrlc_jax.disturbance import Disturbance
from smrlc_jax.fused import check_supported, default_interpret, simulate_fused
from smrlc_jax.plants import PLANTS
from smrlc_jax.sim import simulate
from tests.conftest import small_config

INTERPRET = default_interpret()  # CPU: interpret mode (XLA evaluates the kernel); GPU: Triton
# float64 kernel vs float64 simulate: rounding only (Triton and XLA contract FMAs differently,
# and the sgn chattering amplifies that, hence the looser bound on a GPU)
FUSED_F64_RTOL = 1e-10 if INTERPRET else 1e-8
FUSED_F64_FAST_RTOL = 1e-7  # fast_math/tanh='exp' change the rounding, chattering amplifies it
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
    # the model-based SMC with a batched nominal model, fast math and the exp-based tanh
    "smc_literal_fast": dict(
        sections=dict(experiment={"controller": "smc"}, controller={"smc_scaling": "literal"}),
        kernel=dict(fast_math=True, tanh="exp"),
        batch_nominal=True,
        rtol=FUSED_F64_FAST_RTOL,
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


@pytest.mark.parametrize("name", list(VARIANTS))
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


def test_unsupported_options_are_named(base):
    exp = base.experiment
    planar = dataclasses.replace(exp, plant=PLANTS["planar2"])
    with pytest.raises(ValueError, match="plant = 'planar2'"):
        check_supported(planar)
    with pytest.raises(ValueError, match=r"trace = True.*remat = True"):
        check_supported(dataclasses.replace(exp, trace=True, remat=True))
    dist = Disturbance(meas_noise_std=jnp.ones(3) * 1e-5)
    with pytest.raises(ValueError, match=r"disturbance \['meas_noise_std'\]"):
        simulate_fused(exp, base.gains, _params(base), disturbance=dist)
    with pytest.raises(ValueError, match="block_size = 3"):
        simulate_fused(exp, base.gains, _params(base), block_size=3)
    with pytest.raises(ValueError, match="tanh = 'fast'"):
        check_supported(exp, tanh="fast")
    check_supported(exp)  # the paper's options pass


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
        exp, opt, base.gains, _params(base, 200), base.nominal_params, None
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

"""The fused backend: the closed loop of ``smrlc_jax.step`` as one Pallas kernel (GPU).

One program of the kernel owns a block of ``block_size`` rollouts (a power of two) and keeps
their whole state in registers for every time step. It evaluates the same step functions as
the XLA driver (``smrlc_jax.sim``), with every per-joint value a ``joints.Joints`` of
(block_size,) arrays (Triton values must have power-of-two shapes, and the joint axis is not
one). The kernel's pieces are in ``smrlc_jax.fused_kernel``; this module is the entry
(``simulate_fused``) and the forward's derivative. The kernel packs the inputs, loops the step
over time (``lax.fori_loop``s: periods → blocks of R learning steps → learning steps, the a inner steps and
the integrator substeps written out), stores the learned coefficients and the metrics. The
physics, the controllers, the learning law and the disturbances are those of ``step``.

What leaves the registers:
- the learned coefficients: an output of shape (n·M, B) (row j·M + i holds Ĉ_i of joint j for
  every rollout), read and written only at learning instants and only inside the band of the
  learning law (the rows of ``Experiment.learning_layout()``);
- the reference (q_d, q̇_d, q̈_d, the end effector's reference, t, and cos/sin of the periodic
  disturbance's harmonics), shared by the batch: read as scalars per step;
- the per-period metrics: stored once per period.

Differentiable in reverse mode (``kernel_outputs`` is a ``jax.custom_vjp``; the adjoint kernel
is ``smrlc_jax.fused_adjoint``). In-loop noise is drawn in the kernel from the counter-based
generator of ``smrlc_jax.noise``, the same numbers the XLA driver draws. Backends: Triton on a GPU (``pl.pallas_call``), Pallas'
interpret mode elsewhere (CPU tests). ``check_supported`` names what is not here.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from smrlc_jax import fused_adjoint
from smrlc_jax.disturbance import Disturbance
from smrlc_jax.fused_kernel import (  # noqa: F401 - MAX_STEPS, unsupported: this backend's names
    MAX_STEPS,
    METRIC_FIELDS,
    FusedOptions,
    Packed,
    Static,
    check_supported,
    forward,
    pack,
    split_metrics,
    unsupported,
)
from smrlc_jax.gains import Gains
from smrlc_jax.sim import Experiment, Metrics, SimResult


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def kernel_outputs(st: Static, pk: Packed):
    """(metric fields, coef, fin) of the forward kernel; differentiable in the leaves and the
    initial coefficients (reverse mode: ``smrlc_jax.fused_adjoint``)."""
    met, coef, fin = forward(st, pk)
    return split_metrics(st, met), coef, fin


kernel_outputs.defvjp(fused_adjoint.fwd, fused_adjoint.bwd, symbolic_zeros=True)


@functools.partial(jax.jit, static_argnames=("exp", "opt", "torque_stats"))
def _simulate_fused(exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs,
                    torque_stats: bool = False):  # fmt: skip
    """``SimResult`` of the batch and, with ``torque_stats``, the per-period RMS of the applied
    torque and of its step-to-step change ((B, P, n) each; else None, None)."""
    dtype = jnp.dtype(exp.dtype)
    n = exp.plant.n_dof
    st, pk = pack(
        exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs, torque_stats
    )
    B, S = st.B, exp.steps_per_period
    fields, coef, fin = kernel_outputs(st, pk)
    f = dict(zip(METRIC_FIELDS, fields, strict=True))
    fin = fin[: 2 * n, :B]

    def joints(x):  # (P, n, Bp) -> (B, P, n)
        return jnp.transpose(x[:, :, :B], (2, 0, 1))

    has_fk = exp.plant.forward_kinematics is not None
    metrics = Metrics(
        max_abs_error=joints(f["max_e"]),
        rms_error=jnp.sqrt(joints(f["sum_e2"]) / S),
        rms_s=jnp.sqrt(joints(f["sum_s2"]) / S),
        max_abs_torque=joints(f["max_u"]),
        ee_max_error=f["max_ee"][:, 0, :B].T
        if has_fk
        else jnp.full((B, exp.periods), jnp.nan, dtype),
    )
    M = coef.shape[0] // n
    if exp.controller == "smrlc":
        coeffs = jnp.transpose(coef[:, :B].reshape(n, M, B), (2, 1, 0))
    else:
        coeffs = jnp.zeros((B, 1, n), dtype)
    finite = jnp.all(jnp.isfinite(metrics.max_abs_error), axis=(1, 2)) & jnp.all(
        jnp.isfinite(fin), axis=0
    )
    diverged = ~finite | jnp.any(metrics.max_abs_error > exp.divergence_threshold, axis=(1, 2))
    res = SimResult(metrics=metrics, diverged=diverged, coeffs=coeffs, trace=None)
    if not torque_stats:
        return res, None, None
    return (
        res,
        jnp.sqrt(joints(f["sum_u2"]) / S),
        jnp.sqrt(joints(f["sum_du2"]) / max(S - 1, 1)),
    )


def default_interpret() -> bool:
    """Interpret mode unless the default backend is a GPU (where Triton compiles the kernel)."""
    return jax.default_backend() not in ("gpu", "cuda", "rocm")


def simulate_fused(
    exp: Experiment,
    gains: Gains,
    plant_params,
    nominal_params=None,
    disturbance: Disturbance | None = None,
    key: jax.Array | None = None,
    init_coeffs=None,
    *,
    block_size: int = 128,
    num_warps: int | None = None,
    interpret: bool | None = None,
    band_unroll: int = 0,
    unroll_inner: bool = False,
) -> SimResult:
    """A batch of closed-loop runs in one fused kernel; the results of ``jax.vmap(simulate)``.

    gains, plant_params, nominal_params, disturbance: each leaf shared (its shape for one run)
    or batched with a leading axis B (as ``jax.vmap(simulate)`` would take them); nominal_params
    None means the true parameters (a perfect model). key: one ``jax.random`` key (every run the
    same noise) or B keys (B,), needed when the disturbance draws noise. init_coeffs: (M, n) or
    (B, M, n), zeros by default.
    Returns ``SimResult`` with a leading batch axis: metrics (B, P, n) and (B, P), diverged (B,),
    coeffs (B, M, n) (zeros (B, 1, n) without learning), trace None.
    block_size: rollouts per program (a power of two; B is padded up to a multiple of it);
    num_warps: Triton warps per program (None: block_size // 32, in [1, 8]); interpret: None
    picks interpret mode off a GPU; band_unroll: learning bands of at most this many
    coefficients are written out rather than looped over (more code, longer Triton compiles);
    unroll_inner: the steps between learning instants written out, or looped over (default).
    Raises ``ValueError`` (before any compute) for what ``check_supported`` rejects.
    """
    exp.validate()
    check_supported(exp, disturbance, block_size=block_size)
    if interpret is None:
        interpret = default_interpret()
    opt = FusedOptions(
        block_size=block_size,
        num_warps=num_warps,
        interpret=bool(interpret),
        band_unroll=band_unroll,
        unroll_inner=unroll_inner,
    )
    return _simulate_fused(
        exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs
    )[0]

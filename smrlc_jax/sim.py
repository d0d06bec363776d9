"""The closed loop: plant, sensor, sliding surface, controller and learning, scanned over time.

``simulate`` is a pure function of static structure (``Experiment``) and traced pytrees
(gains, plant parameters, nominal model, disturbance, key). Time is three nested
``lax.scan``s: periods → blocks of R learning steps → learning steps, with the a inner (feedback)
steps between two learning instants unrolled. The algorithm, step by step, is
``docs/closed_loop.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax import trajectory as traj
from smrlc_jax.compile_options import ExperimentJit
from smrlc_jax.control import feedback
from smrlc_jax.control.learning import (
    Layout,
    LearningLaw,
    block_layout,
    dense_layout,
    layout,
    tables,
    update_coefficients,
)
from smrlc_jax.control.sliding import REACHING
from smrlc_jax.disturbance import NO_DISTURBANCE, Disturbance
from smrlc_jax.gains import Gains
from smrlc_jax.joints import unrolled_sum
from smrlc_jax.noise import MEASUREMENT, TORQUE, key_words, normal_block
from smrlc_jax.plants.base import Plant
from smrlc_jax.plants.integrate import INTEGRATORS
from smrlc_jax.step import Acc as _Acc
from smrlc_jax.step import Carry as _Carry
from smrlc_jax.step import Inputs, loop_for, measure, step

DTYPES = ("float32", "float64")
REMAT_LEVELS = ("period", "block", "learning", "acceleration")


def default_remat(plant: Plant) -> str:
    """What ``remat=True`` checkpoints. Analytic plants: every period and every learning step
    (one stored state per learning step of the period being differentiated, one per period:
    memory flat in the number of periods); the fastest sublinear choice measured with the CPU
    small-loop flag (smrlc_jax/xla_flags.py). MJX plants (their own q̈): every period and every
    block. Measurements: benchmarks/bench_grad.py, benchmarks/RESULTS.md "Gradient"."""
    return "period+block" if plant.acceleration_fn is not None else "period+learning"


@dataclass(frozen=True)
class Experiment:
    """Static structure of a simulation (hashable; changing it recompiles).

    dt: inner step Δt (s); substeps: integrator substeps per Δt; a: learning every a steps;
    periods: number of periods P; controller: 'pd' | 'smc' | 'smrlc'; reaching: 'sign' |
    'boundary'; smc_scaling: 'literal' | 'normalized'; delay: one-sample torque delay;
    banded: use the banded coefficient window when the law allows it (else dense, the
    reference); torque_limit: per-joint actuator limit |u| ≤ u_max (N·m or N), applied to the
    command (the integral ξ keeps integrating while saturated: no anti-windup, as in the paper);
    trace: also return full-rate traces; divergence_threshold: |e| (rad or m) beyond which a run
    counts as diverged.
    remat: what reverse-mode differentiation recomputes rather than stores (``jax.checkpoint``;
    the forward results are the same bit for bit). False: nothing (every step's residuals are
    stored, ~0.4 GB per period at batch 64); True: ``default_remat(plant)``, what ``tune`` uses;
    or levels joined by '+' from ``REMAT_LEVELS``: ``block`` (each block of R learning steps:
    one stored state per block, memory linear in the number of periods), ``learning`` (each
    learning step, i.e. each a inner steps: one stored state per learning step), ``period``
    (each period too: one stored state per period and, while a period is differentiated, the
    finer levels' states of that period only: memory nearly flat in the number of periods, for
    one more forward pass),
    ``acceleration`` (the plant's q̈ in each substep, analytic plants only: recomputed from
    (q, q̇) instead of storing its intermediates; faster on CPU for a diagonal mass matrix
    under XLA's default loops, slower with a Cholesky solve, and no help with the small-loop
    flag). benchmarks/bench_grad.py measures them.
    """

    plant: Plant
    path: object
    dt: float = 1e-3
    substeps: int = 4
    integrator: str = "semi_implicit_euler"
    a: int = 5
    periods: int = 10
    controller: str = "smrlc"
    learning: LearningLaw = field(default_factory=LearningLaw)
    reaching: str = "sign"
    smc_scaling: str = "literal"
    delay: bool = True
    dtype: str = "float32"
    banded: bool = True
    trace: bool = False
    remat: bool | str = False
    divergence_threshold: float = 10.0
    unroll: int = 1
    loop: str = "auto"
    torque_limit: tuple[float, ...] | None = None

    @property
    def rolled(self) -> bool:
        """Inner steps and substeps as rolled loops (CPU) or unrolled code (GPU); 'auto' picks
        by the default backend. Results are the same either way (tested)."""
        if self.loop == "auto":
            return jax.default_backend() == "cpu"
        return self.loop == "rolled"

    @property
    def remat_levels(self) -> frozenset:
        """The checkpointed levels (a subset of ``REMAT_LEVELS``) that ``remat`` names."""
        if self.remat is True:
            return frozenset(default_remat(self.plant).split("+"))
        if not self.remat:
            return frozenset()
        return frozenset(str(self.remat).split("+"))

    @property
    def T(self) -> float:
        return float(self.path.T)

    @property
    def steps_per_period(self) -> int:
        return traj.steps_per_period(self.T, self.dt)

    @property
    def n_tau(self) -> int:
        return self.steps_per_period // self.a

    def validate(self) -> None:
        """Raise ``ValueError`` with the key and what is allowed, before any compute."""
        S = self.steps_per_period
        checks = [
            (isinstance(self.a, int) and self.a >= 1, f"a = {self.a} must be an integer ≥ 1"),
            (
                S % self.a == 0,
                f"a = {self.a} does not divide the {S} steps per period; choose a divisor of {S}",
            ),
            (self.substeps >= 1, f"substeps = {self.substeps} must be an integer ≥ 1"),
            (self.periods >= 1, f"periods = {self.periods} must be an integer ≥ 1"),
            (
                self.integrator in INTEGRATORS,
                f"integrator = {self.integrator!r}; allowed: {list(INTEGRATORS)}",
            ),
            (
                self.controller in feedback.CONTROLLERS,
                f"controller = {self.controller!r}; allowed: {list(feedback.CONTROLLERS)}",
            ),
            (self.reaching in REACHING, f"reaching = {self.reaching!r}; allowed: {list(REACHING)}"),
            (
                self.smc_scaling in feedback.SMC_SCALINGS,
                f"smc_scaling = {self.smc_scaling!r}; allowed: {list(feedback.SMC_SCALINGS)}",
            ),
            (self.dtype in DTYPES, f"dtype = {self.dtype!r}; allowed: {list(DTYPES)}"),
            (
                self.loop in ("auto", "rolled", "unrolled"),
                f"loop = {self.loop!r}; allowed: ['auto', 'rolled', 'unrolled']",
            ),
            (
                isinstance(self.remat, bool | None)
                or (
                    isinstance(self.remat, str)
                    and all(x in REMAT_LEVELS for x in self.remat.split("+"))
                ),
                f"remat = {self.remat!r}; allowed: False, True (= "
                f"{default_remat(self.plant)!r}) or levels joined by '+' from {list(REMAT_LEVELS)}",
            ),
            (self.learning.N >= 2, f"N = {self.learning.N} must be ≥ 2"),
            (
                np.isfinite(self.learning.kernel_slope) and self.learning.kernel_slope > 0,
                f"kernel_slope = {self.learning.kernel_slope} must be finite and > 0 (1/s)",
            ),
            (
                self.learning.kernel_span <= self.T,
                f"kernel_span = {self.learning.kernel_span} s is longer than the period T = {self.T} s",
            ),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        if self.dtype == "float64" and jnp.zeros((), jnp.float64).dtype != jnp.float64:
            raise ValueError(
                "dtype = 'float64' needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) "
                "first (the smrlc command does this for you)"
            )

    def learning_layout(self) -> Layout:
        if self.controller != "smrlc":
            R, nb = block_layout(self.n_tau, 1)
            empty = np.zeros((R, 1))
            return Layout(R=R, n_blocks=nb, B=1, h=0, shift=0, u_loc=empty, w_loc=empty)
        U, W = tables(self.learning, self.T, self.dt, self.a)
        return layout(U, W) if self.banded else dense_layout(U, W)


class Metrics(NamedTuple):
    """Per-period metrics, leading axis P. Joint quantities in SI (rad or m, N·m or N)."""

    max_abs_error: jnp.ndarray  # (P, n)
    rms_error: jnp.ndarray  # (P, n)
    rms_s: jnp.ndarray  # (P, n)
    max_abs_torque: jnp.ndarray  # (P, n)
    ee_max_error: jnp.ndarray  # (P,) end-effector position error (m); NaN without FK


class Trace(NamedTuple):
    """Full-rate traces at t_k (shape (P, S, n)), only with ``Experiment.trace``."""

    q: jnp.ndarray
    e: jnp.ndarray
    s: jnp.ndarray
    u: jnp.ndarray
    w_hat: jnp.ndarray


class SimResult(NamedTuple):
    metrics: Metrics
    diverged: jnp.ndarray  # () bool: non-finite state or |e| beyond the threshold
    coeffs: jnp.ndarray  # (M, n) learned coefficients at the end (zeros (1, n) without learning)
    trace: Trace | None


def _reference_tables(exp: Experiment, dtype):
    ref = traj.reference(exp.path, exp.plant, exp.dt)
    fk = exp.plant.forward_kinematics
    if fk is not None:
        with jax.enable_x64(True), jax.ensure_compile_time_eval():
            # jit: evaluated now even under an outer vmap (a custom_jvp in fk would stage there)
            p_d = np.asarray(jax.jit(jax.vmap(fk))(jnp.asarray(ref.q)))
    else:
        p_d = np.zeros((ref.q.shape[0], 1))
    return ref, p_d


def simulate(
    exp: Experiment,
    gains: Gains,
    plant_params,
    nominal_params=None,
    disturbance: Disturbance | None = None,
    key: jax.Array | None = None,
    init_coeffs: jnp.ndarray | None = None,
) -> SimResult:
    """Run ``exp.periods`` periods of the closed loop; pure and jit-able (``exp`` static).

    gains: ``Gains`` with (n,) leaves; plant_params: the true plant's parameter pytree;
    nominal_params: the SMC's model (defaults to the true parameters: a perfect model);
    disturbance: ``Disturbance`` (default none); key: a ``jax.random`` key, needed when the
    disturbance draws noise; init_coeffs: (M, n) learned coefficients to start from (zeros).
    """
    exp.validate()
    dtype = jnp.dtype(exp.dtype)
    cast = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)
    plant = exp.plant
    n = plant.n_dof
    gains = cast(gains)
    params = cast(plant_params)
    nominal = params if nominal_params is None else cast(nominal_params)
    dist = cast(NO_DISTURBANCE if disturbance is None else disturbance)
    if dist.needs_key and key is None:
        raise ValueError("this disturbance draws noise: pass key=jax.random.key(seed)")
    if key is None:
        key = jax.random.key(0)
    k0, k1 = key_words(key)

    ref, p_d = _reference_tables(exp, dtype)
    S, a, dt, P = exp.steps_per_period, exp.a, exp.dt, exp.periods
    lay = exp.learning_layout()
    R, nb, B = lay.R, lay.n_blocks, lay.B
    M = tables(exp.learning, exp.T, exp.dt, exp.a)[0].shape[1] if exp.controller == "smrlc" else 1

    def blocks(x):  # (S, ...) -> (nb, R, a, ...)
        return jnp.asarray(np.reshape(x, (nb, R, a) + x.shape[1:]), dtype)

    t_in = np.arange(S) * dt
    xs_ref = dict(
        q=blocks(ref.q), qd=blocks(ref.qd), qdd=blocks(ref.qdd), p=blocks(p_d), t=blocks(t_in)
    )
    if dist.periodic_cos is not None:
        H = dist.periodic_cos.shape[0]
        w = 2 * np.pi * np.arange(1, H + 1) / exp.T
        xs_ref["cos"] = blocks(np.cos(np.outer(t_in, w)))
        xs_ref["sin"] = blocks(np.sin(np.outer(t_in, w)))
    u_loc = jnp.asarray(lay.u_loc, dtype)
    w_loc = jnp.asarray(lay.w_loc, dtype)
    has_fk = plant.forward_kinematics is not None
    ctrl = exp.controller
    rolled = exp.rolled
    law = exp.learning
    decay = float(np.exp(-law.leakage * a * dt))  # σ-modification over one learning interval
    u_max = None if exp.torque_limit is None else jnp.asarray(exp.torque_limit, dtype)
    remat = exp.remat_levels
    # The plant as the integrator sees it. Checkpointing q̈ (an analytic plant's; MJX plants are
    # left as they are) makes the backward of each substep recompute it from (q, q̇) instead of
    # storing its intermediates: 12 % less gradient time for the R-θ-Z robot under XLA's thunk
    # runtime, 13 % more for planar2 (Cholesky); with the small-loop flag (xla_flags.py) the
    # 'learning' checkpoint is faster still (benchmarks/RESULTS.md). The forward is unchanged.
    step_plant = plant
    if "acceleration" in remat and plant.acceleration_fn is None:
        step_plant = dataclasses.replace(
            plant,
            acceleration_fn=jax.checkpoint(
                plant.acceleration, policy=jax.checkpoint_policies.nothing_saveable
            ),
        )

    lp = loop_for(exp, gains, params, nominal, dist, u_max, step_plant=step_plant, rolled=rolled)

    def learn_window(window, r):
        """The learning instant on the window of the coefficients that block's step r touches."""

        def learn(S_acc):
            new = update_coefficients(
                window, u_loc[r][:, None], S_acc[None, :], gains.K_L, law, decay
            )
            term = w_loc[r][:, None] * new
            w_new = unrolled_sum(term) if B <= 64 else jnp.sum(term, axis=0)
            return w_new, new

        return learn

    def inner(c: _Carry, acc: _Acc, window, x, i, learn_now, r, t_off, noises):
        xk = Inputs(
            q_d=x["q"][i],
            qd_d=x["qd"][i],
            qdd_d=x["qdd"][i],
            p_d=x["p"][i],
            t=t_off + x["t"][i],
            cos=x["cos"][i] if "cos" in x else None,
            sin=x["sin"][i] if "sin" in x else None,
            meas_noise=noises[0][i] if noises[0] is not None else None,
            torque_noise=noises[1][i] if noises[1] is not None else None,
        )
        c, acc, new, rec = step(lp, c, acc, xk, learn_window(window, r) if learn_now else None)
        return c, acc, window if new is None else new, rec if exp.trace else None

    def learning_step(state, xs_r, t_off):
        c, acc, window = state
        x, r, n_r = xs_r
        noises = (n_r[0], n_r[1])
        c, acc, window, rec0 = inner(c, acc, window, x, 0, ctrl == "smrlc", r, t_off, noises)
        if not rolled:
            recs = [rec0]
            for i in range(1, a):
                c, acc, _, rec = inner(c, acc, None, x, i, False, r, t_off, noises)
                recs.append(rec)
            out = jax.tree_util.tree_map(lambda *z: jnp.stack(z), *recs) if exp.trace else None
            return (c, acc, window), out
        if a == 1:
            out = jax.tree_util.tree_map(lambda z: z[None], rec0) if exp.trace else None
            return (c, acc, window), out

        # The a − 1 steps between learning instants as a rolled loop (smaller kernels on CPU).
        def between(st, i):
            c, acc = st
            c, acc, _, rec = inner(c, acc, None, x, i, False, r, t_off, noises)
            return (c, acc), rec

        (c, acc), recs = jax.lax.scan(between, (c, acc), jnp.arange(1, a))
        out = None
        if exp.trace:
            out = jax.tree_util.tree_map(lambda z0, z: jnp.concatenate([z0[None], z]), rec0, recs)
        return (c, acc, window), out

    if "learning" in remat:
        learning_step = jax.checkpoint(learning_step)

    def block(state, xs_b):
        c, acc, C_rot, t_off, kp = state
        x_b, j = xs_b
        # In-loop noise: counter-based draws of (key, step, joint), as the fused kernel makes.
        first = kp.astype(jnp.uint32) * np.uint32(S) + (j * (R * a)).astype(jnp.uint32)
        draw = lambda stream: normal_block(k0, k1, first, (R, a, n), stream, n, dtype)
        mn = draw(MEASUREMENT) if dist.meas_noise_std is not None else None
        tn = draw(TORQUE) if dist.torque_noise_std is not None else None
        window = C_rot[:B]

        def body(st, xr):
            x_r, r, mn_r, tn_r = xr
            return learning_step(st, (x_r, r, (mn_r, tn_r)), t_off)

        (c, acc, window), out = jax.lax.scan(
            body, (c, acc, window), (x_b, jnp.arange(R), mn, tn), unroll=exp.unroll
        )
        C_rot = C_rot.at[:B].set(window)
        if law.leakage > 0 and C_rot.shape[0] > B:  # the rest decays as the window did
            C_rot = C_rot.at[B:].multiply(decay**R)
        if lay.shift:
            C_rot = jnp.roll(C_rot, -lay.shift, axis=0)
        return (c, acc, C_rot, t_off, kp), out

    block_fn = jax.checkpoint(block) if "block" in remat else block

    def period(state, p):
        c, C_rot = state
        zeros = jnp.zeros((n,), dtype)
        acc = _Acc(zeros, zeros, zeros, zeros, jnp.zeros((), dtype))
        t_off = jnp.asarray(p * exp.T, dtype)
        kp = p  # the period; the noise counters are steps of the run
        (c, acc, C_rot, _, _), out = jax.lax.scan(
            block_fn, (c, acc, C_rot, t_off, kp), (xs_ref, jnp.arange(nb))
        )
        met = Metrics(
            max_abs_error=acc.max_e,
            rms_error=jnp.sqrt(acc.sum_e2 / S),
            rms_s=jnp.sqrt(acc.sum_s2 / S),
            max_abs_torque=acc.max_u,
            ee_max_error=acc.max_ee if has_fk else jnp.full((), jnp.nan, dtype),
        )
        if out is not None:
            out = jax.tree_util.tree_map(lambda z: z.reshape((S,) + z.shape[3:]), out)
        return (c, C_rot), (met, out)

    q0 = jnp.asarray(ref.q[0], dtype)
    if dist.q0_offset is not None:
        q0 = q0 + dist.q0_offset
    qd0 = jnp.asarray(ref.qd[0], dtype)
    e0 = measure(q0, dist, None) - jnp.asarray(ref.q[0], dtype)
    zeros = jnp.zeros((n,), dtype)
    c0 = _Carry(q=q0, qd=qd0, e_prev=e0, xi=zeros, u_prev=zeros, S_acc=zeros, w_hat=zeros)
    C0 = jnp.zeros((M, n), dtype) if init_coeffs is None else jnp.asarray(init_coeffs, dtype)
    C_rot0 = jnp.roll(C0, lay.h, axis=0) if lay.h else C0
    period_fn = jax.checkpoint(period) if "period" in remat else period
    (c_end, C_rot), (met, out) = jax.lax.scan(period_fn, (c0, C_rot0), jnp.arange(P))
    coeffs = jnp.roll(C_rot, -lay.h, axis=0) if lay.h else C_rot
    finite = (
        jnp.all(jnp.isfinite(met.max_abs_error))
        & jnp.all(jnp.isfinite(c_end.q))
        & jnp.all(jnp.isfinite(c_end.qd))
    )
    diverged = ~finite | jnp.any(met.max_abs_error > exp.divergence_threshold)
    trace = Trace(*out) if exp.trace else None
    return SimResult(metrics=met, diverged=diverged, coeffs=coeffs, trace=trace)


simulate_jit = ExperimentJit(simulate, static_argnums=0)
"""``simulate`` compiled once per ``Experiment`` (gains, parameters and disturbances are traced)."""

"""Stability of the sampled closed loop: the Floquet multipliers of one period, learning frozen.

The ultimate bound of ``smrlc_jax.theorem`` is a statement about the continuous-time loop. The
loop that runs (in simulation and on a controller) is sampled: the controller reads the sensor
every Δt, its torque is held (with the one-sample delay, for a step longer), the plant is
integrated in substeps. High gains that the continuous bound welcomes can make the sampled loop
unstable. This module checks the sampled loop as simulated (``smrlc_jax.step.step``: the same
Δt, substeps, integrator, delay and torque limit):

- the state x_k = (q, q̇, e_{k−1}, ξ, u_{k−1}) (5n values) of the step map x_{k+1} = f_k(x_k);
- the learning frozen at its target: ŵ_d(t_k) = u*(t_k), the torque that holds the reference
  (the true plant's inverse dynamics at q_d, q̇_d, q̈_d), so that x*_k = (q_d, q̇_d, 0, 0,
  u*_{k−1}) is where the loop runs when it tracks;
- J_k = ∂f_k/∂x at x*_k (``jax.jacfwd`` of the step), and the monodromy Φ = J_{S−1}···J_0;
- the Floquet multipliers are the eigenvalues of Φ; the linearised sampled loop is
  asymptotically stable iff the spectral radius ρ(Φ) < 1.

Linearised along the reference: a verdict about small deviations from tracking, with the
switching term's derivative as JAX takes it (zero for sgn away from s = 0, which is where the
loop sits: the reaching law's sgn contributes nothing; the boundary layer contributes Q/δ).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax import trajectory as traj
from smrlc_jax.disturbance import NO_DISTURBANCE
from smrlc_jax.joints import matvec
from smrlc_jax.step import Acc, Carry, Inputs, loop_for, step


class SampledLoop(NamedTuple):
    """The sampled loop's Floquet analysis (one period, learning frozen at its target)."""

    spectral_radius: float  # ρ(Φ); inf when it overflows float64
    log10_spectral_radius: float
    stable: bool  # ρ < 1
    dt: float
    multipliers: np.ndarray  # the 5n eigenvalues of Φ (complex), largest |·| first, scaled
    state: tuple  # names of the state's blocks

    def report(self) -> dict:
        """The JSON form: ``{spectral_radius, stable, dt, ...}``."""
        rho = self.spectral_radius
        return {
            "spectral_radius": rho if np.isfinite(rho) else None,
            "log10_spectral_radius": (
                self.log10_spectral_radius if np.isfinite(self.log10_spectral_radius) else None
            ),
            "stable": self.stable,
            "dt": self.dt,
            "state": list(self.state),
        }


def _feedforward(plant, params, q, qd, qdd):
    """u* = M(q) q̈ + C(q, q̇) q̇ + G(q) + F(q̇): the torque that moves the plant along (q, q̇, q̈)."""
    return (
        matvec(plant.mass_matrix(params, q), qdd)
        + plant.bias(params, q, qd)
        + plant.friction(params, qd)
    )


@functools.partial(jax.jit, static_argnames=("exp", "fd_step"))
def step_jacobians(exp, gains, params, nominal, q_d, qd_d, qdd_d, p_d, t, fd_step=None):
    """J_k = ∂x_{k+1}/∂x_k at x*_k, k = 0..S−1: (S, 5n, 5n). By ``jax.jacfwd``, or with
    ``fd_step`` = h by central differences (x*_k ± h·e_i), for checking."""
    n = exp.plant.n_dof
    dtype = q_d.dtype
    u_max = None if exp.torque_limit is None else jnp.asarray(exp.torque_limit, dtype)
    lp = loop_for(exp, gains, params, nominal, NO_DISTURBANCE, u_max, rolled=True)
    u_star = jax.vmap(lambda q, qd, qdd: _feedforward(exp.plant, params, q, qd, qdd))(
        q_d, qd_d, qdd_d
    )
    u_prev = jnp.roll(u_star, 1, axis=0)
    if u_max is not None:
        u_prev = jnp.clip(u_prev, -u_max, u_max)
    zero = jnp.zeros((n,), dtype)
    acc0 = Acc(zero, zero, zero, zero, jnp.zeros((), dtype))

    def f(x, k):
        q, qd, e_prev, xi, up = (x[i * n : (i + 1) * n] for i in range(5))
        c = Carry(q, qd, e_prev, xi, up, zero, u_star[k])
        inp = Inputs(q_d=q_d[k], qd_d=qd_d[k], qdd_d=qdd_d[k], p_d=p_d[k], t=t[k])
        c2, _, _, _ = step(lp, c, acc0, inp, None)
        return jnp.concatenate([c2.q, c2.qd, c2.e_prev, c2.xi, c2.u_prev])

    def jac(k):
        x = jnp.concatenate([q_d[k], qd_d[k], zero, zero, u_prev[k]])
        if fd_step is None:
            return jax.jacfwd(f)(x, k)
        eye = jnp.eye(5 * n, dtype=dtype) * fd_step
        cols = jax.vmap(lambda d: (f(x + d, k) - f(x - d, k)) / (2 * fd_step))(eye)
        return cols.T

    return jax.vmap(jac)(jnp.arange(q_d.shape[0]))


@jax.jit
def monodromy(Js):
    """(Φ / s, log s) with Φ = J_{S−1}···J_0, rescaled at every factor (no overflow)."""

    def mul(carry, J):
        P, logs = carry
        P = J @ P
        s = jnp.max(jnp.abs(P))
        s = jnp.where(jnp.isfinite(s) & (s > 0), s, 1.0)
        return (P / s, logs + jnp.log(s)), None

    m = Js.shape[-1]
    (P, logs), _ = jax.lax.scan(mul, (jnp.eye(m, dtype=Js.dtype), jnp.zeros((), Js.dtype)), Js)
    return P, logs


def reference_inputs(exp):
    """(q_d, q̇_d, q̈_d, p_d, t) over one period, float64 (call under ``jax.enable_x64``)."""
    ref = traj.reference(exp.path, exp.plant, exp.dt)
    S = ref.q.shape[0]
    fk = exp.plant.forward_kinematics
    q_d = jnp.asarray(ref.q)
    p_d = jax.jit(jax.vmap(fk))(q_d) if fk is not None else jnp.zeros((S, 1))
    t = jnp.arange(S, dtype=jnp.float64) * exp.dt
    return q_d, jnp.asarray(ref.qd), jnp.asarray(ref.qdd), p_d, t


def _jacobians(exp, gains, params, nominal):
    """``step_jacobians`` of ``exp`` in float64 along its reference (call under
    ``jax.enable_x64``); nominal None: the true parameters."""
    cast = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)
    nominal = params if nominal is None else nominal
    exp64 = dataclasses.replace(exp, dtype="float64")
    return step_jacobians(exp64, cast(gains), cast(params), cast(nominal), *reference_inputs(exp))


def sampled_loop(exp, gains, params, nominal=None) -> SampledLoop:
    """The Floquet analysis of ``exp``'s sampled loop at ``gains`` on the plant ``params``
    (nominal: the SMC's model; default the true parameters). Float64, on the host's default
    device; the learning is frozen at its target (module docstring)."""
    with jax.enable_x64(True):
        P, logs = monodromy(_jacobians(exp, gains, params, nominal))
        P, logs = np.asarray(P), float(logs)
    if not np.all(np.isfinite(P)):
        return SampledLoop(np.inf, np.inf, False, exp.dt, np.full(P.shape[0], np.nan), _STATE)
    eig = np.linalg.eigvals(P)
    eig = eig[np.argsort(-np.abs(eig))]
    log10 = spectral_radius_log10(P, logs, eig)
    rho = float(10.0**log10) if log10 < 300 else np.inf
    return SampledLoop(rho, float(log10), bool(log10 < 0), exp.dt, eig, _STATE)


def spectral_radius_log10(P, logs, eig=None) -> float:
    """log10 ρ(Φ) of ``monodromy``'s (Φ / s, log s) (eig: the eigenvalues of Φ / s, if known)."""
    eig = np.linalg.eigvals(np.asarray(P)) if eig is None else eig
    top = float(np.max(np.abs(eig)))
    return (np.log10(top) if top > 0 else -np.inf) + float(logs) / np.log(10.0)


_STATE = ("q", "qd", "e_prev", "xi", "u_prev")


SQUARINGS = 6
"""Squarings of the monodromy in ``log10_radius_estimate``: ‖Φ^(2^6)‖^(1/64) ≥ ρ(Φ), within
a factor ‖·‖'s condition^(1/64) of it."""


def log10_radius_estimate(Js):
    """A differentiable upper estimate of log10 ρ(Φ) (no eigenvalues): log10 ‖Φ^m‖_F / m for
    m = 2^SQUARINGS, by repeated squaring of the rescaled monodromy (Gelfand's formula)."""
    P, logs = monodromy(Js)
    log_scale = logs  # Φ = P · e^logs
    for _ in range(SQUARINGS):
        P = P @ P
        s = jnp.max(jnp.abs(P))
        s = jnp.where(jnp.isfinite(s) & (s > 0), s, 1.0)
        P = P / s
        log_scale = 2.0 * log_scale + jnp.log(s)
    m = 2.0**SQUARINGS
    return (jnp.log(jnp.linalg.norm(P)) + log_scale) / (m * jnp.log(10.0))


def sampled_penalty(exp, gains, params, nominal, margin: float):
    """max(0, log10 ρ̂ − log10(1 − margin))² with ρ̂ = ``log10_radius_estimate``: zero while the
    sampled loop's spectral radius stays below 1 − margin (traceable, float64 inside)."""
    with jax.enable_x64(True):
        over = log10_radius_estimate(_jacobians(exp, gains, params, nominal)) - np.log10(
            1.0 - margin
        )
        return jnp.maximum(over, 0.0) ** 2

"""One step Δt of the closed loop, written once for every backend (``docs/closed_loop.md``).

Every function here takes per-joint values in either form of ``smrlc_jax.joints``: (n,)
arrays (the XLA driver, ``smrlc_jax.sim``, vmapped over a batch) or ``Joints`` of per-rollout
arrays (the fused Pallas kernel, ``smrlc_jax.fused``, a block of rollouts in registers). The
drivers own only what differs between them: where the reference and the noise come from,
how the learned coefficients are stored (a rotating window in XLA, rows of a kernel output in
the kernel), the loops over time, and the outputs.

A step, in the order evaluated:
1. sensor: q_m = q + noise, quantised (``measure``);
2. error e = q_m − q_d, integral ξ += eΔt, sliding variable s (Eq. 46, ``sliding_surface``);
3. at a learning instant, S += s_learnΔt, the driver's ``learn(S)`` updates the coefficients
   (``control.learning.update_coefficients``) and returns ŵ_new, held as ŵ_d; S ← 0;
4. the controller's command (PD, SMC or SMRLC), clipped to the torque limit (``command``);
5. the torque applied: the previous command with the one-sample delay, else this one;
6. the disturbance torque (``disturbance_torque``) and the metrics (``accumulate``);
7. the plant over Δt under the held torque (``plants.integrate.step``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from smrlc_jax import joints as J
from smrlc_jax.control import feedback
from smrlc_jax.control.learning import LearningLaw, held_feedforward, learning_signal
from smrlc_jax.control.sliding import sliding_surface
from smrlc_jax.plants.integrate import step as integrate


class Carry(NamedTuple):
    """The loop's state between steps (per-joint values)."""

    q: Any  # plant position (rad or m)
    qd: Any  # plant velocity
    e_prev: Any  # e(k − 1), for the backward difference
    xi: Any  # ξ = Σ e Δt
    u_prev: Any  # the command of step k − 1 (applied at k with the delay)
    S_acc: Any  # Σ s_learn Δt since the last learning instant
    w_hat: Any  # the held feedforward ŵ_d


class Acc(NamedTuple):
    """Running metrics of the period (per-joint values; max_ee a scalar per rollout)."""

    max_e: Any
    sum_e2: Any
    sum_s2: Any
    max_u: Any
    max_ee: Any


class Inputs(NamedTuple):
    """What step k reads besides the state (per-joint values unless said).

    q_d, qd_d, qdd_d: the reference; p_d: the end effector's reference position (the form of the
    plant's forward kinematics); t: time since the start of the run (s), a scalar; cos, sin:
    cos/sin(2πht/T) for h = 1..H (sequences of scalars) or None; meas_noise, torque_noise:
    standard normal draws per joint or None.
    """

    q_d: Any
    qd_d: Any
    qdd_d: Any
    p_d: Any
    t: Any
    cos: Any = None
    sin: Any = None
    meas_noise: Any = None
    torque_noise: Any = None


@dataclass(frozen=True)
class Loop:
    """Everything a step needs that is the same for every step of a run.

    Static: plant (the true plant's functions), step_plant (the plant as the integrator sees it;
    may checkpoint q̈), the settings of ``sim.Experiment``. Traced: gains, params (true plant),
    nominal (the SMC's model), dist (``Disturbance``), u_max, in the per-joint form of the driver.
    """

    plant: Any
    step_plant: Any
    gains: Any
    params: Any
    nominal: Any
    dist: Any
    dt: float
    substeps: int
    integrator: str
    rolled: bool
    controller: str
    reaching: str
    smc_scaling: str
    delay: bool
    law: LearningLaw
    lp_alpha: float
    u_max: Any
    has_fk: bool


def loop_for(exp, gains, params, nominal, dist, u_max, *, step_plant=None, rolled: bool) -> Loop:
    """The ``Loop`` of a ``sim.Experiment`` with the driver's traced values (per-joint form)."""
    law = exp.learning
    return Loop(
        plant=exp.plant,
        step_plant=exp.plant if step_plant is None else step_plant,
        gains=gains,
        params=params,
        nominal=nominal,
        dist=dist,
        dt=exp.dt,
        substeps=exp.substeps,
        integrator=exp.integrator,
        rolled=rolled,
        controller=exp.controller,
        reaching=exp.reaching,
        smc_scaling=exp.smc_scaling,
        delay=exp.delay,
        law=law,
        lp_alpha=float(1.0 - np.exp(-2 * np.pi * law.lowpass_hz * exp.a * exp.dt)),
        u_max=u_max,
        has_fk=exp.plant.forward_kinematics is not None,
    )


def measure(q, dist, noise):
    """The sensor: q_m = q + σ ⊙ noise (when modelled), rounded to the encoder resolution."""
    qm = q
    if dist.meas_noise_std is not None and noise is not None:
        qm = qm + dist.meas_noise_std * noise
    if dist.quantization is not None:
        qm = J.round(qm / dist.quantization) * dist.quantization
    return qm


def command(lp: Loop, qm, s, e, e_dot, x: Inputs, w_hat):
    """The controller's torque command at step k, clipped to ±u_max when there is a limit."""
    g = lp.gains
    if lp.controller == "pd":
        u = feedback.pd(g, e, e_dot)
    elif lp.controller == "smc":
        qd_m = x.qd_d + e_dot
        u = feedback.smc(
            lp.plant, lp.nominal, g, qm, qd_m, s, e, e_dot, x.qdd_d, lp.reaching, lp.smc_scaling
        )
    else:
        u = feedback.smrlc(g, s, w_hat, lp.reaching)
    if lp.u_max is not None:
        u = J.clip(u, -lp.u_max, lp.u_max)
    return u


LOOPED_STEPS = 64
"""Torque steps up to this many are summed one by one in every backend (the fused kernel's
order, so both round alike); more (held torque noise) as one reduction, XLA only."""


def disturbance_torque(dist, x: Inputs, ref):
    """d_ext(t_k) (N·m or N), in the form of ``ref``: the periodic torque, the white torque
    noise and the torque steps switched on by time t. Zeros without a disturbance.

    Sums run in the same order in both forms: a quantised sensor turns a last-bit difference
    of the torque into a jump of one encoder count, so the backends must round alike."""
    d = J.zeros_like(ref)
    if dist.periodic_cos is not None:
        for h in range(len(dist.periodic_cos)):  # (H, n): rows are per-joint values
            d = d + (x.cos[h] * dist.periodic_cos[h] + x.sin[h] * dist.periodic_sin[h])
    if dist.torque_noise_std is not None:
        d = d + dist.torque_noise_std * x.torque_noise
    if dist.step_times is not None:
        n_steps = len(dist.step_times)
        if n_steps <= LOOPED_STEPS:
            for j in range(n_steps):
                on = jnp.asarray(x.t >= dist.step_times[j]).astype(jnp.result_type(ref[0]))
                d = d + on * dist.step_torques[j]
        else:
            on = x.t >= dist.step_times  # (J,)
            d = d + jnp.sum(on.astype(d.dtype)[:, None] * dist.step_torques, axis=0)
    return d


def accumulate(acc: Acc, e, s, u, ee) -> Acc:
    """The period's running max |e|, Σe², Σs², max |u| and max end-effector error."""
    return Acc(
        max_e=J.maximum(acc.max_e, J.abs(e)),
        sum_e2=acc.sum_e2 + e * e,
        sum_s2=acc.sum_s2 + s * s,
        max_u=J.maximum(acc.max_u, J.abs(u)),
        max_ee=J.maximum(acc.max_ee, ee),
    )


def step(lp: Loop, c: Carry, acc: Acc, x: Inputs, learn=None):
    """One step Δt. ``learn(S) -> (ŵ_new, aux)`` at a learning instant (the driver's update of its
    coefficient store), else None. Returns (carry, acc, aux, (q_m, e, s, u, ŵ_d))."""
    g, dist = lp.gains, lp.dist
    qm = measure(c.q, dist, x.meas_noise)
    e = qm - x.q_d
    xi = c.xi + e * lp.dt
    s, e_dot = sliding_surface(e, c.e_prev, xi, g.Lambda, g.Gamma, lp.dt)
    S_acc, w_hat, aux = c.S_acc + learning_signal(s, lp.law) * lp.dt, c.w_hat, None
    if learn is not None:
        w_new, aux = learn(S_acc)
        w_hat = held_feedforward(w_hat, w_new, lp.law, lp.lp_alpha)
        S_acc = J.zeros_like(S_acc)
    u_cmd = command(lp, qm, s, e, e_dot, x, w_hat)
    u = c.u_prev if lp.delay else u_cmd
    d_ext = disturbance_torque(dist, x, u)
    if lp.has_fk:
        ee = J.norm(lp.plant.forward_kinematics(qm) - x.p_d)
    else:
        ee = jnp.zeros((), jnp.result_type(e[0]))
    acc = accumulate(acc, e, s, u, ee)
    q, qd = integrate(
        lp.step_plant, lp.params, c.q, c.qd, u - d_ext, lp.dt, lp.substeps, lp.integrator, lp.rolled
    )
    return Carry(q, qd, e, xi, u_cmd, S_acc, w_hat), acc, aux, (qm, e, s, u, w_hat)

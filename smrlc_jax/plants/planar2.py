"""Two-link planar arm in a vertical plane, the classic benchmark of robot control.

q = (q1, q2) in rad, q1 from the horizontal x axis, q2 relative to link 1; gravity along −y.
Links are uniform rods (centre of mass at mid-length, I = m l²/12). Chosen parameters (our
assumption, a desk-sized arm): l1 = l2 = 0.4 m, m1 = 2.0 kg, m2 = 1.5 kg, viscous friction
b = [0.5, 0.3] N·m·s/rad, Coulomb F_c = [0.4, 0.3] N·m.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from smrlc_jax.joints import like, mat_like, tied
from smrlc_jax.plants.base import (
    Plant,
    lagrangian_plant,
    matrix_bias,
    viscous_coulomb,
    with_derivatives_of,
)


class Planar2Params(NamedTuple):
    m1: jnp.ndarray
    m2: jnp.ndarray
    l1: jnp.ndarray
    l2: jnp.ndarray
    g: jnp.ndarray
    b: jnp.ndarray
    Fc: jnp.ndarray
    v_s: jnp.ndarray


def default_params() -> Planar2Params:
    return Planar2Params(
        m1=jnp.asarray(2.0),
        m2=jnp.asarray(1.5),
        l1=jnp.asarray(0.4),
        l2=jnp.asarray(0.4),
        g=jnp.asarray(9.81),
        b=jnp.asarray([0.5, 0.3]),
        Fc=jnp.asarray([0.4, 0.3]),
        v_s=jnp.asarray(0.01),
    )


def _inertias(p: Planar2Params):
    lc1, lc2 = p.l1 / 2, p.l2 / 2
    return lc1, lc2, p.m1 * p.l1**2 / 12, p.m2 * p.l2**2 / 12


def mass_matrix(p: Planar2Params, q):
    """M(q) (kg m²), shape (2, 2)."""
    lc1, lc2, I1, I2 = _inertias(p)
    c2 = jnp.cos(q[1])
    m11 = p.m1 * lc1**2 + I1 + p.m2 * (p.l1**2 + lc2**2 + 2 * p.l1 * lc2 * c2) + I2
    m12 = p.m2 * (lc2**2 + p.l1 * lc2 * c2) + I2
    m22 = tied(q, p.m2 * lc2**2 + I2, c2)
    return mat_like(q, [[m11, m12], [m12, m22]])


def coriolis(p: Planar2Params, q, qd):
    """Christoffel C(q, q̇): h = −m2 l1 lc2 sin q2; C = [[h q̇2, h(q̇1+q̇2)], [−h q̇1, 0]]."""
    _, lc2, _, _ = _inertias(p)
    h = -p.m2 * p.l1 * lc2 * jnp.sin(q[1])
    return mat_like(q, [[h * qd[1], h * (qd[0] + qd[1])], [-h * qd[0], 0]])


def bias_closed_form(p: Planar2Params, q, qd):
    """C(q, q̇) q̇ + G(q) in closed form (N·m): [h q̇2 (2q̇1 + q̇2), −h q̇1²] + G; equal to
    ``coriolis`` times q̇ plus ``gravity`` in exact arithmetic, without the 2 × 2 matrix."""
    _, lc2, _, _ = _inertias(p)
    h = -p.m2 * p.l1 * lc2 * jnp.sin(q[1])
    return like(q, [h * qd[1] * (2 * qd[0] + qd[1]), -h * qd[0] ** 2]) + gravity(p, q)


def potential(p: Planar2Params, q):
    """U(q) = g (m1 lc1 sin q1 + m2 (l1 sin q1 + lc2 sin(q1+q2))) (J)."""
    lc1, lc2, _, _ = _inertias(p)
    return p.g * (
        p.m1 * lc1 * jnp.sin(q[0]) + p.m2 * (p.l1 * jnp.sin(q[0]) + lc2 * jnp.sin(q[0] + q[1]))
    )


def gravity(p: Planar2Params, q):
    """G = ∇U (N·m), shape (2,)."""
    lc1, lc2, _, _ = _inertias(p)
    c1, c12 = jnp.cos(q[0]), jnp.cos(q[0] + q[1])
    return p.g * like(q, [(p.m1 * lc1 + p.m2 * p.l1) * c1 + p.m2 * lc2 * c12, p.m2 * lc2 * c12])


def friction(p: Planar2Params, qd):
    return viscous_coulomb(p.b, p.Fc, p.v_s, qd)


_L1 = _L2 = 0.4  # kinematics use the nominal link lengths (geometry is known exactly)


def forward_kinematics(q):
    """End-effector (x, y) in m."""
    return like(
        q,
        [
            _L1 * jnp.cos(q[0]) + _L2 * jnp.cos(q[0] + q[1]),
            _L1 * jnp.sin(q[0]) + _L2 * jnp.sin(q[0] + q[1]),
        ],
    )


def inverse_kinematics(x):
    """Elbow-down inverse kinematics (q2 ≥ 0) of a point (x, y[, z]); z is ignored."""
    px, py = x[0], x[1]
    c2 = (px**2 + py**2 - _L1**2 - _L2**2) / (2 * _L1 * _L2)
    q2 = jnp.arccos(jnp.clip(c2, -1.0, 1.0))
    q1 = jnp.arctan2(py, px) - jnp.arctan2(_L2 * jnp.sin(q2), _L1 + _L2 * jnp.cos(q2))
    return jnp.stack([q1, q2])


_COMMON = dict(
    joint_names=("q1", "q2"),
    joint_units=("rad", "rad"),
    mass_matrix=mass_matrix,
    friction=friction,
    default_params=default_params,
    forward_kinematics=forward_kinematics,
    inverse_kinematics=inverse_kinematics,
)

bias = with_derivatives_of(matrix_bias(coriolis, gravity), bias_closed_form)
"""C(q, q̇) q̇ + G(q) (N·m): values of the matrix form, derivatives of the closed form."""

PLANAR2 = Plant(
    name="planar2", coriolis=coriolis, gravity=gravity, bias_fn=bias, per_joint=True, **_COMMON
)
PLANAR2_LAGRANGIAN = lagrangian_plant(
    name="planar2_lagrangian", potential=potential, per_joint=True, **_COMMON
)

"""The paper's three-axis R-θ-Z direct-drive robot (Sec. 3, Eqs. 37-39; docs/theory.md §1).

q = (θ, R, Z) in (rad, m, m). Kinetic energy ½J(R)θ̇² + ½(M3+M4)Ṙ² + ½(M4 + m_z)Ż² with
J(R) = I1 + I2 + (M3+M4)R²; potential M4 g Z. ``m_z_extra`` is an optional reflected
ball-screw inertia on Z (kg), zero by default.

The paper gives no masses, inertias or friction: the defaults are docs/theory.md §1's assumptions
(``data/experiments/rtz_circle.toml`` repeats them with their sources).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from smrlc_jax.joints import diag_like, is_joints, like, mat_like, tied
from smrlc_jax.plants.base import (
    Plant,
    lagrangian_plant,
    matrix_bias,
    viscous_coulomb,
    with_derivatives_of,
)


class RTZParams(NamedTuple):
    """Parameters (SI). b, Fc: per axis (θ, R, Z) viscous and Coulomb friction; v_s: tanh speed."""

    I1: jnp.ndarray
    I2: jnp.ndarray
    M3: jnp.ndarray
    M4: jnp.ndarray
    g: jnp.ndarray
    m_z_extra: jnp.ndarray
    b: jnp.ndarray
    Fc: jnp.ndarray
    v_s: jnp.ndarray


def default_params() -> RTZParams:
    """docs/theory.md §1 defaults (assumptions; the paper gives no values)."""
    return RTZParams(
        I1=jnp.asarray(0.1),
        I2=jnp.asarray(0.3),
        M3=jnp.asarray(3.0),
        M4=jnp.asarray(4.0),
        g=jnp.asarray(9.81),
        m_z_extra=jnp.asarray(0.0),
        b=jnp.asarray([1.0, 20.0, 60.0]),
        Fc=jnp.asarray([1.5, 8.0, 15.0]),
        v_s=jnp.asarray(0.01),
    )


def mass_diagonal(p: RTZParams, q):
    """diag M(q) = (I1 + I2 + (M3+M4)R², M3+M4, M4 + m_z) (kg m², kg, kg); shape (3,)."""
    m34 = p.M3 + p.M4
    R = q[1]
    return like(q, [p.I1 + p.I2 + m34 * R**2, tied(q, m34, R), tied(q, p.M4 + p.m_z_extra, R)])


def mass_matrix(p: RTZParams, q):
    """M(q) = diag(mass_diagonal(p, q)); shape (3, 3)."""
    return diag_like(q, mass_diagonal(p, q))


def coriolis(p: RTZParams, q, qd):
    """Christoffel C(q, q̇) (Eq. 16, docs/theory.md §1); C q̇ = [2 m34 R Ṙ θ̇, −m34 R θ̇², 0]."""
    m34 = p.M3 + p.M4
    R = q[1]
    th_d, R_d = qd[0], qd[1]
    z = 0 if is_joints(q) else 0.0 * R  # in an array, the row of zeros carries R's shape
    return mat_like(q, [[m34 * R * R_d, m34 * R * th_d, 0], [-m34 * R * th_d, 0, 0], [z, 0, 0]])


def gravity(p: RTZParams, q):
    """G = [0, 0, M4 g] (N·m, N, N)."""
    return like(q, [0, 0, tied(q, p.M4 * p.g, q[0])])


def bias_closed_form(p: RTZParams, q, qd):
    """C(q, q̇) q̇ + G(q) = [2 m34 R Ṙ θ̇, −m34 R θ̇², M4 g] in closed form (N·m, N, N): equal to
    ``coriolis`` times q̇ plus ``gravity`` in exact arithmetic, without the 3 × 3 matrix."""
    m34R = (p.M3 + p.M4) * q[1]
    th_d, R_d = qd[0], qd[1]
    return like(q, [2.0 * (m34R * R_d) * th_d, -((m34R * th_d) * th_d), tied(q, p.M4 * p.g, m34R)])


bias = with_derivatives_of(matrix_bias(coriolis, gravity), bias_closed_form)
"""C(q, q̇) q̇ + G(q) (N·m, N, N): values of the matrix form, derivatives of the closed form."""


def potential(p: RTZParams, q):
    """U(q) = M4 g Z (J)."""
    return p.M4 * p.g * q[2]


def friction(p: RTZParams, qd):
    return viscous_coulomb(p.b, p.Fc, p.v_s, qd)


def forward_kinematics(q):
    """End-effector position (x, y, z) = (R cos θ, R sin θ, Z) in m."""
    return like(q, [q[1] * jnp.cos(q[0]), q[1] * jnp.sin(q[0]), q[2]])


def inverse_kinematics(x):
    """θ = atan2(y, x), R = √(x² + y²), Z = z (docs/theory.md §2)."""
    return jnp.stack([jnp.arctan2(x[1], x[0]), jnp.sqrt(x[0] ** 2 + x[1] ** 2), x[2]])


_COMMON = dict(
    joint_names=("theta", "R", "Z"),
    joint_units=("rad", "m", "m"),
    mass_matrix=mass_matrix,
    friction=friction,
    default_params=default_params,
    forward_kinematics=forward_kinematics,
    inverse_kinematics=inverse_kinematics,
)

RTZ = Plant(
    name="rtz",
    coriolis=coriolis,
    gravity=gravity,
    bias_fn=bias,
    mass_diagonal=mass_diagonal,
    per_joint=True,
    **_COMMON,
)
"""The R-θ-Z robot in closed form."""

RTZ_LAGRANGIAN = lagrangian_plant(
    name="rtz_lagrangian", potential=potential, per_joint=True, **_COMMON
)
"""The same robot with C and G derived from M(q) and U(q) by autodiff (tested equal to ``RTZ``)."""

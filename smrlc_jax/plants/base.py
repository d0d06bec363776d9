"""The plant interface shared by every robot model (Eq. 1).

    M(q) q̈ + C(q, q̇) q̇ + G(q) + f(q̇) + d_ext = u

A ``Plant`` holds the static structure of a robot (its functions and joint names); the numbers a
user may vary, vmap over or differentiate (masses, inertias, friction) live in a separate
parameter pytree (a NamedTuple of arrays), so the true plant and the nominal model of the SMC are
the same ``Plant`` with two parameter sets.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from smrlc_jax import joints as J
from smrlc_jax.joints import entry, mat_like, matvec, solve_spd

Params = Any


def viscous_coulomb(b, Fc, v_s, qd):
    """Friction f(q̇) = b ⊙ q̇ + F_c ⊙ tanh(q̇ / v_s) (N·m or N); tanh smooths sgn at speed v_s.

    Any per-joint form (``smrlc_jax.joints``): (n,) arrays or ``Joints``."""
    return b * qd + Fc * J.tanh(qd / v_s)


@dataclass(frozen=True)
class Plant:
    """Static description of a robot; every function takes the parameter pytree first.

    mass_matrix(p, q) -> (n, n); coriolis(p, q, q̇) -> (n, n) in the Christoffel form (Eq. 16);
    gravity(p, q) -> (n,); friction(p, q̇) -> (n,); forward_kinematics(q) -> (m,) Cartesian
    end-effector position in m (or None); inverse_kinematics(x) -> (n,) (or None);
    site_rotation(q) -> (3, 3) the end-effector frame's axes in world coordinates (its columns;
    dimensionless), the orientation that goes with forward_kinematics' position (or None; Cartesian
    paths with orientations need it, ``smrlc_jax.paths``).
    velocity_limit: the model's |q̇| limit per joint (rad/s or m/s; a URDF's ``<limit velocity>``),
    the default speed limit of paths from data (``smrlc_jax.paths``), or None.
    cpu_compiler_options: XLA options, as (name, value) pairs, for compiling this plant's
    programs on the CPU (``smrlc_jax.compile_options``; the MJX plants name some).
    per_joint: the functions also take ``Joints`` (``smrlc_jax.joints``): q, q̇, u and the
    per-joint parameters as tuples of per-joint arrays, M(q) as a tuple of rows. The fused
    kernel needs it (closed-form plants written with ``joints.like`` / ``mat_like``).
    """

    name: str
    joint_names: tuple[str, ...]
    joint_units: tuple[str, ...]
    mass_matrix: Callable
    coriolis: Callable
    gravity: Callable
    friction: Callable
    default_params: Callable[[], Params]
    forward_kinematics: Callable | None = None
    inverse_kinematics: Callable | None = None
    bias_fn: Callable | None = None
    acceleration_fn: Callable | None = None
    mass_diagonal: Callable | None = None
    cpu_compiler_options: tuple[tuple[str, object], ...] = ()
    per_joint: bool = False
    site_rotation: Callable | None = None
    velocity_limit: tuple[float, ...] | None = None

    @property
    def n_dof(self) -> int:
        return len(self.joint_names)

    def bias(self, p, q, qd):
        """C(q, q̇) q̇ + G(q), shape (n,) (``bias_fn(p, q, q̇)`` when the plant gives one)."""
        if self.bias_fn is not None:
            return self.bias_fn(p, q, qd)
        return matrix_bias(self.coriolis, self.gravity)(p, q, qd)

    def acceleration(self, p, q, qd, u):
        """q̈ = M(q)⁻¹ (u − C q̇ − G − f(q̇)), shape (n,); u includes any external torque.

        ``acceleration_fn(p, q, q̇, u)`` replaces this when the plant gives one (e.g. MJX)."""
        if self.acceleration_fn is not None:
            return self.acceleration_fn(p, q, qd, u)
        rhs = u - self.bias(p, q, qd) - self.friction(p, qd)
        if self.mass_diagonal is not None:  # M(q) is diagonal: q̈ = rhs / diag M, elementwise
            return rhs / self.mass_diagonal(p, q)
        return solve_spd(self.mass_matrix(p, q), rhs)


def matrix_bias(coriolis: Callable, gravity: Callable) -> Callable:
    """(p, q, q̇) ↦ C(q, q̇) q̇ + G(q), shape (n,), from the matrix C (the default ``Plant.bias``)."""

    def bias(p, q, qd):
        return matvec(coriolis(p, q, qd), qd) + gravity(p, q)

    return bias


def with_derivatives_of(value_fn: Callable, derivative_fn: Callable) -> Callable:
    """A function with ``value_fn``'s values and ``derivative_fn``'s derivatives (forward and
    reverse mode); the two must be the same function in exact arithmetic (tested per plant).

    The plants' C(q, q̇) q̇ + G(q) uses it: values from the Christoffel matrix times q̇ (the
    rounding every result so far was computed with, bit for bit the same on any number of
    devices), derivatives from the closed-form vector, without the 3 × 3 matrix's transposes (a
    faster reverse pass: benchmarks/RESULTS.md).
    """
    f = jax.custom_jvp(value_fn)

    @f.defjvp
    def _jvp(primals, tangents):
        out = value_fn(*primals)
        tan = jax.jvp(derivative_fn, primals, tangents)[1]
        # per joint (``Joints``), an entry may be shared by the rollouts in one form and per
        # rollout in the other: the tangent takes the value's shape
        fit = lambda v, t: jnp.broadcast_to(t, jnp.shape(v)).astype(jnp.result_type(v))
        return out, jax.tree_util.tree_map(fit, out, tan)

    return f


def christoffel_coriolis(mass_matrix: Callable) -> Callable:
    """C(q, q̇) from M(q) by autodiff (Eq. 16): C_ij = ½ Σ_k (∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i) q̇_k.

    With this C, Ṁ − 2C is skew-symmetric (Condition 2).
    """

    def coriolis(p, q, qd):
        if J.is_joints(q):  # per-joint form: ∂M/∂q_k as the tangent along joint k
            return _christoffel_joints(mass_matrix, p, q, qd)
        dM = jax.jacfwd(lambda x: mass_matrix(p, x))(q)  # dM[i, j, k] = ∂M_ij/∂q_k
        return 0.5 * (
            jnp.einsum("ijk,k->ij", dM, qd)
            + jnp.einsum("ikj,k->ij", dM, qd)
            - jnp.einsum("jki,k->ij", dM, qd)
        )

    return coriolis


def _unit(q, k):
    """The tangent e_k of a ``Joints`` q (ones on joint k, zeros elsewhere)."""
    return J.Joints(jnp.ones_like(v) if j == k else jnp.zeros_like(v) for j, v in enumerate(q))


def _christoffel_joints(mass_matrix, p, q, qd):
    """``christoffel_coriolis`` for ``Joints``: one JVP of M(q) per joint (no Jacobian array)."""
    n = len(q)
    q = J.Joints(jnp.asarray(v) for v in q)
    dtype = jnp.result_type(*q)
    as_arrays = lambda A: jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), A)  # no int 0s
    M = lambda x: as_arrays(mass_matrix(p, x))
    dM = [jax.jvp(M, (q,), (_unit(q, k),))[1] for k in range(n)]
    e = lambda k, i, j: entry(dM[k], i, j)  # ∂M_ij/∂q_k
    rows = []
    for i in range(n):
        rows.append(
            [
                0.5 * sum((e(k, i, j) + e(j, i, k) - e(i, j, k)) * qd[k] for k in range(n))
                for j in range(n)
            ]
        )
    return mat_like(q, rows)


def _gradient_joints(potential):
    """∇U(q) in either form: ``jax.grad`` for an (n,) q, one JVP per joint for ``Joints``."""
    grad = jax.grad(potential, argnums=1)

    def gravity(p, q):
        if J.is_joints(q):
            q = J.Joints(jnp.asarray(v) for v in q)
            return J.Joints(
                jax.jvp(lambda x: potential(p, x), (q,), (_unit(q, k),))[1] for k in range(len(q))
            )
        return grad(p, q)

    return gravity


def lagrangian_plant(
    name: str,
    joint_names: tuple[str, ...],
    joint_units: tuple[str, ...],
    mass_matrix: Callable,
    potential: Callable,
    friction: Callable,
    default_params: Callable[[], Params],
    forward_kinematics: Callable | None = None,
    inverse_kinematics: Callable | None = None,
    per_joint: bool = False,
) -> Plant:
    """A plant from a user's M(q) and potential energy U(q): C by Christoffel symbols, G = ∇U.

    per_joint: M, U, friction and kinematics also take ``Joints`` (written with
    ``joints.like`` / ``mat_like``); then the fused kernel can run the plant too."""
    return Plant(
        name=name,
        joint_names=joint_names,
        joint_units=joint_units,
        mass_matrix=mass_matrix,
        coriolis=christoffel_coriolis(mass_matrix),
        gravity=_gradient_joints(potential),
        friction=friction,
        default_params=default_params,
        forward_kinematics=forward_kinematics,
        inverse_kinematics=inverse_kinematics,
        per_joint=per_joint,
    )

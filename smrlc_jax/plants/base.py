"""The plant interface shared by every robot model (Eq. 1).

    M(q) q̈ + C(q, q̇) q̇ + G(q) + f(q̇) + d_ext = u

A ``Plant`` holds the static structure of a robot (its functions and joint names); the numbers a
user may vary, vmap over or differentiate (masses, inertias, friction) live in a separate
parameter pytree (a NamedTuple of arrays), so the true plant and the nominal model of the SMC are
the same ``Plant`` with two parameter sets.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax import joints as J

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
    end-effector position in m (or None); inverse_kinematics(x) -> (n,) (or None).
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


def vec(xs):
    """Stack n scalars (or equal-shape arrays) into a vector along a new last axis, as a sum of
    scaled unit vectors; entries given as the Python number 0 are skipped.

    Same value as ``jnp.stack(xs, -1)``, but elementwise: XLA fuses it into its consumers,
    whereas a concatenate ends a GPU fusion (one more kernel per substep). Its derivative is
    ``jnp.stack`` of the tangents, so that reverse mode transposes it into slices of the
    cotangent; the transpose of the sum of unit vectors would be a reduction per entry, and each
    reduction ends an XLA fusion of the backward pass (benchmarks/bench_grad.py).
    """
    n = len(xs)
    ref = next((x for x in xs if not isinstance(x, int | float)), None)
    if ref is None:
        raise ValueError("vec needs at least one array entry (the Python-number entries are zeros)")
    dtype = jnp.result_type(ref)
    idx = tuple(i for i, x in enumerate(xs) if not (isinstance(x, int | float) and x == 0))
    if not idx:
        return jnp.zeros(jnp.shape(ref) + (n,), dtype)
    shape = jnp.broadcast_shapes(*(jnp.shape(xs[i]) for i in idx))  # entries broadcast together
    arrays = [jnp.broadcast_to(jnp.asarray(xs[i], dtype), shape) for i in idx]
    return _vec(n, idx, *arrays)


def _vec_value(n, idx, *xs):
    out = None
    for i, x in zip(idx, xs, strict=True):
        term = x[..., None] * jnp.asarray(np.eye(n)[i], x.dtype)
        out = term if out is None else out + term
    return out


_vec = functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))(_vec_value)


@_vec.defjvp
def _vec_jvp(n, idx, primals, tangents):
    x0 = primals[0]
    zero = jnp.zeros(jnp.shape(x0), x0.dtype)
    cols = [zero] * n
    for i, t in zip(idx, tangents, strict=True):
        cols[i] = t
    return _vec(n, idx, *primals), jnp.stack(cols, axis=-1)


def mat(rows):
    """An (n, m) matrix from nested lists of scalars, like ``jnp.array(rows)``, via ``vec``."""
    return jnp.moveaxis(vec([vec(r) for r in rows]), -1, -2)


def mat_like(ref, rows):
    """A matrix in the form of ``ref``: ``mat(rows)`` for an array, a tuple of ``Joints`` rows
    (entries given as the Python number 0 kept as such, so products skip them) for ``Joints``."""
    if J.is_joints(ref):
        return tuple(J.Joints(r) for r in rows)
    return mat(rows)


def diag_like(ref, d):
    """diag(d) in the form of ``ref`` (``jnp.diag`` for an array)."""
    if J.is_joints(ref):
        n = len(d)
        return tuple(J.Joints(d[i] if i == j else 0 for j in range(n)) for i in range(n))
    return jnp.diag(d)


def entry(A, i, j):
    """A_ij of a matrix in either form."""
    return A[i][j] if isinstance(A, tuple) else A[..., i, j]


def matvec(A, x):
    """A x for a small (n, n) A as an unrolled sum of columns.

    Elementwise only: a dot call costs more than the product at n ≤ 8, and a reduction ends an
    XLA fusion (on a GPU each ended fusion is another kernel launch per step). A tuple of
    ``Joints`` rows (``mat_like``) with a ``Joints`` x gives a ``Joints``, skipping zero entries.
    """
    if isinstance(A, tuple):
        out = []
        for row in A:
            acc = None
            for a, xj in zip(row, x, strict=True):
                if isinstance(a, int | float) and a == 0:
                    continue
                acc = a * xj if acc is None else acc + a * xj
            out.append(0.0 * x[0] if acc is None else acc)
        return J.Joints(out)
    out = A[..., :, 0] * x[..., 0]
    for j in range(1, A.shape[-1]):
        out = out + A[..., :, j] * x[..., j]
    return out


def unrolled_sum(x, axis=0):
    """Σ over a small static axis as a chain of adds (fusible, unlike a reduction).

    Its derivative is ``jnp.sum`` of the tangent, whose transpose is a broadcast of the
    cotangent; the chain's own transpose would pad each slice back to the full shape and add
    them (quadratic in the axis length; benchmarks/bench_grad.py).
    """
    return _unrolled_sum(axis % jnp.ndim(x), x)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _unrolled_sum(axis, x):
    x = jnp.moveaxis(x, axis, 0)
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out + x[i]
    return out


@_unrolled_sum.defjvp
def _unrolled_sum_jvp(axis, primals, tangents):
    return _unrolled_sum(axis, *primals), jnp.sum(tangents[0], axis=axis)


@jax.custom_jvp
def solve_spd(A, b):
    """x = A⁻¹ b for a small symmetric positive definite A (n, n), by an unrolled Cholesky.

    Elementwise operations only, so XLA fuses them into the step (a LAPACK call per substep
    costs more than the whole step for n ≤ 8). Derivative: ẋ = A⁻¹(ḃ − Ȧx), the same solve
    again, whose reverse mode is cheaper than that of the factorisation's unrolled entries
    (planar2 tuning-loss gradient, batch 64: 0.72 s against 0.90 s; benchmarks/RESULTS.md).
    """
    n = len(A) if isinstance(A, tuple) else A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = entry(A, j, j) - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(d)
        for i in range(j + 1, n):
            L[i][j] = (entry(A, i, j) - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return J.like(b, x)


@solve_spd.defjvp
def _solve_spd_jvp(primals, tangents):
    A, b = primals
    dA, db = tangents
    x = solve_spd(A, b)
    return x, solve_spd(A, db - matvec(dA, x))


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

"""Per-joint values: one closed-loop step for an XLA vector and for a block of kernel rollouts.

The closed-loop step (``smrlc_jax.step``) and the analytic plants are written once, over values
that are either

- an array whose last axis is the joint (``(n,)``, as ``smrlc_jax.sim`` scans them under
  ``jax.vmap``), or
- a ``Joints``: a tuple of n arrays, one per joint, each of any (common, broadcastable) shape.
  The fused Pallas kernel (``smrlc_jax.fused``) evaluates the same step with each joint a
  ``(block,)`` array of rollouts: Triton values need power-of-two shapes, and the joint axis (2
  or 3) is not one.

Arithmetic on ``Joints`` is elementwise per joint (a ``Joints`` with a number or an array
broadcasts it to every joint); ``x[j]`` is joint j in both forms; ``like`` builds a vector in
the form of a reference value; the functions below (``tanh``, ``sign``, ...) take either form.
For arrays they are the ``jax.numpy`` functions themselves, so the XLA step is what it was.
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np


class Joints(tuple):
    """n per-joint arrays with elementwise arithmetic (a pytree: its entries are the leaves)."""

    __slots__ = ()

    def _bin(self, other, op):
        if isinstance(other, Joints):
            return Joints(op(a, b) for a, b in zip(self, other, strict=True))
        return Joints(op(a, other) for a in self)

    def _rbin(self, other, op):
        return Joints(op(other, a) for a in self)

    def __neg__(self):
        return Joints(-a for a in self)

    def __repr__(self):
        return f"Joints{tuple.__repr__(self)}"


def _binary(op):
    return (lambda self, o: self._bin(o, op)), (lambda self, o: self._rbin(o, op))


for _name, _op in (("add", operator.add), ("sub", operator.sub), ("mul", operator.mul),
                   ("truediv", operator.truediv), ("pow", operator.pow)):  # fmt: skip
    _f, _r = _binary(_op)
    setattr(Joints, f"__{_name}__", _f)
    setattr(Joints, f"__r{_name}__", _r)
for _name, _op in (("lt", operator.lt), ("le", operator.le), ("gt", operator.gt),
                   ("ge", operator.ge)):  # fmt: skip
    setattr(Joints, f"__{_name}__", _binary(_op)[0])

jax.tree_util.register_pytree_node(Joints, lambda j: (tuple(j), None), lambda _, c: Joints(c))


def is_joints(x) -> bool:
    return isinstance(x, Joints)


def jmap(f, *xs):
    """f applied per joint when any argument is a ``Joints`` (others broadcast), else f(*xs)."""
    ref = next((x for x in xs if isinstance(x, Joints)), None)
    if ref is None:
        return f(*xs)
    n = len(ref)
    parts = [x if isinstance(x, Joints) else (x,) * n for x in xs]
    return Joints(f(*args) for args in zip(*parts, strict=True))


def like(ref, entries):
    """A vector with the given per-joint entries, in the form of ``ref`` (``Joints`` or array)."""
    if isinstance(ref, Joints):
        return Joints(entries)
    return vec(list(entries))


def tied(ref, x, y):
    """x as an entry of a vector in the form of ``ref``: ``x + 0·y`` for an array ``ref`` (so the
    entry carries y's shape and dependence, as ``vec`` of a constant entry needs), x itself for
    ``Joints`` (where the product would be a wasted multiply-add in every substep)."""
    if isinstance(ref, Joints):
        return x
    return x + 0.0 * y


def split(x, n: int) -> Joints:
    """An (…, n) array as ``Joints`` of its n last-axis slices (a ``Joints`` as it is)."""
    if isinstance(x, Joints):
        return x
    return Joints(x[..., j] for j in range(n))


def stack(x):
    """A ``Joints`` as an array with the joint last (an array as it is)."""
    if isinstance(x, Joints):
        return jnp.stack(jnp.broadcast_arrays(*x), axis=-1)
    return x


def zeros_like(x):
    return jmap(jnp.zeros_like, x)


def _nanmax(a, b):
    """max(a, b) propagating NaN as XLA's maximum does (Triton's maxnumf drops it)."""
    return jnp.where((a >= b) | (a != a), a, b)


def _nanmin(a, b):
    return jnp.where((a <= b) | (a != a), a, b)


def maximum(a, b):
    if isinstance(a, Joints) or isinstance(b, Joints):
        return jmap(_nanmax, a, b)
    return jnp.maximum(a, b)


def minimum(a, b):
    if isinstance(a, Joints) or isinstance(b, Joints):
        return jmap(_nanmin, a, b)
    return jnp.minimum(a, b)


def clip(x, lo, hi):
    """min(max(x, lo), hi) (``jnp.clip``'s order)."""
    return minimum(maximum(x, lo), hi)


def _elementwise(f):
    def g(*xs):
        return jmap(f, *xs)

    g.__name__ = f.__name__
    g.__doc__ = f"``jnp.{f.__name__}`` per joint (either form)."
    return g


abs = _elementwise(jnp.abs)  # noqa: A001
sign = _elementwise(jnp.sign)
tanh = _elementwise(jnp.tanh)
exp = _elementwise(jnp.exp)
sqrt = _elementwise(jnp.sqrt)
cos = _elementwise(jnp.cos)
sin = _elementwise(jnp.sin)


def _round_half_even(x):
    """``jnp.round`` (half to even) from floor and compares, exact in floating point (Triton
    has no rounding primitive)."""
    f = jnp.floor(x)
    d = x - f  # exact: f ≤ x < f + 1
    odd = (f - 2.0 * jnp.floor(0.5 * f)) != 0
    up = (d > 0.5) | ((d == 0.5) & odd)
    return jnp.where(up, f + 1.0, f)


def round(x):  # noqa: A001
    """Round half to even per joint (``jnp.round`` for an array)."""
    if isinstance(x, Joints):
        return jmap(_round_half_even, x)
    return jnp.round(x)


where = _elementwise(jnp.where)


def norm(x):
    """Euclidean norm over the joints: (…) for ``Joints``, ``jnp.linalg.norm`` of an array."""
    if isinstance(x, Joints):
        total = None
        for v in x:
            total = v * v if total is None else total + v * v
        return jnp.sqrt(total)
    return jnp.linalg.norm(x)


def as_dtype(x, dtype):
    return jmap(lambda v: v.astype(dtype) if hasattr(v, "astype") else jnp.asarray(v, dtype), x)


# The small-vector algebra of the step and the plants: elementwise, so that XLA fuses it into the
# step (a dot, a concatenate or a reduction ends a fusion) and Triton takes it per joint.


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
    if is_joints(ref):
        return tuple(Joints(r) for r in rows)
    return mat(rows)


def diag_like(ref, d):
    """diag(d) in the form of ``ref`` (``jnp.diag`` for an array)."""
    if is_joints(ref):
        n = len(d)
        return tuple(Joints(d[i] if i == j else 0 for j in range(n)) for i in range(n))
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
        return Joints(out)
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
    (measured in benchmarks/RESULTS.md).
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
    return like(b, x)


@solve_spd.defjvp
def _solve_spd_jvp(primals, tangents):
    A, b = primals
    dA, db = tangents
    x = solve_spd(A, b)
    return x, solve_spd(A, db - matvec(dA, x))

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

import operator

import jax
import jax.numpy as jnp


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
    from smrlc_jax.plants.base import vec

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

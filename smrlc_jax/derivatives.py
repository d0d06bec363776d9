"""Value and gradient of a scalar loss of a parameter pytree, in reverse or forward mode.

Reverse mode (``jax.value_and_grad``) costs a few forward passes whatever the number of
parameters, but stores (or, under ``jax.checkpoint``, recomputes) the forward's intermediates
and runs a transposed program that XLA fuses less well than the forward. Forward mode pushes
one tangent per parameter entry through the forward pass alongside the primal (``jax.jvp``,
vmapped over the d basis directions): no stored intermediates (memory independent of the number
of steps), every operation stays elementwise and fuses like the forward, and the work grows
with d. Which one is faster depends on the device and on d (benchmarks/bench_grad.py,
benchmarks/RESULTS.md "Gradient"); both give the same derivative to float rounding (tested).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

MODES = ("reverse", "forward")


def value_and_grad_forward(fun: Callable, has_aux: bool = False) -> Callable:
    """Like ``jax.value_and_grad(fun, has_aux=has_aux)`` (first argument, scalar real output),
    computed in forward mode: the primal once and d tangents, d = the number of entries of the
    first argument's leaves. Returns ``(value, grad)`` or ``((value, aux), grad)``; grad has the
    first argument's structure and dtypes."""

    def wrapped(params, *args):
        flat, unravel = ravel_pytree(params)

        def f(x):
            out = fun(unravel(x), *args)
            return out if has_aux else (out, None)

        push = lambda v: jax.jvp(f, (flat,), (v,), has_aux=True)  # (value, tangent, aux)
        basis = jnp.eye(flat.size, dtype=flat.dtype)
        value, tangents, aux = jax.vmap(push, out_axes=(None, 0, None))(basis)
        if jnp.ndim(value) != 0:
            raise TypeError(f"the loss must be a scalar; it has shape {jnp.shape(value)}")
        grad = unravel(tangents)
        return ((value, aux), grad) if has_aux else (value, grad)

    return wrapped


def value_and_grad(fun: Callable, mode: str = "reverse", has_aux: bool = False) -> Callable:
    """``jax.value_and_grad`` (mode 'reverse') or ``value_and_grad_forward`` (mode 'forward')."""
    if mode == "reverse":
        return jax.value_and_grad(fun, has_aux=has_aux)
    if mode == "forward":
        return value_and_grad_forward(fun, has_aux=has_aux)
    raise ValueError(f"gradient mode = {mode!r}; allowed: {list(MODES)}")

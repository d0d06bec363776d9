"""One entry point for a batch of closed-loop runs, on either backend (as MJX's ``impl``).

``xla``: ``jax.vmap`` of ``smrlc_jax.sim.simulate`` (every plant, traces, gradients).
``fused``: the Pallas kernel of ``smrlc_jax.fused`` (plants written per joint, reverse mode too; on a
GPU, several times the XLA path's throughput; interpret mode elsewhere, for tests).
``auto``: the fused kernel on a GPU when the experiment is supported and the batch is at least
``FUSED_MIN_BATCH``, XLA otherwise. Both run the same step functions (``smrlc_jax.step``) and
draw the same noise, so a result does not depend on the backend beyond rounding.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax

from smrlc_jax.batching import batch_size, in_axes
from smrlc_jax.disturbance import Disturbance

BACKENDS = ("auto", "xla", "fused")

FUSED_MIN_BATCH = 1024
"""Smallest batch for which ``auto`` takes the fused kernel on a GPU. A block of the kernel is
128 rollouts and an H100 has 132 SMs, so below about a thousand rollouts most of the chip
idles; benchmarks/bench_fused.py measures the crossover (benchmarks/RESULTS.md)."""


class Choice(NamedTuple):
    """The backend a call ran on, and why (for ``provenance`` in results files)."""

    backend: str  # 'xla' or 'fused'
    requested: str  # what the caller asked for
    reason: str


def on_gpu() -> bool:
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}; allowed: {list(BACKENDS)}")


def choose(exp, disturbance: Disturbance | None = None, batch: int | None = None, *,
           backend: str = "auto") -> Choice:  # fmt: skip
    """Which backend runs ``exp`` (a ``sim.Experiment``) on ``batch`` rollouts.

    ``fused`` on an experiment the kernel does not support raises ``ValueError`` naming the
    option and what to use instead; ``auto`` falls back to XLA and says why."""
    from smrlc_jax import fused

    check_backend(backend)
    if backend == "xla":
        return Choice("xla", backend, "requested")
    problems = fused.unsupported(exp, disturbance)
    if backend == "fused":
        if problems:
            raise ValueError(
                "backend = 'fused' does not run this experiment: "
                + "; ".join(problems)
                + ". Use backend = 'xla' (or 'auto', which falls back to it)"
            )
        return Choice("fused", backend, "requested")
    if problems:
        return Choice("xla", backend, "fell back: " + "; ".join(problems))
    if not on_gpu():
        return Choice(
            "xla", backend, f"fell back: no GPU (default backend {jax.default_backend()!r})"
        )
    if batch is not None and batch < FUSED_MIN_BATCH:
        return Choice(
            "xla", backend, f"fell back: batch {batch} < FUSED_MIN_BATCH = {FUSED_MIN_BATCH}"
        )
    return Choice("fused", backend, "GPU, supported experiment, large batch")


@functools.partial(jax.jit, static_argnames=("exp", "axes", "B"))
def _vmapped(exp, axes, B, gains, plant_params, nominal_params, disturbance, key, init_coeffs):
    from smrlc_jax.sim import simulate

    return jax.vmap(lambda *a: simulate(exp, *a), in_axes=axes, axis_size=B)(
        gains, plant_params, nominal_params, disturbance, key, init_coeffs
    )


def simulate_batch(
    exp,
    gains,
    plant_params,
    nominal_params=None,
    disturbance: Disturbance | None = None,
    key=None,
    init_coeffs=None,
    *,
    backend: str = "auto",
):
    """A batch of runs of ``exp``: each input leaf shared (its shape for one run) or batched
    with a leading axis B; key one key or (B,) keys. Returns (``SimResult`` with a leading batch
    axis B, ``Choice``). ``backend``: 'auto' | 'xla' | 'fused' (see the module docstring)."""
    from smrlc_jax import fused

    B = batch_size(exp, gains, plant_params, nominal_params, disturbance, key)
    choice = choose(exp, disturbance, B, backend=backend)
    if choice.backend == "fused":
        res = fused.simulate_fused(
            exp, gains, plant_params, nominal_params, disturbance, key, init_coeffs
        )
        return res, choice
    axes = in_axes(exp, gains, plant_params, nominal_params, disturbance, key, init_coeffs)
    res = _vmapped(exp, axes, B, gains, plant_params, nominal_params, disturbance, key, init_coeffs)
    return res, choice

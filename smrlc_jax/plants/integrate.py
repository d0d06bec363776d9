"""Integration of one control interval Δt under a held torque (zero-order hold)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

INTEGRATORS = ("semi_implicit_euler", "rk4")


def step(
    plant, p, q, qd, u, dt, substeps: int, method: str = "semi_implicit_euler", rolled: bool = True
):
    """Advance (q, q̇) by dt (s) with torque u (n,) held constant, in ``substeps`` equal substeps.

    ``semi_implicit_euler``: q̇ ← q̇ + h q̈(q, q̇); q ← q + h q̇ (symplectic Euler).
    ``rk4``: classic fourth-order Runge-Kutta on (q, q̇). Returns (q, q̇), each (n,).
    rolled: substeps as a loop (fast on CPU) or unrolled straight-line code (fewer kernel
    launches on GPU); the results are the same.
    """
    h = dt / substeps
    if method == "semi_implicit_euler":

        def sub(state, _):
            q, qd = state
            qd = qd + h * plant.acceleration(p, q, qd, u)
            return (q + h * qd, qd), None

    elif method == "rk4":

        def sub(state, _):
            q, qd = state
            k1q, k1v = qd, plant.acceleration(p, q, qd, u)
            k2q, k2v = (
                qd + 0.5 * h * k1v,
                plant.acceleration(p, q + 0.5 * h * k1q, qd + 0.5 * h * k1v, u),
            )
            k3q, k3v = (
                qd + 0.5 * h * k2v,
                plant.acceleration(p, q + 0.5 * h * k2q, qd + 0.5 * h * k2v, u),
            )
            k4q, k4v = qd + h * k3v, plant.acceleration(p, q + h * k3q, qd + h * k3v, u)
            q = q + (h / 6) * (k1q + 2 * k2q + 2 * k3q + k4q)
            qd = qd + (h / 6) * (k1v + 2 * k2v + 2 * k3v + k4v)
            return (q, qd), None

    else:
        raise ValueError(f"unknown integrator {method!r}; allowed: {list(INTEGRATORS)}")
    # A rolled loop over substeps: XLA's CPU backend splits long straight-line step code into
    # many small kernels, and a loop of one substep is several times faster (benchmarks/).
    if substeps == 1 or not rolled:
        state = (q, qd)
        for _ in range(substeps):
            state = sub(state, None)[0]
        return state
    return jax.lax.scan(sub, (q, qd), None, length=substeps)[0]


def energy(plant, p, q, qd, potential):
    """Total mechanical energy ½q̇ᵀM q̇ + U(q) (J), for integrator checks."""
    return 0.5 * qd @ plant.mass_matrix(p, q) @ qd + potential(p, q) + 0.0 * jnp.sum(q)

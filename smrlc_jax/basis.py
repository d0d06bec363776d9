"""Shape functions and kernels of the learning laws (Eqs. 6-14, 40-42).

All functions are T-periodic in time and work on NumPy or JAX arrays alike (they only use
array operators and ``where``), so the learning tables can be precomputed in float64 NumPy.
"""

from __future__ import annotations

import numpy as np


def periodic_distance(t, tau, T):
    """d_T(t, τ) = |((τ − t + T/2) mod T) − T/2| (s): distance on the circle of length T."""
    return np.abs(np.mod(tau - t + T / 2.0, T) - T / 2.0)


def kernel(t, tau, T, slope):
    """Piecewise-linear periodic kernel K(t, τ) = max(0, 1 − m·d_T(t, τ)) (Eqs. 40-42).

    Eq. 40's third branch is printed with +T; read as −T (docs/theory.md §4) it is this function.
    Its support (the paper's span s) is 2/m: with m = 2 the span is 1 s; ∫K dτ = s/2,
    ∫K² dτ = s/3, and 0 ≤ K ≤ 1.
    """
    return np.maximum(0.0, 1.0 - slope * periodic_distance(t, tau, T))


def hat_functions(t, N, T):
    """Periodic piecewise-linear shape functions Φ_i(t), i = 0..N−1, on nodes τ_i = iT/N (Fig. 2).

    Returns an array of shape t.shape + (N,). Φ_0 ≡ Φ_N on the circle; Σ_i Φ_i(t) = 1.
    """
    t = np.asarray(t, dtype=np.float64)
    nodes = np.arange(N) * (T / N)
    return np.maximum(0.0, 1.0 - periodic_distance(t[..., None], nodes, T) * (N / T))


def fourier_functions(t, n_harmonics, T):
    """Fourier shape functions [1, cos(2πjt/T), sin(2πjt/T)], j = 1..H; shape t.shape + (2H+1,)."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    j = np.arange(1, n_harmonics + 1)
    w = 2.0 * np.pi * j / T
    return np.concatenate([np.ones_like(t), np.cos(w * t), np.sin(w * t)], axis=-1)

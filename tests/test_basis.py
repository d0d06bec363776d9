"""Kernel and shape functions (Eqs. 40-42, Fig. 2)."""

import numpy as np

from smrlc_jax import basis

T, M_SLOPE = 10.0, 2.0
QUAD_TOL = 1e-6  # float64 Riemann sum on a 1e-4 s grid of a piecewise-linear function


def test_kernel_bounds_periodicity_integrals():
    tau = np.arange(0, T, 1e-4)
    for t in (0.0, 0.2, 3.3, 9.8, 10.0):
        K = basis.kernel(t, tau, T, M_SLOPE)
        assert K.max() <= 1.0 and K.min() >= 0.0
        np.testing.assert_allclose(K, basis.kernel(t + T, tau, T, M_SLOPE))
        span = 2.0 / M_SLOPE
        np.testing.assert_allclose(K.sum() * 1e-4, span / 2, atol=QUAD_TOL)
        np.testing.assert_allclose((K**2).sum() * 1e-4, span / 3, atol=QUAD_TOL)


def test_kernel_third_branch_is_corrected():
    """Near t = T the kernel wraps to τ ≈ 0 with value ≤ 1 (Eq. 40 printed with +T reaches ~40)."""
    K = basis.kernel(9.9, np.array([0.0, 0.2, 0.4, 0.5]), T, M_SLOPE)
    np.testing.assert_allclose(K, [0.8, 0.4, 0.0, 0.0], atol=1e-12)


def test_hats_partition_of_unity_and_interpolate():
    t = np.linspace(0, T, 1001)
    Phi = basis.hat_functions(t, 100, T)
    np.testing.assert_allclose(Phi.sum(-1), 1.0, atol=1e-12)
    nodes = np.arange(100) * T / 100
    np.testing.assert_allclose(basis.hat_functions(nodes, 100, T), np.eye(100), atol=1e-12)


def test_fourier_shape():
    F = basis.fourier_functions(np.array([0.0, 2.5]), 3, T)
    assert F.shape == (2, 7)
    np.testing.assert_allclose(F[0], [1, 1, 1, 1, 0, 0, 0], atol=1e-12)

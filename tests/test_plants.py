"""Plants: Christoffel C from M by autodiff equals the closed forms; Condition 2; integrators."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax.plants import PLANAR2, PLANAR2_LAGRANGIAN, PLANTS, RTZ, RTZ_LAGRANGIAN
from smrlc_jax.plants.base import solve_spd
from smrlc_jax.plants.integrate import step

RTOL_F32 = 1e-5  # float32 closed form against autodiff: a few ulps of the larger terms


def _states(plant, n=16, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.0, 1.0, (n, plant.n_dof))
    if plant.name.startswith("rtz"):
        q[:, 1] = rng.uniform(0.1, 0.6, n)  # R > 0
    qd = rng.uniform(-2.0, 2.0, (n, plant.n_dof))
    return jnp.asarray(q, jnp.float32), jnp.asarray(qd, jnp.float32)


@pytest.mark.parametrize("closed,lagr", [(RTZ, RTZ_LAGRANGIAN), (PLANAR2, PLANAR2_LAGRANGIAN)])
def test_christoffel_equals_closed_form(closed, lagr):
    p = closed.default_params()
    q, qd = _states(closed)
    C1 = jax.vmap(lambda a, b: closed.coriolis(p, a, b))(q, qd)
    C2 = jax.vmap(lambda a, b: lagr.coriolis(p, a, b))(q, qd)
    G1 = jax.vmap(lambda a: closed.gravity(p, a))(q)
    G2 = jax.vmap(lambda a: lagr.gravity(p, a))(q)
    np.testing.assert_allclose(C1, C2, rtol=RTOL_F32, atol=1e-5)
    np.testing.assert_allclose(G1, G2, rtol=RTOL_F32, atol=1e-5)


def test_rtz_coriolis_vector_matches_theory():
    """C q̇ = [2 m34 R Ṙ θ̇, −m34 R θ̇², 0] (THEORY §1), float32 rtol 1e-6."""
    p = RTZ.default_params()
    q = jnp.array([0.3, 0.4, 0.1])
    qd = jnp.array([0.7, -0.2, 0.5])
    m34 = 7.0
    expected = [2 * m34 * 0.4 * -0.2 * 0.7, -m34 * 0.4 * 0.7**2, 0.0]
    np.testing.assert_allclose(RTZ.coriolis(p, q, qd) @ qd, expected, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_condition2_skew_symmetry(name):
    """Ṁ − 2C is skew-symmetric (Condition 2) at random states; float32, atol 1e-5 (N·m·s)."""
    plant = PLANTS[name]
    p = plant.default_params()
    q, qd = _states(plant, seed=1)

    def N(q, qd):
        Mdot = jax.jvp(lambda x: plant.mass_matrix(p, x), (q,), (qd,))[1]
        return Mdot - 2 * plant.coriolis(p, q, qd)

    Ns = jax.vmap(N)(q, qd)
    np.testing.assert_allclose(Ns + jnp.swapaxes(Ns, 1, 2), 0.0, atol=1e-5)


def test_non_christoffel_coriolis_breaks_skew_symmetry():
    """A C with the same C q̇ but other entries is not skew (THEORY §1): the check can fail."""
    p = RTZ.default_params()
    q, qd = jnp.array([0.1, 0.4, 0.0]), jnp.array([0.8, 0.3, 0.0])
    m34, R = 7.0, 0.4
    C_alt = jnp.array([[2 * m34 * R * qd[1], 0, 0], [-m34 * R * qd[0], 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(C_alt @ qd, RTZ.coriolis(p, q, qd) @ qd, rtol=1e-6)
    Mdot = jax.jvp(lambda x: RTZ.mass_matrix(p, x), (q,), (qd,))[1]
    N = Mdot - 2 * C_alt
    assert float(jnp.max(jnp.abs(N + N.T))) > 0.1


def test_solve_spd_matches_numpy():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 6):
        A = rng.normal(size=(n, n))
        A = A @ A.T + n * np.eye(n)
        b = rng.normal(size=n)
        np.testing.assert_allclose(
            solve_spd(jnp.asarray(A), jnp.asarray(b)), np.linalg.solve(A, b), rtol=1e-4
        )


def test_integrators_converge_to_each_other():
    """Semi-implicit Euler is first order, RK4 fourth: with fine substeps both approach RK4-coarse."""
    p = PLANAR2.default_params()._replace(b=jnp.zeros(2), Fc=jnp.zeros(2))
    q0, qd0, u = jnp.array([0.2, 0.5]), jnp.array([0.0, 0.0]), jnp.array([1.0, 0.2])

    def run(method, substeps):
        def roll(q, qd):
            for _ in range(50):
                q, qd = step(PLANAR2, p, q, qd, u, 0.002, substeps, method)
            return q

        return np.asarray(jax.jit(roll)(q0, qd0))

    ref = run("rk4", 8)
    err_euler_1 = np.abs(run("semi_implicit_euler", 1) - ref).max()
    err_euler_8 = np.abs(run("semi_implicit_euler", 8) - ref).max()
    err_rk4_1 = np.abs(run("rk4", 1) - ref).max()
    assert err_euler_8 < err_euler_1 / 4  # first order: 8x substeps → ~8x smaller error
    assert err_rk4_1 < err_euler_8

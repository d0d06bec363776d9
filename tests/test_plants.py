"""Plants: Christoffel C from M by autodiff equals the closed forms; Condition 2; integrators."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax.joints import matvec, solve_spd, unrolled_sum, vec
from smrlc_jax.plants import PLANAR2, PLANAR2_LAGRANGIAN, PLANTS, RTZ, RTZ_LAGRANGIAN, planar2, rtz
from smrlc_jax.plants.integrate import step

RTOL_F32 = 1e-5  # float32 closed form against autodiff: a few ulps of the larger terms


def _states(plant, n=16, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.0, 1.0, (n, plant.n_dof))
    if plant.name.startswith("rtz"):
        q[:, 1] = rng.uniform(0.1, 0.6, n)  # R > 0
    qd = rng.uniform(-2.0, 2.0, (n, plant.n_dof))
    return jnp.asarray(q, jnp.float32), jnp.asarray(qd, jnp.float32)


# planar2's closed forms against its Lagrangian in the slow suite (a compilation each); its
# skew symmetry (Condition 2) is checked in the default suite
@pytest.mark.parametrize(
    "closed,lagr",
    [(RTZ, RTZ_LAGRANGIAN), pytest.param(PLANAR2, PLANAR2_LAGRANGIAN, marks=pytest.mark.slow)],
)
def test_christoffel_equals_closed_form(closed, lagr):
    p = closed.default_params()
    q, qd = _states(closed)
    C1 = jax.vmap(lambda a, b: closed.coriolis(p, a, b))(q, qd)
    C2 = jax.vmap(lambda a, b: lagr.coriolis(p, a, b))(q, qd)
    G1 = jax.vmap(lambda a: closed.gravity(p, a))(q)
    G2 = jax.vmap(lambda a: lagr.gravity(p, a))(q)
    np.testing.assert_allclose(C1, C2, rtol=RTOL_F32, atol=1e-5)
    np.testing.assert_allclose(G1, G2, rtol=RTOL_F32, atol=1e-5)


@pytest.mark.parametrize(
    "closed,lagr,module",
    [
        (RTZ, RTZ_LAGRANGIAN, rtz),
        pytest.param(PLANAR2, PLANAR2_LAGRANGIAN, planar2, marks=pytest.mark.slow),
    ],
)
def test_closed_form_bias_equals_matrix_form(closed, lagr, module):
    """C q̇ + G: the closed-form vector equals the closed-form C's and the Christoffel C's matrix
    form; the plant's ``bias`` (matrix-form values, closed-form derivatives) has the matrix
    form's values bit for bit and its reverse-mode derivative to float32 rounding. Compiled, as
    the simulation uses them (less than half the time of running them op by op)."""
    assert closed.bias_fn is not None and lagr.bias_fn is None
    p = closed.default_params()
    q, qd = _states(closed, seed=4)
    w = jnp.arange(1.0, closed.n_dof + 1.0)

    def matrix_form(plant, a, b):
        return matvec(plant.coriolis(p, a, b), b) + plant.gravity(p, a)

    def closed_vec(a, b):
        return module.bias_closed_form(p, a, b)

    def closed_mat(a, b):
        return matrix_form(closed, a, b)

    np.testing.assert_array_equal(
        jax.jit(jax.vmap(lambda a, b: closed.bias(p, a, b)))(q, qd),
        jax.jit(jax.vmap(closed_mat))(q, qd),
    )
    for other in (closed_mat, lambda a, b: matrix_form(lagr, a, b)):
        np.testing.assert_allclose(
            jax.jit(jax.vmap(closed_vec))(q, qd),
            jax.jit(jax.vmap(other))(q, qd),
            rtol=RTOL_F32,
            atol=1e-5,
        )
        g1 = jax.jit(jax.vmap(jax.grad(lambda a, b: w @ closed.bias(p, a, b), argnums=(0, 1))))(
            q, qd
        )
        g2 = jax.jit(jax.vmap(jax.grad(lambda a, b, f=other: w @ f(a, b), argnums=(0, 1))))(q, qd)
        for x, y in zip(g1, g2, strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-4)
    j1 = jax.jit(jax.jacfwd(lambda a: closed.bias(p, a, qd[0])))(q[0])
    j2 = jax.jit(jax.jacfwd(lambda a: closed_mat(a, qd[0])))(q[0])
    np.testing.assert_allclose(j1, j2, rtol=1e-4, atol=1e-4)


def test_vec_and_unrolled_sum_derivatives_equal_stack_and_sum():
    """vec and unrolled_sum carry their own derivative rules (reverse mode transposes them into
    slices and a broadcast): forward and reverse mode equal jnp.stack's and jnp.sum's."""
    rng = np.random.default_rng(5)
    a, b = (jnp.asarray(rng.normal(size=4), jnp.float32) for _ in range(2))
    x = jnp.asarray(rng.normal(size=(5, 4, 3)), jnp.float32)
    W = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)

    def f_vec(a, b):  # a zero entry, a repeated one, a product
        return jnp.sum(W * vec([a * b, 0, jnp.sin(a)]))

    def f_stack(a, b):
        return jnp.sum(W * jnp.stack([a * b, jnp.zeros_like(a), jnp.sin(a)], -1))

    np.testing.assert_allclose(f_vec(a, b), f_stack(a, b), rtol=1e-6)
    for ga, gb in zip(jax.grad(f_vec, (0, 1))(a, b), jax.grad(f_stack, (0, 1))(a, b), strict=True):
        np.testing.assert_allclose(ga, gb, rtol=1e-6)
    np.testing.assert_allclose(
        jax.jacfwd(f_vec)(a, b), jax.jacfwd(f_stack)(a, b), rtol=1e-6, atol=1e-7
    )
    mixed = vec([a, 2.0, jnp.float32(3.0)])  # entries of different shapes broadcast together
    np.testing.assert_array_equal(mixed, jnp.stack([a, 2 + 0 * a, 3 + 0 * a], -1))
    for axis in (0, 1, -1):
        g = jax.grad(lambda y, ax=axis: jnp.sum(jnp.cos(unrolled_sum(y, ax))))(x)
        g_ref = jax.grad(lambda y, ax=axis: jnp.sum(jnp.cos(jnp.sum(y, ax))))(x)
        np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-6)
        jv = jax.jvp(lambda y, ax=axis: unrolled_sum(jnp.sin(y), ax), (x,), (W + 0 * x,))[1]
        jv_ref = jax.jvp(lambda y, ax=axis: jnp.sum(jnp.sin(y), ax), (x,), (W + 0 * x,))[1]
        np.testing.assert_allclose(jv, jv_ref, rtol=1e-5, atol=1e-6)


def test_rtz_coriolis_vector_matches_theory():
    """C q̇ = [2 m34 R Ṙ θ̇, −m34 R θ̇², 0] (docs/theory.md §1), float32 rtol 1e-6."""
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
    """A C with the same C q̇ but other entries is not skew (docs/theory.md §1): the check can
    fail."""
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


def test_solve_spd_derivatives_match_linalg_solve():
    """solve_spd's own derivative rule (ẋ = A⁻¹(ḃ − Ȧx)) equals jnp.linalg.solve's in reverse
    and forward mode, float64."""
    rng = np.random.default_rng(6)
    n = 3
    M = rng.normal(size=(n, n))
    A = jnp.asarray(M @ M.T + n * np.eye(n))
    b = jnp.asarray(rng.normal(size=n))
    w = jnp.asarray(rng.normal(size=n))
    with jax.enable_x64(True):
        A64, b64, w64 = (jnp.asarray(np.asarray(x), jnp.float64) for x in (A, b, w))

        def ours(A, b):
            return w64 @ solve_spd((A + A.T) / 2, b)

        def ref(A, b):
            return w64 @ jnp.linalg.solve((A + A.T) / 2, b)

        for g1, g2 in zip(
            jax.grad(ours, (0, 1))(A64, b64), jax.grad(ref, (0, 1))(A64, b64), strict=True
        ):
            np.testing.assert_allclose(g1, g2, rtol=1e-10, atol=1e-12)
        t = (jnp.ones_like(A64), jnp.arange(1.0, n + 1.0))
        np.testing.assert_allclose(
            jax.jvp(ours, (A64, b64), t)[1], jax.jvp(ref, (A64, b64), t)[1], rtol=1e-10
        )


def test_integrators_converge_to_each_other():
    """Semi-implicit Euler is first order, RK4 fourth: with fine substeps both approach RK4-coarse."""
    p = PLANAR2.default_params()._replace(b=jnp.zeros(2), Fc=jnp.zeros(2))
    q0, qd0, u = jnp.array([0.2, 0.5]), jnp.array([0.0, 0.0]), jnp.array([1.0, 0.2])

    def run(method, substeps):
        def roll(q, qd):  # 50 steps in a loop (not unrolled: one step's code to compile)
            body = lambda _, x: step(PLANAR2, p, *x, u, 0.002, substeps, method)
            return jax.lax.fori_loop(0, 50, body, (q, qd))[0]

        return np.asarray(jax.jit(roll)(q0, qd0))

    ref = run("rk4", 8)
    err_euler_1 = np.abs(run("semi_implicit_euler", 1) - ref).max()
    err_euler_8 = np.abs(run("semi_implicit_euler", 8) - ref).max()
    err_rk4_1 = np.abs(run("rk4", 1) - ref).max()
    assert err_euler_8 < err_euler_1 / 4  # first order: 8x substeps → ~8x smaller error
    assert err_rk4_1 < err_euler_8

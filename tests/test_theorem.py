"""Tests of smrlc_jax.theorem: the bound of Sec. 2.3 in its three conventions
(docs/theory.md §5)."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax.gains import Gains, make_gains
from smrlc_jax.theorem import (
    CONVENTIONS,
    BoundInputs,
    bound,
    bound_report,
    check_decay,
    check_skew_symmetry,
    fit_condition3,
    lambda_max_M,
    lyapunov_paper,
    lyapunov_sound,
    slow_sliding_pole,
    transient_bound,
)

RTOL_F32 = 1e-5  # closed forms evaluated in float32
RTOL_F64 = 1e-10  # closed forms evaluated in float64
RTOL_FD_F64 = 1e-5  # autodiff vs central differences (h = 1e-6 relative), float64
ATOL_SKEW_F32 = 1e-5  # relative residual of a skew-symmetric Ṁ − 2C, float32
RTOL_INEQ_F64 = 1e-4  # slack for V̇ ≤ −2γV + ε with γ computed in float32, checked in float64

PAPER = dict(Lambda=30, Gamma=30, Q=1, K=[100, 350, 380], K_L=[150, 850, 950], delta=0.01)
PAPER_INPUTS = BoundInputs(L0=2.0, L1=0.1, L2=0.1, lambda_max_M=5.0)
SLOW_POLE_30 = (-30 + math.sqrt(30**2 - 4 * 30)) / 2  # ë + 30ė + 30e = 0: −1.0358 1/s


def one_dof(**kw) -> Gains:
    values = dict(Lambda=2.0, Gamma=1.0, K=20.0, Q=1.0, K_L=1.0, delta=0.01)
    values.update(kw)
    return make_gains(1, **values)


# --- hand-computed cases ---------------------------------------------------------------------

# 1 DOF: K = 20, Q = 1, Λ = 2, Γ = 1, L0 = 3, L1 = L2 = 0, λ_max(M) = 2, σ_S = 1 (given).
# ε = (3 − 1)²/(2·20) = 0.1 (both readings, since L0 > q_m).
# R (typofix and paper agree since L1 = 0): R11 = 20/2 = 10, R12 = −σ/2 = −0.5, R13 = 0,
# R22 = σΛ = 2, R23 = σΓ/2 = 0.5, R33 = Γ = 1.
# Schur on R33: S = [[10, −0.5], [−0.5, 2 − 0.5²/1]] = [[10, −0.5], [−0.5, 1.75]].
# Scaled by diag(λ_max(M), σ)^(−1/2) = diag(1/√2, 1): A = [[5, −0.5/√2], [−0.5/√2, 1.75]],
# γ = λ_min(A) = (5 + 1.75)/2 − √(((5 − 1.75)/2)² + 0.5²/2) = 3.375 − √2.765625 = 1.711983.
HAND_GAMMA = 3.375 - math.sqrt(1.625**2 + 0.125)
HAND_EPS = 0.1


def test_hand_one_dof_printed_conventions():
    gains = one_dof()
    inputs = BoundInputs(L0=3.0, L1=0.0, L2=0.0, lambda_max_M=2.0, sigma_s=1.0)
    expected_R = np.array([[10, -0.5, 0], [-0.5, 2, 0.5], [0, 0.5, 1]])
    for convention, expected_bound in [
        ("typofix", math.sqrt(HAND_EPS / (HAND_GAMMA * 1.0))),  # √(ε/(γσ_S)) = 0.241685
        ("paper", math.sqrt(HAND_EPS / (2 * HAND_GAMMA))),  # √(ε/2γ) = 0.170898
    ]:
        r = bound(gains, inputs, convention)
        np.testing.assert_allclose(r.R, expected_R, rtol=RTOL_F32)
        assert bool(r.valid) and bool(r.R_positive_definite)
        np.testing.assert_allclose(r.gamma, HAND_GAMMA, rtol=RTOL_F32)
        np.testing.assert_allclose(r.epsilon, HAND_EPS, rtol=RTOL_F32)
        np.testing.assert_allclose(r.sigma_d, HAND_GAMMA * 2.0, rtol=RTOL_F32)  # γ λ_max(M)
        np.testing.assert_allclose(r.sigma_tau, HAND_GAMMA * 1.0, rtol=RTOL_F32)  # γ σ_S
        assert float(r.sigma_beta) == 0.0
        np.testing.assert_allclose(r.ultimate_bound, expected_bound, rtol=RTOL_F32)
        # R − γ diag(λ_max(M), σ_S, 0) is singular positive semidefinite at the optimum.
        eig = np.linalg.eigvalsh(np.asarray(r.R, np.float64) - HAND_GAMMA * np.diag([2, 1, 0]))
        assert abs(eig[0]) < 1e-5 and eig[1] > 0


def test_hand_one_dof_sound():
    # Same plant, c = 1 (< λ_min(Λ) = 2), σ_S = 1:
    # R_S = [[10, −σ/2, −cσ/2], [·, σ(Λ − c), 0], [·, 0, cσΓ]]
    #     = [[10, −.5, −.5], [−.5, 1, 0], [−.5, 0, 1]];
    # D = blockdiag(2, [[1, c], [c, Γ + cΛ]]) = blockdiag(2, [[1, 1], [1, 3]]).
    # det(R_S − gD) = (10 − 2g)((1 − g)(1 − 3g) − g²) + 0.5(g − 0.5) − 0.25
    #               = −4g³ + 28g² − 41.5g + 9.5; γ = its smallest root (≈ 0.2795).
    # ρ = 1 − c²/(Γ + cΛ) = 1 − 1/3 = 2/3; bound = √(ε/(γσρ)).
    gamma = min(np.roots([-4.0, 28.0, -41.5, 9.5]).real)
    r = bound(one_dof(), BoundInputs(3.0, 0.0, 0.0, 2.0, sigma_s=1.0), "sound", c=1.0)
    np.testing.assert_allclose(
        r.R, [[10, -0.5, -0.5], [-0.5, 1, 0], [-0.5, 0, 1]], rtol=RTOL_F32, atol=1e-7
    )
    np.testing.assert_allclose(r.gamma, gamma, rtol=RTOL_F32)
    np.testing.assert_allclose(r.rho, 2 / 3, rtol=RTOL_F32)
    np.testing.assert_allclose(r.ultimate_bound, math.sqrt(0.1 / (gamma * 2 / 3)), rtol=RTOL_F32)
    # σ_d, σ_τ, σ_β: the diagonal of γD.
    np.testing.assert_allclose(
        [r.sigma_d, r.sigma_tau, r.sigma_beta], [2 * gamma, gamma, 3 * gamma], rtol=RTOL_F32
    )


def test_paper_gains_in_each_convention():
    """docs/theory.md §5.3: sound ≈ 3 mm below the 1.036 1/s cap; printed 1-4 cm, γ far above."""
    gains = make_gains(3, **PAPER)
    eps = (2.0 - 1.0) ** 2 / (2 * 100.0)  # (L0 − q_m)²/(2k_m) = 0.005
    results = {conv: bound(gains, PAPER_INPUTS, conv) for conv in CONVENTIONS}
    for r in results.values():
        assert bool(r.valid)
        np.testing.assert_allclose(r.epsilon, eps, rtol=RTOL_F32)
    sound = results["sound"]
    assert 2.5e-3 < float(sound.ultimate_bound) < 3.5e-3
    assert 0 < float(sound.gamma) < abs(SLOW_POLE_30)
    assert 0 < float(sound.c) < 30 and float(sound.sigma_s) > 0
    rate = bound(gains, PAPER_INPUTS, "sound", objective="rate")
    assert 0.7 < float(rate.gamma) < abs(SLOW_POLE_30)
    assert float(rate.ultimate_bound) > float(sound.ultimate_bound)
    assert 1e-2 < float(results["paper"].ultimate_bound) < 4e-2
    for conv in ("paper", "typofix"):  # the impossible rates of the printed algebra
        assert float(results[conv].gamma) > 5 * abs(SLOW_POLE_30)


# --- validity, ε, and the rate cap ----------------------------------------------------------


def test_indefinite_R_gives_no_bound():
    # K = 0.1 with L1 = 0.1: R(1,1) = k_m/2 − L1 = −0.05 < 0, so R is indefinite for every σ_S, c.
    gains = make_gains(3, **{**PAPER, "K": 0.1})
    for conv in CONVENTIONS:
        r = bound(gains, PAPER_INPUTS, conv)
        assert not bool(r.valid) and not bool(r.R_positive_definite)
        assert float(r.gamma) == 0.0 and math.isinf(float(r.ultimate_bound))
        report = bound_report(r)
        assert report["ultimate_bound"] is None and report["valid"] is False
        assert np.isinf(transient_bound(r, 1.0, jnp.array([0.0, 1.0]))).all()


def test_epsilon_zero_when_Q_dominates_except_paper():
    gains = make_gains(3, **{**PAPER, "Q": 3.0})  # q_m = 3 ≥ L0 = 2
    for conv in ("typofix", "sound"):
        r = bound(gains, PAPER_INPUTS, conv)
        assert float(r.epsilon) == 0.0 and float(r.ultimate_bound) == 0.0 and bool(r.valid)
        np.testing.assert_allclose(r.R[0, 0], 100 - 0.1, rtol=RTOL_F32)  # k_m − L1, no square
    paper = bound(gains, PAPER_INPUTS, "paper")
    np.testing.assert_allclose(paper.epsilon, (2 - 3) ** 2 / 200, rtol=RTOL_F32)  # the artefact
    np.testing.assert_allclose(paper.R[0, 0], 50 - 0.1, rtol=RTOL_F32)
    assert float(paper.ultimate_bound) > 0


def test_layer_offset_adds_to_epsilon():
    gains = make_gains(3, **PAPER)
    offset = float(np.sum(np.ones(3) * 0.01))  # Σ q_i δ_i with Q = 1, δ = 0.01
    inputs = PAPER_INPUTS._replace(sigma_s=2000.0, layer_offset=offset)
    r0 = bound(gains, PAPER_INPUTS._replace(sigma_s=2000.0), "sound", c=0.5)
    r1 = bound(gains, inputs, "sound", c=0.5)
    np.testing.assert_allclose(r1.epsilon, r0.epsilon + offset, rtol=RTOL_F32)
    np.testing.assert_allclose(r1.gamma, r0.gamma, rtol=RTOL_F32)


def test_slow_sliding_pole():
    gains = make_gains(2, **{**PAPER, "K": 100, "K_L": 1, "Lambda": [30, 2], "Gamma": [30, 10]})
    # joint 1: (−30 + √780)/2; joint 2: r² + 2r + 10 has complex roots −1 ± 3j, real part −1.
    np.testing.assert_allclose(slow_sliding_pole(gains), [SLOW_POLE_30, -1.0], rtol=RTOL_F32)


@pytest.mark.parametrize("objective", ["bound", "rate"])
def test_sound_gamma_never_exceeds_slow_pole(objective):
    rng = np.random.default_rng(0)
    for _ in range(20):
        gains = make_gains(
            3,
            Lambda=rng.uniform(0.5, 60, 3),
            Gamma=rng.uniform(0.5, 400, 3),
            K=rng.uniform(5, 500, 3),
            Q=rng.uniform(0.1, 5, 3),
            K_L=1.0,
            delta=0.01,
        )
        low, high = [0.1, 0.0, 0.0, 0.1], [5.0, 0.5, 0.5, 10.0]
        inputs = BoundInputs(*(float(x) for x in rng.uniform(low, high)))
        r = bound(gains, inputs, "sound", objective=objective)
        cap = float(np.min(np.abs(slow_sliding_pole(gains))))
        assert float(r.gamma) <= cap * (1 + RTOL_F32), (float(r.gamma), cap)


# --- the inequality itself, on random states and on the slow mode ----------------------------


def _vdot(gains, inputs, s, e, xi, d, sigma, c=None):
    """V̇ from Eqs. 21-24 with Condition 2 and no learning error; float64 NumPy, (S,)."""
    K, Q, Lam, Gam = (
        np.asarray(x, np.float64) for x in (gains.K, gains.Q, gains.Lambda, gains.Gamma)
    )
    edot = s - Lam * e - Gam * xi
    plant = np.sum(s * (-K * s - Q * np.sign(s) - d), axis=-1)
    if c is None:  # V = ½sᵀMs + ½σ‖e‖²
        return plant + sigma * np.sum(e * edot, axis=-1)
    w_dot = np.sum((e + c * xi) * s - (Lam - c) * e**2 - c * Gam * xi**2, axis=-1)
    return plant + sigma * w_dot


def _random_states(rng, gains, inputs, n=4000):
    scale = lambda: 10.0 ** rng.uniform(-3, 1, (n, 1))
    s, e, xi = (rng.normal(size=(n, 3)) * scale() for _ in range(3))
    U = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    M = inputs.lambda_max_M * np.einsum("kij,kj,klj->kil", U, rng.uniform(0.1, 1, (n, 3)), U)
    Lam, Gam = np.asarray(gains.Lambda, np.float64), np.asarray(gains.Gamma, np.float64)
    edot = s - Lam * e - Gam * xi
    radius = (
        inputs.L0
        + inputs.L1 * np.linalg.norm(edot, axis=-1)
        + inputs.L2 * np.linalg.norm(e, axis=-1)
    )
    d = -radius[:, None] * s / np.linalg.norm(s, axis=-1, keepdims=True)  # the worst d
    return s, e, xi, M, d


def test_sound_inequality_holds_on_random_states_and_printed_one_fails():
    rng = np.random.default_rng(1)
    gains = make_gains(3, **PAPER)
    s, e, xi, M, d = _random_states(rng, gains, PAPER_INPUTS)
    r = bound(gains, PAPER_INPUTS, "sound")
    g, eps, sig, c = (float(x) for x in (r.gamma, r.epsilon, r.sigma_s, r.c))
    V = np.asarray(lyapunov_sound(s, e, xi, M, gains, sig, c), np.float64)
    slack = -2 * g * V + eps - _vdot(gains, PAPER_INPUTS, s, e, xi, d, sig, c)
    assert np.all(slack >= -RTOL_INEQ_F64 * (2 * g * V + eps))
    for conv in ("paper", "typofix"):
        r = bound(gains, PAPER_INPUTS, conv)
        g, eps, sig = float(r.gamma), float(r.epsilon), float(r.sigma_s)
        V = np.asarray(lyapunov_paper(s, e, M, sig), np.float64)
        slack = -2 * g * V + eps - _vdot(gains, PAPER_INPUTS, s, e, xi, d, sig)
        assert np.mean(slack < 0) > 0.05, conv


def test_decay_on_the_slow_sliding_mode():
    """On s ≡ 0, d ≡ 0, e = e0 e^(pt) with p the slow pole: V decays at 2|p| = 2.07 1/s."""
    gains = make_gains(3, **PAPER)
    t = np.linspace(0.0, 1.0, 1001)
    e = 0.1 * np.exp(SLOW_POLE_30 * t)[:, None] * np.ones(3)
    xi = e / SLOW_POLE_30  # then s = (p² + 30p + 30) e / p = 0
    s = np.zeros_like(e)
    M = np.broadcast_to(5.0 * np.eye(3), (t.size, 3, 3))
    sound = bound(gains, PAPER_INPUTS, "sound")
    V_S = lyapunov_sound(s, e, xi, M, gains, sound.sigma_s, sound.c)
    ok = check_decay(V_S, t, sound.gamma, sound.epsilon)
    assert ok.fraction_failed == 0.0 and ok.worst_violation <= 0 and ok.n_intervals == 1000
    paper = bound(gains, PAPER_INPUTS, "paper")
    bad = check_decay(lyapunov_paper(s, e, M, paper.sigma_s), t, paper.gamma, paper.epsilon)
    assert bad.fraction_failed > 0.9 and bad.failure_times[0] == 0.0


def test_check_decay_exact_solution_and_growth():
    gamma, eps = 0.5, 0.2
    t = np.linspace(0.0, 5.0, 501)
    exact = eps / (2 * gamma) + (3.0 - eps / (2 * gamma)) * np.exp(-2 * gamma * t)  # equality
    assert check_decay(exact, t, gamma, eps).fraction_failed == 0.0
    grow = exact.copy()
    grow[300:] = grow[300:] + 0.5 * (t[300:] - t[300])  # V grows at 0.5 per s after t = 3
    res = check_decay(grow, t, gamma, eps)
    assert res.failure_times[0] == pytest.approx(t[300]) and 0 < res.fraction_failed < 1
    assert res.worst_violation == pytest.approx(0.5 + 2 * gamma * (grow[-1] - exact[-1]), rel=0.05)


def test_W_derivative_identity():
    """Ẇ = (e + cξ)ᵀs − eᵀ(Λ − cI)e − cξᵀΓξ exactly, along ė = s − Λe − Γξ, ξ̇ = e."""
    rng = np.random.default_rng(2)
    gains = make_gains(3, **PAPER)
    s, e, xi = (jnp.asarray(rng.normal(size=3), jnp.float32) for _ in range(3))
    c, zero, M = 0.7, jnp.zeros(3), jnp.eye(3)
    W = lambda e, xi: lyapunov_sound(zero, e, xi, M, gains, 1.0, c)
    edot = s - gains.Lambda * e - gains.Gamma * xi
    _, W_dot = jax.jvp(W, (e, xi), (edot, e))
    expected = (
        jnp.dot(e + c * xi, s)
        - jnp.dot((gains.Lambda - c) * e, e)
        - c * jnp.dot(gains.Gamma * xi, xi)
    )
    np.testing.assert_allclose(W_dot, expected, rtol=1e-4)  # float32, terms of size ~30


def test_transient_bound_limits():
    inputs = BoundInputs(3.0, 0.0, 0.0, 2.0, sigma_s=1.0)
    t = jnp.array([0.0, 1e3])
    typo = bound(one_dof(), inputs, "typofix")
    np.testing.assert_allclose(
        transient_bound(typo, 0.5, t),
        [math.sqrt(2 * 0.5 / 1.0), typo.ultimate_bound],
        rtol=RTOL_F32,
    )
    sound = bound(one_dof(), inputs, "sound", c=1.0)  # ρ = 2/3
    np.testing.assert_allclose(
        transient_bound(sound, 0.5, t),
        [math.sqrt(2 * 0.5 / (1.0 * 2 / 3)), sound.ultimate_bound],
        rtol=RTOL_F32,
    )
    paper = bound(one_dof(), inputs, "paper")
    floor = float(paper.epsilon / (2 * paper.gamma))  # ε/2γ = 0.0292
    assert np.isnan(transient_bound(paper, 0.5 * floor, t)).all()  # started on the path
    np.testing.assert_allclose(
        transient_bound(paper, 1.0 + floor, t),
        [1.0 + paper.ultimate_bound, paper.ultimate_bound],
        rtol=RTOL_F32,
    )


# --- gradients and precision ----------------------------------------------------------------


def test_gradient_matches_central_differences_float64():
    with jax.enable_x64(True):
        gains = make_gains(3, **{**PAPER, "Lambda": [30, 25, 35], "Gamma": [30, 28, 32]}).astype(
            jnp.float64
        )
        cases = [
            ({}, PAPER_INPUTS),  # c, σ_S optimised: gradient at the grid optimum held fixed
            ({"c": 0.7}, PAPER_INPUTS._replace(sigma_s=2000.0)),  # c, σ_S given
        ]
        for kw, inputs in cases:
            f = lambda g, inputs=inputs, kw=kw: bound(g, inputs, "sound", **kw).ultimate_bound
            grad = jax.grad(f)(gains)
            assert grad.K.dtype == jnp.float64
            for name in ("K", "Lambda"):
                x = getattr(gains, name)
                fd = []
                for i in range(3):
                    h = 1e-6 * float(x[i])
                    up = f(gains._replace(**{name: x.at[i].add(h)}))
                    down = f(gains._replace(**{name: x.at[i].add(-h)}))
                    fd.append((float(up) - float(down)) / (2 * h))
                np.testing.assert_allclose(getattr(grad, name), fd, rtol=RTOL_FD_F64, atol=1e-12)


def test_float32_matches_float64():
    gains = make_gains(3, **PAPER)
    r32 = bound(gains, PAPER_INPUTS, "sound")
    with jax.enable_x64(True):
        r64 = bound(gains.astype(jnp.float64), PAPER_INPUTS, "sound")
        assert r64.gamma.dtype == jnp.float64
        bound64, gamma64 = float(r64.ultimate_bound), float(r64.gamma)
    assert r32.gamma.dtype == jnp.float32
    # The grid argmax may land on a neighbouring point in float32; the optimum is flat there.
    np.testing.assert_allclose(float(r32.ultimate_bound), bound64, rtol=1e-3)
    np.testing.assert_allclose(float(r32.gamma), gamma64, rtol=5e-2)


def test_bound_report_is_json():
    gains = make_gains(3, **PAPER)
    for conv in CONVENTIONS:
        report = bound_report(bound(gains, PAPER_INPUTS, conv))
        text = json.dumps(report, allow_nan=False)
        back = json.loads(text)
        assert back["convention"] == conv and len(back["R"]) == 3
        assert ("c" in back) == (conv == "sound") and ("rho" in back) == (conv == "sound")
        assert isinstance(back["ultimate_bound"], float)


# --- Condition 2 and Condition 3 ------------------------------------------------------------

# Two-link arm: M = [[a + 2b cos q2, d + b cos q2], [d + b cos q2, d]] with a = 3, b = 1, d = 1
# (det = 2 − cos² q2 > 0). Christoffel C (Eq. 16) = b sin q2 [[−q̇2, −(q̇1 + q̇2)], [q̇1, 0]],
# so Ṁ − 2C = b sin q2 [[0, 2q̇1 + q̇2], [−(2q̇1 + q̇2), 0]] is skew. The wrong C adds
# b sin q2 [[q̇2, −q̇1], [0, 0]], which maps q̇ to 0: same C q̇, not skew.


def _arm_M(q):
    c2 = jnp.cos(q[1])
    return jnp.array([[3 + 2 * c2, 1 + c2], [1 + c2, 1.0]])


def _arm_C(q, qd):
    sn = jnp.sin(q[1])
    return sn * jnp.array([[-qd[1], -(qd[0] + qd[1])], [qd[0], 0.0]])


def _arm_C_wrong(q, qd):
    sn = jnp.sin(q[1])
    return _arm_C(q, qd) + sn * jnp.array([[qd[1], -qd[0]], [0.0, 0.0]])


def test_condition2_christoffel_passes_and_wrong_C_fails():
    rng = np.random.default_rng(3)
    qs = jnp.asarray(rng.uniform(-np.pi, np.pi, (64, 2)), jnp.float32)
    qds = jnp.asarray(rng.normal(size=(64, 2)), jnp.float32)
    for q, qd in zip(qs[:4], qds[:4], strict=True):  # same C q̇
        np.testing.assert_allclose(_arm_C(q, qd) @ qd, _arm_C_wrong(q, qd) @ qd, atol=1e-6)
    good = check_skew_symmetry(_arm_M, _arm_C, qs, qds)
    assert float(good.max_quadratic_form) < ATOL_SKEW_F32
    assert float(good.max_symmetric_part) < ATOL_SKEW_F32 * float(good.scale)
    bad = check_skew_symmetry(_arm_M, _arm_C_wrong, qs, qds)
    assert float(bad.max_quadratic_form) > 0.1 and float(bad.max_symmetric_part) > 0.1


def test_lambda_max_M():
    qs = jnp.linspace(-np.pi, np.pi, 101)[:, None] * jnp.array([0.0, 1.0])
    # λ_max of [[3 + 2c, 1 + c], [1 + c, 1]] is largest at cos q2 = 1: [[5, 2], [2, 1]],
    # λ = 3 + √(4 + 4) = 3 + 2√2.
    np.testing.assert_allclose(lambda_max_M(_arm_M, qs), 3 + 2 * math.sqrt(2), rtol=RTOL_F32)


def _condition3_samples():
    rng = np.random.default_rng(4)
    L = np.array([0.5, 2.0, 3.0])  # the true envelope
    a = np.concatenate([rng.uniform(0, 1, 200), [0, 1, 0, 1]])  # ‖ė‖
    b = np.concatenate([rng.uniform(0, 1, 200), [0, 0, 1, 1]])  # ‖e‖
    w = np.concatenate([rng.uniform(0.3, 1.0, 200), np.ones(4)])  # the corners touch it
    return L, L[0] + L[1] * a + L[2] * b, a, b, w


def test_fit_condition3_lp_recovers_envelope():
    pytest.importorskip("scipy")
    L, env, a, b, w = _condition3_samples()
    fit = fit_condition3(env * w, a, b, method="lp")
    assert fit.method == "lp"
    np.testing.assert_allclose([fit.L0, fit.L1, fit.L2], L, rtol=1e-7)  # float64 HiGHS
    assert np.all(fit.L0 + fit.L1 * a + fit.L2 * b >= env * w)


def test_fit_condition3_grid_fallback():
    L, env, a, b, w = _condition3_samples()
    fit = fit_condition3(env * w, a, b, method="grid")
    assert fit.method == "grid"
    assert np.all(fit.L0 + fit.L1 * a + fit.L2 * b >= env * w)  # holds exactly by construction
    np.testing.assert_allclose([fit.L0, fit.L1, fit.L2], L, rtol=1e-3, atol=1e-3)  # grid, f64

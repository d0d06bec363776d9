"""The stability theorem of Sec. 2.3 (Eqs. 22-35): R, σ_d σ_τ σ_β, γ, ε and the error bounds.

Three readings of the proof (docs/theory.md §5), chosen by ``convention=``:

- ``"paper"``: the printed algebra, literally: R with λ_max(K)L1 in R(1,2), +σ_S λ_min(Γ)/2 in
  R(2,3), λ_max(Γ) in R(3,3), ε = (L0 − q_m)²/(2k_m) and the bound √(ε/2γ) (Eqs. 28-35).
- ``"typofix"``: the same proof with the typos fixed: λ_max(Λ)L1 in R(1,2) (from Eq. 27),
  ε = max(0, L0 − q_m)²/(2k_m), and the bound √(ε/(γσ_S)) that ‖e‖² ≤ 2V/σ_S gives in Eq. 33.
  The sign errors of Eqs. 27-28 (R(2,3), R(3,3)) are kept, so it is still not a valid proof.
- ``"sound"`` (default): a valid proof. V_S = ½sᵀMs + σ_S W with
  W = ½‖e + cξ‖² + ½ξᵀ(Γ + cΛ − c²I)ξ, for which Ẇ = (e + cξ)ᵀs − eᵀ(Λ − cI)e − c ξᵀΓξ exactly.

Notation: e = q − q_d, ξ = ∫₀ᵗ e dt, s = ė + Λe + Γξ (Eq. 19); q_m = λ_min(Q), k_m = λ_min(K),
k_M = λ_max(K). Gains are diagonal (``Gains``, each (n,)), so λ_min/λ_max are min/max over
joints. L0 (units of d: N·m or N), L1 (per unit of ė), L2 (per unit of e) are the Condition-3
constants (‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖); λ_max(M) is the largest eigenvalue of M(q) over the
trajectory. σ_S (Eq. 22's "K_L = σ_S I") is a free analysis weight, not the learning gain.

What every bound here assumes (say so wherever one is shown): the learning is already
favourable (Eq. 25's sᵀα > sᵀÎ, i.e. the learning error is ignored); continuous time with the
exact sgn (sampling and the one-step torque delay are not covered); the boundary layer of Eq. 36
enters only through ``layer_offset``.

Gradients: every function is pure JAX and differentiable w.r.t. the gains and the inputs. Where
c and σ_S are optimised on a grid, the optimiser is found by argmax, its grid coordinates are
passed through ``stop_gradient`` and the result is evaluated again there. The gradient is
therefore the partial derivative at the optimal grid coordinates held fixed (the coordinates
are w = logit(c/λ_min(Λ)) and v = log10(σ_S/σ_ref) with σ_ref = k_m λ_min(Λ), so c and σ_S
move with Λ and K as the grid does). This is the exact derivative of the grid-optimised bound
wherever the grid argmax does not switch, and by the envelope theorem it equals the derivative
of the true optimum to the grid's resolution when that optimum is interior and unique.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax.gains import Gains

CONVENTIONS = ("paper", "typofix", "sound")
OBJECTIVES = ("bound", "rate")

BOUND_NOTE = (
    "continuous-time bound with exact sgn; assumes the learning is already favourable "
    "(Eq. 25), so the learning error is ignored; sampling and torque delay are not covered"
)


class BoundInputs(NamedTuple):
    """Plant-side constants of the bound (scalars).

    L0, L1, L2: Condition 3, ‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖ (L0 in N·m or N; L1 per unit of ė; L2 per
    unit of e). lambda_max_M: λ_max(M(q)) over the trajectory (kg m² or kg). sigma_s: the weight
    σ_S of Eq. 22, or None to optimise it on a log grid. layer_offset: Σ_i q_i δ_i for the
    boundary layer of Eq. 36 (0 for the exact sgn); see ``bound`` for how it enters.
    """

    L0: jnp.ndarray
    L1: jnp.ndarray
    L2: jnp.ndarray
    lambda_max_M: jnp.ndarray
    sigma_s: jnp.ndarray | None = None
    layer_offset: jnp.ndarray = 0.0


def layer_offset(gains: Gains, reaching: str):
    """Σ_i q_i δ_i (W) for the boundary layer of Eq. 36 (``reaching = "boundary"``), else 0.

    gains: ``Gains`` (n,) each, possibly traced (the sum is differentiable in Q and δ).
    """
    if reaching == "boundary":
        return jnp.sum(jnp.asarray(gains.Q) * jnp.asarray(gains.delta))
    return 0.0


def inputs_for(gains: Gains, reaching: str, L0, L1, L2, lambda_max_M, sigma_s=None) -> BoundInputs:
    """The ``BoundInputs`` of a controller: the Condition-3 constants and λ_max(M) as given, and
    the boundary layer's Σ q_i δ_i (``layer_offset``) from the gains when the reaching law is
    "boundary". The one place where the layer offset joins the constants (``smrlc bound``,
    ``smrlc tune`` and ``smrlc sweep`` all come through here, by ``smrlc_jax.bound_inputs``).
    Traceable in the gains."""
    return BoundInputs(
        L0, L1, L2, lambda_max_M, sigma_s, layer_offset=layer_offset(gains, reaching)
    )


@dataclass(frozen=True)
class BoundResult:
    """The bound of one convention; a pytree (``convention`` is static), leaves scalars but R.

    R: (3, 3), the matrix of Eq. 28 (R_S for ``sound``), acting on (‖s‖, ‖e‖, ‖ξ‖).
    R_positive_definite: bool, from the eigenvalues of R. valid: bool, γ > 0 (with 0 < c <
    λ_min(Λ) for sound), which is equivalent to R positive definite (the two agree up to
    rounding at the boundary); when not valid, γ = 0 and ultimate_bound = inf.
    sigma_d, sigma_tau, sigma_beta: Eq. 29 (for ``sound``, the diagonal of γD). gamma: the rate
    of V̇ ≤ −2γV + ε (Eq. 31), 1/s. epsilon: ε of Eq. 31 (units of V̇). ultimate_bound:
    limsup ‖e‖ in the joint units (inf when not valid). sigma_s: the σ_S used, given or
    optimised. c, rho: the ξ weight and the factor of ‖e‖² ≤ 2V_S/(σ_S ρ) (``sound`` only, else
    None).
    """

    convention: str
    R: jnp.ndarray
    R_positive_definite: jnp.ndarray
    valid: jnp.ndarray
    sigma_d: jnp.ndarray
    sigma_tau: jnp.ndarray
    sigma_beta: jnp.ndarray
    gamma: jnp.ndarray
    epsilon: jnp.ndarray
    ultimate_bound: jnp.ndarray
    sigma_s: jnp.ndarray
    c: jnp.ndarray | None = None
    rho: jnp.ndarray | None = None


jax.tree_util.register_dataclass(
    BoundResult,
    data_fields=[
        "R",
        "R_positive_definite",
        "valid",
        "sigma_d",
        "sigma_tau",
        "sigma_beta",
        "gamma",
        "epsilon",
        "ultimate_bound",
        "sigma_s",
        "c",
        "rho",
    ],
    meta_fields=["convention"],
)


class _Eig(NamedTuple):
    """Extreme eigenvalues of the diagonal gains, scalars."""

    k_m: jnp.ndarray
    k_M: jnp.ndarray
    q_m: jnp.ndarray
    lam_m: jnp.ndarray
    lam_M: jnp.ndarray
    gam_m: jnp.ndarray
    gam_M: jnp.ndarray


def _dtype(gains: Gains):
    dtype = jnp.result_type(*gains)
    return dtype if jnp.issubdtype(dtype, jnp.inexact) else jnp.result_type(float)


def _eig(gains: Gains) -> _Eig:
    K, Q, Lam, Gam = gains.K, gains.Q, gains.Lambda, gains.Gamma
    return _Eig(K.min(), K.max(), Q.min(), Lam.min(), Lam.max(), Gam.min(), Gam.max())


def _sym(upper) -> jnp.ndarray:
    """A symmetric 3x3 matrix from its upper triangle given row by row (6 entries)."""
    r11, r12, r13, r22, r23, r33 = upper
    return jnp.stack(
        [jnp.stack([r11, r12, r13]), jnp.stack([r12, r22, r23]), jnp.stack([r13, r23, r33])]
    )


def _safe_sqrt(x):
    """√x for x ≥ 0 with a finite (zero) gradient at x = 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _epsilon(convention, ev: _Eig, inputs: BoundInputs):
    """ε of Eq. 31 and whether the reaching margin L0 − q_m is positive.

    paper: (L0 − q_m)²/(2k_m) as printed (Eq. 34); otherwise max(0, L0 − q_m)²/(2k_m). The
    boundary layer (Eq. 36) adds a constant to V̇: q s²/(|s| + δ) ≥ q|s| − qδ per joint, so
    −sᵀQs_δ ≤ −q_m‖s‖ + Σ q_i δ_i, and ``layer_offset`` = Σ q_i δ_i is added to ε.
    """
    margin = inputs.L0 - ev.q_m
    if convention == "paper":
        reach = margin**2 / (2 * ev.k_m)
    else:
        reach = jnp.maximum(margin, 0.0) ** 2 / (2 * ev.k_m)
    return reach + inputs.layer_offset, margin > 0


def _r11(convention, ev: _Eig, inputs: BoundInputs, margin_positive):
    """R(1,1): k_m/2 − L1 when half of k_m completes the square of Eq. 28, k_m − L1 when
    L0 ≤ q_m (then (L0 − q_m)‖s‖ ≤ 0 needs no square). ``paper`` prints k_m/2 − L1 always."""
    half = ev.k_m / 2 - inputs.L1
    if convention == "paper":
        return half
    return jnp.where(margin_positive, half, ev.k_m - inputs.L1)


def _R_printed(convention, ev: _Eig, inputs: BoundInputs, sigma, r11):
    """R of Eq. 28 as printed (``paper``) or with λ_max(Λ)L1 in R(1,2) (``typofix``)."""
    L1, L2 = inputs.L1, inputs.L2
    cross = (ev.k_M if convention == "paper" else ev.lam_M) * L1
    return _sym(
        (
            r11,
            -(cross + L2 + sigma) / 2,
            -L1 * ev.gam_M / 2,
            sigma * ev.lam_m,
            sigma * ev.gam_m / 2,
            ev.gam_M + 0 * sigma,
        )
    )


def _gamma_printed(R, lambda_max_M, sigma):
    """Largest g with R − g·diag(λ_max(M), σ_S, 0) ⪰ 0 (σ_β = 0 is optimal), closed form.

    With R(3,3) > 0 this is the Schur complement S = R[:2,:2] − r rᵀ/R(3,3) (r = R[:2, 2]):
    g = λ_min(diag(λ_max(M), σ_S)^(−1/2) S diag(λ_max(M), σ_S)^(−1/2)). Negative when R is not
    positive definite. Then σ_d = g λ_max(M) and σ_τ = g σ_S, so γ = min(σ_d/λ_max(M), σ_τ/σ_S)
    (Eq. 35) equals g.
    """
    r = R[:2, 2]
    S = R[:2, :2] - jnp.outer(r, r) / R[2, 2]
    a = S[0, 0] / lambda_max_M
    d = S[1, 1] / sigma
    b = S[0, 1] / jnp.sqrt(lambda_max_M * sigma)
    g = (a + d) / 2 - jnp.sqrt(((a - d) / 2) ** 2 + b**2)
    return jnp.where(R[2, 2] > 0, g, -jnp.inf)


def _R_sound(ev: _Eig, inputs: BoundInputs, sigma, c, r11):
    """R_S of docs/theory.md §5: V̇_S ≤ −xᵀR_S x + ε for x = (‖s‖, ‖e‖, ‖ξ‖)."""
    L1, L2 = inputs.L1, inputs.L2
    return _sym(
        (
            r11,
            -(sigma + ev.lam_M * L1 + L2) / 2,
            -(L1 * ev.gam_M + c * sigma) / 2,
            sigma * (ev.lam_m - c),
            0 * sigma,
            c * sigma * ev.gam_m,
        )
    )


def _D_sound(ev: _Eig, inputs: BoundInputs, sigma, c):
    """D with V_S ≤ ½xᵀDx: blockdiag(λ_max(M), σ_S [[1, c], [c, λ_max(Γ) + c λ_max(Λ)]])."""
    z = 0 * sigma
    return _sym(
        (inputs.lambda_max_M + z, z, z, sigma, sigma * c, sigma * (ev.gam_M + c * ev.lam_M))
    )


def _rho(gains: Gains, c):
    """ρ = min_i (1 − c²/(Γ_i + cΛ_i)): σ_S W ≥ ½σ_S ρ‖e‖² (minimise W over ξ per joint)."""
    return jnp.min(1 - c**2 / (gains.Gamma + c * gains.Lambda))


def _evaluate(convention, gains: Gains, inputs: BoundInputs, sigma, c) -> BoundResult:
    """Everything at one (σ_S, c); c is ignored for ``paper``/``typofix``."""
    ev = _eig(gains)
    eps, margin_positive = _epsilon(convention, ev, inputs)
    r11 = _r11(convention, ev, inputs, margin_positive)
    if convention == "sound":
        R = _R_sound(ev, inputs, sigma, c, r11)
        D = _D_sound(ev, inputs, sigma, c)
        c_ok = (c > 0) & (c < ev.lam_m)
        # D is positive definite for 0 < c < λ_min(Λ); a stand-in keeps the Cholesky finite.
        D_safe = jnp.where(c_ok, D, jnp.eye(3, dtype=D.dtype))
        Lc = jnp.linalg.cholesky(D_safe)
        Li = jax.scipy.linalg.solve_triangular(Lc, jnp.eye(3, dtype=D.dtype), lower=True)
        g_raw = jnp.linalg.eigvalsh(Li @ R @ Li.T)[0]
        rho = _rho(gains, c)
        pd = jnp.linalg.eigvalsh(R)[0] > 0
        valid = c_ok & (sigma > 0) & (g_raw > 0) & (rho > 0)
        g = jnp.where(valid, g_raw, 0.0)
        g_safe = jnp.where(valid, g_raw, 1.0)
        denom = g_safe * sigma * jnp.where(valid, rho, 1.0)
        diag_D = jnp.diagonal(D)
        sd, st, sb = g * diag_D[0], g * diag_D[1], g * diag_D[2]
    else:
        R = _R_printed(convention, ev, inputs, sigma, r11)
        g_raw = _gamma_printed(R, inputs.lambda_max_M, sigma)
        pd = jnp.linalg.eigvalsh(R)[0] > 0
        valid = (sigma > 0) & (g_raw > 0)
        g = jnp.where(valid, g_raw, 0.0)
        g_safe = jnp.where(valid, g_raw, 1.0)
        denom = 2 * g_safe if convention == "paper" else g_safe * sigma
        sd, st, sb = g * inputs.lambda_max_M, g * sigma, 0 * g
        rho = None
        c = None
    bound = jnp.where(valid, _safe_sqrt(eps / denom), jnp.inf)
    return BoundResult(
        convention=convention,
        R=R,
        R_positive_definite=pd,
        valid=valid,
        sigma_d=sd,
        sigma_tau=st,
        sigma_beta=sb,
        gamma=g,
        epsilon=eps,
        ultimate_bound=bound,
        sigma_s=sigma,
        c=c,
        rho=rho,
    )


def _score(result: BoundResult, objective):
    """What the grid maximises: the bound's denominator (ε-free) or the rate γ."""
    if objective == "rate":
        value = result.gamma
    elif result.convention == "paper":
        value = result.gamma
    elif result.convention == "typofix":
        value = result.gamma * result.sigma_s
    else:
        value = result.gamma * result.sigma_s * result.rho
    return jnp.where(result.valid & jnp.isfinite(value), value, -jnp.inf)


@functools.partial(
    jax.jit, static_argnames=("convention", "n_grid", "n_refine", "objective", "sigma_decades")
)
def bound(
    gains: Gains,
    inputs: BoundInputs,
    convention: str = "sound",
    *,
    c=None,
    n_grid: int = 48,
    n_refine: int = 1,
    objective: str = "bound",
    sigma_decades: tuple[float, float] = (-8.0, 4.0),
) -> BoundResult:
    """The theorem's R, σ_d σ_τ σ_β, γ, ε and ultimate bound (Eqs. 28-35) in one convention.

    paper / typofix: R as in Eq. 28 (see the module docstring), γ the largest g with
    R − g·diag(λ_max(M), σ_S, 0) ⪰ 0 (closed form by the Schur complement on R(3,3)),
    σ_d = γλ_max(M), σ_τ = γσ_S, σ_β = 0. Bound √(ε/2γ) (paper, Eq. 35) or √(ε/(γσ_S)) (typofix).
    sound: γ = λ_min(D^(−1/2) R_S D^(−1/2)) (computed with the Cholesky factor of D, same
    eigenvalues), ρ = min_i(1 − c²/(Γ_i + cΛ_i)), bound √(ε/(γσ_S ρ)).

    R(1,1) = k_m/2 − L1, or k_m − L1 when L0 ≤ q_m (not for ``paper``). ε = (L0 − q_m)²/(2k_m)
    (paper, as printed) or max(0, L0 − q_m)²/(2k_m), plus ``inputs.layer_offset`` = Σ q_i δ_i
    for the boundary layer: s_δ gives −sᵀQs_δ ≤ −q_m‖s‖ + Σ q_iδ_i, a constant in V̇ (units of
    power), so it adds to ε and not to L0 − q_m (which is a force).

    Optimisation (unless given): σ_S on a log grid σ_S = σ_ref·10^v, σ_ref = k_m λ_min(Λ),
    v in ``sigma_decades`` (all conventions; ``inputs.sigma_s`` fixes it); for ``sound`` also c
    = u·λ_min(Λ), u = logistic(w), w uniform in [−9, 9] so that both ends of (0, λ_min(Λ)) are
    resolved (``c=`` fixes it). n_grid points per free axis, then ``n_refine`` more grids of
    n_grid points per axis, each spanning ±1 step of the previous grid around the best point.
    ``objective="bound"`` minimises the ultimate bound (it maximises γ for paper, γσ_S for
    typofix, γσ_Sρ for sound, which is ε-free and still ranks points when ε = 0); ``"rate"``
    maximises γ. The optimisers are returned
    (``sigma_s``, ``c``). Gradients: see the module docstring (envelope theorem).

    gains: ``Gains`` of shape (n,) each; inputs: ``BoundInputs`` of scalars. The dtype follows
    the gains (float32 or float64). Jitted; static: convention, n_grid, n_refine, objective,
    sigma_decades, and whether c and inputs.sigma_s are None. Returns a ``BoundResult``.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention {convention!r} unknown; use one of {CONVENTIONS}")
    if objective not in OBJECTIVES:
        raise ValueError(f"objective {objective!r} unknown; use one of {OBJECTIVES}")
    if n_grid < 2:
        raise ValueError(f"n_grid = {n_grid}; give at least 2 points per grid axis")
    if n_refine < 0:
        raise ValueError(f"n_refine = {n_refine}; give 0 or more refinement stages")
    if c is not None and convention != "sound":
        raise ValueError(f"c is a parameter of the sound convention only, not of {convention!r}")
    dtype = _dtype(gains)
    gains = Gains(*(jnp.asarray(g, dtype) for g in gains))
    inputs = BoundInputs(
        *(None if x is None else jnp.asarray(x, dtype) for x in inputs),
    )
    ev = _eig(gains)
    free_sigma = inputs.sigma_s is None
    free_c = convention == "sound" and c is None
    sigma_ref = ev.k_m * ev.lam_m

    def point(w, v):
        sigma = sigma_ref * 10.0**v if free_sigma else inputs.sigma_s
        if convention != "sound":
            c_val = None
        elif free_c:
            c_val = jax.nn.sigmoid(w) * ev.lam_m
        else:
            c_val = jnp.asarray(c, dtype)
        return _evaluate(convention, gains, inputs, sigma, c_val)

    if free_sigma or free_c:
        # Each stage is a grid of n_grid points per free axis, centre ± span; the next stage is
        # centred on the best point so far with span = one step of the previous grid.
        v_lo, v_hi = sigma_decades
        unit = jnp.linspace(-1.0, 1.0, n_grid, dtype=dtype)
        shrink = 2.0 / (n_grid - 1)
        on = jnp.asarray([free_c, free_sigma], dtype)
        centre0 = jnp.asarray([0.0, (v_lo + v_hi) / 2], dtype) * on
        span0 = jnp.asarray([9.0, (v_hi - v_lo) / 2], dtype) * on

        def stage(carry, _):
            centre, span, best_wv, best_score = carry
            W, Vg = jnp.meshgrid(
                centre[0] + span[0] * unit if free_c else centre[:1],
                centre[1] + span[1] * unit if free_sigma else centre[1:],
                indexing="ij",
            )
            scores = jax.vmap(lambda w, v: _score(point(w, v), objective))(W.ravel(), Vg.ravel())
            i = jnp.argmax(scores)
            better = scores[i] > best_score
            best_wv = jnp.where(better, jnp.stack([W.ravel()[i], Vg.ravel()[i]]), best_wv)
            best_score = jnp.maximum(scores[i], best_score)
            return (best_wv, span * shrink, best_wv, best_score), None

        init = (centre0, span0, centre0, jnp.asarray(-jnp.inf, dtype))
        (_, _, best_wv, _), _ = jax.lax.scan(stage, init, None, length=1 + n_refine)
        w_opt, v_opt = jax.lax.stop_gradient(best_wv)
    else:
        w_opt = v_opt = jnp.zeros((), dtype)
    return point(w_opt, v_opt)


def slow_sliding_pole(gains: Gains) -> jnp.ndarray:
    """Slowest pole of ë + Λė + Γe = 0 (the ideal sliding mode s = 0 of Eq. 19), per joint.

    Roots of r² + Λ_i r + Γ_i: the slow one is −2Γ_i/(Λ_i + √(Λ_i² − 4Γ_i)) (the cancellation-
    free form of (−Λ_i + √(Λ_i² − 4Γ_i))/2) when real, and the real part −Λ_i/2 when complex.
    Shape (n,), 1/s, negative. For Λ = Γ = 30: −1.036. No valid γ can exceed min_i |pole_i|:
    on s ≡ 0 with d ≡ 0, V decays exactly at 2|pole| along the slow mode.
    """
    lam, gam = gains.Lambda, gains.Gamma
    disc = lam**2 - 4 * gam
    real = disc >= 0
    root = jnp.sqrt(jnp.where(real, disc, 0.0))
    return jnp.where(real, -2 * gam / (lam + root), -lam / 2)


def transient_bound(result: BoundResult, V0, t) -> jnp.ndarray:
    """Bound on ‖e(t)‖ from V̇ ≤ −2γV + ε (Eqs. 31-33); shape of t, in the joint units.

    typofix / sound: V(t) ≤ e^(−2γt)V(0) + (1 − e^(−2γt))ε/(2γ) (Eq. 32 rearranged, valid for
    every V(0) ≥ 0) and ‖e‖² ≤ 2V/(σ_S ρ), so
    ‖e(t)‖ ≤ √(2/(σ_S ρ)) · √(e^(−2γt)V(0) + (1 − e^(−2γt))ε/(2γ)),
    with ρ = 1 for typofix (V = ½sᵀMs + ½σ_S‖e‖²) and ρ = min_i(1 − c²/(Γ_i + cΛ_i)) for sound
    (σ_S W ≥ ½σ_S ρ‖e‖², minimising W over ξ). V0 is V(0) of that convention's Lyapunov
    function (``lyapunov_paper`` / ``lyapunov_sound``).
    paper: the last line of Eq. 33 as printed, e^(−γt)√(V(0) − ε/2γ)/√σ_S + √(ε/2γ); it takes
    the root of a negative number when V(0) < ε/2γ (a robot started on the path) and returns
    NaN there. Not valid results (γ = 0) give inf.
    """
    t = jnp.asarray(t, dtype=result.gamma.dtype)
    V0 = jnp.asarray(V0, dtype=result.gamma.dtype)
    g = jnp.where(result.valid, result.gamma, 1.0)
    eps, sigma = result.epsilon, result.sigma_s
    if result.convention == "paper":
        value = jnp.exp(-g * t) * jnp.sqrt(V0 - eps / (2 * g)) / jnp.sqrt(sigma) + jnp.sqrt(
            eps / (2 * g)
        )
    else:
        rho = 1.0 if result.rho is None else result.rho
        V = jnp.exp(-2 * g * t) * V0 - jnp.expm1(-2 * g * t) * eps / (2 * g)
        value = jnp.sqrt(2 / (sigma * rho)) * _safe_sqrt(V)
    return jnp.where(result.valid, value, jnp.inf)


def lyapunov_paper(s, e, M, sigma_s) -> jnp.ndarray:
    """V = ½sᵀMs + ½σ_S‖e‖² (Eq. 22 with K_L = σ_S I) along a trace.

    s, e: (T, n); M: (T, n, n); returns (T,). Any leading axes work the same way.
    """
    return 0.5 * jnp.einsum("...i,...ij,...j->...", s, M, s) + 0.5 * sigma_s * jnp.sum(
        e**2, axis=-1
    )


def lyapunov_sound(s, e, xi, M, gains: Gains, sigma_s, c) -> jnp.ndarray:
    """V_S = ½sᵀMs + σ_S W, W = ½‖e + cξ‖² + ½ξᵀ(Γ + cΛ − c²I)ξ (docs/theory.md §5), along a
    trace.

    s, e, xi (= ∫e dt): (T, n); M: (T, n, n); gains: ``Gains`` (n,) each; returns (T,).
    """
    kinetic = 0.5 * jnp.einsum("...i,...ij,...j->...", s, M, s)
    W = 0.5 * jnp.sum((e + c * xi) ** 2, axis=-1) + 0.5 * jnp.sum(
        (gains.Gamma + c * gains.Lambda - c**2) * xi**2, axis=-1
    )
    return kinetic + sigma_s * W


class DecayCheck(NamedTuple):
    """Result of ``check_decay``: host-side NumPy values."""

    fraction_failed: float  # share of the T−1 intervals where V̇ > −2γV + ε
    worst_violation: float  # max over intervals of V̇ + 2γV − ε (units of V per s; ≤ 0 is fine)
    failure_times: np.ndarray  # (n_failed,) start times t_k of the failing intervals
    n_intervals: int


def check_decay(V, t, gamma, epsilon, *, rtol: float = 1e-6, atol: float = 0.0) -> DecayCheck:
    """Check V̇ ≤ −2γV + ε (Eq. 31) on a sampled trace by one-step finite differences.

    On each interval [t_k, t_k+1] of length h, the finite-difference residual is
    r_k = (V_k+1 − e^(−2γh)V_k − (1 − e^(−2γh))ε/(2γ)) / h,
    which tends to V̇ + 2γV − ε as h → 0, and which is ≤ 0 for every trace satisfying the
    inequality (the comparison lemma over one interval), so an exact solution of V̇ = −2γV + ε
    is never flagged (the plain difference quotient would flag it at O(h²)). An interval fails
    when r_k > atol + rtol·(|V_k+1| + |V_k| + (1 − e^(−2γh))ε/(2γ))/h, the second term being
    rounding in the three terms of r_k. V, t: (T,) arrays (NumPy or JAX); gamma, epsilon:
    scalars. Host-side.
    """
    V = np.asarray(V, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    gamma, epsilon = float(gamma), float(epsilon)
    h = np.diff(t)
    if np.any(h <= 0):
        raise ValueError("t must be strictly increasing")
    decay = np.exp(-2 * gamma * h)
    gain = -np.expm1(-2 * gamma * h) / (2 * gamma) if gamma > 0 else h
    residual = (V[1:] - decay * V[:-1] - gain * epsilon) / h
    scale = (np.abs(V[1:]) + np.abs(V[:-1]) + gain * abs(epsilon)) / h
    failed = residual > atol + rtol * scale
    return DecayCheck(
        fraction_failed=float(np.mean(failed)) if failed.size else 0.0,
        worst_violation=float(np.max(residual)) if residual.size else -math.inf,
        failure_times=t[:-1][failed],
        n_intervals=int(residual.size),
    )


class SkewSymmetryCheck(NamedTuple):
    """Result of ``check_skew_symmetry``; scalars."""

    max_quadratic_form: jnp.ndarray  # max over samples and unit x of |xᵀ(Ṁ−2C)x|, / scale
    max_symmetric_part: jnp.ndarray  # max over samples of max_ij |(Ṁ−2C) + (Ṁ−2C)ᵀ|
    scale: jnp.ndarray  # max over samples of ‖Ṁ‖₂ + 2‖C‖₂


def check_skew_symmetry(mass_matrix, coriolis, qs, qds) -> SkewSymmetryCheck:
    """Condition 2: xᵀ(Ṁ − 2C)x = 0 for every x, i.e. Ṁ − 2C is skew-symmetric.

    mass_matrix(q) -> (n, n), coriolis(q, q̇) -> (n, n); qs, qds: (S, n) sample states.
    Ṁ = Σ_k ∂M/∂q_k q̇_k by ``jax.jvp``. max over unit x of |xᵀNx| is the spectral radius of the
    symmetric part of N = Ṁ − 2C, so it is computed exactly (no random x). Testing only x = q̇
    would miss a wrong C with the right C q̇. A pass is max_quadratic_form at rounding level.
    """

    def one(q, qd):
        Mdot = jax.jvp(mass_matrix, (q,), (qd,))[1]
        C = coriolis(q, qd)
        N = Mdot - 2 * C
        sym = N + N.T
        quad = jnp.max(jnp.abs(jnp.linalg.eigvalsh(0.5 * sym)))
        scale = jnp.linalg.norm(Mdot, 2) + 2 * jnp.linalg.norm(C, 2)
        return quad, jnp.max(jnp.abs(sym)), scale

    quad, sym, scale = jax.jit(jax.vmap(one))(jnp.asarray(qs), jnp.asarray(qds))
    top = jnp.max(scale)
    tiny = jnp.finfo(top.dtype).tiny
    return SkewSymmetryCheck(jnp.max(quad) / jnp.maximum(top, tiny), jnp.max(sym), top)


def lambda_max_M(mass_matrix, qs) -> jnp.ndarray:
    """λ_max(M) over samples: max_k of the largest eigenvalue of M(q_k); qs: (S, n). Scalar."""
    top = jax.jit(jax.vmap(lambda q: jnp.linalg.eigvalsh(mass_matrix(q))[-1]))
    return jnp.max(top(jnp.asarray(qs)))


class Condition3Fit(NamedTuple):
    """Condition-3 constants, ‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖ at every sample, and how they were found."""

    L0: float
    L1: float
    L2: float
    method: str  # "lp" (scipy.optimize.linprog, HiGHS) or "grid" (the NumPy fallback)


def _lp_scipy(d, a, b):
    from scipy.optimize import linprog

    n = d.size
    cost = np.array([1.0, a.mean(), b.mean()])
    A_ub = -np.column_stack([np.ones(n), a, b])
    res = linprog(cost, A_ub=A_ub, b_ub=-d, bounds=[(0, None)] * 3, method="highs")
    if not res.success:
        raise RuntimeError(f"linprog failed: {res.message}")
    return np.maximum(res.x[1], 0.0), np.maximum(res.x[2], 0.0)


def _lp_grid(d, a, b, n_grid, n_zoom):
    """Minimise F(L1, L2) = L0(L1, L2) + L1 ā + L2 b̄, L0 = max(0, max_k(d_k − L1a_k − L2b_k)).

    F is convex; the search zooms a (n_grid × n_grid) grid by half around the best point
    n_zoom times inside [0, max d/a] × [0, max d/b] (beyond those ends L0 cannot fall).
    """
    hi1 = np.max(d[a > 0] / a[a > 0]) if np.any(a > 0) else 0.0
    hi2 = np.max(d[b > 0] / b[b > 0]) if np.any(b > 0) else 0.0
    lo = np.zeros(2)
    hi = np.array([hi1, hi2])
    best = np.zeros(2)
    for _ in range(n_zoom):
        g1 = np.linspace(lo[0], hi[0], n_grid)
        g2 = np.linspace(lo[1], hi[1], n_grid)
        A, B = np.meshgrid(g1, g2, indexing="ij")
        resid = d[None, None, :] - A[..., None] * a - B[..., None] * b
        F = np.maximum(resid.max(axis=-1), 0.0) + A * a.mean() + B * b.mean()
        i, j = np.unravel_index(np.argmin(F), F.shape)
        best = np.array([g1[i], g2[j]])
        half = (hi - lo) / 4
        lo = np.maximum(best - half, 0.0)
        hi = np.minimum(best + half, np.array([hi1, hi2]))
    return best[0], best[1]


def fit_condition3(
    d_norm, edot_norm, e_norm, *, method: str = "auto", n_grid: int = 41, n_zoom: int = 40
) -> Condition3Fit:
    """Smallest Condition-3 envelope ‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖ holding at every sample.

    A linear program: minimise the mean over samples of the envelope, L0 + L1·mean‖ė‖ +
    L2·mean‖e‖, subject to L0 + L1‖ė_k‖ + L2‖e_k‖ ≥ ‖d_k‖ for every k and L0, L1, L2 ≥ 0.
    method "lp": scipy.optimize.linprog (HiGHS), exact; "grid": NumPy only, a zooming grid over
    (L1, L2) with L0 = max(0, max_k residual), which is exact for the L1, L2 it picks, so the
    envelope always holds, while the objective is optimal only to the grid's resolution;
    "auto": "lp" when scipy imports, else "grid". After either, L0 is raised to the largest
    residual so that the envelope holds at every sample despite solver tolerances.
    Inputs: (S,) arrays of norms. Host-side; returns a ``Condition3Fit`` of Python floats.
    """
    d = np.asarray(d_norm, dtype=np.float64).ravel()
    a = np.asarray(edot_norm, dtype=np.float64).ravel()
    b = np.asarray(e_norm, dtype=np.float64).ravel()
    if not (d.size == a.size == b.size) or d.size == 0:
        raise ValueError(f"give equal, non-empty sample arrays; got {d.size}, {a.size}, {b.size}")
    if method == "auto":
        try:
            import scipy.optimize  # noqa: F401

            method = "lp"
        except ImportError:
            method = "grid"
    if method == "lp":
        L1, L2 = _lp_scipy(d, a, b)
    elif method == "grid":
        L1, L2 = _lp_grid(d, a, b, n_grid, n_zoom)
    else:
        raise ValueError(f"method {method!r} unknown; use 'auto', 'lp' or 'grid'")
    L0 = max(0.0, float(np.max(d - L1 * a - L2 * b)))
    return Condition3Fit(L0, float(L1), float(L2), method)


def _float_or_none(x):
    v = float(x)
    return v if math.isfinite(v) else None


def bound_report(result: BoundResult) -> dict:
    """A JSON-serialisable dict of plain Python values for the CLI.

    Keys: convention, valid, R (3x3 list), R_positive_definite, sigma_d, sigma_tau, sigma_beta,
    gamma, epsilon, ultimate_bound (None when no bound), sigma_s, note; for sound also c, rho.
    Non-finite numbers become None.
    """
    valid = bool(result.valid)
    report = {
        "convention": result.convention,
        "valid": valid,
        "R": np.asarray(result.R, dtype=np.float64).tolist(),
        "R_positive_definite": bool(result.R_positive_definite),
        "sigma_d": _float_or_none(result.sigma_d),
        "sigma_tau": _float_or_none(result.sigma_tau),
        "sigma_beta": _float_or_none(result.sigma_beta),
        "gamma": _float_or_none(result.gamma),
        "epsilon": _float_or_none(result.epsilon),
        "ultimate_bound": _float_or_none(result.ultimate_bound) if valid else None,
        "sigma_s": _float_or_none(result.sigma_s),
        "note": BOUND_NOTE,
    }
    if result.convention == "sound":
        report["c"] = _float_or_none(result.c)
        report["rho"] = _float_or_none(result.rho)
    return report

"""The learning laws of SMRLC as linear maps of a coefficient array (Eqs. 7-8, 11-14, 43-45).

Every law keeps coefficients Ĉ of shape (M, n) and, at learning instant k̄ (time t̄ = k̄·aΔt),
1. updates Ĉ_i ← Ĉ_i − K_L ⊙ U[k̄, i] · S with S = Σ_{j=k−a+1..k} s(j)Δt (Eq. 45), then
2. synthesises ŵ_d(k̄) = Σ_i W[k̄, i] Ĉ_i (Eq. 43 with Eq. 44 substituted), held for a steps.

Laws (docs/theory.md §4):
- ``nodal`` (default): the paper's method with the coefficients read as nodal values of Î
  (Eqs. 13-14, 43-45); U[k̄, i] = K(t̄, τ_i), W[k̄, i] = Σ_l K(t̄, τ_l) Φ_i(τ_l) aΔt.
- ``messner``: the integral-transform law (Eqs. 11-12) with Î on the learning grid τ_l;
  U[k̄, l] = K(t̄, τ_l), W[k̄, l] = K(t̄, τ_l) aΔt (on a periodic grid the trapezoid of Eq. 43
  equals this rectangle rule).
- ``direct``: direct shape-function feedforward (Eqs. 7-8), U = W = Φ_i(t̄) (hats or Fourier).

U and W are banded for the kernel and hat laws: at t̄ only the coefficients within about
s_K/2 + T/N of t̄ are touched. ``layout`` finds the band and checks that it is shift-invariant
from one block of R learning steps to the next, so that the simulator can keep the band in a
fixed window of a rotating coefficient array (static slices, no gather or scatter).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from smrlc_jax import basis
from smrlc_jax import joints as J

LAWS = ("nodal", "messner", "direct")
SHAPES = ("hat", "fourier")


@dataclass(frozen=True)
class LearningLaw:
    """Static description of a learning law.

    law: one of LAWS; N: number of shape functions (nodes) for nodal and direct-hat;
    kernel_slope: m of Eqs. 40-42 (1/s), span 2/m; shape: 'hat' or 'fourier' (direct law);
    n_harmonics: Fourier harmonics H (2H+1 functions) for shape='fourier'.

    Robust modifications (not in the paper; all off by default, so the paper's method is exact):
    leakage σ (1/s): σ-modification dĈ/dt = −K_L K s − σĈ, every coefficient decays at rate σ;
    dead_zone d (units of s): learning uses sgn(s)·max(|s| − d, 0), so it stops inside |s| ≤ d;
    projection c_max: coefficients are clipped to [−c_max, c_max] after each update;
    lowpass_hz f_c (Hz): the learned feedforward passes a first-order low-pass (a causal
    Q-filter) at the learning rate, ŵ ← ŵ + α(ŵ_new − ŵ), α = 1 − exp(−2π f_c aΔt).
    """

    law: str = "nodal"
    N: int = 100
    kernel_slope: float = 2.0
    shape: str = "hat"
    n_harmonics: int = 20
    leakage: float = 0.0
    dead_zone: float = 0.0
    projection: float = 0.0
    lowpass_hz: float = 0.0

    @property
    def kernel_span(self) -> float:
        return 2.0 / self.kernel_slope


def learning_signal(s, law: LearningLaw):
    """What the learning integrates: s, or sgn(s)·max(|s| − d, 0) with a dead zone d (any
    per-joint form, ``smrlc_jax.joints``)."""
    if law.dead_zone > 0:
        return J.sign(s) * J.maximum(J.abs(s) - law.dead_zone, 0.0)
    return s


def update_coefficients(C, U, S, K_L, law: LearningLaw, decay: float):
    """One learning instant on coefficients C (Eq. 45): Ĉ ← Ĉ − K_L ⊙ U · S, elementwise.

    Broadcasting does the rest: C (B, n) with U (B, 1) and S (1, n) (the XLA window), or one
    coefficient row per joint with U a scalar weight (the fused kernel). decay = exp(−σ aΔt)
    applies the leakage first; the projection clips to [−c_max, c_max] after.
    """
    if law.leakage > 0:
        C = C * decay
    C = C - K_L * U * S
    if law.projection > 0:
        C = J.clip(C, -law.projection, law.projection)
    return C


def held_feedforward(w_hat, w_new, law: LearningLaw, alpha: float):
    """ŵ_d held until the next learning instant: ŵ_new, or low-passed ŵ + α(ŵ_new − ŵ)."""
    if law.lowpass_hz > 0:
        return w_hat + alpha * (w_new - w_hat)
    return w_new


@functools.lru_cache(maxsize=32)
def tables(law: LearningLaw, T: float, dt: float, a: int) -> tuple[np.ndarray, np.ndarray]:
    """The update and synthesis matrices (U, W), float64 of shape (n_τ, M), n_τ = T/(aΔt)."""
    n_tau = int(round(T / (a * dt)))
    t_bar = np.arange(n_tau) * (a * dt)
    if law.law == "nodal":
        nodes = np.arange(law.N) * (T / law.N)
        U = basis.kernel(t_bar[:, None], nodes[None, :], T, law.kernel_slope)
        K_grid = basis.kernel(t_bar[:, None], t_bar[None, :], T, law.kernel_slope)  # (n_τ, n_τ)
        Phi_grid = basis.hat_functions(t_bar, law.N, T)  # (n_τ, N)
        W = (K_grid @ Phi_grid) * (a * dt)
    elif law.law == "messner":
        U = basis.kernel(t_bar[:, None], t_bar[None, :], T, law.kernel_slope)
        W = U * (a * dt)
    elif law.law == "direct":
        if law.shape == "hat":
            U = basis.hat_functions(t_bar, law.N, T)
        elif law.shape == "fourier":
            U = basis.fourier_functions(t_bar, law.n_harmonics, T)
        else:
            raise ValueError(f"unknown shape functions {law.shape!r}; allowed: {list(SHAPES)}")
        W = U
    else:
        raise ValueError(f"unknown learning law {law.law!r}; allowed: {list(LAWS)}")
    return U, W


class Layout(NamedTuple):
    """How the simulator walks the coefficients during one period.

    The period's n_τ learning steps are split into n_blocks blocks of R steps. During block j
    the rotating array C_rot (M, n) holds C_rot[m] = Ĉ[(j·shift − h + m) mod M]; the window
    C_rot[:B] holds every coefficient that block j touches; u_loc, w_loc (R, B) are the rows of
    U, W in window coordinates. After the block, C_rot is rolled by −shift. A dense layout
    (n_blocks = 1, B = M, shift = h = 0) is the general fallback.
    """

    R: int
    n_blocks: int
    B: int
    h: int
    shift: int
    u_loc: np.ndarray
    w_loc: np.ndarray

    @property
    def banded(self) -> bool:
        return self.n_blocks > 1


def dense_layout(U: np.ndarray, W: np.ndarray) -> Layout:
    return Layout(R=U.shape[0], n_blocks=1, B=U.shape[1], h=0, shift=0, u_loc=U, w_loc=W)


def block_layout(n_tau: int, n_blocks: int) -> tuple[int, int]:
    """(R, n_blocks) for a controller without learning: blocks only organise the loop."""
    return n_tau // n_blocks, n_blocks


def _choose_R(n_tau: int, M: int, min_R: int) -> tuple[int, int]:
    g = math.gcd(n_tau, M)
    R_min, shift_min = n_tau // g, M // g
    for m in range(1, g + 1):
        if g % m == 0 and R_min * m >= min_R:
            return R_min * m, shift_min * m
    return n_tau, M


def layout(U: np.ndarray, W: np.ndarray, *, min_R: int = 8, tol: float = 1e-12) -> Layout:
    """The banded, shift-invariant layout of (U, W) if one exists, else the dense layout."""
    n_tau, M = U.shape
    R, shift = _choose_R(n_tau, M, min_R)
    n_blocks = n_tau // R
    if n_blocks < 2:
        return dense_layout(U, W)
    support = (np.abs(U) + np.abs(W)) > 0
    offsets = np.nonzero(support[:R].any(axis=0))[0]
    off = ((offsets + M // 2) % M) - M // 2  # signed offsets from the block's first coefficient
    lo, hi = int(off.min()), int(off.max())
    B = hi - lo + 1
    if B >= M:
        return dense_layout(U, W)
    h = -lo
    cols = (np.arange(B) - h) % M
    u_loc, w_loc = U[:R, cols], W[:R, cols]
    U_rec, W_rec = np.zeros_like(U), np.zeros_like(W)
    for j in range(n_blocks):
        c = (j * shift + np.arange(B) - h) % M
        U_rec[j * R : (j + 1) * R][:, c] = u_loc
        W_rec[j * R : (j + 1) * R][:, c] = w_loc
    scale = max(np.abs(U).max(), np.abs(W).max(), 1e-300)
    if max(np.abs(U_rec - U).max(), np.abs(W_rec - W).max()) > tol * scale:
        return dense_layout(U, W)
    return Layout(R=R, n_blocks=n_blocks, B=B, h=h, shift=shift, u_loc=u_loc, w_loc=w_loc)

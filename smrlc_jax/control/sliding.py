"""Sliding surface (Eqs. 2, 19, 46) and reaching law (Eqs. 3, 36)."""

from __future__ import annotations

from smrlc_jax import joints as J

REACHING = ("sign", "boundary")


def sliding_surface(e, e_prev, xi, Lambda, Gamma, dt):
    """Discrete sliding variable (Eq. 46): s = (e − e_prev)/Δt + Λe + Γξ.

    e, e_prev, xi (= Σ_{i≤k} e(i)Δt, this step included), Lambda, Gamma: (n,). Returns (s, ė).
    """
    e_dot = (e - e_prev) / dt
    return e_dot + Lambda * e + Gamma * xi, e_dot


def reaching_law(s, Q, delta, mode: str):
    """The switching term Q sgn(s) (Eq. 20) or Q s/(|s| + δ) with the boundary layer (Eq. 36); (n,)
    or ``Joints`` (``smrlc_jax.joints``), as every function here."""
    if mode == "sign":
        return Q * J.sign(s)
    if mode == "boundary":
        return Q * s / (J.abs(s) + delta)
    raise ValueError(f"unknown reaching law {mode!r}; allowed: {list(REACHING)}")

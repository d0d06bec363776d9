"""Feedback laws: PD, the model-based SMC (Eq. 5, 37-39) and the SMRLC torque (Eqs. 20, 36).

Each returns the commanded torque u (n,) from the measured state of step k; the learning
feedforward ŵ_d of SMRLC comes from ``smrlc_jax.control.learning``.
"""

from __future__ import annotations

from smrlc_jax.control.sliding import reaching_law
from smrlc_jax.joints import matvec

CONTROLLERS = ("pd", "smc", "smrlc")
SMC_SCALINGS = ("literal", "normalized")


def pd(gains, e, e_dot):
    """u = −K(ė + Λe) (docs/theory.md §3: the SMRLC feedback without integral, switching or learning)."""
    return -gains.K * (e_dot + gains.Lambda * e)


def smrlc(gains, s, w_hat, reaching: str):
    """u = ŵ_d − Q sgn(s) − K s (Eq. 20), or with s_δ = s/(|s| + δ) (Eq. 36)."""
    return w_hat - reaching_law(s, gains.Q, gains.delta, reaching) - gains.K * s


def smc(plant, nominal, gains, q, qd, s, e, e_dot, qdd_d, reaching: str, scaling: str):
    """Model-based sliding-mode control with the nominal model (M̂, Ĉ, Ĝ, f̂) (Eq. 5, 37-39).

    ``literal``: u = M̂(q){−Q sgn s − K s − Λė − Γe + q̈_d} + Ĉ q̇ + Ĝ + f̂ (the gains act as
    accelerations, i.e. are multiplied by the inertia). ``normalized``: the reaching terms act
    as torques, u = −Q sgn s − K s + M̂(q){−Λė − Γe + q̈_d} + Ĉ q̇ + Ĝ + f̂ (docs/theory.md §3).
    q, q̇: measured state (n,); qdd_d: q̈_d at this step (n,).
    """
    reach = reaching_law(s, gains.Q, gains.delta, reaching) + gains.K * s
    acc = -gains.Lambda * e_dot - gains.Gamma * e + qdd_d
    M_hat = plant.mass_matrix(nominal, q)
    comp = plant.bias(nominal, q, qd) + plant.friction(nominal, qd)
    if scaling == "literal":
        return matvec(M_hat, acc - reach) + comp
    if scaling == "normalized":
        return matvec(M_hat, acc) - reach + comp
    raise ValueError(f"unknown SMC scaling {scaling!r}; allowed: {list(SMC_SCALINGS)}")

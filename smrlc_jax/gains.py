"""Controller gains of the sliding-mode repetitive learning controller.

All gains are diagonal matrices stored as their diagonals, one entry per joint, in SI units:

- ``Lambda`` (1/s) and ``Gamma`` (1/s^2): the sliding surface s = ė + Λe + Γ∫e dt (Eq. 2, 19, 46).
- ``K`` (N·m·s/rad or N·s/m per unit of s) and ``Q`` (N·m or N): the reaching law of Eq. 3 as
  it enters the SMRLC torque u = ŵ_d − Q sgn(s) − K s (Eq. 20). In the model-based SMC (Eq. 5)
  the same numbers are multiplied by the nominal inertia (docs/theory.md §3).
- ``K_L``: the learning gain of Eqs. 8, 12, 14 and 45.
- ``delta``: the boundary-layer width of s_δ = s/(|s| + δ) (Eq. 36), in the units of s.

``Gains`` is a pytree of arrays, so it can be traced, vmapped and differentiated.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

GAIN_NAMES = ("Lambda", "Gamma", "K", "Q", "K_L", "delta")


class Gains(NamedTuple):
    """Diagonal gains, each an array of shape (n,) for n joints."""

    Lambda: jnp.ndarray
    Gamma: jnp.ndarray
    K: jnp.ndarray
    Q: jnp.ndarray
    K_L: jnp.ndarray
    delta: jnp.ndarray

    @property
    def n_dof(self) -> int:
        return int(np.shape(self.Lambda)[-1])

    def astype(self, dtype) -> Gains:
        return Gains(*(jnp.asarray(g, dtype=dtype) for g in self))

    def scaled(self, **factors) -> Gains:
        """A copy with some gains multiplied by scalars or per-joint factors."""
        unknown = set(factors) - set(GAIN_NAMES)
        if unknown:
            raise ValueError(f"unknown gain name(s) {sorted(unknown)}; allowed: {list(GAIN_NAMES)}")
        return self._replace(**{k: getattr(self, k) * jnp.asarray(v) for k, v in factors.items()})


def make_gains(n_dof: int, **values) -> Gains:
    """Build ``Gains`` from per-joint lists (or scalars broadcast to every joint), validated.

    Raises ``ValueError`` naming the gain when a value is missing, has the wrong length, or is
    not finite and strictly positive.
    """
    missing = [k for k in GAIN_NAMES if k not in values]
    if missing:
        raise ValueError(f"missing gain(s) {missing}; every one of {list(GAIN_NAMES)} is needed")
    unknown = set(values) - set(GAIN_NAMES)
    if unknown:
        raise ValueError(f"unknown gain name(s) {sorted(unknown)}; allowed: {list(GAIN_NAMES)}")
    arrays = {}
    for name in GAIN_NAMES:
        v = np.asarray(values[name], dtype=np.float64)
        if v.ndim == 0:
            v = np.full(n_dof, float(v))
        if v.shape != (n_dof,):
            raise ValueError(
                f"gain {name} has {v.size} entries; give {n_dof} (one per joint) or a scalar"
            )
        arrays[name] = v
    gains = Gains(**arrays)
    check_gains(gains)
    return gains


def check_gains(gains: Gains) -> None:
    """Raise ``ValueError`` unless every gain is finite and strictly positive (host-side check)."""
    for name, value in zip(GAIN_NAMES, gains, strict=True):
        v = np.asarray(value)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"gain {name} = {v.tolist()} is not finite; give finite values > 0")
        if np.any(v <= 0):
            raise ValueError(f"gain {name} = {v.tolist()} must be > 0 for every joint")

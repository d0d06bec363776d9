"""Condition 3 of Sec. 2.3 fitted from a plant, a disturbance model and a trajectory.

The theorem (``smrlc_jax.theorem``) needs four plant-side numbers: L0, L1, L2 of Condition 3,
‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖, and λ_max(M). The paper leaves d loosely defined ("friction, sensor
noise, etc."). This module fixes a definition from the sliding dynamics and fits the constants
on sampled states, so that a user gets a bound from a config without supplying them by hand.

What d is here
--------------
With s = q̇ − q̇_r, q̇_r = q̇_d − Λe − Γξ, q̈_r = q̈_d − Λė − Γe (Eqs. 18-19) and the plant
M(q)q̈ + C(q, q̇)q̇ + G(q) + f(q̇) + d_ext = u, the sliding dynamics are exactly

    M(q)ṡ = u − C(q, q̇)s − W(q, q̇, ξ, t),
    W = M(q)q̈_r + C(q, q̇)q̇_r + G(q) + f(q̇) + d_ext(t).

Eq. 21 splits W into a function of time alone, which the learned feedforward ŵ_d(t) can
represent (Condition 1), and the rest, d. Here the function of time is W on the path,

    w_d(t) = M(q_d)q̈_d + C(q_d, q̇_d)q̇_d + G(q_d) + f(q̇_d)     (e = ė = ξ = 0, d_ext = 0),

and d = W − w_d: ``residual`` evaluates d_state = d − d_ext, i.e.

    d_state(e, ė, ξ, t) = [M(q)q̈_r + C(q, q̇)q̇_r + G(q) + f(q̇)] − w_d(t),
    q = q_d(t) + e,  q̇ = q̇_d(t) + ė.

It contains, among others, −M(q)(Λė + Γe) (from q̈_r), f(q̇_d + ė) − f(q̇_d) (viscous and the
Coulomb jump near zero speed), (M(q) − M(q_d))q̈_d, G(q) − G(q_d) and −C(q, q̇)(Λe + Γξ). Note
that d depends on Λ and Γ (through q̇_r, q̈_r): a change of Λ or Γ needs a new fit; K and Q do
not enter.

The external part d_ext(t) is bounded by its worst case ``disturbance_bound`` (host-side, from a
``Disturbance``): torque steps exactly (the largest ‖Σ of the steps switched on so far‖ over the
run; held torque noise from the Monte-Carlo sampler is such a sum of steps), white torque noise
as n_sigma·‖σ‖ (a quantile, not a worst case: Gaussian noise has none), and the T-periodic
torque only when asked (it is a function of time alone, so by the definition above it belongs to
w_d and the learning, not to d). The fit uses ‖d‖ ≤ ‖d_state‖ + D_ext (triangle inequality).

What d is not
-------------
- The learning error ŵ_d − w_d: the theorem assumes the learning already favourable (Eq. 25)
  and ignores it; so does this fit.
- Measurement noise and quantization: they corrupt e and s themselves, not the torque balance;
  not covered. q0_offset is an initial condition, not a disturbance; not covered.
- Sampling, the discrete ė and the one-step torque delay of the simulation: not covered.
- A global bound: the envelope is fitted on a box of (e, ė, ξ) around the path (``Box``), so
  the theorem built on it is a local statement, valid while the state stays in the box. The
  CLI reports whether the ultimate bound lies inside the e box.
- The smallest envelope over all states in the box: it is the smallest (by the mean envelope,
  ``theorem.fit_condition3``) that holds on the samples drawn. A point between samples may
  exceed it slightly; ``envelope_check`` measures that on fresh samples.

λ_max(M) is the largest eigenvalue of M(q) over the reference (``over="trajectory"``), over the
sampled tube q_d + e (``"tube"``) or over a joint-space box (``"workspace"``, random points and
the box's corners; the corners are exact for M quadratic in q, e.g. the R-θ-Z robot).

The boundary layer (Eq. 36) adds ``layer_offset`` = Σ q_i δ_i to ε (``theorem.bound``); it is 0
for the exact sgn.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax import theorem
from smrlc_jax import trajectory as traj
from smrlc_jax.disturbance import Disturbance
from smrlc_jax.gains import Gains
from smrlc_jax.joints import matvec
from smrlc_jax.plants.base import Plant
from smrlc_jax.validate import ConfigError

DEFAULT_BOX = (5e-3, 5e-2, 5e-3)
"""Default half-widths of e (rad or m), ė (rad/s or m/s), ξ = ∫e dt (rad s or m s), every joint.

They cover the states of the default simulation's first (worst) period, with margin: max |e| =
3.6 mm, max |ė| = 43 mm/s, max |ξ| = 3.5 mm s (R-θ-Z robot, circle, paper's gains, float32)."""

LAMBDA_OVER = ("trajectory", "tube", "workspace")


@dataclass(frozen=True)
class Box:
    """Half-widths of the sampled deviations from the path, each (n,) or a scalar (all joints).

    e: position error (rad or m); edot: velocity error (rad/s or m/s); xi: ∫e dt (rad s or m s).
    A state is q = q_d(t) + e, q̇ = q̇_d(t) + ė with |e_i| ≤ e_i etc.
    """

    e: tuple[float, ...] | float = DEFAULT_BOX[0]
    edot: tuple[float, ...] | float = DEFAULT_BOX[1]
    xi: tuple[float, ...] | float = DEFAULT_BOX[2]

    def arrays(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(e, ė, ξ) half-widths as (n,) float64 arrays; raises ``ConfigError`` when bad."""
        out = []
        for name in ("e", "edot", "xi"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.ndim == 0:
                v = np.full(n, float(v))
            if v.shape != (n,):
                raise ConfigError(
                    f"box {name} has {v.size} entries; give {n} (one per joint) or one value"
                )
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ConfigError(f"box {name} = {v.tolist()} must be finite and ≥ 0")
            out.append(v)
        return tuple(out)


@dataclass(frozen=True)
class Sampling:
    """How states are drawn: ``n_times`` instants spread evenly over one period of the reference
    (all of them when it has fewer), ``per_time`` states at each; ``seed`` for the draws.

    Each state draws e, ė, ξ independently, uniform in the box, and for half of the states each
    of the three is scaled by its own radius r ~ U(0, 1), so that small ‖e‖, ‖ė‖ (where L0 alone
    must carry the envelope) are sampled as densely as the box's corners.
    """

    n_times: int = 1000
    per_time: int = 16
    seed: int = 0


class DisturbanceBound(NamedTuple):
    """Worst-case ‖d_ext(t)‖ and its parts (N·m or N, joint norm); see ``disturbance_bound``."""

    total: float
    steps: float
    noise: float
    periodic: float


class Samples(NamedTuple):
    """Sampled states and their residuals (host NumPy): each (S,) norms, plus the raw (S, n)."""

    d_state: np.ndarray  # (S, n) d − d_ext
    e: np.ndarray  # (S, n)
    edot: np.ndarray  # (S, n)
    xi: np.ndarray  # (S, n)
    q: np.ndarray  # (S, n) q_d + e


@dataclass(frozen=True)
class Condition3Result:
    """Fitted Condition-3 constants, λ_max(M) and how they were obtained (host-side floats).

    L0: the fitted constant of the envelope of ‖d_state‖ + D_ext; L0_state: the L0 that ‖d_state‖
    alone needs with the same L1, L2 (L0 = L0_state + disturbance.total when L0 is not held by
    the data's floor at zero).
    lambda_max_M over ``lambda_over``. layer_offset: Σ q_i δ_i (boundary layer) or 0.
    """

    L0: float
    L1: float
    L2: float
    lambda_max_M: float
    layer_offset: float
    L0_state: float
    disturbance: DisturbanceBound
    method: str
    n_samples: int
    box: dict
    lambda_over: str
    max_d_state: float
    fixed: dict = field(default_factory=dict)

    def inputs(self, sigma_s=None) -> theorem.BoundInputs:
        """These numbers as ``theorem.BoundInputs``."""
        return theorem.BoundInputs(
            L0=self.L0,
            L1=self.L1,
            L2=self.L2,
            lambda_max_M=self.lambda_max_M,
            sigma_s=sigma_s,
            layer_offset=self.layer_offset,
        )

    def as_dict(self) -> dict:
        """JSON-able summary (plain Python values)."""
        return {
            "L0": self.L0,
            "L1": self.L1,
            "L2": self.L2,
            "lambda_max_M": self.lambda_max_M,
            "layer_offset": self.layer_offset,
            "L0_state": self.L0_state,
            "L0_disturbance": self.disturbance._asdict(),
            "method": self.method,
            "n_samples": self.n_samples,
            "box": self.box,
            "lambda_max_M_over": self.lambda_over,
            "max_d_state": self.max_d_state,
            "fixed": dict(self.fixed),
        }


# --- d on the path and off it -----------------------------------------------------------------


def path_torque(plant: Plant, params, q_d, qd_d, qdd_d):
    """w_d(t) = M(q_d)q̈_d + C(q_d, q̇_d)q̇_d + G(q_d) + f(q̇_d): the torque of the path, (n,)."""
    M = plant.mass_matrix(params, q_d)
    C = plant.coriolis(params, q_d, qd_d)
    return (
        matvec(M, qdd_d)
        + matvec(C, qd_d)
        + plant.gravity(params, q_d)
        + plant.friction(params, qd_d)
    )


def residual(plant: Plant, params, gains: Gains, q_d, qd_d, qdd_d, e, edot, xi):
    """d_state = [M(q)q̈_r + C(q, q̇)q̇_r + G(q) + f(q̇)] − w_d(t) at one state, shape (n,).

    q = q_d + e, q̇ = q̇_d + ė, q̇_r = q̇_d − Λe − Γξ, q̈_r = q̈_d − Λė − Γe. Zero on the path
    (e = ė = ξ = 0). With it, M(q)ṡ = u − C(q, q̇)s − w_d(t) − d_state − d_ext exactly (Eq. 21
    with the learning term written as u). Pure JAX; vmap over states.
    """
    q = q_d + e
    qd = qd_d + edot
    qr_d = qd_d - gains.Lambda * e - gains.Gamma * xi
    qr_dd = qdd_d - gains.Lambda * edot - gains.Gamma * e
    W = (
        matvec(plant.mass_matrix(params, q), qr_dd)
        + matvec(plant.coriolis(params, q, qd), qr_d)
        + plant.gravity(params, q)
        + plant.friction(params, qd)
    )
    return W - path_torque(plant, params, q_d, qd_d, qdd_d)


_residuals = jax.jit(
    jax.vmap(residual, in_axes=(None, None, None, 0, 0, 0, 0, 0, 0)), static_argnums=0
)
"""``residual`` over a batch of states, compiled once per plant (and batch shape)."""


def _times(n_ref: int, n_times: int) -> np.ndarray:
    if n_times >= n_ref:
        return np.arange(n_ref)
    return np.unique(np.round(np.linspace(0, n_ref - 1, n_times)).astype(np.int64))


def sample_states(
    plant: Plant,
    params,
    ref: traj.Reference,
    gains: Gains,
    box: Box | None = None,
    sampling: Sampling | None = None,
) -> Samples:
    """Draw states around the reference (see ``Sampling``) and evaluate d_state at each.

    ref: ``trajectory.Reference`` (one period, (S, n) tables). Computed in float64. Returns
    ``Samples`` of host arrays with n_times·per_time rows.
    """
    box = Box() if box is None else box
    sampling = Sampling() if sampling is None else sampling
    if sampling.n_times < 1 or sampling.per_time < 1:
        raise ConfigError(
            f"sampling needs n_times ≥ 1 and per_time ≥ 1; got {sampling.n_times}, "
            f"{sampling.per_time}"
        )
    n = plant.n_dof
    be, bed, bxi = box.arrays(n)
    idx = _times(ref.q.shape[0], sampling.n_times)
    T, K = idx.size, sampling.per_time
    rng = np.random.default_rng(sampling.seed)

    def draw(half):
        u = rng.uniform(-1.0, 1.0, size=(T, K, n))
        r = np.where(np.arange(K)[None, :, None] % 2 == 1, rng.uniform(size=(T, K, 1)), 1.0)
        return (u * r * half).reshape(T * K, n)

    e, ed, xi = draw(be), draw(bed), draw(bxi)
    rep = lambda x: np.repeat(np.asarray(x)[idx], K, axis=0)
    q_d, qd_d, qdd_d = rep(ref.q), rep(ref.qd), rep(ref.qdd)
    with jax.enable_x64(True):
        f64 = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)
        d = np.asarray(
            _residuals(plant, f64(params), f64(gains), *f64((q_d, qd_d, qdd_d, e, ed, xi)))
        )
    if not np.all(np.isfinite(d)):
        raise ConfigError(
            "d is not finite on some sampled states: the box leaves the plant's domain; "
            "shrink the box"
        )
    return Samples(d_state=d, e=e, edot=ed, xi=xi, q=q_d + e)


# --- the external disturbance -----------------------------------------------------------------


def disturbance_bound(
    dist: Disturbance | None,
    n_dof: int,
    *,
    T: float,
    horizon: float | None = None,
    n_sigma: float = 3.0,
    include_periodic: bool = False,
    n_phase: int = 2048,
) -> DisturbanceBound:
    """Worst case of ‖d_ext(t)‖ over the run (host-side, float64), and its parts.

    steps: max over k of ‖Σ_{j: t_j ≤ τ_k} step_torques_j‖ over the switching instants τ_k in
    [0, horizon] (exact: d_ext is piecewise constant; held noise from the sampler is such a
    sum). noise: n_sigma·‖torque_noise_std‖ (white Gaussian noise has no worst case; with
    n_sigma = 3 each joint's draw stays within it with probability 0.997 per step). periodic
    (only with ``include_periodic``): max over one period, on ``n_phase`` points, of the
    T-periodic torque; else 0, because it is a function of time that w_d and the learning
    absorb. total = steps + noise + periodic (triangle inequality). q0_offset, meas_noise_std
    and quantization are not torque disturbances and do not enter (see the module docstring).
    horizon defaults to infinity (every step counts).
    """
    if not (np.isfinite(n_sigma) and n_sigma >= 0):
        raise ConfigError(f"n_sigma = {n_sigma} must be finite and ≥ 0")
    steps = noise = periodic = 0.0
    if dist is not None:
        if dist.step_times is not None:
            times = np.asarray(dist.step_times, dtype=np.float64).ravel()
            torques = np.asarray(dist.step_torques, dtype=np.float64).reshape(times.size, n_dof)
            if horizon is not None:
                keep = times <= horizon
                times, torques = times[keep], torques[keep]
            if times.size:
                order = np.argsort(times, kind="stable")
                times, torques = times[order], torques[order]
                csum = np.cumsum(torques, axis=0)
                # steps that switch on at the same instant act together: take the sum after all
                last = np.r_[times[1:] != times[:-1], True]
                steps = float(np.max(np.linalg.norm(csum[last], axis=1)))
        if dist.torque_noise_std is not None:
            std = np.broadcast_to(np.asarray(dist.torque_noise_std, np.float64), (n_dof,))
            noise = float(n_sigma * np.linalg.norm(std))
        if include_periodic and dist.periodic_cos is not None:
            a = np.asarray(dist.periodic_cos, np.float64)
            b = np.asarray(dist.periodic_sin, np.float64)
            H = a.shape[0]
            t = np.arange(n_phase) * T / n_phase
            w = 2 * np.pi * np.arange(1, H + 1) / T
            val = np.cos(np.outer(t, w)) @ a + np.sin(np.outer(t, w)) @ b  # (n_phase, n)
            periodic = float(np.max(np.linalg.norm(val, axis=1)))
    return DisturbanceBound(steps + noise + periodic, steps, noise, periodic)


# --- λ_max(M) and the boundary layer ----------------------------------------------------------


def lambda_max_M_trajectory(plant: Plant, params, ref: traj.Reference) -> float:
    """max over the reference's samples of λ_max(M(q_d(t))) (float64)."""
    with jax.enable_x64(True):
        p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
        return float(
            theorem.lambda_max_M(lambda q: plant.mass_matrix(p, q), jnp.asarray(ref.q, jnp.float64))
        )


def lambda_max_M_points(plant: Plant, params, qs) -> float:
    """max over the points qs (S, n) of λ_max(M(q)) (float64)."""
    with jax.enable_x64(True):
        p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
        return float(theorem.lambda_max_M(lambda q: plant.mass_matrix(p, q), jnp.asarray(qs)))


def workspace_points(lo, hi, *, n_random: int = 4096, seed: int = 0) -> np.ndarray:
    """Points of the joint-space box [lo, hi]: its 2^n corners (n ≤ 12) and n_random uniform."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ConfigError(f"workspace lo and hi must be (n,) each; got {lo.shape}, {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        raise ConfigError(f"workspace lo = {lo.tolist()} must be finite and ≤ hi = {hi.tolist()}")
    n = lo.size
    pts = [np.random.default_rng(seed).uniform(lo, hi, size=(n_random, n))]
    if n <= 12:
        pts.append(np.array([[(hi if c else lo)[i] for i, c in enumerate(bits)]
                             for bits in itertools.product((0, 1), repeat=n)]))  # fmt: skip
    return np.concatenate(pts)


def layer_offset(gains: Gains, reaching: str) -> float:
    """Σ_i q_i δ_i for the boundary layer (``reaching = "boundary"``, Eq. 36), else 0 (float64;
    ``theorem.layer_offset`` on the gains)."""
    with jax.enable_x64(True):
        g64 = Gains(*(np.asarray(x, np.float64) for x in gains))
        return float(theorem.layer_offset(g64, reaching))


# --- the fit ----------------------------------------------------------------------------------


def _fit_partial(d, a, b, fixed: dict) -> tuple[float, float, float, str]:
    """The smallest mean envelope with some of L0, L1, L2 held at given values (an LP)."""
    from scipy.optimize import linprog

    feats = {"L0": np.ones_like(d), "L1": a, "L2": b}
    free = [k for k in ("L0", "L1", "L2") if k not in fixed]
    rhs = d - sum(fixed[k] * feats[k] for k in fixed)
    if not free:
        return fixed["L0"], fixed["L1"], fixed["L2"], "given"
    A = np.column_stack([feats[k] for k in free])
    cost = np.array([feats[k].mean() for k in free])
    res = linprog(cost, A_ub=-A, b_ub=-rhs, bounds=[(0, None)] * len(free), method="highs")
    if not res.success:
        raise ConfigError(
            f"no L for {free} makes the envelope hold with the given {fixed} "
            f"on the sampled states ({res.message}); give fewer of them"
        )
    out = dict(fixed)
    out.update({k: max(0.0, float(v)) for k, v in zip(free, res.x, strict=True)})
    # close the solver's tolerance with the first free constant whose feature is positive
    gap = d - out["L0"] - out["L1"] * a - out["L2"] * b
    worst = float(np.max(gap))
    if worst > 0:
        k = free[0]
        if k == "L0":
            out["L0"] += worst
        else:
            ratio = gap / np.maximum(feats[k], 1e-300)
            out[k] += float(np.max(np.where(feats[k] > 0, ratio, 0.0)))
    return out["L0"], out["L1"], out["L2"], "lp (partial)"


def fit(
    plant: Plant,
    params,
    ref: traj.Reference,
    gains: Gains,
    box: Box | None = None,
    disturbance: Disturbance | None = None,
    *,
    sampling: Sampling | None = None,
    horizon: float | None = None,
    n_sigma: float = 3.0,
    include_periodic: bool = False,
    reaching: str = "sign",
    lambda_over: str = "trajectory",
    workspace: tuple | None = None,
    fixed: dict | None = None,
    method: str = "auto",
) -> Condition3Result:
    """L0, L1, L2, λ_max(M) and the boundary-layer offset for a plant, disturbance and path.

    plant, params: the true plant and its parameters; ref: ``trajectory.Reference`` of one
    period; gains: ``Gains`` (Λ and Γ enter d; Q and δ the layer offset); box: ``Box`` of the
    sampled deviations (default ``DEFAULT_BOX``); disturbance: the configured ``Disturbance``
    (or None); horizon: the run's length P·T for the steps (default: all steps); n_sigma,
    include_periodic: see ``disturbance_bound``; reaching: "sign" or "boundary" (the layer
    offset); lambda_over: "trajectory" | "tube" | "workspace" (then ``workspace = (lo, hi)``);
    fixed: {"L0"/"L1"/"L2": value} held at given values while the others are fitted.

    The fit: ‖d_k‖ ≤ ‖d_state,k‖ + D_ext at every sampled state; the smallest mean envelope
    L0 + L1‖ė‖ + L2‖e‖ above it by ``theorem.fit_condition3`` (an LP), or the partial LP when
    some constants are fixed. Returns a ``Condition3Result``.
    """
    if lambda_over not in LAMBDA_OVER:
        raise ConfigError(f"lambda_max_M over {lambda_over!r}; allowed: {list(LAMBDA_OVER)}")
    if lambda_over == "workspace" and workspace is None:
        raise ConfigError("lambda_max_M over the workspace needs workspace = (lo, hi)")
    fixed = {} if fixed is None else {k: float(v) for k, v in fixed.items()}
    for k, v in fixed.items():
        if k not in ("L0", "L1", "L2"):
            raise ConfigError(f"fixed {k!r}: only L0, L1, L2 can be fixed")
        if not (np.isfinite(v) and v >= 0):
            raise ConfigError(f"{k} = {v} must be finite and ≥ 0")
    box = Box() if box is None else box
    n = plant.n_dof
    be, bed, bxi = box.arrays(n)
    smp = sample_states(plant, params, ref, gains, box, sampling)
    dist = disturbance_bound(
        disturbance,
        n,
        T=float(ref.t[-1] + (ref.t[1] - ref.t[0])) if ref.t.size > 1 else 1.0,
        horizon=horizon,
        n_sigma=n_sigma,
        include_periodic=include_periodic,
    )
    d_state = np.linalg.norm(smp.d_state, axis=1)
    a = np.linalg.norm(smp.edot, axis=1)
    b = np.linalg.norm(smp.e, axis=1)
    d = d_state + dist.total
    if fixed:
        L0, L1, L2, how = _fit_partial(d, a, b, fixed)
    else:
        res = theorem.fit_condition3(d, a, b, method=method)
        L0, L1, L2, how = res.L0, res.L1, res.L2, res.method
    L0_state = max(0.0, float(np.max(d_state - L1 * a - L2 * b)))  # the part d_state needs
    if lambda_over == "trajectory":
        lam = lambda_max_M_trajectory(plant, params, ref)
    elif lambda_over == "tube":
        lam = max(
            lambda_max_M_trajectory(plant, params, ref), lambda_max_M_points(plant, params, smp.q)
        )
    else:
        lam = lambda_max_M_points(plant, params, workspace_points(*workspace))
    return Condition3Result(
        L0=float(L0),
        L1=float(L1),
        L2=float(L2),
        lambda_max_M=lam,
        layer_offset=layer_offset(gains, reaching),
        L0_state=float(L0_state),
        disturbance=dist,
        method=how,
        n_samples=int(d.size),
        box={"e": be.tolist(), "edot": bed.tolist(), "xi": bxi.tolist()},
        lambda_over=lambda_over,
        max_d_state=float(np.max(d_state)),
        fixed=fixed,
    )


def fit_config(cfg, gains: Gains | None = None, box: Box | None = None, **kw) -> Condition3Result:
    """``fit`` for a ``config.Config``: its true plant, parameters, path, Δt, disturbance,
    reaching law and horizon (periods·T). gains override the config's (Λ, Γ, Q, δ enter)."""
    exp = cfg.experiment
    ref = traj.reference(exp.path, exp.plant, exp.dt)
    kw.setdefault("horizon", exp.periods * exp.T)
    kw.setdefault("reaching", exp.reaching)
    return fit(
        exp.plant,
        cfg.plant_params,
        ref,
        cfg.gains if gains is None else gains,
        box,
        cfg.disturbance,
        **kw,
    )


class EnvelopeCheck(NamedTuple):
    """``envelope_check``: how often, and by how much, fresh samples exceed the envelope."""

    fraction_exceeded: float
    worst_excess: float  # max of ‖d‖ − envelope (N·m or N); ≤ 0 when it holds everywhere
    worst_ratio: float  # max of ‖d‖ / envelope
    n_samples: int


def envelope_check(
    plant: Plant,
    params,
    ref: traj.Reference,
    gains: Gains,
    result: Condition3Result,
    *,
    sampling: Sampling | None = None,
) -> EnvelopeCheck:
    """Evaluate a fitted envelope on fresh states of the same box (default: another seed).

    Only d_state is resampled; the disturbance part enters as the worst case D_ext, as in
    the fit.
    """
    sampling = Sampling(seed=12345) if sampling is None else sampling
    box = Box(*(tuple(result.box[k]) for k in ("e", "edot", "xi")))
    smp = sample_states(plant, params, ref, gains, box, sampling)
    d = np.linalg.norm(smp.d_state, axis=1) + result.disturbance.total
    env = result.L0 + result.L1 * np.linalg.norm(smp.edot, axis=1)
    env = env + result.L2 * np.linalg.norm(smp.e, axis=1)
    excess = d - env
    return EnvelopeCheck(
        fraction_exceeded=float(np.mean(excess > 0)),
        worst_excess=float(np.max(excess)),
        worst_ratio=float(np.max(d / np.maximum(env, 1e-300))),
        n_samples=int(d.size),
    )

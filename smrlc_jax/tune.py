"""Gain tuning: a positive parametrisation, losses that are pure functions of the gains, and an
optax loop with a NaN guard; a random-search baseline over the same parametrisation.

What the gradient is of
-----------------------
The optimiser sees the unconstrained vector θ (one entry per free gain and joint) and the loss

    L(θ) = w_sim · L_sim(g(θ)) + w_bound · L_bound(g(θ))

where g(θ) are the gains (``Parametrization``). L_sim is computed by ``simulate`` on the
*training* experiment: the user's experiment with ``remat=True`` in reverse mode (periods and
learning steps under ``jax.checkpoint``, ``sim.default_remat``: memory flat in the periods;
``sim.Experiment``; forward mode needs no checkpoint),
optionally fewer periods (``train_periods``), and, when the user's law
is the exact ``sign``, the boundary-layer law s/(|s| + δ_t) (Eq. 36) in its place, with δ_t
following the surrogate's width schedule (``Surrogate``). jnp.sign has a zero derivative almost
everywhere, so the gradient of the sign-law loss is no guide; the gradient reported is the exact
derivative of the *surrogate* loss at the current width δ_t, in reverse or forward mode
(``Problem.gradient``, ``gradient_mode``); the plant's own friction uses tanh, so the closed loop
is differentiable. When the user's law is ``boundary``
the training law is the user's law and the gradient is of the loss that is reported. L_bound is
the theorem's ``sound`` ultimate bound (``theorem.bound``), differentiated as that module says:
the partial derivative at the grid-optimal (c, σ_S) held fixed (envelope theorem); where R_S is
not positive definite for any (c, σ_S) of the grid it is replaced by a finite penalty that grows
with the distance from feasibility (``feasibility_margin``). The tuned gains are always
evaluated again with the user's own law (``evaluate``), and those are the numbers to report.

Layers: this module computes; it does not read files or print (``cli_tune`` does). Every
simulation goes through one jitted, vmapped function per experiment (``observe``), whose VJP is
compiled once and reused by every loss built on it. With ``Problem.devices`` the samples are split
over several local devices (the CPU's cores, or GPUs), one program per device
(``sample_split``); the reverse-mode gradient then takes two passes and stays exact for any loss
of the whole batch.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from smrlc_jax import derivatives, interrupt, sample_split, theorem
from smrlc_jax.backend import check_backend, choose
from smrlc_jax.compile_options import ExperimentJit
from smrlc_jax.disturbance import (
    Disturbance,
    MonteCarloSpec,
    plant_for,
    sample,
    sample_key,
    simulation_key,
)
from smrlc_jax.gains import GAIN_NAMES, Gains
from smrlc_jax.sim import Experiment, Metrics, simulate

TRANSFORMS = ("log", "softplus")
ERRORS = ("rms", "max", "ee_max")
REDUCTIONS = ("mean", "cvar")
LOSS_KINDS = ("simulated", "bound", "mix")
SURROGATES = ("boundary", "none")
SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")
DELTA_SCHEDULES = ("geometric", "linear", "constant")

_SOFTPLUS_ONE = math.log(math.e - 1.0)  # softplus(_SOFTPLUS_ONE) = 1


# --- the parametrisation ---------------------------------------------------------------------


@dataclass(frozen=True)
class Parametrization:
    """Which gains are free and how θ maps to them, keeping every gain > 0 (static, hashable).

    free: names from ``GAIN_NAMES``; the others stay at the base gains. transform: ``log``
    (g = g_ref·e^θ) or ``softplus`` (g = g_ref·softplus(θ + log(e − 1))), so that θ = 0 is the
    reference g_ref (the initial gains) in both. boxes: per gain name, per-joint (lo, hi) with
    0 < lo < hi ≤ inf; a finite box maps through a logistic σ(θ): ``log`` gives
    log g = log lo + (log hi − log lo)·σ(θ) (uniform in log g), ``softplus`` gives
    g = lo + (hi − lo)·σ(θ); an infinite upper end keeps the unbounded map shifted by lo
    (g = lo + g_ref·e^θ, resp. softplus). θ: dict name → (n,) array. Build with
    ``make_parametrization``, which validates.
    """

    free: tuple[str, ...]
    transform: str
    reference: tuple[tuple[float, ...], ...]  # per free gain, (n,) g_ref
    boxes: tuple[tuple[tuple[float, ...], tuple[float, ...]] | None, ...]  # per free gain

    @property
    def size(self) -> int:
        """The number of entries of θ (free gains × joints)."""
        return sum(len(r) for r in self.reference)

    def _one(self, i: int, theta):
        ref = jnp.asarray(self.reference[i], theta.dtype)
        box = self.boxes[i]
        if box is not None and np.all(np.isfinite(box[1])):
            lo, hi = (jnp.asarray(b, theta.dtype) for b in box)
            u = jax.nn.sigmoid(theta)
            if self.transform == "log":
                return jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * u)
            return lo + (hi - lo) * u
        lo = 0.0 if box is None else jnp.asarray(box[0], theta.dtype)
        if self.transform == "log":
            return lo + ref * jnp.exp(theta)
        return lo + ref * jax.nn.softplus(theta + _SOFTPLUS_ONE)

    def _inverse(self, i: int, g):
        g = np.asarray(g, np.float64)
        ref = np.asarray(self.reference[i])
        box = self.boxes[i]
        if box is not None and np.all(np.isfinite(box[1])):
            lo, hi = (np.asarray(b) for b in box)
            u = (
                (np.log(g / lo) / np.log(hi / lo))
                if self.transform == "log"
                else (g - lo) / (hi - lo)
            )
            return np.log(u) - np.log1p(-u)
        lo = 0.0 if box is None else np.asarray(box[0])
        x = (g - lo) / ref
        if self.transform == "log":
            return np.log(x)
        # softplus⁻¹(x) = x + log(−expm1(−x)), stable for large x
        return x + np.log(-np.expm1(-x)) - _SOFTPLUS_ONE

    def to_gains(self, theta: dict, base: Gains) -> Gains:
        """The gains for θ (dict name → (n,)); gains not free come from ``base``."""
        return base._replace(**{k: self._one(i, theta[k]) for i, k in enumerate(self.free)})

    def to_theta(self, gains: Gains, dtype=None) -> dict:
        """θ of ``gains`` (the inverse of ``to_gains``); each free gain must lie inside its box."""
        out = {}
        for i, k in enumerate(self.free):
            g = np.asarray(getattr(gains, k), np.float64)
            box = self.boxes[i]
            if box is not None:
                lo, hi = (np.asarray(b) for b in box)
                if np.any(g <= lo) or np.any(g >= hi):
                    raise ValueError(
                        f"gain {k} = {g.tolist()} must lie strictly inside its box "
                        f"[{lo.tolist()}, {hi.tolist()}]"
                    )
            out[k] = jnp.asarray(self._inverse(i, g), dtype or jnp.asarray(0.0).dtype)
        return out


def make_parametrization(
    gains: Gains,
    free,
    *,
    transform: str = "log",
    boxes: dict | None = None,
) -> Parametrization:
    """Validated ``Parametrization`` around the reference ``gains`` (the initial gains).

    free: gain names (a subset of ``GAIN_NAMES``, no repeats, at least one); boxes: name →
    (lo, hi) with scalars or per-joint lists; every name in boxes must be free. Raises
    ``ValueError`` saying what to change.
    """
    free = tuple(free)
    n = gains.n_dof
    if not free:
        raise ValueError(f"no free gains: name at least one of {list(GAIN_NAMES)}")
    unknown = sorted(set(free) - set(GAIN_NAMES))
    if unknown:
        raise ValueError(f"unknown gain name(s) {unknown}; allowed: {list(GAIN_NAMES)}")
    if len(set(free)) != len(free):
        raise ValueError(f"free gains {list(free)} name a gain twice")
    if transform not in TRANSFORMS:
        raise ValueError(f"transform = {transform!r}; allowed: {list(TRANSFORMS)}")
    boxes = dict(boxes or {})
    unknown = sorted(set(boxes) - set(GAIN_NAMES))
    if unknown:
        raise ValueError(f"box for unknown gain name(s) {unknown}; allowed: {list(GAIN_NAMES)}")
    not_free = sorted(set(boxes) - set(free))
    if not_free:
        raise ValueError(f"box for gain(s) {not_free} that are not free; free: {list(free)}")
    ref, bx = [], []
    for k in free:
        g = np.asarray(getattr(gains, k), np.float64)
        if not np.all(np.isfinite(g)) or np.any(g <= 0):
            raise ValueError(f"initial gain {k} = {g.tolist()} must be finite and > 0")
        ref.append(tuple(g.tolist()))
        if k not in boxes:
            bx.append(None)
            continue
        raw = boxes[k]
        if not isinstance(raw, list | tuple) or len(raw) != 2:
            raise ValueError(f"box {k} = {raw!r}: give [lo, hi] (scalars or per-joint lists)")
        try:
            lo, hi = (np.broadcast_to(np.asarray(b, np.float64), (n,)) for b in raw)
        except (TypeError, ValueError):
            raise ValueError(
                f"box {k} = {raw!r}: lo and hi must be numbers or lists of {n} numbers"
            ) from None
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or not np.all(np.isfinite(lo)):
            raise ValueError(f"box {k} = {raw!r}: lo must be finite and hi a number (inf allowed)")
        if np.any(lo <= 0):
            raise ValueError(f"box {k}: lower end {lo.tolist()} must be > 0 (gains stay positive)")
        if np.any(np.isinf(hi)) and not np.all(np.isinf(hi)):
            raise ValueError(f"box {k}: upper end {hi.tolist()}: give inf for all joints or none")
        if np.any(lo >= hi):
            raise ValueError(
                f"box {k}: lower end {lo.tolist()} must be below the upper end {hi.tolist()}"
            )
        if np.any(g <= lo) or np.any(g >= hi):
            raise ValueError(
                f"initial gain {k} = {g.tolist()} lies outside its box "
                f"[{lo.tolist()}, {hi.tolist()}]: widen the box or change the start"
            )
        bx.append((tuple(lo.tolist()), tuple(hi.tolist())))
    return Parametrization(free=free, transform=transform, reference=tuple(ref), boxes=tuple(bx))


# --- batches and the batched simulation ------------------------------------------------------


class SampleBatch(NamedTuple):
    """B simulation samples: pytrees with a leading axis B, and one in-loop noise key each."""

    plant_params: Any
    nominal_params: Any
    disturbance: Disturbance
    keys: jax.Array  # (B,) typed keys

    @property
    def size(self) -> int:
        return int(self.keys.shape[0])


def make_batch(
    exp: Experiment,
    plant_params,
    nominal_params,
    spec: MonteCarloSpec | None,
    *,
    n_samples: int,
    seed: int,
    start: int = 0,
    disturbance: Disturbance | None = None,
) -> tuple[Experiment, SampleBatch]:
    """Samples start..start+n_samples−1 of ``spec`` (``disturbance.sample``) as a ``SampleBatch``,
    and the experiment to run them on (Stribeck-wrapped when the spec has that term).

    Sample i and its noise key are those of ``montecarlo.run_batch`` with the same seed, so a
    held-out batch is simply a disjoint index range. Without a spec: one sample, the given
    parameters and ``disturbance``.
    """
    dtype = jnp.dtype(exp.dtype)
    key = jax.random.key(seed)
    keys = _keys(key, start, n_samples)
    if spec is None:
        if n_samples != 1:
            raise ValueError("without a Monte-Carlo spec the batch is the one given plant")
        lift = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype)[None], t)
        dist = disturbance if disturbance is not None else Disturbance()
        return exp, SampleBatch(lift(plant_params), lift(nominal_params), lift(dist), keys)
    plant = plant_for(spec, exp.plant)
    run_exp = exp if plant is exp.plant else dataclasses.replace(exp, plant=plant)
    cast = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), t)
    p, nom, dist = _sample(spec, key, n_samples, cast(plant_params), cast(nominal_params), start)
    return run_exp, SampleBatch(p, nom, dist, keys)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _keys(key, start: int, n: int):
    return jax.vmap(lambda i: simulation_key(sample_key(key, i)))(start + jnp.arange(n))


@functools.partial(jax.jit, static_argnames=("spec", "n_samples", "start"))
def _sample(spec, key, n_samples, plant_params, nominal_params, start):
    """``disturbance.sample`` compiled once (eagerly it would compile every small op)."""
    dtype = jax.tree_util.tree_leaves(plant_params)[0].dtype
    return sample(spec, key, n_samples, plant_params, nominal_params, start=start, dtype=dtype)


class Observation(NamedTuple):
    """What a loss may read of a batch of runs; leading axis B (samples), then P (periods)."""

    metrics: Metrics  # leaves (B, P, n); ee_max_error (B, P)
    diverged: jnp.ndarray  # (B,) bool
    rms_torque: jnp.ndarray | None  # (B, P, n) RMS of the applied u over each period
    rms_torque_step: jnp.ndarray | None  # (B, P, n) RMS of u_k − u_{k−1} (chattering)


# Samples per vmapped group in the gradient (``objective``) on the CPU: the reverse pass of one
# vmap over a large batch runs out of cache, and XLA's CPU code for vmaps of 16 or 32 rollouts is
# slower than for 8; accelerators want the whole batch at once (measured: benchmarks/RESULTS.md,
# "Gradient").
GRADIENT_GROUP_CPU = 8


def _on_cpu(backend: str | None) -> bool:
    return (backend or jax.default_backend()) == "cpu"


GRADIENT_MODES = ("auto",) + derivatives.MODES + ("fused",)
"""'reverse' and 'forward' differentiate the XLA program; 'fused' is reverse mode through the fused
kernel (``smrlc_jax.fused_adjoint``); 'auto' picks (``Problem.gradient_mode``)."""
# 'auto' takes forward mode on accelerators up to this many free gain entries (forward mode's
# cost grows with the entries, reverse mode's does not; on the CPU reverse mode wins). The
# measurements behind it, for 15 entries only, are in benchmarks/RESULTS.md ("Gradient"); 32 is
# an extrapolation from them, not a measurement.
FORWARD_MODE_MAX_ENTRIES = 32


def gradient_mode(
    requested: str = "auto", backend: str | None = None, n_entries: int | None = None
) -> str:
    """The derivative mode that ``requested`` means on ``backend`` (default JAX's) for
    ``n_entries`` free gain entries: 'reverse' or 'forward' as given; 'auto': reverse on the
    CPU, forward elsewhere while n_entries ≤ FORWARD_MODE_MAX_ENTRIES (or unknown)."""
    if requested not in GRADIENT_MODES:
        raise ValueError(f"gradient = {requested!r}; allowed: {list(GRADIENT_MODES)}")
    if requested != "auto":
        return requested
    if _on_cpu(backend):
        return "reverse"
    few = n_entries is None or n_entries <= FORWARD_MODE_MAX_ENTRIES
    return "forward" if few else "reverse"


def gradient_group(backend: str | None = None) -> int | None:
    """Samples per vmapped group in ``objective`` on ``backend`` (default JAX's):
    ``GRADIENT_GROUP_CPU`` on the CPU, None (one vmap over the batch) elsewhere."""
    return GRADIENT_GROUP_CPU if _on_cpu(backend) else None


# Samples per vmapped group in forward-only evaluations (``evaluate``, the surrogate's candidate
# selection, ``random_search``) on the CPU: XLA's CPU code for one vmap of 16 or 32 rollouts is
# slow, so groups of 8 between 9 and 63 samples, one vmap otherwise (benchmarks/bench_groups.py,
# benchmarks/RESULTS.md).
FORWARD_GROUP_CPU = 8


def forward_group(n_samples: int, backend: str | None = None) -> int | None:
    """Samples per vmapped group for a forward-only ``observe`` of ``n_samples`` on ``backend``
    (default JAX's): ``FORWARD_GROUP_CPU`` on the CPU for 9-63 samples, else None (one vmap)."""
    return FORWARD_GROUP_CPU if _on_cpu(backend) and FORWARD_GROUP_CPU < n_samples < 64 else None


@functools.partial(ExperimentJit, static_argnames=("exp", "torque_stats", "group"))
def observe(
    exp: Experiment,
    gains: Gains,
    batch: SampleBatch,
    torque_stats: bool = False,
    group: int | None = None,
):
    """``simulate`` vmapped over the samples of ``batch``; one compilation per (exp, flags).

    torque_stats: also return per-period torque statistics, from the full-rate trace (costs the
    trace's memory: B·P·S·n values per field). group: run the batch as groups of ``group``
    samples, vmapped within a group and one group after another (``lax.map``; the last group
    padded with copies of the last sample, dropped from the result); the per-sample results
    equal one vmap's to float32 rounding (XLA vectorises vmaps of different sizes differently),
    None: one vmap over all.
    """
    run = dataclasses.replace(exp, trace=torque_stats)

    def one(p, nom, dist, key):
        res = simulate(run, gains, p, nom, dist, key)
        if not torque_stats:
            return res.metrics, res.diverged, None, None
        u = res.trace.u  # (P, S, n)
        du = jnp.diff(u, axis=1)
        return (
            res.metrics,
            res.diverged,
            jnp.sqrt(jnp.mean(u * u, axis=1)),
            jnp.sqrt(jnp.mean(du * du, axis=1)),
        )

    xs = (batch.plant_params, batch.nominal_params, batch.disturbance, batch.keys)
    n = batch.keys.shape[0]
    if group is None or group >= n:
        return Observation(*jax.vmap(one)(*xs))
    n_groups = -(-n // group)
    idx = np.minimum(np.arange(n_groups * group), n - 1).reshape(n_groups, group)
    grouped = jax.tree_util.tree_map(lambda x: x[idx], xs)
    out = jax.lax.map(lambda g: jax.vmap(one)(*g), grouped)
    out = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], out)
    return Observation(*out)


@functools.partial(ExperimentJit, static_argnames=("exp", "torque_stats", "group", "wrt"))
def _observe_vjp(
    exp: Experiment,
    gains: Gains,
    batch: SampleBatch,
    torque_stats: bool = False,
    group: int | None = None,
    wrt: tuple[bool, ...] = (),
):
    """(observation, pullback) of ``observe`` in ``gains``: the pullback, a pytree of residuals
    on the device that computed them (``sample_split.map_vjp``), takes the cotangents of the
    observation's leaves marked in ``wrt`` (``_loss_reads``), as a list. Leaving out the leaves
    the loss does not read matters: a dense zero cotangent is still transposed through their
    computation (the end-effector error's kinematics, say), where JAX's own ``value_and_grad``
    knows them to be zero."""

    def f(g):
        obs = observe(exp, g, batch, torque_stats, group)
        leaves = jax.tree_util.tree_leaves(obs)
        return [x for x, w in zip(leaves, wrt, strict=True) if w], obs

    _, pullback, obs = jax.vjp(f, gains, has_aux=True)
    return obs, pullback


def _loss_reads(spec: SimLoss, obs_shape) -> tuple[bool, ...]:
    """Per leaf of an ``Observation`` (shapes ``obs_shape``): whether the value of
    ``simulated_loss(spec, ·)`` reads it and it is real-valued (bool leaves have no cotangent).
    Read off the traced program: a leaf that no operation takes cannot change the value."""
    leaves, tree = jax.tree_util.tree_flatten(obs_shape)
    jaxpr = jax.make_jaxpr(lambda *xs: simulated_loss(spec, tree.unflatten(xs))[0])(*leaves).jaxpr
    read = {id(v) for e in jaxpr.eqns for v in e.invars} | {id(v) for v in jaxpr.outvars}
    return tuple(
        id(v) in read and jnp.issubdtype(x.dtype, jnp.inexact)
        for v, x in zip(jaxpr.invars, leaves, strict=True)
    )


@jax.jit
def _pull(pullback, cotangent):
    """Gains cotangent of an ``_observe_vjp`` pullback."""
    return pullback(cotangent)[0]


# --- losses ----------------------------------------------------------------------------------


def _tuple_or_none(x, n, what):
    if x is None:
        return None
    a = np.broadcast_to(np.asarray(x, np.float64), (n,))
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{what} = {np.asarray(x).tolist()} must be finite and > 0 per joint")
    return tuple(a.tolist())


@dataclass(frozen=True)
class SimLoss:
    """The simulated loss per sample, then reduced over the batch (static, hashable).

    error: ``rms`` (RMS over the last ``last_periods`` periods, per joint), ``max`` (max |e| over
    them, per joint), both folded over joints as ‖w ⊙ err‖₂ with ``joint_weights`` w (default
    1; e.g. 0.3 m/rad turns θ into arc length at R ≈ 0.3 m), or ``ee_max`` (end-effector max
    error, m). Divided by ``unit`` (1e-3: the loss reads in mm, resp. mrad).
    Penalties, added per sample before the reduction (weights ≥ 0, in units of the loss):
    ``torque_rms``·Σ_j (RMS u_j / torque_ref_j)² over the last periods; ``chattering``·
    Σ_j (RMS Δu_j / torque_ref_j)² over the last periods, Δu_k = u_k − u_{k−1} (a first
    difference, so this measures the high-frequency content of u); ``saturation``·
    Σ_j max(0, max|u_j|/torque_limit_j − 1)² over all periods. torque_ref (N·m or N per joint)
    defaults to torque_limit when given, else 1.
    reduce: ``mean`` over the batch, or ``cvar``: the mean of the worst ⌈α·B⌉ samples.
    """

    error: str = "rms"
    last_periods: int = 1
    reduce: str = "mean"
    alpha: float = 0.2
    joint_weights: tuple[float, ...] | None = None
    unit: float = 1e-3
    torque_rms: float = 0.0
    chattering: float = 0.0
    saturation: float = 0.0
    torque_ref: tuple[float, ...] | None = None
    torque_limit: tuple[float, ...] | None = None

    @property
    def torque_stats(self) -> bool:
        return self.torque_rms > 0 or self.chattering > 0

    def validate(self, n_dof: int, periods: int) -> SimLoss:
        if self.error not in ERRORS:
            raise ValueError(f"error = {self.error!r}; allowed: {list(ERRORS)}")
        if self.reduce not in REDUCTIONS:
            raise ValueError(f"reduce = {self.reduce!r}; allowed: {list(REDUCTIONS)}")
        if not (isinstance(self.last_periods, int) and 1 <= self.last_periods <= periods):
            raise ValueError(
                f"last_periods = {self.last_periods!r} must be a whole number in 1..{periods}"
            )
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha = {self.alpha} must be in (0, 1] (the worst fraction)")
        if not (math.isfinite(self.unit) and self.unit > 0):
            raise ValueError(f"unit = {self.unit} must be finite and > 0")
        for k in ("torque_rms", "chattering", "saturation"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"penalty {k} = {v} must be a finite weight ≥ 0")
        if self.saturation > 0 and self.torque_limit is None:
            raise ValueError("penalty saturation > 0 needs torque_limit (N·m or N per joint)")
        return dataclasses.replace(
            self,
            joint_weights=_tuple_or_none(self.joint_weights, n_dof, "joint_weights"),
            torque_ref=_tuple_or_none(self.torque_ref, n_dof, "torque_ref"),
            torque_limit=_tuple_or_none(self.torque_limit, n_dof, "torque_limit"),
        )


def cvar(values, alpha: float):
    """Mean of the worst (largest) ⌈α·B⌉ of ``values`` (B,): the conditional value at risk."""
    k = max(1, int(math.ceil(alpha * values.shape[0] - 1e-9)))
    return jnp.mean(jax.lax.top_k(values, k)[0])


def _safe_norm(x, axis=-1):
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def simulated_loss(spec: SimLoss, obs: Observation):
    """(loss, aux) from a batch ``Observation``; aux holds the batch means of every term."""
    m, k = obs.metrics, spec.last_periods
    dtype = m.rms_error.dtype
    n = m.rms_error.shape[-1]
    if spec.error == "ee_max":
        err = jnp.max(m.ee_max_error[:, -k:], axis=1) / spec.unit
    else:
        if spec.error == "rms":
            per_joint = jnp.sqrt(jnp.mean(m.rms_error[:, -k:] ** 2, axis=1))
        else:
            per_joint = jnp.max(m.max_abs_error[:, -k:], axis=1)
        w = jnp.ones(n, dtype) if spec.joint_weights is None else jnp.asarray(spec.joint_weights)
        err = _safe_norm(w.astype(dtype) * per_joint) / spec.unit
    total = err
    aux = {"error": jnp.mean(err)}
    ref = spec.torque_ref or spec.torque_limit or (1.0,) * n
    ref = jnp.asarray(ref, dtype)
    if spec.torque_stats:
        mean_sq = lambda x: jnp.mean(x[:, -k:] ** 2, axis=1)  # (B, n)
        if spec.torque_rms > 0:
            t = spec.torque_rms * jnp.sum(mean_sq(obs.rms_torque) / ref**2, axis=-1)
            total, aux["torque_rms"] = total + t, jnp.mean(t)
        if spec.chattering > 0:
            t = spec.chattering * jnp.sum(mean_sq(obs.rms_torque_step) / ref**2, axis=-1)
            total, aux["chattering"] = total + t, jnp.mean(t)
    if spec.saturation > 0:
        peak = jnp.max(m.max_abs_torque, axis=1)  # (B, n)
        over = jnp.maximum(peak / jnp.asarray(spec.torque_limit, dtype) - 1.0, 0.0)
        t = spec.saturation * jnp.sum(over**2, axis=-1)
        total, aux["saturation"] = total + t, jnp.mean(t)
    # A diverged sample scores +inf, never a number: its metrics are NaN, which the safe norm
    # above would turn into 0 (a perfect score). The loss of a batch with one is then +inf, and
    # the optimiser's NaN guard backs off from such gains.
    total = jnp.where(obs.diverged, jnp.inf, total)
    value = jnp.mean(total) if spec.reduce == "mean" else cvar(total, spec.alpha)
    aux["worst"] = jnp.max(total)
    aux["diverged"] = jnp.sum(obs.diverged)
    return value, aux


@dataclass(frozen=True)
class BoundLoss:
    """The theorem's ultimate bound, convention ``sound`` (docs/theory.md §5), divided by ``unit``.

    L0, L1, L2: Condition 3 (‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖); lambda_max_M: λ_max(M) over the path.
    Defaults are ``bound_inputs.ILLUSTRATIVE``, docs/theory.md §5's example values (L0 = 2,
    L1 = L2 = 0.1, λ_max(M) = 5), not a fit to the plant (reports label them "illustrative"). sigma_s: fix σ_S (None: optimised on the theorem's grid). Where no (c, σ_S) of
    the grid makes R_S positive definite the loss is ``infeasible_value`` +
    ``infeasible_slope``·max(0, −margin) (``feasibility_margin``, in 1/s): finite, and growing
    with the distance from feasibility, so that the gradient points back. With the boundary-layer
    law, Σ q_i δ_i enters ε (``theorem.bound``'s layer_offset).
    """

    L0: float = 2.0
    L1: float = 0.1
    L2: float = 0.1
    lambda_max_M: float = 5.0
    sigma_s: float | None = None
    unit: float = 1e-3
    infeasible_value: float = 1e3
    infeasible_slope: float = 1e3

    def validate(self) -> BoundLoss:
        for k in ("L0", "L1", "L2", "lambda_max_M", "unit", "infeasible_value", "infeasible_slope"):
            v = getattr(self, k)
            ok = math.isfinite(v) and (v > 0 if k in ("lambda_max_M", "unit") else v >= 0)
            if not ok:
                rule = "> 0" if k in ("lambda_max_M", "unit") else "≥ 0"
                raise ValueError(f"bound {k} = {v} must be finite and {rule}")
        if self.sigma_s is not None and not (math.isfinite(self.sigma_s) and self.sigma_s > 0):
            raise ValueError(f"bound sigma_s = {self.sigma_s} must be finite and > 0")
        return self

    def inputs(self, gains: Gains, reaching: str) -> theorem.BoundInputs:
        """``theorem.inputs_for`` with these constants (traceable in the gains)."""
        return theorem.inputs_for(
            gains, reaching, self.L0, self.L1, self.L2, self.lambda_max_M, self.sigma_s
        )


jax.tree_util.register_dataclass(
    BoundLoss,
    data_fields=[
        "L0", "L1", "L2", "lambda_max_M", "sigma_s", "unit", "infeasible_value", "infeasible_slope"
    ],
    meta_fields=[],
)  # fmt: skip


@functools.partial(jax.jit, static_argnames=("n_grid",))
def feasibility_margin(gains: Gains, inputs: theorem.BoundInputs, n_grid: int = 24):
    """max over a (c, σ_S) grid of λ_min(S R_S S), S = diag(D)^(−1/2) (1/s): > 0 iff some grid
    point makes R_S positive definite (the ``sound`` theorem applies); ≤ 0 says how far not.

    D is the V_S ≤ ½xᵀDx matrix of docs/theory.md §5.4; its diagonal (λ_max(M), σ_S,
    σ_S(λ_max(Γ) + cλ_max(Λ))) does not depend on R_S, so the measure grows whenever R_S does
    (in the positive-semidefinite order), and where it is positive it is within a constant factor of
    the theorem's rate γ. The grid is the theorem's own (c = λ_min(Λ)·logistic(w),
    w ∈ [−9, 9]; σ_S = k_m λ_min(Λ)·10^v, v ∈ [−8, 4], or the given σ_S).
    """
    dtype = jnp.result_type(*gains)
    lam_m, k_m = jnp.min(gains.Lambda), jnp.min(gains.K)
    lam_M, gam_M = jnp.max(gains.Lambda), jnp.max(gains.Gamma)
    w = jnp.linspace(-9.0, 9.0, n_grid, dtype=dtype)
    if inputs.sigma_s is None:
        sig = k_m * lam_m * 10.0 ** jnp.linspace(-8.0, 4.0, n_grid, dtype=dtype)
    else:
        sig = jnp.asarray([inputs.sigma_s], dtype)
    W, Sg = (x.ravel() for x in jnp.meshgrid(w, sig, indexing="ij"))

    def one(wi, si):
        c = jax.nn.sigmoid(wi) * lam_m
        R = theorem.bound(gains, inputs._replace(sigma_s=si), "sound", c=c).R
        diag_D = jnp.stack([jnp.asarray(inputs.lambda_max_M, dtype), si, si * (gam_M + c * lam_M)])
        d = 1.0 / jnp.sqrt(diag_D)
        return jnp.linalg.eigvalsh(d[:, None] * R * d[None, :])[0]

    return jnp.max(jax.vmap(one)(W, Sg))


def bound_loss(spec: BoundLoss, gains: Gains, reaching: str):
    """(loss, aux): the ``sound`` ultimate bound / unit, or the finite infeasibility penalty."""
    inputs = spec.inputs(gains, reaching)
    res = theorem.bound(gains, inputs, "sound")
    margin = feasibility_margin(gains, inputs)
    value = jnp.where(
        res.valid,
        res.ultimate_bound / spec.unit,
        spec.infeasible_value + spec.infeasible_slope * jnp.maximum(-margin, 0.0),
    )
    aux = {
        "bound": jnp.where(res.valid, res.ultimate_bound / spec.unit, jnp.inf),
        "gamma": res.gamma,
        "feasible": res.valid,
        "margin": margin,
    }
    return value, aux


# Compiled once per (static) spec: the losses and the parametrisation run inside an eager
# value-and-gradient, where every small op would otherwise be compiled on its own.
_simulated_loss_jit = jax.jit(simulated_loss, static_argnums=0)
_bound_loss_jit = jax.jit(bound_loss, static_argnums=2)  # BoundLoss is a pytree: traced


@functools.partial(jax.jit, static_argnums=0)
def _to_gains(param: Parametrization, theta: dict, base: Gains) -> Gains:
    return param.to_gains(theta, base)


@dataclass(frozen=True)
class Loss:
    """kind: ``simulated``, ``bound`` or ``mix`` (weight_simulated·L_sim + weight_bound·L_bound).

    sampled_stability: weight of the sampled-loop penalty (0: off), added to any kind:
    max(0, log10 ρ̂ − log10(1 − sampled_margin))², ρ̂ the sampled loop's spectral radius at the
    gains with the user's law (``smrlc_jax.sampled.sampled_penalty``, on the first training
    sample's plant): zero while the loop as sampled is stable with that margin."""

    kind: str = "simulated"
    simulated: SimLoss = SimLoss()
    bound: BoundLoss = BoundLoss()
    weight_simulated: float = 1.0
    weight_bound: float = 1.0
    sampled_stability: float = 0.0
    sampled_margin: float = 0.1

    @property
    def uses_simulation(self) -> bool:
        return self.kind in ("simulated", "mix")

    @property
    def uses_bound(self) -> bool:
        return self.kind in ("bound", "mix")


# --- the surrogate and the problem -----------------------------------------------------------


@dataclass(frozen=True)
class Surrogate:
    """How the sign law is smoothed for training (static).

    kind ``boundary``: train with s/(|s| + δ_t) (Eq. 36) in place of sgn(s); δ_t goes from
    delta_start to delta_end over the first ``anneal`` fraction of the steps (``geometric``,
    ``linear`` or ``constant`` = delta_end throughout), then stays at delta_end. kind ``none``:
    train with the user's law as it is (only sensible for the boundary law; sgn has no useful
    derivative). With the user's law ``boundary`` the surrogate is not used: training uses the
    user's own δ (which may then be a free gain).
    """

    kind: str = "boundary"
    delta_start: float = 0.1
    delta_end: float = 1e-4
    schedule: str = "geometric"
    anneal: float = 0.5

    def validate(self, reaching: str) -> Surrogate:
        if self.kind not in SURROGATES:
            raise ValueError(f"surrogate kind = {self.kind!r}; allowed: {list(SURROGATES)}")
        if self.schedule not in DELTA_SCHEDULES:
            raise ValueError(
                f"surrogate schedule = {self.schedule!r}; allowed: {list(DELTA_SCHEDULES)}"
            )
        for k in ("delta_start", "delta_end"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"surrogate {k} = {v} must be finite and > 0 (units of s)")
        if not 0 <= self.anneal <= 1:
            raise ValueError(f"surrogate anneal = {self.anneal} must be in [0, 1] (a fraction)")
        if reaching == "sign" and self.kind == "none":
            raise ValueError(
                "reaching = 'sign' with surrogate 'none': sgn(s) has a zero derivative almost "
                "everywhere, so the gradient would ignore the switching term; use 'boundary'"
            )
        return self

    def active(self, reaching: str) -> bool:
        return reaching == "sign" and self.kind == "boundary"

    def anneal_steps(self, steps: int) -> int:
        return 0 if self.schedule == "constant" else int(round(self.anneal * steps))

    def delta(self, step: int, steps: int) -> float:
        """δ_t at optimiser step ``step`` of ``steps``."""
        n = self.anneal_steps(steps)
        if n == 0 or step >= n:
            return self.delta_end
        f = step / n
        if self.schedule == "linear":
            return self.delta_start + f * (self.delta_end - self.delta_start)
        return self.delta_start * (self.delta_end / self.delta_start) ** f


@dataclass
class Problem:
    """Everything a loss needs: the user's experiment and gains, the parametrisation, the loss,
    the surrogate, and the training batch (with the experiment its samples run on)."""

    experiment: Experiment  # the user's, law as chosen: used to evaluate
    gains: Gains  # the initial (and reference) gains
    param: Parametrization
    loss: Loss
    surrogate: Surrogate
    batch: SampleBatch
    batch_experiment: Experiment  # ``experiment`` on the batch's plant (e.g. Stribeck-wrapped)
    train_periods: int | None = None
    gradient: str = "auto"  # derivative mode, one of GRADIENT_MODES (``gradient_mode``)
    # Local devices the samples are split over (``sample_split``: one program per device, one
    # host thread each); None: JAX's default device alone. The CPU's cores become devices with
    # jax.config.update("jax_num_cpu_devices", n) before JAX's first computation. Splits the
    # forward passes and the reverse-mode gradient; forward mode runs on the first device.
    devices: tuple | None = None
    # Backend of the forward evaluations (held-out, candidate selection, random search, the
    # gradient's timing reference): 'auto' | 'xla' | 'fused' (``smrlc_jax.backend``). With
    # gradient 'auto', the gradient goes through the fused kernel where this picks it for the
    # training batch (``gradient_mode``).
    backend: str = "auto"

    def __post_init__(self):
        exp = self.experiment
        gradient_mode(self.gradient)
        check_backend(self.backend)
        if self.devices is not None:
            self.devices = tuple(self.devices)
            if not self.devices:
                raise ValueError("devices = (): give at least one device, or None for the default")
        if self.train_periods is not None and not 1 <= self.train_periods:
            raise ValueError(f"train_periods = {self.train_periods} must be ≥ 1")
        if "delta" in self.param.free and self.surrogate.active(exp.reaching):
            raise ValueError(
                "delta is free but the law is reaching = 'sign', where δ plays no part (the "
                "surrogate's δ follows its schedule); free delta only with reaching = 'boundary'"
            )
        self.surrogate.validate(exp.reaching)
        if self.loss.uses_simulation:
            sim = self.loss.simulated.validate(exp.plant.n_dof, self.train_exp.periods)
            self.loss = dataclasses.replace(self.loss, simulated=sim)
        if self.loss.uses_bound:
            self.loss.bound.validate()
        if self.gradient == "fused" and self.loss.uses_simulation:
            problems = self.fused_gradient_problems()
            if problems:
                raise ValueError(
                    "gradient = 'fused': " + "; ".join(problems) + "; use gradient = 'auto'"
                )

    @property
    def uses_surrogate(self) -> bool:
        """Whether training runs the boundary-layer surrogate (sign law and a simulated loss)."""
        return self.loss.uses_simulation and self.surrogate.active(self.experiment.reaching)

    @property
    def gradient_mode(self) -> str:
        """'reverse', 'forward' (XLA) or 'fused': what ``gradient`` means here. 'auto' is
        'fused' where the training batch's forward runs on the fused kernel (``backend``: a GPU
        and a large enough batch under 'auto', or 'fused' asked for) and the kernel can
        differentiate it, else ``gradient_mode``'s choice between reverse and forward."""
        if self.gradient == "fused":
            return "fused"
        if self.gradient == "auto" and self.loss.uses_simulation and self.fused_gradient_ok:
            return "fused"
        return gradient_mode(self.gradient, None, self.param.size)

    @property
    def fused_gradient_ok(self) -> bool:
        """Whether the training batch runs on the fused kernel and the kernel differentiates it."""
        return not self.fused_gradient_problems(require_choice=True)

    def fused_gradient_problems(self, require_choice: bool = False) -> list[str]:
        """What keeps the gradient from the fused kernel (empty: nothing). require_choice: also
        that ``backend`` picks the fused kernel for the training batch."""
        from smrlc_jax.fused import unsupported
        from smrlc_jax.fused_adjoint import unsupported_gradient

        exp = self._train_exp_base()
        out = unsupported(exp, self.batch.disturbance) + unsupported_gradient(exp)
        if self.devices is not None and len(self.devices) > 1:
            out.append("the samples are split over several devices (the kernel runs on one)")
        if require_choice and not out:
            c = choose(exp, self.batch.disturbance, self.batch.size, backend=self.backend)
            if c.backend != "fused":
                out.append(c.reason)
        return out

    @property
    def train_exp(self) -> Experiment:
        """The experiment the gradient runs: remat on in reverse mode (forward mode stores
        nothing, so it has nothing to recompute), the surrogate law, train_periods."""
        return dataclasses.replace(self._train_exp_base(), remat=self.gradient_mode == "reverse")

    def _train_exp_base(self) -> Experiment:
        e = self.batch_experiment
        kw = {}
        if self.train_periods is not None:
            kw["periods"] = self.train_periods
        if self.uses_surrogate:
            kw["reaching"] = "boundary"
        return dataclasses.replace(e, **kw)

    def eval_exp(self, periods: int | None = None) -> Experiment:
        """The user's experiment (the user's law) on the batch's plant, without remat."""
        kw = {} if periods is None else {"periods": periods}
        return dataclasses.replace(self.batch_experiment, **kw)

    def theta0(self) -> dict:
        return self.param.to_theta(self.gains, self.experiment.dtype)

    def sample_split(self, batch: SampleBatch | None = None):
        """(split, shares) of ``batch`` (default the training batch) over ``devices``
        (``sample_split.plan``), or None when the samples stay on one device. The training
        batch's shares are made once and kept."""
        if self.devices is None or len(self.devices) < 2:
            return None
        b = self.batch if batch is None else batch
        kept = getattr(self, "_train_split", None)  # (batch, devices, result)
        if kept is not None and kept[0] is b and kept[1] == self.devices:
            return kept[2]
        split = sample_split.plan(b.size, self.devices)
        out = None if len(split) < 2 else (split, split.scatter(b))
        if b is self.batch:
            self._train_split = (b, self.devices, out)
        return out


def loss_of_gains(
    loss: Loss,
    exp: Experiment,
    gains: Gains,
    batch,
    *,
    reaching: str,
    sim_gains=None,
    obs=None,
    group: int | None = None,
):
    """(loss, aux, observation) of ``gains``: the simulation runs ``exp`` with ``sim_gains``
    (default ``gains``; the surrogate's δ goes there), the bound uses ``gains`` and the user's
    law ``reaching``. observation is None for the bound alone, unless given as ``obs``.
    group: ``observe``'s (samples per vmapped group; None: one vmap)."""
    total, aux = 0.0, {}
    if loss.uses_simulation:
        g = gains if sim_gains is None else sim_gains
        if obs is None:
            obs = observe(exp, g, batch, loss.simulated.torque_stats, group)
        v, a = _simulated_loss_jit(loss.simulated, obs)
        total = total + (loss.weight_simulated if loss.kind == "mix" else 1.0) * v
        aux.update({"simulated": v, **a})
    if loss.uses_bound:
        v, a = _bound_loss_jit(loss.bound, gains, reaching)
        total = total + (loss.weight_bound if loss.kind == "mix" else 1.0) * v
        aux.update({"bound_loss": v, **a})
    if loss.sampled_stability > 0:
        from smrlc_jax.sampled import sampled_penalty

        first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)
        user = dataclasses.replace(exp, reaching=reaching)
        v = sampled_penalty(
            user, gains, first(batch.plant_params), first(batch.nominal_params),
            loss.sampled_margin,
        )  # fmt: skip
        v = loss.sampled_stability * v.astype(jnp.result_type(total))
        total = total + v
        aux["sampled_stability"] = v
    return total, aux, obs


def _gains_pair(problem: Problem, theta: dict, delta=None) -> tuple[Gains, Gains]:
    """(gains, simulated gains) of θ; the simulated gains carry the surrogate's δ_t = ``delta``."""
    gains = _to_gains(problem.param, theta, problem.gains)
    sim_gains = gains
    if delta is not None and problem.uses_surrogate:
        sim_gains = gains._replace(delta=jnp.full_like(gains.delta, delta))
    return gains, sim_gains


def objective(problem: Problem, theta: dict, delta=None):
    """(loss, aux) of θ as the optimiser sees it (the training experiment, δ_t = ``delta``), on
    one device (traceable: what ``value_and_grad`` differentiates without a sample split)."""
    gains, sim_gains = _gains_pair(problem, theta, delta)
    obs = None
    if problem.gradient_mode == "fused" and problem.loss.uses_simulation:
        stats = problem.loss.simulated.torque_stats
        obs = observe_fused(problem.train_exp, sim_gains, problem.batch, stats)
    value, aux, _ = loss_of_gains(
        problem.loss,
        problem.train_exp,
        gains,
        problem.batch,
        reaching=problem.experiment.reaching,
        sim_gains=sim_gains,
        obs=obs,
        group=gradient_group(),
    )
    return value, aux


def observe_fused(exp: Experiment, gains: Gains, batch: SampleBatch, torque_stats: bool = False):
    """``observe`` on the fused kernel (differentiable in reverse mode: ``fused_adjoint``)."""
    from smrlc_jax.fused import FusedOptions, _simulate_fused, check_supported, default_interpret

    check_supported(exp, batch.disturbance)
    opt = FusedOptions(interpret=default_interpret())
    res, u_rms, du_rms = _simulate_fused(
        exp, opt, gains, batch.plant_params, batch.nominal_params, batch.disturbance, batch.keys,
        None, torque_stats,
    )  # fmt: skip
    return Observation(res.metrics, res.diverged, u_rms, du_rms)


def _observe_samples(problem: Problem, exp: Experiment, gains: Gains, batch, torque_stats, group):
    """``observe`` of ``batch`` (the training batch or another), split over the problem's devices
    when it has several (forward only; ``group(n)`` gives each share's group size)."""
    choice = choose(exp, batch.disturbance, batch.size, backend=problem.backend)
    if choice.backend == "fused":
        return observe_fused(exp, gains, batch, torque_stats)
    split = problem.sample_split(batch)
    if split is None:
        return observe(exp, gains, batch, torque_stats, group(batch.size))
    split, shares = split
    run = lambda g, s: observe(exp, g, s, torque_stats, group(s.size))
    return sample_split.map_forward(split, run, gains, shares)


def _loss_of_observation(problem: Problem, gains: Gains, obs):
    """(loss, aux) of the problem's loss at ``gains`` from an observation already made (None
    for the bound alone)."""
    value, aux, _ = loss_of_gains(
        problem.loss,
        problem.train_exp,  # not run: the observation is given
        gains,
        problem.batch,
        reaching=problem.experiment.reaching,
        obs=obs,
    )
    return value, aux


def objective_value(problem: Problem, theta: dict, delta=None):
    """(loss, aux) of ``objective``, forward only, the samples split over the problem's devices
    when it has several (not traceable then: for host-side evaluations such as timing)."""
    gains, sim_gains = _gains_pair(problem, theta, delta)
    obs = None
    if problem.loss.uses_simulation:
        stats = problem.loss.simulated.torque_stats
        grp = lambda n: gradient_group()
        obs = _observe_samples(problem, problem.train_exp, sim_gains, problem.batch, stats, grp)
    return _loss_of_observation(problem, gains, obs)


def value_and_grad(problem: Problem, delta=None, has_aux: bool = False):
    """θ ↦ (loss, ∂loss/∂θ) of ``objective`` (``((loss, aux), grad)`` with ``has_aux``), in the
    problem's derivative mode (``Problem.gradient_mode``). In reverse mode with the samples split
    over several devices (``Problem.devices``) the same derivative is computed in two passes:
    each device's ``jax.vjp`` of its share's observation, the loss and its cotangent on the first
    device, then each device's pullback, the gains' cotangents summed (``sample_split.map_vjp``):
    any loss of the whole batch (CVaR, max) is differentiated exactly, not as a sum over shares.
    """
    split = problem.sample_split()
    if split is not None and problem.gradient_mode == "reverse" and problem.loss.uses_simulation:
        return _split_value_and_grad(problem, split, delta, has_aux)

    def f(th):
        value, aux = objective(problem, th, delta)
        return (value, aux) if has_aux else value

    mode = problem.gradient_mode
    return derivatives.value_and_grad(f, "reverse" if mode == "fused" else mode, has_aux=has_aux)


def _split_value_and_grad(problem: Problem, split, delta, has_aux: bool):
    split, shares = split
    exp = problem.train_exp
    stats = problem.loss.simulated.torque_stats
    group = gradient_group()
    key = (exp, problem.loss.simulated, group)  # tune asks for a new function every step
    kept = getattr(problem, "_loss_reads", None)
    if kept is None or kept[0] != key:
        gains0, _ = _gains_pair(problem, problem.theta0(), delta)
        shape = jax.eval_shape(lambda g, b: observe(exp, g, b, stats, group), gains0, problem.batch)
        problem._loss_reads = kept = (key, _loss_reads(problem.loss.simulated, shape))
    wrt = kept[1]
    fwd = lambda g, s: _observe_vjp(exp, g, s, stats, group, wrt)
    tail = lambda obs, gains: _loss_of_observation(problem, gains, obs)

    def vg(theta):
        (gains, sim_gains), head_pullback = jax.vjp(
            lambda th: _gains_pair(problem, th, delta), theta
        )
        obs, obs_pullback = sample_split.map_vjp(split, fwd, _pull, sim_gains, shares)
        value, tail_pullback, aux = jax.vjp(tail, obs, gains, has_aux=True)
        obs_bar, gains_bar = tail_pullback(jnp.ones_like(value))
        read = [x for x, w in zip(jax.tree_util.tree_leaves(obs_bar), wrt, strict=True) if w]
        sim_bar = obs_pullback(read)
        (grad,) = head_pullback((gains_bar, sim_bar))
        return ((value, aux), grad) if has_aux else (value, grad)

    return vg


def _training_loss(problem: Problem, exp: Experiment, gains: Gains) -> float:
    """The loss of ``gains`` on the training batch run on ``exp`` (forward only), as a float."""
    obs = None
    if problem.loss.uses_simulation:
        stats = problem.loss.simulated.torque_stats
        obs = _observe_samples(problem, exp, gains, problem.batch, stats, forward_group)
    return float(_loss_of_observation(problem, gains, obs)[0])


def _training_loss_call(problem: Problem, exp: Experiment, gains: Gains) -> float:
    """``_training_loss`` through ``interrupt.call`` (Ctrl-C answered while it runs)."""
    return interrupt.call(_training_loss, problem, exp, gains)


class Evaluation(NamedTuple):
    """A loss evaluated with the user's law; host values. metrics: per-sample, per-period."""

    loss: float
    aux: dict
    metrics: Metrics  # leaves (B, P, n) NumPy; ee_max_error (B, P)
    diverged: np.ndarray  # (B,) bool


def evaluate(problem: Problem, gains: Gains, batch: SampleBatch | None = None, *, periods=None):
    """The loss of ``gains`` with the user's own law (no surrogate) on ``batch`` (default: the
    training batch) over ``periods`` (default: the user's experiment's); forward only. The
    batch is simulated whatever the loss (the per-period errors are always reported)."""
    batch = problem.batch if batch is None else batch
    exp = problem.eval_exp(periods if periods is not None else problem.experiment.periods)
    loss = problem.loss
    if loss.uses_simulation and loss.simulated.last_periods > exp.periods:
        raise ValueError(f"last_periods = {loss.simulated.last_periods} > {exp.periods} periods")
    stats = loss.uses_simulation and loss.simulated.torque_stats
    value, aux, obs = interrupt.call(
        lambda: jax.block_until_ready(_evaluated(problem, exp, gains, batch, stats))
    )
    metrics = Metrics(*(np.asarray(x) for x in obs.metrics))
    return Evaluation(float(value), _host(aux), metrics, np.asarray(obs.diverged))


def _evaluated(problem: Problem, exp: Experiment, gains: Gains, batch, stats):
    obs = _observe_samples(problem, exp, gains, batch, stats, forward_group)
    value, aux = _loss_of_observation(problem, gains, obs)
    return value, aux, obs


def _host(aux: dict) -> dict:
    return {k: np.asarray(v).item() for k, v in aux.items()}


# --- the optimiser ---------------------------------------------------------------------------


@dataclass(frozen=True)
class OptimizerSpec:
    """name: any optax optimiser taking ``learning_rate`` (``adam`` default); options: its other
    keyword arguments as (name, value) pairs; schedule: ``constant``, ``cosine``,
    ``exponential`` (to final_fraction·lr at the last step), ``warmup_cosine`` (warmup_steps);
    clip_norm: clip the gradient's global norm (None: off); early stopping when the loss has
    not fallen by the relative ``min_delta`` for ``patience`` steps (counted once the
    surrogate's δ has stopped moving; None: off); NaN guard: a non-finite loss or gradient
    undoes the last update and retries it scaled by ``backoff``, at most ``max_backoffs``
    times in a row."""

    name: str = "adam"
    learning_rate: float = 0.05
    options: tuple[tuple[str, Any], ...] = ()
    schedule: str = "constant"
    final_fraction: float = 0.1
    warmup_steps: int = 0
    clip_norm: float | None = 1.0
    patience: int | None = 20
    min_delta: float = 1e-3
    backoff: float = 0.5
    max_backoffs: int = 8

    def validate(self) -> OptimizerSpec:
        make = getattr(optax, self.name, None)
        if not callable(make) or self.name.startswith("_"):
            raise ValueError(f"optimizer {self.name!r} is not an optax function")
        try:
            params = inspect.signature(make).parameters
        except (TypeError, ValueError):
            params = {}
        if "learning_rate" not in params:
            raise ValueError(f"optax.{self.name} takes no learning_rate: not an optimiser")
        bad = sorted(k for k, _ in self.options if k not in params or k == "learning_rate")
        if bad:
            allowed = sorted(k for k in params if k != "learning_rate")
            raise ValueError(f"optax.{self.name} has no option(s) {bad}; allowed: {allowed}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule = {self.schedule!r}; allowed: {list(SCHEDULES)}")
        checks = [
            (math.isfinite(self.learning_rate) and self.learning_rate > 0, "learning_rate > 0"),
            (0 <= self.final_fraction <= 1, "final_fraction in [0, 1]"),
            (self.warmup_steps >= 0, "warmup_steps ≥ 0"),
            (self.clip_norm is None or self.clip_norm > 0, "clip_norm > 0"),
            (self.patience is None or self.patience >= 1, "patience ≥ 1"),
            (self.min_delta >= 0, "min_delta ≥ 0"),
            (0 < self.backoff < 1, "backoff in (0, 1)"),
            (self.max_backoffs >= 0, "max_backoffs ≥ 0"),
        ]
        for ok, rule in checks:
            if not ok:
                raise ValueError(f"optimizer: need {rule}")
        return self

    def schedule_fn(self, steps: int):
        """The learning rate as a function of the step (an optax schedule or a float)."""
        lr, n = self.learning_rate, max(steps, 1)
        if self.schedule == "cosine":
            return optax.cosine_decay_schedule(lr, n, alpha=self.final_fraction)
        if self.schedule == "exponential":
            return optax.exponential_decay(lr, n, max(self.final_fraction, 1e-12))
        if self.schedule == "warmup_cosine":
            n = max(n, self.warmup_steps + 1)
            return optax.warmup_cosine_decay_schedule(
                0.0, lr, self.warmup_steps, n, lr * self.final_fraction
            )
        return lr

    def build(self, steps: int) -> optax.GradientTransformation:
        """clip_by_global_norm (when on), then the named optimiser on the schedule."""
        opt = getattr(optax, self.name)(learning_rate=self.schedule_fn(steps), **dict(self.options))
        if self.clip_norm is None:
            return opt
        return optax.chain(optax.clip_by_global_norm(self.clip_norm), opt)

    def learning_rate_at(self, step: int, steps: int) -> float:
        lr = self.schedule_fn(steps)
        return float(lr(step)) if callable(lr) else float(lr)


class LoopState(NamedTuple):
    """Everything ``optimize`` carries from one step to the next (host and JAX values)."""

    next_step: int  # the step to run next
    k: int  # iterations accepted so far
    theta: dict  # the iterate to evaluate next
    opt_state: Any  # the optax state
    prev: tuple | None  # (θ, optax state, gradient) of the last accepted iterate
    last_ok: dict  # the last accepted θ (θ0 before any)
    scale: float  # the NaN guard's update scale
    fails: int  # non-finite steps in a row
    best: float  # the plateau test's best loss
    since_best: int  # steps since it fell
    best_sel: tuple  # (loss, θ) of the best selectable iterate, (inf, None) before any
    history: list
    status: str  # "completed" while the loop may go on


class OptimizeResult(NamedTuple):
    theta: dict  # the best accepted iterate (see ``optimize``)
    history: list  # one dict per evaluation
    status: str  # "completed" | "plateau" | "nan_guard"
    wall_s: float


def optimize(
    value_and_grad: Callable,
    theta0: dict,
    spec: OptimizerSpec,
    *,
    steps: int,
    plateau_start: int = 0,
    select_from: int = 0,
    callback: Callable[[dict], None] | None = None,
    record: Callable[[dict, int], dict] | None = None,
    on_state: Callable[[LoopState], None] | None = None,
    resume: LoopState | None = None,
) -> OptimizeResult:
    """The optax loop. value_and_grad(θ, k) -> (loss, aux, grad); ``steps`` evaluations.

    k is the iteration: the number of updates accepted so far (a retried step keeps its k, so
    a schedule that depends on k, such as the surrogate's δ, holds still while the guard
    backs off). ``plateau_start`` and ``select_from`` count iterations too.

    NaN guard: when the loss or the gradient at θ is not finite, θ and the optimiser state go
    back to the last accepted iterate and its update is applied again scaled by ``backoff``ⁿ
    (n failures so far; the scale stays reduced afterwards), so no non-finite θ is ever kept;
    after ``max_backoffs`` failures in a row the loop stops (status ``nan_guard``). A
    non-finite loss at θ0 raises ``FloatingPointError``. Returns the accepted iterate with the
    lowest loss among steps ≥ ``select_from`` (the losses before it, at other surrogate widths,
    are not comparable), else the last accepted one. ``record(θ, step)`` adds fields (the gains)
    to each accepted step's history entry; ``callback(entry)`` is called after each step.

    on_state(LoopState) is called at the end of every step with everything the loop needs to
    go on (``tune``'s checkpoint); ``resume``: such a state, to continue from it as if the loop
    had never stopped (same θ0, spec and steps; the history is the one an uninterrupted run
    writes, wall times apart).
    """
    if steps < 1:
        raise ValueError(f"steps = {steps}: give a budget of at least 1 step")
    spec.validate()
    opt = spec.build(steps)
    if resume is None:
        resume = LoopState(
            next_step=0, k=0, theta=theta0, opt_state=opt.init(theta0), prev=None,
            last_ok=theta0, scale=1.0, fails=0, best=math.inf, since_best=0,
            best_sel=(math.inf, None), history=[], status="completed",
        )  # fmt: skip
    r = resume
    theta, state, prev, last_ok = r.theta, r.opt_state, r.prev, r.last_ok
    scale, fails, best, since_best, best_sel = r.scale, r.fails, r.best, r.since_best, r.best_sel
    history, status, k = list(r.history), r.status, r.k
    t0 = time.perf_counter()

    def save(next_step: int) -> None:
        if on_state is not None:
            on_state(
                LoopState(
                    next_step, k, theta, state, prev, last_ok, scale, fails, best, since_best,
                    best_sel, history, status,
                )
            )  # fmt: skip

    for step in range(r.next_step if r.status == "completed" else steps, steps):
        ts = time.perf_counter()
        loss, aux, grad = value_and_grad(theta, k)
        gnorm = float(optax.tree.norm(grad))
        loss = float(loss)
        ok = math.isfinite(loss) and math.isfinite(gnorm)
        entry = {
            "step": step,
            "iteration": k,
            "loss": loss if ok else None,
            "grad_norm": gnorm if ok else None,
            "accepted": ok,
            "update_scale": scale,
            "learning_rate": spec.learning_rate_at(k, steps) * scale,
        }
        if ok:
            entry.update({k: _item(v) for k, v in aux.items()})
            if record is not None:
                entry.update(record(theta, step))
        entry["wall_s"] = time.perf_counter() - ts
        history.append(entry)
        if callback is not None:
            callback(entry)
        if not ok:
            if prev is None:
                raise FloatingPointError(
                    f"the loss or its gradient is not finite at the initial gains (loss {loss})"
                )
            fails += 1
            if fails > spec.max_backoffs:
                status = "nan_guard"
                save(step + 1)
                break
            scale *= spec.backoff
            theta, state, g_prev = prev
            updates, state = opt.update(g_prev, state, theta)
            theta = _step(theta, updates, scale)
            save(step + 1)
            continue
        fails = 0
        if k >= select_from and loss < best_sel[0]:
            best_sel = (loss, theta)
        last_ok = theta
        prev = (theta, state, grad)
        updates, state = opt.update(grad, state, theta)
        theta = _step(theta, updates, scale)
        k += 1
        if spec.patience is not None and k - 1 >= plateau_start:
            if loss < best * (1 - spec.min_delta):
                best, since_best = loss, 0
            else:
                since_best += 1
                if since_best >= spec.patience:
                    status = "plateau"
                    save(step + 1)
                    break
        save(step + 1)
    chosen = best_sel[1] if best_sel[1] is not None else last_ok
    return OptimizeResult(chosen, history, status, time.perf_counter() - t0)


def _step(theta, updates, scale):
    return optax.apply_updates(theta, jax.tree_util.tree_map(lambda u: scale * u, updates))


def _item(v):
    a = np.asarray(v)
    return a.item() if a.ndim == 0 else a.tolist()


def gains_record(gains: Gains) -> dict:
    """{"gains": {name: per-joint list}} for a history entry."""
    return {"gains": {k: np.asarray(v, np.float64).tolist() for k, v in gains._asdict().items()}}


class TuneResult(NamedTuple):
    gains: Gains  # the tuned gains (float64 NumPy leaves)
    theta: dict
    history: list
    status: str
    wall_s: float  # the optimiser loop and the selection
    steps: int  # evaluations made
    selected_step: int  # the step whose gains are returned


def tune(
    problem: Problem,
    spec: OptimizerSpec,
    *,
    steps: int,
    callback: Callable[[dict], None] | None = None,
    select_every: int | None = 5,
    checkpoint: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> TuneResult:
    """Gradient descent on ``objective`` from the problem's gains, δ_t on the surrogate schedule.

    Each step is one value-and-gradient of the loss over the whole training batch. Without a
    surrogate the result is the accepted iterate with the lowest loss (see ``optimize``). With
    the surrogate, a low surrogate loss need not mean a low loss under sgn (e.g. a large Q is
    smooth under s/(|s|+δ) but switches ±Q under sgn), so the iterate returned is chosen by the
    user's law on the training batch (never the held-out one) among: the initial gains, every
    ``select_every``-th accepted step, the last accepted step and the surrogate's best (the
    user's-law loss does not depend on δ_t, so every step is comparable); each costs one
    forward pass, recorded as ``user_law_loss`` in its history entry (``select_every=None``:
    keep the surrogate's best). Evaluate the result with ``evaluate`` before quoting numbers.

    checkpoint(arrays) is called after every step with the loop's state as named NumPy arrays
    (``pack_state``; the caller writes them, e.g. as an npz); ``resume``: such arrays, to go on
    from that step (same problem, spec and steps) with the history of an uninterrupted run.
    """
    t0 = time.perf_counter()
    sur = problem.surrogate
    active = problem.uses_surrogate
    n_anneal = sur.anneal_steps(steps) if active else 0
    select_from = min(n_anneal, steps - 1)

    def vg(theta, k):
        delta = sur.delta(k, steps) if active else None
        fn = value_and_grad(problem, delta, has_aux=True)
        (loss, aux), grad = interrupt.call(lambda: jax.block_until_ready(fn(theta)))
        if delta is not None:
            aux = {**aux, "delta_train": delta}
        return loss, aux, grad

    thetas = {}

    def record(theta, step):
        thetas[step] = theta
        return gains_record(problem.param.to_gains(theta, problem.gains))

    theta0 = problem.theta0()
    opt_state0 = spec.build(steps).init(theta0)
    loop = None
    if resume is not None:
        loop, got = unpack_state(resume, theta0, opt_state0)
        thetas.update(got)
    on_state = None
    if checkpoint is not None:
        on_state = lambda ls: checkpoint(pack_state(ls, thetas))

    res = optimize(
        vg,
        theta0,
        spec,
        steps=steps,
        plateau_start=n_anneal,
        select_from=select_from,
        callback=callback,
        record=record,
        on_state=on_state,
        resume=loop,
    )
    theta = res.theta
    chosen = next((k for k, v in thetas.items() if v is res.theta), 0)
    if active and select_every is not None and thetas:
        accepted = sorted(thetas)
        candidates = {0, accepted[-1], chosen} | {k for k in accepted if k % select_every == 0}
        exp = problem.eval_exp(problem.train_exp.periods)
        best = (math.inf, chosen)
        by_step = {h["step"]: h for h in res.history}
        for k in sorted(candidates & set(thetas)):
            gains = problem.param.to_gains(thetas[k], problem.gains)
            value = _training_loss_call(problem, exp, gains)
            by_step[k]["user_law_loss"] = value if math.isfinite(value) else None
            if math.isfinite(value) and value < best[0]:
                best = (value, k)
        chosen = best[1]
        theta = thetas[chosen]
    gains = problem.param.to_gains(theta, problem.gains)
    gains = Gains(*(np.asarray(g, np.float64) for g in gains))
    wall = time.perf_counter() - t0
    return TuneResult(gains, theta, res.history, res.status, wall, len(res.history), chosen)


# --- checkpoints -----------------------------------------------------------------------------


def _leaves(prefix: str, tree) -> dict[str, np.ndarray]:
    return {
        f"{prefix}/{i:04d}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(tree))
    }


def _tree(prefix: str, arrays: dict, template):
    leaves, treedef = jax.tree_util.tree_flatten(template)
    got = [jnp.asarray(arrays[f"{prefix}/{i:04d}"]) for i in range(len(leaves))]
    return jax.tree_util.tree_unflatten(treedef, got)


def _finite_or_none(x: float):
    return x if math.isfinite(x) else None


def pack_state(ls: LoopState, thetas: dict) -> dict[str, np.ndarray]:
    """``optimize``'s state and the accepted iterates (step -> θ) as named NumPy arrays: the
    trees leaf by leaf ('theta/0000', 'opt_state/0003', 'thetas/12/0001', ...) and 'meta', the
    counters and the history as UTF-8 JSON bytes (uint8). Exact: bits and floats round-trip."""
    step_of = {id(v): k for k, v in thetas.items()}
    meta = {
        "next_step": ls.next_step,
        "k": ls.k,
        "scale": ls.scale,
        "fails": ls.fails,
        "best": _finite_or_none(ls.best),
        "since_best": ls.since_best,
        "best_sel_loss": _finite_or_none(ls.best_sel[0]),
        "best_sel_step": None if ls.best_sel[1] is None else step_of[id(ls.best_sel[1])],
        "last_ok_step": step_of.get(id(ls.last_ok)),
        "has_prev": ls.prev is not None,
        "accepted": sorted(thetas),
        "status": ls.status,
        "history": ls.history,
    }
    arrays = {"meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    arrays |= _leaves("theta", ls.theta) | _leaves("opt_state", ls.opt_state)
    if ls.prev is not None:
        arrays |= _leaves("prev_state", ls.prev[1]) | _leaves("prev_grad", ls.prev[2])
    for k, th in thetas.items():
        arrays |= _leaves(f"thetas/{k}", th)
    return arrays


def state_meta(arrays) -> dict:
    """The 'meta' entry of ``pack_state``'s arrays (counters, history)."""
    return json.loads(np.asarray(arrays["meta"], np.uint8).tobytes().decode())


def unpack_state(arrays, theta0: dict, opt_state0) -> tuple[LoopState, dict]:
    """(LoopState, accepted iterates step -> θ) from ``pack_state``'s arrays; theta0 and
    opt_state0 give the trees' structure (``problem.theta0()``, the optimiser's init)."""
    meta = state_meta(arrays)
    inf = lambda v: math.inf if v is None else v
    thetas = {k: _tree(f"thetas/{k}", arrays, theta0) for k in meta["accepted"]}
    last_ok = theta0 if meta["last_ok_step"] is None else thetas[meta["last_ok_step"]]
    prev = None
    if meta["has_prev"]:
        prev = (
            last_ok,
            _tree("prev_state", arrays, opt_state0),
            _tree("prev_grad", arrays, theta0),
        )
    sel = meta["best_sel_step"]
    ls = LoopState(
        next_step=meta["next_step"],
        k=meta["k"],
        theta=_tree("theta", arrays, theta0),
        opt_state=_tree("opt_state", arrays, opt_state0),
        prev=prev,
        last_ok=last_ok,
        scale=meta["scale"],
        fails=meta["fails"],
        best=inf(meta["best"]),
        since_best=meta["since_best"],
        best_sel=(inf(meta["best_sel_loss"]), None if sel is None else thetas[sel]),
        history=meta["history"],
        status=meta["status"],
    )
    return ls, thetas


# --- the baselines' result (the searches: smrlc_jax.baselines) -------------------------------


class SearchResult(NamedTuple):
    gains: Gains  # the best candidate (float64 NumPy leaves)
    loss: float
    history: list  # one dict per candidate: loss, best so far
    wall_s: float


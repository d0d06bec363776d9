"""Disturbance and sensor models that act inside the closed loop (a pytree of traced values).

Every field is optional (``None`` switches the effect off and removes it from the compiled
loop). Shapes for n joints:

- ``q0_offset`` (n,): initial-state offset q(0) = q_d(0) + offset (rad or m).
- ``periodic_cos``, ``periodic_sin`` (H, n): a repeating (T-periodic) torque disturbance
  d(t) = Σ_h [a_h cos(2π h t/T) + b_h sin(2π h t/T)], h = 1..H (N·m or N): learnable.
- ``torque_noise_std`` (n,): white torque noise, a new draw every Δt (non-repeating).
- ``step_times`` (J,), ``step_torques`` (J, n): torque steps that switch on at the given times
  (s, counted from the start of the run) and stay (non-repeating).
- ``meas_noise_std`` (n,): white noise on the measured joint positions.
- ``quantization`` (n,): encoder resolution; the measurement is rounded to multiples of it.

Random draws come from the ``key`` given to ``simulate``.

The second half of this module samples them: a ``MonteCarloSpec`` (parsed from a sweep
config's ``[montecarlo]`` table by ``spec_from_dict``) holds a distribution for every model a
user switches on (plant and nominal-model mismatch, payload, a Stribeck friction peak, repeating
and non-repeating torque disturbances, sensor effects, initial-state offset); ``sample_one``
draws one (true plant parameters, nominal parameters, ``Disturbance``) triple from one key, and
``sample`` a batch of them from ``fold_in(key, index)``. ``smrlc_jax.montecarlo`` runs them.

What is band-limited here: the torque noise held for ``hold`` seconds (a piecewise-constant
process realised as torque steps, spectrum sinc²(f·hold), first null at 1/hold) is; the white
``torque_noise_std`` (a new draw every Δt, flat up to the Nyquist frequency 1/(2Δt)) is not.
A smoother low-pass noise needs a filter state in the closed loop (not in ``simulate`` yet).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax import joints as J
from smrlc_jax.validate import numeric_array


class Disturbance(NamedTuple):
    q0_offset: jnp.ndarray | None = None
    periodic_cos: jnp.ndarray | None = None
    periodic_sin: jnp.ndarray | None = None
    torque_noise_std: jnp.ndarray | None = None
    step_times: jnp.ndarray | None = None
    step_torques: jnp.ndarray | None = None
    meas_noise_std: jnp.ndarray | None = None
    quantization: jnp.ndarray | None = None

    @property
    def needs_key(self) -> bool:
        return self.torque_noise_std is not None or self.meas_noise_std is not None


NO_DISTURBANCE = Disturbance()


# --- Monte-Carlo sampling -------------------------------------------------------------------
#
# A ``MonteCarloSpec`` says which disturbance and mismatch models are on and from which
# distribution each is drawn. It is a pytree: its structure (which models, counts, names) is
# static, the distributions' parameters are traced leaves, passed to the compiled program as
# arguments. That matters beyond recompilation: as constants, XLA folds them with the sampler's
# own constants (std·√2 of a normal draw) in an order that differed between a one-device and an
# eight-device program, and the draws then differed in the last bit. ``sample_one``
# turns one ``jax.random`` key into one sample, the triple (true plant parameters, nominal
# parameters, ``Disturbance``), all traced pytrees. Every model draws from its own key
# ``split(key, len(_TAGS))[tag]`` (the tags below never change; with JAX's partitionable
# threefry, the default, that key does not depend on the number of tags either), so switching
# one model on or off leaves the draws of the others as they were.

DISTRIBUTIONS = {
    "constant": ("value",),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),
    "uniform": ("low", "high"),
}
"""Distribution names and their parameters (each a scalar, per joint, or the full shape).

constant: the value itself; normal: mean + std·z; lognormal: median·exp(sigma·z) (for factors:
always > 0); uniform: low + (high − low)·u, u ∈ [0, 1). z ~ N(0, 1), independent per entry.
"""

_TAGS = {
    "simulate": 0,
    "plant": 1,
    "nominal": 2,
    "payload": 3,
    "stribeck": 4,
    "q0_offset": 5,
    "periodic": 6,
    "torque_noise": 7,
    "steps": 8,
    "meas_noise": 9,
    "quantization": 10,
}
"""Key tags of the models; fixed, so that adding a model changes no other draw."""

PAYLOAD_FIELDS = {"rtz": "M4", "rtz_lagrangian": "M4"}
"""The end-effector mass parameter that a payload adds to, per plant name."""

MAX_HELD_LEVELS = 20_000
"""Most levels of held (piecewise-constant) torque noise one run may draw (each costs a compare
and n multiply-adds per step)."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=["params"], meta_fields=["kind"])
@dataclass(frozen=True, eq=False)
class Dist:
    """A distribution over an array: ``kind`` from ``DISTRIBUTIONS`` (static), ``params`` its
    parameters (leaves: NumPy float64 arrays, traced inside a program), each broadcasting to the
    shape drawn. Built with ``Dist.make``, which validates.
    """

    kind: str
    params: tuple

    @staticmethod
    def make(kind: str, **params) -> Dist:
        """Validated constructor; raises ``ValueError`` saying what to change."""
        if kind not in DISTRIBUTIONS:
            raise ValueError(f"unknown distribution {kind!r}; allowed: {list(DISTRIBUTIONS)}")
        names = DISTRIBUTIONS[kind]
        if set(params) != set(names):
            raise ValueError(
                f"distribution {kind!r} takes exactly {list(names)}; got {sorted(params)}"
            )
        arrays = {}
        for k in names:
            arrays[k] = numeric_array(f"{kind}.{k}", params[k], error=ValueError)
        if kind == "normal" and np.any(arrays["std"] < 0):
            raise ValueError(f"normal.std = {params['std']!r} must be ≥ 0 (a standard deviation)")
        if kind == "lognormal":
            if np.any(arrays["sigma"] < 0):
                raise ValueError(f"lognormal.sigma = {params['sigma']!r} must be ≥ 0")
            if np.any(arrays["median"] <= 0):
                raise ValueError(f"lognormal.median = {params['median']!r} must be > 0")
        if kind == "uniform":
            try:
                bad = np.any(arrays["low"] > arrays["high"])
            except ValueError:
                raise ValueError(
                    "uniform.low and uniform.high have shapes that do not broadcast"
                ) from None
            if bad:
                raise ValueError(
                    f"uniform.low = {params['low']!r} exceeds high = {params['high']!r}"
                )
        return Dist(kind, tuple(arrays[k] for k in names))

    @staticmethod
    def constant(value) -> Dist:
        return Dist.make("constant", value=value)

    def check_shape(self, shape: tuple[int, ...], where: str) -> None:
        """Raise ``ValueError`` unless every parameter broadcasts to ``shape``."""
        for name, p in zip(DISTRIBUTIONS[self.kind], self.params, strict=True):
            a = np.asarray(p)
            try:
                np.broadcast_to(a, shape)
            except ValueError:
                raise ValueError(
                    f"{where}: {self.kind}.{name} has shape {list(a.shape)}; it must broadcast to "
                    f"{list(shape)} (give a scalar, one value per joint, or the full shape)"
                ) from None

    def draw(self, key, shape: tuple[int, ...], dtype) -> jnp.ndarray:
        """One draw of ``shape`` (independent entries) in ``dtype``."""
        p = [jnp.broadcast_to(jnp.asarray(x, dtype), shape) for x in self.params]
        if self.kind == "constant":
            return p[0]
        if self.kind == "uniform":
            return p[0] + (p[1] - p[0]) * jax.random.uniform(key, shape, dtype)
        z = jax.random.normal(key, shape, dtype)
        if self.kind == "normal":
            return p[0] + p[1] * z
        return p[0] * jnp.exp(p[1] * z)


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["dist"], meta_fields=["name", "apply"]
)
@dataclass(frozen=True, eq=False)
class Perturbation:
    """A sampled change of one plant parameter: ``apply`` 'scale' (p·x) or 'offset' (p + x)."""

    name: str
    dist: Dist
    apply: str = "scale"


_SPEC_META = ("n_dof", "horizon", "payload_field", "periodic_harmonics", "torque_noise_hold")
_SPEC_META += ("step_count",)


@dataclass(frozen=True, eq=False)
class MonteCarloSpec:
    """Which models are on and their distributions; a pytree (``_SPEC_META`` static).

    n_dof: joints; horizon: simulated time P·T (s), the range of random step times.
    plant / nominal: perturbations of the true plant's / the SMC's nominal parameters (the
    nominal model is used only by ``controller = 'smc'``). payload: kg added to the true plant's
    ``payload_field`` (the end-effector mass). stribeck_ratio (n,): (F_s − F_c)/F_c, the peak of
    static over Coulomb friction; stribeck_speed (n,): v_st (rad/s or m/s); the true plant's
    friction gains ΔF_s exp(−(q̇/v_st)²) tanh(q̇/v_s), ΔF_s = ratio·F_c (``with_stribeck``).
    q0_offset (n,). periodic: H harmonics of T with amplitudes (H, n) and uniform random phases
    (repeating: learnable). torque_noise_std (n,): white per Δt (hold = 0) or held for ``hold``
    seconds, then redrawn (piecewise-constant, band-limited in the sinc² sense, first spectral
    null at 1/hold; non-repeating). steps: ``step_count`` torque steps at random times with
    random torques (non-repeating). meas_noise_std (n,), quantization (n,): sensor.
    """

    n_dof: int
    horizon: float
    plant: tuple[Perturbation, ...] = ()
    nominal: tuple[Perturbation, ...] = ()
    payload: Dist | None = None
    payload_field: str | None = None
    stribeck_ratio: Dist | None = None
    stribeck_speed: Dist | None = None
    q0_offset: Dist | None = None
    periodic_harmonics: int = 0
    periodic_amplitude: Dist | None = None
    torque_noise_std: Dist | None = None
    torque_noise_hold: float = 0.0
    step_count: int = 0
    step_time: Dist | None = None
    step_torque: Dist | None = None
    meas_noise_std: Dist | None = None
    quantization: Dist | None = None

    @property
    def held_levels(self) -> int:
        """Levels of held torque noise per run (0 for white noise or none)."""
        if self.torque_noise_std is None or self.torque_noise_hold <= 0:
            return 0
        return int(np.ceil(self.horizon / self.torque_noise_hold - 1e-9))


jax.tree_util.register_dataclass(
    MonteCarloSpec,
    data_fields=[f for f in MonteCarloSpec.__dataclass_fields__ if f not in _SPEC_META],
    meta_fields=list(_SPEC_META),
)


class Amplitudes(NamedTuple):
    """Traced multipliers of the sampled effects (scalars; 1 = as sampled, 0 = off).

    mismatch scales the deviation of every plant and nominal parameter from its base value
    (factor f → 1 + s(f − 1), offset x → s·x, payload and Stribeck peak → s·x); the others
    multiply their disturbance: periodic torque, random steps, torque noise (white or held),
    measurement noise, initial-state offset. Quantization is never scaled.
    """

    mismatch: jnp.ndarray = 1.0
    periodic: jnp.ndarray = 1.0
    steps: jnp.ndarray = 1.0
    torque_noise: jnp.ndarray = 1.0
    meas_noise: jnp.ndarray = 1.0
    q0_offset: jnp.ndarray = 1.0


class StribeckParams(NamedTuple):
    """Parameters of a plant wrapped by ``with_stribeck``: its own and the Stribeck term's."""

    base: Any  # the plant's parameter tuple
    ratio: jnp.ndarray  # (n,) (F_s − F_c)/F_c
    speed: jnp.ndarray  # (n,) Stribeck speed v_st (rad/s or m/s)


_PARAM_FUNCS = ("mass_matrix", "coriolis", "gravity", "bias_fn", "mass_diagonal")
"""``Plant`` fields that take the parameter tuple first (lifted onto ``StribeckParams.base``)."""


@functools.cache
def with_stribeck(plant):
    """The same robot with a Stribeck peak added to its friction; parameters ``StribeckParams``.

    f(q̇) = f_base(q̇) + ratio ⊙ F_c ⊙ exp(−(q̇/v_st)²) ⊙ tanh(q̇/v_s), using the base plant's
    F_c and v_s (so the plant's parameters must have them). A plant's own ``acceleration_fn``
    (which includes its friction) gets the extra term as a torque. Cached: one wrapper per
    plant, so ``Experiment``s built on it compare equal and share their compilation.
    """

    def stribeck(p, qd):
        peak = p.ratio * p.base.Fc * J.exp(-((qd / p.speed) ** 2))  # either per-joint form
        return peak * J.tanh(qd / p.base.v_s)

    def lift(f):
        return lambda p, *args: f(p.base, *args)

    kw = {f: lift(getattr(plant, f)) for f in _PARAM_FUNCS if getattr(plant, f, None) is not None}
    acc = getattr(plant, "acceleration_fn", None)
    if acc is not None:
        kw["acceleration_fn"] = lambda p, q, qd, u: acc(p.base, q, qd, u - stribeck(p, qd))
    return dataclasses.replace(
        plant,
        name=f"{plant.name}+stribeck",
        friction=lambda p, qd: plant.friction(p.base, qd) + stribeck(p, qd),
        default_params=lambda: StribeckParams(
            plant.default_params(), jnp.zeros(plant.n_dof), jnp.ones(plant.n_dof)
        ),
        **kw,
    )


def plant_for(spec: MonteCarloSpec, plant):
    """The plant the samples of ``spec`` run on (``with_stribeck(plant)`` when Stribeck is on)."""
    return with_stribeck(plant) if spec.stribeck_ratio is not None else plant


def _perturb(perturbations, params, key, s, dtype):
    fields = type(params)._fields
    out = params._asdict()
    keys = jax.random.split(key, len(fields)) if perturbations else None
    for pert in perturbations:
        base = jnp.asarray(out[pert.name], dtype)
        x = pert.dist.draw(keys[fields.index(pert.name)], base.shape, dtype)
        if pert.apply == "scale":
            out[pert.name] = base * (1 + s * (x - 1))
        else:
            out[pert.name] = base + s * x
    return type(params)(**out)


def sample_one(
    spec: MonteCarloSpec,
    key,
    plant_params,
    nominal_params,
    amplitudes: Amplitudes | None = None,
    dtype=None,
):
    """One sample from one key: (true plant parameters, nominal parameters, ``Disturbance``).

    Pure and jit-able (``spec`` static). The parameter tuples are ``StribeckParams`` wrapping the
    plant's own when ``spec`` has a Stribeck term (run them on ``plant_for(spec, plant)``).
    amplitudes: ``Amplitudes`` (default all 1). dtype: of the draws (default float32, or float64
    when x64 is on).
    """
    amp = Amplitudes() if amplitudes is None else amplitudes
    dtype = jnp.dtype(dtype or jnp.asarray(0.0).dtype)
    amp = Amplitudes(*(jnp.asarray(a, dtype) for a in amp))
    n = spec.n_dof
    keys = jax.random.split(key, len(_TAGS))  # one vectorised hash for all the models' keys
    k = {name: keys[tag] for name, tag in _TAGS.items()}

    plant = _perturb(spec.plant, plant_params, k["plant"], amp.mismatch, dtype)
    nominal = _perturb(spec.nominal, nominal_params, k["nominal"], amp.mismatch, dtype)
    if spec.payload is not None:
        mass = spec.payload.draw(k["payload"], (), dtype)
        f = spec.payload_field
        plant = plant._replace(**{f: jnp.asarray(getattr(plant, f), dtype) + amp.mismatch * mass})
    if spec.stribeck_ratio is not None:
        k_r, k_v = jax.random.split(k["stribeck"])
        ratio = amp.mismatch * spec.stribeck_ratio.draw(k_r, (n,), dtype)
        speed = spec.stribeck_speed.draw(k_v, (n,), dtype)
        plant = StribeckParams(plant, ratio, speed)
        nominal = StribeckParams(nominal, jnp.zeros((n,), dtype), jnp.ones((n,), dtype))

    d = {}
    if spec.q0_offset is not None:
        d["q0_offset"] = amp.q0_offset * spec.q0_offset.draw(k["q0_offset"], (n,), dtype)
    if spec.periodic_amplitude is not None:
        H = spec.periodic_harmonics
        k_a, k_p = jax.random.split(k["periodic"])
        A = amp.periodic * spec.periodic_amplitude.draw(k_a, (H, n), dtype)
        phase = jax.random.uniform(k_p, (H, n), dtype, 0.0, 2 * np.pi)
        d["periodic_cos"], d["periodic_sin"] = A * jnp.cos(phase), A * jnp.sin(phase)
    times, torques = [], []
    if spec.torque_noise_std is not None:
        k_s, k_w = jax.random.split(k["torque_noise"])
        std = amp.torque_noise * spec.torque_noise_std.draw(k_s, (n,), dtype)
        J = spec.held_levels
        if J == 0:
            d["torque_noise_std"] = std
        else:
            levels = std * jax.random.normal(k_w, (J, n), dtype)
            times.append(jnp.arange(J, dtype=dtype) * spec.torque_noise_hold)
            torques.append(jnp.diff(levels, axis=0, prepend=jnp.zeros((1, n), dtype)))
    if spec.step_count:
        J = spec.step_count
        k_t, k_u = jax.random.split(k["steps"])
        times.append(spec.step_time.draw(k_t, (J,), dtype))
        torques.append(amp.steps * spec.step_torque.draw(k_u, (J, n), dtype))
    if times:
        d["step_times"] = jnp.concatenate(times)
        d["step_torques"] = jnp.concatenate(torques)
    if spec.meas_noise_std is not None:
        d["meas_noise_std"] = amp.meas_noise * spec.meas_noise_std.draw(
            k["meas_noise"], (n,), dtype
        )
    if spec.quantization is not None:
        d["quantization"] = spec.quantization.draw(k["quantization"], (n,), dtype)
    return plant, nominal, Disturbance(**d)


def sample_key(key, index):
    """The key of sample ``index``: fold_in(key, index), whatever the chunking or devices."""
    return jax.random.fold_in(key, index)


def simulation_key(sample_key_):
    """The key ``simulate`` gets for its in-loop noise, derived from the sample's key."""
    return jax.random.split(sample_key_, len(_TAGS))[_TAGS["simulate"]]


def sample(
    spec: MonteCarloSpec,
    key,
    n_samples: int,
    base_params,
    nominal_params=None,
    *,
    start: int = 0,
    amplitudes: Amplitudes | None = None,
    dtype=None,
):
    """Samples start..start+n_samples−1 as batched pytrees (leading axis n_samples).

    Returns (plant_params_batch, nominal_batch, disturbance_batch). Sample i is
    ``sample_one(spec, fold_in(key, i), ...)``, so any sample can be regenerated alone.
    nominal_params defaults to base_params.
    """
    nominal_params = base_params if nominal_params is None else nominal_params
    idx = start + jnp.arange(n_samples)
    one = lambda i: sample_one(
        spec, sample_key(key, i), base_params, nominal_params, amplitudes, dtype
    )
    return jax.vmap(one)(idx)


sample_jit = jax.jit(sample, static_argnums=(2,), static_argnames=("dtype",))
"""``sample`` compiled once per spec structure, sample count and dtype (the distributions'
parameters and ``start`` are traced)."""


def spec_from_dict(table: dict, *, plant, horizon: float) -> MonteCarloSpec:
    """Build a ``MonteCarloSpec`` from a ``[montecarlo]`` table (as read from TOML).

    Keys (all optional): ``plant`` and ``nominal`` (tables: parameter name → distribution; a
    distribution table may add ``apply = "scale"`` (default, a factor) or ``"offset"``),
    ``payload`` (kg), ``stribeck`` (table: ``ratio``, ``speed``), ``q0_offset``, ``periodic``
    (table: ``harmonics``, ``amplitude``), ``torque_noise`` (table: ``std``, ``hold`` s, default
    0 = white), ``steps`` (table: ``count``, ``torque``, ``time`` default uniform over the run),
    ``meas_noise``, ``quantization``. A distribution is a number or list (constant) or a table
    ``{dist = "normal", mean = ..., std = ...}`` (see ``DISTRIBUTIONS``). Raises ``ValueError``
    naming the key.
    """
    n = plant.n_dof
    where = "[montecarlo]"
    allowed = {
        "plant", "nominal", "payload", "stribeck", "q0_offset", "periodic", "torque_noise",
        "steps", "meas_noise", "quantization",
    }  # fmt: skip
    _known(table, allowed, where)
    kw: dict[str, Any] = {"n_dof": n, "horizon": float(horizon)}
    params = plant.default_params()
    for group in ("plant", "nominal"):
        sub = _table(table, group, where)
        perts = []
        for name, raw in sub.items():
            at = f"[montecarlo.{group}].{name}"
            if name not in params._fields:
                raise ValueError(
                    f"{at}: plant {plant.name!r} has no parameter {name!r}; "
                    f"allowed: {list(params._fields)}"
                )
            apply = "scale"
            if isinstance(raw, dict) and "apply" in raw:
                raw = dict(raw)
                apply = raw.pop("apply")
                if apply not in ("scale", "offset"):
                    raise ValueError(f"{at}.apply = {apply!r}; allowed: ['scale', 'offset']")
            d = _dist(raw, at)
            d.check_shape(np.shape(getattr(params, name)), at)
            perts.append(Perturbation(name, d, apply))
        kw[group] = tuple(perts)
    if "payload" in table:
        if plant.name not in PAYLOAD_FIELDS:
            raise ValueError(
                f"[montecarlo].payload: plant {plant.name!r} has no end-effector mass parameter; "
                f"payload works for {sorted(PAYLOAD_FIELDS)} "
                "(use [montecarlo.plant] with apply = 'offset')"
            )
        kw["payload"] = _dist(table["payload"], "[montecarlo].payload", shape=())
        kw["payload_field"] = PAYLOAD_FIELDS[plant.name]
    if "stribeck" in table:
        sub = _table(table, "stribeck", where)
        at = "[montecarlo.stribeck]"
        _known(sub, {"ratio", "speed"}, at)
        if not {"Fc", "v_s"} <= set(params._fields):
            raise ValueError(
                f"{at}: plant {plant.name!r} has no Fc and v_s parameters "
                "to build a Stribeck term on"
            )
        if "ratio" not in sub or "speed" not in sub:
            raise ValueError(
                f"{at}: give both ratio ((F_s − F_c)/F_c) and speed (v_st, rad/s or m/s)"
            )
        kw["stribeck_ratio"] = _dist(sub["ratio"], f"{at}.ratio", shape=(n,))
        kw["stribeck_speed"] = _dist(sub["speed"], f"{at}.speed", shape=(n,), positive=True)
    if "q0_offset" in table:
        kw["q0_offset"] = _dist(table["q0_offset"], "[montecarlo].q0_offset", shape=(n,))
    if "periodic" in table:
        sub = _table(table, "periodic", where)
        at = "[montecarlo.periodic]"
        _known(sub, {"harmonics", "amplitude"}, at)
        H = _count(sub.get("harmonics", 1), f"{at}.harmonics")
        if "amplitude" not in sub:
            raise ValueError(f"{at}: give amplitude (N·m or N per harmonic and joint)")
        kw["periodic_harmonics"] = H
        kw["periodic_amplitude"] = _dist(sub["amplitude"], f"{at}.amplitude", shape=(H, n))
    if "torque_noise" in table:
        sub = _table(table, "torque_noise", where)
        at = "[montecarlo.torque_noise]"
        _known(sub, {"std", "hold"}, at)
        if "std" not in sub:
            raise ValueError(f"{at}: give std (N·m or N per joint)")
        kw["torque_noise_std"] = _dist(sub["std"], f"{at}.std", shape=(n,), nonneg=True)
        hold = sub.get("hold", 0.0)
        if (
            isinstance(hold, bool)
            or not isinstance(hold, int | float)
            or not np.isfinite(hold)
            or hold < 0
        ):
            raise ValueError(f"{at}.hold = {hold!r} must be a number ≥ 0 (s; 0 = white noise)")
        kw["torque_noise_hold"] = float(hold)
    if "steps" in table:
        sub = _table(table, "steps", where)
        at = "[montecarlo.steps]"
        _known(sub, {"count", "time", "torque"}, at)
        J = _count(sub.get("count", 1), f"{at}.count")
        if "torque" not in sub:
            raise ValueError(f"{at}: give torque (N·m or N per joint)")
        kw["step_count"] = J
        kw["step_torque"] = _dist(sub["torque"], f"{at}.torque", shape=(J, n))
        time = sub.get("time", {"dist": "uniform", "low": 0.0, "high": float(horizon)})
        kw["step_time"] = _dist(time, f"{at}.time", shape=(J,))
    if "meas_noise" in table:
        kw["meas_noise_std"] = _dist(
            table["meas_noise"], "[montecarlo].meas_noise", shape=(n,), nonneg=True
        )
    if "quantization" in table:
        kw["quantization"] = _dist(
            table["quantization"], "[montecarlo].quantization", shape=(n,), positive=True
        )
    spec = MonteCarloSpec(**kw)
    if spec.held_levels > MAX_HELD_LEVELS:
        raise ValueError(
            f"[montecarlo.torque_noise].hold = {spec.torque_noise_hold} s gives {spec.held_levels} "
            f"levels over the {horizon} s run (at most {MAX_HELD_LEVELS}); "
            "hold longer, or hold = 0 for white noise"
        )
    return spec


def _known(table: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _table(table: dict, key: str, where: str) -> dict:
    sub = table.get(key, {})
    if not isinstance(sub, dict):
        raise ValueError(f"{where}.{key} must be a table")
    return sub


def _count(v, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{where} = {v!r} must be a whole number ≥ 1")
    return v


def _dist(
    raw,
    where: str,
    *,
    shape: tuple[int, ...] | None = None,
    positive: bool = False,
    nonneg: bool = False,
) -> Dist:
    """A number or list (constant) or a ``{dist = ..., ...}`` table, validated at ``where``;
    ``positive``: every draw > 0; ``nonneg``: every draw ≥ 0 (a standard deviation)."""
    try:
        if isinstance(raw, dict):
            raw = dict(raw)
            if "dist" not in raw:
                raise ValueError(f"give dist = one of {list(DISTRIBUTIONS)} and its parameters")
            d = Dist.make(raw.pop("dist"), **raw)
        else:
            d = Dist.constant(raw)
        if shape is not None:
            d.check_shape(shape, where)
    except ValueError as err:
        msg = str(err)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    if positive and d.kind in ("constant", "uniform") and np.any(np.asarray(d.params[0]) <= 0):
        raise ValueError(f"{where}: every value must be > 0")
    if positive and d.kind == "normal":
        raise ValueError(f"{where}: must stay > 0; use lognormal, uniform or constant")
    if nonneg and d.kind in ("constant", "uniform") and np.any(np.asarray(d.params[0]) < 0):
        what = "every value" if d.kind == "constant" else "uniform.low"
        raise ValueError(
            f"{where}: {what} must be ≥ 0 (a standard deviation), got {np.asarray(d.params[0]).tolist()}"
        )
    if nonneg and d.kind == "normal":
        raise ValueError(
            f"{where}: a standard deviation must stay ≥ 0 and a normal draw can be negative; "
            "use lognormal, uniform or constant"
        )
    return d

"""TOML experiment files → a validated ``Config`` (static ``Experiment`` + traced pytrees).

One vocabulary across TOML, CLI and Python, from the paper. Sections and keys:

[experiment]  name, plant, controller, periods, dtype, seed, divergence_threshold
[timing]      dt, substeps, integrator, a, delay
[trajectory]  kind (circle | square | joint_cosine) and its fields (T, radius/side, center,
              plane, v_max; or q0, amplitude); or joint_csv | cartesian_csv, rows from a CSV
              file (``smrlc_jax.paths``: file, T, close, blend, v_max, a_max, ...)
[learning]    law, N, kernel_slope, kernel_span, shape, n_harmonics
[controller]  reaching, smc_scaling
[gains]       Lambda, Gamma, K, Q, K_L, delta (per-joint lists or scalars)
[plant]       the true plant's parameters (keys of the plant's parameter tuple)
[nominal]     the SMC's model parameters (same keys; missing keys copy [plant])
[disturbance] keys of ``smrlc_jax.disturbance.Disturbance``
[bound]       L0, L1, L2, lambda_max_M, sigma_s, source: the theorem's constants for
              ``smrlc bound`` (``smrlc_jax.bound_inputs.parse_table``; written by ``smrlc tune``)

Every error is a ``ConfigError`` naming the key and what is allowed, raised before any compute.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from smrlc_jax import trajectory as traj
from smrlc_jax.control.learning import LAWS, SHAPES, LearningLaw
from smrlc_jax.disturbance import Disturbance
from smrlc_jax.gains import GAIN_NAMES, Gains, make_gains
from smrlc_jax.plants import PLANTS
from smrlc_jax.sim import Experiment
from smrlc_jax.validate import ConfigError, check_keys, choice, number, numeric_array

DATA_DIR = Path(__file__).resolve().parent / "data"
EXPERIMENTS_DIR = DATA_DIR / "experiments"
DEFAULT_CONFIG = EXPERIMENTS_DIR / "rtz_circle.toml"
MODEL_PLANTS = ("mjx", "chain")
"""Plants built from a model file ([experiment].model): MJX (``plants/mjx.py``) or the closed-form
serial chain of the same model (``plants/chain.py``)."""


SECTIONS = {
    "experiment": {
        "name",
        "plant",
        "controller",
        "periods",
        "dtype",
        "seed",
        "divergence_threshold",
        "model",  # the keys below: plant = "mjx" or "chain" only
        "kinematics",
        "allow_constraints",
        "actuators",
    },
    "timing": {"dt", "substeps", "integrator", "a", "delay"},
    "trajectory": None,  # depends on kind
    "learning": {
        "law",
        "N",
        "kernel_slope",
        "kernel_span",
        "shape",
        "n_harmonics",
        "leakage",
        "dead_zone",
        "projection",
        "lowpass_hz",
    },
    "controller": {"reaching", "smc_scaling", "torque_limit"},
    "gains": set(GAIN_NAMES),
    "plant": None,  # depends on plant
    "nominal": None,
    "disturbance": set(Disturbance._fields),
    "bound": None,  # smrlc_jax.bound_inputs.parse_table
}


@dataclass(frozen=True)
class Config:
    experiment: Experiment
    gains: Gains
    plant_params: Any
    nominal_params: Any
    disturbance: Disturbance | None
    seed: int
    name: str
    resolved: dict  # the complete config as plain TOML-able values


def _check_keys(section: str, table: dict, allowed: set[str]) -> None:
    check_keys(section, table, allowed)


def _num(section, key, value, **kw):
    return number(f"[{section}].{key}", value, **kw)


def _choice(section, key, value, allowed):
    return choice(f"[{section}].{key}", value, allowed)


def _params_from(section: str, table: dict, defaults) -> Any:
    fields = defaults._fields
    _check_keys(section, table, set(fields))
    out = {}
    for k in fields:
        d = np.asarray(defaults._asdict()[k], dtype=np.float64)
        if k not in table:
            out[k] = d
            continue
        v = np.asarray(table[k], dtype=np.float64) if not isinstance(table[k], str) else None
        if v is None or v.shape != d.shape:
            raise ConfigError(
                f"[{section}].{k} = {table[k]!r} must have shape {list(d.shape) or 'scalar'}"
            )
        if not np.all(np.isfinite(v)):
            raise ConfigError(f"[{section}].{k} = {table[k]!r} must be finite")
        if np.any(v < 0):
            raise ConfigError(f"[{section}].{k} = {table[k]!r} must be ≥ 0")
        if k == "v_s" and np.any(v <= 0):
            raise ConfigError(
                f"[{section}].{k} = {table[k]!r} must be > 0 (the speed of the tanh in the friction)"
            )
        out[k] = v
    return type(defaults)(**out)


def _path_from(table: dict, plant, base_dir: Path):
    """(kind, path, resolved [trajectory] table)."""
    from smrlc_jax import paths

    t = dict(table)
    kind = t.pop("kind", "circle")
    _choice("trajectory", "kind", kind, [*traj.TRAJECTORIES, *paths.KEYS])
    if kind in paths.KEYS:  # rows from a CSV file (relative to the config file)
        path, resolved = paths.from_table(kind, t, plant, base_dir)
        return kind, path, resolved
    cls = traj.TRAJECTORIES[kind]
    names = {f.name for f in dataclasses.fields(cls)}
    _check_keys("trajectory", t, names)
    vectors = {f.name for f in dataclasses.fields(cls) if str(f.type).startswith("tuple")}
    kw = {}
    for k, v in t.items():
        if k in vectors:
            if not isinstance(v, list):
                raise ConfigError(f"[trajectory].{k} = {v!r} must be a list of numbers")
            kw[k] = tuple(_num("trajectory", k, x) for x in v)
        elif k == "plane":
            kw[k] = v
        else:
            kw[k] = _num("trajectory", k, v, positive=k in ("T", "radius", "side", "v_max"))
    if "center" in kw and len(kw["center"]) != 3:
        raise ConfigError(
            f"[trajectory].center has {len(kw['center'])} entries; give 3 (x, y, z in m)"
        )
    path = cls(**kw)
    try:
        path.validate()
    except ValueError as err:
        raise ConfigError(f"[trajectory]: {err}") from None
    resolved = {
        "kind": kind,
        **{k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(path).items()},
    }
    return kind, path, resolved


def _mjx_plant(ex: dict, base_dir: Path):
    try:
        from smrlc_jax.plants import mjx
    except ImportError as err:
        raise ConfigError(
            f"[experiment].plant = 'mjx' needs MuJoCo MJX ({err}); install it with "
            "pip install -e '.[mjx]'"
        ) from None
    try:
        if ex.get("plant") == "chain":
            from smrlc_jax.plants import chain

            return chain.plant_from_config(ex, base_dir=base_dir)
        return mjx.plant_from_config(ex, base_dir=base_dir)
    except mjx.MJCFError as err:
        raise ConfigError(str(err)) from None


def from_dict(raw: dict, name: str = "config", base_dir: str | Path = ".") -> Config:
    """Validate a config dict (as read from TOML) and build the ``Config``.

    base_dir: the folder that relative paths in the config (an MJCF ``model``) start from."""
    raw = copy.deepcopy(raw)
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"unknown section(s) {', '.join(f'[{s}]' for s in unknown)}; "
            f"allowed: {sorted(SECTIONS)}"
        )
    for sec, allowed in SECTIONS.items():
        if sec in raw and not isinstance(raw[sec], dict):
            raise ConfigError(f"[{sec}] must be a table")
        if allowed is not None and sec in raw:
            _check_keys(sec, raw[sec], allowed)
    ex, tm, lr, ct = (raw.get(s, {}) for s in ("experiment", "timing", "learning", "controller"))

    if ex.get("plant") in MODEL_PLANTS:
        plant = _mjx_plant(ex, Path(base_dir))
        plant_name = ex["plant"]
    else:
        mjx_keys = sorted({"model", "kinematics", "allow_constraints", "actuators"} & set(ex))
        if mjx_keys:
            raise ConfigError(f"[experiment].{mjx_keys[0]} is only for plant = 'mjx' or 'chain'")
        plant_name = _choice("experiment", "plant", ex.get("plant", "rtz"), [*PLANTS, *MODEL_PLANTS])
        plant = PLANTS[plant_name]
    kind, path, traj_resolved = _path_from(raw.get("trajectory", {}), plant, Path(base_dir))

    dt = _num("timing", "dt", tm.get("dt", 1e-3), positive=True)
    a = _num("timing", "a", tm.get("a", 5), positive=True, integer=True)
    try:
        S = traj.steps_per_period(path.T, dt)
    except ValueError as err:
        raise ConfigError(f"[timing].dt / [trajectory].T: {err}") from None
    if S % a:
        raise ConfigError(
            f"[timing].a = {a} does not divide the {S} steps per period; choose a divisor of {S}"
        )
    try:
        traj.reference(path, plant, dt)  # cached: simulate reuses it
    except ValueError as err:
        raise ConfigError(f"[trajectory]: {err}") from None
    N = _num("learning", "N", lr.get("N", 100), integer=True)
    if N < 2:
        raise ConfigError(f"[learning].N = {N} must be ≥ 2 (number of shape functions)")
    slope = _num("learning", "kernel_slope", lr.get("kernel_slope", 2.0), positive=True)
    if "kernel_span" in lr:
        span = _num("learning", "kernel_span", lr["kernel_span"], positive=True)
        if span > path.T:
            raise ConfigError(
                f"[learning].kernel_span = {span} s is longer than the period T = {path.T} s"
            )
        if abs(span - 2.0 / slope) > 1e-9 * span:
            raise ConfigError(
                f"[learning].kernel_span = {span} s disagrees with kernel_slope = {slope} 1/s: "
                f"the kernel of Eqs. 40-42 reaches zero at span 2/m = {2.0 / slope:.6g} s; "
                "give one of them, or both consistent"
            )
    if 2.0 / slope > path.T:
        raise ConfigError(
            f"[learning].kernel_span = {2.0 / slope} s is longer than the period T = {path.T} s"
        )
    learning = LearningLaw(
        law=_choice("learning", "law", lr.get("law", "nodal"), LAWS),
        N=N,
        kernel_slope=slope,
        shape=_choice("learning", "shape", lr.get("shape", "hat"), SHAPES),
        n_harmonics=_num(
            "learning", "n_harmonics", lr.get("n_harmonics", 20), positive=True, integer=True
        ),
        **{
            k: _num("learning", k, lr.get(k, 0.0), nonneg=True)
            for k in ("leakage", "dead_zone", "projection", "lowpass_hz")
        },
    )
    from smrlc_jax.control.feedback import CONTROLLERS, SMC_SCALINGS
    from smrlc_jax.control.sliding import REACHING
    from smrlc_jax.plants.integrate import INTEGRATORS
    from smrlc_jax.sim import DTYPES

    torque_limit = ct.get("torque_limit")
    if torque_limit is not None:
        tl = torque_limit if isinstance(torque_limit, list) else [torque_limit] * plant.n_dof
        if len(tl) != plant.n_dof:
            raise ConfigError(
                f"[controller].torque_limit has {len(tl)} entries; give {plant.n_dof} (one per joint) or one"
            )
        torque_limit = tuple(_num("controller", "torque_limit", x, positive=True) for x in tl)
    elif plant_name in MODEL_PLANTS:  # the model's effort limits, where actuators = "motors" found them
        from smrlc_jax.plants import chain, mjx

        info = chain.describe(plant).info if plant_name == "chain" else mjx.describe(plant)
        torque_limit = info.effort_limit
    delay = tm.get("delay", True)
    if not isinstance(delay, bool):
        raise ConfigError(f"[timing].delay = {delay!r} must be true or false")
    exp = Experiment(
        plant=plant,
        path=path,
        dt=dt,
        substeps=_num("timing", "substeps", tm.get("substeps", 4), positive=True, integer=True),
        integrator=_choice(
            "timing", "integrator", tm.get("integrator", "semi_implicit_euler"), INTEGRATORS
        ),
        a=a,
        periods=_num("experiment", "periods", ex.get("periods", 10), positive=True, integer=True),
        controller=_choice("experiment", "controller", ex.get("controller", "smrlc"), CONTROLLERS),
        learning=learning,
        reaching=_choice("controller", "reaching", ct.get("reaching", "sign"), REACHING),
        smc_scaling=_choice(
            "controller", "smc_scaling", ct.get("smc_scaling", "literal"), SMC_SCALINGS
        ),
        delay=delay,
        torque_limit=torque_limit,
        dtype=_choice("experiment", "dtype", ex.get("dtype", "float32"), DTYPES),
        divergence_threshold=_num(
            "experiment",
            "divergence_threshold",
            ex.get("divergence_threshold", 10.0),
            positive=True,
        ),
    )
    n = plant.n_dof
    gains_raw = raw.get("gains", {})
    missing = [g for g in GAIN_NAMES if g not in gains_raw]
    if missing:
        raise ConfigError(f"[gains] is missing {missing}; give all of {list(GAIN_NAMES)}")
    for k, v in gains_raw.items():
        vals = v if isinstance(v, list) else [v]
        for x in vals:
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise ConfigError(f"[gains].{k} = {v!r} must be numbers")
        if not all(np.isfinite(vals)) or any(x <= 0 for x in vals):
            raise ConfigError(f"[gains].{k} = {v!r}: every entry must be finite and > 0")
        if isinstance(v, list) and len(v) != n:
            raise ConfigError(
                f"[gains].{k} has {len(v)} entries; plant {plant_name!r} has {n} joints "
                f"{list(plant.joint_names)}: give {n} values or one scalar"
            )
    gains = make_gains(n, **gains_raw)
    defaults = plant.default_params()
    params = _params_from("plant", raw.get("plant", {}), defaults)
    nominal = _params_from("nominal", {**_plain(params), **raw.get("nominal", {})}, defaults)
    dist = _disturbance_from(raw.get("disturbance", {}), n)
    seed = _num("experiment", "seed", ex.get("seed", 0), nonneg=True, integer=True)
    cfg_name = ex.get("name", name)
    if not isinstance(cfg_name, str) or not cfg_name or "/" in cfg_name:
        raise ConfigError(f"[experiment].name = {cfg_name!r} must be a non-empty name without '/'")

    resolved = {
        "experiment": {
            "name": cfg_name,
            "plant": plant_name,
            **(
                {"model": str((Path(base_dir) / ex["model"]).resolve())}
                if plant_name in MODEL_PLANTS
                else {}
            ),
            **{
                k: ex[k]
                for k in ("kinematics", "allow_constraints", "actuators")
                if k in ex and plant_name in MODEL_PLANTS
            },
            "controller": exp.controller,
            "periods": exp.periods,
            "dtype": exp.dtype,
            "seed": seed,
            "divergence_threshold": exp.divergence_threshold,
        },
        "timing": {
            "dt": dt,
            "substeps": exp.substeps,
            "integrator": exp.integrator,
            "a": a,
            "delay": delay,
        },
        "trajectory": traj_resolved,
        "learning": {
            "law": learning.law,
            "N": learning.N,
            "kernel_slope": learning.kernel_slope,
            "kernel_span": learning.kernel_span,
            "shape": learning.shape,
            "n_harmonics": learning.n_harmonics,
            "leakage": learning.leakage,
            "dead_zone": learning.dead_zone,
            "projection": learning.projection,
            "lowpass_hz": learning.lowpass_hz,
        },
        "controller": {
            "reaching": exp.reaching,
            "smc_scaling": exp.smc_scaling,
            **({"torque_limit": list(torque_limit)} if torque_limit else {}),
        },
        "gains": {k: np.asarray(v).tolist() for k, v in gains._asdict().items()},
        "plant": _plain(params),
        "nominal": _plain(nominal),
    }
    if "bound" in raw:
        from smrlc_jax import bound_inputs

        resolved["bound"] = bound_inputs.parse_table(raw["bound"])
    if dist is not None:
        resolved["disturbance"] = {
            k: np.asarray(v).tolist() for k, v in dist._asdict().items() if v is not None
        }
    return Config(exp, gains, params, nominal, dist, seed, cfg_name, resolved)


def _plain(params) -> dict:
    return {k: np.asarray(v).tolist() for k, v in params._asdict().items()}


def _disturbance_from(table: dict, n: int) -> Disturbance | None:
    if not table:
        return None
    out = {}
    vectors = ("q0_offset", "torque_noise_std", "meas_noise_std", "quantization")
    for k, v in table.items():
        arr = numeric_array(f"[disturbance].{k}", v)
        if k in ("torque_noise_std", "meas_noise_std", "quantization") and np.any(arr < 0):
            raise ConfigError(f"[disturbance].{k} = {v!r} must be ≥ 0")
        per_joint = k not in ("step_times",)
        if per_joint and arr.shape[-1:] != (n,):
            raise ConfigError(f"[disturbance].{k} must have {n} entries per row (one per joint)")
        if k in vectors and arr.shape != (n,):
            raise ConfigError(f"[disturbance].{k} must have shape [{n}] (one value per joint)")
        if k == "quantization" and np.any(arr <= 0):
            raise ConfigError(
                f"[disturbance].quantization = {v!r} must be > 0 "
                "(an encoder step; leave the key out for none)"
            )
        out[k] = arr
    pairs = [("periodic_cos", "periodic_sin"), ("step_times", "step_torques")]
    for x, y in pairs:
        if (x in out) != (y in out):
            raise ConfigError(f"[disturbance]: give both {x} and {y}, or neither")
    if "periodic_cos" in out and out["periodic_cos"].shape != out["periodic_sin"].shape:
        raise ConfigError(
            "[disturbance].periodic_cos and periodic_sin must have the same shape (H, n)"
        )
    if "step_times" in out and out["step_torques"].shape != (out["step_times"].shape[0], n):
        raise ConfigError("[disturbance].step_torques must have shape (len(step_times), n)")
    return Disturbance(**out)


def read_toml(path: str | Path) -> dict:
    """Read a TOML file; a missing or malformed file is a ``ConfigError``."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {err}") from None


def load(path: str | Path | None = None, **overrides) -> Config:
    """Load a TOML experiment (default: the embedded ``rtz_circle.toml``) with optional overrides.

    overrides: section=dict pairs merged into the file's tables, e.g.
    ``load(experiment={"periods": 3})``.
    """
    p = DEFAULT_CONFIG if path is None else Path(path)
    raw = read_toml(p)
    for sec, table in overrides.items():
        if table:
            if sec not in SECTIONS:
                raise ConfigError(f"unknown config section [{sec}]; allowed: {sorted(SECTIONS)}")
            raw.setdefault(sec, {}).update(table)
    return from_dict(raw, name=p.stem, base_dir=p.resolve().parent)

"""Robustness sweeps: the sweep config, its grid, the run over grid points, and the statistics.

A sweep config is a TOML file that names an experiment config and adds its own tables:

[sweep]        name, experiment (path of an experiment TOML, relative to this file, or the name
               of an embedded one such as "rtz_circle"), samples, seed (default: the
               experiment's), chunk (samples per compiled call; default derived from memory)
[overrides]    sub-tables merged into the experiment's tables, e.g. [overrides.experiment]
               periods = 10
[montecarlo]   the disturbance and mismatch models (``disturbance.spec_from_dict``)
[grid]         axes of scale factors, their cartesian product is the grid: ``gains.<G>`` (G one
               of Lambda Gamma K Q K_L delta; multiplies that gain on every joint) and
               ``disturbance.<group>`` (group in ``GROUPS``; multiplies those amplitudes). Each
               grid point is one Monte-Carlo batch of the same samples (common random numbers).
[bound]        convention (paper | typofix | sound), L0, L1, L2 (Condition 3) and optionally
               lambda_max_M (default: λ_max(M) of the base plant along the reference): the
               theorem's ultimate bound, drawn on the histogram. Without it, no bound is drawn.

Statistics are over the samples that did not diverge; every one carries ``n`` (samples used)
and ``diverged`` (samples left out) beside it.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from smrlc_jax import config as config_mod
from smrlc_jax import disturbance, montecarlo
from smrlc_jax.config import ConfigError
from smrlc_jax.gains import GAIN_NAMES, Gains

GROUPS = {
    "all": ("mismatch", "periodic", "steps", "torque_noise", "meas_noise", "q0_offset"),
    "torque": ("periodic", "steps", "torque_noise"),
    "mismatch": ("mismatch",),
    "periodic": ("periodic",),
    "steps": ("steps",),
    "torque_noise": ("torque_noise",),
    "meas_noise": ("meas_noise",),
    "q0_offset": ("q0_offset",),
}
"""Grid ``disturbance.<group>`` axes and the ``Amplitudes`` fields each multiplies."""

PERCENTILES = (5, 50, 95)
SECTIONS = {"sweep", "overrides", "montecarlo", "grid", "bound"}
SWEEP_KEYS = {"name", "experiment", "samples", "seed", "chunk"}
BOUND_KEYS = {"convention", "L0", "L1", "L2", "lambda_max_M"}
SWEEPS_DIR = config_mod.DATA_DIR / "sweeps"


@dataclass(frozen=True)
class Axis:
    """One grid axis: ``name`` 'gains.K' or 'disturbance.torque', and its scale factors."""

    name: str
    values: tuple[float, ...]

    @property
    def kind(self) -> str:
        return self.name.split(".", 1)[0]

    @property
    def target(self) -> str:
        return self.name.split(".", 1)[1]


@dataclass(frozen=True)
class GridPoint:
    index: tuple[int, ...]
    scales: dict[str, float]


@dataclass(frozen=True)
class SweepConfig:
    name: str
    base: config_mod.Config  # the experiment, overrides applied
    spec: disturbance.MonteCarloSpec
    samples: int
    seed: int
    chunk: int | None
    axes: tuple[Axis, ...]
    bound: dict | None
    resolved: dict  # the whole sweep config as plain TOML-able values

    @property
    def grid_shape(self) -> tuple[int, ...]:
        return tuple(len(a.values) for a in self.axes)

    def points(self) -> list[GridPoint]:
        """The grid's points in row-major order (one point, no scales, without a grid)."""
        ranges = [range(len(a.values)) for a in self.axes]
        return [
            GridPoint(idx, {a.name: a.values[i] for a, i in zip(self.axes, idx, strict=True)})
            for idx in itertools.product(*ranges)
        ]

    def fingerprint(self) -> str:
        """A hash of everything that decides the results (not chunk size or devices)."""
        res = {k: v for k, v in self.resolved.items() if k != "sweep"}
        res["sweep"] = {k: v for k, v in self.resolved["sweep"].items() if k != "chunk"}
        return hashlib.sha256(json.dumps(res, sort_keys=True).encode()).hexdigest()[:16]


def point_inputs(cfg: SweepConfig, point: GridPoint) -> tuple[Gains, disturbance.Amplitudes]:
    """The gains and ``Amplitudes`` of a grid point (factors of the same axis kind multiply)."""
    gains = cfg.base.gains
    amp = dict(disturbance.Amplitudes()._asdict())
    for name, v in point.scales.items():
        kind, target = name.split(".", 1)
        if kind == "gains":
            gains = gains.scaled(**{target: v})
        else:
            for f in GROUPS[target]:
                amp[f] = amp[f] * v
    return gains, disturbance.Amplitudes(**amp)


def _resolve_experiment(ref: str, base_dir: Path) -> Path:
    p = Path(ref)
    candidates = [p if p.is_absolute() else base_dir / p]
    name = p.name if p.suffix == ".toml" else f"{p.name}.toml"
    candidates.append(config_mod.EXPERIMENTS_DIR / name)
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(
        f"[sweep].experiment = {ref!r}: no such file (looked for {[str(c) for c in candidates]}); "
        "give a path relative to the sweep config or the name of an embedded experiment"
    )


def _int(where, v, *, lo: int):
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{where} = {v!r} must be a whole number")
    if v < lo:
        raise ConfigError(f"{where} = {v!r} must be ≥ {lo}")
    return v


def from_dict(
    raw: dict,
    *,
    base_dir: Path,
    name: str = "sweep",
    samples: int | None = None,
    seed: int | None = None,
    chunk: int | None = None,
) -> SweepConfig:
    """Validate a sweep config dict; ``samples``, ``seed``, ``chunk`` override ``[sweep]``."""
    unknown = sorted(set(raw) - SECTIONS)
    if unknown:
        raise ConfigError(
            f"unknown section(s) {unknown} in the sweep config; allowed: {sorted(SECTIONS)}"
        )
    for sec in SECTIONS & set(raw):
        if not isinstance(raw[sec], dict):
            raise ConfigError(f"[{sec}] must be a table")
    sw = raw.get("sweep", {})
    bad = sorted(set(sw) - SWEEP_KEYS)
    if bad:
        raise ConfigError(f"unknown key(s) {bad} in [sweep]; allowed: {sorted(SWEEP_KEYS)}")
    exp_ref = sw.get("experiment", "rtz_circle")
    if not isinstance(exp_ref, str):
        raise ConfigError(f"[sweep].experiment = {exp_ref!r} must be a path or a name")
    exp_path = _resolve_experiment(exp_ref, base_dir)
    overrides = raw.get("overrides", {})
    for sec, table in overrides.items():
        if not isinstance(table, dict):
            raise ConfigError(f"[overrides.{sec}] must be a table")
    base = config_mod.load(exp_path, **overrides)
    exp = base.experiment

    n_samples = _int("--samples" if samples is not None else "[sweep].samples",
                     sw.get("samples", 256) if samples is None else samples, lo=1)  # fmt: skip
    seed_v = _int("--seed" if seed is not None else "[sweep].seed",
                  sw.get("seed", base.seed) if seed is None else seed, lo=0)  # fmt: skip
    chunk_v = chunk if chunk is not None else sw.get("chunk")
    if chunk_v is not None:
        where = "--chunk" if chunk is not None else "[sweep].chunk"
        chunk_v = _int(where, chunk_v, lo=1)
        if chunk is None and samples is not None:
            chunk_v = min(chunk_v, n_samples)  # the file's chunk, for fewer samples from --samples
        if chunk_v > n_samples:
            raise ConfigError(
                f"{where} = {chunk_v} is larger than the {n_samples} samples; "
                f"give a chunk of at most {n_samples} (or leave it out to derive it from memory)"
            )

    try:
        spec = disturbance.spec_from_dict(
            raw.get("montecarlo", {}), plant=exp.plant, horizon=exp.periods * exp.T
        )
    except ValueError as err:
        raise ConfigError(str(err)) from None
    axes = _axes(raw.get("grid", {}))
    bound = _bound(raw.get("bound"))
    sweep_name = sw.get("name", name)
    if not isinstance(sweep_name, str) or not sweep_name:
        raise ConfigError(f"[sweep].name = {sweep_name!r} must be a non-empty string")
    resolved = {
        "sweep": {
            "name": sweep_name,
            "experiment": str(exp_ref),
            "samples": n_samples,
            "seed": seed_v,
            "chunk": chunk_v,
        },
        "experiment_config": base.resolved,
        "montecarlo": raw.get("montecarlo", {}),
        "grid": {a.name: list(a.values) for a in axes},
        "bound": bound,
    }
    return SweepConfig(sweep_name, base, spec, n_samples, seed_v, chunk_v, axes, bound, resolved)


def _axes(grid: dict) -> tuple[Axis, ...]:
    axes = []
    for kind, sub in grid.items():
        if kind not in ("gains", "disturbance") or not isinstance(sub, dict):
            raise ConfigError(
                f"[grid].{kind}: axes are gains.<gain> (one of {list(GAIN_NAMES)}) or "
                f"disturbance.<group> (one of {list(GROUPS)}), each a list of scale factors"
            )
        allowed = GAIN_NAMES if kind == "gains" else tuple(GROUPS)
        for target, values in sub.items():
            where = f"[grid].{kind}.{target}"
            if target not in allowed:
                raise ConfigError(
                    f"{where}: unknown {'gain' if kind == 'gains' else 'group'} {target!r}; "
                    f"allowed: {list(allowed)}"
                )
            if not isinstance(values, list):
                raise ConfigError(f"{where} = {values!r} must be a list of scale factors")
            if not values:
                raise ConfigError(
                    f"{where} is empty; give at least one scale factor (1.0 = as configured)"
                )
            out = []
            for v in values:
                if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                    raise ConfigError(f"{where} = {values!r}: every entry must be a finite number")
                if kind == "gains" and v <= 0:
                    raise ConfigError(f"{where} = {values!r}: gain factors must be > 0")
                if kind == "disturbance" and v < 0:
                    raise ConfigError(f"{where} = {values!r}: amplitude factors must be ≥ 0")
                out.append(float(v))
            axes.append(Axis(f"{kind}.{target}", tuple(out)))
    return tuple(axes)


def _bound(table: dict | None) -> dict | None:
    if table is None:
        return None
    if not isinstance(table, dict):
        raise ConfigError("[bound] must be a table")
    bad = sorted(set(table) - BOUND_KEYS)
    if bad:
        raise ConfigError(f"unknown key(s) {bad} in [bound]; allowed: {sorted(BOUND_KEYS)}")
    from smrlc_jax.theorem import CONVENTIONS

    conv = table.get("convention", "sound")
    if conv not in CONVENTIONS:
        raise ConfigError(f"[bound].convention = {conv!r}; allowed: {list(CONVENTIONS)}")
    out: dict[str, Any] = {"convention": conv}
    for k in ("L0", "L1", "L2", "lambda_max_M"):
        if k not in table:
            if k == "lambda_max_M":
                continue
            raise ConfigError(f"[bound] needs {k} (Condition 3: ‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖)")
        v = table[k]
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
            raise ConfigError(f"[bound].{k} = {v!r} must be a finite number ≥ 0")
        out[k] = float(v)
    return out


def load(path: str | Path, **overrides) -> SweepConfig:
    """Read and validate a sweep TOML (``overrides``: samples, seed, chunk)."""
    p = Path(path)
    if not p.is_file() and (SWEEPS_DIR / p.name).is_file() and not p.parent.parts:
        p = SWEEPS_DIR / p.name
    raw = config_mod.read_toml(p)
    return from_dict(raw, base_dir=p.resolve().parent, name=p.stem, **overrides)


# --- running ---------------------------------------------------------------------------------


def make_runner(cfg: SweepConfig, *, devices=None, backend: str = "auto") -> montecarlo.Runner:
    """Compile the sweep's chunk program (one for every grid point: gains and amplitudes are
    traced). backend: 'auto' | 'xla' | 'fused' (``smrlc_jax.backend``)."""
    b = cfg.base
    return montecarlo.make_runner(
        b.experiment, cfg.spec, b.gains, b.plant_params, b.nominal_params,
        n_samples=cfg.samples, chunk=cfg.chunk, seed=cfg.seed, devices=devices, backend=backend,
    )  # fmt: skip


def run(
    cfg: SweepConfig,
    runner: montecarlo.Runner,
    *,
    done: Callable[[int, int], montecarlo.Batch | None] | None = None,
    on_chunk: Callable[[int, int, montecarlo.Batch], None] | None = None,
) -> list[montecarlo.Batch]:
    """Every grid point's batch, in ``cfg.points()`` order.

    done(point, chunk) returns a chunk already computed (a resumed run) or None;
    on_chunk(point, chunk, batch) is called after each chunk computed here.
    """
    b = cfg.base
    out = []
    for p, point in enumerate(cfg.points()):
        gains, amp = point_inputs(cfg, point)
        have = {}
        if done is not None:
            for c in range(n_chunks(cfg, runner)):
                got = done(p, c)
                if got is not None:
                    have[c] = got
        for c, batch in montecarlo.iter_chunks(
            runner, gains, b.plant_params, b.nominal_params,
            n_samples=cfg.samples, seed=cfg.seed, amplitudes=amp, skip=have.__contains__,
        ):  # fmt: skip
            have[c] = batch
            if on_chunk is not None:
                on_chunk(p, c, batch)
        out.append(montecarlo.concatenate([have[c] for c in sorted(have)]))
    return out


def n_chunks(cfg: SweepConfig, runner: montecarlo.Runner) -> int:
    return len(montecarlo.chunk_bounds(cfg.samples, runner.chunk))


def sampled_parameters(cfg: SweepConfig) -> dict[str, np.ndarray]:
    """The draws of every sample at amplitude 1, by name ('plant/M4', 'disturbance/q0_offset',
    ...), each (samples, ...); step times and torques are left out when held noise makes them
    long. A grid point with mismatch factor s runs 1 + s(f − 1) for a drawn factor f."""
    b = cfg.base
    key = jax.random.key(cfg.seed)
    draws = disturbance.sample_jit(
        cfg.spec, key, cfg.samples, b.plant_params, b.nominal_params, dtype=b.experiment.dtype
    )
    plant, nominal, dist = jax.device_get(draws)
    out = {}
    for group, params in (("plant", plant), ("nominal", nominal)):
        if isinstance(params, disturbance.StribeckParams):
            if group == "plant":  # the nominal model has no Stribeck term
                out["plant/stribeck_ratio"] = params.ratio
                out["plant/stribeck_speed"] = params.speed
            params = params.base
        touched = {p.name for p in getattr(cfg.spec, group)}
        if group == "plant" and cfg.spec.payload_field:
            touched.add(cfg.spec.payload_field)
        for k in sorted(touched):
            out[f"{group}/{k}"] = getattr(params, k)
    for k, v in dist._asdict().items():
        if v is None or (k.startswith("step_") and cfg.spec.held_levels):
            continue
        out[f"disturbance/{k}"] = v
    return {k: np.asarray(v) for k, v in out.items()}


# --- statistics ------------------------------------------------------------------------------


def statistics(values, diverged) -> dict:
    """Per-period statistics over the samples that did not diverge.

    values: (N, P) (or (N, P, ...), statistics per trailing entry); diverged: (N,) bool.
    Returns {n, diverged, mean, p5, p50, p95, max}, arrays as lists (None when n = 0).
    """
    v = np.asarray(values, dtype=np.float64)
    keep = ~np.asarray(diverged, dtype=bool)
    x = v[keep]
    out: dict[str, Any] = {"n": int(keep.sum()), "diverged": int((~keep).sum())}
    if x.shape[0] == 0:
        return out | {k: None for k in ("mean", *(f"p{q}" for q in PERCENTILES), "max")}
    out["mean"] = x.mean(axis=0).tolist()
    for q, row in zip(PERCENTILES, np.percentile(x, PERCENTILES, axis=0), strict=True):
        out[f"p{q}"] = row.tolist()
    out["max"] = x.max(axis=0).tolist()
    return out


def joint_error_norm(batch: montecarlo.Batch) -> np.ndarray:
    """‖(max_t |e_1|, …, max_t |e_n|)‖₂ per period, (N, P), joint units mixed (rad, m). It is ≥
    max_t ‖e(t)‖, so a sample under the theorem's bound by this measure is under it for sure."""
    return np.linalg.norm(np.asarray(batch.metrics.max_abs_error, dtype=np.float64), axis=-1)


def lambda_max_M(cfg: SweepConfig) -> float:
    """``[bound].lambda_max_M``, or λ_max(M(q)) of the base true plant along the reference (the
    function ``smrlc bound`` fits it with: ``condition3.lambda_max_M_trajectory``)."""
    lam = (cfg.bound or {}).get("lambda_max_M")
    if lam is not None:
        return lam
    from smrlc_jax import condition3
    from smrlc_jax import trajectory as traj

    exp = cfg.base.experiment
    ref = traj.reference(exp.path, exp.plant, exp.dt)
    return condition3.lambda_max_M_trajectory(exp.plant, cfg.base.plant_params, ref)


def theorem_bound(cfg: SweepConfig, gains: Gains, lam: float | None = None) -> dict | None:
    """The ``[bound]`` table's ultimate bound for ``gains`` (``bound_inputs.evaluate``: the
    same number as ``smrlc bound`` for these constants, with Σ q_i δ_i in ε under the boundary
    layer, and the inputs' sources and units), or None without a ``[bound]`` table. lam:
    λ_max(M) where the table gives none (default ``lambda_max_M``)."""
    if cfg.bound is None:
        return None
    from smrlc_jax import bound_inputs as bi

    consts = {k: bi.Constant(cfg.bound[k], "given", "sweep [bound]") for k in ("L0", "L1", "L2")}
    if "lambda_max_M" in cfg.bound:
        consts["lambda_max_M"] = bi.Constant(cfg.bound["lambda_max_M"], "given", "sweep [bound]")
    else:
        lam = lambda_max_M(cfg) if lam is None else lam
        consts["lambda_max_M"] = bi.Constant(lam, "fitted", "over the trajectory, base plant")
    exp = cfg.base.experiment
    rep = bi.evaluate(
        gains,
        consts,
        reaching=exp.reaching,
        joint_units=exp.plant.joint_units,
        convention=cfg.bound["convention"],
    )
    rep.update({k: c.value for k, c in consts.items()})
    rep["measure"] = "joint_error_norm (‖max_t|e_i|‖₂ over joints, rad and m mixed)"
    from smrlc_jax.sampled import sampled_loop

    base = cfg.base
    rep["sampled_loop"] = {
        **sampled_loop(exp, gains, base.plant_params, base.nominal_params).report(),
        "plant": "the base experiment's (the grid's plant scales are not applied)",
    }
    return rep


def summarize(cfg: SweepConfig, batches: list[montecarlo.Batch]) -> dict:
    """The ``summary.json`` body, without ``provenance`` (the caller adds it)."""
    exp = cfg.base.experiment
    plant = exp.plant
    has_fk = plant.forward_kinematics is not None
    lam = lambda_max_M(cfg) if cfg.bound is not None else None
    points = []
    for point, batch in zip(cfg.points(), batches, strict=True):
        gains, _ = point_inputs(cfg, point)
        div = batch.diverged
        m = batch.metrics
        rec: dict[str, Any] = {
            "index": list(point.index),
            "scales": point.scales,
            "samples": int(div.size),
            "diverged": int(div.sum()),
        }
        if has_fk:
            rec["ee_max_error_mm"] = statistics(1e3 * np.asarray(m.ee_max_error, np.float64), div)
        rec["max_abs_error"] = {
            j: statistics(np.asarray(m.max_abs_error)[:, :, i], div)
            for i, j in enumerate(plant.joint_names)
        }
        norm = joint_error_norm(batch)
        rec["joint_error_norm"] = statistics(norm, div)
        bnd = theorem_bound(cfg, gains, lam)
        if bnd is not None and bnd["ultimate_bound"] is not None:
            last = norm[~div, -1]
            bnd["last_period_below"] = int(np.sum(last <= bnd["ultimate_bound"]))
            bnd["last_period_n"] = int(last.size)
        rec["bound"] = bnd
        points.append(rec)
    return {
        "name": cfg.name,
        "seed": cfg.seed,
        "samples": cfg.samples,
        "diverged": int(sum(p["diverged"] for p in points)),
        "grid_points": len(points),
        "periods": exp.periods,
        "period_s": exp.T,
        "controller": exp.controller,
        "dtype": exp.dtype,
        "joint_names": list(plant.joint_names),
        "joint_units": list(plant.joint_units),
        "statistics": "over the samples that did not diverge (n used, diverged left out)",
        "grid": {
            "axes": [{"name": a.name, "values": list(a.values)} for a in cfg.axes],
            "shape": list(cfg.grid_shape),
        },
        "points": points,
        "config": cfg.resolved,
    }


def reference_point(cfg: SweepConfig) -> int:
    """The grid point nearest to every scale factor being 1 (the configured experiment)."""
    dist = [sum(abs(v - 1.0) for v in p.scales.values()) for p in cfg.points()]
    return int(np.argmin(dist))

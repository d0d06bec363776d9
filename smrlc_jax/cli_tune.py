"""``smrlc tune``: tune gains by gradient descent from a tuning config (``tuning/configs/``).

    smrlc tune --config tuning/configs/rtz_circle_sim.toml [--steps N] [--out DIR] [--force]
               [--no-baseline] [--quiet] [--resume]

The tuning config's ``[tune]`` table and its sub-tables are described in ``tuning/README.md``;
every key is validated here (``load_setup``) and a bad one exits with status 2 and a message
naming it. Writes into ``--out`` (default ``results/tune/<name>``), never over existing files
without ``--force``:

- ``history.json``: a list with one entry per optimiser step (``loss``, ``grad_norm``,
  ``gains``, ``delta_train``, the loss's terms, ``accepted``, ``learning_rate``, ``wall_s``);
- ``tuned.toml``: the complete experiment config with the tuned gains (``smrlc simulate
  --config`` and ``smrlc bound --config`` accept it as it is);
- ``summary.json``: before / after (initial, tuned, each baseline) on the training and the
  held-out batch with the user's law, the bound before and after, wall times, the gradient cost
  as a multiple of a forward pass, the baselines' comparison (``baselines``: compute, best
  training and held-out loss per method), provenance;
- ``<method>_search.json``: each baseline's candidates (``[tune.baseline].methods``:
  ``smrlc_jax.baselines``);
- ``loss.png``, ``gains.png``, ``per_period.png`` and the loss against compute of every method:
  ``random_search.png`` (the random search alone, the default) or ``baselines.png``.

While it runs, ``partial/tune_state.npz`` keeps the optimiser's state, the history and the
accepted gains after every step (atomically); after Ctrl-C (which stops after the current step)
``--resume`` continues from it with the same history as an uninterrupted run (same tuning
config, experiment, steps and sample devices; another is refused with the reason).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from smrlc_jax.validate import ConfigError, check_keys, choice, number

OUT_ROOT = "results/tune"
PARTIAL = "partial"
CHECKPOINT = "tune_state.npz"
"""After every optimiser step: ``<out>/partial/tune_state.npz`` (``tune.pack_state`` plus this
run's fingerprint), written atomically; ``--resume`` continues from it, a finished run removes it."""
OUTPUTS = (
    "history.json",
    "tuned.toml",
    "summary.json",
    "random_search.json",
    "cmaes_search.json",
    "bo_search.json",
    "loss.png",
    "gains.png",
    "per_period.png",
    "random_search.png",
    "baselines.png",
)

TABLES = {
    "tune": {
        "experiment", "name", "loss", "steps", "train_periods", "gradient", "gains", "simulated",
        "bound", "mix", "batch", "surrogate", "optimizer", "baseline", "sampled_stability",
        "sampled_margin",
    },
    "tune.gains": {"free", "transform", "box"},
    "tune.simulated": {
        "error", "last_periods", "reduce", "alpha", "joint_weights", "unit", "torque_rms",
        "chattering", "saturation", "torque_ref", "torque_limit",
    },
    "tune.bound": {
        "source", "L0", "L1", "L2", "lambda_max_M", "sigma_s", "unit", "infeasible_value",
        "infeasible_slope",
    },
    "tune.mix": {"simulated", "bound"},
    "tune.batch": {"train", "heldout", "seed", "montecarlo"},
    "tune.surrogate": {"kind", "delta_start", "delta_end", "schedule", "anneal"},
    "tune.optimizer": {
        "name", "learning_rate", "options", "schedule", "final_fraction", "warmup_steps",
        "clip_norm", "patience", "min_delta", "backoff", "max_backoffs",
    },
    "tune.baseline": {"random_search", "methods", "budget", "radius", "seed"},
}  # fmt: skip
"""Allowed keys per table (sub-tables are listed in their parent)."""

SUBTABLES = ("gains", "simulated", "bound", "mix", "batch", "surrogate", "optimizer", "baseline")
BOUND_SOURCES = ("given", "fit")
LABELS = {
    "before": "before",
    "after": "tuned",
    "random_search": "random search",
    "cmaes": "CMA-ES",
    "bo": "BO (TPE)",
}
SEARCH_TAGS = {"random": "random_search", "cmaes": "cmaes", "bo": "bo"}
"""The key of each baseline's evaluations in ``summary.json`` (``evaluations.<batch>``)."""
BUDGETS = ("compute", "evaluations")


def add_arguments(p) -> None:
    from smrlc_jax.cli import add_backend_argument

    p.add_argument("--config", required=True, help="tuning TOML (e.g. tuning/configs/*.toml)")
    add_backend_argument(p)
    p.add_argument("--steps", type=int, help="optimiser budget: steps (overrides [tune].steps)")
    p.add_argument("--out", help=f"output folder (default {OUT_ROOT}/<name>)")
    p.add_argument("--force", action="store_true", help="replace results already in the folder")
    p.add_argument(
        "--resume",
        action="store_true",
        help=f"continue an interrupted tune in --out from its last step (kept in {PARTIAL}/)",
    )
    p.add_argument(
        "--no-baseline",
        action="store_true",
        help="skip the baselines ([tune.baseline].methods; faster)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--cpu-devices",
        type=int,
        help="split the CPU into this many devices and the samples over them, one program and "
        "host thread each (default: one per core, as many devices as get 8 samples each; on "
        "GPUs the samples go over the GPUs); each loss and gradient equals one device's to float "
        "rounding",
    )


# --- the tuning config -----------------------------------------------------------------------


@dataclasses.dataclass
class Setup:
    """A validated tuning config (host-side values; ``build`` turns it into a ``Problem``)."""

    path: Path
    name: str
    cfg: object  # config.Config of the experiment
    experiment_path: Path
    free: tuple
    transform: str
    boxes: dict
    loss: object  # tune.Loss
    bound_source: str
    bound_fit: dict | None
    bound_constants: dict  # name -> bound_inputs.Constant: value, source, detail
    surrogate: object  # tune.Surrogate
    optimizer: object  # tune.OptimizerSpec
    steps: int
    train_periods: int | None
    gradient: str  # tune.GRADIENT_MODES
    spec: object  # MonteCarloSpec | None
    n_train: int
    n_heldout: int
    seed: int
    baseline: bool
    methods: tuple  # baselines.METHODS to run (empty: none); baseline = bool(methods)
    budget: str
    radius: float
    baseline_seed: int
    raw: dict


def _baseline_methods(bl: dict, run_random: bool) -> tuple:
    """[tune.baseline].methods (default: ["random"], or none with random_search = false)."""
    from smrlc_jax import baselines

    if "methods" not in bl:
        return ("random",) if run_random else ()
    methods = baselines.check_methods(bl["methods"])
    if "random" in methods and not run_random:
        raise ConfigError(
            f"[tune.baseline].methods = {list(methods)!r} lists 'random' but random_search = "
            "false; drop one of the two"
        )
    return methods


def _sub(table: dict, key: str, where: str) -> dict:
    sub = table.get(key, {})
    if not isinstance(sub, dict):
        raise ConfigError(f"[{where}.{key}] must be a table")
    return sub


def _keys(table: dict, where: str) -> None:
    check_keys(where, table, TABLES[where])


_num = number
_choice = choice


def _per_joint(where, value, n, *, positive=True):
    vals = value if isinstance(value, list) else [value]
    out = [_num(where, v, positive=positive) for v in vals]
    if isinstance(value, list) and len(out) != n:
        raise ConfigError(f"{where} has {len(out)} entries; give {n} (one per joint) or a scalar")
    return tuple(out * n if len(out) == 1 else out)


def _opt(table, key, where, default, **kw):
    return _num(f"[{where}].{key}", table[key], **kw) if key in table else default


def read_setup(path, steps: int | None = None) -> Setup:
    """Read and validate a tuning TOML; ``steps`` overrides ``[tune].steps``."""
    from smrlc_jax import config

    path = Path(path)
    raw = config.read_toml(path)
    return setup_from_dict(raw, base_dir=path.parent, name=path.stem, steps=steps, path=path)


def setup_from_dict(raw: dict, *, base_dir, name: str, steps=None, path=None) -> Setup:
    """Validate a tuning config dict (as read from TOML); every error is a ``ConfigError``."""
    from smrlc_jax import config, tune
    from smrlc_jax.disturbance import spec_from_dict

    extra = sorted(set(raw) - {"tune"})
    if extra:
        raise ConfigError(f"unknown table(s) {extra}; a tuning config has one table [tune]")
    t = raw.get("tune")
    if not isinstance(t, dict):
        raise ConfigError("a tuning config needs a [tune] table (see tuning/README.md)")
    _keys(t, "tune")
    subs = {k: _sub(t, k, "tune") for k in SUBTABLES}
    for k, table in subs.items():
        _keys(table, f"tune.{k}")

    if "experiment" not in t or not isinstance(t["experiment"], str):
        raise ConfigError(
            "[tune].experiment: give the path of an experiment TOML, relative to this file"
        )
    exp_path = (Path(base_dir) / t["experiment"]).resolve()
    if not exp_path.is_file():
        raise ConfigError(f"[tune].experiment = {t['experiment']!r}: no file {str(exp_path)!r}")
    try:
        cfg = config.load(exp_path)
    except ConfigError as err:
        raise ConfigError(f"[tune].experiment ({exp_path.name}): {err}") from None
    exp = cfg.experiment
    n = exp.plant.n_dof
    run_name = t.get("name", name)
    if not isinstance(run_name, str) or not run_name or "/" in run_name:
        raise ConfigError(f"[tune].name = {run_name!r} must be a non-empty name without '/'")
    kind = _choice("[tune].loss", t.get("loss", "simulated"), tune.LOSS_KINDS)
    gradient = _choice("[tune].gradient", t.get("gradient", "auto"), tune.GRADIENT_MODES)
    n_steps = steps if steps is not None else t.get("steps", 50)
    if isinstance(n_steps, bool) or not isinstance(n_steps, int):
        raise ConfigError(f"[tune].steps = {n_steps!r} must be a whole number ≥ 1")
    if n_steps < 1:
        src = "--steps" if steps is not None else "[tune].steps"
        raise ConfigError(f"{src} = {n_steps}: zero budget; give at least 1 optimiser step")
    train_periods = None
    if "train_periods" in t:
        train_periods = _num(
            "[tune].train_periods", t["train_periods"], positive=True, integer=True
        )
        if train_periods > exp.periods:
            raise ConfigError(
                f"[tune].train_periods = {train_periods} exceeds the experiment's "
                f"{exp.periods} periods"
            )

    g = subs["gains"]
    free = g.get("free", ["Lambda", "Gamma", "K", "Q", "K_L"])
    if not isinstance(free, list) or not all(isinstance(x, str) for x in free):
        raise ConfigError(f"[tune.gains].free = {free!r} must be a list of gain names")
    transform = _choice("[tune.gains].transform", g.get("transform", "log"), tune.TRANSFORMS)
    boxes = _sub(g, "box", "tune.gains")
    try:
        tune.make_parametrization(cfg.gains, free, transform=transform, boxes=boxes)
    except ValueError as err:
        raise ConfigError(f"[tune.gains]: {err}") from None

    s = subs["simulated"]
    sim = tune.SimLoss(
        error=_choice("[tune.simulated].error", s.get("error", "rms"), tune.ERRORS),
        last_periods=_opt(s, "last_periods", "tune.simulated", 1, positive=True, integer=True),
        reduce=_choice("[tune.simulated].reduce", s.get("reduce", "mean"), tune.REDUCTIONS),
        alpha=_opt(s, "alpha", "tune.simulated", 0.2, positive=True),
        joint_weights=_per_joint("[tune.simulated].joint_weights", s["joint_weights"], n)
        if "joint_weights" in s
        else None,
        unit=_opt(s, "unit", "tune.simulated", 1e-3, positive=True),
        torque_rms=_opt(s, "torque_rms", "tune.simulated", 0.0, nonneg=True),
        chattering=_opt(s, "chattering", "tune.simulated", 0.0, nonneg=True),
        saturation=_opt(s, "saturation", "tune.simulated", 0.0, nonneg=True),
        torque_ref=_per_joint("[tune.simulated].torque_ref", s["torque_ref"], n)
        if "torque_ref" in s
        else None,
        torque_limit=_per_joint("[tune.simulated].torque_limit", s["torque_limit"], n)
        if "torque_limit" in s
        else None,
    )
    try:
        sim = sim.validate(n, train_periods or exp.periods)
    except ValueError as err:
        raise ConfigError(f"[tune.simulated]: {err}") from None
    if exp.dtype == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)

    b = subs["bound"]
    source = _choice("[tune.bound].source", b.get("source", "given"), BOUND_SOURCES)
    fitted = None
    if source == "fit":
        given = sorted(set(b) & {"L0", "L1", "L2", "lambda_max_M"})
        if given:
            raise ConfigError(
                f"[tune.bound]: source = 'fit' fits L0, L1, L2, lambda_max_M; remove {given}"
            )
        from smrlc_jax import condition3

        fitted = condition3.fit_config(cfg).as_dict()
    from smrlc_jax import bound_inputs

    constants = {}  # what the bound reports say about each constant (bound_inputs.Constant)
    for k, default in bound_inputs.ILLUSTRATIVE.items():
        if fitted:
            constants[k] = bound_inputs.Constant(fitted[k], "fitted", "at the initial gains")
        elif k in b:
            constants[k] = bound_inputs.Constant(
                _opt(b, k, "tune.bound", default), "given", "[tune.bound]"
            )
        else:
            constants[k] = bound_inputs.Constant(default, "illustrative", "[tune.bound] gives none")
    pick = lambda k: constants[k].value
    bound = tune.BoundLoss(
        L0=pick("L0"),
        L1=pick("L1"),
        L2=pick("L2"),
        lambda_max_M=pick("lambda_max_M"),
        sigma_s=_opt(b, "sigma_s", "tune.bound", None, positive=True),
        unit=_opt(b, "unit", "tune.bound", 1e-3, positive=True),
        infeasible_value=_opt(b, "infeasible_value", "tune.bound", 1e3, nonneg=True),
        infeasible_slope=_opt(b, "infeasible_slope", "tune.bound", 1e3, nonneg=True),
    )
    try:
        bound = bound.validate()
    except ValueError as err:
        raise ConfigError(f"[tune.bound]: {err}") from None

    m = subs["mix"]
    loss = tune.Loss(
        kind=kind,
        simulated=sim,
        bound=bound,
        weight_simulated=_opt(m, "simulated", "tune.mix", 1.0, nonneg=True),
        weight_bound=_opt(m, "bound", "tune.mix", 1.0, nonneg=True),
        sampled_stability=_opt(t, "sampled_stability", "tune", 0.0, nonneg=True),
        sampled_margin=_opt(t, "sampled_margin", "tune", 0.1, nonneg=True),
    )
    if not loss.sampled_margin < 1:
        raise ConfigError(
            f"[tune].sampled_margin = {loss.sampled_margin} must be below 1 (the loop must keep "
            "a spectral radius ≤ 1 − margin)"
        )
    if kind == "mix" and loss.weight_simulated == loss.weight_bound == 0:
        raise ConfigError("[tune.mix]: both weights are 0; the loss would be constant")

    bt = subs["batch"]
    mc = _sub(bt, "montecarlo", "tune.batch")
    spec = None
    if mc:
        if cfg.disturbance is not None:
            raise ConfigError(
                "[tune.batch.montecarlo] with an experiment that has a [disturbance] table: "
                "the sampled disturbances replace it; put it into the Monte-Carlo table"
            )
        try:
            spec = spec_from_dict(mc, plant=exp.plant, horizon=exp.periods * exp.T)
        except ValueError as err:
            raise ConfigError(f"[tune.batch.montecarlo]: {err}") from None
    n_train = _opt(bt, "train", "tune.batch", 8 if spec else 1, positive=True, integer=True)
    n_held = _opt(bt, "heldout", "tune.batch", 32 if spec else 0, nonneg=True, integer=True)
    if spec is None and (n_train != 1 or n_held != 0):
        raise ConfigError(
            "[tune.batch]: without [tune.batch.montecarlo] the batch is the experiment's one "
            "plant: train = 1, heldout = 0"
        )
    seed = _opt(bt, "seed", "tune.batch", cfg.seed, nonneg=True, integer=True)

    su = subs["surrogate"]
    sur = tune.Surrogate(
        kind=_choice("[tune.surrogate].kind", su.get("kind", "boundary"), tune.SURROGATES),
        delta_start=_opt(su, "delta_start", "tune.surrogate", 0.1, positive=True),
        delta_end=_opt(su, "delta_end", "tune.surrogate", 1e-4, positive=True),
        schedule=_choice(
            "[tune.surrogate].schedule", su.get("schedule", "geometric"), tune.DELTA_SCHEDULES
        ),
        anneal=_opt(su, "anneal", "tune.surrogate", 0.5, nonneg=True),
    )
    try:
        sur.validate(exp.reaching)
    except ValueError as err:
        raise ConfigError(f"[tune.surrogate]: {err}") from None
    if "delta" in free and sur.active(exp.reaching):
        raise ConfigError(
            "[tune.gains].free names delta, but the experiment's law is reaching = 'sign' (δ "
            "plays no part; the surrogate's δ follows its schedule): free delta only with "
            "reaching = 'boundary'"
        )

    o = subs["optimizer"]
    options = _sub(o, "options", "tune.optimizer")
    clip = o.get("clip_norm", 1.0)
    patience = o.get("patience", 20)
    opt_name = o.get("name", "adam")
    if not isinstance(opt_name, str):
        raise ConfigError(f"[tune.optimizer].name = {opt_name!r} must be an optax optimiser name")
    opt = tune.OptimizerSpec(
        name=opt_name,
        learning_rate=_opt(o, "learning_rate", "tune.optimizer", 0.05, positive=True),
        options=tuple(sorted(options.items())),
        schedule=_choice(
            "[tune.optimizer].schedule", o.get("schedule", "constant"), tune.SCHEDULES
        ),
        final_fraction=_opt(o, "final_fraction", "tune.optimizer", 0.1, nonneg=True),
        warmup_steps=_opt(o, "warmup_steps", "tune.optimizer", 0, nonneg=True, integer=True),
        clip_norm=None
        if clip in (0, False)
        else _num("[tune.optimizer].clip_norm", clip, positive=True),
        patience=None
        if patience in (0, False)
        else _num("[tune.optimizer].patience", patience, positive=True, integer=True),
        min_delta=_opt(o, "min_delta", "tune.optimizer", 1e-3, nonneg=True),
        backoff=_opt(o, "backoff", "tune.optimizer", 0.5, positive=True),
        max_backoffs=_opt(o, "max_backoffs", "tune.optimizer", 8, nonneg=True, integer=True),
    )
    try:
        opt = opt.validate()
    except ValueError as err:
        raise ConfigError(f"[tune.optimizer]: {err}") from None

    bl = subs["baseline"]
    run_bl = bl.get("random_search", True)
    if not isinstance(run_bl, bool):
        raise ConfigError(f"[tune.baseline].random_search = {run_bl!r} must be true or false")
    methods = _baseline_methods(bl, run_bl)
    return Setup(
        path=Path(path) if path else Path(name),
        name=run_name,
        cfg=cfg,
        experiment_path=exp_path,
        free=tuple(free),
        transform=transform,
        boxes=boxes,
        loss=loss,
        bound_source=source,
        bound_fit=fitted,
        bound_constants=constants,
        surrogate=sur,
        optimizer=opt,
        steps=n_steps,
        train_periods=train_periods,
        gradient=gradient,
        spec=spec,
        n_train=n_train,
        n_heldout=n_held,
        seed=seed,
        baseline=bool(methods),
        methods=methods,
        budget=_choice("[tune.baseline].budget", bl.get("budget", "compute"), BUDGETS),
        radius=_opt(bl, "radius", "tune.baseline", 0.5, positive=True),
        baseline_seed=_opt(bl, "seed", "tune.baseline", seed + 1, nonneg=True, integer=True),
        raw=raw,
    )


def _backend_record(problem) -> dict:
    """Which backend the forward evaluations of the training batch ran on, and why, and where
    the gradient ran ('fused': reverse mode through the kernel; 'xla')."""
    from smrlc_jax.backend import choose

    c = choose(problem.batch_experiment, problem.batch.disturbance, problem.batch.size,
               backend=problem.backend)  # fmt: skip
    gradient = "fused" if problem.gradient_mode == "fused" else "xla"
    return {
        "backend": c.backend,
        "requested": c.requested,
        "reason": c.reason,
        "gradient": gradient,
    }


def build(setup: Setup, devices=None, backend: str = "auto"):
    """(Problem, held-out SampleBatch or None) for a ``Setup``. The held-out samples are the
    indices after the training ones in the same seeded stream: never used in training.
    devices: the local devices the samples are split over (``tune.Problem.devices``); backend:
    of the forward evaluations (``tune.Problem.backend``)."""
    from smrlc_jax import tune

    cfg = setup.cfg
    exp = cfg.experiment
    param = tune.make_parametrization(
        cfg.gains, setup.free, transform=setup.transform, boxes=setup.boxes
    )
    bexp, batch = tune.make_batch(
        exp,
        cfg.plant_params,
        cfg.nominal_params,
        setup.spec,
        n_samples=setup.n_train,
        seed=setup.seed,
        disturbance=cfg.disturbance,
    )
    held = None
    if setup.spec is not None and setup.n_heldout > 0:
        _, held = tune.make_batch(
            exp,
            cfg.plant_params,
            cfg.nominal_params,
            setup.spec,
            n_samples=setup.n_heldout,
            seed=setup.seed,
            start=setup.n_train,
            disturbance=cfg.disturbance,  # None whenever spec is set (refused in setup); kept equal to training's
        )
    problem = tune.Problem(
        experiment=exp,
        gains=cfg.gains,
        param=param,
        loss=setup.loss,
        surrogate=setup.surrogate,
        batch=batch,
        batch_experiment=bexp,
        train_periods=setup.train_periods,
        gradient=setup.gradient,
        devices=devices,
        backend=backend,
    )
    return problem, held


def tuned_config(cfg, gains, name: str | None = None) -> dict:
    """The experiment's resolved config with the gains replaced (plain TOML-able values), and
    [experiment].name set to ``name`` when given (so that results of the tuned gains do not
    land on those of the original experiment)."""
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in cfg.resolved.items()}
    raw["gains"] = {k: np.asarray(v, np.float64).tolist() for k, v in gains._asdict().items()}
    if name is not None:
        raw["experiment"]["name"] = name
    return raw


def _tuned_toml(setup: Setup, gains) -> str:
    import tomli_w

    from smrlc_jax import bound_inputs

    head = (
        f"# Tuned by `smrlc tune --config {setup.path}` from {setup.experiment_path.name}:\n"
        "# the complete experiment config with the tuned [gains] (and [experiment].name\n"
        "# <tuning name>_tuned); `smrlc simulate --config` and `smrlc bound --config` read it as\n"
        "# it is. [bound] holds the Condition-3 constants and λ_max(M) that tune's bound used,\n"
        "# with their sources (given, illustrative or fitted), so that `smrlc bound --config`\n"
        "# prints tune's number; `smrlc bound --refit` fits them instead.\n"
    )
    raw = tuned_config(setup.cfg, gains, f"{setup.name}_tuned")
    raw["bound"] = bound_inputs.as_table(setup.bound_constants, setup.loss.bound.sigma_s)
    return head + tomli_w.dumps(raw)


# --- reporting -------------------------------------------------------------------------------


def _bound_report(setup: Setup, gains) -> dict:
    """The sound bound for ``gains`` with the constants of the loss, by the function that
    ``smrlc bound`` uses (``bound_inputs.evaluate``, float64): ``smrlc bound --config tuned.toml``
    reads the same constants from tuned.toml's [bound] table and prints the same number."""
    from smrlc_jax import bound_inputs
    from smrlc_jax.sampled import sampled_loop

    exp = setup.cfg.experiment
    rep = bound_inputs.evaluate(
        gains,
        setup.bound_constants,
        reaching=exp.reaching,
        joint_units=exp.plant.joint_units,
        sigma_s=setup.loss.bound.sigma_s,
    )
    cfg = setup.cfg
    rep["sampled_loop"] = sampled_loop(exp, gains, cfg.plant_params, cfg.nominal_params).report()
    return rep


def _per_period(ev) -> dict:
    """Batch means per period and joint of the RMS and max |e| (SI), and the ee max error."""
    m = ev.metrics
    out = {
        "rms_error": np.mean(m.rms_error, axis=0),
        "max_abs_error": np.mean(m.max_abs_error, axis=0),
        "worst_rms_error": np.max(m.rms_error, axis=0),
        "max_abs_torque": np.mean(m.max_abs_torque, axis=0),
    }
    if np.all(np.isfinite(m.ee_max_error)):
        out["ee_max_error"] = np.mean(m.ee_max_error, axis=0)
    return out


def _evaluation(ev) -> dict:
    return {
        "loss": ev.loss,
        "terms": ev.aux,
        "diverged": int(np.sum(ev.diverged)),
        "samples": int(ev.diverged.shape[0]),
        "per_period_mean": _per_period(ev),
    }


class _Progress:
    """The shared progress bar (``smrlc_jax.progress``), fed one history entry per step."""

    def __init__(self, total: int, desc: str, quiet: bool, initial: int = 0):
        from smrlc_jax.progress import Progress

        self.bar = Progress(total, desc, "step", quiet=quiet, initial=initial)

    def __call__(self, entry: dict) -> None:
        loss = entry.get("loss")
        post = {"loss": "non-finite (backing off)" if loss is None else f"{loss:.4g}"}
        if "delta_train" in entry:
            post["δ"] = f"{entry['delta_train']:.3g}"
        if "best" in entry and entry["best"] is not None:
            post["best"] = f"{entry['best']:.4g}"
        self.bar.update(1, post)

    def close(self):
        self.bar.close()


def _cost_multiple(problem, theta, delta, repeats: int = 3) -> tuple[float, float, float]:
    """(gradient time, forward time, ratio): medians of ``repeats`` value-and-gradient and
    forward-only evaluations of the training loss at θ, interleaved so that both see the same
    load on a shared machine (each compiled first)."""
    import jax

    from smrlc_jax import tune

    fwd = lambda: jax.block_until_ready(tune.objective_value(problem, theta, delta)[0])
    grad = lambda: jax.block_until_ready(tune.value_and_grad(problem, delta)(theta))
    fwd(), grad()
    tf, tg = [], []
    for _ in range(repeats):
        for fn, times in ((fwd, tf), (grad, tg)):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
    f, g = float(np.median(tf)), float(np.median(tg))
    return g, f, g / f if f > 0 else math.nan


def _loss_unit(setup: Setup) -> str:
    """What one unit of the loss is: the error ÷ [tune.<kind>].unit (1e-3: mm or mrad)."""
    if setup.loss.kind == "mix":
        return "weighted sum of the simulated and bound losses"
    u = setup.loss.simulated.unit if setup.loss.kind == "simulated" else setup.loss.bound.unit
    return "mm or mrad" if u == 1e-3 else f"error ÷ {u:g} m or rad"


def _plots(out: Path, setup: Setup, problem, res, evs: dict, searches, multiple=None) -> list[Path]:
    from smrlc_jax import plots

    files = []
    hist = [h for h in res.history if h["accepted"]]
    steps = np.array([h["step"] for h in hist], dtype=float)
    sur_on = problem.uses_surrogate
    law = "surrogate law s/(|s|+δ_t)" if sur_on else f"user's law ({problem.experiment.reaching})"
    theta = "log-gains" if setup.transform == "log" else f"{setup.transform}-transformed gains"
    if steps.size:
        panels = [
            (f"training loss ({law})", f"L ({_loss_unit(setup)})",
             {"L": np.array([h["loss"] for h in hist])}),
            (f"gradient norm over θ ({theta})", "‖∇_θ L‖",
             {"‖∇_θ L‖": np.array([h["grad_norm"] for h in hist])}),
        ]  # fmt: skip
        files.append(
            plots.optimiser_trace(
                steps, panels, out / "loss.png", title=f"{setup.name}: loss and gradient norm"
            )
        )
        names = problem.experiment.plant.joint_names
        gp = []
        for k in setup.free:
            g0 = np.asarray(getattr(setup.cfg.gains, k), float)
            vals = np.array([h["gains"][k] for h in hist]) / g0
            gp.append((k, f"{k} / initial {k}", {j: vals[:, i] for i, j in enumerate(names)}))
        files.append(
            plots.optimiser_trace(
                steps, gp, out / "gains.png", title=f"{setup.name}: free gains over the iterations"
            )
        )
    if searches:
        files.append(_search_plot(out, setup, res, searches, multiple, law, sur_on))
    key = "heldout" if "heldout" in evs else "train"
    units = problem.experiment.plant.joint_units
    scale = 1e3
    panels = []
    for i, (jn, u) in enumerate(zip(problem.experiment.plant.joint_names, units, strict=True)):
        series = {
            label: scale * evs[key][tag]["per_period_mean"]["rms_error"][:, i]
            for tag, label in LABELS.items()
            if tag in evs[key]
        }  # fmt: skip
        panels.append((f"{jn} ({'mrad' if u == 'rad' else 'mm'})", series))
    files.append(
        plots.per_period(
            panels, out / "per_period.png", ylabel="RMS error, batch mean",
            title=f"{setup.name}: per-period RMS error on the {key} batch, user's law",
        )
    )  # fmt: skip
    return files


def _search_plot(out: Path, setup: Setup, res, searches, multiple, law: str, sur_on: bool) -> Path:
    """The baselines (``searches``: method -> tune.SearchResult) and the gradient run on one cost
    axis, in forward passes of the training loss (a gradient step costs ``multiple`` of them,
    as measured): ``random_search.png`` when the random search is the only baseline (the
    default), else ``baselines.png``."""
    from smrlc_jax import plots

    k = multiple if multiple and math.isfinite(multiple) else 1.0
    hist = res.history
    x_grad = k * np.array([h["step"] + 1 for h in hist], dtype=float)
    acc = np.array([h["accepted"] for h in hist], bool)
    loss = np.array([h["loss"] if h["accepted"] else np.nan for h in hist], dtype=float)
    user = [(x, h["user_law_loss"]) for x, h in zip(x_grad, hist, strict=True)
            if h.get("user_law_loss") is not None]  # fmt: skip
    curves, values = [], [loss[acc & np.isfinite(loss)]]
    colours = {"random": "C1", "cmaes": "C2", "bo": "C3"}
    for method, found in searches.items():
        name, c = LABELS[SEARCH_TAGS[method]], colours[method]
        x_rs = np.arange(1, len(found.history) + 1, dtype=float)
        cand = np.array([np.nan if h["loss"] is None else h["loss"] for h in found.history], float)
        best = np.array([np.nan if h["best"] is None else h["best"] for h in found.history], float)
        curves += [
            (f"{name}: each candidate (user's law)", x_rs, cand,
             {"ls": "none", "marker": ".", "ms": 4, "color": c,
              "alpha": 0.5 if len(searches) == 1 else 0.25}),
            (f"{name}: best so far (user's law)", x_rs, best,
             {"color": c, "drawstyle": "steps-post", "lw": 1.5}),
        ]  # fmt: skip
        values.append(cand[np.isfinite(cand)])
    curves.append(
        (f"gradient run: training loss ({law})", x_grad[acc], loss[acc],
         {"color": "C0", "marker": "o", "ms": 3})
    )  # fmt: skip
    if user and sur_on:
        ux, uy = np.array(user, dtype=float).T
        curves.append(
            ("gradient run: user's law at the steps checked", ux, uy,
             {"color": "C0", "ls": "none", "marker": "s", "ms": 6, "mfc": "none"})
        )  # fmt: skip
    which = "the baselines" if len(searches) > 1 else "the random search"
    note = (
        f"Cost: forward passes of the training loss; a gradient step counts {k:.2g} (measured "
        f"value-and-gradient ÷ forward time). Budget: {setup.budget}."
        + (" The surrogate and the user's law are different losses: compare the squares and "
           f"{which}." if sur_on else "")
    )  # fmt: skip
    values = np.concatenate(values)
    log = values.size > 1 and np.all(values > 0) and values.max() / values.min() > 20
    only_random = list(searches) == ["random"]
    return plots.overlay(
        curves, out / ("random_search.png" if only_random else "baselines.png"),
        xlabel="cost (forward passes of the training loss)",
        ylabel=f"training loss L ({_loss_unit(setup)})", log=bool(log), note=note,
        title=f"{setup.name}: {which} against the gradient run, training batch",
    )  # fmt: skip


def _baselines_record(setup: Setup, res, evs: dict, searches: dict, multiple, budget) -> dict:
    """summary.json's ``baselines``: per method (the gradient run included) its compute in
    forward passes of the training loss, best training loss and held-out loss."""
    from smrlc_jax import baselines

    key = "heldout" if "heldout" in evs else "train"
    n_sel = sum(h.get("user_law_loss") is not None for h in res.history)
    out = {
        "budget": setup.budget,
        "budget_forward_passes": budget,
        "gradient_cost_multiple": multiple,
        "report_batch": key,
        "versions": baselines.versions(searches),
        "gradient": {
            "compute_forward_passes": res.steps * multiple + n_sel,
            "steps": res.steps,
            "selection_forward_passes": n_sel,
            "training_loss": evs["train"]["after"]["loss"],
            f"{key}_loss": evs[key]["after"]["loss"],
        },
    }
    for method, found in searches.items():
        tag = SEARCH_TAGS[method]
        out[method] = {
            "method": baselines.DESCRIPTIONS[method],
            "evaluations": len(found.history),
            "compute_forward_passes": len(found.history),
            "seed": setup.baseline_seed,
            "generator_seed": setup.baseline_seed if method == "random"
            else baselines.method_seed(setup.baseline_seed, method),
            "best_search_loss": found.loss if math.isfinite(found.loss) else None,
            "training_loss": evs["train"][tag]["loss"],
            f"{key}_loss": evs[key][tag]["loss"],
            "wall_s": found.wall_s,
            "gains": {k: np.asarray(v).tolist() for k, v in found.gains._asdict().items()},
        }  # fmt: skip
        if method == "bo":
            out[method]["box"] = f"θ0 ± {baselines.BO_BOX_SIGMAS:g}·{setup.radius:g} per entry"
    return out


def format_baselines(rec: dict) -> str:
    """The printed table of summary.json's ``baselines``: compute, training and report-batch
    loss (user's law) per method, the gradient run first."""
    key = rec["report_batch"]
    names = {"gradient": "gradient"} | {m: LABELS[SEARCH_TAGS[m]] for m in rec
                                        if m in SEARCH_TAGS}  # fmt: skip
    lines = [
        f"  {'method':>13}  {'forward passes':>14}  {'training loss':>13}  {key + ' loss':>13}"
    ]
    for m, name in names.items():
        r = rec[m]
        lines.append(
            f"  {name:>13}  {r['compute_forward_passes']:>14.0f}  {r['training_loss']:>13.4g}  "
            f"{r[key + '_loss']:>13.4g}"
        )
    return "baselines at equal compute (user's law):\n" + "\n".join(lines)


def _fingerprint(setup: Setup) -> str:
    """A hash of what decides the optimiser's path: the tuning config, the experiment's resolved
    config and the step budget (not the output folder or --quiet)."""
    what = {"tune": setup.raw, "experiment": setup.cfg.resolved, "steps": setup.steps}
    text = json.dumps(what, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _resume_command(args, out: Path) -> str:
    parts = ["smrlc", "tune", "--config", str(args.config), "--out", str(out)]
    for flag in ("steps", "cpu_devices"):
        v = getattr(args, flag, None)
        if v is not None:
            parts += [f"--{flag.replace('_', '-')}", str(v)]
    if args.no_baseline:
        parts.append("--no-baseline")
    return shlex.join(parts + ["--resume"])


def _load_checkpoint(args, out: Path, setup: Setup) -> dict | None:
    """The saved loop state when resuming (checked against this run's configs and budget), else
    None; refuses to start over an interrupted tune without --resume or --force."""
    from smrlc_jax import tune
    from smrlc_jax.results import OutputExistsError

    path = out / PARTIAL / CHECKPOINT
    if not args.resume:
        if path.is_file() and not args.force:
            raise OutputExistsError(
                f"{str(out)!r} holds an interrupted tune; continue it with --resume, "
                "or pass --force to start again"
            )
        path.unlink(missing_ok=True)
        return None
    if not path.is_file():
        raise ConfigError(
            f"--resume: nothing to resume in {str(out)!r} (no {PARTIAL}/{CHECKPOINT})"
        )
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = tune.state_meta(arrays)
    saved = meta.get("run", {})
    if saved.get("fingerprint") != _fingerprint(setup):
        raise ConfigError(
            f"--resume: the state in {str(out)!r} comes from another tuning config, experiment "
            f"config or step budget (it was saved by a tune of {saved.get('config')!r} with "
            f"{saved.get('steps')} steps); give the same ones, or a new --out (or --force)"
        )
    return arrays


def _check_devices(out: Path, arrays: dict, n_devices: int) -> None:
    from smrlc_jax import tune

    saved = tune.state_meta(arrays).get("run", {})
    if saved.get("devices") != n_devices:
        raise ConfigError(
            f"--resume: the state in {str(out)!r} was computed with the training samples over "
            f"{saved.get('devices')} device(s), this run has {n_devices} (the loss differs in "
            "the last bits); give the same --cpu-devices, or --force to start again"
        )


def _save_checkpoint(path: Path, arrays: dict, run_info: dict) -> None:
    """Write the loop state (``tune.pack_state``) with this run's fingerprint, atomically."""
    from smrlc_jax import tune
    from smrlc_jax.results import write_atomic

    meta = tune.state_meta(arrays) | {"run": run_info}
    arrays = arrays | {"meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


def _drop_checkpoint(out: Path) -> None:
    part = out / PARTIAL
    (part / CHECKPOINT).unlink(missing_ok=True)
    if part.is_dir() and not any(part.iterdir()):
        part.rmdir()


def run(args) -> int:
    """``smrlc tune``; after Ctrl-C, says how many steps are kept and how to resume."""
    from smrlc_jax import interrupt, tune

    where = {}
    try:
        return _run(args, where)
    except interrupt.Interrupted:
        ck = where.get("checkpoint")
        if ck is not None and ck.is_file():
            with np.load(ck) as z:
                kept = tune.state_meta(z)["next_step"]
            print(
                f"smrlc tune: {kept} of {where['steps']} steps kept in {ck.parent}/; "
                f"resume with: {_resume_command(args, where['out'])}",
                file=sys.stderr,
            )
        raise


def _run(args, where: dict) -> int:
    from smrlc_jax.cli import UsageError, use_cpu_cores

    use_cpu_cores(getattr(args, "cpu_devices", None))  # before JAX's first computation
    import jax

    from smrlc_jax import interrupt, tune
    from smrlc_jax.results import check_writable, provenance, write_atomic, write_json

    t_start = time.perf_counter()
    if args.steps is not None and args.steps < 1:
        raise UsageError(f"--steps {args.steps}: zero budget; give at least 1 optimiser step")
    setup = read_setup(args.config, steps=args.steps)
    if setup.baseline and not args.no_baseline:
        from smrlc_jax import baselines

        baselines.require(setup.methods)  # the extra's packages, before any compute
    out = Path(args.out or f"{OUT_ROOT}/{setup.name}")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {str(out)!r} is a file; give a folder")
    for f in OUTPUTS:
        check_writable(out / f, force=args.force or args.resume)
    resume = _load_checkpoint(args, out, setup)
    try:
        problem, held = build(setup, devices=jax.local_devices(), backend=args.backend)
    except ValueError as err:
        raise ConfigError(f"[tune]: {err}") from None
    from smrlc_jax.cli import backend_choice

    backend_choice(
        problem.batch_experiment, problem.batch.disturbance, problem.batch.size, args.backend
    )  # fmt: skip  (refuses an unsupported --backend fused: exit 2)
    if problem.gradient_mode == "fused" and problem.loss.uses_simulation:
        from smrlc_jax import limits

        try:
            limits.check_fused_gradient(
                problem.train_exp, problem.batch.size, problem.loss.simulated.torque_stats
            )
        except limits.TooLarge as err:
            raise UsageError(str(err)) from None
    if resume is not None:
        split = problem.sample_split()
        _check_devices(out, resume, len(split[0].devices) if split else 1)
    exp = problem.experiment
    sur_on = problem.uses_surrogate
    split = problem.sample_split()
    share_devices = [str(d) for d in split[0].devices] if split else [str(jax.local_devices()[0])]
    print(
        f"tune {setup.name}: {setup.loss.kind} loss on {exp.plant.name}, {exp.controller} "
        f"({exp.reaching} law), free {', '.join(setup.free)}; {setup.steps} steps of "
        f"{setup.optimizer.name}; batch {setup.n_train} train / {setup.n_heldout} held out; "
        f"training horizon {problem.train_exp.periods} periods"
        + (
            f"; surrogate s/(|s|+δ), δ {problem.surrogate.delta_start:g} → "
            f"{problem.surrogate.delta_end:g}"
            if sur_on
            else ""
        )
        + (f"; training samples split over {len(share_devices)} devices" if split else "")
    )
    gains0 = setup.cfg.gains
    evs = {"train": {"before": _evaluation(tune.evaluate(problem, gains0))}}
    if held is not None:
        evs["heldout"] = {"before": _evaluation(tune.evaluate(problem, gains0, held))}

    interrupt.check()
    ck_path = out / PARTIAL / CHECKPOINT
    where.update(checkpoint=ck_path, out=out, steps=setup.steps)
    run_info = {
        "fingerprint": _fingerprint(setup),
        "config": str(args.config),
        "steps": setup.steps,
        "devices": len(share_devices),
    }

    def checkpoint(arrays):
        _save_checkpoint(ck_path, arrays, run_info)
        interrupt.check()  # the step is kept: a Ctrl-C stops here

    done = tune.state_meta(resume)["next_step"] if resume is not None else 0
    if resume is not None:
        print(f"resuming: {done} of {setup.steps} steps done")
    bar = _Progress(setup.steps, "tune", args.quiet, initial=done)
    try:
        res = tune.tune(
            problem, setup.optimizer, steps=setup.steps, callback=bar, checkpoint=checkpoint,
            resume=resume,
        )  # fmt: skip
    except FloatingPointError as err:
        raise UsageError(f"{err}: change the initial gains or the loss") from None
    finally:
        bar.close()
    t_tune = res.wall_s

    interrupt.check()
    evs["train"]["after"] = _evaluation(tune.evaluate(problem, res.gains))
    if held is not None:
        evs["heldout"]["after"] = _evaluation(tune.evaluate(problem, res.gains, held))

    interrupt.check()
    delta_end = problem.surrogate.delta_end if sur_on else None
    t_grad, t_fwd, multiple = _cost_multiple(problem, res.theta, delta_end)
    step_times = [h["wall_s"] for h in res.history[1:]]

    rs = None
    baseline = None
    searches = {}  # method -> tune.SearchResult, in [tune.baseline].methods' order
    interrupt.check()
    if setup.baseline and not args.no_baseline:
        from smrlc_jax import baselines as bls

        n_rs = res.steps if setup.budget == "evaluations" else max(1, round(res.steps * multiple))
        for method in setup.methods:
            bar = _Progress(n_rs, LABELS[SEARCH_TAGS[method]], args.quiet)
            try:
                searches[method] = bls.search(
                    method,
                    problem,
                    evaluations=n_rs,
                    radius=setup.radius,
                    seed=setup.baseline_seed,
                    callback=lambda entry, bar=bar: (bar(entry), interrupt.check()),
                )
            finally:
                bar.close()
            tag = SEARCH_TAGS[method]
            gains = searches[method].gains
            evs["train"][tag] = _evaluation(tune.evaluate(problem, gains))
            if held is not None:
                evs["heldout"][tag] = _evaluation(tune.evaluate(problem, gains, held))
        rs = searches.get("random")
    if rs is not None:
        baseline = {
            "method": "random search θ = θ0 + radius·z, z ~ N(0, I), best kept (θ0 included)",
            "budget": setup.budget,
            "evaluations": n_rs,
            "radius": setup.radius,
            "seed": setup.baseline_seed,
            "best_training_loss_user_law": rs.loss,
            "wall_s": rs.wall_s,
            "gains": {k: np.asarray(v).tolist() for k, v in rs.gains._asdict().items()},
        }

    key = "heldout" if held is not None else "train"
    before, after = evs[key]["before"]["loss"], evs[key]["after"]["loss"]
    summary = {
        "command": "smrlc tune",
        "name": setup.name,
        "tuning_config": setup.raw,
        "experiment_config": str(setup.experiment_path),
        "status": res.status,
        "steps": res.steps,
        "selected_step": res.selected_step,
        "accepted_steps": sum(h["accepted"] for h in res.history),
        "loss_kind": setup.loss.kind,
        "gradient_of": (
            "the loss on the training batch with s/(|s|+δ_t) in place of sgn(s) (surrogate)"
            if sur_on
            else f"the loss on the training batch with the user's law ({exp.reaching})"
        )
        if setup.loss.uses_simulation
        else "the theorem's sound ultimate bound (envelope theorem at the grid-optimal c, σ_S)",
        "evaluated_with": f"the user's law ({exp.reaching}), {exp.periods} periods",
        "initial_gains": {k: np.asarray(v).tolist() for k, v in gains0._asdict().items()},
        "tuned_gains": {k: np.asarray(v).tolist() for k, v in res.gains._asdict().items()},
        "evaluations": evs,
        "loss_ratio_after_over_before": after / before if before else None,
        "report_batch": key,
        "bound_before": _bound_report(setup, gains0),
        "bound_after": _bound_report(setup, res.gains),
        "bound_fit": setup.bound_fit,
        "wall_s": {
            "tune": t_tune,
            "first_step_with_compile": res.history[0]["wall_s"],
            "step_median": float(np.median(step_times)) if step_times else None,
            "gradient_median_interleaved": t_grad,
            "forward_median_interleaved": t_fwd,
        },
        "gradient_cost_multiple": multiple,
        "gradient_mode": problem.gradient_mode,
        "forward_backend": _backend_record(problem),
        "sample_devices": share_devices,
        "baseline": baseline,
        "baselines": _baselines_record(setup, res, evs, searches, multiple, n_rs)
        if searches
        else None,
        "provenance": provenance(config=setup.cfg.resolved, seed=setup.seed),
    }
    if setup.bound_fit is not None and {"Lambda", "Gamma"} & set(setup.free):
        summary["bound_note"] = (
            "L0, L1, L2 were fitted at the initial gains; d depends on Λ and Γ, which are "
            "free here, so the bound after tuning uses that (stale) fit"
        )

    interrupt.check()
    files = [write_json(out / "history.json", res.history)]
    files.append(write_atomic(out / "tuned.toml", _tuned_toml(setup, res.gains)))
    for method, found in searches.items():
        files.append(write_json(out / f"{method}_search.json", found.history))
    files += _plots(out, setup, problem, res, evs, searches, multiple)
    summary["wall_s"]["total"] = time.perf_counter() - t_start
    summary["files"] = sorted(p.name for p in files) + ["summary.json"]
    write_json(out / "summary.json", summary)
    _drop_checkpoint(out)

    print(format_summary(summary, out))
    return 0


def format_summary(summary: dict, out: Path | str | None = None) -> str:
    """The lines ``smrlc tune`` prints at the end, from its ``summary.json`` alone (``smrlc
    show`` prints the same); ``out``: the output folder, for the lines that name its files."""
    from smrlc_jax import bound_inputs
    from smrlc_jax.cli_bound import format_sampled

    key = summary["report_batch"]
    evs = summary["evaluations"][key]
    fmt = lambda v: "none" if v is None else f"{v:.4g}"
    before, after = evs["before"]["loss"], evs["after"]["loss"]
    ratio = summary.get("loss_ratio_after_over_before")
    lines = [
        f"status {summary['status']} after {summary['steps']} steps "
        f"({summary['wall_s']['tune']:.1f} s; {summary['gradient_mode']}-mode gradient ≈ "
        f"{summary['gradient_cost_multiple']:.1f}× a forward pass)",
        f"{key} loss (user's law): before {fmt(before)}, tuned {fmt(after)}"
        + ("" if ratio is None else f" (ratio {ratio:.3f})"),
    ]
    for tag, ev in evs.items():
        last = ev["per_period_mean"]["rms_error"][-1]
        text = ", ".join("none" if v is None else f"{1e3 * v:.4g}" for v in last)
        lines.append(
            f"  {LABELS.get(tag, tag):>13}: last-period RMS error per joint (mrad | mm, batch "
            f"mean) [{text}], diverged {ev['diverged']}/{ev['samples']}"
        )
    baseline, baselines = summary.get("baseline"), summary.get("baselines")
    if baseline is not None and "random_search" in evs:
        lines.append(
            f"random search ({baseline['evaluations']} evaluations, {baseline['budget']} "
            f"budget): {key} loss {fmt(evs['random_search']['loss'])}"
        )
    if baselines and set(baselines) & {"cmaes", "bo"}:
        lines.append(format_baselines(baselines))
    b0, b1 = summary["bound_before"], summary["bound_after"]
    lines.append(
        f"bound (sound, docs/theory.md §5): before {bound_inputs.format_bound(b0)}, after "
        f"{bound_inputs.format_bound(b1)}"
    )
    if b1 and "inputs" in b1:
        lines.append(f"  from {bound_inputs.describe_inputs(b1)}")
    if out is not None:
        lines.append(
            f"  `smrlc bound --config {Path(out) / 'tuned.toml'}` repeats it (its [bound] table)"
        )
    if b1 and b1.get("sampled_loop") is not None:
        lines.append(
            "  tuned gains' " + format_sampled(b1["sampled_loop"], b1["ultimate_bound"] is not None)
        )
    if "bound_note" in summary:
        lines.append(f"  note: {summary['bound_note']}")
    if out is not None:
        lines.append(
            f"wrote {out}/: {', '.join(summary['files'])} in {summary['wall_s']['total']:.0f} s"
        )
    return "\n".join(lines)

"""Baselines for ``smrlc tune``: the random search (``random_search``), CMA-ES
(the ``cma`` package) and Bayesian optimisation (``optuna``'s TPE sampler), over the same θ.

Every method searches the unconstrained vector θ of the tune's ``Parametrization`` (θ = 0 at
the initial gains; a box of ``[tune.gains.box]`` is already inside the map θ → g), starts from
θ0 (evaluation 0 is θ0 itself, as in the random search), and spends its budget in forward
passes: each candidate is one forward evaluation of the training loss on the training batch,
with the user's own law and the training horizon (``tune._training_loss_call``, the random
search's evaluation). The caller gives the budget in those units (``smrlc tune``: the gradient
run's steps × the measured cost of a gradient step, ``[tune.baseline].budget``) and judges the
best candidate on the held-out batch.

- ``cmaes``: CMA-ES from x0 = θ0 with step size σ0 = ``radius`` (the random search's spread, in
  θ units), unbounded in θ, the default population 4 + ⌊3 ln d⌋; a generation cut short by the
  budget is evaluated but not told. A non-finite loss (a diverged sample) ranks last (+inf).
- ``bo``: optuna's TPE sampler, multivariate, over the box θ0 ± ``BO_BOX_SIGMAS``·radius per
  entry (where 99.7 % of the random search's draws per entry fall); θ0 is enqueued as trial 0.
  TPE rather than optuna's GP sampler: the GP sampler needs PyTorch (a large install for an
  optional extra) and its cost per trial grows with the cube of the trials, while the budgets
  here are a few hundred trials in 10-20 dimensions, where TPE's per-trial cost stays in the
  milliseconds, well below one forward pass.

Seeds: each method's generator is seeded with ``method_seed(seed, method)``, drawn from
``jax.random.key(seed)`` (the tune's ``[tune.baseline].seed``); the random search keeps its own
seed as before. Neither library's global state is touched (CMA-ES draws through a NumPy
``Generator``; optuna's sampler owns its generator). Layers: computes, does not print or write.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import time
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from smrlc_jax.gains import Gains
from smrlc_jax.validate import ConfigError

METHODS = ("random", "cmaes", "bo")
"""The baselines ``[tune.baseline].methods`` may list."""
PACKAGES = {"cmaes": "cma", "bo": "optuna"}
"""The package each method imports (both in the ``baselines`` extra)."""
EXTRA = "pip install 'smrlc-jax[baselines]'"
BO_BOX_SIGMAS = 3.0
"""BO's box: θ0 ± this many ``radius`` per entry of θ."""
DESCRIPTIONS = {
    "random": "random search θ = θ0 + radius·z, z ~ N(0, I), best kept (θ0 included)",
    "cmaes": "CMA-ES (cma), x0 = θ0, σ0 = radius, unbounded θ, default population; "
    "θ0 evaluated first",
    "bo": f"Bayesian optimisation (optuna TPE, multivariate) over θ0 ± {BO_BOX_SIGMAS:g}·radius "
    "per entry; θ0 is trial 0",
}


def check_methods(value, where: str = "[tune.baseline].methods") -> tuple[str, ...]:
    """``value`` as a tuple of method names (a list of distinct names from ``METHODS``; empty:
    no baseline); a ConfigError naming the allowed values otherwise. Does not import anything."""
    if not isinstance(value, list | tuple) or not all(isinstance(m, str) for m in value):
        raise ConfigError(f"{where} = {value!r} must be a list of names from {list(METHODS)}")
    bad = [m for m in value if m not in METHODS]
    if bad:
        raise ConfigError(f"{where} = {list(value)!r}: unknown {bad}; allowed: {list(METHODS)}")
    twice = sorted({m for m in value if list(value).count(m) > 1})
    if twice:
        raise ConfigError(f"{where} = {list(value)!r} lists {twice} twice; give each once")
    return tuple(value)


def require(methods, where: str = "[tune.baseline].methods") -> None:
    """A ConfigError naming the extra to install when a method's package is not importable."""
    missing = [(m, PACKAGES[m]) for m in methods
               if m in PACKAGES and importlib.util.find_spec(PACKAGES[m]) is None]  # fmt: skip
    if missing:
        what = ", ".join(f"{m!r} needs the package {p}" for m, p in missing)
        raise ConfigError(f"{where}: {what}, which is not installed; {EXTRA}")


def versions(methods) -> dict:
    """The version of each package the methods use (for results files), e.g. {"cma": "4.6.0"}."""
    from importlib.metadata import version

    return {PACKAGES[m]: version(PACKAGES[m]) for m in methods if m in PACKAGES}


def method_seed(seed: int, method: str) -> int:
    """The integer seed of ``method``'s generator, in [1, 2³¹ − 1): drawn from
    ``jax.random.fold_in(jax.random.key(seed), index of method)``."""
    key = jax.random.fold_in(jax.random.key(seed), METHODS.index(method))
    return int(jax.random.randint(key, (), 1, 2**31 - 1))


# --- shared evaluation -----------------------------------------------------------------------


class _Objective:
    """The training loss of a flat θ (one forward pass, the random search's evaluation) with the
    best candidate and one history entry per evaluation (the random search's fields)."""

    def __init__(self, problem, callback):
        from smrlc_jax import tune

        self.problem = problem
        self.theta0 = problem.theta0()
        flat, self.unravel = ravel_pytree(self.theta0)
        self.x0 = np.asarray(flat, np.float64)
        self.dtype = flat.dtype
        self.exp = problem.eval_exp(problem.train_exp.periods)
        self.call = tune._training_loss_call
        self.callback = callback
        self.best = (math.inf, self.theta0)
        self.history: list[dict] = []

    def names(self) -> list[str]:
        """Labels of θ's entries in the flat order (ravel_pytree: the gains' names sorted)."""
        return [f"{k}[{j}]" for k in sorted(self.theta0) for j in range(self.theta0[k].size)]

    def __call__(self, x, **extra) -> float:
        """The loss at a flat θ (float64 from the optimiser, cast to θ's dtype)."""
        x = np.asarray(x, np.float64)
        return self.evaluate(self.unravel(jnp.asarray(x, self.dtype)), **extra)

    def evaluate(self, theta: dict, **extra) -> float:
        """The loss at θ (the parametrisation's pytree), with its history entry."""
        ts = time.perf_counter()
        loss = self.call(
            self.problem, self.exp, self.problem.param.to_gains(theta, self.problem.gains)
        )
        if math.isfinite(loss) and loss < self.best[0]:
            self.best = (loss, theta)
        entry = {
            "evaluation": len(self.history),
            "loss": loss if math.isfinite(loss) else None,
            "best": self.best[0] if math.isfinite(self.best[0]) else None,
            "wall_s": time.perf_counter() - ts,
            **extra,
        }
        self.history.append(entry)
        if self.callback is not None:
            self.callback(entry)
        return loss if math.isfinite(loss) else math.inf

    def result(self, t0: float):
        from smrlc_jax.tune import SearchResult

        gains = self.problem.param.to_gains(self.best[1], self.problem.gains)
        gains = Gains(*(np.asarray(g, np.float64) for g in gains))
        return SearchResult(gains, self.best[0], self.history, time.perf_counter() - t0)


def _check(evaluations: int, radius: float) -> None:
    if evaluations < 1:
        raise ValueError(f"evaluations = {evaluations}: give at least 1")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius = {radius} must be finite and > 0 (in θ units)")


# --- the methods -----------------------------------------------------------------------------


def random_search(
    problem,
    *,
    evaluations: int,
    radius: float = 0.5,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
):
    """Random search over the same parametrisation: θ = θ0 + radius·z, z ~ N(0, I), keeping the
    best; candidate 0 is θ0 itself. Each candidate costs one forward pass of the loss over the
    training batch with the user's own law (no surrogate is needed without gradients), on the
    training horizon (``train_periods``); returns ``tune.SearchResult``."""
    _check(evaluations, radius)
    t0 = time.perf_counter()
    f = _Objective(problem, callback)
    rng = np.random.default_rng(seed)
    for i in range(evaluations):
        theta = f.theta0
        if i > 0:
            theta = {
                k: v + jnp.asarray(radius * rng.standard_normal(v.shape), v.dtype)
                for k, v in f.theta0.items()
            }
        f.evaluate(theta)
    return f.result(t0)



def cmaes_search(
    problem,
    *,
    evaluations: int,
    radius: float = 0.5,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
):
    """CMA-ES over θ (``cma``): x0 = θ0, σ0 = radius, at most ``evaluations`` forward passes
    (θ0 first); returns ``tune.SearchResult``. History entries add ``generation`` (0 for θ0).
    Stops early only where CMA-ES itself stops (its ``stop()`` criteria), recorded as
    ``stop`` in the last entry."""
    import cma

    _check(evaluations, radius)
    t0 = time.perf_counter()
    f = _Objective(problem, callback)
    f(f.x0, generation=0)
    rng = np.random.default_rng(method_seed(seed, "cmaes"))
    opts = {
        "seed": math.nan,  # cma's own seeding off: it would seed NumPy's global generator
        "randn": lambda *shape: rng.standard_normal(shape),
        "verbose": -9,
        "maxfevals": evaluations,
    }
    es = cma.CMAEvolutionStrategy(f.x0, radius, opts)
    gen = 0
    while len(f.history) < evaluations and not es.stop():
        gen += 1
        xs = es.ask()
        xs = xs[: evaluations - len(f.history)]
        values = [f(x, generation=gen) for x in xs]
        if len(values) == es.popsize:
            es.tell(xs, values)
    stop = es.stop()
    if stop and len(f.history) < evaluations:
        f.history[-1]["stop"] = {k: str(v) for k, v in stop.items()}
    return f.result(t0)


@contextlib.contextmanager
def _quiet_optuna():
    import optuna

    level = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            yield optuna
    finally:
        optuna.logging.set_verbosity(level)


def bo_search(
    problem,
    *,
    evaluations: int,
    radius: float = 0.5,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
):
    """Bayesian optimisation over θ (``optuna``, TPE, multivariate) in the box θ0 ±
    ``BO_BOX_SIGMAS``·radius per entry: ``evaluations`` trials, trial 0 = θ0; returns
    ``tune.SearchResult``."""
    _check(evaluations, radius)
    t0 = time.perf_counter()
    f = _Objective(problem, callback)
    names = f.names()
    half = BO_BOX_SIGMAS * radius
    with _quiet_optuna() as optuna:
        from optuna.distributions import FloatDistribution

        dists = {n: FloatDistribution(float(c - half), float(c + half))
                 for n, c in zip(names, f.x0, strict=True)}  # fmt: skip
        sampler = optuna.samplers.TPESampler(seed=method_seed(seed, "bo"), multivariate=True)
        study = optuna.create_study(direction="minimize", sampler=sampler)
        study.enqueue_trial({n: float(c) for n, c in zip(names, f.x0, strict=True)})
        for _ in range(evaluations):
            trial = study.ask(dists)
            value = f(np.array([trial.params[n] for n in names]), trial=trial.number)
            study.tell(trial, value)
    return f.result(t0)


def search(method: str, problem, *, evaluations: int, radius: float, seed: int, callback=None):
    """The baseline ``method`` (one of ``METHODS``) at ``evaluations`` forward passes;
    ``random`` is ``random_search`` with ``seed`` as it is (its results unchanged)."""
    fn = {"random": random_search, "cmaes": cmaes_search, "bo": bo_search}[method]
    return fn(problem, evaluations=evaluations, radius=radius, seed=seed, callback=callback)

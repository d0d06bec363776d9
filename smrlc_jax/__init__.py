"""smrlc_jax: differentiable simulation and gain tuning of sliding-mode repetitive learning
control (Liu & Lee, ASME JDSMC 2000) in JAX."""

__version__ = "0.1.0"


def use_fast_cpu_loops() -> str:
    """Append the CPU small-loop XLA option to ``XLA_FLAGS`` (``smrlc_jax/xla_flags.py``): each
    simulation loop compiled as one function on the CPU. Call it before the first JAX computation
    of the process (XLA reads ``XLA_FLAGS`` once); the ``smrlc`` command does it at start-up.
    Importing smrlc_jax changes nothing. Returns the status ('set' or 'not set: <why>')."""
    from smrlc_jax import xla_flags

    return xla_flags.apply()

# The public names are imported on first use (PEP 562), so that ``import smrlc_jax`` (and the
# ``smrlc`` command's argument parsing, ``--help`` and ``--version``) does not import JAX.
_EXPORTS = {
    "BACKENDS": "smrlc_jax.backend",
    "simulate_batch": "smrlc_jax.backend",
    "Config": "smrlc_jax.config",
    "ConfigError": "smrlc_jax.validate",
    "load": "smrlc_jax.config",
    "LearningLaw": "smrlc_jax.control.learning",
    "Disturbance": "smrlc_jax.disturbance",
    "MonteCarloSpec": "smrlc_jax.disturbance",
    "sample": "smrlc_jax.disturbance",
    "spec_from_dict": "smrlc_jax.disturbance",
    "Gains": "smrlc_jax.gains",
    "make_gains": "smrlc_jax.gains",
    "run_batch": "smrlc_jax.montecarlo",
    "PLANAR2": "smrlc_jax.plants",
    "PLANTS": "smrlc_jax.plants",
    "RTZ": "smrlc_jax.plants",
    "Plant": "smrlc_jax.plants",
    "lagrangian_plant": "smrlc_jax.plants",
    "Experiment": "smrlc_jax.sim",
    "Metrics": "smrlc_jax.sim",
    "SimResult": "smrlc_jax.sim",
    "Trace": "smrlc_jax.sim",
    "simulate": "smrlc_jax.sim",
    "simulate_jit": "smrlc_jax.sim",
    "Circle": "smrlc_jax.trajectory",
    "JointCosine": "smrlc_jax.trajectory",
    "Square": "smrlc_jax.trajectory",
    "reference": "smrlc_jax.trajectory",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'smrlc_jax' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted([*globals(), *_EXPORTS])


__all__ = [
    "BACKENDS",
    "Circle",
    "Config",
    "ConfigError",
    "Disturbance",
    "Experiment",
    "Gains",
    "JointCosine",
    "LearningLaw",
    "Metrics",
    "MonteCarloSpec",
    "PLANAR2",
    "PLANTS",
    "Plant",
    "RTZ",
    "SimResult",
    "Square",
    "Trace",
    "lagrangian_plant",
    "load",
    "make_gains",
    "reference",
    "run_batch",
    "sample",
    "simulate",
    "simulate_batch",
    "simulate_jit",
    "spec_from_dict",
    "use_fast_cpu_loops",
]

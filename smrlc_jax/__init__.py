"""smrlc_jax: differentiable simulation and gain tuning of sliding-mode repetitive learning
control (Liu & Lee, ASME JDSMC 2000) in JAX."""

__version__ = "0.1.0"

from smrlc_jax import xla_flags as _xla_flags  # noqa: E402

_xla_flags.apply()  # before anything initialises a JAX backend: see smrlc_jax/xla_flags.py

from smrlc_jax.config import Config, ConfigError, load  # noqa: E402
from smrlc_jax.control.learning import LearningLaw  # noqa: E402
from smrlc_jax.disturbance import Disturbance, MonteCarloSpec, sample, spec_from_dict  # noqa: E402
from smrlc_jax.gains import Gains, make_gains  # noqa: E402
from smrlc_jax.montecarlo import run_batch  # noqa: E402
from smrlc_jax.plants import PLANAR2, PLANTS, RTZ, Plant, lagrangian_plant  # noqa: E402
from smrlc_jax.sim import Experiment, Metrics, SimResult, Trace, simulate, simulate_jit  # noqa: E402
from smrlc_jax.trajectory import Circle, JointCosine, Square, reference  # noqa: E402

__all__ = [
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
    "simulate_jit",
    "spec_from_dict",
]

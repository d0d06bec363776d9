"""Benchmarks of smrlc_jax (issue 8 and after): ``python -m benchmarks[.bench_*]``.

The CPU small-loop XLA flag (smrlc_jax/xla_flags.py) is set here, before any benchmark starts a
JAX backend, as the ``smrlc`` command sets it at start-up.
"""

import smrlc_jax

smrlc_jax.use_fast_cpu_loops()

"""Benchmarks of smrlc_jax (issue 8 and after): ``python -m benchmarks[.bench_*]``.

smrlc_jax is imported first so that its CPU small-loop XLA flag (smrlc_jax/xla_flags.py) is in
place before any benchmark starts a JAX backend, as it is for a user who imports smrlc_jax first.
"""

import smrlc_jax  # noqa: F401

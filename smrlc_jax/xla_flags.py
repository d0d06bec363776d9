"""One process-wide XLA setting that makes the CPU loops faster: set by the ``smrlc`` command at
start-up and by ``smrlc_jax.use_fast_cpu_loops()``, never by ``import smrlc_jax``.

XLA's CPU runtime runs a compiled program as a sequence of "thunks", one per fused kernel,
each launched at a cost of ~0.1 µs. The closed loop's inner step is tens of tiny kernels on
(batch × joints) floats, so at small batch the launches are most of the time. XLA compiles a
``while`` loop whose cost analysis says it touches fewer than
``xla_cpu_small_while_loop_byte_threshold`` bytes (1024 by default) into one function instead
(no per-kernel launch). Raising the threshold so that every loop qualifies speeds up single
rollouts most, large batches least, and the tuning loss's gradient too (benchmarks/RESULTS.md,
"XLA's small-loop threshold on the CPU").

The threshold is an entry of ``DebugOptions.xla_backend_extra_options``, a map that JAX's
per-program ``compiler_options`` cannot set; only ``XLA_FLAGS`` can, and XLA reads ``XLA_FLAGS``
once, when JAX initialises its first backend. So ``apply()`` (called by ``smrlc_jax.cli.main``
before it parses the arguments, and by ``smrlc_jax.use_fast_cpu_loops()`` for library users, who
call it before their first JAX computation) appends the flag to ``XLA_FLAGS`` when all of these
hold (``status()`` says which did not):

- the environment variable ``SMRLC_JAX_XLA_FLAGS`` is not ``0`` (set it to ``0`` to opt out; it
  does not remove the flag from an ``XLA_FLAGS`` that already holds it, e.g. one inherited from a
  parent process that imported smrlc_jax);
- the user's ``XLA_FLAGS`` names no ``xla_backend_extra_options`` of their own (never
  overwritten: theirs wins, ours is not added);
- no JAX backend is initialised yet (otherwise the flag would have no effect; call it before
  the first JAX computation to get it).

The option is a CPU-backend key: an H100 run with it in XLA_FLAGS compiled and ran as before
(fused kernel 2.57·10¹⁰ against 2.58·10¹⁰ rollout-steps/s, benchmarks/RESULTS.md). Results are the same computation
compiled by XLA's other CPU code path: equal to float rounding, not bit for bit, to a run
without it (tests/test_xla_flags.py).
"""

from __future__ import annotations

import os
import sys

THRESHOLD_KEY = "xla_cpu_small_while_loop_byte_threshold"
THRESHOLD = 1 << 40  # bytes: every loop of a simulation qualifies
FLAG = f"--xla_backend_extra_options={THRESHOLD_KEY}={THRESHOLD}"
OPT_OUT = "SMRLC_JAX_XLA_FLAGS"

_status: str | None = None


def backends_initialised() -> bool:
    """Whether JAX has started a backend (after which XLA_FLAGS is no longer read). False without
    importing JAX when it is not imported yet (no backend can have started)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # a JAX without this private helper: assume the worst
        return True


def decide(environ, backends_initialised: bool) -> tuple[str | None, str]:
    """What to do with ``environ`` (a mapping of environment variables): the new ``XLA_FLAGS``
    value (None: leave it) and a one-line status. Pure; ``apply`` acts on it."""
    current = environ.get("XLA_FLAGS", "")
    if FLAG in current.split():  # inherited, e.g. by a subprocess of a process that imported us
        return None, "set"
    if environ.get(OPT_OUT, "") == "0":
        return None, f"not set: {OPT_OUT}=0"
    if "xla_backend_extra_options" in current:
        return None, "not set: XLA_FLAGS names its own xla_backend_extra_options"
    if backends_initialised:
        return None, "not set: a JAX backend was initialised before smrlc_jax was imported"
    return (f"{current} {FLAG}".strip(), "set")


def apply() -> str:
    """Append ``FLAG`` to ``os.environ['XLA_FLAGS']`` where ``decide`` says so; the status."""
    global _status
    new, _status = decide(os.environ, backends_initialised())
    if new is not None:
        os.environ["XLA_FLAGS"] = new
    return _status


def status() -> str:
    """What ``apply()`` did with the flag ('set', or 'not set: <why>'; 'not applied' when nothing
    called it in this process), for results files."""
    return _status if _status is not None else "not applied"

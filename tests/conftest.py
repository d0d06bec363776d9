"""Shared fixtures: a small, fast experiment reused across tests (one compilation each)."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# A persistent JAX compilation cache for this test session, shared with the CLI subprocesses
# that tests start and with the pytest-xdist workers (all inherit the environment of the main
# process, which imports this file first): the same programs compiled by several processes, or
# by several jax.jit objects of one process, are compiled once. Set before JAX is imported (jax
# reads these at import); a directory given by the caller is used and kept. Two processes that
# write one entry at once are safe: a reader that finds it unreadable compiles (JAX warns).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="smrlc-jax-test-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

from smrlc_jax import xla_flags  # noqa: E402

xla_flags.apply()  # as the smrlc command does, before JAX starts a backend

import jax  # noqa: E402
import pytest  # noqa: E402

from smrlc_jax import config  # noqa: E402

if os.environ["JAX_COMPILATION_CACHE_DIR"]:  # JAX_COMPILATION_CACHE_DIR= (empty): no cache
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )

SMALL = {
    "experiment": {"periods": 3},
    "timing": {"dt": 0.002, "substeps": 2},
    "trajectory": {"T": 2.0, "v_max": 0.4},
    "learning": {"N": 20},
}
"""The default circle shrunk to a 2 s period at 500 Hz (1000 steps/period): same code paths."""


def small_config(**sections):
    """The default config with SMALL applied, then ``sections`` merged per table."""
    merged = {k: dict(v) for k, v in SMALL.items()}
    for sec, table in sections.items():
        merged.setdefault(sec, {}).update(table)
    return config.load(None, **merged)


# The files with the most compilation first (CPU seconds, docs/testing.md): the two workers take
# whole files (pyproject: --dist loadfile, --no-loadscope-reorder), so the long ones start at once
# and the short ones fill in at the end instead of one worker finishing a long file alone.
HEAVY_FIRST = (
    "test_distributed",  # its subprocesses run while the rest of the file does
    "test_tune",
    "test_fused",
    "test_montecarlo",
    "test_sim",
    "test_chain",
    "test_mjx",
    "test_grad_cost",
    "test_sweep",
    "test_plants",
    "test_theorem",
    "test_reproduce",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: order kept within


@pytest.fixture(scope="session")
def small():
    return small_config()

"""Shared fixtures: a small, fast experiment reused across tests (one compilation each)."""

from __future__ import annotations

import pytest

from smrlc_jax import config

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


@pytest.fixture(scope="session")
def small():
    return small_config()

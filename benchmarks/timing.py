"""The benchmarks' one timing rule: the first call is compile + run, the best of the next
``repeats`` calls is the run; rollout-steps/s = steps / best run."""

from __future__ import annotations

import time

import jax
import numpy as np


def time_compiled(fn, arg, steps: int, repeats: int):
    """({rollout_steps_per_s, run_s, compile_s}, fn(arg) as NumPy) for a jitted ``fn``."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(arg))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(arg))
        best = min(best, time.perf_counter() - t0)
    timing = {
        "rollout_steps_per_s": steps / best,
        "run_s": best,
        "compile_s": max(first - best, 0.0),
    }
    return timing, jax.tree_util.tree_map(np.asarray, out)

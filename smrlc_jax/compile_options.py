"""``jax.jit`` with the XLA options that an experiment's plant asks for.

A plant may name XLA compiler options for the CPU (``Plant.cpu_compiler_options``). The MJX
plants do: XLA's CPU fusion emitters (jaxlib 0.10's default) make the 6-joint MJX arm ~400×
slower to run and ~80× slower to compile (benchmarks/RESULTS.md, "MJX"). The options go on
the jit of that plant's programs only, so the analytic plants compile exactly as before (their
results stay bit-identical across device counts), and no ``XLA_FLAGS`` is needed.

JAX accepts ``compiler_options`` on a top-level ``jax.jit`` only. Called inside another
``jax.jit`` (a user's own), ``ExperimentJit`` falls back to the plain jit: the outer program is
compiled with the outer jit's options (pass ``plant_compiler_options(plant)`` to it).
"""

from __future__ import annotations

import functools
from typing import Any

import jax

_NESTED = "can only be passed to top-level `jax.jit`"


def plant_compiler_options(plant, backend: str | None = None) -> dict[str, Any] | None:
    """The XLA options for compiling programs of ``plant`` on ``backend`` (default: JAX's
    default backend): ``dict(plant.cpu_compiler_options)`` on the CPU, None elsewhere or when
    the plant names none."""
    opts = dict(getattr(plant, "cpu_compiler_options", ()) or ())
    if not opts or (backend or jax.default_backend()) != "cpu":
        return None
    return opts


class ExperimentJit:
    """``jax.jit(fun, **jit_kwargs)``, one per set of compiler options, chosen from the
    ``Experiment`` passed as positional argument ``exp_index`` (or keyword ``exp_name``).

    Calls, ``lower`` and ``_cache_size`` behave as the jitted function's. For plants that name
    no options this is exactly ``jax.jit(fun, **jit_kwargs)``.
    """

    def __init__(self, fun, *, exp_index: int = 0, exp_name: str = "exp", **jit_kwargs):
        self._fun = fun
        self._index = exp_index
        self._name = exp_name
        self._kwargs = jit_kwargs
        self._plain = jax.jit(fun, **jit_kwargs)
        self._jits: dict[tuple, Any] = {}
        functools.update_wrapper(self, fun)

    def _experiment(self, args, kwargs):
        if self._name in kwargs:
            return kwargs[self._name]
        return args[self._index]

    def jit_for(self, exp):
        """The jitted function that compiles programs of ``exp``."""
        opts = plant_compiler_options(exp.plant)
        if opts is None:
            return self._plain
        key = tuple(sorted(opts.items()))
        if key not in self._jits:
            self._jits[key] = jax.jit(self._fun, compiler_options=opts, **self._kwargs)
        return self._jits[key]

    def __call__(self, *args, **kwargs):
        jitted = self.jit_for(self._experiment(args, kwargs))
        try:
            return jitted(*args, **kwargs)
        except ValueError as err:  # inside a user's jax.jit: options only apply at top level
            if jitted is self._plain or _NESTED not in str(err):
                raise
            return self._plain(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self.jit_for(self._experiment(args, kwargs)).lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return self._plain._cache_size() + sum(j._cache_size() for j in self._jits.values())

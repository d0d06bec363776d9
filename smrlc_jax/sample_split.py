"""A batch's samples over several local devices: one program per device, no collectives.

The samples (leading axis B) are cut into contiguous shares, one per device, each share committed
to its device. A function of (x, share) then runs once per device, each call from its own host
thread so that the devices compute at the same time (a single thread dispatching them one after
another runs them one after another on the CPU), and the outputs are joined on the first device.
``map_vjp`` does the same for a reverse-mode derivative: each device's ``jax.vjp`` keeps its
residuals where they were computed, and the pullback cuts the output cotangent into the same
shares, runs each device's pullback in its own thread and sums the x̄ on the first device.

Nothing here puts devices into one program: XLA's CPU all-reduce, which a ``jax.shard_map`` over
the CPU's cores needs for a gradient's sum, hung in its rendezvous in 8 of 50 runs on
the 2-core CPU (benchmarks/RESULTS.md, "The tuning samples over the CPU's two cores"); separate
programs meet only here, on the host. Each device compiles its own program (once; the threads
compile at the same time). A share's results equal the whole batch's to float rounding; sums
over devices change the last bits.

The CPU becomes several devices through ``jax.config.update("jax_num_cpu_devices", n)`` before
JAX's first computation (``smrlc tune --cpu-devices``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

SAMPLES_PER_DEVICE_MIN = 8
"""Fewest samples a device is given: below it a split barely pays (the tuning-loss gradient on
the 2-core CPU, benchmarks/bench_split.py; benchmarks/RESULTS.md, "The tuning samples over the
CPU's two cores")."""


@dataclass(frozen=True)
class Split:
    """Contiguous shares of ``n`` samples: share i is samples cuts[i]:cuts[i+1] on devices[i]."""

    devices: tuple
    cuts: tuple[int, ...]  # len(devices) + 1 boundaries, 0 … n

    @property
    def n(self) -> int:
        return self.cuts[-1]

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(b - a for a, b in zip(self.cuts[:-1], self.cuts[1:], strict=True))

    def __len__(self) -> int:
        return len(self.devices)

    def scatter(self, tree) -> list:
        """``tree`` (leaves with leading axis n; None leaves kept) as one share per device."""
        return [
            jax.tree_util.tree_map(lambda x, a=a, b=b, d=d: jax.device_put(x[a:b], d), tree)
            for a, b, d in zip(self.cuts[:-1], self.cuts[1:], self.devices, strict=True)
        ]

    def gather(self, trees: Sequence):
        """The shares' outputs (leading axis the share's size) joined along axis 0 on the first
        device; None leaves stay None."""
        home = self.devices[0]
        moved = [jax.device_put(t, home) for t in trees]
        return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *moved)

    def put_each(self, x) -> list:
        """``x`` replicated: one copy on each device."""
        return [jax.device_put(x, d) for d in self.devices]

    def sum_home(self, trees: Sequence):
        """The devices' trees (same structure) summed on the first device."""
        home = self.devices[0]
        moved = [jax.device_put(t, home) for t in trees]
        return jax.tree_util.tree_map(lambda *xs: sum(xs[1:], xs[0]), *moved)


def plan(
    n_samples: int,
    devices: Sequence | None = None,
    min_per_device: int = SAMPLES_PER_DEVICE_MIN,
) -> Split:
    """The split of ``n_samples`` over ``devices`` (default: all local devices of JAX's default
    backend), as many devices as give each at least ``min_per_device`` samples (at least one
    device), shares as equal as they can be (sizes differ by at most one)."""
    if n_samples < 1:
        raise ValueError(f"n_samples = {n_samples}: need at least one sample to split")
    if min_per_device < 1:
        raise ValueError(f"min_per_device = {min_per_device} must be ≥ 1")
    devs = tuple(jax.local_devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices is empty: give at least one device")
    k = max(1, min(len(devs), n_samples // min_per_device))
    cuts = tuple(int(c) for c in np.linspace(0, n_samples, k + 1).round().astype(int))
    return Split(devs[:k], cuts)


_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _pool(n: int) -> ThreadPoolExecutor:
    with _POOLS_LOCK:
        if n not in _POOLS:
            _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="smrlc-device")
        return _POOLS[n]


def run_each(fn: Callable, args: Sequence[tuple]) -> list:
    """``[fn(*a) for a in args]``, each call in its own thread and waited for (so the devices
    the calls' committed inputs live on compute at the same time); one call runs in this
    thread. An exception in any call is raised here after all have finished."""
    done = lambda a: jax.block_until_ready(fn(*a))
    if len(args) == 1:
        return [done(args[0])]
    futures = [_pool(len(args)).submit(done, a) for a in args]
    return [f.result() for f in futures]


def map_forward(split: Split, fn: Callable, x: Any, shares: Sequence) -> Any:
    """fn(x, share) on each device (x replicated), the outputs joined along axis 0 on the first
    device. ``shares`` is ``split.scatter(batch)``; fn should be jitted (it runs where its
    committed inputs are)."""
    outs = run_each(fn, list(zip(split.put_each(x), shares, strict=True)))
    return split.gather(outs)


def map_vjp(split: Split, vjp_fn: Callable, pull_fn: Callable, x: Any, shares: Sequence):
    """(y, pullback) of y = concat_i f(x, share_i), computed per device.

    vjp_fn(x, share) -> (f(x, share), pullback_i) (jitted: ``jax.vjp`` inside a jit returns its
    pullback as a pytree of the device's residuals); pull_fn(pullback_i, c_i) -> x̄_i (jitted),
    c_i the cotangent pullback_i takes (of y_i, or of the part of y_i it was made for). The
    returned pullback(c) cuts c (leaves with leading axis n, on any device) into the shares, runs
    each device's pullback in its own thread and returns Σ_i x̄_i on the first device."""
    res = run_each(vjp_fn, list(zip(split.put_each(x), shares, strict=True)))
    y = split.gather([r[0] for r in res])
    pullbacks = [r[1] for r in res]

    def pullback(y_bar):
        cts = split.scatter(y_bar)
        return split.sum_home(run_each(pull_fn, list(zip(pullbacks, cts, strict=True))))

    return y, pullback

"""Batched Monte-Carlo runs: ``simulate`` vmapped over samples, in chunks, sharded over devices.

One compiled program per (experiment, spec structure, chunk size, devices): a chunk of sample
indices goes in, the per-sample ``Metrics`` and ``diverged`` flags come out. The sample axis is
split over a 1-D mesh ``("samples",)`` of all devices (``shard_map``); each device runs its share
as a loop over groups of ``GROUP`` samples, vmapping ``simulate`` within a group. Each sample
draws its parameters and disturbance from ``fold_in(key, index)``, so its result depends on its
index and the seed only, bit for bit, not on the chunk size or the device count (tested with 8
forced CPU devices). The distributions' parameters enter as arguments, not constants (see
``disturbance``).

Chunks keep memory bounded: only the current chunk's carries live on the devices, and only
metrics (no traces) come back. The same code runs on one CPU, one GPU and N devices of one host.

Several processes (``smrlc_jax.distributed``, after ``jax.distributed.initialize()``):
``jax.devices()`` lists every process's devices and the same mesh and program apply unchanged
(SPMD). On such a mesh ``Runner.__call__`` builds the index chunk as a global array (each
process giving its own devices' indices) and gathers each chunk's outputs onto every process;
``make_runner`` sizes the chunk by the least free memory of all processes so that they all
compile the same program. Results are the same bits as on one process (tested with two).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from smrlc_jax import interrupt
from smrlc_jax.backend import choose
from smrlc_jax.compile_options import ExperimentJit
from smrlc_jax.disturbance import (
    Amplitudes,
    MonteCarloSpec,
    plant_for,
    sample_key,
    sample_one,
    simulation_key,
)
from smrlc_jax.gains import Gains
from smrlc_jax.sim import Experiment, Metrics, simulate

AXIS = "samples"

PER_DEVICE_CHUNK = {"cpu": 256, "gpu": 65536, "tpu": 16384}
"""Default samples per device and chunk (whole groups of ``GROUP``): small enough on the CPU for a
progress bar and Ctrl-C to answer within seconds; on accelerators a start that the memory check
of ``make_runner`` shrinks when it must."""

GROUP = {"cpu": 128, "gpu": 16384, "tpu": 4096}
"""Samples vmapped together, per platform. A device runs its share of a chunk as a loop over
groups of exactly this many samples (``lax.map`` of a vmap), so every sample is computed by the
same compiled group body whatever the chunk size or device count, and its result is the same
bits (tested). A plain vmap over the whole share is not: XLA vectorises the batch axis by shape
(16 float32 lanes with AVX-512 on this CPU), and batches of 16 and 48 rounded some samples
differently in the last bit, which the sign of the reaching law then amplifies. Results do
depend on the group size (in the last bits); compare runs made with the same one. On the CPU,
throughput stops growing near 128 samples (benchmarks/RESULTS.md); on an accelerator the group
is its parallelism and wants to be large."""

MEMORY_FRACTION = 0.5
"""Share of the free memory of a device that one chunk may use."""


class Batch(NamedTuple):
    """Per-sample results (host NumPy), leading axis B = number of samples."""

    metrics: Metrics  # leaves (B, P, n); ee_max_error (B, P)
    diverged: np.ndarray  # (B,) bool
    index: np.ndarray  # (B,) int64 sample indices


def mesh_for(devices=None) -> Mesh:
    """A 1-D mesh ``("samples",)`` over ``devices`` (default: all of ``jax.devices()``)."""
    return Mesh(np.array(jax.devices() if devices is None else list(devices)), (AXIS,))


def run_experiment(exp: Experiment, spec: MonteCarloSpec) -> Experiment:
    """``exp`` as the samples run it: on the plant they need (Stribeck-wrapped when the spec has
    that term) and without full-rate traces (only metrics come back)."""
    plant = plant_for(spec, exp.plant)
    if plant is exp.plant and not exp.trace:
        return exp
    return replace(exp, plant=plant, trace=False)


def _one(exp, spec, gains, amplitudes, plant_params, nominal_params, key, index):
    k = sample_key(key, index)
    dtype = jnp.dtype(exp.dtype)
    plant, nominal, dist = sample_one(spec, k, plant_params, nominal_params, amplitudes, dtype)
    res = simulate(exp, gains, plant, nominal, dist, simulation_key(k))
    return res.metrics, res.diverged


def _over_devices(local, mesh, *args):
    """``local(*args)`` on every device of ``mesh``, each with its share of the indices (the last
    argument); every other argument replicated; outputs joined along the samples."""
    rep = P()
    return jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(rep,) * (len(args) - 1) + (P(AXIS),),
        out_specs=P(AXIS),
        check_vma=False,
    )(*args)


def _program(exp, mesh, group, spec, gains, amplitudes, plant_params, nominal_params, key, indices):
    def local(spec, gains, amplitudes, plant_params, nominal_params, key, indices):
        one = lambda i: _one(exp, spec, gains, amplitudes, plant_params, nominal_params, key, i)
        run_group = jax.vmap(one)
        groups = indices.reshape(-1, group)
        shapes = jax.eval_shape(run_group, groups[0])
        zeros = lambda g: jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        # Padding indices are −1 and come last: a group of padding only is skipped.
        body = lambda g: jax.lax.cond(g[0] >= 0, lambda g: run_group(jnp.maximum(g, 0)), zeros, g)
        out = jax.lax.map(body, groups)
        return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    return _over_devices(local, mesh, spec, gains, amplitudes, plant_params, nominal_params, key,
                         indices)  # fmt: skip


def _program_fused(exp, mesh, group, spec, gains, amplitudes, plant_params, nominal_params, key,
                   indices):  # fmt: skip
    """The chunk program on the fused kernel: each device draws its share of samples (vmap of
    the same ``sample_one``), then runs them in one kernel call."""
    from smrlc_jax.fused import simulate_fused

    def local(spec, gains, amplitudes, plant_params, nominal_params, key, indices):
        dtype = jnp.dtype(exp.dtype)

        def draw(i):
            k = sample_key(key, jnp.maximum(i, 0))  # padding (−1) runs sample 0, dropped
            p, nm, d = sample_one(spec, k, plant_params, nominal_params, amplitudes, dtype)
            return p, nm, d, simulation_key(k)

        p, nm, d, keys = jax.vmap(draw)(indices)
        res = simulate_fused(exp, gains, p, nm, d, keys)
        return res.metrics, res.diverged

    return _over_devices(local, mesh, spec, gains, amplitudes, plant_params, nominal_params, key,
                         indices)  # fmt: skip


_program_jit = ExperimentJit(_program, static_argnums=(0, 1, 2))
_program_fused_jit = ExperimentJit(_program_fused, static_argnums=(0, 1, 2))
_COMPILED: dict = {}


def _signature(tree) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return (treedef,) + tuple((np.shape(x), jnp.result_type(x)) for x in leaves)


def free_memory_bytes(device) -> int | None:
    """Free memory of ``device`` (bytes): the allocator's limit minus use on accelerators, the
    host's available memory shared by its CPU devices on CPU; None when unknown."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    n_cpu = max(1, len(jax.local_devices(backend="cpu")))
                    return int(line.split()[1]) * 1024 // n_cpu
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


class Runner:
    """The compiled chunk program for one experiment, spec, chunk size and device set.

    ``chunk`` is rounded up to a multiple of ``group`` (default ``GROUP`` of the platform) ×
    the device count; padding fills the last groups (computed and dropped; a group of padding
    only is skipped). ``compile_s`` is the compile time (≈ 0 when this process has compiled
    the same program before); ``bytes_per_chunk`` is XLA's estimate of the device memory one
    chunk needs (None if unknown). example_args: (gains, amplitudes, plant_params,
    nominal_params, key), arrays of the experiment's dtype (``_as_arrays``), for the shapes.
    """

    def __init__(
        self,
        exp: Experiment,
        spec: MonteCarloSpec,
        example_args: tuple,
        *,
        chunk: int,
        devices=None,
        group: int | None = None,
        backend: str = "auto",
    ):
        self.exp = run_experiment(exp, spec)
        self.spec = _as_arrays(spec, self.exp.dtype)
        self.mesh = mesh_for(devices)
        self.n_devices = self.mesh.devices.size
        self.group = group or default_group(self.mesh.devices.flat[0])
        unit = self.group * self.n_devices
        self.chunk = -(-chunk // unit) * unit
        self._sharding = NamedSharding(self.mesh, P(AXIS))
        idx = jax.ShapeDtypeStruct((self.chunk,), jnp.int32, sharding=self._sharding)
        args = (self.spec, *example_args)
        _, amps, p0, n0, key0 = example_args
        dist_shape = jax.eval_shape(  # the disturbance's shapes, for what the backends support
            lambda k: sample_one(self.spec, sample_key(k, 0), p0, n0, amps, jnp.dtype(exp.dtype))[
                2
            ],
            key0,
        )
        self.choice = choose(self.exp, dist_shape, self.chunk, backend=backend)
        program = _program_fused_jit if self.choice.backend == "fused" else _program_jit
        cache_key = (self.exp, self.mesh, self.group, self.chunk, _signature(args), program)
        t0 = time.perf_counter()
        if cache_key not in _COMPILED:
            lowered = program.lower(self.exp, self.mesh, self.group, *args, idx)
            _COMPILED[cache_key] = lowered.compile()
        self.compile_s = time.perf_counter() - t0
        self._compiled = _COMPILED[cache_key]
        self.bytes_per_chunk = _memory(self._compiled)

    def __call__(self, gains, amplitudes, plant_params, nominal_params, key, indices) -> Batch:
        """Run the samples ``indices`` (at most ``chunk`` of them); returns host NumPy."""
        indices = np.asarray(indices, dtype=np.int64)
        m = indices.size
        if not 0 < m <= self.chunk:
            raise ValueError(f"{m} indices for a chunk of {self.chunk}")
        padded = np.concatenate([indices, np.full(self.chunk - m, -1)]).astype(np.int32)
        if self._sharding.is_fully_addressable:
            idx = jax.device_put(padded, self._sharding)
        else:  # a mesh over several processes: each gives its own devices' indices
            idx = jax.make_array_from_callback(padded.shape, self._sharding, lambda s: padded[s])
        args = (self.spec, gains, amplitudes, plant_params, nominal_params, key, idx)
        out = self._compiled(*args)
        if not self._sharding.is_fully_addressable:  # every process gets every sample's result
            out = _replicate(out, self.mesh)
        metrics, diverged = jax.device_get(out)
        metrics = Metrics(*(np.asarray(x)[:m] for x in metrics))
        return Batch(metrics, np.asarray(diverged)[:m], indices)


def _replicate(tree, mesh: Mesh):
    """``tree`` (arrays sharded over a mesh of several processes) gathered onto every device."""
    return jax.jit(_identity, out_shardings=NamedSharding(mesh, P()))(tree)


def _identity(x):
    return x


def _memory(compiled) -> int | None:
    try:
        mem = compiled.memory_analysis()
    except (NotImplementedError, RuntimeError, AttributeError):
        return None
    if mem is None:
        return None
    parts = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes")
    return int(sum(getattr(mem, a, 0) or 0 for a in parts))


def default_group(device) -> int:
    """``GROUP`` of the device's platform."""
    return GROUP.get(device.platform, GROUP["gpu"])


def default_chunk(n_samples: int, devices=None) -> int:
    """Samples per chunk when none is given: ``PER_DEVICE_CHUNK`` per device, at most n_samples
    (then rounded up to whole groups per device); ``make_runner`` shrinks it to fit memory."""
    devs = jax.devices() if devices is None else list(devices)
    per = PER_DEVICE_CHUNK.get(devs[0].platform, PER_DEVICE_CHUNK["gpu"])
    return max(1, min(n_samples, per * len(devs)))


def make_runner(
    exp: Experiment,
    spec: MonteCarloSpec,
    gains: Gains,
    plant_params,
    nominal_params,
    *,
    n_samples: int,
    chunk: int | None = None,
    seed: int = 0,
    devices=None,
    group: int | None = None,
    backend: str = "auto",
) -> Runner:
    """Compile the chunk program. chunk: samples per chunk, or None to derive it from
    ``default_chunk`` and the free device memory (XLA's own estimate of the compiled program's
    memory, shrunk to ``MEMORY_FRACTION`` of the free memory when above it). group: samples
    vmapped together (default ``GROUP``); results do not depend on chunk, but they do on group
    (in the last bits), so compare runs made with the same group."""
    if n_samples < 1:
        raise ValueError(f"n_samples = {n_samples}; give at least 1 sample")
    if chunk is not None and not 1 <= chunk <= n_samples:
        raise ValueError(f"chunk = {chunk} must be between 1 and the {n_samples} samples")
    args = (gains, Amplitudes(), plant_params, nominal_params, jax.random.key(seed))
    args = _as_arrays(args, exp.dtype)
    given = chunk is not None
    chunk_ = chunk or default_chunk(n_samples, devices)
    runner = Runner(exp, spec, args, chunk=chunk_, devices=devices, group=group, backend=backend)
    if given or runner.bytes_per_chunk is None:
        return runner
    mine = [d for d in runner.mesh.devices.flat if d.process_index == jax.process_index()]
    free = free_memory_bytes(mine[0])
    if runner.mesh.is_multi_process:  # one chunk size for all processes: the least free memory
        from smrlc_jax.distributed import gather_rows

        free = gather_rows(np.array([-1 if free is None else free], np.int64))[:, 0]
        free = None if (free < 0).any() else int(free.min())
    budget = None if free is None else MEMORY_FRACTION * free  # both per device
    if budget is not None and runner.bytes_per_chunk > budget:
        unit = runner.group * runner.n_devices
        fit = int(runner.chunk * budget / runner.bytes_per_chunk) // unit * unit
        runner = Runner(
            exp, spec, args, chunk=max(unit, fit), devices=devices, group=group, backend=backend
        )
    return runner


def _as_arrays(tree, dtype):
    def conv(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return x
        return jnp.asarray(x, dtype)

    return jax.tree_util.tree_map(conv, tree)


def chunk_bounds(n_samples: int, chunk: int, start: int = 0) -> list[tuple[int, int]]:
    """[(first, stop), ...] index ranges of the chunks covering start..start+n_samples−1."""
    return [(a, min(a + chunk, start + n_samples)) for a in range(start, start + n_samples, chunk)]


def iter_chunks(
    runner: Runner,
    gains: Gains,
    plant_params,
    nominal_params,
    *,
    n_samples: int,
    seed: int = 0,
    amplitudes: Amplitudes | None = None,
    skip: Callable[[int], bool] | None = None,
) -> Iterator[tuple[int, Batch]]:
    """Yield (chunk number, ``Batch``) for each chunk of samples 0..n_samples−1, skipping the
    chunks for which ``skip(number)`` is true (a resumed run)."""
    dtype = runner.exp.dtype
    args = _as_arrays((gains, amplitudes or Amplitudes(), plant_params, nominal_params), dtype)
    key = jax.random.key(seed)
    for c, (a, b) in enumerate(chunk_bounds(n_samples, runner.chunk)):
        if skip is not None and skip(c):
            continue
        yield c, interrupt.call(runner, *args, key, np.arange(a, b))  # Ctrl-C answered at once


def concatenate(batches: list[Batch]) -> Batch:
    """One ``Batch`` from several, in the order given."""
    metrics = Metrics(*(np.concatenate(x) for x in zip(*(b.metrics for b in batches), strict=True)))
    return Batch(
        metrics,
        np.concatenate([b.diverged for b in batches]),
        np.concatenate([b.index for b in batches]),
    )


def run_batch(
    exp: Experiment,
    gains: Gains,
    plant_params,
    nominal_params,
    spec: MonteCarloSpec,
    *,
    n_samples: int,
    seed: int = 0,
    chunk: int | None = None,
    amplitudes: Amplitudes | None = None,
    devices=None,
    group: int | None = None,
    on_chunk: Callable[[int, int, Batch], None] | None = None,
    backend: str = "auto",
) -> Batch:
    """Monte-Carlo batch: samples 0..n_samples−1 of ``spec`` around the given parameters.

    Sample i draws from ``fold_in(jax.random.key(seed), i)``; the result does not depend on
    ``chunk`` (default: derived from device memory) or on the devices (default: all). gains:
    ``Gains`` (n,) each; plant_params / nominal_params: the base true plant and nominal model;
    amplitudes: ``Amplitudes`` multipliers (default 1). on_chunk(number, n_chunks, batch) is
    called after each chunk. Returns a ``Batch`` of n_samples in index order.
    """
    runner = make_runner(
        exp, spec, gains, plant_params, nominal_params,
        n_samples=n_samples, chunk=chunk, seed=seed, devices=devices, group=group,
        backend=backend,
    )  # fmt: skip
    n_chunks = len(chunk_bounds(n_samples, runner.chunk))
    out = []
    for c, batch in iter_chunks(
        runner, gains, plant_params, nominal_params,
        n_samples=n_samples, seed=seed, amplitudes=amplitudes,
    ):  # fmt: skip
        out.append(batch)
        if on_chunk is not None:
            on_chunk(c, n_chunks, batch)
    return concatenate(out)

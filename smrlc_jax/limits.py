"""What a command will cost before it starts: memory against what the host has, and time.

``smrlc simulate --periods 1000000000`` used to run for 88 s and die by the kernel's
out-of-memory killer without a word. The estimates here are made from the Experiment alone,
before any compute; a command refuses (exit 2) what cannot fit in the available memory, with
the estimate and a size that fits, and shows its progress when it will take more than
``PROGRESS_AFTER_S``.

Memory (bytes): what grows with the periods (P) and the steps per period (S); fixed costs (the
JAX runtime, compiled programs: a few hundred MiB) are ``BASE_BYTES``.

- per period, ``PERIOD_BYTES_PER_VALUE`` bytes for each of the 4n + 1 per-period metrics
  (``sim.Metrics``): the device array, its host copy in float64, the Python floats and lists
  of the JSON record and the JSON text itself (measured: see ``PERIOD_BYTES_PER_VALUE``);
- with a full-rate trace (``Experiment.trace``), P × S × n × 5 signals, on the device and once
  more on the host (``jax.device_get``), and in ``reproduce`` twice more (its float64 signals).

Time: steps (P × S per run) over the single-rollout rate in ``STEPS_PER_S`` (the analytic
plants' figure of benchmarks/RESULTS.md, at 4 integrator substeps per Δt, scaled by the
substeps, and by the share of the cores left by the load average), plus ``COMPILE_S``. Where
that says more than ``PROGRESS_AFTER_S``, ``expected_seconds`` measures one period instead.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

PERIOD_BYTES_PER_VALUE = 300
"""Peak host bytes per per-period metric value in ``smrlc simulate``: the device result, its
float64 copy, Python floats and lists (``results._jsonable``), the indented JSON text and the
printed table. Measured on the CPU with conftest's small circle (13 values a period, float32,
no figures): ru_maxrss 325 MB at 2 000 periods, 388 MB at 20 000, i.e. 3.6 kB a period, 280 B a
value; rounded up."""

BASE_BYTES = 400 * 2**20
"""The JAX runtime and compiled programs of one ``smrlc`` process (ru_maxrss of a 2-period
``smrlc simulate`` on the CPU: 313 MB), rounded up."""

REPRODUCE_TRACE_COPIES = 4
"""Trace-sized arrays per run at ``smrlc reproduce``'s peak: measured ru_maxrss 1.11 GB for 40
periods of the ten base runs (≈ 20 MB a period against 11.4 MB of device and host trace, i.e.
≈ 3.4 copies), rounded up."""

MEMORY_FRACTION = 0.8
"""Share of the available memory that a command may plan to use."""

STEPS_PER_S = {"cpu": 5.0e6, "gpu": 1.5e5}
"""Single-rollout Δt-steps per second, analytic plants, 4 substeps: benchmarks/RESULTS.md (CPU
4.99·10⁶, 2-core EPYC, small-loop flag; H100 1.51·10⁵, latency-bound). None known for MJX plants
(their rate depends on the model: no time estimate)."""

COMPILE_S = {"cpu": 2.0, "gpu": 4.0}
"""Compile time of one simulation program, analytic plants (benchmarks/RESULTS.md: 0.8-1.2 s on
an idle CPU, 3.9 s on the H100; rounded up)."""

PROGRESS_AFTER_S = 5.0
"""Show progress (and the estimate) for computations expected to take longer than this."""


class TooLarge(ValueError):
    """The estimate exceeds the available memory; the message says by how much and what fits."""


def available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux), else free physical pages (os.sysconf), else None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def _itemsize(dtype: str) -> int:
    return 8 if dtype == "float64" else 4


def _is_mjx(plant) -> bool:
    fn = getattr(plant, "mass_matrix", None)
    return "mjx" in (getattr(fn, "__module__", "") or "")


def cpu_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS tells it), at least 1."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _cpu_share() -> float:
    """The share of a core this process can expect: 1 on an idle machine, cores / load when
    the 1-minute load average exceeds the cores (the CPU rates are for an idle machine)."""
    try:
        load = os.getloadavg()[0]
    except (OSError, AttributeError):
        return 1.0
    cores = cpu_cores()
    return min(1.0, cores / load) if load > 0 else 1.0


@dataclass(frozen=True)
class Estimate:
    """Cost of a run: bytes (peak, fixed costs included), per_period (bytes that each period
    adds), seconds (None when no rate is known), steps (Δt-steps in all), parts (bytes by
    item, for the message)."""

    bytes: float
    per_period: float
    seconds: float | None
    steps: int
    parts: dict


def simulation(
    exp, runs: int = 1, *, host_record: bool = True, trace_copies: int = 2, platform: str = "cpu"
) -> Estimate:
    """Estimate for ``runs`` simulations of ``exp`` (a ``sim.Experiment``), run one after the
    other or vmapped; host_record: their per-period record is turned into JSON (``simulate``);
    trace_copies: how many trace-sized arrays a run holds at its peak (2: the device's and the
    host's; ``reproduce`` also derives float64 signals from it: ``REPRODUCE_TRACE_COPIES``).
    platform: 'cpu' or 'gpu' (the rate and compile time)."""
    from smrlc_jax.trajectory import steps_per_period

    S = steps_per_period(exp.T, exp.dt)
    n = exp.plant.n_dof
    size = _itemsize(exp.dtype)
    values = 4 * n + 1
    per_value = PERIOD_BYTES_PER_VALUE if host_record else 2 * size + 8
    metrics = runs * values * per_value
    trace = runs * S * n * 5 * size * trace_copies if exp.trace else 0
    per_period = metrics + trace
    steps = runs * exp.periods * S
    rate = None if _is_mjx(exp.plant) else STEPS_PER_S.get(platform, STEPS_PER_S["gpu"])
    seconds = None
    if rate is not None:
        rate *= 4 / max(1, exp.substeps) * (_cpu_share() if platform == "cpu" else 1.0)
        seconds = steps / rate + COMPILE_S.get(platform, COMPILE_S["gpu"])
    parts = {"per-period metrics and their record": metrics * exp.periods}
    if trace:
        parts["full-rate trace (device and host)"] = trace * exp.periods
    return Estimate(BASE_BYTES + per_period * exp.periods, per_period, seconds, steps, parts)


def periods_that_fit(est: Estimate, available: int) -> int:
    """The most periods whose estimate stays within ``MEMORY_FRACTION`` of ``available``."""
    room = MEMORY_FRACTION * available - BASE_BYTES
    return max(0, math.floor(room / est.per_period)) if est.per_period > 0 else 0


def check_fits(est: Estimate, *, what: str, periods: int, flag: str = "--periods") -> None:
    """Raise ``TooLarge`` when ``est`` exceeds ``MEMORY_FRACTION`` of the available memory (no
    check where the OS does not tell it). what: the run, for the message."""
    avail = available_bytes()
    if avail is None or est.bytes <= MEMORY_FRACTION * avail:
        return
    fit = periods_that_fit(est, avail)
    parts = ", ".join(f"{k} {format_bytes(v)}" for k, v in est.parts.items())
    hint = f"give at most {flag} {fit}" if fit >= 1 else "not even one period fits: free memory"
    raise TooLarge(
        f"{what} with {periods} periods needs about {format_bytes(est.bytes)} of memory "
        f"({parts}, runtime {format_bytes(BASE_BYTES)}), and {format_bytes(avail)} are "
        f"available (MemAvailable); {hint}"
    )


def expected_seconds(exp, est: Estimate, run) -> float | None:
    """Seconds ``run(exp)`` will take: the benchmark estimate when it is short (or None), else
    measured: ``run`` on one period (compiled first, through ``interrupt.call``), times the
    periods, plus the compile time. run: Experiment -> result, blocking."""
    import dataclasses
    import time

    from smrlc_jax import interrupt

    if est.seconds is not None and est.seconds <= PROGRESS_AFTER_S:
        return est.seconds
    one = dataclasses.replace(exp, periods=1)
    t0 = time.perf_counter()
    interrupt.call(run, one)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    interrupt.call(run, one)
    period_s = time.perf_counter() - t0
    return period_s * exp.periods + compile_s


def combine(estimates: list[Estimate]) -> Estimate:
    """One estimate for runs that are all held at once (the same periods each): bytes and steps
    add, the runtime counted once; seconds: their sum (run one after the other)."""
    per = sum(e.per_period for e in estimates)
    grown = sum(e.bytes - BASE_BYTES for e in estimates)
    parts: dict = {}
    for e in estimates:
        for k, v in e.parts.items():
            parts[k] = parts.get(k, 0) + v
    secs = [e.seconds for e in estimates]
    seconds = None if any(x is None for x in secs) else sum(secs)
    return Estimate(BASE_BYTES + grown, per, seconds, sum(e.steps for e in estimates), parts)


SWEEP_COPIES = 4
"""Copies of the per-sample metrics that ``smrlc sweep`` holds at its peak: the chunks' batches,
their concatenation per grid point, the stacked arrays of samples.npz and its compressed buffer
(counted from cli_sweep, not measured); plus one float64 copy for the statistics."""


def sweep(exp, samples: int, points: int) -> tuple[float, float]:
    """(peak host bytes, bytes per sample over every grid point) of a sweep's results: every
    sample keeps P × (4n + 1) metrics (``sim.Metrics``), its flag and index, ``SWEEP_COPIES``
    times, plus a float64 copy; the chunk's device memory is sized by XLA apart."""
    n = exp.plant.n_dof
    values = exp.periods * (4 * n + 1)
    per_sample = points * (values * (SWEEP_COPIES * _itemsize(exp.dtype) + 8) + 9 * SWEEP_COPIES)
    return BASE_BYTES + per_sample * samples, per_sample


def _fit(need: float, per: float, avail: int | None) -> int | None:
    """None when ``need`` fits in ``MEMORY_FRACTION`` of ``avail`` (or nothing is known), else
    how many of the items costing ``per`` bytes each fit beside ``BASE_BYTES``."""
    if avail is None or need <= MEMORY_FRACTION * avail:
        return None
    return max(0, math.floor((MEMORY_FRACTION * avail - BASE_BYTES) / per))


def check_sweep(exp, samples: int, points: int) -> None:
    """Raise ``TooLarge`` when a sweep's results cannot fit in ``MEMORY_FRACTION`` of the
    available memory, with the --samples that fit."""
    need, per_sample = sweep(exp, samples, points)
    avail = available_bytes()
    fit = _fit(need, per_sample, avail)
    if fit is None:
        return
    raise TooLarge(
        f"{samples} samples × {points} grid point(s) of {exp.periods} periods need about "
        f"{format_bytes(need)} of memory for their results, and {format_bytes(avail)} are "
        f"available (MemAvailable); give at most --samples {fit} (or fewer grid points or "
        "periods)"
    )


def device_bytes() -> int | None:
    """Free memory of JAX's first device: its allocator's limit less what is in use (GPU), else
    the host's available memory (CPU)."""
    import jax

    dev = jax.local_devices()[0]
    if dev.platform != "cpu":
        try:
            stats = dev.memory_stats() or {}
            if "bytes_limit" in stats:
                return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
        except Exception:  # noqa: BLE001 - a backend without memory statistics
            return None
    return available_bytes()


FUSED_GRADIENT_COPIES = 2
"""Copies of the forward kernel's outputs (metrics, coefficients) the reverse pass holds at once:
the outputs and their cotangents."""


def fused_gradient(exp, batch: int, torque_stats: bool, block_size: int = 128) -> tuple[int, int]:
    """(device bytes, bytes per rollout) of a value and gradient through the fused kernel: the
    reverse pass's checkpoints, replay buffers and stores (``fused_adjoint.memory_per_rollout``)
    and the forward's outputs with their cotangents, for the batch padded to the block size."""
    from smrlc_jax.fused_adjoint import memory_per_rollout
    from smrlc_jax.fused_kernel import coefficients_per_joint

    n = exp.plant.n_dof
    M = coefficients_per_joint(exp)
    rows = 4 * n + 1 + (2 * n if torque_stats else 0)
    outputs = exp.periods * rows + n * M + 2 * n
    per = (memory_per_rollout(exp, torque_stats) + FUSED_GRADIENT_COPIES * outputs) * _itemsize(
        exp.dtype
    )
    padded = -(-batch // block_size) * block_size
    return BASE_BYTES + per * padded, per


def check_fused_gradient(exp, batch: int, torque_stats: bool) -> None:
    """Raise ``TooLarge`` when the fused gradient of ``batch`` rollouts cannot fit in
    ``MEMORY_FRACTION`` of the device's free memory, with the training batch that fits."""
    need, per = fused_gradient(exp, batch, torque_stats)
    avail = device_bytes()
    fit = _fit(need, per, avail)
    if fit is None:
        return
    raise TooLarge(
        f"the gradient through the fused kernel of {batch} samples × {exp.periods} periods needs "
        f"about {format_bytes(need)} of device memory ({format_bytes(per)} per sample: "
        f"checkpoints per period and replay buffers), and {format_bytes(avail)} are free; give "
        f"at most [tune.batch].train = {fit} (or fewer train_periods, or gradient = 'forward')"
    )

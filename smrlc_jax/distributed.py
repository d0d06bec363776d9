"""Several processes, one sweep: ``jax.distributed`` settings, start-up and agreement.

Every process runs the same command (same code, config, samples and seed) with its own process
id; ``jax.distributed.initialize`` connects them through a coordinator that process 0 runs on
the given port, and ``jax.devices()`` then lists the devices of all processes. The Monte-Carlo
program (``montecarlo``) is SPMD over the 1-D mesh of those devices: each process computes the
samples of its own devices, and the results of each chunk are gathered onto every process.
Process 0 alone writes files. A sample's result depends on its index, the seed and the group
size only, so a run over N processes gives the same bits as a run on one (tested with local
processes on one host; hosts with other CPUs may round differently, see ``montecarlo.GROUP``).

Settings come from the flags, else from the environment (``JAX_COORDINATOR_ADDRESS``, which
JAX reads too, and ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` in its naming), else from JAX's
own cluster detection (SLURM, Open MPI), and are checked before anything starts. A coordinator
that cannot be reached, or processes that do not all arrive, end the start-up after
``timeout_s`` with one line saying which (JAX itself would abort the process with a C++ stack
trace, later). An error in one process after the start (a bad config, an existing output) is
shared through ``agree`` so that every process stops with it instead of waiting for the others
in a collective. JAX's preemption service catches SIGTERM (a scheduler's time limit, or
``scancel``); ``preempted`` tells every process at the same chunk that it is time to stop, and
``stop_on_interrupt`` sends Ctrl-C the same way.
"""

from __future__ import annotations

import errno
import itertools
import os
import socket
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from smrlc_jax.results import OutputExistsError
from smrlc_jax.validate import ConfigError

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"

DEFAULT_TIMEOUT_S = 300.0
"""Seconds the start-up waits for every process (JAX's own default)."""

SHUTDOWN_TIMEOUT_S = 60
"""Seconds a process that ends waits at JAX's exit barrier for the others (JAX: 300)."""

T = TypeVar("T")


class PeerError(RuntimeError):
    """Another process failed with an internal error (its own log has the traceback)."""


@dataclass(frozen=True)
class Settings:
    """Where the coordinator is (HOST:PORT), how many processes there are and which one this
    is; ``sources`` names where each value came from (a flag, an environment variable or the
    cluster, as JAX detects it), for messages and provenance."""

    coordinator: str
    num_processes: int
    process_id: int
    timeout_s: float
    sources: dict


def _whole(where: str, v, lo: int) -> int:
    if isinstance(v, str):
        try:
            v = int(v.strip())
        except ValueError:
            raise ConfigError(f"{where} = {v!r} must be a whole number") from None
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{where} = {v!r} must be a whole number")
    if v < lo:
        raise ConfigError(f"{where} = {v} must be ≥ {lo}")
    return v


def split_address(address: str, where: str = "--coordinator") -> tuple[str, int]:
    """(host, port) of ``HOST:PORT`` (an IPv6 host in brackets); ConfigError when malformed."""
    host, sep, port = str(address).rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    ok = sep and host and port.isdigit() and 1 <= int(port) <= 65535
    if not ok:
        raise ConfigError(
            f"{where} = {address!r} must be HOST:PORT with a port from 1 to 65535 "
            "(e.g. 10.0.0.1:4321, process 0's host)"
        )
    return host, int(port)


def _detected(coordinator, num_processes, process_id, timeout_s) -> tuple[tuple, str | None]:
    """JAX's cluster detection (SLURM, Open MPI, ...) for the values not given; the values and
    the cluster's name (None when no cluster is detected)."""
    try:
        from jax._src import clusters  # JAX's own detection; private, so guarded

        env = next(
            (c for c in clusters.ClusterEnv._cluster_types
             if not c.opt_in_only_method and c.is_env_present()),
            None,
        )  # fmt: skip
        if env is None:
            return (coordinator, num_processes, process_id), None
        got = clusters.ClusterEnv.auto_detect_unset_distributed_params(
            coordinator, num_processes, process_id, None, None, int(timeout_s)
        )
        return tuple(got[:3]), env.name or env.__name__
    except Exception:  # noqa: BLE001 - detection is a convenience; the flags are the contract
        return (coordinator, num_processes, process_id), None


def resolve(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    timeout_s: float | None = None,
    environ=None,
) -> Settings:
    """The settings from the flags given, else the environment, else the cluster; checked
    (ConfigError, before anything starts)."""
    env = os.environ if environ is None else environ
    sources = {}
    values = {}
    for key, given, flag, var in (
        ("coordinator", coordinator, "--coordinator", ENV_COORDINATOR),
        ("num_processes", num_processes, "--num-processes", ENV_NUM_PROCESSES),
        ("process_id", process_id, "--process-id", ENV_PROCESS_ID),
    ):
        if given is not None:
            values[key], sources[key] = given, flag
        elif env.get(var, "").strip():
            values[key], sources[key] = env[var].strip(), var
        else:
            values[key] = None
    if timeout_s is None:
        timeout_s = DEFAULT_TIMEOUT_S
    elif not np.isfinite(timeout_s) or timeout_s <= 0:
        raise ConfigError(f"--distributed-timeout = {timeout_s:g} must be > 0 (seconds)")
    if values["num_processes"] is not None:
        values["num_processes"] = _whole(sources["num_processes"], values["num_processes"], 1)
    if values["process_id"] is not None:
        values["process_id"] = _whole(sources["process_id"], values["process_id"], 0)
    if values["coordinator"] is not None:
        split_address(values["coordinator"], sources["coordinator"])
    if None in values.values():
        missing = [k for k, v in values.items() if v is None]
        got, cluster = _detected(
            values["coordinator"], values["num_processes"], values["process_id"], timeout_s
        )
        for k, v in zip(("coordinator", "num_processes", "process_id"), got, strict=True):
            if k in missing and v is not None:
                values[k], sources[k] = v, f"the {cluster} environment"
    missing = [k for k, v in values.items() if v is None]
    if missing:
        hints = {
            "coordinator": f"--coordinator HOST:PORT (or {ENV_COORDINATOR})",
            "num_processes": f"--num-processes N (or {ENV_NUM_PROCESSES})",
            "process_id": f"--process-id I (or {ENV_PROCESS_ID})",
        }
        raise ConfigError(
            f"--distributed needs {', '.join(hints[k] for k in missing)}; "
            "under SLURM or Open MPI JAX finds them itself"
        )
    n, i = values["num_processes"], values["process_id"]
    if i >= n:
        raise ConfigError(
            f"{sources['process_id']} = {i} is out of range for {n} process(es) "
            f"({sources['num_processes']} = {n}): give 0 to {n - 1}"
        )
    split_address(values["coordinator"], sources["coordinator"])
    return Settings(values["coordinator"], n, i, float(timeout_s), sources)


# --- start-up --------------------------------------------------------------------------------


def _reachable(address: str) -> bool:
    host, port = split_address(address)
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False


def timeout_message(s: Settings) -> str:
    """What went wrong when the start-up did not finish within ``s.timeout_s``."""
    n, t = s.num_processes, f"{s.timeout_s:g} s"
    src = s.sources["num_processes"]
    given = f"{src} {n}" if src.startswith("--") else f"{src}={n}"
    started = (
        f"check that {n} processes were started, each with {given} "
        f"and its own process id from 0 to {n - 1}"
    )
    if s.process_id == 0:
        _, port = split_address(s.coordinator)
        return (
            f"process 0 waited {t} for all {n} processes to connect to its coordinator on port "
            f"{port}: {started}, and that they can reach this host on that port "
            "(--distributed-timeout gives late starters more time)"
        )
    if not _reachable(s.coordinator):
        return (
            f"could not reach the coordinator at {s.coordinator} within {t}: start process 0 "
            "on that host (it listens on that port), and check the address and that no "
            "firewall blocks the port"
        )
    return f"reached the coordinator at {s.coordinator}, but not all {n} processes connected within {t}: {started}"


def initialize(s: Settings, prog: str = "smrlc sweep") -> None:
    """Start ``jax.distributed`` (before any JAX computation) and check that every process
    sees the same number of processes. A start-up that does not finish within ``s.timeout_s``
    prints ``timeout_message`` as ``<prog>: error: ...`` and exits with status 2."""
    import jax

    if jax.distributed.is_initialized():  # a second command in one process (tests, notebooks)
        if (jax.process_count(), jax.process_index()) != (s.num_processes, s.process_id):
            raise ConfigError(
                f"jax.distributed already runs this process as {jax.process_index()} of "
                f"{jax.process_count()}, not {s.process_id} of {s.num_processes}"
            )
        return
    if not jax.config.jax_cpu_collectives_implementation:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    done = threading.Event()

    def watchdog():
        if not done.wait(s.timeout_s):
            print(f"{prog}: error: {timeout_message(s)}", file=sys.stderr, flush=True)
            os._exit(2)  # JAX's connect cannot be interrupted; its own end is an abort

    threading.Thread(target=watchdog, name="smrlc-distributed-start", daemon=True).start()
    try:
        jax.distributed.initialize(
            s.coordinator,
            s.num_processes,
            s.process_id,
            initialization_timeout=int(2 * s.timeout_s) + 30,  # the watchdog ends it first
            shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S,
        )
        jax.devices()  # the backend's start exchanges the topology: part of the start-up
    except (ValueError, TypeError) as err:  # JAX's own checks of detected values
        raise ConfigError(f"jax.distributed: {err}") from None
    finally:
        done.set()
    err = None
    if jax.process_count() != s.num_processes:
        err = ConfigError(
            f"{s.sources['num_processes']} = {s.num_processes} in process {s.process_id}, but "
            f"the coordinator at {s.coordinator} was started by process 0 for "
            f"{jax.process_count()}: give every process the same number of processes"
        )
    agree(err)


_STEP = itertools.count()


def preempted() -> bool:
    """Whether to stop here because JAX's preemption service caught a SIGTERM in some process
    (SLURM's time limit, ``scancel``): then every process returns True at the same call, a
    step that all of them reach. Call it at the same points in every process."""
    from jax.experimental import multihost_utils

    try:
        return bool(multihost_utils.reached_preemption_sync_point(next(_STEP)))
    except RuntimeError:  # the preemption service is off (jax_enable_preemption_service)
        return False


_SIGINT = {"seen": False}


def stop_on_interrupt() -> Callable[[], None]:
    """Make Ctrl-C (SIGINT, in any of the processes) a stop of every process after one same
    chunk: the first SIGINT is handed to JAX's preemption service as a SIGTERM (``preempted``);
    a second one interrupts at once. Returns the function that puts the old handler back. Does
    nothing where SIGINT is ignored or handled by someone else, or the service is off."""
    import signal

    import jax

    old = signal.getsignal(signal.SIGINT)
    usable = (
        jax.config.jax_enable_preemption_service
        and threading.current_thread() is threading.main_thread()
        and old is signal.default_int_handler
    )
    if not usable:
        return lambda: None

    def handler(signum, frame):
        _SIGINT["seen"] = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
        os.kill(os.getpid(), signal.SIGTERM)

    signal.signal(signal.SIGINT, handler)
    return lambda: signal.signal(signal.SIGINT, old)


def interrupted() -> bool:
    """Whether this process got the Ctrl-C that ``stop_on_interrupt`` turned into a stop."""
    return _SIGINT["seen"]


def is_leader() -> bool:
    """Whether this is process 0 (the one that writes), or the only process."""
    import jax

    return jax.process_index() == 0


# --- between processes -----------------------------------------------------------------------


def gather_rows(x) -> np.ndarray:
    """Every process's array ``x`` (same shape and dtype everywhere), stacked in process order:
    (processes, *x.shape). One device per process takes part, so the processes may have
    different numbers of devices."""
    import jax
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    x = np.asarray(x)
    n = jax.process_count()
    if n == 1:
        return x[None]
    firsts = {}
    for d in jax.devices():
        firsts.setdefault(d.process_index, d)
    devices = [firsts[p] for p in range(n)]
    mesh = Mesh(np.array(devices), ("processes",))
    mine = jax.device_put(x[None], devices[jax.process_index()])
    arr = jax.make_array_from_single_device_arrays(
        (n, *x.shape), NamedSharding(mesh, P("processes")), [mine]
    )
    out = jax.jit(_identity, out_shardings=NamedSharding(mesh, P()))(arr)
    return np.asarray(out.addressable_data(0))


def _identity(x):
    return x


def gather_bytes(data: bytes) -> list[bytes]:
    """Every process's ``data`` (any lengths), in process order."""
    lengths = gather_rows(np.array([len(data)], np.int64))[:, 0]
    size = -(-int(lengths.max()) // 4096) * 4096 or 4096  # few distinct shapes, few compiles
    row = np.zeros(size, np.uint8)
    row[: len(data)] = np.frombuffer(data, np.uint8)
    rows = gather_rows(row)
    return [rows[p, : int(k)].tobytes() for p, k in enumerate(lengths)]


def gather_text(text: str) -> list[str]:
    """Every process's ``text``, in process order."""
    return [b.decode("utf-8", "replace") for b in gather_bytes(text.encode())]


def broadcast_bytes(data: bytes | None) -> bytes:
    """Process 0's ``data`` on every process (the others pass None)."""
    return gather_bytes(data or b"")[0]


def _describe(err: BaseException) -> tuple[str, str]:
    """('input' or 'internal', the text that ``smrlc`` prints after 'error: ')."""
    if isinstance(err, ConfigError | OutputExistsError):
        return "input", str(err)
    if isinstance(err, PermissionError | IsADirectoryError | NotADirectoryError | FileExistsError):
        return "input", f"cannot write output: {err}"
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return "input", f"disk full while writing: {err}"
    if isinstance(err, OSError) and err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return "input", f"cannot write output: {err}"
    if type(err).__name__ == "UsageError":
        return "input", str(err)
    return "internal", f"internal error in process: {type(err).__name__}: {err}"


def agree(err: Exception | None) -> None:
    """Every process passes its own error (None when it has none); if any process has one,
    every process raises: its own error where it happened, elsewhere a ``ConfigError`` (bad
    input, exit 2) or ``PeerError`` (internal, exit 1) naming the first process that failed.
    A collective: every process must call it at the same point."""
    import jax

    if jax.process_count() == 1:
        if err is not None:
            raise err
        return
    text = "" if err is None else "\0".join(_describe(err))
    texts = gather_text(text)
    if err is not None:
        raise err
    for p, t in enumerate(texts):
        if t:
            kind, _, msg = t.partition("\0")
            cls = ConfigError if kind == "input" else PeerError
            raise cls(f"process {p} stopped: {msg}")


def agreed(fn: Callable[[], T]) -> T:
    """``fn()`` on every process, its errors shared as ``agree`` does."""
    try:
        out = fn()
    except Exception as err:  # noqa: BLE001 - shared with the others, then raised here
        agree(err)
        raise  # not reached: agree raises err
    agree(None)
    return out


def check_same(what: str, value: str, hint: str) -> None:
    """Raise ConfigError on every process unless every process has the same ``value``."""
    values = gather_text(value)
    for p, v in enumerate(values):
        if v != values[0]:
            raise ConfigError(
                f"process {p} runs another {what} than process 0 ({v} ≠ {values[0]}): {hint}"
            )


def provenance(s: Settings) -> dict:
    """Processes, their hosts and devices, for a results file (a collective)."""
    import platform

    import jax

    hosts = gather_text(platform.node())
    local = gather_rows(np.array([jax.local_device_count()], np.int64))[:, 0]
    return {
        "processes": jax.process_count(),
        "coordinator": s.coordinator,
        "sources": dict(s.sources),
        "hosts": hosts,
        "local_devices": [int(k) for k in local],
    }

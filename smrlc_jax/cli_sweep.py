"""``smrlc sweep``: a Monte-Carlo robustness sweep from a sweep config (``data/sweeps/``).

Writes into ``--out`` (default ``results/sweep/<name>``):

- ``samples.npz``: per-sample metrics, (*grid shape, samples, periods[, joints]) arrays, the
  ``diverged`` flags, the grid axes (``grid/<axis>``) and the sampled parameters
  (``plant/<name>``, ``nominal/<name>``, ``disturbance/<field>``). An npz because it is one
  file of named arrays that NumPy alone reads (``np.load``, no smrlc_jax needed); compressed
  (zlib) because it costs a fraction of a second and saves about 20 % (float32 metrics are
  noisy and shrink little: 2.5 MB instead of 3.1 MB for 4096 samples × 10 periods).
- ``summary.json``: samples, diverged, per-grid-point per-period statistics (mean, 5/50/95
  percentiles, max, each with n and diverged), the bound where ``[bound]`` is given; timings,
  host and versions only under ``provenance``, so two runs of one seed agree outside it.
- ``fan_chart.png``, ``histogram.png`` (of the grid point nearest the configured experiment)
  and ``heatmap.png`` (when the grid has two axes).

Finished chunks are kept in ``<out>/partial/`` while the sweep runs; after Ctrl-C, ``--resume``
continues from them.

``--distributed`` (with ``--coordinator``, ``--num-processes``, ``--process-id``, or JAX's
environment variables, or a SLURM job) runs one sweep over the devices of several processes
(``smrlc_jax.distributed``): every process computes its devices' share of each chunk, every
process receives the whole chunk, and process 0 alone writes ``--out`` (the same files as a
one-process run, the same numbers bit for bit) and the partial chunks; ``--resume`` works the
same way, from process 0's ``partial/``.
"""

from __future__ import annotations

import io
import json
import os
import re
import shlex
import sys
import time
from pathlib import Path

import numpy as np

PARTIAL = "partial"
STATE = "state.json"
_CHUNK_FILE = re.compile(r"^p(\d{4})_c(\d{5})\.npz$")


def add_arguments(p) -> None:
    p.add_argument(
        "--config", required=True, help="sweep TOML (e.g. data/sweeps/rtz_circle_mc.toml)"
    )
    p.add_argument("--samples", type=int, help="samples per grid point (overrides [sweep].samples)")
    p.add_argument("--seed", type=int, help="random seed (overrides [sweep].seed)")
    p.add_argument("--chunk", type=int, help="samples per compiled call (default: from memory)")
    p.add_argument("--out", help="output folder (default results/sweep/<name>)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    p.add_argument("--force", action="store_true", help="replace existing results in --out")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument(
        "--backend",
        choices=("auto", "xla", "fused"),
        default="auto",
        help="closed-loop backend: fused Pallas kernel, XLA scan, or auto (fused on a GPU when "
        "the experiment allows it; recorded in summary.json)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--cpu-devices",
        type=int,
        help="split the CPU into this many devices (default: one per core; "
        "ignored on GPU; the results do not depend on it)",
    )
    g = p.add_argument_group(
        "several processes (jax.distributed; docs/cluster.md)",
        "start the same command in every process, each with its own --process-id; "
        "process 0 writes the results",
    )
    g.add_argument(
        "--distributed",
        action="store_true",
        help="one sweep over the devices of all processes (implied by the three options below)",
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="process 0's host and a free port (default: $JAX_COORDINATOR_ADDRESS, or SLURM's)",
    )
    g.add_argument(
        "--num-processes",
        type=int,
        metavar="N",
        help="how many processes (default: $JAX_NUM_PROCESSES, or SLURM's)",
    )
    g.add_argument(
        "--process-id",
        type=int,
        metavar="I",
        help="this process, 0 to N-1 (default: $JAX_PROCESS_ID, or SLURM's)",
    )
    g.add_argument(
        "--distributed-timeout",
        type=float,
        metavar="S",
        help="seconds to wait for all processes to connect (default 300)",
    )


def _distributed_settings(args):
    """The ``jax.distributed`` settings of a --distributed run (None otherwise), checked."""
    from smrlc_jax import distributed
    from smrlc_jax.config import ConfigError

    flags = (args.coordinator, args.num_processes, args.process_id)
    if not args.distributed and all(v is None for v in flags):
        if args.distributed_timeout is not None:
            raise ConfigError("--distributed-timeout needs --distributed")
        return None
    return distributed.resolve(*flags, timeout_s=args.distributed_timeout)


def _save_npz(path: Path, arrays: dict) -> None:
    from smrlc_jax.results import write_atomic

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_atomic(path, buf.getvalue())


def _batch_arrays(batch) -> dict:
    return {**batch.metrics._asdict(), "diverged": batch.diverged, "index": batch.index}


def _load_batch(path: Path):
    from smrlc_jax.montecarlo import Batch
    from smrlc_jax.sim import Metrics

    with np.load(path) as z:
        return Batch(Metrics(*(z[k] for k in Metrics._fields)), z["diverged"], z["index"])


def _resume_command(args, out: Path, dist=None) -> str:
    parts = ["smrlc", "sweep", "--config", args.config, "--out", str(out)]
    for flag in ("samples", "seed", "chunk", "cpu_devices"):
        v = getattr(args, flag)
        if v is not None:
            parts += [f"--{flag.replace('_', '-')}", str(v)]
    cmd = shlex.join(parts + ["--resume"])
    if dist is None:
        return cmd
    extra = ["--distributed"]
    for flag in ("coordinator", "num_processes"):
        v = getattr(args, flag)
        if v is not None:
            extra += [f"--{flag.replace('_', '-')}", str(v)]
    return (
        f"{cmd} {shlex.join(extra)}, in all {dist.num_processes} processes again "
        "(each with its own process id)"
    )


def _prepare_out(args, cfg, out: Path) -> dict | None:
    """Check the output folder; return the saved state when resuming."""
    from smrlc_jax.config import ConfigError
    from smrlc_jax.results import OutputExistsError, check_writable

    state_path = out / PARTIAL / STATE
    if args.resume:
        if not state_path.is_file():
            raise ConfigError(f"--resume: nothing to resume in {str(out)!r} (no {PARTIAL}/{STATE})")
        state = json.loads(state_path.read_text())
        if state.get("fingerprint") != cfg.fingerprint():
            raise ConfigError(
                f"--resume: the partial results in {str(out)!r} come from another config, "
                "sample count or seed; give the same ones, or a new --out (or --force)"
            )
        return state
    if state_path.is_file() and not args.force:
        raise OutputExistsError(
            f"{str(out)!r} holds an interrupted sweep; continue it with --resume, "
            "or pass --force to start again"
        )
    check_writable(out, force=args.force, is_dir=True)
    _clear_partial(out)
    return None


def _clear_partial(out: Path) -> None:
    part = out / PARTIAL
    if not part.is_dir():
        return
    for f in part.iterdir():
        if _CHUNK_FILE.match(f.name) or f.name == STATE:
            f.unlink()
    if not any(part.iterdir()):
        part.rmdir()


class _Progress:
    """The shared progress bar (``smrlc_jax.progress``) over chunks, with the sample rate."""

    def __init__(self, total: int, initial: int, quiet: bool):
        from smrlc_jax.progress import Progress

        self.bar = Progress(total, "sweep", "chunk", quiet=quiet, initial=initial)

    def update(self, samples_per_s: float) -> None:
        self.bar.update(1, f"{samples_per_s:.3g} samples/s")

    def close(self) -> None:
        self.bar.close()


def run(args) -> int:
    from smrlc_jax import interrupt
    from smrlc_jax.cli import use_cpu_cores
    from smrlc_jax.config import ConfigError

    if args.cpu_devices is not None and args.cpu_devices < 1:
        raise ConfigError(f"--cpu-devices = {args.cpu_devices} must be ≥ 1")
    dist = _distributed_settings(args)  # checked before anything starts
    if dist is not None:  # Ctrl-C goes through JAX's preemption service (stop_on_interrupt)
        interrupt.hand_over()
    use_cpu_cores(args.cpu_devices)
    if dist is not None:
        from smrlc_jax import distributed

        distributed.initialize(dist)
        shared = distributed.agreed  # an error in one process stops every process
    else:
        shared = lambda fn: fn()
    import jax

    from smrlc_jax import sweep
    from smrlc_jax.results import write_json

    leader = jax.process_index() == 0  # the process that writes (the only one without dist)

    def load():
        cfg = sweep.load(args.config, samples=args.samples, seed=args.seed, chunk=args.chunk)
        if cfg.base.experiment.dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        return cfg

    cfg = shared(load)
    shared(lambda: _check_memory(cfg))  # before any compute
    if dist is not None:
        from smrlc_jax import __version__

        distributed.check_same(
            "sweep (config, samples, seed or versions)",
            f"{cfg.fingerprint()} smrlc_jax {__version__} jax {jax.__version__}",
            "start every process with the same code, config, --samples and --seed",
        )
    out = Path(args.out or f"results/sweep/{cfg.name}")
    state = shared(lambda: _prepare_out(args, cfg, out) if leader else None)
    dist_info = None
    if dist is not None:
        sent = json.dumps(state).encode() if leader else None
        state = json.loads(distributed.broadcast_bytes(sent))  # process 0's partial results
        dist_info = distributed.provenance(dist)
    if state is not None and args.chunk is None and state.get("chunk_requested") is not None:
        cfg = sweep.load(
            args.config, samples=args.samples, seed=args.seed, chunk=state["chunk_requested"]
        )

    exp = cfg.base.experiment
    say = print if leader else (lambda *a, **k: None)
    say(
        f"{cfg.name}: {cfg.samples} samples × {len(cfg.points())} grid point(s) of "
        f"{exp.controller} on {exp.plant.name}, {exp.periods} periods of {exp.T} s "
        f"at dt = {exp.dt} s ({exp.dtype})"
    )
    t0 = time.perf_counter()
    try:
        runner = interrupt.call(
            sweep.make_runner, cfg, backend=args.backend
        )  # Ctrl-C: once compiled
    except ValueError as err:
        if "backend" not in str(err):
            raise
        from smrlc_jax.cli import UsageError

        raise UsageError(str(err)) from None
    compile_s = time.perf_counter() - t0
    dev = runner.mesh.devices.flat[0]
    procs = f" in {jax.process_count()} processes" if dist is not None else ""
    say(
        f"compiled in {compile_s:.1f} s; {runner.n_devices} {dev.platform} device(s){procs}, "
        f"chunk {runner.chunk} samples"
        + (f" (XLA: {_size(runner.bytes_per_chunk)} per chunk)" if runner.bytes_per_chunk else "")
    )
    note = chunk_note(cfg.chunk, "--chunk" if args.chunk is not None else "[sweep].chunk", runner)
    if leader and note:
        print(f"smrlc sweep: note: {note}", file=sys.stderr)
    if state is not None and state.get("chunk") != runner.chunk:
        raise ConfigError(
            f"--resume: the partial results used chunks of {state.get('chunk')} samples, this run "
            f"{runner.chunk} (another device count?); resume on the same devices or use --force"
        )
    part = out / PARTIAL
    n_chunks = sweep.n_chunks(cfg, runner)
    n_points = len(cfg.points())
    total = n_chunks * n_points
    saved = {"fingerprint": cfg.fingerprint(), "chunk": runner.chunk, "chunk_requested": cfg.chunk}
    shared(lambda: write_json(part / STATE, saved) if leader else None)
    chunk_file = lambda p, c: part / f"p{p:04d}_c{c:05d}.npz"
    have = np.array(
        [[leader and chunk_file(p, c).is_file() for c in range(n_chunks)] for p in range(n_points)]
    )
    if dist is not None:  # process 0's partial chunks, known to all
        have = np.frombuffer(distributed.broadcast_bytes(have.tobytes() if leader else None), bool)
        have = have.reshape(n_points, n_chunks)
    resumed = int(have.sum())
    if resumed:
        say(f"resuming: {resumed} of {total} chunks already done")

    def done(p, c):
        if not have[p, c]:
            return None
        if dist is None:
            return _load_batch(chunk_file(p, c))
        return _load_batch(io.BytesIO(_read_on_leader(chunk_file(p, c), leader)))

    progress = _Progress(total, resumed, args.quiet or not leader)
    timing = {"samples": 0, "run_s": 0.0, "t": time.perf_counter()}

    def on_chunk(p, c, batch):
        shared(lambda: _save_npz(chunk_file(p, c), _batch_arrays(batch)) if leader else None)
        now = time.perf_counter()
        timing["run_s"] += now - timing["t"]
        timing["t"] = now
        timing["samples"] += batch.index.size
        progress.update(timing["samples"] / max(timing["run_s"], 1e-9))
        if dist is not None and distributed.preempted():
            raise _Preempted
        interrupt.check()  # the chunk is kept: a Ctrl-C stops here

    restore = distributed.stop_on_interrupt() if dist is not None else (lambda: None)
    try:
        try:
            batches = sweep.run(cfg, runner, done=done, on_chunk=on_chunk)
        except jax.errors.JaxRuntimeError as err:
            if dist is None:
                raise
            _collective_failed(args, err)
        progress.close()
        if leader:
            finish = lambda: _finish(
                args, cfg, runner, batches, out, compile_s, timing, resumed, dist_info
            )
        else:
            finish = lambda: None
        shared(finish)
    except (KeyboardInterrupt, _Preempted) as stop:
        progress.close()
        why, code = "interrupted", 130
        if isinstance(stop, _Preempted) and not distributed.interrupted():
            why, code = "stopped by SIGTERM (or by Ctrl-C in another process)", 143
        if not leader:
            print(f"\nprocess {jax.process_index()}: {why}", file=sys.stderr)
            return code
        kept = sum(chunk_file(p, c).is_file() for p in range(n_points) for c in range(n_chunks))
        print(
            f"\n{why}: {kept} of {total} chunks done, kept in {part}/\n"
            f"resume with: {_resume_command(args, out, dist)}",
            file=sys.stderr,
        )
        return code
    finally:
        restore()
    if not leader:
        print(
            f"process {jax.process_index()} of {jax.process_count()}: done; "
            f"process 0 wrote the results ({out} on {dist_info['hosts'][0]})"
        )
    return 0


def _check_memory(cfg) -> None:
    from smrlc_jax import limits
    from smrlc_jax.cli import UsageError

    try:
        limits.check_sweep(cfg.base.experiment, cfg.samples, len(cfg.points()))
    except limits.TooLarge as err:
        raise UsageError(str(err)) from None


def chunk_note(requested: int | None, source: str, runner) -> str | None:
    """Why the chunk that was asked for (``--chunk`` or ``[sweep].chunk``) is not the one run,
    or None when it is (or none was asked for). runner: a ``montecarlo.Runner`` (its chunk,
    group and n_devices)."""
    if requested is None or requested == runner.chunk:
        return None
    return (
        f"{source} = {requested} runs as a chunk of {runner.chunk} samples: each of the "
        f"{runner.n_devices} device(s) computes whole groups of {runner.group} samples (fixed, "
        "so that a sample's result does not depend on the chunk or the device count), and a "
        "group costs as much with fewer real samples in it"
    )


def _collective_failed(args, err) -> None:
    """A collective failed (another process died): report it as ``smrlc`` reports an internal
    error and exit 1 at once, instead of waiting at JAX's exit barrier for a process that is
    gone (60 s, then JAX aborts)."""
    from smrlc_jax import cli, distributed

    try:
        raise distributed.PeerError(
            "a collective between the processes failed, most likely because another process "
            f"stopped (see its output): {err}"
        ) from err
    except distributed.PeerError as peer:
        code = cli._internal(args, peer)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class _Preempted(Exception):
    """JAX's preemption service caught a SIGTERM: every process stops after the same chunk."""


def _read_on_leader(path: Path, leader: bool) -> bytes:
    """The bytes of ``path`` on process 0, sent to every process (a collective)."""
    from smrlc_jax import distributed

    data, err = None, None
    if leader:
        try:
            data = path.read_bytes()
        except OSError as e:
            err, data = e, b""
    data = distributed.broadcast_bytes(data)
    if err is not None:
        raise err
    if not data:
        raise distributed.PeerError(f"process 0 could not read its partial chunk {path.name}")
    return data


def _finish(
    args, cfg, runner, batches, out: Path, compile_s, timing, resumed, dist_info=None
) -> None:
    """Write summary.json, samples.npz and the figures; drop the partial chunks."""
    from smrlc_jax import sweep
    from smrlc_jax.results import provenance, write_json

    summary = sweep.summarize(cfg, batches)
    exp = cfg.base.experiment
    steps = exp.periods * exp.steps_per_period
    run_s = timing["run_s"]
    summary["provenance"] = provenance(seed=cfg.seed) | {
        "compile_s": compile_s,
        "run_s": run_s,
        "samples_computed": timing["samples"],
        "chunks_resumed": resumed,
        "samples_per_s": timing["samples"] / run_s if run_s > 0 else None,
        "rollout_steps_per_s": timing["samples"] * steps / run_s if run_s > 0 else None,
        "chunk": runner.chunk,
        "devices": runner.n_devices,
        "group": runner.group,
        "processes": 1 if dist_info is None else dist_info["processes"],
        "backend": runner.choice.backend,
        "backend_requested": runner.choice.requested,
        "backend_reason": runner.choice.reason,
    }
    if dist_info is not None:
        summary["provenance"]["distributed"] = dist_info
    _save_npz(out / "samples.npz", _samples_arrays(cfg, batches))
    write_json(out / "summary.json", summary)
    if not args.no_plots:
        _plots(cfg, summary, batches, out)
    _clear_partial(out)
    print(format_summary(summary))
    print(f"wrote {out}/ (summary.json, samples.npz{'' if args.no_plots else ', figures'})")


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}"
        n /= 1024
    return f"{n:.0f} GiB"


def _samples_arrays(cfg, batches) -> dict:
    from smrlc_jax import sweep

    shape = cfg.grid_shape
    first = batches[0]
    arrays = {}
    for k, v in _batch_arrays(first).items():
        if k == "index":
            arrays["index"] = v
            continue
        stacked = np.stack([_batch_arrays(b)[k] for b in batches])
        arrays[k] = stacked.reshape(shape + stacked.shape[1:])
    for a in cfg.axes:
        arrays[f"grid/{a.name}"] = np.asarray(a.values)
    arrays.update(sweep.sampled_parameters(cfg))
    return arrays


def _plots(cfg, summary, batches, out: Path) -> None:
    from smrlc_jax import plots_sweep, sweep

    r = sweep.reference_point(cfg)
    point = summary["points"][r]
    where = ", ".join(f"{k} = {v:g}" for k, v in point["scales"].items()) or "as configured"
    title = f"{cfg.name} ({where})"
    fig = plots_sweep.fan_chart(
        point, joint_names=summary["joint_names"], joint_units=summary["joint_units"], title=title
    )
    plots_sweep.save(fig, out / "fan_chart.png")
    b = batches[r]
    keep = ~b.diverged
    ee = (
        1e3 * np.asarray(b.metrics.ee_max_error, np.float64)[keep, -1]
        if "ee_max_error_mm" in point
        else None
    )
    norm = sweep.joint_error_norm(b)[keep, -1]
    last = np.asarray(b.metrics.max_abs_error, np.float64)[keep, -1]  # (kept samples, n)
    per_joint = [
        (name, unit, last[:, j])
        for j, (name, unit) in enumerate(
            zip(summary["joint_names"], summary["joint_units"], strict=True)
        )
    ]
    fig = plots_sweep.histogram(
        ee,
        norm,
        n_diverged=int(b.diverged.sum()),
        bound=point["bound"],
        title=title,
        per_joint=per_joint,
    )
    plots_sweep.save(fig, out / "histogram.png")
    fig = plots_sweep.heatmap(summary)
    if fig is not None:
        plots_sweep.save(fig, out / "heatmap.png")


def format_summary(summary: dict) -> str:
    """The sweep's table of grid points, as printed after a run (and by ``smrlc show``)."""
    key = "ee_max_error_mm" if "ee_max_error_mm" in summary["points"][0] else "joint_error_norm"
    what = (
        "end-effector max error [mm]"
        if key == "ee_max_error_mm"
        else "‖max|e_i|‖₂ over joints [rad and m added as numbers]"
    )
    head = f"{'grid point':>36}  {'diverged':>9}  last-period {what}: p50 / p95 / max"
    lines = [head]
    for p in summary["points"]:
        name = ", ".join(f"{k}={v:g}" for k, v in p["scales"].items()) or "as configured"
        st = p[key]
        vals = "all diverged" if st["p50"] is None else " / ".join(
            f"{st[s][-1]:.4g}" for s in ("p50", "p95", "max")
        )  # fmt: skip
        lines.append(f"{name:>36}  {p['diverged']:>4}/{p['samples']:<4}  {vals}")
    return "\n".join(lines)

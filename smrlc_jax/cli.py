"""The ``smrlc`` command. Exit codes: 0 success, 2 bad input, 1 internal error (with a log)."""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

from smrlc_jax import choices
from smrlc_jax.limits import cpu_cores
from smrlc_jax.results import OutputExistsError
from smrlc_jax.validate import ConfigError


class UsageError(Exception):
    """Bad input found by the CLI itself."""


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="experiment TOML (default: the embedded rtz_circle.toml)")
    p.add_argument("--periods", type=int, help="number of periods (overrides the config)")
    p.add_argument("--dtype", choices=choices.DTYPES, help="floating-point precision")
    p.add_argument("--force", action="store_true", help="replace existing results")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="smrlc",
        description="Sliding-mode repetitive learning control (Liu & Lee 2000) in JAX.",
    )
    ap.add_argument("--version", action=_VersionAction, help="print the version and exit")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "simulate", help="run one closed-loop simulation: per-period errors, JSON and figures"
    )
    _add_common(p)
    p.add_argument("--controller", choices=choices.CONTROLLERS, help="feedback law")
    p.add_argument(
        "--learning", choices=choices.LAWS, help="learning law (--controller smrlc only)"
    )
    p.add_argument(
        "--reaching",
        choices=choices.REACHING,
        help="reaching law: sgn(s) or the boundary layer of Eq. 36 (smc and smrlc only)",
    )
    p.add_argument(
        "--smc-scaling",
        choices=choices.SMC_SCALINGS,
        help="whether the SMC's reaching terms are scaled by the inertia (--controller smc only)",
    )
    p.add_argument(
        "--out",
        help="JSON results file (default results/simulate/<name>_<what varies>.json: "
        "controller, learning law, reaching law, SMC scaling, dtype when float64)",
    )
    p.add_argument(
        "--no-figures",
        action="store_true",
        help="skip the figures written beside the JSON (per-period error; e, s, u of the first "
        "and last period)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_backend_argument(p)
    for name, (module, help_) in PLUGINS.items():
        mod = importlib.import_module(module)
        sp = sub.add_parser(name, help=help_)
        mod.add_arguments(sp)
    return ap


def add_backend_argument(p) -> None:
    """``--backend auto|xla|fused`` (``smrlc_jax.backend``; no JAX import at parse time)."""
    p.add_argument(
        "--backend",
        choices=("auto", "xla", "fused"),
        default="auto",
        help="closed-loop backend: 'fused' (the Pallas kernel: closed-form plants, no traces), "
        "'xla' (every plant and option) or 'auto' (fused on a GPU when the experiment allows it "
        "and the batch pays; recorded in the results' provenance with the reason)",
    )


def backend_choice(exp, disturbance, batch: int, requested: str):
    """``backend.choose`` with a refusal as a ``UsageError`` (exit 2) naming the option."""
    from smrlc_jax import backend

    try:
        return backend.choose(exp, disturbance, batch, backend=requested)
    except ValueError as err:
        raise UsageError(f"--backend {requested}: {err}") from None


class _VersionAction(argparse.Action):
    """``--version``, looked up only when asked for (importlib.metadata scans the installed
    distributions: ~50 ms that every other command line would pay)."""

    def __init__(
        self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None
    ):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog} {_version()}")
        parser.exit()


def _version() -> str:
    """The installed distribution's version (the package's own when it is not installed)."""
    from importlib import metadata

    try:
        return metadata.version("smrlc-jax")
    except metadata.PackageNotFoundError:
        from smrlc_jax import __version__

        return __version__


def _overrides(args) -> dict:
    ov = {"experiment": {}, "learning": {}, "controller": {}}
    if getattr(args, "periods", None) is not None:
        ov["experiment"]["periods"] = args.periods
    if getattr(args, "dtype", None):
        ov["experiment"]["dtype"] = args.dtype
    if getattr(args, "controller", None):
        ov["experiment"]["controller"] = args.controller
    if getattr(args, "learning", None):
        ov["learning"]["law"] = args.learning
    if getattr(args, "reaching", None):
        ov["controller"]["reaching"] = args.reaching
    if getattr(args, "smc_scaling", None):
        ov["controller"]["smc_scaling"] = args.smc_scaling
    return ov


def load_config(args):
    import jax

    from smrlc_jax import config

    cfg = config.load(args.config, **_overrides(args))
    if cfg.experiment.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    return cfg


def format_table(rec: dict) -> str:
    """Per-period table of a simulate record; stops at the first non-finite period."""
    pp = rec["per_period"]
    names = rec["joint_names"]
    units = rec["joint_units"]
    head = ["period"] + (["ee max [mm]"] if "ee_max_error_mm" in pp else [])
    head += [
        f"max|e_{n}| [{'mrad' if u == 'rad' else 'mm'}]" for n, u in zip(names, units, strict=True)
    ]
    head += [
        f"max|u_{n}| [{'N·m' if u == 'rad' else 'N'}]" for n, u in zip(names, units, strict=True)
    ]
    lines = ["  ".join(f"{h:>14}" for h in head)]
    for p in range(rec["periods"]):
        row = [pp["max_abs_error"][p], pp["max_abs_torque"][p]]
        ee = pp.get("ee_max_error_mm", [0.0] * rec["periods"])[p]
        if ee is None or any(v is None for r in row for v in r):
            lines.append(f"{p + 1:>14}  diverged: non-finite or beyond the threshold from here on")
            break
        cells = [f"{p + 1:>14}"] + ([f"{ee:14.4f}"] if "ee_max_error_mm" in pp else [])
        cells += [f"{1e3 * v:14.4f}" for v in row[0]] + [f"{v:14.3f}" for v in row[1]]
        lines.append("  ".join(cells))
    if rec["diverged"]:
        lines.append("DIVERGED: this run blew up; its numbers are not results.")
    return "\n".join(lines)


def default_out(cfg) -> Path:
    """results/simulate/<name>_<what varies>.json: the controller, then the learning law
    (smrlc), the reaching law (smc, smrlc), the SMC scaling (smc) and the dtype unless float32,
    so that runs that differ in any of them get different files."""
    exp = cfg.experiment
    parts = [cfg.name, exp.controller]
    if exp.controller == "smrlc":
        parts.append(exp.learning.law)
    if exp.controller in choices.APPLIES_TO["--reaching"]:
        parts.append(exp.reaching)
    if exp.controller == "smc":
        parts.append(exp.smc_scaling)
    if exp.dtype != "float32":
        parts.append(exp.dtype)
    return Path("results/simulate") / ("_".join(parts) + ".json")


def check_applicable(args, controller: str) -> None:
    """``UsageError`` naming every option given that ``controller`` does not use."""
    given = {
        "--learning": getattr(args, "learning", None),
        "--reaching": getattr(args, "reaching", None),
        "--smc-scaling": getattr(args, "smc_scaling", None),
    }
    wrong = choices.inapplicable(controller, given)
    if wrong:
        source = "--controller" if getattr(args, "controller", None) else "the config's controller"
        verb, pronoun = ("does", "it") if len(wrong) == 1 else ("do", "them")
        raise UsageError(
            f"{' and '.join(wrong)} {verb} not apply to {source} {controller}: "
            f"drop {pronoun} or choose another --controller"
        )


TRACE_FIGURE_LIMIT = 512 * 2**20
"""Bytes of full-rate trace (P × S × n × 5 signals) that ``simulate`` keeps for its e, s, u
figures; above it only the per-period figure is drawn (the trace is not recorded)."""


def _figure_files(out: Path, traced: bool) -> list[Path]:
    tags = ["error", *(("period_first", "period_last") if traced else ())]
    return [out.with_name(f"{out.stem}_{t}.png") for t in tags]


def _figure_plan(args, exp, out: Path):
    """The Experiment to run for ``simulate``'s figures: with ``trace`` on when the figures are
    wanted and the trace fits ``TRACE_FIGURE_LIMIT`` (else a note on stderr). Refuses to
    replace existing figure files without --force, before any compute."""
    import dataclasses

    import numpy as np

    from smrlc_jax.results import check_writable
    from smrlc_jax.trajectory import steps_per_period

    if getattr(args, "no_figures", False):
        return exp
    S = steps_per_period(exp.T, exp.dt)
    nbytes = exp.periods * S * exp.plant.n_dof * 5 * np.dtype(exp.dtype).itemsize
    traced = nbytes <= TRACE_FIGURE_LIMIT
    if not traced:
        print(
            f"smrlc simulate: note: no e, s, u figures: their full-rate trace would take "
            f"{nbytes / 2**20:.0f} MiB ({exp.periods} periods × {S} steps × {exp.plant.n_dof} "
            f"joints × 5 signals, over the {TRACE_FIGURE_LIMIT // 2**20} MiB kept for figures); "
            "the per-period figure is still drawn",
            file=sys.stderr,
        )
    for f in _figure_files(out, traced):
        check_writable(f, force=args.force)
    return dataclasses.replace(exp, trace=True) if traced else exp


def _write_figures(args, rec: dict, res, out: Path) -> None:
    if getattr(args, "no_figures", False):
        return
    from smrlc_jax import plots

    paths = plots.simulate_figures(rec, res.trace, out)
    print(f"wrote {', '.join(str(p) for p in paths)}")


def _long(seconds: float | None) -> bool:
    from smrlc_jax.limits import PROGRESS_AFTER_S

    return seconds is None or seconds > PROGRESS_AFTER_S


def _check_simulate_memory(exp) -> None:
    """Refuse (exit 2) a run whose estimated memory exceeds the available memory (``limits``;
    the figures' trace, added later by ``_figure_plan``, is bounded by ``TRACE_FIGURE_LIMIT``)."""
    from smrlc_jax import limits

    try:
        limits.check_fits(limits.simulation(exp), what="this simulation", periods=exp.periods)
    except limits.TooLarge as err:
        raise UsageError(str(err)) from None


def _simulate_seconds(exp, run) -> float | None:
    """The run's expected seconds (``limits``), measured on one period when long."""
    import jax

    from smrlc_jax import limits

    est = limits.simulation(exp, platform=jax.default_backend())
    return limits.expected_seconds(exp, est, run)


def cmd_simulate(args) -> int:
    import jax

    from smrlc_jax import interrupt
    from smrlc_jax.backend import simulate_batch
    from smrlc_jax.progress import Progress
    from smrlc_jax.results import check_writable, simulation_record, write_json
    from smrlc_jax.sim import simulate_jit

    cfg = load_config(args)
    exp = cfg.experiment
    check_applicable(args, exp.controller)
    out = Path(args.out or default_out(cfg))
    check_writable(out, force=args.force)
    _check_simulate_memory(exp)  # before any compute
    choice = backend_choice(exp, cfg.disturbance, 1, args.backend)
    key = jax.random.key(cfg.seed)
    if choice.backend == "fused":  # metrics only: the per-period figure, no e, s, u traces
        run = lambda e: jax.tree_util.tree_map(
            lambda x: x[0],
            jax.block_until_ready(
                simulate_batch(
                    e, cfg.gains, cfg.plant_params, cfg.nominal_params, cfg.disturbance, key,
                    backend="fused",
                )[0]
            ),
        )  # fmt: skip
    else:
        exp = _figure_plan(args, exp, out)
        run = lambda e: jax.block_until_ready(
            simulate_jit(e, cfg.gains, cfg.plant_params, cfg.nominal_params, cfg.disturbance, key)
        )
    seconds = _simulate_seconds(exp, run)
    t0 = time.perf_counter()
    quiet = args.quiet or not _long(seconds)
    with Progress(None, "simulate", quiet=quiet, estimate_s=seconds) as bar:
        res = interrupt.call(run, exp, tick=bar.tick)
    wall = time.perf_counter() - t0
    rec = simulation_record(cfg, res, wall_s=wall)
    rec["provenance"] = {
        "backend": choice.backend,
        "backend_requested": choice.requested,
        "backend_reason": choice.reason,
    }
    print(
        f"{cfg.name}: {exp.controller} on {exp.plant.name}, {exp.periods} periods of {exp.T} s, dt = {exp.dt} s"
    )
    if "trajectory" in rec:  # a path from data (smrlc_jax.paths)
        from smrlc_jax.paths import summary

        print(summary(rec["trajectory"]))
    print(format_table(rec))
    write_json(out, rec)
    print(f"wrote {out} ({wall:.1f} s, compile included)")
    _write_figures(args, rec, res, out)
    return 0


PLUGINS: dict[str, tuple[str, str]] = {
    "reproduce": (
        "smrlc_jax.cli_reproduce",
        "reproduce the paper's experiments, figures and claims (Figs. 8-14)",
    ),
    "sweep": (
        "smrlc_jax.cli_sweep",
        "Monte-Carlo robustness sweep over disturbance and mismatch samples",
    ),
    "bound": ("smrlc_jax.cli_bound", "the theorem's error bound (Sec. 2.3) for a config's gains"),
    "tune": (
        "smrlc_jax.cli_tune",
        "tune gains by gradient descent (optax) against the simulated error or the bound",
    ),
    "show": ("smrlc_jax.cli_show", "print a results file's table again"),
    "compare": (
        "smrlc_jax.cli_compare",
        "overlay simulate results' per-period errors and print their differences",
    ),
    "export": (
        "smrlc_jax.cli_export",
        "the SMRLC controller of a config as JSON, CSV or C (gains, learning tables, coefficients)",
    ),
}
"""Subcommands defined in other modules: name -> (module with add_arguments(p) and run(args), help)."""


MAX_DEVICES_PER_CORE = 8
"""``--cpu-devices`` above this many devices per core is refused: each device is one more host
thread and program, and beyond one per core they only take turns on the same cores."""


def check_cpu_devices(n: int | None, cores: int | None = None) -> None:
    """Refuse (``ConfigError``) more than ``MAX_DEVICES_PER_CORE`` CPU devices per core and warn
    on stderr about more devices than cores (allowed: the results do not depend on it, but it
    is slower than one device per core). cores: default ``cpu_cores()``."""
    if n is None:
        return
    cores = cpu_cores() if cores is None else cores
    if n > MAX_DEVICES_PER_CORE * cores:
        raise ConfigError(
            f"--cpu-devices = {n} on {cores} CPU core(s): at most "
            f"{MAX_DEVICES_PER_CORE * cores} ({MAX_DEVICES_PER_CORE} per core); one per core "
            f"({cores}) is the fastest"
        )
    if n > cores:
        print(
            f"smrlc: warning: --cpu-devices = {n} but this process may use {cores} CPU core(s); "
            f"the extra devices take turns on the same cores (slower than --cpu-devices {cores})",
            file=sys.stderr,
        )


def use_cpu_cores(n: int | None) -> None:
    """Expose the host's cores as ``n`` CPU devices (default: one per core available to this
    process) so that a command can split its samples over them; ``ConfigError`` for n < 1, before
    anything starts. Nothing changes when XLA_FLAGS already sets a device count, or when the JAX
    backend is already up (a program that embeds smrlc_jax chose its devices)."""
    import jax

    from smrlc_jax import xla_flags

    if n is not None and n < 1:
        raise ConfigError(f"--cpu-devices = {n} must be ≥ 1")
    check_cpu_devices(n)
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or xla_flags.backends_initialised():
        return
    jax.config.update("jax_num_cpu_devices", cpu_cores() if n is None else n)


def _command(name):
    if name == "simulate":
        return cmd_simulate
    return importlib.import_module(PLUGINS[name][0]).run


GRACEFUL = {
    "tune": "this optimiser step",
    "sweep": "this chunk",
    "simulate": None,
    "reproduce": None,
}
"""Commands whose Ctrl-C sets a flag (``smrlc_jax.interrupt``): what each finishes before it stops
(None: it stops at once, nothing being half-written). The others keep Python's handling."""


def _run(command: str, args) -> int:
    from smrlc_jax import interrupt

    if command not in GRACEFUL:
        interrupt.hand_over()  # Python's own Ctrl-C (KeyboardInterrupt) for the others
        return _command(command)(args)
    with interrupt.handling_sigint(command, GRACEFUL[command]):
        interrupt.check()  # a Ctrl-C while the arguments were read
        rc = _command(command)(args)
        interrupt.check()  # a Ctrl-C after the last boundary: the command did not finish cleanly
        return rc


def main(argv: list[str] | None = None) -> int:
    from smrlc_jax import interrupt, xla_flags

    xla_flags.apply()  # before any JAX backend starts (smrlc_jax/xla_flags.py)

    with interrupt.handling_sigint(""):  # from the start: no Ctrl-C may land inside JAX
        args = _parser().parse_args(argv)
        return _main(args)


def _main(args) -> int:
    try:
        return _run(args.command, args)
    except (ConfigError, UsageError, OutputExistsError) as err:
        print(f"smrlc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except (PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError) as err:
        print(f"smrlc {args.command}: error: cannot write output: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            print(f"smrlc {args.command}: error: disk full while writing: {err}", file=sys.stderr)
            return 2
        if err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            print(f"smrlc {args.command}: error: cannot write output: {err}", file=sys.stderr)
            return 2
        return _internal(args, err)
    except KeyboardInterrupt as err:
        from smrlc_jax.interrupt import Interrupted

        if not isinstance(err, Interrupted):  # an Interrupted has printed its line already
            print(f"smrlc {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the last line of defence: log, short message
        return _internal(args, err)


def _internal(args, err) -> int:
    text = traceback.format_exc()
    try:  # one log per failure: concurrent runs do not overwrite each other's
        fd, log = tempfile.mkstemp(prefix="smrlc-error-", suffix=".log")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        where = f"traceback in {log}"
    except OSError as log_err:
        where = f"no log written: {log_err}"
    print(
        f"smrlc {args.command}: internal error: {type(err).__name__}: {err} ({where})",
        file=sys.stderr,
    )
    return 1


if __name__ == "__main__":
    sys.exit(main())

"""Results files: provenance, atomic writes, no silent overwrite."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import tempfile
from pathlib import Path

import numpy as np


class OutputExistsError(FileExistsError):
    """The output path exists and holds results; pass --force to replace them."""


def provenance(config: dict | None = None, seed: int | None = None) -> dict:
    """Versions, device, host and git commit (when run from a checkout)."""
    import jax

    from smrlc_jax import __version__, xla_flags

    dev = jax.devices()[0]
    out = {
        "smrlc_jax": __version__,
        "jax": jax.__version__,
        "jaxlib": getattr(__import__("jaxlib"), "__version__", None),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "device_count": jax.device_count(),
        "xla_small_loop_flag": xla_flags.status(),
        "host": platform.node(),
        "git_commit": git_commit(),
    }
    if seed is not None:
        out["seed"] = seed
    if config is not None:
        out["config"] = config
    return out


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, else what ``platform`` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        r = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if r.returncode != 0:
        return None
    dirty = subprocess.run(
        ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
        timeout=5,
    ).stdout.strip()
    return r.stdout.strip() + ("-dirty" if dirty else "")


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def current_umask() -> int:
    """The process's umask, read without changing it where the OS tells it (Linux's
    /proc/self/status); elsewhere set and restored at once."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split(":", 1)[1].strip(), 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write a file via a temporary file in the same folder and an atomic rename. The file gets
    the permissions a plain ``open(path, "w")`` would (0o666 less the umask), not the temporary
    file's private 0o600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~current_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json(path: str | Path, obj) -> Path:
    """Atomic JSON with non-finite floats as null (never NaN in a results file)."""
    return write_atomic(path, json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")


def check_writable(path: str | Path, *, force: bool, is_dir: bool = False) -> Path:
    """Refuse to replace existing results unless ``force``; check the folder can be written."""
    path = Path(path)
    if not is_dir and path.is_dir():
        raise IsADirectoryError(f"{str(path)!r} is a folder; give a file name for the results")
    if path.exists():
        if is_dir and path.is_dir() and any(path.iterdir()) and not force:
            raise OutputExistsError(
                f"output folder {str(path)!r} exists and is not empty; pass --force to replace"
            )
        if not is_dir and not force:
            raise OutputExistsError(f"output file {str(path)!r} exists; pass --force to replace it")
    target = path if is_dir else path.parent
    for p in (target, *target.parents):  # the nearest existing folder must be one
        if p.exists():
            if not p.is_dir():
                raise NotADirectoryError(f"{str(p)!r} is a file, not a folder")
            break
    target.mkdir(parents=True, exist_ok=True)
    if not os.access(target, os.W_OK):
        raise PermissionError(f"cannot write to {str(target)!r}")
    return path


def simulation_record(cfg, result, *, wall_s: float | None = None) -> dict:
    """The ``smrlc simulate`` JSON contract for one run (per-period arrays are P × n lists).

    Non-finite numbers (a diverged run) are written as null, and ``diverged`` is true.
    """
    exp = cfg.experiment
    m = result.metrics
    ee = np.asarray(m.ee_max_error, dtype=np.float64) * 1e3
    rec = {
        "config": cfg.resolved,
        "versions": provenance(),
        "seed": cfg.seed,
        "controller": exp.controller,
        "learning_law": exp.learning.law if exp.controller == "smrlc" else None,
        "smc_scaling": exp.smc_scaling if exp.controller == "smc" else None,
        "reaching": exp.reaching,
        "joint_names": list(exp.plant.joint_names),
        "joint_units": list(exp.plant.joint_units),
        "dt": exp.dt,
        "period_s": exp.T,
        "periods": exp.periods,
        "diverged": bool(result.diverged),
        "per_period": {
            "max_abs_error": np.asarray(m.max_abs_error, dtype=np.float64),
            "rms_error": np.asarray(m.rms_error, dtype=np.float64),
            "rms_s": np.asarray(m.rms_s, dtype=np.float64),
            "max_abs_torque": np.asarray(m.max_abs_torque, dtype=np.float64),
        },
    }
    if exp.plant.forward_kinematics is not None:
        rec["per_period"]["ee_max_error_mm"] = ee
    info = getattr(exp.path, "info", ())  # a path from data: what reading it found
    if info:
        rec["trajectory"] = dict(info)
    if wall_s is not None:
        rec["wall_s"] = wall_s
    return _jsonable(rec)

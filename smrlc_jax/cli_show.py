"""``smrlc show``: print a results file's table again, without running anything.

    smrlc show PATH [--run TRAJECTORY/RUN]

PATH is a JSON file written by an ``smrlc`` command, or a folder holding a ``summary.json``.
The kind of file is told by its keys:

- ``smrlc simulate`` (``per_period`` and ``joint_names``): the per-period table that simulate
  printed (``smrlc_jax.cli.format_table``), with its provenance;
- ``smrlc reproduce``: ``summary.json`` (``"command": "smrlc reproduce"``) prints the claims
  (from the ``claims.json`` beside it) and one line per run; ``--run circle/smrlc`` prints that
  run's per-period table; ``claims.json`` prints the claims table; ``sensitivity.json`` the
  robustness table;
- ``smrlc sweep``: ``summary.json`` (``points`` and ``grid``) prints the sweep's table;
- ``smrlc tune``: ``summary.json`` (``"command": "smrlc tune"``) prints the before/after summary.

A missing, unreadable or malformed file, or one of no known kind, exits with status 2.
"""

from __future__ import annotations

import json
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument(
        "path", metavar="PATH", help="a results JSON file, or a folder with summary.json"
    )
    p.add_argument(
        "--run",
        metavar="TRAJECTORY/RUN",
        help="reproduce summaries only: print one run's per-period table (e.g. circle/smrlc)",
    )


def _error(msg: str) -> Exception:
    from smrlc_jax.cli import UsageError

    return UsageError(msg)


def read(path: str | Path) -> tuple[Path, object]:
    """The file (a folder means its summary.json) and its parsed JSON; bad input → UsageError."""
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
        if not p.is_file():
            raise _error(f"folder {str(p.parent)!r} holds no summary.json; give a results file")
    if not p.exists():
        raise _error(f"results file {str(p)!r} does not exist")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise _error(f"cannot read results file {str(p)!r}: {err}") from None
    try:
        return p, json.loads(text)
    except json.JSONDecodeError as err:
        raise _error(f"results file {str(p)!r} is not valid JSON: {err}") from None


def kind(obj) -> str | None:
    """Which command wrote ``obj``: 'simulate', 'reproduce', 'claims', 'sensitivity', 'sweep',
    'tune', or None."""
    if isinstance(obj, list):
        if obj and all(isinstance(r, dict) and {"id", "claim", "passed"} <= set(r) for r in obj):
            return "claims"
        return None
    if not isinstance(obj, dict):
        return None
    command = obj.get("command")
    if command == "smrlc reproduce":
        return "reproduce"
    if command == "smrlc tune":
        return "tune"
    if {"points", "grid", "joint_names"} <= set(obj):
        return "sweep"
    if {"descriptions", "robustness", "claims"} <= set(obj):
        return "sensitivity"
    if {"per_period", "joint_names", "periods"} <= set(obj):
        return "simulate"
    return None


def _provenance_line(v: dict | None, seed=None) -> str:
    v = v or {}
    seed = v.get("seed", seed)
    parts = [
        f"smrlc_jax {v.get('smrlc_jax', '?')}",
        f"jax {v.get('jax', '?')}",
        f"device {v.get('device', '?')}",
        f"commit {v.get('git_commit') or 'unknown'}",
    ]
    if seed is not None:
        parts.append(f"seed {seed}")
    return "provenance: " + ", ".join(parts)


def show_simulate(rec: dict) -> str:
    from smrlc_jax.cli import format_table

    name = (rec.get("config") or {}).get("experiment", {}).get("name", "?")
    head = (
        f"{name}: {rec.get('controller', '?')}, {rec['periods']} periods of "
        f"{rec.get('period_s', '?')} s, dt = {rec.get('dt', '?')} s"
    )
    lines = [head, format_table(rec), _provenance_line(rec.get("versions"), rec.get("seed"))]
    if isinstance(rec.get("trajectory"), dict):  # a path from data (smrlc_jax.paths)
        from smrlc_jax.paths import summary

        lines.insert(1, summary(rec["trajectory"]))
    return "\n".join(lines)


def _last_ee(rec: dict) -> str:
    ee = rec.get("per_period", {}).get("ee_max_error_mm")
    if not ee:
        return "no ee error"
    return "diverged" if ee[-1] is None else f"last-period ee max error {ee[-1]:.4f} mm"


def show_reproduce(summary: dict, path: Path, run: str | None) -> str:
    runs = {f"{r['trajectory']}/{r['run']}": r for r in summary["runs"]}
    if run is not None:
        if run not in runs:
            raise _error(f"--run {run!r} is not in {str(path)!r}; runs: {sorted(runs)}")
        return show_simulate(runs[run])
    from smrlc_jax.cli_reproduce import format_claims

    lines = [f"smrlc reproduce: {summary['periods']} periods per run"]
    claims_file = path.parent / summary["claims"]["file"]
    if claims_file.is_file():
        _, records = read(claims_file)
        if kind(records) != "claims":
            raise _error(f"{str(claims_file)!r} is not a claims file")
        lines.append(format_claims(records))
    else:
        c = summary["claims"]
        lines.append(
            f"{c['passed']} of {c['total']} claim rows pass ({claims_file.name} not found)"
        )
    for name, r in runs.items():
        lines.append(f"  {name:<24} {r.get('description', '')}: {_last_ee(r)}")
    lines.append("(--run TRAJECTORY/RUN prints one run's per-period table)")
    lines.append(_provenance_line(summary.get("provenance")))
    return "\n".join(lines)


def show_sensitivity(obj: dict) -> str:
    from smrlc_jax.claims import robustness_markdown

    return robustness_markdown(obj["robustness"], obj["descriptions"])


def show_sweep(summary: dict) -> str:
    from smrlc_jax.cli_sweep import format_summary

    head = (
        f"{summary.get('name', '?')}: {summary.get('samples', '?')} samples × "
        f"{summary.get('grid_points', len(summary['points']))} grid point(s) of "
        f"{summary.get('controller', '?')}, {summary.get('periods', '?')} periods"
    )
    return "\n".join([head, format_summary(summary), _provenance_line(summary.get("provenance"))])


def show_tune(summary: dict) -> str:
    from smrlc_jax.cli_tune import format_summary

    head = f"smrlc tune {summary.get('name', '')}: loss {summary.get('loss_kind', '?')}"
    return "\n".join([head, format_summary(summary), _provenance_line(summary.get("provenance"))])


def render(path: str | Path, run: str | None = None) -> str:
    """The text ``smrlc show`` prints for ``path``; bad input raises ``UsageError``."""
    p, obj = read(path)
    k = kind(obj)
    if k is None:
        raise _error(
            f"{str(p)!r} is not a results file of smrlc simulate, reproduce, sweep or tune "
            "(no known set of keys)"
        )
    if run is not None and k != "reproduce":
        raise _error(f"--run applies to smrlc reproduce summaries only; {str(p)!r} is from {k}")
    try:
        if k == "simulate":
            return show_simulate(obj)
        if k == "reproduce":
            return show_reproduce(obj, p, run)
        if k == "claims":
            from smrlc_jax.cli_reproduce import format_claims

            return format_claims(obj)
        if k == "sensitivity":
            return show_sensitivity(obj)
        if k == "sweep":
            return show_sweep(obj)
        return show_tune(obj)
    except (KeyError, IndexError, TypeError, AttributeError) as err:
        raise _error(
            f"{str(p)!r} looks like an smrlc {k} file but is incomplete or damaged "
            f"({type(err).__name__}: {err})"
        ) from None


def run(args) -> int:
    print(render(args.path, args.run))
    return 0

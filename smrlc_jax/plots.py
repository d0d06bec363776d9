"""Matplotlib figures. Each function takes arrays and an output path, writes one PNG and returns
the path.

The figures are drawn on ``matplotlib.figure.Figure`` objects rendered by the Agg canvas, never
through ``pyplot``: no display is needed, no global backend is set, and a notebook's own
backend is left alone. Files are written atomically. Functions are independent of each other
(add new ones the same way); the shared helpers are private.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from smrlc_jax.results import write_atomic

DPI = 120


def _figure(nrows: int, ncols: int = 1, *, size=(8.0, 3.0)):
    fig = Figure(figsize=(size[0] * ncols, size[1] * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig: Figure, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return write_atomic(path, buf.getvalue())


def time_series(
    t: np.ndarray,
    panels: Sequence[tuple[str, Mapping[str, np.ndarray]]],
    path: str | Path,
    *,
    ylabel: str,
    title: str | None = None,
    xlabel: str = "t (s)",
    period: float | None = None,
    sharey: bool = False,
) -> Path:
    """Stacked panels of signals over time (Figs. 8, 9, 12 and torque comparisons).

    t: (K,) times (s); panels: [(panel title, {legend label: (K,) values})], one axis each,
    sharing the time axis (and the value axis with ``sharey``); period: draw a faint line at
    every multiple of it (period ends).
    """
    t = np.asarray(t)
    fig, axes = _figure(len(panels))
    for ax, (name, series) in zip(axes[:, 0], panels, strict=True):
        for label, y in series.items():
            ax.plot(t, np.asarray(y), lw=0.7, label=label)
        if period:
            for k in range(1, int(np.floor(t[-1] / period)) + 1):
                ax.axvline(k * period, color="0.8", lw=0.6, zorder=0)
        ax.set_title(name, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel(xlabel)
    for ax in axes[:-1, 0]:
        ax.sharex(axes[-1, 0])
        if sharey:
            ax.sharey(axes[-1, 0])
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def path_tracking(
    desired: np.ndarray,
    measured: np.ndarray,
    path: str | Path,
    *,
    axis_labels: tuple[str, str],
    title: str | None = None,
    magnify: float | None = None,
) -> Path:
    """The tracked path against the desired one in a plane (Figs. 10, 11, 13, 14).

    desired, measured: (K, 2) coordinates in the plane (m). With ``magnify``, a second panel
    draws desired + magnify × (measured − desired), so that sub-millimetre errors are visible.
    """
    d, m = np.asarray(desired), np.asarray(measured)
    fig, axes = _figure(1, 2 if magnify else 1, size=(4.6, 4.4))
    views = [("true scale", m)]
    if magnify:
        views.append((f"error magnified ×{magnify:g}", d + magnify * (m - d)))
    for ax, (name, shown) in zip(axes[0], views, strict=True):
        ax.plot(d[:, 0], d[:, 1], "k--", lw=1.0, label="Desired")
        ax.plot(shown[:, 0], shown[:, 1], lw=1.0, label="Measured")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(axis_labels[0])
        ax.set_ylabel(axis_labels[1])
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def per_period(
    panels: Sequence[tuple[str, Mapping[str, np.ndarray]]],
    path: str | Path,
    *,
    ylabel: str,
    title: str | None = None,
    log: bool = True,
) -> Path:
    """A per-period quantity (e.g. the max error) of several runs, one panel per experiment.

    panels: [(panel title, {run label: (P,) values})]; periods are numbered from 1.
    """
    fig, axes = _figure(1, len(panels), size=(5.0, 3.6))
    for ax, (name, series) in zip(axes[0], panels, strict=True):
        for label, y in series.items():
            y = np.asarray(y, dtype=np.float64)
            ax.plot(np.arange(1, y.shape[0] + 1), y, marker="o", ms=3, lw=1.0, label=label)
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("period")
        ax.set_ylabel(ylabel)
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# --- smrlc simulate and smrlc compare ---------------------------------------------------------

_MILLI = {"rad": "mrad", "m": "mm"}
_FORCE = {"rad": "N·m", "m": "N"}


def joint_scale(unit: str) -> tuple[float, str]:
    """A joint's position unit ('rad' or 'm') -> (factor, unit) to show an error in (1e3, mrad|mm)."""
    return (1e3, _MILLI[unit]) if unit in _MILLI else (1.0, unit)


def force_unit(unit: str) -> str:
    """The actuator's unit for a joint of position unit ``unit``: N·m (revolute), N (prismatic)."""
    return _FORCE.get(unit, f"force on {unit}")


def _finite(y) -> np.ndarray:
    """float64 copy with None, ±inf and NaN as NaN (a gap in the plot)."""
    y = np.asarray(np.where(np.equal(y, None), np.nan, y), dtype=np.float64)
    return np.where(np.isfinite(y), y, np.nan)


def error_per_period(
    runs: Mapping[str, Mapping[str, np.ndarray]],
    joint_names: Sequence[str],
    joint_units: Sequence[str],
    path: str | Path,
    *,
    title: str | None = None,
    ee: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Per-period max|e| and RMS e of one or several runs, one panel per joint, log y.

    runs: {run label: {"max_abs_error": (P, n), "rms_error": (P, n)}} in the joints' units
    (rad or m; shown in mrad or mm); None or non-finite entries (a diverged period) are gaps.
    ee: {run label: (P,) end-effector max error (mm)}, drawn as one more panel when given.
    Periods are numbered from 1; each run keeps its colour in every panel.
    """
    n = len(joint_names)
    ncols = n + (1 if ee else 0)
    fig, axes = _figure(1, ncols, size=(4.2, 3.4))
    colours = {label: f"C{i % 10}" for i, label in enumerate(runs)}
    for j, (ax, name, unit) in enumerate(zip(axes[0], joint_names, joint_units, strict=False)):
        k, shown = joint_scale(unit)
        for label, r in runs.items():
            mx = k * _finite(r["max_abs_error"])[:, j]
            rms = k * _finite(r["rms_error"])[:, j]
            x = np.arange(1, mx.shape[0] + 1)
            c = colours[label]
            ax.plot(x, mx, color=c, marker="o", ms=3, lw=1.0, label=f"{label}: max|e|")
            ax.plot(x, rms, color=c, marker="s", ms=3, lw=1.0, ls="--", label=f"{label}: RMS e")
        ax.set_yscale("log")
        ax.set_xlabel("period")
        ax.set_ylabel(f"error of {name} ({shown})")
        ax.set_title(f"joint {name}", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.xaxis.get_major_locator().set_params(integer=True)
    if ee:
        ax = axes[0, n]
        for label, y in ee.items():
            y = _finite(y)
            ax.plot(np.arange(1, y.shape[0] + 1), y, color=colours[label], marker="o", ms=3, lw=1.0)
        ax.set_yscale("log")
        ax.set_xlabel("period")
        ax.set_ylabel("end-effector max error (mm)")
        ax.set_title("end effector (position, 2-norm)", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.xaxis.get_major_locator().set_params(integer=True)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(4, len(labels)), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def period_signals(
    t: np.ndarray,
    e: np.ndarray,
    s: np.ndarray,
    u: np.ndarray,
    joint_names: Sequence[str],
    joint_units: Sequence[str],
    path: str | Path,
    *,
    title: str | None = None,
) -> Path:
    """e(t), s(t) and u(t) of one period: a row per signal, a column per joint.

    t: (S,) times (s); e: (S, n) tracking error (rad or m, shown in mrad or mm); s: (S, n)
    sliding variable (rad/s or m/s, shown in mrad/s or mm/s); u: (S, n) applied torque or force
    (N·m or N). Non-finite samples are gaps.
    """
    t = np.asarray(t, dtype=np.float64)
    n = len(joint_names)
    fig, axes = _figure(3, n, size=(4.2, 2.4))
    for j, (name, unit) in enumerate(zip(joint_names, joint_units, strict=True)):
        k, shown = joint_scale(unit)
        rows = [
            (k * _finite(e)[:, j], f"e ({shown})", f"error e of {name}"),
            (k * _finite(s)[:, j], f"s ({shown}/s)", f"sliding variable s of {name}"),
            (_finite(u)[:, j], f"u ({force_unit(unit)})", f"actuator u of {name}"),
        ]
        for i, (y, ylabel, name_) in enumerate(rows):
            ax = axes[i, j]
            ax.plot(t, y, lw=0.7)
            ax.set_ylabel(ylabel)
            ax.set_title(name_, fontsize=9)
            ax.grid(alpha=0.3)
            if i == 2:
                ax.set_xlabel("t (s)")
            else:
                ax.tick_params(labelbottom=False)
            if i:
                ax.sharex(axes[0, j])
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def simulate_figures(rec: Mapping, trace, out: str | Path) -> list[Path]:
    """The figures of one ``smrlc simulate`` run, written beside its JSON ``out``.

    rec: the simulate record (``results.simulation_record``); trace: its ``sim.Trace`` with
    (P, S, n) leaves, or None (then only the per-period figure). Writes
    ``<stem>_error.png`` (per-period max|e| and RMS e per joint) and, with a trace,
    ``<stem>_period_first.png`` and ``<stem>_period_last.png`` (e, s, u over period 1 and
    period P). Returns the paths written.
    """
    out = Path(out)
    names, units = rec["joint_names"], rec["joint_units"]
    pp = rec["per_period"]
    label = rec["controller"] + (f" ({rec['learning_law']})" if rec.get("learning_law") else "")
    head = f"{out.stem}: {label}, reaching {rec['reaching']}"
    ee = {label: pp["ee_max_error_mm"]} if "ee_max_error_mm" in pp else None
    paths = [
        error_per_period(
            {label: pp},
            names,
            units,
            out.with_name(f"{out.stem}_error.png"),
            title=f"{head}: error per period",
            ee=ee,
        )
    ]
    if trace is None:
        return paths
    P = int(np.shape(trace.e)[0])
    S = int(np.shape(trace.e)[1])
    dt = float(rec["dt"])
    for p, tag in ((0, "first"), (P - 1, "last")):
        if tag == "last" and P == 1:
            break
        t = (p * S + np.arange(S)) * dt
        paths.append(
            period_signals(
                t,
                np.asarray(trace.e[p]),
                np.asarray(trace.s[p]),
                np.asarray(trace.u[p]),
                names,
                units,
                out.with_name(f"{out.stem}_period_{tag}.png"),
                title=f"{head}: period {p + 1} of {P}",
            )
        )
    return paths

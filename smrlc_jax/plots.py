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


def _figure(nrows: int, ncols: int = 1, *, size=(8.0, 3.0), sharex=False, sharey=False):
    """A constrained-layout figure and its (nrows, ncols) axes. Axes that share a scale are
    made shared here, before anything is drawn, so that the shared limits cover every panel's
    data (sharing after drawing keeps one panel's limits and clips the others)."""
    fig = Figure(figsize=(size[0] * ncols, size[1] * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=sharex, sharey=sharey)
    return fig, axes


def save(fig: Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Write ``fig`` atomically (a temporary file renamed over ``path``: an interrupted run leaves
    the old figure or the new one, never half of one), in the format of the suffix (PNG)."""
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=dpi)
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
    sharing the time axis (and, with ``sharey``, one value range that covers every panel);
    period: draw a faint line at every multiple of it (period ends). Legends sit to the right
    of the axes, where they hide no data.
    """
    t = np.asarray(t)
    fig, axes = _figure(len(panels), size=(9.0, 3.0), sharex=True, sharey=bool(sharey))
    for ax, (name, series) in zip(axes[:, 0], panels, strict=True):
        for label, y in series.items():
            ax.plot(t, np.asarray(y), lw=0.7, label=label)
        if period:
            for k in range(1, int(np.floor(t[-1] / period)) + 1):
                ax.axvline(k * period, color="0.8", lw=0.6, zorder=0)
        ax.set_title(name, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    axes[-1, 0].set_xlabel(xlabel)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


def path_tracking(
    desired: np.ndarray,
    measured: np.ndarray,
    path: str | Path,
    *,
    axis_labels: tuple[str, str],
    title: str | None = None,
    magnify: float | None = None,
    t: np.ndarray | None = None,
    marks: Sequence[int] = (),
) -> Path:
    """The tracked path against the desired one in a plane (Figs. 10, 11, 13, 14).

    desired, measured: (K, 2) coordinates in the plane (m). With ``magnify``, a second panel
    draws desired + magnify × (measured − desired), so that sub-millimetre errors are visible
    (its title and the axes say the factor). With ``t`` ((K,) times within the period, s), a
    last panel draws the error ‖measured − desired‖ (mm) over time at true scale; ``marks``:
    sample indices (e.g. a square's corners) marked in every panel.
    """
    d, m = np.asarray(desired), np.asarray(measured)
    views = [("true scale", m)]
    if magnify:
        views.append((f"error magnified ×{magnify:g}", d + magnify * (m - d)))
    ncols = len(views) + (t is not None)
    fig, axes = _figure(1, ncols, size=(4.6, 4.4))
    marks = [int(i) for i in marks]
    for ax, (name, shown) in zip(axes[0], views, strict=False):
        ax.plot(d[:, 0], d[:, 1], "k--", lw=1.0, label="Desired")
        ax.plot(shown[:, 0], shown[:, 1], lw=1.0, label="Measured")
        if marks:
            ax.plot(d[marks, 0], d[marks, 1], "o", ms=6, mfc="none", color="C3", label="corners")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(axis_labels[0])
        ax.set_ylabel(
            axis_labels[1] if name == "true scale" else f"{axis_labels[1]}, error ×{magnify:g}"
        )
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="center")
    if t is not None:
        ax = axes[0, -1]
        err = 1e3 * np.linalg.norm(m - d, axis=-1)
        ax.plot(np.asarray(t), err, lw=1.0, color="C0")
        for j, i in enumerate(marks):
            ax.axvline(
                np.asarray(t)[i], color="C3", lw=0.8, ls=":", label="corner" if j == 0 else None
            )
        ax.set_xlabel("t within the period (s)")
        ax.set_ylabel("‖measured − desired‖ (mm)")
        ax.set_title("error at true scale", fontsize=10)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        if marks:
            ax.legend(fontsize=8, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


def per_period(
    panels: Sequence[tuple[str, Mapping[str, np.ndarray]]],
    path: str | Path,
    *,
    ylabel: str,
    title: str | None = None,
    log: bool = True,
) -> Path:
    """A per-period quantity (e.g. the max error) of several runs, one panel per experiment.

    panels: [(panel title, {run label: (P,) values})]; periods are numbered from 1. A run
    keeps its colour in every panel; one legend for all sits below the panels.
    """
    fig, axes = _figure(1, len(panels), size=(5.0, 3.6))
    labels = list(dict.fromkeys(label for _, series in panels for label in series))
    for ax, (name, series) in zip(axes[0], panels, strict=True):
        for label, y in series.items():
            y = np.asarray(y, dtype=np.float64)
            c = f"C{labels.index(label) % 10}"
            ax.plot(np.arange(1, y.shape[0] + 1), y, marker="o", ms=3, lw=1.0, label=label, color=c)
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("period")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_ylabel(ylabel)
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3, which="both")
    # one legend for all panels, below them: inside an axis it hides curves (e.g. PD's)
    legend = {}
    for ax in axes[0]:
        for h, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, h)
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="outside lower center",
                   ncols=min(5, len(legend)), fontsize=8)  # fmt: skip
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


# --- smrlc tune ------------------------------------------------------------------------------


def optimiser_trace(
    steps: np.ndarray,
    panels: Sequence[tuple[str, str, Mapping[str, np.ndarray]]],
    path: str | Path,
    *,
    title: str | None = None,
    xlabel: str = "optimiser step",
) -> Path:
    """Quantities per optimiser step (tune's ``loss.png`` and ``gains.png``), one panel each.

    steps: (K,) step numbers; panels: [(panel title, y-axis label, {legend label: (K,) values})].
    Steps are whole numbers, so the ticks are too; points are marked (a run may have few).
    """
    steps = np.asarray(steps, dtype=np.float64)
    fig, axes = _figure(len(panels), size=(8.0, 2.8))
    for ax, (name, ylabel, series) in zip(axes[:, 0], panels, strict=True):
        for label, y in series.items():
            ax.plot(steps, np.asarray(y, dtype=np.float64), lw=1.0, marker="o", ms=3, label=label)
        ax.set_title(name, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.xaxis.get_major_locator().set_params(integer=True)
        if len(series) > 1:  # one series is named by the axis label
            ax.legend(fontsize=8, loc="best")
        ax.set_xlabel(xlabel)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


def overlay(
    curves: Sequence[tuple[str, np.ndarray, np.ndarray, Mapping]],
    path: str | Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str | None = None,
    note: str | None = None,
    log: bool = False,
) -> Path:
    """Several curves on one pair of axes (tune's ``random_search.png``: the gradient run and
    the random search against the same cost axis).

    curves: [(legend label, (K,) x, (K,) y, matplotlib line keywords)]; note: a line of small
    text under the axes (what is and is not comparable); log: logarithmic y.
    """
    fig, axes = _figure(1, size=(8.0, 4.2))
    ax = axes[0, 0]
    for label, x, y, style in curves:
        ax.plot(np.asarray(x, np.float64), _finite(y), label=label, **{"lw": 1.0, **style})
    if log:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="best")
    if note:
        fig.text(0.01, 0.0, note, fontsize=7, va="bottom", ha="left", wrap=True)
        fig.get_layout_engine().set(rect=(0, 0.06, 1, 0.94))
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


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
    P = max(len(r["max_abs_error"]) for r in runs.values())

    def finish(ax, finite_any: bool):
        if finite_any:
            ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "no finite value\n(diverged)", transform=ax.transAxes,
                    ha="center", va="center", color="C3")  # fmt: skip
            ax.set_yticks([])
        ax.set_xlim(0.5, P + 0.5)

    for j, (ax, name, unit) in enumerate(zip(axes[0], joint_names, joint_units, strict=False)):
        k, shown = joint_scale(unit)
        seen = False
        for label, r in runs.items():
            mx = k * _finite(r["max_abs_error"])[:, j]
            rms = k * _finite(r["rms_error"])[:, j]
            x = np.arange(1, mx.shape[0] + 1)
            c = colours[label]
            ax.plot(x, mx, color=c, marker="o", ms=3, lw=1.0, label=f"{label}: max|e|")
            ax.plot(x, rms, color=c, marker="s", ms=3, lw=1.0, ls="--", label=f"{label}: RMS e")
            seen = seen or bool(np.isfinite(mx).any())
        finish(ax, seen)
        ax.set_xlabel("period")
        ax.set_ylabel(f"error of {name} ({shown})")
        ax.set_title(f"joint {name}", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.xaxis.get_major_locator().set_params(integer=True)
    if ee:
        ax = axes[0, n]
        seen = False
        for label, y in ee.items():
            y = _finite(y)
            ax.plot(np.arange(1, y.shape[0] + 1), y, color=colours[label], marker="o", ms=3, lw=1.0)
            seen = seen or bool(np.isfinite(y).any())
        finish(ax, seen)
        ax.set_xlabel("period")
        ax.set_ylabel("end-effector max error (mm)")
        ax.set_title("end effector (position, 2-norm)", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.xaxis.get_major_locator().set_params(integer=True)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(4, len(labels)), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path)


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
    return save(fig, path)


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
    if rec.get("diverged"):
        head += " (DIVERGED: not a result)"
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

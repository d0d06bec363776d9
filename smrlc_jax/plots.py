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

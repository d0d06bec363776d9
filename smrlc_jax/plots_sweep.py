"""Figures of a robustness sweep: per-period error fan chart, grid heat map, last-period histogram.

Every function takes the plain values of ``summary.json`` (or per-sample NumPy arrays) and
returns a ``matplotlib.figure.Figure`` (no pyplot state); ``save`` writes one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure


def _scale(unit: str) -> tuple[float, str]:
    return (1e3, "mrad") if unit == "rad" else (1e3, "mm")


def _band(ax, stats: dict, factor: float, label: str) -> None:
    if stats.get("p50") is None:
        ax.text(0.5, 0.5, "every sample diverged", transform=ax.transAxes, ha="center")
        return
    P = len(stats["p50"])
    x = np.arange(1, P + 1)
    f = lambda k: factor * np.asarray(stats[k], dtype=float)
    ax.fill_between(x, f("p5"), f("p95"), alpha=0.3, label="5-95 %")
    ax.plot(x, f("p50"), "-o", ms=3, label="median")
    ax.plot(x, f("max"), "k--", lw=0.8, label="max")
    ax.set_ylabel(label)
    ax.set_yscale("log" if np.all(f("p5") > 0) else "linear")
    ax.set_title(f"n = {stats['n']}, diverged = {stats['diverged']}", fontsize=8, loc="right")
    ax.grid(True, alpha=0.3)


def fan_chart(point: dict, *, joint_names, joint_units, title: str = "") -> Figure:
    """Per-period percentiles (5-95 band, median, max) of one grid point's errors.

    point: one entry of ``summary["points"]``; panels: end-effector max error (when present),
    then each joint's max |e|.
    """
    panels = []
    if "ee_max_error_mm" in point:
        panels.append((point["ee_max_error_mm"], 1.0, "end effector max error [mm]"))
    for j, u in zip(joint_names, joint_units, strict=True):
        f, lab = _scale(u)
        panels.append((point["max_abs_error"][j], f, f"max |e_{j}| [{lab}]"))
    fig = Figure(figsize=(7, 2.2 * len(panels)), layout="constrained")
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (stats, f, lab) in zip(axes, panels, strict=True):
        _band(ax, stats, f, lab)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("period")
    fig.suptitle(title or "per-period error over the samples")
    return fig


def heatmap(summary: dict, *, stat: str = "p95", period: int = -1) -> Figure | None:
    """``stat`` of one period's end-effector error (else joint-error norm) over a 2-D grid.

    Axes with one value are ignored; returns None unless exactly two axes have several values.
    Each cell shows the value and, when any, the count of diverged samples.
    """
    axes = [a for a in summary["grid"]["axes"] if len(a["values"]) > 1]
    if len(axes) != 2:
        return None
    names = [a["name"] for a in summary["grid"]["axes"]]
    i0, i1 = (names.index(a["name"]) for a in axes)
    key, label = (
        ("ee_max_error_mm", "end-effector max error [mm]")
        if "ee_max_error_mm" in summary["points"][0]
        else ("joint_error_norm", "‖max |e_i|‖₂ over joints (rad, m)")
    )
    Z = np.full((len(axes[0]["values"]), len(axes[1]["values"])), np.nan)
    D = np.zeros_like(Z, dtype=int)
    for p in summary["points"]:
        st = p[key]
        r, c = p["index"][i0], p["index"][i1]
        if st.get(stat) is not None:
            Z[r, c] = st[stat][period]
        D[r, c] = st["diverged"]
    fig = Figure(figsize=(1.2 * Z.shape[1] + 3, 1.0 * Z.shape[0] + 2), layout="constrained")
    ax = fig.subplots()
    im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
    fig.colorbar(im, ax=ax, label=f"{stat} {label}")
    ax.set_xticks(range(Z.shape[1]), [f"{v:g}" for v in axes[1]["values"]])
    ax.set_yticks(range(Z.shape[0]), [f"{v:g}" for v in axes[0]["values"]])
    ax.set_xlabel(axes[1]["name"])
    ax.set_ylabel(axes[0]["name"])
    for r in range(Z.shape[0]):
        for c in range(Z.shape[1]):
            txt = "all div." if np.isnan(Z[r, c]) else f"{Z[r, c]:.3g}"
            if D[r, c] and not np.isnan(Z[r, c]):
                txt += f"\n{D[r, c]} div."
            ax.text(c, r, txt, ha="center", va="center", fontsize=7, color="w")
    p_label = summary["periods"] if period == -1 else period + 1
    ax.set_title(f"period {p_label}, {summary['samples']} samples per cell", fontsize=9)
    return fig


def histogram(
    ee_mm: np.ndarray | None,
    norm: np.ndarray,
    *,
    n_diverged: int,
    bound: dict | None = None,
    bins: int = 40,
    title: str = "",
    per_joint=(),
) -> Figure:
    """Last-period histograms: end-effector max error (mm), each joint's max |e| in its own unit
    (mrad or mm), and the joint-error norm with the theorem's ultimate bound
    (``sweep.theorem_bound``) drawn where it exists.

    ee_mm, norm: (n,) values of the samples that did not diverge; n_diverged: the others;
    per_joint: [(joint name, 'rad' | 'm', (n,) max_t |e| of the same samples in that unit)].
    The norm adds rad and m as plain numbers (the measure the theorem's bound is stated in), and
    its axis says so.
    """
    panels = [("end effector max error, last period [mm]", ee_mm)] if ee_mm is not None else []
    for name, unit, v in per_joint:
        f, shown = _scale(unit)
        panels.append((f"max_t |e_{name}|, last period [{shown}]", f * np.asarray(v, float)))
    panels.append(
        (
            "‖(max_t |e_1|, …, max_t |e_n|)‖₂, last period [rad and m mixed, as the bound]",
            norm,
        )
    )
    fig = Figure(figsize=(7, 2.2 * len(panels)), layout="constrained")
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    for ax, (label, v) in zip(axes, panels, strict=True):
        v = np.asarray(v, dtype=float)
        ax.hist(v, bins=bins, color="C0", alpha=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("samples")
        ax.yaxis.get_major_locator().set_params(integer=True)
        ax.set_title(f"n = {v.size}, diverged = {n_diverged} (left out)", fontsize=8, loc="right")
        ax.grid(True, alpha=0.3)
    ax = axes[-1]
    if bound is not None and bound.get("ultimate_bound") is not None:
        b = bound["ultimate_bound"]
        ax.axvline(b, color="C3", lw=1.5)
        below = int(np.sum(np.asarray(norm) <= b))
        inp = bound.get("inputs", {})
        src = sorted({inp[k]["source"] for k in ("L0", "L1", "L2", "lambda_max_M") if k in inp})
        ax.text(
            b, ax.get_ylim()[1] * 0.9, f" {bound['convention']} bound {b:.3g}\n {below} of "
            f"{np.size(norm)} below" + (f"\n L0-L2, λ_max(M): {', '.join(src)}" if src else ""),
            color="C3", fontsize=8, va="top",
        )  # fmt: skip
        ax.set_xlim(0, max(ax.get_xlim()[1], 1.05 * b))
    elif bound is not None:
        ax.text(0.98, 0.9, f"{bound['convention']}: no valid bound", transform=ax.transAxes,
                ha="right", color="C3", fontsize=8)  # fmt: skip
    fig.suptitle(title or "last-period error over the samples")
    return fig


def save(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` atomically at 120 dpi (``plots.save``)."""
    from smrlc_jax.plots import save

    return save(fig, path, dpi=120)

"""``smrlc compare``: overlay ``smrlc simulate`` results and print how they differ.

    smrlc compare A.json B.json [C.json ...] [--out FIG.png] [--no-figure] [--force]

Every file must be a ``smrlc simulate`` result of the same plant (same joints, same units). The
first file is the reference: the tables give each run's last-period max|e| and RMS e per joint
(mrad for revolute, mm for prismatic joints) and its ratio to the reference's, and list the
settings in which the runs' configs differ. The figure overlays the per-period max|e| and RMS e
of all runs, one panel per joint (and one for the end effector when every run has it), log y.
Runs of different lengths are allowed: each is compared at its own last period.

Nothing here imports JAX; no simulation is run.
"""

from __future__ import annotations

from pathlib import Path

OUT_ROOT = Path("results/compare")


def add_arguments(p) -> None:
    p.add_argument(
        "files", metavar="FILE", nargs="+", help="smrlc simulate JSON results (two or more)"
    )
    p.add_argument(
        "--out",
        metavar="FIG.png",
        help=f"the overlay figure (default {OUT_ROOT}/<first>_vs_<second>[...].png)",
    )
    p.add_argument("--no-figure", action="store_true", help="print the tables only")
    p.add_argument("--force", action="store_true", help="replace an existing figure")


def _error(msg: str) -> Exception:
    from smrlc_jax.cli import UsageError

    return UsageError(msg)


def _plant(rec: dict) -> str | None:
    return ((rec.get("config") or {}).get("experiment") or {}).get("plant")


def load_runs(files: list[str]) -> dict[str, dict]:
    """Read and check the files: {label: record}. Labels are the file stems (the paths where two
    stems are the same). ``UsageError`` for fewer than two files, a file that is not a simulate
    result, or runs of different plants or joints."""
    from smrlc_jax import cli_show

    if len(files) < 2:
        raise _error(f"give two or more simulate results to compare (got {len(files)})")
    recs = []
    for f in files:
        p, obj = cli_show.read(f)
        k = cli_show.kind(obj)
        if k != "simulate":
            what = (
                f"a results file of smrlc {k}"
                if k
                else "not a results file of smrlc (no known keys)"
            )
            raise _error(
                f"{str(p)!r} is {what}; compare takes the JSON files that smrlc simulate writes"
            )
        missing = [key for key in ("joint_units", "controller", "reaching") if key not in obj] + [
            key for key in ("max_abs_error", "rms_error") if key not in obj["per_period"]
        ]
        if missing:
            raise _error(f"{str(p)!r} is an incomplete simulate result: no {', '.join(missing)}")
        recs.append((p, obj))
    p0, r0 = recs[0]
    for p, r in recs[1:]:
        if _plant(r) != _plant(r0):
            raise _error(
                f"{str(p)!r} is a run of plant {_plant(r)!r}, {str(p0)!r} of plant "
                f"{_plant(r0)!r}: compare runs of one plant"
            )
        if (r["joint_names"], r["joint_units"]) != (r0["joint_names"], r0["joint_units"]):
            raise _error(
                f"{str(p)!r} has joints {r['joint_names']} ({r['joint_units']}), {str(p0)!r} "
                f"has {r0['joint_names']} ({r0['joint_units']}): compare runs of the same joints"
            )
    stems = [p.stem for p, _ in recs]
    labels = [
        str(p) if stems.count(p.stem) > 1 else p.stem for p, _ in recs
    ]  # fmt: skip
    if len(set(labels)) < len(labels):
        raise _error("the same file is given twice; give each run once")
    return {label: r for label, (_, r) in zip(labels, recs, strict=True)}


def _last(rec: dict, key: str) -> list[float | None]:
    """Last period's (n,) values of per_period[key] (None where non-finite)."""
    rows = rec["per_period"][key]
    return list(rows[-1]) if rows else [None] * len(rec["joint_names"])


def _cell(value, ref) -> str:
    if value is None:
        return "diverged"
    if ref is None or ref == 0:
        return f"{value:.4g}"
    return f"{value:.4g} (×{value / ref:.3g})"


def _flatten(d, prefix=""):
    out = {}
    for k, v in (d or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(runs: dict[str, dict]) -> dict[str, list]:
    """{dotted config key: [value of each run]} for the keys whose values differ (a key missing
    from a run's config counts as None)."""
    flat = [_flatten(r.get("config")) for r in runs.values()]
    keys = sorted(set().union(*flat))
    return {k: [f.get(k) for f in flat] for k in keys if len({repr(f.get(k)) for f in flat}) > 1}


def tables(runs: dict[str, dict]) -> str:
    """The text ``smrlc compare`` prints: last-period max|e| and RMS e per joint with ratios to
    the first run, the end-effector error when all runs have it, and the config differences."""
    from smrlc_jax.plots import joint_scale

    labels = list(runs)
    r0 = runs[labels[0]]
    names, units = r0["joint_names"], r0["joint_units"]
    scales = [joint_scale(u) for u in units]
    width = max(12, *(len(label) for label in labels))
    lines = [f"{len(runs)} runs of plant {_plant(r0)!r}; ratios (×) are to {labels[0]}"]
    head = f"{'run':<{width}}  {'periods':>7}  " + "  ".join(
        f"{f'{n} [{s}]':>22}" for n, (_, s) in zip(names, scales, strict=True)
    )
    for key, what in (("max_abs_error", "max|e|"), ("rms_error", "RMS e")):
        lines += ["", f"last-period {what} per joint", head]
        ref = _last(r0, key)
        for label in labels:
            rec = runs[label]
            vals = _last(rec, key)
            cells = []
            for v, v0, (k, _) in zip(vals, ref, scales, strict=True):
                cells.append(_cell(None if v is None else k * v, None if v0 is None else k * v0))
            lines.append(
                f"{label:<{width}}  {rec['periods']:>7}  " + "  ".join(f"{c:>22}" for c in cells)
            )
    if all("ee_max_error_mm" in r["per_period"] for r in runs.values()):
        lines += ["", "last-period end-effector max error [mm]"]
        ref = r0["per_period"]["ee_max_error_mm"][-1]
        for label in labels:
            ee = runs[label]["per_period"]["ee_max_error_mm"][-1]
            lines.append(f"{label:<{width}}  {_cell(ee, ref):>22}")
    diff = config_differences(runs)
    lines += ["", "settings that differ" if diff else "the configs are the same"]
    for key, vals in list(diff.items())[:20]:
        lines.append(f"  {key}: " + " | ".join(_short(v) for v in vals))
    if len(diff) > 20:
        lines.append(f"  ... and {len(diff) - 20} more keys")
    diverged = [label for label in labels if runs[label].get("diverged")]
    if diverged:
        lines.append(f"DIVERGED (their numbers are not results): {', '.join(diverged)}")
    return "\n".join(lines)


def _short(v) -> str:
    text = repr(v) if not isinstance(v, float) else f"{v:g}"
    return text if len(text) <= 40 else text[:37] + "..."


def default_out(labels: list[str]) -> Path:
    stems = [Path(label).stem for label in labels]
    name = f"{stems[0]}_vs_{stems[1]}"
    if len(stems) > 2:
        name += f"_and_{len(stems) - 2}_more"
    return OUT_ROOT / f"{name}.png"


def run(args) -> int:
    from smrlc_jax.results import check_writable

    if args.out and Path(args.out).suffix.lower() != ".png":
        raise _error(f"--out {args.out!r}: the figure is a PNG; give a name ending in .png")
    runs = load_runs(args.files)
    out = None
    if not args.no_figure:
        out = Path(args.out) if args.out else default_out(list(runs))
        check_writable(out, force=args.force)
    print(tables(runs))
    if out is not None:
        from smrlc_jax import plots

        r0 = next(iter(runs.values()))
        ee = None
        if all("ee_max_error_mm" in r["per_period"] for r in runs.values()):
            ee = {label: r["per_period"]["ee_max_error_mm"] for label, r in runs.items()}
        plots.error_per_period(
            {label: r["per_period"] for label, r in runs.items()},
            r0["joint_names"],
            r0["joint_units"],
            out,
            title=f"per-period error of {len(runs)} runs",
            ee=ee,
        )
        print(f"wrote {out}")
    return 0

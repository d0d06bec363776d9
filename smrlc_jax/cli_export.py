"""``smrlc export``: the SMRLC controller of a config or a simulate result, for a real controller.

    smrlc export RESULT --format json|csv|c --out DIR [--c-type double|float]
        [--run TRAJECTORY/RUN] [--zero-coefficients] [--force]

RESULT: an experiment TOML (a ``tuned.toml`` from ``smrlc tune`` is one), a ``smrlc simulate``
JSON result (its embedded config), or a ``smrlc reproduce`` run (its folder or its
``summary.json``; ``--run TRAJECTORY/RUN`` picks one of its SMRLC runs, e.g. ``circle/smrlc``). The learned coefficients are those after the config's
periods, simulated again here with its plant, disturbance and seed (``--zero-coefficients``:
zeros). Files (``smrlc_jax.export``, ``docs/export.md``):

- json: ``controller.json`` (gains, learning tables and layout, coefficients, feedforward
  over one period, provenance);
- csv: ``gains.csv``, ``u_loc.csv``, ``w_loc.csv``, ``block_start.csv``, ``coefficients.csv``,
  ``feedforward.csv`` (each with a provenance comment line) and ``controller_meta.json``;
- c: ``smrlc_controller.h`` and ``smrlc_controller.c`` (C99, libm only; the calling contract
  is in the header).

Every file records the config, the versions, the seed and a hash of the plant's parameters.
"""

from __future__ import annotations

import json
from pathlib import Path

from smrlc_jax.validate import ConfigError


def add_arguments(p) -> None:
    p.add_argument(
        "result",
        help="experiment TOML (e.g. a tuned.toml), a simulate JSON result, or a reproduce run "
        "(its folder or summary.json, with --run)",
    )
    p.add_argument("--format", choices=("json", "csv", "c"), required=True, help="what to write")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--c-type", choices=("double", "float"), default="double", help="C arithmetic (--format c)"
    )
    p.add_argument(
        "--zero-coefficients",
        action="store_true",
        help="export zero learned coefficients (no simulation) instead of those after the "
        "config's periods",
    )
    p.add_argument(
        "--run",
        metavar="TRAJECTORY/RUN",
        help="which run of a reproduce result to export (e.g. circle/smrlc; the error lists them)",
    )
    p.add_argument("--force", action="store_true", help="replace existing files in --out")


def load_result(path: Path, run: str | None = None):
    """The config of an experiment TOML, of a simulate JSON result, or of one run (``run``:
    'trajectory/run') of a reproduce result (its folder or its summary.json); ``ConfigError``
    naming what to give otherwise."""
    from smrlc_jax import config

    if path.is_dir():
        if not (path / "summary.json").is_file():
            raise ConfigError(
                f"{str(path)!r} is a folder without a summary.json: give an experiment TOML, a "
                "simulate JSON result or a `smrlc reproduce` output folder"
            )
        path = path / "summary.json"
    if not path.exists():
        raise ConfigError(f"{str(path)!r} does not exist")
    if path.suffix == ".toml":
        if run is not None:
            raise ConfigError(f"--run {run!r} is for a reproduce result; {str(path)!r} is a TOML")
        return config.load(path)
    if path.suffix != ".json":
        raise ConfigError(f"{str(path)!r}: give a .toml experiment or a .json simulate result")
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"{str(path)!r} is not JSON: {err}") from None
    if isinstance(rec, dict) and rec.get("command") == "smrlc reproduce":
        name, table = _reproduce_run(rec, run, path)
        return config.from_dict(table, name=name, base_dir=path.parent)
    if run is not None:
        raise ConfigError(f"--run {run!r} is for a reproduce result; {str(path)!r} is not one")
    if not isinstance(rec, dict) or not isinstance(rec.get("config"), dict):
        raise ConfigError(
            f"{str(path)!r} has no 'config': give a `smrlc simulate` JSON result (it embeds "
            "its config), a reproduce result or an experiment TOML"
        )
    return config.from_dict(rec["config"], name=path.stem, base_dir=path.parent)


def _reproduce_run(rec: dict, run: str | None, path: Path) -> tuple[str, dict]:
    """(name, resolved config) of the run 'trajectory/run' of a reproduce summary."""
    runs = {
        f"{r.get('trajectory')}/{r.get('run')}": r
        for r in rec.get("runs", [])
        if isinstance(r, dict) and isinstance(r.get("config"), dict)
    }
    smrlc = [k for k, r in runs.items() if r.get("controller") == "smrlc"]
    if run is None:
        raise ConfigError(
            f"{str(path)!r} is a reproduce result with {len(runs)} runs: choose one with --run "
            f"(SMRLC runs: {', '.join(smrlc) or 'none'})"
        )
    if run not in runs:
        raise ConfigError(
            f"--run {run!r} is not a run of {str(path)!r}; its SMRLC runs: "
            f"{', '.join(smrlc) or 'none'}"
        )
    if runs[run].get("controller") != "smrlc":
        raise ConfigError(
            f"--run {run!r} is a {runs[run].get('controller')} run: the exporter writes the SMRLC "
            f"controller; choose one of {', '.join(smrlc) or 'none'}"
        )
    return run.replace("/", "_"), runs[run]["config"]


OUTPUTS = {
    "json": ["controller.json"],
    "csv": [
        "gains.csv",
        "u_loc.csv",
        "w_loc.csv",
        "block_start.csv",
        "coefficients.csv",
        "feedforward.csv",
        "controller_meta.json",
    ],  # fmt: skip
    "c": ["smrlc_controller.h", "smrlc_controller.c"],
}


def run(args) -> int:
    from smrlc_jax import export
    from smrlc_jax.results import check_writable, provenance

    src = Path(args.result)
    cfg = load_result(src, args.run)
    if cfg.experiment.controller != "smrlc":  # before anything is written
        raise ConfigError(export.not_smrlc(cfg.experiment.controller))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file; give a folder")
    for f in OUTPUTS[args.format]:  # before any compute: nothing a user wrote is replaced
        check_writable(out / f, force=args.force)
    prov = {
        "source": str(src),
        "plant": cfg.experiment.plant.name,
        "plant_sha256": export.plant_hash(cfg),
        "seed": cfg.seed,
        **provenance(config=cfg.resolved, seed=cfg.seed),
    }
    try:
        tab = export.controller_tables(cfg, learned=not args.zero_coefficients, provenance=prov)
    except export.ExportError as err:
        raise ConfigError(str(err)) from None
    out.mkdir(parents=True, exist_ok=True)
    if args.format == "json":
        files = export.write_json(tab, out)
    elif args.format == "csv":
        files = export.write_csv(tab, out)
    else:
        files = export.write_c(tab, out, args.c_type)
    lay = tab["layout"]
    what = "learned after" if tab["coefficients"]["learned"] else "zero, not"
    print(
        f"{cfg.name}: SMRLC on {tab['n']} joints at dt = {tab['dt']} s, learning every "
        f"{tab['a']} steps over {tab['learning']['M']} coefficients "
        f"({'banded' if lay['banded'] else 'dense'}: {lay['n_blocks']} blocks of {lay['R']} "
        f"steps, band {lay['B']}); coefficients {what} {cfg.experiment.periods} simulated periods"
    )
    print(f"wrote {', '.join(str(f) for f in files)}")
    return 0

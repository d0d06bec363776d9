"""``smrlc export``: the SMRLC controller of a config or a simulate result, for a real controller.

    smrlc export RESULT --format json|csv|c --out DIR [--c-type double|float]
        [--zero-coefficients] [--force]

RESULT: an experiment TOML (a ``tuned.toml`` from ``smrlc tune`` is one) or a ``smrlc simulate``
JSON result (its embedded config). The learned coefficients are those after the config's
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
    p.add_argument("result", help="experiment TOML (e.g. a tuned.toml) or a simulate JSON result")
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
    p.add_argument("--force", action="store_true", help="replace existing files in --out")


def load_result(path: Path):
    """The config of an experiment TOML or of a simulate JSON result (``ConfigError`` else)."""
    from smrlc_jax import config

    if path.is_dir():
        raise ConfigError(
            f"{str(path)!r} is a folder (a reproduce run holds several experiments): give one "
            "experiment TOML or one simulate JSON result"
        )
    if not path.exists():
        raise ConfigError(f"{str(path)!r} does not exist")
    if path.suffix == ".toml":
        return config.load(path)
    if path.suffix == ".json":
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise ConfigError(f"{str(path)!r} is not JSON: {err}") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("config"), dict):
            raise ConfigError(
                f"{str(path)!r} has no 'config': give a `smrlc simulate` JSON result (it embeds "
                "its config) or an experiment TOML"
            )
        return config.from_dict(rec["config"], name=path.stem, base_dir=path.parent)
    raise ConfigError(f"{str(path)!r}: give a .toml experiment or a .json simulate result")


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
    cfg = load_result(src)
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

"""The theorem's inputs and their provenance, assembled once for ``smrlc bound``, ``tune``, ``sweep``.

The ultimate bound (``theorem.bound``, docs/theory.md §5) needs the Condition-3 constants L0,
L1, L2 (‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖), λ_max(M) and, with the boundary-layer law, Σ q_i δ_i. Each
command gets the constants its own way (options, a tuning config, a sweep config, a fit), but
all of them turn those into a number here, by ``evaluate``: the same constants, gains and
reaching law give the same bound (float64) in every command, and every report says where each
constant came from and in which units.

Where a constant comes from (``Constant.source``):

- ``"given"``: the user wrote it (a command-line option, ``[tune.bound]``, a sweep's ``[bound]``);
- ``"illustrative"``: the example values of docs/theory.md §5 (``ILLUSTRATIVE``: L0 = 2, L1 = L2
  = 0.1, λ_max(M) = 5), which ``smrlc tune`` uses when its config gives none. They are not a
  fit to any plant, so a bound from them says what the theorem would give for such a plant;
- ``"fitted"``: computed from the plant, path and disturbance model (``smrlc_jax.condition3``).

An experiment config may carry a ``[bound]`` table (``smrlc tune`` writes one into
``tuned.toml``: the constants its bound used, with their sources), which ``smrlc bound`` then
uses as they are; see ``parse_table``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from smrlc_jax.validate import ConfigError

CONSTANTS = ("L0", "L1", "L2", "lambda_max_M")
SOURCES = ("given", "illustrative", "fitted")
ILLUSTRATIVE = {"L0": 2.0, "L1": 0.1, "L2": 0.1, "lambda_max_M": 5.0}
"""docs/theory.md §5's example values: not a fit to any plant."""

SYMBOL = {"L0": "L0", "L1": "L1", "L2": "L2", "lambda_max_M": "λ_max(M)"}
ILLUSTRATIVE_NOTE = "docs/theory.md §5's example values, not fitted to this plant"
TABLE_KEYS = {*CONSTANTS, "sigma_s", "source"}

_FORCE = {"rad": "N·m", "m": "N"}
_MASS = {"rad": "kg m²", "m": "kg"}


@dataclass(frozen=True)
class Constant:
    """One input of the bound: its value (SI), where it came from (``SOURCES``) and a detail
    (e.g. "--L0", "[tune.bound]", "over the trajectory")."""

    value: float
    source: str
    detail: str = ""

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f"source {self.source!r} unknown; use one of {SOURCES}")

    def as_dict(self, unit: str) -> dict:
        out = {"value": float(self.value), "source": self.source, "unit": unit}
        if self.detail:
            out["detail"] = self.detail
        return out


def units(joint_units) -> dict[str, str]:
    """Unit strings of L0, L1, L2, λ_max(M), ε, the layer offset and the bound (key "e").

    joint_units: the plant's ("rad" | "m", ...). With rotary and prismatic joints mixed, the
    norms in Condition 3 and in the bound mix units, and the strings say so.
    """
    kinds = list(dict.fromkeys(joint_units))
    if len(kinds) == 1 and kinds[0] in _FORCE:
        u = kinds[0]
        f = _FORCE[u]
        return {
            "L0": f,
            "L1": f"{f} s/{u}",
            "L2": f"{f}/{u}",
            "lambda_max_M": _MASS[u],
            "epsilon": "W",
            "layer_offset": "W",
            "e": u,
        }
    if set(kinds) <= set(_FORCE):
        return {
            "L0": "N·m|N",
            "L1": "N·m s/rad|N s/m",
            "L2": "N·m/rad|N/m",
            "lambda_max_M": "kg m²|kg",
            "epsilon": "W",
            "layer_offset": "W",
            "e": f"joint units ({' and '.join(kinds)} mixed)",
        }
    return dict.fromkeys([*CONSTANTS, "epsilon", "layer_offset", "e"], "SI units of the joints")


def illustrative(detail: str = "default") -> dict[str, Constant]:
    """The ``ILLUSTRATIVE`` constants, each labelled "illustrative"."""
    return {k: Constant(v, "illustrative", detail) for k, v in ILLUSTRATIVE.items()}


def parse_table(table, where: str = "[bound]") -> dict:
    """Validate an experiment config's ``[bound]`` table; returns it with plain floats.

    Keys: L0, L1, L2 (≥ 0), lambda_max_M (> 0), sigma_s (> 0), and ``source``: one of
    ``SOURCES`` for all the constants, or a table {constant: source}; default "given".
    ``ConfigError`` naming the key on bad input.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    bad = sorted(set(table) - TABLE_KEYS)
    if bad:
        raise ConfigError(f"unknown key(s) {bad} in {where}; allowed: {sorted(TABLE_KEYS)}")
    out: dict = {}
    for k in (*CONSTANTS, "sigma_s"):
        if k not in table:
            continue
        v = table[k]
        strict = k in ("lambda_max_M", "sigma_s")
        ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
        if not ok or (v <= 0 if strict else v < 0):
            raise ConfigError(
                f"{where}.{k} = {v!r} must be a finite number {'>' if strict else '≥'} 0"
            )
        out[k] = float(v)
    src = table.get("source", "given")
    present = [k for k in CONSTANTS if k in out]
    if isinstance(src, str):
        if src not in SOURCES:
            raise ConfigError(f"{where}.source = {src!r}; allowed: {list(SOURCES)}")
        src = dict.fromkeys(present, src)
    if not isinstance(src, dict):
        raise ConfigError(f"{where}.source = {src!r}: give one of {list(SOURCES)} or a table")
    extra = sorted(set(src) - set(present))
    if extra:
        raise ConfigError(f"{where}.source names {extra}, which {where} does not give")
    for k, s in src.items():
        if s not in SOURCES:
            raise ConfigError(f"{where}.source.{k} = {s!r}; allowed: {list(SOURCES)}")
    if present:
        out["source"] = {k: src.get(k, "given") for k in present}
    return out


def from_table(table: dict | None, detail: str = "config [bound]") -> dict[str, Constant]:
    """The constants of a table validated by ``parse_table`` (those it gives)."""
    if not table:
        return {}
    src = table.get("source", {})
    return {k: Constant(table[k], src.get(k, "given"), detail) for k in CONSTANTS if k in table}


def as_table(constants: dict[str, Constant], sigma_s: float | None = None) -> dict:
    """The ``[bound]`` table (TOML-able) that gives ``constants`` back through ``from_table``."""
    out = {k: float(constants[k].value) for k in CONSTANTS if k in constants}
    if sigma_s is not None:
        out["sigma_s"] = float(sigma_s)
    out["source"] = {k: constants[k].source for k in CONSTANTS if k in constants}
    return out


def evaluate(
    gains,
    constants: dict[str, Constant],
    *,
    reaching: str,
    joint_units,
    convention: str = "sound",
    objective: str = "bound",
    sigma_s: float | None = None,
) -> dict:
    """The theorem's bound for ``gains`` (``Gains``, (n,) each) and ``constants`` (all of
    ``CONSTANTS``), in float64, as ``theorem.bound_report``'s dict plus provenance.

    reaching: the controller's reaching law ("boundary" adds Σ q_i δ_i to ε, by
    ``theorem.inputs_for``). When R is not positive definite, gamma, sigma_d/τ/β are 0 and
    ultimate_bound is None (valid False). Added keys: ``inputs`` (L0, L1, L2, lambda_max_M, each
    {value, source, unit[, detail]}, and layer_offset {value, unit, source}), ``unit`` (of the
    ultimate bound: the joint units), ``epsilon_unit``.
    """
    import jax

    from smrlc_jax import theorem
    from smrlc_jax.gains import Gains

    missing = [k for k in CONSTANTS if k not in constants]
    if missing:
        raise ValueError(f"the bound needs {missing}")
    with jax.enable_x64(True):
        g64 = Gains(*(np.asarray(x, np.float64) for x in gains))
        values = [float(constants[k].value) for k in CONSTANTS]
        inputs = theorem.inputs_for(g64, reaching, *values, sigma_s=sigma_s)
        report = theorem.bound_report(theorem.bound(g64, inputs, convention, objective=objective))
        offset = float(inputs.layer_offset)
    if not (report["R_positive_definite"] and report["valid"]):
        for k in ("sigma_d", "sigma_tau", "sigma_beta", "gamma"):
            report[k] = 0.0
        report["ultimate_bound"] = None
        report["valid"] = False
    u = units(joint_units)
    report["inputs"] = {k: constants[k].as_dict(u[k]) for k in CONSTANTS}
    report["inputs"]["layer_offset"] = {
        "value": offset,
        "unit": u["layer_offset"],
        "source": f"reaching = {reaching!r}"
        + (": Σ q_i δ_i from the gains" if reaching == "boundary" else ": exact sgn, 0"),
    }
    report["unit"] = u["e"]
    report["epsilon_unit"] = u["epsilon"]
    return report


def format_bound(report: dict | None, digits: int = 4) -> str:
    """The ultimate bound with its unit, "0.002274 joint units (rad and m mixed)", or "none (...)"."""
    if not report:
        return "none"
    b = report.get("ultimate_bound")
    if b is None:
        return "none (R is not positive definite: the theorem gives no bound)"
    unit = report.get("unit")
    return f"{b:.{digits}g}" + (f" {unit}" if unit else "")


def describe_inputs(report: dict, digits: int = 4) -> str:
    """One line: each constant with its unit, then the sources (grouped), e.g. "L0, L1, L2
    fitted (Condition-3 fit on the box); λ_max(M) given (--lambda-max-M)"."""
    inp = report.get("inputs", {})
    if not all(isinstance(inp.get(k), dict) and "source" in inp[k] for k in CONSTANTS):
        return "constants: not recorded"
    vals = ", ".join(
        f"{SYMBOL[k]} = {inp[k]['value']:.{digits}g} {inp[k].get('unit', '')}".rstrip()
        for k in CONSTANTS
    )
    groups: dict[tuple[str, str], list[str]] = {}
    for k in CONSTANTS:
        groups.setdefault((inp[k]["source"], inp[k].get("detail", "")), []).append(SYMBOL[k])
    src = "; ".join(
        f"{', '.join(names)} {source}"
        + (f" ({detail})" if detail else "")
        + (f": {ILLUSTRATIVE_NOTE}" if source == "illustrative" else "")
        for (source, detail), names in groups.items()
    )
    mixed = "|" in inp["L0"].get("unit", "")
    return f"{vals}{' (rotary|prismatic joints)' if mixed else ''}; {src}"

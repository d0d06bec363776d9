"""Checks of user input shared by the config reader, the tuner's config and the disturbance
specs: every failure names the key (``where``, e.g. ``[timing].dt``) and what is allowed.
Raised before any compute; the CLI turns a ``ConfigError`` into exit code 2."""

from __future__ import annotations

import math

import numpy as np


class ConfigError(ValueError):
    """A bad config value; the message names the key and what is allowed."""


def check_keys(where: str, table: dict, allowed) -> None:
    """Refuse keys of ``table`` (the TOML table ``[where]``) that are not in ``allowed``."""
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(f'[{where}].{k}' for k in unknown)}; "
            f"allowed in [{where}]: {sorted(allowed)}"
        )


def number(where, value, *, positive=False, nonneg=False, integer=False, allow_inf=False):
    """A scalar TOML number (not a bool or string), finite unless ``allow_inf``; int if
    ``integer`` (a whole float such as 5.0 is accepted)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where} = {value!r} must be a number")
    if integer and not float(value).is_integer():
        raise ConfigError(f"{where} = {value!r} must be a whole number")
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ConfigError(f"{where} = {value!r} must be finite")
    if positive and value <= 0:
        raise ConfigError(f"{where} = {value!r} must be > 0")
    if nonneg and value < 0:
        raise ConfigError(f"{where} = {value!r} must be ≥ 0")
    return int(value) if integer else float(value)


def choice(where, value, allowed):
    """``value`` if it is one of ``allowed``."""
    if value not in allowed:
        raise ConfigError(f"{where} = {value!r}; allowed: {list(allowed)}")
    return value


def numeric_array(where, value, *, error: type[Exception] = ConfigError) -> np.ndarray:
    """A number or (nested) list of numbers as a finite float64 array; bools and strings are
    refused (NumPy would read True as 1.0). ``error`` is the exception type raised."""
    flat = np.ravel(np.asarray(value, dtype=object))
    if any(isinstance(x, str | bool) for x in flat):
        raise error(f"{where} = {value!r} must be a number or a list of numbers")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise error(f"{where} = {value!r} must be a number or a list of numbers") from None
    if not np.all(np.isfinite(arr)):
        raise error(f"{where} = {value!r} must be finite")
    return arr

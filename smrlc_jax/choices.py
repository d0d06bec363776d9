"""The names a user chooses between (controllers, learning laws, reaching laws, SMC scalings,
precisions), importable without JAX so that the ``smrlc`` command can offer them as argparse
choices before it imports anything heavy.

The modules that implement them keep their own tuples (``control.feedback.CONTROLLERS``,
``control.learning.LAWS``, ``control.sliding.REACHING``, ``control.feedback.SMC_SCALINGS``,
``sim.DTYPES``); tests/test_cli_simulate.py checks that these copies equal them.
"""

from __future__ import annotations

CONTROLLERS = ("pd", "smc", "smrlc")
LAWS = ("nodal", "messner", "direct")
REACHING = ("sign", "boundary")
SMC_SCALINGS = ("literal", "normalized")
DTYPES = ("float32", "float64")

APPLIES_TO = {
    "--learning": ("smrlc",),
    "--reaching": ("smc", "smrlc"),
    "--smc-scaling": ("smc",),
}
"""Controller options -> the controllers that use them (PD has no learning, reaching law or
model; only the SMC has a model to scale by)."""


def inapplicable(controller: str, given: dict[str, object]) -> list[str]:
    """The options of ``given`` (flag -> value, None when not given) that ``controller`` does not
    use, as phrases such as "--learning messner (smrlc only)"; empty when all apply."""
    out = []
    for flag, value in given.items():
        users = APPLIES_TO[flag]
        if value is not None and controller not in users:
            out.append(f"{flag} {value} ({' and '.join(users)} only)")
    return out

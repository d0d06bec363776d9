"""Tune SMRLC gains from a tuning config: the same as ``smrlc tune``.

    python tuning/optimize_gains.py --config tuning/configs/rtz_circle_sim.toml [--steps N]
                                    [--out DIR] [--force] [--no-baseline] [--quiet]

The config format and the outputs are described in ``tuning/README.md``.
"""

import sys

from smrlc_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["tune", *sys.argv[1:]]))

"""``python -m smrlc_jax`` is the ``smrlc`` command."""

import sys

from smrlc_jax.cli import main

sys.exit(main())

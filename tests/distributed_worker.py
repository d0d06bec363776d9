"""One process of a multi-process ``smrlc sweep`` for tests/test_distributed.py.

    python tests/distributed_worker.py OUT_WHOLE OUT_RESUMED -- SMRLC_SWEEP_ARGS...

runs, in this one process (so that the chunk program is compiled once):

1. the sweep into OUT_WHOLE;
2. the sweep into OUT_RESUMED, with Ctrl-C simulated right after the first chunk (in every
   process at the same chunk, as a terminal's Ctrl-C reaches a local launcher's processes);
3. the same sweep with ``--resume``, which finishes OUT_RESUMED.

It prints one line ``exit codes: A B C`` and exits 0 when they are 0, 130 and 0.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smrlc_jax import cli, cli_sweep  # noqa: E402


def main(argv: list[str]) -> int:
    whole, resumed, sep, *args = argv
    assert sep == "--", argv
    codes = [cli.main(["sweep", *args, "--out", whole])]
    update = cli_sweep._Progress.update
    calls = {"n": 0}

    def interrupt_after_first(self, rate):
        calls["n"] += 1
        if calls["n"] == 1:
            raise KeyboardInterrupt
        update(self, rate)

    cli_sweep._Progress.update = interrupt_after_first
    try:
        codes.append(cli.main(["sweep", *args, "--out", resumed]))
    finally:
        cli_sweep._Progress.update = update
    codes.append(cli.main(["sweep", *args, "--out", resumed, "--resume"]))
    print("exit codes:", *codes, flush=True)
    return 0 if codes == [0, 130, 0] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

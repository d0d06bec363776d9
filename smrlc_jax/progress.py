"""Progress on stderr for every ``smrlc`` command: a bar with ETA, or an elapsed-time line.

``Progress(total, desc, unit)`` counts units of work (steps, chunks, simulations) with tqdm's
bar and ETA; ``Progress(None, desc, estimate_s=…)`` is for one computation that cannot report
its progress (``smrlc simulate``'s single compiled call): it shows the elapsed time beside the
estimate, refreshed by ``tick()`` (``interrupt.call`` calls it while it waits). Without tqdm,
plain lines on stderr: one every tenth of the total, or the estimate once. ``quiet``: nothing.
"""

from __future__ import annotations

import sys
import time


def format_seconds(s: float) -> str:
    """'42 s', '7.5 min', '3.2 h', '2.1 days' (s: seconds)."""
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


class Progress:
    """A progress bar (total units) or an elapsed-time line (total None) on stderr.

    total: units of work, or None for one computation of unknown progress; desc: the label;
    unit: what one unit is ('step', 'chunk', 'run'); initial: units already done (a resumed
    run); estimate_s: the expected seconds (shown on the elapsed-time line); quiet: no output.
    """

    def __init__(
        self,
        total: int | None,
        desc: str,
        unit: str = "step",
        *,
        quiet: bool = False,
        initial: int = 0,
        estimate_s: float | None = None,
    ):
        self.total, self.desc, self.unit, self.quiet = total, desc, unit, quiet
        self.n = initial
        self.bar = None
        self._t0 = time.monotonic()
        self._last_tick = 0.0
        if quiet:
            return
        try:
            from tqdm import tqdm
        except ImportError:
            if total is None and estimate_s is not None:
                print(f"{desc}: estimated {format_seconds(estimate_s)}", file=sys.stderr)
            return
        if total is None:
            est = "" if estimate_s is None else f" (estimated {format_seconds(estimate_s)})"
            self.bar = tqdm(
                total=None, desc=desc, file=sys.stderr, dynamic_ncols=True,
                bar_format="{desc}: {elapsed} elapsed" + est,
            )  # fmt: skip
        else:
            self.bar = tqdm(
                total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr,
                dynamic_ncols=True,
            )  # fmt: skip

    def update(self, n: int = 1, postfix: dict | str | None = None) -> None:
        """n more units done; postfix: figures to show beside the bar (a dict or a string)."""
        self.n += n
        if self.quiet:
            return
        if self.bar is not None:
            if isinstance(postfix, dict):
                self.bar.set_postfix(postfix, refresh=False)
            elif postfix is not None:
                self.bar.set_postfix_str(postfix, refresh=False)
            self.bar.update(n)
            return
        if self.total and (self.n == 1 or self.n % max(1, self.total // 10) == 0):
            text = postfix if isinstance(postfix, str) else ""
            if isinstance(postfix, dict):
                text = " ".join(f"{k} {v}" for k, v in postfix.items())
            print(
                f"{self.desc}: {self.n}/{self.total} {self.unit}s {text}".rstrip(), file=sys.stderr
            )

    def tick(self) -> None:
        """Refresh the elapsed time (at most twice a second; every 30 s when stderr is no
        terminal)."""
        now = time.monotonic()
        every = 0.5 if sys.stderr.isatty() else 30.0  # a log file gets a line every 30 s
        if self.bar is not None and now - self._last_tick >= every:
            self._last_tick = now
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

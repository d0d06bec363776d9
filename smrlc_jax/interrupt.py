"""Ctrl-C for the ``smrlc`` commands: a SIGINT handler that only sets a flag.

Python's default handler raises ``KeyboardInterrupt`` wherever the main thread happens to be,
which can be inside JAX while it traces, compiles or calls back from XLA; the process then
unwound through a half-done JAX call, and exiting with XLA's threads still at work ended in a
segmentation fault (exit -11) in some tries. Here the handler records the request and says so
on stderr in one line; the command stops at its next boundary (a step, a chunk, a batch of
simulations), where nothing of JAX's is in flight, and exits with status 130.

Long JAX calls run through ``call``: in a worker thread, while the main thread waits in short
slices, so that the handler runs at once. A command declares one of two ways to stop:

- at once (``graceful=None``; ``simulate``, ``reproduce``): a request during ``call`` flushes
  stdout and stderr and ends the process with ``os._exit(130)``: no Python unwinding and no
  interpreter shutdown while XLA works, so no crash; nothing is half-written (results files are
  written atomically, after the computation);
- after the current unit (``graceful`` says which, e.g. "this optimiser step"; ``tune``,
  ``sweep``): ``call`` lets the unit finish and the command's ``check`` raises ``Interrupted``
  after it has saved its state; a second Ctrl-C stops at once as above.

Without ``handling_sigint`` (a program or notebook that imports smrlc_jax) nothing changes:
``call`` calls the function directly and ``check`` does nothing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

EXIT_CODE = 130
"""128 + SIGINT: the status a shell gives a command stopped by Ctrl-C."""

POLL_S = 0.1
"""How often the main thread looks up from a ``call`` (seconds)."""


class Interrupted(KeyboardInterrupt):
    """Raised by ``check`` at a boundary after Ctrl-C; its one-line notice is already out."""


class _State:
    def __init__(self):
        self.active = False
        self.command = ""
        self.graceful: str | None = None
        self.requests = 0

    def reset(self, command: str, graceful: str | None) -> None:
        self.active, self.command, self.graceful, self.requests = True, command, graceful, 0


_STATE = _State()


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()


def quit_now(message: str | None = None) -> None:
    """Write ``message`` (one line) to stderr, flush both streams and end the process with
    status 130 at once (``os._exit``: no unwinding, no interpreter shutdown)."""
    if message:
        with contextlib.suppress(Exception):
            sys.stderr.write(message + "\n")
    _flush()
    os._exit(EXIT_CODE)


def _handler(signum, frame) -> None:
    s = _STATE
    s.requests += 1
    name = f"smrlc {s.command}" if s.command else "smrlc"
    if s.requests > 1:
        quit_now(f"{name}: stopped at once")
    tail = f"; stopping after {s.graceful} (Ctrl-C again to stop at once)" if s.graceful else ""
    with contextlib.suppress(Exception):
        sys.stderr.write(f"\n{name}: interrupted{tail}\n")
    _flush()


@contextlib.contextmanager
def handling_sigint(command: str, graceful: str | None = None) -> Iterator[None]:
    """Within the block, Ctrl-C sets a flag (and prints one line) instead of raising.

    command: the subcommand's name for the message; graceful: what is finished before stopping
    ("this optimiser step"), or None to stop at once during ``call``. Outside the main thread,
    or where SIGINT is ignored, nothing is installed. The old handler comes back afterwards.
    Nested inside another, it only renames the command and what a Ctrl-C lets finish.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _STATE.active:  # nested (``smrlc`` installs it before parsing): name the command
        _STATE.command, _STATE.graceful = command, graceful
        yield
        return
    old = signal.getsignal(signal.SIGINT)
    if old is signal.SIG_IGN:
        yield
        return
    _STATE.reset(command, graceful)
    signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        _STATE.active = False


def set_graceful(graceful: str | None) -> None:
    """Change what a Ctrl-C lets finish from here on (see ``handling_sigint``)."""
    _STATE.graceful = graceful


def stop_requested() -> bool:
    """Whether Ctrl-C was pressed inside ``handling_sigint``."""
    return _STATE.active and _STATE.requests > 0


def check() -> None:
    """Raise ``Interrupted`` when Ctrl-C was pressed (call it at a boundary)."""
    if stop_requested():
        raise Interrupted


def hand_over() -> None:
    """Give SIGINT back to Python's default handler (for code with its own handling, such as
    ``distributed.stop_on_interrupt``); raises ``Interrupted`` if Ctrl-C came before."""
    if _STATE.active and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
        requested = _STATE.requests > 0
        _STATE.active = False
        if requested:
            raise Interrupted


def call(fn: Callable, *args, tick: Callable[[], None] | None = None, **kwargs):
    """``fn(*args, **kwargs)``, run so that Ctrl-C is answered while it runs.

    Inside ``handling_sigint`` (main thread): in a worker thread, the main thread waking every
    ``POLL_S`` to call ``tick()`` (a progress line) and, when Ctrl-C came and the command stops
    at once, to end the process (``quit_now``). Returns fn's result or raises its exception.
    Elsewhere: a plain call (``tick`` unused).
    """
    if not _STATE.active or threading.current_thread() is not threading.main_thread():
        return fn(*args, **kwargs)
    box: dict = {}
    done = threading.Event()

    def work():
        try:
            box["value"] = fn(*args, **kwargs)
        except BaseException as err:  # noqa: BLE001 - handed to the caller's thread
            box["error"] = err
        finally:
            done.set()

    threading.Thread(target=work, name="smrlc-call", daemon=True).start()
    while not done.wait(POLL_S):
        if stop_requested() and _STATE.graceful is None:
            quit_now()
        if tick is not None:
            tick()
    if "error" in box:
        raise box["error"]
    return box["value"]

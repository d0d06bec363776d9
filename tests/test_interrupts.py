"""Ctrl-C never crashes a command: a real SIGINT to ``python -m smrlc_jax`` in a subprocess ends
it with status 130 and a one-line notice (tune and sweep add how to resume), never a signal
death (a negative return code: the segmentation faults of issue 23) or a traceback.

The default suite sends one SIGINT to one ``simulate``; the slow suite sends 10 to each of
``tune``, ``sweep``, ``simulate`` and ``reproduce`` at several moments: while it compiles (on
its first line), during the first step or chunk, and later. The sizes are conftest's small
circle, a few samples and periods. The helper itself (``smrlc_jax.interrupt``): the flag, the
notice, the boundary check, and a second Ctrl-C that stops at once.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.conftest import small_config

ROOT = Path(__file__).resolve().parents[1]
DEADLINE_S = 240  # one command, stopped, under the suite's load


def _write(path: Path, raw: dict) -> Path:
    import tomli_w

    path.write_bytes(tomli_w.dumps(raw).encode())
    return path


@pytest.fixture(scope="module")
def configs(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("cfg")
    exp = _write(d / "exp.toml", small_config().resolved)
    mc = {"plant": {"b": {"dist": "lognormal", "median": 1.0, "sigma": 0.2}}}
    tuning = {
        "tune": {
            "experiment": "exp.toml",
            "steps": 40,
            "gains": {"free": ["K", "K_L"]},
            "batch": {"train": 2, "heldout": 2, "montecarlo": mc},
            "optimizer": {"patience": 0},
        }
    }
    sweep = {
        "sweep": {"experiment": str(exp), "samples": 16384, "seed": 1},
        "montecarlo": {"plant": mc["plant"]},
    }
    return {
        "exp": exp,
        "tuning": _write(d / "tuning.toml", tuning),
        "sweep": _write(d / "sweep.toml", sweep),
    }


def _argv(command: str, configs: dict, out: Path) -> list[str]:
    if command == "simulate":
        return ["simulate", "--config", str(configs["exp"]), "--periods", "100000", "--quiet",
                "--no-figures", "--out", str(out / "sim.json")]  # fmt: skip
    if command == "tune":
        return ["tune", "--config", str(configs["tuning"]), "--quiet", "--out", str(out)]
    if command == "sweep":
        return ["sweep", "--config", str(configs["sweep"]), "--quiet", "--cpu-devices", "1",
                "--chunk", "128", "--out", str(out)]  # fmt: skip
    return ["reproduce", "--periods", "3", "--quiet", "--out", str(out)]


class _Run:
    """``python -m smrlc_jax <argv>``, its output read as it comes (lines, with arrival times)."""

    def __init__(self, argv: list[str], cwd: Path):
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "smrlc_jax", *argv], cwd=cwd, env=env, text=True,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        self.out: list[str] = []
        self.err: list[str] = []
        self._readers = [
            threading.Thread(target=self._read, args=(s, lines), daemon=True)
            for s, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))
        ]
        for r in self._readers:
            r.start()

    @staticmethod
    def _read(stream, lines):
        for line in stream:
            lines.append(line)

    def wait_for(self, predicate, what: str) -> None:
        while not predicate():
            assert self.proc.poll() is None, f"ended before {what}: {self.text()}"
            assert time.monotonic() - self.t0 < DEADLINE_S, f"no {what}: {self.text()}"
            time.sleep(0.05)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGINT)
        try:
            rc = self.proc.wait(timeout=DEADLINE_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        for r in self._readers:
            r.join(timeout=10)
        return rc

    def text(self) -> str:
        return "".join(self.out) + "\n--- stderr\n" + "".join(self.err)


def _check_stopped(rc: int, run: _Run, command: str) -> None:
    assert rc == 130, f"exit {rc}: {run.text()}"
    err = "".join(run.err)
    assert "Traceback" not in err and "Exception ignored" not in err, run.text()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    notices = [ln for ln in lines if ln.startswith(f"smrlc {command}: interrupted")]
    assert len(notices) == 1, run.text()
    extra = [ln for ln in lines if ln not in notices]
    if command in ("simulate", "reproduce"):
        assert extra == [], run.text()  # the notice is all
    else:
        assert any("--resume" in ln for ln in extra) or not extra, run.text()


def test_ctrl_c_during_simulate_exits_130_with_one_line(configs, tmp_path):
    """The default suite's one SIGINT: simulate (100 000 periods of the small circle, tens of
    seconds) stopped 3 s after it started, i.e. while it compiles or runs."""
    run = _Run(_argv("simulate", configs, tmp_path), tmp_path)
    time.sleep(3.0)
    assert run.proc.poll() is None, run.text()
    _check_stopped(run.stop(), run, "simulate")
    assert not (tmp_path / "sim.json").exists()


def _moment(command: str, run: _Run, out: Path, i: int) -> None:
    """Wait for the i-th try's moment: 0 compile (the first line), 1 first step or chunk,
    2 later (a few seconds into the work)."""
    kind = i % 3
    first_line = lambda: bool(run.out)
    if command == "simulate":
        time.sleep((1.5, 4.0, 8.0)[kind])
        return
    run.wait_for(first_line, "the first line")
    if kind == 0:
        return
    if command == "tune":
        state = out / "partial" / "tune_state.npz"
        run.wait_for(state.is_file, "the first step's state")
    elif command == "sweep":
        run.wait_for(lambda: any("compiled in" in ln for ln in run.out), "the compile")
    else:  # reproduce: its programs load from the session's compilation cache after the first
        # try, and the whole run then takes about 7 s: the moments must fall well inside it
        time.sleep(1.5)
    if kind == 2:
        time.sleep(1.0 + 0.25 * i if command == "tune" or command == "sweep" else 0.5 + 0.1 * i)


@pytest.mark.slow
@pytest.mark.parametrize("command", ["tune", "sweep", "simulate", "reproduce"])
def test_ctrl_c_at_any_moment_exits_130(configs, tmp_path, command):
    codes = []
    for i in range(10):
        out = tmp_path / f"try{i}"
        out.mkdir()
        run = _Run(_argv(command, configs, out), out)
        _moment(command, run, out, i)
        if run.proc.poll() is not None:  # finished before the moment: not a test of Ctrl-C
            pytest.fail(f"try {i} ended before its SIGINT: {run.text()}")
        rc = run.stop()
        codes.append(rc)
        _check_stopped(rc, run, command)
    assert codes == [130] * 10


def test_flag_handler_in_process(capsys):
    """Inside ``handling_sigint`` a SIGINT raises nothing where it lands: it prints one notice,
    ``check`` raises ``Interrupted`` (a KeyboardInterrupt) at the boundary, and the old handler
    comes back afterwards."""
    from smrlc_jax import interrupt

    before = signal.getsignal(signal.SIGINT)
    with interrupt.handling_sigint("demo", "this step"):
        interrupt.check()  # nothing requested yet
        signal.raise_signal(signal.SIGINT)
        assert interrupt.stop_requested()
        with pytest.raises(interrupt.Interrupted):
            interrupt.check()
        assert interrupt.call(lambda x: 2 * x, 21) == 42  # graceful: the unit still finishes
    assert signal.getsignal(signal.SIGINT) is before and not interrupt.stop_requested()
    err = capsys.readouterr().err
    assert err.strip() == (
        "smrlc demo: interrupted; stopping after this step (Ctrl-C again to stop at once)"
    )


SECOND_CTRL_C = """
import time
from smrlc_jax import interrupt
with interrupt.handling_sigint("demo", "this step"):
    print("ready", flush=True)
    interrupt.call(time.sleep, 60)
"""


@pytest.mark.parametrize("presses", [1, 2])
def test_second_ctrl_c_stops_at_once(tmp_path, presses):
    """Graceful mode: one Ctrl-C lets a 60 s unit go on; a second ends the process at once
    (exit 130, flushed, no traceback). No JAX: the helper alone."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", SECOND_CTRL_C], env=env, text=True, cwd=tmp_path,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdout.readline().strip() == "ready"
    for _ in range(presses):
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
    try:
        rc = proc.wait(timeout=3)
    except subprocess.TimeoutExpired:
        assert presses == 1  # one press: the unit is let finish
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=10)
    err = proc.stderr.read()
    assert rc == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "smrlc demo: stopped at once", err

"""Multi-process sweeps (``--distributed``, jax.distributed) with local CPU processes on
127.0.0.1: the same bits as one process, resume after Ctrl-C, and bad input (exit 2, one line,
no hang).

The processes are started by fixtures as soon as the module's tests begin, so that they run
while the one-process reference is computed here; every one has a deadline and is killed when
still alive at the end, whatever happened.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from smrlc_jax import cli, cli_sweep, distributed
from smrlc_jax.config import ConfigError
from tests.conftest import SMALL

ROOT = Path(__file__).resolve().parents[1]
WORKER = ROOT / "tests" / "distributed_worker.py"
DEADLINE_S = 300  # for a whole launch; the CPU here is shared, the runs take 20-40 s
SHORT_TIMEOUT_S = 3  # --distributed-timeout of the bad-input cases

MONTECARLO = {
    "plant.b": {"dist": "lognormal", "median": 1.0, "sigma": 0.3},
    "q0_offset": {"dist": "normal", "mean": 0.0, "std": 1e-3},
    "torque_noise.std": [0.1, 1.0, 1.0],
}


def _value(v) -> str:
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    return json.dumps(v)


SHORT = {
    **SMALL,
    "experiment": {"periods": 1},
    "trajectory": {"T": 1.0, "v_max": 0.9},
}
"""conftest's small experiment cut to one period of 1 s (500 steps): the sweep computes whole
groups of 128 samples per device (montecarlo.GROUP), however few are asked for."""


def _sweep_toml() -> str:
    """SHORT, 12 samples, a grid of two points (two chunks), three light models (a fast
    compile)."""
    lines = ["[sweep]", 'experiment = "rtz_circle"', "samples = 12", "seed = 3"]
    for sec, table in SHORT.items():
        lines.append(f"[overrides.{sec}]")
        lines += [f"{k} = {_value(v)}" for k, v in table.items()]
    lines += ["[grid]", "gains.K = [0.5, 1.0]", "[montecarlo]"]
    lines += [f"{k} = {_value(v)}" for k, v in MONTECARLO.items()]
    return "\n".join(lines) + "\n"


_PORTS: set[int] = set()


def _free_port() -> int:
    """A port nothing listens on now, and not handed out before in this session."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _PORTS:
            _PORTS.add(port)
            return port


def _env() -> dict:
    """This environment without jax.distributed or cluster settings (and without a forced
    device count: each process is given --cpu-devices)."""
    drop = ("JAX_", "SLURM_", "OMPI_", "XLA_FLAGS")
    env = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    return env | {"PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}


class Launch:
    """Processes started together, each with its stdout and stderr in files."""

    def __init__(self, tmp: Path, commands: list[list[str]]):
        self.tmp = tmp
        self.t0 = time.monotonic()
        self.procs = []
        for i, cmd in enumerate(commands):
            out, err = (open(tmp / f"p{i}.{s}", "w") for s in ("out", "err"))
            self.procs.append(
                subprocess.Popen(cmd, cwd=tmp, env=_env(), stdout=out, stderr=err, text=True)
            )
            out.close()
            err.close()
        self.codes: list[int] | None = None
        self.wall_s: float | None = None

    def wait(self) -> list[int]:
        """Exit codes (after DEADLINE_S: the processes are killed and the test fails)."""
        if self.codes is None:
            try:
                for p in self.procs:
                    p.wait(timeout=max(1.0, DEADLINE_S - (time.monotonic() - self.t0)))
            except subprocess.TimeoutExpired:
                self.kill()
                pytest.fail(f"processes still running after {DEADLINE_S} s:\n{self.logs()}")
            self.codes = [p.returncode for p in self.procs]
            self.wall_s = time.monotonic() - self.t0
        return self.codes

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()

    def out(self, i: int) -> str:
        return (self.tmp / f"p{i}.out").read_text()

    def err(self, i: int) -> str:
        return (self.tmp / f"p{i}.err").read_text()

    def logs(self) -> str:
        return "\n".join(
            f"--- process {i}\n{self.out(i)[-2000:]}\n{self.err(i)[-3000:]}"
            for i in range(len(self.procs))
        )


ONE_DEVICE = ("--out", "out", "--cpu-devices", "1")


def _sweep_args(config: Path, *extra: str) -> list[str]:
    return ["--config", str(config), "--quiet", "--no-plots", *extra]


def _dist(port: int, n: int, i: int, timeout_s: float) -> list[str]:
    """The options of process ``i`` of ``n`` with the coordinator at 127.0.0.1:``port``."""
    return (
        f"--coordinator 127.0.0.1:{port} --num-processes {n} --process-id {i} "
        f"--distributed-timeout {timeout_s:g}"
    ).split()


def _cluster(tmp: Path, config: Path, n: int, cpu_devices: int) -> Launch:
    port = _free_port()
    worker = [sys.executable, str(WORKER), "whole", "resumed", "--"]
    cpu = ["--cpu-devices", str(cpu_devices)]
    commands = [worker + _sweep_args(config, *cpu, *_dist(port, n, i, 120)) for i in range(n)]
    return Launch(tmp, commands)


def _smrlc(*args: str) -> list[str]:
    return [sys.executable, "-m", "smrlc_jax", "sweep", *args]


@pytest.fixture(scope="module")
def config_path(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("config") / "sweep.toml"
    p.write_text(_sweep_toml())
    return p


@pytest.fixture(scope="module")
def two(config_path, tmp_path_factory):
    """Two processes of two CPU devices each: a mesh of four devices over two processes."""
    launch = _cluster(tmp_path_factory.mktemp("two"), config_path, n=2, cpu_devices=2)
    yield launch
    launch.kill()


@pytest.fixture(scope="module")
def unreachable(config_path, tmp_path_factory):
    """Process 1 of 2, with nothing listening at the coordinator's address."""
    tmp = tmp_path_factory.mktemp("unreachable")
    dist = _dist(_free_port(), 2, 1, SHORT_TIMEOUT_S)
    launch = Launch(tmp, [_smrlc(*_sweep_args(config_path, *ONE_DEVICE, *dist))])
    yield launch
    launch.kill()


@pytest.fixture(scope="module")
def disagreeing(config_path, tmp_path_factory):
    """Process 0 started for 2 processes, process 1 for 3."""
    tmp = tmp_path_factory.mktemp("disagreeing")
    port = _free_port()
    cmds = [
        _smrlc(*_sweep_args(config_path, *ONE_DEVICE, *_dist(port, n, i, 60)))
        for i, n in ((0, 2), (1, 3))
    ]
    launch = Launch(tmp, cmds)
    yield launch
    launch.kill()


@pytest.fixture(scope="module", autouse=True)
def _start_processes_first(request):
    """Start the launches of the selected tests with the module's first test (the bad-input ones
    run in the slow suite only)."""
    wanted = {n for i in request.session.items if i.path == request.path for n in i.fixturenames}
    names = [f for f in ("two", "unreachable", "disagreeing") if f in wanted]
    return [request.getfixturevalue(f) for f in names]


@pytest.fixture(scope="module")
def reference(config_path, tmp_path_factory) -> Path:
    """The one-process run, here, while the other processes run."""
    out = tmp_path_factory.mktemp("one") / "out"
    argv = ["sweep", *_sweep_args(config_path, "--cpu-devices", "1", "--out", str(out))]
    assert cli.main(argv) == 0
    return out


def _summary(out: Path) -> tuple[dict, dict]:
    s = json.loads((out / "summary.json").read_text())
    return s, s.pop("provenance")


def _assert_same_bits(out: Path, ref: Path) -> None:
    got, prov = _summary(out)
    want, _ = _summary(ref)
    assert got == want, "summary.json differs outside provenance"
    a, b = np.load(out / "samples.npz"), np.load(ref / "samples.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in b.files:
        x, y = a[k], b[k]
        assert x.shape == y.shape and x.dtype == y.dtype, k
        diff = np.nanmax(np.abs(x.astype(np.float64) - y.astype(np.float64)), initial=0.0)
        assert np.array_equal(x, y, equal_nan=True), f"{k}: max |diff| = {diff:g}"


# --- two processes: the same bits as one ----------------------------------------------------


# Two processes of two devices and the one-process reference (~36 s of CPU): slow suite, with
# the four-process run; the default suite keeps the settings and the refusals before start.
@pytest.mark.slow
def test_two_processes_give_the_one_process_bits(two, reference):
    codes = two.wait()
    assert codes == [0, 0], two.logs()
    for i in range(2):
        assert "exit codes: 0 130 0" in two.out(i), two.logs()
    assert "process 1 of 2: done; process 0 wrote the results" in two.out(1)
    assert "last-period" in two.out(0) and "last-period" not in two.out(1)  # one table
    whole = two.tmp / "whole"
    _assert_same_bits(whole, reference)
    _, prov = _summary(whole)
    assert (prov["processes"], prov["devices"]) == (2, 4)
    dist = prov["distributed"]
    assert dist["local_devices"] == [2, 2] and len(dist["hosts"]) == 2
    assert dist["sources"]["process_id"] == "--process-id"
    _, one = _summary(reference)
    assert (one["processes"], one["devices"]) == (1, 1) and "distributed" not in one


@pytest.mark.slow
def test_interrupted_distributed_sweep_resumes_to_the_same_bits(two, reference):
    assert two.wait() == [0, 0], two.logs()
    err = two.err(0)
    assert "interrupted: 1 of 2 chunks done" in err
    assert "--resume --distributed --coordinator 127.0.0.1:" in err and "--num-processes 2" in err
    resumed = two.tmp / "resumed"
    _assert_same_bits(resumed, reference)
    _, prov = _summary(resumed)
    assert prov["chunks_resumed"] == 1 and prov["samples_computed"] == 12
    assert not (resumed / cli_sweep.PARTIAL).exists()


# --- bad input ------------------------------------------------------------------------------


def _one_line(err: str) -> str:
    own = [ln for ln in err.splitlines() if ln.startswith("smrlc sweep:")]
    assert len(own) == 1 and "Traceback" not in err, err
    return own[0]


# The coordinator's failures start processes of their own (~5 s of CPU each): slow suite.
@pytest.mark.slow
def test_unreachable_coordinator_times_out_with_a_message(unreachable):
    assert unreachable.wait() == [2], unreachable.logs()
    line = _one_line(unreachable.err(0))
    assert "error: could not reach the coordinator at 127.0.0.1:" in line
    assert f"within {SHORT_TIMEOUT_S} s" in line
    assert not (unreachable.tmp / "out").exists()


@pytest.mark.slow
def test_processes_that_disagree_on_the_count_all_stop(disagreeing):
    assert disagreeing.wait() == [2, 2], disagreeing.logs()
    own = _one_line(disagreeing.err(1))
    assert "--num-processes = 3 in process 1, but the coordinator" in own
    assert "was started by process 0 for 2" in own
    lead = _one_line(disagreeing.err(0))
    assert "error: process 1 stopped: --num-processes = 3 in process 1" in lead
    assert not (disagreeing.tmp / "out").exists()


@pytest.mark.slow
def test_fewer_processes_than_the_count_times_out(config_path, tmp_path):
    """Process 0 of 2 started alone: it waits ``--distributed-timeout`` s, then exits 2."""
    dist = _dist(_free_port(), 2, 0, SHORT_TIMEOUT_S)
    launch = Launch(tmp_path, [_smrlc(*_sweep_args(config_path, *ONE_DEVICE, *dist))])
    try:
        assert launch.wait() == [2], launch.logs()
    finally:
        launch.kill()
    line = _one_line(launch.err(0))
    assert f"process 0 waited {SHORT_TIMEOUT_S} s for all 2 processes to connect" in line
    assert "--num-processes 2" in line
    assert launch.wall_s < DEADLINE_S


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--num-processes", "2", "--process-id", "2"], "--process-id = 2 is out of range"),
        (["--num-processes", "0", "--process-id", "0"], "--num-processes = 0 must be ≥ 1"),
        (["--num-processes", "1", "--process-id", "-1"], "--process-id = -1 must be ≥ 0"),
    ],
)
def test_bad_counts_exit_2_before_starting(config_path, tmp_path, capsys, extra, message):
    import jax

    argv = _sweep_args(config_path, "--out", str(tmp_path / "out"))
    rc = cli.main(["sweep", *argv, "--coordinator", "127.0.0.1:4321", *extra])
    assert rc == 2 and message in _one_line(capsys.readouterr().err)
    assert not jax.distributed.is_initialized() and not (tmp_path / "out").exists()


# --- settings --------------------------------------------------------------------------------


@pytest.fixture
def clean_env(monkeypatch):
    for k in list(os.environ):
        if k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "SLURM_")):
            monkeypatch.delenv(k)
        if k.startswith("OMPI_"):
            monkeypatch.delenv(k)
    return monkeypatch


def test_settings_from_flags_then_environment(clean_env):
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:4321", "JAX_NUM_PROCESSES": "4"}
    env["JAX_PROCESS_ID"] = "3"
    s = distributed.resolve(environ=env)
    assert (s.coordinator, s.num_processes, s.process_id) == ("10.0.0.1:4321", 4, 3)
    assert s.sources["num_processes"] == "JAX_NUM_PROCESSES"
    s = distributed.resolve("[::1]:99", None, 1, timeout_s=5, environ=env)
    assert (s.coordinator, s.num_processes, s.process_id, s.timeout_s) == ("[::1]:99", 4, 1, 5)
    assert s.sources["coordinator"] == "--coordinator"
    with pytest.raises(ConfigError, match="JAX_PROCESS_ID = 4 is out of range for 4"):
        distributed.resolve(environ=env | {"JAX_PROCESS_ID": "4"})
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES = 'four' must be a whole number"):
        distributed.resolve(environ=env | {"JAX_NUM_PROCESSES": "four"})
    with pytest.raises(ConfigError, match="JAX_COORDINATOR_ADDRESS = '10.0.0.1' must be"):
        distributed.resolve(environ=env | {"JAX_COORDINATOR_ADDRESS": "10.0.0.1"})
    with pytest.raises(ConfigError, match="needs --num-processes N .or JAX_NUM_PROCESSES."):
        distributed.resolve("h:1", process_id=0, environ={})
    with pytest.raises(ConfigError, match="port from 1 to 65535"):
        distributed.resolve("h:0", 1, 0, environ={})


def test_settings_from_slurm_through_jax_detection(clean_env):
    slurm = {"SLURM_JOB_ID": "77", "SLURM_STEP_NODELIST": "node[007-010],gpu1"}
    slurm |= {"SLURM_NTASKS": "4", "SLURM_PROCID": "2", "SLURM_LOCALID": "0"}
    for k, v in slurm.items():
        clean_env.setenv(k, v)
    s = distributed.resolve(environ={})
    assert (s.num_processes, s.process_id) == (4, 2)
    assert s.coordinator.startswith("node007:")
    assert s.sources["process_id"] == "the slurm environment"
    s = distributed.resolve(num_processes=8, environ={})  # a flag wins over the cluster
    assert (s.num_processes, s.process_id) == (8, 2)


def test_resume_command_names_the_distributed_flags():
    argv = "sweep --config c.toml --seed 4 --coordinator h:5 --num-processes 3 --process-id 1"
    args = cli._parser().parse_args(argv.split())
    dist = distributed.Settings("h:5", 3, 1, 60.0, {})
    cmd = cli_sweep._resume_command(args, Path("o"), dist)
    assert cmd.startswith("smrlc sweep --config c.toml --out o --seed 4 --resume --distributed")
    assert "--coordinator h:5 --num-processes 3" in cmd and "--process-id 1" not in cmd
    assert "in all 3 processes again" in cmd


# --- four processes (slow: four compilations on this 2-core CPU) -----------------------------


@pytest.mark.slow
def test_four_processes_give_the_one_process_bits(config_path, reference, tmp_path):
    launch = _cluster(tmp_path, config_path, n=4, cpu_devices=1)
    try:
        assert launch.wait() == [0, 0, 0, 0], launch.logs()
    finally:
        launch.kill()
    _assert_same_bits(tmp_path / "whole", reference)
    _assert_same_bits(tmp_path / "resumed", reference)
    _, prov = _summary(tmp_path / "whole")
    assert (prov["processes"], prov["devices"]) == (4, 4)


@pytest.mark.slow
def test_ctrl_c_in_one_process_stops_all_after_one_chunk(config_path, tmp_path):
    """A real SIGINT to process 1 only: both stop after the same chunk (JAX's preemption
    service), process 0 keeps the chunks, and ``--resume`` gives the one-process bits."""
    sweep = ("--samples", "6000", "--chunk", "256", "--cpu-devices", "1", "--out", "out")
    port = _free_port()
    cmds = [_smrlc(*_sweep_args(config_path, *sweep, *_dist(port, 2, i, 120))) for i in (0, 1)]
    launch = Launch(tmp_path, cmds)
    partial = tmp_path / "out" / cli_sweep.PARTIAL
    try:
        while len(list(partial.glob("p*_c*.npz"))) < 2:
            assert launch.procs[1].poll() is None, launch.logs()
            assert time.monotonic() - launch.t0 < DEADLINE_S, launch.logs()
            time.sleep(0.2)
        launch.procs[1].send_signal(signal.SIGINT)
        assert launch.wait() == [143, 130], launch.logs()
    finally:
        launch.kill()
    assert "stopped by SIGTERM (or by Ctrl-C in another process)" in launch.err(0)
    assert "process 1: interrupted" in launch.err(1)
    kept = len(list(partial.glob("p*_c*.npz")))
    assert 2 <= kept < 2 * 6000 // 256
    port = _free_port()
    cmds = [
        _smrlc(*_sweep_args(config_path, *sweep, "--resume", *_dist(port, 2, i, 120)))
        for i in (0, 1)
    ]
    again = Launch(tmp_path, cmds)
    try:
        assert again.wait() == [0, 0], again.logs()
    finally:
        again.kill()
    one = tmp_path / "one"
    argv = _sweep_args(config_path, *sweep[:-2], "--out", str(one))
    assert cli.main(["sweep", *argv]) == 0
    _assert_same_bits(tmp_path / "out", one)
    assert _summary(tmp_path / "out")[1]["chunks_resumed"] == kept

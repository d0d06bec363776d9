"""``smrlc tune`` keeps its state after every step and ``--resume`` continues it: the loop
stopped after its second step and resumed gives the history of an uninterrupted run (wall times
apart; the whole command, stopped by a real SIGINT, in the slow suite); another config or step budget is refused with the reason (exit 2) and the
state kept; an interrupted tune is not started over without --resume or --force.

Tiny sizes: test_tune.py's tuning config over the conftest circle (3 periods of 2 s), 2 training
samples, 6 steps, no baseline.
"""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from smrlc_jax import cli_tune, tune
from smrlc_jax.cli import main
from tests.test_tune import _tiny_tuning

STEPS = 4
STOP_AFTER = 2


def _tune(cfg, out, *extra):
    return main(
        ["tune", "--config", str(cfg), "--out", str(out), "--quiet", "--no-baseline", *extra]
    )


def _without_wall(history):
    return [{k: v for k, v in h.items() if k != "wall_s"} for h in history]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cfg, _ = _tiny_tuning(tmp_path_factory.mktemp("cfg"), steps=STEPS)
    return cfg


@pytest.fixture
def uninterrupted(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "out"
    assert _tune(tiny, out) == 0
    return out


def _stop_after(monkeypatch, n):
    """Ctrl-C (a real SIGINT to this process) while step ``n`` is reported."""
    call = cli_tune._Progress.__call__
    seen = {"n": 0}

    def report(self, entry):
        call(self, entry)
        seen["n"] += 1
        if seen["n"] == n:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(cli_tune._Progress, "__call__", report)


@pytest.fixture(scope="module")
def problem(tiny):
    setup = cli_tune.read_setup(tiny)
    return setup, cli_tune.build(setup)[0]


class _Stop(Exception):
    pass


def test_resumed_loop_gives_the_uninterrupted_history(problem):
    """tune.tune stopped after step 2 by its checkpoint callback, resumed from the saved arrays
    (through an npz, as the command keeps them): the same history, gains and selection."""
    import io

    setup, prob = problem
    whole = tune.tune(prob, setup.optimizer, steps=STEPS)
    saved = []

    def checkpoint(arrays):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        buf.seek(0)
        with np.load(buf) as z:
            saved.append({k: z[k] for k in z.files})
        if len(saved) == STOP_AFTER:
            raise _Stop

    with pytest.raises(_Stop):
        tune.tune(prob, setup.optimizer, steps=STEPS, checkpoint=checkpoint)
    assert tune.state_meta(saved[-1])["next_step"] == STOP_AFTER
    rest = tune.tune(prob, setup.optimizer, steps=STEPS, resume=saved[-1])
    assert _without_wall(rest.history) == _without_wall(whole.history)
    assert rest.selected_step == whole.selected_step and rest.status == whole.status
    for a, b in zip(rest.gains, whole.gains, strict=True):
        np.testing.assert_array_equal(a, b)


def _state_file(out, setup, prob):
    """An interrupted tune's state file for ``setup``, as the command writes it."""
    arrays = []
    with pytest.raises(_Stop):
        tune.tune(
            prob, setup.optimizer, steps=STEPS, checkpoint=lambda a: (arrays.append(a), _raise())
        )
    info = {
        "fingerprint": cli_tune._fingerprint(setup),
        "config": str(setup.path),
        "steps": STEPS,
        "devices": 1,
    }
    path = out / cli_tune.PARTIAL / cli_tune.CHECKPOINT
    cli_tune._save_checkpoint(path, arrays[-1], info)
    return path


def _raise():
    raise _Stop


def test_resume_with_another_config_or_budget_is_refused(tiny, problem, tmp_path, capsys):
    setup, prob = problem
    out = tmp_path / "out"
    state = _state_file(out, setup, prob)
    assert _tune(tiny, out) == 2  # neither --resume nor --force: the state is not thrown away
    assert "holds an interrupted tune; continue it with --resume" in capsys.readouterr().err
    assert _tune(tiny, out, "--resume", "--steps", "7") == 2  # another budget
    err = capsys.readouterr().err
    assert "another tuning config, experiment config or step budget" in err, err
    assert f"with {STEPS} steps" in err, err
    (tmp_path / "other").mkdir()
    other, _ = _tiny_tuning(tmp_path / "other", steps=STEPS, optimizer={"learning_rate": 0.2})
    assert _tune(other, out, "--resume") == 2  # another config
    assert "another tuning config" in capsys.readouterr().err
    assert state.is_file()  # refused: kept as it was


@pytest.mark.slow
def test_interrupted_tune_resumes_to_the_uninterrupted_history(
    tiny, uninterrupted, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "out"
    with monkeypatch.context() as m:
        _stop_after(m, STOP_AFTER)
        assert _tune(tiny, out) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert f"{STOP_AFTER} of {STEPS} steps kept in" in err and "--resume" in err, err
    state = out / cli_tune.PARTIAL / cli_tune.CHECKPOINT
    with np.load(state) as z:
        meta = tune.state_meta(z)
    assert meta["next_step"] == STOP_AFTER and len(meta["history"]) == STOP_AFTER
    assert not (out / "history.json").exists()

    assert _tune(tiny, out, "--resume") == 0
    assert f"resuming: {STOP_AFTER} of {STEPS} steps done" in capsys.readouterr().out
    got = json.loads((out / "history.json").read_text())
    want = json.loads((uninterrupted / "history.json").read_text())
    assert len(got) == STEPS
    assert _without_wall(got) == _without_wall(want)  # every loss, gradient norm and gain
    s_got = json.loads((out / "summary.json").read_text())
    s_want = json.loads((uninterrupted / "summary.json").read_text())
    assert s_got["tuned_gains"] == s_want["tuned_gains"]
    assert s_got["selected_step"] == s_want["selected_step"]
    assert not state.exists() and not state.parent.exists()  # a finished run leaves no state


def test_resume_without_state_exits_2(tiny, tmp_path, capsys):
    assert _tune(tiny, tmp_path / "none", "--resume") == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_loop_state_round_trips_exactly():
    """pack_state → unpack_state gives the same bits (θ, optax state, previous gradient)."""
    import jax
    import jax.numpy as jnp

    theta = {"K": jnp.asarray([0.1, -0.2, 0.3], jnp.float32)}
    spec = tune.OptimizerSpec()
    opt = spec.build(5)
    st = opt.init(theta)
    grad = {"K": jnp.asarray([1.0, 2.0, 3.0], jnp.float32)}
    upd, st1 = opt.update(grad, st, theta)
    th1 = {"K": theta["K"] + upd["K"]}
    ls = tune.LoopState(
        2, 1, th1, st1, (theta, st, grad), theta, 0.5, 0, 1.25, 0, (1.25, theta),
        [{"step": 0, "loss": 1.25}], "completed",
    )  # fmt: skip
    arrays = tune.pack_state(ls, {0: theta})
    back, thetas = tune.unpack_state(arrays, {"K": jnp.zeros(3, jnp.float32)}, opt.init(theta))
    assert back.next_step == 2 and back.k == 1 and back.scale == 0.5 and back.best == 1.25
    assert back.history == ls.history
    assert back.best_sel[1] is thetas[0] and back.last_ok is thetas[0]
    for a, b in ((back.theta, th1), (back.prev[2], grad), (thetas[0], theta)):
        np.testing.assert_array_equal(np.asarray(a["K"]), np.asarray(b["K"]))
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(back.opt_state), leaves(st1), strict=True):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

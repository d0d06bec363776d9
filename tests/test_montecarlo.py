"""Monte-Carlo batches: chunking, sharding, keys, the zero disturbance, divergence flags.

Equality tests are exact (float32, bit for bit): a sample's result must not depend on how the
batch is cut into chunks or spread over devices (``montecarlo.GROUP`` says how that is made
to hold). The batches use groups of ``GROUP`` = 8 samples (the CPU default of 128 runs the same
code at 16× the cost), so chunks are multiples of 8.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from smrlc_jax import disturbance as D
from smrlc_jax import montecarlo as mc
from smrlc_jax import xla_flags
from smrlc_jax.sim import simulate_jit
from tests.conftest import small_config

GROUP = 8  # samples vmapped together (montecarlo.GROUP["cpu"] = 128: the same code, larger)
N = 20  # three chunks of 8 (the last one padded), or one of 24
SEED = 7
SPEC = {
    "plant": {
        "I1": {"dist": "normal", "mean": 1.0, "std": 0.05},
        "b": {"dist": "lognormal", "median": 1.0, "sigma": 0.3},
        "m_z_extra": {"dist": "uniform", "low": 0.0, "high": 0.2, "apply": "offset"},
    },
    "nominal": {"M4": {"dist": "lognormal", "median": 1.0, "sigma": 0.1}},
    "payload": {"dist": "uniform", "low": 0.0, "high": 1.0},
    "stribeck": {"ratio": {"dist": "uniform", "low": 0.0, "high": 0.5}, "speed": 0.02},
    "q0_offset": {"dist": "normal", "mean": 0.0, "std": 1e-3},
    "periodic": {"harmonics": 2, "amplitude": {"dist": "uniform", "low": 0, "high": [0.5, 5, 5]}},
    "torque_noise": {"std": [0.1, 1.0, 1.0]},
    "steps": {"count": 2, "torque": {"dist": "normal", "mean": 0.0, "std": [0.5, 5.0, 5.0]}},
    "meas_noise": [1e-5, 1e-6, 1e-6],
}

_CHILD = """
import sys
import numpy as np
sys.path.insert(0, {root!r})
import smrlc_jax  # first, as in the parent: its XLA flag precedes jax's start (xla_flags.py)
smrlc_jax.use_fast_cpu_loops()
import jax
assert jax.device_count() == 8, jax.devices()
assert smrlc_jax.xla_flags.status() == {flag!r}, smrlc_jax.xla_flags.status()
from tests.test_montecarlo import setup
from smrlc_jax import montecarlo as mc
cfg, spec = setup()
b = mc.run_batch(cfg.experiment, cfg.gains, cfg.plant_params, cfg.nominal_params, spec,
                 n_samples={n}, seed={seed}, chunk=5, group={group})
np.savez({out!r}, *b.metrics, b.diverged, b.index, devices=jax.device_count())
"""


def setup():
    cfg = small_config()
    exp = cfg.experiment
    return cfg, D.spec_from_dict(SPEC, plant=exp.plant, horizon=exp.periods * exp.T)


def _run(cfg, spec, **kw):
    kw = {"n_samples": N, "seed": SEED, "group": GROUP} | kw
    return mc.run_batch(cfg.experiment, cfg.gains, cfg.plant_params, cfg.nominal_params, spec, **kw)


def _same(a: mc.Batch, b: mc.Batch) -> bool:
    return all(
        np.array_equal(x, y, equal_nan=True) for x, y in zip(a.metrics, b.metrics, strict=True)
    ) and np.array_equal(a.diverged, b.diverged)


@pytest.fixture(scope="module")
def setting():
    return setup()


@pytest.fixture(scope="module")
def chunked(setting):
    """Chunks of 8 samples: three calls for 20 samples, the last one padded."""
    cfg, spec = setting
    calls = []
    batch = _run(cfg, spec, chunk=8, on_chunk=lambda c, n, b: calls.append((c, n, b.index.size)))
    return batch, calls


def test_chunked_equals_unchunked(setting, chunked):
    cfg, spec = setting
    batch, calls = chunked
    assert calls == [(0, 3, 8), (1, 3, 8), (2, 3, 4)]
    whole = _run(cfg, spec, chunk=N)  # one call of 24 (three groups)
    assert np.array_equal(whole.index, np.arange(N)) and np.array_equal(batch.index, np.arange(N))
    assert _same(batch, whole)
    assert np.all(np.isfinite(batch.metrics.max_abs_error)) and not batch.diverged.any()


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """The 8-device run, started at once in a subprocess (the device flag must precede jax's
    start) so that it overlaps the other tests; the fixture returns (process, output path)."""
    out = tmp_path_factory.mktemp("sharded") / "sharded.npz"
    root = str(Path(__file__).resolve().parents[1])
    code = _CHILD.format(
        root=root, n=N, seed=SEED, group=GROUP, out=str(out), flag=xla_flags.status()
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8")
    proc = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    yield proc, out
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module", autouse=True)
def _start_sharded_first(request):
    """Start the 8-device child with the module's first test, when its test is selected."""
    if any(
        i.name == "test_sharded_over_8_cpu_devices_equals_one_device" for i in request.session.items
    ):
        return request.getfixturevalue("sharded")
    return None


@pytest.mark.slow  # a second process compiles the sweep for 8 devices (~25 s of CPU)
def test_sharded_over_8_cpu_devices_equals_one_device(sharded, chunked):
    proc, out = sharded
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    z = np.load(out)
    assert int(z["devices"]) == 8
    batch, _ = chunked
    for i, x in enumerate(batch.metrics):
        assert np.array_equal(z[f"arr_{i}"], x, equal_nan=True), mc.Metrics._fields[i]
    assert np.array_equal(z["arr_5"], batch.diverged)
    assert np.array_equal(z["arr_6"], batch.index)


def test_zero_disturbance_gives_the_nominal_run(setting, chunked):
    """Every amplitude 0 (mismatch too): each sample is the configured experiment."""
    cfg, spec = setting
    zero = D.Amplitudes(*(0.0,) * len(D.Amplitudes._fields))
    batch = _run(cfg, spec, chunk=8, amplitudes=zero)  # the program of `chunked`
    exp = cfg.experiment
    nominal = simulate_jit(exp, cfg.gains, cfg.plant_params, cfg.nominal_params, None, None)
    # The zero amplitudes add exactly nothing, but the batched program rounds differently from
    # the unbatched one in the last bit (montecarlo.GROUP), and the sign of the reaching law
    # amplifies that in the torque: float32, rtol 1e-6 on errors and s, 1e-4 on the torque.
    for name, x, y in zip(mc.Metrics._fields, batch.metrics, nominal.metrics, strict=True):
        rtol = 1e-4 if name == "max_abs_torque" else 1e-6
        np.testing.assert_allclose(x, np.broadcast_to(y, x.shape), rtol=rtol, err_msg=name)
    assert not batch.diverged.any()
    assert not np.allclose(chunked[0].metrics.max_abs_error, batch.metrics.max_abs_error)


def _draw(spec, cfg, seed, start=0):
    key = jax.random.key(seed)
    out = D.sample_jit(spec, key, 8, cfg.plant_params, cfg.nominal_params, start=start)
    return jax.tree_util.tree_leaves(jax.device_get(out))


def test_same_seed_same_samples_other_seed_others(setting):
    cfg, spec = setting
    a, b, c = _draw(spec, cfg, 3), _draw(spec, cfg, 3), _draw(spec, cfg, 4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    random_leaves = [i for i, x in enumerate(a) if np.ptp(np.asarray(x), axis=0).max() > 0]
    assert len(random_leaves) >= 10
    for i in random_leaves:
        assert not np.array_equal(a[i], c[i])
    # sample i depends on its index only: samples 4..11 drawn apart agree on 4..7
    later = _draw(spec, cfg, 3, start=4)
    assert all(np.array_equal(x[4:], y[:4]) for x, y in zip(a, later, strict=True))


def test_models_are_independent_of_each_other(setting):
    """Switching a model on leaves the other models' draws as they were."""
    cfg, _ = setting
    plant, T = cfg.experiment.plant, cfg.experiment.T
    one = D.spec_from_dict({"q0_offset": SPEC["q0_offset"]}, plant=plant, horizon=T)
    two = D.spec_from_dict({k: SPEC[k] for k in ("q0_offset", "periodic")}, plant=plant, horizon=T)
    key = jax.random.key(3)
    _, _, d1 = D.sample_jit(one, key, 8, cfg.plant_params, cfg.nominal_params)
    _, _, d2 = D.sample_jit(two, key, 8, cfg.plant_params, cfg.nominal_params)
    assert d1.periodic_cos is None and d2.periodic_cos is not None
    assert np.array_equal(d1.q0_offset, d2.q0_offset)


def test_held_noise_and_quantization_draws(setting):
    """Held noise: levels every ``hold`` s as steps (their running sum is the level), before the
    random steps; quantization is passed through unscaled."""
    cfg, _ = setting
    exp = cfg.experiment
    table = {
        "torque_noise": {"std": [0.1, 1.0, 1.0], "hold": 0.5},
        "steps": SPEC["steps"],
        "quantization": [6e-6, 1e-6, 1e-6],
    }
    spec = D.spec_from_dict(table, plant=exp.plant, horizon=exp.periods * exp.T)
    J = spec.held_levels
    assert J == int(exp.periods * exp.T / 0.5)
    amp = D.Amplitudes(torque_noise=2.0, steps=0.0)
    _, _, d = D.sample_jit(spec, jax.random.key(0), 4, cfg.plant_params, cfg.nominal_params,
                           amplitudes=amp)  # fmt: skip
    assert d.step_times.shape == (4, J + 2) and d.step_torques.shape == (4, J + 2, 3)
    np.testing.assert_allclose(d.step_times[:, :J], np.broadcast_to(0.5 * np.arange(J), (4, J)))
    levels = np.cumsum(np.asarray(d.step_torques[:, :J], np.float64), axis=1)
    assert np.std(levels[..., 1]) == pytest.approx(2.0, rel=0.3)  # std 1 N, doubled
    assert np.all(d.step_torques[:, J:] == 0)  # steps × 0
    q = np.broadcast_to(np.float32([6e-6, 1e-6, 1e-6]), (4, 3))
    np.testing.assert_array_equal(d.quantization, q)
    assert d.torque_noise_std is None


def test_diverged_samples_are_flagged(setting):
    """Huge steps throw every robot off the path: flags set, no error raised."""
    cfg, spec = setting
    batch = _run(cfg, spec, chunk=8, amplitudes=D.Amplitudes(steps=1e7))
    assert batch.diverged.all()


def test_chunk_derived_from_memory(setting, chunked, monkeypatch):
    """Without a chunk: as many samples as ``default_chunk`` allows, fewer when XLA's memory
    estimate of the program exceeds the free memory (here: none free, one group left). With
    GROUP: the programs of `chunked` (one group) and of the whole batch (three groups)."""
    cfg, spec = setting
    make = lambda: mc.make_runner(
        cfg.experiment, spec, cfg.gains, cfg.plant_params, cfg.nominal_params, n_samples=N,
        group=GROUP,
    )  # fmt: skip
    unit = GROUP * jax.device_count()
    assert make().chunk == -(-mc.default_chunk(N) // unit) * unit  # 24 on one device
    monkeypatch.setattr(mc, "free_memory_bytes", lambda device: 0)
    assert make().chunk == unit


def test_bad_arguments(setting):
    cfg, spec = setting
    with pytest.raises(ValueError, match="at least 1 sample"):
        _run(cfg, spec, n_samples=0)
    with pytest.raises(ValueError, match="chunk = 500"):
        _run(cfg, spec, chunk=500)


def test_chunk_bounds_and_default_chunk():
    assert mc.chunk_bounds(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert mc.default_chunk(10) == 10
    assert mc.default_chunk(10**6) == mc.PER_DEVICE_CHUNK["cpu"] * jax.device_count()
    assert mc.PER_DEVICE_CHUNK["cpu"] % mc.GROUP["cpu"] == 0


@pytest.mark.parametrize(
    "table, message",
    [
        ({"q0_offset": {"dist": "gaussian", "mean": 0, "std": 1}}, "unknown distribution"),
        ({"q0_offset": {"dist": "normal", "mean": 0, "std": -1}}, "must be ≥ 0"),
        ({"q0_offset": {"dist": "normal", "mean": 0}}, "takes exactly"),
        ({"q0_offset": [1, 2]}, "must broadcast to"),
        ({"plant": {"mass": 1.0}}, "has no parameter 'mass'"),
        ({"plant": {"b": {"dist": "constant", "value": 1, "apply": "times"}}}, "apply"),
        ({"stribeck": {"ratio": 0.2}}, "give both"),
        ({"stribeck": {"ratio": 0.2, "speed": 0.0}}, "must be > 0"),
        ({"torque_noise": {"std": 1.0, "hold": 1e-6}}, "levels"),
        ({"periodic": {"harmonics": 0, "amplitude": 1.0}}, "≥ 1"),
        ({"wind": 1.0}, "unknown key"),
        ({"uniform_bad": None}, "unknown key"),
        ({"payload": {"dist": "uniform", "low": 2.0, "high": 1.0}}, "exceeds"),
    ],
)
def test_spec_validation(table, message, setting):
    cfg, _ = setting
    with pytest.raises(ValueError, match=message):
        D.spec_from_dict(table, plant=cfg.experiment.plant, horizon=6.0)


def test_payload_needs_an_end_effector_mass():
    from smrlc_jax.plants import PLANAR2

    with pytest.raises(ValueError, match="no end-effector mass"):
        D.spec_from_dict({"payload": 1.0}, plant=PLANAR2, horizon=1.0)

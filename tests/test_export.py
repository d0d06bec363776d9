"""``smrlc export``: the exported C controller closes the loop around the project's plant with
the simulator's torques (double: to rounding; float: within the float32 spread), and the JSON
and CSV tables are those the simulator runs; bad input exits 2 before anything is written."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import export
from smrlc_jax import trajectory as traj
from smrlc_jax.cli import main
from smrlc_jax.plants.integrate import step as integrate
from smrlc_jax.sim import simulate
from tests.conftest import SMALL

CC = shutil.which("cc")
U_RTOL_DOUBLE = 1e-12  # C double against the float64 simulator, relative to max |u|


def _experiment_toml(tmp_path, **over):
    import tomli_w

    from smrlc_jax import config

    raw = {k: dict(v) for k, v in SMALL.items()}
    raw["experiment"]["periods"] = 2
    for sec, table in over.items():
        raw.setdefault(sec, {}).update(table)
    path = tmp_path / "exp.toml"
    path.write_bytes(tomli_w.dumps(config.load(None, **raw).resolved).encode())
    return path


def _build(tmp_path, src_toml, c_type, extra=()):
    out = tmp_path / f"c_{c_type}"
    args = ["export", str(src_toml), "--format", "c", "--out", str(out), "--c-type", c_type]
    assert main([*args, *extra]) == 0
    lib = out / "libsmrlc.so"
    subprocess.run(
        [CC, "-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-pedantic", "-Werror",
         "-shared", "-fPIC", "-o", str(lib), str(out / "smrlc_controller.c"), "-lm"],
        check=True,
    )  # fmt: skip
    return ctypes.CDLL(str(lib))


def _closed_loop(lib, cfg, c_type, periods):
    """The C controller around the float64 plant: the torque of every step (P·S, n)."""
    real = ctypes.c_double if c_type == "double" else ctypes.c_float
    np_real = np.float64 if c_type == "double" else np.float32
    exp = cfg.experiment
    n = exp.plant.n_dof
    lib.smrlc_state_size.restype = ctypes.c_ulong
    state = ctypes.create_string_buffer(lib.smrlc_state_size())
    lib.smrlc_init(state)
    ref = traj.reference(exp.path, exp.plant, exp.dt)
    with jax.enable_x64(True):
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), cfg.plant_params)
        move = jax.jit(
            lambda q, qd, u: integrate(
                exp.plant, params, q, qd, u, exp.dt, exp.substeps, exp.integrator
            )
        )
        q, qd = jnp.asarray(ref.q[0]), jnp.asarray(ref.qd[0])
        us = []
        S = ref.q.shape[0]
        u_buf = (real * n)()
        for k in range(periods * S):
            q_m = (real * n)(*np.asarray(q, np_real))
            q_d = (real * n)(*np.asarray(ref.q[k % S], np_real))
            lib.smrlc_step(state, q_m, q_d, u_buf)
            u = np.asarray(list(u_buf), np.float64)
            us.append(u)
            q, qd = move(q, qd, jnp.asarray(u))
    return np.asarray(us)


def _simulated_u(cfg, dtype, init=None):
    with jax.enable_x64(True):
        exp = dataclasses.replace(cfg.experiment, dtype=dtype, trace=True)
        res = jax.jit(lambda c: simulate(exp, cfg.gains, cfg.plant_params, None, init_coeffs=c))(
            init
        )
        return np.asarray(res.trace.u, np.float64).reshape(-1, exp.plant.n_dof)


@pytest.mark.skipif(CC is None, reason="no C compiler (cc) on this machine")
@pytest.mark.parametrize("reaching", ["sign", pytest.param("boundary", marks=pytest.mark.slow)])
def test_c_controller_reproduces_the_simulator_in_double_and_float(tmp_path, reaching):
    from smrlc_jax import config

    src = _experiment_toml(tmp_path, controller={"reaching": reaching})
    cfg = config.load(src)
    ref64 = _simulated_u(cfg, "float64")
    lib = _build(tmp_path, src, "double", ["--zero-coefficients"])
    u_c = _closed_loop(lib, cfg, "double", 2)
    scale = np.max(np.abs(ref64))
    assert scale > 0
    np.testing.assert_allclose(u_c, ref64, rtol=0, atol=U_RTOL_DOUBLE * scale)
    # float: within the spread of the simulator's own float32 run
    lib32 = _build(tmp_path, src, "float", ["--zero-coefficients", "--force"])
    u_f = _closed_loop(lib32, cfg, "float", 2)
    spread = np.sqrt(np.mean((_simulated_u(cfg, "float32") - ref64) ** 2))
    err = np.sqrt(np.mean((u_f - ref64) ** 2))
    assert err <= 3 * spread + 1e-6 * scale, (err, spread)


@pytest.mark.skipif(CC is None, reason="no C compiler (cc) on this machine")
def test_c_controller_starts_from_the_learned_coefficients(tmp_path):
    """Exported after 2 simulated periods: the C loop continues from those coefficients as the
    simulator does from init_coeffs."""
    from smrlc_jax import config

    src = _experiment_toml(tmp_path)
    cfg = config.load(src)
    tab = export.controller_tables(cfg)
    learned = np.asarray(tab["coefficients"]["values"])
    assert np.max(np.abs(learned)) > 0
    lib = _build(tmp_path, src, "double")
    u_c = _closed_loop(lib, cfg, "double", 1)
    ref = _simulated_u(cfg, "float64", init=jnp.asarray(learned))[: u_c.shape[0]]
    np.testing.assert_allclose(u_c, ref, rtol=0, atol=U_RTOL_DOUBLE * np.max(np.abs(ref)))


def test_json_and_csv_hold_the_simulator_tables(tmp_path):
    from smrlc_jax import config
    from smrlc_jax.control.learning import tables

    src = _experiment_toml(tmp_path)
    cfg = config.load(src)
    assert main(["export", str(src), "--format", "json", "--out", str(tmp_path / "j")]) == 0
    tab = json.loads((tmp_path / "j" / "controller.json").read_text())
    exp = cfg.experiment
    lay = exp.learning_layout()
    np.testing.assert_array_equal(np.asarray(tab["layout"]["u_loc"]), lay.u_loc)
    U, W = tables(exp.learning, exp.T, exp.dt, exp.a)
    C = np.asarray(tab["coefficients"]["values"])
    w_d = np.asarray(tab["feedforward"])
    assert w_d.shape == (exp.steps_per_period, exp.plant.n_dof)
    np.testing.assert_allclose(w_d[:: exp.a], W @ C)
    assert tab["provenance"]["seed"] == cfg.seed and len(tab["provenance"]["plant_sha256"]) == 64
    assert tab["provenance"]["config"] == cfg.resolved
    assert main(["export", str(src), "--format", "csv", "--out", str(tmp_path / "c")]) == 0
    coef = np.loadtxt(tmp_path / "c" / "coefficients.csv", delimiter=",", skiprows=2)
    np.testing.assert_array_equal(coef, C)
    assert (tmp_path / "c" / "feedforward.csv").read_text().startswith("# smrlc export: ")


def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    src = _experiment_toml(tmp_path, experiment={"controller": "pd"})
    out = tmp_path / "o"
    assert main(["export", str(src), "--format", "json", "--out", str(out)]) == 2
    assert "controller = 'pd'" in capsys.readouterr().err and not out.exists()
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    assert main(["export", str(bad), "--format", "json", "--out", str(out)]) == 2
    assert "has no 'config'" in capsys.readouterr().err
    assert main(["export", str(tmp_path), "--format", "json", "--out", str(out)]) == 2
    assert "is a folder without a summary.json" in capsys.readouterr().err
    good = _experiment_toml(tmp_path)
    out.mkdir()
    (out / "controller.json").write_text("mine")
    assert main(["export", str(good), "--format", "json", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "controller.json").read_text() == "mine"


def test_a_reproduce_run_is_exported_by_its_name(tmp_path, capsys):
    """A reproduce output folder (its summary.json's runs embed their configs): --run picks
    one; without it, or with a wrong or non-SMRLC run, the error lists the SMRLC runs."""
    from smrlc_jax import config

    smrlc = config.load(_experiment_toml(tmp_path)).resolved
    pd = config.load(_experiment_toml(tmp_path, experiment={"controller": "pd"})).resolved
    run_dir = tmp_path / "reproduce"
    run_dir.mkdir()
    runs = [
        {"trajectory": "circle", "run": "smrlc", "controller": "smrlc", "config": smrlc},
        {"trajectory": "circle", "run": "pd", "controller": "pd", "config": pd},
    ]
    (run_dir / "summary.json").write_text(json.dumps({"command": "smrlc reproduce", "runs": runs}))
    out = tmp_path / "o"
    base = ["export", str(run_dir), "--format", "json", "--out", str(out), "--zero-coefficients"]
    for extra, message in (
        ([], "choose one with --run (SMRLC runs: circle/smrlc)"),
        (["--run", "square/smrlc"], "is not a run of"),
        (["--run", "circle/pd"], "is a pd run"),
    ):
        assert main([*base, *extra]) == 2
        assert message in capsys.readouterr().err and not out.exists()
    assert main([*base, "--run", "circle/smrlc"]) == 0
    tab = json.loads((out / "controller.json").read_text())
    assert tab["provenance"]["config"] == smrlc
    toml = _experiment_toml(tmp_path)
    assert main(["export", str(toml), "--run", "circle/smrlc", "--format", "json",
                 "--out", str(tmp_path / "p")]) == 2  # fmt: skip
    assert "is for a reproduce result" in capsys.readouterr().err

"""``smrlc simulate``'s figures, names and option checks; ``smrlc compare``; the light parser
(``--help``/``--version`` without JAX); file permissions; sweep units; noise std validation."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from smrlc_jax import choices, cli, config
from smrlc_jax.cli import main
from tests.conftest import SMALL

ROOT = Path(__file__).resolve().parents[1]


# --- the parser ---------------------------------------------------------------------------------


def test_building_the_parser_imports_no_jax():
    """``smrlc --help`` is fast because parsing imports neither JAX nor matplotlib."""
    code = (
        "import sys\n"
        "import smrlc_jax.cli as c\n"
        "p = c._parser()\n"
        "p.parse_args(['simulate', '--controller', 'pd'])\n"
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'matplotlib', 'optax'))\n"
        "print(heavy)\n"
        "sys.exit(1 if heavy else 0)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_version(capsys):
    from importlib import metadata

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"smrlc {metadata.version('smrlc-jax')}"


def test_choices_equal_the_modules_constants():
    from smrlc_jax import sim
    from smrlc_jax.control import feedback, learning, sliding

    assert choices.CONTROLLERS == feedback.CONTROLLERS
    assert choices.SMC_SCALINGS == feedback.SMC_SCALINGS
    assert choices.LAWS == learning.LAWS
    assert choices.REACHING == sliding.REACHING
    assert choices.DTYPES == sim.DTYPES


def test_help_lists_the_choices(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for values in (choices.CONTROLLERS, choices.LAWS, choices.REACHING, choices.SMC_SCALINGS):
        assert "{" + ",".join(values) + "}" in out
    assert "--no-figures" in out


@pytest.mark.parametrize(
    "controller, given, flagged",
    [
        ("pd", {"--learning": "messner", "--reaching": "boundary"}, ["--learning", "--reaching"]),
        ("pd", {"--smc-scaling": "normalized"}, ["--smc-scaling"]),
        ("smc", {"--learning": "direct", "--reaching": "boundary"}, ["--learning"]),
        ("smc", {"--reaching": "boundary", "--smc-scaling": "normalized"}, []),
        ("smrlc", {"--learning": "messner", "--reaching": "sign"}, []),
        ("smrlc", {"--smc-scaling": "literal"}, ["--smc-scaling"]),
    ],
)
def test_inapplicable(controller, given, flagged):
    wrong = choices.inapplicable(controller, {**{f: None for f in choices.APPLIES_TO}, **given})
    assert [w.split()[0] for w in wrong] == flagged


def _sentinel(*a, **k):
    raise AssertionError("reached the simulation")


def test_contradictory_options_exit_2_before_compute(monkeypatch, tmp_path, capsys):
    from smrlc_jax import sim

    monkeypatch.setattr(sim, "simulate_jit", _sentinel)
    monkeypatch.chdir(tmp_path)
    argv = ["simulate", "--controller", "pd", "--learning", "messner", "--reaching", "boundary"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--learning messner" in err and "--reaching boundary" in err and "pd" in err
    assert len(err.strip().splitlines()) == 1
    # the controller of the config counts too (the default config's is smrlc)
    assert main(["simulate", "--smc-scaling", "normalized"]) == 2
    assert "config's controller smrlc" in capsys.readouterr().err
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize(
    "overrides, name",
    [
        ({}, "rtz_circle_smrlc_nodal_sign.json"),
        ({"learning": {"law": "messner"}}, "rtz_circle_smrlc_messner_sign.json"),
        ({"controller": {"reaching": "boundary"}}, "rtz_circle_smrlc_nodal_boundary.json"),
        ({"experiment": {"controller": "pd"}}, "rtz_circle_pd.json"),
        (
            {"experiment": {"controller": "smc", "dtype": "float64"}, "controller": {}},
            "rtz_circle_smc_sign_literal_float64.json",
        ),
        (
            {"experiment": {"controller": "smc"}, "controller": {"smc_scaling": "normalized"}},
            "rtz_circle_smc_sign_normalized.json",
        ),
    ],
)
def test_default_out_names_what_varies(overrides, name):
    cfg = config.load(None, **overrides)
    assert cli.default_out(cfg) == Path("results/simulate") / name


# --- simulate end to end (small), then compare ----------------------------------------------------


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    """Three small runs in a scratch folder, default output names: A (figures), B (--learning
    messner, trace limit 0: only the per-period figure), C (A's settings, --no-figures)."""
    import tomli_w

    folder = tmp_path_factory.mktemp("simulate")
    raw = tomllib.loads(config.DEFAULT_CONFIG.read_text())
    for sec, table in SMALL.items():
        raw[sec].update(table)
    cfg = folder / "small.toml"
    cfg.write_bytes(tomli_w.dumps(raw).encode())
    base = ["simulate", "--config", str(cfg), "--periods", "2"]
    logs = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        import contextlib
        import io

        for tag, extra, limit in (
            ("A", [], cli.TRACE_FIGURE_LIMIT),
            ("B", ["--learning", "messner"], 0),
            ("C", ["--no-figures", "--out", "c.json"], cli.TRACE_FIGURE_LIMIT),
        ):
            mp.setattr(cli, "TRACE_FIGURE_LIMIT", limit)
            out, err = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc = main(base + extra)
            logs[tag] = (rc, out.getvalue(), err.getvalue())
    return folder, cfg, logs


def _pngs(folder: Path) -> set[str]:
    return {p.name for p in folder.rglob("*.png")}


def test_simulate_writes_figures_beside_the_json(sim_runs):
    import matplotlib.image as mpimg

    folder, _, logs = sim_runs
    assert all(rc == 0 for rc, _, _ in logs.values()), logs
    sim = folder / "results" / "simulate"
    a, b = "rtz_circle_smrlc_nodal_sign", "rtz_circle_smrlc_messner_sign"
    assert (sim / f"{a}.json").is_file() and (sim / f"{b}.json").is_file()
    assert _pngs(folder) == {
        f"{a}_error.png",
        f"{a}_period_first.png",
        f"{a}_period_last.png",
        f"{b}_error.png",
    }
    for name in _pngs(folder):
        img = mpimg.imread(sim / name)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
        assert img[..., :3].std() > 0.01  # not blank
    assert "no e, s, u figures" in logs["B"][2] and "MiB" in logs["B"][2]
    assert f"{a}_period_last.png" in logs["A"][1]


def test_simulate_table_has_torque_units(sim_runs):
    out = sim_runs[2]["A"][1]
    assert "max|u_theta| [N·m]" in out and "max|u_R| [N]" in out and "max|u_Z| [N]" in out


def test_figures_do_not_change_the_numbers(sim_runs):
    """A (traced for its figures) and C (no trace) give the same per-period numbers, bit for
    bit (JSON holds the float64 repr of the float32 results)."""
    folder = sim_runs[0]
    a = json.loads((folder / "results/simulate/rtz_circle_smrlc_nodal_sign.json").read_text())
    c = json.loads((folder / "c.json").read_text())
    for key in ("max_abs_error", "rms_error", "rms_s", "max_abs_torque", "ee_max_error_mm"):
        assert a["per_period"][key] == c["per_period"][key], key  # bit for bit


def test_existing_figures_are_not_replaced_without_force(sim_runs, monkeypatch, capsys, tmp_path):
    """The figures of a run whose JSON was removed: refused before any compute."""
    from smrlc_jax import sim

    folder, cfg, _ = sim_runs
    work = tmp_path / "w"
    shutil.copytree(folder / "results", work / "results")
    (work / "results/simulate/rtz_circle_smrlc_nodal_sign.json").unlink()
    monkeypatch.chdir(work)
    monkeypatch.setattr(sim, "simulate_jit", _sentinel)
    assert main(["simulate", "--config", str(cfg), "--periods", "2"]) == 2
    assert "rtz_circle_smrlc_nodal_sign_error.png' exists" in capsys.readouterr().err


def test_compare_overlays_and_tabulates(sim_runs, tmp_path, capsys):
    folder = sim_runs[0]
    a = folder / "results/simulate/rtz_circle_smrlc_nodal_sign.json"
    b = folder / "results/simulate/rtz_circle_smrlc_messner_sign.json"
    fig = tmp_path / "cmp.png"
    assert main(["compare", str(a), str(b), "--out", str(fig)]) == 0
    out = capsys.readouterr().out
    assert fig.is_file() and fig.stat().st_size > 10_000
    ra, rb = (json.loads(p.read_text()) for p in (a, b))
    for key in ("max_abs_error", "rms_error"):
        va, vb = ra["per_period"][key][-1][1], rb["per_period"][key][-1][1]  # joint R (m → mm)
        assert f"{1e3 * vb:.4g} (×{vb / va:.3g})" in out
    assert "learning.law: 'nodal' | 'messner'" in out
    assert "R [mm]" in out and "theta [mrad]" in out
    # the figure exists now: not replaced without --force
    assert main(["compare", str(a), str(b), "--out", str(fig)]) == 2
    assert "--force" in capsys.readouterr().err


def test_compare_refuses_other_files_and_other_joints(sim_runs, tmp_path, capsys):
    folder = sim_runs[0]
    a = folder / "results/simulate/rtz_circle_smrlc_nodal_sign.json"
    rec = json.loads(a.read_text())
    sweep = tmp_path / "summary.json"
    sweep.write_text(json.dumps({"points": [], "grid": {}, "joint_names": ["q"]}))
    assert main(["compare", str(a), str(sweep), "--no-figure"]) == 2
    assert "a results file of smrlc sweep" in capsys.readouterr().err

    joints = tmp_path / "joints.json"
    joints.write_text(json.dumps({**rec, "joint_names": ["q1", "q2", "q3"]}))
    assert main(["compare", str(a), str(joints), "--no-figure"]) == 2
    assert "compare runs of the same joints" in capsys.readouterr().err

    plant = tmp_path / "plant.json"
    other = json.loads(json.dumps(rec))
    other["config"]["experiment"]["plant"] = "planar2"
    plant.write_text(json.dumps(other))
    assert main(["compare", str(a), str(plant), "--no-figure"]) == 2
    assert "compare runs of one plant" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.png"))


# --- files, sweep units, noise ------------------------------------------------------------------


@pytest.mark.parametrize("umask, mode", [("022", 0o644), ("077", 0o600), ("002", 0o664)])
def test_output_files_respect_the_umask(tmp_path, umask, mode):
    code = (
        "import os, sys\n"
        "from smrlc_jax.results import write_json, write_atomic\n"
        "a = write_json(sys.argv[1] + '/a.json', {'x': 1})\n"
        "b = write_atomic(sys.argv[1] + '/sub/b.png', b'png')\n"
        "print(oct(os.stat(a).st_mode & 0o777), oct(os.stat(b).st_mode & 0o777))\n"
    )
    r = subprocess.run(
        ["sh", "-c", f'umask {umask} && exec "$0" -c "$1" "$2"', sys.executable, code, tmp_path],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [oct(mode), oct(mode)]


def _summary(key: str) -> dict:
    stats = {"p50": [1.0], "p95": [2.0], "max": [3.0]}
    return {"points": [{"scales": {}, "diverged": 0, "samples": 4, key: stats}]}


def test_sweep_table_header_has_one_unit():
    from smrlc_jax.cli_sweep import format_summary

    head = format_summary(_summary("ee_max_error_mm")).splitlines()[0]
    assert "end-effector max error [mm]" in head and "ee_max_error_mm" not in head
    head = format_summary(_summary("joint_error_norm")).splitlines()[0]
    assert "rad and m" in head and "joint_error_norm" not in head


def test_sweep_histogram_per_joint_in_its_unit():
    from smrlc_jax import plots_sweep

    v = np.linspace(1e-3, 2e-3, 8)
    fig = plots_sweep.histogram(
        1e3 * v, v, n_diverged=0, per_joint=[("theta", "rad", v), ("R", "m", v)]
    )
    labels = [ax.get_xlabel() for ax in fig.axes]
    assert len(labels) == 4
    assert "[mm]" in labels[0] and "theta" in labels[1] and "[mrad]" in labels[1]
    assert "R" in labels[2] and "[mm]" in labels[2] and "rad and m mixed" in labels[3]
    np.testing.assert_allclose(
        sorted(p.get_x() for p in fig.axes[1].patches)[0], 1.0, rtol=1e-6
    )  # mrad: 1e-3 rad drawn at 1


@pytest.mark.parametrize(
    "table, needle",
    [
        ({"torque_noise": {"std": [-1.0, 0.0, 0.0]}}, "must be ≥ 0 (a standard deviation)"),
        ({"torque_noise": {"std": -0.5}}, "must be ≥ 0 (a standard deviation)"),
        (
            {"torque_noise": {"std": {"dist": "uniform", "low": -0.1, "high": 0.1}}},
            "uniform.low must be ≥ 0",
        ),
        (
            {"torque_noise": {"std": {"dist": "normal", "mean": 0.1, "std": 0.01}}},
            "a normal draw can be negative",
        ),
        ({"meas_noise": [1e-6, -1e-6, 0.0]}, "[montecarlo].meas_noise: every value must be ≥ 0"),
    ],
)
def test_negative_noise_std_is_refused(table, needle):
    from smrlc_jax.disturbance import spec_from_dict
    from smrlc_jax.plants import RTZ

    with pytest.raises(ValueError) as exc:
        spec_from_dict(table, plant=RTZ, horizon=2.0)
    assert needle in str(exc.value)


def test_nonnegative_noise_std_is_accepted():
    from smrlc_jax.disturbance import spec_from_dict
    from smrlc_jax.plants import RTZ

    spec = spec_from_dict(
        {
            "torque_noise": {"std": [0.0, 0.1, 0.1]},
            "meas_noise": {"dist": "lognormal", "median": 1e-6, "sigma": 0.1},
        },
        plant=RTZ,
        horizon=2.0,
    )
    assert spec.torque_noise_std is not None and spec.meas_noise_std is not None


def test_error_figure_of_a_diverged_run(tmp_path):
    """All-null periods (a run that blew up in period 1: a log axis with no finite value used to
    raise in matplotlib) draw, alone and beside a run that diverges later."""
    import matplotlib.image as mpimg

    from smrlc_jax import plots

    nulls = {"max_abs_error": [[None, None]] * 2, "rms_error": [[None, None]] * 2}
    later = {
        "max_abs_error": [[1e-3, 2e-3], [None, None]],
        "rms_error": [[5e-4, 1e-3], [None, None]],
    }
    for runs in ({"blew up": nulls}, {"blew up": nulls, "later": later}):
        path = plots.error_per_period(runs, ["q1", "R"], ["rad", "m"], tmp_path / "e.png")
        assert mpimg.imread(path).shape[0] > 200
    rec = {
        "joint_names": ["q1", "R"],
        "joint_units": ["rad", "m"],
        "per_period": nulls,
        "controller": "pd",
        "reaching": "sign",
        "diverged": True,
        "dt": 1e-3,
    }
    (path,) = plots.simulate_figures(rec, None, tmp_path / "d.json")
    assert path.name == "d_error.png" and path.is_file()

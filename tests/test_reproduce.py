"""`smrlc reproduce`: the figure functions, the output folder's protection, the parameter
variants of the sensitivity run, and one end-to-end run with 2 periods (about 25 s, most of it
compiling the ten simulations once)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from smrlc_jax import cli, plots
from smrlc_jax import cli_reproduce as cr

PNG = b"\x89PNG\r\n\x1a\n"
E2E_PERIODS = 2


def _is_png(path):
    return path.is_file() and path.read_bytes()[:8] == PNG


def test_figure_functions_write_png(tmp_path):
    t = np.linspace(0, 20, 2001)
    p1 = plots.time_series(
        t,
        [("(a)", {"x": np.sin(t), "y": np.cos(t)}), ("(b)", {"z": np.sin(2 * t)})],
        tmp_path / "a" / "ts.png",
        ylabel="e (mm)",
        title="title",
        period=10.0,
        sharey=True,
    )
    phi = np.linspace(0, 2 * np.pi, 500)
    d = np.stack([np.cos(phi), np.sin(phi)], axis=1) * 0.1
    p2 = plots.path_tracking(
        d, d * 1.001, tmp_path / "path.png", axis_labels=("Y (m)", "Z (m)"), magnify=50
    )
    p3 = plots.per_period(
        [("circle", {"a": np.geomspace(3, 0.3, 10)}), ("square", {"b": np.ones(10)})],
        tmp_path / "pp.png",
        ylabel="mm",
    )
    for p in (p1, p2, p3):
        assert _is_png(p)
    assert not list(tmp_path.rglob("*.tmp"))  # atomic writes leave no temporaries


@pytest.fixture
def drawn(monkeypatch):
    """The Figure objects the plot functions save (rendered, so that limits and ticks are final)."""
    figs = []

    def keep(fig, path, dpi=None):
        fig.canvas.draw()
        figs.append(fig)
        return path

    monkeypatch.setattr(plots, "save", keep)
    return figs


def test_shared_y_covers_every_panel_and_legends_sit_outside(tmp_path, drawn):
    t = np.linspace(0, 2 * np.pi, 201)
    small, large = 0.5 * np.sin(t), 4.0 * np.cos(t + np.pi / 2)  # the large one in the first panel
    plots.time_series(t, [("(a)", {"a": large}), ("(b)", {"b": small})], tmp_path / "x.png",
                      ylabel="e (mm)", sharey=True)  # fmt: skip
    axes = drawn[0].axes
    for ax in axes:
        lo, hi = ax.get_ylim()
        assert lo <= -4.0 + 1e-9 and hi >= 4.0 - 1e-9  # no panel clips the other's data
        legend = ax.get_legend().get_window_extent()
        assert legend.x0 >= ax.get_window_extent().x1  # right of the data, hiding none


def test_tune_traces_label_both_axes_with_whole_steps(tmp_path, drawn):
    steps = np.arange(3.0)
    plots.optimiser_trace(steps, [("loss", "L (mm)", {"L": [3.0, 2.0, 1.0]})], tmp_path / "l.png")
    plots.per_period([("x", {"a": np.arange(1, 4.0)})], tmp_path / "p.png", ylabel="m")
    for fig in drawn:
        ax = fig.axes[0]
        assert ax.get_xlabel() and ax.get_ylabel()
        ticks = [v for v in ax.get_xticks() if ax.get_xlim()[0] <= v <= ax.get_xlim()[1]]
        assert ticks and all(float(v).is_integer() for v in ticks), ticks
    per_period = drawn[1]
    assert per_period.legends and per_period.axes[0].get_legend() is None  # below, hiding none


def test_path_figure_error_panel_and_magnification(tmp_path, drawn):
    """The magnification is sized on the typical error, so one start-up excursion does not
    shrink it to ×2; the error panel shows the error at true scale with the corners marked."""
    n = 400
    s = np.linspace(0, 4, n, endpoint=False)
    side = np.floor(s).astype(int)
    f = s - side
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], float) * 0.05
    d = corners[side] + f[:, None] * (corners[side + 1] - corners[side])
    err = np.full(n, 2e-4)
    err[:5] = 5e-3  # a start-up excursion, 25× the rest
    m = d + err[:, None] * np.array([0.0, 1.0])
    k = cr._magnification(d, m)
    assert k is not None and k >= 20  # the old largest-error rule gave ×2
    marks = [0, 100, 200, 300]
    plots.path_tracking(d, m, tmp_path / "p.png", axis_labels=("X (m)", "Z (m)"), magnify=k,
                        t=0.01 * np.arange(n), marks=marks)  # fmt: skip
    true, magnified, error = drawn[0].axes
    assert f"×{k:g}" in magnified.get_title() and f"×{k:g}" in magnified.get_ylabel()
    y = error.get_lines()[0].get_ydata()
    np.testing.assert_allclose(y, 1e3 * err)  # mm, unmagnified
    assert len([ln for ln in error.get_lines() if ln.get_linestyle() == ":"]) == 4


def test_plots_need_no_display_and_no_pyplot(tmp_path):
    env = {
        k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MPLBACKEND", "WAYLAND_DISPLAY")
    }
    code = (
        "import sys, numpy as np; from smrlc_jax import plots; "
        f"plots.per_period([('x', {{'a': np.arange(1, 4.0)}})], {str(tmp_path / 'f.png')!r}, "
        "ylabel='m'); "
        "assert 'matplotlib.pyplot' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=tmp_path)
    assert _is_png(tmp_path / "f.png")


def test_magnification_is_one_two_five():
    d = np.zeros((10, 2))
    d[:, 0] = np.linspace(0, 0.1, 10)
    m = d.copy()
    m[:, 1] += 3e-4  # 0.3 mm on a 0.1 m path: ×33 → 20
    assert cr._magnification(d, m) == 20.0
    assert cr._magnification(d, d) is None


def test_refuses_existing_results_without_force(tmp_path, capsys):
    (tmp_path / "claims.json").write_text("[]")
    assert cli.main(["reproduce", "--out", str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "claims.json").read_text() == "[]"


@pytest.mark.parametrize("extra", [["--periods", "0"], ["--jobs", "0"]])
def test_bad_numbers_are_refused(tmp_path, extra, capsys):
    assert cli.main(["reproduce", "--out", str(tmp_path / "o"), *extra]) == 2
    assert "must be ≥ 1" in capsys.readouterr().err


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert cli.main(["reproduce", "--out", str(f)]) == 2
    assert "is a file" in capsys.readouterr().err


def test_sensitivity_variants_scale_the_assumed_groups():
    from smrlc_jax import config

    cfg = config.load(None)
    sens = cr.read_plan()["sensitivity"]
    v = cr.param_variants(cfg.plant_params, cfg.nominal_params, sens)
    f = sens["factor"]
    assert list(v)[0] == "baseline" and len(v) == 7
    p, n, _ = v[f"friction*{f:g}"]
    np.testing.assert_allclose(p.b, f * np.asarray(cfg.plant_params.b))
    np.testing.assert_allclose(n.Fc, f * np.asarray(cfg.nominal_params.Fc))
    np.testing.assert_allclose(p.M4, cfg.plant_params.M4)
    p, n, _ = v[f"masses/{f:g}"]
    np.testing.assert_allclose(p.M3, np.asarray(cfg.plant_params.M3) / f)
    np.testing.assert_allclose(n.I1, np.asarray(cfg.nominal_params.I1) / f)
    p, n, _ = v[f"model_error*{f:g}"]
    assert p is cfg.plant_params
    np.testing.assert_allclose(n.M4, 4.0 - 2 * 0.4)  # 10 % light → 20 % light
    np.testing.assert_allclose(n.b, 0.0)  # half the friction → none (clipped at zero)
    _, n, _ = v[f"model_error/{f:g}"]
    np.testing.assert_allclose(n.Fc, 0.75 * np.asarray(cfg.plant_params.Fc))


def test_sensitivity_plan_names_real_parameters():
    from smrlc_jax import config
    from smrlc_jax.config import ConfigError

    cfg = config.load(None)
    with pytest.raises(ConfigError, match="mass_typo"):
        cr.param_variants(
            cfg.plant_params,
            cfg.nominal_params,
            {**cr.read_plan()["sensitivity"], "masses": ["mass_typo"]},
        )


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "out"
    rc = cli.main(["reproduce", "--out", str(out), "--periods", str(E2E_PERIODS)])
    return rc, out


def test_end_to_end_writes_every_file(reproduced, capsys):
    rc, out = reproduced
    assert rc == 0
    claims = json.loads((out / "claims.json").read_text())
    assert isinstance(claims, list) and len(claims) == 10
    for c in claims:
        assert {"id", "claim", "criterion", "measured", "passed"} <= set(c)
        assert isinstance(c["passed"], bool)
    assert (out / "claims.md").read_text().startswith("# Claims")
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert len(figs) == 9 and all(_is_png(out / "figures" / f) for f in figs)
    for n in ("08", "09", "10", "12", "13"):
        assert any(f.startswith(f"fig{n}") for f in figs), n
    assert not list(out.rglob("*.tmp"))


def test_end_to_end_summary_schema(reproduced):
    _, out = reproduced
    s = json.loads((out / "summary.json").read_text())
    assert {"provenance", "runs", "claims", "files", "wall_s"} <= set(s)
    assert {"config", "seed", "jax", "device", "smrlc_jax"} <= set(s["provenance"])
    assert set(s["provenance"]["config"]) == {"circle", "square"}
    runs = {(r["trajectory"], r["run"]) for r in s["runs"]}
    assert runs == {(t, r) for t in ("circle", "square") for r in cr.RUNS}
    for r in s["runs"]:
        assert r["periods"] == E2E_PERIODS and not r["diverged"]
        assert np.asarray(r["per_period"]["max_abs_error"]).shape == (E2E_PERIODS, 3)
        assert len(r["per_period"]["ee_max_error_mm"]) == E2E_PERIODS
        assert {"config", "versions", "controller", "reaching", "smc_scaling"} <= set(r)
    smc = {r["smc_scaling"] for r in s["runs"] if r["controller"] == "smc"}
    assert smc == {"literal", "normalized"}


@pytest.mark.slow  # a second whole reproduction (--force); the refusal without it is checked above
def test_end_to_end_again_needs_force(reproduced, capsys):
    rc, out = reproduced
    assert cli.main(["reproduce", "--out", str(out), "--periods", str(E2E_PERIODS)]) == 2
    (out / "sensitivity.md").write_text("stale")  # from an earlier --sensitivity run
    capsys.readouterr()
    assert cli.main(["reproduce", "--out", str(out), "--periods", str(E2E_PERIODS), "--force"]) == 0
    printed = capsys.readouterr().out
    assert "rows pass" in printed and str(out) in printed
    for c in json.loads((out / "claims.json").read_text()):
        assert f"{c['id']:<3} " in printed
    assert not (out / "sensitivity.md").exists()

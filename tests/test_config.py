"""Bad input: every rejected config value gives exit 2 and a one-line message naming the key."""

import json
import tomllib

import pytest

from smrlc_jax import config
from smrlc_jax.cli import main

BASE = tomllib.loads(config.DEFAULT_CONFIG.read_text())


def _write(tmp_path, raw):
    import tomli_w

    p = tmp_path / "c.toml"
    p.write_bytes(tomli_w.dumps(raw).encode())
    return p


def _with(section, key, value):
    raw = {k: dict(v) for k, v in BASE.items()}
    raw.setdefault(section, {})[key] = value
    return raw


BAD = [
    (("gains", "K", [100.0, -1.0, 380.0]), "[gains].K"),
    (("gains", "Q", [0.0, 1.0, 1.0]), "[gains].Q"),
    (("gains", "Lambda", [30.0, float("nan"), 30.0]), "[gains].Lambda"),
    (("gains", "K_L", [1.0, 2.0]), "[gains].K_L has 2 entries"),
    (("gains", "Kp", [1.0, 2.0, 3.0]), "unknown key(s) [gains].Kp"),
    (("experiment", "colour", "red"), "unknown key(s) [experiment].colour"),
    (("timing", "dt", 0.003), "not a whole number of steps"),
    (("timing", "a", 7), "[timing].a = 7 does not divide"),
    (("learning", "N", 1), "[learning].N = 1 must be ≥ 2"),
    (("learning", "kernel_span", 20.0), "longer than the period"),
    (("learning", "kernel_span", 2.0), "disagrees with kernel_slope"),
    (("experiment", "controller", "lqr"), "[experiment].controller = 'lqr'; allowed"),
    (("learning", "law", "magic"), "[learning].law = 'magic'; allowed"),
    (("plant", "M4", -4.0), "[plant].M4"),
    (("trajectory", "v_max", 0.01), "v_max"),
]


@pytest.mark.parametrize("change,message", BAD, ids=[f"{c[0]}.{c[1]}" for c, _ in BAD])
def test_bad_config_exits_2(tmp_path, capsys, change, message):
    path = _write(tmp_path, _with(*change))
    with pytest.raises(config.ConfigError) as err:
        config.load(path)
    assert message in str(err.value)
    rc = main(["simulate", "--config", str(path), "--out", str(tmp_path / "o.json")])
    captured = capsys.readouterr()
    assert rc == 2
    assert message in captured.err and "Traceback" not in captured.err
    assert len(captured.err.strip().splitlines()) == 1
    assert not (tmp_path / "o.json").exists()


def test_missing_and_malformed_files(tmp_path, capsys):
    assert main(["simulate", "--config", str(tmp_path / "nope.toml")]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[gains\nK = 1")
    assert main(["simulate", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "not valid TOML" in err


def test_paper_values_in_configs_match_paper_data():
    paper = tomllib.loads((config.DATA_DIR / "paper" / "liu_lee_2000.toml").read_text())
    for name in ("rtz_circle", "rtz_square"):
        cfg = config.load(config.EXPERIMENTS_DIR / f"{name}.toml")
        for g, v in paper["gains"].items():
            assert cfg.resolved["gains"][g] == v
        assert cfg.experiment.a == paper["learning"]["a"]
        assert cfg.experiment.learning.N == paper["learning"]["N"]
        assert cfg.experiment.learning.kernel_span == paper["learning"]["kernel_span"]
    circle = config.load().experiment.path
    assert (circle.radius, circle.T, circle.v_max) == tuple(
        paper["circle"][k] for k in ("radius", "T", "v_max")
    )


def test_simulate_cli_json_contract(tmp_path, capsys):
    out = tmp_path / "r.json"
    import tests.conftest as c

    raw = {k: dict(v) for k, v in BASE.items()}
    for sec, table in c.SMALL.items():
        raw[sec].update(table)
    path = _write(tmp_path, raw)
    assert main(["simulate", "--config", str(path), "--periods", "2", "--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    for key in (
        "config",
        "versions",
        "controller",
        "joint_names",
        "dt",
        "period_s",
        "periods",
        "diverged",
        "per_period",
    ):
        assert key in rec
    pp = rec["per_period"]
    assert len(pp["max_abs_error"]) == 2 and len(pp["max_abs_error"][0]) == 3
    assert len(pp["ee_max_error_mm"]) == 2
    assert rec["diverged"] is False
    # an existing results file is not overwritten without --force
    assert main(["simulate", "--config", str(path), "--periods", "2", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err

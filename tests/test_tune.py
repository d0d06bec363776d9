"""Gain tuning: the positive parametrisation round-trips, every loss's gradient matches central
finite differences (float64), the NaN guard backs off, a short tune lowers the loss and writes
a tuned.toml that the experiment loader and ``smrlc simulate`` accept, and bad tuning configs
exit with status 2 and a message naming the key."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import cli_tune, config, tune
from smrlc_jax.cli import main
from smrlc_jax.disturbance import spec_from_dict
from tests.conftest import small_config

ROUND_TRIP_RTOL_F64 = 1e-12  # to_gains(to_theta(g)) = g, float64 (a few ulp through exp/log)
GRAD_FD_RTOL_F64 = 2e-5  # ∇L·v against (L(θ+hv) − L(θ−hv))/2h, float64, h = FD_STEP
FD_STEP = 1e-5  # in θ (relative change of the gains ≈ 1e-5)
CVAR_RTOL = 1e-6
GROUPED_RTOL_F32 = (
    1e-4  # grouped vs one vmap, float32: rounding, amplified by sgn-free boundary law
)

MC = {
    "plant": {"b": {"dist": "lognormal", "median": 1.0, "sigma": 0.2}},
    "payload": {"dist": "uniform", "low": 0.0, "high": 1.0},
}


def _small_problem(loss: tune.Loss, *, dtype="float32", reaching="boundary", n=2, free=None):
    """The conftest circle (2 periods of 2 s) with a Monte-Carlo batch of n samples."""
    cfg = small_config(experiment={"periods": 2}, controller={"reaching": reaching})
    exp = dataclasses.replace(cfg.experiment, dtype=dtype)
    spec = spec_from_dict(MC, plant=exp.plant, horizon=exp.periods * exp.T)
    bexp, batch = tune.make_batch(
        exp, cfg.plant_params, cfg.nominal_params, spec, n_samples=n, seed=0
    )
    free = free or (
        ["Lambda", "Gamma", "K", "Q", "K_L"] + (["delta"] if reaching == "boundary" else [])
    )
    param = tune.make_parametrization(cfg.gains, free, boxes={"Q": [0.05, 5.0]})
    return tune.Problem(exp, cfg.gains, param, loss, tune.Surrogate(), batch, bexp)


# --- parametrisation -------------------------------------------------------------------------


@pytest.mark.parametrize("transform", tune.TRANSFORMS)
def test_parametrization_round_trips_and_stays_positive(transform):
    cfg = small_config()
    boxes = {"K": [10.0, 1000.0], "Q": [[0.1, 0.2, 0.3], [2.0, 3.0, 4.0]], "K_L": [1.0, math.inf]}
    with jax.enable_x64(True):
        param = tune.make_parametrization(
            cfg.gains, ["Lambda", "K", "Q", "K_L"], transform=transform, boxes=boxes
        )
        theta = param.to_theta(cfg.gains, "float64")
        back = param.to_gains(theta, cfg.gains)
        for k in tune.GAIN_NAMES:
            np.testing.assert_allclose(
                getattr(back, k), getattr(cfg.gains, k), rtol=ROUND_TRIP_RTOL_F64, err_msg=k
            )
        assert all(float(jnp.abs(theta[k]).max()) < 10 for k in theta)
        for big in (-60.0, 60.0):
            g = param.to_gains({k: jnp.full_like(v, big) for k, v in theta.items()}, cfg.gains)
            for k in param.free:
                v = np.asarray(getattr(g, k))
                assert np.all(v > 0) and np.all(np.isfinite(v)), (k, big, v)
            assert np.all(np.asarray(g.K) >= 10.0) and np.all(np.asarray(g.K) <= 1000.0)
            assert np.all(np.asarray(g.K_L) >= 1.0)


@pytest.mark.parametrize(
    "free,boxes,match",
    [
        (["Kp"], {}, r"unknown gain name\(s\) \['Kp'\]"),
        ([], {}, "no free gains"),
        (["K"], {"K": [500.0, 50.0]}, "must be below the upper end"),
        (["K"], {"K": [0.0, 50.0]}, "must be > 0"),
        (["K"], {"K": [200.0, 5000.0]}, "lies outside its box"),
        (["K"], {"Q": [0.1, 2.0]}, "not free"),
        (["K", "K"], {}, "twice"),
    ],
)
def test_parametrization_rejects(free, boxes, match):
    with pytest.raises(ValueError, match=match):
        tune.make_parametrization(small_config().gains, free, boxes=boxes)


def test_cvar_is_the_mean_of_the_worst_fraction():
    v = jnp.asarray([1.0, 5.0, 2.0, 4.0, 3.0])
    np.testing.assert_allclose(tune.cvar(v, 0.4), 4.5, rtol=CVAR_RTOL)
    np.testing.assert_allclose(tune.cvar(v, 1.0), 3.0, rtol=CVAR_RTOL)
    np.testing.assert_allclose(tune.cvar(v, 0.01), 5.0, rtol=CVAR_RTOL)


# --- gradients against finite differences ----------------------------------------------------

# Every simulated loss carries a small torque-RMS term, so that all of them read the torque
# trace and share one compiled simulation (and its VJP).
TRACE = {"torque_rms": 1e-3, "torque_ref": (2.0, 10.0, 60.0)}
MAX_CVAR = tune.SimLoss(error="max", reduce="cvar", alpha=0.5, last_periods=2, **TRACE)
LOSSES = {
    "simulated_mean_rms_saturation_torque_chattering": tune.Loss(
        "simulated",
        simulated=tune.SimLoss(
            joint_weights=(0.3, 1.0, 1.0),
            saturation=1.0,
            torque_limit=(1.0, 5.0, 40.0),
            **{**TRACE, "torque_rms": 0.1},
            chattering=5.0,
        ),
    ),
    "simulated_cvar_max": tune.Loss("simulated", simulated=MAX_CVAR),
    "bound": tune.Loss("bound"),
    "bound_infeasible": tune.Loss("bound", bound=tune.BoundLoss(L0=21.6, L1=117.0, L2=110.0)),
    "mix": tune.Loss("mix", simulated=MAX_CVAR, weight_simulated=1.0, weight_bound=0.5),
}


# The default suite checks the simulated loss with every penalty (the bound's gradient is checked
# in test_theorem); each other loss, the mix included, in the slow suite.
FD_DEFAULT = ("simulated_mean_rms_saturation_torque_chattering",)


@pytest.mark.parametrize(
    "name", [n if n in FD_DEFAULT else pytest.param(n, marks=pytest.mark.slow) for n in LOSSES]
)
def test_gradient_matches_central_differences(name):
    loss = LOSSES[name]
    with jax.enable_x64(True):
        prob = _small_problem(loss, dtype="float64")
        theta0 = prob.theta0()
        rng = np.random.default_rng(7)
        theta = {k: v + jnp.asarray(0.2 * rng.standard_normal(v.shape)) for k, v in theta0.items()}
        direction = {k: jnp.asarray(rng.standard_normal(v.shape)) for k, v in theta.items()}
        norm = math.sqrt(sum(float(jnp.sum(d * d)) for d in direction.values()))
        direction = {k: d / norm for k, d in direction.items()}
        f = lambda th: tune.objective(prob, th)[0]
        (value, aux), grad = jax.value_and_grad(lambda th: tune.objective(prob, th), has_aux=True)(
            theta
        )
        if name == "bound_infeasible":
            assert not bool(aux["feasible"]) and float(aux["margin"]) < 0
        if name == "bound":
            assert bool(aux["feasible"])
        analytic = sum(float(jnp.sum(grad[k] * direction[k])) for k in theta)
        shift = lambda s: {k: theta[k] + s * direction[k] for k in theta}
        fd = (float(f(shift(FD_STEP))) - float(f(shift(-FD_STEP)))) / (2 * FD_STEP)
    assert math.isfinite(float(value))
    assert abs(analytic) > 0
    np.testing.assert_allclose(analytic, fd, rtol=GRAD_FD_RTOL_F64)


FORWARD_RTOL_F64 = 1e-9  # forward- against reverse-mode gradient, float64 (rounding only)
COMPILES: list = []  # XLA backend compilations, as JAX reports them
jax.monitoring.register_event_duration_secs_listener(
    lambda event, _secs, **kw: COMPILES.append(event) if "backend_compile" in event else None
)


def test_forward_mode_helper_equals_value_and_grad():
    """derivatives.value_and_grad_forward on a pytree with aux: jax.value_and_grad's value,
    aux and gradient (structure, dtype), float64; a non-scalar loss and an unknown mode fail."""
    from smrlc_jax import derivatives

    def f(p, c):
        y = jnp.sin(p["a"]) @ p["b"] + c * jnp.sum(p["a"] ** 3)
        return y, {"y2": y * y}

    with jax.enable_x64(True):
        p = {"a": jnp.array([0.3, -1.2]), "b": jnp.array([[1.0, 2.0, 0.5], [0.1, -0.4, 3.0]])}
        (v1, a1), g1 = jax.value_and_grad(
            lambda q: (jnp.sum(f(q, 2.0)[0]), f(q, 2.0)[1]), has_aux=True
        )(p)
        (v2, a2), g2 = derivatives.value_and_grad(
            lambda q: (jnp.sum(f(q, 2.0)[0]), f(q, 2.0)[1]), "forward", has_aux=True
        )(p)
        np.testing.assert_allclose(float(v2), float(v1), rtol=1e-15)
        np.testing.assert_allclose(np.asarray(a2["y2"]), np.asarray(a1["y2"]), rtol=1e-15)
        for k in p:
            assert g2[k].shape == p[k].shape and g2[k].dtype == p[k].dtype
            np.testing.assert_allclose(np.asarray(g2[k]), np.asarray(g1[k]), rtol=1e-13)
        with pytest.raises(TypeError, match="scalar"):
            derivatives.value_and_grad_forward(lambda q: f(q, 1.0)[0])(p)
    with pytest.raises(ValueError, match="allowed"):
        derivatives.value_and_grad(lambda x: x, "backward")
    with pytest.raises(ValueError, match="allowed"):
        tune.gradient_mode("backward")
    assert tune.gradient_mode("auto", "cpu", 15) == "reverse"
    assert tune.gradient_mode("auto", "gpu", 15) == "forward"
    assert tune.gradient_mode("auto", "gpu", tune.FORWARD_MODE_MAX_ENTRIES + 1) == "reverse"
    assert tune.gradient_mode("reverse", "gpu", 15) == "reverse"
    assert tune.gradient_mode("forward", "cpu", 99) == "forward"


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) for n in ("simulated_cvar_max", "mix")]
)  # ~7 s of CPU each: the CPU takes reverse mode (checked against differences above)
def test_forward_mode_gradient_equals_reverse_mode(name):
    """The tuning objective's gradient in forward mode (Problem.gradient = 'forward': nothing
    checkpointed) equals reverse mode's (remat on) in float64."""
    with jax.enable_x64(True):
        rev = _small_problem(LOSSES[name], dtype="float64")
        fwd = dataclasses.replace(rev, gradient="forward")
        assert rev.param.size == 18 and rev.gradient_mode == "reverse"  # auto on the CPU
        assert rev.train_exp.remat is True and fwd.train_exp.remat is False
        theta = rev.theta0()
        v1, g1 = tune.value_and_grad(rev)(theta)
        v2, g2 = tune.value_and_grad(fwd)(theta)
        if name == "mix":  # no recompilation for new θ or δ, in either mode
            theta2 = {k: v + 0.1 for k, v in theta.items()}
            before = len(COMPILES)
            for prob in (rev, fwd):
                tune.value_and_grad(prob)(theta2)
                tune.value_and_grad(prob, 0.03)(theta)
                tune.value_and_grad(prob, 0.01)(theta2)
            assert len(COMPILES) == before, COMPILES[before:]
        if name == "mix":  # tune's loop takes the forward-mode gradient
            res = tune.tune(fwd, tune.OptimizerSpec(), steps=2, select_every=None)
            first = res.history[0]
            norm = math.sqrt(sum(float(jnp.sum(g * g)) for g in g2.values()))
            np.testing.assert_allclose(first["loss"], float(v2), rtol=1e-12)
            np.testing.assert_allclose(first["grad_norm"], norm, rtol=1e-12)
            assert res.history[1]["accepted"] and res.history[1]["loss"] != first["loss"]
    np.testing.assert_allclose(float(v2), float(v1), rtol=1e-12)
    for k in g1:
        assert np.all(np.abs(np.asarray(g1[k])) > 0), k
        np.testing.assert_allclose(
            np.asarray(g2[k]), np.asarray(g1[k]), rtol=FORWARD_RTOL_F64, err_msg=k
        )


@pytest.mark.slow  # compiles observe and the gradient three ways (~20 s of CPU)
def test_grouped_observation_and_gradient_equal_one_vmap(monkeypatch):
    """observe in groups (lax.map over vmapped groups, last group padded) gives one vmap's
    per-sample results to float32 rounding (XLA vectorises a vmap of 2 and of 5 differently:
    an ulp here and there); so do the objective and its gradient in groups (what the CPU uses
    for large batches)."""
    assert tune.gradient_group("cpu") == tune.GRADIENT_GROUP_CPU
    assert tune.gradient_group("gpu") is None
    assert [tune.forward_group(n, "cpu") for n in (8, 9, 32, 63, 64, 512)] == [
        None, 8, 8, 8, None, None
    ]  # fmt: skip
    assert tune.forward_group(32, "gpu") is None
    prob = _small_problem(tune.Loss("simulated"), n=5)
    gains = prob.param.to_gains(prob.theta0(), prob.gains)
    one = tune.observe(prob.train_exp, gains, prob.batch)
    grouped = tune.observe(prob.train_exp, gains, prob.batch, False, 2)
    for a, b in zip(
        jax.tree_util.tree_leaves(grouped), jax.tree_util.tree_leaves(one), strict=True
    ):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=GROUPED_RTOL_F32, atol=1e-7)
    vg = jax.value_and_grad(lambda th: tune.objective(prob, th)[0])
    monkeypatch.setattr(tune, "gradient_group", lambda backend=None: None)
    v1, g1 = vg(prob.theta0())
    monkeypatch.setattr(tune, "gradient_group", lambda backend=None: 2)
    v2, g2 = vg(prob.theta0())
    np.testing.assert_allclose(float(v2), float(v1), rtol=GROUPED_RTOL_F32)
    for k in g1:
        np.testing.assert_allclose(
            np.asarray(g2[k]), np.asarray(g1[k]), rtol=GROUPED_RTOL_F32, atol=1e-9
        )


# --- the optimiser ---------------------------------------------------------------------------


def test_nan_guard_backs_off_and_never_keeps_non_finite_gains():
    """L = −θ (so θ grows), NaN beyond θ = 1: every accepted θ is finite and ≤ 1, the update
    is undone and retried smaller, and a persistent NaN stops the loop with status nan_guard."""

    def vg(theta, step):
        x = theta["x"]
        bad = jnp.any(x > 1.0)
        loss = jnp.where(bad, jnp.nan, -jnp.sum(x))
        return loss, {}, {"x": jnp.where(bad, jnp.nan, -jnp.ones_like(x))}

    seen = []
    spec = tune.OptimizerSpec(name="sgd", learning_rate=0.3, clip_norm=None, patience=None)
    res = tune.optimize(
        vg, {"x": jnp.zeros(1)}, spec, steps=30, record=lambda th, step: {"x": float(th["x"][0])}
    )
    rejected = [h for h in res.history if not h["accepted"]]
    accepted = [h for h in res.history if h["accepted"]]
    assert rejected and all(h["loss"] is None for h in rejected)
    assert all(math.isfinite(h["x"]) and h["x"] <= 1.0 for h in accepted)
    scales = [h["update_scale"] for h in res.history]
    assert min(scales) < 1.0 and scales == sorted(scales, reverse=True)
    assert np.all(np.isfinite(res.theta["x"])) and float(res.theta["x"][0]) <= 1.0
    assert res.status in ("completed", "nan_guard")
    seen.append(res.status)

    always_bad = lambda th, step: (
        (jnp.nan, {}, {"x": jnp.full_like(th["x"], jnp.nan)})
        if step > 0
        else (jnp.asarray(0.0), {}, {"x": -jnp.ones_like(th["x"])})
    )
    spec = dataclasses.replace(spec, max_backoffs=3)
    res = tune.optimize(always_bad, {"x": jnp.zeros(1)}, spec, steps=20)
    assert res.status == "nan_guard" and len(res.history) == 5
    np.testing.assert_array_equal(res.theta["x"], jnp.zeros(1))

    with pytest.raises(FloatingPointError):
        tune.optimize(lambda th, s: (jnp.nan, {}, th), {"x": jnp.zeros(1)}, spec, steps=3)


def test_surrogate_width_schedule():
    s = tune.Surrogate(delta_start=0.1, delta_end=0.001, anneal=0.5)
    d = [s.delta(i, 10) for i in range(10)]
    np.testing.assert_allclose(d[:6], [0.1 * 0.01 ** (i / 5) for i in range(5)] + [0.001])
    assert d[5:] == [0.001] * 5
    assert s.active("sign") and not s.active("boundary")
    with pytest.raises(ValueError, match="zero derivative"):
        tune.Surrogate(kind="none").validate("sign")


# --- end to end: the command on a tiny problem -----------------------------------------------


def _write(path, raw):
    import tomli_w

    path.write_bytes(tomli_w.dumps(raw).encode())
    return path


def _tiny_tuning(tmp_path, **tune_overrides):
    """A tuning config over the conftest circle (3 periods of 2 s), its experiment beside it."""
    exp = _write(tmp_path / "exp.toml", small_config().resolved)
    raw = {
        "tune": {
            "experiment": "exp.toml",
            "loss": "simulated",
            "steps": 6,
            "gains": {"free": ["K", "K_L", "Lambda"], "box": {"K": [5.0, 5000.0]}},
            "simulated": {"joint_weights": [0.3, 1.0, 1.0]},
            "batch": {"train": 2, "heldout": 2, "montecarlo": MC},
            "surrogate": {"delta_start": 0.05, "delta_end": 0.01, "anneal": 0.3},
            "optimizer": {"learning_rate": 0.1, "patience": 0},
            "baseline": {"budget": "evaluations"},
        }
    }
    for k, v in tune_overrides.items():
        if isinstance(v, dict):
            raw["tune"].setdefault(k, {}).update(v)
        else:
            raw["tune"][k] = v
    return _write(tmp_path / "tuning.toml", raw), exp


def test_tune_command_lowers_the_loss_and_writes_a_loadable_config(tmp_path, capsys):
    cfg_path, _ = _tiny_tuning(tmp_path)
    out = tmp_path / "out"
    assert main(["tune", "--config", str(cfg_path), "--out", str(out), "--quiet"]) == 0
    history = json.loads((out / "history.json").read_text())
    assert isinstance(history, list) and len(history) == 6
    assert all("loss" in h for h in history)
    losses = [h["loss"] for h in history]
    assert losses[-1] < losses[0]
    summary = json.loads((out / "summary.json").read_text())
    held = summary["evaluations"]["heldout"]
    assert held["after"]["loss"] < held["before"]["loss"]
    assert summary["baseline"]["evaluations"] == 6
    for f in ("loss.png", "gains.png", "per_period.png", "random_search.png", "tuned.toml"):
        assert (out / f).stat().st_size > 0, f
    tuned = config.load(out / "tuned.toml")
    np.testing.assert_allclose(tuned.gains.K, summary["tuned_gains"]["K"], rtol=1e-12)
    original = small_config().resolved
    assert tuned.resolved["experiment"] == {**original["experiment"], "name": "tuning_tuned"}
    assert {
        k: v for k, v in tuned.resolved.items() if k not in ("gains", "experiment", "bound")
    } == {k: v for k, v in original.items() if k not in ("gains", "experiment")}
    # tune's bound is `smrlc bound --config tuned.toml`'s: same number, same sources and units
    printed = capsys.readouterr().out
    assert cli_tune.format_summary(summary, out) in printed  # the printed lines: summary.json's
    assert main(["show", str(out / "summary.json")]) == 0  # and show renders them the same way
    assert cli_tune.format_summary(summary) in capsys.readouterr().out
    after = summary["bound_after"]
    assert after["ultimate_bound"] is not None  # the illustrative constants give one here
    capsys.readouterr()
    assert main(["bound", "--json", "--config", str(out / "tuned.toml")]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ultimate_bound"] == pytest.approx(after["ultimate_bound"], rel=1e-12)
    assert rep["unit"] == after["unit"] == "joint units (rad and m mixed)"
    for k in ("L0", "L1", "L2", "lambda_max_M"):
        assert rep["inputs"][k]["source"] == after["inputs"][k]["source"] == "illustrative"
        assert rep["inputs"][k]["value"] == after["inputs"][k]["value"]
        assert rep["inputs"][k]["unit"] == after["inputs"][k]["unit"]
    assert rep["fitted"] == [] and rep["fit"] is None
    assert f"after {after['ultimate_bound']:.4g} joint units (rad and m mixed)" in printed
    assert "L0, L1, L2, λ_max(M) illustrative" in printed
    sim_out = tmp_path / "sim.json"
    assert main(["simulate", "--config", str(out / "tuned.toml"), "--out", str(sim_out)]) == 0
    # never over existing results without --force
    assert main(["tune", "--config", str(cfg_path), "--out", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err


BAD_CONFIGS = [
    ({"gains": {"free": ["K", "Kp"]}}, "[tune.gains]: unknown gain name(s) ['Kp']"),
    ({"gains": {"box": {"K": [500.0, 50.0]}}}, "must be below the upper end"),
    ({"steps": 0}, "[tune].steps = 0: zero budget"),
    ({"simulated": {"colour": 1}}, "unknown key(s) [tune.simulated].colour"),
    ({"optimizer": {"name": "adamm"}}, "optimizer 'adamm' is not an optax function"),
    ({"loss": "lyapunov"}, "[tune].loss = 'lyapunov'; allowed"),
    ({"gains": {"free": ["K", "delta"]}}, "free delta only with reaching = 'boundary'"),
    ({"simulated": {"last_periods": 9}}, "last_periods = 9 must be a whole number in 1..3"),
    ({"experiment": "missing.toml"}, "[tune].experiment = 'missing.toml': no file"),
]


@pytest.mark.parametrize("override,message", BAD_CONFIGS)
def test_bad_tuning_config_exits_2(tmp_path, capsys, override, message):
    cfg_path, _ = _tiny_tuning(tmp_path, **override)
    rc = main(["tune", "--config", str(cfg_path), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err, err
    assert not (tmp_path / "o" / "history.json").exists()


def test_zero_steps_on_the_command_line_exits_2(tmp_path, capsys):
    cfg_path, _ = _tiny_tuning(tmp_path)
    rc = main(["tune", "--config", str(cfg_path), "--steps", "0", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "zero budget" in capsys.readouterr().err


def test_bound_loss_defaults_are_the_illustrative_constants(tmp_path):
    """Without [tune.bound] values the loss uses bound_inputs.ILLUSTRATIVE and the reports
    label them so; values written there are "given"."""
    from smrlc_jax import bound_inputs, cli_tune

    d = tune.BoundLoss()
    assert {k: getattr(d, k) for k in bound_inputs.CONSTANTS} == bound_inputs.ILLUSTRATIVE
    setup = cli_tune.read_setup(_tiny_tuning(tmp_path, bound={"L0": 3.0})[0])
    src = {k: c.source for k, c in setup.bound_constants.items()}
    assert src == {"L0": "given", "L1": "illustrative", "L2": "illustrative",
                   "lambda_max_M": "illustrative"}  # fmt: skip
    assert setup.loss.bound.L0 == setup.bound_constants["L0"].value == 3.0


def test_shipped_tuning_configs_validate():
    from smrlc_jax import cli_tune

    root = config.DATA_DIR.resolve().parent / "tuning" / "configs"
    names = sorted(p.name for p in root.glob("*.toml"))
    assert {"rtz_circle_sim.toml", "rtz_circle_bound.toml", "rtz_circle_robust.toml"} <= set(names)
    for p in root.glob("*.toml"):
        setup = cli_tune.read_setup(p)
        assert setup.steps >= 1


@pytest.mark.slow
def test_batches_are_the_samples_of_montecarlo_run_batch():
    """make_batch + observe give montecarlo.run_batch's samples (held-out = later indices)."""
    from smrlc_jax import montecarlo

    cfg = small_config()
    exp = cfg.experiment
    mc = {**MC, "stribeck": {"ratio": 0.5, "speed": 0.02}}
    spec = spec_from_dict(mc, plant=exp.plant, horizon=exp.periods * exp.T)
    bexp, batch = tune.make_batch(
        exp, cfg.plant_params, cfg.nominal_params, spec, n_samples=3, seed=5, start=2
    )
    obs = tune.observe(bexp, cfg.gains, batch)
    ref = montecarlo.run_batch(
        exp, cfg.gains, cfg.plant_params, cfg.nominal_params, spec, n_samples=5, seed=5
    )
    np.testing.assert_allclose(obs.metrics.rms_error, ref.metrics.rms_error[2:], rtol=1e-5)


def test_a_diverged_sample_scores_infinity_not_zero():
    """A diverged run's NaN metrics must not read as a perfect score: the batch loss is +inf
    (mean and CVaR alike), so evaluations say so and the NaN guard backs off."""
    import jax.numpy as jnp

    from smrlc_jax.sim import Metrics

    P, n = 2, 3
    ok = np.full((P, n), 1e-3)
    bad = np.full((P, n), np.nan)
    m = Metrics(
        max_abs_error=jnp.asarray([ok, bad]),
        rms_error=jnp.asarray([ok, bad]),
        rms_s=jnp.asarray([ok, bad]),
        max_abs_torque=jnp.asarray([ok, bad]),
        ee_max_error=jnp.asarray([ok[:, 0], bad[:, 0]]),
    )
    obs = tune.Observation(m, jnp.asarray([False, True]), None, None)
    for reduce in ("mean", "cvar"):
        value, aux = tune.simulated_loss(tune.SimLoss(reduce=reduce), obs)
        assert np.isinf(float(value)) and float(value) > 0, reduce
        assert int(aux["diverged"]) == 1
    healthy = tune.Observation(
        jax.tree_util.tree_map(lambda x: x[:1], m), jnp.asarray([False]), None, None
    )
    value, _ = tune.simulated_loss(tune.SimLoss(), healthy)
    assert np.isfinite(float(value)) and float(value) > 0

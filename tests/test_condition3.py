"""Tests of smrlc_jax.condition3: Condition 3 and λ_max(M) fitted from a plant
(docs/theory.md §5.6)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax import condition3 as c3
from smrlc_jax import trajectory as traj
from smrlc_jax.config import ConfigError
from smrlc_jax.disturbance import Amplitudes, Disturbance, sample_one, spec_from_dict
from smrlc_jax.gains import make_gains
from smrlc_jax.joints import matvec
from smrlc_jax.plants.base import Plant

pytest.importorskip("scipy")

FAST = c3.Sampling(n_times=120, per_time=8)
RTOL_LP = 1e-6  # HiGHS in float64 on exactly linear data
ATOL_F64 = 1e-9  # identities evaluated in float64 (forces of order 10-100)


def _gains(n, **kw):
    values = dict(Lambda=30.0, Gamma=30.0, K=100.0, Q=1.0, K_L=1.0, delta=0.01)
    values.update(kw)
    return make_gains(n, **values)


# --- a 1-DOF mass with viscous friction: d is known in closed form ---------------------------
#
# M = m, C = 0, G = 0, f = b q̇. Then d_state = m(q̈_r − q̈_d) + b ė = (b − mΛ)ė − mΓe exactly,
# so the smallest envelope is L0 = 0, L1 = |b − mΛ|, L2 = mΓ (the samples where ė and e push
# the same way touch it).


def _mass_plant(m=2.0, b=5.0):
    from typing import NamedTuple

    class P(NamedTuple):
        m: jnp.ndarray
        b: jnp.ndarray

    plant = Plant(
        name="mass1",
        joint_names=("x",),
        joint_units=("m",),
        mass_matrix=lambda p, q: jnp.reshape(p.m + 0.0 * q[0], (1, 1)),
        coriolis=lambda p, q, qd: jnp.zeros((1, 1)) + 0.0 * q[0],
        gravity=lambda p, q: jnp.zeros(1) + 0.0 * q[0],
        friction=lambda p, qd: p.b * qd,
        default_params=lambda: P(jnp.asarray(m), jnp.asarray(b)),
    )
    return plant, P(np.float64(m), np.float64(b))


def _sine_reference(n=1, S=400, T=2.0):
    t = np.arange(S) * T / S
    w = 2 * np.pi / T
    q = np.tile(0.1 * np.sin(w * t)[:, None], (1, n))
    qd = np.tile(0.1 * w * np.cos(w * t)[:, None], (1, n))
    qdd = np.tile(-0.1 * w**2 * np.sin(w * t)[:, None], (1, n))
    return traj.Reference(q=q, qd=qd, qdd=qdd, t=t)


def test_mass_with_viscous_friction_recovers_the_closed_form():
    m, b, lam, gam = 2.0, 5.0, 30.0, 20.0
    plant, params = _mass_plant(m, b)
    gains = _gains(1, Lambda=lam, Gamma=gam)
    fit = c3.fit(plant, params, _sine_reference(), gains, c3.Box(1e-2, 1e-1, 1e-2), sampling=FAST)
    np.testing.assert_allclose(fit.L1, abs(b - m * lam), rtol=RTOL_LP)
    np.testing.assert_allclose(fit.L2, m * gam, rtol=RTOL_LP)
    assert fit.L0 <= 1e-9 * fit.max_d_state
    assert fit.lambda_max_M == pytest.approx(m)
    assert fit.disturbance.total == 0.0 and fit.layer_offset == 0.0


def test_d_depends_on_lambda_and_gamma_not_on_K_or_Q():
    plant, params = _mass_plant(2.0, 0.0)
    ref, box = _sine_reference(), c3.Box(1e-2, 1e-1, 1e-2)
    base = c3.fit(plant, params, ref, _gains(1, Lambda=30.0), box, sampling=FAST)
    soft = c3.fit(plant, params, ref, _gains(1, Lambda=10.0), box, sampling=FAST)
    stiff = c3.fit(plant, params, ref, _gains(1, Lambda=30.0, K=5000.0, Q=50.0), box, sampling=FAST)
    assert soft.L1 == pytest.approx(base.L1 / 3, rel=1e-6)  # L1 = mΛ here
    assert (stiff.L0, stiff.L1, stiff.L2) == (base.L0, base.L1, base.L2)


# --- the R-θ-Z robot ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rtz(small):
    exp = small.experiment
    return exp.plant, small.plant_params, traj.reference(exp.path, exp.plant, exp.dt), small


def _f64(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)


def test_residual_is_zero_on_the_path(rtz):
    plant, params, ref, cfg = rtz
    with jax.enable_x64(True):
        params = _f64(params)
        z = jnp.zeros(plant.n_dof, jnp.float64)
        for k in (0, 137, 600):
            qk, qdk, qddk = (jnp.asarray(x[k]) for x in (ref.q, ref.qd, ref.qdd))
            d = c3.residual(plant, params, _f64(cfg.gains), qk, qdk, qddk, z, z, z)
            np.testing.assert_allclose(np.asarray(d), 0.0, atol=ATOL_F64)


def test_residual_is_what_the_sliding_dynamics_leave_over(rtz):
    """Eq. 21 with the learning term written as u: M(q)ṡ + C(q,q̇)s = u − w_d(t) − d_state − d_ext,
    with q̈ from the plant's own forward dynamics, at random states, torques and d_ext."""
    plant, params, ref, cfg = rtz
    g = cfg.gains
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        params, g = _f64(params), _f64(g)
        for k in rng.integers(0, ref.q.shape[0], 6):
            e, ed, xi = (jnp.asarray(rng.uniform(-h, h, 3)) for h in (5e-3, 5e-2, 5e-3))
            u, d_ext = jnp.asarray(rng.normal(0, 20, 3)), jnp.asarray(rng.normal(0, 5, 3))
            qk, qdk, qddk = (jnp.asarray(x[k]) for x in (ref.q, ref.qd, ref.qdd))
            q, qd = qk + e, qdk + ed
            qdd = plant.acceleration(params, q, qd, u - d_ext)  # as sim.py applies d_ext
            qr_d = qdk - g.Lambda * e - g.Gamma * xi
            qr_dd = qddk - g.Lambda * ed - g.Gamma * e
            s, sdot = qd - qr_d, qdd - qr_dd
            lhs = matvec(plant.mass_matrix(params, q), sdot)
            lhs = lhs + matvec(plant.coriolis(params, q, qd), s)
            w_d = c3.path_torque(plant, params, qk, qdk, qddk)
            d = c3.residual(plant, params, g, qk, qdk, qddk, e, ed, xi)
            np.testing.assert_allclose(np.asarray(lhs), np.asarray(u - w_d - d - d_ext), atol=1e-8)


def test_fit_from_config_holds_on_its_samples_and_mostly_on_fresh_ones(rtz):
    plant, params, ref, cfg = rtz
    fit = c3.fit_config(cfg, sampling=FAST)
    assert fit.method == "lp" and fit.n_samples == 120 * 8
    assert min(fit.L0, fit.L1, fit.L2) >= 0 and fit.L0 > 0
    smp = c3.sample_states(plant, params, ref, cfg.gains, c3.Box(), FAST)
    d = np.linalg.norm(smp.d_state, axis=1)
    env = (
        fit.L0 + fit.L1 * np.linalg.norm(smp.edot, axis=1) + fit.L2 * np.linalg.norm(smp.e, axis=1)
    )
    assert np.all(d <= env * (1 + 1e-9))
    chk = c3.envelope_check(plant, params, ref, cfg.gains, fit, sampling=c3.Sampling(200, 8, 7))
    # few samples (960): fresh states may exceed it by tens of % (16 000 by default: ~1 %)
    assert chk.fraction_exceeded < 0.02 and chk.worst_ratio < 1.5
    # the paper's gains give no bound with this honest d: L1 > λ_min(K)/2 (docs/theory.md §5.3)
    assert fit.L1 > float(np.min(cfg.gains.K)) / 2


def test_fit_with_held_L1_L2_puts_everything_into_L0(rtz):
    plant, params, ref, cfg = rtz
    held = c3.fit_config(cfg, sampling=FAST, fixed={"L1": 0.1, "L2": 0.1})
    assert (held.L1, held.L2) == (0.1, 0.1)
    smp = c3.sample_states(plant, params, ref, cfg.gains, c3.Box(), FAST)
    need = np.linalg.norm(smp.d_state, axis=1) - 0.1 * np.linalg.norm(smp.edot, axis=1)
    need = need - 0.1 * np.linalg.norm(smp.e, axis=1)
    assert held.L0 == pytest.approx(need.max(), rel=1e-9)
    with pytest.raises(ConfigError, match="L3"):
        c3.fit_config(cfg, sampling=FAST, fixed={"L3": 1.0})
    with pytest.raises(ConfigError, match="L1"):
        c3.fit_config(cfg, sampling=FAST, fixed={"L1": -1.0})


def test_disturbance_adds_its_worst_case_to_L0(rtz):
    plant, params, ref, cfg = rtz
    dist = Disturbance(step_times=np.array([0.5]), step_torques=np.array([[3.0, 4.0, 0.0]]))
    clean = c3.fit_config(cfg, sampling=FAST)
    hit = c3.fit(plant, params, ref, cfg.gains, None, dist, sampling=FAST)
    assert hit.disturbance.total == pytest.approx(5.0)
    # the envelope of ‖d_state‖ + 5 holds, and costs at least as much as the clean one
    assert hit.L0 + hit.L1 + hit.L2 >= clean.L0 + clean.L1 + clean.L2 - 1e-9
    assert hit.L0 >= 5.0 - 1e-9 or hit.L1 > clean.L1 or hit.L2 > clean.L2


def test_lambda_max_M_over_trajectory_tube_and_workspace(rtz):
    plant, params, ref, cfg = rtz
    p = params
    m34 = float(p.M3 + p.M4)
    J = float(p.I1 + p.I2) + m34 * ref.q[:, 1] ** 2
    expect = max(J.max(), m34, float(p.M4 + p.m_z_extra))
    assert c3.lambda_max_M_trajectory(plant, p, ref) == pytest.approx(expect, rel=1e-12)
    heavy = p._replace(M3=0.5, M4=0.5, I1=1.0, I2=1.0)  # now J(R) = 2 + R² is the largest
    Jh = 2.0 + 1.0 * ref.q[:, 1] ** 2
    assert c3.lambda_max_M_trajectory(plant, heavy, ref) == pytest.approx(Jh.max(), rel=1e-12)
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([np.pi, 1.0, 0.5])
    fit = c3.fit_config(cfg, sampling=FAST, lambda_over="workspace", workspace=(lo, hi))
    assert fit.lambda_max_M == pytest.approx(float(p.I1 + p.I2) + m34 * 1.0**2)  # a corner
    tube = c3.fit_config(cfg, sampling=FAST, lambda_over="tube")
    assert tube.lambda_max_M >= c3.lambda_max_M_trajectory(plant, p, ref)
    with pytest.raises(ConfigError, match="workspace"):
        c3.fit_config(cfg, sampling=FAST, lambda_over="workspace")
    with pytest.raises(ConfigError, match="lo"):
        c3.workspace_points(hi, lo)


def test_layer_offset():
    g = _gains(3, Q=[1.0, 2.0, 3.0], delta=[0.1, 0.01, 0.001])
    assert c3.layer_offset(g, "boundary") == pytest.approx(0.1 + 0.02 + 0.003)
    assert c3.layer_offset(g, "sign") == 0.0


def test_box_validation():
    with pytest.raises(ConfigError, match="entries"):
        c3.Box(e=(1e-3, 1e-3)).arrays(3)
    with pytest.raises(ConfigError, match="≥ 0"):
        c3.Box(edot=-1.0).arrays(3)
    e, ed, xi = c3.Box().arrays(3)
    assert e.shape == ed.shape == xi.shape == (3,)


# --- the external disturbance -------------------------------------------------------------------


def test_disturbance_bound_by_hand():
    d = Disturbance(
        step_times=np.array([3.0, 1.0, 2.0]),
        step_torques=np.array([[0.0, 2.0], [1.0, 0.0], [-1.0, 0.0]]),
        torque_noise_std=np.array([3.0, 4.0]),
        periodic_cos=np.array([[1.0, 0.0]]),
        periodic_sin=np.array([[0.0, 1.0]]),
    )
    full = c3.disturbance_bound(d, 2, T=1.0, n_sigma=2.0)
    assert full.steps == pytest.approx(2.0)  # (1,0) → (0,0) → (0,2)
    assert full.noise == pytest.approx(10.0)  # 2·‖(3, 4)‖
    assert full.periodic == 0.0  # learnable, excluded by default
    assert full.total == pytest.approx(12.0)
    early = c3.disturbance_bound(d, 2, T=1.0, horizon=2.5, n_sigma=2.0)
    assert early.steps == pytest.approx(1.0)
    per = c3.disturbance_bound(d, 2, T=1.0, n_sigma=0.0, include_periodic=True)
    assert per.periodic == pytest.approx(1.0) and per.total == pytest.approx(3.0)
    same = Disturbance(step_times=np.array([1.0, 1.0]), step_torques=np.array([[3.0], [-3.0]]))
    assert c3.disturbance_bound(same, 1, T=1.0).steps == 0.0  # simultaneous steps cancel
    assert c3.disturbance_bound(None, 2, T=1.0).total == 0.0
    with pytest.raises(ConfigError, match="n_sigma"):
        c3.disturbance_bound(d, 2, T=1.0, n_sigma=-1.0)


def test_disturbance_bound_matches_brute_force_on_sampled_held_noise(small):
    plant = small.experiment.plant
    horizon = 6.0
    spec = spec_from_dict(
        {
            "torque_noise": {"std": [0.2, 1.0, 2.0], "hold": 0.5},
            "steps": {"count": 3, "torque": {"dist": "normal", "mean": 0.0, "std": 5.0}},
        },
        plant=plant,
        horizon=horizon,
    )
    t = np.linspace(0.0, horizon, 6001)
    for i in range(3):
        _, _, dist = sample_one(
            spec, jax.random.key(i), small.plant_params, small.nominal_params, Amplitudes()
        )
        st, sq = np.asarray(dist.step_times, np.float64), np.asarray(dist.step_torques, np.float64)
        on = (t[:, None] >= st[None, :]).astype(np.float64)
        brute = np.max(np.linalg.norm(on @ sq, axis=1))
        got = c3.disturbance_bound(dist, 3, T=2.0, horizon=horizon).total
        # the grid can only miss the end of the last interval; held levels start on the grid
        assert got >= brute - 1e-9
        assert got == pytest.approx(brute, rel=1e-6) or got - brute < 0.05 * got

"""Plain NumPy reference of the SMRLC closed loop on the paper's R-θ-Z robot.

This module implements ``docs/closed_loop.md`` step by step, independently of ``smrlc_jax``
(it imports nothing from the package). It has two uses:

- the numerical reference that ``smrlc_jax.simulate`` is tested against;
- the baseline "what a user translating MATLAB would write" in the benchmarks.

Clarity over speed: the learning tables are built from their definitions, the learning update
touches every coefficient, and the closed loop is one Python iteration per inner step.

Conventions (Liu & Lee 2000; ``docs/theory.md`` §1, §3, §4): q = (θ, R, Z); e = q_m − q_d;
s = ė + Λe + Γξ (Eq. 46); all gains are diagonals stored as 3-vectors; float64 throughout.

Places where ``docs/closed_loop.md`` leaves a choice, and the reading taken here:

- The reference tables q_d, q̇_d, q̈_d hold one period, sampled at t_k = k·Δt, k = 0..S−1;
  the period length is T = S·Δt, and step k of any period reads row k mod S.
- The window sum S of the learning update is accumulated as Σ s(j)Δt over the inner steps since
  the previous learning instant; because learning instants fall on every a-th global step, this is
  exactly Σ_{j=k−a+1..k} s(j)Δt (and only s(0)Δt at k = 0).
- At a learning instant the update and the synthesis come before u_cmd(k), so u_cmd(k) already
  uses the new ŵ_d(k̄).
- f̂ in the SMC is the plant's smooth friction model b̂ ⊙ q̇ + F̂_c ⊙ tanh(q̇/v̂_s) with the
  nominal parameters; d_ext (optional, default zero) is evaluated at the integrator's stage times.
- The Fourier shape functions of the ``direct`` law are 1, cos(2πjt/T), sin(2πjt/T), j = 1..n_f
  (M = 2 n_f + 1), unnormalised.
- Measurement noise and quantisation (optional in the spec) are not modelled: q_m(k) = q(k).
"""

from __future__ import annotations

import time

import numpy as np

SCALAR_KEYS = ("I1", "I2", "M3", "M4", "g", "m_z_extra", "v_s")
VECTOR_KEYS = ("b", "Fc")
PARAM_KEYS = SCALAR_KEYS + VECTOR_KEYS
GAIN_KEYS = ("Lambda", "Gamma", "K", "Q", "K_L", "delta")

DEFAULT_PARAMS = {
    "I1": 0.1,
    "I2": 0.3,
    "M3": 3.0,
    "M4": 4.0,
    "g": 9.81,
    "m_z_extra": 0.0,
    "b": np.array([1.0, 20.0, 60.0]),
    "Fc": np.array([1.5, 8.0, 15.0]),
    "v_s": 0.01,
}

PAPER_GAINS = {
    "Lambda": np.array([30.0, 30.0, 30.0]),
    "Gamma": np.array([30.0, 30.0, 30.0]),
    "K": np.array([100.0, 350.0, 380.0]),
    "Q": np.array([1.0, 1.0, 1.0]),
    "K_L": np.array([150.0, 850.0, 950.0]),
    "delta": np.array([0.01, 0.01, 0.01]),
}

CONTROLLERS = ("pd", "smc", "smrlc")
INTEGRATORS = ("semi_implicit_euler", "rk4")
REACHING_MODES = ("sign", "boundary")
SMC_SCALINGS = ("literal", "normalised")
LAWS = ("nodal", "messner", "direct")
SHAPES = ("hat", "fourier")


# ---------------------------------------------------------------------------------------------
# Kernel, shape functions and learning tables (Eqs. 7-8, 11-14, 40-45)
# ---------------------------------------------------------------------------------------------


def periodic_distance(t, tau, T):
    """d_T(t, τ) = |((τ − t + T/2) mod T) − T/2|, the distance on the circle of length T."""
    return np.abs(np.mod(np.asarray(tau) - np.asarray(t) + T / 2, T) - T / 2)


def kernel(t, tau, T, slope):
    """Piecewise linear kernel K(t, τ) = max(0, 1 − m·d_T(t, τ)) (Eqs. 40-42, −T fixed)."""
    return np.maximum(0.0, 1.0 - slope * periodic_distance(t, tau, T))


def hat(t, i, T, N):
    """Periodic hat function Φ_i(t) on nodes τ_i = iT/N: 1 at τ_i, 0 beyond its neighbours."""
    return np.maximum(0.0, 1.0 - periodic_distance(t, i * T / N, T) / (T / N))


def fourier(t, j, T):
    """Fourier shape function j: 1 (j = 0), cos(2π((j+1)//2)t/T) (j odd), sin(...) (j even)."""
    if j == 0:
        return np.ones_like(np.asarray(t, dtype=np.float64))
    w = 2.0 * np.pi * ((j + 1) // 2) / T
    return np.cos(w * t) if j % 2 == 1 else np.sin(w * t)


def learning_tables(law, T, dt, a, N, kernel_slope, shape="hat", n_fourier=10):
    """Update and synthesis tables (U, W) of a learning law, from their definitions.

    At learning instant k̄ (time t̄ = k̄·a·Δt) the coefficients Ĉ (M, n) are updated as
    Ĉ_i ← Ĉ_i − K_L ⊙ U[k̄, i]·S and the feedforward is ŵ_d(k̄) = Σ_i W[k̄, i] Ĉ_i.

    - ``nodal``: M = N, U[k̄, i] = K(t̄, τ_i), W[k̄, i] = Σ_l K(t̄, τ_l) Φ_i(τ_l) aΔt over the
      learning grid τ_l = l·aΔt (Eqs. 43-45 read as nodal values).
    - ``messner`` (Eqs. 11-12): M = n_τ, U[k̄, l] = K(t̄, τ_l), W[k̄, l] = K(t̄, τ_l) aΔt.
    - ``direct`` (Eqs. 7-8): U[k̄, i] = W[k̄, i] = Φ_i(t̄), with hats on N nodes (M = N) or
      Fourier functions (M = 2·n_fourier + 1).

    Returns U, W: float64 arrays of shape (n_τ, M), n_τ = T/(aΔt).
    """
    if law not in LAWS:
        raise ValueError(f"law {law!r} is not one of {LAWS}")
    if shape not in SHAPES:
        raise ValueError(f"shape {shape!r} is not one of {SHAPES}")
    if shape != "hat" and law != "direct":
        raise ValueError(f"shape={shape!r} applies only to law='direct'; {law!r} uses hats")
    S = _steps_per_period(T, dt)
    if S % a:
        raise ValueError(f"steps per period S = {S} is not a multiple of a = {a}")
    n_tau = S // a
    t_bar = np.arange(n_tau) * a * dt  # learning instants, which are also the grid τ_l

    # Kernel on (learning instant, grid point) and hats on (grid point, node): (n_τ, n_τ), (n_τ, N).
    K_grid = kernel(t_bar[:, None], t_bar[None, :], T, kernel_slope)
    if law == "messner":
        return K_grid, K_grid * (a * dt)
    if law == "nodal":
        nodes = np.arange(N) * T / N
        U = kernel(t_bar[:, None], nodes[None, :], T, kernel_slope)
        phi_grid = hat(t_bar[:, None], np.arange(N)[None, :], T, N)
        W = (K_grid * (a * dt)) @ phi_grid  # W[k̄, i] = Σ_l K(t̄, τ_l) Φ_i(τ_l) aΔt
        return U, W

    if shape == "hat":
        U = hat(t_bar[:, None], np.arange(N)[None, :], T, N)
    else:
        U = np.stack([fourier(t_bar, j, T) for j in range(2 * n_fourier + 1)], axis=1)
    return U, U.copy()


# ---------------------------------------------------------------------------------------------
# The R-θ-Z robot (Eqs. 1, 16, 37-39; docs/theory.md §1). Arrays (..., 3): one state or a batch.
# ---------------------------------------------------------------------------------------------


def mass_diag(q, p):
    """Diagonal of M(q) = diag(I1 + I2 + (M3+M4)R², M3+M4, M4 + m_z_extra), shape (..., 3)."""
    m34 = p["M3"] + p["M4"]
    out = np.empty(q.shape)
    out[..., 0] = p["I1"] + p["I2"] + m34 * q[..., 1] ** 2
    out[..., 1] = m34
    out[..., 2] = p["M4"] + p["m_z_extra"]
    return out


def coriolis_times_qdot(q, qd, p):
    """C(q, q̇) q̇ = [2(M3+M4) R Ṙ θ̇, −(M3+M4) R θ̇², 0] (Christoffel form), shape (..., 3)."""
    m34 = p["M3"] + p["M4"]
    R, th_d, R_d = q[..., 1], qd[..., 0], qd[..., 1]
    out = np.zeros(q.shape)
    out[..., 0] = 2.0 * m34 * R * R_d * th_d
    out[..., 1] = -m34 * R * th_d**2
    return out


def gravity(q, p):
    """G = [0, 0, M4 g], shape (..., 3) (constant in q)."""
    out = np.zeros(q.shape)
    out[..., 2] = p["M4"] * p["g"]
    return out


def friction(qd, p):
    """f(q̇) = b ⊙ q̇ + F_c ⊙ tanh(q̇ / v_s), shape (..., 3)."""
    return p["b"] * qd + p["Fc"] * np.tanh(qd / p["v_s"][..., None])


def forward_dynamics(q, qd, u, p, d):
    """q̈ = M(q)⁻¹ (u − C q̇ − G − f(q̇) − d) (Eq. 1); M is diagonal for this robot."""
    rhs = u - coriolis_times_qdot(q, qd, p) - gravity(q, p) - friction(qd, p) - d
    return rhs / mass_diag(q, p)


def forward_kinematics(q):
    """End-effector position (R cos θ, R sin θ, Z) in m, shape (..., 3)."""
    th, R, Z = q[..., 0], q[..., 1], q[..., 2]
    return np.stack([R * np.cos(th), R * np.sin(th), Z], axis=-1)


def _integrate_interval(q, qd, u, p, t, dt, substeps, integrator, d_ext):
    """Integrate one control interval [t, t + Δt) under the held torque u (zero-order hold)."""
    h = dt / substeps
    d_at = (lambda tt: 0.0) if d_ext is None else d_ext
    for j in range(substeps):
        tj = t + j * h
        if integrator == "semi_implicit_euler":
            qd = qd + h * forward_dynamics(q, qd, u, p, d_at(tj))
            q = q + h * qd
        else:
            a1 = forward_dynamics(q, qd, u, p, d_at(tj))
            q2, qd2 = q + 0.5 * h * qd, qd + 0.5 * h * a1
            a2 = forward_dynamics(q2, qd2, u, p, d_at(tj + 0.5 * h))
            q3, qd3 = q + 0.5 * h * qd2, qd + 0.5 * h * a2
            a3 = forward_dynamics(q3, qd3, u, p, d_at(tj + 0.5 * h))
            q4, qd4 = q + h * qd3, qd + h * a3
            a4 = forward_dynamics(q4, qd4, u, p, d_at(tj + h))
            q = q + (h / 6.0) * (qd + 2.0 * qd2 + 2.0 * qd3 + qd4)
            qd = qd + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return q, qd


# ---------------------------------------------------------------------------------------------
# Controllers (docs/closed_loop.md, "Reaching term" and "Controllers")
# ---------------------------------------------------------------------------------------------


def reaching_term(s, Q, delta, mode):
    """r(s) = Q ⊙ sign(s) (``sign``) or Q ⊙ s/(|s| + δ) (``boundary``, Eq. 36)."""
    if mode == "sign":
        return Q * np.sign(s)
    return Q * s / (np.abs(s) + delta)


def smc_torque(e, edot, s, q_m, qd_m, qdd_des, nominal, gains, reaching, smc_scaling):
    """Model-based SMC (Eq. 5, 37-39), literal (K, Q times M̂) or normalised."""
    Mh = mass_diag(q_m, nominal)
    model = (
        coriolis_times_qdot(q_m, qd_m, nominal) + gravity(q_m, nominal) + friction(qd_m, nominal)
    )
    r = reaching_term(s, gains["Q"], gains["delta"], reaching)
    inner = -gains["Lambda"] * edot - gains["Gamma"] * e + qdd_des
    if smc_scaling == "literal":
        return Mh * (-r - gains["K"] * s + inner) + model
    return -r - gains["K"] * s + Mh * inner + model


# ---------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------


def _steps_per_period(T, dt):
    S = int(round(T / dt))
    if abs(S * dt - T) > 1e-9 * T:
        raise ValueError(f"T/dt = {T / dt} is not an integer; choose dt dividing T = {T}")
    return S


def _check_options(controller, integrator, reaching, smc_scaling):
    for name, value, allowed in (
        ("controller", controller, CONTROLLERS),
        ("integrator", integrator, INTEGRATORS),
        ("reaching", reaching, REACHING_MODES),
        ("smc_scaling", smc_scaling, SMC_SCALINGS),
    ):
        if value not in allowed:
            raise ValueError(f"{name}={value!r} is not one of {allowed}")


def _check_tables(q_d, qd_d, qdd_d, a, controller, law_tables):
    q_d, qd_d, qdd_d = (np.asarray(x, dtype=np.float64) for x in (q_d, qd_d, qdd_d))
    S = q_d.shape[0]
    for name, x in (("q_d", q_d), ("qd_d", qd_d), ("qdd_d", qdd_d)):
        if x.shape != (S, 3):
            raise ValueError(f"{name} has shape {x.shape}; give (S, 3) = ({S}, 3)")
    if S % a:
        raise ValueError(f"steps per period S = {S} is not a multiple of a = {a}")
    U = W = None
    if controller == "smrlc":
        if law_tables is None:
            raise ValueError("controller='smrlc' needs law_tables=(U, W) from learning_tables")
        U, W = (np.asarray(x, dtype=np.float64) for x in law_tables)
        if U.shape != W.shape or U.shape[0] != S // a:
            raise ValueError(
                f"U, W have shapes {U.shape}, {W.shape}; give (S/a, M) = ({S // a}, M)"
            )
    return q_d, qd_d, qdd_d, U, W


def _as_params(params, batch=None):
    """Float64 arrays: scalars () and vectors (3,), or (B,) and (B, 3) when batch = B."""
    missing = [k for k in PARAM_KEYS if k not in params]
    if missing:
        raise ValueError(f"missing plant parameter(s) {missing}; give all of {list(PARAM_KEYS)}")
    out = {}
    for k in PARAM_KEYS:
        v = np.asarray(params[k], dtype=np.float64)
        shape = () if k in SCALAR_KEYS else (3,)
        out[k] = v if batch is None else np.broadcast_to(v, (batch, *shape)).copy()
    return out


def _as_gains(gains, batch=None):
    missing = [k for k in GAIN_KEYS if k not in gains]
    if missing:
        raise ValueError(f"missing gain(s) {missing}; give all of {list(GAIN_KEYS)}")
    shape = (3,) if batch is None else (batch, 3)
    return {k: np.broadcast_to(np.asarray(gains[k], np.float64), shape).copy() for k in GAIN_KEYS}


def _period_metrics(e, s, u, q, q_d):
    """Per-period metrics from per-step traces e, s, u, q (..., P, S, 3) and q_d (S, 3)."""
    ee_err = np.linalg.norm(forward_kinematics(q) - forward_kinematics(q_d), axis=-1)
    return {
        "max_abs_error": np.max(np.abs(e), axis=-2),
        "rms_error": np.sqrt(np.mean(e**2, axis=-2)),
        "rms_s": np.sqrt(np.mean(s**2, axis=-2)),
        "max_abs_torque": np.max(np.abs(u), axis=-2),
        "ee_max_error_mm": 1e3 * np.max(ee_err, axis=-1),
    }


def simulate_loop(
    q_d,
    qd_d,
    qdd_d,
    params,
    nominal,
    gains,
    *,
    controller,
    law_tables,
    periods,
    dt,
    a,
    substeps,
    integrator="semi_implicit_euler",
    delay=True,
    reaching="sign",
    smc_scaling="literal",
    q0_offset=None,
    d_ext=None,
    return_traces=False,
):
    """One rollout of the discrete closed loop of docs/closed_loop.md, one Python step at a time.

    Args:
      q_d, qd_d, qdd_d: (S, 3) reference position, velocity, acceleration at t_k = k·Δt, one period.
      params: true plant, dict of ``PARAM_KEYS`` (scalars; ``b``, ``Fc`` of shape (3,)).
      nominal: the model M̂, Ĉ, Ĝ, f̂ used by the SMC (same keys); unused by PD and SMRLC.
      gains: dict of ``GAIN_KEYS``, each (3,).
      controller: "pd", "smc" or "smrlc".
      law_tables: (U, W) of shape (S/a, M) from ``learning_tables`` (SMRLC only).
      periods: P; dt: Δt (s); a: inner steps per learning step; substeps: integrator substeps.
      integrator: "semi_implicit_euler" or "rk4". delay: u_applied(k) = u_cmd(k−1) if True.
      reaching: "sign" or "boundary" (Eq. 36). smc_scaling: "literal" or "normalised".
      q0_offset: (3,) initial offset, q(0) = q_d(0) + offset. d_ext: callable t -> (3,) or None.
      return_traces: also return per-step e, s, u (u_applied), each (P, S, 3).

    Returns a dict of per-period metrics: max_abs_error, rms_error, rms_s, max_abs_torque (P, 3)
    and ee_max_error_mm (P,).
    """
    _check_options(controller, integrator, reaching, smc_scaling)
    q_d, qd_d, qdd_d, U, W = _check_tables(q_d, qd_d, qdd_d, a, controller, law_tables)
    p = _as_params(params)
    p_hat = _as_params(nominal)
    g = _as_gains(gains)
    S = q_d.shape[0]

    q = q_d[0].copy() if q0_offset is None else q_d[0] + np.asarray(q0_offset, np.float64)
    qd = qd_d[0].copy()
    e_prev = None
    xi = np.zeros(3)
    s_window = np.zeros(3)  # Σ s(j)Δt since the previous learning instant
    C = None if U is None else np.zeros((U.shape[1], 3))
    w_d = np.zeros(3)
    u_cmd_prev = np.zeros(3)

    e_tr, s_tr, u_tr = (np.zeros((periods, S, 3)) for _ in range(3))
    q_tr = np.zeros((periods, S, 3))
    for k in range(periods * S):
        pp, k_in = divmod(k, S)
        q_m = q
        e = q_m - q_d[k_in]
        if e_prev is None:
            e_prev = e
        edot = (e - e_prev) / dt
        xi = xi + e * dt
        s = edot + g["Lambda"] * e + g["Gamma"] * xi

        if controller == "pd":
            u_cmd = -g["K"] * (edot + g["Lambda"] * e)
        elif controller == "smc":
            qd_m = qd_d[k_in] + edot
            u_cmd = smc_torque(e, edot, s, q_m, qd_m, qdd_d[k_in], p_hat, g, reaching, smc_scaling)
        else:
            s_window = s_window + s * dt
            if k_in % a == 0:
                kb = k_in // a
                C = C - g["K_L"] * U[kb][:, None] * s_window
                w_d = W[kb] @ C
                s_window = np.zeros(3)
            u_cmd = w_d - reaching_term(s, g["Q"], g["delta"], reaching) - g["K"] * s

        u_applied = u_cmd_prev if delay else u_cmd
        e_tr[pp, k_in], s_tr[pp, k_in], u_tr[pp, k_in] = e, s, u_applied
        q_tr[pp, k_in] = q_m

        q, qd = _integrate_interval(q, qd, u_applied, p, k * dt, dt, substeps, integrator, d_ext)
        e_prev = e
        u_cmd_prev = u_cmd

    out = _period_metrics(e_tr, s_tr, u_tr, q_tr, q_d)
    if return_traces:
        out.update(e=e_tr, s=s_tr, u=u_tr)
    return out


def simulate_vectorised(
    q_d,
    qd_d,
    qdd_d,
    params,
    nominal,
    gains,
    *,
    controller,
    law_tables,
    periods,
    dt,
    a,
    substeps,
    integrator="semi_implicit_euler",
    delay=True,
    reaching="sign",
    smc_scaling="literal",
    q0_offset=None,
    d_ext=None,
    return_traces=False,
    batch=None,
):
    """The loop of ``simulate_loop`` over a batch of B rollouts: Python over time, NumPy over B.

    Any entry of ``params`` and ``nominal`` may be batched (scalars (B,), ``b``/``Fc`` (B, 3)),
    any gain may be (B, 3), ``q0_offset`` (B, 3) and ``d_ext(t)`` may return (B, 3); unbatched
    entries are shared. B is inferred from the leading axes, or given as ``batch``.
    The reference tables (S, 3) and the law tables are shared by the batch.

    Returns the metrics of ``simulate_loop`` with a leading batch axis: (B, P, 3) and (B, P);
    traces (B, P, S, 3).
    """
    _check_options(controller, integrator, reaching, smc_scaling)
    q_d, qd_d, qdd_d, U, W = _check_tables(q_d, qd_d, qdd_d, a, controller, law_tables)
    B = _infer_batch(params, nominal, gains, q0_offset) if batch is None else int(batch)
    p = _as_params(params, B)
    p_hat = _as_params(nominal, B)
    g = _as_gains(gains, B)
    S = q_d.shape[0]

    offset = np.zeros(3) if q0_offset is None else np.asarray(q0_offset, np.float64)
    q = np.broadcast_to(q_d[0] + offset, (B, 3)).copy()
    qd = np.broadcast_to(qd_d[0], (B, 3)).copy()
    e_prev = None
    xi = np.zeros((B, 3))
    s_window = np.zeros((B, 3))
    C = None if U is None else np.zeros((B, U.shape[1], 3))
    w_d = np.zeros((B, 3))
    u_cmd_prev = np.zeros((B, 3))

    e_tr, s_tr, u_tr = (np.zeros((B, periods, S, 3)) for _ in range(3))
    q_tr = np.zeros((B, periods, S, 3))
    for k in range(periods * S):
        pp, k_in = divmod(k, S)
        q_m = q
        e = q_m - q_d[k_in]
        if e_prev is None:
            e_prev = e
        edot = (e - e_prev) / dt
        xi = xi + e * dt
        s = edot + g["Lambda"] * e + g["Gamma"] * xi

        if controller == "pd":
            u_cmd = -g["K"] * (edot + g["Lambda"] * e)
        elif controller == "smc":
            qd_m = qd_d[k_in] + edot
            u_cmd = smc_torque(e, edot, s, q_m, qd_m, qdd_d[k_in], p_hat, g, reaching, smc_scaling)
        else:
            s_window = s_window + s * dt
            if k_in % a == 0:
                kb = k_in // a
                C = C - g["K_L"][:, None, :] * U[kb][None, :, None] * s_window[:, None, :]
                w_d = W[kb] @ C
                s_window = np.zeros((B, 3))
            u_cmd = w_d - reaching_term(s, g["Q"], g["delta"], reaching) - g["K"] * s

        u_applied = u_cmd_prev if delay else u_cmd
        e_tr[:, pp, k_in], s_tr[:, pp, k_in], u_tr[:, pp, k_in] = e, s, u_applied
        q_tr[:, pp, k_in] = q_m

        q, qd = _integrate_interval(q, qd, u_applied, p, k * dt, dt, substeps, integrator, d_ext)
        e_prev = e
        u_cmd_prev = u_cmd

    out = _period_metrics(e_tr, s_tr, u_tr, q_tr, q_d)
    if return_traces:
        out.update(e=e_tr, s=s_tr, u=u_tr)
    return out


def _infer_batch(params, nominal, gains, q0_offset):
    sizes = set()
    for d in (params, nominal):
        for k in PARAM_KEYS:
            v = np.asarray(d.get(k, 0.0))
            if v.ndim == (1 if k in SCALAR_KEYS else 2):
                sizes.add(v.shape[0])
    for k in GAIN_KEYS:
        v = np.asarray(gains.get(k, 0.0))
        if v.ndim == 2:
            sizes.add(v.shape[0])
    if q0_offset is not None and np.ndim(q0_offset) == 2:
        sizes.add(np.shape(q0_offset)[0])
    if len(sizes) > 1:
        raise ValueError(f"batched entries disagree on the batch size: {sorted(sizes)}")
    if not sizes:
        raise ValueError("no batched entry found; give batch=B or a (B,)/(B, 3) entry")
    return sizes.pop()


# ---------------------------------------------------------------------------------------------
# Self-check: learning shrinks the SMRLC error; PD and SMC stay put
# ---------------------------------------------------------------------------------------------


def cosine_reference(T, dt, c=(0.0, 0.3, 0.1), A=(0.2, 0.05, 0.05)):
    """q_d = c + A(1 − cos(2πt/T)) per joint (zero velocity at t = 0), with q̇_d, q̈_d: (S, 3)."""
    S = _steps_per_period(T, dt)
    t = (np.arange(S) * dt)[:, None]
    w = 2.0 * np.pi / T
    c, A = np.asarray(c), np.asarray(A)
    return c + A * (1.0 - np.cos(w * t)), A * w * np.sin(w * t), A * w**2 * np.cos(w * t)


def _median_time(fn, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def _main(periods=3):
    T, dt, a, N, slope, substeps = 10.0, 1e-3, 5, 100, 2.0, 4
    ref = cosine_reference(T, dt)
    plant = DEFAULT_PARAMS
    # The SMC's model must differ from the plant (docs/theory.md §3): 10 % light masses, half
    # the friction.
    nominal = {**plant, "M3": 2.7, "M4": 3.6, "b": 0.5 * plant["b"], "Fc": 0.5 * plant["Fc"]}
    nodal = learning_tables("nodal", T, dt, a, N, slope)
    common = dict(periods=periods, dt=dt, a=a, substeps=substeps)

    cases = [
        ("PD", dict(controller="pd", law_tables=None)),
        ("SMC literal", dict(controller="smc", law_tables=None)),
        ("SMC normalised", dict(controller="smc", law_tables=None, smc_scaling="normalised")),
        ("SMRLC nodal", dict(controller="smrlc", law_tables=nodal)),
        ("SMRLC nodal, RK4", dict(controller="smrlc", law_tables=nodal, integrator="rk4")),
        ("SMRLC nodal, s/(|s|+δ)", dict(controller="smrlc", law_tables=nodal, reaching="boundary")),
        (
            "SMRLC messner",
            dict(controller="smrlc", law_tables=learning_tables("messner", T, dt, a, N, slope)),
        ),
        (
            "SMRLC direct (hat)",
            dict(controller="smrlc", law_tables=learning_tables("direct", T, dt, a, N, slope)),
        ),
    ]
    print("q_d = c + A(1 - cos 2πt/T), c = [0, 0.3, 0.1], A = [0.2, 0.05, 0.05]; paper gains;")
    print(f"dt = {dt}, T = {T}, a = {a}, N = {N}, m = {slope}, {substeps} substeps, delay on;")
    print("SMC model: M3, M4 10 % light, friction halved. Per-period max |e| and max ee error:")
    header = f"{'controller':<24}{'p':>2}{'θ mrad':>9}{'R mm':>8}{'Z mm':>8}{'ee mm':>8}"
    print(header)
    print("-" * len(header))
    for name, opts in cases:
        res = simulate_loop(*ref, plant, nominal, PAPER_GAINS, **common, **opts)
        for pp in range(periods):
            e = 1e3 * res["max_abs_error"][pp]
            ee = res["ee_max_error_mm"][pp]
            label = name if pp == 0 else ""
            print(f"{label:<24}{pp + 1:>2}{e[0]:>9.3f}{e[1]:>8.3f}{e[2]:>8.3f}{ee:>8.3f}")

    one = dict(common, periods=1, controller="smrlc", law_tables=nodal)
    B = 64
    scale = np.linspace(1.0, 1.5, B)  # friction scale over the batch; member 0 is the plant
    batched = {**plant, "b": scale[:, None] * plant["b"], "Fc": scale[:, None] * plant["Fc"]}
    t_loop, single = _median_time(lambda: simulate_loop(*ref, plant, nominal, PAPER_GAINS, **one))
    t_vec, vec = _median_time(
        lambda: simulate_vectorised(*ref, batched, nominal, PAPER_GAINS, **one)
    )
    S = ref[0].shape[0]
    diff = max(np.max(np.abs(vec[k][0] - single[k])) for k in single)
    print()
    print(f"throughput (median of 3), SMRLC nodal, semi-implicit Euler x{substeps}, float64,")
    print(f"1 period = {S} steps:")
    print(f"  simulate_loop              : {S / t_loop:10.3g} rollout-steps/s ({t_loop:.2f} s)")
    print(f"  simulate_vectorised (B={B}): {B * S / t_vec:10.3g} rollout-steps/s ({t_vec:.2f} s)")
    print(f"  vectorised member 0 vs loop: max |difference| over all metrics = {diff:.3g}")


if __name__ == "__main__":
    _main()

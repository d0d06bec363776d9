# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Bound check: the theorem of Sec. 2.3 against simulation
#
# The paper's theorem bounds the ultimate tracking error by √(ε/2γ) (Eqs. 28-35). docs/theory.md §5
# names its problems and `smrlc_jax.theorem` computes three readings: `paper` (the printed
# algebra), `typofix` (typos fixed, sign errors kept, so still not a proof) and `sound` (a valid
# proof with a ∫e term in the Lyapunov function). This notebook puts them next to the
# simulated closed loop, for the paper's gains and the default R-θ-Z robot:
#
# 1. Condition 3 (‖d‖ ≤ L0 + L1‖ė‖ + L2‖e‖) and λ_max(M) fitted from the plant
#    (`smrlc_jax.condition3`; its docstring defines d and says what the fit covers), and what
#    the three conventions make of it.
# 2. The three ultimate bounds next to the simulated ultimate error (last-period max ‖e‖) over
#    a Monte-Carlo batch of non-repeating disturbances (held torque noise and torque steps) at
#    several levels.
# 3. The rate: the slow sliding pole (−1.036 s⁻¹ for Λ = Γ = 30) against the printed γ, with a
#    simulated transient.
# 4. V_S along a simulated trajectory against its bound.
#
# Every bound here is a continuous-time, exact-sgn statement that assumes the learning is
# already favourable (Eq. 25): the learning error, the sampling and the one-step torque delay
# of the simulation are not covered. Norms mix rad (θ) and m (R, Z) as the theorem does.
#
# Set `SMRLC_NOTEBOOK_FAST=1` for the quick version the tests run (a 2 s period at 500 Hz,
# few samples); the saved outputs are from the full version (the default 10 s circle at 1 kHz).

# %%
import inspect
import json
import os
import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from smrlc_jax import condition3 as c3
from smrlc_jax import config, sim, theorem
from smrlc_jax import disturbance as dm
from smrlc_jax import trajectory as traj

FAST = os.environ.get("SMRLC_NOTEBOOK_FAST", "") == "1"
if FAST:
    cfg = config.load(
        None,
        timing={"dt": 0.002, "substeps": 2},
        trajectory={"T": 2.0, "v_max": 0.4},
        learning={"N": 20},
    )
    LEVELS = (0.0, 1.0, 4.0)
    N_SAMPLES, PERIODS = 16, 3
    SAMPLING = c3.Sampling(n_times=200, per_time=8)
else:
    cfg = config.load(None)
    LEVELS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)
    N_SAMPLES, PERIODS = 128, 6
    SAMPLING = c3.Sampling()
CHUNK = 32
exp, plant, gains = cfg.experiment, cfg.experiment.plant, cfg.gains
n = plant.n_dof
ref = traj.reference(exp.path, plant, exp.dt)
g64 = type(gains)(*(np.asarray(x, np.float64) for x in gains))
CONVENTIONS = theorem.CONVENTIONS
T_START = time.perf_counter()
print(
    f"{'FAST' if FAST else 'full'} run: {cfg.name}, T = {exp.T} s, dt = {exp.dt} s, "
    f"{PERIODS} periods, {N_SAMPLES} samples x {len(LEVELS)} levels"
)
print("gains:", {k: np.asarray(v).tolist() for k, v in gains._asdict().items()})


def _traced_simulate():
    """``sim.simulate``, or a copy with the trace reshape fixed (z.shape[4:] -> z.shape[3:]).

    At the time of writing, ``simulate`` with ``Experiment(trace=True)`` fails: the per-period
    trace has shape (blocks, R, a, n) and is reshaped with ``z.shape[4:]`` where ``[3:]`` is
    meant. sim.py is not ours to edit, so the notebook compiles a fixed copy of the function in
    sim's namespace (same code otherwise); once sim.py is fixed this returns it unchanged.
    """
    src = inspect.getsource(sim.simulate)
    if "z.shape[4:]" not in src:
        return sim.simulate
    ns = dict(vars(sim))
    exec(compile(src.replace("z.shape[4:]", "z.shape[3:]"), sim.__file__, "exec"), ns)  # noqa: S102
    return ns["simulate"]


simulate = _traced_simulate()
simulate_jit = jax.jit(simulate, static_argnums=0)


def bounds(inputs, g=g64, **kw):
    """The three conventions' reports for one BoundInputs, in float64."""
    with jax.enable_x64(True):
        return {c: theorem.bound_report(theorem.bound(g, inputs, c, **kw)) for c in CONVENTIONS}


def show(reports, title):
    print(title)
    for c, r in reports.items():
        ub = (
            "no bound (R not positive definite)"
            if r["ultimate_bound"] is None
            else f"limsup ‖e‖ ≤ {1e3 * r['ultimate_bound']:.3g} mm"
        )
        print(
            f"  {c:8s} γ = {r['gamma']:8.4g} 1/s  ε = {r['epsilon']:8.4g}  R(1,1) = "
            f"{r['R'][0][0]:9.4g}  {ub}"
        )


# %% [markdown]
# ## 1. Condition 3 fitted from the plant
#
# d is everything in the sliding dynamics M ṡ = u − C s − w_d(t) − d that is not a function of
# time alone: d = [M(q)q̈_r + C(q,q̇)q̇_r + G(q) + f(q̇)] − [the same on the path] + d_ext, on
# states q = q_d(t) + e, q̇ = q̇_d(t) + ė with (e, ė, ξ) in a box around the path (default
# |e_i| ≤ 5 mm or mrad, |ė_i| ≤ 50 mm/s, |ξ_i| ≤ 5 mm s, which covers the default
# simulation's first period). L0, L1, L2 are the smallest mean envelope above ‖d‖ on the
# sampled states (a linear program); λ_max(M) is the largest eigenvalue of M(q_d(t)).

# %%
free = c3.fit_config(cfg, sampling=SAMPLING)
print(json.dumps({k: v for k, v in free.as_dict().items() if k != "box"}, indent=1))
print(
    "fresh-sample check of the envelope:",
    c3.envelope_check(plant, cfg.plant_params, ref, gains, free),
)
show(bounds(free.inputs()), "\nthe three conventions with the fitted Condition 3:")
print(
    f"\nλ_min(K)/2 = {gains.K.min() / 2:.4g} against L1 = {free.L1:.4g}: "
    "R(1,1) < 0 whatever σ_S and c"
)

# %% [markdown]
# Where L1 and L2 come from: the fit again without Coulomb friction, and without any friction.
# What is left is −M(q)(Λė + Γe), the part of M q̈_r that the learned feedforward cannot
# represent: λ_max(M)·Λ = 7 kg · 30 s⁻¹ = 210 on the R axis. The norm-based theorem compares it
# with λ_min(K) = 100 (the θ axis), although per axis K exceeds M Λ.

# %%
rows = []
for label, p in [
    ("as configured", cfg.plant_params),
    ("no Coulomb friction", cfg.plant_params._replace(Fc=cfg.plant_params.Fc * 0)),
    (
        "no friction",
        cfg.plant_params._replace(Fc=cfg.plant_params.Fc * 0, b=cfg.plant_params.b * 0),
    ),
]:
    f = c3.fit(plant, p, ref, gains, sampling=SAMPLING)
    rows.append((label, f.L0, f.L1, f.L2))
    print(f"{label:22s} L0 = {f.L0:8.4g}  L1 = {f.L1:8.4g}  L2 = {f.L2:8.4g}")
M_path = np.asarray(
    jax.vmap(lambda q: jnp.diag(plant.mass_matrix(cfg.plant_params, q)))(jnp.asarray(ref.q))
)
print(
    "per axis: max M_ii·Λ_i =",
    (M_path.max(0) * np.asarray(gains.Lambda)).round(1).tolist(),
    " K_i =",
    np.asarray(gains.K).tolist(),
    " b_i =",
    np.asarray(cfg.plant_params.b).tolist(),
)

# %% [markdown]
# With L1 and L2 free, no convention gives a bound for the paper's gains. The fitted constants
# do not depend on K, so the same fit shows which K would be needed (the sound bound for K a
# multiple of the paper's; the simulation is not run at these gains, and K above about
# 700 N·m·s/rad on θ is beyond the one-step-delay stability limit K Δt/J < 1 of the discrete loop).

# %%
for mult in (1, 2, 4, 8, 16):
    g = g64._replace(K=g64.K * mult)
    r = bounds(free.inputs(), g)["sound"]
    ub = "none" if r["ultimate_bound"] is None else f"{1e3 * r['ultimate_bound']:.3g} mm"
    print(
        f"K = {mult:2d} x paper = {(g64.K * mult).tolist()}: "
        f"sound γ = {r['gamma']:.3g} 1/s, bound {ub}"
    )

# %% [markdown]
# A Condition 3 that does hold on the box and gives the theorem something to work with: L1 and
# L2 held at 0.1 (docs/theory.md §5's example values) and L0 fitted so that the envelope still holds
# on every sampled state. L0 then carries the whole of ‖d‖ on the box.

# %%
held = c3.fit_config(cfg, sampling=SAMPLING, fixed={"L1": 0.1, "L2": 0.1})
print(
    f"held L1 = L2 = 0.1: L0 = {held.L0:.4g} (L0_state = {held.L0_state:.4g}), "
    f"λ_max(M) = {held.lambda_max_M:.4g}"
)
print("fresh-sample check:", c3.envelope_check(plant, cfg.plant_params, ref, gains, held))
held_reports = bounds(held.inputs())
show(held_reports, "the three conventions, no external disturbance:")
show(bounds(held.inputs(), objective="rate"), "the same with σ_S (and c) chosen for the largest γ:")

# %% [markdown]
# ## 2. The three bounds against a Monte-Carlo batch of disturbances
#
# Non-repeating torque disturbances that the learning cannot cancel: held torque noise (std
# 0.2 N·m, 1 N, 2 N per level unit, redrawn every 0.5 s) and 3 torque steps at random times
# (normal, std 0.5 N·m, 2.5 N, 5 N per level unit). Each sample's worst case ‖d_ext‖ is
# computed exactly (the held noise is a sum of steps) and added to L0_state, so each sample
# gets its own bound; the simulated ultimate error is the max of ‖e‖ over the last period.

# %%
HORIZON = PERIODS * exp.T
spec = dm.spec_from_dict(
    {
        "torque_noise": {"std": [0.2, 1.0, 2.0], "hold": 0.5},
        "steps": {"count": 3, "torque": {"dist": "normal", "mean": 0.0, "std": [0.5, 2.5, 5.0]}},
    },
    plant=plant,
    horizon=HORIZON,
)
exp_mc = replace(exp, periods=PERIODS, trace=True)


def one(key, level):
    amp = dm.Amplitudes(torque_noise=level, steps=level)
    pp, nom, dist = dm.sample_one(spec, key, cfg.plant_params, cfg.nominal_params, amp, jnp.float32)
    r = simulate(exp_mc, gains, pp, nom, dist, dm.simulation_key(key))
    e_last = r.trace.e[-1]
    return (
        jnp.max(jnp.linalg.norm(e_last, axis=-1)),
        r.diverged,
        dist.step_times,
        dist.step_torques,
        r.coeffs,
    )


batch = jax.jit(jax.vmap(one, in_axes=(0, None)))
root = jax.random.key(cfg.seed + 1)
mc = {}
t0 = time.perf_counter()
for level in LEVELS:
    out = []
    for start in range(0, N_SAMPLES, CHUNK):
        idx = jnp.arange(start, min(start + CHUNK, N_SAMPLES))
        keys = jax.vmap(lambda i: dm.sample_key(root, i))(idx)
        out.append(jax.device_get(batch(keys, jnp.float32(level))))
    ult, div, st, sq, coeffs = (np.concatenate([o[i] for o in out]) for i in range(5))
    D = np.array(
        [
            c3.disturbance_bound(
                dm.Disturbance(step_times=st[i], step_torques=sq[i]), n, T=exp.T, horizon=HORIZON
            ).total
            for i in range(len(ult))
        ]
    )
    mc[level] = dict(ult=ult, diverged=div, D=D, coeffs=coeffs[0])
print(
    f"{len(LEVELS) * N_SAMPLES} simulations of {PERIODS} periods "
    f"in {time.perf_counter() - t0:.0f} s"
)


def per_sample_bounds(L0s, inp, conv):
    with jax.enable_x64(True):
        f = jax.vmap(
            lambda L0: (
                theorem.bound(
                    g64,
                    theorem.BoundInputs(
                        L0, inp.L1, inp.L2, inp.lambda_max_M, None, inp.layer_offset
                    ),
                    conv,
                ).ultimate_bound
            )
        )
        return np.asarray(f(jnp.asarray(L0s, jnp.float64)))


table = []
for level, m in mc.items():
    row = dict(
        level=level,
        D_max=float(m["D"].max()),
        diverged=int(m["diverged"].sum()),
        err_median_mm=1e3 * float(np.median(m["ult"])),
        err_max_mm=1e3 * float(m["ult"].max()),
    )
    for conv in CONVENTIONS:
        b = per_sample_bounds(held.L0_state + m["D"], held, conv)
        m[conv] = b
        row[f"{conv}_min_mm"] = 1e3 * float(np.min(b))
        row[f"{conv}_violated"] = int(np.sum(m["ult"] > b))
    table.append(row)
hdr = ["level", "D_max", "diverged", "err_median_mm", "err_max_mm"] + [
    f"{c}_{k}" for c in CONVENTIONS for k in ("min_mm", "violated")
]
print("  ".join(f"{h:>14s}" for h in hdr))
for row in table:
    print("  ".join(f"{row[h]:14.4g}" for h in hdr))

# %%
fig, ax = plt.subplots(figsize=(7, 4.2))
lv = np.array(LEVELS)
x = np.arange(len(lv))
for i, level in enumerate(LEVELS):
    m = mc[level]
    ax.scatter(
        np.full(m["ult"].size, i) + np.random.default_rng(i).uniform(-0.15, 0.15, m["ult"].size),
        1e3 * m["ult"],
        s=4,
        color="k",
        alpha=0.4,
        label="simulated, last-period max ‖e‖" if i == 0 else None,
    )
styles = {"paper": ("C3", "--"), "typofix": ("C1", "-."), "sound": ("C0", "-")}
for conv in CONVENTIONS:
    med = [1e3 * np.median(mc[level][conv]) for level in LEVELS]
    ax.plot(
        x,
        med,
        color=styles[conv][0],
        ls=styles[conv][1],
        marker="o",
        label=f"{conv} bound (median over samples)",
    )
ax.axhline(1e3 * min(held.box["e"]), color="0.5", lw=0.8, ls=":", label="fitted box |e_i| ≤ 5")
ax.set_yscale("log")
ax.set_xticks(x, [f"{v:g}" for v in lv])
ax.set_xlabel("disturbance level (multiple of the base noise and step sizes)")
ax.set_ylabel("‖e‖ [mm or mrad]")
ax.set_title("Ultimate bounds (L1 = L2 = 0.1 held, L0 fitted) vs simulation")
ax.legend(fontsize=7, loc="center right")
fig.tight_layout()

# %% [markdown]
# ## 3. The rate: the slow sliding pole against the printed γ
#
# On the ideal sliding surface s = 0, e obeys ë + Λė + Γe = 0, whose slow pole for
# Λ = Γ = 30 is −1.036 s⁻¹; no valid γ can exceed it. Simulation: the learned feedforward of the
# level-0 run above is frozen (K_L → 0) and the robot starts 5 mm (5 mrad) off the path; the
# difference Δe between that run and the same run started on the path is the transient.

# %%
pole = -float(
    np.max(np.asarray(theorem.slow_sliding_pole(g64)))
)  # 1.036 1/s: the slowest decay rate
frozen = gains._replace(K_L=gains.K_L * 1e-12)
key = jax.random.key(0)
coeffs = jnp.asarray(mc[0.0]["coeffs"])
offset = jnp.full((n,), 5e-3)
runs = {}
for label, q0 in (("on path", jnp.zeros(n)), ("offset", offset)):
    r = simulate_jit(
        exp_mc,
        frozen,
        cfg.plant_params,
        cfg.nominal_params,
        dm.Disturbance(q0_offset=q0),
        key,
        coeffs,
    )
    runs[label] = jax.device_get(r.trace)
S = exp.steps_per_period
t = np.arange(PERIODS * S) * exp.dt
de = (runs["offset"].e - runs["on path"].e).reshape(-1, n)
nde = np.linalg.norm(de, axis=1)
win = (t > 0.5) & (t < min(0.6 * PERIODS * exp.T, 6.0)) & (nde > 1e-6)
slope = -np.polyfit(t[win], np.log(nde[win]), 1)[0]
g_paper = held_reports["paper"]["gamma"]
g_typo = held_reports["typofix"]["gamma"]
g_rate = bounds(held.inputs(), objective="rate")
print(
    f"slow sliding pole: −{pole:.4f} 1/s;  simulated decay rate of ‖Δe‖ over t in "
    f"[{t[win][0]:.2f}, {t[win][-1]:.2f}] s: {slope:.4f} 1/s"
)
print(
    f"printed γ: paper {g_paper:.3g} 1/s (bound-optimal σ_S), {g_rate['paper']['gamma']:.3g} 1/s "
    f"(rate-optimal); typofix {g_typo:.3g} / {g_rate['typofix']['gamma']:.3g} 1/s; "
    f"sound {held_reports['sound']['gamma']:.3g} / {g_rate['sound']['gamma']:.3g} 1/s"
)

fig, ax = plt.subplots(figsize=(7, 4))
ax.semilogy(t, 1e3 * nde, "k", lw=1, label="simulated ‖Δe(t)‖")
A = nde[win][0] * np.exp(pole * t[win][0])
ax.semilogy(t, 1e3 * A * np.exp(-pole * t), "C0--", label=f"e^(−{pole:.3f} t) (slow pole)")
for g, lab, col in ((g_paper, "paper", "C3"), (g_typo, "typofix", "C1")):
    ax.semilogy(
        t,
        1e3 * nde[0] * np.exp(-g * t),
        col,
        ls=":",
        label=f"‖Δe(0)‖ e^(−γt), printed γ = {g:.3g} ({lab})",
    )
ax.set_ylim(1e3 * max(nde.min(), 1e-9), 2e3 * nde.max())
ax.set_xlim(0, min(PERIODS * exp.T, 8.0))
ax.set_xlabel("t [s]")
ax.set_ylabel("‖Δe‖ [mm or mrad]")
ax.set_title("A transient decays at the slow sliding pole, not at the printed γ")
ax.legend(fontsize=7)
fig.tight_layout()

# %% [markdown]
# ## 4. V_S along the trajectory against its bound
#
# V_S = ½sᵀMs + σ_S W with W = ½‖e + cξ‖² + ½ξᵀ(Γ + cΛ − c²I)ξ (the sound convention, with its
# optimised c and σ_S for the held-L inputs) along the offset run, against
# V(t) ≤ e^(−2γt)V(0) + (1 − e^(−2γt))ε/2γ. `check_decay` tests V̇ ≤ −2γV + ε step by step.
# The paper's V = ½sᵀMs + ½σ_S‖e‖² is shown with the printed γ for comparison.

# %%
tr = runs["offset"]
q = tr.q.reshape(-1, n)
e = tr.e.reshape(-1, n)
s = tr.s.reshape(-1, n)
xi = np.cumsum(e, axis=0) * exp.dt
with jax.enable_x64(True):
    Mq = np.asarray(
        jax.vmap(lambda x: plant.mass_matrix(cfg.plant_params, x))(jnp.asarray(q, jnp.float64))
    )
    snd = theorem.bound(g64, held.inputs(), "sound")
    pap = theorem.bound(g64, held.inputs(), "paper")
    VS = np.asarray(theorem.lyapunov_sound(s, e, xi, Mq, g64, snd.sigma_s, snd.c))
    VP = np.asarray(theorem.lyapunov_paper(s, e, Mq, pap.sigma_s))
    VS_bound = np.asarray(
        jnp.exp(-2 * snd.gamma * t) * VS[0]
        - jnp.expm1(-2 * snd.gamma * t) * snd.epsilon / (2 * snd.gamma)
    )
    VP_bound = np.asarray(
        jnp.exp(-2 * pap.gamma * t) * VP[0]
        - jnp.expm1(-2 * pap.gamma * t) * pap.epsilon / (2 * pap.gamma)
    )
chk_s = theorem.check_decay(VS, t, float(snd.gamma), float(snd.epsilon))
chk_p = theorem.check_decay(VP, t, float(pap.gamma), float(pap.epsilon))
after = t >= 0.5
print(
    f"sound: max over t ≥ 0.5 s of V_S/bound = {np.max(VS[after] / VS_bound[after]):.3g}; "
    f"V̇ ≤ −2γV + ε fails on {100 * chk_s.fraction_failed:.3g} % of steps "
    f"(γ = {float(snd.gamma):.3g}, ε = {float(snd.epsilon):.3g})"
)
print(
    f"paper: max over t ≥ 0.5 s of V/bound = {np.max(VP[after] / VP_bound[after]):.3g}; "
    f"V̇ ≤ −2γV + ε fails on {100 * chk_p.fraction_failed:.3g} % of steps "
    f"(γ = {float(pap.gamma):.3g})"
)
fig, ax = plt.subplots(figsize=(7, 4))
ax.semilogy(t, VS, "C0", label="V_S (sound), simulated")
ax.semilogy(t, VS_bound, "C0--", label="its bound e^(−2γt)V(0) + (1 − e^(−2γt))ε/2γ")
ax.semilogy(t, VP, "C3", lw=0.8, label="V (paper), simulated")
ax.semilogy(t, VP_bound, "C3--", lw=0.8, label="its printed bound")
ax.semilogy(
    t,
    VS[0] * np.exp(-2 * float(snd.gamma) * t),
    "C0:",
    lw=0.8,
    label="V_S(0) e^(−2γt) (decay part, sound)",
)
ax.set_xlim(0, min(PERIODS * exp.T, 10.0))
ax.set_xlabel("t [s]")
ax.set_ylabel("V")
ax.set_title("Lyapunov functions along the offset run")
ax.legend(fontsize=7)
fig.tight_layout()

# %% [markdown]
# ## Summary
#
# The numbers below are recomputed by the cells above (the saved outputs are from the full
# run). What they say, in plain words, is in the next cell.

# %%
worst = {c: int(sum(r[f"{c}_violated"] for r in table)) for c in CONVENTIONS}
summary = {
    "fast": FAST,
    "fitted_free": {k: free.as_dict()[k] for k in ("L0", "L1", "L2", "lambda_max_M")},
    "bound_with_fitted_free": {c: r["ultimate_bound"] for c, r in bounds(free.inputs()).items()},
    "held": {"L0": held.L0, "L1": held.L1, "L2": held.L2, "lambda_max_M": held.lambda_max_M},
    "bound_held_no_disturbance_mm": {
        c: 1e3 * r["ultimate_bound"] if r["ultimate_bound"] else None
        for c, r in held_reports.items()
    },
    "gamma_held": {c: r["gamma"] for c, r in held_reports.items()},
    "mc_levels": list(LEVELS),
    "mc_max_error_mm": [r["err_max_mm"] for r in table],
    "mc_violations": worst,
    "mc_samples": len(LEVELS) * N_SAMPLES,
    "slow_pole_rate": pole,
    "simulated_rate": float(slope),
    "V_S_max_ratio_to_bound_after_0.5s": float(np.max(VS[after] / VS_bound[after])),
    "V_S_decay_fraction_failed": chk_s.fraction_failed,
    "wall_s": time.perf_counter() - T_START,
}
print(json.dumps(summary, indent=1))

# %% [markdown]
# ## What holds and what does not
#
# *(Numbers from the full run, saved with the outputs above; the fast run that the tests
# execute has a 2 s period and few samples, so its numbers differ, its verdicts do not.)*
#
# - **With Condition 3 fitted honestly, the theorem gives no bound for the paper's gains, in
#   any convention.** d contains −M(q)(Λė + Γe) and the friction change f(q̇_d + ė) − f(q̇_d),
#   so the fit gives L0 ≈ 21.6 N, L1 ≈ 117, L2 ≈ 110 (λ_max(M) = 7 kg), and R(1,1) =
#   λ_min(K)/2 − L1 = 50 − 117 < 0 whatever σ_S and c. The norm-based proof sets the heaviest
#   axis (R: M Λ = 210) against the softest gain (θ: K = 100), although per axis K exceeds
#   M Λ. With the same fit, the sound bound first exists at about 8 times the paper's K
#   (22 mm, still larger than the 5 mm box the fit used; 5.2 mm at 16 times).
# - **With L1 = L2 = 0.1 held and L0 fitted so that the envelope still holds on the box
#   (L0 ≈ 28.4 N), all three ultimate bounds hold against simulation, by two to three orders
#   of magnitude.** Without disturbance: sound 86 mm, typofix 421 mm, paper 626 mm, against a
#   simulated ultimate error of 0.45 mm; at the highest level (8× the base noise and steps) the
#   per-sample bounds are at least 256 / 1251 / 1861 mm against at most 7.9 mm simulated. No
#   sample of the 768 exceeds its bound in any convention. They hold because they are loose,
#   not because the printed proof is right, and none is self-consistent: each is far larger
#   than the 5 mm box on which Condition 3 was checked (and at level 8 the simulated error
#   itself leaves the box, so the fit no longer covers those states).
# - **The printed rate does not hold.** The paper and typofix readings give γ = 4.8 and
#   6.9 s⁻¹ (7.1 with σ_S chosen for the rate), but the simulated transient decays at
#   1.03 s⁻¹, the slow sliding pole (1.036 s⁻¹), as docs/theory.md §5 predicts: at t = 3 s the
#   printed rates would have shrunk it by 10⁻⁶ and 10⁻⁹, the simulation by 0.05. The sound γ
#   (0.22 s⁻¹; 0.91 s⁻¹ with c and σ_S chosen for the rate) stays below the pole, as a valid
#   rate must.
# - **V_S stays below its bound along the simulated trajectory**, and V̇_S ≤ −2γV_S + ε holds at
#   every step (so does the paper's V with its printed γ, but only because ε/2γ is large).
#   With ε this large both checks are weak: after the first half second V_S stays more than
#   two orders of magnitude below its bound (max ratio 0.004), four to five once the
#   transient has passed.

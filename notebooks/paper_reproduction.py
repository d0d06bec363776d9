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
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Reproducing Liu & Lee (2000) in simulation
#
# T. S. Liu and W. S. Lee, "A Repetitive Learning Method Based on Sliding Mode for Robot
# Control", *ASME J. Dyn. Sys., Meas., Control* 122 (2000) 40-48, propose **sliding-mode
# repetitive learning control** (SMRLC): a sliding-mode feedback whose feedforward torque is
# learned, period after period, from the sliding variable, with no model of the robot. They
# test it on a three-axis R-θ-Z direct-drive robot that tracks a spatial circle and a planar
# square, against a model-based sliding-mode controller (SMC) and PD, and state their results in
# words (and one number: ±1.5 mm on the square).
#
# This notebook runs the same experiments on a simulated robot with `smrlc reproduce`, shows the
# figures that correspond to the paper's Figs. 8-14, and checks each of the paper's experimental
# claims. The paper gives no masses, friction, sampling time or SMC model, so those are
# assumptions (marked `ASSUMPTION` in `data/experiments/*.toml`); they were chosen once and not
# tuned to make the claims pass.
#
# Settings: `SMRLC_NOTEBOOK_PERIODS` (default 10, as in the paper's comparison) and
# `SMRLC_NOTEBOOK_OUT` (default `results/notebook_reproduction`). The test suite runs this
# notebook with 2 periods, where the claims that need learning are "not evaluable".

# %%
import json
import os
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display

from smrlc_jax import cli, config, reference

ROOT = Path(config.DATA_DIR).resolve().parent
PERIODS = int(os.environ.get("SMRLC_NOTEBOOK_PERIODS", "10"))
OUT = Path(os.environ.get("SMRLC_NOTEBOOK_OUT", ROOT / "results" / "notebook_reproduction"))
paper = tomllib.loads((config.DATA_DIR / "paper" / "liu_lee_2000.toml").read_text())
circle = config.load(config.EXPERIMENTS_DIR / "rtz_circle.toml")
square = config.load(config.EXPERIMENTS_DIR / "rtz_square.toml")
print(f"{PERIODS} periods; results in {OUT}")

# %% [markdown]
# ## 1. The robot
#
# Three axes q = (θ, R, Z): a rotation θ, a radial slider R, a vertical axis Z (a ball screw).
# With J(R) = I1 + I2 + (M3 + M4)R², the equation of motion (Eq. 1) has
#
# M(q) = diag(J(R), M3 + M4, M4),  C(q, q̇) q̇ = (2(M3+M4) R Ṙ θ̇, −(M3+M4) R θ̇², 0),
# G = (0, 0, M4 g),
#
# and friction d(q̇) = b ⊙ q̇ + F_c ⊙ sgn(q̇) on every axis. None of these numbers is in the
# paper. The values below are the assumptions of the experiment files; the SMC's model (the
# "nominal" parameters) is 10 % light and has half the friction, so that the model-based
# controller is not given a perfect model.

# %%
for name, p in (("true robot", circle.plant_params), ("SMC's model", circle.nominal_params)):
    print(f"{name:12}", {k: np.round(np.asarray(v), 3).tolist() for k, v in p._asdict().items()})
print("gains (paper, Sec. 3.1):", {k: v for k, v in circle.resolved["gains"].items()})

# %% [markdown]
# ## 2. The trajectories
#
# The circle has radius 0.1 m and period T = 10 s at a top speed of 0.068 m/s (Sec. 3.1); since
# its length 0.628 m at that speed takes 9.24 s, the speed ramps up and down over 0.76 s at the
# ends (the trapezoidal profile of Fig. 4). The square has sides of 0.1 m in the X-Z plane at a
# top speed of 0.05 m/s and stops at every corner. Both start and end at rest, so they repeat
# every period. Placing them in the workspace is again an assumption (the circle in the plane
# x = 0.1 m, so that all three joints move).

# %%
fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
for cfg, ax, (i, j), lab in ((circle, axes[0], (1, 2), "YZ"), (square, axes[1], (0, 2), "XZ")):
    exp = cfg.experiment
    ref = reference(exp.path, exp.plant, exp.dt)
    p = np.asarray(jax.vmap(exp.plant.forward_kinematics)(jnp.asarray(ref.q)))
    ax.plot(p[:, i], p[:, j])
    ax.set_aspect("equal")
    ax.set_xlabel(f"{lab[0]} (m)")
    ax.set_ylabel(f"{lab[1]} (m)")
    ax.set_title(f"{cfg.name}: desired path")
    v = np.linalg.norm(np.gradient(p, exp.dt, axis=0), axis=1)
    axes[2].plot(ref.t, v, label=cfg.name)
axes[2].set_xlabel("t (s)")
axes[2].set_ylabel("end-effector speed (m/s)")
axes[2].set_title("speed profiles (cf. Fig. 4)")
axes[2].legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 3. The controllers
#
# All use the sliding variable of Eq. 46, s = ė + Λe + Γ Σe Δt with e = q − q_d, and the
# paper's gains Λ = Γ = diag(30, 30, 30), Q = diag(1, 1, 1), K = diag(100, 350, 380).
#
# - **SMRLC** (Eq. 20): u = ŵ_d(t) − Q sgn(s) − K s. The feedforward ŵ_d is an integral
#   transform (Eq. 11) of an influence function represented by N = 100 hat functions, learned
#   every a = 5 steps with K_L = diag(150, 850, 950) (Eqs. 43-45). No model of the robot.
#   With the boundary layer (Eq. 36), sgn(s) becomes s/(|s| + δ).
# - **SMC, literal** (Eqs. 37-39): u = M̂(q){−Q sgn s − K s − Λė − Γe + q̈_d} + Ĉ q̇ + Ĝ + d̂,
#   with the model M̂, Ĉ, Ĝ, d̂. The paper uses "the same gains" for both controllers, but here
#   K and Q are multiplied by the inertia: on the heavy axes this SMC's feedback is 3.6 to 6.3
#   times stiffer than SMRLC's.
# - **SMC, torque-normalised**: the reaching terms act as torques, u = −Q sgn s − K s +
#   M̂{−Λė − Γe + q̈_d} + Ĉ q̇ + Ĝ + d̂, which gives both controllers the same feedback stiffness.
# - **PD**: u = −K(ė + Λe), SMRLC's feedback without integral, switching and learning.
#
# The torque computed from the sample at step k is applied one sample later (the u(k+1) of
# Eqs. 37-39), at Δt = 1 ms (an assumption).

# %% [markdown]
# ## 4. Running the reproduction
#
# `smrlc reproduce` runs the circle and the square with all five controllers, evaluates the
# claims and writes the figures, `claims.json`, `claims.md` and `summary.json`. The cell below
# runs exactly that command (`smrlc reproduce --out OUT --force --periods PERIODS`) in this
# kernel, which reuses the reference tables computed above.

# %%
rc = cli.main(["reproduce", "--out", str(OUT), "--force", "--periods", str(PERIODS)])
assert rc == 0, rc
summary = json.loads((OUT / "summary.json").read_text())
claims = json.loads((OUT / "claims.json").read_text())

# %% [markdown]
# ## 5. The figures
#
# **Figs. 8 and 12: the Z-axis error, SMC against SMRLC.** SMC's error repeats identically every
# period; SMRLC's starts large (it knows nothing about the robot in period 1) and shrinks as it
# learns.

# %%
fig_dir = OUT / "figures"
for name in ("fig08_circle_z_error.png", "fig12_square_z_error.png"):
    display(Image(filename=str(fig_dir / name)))

# %% [markdown]
# **Fig. 9: the R-axis sliding variable.** The learning drives s towards zero period after
# period; the literal SMC keeps s small from the start but chatters across it.

# %%
display(Image(filename=str(fig_dir / "fig09_circle_sliding_R.png")))

# %% [markdown]
# **Figs. 10, 11, 13, 14: the tracked paths in the first and the fifth learning period.** At true
# scale the errors (a few tenths of a millimetre) are invisible, so the right-hand panels
# magnify the error by the same factor in both periods.

# %%
for pattern in ("fig1[01]_*.png", "fig1[34]_*.png"):
    for f in sorted(fig_dir.glob(pattern)):
        display(Image(filename=str(f)))

# %% [markdown]
# **The per-period max end-effector error of every controller**, and the R-axis force with and
# without the boundary layer (claim 9).

# %%
display(Image(filename=str(fig_dir / "per_period_max_error.png")))
display(Image(filename=str(fig_dir / "boundary_layer_torque_R.png")))

# %% [markdown]
# ## 6. The claims
#
# Each claim of the paper is read as a numerical criterion (the thresholds are named constants
# in `smrlc_jax/claims.py`, fixed before the first run). A claim that needs more periods than
# were run is "not evaluable".

# %%
display(Markdown((OUT / "claims.md").read_text()))
for c in claims:
    verdict = "PASS" if c["passed"] else ("n/e" if not c["evaluable"] else "FAIL")
    print(f"{c['id']:3} {verdict:5} {c['summary']}")

# %% [markdown]
# ## 7. What the simulation says about the paper
#
# On the defaults (10 periods) eight of the ten claim records pass. The learning behaves as the
# paper describes: SMRLC's max error falls from 3.6 mm in period 1 to 0.34 mm in period 10 on the
# circle (0.15 of the first by period 5), the largest error is at t = 0.26 s of
# period 1, the R-axis sliding variable shrinks to a few per cent, most of the improvement has
# happened by period 5, the square ends well inside ±1.5 mm (0.4 mm from period 5 on), its
# residual errors peak at the four corners, and the boundary layer removes the switching
# (chattering down to under a tenth) at a 16 % larger error.
#
# Two claims fail:
#
# - **7a, SMRLC outperforms the literal SMC.** The literal SMC of Eqs. 37-39 multiplies the
#   "same" gains K and Q by the inertia, which makes its feedback 3.6-6.3 times stiffer than
#   SMRLC's on the heavy axes, and it has a model that is right to 10 % in the masses and
#   compensates half the friction. Ten periods of learning leave SMRLC at 0.34 mm on the circle
#   against the literal SMC's 0.18 mm. Against the torque-normalised SMC, which has SMRLC's
#   feedback stiffness (claim 7b), SMRLC wins by a factor of 2.7. The paper's comparison
#   therefore depends on how "the same gains" are read and on how good the SMC's model is.
# - **8, PD is comparable to the first learning period.** On the circle PD's max error is
#   1.4 times SMRLC's in period 1, on the square 2.06 times, just outside the factor of 2 read
#   as "comparable". PD's end point never returns to its start (a gap of 2.6-4.3 mm every
#   period), as the paper says; in simulation the gap is all on the Z axis, which sags under
#   gravity (M4 g/(K_Z Λ_Z) = 3.4 mm, shifted by Coulomb friction to 2.6 mm on the square and
#   4.3 mm on the circle) because PD does not compensate gravity; it is not an accumulating
#   error.
#
# The sensitivity run (`smrlc reproduce --sensitivity`, about 2 minutes) scales friction,
# masses, the SMC's model error and Δt by 2 either way. Claims 1, 2, 3, 5, 6 and 7b keep their
# verdict throughout. Claim 7a flips to a pass when the SMC's model error is doubled (no
# friction model at all) or the masses are halved: the outcome of the SMC comparison is set by
# the assumptions, not by the method. Claim 8 passes with half the friction or twice the masses,
# claim 4 fails on the square with twice the friction or half the masses (85 % of the
# improvement by period 5 instead of 90 %), and claim 9 fails with half the friction (the
# boundary layer then costs 44 % in tracking on the circle).

# %% [markdown]
# ## 8. Provenance
#
# `summary.json` holds the per-period metrics of every run (the `smrlc simulate` JSON schema),
# the configuration, seed, versions and device.

# %%
prov = summary["provenance"]
print({k: prov[k] for k in ("smrlc_jax", "jax", "numpy", "device", "git_commit", "seed")})
print("runs:", [f"{r['trajectory']}/{r['run']}" for r in summary["runs"]])
print("wall time (s):", {k: round(v, 1) for k, v in summary["wall_s"].items()})

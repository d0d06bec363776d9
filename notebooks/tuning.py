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
# # Tuning the SMRLC gains by gradient descent
#
# The paper's gains (Λ = Γ = 30, K = (100, 350, 380), Q = 1, K_L = (150, 850, 950)) are a hand
# choice. Here we start from them and tune Λ, Γ, K, Q and K_L with `smrlc_jax.tune`
# (adam through the differentiable closed loop), twice:
#
# 1. against the **simulated loss**: the last-period RMS tracking error, averaged over a
#    Monte-Carlo batch of robots whose friction varies by ±10 %;
# 2. against the theorem's **ultimate bound** (`sound` convention, docs/theory.md §5).
#
# Both are checked on a **held-out** batch: samples of the same distribution that the tune
# never saw, simulated with the experiment's own law (the exact sgn of Eq. 20).
#
# **What the gradient is of.** sgn(s) has a zero derivative almost everywhere, so the training
# simulation uses the boundary layer s/(|s| + δ_t) (Eq. 36) in its place, with δ_t annealed
# from 0.1 to 1e-4; the gradient is the exact derivative of that surrogate loss (on the CPU
# in reverse mode, with periods and learning steps rematerialised, `jax.checkpoint`, to bound
# the memory; on a GPU in forward mode, `[tune].gradient`).
# The bound's gradient is taken at the grid-optimal (c, σ_S) held fixed (envelope theorem).
# All numbers quoted below are evaluated again with sgn.
#
# Settings: `SMRLC_NOTEBOOK_BUDGET` = `full` (default: the paper's circle, 10 periods of 10 s
# at 1 kHz, 8 training and 32 held-out samples, 40 steps; several minutes on a 2-core CPU) or
# `small` (what the test suite runs: a 2 s circle at 500 Hz, 3 periods, 2 + 2 samples, a few
# steps; the numbers then only show that the cells run).

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np

from smrlc_jax import config, theorem, tune
from smrlc_jax.disturbance import spec_from_dict

BUDGET = os.environ.get("SMRLC_NOTEBOOK_BUDGET", "full")
if BUDGET == "small":
    cfg = config.load(
        None,
        experiment={"periods": 3},
        timing={"dt": 0.002, "substeps": 2},
        trajectory={"T": 2.0, "v_max": 0.4},
        learning={"N": 20},
    )
    N_TRAIN, N_HELD, SIM_STEPS, BOUND_STEPS = 2, 2, 4, 20
else:
    cfg = config.load()  # data/experiments/rtz_circle.toml: the paper's robot and gains
    N_TRAIN, N_HELD, SIM_STEPS, BOUND_STEPS = 8, 32, 40, 200
exp = cfg.experiment
names, units = exp.plant.joint_names, exp.plant.joint_units
print(
    f"budget {BUDGET!r}: {exp.periods} periods of {exp.T} s at {1 / exp.dt:.0f} Hz, "
    f"law {exp.reaching}"
)

# %% [markdown]
# ## The batches
#
# The Monte-Carlo spec scales the viscous and Coulomb friction of every axis by independent
# lognormal factors (σ = 0.1). Sample *i* is drawn from `fold_in(key(seed), i)`, the same
# stream as `smrlc_jax.montecarlo.run_batch`: the training batch is samples 0..7, the held-out
# batch samples 8..39 (in the full budget).

# %%
spec = spec_from_dict(
    {
        "plant": {
            "b": {"dist": "lognormal", "median": 1.0, "sigma": 0.1},
            "Fc": {"dist": "lognormal", "median": 1.0, "sigma": 0.1},
        }
    },
    plant=exp.plant,
    horizon=exp.periods * exp.T,
)
args = (exp, cfg.plant_params, cfg.nominal_params, spec)
bexp, train = tune.make_batch(*args, n_samples=N_TRAIN, seed=0)
_, held = tune.make_batch(*args, n_samples=N_HELD, seed=0, start=N_TRAIN)
print(f"{train.size} training and {held.size} held-out samples")

# %% [markdown]
# ## 1. Against the simulated loss
#
# Loss per sample: ‖w ⊙ RMS e‖₂ over the last period, w = (0.3 m/rad, 1, 1) (θ in rad becomes
# arc length at R ≈ 0.3 m), in mm; the batch mean. The gains are positive by construction:
# g = exp(log lo + (log hi − log lo)·σ(θ)) inside wide boxes.

# %%
boxes = {
    "Lambda": [1.0, 300.0],
    "Gamma": [1.0, 1000.0],
    "K": [5.0, 5000.0],
    "Q": [0.01, 20.0],
    "K_L": [10.0, 20000.0],
}
free = ["Lambda", "Gamma", "K", "Q", "K_L"]
param = tune.make_parametrization(cfg.gains, free, boxes=boxes)
sim_loss = tune.Loss("simulated", simulated=tune.SimLoss(joint_weights=(0.3, 1.0, 1.0)))
problem = tune.Problem(
    experiment=exp,
    gains=cfg.gains,
    param=param,
    loss=sim_loss,
    surrogate=tune.Surrogate(delta_start=0.1, delta_end=1e-4, anneal=0.5),
    batch=train,
    batch_experiment=bexp,
)
opt = tune.OptimizerSpec(name="adam", learning_rate=0.05, clip_norm=1.0, patience=15)
t0 = time.perf_counter()
res = tune.tune(problem, opt, steps=SIM_STEPS)
print(f"{res.status} after {res.steps} steps in {time.perf_counter() - t0:.0f} s")
print({k: np.round(v, 2).tolist() for k, v in res.gains._asdict().items() if k in free})

# %%
hist = [h for h in res.history if h["accepted"]]
fig, ax = plt.subplots(1, 2, figsize=(11, 3.2))
ax[0].semilogy([h["step"] for h in hist], [h["loss"] for h in hist], marker="o", ms=3)
ax[0].set(xlabel="step", ylabel="training loss (mm, surrogate law)", title="loss")
for k in free:
    g = np.array([h["gains"][k] for h in hist]) / np.asarray(getattr(cfg.gains, k))
    ax[1].semilogy([h["step"] for h in hist], g, label=[f"{k} {n}" for n in names])
ax[1].set(xlabel="step", ylabel="gain / paper's", title="free gains")
ax[1].legend(fontsize=6, ncol=3)
plt.show()

# %% [markdown]
# ### Before and after, on the held-out batch, with sgn

# %%
before = tune.evaluate(problem, cfg.gains, held)
after = tune.evaluate(problem, res.gains, held)
ratio = after.loss / before.loss
print(f"held-out loss (last-period weighted RMS error, mm): {before.loss:.4g} → {after.loss:.4g}")
print(
    f"ratio after / before: {ratio:.3f}; diverged {after.diverged.sum()} of {after.diverged.size}"
)


def per_period_plot(evals: dict, title: str):
    fig, axes = plt.subplots(1, len(names), figsize=(12, 3.2))
    for i, (ax, n, u) in enumerate(zip(axes, names, units, strict=True)):
        for label, ev in evals.items():
            y = 1e3 * np.mean(ev.metrics.rms_error[:, :, i], axis=0)
            ax.semilogy(np.arange(1, y.size + 1), y, marker="o", ms=3, label=label)
        ax.set(xlabel="period", title=f"{n} ({'mrad' if u == 'rad' else 'mm'})")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("RMS error, held-out mean")
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    plt.show()


per_period_plot(
    {"paper's gains": before, "tuned (simulated loss)": after}, "held-out batch, sgn law"
)

# %% [markdown]
# ## 2. Against the bound
#
# The `sound` ultimate bound with docs/theory.md §5's example Condition-3 constants (L0 = 2,
# L1 = L2 = 0.1, λ_max(M) = 5). K_L does not enter the bound. With the sign law,
# ε = max(0, L0 − q_m)²/(2k_m) vanishes once min Q ≥ L0, so Q is boxed below L0.

# %%
bound_spec = tune.BoundLoss(L0=2.0, L1=0.1, L2=0.1, lambda_max_M=5.0)
bfree = ["Lambda", "Gamma", "K", "Q"]
bboxes = {k: (boxes[k] if k != "Q" else [0.01, 1.5]) for k in bfree}
bproblem = tune.Problem(
    experiment=exp,
    gains=cfg.gains,
    param=tune.make_parametrization(cfg.gains, bfree, boxes=bboxes),
    loss=tune.Loss("bound", bound=bound_spec),
    surrogate=tune.Surrogate(),
    batch=train,
    batch_experiment=bexp,
)
bres = tune.tune(bproblem, tune.OptimizerSpec(learning_rate=0.1, patience=30), steps=BOUND_STEPS)


def bound_mm(gains):
    r = theorem.bound(gains, bound_spec.inputs(gains, exp.reaching), "sound")
    return 1e3 * float(r.ultimate_bound) if bool(r.valid) else float("inf")


print(
    f"bound: paper's gains {bound_mm(cfg.gains):.3g} mm → bound-tuned {bound_mm(bres.gains):.3g} mm"
)
print(f"bound of the gains tuned on the simulated loss: {bound_mm(res.gains):.3g} mm")
print({k: np.round(v, 1).tolist() for k, v in bres.gains._asdict().items() if k in bfree})

# %% [markdown]
# What do the bound-tuned gains do in the sampled loop? The theorem is a continuous-time,
# exact-sign statement that ignores the 1 kHz sampling and the one-sample torque delay; it
# rewards ever larger K, Λ and Γ.

# %%
bafter = tune.evaluate(problem, bres.gains, held)  # simulated loss of the bound-tuned gains
print(
    f"held-out simulated loss of the bound-tuned gains: {bafter.loss:.4g} mm; "
    f"diverged {bafter.diverged.sum()} of {bafter.diverged.size} samples"
)

# %% [markdown]
# ## Summary

# %%
rows = [
    ("paper's gains", before.loss, bound_mm(cfg.gains), int(before.diverged.sum())),
    ("tuned on the simulated loss", after.loss, bound_mm(res.gains), int(after.diverged.sum())),
    ("tuned on the bound", bafter.loss, bound_mm(bres.gains), int(bafter.diverged.sum())),
]
print(f"{'gains':<30} {'held-out loss (mm)':>19} {'bound (mm)':>11} {'diverged':>9}")
for name, loss, b, d in rows:
    print(f"{name:<30} {loss:19.4g} {b:11.3g} {d:>6}/{held.size}")

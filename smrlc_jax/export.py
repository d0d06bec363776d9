"""The SMRLC controller of a config, for a real controller: gains, learning tables, learned
coefficients and feedforward as JSON or CSV, and the controller itself as C99 (``docs/export.md``).

The tables are those the simulator runs (``control.learning.tables`` and ``layout``): the
banded layout of the learning law (n_blocks blocks of R learning steps; block j touches the
B_w coefficients starting at node start_j, with the update weights u_loc[r] and the synthesis
weights w_loc[r] of its step r), or the dense one (one block, every coefficient). The C step
is ``smrlc_jax.step.step`` for the SMRLC controller, operation for operation in the same order
(so that double precision reproduces the simulator's torques to rounding).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from smrlc_jax.control.learning import tables

C_TYPES = ("double", "float")
FORMATS = ("json", "csv", "c")


class ExportError(ValueError):
    """What keeps a config from being exported (the message says what to change)."""


def not_smrlc(controller: str) -> str:
    return (
        f"controller = {controller!r}: the exporter writes the SMRLC controller (Eq. 20 and its "
        "learning law); set [experiment].controller = 'smrlc'"
    )


def controller_tables(cfg, *, learned: bool = True, provenance: dict | None = None) -> dict:
    """Everything the controller needs, as plain numbers (float64 lists).

    learned: the coefficients after the config's periods of simulation (its plant, disturbance
    and seed), else zeros. Raises ``ExportError`` for a controller other than SMRLC, or a
    simulation that diverged."""
    exp = cfg.experiment
    if exp.controller != "smrlc":
        raise ExportError(not_smrlc(exp.controller))
    n = exp.plant.n_dof
    law = exp.learning
    U, W = tables(law, exp.T, exp.dt, exp.a)
    lay = exp.learning_layout()
    n_tau, M = U.shape
    start = [int((j * lay.shift - lay.h) % M) for j in range(lay.n_blocks)]
    coeffs = np.zeros((M, n))
    if learned:
        coeffs, diverged = _learned(cfg)
        if diverged:
            raise ExportError(
                f"the simulation of {exp.periods} periods diverged: nothing learned to export; "
                "change the gains, or export with --zero-coefficients"
            )
    # the feedforward over one period at the control rate from these coefficients (held a steps)
    w_bar = W @ coeffs  # (n_tau, n)
    w_d = np.repeat(w_bar, exp.a, axis=0)
    g = cfg.gains
    lp_alpha = float(1.0 - np.exp(-2 * np.pi * law.lowpass_hz * exp.a * exp.dt))
    return {
        "n": n,
        "joint_names": list(exp.plant.joint_names),
        "joint_units": list(exp.plant.joint_units),
        "dt": exp.dt,
        "a": exp.a,
        "T": exp.T,
        "steps_per_period": exp.steps_per_period,
        "delay": bool(exp.delay),
        "reaching": exp.reaching,
        "torque_limit": None if exp.torque_limit is None else list(map(float, exp.torque_limit)),
        "gains": {k: np.asarray(getattr(g, k), np.float64).tolist() for k in g._fields},
        "learning": {
            "law": law.law,
            "N": int(law.N),
            "M": int(M),
            "n_tau": int(n_tau),
            "kernel_slope": float(law.kernel_slope),
            "leakage_decay": float(np.exp(-law.leakage * exp.a * exp.dt)),
            "leakage": float(law.leakage),
            "projection": float(law.projection),
            "dead_zone": float(law.dead_zone),
            "lowpass_alpha": lp_alpha if law.lowpass_hz > 0 else None,
            "nodes_s": (np.arange(M) * (exp.T / M)).tolist() if law.law == "nodal" else None,
        },
        "layout": {
            "banded": bool(lay.banded),
            "R": int(lay.R),
            "n_blocks": int(lay.n_blocks),
            "B": int(lay.B),
            "start": start,
            "u_loc": np.asarray(lay.u_loc, np.float64).tolist(),
            "w_loc": np.asarray(lay.w_loc, np.float64).tolist(),
        },
        "coefficients": {"learned": learned, "values": coeffs.tolist()},  # (M, n)
        "feedforward": w_d.tolist(),  # (S, n)
        "provenance": provenance or {},
    }


def _learned(cfg):
    import jax

    from smrlc_jax.sim import simulate_jit

    exp = cfg.experiment
    res = simulate_jit(
        exp, cfg.gains, cfg.plant_params, cfg.nominal_params, cfg.disturbance,
        jax.random.key(cfg.seed),
    )  # fmt: skip
    return np.asarray(res.coeffs, np.float64), bool(res.diverged)


def plant_hash(cfg) -> str:
    """SHA-256 of the plant's name and parameters (what the coefficients were learned on)."""
    import jax

    leaves = [
        np.asarray(x, np.float64).tolist() for x in jax.tree_util.tree_leaves(cfg.plant_params)
    ]
    text = json.dumps({"plant": cfg.experiment.plant.name, "params": leaves}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


# --- writers -------------------------------------------------------------------------------


def write_json(tab: dict, out: Path) -> list[Path]:
    path = out / "controller.json"
    path.write_text(json.dumps(tab, indent=1))
    return [path]


def _csv(path: Path, header: list[str], rows, prov: str) -> Path:
    lines = [f"# {prov}", ",".join(header)]
    lines += [",".join(repr(float(x)) for x in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_csv(tab: dict, out: Path) -> list[Path]:
    prov = "smrlc export: " + json.dumps(tab["provenance"], sort_keys=True)
    names = tab["joint_names"]
    g = tab["gains"]
    gains_rows = [[g[k][j] for k in g] for j in range(tab["n"])]
    lay = tab["layout"]
    files = [
        _csv(out / "gains.csv", list(g), gains_rows, prov + f" | rows: joints {names}"),
        _csv(
            out / "u_loc.csv",
            [f"b{b}" for b in range(lay["B"])],
            lay["u_loc"],
            prov + " | update weights, row r: learning step r of a block",
        ),  # fmt: skip
        _csv(
            out / "w_loc.csv",
            [f"b{b}" for b in range(lay["B"])],
            lay["w_loc"],
            prov + " | synthesis weights, row r: learning step r of a block",
        ),  # fmt: skip
        _csv(
            out / "block_start.csv",
            ["start"],
            [[s] for s in lay["start"]],
            prov + " | first coefficient of block j's band",
        ),  # fmt: skip
        _csv(
            out / "coefficients.csv",
            names,
            tab["coefficients"]["values"],
            prov + " | row i: coefficient i per joint",
        ),  # fmt: skip
        _csv(
            out / "feedforward.csv",
            names,
            tab["feedforward"],
            prov + f" | row k: w_d at t = k·{tab['dt']} s over one period",
        ),  # fmt: skip
    ]
    scalars = {k: tab[k] for k in ("n", "dt", "a", "T", "steps_per_period", "delay", "reaching",
                                   "torque_limit")}  # fmt: skip
    scalars.update({f"learning.{k}": v for k, v in tab["learning"].items() if k != "nodes_s"})
    scalars.update({f"layout.{k}": lay[k] for k in ("banded", "R", "n_blocks", "B")})
    meta = out / "controller_meta.json"
    meta.write_text(json.dumps({"scalars": scalars, "provenance": tab["provenance"]}, indent=1))
    return files + [meta]


def _c_array(values, fmt) -> str:
    """A C initializer: {a, b} for a vector, {{..},\n {..}} for a matrix (one row a line)."""
    a = np.asarray(values, np.float64)
    if a.ndim <= 1:
        return "{" + ", ".join(fmt(x) for x in a.ravel()) + "}"
    return "{\n    " + ",\n    ".join(_c_array(row, fmt) for row in a) + "}"


def write_c(tab: dict, out: Path, c_type: str = "double") -> list[Path]:
    """``smrlc_controller.h`` and ``smrlc_controller.c`` (C99, libm only)."""
    if c_type not in C_TYPES:
        raise ExportError(f"--c-type {c_type!r}; allowed: {list(C_TYPES)}")
    if c_type == "double":
        lit = lambda x: repr(float(x))
    else:  # the float32 value, written exactly
        lit = lambda x: repr(float(np.float32(x))) + "f"
    n, lay, law = tab["n"], tab["layout"], tab["learning"]
    M, R, NB, BW = law["M"], lay["R"], lay["n_blocks"], lay["B"]
    g = tab["gains"]
    prov = json.dumps(tab["provenance"], sort_keys=True).replace("*/", "* /")
    lim = tab["torque_limit"]
    header = f"""/* smrlc_controller.h: the SMRLC controller exported by `smrlc export`.
 * {prov}
 *
 * Calling contract
 * - Call smrlc_init once, then smrlc_step once every dt = {tab["dt"]!r} s, in real time, from
 *   the first sample of the periodic task on (t = 0 at the first call; period T = {tab["T"]!r} s,
 *   {tab["steps_per_period"]} steps).
 * - q_meas: measured joint positions, q_des: the reference at this sample, in the joint units
 *   {tab["joint_units"]} (joints {tab["joint_names"]}).
 * - u_out: the torque (N·m or N) to apply now. {"With the one-sample delay it is the command of the previous call (the first call gives 0)." if tab["delay"] else "No delay: the command of this call."}
 * - The caller owns the state (one smrlc_state per robot) and the arrays; nothing is
 *   allocated; the learning update runs every a = {tab["a"]} calls inside smrlc_step.
 */
#ifndef SMRLC_CONTROLLER_H
#define SMRLC_CONTROLLER_H

#define SMRLC_N {n}
#define SMRLC_M {M}

typedef {c_type} smrlc_real;

typedef struct {{
    smrlc_real e_prev[SMRLC_N];  /* e(k-1) */
    smrlc_real xi[SMRLC_N];      /* integral of e */
    smrlc_real u_prev[SMRLC_N];  /* the command of the previous call */
    smrlc_real S_acc[SMRLC_N];   /* integral of s since the last learning instant */
    smrlc_real w_hat[SMRLC_N];   /* the held feedforward */
    smrlc_real C[SMRLC_M][SMRLC_N];  /* learned coefficients */
    long k;                      /* calls so far */
}} smrlc_state;

/* Zeros, and the coefficients learned in simulation ({"learned" if tab["coefficients"]["learned"] else "zeros"}). */
void smrlc_init(smrlc_state *st);
/* Start from zero coefficients instead. */
void smrlc_init_zero(smrlc_state *st);
void smrlc_step(smrlc_state *st, const smrlc_real q_meas[SMRLC_N],
                const smrlc_real q_des[SMRLC_N], smrlc_real u_out[SMRLC_N]);
/* sizeof(smrlc_state), for callers through a foreign-function interface. */
unsigned long smrlc_state_size(void);

#endif
"""
    reach = (
        "Q[i] * sgn(s[i])"
        if tab["reaching"] == "sign"
        else "(Q[i] * s[i]) / (fabs(s[i]) + DELTA[i])"
    )
    delta_line = (
        f"static const smrlc_real DELTA[SMRLC_N] = {_c_array(g['delta'], lit)};\n"
        if tab["reaching"] == "boundary"
        else ""
    )
    body = f"""/* smrlc_controller.c: see smrlc_controller.h. {prov} */
#include <math.h>
#include <string.h>
#include "smrlc_controller.h"

#define R_STEPS {R}
#define N_BLOCKS {NB}
#define BAND {BW}
#define A_STEPS {tab["a"]}
#define N_TAU {law["n_tau"]}

static const smrlc_real DT = {lit(tab["dt"])};
static const smrlc_real LAMBDA[SMRLC_N] = {_c_array(g["Lambda"], lit)};
static const smrlc_real GAMMA[SMRLC_N] = {_c_array(g["Gamma"], lit)};
static const smrlc_real K[SMRLC_N] = {_c_array(g["K"], lit)};
static const smrlc_real Q[SMRLC_N] = {_c_array(g["Q"], lit)};
static const smrlc_real K_L[SMRLC_N] = {_c_array(g["K_L"], lit)};
{delta_line}static const int HAS_LIMIT = {0 if lim is None else 1};
static const smrlc_real U_MAX[SMRLC_N] = {_c_array(lim if lim is not None else [0.0] * n, lit)};
static const int DELAY = {1 if tab["delay"] else 0};
static const smrlc_real DECAY = {lit(law["leakage_decay"])};
static const smrlc_real DECAY_R = {lit(law["leakage_decay"] ** R)};
static const int LEAK = {1 if law["leakage"] > 0 else 0};
static const smrlc_real PROJ = {lit(law["projection"])};
static const smrlc_real DEAD = {lit(law["dead_zone"])};
static const int LOWPASS = {0 if law["lowpass_alpha"] is None else 1};
static const smrlc_real ALPHA = {lit(law["lowpass_alpha"] or 0.0)};
static const int START[N_BLOCKS] = {{{", ".join(str(s) for s in lay["start"])}}};
static const smrlc_real U_LOC[R_STEPS][BAND] = {_c_array(lay["u_loc"], lit)};
static const smrlc_real W_LOC[R_STEPS][BAND] = {_c_array(lay["w_loc"], lit)};
static const smrlc_real C0[SMRLC_M][SMRLC_N] = {_c_array(tab["coefficients"]["values"], lit)};

static smrlc_real sgn(smrlc_real x) {{ return (x > 0) - (x < 0); }}
static smrlc_real nanmax(smrlc_real a, smrlc_real b) {{ return (a >= b || a != a) ? a : b; }}
static smrlc_real nanmin(smrlc_real a, smrlc_real b) {{ return (a <= b || a != a) ? a : b; }}

void smrlc_init_zero(smrlc_state *st) {{ memset(st, 0, sizeof *st); }}

unsigned long smrlc_state_size(void) {{ return (unsigned long)sizeof(smrlc_state); }}

void smrlc_init(smrlc_state *st) {{
    smrlc_init_zero(st);
    memcpy(st->C, C0, sizeof st->C);
}}

void smrlc_step(smrlc_state *st, const smrlc_real q_meas[SMRLC_N],
                const smrlc_real q_des[SMRLC_N], smrlc_real u_out[SMRLC_N]) {{
    smrlc_real s[SMRLC_N], e[SMRLC_N];
    int i, b;
    for (i = 0; i < SMRLC_N; i++) {{
        e[i] = q_meas[i] - q_des[i];
        if (st->k == 0) st->e_prev[i] = e[i];  /* the first difference is zero */
        st->xi[i] = st->xi[i] + e[i] * DT;
        s[i] = ((e[i] - st->e_prev[i]) / DT + LAMBDA[i] * e[i]) + GAMMA[i] * st->xi[i];
        {{
            smrlc_real sig = s[i];
            if (DEAD > 0) sig = sgn(s[i]) * nanmax(fabs(s[i]) - DEAD, 0);
            st->S_acc[i] = st->S_acc[i] + sig * DT;
        }}
    }}
    if (st->k % A_STEPS == 0) {{  /* a learning instant (Eq. 45) */
        long kb = (st->k / A_STEPS) % N_TAU;
        int j = (int)(kb / R_STEPS), r = (int)(kb % R_STEPS);
        for (i = 0; i < SMRLC_N; i++) {{
            smrlc_real w_new = 0;
            for (b = 0; b < BAND; b++) {{
                int node = START[j] + b;
                smrlc_real c;
                if (node >= SMRLC_M) node -= SMRLC_M;
                c = st->C[node][i];
                if (LEAK) c = c * DECAY;
                c = c - (K_L[i] * U_LOC[r][b]) * st->S_acc[i];
                if (PROJ > 0) c = nanmin(nanmax(c, -PROJ), PROJ);
                st->C[node][i] = c;
                w_new = (b == 0) ? W_LOC[r][b] * c : w_new + W_LOC[r][b] * c;
            }}
            st->w_hat[i] = LOWPASS ? st->w_hat[i] + ALPHA * (w_new - st->w_hat[i]) : w_new;
            st->S_acc[i] = 0;
        }}
        if (LEAK && N_BLOCKS > 1 && r == R_STEPS - 1) {{  /* outside the band: decay as it did */
            for (b = BAND; b < SMRLC_M; b++) {{
                int node = START[j] + b;
                if (node >= SMRLC_M) node -= SMRLC_M;
                for (i = 0; i < SMRLC_N; i++) st->C[node][i] = st->C[node][i] * DECAY_R;
            }}
        }}
    }}
    for (i = 0; i < SMRLC_N; i++) {{
        smrlc_real u = (st->w_hat[i] - {reach}) - K[i] * s[i];
        if (HAS_LIMIT) u = nanmin(nanmax(u, -U_MAX[i]), U_MAX[i]);
        u_out[i] = DELAY ? st->u_prev[i] : u;
        st->u_prev[i] = u;
        st->e_prev[i] = e[i];
    }}
    st->k = st->k + 1;
}}
"""
    h, c = out / "smrlc_controller.h", out / "smrlc_controller.c"
    h.write_text(header)
    c.write_text(body)
    return [h, c]

"""The closed loop of ``smrlc_jax.sim.simulate`` as one fused Pallas kernel (issue 8, GPU).

One program of the kernel owns a block of ``block_size`` rollouts (a power of two) and keeps
their whole state in registers for every time step: the plant and controller state, the running
metrics and the held feedforward, each joint as its own (block_size,) array (Triton values must
have power-of-two shapes, and the joint axis, 3, is not one). Time is ``lax.fori_loop``s inside
the kernel: periods → blocks of R learning steps → learning steps, with the a inner steps and the
integrator substeps written out in between, as ``simulate`` does with ``loop='unrolled'``.

What leaves the registers:
- the learned coefficients: an output of shape (n·M, B) (row j·M + i holds Ĉ_i of joint j for
  every rollout, contiguous over the block), read and written only at learning instants and only
  inside the band of the learning law (the rows of ``Experiment.learning_layout()``: the band's
  first node per block of R learning steps and the weights U, W of each step are small host
  tables that the kernel reads with dynamic scalar indices);
- the reference (q_d, q̇_d, q̈_d and the end effector's reference position per Δt step, shared by
  the batch): read as scalars per step;
- the per-period metrics: stored once per period.

The algorithm is ``docs/closed_loop.md`` step for step, and the arithmetic is written in the
order ``simulate`` evaluates it (so that float64 runs agree to rounding and float32 runs to the
FMA contractions that each compiler chooses). ``fast_math=True`` trades that for speed: the
divisions by Δt, by the friction speed v_s and by the constant masses become multiplications
by reciprocals.

Backends: Triton on a GPU (``pl.pallas_call``), Pallas' interpret mode elsewhere (CPU tests).
Written against jax 0.10.2 (CPU, interpret mode) for jax 0.11.2 on the GPU machines; it uses
only ``pl.pallas_call`` with a 1-D grid, ``pl.BlockSpec``, ref loads and stores with static or
dynamic scalar indices, ``lax.fori_loop`` with static trip counts, elementwise math and
``jnp.where``, and ``jax.experimental.pallas.triton.CompilerParams``.

``check_supported`` names what is not here (other plants, disturbances, traces, ...).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from smrlc_jax import trajectory as traj
from smrlc_jax.control.learning import tables as learning_tables
from smrlc_jax.disturbance import Disturbance
from smrlc_jax.gains import GAIN_NAMES, Gains
from smrlc_jax.plants.rtz import RTZParams
from smrlc_jax.sim import Experiment, Metrics, SimResult

N = 3  # joints of the R-θ-Z plant
TANH_IMPLS = ("native", "exp", "approx")
"""``native``: jnp.tanh (Triton: libdevice tanhf); ``exp``: tanh from one exp (a fallback if
the native one fails to lower); ``approx``: the PTX tanh.approx.f32 instruction (GPU only,
float32, ~5e-4 relative error: faster, not the reference's numerics)."""

_VECTOR_FIELDS = ("b", "Fc")
_MET_ROWS = 16  # max|e| (3), Σe² (3), Σs² (3), max|u| (3), max ee error (1); padded to 2^k
_FIN_ROWS = 8  # final q (3) and q̇ (3), padded to 2^k


class FusedOptions(NamedTuple):
    """Static options of the kernel (hashable)."""

    block_size: int = 128
    num_warps: int | None = None  # None: block_size // 32, between 1 and 8
    interpret: bool = False
    tanh: str = "native"
    fast_math: bool = False
    band_unroll: int = 0  # bands of at most this many coefficients are written out, else a loop
    debug: bool = False  # pallas_call(debug=True): print the kernel jaxpr and the Triton IR


def _is_empty_disturbance(d: Disturbance | None) -> bool:
    return d is None or all(v is None for v in d)


def check_supported(
    exp: Experiment,
    disturbance: Disturbance | None = None,
    *,
    block_size: int = 128,
    tanh: str = "native",
) -> None:
    """Raise ``ValueError`` naming every option the fused kernel does not support (no compute).

    Supported: the closed-form R-θ-Z plant ('rtz'); controllers pd, smc (literal and normalized
    scaling) and smrlc; reaching sign and boundary; delay on or off; every learning law (nodal,
    messner, direct hat or Fourier; banded or dense) with the robust options (leakage, dead zone,
    projection, low-pass); semi-implicit Euler and RK4 with any substeps; torque limits; any
    number of periods; float32, and float64 (slow on a GPU; for interpret-mode tests).
    Not supported: other plants, disturbances and sensor models, traces, remat.
    """
    problems = []
    if exp.plant.name != "rtz":
        problems.append(
            f"plant = {exp.plant.name!r}: the fused kernel has only the closed-form R-θ-Z plant "
            "('rtz'); use smrlc_jax.sim.simulate"
        )
    if exp.trace:
        problems.append("trace = True: the fused kernel returns per-period metrics only")
    if exp.remat:
        problems.append("remat = True: the fused kernel is forward-only (no gradients)")
    if not _is_empty_disturbance(disturbance):
        on = [k for k, v in disturbance._asdict().items() if v is not None]
        problems.append(f"disturbance {on}: the fused kernel has no disturbance or sensor model")
    if not (isinstance(block_size, int) and block_size >= 1 and block_size & (block_size - 1) == 0):
        problems.append(f"block_size = {block_size!r} must be a power of two ≥ 1")
    if tanh not in TANH_IMPLS:
        problems.append(f"tanh = {tanh!r}; allowed: {list(TANH_IMPLS)}")
    if problems:
        raise ValueError("not supported by the fused kernel: " + "; ".join(problems))


# --- host-side tables ----------------------------------------------------------------------


class _Tables(NamedTuple):
    ref: np.ndarray  # (S, 12): q_d, q̇_d, q̈_d, p_d (end-effector reference position)
    start: np.ndarray  # (n_blocks,) int32: first node of the band in each block of R steps
    uw: np.ndarray  # (R, Bw): update weights U[k̄, band] of step r of a block
    ww: np.ndarray  # (R, Bw): synthesis weights W[k̄, band]
    R: int
    n_blocks: int
    Bw: int  # band width (coefficients per joint touched per learning step)
    M: int  # coefficients per joint


def _tables(exp: Experiment, dtype) -> _Tables:
    ref = traj.reference(exp.path, exp.plant, exp.dt)
    fk = exp.plant.forward_kinematics
    with jax.enable_x64(True), jax.ensure_compile_time_eval():
        p_d = np.asarray(jax.vmap(fk)(jnp.asarray(ref.q)))
    reftab = np.concatenate([ref.q, ref.qd, ref.qdd, p_d], axis=1).astype(dtype)
    lay = exp.learning_layout()
    M = (
        learning_tables(exp.learning, exp.T, exp.dt, exp.a)[0].shape[1]
        if exp.controller == "smrlc"
        else 1
    )
    start = np.asarray([(j * lay.shift - lay.h) % M for j in range(lay.n_blocks)], dtype=np.int32)
    return _Tables(
        ref=reftab,
        start=start,
        uw=np.asarray(lay.u_loc, dtype),
        ww=np.asarray(lay.w_loc, dtype),
        R=lay.R,
        n_blocks=lay.n_blocks,
        Bw=lay.B,
        M=M,
    )


def _batch_size(*trees) -> int:
    """The batch B: the leading axis of any leaf that has one more axis than its unbatched form."""
    sizes = set()
    for tree, vector_fields in trees:
        if tree is None:
            continue
        for f, x in tree._asdict().items():
            base = 1 if f in vector_fields else 0
            if jnp.ndim(x) == base + 1:
                sizes.add(int(jnp.shape(x)[0]))
    if len(sizes) > 1:
        raise ValueError(f"batched inputs disagree on the batch size: {sorted(sizes)}")
    return sizes.pop() if sizes else 1


def _pack(gains, plant_params, nominal_params, B, dtype):
    """Split the inputs into per-rollout rows and shared scalars.

    Returns (batched (k, B), shared (m,), where) with where[(group, field, joint)] =
    ('b', row) or ('s', index); joint is None for scalar plant fields. The kernel loads a
    batched row as a (block_size,) array and a shared value as a scalar: only what varies over
    the batch costs a vector load (and Triton compile time) per program.
    """
    rows, shared, where = [], [], {}
    groups = [("gain", gains, GAIN_NAMES), ("plant", plant_params, _VECTOR_FIELDS)]
    if nominal_params is not None:
        groups.append(("nominal", nominal_params, _VECTOR_FIELDS))
    for group, tree, vector_fields in groups:
        for f, x in tree._asdict().items():
            x = jnp.asarray(x, dtype)
            want = (N,) if f in vector_fields else ()
            joints = list(range(N)) if want else [None]
            if x.shape == want:
                for c, j in enumerate(joints):
                    where[(group, f, j)] = ("s", len(shared))
                    shared.append(x.reshape(-1)[c])
            elif x.shape == (B,) + want:
                for c, j in enumerate(joints):
                    where[(group, f, j)] = ("b", len(rows))
                    rows.append(x.reshape(B, -1)[:, c])
            else:
                raise ValueError(
                    f"{group}.{f} has shape {x.shape}; give {want} (shared) or {(B,) + want} "
                    "(batched)"
                )
    if nominal_params is None:  # a perfect model: the nominal values are the true ones
        for (group, f, j), loc in list(where.items()):
            if group == "plant":
                where[("nominal", f, j)] = loc
    batched = jnp.stack(rows) if rows else jnp.zeros((1, B), dtype)
    shared = jnp.stack(shared) if shared else jnp.zeros((1,), dtype)
    return batched, shared, where


# --- the kernel ------------------------------------------------------------------------------


def _nanmax(a, b):
    """max(a, b) that propagates NaN like XLA's (Triton's maxnumf drops it)."""
    return jnp.where((a >= b) | (a != a), a, b)


def _make_tanh(impl: str):
    if impl == "native":
        return jnp.tanh
    if impl == "exp":

        def tanh(x):
            t = jnp.exp(-2.0 * jnp.abs(x))
            y = (1.0 - t) / (1.0 + t)
            return jnp.where(x < 0, -y, y)

        return tanh
    if impl == "approx":
        from jax.experimental.pallas import triton as pltriton

        return pltriton.approx_tanh
    raise ValueError(f"tanh = {impl!r}; allowed: {list(TANH_IMPLS)}")


class _PlantConsts(NamedTuple):
    """The plant's constants: each a (BS,) array where it varies over the batch, else a scalar
    (b and Fc: lists of 3)."""

    m34: object
    I12: object
    mz: object
    M4g: object
    b: list
    Fc: list
    v_s: object
    inv_vs: object
    inv_m34: object
    inv_mz: object


def _kernel_fn(exp: Experiment, tabs: _Tables, opt: FusedOptions, dtype, where: dict):
    """The kernel body for one block of rollouts (closure over the static structure)."""
    BS = opt.block_size
    a, dt, P = exp.a, exp.dt, exp.periods
    R, nb, Bw, M = tabs.R, tabs.n_blocks, tabs.Bw, tabs.M
    ctrl, reaching, scaling = exp.controller, exp.reaching, exp.smc_scaling
    learn = ctrl == "smrlc"
    law = exp.learning
    decay = float(np.exp(-law.leakage * a * dt))
    lp_alpha = float(1.0 - np.exp(-2 * np.pi * law.lowpass_hz * a * dt))
    u_max = None if exp.torque_limit is None else [float(x) for x in exp.torque_limit]
    h = dt / exp.substeps
    fast = opt.fast_math
    inv_dt = 1.0 / dt
    tanh = _make_tanh(opt.tanh)
    i32 = jnp.int32

    def zeros():
        return jnp.zeros((BS,), dtype)

    def tile(xs, height):
        """A (height, BS) array with xs[m] in row m: one 2-D store instead of len(xs) row
        stores (every memory access costs Triton's coalescing pass a walk over the kernel)."""
        rows = jax.lax.broadcasted_iota(jnp.int32, (height, BS), 0)
        t = jnp.zeros((height, BS), dtype)
        for m, x in enumerate(xs):
            t = jnp.where(rows == m, jnp.broadcast_to(x[None, :], (height, BS)), t)
        return t

    def consts(val, group):
        def ld(name):
            if name in _VECTOR_FIELDS:
                return [val(group, name, j) for j in range(N)]
            return val(group, name, None)

        I1, I2, M3, M4, g, mze, b, Fc, v_s = (ld(f) for f in RTZParams._fields)
        m34 = M3 + M4
        mz = M4 + mze
        return _PlantConsts(
            m34=m34,
            I12=I1 + I2,
            mz=mz,
            M4g=M4 * g,
            b=b,
            Fc=Fc,
            v_s=v_s,
            inv_vs=(1.0 / v_s) if fast else None,
            inv_m34=(1.0 / m34) if fast else None,
            inv_mz=(1.0 / mz) if fast else None,
        )

    def bias(pc, q, qd):
        """C(q, q̇)q̇ + G(q) of the R-θ-Z plant, per joint (the order of RTZ.coriolis/matvec)."""
        m34R = pc.m34 * q[1]
        b0 = (m34R * qd[1]) * qd[0] + (m34R * qd[0]) * qd[1]
        b1 = -((m34R * qd[0]) * qd[0])
        return [b0, b1, pc.M4g]

    def friction(pc, qd):
        if fast:
            return [pc.b[j] * qd[j] + pc.Fc[j] * tanh(qd[j] * pc.inv_vs) for j in range(N)]
        return [pc.b[j] * qd[j] + pc.Fc[j] * tanh(qd[j] / pc.v_s) for j in range(N)]

    def mass_diag(pc, q):
        return [pc.I12 + pc.m34 * (q[1] * q[1]), pc.m34, pc.mz]

    def accel(pc, q, qd, u):
        bi, fr = bias(pc, q, qd), friction(pc, qd)
        rhs = [(u[j] - bi[j]) - fr[j] for j in range(N)]
        d0 = mass_diag(pc, q)[0]
        if fast:
            return [rhs[0] / d0, rhs[1] * pc.inv_m34, rhs[2] * pc.inv_mz]
        return [rhs[0] / d0, rhs[1] / pc.m34, rhs[2] / pc.mz]

    def plant_step(pc, q, qd, u):
        def axpy(x, c, y):  # x + c·y per joint (c a Python float)
            return [x[j] + c * y[j] for j in range(N)]

        for _ in range(exp.substeps):
            if exp.integrator == "semi_implicit_euler":
                qdd = accel(pc, q, qd, u)
                qd = axpy(qd, h, qdd)
                q = axpy(q, h, qd)
            else:  # rk4, as smrlc_jax.plants.integrate.step
                k1q, k1v = qd, accel(pc, q, qd, u)
                k2q = axpy(qd, 0.5 * h, k1v)
                k2v = accel(pc, axpy(q, 0.5 * h, k1q), axpy(qd, 0.5 * h, k1v), u)
                k3q = axpy(qd, 0.5 * h, k2v)
                k3v = accel(pc, axpy(q, 0.5 * h, k2q), axpy(qd, 0.5 * h, k2v), u)
                k4q = axpy(qd, h, k3v)
                k4v = accel(pc, axpy(q, h, k3q), axpy(qd, h, k3v), u)
                q = [q[j] + (h / 6) * (k1q[j] + 2 * k2q[j] + 2 * k3q[j] + k4q[j]) for j in range(N)]
                qd = [
                    qd[j] + (h / 6) * (k1v[j] + 2 * k2v[j] + 2 * k3v[j] + k4v[j]) for j in range(N)
                ]
        return q, qd

    def reach(gn, s, j):
        if reaching == "sign":
            return gn["Q"][j] * jnp.sign(s)
        return gn["Q"][j] * s / (jnp.abs(s) + gn["delta"][j])

    def kernel(
        par_ref, sh_ref, ref_ref, start_ref, uw_ref, ww_ref, c0_ref, met_ref, coef_ref, fin_ref
    ):
        def val(group, name, j):  # a per-rollout row (BS,) or a shared scalar
            kind, i = where[(group, name, j)]
            return par_ref[i, :] if kind == "b" else sh_ref[i]

        gn = {g: [val("gain", g, j) for j in range(N)] for g in GAIN_NAMES}
        pc = consts(val, "plant")
        nc = consts(val, "nominal") if ctrl == "smc" else None

        # Coefficients start from the given ones (zeros by default).
        if learn:

            def init_row(row, carry):
                coef_ref[row, :] = c0_ref[row, :]
                return carry

            jax.lax.fori_loop(i32(0), i32(N * M), init_row, i32(0))

        def update_coeff(row, u_b, w_b, S_acc, j, w_new):
            c = coef_ref[row, :]
            if law.leakage > 0:
                c = c * decay
            c = c - (gn["K_L"][j] * u_b) * S_acc[j]
            if law.projection > 0:
                c = jnp.minimum(jnp.maximum(c, -law.projection), law.projection)
            coef_ref[row, :] = c
            term = w_b * c
            return term if w_new is None else w_new + term

        def node_at(start, b):
            node = start + b
            return jnp.where(node >= M, node - M, node)

        def learning_update(S_acc, start, r):
            """Ĉ ← Ĉ − K_L U S over the band; returns ŵ_new = Σ_band W Ĉ per joint."""
            if Bw <= opt.band_unroll:
                w_new = [None] * N
                for b in range(Bw):
                    node = node_at(start, i32(b))
                    u_b, w_b = uw_ref[r, b], ww_ref[r, b]
                    for j in range(N):
                        w_new[j] = update_coeff(j * M + node, u_b, w_b, S_acc, j, w_new[j])
                return w_new

            def band(b, w_new):
                node = node_at(start, b)
                u_b, w_b = uw_ref[r, b], ww_ref[r, b]
                return [update_coeff(j * M + node, u_b, w_b, S_acc, j, w_new[j]) for j in range(N)]

            return jax.lax.fori_loop(i32(0), i32(Bw), band, [zeros() for _ in range(N)])

        def inner(st, acc, k, learn_now, start, r):
            q, qd, e_prev, xi, u_prev, S_acc, w_hat = st
            max_e, se2, ss2, max_u, max_ee = acc
            q_d = [ref_ref[k, j] for j in range(N)]
            p_d = [ref_ref[k, 9 + j] for j in range(N)]
            qm = q
            e = [qm[j] - q_d[j] for j in range(N)]
            xi = [xi[j] + e[j] * dt for j in range(N)]
            if fast:
                e_dot = [(e[j] - e_prev[j]) * inv_dt for j in range(N)]
            else:
                e_dot = [(e[j] - e_prev[j]) / dt for j in range(N)]
            s = [e_dot[j] + gn["Lambda"][j] * e[j] + gn["Gamma"][j] * xi[j] for j in range(N)]
            if law.dead_zone > 0:
                s_learn = [
                    jnp.sign(s[j]) * jnp.maximum(jnp.abs(s[j]) - law.dead_zone, 0.0)
                    for j in range(N)
                ]
            else:
                s_learn = s
            S_acc = [S_acc[j] + s_learn[j] * dt for j in range(N)]
            if learn_now:
                w_new = learning_update(S_acc, start, r)
                if law.lowpass_hz > 0:
                    w_hat = [w_hat[j] + lp_alpha * (w_new[j] - w_hat[j]) for j in range(N)]
                else:
                    w_hat = w_new
                S_acc = [zeros() for _ in range(N)]
            if ctrl == "pd":
                u_cmd = [-gn["K"][j] * (e_dot[j] + gn["Lambda"][j] * e[j]) for j in range(N)]
            elif ctrl == "smc":
                qd_d = [ref_ref[k, 3 + j] for j in range(N)]
                qdd_d = [ref_ref[k, 6 + j] for j in range(N)]
                qd_m = [qd_d[j] + e_dot[j] for j in range(N)]
                rch = [reach(gn, s[j], j) + gn["K"][j] * s[j] for j in range(N)]
                acc_d = [
                    -gn["Lambda"][j] * e_dot[j] - gn["Gamma"][j] * e[j] + qdd_d[j] for j in range(N)
                ]
                Mh = mass_diag(nc, qm)
                bi, fr = bias(nc, qm, qd_m), friction(nc, qd_m)
                comp = [bi[j] + fr[j] for j in range(N)]
                if scaling == "literal":
                    u_cmd = [Mh[j] * (acc_d[j] - rch[j]) + comp[j] for j in range(N)]
                else:
                    u_cmd = [Mh[j] * acc_d[j] - rch[j] + comp[j] for j in range(N)]
            else:
                u_cmd = [w_hat[j] - reach(gn, s[j], j) - gn["K"][j] * s[j] for j in range(N)]
            if u_max is not None:
                u_cmd = [jnp.minimum(jnp.maximum(u_cmd[j], -u_max[j]), u_max[j]) for j in range(N)]
            u = u_prev if exp.delay else u_cmd
            fk = [qm[1] * jnp.cos(qm[0]), qm[1] * jnp.sin(qm[0]), qm[2]]
            d = [fk[j] - p_d[j] for j in range(N)]
            ee = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            acc = (
                [_nanmax(max_e[j], jnp.abs(e[j])) for j in range(N)],
                [se2[j] + e[j] * e[j] for j in range(N)],
                [ss2[j] + s[j] * s[j] for j in range(N)],
                [_nanmax(max_u[j], jnp.abs(u[j])) for j in range(N)],
                _nanmax(max_ee, ee),
            )
            q_new, qd_new = plant_step(pc, q, qd, u)
            st = (q_new, qd_new, e, xi, u_cmd, S_acc, w_hat)
            return st, acc

        def leak_outside_band(start):
            """The coefficients outside this block's band decay as the band did (decay**R)."""

            def body(b, carry):
                node = node_at(start, b)
                for j in range(N):
                    coef_ref[j * M + node, :] = coef_ref[j * M + node, :] * (decay**R)
                return carry

            jax.lax.fori_loop(i32(Bw), i32(M), body, i32(0))

        def period(p, st):
            acc = (
                [zeros() for _ in range(N)],
                [zeros() for _ in range(N)],
                [zeros() for _ in range(N)],
                [zeros() for _ in range(N)],
                zeros(),
            )

            def block(jb, carry):
                start = start_ref[jb]

                def lstep(r, carry):
                    st, acc = carry
                    k0 = (jb * R + r) * a
                    for i in range(a):
                        st, acc = inner(st, acc, k0 + i, learn and i == 0, start, r)
                    return st, acc

                carry = jax.lax.fori_loop(i32(0), i32(R), lstep, carry)
                if learn and law.leakage > 0 and M > Bw:
                    leak_outside_band(start)
                return carry

            st, acc = jax.lax.fori_loop(i32(0), i32(nb), block, (st, acc))
            max_e, se2, ss2, max_u, max_ee = acc
            met_ref[p, :, :] = tile([*max_e, *se2, *ss2, *max_u, max_ee], _MET_ROWS)
            return st

        q0 = [jnp.full((BS,), ref_ref[0, j], dtype) for j in range(N)]
        qd0 = [jnp.full((BS,), ref_ref[0, 3 + j], dtype) for j in range(N)]
        e0 = [q0[j] - ref_ref[0, j] for j in range(N)]
        st = (
            q0,
            qd0,
            e0,
            [zeros() for _ in range(N)],
            [zeros() for _ in range(N)],
            [zeros() for _ in range(N)],
            [zeros() for _ in range(N)],
        )
        st = jax.lax.fori_loop(i32(0), i32(P), period, st)
        fin_ref[:, :] = tile([*st[0], *st[1]], _FIN_ROWS)

    return kernel


def _fused_call(exp, tabs: _Tables, opt: FusedOptions, dtype, Bp: int, where, n_rows, n_shared):
    BS = opt.block_size
    P, M = exp.periods, tabs.M
    kernel = _kernel_fn(exp, tabs, opt, dtype, where)

    def full(shape):
        return pl.BlockSpec(shape, lambda i: (0,) * len(shape))

    in_specs = [
        pl.BlockSpec((n_rows, BS), lambda i: (0, i)),
        full((n_shared,)),
        full(tabs.ref.shape),
        full(tabs.start.shape),
        full(tabs.uw.shape),
        full(tabs.ww.shape),
        pl.BlockSpec((N * M, BS), lambda i: (0, i)),
    ]
    out_specs = [
        pl.BlockSpec((P, _MET_ROWS, BS), lambda i: (0, 0, i)),
        pl.BlockSpec((N * M, BS), lambda i: (0, i)),
        pl.BlockSpec((_FIN_ROWS, BS), lambda i: (0, i)),
    ]
    out_shape = [
        jax.ShapeDtypeStruct((P, _MET_ROWS, Bp), dtype),
        jax.ShapeDtypeStruct((N * M, Bp), dtype),
        jax.ShapeDtypeStruct((_FIN_ROWS, Bp), dtype),
    ]
    kw = {}
    if not opt.interpret:
        from jax.experimental.pallas import triton as pltriton

        nw = opt.num_warps or max(1, min(8, BS // 32))
        # num_stages=1: no software pipelining of the time loops (the coefficient rows are
        # loaded and stored in the same loop, so loads must not move ahead of stores).
        kw["compiler_params"] = pltriton.CompilerParams(num_warps=nw, num_stages=1)
    return pl.pallas_call(
        kernel,
        out_shape=out_shape,
        grid=(Bp // BS,),
        in_specs=in_specs,
        out_specs=out_specs,
        interpret=opt.interpret,
        debug=opt.debug,
        name="smrlc_fused",
        **kw,
    )


@functools.partial(jax.jit, static_argnames=("exp", "opt"))
def _simulate_fused(exp, opt, gains, plant_params, nominal_params, init_coeffs):
    dtype = jnp.dtype(exp.dtype)
    tabs = _tables(exp, dtype)
    BS, M = opt.block_size, tabs.M
    B = _batch_size(
        (gains, GAIN_NAMES), (plant_params, _VECTOR_FIELDS), (nominal_params, _VECTOR_FIELDS)
    )
    par, shared, where = _pack(gains, plant_params, nominal_params, B, dtype)  # (k, B), (m,)
    Bp = -(-B // BS) * BS
    pad = Bp - B
    if pad:  # padding rollouts repeat the last one (finite, dropped below)
        par = jnp.concatenate([par, jnp.broadcast_to(par[:, -1:], (par.shape[0], pad))], axis=1)
    if init_coeffs is None:
        c0 = jnp.zeros((N * M, Bp), dtype)
    else:
        c = jnp.asarray(init_coeffs, dtype)
        if c.shape == (M, N):
            c = jnp.broadcast_to(c, (B, M, N))
        if c.shape != (B, M, N):
            raise ValueError(f"init_coeffs has shape {c.shape}; give {(M, N)} or {(B, M, N)}")
        c = jnp.transpose(c, (2, 1, 0)).reshape(N * M, B)
        c0 = jnp.pad(c, ((0, 0), (0, pad)))
    call = _fused_call(exp, tabs, opt, dtype, Bp, where, par.shape[0], shared.shape[0])
    met, coef, fin = call(
        par,
        shared,
        jnp.asarray(tabs.ref),
        jnp.asarray(tabs.start),
        jnp.asarray(tabs.uw),
        jnp.asarray(tabs.ww),
        c0,
    )
    met, coef, fin = met[:, :, :B], coef[:, :B], fin[: 2 * N, :B]
    S = exp.steps_per_period

    def joints(lo):  # (P, 3, B) -> (B, P, 3)
        return jnp.transpose(met[:, lo : lo + N], (2, 0, 1))

    metrics = Metrics(
        max_abs_error=joints(0),
        rms_error=jnp.sqrt(joints(3) / S),
        rms_s=jnp.sqrt(joints(6) / S),
        max_abs_torque=joints(9),
        ee_max_error=met[:, 12].T,
    )
    if exp.controller == "smrlc":
        coeffs = jnp.transpose(coef.reshape(N, M, B), (2, 1, 0))
    else:
        coeffs = jnp.zeros((B, 1, N), dtype)
    finite = jnp.all(jnp.isfinite(metrics.max_abs_error), axis=(1, 2)) & jnp.all(
        jnp.isfinite(fin), axis=0
    )
    diverged = ~finite | jnp.any(metrics.max_abs_error > exp.divergence_threshold, axis=(1, 2))
    return SimResult(metrics=metrics, diverged=diverged, coeffs=coeffs, trace=None)


def default_interpret() -> bool:
    """Interpret mode unless the default backend is a GPU (where Triton compiles the kernel)."""
    return jax.default_backend() not in ("gpu", "cuda", "rocm")


def simulate_fused(
    exp: Experiment,
    gains: Gains,
    plant_params: RTZParams,
    nominal_params: RTZParams | None = None,
    *,
    init_coeffs=None,
    disturbance: Disturbance | None = None,
    block_size: int = 128,
    num_warps: int | None = None,
    interpret: bool | None = None,
    tanh: str = "native",
    fast_math: bool = False,
    band_unroll: int = 0,
) -> SimResult:
    """A batch of closed-loop runs in one fused kernel; the results of ``jax.vmap(simulate)``.

    gains, plant_params, nominal_params: each leaf shared ((n,) or ()) or batched with a leading
    axis B (as ``jax.vmap(simulate)`` would take them); nominal_params None means the true
    parameters (a perfect model). init_coeffs: (M, n) or (B, M, n), zeros by default.
    Returns ``SimResult`` with a leading batch axis: metrics (B, P, n) and (B, P), diverged (B,),
    coeffs (B, M, n) (zeros (B, 1, n) without learning), trace None.
    block_size: rollouts per program (a power of two; B is padded up to a multiple of it);
    num_warps: Triton warps per program (None: block_size // 32, in [1, 8]); interpret: None
    picks interpret mode off a GPU; tanh: see ``TANH_IMPLS``; fast_math: reciprocals for the
    divisions by constants (not the reference's rounding); band_unroll: learning bands of at
    most this many coefficients are written out rather than looped over (more code, more
    registers, longer Triton compiles).
    Raises ``ValueError`` (before any compute) for what ``check_supported`` rejects.
    """
    exp.validate()
    check_supported(exp, disturbance, block_size=block_size, tanh=tanh)
    if interpret is None:
        interpret = default_interpret()
    if interpret and tanh == "approx":
        raise ValueError("tanh = 'approx' is a PTX instruction: GPU only (not interpret mode)")
    opt = FusedOptions(
        block_size=block_size,
        num_warps=num_warps,
        interpret=bool(interpret),
        tanh=tanh,
        fast_math=fast_math,
        band_unroll=band_unroll,
    )
    return _simulate_fused(exp, opt, gains, plant_params, nominal_params, init_coeffs)

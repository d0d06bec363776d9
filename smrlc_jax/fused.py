"""The fused backend: the closed loop of ``smrlc_jax.step`` as one Pallas kernel (GPU).

One program of the kernel owns a block of ``block_size`` rollouts (a power of two) and keeps
their whole state in registers for every time step. It evaluates the same step functions as
the XLA driver (``smrlc_jax.sim``), with every per-joint value a ``joints.Joints`` of
(block_size,) arrays (Triton values must have power-of-two shapes, and the joint axis is not
one). This module is only a driver: it packs the inputs, loops the step over time
(``lax.fori_loop``s: periods → blocks of R learning steps → learning steps, the a inner steps and
the integrator substeps written out), stores the learned coefficients and the metrics. The
physics, the controllers, the learning law and the disturbances are those of ``step``.

What leaves the registers:
- the learned coefficients: an output of shape (n·M, B) (row j·M + i holds Ĉ_i of joint j for
  every rollout), read and written only at learning instants and only inside the band of the
  learning law (the rows of ``Experiment.learning_layout()``);
- the reference (q_d, q̇_d, q̈_d, the end effector's reference, t, and cos/sin of the periodic
  disturbance's harmonics), shared by the batch: read as scalars per step;
- the per-period metrics: stored once per period.

In-loop noise is drawn in the kernel from the counter-based generator of ``smrlc_jax.noise``,
the same numbers the XLA driver draws. Backends: Triton on a GPU (``pl.pallas_call``), Pallas'
interpret mode elsewhere (CPU tests). ``check_supported`` names what is not here.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from smrlc_jax import joints as J
from smrlc_jax import noise
from smrlc_jax import trajectory as traj
from smrlc_jax.backend import _DIST_RANKS, batch_size
from smrlc_jax.control.learning import tables as learning_tables
from smrlc_jax.control.learning import update_coefficients
from smrlc_jax.disturbance import NO_DISTURBANCE, Disturbance
from smrlc_jax.gains import Gains
from smrlc_jax.sim import Experiment, Metrics, SimResult
from smrlc_jax.step import LOOPED_STEPS, Acc, Carry, Inputs, loop_for, measure, step

MAX_STEPS = LOOPED_STEPS
"""Most torque steps per rollout the kernel checks every Δt (held torque noise of more levels
runs on the XLA backend)."""


class FusedOptions(NamedTuple):
    """Static options of the kernel (hashable)."""

    block_size: int = 128
    num_warps: int | None = None  # None: block_size // 32, between 1 and 8
    interpret: bool = False
    band_unroll: int = 0  # bands of at most this many coefficients are written out, else a loop
    # the a − 1 steps between learning instants as a loop (False, the default: two steps of code
    # instead of a, and 1.11-1.18× faster on an H200 for every model, benchmarks/RESULTS.md)
    # or written out (True)
    unroll_inner: bool = False
    debug: bool = False  # pallas_call(debug=True): print the kernel jaxpr and the Triton IR


def _is_empty_disturbance(d: Disturbance | None) -> bool:
    return d is None or all(v is None for v in d)


def unsupported(exp: Experiment, disturbance: Disturbance | None = None) -> list[str]:
    """What of ``exp`` and ``disturbance`` the fused kernel does not run (empty: all of it)."""
    problems = []
    if not exp.plant.per_joint:
        problems.append(
            f"plant = {exp.plant.name!r}: the fused kernel runs plants written per joint "
            "(Plant.per_joint: rtz, planar2 and their Lagrangian forms, with or without a Stribeck "
            "term); MJX plants and M(q) functions not written per joint run on backend='xla'"
        )
    if exp.trace:
        problems.append("trace = True: the fused kernel returns per-period metrics only")
    if disturbance is not None and disturbance.step_times is not None:
        J_ = int(disturbance.step_times.shape[-1])
        if J_ > MAX_STEPS:
            problems.append(
                f"{J_} torque steps per run (held torque noise?): the fused kernel checks at most "
                f"{MAX_STEPS} per step; use backend='xla' or a longer hold"
            )
    return problems


def check_supported(
    exp: Experiment, disturbance: Disturbance | None = None, *, block_size: int = 128
) -> None:
    """Raise ``ValueError`` naming every option the fused kernel does not support (no compute).

    Supported: the plants written per joint (``Plant.per_joint``: the R-θ-Z robot and the
    two-link arm in closed form and as Lagrangian plants, any with a Stribeck term); every
    controller, reaching law, learning law (banded or dense) and robust
    option; the one-sample delay; both integrators with any substeps; torque limits; every
    disturbance and sensor model of ``smrlc_jax.disturbance`` (at most ``MAX_STEPS`` torque
    steps); float32 and float64. Not supported: MJX plants, traces; gradients (forward only).
    """
    problems = unsupported(exp, disturbance)
    if not (isinstance(block_size, int) and block_size >= 1 and block_size & (block_size - 1) == 0):
        problems.append(f"block_size = {block_size!r} must be a power of two ≥ 1")
    if problems:
        raise ValueError("not supported by backend='fused': " + "; ".join(problems))


# --- host-side tables ----------------------------------------------------------------------


class _Tables(NamedTuple):
    ref: np.ndarray  # (S, 3n + m + 1): q_d, q̇_d, q̈_d, p_d (end effector), t within the period
    trig: np.ndarray  # (S, 2H) cos and sin of the periodic disturbance's harmonics (H ≥ 1)
    start: np.ndarray  # (n_blocks,) int32: first node of the band in each block of R steps
    uw: np.ndarray  # (R, Bw): update weights U[k̄, band] of step r of a block
    ww: np.ndarray  # (R, Bw): synthesis weights W[k̄, band]
    R: int
    n_blocks: int
    Bw: int  # band width (coefficients per joint touched per learning step)
    M: int  # coefficients per joint
    m: int  # end-effector coordinates (0 without forward kinematics)


def _tables(exp: Experiment, dtype, harmonics: int) -> _Tables:
    ref = traj.reference(exp.path, exp.plant, exp.dt)
    S = exp.steps_per_period
    fk = exp.plant.forward_kinematics
    if fk is not None:
        with jax.enable_x64(True), jax.ensure_compile_time_eval():
            p_d = np.asarray(jax.jit(jax.vmap(fk))(jnp.asarray(ref.q)))
    else:
        p_d = np.zeros((S, 0))
    t_in = (np.arange(S) * exp.dt)[:, None]
    reftab = np.concatenate([ref.q, ref.qd, ref.qdd, p_d, t_in], axis=1).astype(dtype)
    H = max(harmonics, 1)
    w = 2 * np.pi * np.arange(1, H + 1) / exp.T
    trig = np.concatenate([np.cos(np.outer(t_in[:, 0], w)), np.sin(np.outer(t_in[:, 0], w))], 1)
    lay = exp.learning_layout()
    M = (
        learning_tables(exp.learning, exp.T, exp.dt, exp.a)[0].shape[1]
        if exp.controller == "smrlc"
        else 1
    )
    start = np.asarray([(j * lay.shift - lay.h) % M for j in range(lay.n_blocks)], dtype=np.int32)
    return _Tables(
        ref=reftab,
        trig=trig.astype(dtype),
        start=start,
        uw=np.asarray(lay.u_loc, dtype),
        ww=np.asarray(lay.w_loc, dtype),
        R=lay.R,
        n_blocks=lay.n_blocks,
        Bw=lay.B,
        M=M,
        m=p_d.shape[1],
    )


# --- inputs: per-rollout rows and shared scalars --------------------------------------------


def _ranks(exp: Experiment, gains, params, nominal, dist):
    """The unbatched rank of every leaf of (gains, params, nominal, dist), in flattening order."""
    n_g = len(jax.tree_util.tree_leaves(gains))
    base = [np.ndim(x) for x in jax.tree_util.tree_leaves(exp.plant.default_params())]
    for name, tree in (("plant_params", params), ("nominal_params", nominal)):
        if tree is not None and len(jax.tree_util.tree_leaves(tree)) != len(base):
            raise ValueError(
                f"{name} has {len(jax.tree_util.tree_leaves(tree))} leaves; plant "
                f"{exp.plant.name!r} takes {len(base)} (its default_params())"
            )
    d = [_DIST_RANKS[f] for f, v in dist._asdict().items() if v is not None]
    return [1] * n_g, base, (base if nominal is not None else []), d


class _Slot(NamedTuple):
    batched: bool
    start: int  # first row (batched) or index (shared)
    shape: tuple  # the leaf's unbatched shape


def _pack(leaves, ranks, B, dtype):
    """Per-rollout rows (k, B) and shared scalars (m,) of the leaves, and each leaf's slot."""
    rows, shared, slots = [], [], []
    for x, r in zip(leaves, ranks, strict=True):
        x = jnp.asarray(x, dtype)
        if x.ndim == r + 1:
            shape = x.shape[1:]
            slots.append(_Slot(True, len(rows), shape))
            flat = x.reshape(B, -1)
            rows.extend(flat[:, c] for c in range(flat.shape[1]))
        elif x.ndim == r:
            slots.append(_Slot(False, len(shared), x.shape))
            shared.extend(x.reshape(-1)[c] for c in range(x.size))
        else:
            raise ValueError(f"an input has shape {x.shape}; give rank {r} (shared) or {r + 1}")
    batched = jnp.stack(rows) if rows else jnp.zeros((1, B), dtype)
    shared = jnp.stack(shared) if shared else jnp.zeros((1,), dtype)
    return batched, shared, slots


def _nested(values: list, shape: tuple):
    """Flat values (row-major) as nested tuples over the leading axes, ``Joints`` over the last."""
    if len(shape) == 0:
        return values[0]
    if len(shape) == 1:
        return J.Joints(values)
    k = int(np.prod(shape[1:]))
    return tuple(_nested(values[i * k : (i + 1) * k], shape[1:]) for i in range(shape[0]))


# --- the kernel ------------------------------------------------------------------------------


def _kernel_fn(exp, tabs: _Tables, opt: FusedOptions, dtype, structure, slots, has_key: bool):
    """The kernel body for one block of rollouts (closure over the static structure)."""
    BS = opt.block_size
    n = exp.plant.n_dof
    a, dt, P, S, T = exp.a, exp.dt, exp.periods, exp.steps_per_period, exp.T
    R, nb, Bw, M, m = tabs.R, tabs.n_blocks, tabs.Bw, tabs.M, tabs.m
    H = tabs.trig.shape[1] // 2
    learn_on = exp.controller == "smrlc"
    law = exp.learning
    decay = float(np.exp(-law.leakage * a * dt))
    u_max = None if exp.torque_limit is None else J.Joints(float(x) for x in exp.torque_limit)
    met_rows = _pow2(4 * n + 1)
    fin_rows = _pow2(2 * n)
    i32 = jnp.int32
    treedefs, counts = structure

    def zeros():
        return jnp.zeros((BS,), dtype)

    def jzeros():
        return J.Joints(zeros() for _ in range(n))

    def tile(xs, height):
        """A (height, BS) array with xs[r] in row r: one 2-D store instead of len(xs) row stores."""
        rows = jax.lax.broadcasted_iota(jnp.int32, (height, BS), 0)
        t = jnp.zeros((height, BS), dtype)
        for r, x in enumerate(xs):
            t = jnp.where(rows == r, jnp.broadcast_to(jnp.asarray(x, dtype), (BS,))[None, :], t)
        return t

    def kernel(par_ref, sh_ref, ref_ref, trig_ref, start_ref, uw_ref, ww_ref, c0_ref, *rest):
        if has_key:
            key_ref, met_ref, coef_ref, fin_ref = rest
            k0, k1 = key_ref[0, :], key_ref[1, :]
        else:
            met_ref, coef_ref, fin_ref = rest

        def leaf(slot):
            size = int(np.prod(slot.shape))
            if slot.batched:
                vals = [par_ref[slot.start + c, :] for c in range(size)]
            else:
                vals = [sh_ref[slot.start + c] for c in range(size)]
            return _nested(vals, slot.shape)

        trees, off = [], 0
        for td, cnt in zip(treedefs, counts, strict=True):
            trees.append(
                None
                if td is None
                else jax.tree_util.tree_unflatten(td, [leaf(s) for s in slots[off : off + cnt]])
            )
            off += cnt
        gains, params, nominal, dist = trees
        nominal = params if nominal is None else nominal
        dist = NO_DISTURBANCE if dist is None else dist
        lp = loop_for(exp, gains, params, nominal, dist, u_max, rolled=False)

        if learn_on:  # the coefficients start from the given ones (zeros by default)

            def init_row(row, carry):
                coef_ref[row, :] = c0_ref[row, :]
                return carry

            jax.lax.fori_loop(i32(0), i32(n * M), init_row, i32(0))

        def node_at(start, b):
            node = start + b
            return jnp.where(node >= M, node - M, node)

        def band_term(node, b, r, S_acc, w_new):
            u_b, w_b = uw_ref[r, b], ww_ref[r, b]
            out = []
            for j in range(n):
                c = coef_ref[j * M + node, :]
                c = update_coefficients(c, u_b, S_acc[j], gains.K_L[j], law, decay)
                coef_ref[j * M + node, :] = c
                out.append(w_b * c if w_new is None else w_new[j] + w_b * c)
            return out

        def learner(start, r):
            def learn(S_acc):
                if Bw <= opt.band_unroll:
                    w_new = None
                    for b in range(Bw):
                        w_new = band_term(node_at(start, i32(b)), b, r, S_acc, w_new)
                else:
                    w_new = jax.lax.fori_loop(
                        i32(0),
                        i32(Bw),
                        lambda b, w: band_term(node_at(start, b), b, r, S_acc, w),
                        [zeros() for _ in range(n)],
                    )
                return J.Joints(w_new), None

            return learn

        def inputs(k, t_off, k_run):
            row = lambda lo, cnt: J.Joints(ref_ref[k, lo + j] for j in range(cnt))
            draw = lambda stream: J.Joints(
                noise.normal(k0, k1, k_run, stream, j, n, dtype) for j in range(n)
            )
            return Inputs(
                q_d=row(0, n),
                qd_d=row(n, n),
                qdd_d=row(2 * n, n),
                p_d=row(3 * n, m) if m else None,
                t=t_off + ref_ref[k, 3 * n + m],
                cos=[trig_ref[k, h] for h in range(H)],
                sin=[trig_ref[k, H + h] for h in range(H)],
                meas_noise=draw(noise.MEASUREMENT) if dist.meas_noise_std is not None else None,
                torque_noise=draw(noise.TORQUE) if dist.torque_noise_std is not None else None,
            )

        def leak_outside_band(start):
            """The coefficients outside this block's band decay as the band did (decay**R)."""

            def body(b, carry):
                node = node_at(start, b)
                for j in range(n):
                    coef_ref[j * M + node, :] = coef_ref[j * M + node, :] * (decay**R)
                return carry

            jax.lax.fori_loop(i32(Bw), i32(M), body, i32(0))

        def period(p, c):
            # max_ee as a one-entry Joints: its running max propagates NaN as XLA's does
            acc = Acc(jzeros(), jzeros(), jzeros(), jzeros(), J.Joints([zeros()]))
            t_off = p.astype(dtype) * jnp.asarray(T, dtype)
            k_base = p.astype(jnp.uint32) * np.uint32(S)

            def block(jb, carry):
                start = start_ref[jb]

                def one(k, c, acc, learn):
                    x = inputs(k, t_off, k_base + k.astype(jnp.uint32))
                    c, acc, _, _ = step(lp, c, acc, x, learn)
                    return c, acc

                def lstep(r, carry):
                    c, acc = carry
                    k0_ = (jb * R + r) * a
                    c, acc = one(k0_, c, acc, learner(start, r) if learn_on else None)
                    if opt.unroll_inner or a == 1:
                        for i in range(1, a):
                            c, acc = one(k0_ + i, c, acc, None)
                        return c, acc
                    return jax.lax.fori_loop(
                        i32(1), i32(a), lambda i, ca: one(k0_ + i, *ca, None), (c, acc)
                    )

                carry = jax.lax.fori_loop(i32(0), i32(R), lstep, carry)
                if learn_on and law.leakage > 0 and M > Bw:
                    leak_outside_band(start)
                return carry

            c, acc = jax.lax.fori_loop(i32(0), i32(nb), block, (c, acc))
            met_ref[p, :, :] = tile(
                [*acc.max_e, *acc.sum_e2, *acc.sum_s2, *acc.max_u, *acc.max_ee], met_rows
            )
            return c

        q_d0 = J.Joints(jnp.full((BS,), ref_ref[0, j], dtype) for j in range(n))
        q0 = q_d0 if dist.q0_offset is None else q_d0 + dist.q0_offset
        qd0 = J.Joints(jnp.full((BS,), ref_ref[0, n + j], dtype) for j in range(n))
        e0 = measure(q0, dist, None) - q_d0
        c = Carry(q0, qd0, e0, jzeros(), jzeros(), jzeros(), jzeros())
        c = jax.lax.fori_loop(i32(0), i32(P), period, c)
        fin_ref[:, :] = tile([*c.q, *c.qd], fin_rows)

    return kernel, met_rows, fin_rows


def _pow2(k: int) -> int:
    return 1 << max(0, (k - 1).bit_length())


def _fused_call(exp, tabs, opt, dtype, Bp, kernel, met_rows, fin_rows, shapes, has_key):
    BS = opt.block_size
    P, M, n = exp.periods, tabs.M, exp.plant.n_dof

    def full(shape):
        return pl.BlockSpec(shape, lambda i: (0,) * len(shape))

    n_rows, n_shared = shapes
    in_specs = [
        pl.BlockSpec((n_rows, BS), lambda i: (0, i)),
        full((n_shared,)),
        full(tabs.ref.shape),
        full(tabs.trig.shape),
        full(tabs.start.shape),
        full(tabs.uw.shape),
        full(tabs.ww.shape),
        pl.BlockSpec((n * M, BS), lambda i: (0, i)),
    ]
    if has_key:
        in_specs.append(pl.BlockSpec((2, BS), lambda i: (0, i)))
    out_specs = [
        pl.BlockSpec((P, met_rows, BS), lambda i: (0, 0, i)),
        pl.BlockSpec((n * M, BS), lambda i: (0, i)),
        pl.BlockSpec((fin_rows, BS), lambda i: (0, i)),
    ]
    out_shape = [
        jax.ShapeDtypeStruct((P, met_rows, Bp), dtype),
        jax.ShapeDtypeStruct((n * M, Bp), dtype),
        jax.ShapeDtypeStruct((fin_rows, Bp), dtype),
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


def _pad(x, pad):
    """(k, B) → (k, B + pad), the padding rollouts repeating the last one (finite, dropped)."""
    if not pad:
        return x
    return jnp.concatenate([x, jnp.broadcast_to(x[:, -1:], (x.shape[0], pad))], axis=1)


@functools.partial(jax.jit, static_argnames=("exp", "opt"))
def _simulate_fused(exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs):
    dtype = jnp.dtype(exp.dtype)
    n = exp.plant.n_dof
    dist = NO_DISTURBANCE if disturbance is None else disturbance
    r_g, r_p, r_n, r_d = _ranks(exp, gains, plant_params, nominal_params, dist)
    trees = [gains, plant_params, nominal_params, dist if not _is_empty_disturbance(dist) else None]
    leaves, treedefs, counts = [], [], []
    for tree in trees:
        if tree is None:
            treedefs.append(None)
            counts.append(0)
            continue
        lv, td = jax.tree_util.tree_flatten(tree)
        leaves += lv
        treedefs.append(td)
        counts.append(len(lv))
    ranks = r_g + r_p + r_n + (r_d if trees[3] is not None else [])
    has_key = dist.needs_key
    if has_key:
        if key is None:
            raise ValueError("this disturbance draws noise: pass key=jax.random.key(seed)")
        kw0, kw1 = noise.key_words(key)
    B = batch_size(exp, gains, plant_params, nominal_params, disturbance, key if has_key else None)
    par, shared, slots = _pack(leaves, ranks, B, dtype)
    harmonics = 0 if dist.periodic_cos is None else int(np.shape(dist.periodic_cos)[-2])
    tabs = _tables(exp, dtype, harmonics)
    BS, M = opt.block_size, tabs.M
    Bp = -(-B // BS) * BS
    pad = Bp - B
    par = _pad(par, pad)
    if init_coeffs is None:
        c0 = jnp.zeros((n * M, Bp), dtype)
    else:
        c = jnp.asarray(init_coeffs, dtype)
        if c.shape == (M, n):
            c = jnp.broadcast_to(c, (B, M, n))
        if c.shape != (B, M, n):
            raise ValueError(f"init_coeffs has shape {c.shape}; give {(M, n)} or {(B, M, n)}")
        c0 = _pad(jnp.transpose(c, (2, 1, 0)).reshape(n * M, B), pad)
    kernel, met_rows, fin_rows = _kernel_fn(
        exp, tabs, opt, dtype, (treedefs, counts), slots, has_key
    )
    call = _fused_call(
        exp,
        tabs,
        opt,
        dtype,
        Bp,
        kernel,
        met_rows,
        fin_rows,
        (par.shape[0], shared.shape[0]),
        has_key,
    )
    args = [
        par,
        shared,
        jnp.asarray(tabs.ref),
        jnp.asarray(tabs.trig),
        jnp.asarray(tabs.start),
        jnp.asarray(tabs.uw),
        jnp.asarray(tabs.ww),
        c0,
    ]
    if has_key:
        words = jnp.stack([jnp.broadcast_to(kw0, (B,)), jnp.broadcast_to(kw1, (B,))])
        args.append(_pad(words, pad))
    met, coef, fin = call(*args)
    met, coef, fin = met[:, :, :B], coef[:, :B], fin[: 2 * n, :B]
    S = exp.steps_per_period

    def joints(lo):  # (P, n, B) -> (B, P, n)
        return jnp.transpose(met[:, lo : lo + n], (2, 0, 1))

    metrics = Metrics(
        max_abs_error=joints(0),
        rms_error=jnp.sqrt(joints(n) / S),
        rms_s=jnp.sqrt(joints(2 * n) / S),
        max_abs_torque=joints(3 * n),
        ee_max_error=met[:, 4 * n].T if tabs.m else jnp.full((B, exp.periods), jnp.nan, dtype),
    )
    if exp.controller == "smrlc":
        coeffs = jnp.transpose(coef.reshape(n, M, B), (2, 1, 0))
    else:
        coeffs = jnp.zeros((B, 1, n), dtype)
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
    plant_params,
    nominal_params=None,
    disturbance: Disturbance | None = None,
    key: jax.Array | None = None,
    init_coeffs=None,
    *,
    block_size: int = 128,
    num_warps: int | None = None,
    interpret: bool | None = None,
    band_unroll: int = 0,
    unroll_inner: bool = False,
) -> SimResult:
    """A batch of closed-loop runs in one fused kernel; the results of ``jax.vmap(simulate)``.

    gains, plant_params, nominal_params, disturbance: each leaf shared (its shape for one run)
    or batched with a leading axis B (as ``jax.vmap(simulate)`` would take them); nominal_params
    None means the true parameters (a perfect model). key: one ``jax.random`` key (every run the
    same noise) or B keys (B,), needed when the disturbance draws noise. init_coeffs: (M, n) or
    (B, M, n), zeros by default.
    Returns ``SimResult`` with a leading batch axis: metrics (B, P, n) and (B, P), diverged (B,),
    coeffs (B, M, n) (zeros (B, 1, n) without learning), trace None.
    block_size: rollouts per program (a power of two; B is padded up to a multiple of it);
    num_warps: Triton warps per program (None: block_size // 32, in [1, 8]); interpret: None
    picks interpret mode off a GPU; band_unroll: learning bands of at most this many
    coefficients are written out rather than looped over (more code, longer Triton compiles);
    unroll_inner: the steps between learning instants written out, or looped over (default).
    Raises ``ValueError`` (before any compute) for what ``check_supported`` rejects.
    """
    exp.validate()
    check_supported(exp, disturbance, block_size=block_size)
    if interpret is None:
        interpret = default_interpret()
    opt = FusedOptions(
        block_size=block_size,
        num_warps=num_warps,
        interpret=bool(interpret),
        band_unroll=band_unroll,
        unroll_inner=unroll_inner,
    )
    return _forward_only(
        exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _forward_only(exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs):
    return _simulate_fused(
        exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs
    )


def _no_vjp(*_):
    raise NotImplementedError(
        "gradients through backend='fused' are not implemented yet: differentiate "
        "backend='xla' (smrlc_jax.sim.simulate)"
    )


_forward_only.defvjp(_no_vjp, _no_vjp)

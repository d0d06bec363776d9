"""Reverse mode through the fused kernel: a second Pallas kernel that runs the step's adjoint
backwards in time (``docs/fused_gradient.md``).

The forward pass (``fwd``) is the forward kernel of ``smrlc_jax.fused`` that also keeps, at the
start of every period, the carry and the whole coefficient store. The adjoint kernel (``bwd``)
walks the periods backwards; for each period it

1. replays the period forward from its checkpoint, keeping the carry, the running metrics and the
   band of coefficients at the start of each block of R learning steps;
2. walks the blocks backwards: replays the block forward from its checkpoint, keeping the state
   before every step (and the band before every learning instant), then walks its steps
   backwards, each through ``jax.vjp`` of the very step functions the forward ran
   (``fused_kernel.Parts.advance``: ``smrlc_jax.step.step`` and the torque statistics; at a learning
   instant the learning update on the band, ``Parts.pure_learner``).

No second copy of the physics, the controllers or the learning law exists: the adjoint is JAX's
transpose of the shared step, traced inside the kernel body. The cotangents of the coefficients
live in a store like the forward's (rows j·M + i); those of the inputs (gains, plant parameters,
disturbance) are summed per rollout in registers, for the inputs that are differentiated only
(``jax.custom_vjp`` with symbolic zeros says which).

Memory per rollout (values of the experiment's dtype): P·(7n + n·M) checkpoints, n_blocks·(block
checkpoint) and R·a·(step state) replay buffers, 3·n·M stores (``memory_per_rollout``): linear in
the periods through the per-period checkpoints only, independent of the steps per period beyond
the blocks' checkpoints. The cost is a forward, two replays and the adjoint steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from smrlc_jax import joints as J
from smrlc_jax.fused_kernel import (
    METRIC_FIELDS,
    KAcc,
    Packed,
    Parts,
    Static,
    TorqueAcc,
    _pow2,
    _Tables,
    carry_from,
    carry_values,
    coefficients_per_joint,
    forward,
    metric_values,
    pallas_call,
    rows_and_shared,
    split_metrics,
    table_inputs,
)
from smrlc_jax.step import Acc, Carry

MAX_BLOCK_STEPS = 32
"""Learning steps per replayed block for controllers without learning (their blocks only
organise the loop; with learning the block is the learning layout's R)."""


def unsupported_gradient(exp) -> list[str]:
    """What keeps reverse mode through the fused kernel from ``exp`` (empty: nothing)."""
    if exp.controller != "smrlc":
        return []
    lay = exp.learning_layout()
    if not lay.banded:
        return [
            f"the learning law ({exp.learning.law!r}) has a dense layout (every coefficient "
            "touched at every learning instant): the fused gradient replays banded layouts only; "
            "use the XLA gradient"
        ]
    return []


def adjoint_blocks(exp) -> tuple[int, int]:
    """(R, n_blocks) the adjoint replays a period in: the learning layout's, or for a controller
    without learning (whose blocks only organise the loop) blocks of at most MAX_BLOCK_STEPS."""
    lay = exp.learning_layout()
    if exp.controller == "smrlc":
        return lay.R, lay.n_blocks
    n_tau = lay.R * lay.n_blocks
    R = max(d for d in range(1, min(MAX_BLOCK_STEPS, n_tau) + 1) if n_tau % d == 0)
    return R, n_tau // R


def adjoint_tables(exp, tabs: _Tables) -> _Tables:
    """The forward's tables, re-blocked for a controller without learning (``adjoint_blocks``)."""
    R, nb = adjoint_blocks(exp)
    if (R, nb) == (tabs.R, tabs.n_blocks):
        return tabs
    z = np.zeros((R, 1), tabs.uw.dtype)
    return tabs._replace(R=R, n_blocks=nb, start=np.zeros(nb, np.int32), uw=z, ww=z)


def _acc_values(acc: KAcc) -> list:
    """``fused_kernel.metric_values`` and u_last (what a step's replay needs besides the carry)."""
    t = acc.torque
    return metric_values(acc) + ([*t.u_last] if t is not None else [])


def _acc_from(values, n: int, stats: bool) -> KAcc:
    j = lambda i: J.Joints(values[i * n : (i + 1) * n])
    a = Acc(j(0), j(1), j(2), j(3), J.Joints([values[4 * n]]))
    if not stats:
        return KAcc(a, None)
    rest = values[4 * n + 1 :]
    k = lambda i: J.Joints(rest[i * n : (i + 1) * n])
    return KAcc(a, TorqueAcc(k(0), k(1), k(2)))


def _field(acc: KAcc, name: str):
    """The running metric ``name`` of ``METRIC_FIELDS`` (an ``Acc`` or ``TorqueAcc`` field)."""
    return getattr(acc.acc if name in Acc._fields else acc.torque, name)


def _live_of(acc: KAcc, live: tuple) -> tuple:
    """The running metrics whose cotangent is not zero (and u_last, which Σ(Δu)² reads)."""
    out = [_field(acc, f) for f in live]
    if "sum_du2" in live:
        out.append(acc.torque.u_last)
    return tuple(out)


def memory_per_rollout(exp, stats: bool = False) -> int:
    """Values of ``exp.dtype`` the reverse pass keeps per rollout (checkpoints, replay buffers,
    stores), besides the inputs and outputs of the forward kernel."""
    R, nb = adjoint_blocks(exp)
    n, P, M, a = exp.plant.n_dof, exp.periods, coefficients_per_joint(exp), exp.a
    Bw = exp.learning_layout().B
    n_c = len(Carry._fields) * n
    n_acc = 4 * n + 1 + (3 * n if stats else 0)
    return (
        P * (n_c + n * M)
        + nb * (n_c + n_acc + n * Bw)
        + R * a * (n_c + n_acc)
        + R * n * Bw
        + 3 * n * M
    )


def _adjoint_kernel(parts: Parts, live: tuple, pert: tuple, n_th_rows: int):
    exp, tabs = parts.exp, parts.tabs
    n, P, M, R, nb, Bw, a, BS = (
        parts.n, exp.periods, tabs.M, tabs.R, tabs.n_blocks, tabs.Bw, exp.a, parts.BS
    )  # fmt: skip
    i32, stats = jnp.int32, parts.stats
    n_c = len(Carry._fields) * n
    n_acc = 4 * n + 1 + (3 * n if stats else 0)
    learn_on = parts.learn_on
    # rows of each live field in the metrics output (METRIC_FIELDS' order)
    met_lo, lo = {}, 0
    for f in METRIC_FIELDS:
        if f in ("sum_u2", "sum_du2") and not stats:
            continue
        met_lo[f] = lo
        lo += 1 if f == "max_ee" else n

    def kernel(par_ref, sh_ref, ref_ref, trig_ref, start_ref, uw_ref, ww_ref, *rest):
        rest = list(rest)
        words = None
        if parts.has_key:
            key_ref = rest.pop(0)
            words = (key_ref[0, :], key_ref[1, :])
        ckc_ref, ckw_ref, ctm_ref, ctw_ref, ctf_ref = rest[:5]
        cth_ref, adj_ref, w_ref, blk_ref, stp_ref, bnd_ref = rest[5:]

        values = parts.slot_values(par_ref, sh_ref)
        th0 = [
            jnp.broadcast_to(v, (BS,))
            for vals, p in zip(values, pert, strict=True)
            if p
            for v in vals
        ]

        def trees_of(th):
            out, it = [], iter(th)
            for vals, p in zip(values, pert, strict=True):
                out.append([next(it) for _ in vals] if p else vals)
            return parts.trees(out)

        gains0, params0, nominal0, dist0 = trees_of(th0)
        lp0 = parts.loop(gains0, params0, nominal0, dist0)
        refs = (ref_ref, trig_ref, start_ref, uw_ref, ww_ref, words)

        def x_at(k, t_off, k_base):
            return parts.inputs(
                ref_ref, trig_ref, words, dist0, k, t_off, k_base + k.astype(jnp.uint32)
            )

        def weights(r):
            return [uw_ref[r, b] for b in range(Bw)], [ww_ref[r, b] for b in range(Bw)]

        def vjp_step(th, c, acc, x, k, band, u_row, w_row, cts):
            """(ct_th, ct_c, ct_live, ct_band) of one step at (c, acc), cts of its outputs."""

            def f(th, c, acc, band):
                gains, params, nominal, dist = trees_of(th)
                lp = parts.loop(gains, params, nominal, dist)
                learn = None if band is None else parts.pure_learner(band, u_row, w_row, gains)
                c2, acc2, aux = parts.advance(lp, c, acc, x, learn, k)
                return c2, _live_of(acc2, live), aux

            _, pull = jax.vjp(f, th, c, acc, band)
            d_th, d_c, d_acc, d_band = pull(cts)
            return d_th, d_c, _live_of(d_acc, live), d_band

        def add(xs, ys):
            return [x + y for x, y in zip(xs, ys, strict=True)]

        # the cotangents of the outputs
        ct_c = Carry(
            J.Joints(ctf_ref[j, :] for j in range(n)),
            J.Joints(ctf_ref[n + j, :] for j in range(n)),
            *(parts.jzeros() for _ in range(len(Carry._fields) - 2)),
        )
        ct_th = [parts.zeros() for _ in th0]
        if learn_on:

            def init_row(row, carry):
                adj_ref[row, :] = ctw_ref[row, :]
                return carry

            jax.lax.fori_loop(i32(0), i32(n * M), init_row, i32(0))

        def ct_live_at(p):
            out = []
            for f in live:
                k = 1 if f == "max_ee" else n
                out.append(J.Joints(ctm_ref[p, met_lo[f] + j, :] for j in range(k)))
            if "sum_du2" in live:
                out.append(parts.jzeros())
            return tuple(out)

        def period_bwd(pi, carry):
            ct_c, ct_th = carry
            p = P - 1 - pi
            t_off, k_base = parts.period_start(p)
            # 1. replay the period from its checkpoint, keeping each block's start
            c = carry_from([ckc_ref[p, i, :] for i in range(n_c)], n)
            if learn_on:

                def load_row(row, carry):
                    w_ref[row, :] = ckw_ref[p, row, :]
                    return carry

                jax.lax.fori_loop(i32(0), i32(n * M), load_row, i32(0))

            def block_fwd(jb, ca):
                c, acc = ca
                for i, v in enumerate(carry_values(c) + _acc_values(acc)):
                    blk_ref[jb, i, :] = v
                if learn_on:
                    rows = parts.band_rows(start_ref[jb])
                    for j in range(n):
                        for b in range(Bw):
                            blk_ref[jb, n_c + n_acc + j * Bw + b, :] = w_ref[rows[j][b], :]
                return parts.run_block(lp0, gains0, dist0, refs, jb, c, acc, t_off, k_base, w_ref)

            jax.lax.fori_loop(i32(0), i32(nb), block_fwd, (c, parts.zero_acc()))

            # 2. the blocks backwards
            def block_bwd(jbi, carry):
                ct_c, ct_live, ct_th = carry
                jb = nb - 1 - jbi
                start = start_ref[jb]
                if parts.leaks_outside_band:
                    parts.leak_outside_band(adj_ref, start, parts.decay**R)
                c = carry_from([blk_ref[jb, i, :] for i in range(n_c)], n)
                acc = _acc_from([blk_ref[jb, n_c + i, :] for i in range(n_acc)], n, stats)
                band = (
                    [
                        [blk_ref[jb, n_c + n_acc + j * Bw + b, :] for b in range(Bw)]
                        for j in range(n)
                    ]  # fmt: skip
                    if learn_on
                    else None
                )

                def store(kl, c, acc):
                    for i, v in enumerate(carry_values(c) + _acc_values(acc)):
                        stp_ref[kl, i, :] = v

                def load(kl):
                    vals = [stp_ref[kl, i, :] for i in range(n_c + n_acc)]
                    return carry_from(vals[:n_c], n), _acc_from(vals[n_c:], n, stats)

                # 2a. replay the block, keeping the state before every step
                def lstep_fwd(r, ca):
                    c, acc, band = ca
                    k0 = (jb * R + r) * a
                    store(r * a, c, acc)
                    learn = None
                    if learn_on:
                        for j in range(n):
                            for b in range(Bw):
                                bnd_ref[r, j * Bw + b, :] = band[j][b]
                        learn = parts.pure_learner(band, *weights(r), gains0)
                    c, acc, new = parts.advance(lp0, c, acc, x_at(k0, t_off, k_base), learn, k0)
                    band = new if learn_on else band

                    def inner(i, ca):
                        c, acc = ca
                        store(r * a + i, c, acc)
                        x = x_at(k0 + i, t_off, k_base)
                        return parts.advance(lp0, c, acc, x, None, k0 + i)[:2]

                    c, acc = jax.lax.fori_loop(i32(1), i32(a), inner, (c, acc))
                    return c, acc, band

                jax.lax.fori_loop(i32(0), i32(R), lstep_fwd, (c, acc, band))

                # 2b. the steps backwards
                rows = parts.band_rows(start) if learn_on else None
                ct_band = (
                    [[adj_ref[rows[j][b], :] for b in range(Bw)] for j in range(n)]
                    if learn_on
                    else None
                )

                def lstep_bwd(ri, carry):
                    ct_c, ct_live, ct_band, ct_th = carry
                    r = R - 1 - ri
                    k0 = (jb * R + r) * a

                    def inner(ii, carry):
                        ct_c, ct_live, ct_th = carry
                        i = a - 1 - ii
                        c, acc = load(r * a + i)
                        x = x_at(k0 + i, t_off, k_base)
                        d_th, ct_c, ct_live, _ = vjp_step(
                            th0, c, acc, x, k0 + i, None, None, None, (ct_c, ct_live, None)
                        )
                        return ct_c, ct_live, add(ct_th, d_th)

                    ct_c, ct_live, ct_th = jax.lax.fori_loop(
                        i32(0), i32(a - 1), inner, (ct_c, ct_live, ct_th)
                    )
                    c, acc = load(r * a)
                    x = x_at(k0, t_off, k_base)
                    if learn_on:
                        band = [[bnd_ref[r, j * Bw + b, :] for b in range(Bw)] for j in range(n)]
                        u_row, w_row = weights(r)
                        d_th, ct_c, ct_live, ct_band = vjp_step(
                            th0, c, acc, x, k0, band, u_row, w_row, (ct_c, ct_live, ct_band)
                        )
                    else:
                        d_th, ct_c, ct_live, _ = vjp_step(
                            th0, c, acc, x, k0, None, None, None, (ct_c, ct_live, None)
                        )
                    return ct_c, ct_live, ct_band, add(ct_th, d_th)

                ct_c, ct_live, ct_band, ct_th = jax.lax.fori_loop(
                    i32(0), i32(R), lstep_bwd, (ct_c, ct_live, ct_band, ct_th)
                )
                if learn_on:
                    for j in range(n):
                        for b in range(Bw):
                            adj_ref[rows[j][b], :] = ct_band[j][b]
                return ct_c, ct_live, ct_th

            ct_c, _, ct_th = jax.lax.fori_loop(
                i32(0), i32(nb), block_bwd, (ct_c, ct_live_at(p), ct_th)
            )
            return ct_c, ct_th

        ct_c, ct_th = jax.lax.fori_loop(i32(0), i32(P), period_bwd, (ct_c, ct_th))
        # the initial state (q0 offset, the sensor's first reading)
        _, pull = jax.vjp(lambda th: parts.initial_carry(ref_ref, trees_of(th)[3]), th0)
        (d_th,) = pull(ct_c)
        ct_th = add(ct_th, d_th)
        cth_ref[:, :] = parts.tile(ct_th if ct_th else [parts.zeros()], n_th_rows)

    return kernel


def fwd(st: Static, pk: Packed):
    """The forward kernel with checkpoints; residuals for ``bwd``. pk's leaves are
    ``CustomVJPPrimal``s (symbolic zeros): the perturbed ones are those to differentiate."""
    vals = Packed(
        tuple(x.value for x in pk.leaves),
        None if pk.words is None else pk.words.value,
        pk.c0.value,
    )
    # () for a perturbed leaf, None for a constant one: kept in the residuals' tree structure
    pert = tuple(() if x.perturbed else None for x in pk.leaves)
    c0_pert = () if pk.c0.perturbed else None
    met, coef, fin, ckc, ckw = forward(st, vals, checkpoints=True)
    return (split_metrics(st, met), coef, fin), (vals, ckc, ckw, pert, c0_pert)


def _dense(ct, shape, dtype):
    if ct is None or isinstance(ct, SymbolicZero):
        return jnp.zeros(shape, dtype)
    return ct


def bwd(st: Static, res, cts):
    """Cotangents of the leaves and the initial coefficients (None where not differentiated)."""
    vals, ckc, ckw, pert, c0_pert = res
    field_cts, ct_coef, ct_fin = cts
    pert = tuple(p is not None for p in pert)
    if not any(pert) and c0_pert is None:
        return (Packed(tuple(None for _ in vals.leaves), None, None),)
    exp, dtype, n, P, Bp = st.exp, st.dtype, st.exp.plant.n_dof, st.exp.periods, st.Bp
    problems = unsupported_gradient(exp)
    if problems:
        raise ValueError("reverse mode through backend='fused': " + "; ".join(problems))
    tabs = adjoint_tables(exp, st.tables())
    parts = st.parts(tabs)
    live = tuple(
        f
        for f, c in zip(METRIC_FIELDS, field_cts, strict=True)
        if c is not None and not isinstance(c, SymbolicZero)
    )
    blocks = []
    for f, c in zip(METRIC_FIELDS, field_cts, strict=True):
        if f in ("sum_u2", "sum_du2") and not st.stats:
            continue
        blocks.append(_dense(c, (P, 1 if f == "max_ee" else n, Bp), dtype))
    ct_met = jnp.concatenate(blocks, axis=1)
    ct_met = jnp.pad(ct_met, ((0, 0), (0, parts.met_rows - ct_met.shape[1]), (0, 0)))
    M = tabs.M
    ct_w = _dense(ct_coef, (n * M, Bp), dtype)
    ct_f = _dense(ct_fin, (parts.fin_rows, Bp), dtype)
    sizes = [int(np.prod(s.shape)) for s in st.slots]
    n_th = sum(k for k, p in zip(sizes, pert, strict=True) if p)
    n_th_rows = _pow2(max(n_th, 1))

    par, sh = rows_and_shared(st, vals.leaves, dtype)
    args = [par, sh, *table_inputs(tabs)]
    ins = [(par.shape, True), (sh.shape, False)] + [(x.shape, False) for x in args[2:]]
    if st.has_key:
        args.append(vals.words)
        ins.append((vals.words.shape, True))
    args += [ckc, ckw, ct_met, ct_w, ct_f]
    ins += [(x.shape, True) for x in args[-5:]]
    n_c = len(Carry._fields) * n
    n_acc = 4 * n + 1 + (3 * n if st.stats else 0)
    outs = [
        (n_th_rows, Bp),
        (n * M, Bp),  # the coefficients' cotangents
        (n * M, Bp),  # the replayed store
        (tabs.n_blocks, n_c + n_acc + n * tabs.Bw, Bp),
        (tabs.R * exp.a, n_c + n_acc, Bp),
        (tabs.R, max(n * tabs.Bw, 1), Bp),
    ]
    kernel = _adjoint_kernel(parts, live, pert, n_th_rows)
    cth, adj, *_ = pallas_call(parts, kernel, Bp, ins, outs, "smrlc_fused_adjoint")(*args)

    leaf_cts, row = [], 0
    for x, slot, k, p in zip(vals.leaves, st.slots, sizes, pert, strict=True):
        if not p:
            leaf_cts.append(None)
            continue
        g = cth[row : row + k, : st.B]  # (k, B)
        row += k
        if slot.batched:
            leaf_cts.append(g.T.reshape(x.shape).astype(x.dtype))
        else:
            leaf_cts.append(jnp.sum(g, axis=1).reshape(x.shape).astype(x.dtype))
    c0_ct = None
    if c0_pert is not None:
        c0_ct = adj if parts.learn_on else jnp.zeros_like(vals.c0)
        c0_ct = c0_ct.at[:, st.B :].set(0)
    return (Packed(tuple(leaf_cts), None, c0_ct),)

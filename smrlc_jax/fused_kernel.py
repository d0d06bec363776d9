"""The fused kernel's pieces: the closed loop of ``smrlc_jax.step`` as Pallas kernel bodies.

What both kernels share (the forward here, its adjoint in ``smrlc_jax.fused_adjoint``): the
host-side tables, the packing of a batch's inputs into per-rollout rows and shared values
(``pack``), the unpacking and the step of one rollout block (``Parts``), the metrics' and the
carry's layout, ``pallas_call``, and the forward kernel (``forward``). The entry point, with the
forward's derivative, is ``smrlc_jax.fused``; what the kernel runs: ``check_supported``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from smrlc_jax import joints as J
from smrlc_jax import noise
from smrlc_jax import trajectory as traj
from smrlc_jax.batching import DIST_RANKS, batch_size
from smrlc_jax.control.learning import tables as learning_tables
from smrlc_jax.control.learning import update_coefficients
from smrlc_jax.disturbance import NO_DISTURBANCE, Disturbance
from smrlc_jax.sim import Experiment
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
    # instead of a, and faster on a GPU for every model measured, benchmarks/RESULTS.md) or
    # written out (True)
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
            "(Plant.per_joint: rtz, planar2 and their Lagrangian forms, the chain plants of a "
            "model file, with or without a Stribeck term); MJX plants and M(q) functions not "
            "written per joint run on backend='xla'"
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
    two-link arm in closed form and as Lagrangian plants, the serial arms of
    ``plants.chain.make_chain_plant``, any with a Stribeck term); every
    controller, reaching law, learning law (banded or dense) and robust
    option; the one-sample delay; both integrators with any substeps; torque limits; every
    disturbance and sensor model of ``smrlc_jax.disturbance`` (at most ``MAX_STEPS`` torque
    steps); float32 and float64. Not supported: MJX plants, traces. Reverse mode: through
    ``smrlc_jax.fused_adjoint`` (banded learning layouts; ``unsupported_gradient``).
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


def coefficients_per_joint(exp: Experiment) -> int:
    """M: the learned coefficients per joint (1 for a controller without learning)."""
    if exp.controller != "smrlc":
        return 1
    return learning_tables(exp.learning, exp.T, exp.dt, exp.a)[0].shape[1]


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
    M = coefficients_per_joint(exp)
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
    d = [DIST_RANKS[f] for f, v in dist._asdict().items() if v is not None]
    return [1] * n_g, base, (base if nominal is not None else []), d


class _Slot(NamedTuple):
    batched: bool
    start: int  # first row (batched) or index (shared)
    shape: tuple  # the leaf's unbatched shape


def _nested(values: list, shape: tuple):
    """Flat values (row-major) as nested tuples over the leading axes, ``Joints`` over the last."""
    if len(shape) == 0:
        return values[0]
    if len(shape) == 1:
        return J.Joints(values)
    k = int(np.prod(shape[1:]))
    return tuple(_nested(values[i * k : (i + 1) * k], shape[1:]) for i in range(shape[0]))


# --- the pieces of a kernel body -------------------------------------------------------------


class TorqueAcc(NamedTuple):
    """Per-period torque statistics the kernel accumulates when asked (``torque_stats``)."""

    sum_u2: Any  # Σ u² of the applied torque over the period
    sum_du2: Any  # Σ (u_k − u_{k−1})² over the period's steps k ≥ 1
    u_last: Any  # the applied torque of the last step


class KAcc(NamedTuple):
    """The running metrics of a period in the kernel: ``step.Acc`` and the torque statistics."""

    acc: Acc
    torque: TorqueAcc | None


METRIC_FIELDS = ("max_e", "sum_e2", "sum_s2", "max_u", "max_ee", "sum_u2", "sum_du2")
"""The rows of the kernel's per-period metrics output, in order (each n rows, max_ee one row;
the last two only with torque statistics)."""


class Parts:
    """The pieces of a kernel body for one block of rollouts (the forward kernel here, the adjoint
    kernel in ``smrlc_jax.fused_adjoint``): unpacking the inputs, the step's inputs, the initial
    state, the learning law on a coefficient store, one step with the torque statistics. Every
    per-joint value is a ``Joints`` of (block_size,) arrays."""

    def __init__(self, exp, tabs: _Tables, opt: FusedOptions, dtype, structure, slots, has_key,
                 stats: bool):  # fmt: skip
        self.exp, self.tabs, self.opt, self.dtype = exp, tabs, opt, dtype
        self.structure, self.slots, self.has_key, self.stats = structure, slots, has_key, stats
        self.BS = opt.block_size
        self.n = exp.plant.n_dof
        self.H = tabs.trig.shape[1] // 2
        self.learn_on = exp.controller == "smrlc"
        self.law = exp.learning
        self.decay = float(np.exp(-self.law.leakage * exp.a * exp.dt))
        self.u_max = (
            None if exp.torque_limit is None else J.Joints(float(x) for x in exp.torque_limit)
        )
        n_met = 4 * self.n + 1 + (2 * self.n if stats else 0)
        self.met_rows = _pow2(n_met)
        self.fin_rows = _pow2(2 * self.n)

    # values
    def zeros(self):
        return jnp.zeros((self.BS,), self.dtype)

    def jzeros(self):
        return J.Joints(self.zeros() for _ in range(self.n))

    def tile(self, xs, height):
        """A (height, BS) array with xs[r] in row r: one 2-D store instead of len(xs) row stores."""
        rows = jax.lax.broadcasted_iota(jnp.int32, (height, self.BS), 0)
        t = jnp.zeros((height, self.BS), self.dtype)
        for r, x in enumerate(xs):
            x = jnp.broadcast_to(jnp.asarray(x, self.dtype), (self.BS,))
            t = jnp.where(rows == r, x[None, :], t)
        return t

    def slot_values(self, par_ref, sh_ref):
        """Per input slot, its flat values: (BS,) rows (batched) or scalars (shared)."""
        out = []
        for slot in self.slots:
            size = int(np.prod(slot.shape))
            if slot.batched:
                out.append([par_ref[slot.start + c, :] for c in range(size)])
            else:
                out.append([sh_ref[slot.start + c] for c in range(size)])
        return out

    def trees(self, values):
        """(gains, params, nominal, dist) from per-slot flat values; nominal defaults to params,
        dist to ``NO_DISTURBANCE``."""
        treedefs, counts = self.structure
        trees, off = [], 0
        for td, cnt in zip(treedefs, counts, strict=True):
            if td is None:
                trees.append(None)
            else:
                leaves = [
                    _nested(v, s.shape)
                    for v, s in zip(
                        values[off : off + cnt], self.slots[off : off + cnt], strict=True
                    )  # fmt: skip
                ]
                trees.append(jax.tree_util.tree_unflatten(td, leaves))
            off += cnt
        gains, params, nominal, dist = trees
        nominal = params if nominal is None else nominal
        dist = NO_DISTURBANCE if dist is None else dist
        return gains, params, nominal, dist

    def loop(self, gains, params, nominal, dist):
        return loop_for(self.exp, gains, params, nominal, dist, self.u_max, rolled=False)

    def inputs(self, ref_ref, trig_ref, words, dist, k, t_off, k_run):
        """``step.Inputs`` of step k of the period (t_off: the period's start, k_run: the step's
        index in the run, for the noise)."""
        n, m, H, dtype = self.n, self.tabs.m, self.H, self.dtype
        row = lambda lo, cnt: J.Joints(ref_ref[k, lo + j] for j in range(cnt))
        draw = lambda stream: J.Joints(
            noise.normal(words[0], words[1], k_run, stream, j, n, dtype) for j in range(n)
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

    def initial_carry(self, ref_ref, dist) -> Carry:
        n, BS, dtype = self.n, self.BS, self.dtype
        q_d0 = J.Joints(jnp.full((BS,), ref_ref[0, j], dtype) for j in range(n))
        q0 = q_d0 if dist.q0_offset is None else q_d0 + dist.q0_offset
        qd0 = J.Joints(jnp.full((BS,), ref_ref[0, n + j], dtype) for j in range(n))
        e0 = measure(q0, dist, None) - q_d0
        z = self.jzeros
        return Carry(q0, qd0, e0, z(), z(), z(), z())

    def zero_acc(self) -> KAcc:
        # max_ee as a one-entry Joints: its running max propagates NaN as XLA's does
        z = self.jzeros
        acc = Acc(z(), z(), z(), z(), J.Joints([self.zeros()]))
        return KAcc(acc, TorqueAcc(z(), z(), z()) if self.stats else None)

    def advance(self, lp, c: Carry, acc: KAcc, x: Inputs, learn, k):
        """``step.step`` and the torque statistics (k: the step's index in the period)."""
        c, a, aux, (_, _, _, u, _) = step(lp, c, acc.acc, x, learn)
        t = acc.torque
        if t is not None:
            on = (k > 0).astype(self.dtype)
            du = u - t.u_last
            t = TorqueAcc(t.sum_u2 + u * u, t.sum_du2 + on * (du * du), u)
        return c, KAcc(a, t), aux

    # the coefficient store
    def node_at(self, start, b):
        M = self.tabs.M
        node = start + b
        return jnp.where(node >= M, node - M, node)

    def band_rows(self, start):
        """The store's rows of this block's band, [j][b]: joint j's coefficient b of the band."""
        M = self.tabs.M
        return [[j * M + self.node_at(start, jnp.int32(b)) for b in range(self.tabs.Bw)]
                for j in range(self.n)]  # fmt: skip

    def ref_learner(self, coef_ref, uw_ref, ww_ref, start, r, gains):
        """``learn(S)`` updating the band's rows of ``coef_ref`` (the forward kernel's store)."""
        n, M, Bw, law, decay = self.n, self.tabs.M, self.tabs.Bw, self.law, self.decay
        i32 = jnp.int32

        def band_term(node, b, S_acc, w_new):
            u_b, w_b = uw_ref[r, b], ww_ref[r, b]
            out = []
            for j in range(n):
                c = coef_ref[j * M + node, :]
                c = update_coefficients(c, u_b, S_acc[j], gains.K_L[j], law, decay)
                coef_ref[j * M + node, :] = c
                out.append(w_b * c if w_new is None else w_new[j] + w_b * c)
            return out

        def learn(S_acc):
            if Bw <= self.opt.band_unroll:
                w_new = None
                for b in range(Bw):
                    w_new = band_term(self.node_at(start, i32(b)), b, S_acc, w_new)
            else:
                w_new = jax.lax.fori_loop(
                    i32(0),
                    i32(Bw),
                    lambda b, w: band_term(self.node_at(start, b), b, S_acc, w),
                    [self.zeros() for _ in range(n)],
                )
            return J.Joints(w_new), None

        return learn

    def pure_learner(self, band, u_row, w_row, gains):
        """``learn(S)`` on band values held as values ([j][b], ``band_rows``' order): returns
        (ŵ_new, the updated band). u_row, w_row: the update and synthesis weights of the band."""
        law, decay = self.law, self.decay

        def learn(S_acc):
            new, w_new = [], []
            for j in range(self.n):
                cj = [
                    update_coefficients(c, u_b, S_acc[j], gains.K_L[j], law, decay)
                    for c, u_b in zip(band[j], u_row, strict=True)
                ]
                w = w_row[0] * cj[0]
                for c, w_b in zip(cj[1:], w_row[1:], strict=True):
                    w = w + w_b * c
                new.append(cj)
                w_new.append(w)
            return J.Joints(w_new), new

        return learn

    def leak_outside_band(self, coef_ref, start, factor):
        """Rows outside this block's band scaled by ``factor`` (decay**R: they decay as the band
        did; the adjoint kernel scales their cotangents by the same factor)."""
        n, M, Bw = self.n, self.tabs.M, self.tabs.Bw

        def body(b, carry):
            node = self.node_at(start, b)
            for j in range(n):
                coef_ref[j * M + node, :] = coef_ref[j * M + node, :] * factor
            return carry

        jax.lax.fori_loop(jnp.int32(Bw), jnp.int32(M), body, jnp.int32(0))

    @property
    def leaks_outside_band(self) -> bool:
        return self.learn_on and self.law.leakage > 0 and self.tabs.M > self.tabs.Bw

    def run_block(self, lp, gains, dist, refs, jb, c, acc, t_off, k_base, coef_ref):
        """Block jb of the period (R learning steps of a steps each) on the store ``coef_ref``."""
        ref_ref, trig_ref, start_ref, uw_ref, ww_ref, words = refs
        R, a, i32 = self.tabs.R, self.exp.a, jnp.int32
        start = start_ref[jb]

        def one(k, c, acc, learn):
            x = self.inputs(ref_ref, trig_ref, words, dist, k, t_off, k_base + k.astype(jnp.uint32))
            c, acc, _ = self.advance(lp, c, acc, x, learn, k)
            return c, acc

        def lstep(r, carry):
            c, acc = carry
            k0 = (jb * R + r) * a
            learn = self.ref_learner(coef_ref, uw_ref, ww_ref, start, r, gains)
            c, acc = one(k0, c, acc, learn if self.learn_on else None)
            if self.opt.unroll_inner or a == 1:
                for i in range(1, a):
                    c, acc = one(k0 + i, c, acc, None)
                return c, acc
            return jax.lax.fori_loop(i32(1), i32(a), lambda i, ca: one(k0 + i, *ca, None), (c, acc))

        c, acc = jax.lax.fori_loop(i32(0), i32(R), lstep, (c, acc))
        if self.leaks_outside_band:
            self.leak_outside_band(coef_ref, start, self.decay**R)
        return c, acc

    def period_start(self, p):
        """(t_off, k_base): the period's start time and its first step's index in the run."""
        t_off = p.astype(self.dtype) * jnp.asarray(self.exp.T, self.dtype)
        return t_off, p.astype(jnp.uint32) * np.uint32(self.exp.steps_per_period)


def metric_values(acc: KAcc) -> list:
    """The period's metrics as the kernel stores them, in ``METRIC_FIELDS``' order."""
    a, t = acc
    out = [*a.max_e, *a.sum_e2, *a.sum_s2, *a.max_u, *a.max_ee]
    return out + ([*t.sum_u2, *t.sum_du2] if t is not None else [])


def carry_values(c: Carry) -> list:
    return [v for field in c for v in field]


def carry_from(values, n: int) -> Carry:
    return Carry(*(J.Joints(values[i * n : (i + 1) * n]) for i in range(len(Carry._fields))))


# --- the forward kernel ----------------------------------------------------------------------


def _kernel_fn(parts: Parts, checkpoints: bool):
    """The forward kernel body. With ``checkpoints`` it also stores, at the start of every
    period, the carry and the whole coefficient store (what the adjoint kernel restarts from)."""
    exp, tabs = parts.exp, parts.tabs
    n, P, M = parts.n, exp.periods, tabs.M
    i32 = jnp.int32

    def kernel(par_ref, sh_ref, ref_ref, trig_ref, start_ref, uw_ref, ww_ref, c0_ref, *rest):
        rest = list(rest)
        words = None
        if parts.has_key:
            key_ref = rest.pop(0)
            words = (key_ref[0, :], key_ref[1, :])
        met_ref, coef_ref, fin_ref = rest[:3]
        ckc_ref, ckw_ref = rest[3:] if checkpoints else (None, None)
        gains, params, nominal, dist = parts.trees(parts.slot_values(par_ref, sh_ref))
        lp = parts.loop(gains, params, nominal, dist)
        refs = (ref_ref, trig_ref, start_ref, uw_ref, ww_ref, words)

        if parts.learn_on:  # the coefficients start from the given ones (zeros by default)

            def init_row(row, carry):
                coef_ref[row, :] = c0_ref[row, :]
                return carry

            jax.lax.fori_loop(i32(0), i32(n * M), init_row, i32(0))

        def period(p, c):
            if checkpoints:
                for i, v in enumerate(carry_values(c)):
                    ckc_ref[p, i, :] = v
                if parts.learn_on:

                    def save_row(row, carry):
                        ckw_ref[p, row, :] = coef_ref[row, :]
                        return carry

                    jax.lax.fori_loop(i32(0), i32(n * M), save_row, i32(0))
            t_off, k_base = parts.period_start(p)
            block = lambda jb, ca: parts.run_block(
                lp, gains, dist, refs, jb, *ca, t_off, k_base, coef_ref
            )
            c, acc = jax.lax.fori_loop(i32(0), i32(tabs.n_blocks), block, (c, parts.zero_acc()))
            met_ref[p, :, :] = parts.tile(metric_values(acc), parts.met_rows)
            return c

        c = jax.lax.fori_loop(i32(0), i32(P), period, parts.initial_carry(ref_ref, dist))
        fin_ref[:, :] = parts.tile([*c.q, *c.qd], parts.fin_rows)

    return kernel


def _pow2(k: int) -> int:
    return 1 << max(0, (k - 1).bit_length())


def pallas_call(parts: Parts, kernel, Bp: int, inputs: list, outputs: list, name: str):
    """``pl.pallas_call`` of ``kernel`` over the Bp // block_size blocks of rollouts.

    inputs: (shape, per_rollout) per input in the kernel's order: per-rollout inputs have the
    rollout last (shape (..., Bp)) and are cut into blocks, the others are read whole. outputs:
    the shapes (..., Bp) of the per-rollout outputs."""
    opt, BS = parts.opt, parts.BS

    def spec(shape, per_rollout):
        if per_rollout:
            k = len(shape) - 1
            return pl.BlockSpec((*shape[:-1], BS), lambda i: (0,) * k + (i,))
        return pl.BlockSpec(tuple(shape), lambda i: (0,) * len(shape))

    kw = {}
    if not opt.interpret:
        from jax.experimental.pallas import triton as pltriton

        nw = opt.num_warps or max(1, min(8, BS // 32))
        # num_stages=1: no software pipelining of the time loops (the coefficient rows are
        # loaded and stored in the same loop, so loads must not move ahead of stores).
        kw["compiler_params"] = pltriton.CompilerParams(num_warps=nw, num_stages=1)
    return pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct(tuple(s), parts.dtype) for s in outputs],
        grid=(Bp // BS,),
        in_specs=[spec(s, r) for s, r in inputs],
        out_specs=[spec(s, True) for s in outputs],
        interpret=opt.interpret,
        debug=opt.debug,
        name=name,
        **kw,
    )


def _pad(x, pad):
    """(k, B) → (k, B + pad), the padding rollouts repeating the last one (finite, dropped)."""
    if not pad:
        return x
    return jnp.concatenate([x, jnp.broadcast_to(x[:, -1:], (x.shape[0], pad))], axis=1)


class Static(NamedTuple):
    """What a fused call is built from besides the arrays (hashable)."""

    exp: Experiment
    opt: FusedOptions
    stats: bool  # torque statistics (Σu², Σ(Δu)²) in the metrics
    treedefs: tuple  # of (gains, params, nominal, dist): a treedef or None
    counts: tuple
    slots: tuple  # a _Slot per leaf
    has_key: bool
    B: int
    Bp: int

    harmonics: int  # of the periodic disturbance (0: none)

    @property
    def dtype(self):
        return jnp.dtype(self.exp.dtype)

    def tables(self) -> _Tables:
        return _tables(self.exp, self.dtype, self.harmonics)

    def parts(self, tabs: _Tables | None = None) -> Parts:
        tabs = self.tables() if tabs is None else tabs
        structure = (self.treedefs, self.counts)
        return Parts(self.exp, tabs, self.opt, self.dtype, structure, self.slots, self.has_key,
                     self.stats)  # fmt: skip


class Packed(NamedTuple):
    """The arrays of a fused call: the inputs' leaves, the noise key words (2, Bp) or None, the
    initial coefficients (n·M, Bp)."""

    leaves: tuple
    words: Any
    c0: Any


def pack(exp, opt, gains, plant_params, nominal_params, disturbance, key, init_coeffs,
         stats: bool = False):  # fmt: skip
    """(Static, Packed) of a fused call: leaves flattened, shapes checked, the batch
    padded to a multiple of the block size."""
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
    B = batch_size(exp, gains, plant_params, nominal_params, disturbance, key if has_key else None)
    slots = _slots(leaves, ranks)
    leaves = tuple(jnp.asarray(x, dtype) for x in leaves)
    harmonics = 0 if dist.periodic_cos is None else int(np.shape(dist.periodic_cos)[-2])
    M = coefficients_per_joint(exp)
    BS = opt.block_size
    Bp = -(-B // BS) * BS
    pad = Bp - B
    words = None
    if has_key:
        if key is None:
            raise ValueError("this disturbance draws noise: pass key=jax.random.key(seed)")
        kw0, kw1 = noise.key_words(key)
        words = _pad(jnp.stack([jnp.broadcast_to(kw0, (B,)), jnp.broadcast_to(kw1, (B,))]), pad)
    if init_coeffs is None:
        c0 = jnp.zeros((n * M, Bp), dtype)
    else:
        c = jnp.asarray(init_coeffs, dtype)
        if c.shape == (M, n):
            c = jnp.broadcast_to(c, (B, M, n))
        if c.shape != (B, M, n):
            raise ValueError(f"init_coeffs has shape {c.shape}; give {(M, n)} or {(B, M, n)}")
        c0 = _pad(jnp.transpose(c, (2, 1, 0)).reshape(n * M, B), pad)
    st = Static(exp, opt, stats, tuple(treedefs), tuple(counts), slots, has_key, B, Bp, harmonics)
    return st, Packed(leaves, words, c0)


def _slots(leaves, ranks) -> tuple:
    slots, n_rows, n_shared = [], 0, 0
    for x, r in zip(leaves, ranks, strict=True):
        nd = np.ndim(x)
        if nd == r + 1:
            shape = tuple(np.shape(x)[1:])
            slots.append(_Slot(True, n_rows, shape))
            n_rows += int(np.prod(shape))
        elif nd == r:
            slots.append(_Slot(False, n_shared, tuple(np.shape(x))))
            n_shared += int(np.prod(np.shape(x)))
        else:
            raise ValueError(f"an input has shape {np.shape(x)}; give rank {r} (shared) or {r + 1}")
    return tuple(slots)


def rows_and_shared(st: Static, leaves, dtype):
    """The leaves as per-rollout rows (k, Bp) and shared scalars (m,) (the kernel's inputs)."""
    rows, shared = [], []
    for x, slot in zip(leaves, st.slots, strict=True):
        if slot.batched:
            flat = x.reshape(st.B, -1)
            rows.extend(flat[:, c] for c in range(flat.shape[1]))
        else:
            shared.extend(x.reshape(-1)[c] for c in range(x.size))
    par = jnp.stack(rows) if rows else jnp.zeros((1, st.B), dtype)
    sh = jnp.stack(shared) if shared else jnp.zeros((1,), dtype)
    return _pad(par, st.Bp - st.B), sh


def table_inputs(tabs: _Tables) -> list:
    return [
        jnp.asarray(tabs.ref),
        jnp.asarray(tabs.trig),
        jnp.asarray(tabs.start),
        jnp.asarray(tabs.uw),
        jnp.asarray(tabs.ww),
    ]


def forward(st: Static, pk: Packed, checkpoints: bool = False):
    """The forward kernel: (met (P, met_rows, Bp), coef (n·M, Bp), fin (fin_rows, Bp)) and, with
    ``checkpoints``, the carry (P, 7n, Bp) and the store (P, n·M, Bp) at each period's start."""
    tabs = st.tables()
    parts = st.parts(tabs)
    par, sh = rows_and_shared(st, pk.leaves, st.dtype)
    n, P, M, Bp = parts.n, st.exp.periods, tabs.M, st.Bp
    args = [par, sh, *table_inputs(tabs), pk.c0]
    ins = [(par.shape, True), (sh.shape, False)] + [(x.shape, False) for x in args[2:7]]
    ins.append((pk.c0.shape, True))
    if st.has_key:
        args.append(pk.words)
        ins.append((pk.words.shape, True))
    outs = [(P, parts.met_rows, Bp), (n * M, Bp), (parts.fin_rows, Bp)]
    if checkpoints:
        outs += [(P, len(Carry._fields) * n, Bp), (P, n * M, Bp)]
    call = pallas_call(parts, _kernel_fn(parts, checkpoints), Bp, ins, outs, "smrlc_fused")
    return tuple(call(*args))


def split_metrics(st: Static, met):
    """The metrics output (P, met_rows, Bp) as one array per field of ``METRIC_FIELDS``
    ((P, n, Bp); max_ee (P, 1, Bp); the torque fields None without statistics)."""
    n = st.exp.plant.n_dof
    out, lo = [], 0
    for f in METRIC_FIELDS:
        if f in ("sum_u2", "sum_du2") and not st.stats:
            out.append(None)
            continue
        k = 1 if f == "max_ee" else n
        out.append(met[:, lo : lo + k])
        lo += k
    return tuple(out)

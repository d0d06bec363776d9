"""How a batch of closed-loop runs is laid out: which input leaves carry a leading batch axis.

Every input of a run (gains, plant and nominal parameters, disturbance, key, initial
coefficients) is either shared by the batch (its shape for one run) or batched (one more, leading
axis of size B). Both backends read the layout here: ``jax.vmap``'s ``in_axes`` for XLA
(``smrlc_jax.backend``), the per-rollout rows of the fused kernel (``smrlc_jax.fused``).
"""

from __future__ import annotations

import jax
import numpy as np

from smrlc_jax.disturbance import Disturbance


def rank_axes(tree, base):
    """in_axes for ``jax.vmap``: 0 where a leaf has one more axis than its unbatched form."""
    return jax.tree_util.tree_map(lambda x, r: 0 if np.ndim(x) == r + 1 else None, tree, base)


DIST_RANKS = {
    "q0_offset": 1,
    "periodic_cos": 2,
    "periodic_sin": 2,
    "torque_noise_std": 1,
    "step_times": 1,
    "step_torques": 2,
    "meas_noise_std": 1,
    "quantization": 1,
}
"""Rank of each ``Disturbance`` field for one run (a batched field has one more axis)."""


def dist_axes(dist: Disturbance | None):
    """in_axes of a ``Disturbance``: 0 for each batched field, None for a shared or absent one."""
    if dist is None:
        return None
    return Disturbance(
        **{
            f: None if v is None else (0 if np.ndim(v) == DIST_RANKS[f] + 1 else None)
            for f, v in dist._asdict().items()
        }
    )


def key_batched(key) -> bool:
    """Whether ``key`` is (B,) keys (typed, or raw uint32 (B, 2)) rather than one key."""
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    return np.ndim(key) == (1 if typed else 2)


def batch_size(exp, gains, plant_params, nominal_params=None, disturbance=None, key=None) -> int:
    """B of a batch: the leading axis of every leaf that has one more axis than for one run."""
    base = [np.ndim(x) for x in jax.tree_util.tree_leaves(exp.plant.default_params())]
    pairs = [(x, 1) for x in jax.tree_util.tree_leaves(gains)]
    for tree in (plant_params, nominal_params):
        if tree is not None:
            pairs += list(zip(jax.tree_util.tree_leaves(tree), base, strict=True))
    if disturbance is not None:
        pairs += [(v, DIST_RANKS[f]) for f, v in disturbance._asdict().items() if v is not None]
    sizes = {int(np.shape(x)[0]) for x, r in pairs if np.ndim(x) == r + 1}
    if key is not None and key_batched(key):
        sizes.add(int(np.shape(key)[0]))
    if len(sizes) > 1:
        raise ValueError(f"batched inputs disagree on the batch size: {sorted(sizes)}")
    return sizes.pop() if sizes else 1


def in_axes(exp, gains, plant_params, nominal_params=None, disturbance=None, key=None,
            init_coeffs=None) -> tuple:  # fmt: skip
    """``jax.vmap`` in_axes of ``sim.simulate``'s batched inputs (0: batched, None: shared)."""
    base = jax.tree_util.tree_map(np.ndim, exp.plant.default_params())
    return (
        jax.tree_util.tree_map(lambda x: 0 if np.ndim(x) == 2 else None, gains),
        rank_axes(plant_params, base),
        None if nominal_params is None else rank_axes(nominal_params, base),
        dist_axes(disturbance),
        0 if key is not None and key_batched(key) else None,
        0 if init_coeffs is not None and np.ndim(init_coeffs) == 3 else None,
    )

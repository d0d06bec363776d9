"""Counter-based Gaussian draws shared by every backend of the closed loop.

The in-loop noise (measurement and torque noise, ``smrlc_jax.disturbance``) of step k of a run
is a pure function of the run's key, k, the stream (measurement or torque) and the joint: the
Threefry-2x32 block cipher (20 rounds, Salmon et al., SC'11) of the counter (k, 2·j + stream)
under the key, turned into a standard normal by the Box-Muller transform. The XLA driver draws
a block of steps at once and the fused kernel one step at a time in registers; both get the same
numbers, whatever the chunking or the device count, because nothing depends on the order.

Only 32-bit integer adds, shifts and xors, a log, a square root and a cosine: it lowers in XLA
and in Triton alike. Uniforms carry 24 bits, so |z| < 5.9.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

MEASUREMENT, TORQUE = 0, 1
"""Stream numbers of the two in-loop noises."""

_ROT = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = 0x1BD11BDA


def _u32(x):
    return jnp.asarray(x, jnp.uint32)


def _rotl(x, r: int):
    return jax.lax.shift_left(x, _u32(r)) | jax.lax.shift_right_logical(x, _u32(32 - r))


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 with 20 rounds: two uint32 words of cipher text (any broadcast shapes)."""
    k0, k1, x0, x1 = (_u32(v) for v in (k0, k1, x0, x1))
    ks = (k0, k1, k0 ^ k1 ^ _u32(_PARITY))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROT[i % 2]:
            x0 = x0 + x1
            x1 = _rotl(x1, r) ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + _u32(i + 1)
    return x0, x1


def key_words(key) -> tuple[jax.Array, jax.Array]:
    """The two uint32 words a ``jax.random`` key (typed or raw, ``(..., 2)``) contributes."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    data = jnp.asarray(data, jnp.uint32)
    return data[..., 0], data[..., 1]


def _uniform(bits, dtype):
    """(0, 1) from the top 24 bits: (m + ½)·2⁻²⁴."""
    m = jax.lax.shift_right_logical(bits, _u32(8)).astype(jnp.int32).astype(dtype)
    return (m + 0.5) * np.float32(2.0**-24).astype(dtype)


def normal(k0, k1, step, stream: int, joint: int, n: int, dtype):
    """Standard normal draw of (step, stream, joint); step an int32/uint32 array or scalar.

    k0, k1: the run's key words (``key_words``); n: joints (the counter is stream·n + joint).
    """
    c1 = stream * n + joint
    b0, b1 = threefry2x32(k0, k1, step, c1)
    u1, u2 = _uniform(b0, dtype), _uniform(b1, dtype)
    return jnp.sqrt(-2.0 * jnp.log(u1)) * jnp.cos((2.0 * np.pi) * u2)


def normal_block(k0, k1, first_step, shape: tuple[int, ...], stream: int, n: int, dtype):
    """Draws for ``shape[:-1]`` consecutive steps from ``first_step`` and n joints: (…, n)."""
    steps = first_step + jnp.arange(int(np.prod(shape[:-1])), dtype=jnp.uint32).reshape(shape[:-1])
    cols = [normal(k0, k1, steps, stream, j, n, dtype) for j in range(n)]
    return jnp.stack(cols, axis=-1)

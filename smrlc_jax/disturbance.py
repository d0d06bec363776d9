"""Disturbance and sensor models that act inside the closed loop (a pytree of traced values).

Every field is optional (``None`` switches the effect off and removes it from the compiled
loop). Shapes for n joints:

- ``q0_offset`` (n,): initial-state offset q(0) = q_d(0) + offset (rad or m).
- ``periodic_cos``, ``periodic_sin`` (H, n): a repeating (T-periodic) torque disturbance
  d(t) = Σ_h [a_h cos(2π h t/T) + b_h sin(2π h t/T)], h = 1..H (N·m or N): learnable.
- ``torque_noise_std`` (n,): white torque noise, a new draw every Δt (non-repeating).
- ``step_times`` (J,), ``step_torques`` (J, n): torque steps that switch on at the given times
  (s, counted from the start of the run) and stay (non-repeating).
- ``meas_noise_std`` (n,): white noise on the measured joint positions.
- ``quantization`` (n,): encoder resolution; the measurement is rounded to multiples of it.

Random draws come from the ``key`` given to ``simulate``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class Disturbance(NamedTuple):
    q0_offset: jnp.ndarray | None = None
    periodic_cos: jnp.ndarray | None = None
    periodic_sin: jnp.ndarray | None = None
    torque_noise_std: jnp.ndarray | None = None
    step_times: jnp.ndarray | None = None
    step_torques: jnp.ndarray | None = None
    meas_noise_std: jnp.ndarray | None = None
    quantization: jnp.ndarray | None = None

    @property
    def needs_key(self) -> bool:
        return self.torque_noise_std is not None or self.meas_noise_std is not None


NO_DISTURBANCE = Disturbance()

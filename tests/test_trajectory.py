"""Reference trajectories: periodic, consistent derivatives, IK round trip, bad input."""

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
import pytest

from smrlc_jax.plants import PLANAR2, RTZ
from smrlc_jax.trajectory import Circle, JointCosine, Square, reference, steps_per_period

FD_TOL = 1e-6  # float64 central differences at dt = 1 ms of a C¹ path (|q⃛| ≲ 1)


@pytest.mark.parametrize(
    "path,plant",
    [(Circle(), RTZ), (Square(), RTZ), (Circle(center=(0.45, 0.2, 0.0), plane="xy"), PLANAR2)],
)
def test_derivatives_and_periodicity(path, plant):
    ref = reference(path, plant, 1e-3)
    dt = 1e-3
    fd = (ref.q[2:] - ref.q[:-2]) / (2 * dt)
    np.testing.assert_allclose(fd, ref.qd[1:-1], atol=FD_TOL * 100)
    x = np.asarray([plant.forward_kinematics(jnp.asarray(q)) for q in ref.q[::500]])
    p = np.asarray([path.position(jnp.asarray(t)) for t in ref.t[::500]])[:, : x.shape[1]]
    np.testing.assert_allclose(x, p, atol=1e-5)  # float32 FK of the float64 table
    np.testing.assert_allclose(ref.qd[0], 0.0, atol=1e-12)


def test_circle_speed_profile():
    ref = reference(Circle(), RTZ, 1e-3)
    x = np.asarray([RTZ.forward_kinematics(jnp.asarray(q, jnp.float32)) for q in ref.q[::10]])
    v = np.linalg.norm(np.diff(x, axis=0), axis=1) / 0.01
    assert abs(v.max() - 0.068) < 2e-3  # top speed v_max (float32 positions)


def test_rejects_non_whole_period_and_bad_ramp():
    with pytest.raises(ValueError, match="whole number"):
        steps_per_period(10.0, 0.003)
    with pytest.raises(ValueError, match="v_max"):
        Circle(v_max=0.05).validate()  # 0.628 m in 10 s needs v_max > 0.0628


@dataclass(frozen=True)
class _Drift(JointCosine):
    def joints(self, t):
        return super().joints(t) + 0.01 * t  # not periodic


def test_rejects_non_periodic_path():
    with pytest.raises(ValueError, match="not T-periodic"):
        reference(_Drift(q0=(0.0, 0.5), amplitude=(0.1, 0.1)), PLANAR2, 1e-3)

"""T-periodic reference trajectories (Sec. 3.1, docs/theory.md §2) and their joint-space tables.

A path is a frozen dataclass (hashable: it is static structure of an experiment). Cartesian
paths are mapped to joints by the plant's inverse kinematics; velocities and accelerations come
from forward-mode autodiff of t ↦ IK(p(t)) in float64, so no derivative is written by hand.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Reference(NamedTuple):
    """Tabulated reference over one period: q_d, q̇_d, q̈_d of shape (S, n) at t_k = k·dt."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    t: np.ndarray


def _trapezoid_arc(t, length, duration, v_max):
    """Arc length of a rest-to-rest trapezoidal speed profile (accel, cruise at v_max, decel).

    Ramp time t_a = duration − length/v_max (the profile of Fig. 4); needs 0 < t_a ≤ duration/2.
    """
    t_a = duration - length / v_max
    acc = v_max / t_a
    s_acc = 0.5 * acc * t**2
    s_cru = 0.5 * acc * t_a**2 + v_max * (t - t_a)
    td = duration - t
    s_dec = length - 0.5 * acc * td**2
    return jnp.where(t < t_a, s_acc, jnp.where(t <= duration - t_a, s_cru, s_dec))


def _check_ramp(length, duration, v_max, what):
    t_a = duration - length / v_max
    if not (0 < t_a <= duration / 2):
        raise ValueError(
            f"{what}: length {length:.4g} m in {duration:.4g} s at v_max = {v_max:.4g} m/s needs a "
            f"ramp of {t_a:.4g} s, which must lie in (0, {duration / 2:.4g}]; raise v_max above "
            f"{length / duration:.4g} m/s (and at most {2 * length / duration:.4g})"
        )


_PLANES = {"xy": (0, 1, 2), "yz": (1, 2, 0), "xz": (0, 2, 1)}


def _embed(center, plane, u, v):
    i, j, _ = _PLANES[plane]
    c = jnp.asarray(np.asarray(center, dtype=np.float64))
    return c.at[i].add(u).at[j].add(v)


@dataclass(frozen=True)
class Circle:
    """Spatial circle (docs/theory.md §2): radius (m) in a coordinate plane through ``center``,
    traversed once per period T with a trapezoidal speed profile of top speed v_max (m/s),
    starting and ending at rest at the point of angle 0 (centre + radius along the plane's
    first axis)."""

    T: float = 10.0
    radius: float = 0.1
    center: tuple[float, float, float] = (0.1, 0.3, 0.1)
    plane: str = "yz"
    v_max: float = 0.068

    def validate(self):
        if self.plane not in _PLANES:
            raise ValueError(f"trajectory.plane = {self.plane!r}; allowed: {list(_PLANES)}")
        if not self.radius > 0:
            raise ValueError(f"trajectory.radius = {self.radius} must be > 0 (m)")
        _check_ramp(2 * np.pi * self.radius, self.T, self.v_max, "circle")

    def position(self, t):
        s = _trapezoid_arc(t, 2 * np.pi * self.radius, self.T, self.v_max)
        phi = s / self.radius
        return _embed(
            self.center, self.plane, self.radius * jnp.cos(phi), self.radius * jnp.sin(phi)
        )


@dataclass(frozen=True)
class Square:
    """Planar square of side ``side`` (m) centred at ``center`` in a coordinate plane, each side
    a rest-to-rest trapezoid of T/4 s at top speed v_max (stopping at every corner)."""

    T: float = 10.0
    side: float = 0.1
    center: tuple[float, float, float] = (0.0, 0.3, 0.07)
    plane: str = "xz"
    v_max: float = 0.05

    def validate(self):
        if self.plane not in _PLANES:
            raise ValueError(f"trajectory.plane = {self.plane!r}; allowed: {list(_PLANES)}")
        if not self.side > 0:
            raise ValueError(f"trajectory.side = {self.side} must be > 0 (m)")
        _check_ramp(self.side, self.T / 4, self.v_max, "square side")

    def position(self, t):
        h = self.side / 2
        corners = jnp.array([[-h, -h], [h, -h], [h, h], [-h, h], [-h, -h]])
        seg_T = self.T / 4
        k = jnp.clip(jnp.floor(t / seg_T), 0, 3).astype(jnp.int32)
        tau = t - k * seg_T
        frac = _trapezoid_arc(tau, self.side, seg_T, self.v_max) / self.side
        a, b = corners[k], corners[k + 1]
        uv = a + frac * (b - a)
        return _embed(self.center, self.plane, uv[0], uv[1])


@dataclass(frozen=True)
class JointCosine:
    """Joint-space path q_d(t) = q0 + A ⊙ (1 − cos(2πt/T))/2, at rest at t = 0 and t = T.

    For robots without a Cartesian task (e.g. the 6-DOF arm)."""

    T: float = 10.0
    q0: tuple[float, ...] = (0.0, 0.0)
    amplitude: tuple[float, ...] = (0.5, 0.5)

    def validate(self):
        if len(self.q0) != len(self.amplitude):
            raise ValueError(
                f"trajectory.q0 has {len(self.q0)} entries, amplitude {len(self.amplitude)}: "
                "give one per joint in both"
            )

    def joints(self, t):
        q0 = jnp.asarray(np.asarray(self.q0, dtype=np.float64))
        A = jnp.asarray(np.asarray(self.amplitude, dtype=np.float64))
        return q0 + A * (1 - jnp.cos(2 * np.pi * t / self.T)) / 2


TRAJECTORIES = {"circle": Circle, "square": Square, "joint_cosine": JointCosine}


def _joint_path(path, plant):
    if hasattr(path, "joints"):  # a joint-space path (JointCosine, paths.JointSpline)
        return path.joints
    if plant.inverse_kinematics is None:
        raise ValueError(f"plant {plant.name!r} has no inverse kinematics; use a joint-space path")
    return lambda t: plant.inverse_kinematics(path.position(t))


def _autodiff_tables(path, plant, S: int, dt: float):
    """t (S,), q_d, q̇_d, q̈_d (S, n) at t_k = k·dt and q_d(T), q̇_d(T) (n,), by forward-mode
    autodiff of t ↦ q_d(t) in float64."""
    with jax.enable_x64(True), jax.ensure_compile_time_eval():
        f = _joint_path(path, plant)

        def derivs(t):
            q, qd = jax.jvp(f, (t,), (jnp.ones_like(t),))
            _, qdd = jax.jvp(
                lambda x: jax.jvp(f, (x,), (jnp.ones_like(x),))[1], (t,), (jnp.ones_like(t),)
            )
            return q, qd, qdd

        t = jnp.arange(S, dtype=jnp.float64) * dt
        q, qd, qdd = jax.jit(jax.vmap(derivs))(t)
        # jitted: evaluated eagerly, the nested jvp compiles each of its ~50 ops on its own (1.2 s)
        qT, qdT, _ = jax.jit(derivs)(jnp.asarray(path.T, dtype=jnp.float64))
        q, qd, qdd, qT, qdT = (np.asarray(x) for x in (q, qd, qdd, qT, qdT))
    return np.asarray(t), q, qd, qdd, qT, qdT


@functools.lru_cache(maxsize=64)
def reference(path, plant, dt: float) -> Reference:
    """Tabulate q_d, q̇_d, q̈_d over one period at t_k = k·dt, k = 0..S−1 (float64 NumPy).

    Raises ``ValueError`` when T is not a whole number of dt, or when the path in joint space
    is not T-periodic (position and velocity at T must equal those at 0).
    """
    path.validate()
    S = steps_per_period(path.T, dt)
    if hasattr(path, "tabulate"):  # closed-form derivatives in NumPy (paths.JointSpline)
        t = np.arange(S, dtype=np.float64) * dt
        q, qd, qdd = path.tabulate(t)
        qT, qdT, _ = (x[0] for x in path.tabulate(np.asarray([path.T], dtype=np.float64)))
    else:
        t, q, qd, qdd, qT, qdT = _autodiff_tables(path, plant, S, dt)
    if q.shape[1] != plant.n_dof:
        raise ValueError(
            f"trajectory gives {q.shape[1]} joints, plant {plant.name!r} has {plant.n_dof}"
        )
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qdd))):
        raise ValueError("trajectory is not finite in joint space (outside the workspace?)")
    scale = max(1.0, float(np.max(np.abs(q))))
    if np.max(np.abs(qT - q[0])) > 1e-9 * scale or np.max(np.abs(qdT - qd[0])) > 1e-9 * scale:
        raise ValueError(
            "the reference is not T-periodic: q_d(T) − q_d(0) = "
            f"{(qT - q[0]).tolist()}, q̇_d(T) − q̇_d(0) = {(qdT - qd[0]).tolist()}"
        )
    return Reference(q=q, qd=qd, qdd=qdd, t=t)


def steps_per_period(T: float, dt: float) -> int:
    """S = T/dt, which must be a whole number."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt} must be a finite time step > 0 (s)")
    S = int(round(T / dt))
    if S < 1 or abs(S * dt - T) > 1e-9 * max(T, 1.0):
        raise ValueError(
            f"the period T = {T} s is not a whole number of steps dt = {dt} s (T/dt = {T / dt:.6g}); "
            "choose dt that divides T"
        )
    return S

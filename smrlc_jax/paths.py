"""Periodic reference paths from data: CSV waypoints in joint space, or in Cartesian space
through inverse kinematics (``[trajectory] kind = "joint_csv" | "cartesian_csv"``).

Joint space (``joint_csv``): rows (t, q_1 … q_n), rad or m per joint. The rows are closed into one
period (``close_rows``) and interpolated by the periodic cubic spline q_d(t) (``JointSpline``):
C² (q_d, q̇_d, q̈_d continuous, across the wrap t = T ≡ 0 too), through every waypoint. Its second
derivatives solve a cyclic tridiagonal system (``periodic_cubic``), in NumPy when the file is
read; the simulation samples it on its own grid t_k = k·dt through ``trajectory.reference``.

Cartesian space (``cartesian_csv``): rows (t, x, y[, z]) of end-effector positions in m, as many
coordinates as the plant's forward kinematics gives. Each row is turned into joints by damped
least squares (``dls_ik``) along the path, warm-started from the previous row (the first from the
plant's analytic inverse kinematics, or a ``q0`` key); the joints then go through the same spline,
so q̇_d and q̈_d are those of the robot's joint motion. Between rows the end effector follows the
forward kinematics of the joint spline, not a Cartesian spline: give rows densely where the path
curves.

With orientations (rows t, x, y, z, qw, qx, qy, qz: a unit quaternion per row, normalised when
read), for plants of six or more joints with a ``site_rotation``: each quaternion becomes the
rotation matrix R_d, and the IK (``dls_pose_ik``) drives the 6-vector residual
[p − FK(q) (m); w · log(R_d R(q)ᵀ) (rad, scaled by ``orientation_weight`` w in m/rad)] to zero,
the rotation vector of R_d R(q)ᵀ taken on rotation matrices (a quaternion's sign plays no part).

Every check of the data is a ``ConfigError`` naming the file and, where there is one, the line,
column, joint and time, raised before any simulation.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from smrlc_jax.validate import ConfigError, check_keys, choice, number

MIN_WAYPOINTS = 4
"""Fewest distinct waypoints of a period (the closing row not counted)."""

CLOSE_TOL = 1e-6
"""Default ``close_tol``: how far (rad or m, per column) the last row may be from the first."""

BLEND = 0.1
"""Default ``blend`` (fraction of the period) with ``close = "blend"``."""

IK_TOL = 1e-6
"""Default ``ik_tol`` (m): the largest position residual |p − FK(q)| accepted after the IK."""

SIGMA_MIN = 1e-2
"""Default ``sigma_min``: the smallest singular value of the position Jacobian ∂FK/∂q (m/rad for
a revolute joint, 1 for a prismatic one) accepted along the path; below it the path is refused as
passing near a singularity."""

IK_DAMPING = 1e-3
"""λ (m) of the damped least-squares step Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ r."""

IK_ITERATIONS = 20
"""DLS iterations per row (warm-started from the previous row's joints)."""

IK_FIRST_ITERATIONS = 200
"""DLS iterations at the first row (started from the analytic IK or ``q0``) and at the first row
of every later chunk."""

ORIENTATION_WEIGHT = 0.1
"""Default ``orientation_weight`` w (m/rad): the orientation error enters the IK residual as
w · e (e in rad), so 1 rad of tool rotation weighs as much as 0.1 m of tool displacement."""

IK_TOL_RAD = 1e-6
"""Default ``ik_tol_rad`` (rad): the largest orientation residual |log(R_d R(q)ᵀ)| accepted."""

QUAT_MIN_NORM = 1e-6
"""A quaternion row with norm below this is refused (it names no orientation)."""

IK_CHUNK = 128
"""Rows per call of the compiled IK (the last chunk padded with its last row): one compilation
per plant, whatever the number of rows."""

CLOSE_CHOICES = ("exact", "blend")

_COMMON_KEYS = {"file", "sha256", "T", "close", "blend", "close_tol", "v_max", "a_max"}
KEYS = {
    "joint_csv": _COMMON_KEYS,
    "cartesian_csv": _COMMON_KEYS
    | {"q0", "ik_tol", "sigma_min", "orientation_weight", "ik_tol_rad"},
}
"""The [trajectory] keys of each kind (besides ``kind``)."""

_CARTESIAN = ("x", "y", "z")
_QUATERNION = ("qw", "qx", "qy", "qz")
_ORIENTATION = {"qw", "qx", "qy", "qz", "roll", "pitch", "yaw", "rx", "ry", "rz", "ox", "oy", "oz"}


# --- the periodic cubic spline ----------------------------------------------------------------


def cyclic_tridiagonal(lower, diag, upper, rhs):
    """Solve the cyclic tridiagonal system lower_i x_{i−1} + diag_i x_i + upper_i x_{i+1} = rhs_i,
    indices mod K, by Sherman-Morrison on the Thomas algorithm.

    lower, diag, upper: (K,) with K ≥ 3; rhs: (K, n). Returns x, (K, n). Needs a diagonally
    dominant matrix (the spline's is: diag_i = 2 (lower_i + upper_i))."""
    lower, diag, upper = (np.asarray(v, np.float64) for v in (lower, diag, upper))
    rhs = np.asarray(rhs, np.float64)
    K = diag.shape[0]
    gamma = -diag[0]
    b = diag.copy()
    b[0] -= gamma
    b[-1] -= lower[0] * upper[-1] / gamma
    u = np.zeros(K)
    u[0], u[-1] = gamma, upper[-1]
    cols = np.concatenate([rhs, u[:, None]], axis=1)  # solve B y = rhs and B z = u together
    cp = np.empty(K)
    dp = np.empty_like(cols)
    cp[0] = upper[0] / b[0]
    dp[0] = cols[0] / b[0]
    for i in range(1, K):
        den = b[i] - lower[i] * cp[i - 1]
        cp[i] = upper[i] / den
        dp[i] = (cols[i] - lower[i] * dp[i - 1]) / den
    sol = np.empty_like(cols)
    sol[-1] = dp[-1]
    for i in range(K - 2, -1, -1):
        sol[i] = dp[i] - cp[i] * sol[i + 1]
    y, z = sol[:, :-1], sol[:, -1]
    v0, v1 = 1.0, lower[0] / gamma  # v = (1, 0, …, 0, lower_0/γ)
    factor = (v0 * y[0] + v1 * y[-1]) / (1.0 + v0 * z[0] + v1 * z[-1])
    return y - z[:, None] * factor[None, :]


def periodic_cubic(t, y):
    """Coefficients of the periodic cubic spline through (t_i, y_i), i = 0..K, y_K = y_0.

    t: (K+1,) strictly increasing knots (s), t_K − t_0 the period; y: (K+1, n). Returns c of
    shape (K, 4, n): on [t_i, t_{i+1}], q(t) = c0 + c1 τ + c2 τ² + c3 τ³ with τ = t − t_i. The
    second derivatives m_i at the knots solve, with indices mod K and h_i = t_{i+1} − t_i,
    h_{i−1} m_{i−1} + 2 (h_{i−1} + h_i) m_i + h_i m_{i+1} = 6 (d_i − d_{i−1}), d_i the slopes
    (y_{i+1} − y_i)/h_i: q, q̇ and q̈ are then continuous at every knot and across the wrap."""
    t = np.asarray(t, np.float64)
    y = np.asarray(y, np.float64)
    h = np.diff(t)
    d = np.diff(y, axis=0) / h[:, None]
    hp = np.roll(h, 1)
    m = cyclic_tridiagonal(hp, 2 * (hp + h), h, 6 * (d - np.roll(d, 1, axis=0)))
    m1 = np.roll(m, -1, axis=0)
    c1 = d - h[:, None] * (2 * m + m1) / 6
    c3 = (m1 - m) / (6 * h[:, None])
    return np.stack([y[:-1], c1, m / 2, c3], axis=1)


@dataclass(frozen=True)
class JointSpline:
    """Periodic cubic spline q_d(t) through joint waypoints (``periodic_cubic``), period T.

    knots: (K+1,) s from 0 to T; points: (K+1, n) rad or m, the last row equal to the first.
    info: what reading the data found (source file, closing gap, IK residual, peak speeds), for
    the results record; it takes no part in equality or hashing."""

    T: float
    knots: tuple[float, ...]
    points: tuple[tuple[float, ...], ...]
    info: tuple[tuple[str, object], ...] = field(default=(), compare=False)

    def validate(self):
        t = np.asarray(self.knots, np.float64)
        q = np.asarray(self.points, np.float64)
        if q.ndim != 2 or q.shape[0] != t.shape[0]:
            raise ValueError(f"spline: {q.shape[0]} points for {t.shape[0]} knots; give one each")
        if t.shape[0] < MIN_WAYPOINTS + 1:
            raise ValueError(
                f"spline: {t.shape[0] - 1} waypoints; give at least {MIN_WAYPOINTS} (and the "
                "closing point)"
            )
        if not (t[0] == 0 and np.all(np.diff(t) > 0) and abs(t[-1] - self.T) <= 1e-12 * self.T):
            raise ValueError("spline: knots must increase from 0 to T")
        if not (np.all(np.isfinite(q)) and np.array_equal(q[0], q[-1])):
            raise ValueError("spline: points must be finite and the last equal to the first")

    @functools.cached_property
    def coefficients(self) -> np.ndarray:
        """(K, 4, n) float64 (``periodic_cubic``)."""
        return periodic_cubic(self.knots, self.points)

    def joints(self, t):
        """q_d(t), shape (n,), for a scalar t (s) of any sign (the path repeats with period T)."""
        c = jnp.asarray(self.coefficients)
        kn = jnp.asarray(np.asarray(self.knots[:-1], np.float64))
        tm = jnp.mod(t, self.T)
        i = jnp.clip(jnp.searchsorted(kn, tm, side="right") - 1, 0, c.shape[0] - 1)
        tau = tm - kn[i]
        ci = c[i]
        return ci[0] + tau * (ci[1] + tau * (ci[2] + tau * ci[3]))

    def tabulate(self, t):
        """q_d, q̇_d, q̈_d at the times t (S,) s, each (S, n) float64 NumPy: the polynomials and
        their derivatives in closed form (``trajectory.reference`` samples the path by this)."""
        c = self.coefficients
        kn = np.asarray(self.knots[:-1], np.float64)
        tm = np.mod(np.asarray(t, np.float64), self.T)
        i = np.clip(np.searchsorted(kn, tm, side="right") - 1, 0, c.shape[0] - 1)
        tau = (tm - kn[i])[:, None]
        c0, c1, c2, c3 = (c[i, k] for k in range(4))
        q = c0 + tau * (c1 + tau * (c2 + tau * c3))
        qd = c1 + tau * (2 * c2 + 3 * tau * c3)
        qdd = 2 * c2 + 6 * tau * c3
        return q, qd, qdd

    def extremes(self):
        """The exact peaks of |q̇_d| and |q̈_d| per joint and their times (s): four (n,) arrays
        (q̈ is linear on each interval: its peak is at a knot; q̇ peaks at a knot or where q̈ = 0)."""
        c = self.coefficients
        t = np.asarray(self.knots, np.float64)
        h = np.diff(t)[:, None]
        m = 2 * c[:, 2]  # q̈ at the knots
        i_a = np.argmax(np.abs(m), axis=0)
        cols = np.arange(c.shape[2])
        a_peak, a_time = np.abs(m[i_a, cols]), t[i_a]
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(c[:, 3] != 0, -c[:, 2] / (3 * c[:, 3]), 0.0)
        tau = np.where((tau > 0) & (tau < h), tau, 0.0)
        v_in = c[:, 1] + 2 * c[:, 2] * tau + 3 * c[:, 3] * tau**2  # interior extremum (or knot)
        cand = np.concatenate([np.abs(c[:, 1]), np.abs(v_in)], axis=0)
        times = np.concatenate([np.repeat(t[:-1, None], c.shape[2], 1), t[:-1, None] + tau])
        i_v = np.argmax(cand, axis=0)
        return cand[i_v, cols], times[i_v, cols], a_peak, a_time


def spline_path(t, q, info=()) -> JointSpline:
    """A ``JointSpline`` through (t_i, q_i), i = 0..K: t (K+1,) s increasing from any start, q
    (K+1, n) with q_K = q_0 (the closing row). The times are shifted to start at 0."""
    t = np.asarray(t, np.float64)
    t = t - t[0]
    q = np.asarray(q, np.float64)
    path = JointSpline(
        T=float(t[-1]),
        knots=tuple(float(x) for x in t),
        points=tuple(tuple(float(x) for x in row) for row in q),
        info=tuple(info),
    )
    path.validate()
    return path


def smoothstep(s):
    """The quintic smooth step 10 s³ − 15 s⁴ + 6 s⁵ on [0, 1] (0 → 1, zero slope and curvature
    at both ends), clipped outside."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


# --- reading and checking the data ------------------------------------------------------------


def _fmt(x) -> str:
    return f"{float(x):.6g}"


def read_rows(path: Path, label: str):
    """(header, values (R, C) float64, line numbers (R,)) of a CSV file with a header row.

    Blank lines and lines starting with '#' are skipped. label: how messages name the file."""
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's byte-order mark dropped
    except FileNotFoundError:
        raise ConfigError(f"{label}: no such file ({path})") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{label}: cannot read it ({err})") from None
    header, rows, lines = None, [], []
    for no, cells in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in cells]
        if not any(cells) or cells[0].startswith("#"):
            continue
        if header is None:
            if len(cells) == 1 and (";" in cells[0] or "\t" in cells[0]):
                raise ConfigError(
                    f"{label}: the header {cells[0]!r} is one column: separate the columns by "
                    "commas"
                )
            header = cells
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise ConfigError(f"{label}: column(s) {', '.join(dup)} appear twice in the header")
            continue
        if len(cells) != len(header):
            raise ConfigError(
                f"{label}: line {no} has {len(cells)} values, the header {len(header)} columns"
            )
        row = []
        for name, cell in zip(header, cells, strict=True):
            try:
                v = float(cell)
            except ValueError:
                raise ConfigError(
                    f"{label}: line {no}, column {name}: {cell!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise ConfigError(
                    f"{label}: line {no}, column {name} is {cell}: give finite numbers"
                )
            row.append(v)
        rows.append(row)
        lines.append(no)
    if header is None:
        raise ConfigError(f"{label}: the file is empty; give a header row (t, …) and waypoints")
    return header, np.asarray(rows, np.float64).reshape(len(rows), len(header)), lines


def joint_columns(header, plant, label: str) -> list[int]:
    """Indices of t and the joint columns in joint order: named q1..qn or by the plant's joints."""
    n = plant.n_dof
    generic = [f"q{i + 1}" for i in range(n)]
    names = list(plant.joint_names)
    both = f"t,{','.join(generic)}" + (f" (or t,{','.join(names)})" if names != generic else "")
    if "t" not in header:
        raise ConfigError(
            f"{label}: missing column t (the header is {','.join(header)}; give {both})"
        )
    rest = [h for h in header if h != "t"]
    if len(rest) != n:
        raise ConfigError(
            f"{label}: {len(rest)} joint column(s) ({','.join(rest)}), but plant {plant.name!r} "
            f"has {n} joints; give {both}"
        )
    for scheme in (generic, names):
        if set(rest) == set(scheme):
            return [header.index("t")] + [header.index(c) for c in scheme]
    scheme = names if set(rest) & set(names) else generic
    missing = [c for c in scheme if c not in rest]
    extra = [c for c in rest if c not in scheme]
    raise ConfigError(
        f"{label}: missing column(s) {','.join(missing)} (unknown: {','.join(extra)}); give {both}"
    )


def cartesian_columns(header, plant, m: int, label: str) -> tuple[list[int], list[int] | None]:
    """Indices of t and the m position columns (x, y[, z]), and of the quaternion columns
    (qw, qx, qy, qz) when the header has orientation columns (else None)."""
    coords = list(_CARTESIAN[:m])
    want = f"t,{','.join(coords)}"
    orient = [h for h in header if h.lower() in _ORIENTATION]
    quat = None
    if orient:
        can = plant.n_dof >= 6 and m == 3 and getattr(plant, "site_rotation", None) is not None
        if not can:
            why = (
                f"orientations need a robot with six or more joints, plant {plant.name!r} has "
                f"{plant.n_dof}"
                if plant.n_dof < 6
                else f"plant {plant.name!r} has no orientation kinematics (site_rotation; the "
                "chain plant of a MuJoCo model gives it)"
            )
            raise ConfigError(
                f"{label}: column(s) {','.join(orient)}: {why}; give positions ({want})"
            )
        other = [h for h in orient if h not in _QUATERNION]
        if other:
            raise ConfigError(
                f"{label}: column(s) {','.join(other)}: orientations are read as a unit "
                f"quaternion; give {want},{','.join(_QUATERNION)} (scalar first)"
            )
        gone = [c for c in _QUATERNION if c not in header]
        if gone:
            raise ConfigError(
                f"{label}: missing column(s) {','.join(gone)} of the quaternion; give "
                f"{want},{','.join(_QUATERNION)} (or positions alone, {want})"
            )
        quat = [header.index(c) for c in _QUATERNION]
        coords += list(_QUATERNION)
    missing = [c for c in ["t", *coords] if c not in header]
    extra = [h for h in header if h not in ["t", *coords]]
    if missing or extra:
        raise ConfigError(
            f"{label}: "
            + "; ".join(
                ([f"missing column(s) {','.join(missing)}"] if missing else [])
                + (
                    [
                        f"unknown column(s) {','.join(extra)} (the end effector of plant "
                        f"{plant.name!r} has {m} coordinates)"
                    ]
                    if extra
                    else []
                )
            )
            + f"; give {want}" + (f",{','.join(_QUATERNION)}" if quat else "")
        )
    return [header.index(c) for c in ["t", *coords[:m]]], quat


def check_times(t, lines, label: str) -> None:
    """Strictly increasing times; enough rows."""
    if t.shape[0] < 2:
        raise ConfigError(
            f"{label}: {t.shape[0]} waypoint(s); give at least {MIN_WAYPOINTS} (a periodic spline)"
        )
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ConfigError(
            f"{label}: times must increase: line {lines[i]} has t = {_fmt(t[i])} s after "
            f"t = {_fmt(t[i - 1])} s on line {lines[i - 1]}"
        )


def close_rows(t, y, *, T, close, blend, tol, columns, units, label):
    """The rows as one closed period: (t from 0 to T, y with its last row equal to the first,
    the gap y_last − y_first per column before closing, or None when T adds the closing row).

    Without T (or T = the rows' span) the last row must repeat the first within ``tol``; with
    ``close = "blend"`` the gap g is taken out over the last ``blend`` fraction of the period:
    y_i ← y_i − g · smoothstep((t_i − (1 − blend) T) / (blend T)). With T longer than the span,
    the first row is repeated at t = T (the spline closes the path over the remaining time)."""
    t = np.asarray(t, np.float64) - t[0]
    y = np.array(y, np.float64)
    span = float(t[-1])
    gap = None
    if T is not None and T > span * (1 + 1e-9):
        if close == "blend":
            raise ConfigError(
                f"[trajectory]: close = 'blend' blends the last row into the first, but T = "
                f"{_fmt(T)} s is longer than the rows' span {_fmt(span)} s (the first row repeats "
                "at T); leave out T or close"
            )
        t = np.append(t, T)
        y = np.concatenate([y, y[:1]], axis=0)
    else:
        if T is not None and T < span * (1 - 1e-9):
            raise ConfigError(
                f"[trajectory].T = {_fmt(T)} s is shorter than the rows' span {_fmt(span)} s; "
                "give the period (at least the span), or leave it out"
            )
        gap = y[-1] - y[0]
        if close == "exact":
            worst = int(np.argmax(np.abs(gap)))
            if abs(gap[worst]) > tol:
                per = ", ".join(
                    f"{c} {_fmt(g)} {u}" for c, g, u in zip(columns, gap, units, strict=True)
                )
                raise ConfigError(
                    f"{label}: the last row does not repeat the first (gap {per}; close_tol = "
                    f'{_fmt(tol)}): end on the first row\'s values, give close = "blend", or '
                    "give T (the period) when the rows stop before it"
                )
        else:
            start = (1 - blend) * span
            inside = np.flatnonzero((t > start) & (t < span))
            if inside.size == 0:
                raise ConfigError(
                    f"[trajectory].blend = {blend} covers no row before the last (the blend "
                    f"starts at t = {_fmt(start)} s); raise blend"
                )
            y = y - gap[None, :] * smoothstep((t - start) / (blend * span))[:, None]
        y[-1] = y[0]
    if t.shape[0] - 1 < MIN_WAYPOINTS:
        raise ConfigError(
            f"{label}: {t.shape[0] - 1} waypoint(s) per period; give at least {MIN_WAYPOINTS} "
            "(a periodic spline)"
        )
    return t, y, gap


def quaternion_matrices(quat, lines, label: str) -> np.ndarray:
    """Rotation matrices (R, 3, 3) of the quaternion rows quat (R, 4) = (w, x, y, z), each
    normalised first; a row of norm below ``QUAT_MIN_NORM`` is a ``ConfigError`` with its line."""
    quat = np.asarray(quat, np.float64)
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(~(norm >= QUAT_MIN_NORM))
    if bad.size:
        i = int(bad[0])
        raise ConfigError(
            f"{label}: line {lines[i]}: the quaternion (qw, qx, qy, qz) = "
            f"({', '.join(_fmt(x) for x in quat[i])}) has norm {_fmt(norm[i])}: give a unit "
            "quaternion (the tool's orientation)"
        )
    w, x, y, z = (quat / norm[:, None]).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotation_vector(R, xp=np):
    """The rotation vector (…, 3) rad of rotation matrices R (…, 3, 3): axis times angle θ in
    [0, π], from θ = atan2(|v|, (tr R − 1)/2) and v = vee((R − Rᵀ)/2) = sin θ · axis (exact to
    rounding for θ up to a few rad; the axis is ill-conditioned only near θ = π). xp: np or
    jnp."""
    v = 0.5 * xp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    s = xp.linalg.norm(v, axis=-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    theta = xp.arctan2(s, c)
    safe = xp.where(s > 1e-300, s, 1.0)
    return v * xp.where(s > 1e-300, theta / safe, 1.0)[..., None]


def rotation_exp(w) -> np.ndarray:
    """exp([w]×) (3, 3) of a rotation vector w (3,) rad (Rodrigues' formula)."""
    w = np.asarray(w, np.float64)
    theta = float(np.linalg.norm(w))
    if theta == 0:
        return np.eye(3)
    k = w / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * (K @ K)


def close_rotations(t, R, *, T, close, blend, tol, label):
    """The orientation rows as one closed period, the way ``close_rows`` closes the positions:
    (R (K+1, 3, 3) with the last equal to the first, the closing gap angle in rad or None).

    t: the rows' times (R,) s; R (R, 3, 3). With T longer than the span the first orientation is
    repeated at T; else the gap g = log(R_0 R_lastᵀ) must be within ``tol`` (rad) for
    ``close = "exact"``, or is taken out by R_i ← exp(s_i g) R_i with s_i the blend's smooth step."""
    t = np.asarray(t, np.float64) - t[0]
    R = np.array(R, np.float64)
    span = float(t[-1])
    if T is not None and T > span * (1 + 1e-9):
        return np.concatenate([R, R[:1]], axis=0), None
    g = rotation_vector(R[0] @ R[-1].T)
    angle = float(np.linalg.norm(g))
    if close == "exact":
        if angle > tol:
            raise ConfigError(
                f"{label}: the last row's orientation does not repeat the first (they differ by "
                f"{_fmt(angle)} rad; close_tol = {_fmt(tol)}): end on the first row's "
                'quaternion, give close = "blend", or give T (the period)'
            )
    else:
        start = (1 - blend) * span
        s = smoothstep((t - start) / (blend * span))
        R = np.stack([rotation_exp(si * g) @ Ri for si, Ri in zip(s, R, strict=True)])
    R[-1] = R[0]
    return R, angle


def check_limits(path: JointSpline, plant, v_max, a_max, t0: float = 0.0,
                 v_from_model: bool = False) -> None:  # fmt: skip
    """Refuse a spline whose peak |q̇_d| or |q̈_d| exceeds the per-joint limits (when given);
    t0: the file's first time (messages give times as in the file); v_from_model: v_max is the
    model's own velocity limit (the message says so)."""
    v_pk, v_t, a_pk, a_t = path.extremes()
    names, units = plant.joint_names, plant.joint_units
    for what, pk, tt, lim, sym, unit in (
        ("v_max", v_pk, v_t, v_max, "q̇", "/s"),
        ("a_max", a_pk, a_t, a_max, "q̈", "/s²"),
    ):
        if lim is None:
            continue
        ratio = pk / lim
        j = int(np.argmax(ratio))
        if ratio[j] > 1:
            model = what == "v_max" and v_from_model
            raise ConfigError(
                f"[trajectory].{what}: joint {names[j]} reaches |{sym}| = {_fmt(pk[j])} "
                f"{units[j]}{unit} at t = {_fmt(tt[j] + t0)} s, above its limit {_fmt(lim[j])} "
                f"{units[j]}{unit}"
                + (" (the model's velocity limit)" if model else "")
                + "; slow the path (a longer period) or "
                + (f"set {what} to override the model's limit" if model else f"raise {what}")
            )


# --- inverse kinematics -----------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("fk", "iterations", "first_iterations"))
def dls_ik(fk, points, q_first, q_rest, damping, iterations=IK_ITERATIONS,
           first_iterations=IK_FIRST_ITERATIONS):  # fmt: skip
    """Joints along a Cartesian path by damped least squares, warm-started row to row.

    fk: q (n,) ↦ position (m,), m; points: (R, m) m; q_first: (n,) the start of the first row's
    iterations; q_rest: (n,) the rest posture of a redundant robot (n > m); damping: λ (m). Each
    iteration is q ← q + Jᵀ (J Jᵀ + λ² I)⁻¹ (p − FK(q)), J = ∂FK/∂q by ``jax.jacfwd``, in a
    ``lax.scan`` of fixed length. With more joints than coordinates it adds the null-space step
    N (q_rest − q), N = I − J⁺J the exact projector (from the SVD of J): the iterations then
    converge to the solution nearest q_rest (locally), a function of the point alone, so that a
    closed path gives closed joints (plain warm-started least squares drifts along the null
    space around a loop). Returns (q (R, n), residual |p − FK(q)| (R,) m, smallest singular
    value of J (R,))."""
    jac = jax.jacfwd(fk)
    n, m = q_first.shape[0], points.shape[1]

    def solve(q, p, n_it):
        def it(q, _):
            J = jac(q)
            A = J @ J.T + damping**2 * jnp.eye(m, dtype=J.dtype)
            step = J.T @ jnp.linalg.solve(A, p - fk(q))
            if n > m:  # the null space: the last n − m right singular vectors
                V0 = jnp.linalg.svd(J, full_matrices=True)[2][m:]
                step = step + V0.T @ (V0 @ (q_rest - q))
            return q + step, None

        return jax.lax.scan(it, q, None, length=n_it)[0]

    q0 = solve(q_first, points[0], first_iterations)

    def row(q_prev, p):
        q = solve(q_prev, p, iterations)
        sv = jnp.linalg.svd(jac(q), compute_uv=False)
        return q, (q, jnp.linalg.norm(p - fk(q)), sv[-1])

    return jax.lax.scan(row, q0, points)[1]


def cartesian_to_joints(plant, t, p, lines, *, q0, ik_tol, sigma_min, label):
    """(q (R, n), max residual m, min singular value) of the rows p (R, m) by ``dls_ik``; the
    first row where the path leaves the workspace or nears a singularity is a ``ConfigError``."""
    R = p.shape[0]
    pad = np.concatenate([p, np.repeat(p[-1:], -R % IK_CHUNK, axis=0)])  # whole chunks
    parts = []
    with jax.enable_x64(True):
        if q0 is None:
            q_prev = plant.inverse_kinematics(jnp.asarray(p[0], jnp.float64))
        else:
            q_prev = jnp.asarray(q0, jnp.float64)
        q_rest = q_prev
        for k in range(0, pad.shape[0], IK_CHUNK):  # one program for any number of rows
            chunk = jnp.asarray(pad[k : k + IK_CHUNK], jnp.float64)
            parts.append(dls_ik(plant.forward_kinematics, chunk, q_prev, q_rest, IK_DAMPING))
            q_prev = parts[-1][0][-1]
        q, res, sig = (np.concatenate([np.asarray(x[i]) for x in parts])[:R] for i in range(3))
    out = (~np.isfinite(res)) | (res > ik_tol)
    near = (~np.isfinite(sig)) | (sig < sigma_min)
    bad = np.flatnonzero(out | near)
    if bad.size:
        i = int(bad[0])
        coords = ", ".join(_fmt(x) for x in p[i])
        where = f"the point ({coords}) m at t = {_fmt(t[i])} s (line {lines[i]})"
        if out[i]:
            raise ConfigError(
                f"{label}: {where} is outside the workspace of plant {plant.name!r}: the inverse "
                f"kinematics leaves a residual of {_fmt(res[i])} m (ik_tol = {_fmt(ik_tol)} m; "
                "if the point is within reach, give rows closer together or a better q0)"
            )
        raise ConfigError(
            f"{label}: {where} is near a singularity of plant {plant.name!r}: the Jacobian's "
            f"smallest singular value is {_fmt(sig[i])} (sigma_min = {_fmt(sigma_min)})"
        )
    return q, float(np.max(res)), float(np.min(sig))


@functools.partial(jax.jit, static_argnames=("fk", "rot", "iterations", "first_iterations"))
def dls_pose_ik(fk, rot, points, rotations, q_first, q_rest, damping, weight,
                iterations=IK_ITERATIONS, first_iterations=IK_FIRST_ITERATIONS):  # fmt: skip
    """Joints along a path of poses by damped least squares, warm-started row to row.

    fk: q (n,) ↦ position (3,) m; rot: q ↦ the end-effector axes R(q) (3, 3) in world
    coordinates; points: (R, 3) m; rotations: (R, 3, 3) the wanted axes R_d; q_first, q_rest,
    damping λ (m): as for ``dls_ik``; weight: w (m/rad). The residual is the 6-vector
    r = [p − FK(q); w e], e = log(R_d R(q)ᵀ) the rotation vector (rad), and the Jacobian
    J = [∂FK/∂q; w J_ω] (6, n), J_ω's column k the angular velocity vee(∂R/∂q_k R(q)ᵀ) (rad per
    unit of joint k), both by ``jax.jacfwd``: q ← q + Jᵀ (J Jᵀ + λ² I)⁻¹ r (to first order a joint
    step Δq turns R by J_ω Δq, and e shrinks by that), with the null-space step N (q_rest − q)
    when n > 6. Returns (q (R, n), position residual |p − FK(q)| (R,) m, orientation residual
    |e| (R,) rad, smallest singular value of J (R,), m/rad for revolute joints)."""
    jac_p, jac_r = jax.jacfwd(fk), jax.jacfwd(rot)
    n, m = q_first.shape[0], 6

    def linear(q, p, Rd):
        R = rot(q)
        S = jnp.einsum("ijk,lj->kil", jac_r(q), R)  # S_k = ∂R/∂q_k Rᵀ, skew: [ω_k]×
        Jw = jnp.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]])
        e = rotation_vector(Rd @ R.T, jnp)
        dp = p - fk(q)
        return jnp.concatenate([jac_p(q), weight * Jw]), jnp.concatenate([dp, weight * e]), dp, e

    def solve(q, p, Rd, n_it):
        def it(q, _):
            J, r, _, _ = linear(q, p, Rd)
            A = J @ J.T + damping**2 * jnp.eye(m, dtype=J.dtype)
            step = J.T @ jnp.linalg.solve(A, r)
            if n > m:  # the null space: the last n − m right singular vectors
                V0 = jnp.linalg.svd(J, full_matrices=True)[2][m:]
                step = step + V0.T @ (V0 @ (q_rest - q))
            return q + step, None

        return jax.lax.scan(it, q, None, length=n_it)[0]

    q0 = solve(q_first, points[0], rotations[0], first_iterations)

    def row(q_prev, pR):
        p, Rd = pR
        q = solve(q_prev, p, Rd, iterations)
        J, _, dp, e = linear(q, p, Rd)
        sv = jnp.linalg.svd(J, compute_uv=False)
        return q, (q, jnp.linalg.norm(dp), jnp.linalg.norm(e), sv[-1])

    return jax.lax.scan(row, q0, (points, rotations))[1]


def pose_to_joints(plant, t, p, R, lines, *, q0, ik_tol, ik_tol_rad, sigma_min, weight, label):
    """(q (R, n), max position residual m, max orientation residual rad, min singular value) of
    the poses p (R, 3), R (R, 3, 3) by ``dls_pose_ik``; the first row out of tolerance or near a
    singularity is a ``ConfigError`` with its time and line."""
    rows = p.shape[0]
    fill = -rows % IK_CHUNK
    pad_p = np.concatenate([p, np.repeat(p[-1:], fill, axis=0)])  # whole chunks
    pad_R = np.concatenate([R, np.repeat(R[-1:], fill, axis=0)])
    parts = []
    with jax.enable_x64(True):
        q_prev = jnp.asarray(q0, jnp.float64)
        q_rest = q_prev
        for k in range(0, pad_p.shape[0], IK_CHUNK):
            sl = slice(k, k + IK_CHUNK)
            parts.append(
                dls_pose_ik(
                    plant.forward_kinematics, plant.site_rotation,
                    jnp.asarray(pad_p[sl], jnp.float64), jnp.asarray(pad_R[sl], jnp.float64),
                    q_prev, q_rest, IK_DAMPING, weight,
                )  # fmt: skip
            )
            q_prev = parts[-1][0][-1]
        q, res, res_r, sig = (
            np.concatenate([np.asarray(x[i]) for x in parts])[:rows] for i in range(4)
        )
    out = (~np.isfinite(res)) | (res > ik_tol)
    out_r = (~np.isfinite(res_r)) | (res_r > ik_tol_rad)
    near = (~np.isfinite(sig)) | (sig < sigma_min)
    bad = np.flatnonzero(out | out_r | near)
    if bad.size:
        i = int(bad[0])
        coords = ", ".join(_fmt(x) for x in p[i])
        where = f"the pose at ({coords}) m, t = {_fmt(t[i])} s (line {lines[i]})"
        hint = "if the pose is within reach, give rows closer together or a better q0"
        if out[i] or out_r[i]:
            raise ConfigError(
                f"{label}: {where} is outside the workspace of plant {plant.name!r}: the inverse "
                f"kinematics leaves a residual of {_fmt(res[i])} m and {_fmt(res_r[i])} rad "
                f"(ik_tol = {_fmt(ik_tol)} m, ik_tol_rad = {_fmt(ik_tol_rad)} rad; {hint})"
            )
        raise ConfigError(
            f"{label}: {where} is near a singularity of plant {plant.name!r}: the 6 × "
            f"{plant.n_dof} Jacobian's smallest singular value is {_fmt(sig[i])} "
            f"(sigma_min = {_fmt(sigma_min)}, orientation rows weighted by orientation_weight)"
        )
    return q, float(np.max(res)), float(np.max(res_r)), float(np.min(sig))


# --- [trajectory] → path ----------------------------------------------------------------------


def _limits(key, value, plant) -> np.ndarray | None:
    if value is None:
        return None
    n = plant.n_dof
    vals = value if isinstance(value, list) else [value] * n
    if len(vals) != n:
        raise ConfigError(
            f"[trajectory].{key} has {len(vals)} entries; give {n} (one per joint "
            f"{list(plant.joint_names)}) or one"
        )
    return np.asarray([number(f"[trajectory].{key}", x, positive=True) for x in vals])


def from_table(kind: str, table: dict, plant, base_dir) -> tuple[JointSpline, dict]:
    """The path of a ``joint_csv`` or ``cartesian_csv`` [trajectory] table (``kind`` removed) and
    its resolved table (the keys as read, ``file`` absolute, ``sha256`` of the file)."""
    check_keys("trajectory", table, KEYS[kind])
    if "file" not in table:
        raise ConfigError(
            f"[trajectory].file is missing: kind = {kind!r} reads its rows from a CSV"
        )
    name = table["file"]
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(
            f"[trajectory].file = {name!r} must be a file name (relative to the config)"
        )
    file = (Path(base_dir) / name).resolve()
    label = f"[trajectory].file {name!r}"
    close = choice("[trajectory].close", table.get("close", "exact"), CLOSE_CHOICES)
    if "blend" in table and close != "blend":
        raise ConfigError('[trajectory].blend is only for close = "blend"')
    blend = number("[trajectory].blend", table.get("blend", BLEND), positive=True)
    if blend > 1:
        raise ConfigError(
            f"[trajectory].blend = {blend} must be at most 1 (a fraction of the period)"
        )
    tol = number("[trajectory].close_tol", table.get("close_tol", CLOSE_TOL), nonneg=True)
    T = number("[trajectory].T", table["T"], positive=True) if "T" in table else None
    v_max = _limits("v_max", table.get("v_max"), plant)
    a_max = _limits("a_max", table.get("a_max"), plant)
    v_from_model = v_max is None and plant.velocity_limit is not None
    if v_from_model:  # the model's own speed limits (a URDF's), unless [trajectory].v_max is given
        v_max = np.asarray(plant.velocity_limit, np.float64)
    if kind == "cartesian_csv":
        if plant.forward_kinematics is None:
            raise ConfigError(
                f"[trajectory].kind = 'cartesian_csv' needs forward kinematics; plant "
                f"{plant.name!r} has none: give a joint-space path (joint_csv)"
            )
        ik_tol = number("[trajectory].ik_tol", table.get("ik_tol", IK_TOL), positive=True)
        sigma_min = number("[trajectory].sigma_min", table.get("sigma_min", SIGMA_MIN), nonneg=True)
        weight = number(
            "[trajectory].orientation_weight",
            table.get("orientation_weight", ORIENTATION_WEIGHT),
            positive=True,
        )
        ik_tol_rad = number(
            "[trajectory].ik_tol_rad", table.get("ik_tol_rad", IK_TOL_RAD), positive=True
        )
        q0 = table.get("q0")
        if q0 is not None:
            if not isinstance(q0, list) or len(q0) != plant.n_dof:
                raise ConfigError(
                    f"[trajectory].q0 = {q0!r} must be a list of {plant.n_dof} joint positions "
                    f"{list(plant.joint_names)} (rad or m)"
                )
            q0 = [number("[trajectory].q0", x) for x in q0]
        elif plant.inverse_kinematics is None:
            raise ConfigError(
                f"[trajectory].q0 is missing: plant {plant.name!r} has no analytic inverse "
                "kinematics to start from; give q0 (joints near the first row's point)"
            )
    header, values, lines = read_rows(file, label)
    digest = hashlib.sha256(file.read_bytes()).hexdigest()
    if "sha256" in table and table["sha256"] != digest:
        raise ConfigError(
            f"{label}: its sha256 is {digest}, not the config's {table['sha256']!r} (the file "
            "changed since the config was written); update or remove [trajectory].sha256"
        )
    if kind == "joint_csv":
        cols = joint_columns(header, plant, label)
        col_names, units = list(plant.joint_names), list(plant.joint_units)
    else:
        with jax.enable_x64(True):
            q_any = jax.ShapeDtypeStruct((plant.n_dof,), jnp.float64)
            m = jax.eval_shape(plant.forward_kinematics, q_any).shape[0]  # coordinates of FK
        cols, quat = cartesian_columns(header, plant, m, label)
        col_names, units = list(_CARTESIAN[:m]), ["m"] * m
        given = [k for k in ("orientation_weight", "ik_tol_rad") if k in table]
        if quat is None and given:
            raise ConfigError(
                f"[trajectory].{given[0]} is only for rows with orientations: {label} has no "
                f"quaternion columns ({','.join(_QUATERNION)}); add them or remove {given[0]}"
            )
    t, y = values[:, cols[0]], values[:, cols[1:]]
    check_times(t, lines, label)
    t_c, y_c, gap = close_rows(
        t, y, T=T, close=close, blend=blend, tol=tol, columns=col_names, units=units, label=label
    )
    info = {"source": str(file), "sha256": digest, "rows": int(t.shape[0]),
            "waypoints": int(t_c.shape[0] - 1), "T": float(t_c[-1]), "close": close}  # fmt: skip
    if gap is not None:
        info["closing_gap"] = dict(zip(col_names, gap.tolist(), strict=True))
    R_c = None
    if kind == "cartesian_csv" and quat is not None:
        R_c, angle = close_rotations(
            t, quaternion_matrices(values[:, quat], lines, label), T=T, close=close,
            blend=blend, tol=tol, label=label,
        )  # fmt: skip
        if angle is not None:
            info["closing_gap"]["orientation_rad"] = angle
    if kind == "cartesian_csv":
        # every row of the period and the first again at T, warm-started from the last: the
        # joints must close as the points do (the same point after one period, the same q)
        rows_lines = lines[: t_c.shape[0] - 1] + [lines[-1] if gap is not None else lines[0]]
        if R_c is None:
            q, res, sig = cartesian_to_joints(
                plant, t_c + t[0], y_c, rows_lines, q0=q0, ik_tol=ik_tol, sigma_min=sigma_min,
                label=label,
            )  # fmt: skip
        else:
            if q0 is None:  # the analytic IK of the first position (checked above: one exists)
                with jax.enable_x64(True):
                    start = plant.inverse_kinematics(jnp.asarray(y_c[0], jnp.float64))
                    start = [float(x) for x in np.asarray(start)]
            q, res, res_rad, sig = pose_to_joints(
                plant, t_c + t[0], y_c, R_c, rows_lines, q0=start if q0 is None else q0,
                ik_tol=ik_tol, ik_tol_rad=ik_tol_rad, sigma_min=sigma_min, weight=weight,
                label=label,
            )  # fmt: skip
        jgap = q[-1] - q[0]
        j = int(np.argmax(np.abs(jgap)))
        if abs(jgap[j]) > max(tol, 1e-6):
            raise ConfigError(
                f"{label}: the joint path does not close: after one period joint "
                f"{plant.joint_names[j]} is {_fmt(jgap[j])} {plant.joint_units[j]} from where it "
                "started (the path winds around an axis or the IK changed branch); give a path "
                "whose joints return to their start"
            )
        info["ik_max_residual_m"] = res
        if R_c is not None:
            info["ik_max_orientation_residual_rad"] = res_rad
            info["orientation_weight"] = weight
        info["ik_min_singular_value"] = sig
        y_c = np.concatenate([q[:-1], q[:1]], axis=0)
    path = spline_path(t_c, y_c)
    check_limits(path, plant, v_max, a_max, t0=float(t[0]), v_from_model=v_from_model)
    if v_from_model:
        info["velocity_limit_from_model"] = v_max.tolist()
    v_pk, _, a_pk, _ = path.extremes()
    info["peak_speed"] = dict(zip(plant.joint_names, v_pk.tolist(), strict=True))
    info["peak_acceleration"] = dict(zip(plant.joint_names, a_pk.tolist(), strict=True))
    path = JointSpline(path.T, path.knots, path.points, info=tuple(info.items()))
    resolved = {"kind": kind, "file": str(file), "sha256": digest, "T": path.T, "close": close}
    if close == "blend":
        resolved["blend"] = blend
    resolved["close_tol"] = tol
    for key, lim in (("v_max", None if v_from_model else v_max), ("a_max", a_max)):
        if lim is not None:
            resolved[key] = lim.tolist()
    if kind == "cartesian_csv":
        resolved.update(ik_tol=ik_tol, sigma_min=sigma_min, **({"q0": q0} if q0 else {}))
        if R_c is not None:
            resolved.update(orientation_weight=weight, ik_tol_rad=ik_tol_rad)
    return path, resolved


def summary(info: dict) -> str:
    """One line on a path read from data (the ``info`` of a ``JointSpline``, or a results
    record's ``trajectory`` entry; missing entries print as '?')."""
    how = {"exact": "closed by its last row", "blend": "closed by a blend"}.get(
        info.get("close"), "?"
    )
    if "closing_gap" not in info and "close" in info:
        how = "closed over the time to T"
    out = (
        f"path: {Path(str(info.get('source', '?'))).name}, {info.get('waypoints', '?')} "
        f"waypoints over T = {info.get('T', '?')} s, {how}"
    )
    res, sig = info.get("ik_max_residual_m"), info.get("ik_min_singular_value")
    res_rad = info.get("ik_max_orientation_residual_rad")
    if isinstance(res, float) and isinstance(sig, float):
        out += f"; IK residual ≤ {res:.2g} m"
        if isinstance(res_rad, float):
            out += f" and {res_rad:.2g} rad"
        out += f", smallest singular value {_fmt(sig)}"
    return out

"""Frame conventions and rotations for the pure core.

World frame: right-handed, z up (ENU-like); body frame: x forward, y left, z up (FLU).
PX4 reports NED world / FRD body; the converters at the bottom are the only place that
knows about it, so everything past the autopilot boundary speaks ENU/FLU.

Planar rotations follow thesis eqs 3.1-3.3 and 3.10. Quaternions are (w, x, y, z),
Hamilton convention; ``q_wb`` rotates body vectors into the world (v_w = q v_b q*).

Yaw is canonically kept in [0, 2*pi): the thesis (section 3.1.1) publishes yaw setpoints
in that range to avoid the -pi/+pi jump. Differences of angles use :func:`angle_diff`.

Every function accepts plain sequences or numpy arrays. The planar rotations, the NED/ENU
vector swaps and the quaternion algebra (multiply, conjugate, normalise, rotate, thrust
axis, frame conversion) also broadcast over leading axes (shape ``(..., n)``); the
functions returning a matrix or a scalar take one quaternion. Angle wrapping returns
``float`` for scalar input and an array for array input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

TWO_PI = 2.0 * math.pi

ArrayLike = Sequence[float] | np.ndarray

# Fixed frame changes (both are rotations by pi, i.e. self-inverse):
#   T: world NED <-> ENU, v_enu = T v_ned: a half turn about the horizontal axis that
#      bisects north and east, (1, 1, 0)/sqrt(2). Quaternion (0, 1/sqrt2, 1/sqrt2, 0).
#   B: body FRD <-> FLU, v_flu = B v_frd: a half turn about body x. Quaternion (0, 1, 0, 0).
_S = math.sqrt(0.5)
Q_NED_TO_ENU = np.array([0.0, _S, _S, 0.0])
Q_FRD_TO_FLU = np.array([0.0, 1.0, 0.0, 0.0])
R_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


def _vec(v: Any, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ValueError(f"expected a {n}-vector (shape (..., {n})), got shape {a.shape}")
    return a


# --------------------------------------------------------------------------- planar


def rot_body_to_world(yaw_rad: float) -> np.ndarray:
    """Planar part of eq 3.1, ^w_b R(psi): body-frame 2-vectors into the world frame."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def rot_world_to_body(yaw_rad: float) -> np.ndarray:
    """Planar part of eq 3.2, ^b_w R(psi) = ^w_b R(-psi) = ^w_b R(psi)^T."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, s], [-s, c]])


def body_to_world(v_body: ArrayLike, yaw_rad: float) -> np.ndarray:
    """Eq 3.10: a body-frame 2-vector (or ``(N, 2)`` rows) expressed in the world frame."""
    return _vec(v_body, 2) @ rot_body_to_world(yaw_rad).T


def world_to_body(v_world: ArrayLike, yaw_rad: float) -> np.ndarray:
    """Eq 3.3: a world-frame 2-vector (e.g. the estimated force) in the body frame."""
    return _vec(v_world, 2) @ rot_world_to_body(yaw_rad).T


# --------------------------------------------------------------------------- angles


def wrap_2pi(a: Any) -> Any:
    """Wrap to [0, 2*pi), the thesis' fix for the +-pi jump of yaw setpoints.

    A tiny negative angle (e.g. -1e-17) would round to exactly 2*pi; it is returned as
    0.0 so the half-open range really holds. Non-finite input gives NaN.
    """
    if np.ndim(a) == 0:
        x = float(a)
        if not math.isfinite(x):
            return math.nan
        r = math.fmod(x, TWO_PI)  # exact, in (-2pi, 2pi)
        if r < 0.0:
            r += TWO_PI
        if r >= TWO_PI:
            r = 0.0
        return r + 0.0  # no -0.0
    x = np.asarray(a, dtype=float)
    with np.errstate(invalid="ignore"):
        r = np.fmod(x, TWO_PI)
    r = np.where(r < 0.0, r + TWO_PI, r)
    r = np.where(r >= TWO_PI, 0.0, r)
    return np.where(np.isfinite(x), r + 0.0, np.nan)


def wrap_pi(a: Any) -> Any:
    """Wrap to [-pi, pi) (so +pi maps to -pi). Non-finite input gives NaN.

    Both corrections below are exact (Sterbenz), so no value escapes the range.
    """
    if np.ndim(a) == 0:
        x = float(a)
        if not math.isfinite(x):
            return math.nan
        r = math.fmod(x, TWO_PI)
        if r >= math.pi:
            r -= TWO_PI
        elif r < -math.pi:
            r += TWO_PI
        return r + 0.0
    x = np.asarray(a, dtype=float)
    with np.errstate(invalid="ignore"):
        r = np.fmod(x, TWO_PI)
    r = np.where(r >= math.pi, r - TWO_PI, r)
    r = np.where(r < -math.pi, r + TWO_PI, r)
    return np.where(np.isfinite(x), r + 0.0, np.nan)


def wrap_pi_modulo(a: float) -> float:
    """``(a + pi) % 2pi - pi``: [-pi, pi) like :func:`wrap_pi`, but not exact: adding pi
    rounds ``a`` to the spacing of floats near pi (~4e-16). The simulated PX4 yaw controller
    (sim_bridge/autopilot.py) and its heading reports fly with this form, and every recorded
    map depends on its rounding, so it is kept as it was; new code uses :func:`wrap_pi`."""
    return (a + math.pi) % TWO_PI - math.pi


def wrap_pi_closed(a: float) -> float:
    """Wrap a finite scalar to (-pi, pi] (so -pi maps to +pi): the arm angles' range."""
    r = math.fmod(a, TWO_PI)
    if r <= -math.pi:
        r += TWO_PI
    elif r > math.pi:
        r -= TWO_PI
    return r + 0.0


def angle_diff(a: Any, b: Any) -> Any:
    """Shortest signed rotation from ``b`` to ``a``, in [-pi, pi)."""
    return wrap_pi(np.subtract(a, b))


def angle_between(u: np.ndarray, v: np.ndarray) -> float:
    """Signed rotation from planar vector ``u`` to ``v`` (counter-clockwise positive), in
    [-pi, pi]; neither needs to be a unit vector."""
    return math.atan2(u[0] * v[1] - u[1] * v[0], float(u @ v))


# --------------------------------------------------------------------------- quaternions


def quat_multiply(p: ArrayLike, q: ArrayLike) -> np.ndarray:
    """Hamilton product p (x) q: applying q first, then p."""
    p, q = _vec(p, 4), _vec(q, 4)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_multiply_tuple(p, q) -> tuple[float, float, float, float]:
    """Hamilton product p (x) q (q applied first) on plain tuples: the per-sample edges
    (arm IMUs, simulated sensors) call it hundreds of times a second, where numpy's
    per-call overhead is larger than the arithmetic. Same result as :func:`quat_multiply`."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw)


def quat_conjugate_tuple(q) -> tuple[float, float, float, float]:
    """(w, -x, -y, -z) on a plain tuple (the per-sample edges; see quat_multiply_tuple)."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_about_z_tuple(angle_rad: float) -> tuple[float, float, float, float]:
    """Rotation by ``angle_rad`` about z as a plain tuple (as :func:`quat_from_yaw`)."""
    return (math.cos(0.5 * angle_rad), 0.0, 0.0, math.sin(0.5 * angle_rad))


def quat_twist_z(q) -> float:
    """Angle of the twist about z of ``q`` (swing-twist decomposition), (-pi, pi].

    Exact for a pure z rotation; with a small swing it is the closest rotation about z.
    """
    return wrap_pi_closed(2.0 * math.atan2(q[3], q[0]))


def quat_unit_tuple(q) -> tuple[float, float, float, float] | None:
    """``q`` normalised, as a plain tuple; None for anything but a finite 4-vector of norm
    above 0.5 (a missing or corrupted attitude)."""
    if q is None or len(q) != 4:
        return None
    vals = [float(c) for c in q]
    n = math.sqrt(sum(c * c for c in vals))
    if not (math.isfinite(n) and n > 0.5):
        return None
    return (vals[0] / n, vals[1] / n, vals[2] / n, vals[3] / n)


def quat_nlerp_tuple(a, b, u: float) -> tuple[float, float, float, float]:
    """Normalised linear interpolation from unit ``a`` (u = 0) to unit ``b`` (u = 1) along
    the shorter arc; u outside [0, 1] extrapolates."""
    if a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
    q = [a[k] + u * (b[k] - a[k]) for k in range(4)]
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_conjugate(q: ArrayLike) -> np.ndarray:
    """(w, -x, -y, -z): the inverse rotation of a unit quaternion."""
    return _vec(q, 4) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: ArrayLike) -> np.ndarray:
    """Unit quaternion in the same direction (sign kept). Raises on a zero quaternion."""
    q = _vec(q, 4)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~(n > 0.0)) or not np.all(np.isfinite(n)):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return q / n


def quat_rotate(q: ArrayLike, v3: ArrayLike) -> np.ndarray:
    """Rotate ``v3`` by the unit quaternion ``q`` (q v q*); body -> world for ``q_wb``.

    ``q`` must already be unit (no normalisation here, so the hot path stays cheap).
    """
    q, v = _vec(q, 4), _vec(v3, 3)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_rotmat(q: ArrayLike) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion; columns are the body axes in the world."""
    w, x, y, z = (float(c) for c in _vec(q, 4).reshape(4))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(r: ArrayLike) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method, stable everywhere)."""
    m = np.asarray(r, dtype=float)
    if m.shape != (3, 3):
        raise ValueError(f"expected a 3x3 matrix, got shape {m.shape}")
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    i = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if i == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif i == 1:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif i == 2:
        s = 2.0 * math.sqrt(max(1.0 - m[0, 0] + m[1, 1] - m[2, 2], 0.0))
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 - m[0, 0] - m[1, 1] + m[2, 2], 0.0))
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = quat_normalize(q)
    return -out if out[0] < 0.0 else out


def quat_from_yaw(yaw_rad: float) -> np.ndarray:
    """Level attitude with the given heading (rotation about world z)."""
    h = 0.5 * float(yaw_rad)
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def yaw_from_quat(q_wb: ArrayLike) -> float:
    """Heading in [0, 2*pi) of the body x axis projected on the world xy plane.

    Correct for any tilt (it equals the ZYX Euler yaw). When the body x axis is vertical
    (pitch +-90 deg) the heading comes from the body y axis instead (minus 90 deg).
    """
    w, x, y, z = (float(c) for c in _vec(q_wb, 4).reshape(4))
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + w * z)
    if math.hypot(r00, r10) > 1e-9:
        return wrap_2pi(math.atan2(r10, r00))
    r01 = 2.0 * (x * y - w * z)
    r11 = 1.0 - 2.0 * (x * x + z * z)
    return wrap_2pi(math.atan2(-r01, r11))


def yaw_pi_from_quat(q_wb: ArrayLike) -> float:
    """ZYX Euler yaw in [-pi, pi] (MAVLink ATTITUDE's convention; :func:`yaw_from_quat` is
    the same angle in [0, 2 pi) and safe at pitch +-90 deg)."""
    w, x, y, z = (float(c) for c in q_wb)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def thrust_axis_world(q_wb: ArrayLike) -> np.ndarray:
    """Body z axis in the world frame, R(q) e3 (the direction of the rotors' thrust)."""
    if isinstance(q_wb, tuple) and len(q_wb) == 4:      # the per-tick hot path: no arrays
        w, x, y, z = (float(v) for v in q_wb)
        return np.array([2.0 * (x * z + w * y), 2.0 * (y * z - w * x),
                         1.0 - 2.0 * (x * x + y * y)])
    q = _vec(q_wb, 4)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)], axis=-1
    )


def quat_from_thrust_axis_and_yaw(axis_world3: ArrayLike, yaw_rad: float) -> np.ndarray:
    """The attitude whose body z axis is ``axis_world3`` and whose heading is ``yaw_rad``.

    Heading is defined as in :func:`yaw_from_quat` (projection of body x), so body x must
    lie in the vertical plane through c = (cos yaw, sin yaw, 0) and be orthogonal to the
    axis b3: b1 ~ |b3z| c - sign(b3z) (c . b3) e3. (The Mellinger-Kumar construction,
    b2 ~ b3 x c, defines heading differently and would not round-trip.) The axis is
    normalised; a horizontal axis (b3z = 0) has no such attitude and raises ValueError.
    Returns w >= 0.
    """
    b3 = _vec(axis_world3, 3).reshape(3)
    n = float(np.linalg.norm(b3))
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError("thrust axis must be a non-zero finite vector")
    b3 = b3 / n
    if abs(b3[2]) < 1e-9:
        raise ValueError("thrust axis is horizontal: heading of body x is undefined")
    c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    sgn = 1.0 if b3[2] > 0.0 else -1.0
    b1 = abs(b3[2]) * c - sgn * float(c @ b3) * np.array([0.0, 0.0, 1.0])
    b1 = b1 / np.linalg.norm(b1)
    b2 = np.cross(b3, b1)
    return rotmat_to_quat(np.column_stack([b1, b2, b3]))


def rotmat_to_quat_tuple(r: list[list[float]]) -> tuple[float, float, float, float]:
    """Rotation matrix (rows) -> unit quaternion (w, x, y, z), w >= 0, in plain floats: the
    emulated autopilot's own rounding (scalar Shepperd with the trace test first), on which
    every lock-step map depends; :func:`rotmat_to_quat` is the numpy one."""
    m00, m01, m02 = r[0]
    m10, m11, m12 = r[1]
    m20, m21, m22 = r[2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def px4_bodyz_to_attitude(axis: tuple[float, float, float],
                          yaw_rad: float) -> tuple[float, float, float, float]:
    """PX4's ``bodyzToAttitude`` (the emulated autopilot's attitude): body z along
    ``axis``, body x = (heading's y axis) x z, so the ZYX yaw of the result is exactly
    ``yaw_rad``. :func:`quat_from_thrust_axis_and_yaw` builds body x in the heading's
    vertical plane instead; the two agree to rounding for a thrust axis near vertical."""
    zx, zy, zz = axis
    n = math.sqrt(zx * zx + zy * zy + zz * zz)
    zx, zy, zz = zx / n, zy / n, zz / n
    yc = (-math.sin(yaw_rad), math.cos(yaw_rad), 0.0)
    # x = yc x z
    xx, xy, xz = yc[1] * zz - yc[2] * zy, yc[2] * zx - yc[0] * zz, yc[0] * zy - yc[1] * zx
    nx = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / nx, xy / nx, xz / nx
    # y = z x x
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return rotmat_to_quat_tuple([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])


def roll_pitch_from_quat(q: ArrayLike) -> tuple[float, float]:
    """ZYX Euler roll and pitch (rad) in the frame the quaternion lives in.

    For ``q_wb`` in ENU/FLU, positive pitch is nose DOWN (rotation about body y = left);
    the tilt safety check only needs magnitudes.
    """
    w, x, y, z = (float(c) for c in _vec(q, 4).reshape(4))
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    return roll, pitch


def tilt_from_quat(q_wb: ArrayLike) -> float:
    """Angle (rad) between the thrust axis and world up, independent of heading.

    ``atan2(|t_xy|, t_z)``, not ``acos(t_z)``: near level acos loses half the digits (a
    tilt of 5.4e-8 rad read 5.37e-8)."""
    t = thrust_axis_world(q_wb).reshape(3)
    return math.atan2(math.hypot(float(t[0]), float(t[1])), float(t[2]))


# --------------------------------------------------------------------------- NED <-> ENU


def ned_to_enu(v3: ArrayLike) -> np.ndarray:
    """World NED vector to ENU: (x_e, y_e, z_e) = (y_n, x_n, -z_n)."""
    v = _vec(v3, 3)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def enu_to_ned(v3: ArrayLike) -> np.ndarray:
    """World ENU vector to NED (the same swap; the map is its own inverse)."""
    v = _vec(v3, 3)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def frd_to_flu(v3: ArrayLike) -> np.ndarray:
    """Body FRD vector to FLU: (x, -y, -z)."""
    return _vec(v3, 3) * np.array([1.0, -1.0, -1.0])


def flu_to_frd(v3: ArrayLike) -> np.ndarray:
    """Body FLU vector to FRD (self-inverse)."""
    return _vec(v3, 3) * np.array([1.0, -1.0, -1.0])


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """PX4 yaw (clockwise from north) to ours (counter-clockwise from east), [0, 2pi)."""
    return wrap_2pi(math.pi / 2.0 - float(yaw_ned_rad))


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Our yaw to PX4's, [0, 2pi) (the same formula: the map is an involution)."""
    return wrap_2pi(math.pi / 2.0 - float(yaw_enu_rad))


def quat_ned_frd_to_enu_flu(q: ArrayLike) -> np.ndarray:
    """PX4 attitude (FRD body -> NED world) to ours (FLU body -> ENU world).

    R_enu_flu = T R_ned_frd B with T = :data:`R_NED_TO_ENU`, B = :data:`R_FRD_TO_FLU`
    (B maps FLU to FRD too, being self-inverse), i.e. q' = q_T (x) q (x) q_B.
    """
    return quat_multiply(quat_multiply(Q_NED_TO_ENU, _vec(q, 4)), Q_FRD_TO_FLU)


def quat_enu_flu_to_ned_frd(q: ArrayLike) -> np.ndarray:
    """Inverse of :func:`quat_ned_frd_to_enu_flu`: q = q_T* (x) q' (x) q_B*."""
    q_t_inv = quat_conjugate(Q_NED_TO_ENU)
    q_b_inv = quat_conjugate(Q_FRD_TO_FLU)
    return quat_multiply(quat_multiply(q_t_inv, _vec(q, 4)), q_b_inv)

"""The bend angle of a spring arm from its IMU's attitude and the body's, exact at any tilt.

Each BNO055 reports q_W'A (sensor -> its own world W': z up from gravity, heading its own:
IMUPLUS = the heading at mode entry, NDOF = magnetic). PX4 gives q_WB (body FLU -> world ENU).
The two worlds share z and differ by an unknown yaw d per arm: q_WA = Rz(d) q_W'A. The hinge
is about body z, so q_WA = q_WB Rz(theta) Rz(m) with m the IMU's mounting yaw on the arm
(``arms.mount_yaw_offset_deg``). Hence, exactly, for any tilt,

    Rz(theta) = q_WB^-1 (x) Rz(d) (x) q_W'A (x) Rz(-m),   theta = twist about z.

Subtracting Euler yaws, yaw(q_W'A) - yaw(q_WB) - m, is exact only when level: tilted 20 deg
with the arm at 20 deg it is ~1 deg off (0.15 N of spring force). Ignoring d in the product
instead turns the world offset into a rotation about the tilted gravity axis, off by ~1 deg
at 10 deg tilt for d = 90 deg. So d is estimated: on the first valid sample after each full
(re)initialisation of a sensor the arm is assumed at rest, at ``neutral_deg[i]``, and

    Rz(d) = twist_z(q_WB (x) Rz(neutral + m) (x) q_W'A^-1)   (exact at any tilt).

A level vehicle cannot separate d from the arm's rest angle (both are rotations about the
same vertical axis), so with a heading-relative IMU the rest angle is *defined* by this
alignment: keep the vehicle still and the guards untouched when the daemon starts, and call
:meth:`snamd.bno055.Bno055ArmSource.realign` when the vehicle is known to be at rest (on
the ground) to cancel the slow relative heading drift of two independent gyros. An error e
in m only enters at second order (through the tilt), e.g. 0.3 deg for e = 45 deg at 10 deg
tilt.
"""

from __future__ import annotations

from collections.abc import Sequence

from .frames import (
    quat_about_z_tuple,
    quat_conjugate_tuple,
    quat_multiply_tuple,
    quat_twist_z,
)


def heading_offset_rad(q_wb: Sequence[float], q_sensor: Sequence[float],
                       ref_angle_rad: float, mount_rad: float) -> float:
    """World yaw d with q_WA = Rz(d) q_W'A, given that the arm is at ``ref_angle_rad``."""
    target = quat_multiply_tuple(q_wb, quat_about_z_tuple(ref_angle_rad + mount_rad))
    return quat_twist_z(quat_multiply_tuple(target, quat_conjugate_tuple(q_sensor)))


def arm_angle_rad(q_wb: Sequence[float], q_sensor: Sequence[float], offset_rad: float,
                  mount_rad: float) -> float:
    """The arm's rotation about body z: twist_z(q_WB^-1 Rz(d) q_W'A Rz(-m)), (-pi, pi]."""
    m = quat_multiply_tuple(
        quat_multiply_tuple(quat_conjugate_tuple(q_wb), quat_about_z_tuple(offset_rad)),
        quat_multiply_tuple(q_sensor, quat_about_z_tuple(-mount_rad)))
    return quat_twist_z(m)


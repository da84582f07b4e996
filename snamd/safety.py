"""Pure safety checks the daemon applies between the core and PX4.

Each check is a function of its inputs only (no clocks, no I/O) so it is tested on its own
and the daemon only decides what to do with the verdict:

* :class:`SetpointGuard` - every setpoint is clamped into the geofence box and its jump
  from the previous setpoint sent is capped (a wild setpoint from a bad estimate must not
  throw the vehicle across the room). Velocity and acceleration feed-forwards are zeroed
  on the axes the fence clamps, so PX4 is not pushed into the fence.
* :func:`tilt_exceeded` - |roll| or |pitch| beyond the limit (the lab's code compared the
  signed angle, so a roll of -40 deg passed).
* :class:`OdometryWatch` - when the last valid (finite) odometry is older than the timeout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .frames import roll_pitch_from_quat
from .types import Odometry, Setpoint


@dataclass(frozen=True)
class GuardVerdict:
    setpoint: Setpoint
    fenced: bool        # a coordinate was clamped into the geofence
    step_capped: bool   # the jump from the previous setpoint was shortened


class SetpointGuard:
    def __init__(self, fence_min_enu_m, fence_max_enu_m, max_step_m: float):
        self.lo = tuple(float(v) for v in fence_min_enu_m)
        self.hi = tuple(float(v) for v in fence_max_enu_m)
        self.max_step_m = float(max_step_m)
        self.last: tuple[float, float, float] | None = None

    def reset(self, pos_enu_m=None) -> None:
        """Forget the previous setpoint (or start from ``pos_enu_m``, e.g. the vehicle)."""
        self.last = None if pos_enu_m is None else tuple(float(v) for v in pos_enu_m)

    def apply(self, sp: Setpoint) -> GuardVerdict:
        p = [float(v) for v in sp.pos_enu_m]
        vel = list(sp.vel_ff_enu_m_s)
        acc = list(sp.acc_ff_enu_m_s2)
        fenced = False
        for i in range(3):
            c = min(max(p[i], self.lo[i]), self.hi[i])
            if c != p[i]:
                fenced = True
                p[i] = c
                # do not push into the fence
                if (vel[i] > 0) == (c == self.hi[i]):
                    vel[i] = 0.0
                if (acc[i] > 0) == (c == self.hi[i]):
                    acc[i] = 0.0
        capped = False
        if self.last is not None:
            d = [p[i] - self.last[i] for i in range(3)]
            n = math.sqrt(sum(x * x for x in d))
            if n > self.max_step_m:
                capped = True
                s = self.max_step_m / n
                p = [self.last[i] + d[i] * s for i in range(3)]
        self.last = (p[0], p[1], p[2])
        out = replace(sp, pos_enu_m=(p[0], p[1], p[2]), vel_ff_enu_m_s=tuple(vel),
                      acc_ff_enu_m_s2=tuple(acc))
        return GuardVerdict(out, fenced, capped)


def tilt_exceeded(q_wb, max_tilt_rad: float) -> tuple[bool, float, float]:
    """(exceeded, roll, pitch): |roll| > max or |pitch| > max."""
    roll, pitch = roll_pitch_from_quat(q_wb)
    return (abs(roll) > max_tilt_rad or abs(pitch) > max_tilt_rad), roll, pitch


class OdometryWatch:
    """Tracks the time of the last valid odometry (finite, fresh, and changing).

    A frozen estimator (a hung EKF, a stuck motion-capture bridge) keeps publishing the same
    numbers with fresh timestamps; a live one never repeats a sample bit for bit (its noise
    alone changes the last digits), so identical position, velocity and attitude for longer
    than the timeout count as 'frozen'.
    """

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self.t_valid: float | None = None
        self._last_values: tuple | None = None
        self._t_changed: float | None = None

    def update(self, t_s: float, odom: Odometry | None, age_s: float) -> str | None:
        """None while usable; else why not: 'stale' (the newest sample is older than the
        timeout), 'frozen' (the same sample for longer than the timeout), 'non-finite' (only
        NaN/inf samples for longer than the timeout: a short burst is ridden out by the core
        holding its last setpoint) or 'missing'."""
        if self.t_valid is None:
            self.t_valid = t_s
        if odom is not None and age_s <= self.timeout_s and odom.is_finite():
            values = (odom.pos_enu_m, odom.vel_enu_m_s, odom.q_wb)
            if values != self._last_values or self._t_changed is None:
                self._last_values, self._t_changed = values, t_s
            elif t_s - self._t_changed > self.timeout_s:
                return "frozen"
            self.t_valid = t_s
            return None
        if odom is None:
            return "missing" if t_s - self.t_valid > self.timeout_s else None
        if age_s > self.timeout_s:
            return "stale"
        return "non-finite" if t_s - self.t_valid > self.timeout_s else None

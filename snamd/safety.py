"""Pure safety checks the daemon applies between the core and PX4.

Each check is a function of its inputs only (no clocks, no I/O) so it is tested on its own
and the daemon only decides what to do with the verdict:

* :class:`SetpointGuard` - a non-finite setpoint is never sent (the last good one is); every
  setpoint is clamped into the geofence box, its jump from the previous setpoint is capped
  and it is kept within a distance of the vehicle (a wild setpoint from a bad estimate must
  not throw the vehicle across the room); the velocity and acceleration feed-forwards are
  bounded, and zeroed on the axes the fence clamps, so PX4 is not pushed into the fence.
* :func:`tilt_exceeded` - |roll| or |pitch| beyond the limit (the lab's code compared the
  signed angle, so a roll of -40 deg passed).
* :class:`OdometryWatch` - when the last valid (finite) odometry is older than the timeout.
* :func:`end_verdict` - every reason the mission loop ends a mission, from one tick's
  :class:`LoopObservation`: go on, or (end reason, message, what the vehicle is told).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

from .frames import roll_pitch_from_quat
from .types import EndReason, Odometry, Setpoint


@dataclass(frozen=True)
class GuardVerdict:
    setpoint: Setpoint | None   # None: nothing safe to send (a non-finite first setpoint)
    fenced: bool = False        # a coordinate was clamped into the geofence
    step_capped: bool = False   # the jump from the previous setpoint was shortened
    offset_capped: bool = False  # pulled back to within max_offset_m of the vehicle
    ff_capped: bool = False     # a feed-forward was limited (or non-finite, zeroed)
    rejected: bool = False      # non-finite position/yaw: the last good setpoint instead


def _cap_norm(v: list[float], limit: float) -> tuple[list[float], bool]:
    bad = any(not math.isfinite(x) for x in v)
    v = [x if math.isfinite(x) else 0.0 for x in v]
    n = math.sqrt(sum(x * x for x in v))
    if n > limit:
        return [x * limit / n for x in v], True
    return v, bad


class SetpointGuard:
    def __init__(self, fence_min_enu_m, fence_max_enu_m, max_step_m: float, *,
                 max_offset_m: float = math.inf, max_vel_ff_m_s: float = math.inf,
                 max_acc_ff_m_s2: float = math.inf):
        self.lo = tuple(float(v) for v in fence_min_enu_m)
        self.hi = tuple(float(v) for v in fence_max_enu_m)
        self.max_step_m = float(max_step_m)
        self.max_offset_m = float(max_offset_m)
        self.max_vel = float(max_vel_ff_m_s)
        self.max_acc = float(max_acc_ff_m_s2)
        self.last: tuple[float, float, float] | None = None
        self.last_good: Setpoint | None = None

    def reset(self, pos_enu_m=None) -> None:
        """Forget the previous setpoint (or start from ``pos_enu_m``, e.g. the vehicle)."""
        self.last = None if pos_enu_m is None else tuple(float(v) for v in pos_enu_m)

    def apply(self, sp: Setpoint, vehicle_pos_enu_m=None) -> GuardVerdict:
        """The setpoint to send: finite, in the fence, near the vehicle, no wild jumps."""
        if not all(math.isfinite(v) for v in (*sp.pos_enu_m, sp.yaw_rad)):
            return GuardVerdict(self.last_good, rejected=True)
        p = [float(v) for v in sp.pos_enu_m]
        vel, cap_v = _cap_norm(list(sp.vel_ff_enu_m_s), self.max_vel)
        acc, cap_a = _cap_norm(list(sp.acc_ff_enu_m_s2), self.max_acc)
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
            p, capped = _within(p, self.last, self.max_step_m)
        offset = False
        if vehicle_pos_enu_m is not None:
            p, offset = _within(p, tuple(float(v) for v in vehicle_pos_enu_m),
                                self.max_offset_m)
        self.last = (p[0], p[1], p[2])
        yr = sp.yaw_rate_ff_rad_s if math.isfinite(sp.yaw_rate_ff_rad_s) else 0.0
        out = replace(sp, pos_enu_m=(p[0], p[1], p[2]), vel_ff_enu_m_s=tuple(vel),
                      acc_ff_enu_m_s2=tuple(acc), yaw_rate_ff_rad_s=yr)
        self.last_good = out
        return GuardVerdict(out, fenced, capped, offset, cap_v or cap_a)


def _within(p: list[float], ref: tuple[float, float, float],
            limit: float) -> tuple[list[float], bool]:
    """``p`` moved towards ``ref`` until it is at most ``limit`` from it."""
    d = [p[i] - ref[i] for i in range(3)]
    n = math.sqrt(sum(x * x for x in d))
    if n <= limit:
        return p, False
    s = limit / n
    return [ref[i] + d[i] * s for i in range(3)], True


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


class VehicleAction(enum.Enum):
    """What the vehicle is told when a mission ends (metrics.json's ``end_action``)."""

    NONE = "none"    # the pilot or PX4 has it (a mode switch, a disarm): never overridden
    HOLD = "hold"
    LAND = "land"


@dataclass(frozen=True)
class EndLimits:
    """The daemon's limits on a mission (daemon.yaml), as :func:`end_verdict` applies them."""

    max_tilt_deg: float
    odom_timeout_s: float
    end_action: VehicleAction       # when the core ends the mission (daemon.end_action)
    offboard_confirm_s: float = 3.0  # PX4's 1 Hz heartbeat must show OFFBOARD within this
    down_confirm_s: float = 0.5     # disarmed or on the ground this long: the mission is over


@dataclass(frozen=True)
class LoopObservation:
    """What the mission loop knows at the top of a tick, before the core is stepped."""

    since_start_s: float            # wall seconds since the mission clock started
    core_end: EndReason | None      # the core's end reason after its last step
    stall_fired: bool               # the stall guard has left offboard (from its thread)
    offboard: bool                  # PX4's heartbeat shows OFFBOARD now
    seen_offboard: bool             # it has shown OFFBOARD in this mission (this tick too)
    mode_name: str                  # PX4's flight mode, as the log says it
    stop_request: str | None        # SIGTERM/SIGINT: why
    armed: bool
    down_s: float                   # how long disarmed or on the ground (0 while flying)
    files_failed: str | None        # the first write error of the mission files
    odometry_problem: str | None    # OdometryWatch's verdict ('stale', 'frozen', ...)
    q_wb: tuple[float, float, float, float] | None   # attitude of finite odometry, or None


@dataclass(frozen=True)
class EndVerdict:
    end_reason: EndReason | None = None   # None: the mission goes on
    message: str = ""
    action: VehicleAction = VehicleAction.NONE

    @property
    def go_on(self) -> bool:
        return self.end_reason is None


GO_ON = EndVerdict()


def end_verdict(obs: LoopObservation, lim: EndLimits) -> EndVerdict:
    """Whether the mission goes on, else why it ends and what the vehicle is told; the first
    reason in this order wins:

    the core's own end (its last step; the loop acts on it on the next tick) -> the stall
    guard's Hold -> PX4 out of OFFBOARD (the pilot or a failsafe: nothing is commanded over
    them; never shown within ``offboard_confirm_s``: Hold) -> a stop request (Hold) ->
    disarmed or on the ground (nothing to command) -> the mission files failing (Hold) ->
    no valid odometry (Hold) -> |roll| or |pitch| beyond ``max_tilt_deg`` (Land)."""
    if obs.core_end is not None:
        return EndVerdict(obs.core_end, f"mission ended: {obs.core_end.value}", lim.end_action)
    if obs.stall_fired:          # it has asked PX4 for Hold; make sure of it
        return EndVerdict(EndReason.FAULT, "control loop stalled: left offboard",
                          VehicleAction.HOLD)
    if not obs.offboard:
        # the mode comes with PX4's 1 Hz heartbeat: right after the entry it may still
        # show the previous mode
        if obs.seen_offboard:
            return EndVerdict(EndReason.STOPPED, f"flight mode changed to {obs.mode_name}: "
                              "snamd stopped commanding; the map is kept", VehicleAction.NONE)
        if obs.since_start_s >= lim.offboard_confirm_s:
            return EndVerdict(EndReason.FAULT, "PX4 accepted OFFBOARD but its heartbeats did "
                              f"not show it within {lim.offboard_confirm_s:g} s",
                              VehicleAction.HOLD)
    if obs.stop_request:
        return EndVerdict(EndReason.STOPPED, obs.stop_request, VehicleAction.HOLD)
    if obs.down_s > lim.down_confirm_s:      # disarmed (kill switch) or on the ground
        what = "disarmed" if not obs.armed else "on the ground"
        return EndVerdict(EndReason.STOPPED, f"the vehicle is {what}: snamd stopped "
                          "commanding; the map is kept", VehicleAction.NONE)
    if obs.files_failed is not None:         # a map that cannot be written is no mission
        return EndVerdict(EndReason.FAULT, f"{obs.files_failed}: Hold (the files are valid "
                          "up to the failure)", VehicleAction.HOLD)
    if obs.odometry_problem is not None:
        return EndVerdict(EndReason.FAULT, f"odometry {obs.odometry_problem} for more than "
                          f"{lim.odom_timeout_s:g} s: Hold", VehicleAction.HOLD)
    if obs.q_wb is not None:
        bad, roll, pitch = tilt_exceeded(obs.q_wb, math.radians(lim.max_tilt_deg))
        if bad:
            return EndVerdict(EndReason.FAULT, f"tilt roll {math.degrees(roll):.1f} deg / "
                              f"pitch {math.degrees(pitch):.1f} deg beyond "
                              f"{lim.max_tilt_deg:g} deg: Land", VehicleAction.LAND)
    return GO_ON

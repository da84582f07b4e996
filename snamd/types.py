"""Plain data passed into and out of the core. Frames and units are in the names.

World frame: right-handed, z up (ENU-like), metres; yaw counter-clockwise from +x, radians.
Body frame: x forward, y left, z up.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np


class State(enum.IntEnum):
    """SNAM states. 1-3 are the thesis' Gamma values; the rest are ours."""

    IDLE = 0           # not flying / not yet started
    EXPLORATION = 1
    TACTILE_TURNING = 2
    TACTILE_TRAVERSAL = 3
    RECOVER = 4
    DONE = 5           # holding position, mission over (see EndReason)
    RETURN = 6         # given up: flying back to a safe point, the end reason decided


class EndReason(enum.Enum):
    LOOP_CLOSED = "loop_closed"
    MAX_TIME = "max_time"
    STUCK_GAVE_UP = "stuck_gave_up"
    FAULT = "fault"
    STOPPED = "stopped"     # the caller ended it (pilot, signal, end of recording)
    NOTHING_FOUND = "nothing_found"   # no contact within mission.search_radius_m of the start
    EXPLORED = "explored"   # explore mission: nothing left unexplored, back at the start


class Severity(enum.IntEnum):
    """How loud an event is logged (the values are the logging module's levels)."""

    INFO = 20
    WARNING = 30


class EventKind(enum.Enum):
    """What a mission event is about; its severity follows from the kind alone. The values
    are the kinds the flight recorder stores with each event."""

    STATE_CHANGE = "state"            # the state machine entered another state
    CONTACT = "contact"               # first contact, a new contact normal
    CORNER = "corner"                 # a concave corner, a wall's end (pivot)
    RECOVER_ATTEMPT = "recover_attempt"
    GIVE_UP = "give_up"               # stuck for good: the Return to the safe point
    RETURN_END = "return_end"         # the Return's outcome (arrived, touched, late)
    LOOP_CLOSED = "loop_closed"
    MAPPING = "mapping"               # mapping on / off (the force hysteresis)
    ODOMETRY_FAULT = "odometry_fault"  # the core holds on non-finite odometry
    ODOMETRY_BACK = "odometry_back"
    SAFETY = "safety"                 # a setpoint-guard reaction of the daemon
    ARMS = "arms"                     # the arm sensors report (started, back)
    ARMS_FAULT = "arms_fault"         # an arm sensor is stale, failed or implausible
    END = "end"                       # why the mission ended and what the vehicle was told
    EXPLORE = "explore"               # the explore mission: boundary, obstacles, lanes, home
    NOTE = "note"                     # any other line

    @property
    def severity(self) -> Severity:
        return Severity.WARNING if self in _WARNING_KINDS else Severity.INFO


# A recovery, a non-finite odometry burst the core rides out and the mission's end are the
# method at work (INFO, as log.txt has always shown them); the daemon's safety reactions and
# a failing arm sensor are what the operator is warned about.
_WARNING_KINDS = frozenset({EventKind.SAFETY, EventKind.ARMS_FAULT})


class MissionEvent(str):
    """One line of the mission's event log: its text (a ``str``, so log.txt, metrics.json
    and every reader of the text see the same line) and its :class:`EventKind`. Severity and
    counts are read from the kind, never from the text."""

    kind: EventKind

    def __new__(cls, kind: EventKind, text: str) -> MissionEvent:
        event = super().__new__(cls, text)
        event.kind = kind
        return event

    def __reduce__(self):
        return MissionEvent, (self.kind, str(self))

    @property
    def severity(self) -> Severity:
        return self.kind.severity


def recovery_count(events) -> int:
    """How many recoveries a mission's ``(t_s, event)`` log holds (read from the kinds)."""
    return sum(1 for _, e in events if e.kind is EventKind.RECOVER_ATTEMPT)


@dataclass(frozen=True)
class Odometry:
    """Vehicle state as the autopilot reports it, already in the core's ENU/FLU frames.

    ``q_wb`` is the attitude quaternion (w, x, y, z) rotating body FLU vectors into world
    ENU. ``yaw_rate_rad_s`` is the body z rate (counter-clockwise positive).
    ``specific_force_body_m_s2``: what the autopilot's accelerometer reads, body FLU
    (non-gravitational force per mass: +g on z when hovering level), or None when the
    autopilot sends none; with ``wrench.residual: accelerometer`` the external force
    estimate reads it instead of differentiating the velocity (snamd/wrench.py). It is not
    part of :meth:`is_finite`: a bad accelerometer sample only makes the estimate fall back
    to the velocity.
    """

    t_s: float
    pos_enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    q_wb: tuple[float, float, float, float]
    yaw_rate_rad_s: float
    specific_force_body_m_s2: tuple[float, float, float] | None = None

    def is_finite(self) -> bool:
        vals = (*self.pos_enu_m, *self.vel_enu_m_s, *self.q_wb, self.yaw_rate_rad_s, self.t_s)
        return all(math.isfinite(v) for v in vals)


@dataclass(frozen=True)
class ArmAngles:
    """Arm angles relative to the body (not yet minus neutral), radians, CCW positive.

    An entry of None is a missing or stale sensor. ``t_s`` is when they were sampled.
    """

    t_s: float
    angle_rad: tuple[float | None, ...]


@dataclass(frozen=True)
class Setpoint:
    """Offboard position + yaw setpoint in the world frame; yaw in [0, 2*pi).

    ``acc_ff_enu_m_s2`` is the acceleration feed-forward PX4 adds to its velocity loop
    (SET_POSITION_TARGET_LOCAL_NED's acceleration field): how the interaction controller
    applies the contact force through a position-controlled multicopter whose position
    loop alone gives only about 2 N per metre of setpoint error. ``vel_ff_enu_m_s`` is the
    velocity feed-forward PX4 adds to its position loop's output (the same message's
    velocity field), so a moving setpoint is tracked without a lag that PX4's velocity
    integrator would have to wind up to remove; ``yaw_rate_ff_rad_s`` likewise for yaw (the
    message's yaw_rate, PX4's yawspeed feed-forward).
    """

    pos_enu_m: tuple[float, float, float]
    yaw_rad: float
    acc_ff_enu_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_ff_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rate_ff_rad_s: float = 0.0


@dataclass(frozen=True)
class WrenchEstimate:
    """External planar force on the vehicle (what the obstacle does to it)."""

    f_body_n: tuple[float, float]          # as estimated, body frame
    f_world_n: tuple[float, float]
    cov_body_n2: tuple[float, float, float, float]   # row-major 2x2
    f_filtered_body_n: tuple[float, float]  # what the state machine sees
    source: str                            # "fused", "odometry", "arms"
    arms_ok: int                           # arms that contributed


@dataclass
class StepOutput:
    setpoint: Setpoint | None
    state: State
    new_map_points: np.ndarray                      # (N, 3) world frame, metres
    wrench: WrenchEstimate
    events: list[MissionEvent] = field(default_factory=list)
    end_reason: EndReason | None = None
    contact_normal_body: tuple[float, float] | None = None  # C_n as a unit vector
    move_dir_body: tuple[float, float] | None = None        # lambda as a unit vector
    yaw_rate_filtered_rad_s: float = 0.0

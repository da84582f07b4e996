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


@dataclass(frozen=True)
class Odometry:
    """Vehicle state as the autopilot reports it, already in the core's ENU/FLU frames.

    ``q_wb`` is the attitude quaternion (w, x, y, z) rotating body FLU vectors into world
    ENU. ``yaw_rate_rad_s`` is the body z rate (counter-clockwise positive).
    """

    t_s: float
    pos_enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    q_wb: tuple[float, float, float, float]
    yaw_rate_rad_s: float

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
    events: list[str] = field(default_factory=list)
    end_reason: EndReason | None = None
    contact_normal_body: tuple[float, float] | None = None  # C_n as a unit vector
    move_dir_body: tuple[float, float] | None = None        # lambda as a unit vector
    yaw_rate_filtered_rad_s: float = 0.0

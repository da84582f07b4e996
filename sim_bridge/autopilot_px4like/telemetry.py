"""The telemetry PX4 streams, on the sim autopilot's schedule (sim time).

Streams (defaults; SET_MESSAGE_INTERVAL changes them, 250 Hz at most): LOCAL_POSITION_NED,
ODOMETRY, ATTITUDE, ATTITUDE_QUATERNION at the stream rate (50 Hz); SYS_STATUS 2 Hz
(gyro, accel, mag, abs pressure, vision position, AHRS, pre-arm check; vision position
and pre-arm check are unhealthy while odometry is NaN); EXTENDED_SYS_STATE 5 Hz;
BATTERY_STATUS 1 Hz; HOME_POSITION on request and once after arming. HEARTBEAT is sent
by the process on the wall clock. ODOMETRY: frame_id LOCAL_NED, quaternion body FRD ->
NED, velocity in ``child_frame_id`` (``body_frd``: MAV_FRAME_BODY_FRD as older PX4;
``local_ned``: MAV_FRAME_LOCAL_NED as PX4 >= 1.14's EKF2 does). Body rates: the planar
model only has a yaw rate (roll/pitch rates are reported 0); the tilt is what the
controller's force implies.

Position: x_ned = y_enu, y_ned = x_enu (no offset); the EKF origin is not on the ground:
z = ``ground_z_ned_m`` - height.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from snamd.frames import (
    enu_to_ned,
    quat_conjugate,
    quat_enu_flu_to_ned_frd,
    quat_rotate,
    roll_pitch_from_quat,
    wrap_pi_modulo,
    yaw_pi_from_quat,
)
from snamd.types import Odometry

from ..plant import Plant, PlantStep
from .commander import Commander, finite
from .faults import Faults
from .modes import base_mode, px4_custom_mode

_M = mavlink
STREAM_MIN_INTERVAL_S = 0.004          # 250 Hz cap per stream (sim time)
MSG_ID_PROTOCOL_VERSION = 300          # not in pymavlink's common dialect

OdomNed = tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], float]


def quat_enu_flu_to_ned_frd_tuple(q_wb_enu_flu: Sequence[float]) -> tuple[float, ...]:
    """Core attitude (FLU -> ENU) to PX4's (FRD -> NED), w >= 0 (snamd.frames' inverse of
    ``quat_ned_frd_to_enu_flu``, sign-normalised as PX4 publishes it)."""
    q = quat_enu_flu_to_ned_frd(np.asarray(q_wb_enu_flu, dtype=float))
    if q[0] < 0.0:
        q = -q
    return tuple(float(c) for c in q)


def euler_zyx(q: Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a unit quaternion, yaw in [-pi, pi] (ATTITUDE's convention)."""
    w, x, y, z = (float(c) for c in q)
    roll, pitch = roll_pitch_from_quat((w, x, y, z))
    return roll, pitch, yaw_pi_from_quat((w, x, y, z))


def yaw_ned_from_enu(yaw_enu_rad: float) -> float:
    """PX4 heading in [-pi, pi) from the core's yaw."""
    return wrap_pi_modulo(math.pi / 2.0 - yaw_enu_rad)


class Telemetry:
    """The message schedule and the encoders; ``send`` puts a message on the link."""

    def __init__(self, plant: Plant, commander: Commander, faults: Faults, *,
                 ground_z_ned_m: float, stream_rate_hz: float, odometry_velocity_frame: str,
                 send: Callable[[Any], None], mav: Any):
        self.plant = plant
        self.cmd = commander
        self.faults = faults
        self.ground_z_ned_m = ground_z_ned_m
        self.velocity_frame = odometry_velocity_frame
        self._send = send
        self._mav = mav
        self._latest_odom: Odometry | None = None
        self._q_true = (1.0, 0.0, 0.0, 0.0)
        self.set_home()
        fast = 1.0 / stream_rate_hz
        M = _M
        self.default_intervals: dict[int, float | None] = {
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: fast,
            M.MAVLINK_MSG_ID_ODOMETRY: fast,
            M.MAVLINK_MSG_ID_ATTITUDE: fast,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: fast,
            M.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
            M.MAVLINK_MSG_ID_HOME_POSITION: None,
        }
        # msg id -> [interval_s or None, next due sim time]
        self.streams: dict[int, list[Any]] = {
            k: [v, 0.0] for k, v in self.default_intervals.items()}
        self.next_due_t = 0.0
        self.senders: dict[int, Callable[[], None]] = {
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.send_local_position,
            M.MAVLINK_MSG_ID_ODOMETRY: self.send_odometry,
            M.MAVLINK_MSG_ID_ATTITUDE: self.send_attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.send_attitude_quaternion,
            M.MAVLINK_MSG_ID_SYS_STATUS: self.send_sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.send_extended_sys_state,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self.send_battery_status,
            M.MAVLINK_MSG_ID_HOME_POSITION: self.send_home_position,
            M.MAVLINK_MSG_ID_HEARTBEAT: self.send_heartbeat,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.send_autopilot_version,
        }

    # ------------------------------------------------------------------ inputs
    def observe(self, out: PlantStep) -> None:
        """A physics step's samples: the newest odometry and true attitude."""
        if out.q_wb is not None:
            self._q_true = out.q_wb
        if out.odometry is not None:
            self._latest_odom = out.odometry

    def set_home(self) -> None:
        """Home = where the vehicle stands now, on the ground (at arming)."""
        st = self.plant.state()
        self.home_ned = self.pos_ned(st.pos_xy_m, 0.0)
        self.home_yaw_ned = yaw_ned_from_enu(st.yaw_rad)

    # ------------------------------------------------------------------ schedule
    def send_due(self) -> None:
        """Send every stream that is due (checked per physics step: 2 ms resolution)."""
        t = self.plant.t_s
        nxt = math.inf
        for msg_id, entry in self.streams.items():
            iv, due = entry
            if iv is None:
                continue
            if t + 1e-9 >= due:
                entry[1] = due = due + iv if due + iv > t else t + iv
                self.senders[msg_id]()
            nxt = min(nxt, due)
        self.next_due_t = nxt

    def set_interval(self, msg_id_f: float, interval_us: float) -> tuple[int, str]:
        """MAV_CMD_SET_MESSAGE_INTERVAL: 0 = the default, < 0 = off."""
        if not finite(msg_id_f, interval_us):
            return _M.MAV_RESULT_DENIED, "non-finite parameters"
        msg_id = int(msg_id_f)
        if msg_id not in self.streams:
            return _M.MAV_RESULT_DENIED, f"message {msg_id} not streamed"
        if interval_us == 0:
            iv = self.default_intervals[msg_id]
        elif interval_us < 0:
            iv = None
        else:
            iv = max(STREAM_MIN_INTERVAL_S, interval_us * 1e-6)
        self.streams[msg_id] = [iv, self.plant.t_s]
        self.next_due_t = self.plant.t_s
        return _M.MAV_RESULT_ACCEPTED, (f"message {msg_id} off" if iv is None
                                        else f"message {msg_id} at {1.0 / iv:.1f} Hz")

    def send_interval(self, msg_id_f: float) -> tuple[int, str]:
        """MAV_CMD_GET_MESSAGE_INTERVAL: a MESSAGE_INTERVAL reply."""
        msg_id = int(msg_id_f) if math.isfinite(msg_id_f) else -1
        if msg_id not in self.streams and msg_id != _M.MAVLINK_MSG_ID_HEARTBEAT:
            return _M.MAV_RESULT_DENIED, f"message {msg_id} not streamed"
        iv = 1.0 if msg_id == _M.MAVLINK_MSG_ID_HEARTBEAT else self.streams[msg_id][0]
        self._send(self._mav.message_interval_encode(
            msg_id, -1 if iv is None else int(round(iv * 1e6))))
        return _M.MAV_RESULT_ACCEPTED, "interval sent"

    def send_requested(self, msg_id_f: float) -> tuple[int, str]:
        """MAV_CMD_REQUEST_MESSAGE."""
        msg_id = int(msg_id_f) if math.isfinite(msg_id_f) else -1
        if msg_id == MSG_ID_PROTOCOL_VERSION:
            self.send_protocol_version()
            return _M.MAV_RESULT_ACCEPTED, "sent"
        sender = self.senders.get(msg_id)
        if sender is None:
            return _M.MAV_RESULT_DENIED, f"message {msg_id} not available"
        sender()
        return _M.MAV_RESULT_ACCEPTED, "sent"

    # ------------------------------------------------------------------ the estimate
    def pos_ned(self, pos_xy_enu: Sequence[float], height_m: float) -> tuple[float, ...]:
        """PX4's local position: x/y from the core's ENU, z = ground_z - height (NED down)."""
        p = enu_to_ned((float(pos_xy_enu[0]), float(pos_xy_enu[1]), float(height_m)))
        return (float(p[0]), float(p[1]), float(p[2]) + self.ground_z_ned_m)

    def odom_ned(self) -> OdomNed:
        """(pos_ned, vel_ned, q_ned_frd, yaw_rate_enu) from the newest noisy sample, as
        the faults leave it (frozen, NaN)."""
        f, t = self.faults, self.plant.t_s
        frozen = f.frozen_odometry(t)
        if frozen is not None:
            pos, vel, q, rate = frozen
            if f.nan_active(t):
                pos, vel = (math.nan,) * 3, (math.nan,) * 3
            return pos, vel, q, rate
        return self.odom_ned_live()

    def odom_ned_live(self) -> OdomNed:
        o = self._latest_odom
        if o is None:
            st = self.plant.state()
            pos_xy, vel_xy, q, rate = st.pos_xy_m, st.vel_xy_m_s, self._q_true, st.yaw_rate_rad_s
        else:
            pos_xy, vel_xy, q, rate = o.pos_enu_m, o.vel_enu_m_s, o.q_wb, o.yaw_rate_rad_s
        pos = self.pos_ned(pos_xy, self.cmd.height_m)
        v = enu_to_ned((float(vel_xy[0]), float(vel_xy[1]), float(self.cmd.vel_up_m_s)))
        vel = (float(v[0]), float(v[1]), float(v[2]))
        if self.faults.nan_active(self.plant.t_s):
            pos, vel = (math.nan,) * 3, (math.nan,) * 3
        return pos, vel, quat_enu_flu_to_ned_frd_tuple(q), float(rate)

    def _time_boot_ms(self) -> int:
        return int(self.plant.t_s * 1000.0) & 0xFFFFFFFF

    # ------------------------------------------------------------------ encoders
    def send_local_position(self) -> None:
        pos, vel, _, _ = self.odom_ned()
        self._send(self._mav.local_position_ned_encode(self._time_boot_ms(), *pos, *vel))

    def send_odometry(self) -> None:
        pos, vel, q, rate = self.odom_ned()
        if self.velocity_frame == "body_frd":
            child = _M.MAV_FRAME_BODY_FRD
            v = vel if not finite(*vel) else tuple(
                float(c) for c in quat_rotate(quat_conjugate(q), vel))
        else:
            child, v = _M.MAV_FRAME_LOCAL_NED, vel
        cov = [math.nan] + [0.0] * 20
        self._send(self._mav.odometry_encode(
            int(self.plant.t_s * 1e6), _M.MAV_FRAME_LOCAL_NED, child, *pos, list(q), *v,
            0.0, 0.0, -rate, cov, cov, 0, _M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100))

    def send_attitude(self) -> None:
        _, _, q, rate = self.odom_ned()
        roll, pitch, yaw = euler_zyx(q)
        self._send(self._mav.attitude_encode(self._time_boot_ms(), roll, pitch, yaw,
                                             0.0, 0.0, -rate))

    def send_attitude_quaternion(self) -> None:
        _, _, q, rate = self.odom_ned()
        self._send(self._mav.attitude_quaternion_encode(self._time_boot_ms(), *q,
                                                        0.0, 0.0, -rate))

    def send_sys_status(self) -> None:
        s = _M
        present = (s.MAV_SYS_STATUS_SENSOR_3D_GYRO | s.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | s.MAV_SYS_STATUS_SENSOR_3D_MAG | s.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | s.MAV_SYS_STATUS_SENSOR_VISION_POSITION | s.MAV_SYS_STATUS_AHRS
                   | s.MAV_SYS_STATUS_PREARM_CHECK)
        health = present
        if self.faults.nan_active(self.plant.t_s):
            health &= ~(s.MAV_SYS_STATUS_SENSOR_VISION_POSITION | s.MAV_SYS_STATUS_PREARM_CHECK)
        self._send(self._mav.sys_status_encode(present, present, health, 150, 16000, 800,
                                               90, 0, 0, 0, 0, 0, 0))

    def send_extended_sys_state(self) -> None:
        self._send(self._mav.extended_sys_state_encode(_M.MAV_VTOL_STATE_UNDEFINED,
                                                       int(self.cmd.landed_state)))

    def send_battery_status(self) -> None:
        volts = [4000] * 4 + [65535] * 6
        self._send(self._mav.battery_status_encode(
            0, _M.MAV_BATTERY_FUNCTION_ALL, _M.MAV_BATTERY_TYPE_LIPO, 2500, volts, 800, -1, -1,
            90))

    def send_home_position(self) -> None:
        h = self.home_ned
        c, s_ = math.cos(self.home_yaw_ned / 2.0), math.sin(self.home_yaw_ned / 2.0)
        self._send(self._mav.home_position_encode(0, 0, 0, h[0], h[1], h[2],
                                                  [c, 0.0, 0.0, s_], 0.0, 0.0, 0.0,
                                                  int(self.plant.t_s * 1e6)))

    def send_heartbeat(self) -> None:
        cmd = self.cmd
        status = _M.MAV_STATE_ACTIVE if cmd.armed else _M.MAV_STATE_STANDBY
        self._send(self._mav.heartbeat_encode(
            _M.MAV_TYPE_QUADROTOR, _M.MAV_AUTOPILOT_PX4, base_mode(cmd.main_mode, cmd.armed),
            px4_custom_mode(cmd.main_mode, cmd.sub_mode), status))

    def send_autopilot_version(self) -> None:
        c = _M
        caps = (c.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | c.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | c.MAV_PROTOCOL_CAPABILITY_MISSION_INT | c.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | c.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | c.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | c.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | c.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        version = (1 << 24) | (15 << 16) | (4 << 8) | 255      # PX4 v1.15.4, release
        self._send(self._mav.autopilot_version_encode(
            caps, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x534E414D))

    def send_protocol_version(self) -> None:
        self._send(self._mav.protocol_version_encode(200, 100, 200, [0] * 8, [0] * 8))

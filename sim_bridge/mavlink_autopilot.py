"""A PX4-like simulated autopilot over real MAVLink: the stand-in for PX4 + the rig.

It runs the planar MuJoCo physics (:class:`sim_bridge.physics.XplorerSim`), the emulated
offboard controller (:class:`sim_bridge.autopilot.EmulatedAutopilot`) and the simulated
sensors (:class:`sim_bridge.sensors.Sensors`) exactly as ``snamd.sim_runner.run_sim`` does,
but paced on the wall clock, and speaks MAVLink 2 (common dialect, sysid 1, compid 1,
``MAV_AUTOPILOT_PX4``) on UDP so MAVSDK takes it for a PX4 flight controller. The arm
IMUs go out as UDP datagrams (:mod:`sim_bridge.arm_feed`).

Run it::

    python -m sim_bridge.mavlink_autopilot --world box --speed 1 \\
        --target udp:127.0.0.1:14540 --bind 0.0.0.0:14580 --arm-feed 127.0.0.1:14561 \\
        --control 127.0.0.1:14590 --truth-out out/truth [--duration 120]

MAVSDK connects with ``udpin://0.0.0.0:14540`` (as to PX4 SITL's offboard link) and
replies to the source address (the ``--bind`` port). Exit 0 on SIGTERM/SIGINT or after
``--duration`` seconds of sim time; 2 on bad arguments or configuration.

Time. Everything inside runs on SIM time (``--speed`` X: sim time advances X times the
wall time, 0.5..5): the physics, the stream schedules, ``time_boot_ms``/``time_usec``,
the arm packets' ``t_s``, the offboard-stream checks, COM_OF_LOSS_T and the fault
durations. Only the HEARTBEAT is paced on the wall clock (1 Hz) so a MAVSDK peer's
3-second heartbeat timeout holds at any speed. A PX4 SITL with a speed factor behaves the
same way (it runs on the simulator's clock), except for its heartbeat.

Vertical axis. The physics is planar (it flies at ``body_z_m``); height is a separate
model: on the ground the vehicle is frozen (height 0, no wall dynamics); take-off climbs
at MPC_TKO_SPEED to the take-off altitude; in the air the planar physics runs and the
height tracks its target first-order (time constant 0.5 s, at most MPC_Z_VEL_MAX_UP/DN);
land descends at MPC_LAND_SPEED and disarms at touchdown. The EKF origin is not on the
ground: on the ground LOCAL_POSITION_NED.z = ``--ground-z-ned`` (default 1.35 m), in
the air z = ground_z - height. x/y: x_ned = y_enu, y_ned = x_enu (no offset).

PX4 behaviour emulated: HEARTBEAT (QUADROTOR, PX4, custom_mode = main mode << 16 |
sub mode << 24, base_mode CUSTOM_MODE_ENABLED [+ SAFETY_ARMED]); COMMAND_ACK for every
COMMAND_LONG/COMMAND_INT addressed to us; arm (landed and local position valid), disarm
(in the air only forced, param2 = 21196), NAV_TAKEOFF (param7 = altitude above home when
finite, home is at 0 m AMSL; else MIS_TAKEOFF_ALT), NAV_LAND, DO_SET_MODE (OFFBOARD only
while SET_POSITION_TARGET_LOCAL_NED has streamed at > 2 Hz for >= 1 s), SET/GET_MESSAGE_
INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, REQUEST_PROTOCOL_VERSION;
anything else UNSUPPORTED. Parameters (PX4 byte-wise encoding): a handful (see
``_PARAMS``). Offboard loss: no setpoint for COM_OF_LOSS_T (1 s sim) -> AUTO.LOITER
(Hold) + STATUSTEXT, and it stays there. Auto-disarm: COM_DISARM_PRFLT (10 s armed on the
ground without taking off), COM_DISARM_LAND (2 s after a touchdown outside LAND mode).
Modes without RC (MANUAL, ALTCTL, POSCTL, STABILIZED, ACRO) hold position and height.
AUTO.MISSION/RTL/READY are DENIED (no mission, no global position).

Streams (defaults; SET_MESSAGE_INTERVAL changes them, in sim time): LOCAL_POSITION_NED,
ODOMETRY, ATTITUDE, ATTITUDE_QUATERNION at ``--stream-rate`` (50 Hz); SYS_STATUS 2 Hz
(gyro, accel, mag, abs pressure, vision position, AHRS, pre-arm check; vision position
and pre-arm check are unhealthy while odometry is NaN); EXTENDED_SYS_STATE 5 Hz;
BATTERY_STATUS 1 Hz; HOME_POSITION on request and once after arming. ODOMETRY:
frame_id LOCAL_NED, quaternion body FRD -> NED, velocity in ``child_frame_id``
(``--odometry-velocity-frame body_frd``: MAV_FRAME_BODY_FRD as older PX4; ``local_ned``:
MAV_FRAME_LOCAL_NED as PX4 >= 1.14's EKF2 does). Body rates: the planar model only has
a yaw rate (roll/pitch rates are reported 0); the tilt is what the controller's force
implies (``attitude_quaternion``).

Control channel (``--control HOST:PORT``, off by default): UDP text datagrams, one
command each, case-insensitive; the reply datagram to the sender is ``ok ...`` or
``error <why>``:

* ``silence SECONDS [all|mavlink|arms]`` - send nothing on that link (default all) for
  SECONDS of sim time; incoming MAVLink is still processed.
* ``nan SECONDS`` - NaN position/velocity in LOCAL_POSITION_NED and ODOMETRY (and
  local position reported unhealthy) for SECONDS of sim time.
* ``freeze SECONDS`` - a hung estimator: LOCAL_POSITION_NED, ODOMETRY, ATTITUDE and
  ATTITUDE_QUATERNION keep the position, velocity, attitude and yaw rate of the moment
  of the command, bit for bit, with fresh timestamps, for SECONDS of sim time (the
  vehicle itself flies on).
* ``arm_dead ARM SECONDS`` - a dead arm IMU: NaN for arm ARM (0..3, or ``all``) in the
  arm feed for SECONDS of sim time (the other arms and the packets stay valid).
* ``arm_garbage SECONDS`` - a broken arm link: every arm-feed datagram is malformed for
  SECONDS of sim time (cycling through a short datagram, a bad magic, a bad version and
  an infinite angle), so no valid sample arrives.
* ``mode NAME`` - a pilot's mode switch: posctl, altctl, manual, stabilized, acro,
  hold (= loiter), land. No offboard-stream check (there is none for these).
* ``status`` - reply ``ok {json}``: sim time, mode, armed, landed state, pose, RTF.
* ``stop`` - end the run as SIGTERM does.

Ground truth (``--truth-out DIR``, rewritten every second of wall time and at the end):

* ``truth.json``: ``{"version": 1, "world", "speed", "seed", "ground_z_ned_m",
  "sim_time_s", "wall_time_s", "real_time_factor", "offboard_start_sim_s" (first entry
  into OFFBOARD = the mission start, null before), "offboard_entries_sim_s" (all
  entries, at most 20), "first_contact_sim_s" (first true contact at or after the
  mission start), "first_contact_s" (the same relative to the mission start),
  "first_contact_any_sim_s" (also before it), "contact_time_s" (total sim time in
  contact), "mode", "armed", "complete" (true once the run has ended cleanly)}``.
* ``truth_trajectory.csv``: ``t_s,x_m,y_m,yaw_rad,height_m,in_contact`` at 20 Hz sim
  time; ``t_s`` is sim time since start (subtract ``offboard_start_sim_s`` for mission
  time), x/y/yaw the TRUE pose in the world (ENU) frame, in_contact 1 when any true
  contact happened since the previous row (so short touches are not lost), else 0.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import select
import signal
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from snamd.frames import (
    quat_conjugate,
    quat_enu_flu_to_ned_frd,
    quat_rotate,
    roll_pitch_from_quat,
    wrap_2pi,
)

from .arm_feed import N_ARMS, encode_arm_packet

log = logging.getLogger("sim_bridge.mavlink_autopilot")

# --------------------------------------------------------------------------- PX4 modes
# px4_custom_mode.h: custom_mode = main_mode << 16 | sub_mode << 24
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO = 1, 2, 3, 4
MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 5, 6, 7
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER = 1, 2, 3
SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 4, 5, 6

_MAIN_NAMES = {MAIN_MANUAL: "MANUAL", MAIN_ALTCTL: "ALTCTL", MAIN_POSCTL: "POSCTL",
               MAIN_AUTO: "AUTO", MAIN_ACRO: "ACRO", MAIN_OFFBOARD: "OFFBOARD",
               MAIN_STABILIZED: "STABILIZED"}
_AUTO_SUB_NAMES = {SUB_AUTO_READY: "READY", SUB_AUTO_TAKEOFF: "TAKEOFF",
                   SUB_AUTO_LOITER: "LOITER", SUB_AUTO_MISSION: "MISSION",
                   SUB_AUTO_RTL: "RTL", SUB_AUTO_LAND: "LAND"}

MODE_HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)
MODE_TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
MODE_LAND = (MAIN_AUTO, SUB_AUTO_LAND)
MODE_OFFBOARD = (MAIN_OFFBOARD, 0)
MODE_POSCTL = (MAIN_POSCTL, 0)

# pilot mode names accepted on the control channel
PILOT_MODES = {"posctl": MODE_POSCTL, "position": MODE_POSCTL, "altctl": (MAIN_ALTCTL, 0),
               "manual": (MAIN_MANUAL, 0), "stabilized": (MAIN_STABILIZED, 0),
               "acro": (MAIN_ACRO, 0), "hold": MODE_HOLD, "loiter": MODE_HOLD,
               "land": MODE_LAND}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 main/sub mode (px4_custom_mode union)."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) from HEARTBEAT.custom_mode."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_mode_name(main_mode: int, sub_mode: int = 0) -> str:
    """'OFFBOARD', 'AUTO.LOITER', ... for logs and status."""
    name = _MAIN_NAMES.get(main_mode, f"MAIN{main_mode}")
    if main_mode == MAIN_AUTO:
        return f"{name}.{_AUTO_SUB_NAMES.get(sub_mode, str(sub_mode))}"
    return name


# --------------------------------------------------------------------------- frames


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
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def yaw_ned_from_enu(yaw_enu_rad: float) -> float:
    """PX4 heading in [-pi, pi) from the core's yaw."""
    return (math.pi / 2.0 - yaw_enu_rad + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------- options


def parse_host_port(text: str, what: str = "address") -> tuple[str, int]:
    """'HOST:PORT' or 'udp:HOST:PORT' / 'udpout:HOST:PORT' -> (host, port)."""
    s = text.strip()
    for prefix in ("udpout:", "udpin:", "udp:", "udp://", "udpin://", "udpout://"):
        if s.startswith(prefix):
            s = s[len(prefix):]
            break
    s = s.removeprefix("//")
    host, sep, port = s.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{what}: expected HOST:PORT, got {text!r}")
    return host or "0.0.0.0", int(port)


@dataclass
class AutopilotOptions:
    """Everything the CLI sets (see the module docstring)."""

    world: str = "empty"
    config: str | None = None
    profile: str | None = None
    sim_config: str | None = None
    seed: int = 0
    speed: float = 1.0
    target: tuple[str, int] = ("127.0.0.1", 14540)
    bind: tuple[str, int] = ("0.0.0.0", 14580)
    arm_feed: tuple[str, int] | None = ("127.0.0.1", 14561)
    control: tuple[str, int] | None = None
    ground_z_ned_m: float = 1.35
    takeoff_alt_m: float = 0.7
    stream_rate_hz: float = 50.0
    duration_s: float | None = None
    truth_out: str | None = None
    odometry_velocity_frame: str = "body_frd"


# PX4 parameters we answer (name -> (MAV_PARAM_TYPE, default)); REAL32 = 9, INT32 = 6
_REAL32, _INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
_PARAMS: dict[str, tuple[int, float]] = {
    "MIS_TAKEOFF_ALT": (_REAL32, 0.7),      # replaced by --takeoff-alt
    "COM_OF_LOSS_T": (_REAL32, 1.0),
    "COM_OBL_RC_ACT": (_INT32, 0),         # 0 = position/hold (what we do)
    "COM_DISARM_PRFLT": (_REAL32, 10.0),    # <= 0 disables
    "COM_DISARM_LAND": (_REAL32, 2.0),
    "MPC_TKO_SPEED": (_REAL32, 0.5),
    "MPC_LAND_SPEED": (_REAL32, 0.5),
    "MPC_Z_VEL_MAX_UP": (_REAL32, 0.5),
    "MPC_Z_VEL_MAX_DN": (_REAL32, 0.5),
    "NAV_DLL_ACT": (_INT32, 0),
}

_FORCE_DISARM_MAGIC = 21196
_STREAM_MIN_INTERVAL_S = 0.004          # 250 Hz cap per stream (sim time)
_HEIGHT_TAU_S = 0.5
_OFFBOARD_MIN_RATE_HZ = 2.0
_OFFBOARD_MIN_STREAM_S = 1.0
_OFFBOARD_MAX_GAP_S = 0.5
_TRAJ_PERIOD_S = 0.05
_TRUTH_PERIOD_WALL_S = 1.0
_CHUNK_WALL_S = 0.004
_MAX_LAG_SIM_S = 0.5

_M = mavlink
_MASK_X, _MASK_Y, _MASK_Z = 1, 2, 4
_MASK_VX, _MASK_VY, _MASK_VZ = 8, 16, 32
_MASK_AX, _MASK_AY, _MASK_AZ = 64, 128, 256
_MASK_FORCE, _MASK_YAW, _MASK_YAW_RATE = 512, 1024, 2048


def _f32_bits_of_int(v: int) -> float:
    """PX4's byte-wise parameter encoding: the int32's bytes read as a float32."""
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _int_of_f32_bits(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", float(f)))[0]


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


@dataclass
class _Setpoint:
    """The last SET_POSITION_TARGET_LOCAL_NED, converted to ENU; None = not controlled."""

    pos_xy_enu: tuple[float, float] | None
    height_m: float | None
    vel_xy_enu: tuple[float, float] | None
    vel_up_m_s: float | None
    acc_xy_enu: tuple[float, float] | None
    yaw_enu: float | None
    yaw_rate_enu: float | None


class SimMavlinkAutopilot:
    """The simulated PX4: physics + emulated controller + MAVLink endpoint + arm feed.

    ``run()`` blocks until :meth:`request_stop` (thread-safe, also what SIGTERM calls)
    or ``duration_s`` of sim time; it returns the exit code (0).
    """

    def __init__(self, opts: AutopilotOptions):
        from snamd.config import ConfigError
        from snamd.daemon_config import load_daemon_config

        from .autopilot import EmulatedAutopilot
        from .physics import XplorerSim
        from .sensors import Sensors
        from .sim_config import load_sim_config
        from .worlds import load_world

        if not 0.5 <= opts.speed <= 5.0:
            raise ValueError(f"speed: {opts.speed:g} is outside 0.5..5")
        if not 1.0 <= opts.stream_rate_hz <= 250.0:
            raise ValueError(f"stream rate: {opts.stream_rate_hz:g} Hz is outside 1..250")
        if not 0.1 <= opts.takeoff_alt_m <= 10.0:
            raise ValueError(f"takeoff altitude: {opts.takeoff_alt_m:g} m is outside 0.1..10")
        if not math.isfinite(opts.ground_z_ned_m):
            raise ValueError("ground z must be finite")
        if opts.odometry_velocity_frame not in ("body_frd", "local_ned"):
            raise ValueError(f"odometry velocity frame: {opts.odometry_velocity_frame!r} "
                             "is not body_frd or local_ned")
        self.opts = opts
        # the daemon's own file (its daemon: and arms: sections beside the core's), so the
        # demo can hand both processes the one config the user wrote
        cfg = load_daemon_config(opts.config, opts.profile).snam
        self.sim_cfg = load_sim_config(opts.sim_config)
        self.world = load_world(opts.world)
        self.veh = cfg.vehicle
        if self.veh.has_arm_sensors and len(self.veh.arm_azimuth_deg) != N_ARMS:
            raise ConfigError(f"vehicle.arm_azimuth_deg: the arm feed carries {N_ARMS} arms, "
                              f"the vehicle has {len(self.veh.arm_azimuth_deg)}")
        self.gravity = cfg.wrench.gravity_m_s2
        self.sim = XplorerSim(self.world, self.veh, self.sim_cfg.physics)
        self.ap = EmulatedAutopilot(self.sim_cfg.autopilot, self.veh.mass_kg,
                                    self.veh.yaw_inertia_kg_m2)
        self.sensors = Sensors(self.sim_cfg.sensors, self.veh, opts.seed,
                               height_m=self.sim_cfg.physics.body_z_m)
        self.dt = self.sim.dt_s

        # ---- sockets (non-blocking; bind errors raise OSError to the caller)
        self.target = opts.target
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(opts.bind)
        self._sock.setblocking(False)
        self.mavlink_port = self._sock.getsockname()[1]
        self._arm_sock: socket.socket | None = None
        if opts.arm_feed is not None:
            self._arm_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._arm_sock.setblocking(False)
        self._ctl_sock: socket.socket | None = None
        self.control_port: int | None = None
        if opts.control is not None:
            self._ctl_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._ctl_sock.bind(opts.control)
            self._ctl_sock.setblocking(False)
            self.control_port = self._ctl_sock.getsockname()[1]
        self._mav_tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._mav_rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._mav_rx.robust_parsing = True

        # ---- params
        self.params: dict[str, float] = {k: float(v) for k, (_, v) in _PARAMS.items()}
        self.params["MIS_TAKEOFF_ALT"] = float(opts.takeoff_alt_m)

        # ---- vehicle state
        self.main_mode, self.sub_mode = MODE_HOLD
        self.armed = False
        self.landed_state = _M.MAV_LANDED_STATE_ON_GROUND
        self.height_m = 0.0
        self.vel_up_m_s = 0.0
        self._h_target = 0.0
        self._takeoff_alt = opts.takeoff_alt_m
        self._armed_at: float | None = None
        self._touchdown_at: float | None = None
        self._has_flown = False
        st = self.sim.state()
        self.ap.set_setpoint(st.pos_xy_m, st.yaw_rad)
        self._home_ned = self._pos_ned(st.pos_xy_m, 0.0)
        self._home_yaw_ned = yaw_ned_from_enu(st.yaw_rad)
        self._latest_odom = None
        self._force = np.zeros(2)
        self._q_true = (1.0, 0.0, 0.0, 0.0)

        # ---- offboard
        self._sp: _Setpoint | None = None
        self._sp_times: deque[float] = deque()
        self._sp_stream_start: float | None = None
        self._sp_last: float | None = None
        self._warned: set[str] = set()
        # (sim time of the last setpoint, sim time of the failsafe) per offboard loss
        self.offboard_losses: list[tuple[float | None, float]] = []

        # ---- faults (sim-time deadlines)
        self._silent_mav_until = -1.0
        self._silent_arms_until = -1.0
        self._nan_until = -1.0
        self._freeze_until = -1.0
        self._frozen: tuple | None = None          # the odometry being repeated
        self._arm_dead_until = [-1.0] * N_ARMS
        self._arm_garbage_until = -1.0

        # ---- streams: msg id -> [interval_s or None, next due sim time]
        fast = 1.0 / opts.stream_rate_hz
        self._default_intervals: dict[int, float | None] = {
            _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: fast,
            _M.MAVLINK_MSG_ID_ODOMETRY: fast,
            _M.MAVLINK_MSG_ID_ATTITUDE: fast,
            _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: fast,
            _M.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
            _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
            _M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
            _M.MAVLINK_MSG_ID_HOME_POSITION: None,
        }
        self._streams: dict[int, list[Any]] = {
            k: [v, 0.0] for k, v in self._default_intervals.items()}
        self._next_stream_t = 0.0
        self._senders = {
            _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_local_position,
            _M.MAVLINK_MSG_ID_ODOMETRY: self._send_odometry,
            _M.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._send_attitude_quaternion,
            _M.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
            _M.MAVLINK_MSG_ID_BATTERY_STATUS: self._send_battery_status,
            _M.MAVLINK_MSG_ID_HOME_POSITION: self._send_home_position,
            _M.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            _M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
        }

        # ---- ground truth
        self._arm_seq = 0
        self.offboard_start_sim_s: float | None = None
        self._offboard_entries: list[float] = []
        self.first_contact_sim_s: float | None = None
        self.first_contact_any_sim_s: float | None = None
        self._contact_time_s = 0.0
        self._next_traj_t = 0.0
        self._contact_in_row = False
        self._traj_rows: list[str] = []
        self._truth_dir: Path | None = None
        self._traj_file = None
        if opts.truth_out:
            self._truth_dir = Path(opts.truth_out)
            self._truth_dir.mkdir(parents=True, exist_ok=True)
            self._traj_file = open(self._truth_dir / "truth_trajectory.csv", "w",  # noqa: SIM115
                                   encoding="utf-8")
            self._traj_file.write("t_s,x_m,y_m,yaw_rad,height_m,in_contact\n")

        # ---- pacing
        self._stop = threading.Event()
        self._wall0 = 0.0
        self._sim0 = 0.0
        self._wall_start = time.monotonic()
        self.lag_resets = 0
        self.messages_in = 0
        self.bad_datagrams = 0
        self.closed = False
        self._closing = False

    # ================================================================== public
    @property
    def t_s(self) -> float:
        return self.sim.t_s

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.main_mode, self.sub_mode)

    def request_stop(self) -> None:
        """End :meth:`run` at the next chunk (safe from any thread or a signal handler)."""
        self._stop.set()

    def real_time_factor(self) -> float:
        wall = time.monotonic() - self._wall_start
        return self.sim.t_s / wall if wall > 0 else 0.0

    def status(self) -> dict[str, Any]:
        st = self.sim.state()
        return {
            "t_s": round(self.sim.t_s, 4), "mode": self.mode_name, "armed": self.armed,
            "landed_state": int(self.landed_state),
            "x_enu_m": float(st.pos_xy_m[0]), "y_enu_m": float(st.pos_xy_m[1]),
            "yaw_enu_rad": float(st.yaw_rad), "height_m": self.height_m,
            "in_contact": bool(st.contacts), "rtf": round(self.real_time_factor(), 3),
            "offboard_start_sim_s": self.offboard_start_sim_s,
            "first_contact_sim_s": self.first_contact_sim_s,
        }

    def run(self) -> int:
        """The real-time loop: physics in chunks, I/O in between, until stopped."""
        log.info("sim autopilot up: world %s, speed %gx, MAVLink %s:%d -> %s:%d, arm feed %s, "
                 "control %s", self.world.name, self.opts.speed, self.opts.bind[0],
                 self.mavlink_port, *self.target,
                 "off" if self.opts.arm_feed is None else "{}:{}".format(*self.opts.arm_feed),
                 "off" if self._ctl_sock is None else f"port {self.control_port}")
        speed = self.opts.speed
        self._wall_start = time.monotonic()
        self._wall0, self._sim0 = self._wall_start, self.sim.t_s
        next_hb = self._wall_start
        next_truth = self._wall_start + _TRUTH_PERIOD_WALL_S
        next_rtf_log = self._wall_start + 30.0
        max_steps = max(1, int(math.ceil(0.05 * speed / self.dt)))
        socks = [s for s in (self._sock, self._ctl_sock) if s is not None]
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                target = self._sim0 + (now - self._wall0) * speed
                if target - self.sim.t_s > _MAX_LAG_SIM_S:
                    self.lag_resets += 1
                    log.warning("falling behind real time by %.2f s sim; dropping the lag",
                                target - self.sim.t_s)
                    self._wall0, self._sim0 = now, self.sim.t_s
                    target = self.sim.t_s
                n = 0
                while self.sim.t_s + 0.5 * self.dt <= target and n < max_steps:
                    self._step()
                    if self.sim.t_s + 1e-9 >= self._next_stream_t:
                        self._send_due_streams()
                    n += 1
                self._after_chunk()
                if now >= next_hb:
                    self._send_heartbeat()
                    next_hb += 1.0
                    if next_hb < now:
                        next_hb = now + 1.0
                if now >= next_truth:
                    self._write_truth(complete=False)
                    next_truth = now + _TRUTH_PERIOD_WALL_S
                if now >= next_rtf_log:
                    log.info("sim %.1f s, real-time factor %.3f (asked %g), lag resets %d",
                             self.sim.t_s, self.real_time_factor(), speed, self.lag_resets)
                    next_rtf_log = now + 30.0
                if self.opts.duration_s is not None and self.sim.t_s >= self.opts.duration_s:
                    log.info("duration %.1f s of sim time reached", self.opts.duration_s)
                    break
                # sleep until the next chunk, waking for incoming datagrams
                timeout = max(0.0, min(_CHUNK_WALL_S - (time.monotonic() - now), _CHUNK_WALL_S))
                try:
                    ready, _, _ = select.select(socks, [], [], timeout)
                except InterruptedError:
                    ready = []
                for s in ready:
                    if s is self._sock:
                        self._receive_mavlink()
                    else:
                        self._receive_control()
        finally:
            self.close()
        log.info("sim autopilot stopped at sim %.2f s (real-time factor %.3f)",
                 self.sim.t_s, self.real_time_factor())
        return 0

    def close(self) -> None:
        """Write the final truth files and release the sockets (idempotent)."""
        if self._closing:
            return
        self._closing = True
        st = self.sim.state()
        if st.t_s > self._next_traj_t - _TRAJ_PERIOD_S + 1e-9:    # the last partial row
            self._traj_row(st)
        self._write_truth(complete=True)
        if self._traj_file is not None:
            self._traj_file.close()
        for s in (self._sock, self._arm_sock, self._ctl_sock):
            if s is not None:
                s.close()
        self.closed = True          # only now: whoever waits on it may read the files

    # ================================================================== physics
    def _step(self) -> None:
        sim, ap = self.sim, self.ap
        s = sim.state()
        t = s.t_s
        on_ground = self.landed_state == _M.MAV_LANDED_STATE_ON_GROUND
        if on_ground:
            force, torque = np.zeros(2), 0.0
        else:
            force, torque = ap.update(t, s)
        self._force = force
        if self.sensors.odometry_due(t):
            q = ap.attitude_quaternion(force, s.yaw_rad, self.veh.mass_kg, self.gravity)
            self._q_true = q
            o = self.sensors.odometry(t, s, q)
            if o is not None:
                self._latest_odom = o
        a = self.sensors.arm_angles(t, s)
        if a is not None:
            self._send_arms(t, a.angle_rad)
        sim.step(force, torque)
        if on_ground:                   # frozen in place while landed
            sim.data.qvel[0:3] = 0.0
        self._height_step(t)
        # ---- ground truth
        in_contact = bool(s.contacts)
        self._contact_in_row |= in_contact
        if in_contact:
            self._contact_time_s += self.dt
            if self.first_contact_any_sim_s is None:
                self.first_contact_any_sim_s = t
            if self.first_contact_sim_s is None and self.offboard_start_sim_s is not None:
                self.first_contact_sim_s = t
        if t + 1e-9 >= self._next_traj_t:
            self._next_traj_t = t + _TRAJ_PERIOD_S
            self._traj_row(s)

    def _traj_row(self, s: Any) -> None:
        if self._traj_file is not None:
            self._traj_rows.append(
                f"{s.t_s:.3f},{s.pos_xy_m[0]:.4f},{s.pos_xy_m[1]:.4f},{s.yaw_rad:.4f},"
                f"{self.height_m:.3f},{int(self._contact_in_row)}\n")
        self._contact_in_row = False

    def _height_step(self, t: float) -> None:
        dt = self.dt
        ls = self.landed_state
        if ls == _M.MAV_LANDED_STATE_ON_GROUND:
            self.height_m, self.vel_up_m_s = 0.0, 0.0
            return
        if ls == _M.MAV_LANDED_STATE_TAKEOFF:
            v = self.params["MPC_TKO_SPEED"]
            dh = self._takeoff_alt - self.height_m
            if abs(dh) > v * dt:
                self.height_m += math.copysign(v * dt, dh)
                self.vel_up_m_s = math.copysign(v, dh)
            else:
                self.height_m = self._takeoff_alt
                self.vel_up_m_s = 0.0
                self._h_target = self._takeoff_alt
                self.landed_state = _M.MAV_LANDED_STATE_IN_AIR
                log.info("take-off altitude %.2f m reached", self._takeoff_alt)
                if (self.main_mode, self.sub_mode) == MODE_TAKEOFF:
                    self._set_mode(MODE_HOLD, "take-off complete")
            return
        if ls == _M.MAV_LANDED_STATE_LANDING:
            v = -self.params["MPC_LAND_SPEED"]
        else:
            vz_cmd = self._sp.vel_up_m_s if (
                self._offboard and self._sp is not None and self._sp.height_m is None) else None
            v = vz_cmd if vz_cmd is not None else (self._h_target - self.height_m) / _HEIGHT_TAU_S
            v = max(-self.params["MPC_Z_VEL_MAX_DN"], min(self.params["MPC_Z_VEL_MAX_UP"], v))
        self.vel_up_m_s = v
        self.height_m += v * dt
        if self.height_m <= 0.0 and v <= 0.0:
            self._touchdown(t)

    def _touchdown(self, t: float) -> None:
        self.height_m, self.vel_up_m_s = 0.0, 0.0
        self.landed_state = _M.MAV_LANDED_STATE_ON_GROUND
        self._touchdown_at = t
        st = self.sim.state()
        self.ap.set_setpoint(st.pos_xy_m, st.yaw_rad)
        log.info("touchdown at sim %.2f s", t)
        self._statustext(_M.MAV_SEVERITY_INFO, "Landing detected")
        if (self.main_mode, self.sub_mode) == MODE_LAND and self.armed:
            self._disarm("landed")

    @property
    def _offboard(self) -> bool:
        return self.main_mode == MAIN_OFFBOARD

    def _after_chunk(self) -> None:
        """Per-chunk checks: offboard loss, velocity-only setpoints, auto-disarm, liftoff."""
        t = self.sim.t_s
        if self._offboard:
            if self._sp_last is None or t - self._sp_last > self.params["COM_OF_LOSS_T"]:
                log.warning("offboard setpoints lost (none for %.2f s sim) -> Hold",
                            self.params["COM_OF_LOSS_T"])
                self._statustext(_M.MAV_SEVERITY_WARNING,
                                 "Failsafe: offboard signal lost, holding")
                self.offboard_losses.append((self._sp_last, t))
                self._set_mode(MODE_HOLD, "offboard loss")
            elif self._sp is not None and (self._sp.pos_xy_enu is None
                                           or (self._sp.yaw_enu is None
                                               and self._sp.yaw_rate_enu is not None)):
                self._apply_setpoint()
        if self.armed and self.landed_state == _M.MAV_LANDED_STATE_ON_GROUND:
            if self._offboard and self._sp is not None and self._sp.height_m is not None \
                    and self._sp.height_m > 0.05:
                self._liftoff(self._sp.height_m)
            elif self._sp_up_velocity() > 0.05:
                self._liftoff(self.height_m)
            else:
                prf = self.params["COM_DISARM_PRFLT"]
                if not self._has_flown and self._armed_at is not None and prf > 0 \
                        and t - self._armed_at > prf:
                    self._disarm(f"no take-off within COM_DISARM_PRFLT {prf:g} s")
                elif self._has_flown and self._touchdown_at is not None \
                        and t - self._touchdown_at > self.params["COM_DISARM_LAND"]:
                    self._disarm("landed (COM_DISARM_LAND)")

    def _sp_up_velocity(self) -> float:
        if not self._offboard or self._sp is None or self._sp.height_m is not None:
            return 0.0
        return self._sp.vel_up_m_s or 0.0

    def _liftoff(self, h_target: float) -> None:
        self.landed_state = _M.MAV_LANDED_STATE_IN_AIR
        self._h_target = h_target
        self._has_flown = True
        self._touchdown_at = None
        self.ap.reset()
        self._apply_setpoint()
        log.info("offboard lift-off towards %.2f m", h_target)

    # ================================================================== modes
    def _set_mode(self, mode: tuple[int, int], why: str) -> None:
        old = (self.main_mode, self.sub_mode)
        self.main_mode, self.sub_mode = mode
        if old != mode:
            log.info("mode %s -> %s (%s)", px4_mode_name(*old), px4_mode_name(*mode), why)
        t = self.sim.t_s
        if mode == MODE_OFFBOARD:
            self._offboard_entries.append(t)
            if self.offboard_start_sim_s is None:
                self.offboard_start_sim_s = t
                log.info("offboard entered at sim %.3f s: mission start", t)
            self._apply_setpoint()
        elif mode == MODE_LAND:
            if self.landed_state != _M.MAV_LANDED_STATE_ON_GROUND:
                self.landed_state = _M.MAV_LANDED_STATE_LANDING
            self._hold_xy()
        elif mode == MODE_TAKEOFF:
            self._hold_xy()
        else:
            self._hold_here()

    def _hold_xy(self) -> None:
        st = self.sim.state()
        self.ap.set_setpoint(st.pos_xy_m, st.yaw_rad)

    def _hold_here(self) -> None:
        """Hold, Position & co: keep the current position, yaw and height."""
        self._hold_xy()
        if self.landed_state == _M.MAV_LANDED_STATE_LANDING:
            self.landed_state = _M.MAV_LANDED_STATE_IN_AIR
        if self.landed_state == _M.MAV_LANDED_STATE_TAKEOFF:
            self.landed_state = _M.MAV_LANDED_STATE_IN_AIR
        self._h_target = self.height_m

    def _arm(self) -> tuple[int, str]:
        if self.armed:
            return _M.MAV_RESULT_ACCEPTED, "already armed"
        if self.landed_state != _M.MAV_LANDED_STATE_ON_GROUND:
            return _M.MAV_RESULT_DENIED, "not landed"
        if self._nan_active():
            return _M.MAV_RESULT_DENIED, "local position invalid"
        self.armed = True
        self._armed_at = self.sim.t_s
        self._has_flown = False
        self._touchdown_at = None
        st = self.sim.state()
        self._home_ned = self._pos_ned(st.pos_xy_m, 0.0)
        self._home_yaw_ned = yaw_ned_from_enu(st.yaw_rad)
        log.info("armed at sim %.2f s", self.sim.t_s)
        self._statustext(_M.MAV_SEVERITY_INFO, "Armed by external command")
        self._send_home_position()
        return _M.MAV_RESULT_ACCEPTED, "armed"

    def _disarm(self, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self._armed_at = None
        log.info("disarmed at sim %.2f s (%s)", self.sim.t_s, why)
        self._statustext(_M.MAV_SEVERITY_INFO, f"Disarmed ({why})"[:50])
        if self.landed_state != _M.MAV_LANDED_STATE_ON_GROUND:   # forced in the air: falls
            self._touchdown(self.sim.t_s)

    def _takeoff(self, alt_m: float | None) -> tuple[int, str]:
        if not self.armed:
            return _M.MAV_RESULT_DENIED, "not armed"
        if self._nan_active():
            return _M.MAV_RESULT_DENIED, "local position invalid"
        alt = self.params["MIS_TAKEOFF_ALT"] if alt_m is None else alt_m
        if not 0.1 <= alt <= 10.0:
            return _M.MAV_RESULT_DENIED, f"take-off altitude {alt:g} m outside 0.1..10"
        self._takeoff_alt = alt
        if self.landed_state == _M.MAV_LANDED_STATE_ON_GROUND:
            self.ap.reset()
            self._has_flown = True
            self._touchdown_at = None
        self.landed_state = _M.MAV_LANDED_STATE_TAKEOFF
        self._set_mode(MODE_TAKEOFF, f"take-off to {alt:.2f} m")
        return _M.MAV_RESULT_ACCEPTED, f"take-off to {alt:.2f} m"

    def _land(self) -> tuple[int, str]:
        self._set_mode(MODE_LAND, "land command")
        if self.landed_state == _M.MAV_LANDED_STATE_ON_GROUND and self.armed:
            self._disarm("land on the ground")
        return _M.MAV_RESULT_ACCEPTED, "landing"

    def offboard_stream_ok(self) -> bool:
        """PX4's entry condition as specified: setpoints at > 2 Hz for >= 1 s (sim)."""
        t = self.sim.t_s
        if self._sp_stream_start is None or self._sp_last is None:
            return False
        if t - self._sp_last > _OFFBOARD_MAX_GAP_S:
            return False
        if t - self._sp_stream_start < _OFFBOARD_MIN_STREAM_S:
            return False
        recent = sum(1 for x in self._sp_times if t - x <= 1.0)
        return recent > _OFFBOARD_MIN_RATE_HZ * 1.0

    def _request_mode(self, main: int, sub: int) -> tuple[int, str]:
        name = px4_mode_name(main, sub)
        if main == MAIN_OFFBOARD:
            if not self.offboard_stream_ok():
                return _M.MAV_RESULT_DENIED, "offboard setpoint stream missing"
            self._set_mode(MODE_OFFBOARD, "commanded")
            return _M.MAV_RESULT_ACCEPTED, name
        if main == MAIN_AUTO:
            if sub == SUB_AUTO_LOITER:
                self._set_mode(MODE_HOLD, "commanded")
                return _M.MAV_RESULT_ACCEPTED, name
            if sub == SUB_AUTO_LAND:
                return self._land()
            if sub == SUB_AUTO_TAKEOFF:
                return self._takeoff(None)
            return _M.MAV_RESULT_DENIED, f"{name} not available (no mission/global position)"
        if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED):
            self._set_mode((main, 0), "commanded")
            return _M.MAV_RESULT_ACCEPTED, name
        return _M.MAV_RESULT_DENIED, f"unknown main mode {main}"

    # ================================================================== setpoints
    def _on_setpoint(self, m: Any) -> None:
        if m.target_system not in (0, 1):
            return
        if m.coordinate_frame != _M.MAV_FRAME_LOCAL_NED:
            self._warn_once(f"frame{m.coordinate_frame}",
                            f"SET_POSITION_TARGET_LOCAL_NED in frame {m.coordinate_frame} "
                            "ignored (only MAV_FRAME_LOCAL_NED = 1)")
            return
        mask = int(m.type_mask)
        if mask & _MASK_FORCE:
            self._warn_once("force", "SET_POSITION_TARGET_LOCAL_NED force setpoints ignored")
            return

        def use(bits: int, *vals: float) -> bool:
            return not (mask & bits) and _finite(*vals)

        pos_xy = (float(m.y), float(m.x)) if use(_MASK_X | _MASK_Y, m.x, m.y) else None
        height = self.opts.ground_z_ned_m - float(m.z) if use(_MASK_Z, m.z) else None
        vel_xy = (float(m.vy), float(m.vx)) if use(_MASK_VX | _MASK_VY, m.vx, m.vy) else None
        vel_up = -float(m.vz) if use(_MASK_VZ, m.vz) else None
        acc_xy = (float(m.afy), float(m.afx)) if use(_MASK_AX | _MASK_AY, m.afx, m.afy) else None
        yaw = wrap_2pi(math.pi / 2.0 - float(m.yaw)) if use(_MASK_YAW, m.yaw) else None
        rate = -float(m.yaw_rate) if use(_MASK_YAW_RATE, m.yaw_rate) else None
        if pos_xy is None and vel_xy is None:
            self._warn_once("nopos", "setpoint without x/y position or velocity: holding x/y")
        self._sp = _Setpoint(pos_xy, height, vel_xy, vel_up, acc_xy, yaw, rate)
        t = self.sim.t_s
        if self._sp_last is None or t - self._sp_last > _OFFBOARD_MAX_GAP_S:
            self._sp_stream_start = t
            self._sp_times.clear()
        self._sp_last = t
        self._sp_times.append(t)
        while self._sp_times and t - self._sp_times[0] > 1.5:
            self._sp_times.popleft()
        if self._offboard:
            self._apply_setpoint()

    def _apply_setpoint(self) -> None:
        """Hand the offboard setpoint (ENU) to the emulated controller and height model."""
        sp = self._sp
        if sp is None or not self._offboard:
            return
        st = self.sim.state()
        cur_sp = self.ap.setpoint
        if sp.pos_xy_enu is not None:
            pos = sp.pos_xy_enu
        elif sp.vel_xy_enu is not None:
            pos = (float(st.pos_xy_m[0]), float(st.pos_xy_m[1]))
        else:
            pos = (cur_sp[0], cur_sp[1]) if cur_sp is not None else tuple(st.pos_xy_m)
        if sp.yaw_enu is not None:
            yaw = sp.yaw_enu
        elif sp.yaw_rate_enu is not None:
            yaw = float(st.yaw_rad)
        else:
            yaw = cur_sp[2] if cur_sp is not None else float(st.yaw_rad)
        self.ap.set_setpoint(pos, yaw, sp.acc_xy_enu, sp.vel_xy_enu, sp.yaw_rate_enu or 0.0)
        if sp.height_m is not None and self.landed_state != _M.MAV_LANDED_STATE_ON_GROUND:
            self._h_target = sp.height_m     # below 0 descends to a touchdown
        elif sp.height_m is None:
            self._h_target = self.height_m

    # ================================================================== receive
    def _receive_mavlink(self) -> None:
        for _ in range(200):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:     # e.g. ICMP port unreachable from a vanished peer
                log.debug("MAVLink socket: %s", e)
                return
            try:
                msgs = self._mav_rx.parse_buffer(data) or []
            except Exception as e:  # noqa: BLE001 - garbage from the network
                self.bad_datagrams += 1
                log.warning("unparseable MAVLink datagram (%d bytes) from %s:%d: %s",
                            len(data), addr[0], addr[1], e)
                continue
            for m in msgs:
                try:
                    self._dispatch(m)
                except Exception as e:  # noqa: BLE001 - a bad field must not kill the sim
                    self.bad_datagrams += 1
                    log.warning("MAVLink %s from %s:%d not handled: %s: %s", m.get_type(),
                                addr[0], addr[1], type(e).__name__, e)
                    log.debug("details", exc_info=True)

    def _dispatch(self, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self.bad_datagrams += 1
            self._warn_once("bad_data", f"garbage on the MAVLink port ignored ({m.reason})")
            return
        if m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
            return                       # our own echo
        self.messages_in += 1
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(m)
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(m)
        elif mtype == "SET_MODE":
            if m.target_system == 1 and m.base_mode & _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                res, why = self._request_mode(*decode_px4_custom_mode(m.custom_mode))
                log.info("SET_MODE -> %s (%s)", _result_name(res), why)
        elif mtype == "PARAM_REQUEST_LIST":
            if m.target_system in (0, 1):
                for i, name in enumerate(_PARAMS):
                    self._send_param(name, i)
        elif mtype == "PARAM_REQUEST_READ":
            if m.target_system in (0, 1):
                self._on_param_read(m)
        elif mtype == "PARAM_SET":
            if m.target_system in (0, 1):
                self._on_param_set(m)
        elif mtype == "PING" and m.target_system == 0 and not self._mav_silent():
            self._send(self._mav_tx.ping_encode(m.time_usec, m.seq, m.get_srcSystem(),
                                                m.get_srcComponent()))
        elif mtype == "TIMESYNC" and m.tc1 == 0 and not self._mav_silent():
            self._send(self._mav_tx.timesync_encode(int(self.sim.t_s * 1e9), m.ts1))
        # HEARTBEAT and everything else from peers: nothing to do

    def _on_command(self, m: Any) -> None:
        if m.target_system not in (0, 1) or m.target_component not in (0, 1):
            return
        cmd = int(m.command)
        is_int = m.get_type() == "COMMAND_INT"
        p = [m.param1, m.param2, m.param3, m.param4]
        p += [float(m.x), float(m.y), float(m.z)] if is_int else [m.param5, m.param6, m.param7]
        res, why = self._handle_command(cmd, p)
        lvl = logging.DEBUG if cmd in (_M.MAV_CMD_SET_MESSAGE_INTERVAL,
                                       _M.MAV_CMD_REQUEST_MESSAGE,
                                       _M.MAV_CMD_GET_MESSAGE_INTERVAL) else logging.INFO
        log.log(lvl, "command %s from %d/%d -> %s (%s)", _cmd_name(cmd), m.get_srcSystem(),
                m.get_srcComponent(), _result_name(res), why)
        self._send(self._mav_tx.command_ack_encode(cmd, res, 0, 0, m.get_srcSystem(),
                                                   m.get_srcComponent()))

    def _handle_command(self, cmd: int, p: list[float]) -> tuple[int, str]:
        if cmd == _M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not _finite(p[0]):
                return _M.MAV_RESULT_DENIED, "non-finite param1"
            if p[0] >= 0.5:
                return self._arm()
            if self.landed_state != _M.MAV_LANDED_STATE_ON_GROUND \
                    and not (_finite(p[1]) and int(round(p[1])) == _FORCE_DISARM_MAGIC):
                return _M.MAV_RESULT_DENIED, "in the air (force with param2 = 21196)"
            self._disarm("commanded")
            return _M.MAV_RESULT_ACCEPTED, "disarmed"
        if cmd == _M.MAV_CMD_NAV_TAKEOFF:
            alt = float(p[6]) if math.isfinite(p[6]) and p[6] > 0.0 else None
            return self._takeoff(alt)
        if cmd == _M.MAV_CMD_NAV_LAND:
            return self._land()
        if cmd == _M.MAV_CMD_DO_SET_MODE:
            if not _finite(p[0], p[1], p[2]):
                return _M.MAV_RESULT_DENIED, "non-finite mode"
            if not int(p[0]) & _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return _M.MAV_RESULT_DENIED, "base mode without CUSTOM_MODE_ENABLED"
            return self._request_mode(int(p[1]), int(p[2]))
        if cmd == _M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if cmd == _M.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id not in self._streams and msg_id != _M.MAVLINK_MSG_ID_HEARTBEAT:
                return _M.MAV_RESULT_DENIED, f"message {msg_id} not streamed"
            iv = 1.0 if msg_id == _M.MAVLINK_MSG_ID_HEARTBEAT else self._streams[msg_id][0]
            self._send(self._mav_tx.message_interval_encode(
                msg_id, -1 if iv is None else int(round(iv * 1e6))))
            return _M.MAV_RESULT_ACCEPTED, "interval sent"
        if cmd == _M.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id == 300:                 # PROTOCOL_VERSION
                self._send_protocol_version()
                return _M.MAV_RESULT_ACCEPTED, "sent"
            sender = self._senders.get(msg_id)
            if sender is None:
                return _M.MAV_RESULT_DENIED, f"message {msg_id} not available"
            sender()
            return _M.MAV_RESULT_ACCEPTED, "sent"
        if cmd == _M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_autopilot_version()
            return _M.MAV_RESULT_ACCEPTED, "sent"
        if cmd == _M.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            self._send_protocol_version()
            return _M.MAV_RESULT_ACCEPTED, "sent"
        return _M.MAV_RESULT_UNSUPPORTED, "not emulated"

    def _set_interval(self, msg_id_f: float, interval_us: float) -> tuple[int, str]:
        if not _finite(msg_id_f, interval_us):
            return _M.MAV_RESULT_DENIED, "non-finite parameters"
        msg_id = int(msg_id_f)
        if msg_id not in self._streams:
            return _M.MAV_RESULT_DENIED, f"message {msg_id} not streamed"
        if interval_us == 0:
            iv = self._default_intervals[msg_id]
        elif interval_us < 0:
            iv = None
        else:
            iv = max(_STREAM_MIN_INTERVAL_S, interval_us * 1e-6)
        self._streams[msg_id] = [iv, self.sim.t_s]
        self._next_stream_t = self.sim.t_s
        return _M.MAV_RESULT_ACCEPTED, (f"message {msg_id} off" if iv is None
                                        else f"message {msg_id} at {1.0 / iv:.1f} Hz")

    def _on_param_read(self, m: Any) -> None:
        names = list(_PARAMS)
        pid = _param_id(m.param_id)
        if m.param_index >= 0:
            if m.param_index < len(names):
                self._send_param(names[m.param_index], m.param_index)
            return
        if pid in self.params:
            self._send_param(pid, names.index(pid))
        else:
            log.debug("PARAM_REQUEST_READ of unknown %r ignored", pid)

    def _on_param_set(self, m: Any) -> None:
        pid = _param_id(m.param_id)
        if pid not in self.params:
            log.info("PARAM_SET of unknown %r ignored", pid)
            return
        ptype = _PARAMS[pid][0]
        v = float(_int_of_f32_bits(m.param_value)) if ptype == _INT32 else float(m.param_value)
        if not math.isfinite(v):
            log.warning("PARAM_SET %s to a non-finite value ignored", pid)
        else:
            self.params[pid] = v
            log.info("param %s = %g", pid, v)
        self._send_param(pid, list(_PARAMS).index(pid))

    def _receive_control(self) -> None:
        assert self._ctl_sock is not None
        for _ in range(50):
            try:
                data, addr = self._ctl_sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                log.debug("control socket: %s", e)
                return
            try:
                reply = self.control(data.decode("utf-8", errors="replace"))
            except Exception as e:  # noqa: BLE001 - a bad command must not kill the sim
                reply = f"error {type(e).__name__}: {e}"
            with contextlib.suppress(OSError):
                self._ctl_sock.sendto(reply.encode("utf-8"), addr)

    def control(self, line: str) -> str:
        """Execute one control-channel command (see the module docstring); the reply."""
        words = line.strip().lower().split()
        if not words:
            return "error empty command"
        cmd, args = words[0], words[1:]
        t = self.sim.t_s

        def seconds() -> float:
            if not args:
                raise ValueError("missing SECONDS")
            v = float(args[0])
            if not (math.isfinite(v) and 0.0 <= v <= 3600.0):
                raise ValueError(f"SECONDS {args[0]!r} outside 0..3600")
            return v

        try:
            if cmd == "silence":
                dur = seconds()
                which = args[1] if len(args) > 1 else "all"
                if which not in ("all", "mavlink", "arms"):
                    return f"error unknown link {which!r} (all, mavlink, arms)"
                if which in ("all", "mavlink"):
                    self._silent_mav_until = t + dur
                if which in ("all", "arms"):
                    self._silent_arms_until = t + dur
                log.warning("fault: silence %s for %.2f s sim (from %.2f)", which, dur, t)
                return f"ok silence {which} until {t + dur:.3f}"
            if cmd == "nan":
                dur = seconds()
                self._nan_until = t + dur
                log.warning("fault: NaN odometry for %.2f s sim (from %.2f)", dur, t)
                return f"ok nan until {t + dur:.3f}"
            if cmd == "freeze":
                dur = seconds()
                self._frozen = self._odom_ned_live()
                self._freeze_until = t + dur
                log.warning("fault: frozen odometry for %.2f s sim (from %.2f)", dur, t)
                return f"ok freeze until {t + dur:.3f}"
            if cmd == "arm_dead":
                if len(args) != 2:
                    raise ValueError("expected ARM (0..3 or all) and SECONDS")
                which = args[0]
                if which == "all":
                    arms = list(range(N_ARMS))
                elif which.isdigit() and int(which) < N_ARMS:
                    arms = [int(which)]
                else:
                    raise ValueError(f"ARM {which!r} is not 0..{N_ARMS - 1} or all")
                args = args[1:]
                dur = seconds()
                for i in arms:
                    self._arm_dead_until[i] = t + dur
                log.warning("fault: arm %s dead (NaN) for %.2f s sim (from %.2f)", which,
                            dur, t)
                return f"ok arm_dead {which} until {t + dur:.3f}"
            if cmd == "arm_garbage":
                dur = seconds()
                self._arm_garbage_until = t + dur
                log.warning("fault: malformed arm packets for %.2f s sim (from %.2f)", dur, t)
                return f"ok arm_garbage until {t + dur:.3f}"
            if cmd == "mode":
                if not args or args[0] not in PILOT_MODES:
                    return f"error mode: expected one of {', '.join(sorted(PILOT_MODES))}"
                mode = PILOT_MODES[args[0]]
                if mode == MODE_LAND:
                    self._land()
                else:
                    self._set_mode(mode, "pilot switch (control channel)")
                return f"ok mode {self.mode_name}"
            if cmd == "status":
                return "ok " + json.dumps(self.status())
            if cmd == "stop":
                self.request_stop()
                return "ok stopping"
        except ValueError as e:
            return f"error {cmd}: {e}"
        return (f"error unknown command {cmd!r} (silence, nan, freeze, arm_dead, arm_garbage, "
                "mode, status, stop)")

    # ================================================================== send
    def _mav_silent(self) -> bool:
        return self.sim.t_s < self._silent_mav_until

    def _nan_active(self) -> bool:
        return self.sim.t_s < self._nan_until

    def _send(self, msg: Any) -> None:
        if self._mav_silent():
            return
        try:
            self._sock.sendto(msg.pack(self._mav_tx), self.target)
        except (BlockingIOError, InterruptedError):
            self._warn_once("txfull", "MAVLink send buffer full: dropping messages")
        except OSError as e:
            self._warn_once(f"tx{e.errno}", f"MAVLink send to {self.target}: {e}")

    def _send_arms(self, t: float, angles: Sequence[float | None]) -> None:
        if self._arm_sock is None or t < self._silent_arms_until:
            return
        angles = [None if t < self._arm_dead_until[i] else a for i, a in enumerate(angles)]
        pkt = encode_arm_packet(self._arm_seq, t, angles)
        if t < self._arm_garbage_until:
            pkt = _garble_arm_packet(pkt, self._arm_seq)
        self._arm_seq = (self._arm_seq + 1) % (1 << 32)
        try:
            self._arm_sock.sendto(pkt, self.opts.arm_feed)
        except (BlockingIOError, InterruptedError):
            self._warn_once("armfull", "arm feed send buffer full: dropping samples")
        except OSError as e:
            self._warn_once(f"arm{e.errno}", f"arm feed to {self.opts.arm_feed}: {e}")

    def _send_due_streams(self) -> None:
        """Send every stream that is due (checked per physics step: 2 ms resolution)."""
        t = self.sim.t_s
        nxt = math.inf
        for msg_id, entry in self._streams.items():
            iv, due = entry
            if iv is None:
                continue
            if t + 1e-9 >= due:
                entry[1] = due = due + iv if due + iv > t else t + iv
                self._senders[msg_id]()
            nxt = min(nxt, due)
        self._next_stream_t = nxt

    def _pos_ned(self, pos_xy_enu: Sequence[float], height_m: float) -> tuple[float, ...]:
        return (float(pos_xy_enu[1]), float(pos_xy_enu[0]), self.opts.ground_z_ned_m - height_m)

    def _time_boot_ms(self) -> int:
        return int(self.sim.t_s * 1000.0) & 0xFFFFFFFF

    def _odom_ned(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], float]:
        """(pos_ned, vel_ned, q_ned_frd, yaw_rate_enu) from the newest noisy sample (the
        frozen one while ``freeze`` is active)."""
        if self.sim.t_s < self._freeze_until and self._frozen is not None:
            pos, vel, q, rate = self._frozen
            if self._nan_active():
                pos, vel = (math.nan,) * 3, (math.nan,) * 3
            return pos, vel, q, rate
        self._frozen = None
        return self._odom_ned_live()

    def _odom_ned_live(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...],
                                      float]:
        o = self._latest_odom
        if o is None:
            st = self.sim.state()
            pos_xy, vel_xy, q, rate = st.pos_xy_m, st.vel_xy_m_s, self._q_true, st.yaw_rate_rad_s
        else:
            pos_xy, vel_xy, q, rate = o.pos_enu_m, o.vel_enu_m_s, o.q_wb, o.yaw_rate_rad_s
        pos = self._pos_ned(pos_xy, self.height_m)
        vel = (float(vel_xy[1]), float(vel_xy[0]), -self.vel_up_m_s)
        if self._nan_active():
            pos, vel = (math.nan,) * 3, (math.nan,) * 3
        return pos, vel, quat_enu_flu_to_ned_frd_tuple(q), float(rate)

    def _send_local_position(self) -> None:
        pos, vel, _, _ = self._odom_ned()
        self._send(self._mav_tx.local_position_ned_encode(self._time_boot_ms(), *pos, *vel))

    def _send_odometry(self) -> None:
        pos, vel, q, rate = self._odom_ned()
        if self.opts.odometry_velocity_frame == "body_frd":
            child = _M.MAV_FRAME_BODY_FRD
            v = vel if not _finite(*vel) else tuple(
                float(c) for c in quat_rotate(quat_conjugate(q), vel))
        else:
            child, v = _M.MAV_FRAME_LOCAL_NED, vel
        cov = [math.nan] + [0.0] * 20
        self._send(self._mav_tx.odometry_encode(
            int(self.sim.t_s * 1e6), _M.MAV_FRAME_LOCAL_NED, child, *pos, list(q), *v,
            0.0, 0.0, -rate, cov, cov, 0, _M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100))

    def _send_attitude(self) -> None:
        _, _, q, rate = self._odom_ned()
        roll, pitch, yaw = euler_zyx(q)
        self._send(self._mav_tx.attitude_encode(self._time_boot_ms(), roll, pitch, yaw,
                                                0.0, 0.0, -rate))

    def _send_attitude_quaternion(self) -> None:
        _, _, q, rate = self._odom_ned()
        self._send(self._mav_tx.attitude_quaternion_encode(self._time_boot_ms(), *q,
                                                           0.0, 0.0, -rate))

    def _send_sys_status(self) -> None:
        s = _M
        present = (s.MAV_SYS_STATUS_SENSOR_3D_GYRO | s.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | s.MAV_SYS_STATUS_SENSOR_3D_MAG | s.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | s.MAV_SYS_STATUS_SENSOR_VISION_POSITION | s.MAV_SYS_STATUS_AHRS
                   | s.MAV_SYS_STATUS_PREARM_CHECK)
        health = present
        if self._nan_active():
            health &= ~(s.MAV_SYS_STATUS_SENSOR_VISION_POSITION | s.MAV_SYS_STATUS_PREARM_CHECK)
        self._send(self._mav_tx.sys_status_encode(present, present, health, 150, 16000, 800,
                                                  90, 0, 0, 0, 0, 0, 0))

    def _send_extended_sys_state(self) -> None:
        self._send(self._mav_tx.extended_sys_state_encode(_M.MAV_VTOL_STATE_UNDEFINED,
                                                          int(self.landed_state)))

    def _send_battery_status(self) -> None:
        volts = [4000] * 4 + [65535] * 6
        self._send(self._mav_tx.battery_status_encode(
            0, _M.MAV_BATTERY_FUNCTION_ALL, _M.MAV_BATTERY_TYPE_LIPO, 2500, volts, 800, -1, -1,
            90))

    def _send_home_position(self) -> None:
        h = self._home_ned
        c, s_ = math.cos(self._home_yaw_ned / 2.0), math.sin(self._home_yaw_ned / 2.0)
        self._send(self._mav_tx.home_position_encode(0, 0, 0, h[0], h[1], h[2], [c, 0.0, 0.0, s_],
                                                     0.0, 0.0, 0.0, int(self.sim.t_s * 1e6)))

    def _send_heartbeat(self) -> None:
        base = _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= _M.MAV_MODE_FLAG_SAFETY_ARMED
        if self.main_mode in (MAIN_AUTO, MAIN_OFFBOARD):
            base |= _M.MAV_MODE_FLAG_AUTO_ENABLED | _M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.main_mode in (MAIN_POSCTL, MAIN_ALTCTL, MAIN_AUTO, MAIN_OFFBOARD):
            base |= _M.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = _M.MAV_STATE_ACTIVE if self.armed else _M.MAV_STATE_STANDBY
        self._send(self._mav_tx.heartbeat_encode(
            _M.MAV_TYPE_QUADROTOR, _M.MAV_AUTOPILOT_PX4, base,
            px4_custom_mode(self.main_mode, self.sub_mode), status))

    def _send_autopilot_version(self) -> None:
        c = _M
        caps = (c.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | c.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | c.MAV_PROTOCOL_CAPABILITY_MISSION_INT | c.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | c.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | c.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | c.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | c.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        version = (1 << 24) | (15 << 16) | (4 << 8) | 255      # PX4 v1.15.4, release
        self._send(self._mav_tx.autopilot_version_encode(
            caps, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x534E414D))

    def _send_protocol_version(self) -> None:
        self._send(self._mav_tx.protocol_version_encode(200, 100, 200, [0] * 8, [0] * 8))

    def _send_param(self, name: str, index: int) -> None:
        ptype = _PARAMS[name][0]
        v = self.params[name]
        wire = _f32_bits_of_int(int(v)) if ptype == _INT32 else v
        self._send(self._mav_tx.param_value_encode(name.encode("ascii"), wire, ptype,
                                                   len(_PARAMS), index))

    def _statustext(self, severity: int, text: str) -> None:
        self._send(self._mav_tx.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning("%s", text)

    # ================================================================== truth
    def _write_truth(self, complete: bool) -> None:
        if self._truth_dir is None:
            return
        try:
            if self._traj_file is not None and not self._traj_file.closed and self._traj_rows:
                self._traj_file.write("".join(self._traj_rows))
                self._traj_rows.clear()
                self._traj_file.flush()
            start = self.offboard_start_sim_s
            first = self.first_contact_sim_s
            wall = time.monotonic() - self._wall_start
            doc = {
                "version": 1, "world": self.world.name, "speed": self.opts.speed,
                "seed": self.opts.seed, "ground_z_ned_m": self.opts.ground_z_ned_m,
                "sim_time_s": round(self.sim.t_s, 4), "wall_time_s": round(wall, 3),
                "real_time_factor": round(self.real_time_factor(), 4),
                "offboard_start_sim_s": start,
                "offboard_entries_sim_s": self._offboard_entries[:20],
                "first_contact_sim_s": first,
                "first_contact_s": None if first is None or start is None else first - start,
                "first_contact_any_sim_s": self.first_contact_any_sim_s,
                "contact_time_s": round(self._contact_time_s, 4),
                "mode": self.mode_name, "armed": self.armed, "lag_resets": self.lag_resets,
                "complete": complete,
            }
            tmp = self._truth_dir / "truth.json.tmp"
            tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
            os.replace(tmp, self._truth_dir / "truth.json")
        except OSError as e:
            self._warn_once("truth", f"cannot write truth files in {self._truth_dir}: {e}")


def _garble_arm_packet(pkt: bytes, seq: int) -> bytes:
    """A malformed variant of an arm-feed datagram (``arm_garbage``), by ``seq``: cut
    short, a bad magic, an unsupported version, an infinite angle."""
    kind = seq % 4
    if kind == 0:
        return pkt[:-3]
    if kind == 1:
        return b"XXXX" + pkt[4:]
    if kind == 2:
        return pkt[:4] + struct.pack("<H", 99) + pkt[6:]
    return pkt[:20] + struct.pack("<f", math.inf) + pkt[24:]


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0].strip()


def _result_name(res: int) -> str:
    e = _M.enums["MAV_RESULT"].get(res)
    return e.name.removeprefix("MAV_RESULT_") if e is not None else str(res)


def _cmd_name(cmd: int) -> str:
    e = _M.enums["MAV_CMD"].get(cmd)
    return e.name.removeprefix("MAV_CMD_") if e is not None else str(cmd)


# --------------------------------------------------------------------------- CLI


def build_arg_parser() -> argparse.ArgumentParser:
    d = AutopilotOptions()
    p = argparse.ArgumentParser(
        prog="python -m sim_bridge.mavlink_autopilot",
        description="PX4-like simulated autopilot over MAVLink (UDP) with the planar physics.")
    p.add_argument("--world", default=d.world, help="bundled world name or YAML path")
    p.add_argument("--config", default=None,
                   help="snamd YAML config, as snamd run reads it (vehicle section used)")
    p.add_argument("--profile", default=None, choices=("snamd", "thesis"))
    p.add_argument("--sim-config", default=None, help="simulator YAML (physics/autopilot/sensors)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--speed", type=float, default=d.speed, help="sim time / wall time, 0.5..5")
    p.add_argument("--target", default="udp:127.0.0.1:14540",
                   help="where MAVLink goes (the companion's udpin port)")
    p.add_argument("--bind", default="0.0.0.0:14580", help="our MAVLink UDP port")
    p.add_argument("--arm-feed", default="127.0.0.1:14561",
                   help="HOST:PORT for arm-angle datagrams, or 'off'")
    p.add_argument("--control", default=None, help="HOST:PORT of the fault-injection channel")
    p.add_argument("--ground-z-ned", type=float, default=d.ground_z_ned_m,
                   help="LOCAL_POSITION_NED.z on the ground (EKF origin above ground)")
    p.add_argument("--takeoff-alt", type=float, default=d.takeoff_alt_m,
                   help="default take-off height above ground, m (MIS_TAKEOFF_ALT)")
    p.add_argument("--stream-rate", type=float, default=d.stream_rate_hz,
                   help="default rate of the position/attitude streams, Hz (sim time)")
    p.add_argument("--duration", type=float, default=None, help="stop after this sim time, s")
    p.add_argument("--truth-out", default=None, help="directory for truth.json + trajectory")
    p.add_argument("--odometry-velocity-frame", default=d.odometry_velocity_frame,
                   choices=("body_frd", "local_ned"))
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def options_from_args(a: argparse.Namespace) -> AutopilotOptions:
    arm = None if a.arm_feed.strip().lower() in ("off", "none", "") else \
        parse_host_port(a.arm_feed, "--arm-feed")
    return AutopilotOptions(
        world=a.world, config=a.config, profile=a.profile, sim_config=a.sim_config,
        seed=a.seed, speed=a.speed, target=parse_host_port(a.target, "--target"),
        bind=parse_host_port(a.bind, "--bind"), arm_feed=arm,
        control=None if a.control is None else parse_host_port(a.control, "--control"),
        ground_z_ned_m=a.ground_z_ned, takeoff_alt_m=a.takeoff_alt,
        stream_rate_hz=a.stream_rate, duration_s=a.duration, truth_out=a.truth_out,
        odometry_velocity_frame=a.odometry_velocity_frame)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; 0 after a clean stop, 2 on bad arguments/configuration."""
    args = build_arg_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        opts = options_from_args(args)
        if opts.duration_s is not None and not opts.duration_s > 0:
            raise ValueError(f"--duration: {opts.duration_s:g} must be > 0")
        node = SimMavlinkAutopilot(opts)
    except (ValueError, OSError) as e:   # ConfigError and WorldError are ValueErrors
        log.error("%s", e)
        return 2
    prev = {}

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        node.request_stop()

    for sig in (signal.SIGTERM, signal.SIGINT):
        prev[sig] = signal.signal(sig, on_signal)
    try:
        return node.run()
    finally:
        for sig, h in prev.items():
            signal.signal(sig, h)


if __name__ == "__main__":
    raise SystemExit(main())

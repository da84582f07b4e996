"""MAVLink I/O with PX4 through MAVSDK-Python 4 (the in-process C++ library; no gRPC server).

The one place where PX4's frames meet the core's:

* PX4 local frame NED (x north, y east, z down), body FRD; the core's world ENU
  (x east, y north, z up), body FLU. ``x_enu = y_ned``, ``y_enu = x_ned``, ``z_enu = -z_ned``;
  yaw_enu = pi/2 - yaw_ned; a body z rate flips sign (FRD z is down).
* Heights: PX4's EKF local origin is not at the ground (SITL v1.15 read z = 1.97, 1.35 and
  -0.06 m on the ground over three boots), so the core's z is the height above the z the
  vehicle had on the ground when it armed (``ground_z_ned_m``), and setpoints' z go back
  through the same offset.

What MAVSDK does by itself and what that means for us (measured or from its sources):

* ``offboard.start()`` fails with NO_SETPOINT_SET unless a setpoint was set first; a
  ``set_*`` call starts MAVSDK's own 20 Hz re-send of that setpoint (so PX4 sees a stream
  before a pilot's switch to OFFBOARD).
* MAVSDK keeps re-sending the LAST setpoint at 20 Hz on its own thread. If snamd's loop
  hangs, PX4's offboard-loss failsafe therefore never fires: :class:`StallGuard` is a thread
  that commands Hold when the control loop stops advancing.
* Setpoints go out as SET_POSITION_TARGET_LOCAL_NED with position, velocity and
  acceleration (``set_position_velocity_acceleration_ned``): the contact force rides on the
  acceleration feed-forward, as the core's Setpoint documents. MAVSDK's offboard API has no
  yaw rate beside a yaw, so the core's yaw-rate feed-forward cannot be sent. Instead it
  becomes a lead on the yaw setpoint: PX4's yaw loop is proportional (rate setpoint =
  MC_YAW_P * yaw error), so a setpoint ``yaw + yaw_rate_ff / MC_YAW_P`` asks for exactly
  the feed-forward rate once the vehicle turns at it. Without it the vehicle lags its yaw
  setpoint in every turn (measured in the lock-step sim: box ends stuck_gave_up with the
  feed-forward dropped, closes the loop at 99.3 % area accuracy with the lead).
* Flight modes are compared as enum members: on Python 3.11 ``str(FlightMode.OFFBOARD)``
  is "7".
* ``health_all_ok`` needs GPS, and ``health.is_local_position_ok`` is set true by every
  LOCAL_POSITION_NED it receives (besides SYS_STATUS's GPS/flow/vision bits): neither tells
  a valid estimate from PX4 1.15's stream (below). SYS_STATUS is read directly instead,
  through MAVSDK's MavlinkDirect plugin.

What real PX4 (v1.15.2 SITL) showed, and what the link does about it:

* PX4 1.15 streams LOCAL_POSITION_NED on every estimator update, valid or not (52 m of
  drift was seen before EKF2 aligned), so a first or a steady stream proves nothing.
  PX4 fills SYS_STATUS from its health report (``mavlink/streams/SYS_STATUS.hpp``): the
  local position estimate's health component is the MAV_SYS_STATUS_AHRS bit, healthy when
  the estimator checks report no error or warning for it. That bit (present, enabled and
  healthy) is the valid estimate (:func:`estimate_ok_from_sys_status`), and
  :meth:`MavlinkLink.local_position_valid` asks for it and a fresh, finite stream.
* Arming is PX4's call: it answers COMMAND_DENIED ("Arming denied: Resolve system health
  failures first") until its arming checks pass, then says "Ready for takeoff!". The same
  verdict is SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK health bit (set when the health
  report's ``can_arm_mode_flags`` allow the current mode). :meth:`MavlinkLink.arm` waits
  for it (bounded, logging what it waits for and PX4's own status texts), then retries a
  denied arming a few times.
* ``connect`` is cancellable at once (a SIGTERM while no autopilot answers must not wait
  out the connect timeout).
* PX4's estimated velocity can be too noisy to differentiate into a contact force (on
  SIH's GNSS it disagreed with the change of its position by 0.2-0.4 m/s). With ``imu``
  (the daemon sets it when the core reads it, :func:`snamd.wrench.follows_imu`: for
  ``wrench.residual: accelerometer``, and to take each arm's own mass out of its spring)
  the link also follows HIGHRES_IMU (MAVSDK's ``imu``; PX4 streams it at 50 Hz on an
  onboard link): its specific force rides on each Odometry while fresh (snamd/wrench.py).
  Only then: another 50 Hz stream and its callbacks are not worth their cost to a daemon
  that does not read them. An autopilot that refuses the stream (the project's own) is
  logged once at info level.

What the ground station is told: :class:`StatusTextSender` sends snamd's mission texts
(:mod:`snamd.ground_texts`) as STATUSTEXT through MAVSDK's ServerUtility plugin, from
MAVSDK's own system and component id (1/195, measured on the wire: QGroundControl lists it
under the vehicle, system 1). PX4 passes them on to the ground station only when the
companion's MAVLink instance and the ground station's both forward (MAV_x_FORWARD; PX4
1.15's ``Mavlink::forward_message``), see docs/raspberry-pi.md.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .frames import enu_to_ned, frd_to_flu, ned_to_enu, quat_ned_frd_to_enu_flu, yaw_enu_to_ned
from .ground_texts import GroundText, GroundTexts, MavSeverity
from .types import Odometry, Setpoint

log = logging.getLogger("snamd.mavlink")

DEFAULT_URL = "udpin://0.0.0.0:14540"
MAX_YAW_LEAD_RAD = 0.5     # the yaw-rate lead (see setpoint_to_px4) is clamped to this


class LinkError(RuntimeError):
    """The link to the autopilot failed; ``str()`` is one line."""


class Mode(enum.Enum):
    """PX4 flight modes as snamd names them (mapped from MAVSDK's enum by member)."""

    UNKNOWN = "unknown"
    READY = "ready"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    MISSION = "mission"
    RTL = "rtl"
    LAND = "land"
    OFFBOARD = "offboard"
    MANUAL = "manual"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    ACRO = "acro"
    STABILIZED = "stabilized"
    OTHER = "other"


class Landed(enum.Enum):
    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


def mode_from_mavsdk(fm) -> Mode:
    """MAVSDK FlightMode member -> Mode (by member name, never by ``str()``)."""
    name = getattr(fm, "name", None)
    table = {"RETURN_TO_LAUNCH": Mode.RTL, "FOLLOW_ME": Mode.OTHER, "RATTITUDE": Mode.OTHER}
    if name in table:
        return table[name]
    try:
        return Mode[name] if name else Mode.UNKNOWN
    except KeyError:
        return Mode.OTHER


def landed_from_mavsdk(ls) -> Landed:
    try:
        return Landed[getattr(ls, "name", "UNKNOWN")]
    except KeyError:
        return Landed.UNKNOWN


# ---------------------------------------------------------------- frames (pure, tested)

def odometry_from_px4(t_s: float, pos_ned_m, vel_ned_m_s, q_ned_frd, rates_frd_rad_s,
                      ground_z_ned_m: float, accel_frd_m_s2=None) -> Odometry:
    """PX4 local position/velocity (NED), attitude (NED->FRD), body rates (FRD) and,
    where given, the accelerometer's specific force (FRD, HIGHRES_IMU: -g on z hovering)
    -> the core's Odometry (ENU/FLU, z = height above the on-ground z at arming)."""
    sf = None
    if accel_frd_m_s2 is not None:
        a = frd_to_flu(np.asarray(accel_frd_m_s2, float))
        sf = (float(a[0]), float(a[1]), float(a[2]))
    n, e, d = (float(v) for v in pos_ned_m)
    pos = ned_to_enu((n, e, d - ground_z_ned_m))       # z: height above the ground
    vel = ned_to_enu(np.asarray(vel_ned_m_s, float))
    q = quat_ned_frd_to_enu_flu(np.asarray(q_ned_frd, float))
    return Odometry(t_s, (float(pos[0]), float(pos[1]), float(pos[2])),
                    (float(vel[0]), float(vel[1]), float(vel[2])),
                    (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                    float(frd_to_flu(np.asarray(rates_frd_rad_s, float))[2]),
                    specific_force_body_m_s2=sf)


@dataclass(frozen=True)
class Px4Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED: NED metres, yaw in degrees as MAVSDK takes it."""

    pos_ned_m: tuple[float, float, float]
    yaw_ned_deg: float
    vel_ned_m_s: tuple[float, float, float]
    acc_ned_m_s2: tuple[float, float, float]


def setpoint_to_px4(sp: Setpoint, ground_z_ned_m: float,
                    mc_yaw_p: float = 0.0) -> Px4Setpoint:
    """The core's ENU setpoint (z = height above ground) -> PX4 local NED.

    ``mc_yaw_p`` > 0 (PX4's MC_YAW_P, 1/s) turns the yaw-rate feed-forward into a lead on
    the yaw setpoint (see the module docstring); 0 drops it."""
    lead = sp.yaw_rate_ff_rad_s / mc_yaw_p if mc_yaw_p > 0 else 0.0
    lead = min(max(lead, -MAX_YAW_LEAD_RAD), MAX_YAW_LEAD_RAD)   # never past the turn
    yaw_enu = sp.yaw_rad + lead
    yaw_ned = math.degrees(yaw_enu_to_ned(yaw_enu))
    if yaw_ned > 180.0:
        yaw_ned -= 360.0
    pos = enu_to_ned(np.asarray(sp.pos_enu_m, float))
    vel = enu_to_ned(np.asarray(sp.vel_ff_enu_m_s, float))
    acc = enu_to_ned(np.asarray(sp.acc_ff_enu_m_s2, float))
    return Px4Setpoint((float(pos[0]), float(pos[1]), float(pos[2] + ground_z_ned_m)), yaw_ned,
                       (float(vel[0]), float(vel[1]), float(vel[2])),
                       (float(acc[0]), float(acc[1]), float(acc[2])))


# SYS_STATUS bits (MAV_SYS_STATUS_SENSOR): PX4's local position estimate, its arming verdict,
# and the position sources another autopilot may report instead of an estimate bit
SENSOR_AHRS = 0x200000
SENSOR_PREARM_CHECK = 0x10000000
SENSOR_POSITION_SOURCES = 0x20 | 0x40 | 0x80       # GPS, optical flow, vision position


def estimate_ok_from_sys_status(present: int, enabled: int, health: int) -> bool:
    """SYS_STATUS -> a valid local position estimate.

    PX4 reports its estimate as the AHRS bit; an autopilot that does not mark it present is
    judged by its position sources (GPS, flow, vision: any present, enabled and healthy)."""
    def ok(bits: int) -> bool:
        return bool(present & enabled & health & bits)
    if present & SENSOR_AHRS:
        return ok(SENSOR_AHRS)
    return ok(SENSOR_POSITION_SOURCES)


def armable_from_sys_status(health: int) -> bool:
    """SYS_STATUS -> PX4's arming checks pass for the current mode."""
    return bool(health & SENSOR_PREARM_CHECK)


# ---------------------------------------------------------------- telemetry snapshot

IMU_FRESH_S = 0.1   # an accelerometer sample older than this is not used (HIGHRES_IMU: 50 Hz)


@dataclass
class Telemetry:
    """The newest of each stream, with the monotonic time it arrived."""

    pos_ned_m: tuple[float, float, float] | None = None
    vel_ned_m_s: tuple[float, float, float] | None = None
    t_pos_s: float = -math.inf
    q_ned_frd: tuple[float, float, float, float] | None = None
    t_att_s: float = -math.inf
    t_att_px4_s: float | None = None   # PX4's own time of that sample (time_boot_ms)
    rates_frd_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_frd_m_s2: tuple[float, float, float] | None = None   # HIGHRES_IMU specific force
    t_imu_s: float = -math.inf
    armed: bool = False
    mode: Mode = Mode.UNKNOWN
    landed: Landed = Landed.UNKNOWN
    estimate_ok: bool = False          # SYS_STATUS: a valid estimate (see the docstring)
    armable: bool = False              # SYS_STATUS: PX4's arming checks pass
    status_text: str = ""              # PX4's newest STATUSTEXT ("Arming denied: ...")
    n_health: int = 0
    n_pos: int = 0
    n_att: int = 0


ModeListener = Callable[[Mode, Mode], None]


class MavlinkLink:
    """PX4 over MAVSDK: telemetry in (>= 50 Hz), offboard setpoints and actions out.

    Every call that talks to MAVSDK is awaited through MAVSDK's asyncio wrapper, which runs
    the C call in an executor, so nothing here blocks the event loop.
    """

    def __init__(self, url: str = DEFAULT_URL, *, rate_hz: float = 50.0,
                 clock: Callable[[], float] = time.monotonic, mc_yaw_p: float = 2.8,
                 imu: bool = False):
        self.url = url
        self.imu = imu           # follow HIGHRES_IMU (snamd.wrench.follows_imu)
        self.mc_yaw_p = mc_yaw_p
        self.rate_hz = rate_hz
        self.clock = clock
        self.tel = Telemetry()
        self._ground_z_explicit: float | None = None
        self._ground_z_armed: float | None = None
        self._ground_z_candidate: float | None = None
        self._mavsdk = None
        self._system = None
        self.telemetry = None
        self.offboard = None
        self.action = None
        self.direct = None
        self._status_texts = None           # MAVSDK's ServerUtility, made on the first text
        self._subs: list = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._mode_listeners: list[ModeListener] = []
        self._bad_samples = 0
        self._closed = False

    # ---- connection
    async def connect(self, timeout_s: float = 30.0) -> None:
        """Open the connection URL and wait for the first autopilot; LinkError on failure.

        Cancellable (the daemon cancels it on SIGTERM/SIGINT rather than wait out
        ``timeout_s``): MAVSDK-Python 4's ``first_autopilot`` waits on a future, not a
        thread, and a cancelled connect releases the instance and its port at once. Only
        the opening of the URL (a C call on an executor thread, milliseconds) is let finish
        first: destroying the instance under it would free what it is using."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        opening = asyncio.ensure_future(self._mavsdk.add_any_connection(self.url))
        try:
            await asyncio.shield(opening)
        except asyncio.CancelledError:
            with contextlib.suppress(Exception):
                await opening
            self._release()
            raise
        except Exception as e:  # MavsdkConnectionError and friends: one line up
            self._release()
            raise LinkError(f"cannot open MAVLink connection {self.url!r}: {e}") from None
        try:
            system = await self._mavsdk.first_autopilot(timeout_s)
        except asyncio.CancelledError:
            self._release()
            raise
        if system is None:
            self._release()  # its threads and the listening port go with it
            raise LinkError(f"no autopilot heard on {self.url} within {timeout_s:g} s")
        self._system = system
        from mavsdk.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw
        self._sp_types = (PositionNedYaw, VelocityNedYaw, AccelerationNed)
        self.telemetry = TelemetryAsync(system)
        self.offboard = OffboardAsync(system)
        self.action = ActionAsync(system)
        log.info("autopilot found on %s", self.url)

    async def start_telemetry(self) -> None:
        """Ask for the streams at ``rate_hz`` and follow them.

        The handlers run on MAVSDK's own callback thread and only store the newest sample
        (an attribute assignment, atomic under the GIL): going through MAVSDK's asyncio
        wrapper would wake the event loop for every message of every stream (about 250 per
        second), which measurably delayed the control loop's ticks. Mode changes, which the
        daemon reacts to, are handed to the loop with ``call_soon_threadsafe``."""
        t = self.telemetry
        rates = ["set_rate_position_velocity_ned", "set_rate_attitude_quaternion"]
        if self.imu:
            rates.append("set_rate_imu")
        for name in rates:
            try:
                await getattr(t, name)(self.rate_hz)
            except Exception as e:  # PX4 may refuse a rate; the default rate may still do
                if name == "set_rate_imu":      # an autopilot without HIGHRES_IMU: the
                    # odometry then carries no specific force (snamd/wrench.py says what
                    # the core does without it)
                    log.info("telemetry: no accelerometer stream (%s)", e)
                else:
                    log.warning("telemetry: %s(%g) refused: %s", name, self.rate_hz, e)
        self._loop = asyncio.get_running_loop()
        plugin = t._plugin
        subs = [("subscribe_position_velocity_ned", self._on_posvel),
                ("subscribe_attitude_quaternion", self._on_att),
                ("subscribe_attitude_angular_velocity_body", self._on_rates),
                ("subscribe_armed", self._on_armed),
                ("subscribe_flight_mode", self._on_mode),
                ("subscribe_landed_state", self._on_landed),
                ("subscribe_status_text", self._on_status_text)]
        if self.imu:
            subs.append(("subscribe_imu", self._on_imu))
        for sub, fn in subs:
            self._subs.append((plugin, sub, getattr(plugin, sub)(self._guarded(fn))))
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        self.direct = MavlinkDirectAsync(self._system)   # kept: its __del__ destroys it
        direct = self.direct._plugin
        self._subs.append((direct, "subscribe_message", direct.subscribe_message(
            "SYS_STATUS", self._guarded(self._on_sys_status))))

    def _guarded(self, handler):
        """A malformed sample is logged (three times at most) and never ends the stream."""
        def cb(item, _user_data=None) -> None:
            try:
                handler(item)
            except Exception as e:
                self._bad_samples += 1
                if self._bad_samples <= 3:
                    log.warning("telemetry: bad %s sample ignored: %s",
                                handler.__name__[4:], e)
        return cb

    # ---- stream handlers (tolerate NaN: they are stored, the daemon judges them)
    def _on_posvel(self, pv) -> None:
        p, v = pv.position, pv.velocity
        self.tel.pos_ned_m = (float(p.north_m), float(p.east_m), float(p.down_m))
        self.tel.vel_ned_m_s = (float(v.north_m_s), float(v.east_m_s), float(v.down_m_s))
        self.tel.t_pos_s = self.clock()
        self.tel.n_pos += 1
        z = self.tel.pos_ned_m[2]
        if self.tel.landed == Landed.ON_GROUND and math.isfinite(z):
            # the lowest z while the land detector says ON_GROUND: PX4's heartbeat (armed)
            # and EXTENDED_SYS_STATE lag, the vehicle may be climbing when they arrive
            c = self._ground_z_candidate
            self._ground_z_candidate = z if c is None else max(c, z)

    def _on_att(self, q) -> None:
        self.tel.q_ned_frd = (float(q.w), float(q.x), float(q.y), float(q.z))
        self.tel.t_att_s = self.clock()
        ts = int(getattr(q, "timestamp_us", 0) or 0)
        self.tel.t_att_px4_s = ts * 1e-6 if ts > 0 else None
        self.tel.n_att += 1

    def _on_rates(self, r) -> None:
        self.tel.rates_frd_rad_s = (float(r.roll_rad_s), float(r.pitch_rad_s),
                                    float(r.yaw_rad_s))

    def _on_imu(self, imu) -> None:
        a = imu.acceleration_frd
        self.tel.accel_frd_m_s2 = (float(a.forward_m_s2), float(a.right_m_s2),
                                   float(a.down_m_s2))
        self.tel.t_imu_s = self.clock()

    def _on_armed(self, armed) -> None:
        armed = bool(armed)
        if armed and not self.tel.armed:
            # the z the vehicle had on the ground: the reference of every height
            if self._ground_z_explicit is None and self._ground_z_candidate is not None:
                self._ground_z_armed = self._ground_z_candidate
            gz = self.ground_z_ned_m
            if gz is not None:
                log.info("armed; ground z (NED) = %.3f m", gz)
            else:
                log.info("armed (ground z unknown: never seen on the ground)")
        elif not armed and self.tel.armed:
            log.info("disarmed")
        self.tel.armed = armed

    def _on_mode(self, fm) -> None:
        new = mode_from_mavsdk(fm)
        old = self.tel.mode
        self.tel.mode = new
        if new != old:
            log.info("flight mode %s -> %s", old.value, new.value)
            loop = self._loop
            for cb in list(self._mode_listeners):
                if loop is not None and not loop.is_closed():
                    loop.call_soon_threadsafe(cb, old, new)
                else:
                    cb(old, new)

    def _on_landed(self, ls) -> None:
        new = landed_from_mavsdk(ls)
        if new == Landed.ON_GROUND and self.tel.landed != Landed.ON_GROUND:
            self._ground_z_candidate = None      # landed (again): a new ground
        self.tel.landed = new

    def _on_sys_status(self, m) -> None:
        f = json.loads(m.fields_json)
        present = int(f["onboard_control_sensors_present"])
        enabled = int(f["onboard_control_sensors_enabled"])
        health = int(f["onboard_control_sensors_health"])
        self.tel.estimate_ok = estimate_ok_from_sys_status(present, enabled, health)
        self.tel.armable = armable_from_sys_status(health)
        self.tel.n_health += 1

    def _on_status_text(self, st) -> None:
        text = str(st.text)
        self.tel.status_text = text
        level = getattr(st.type, "name", "INFO")
        if level not in ("DEBUG", "INFO"):
            log.info("PX4 %s: %s", level.lower(), text)

    def on_mode_change(self, cb: ModeListener) -> None:
        self._mode_listeners.append(cb)

    # ---- state for the daemon
    @property
    def ground_z_ned_m(self) -> float | None:
        """PX4 local z of the ground: set explicitly (sim mode, on the ground before
        arming), else the lowest z seen while ON_GROUND before the last arming."""
        if self._ground_z_explicit is not None:
            return self._ground_z_explicit
        return self._ground_z_armed

    def take_ground_z(self) -> float | None:
        """Use the current z as the ground reference (on the ground, before arming)."""
        p = self.tel.pos_ned_m
        if p is not None and math.isfinite(p[2]):
            self._ground_z_explicit = p[2]
        return self.ground_z_ned_m

    def odometry(self, t_s: float) -> Odometry | None:
        """The newest sample as core Odometry stamped ``t_s`` (None before the first),
        with the newest accelerometer sample if it is fresh (``IMU_FRESH_S``).

        The caller checks ``odometry_age_s`` and ``Odometry.is_finite``."""
        tel = self.tel
        if tel.pos_ned_m is None or tel.q_ned_frd is None:
            return None
        gz = self.ground_z_ned_m if self.ground_z_ned_m is not None else 0.0
        accel = tel.accel_frd_m_s2
        if accel is not None and self.clock() - tel.t_imu_s > IMU_FRESH_S:
            accel = None
        return odometry_from_px4(t_s, tel.pos_ned_m, tel.vel_ned_m_s, tel.q_ned_frd,
                                 tel.rates_frd_rad_s, gz, accel)

    def odometry_age_s(self) -> float:
        return self.clock() - min(self.tel.t_pos_s, self.tel.t_att_s)

    @property
    def connected(self) -> bool:
        return self._system is not None and self._system._system.is_connected()

    def local_position_valid(self, min_samples: int = 10) -> bool:
        """A valid estimate: PX4's health says the local position is ok, and the stream is
        fresh and finite after ``min_samples`` samples.

        The stream alone is no test: PX4 1.15 streams LOCAL_POSITION_NED whether its
        estimate is valid or not (see the module docstring)."""
        p = self.tel.pos_ned_m
        return self.tel.estimate_ok and p is not None and \
            all(math.isfinite(v) for v in p) and \
            self.odometry_age_s() < 0.5 and self.tel.n_pos >= min_samples

    def not_ready_for(self) -> list[str]:
        """What PX4 still lacks before an arming can succeed (empty: ready)."""
        tel = self.tel
        missing = []
        if tel.n_health == 0:
            missing.append("a health report (SYS_STATUS)")
        if not self.local_position_valid():
            missing.append("a valid local position estimate")
        if not tel.armable:
            missing.append("PX4's arming checks (SYS_STATUS PREARM_CHECK)")
        return missing

    # ---- commands
    async def set_setpoint(self, sp: Setpoint) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (and MAVSDK's 20 Hz re-send of it from now on).

        Called straight into MAVSDK's C library, not through its asyncio wrapper's executor:
        the call only packs the message and hands it to the UDP/serial socket (tens of
        microseconds, measured by bench_daemon as ``setpoint_send``), while the executor
        round trip cost a thread hand-off per tick."""
        gz = self.ground_z_ned_m if self.ground_z_ned_m is not None else 0.0
        px = setpoint_to_px4(sp, gz, self.mc_yaw_p)
        PositionNedYaw, VelocityNedYaw, AccelerationNed = self._sp_types  # noqa: N806
        try:
            self.offboard._plugin.set_position_velocity_acceleration_ned(
                PositionNedYaw(*px.pos_ned_m, px.yaw_ned_deg),
                VelocityNedYaw(*px.vel_ned_m_s, px.yaw_ned_deg),
                AccelerationNed(*px.acc_ned_m_s2))
        except Exception as e:   # OffboardError and friends: one line up
            raise LinkError(f"setpoint not sent: {e}") from None

    async def start_offboard(self) -> None:
        try:
            await self.offboard.start()
        except Exception as e:
            raise LinkError(f"offboard start refused: {e}") from None

    async def arm(self, *, ready_timeout_s: float = 30.0, attempts: int = 5,
                  retry_s: float = 1.0) -> None:
        """Arm once PX4 is ready; LinkError if it still refuses.

        Waits up to ``ready_timeout_s`` for :meth:`not_ready_for` to empty (PX4's own
        arming verdict, see the module docstring), logging what it waits for, then asks.
        Past the wait it asks anyway: PX4's answer is the verdict. A COMMAND_DENIED or
        BUSY answer is retried ``attempts`` times in all, ``retry_s`` apart (PX4 said
        "Ready for takeoff!" 1-2 s after denying a cold-start arming)."""
        if self.ground_z_ned_m is None:
            self.take_ground_z()
        await self.wait_ready(ready_timeout_s)
        from mavsdk.plugins.action import ActionError, ActionResult
        retry = (ActionResult.COMMAND_DENIED, ActionResult.BUSY)
        for attempt in range(1, attempts + 1):
            try:
                await self.action.arm()
                return
            except ActionError as e:
                why = f"arming refused: {e.result.name}"
                if self.tel.status_text:
                    why += f" (PX4: {self.tel.status_text})"
                if e.result not in retry or attempt == attempts:
                    raise LinkError(why + (f" after {attempt} attempts" if attempt > 1
                                           else "")) from None
                log.warning("%s; retrying in %.3g s (%d/%d)", why, retry_s, attempt,
                            attempts)
            except Exception as e:
                raise LinkError(f"arming refused: {e}") from None
            await asyncio.sleep(retry_s)

    async def wait_ready(self, timeout_s: float, poll_s: float = 0.05) -> bool:
        """Wait until PX4 is ready to arm (True) or ``timeout_s`` passed (False); says what
        it waits for when it starts waiting, when that changes and every 5 s. A polled wait:
        cancelling it is clean (the daemon races it against a stop)."""
        t0 = time.monotonic()
        said, said_at = None, -math.inf
        while True:
            missing = self.not_ready_for()
            if not missing:
                if said is not None:
                    log.info("PX4 ready to arm after %.1f s", time.monotonic() - t0)
                return True
            now = time.monotonic()
            if now - t0 >= timeout_s:
                log.warning("PX4 not ready to arm after %.3g s (no %s); arming anyway",
                            timeout_s, ", no ".join(missing))
                return False
            if missing != said or now - said_at >= 5.0:
                log.info("arming: waiting for %s", ", ".join(missing))
                said, said_at = missing, now
            await asyncio.sleep(poll_s)

    async def takeoff(self, alt_m: float) -> None:
        try:
            await self.action.set_takeoff_altitude(float(alt_m))
            await self.action.takeoff()
        except Exception as e:
            raise LinkError(f"takeoff refused: {e}") from None

    async def hold(self) -> bool:
        try:
            await self.action.hold()
            return True
        except Exception as e:
            log.error("hold command failed: %s", e)
            return False

    async def land(self) -> bool:
        try:
            await self.action.land()
            return True
        except Exception as e:
            log.error("land command failed: %s", e)
            return False

    def hold_blocking(self) -> bool:
        """Hold from a plain thread (the stall guard): MAVSDK's synchronous call."""
        if self.action is None:
            return False
        try:
            self.action._plugin.hold()
            return True
        except Exception as e:
            log.error("hold command (from the stall guard) failed: %s", e)
            return False

    async def stop_offboard(self) -> None:
        """Leave offboard: MAVSDK stops re-sending the setpoint and PX4 switches to Hold;
        LinkError if it is refused (the caller then commands Hold)."""
        try:
            await self.offboard.stop()
        except Exception as e:
            raise LinkError(str(e)) from None

    def send_status_text(self, severity: MavSeverity, text: str) -> None:
        """One STATUSTEXT to the autopilot (and through its forwarding to the ground station);
        LinkError if MAVSDK refuses it.

        A direct call into MAVSDK's C library, like :meth:`set_setpoint`: it packs the
        message and hands it to the socket (5 us median, 0.16 ms at most over 20 warm sends
        and 0.3-0.45 ms for the first, measured on loopback). ``text`` of 49 characters at
        most is one message; MAVSDK chunks longer ones."""
        if self._system is None:
            raise LinkError("status text not sent: not connected")
        from mavsdk.plugins.server_utility import ServerUtility, StatusTextType
        if self._status_texts is None:
            self._status_texts = ServerUtility(self._system._system)
        try:
            # the same names, the values reversed (MAVSDK counts DEBUG = 0)
            self._status_texts.send_status_text(StatusTextType[severity.name], text)
        except Exception as e:
            raise LinkError(f"status text not sent: {e}") from None

    def stop_offboard_blocking(self) -> bool:
        """:meth:`stop_offboard` from a plain thread (the stall guard), MAVSDK's synchronous
        call; False if it failed or there is no connection yet."""
        if self.offboard is None:
            return False
        try:
            self.offboard._plugin.stop()
            return True
        except Exception:
            return False

    def _release(self) -> None:
        """Destroy the Mavsdk instance (a failed connect must not keep its port open)."""
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception as e:
                log.warning("MAVSDK destroy failed: %s", e)
            self._mavsdk = None

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for plugin, sub, handle in self._subs:
            with contextlib.suppress(Exception):
                getattr(plugin, "un" + sub)(handle)
        self._subs.clear()
        self._release()


class SampleClock:
    """When a sample was taken, on our clock, from the autopilot's own timestamp.

    Telemetry is stamped on arrival by default, but a link delivers in bunches (a serial
    buffer, a descheduled process): a sample held back 40 ms and the next on time arrive
    2 ms apart, and differentiating their velocities (the odometry-residual wrench) reads a
    tenfold acceleration. PX4 stamps each message with its boot time; ``local - remote`` is
    then the transport delay plus a constant clock offset, and its minimum over a sliding
    window is the offset with the least delay. ``remote + offset`` is the sample time on our
    clock, immune to bunching, and follows slow drift. A remote time going backwards (an
    autopilot reboot) restarts the window.
    """

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._hist: collections.deque[tuple[float, float]] = collections.deque()
        self._last_remote: float | None = None
        self._last_out: float | None = None

    def update(self, remote_s: float, local_s: float) -> float:
        """The sample time on the local clock (never before the previous one)."""
        if self._last_remote is not None and remote_s < self._last_remote:
            self._hist.clear()
            self._last_out = None
        self._last_remote = remote_s
        d = local_s - remote_s
        h = self._hist
        while h and h[-1][1] >= d:         # a monotone deque: the front is the minimum
            h.pop()
        h.append((remote_s, d))
        while h[0][0] < remote_s - self.window_s:
            h.popleft()
        out = remote_s + h[0][1]
        if self._last_out is not None and out < self._last_out:
            out = self._last_out
        self._last_out = out
        return out


class StatusTextSender:
    """The ground station's texts, sent at their rate off the control loop.

    The loop :meth:`offer` s a text (a queue append and an event set, on the loop's thread:
    it never waits); :meth:`run`, a task of its own, sends what :class:`GroundTexts` says is
    due and sleeps until the next slot. A text MAVSDK refuses is logged (the first of each
    error) and counted; the mission goes on."""

    def __init__(self, link: MavlinkLink, texts: GroundTexts | None = None, *,
                 clock: Callable[[], float] = time.monotonic):
        self.link = link
        self.texts = texts if texts is not None else GroundTexts()
        self.clock = clock
        self.failed = 0
        self._wake = asyncio.Event()
        self._errors_said: set[str] = set()

    def offer(self, text: GroundText | None) -> None:
        if text is not None:
            self.texts.offer(text)
            self._wake.set()

    async def run(self) -> None:
        """Until cancelled: send what is due, then sleep until the next slot or offer."""
        texts = self.texts
        while True:
            now = self.clock()
            for severity, line in texts.due(now):
                self._send(severity, line)
            if texts.waiting:
                await asyncio.sleep(max(texts.next_slot_s(now) - now, 0.001))
            else:
                self._wake.clear()
                await self._wake.wait()

    def _send(self, severity: MavSeverity, line: str) -> None:
        try:
            self.link.send_status_text(severity, line)
            log.debug("ground station <- %s %s", severity.name, line)
        except LinkError as e:
            self.failed += 1
            if str(e) not in self._errors_said:
                self._errors_said.add(str(e))
                log.warning("%s (%r)", e, line)

    async def flush(self, timeout_s: float, poll_s: float = 0.05) -> bool:
        """Wait (at most ``timeout_s``) until no text waits; True if no priority text (the
        end, the safety reactions) is left. They go first, so a short wait is spent on
        them. The :meth:`run` task must be running."""
        t_end = self.clock() + timeout_s
        while self.texts.waiting and self.clock() < t_end:
            await asyncio.sleep(poll_s)
        return not self.texts.priority_waiting

    def summary(self) -> str:
        t = self.texts
        return (f"{t.sent} sent, {t.folded} folded into others, {t.dropped} dropped, "
                f"{t.waiting} unsent, {self.failed} refused by MAVSDK")


class StallGuard:
    """Leaves offboard (Hold) when the control loop stops advancing.

    A plain thread, because a hung asyncio loop cannot run its own watchdog. MAVSDK re-sends
    the last setpoint by itself, so without this PX4 would keep flying a stale setpoint. The
    loop calls :meth:`tick` each time it completes a tick; when ``armed`` and no tick came for
    ``stall_s``, ``on_stall(age_s)`` runs once on this thread (until :meth:`reset`).
    """

    def __init__(self, stall_s: float, on_stall: Callable[[float], None], *,
                 clock: Callable[[], float] = time.monotonic, poll_s: float = 0.02):
        self.stall_s = stall_s
        self.on_stall = on_stall
        self.clock = clock
        self.poll_s = poll_s
        self._last = clock()
        self._armed = False
        self._fired = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="snamd-stall-guard",
                                        daemon=True)
        self.fired_at: float | None = None

    def start(self) -> None:
        self._thread.start()

    def tick(self) -> None:
        self._last = self.clock()

    def arm(self, on: bool) -> None:
        """Watch only while snamd commands the vehicle."""
        self._last = self.clock()
        self._armed = on

    def reset(self) -> None:
        """Watch again after a stall was handled (``on_stall`` runs once per reset)."""
        self._last = self.clock()
        self.fired_at = None
        self._fired = False

    @property
    def fired(self) -> bool:
        return self._fired

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            age = self.clock() - self._last
            if self._armed and not self._fired and age > self.stall_s:
                self._fired = True
                self.fired_at = self.clock()
                try:
                    self.on_stall(age)
                except Exception as e:  # logged, the thread lives on
                    log.error("stall guard reaction failed: %s", e)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

"""snamd.mavlink_io: the pure frame conversions, and MavlinkLink (MAVSDK 4, in-process)
against a scripted PX4-like pymavlink peer (tests/mavlink_peer.py) over UDP loopback.

Every link test gets a fresh port, a fresh peer and a fresh Mavsdk instance, and closes
both. Conditions are polled with generous timeouts; nothing asserts on wall-clock speed.
Facts about what MAVSDK 4.1 sends (measured here, asserted below):

* discovery: a HEARTBEAT from compid 1 with autopilot PX4 is enough; MAVSDK then asks
  REQUEST_MESSAGE(AUTOPILOT_VERSION), REQUEST_MESSAGE(HOME_POSITION) and
  SET_MESSAGE_INTERVAL(EXTENDED_SYS_STATE, 1 s) by itself;
* ``set_rate_*(50)`` -> SET_MESSAGE_INTERVAL(LOCAL_POSITION_NED / ATTITUDE_QUATERNION,
  20000 us);
* ``set_position_velocity_acceleration_ned`` -> SET_POSITION_TARGET_LOCAL_NED, frame
  LOCAL_NED, type_mask 0x0800 (only YAW_RATE ignored: position, velocity, acceleration
  (not force) and yaw used), re-sent at 20 Hz;
* the re-send stops on the first heartbeat that is not OFFBOARD once 3 s have passed since
  ``offboard.start()`` (and about 3 s after a ``set_*`` that was never followed by start);
  in OFFBOARD it never stops by itself;
* hold -> DO_SET_MODE(base, AUTO=4, LOITER=3); offboard start -> DO_SET_MODE(base, 6, 0),
  base = CUSTOM_MODE_ENABLED (1) | SAFETY_ARMED (128) when armed; ``start()`` returns on
  the COMMAND_ACK; land -> NAV_LAND; arm -> COMPONENT_ARM_DISARM(1); takeoff -> PARAM_SET
  MIS_TAKEOFF_ALT (needs the PARAM_VALUE echo) then NAV_TAKEOFF;
* ``ServerUtility.send_status_text`` -> STATUSTEXT from system 1, component 195, severity
  as MAV_SEVERITY (StatusTextType's names, the values reversed), id 0 for a text of 49
  characters at most; a text of exactly 50 goes as two chunks (id > 0, chunk_seq 0 and 1).
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import threading
import time

import numpy as np
import pytest
from mavlink_peer import (
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    SENSORS,
    MavPeer,
    free_udp_port,
)
from mavsdk.plugins.telemetry import FlightMode, LandedState
from pymavlink.dialects.v20 import common as mavlink2

from snamd.frames import quat_to_rotmat, yaw_enu_to_ned, yaw_from_quat
from snamd.ground_texts import GroundText, GroundTexts, MavSeverity
from snamd.mavlink_io import (
    SENSOR_AHRS,
    SENSOR_POSITION_SOURCES,
    SENSOR_PREARM_CHECK,
    Landed,
    LinkError,
    MavlinkLink,
    Mode,
    StallGuard,
    StatusTextSender,
    armable_from_sys_status,
    estimate_ok_from_sys_status,
    landed_from_mavsdk,
    mode_from_mavsdk,
    odometry_from_px4,
    setpoint_to_px4,
)
from snamd.types import Setpoint

GROUND_Z_NED_M = 1.35        # PX4's EKF origin is not at the ground (SITL read 1.35 once)
TYPE_MASK_YAW_RATE_IGNORE = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE  # 0x0800
MAV_CMD = mavlink2
DENIED = mavlink2.MAV_RESULT_DENIED


def q_ned_from_yaw_deg(yaw_deg: float) -> tuple[float, float, float, float]:
    h = math.radians(yaw_deg) / 2
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def base_mode(armed: bool) -> int:
    """DO_SET_MODE's param1 as MAVSDK fills it: custom mode, plus the armed flag it saw."""
    return mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | \
        (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)


def one_line(e: BaseException) -> str:
    s = str(e)
    assert s and "\n" not in s and "Traceback" not in s, s
    return s


# ============================================================== pure: frames

def test_position_velocity_height_ned_to_enu():
    # 2 m north, 3 m east, 0.7 m above the ground z of 1.35 (NED down = 0.65);
    # flying north at 1 m/s while climbing at 0.5 m/s
    odo = odometry_from_px4(12.5, (2.0, 3.0, 0.65), (1.0, 0.0, -0.5), (1, 0, 0, 0),
                            (0.0, 0.0, 0.0), GROUND_Z_NED_M)
    assert odo.t_s == 12.5
    assert odo.pos_enu_m == pytest.approx((3.0, 2.0, 0.7))   # east = +x, north = +y
    assert odo.vel_enu_m_s == pytest.approx((0.0, 1.0, 0.5))
    assert odo.is_finite()
    # on the ground z itself the height is 0, below it negative
    assert odometry_from_px4(0, (0, 0, GROUND_Z_NED_M), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0),
                             GROUND_Z_NED_M).pos_enu_m[2] == pytest.approx(0.0)
    assert odometry_from_px4(0, (0, 0, 1.45), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0),
                             GROUND_Z_NED_M).pos_enu_m[2] == pytest.approx(-0.1)


def test_body_yaw_rate_sign():
    # FRD z points down: +0.4 rad/s about it turns the nose clockwise seen from above,
    # which is a negative (clockwise) yaw rate about FLU z (up)
    odo = odometry_from_px4(0, (0, 0, 0), (0, 0, 0), (1, 0, 0, 0), (0.1, 0.2, 0.4), 0.0)
    assert odo.yaw_rate_rad_s == pytest.approx(-0.4)


@pytest.mark.parametrize("yaw_ned_deg, yaw_enu_rad", [
    (0.0, math.pi / 2),          # facing north
    (90.0, 0.0),                 # facing east: identity heading in ENU
    (180.0, 3 * math.pi / 2),    # south
    (-90.0, math.pi),            # west
    (30.0, math.radians(60.0)),
])
def test_attitude_heading_ned_to_enu(yaw_ned_deg, yaw_enu_rad):
    odo = odometry_from_px4(0, (0, 0, 0), (0, 0, 0), q_ned_from_yaw_deg(yaw_ned_deg),
                            (0, 0, 0), 0.0)
    assert math.cos(yaw_from_quat(odo.q_wb) - yaw_enu_rad) == pytest.approx(1.0, abs=1e-12)
    # level stays level: body z (up) along world z (up)
    assert quat_to_rotmat(odo.q_wb)[:, 2] == pytest.approx([0, 0, 1], abs=1e-12)


def test_vehicle_facing_east_is_identity_in_enu():
    odo = odometry_from_px4(0, (0, 0, 0), (0, 0, 0), q_ned_from_yaw_deg(90.0), (0, 0, 0), 0.0)
    assert abs(np.dot(odo.q_wb, (1.0, 0.0, 0.0, 0.0))) == pytest.approx(1.0, abs=1e-12)


def test_attitude_roll_and_pitch_keep_their_physical_meaning():
    # facing north, right side down by 0.3 rad (FRD roll +0.3)
    c, s = math.cos(0.15), math.sin(0.15)
    roll = odometry_from_px4(0, (0, 0, 0), (0, 0, 0), (c, s, 0, 0), (0, 0, 0), 0.0)
    r = quat_to_rotmat(roll.q_wb)
    assert r[2, 1] == pytest.approx(math.sin(0.3))   # the left side (FLU y) goes up
    assert r[:, 0] == pytest.approx([0, 1, 0], abs=1e-12)  # nose still north (+y ENU)
    # nose up by 0.2 rad (FRD pitch +0.2)
    c, s = math.cos(0.1), math.sin(0.1)
    pitch = odometry_from_px4(0, (0, 0, 0), (0, 0, 0), (c, 0, s, 0), (0, 0, 0), 0.0)
    nose = quat_to_rotmat(pitch.q_wb)[:, 0]
    assert nose[2] == pytest.approx(math.sin(0.2))   # the nose (FLU x) points up
    assert nose[1] == pytest.approx(math.cos(0.2))   # and north


def test_setpoint_enu_to_ned():
    sp = Setpoint((3.0, 2.0, 0.7), math.pi / 2, acc_ff_enu_m_s2=(0.0, -1.0, 2.0),
                  vel_ff_enu_m_s=(0.4, 0.0, 0.3))
    px = setpoint_to_px4(sp, GROUND_Z_NED_M)
    assert px.pos_ned_m == pytest.approx((2.0, 3.0, 0.65))   # 0.7 m above z_ground 1.35
    assert px.yaw_ned_deg == pytest.approx(0.0)              # ENU pi/2 = north
    assert px.vel_ned_m_s == pytest.approx((0.0, 0.4, -0.3))  # east, climbing
    assert px.acc_ned_m_s2 == pytest.approx((-1.0, 0.0, -2.0))  # push south and up


@pytest.mark.parametrize("yaw_enu_rad, yaw_ned_deg", [
    (0.0, 90.0), (math.pi / 2, 0.0), (math.pi, -90.0), (3 * math.pi / 2, 180.0),
    (math.radians(60.0), 30.0), (2 * math.pi - 1e-9, 90.0),
])
def test_setpoint_yaw_enu_to_ned_in_plus_minus_180(yaw_enu_rad, yaw_ned_deg):
    px = setpoint_to_px4(Setpoint((0, 0, 1), yaw_enu_rad), 0.0)
    assert -180.0 < px.yaw_ned_deg <= 180.0
    assert px.yaw_ned_deg == pytest.approx(yaw_ned_deg, abs=1e-6)


def test_setpoint_yaw_rate_feed_forward_is_a_yaw_lead():
    # CCW (ENU +) 0.7 rad/s with PX4's MC_YAW_P 2.8: lead 0.25 rad CCW = NED yaw - 0.25 rad
    sp = Setpoint((0, 0, 1), math.pi / 2, yaw_rate_ff_rad_s=0.7)
    assert setpoint_to_px4(sp, 0.0, mc_yaw_p=2.8).yaw_ned_deg == \
        pytest.approx(-math.degrees(0.25))
    assert setpoint_to_px4(sp, 0.0, mc_yaw_p=0.0).yaw_ned_deg == pytest.approx(0.0)


def test_setpoint_round_trip_enu_ned_enu():
    rng = np.random.default_rng(4)
    for _ in range(200):
        pos = tuple(rng.uniform(-5, 5, 3))
        vel = tuple(rng.uniform(-1, 1, 3))
        yaw = float(rng.uniform(0, 2 * math.pi))
        gz = float(rng.uniform(-2, 2))
        px = setpoint_to_px4(Setpoint(pos, yaw, vel_ff_enu_m_s=vel), gz)
        back = odometry_from_px4(0, px.pos_ned_m, px.vel_ned_m_s,
                                 q_ned_from_yaw_deg(px.yaw_ned_deg), (0, 0, 0), gz)
        assert back.pos_enu_m == pytest.approx(pos, abs=1e-9)
        assert back.vel_enu_m_s == pytest.approx(vel, abs=1e-12)
        assert math.cos(yaw_from_quat(back.q_wb) - yaw) == pytest.approx(1.0, abs=1e-12)
        assert math.cos(math.radians(px.yaw_ned_deg) - yaw_enu_to_ned(yaw)) == \
            pytest.approx(1.0, abs=1e-12)


def test_mode_from_mavsdk_every_member():
    expected = {
        FlightMode.UNKNOWN: Mode.UNKNOWN, FlightMode.READY: Mode.READY,
        FlightMode.TAKEOFF: Mode.TAKEOFF, FlightMode.HOLD: Mode.HOLD,
        FlightMode.MISSION: Mode.MISSION, FlightMode.RETURN_TO_LAUNCH: Mode.RTL,
        FlightMode.LAND: Mode.LAND, FlightMode.OFFBOARD: Mode.OFFBOARD,
        FlightMode.FOLLOW_ME: Mode.OTHER, FlightMode.MANUAL: Mode.MANUAL,
        FlightMode.ALTCTL: Mode.ALTCTL, FlightMode.POSCTL: Mode.POSCTL,
        FlightMode.ACRO: Mode.ACRO, FlightMode.STABILIZED: Mode.STABILIZED,
        FlightMode.RATTITUDE: Mode.OTHER,
    }
    assert set(expected) == set(FlightMode), "a FlightMode member is not mapped"
    for fm, mode in expected.items():
        assert mode_from_mavsdk(fm) is mode, fm
    # why by member: an IntEnum's str() is its number on 3.11, never its name
    assert str(FlightMode.OFFBOARD) == "7"
    assert mode_from_mavsdk(None) is Mode.UNKNOWN


def test_landed_from_mavsdk_every_member():
    for ls in LandedState:
        assert landed_from_mavsdk(ls) is Landed[ls.name]
    assert landed_from_mavsdk(None) is Landed.UNKNOWN


# ============================================================== StallGuard (fake clock)

class FakeClock:
    """A clock the test advances; counts reads so a test knows the guard has looked."""

    def __init__(self) -> None:
        self.t = 100.0
        self.reads = 0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            self.reads += 1
            return self.t

    def advance(self, dt: float) -> None:
        with self._lock:
            self.t += dt


def wait_for(cond, timeout_s: float = 5.0, what: str = "condition") -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def guard_looked(clock: FakeClock, n: int = 5) -> None:
    """Wait until the guard thread has read the clock n more times (it polled)."""
    r0 = clock.reads
    wait_for(lambda: clock.reads >= r0 + n, what="the guard to poll")


@pytest.fixture
def guard():
    clock = FakeClock()
    calls: list[float] = []
    g = StallGuard(0.3, calls.append, clock=clock, poll_s=0.002)
    g.start()
    yield g, clock, calls
    g.stop()


def test_stall_guard_fires_once_after_stall(guard):
    g, clock, calls = guard
    g.arm(True)
    clock.advance(0.25)
    guard_looked(clock)
    assert calls == []                       # 0.25 s < 0.3 s
    clock.advance(0.1)
    wait_for(lambda: calls, what="on_stall")
    assert calls[0] == pytest.approx(0.35)   # the age it saw
    assert g.fired and g.fired_at == pytest.approx(100.35)
    clock.advance(5.0)
    guard_looked(clock)
    assert len(calls) == 1                   # once, not per poll


def test_stall_guard_quiet_while_ticking(guard):
    g, clock, calls = guard
    g.arm(True)
    for _ in range(40):                      # 2 s of a 50 Hz loop... in fake time
        clock.advance(0.05)
        g.tick()
        guard_looked(clock, 1)
    assert calls == [] and not g.fired


def test_stall_guard_quiet_when_disarmed(guard):
    g, clock, calls = guard
    clock.advance(10.0)
    guard_looked(clock)
    g.arm(True)                              # arming restarts the clock of the watch
    clock.advance(0.2)
    guard_looked(clock)
    g.arm(False)
    clock.advance(10.0)
    guard_looked(clock)
    assert calls == [] and not g.fired


def test_stall_guard_reaction_error_is_logged_not_raised(caplog):
    clock = FakeClock()

    def boom(age):
        raise RuntimeError("no link")

    g = StallGuard(0.1, boom, clock=clock, poll_s=0.002)
    g.start()
    try:
        g.arm(True)
        clock.advance(1.0)
        wait_for(lambda: g.fired, what="the guard to fire")
        wait_for(lambda: "no link" in caplog.text, what="the log line")
        assert g._thread.is_alive()
    finally:
        g.stop()


def test_stall_guard_reset_rearms(guard):
    g, clock, calls = guard
    g.arm(True)
    clock.advance(1.0)
    wait_for(lambda: calls, what="on_stall")
    g.reset()
    assert not g.fired
    guard_looked(clock)
    assert len(calls) == 1                   # reset restarts the watch: no stale age
    clock.advance(1.0)
    wait_for(lambda: len(calls) == 2, what="a second on_stall")


# ============================================================== the link against a peer

async def until(cond, timeout_s: float = 5.0, what: str = "condition") -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture
async def rig():
    """(peer, link) on a fresh port; the peer is running, the link not yet connected."""
    port = free_udp_port()
    peer = MavPeer(port).start()
    link = MavlinkLink(f"udpin://127.0.0.1:{port}")
    try:
        yield peer, link
    finally:
        await link.close()
        peer.stop()


async def connected(rig, telemetry: bool = True):
    peer, link = rig
    await link.connect(10.0)
    if telemetry:
        await link.start_telemetry()
        await until(lambda: link.tel.n_pos > 3 and link.tel.n_att > 3
                    and link.tel.mode is not Mode.UNKNOWN, what="telemetry")
    return peer, link


async def test_connect_finds_the_peer_and_what_mavsdk_asks(rig):
    peer, link = rig
    await link.connect(10.0)
    assert link.connected
    # what MAVSDK asks a PX4 autopilot by itself on discovery
    await until(lambda: len(peer.commands()) >= 3, what="MAVSDK's discovery requests")
    req = {int(c.param1) for c in peer.commands(MAV_CMD.MAV_CMD_REQUEST_MESSAGE)}
    assert mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION in req
    ival = {int(c.param1): c.param2 for c in peer.commands(MAV_CMD.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert ival.get(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE) == pytest.approx(1e6)
    # every command is addressed to the autopilot, from a companion of the same system
    assert {(c.target_system, c.target_component) for c in peer.commands()} == {(1, 1)}


async def test_connect_without_peer_raises_one_line_within_timeout():
    link = MavlinkLink(f"udpin://127.0.0.1:{free_udp_port()}")
    t0 = time.monotonic()
    try:
        with pytest.raises(LinkError) as ei:
            await link.connect(1.0)
    finally:
        await link.close()
    assert time.monotonic() - t0 < 10.0      # bounded by the timeout, not hanging
    assert "no autopilot" in one_line(ei.value)
    assert link._mavsdk is None              # its threads and port were released


@pytest.mark.parametrize("url", ["udpin://:14540", "bogus://x", "udpin://127.0.0.1:99999"])
async def test_connect_bad_url_raises_one_line(url):
    link = MavlinkLink(url)
    try:
        with pytest.raises(LinkError) as ei:
            await link.connect(1.0)
    finally:
        await link.close()
    msg = one_line(ei.value)
    assert url in msg and "CONNECTION_URL_INVALID" in msg
    assert link._mavsdk is None              # the failed instance was released


async def test_telemetry_mapping_ground_z_attitude_modes_landed(rig):
    peer, link = rig
    peer.update(pos_ned_m=(2.0, 3.0, GROUND_Z_NED_M), q_ned_frd=q_ned_from_yaw_deg(90.0))
    await connected(rig)
    # the rate request: 50 Hz -> 20000 us, for both streams the daemon reads
    ival = {int(c.param1): c.param2 for c in peer.commands(MAV_CMD.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert ival[mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(20000)
    assert ival[mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == pytest.approx(20000)
    assert link.tel.mode is Mode.POSCTL and not link.tel.armed
    await until(lambda: link.tel.landed is Landed.ON_GROUND, what="landed state")

    peer.update(armed=True)                  # armed on the ground at z = 1.35
    await until(lambda: link.tel.armed, what="armed")
    assert link.ground_z_ned_m == pytest.approx(GROUND_Z_NED_M)

    peer.update(pos_ned_m=(2.0, 3.0, 0.65), vel_ned_m_s=(1.0, 0.0, -0.5),
                rates_frd_rad_s=(0.0, 0.0, 0.4), landed_state=mavlink2.MAV_LANDED_STATE_IN_AIR)
    await until(lambda: link.tel.landed is Landed.IN_AIR
                and link.tel.rates_frd_rad_s[2] > 0.3
                and link.tel.pos_ned_m[2] < 1.0, what="the airborne state")
    odo = link.odometry(7.0)
    assert odo.t_s == 7.0
    assert odo.pos_enu_m == pytest.approx((3.0, 2.0, 0.7), abs=1e-6)   # 0.7 m up
    assert odo.vel_enu_m_s == pytest.approx((0.0, 1.0, 0.5), abs=1e-6)
    assert odo.yaw_rate_rad_s == pytest.approx(-0.4, abs=1e-6)
    assert abs(np.dot(odo.q_wb, (1, 0, 0, 0))) == pytest.approx(1.0, abs=1e-6)  # east
    # fresh (a snapshot would read a stall of this VM as stale telemetry)
    await until(lambda: link.odometry_age_s() < 0.5, timeout_s=2.0, what="fresh odometry")

    for main, sub, mode in ((PX4_MAIN_OFFBOARD, 0, Mode.OFFBOARD),
                            (PX4_MAIN_AUTO, PX4_AUTO_LOITER, Mode.HOLD),
                            (PX4_MAIN_POSCTL, 0, Mode.POSCTL)):
        peer.pilot_switch(main, sub)
        await until(lambda mode=mode: link.tel.mode is mode, what=f"mode {mode}")


async def test_offboard_stream_start_and_mavsdk_resend(rig):
    peer, link = rig
    peer.update(pos_ned_m=(0.0, 0.0, GROUND_Z_NED_M))
    await connected(rig)
    await until(lambda: link.tel.landed is Landed.ON_GROUND, what="on the ground")
    peer.update(armed=True)
    await until(lambda: link.ground_z_ned_m is not None, what="ground z")
    assert link.ground_z_ned_m == pytest.approx(GROUND_Z_NED_M)

    t_set = time.monotonic()
    await link.set_setpoint(Setpoint((1.0, 2.0, 0.5), math.pi / 2,
                                     acc_ff_enu_m_s2=(0.2, 0.0, 1.0),
                                     vel_ff_enu_m_s=(0.0, 0.3, 0.0),
                                     yaw_rate_ff_rad_s=0.0))
    # no further set_setpoint: all that follows is MAVSDK's own re-send
    await until(lambda: time.monotonic() - t_set > 1.2, what="a 1.2 s stream")
    # PX4's rule (> 2 Hz for > 1 s) on the peer's arrival stamps: met, unless this VM
    # held the first setpoints back
    await until(peer.offboard_ready, what="PX4's rule: setpoints > 2 Hz for > 1 s")
    await link.start_offboard()
    await until(lambda: link.tel.mode is Mode.OFFBOARD, what="OFFBOARD")
    mode_cmd = peer.commands(MAV_CMD.MAV_CMD_DO_SET_MODE)[-1]
    assert (mode_cmd.param1, mode_cmd.param2, mode_cmd.param3) == \
        (base_mode(armed=True), PX4_MAIN_OFFBOARD, 0)

    # past MAVSDK's 3 s grace after start, the re-send still runs (it only stops when a
    # heartbeat says "not offboard"): a hung snamd would leave PX4 flying this setpoint
    t_start = time.monotonic()
    await until(lambda: time.monotonic() - t_start > 4.0, timeout_s=10, what="4 s")
    window_s = time.monotonic() - (t_start + 1.5)
    rate_hz = len(peer.setpoints(t_start + 1.5)) / window_s
    # MAVSDK's 20 Hz, long after start (the lower bound leaves room for a VM stall)
    assert 10.0 < rate_hz < 26.0
    sps = peer.setpoints(t_set)
    for r in sps:
        m = r.msg
        assert m.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED
        assert m.type_mask == TYPE_MASK_YAW_RATE_IGNORE   # pos + vel + acc + yaw used
        assert (m.target_system, m.target_component) == (1, 1)
        assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, GROUND_Z_NED_M - 0.5), abs=1e-6)
        assert (m.vx, m.vy, m.vz) == pytest.approx((0.3, 0.0, 0.0), abs=1e-6)
        assert (m.afx, m.afy, m.afz) == pytest.approx((0.0, 0.2, -1.0), abs=1e-6)
        assert m.yaw == pytest.approx(0.0, abs=1e-6)     # ENU pi/2 = north
        assert m.yaw_rate == 0.0
    assert not (m.type_mask & mavlink2.POSITION_TARGET_TYPEMASK_FORCE_SET)  # acc, not force
    dt = np.diff([r.t_s for r in sps])
    assert dt.max() < 1.0               # never a gap PX4 would call a loss (COM_OF_LOSS_T)


async def test_offboard_start_denied_by_px4_rule_then_accepted(rig):
    peer, link = rig
    await connected(rig, telemetry=False)
    await link.set_setpoint(Setpoint((0, 0, 1), 0.0))
    with pytest.raises(LinkError) as ei:       # the stream is younger than 1 s
        await link.start_offboard()
    assert "COMMAND_DENIED" in one_line(ei.value)
    await until(peer.offboard_ready, what="PX4's rule: setpoints > 2 Hz for > 1 s")
    await link.start_offboard()
    assert peer.state.custom_mode >> 16 == PX4_MAIN_OFFBOARD


async def test_offboard_start_without_setpoint_and_denied(rig):
    peer, link = rig
    await connected(rig, telemetry=False)
    with pytest.raises(LinkError) as ei:
        await link.start_offboard()
    assert "NO_SETPOINT_SET" in one_line(ei.value)
    peer.results[MAV_CMD.MAV_CMD_DO_SET_MODE] = DENIED
    await link.set_setpoint(Setpoint((0, 0, 1), 0.0))
    await until(peer.offboard_ready, what="PX4's rule: setpoints > 2 Hz for > 1 s")
    with pytest.raises(LinkError) as ei:
        await link.start_offboard()
    assert "refused" in one_line(ei.value)


async def test_pilot_takes_over_mode_listener_and_resend_stops(rig):
    peer, link = rig
    await connected(rig)
    changes: list[tuple[Mode, Mode]] = []
    link.on_mode_change(lambda old, new: changes.append((old, new)))
    await link.set_setpoint(Setpoint((0, 0, 1), 0.0))
    await until(peer.offboard_ready, what="PX4's rule: setpoints > 2 Hz for > 1 s")
    await link.start_offboard()
    t_start = time.monotonic()
    # listeners run on the event loop (handed over from MAVSDK's callback thread)
    await until(lambda: changes and changes[-1] == (Mode.POSCTL, Mode.OFFBOARD),
                what="the listener to see OFFBOARD")
    await until(lambda: time.monotonic() - t_start > 3.2, what="MAVSDK's 3 s grace")

    peer.pilot_switch(PX4_MAIN_POSCTL)
    t_switch = time.monotonic()
    await until(lambda: changes[-1] == (Mode.OFFBOARD, Mode.POSCTL), timeout_s=3.0,
                what="the listener to see POSCTL")
    assert link.tel.mode is Mode.POSCTL
    # MAVSDK drops its re-send on the first non-offboard heartbeat: the pilot flies alone
    await until(lambda: not peer.setpoints(time.monotonic() - 0.5), timeout_s=3.0,
                what="the re-send to stop")
    assert time.monotonic() - t_switch < 5.0
    assert not await link.offboard.is_active()


async def test_silent_peer_makes_odometry_stale_then_recovers(rig):
    peer, link = rig
    await connected(rig)
    await until(lambda: link.odometry_age_s() < 0.2, timeout_s=2.0, what="fresh odometry")
    peer.silence(True)
    await until(lambda: link.odometry_age_s() > 0.2, what="stale odometry")
    n = link.tel.n_pos
    await asyncio.sleep(0.3)
    assert link.tel.n_pos == n and link.odometry_age_s() > 0.4    # it grows
    peer.update(pos_ned_m=(1.0, 0.0, 0.0))
    peer.silence(False)
    await until(lambda: link.odometry_age_s() < 0.1 and link.tel.n_pos > n + 5,
                what="samples again")
    assert link.odometry(0).pos_enu_m[1] == pytest.approx(1.0)


async def test_garbage_and_malformed_frames_do_not_stop_telemetry(rig):
    peer, link = rig
    seen_north_m: list[float] = []
    on_posvel = link._on_posvel

    def _on_posvel(pv):                      # every sample MAVSDK hands over, not a few
        seen_north_m.append(pv.position.north_m)
        on_posvel(pv)

    link._on_posvel = _on_posvel
    await connected(rig)
    n0 = len(seen_north_m)
    for i in range(100):                     # ~2 s of hostile traffic between good frames
        kind = i % 4
        if kind == 0:
            peer.send_garbage(int(peer.rng.randrange(1, 300)))
        elif kind == 1:
            peer.send_truncated()
        elif kind == 2:
            peer.send_bad_crc()
        else:
            peer.send_unknown_id()
        if i % 10 == 0:
            peer.update(pos_ned_m=(0.1 * i, 0.0, 0.0))
        await asyncio.sleep(0.02)
    await until(lambda: link.tel.pos_ned_m[0] == pytest.approx(9.0), what="the last value")
    assert len(seen_north_m) > n0 + 40       # the stream kept flowing throughout
    assert max(seen_north_m) < 100.0         # the bad-CRC frames (999 m) were all dropped
    assert peer.sent["LOCAL_POSITION_NED"] > 0
    # every sample counted (polled: the two counters move one after the other on MAVSDK's
    # thread while the stream goes on)
    await until(lambda: link.tel.n_pos == len(seen_north_m), timeout_s=2.0,
                what="n_pos to count every sample handed over")
    assert link.connected
    await until(lambda: link.odometry_age_s() < 0.2, timeout_s=2.0, what="fresh odometry")


async def test_nan_position_passes_through_as_nan(rig):
    peer, link = rig
    await connected(rig)
    assert link.odometry(0).is_finite()
    peer.update(pos_ned_m=(math.nan, math.nan, math.nan))
    await until(lambda: math.isnan(link.tel.pos_ned_m[0]), what="NaN position")
    odo = link.odometry(1.0)
    assert odo is not None and not odo.is_finite()     # the daemon judges it
    peer.update(pos_ned_m=(0.0, 0.0, 0.0), q_ned_frd=(math.nan,) * 4)
    await until(lambda: math.isnan(link.tel.q_ned_frd[0]), what="NaN attitude")
    assert not link.odometry(2.0).is_finite()
    peer.update(q_ned_frd=(1.0, 0.0, 0.0, 0.0))
    await until(lambda: link.odometry(3.0).is_finite(), what="finite again")


async def test_commands_mavsdk_sends_for_px4(rig):
    peer, link = rig
    await connected(rig)
    await link.arm()
    arm = peer.commands(MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM)[-1]
    assert arm.param1 == 1.0
    await link.takeoff(2.0)
    pset = peer.messages("PARAM_SET")[-1].msg
    assert pset.param_id == "MIS_TAKEOFF_ALT" and pset.param_value == pytest.approx(2.0)
    assert peer.commands(MAV_CMD.MAV_CMD_NAV_TAKEOFF)
    assert await link.hold() is True
    hold = peer.commands(MAV_CMD.MAV_CMD_DO_SET_MODE)[-1]
    assert (hold.param1, hold.param2, hold.param3) == \
        (base_mode(armed=True), PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    await until(lambda: link.tel.mode is Mode.HOLD, what="HOLD")
    assert await link.land() is True
    assert peer.commands(MAV_CMD.MAV_CMD_NAV_LAND)
    await until(lambda: link.tel.mode is Mode.LAND, what="LAND")
    # MAVSDK uses no other command for these (no NAV_LOITER_UNLIM for hold)
    assert not peer.commands(MAV_CMD.MAV_CMD_NAV_LOITER_UNLIM)


async def test_denied_commands(rig, caplog):
    peer, link = rig
    await connected(rig, telemetry=False)
    for cmd in (MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD.MAV_CMD_DO_SET_MODE,
                MAV_CMD.MAV_CMD_NAV_LAND, MAV_CMD.MAV_CMD_NAV_TAKEOFF):
        peer.results[cmd] = DENIED
    with pytest.raises(LinkError) as ei:
        await link.arm(ready_timeout_s=0.2, attempts=1)   # no telemetry: never "ready"
    assert "arming refused" in one_line(ei.value) and "DENIED" in str(ei.value)
    with pytest.raises(LinkError) as ei:
        await link.takeoff(2.0)
    one_line(ei.value)
    with caplog.at_level(logging.ERROR, logger="snamd.mavlink"):
        assert await link.hold() is False
        assert await link.land() is False
    lines = [r.getMessage() for r in caplog.records if r.name == "snamd.mavlink"]
    assert any(s.startswith("hold command failed") for s in lines)
    assert any(s.startswith("land command failed") for s in lines)
    assert all("\n" not in s for s in lines)


async def test_stall_guard_holds_while_the_loop_is_blocked(rig):
    """The real scenario: the asyncio loop hangs; the guard's thread still sends Hold."""
    peer, link = rig
    await connected(rig)
    await link.set_setpoint(Setpoint((0, 0, 1), 0.0))
    await until(peer.offboard_ready, what="PX4's rule: setpoints > 2 Hz for > 1 s")
    await link.start_offboard()
    await until(lambda: link.tel.mode is Mode.OFFBOARD, what="OFFBOARD")
    results: list[bool] = []
    g = StallGuard(0.2, lambda age: results.append(link.hold_blocking()), poll_s=0.01)
    g.start()
    try:
        g.arm(True)
        g.tick()
        t_end = time.monotonic() + 8.0
        while time.monotonic() < t_end and not results:
            time.sleep(0.05)                 # the loop is blocked: no tick, no await
    finally:
        g.stop()
    assert results == [True]
    hold = peer.commands(MAV_CMD.MAV_CMD_DO_SET_MODE)[-1]
    assert (hold.param1, hold.param2, hold.param3) == \
        (base_mode(armed=False), PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    await until(lambda: link.tel.mode is Mode.HOLD, what="HOLD")


# ------------------------------------------------ what real PX4 showed (issue 11)

AHRS = mavlink2.MAV_SYS_STATUS_AHRS      # PX4's local position estimate component
PREARM = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
GPS = mavlink2.MAV_SYS_STATUS_SENSOR_GPS
FLOW = mavlink2.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW
VISION = mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
ALL_HEALTHY = SENSORS | PREARM
NOT_ARMABLE = SENSORS                   # every sensor fine, PX4's arming checks not passed


def test_sys_status_bits_are_the_ones_px4_sends():
    assert (SENSOR_AHRS, SENSOR_PREARM_CHECK) == (AHRS, PREARM)
    assert SENSOR_POSITION_SOURCES == GPS | FLOW | VISION


@pytest.mark.parametrize("present, enabled, health, ok", [
    (AHRS | GPS, AHRS | GPS, AHRS | GPS, True),
    (AHRS | GPS, AHRS | GPS, GPS, False),         # PX4: estimate unhealthy, GPS fine
    (AHRS, 0, AHRS, False),                       # present but not enabled
    (GPS | VISION, GPS | VISION, VISION, True),   # no estimate bit: a healthy source
    (GPS | VISION, GPS | VISION, 0, False),
    (0, 0, 0xFFFFFFFF, False),                    # nothing present
])
def test_estimate_ok_from_sys_status(present, enabled, health, ok):
    assert estimate_ok_from_sys_status(present, enabled, health) is ok


def test_armable_is_the_prearm_check_health_bit():
    assert armable_from_sys_status(PREARM) and not armable_from_sys_status(0xFFFF | AHRS)


async def test_local_position_needs_a_valid_estimate_not_a_stream(rig):
    """PX4 1.15 streams LOCAL_POSITION_NED while its estimate is still invalid."""
    peer, link = rig
    peer.update(sensors_health=ALL_HEALTHY & ~AHRS)
    await connected(rig)
    await until(lambda: link.tel.n_pos >= 20 and link.tel.n_health >= 2,
                what="a steady stream and two health reports")
    assert not link.tel.estimate_ok
    assert not link.local_position_valid()
    assert "a valid local position estimate" in link.not_ready_for()
    peer.update(sensors_health=ALL_HEALTHY)          # EKF2 aligned
    await until(link.local_position_valid, what="a valid estimate")
    assert link.not_ready_for() == []


async def test_arm_waits_for_px4_readiness_and_says_what(rig, caplog):
    """PX4 denies arming until its checks pass; the link asks only when they have."""
    peer, link = rig
    peer.update(sensors_health=NOT_ARMABLE)
    peer.results[MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM] = DENIED
    await connected(rig)
    await until(lambda: link.tel.n_health >= 2, what="health reports")
    with caplog.at_level(logging.INFO, logger="snamd.mavlink"):
        arming = asyncio.ensure_future(link.arm(ready_timeout_s=30.0, attempts=1))
        await until(lambda: any("waiting for PX4's arming checks" in r.getMessage()
                                for r in caplog.records), what="the wait's log line")
        await asyncio.sleep(0.6)                     # > one SYS_STATUS period of the peer
        assert not arming.done()
        assert not peer.commands(MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM)   # nothing asked yet
        peer.results.pop(MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM)
        peer.update(sensors_health=ALL_HEALTHY)      # "Ready for takeoff!"
        await asyncio.wait_for(arming, 10.0)
    assert len(peer.commands(MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM)) == 1
    await until(lambda: link.tel.armed, what="armed")
    assert any("ready to arm" in r.getMessage() for r in caplog.records)


async def test_arm_retries_a_denied_arming_then_succeeds(rig):
    """PX4's checks can pass on SYS_STATUS a moment before the arming itself is allowed."""
    peer, link = rig
    arm_cmd = MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM
    peer.results[arm_cmd] = DENIED
    await connected(rig)

    def allow_after_first_denial() -> None:
        t_end = time.monotonic() + 10.0
        while not peer.commands(arm_cmd) and time.monotonic() < t_end:
            time.sleep(0.01)
        peer.results.pop(arm_cmd)
    allower = threading.Thread(target=allow_after_first_denial, daemon=True)
    allower.start()
    await link.arm(attempts=5, retry_s=0.2)
    allower.join(timeout=10.0)
    assert len(peer.commands(arm_cmd)) == 2
    await until(lambda: link.tel.armed, what="armed")


async def test_arm_denied_every_time_gives_up_after_its_attempts_with_px4s_reason(rig):
    peer, link = rig
    arm_cmd = MAV_CMD.MAV_CMD_COMPONENT_ARM_DISARM
    peer.results[arm_cmd] = DENIED
    await connected(rig)
    peer.status_text("Arming denied: Resolve system health failures first")
    await until(lambda: "Arming denied" in link.tel.status_text, what="PX4's status text")
    with pytest.raises(LinkError) as ei:
        await link.arm(attempts=3, retry_s=0.05)
    msg = one_line(ei.value)
    assert "COMMAND_DENIED" in msg and "after 3 attempts" in msg
    assert "Resolve system health failures" in msg     # STATUSTEXT: 50 characters
    assert len(peer.commands(arm_cmd)) == 3
    assert not link.tel.armed


async def test_connect_cancelled_ends_at_once_and_releases_the_port():
    """SIGTERM while no autopilot answers: the daemon cancels connect (no 30 s wait)."""
    port = free_udp_port()
    link = MavlinkLink(f"udpin://127.0.0.1:{port}")
    task = asyncio.ensure_future(link.connect(30.0))
    await asyncio.sleep(0.3)
    t0 = time.monotonic()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert time.monotonic() - t0 < 10.0          # nowhere near the 30 s timeout
    assert link._mavsdk is None
    await link.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))              # the port is free again


# ============================================================== the ground station's texts


async def test_status_text_on_the_wire_severity_ids_and_one_chunk(rig):
    peer, link = await connected(rig, telemetry=False)
    with pytest.raises(LinkError, match="not connected"):
        MavlinkLink("udpin://127.0.0.1:1").send_status_text(MavSeverity.INFO, "x")
    text49 = "snamd: " + "w" * 42
    for sev, text in ((MavSeverity.WARNING, text49), (MavSeverity.INFO, "snamd: info"),
                      (MavSeverity.CRITICAL, "snamd: critical"), (MavSeverity.INFO, "z" * 50)):
        link.send_status_text(sev, text)
    await until(lambda: len(peer.messages("STATUSTEXT")) >= 5, what="the texts")
    got = [r.msg for r in peer.messages("STATUSTEXT")]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in got} == {(1, 195)}
    assert [(m.severity, m.text, m.id, m.chunk_seq) for m in got[:3]] == [
        (mavlink2.MAV_SEVERITY_WARNING, text49, 0, 0),
        (mavlink2.MAV_SEVERITY_INFO, "snamd: info", 0, 0),
        (mavlink2.MAV_SEVERITY_CRITICAL, "snamd: critical", 0, 0)]
    # 50 characters: MAVSDK adds a chunk for the terminating zero (why ground_texts stops at 49)
    assert [(m.text, m.chunk_seq) for m in got[3:]] == [("z" * 50, 0), ("", 1)]
    assert got[3].id > 0


async def test_sender_keeps_the_rate_sends_priority_first_and_never_blocks(rig):
    peer, link = await connected(rig, telemetry=False)
    sender = StatusTextSender(link)
    task = asyncio.get_running_loop().create_task(sender.run())
    try:
        offer_s = []
        for i in range(6):
            c0 = time.perf_counter()
            sender.offer(GroundText(MavSeverity.INFO, f"state {i}", False))
            offer_s.append(time.perf_counter() - c0)
        await asyncio.sleep(0.2)                # the first two leave, the window is full
        for _ in range(3):                      # folded into one
            sender.offer(GroundText(MavSeverity.INFO, "state 5", False))
        sender.offer(GroundText(MavSeverity.ERROR, "end fault, hold", True))
        assert max(offer_s) < 0.005             # a queue append: the tick never waits
        assert await sender.flush(5.0)          # the priority text is out
        await until(lambda: len(peer.messages("STATUSTEXT")) >= 7, timeout_s=10.0,
                    what="every text")
    finally:
        task.cancel()
    got = peer.messages("STATUSTEXT")
    texts = [r.msg.text for r in got]
    assert texts == ["snamd: state 0", "snamd: state 1", "snamd: end fault, hold",
                     "snamd: state 2", "snamd: state 3", "snamd: state 4",
                     "snamd: state 5 (x4)"]
    assert got[2].msg.severity == mavlink2.MAV_SEVERITY_ERROR
    arrivals = [r.t_s for r in got]
    # 2 per second: the 3rd leaves 1 s after the 1st, the 5th 2 s after (loopback jitter)
    for i in range(2, len(arrivals)):
        assert arrivals[i] - arrivals[i - 2] > 0.9, arrivals
    assert sender.texts.sent == 7 and sender.texts.folded == 3 and sender.failed == 0


async def test_sender_logs_a_refused_text_once_and_goes_on(caplog):
    class RefusingLink:
        def send_status_text(self, severity, text):
            raise LinkError("status text not sent: CONNECTION_ERROR")

    sender = StatusTextSender(RefusingLink(), GroundTexts(max_per_window=10))
    task = asyncio.get_running_loop().create_task(sender.run())
    try:
        with caplog.at_level(logging.WARNING, logger="snamd.mavlink"):
            for i in range(3):
                sender.offer(GroundText(MavSeverity.WARNING, f"r{i}", True))
            assert await sender.flush(2.0)
    finally:
        task.cancel()
    assert sender.failed == 3
    assert sum("CONNECTION_ERROR" in r.getMessage() for r in caplog.records) == 1


def test_accelerometer_frd_to_the_cores_flu_specific_force():
    """HIGHRES_IMU reads the specific force in FRD: hovering level that is -g on z (down);
    a push from the left (+y FLU) reads -y in FRD (right)."""
    odo = odometry_from_px4(0, (0, 0, 0), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), 0.0,
                            (0.25, -0.5, -9.81))
    assert odo.specific_force_body_m_s2 == pytest.approx((0.25, 0.5, 9.81))
    assert odometry_from_px4(0, (0, 0, 0), (0, 0, 0), (1, 0, 0, 0), (0, 0, 0),
                             0.0).specific_force_body_m_s2 is None

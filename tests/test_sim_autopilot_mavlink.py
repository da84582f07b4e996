"""The PX4-like sim autopilot over real MAVLink (UDP loopback), talked to by pymavlink.

The autopilot runs in a thread (or, for the CLI/signal test, a subprocess) at 5x real
time; a pymavlink peer with its own reader thread plays the companion computer. Waits
have generous wall-clock timeouts; assertions are on protocol fields and sim-time
physics, never on wall-clock speed.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.arm_feed import (
    PACKET_SIZE,
    decode_arm_packet,
    encode_arm_packet,
)
from sim_bridge.autopilot_px4like.modes import (
    MAIN_AUTO,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    SUB_AUTO_LAND,
    SUB_AUTO_LOITER,
    decode_px4_custom_mode,
    px4_custom_mode,
    px4_mode_name,
)
from sim_bridge.autopilot_px4like.telemetry import euler_zyx, quat_enu_flu_to_ned_frd_tuple
from sim_bridge.mavlink_autopilot import AutopilotOptions, SimMavlinkAutopilot, parse_host_port
from snamd.frames import (
    enu_to_ned,
    flu_to_frd,
    quat_from_thrust_axis_and_yaw,
    quat_from_yaw,
    quat_ned_frd_to_enu_flu,
    quat_to_rotmat,
)

M = mavlink
ROOT = Path(__file__).resolve().parents[1]
SPEED = 5.0
WAIT_S = 20.0          # generous wall-clock timeout for anything that should take ~1 s
POS_YAW_MASK = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
                | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
                | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)


# --------------------------------------------------------------------------- the peer


class Peer:
    """A companion computer: one UDP socket, a reader thread, an optional 50 Hz stream."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.sim_addr: tuple[str, int] | None = None
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx.robust_parsing = True
        self.msgs: list = []
        self.cond = threading.Condition()
        self.tx_lock = threading.Lock()
        self._run = True
        self._stream: tuple | None = None
        self.n_stream_sent = 0
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.streamer = threading.Thread(target=self._streamer, daemon=True)
        self.streamer.start()

    def _read(self) -> None:
        while self._run:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            got = [m for m in (self.rx.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
            if got:
                with self.cond:
                    self.msgs.extend(got)
                    self.cond.notify_all()

    def _streamer(self) -> None:
        while self._run:
            sp = self._stream
            if sp is not None:
                self.send(self.mav.set_position_target_local_ned_encode(0, 1, 1, *sp))
                self.n_stream_sent += 1
            time.sleep(0.02)

    def close(self) -> None:
        self._run = False
        self.reader.join(2)
        self.streamer.join(2)
        self.sock.close()

    def send(self, msg) -> None:
        assert self.sim_addr is not None
        with self.tx_lock:
            self.sock.sendto(msg.pack(self.mav), self.sim_addr)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.sim_addr)

    def mark(self) -> int:
        with self.cond:
            return len(self.msgs)

    def wait_for(self, pred: Callable, timeout: float = WAIT_S, since: int | None = None):
        """First message from ``since`` on satisfying ``pred``; fails the test on timeout."""
        i = 0 if since is None else since
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                while i < len(self.msgs):
                    m = self.msgs[i]
                    i += 1
                    if pred(m):
                        return m
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no matching message within {timeout} s")
                self.cond.wait(left)

    def wait_type(self, mtype: str, pred: Callable = lambda m: True, **kw):
        return self.wait_for(lambda m: m.get_type() == mtype and pred(m), **kw)

    def messages(self, mtype: str, since: int = 0) -> list:
        with self.cond:
            return [m for m in self.msgs[since:] if m.get_type() == mtype]

    def command(self, cmd: int, *params: float, target=(1, 1)) -> object:
        p = list(params) + [0.0] * (7 - len(params))
        mark = self.mark()
        self.send(self.mav.command_long_encode(*target, cmd, 0, *p))
        return self.wait_type("COMMAND_ACK", lambda m: m.command == cmd, since=mark)

    def heartbeat(self):
        """A fresh HEARTBEAT (requested, so no wait for the 1 Hz one)."""
        mark = self.mark()
        ack = self.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HEARTBEAT)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        return self.wait_type("HEARTBEAT", since=mark)

    def mode(self) -> tuple[int, int]:
        return decode_px4_custom_mode(self.heartbeat().custom_mode)

    def start_stream(self, x_ned: float, y_ned: float, z_ned: float, yaw_ned: float,
                     mask: int = POS_YAW_MASK) -> None:
        self._stream = (M.MAV_FRAME_LOCAL_NED, mask, x_ned, y_ned, z_ned, 0.0, 0.0, 0.0,
                        0.0, 0.0, 0.0, yaw_ned, 0.0)

    def stop_stream(self) -> None:
        self._stream = None


def wait_until(cond: Callable[[], bool], timeout: float = WAIT_S, what: str = "") -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what or cond}")
        time.sleep(0.01)


@pytest.fixture
def make_sim():
    started: list = []

    def _make(**kw) -> tuple[SimMavlinkAutopilot, Peer]:
        peer = Peer()
        kw.setdefault("world", "empty")
        kw.setdefault("speed", SPEED)
        kw.setdefault("arm_feed", None)
        opts = AutopilotOptions(target=("127.0.0.1", peer.port), bind=("127.0.0.1", 0), **kw)
        ap = SimMavlinkAutopilot(opts)
        th = threading.Thread(target=ap.run, daemon=True)
        th.start()
        peer.sim_addr = ("127.0.0.1", ap.mavlink_port)
        started.append((ap, th, peer))
        return ap, peer

    yield _make
    for ap, th, peer in started:
        ap.request_stop()
        th.join(10)
        peer.close()
        assert not th.is_alive()


def take_off(ap: SimMavlinkAutopilot, peer: Peer) -> None:
    assert peer.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    ack = peer.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    peer.wait_type("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_IN_AIR)


def set_param(peer: Peer, name: str, value: float) -> None:
    """PARAM_SET as a ground station does it; returns once the autopilot echoes the value."""
    mark = peer.mark()
    peer.send(peer.mav.param_set_encode(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32))
    pv = peer.wait_type("PARAM_VALUE", lambda m: m.param_id == name, since=mark)
    assert pv.param_value == pytest.approx(value)


def enter_offboard(ap: SimMavlinkAutopilot, peer: Peer, loss_s: float = 5.0) -> None:
    """Into OFFBOARD on the peer's stream, for tests that are not about PX4's offboard rules.

    At 5x, 0.1 s wall without a setpoint (this process held up) is the entry rule's 0.5 s
    gap and 0.2 s is COM_OF_LOSS_T's 1 s: the loss time is raised to ``loss_s`` and the
    mode command is sent again if a stall broke the stream between the check and it."""
    set_param(peer, "COM_OF_LOSS_T", loss_s)
    end = time.monotonic() + WAIT_S
    while True:
        wait_until(ap.offboard_stream_ok, what="a setpoint stream of >= 1 s sim")
        ack = peer.command(M.MAV_CMD_DO_SET_MODE, 1, MAIN_OFFBOARD, 0)
        if ack.result == M.MAV_RESULT_ACCEPTED:
            return
        assert time.monotonic() < end, f"OFFBOARD never accepted (last: {ack})"


def local_z(peer: Peer, since: int | None = None) -> float:
    return peer.wait_type("LOCAL_POSITION_NED", since=peer.mark() if since is None else since).z


# --------------------------------------------------------------------------- pure helpers


def test_px4_custom_mode_encoding_matches_px4_layout():
    # main mode in byte 2, sub mode in byte 3 (px4_custom_mode.h)
    assert px4_custom_mode(MAIN_AUTO, SUB_AUTO_LOITER) == 0x03040000
    assert px4_custom_mode(MAIN_OFFBOARD) == 0x00060000
    for main in range(1, 8):
        for sub in range(0, 7):
            assert decode_px4_custom_mode(px4_custom_mode(main, sub)) == (main, sub)
    assert px4_mode_name(MAIN_AUTO, SUB_AUTO_LAND) == "AUTO.LAND"
    assert px4_mode_name(MAIN_POSCTL) == "POSCTL"


def test_quaternion_enu_flu_to_ned_frd_both_ways():
    # facing east in the core (yaw 0) is heading +90 deg in NED
    _, _, yaw_ned = euler_zyx(quat_enu_flu_to_ned_frd_tuple(quat_from_yaw(0.0)))
    assert yaw_ned == pytest.approx(math.pi / 2, abs=1e-12)
    # facing north (core yaw 90 deg) is NED heading 0
    _, _, yaw_ned = euler_zyx(quat_enu_flu_to_ned_frd_tuple(quat_from_yaw(math.pi / 2)))
    assert yaw_ned == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(50):
        axis = rng.normal(size=3) * (0.3, 0.3, 0.0) + (0.0, 0.0, 1.0)
        q_enu = quat_from_thrust_axis_and_yaw(axis, rng.uniform(0, 2 * math.pi))
        q_ned = np.array(quat_enu_flu_to_ned_frd_tuple(q_enu))
        assert q_ned[0] >= 0.0
        # the same physical rotation: a body FRD vector lands on the same world direction
        v_frd = rng.normal(size=3)
        w_ned = quat_to_rotmat(q_ned) @ v_frd
        w_enu = quat_to_rotmat(q_enu) @ flu_to_frd(v_frd)
        np.testing.assert_allclose(w_ned, enu_to_ned(w_enu), atol=1e-12)
        # and back (up to the quaternion's sign)
        back = quat_ned_frd_to_enu_flu(q_ned)
        assert abs(float(np.dot(back, q_enu))) == pytest.approx(1.0, abs=1e-12)


def test_tilt_towards_east_is_roll_right_when_facing_north():
    # thrust leaning east (core +x) while facing north: in FRD/NED a positive roll
    q = quat_from_thrust_axis_and_yaw((0.2, 0.0, 1.0), math.pi / 2)
    roll, pitch, yaw = euler_zyx(quat_enu_flu_to_ned_frd_tuple(q))
    assert roll == pytest.approx(math.atan(0.2), abs=1e-9)
    assert pitch == pytest.approx(0.0, abs=1e-9)
    assert yaw == pytest.approx(0.0, abs=1e-9)


def test_parse_host_port():
    assert parse_host_port("udp:127.0.0.1:14540") == ("127.0.0.1", 14540)
    assert parse_host_port("udpout://10.0.0.2:5") == ("10.0.0.2", 5)
    assert parse_host_port(":14580") == ("0.0.0.0", 14580)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_host_port("localhost")
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_host_port("h:99999")


def test_arm_packet_round_trip_and_wrap():
    pkt = encode_arm_packet(2**32 + 5, 12.5, (0.1, None, -0.2, 0.3))
    assert len(pkt) == PACKET_SIZE == 36
    d = decode_arm_packet(pkt)
    assert d.seq == 5 and d.t_s == 12.5
    assert d.angle_rad[1] is None
    np.testing.assert_allclose([d.angle_rad[i] for i in (0, 2, 3)], (0.1, -0.2, 0.3),
                               atol=1e-7)
    assert pkt[:4] == b"SNAR" and struct.unpack_from("<HH", pkt, 4) == (1, 4)


@pytest.mark.parametrize("mutate, why", [
    (lambda p: p[:-1], "expected 36 bytes"),
    (lambda p: p + b"\0", "expected 36 bytes"),
    (lambda p: b"XXXX" + p[4:], "bad magic"),
    (lambda p: p[:4] + struct.pack("<H", 2) + p[6:], "version"),
    (lambda p: p[:6] + struct.pack("<H", 3) + p[8:], "n_arms"),
    (lambda p: p[:12] + struct.pack("<d", math.nan) + p[20:], "t_s"),
    (lambda p: p[:20] + struct.pack("<f", math.inf) + p[24:], "infinite"),
])
def test_malformed_arm_packets_are_rejected(mutate, why):
    good = encode_arm_packet(1, 1.0, (0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=why):
        decode_arm_packet(mutate(good))
    with pytest.raises(ValueError, match="4 arm angles"):
        encode_arm_packet(1, 1.0, (0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- over UDP


def test_heartbeat_sys_status_and_ground_z(make_sim):
    ap, peer = make_sim()
    hb = peer.wait_type("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_px4_custom_mode(hb.custom_mode) == (MAIN_AUTO, SUB_AUTO_LOITER)
    assert hb.system_status == M.MAV_STATE_STANDBY
    ss = peer.wait_type("SYS_STATUS")
    for bit in (M.MAV_SYS_STATUS_SENSOR_3D_GYRO, M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                M.MAV_SYS_STATUS_SENSOR_3D_MAG, M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
                M.MAV_SYS_STATUS_SENSOR_VISION_POSITION, M.MAV_SYS_STATUS_PREARM_CHECK):
        assert ss.onboard_control_sensors_present & bit
        assert ss.onboard_control_sensors_enabled & bit
        assert ss.onboard_control_sensors_health & bit
    assert not ss.onboard_control_sensors_present & M.MAV_SYS_STATUS_SENSOR_GPS
    lp = peer.wait_type("LOCAL_POSITION_NED")
    assert lp.z == pytest.approx(1.35, abs=1e-6)
    assert abs(lp.x) < 0.01 and abs(lp.y) < 0.01
    es = peer.wait_type("EXTENDED_SYS_STATE")
    assert es.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    od = peer.wait_type("ODOMETRY")
    assert od.frame_id == M.MAV_FRAME_LOCAL_NED and od.child_frame_id == M.MAV_FRAME_BODY_FRD
    assert od.z == pytest.approx(1.35, abs=1e-6)
    # empty world starts at yaw 0 (facing east): PX4 heading +90 deg
    att = peer.wait_type("ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2, abs=0.03)
    aq = peer.wait_type("ATTITUDE_QUATERNION")
    assert euler_zyx((aq.q1, aq.q2, aq.q3, aq.q4))[2] == pytest.approx(math.pi / 2, abs=0.03)


def test_arm_takeoff_hover_height_then_land_disarms(make_sim):
    ap, peer = make_sim()
    take_off(ap, peer)
    assert peer.mode() == (MAIN_AUTO, SUB_AUTO_LOITER)
    hb = peer.heartbeat()
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_ACTIVE
    assert local_z(peer) == pytest.approx(0.65, abs=1e-3)       # 1.35 - 0.7
    hp = peer.messages("HOME_POSITION")
    assert hp and hp[-1].z == pytest.approx(1.35, abs=1e-6)      # sent after arming
    ack = peer.command(M.MAV_CMD_NAV_LAND)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert peer.mode() == (MAIN_AUTO, SUB_AUTO_LAND)
    peer.wait_type("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
    wait_until(lambda: not ap.armed, what="disarm at touchdown")
    assert not peer.heartbeat().base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert local_z(peer) == pytest.approx(1.35, abs=1e-6)


def test_takeoff_altitude_from_param_and_param7(make_sim):
    ap, peer = make_sim()
    mark = peer.mark()
    peer.send(peer.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    pv = peer.wait_type("PARAM_VALUE", since=mark)
    assert pv.param_id == "MIS_TAKEOFF_ALT" and pv.param_value == pytest.approx(0.7)
    mark = peer.mark()
    peer.send(peer.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 1.0, M.MAV_PARAM_TYPE_REAL32))
    assert peer.wait_type("PARAM_VALUE", since=mark).param_value == pytest.approx(1.0)
    take_off(ap, peer)
    assert local_z(peer) == pytest.approx(0.35, abs=1e-3)
    # a take-off with param7 set uses it (altitude above home, home at 0 m AMSL)
    assert peer.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.2).result == 0
    wait_until(lambda: ap.mode_name == "AUTO.LOITER", what="second take-off done")
    assert local_z(peer) == pytest.approx(0.15, abs=1e-3)
    # PARAM_REQUEST_LIST answers every parameter once, bytewise int32 decodes
    mark = peer.mark()
    peer.send(peer.mav.param_request_list_encode(1, 1))
    pv = peer.wait_type("PARAM_VALUE", lambda m: m.param_id == "NAV_DLL_ACT", since=mark)
    assert pv.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0
    assert len({m.param_id for m in peer.messages("PARAM_VALUE", mark)}) == pv.param_count


def test_arming_denied_in_the_air_and_takeoff_denied_disarmed(make_sim):
    ap, peer = make_sim()
    assert peer.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)).result == M.MAV_RESULT_DENIED
    take_off(ap, peer)
    # disarm in the air is refused unless forced
    ack = peer.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == M.MAV_RESULT_DENIED and ap.armed
    ack = peer.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    assert ack.result == M.MAV_RESULT_ACCEPTED and not ap.armed
    assert ap.landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_offboard_needs_a_stream_moves_north_and_on_loss_goes_position_then_lands(make_sim):
    # 1x: PX4's rules themselves are under test, and at 5x a 0.1 s stall of this process
    # is the entry rule's 0.5 s gap and 0.2 s the 1 s loss
    ap, peer = make_sim(speed=1.0)
    take_off(ap, peer)
    set_param(peer, "COM_FAIL_ACT_T", 2.0)     # PX4's 5 s hold before the no-RC landing
    offboard = (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAIN_OFFBOARD, 0)
    assert peer.command(*offboard).result == M.MAV_RESULT_DENIED
    assert peer.mode() == (MAIN_AUTO, SUB_AUTO_LOITER)
    # one setpoint is not a stream
    peer.send(peer.mav.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_YAW_MASK, 1.0, 0, 0.65, 0, 0, 0, 0, 0, 0, 0, 0))
    assert peer.command(*offboard).result == M.MAV_RESULT_DENIED
    # +1 m north, heading north, at 50 Hz for >= 1 s
    peer.start_stream(1.0, 0.0, 0.65, 0.0)
    wait_until(ap.offboard_stream_ok, what="a setpoint stream of >= 1 s sim")
    assert peer.command(*offboard).result == M.MAV_RESULT_ACCEPTED
    assert peer.mode() == (MAIN_OFFBOARD, 0)
    assert ap.offboard_start_sim_s is not None
    lp = peer.wait_type("LOCAL_POSITION_NED", lambda m: m.x > 0.9)
    assert abs(lp.y) < 0.05 and lp.z == pytest.approx(0.65, abs=0.01)
    st = ap.status()
    assert st["y_enu_m"] > 0.85 and abs(st["x_enu_m"]) < 0.05     # north = +y in ENU
    wait_until(lambda: abs(ap.status()["yaw_enu_rad"] - math.pi / 2) < 0.05, what="yaw north")
    # stop streaming: COM_OF_LOSS_T (1 s sim) later -> COM_OBL_RC_ACT 0: Position mode +
    # STATUSTEXT, as PX4 1.15 does (about 1.05 s after the last setpoint)
    mark = peer.mark()
    peer.stop_stream()
    wait_until(lambda: ap.mode_name == "POSCTL", what="offboard loss failsafe")
    (t_last_sp, t_loss), = ap.offboard_losses
    # COM_OF_LOSS_T, checked once per chunk of physics: a chunk is at most 0.05 s wall of
    # sim time when the loop catches up after a stall, 4 ms wall otherwise
    assert 1.0 < t_loss - t_last_sp < 1.0 + 0.05 * ap.opts.speed + ap.dt
    txt = peer.wait_type("STATUSTEXT", lambda m: "offboard" in m.text.lower(), since=mark)
    assert txt.severity == M.MAV_SEVERITY_WARNING
    held = peer.wait_type("LOCAL_POSITION_NED", since=peer.mark())
    assert held.x > 0.85 and held.z == pytest.approx(0.65, abs=0.01)
    assert peer.mode() == (MAIN_POSCTL, 0)
    # no RC input (nobody switched the mode with sticks): COM_FAIL_ACT_T later it lands
    # where it held and disarms on touchdown, as PX4 does with no RC
    wait_until(lambda: ap.mode_name == "AUTO.LAND", what="the no-RC landing")
    t_land = ap.t_s
    assert 2.0 <= t_land - t_loss < 2.0 + 0.05 * ap.opts.speed + ap.dt
    wait_until(lambda: not ap.armed, what="disarm on touchdown")
    assert ap.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    # 0.7 m above the ground at MPC_LAND_SPEED 0.5 m/s
    assert ap.t_s - t_land == pytest.approx(1.4, abs=0.1)
    st = ap.status()
    assert st["y_enu_m"] > 0.85 and abs(st["x_enu_m"]) < 0.05


def set_int_param(peer: Peer, name: str, value: int) -> None:
    """PARAM_SET of an INT32 parameter, PX4's byte-wise way (the int's bytes as a float)."""
    wire = struct.unpack("<f", struct.pack("<i", value))[0]
    mark = peer.mark()
    peer.send(peer.mav.param_set_encode(1, 1, name.encode(), wire, M.MAV_PARAM_TYPE_INT32))
    pv = peer.wait_type("PARAM_VALUE", lambda m: m.param_id == name, since=mark)
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == value


@pytest.mark.parametrize("action, mode", [(5, "AUTO.LOITER"), (4, "AUTO.LAND")])
def test_offboard_loss_action_follows_com_obl_rc_act(make_sim, action, mode):
    ap, peer = make_sim()
    set_int_param(peer, "COM_OBL_RC_ACT", action)
    take_off(ap, peer)
    peer.start_stream(0.0, 0.0, 0.65, 0.0)
    enter_offboard(ap, peer, loss_s=2.0)
    peer.stop_stream()
    wait_until(lambda: ap.mode_name != "OFFBOARD", what="offboard loss failsafe")
    assert ap.mode_name == mode and len(ap.offboard_losses) == 1
    if action == 5:                      # Hold: the vehicle stays in the air, armed
        t1 = ap.t_s
        wait_until(lambda: ap.t_s - t1 > 6.0, what="6 s sim")
        assert ap.mode_name == "AUTO.LOITER" and ap.armed
        assert ap.landed_state == M.MAV_LANDED_STATE_IN_AIR
    else:
        wait_until(lambda: not ap.armed, what="disarm on touchdown")




def test_offboard_velocity_and_height_setpoints(make_sim):
    ap, peer = make_sim()
    take_off(ap, peer)
    # velocity-only x/y (east 0.3 m/s), height 1.0 m (z = 0.35), yaw ignored
    mask = (M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
            | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
            | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    peer._stream = (M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0.35, 0.0, 0.3, 0, 0, 0, 0, 0, 0)
    enter_offboard(ap, peer)
    yaw0 = ap.status()["yaw_enu_rad"]
    t1 = ap.t_s
    wait_until(lambda: ap.t_s - t1 > 3.0, what="3 s sim")
    lp = peer.wait_type("LOCAL_POSITION_NED", since=peer.mark())
    assert lp.vy == pytest.approx(0.3, abs=0.05) and abs(lp.vx) < 0.05
    assert lp.z == pytest.approx(0.35, abs=0.02)
    # ODOMETRY's velocity is in body FRD: facing east (yaw held at 0 ENU) east is forward
    od = peer.wait_type("ODOMETRY", since=peer.mark())
    assert od.child_frame_id == M.MAV_FRAME_BODY_FRD
    assert od.vx == pytest.approx(0.3, abs=0.05) and abs(od.vy) < 0.05
    assert od.vz == pytest.approx(0.0, abs=0.02)
    assert abs(math.remainder(ap.status()["yaw_enu_rad"] - yaw0, 2 * math.pi)) < 0.05
    peer.stop_stream()


def test_message_intervals_and_requests(make_sim):
    ap, peer = make_sim()
    ack = peer.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                       100_000)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert peer.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ODOMETRY,
                        -1).result == M.MAV_RESULT_ACCEPTED
    mark = peer.mark()
    peer.wait_for(lambda m: len(peer.messages("LOCAL_POSITION_NED", mark)) >= 12)
    ts = [m.time_boot_ms for m in peer.messages("LOCAL_POSITION_NED", mark)]
    assert np.median(np.diff(ts)) == pytest.approx(100, abs=2)      # 10 Hz in sim time
    assert len(peer.messages("ODOMETRY", mark)) == 0
    # unknown stream id and an unknown command
    assert peer.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1000).result == \
        M.MAV_RESULT_DENIED
    assert peer.command(M.MAV_CMD_DO_DIGICAM_CONTROL).result == M.MAV_RESULT_UNSUPPORTED
    # REQUEST_MESSAGE: the message, then the ACK
    mark = peer.mark()
    ack = peer.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    av = peer.wait_type("AUTOPILOT_VERSION", since=mark)
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    mark = peer.mark()
    peer.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert peer.wait_type("HOME_POSITION", since=mark).z == pytest.approx(1.35)
    assert peer.command(M.MAV_CMD_REQUEST_MESSAGE, 9999).result == M.MAV_RESULT_DENIED
    mark = peer.mark()
    assert peer.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == 0
    peer.wait_type("AUTOPILOT_VERSION", since=mark)
    # COMMAND_INT is acknowledged too; commands for another system are ignored
    mark = peer.mark()
    peer.send(peer.mav.command_int_encode(1, 1, 0, M.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                          M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
    assert peer.wait_type("COMMAND_ACK", since=mark).result == M.MAV_RESULT_ACCEPTED
    mark = peer.mark()
    peer.send(peer.mav.command_long_encode(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                           1, 0, 0, 0, 0, 0, 0))
    t0 = ap.t_s
    wait_until(lambda: ap.t_s - t0 > 1.0, what="1 s sim")
    assert not peer.messages("COMMAND_ACK", mark) and not ap.armed


def test_garbage_udp_does_not_crash_it(make_sim):
    ap, peer = make_sim()
    rng = np.random.default_rng(0)
    good = peer.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                        M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0).pack(peer.mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    for data in (b"", b"\xfd", b"\xfe\x09", rng.bytes(300), good[:7], bytes(bad_crc),
                 b"\xfd" + rng.bytes(40), rng.bytes(2000)):
        peer.send_raw(data)
    # a setpoint with NaN everywhere and a frame we do not take: ignored, not fatal
    peer.send(peer.mav.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0, *([math.nan] * 11)))
    peer.send(peer.mav.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_BODY_NED, POS_YAW_MASK, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    peer.send(peer.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                           math.nan, math.nan, 0, 0, 0, 0, 0))
    peer.send(peer.mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           math.inf, math.nan, 0, 0, 0, 0, 0))
    ack = peer.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HEARTBEAT)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert ap.bad_datagrams > 0
    assert peer.wait_type("LOCAL_POSITION_NED", since=peer.mark()).z == pytest.approx(1.35)


def control(ap: SimMavlinkAutopilot, text: str) -> str:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(WAIT_S)
    try:
        s.sendto(text.encode(), ("127.0.0.1", ap.control_port))
        return s.recvfrom(65535)[0].decode()
    finally:
        s.close()


def test_control_channel_faults(make_sim):
    ap, peer = make_sim(control=("127.0.0.1", 0))
    st = json.loads(control(ap, "status").removeprefix("ok "))
    assert st["mode"] == "AUTO.LOITER" and st["armed"] is False
    assert control(ap, "bogus").startswith("error")
    assert control(ap, "silence abc").startswith("error")
    assert control(ap, "mode nonsense").startswith("error")
    # NaN odometry: position/velocity NaN, local position unhealthy, arming refused
    reply = control(ap, "nan 30")
    assert reply.startswith("ok nan until ")
    t_nan = float(reply.split()[-1]) - 30.0
    lp = peer.wait_type("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > t_nan * 1000 + 1)
    assert math.isnan(lp.x) and math.isnan(lp.z) and math.isnan(lp.vx)
    od = peer.wait_type("ODOMETRY", lambda m: m.time_usec > t_nan * 1e6 + 1000)
    assert math.isnan(od.x) and math.isfinite(od.q[0])
    peer.wait_type("SYS_STATUS", lambda m: not m.onboard_control_sensors_health
                   & M.MAV_SYS_STATUS_SENSOR_VISION_POSITION, since=peer.mark())
    assert peer.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_DENIED
    assert control(ap, "nan 0").startswith("ok")
    peer.wait_type("LOCAL_POSITION_NED", lambda m: math.isfinite(m.z))
    # silence: nothing at all for 1.5 s of sim time, then the streams resume
    reply = control(ap, "silence 1.5")
    assert reply.startswith("ok silence all until ")
    until_ms = float(reply.split()[-1]) * 1000.0
    after = peer.wait_type("LOCAL_POSITION_NED",
                           lambda m: m.time_boot_ms > until_ms - 1500.0 + 1.0)
    assert after.time_boot_ms >= until_ms - 1.0
    # pilot takes over in Position mode mid-offboard: holds where it is
    take_off(ap, peer)
    peer.start_stream(0.0, 3.0, 0.65, math.pi / 2)      # far: the switch comes mid-way
    enter_offboard(ap, peer)
    peer.wait_type("LOCAL_POSITION_NED", lambda m: m.y > 0.3)
    assert control(ap, "mode posctl") == "ok mode POSCTL"
    x_switch = ap.status()["x_enu_m"]
    assert peer.mode() == (MAIN_POSCTL, 0)
    t1 = ap.t_s
    wait_until(lambda: ap.t_s - t1 > 2.0, what="2 s sim")
    x_held = ap.status()["x_enu_m"]
    assert x_held < x_switch + 0.3 and x_held < 2.5     # braked, did not carry on to 3 m
    assert ap.mode_name == "POSCTL"                       # setpoints do not re-enter it
    peer.stop_stream()
    assert control(ap, "stop") == "ok stopping"


def test_arm_feed_packets(make_sim):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(WAIT_S)
    try:
        ap, peer = make_sim(arm_feed=rx.getsockname())
        pkts = [decode_arm_packet(rx.recvfrom(4096)[0]) for _ in range(30)]
    finally:
        rx.close()
    seqs = [p.seq for p in pkts]
    assert seqs == list(range(seqs[0], seqs[0] + 30))
    ts = np.array([p.t_s for p in pkts])
    np.testing.assert_allclose(np.diff(ts), 0.01, atol=2.5e-3)     # 100 Hz sim time
    for p in pkts:
        assert len(p.angle_rad) == 4
        assert all(a is not None and abs(a) < math.radians(5) for a in p.angle_rad)


def test_truth_records_first_contact_after_offboard(make_sim, tmp_path):
    ap, peer = make_sim(world="box", truth_out=str(tmp_path))
    take_off(ap, peer)
    # box face at x_enu = 1.0 (east = +y NED); guard edge 0.215 m out: fly to y_ned 1.0
    peer.start_stream(0.0, 1.0, 0.65, math.pi / 2)
    wait_until(ap.offboard_stream_ok, what="a setpoint stream of >= 1 s sim")
    assert ap.first_contact_any_sim_s is None
    enter_offboard(ap, peer)
    wait_until(lambda: ap.first_contact_sim_s is not None, what="contact with the box")
    peer.stop_stream()
    ap.request_stop()
    wait_until(lambda: ap.closed, what="close")
    doc = json.loads((tmp_path / "truth.json").read_text())
    assert doc["complete"] is True and doc["world"] == "box"
    assert doc["offboard_start_sim_s"] == pytest.approx(ap.offboard_start_sim_s)
    # flying ~0.6 m at <= 0.7 m/s takes longer than 0.8 s
    assert 0.8 < doc["first_contact_s"] < 5.0
    assert doc["first_contact_sim_s"] == pytest.approx(
        doc["offboard_start_sim_s"] + doc["first_contact_s"])
    lines = (tmp_path / "truth_trajectory.csv").read_text().splitlines()
    assert lines[0] == "t_s,x_m,y_m,yaw_rad,height_m,in_contact"
    rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    assert np.all(np.diff(rows[:, 0]) > 0)
    assert rows[:, 5].max() == 1 and rows[0, 5] == 0
    assert rows[:, 1].max() > 0.7 and np.abs(rows[:, 2]).max() < 0.05   # went east


def test_cli_runs_and_stops_cleanly_on_sigterm(tmp_path):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(WAIT_S)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.mavlink_autopilot", "--world", "empty",
         "--speed", "2", "--target", f"udp:127.0.0.1:{rx.getsockname()[1]}",
         "--bind", "127.0.0.1:0", "--arm-feed", "off", "--truth-out", str(tmp_path)],
        cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        parser = M.MAVLink(None, 255, 190)
        parser.robust_parsing = True
        got: dict = {}
        while not ("HEARTBEAT" in got and got.get("LOCAL_POSITION_NED", 0) >= 5):
            for m in parser.parse_buffer(rx.recvfrom(65535)[0]) or []:
                got[m.get_type()] = m if m.get_type() == "HEARTBEAT" else \
                    got.get(m.get_type(), 0) + 1
        assert got["HEARTBEAT"].autopilot == M.MAV_AUTOPILOT_PX4
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=WAIT_S)
    finally:
        rx.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    doc = json.loads((tmp_path / "truth.json").read_text())
    assert doc["complete"] is True and doc["offboard_start_sim_s"] is None
    assert doc["first_contact_s"] is None and doc["sim_time_s"] > 0


@pytest.mark.parametrize("args, why", [
    (["--speed", "9"], "speed"),
    (["--world", "no_such_world"], "no such world"),
    (["--target", "nowhere"], "HOST:PORT"),
])
def test_cli_rejects_bad_arguments_in_one_line(args, why):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "sim_bridge.mavlink_autopilot", *args,
                        "--bind", "127.0.0.1:0"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    assert why in r.stderr and "Traceback" not in r.stderr


async def test_mavsdk_discovers_it_and_reads_telemetry():
    import asyncio

    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.telemetry import FlightMode

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    opts = AutopilotOptions(world="empty", speed=SPEED, target=("127.0.0.1", port),
                            bind=("127.0.0.1", 0), arm_feed=None)
    ap = SimMavlinkAutopilot(opts)
    th = threading.Thread(target=ap.run, daemon=True)
    th.start()

    async def healthy(tel) -> object:
        async for h in tel.subscribe_health():
            if h.is_local_position_ok and h.is_armable:
                return h
        return None

    try:
        cfg = mavsdk.Configuration.create_with_component_type(
            mavsdk.ComponentType.COMPANION_COMPUTER)
        async with mavsdk.Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://0.0.0.0:{port}")
            system = await m.first_autopilot(WAIT_S)
            assert system is not None
            tel = TelemetryAsync(system)
            # the first read may precede the first LOCAL_POSITION_NED (NaN then)
            for _ in range(500):
                pv = await tel.position_velocity_ned()
                if math.isfinite(pv.position.down_m) and pv.position.down_m != 0.0:
                    break
                await asyncio.sleep(0.02)
            assert pv.position.down_m == pytest.approx(1.35, abs=1e-3)
            assert abs(pv.position.north_m) < 0.01
            assert await tel.flight_mode() == FlightMode.HOLD
            h = await asyncio.wait_for(healthy(tel), WAIT_S)
            assert h.is_local_position_ok and h.is_armable and not h.is_global_position_ok
    finally:
        ap.request_stop()
        th.join(10)


async def test_mavsdk_flies_takeoff_offboard_hold_land():
    """The daemon's path (snamd.mavlink_io): MAVSDK Action + Offboard against the sim."""
    import asyncio

    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import (
        AccelerationNed,
        OffboardError,
        PositionNedYaw,
        VelocityNedYaw,
    )
    from mavsdk.plugins.telemetry import FlightMode

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    # 1x: at 5x a 0.2 s stall between the first setpoint and the start below would already
    # be 1 s of sim stream, and the refusal this test expects would be an acceptance
    ap = SimMavlinkAutopilot(AutopilotOptions(world="empty", speed=1.0,
                                              target=("127.0.0.1", port),
                                              bind=("127.0.0.1", 0), arm_feed=None))
    th = threading.Thread(target=ap.run, daemon=True)
    th.start()

    async def until(cond, what: str) -> None:
        end = time.monotonic() + WAIT_S
        while not await cond():
            assert time.monotonic() < end, f"timed out waiting for {what}"
            await asyncio.sleep(0.02)

    try:
        cfg = mavsdk.Configuration.create_with_component_type(
            mavsdk.ComponentType.COMPANION_COMPUTER)
        async with mavsdk.Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://0.0.0.0:{port}")
            system = await m.first_autopilot(WAIT_S)
            assert system is not None
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await act.set_takeoff_altitude(0.7)          # PARAM_SET MIS_TAKEOFF_ALT
            assert ap.params["MIS_TAKEOFF_ALT"] == pytest.approx(0.7)
            await act.arm()
            await act.takeoff()
            await until(lambda: _async(ap.landed_state == M.MAV_LANDED_STATE_IN_AIR), "in air")
            sp = (PositionNedYaw(1.0, 0.0, 0.65, 0.0), VelocityNedYaw(0.0, 0.0, 0.0, 0.0),
                  AccelerationNed(0.0, 0.0, 0.0))
            await off.set_position_velocity_acceleration_ned(*sp)
            # MAVSDK re-sends at 20 Hz; a start right after the first setpoint is refused
            # (the >= 1 s stream rule), a start after >= 1 s of sim time is accepted
            with pytest.raises(OffboardError):
                await off.start()
            await until(lambda: _async(ap.offboard_stream_ok()), "stream")
            await off.start()
            await until(lambda: _async(ap.status()["y_enu_m"] > 0.9), "1 m north")

            async def in_offboard() -> bool:          # HEARTBEAT (1 Hz wall) carries it
                return await tel.flight_mode() == FlightMode.OFFBOARD

            await until(in_offboard, "MAVSDK flight mode OFFBOARD")
            pv = await tel.position_velocity_ned()
            assert pv.position.north_m > 0.85 and abs(pv.position.east_m) < 0.05
            assert pv.position.down_m == pytest.approx(0.65, abs=0.01)
            await off.stop()                              # DO_SET_MODE AUTO.LOITER
            assert ap.mode_name == "AUTO.LOITER"
            await act.land()
            await until(lambda: _async(not ap.armed), "disarm after landing")
            assert ap.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    finally:
        ap.request_stop()
        th.join(10)


async def _async(value):
    return value


# --------------------------------------------------------------------------- added faults


def test_control_freeze_repeats_the_odometry_with_fresh_timestamps(make_sim):
    ap, peer = make_sim(world="empty", control=("127.0.0.1", 0))
    take_off(ap, peer)
    peer.start_stream(0.0, 0.0, 0.65, math.pi / 2)
    enter_offboard(ap, peer)
    peer.start_stream(3.0, 0.0, 0.65, math.pi / 2)      # fly north: the pose changes
    peer.wait_type("LOCAL_POSITION_NED", lambda m: m.x > 0.2)
    reply = control(ap, "freeze 1.0")
    assert reply.startswith("ok freeze until ")
    until_s = float(reply.split()[-1])
    t0_ms = (until_s - 1.0) * 1000.0
    mark = peer.mark()
    peer.wait_type("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > until_s * 1000 + 20,
                   since=mark)
    lps = [m for m in peer.messages("LOCAL_POSITION_NED", since=mark)
           if t0_ms + 5 < m.time_boot_ms < until_s * 1000 - 5]
    ods = [m for m in peer.messages("ODOMETRY", since=mark)
           if t0_ms * 1e3 + 5e3 < m.time_usec < until_s * 1e6 - 5e3]
    atts = [m for m in peer.messages("ATTITUDE_QUATERNION", since=mark)
            if t0_ms + 5 < m.time_boot_ms < until_s * 1000 - 5]
    assert len(lps) > 20 and len(ods) > 20 and len(atts) > 20
    # the timestamps advance, the values do not change in a single bit
    assert len({m.time_boot_ms for m in lps}) == len(lps)
    assert len({(m.x, m.y, m.z, m.vx, m.vy, m.vz) for m in lps}) == 1
    assert len({(m.x, m.y, m.z, tuple(m.q), m.vx, m.vy, m.vz) for m in ods}) == 1
    assert len({(m.q1, m.q2, m.q3, m.q4, m.yawspeed) for m in atts}) == 1
    # the vehicle itself flew on towards 3 m north while its odometry stood still
    assert ap.status()["y_enu_m"] > lps[0].x + 0.05
    after = [m for m in peer.messages("LOCAL_POSITION_NED", since=mark)
             if m.time_boot_ms > until_s * 1000 + 5]
    assert after and after[-1].x != lps[0].x       # live again after the freeze
    peer.stop_stream()


def _arm_rx() -> socket.socket:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(WAIT_S)
    return rx


def _arm_packets_until(rx: socket.socket, t_end_s: float, max_packets: int = 20000) -> list:
    """Arm packets off the socket until one stamped after ``t_end_s`` (sim s): a fixed
    count could end before the window of interest if this process was held up."""
    pkts = []
    while len(pkts) < max_packets:
        pkts.append(decode_arm_packet(rx.recvfrom(4096)[0]))
        if pkts[-1].t_s > t_end_s:
            return pkts
    raise AssertionError(f"no arm packet after t = {t_end_s:.2f} s in {max_packets}")


def test_control_arm_dead_sends_nan_for_that_arm_only(make_sim):
    rx = _arm_rx()
    try:
        ap, peer = make_sim(arm_feed=rx.getsockname(), control=("127.0.0.1", 0))
        assert control(ap, "arm_dead 4 1").startswith("error")
        assert control(ap, "arm_dead 1").startswith("error")
        reply = control(ap, "arm_dead 2 0.5")
        assert reply.startswith("ok arm_dead 2 until ")
        until_s = float(reply.split()[-1])
        pkts = _arm_packets_until(rx, until_s + 0.15)
        during = [p for p in pkts if until_s - 0.48 < p.t_s < until_s - 0.02]
        after = [p for p in pkts if p.t_s > until_s + 0.02]
        assert len(during) > 10 and len(after) > 10
        for p in during:
            assert p.angle_rad[2] is None
            assert all(p.angle_rad[i] is not None for i in (0, 1, 3))
        assert all(all(a is not None for a in p.angle_rad) for p in after)
        reply = control(ap, "arm_dead all 0.2")
        assert reply.startswith("ok arm_dead all until ")
        until_s = float(reply.split()[-1])
        pkts = _arm_packets_until(rx, until_s + 0.05)
        during = [p for p in pkts if until_s - 0.18 < p.t_s < until_s - 0.02]
        assert during and all(p.angle_rad == (None,) * 4 for p in during)
    finally:
        rx.close()


def test_control_arm_garbage_sends_only_malformed_datagrams(make_sim):
    rx = _arm_rx()
    try:
        ap, peer = make_sim(arm_feed=rx.getsockname(), control=("127.0.0.1", 0))
        rx.recvfrom(4096)
        reply = control(ap, "arm_garbage 0.4")
        assert reply.startswith("ok arm_garbage until ")
        whys: set[str] = set()
        good_after = 0
        for _ in range(400):
            data = rx.recvfrom(4096)[0]
            try:
                p = decode_arm_packet(data)
            except ValueError as e:
                whys.add(str(e).split(":")[1].split()[0])
                continue
            if whys:        # a valid packet after the garbage started: the fault is over
                assert p.t_s >= float(reply.split()[-1]) - 1e-6
                good_after += 1
                if good_after > 5:
                    break
        # all four kinds of malformation, then valid packets again
        assert whys == {"expected", "bad", "unsupported", "arm"}, whys
        assert good_after > 5
    finally:
        rx.close()


def test_sim_autopilot_reads_the_daemons_own_config_file(tmp_path: Path):
    """``snamd demo --config FILE`` hands both processes the file the user wrote, daemon:
    and arms: sections included; the autopilot takes its vehicle from it (it once refused
    the daemon: section, exited, and the demo waited for it for ever)."""
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("daemon:\n  odom_timeout_s: 0.5\narms:\n  source: udp\n"
                   "vehicle:\n  mass_kg: 1.35\n")
    ap = SimMavlinkAutopilot(AutopilotOptions(world="empty", speed=1.0, config=str(cfg),
                                              target=("127.0.0.1", 9),
                                              bind=("127.0.0.1", 0), arm_feed=None))
    try:
        assert ap.veh.mass_kg == pytest.approx(1.35)
    finally:
        ap.close()

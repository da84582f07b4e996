"""A scripted, deterministic PX4 stand-in for the tests of ``snamd.mavlink_io``.

Speaks MAVLink 2 (common dialect, pymavlink) over UDP as PX4 does to a companion: from
its own port to the companion's port (MAVSDK is given ``udpin://127.0.0.1:PORT``, listens
there and answers to the source address). It is not a simulator: each test sets the
state it streams and the answer to each command, and reads back what MAVSDK sent.

Everything runs on one background thread; the test's hooks only set state under a lock
(the garbage injectors write to the socket directly, which UDP allows from any thread).
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import socket
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.autopilot_px4like import modes as px4_modes

# PX4's modes: the sim autopilot's codec (custom_mode = main << 16 | sub << 24)
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL = (
    px4_modes.MAIN_AUTO, px4_modes.MAIN_OFFBOARD, px4_modes.MAIN_POSCTL)
PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_LAND = (
    px4_modes.SUB_AUTO_TAKEOFF, px4_modes.SUB_AUTO_LOITER, px4_modes.SUB_AUTO_LAND)
px4_custom_mode = px4_modes.px4_custom_mode

# SYS_STATUS present/enabled: every sensor, and PX4's local position estimate (AHRS bit)
SENSORS = 0xFFFF | mavlink2.MAV_SYS_STATUS_AHRS


def free_udp_port() -> int:
    """A port nobody listens on right now (bind to 0, read it back, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Received:
    t_s: float          # monotonic arrival time
    msg: Any            # the decoded pymavlink message


@dataclass
class PeerState:
    """What the peer streams; tests edit it through :meth:`MavPeer.update`."""

    armed: bool = False
    custom_mode: int = px4_custom_mode(PX4_MAIN_POSCTL)
    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q_ned_frd: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    rates_frd_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    landed_state: int = mavlink2.MAV_LANDED_STATE_ON_GROUND
    # SYS_STATUS health bits: every sensor, PX4's estimate (AHRS) and its arming checks
    sensors_health: int = SENSORS | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
    # Hz of each stream (0 = off)
    rates_hz: dict[str, float] = field(default_factory=lambda: {
        "HEARTBEAT": 2.0, "LOCAL_POSITION_NED": 50.0, "ATTITUDE_QUATERNION": 50.0,
        "ATTITUDE": 10.0, "SYS_STATUS": 2.0, "EXTENDED_SYS_STATE": 5.0})
    silent: bool = False


class MavPeer:
    """PX4-like peer (sysid 1, compid 1) on a background thread.

    ``results[cmd_id]`` is the MAV_RESULT the peer acks that command with (default
    ACCEPTED). DO_SET_MODE to OFFBOARD is accepted only after setpoints arrived faster
    than 2 Hz for longer than ``offboard_min_stream_s`` (PX4's rule), else DENIED.
    """

    def __init__(self, companion_port: int, *, offboard_min_stream_s: float = 1.0,
                 seed: int = 0):
        self.companion = ("127.0.0.1", companion_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.002)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(self, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.state = PeerState()
        self.results: dict[int, int] = {}
        self.params: dict[str, tuple[float, int]] = {
            "MIS_TAKEOFF_ALT": (2.5, mavlink2.MAV_PARAM_TYPE_REAL32)}
        self.offboard_min_stream_s = offboard_min_stream_s
        self.heartbeat_on_change = True   # PX4 does not; it makes mode tests quicker
        self.rng = random.Random(seed)
        self.t0 = time.monotonic()
        self.lock = threading.RLock()
        self.received: list[Received] = []
        self.counts: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.bad_rx = 0
        self._stream_start: float | None = None   # start of the current setpoint run
        self._last_sp: float | None = None
        self._next: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mav-peer", daemon=True)

    # ---- lifecycle
    def start(self) -> MavPeer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()

    def __enter__(self) -> MavPeer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- pymavlink's file interface
    def write(self, buf: bytes) -> None:
        with contextlib.suppress(OSError):  # nobody listening yet: UDP may refuse
            self.sock.sendto(buf, self.companion)

    def _send(self, msg) -> None:
        with self.lock:
            self.mav.send(msg)
            self.sent[msg.get_type()] += 1

    # ---- test hooks
    def update(self, **kw) -> None:
        """Change the streamed state; a changed mode or armed flag goes out at once."""
        with self.lock:
            hb = any(k in kw for k in ("armed", "custom_mode"))
            for k, v in kw.items():
                setattr(self.state, k, v)
        if hb and self.heartbeat_on_change:
            self._heartbeat()

    def pilot_switch(self, main: int, sub: int = 0) -> None:
        """A pilot's RC switch: the mode changes without any command."""
        self.update(custom_mode=px4_custom_mode(main, sub))

    def silence(self, on: bool) -> None:
        """Stop (or resume) every outgoing message, heartbeats included."""
        with self.lock:
            self.state.silent = on
            self._next.clear()

    def status_text(self, text: str, severity: int = mavlink2.MAV_SEVERITY_CRITICAL) -> None:
        """One STATUSTEXT, as PX4 says "Arming denied: ..." or "Ready for takeoff!"."""
        self._send(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self.t0) * 1000) & 0xFFFFFFFF

    def good_frame(self):
        """A valid LOCAL_POSITION_NED frame (bytes) of the current state, not sent."""
        with self.lock:
            msg = self._local_position()
            return bytearray(msg.pack(self.mav))

    def send_raw(self, data: bytes) -> None:
        self.write(bytes(data))

    def send_garbage(self, n_bytes: int = 64) -> None:
        self.send_raw(bytes(self.rng.randrange(256) for _ in range(n_bytes)))

    def send_truncated(self) -> None:
        buf = self.good_frame()
        self.send_raw(buf[: self.rng.randrange(1, len(buf) - 1)])

    def send_bad_crc(self) -> None:
        """A LOCAL_POSITION_NED far from the truth, with its checksum broken: must be
        dropped, so its (absurd) values must never reach the telemetry."""
        with self.lock:
            msg = mavlink2.MAVLink_local_position_ned_message(
                self.time_boot_ms(), 999.0, 999.0, 999.0, 0.0, 0.0, 0.0)
            buf = bytearray(msg.pack(self.mav))
        buf[-1] ^= 0x5A
        self.send_raw(buf)

    def send_unknown_id(self) -> None:
        """A well-formed MAVLink 2 frame with a message id no dialect defines."""
        payload = os.urandom(12)
        msgid = 0xABCDE0
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 1, 1,
                          msgid & 0xFFFF, msgid >> 16)
        self.send_raw(hdr + payload + b"\x12\x34")

    # ---- what the companion sent
    def messages(self, mtype: str, since_s: float = -math.inf) -> list[Received]:
        with self.lock:
            return [r for r in self.received
                    if r.msg.get_type() == mtype and r.t_s >= since_s]

    def commands(self, cmd_id: int | None = None) -> list[Any]:
        """COMMAND_LONG and COMMAND_INT received (optionally of one MAV_CMD)."""
        out = []
        with self.lock:
            for r in self.received:
                if r.msg.get_type() in ("COMMAND_LONG", "COMMAND_INT") and \
                        (cmd_id is None or r.msg.command == cmd_id):
                    out.append(r.msg)
        return out

    def setpoints(self, since_s: float = -math.inf) -> list[Received]:
        return self.messages("SET_POSITION_TARGET_LOCAL_NED", since_s)

    # ---- the thread
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _addr = self.sock.recvfrom(4096)
            except (TimeoutError, BlockingIOError):
                data = b""
            except OSError:  # e.g. ICMP refused before MAVSDK listens; closed on stop
                if self._stop.is_set():
                    break
                data = b""
            if data:
                self._receive(data)
            self._stream(time.monotonic())

    def _receive(self, data: bytes) -> None:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # robust parsing should not raise; count it if it does
            self.bad_rx += 1
            return
        now = time.monotonic()
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_rx += 1
                continue
            with self.lock:
                self.received.append(Received(now, m))
                self.counts[m.get_type()] += 1
            handler = getattr(self, "_on_" + m.get_type(), None)
            if handler is not None:
                handler(m, now)

    def _due(self, name: str, now: float) -> bool:
        hz = self.state.rates_hz.get(name, 0.0)
        if hz <= 0.0:
            return False
        nxt = self._next.get(name)
        if nxt is None or now >= nxt:
            # catch up from now, not from a missed schedule (no bursts after a pause)
            self._next[name] = (nxt if nxt is not None and now - nxt < 0.1 else now) + 1 / hz
            return True
        return False

    def _stream(self, now: float) -> None:
        if self.state.silent:
            return
        if self._due("HEARTBEAT", now):
            self._heartbeat()
        if self._due("LOCAL_POSITION_NED", now):
            self._send(self._local_position())
        if self._due("ATTITUDE_QUATERNION", now):
            s = self.state
            self._send(mavlink2.MAVLink_attitude_quaternion_message(
                self.time_boot_ms(), *s.q_ned_frd, *s.rates_frd_rad_s))
        if self._due("ATTITUDE", now):
            s = self.state
            w, x, y, z = s.q_ned_frd
            roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
            pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            self._send(mavlink2.MAVLink_attitude_message(
                self.time_boot_ms(), roll, pitch, yaw, *s.rates_frd_rad_s))
        if self._due("SYS_STATUS", now):
            self._send(mavlink2.MAVLink_sys_status_message(
                SENSORS, SENSORS, self.state.sensors_health, 300, 12000, 500, 80,
                0, 0, 0, 0, 0, 0))
        if self._due("EXTENDED_SYS_STATE", now):
            self._send(mavlink2.MAVLink_extended_sys_state_message(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, self.state.landed_state))

    def _local_position(self):
        s = self.state
        return mavlink2.MAVLink_local_position_ned_message(
            self.time_boot_ms(), *s.pos_ned_m, *s.vel_ned_m_s)

    def _heartbeat(self) -> None:
        s = self.state
        if s.silent:
            return
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if s.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        self._send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base, s.custom_mode,
            mavlink2.MAV_STATE_ACTIVE if s.armed else mavlink2.MAV_STATE_STANDBY, 3))

    # ---- commands
    def _ack(self, m, result: int) -> None:
        self._send(mavlink2.MAVLink_command_ack_message(
            m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _on_COMMAND_INT(self, m, now: float) -> None:
        self._on_COMMAND_LONG(m, now)

    def _on_COMMAND_LONG(self, m, now: float) -> None:
        if getattr(m, "target_system", 1) not in (0, 1):
            return
        cmd = m.command
        result = self.results.get(cmd, mavlink2.MAV_RESULT_ACCEPTED)
        accepted = result == mavlink2.MAV_RESULT_ACCEPTED
        if cmd == mavlink2.MAV_CMD_DO_SET_MODE and accepted:
            main, sub = int(m.param2), int(m.param3)
            if main == PX4_MAIN_OFFBOARD and not self._offboard_ready(now):
                result = mavlink2.MAV_RESULT_DENIED
            else:
                self.update(custom_mode=px4_custom_mode(main, sub))
        elif cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and accepted:
            self.update(armed=m.param1 > 0.5)
        elif cmd == mavlink2.MAV_CMD_NAV_TAKEOFF and accepted:
            self.update(custom_mode=px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF))
        elif cmd == mavlink2.MAV_CMD_NAV_LAND and accepted:
            self.update(custom_mode=px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND))
        elif cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL and accepted:
            name = mavlink2.mavlink_map.get(int(m.param1))
            if name is not None and m.param2 > 0:
                with self.lock:
                    self.state.rates_hz[name.msgname] = 1e6 / m.param2
        self._ack(m, result)
        if accepted and cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            self._send_requested(int(m.param1))
        elif accepted and cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_requested(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _send_requested(self, msg_id: int) -> None:
        if msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
            self._send(mavlink2.MAVLink_autopilot_version_message(
                caps, 0x010F00FF, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1))
        elif msg_id == mavlink2.MAVLINK_MSG_ID_HOME_POSITION:
            self._send(mavlink2.MAVLink_home_position_message(
                473977420, 85455940, 488000, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                0.0, 0.0, 0.0))
        elif msg_id == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(mavlink2.MAVLink_extended_sys_state_message(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, self.state.landed_state))

    # ---- parameters (MAVSDK's set_takeoff_altitude writes MIS_TAKEOFF_ALT)
    def _param_value(self, name: str) -> None:
        value, ptype = self.params[name]
        names = sorted(self.params)
        self._send(mavlink2.MAVLink_param_value_message(
            name.encode(), value, ptype, len(names), names.index(name)))

    def _on_PARAM_SET(self, m, now: float) -> None:
        name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id
        with self.lock:
            self.params[name] = (m.param_value, m.param_type)
        self._param_value(name)

    def _on_PARAM_REQUEST_READ(self, m, now: float) -> None:
        name = m.param_id
        if name in self.params:
            self._param_value(name)

    def _on_SET_POSITION_TARGET_LOCAL_NED(self, m, now: float) -> None:
        # PX4's offboard entry rule: an unbroken stream (> 2 Hz) for > 1 s
        if self._last_sp is None or now - self._last_sp > 0.5:
            self._stream_start = now
        self._last_sp = now

    def offboard_ready(self) -> bool:
        """PX4's offboard entry rule is met now (what a DO_SET_MODE OFFBOARD would find)."""
        return self._offboard_ready(time.monotonic())

    def _offboard_ready(self, now: float) -> bool:
        return (self._last_sp is not None and self._stream_start is not None
                and now - self._last_sp < 0.5
                and self._last_sp - self._stream_start > self.offboard_min_stream_s)

"""Arm-angle sources: four BNO055 arm IMUs behind a TCA9548A (the drone), or the sim's UDP feed.

Both implement :class:`ArmSource`: a worker thread does the I/O, :meth:`ArmSource.latest` only
combines the newest samples (cheap, non-blocking, called from the daemon's 50 Hz loop). The
angle is the arm's rotation about the body z axis, CCW positive, radians, relative to the
body and NOT minus neutral (the core subtracts ``vehicle.arm_neutral_deg``).

BNO055 on a Raspberry Pi
------------------------
The BNO055 stretches the I2C clock (up to ~2 ms for an 8-byte quaternion read) and the Pi's
hardware I2C controller mishandles clock stretching: reads come back with flipped bits or
zeros, and transfers fail with EREMOTEIO (121). Fix the bus, in /boot/firmware/config.txt
(older images: /boot/config.txt), with one of:

* ``dtparam=i2c_arm_baudrate=10000`` - a 10 kHz hardware clock; the stretches then fall
  within the Pi's tolerance (an 8-byte read takes ~10 ms, so four arms limit the rate to
  ~20-25 Hz: set ``arms.read_rate_hz`` accordingly);
* the bit-banged software bus, which implements stretching properly:
  ``dtoverlay=i2c-gpio,bus=3,i2c_gpio_sda=2,i2c_gpio_scl=3,i2c_gpio_delay_us=2`` with the
  hardware I2C disabled (``dtparam=i2c_arm=off``), then ``arms.i2c_bus: 3``;
* or the BNO055's UART mode (PS1 high), which this driver does not implement.

Whatever the bus, every read is validated (see :func:`validate_quaternion`): an all-zero
quaternion, a norm outside ``1 +- arms.quat_norm_tol`` (the chip's int16 output at 2^14 is
unit to ~1e-4, so 0.02 catches a flipped bit 10 or above of the largest component) or a
rotation since the previous sample faster than ``arms.max_rate_deg_s`` (the BNO055's gyro
range is +-2000 deg/s) is a failed read. Small flips in near-zero components still pass:
the validation is a safety net, the bus fix above is the cure. The same text is in
docs/bno055-on-raspberry-pi.md.

Bend angle maths
----------------
Each BNO055 reports q_W'A (sensor -> its own world W': z up from gravity, heading its own:
IMUPLUS = the heading at mode entry, NDOF = magnetic). PX4 gives q_WB (body FLU -> world ENU).
The two worlds share z and differ by an unknown yaw d per arm: q_WA = Rz(d) q_W'A. The hinge
is about body z, so q_WA = q_WB Rz(theta) Rz(m) with m the IMU's mounting yaw on the arm
(``arms.mount_yaw_offset_deg``). Hence, exactly, for any tilt,

    Rz(theta) = q_WB^-1 (x) Rz(d) (x) q_W'A (x) Rz(-m),   theta = twist about z.

Subtracting Euler yaws, yaw(q_W'A) - yaw(q_WB) - m, is exact only when level: tilted 20 deg
with the arm at 20 deg it is ~1 deg off (0.15 N of spring force). Ignoring d in the product
instead turns the world offset into a rotation about the tilted gravity axis, off by ~1 deg
at 10 deg tilt for d = 90 deg. So d is estimated: on the first valid sample after each full
(re)initialisation of a sensor the arm is assumed at rest, at ``neutral_deg[i]``, and

    Rz(d) = twist_z(q_WB (x) Rz(neutral + m) (x) q_W'A^-1)   (exact at any tilt).

A level vehicle cannot separate d from the arm's rest angle (both are rotations about the
same vertical axis), so with a heading-relative IMU the rest angle is *defined* by this
alignment: keep the vehicle still and the guards untouched when the daemon starts, and call
:meth:`Bno055ArmSource.realign` when the vehicle is known to be at rest (on the ground)
to cancel the slow relative heading drift of two independent gyros. An error e in m only
enters at second order (through the tilt), e.g. 0.3 deg for e = 45 deg at 10 deg tilt.

The result is wrapped to (-pi, pi]; within ``neutral +- arm_range_deg`` it is passed on, up
to ``clamp_margin_deg`` beyond the mechanical stop it is clamped to the stop (IMU mounting
flex and noise), and further out it is implausible for a spring arm: that arm is None.
The body attitude is interpolated (nlerp) to the arm sample's time between the last two
:meth:`ArmSource.latest` calls (extrapolated back by at most one interval), so a vehicle
yawing at 2 rad/s does not read a 5-10 ms old arm sample as a 0.6-1.1 deg bend.
"""

from __future__ import annotations

import errno
import logging
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from .config import ConfigError, build_dataclass, choice, num, seq
from .frames import quat_multiply_tuple
from .types import ArmAngles

log = logging.getLogger(__name__)

Quat = tuple[float, float, float, float]


class ArmSourceError(RuntimeError):
    """An arm source cannot start. ``str()`` is one line."""


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class ArmsConfig:
    """Where the arm angles come from (the ``arms:`` section of the daemon's file)."""

    source: str = choice("none", ("none", "udp", "bno055"),
                         "none: rigid drone / odometry only; udp: the simulator's feed")
    udp_host: str = "127.0.0.1"
    udp_port: int = num(14561, 1, 65535, "the sim's arm feed is received here")
    i2c_bus: int = num(1, 0, 255, "/dev/i2c-N (3 for the i2c-gpio overlay)")
    mux_address: int = num(0x70, 0x70, 0x77, "TCA9548A")
    channels: tuple[int, ...] = seq((0, 1, 2, 3), 0, 7, 4, "mux channel of each arm's IMU")
    sensor_addresses: tuple[int, ...] = seq((0x28, 0x28, 0x28, 0x28), 0x28, 0x29, 4,
                                            "0x28 (ADR low) or 0x29 (ADR high)")
    mode: str = choice("imuplus", ("imuplus", "ndof"),
                       "imuplus: no magnetometer (motors distort it); ndof: magnetic heading")
    read_rate_hz: float = num(100.0, 1.0, 100.0, "per arm; the BNO055 fuses at 100 Hz")
    stale_after_s: float = num(0.2, 0.01, 5.0, "an arm sample older than this is None")
    max_failures: int = num(3, 1, 1000, "consecutive failed reads before an arm is stale")
    reinit_backoff_s: float = num(2.0, 0.05, 600.0, "between re-initialisation attempts")
    mount_yaw_offset_deg: tuple[float, ...] = seq((0.0, 0.0, 0.0, 0.0), -180.0, 180.0, 4,
                                                  "IMU x axis vs the arm's zero direction")
    min_gyro_calib: int = num(1, 0, 3, "calibrate-arms refuses a BNO055 whose CALIB_STAT gyr "
                              "is below this")
    quat_norm_tol: float = num(0.02, 0.001, 0.5, "|q| outside 1 +- this is a failed read")
    max_rate_deg_s: float = num(2000.0, 10.0, 100000.0, "faster rotation between two samples "
                                "is a failed read (BNO055 gyro range)")
    clamp_margin_deg: float = num(10.0, 0.0, 90.0, "beyond the stop by up to this: clamped; "
                                  "further: implausible (None)")

    def __post_init__(self) -> None:
        # seq() yields floats; channels and addresses must be whole numbers, and no two
        # sensors may share a (channel, address) pair.
        for name in ("channels", "sensor_addresses"):
            vals = getattr(self, name)
            for i, v in enumerate(vals):
                if float(v) != int(v):
                    raise ConfigError(f"arms.{name}[{i}]: expected a whole number, got {v!r}")
            object.__setattr__(self, name, tuple(int(v) for v in vals))
        for i, a in enumerate(self.sensor_addresses):
            if a not in (0x28, 0x29):
                raise ConfigError(f"arms.sensor_addresses[{i}]: {a:#04x} is not a BNO055 "
                                  "address (0x28 or 0x29)")
        seen: dict[tuple[int, int], int] = {}
        for i, pair in enumerate(zip(self.channels, self.sensor_addresses, strict=True)):
            if pair in seen:
                raise ConfigError(f"arms.channels[{i}]: arm {i} and arm {seen[pair]} are both "
                                  f"at channel {pair[0]} address {pair[1]:#04x}")
            seen[pair] = i


def arms_config_from_dict(data: dict[str, Any] | None) -> ArmsConfig:
    """Validated :class:`ArmsConfig`; errors are one line naming ``arms.<key>``."""
    return build_dataclass(ArmsConfig, data, "arms")


# --------------------------------------------------------------------------- health


class CalibStatus(NamedTuple):
    """BNO055 CALIB_STAT (0x35), each 0 (uncalibrated) .. 3 (fully calibrated)."""

    sys: int
    gyr: int
    acc: int
    mag: int

    @classmethod
    def from_byte(cls, b: int) -> CalibStatus:
        return cls((b >> 6) & 3, (b >> 4) & 3, (b >> 2) & 3, b & 3)


@dataclass(frozen=True)
class ArmStatus:
    index: int
    label: str                      # "arm 2 (ch 2, 0x28)" or "arm 2 (udp)"
    ok: bool                        # delivering fresh valid samples
    consecutive_failures: int
    total_failures: int
    calib: CalibStatus | None       # None: not a BNO055, or never read
    last_error: str                 # "" if none yet


@dataclass(frozen=True)
class ArmHealth:
    source: str
    arms: tuple[ArmStatus, ...]
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def n_ok(self) -> int:
        return sum(a.ok for a in self.arms)


class ArmSource(Protocol):
    def start(self) -> None: ...
    def latest(self, body_q_wb: Quat | None, now_s: float) -> ArmAngles | None: ...
    def health(self) -> ArmHealth: ...
    def drain_events(self) -> list[str]: ...
    def close(self) -> None: ...


# --------------------------------------------------------------------------- maths


def wrap_pi_closed(a: float) -> float:
    """Wrap to (-pi, pi]."""
    r = math.fmod(a, 2.0 * math.pi)
    if r <= -math.pi:
        r += 2.0 * math.pi
    elif r > math.pi:
        r -= 2.0 * math.pi
    return r + 0.0


qmul = quat_multiply_tuple   # Hamilton product on tuples (snamd.frames)


def qconj(q: Sequence[float]) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def qz(angle_rad: float) -> Quat:
    """Rotation about z."""
    return (math.cos(0.5 * angle_rad), 0.0, 0.0, math.sin(0.5 * angle_rad))


def twist_z(q: Sequence[float]) -> float:
    """Angle of the twist about z of ``q`` (swing-twist decomposition), (-pi, pi].

    Exact for a pure z rotation; with a small swing it is the closest rotation about z.
    """
    return wrap_pi_closed(2.0 * math.atan2(q[3], q[0]))


def heading_offset_rad(q_wb: Sequence[float], q_sensor: Sequence[float],
                       ref_angle_rad: float, mount_rad: float) -> float:
    """World yaw d with q_WA = Rz(d) q_W'A, given that the arm is at ``ref_angle_rad``."""
    target = qmul(q_wb, qz(ref_angle_rad + mount_rad))
    return twist_z(qmul(target, qconj(q_sensor)))


def arm_angle_rad(q_wb: Sequence[float], q_sensor: Sequence[float], offset_rad: float,
                  mount_rad: float) -> float:
    """The arm's rotation about body z: twist_z(q_WB^-1 Rz(d) q_W'A Rz(-m)), (-pi, pi]."""
    m = qmul(qmul(qconj(q_wb), qz(offset_rad)), qmul(q_sensor, qz(-mount_rad)))
    return twist_z(m)


def _nlerp(a: Sequence[float], b: Sequence[float], u: float) -> Quat:
    if a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
    q = [a[k] + u * (b[k] - a[k]) for k in range(4)]
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _unit_or_none(q: Sequence[float] | None) -> Quat | None:
    if q is None or len(q) != 4:
        return None
    vals = [float(c) for c in q]
    n = math.sqrt(sum(c * c for c in vals))
    if not (math.isfinite(n) and n > 0.5):
        return None
    return (vals[0] / n, vals[1] / n, vals[2] / n, vals[3] / n)


# --------------------------------------------------------------------------- BNO055

# Register map, page 0 (BST-BNO055-DS000, section 4.2/4.3).
REG_CHIP_ID = 0x00          # reads 0xA0
REG_SW_REV_LSB = 0x04       # 0x0311 = firmware 3.17
REG_PAGE_ID = 0x07
REG_QUA_DATA_W_LSB = 0x20   # w, x, y, z: int16 little-endian, 1 quaternion unit = 2^14 LSB
REG_CALIB_STAT = 0x35
REG_UNIT_SEL = 0x3B
REG_OPR_MODE = 0x3D
REG_PWR_MODE = 0x3E
REG_SYS_TRIGGER = 0x3F
BNO055_CHIP_ID = 0xA0
OPR_CONFIG = 0x00
OPR_IMUPLUS = 0x08
OPR_NDOF = 0x0C
PWR_NORMAL = 0x00
SYS_TRIGGER_RST_SYS = 0x20
QUAT_SCALE = 1.0 / 16384.0
# Timings (datasheet table 0-2 / 3-6): POR/reset to normal ~650 ms; any mode -> CONFIG 19 ms;
# CONFIG -> any mode 7 ms. We wait a little longer.
T_RESET_S = 0.65
T_TO_CONFIG_S = 0.025
T_TO_FUSION_S = 0.02
T_BOOT_TIMEOUT_S = 1.5      # CHIP_ID must read 0xA0 within this after (re)start / reset
T_CHIP_POLL_S = 0.05
CALIB_PERIOD_S = 1.0
SOFT_OK_READS = 100         # good reads before a sensor may be recovered without a reset


def decode_quaternion(data: Sequence[int]) -> Quat:
    """Eight bytes from QUA_Data_w_LSB: (w, x, y, z) int16 LE, scaled 1/16384."""
    if len(data) != 8:
        raise ValueError(f"quaternion: expected 8 bytes, got {len(data)}")
    w, x, y, z = struct.unpack("<4h", bytes(int(b) & 0xFF for b in data))
    return (w * QUAT_SCALE, x * QUAT_SCALE, y * QUAT_SCALE, z * QUAT_SCALE)


def validate_quaternion(q: Quat, prev: Quat | None = None, dt_s: float = 0.0, *,
                        norm_tol: float = 0.02, max_rate_rad_s: float = math.radians(2000.0)
                        ) -> str | None:
    """None if ``q`` is a plausible BNO055 reading, else why not (one line).

    ``prev`` is the previous accepted reading ``dt_s`` earlier (skipped when None or when it
    is more than 0.1 s old: the sensor may have moved anywhere since).
    """
    if not any(q):
        return "all-zero quaternion (I2C read corrupted)"
    n = math.sqrt(sum(c * c for c in q))
    if abs(n - 1.0) > norm_tol:
        return f"quaternion norm {n:.3f} outside 1 +- {norm_tol:g} (I2C read corrupted)"
    if prev is not None and 0.0 < dt_s <= 0.1:
        dot = abs(sum(a * b for a, b in zip(q, prev, strict=True))) / n
        ang = 2.0 * math.acos(min(1.0, dot))
        rate_lim = max_rate_rad_s * dt_s
        if ang > rate_lim:
            return (f"jump of {math.degrees(ang):.1f} deg in {dt_s * 1e3:.0f} ms "
                    f"(> {math.degrees(max_rate_rad_s):.0f} deg/s)")
    return None


def _oserr(e: OSError) -> str:
    if e.errno == errno.EREMOTEIO:
        return "NACK (errno 121, EREMOTEIO)"
    if e.errno is not None:
        return f"errno {e.errno} ({e.strerror or errno.errorcode.get(e.errno, '?')})"
    return str(e) or type(e).__name__


class _InitError(Exception):
    """An arm's initialisation failed; ``str()`` is one line."""


class _Arm:
    """One BNO055's state. Worker-side fields are only touched by the worker thread."""

    def __init__(self, index: int, channel: int, address: int, mount_rad: float,
                 neutral_rad: float) -> None:
        self.index = index
        self.channel = channel
        self.address = address
        self.label = f"arm {index} (ch {channel}, {address:#04x})"
        self.mount_rad = mount_rad
        self.neutral_rad = neutral_rad
        # worker side
        self.state = "backoff"          # "init" | "run" | "backoff"
        self.wake_s = -math.inf
        self.init_gen: Generator[float, None, str] | None = None
        self.next_read_s = -math.inf
        self.next_calib_s = -math.inf
        self.prev_q: Quat | None = None
        self.prev_t = -math.inf
        self.good_reads = 0
        self.soft_ok = False
        self.ever_ok = False
        self.stale_since: float | None = None
        self.reinit_count = 0
        self.last_init_error = ""
        # shared (under the source's lock)
        self.sample: tuple[float, Quat, int] | None = None   # t_s, q_W'A, generation
        self.generation = 0
        self.consecutive_failures = 0
        self.total_failures = 0
        self.calib: CalibStatus | None = None
        self.last_error = ""
        self.ok = False
        # consumer side (latest())
        self.offset_rad: float | None = None
        self.offset_gen = -1
        self.realign = False
        self.age_flag = False
        self.implausible_flag = False


class _EventLog:
    """One-line, log-worthy events for ``drain_events`` (the daemon logs them), kept the
    same way by both arm sources. Needs ``_lock``, ``_events`` (a deque), ``_reported``."""

    _lock: threading.Lock
    _events: deque[str]
    _reported: set[str]

    def _event(self, msg: str) -> None:
        log.info("%s", msg)
        with self._lock:
            self._events.append(msg)

    def _event_once(self, kind: str, msg: str) -> None:
        if kind not in self._reported:
            self._reported.add(kind)
            self._event(msg)

    def drain_events(self) -> list[str]:
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out


class Bno055ArmSource(_EventLog):
    """Four (``n_arms``) BNO055s behind a TCA9548A, read by a worker thread over smbus2.

    ``bus_factory(bus_number)`` returns an smbus2.SMBus-like object (tests pass a fake);
    ``monotonic`` and ``wait`` (the worker's sleep; default: the stop event's wait) are
    injectable so the register-level fakes can run on a simulated clock. With
    ``run_thread=False``, :meth:`start` only opens the bus and the caller drives
    :meth:`step` itself (deterministic tests).
    """

    source_name = "bno055"

    def __init__(self, cfg: ArmsConfig, n_arms: int = 4, *,
                 bus_factory: Callable[[int], Any] | None = None,
                 neutral_deg: Sequence[float] | None = None, range_deg: float = 30.0,
                 monotonic: Callable[[], float] = time.monotonic,
                 wait: Callable[[float], Any] | None = None, run_thread: bool = True) -> None:
        if not 1 <= n_arms <= len(cfg.channels):
            raise ArmSourceError(f"arms: n_arms {n_arms} needs {n_arms} entries in arms.channels")
        neutral = tuple(neutral_deg) if neutral_deg is not None else (0.0,) * n_arms
        if len(neutral) != n_arms:
            raise ArmSourceError(f"arms: {len(neutral)} neutral angles for {n_arms} arms")
        self.cfg = cfg
        self.n_arms = n_arms
        self._bus_factory = bus_factory
        self._mono = monotonic
        self._stop = threading.Event()
        self._wait = wait if wait is not None else self._stop.wait
        self._run_thread = run_thread
        self._lock = threading.Lock()
        self._events: deque[str] = deque(maxlen=1000)
        self._reported: set[str] = set()
        self._bus: Any = None
        self._selected: int | None = None
        self._thread: threading.Thread | None = None
        self.range_rad = math.radians(range_deg)
        self.margin_rad = math.radians(cfg.clamp_margin_deg)
        self.period_s = 1.0 / cfg.read_rate_hz
        self.target_mode = OPR_NDOF if cfg.mode == "ndof" else OPR_IMUPLUS
        self.arms = [_Arm(i, cfg.channels[i], cfg.sensor_addresses[i],
                          math.radians(cfg.mount_yaw_offset_deg[i]), math.radians(neutral[i]))
                     for i in range(n_arms)]
        self._any_ok_before = False
        self._degraded = False
        self._prev_body: tuple[float, Quat] | None = None
        self.counters = {"reads_ok": 0, "reads_failed": 0, "retries": 0, "inits": 0,
                         "soft_recoveries": 0, "implausible": 0}

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> None:
        bus_path = f"/dev/i2c-{self.cfg.i2c_bus}"
        try:
            if self._bus_factory is not None:
                self._bus = self._bus_factory(self.cfg.i2c_bus)
            else:
                from smbus2 import SMBus
                self._bus = SMBus(self.cfg.i2c_bus)
        except OSError as e:
            raise ArmSourceError(f"arms: cannot open {bus_path}: {e.strerror or e}; enable "
                                 "I2C (dtparam=i2c_arm=on) or set arms.i2c_bus") from None
        try:
            self._bus.write_byte(self.cfg.mux_address, 0x00)   # all channels off
        except OSError as e:
            self._close_bus()
            raise ArmSourceError(f"arms: no TCA9548A at {self.cfg.mux_address:#04x} on "
                                 f"{bus_path} ({_oserr(e)}); check wiring or "
                                 "arms.mux_address") from None
        self._selected = None
        now = self._mono()
        for arm in self.arms:
            arm.state, arm.wake_s = "backoff", now
        if self._run_thread:
            self._thread = threading.Thread(target=self._run, name="snamd-imu-arms",
                                            daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.warning("arm IMU worker did not stop within 5 s")
            self._thread = None
        self._close_bus()

    def _close_bus(self) -> None:
        if self._bus is not None:
            try:
                self._bus.close()
            except OSError as e:
                log.warning("arms: closing the I2C bus: %s", _oserr(e))
            self._bus = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                wake = self.step()
            except Exception as e:  # the worker must not die silently; keep serving
                log.exception("arm IMU worker")
                self._event(f"arm IMU worker: unexpected {type(e).__name__}: {e}; continuing")
                wake = self._mono() + 0.1
            delay = wake - self._mono()
            if delay > 0.0:
                self._wait(min(delay, 0.5))

    # ---------------------------------------------------------------- worker

    def step(self) -> float:
        """One worker pass over all arms (I/O happens here); returns the next wake time."""
        for arm in self.arms:
            now = self._mono()
            if arm.state == "backoff" and now >= arm.wake_s:
                self._begin_init(arm, now)
            if arm.state == "init" and now >= arm.wake_s:
                self._advance_init(arm)
            if arm.state == "run":
                now = self._mono()
                if now >= arm.next_read_s:
                    arm.next_read_s = max(arm.next_read_s + self.period_s, now)
                    self._read_sample(arm)
                if arm.state == "run" and now >= arm.next_calib_s:
                    arm.next_calib_s = now + CALIB_PERIOD_S
                    self._read_calib(arm)
        self._update_any_ok()
        wakes = [a.next_read_s if a.state == "run" else a.wake_s for a in self.arms]
        return min(wakes)

    def _begin_init(self, arm: _Arm, now: float) -> None:
        arm.state = "init"
        arm.wake_s = now
        arm.init_gen = self._init_seq(arm)
        self.counters["inits"] += 1

    def _advance_init(self, arm: _Arm) -> None:
        assert arm.init_gen is not None
        try:
            delay = arm.init_gen.send(None)
        except StopIteration as done:
            self._init_done(arm, str(done.value))
            return
        except (OSError, _InitError) as e:
            msg = f"I/O error: {_oserr(e)}" if isinstance(e, OSError) else str(e)
            self._selected = None
            arm.init_gen = None
            arm.state, arm.wake_s = "backoff", self._mono() + self.cfg.reinit_backoff_s
            with self._lock:
                arm.last_error = msg
            if msg != arm.last_init_error:
                arm.last_init_error = msg
                self._event(f"{arm.label}: initialisation failed: {msg}; retrying every "
                            f"{self.cfg.reinit_backoff_s:g} s; the wrench estimator runs "
                            "without this arm (odometry-only for it)")
            return
        arm.wake_s = self._mono() + delay

    def _init_done(self, arm: _Arm, how: str) -> None:
        arm.init_gen = None
        arm.state = "run"
        arm.last_init_error = ""
        now = self._mono()
        arm.next_read_s = now
        arm.next_calib_s = now
        arm.good_reads = 0
        arm.prev_q = None
        if how == "soft":
            self.counters["soft_recoveries"] += 1
        else:
            with self._lock:
                arm.generation += 1      # new heading reference: latest() re-aligns
        if how == "soft":
            how = "resumed without a reset (the sensor kept running and its heading)"
        self._event(f"{arm.label}: {how}")

    def _init_seq(self, arm: _Arm) -> Generator[float, None, str]:
        """The init sequence as a generator yielding waits, so one arm's 650 ms reset does
        not stop the others being read. Returns a one-line description, or "soft"."""
        bus, addr = self._bus, arm.address
        if arm.soft_ok:
            # Transient bus trouble with a sensor that kept running: resume without a reset
            # (a reset would restart its heading reference and lose the alignment). Once per
            # outage: if it fails again before SOFT_OK_READS good reads, reset it next time.
            arm.soft_ok = False
            try:
                chip = self._xfer(arm, lambda: bus.read_i2c_block_data(addr, REG_CHIP_ID, 1))
                mode = self._xfer(arm, lambda: bus.read_i2c_block_data(addr, REG_OPR_MODE, 1))
                if chip[0] == BNO055_CHIP_ID and (mode[0] & 0x0F) == self.target_mode:
                    return "soft"
            except OSError:
                self._selected = None
        deadline = self._mono() + T_BOOT_TIMEOUT_S
        yield from self._wait_chip_id(arm, deadline)
        self._write(arm, REG_SYS_TRIGGER, SYS_TRIGGER_RST_SYS)
        yield T_RESET_S
        yield from self._wait_chip_id(arm, self._mono() + T_BOOT_TIMEOUT_S)
        self._write(arm, REG_PAGE_ID, 0x00)
        self._write(arm, REG_OPR_MODE, OPR_CONFIG)   # already CONFIG after reset; be sure
        yield T_TO_CONFIG_S
        self._write(arm, REG_PWR_MODE, PWR_NORMAL)
        self._write(arm, REG_SYS_TRIGGER, 0x00)      # internal oscillator, clear reset bit
        self._write(arm, REG_UNIT_SEL, 0x00)         # Windows orientation, m/s^2, dps, deg
        sw = self._xfer(arm, lambda: bus.read_i2c_block_data(addr, REG_SW_REV_LSB, 2))
        self._write(arm, REG_OPR_MODE, self.target_mode)
        yield T_TO_FUSION_S
        mode = self._xfer(arm, lambda: bus.read_i2c_block_data(addr, REG_OPR_MODE, 1))
        if (mode[0] & 0x0F) != self.target_mode:
            raise _InitError(f"OPR_MODE reads {mode[0]:#04x} after writing "
                             f"{self.target_mode:#04x}")
        arm.reinit_count += 1
        name = "NDOF" if self.target_mode == OPR_NDOF else "IMUPLUS"
        return (f"initialised (CHIP_ID 0xA0, firmware {sw[1]:x}.{sw[0]:02x}, {name}); "
                "heading aligned on its first sample, arm assumed at rest")

    def _wait_chip_id(self, arm: _Arm, deadline: float) -> Generator[float, None, None]:
        bus, addr = self._bus, arm.address
        last = "no answer"
        while True:
            try:
                chip = self._xfer(arm, lambda: bus.read_i2c_block_data(addr, REG_CHIP_ID, 1))
                if chip[0] == BNO055_CHIP_ID:
                    return
                last = (f"CHIP_ID reads {chip[0]:#04x}, expected 0xa0: not a BNO055 (another "
                        "device at this address?) or a corrupted read")
            except OSError as e:
                self._selected = None
                last = f"no answer ({_oserr(e)})"
            if self._mono() >= deadline:
                raise _InitError(last)
            yield T_CHIP_POLL_S

    def _select(self, channel: int) -> None:
        if self._selected != channel:
            self._selected = None
            self._bus.write_byte(self.cfg.mux_address, 1 << channel)
            self._selected = channel

    def _xfer(self, arm: _Arm, fn: Callable[[], Any]) -> Any:
        """One transaction on the arm's channel; any error forgets the mux selection."""
        try:
            self._select(arm.channel)
            return fn()
        except OSError:
            self._selected = None
            raise

    def _write(self, arm: _Arm, reg: int, val: int) -> None:
        self._xfer(arm, lambda: self._bus.write_byte_data(arm.address, reg, val))

    def _read_sample(self, arm: _Arm) -> None:
        err = ""
        for attempt in range(2):
            if attempt:
                self.counters["retries"] += 1
            t0 = self._mono()
            try:
                data = self._xfer(arm, lambda: self._bus.read_i2c_block_data(
                    arm.address, REG_QUA_DATA_W_LSB, 8))
                q = decode_quaternion(data)
            except (OSError, ValueError) as e:
                err = f"I/O error: {_oserr(e)}" if isinstance(e, OSError) else str(e)
                continue
            t_s = 0.5 * (t0 + self._mono())      # mid-transfer: the data's sampling time
            why = validate_quaternion(q, arm.prev_q, t_s - arm.prev_t,
                                      norm_tol=self.cfg.quat_norm_tol,
                                      max_rate_rad_s=math.radians(self.cfg.max_rate_deg_s))
            if why is not None:
                err = why
                self._selected = None            # garbage: the mux may have glitched too
                continue
            self._accept(arm, t_s, q)
            return
        self._fail(arm, err)

    def _accept(self, arm: _Arm, t_s: float, q: Quat) -> None:
        n = math.sqrt(sum(c * c for c in q))
        qn = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        arm.prev_q, arm.prev_t = qn, t_s
        arm.good_reads += 1
        if arm.good_reads >= SOFT_OK_READS:
            arm.soft_ok = True
        self.counters["reads_ok"] += 1
        recovered = arm.stale_since is not None
        with self._lock:
            arm.sample = (t_s, qn, arm.generation)
            arm.consecutive_failures = 0
            arm.ok = True
        if recovered:
            assert arm.stale_since is not None
            self._event(f"{arm.label}: recovered after {t_s - arm.stale_since:.1f} s stale; "
                        "its spring force is used again")
            arm.stale_since = None
        arm.ever_ok = True

    def _fail(self, arm: _Arm, err: str) -> None:
        self.counters["reads_failed"] += 1
        with self._lock:
            arm.consecutive_failures += 1
            arm.total_failures += 1
            arm.last_error = err
            n = arm.consecutive_failures
        if n >= self.cfg.max_failures:
            now = self._mono()
            with self._lock:
                arm.sample = None
                arm.ok = False
            arm.stale_since = now
            arm.prev_q = None
            arm.state, arm.wake_s = "backoff", now + self.cfg.reinit_backoff_s
            self._event(f"{arm.label}: stale after {n} failed reads: {err}; the wrench "
                        "estimator degrades to odometry-only for it; re-initialising every "
                        f"{self.cfg.reinit_backoff_s:g} s")

    def _read_calib(self, arm: _Arm) -> None:
        try:
            b = self._xfer(arm, lambda: self._bus.read_i2c_block_data(
                arm.address, REG_CALIB_STAT, 1))
        except OSError as e:
            with self._lock:
                arm.total_failures += 1
                arm.last_error = f"CALIB_STAT read: {_oserr(e)}"
            return
        with self._lock:
            arm.calib = CalibStatus.from_byte(b[0])

    def _update_any_ok(self) -> None:
        n_ok = sum(a.ok for a in self.arms)
        if self._any_ok_before and n_ok == 0:
            self._degraded = True
            self._event("all arm IMUs stale: the wrench estimator runs on odometry only")
        elif self._degraded and n_ok > 0:
            self._degraded = False
            self._event(f"arm IMUs back: {n_ok} of {self.n_arms} delivering; the wrench "
                        "estimator uses the arm springs again")
        self._any_ok_before = n_ok > 0

    # ---------------------------------------------------------------- consumer

    def realign(self, arms: Sequence[int] | None = None) -> None:
        """Re-latch the heading offsets on the next :meth:`latest` call, assuming the given
        arms (default all) are at rest at their neutral angle now (vehicle on the ground)."""
        for i in range(self.n_arms) if arms is None else arms:
            self.arms[i].realign = True

    def _body_at(self, t_s: float, q_now: Quat, now_s: float) -> Quat:
        """The body attitude at ``t_s``: interpolated between the previous call's and this
        one's (extrapolated back by at most one interval), else this one's."""
        prev = self._prev_body
        if prev is None or not (prev[0] < now_s and t_s < now_s):
            return q_now
        u = (t_s - prev[0]) / (now_s - prev[0])
        if u < -1.0 or now_s - prev[0] > 0.1:
            return q_now
        return _nlerp(prev[1], q_now, u)

    def latest(self, body_q_wb: Quat | None, now_s: float) -> ArmAngles | None:
        """Newest angles (no I/O: a lock, a copy and a few quaternion products)."""
        qb = _unit_or_none(body_q_wb)
        with self._lock:
            samples = [a.sample for a in self.arms]
        if qb is None:
            return None
        out: list[float | None] = []
        t_min = math.inf
        for arm, s in zip(self.arms, samples, strict=True):
            if s is None:
                out.append(None)
                continue
            t_s, q_arm, gen = s
            if now_s - t_s > self.cfg.stale_after_s:
                if not arm.age_flag:
                    arm.age_flag = True
                    self._event(f"{arm.label}: no sample for {now_s - t_s:.2f} s (I2C worker "
                                "stalled?); odometry-only for it until it is back")
                out.append(None)
                continue
            if arm.age_flag:
                arm.age_flag = False
                self._event(f"{arm.label}: samples fresh again")
            q_body = self._body_at(t_s, qb, now_s)
            if arm.offset_rad is None or arm.offset_gen != gen or arm.realign:
                arm.offset_rad = heading_offset_rad(q_body, q_arm, arm.neutral_rad,
                                                    arm.mount_rad)
                arm.offset_gen = gen
                arm.realign = False
            a = arm_angle_rad(q_body, q_arm, arm.offset_rad, arm.mount_rad)
            d = wrap_pi_closed(a - arm.neutral_rad)
            if abs(d) > self.range_rad + self.margin_rad:
                self.counters["implausible"] += 1
                if not arm.implausible_flag:
                    arm.implausible_flag = True
                    self._event(f"{arm.label}: implausible angle {math.degrees(d):+.1f} deg "
                                f"from neutral (stop at +-{math.degrees(self.range_rad):g}); "
                                "ignored until plausible again")
                out.append(None)
                continue
            arm.implausible_flag = False
            if abs(d) > self.range_rad:
                a = wrap_pi_closed(arm.neutral_rad + math.copysign(self.range_rad, d))
            out.append(a)
            t_min = min(t_min, t_s)
        self._prev_body = (now_s, qb)
        if all(v is None for v in out):
            return None
        return ArmAngles(t_s=t_min, angle_rad=tuple(out))

    def health(self) -> ArmHealth:
        with self._lock:
            arms = tuple(ArmStatus(a.index, a.label, a.ok and not a.age_flag,
                                   a.consecutive_failures, a.total_failures, a.calib,
                                   a.last_error) for a in self.arms)
            counters = dict(self.counters)
        return ArmHealth(self.source_name, arms, counters)


# --------------------------------------------------------------------------- UDP feed

ARM_FEED_MAGIC = b"SNAR"
ARM_FEED_VERSION = 1
_ARM_FEED = struct.Struct("<4sHHId4f")      # 36 bytes; see sim_bridge/arm_feed.py
SEQ_MOD = 1 << 32


class ArmPacketError(ValueError):
    """A malformed datagram; ``kind`` groups them for counting."""

    def __init__(self, kind: str, msg: str) -> None:
        super().__init__(msg)
        self.kind = kind


def decode_arm_packet(data: bytes, n_arms: int = 4
                      ) -> tuple[int, float, tuple[float | None, ...]]:
    """(seq, sender t_s, angles with None for NaN) of one arm-feed datagram."""
    if len(data) != _ARM_FEED.size:
        raise ArmPacketError("length", f"{len(data)} bytes, expected {_ARM_FEED.size}")
    magic, version, n, seq_no, t_s, *angles = _ARM_FEED.unpack(data)
    if magic != ARM_FEED_MAGIC:
        raise ArmPacketError("magic", f"bad magic {magic!r}, expected {ARM_FEED_MAGIC!r}")
    if version != ARM_FEED_VERSION:
        raise ArmPacketError("version", f"version {version}, expected {ARM_FEED_VERSION}")
    if n != 4 or n != n_arms:
        raise ArmPacketError("n_arms", f"n_arms {n}, expected {n_arms}")
    if not math.isfinite(t_s):
        raise ArmPacketError("value", f"non-finite t_s {t_s!r}")
    out: list[float | None] = []
    for i, a in enumerate(angles):
        if math.isnan(a):
            out.append(None)
        elif not math.isfinite(a):
            raise ArmPacketError("value", f"arm {i} angle is infinite")
        else:
            out.append(wrap_pi_closed(float(a)))
    return int(seq_no), float(t_s), tuple(out)


class UdpArmSource(_EventLog):
    """The simulator's arm feed (one datagram per sample) received by a worker thread.

    Angles are already relative to the body, so ``body_q_wb`` is not used. A datagram
    whose seq is not newer than the last one (modulo 2^32) is dropped, unless the feed has
    been silent for ``stale_after_s`` (the sender restarted).
    """

    source_name = "udp"

    def __init__(self, cfg: ArmsConfig, n_arms: int = 4, *,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if n_arms != 4:
            raise ArmSourceError(f"arms: the arm feed carries 4 arms, the vehicle has {n_arms}")
        self.cfg = cfg
        self.n_arms = n_arms
        self._mono = monotonic
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._events: deque[str] = deque(maxlen=1000)
        self._last: tuple[float, int, tuple[float | None, ...]] | None = None  # t_rx, seq, a
        self._reported: set[str] = set()
        self._stale_flag = False
        self._dead_arms: frozenset[int] = frozenset()
        self._nan_since: dict[int, float] = {}
        self.counters: dict[str, int] = {"packets_ok": 0, "out_of_order": 0, "length": 0,
                                         "magic": 0, "version": 0, "n_arms": 0, "value": 0,
                                         "restarts": 0}
        self._last_error = ""
        self._peer: Any = None

    def start(self) -> None:
        addr = (self.cfg.udp_host, self.cfg.udp_port)
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(addr)
            sock.settimeout(0.1)
        except OSError as e:
            raise ArmSourceError(f"arms: cannot receive the arm feed on {addr[0]}:{addr[1]} "
                                 f"({e.strerror or e}); check arms.udp_host/udp_port") from None
        self._sock = sock
        self._thread = threading.Thread(target=self._run, name="snamd-arm-feed", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        """The bound address (useful with udp_port from a free-port search in tests)."""
        assert self._sock is not None
        return self._sock.getsockname()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _run(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data, peer = self._sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError as e:
                if self._stop.is_set():
                    return
                self._event_once("recv", f"arm feed: receive error {_oserr(e)}; retrying")
                self._stop.wait(0.05)
                continue
            self.feed(data, peer)

    def feed(self, data: bytes, peer: Any = None) -> None:
        """Handle one datagram (the worker calls this; tests may too)."""
        t_rx = self._mono()
        try:
            seq_no, _t_sender, angles = decode_arm_packet(data, self.n_arms)
        except ArmPacketError as e:
            with self._lock:
                self.counters[e.kind] += 1
                self._last_error = f"malformed packet: {e}"
            self._event_once(e.kind, f"arm feed: dropped a malformed packet ({e}); further "
                             "ones are only counted (health().counters)")
            return
        with self._lock:
            last = self._last
            if last is not None:
                diff = (seq_no - last[1]) % SEQ_MOD
                if not 0 < diff < SEQ_MOD // 2:
                    if t_rx - last[0] <= self.cfg.stale_after_s:
                        self.counters["out_of_order"] += 1
                        return
                    self.counters["restarts"] += 1
            self._last = (t_rx, seq_no, angles)
            self.counters["packets_ok"] += 1
            first = last is None
        if first or peer != self._peer:
            self._peer = peer
            self._event(f"arm feed: receiving from {peer[0]}:{peer[1]}" if peer else
                        "arm feed: receiving")

    def latest(self, body_q_wb: Quat | None, now_s: float) -> ArmAngles | None:
        with self._lock:
            last = self._last
        if last is None:
            return None
        t_rx, _, angles = last
        if now_s - t_rx > self.cfg.stale_after_s:
            if not self._stale_flag:
                self._stale_flag = True
                self._event(f"arm feed: no packet for {now_s - t_rx:.2f} s; the wrench "
                            "estimator degrades to odometry-only")
            return None
        if self._stale_flag:
            self._stale_flag = False
            self._event("arm feed: back")
        self._note_dead_arms(angles, t_rx)
        if all(a is None for a in angles):
            return None
        return ArmAngles(t_s=t_rx, angle_rad=angles)

    def _note_dead_arms(self, angles: tuple[float | None, ...], t_rx: float) -> None:
        """The feed marks a dead sensor NaN: one warning when an arm has been NaN for
        ``stale_after_s`` (a single dropped sample is not a dead sensor), one when it is
        back, as the BNO055 source does, so a dead arm is never silent."""
        for i, a in enumerate(angles):
            if a is None:
                self._nan_since.setdefault(i, t_rx)
            else:
                self._nan_since.pop(i, None)
        dead = frozenset(i for i, t0 in self._nan_since.items()
                         if t_rx - t0 >= self.cfg.stale_after_s) | \
            (self._dead_arms & frozenset(self._nan_since))
        if dead == self._dead_arms:
            return
        if len(dead) == self.n_arms and not self._dead_arms:    # all at once: one line
            self._event("all arm IMUs stale (no valid angle in the feed): the wrench "
                        "estimator runs on odometry only")
        else:
            for i in sorted(dead - self._dead_arms):
                self._event(f"arm {i} (udp): stale (no valid angle in the feed); the wrench "
                            "estimator degrades to odometry-only for it")
            if len(dead) == self.n_arms and len(self._dead_arms) < self.n_arms:
                self._event("all arm IMUs stale: the wrench estimator runs on odometry only")
        for i in sorted(self._dead_arms - dead):
            self._event(f"arm {i} (udp): recovered")
        self._dead_arms = dead

    def health(self) -> ArmHealth:
        now = self._mono()
        with self._lock:
            last = self._last
            counters = dict(self.counters)
            err = self._last_error
        fresh = last is not None and now - last[0] <= self.cfg.stale_after_s
        if last is None:
            err = err or "no packet yet"
        arms = tuple(ArmStatus(i, f"arm {i} (udp)",
                               bool(fresh and last is not None and last[2][i] is not None),
                               0, 0, None, err) for i in range(self.n_arms))
        return ArmHealth(self.source_name, arms, counters)



# --------------------------------------------------------------------------- factory


def make_arm_source(cfg: ArmsConfig, n_arms: int = 4, *,
                    bus_factory: Callable[[int], Any] | None = None,
                    neutral_deg: Sequence[float] | None = None,
                    range_deg: float = 30.0) -> ArmSource | None:
    """The configured source (not started), or None for ``arms.source: none``.

    ``neutral_deg`` / ``range_deg`` (from ``vehicle.arm_neutral_deg`` / ``arm_range_deg``)
    are used by the BNO055 source for its heading alignment and clamp.
    """
    if cfg.source == "none":
        return None
    if cfg.source == "udp":
        return UdpArmSource(cfg, n_arms)
    return Bno055ArmSource(cfg, n_arms, bus_factory=bus_factory, neutral_deg=neutral_deg,
                           range_deg=range_deg)

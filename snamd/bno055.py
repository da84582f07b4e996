"""Four BNO055 arm IMUs behind a TCA9548A multiplexer, read over I2C (smbus2): the drone's
arm-angle source.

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

The angle
---------
The bend maths are :mod:`snamd.arm_bend`'s. The result is wrapped to (-pi, pi]; within
``neutral +- arm_range_deg`` it is passed on, up to ``clamp_margin_deg`` beyond the
mechanical stop it is clamped to the stop (IMU mounting flex and noise), and further out it
is implausible for a spring arm: that arm is None. The body attitude is interpolated (nlerp)
to the arm sample's time between the last two :meth:`Bno055ArmSource.latest` calls
(extrapolated back by at most one interval), so a vehicle yawing at 2 rad/s does not read a
5-10 ms old arm sample as a 0.6-1.1 deg bend.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Sequence
from typing import Any

from .arm_bend import arm_angle_rad, heading_offset_rad
from .frames import quat_nlerp_tuple, quat_unit_tuple, wrap_pi_closed
from .imu_arms import (
    ArmEventLog,
    ArmHealth,
    ArmsConfig,
    ArmSourceError,
    ArmStatus,
    CalibStatus,
    Quat,
    oserror_text,
)
from .types import ArmAngles, MissionEvent

log = logging.getLogger(__name__)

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



class Bno055ArmSource(ArmEventLog):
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
        self._events: deque[MissionEvent] = deque(maxlen=1000)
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
                                 f"{bus_path} ({oserror_text(e)}); check wiring or "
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
                log.warning("arms: closing the I2C bus: %s", oserror_text(e))
            self._bus = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                wake = self.step()
            except Exception as e:  # the worker must not die silently; keep serving
                log.exception("arm IMU worker")
                self._fault(f"arm IMU worker: unexpected {type(e).__name__}: {e}; continuing")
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
            msg = f"I/O error: {oserror_text(e)}" if isinstance(e, OSError) else str(e)
            self._selected = None
            arm.init_gen = None
            arm.state, arm.wake_s = "backoff", self._mono() + self.cfg.reinit_backoff_s
            with self._lock:
                arm.last_error = msg
            if msg != arm.last_init_error:
                arm.last_init_error = msg
                self._fault(f"{arm.label}: initialisation failed: {msg}; retrying every "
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
                last = f"no answer ({oserror_text(e)})"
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
                err = f"I/O error: {oserror_text(e)}" if isinstance(e, OSError) else str(e)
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
            self._fault(f"{arm.label}: stale after {n} failed reads: {err}; the wrench "
                        "estimator degrades to odometry-only for it; re-initialising every "
                        f"{self.cfg.reinit_backoff_s:g} s")

    def _read_calib(self, arm: _Arm) -> None:
        try:
            b = self._xfer(arm, lambda: self._bus.read_i2c_block_data(
                arm.address, REG_CALIB_STAT, 1))
        except OSError as e:
            with self._lock:
                arm.total_failures += 1
                arm.last_error = f"CALIB_STAT read: {oserror_text(e)}"
            return
        with self._lock:
            arm.calib = CalibStatus.from_byte(b[0])

    def _update_any_ok(self) -> None:
        n_ok = sum(a.ok for a in self.arms)
        if self._any_ok_before and n_ok == 0:
            self._degraded = True
            self._fault("all arm IMUs stale: the wrench estimator runs on odometry only")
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
        return quat_nlerp_tuple(prev[1], q_now, u)

    def latest(self, body_q_wb: Quat | None, now_s: float) -> ArmAngles | None:
        """Newest angles (no I/O: a lock, a copy and a few quaternion products)."""
        qb = quat_unit_tuple(body_q_wb)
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
                    self._fault(f"{arm.label}: no sample for {now_s - t_s:.2f} s (I2C worker "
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
                    self._fault(f"{arm.label}: implausible angle {math.degrees(d):+.1f} deg "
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


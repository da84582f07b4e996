"""Register-level fakes of the arm IMU bus: BNO055, TCA9548A and an smbus2-like bus.

They follow the datasheets closely enough to catch a driver that gets the protocol wrong:

* :class:`FakeBNO055` (BST-BNO055-DS000): page-0 register map with the IDs (CHIP_ID 0xA0,
  ACC 0xFB, MAG 0x32, GYR 0x0F, firmware 0x0311), OPR_MODE transitions that take 19 ms into
  CONFIG and 7 ms out of it (an access inside that window is a protocol violation: reads
  return 0xFF garbage, writes are lost, both are recorded in ``violations``), configuration
  registers writable in CONFIG mode only, SYS_TRIGGER reset (bit 5) and power-on making the
  chip NACK (OSError 121) for ~650 ms, quaternion registers fed from :meth:`set_attitude`
  (int16 LE, 2^14 per unit; zero until a fusion mode runs), CALIB_STAT settable.
* :class:`FakeTCA9548A`: channel mask written with a single byte; routes to the devices of
  the enabled channels; the same address on two enabled channels is bus contention.
* :class:`FakeSMBus`: the smbus2.SMBus subset the driver uses, with fault injection (NACKs,
  all-zero or garbage reads, latency) and an I/O counter.

Time comes from a :class:`FakeClock` so nothing sleeps for real.
"""

from __future__ import annotations

import errno
import random
import struct
import threading
from collections.abc import Sequence

T_POR_S = 0.65
T_TO_CONFIG_S = 0.019
T_FROM_CONFIG_S = 0.007

CONFIG_ONLY_REGS = {0x3B, 0x3E, 0x40, 0x41, 0x42}   # UNIT_SEL, PWR_MODE, TEMP_SRC, AXIS_MAP*
FUSION_MODES = {0x08, 0x09, 0x0A, 0x0B, 0x0C}


def nack() -> OSError:
    return OSError(errno.EREMOTEIO, "Remote I/O error")


class FakeClock:
    """A settable monotonic clock; ``sleep`` advances it."""

    def __init__(self, t0: float = 100.0) -> None:
        self.t = t0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.t

    def advance(self, dt: float) -> None:
        with self._lock:
            self.t += dt

    sleep = advance


class FakeBNO055:
    def __init__(self, clock: FakeClock, *, chip_id: int = 0xA0, booted: bool = True) -> None:
        self.clock = clock
        self.chip_id = chip_id
        self.attitude = (1.0, 0.0, 0.0, 0.0)
        self.calib_byte = 0x00
        self.violations: list[str] = []
        self.writes: list[tuple[int, int]] = []      # (reg, value) accepted, in order
        self.resets = 0
        self.vanished = False
        self._power_on_reset(booted)

    # ------------------------------------------------------------ state

    def _power_on_reset(self, booted: bool) -> None:
        self.regs = bytearray(0x80)
        r = self.regs
        r[0x00], r[0x01], r[0x02], r[0x03] = self.chip_id, 0xFB, 0x32, 0x0F
        r[0x04], r[0x05], r[0x06] = 0x11, 0x03, 0x15
        r[0x3B] = 0x80
        r[0x3D] = 0x00
        self.mode = 0x00
        self.busy_until = -1.0
        self.unresponsive_until = -1.0 if booted else self.clock() + T_POR_S

    def power_cycle(self) -> None:
        """Brown-out: back to power-on defaults (CONFIG mode), unresponsive while booting."""
        self._power_on_reset(booted=False)

    def set_attitude(self, q: Sequence[float]) -> None:
        self.attitude = tuple(float(c) for c in q)

    def set_calib(self, sys: int, gyr: int, acc: int, mag: int) -> None:
        self.calib_byte = (sys << 6) | (gyr << 4) | (acc << 2) | mag

    @staticmethod
    def quat_bytes(q: Sequence[float]) -> list[int]:
        vals = [max(-32768, min(32767, round(c * 16384))) for c in q]
        return list(struct.pack("<4h", *vals))

    # ------------------------------------------------------------ bus side

    def _check_alive(self) -> None:
        if self.vanished or self.clock() < self.unresponsive_until:
            raise nack()

    def read(self, reg: int, n: int) -> list[int]:
        self._check_alive()
        now = self.clock()
        if now < self.busy_until:
            self.violations.append(f"read {reg:#04x} during a mode transition")
            return [0xFF] * n
        out = []
        for k in range(n):
            a = reg + k
            if 0x20 <= a <= 0x27:
                if self.mode in FUSION_MODES:
                    out.append(self.quat_bytes(self.attitude)[a - 0x20])
                else:
                    out.append(0)
            elif a == 0x35:
                out.append(self.calib_byte if self.mode in FUSION_MODES else 0)
            elif a == 0x3D:
                out.append(self.mode)
            else:
                out.append(self.regs[a & 0x7F])
        return out

    def write(self, reg: int, val: int) -> None:
        self._check_alive()
        now = self.clock()
        if now < self.busy_until:
            self.violations.append(f"write {reg:#04x}={val:#04x} during a mode transition")
            return
        if reg in CONFIG_ONLY_REGS and self.mode != 0x00:
            self.violations.append(f"write {reg:#04x} outside CONFIG mode")
            return
        self.writes.append((reg, val))
        if reg == 0x3F:
            if val & 0x20:
                self.resets += 1
                self._power_on_reset(booted=False)
            return
        if reg == 0x3D:
            new = val & 0x0F
            if new != self.mode:
                self.busy_until = now + (T_TO_CONFIG_S if new == 0 else T_FROM_CONFIG_S)
            self.mode = new
            return
        if reg in (0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06) or 0x08 <= reg <= 0x35:
            self.violations.append(f"write to read-only register {reg:#04x}")
            return
        self.regs[reg] = val & 0xFF


class FakeTCA9548A:
    address = 0x70

    def __init__(self) -> None:
        self.channels: dict[int, dict[int, FakeBNO055]] = {ch: {} for ch in range(8)}
        self.mask = 0
        self.selects = 0

    def attach(self, channel: int, address: int, dev: FakeBNO055) -> None:
        self.channels[channel][address] = dev

    def write_control(self, val: int) -> None:
        self.mask = val & 0xFF
        self.selects += 1

    def route(self, address: int) -> FakeBNO055:
        devs = [self.channels[ch][address] for ch in range(8)
                if self.mask & (1 << ch) and address in self.channels[ch]]
        if not devs:
            raise nack()
        if len(devs) > 1:
            raise OSError(errno.EIO, "bus contention: same address on two enabled channels")
        return devs[0]


class FakeSMBus:
    """smbus2.SMBus subset with fault injection. Thread-safe (the driver uses a worker)."""

    def __init__(self, mux: FakeTCA9548A, clock: FakeClock, *, latency_s: float = 0.0,
                 seed: int = 0) -> None:
        self.mux = mux
        self.clock = clock
        self.latency_s = latency_s
        self.rng = random.Random(seed)
        self.io_count = 0
        self.log: list[tuple[str, int, int, int]] = []   # (op, addr, reg, value/len)
        self.closed = False
        self._lock = threading.RLock()
        self._nack_next: dict[int | None, int] = {}
        self._zeros_next = 0
        self._garbage_next = 0
        self.mux_dead = False

    # ------------------------------------------------------------ fault injection

    def nack_next(self, n: int, address: int | None = None) -> None:
        """The next ``n`` transactions (to ``address``, or any) are NACKed."""
        self._nack_next[address] = self._nack_next.get(address, 0) + n

    def zeros_next(self, n: int) -> None:
        """The next ``n`` block reads return all zeros (the Pi's stretching symptom)."""
        self._zeros_next += n

    def garbage_next(self, n: int) -> None:
        """The next ``n`` block reads return random bytes."""
        self._garbage_next += n

    def _fault(self, address: int) -> None:
        for key in (address, None):
            if self._nack_next.get(key, 0) > 0:
                self._nack_next[key] -= 1
                raise nack()

    def _begin(self, op: str, address: int, reg: int, val: int) -> None:
        if self.closed:
            raise OSError(errno.EBADF, "bus closed")
        self.io_count += 1
        self.log.append((op, address, reg, val))
        if self.latency_s:
            self.clock.advance(self.latency_s)
        self._fault(address)

    # ------------------------------------------------------------ smbus2 API

    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None:
        with self._lock:
            self._begin("write_byte", i2c_addr, -1, value)
            if i2c_addr != self.mux.address or self.mux_dead:
                raise nack()
            self.mux.write_control(value)

    def write_byte_data(self, i2c_addr: int, register: int, value: int,
                        force: bool | None = None) -> None:
        with self._lock:
            self._begin("write_byte_data", i2c_addr, register, value)
            self.mux.route(i2c_addr).write(register, value)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int,
                            force: bool | None = None) -> list[int]:
        with self._lock:
            self._begin("read_i2c_block_data", i2c_addr, register, length)
            data = self.mux.route(i2c_addr).read(register, length)
            if self._zeros_next > 0:
                self._zeros_next -= 1
                return [0] * length
            if self._garbage_next > 0:
                self._garbage_next -= 1
                return [self.rng.randrange(256) for _ in range(length)]
            return data

    def close(self) -> None:
        self.closed = True


def make_rig(clock: FakeClock, *, channels: Sequence[int] = (0, 1, 2, 3),
             addresses: Sequence[int] = (0x28, 0x28, 0x28, 0x28), latency_s: float = 0.0,
             booted: bool = True) -> tuple[FakeSMBus, list[FakeBNO055]]:
    """A bus with a mux and one BNO055 per (channel, address)."""
    mux = FakeTCA9548A()
    sensors = []
    for ch, addr in zip(channels, addresses, strict=True):
        dev = FakeBNO055(clock, booted=booted)
        mux.attach(ch, addr, dev)
        sensors.append(dev)
    return FakeSMBus(mux, clock, latency_s=latency_s), sensors

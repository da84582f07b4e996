"""Arm-angle sources: the interface, its configuration and what both sources share.

Two sources implement :class:`ArmSource`: four BNO055 arm IMUs behind a TCA9548A on the
drone (:mod:`snamd.bno055`, the bend maths in :mod:`snamd.arm_bend`) and the simulator's
UDP feed (:mod:`snamd.udp_arms`, its packet in :mod:`snamd.arm_packet`). In both a worker
thread does the I/O and :meth:`ArmSource.latest` only combines the newest samples (cheap,
non-blocking, called from the daemon's 50 Hz loop). The angle is the arm's rotation about
the body z axis, CCW positive, radians, relative to the body and NOT minus neutral (the
core subtracts ``vehicle.arm_neutral_deg``).
"""

from __future__ import annotations

import errno
import logging
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from .config import ConfigError, build_dataclass, choice, num, seq
from .types import ArmAngles, EventKind, MissionEvent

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
    def drain_events(self) -> list[MissionEvent]: ...
    def close(self) -> None: ...


class ArmEventLog:
    """One-line, log-worthy events for ``drain_events`` (the daemon logs them), kept the
    same way by both arm sources, each a :class:`~snamd.types.MissionEvent` whose kind says
    whether it reports a fault (``ARMS_FAULT``: stale, failed, implausible, malformed) or
    not (``ARMS``: started, back, recovered). Needs ``_lock``, ``_events`` (a deque) and
    ``_reported``."""

    _lock: threading.Lock
    _events: deque[MissionEvent]
    _reported: set[str]

    def _event(self, msg: str, kind: EventKind = EventKind.ARMS) -> None:
        log.info("%s", msg)
        with self._lock:
            self._events.append(MissionEvent(kind, msg))

    def _fault(self, msg: str) -> None:
        self._event(msg, EventKind.ARMS_FAULT)

    def _fault_once(self, key: str, msg: str) -> None:
        if key not in self._reported:
            self._reported.add(key)
            self._fault(msg)

    def drain_events(self) -> list[MissionEvent]:
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out


def oserror_text(e: OSError) -> str:
    """An I/O error in one line (EREMOTEIO, the BNO055's NACK, by name)."""
    if e.errno == errno.EREMOTEIO:
        return "NACK (errno 121, EREMOTEIO)"
    if e.errno is not None:
        return f"errno {e.errno} ({e.strerror or errno.errorcode.get(e.errno, '?')})"
    return str(e) or type(e).__name__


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
    # the sources import this module (the interface), so they are imported here
    if cfg.source == "udp":
        from .udp_arms import UdpArmSource
        return UdpArmSource(cfg, n_arms)
    from .bno055 import Bno055ArmSource
    return Bno055ArmSource(cfg, n_arms, bus_factory=bus_factory, neutral_deg=neutral_deg,
                           range_deg=range_deg)

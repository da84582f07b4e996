"""The simulator's arm-angle feed: one UDP datagram per arm-IMU sample.

On the drone the four BNO055 arm IMUs sit on I2C; in simulation the sim autopilot
(:mod:`sim_bridge.mavlink_autopilot`) sends each sample of
:meth:`sim_bridge.sensors.Sensors.arm_angles` to the daemon over UDP instead. The encoder
and the decoder live here together so both ends share one definition; the daemon's
receiver (``snamd/imu_arms.py``) implements the same format.

Packet format (version 1), little-endian, 36 bytes, ``struct.Struct("<4sHHId4f")``:

=======  ==========  =========================================================
offset   type        field
=======  ==========  =========================================================
0        4 bytes     magic ``b"SNAR"``
4        uint16      version = 1
6        uint16      n_arms = 4
8        uint32      seq, +1 per packet, wraps at 2**32 (lets the receiver count losses)
12       float64     t_s: the sender's sim time of the sample, seconds
20       4 x float32 arm angle relative to the body, radians, CCW positive (the raw
                     reading: true bend + neutral + bias + noise, NOT minus neutral);
                     NaN = that arm's sample is missing/stale
=======  ==========  =========================================================

A datagram of any other length, magic, version or arm count, or with a non-finite
``t_s`` or an infinite angle, is rejected by :func:`decode_arm_packet` with a
:class:`ValueError` naming why.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

MAGIC = b"SNAR"
VERSION = 1
N_ARMS = 4
PACKET = struct.Struct("<4sHHId4f")
PACKET_SIZE = PACKET.size  # 36
SEQ_MOD = 1 << 32


@dataclass(frozen=True)
class ArmPacket:
    """One decoded sample; ``angle_rad`` entries are None where the sender sent NaN."""

    seq: int
    t_s: float
    angle_rad: tuple[float | None, ...]


def encode_arm_packet(seq: int, t_s: float, angle_rad: Sequence[float | None]) -> bytes:
    """The 36-byte datagram for one sample; None (or NaN) marks a missing arm.

    ``seq`` is taken modulo 2**32 so a caller may simply count up.
    """
    if len(angle_rad) != N_ARMS:
        raise ValueError(f"expected {N_ARMS} arm angles, got {len(angle_rad)}")
    if not math.isfinite(t_s):
        raise ValueError(f"t_s must be finite, got {t_s!r}")
    vals = [math.nan if a is None else float(a) for a in angle_rad]
    return PACKET.pack(MAGIC, VERSION, N_ARMS, int(seq) % SEQ_MOD, float(t_s), *vals)


def decode_arm_packet(data: bytes) -> ArmPacket:
    """Parse one datagram; ValueError (one line, saying why) for anything malformed."""
    if len(data) != PACKET_SIZE:
        raise ValueError(f"arm packet: expected {PACKET_SIZE} bytes, got {len(data)}")
    magic, version, n_arms, seq, t_s, *angles = PACKET.unpack(data)
    if magic != MAGIC:
        raise ValueError(f"arm packet: bad magic {magic!r} (expected {MAGIC!r})")
    if version != VERSION:
        raise ValueError(f"arm packet: unsupported version {version} (expected {VERSION})")
    if n_arms != N_ARMS:
        raise ValueError(f"arm packet: n_arms {n_arms} (expected {N_ARMS})")
    if not math.isfinite(t_s):
        raise ValueError(f"arm packet: non-finite t_s {t_s!r}")
    out: list[float | None] = []
    for i, a in enumerate(angles):
        if math.isnan(a):
            out.append(None)
        elif math.isinf(a):
            raise ValueError(f"arm packet: arm {i} angle is infinite")
        else:
            out.append(float(a))
    return ArmPacket(seq=int(seq), t_s=float(t_s), angle_rad=tuple(out))

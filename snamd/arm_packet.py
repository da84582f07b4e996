"""The arm-angle feed's datagram: one UDP packet per arm-IMU sample, simulator -> daemon.

On the drone the four BNO055 arm IMUs sit on I2C; in simulation the sim autopilot sends each
sample of the simulated arm IMUs to the daemon over UDP instead. This is the one definition
of that packet: the sender (``sim_bridge/arm_feed.py``) encodes with it and the daemon's
receiver (:class:`snamd.udp_arms.UdpArmSource`) decodes with it.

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

A datagram of any other length, magic, version or arm count, or with a non-finite ``t_s``
or an infinite angle, is rejected by :func:`decode_arm_packet` with an
:class:`ArmPacketError` (a ValueError) naming why, and its ``kind`` for counting.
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


class ArmPacketError(ValueError):
    """A malformed datagram; ``kind`` (length, magic, version, n_arms, value) groups them."""

    def __init__(self, kind: str, msg: str) -> None:
        super().__init__(msg)
        self.kind = kind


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
    """Parse one datagram; :class:`ArmPacketError` (one line, saying why) if malformed."""
    if len(data) != PACKET_SIZE:
        raise ArmPacketError("length", f"arm packet: expected {PACKET_SIZE} bytes, got "
                             f"{len(data)}")
    magic, version, n_arms, seq, t_s, *angles = PACKET.unpack(data)
    if magic != MAGIC:
        raise ArmPacketError("magic", f"arm packet: bad magic {magic!r} (expected {MAGIC!r})")
    if version != VERSION:
        raise ArmPacketError("version", f"arm packet: unsupported version {version} "
                             f"(expected {VERSION})")
    if n_arms != N_ARMS:
        raise ArmPacketError("n_arms", f"arm packet: n_arms {n_arms} (expected {N_ARMS})")
    if not math.isfinite(t_s):
        raise ArmPacketError("value", f"arm packet: non-finite t_s {t_s!r}")
    out: list[float | None] = []
    for i, a in enumerate(angles):
        if math.isnan(a):
            out.append(None)
        elif math.isinf(a):
            raise ArmPacketError("value", f"arm packet: arm {i} angle is infinite")
        else:
            out.append(float(a))
    return ArmPacket(seq=int(seq), t_s=float(t_s), angle_rad=tuple(out))

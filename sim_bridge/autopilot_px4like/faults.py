"""The fault channel's faults: what the sim autopilot's links and sensors do wrong, when.

Each fault is a sim-time deadline set by a control-channel command (:meth:`Faults.command`,
one text line, see :mod:`sim_bridge.mavlink_autopilot`); the telemetry and the arm feed ask
here what to send:

* ``silence SECONDS [all|mavlink|arms]`` - send nothing on that link (default all); incoming
  MAVLink is still processed.
* ``nan SECONDS`` - NaN position/velocity in LOCAL_POSITION_NED and ODOMETRY (and local
  position reported unhealthy).
* ``freeze SECONDS`` - a hung estimator: the position/attitude streams repeat the estimate
  of the moment of the command, bit for bit, with fresh timestamps (the vehicle flies on).
* ``arm_dead ARM SECONDS`` - NaN for arm ARM (0..3, or ``all``) in the arm feed.
* ``arm_garbage SECONDS`` - every arm-feed datagram malformed (cut short, a bad magic, a
  bad version, an infinite angle in turn).
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable, Sequence
from typing import Any

from ..arm_feed import N_ARMS, encode_arm_packet

log = logging.getLogger("sim_bridge.mavlink_autopilot")

FAULT_COMMANDS = ("silence", "nan", "freeze", "arm_dead", "arm_garbage")


def garble_arm_packet(pkt: bytes, seq: int) -> bytes:
    """A malformed variant of an arm-feed datagram (``arm_garbage``), by ``seq``: cut
    short, a bad magic, an unsupported version, an infinite angle."""
    kind = seq % 4
    if kind == 0:
        return pkt[:-3]
    if kind == 1:
        return b"XXXX" + pkt[4:]
    if kind == 2:
        return pkt[:4] + struct.pack("<H", 99) + pkt[6:]
    return pkt[:20] + struct.pack("<f", math.inf) + pkt[24:]


def _seconds(args: Sequence[str]) -> float:
    if not args:
        raise ValueError("missing SECONDS")
    v = float(args[0])
    if not (math.isfinite(v) and 0.0 <= v <= 3600.0):
        raise ValueError(f"SECONDS {args[0]!r} outside 0..3600")
    return v


class Faults:
    """The active faults (sim-time deadlines)."""

    def __init__(self) -> None:
        self._silent_mav_until = -1.0
        self._silent_arms_until = -1.0
        self._nan_until = -1.0
        self._freeze_until = -1.0
        self._frozen: tuple | None = None          # the odometry being repeated
        self._arm_dead_until = [-1.0] * N_ARMS
        self._arm_garbage_until = -1.0

    # ------------------------------------------------------------------ queries
    def mav_silent(self, t: float) -> bool:
        return t < self._silent_mav_until

    def nan_active(self, t: float) -> bool:
        return t < self._nan_until

    def frozen_odometry(self, t: float) -> tuple | None:
        """The estimate being repeated while ``freeze`` lasts, else None."""
        if t < self._freeze_until and self._frozen is not None:
            return self._frozen
        self._frozen = None
        return None

    def arm_packet(self, seq: int, t: float, angles: Sequence[float | None]) -> bytes | None:
        """The arm-feed datagram to send for one sample, None while the link is silent."""
        if t < self._silent_arms_until:
            return None
        angles = [None if t < self._arm_dead_until[i] else a for i, a in enumerate(angles)]
        pkt = encode_arm_packet(seq, t, angles)
        if t < self._arm_garbage_until:
            pkt = garble_arm_packet(pkt, seq)
        return pkt

    # ------------------------------------------------------------------ the channel
    def command(self, cmd: str, args: list[str], t: float,
                snapshot: Callable[[], Any]) -> str:
        """One fault command (``cmd`` in FAULT_COMMANDS) at sim time ``t``; the reply.
        ``snapshot()`` is the live estimate ``freeze`` repeats. ValueError on bad args."""
        if cmd == "silence":
            dur = _seconds(args)
            which = args[1] if len(args) > 1 else "all"
            if which not in ("all", "mavlink", "arms"):
                return f"error unknown link {which!r} (all, mavlink, arms)"
            if which in ("all", "mavlink"):
                self._silent_mav_until = t + dur
            if which in ("all", "arms"):
                self._silent_arms_until = t + dur
            log.warning("fault: silence %s for %.2f s sim (from %.2f)", which, dur, t)
            return f"ok silence {which} until {t + dur:.3f}"
        if cmd == "nan":
            dur = _seconds(args)
            self._nan_until = t + dur
            log.warning("fault: NaN odometry for %.2f s sim (from %.2f)", dur, t)
            return f"ok nan until {t + dur:.3f}"
        if cmd == "freeze":
            dur = _seconds(args)
            self._frozen = snapshot()
            self._freeze_until = t + dur
            log.warning("fault: frozen odometry for %.2f s sim (from %.2f)", dur, t)
            return f"ok freeze until {t + dur:.3f}"
        if cmd == "arm_dead":
            if len(args) != 2:
                raise ValueError("expected ARM (0..3 or all) and SECONDS")
            which = args[0]
            if which == "all":
                arms = list(range(N_ARMS))
            elif which.isdigit() and int(which) < N_ARMS:
                arms = [int(which)]
            else:
                raise ValueError(f"ARM {which!r} is not 0..{N_ARMS - 1} or all")
            dur = _seconds(args[1:])
            for i in arms:
                self._arm_dead_until[i] = t + dur
            log.warning("fault: arm %s dead (NaN) for %.2f s sim (from %.2f)", which, dur, t)
            return f"ok arm_dead {which} until {t + dur:.3f}"
        if cmd == "arm_garbage":
            dur = _seconds(args)
            self._arm_garbage_until = t + dur
            log.warning("fault: malformed arm packets for %.2f s sim (from %.2f)", dur, t)
            return f"ok arm_garbage until {t + dur:.3f}"
        raise ValueError(f"not a fault command: {cmd!r}")

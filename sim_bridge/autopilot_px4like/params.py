"""The PX4 parameters the sim autopilot answers, and PX4's byte-wise value encoding.

PARAM_VALUE / PARAM_SET carry every value in a float field; PX4 puts an INT32's four
bytes there as they are (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
:class:`ParamServer` answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

REAL32, INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32

# name -> (MAV_PARAM_TYPE, default), PX4 1.15's defaults where they matter
PARAMS: dict[str, tuple[int, float]] = {
    "MIS_TAKEOFF_ALT": (REAL32, 0.7),      # replaced by --takeoff-alt
    "COM_OF_LOSS_T": (REAL32, 1.0),        # offboard loss after this long without setpoints
    "COM_OBL_RC_ACT": (INT32, 0),          # then: 0 Position, 1 Altitude, 2 Manual,
                                           # 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm
    "COM_FAIL_ACT_T": (REAL32, 5.0),       # hold this long before a failsafe's action
    "COM_DISARM_PRFLT": (REAL32, 10.0),    # <= 0 disables
    "COM_DISARM_LAND": (REAL32, 2.0),
    "MPC_TKO_SPEED": (REAL32, 0.5),
    "MPC_LAND_SPEED": (REAL32, 0.5),
    "MPC_Z_VEL_MAX_UP": (REAL32, 0.5),
    "MPC_Z_VEL_MAX_DN": (REAL32, 0.5),
    "NAV_DLL_ACT": (INT32, 0),
}
NAMES = list(PARAMS)

log = logging.getLogger("sim_bridge.mavlink_autopilot")


def defaults() -> dict[str, float]:
    return {k: float(v) for k, (_, v) in PARAMS.items()}


def to_wire(name: str, value: float) -> float:
    """The PARAM_VALUE.param_value of ``name`` = ``value``."""
    if PARAMS[name][0] == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def from_wire(name: str, wire: float) -> float:
    """The value a PARAM_SET.param_value for ``name`` means."""
    if PARAMS[name][0] == INT32:
        return float(struct.unpack("<i", struct.pack("<f", float(wire)))[0])
    return float(wire)


def param_id(raw: bytes | str) -> str:
    """A PARAM_* message's ``param_id`` as text (NUL-padded to 16 on the wire)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0].strip()


class ParamServer:
    """The parameter protocol over ``values`` (name -> value, changed by PARAM_SET)."""

    def __init__(self, values: dict[str, float], send: Callable[[Any], None], mav: Any):
        self.values = values
        self._send = send
        self._mav = mav

    def send_value(self, name: str) -> None:
        self._send(self._mav.param_value_encode(
            name.encode("ascii"), to_wire(name, self.values[name]), PARAMS[name][0],
            len(NAMES), NAMES.index(name)))

    def on_request_list(self) -> None:
        for name in NAMES:
            self.send_value(name)

    def on_request_read(self, m: Any) -> None:
        if m.param_index >= 0:
            if m.param_index < len(NAMES):
                self.send_value(NAMES[m.param_index])
            return
        pid = param_id(m.param_id)
        if pid in self.values:
            self.send_value(pid)
        else:
            log.debug("PARAM_REQUEST_READ of unknown %r ignored", pid)

    def on_set(self, m: Any) -> None:
        pid = param_id(m.param_id)
        if pid not in self.values:
            log.info("PARAM_SET of unknown %r ignored", pid)
            return
        v = from_wire(pid, m.param_value)
        if not math.isfinite(v):
            log.warning("PARAM_SET %s to a non-finite value ignored", pid)
        else:
            self.values[pid] = v
            log.info("param %s = %g", pid, v)
        self.send_value(pid)

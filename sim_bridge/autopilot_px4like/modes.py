"""PX4's flight modes as MAVLink carries them: one codec for the sim autopilot and the tests.

PX4 puts its mode in HEARTBEAT.custom_mode as ``main_mode << 16 | sub_mode << 24``
(``px4_custom_mode.h``); a mode here is the pair ``(main, sub)``, sub 0 outside AUTO.
The base-mode flags PX4 sets beside it are :func:`base_mode`.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO = 1, 2, 3, 4
MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 5, 6, 7
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER = 1, 2, 3
SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 4, 5, 6

_MAIN_NAMES = {MAIN_MANUAL: "MANUAL", MAIN_ALTCTL: "ALTCTL", MAIN_POSCTL: "POSCTL",
               MAIN_AUTO: "AUTO", MAIN_ACRO: "ACRO", MAIN_OFFBOARD: "OFFBOARD",
               MAIN_STABILIZED: "STABILIZED"}
_AUTO_SUB_NAMES = {SUB_AUTO_READY: "READY", SUB_AUTO_TAKEOFF: "TAKEOFF",
                   SUB_AUTO_LOITER: "LOITER", SUB_AUTO_MISSION: "MISSION",
                   SUB_AUTO_RTL: "RTL", SUB_AUTO_LAND: "LAND"}

Mode = tuple[int, int]

MODE_HOLD: Mode = (MAIN_AUTO, SUB_AUTO_LOITER)
MODE_TAKEOFF: Mode = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
MODE_LAND: Mode = (MAIN_AUTO, SUB_AUTO_LAND)
MODE_OFFBOARD: Mode = (MAIN_OFFBOARD, 0)
MODE_POSCTL: Mode = (MAIN_POSCTL, 0)
MODE_ALTCTL: Mode = (MAIN_ALTCTL, 0)
MODE_MANUAL: Mode = (MAIN_MANUAL, 0)

# the modes a pilot flies with sticks: without RC input PX4 does not stay in them
MANUAL_CONTROL_MAINS = frozenset({MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO,
                                  MAIN_STABILIZED})

# pilot mode names accepted on the sim autopilot's control channel
PILOT_MODES: dict[str, Mode] = {
    "posctl": MODE_POSCTL, "position": MODE_POSCTL, "altctl": MODE_ALTCTL,
    "manual": MODE_MANUAL, "stabilized": (MAIN_STABILIZED, 0), "acro": (MAIN_ACRO, 0),
    "hold": MODE_HOLD, "loiter": MODE_HOLD, "land": MODE_LAND}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 main/sub mode (px4_custom_mode union)."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def decode_px4_custom_mode(custom_mode: int) -> Mode:
    """(main_mode, sub_mode) from HEARTBEAT.custom_mode."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_mode_name(main_mode: int, sub_mode: int = 0) -> str:
    """'OFFBOARD', 'AUTO.LOITER', ... for logs and status."""
    name = _MAIN_NAMES.get(main_mode, f"MAIN{main_mode}")
    if main_mode == MAIN_AUTO:
        return f"{name}.{_AUTO_SUB_NAMES.get(sub_mode, str(sub_mode))}"
    return name


def base_mode(main_mode: int, armed: bool) -> int:
    """HEARTBEAT.base_mode PX4 sends beside ``custom_mode``."""
    m = mavlink
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= m.MAV_MODE_FLAG_SAFETY_ARMED
    if main_mode in (MAIN_AUTO, MAIN_OFFBOARD):
        base |= m.MAV_MODE_FLAG_AUTO_ENABLED | m.MAV_MODE_FLAG_GUIDED_ENABLED
    if main_mode in (MAIN_POSCTL, MAIN_ALTCTL, MAIN_AUTO, MAIN_OFFBOARD):
        base |= m.MAV_MODE_FLAG_STABILIZE_ENABLED
    return base

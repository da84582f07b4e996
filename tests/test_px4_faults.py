"""The PX4 fault benchmark's pure pieces (benchmarks/px4_faults.py), no PX4 run: PX4's mode
from a heartbeat, the mode changes, the ports and parameters read from PX4's text. The
tilt fault's knock on the HIL body is tests/test_mujoco_body.py's."""

from __future__ import annotations

from benchmarks.px4_faults import (
    FAULTS,
    onboard_port,
    param_value,
    plain,
    px4_mode,
    transitions,
)


def _cm(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def test_px4_custom_mode_names_the_modes_the_daemon_meets():
    assert px4_mode(_cm(6)) == "OFFBOARD"
    assert px4_mode(_cm(3)) == "POSCTL"
    assert px4_mode(_cm(4, 3)) == "AUTO.LOITER" and plain("AUTO.LOITER") == "Hold"
    assert px4_mode(_cm(4, 6)) == "AUTO.LAND" and plain("AUTO.LAND") == "Land"
    assert px4_mode(_cm(9)) == "MAIN9"


def test_transitions_keep_the_first_heartbeat_of_each_change():
    s = [(0.0, _cm(6), True), (0.02, _cm(6), True), (0.04, _cm(4, 3), True),
         (0.06, _cm(4, 3), True), (0.08, _cm(4, 3), False)]
    assert transitions(s) == [(0.0, "OFFBOARD", True), (0.04, "AUTO.LOITER", True),
                              (0.08, "AUTO.LOITER", False)]


def test_the_onboard_port_and_parameters_are_read_from_px4s_text():
    log = ["INFO  [mavlink] mode: Normal, data rate: 4000000 B/s on udp port 18571 remote "
           "port 14550",
           "INFO  [mavlink] mode: Onboard, data rate: 4000000 B/s on udp port 14581 remote "
           "port 14541",
           "INFO  [mavlink] mode: Onboard, data rate: 4000 B/s on udp port 14281 remote "
           "port 14031"]
    assert onboard_port(log, 14541) == 14581
    assert onboard_port(log, 14542) is None
    shown = "Symbols: x = used, + = saved, * = unsaved\nx + COM_OF_LOSS_T [123,456] : 1.0000\n"
    assert param_value(shown, "COM_OF_LOSS_T") == "1.0000"
    assert param_value(shown, "COM_OBL_RC_ACT") is None


def test_every_fault_of_the_table_is_there():
    assert set(FAULTS) >= {"sigkill", "sigterm", "takeover", "link_loss", "stale_odometry",
                           "tilt"}

"""Faults 4 and 6 end to end: frozen odometry and a silent MAVLink link mid-mission.

Both must end in Hold from the daemon (PX4 -> AUTO.LOITER in the autopilot's log) soon
after the fault, with the map complete on disk. NaN odometry (fault 5) is in
test_e2e_daemon.py; benchmarks/faults.py measures its latency.
"""

from __future__ import annotations

import pytest

from . import scenarios as S

LATENCY_BOUND_S = 1.5    # wall seconds from the injection; generous for a loaded machine


@pytest.fixture(scope="module")
def frozen(tmp_path_factory):
    return S.odometry_fault(tmp_path_factory.mktemp("odom") / "frozen", "odometry frozen",
                            "freeze 6", r"odometry frozen for more than")


@pytest.fixture(scope="module")
def silent(tmp_path_factory):
    return S.odometry_fault(tmp_path_factory.mktemp("odom") / "silent", "MAVLink silent 3 s",
                            "silence 9 mavlink", r"odometry stale for more than")


@pytest.mark.parametrize("name", ["frozen", "silent"])
def test_hold_soon_after_the_fault_with_the_map_intact(request, name):
    o: S.FaultOutcome = request.getfixturevalue(name)
    assert o.rc == 0, "\n".join(o.daemon_lines[-30:])
    assert o.metrics["end_reason"] == "fault" and o.metrics["end_action"] == "hold"
    assert o.t_daemon_reaction is not None and o.t_autopilot_reaction is not None
    assert 0.0 < o.daemon_latency_s < LATENCY_BOUND_S
    assert 0.0 < o.autopilot_latency_s < LATENCY_BOUND_S
    assert o.points_durable == o.points_core    # every point the core made is on disk
    assert o.count(r"Traceback") == 0


def test_frozen_odometry_says_frozen_once(frozen):
    assert "odometry frozen for more than" in frozen.metrics["end"]
    assert frozen.count(r"ERROR .*odometry frozen") == 1
    assert frozen.count(r"odometry (stale|non-finite)") == 0
    # the vehicle held where it was: no setpoint after the Hold moved it out of LOITER
    after_fault = frozen.autopilot_log.split("fault: frozen odometry")[1]
    assert "OFFBOARD -> AUTO.LOITER (commanded)" in after_fault
    assert "-> OFFBOARD" not in after_fault


def test_silent_link_is_stale_not_frozen(silent):
    assert "odometry stale for more than" in silent.metrics["end"]
    assert silent.count(r"odometry frozen") == 0

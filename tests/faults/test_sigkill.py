"""Fault 8 end to end: the daemon is killed with SIGKILL mid-mission.

Nothing of the daemon runs after the kill (MAVSDK dies with the process, so its setpoint
re-send stops too): the autopilot's own offboard-loss failsafe (COM_OF_LOSS_T, then
COM_OBL_RC_ACT 0: Position mode, as PX4 1.15) must hold the vehicle, and the files the
daemon streamed must be valid: map.ply a prefix of what the core produced (a replay of
the recording, ``final_flush=False``), losing at most the last flush interval (1 s) of
points.
"""

from __future__ import annotations

import pytest

from . import scenarios as S


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    return S.sigkill(tmp_path_factory.mktemp("kill") / "run")


def test_autopilot_failsafe_holds_after_the_kill(killed):
    assert killed.rc == -9
    assert "OFFBOARD -> POSCTL (offboard loss)" in killed.autopilot_log
    # COM_OF_LOSS_T is 1 s of sim time (0.33 s wall at 3x) after the last setpoint
    assert 0.0 < killed.autopilot_latency_s < 1.5
    assert "offboard setpoints lost" in killed.autopilot_log


def test_map_and_recording_valid_and_at_most_the_last_second_lost(killed):
    x = killed.extra
    assert x["recording_truncated"]                     # no footer: killed mid-write
    assert killed.points_core >= killed.points_durable >= 0
    assert x["ply_prefix_of_replay"]                    # the ply is what the core mapped
    # the recording commits every 0.5 s, the map every 1 s (wall)
    assert 0.0 <= x["recording_lost_wall_s"] < 1.0
    assert 0.0 <= x["ply_lost_wall_s"] < 1.5
    assert x["trajectory_last_t_s"] is not None
    assert x["killed_at_t_s"] - x["trajectory_last_t_s"] < 1.5 * S.SPEED

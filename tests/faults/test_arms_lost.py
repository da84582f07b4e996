"""Faults 1 and 2 end to end: arm IMUs lost mid-mission (daemon process + sim autopilot).

One arm dead (NaN in the arm feed) and the whole arm feed lost (all four): the mission goes
on with the wrench estimated from odometry where the arms are missing, the map keeps
growing after the fault, and every point the core produced is durable in map.ply.
"""

from __future__ import annotations

import pytest

from . import scenarios as S

ONE_ARM_WARNING = r"WARNING +snamd\.daemon: arm sensors: .*arm 2\b"
FEED_WARNING = r"WARNING +snamd\.daemon: arm sensors: arm feed: no packet"


@pytest.fixture(scope="module")
def one_arm(tmp_path_factory):
    return S.arm_fault(tmp_path_factory.mktemp("arm") / "one", "one arm IMU dead",
                       "arm_dead 2 3600", ONE_ARM_WARNING)


@pytest.fixture(scope="module")
def feed_lost(tmp_path_factory):
    return S.arm_fault(tmp_path_factory.mktemp("arm") / "feed", "all four arm IMUs dead",
                       "silence 3600 arms", FEED_WARNING)


def _flew_on_and_kept_the_map(o: S.FaultOutcome) -> None:
    assert o.rc == 0, "\n".join(o.daemon_lines[-30:])
    assert o.metrics["end_reason"] in ("max_time", "loop_closed"), o.metrics["end"]
    assert o.metrics["end_action"] == "hold"
    assert o.count(r"Traceback") == 0
    assert o.extra["points_after_fault"] > 0          # the map kept coming after the fault
    assert o.points_durable == o.points_core > 0      # and all of it is in map.ply


def test_one_arm_dead_the_flight_continues_and_the_map_is_made(one_arm):
    _flew_on_and_kept_the_map(one_arm)


def test_one_arm_dead_is_one_clear_warning(one_arm):
    assert one_arm.count(ONE_ARM_WARNING) == 1


def test_arm_feed_lost_rigid_drone_mode_keeps_mapping(feed_lost):
    _flew_on_and_kept_the_map(feed_lost)


def test_arm_feed_lost_is_one_warning_soon_after(feed_lost):
    assert feed_lost.count(FEED_WARNING) == 1
    assert feed_lost.count(r"arm feed: back") == 0
    # stale_after_s (0.2 s) after the last packet, plus a tick; generous bound
    assert 0.0 < feed_lost.daemon_latency_s < 1.5

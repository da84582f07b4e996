"""Fault 7 end to end: the disk fills while the daemon writes the map and the recording.

The daemon's mission folder is on a small tmpfs (``mount -t tmpfs``, root only: skipped
otherwise). Once a mission file cannot be written the daemon holds the vehicle; what is
on disk stays readable (map.ply with the points up to the failure, the recording to its
last complete chunk), each error is one line, and the daemon exits 0.
"""

from __future__ import annotations

import pytest

from . import scenarios as S

HOLD = r"Hold \(the files are valid up to the failure\)"


@pytest.fixture(scope="module")
def _mounts():
    made = []
    yield made
    for d in made:
        S.umount(d)


def _mount(mounts: list, size_kib: int):
    d, why = S.tmpfs(size_kib)
    if d is None:
        pytest.skip(f"disk-full fault needs a small filesystem: {why}")
    mounts.append(d)
    return d


@pytest.fixture(scope="module")
def fills_up(tmp_path_factory, _mounts):
    # ~20 KiB of recording and ~6 KiB of trajectory per mission second: full at t ~ 10-15 s
    return S.disk_full(tmp_path_factory.mktemp("full") / "up", _mount(_mounts, 256))


@pytest.fixture(scope="module")
def filled(tmp_path_factory, _mounts):
    return S.disk_full(tmp_path_factory.mktemp("full") / "once", _mount(_mounts, 1024),
                       fill_at_s=10.0)


@pytest.mark.parametrize("name", ["fills_up", "filled"])
def test_disk_full_holds_and_leaves_valid_files(request, name):
    o: S.FaultOutcome = request.getfixturevalue(name)
    assert o.count(HOLD) == 1, "\n".join(o.daemon_lines[-30:])
    assert o.extra["fault_t_s"] < 30.0                 # mid-mission, not the mission's end
    assert "OFFBOARD -> AUTO.LOITER" in o.autopilot_log
    assert 0.0 <= o.autopilot_latency_s < 1.5
    assert o.extra["ply_valid"] and o.points_durable is not None
    assert o.extra["recording_valid"] and o.extra["recording_truncated"]
    assert o.extra["recording_steps"] > 100
    assert o.count(r"ERROR +snamd\.recorder: .*write failed \(ENOSPC") == 1


@pytest.mark.parametrize("name", ["fills_up", "filled"])
def test_disk_full_daemon_exits_0_with_one_line_errors(request, name):
    o: S.FaultOutcome = request.getfixturevalue(name)
    assert o.count(r"Traceback|--- Logging error ---") == 0, "\n".join(o.daemon_lines[-40:])
    assert o.rc == 0


def test_disk_filling_up_keeps_every_point_in_map_ply(fills_up):
    o = fills_up
    if o.metrics:      # metrics.json fits when the recorder's truncation freed enough room
        assert o.metrics["end_reason"] == "fault" and o.metrics["end_action"] == "hold"
        assert "ENOSPC" in o.metrics["end"]
        assert o.points_durable == o.points_core
    else:              # else the core's count at its last progress line
        assert o.points_durable >= o.extra["core_points_progress"]
    # the recording holds the flight up to the failure: no more points than the map
    assert 0 < o.extra["recording_points"] <= o.points_durable


def test_disk_full_at_once_map_ply_holds_the_points_up_to_the_failure(filled):
    o = filled
    assert o.extra["filler_bytes"] > 0
    # the core's count at the last progress line before the Hold is all on disk
    assert o.points_durable >= o.extra["core_points_progress"]
    assert o.count(r"ERROR .*metrics\.json: \[Errno 28\]") <= 1

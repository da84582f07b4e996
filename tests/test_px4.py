"""Real PX4 v1.15 SITL in the loop (docs/px4-sitl.md): run when a build is found.

The build is ``$SNAMD_PX4`` or ``~/.cache/snamd/px4/build/px4_sitl_default`` (made by
``sim_bridge/px4/build_px4.sh``); without one every test here skips with one line saying
so. PX4 SIH boots in about 36 s to "Ready for takeoff!" on this machine: a flight test
takes 1-2 minutes of wall time. One PX4 at a time, each on an instance number of its own.
"""

from __future__ import annotations

import json
import os

import pytest

from sim_bridge.px4.flight import fly, free_air_force
from sim_bridge.px4.launcher import (
    READY_FOR_TAKEOFF,
    STARTUP_DONE,
    Px4Sitl,
    claim_instance,
    find_build,
    params_script,
    why_no_build,
)

pytestmark = pytest.mark.px4

# SIH's free-air force estimate from PX4's odometry, measured here against f_0 = 1.5 N:
# unfiltered (the default), 1344 samples of a 27 s Exploration: p50 0.59 N, p99 1.69 N,
# max 2.34 N, so every mission "touched" something within seconds; through a 25-sample
# (0.5 s at 50 Hz) moving average (thesis eq 3.4), 1006 samples of a 20 s Exploration:
# p50 0.18 N, p99 0.50 N, max 0.60 N. The PX4 flights use the moving average.
PX4_FLIGHT_CONFIG = {"filters": {"wrench_filter": "moving_average", "moving_average_n": 25}}


@pytest.fixture(scope="module")
def px4_build():
    build = find_build()
    if build is None:
        pytest.skip(why_no_build())
    return build


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_params_script_sets_each_parameter_and_refuses_bad_names():
    text = params_script({"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": 1.0})
    assert "param set COM_OBL_RC_ACT 5\n" in text and "param set COM_OF_LOSS_T 1.0\n" in text
    with pytest.raises(ValueError):
        params_script({"X; reboot": 1})


def test_instance_claims_never_collide():
    a, fd_a = claim_instance()
    try:
        b, fd_b = claim_instance()
        os.close(fd_b)
        assert b != a
    finally:
        os.close(fd_a)


def test_px4_sih_boots_ready_and_tears_down_without_leaks(px4_build):
    px4 = Px4Sitl(px4_build)
    with px4:
        assert 1 <= px4.instance <= 9
        assert px4.companion_url == f"udpin://127.0.0.1:{14540 + px4.instance}"
        assert px4.wait_for(STARTUP_DONE, 60.0) < px4.wait_for(READY_FOR_TAKEOFF, 180.0)
        workdir, pid = px4.workdir, px4.proc.pid
        assert any("COM_OBL_RC_ACT" in line and "new: 5" in line for line in px4.log_lines)
        assert any(f"remote port {14540 + px4.instance}" in line for line in px4.log_lines)
    assert px4.proc.returncode is not None and not _alive(pid)
    assert not workdir.exists()
    b, fd = claim_instance()          # the instance is free again
    os.close(fd)


def test_snamd_arms_after_readiness_and_flies_free_air_without_contact(px4_build, tmp_path):
    """Cold PX4 start -> snamd connects, waits for PX4's arming verdict, arms, takes off,
    enters OFFBOARD and flies the empty world (SIH has no walls) until max_time: no false
    contact, then Hold; exit 0."""
    r = fly(px4_build, tmp_path / "m", max_time_s=25.0, user_config=PX4_FLIGHT_CONFIG)
    text = "\n".join(r.daemon_lines)
    assert r.rc == 0, text[-2000:]
    assert r.px4_rc == 0
    assert "armed; ground z" in text and "arming refused" not in text
    assert "EXPLORATION -> RETURN (nothing_found)" in text, text[-2000:]
    assert "first contact" not in text
    force = free_air_force(r.out / "trajectory.csv")
    assert force["contact_rows"] == 0
    assert force["n"] > 500                            # > 10 s of Exploration in free air
    (r.out / "free_air_force.json").write_text(json.dumps(force))
    assert force["max_n"] < 1.5                        # never at f_0
    metrics = json.loads((r.out / "metrics.json").read_text())
    assert metrics["end_reason"] == "max_time" and metrics["map_points"] == 0, metrics
    assert "offboard -> hold" in text                  # the end: Hold, PX4 agrees

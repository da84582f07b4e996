"""Real PX4 v1.15 SITL in the loop (docs/px4-sitl.md): run when a build is found.

The build is ``$SNAMD_PX4`` or ``~/.cache/snamd/px4/build/px4_sitl_default`` (made by
``sim_bridge/px4/build_px4.sh``); without one every test here skips with one line saying
so. PX4 SIH boots in about 54 s to "Ready for takeoff!" on this machine: a flight test
takes 1-2 minutes of wall time. One PX4 at a time, each on an instance number of its own.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import time

import numpy as np
import pytest

from sim_bridge.px4.flight import (
    fly,
    free_air_force,
    record_sih_truth,
    sih_truth,
    truth_during_mission,
)
from sim_bridge.px4.hil import (
    G_M_S2,
    ArmFeed,
    HilRun,
    QuadModel,
    QuadState,
    SensorNoise,
    hil_sensor_msg,
    position_params,
    vision_odometry_msg,
)
from sim_bridge.px4.launcher import (
    READY_FOR_TAKEOFF,
    STARTUP_DONE,
    Px4Sitl,
    claim_instance,
    find_build,
    params_script,
    why_no_build,
)
from snamd.mavlink_io import MavlinkLink, Mode

pytestmark = pytest.mark.px4

# SIH's free-air force estimate from PX4's odometry through a 25-sample (0.5 s at 50 Hz)
# moving average (thesis eq 3.4), the vehicle truly in the air (launcher.SIH_PARAMS), 25 s
# of Exploration against f_0 = 1.5 N: p50 0.38-0.40 N, p99 0.63-0.67 N, max 0.67-0.74 N in
# 11 flights. The PX4 flights use the moving average.
PX4_FLIGHT_CONFIG = {"filters": {"wrench_filter": "moving_average", "moving_average_n": 25}}
# SIH's barometric height still wanders: holding 0.7 m by the estimate, the truth was at
# 0.34-0.85 m in 3 flights, holding 1 m at 0.66-1.17 m in 3. The free-air flight holds 1 m.
SIH_FREE_AIR_ALT_M = 1.0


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


def test_the_daemon_reads_the_arm_feed_only_where_there_is_one():
    from sim_bridge.px4.flight import px4_daemon_config
    cfg = px4_daemon_config("udpin://127.0.0.1:14541", max_time_s=30.0,
                            arm_feed=("127.0.0.1", 14661))
    assert cfg["arms"] == {"source": "udp", "udp_host": "127.0.0.1", "udp_port": 14661}
    assert px4_daemon_config("udpin://127.0.0.1:14541", max_time_s=30.0)["arms"] == {
        "source": "none"}


class _Console:
    """A PX4 console stand-in: ``command`` answers with a fixed text."""

    def __init__(self, text: str, rc: int = 0):
        self.text, self.rc = text, rc

    def command(self, module, *args, timeout_s=20.0):
        assert (module, args[0]) == ("listener", "vehicle_local_position_groundtruth")
        return self.rc, self.text


def test_sih_truth_is_read_off_px4s_listener_and_kept_to_the_mission(tmp_path):
    text = ("TOPIC: vehicle_local_position_groundtruth\n    x: -0.37765\n    y: -0.22079\n"
            "    z: -0.24298\n    delta_z: 0.00000\n    vx: -0.28320\n    vy: -0.07836\n"
            "    vz: -0.34376\n    z_deriv: -0.34376\n")
    t = sih_truth(_Console(text))
    assert t == {"x": -0.37765, "y": -0.22079, "z": -0.24298, "vx": -0.28320,
                 "vy": -0.07836, "vz": -0.34376}
    assert sih_truth(_Console("never published")) is None
    assert sih_truth(_Console(text, rc=1)) is None
    # heights inside the daemon's "mission started" .. "mission ended" lines only
    t0 = 1798100670.0

    def stamp(t: float) -> str:
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t)) + f",{t % 1 * 1e3:03.0f}"
    (tmp_path / "sih_truth.csv").write_text(
        "wall_s,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s\n"
        + "".join(f"{t0 + i},0,0,{z},0,0,0\n" for i, z in enumerate((0, -.7, -.65, -.72, 0))))
    lines = [f"{stamp(t0 + 1.0)} INFO    snamd.daemon: mission started -> /m",
             f"{stamp(t0 + 3.5)} INFO    snamd.daemon: t=2.50 mission ended: max_time"]
    got = truth_during_mission(tmp_path, lines)
    assert got == {"n": 3, "min_height_m": 0.65, "max_height_m": 0.72}
    assert truth_during_mission(tmp_path, lines[:1]) == {"n": 0}


def test_the_arm_ready_timeout_is_a_checked_daemon_setting():
    from snamd.config import ConfigError
    from snamd.daemon_config import daemon_config_from_dict
    assert daemon_config_from_dict({}).daemon.arm_ready_timeout_s == 30.0
    with pytest.raises(ConfigError, match="daemon.arm_ready_timeout_s"):
        daemon_config_from_dict({"daemon": {"arm_ready_timeout_s": -1.0}})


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


def test_snamd_arms_after_readiness_and_flies_free_air_on_sih(px4_build, tmp_path):
    """Cold PX4 start -> snamd connects, waits for PX4's arming verdict, arms at the first
    try, takes off, enters OFFBOARD and flies the empty world (SIH has no walls); the end
    is Hold; exit 0. SIH's ground truth, read on PX4's console during the flight, says the
    vehicle was in the air all mission (with EKF2's defaults it was not: the "false
    contacts" of earlier runs were SIH's floor, launcher.SIH_ESTIMATOR_PARAMS), and there
    snamd's force estimate from PX4's own odometry reads no contact."""
    r = fly(px4_build, tmp_path / "m", max_time_s=25.0, during=record_sih_truth(),
            user_config={**PX4_FLIGHT_CONFIG, "daemon": {"takeoff_alt_m": SIH_FREE_AIR_ALT_M}})
    text = "\n".join(r.daemon_lines)
    assert r.rc == 0, text[-2000:]
    assert r.px4_rc == 0
    assert "armed; ground z" in text and "arming refused" not in text
    assert "hold -> offboard" in text and "mission ended" in text, text[-2000:]
    truth = truth_during_mission(r.out, r.daemon_lines)
    force = free_air_force(r.out / "trajectory.csv")
    (r.out / "free_air_force.json").write_text(json.dumps({"force": force, "truth": truth}))
    assert truth["n"] > 40 and truth["min_height_m"] > 0.1, truth   # never on SIH's floor
    assert force["n"] > 1000                           # > 20 s of Exploration in free air
    assert force["contact_rows"] == 0, force
    assert force["max_n"] < 1.5, force                 # f_0
    metrics = json.loads((r.out / "metrics.json").read_text())
    assert metrics["end_action"] == "hold", metrics


# ------------------------------------------------------------ HIL: our physics as PX4's world

def test_hil_sensor_at_rest_reads_gravity_up_and_the_baro_altitude():
    rng = np.random.default_rng(0)
    quiet = SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0)
    msg = hil_sensor_msg(QuadState(), 4000, rng, quiet)
    assert (msg.xacc, msg.yacc, msg.zacc) == pytest.approx((0.0, 0.0, -G_M_S2))
    assert msg.abs_pressure == pytest.approx(956.0, abs=0.5)       # ISA hPa at 488 m
    assert msg.fields_updated == 0x1BFF and msg.id == 0


def test_hil_px4_gets_ready_on_our_feed_and_hovers_on_our_physics(px4_build):
    """PX4's EKF2 on our HIL_SENSOR + HIL_GPS: Ready for takeoff, then PX4's own take-off
    and Hold fly our rigid body: it hovers at the take-off height on the hover command.
    The link follows PX4's HIGHRES_IMU (``imu``, for ``wrench.residual: accelerometer``):
    hovering, each odometry carries the specific force, g up in the body's FLU."""
    with HilRun(px4_build, real_time=True) as run:
        run.px4.wait_for(READY_FOR_TAKEOFF, 60.0)
        sim = run.sim

        async def take_off_and_hover() -> list[tuple[float, float, float]]:
            link = MavlinkLink(run.px4.companion_url, imu=True)
            try:
                await link.connect(20.0)
                await link.start_telemetry()
                await link.arm(ready_timeout_s=30.0)
                await link.takeoff(1.0)
                t_end = time.monotonic() + 40.0
                while time.monotonic() < t_end and not (
                        link.tel.mode is Mode.HOLD and sim.state.pos_ned_m[2] < -0.95):
                    await asyncio.sleep(0.1)
                samples = []
                for _ in range(30):                      # 3 s of hover
                    await asyncio.sleep(0.1)
                    sf = link.odometry(time.monotonic()).specific_force_body_m_s2
                    samples.append((float(sim.state.pos_ned_m[2]), float(sim.u.mean()),
                                    float(link.tel.pos_ned_m[2] - sim.state.pos_ned_m[2]),
                                    math.nan if sf is None else sf[2],
                                    math.nan if sf is None else math.hypot(sf[0], sf[1])))
                return samples
            finally:
                await link.close()
        samples = asyncio.run(take_off_and_hover())
        assert run.error is None
    z, u, est_err, sf_up, sf_xy = (np.array(c) for c in zip(*samples, strict=True))
    assert np.all(np.abs(z + 1.0) < 0.1), z               # at the take-off height
    assert abs(u.mean() - QuadModel().hover_u) < 0.03     # on the hover command
    assert np.all(np.abs(est_err - est_err.mean()) < 0.05)  # PX4's estimate follows ours
    assert math.isfinite(run.sim.stats.sim_s) and run.sim.stats.controls > 1000
    assert np.all(np.abs(sf_up - G_M_S2) < 0.5), sf_up     # the accelerometer, g up
    assert np.all(sf_xy < 0.3), sf_xy                       # hovering: nothing sideways


def test_snamd_flies_free_air_on_hil_without_contact(px4_build, tmp_path):
    """The daemon talks only to PX4; PX4's controllers fly our physics (no walls yet)."""
    r = fly(px4_build, tmp_path / "m", backend="hil", max_time_s=20.0)
    text = "\n".join(r.daemon_lines)
    assert r.rc == 0 and r.px4_rc == 0, text[-2000:]
    assert "first contact" not in text and "armed; ground z" in text
    force = free_air_force(r.out / "trajectory.csv")
    (r.out / "free_air_force.json").write_text(json.dumps(force))
    assert force["contact_rows"] == 0 and force["n"] > 500
    assert force["max_n"] < 1.5


def test_vision_odometry_is_motion_capture_as_px4_takes_it():
    from pymavlink.dialects.v20 import common as mavlink2
    h = math.radians(110.0) / 2                             # facing east-south-east
    s = QuadState(pos_ned_m=np.array([0.0, 0.786, -1.0]),
                  q_frd_to_ned=np.array([math.cos(h), 0.0, 0.0, math.sin(h)]))
    msg = vision_odometry_msg(s, 8000, np.random.default_rng(0), SensorNoise())
    assert msg.frame_id == mavlink2.MAV_FRAME_LOCAL_NED
    assert msg.estimator_type == mavlink2.MAV_ESTIMATOR_TYPE_VISION
    assert (msg.x, msg.y, msg.z) == pytest.approx(s.pos_ned_m, abs=0.003)
    q = np.array(msg.q)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-6)
    assert abs(float(q @ s.q_frd_to_ned)) == pytest.approx(1.0, abs=1e-4)
    assert math.isnan(msg.vx) and msg.pose_covariance[0] == pytest.approx(0.0005 ** 2)
    assert position_params("gps") == {}
    assert position_params("vision")["EKF2_GPS_CTRL"] == 0
    with pytest.raises(ValueError, match="position source"):
        position_params("lidar")


def test_the_arm_feed_sends_bend_plus_bias_at_its_rate():
    import socket

    from snamd.arm_packet import decode_arm_packet
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(1.0)
    feed = ArmFeed(rx.getsockname(), 4, np.random.default_rng(0))
    try:
        bend = np.radians([3.0, -2.0, 0.0, 1.0])
        for k in range(6):                                 # 24 ms of 4 ms steps at 100 Hz
            feed.poll(QuadState(t_s=0.004 * k, arm_bend_rad=bend))
        pkts = [decode_arm_packet(rx.recv(64)) for _ in range(3)]
        assert [p.seq for p in pkts] == [0, 1, 2]
        assert [p.t_s for p in pkts] == pytest.approx([0.0, 0.012, 0.020])
        err = np.array(pkts[1].angle_rad) - bend - feed.bias_rad
        assert np.all(np.abs(err) < 5 * feed.sigma_rad)
    finally:
        feed.close()
        rx.close()


def test_px4_flies_the_tactile_box_mission_on_our_physics(px4_build, tmp_path):
    """The tactile mission flown by PX4's controllers: the daemon talks only to PX4, the
    walls push on the sprung guards of XPLORER's 6-DoF MuJoCo model, the arm angles reach
    snamd on their feed and motion capture reaches EKF2 as external vision, as in the
    thesis' lab. On the numpy body this replaced (12 cold starts over its fixes): loop
    closed after 61-64 s, area 97.2-99.9 %, mean error 1.6-2.0 mm. On the MuJoCo body,
    before the core took each arm's own mass out of its spring: loop closed 3 of 3, but
    precision 96.4-98.9 % and area 72-75 % (a rear guard pulled by the vehicle's tilt read
    as contact); with it: see docs/px4-sitl.md. Asserted, to catch a regression and not
    the spread: the loop, precision >= 98 %, mean error <= 5 mm, coverage >= 90 %,
    area >= 97 % (before the sprung arms and motion capture: stuck_gave_up, coverage 74 %,
    precision 88.7 %)."""
    from sim_bridge.px4.flight import run_px4_demo
    m = run_px4_demo("box", tmp_path / "m", build=str(px4_build), max_time_s=150.0,
                     quiet=True)
    text = (tmp_path / "m" / "daemon.log.txt").read_text()
    mp = m["map"]
    assert m["end_reason"] == "loop_closed", text[-3000:]
    assert "arm sensors: arm feed: receiving" in text
    assert mp["coverage"] >= 0.90 and mp["precision"] >= 0.98, mp
    assert mp["mean_error_m"] <= 0.005, mp
    assert mp["boxes"][0]["area_accuracy"] >= 0.97, mp["boxes"]


def test_demo_autopilot_px4_without_a_build_fails_in_one_line(tmp_path, monkeypatch, capsys):
    from snamd.cli import main as cli_main
    monkeypatch.setenv("SNAMD_PX4", str(tmp_path / "nowhere"))
    rc = cli_main(["demo", "--autopilot", "px4", "--world", "box", "--out",
                   str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert "no PX4 build at" in err and "nowhere" in err

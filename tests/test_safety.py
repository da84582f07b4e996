"""The daemon's pure safety checks: geofence, setpoint step cap, tilt, odometry watch, and
the verdict on every end condition of the mission loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snamd.frames import quat_multiply
from snamd.safety import (
    GO_ON,
    EndLimits,
    LoopObservation,
    OdometryWatch,
    SetpointGuard,
    VehicleAction,
    end_verdict,
    tilt_exceeded,
)
from snamd.types import EndReason, Odometry, Setpoint


def _sp(x, y, z=0.7, acc=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)):
    return Setpoint((x, y, z), 0.0, acc, vel)


def test_inside_the_fence_is_untouched():
    g = SetpointGuard((-1, -1, 0.2), (1, 1, 2), 0.5)
    v = g.apply(_sp(0.3, -0.2, acc=(0.5, 0.0, 0.0)))
    assert not v.fenced and not v.step_capped
    assert v.setpoint == _sp(0.3, -0.2, acc=(0.5, 0.0, 0.0))


def test_fence_clamps_and_stops_pushing_outwards():
    g = SetpointGuard((-1, -1, 0.2), (1, 1, 2), 10.0)
    v = g.apply(_sp(3.0, -0.5, z=0.0, acc=(1.0, -0.3, 0.0), vel=(0.2, 0.1, -0.1)))
    assert v.fenced
    assert v.setpoint.pos_enu_m == (1.0, -0.5, 0.2)
    # pushing out through +x and down through the floor is removed; y is inside: kept
    assert v.setpoint.acc_ff_enu_m_s2 == (0.0, -0.3, 0.0)
    assert v.setpoint.vel_ff_enu_m_s == (0.0, 0.1, 0.0)


def test_fence_keeps_feedforward_pointing_back_inside():
    g = SetpointGuard((-1, -1, 0.2), (1, 1, 2), 10.0)
    v = g.apply(_sp(-2.0, 0.0, acc=(0.4, 0.0, 0.0)))
    assert v.setpoint.pos_enu_m[0] == -1.0
    assert v.setpoint.acc_ff_enu_m_s2[0] == 0.4


def test_step_cap_limits_the_jump_along_its_direction():
    g = SetpointGuard((-10, -10, 0), (10, 10, 5), 0.5)
    g.reset((0.0, 0.0, 0.7))
    v = g.apply(_sp(3.0, 4.0))
    assert v.step_capped
    p = np.array(v.setpoint.pos_enu_m)
    assert np.linalg.norm(p - (0, 0, 0.7)) == pytest.approx(0.5)
    assert p[0] / p[1] == pytest.approx(3 / 4)
    # the next step starts from the capped setpoint
    v2 = g.apply(_sp(3.0, 4.0))
    assert np.linalg.norm(np.array(v2.setpoint.pos_enu_m) - p) == pytest.approx(0.5)


def test_small_steps_pass_and_first_setpoint_is_not_capped_without_reference():
    g = SetpointGuard((-10, -10, 0), (10, 10, 5), 0.05)
    assert not g.apply(_sp(5.0, 5.0)).step_capped
    assert not g.apply(_sp(5.04, 5.0)).step_capped


def _q_roll(a):
    return (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)


def _q_pitch(a):
    return (math.cos(a / 2), 0.0, math.sin(a / 2), 0.0)


@pytest.mark.parametrize("q,bad", [
    (_q_roll(math.radians(25)), False),
    (_q_roll(math.radians(-25)), False),
    (_q_roll(math.radians(35)), True),
    (_q_roll(math.radians(-35)), True),     # the lab's code missed the absolute value
    (_q_pitch(math.radians(-40)), True),
    (_q_pitch(math.radians(31)), True),
])
def test_tilt_uses_absolute_roll_and_pitch(q, bad):
    assert tilt_exceeded(q, math.radians(30))[0] is bad


def test_tilt_ignores_yaw():
    yaw = (math.cos(1.2), 0.0, 0.0, math.sin(1.2))
    q = quat_multiply(yaw, _q_roll(math.radians(20)))
    exceeded, roll, _ = tilt_exceeded(q, math.radians(30))
    assert not exceeded and roll == pytest.approx(math.radians(20))


def _odom(t, finite=True):
    x = 1e-3 * t if finite else math.nan      # a live estimator's numbers keep changing
    return Odometry(t, (x, 0.0, 0.7), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0)


def test_odometry_watch_stale_reacts_at_once_and_nan_after_timeout():
    w = OdometryWatch(0.2)
    assert w.update(0.0, _odom(0.0), 0.01) is None
    assert w.update(0.02, _odom(0.02), 0.25) == "stale"
    w = OdometryWatch(0.2)
    assert w.update(0.0, _odom(0.0), 0.01) is None
    # a short NaN burst is ridden out (the core holds its last setpoint) ...
    for k in range(1, 10):
        assert w.update(0.02 * k, _odom(0.02 * k, False), 0.01) is None
    # ... a long one is not
    assert w.update(0.24, _odom(0.24, False), 0.01) == "non-finite"
    # and finite samples clear it
    assert w.update(0.26, _odom(0.26), 0.01) is None


def test_odometry_watch_missing():
    w = OdometryWatch(0.2)
    assert w.update(0.0, None, math.inf) is None
    assert w.update(0.3, None, math.inf) == "missing"


def test_odometry_watch_frozen_estimator():
    w = OdometryWatch(0.2)
    frozen = Odometry(0.0, (1.0, 2.0, 0.7), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0)
    for k in range(11):            # the same numbers with fresh timestamps: 0.2 s is fine
        assert w.update(0.02 * k, frozen, 0.01) is None
    assert w.update(0.24, frozen, 0.01) == "frozen"
    # a live estimator's noise changes the numbers: never frozen
    w = OdometryWatch(0.2)
    for k in range(100):
        o = Odometry(0.02 * k, (1.0 + 1e-9 * k, 2.0, 0.7), (0.0, 0.0, 0.0),
                     (1.0, 0.0, 0.0, 0.0), 0.0)
        assert w.update(0.02 * k, o, 0.01) is None


def test_sample_clock_undoes_bunched_delivery():
    """PX4 samples every 20 ms; the link holds one back 40 ms so two arrive 2 ms apart:
    arrival stamps would say 2 ms between them, the sample clock says 20 ms."""
    from snamd.mavlink_io import SampleClock

    c = SampleClock()
    offset = 1000.0                            # our clock minus PX4's boot clock
    out = []
    late_arrival = 0.0
    for k in range(60):
        remote = 5.0 + 0.02 * k
        local = remote + offset + 0.003
        if k == 40:
            local += 0.040                     # held back 40 ms
            late_arrival = local
        if k == 41:
            local = late_arrival + 0.002       # arrives right after the late one
        out.append(c.update(remote, local))
    d = np.diff(out)
    assert d[39] == pytest.approx(0.02, abs=1e-9) and d[40] == pytest.approx(0.02, abs=1e-9)
    assert out[-1] == pytest.approx(5.0 + 0.02 * 59 + offset + 0.003)


def test_sample_clock_restarts_when_the_autopilot_reboots_and_never_goes_back():
    from snamd.mavlink_io import SampleClock

    c = SampleClock()
    a = [c.update(100.0 + 0.02 * k, 10.0 + 0.02 * k + 0.005) for k in range(10)]
    b = c.update(0.5, 10.3)                    # PX4 rebooted: its boot clock restarts
    assert b == pytest.approx(10.3) and b > a[-1]
    assert c.update(0.52, 10.32) == pytest.approx(10.32)


def test_non_finite_setpoint_is_never_sent_and_never_poisons_the_step_cap():
    g = SetpointGuard((-10, -10, 0.1), (10, 10, 5), 0.5)
    first = g.apply(Setpoint((math.nan, 0.0, 0.7), 0.0))
    assert first.rejected and first.setpoint is None         # nothing good to send yet
    good = g.apply(_sp(1.0, 1.0))
    v = g.apply(Setpoint((1.0, math.nan, 0.7), 0.0))
    assert v.rejected and v.setpoint == good.setpoint       # the last good one again
    v = g.apply(Setpoint((1.0, 1.0, 0.7), math.inf))
    assert v.rejected and v.setpoint == good.setpoint
    # the cap still holds after the NaNs
    jump = g.apply(_sp(4.9, 4.9))
    assert jump.step_capped
    assert np.linalg.norm(np.subtract(jump.setpoint.pos_enu_m, (1.0, 1.0, 0.7))) == \
        pytest.approx(0.5)


def test_setpoint_is_kept_near_the_vehicle_and_feedforwards_are_bounded():
    g = SetpointGuard((-10, -10, 0.1), (10, 10, 5), 10.0, max_offset_m=0.6,
                      max_vel_ff_m_s=1.0, max_acc_ff_m_s2=3.0)
    v = g.apply(_sp(3.0, 0.0, acc=(6.0, 8.0, 0.0), vel=(0.0, math.nan, 0.0)),
                vehicle_pos_enu_m=(0.0, 0.0, 0.7))
    assert v.offset_capped and v.ff_capped
    assert v.setpoint.pos_enu_m == pytest.approx((0.6, 0.0, 0.7))
    assert np.linalg.norm(v.setpoint.acc_ff_enu_m_s2) == pytest.approx(3.0)
    assert v.setpoint.vel_ff_enu_m_s == (0.0, 0.0, 0.0)
    ok = g.apply(_sp(0.2, 0.1, acc=(1.0, 0.0, 0.0)), vehicle_pos_enu_m=(0.0, 0.0, 0.7))
    assert not (ok.offset_capped or ok.ff_capped or ok.fenced or ok.step_capped)


def test_daemon_odometry_times_are_settled_at_the_mission_start():
    """The daemon feeds its sample clock in every phase, so the first mission samples are
    spaced as PX4 took them (20 ms), not by their arrival jitter: restarted at the mission
    start, an early sample's offset was its delay and a 20 ms interval read 11 ms, which
    nearly doubled the odometry residual's first difference (a false contact at take-off)."""
    import random
    import types

    from snamd.daemon import Daemon
    from snamd.daemon_config import daemon_config_from_dict
    from snamd.mavlink_io import Telemetry
    from snamd.sdnotify import SdNotifier

    scale = 3.0                                # the sim at 3x: PX4's clock is sim time
    now = [500.0]
    tel = Telemetry()
    link = types.SimpleNamespace(tel=tel)
    fc = daemon_config_from_dict({"daemon": {"mode": "sim", "time_scale": scale}})
    d = Daemon(fc, notifier=SdNotifier({}), link=link, clock=lambda: now[0])
    rng = random.Random(1)
    times = []
    t_mission = None
    for k in range(300):                       # 2 s of hover, then the mission
        remote = 40.0 + 0.02 * k               # PX4 boot time (sim s), every 20 ms sim
        now[0] = 500.0 + remote / scale + 0.002 + rng.uniform(0.0, 0.005)  # jittery links
        if 100 <= k < 103:                     # the mission's set-up (files, a full GC):
            # three samples held back, then delivered together
            now[0] = 500.0 + (40.0 + 0.02 * 102) / scale + 0.03 + 0.001 * (k - 100)
        tel.t_att_px4_s, tel.t_att_s, tel.t_pos_s = remote, now[0], now[0]
        tel.n_att += 1
        if k == 100:
            d.ticker.t0, t_mission = now[0], remote
        if t_mission is None:
            d.ticker.sample_time(tel, now[0])   # what every tick of take-off and hover does
        else:
            times.append(d.ticker.odometry_time(tel, now[0]))
    steps = np.diff(times[:20])
    np.testing.assert_allclose(steps, 0.02, atol=0.0011)       # the 1 ms core-time grid


# ---------------------------------------------------------------- the mission's end verdict
LIMITS = EndLimits(max_tilt_deg=30.0, odom_timeout_s=0.5, end_action=VehicleAction.HOLD)
LEVEL_Q = (1.0, 0.0, 0.0, 0.0)


def _roll_q(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    return (math.cos(h), math.sin(h), 0.0, 0.0)


def _pitch_q(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    return (math.cos(h), 0.0, math.sin(h), 0.0)


def _flying(**kw) -> LoopObservation:
    """Mid-mission, 20 s in: OFFBOARD, armed and in the air, odometry fresh, files fine."""
    base = dict(since_start_s=20.0, core_end=None, stall_fired=False, offboard=True,
                seen_offboard=True, mode_name="offboard", stop_request=None, armed=True,
                down_s=0.0, files_failed=None, odometry_problem=None, q_wb=LEVEL_Q)
    return LoopObservation(**{**base, **kw})


def test_a_level_flight_in_offboard_goes_on():
    v = end_verdict(_flying(), LIMITS)
    assert v == GO_ON and v.go_on


def test_the_pilots_position_mode_stops_commanding_and_never_holds_over_the_pilot():
    v = end_verdict(_flying(offboard=False, mode_name="posctl"), LIMITS)
    assert v.end_reason == EndReason.STOPPED and v.action == VehicleAction.NONE
    assert v.message == ("flight mode changed to posctl: snamd stopped commanding; the map "
                         "is kept")
    # a SIGTERM in the same tick does not put a Hold over the pilot either
    v = end_verdict(_flying(offboard=False, mode_name="posctl", stop_request="SIGTERM"),
                    LIMITS)
    assert v.action == VehicleAction.NONE


def test_offboard_not_yet_in_the_heartbeat_is_waited_for_then_held():
    # PX4's 1 Hz heartbeat still shows the mode before the switch for up to ~1 s
    early = _flying(since_start_s=1.2, offboard=False, seen_offboard=False, mode_name="hold")
    assert end_verdict(early, LIMITS).go_on
    late = _flying(since_start_s=3.0, offboard=False, seen_offboard=False, mode_name="hold")
    v = end_verdict(late, LIMITS)
    assert v.end_reason == EndReason.FAULT and v.action == VehicleAction.HOLD
    assert "did not show it within 3 s" in v.message
    # while waiting for the heartbeat, the other conditions still end the mission
    v = end_verdict(_flying(since_start_s=1.2, offboard=False, seen_offboard=False,
                            q_wb=_roll_q(45.0)), LIMITS)
    assert v.action == VehicleAction.LAND


def test_a_stalled_loop_is_a_fault_even_after_the_guard_left_offboard():
    # the stall guard's Hold took PX4 out of OFFBOARD: a fault, not the pilot's switch
    v = end_verdict(_flying(stall_fired=True, offboard=False, mode_name="hold"), LIMITS)
    assert v.end_reason == EndReason.FAULT and v.action == VehicleAction.HOLD
    assert v.message == "control loop stalled: left offboard"


def test_a_stop_request_holds_and_says_which_signal():
    v = end_verdict(_flying(stop_request="SIGTERM"), LIMITS)
    assert (v.end_reason, v.message, v.action) == (EndReason.STOPPED, "SIGTERM",
                                                   VehicleAction.HOLD)


@pytest.mark.parametrize(("armed", "what"), [(False, "disarmed"), (True, "on the ground")])
def test_disarmed_or_landed_for_more_than_half_a_second_ends_without_a_command(armed, what):
    assert end_verdict(_flying(armed=armed, down_s=0.4), LIMITS).go_on   # a bounce
    v = end_verdict(_flying(armed=armed, down_s=0.6), LIMITS)
    assert v.end_reason == EndReason.STOPPED and v.action == VehicleAction.NONE
    assert v.message.startswith(f"the vehicle is {what}: snamd stopped commanding")


def test_a_full_disk_holds():
    v = end_verdict(_flying(files_failed="map file: [Errno 28] No space left on device"),
                    LIMITS)
    assert v.end_reason == EndReason.FAULT and v.action == VehicleAction.HOLD
    assert v.message.endswith(": Hold (the files are valid up to the failure)")


def test_stale_odometry_holds_and_says_the_timeout():
    v = end_verdict(_flying(odometry_problem="stale", q_wb=None), LIMITS)
    assert v.end_reason == EndReason.FAULT and v.action == VehicleAction.HOLD
    assert v.message == "odometry stale for more than 0.5 s: Hold"


@pytest.mark.parametrize("q", [_roll_q(31.0), _roll_q(-31.0), _pitch_q(31.0), _pitch_q(-31.0)])
def test_a_tilt_of_31_deg_lands(q):
    v = end_verdict(_flying(q_wb=q), LIMITS)
    assert v.end_reason == EndReason.FAULT and v.action == VehicleAction.LAND
    assert "31.0 deg" in v.message and v.message.endswith("beyond 30 deg: Land")


def test_a_tilt_of_29_deg_goes_on():
    assert end_verdict(_flying(q_wb=_roll_q(29.0)), LIMITS).go_on
    assert end_verdict(_flying(q_wb=_pitch_q(-29.0)), LIMITS).go_on


@pytest.mark.parametrize("action", list(VehicleAction))
def test_the_cores_end_takes_the_configured_action_and_wins_over_later_reasons(action):
    lim = EndLimits(max_tilt_deg=30.0, odom_timeout_s=0.5, end_action=action)
    # the loop closed on the last step; a SIGTERM and a tilt arrive on the next tick
    v = end_verdict(_flying(core_end=EndReason.LOOP_CLOSED, stop_request="SIGTERM",
                            q_wb=_roll_q(40.0)), lim)
    assert (v.end_reason, v.message, v.action) == (EndReason.LOOP_CLOSED,
                                                   "mission ended: loop_closed", action)


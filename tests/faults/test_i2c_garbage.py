"""Fault 3: I2C garbage from the BNO055s (the Pi's clock-stretching bug) never reaches the
core as angles, and a dead arm IMU is one warning in the daemon's log.

Integration level: :class:`snamd.bno055.Bno055ArmSource` on the register-level fake bus
(tests/fakes/i2c.py, on a fake clock), read through the daemon's own ``Daemon.arms`` (the
code that turns the source's events into log lines and hands the angles to the core).
test_imu_arms.py covers single corrupted reads; here the bus is corrupted for long
stretches, and every angle that comes out is checked against the true bend.
"""

from __future__ import annotations

import logging
import math

import pytest
from fakes.i2c import FakeClock, make_rig
from test_imu_arms import D, bno_source, body, sensor_q

from snamd.core import Core
from snamd.daemon import Daemon
from snamd.daemon_config import daemon_config_from_dict
from snamd.imu_arms import ArmsConfig
from snamd.sdnotify import SdNotifier
from snamd.types import ArmAngles, Odometry

# The arms rest at neutral (0) and each BNO055's own world is yawed differently (the
# heading offset the driver aligns on its first sample): a true reading is 0 deg, while a
# corrupted quaternion, or a corrupted first sample taken as the alignment, reads anything.
BENDS_DEG = (0.0, 0.0, 0.0, 0.0)
HEADING_OFFSET_RAD = (0.3, -1.2, 2.5, -2.9)
LEVEL = body(0.0)
TOL_DEG = 0.05                          # int16 quantisation of the fake's quaternion


class _NoLink:
    """The daemon's link is never touched by ``Daemon.arms``."""


def _daemon(src, clock) -> Daemon:
    fc = daemon_config_from_dict({"daemon": {"mode": "sim"}, "arms": {"source": "bno055"}})
    d = Daemon(fc, notifier=SdNotifier({}), link=_NoLink(), arm_source=src, clock=clock)
    d.ticker.t0 = clock()
    return d


def _rig(cfg: ArmsConfig | None = None, seed: int = 0):
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    bus.rng.seed(seed)
    for i, s in enumerate(sensors):
        s.set_attitude(sensor_q(LEVEL, D(BENDS_DEG[i]), 0.0, HEADING_OFFSET_RAD[i]))
    cfg = cfg or ArmsConfig(source="bno055", reinit_backoff_s=0.5)
    src = bno_source(clock, bus, cfg)
    return clock, bus, sensors, src


def _fly(d: Daemon, src, clock, seconds: float, seen: list, every: float = 0.02) -> None:
    """The worker on the fake clock and the daemon's ``arms`` at 50 Hz; every output kept."""
    t_end = clock() + seconds
    next_tick = clock()
    while clock() < t_end:
        wake = src.step()
        if clock() >= next_tick:
            seen.append(d.arms(LEVEL, clock()))
            next_tick += every
        target = min(wake, next_tick, t_end)
        if target > clock():
            clock.t = target


def _assert_angles_true(seen: list) -> int:
    """Every angle that reached the core is the true bend; returns how many there were."""
    n = 0
    for a in seen:
        if a is None:
            continue
        for i, v in enumerate(a.angle_rad):
            if v is not None:
                assert math.isfinite(v)
                assert math.degrees(v) == pytest.approx(BENDS_DEG[i], abs=TOL_DEG), (i, v)
                n += 1
    return n


def _warnings(caplog, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.name == "snamd.daemon" and r.levelno == logging.WARNING
            and text in r.getMessage()]


def test_zero_read_storm_makes_every_arm_stale_once_and_no_zero_angle_gets_through(caplog):
    clock, bus, sensors, src = _rig()
    d = _daemon(src, clock)
    seen: list = []
    _fly(d, src, clock, 1.5, seen)
    assert seen[-1] is not None and all(v is not None for v in seen[-1].angle_rad)
    caplog.clear()
    caplog.set_level(logging.INFO, logger="snamd")
    bus.zeros_next(10**6)                     # every block read all zeros for a while
    storm: list = []
    _fly(d, src, clock, 1.0, storm)
    assert storm[-1] is None                  # no arm angles at all: odometry-only wrench
    assert _assert_angles_true(storm) > 0     # (the good samples from before the storm age out)
    for i in range(4):
        w = _warnings(caplog, f"arm {i} (ch {i}, 0x28): stale after 3 failed reads: "
                              "all-zero quaternion")
        assert len(w) == 1, w
    assert len(_warnings(caplog, "all arm IMUs stale")) == 1
    # the bus heals: each arm is re-initialised (its CHIP_ID read was zeros too) and back
    bus._zeros_next = 0
    after: list = []
    _fly(d, src, clock, 3.0, after)
    assert after[-1] is not None and all(v is not None for v in after[-1].angle_rad)
    assert _assert_angles_true(after) > 100
    assert len(_warnings(caplog, "stale after")) == 4      # nothing new while healthy
    assert all(s.violations == [] for s in sensors)


def test_random_garbage_for_seconds_never_reaches_the_core_as_an_angle(caplog):
    caplog.set_level(logging.INFO, logger="snamd")
    clock, bus, sensors, src = _rig(seed=7)
    d = _daemon(src, clock)
    seen: list = []
    _fly(d, src, clock, 1.5, seen)
    reads_ok0 = src.health().counters["reads_ok"]
    bus.garbage_next(2000)                    # random bytes for every read, incl. CHIP_ID
    _fly(d, src, clock, 3.0, seen)
    h = src.health()
    assert h.counters["reads_failed"] >= 12     # 3 per arm, then re-init attempts
    # each re-init polls CHIP_ID for 1.5 s (garbage too), then backs off 0.5 s
    assert h.counters["inits"] >= 4 + 4 * 2
    assert h.counters["reads_ok"] == reads_ok0
    assert h.n_ok == 0
    # the log stays bounded: re-init failures are not one warning per attempt
    assert 4 <= len(_warnings(caplog, "initialisation failed")) <= 8
    bus._garbage_next = 0
    _fly(d, src, clock, 3.0, seen)
    # over 7.5 s and ~2000 garbage reads, every angle handed to the core was a true one
    assert _assert_angles_true(seen) > 500
    assert seen[-1] is not None and all(v is not None for v in seen[-1].angle_rad)
    assert len(_warnings(caplog, "stale after")) == 4


def test_intermittent_garbage_is_retried_and_the_arms_never_go_stale(caplog):
    caplog.set_level(logging.INFO, logger="snamd")
    clock, bus, sensors, src = _rig(seed=3)
    d = _daemon(src, clock)
    seen: list = []
    _fly(d, src, clock, 1.5, seen)
    n0 = len(seen)
    for k in range(200):                      # one corrupted read in every few
        (bus.garbage_next if k % 2 else bus.zeros_next)(1)
        _fly(d, src, clock, 0.02, seen)
    window = seen[n0:]
    assert all(a is not None and all(v is not None for v in a.angle_rad) for a in window)
    assert _assert_angles_true(window) >= 4 * len(window) - 4
    assert src.health().counters["retries"] >= 150
    assert not _warnings(caplog, "stale")


def test_one_dead_bno055_is_one_warning_and_the_core_runs_on_three_arms(caplog):
    caplog.set_level(logging.INFO, logger="snamd")
    clock, bus, sensors, src = _rig(ArmsConfig(source="bno055", reinit_backoff_s=0.5))
    d = _daemon(src, clock)
    seen: list = []
    _fly(d, src, clock, 1.5, seen)
    sensors[1].vanished = True                # connector off: NACKs from now on
    _fly(d, src, clock, 5.0, seen)            # ten re-init attempts meanwhile
    w = _warnings(caplog, "arm 1 (ch 1, 0x28)")
    assert len(w) == 2, w                     # stale, and one 'initialisation failed'
    assert "stale after 3 failed reads" in w[0] and "initialisation failed" in w[1]
    last = seen[-1]
    assert last.angle_rad[1] is None and _assert_angles_true([last]) == 3
    # the core takes the three-arm sample (the wrench estimator degrades for arm 1 only)
    core = Core(d.fc.snam)
    res = None
    for k in range(10):
        t = 0.02 * k
        res = core.step(t, Odometry(t, (0.0, 0.0, 0.7), (0.0, 0.0, 0.0), LEVEL, 0.0),
                        ArmAngles(t, last.angle_rad))
    assert res is not None and res.wrench.arms_ok == 3

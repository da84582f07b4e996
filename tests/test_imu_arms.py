"""Arm-angle sources: BNO055 driver against register-level fakes, the maths, the UDP feed."""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest
from fakes.i2c import FakeBNO055, FakeClock, FakeSMBus, FakeTCA9548A, make_rig

from snamd.arm_bend import arm_angle_rad, heading_offset_rad
from snamd.arm_packet import decode_arm_packet
from snamd.bno055 import Bno055ArmSource, decode_quaternion, validate_quaternion
from snamd.config import ConfigError
from snamd.frames import quat_about_z_tuple as qz
from snamd.frames import quat_multiply, wrap_pi_closed, yaw_from_quat
from snamd.frames import quat_multiply_tuple as qmul
from snamd.imu_arms import (
    ArmsConfig,
    ArmSourceError,
    CalibStatus,
    arms_config_from_dict,
    make_arm_source,
)
from snamd.types import EventKind
from snamd.udp_arms import UdpArmSource

D = math.radians


def qx(a: float) -> tuple[float, float, float, float]:
    return (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)


def qy(a: float) -> tuple[float, float, float, float]:
    return (math.cos(a / 2), 0.0, math.sin(a / 2), 0.0)


def body(yaw: float, pitch: float = 0.0, roll: float = 0.0):
    return qmul(qz(yaw), qmul(qy(pitch), qx(roll)))


def sensor_q(q_wb, theta: float, mount: float, delta: float):
    """What a BNO055 on an arm at ``theta`` reports when its world is yawed by -delta."""
    return qmul(qz(-delta), qmul(q_wb, qz(theta + mount)))


# --------------------------------------------------------------------------- config


def test_config_defaults_and_int_fields():
    cfg = arms_config_from_dict({"source": "bno055", "channels": [4, 5, 6, 7],
                                 "sensor_addresses": [0x28, 0x29, 0x28, 0x29]})
    assert cfg.channels == (4, 5, 6, 7) and all(type(c) is int for c in cfg.channels)
    assert cfg.sensor_addresses == (0x28, 0x29, 0x28, 0x29)
    assert (cfg.udp_host, cfg.udp_port, cfg.i2c_bus, cfg.mux_address) == (
        "127.0.0.1", 14561, 1, 0x70)
    assert cfg.read_rate_hz == 100.0 and cfg.stale_after_s == 0.2 and cfg.max_failures == 3


@pytest.mark.parametrize("data, key", [
    ({"source": "spi"}, "arms.source"),
    ({"sensor_addresses": [0x28, 0x30, 0x28, 0x28]}, "arms.sensor_addresses"),
    ({"channels": [0, 1, 2, 9]}, "arms.channels[3]"),
    ({"channels": [0, 1.5, 2, 3]}, "arms.channels[1]"),
    ({"channels": [0, 0, 2, 3]}, "arms.channels[1]"),
    ({"channels": [0, 1, 2]}, "arms.channels"),
    ({"mode": "ndofx"}, "arms.mode"),
    ({"read_rate_hz": 500}, "arms.read_rate_hz"),
    ({"max_failures": 0}, "arms.max_failures"),
    ({"udp_port": 70000}, "arms.udp_port"),
    ({"bogus": 1}, "arms.bogus"),
])
def test_config_errors_are_one_line_naming_the_key(data, key):
    with pytest.raises(ConfigError) as ei:
        arms_config_from_dict(data)
    msg = str(ei.value)
    assert msg.startswith(key) and "\n" not in msg


def test_same_address_on_different_channels_is_fine():
    cfg = arms_config_from_dict({"channels": [0, 0, 1, 1],
                                 "sensor_addresses": [0x28, 0x29, 0x28, 0x29]})
    assert cfg.channels == (0, 0, 1, 1)


def test_make_arm_source_by_kind():
    assert make_arm_source(ArmsConfig()) is None
    assert isinstance(make_arm_source(ArmsConfig(source="udp")), UdpArmSource)
    assert isinstance(make_arm_source(ArmsConfig(source="bno055")), Bno055ArmSource)


# --------------------------------------------------------------------------- decoding


def test_quaternion_decode_from_register_bytes():
    # w = 0x4000 = 16384 -> 1.0, x = 0xE000 = -8192 -> -0.5, y = 0, z = 0x0001 -> 1/16384
    raw = [0x00, 0x40, 0x00, 0xE0, 0x00, 0x00, 0x01, 0x00]
    assert decode_quaternion(raw) == (1.0, -0.5, 0.0, 1.0 / 16384)
    q = (math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5))
    back = decode_quaternion(FakeBNO055.quat_bytes(q))
    assert max(abs(a - b) for a, b in zip(back, q, strict=True)) < 1.0 / 16384


def test_calib_status_decode():
    assert CalibStatus.from_byte(0b11_10_01_00) == CalibStatus(sys=3, gyr=2, acc=1, mag=0)
    assert CalibStatus.from_byte(0xFF) == (3, 3, 3, 3)


def test_validation_rejects_zeros_garbage_and_jumps():
    good = body(0.3, 0.1)
    assert validate_quaternion(good) is None
    assert "all-zero" in validate_quaternion((0.0, 0.0, 0.0, 0.0))
    assert "norm" in validate_quaternion((1.0, 0.5, 0.0, 0.0))
    # a flipped bit 10 (1/16) in the largest component is caught by the norm check
    assert "norm" in validate_quaternion((good[0] + 1 / 16, *good[1:]))
    # 30 deg in 10 ms = 3000 deg/s > 2000 deg/s
    jumped = qmul(qz(D(30)), good)
    assert "jump" in validate_quaternion(jumped, good, 0.01)
    assert validate_quaternion(jumped, good, 0.05) is None      # 600 deg/s: possible
    assert validate_quaternion(jumped, good, 0.5) is None       # too old to compare


# --------------------------------------------------------------------------- maths


def test_wrap_is_half_open_at_minus_pi():
    assert wrap_pi_closed(math.pi) == pytest.approx(math.pi)
    assert wrap_pi_closed(-math.pi) == pytest.approx(math.pi)
    assert wrap_pi_closed(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize("delta", [0.0, D(90), D(-170), 2.1])
@pytest.mark.parametrize("pitch, roll", [(0.0, 0.0), (D(20), 0.0), (D(-12), D(25))])
def test_bend_angle_exact_with_tilt_and_heading_offset(delta, pitch, roll):
    mount = D(45)
    # aligned on slightly tilted ground with the arm at its neutral (3 deg)
    q_ground = body(1.0, D(4), D(-3))
    off = heading_offset_rad(q_ground, sensor_q(q_ground, D(3), mount, delta), D(3), mount)
    assert wrap_pi_closed(off - delta) == pytest.approx(0.0, abs=1e-9)
    # in flight: any heading, tilted, arm bent to 17 deg
    for yaw in (0.0, 2.5, -2.0):
        q_wb = body(yaw, pitch, roll)
        a = arm_angle_rad(q_wb, sensor_q(q_wb, D(17), mount, delta), off, mount)
        assert a == pytest.approx(D(17), abs=1e-9)


def test_euler_yaw_subtraction_is_wrong_when_tilted():
    """Why the product: subtracting headings is ~1 deg off at 20 deg pitch, 20 deg bend."""
    q_wb = body(0.7, D(20), 0.0)
    q_s = sensor_q(q_wb, D(20), 0.0, 0.0)
    naive = wrap_pi_closed(yaw_from_quat(q_s) - yaw_from_quat(q_wb))
    assert abs(math.degrees(naive) - 20.0) > 0.5
    assert arm_angle_rad(q_wb, q_s, 0.0, 0.0) == pytest.approx(D(20), abs=1e-9)


def test_product_convention_matches_frames_module():
    a, b = body(0.3, 0.2, -0.1), body(-1.0, 0.05, 0.3)
    assert qmul(a, b) == pytest.approx(tuple(quat_multiply(a, b)), abs=1e-12)


# --------------------------------------------------------------------------- BNO055 rig


def bno_source(clock, bus, cfg=None, **kw):
    cfg = cfg or ArmsConfig(source="bno055")
    src = Bno055ArmSource(cfg, 4, bus_factory=lambda n: bus, monotonic=clock,
                          run_thread=False, **kw)
    src.start()
    return src


def drive(src, clock, seconds, body_q=(1.0, 0.0, 0.0, 0.0), every=0.02, setter=None):
    """Run the worker on the fake clock, calling latest() at 50 Hz; returns the last output.

    ``setter(u)`` (u = 0..1 through the run) moves the fake sensors before each worker pass
    (the validation rejects teleports faster than 2000 deg/s, as it should)."""
    t0 = clock()
    t_end = t0 + seconds
    next_latest = clock()
    out = None
    while clock() < t_end:
        if setter is not None:
            setter(min(1.0, (clock() - t0) / (0.8 * seconds)))
        wake = src.step()
        if clock() >= next_latest:
            q = body_q((clock() - t0) / seconds) if callable(body_q) else body_q
            out = src.latest(q, clock())
            next_latest += every
        target = min(wake, next_latest, t_end)
        if setter is not None:
            target = min(target, clock() + 0.005)
        if target > clock():
            clock.t = target
    return out


def ramp(a, b, u):
    return a + (b - a) * u


INIT_WRITES = [(0x3F, 0x20), (0x07, 0x00), (0x3D, 0x00), (0x3E, 0x00), (0x3F, 0x00),
               (0x3B, 0x00), (0x3D, 0x08)]


def test_init_sequence_order_timing_and_chip_check():
    clock = FakeClock()
    bus, sensors = make_rig(clock, booted=False)      # just powered on: NACK for 650 ms
    src = bno_source(clock, bus)
    drive(src, clock, 2.0)
    for s in sensors:
        assert s.writes == INIT_WRITES
        assert s.violations == []          # no access inside a mode-transition window
        assert s.resets == 1 and s.mode == 0x08
    ev = src.drain_events()
    assert sum("initialised (CHIP_ID 0xA0, firmware 3.11, IMUPLUS)" in e for e in ev) == 4
    h = src.health()
    assert h.n_ok == 4 and h.counters["reads_ok"] > 4 * 50


def test_ndof_mode_is_selected():
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    src = bno_source(clock, bus, ArmsConfig(source="bno055", mode="ndof"))
    drive(src, clock, 1.5)
    assert all(s.mode == 0x0C and s.writes[-1] == (0x3D, 0x0C) for s in sensors)


def test_wrong_chip_is_named_and_the_others_still_work():
    clock = FakeClock()
    mux = FakeTCA9548A()
    sensors = [FakeBNO055(clock, chip_id=0x12 if i == 2 else 0xA0) for i in range(4)]
    for i, s in enumerate(sensors):
        mux.attach(i, 0x28, s)
    src = bno_source(clock, FakeSMBus(mux, clock))
    out = drive(src, clock, 3.0)
    ev = [e for e in src.drain_events() if "initialisation failed" in e]
    assert len(ev) == 1      # reported once, although retried
    assert ev[0].startswith("arm 2 (ch 2, 0x28): initialisation failed: CHIP_ID reads 0x12")
    assert "\n" not in ev[0]
    assert out is not None and out.angle_rad[2] is None
    assert all(out.angle_rad[i] is not None for i in (0, 1, 3))
    assert sensors[2].writes == []        # never reset or configured a foreign chip


def test_four_sensors_two_addresses_are_routed_by_channel():
    clock = FakeClock()
    bus, sensors = make_rig(clock, channels=(0, 0, 1, 1), addresses=(0x28, 0x29, 0x28, 0x29))
    cfg = ArmsConfig(source="bno055", channels=(0, 0, 1, 1),
                     sensor_addresses=(0x28, 0x29, 0x28, 0x29))
    src = bno_source(clock, bus, cfg)
    drive(src, clock, 1.5)            # aligned: every arm reads neutral 0
    bends = [5.0, -7.0, 11.0, -13.0]
    for s, b in zip(sensors, bends, strict=True):
        s.set_attitude(sensor_q(body(0.0), D(b), 0.0, 0.0))
    out = drive(src, clock, 0.5)
    assert [math.degrees(a) for a in out.angle_rad] == pytest.approx(bends, abs=0.05)
    # every mux write is a single-channel mask, and consecutive reads of the two sensors
    # sharing a channel do not re-select it
    masks = [v for op, a, _r, v in bus.log if op == "write_byte"]
    assert set(masks) <= {0x00, 0x01, 0x02}
    reads = sum(op == "read_i2c_block_data" for op, *_ in bus.log)
    assert len(masks) < 0.75 * reads


def test_latest_never_touches_the_bus():
    clock = FakeClock()
    bus, _ = make_rig(clock)
    src = bno_source(clock, bus)
    drive(src, clock, 1.5)
    n = bus.io_count
    for k in range(1000):
        src.latest(body(0.01 * k, 0.1), clock())
    src.health()
    src.drain_events()
    assert bus.io_count == n


def test_heading_alignment_tilt_and_body_yaw():
    """Arms read body-relative angles whatever the IMUs' own heading references are."""
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    mounts = (45.0, 135.0, -135.0, -45.0)
    deltas = (0.0, 1.3, -2.9, 2.2)      # each IMU's world yaw vs PX4's
    neutral = (2.0, -1.0, 0.5, 0.0)

    def set_all(q_wb, bends):
        for s, m, d, n, b in zip(sensors, mounts, deltas, neutral, bends, strict=True):
            s.set_attitude(sensor_q(q_wb, D(n + b), D(m), d))

    q_ground = body(0.4, D(2), D(-1))
    set_all(q_ground, (0, 0, 0, 0))
    cfg = ArmsConfig(source="bno055", mount_yaw_offset_deg=mounts)
    src = bno_source(clock, bus, cfg, neutral_deg=neutral)
    out = drive(src, clock, 1.5, body_q=q_ground)
    assert [math.degrees(a) for a in out.angle_rad] == pytest.approx(neutral, abs=0.02)
    def q_fly(u):
        return body(ramp(0.4, -2.0, u), D(ramp(2, 15, u)), D(ramp(-1, -10, u)))

    def move(u):
        set_all(q_fly(u), [ramp(0.0, b, u) for b in (8, -4, 0, 20)])

    out = drive(src, clock, 2.0, body_q=lambda u: q_fly(min(1.0, u / 0.8)), setter=move)
    expect = [n + b for n, b in zip(neutral, (8, -4, 0, 20), strict=True)]
    assert [math.degrees(a) for a in out.angle_rad] == pytest.approx(expect, abs=0.02)


def test_yawing_vehicle_with_rigid_arms_reads_no_bend():
    """Body attitude is interpolated to the arm sample's time (reads at 100 Hz, latest 50)."""
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    src = bno_source(clock, bus)
    rate = 2.0       # rad/s, the whole vehicle yaws; each sensor follows the body exactly

    def q_at(t):
        return body(rate * (t - 100.0), D(5))

    def follow(_u):
        for s in sensors:
            s.set_attitude(q_at(clock()))

    follow(0.0)
    drive(src, clock, 1.5, body_q=lambda _u: q_at(clock()), setter=follow)
    worst, n_out = 0.0, 0
    t_end = clock() + 1.0
    next_latest = clock() + 0.005     # off the read grid: samples are 5-10 ms old
    while clock() < t_end:
        follow(0.0)
        wake = src.step()
        if clock() >= next_latest:
            out = src.latest(q_at(clock()), clock())
            assert out is not None and all(a is not None for a in out.angle_rad)
            assert 0.004 < clock() - out.t_s < 0.0101      # the sample is older than now
            worst = max(worst, max(abs(a) for a in out.angle_rad))
            n_out += 1
            next_latest += 0.02
        clock.t = max(clock.t, min(wake, next_latest))
    assert n_out >= 45
    # without interpolation a 5 ms old sample would read 2 rad/s * 5 ms = 0.57 deg
    assert math.degrees(worst) < 0.05


def test_range_clamp_and_implausible_angles():
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    src = bno_source(clock, bus, neutral_deg=(5.0, 0.0, 0.0, 0.0), range_deg=30.0)
    for s in sensors[:1]:
        s.set_attitude(sensor_q(body(0.0), D(5), 0.0, 0.0))
    drive(src, clock, 1.5)

    def move(u):
        sensors[0].set_attitude(sensor_q(body(0.0), D(5 + 36 * u), 0.0, 0.0))  # 6 past stop
        sensors[1].set_attitude(sensor_q(body(0.0), D(-55 * u), 0.0, 0.0))     # 25 past it

    out = drive(src, clock, 1.0, setter=move)
    assert math.degrees(out.angle_rad[0]) == pytest.approx(35.0, abs=1e-6)
    assert out.angle_rad[1] is None
    ev = src.drain_events()
    assert any(e.startswith("arm 1 (ch 1, 0x28): implausible angle -4") and
               "from neutral (stop at +-30)" in e for e in ev)
    assert src.health().counters["implausible"] > 0


def test_corrupted_reads_are_retried_then_counted():
    clock = FakeClock()
    bus, _ = make_rig(clock)
    src = bno_source(clock, bus)
    drive(src, clock, 1.5)
    h0 = src.health()
    bus.zeros_next(1)          # first attempt all zero, the retry is good
    drive(src, clock, 0.05)
    h1 = src.health()
    assert h1.counters["retries"] == h0.counters["retries"] + 1
    assert sum(a.total_failures for a in h1.arms) == sum(a.total_failures for a in h0.arms)
    bus.garbage_next(2)        # both attempts garbage: one failed read
    drive(src, clock, 0.05)
    h2 = src.health()
    assert sum(a.total_failures for a in h2.arms) == sum(a.total_failures for a in h0.arms) + 1
    err = [a.last_error for a in h2.arms if a.total_failures]
    assert err and ("norm" in err[0] or "zero" in err[0] or "jump" in err[0])
    assert h2.n_ok == 4        # one bad read is not a stale arm


def test_vanished_sensor_goes_stale_then_recovers_with_reinit():
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    cfg = ArmsConfig(source="bno055", reinit_backoff_s=1.0)
    src = bno_source(clock, bus, cfg)
    drive(src, clock, 1.5)
    src.drain_events()
    sensors[2].vanished = True
    out = drive(src, clock, 0.5)
    assert out.angle_rad[2] is None and all(out.angle_rad[i] is not None for i in (0, 1, 3))
    ev = src.drain_events()
    stale = [e for e in ev if "stale after" in e]
    assert len(stale) == 1 and stale[0].kind is EventKind.ARMS_FAULT
    assert stale[0].startswith("arm 2 (ch 2, 0x28): stale after 3 failed reads: I/O error: "
                               "NACK (errno 121, EREMOTEIO); the wrench estimator degrades to "
                               "odometry-only for it")
    h = src.health().arms[2]
    assert not h.ok and h.consecutive_failures >= 3 and "121" in h.last_error
    drive(src, clock, 3.0)                     # re-init attempts keep failing: logged once
    assert sum("initialisation failed" in e for e in src.drain_events()) <= 1
    # it comes back after a brown-out: full re-init (reset) and fresh alignment
    sensors[2].vanished = False
    sensors[2].power_cycle()
    sensors[2].set_attitude(sensor_q(body(0.0), D(0), 0.0, 1.0))   # new heading reference
    out = drive(src, clock, 3.0)
    assert out.angle_rad[2] == pytest.approx(0.0, abs=1e-3)
    ev = src.drain_events()
    assert any(e.startswith("arm 2 (ch 2, 0x28): initialised") for e in ev)
    assert [e.kind for e in ev if "recovered after" in e] == [EventKind.ARMS]
    assert all(e.kind is EventKind.ARMS for e in ev if "initialised" in e)
    assert sensors[2].resets == 2 and sensors[2].violations == []


def test_transient_outage_resumes_without_reset_and_keeps_alignment():
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    src = bno_source(clock, bus, ArmsConfig(source="bno055", reinit_backoff_s=0.5))
    drive(src, clock, 3.0)                      # > 100 good reads: soft recovery allowed
    drive(src, clock, 0.5, setter=lambda u: sensors[1].set_attitude(
        sensor_q(body(0.0), D(12 * u), 0.0, 0.0)))
    sensors[1].vanished = True                  # loose connector for 0.1 s: NACKs
    drive(src, clock, 0.1)
    sensors[1].vanished = False
    drive(src, clock, 2.0)
    out = drive(src, clock, 0.3)
    ev = src.drain_events()
    assert any(e.startswith("arm 1 (ch 1, 0x28): stale after 3 failed reads") for e in ev)
    assert any("arm 1 (ch 1, 0x28): resumed without a reset" in e for e in ev)
    assert all(s.resets == 1 for s in sensors)
    # still bent 12 deg: the heading alignment survived (a reset would re-zero it)
    assert math.degrees(out.angle_rad[1]) == pytest.approx(12.0, abs=0.05)


def test_all_arms_stale_means_odometry_only_and_back():
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    src = bno_source(clock, bus, ArmsConfig(source="bno055", reinit_backoff_s=0.5))
    drive(src, clock, 1.5)
    src.drain_events()
    bus.mux_dead = True
    assert drive(src, clock, 1.0) is None
    ev = src.drain_events()
    assert "all arm IMUs stale: the wrench estimator runs on odometry only" in ev
    bus.mux_dead = False
    out = drive(src, clock, 2.0)
    assert out is not None and all(a is not None for a in out.angle_rad)
    assert any(e.startswith("arm IMUs back: ") for e in src.drain_events())


def test_calibration_status_is_read_and_reported():
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    sensors[3].set_calib(sys=1, gyr=3, acc=2, mag=0)
    src = bno_source(clock, bus)
    drive(src, clock, 2.5)
    assert src.health().arms[3].calib == CalibStatus(1, 3, 2, 0)
    assert src.health().arms[0].calib == CalibStatus(0, 0, 0, 0)


def test_worker_stall_makes_samples_stale_in_latest():
    clock = FakeClock()
    bus, _ = make_rig(clock)
    src = bno_source(clock, bus)
    drive(src, clock, 1.5)
    clock.advance(0.3)                       # the worker did not run
    assert src.latest((1.0, 0.0, 0.0, 0.0), clock()) is None
    assert sum("no sample for" in e for e in src.drain_events()) == 4
    assert src.health().n_ok == 0


def test_no_body_attitude_gives_none():
    clock = FakeClock()
    bus, _ = make_rig(clock)
    src = bno_source(clock, bus)
    drive(src, clock, 1.5)
    assert src.latest(None, clock()) is None
    assert src.latest((0.0, 0.0, 0.0, 0.0), clock()) is None


def test_start_errors_are_one_line():
    def no_bus(n):
        raise FileNotFoundError(2, "No such file or directory")

    src = Bno055ArmSource(ArmsConfig(source="bno055", i2c_bus=7), bus_factory=no_bus)
    with pytest.raises(ArmSourceError, match=r"^arms: cannot open /dev/i2c-7: No such file"):
        src.start()
    clock = FakeClock()
    bus, _ = make_rig(clock)
    bus.mux_dead = True
    src = Bno055ArmSource(ArmsConfig(source="bno055"), bus_factory=lambda n: bus)
    with pytest.raises(ArmSourceError, match=r"^arms: no TCA9548A at 0x70 on /dev/i2c-1"):
        src.start()
    assert bus.closed


def test_threaded_source_runs_and_closes():
    """The real worker thread on the real clock (the fake chips boot immediately)."""
    bus, sensors = make_rig(time.monotonic)
    src = Bno055ArmSource(ArmsConfig(source="bno055"), bus_factory=lambda n: bus)
    src.start()
    try:
        deadline = time.monotonic() + 20.0
        out = None
        while time.monotonic() < deadline:
            out = src.latest((1.0, 0.0, 0.0, 0.0), time.monotonic())
            if out is not None and all(a is not None for a in out.angle_rad):
                break
            time.sleep(0.02)
        assert out is not None and all(a == pytest.approx(0.0, abs=1e-3)
                                       for a in out.angle_rad)
    finally:
        src.close()
    assert src._thread is None and bus.closed
    assert all(s.violations == [] for s in sensors)


# --------------------------------------------------------------------------- UDP feed

PKT = struct.Struct("<4sHHId4f")     # the sim's definition, written out independently


def pkt(seq_no, angles, t_s=1.0, magic=b"SNAR", version=1, n=4):
    vals = [math.nan if a is None else a for a in angles]
    return PKT.pack(magic, version, n, seq_no % (1 << 32), t_s, *vals)


def test_packet_decode():
    d = decode_arm_packet(pkt(7, [0.1, None, -0.2, 0.0], t_s=12.5))
    seq_no, t_s, a = d.seq, d.t_s, d.angle_rad
    assert seq_no == 7 and t_s == 12.5
    assert a[0] == pytest.approx(0.1) and a[1] is None and a[2] == pytest.approx(-0.2)
    assert PKT.size == 36


@pytest.mark.parametrize("data, kind", [
    (pkt(1, [0.0] * 4)[:20], "length"),
    (pkt(1, [0.0] * 4) + b"x", "length"),
    (pkt(1, [0.0] * 4, magic=b"SNAX"), "magic"),
    (pkt(1, [0.0] * 4, version=2), "version"),
    (pkt(1, [0.0] * 4, n=3), "n_arms"),
    (pkt(1, [0.0, math.inf, 0.0, 0.0]), "value"),
    (pkt(1, [0.0] * 4, t_s=math.nan), "value"),
])
def test_malformed_packets_are_counted_and_reported_once(data, kind):
    clock = FakeClock()
    src = UdpArmSource(ArmsConfig(source="udp"), monotonic=clock)
    src.feed(data)
    src.feed(data)
    assert src.health().counters[kind] == 2
    ev = src.drain_events()
    assert len(ev) == 1 and ev[0].startswith("arm feed: dropped a malformed packet")
    assert src.latest(None, clock()) is None


def test_feed_order_wrap_stale_and_restart():
    clock = FakeClock()
    src = UdpArmSource(ArmsConfig(source="udp"), monotonic=clock)
    src.feed(pkt(2**32 - 2, [0.1, 0.1, 0.1, 0.1]))
    src.feed(pkt(2**32 - 1, [0.2, 0.2, 0.2, 0.2]))
    src.feed(pkt(0, [0.3, None, 0.3, 0.3]))             # wrapped: newer
    src.feed(pkt(2**32 - 1, [0.9, 0.9, 0.9, 0.9]))      # late duplicate: dropped
    out = src.latest(None, clock())
    assert out.angle_rad[0] == pytest.approx(0.3) and out.angle_rad[1] is None
    assert src.health().counters["out_of_order"] == 1
    assert [a.ok for a in src.health().arms] == [True, False, True, True]
    src.feed(pkt(3, [0.3, None, 0.3, 0.3]))
    clock.advance(0.25)
    assert src.latest(None, clock()) is None
    ev = src.drain_events()
    assert any("no packet for 0.25 s; the wrench estimator degrades to odometry-only" in e
               for e in ev)
    src.feed(pkt(1, [0.05] * 4))                        # sender restarted: seq went back
    out = src.latest(None, clock())
    assert out.angle_rad[0] == pytest.approx(0.05)
    assert src.health().counters["restarts"] == 1
    assert "arm feed: back" in src.drain_events()


def test_udp_socket_end_to_end():
    src = UdpArmSource(ArmsConfig(source="udp", udp_port=0))   # 0: any free port (tests)
    src.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        addr = src.address
        tx.sendto(b"garbage", addr)
        tx.sendto(pkt(1, [0.01, 0.02, -0.03, None]), addr)
        deadline = time.monotonic() + 10.0
        out = None
        while time.monotonic() < deadline:
            out = src.latest(None, time.monotonic())
            if out is not None:
                break
            tx.sendto(pkt(1, [0.01, 0.02, -0.03, None]), addr)
            time.sleep(0.01)
        assert out is not None
        assert out.angle_rad[:3] == pytest.approx((0.01, 0.02, -0.03), abs=1e-7)
        assert out.angle_rad[3] is None
        assert src.health().counters["length"] == 1
    finally:
        tx.close()
        src.close()


def test_udp_bind_failure_is_one_line():
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))
    try:
        port = blocker.getsockname()[1]
        src = UdpArmSource(ArmsConfig(source="udp", udp_port=port))
        with pytest.raises(ArmSourceError, match=rf"^arms: cannot receive the arm feed on "
                                                  rf"127\.0\.0\.1:{port}"):
            src.start()
    finally:
        blocker.close()


def test_udp_feed_dead_arm_is_one_warning_and_recovery_is_one_line():
    """A NaN arm in the feed: after stale_after_s one 'stale' event, never per packet; a
    single NaN sample is a dropout, not a dead sensor; a valid angle again: 'recovered'."""
    import struct as _struct

    clock = [100.0]
    src = UdpArmSource(ArmsConfig(source="udp", udp_port=1), monotonic=lambda: clock[0])
    pack = _struct.Struct("<4sHHId4f").pack
    nan = float("nan")

    def feed(seq, angles):
        src.feed(pack(b"SNAR", 1, 4, seq, 0.0, *angles), ("127.0.0.1", 9))
        src.latest(None, clock[0])

    feed(1, (0.0, 0.0, 0.0, 0.0))
    src.drain_events()
    feed(2, (0.0, nan, 0.0, 0.0))             # one dropped sample
    clock[0] += 0.01
    feed(3, (0.0, 0.0, 0.0, 0.0))
    assert not [e for e in src.drain_events() if "arm 1" in e]
    for k in range(30):                       # 0.3 s of NaN for arm 1
        clock[0] += 0.01
        feed(4 + k, (0.0, nan, 0.0, 0.0))
    ev = [e for e in src.drain_events() if "arm 1" in e]
    assert len(ev) == 1 and "stale" in ev[0]
    clock[0] += 0.01
    feed(40, (0.0, 0.0, 0.0, 0.0))
    assert [e for e in src.drain_events() if "arm 1" in e] == ["arm 1 (udp): recovered"]


def test_arm_events_carry_their_kind_fault_or_not():
    """The daemon reads a line's severity from its kind, never from its words: a fault is
    ARMS_FAULT, a start or a recovery is ARMS (even "recovered after 1.0 s stale")."""
    clock = FakeClock()
    src = UdpArmSource(ArmsConfig(source="udp"), monotonic=clock)
    src.feed(pkt(1, [0.0] * 4), ("127.0.0.1", 9))
    src.feed(b"garbage")
    clock.advance(0.25)
    src.latest(None, clock())
    src.feed(pkt(2, [0.0] * 4), ("127.0.0.1", 9))
    src.latest(None, clock())
    got = [(e.kind, str(e).split(":")[0] + ":" + str(e).split(":")[1][:12])
           for e in src.drain_events()]
    assert [k for k, _ in got] == [EventKind.ARMS, EventKind.ARMS_FAULT, EventKind.ARMS_FAULT,
                                   EventKind.ARMS], got

"""Arm neutral calibration against the arm sources (fake clock) and the config write-back."""

from __future__ import annotations

import argparse
import math
import os
import random
import struct

import pytest
import yaml
from fakes.i2c import FakeClock, make_rig

from snamd.arm_calibrate import calibrate_arms, cmd_calibrate_arms, write_neutral_to_config
from snamd.bno055 import Bno055ArmSource
from snamd.calibration import CalibrationError
from snamd.config import ConfigError, load_config
from snamd.frames import quat_about_z_tuple as qz
from snamd.frames import quat_multiply_tuple as qmul
from snamd.imu_arms import ArmsConfig
from snamd.udp_arms import UdpArmSource

PKT = struct.Struct("<4sHHId4f")
LEVEL = (1.0, 0.0, 0.0, 0.0)


def pkt(seq_no, angles):
    return PKT.pack(b"SNAR", 1, 4, seq_no, 0.0, *[math.nan if a is None else a for a in angles])


class FeedRig:
    """A UDP arm source fed at 100 Hz on a fake clock; ``angles(t)`` gives the arm angles."""

    def __init__(self, angles, seed=0):
        self.clock = FakeClock()
        self.src = UdpArmSource(ArmsConfig(source="udp"), monotonic=self.clock)
        self.angles = angles
        self.rng = random.Random(seed)
        self.seq = 0
        self.t_next = self.clock()

    def sleep(self, dt):
        t_end = self.clock() + dt
        while self.t_next <= t_end:
            self.clock.t = self.t_next
            a = self.angles(self.clock())
            self.seq += 1
            self.src.feed(pkt(self.seq, [None if v is None else v + self.rng.gauss(0, 0.001)
                                         for v in a]))
            self.t_next += 0.01
        self.clock.t = t_end


def still():
    return (LEVEL, 0.001)


def test_still_vehicle_gives_the_rest_angles():
    rest = (0.05, -0.02, 0.0, 0.1)
    rig = FeedRig(lambda t: rest)
    out = calibrate_arms(rig.src, still, sleep=rig.sleep, monotonic=rig.clock)
    assert out == pytest.approx([math.degrees(a) for a in rest], abs=0.05)


def test_moving_arm_is_refused():
    rig = FeedRig(lambda t: (0.0, 0.03 * math.sin(6.0 * t), 0.0, 0.0))
    with pytest.raises(CalibrationError, match=r"^arm 1: moving during calibration"):
        calibrate_arms(rig.src, still, sleep=rig.sleep, monotonic=rig.clock)


def test_moving_vehicle_is_refused():
    rig = FeedRig(lambda t: (0.0,) * 4)
    with pytest.raises(CalibrationError, match=r"the vehicle is moving \(body rate 0\.200"):
        calibrate_arms(rig.src, lambda: (LEVEL, 0.2), sleep=rig.sleep, monotonic=rig.clock)
    rig2 = FeedRig(lambda t: (0.0,) * 4)
    t0 = rig2.clock()

    def tipping():
        return (qz(0.01 * (rig2.clock() - t0)), 0.001)   # creeping 0.6 deg/s (handled)

    with pytest.raises(CalibrationError, match=r"attitude changed by 1\.0 deg \(> 1\)"):
        calibrate_arms(rig2.src, tipping, sleep=rig2.sleep, monotonic=rig2.clock,
                       duration_s=5.0)


def test_no_attitude_is_refused():
    rig = FeedRig(lambda t: (0.0,) * 4)
    with pytest.raises(CalibrationError, match=r"no attitude from the autopilot"):
        calibrate_arms(rig.src, lambda: None, sleep=rig.sleep, monotonic=rig.clock,
                       warmup_s=0.1)


def test_dead_arm_in_the_feed_is_refused():
    rig = FeedRig(lambda t: (0.0, 0.0, None, 0.0))
    with pytest.raises(CalibrationError, match=r"^arm 2: only 0 valid samples"):
        calibrate_arms(rig.src, still, sleep=rig.sleep, monotonic=rig.clock, warmup_s=0.2)


# --------------------------------------------------------------------------- with the BNO055


def bno_rig(**cfg_kw):
    clock = FakeClock()
    bus, sensors = make_rig(clock)
    src = Bno055ArmSource(ArmsConfig(source="bno055", **cfg_kw), bus_factory=lambda n: bus,
                          monotonic=clock, run_thread=False)
    src.start()

    def sleep(dt):
        t_end = clock() + dt
        while True:
            wake = src.step()
            if wake >= t_end:
                break
            clock.t = max(clock.t, wake)
        clock.t = t_end

    return clock, src, sensors, sleep


def test_bno055_calibration_checks_gyro_status_and_dead_sensors():
    clock, src, sensors, sleep = bno_rig()
    for s in sensors:
        s.set_calib(3, 3, 3, 0)
    sensors[1].set_calib(0, 0, 3, 0)
    with pytest.raises(CalibrationError) as ei:
        calibrate_arms(src, still, sleep=sleep, monotonic=clock)
    assert str(ei.value).startswith("arm 1 (ch 1, 0x28): BNO055 gyroscope not calibrated "
                                    "(CALIB_STAT gyr 0 < 1)")
    sensors[1].set_calib(3, 3, 3, 0)
    sensors[3].vanished = True
    with pytest.raises(CalibrationError) as ei:
        calibrate_arms(src, still, sleep=sleep, monotonic=clock)
    msg = str(ei.value)
    assert msg.startswith("arm 3 (ch 3, 0x28): only ") and "is its IMU alive?" in msg
    assert "(last error: I/O error: NACK (errno 121, EREMOTEIO))" in msg and "\n" not in msg


def test_bno055_still_arms_read_their_aligned_neutral():
    clock, src, sensors, sleep = bno_rig()
    for s in sensors:
        s.set_calib(3, 3, 3, 0)
        s.set_attitude(qmul(qz(1.0), qz(0.3)))
    out = calibrate_arms(src, lambda: (qz(1.0), 0.0), sleep=sleep, monotonic=clock)
    assert out == pytest.approx((0.0,) * 4, abs=0.01)


# --------------------------------------------------------------------------- config file


def test_write_neutral_keeps_other_keys_and_is_atomic(tmp_path):
    p = tmp_path / "snamd.yaml"
    p.write_text("# a comment\nprofile: snamd\nvehicle:\n  mass_kg: 1.3\n"
                 "thresholds:\n  f_contact_n: 1.7\narms:\n  source: bno055\n"
                 "daemon:\n  mode: drone\n")
    os.chmod(p, 0o640)
    write_neutral_to_config(p, (1.234567, -2.0, 0.5, 0.0))
    data = yaml.safe_load(p.read_text())
    assert data["vehicle"] == {"mass_kg": 1.3, "arm_neutral_deg": [1.235, -2.0, 0.5, 0.0]}
    assert data["thresholds"] == {"f_contact_n": 1.7}
    assert data["arms"] == {"source": "bno055"} and data["daemon"] == {"mode": "drone"}
    assert list(data)[:2] == ["profile", "vehicle"]            # order kept
    assert os.listdir(tmp_path) == ["snamd.yaml"]              # no temp file left behind
    assert p.stat().st_mode & 0o777 == 0o640
    core = {k: v for k, v in data.items() if k not in ("arms", "daemon")}
    (tmp_path / "core.yaml").write_text(yaml.safe_dump(core))
    assert load_config(tmp_path / "core.yaml").vehicle.arm_neutral_deg == (1.235, -2.0, 0.5, 0.0)


def test_write_neutral_creates_a_missing_file(tmp_path):
    p = tmp_path / "new.yaml"
    write_neutral_to_config(p, (0.0, 1.0, 2.0, 3.0))
    assert yaml.safe_load(p.read_text()) == {"vehicle": {"arm_neutral_deg": [0.0, 1.0, 2.0,
                                                                            3.0]}}


def test_write_neutral_refuses_an_invalid_result_without_touching_the_file(tmp_path):
    p = tmp_path / "snamd.yaml"
    text = "vehicle:\n  arm_range_deg: 10\n"
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"not written: vehicle\.arm_neutral_deg\[0\]: 12"):
        write_neutral_to_config(p, (12.0, 0.0, 0.0, 0.0))
    assert p.read_text() == text
    p.write_text("vehicle: [1, 2\n")
    with pytest.raises(ConfigError, match=r"is not valid YAML"):
        write_neutral_to_config(p, (0.0,) * 4)


def test_cmd_calibrate_arms_config_errors(tmp_path, capsys):
    p = tmp_path / "snamd.yaml"
    p.write_text("arms:\n  source: none\n")
    assert cmd_calibrate_arms(argparse.Namespace(config=str(p)), lambda: None) == 2
    assert "arms.source is none" in capsys.readouterr().err
    p.write_text("arms:\n  source: bno055\n  mux_address: 5\n")
    assert cmd_calibrate_arms(argparse.Namespace(config=str(p)), lambda: None) == 2
    err = capsys.readouterr().err
    assert "arms.mux_address" in err and err.count("\n") == 1

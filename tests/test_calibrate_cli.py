"""``snamd calibrate-arms`` end to end: PX4's attitude over MAVLink, the arms over the sim feed."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from sim_bridge.demo import free_udp_port


@pytest.fixture
def autopilot(tmp_path):
    mav, arm = free_udp_port(), free_udp_port()
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge.mavlink_autopilot", "--world", "box",
                          "--target", f"udp:127.0.0.1:{mav}", "--bind",
                          f"127.0.0.1:{free_udp_port()}", "--arm-feed", f"127.0.0.1:{arm}",
                          "--seed", "0"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    time.sleep(0.3)
    yield mav, arm
    p.terminate()
    p.wait(timeout=10)


def _config(tmp_path, mav, arm, source="udp"):
    cfg = tmp_path / "snamd.yaml"
    cfg.write_text(yaml.safe_dump({
        "profile": "snamd",
        "daemon": {"mode": "drone", "connection": f"udpin://127.0.0.1:{mav}",
                   "connect_timeout_s": 10},
        "arms": {"source": source, "udp_port": arm},
        "vehicle": {"arm_neutral_deg": [0.0, 0.0, 0.0, 0.0]},
    }))
    return cfg


def _run(*args):
    return subprocess.run([sys.executable, "-m", "snamd.cli", "calibrate-arms", *args],
                          capture_output=True, text=True, timeout=60)


def test_calibrate_arms_writes_the_measured_rest_angles(tmp_path, autopilot):
    mav, arm = autopilot
    cfg = _config(tmp_path, mav, arm)
    r = _run("--config", str(cfg), "--duration", "2")
    assert r.returncode == 0, r.stderr + r.stdout
    neutral = yaml.safe_load(cfg.read_text())["vehicle"]["arm_neutral_deg"]
    # the sim's arms read their bias at rest (seed 0: drawn once from N(0, 0.5 deg)); the
    # same values the lock-step sim's hover calibration finds, to within the noise
    from sim_bridge.sensors import Sensors
    from sim_bridge.sim_config import SimConfig
    from snamd.config import load_config
    veh = load_config(None).vehicle
    bias = np.degrees(Sensors(SimConfig().sensors, veh, 0, height_m=0.7).arm_bias_rad)
    assert neutral == pytest.approx(list(bias), abs=0.15)
    # the rest of the file is kept
    data = yaml.safe_load(cfg.read_text())
    assert data["arms"]["udp_port"] == arm and data["daemon"]["mode"] == "drone"


def test_calibrate_arms_dry_run_leaves_the_file(tmp_path, autopilot):
    mav, arm = autopilot
    cfg = _config(tmp_path, mav, arm)
    before = cfg.read_text()
    r = _run("--config", str(cfg), "--duration", "2", "--dry-run")
    assert r.returncode == 0, r.stderr
    assert "dry run" in r.stdout and cfg.read_text() == before


def test_calibrate_arms_without_arm_sensors_is_a_one_line_error(tmp_path):
    cfg = _config(tmp_path, free_udp_port(), free_udp_port(), source="none")
    r = _run("--config", str(cfg))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "arms.source is none" in r.stderr


def test_calibrate_arms_without_autopilot_fails_cleanly(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"daemon": {"connection": f"udpin://127.0.0.1:"
                                              f"{free_udp_port()}", "connect_timeout_s": 1},
                                   "arms": {"source": "udp", "udp_port": free_udp_port()}}))
    r = _run("--config", str(cfg))
    assert r.returncode == 1
    assert "no autopilot heard" in r.stderr

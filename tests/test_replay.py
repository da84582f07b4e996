"""snamd replay: a recorded lock-step mission replays to the same map, byte for byte."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from snamd.config import load_config
from snamd.core import Core
from snamd.map_writer import read_ply_points
from snamd.recorder import RECORDING_NAME, FlightRecorder, read_recording
from snamd.replay import add_replay_arguments, cmd_replay, replay, replay_config
from snamd.types import EndReason

pytest.importorskip("mujoco")
from sim_bridge.mission import run_sim  # noqa: E402
from sim_bridge.worlds import load_world  # noqa: E402

FLIGHT_S = 20.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short box mission, recorded the way ``snamd sim`` records (run_sim's default)."""
    out = tmp_path_factory.mktemp("flight")
    res = run_sim(load_world("box"), load_config(None), out, max_time_s=FLIGHT_S,
                  write_png=False)
    assert len(res.map_points) > 20, "the mission must map something to be a real test"
    return out


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_replay_arguments(p)
    return p.parse_args(list(argv))


def test_run_sim_records_by_default_every_tick(flight: Path) -> None:
    rec = read_recording(flight / RECORDING_NAME)
    assert not rec.truncated and rec.exact
    assert rec.meta["source"] == "sim" and rec.meta["world"] == "box" and rec.meta["seed"] == 0
    # the calibrated neutral angles actually flown are in the recorded config
    flown = json.loads((flight / "metrics.json").read_text())
    assert rec.meta["config"]["vehicle"]["arm_neutral_deg"] == flown["arm_neutral_deg"]
    assert any(a != 0.0 for a in flown["arm_neutral_deg"])
    rows = (flight / "trajectory.csv").read_text().splitlines()[1:]
    assert len(rec.steps) == len(rows)
    ply = read_ply_points(flight / "map.ply")
    assert ply.shape == rec.map_points().shape
    np.testing.assert_allclose(ply, rec.map_points(), atol=5e-6)   # PLY keeps 5 decimals


def test_recorded_inputs_give_every_recorded_output_bit_for_bit(flight: Path) -> None:
    rec = read_recording(flight / RECORDING_NAME)
    core = Core(rec.config())
    for s in rec.steps:
        got = core.step(s.t_s, s.odom, s.arms, s.armed)
        assert got.setpoint == s.output.setpoint, s.seq
        assert got.state == s.output.state and got.end_reason == s.output.end_reason
        assert got.wrench == s.output.wrench
        np.testing.assert_array_equal(got.new_map_points, s.output.new_map_points)


def test_replay_with_own_config_reproduces_map_ply_byte_for_byte(
        flight: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "replay"
    assert cmd_replay(_args(str(flight / RECORDING_NAME), "--out", str(out), "--quiet")) == 0
    assert (out / "map.ply").read_bytes() == (flight / "map.ply").read_bytes()
    rep = json.loads((out / "replay.json").read_text())
    assert rep["own_config"] and rep["map_matches_recording"] is True
    assert rep["step_mismatches"] == 0 and rep["flight_map_ply_identical"] is True
    assert rep["final_flush_points"] == 0 and rep["end_reason"] == "max_time"
    assert not rep["recording_truncated"]
    for name in ("trajectory.csv", "metrics.json"):
        assert (out / name).is_file()
    traj = (out / "trajectory.csv").read_text().splitlines()
    assert len(traj) == len((flight / "trajectory.csv").read_text().splitlines())
    m = json.loads((out / "metrics.json").read_text())
    flown = json.loads((flight / "metrics.json").read_text())
    assert m["map"]["points"] == flown["map"]["points"]
    assert m["map"]["map_bytes"] == flown["map"]["map_bytes"]
    assert m["flight_time_s"] == pytest.approx(flown["flight_time_s"])
    # the world is bundled: the ground-truth metrics are the flight's too
    assert m["map"]["precision"] == flown["map"]["precision"] is not None
    assert m["map"]["mean_error_m"] == flown["map"]["mean_error_m"]
    assert m["end_reason"] == "max_time" and m["loop_closed"] is False
    bbox = m["map_bbox"]
    pts = read_ply_points(out / "map.ply")
    assert bbox["min_m"] == pytest.approx(pts.min(axis=0).tolist(), abs=1e-5)
    assert "identical" in capsys.readouterr().out


def test_replay_with_the_thesis_profile_keeps_the_vehicle_calibration(
        flight: Path, tmp_path: Path) -> None:
    rec = read_recording(flight / RECORDING_NAME)
    cfg, own = replay_config(rec, "thesis")
    assert not own and cfg.profile == "thesis" and cfg.mapping.mapper == "block"
    assert list(cfg.vehicle.arm_neutral_deg) == rec.meta["config"]["vehicle"]["arm_neutral_deg"]
    res = replay(rec, tmp_path / "thesis", profile="thesis", write_png=False)
    rep = res.report
    assert rep["replay_profile"] == "thesis" and rep["map_matches_recording"] is None
    assert rep["step_mismatches"] is None and rep["steps"] == len(rec.steps)
    assert json.loads((tmp_path / "thesis" / "metrics.json").read_text())["profile"] == "thesis"
    # a config file overlays the profile; the recorded calibration still wins
    yml = tmp_path / "c.yaml"
    yml.write_text("vehicle:\n  arm_neutral_deg: [1, 2, 3, 4]\nthresholds:\n  f_map_n: 2.0\n")
    cfg2, own2 = replay_config(rec, None, yml)
    assert not own2 and cfg2.profile == "snamd" and cfg2.thresholds.f_map_n == 2.0
    assert cfg2.vehicle.arm_neutral_deg == cfg.vehicle.arm_neutral_deg


def test_truncated_recording_replays_to_its_end_and_recovers_withheld_points(
        flight: Path, tmp_path: Path) -> None:
    data = (flight / RECORDING_NAME).read_bytes()
    cut = tmp_path / "crashed" / RECORDING_NAME
    cut.parent.mkdir()
    cut.write_bytes(data[: int(len(data) * 0.6)])      # the flight died here
    crashed = read_recording(cut)
    assert crashed.truncated and 0 < len(crashed.steps) < len(read_recording(
        flight / RECORDING_NAME).steps)
    crashed_map = crashed.map_points()                 # all the crashed flight could have
    assert len(crashed_map) > 0

    res = replay(cut, tmp_path / "r", write_png=False)
    rep = res.report
    assert rep["recording_truncated"] and any("ends early" in n for n in rep["notes"])
    assert rep["map_matches_recording"] is True and rep["step_mismatches"] == 0
    assert rep["final_flush_points"] > 0              # the points the mapper still held
    got = read_ply_points(tmp_path / "r" / "map.ply")
    assert len(got) == len(crashed_map) + rep["final_flush_points"]
    np.testing.assert_allclose(got[: len(crashed_map)], crashed_map, atol=5e-6)

    res2 = replay(cut, tmp_path / "r2", final_flush=False, write_png=False)
    assert res2.report["final_flush_points"] == 0
    assert len(read_ply_points(tmp_path / "r2" / "map.ply")) == len(crashed_map)


def test_stops_and_flushes_are_replayed_as_core_calls(tmp_path: Path) -> None:
    """A daemon-style recording: Core.stop and Core.flush_map are inputs too."""
    from snamd.types import ArmAngles, Odometry

    cfg = load_config(None)
    core = Core(cfg)
    path = tmp_path / "d" / RECORDING_NAME
    path.parent.mkdir()
    rec = FlightRecorder(path, cfg, source="daemon", threaded=True)
    for i in range(100):
        t = 0.02 * i
        o = Odometry(t, (0.002 * i, 0.0, 1.0), (0.1, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0)
        a = ArmAngles(t, (0.0, 0.0, 0.0, 0.0))
        rec.record_step(t, o, a, i > 5, core.step(t, o, a, i > 5))
        if i == 80:
            core.stop(t, EndReason.STOPPED)
            rec.record_stop(t, EndReason.STOPPED)
    rec.record_flush(2.0, core.flush_map())
    rec.record_event(2.0, "link", "disarmed")
    rec.close()
    res = replay(path, tmp_path / "out", write_png=False)
    rep = res.report
    assert (rep["steps"], rep["stops"], rep["flushes"], rep["events"]) == (100, 1, 1, 1)
    assert rep["step_mismatches"] == 0 and rep["map_matches_recording"] is True
    assert rep["end_reason"] == "stopped" and rep["world"] is None
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["map"]["precision"] is None                 # no world: no ground truth


@pytest.mark.parametrize("case", ["missing", "garbage", "out-is-file", "out-is-flight",
                                  "bad-config"])
def test_bad_input_is_one_line_and_exit_2(flight: Path, tmp_path: Path, case: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    log = str(flight / RECORDING_NAME)
    out = str(tmp_path / "o")
    extra: list[str] = []
    if case == "missing":
        log = str(tmp_path / "nope.mcap")
    elif case == "garbage":
        (tmp_path / "g.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 50)
        log = str(tmp_path / "g.mcap")
    elif case == "out-is-file":
        (tmp_path / "o").write_text("x")
    elif case == "out-is-flight":
        out = str(flight)
    elif case == "bad-config":
        (tmp_path / "c.yaml").write_text("thresholds:\n  f_map_n: -3\n")
        extra = ["--config", str(tmp_path / "c.yaml")]
    before = (flight / "map.ply").read_bytes()
    assert cmd_replay(_args(log, "--out", out, *extra)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("snamd: error: ") and "\n" not in err
    assert "Traceback" not in err
    assert (flight / "map.ply").read_bytes() == before

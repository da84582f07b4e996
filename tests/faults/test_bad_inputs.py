"""Fault 9: malformed configuration, world files and recordings are one-line errors (exit 2).

Each case runs the real command line (``python -m snamd.cli ...``) in a subprocess and
checks what an operator sees: exit code 2, exactly one line on stderr starting
``snamd: error:`` that names the file and what is wrong with it, and no stack trace.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CONFIGS = {   # name -> (YAML text, a word the error must contain)
    "yaml_syntax": ("daemon:\n  mode: [sim\n", "YAML"),
    "wrong_type": ("daemon:\n  odom_timeout_s: fast\n", "daemon.odom_timeout_s"),
    "out_of_range": ("daemon:\n  loop_stall_s: 99\n", "daemon.loop_stall_s"),
    "unknown_key": ("daemon:\n  odom_timeout: 0.2\n", "odom_timeout"),
    "unknown_section": ("deamon:\n  mode: sim\n", "deamon"),
    "bad_choice": ("arms:\n  source: i2c\n", "arms.source"),
    "not_a_mapping": ("- daemon\n- arms\n", "mapping"),
    "bad_geofence": ("daemon:\n  geofence_min_enu_m: [1, 1, 1]\n"
                     "  geofence_max_enu_m: [0, 2, 2]\n", "geofence"),
    "binary_garbage": ("\x00\x01\x02\xff\xfe", ""),
}

# snamd.config.read_yaml catches OSError but not UnicodeDecodeError: a file that is not
# UTF-8 text is a stack trace (exit 1). Reported to the lead; remove the marks when fixed.

WORLDS = {
    "yaml_syntax": ("name: w\nobstacles: [\n", "YAML"),
    "empty": ("", "mapping"),
    "wrong_type": ("name: w\nstart: here\nobstacles: []\n", "start"),
    "unknown_key": ("name: w\nstart: [0, 0, 0]\nobstacles: []\nwals: []\n", "wals"),
    "short_polygon": ("name: w\nstart: [0, 0, 0]\nobstacles:\n  - name: b\n"
                      "    polygon: [[1, 0], [2, 0]]\n", "polygon"),
    "non_finite": ("name: w\nstart: [.nan, 0, 0]\nobstacles: []\n", "start"),
    "binary_garbage": ("\x00\x01\x02\xff\xfe", ""),
}


def _cli(*args: str, cwd: Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "snamd.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout_s)


def assert_one_line_error(r: subprocess.CompletedProcess, *must: str) -> str:
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stdout[-500:], err[-2000:])
    assert "Traceback" not in r.stderr + r.stdout, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("snamd: error: "), lines[0]
    for word in must:
        assert word.lower() in lines[0].lower(), (word, lines[0])
    return lines[0]


def _cases(table: dict) -> list:
    return sorted(table)


@pytest.mark.parametrize("case", _cases(CONFIGS))
def test_run_with_a_bad_config_is_one_line(tmp_path, case):
    text, word = CONFIGS[case]
    p = tmp_path / f"{case}.yaml"
    p.write_bytes(text.encode("latin-1"))
    assert_one_line_error(_cli("run", "--config", str(p), cwd=tmp_path), p.name, word)


def test_run_with_a_missing_config_is_one_line(tmp_path):
    assert_one_line_error(_cli("run", "--config", "nope.yaml", cwd=tmp_path), "nope.yaml")


@pytest.mark.parametrize("command", ["sim", "demo"])
@pytest.mark.parametrize("case", _cases(WORLDS))
def test_sim_and_demo_with_a_bad_world_are_one_line(tmp_path, command, case):
    text, word = WORLDS[case]
    p = tmp_path / f"{case}.yaml"
    p.write_bytes(text.encode("latin-1"))
    r = _cli(command, "--world", str(p), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert_one_line_error(r, p.name, word)
    assert not (tmp_path / "out" / "sim").exists()      # the demo started no process


def test_demo_with_a_bad_config_is_one_line_before_any_process(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(CONFIGS["out_of_range"][0])
    r = _cli("demo", "--config", str(p), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert_one_line_error(r, "bad.yaml", "daemon.loop_stall_s")
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> bytes:
    """A real (lock-step) flight recording, 4 s of the box mission, in many chunks (its
    clock advances 10 ms per look, so it commits a chunk about every 50 records)."""
    import itertools

    from sim_bridge.mission import run_sim
    from sim_bridge.worlds import load_world
    from snamd.config import load_config
    from snamd.recorder import FlightRecorder

    ticks = itertools.count()

    def factory(out: Path, cfg) -> FlightRecorder:
        return FlightRecorder(out / "recording.mcap", cfg, source="sim", threaded=False,
                              clock=lambda: next(ticks) * 0.01)

    out = tmp_path_factory.mktemp("rec")
    run_sim(load_world("box"), load_config(None), out, max_time_s=4.0, write_png=False,
            recorder_factory=factory)
    return (out / "recording.mcap").read_bytes()


def _cut_before_meta(recording: bytes, tmp: Path) -> bytes:
    """The longest prefix that does not yet hold the meta record."""
    from snamd.recorder import RecordingError, read_recording

    p = tmp / "probe.mcap"
    last_bad = 8
    for n in range(8, len(recording), 16):
        p.write_bytes(recording[:n])
        try:
            read_recording(p)
        except RecordingError:
            last_bad = n
            continue
        break
    return recording[:last_bad]


def _garbage(n: int) -> bytes:
    import random

    rng = random.Random(5)
    return bytes(rng.randrange(256) for _ in range(n))


@pytest.mark.parametrize("case", ["empty", "garbage", "magic_then_garbage", "cut_in_header",
                                  "cut_before_meta", "other_mcap_profile", "text_file"])
def test_replay_of_a_bad_recording_is_one_line(tmp_path, recording, case):
    data = {
        "empty": b"",
        "garbage": _garbage(4096),
        "magic_then_garbage": recording[:8] + _garbage(4096),
        "cut_in_header": recording[:12],
        "cut_before_meta": _cut_before_meta(recording, tmp_path),
        "other_mcap_profile": recording.replace(b"snamd", b"xxxxx", 1),
        "text_file": b"time,x,y\n0,1,2\n",
    }[case]
    p = tmp_path / "bad.mcap"
    p.write_bytes(data)
    r = _cli("replay", str(p), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert_one_line_error(r, "bad.mcap")


def test_replay_of_a_missing_recording_is_one_line(tmp_path):
    r = _cli("replay", "nope.mcap", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert_one_line_error(r, "nope.mcap")


def test_replay_of_a_recording_cut_mid_flight_replays_to_the_cut(tmp_path, recording):
    """A crash's recording (no footer) is not bad input: it replays up to its end."""
    from snamd.recorder import read_recording

    p = tmp_path / "cut.mcap"
    p.write_bytes(recording[: len(recording) * 2 // 3])
    rec = read_recording(p)
    assert rec.truncated and len(rec.steps) > 50
    r = _cli("replay", str(p), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert "recording ends early" in r.stdout
    assert f"steps {len(rec.steps)}," in r.stdout

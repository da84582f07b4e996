"""A clean, prompt stop on SIGTERM and SIGINT: real processes, real signals.

``snamd run`` must end within 2 s of the signal in every phase (connecting, the sim's
take-off and hover calibration, waiting for the pilot, flying) with exit 0 and one log
line; ``snamd sim`` and ``snamd demo`` must end a mission in flight through the core's
stop (end reason ``stopped``) and still write every mission file, exit 0, no traceback.
The 2 s is the requirement itself (issue 16), not a tuned figure; each test prints its
measured time (``-s``): 0.1-1.5 s while connecting or waiting, 0.7-0.8 s in flight at 1x
on this 2-core VM shared with other jobs.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from faults.scenarios import autopilot_lines, wait_autopilot_line
from test_e2e_daemon import _start, _wait_line, _wait_mission_time

from sim_bridge.demo import free_udp_port
from snamd.map_writer import read_ply_points

STOP_WITHIN_S = 2.0          # issue 16: a signal in any phase ends the daemon within 2 s
SNAMD = [sys.executable, "-m", "snamd.cli"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


class _Lines:
    """A child's merged output, read on a thread so the child never blocks on a pipe."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._t.start()

    def _read(self, stream) -> None:
        for raw in iter(stream.readline, b""):
            self.lines.append(raw.decode(errors="replace").rstrip())

    def wait_for(self, pattern: str, proc: subprocess.Popen, timeout_s: float,
                 accept=lambda m: True) -> re.Match:
        """The first line matching ``pattern`` (and ``accept``), polled."""
        rx = re.compile(pattern)
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for line in list(self.lines):
                m = rx.search(line)
                if m and accept(m):
                    return m
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no line matching {pattern!r}:\n" + "\n".join(self.lines[-30:]))

    def text(self) -> str:
        self._t.join(timeout=5)
        return "\n".join(self.lines)


def _signal_and_time(proc: subprocess.Popen, sig: signal.Signals, *, group: bool = False,
                     timeout_s: float = 60.0) -> float:
    """Send ``sig`` (to the process group, as a terminal's Ctrl-C does, if ``group``);
    seconds until the process has exited (polled; it is killed after ``timeout_s``)."""
    t0 = time.monotonic()
    if group:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"still running {timeout_s:g} s after {sig.name}") from None
    return time.monotonic() - t0


def _ply_count(path: Path) -> int:
    """The vertex count of an ASCII map.ply, checked against its body: a complete file."""
    text = path.read_text()
    header, _, body = text.partition("end_header\n")
    declared = int(re.search(r"^element vertex (\d+)$", header, re.M).group(1))
    rows = [ln for ln in body.splitlines() if ln.strip()]
    assert len(rows) == declared, (declared, len(rows))
    assert len(read_ply_points(path)) == declared
    return declared


# ---------------------------------------------------------------------- snamd run: connecting


def _daemon_config(tmp_path: Path, **daemon) -> Path:
    """A sim-mode config on a UDP port where nothing answers."""
    cfg = {"profile": "snamd",
           "daemon": {"mode": "sim", "connection": f"udpin://127.0.0.1:{free_udp_port()}",
                      **daemon},
           "arms": {"source": "udp", "udp_host": "127.0.0.1", "udp_port": free_udp_port()}}
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.parametrize("sig, wait_rx, daemon", [
    (signal.SIGTERM, r"snamd daemon: mode sim", {}),                      # first heartbeat
    (signal.SIGINT, r"snamd daemon: mode sim", {}),
    (signal.SIGTERM, r"no autopilot heard .*; retrying", {"connect_timeout_s": 1.0}),
], ids=["heartbeat-SIGTERM", "heartbeat-SIGINT", "retry-pause-SIGTERM"])
def test_run_stops_promptly_while_connecting(tmp_path, sig, wait_rx, daemon):
    cfg = _daemon_config(tmp_path, **daemon)
    proc = subprocess.Popen([*SNAMD, "run", "--config", str(cfg), "--mission-dir",
                             str(tmp_path / "mission")], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, env=ENV)
    out = _Lines(proc)
    try:
        out.wait_for(wait_rx, proc, 30.0)
        time.sleep(0.3)        # into the wait (first_autopilot, or the pause before retrying)
        dt = _signal_and_time(proc, sig)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = out.text()
    print(f"{sig.name} while connecting: exit after {dt:.2f} s")
    assert proc.returncode == 0, text
    assert dt < STOP_WITHIN_S, text
    assert len(re.findall(rf"{sig.name} while connecting: stopping \(exit 0\)", text)) == 1, text
    assert "Traceback" not in text
    assert not (tmp_path / "mission").exists()      # no mission, no mission folder


# ---------------------------------------------------------------------- snamd run: other phases


def _daemon_stops(run, sig: signal.Signals, phase: str) -> float:
    """Signal the demo's daemon process; its time to exit, after the common checks."""
    try:
        dt = _signal_and_time(run.dm, sig)
        rc = run.wait(10.0)
    finally:
        run.stop_autopilot()
    text = "\n".join(run.lines)
    print(f"{sig.name} while {phase}: exit after {dt:.2f} s")
    assert rc == 0, text[-3000:]
    assert dt < STOP_WITHIN_S, text[-3000:]
    assert len(re.findall(rf"{sig.name} while {re.escape(phase)}: stopping", text)) == 1, \
        text[-3000:]
    assert "Traceback" not in text
    return dt


def test_run_stops_promptly_during_the_hover_calibration_and_holds(tmp_path):
    run = _start(tmp_path, "calibrating", hover_calibration_s=20.0)   # ~7 s of wall at 3x
    _wait_line(run, r"calibrating the arms' neutral angles", 60.0)
    time.sleep(0.5)
    _daemon_stops(run, signal.SIGTERM, "calibrating the arms (hover)")
    assert not any("mission started" in line for line in run.lines)


def test_run_stops_promptly_during_the_take_off_and_holds_there(tmp_path):
    run = _start(tmp_path, "takeoff", speed=1.0)        # 1x: the climb takes seconds
    _wait_line(run, r"taking off to", 60.0)
    assert wait_autopilot_line(run, r"-> AUTO\.TAKEOFF", 20.0), autopilot_lines(run)[-10:]
    _daemon_stops(run, signal.SIGINT, "taking off")
    log = (run.simdir / "autopilot.log").read_text()
    assert "AUTO.TAKEOFF -> AUTO.LOITER (commanded)" in log, log[-2000:]   # Hold, mid-climb


def test_run_stops_promptly_while_waiting_for_the_pilot_and_sends_nothing(tmp_path):
    run = _start(tmp_path, "pilot-wait", speed=1.0, mode="drone", missions=1)
    _wait_line(run, r"waiting for the pilot", 60.0)
    time.sleep(0.5)
    _daemon_stops(run, signal.SIGTERM, "waiting for the pilot")
    log = (run.simdir / "autopilot.log").read_text()
    assert "(commanded)" not in log                   # the pilot's vehicle: no command
    assert not (run.out / "metrics.json").exists()


def test_run_stops_promptly_in_flight_holds_and_writes_every_file(tmp_path):
    # at 1x, as on the drone: the sim autopilot at 3x takes a third of this 2-core VM's CPU
    # from the wind-up (map.png is ~0.4 s of CPU)
    run = _start(tmp_path, "flying", speed=1.0)
    _wait_mission_time(run, 10.0)
    _daemon_stops(run, signal.SIGINT, "flying the mission")
    m = json.loads((run.out / "metrics.json").read_text())
    assert m["end_reason"] == "stopped" and m["end"] == "SIGINT" and m["end_action"] == "hold"
    assert _ply_count(run.out / "map.ply") == m["map_points"]
    for f in ("map.png", "trajectory.csv", "recording.mcap", "log.txt"):
        assert (run.out / f).stat().st_size > 0, f


# ---------------------------------------------------------------------- snamd sim, snamd demo


def _mission_files_complete(out: Path, points_key) -> dict:
    m = json.loads((out / "metrics.json").read_text())
    assert m["end_reason"] == "stopped", m.get("end_reason")
    assert _ply_count(out / "map.ply") == points_key(m) > 0
    for f in ("map.png", "trajectory.csv", "recording.mcap"):
        assert (out / f).stat().st_size > 0, f
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) > 100 and rows[-1].count(",") == rows[0].count(",")
    return m


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_sim_signal_mid_flight_ends_through_the_core_and_writes_every_file(tmp_path, sig):
    out = tmp_path / "sim"
    proc = subprocess.Popen([*SNAMD, "sim", "--world", "box", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV,
                            start_new_session=True)
    lines = _Lines(proc)
    try:
        lines.wait_for(r"t=\s*10\.0 s", proc, 120.0)
        _signal_and_time(proc, sig, group=sig == signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
    stdout = lines.text()
    stderr = proc.stderr.read().decode(errors="replace")
    assert proc.returncode == 0, stdout[-2000:] + stderr[-2000:]
    assert "Traceback" not in stderr, stderr
    assert re.search(r"end reason\s+stopped", stdout), stdout[-2000:]
    m = _mission_files_complete(out, lambda m: m["map"]["points"])
    assert any("stopped" in e for e in m["events"]), m["events"][-5:]
    assert 10.0 <= m["flight_time_s"] < m["config"]["mission"]["max_time_s"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_demo_signal_mid_flight_holds_and_writes_every_file(tmp_path, sig):
    """SIGTERM as ``docker stop`` sends it to PID 1; SIGINT to the whole process group, as
    a terminal's Ctrl-C: only the demo process may act on it (the daemon first)."""
    out = tmp_path / "demo"
    proc = subprocess.Popen([*SNAMD, "demo", "--world", "box", "--speed", "3", "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=ENV, start_new_session=True)
    lines = _Lines(proc)
    try:
        t0 = float(lines.wait_for(r"t=([\d.]+) state IDLE -> EXPLORATION", proc, 120.0)[1])
        lines.wait_for(r"progress t=\s*([\d.]+) s", proc, 60.0,       # mapping by then
                       accept=lambda m: float(m[1]) >= t0 + 15.0)
        dt = _signal_and_time(proc, sig, group=sig == signal.SIGINT)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    stdout = lines.text()
    stderr = proc.stderr.read().decode(errors="replace")
    print(f"demo {sig.name}: exit after {dt:.2f} s (daemon, autopilot, metrics, map.png)")
    assert proc.returncode == 0, stdout[-2000:] + stderr[-2000:]
    assert "Traceback" not in stderr and "Traceback" not in stdout, stderr
    assert re.search(r"end reason\s+stopped", stdout), stdout[-2000:]
    m = _mission_files_complete(out, lambda m: m["daemon"]["map_points"])
    assert m["daemon"]["end"] == sig.name and m["daemon"]["end_action"] == "hold"
    assert (out / "log.txt").stat().st_size > 0
    ap_log = (out / "sim" / "autopilot.log").read_text()
    assert "OFFBOARD -> AUTO.LOITER (commanded)" in ap_log      # the daemon's Hold
    assert "signal 2" not in ap_log                   # the Ctrl-C reached the demo only


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"     # a zombie has exited
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_demo_killed_leaves_no_orphan_autopilot_or_daemon(tmp_path):
    """SIGKILL cannot be handled: the demo's children (each in a process group of its own)
    must still end, not fly on orphaned (one such autopilot ran for 49 min on this machine)."""
    proc = subprocess.Popen([*SNAMD, "demo", "--world", "box", "--speed", "3", "--out",
                             str(tmp_path / "demo")], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, env=ENV, start_new_session=True)
    lines = _Lines(proc)
    try:
        lines.wait_for(r"state IDLE -> EXPLORATION", proc, 120.0)
        children = [int(c) for c in
                    Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
        assert len(children) == 2, children              # the autopilot and the daemon
        proc.kill()
        proc.wait()
        t_end = time.monotonic() + 15.0
        while time.monotonic() < t_end and not all(_gone(c) for c in children):
            time.sleep(0.1)
        left = [c for c in children if not _gone(c)]
    finally:
        for c in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split() \
                if proc.poll() is None else []:
            os.kill(int(c), signal.SIGKILL)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    for c in left:
        os.kill(c, signal.SIGKILL)
    assert not left, f"children still running 15 s after the demo was killed: {left}"


# ---------------------------------------------------------------------- the wind-up's map.png


def test_map_png_draws_a_bounded_trajectory_with_every_state_change():
    """A stop's wind-up draws map.png: a long mission's 50 Hz trajectory is thinned (every
    k-th row) but keeps both rows of every state change, so each colour ends exactly."""
    import numpy as np

    from snamd.mission_log import plot_rows

    state = np.repeat([1, 2, 3, 2, 4], [40_000, 7, 30_000, 1, 20_000])
    keep = plot_rows(state, max_rows=6000)
    assert len(keep) <= 6000 + 2 * 4 + 1
    assert keep[0] == 0 and keep[-1] == len(state) - 1
    assert np.all(np.diff(keep) > 0)
    for i in np.flatnonzero(np.diff(state) != 0):
        assert i in keep and i + 1 in keep
    # the thinned path changes state exactly where the full one does
    thin = state[keep]
    assert [int(s) for s in thin[np.r_[True, np.diff(thin) != 0]]] == [1, 2, 3, 2, 4]
    short = np.array([1, 1, 2])
    assert list(plot_rows(short)) == [0, 1, 2]


def test_demo_stops_its_daemon_when_the_autopilot_exits(tmp_path):
    """The autopilot gone (a crash, a file it refuses): the demo stops the daemon at once
    and says why, instead of the daemon waiting for a heartbeat for ever."""
    from sim_bridge.demo import DemoRun

    run = DemoRun("box", tmp_path / "demo", speed=1.0, quiet=True)
    run.ap_cmd = [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"]
    t0 = time.monotonic()
    run.start()
    run.wait(timeout_s=60.0)
    assert run.ap_exit == 3
    assert time.monotonic() - t0 < 15.0
    # its SIGTERM came while connecting (exit 0) or before its handlers were in (-15)
    assert run.dm.returncode in (0, -signal.SIGTERM)

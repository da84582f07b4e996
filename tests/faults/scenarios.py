"""Fault scenarios: each injects one fault into a real run and measures what the daemon kept.

Shared by the fault-injection tests (``tests/faults/test_*.py``, which assert on the
outcome) and ``benchmarks/faults.py`` (which prints the outcome as a table). An end-to-end
scenario flies the box world with the daemon process against the sim autopilot process
(:class:`sim_bridge.demo.DemoRun`, the sim at 3x: MAVSDK's and PX4's timers are wall-clock),
injects the fault at mission time ~8-12 s and collects:

* the injection's wall time (the autopilot's own ``fault:`` log line for control-channel
  faults, this process's clock for a signal or a full disk's first error);
* the daemon's logged reaction and the autopilot's mode change, from the logs' timestamps
  (both processes log local wall time with milliseconds);
* map points the core produced (``metrics.json``) against the points durable in
  ``map.ply``; after a SIGKILL, against a replay of the recording.

Nothing here asserts: a scenario returns a :class:`FaultOutcome` and the callers judge it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_TESTS = Path(__file__).resolve().parents[1]
if str(_TESTS) not in sys.path:            # the benchmark imports this module directly
    sys.path.insert(0, str(_TESTS))

from test_e2e_daemon import _metrics, _wait_line, _wait_mission_time  # noqa: E402

from sim_bridge.demo import DemoRun  # noqa: E402
from sim_bridge.log_times import first_time, line_time  # noqa: E402
from snamd.map_writer import read_ply_points  # noqa: E402

SPEED = 3.0
WORLD = "box"
# The reaction timeouts the runs fly with. Default: the demo's (sim_bridge/demo.py), which ride
# out this VM's stalls (its processes are descheduled for 0.1-0.25 s now and then, which
# ended a 0.2 s run on "odometry stale" before its fault was injected). The benchmark sets
# the drone's own defaults (daemon_config.DaemonConfig) to measure the latencies a drone
# would see.
TIMEOUTS: dict[str, float] = {}


# --------------------------------------------------------------------------- results


@dataclass
class FaultOutcome:
    """What one scenario measured (wall times are POSIX seconds)."""

    name: str
    injected: str                        # what, and when (mission time)
    rc: int | None = None                # the daemon's exit code (None: killed by us)
    survived: bool = False
    reaction: str = ""
    t_inject: float | None = None
    t_daemon_reaction: float | None = None
    t_autopilot_reaction: float | None = None
    points_core: int | None = None       # produced by the core (or by replaying it)
    points_durable: int | None = None    # readable in map.ply afterwards
    notes: list[str] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    daemon_lines: list[str] = field(default_factory=list)
    autopilot_log: str = ""
    out: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def daemon_latency_s(self) -> float | None:
        if self.t_inject is None or self.t_daemon_reaction is None:
            return None
        return self.t_daemon_reaction - self.t_inject

    @property
    def autopilot_latency_s(self) -> float | None:
        if self.t_inject is None or self.t_autopilot_reaction is None:
            return None
        return self.t_autopilot_reaction - self.t_inject

    @property
    def points_lost(self) -> int | None:
        if self.points_core is None or self.points_durable is None:
            return None
        return self.points_core - self.points_durable

    def count(self, pattern: str) -> int:
        """Daemon output lines matching ``pattern`` (a regex)."""
        rx = re.compile(pattern)
        return sum(bool(rx.search(line)) for line in self.daemon_lines)


# --------------------------------------------------------------------------- log helpers


def autopilot_lines(run: DemoRun) -> list[str]:
    with contextlib.suppress(OSError):
        return (run.simdir / "autopilot.log").read_text(errors="replace").splitlines()
    return []


def wait_autopilot_line(run: DemoRun, pattern: str, timeout_s: float = 20.0) -> str | None:
    """Poll the autopilot's log for a line matching ``pattern``."""
    rx = re.compile(pattern)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        for line in autopilot_lines(run):
            if rx.search(line):
                return line
        time.sleep(0.05)
    return None


def start(out: Path, *, max_time_s: float = 24.0, env: dict[str, str] | None = None,
          mission_dir: Path | None = None, **daemon_overrides: Any) -> DemoRun:
    """A demo run (box, 3x, progress every 1 s of mission time), started.

    ``mission_dir``: where the daemon writes the mission (default: ``out``, as the demo).
    """
    run = DemoRun(WORLD, out, speed=SPEED, max_time_s=max_time_s, quiet=True,
                  daemon_overrides={"progress_every_s": 1.0, **TIMEOUTS,
                                    **daemon_overrides}, env=env)
    if mission_dir is not None:
        i = run.d_cmd.index("--mission-dir")
        run.d_cmd[i + 1] = str(mission_dir)
    run.start()
    return run


def _inject(run: DemoRun, command: str) -> float:
    """A control-channel command; the wall time the autopilot logged it (else now)."""
    t_sent = time.time()
    reply = run.control(command)
    if not reply.startswith("ok"):
        raise RuntimeError(f"control {command!r}: {reply}")
    line = wait_autopilot_line(run, r"fault: ", 5.0)
    t_ap = first_time(autopilot_lines(run), r"fault: ", after=t_sent - 1.0)
    return t_ap if line and t_ap is not None else t_sent


def _collect(o: FaultOutcome, run: DemoRun, mission_dir: Path | None = None) -> None:
    o.daemon_lines = list(run.lines)
    o.autopilot_log = "\n".join(autopilot_lines(run))
    folder = mission_dir or run.out
    o.out = folder
    with contextlib.suppress(OSError, ValueError):
        o.metrics = _metrics(run) if mission_dir is None else \
            json.loads((folder / "metrics.json").read_text())
    if o.metrics:
        o.points_core = int(o.metrics.get("map_points", 0))
    with contextlib.suppress(OSError, ValueError):
        o.points_durable = len(read_ply_points(folder / "map.ply"))


def _points_after(o: FaultOutcome, t_s: float) -> int:
    """Map points the daemon's trajectory.csv says were produced after mission time t_s."""
    import csv

    n = 0
    with contextlib.suppress(OSError, ValueError, KeyError), \
            (o.out / "trajectory.csv").open() as f:  # type: ignore[operator]
        for row in csv.DictReader(f):
            if float(row["t_s"]) > t_s:
                n += int(row["new_points"] or 0)
    return n


def _fly_with_fault(o: FaultOutcome, out: Path, command: str, inject_at_s: float,
                    max_time_s: float) -> DemoRun:
    """A run with ``command`` injected at mission time ``inject_at_s``, flown to its end
    (the autopilot stopped either way) and collected into ``o``."""
    run = start(out, max_time_s=max_time_s)
    try:
        _wait_mission_time(run, inject_at_s)
        o.t_inject = _inject(run, command)
        o.rc = run.wait(60.0)
    finally:
        run.stop_autopilot()
    _collect(o, run)
    return run


# --------------------------------------------------------------------------- scenarios


def odometry_fault(out: Path, name: str, command: str, reaction_rx: str, *,
                   inject_at_s: float = 10.0, max_time_s: float = 30.0) -> FaultOutcome:
    """A control-channel odometry/link fault that must end in Hold (freeze, silence, nan)."""
    o = FaultOutcome(name, f"'{command}' at t={inject_at_s:g} s")
    run = _fly_with_fault(o, out, command, inject_at_s, max_time_s)
    o.t_daemon_reaction = first_time(o.daemon_lines, reaction_rx, o.t_inject)
    o.t_autopilot_reaction = first_time(autopilot_lines(run), r"OFFBOARD -> AUTO\.LOITER",
                                        o.t_inject)
    held = o.metrics.get("end_action") == "hold" and o.metrics.get("end_reason") == "fault"
    o.reaction = f"Hold ({o.metrics.get('end', '?')})" if held else \
        f"none: {o.metrics.get('end', 'no metrics')}"
    o.survived = o.rc == 0 and held and o.t_autopilot_reaction is not None \
        and o.points_lost == 0 and not o.count(r"Traceback")
    return o


def nan_burst(out: Path, seconds_sim: float = 0.15, inject_at_s: float = 8.0,
              max_time_s: float = 18.0) -> FaultOutcome:
    """A short NaN burst: ridden out (the core holds its last setpoint), mission goes on."""
    cmd = f"nan {seconds_sim:g}"
    o = FaultOutcome("NaN odometry, short burst", f"'{cmd}' ({seconds_sim / SPEED * 1e3:.0f} "
                     f"ms wall) at t={inject_at_s:g} s")
    run = start(out, max_time_s=max_time_s)
    try:
        _wait_mission_time(run, inject_at_s)
        o.t_inject = _inject(run, cmd)
        o.rc = run.wait(60.0)
    finally:
        run.stop_autopilot()
    _collect(o, run)
    o.t_daemon_reaction = first_time(o.daemon_lines, r"non-finite odometry", o.t_inject)
    went_on = o.metrics.get("end_reason") == "max_time"
    o.reaction = "held the last setpoint, resumed (mission went on)" if went_on else \
        f"unexpected end: {o.metrics.get('end')}"
    o.survived = o.rc == 0 and went_on and o.points_lost == 0 and \
        o.count(r"odometry finite again") >= 1
    return o


def arm_fault(out: Path, name: str, command: str, warn_rx: str, *, inject_at_s: float = 8.0,
              max_time_s: float = 24.0) -> FaultOutcome:
    """Arm sensors lost (one or all): the flight continues and the map is still made."""
    o = FaultOutcome(name, f"'{command}' at t={inject_at_s:g} s")
    _fly_with_fault(o, out, command, inject_at_s, max_time_s)
    o.t_daemon_reaction = first_time(o.daemon_lines, warn_rx, o.t_inject)
    o.extra["warnings"] = o.count(warn_rx)
    o.extra["points_after_fault"] = _points_after(o, inject_at_s + 1.0)
    o.extra["end_reason"] = o.metrics.get("end_reason")
    went_on = o.metrics.get("end_reason") in ("max_time", "loop_closed")
    warned = o.extra["warnings"] == 1
    o.reaction = ("flight continued on odometry for the lost arm(s); "
                  f"{o.extra['points_after_fault']} map points after the fault; "
                  + ("warned once" if warned else f"{o.extra['warnings']} warnings"))
    o.survived = o.rc == 0 and went_on and o.points_lost == 0 \
        and o.extra["points_after_fault"] > 0
    if not warned:
        o.notes.append(f"expected one warning matching {warn_rx!r}, got {o.extra['warnings']}")
    return o


def tmpfs(size_kib: int) -> tuple[Path | None, str]:
    """A fresh tmpfs of ``size_kib`` KiB (needs root); (mount point, '') or (None, why)."""
    d = Path(tempfile.mkdtemp(prefix="snamd-full-"))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        with contextlib.suppress(OSError):
            d.rmdir()
        return None, f"cannot mount a tmpfs ({(r.stderr or r.stdout).strip() or r.returncode})"
    return d, ""


def umount(d: Path) -> None:
    subprocess.run(["umount", str(d)], capture_output=True)
    with contextlib.suppress(OSError):
        d.rmdir()


def _fill(mount: Path) -> int:
    """Write a filler file until the filesystem is full; bytes written."""
    n = 0
    with contextlib.suppress(OSError), (mount / "filler").open("wb", buffering=0) as f:
        while True:
            n += f.write(b"\0" * 4096)
    return n


def disk_full(out: Path, mount: Path, *, fill_at_s: float | None = None,
              max_time_s: float = 40.0) -> FaultOutcome:
    """The mission folder on a small tmpfs that fills mid-mission: Hold, files valid.

    ``fill_at_s``: at that mission time this process fills the disk to the last byte (the
    map and the recording then both fail); else the mission's own files fill it.
    """
    size = os.statvfs(mount).f_blocks * os.statvfs(mount).f_frsize
    how = f"a filler takes the last byte at t={fill_at_s:g} s" if fill_at_s is not None \
        else "its own files fill it"
    o = FaultOutcome("disk full" + (" (filled at once)" if fill_at_s is not None else
                                    " (fills up)"),
                     f"mission folder on a {size // 1024} KiB tmpfs; {how}")
    mission = mount / "mission"
    run = start(out, max_time_s=max_time_s, mission_dir=mission)
    t_fill = None
    try:
        _wait_line(run, r"mission started", 60.0)
        if fill_at_s is not None:
            _wait_mission_time(run, fill_at_s)
            t_fill = time.time()
            o.extra["filler_bytes"] = _fill(mount)
        o.rc = run.wait(90.0)
    finally:
        run.stop_autopilot()
    _collect(o, run, mission)
    o.t_inject = t_fill if t_fill is not None else \
        first_time(o.daemon_lines, r"No space left|ENOSPC")
    o.t_daemon_reaction = first_time(o.daemon_lines, r"Hold \(the files are valid")
    o.t_autopilot_reaction = first_time(autopilot_lines(run), r"OFFBOARD -> AUTO\.LOITER",
                                        o.t_inject)
    m = re.search(r"t=\s*([\d.]+) .*Hold \(the files are valid", "\n".join(o.daemon_lines))
    o.extra["fault_t_s"] = float(m.group(1)) if m else None
    # the map: valid and holding what the core produced up to the failure
    try:
        o.extra["ply_points"] = len(read_ply_points(mission / "map.ply"))
        o.extra["ply_valid"] = True
    except (OSError, ValueError) as e:
        o.extra["ply_valid"] = False
        o.notes.append(f"map.ply unreadable: {e}")
    from snamd.recorder import RecordingError, read_recording

    try:
        rec = read_recording(mission / "recording.mcap")
        o.extra["recording_valid"] = True
        o.extra["recording_truncated"] = rec.truncated
        o.extra["recording_steps"] = len(rec.steps)
        o.extra["recording_points"] = len(rec.map_points())
    except RecordingError as e:
        o.extra["recording_valid"] = False
        o.notes.append(f"recording unreadable: {e}")
    # the core's count: metrics.json if it could still be written, else the recording's
    # last progress line
    counts = [int(x) for x in re.findall(r"map points (\d+)", "\n".join(o.daemon_lines))]
    o.extra["core_points_progress"] = counts[-1] if counts else None
    final = re.search(r"mission folder: .* \((\d+) map points; (\d+) durable in map\.ply\)",
                      "\n".join(o.daemon_lines))
    if o.points_core is None and final:       # the daemon's last log line has the counts
        o.points_core = int(final.group(1))
    if o.points_core is None:
        o.notes.append("metrics.json not written (disk full): the core's final count is "
                       f"unknown (last progress line: {o.extra['core_points_progress']}, "
                       "before the points released at the stop)")
    o.extra["errors_logged"] = {k: o.count(rx) for k, rx in (
        ("map file", r"ERROR .*map file:"), ("recording", r"(recorder|recording).*(ENOSPC|"
                                                            r"No space)"),
        ("mission files", r"mission files:"), ("logging", r"--- Logging error ---"),
        ("metrics.json", r"metrics\.json:"))}
    held = o.metrics.get("end_action", "hold") == "hold" and o.t_daemon_reaction is not None
    why = re.search(r"t=\s*[\d.]+ (.*): Hold \(the files", "\n".join(o.daemon_lines))
    o.reaction = f"Hold ({why.group(1) if why else 'write error'})" if held else "no Hold"
    o.survived = o.rc == 0 and held and o.t_autopilot_reaction is not None \
        and o.extra.get("ply_valid", False) and o.extra.get("recording_valid", False) \
        and not o.count(r"Traceback \(most recent")
    if o.count(r"--- Logging error ---"):
        o.notes.append(f"{o.count('--- Logging error ---')} logging tracebacks (log.txt on "
                       "the full disk)")
    if o.rc not in (0, None):
        o.notes.append(f"daemon exit {o.rc} after the Hold"
                       + (" (ValueError in _mission_log)" if o.count(r"list\.remove") else ""))
    return o


def sigkill(out: Path, *, inject_at_s: float = 12.0, max_time_s: float = 40.0
            ) -> FaultOutcome:
    """``kill -9`` of the daemon mid-mission: files valid, at most ~1 s of points lost,
    the autopilot's offboard-loss failsafe holds (Position mode, COM_OBL_RC_ACT 0)."""
    o = FaultOutcome("SIGKILL of the daemon", f"kill -9 at t={inject_at_s:g} s")
    run = start(out, max_time_s=max_time_s)
    try:
        _wait_mission_time(run, inject_at_s)
        o.t_inject = time.time()
        assert run.dm is not None
        os.kill(run.dm.pid, signal.SIGKILL)
        run.dm.wait(30.0)
        line = wait_autopilot_line(run, r"-> POSCTL \(offboard loss\)", 20.0)
        o.rc = run.wait(30.0)
    finally:
        run.stop_autopilot()
    _collect(o, run)
    o.t_autopilot_reaction = first_time(autopilot_lines(run),
                                        r"-> POSCTL \(offboard loss\)", o.t_inject)
    o.reaction = "autopilot: offboard loss -> Position (COM_OF_LOSS_T, COM_OBL_RC_ACT 0)" \
        if line else "autopilot did not hold"
    from snamd.recorder import RecordingError, read_recording
    from snamd.replay import replay

    try:
        rec = read_recording(run.out / "recording.mcap")
    except RecordingError as e:
        o.notes.append(f"recording unreadable: {e}")
        return o
    o.extra["recording_truncated"] = rec.truncated
    steps = rec.steps
    o.extra["recording_last_t_s"] = steps[-1].t_s if steps else None
    res = replay(rec, out / "replay", final_flush=False, write_png=False)
    rep = res.map_points
    o.points_core = len(rep)
    ply = read_ply_points(run.out / "map.ply") if (run.out / "map.ply").exists() else None
    o.points_durable = None if ply is None else len(ply)
    o.extra["ply_prefix_of_replay"] = ply is not None and len(ply) <= len(rep) and \
        bool(np.allclose(ply, rep[:len(ply)], atol=1e-5, rtol=0.0))
    # mission time of the kill: the last progress line plus the wall time since, scaled
    t_kill = _kill_mission_t(o.daemon_lines, o.t_inject)
    o.extra["killed_at_t_s"] = t_kill
    last_t = steps[-1].t_s if steps else 0.0
    o.extra["recording_lost_wall_s"] = None if t_kill is None else (t_kill - last_t) / SPEED
    # the mission time of the first point the core produced that map.ply does not hold
    # (points after the recording's end count as lost from the recording's end)
    cum, t_first_lost = 0, last_t
    for st in steps:
        cum += len(st.output.new_map_points)
        if ply is not None and cum > len(ply):
            t_first_lost = st.t_s
            break
    o.extra["ply_lost_wall_s"] = None if t_kill is None else (t_kill - t_first_lost) / SPEED
    # the daemon's trajectory.csv (flushed every second) ends about as early
    with contextlib.suppress(OSError, ValueError, IndexError):
        rows = (run.out / "trajectory.csv").read_text().strip().splitlines()[1:]
        o.extra["trajectory_last_t_s"] = float(rows[-1].split(",")[0]) if rows else None
    o.survived = line is not None and o.extra["ply_prefix_of_replay"] and \
        o.extra["ply_lost_wall_s"] is not None and o.extra["ply_lost_wall_s"] <= 1.5
    return o


def _kill_mission_t(lines: list[str], t_wall: float | None) -> float | None:
    for line in reversed(lines):
        m = re.search(r"progress t=\s*([\d.]+) s", line)
        t_line = line_time(line) if m else None
        if m and t_line is not None and t_wall is not None:
            return float(m.group(1)) + (t_wall - t_line) * SPEED
    return None


def outcome_table(head: list[str], rows: list[list[str]], outcomes: list[FaultOutcome]) -> str:
    """A Markdown table of the outcomes' rows (a ``|`` inside a cell becomes ``/``) and
    their notes below it: the fault benchmarks' results files."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in r) + " |" for r in rows]
    notes = [f"- {o.name}: {n}" for o in outcomes for n in o.notes]
    if notes:
        lines += ["", "Notes:", *notes]
    return "\n".join(lines)

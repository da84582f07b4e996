"""The fault table against real PX4, each fault once in a PX4-in-the-loop box mission.

What the daemon did and what PX4 did, with latencies; prints a table and writes
benchmarks/results/px4_faults.md.

    .venv/bin/python benchmarks/px4_faults.py [--only NAME ...] [--keep DIR]

Each fault gets a fresh PX4 v1.15 SITL and daemon (``sim_bridge.px4.flight.fly``: box
world, our HIL physics, position from motion capture as external vision, PX4 with
``COMPANION_PARAMS``), injected at mission time ~16 s, after the first contact, through
``fly(during=...)``. The PX4 side is watched on a MAVLink link of its own (a ``mavlink
start`` on PX4's console, HEARTBEAT at 50 Hz there: the mode PX4 is in, every 20 ms) and in
PX4's console log; the vehicle's attitude and height come from the physics. Latencies are
wall-clock on this machine, from the injection (this process's clock just before the
signal, the console command or the push) to the daemon's logged reaction (its log's ms
time stamps) and to the first heartbeat showing PX4's new mode: figures of this 2-core
machine under its load (PX4, physics and daemon share it), not guarantees. Map points lost:
points the core produced (metrics.json) minus the points readable in map.ply; after a
SIGKILL the core's points are those of a replay of the recording (``final_flush=False``).
The sim-autopilot version of the same table is benchmarks/faults.py.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import math
import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from faults.scenarios import FaultOutcome, outcome_table  # noqa: E402

from sim_bridge.autopilot_px4like.modes import (  # noqa: E402
    decode_px4_custom_mode,
    px4_mode_name,
)
from sim_bridge.log_times import first_time, line_time  # noqa: E402
from sim_bridge.px4.flight import FlightHandle, fly  # noqa: E402
from sim_bridge.px4.launcher import COMPANION_PARAMS, Px4Sitl, find_build, why_no_build  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "px4_faults.md"
WORLD = "box"
INJECT_AT_S = 20.0       # mission time of the injection: the box's first contact is at ~4 s,
                         # its second wall followed (map points flowing) from ~16 s
OBSERVE_S = 14.0         # PX4 watched this long after it (a Land and its disarm fit in it)
MAX_TIME_S = 45.0        # the mission's own bound, should a fault not end it
WATCH_PORT = 14620       # + N: PX4's end of the watching link; ours is WATCH_PORT + 10 + N
HEARTBEAT_HZ = 50.0
FIREWALL_TAG = "snamd-px4-faults"      # the comment on link_cut's iptables rules
TILT = {"moment_nm": 2.0, "s": 0.1}   # about the body's x (roll): --tilt-moment, --tilt-s
PARAMS_SHOWN = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_RC_IN_MODE", "COM_FAIL_ACT_T",
                "COM_OBC_LOSS_T", "MPC_TILTMAX_AIR")

ACTIONS = {"hold": "Hold commanded", "land": "Land commanded",
           "none": "stopped commanding"}      # metrics.json's end_action
PLAIN = {"AUTO.LOITER": "Hold", "AUTO.LAND": "Land", "POSCTL": "Position",
         "OFFBOARD": "Offboard", "AUTO.TAKEOFF": "Takeoff", "AUTO.RTL": "Return"}


# --------------------------------------------------------------------------- pure helpers


def px4_mode(custom_mode: int) -> str:
    """PX4's mode name from HEARTBEAT.custom_mode ("OFFBOARD", "AUTO.LOITER", ...): the
    sim autopilot's codec (sim_bridge.autopilot_px4like.modes)."""
    return px4_mode_name(*decode_px4_custom_mode(custom_mode))


def plain(mode: str) -> str:
    """A mode as a pilot says it ("Hold" for AUTO.LOITER), PX4's name otherwise."""
    return PLAIN.get(mode, mode)


def transitions(samples: list[tuple[float, int, bool]]) -> list[tuple[float, str, bool]]:
    """(time, mode, armed) at the first heartbeat of each change of mode or arming, from
    (time, custom_mode, armed) samples."""
    out: list[tuple[float, str, bool]] = []
    for t, cm, armed in samples:
        mode = px4_mode(cm)
        if not out or (mode, armed) != out[-1][1:]:
            out.append((t, mode, armed))
    return out


def onboard_port(px4_lines: list[str], remote_port: int) -> int | None:
    """PX4's own UDP port of the link that sends to ``remote_port`` (its log's "mode:
    Onboard, ... on udp port 14581 remote port 14541")."""
    rx = re.compile(rf"on udp port (\d+) remote port {remote_port}\b")
    for line in px4_lines:
        m = rx.search(line)
        if m:
            return int(m.group(1))
    return None


def param_value(text: str, name: str) -> str | None:
    """A value from ``param show NAME``'s output ("x + COM_OF_LOSS_T [..] : 1.0000")."""
    m = re.search(rf"\b{name}\b[^:\n]*:\s*(\S+)", text)
    return m.group(1) if m else None


# --------------------------------------------------------------------------- PX4 watched


class ModeWatch:
    """A MAVLink link of our own into the running PX4 (``mavlink start`` on its console):
    HEARTBEAT at ``rate_hz`` (PX4's mode and arming, time-stamped on arrival) and, for the
    pilot's takeover, a joystick (MANUAL_CONTROL) - Position mode needs manual control."""

    def __init__(self, px4: Px4Sitl, rate_hz: float = HEARTBEAT_HZ):
        assert px4.instance is not None
        self.px4 = px4
        self.px4_port = WATCH_PORT + px4.instance
        self.our_port = WATCH_PORT + 10 + px4.instance
        self.rate_hz = rate_hz
        self.samples: list[tuple[float, int, bool]] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.conn: Any = None

    def start(self) -> ModeWatch:
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.our_port}",
                                               source_system=255, source_component=190)
        for args in (("start", "-u", str(self.px4_port), "-o", str(self.our_port), "-m",
                      "custom", "-r", "100000"),
                     ("stream", "-u", str(self.px4_port), "-s", "HEARTBEAT", "-r",
                      f"{self.rate_hz:g}")):
            rc, text = self.px4.command("mavlink", *args)
            if rc != 0:
                raise RuntimeError(f"mavlink {' '.join(args)}: exit {rc}: {text}")
        self._spawn(self._read, "px4-watch")
        return self

    def _spawn(self, fn: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=fn, daemon=True, name=name)
        t.start()
        self._threads.append(t)

    def _read(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            self.samples.append((time.time(), int(m.custom_mode),
                                 bool(m.base_mode & 128)))   # MAV_MODE_FLAG_SAFETY_ARMED

    def joystick(self, rate_hz: float = 20.0) -> None:
        """Sticks centred (throttle 500: hold the height) from now until :meth:`stop`."""
        def send() -> None:
            while not self._stop.wait(1.0 / rate_hz):
                self.conn.mav.manual_control_send(1, 0, 0, 500, 0, 0)
        self._spawn(send, "px4-joystick")

    @property
    def modes(self) -> list[tuple[float, str, bool]]:
        return transitions(list(self.samples))

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        with contextlib.suppress(Exception):
            self.conn.close()


# --------------------------------------------------------------------------- the faults


@dataclass
class Fault:
    key: str
    name: str
    inject: Callable[[FlightHandle, ModeWatch], str]   # does it; says what was done
    daemon_rx: str | None            # the daemon's reaction in its log (None: it cannot)
    expect_px4: tuple[str, ...]      # the mode(s) PX4 should change to first
    prepare: Callable[[FlightHandle, ModeWatch], None] | None = None   # ~3 s before
    undo: Callable[[], None] | None = None           # once PX4 has been watched
    about: str = ""                  # how the injection works (a note under the table)


def _kill(sig: int) -> Callable[[FlightHandle, ModeWatch], str]:
    def inject(h: FlightHandle, _w: ModeWatch) -> str:
        os.kill(h.daemon.pid, sig)
        return f"{signal.Signals(sig).name} to the daemon"
    return inject


def _console(*cmd: str) -> Callable[[FlightHandle, ModeWatch], str]:
    def inject(h: FlightHandle, _w: ModeWatch) -> str:
        args = [a.format(onboard=onboard_port(h.px4.log_lines, h.px4.companion_port))
                for a in cmd]
        rc, text = h.px4.command(*args)
        if rc != 0:
            raise RuntimeError(f"PX4 console {' '.join(args)}: exit {rc}: {text}")
        return "PX4 console `" + " ".join(args) + "`"
    return inject


def _iptables(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["iptables", "-w", *args], capture_output=True, text=True,
                          check=False)


def clear_link_cut() -> None:
    """Remove every rule :func:`_cut` added (ours carry FIREWALL_TAG), a crashed run's too."""
    listed = _iptables("-S", "OUTPUT")
    for rule in listed.stdout.splitlines():
        if FIREWALL_TAG in rule and rule.startswith("-A "):
            _iptables("-D", *shlex.split(rule)[1:])


def _cut(h: FlightHandle, _w: ModeWatch) -> str:
    """The companion link cut as a cable or a radio is: every UDP datagram from and to PX4's
    end of it dropped on loopback, PX4's mavlink instance (and its receiver) left running."""
    port = onboard_port(h.px4.log_lines, h.px4.companion_port)
    if port is None:
        raise RuntimeError("PX4's onboard port not found in its log")
    for way in ("--sport", "--dport"):
        r = _iptables("-I", "OUTPUT", "-o", "lo", "-p", "udp", way, str(port), "-j", "DROP",
                      "-m", "comment", "--comment", FIREWALL_TAG)
        if r.returncode != 0:
            raise RuntimeError(f"iptables: {r.stderr.strip() or r.returncode}")
    return f"iptables: UDP from and to PX4's port {port} dropped (loopback)"


def _tilt(h: FlightHandle, _w: ModeWatch) -> str:
    assert h.hil is not None and h.hil.sim is not None
    h.hil.sim.disturb(moment_frd_nm=(TILT["moment_nm"], 0.0, 0.0), duration_s=TILT["s"])
    return f"a roll moment of {TILT['moment_nm']:g} N m for {TILT['s']:g} s on the body " \
        "(HIL physics)"


FAULTS: dict[str, Fault] = {f.key: f for f in (
    Fault("sigkill", "SIGKILL of the daemon", _kill(signal.SIGKILL), None, ("AUTO.LOITER",),
          about="nothing of the daemon runs: PX4's offboard-loss failsafe (COM_OF_LOSS_T, "
                "COM_OBL_RC_ACT 5 = Hold) is all there is"),
    Fault("sigterm", "SIGTERM to the daemon", _kill(signal.SIGTERM),
          r"t=\s*[\d.]+ SIGTERM", ("AUTO.LOITER",)),
    Fault("takeover", "pilot takeover (Position mode)", _console("commander", "mode", "posctl"),
          r"flight mode changed to .*snamd stopped commanding", ("POSCTL",),
          prepare=lambda _h, w: w.joystick(),
          about="the SITL has no RC and Position mode needs manual control, so the "
                "benchmark's own MAVLink link sends MANUAL_CONTROL (sticks centred) from 3 s "
                "before the switch, as a ground station's joystick does; the daemon learns "
                "PX4's mode from its 1 Hz heartbeat on the companion link"),
    Fault("link_loss", "companion link lost (PX4's link stopped)",
          _console("mavlink", "stop", "-u", "{onboard}"), r"odometry \w+ for more than",
          ("AUTO.LOITER",),
          about="`mavlink stop` deletes PX4's mavlink instance and with it the only publisher "
                "of offboard_control_mode; commander's offboard check (offboardCheck.cpp) "
                "then reads no data at all and flags the signal lost at once, not after "
                "COM_OF_LOSS_T: a SITL artefact, see the link cut for a lost link"),
    Fault("link_cut", "companion link cut (UDP dropped)", _cut, r"odometry \w+ for more than",
          ("AUTO.LOITER",), undo=clear_link_cut,
          about="the loss a cable or a radio has: iptables drops every datagram from and to "
                "PX4's onboard port, both ways, PX4's mavlink instance runs on; the daemon's "
                "Hold cannot reach PX4 (the rules are removed after the observation)"),
    Fault("stale_odometry", "stale odometry (position stream stopped)",
          _console("mavlink", "stream", "-u", "{onboard}", "-s", "LOCAL_POSITION_NED", "-r",
                   "0"),
          r"odometry \w+ for more than", ("AUTO.LOITER",),
          about="LOCAL_POSITION_NED is the stream the daemon's position comes from "
                "(MAVSDK's position_velocity_ned); attitude and the daemon's setpoints still "
                "flow"),
    Fault("tilt", "tilt beyond 30 deg (a knock)", _tilt, r"tilt roll .* Land", ("AUTO.LAND",),
          about="HilSimulator.disturb: a moment about the body's x, as a knock on one side, "
                "that PX4's attitude control fights; the daemon's rule is |roll| or |pitch| "
                "> 30 deg -> Land"),
)}


# --------------------------------------------------------------------------- one run


def _wait_line(h: FlightHandle, pattern: str, timeout_s: float) -> float:
    """Wall time of the first daemon line matching ``pattern``; RuntimeError if the daemon
    ends or ``timeout_s`` passes first."""
    rx = re.compile(pattern)
    t_end, seen = time.monotonic() + timeout_s, 0
    while time.monotonic() < t_end:
        lines = h.daemon_lines[:]
        for line in lines[seen:]:
            if rx.search(line):
                t = line_time(line)
                return t if t is not None else time.time()
        seen = len(lines)
        if h.daemon.poll() is not None:
            raise RuntimeError(f"the daemon ended (exit {h.daemon.returncode}) before "
                               f"{pattern!r}")
        time.sleep(0.05)
    raise RuntimeError(f"no {pattern!r} from the daemon within {timeout_s:g} s")


@dataclass
class Watched:
    """What the ``during`` hook saw."""

    t_inject: float | None = None
    t_inject_done: float | None = None
    t_mission: float | None = None
    injected: str = ""
    modes: list[tuple[float, str, bool]] = field(default_factory=list)
    attitude: list[tuple[float, float, float]] = field(default_factory=list)  # t, tilt, height
    px4_wall_offset: float = 0.0          # PX4 log time + this = wall time
    params: dict[str, str | None] = field(default_factory=dict)
    version: str = ""
    px4: Px4Sitl | None = None


def _tilt_deg(q: Any) -> float:
    """The angle between the body's z and the vertical (q: FRD -> NED, w x y z)."""
    w, x, y, _z = (float(v) for v in q)
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))


def _during(fault: Fault, seen: Watched) -> Callable[[FlightHandle], None]:
    def hook(h: FlightHandle) -> None:
        seen.px4 = h.px4
        watch = ModeWatch(h.px4).start()
        try:
            assert h.px4.t_start is not None
            seen.px4_wall_offset = time.time() - time.monotonic() + h.px4.t_start
            for p in PARAMS_SHOWN:
                seen.params[p] = param_value(h.px4.command("param", "show", p)[1], p)
            m = re.search(r"PX4 version: *(.+)", h.px4.command("ver", "all")[1])
            seen.version = m.group(1).strip() if m else ""
            seen.t_mission = _wait_line(h, r"mission started", 240.0)
            _wait_line(h, r"first contact", INJECT_AT_S + 30.0)
            t_inj = seen.t_mission + INJECT_AT_S
            if fault.prepare is not None:
                time.sleep(max(0.0, t_inj - 3.0 - time.time()))
                fault.prepare(h, watch)
            time.sleep(max(0.0, t_inj - time.time()))
            if h.daemon.poll() is not None:
                raise RuntimeError(f"the daemon ended (exit {h.daemon.returncode}) before "
                                   "the injection")
            seen.t_inject = time.time()
            seen.injected = fault.inject(h, watch)
            seen.t_inject_done = time.time()
            t_end = seen.t_inject + OBSERVE_S
            sim = h.hil.sim if h.hil is not None else None
            while time.time() < t_end:
                if sim is not None:
                    st = sim.state
                    seen.attitude.append((time.time(), _tilt_deg(st.q_frd_to_ned),
                                          -float(st.pos_ned_m[2])))
                time.sleep(0.01)
        finally:
            if fault.undo is not None:
                fault.undo()
            watch.stop()
            seen.modes = watch.modes
    return hook


def _px4_log_after(seen: Watched, px4_lines: list[str], times: list[float],
                   limit: int = 6) -> list[str]:
    """PX4's warnings and commander/navigator/failsafe lines after the injection."""
    out = []
    if seen.t_inject is None:
        return out
    for t, line in zip(times, px4_lines, strict=False):
        t_wall = t + seen.px4_wall_offset
        if t_wall < seen.t_inject - 0.05 or "Exiting" in line:
            continue
        if re.search(r"WARN|ERROR|\[commander\]|\[navigator\]|\[failsafe\]", line):
            out.append(f"{t_wall - seen.t_inject:+.2f} s {' '.join(line.split())}")
    return out[:limit]


def _points(o: FaultOutcome, out: Path, killed: bool) -> None:
    from snamd.map_writer import read_ply_points
    with contextlib.suppress(OSError, ValueError):
        o.points_durable = len(read_ply_points(out / "map.ply"))
    if not killed:
        with contextlib.suppress(OSError, ValueError):
            o.points_core = int(json.loads((out / "metrics.json").read_text())["map_points"])
        return
    from snamd.recorder.reader import read_recording
    from snamd.replay import replay
    try:
        rec = read_recording(out / "recording.mcap")
        res = replay(rec, out / "replay", final_flush=False, write_png=False)
    except Exception as e:  # a recording the kill cut short is a result too
        o.notes.append(f"recording not replayable: {type(e).__name__}: {e}")
        return
    o.points_core = len(res.map_points)
    cum, t_first_lost = 0, None
    for st in rec.steps:
        cum += len(st.output.new_map_points)
        if o.points_durable is not None and cum > o.points_durable:
            t_first_lost = st.t_s
            break
    o.extra["recording_last_t_s"] = rec.steps[-1].t_s if rec.steps else None
    o.extra["first_lost_t_s"] = t_first_lost
    with contextlib.suppress(OSError, ValueError, IndexError):
        rows = (out / "trajectory.csv").read_text().strip().splitlines()[1:]
        o.extra["trajectory_last_t_s"] = float(rows[-1].split(",")[0])


def px4_running() -> int:
    """How many PX4 SITL processes run on this machine (anyone's)."""
    r = subprocess.run(["pgrep", "-fc", "bin/px4 "], capture_output=True, text=True,
                       check=False)
    return int(r.stdout.strip() or 0)


def wait_px4_idle(timeout_s: float = 900.0, poll_s: float = 20.0) -> bool:
    """Wait until no PX4 runs: another one on 2 cores would distort every latency."""
    t_end = time.monotonic() + timeout_s
    while px4_running():
        if time.monotonic() > t_end:
            return False
        time.sleep(poll_s)
    return True


def run_fault(fault: Fault, build: Path, out: Path) -> FaultOutcome:
    seen = Watched()
    o = FaultOutcome(fault.name, "?")
    if fault.about:
        o.notes.append(fault.about)
    if not wait_px4_idle():
        o.notes.append("another PX4 was still running after 15 min: flown alongside it")
    t0 = time.monotonic()
    r = fly(build, out, backend="hil", world=WORLD, max_time_s=MAX_TIME_S, timeout_s=400.0,
            during=_during(fault, seen))
    o.extra.update(wall_s=time.monotonic() - t0, params=seen.params, version=seen.version,
                   px4_rc=r.px4_rc)
    o.rc, o.daemon_lines, o.out = r.rc, r.daemon_lines, out
    if r.during_error is not None:
        o.notes.append(f"injection: {type(r.during_error).__name__}: {r.during_error}")
    if seen.t_inject is None or seen.t_mission is None:
        o.reaction = "not injected"
        return o
    o.t_inject = seen.t_inject
    o.injected = (f"{seen.injected} at t={seen.t_inject - seen.t_mission:.1f} s"
                  + (f" (the command took {seen.t_inject_done - seen.t_inject:.2f} s)"
                     if seen.t_inject_done and seen.t_inject_done - seen.t_inject > 0.02
                     else ""))
    # the daemon
    if fault.daemon_rx is not None:
        o.t_daemon_reaction = first_time(r.daemon_lines, fault.daemon_rx, seen.t_inject)
    end = None
    with contextlib.suppress(OSError, ValueError):
        end = json.loads((out / "metrics.json").read_text())
    if fault.key == "sigkill":
        o.reaction = "killed: nothing (no metrics.json, files as flushed)"
    elif end is not None:
        act = end.get("end_action", "?")
        o.reaction = f"{ACTIONS.get(act, act)} ({end.get('end', '?')})"
    else:
        o.reaction = "no metrics.json"
    fails = [f"{m.group(1)}: {m.group(2)}" for line in r.daemon_lines
             if (m := re.search(r"(offboard stop|hold command|land command)(?: failed)?: "
                                r"(\w+)", line))]
    if fails:
        o.reaction += "; not acknowledged (" + ", ".join(dict.fromkeys(fails)) + ")"
    # PX4
    before = [m for m in seen.modes if m[0] < seen.t_inject]
    after = [m for m in seen.modes if m[0] >= seen.t_inject]
    was = before[-1][1] if before else "?"
    steps = [f"{plain(m)}{'' if armed else ' (disarmed)'} +{t - seen.t_inject:.2f} s"
             for t, m, armed in after]
    o.extra["px4_reaction"] = f"{plain(was)} -> " + (" -> ".join(steps) if steps else
                                                     "no change")
    o.extra["px4_first"] = after[0][1] if after else None
    if after:
        o.t_autopilot_reaction = after[0][0]
    if seen.attitude:
        i_max = max(range(len(seen.attitude)), key=lambda i: seen.attitude[i][1])
        tilt = seen.attitude[i_max][1]
        hts = [max(0.0, a[2]) for a in seen.attitude]
        back = next((a[0] for a in seen.attitude[i_max:] if a[1] < 10.0), None)
        o.extra["vehicle"] = (
            f"vehicle: max tilt {tilt:.0f} deg"
            + (f", under 10 deg again +{back - seen.t_inject:.2f} s"
               if back is not None and tilt >= 10.0 else "")
            + f", height {min(hts):.2f}-{max(hts):.2f} m, {hts[-1]:.2f} m at the end")
    if seen.px4 is not None:
        o.notes += [f"PX4 log {x}" for x in _px4_log_after(seen, seen.px4.log_lines,
                                                          seen.px4.line_times_s)]
    _points(o, out, fault.key == "sigkill")
    if fault.key == "sigkill":
        t_kill = seen.t_inject - seen.t_mission     # mission time: the clock runs at 1x
        if o.extra.get("first_lost_t_s") is not None:
            o.extra["lost_s"] = t_kill - o.extra["first_lost_t_s"]
        for k, file in (("recording", "recording.mcap"), ("trajectory", "trajectory.csv")):
            t_last = o.extra.get(f"{k}_last_t_s")
            if t_last is not None:
                o.notes.append(f"{file} ends {t_kill - t_last:.2f} s before the kill")
    rc_ok = (o.rc == -signal.SIGKILL) if fault.key == "sigkill" else (o.rc == 0)
    o.survived = rc_ok and o.extra["px4_first"] in fault.expect_px4 and \
        (fault.daemon_rx is None or o.t_daemon_reaction is not None)
    return o


# --------------------------------------------------------------------------- the table


def _s(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f} s"


def _row(o: FaultOutcome) -> list[str]:
    rc = "killed (-9)" if o.rc == -signal.SIGKILL else f"exit {o.rc}"
    if o.points_core is None and o.points_durable is None:
        pts = "n/a"
    else:
        pts = f"{o.points_lost if o.points_lost is not None else '?'} of " \
              f"{o.points_core if o.points_core is not None else '?'} " \
              f"({o.points_durable} in map.ply)"
        if o.extra.get("lost_s") is not None:
            pts += f"; the last {o.extra['lost_s']:.2f} s"
    px4 = o.extra.get("px4_reaction", "-")
    if o.extra.get("vehicle"):
        px4 += f"; {o.extra['vehicle']}"
    return [o.name, o.injected, rc, o.reaction, _s(o.daemon_latency_s), px4,
            _s(o.autopilot_latency_s), pts, "yes" if o.survived else "NO"]


def table(outcomes: list[FaultOutcome]) -> str:
    head = ["fault", "injected (how, mission time)", "daemon", "daemon's reaction",
            "daemon latency", "PX4's reaction (modes after the injection)", "PX4 latency",
            "map points lost", "as expected"]
    return outcome_table(head, [_row(o) for o in outcomes], outcomes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", default=None, choices=list(FAULTS),
                    help="faults to run")
    ap.add_argument("--keep", default=None, help="keep the runs' folders here")
    ap.add_argument("--px4", default=None, help="the PX4 build (default: find_build())")
    ap.add_argument("--tilt-moment", type=float, default=TILT["moment_nm"],
                    help="the tilt fault's roll moment, N m")
    ap.add_argument("--tilt-s", type=float, default=TILT["s"],
                    help="how long it acts, s")
    args = ap.parse_args(argv)
    TILT.update(moment_nm=args.tilt_moment, s=args.tilt_s)
    build = find_build(args.px4)
    if build is None:
        print(f"px4_faults: {why_no_build(args.px4)}", file=sys.stderr)
        return 2
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="snamd-px4-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    outcomes: list[FaultOutcome] = []
    wall0 = time.monotonic()
    for key in args.only or list(FAULTS):
        print(f"-- {key} ...", flush=True)
        try:
            o = run_fault(FAULTS[key], build, work / key)
        except Exception as e:  # a run that breaks is a result too
            o = FaultOutcome(FAULTS[key].name, "?",
                             reaction=f"run error: {type(e).__name__}: {e}")
        finally:
            if FAULTS[key].undo is not None:
                FAULTS[key].undo()
        print(f"   {'as expected' if o.survived else 'NOT as expected'}: daemon "
              f"{o.reaction}; PX4 {o.extra.get('px4_reaction', '-')} "
              f"({o.extra.get('wall_s', 0):.0f} s)", flush=True)
        outcomes.append(o)
    text = table(outcomes)
    print()
    print(text)
    info = next((o.extra for o in outcomes if o.extra.get("params")), {})
    params = ", ".join(f"{k} {v}" for k, v in (info.get("params") or {}).items())
    stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        "# Fault injection against real PX4: what the daemon and PX4 do\n\n"
        f"`benchmarks/px4_faults.py`, {stamp}, {platform.node()} ({os.cpu_count()} cores, "
        f"Python {platform.python_version()}); PX4 SITL {info.get('version') or '?'} "
        f"(`{build}`), HIL physics (XPLORER's 6-DoF MuJoCo body, "
        "sim_bridge/px4/mujoco_body.py) in real time, box world, position "
        "from motion capture as external vision; one fresh PX4 and daemon per fault, "
        f"{time.monotonic() - wall0:.0f} s in all.\n\n"
        f"PX4's parameters as read back from it (`param show`): {params or '?'} "
        f"(set by sim_bridge/px4/launcher.py COMPANION_PARAMS: "
        f"{', '.join(f'{k} {v}' for k, v in COMPANION_PARAMS.items() if k != 'MAV_SYS_ID')}). "
        "The daemon flies `fly()`'s simulation tolerances (odom_timeout_s "
        f"{_daemon_cfg(outcomes, 'odom_timeout_s')}, loop_stall_s "
        f"{_daemon_cfg(outcomes, 'loop_stall_s')}; the drone's are 0.2 / 0.2).\n\n"
        "Latencies are wall-clock from the injection to the daemon's logged reaction (ms "
        f"log time stamps) and to the first PX4 heartbeat showing a new mode (HEARTBEAT at "
        f"{HEARTBEAT_HZ:g} Hz on a MAVLink link of the benchmark's own: +-"
        f"{1e3 / HEARTBEAT_HZ:.0f} ms). PX4's own reaction timers run on its lockstep clock, "
        "which our physics paces to the wall clock.\n\n" + text + "\n")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\nwritten to {RESULTS.relative_to(ROOT)}")
    return 0


def _daemon_cfg(outcomes: list[FaultOutcome], key: str) -> str:
    import yaml
    for o in outcomes:
        with contextlib.suppress(OSError, ValueError, TypeError, AttributeError):
            assert o.out is not None
            return str(yaml.safe_load((o.out / "daemon.yaml").read_text())["daemon"][key])
    return "?"


if __name__ == "__main__":
    raise SystemExit(main())

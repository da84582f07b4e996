"""The daemon: PX4 (MAVSDK) and the arm sensors in, the core at 50 Hz, setpoints and the map out.

Wiring, timing, lifecycle and safety reactions only; every decision about the mission is
the core's (snamd/core.py). Lifecycle:

    connect (retry) -> READY=1 -> wait for a valid local position -> start the arm source
      sim mode:   arm, take off to daemon.takeoff_alt_m, hover and calibrate the arms'
                  neutral angles, stream setpoints, enter OFFBOARD itself
      drone mode: never arms by itself; once the pilot has armed and is in the air, stream a
                  hold-here setpoint so PX4 accepts the pilot's switch to OFFBOARD; the
                  mission starts when the pilot switches
    -> mission (core ticks at 50 Hz) -> end reason -> Hold or Land (daemon.end_action)

Safety reactions, each logged once when it happens: setpoints clamped into the geofence
and their jumps capped (snamd/safety.py); |roll| or |pitch| above daemon.max_tilt_deg ->
Land; no valid odometry for daemon.odom_timeout_s (stale, or only NaN) -> Hold; the control
loop stalled for daemon.loop_stall_s -> Hold, from a separate thread (snamd.mavlink_io.
StallGuard: MAVSDK would otherwise keep re-sending the last setpoint to PX4); the pilot
switching out of OFFBOARD -> snamd stops commanding at once and keeps the map.

Stopping: SIGTERM and SIGINT alike, in every phase within 2 s (``request_stop``): the waits
are polled each tick or raced against the stop (``_unless_stopped``); in flight Hold, the
core's stop, the map flushed, every mission file written; in sim mode's take-off and hover,
Hold; while connecting or waiting, nothing commanded. Exit 0 in every case (1: sim mode and
PX4 refused the start; 2: a bad config).

Timing: ticks are scheduled on the monotonic clock at ``t0 + k * period`` (no drift); each
tick's lateness is measured and reported (loop jitter). Nothing on the loop blocks: telemetry is
stored by MAVSDK's callback thread, a setpoint is a non-blocking hand-off to MAVSDK's C
library, commands go through MAVSDK's asyncio wrapper (an executor), the map, trajectory
and log files are written by a writer thread, the recorder has its own, and the BNO055s
are read by the arm source's worker.

Time base: the core's t_s is seconds since the mission folder was opened, times
``daemon.time_scale`` (1 on a real drone; the sim autopilot's ``--speed`` in simulation, so
the core sees simulated seconds).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime as _dt
import gc
import logging
import logging.handlers
import math
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Awaitable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from .calibration import CalibrationError, neutral_from_samples
from .config import config_to_dict
from .core import Core
from .daemon_config import DaemonFileConfig
from .frames import wrap_2pi, yaw_from_quat
from .mailbox import Mailbox
from .map_writer import MapWriteError, PlyMapWriter
from .mavlink_io import Landed, LinkError, MavlinkLink, Mode, SampleClock, StallGuard
from .mission_log import TrajectoryLog, import_plotting, write_metrics, write_plot
from .safety import OdometryWatch, SetpointGuard, tilt_exceeded
from .types import ArmAngles, EndReason, Setpoint, State

log = logging.getLogger("snamd.daemon")

OFFBOARD_CONFIRM_S = 3.0
GC_NO_FULL_PASSES = 1_000_000   # gen-2 threshold during a mission: no automatic full pass
OFFBOARD_ATTEMPTS = 3   # MAVSDK, too, gives PX4's heartbeats 3 s to show OFFBOARD
FAULT_INJECT_ENV = "SNAMD_FAULT_INJECT"   # "1": SIGUSR1 blocks the loop for 0.5 s (tests)

T = TypeVar("T")

# what a SIGTERM/SIGINT does in each phase (its one log line); the exit code is 0 in all
STOP_ACTION = {
    "taking off": "Hold, exit 0",
    "calibrating the arms (hover)": "Hold, exit 0",
    "entering offboard": "Hold, exit 0",
    "flying the mission": "Hold, flush the map, write the mission files, exit 0",
    "ending the mission": "the mission files are being written, then exit 0",
}


class MissionFiles:
    """The mission folder's writers, on a thread of their own (file I/O off the loop).

    ``map.ply`` and ``trajectory.csv`` are streamed; the first write error (disk full) is
    logged once and sets ``failed``, on which the daemon holds the vehicle; the files stay
    valid up to the failure and the points stay in memory (``points``).
    """

    def __init__(self, folder: Path):
        self.folder = folder
        self.map = PlyMapWriter(folder / "map.ply", binary=False)
        self.traj = TrajectoryLog(folder / "trajectory.csv")
        self.points: list[np.ndarray] = []
        self._q = Mailbox(100_000)        # appended by the loop, polled by the thread
        self._traj_dead = False
        self.failed: str | None = None      # the first write error (the daemon holds)
        self._thread = threading.Thread(target=self._run, name="snamd-files", daemon=True)
        self._thread.start()

    def add_points(self, pts: np.ndarray) -> None:
        if len(pts):
            self.points.append(pts)
            self._put(("pts", pts))

    def add_row(self, *args) -> None:
        self._put(("row", args))

    def _put(self, item: tuple) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:                 # the disk stalls for minutes: say so once
            self._fail("mission files: the writer is more than 100000 items behind", "")

    def _run(self) -> None:
        while True:
            kind, item = self._q.get()
            try:
                if kind == "pts":
                    self.map.add_points(item)
                elif kind == "row" and not self._traj_dead:
                    self.traj.add(*item)
                elif kind == "close":
                    break
                self.map.maybe_flush()
            except MapWriteError as e:
                self._fail(f"map file: {e}", "map.ply stays valid up to the last flushed "
                           "points, the rest are kept in memory")
            except OSError as e:       # trajectory.csv (disk full): once, then no more rows
                self._traj_dead = True
                self._fail(f"trajectory.csv: {e.strerror or e}", "no more rows are written")
            except Exception as e:  # pragma: no cover - logged once, the thread lives on
                self._fail(f"mission files: {e}", "")
        for closer in (self.map.close, self.traj.close):
            try:
                closer()
            except Exception as e:
                if self.failed is None:
                    log.error("mission files: closing: %s", e)

    def _fail(self, what: str, consequence: str) -> None:
        """The first write error is logged and makes the daemon hold; later ones are not."""
        if self.failed is None:
            self.failed = what
            log.error("%s%s", what, f"; {consequence}" if consequence else "")

    def close(self) -> None:
        if self._thread.is_alive():
            self._q.put(("close", None), timeout=10.0)
            self._thread.join(timeout=10.0)

    def all_points(self) -> np.ndarray:
        return np.vstack(self.points) if self.points else np.zeros((0, 3))


class LoopStats:
    """Lateness of each tick against its schedule (the loop's jitter) and how long the
    pieces of a tick took (the core step, the setpoint hand-off to MAVSDK), seconds."""

    def __init__(self) -> None:
        self.late_s: list[float] = []
        self.step_s: list[float] = []
        self.send_s: list[float] = []
        self.overruns = 0
        self.cpu_share: float | None = None
        self.gc_s: list[float] = []
        self.gc_t_s: list[float] = []
        self._gc_t0 = 0.0
        self.tick_t_s: list[float] = []

    def write_trace(self, path: Path) -> None:
        """Per-tick timing (bench_daemon: SNAMD_LOOP_TRACE=1 writes loop_trace.csv)."""
        with path.open("w") as f:
            f.write("t_s,late_ms,step_ms,send_ms\n")
            for i, (t, late) in enumerate(zip(self.tick_t_s, self.late_s, strict=False)):
                st = self.step_s[i] * 1e3 if i < len(self.step_s) else float("nan")
                se = self.send_s[i] * 1e3 if i < len(self.send_s) else float("nan")
                f.write(f"{t:.4f},{late * 1e3:.3f},{st:.3f},{se:.3f}\n")
            for t, g in zip(self.gc_t_s, self.gc_s, strict=False):
                f.write(f"# gc {t:.4f} {g * 1e3:.3f}\n")

    def gc_callback(self, phase: str, info: dict) -> None:
        """gc.callbacks hook: how long each collection paused the process."""
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        else:
            self.gc_s.append(time.perf_counter() - self._gc_t0)
            self.gc_t_s.append(time.monotonic())

    def add(self, late_s: float, period_s: float, now_s: float = 0.0) -> None:
        self.late_s.append(late_s)
        self.tick_t_s.append(now_s)
        if late_s > period_s:
            self.overruns += 1

    @staticmethod
    def _pct(xs: list[float], name: str) -> dict[str, float]:
        if not xs:
            return {}
        a = np.abs(np.asarray(xs)) * 1e3
        return {f"{name}_p50_ms": float(np.percentile(a, 50)),
                f"{name}_p99_ms": float(np.percentile(a, 99)),
                f"{name}_max_ms": float(a.max())}

    def summary(self) -> dict[str, Any]:
        if not self.late_s:
            return {"ticks": 0}
        return {"ticks": len(self.late_s), **self._pct(self.late_s, "jitter"),
                **self._pct(self.step_s, "core_step"), **self._pct(self.send_s, "setpoint_send"),
                "gc_collections": len(self.gc_s), **self._pct(self.gc_s, "gc_pause"),
                "overruns": self.overruns, "cpu_share_of_one_core": self.cpu_share}


def _mission_folder(fc: DaemonFileConfig) -> Path:
    base = fc.daemon.state_dir or os.environ.get("STATE_DIRECTORY", "").split(":")[0] \
        or "missions"
    root = Path(base)
    if fc.daemon.state_dir or os.environ.get("STATE_DIRECTORY"):
        root = root / "missions"
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    p = root / stamp
    n = 1
    while p.exists():
        n += 1
        p = root / f"{stamp}-{n}"
    return p


class Daemon:
    """One daemon process. ``run()`` returns the exit code."""

    def __init__(self, fc: DaemonFileConfig, *, mission_dir: str | Path | None = None,
                 notifier=None, link: MavlinkLink | None = None, arm_source=None,
                 clock=time.monotonic):
        self.fc = fc
        self.d = fc.daemon
        self.scale = self.d.time_scale
        self.period_wall_s = 1.0 / fc.snam.control.control_rate_hz / self.scale
        self.fixed_mission_dir = Path(mission_dir) if mission_dir else None
        if self.fixed_mission_dir is not None and self.d.missions != 1:
            # every mission would overwrite the previous one's files
            self.d = dataclasses.replace(self.d, missions=1)
        self.clock = clock
        if notifier is None:
            from .sdnotify import SdNotifier
            notifier = SdNotifier()
        self.notifier = notifier
        from .sdnotify import LoopWatchdog
        self.watchdog = LoopWatchdog(notifier, clock=clock)
        self.link = link or MavlinkLink(self.d.connection, rate_hz=self.d.telemetry_rate_hz,
                                        clock=clock, mc_yaw_p=self.d.px4_mc_yaw_p)
        self.arm_source = arm_source
        self.stop_reason: str | None = None
        self._stop_event: asyncio.Event | None = None   # set with stop_reason (made in run())
        self.phase = "starting"          # what a stop interrupts, for its one log line
        self._armed_by_us = False
        self._warm: threading.Thread | None = None
        # safety timeouts are wall-clock seconds (as MAVSDK's and PX4's timers are), also
        # when a simulation runs faster than real time
        self.stall_guard = StallGuard(self.d.loop_stall_s, self._on_stall, clock=clock)
        self.stats = LoopStats()
        self._stall_logged = False
        self._block_next_s = 0.0
        self._mission_t0: float | None = None
        self._stats_on = False
        self._seen_offboard = False
        self.sample_clock = SampleClock()
        self._n_att_seen = -1
        self._odom_abs_s = 0.0
        self.missions_flown = 0
        self.last_mission_dir: Path | None = None
        self._log_listener: logging.handlers.QueueListener | None = None
        self._file_handler: logging.Handler | None = None

    # ------------------------------------------------------------------ signals
    def _install_signals(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
        if os.environ.get(FAULT_INJECT_ENV) == "1":
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(signal.SIGUSR1, self._inject_block)

    def request_stop(self, why: str = "stop requested") -> None:
        """SIGTERM/SIGINT (on the loop's thread): every wait of every phase ends on it.

        Polled waits (ticks, take-off, local position) see ``stop_reason`` within a tick;
        the wait for the first heartbeat and the retry pause are raced against the event
        (:meth:`_unless_stopped`)."""
        if self.stop_reason is None:
            log.warning("%s while %s: stopping (%s)", why, self.phase,
                        STOP_ACTION.get(self.phase, "exit 0"))
            self.stop_reason = why
            if self._stop_event is not None:
                self._stop_event.set()
            self.notifier.stopping(why)

    async def _unless_stopped(self, aw: Awaitable[T]) -> T | None:
        """``aw``'s result, or None if a stop is requested first (``aw`` is then cancelled):
        a wait on the autopilot (30 s for the first heartbeat) must not delay a stop.

        Only for waits that cancel cleanly (a sleep, MavlinkLink.connect). Not for MAVSDK's
        commands (arm, take-off, offboard start, telemetry rates): they run on an executor
        thread that a cancel does not stop, the link's close would then free what the C
        call is using, and they return within MAVSDK's command timeout anyway (with an
        autopilot that answers, milliseconds); the stop is checked right after each."""
        task = asyncio.ensure_future(aw)
        if self._stop_event is None:
            return await task
        stopped = asyncio.ensure_future(self._stop_event.wait())
        try:
            await asyncio.wait({task, stopped}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopped.cancel()
            if not task.done():
                task.cancel()
                await asyncio.wait({task})   # its clean-up (the link's release) runs now
        if task.cancelled():
            return None
        return task.result()

    def _inject_block(self) -> None:
        log.warning("fault injection: the control loop will block for 0.5 s")
        self._block_next_s = 0.5

    def _on_stall(self, age_s: float) -> None:
        # on the stall guard's thread: the asyncio loop is not running
        log.error("control loop stalled %.2f s (limit %.2f s): leaving offboard (Hold)",
                  age_s, self.d.loop_stall_s)
        ok = False
        with contextlib.suppress(Exception):
            off = self.link.offboard
            if off is not None:
                off._plugin.stop()      # stops MAVSDK's re-send and switches PX4 to Hold
                ok = True
        if not ok:
            self.link.hold_blocking()

    # ------------------------------------------------------------------ time
    def _core_t(self, mono_s: float) -> float:
        """Core time: mission seconds (x time_scale) on a 1 ms grid. The grid costs at most
        0.5 ms of timing error (2.5 % of a tick) and makes the ticks' dt repeat, so the
        controllers' exact discretisations (snamd/control.py) come from their cache instead of
        a matrix exponential on every jittered tick."""
        return round((mono_s - self.t0) * self.scale * 1000.0) / 1000.0

    def _odometry_time(self, tel, now: float) -> float:
        """Core time the newest odometry was taken: PX4's own timestamp mapped onto our clock
        (mavlink_io.SampleClock) when it sends one, else its arrival."""
        sample = self._sample_time(tel, now)
        if sample is None:
            return self._core_t(min(tel.t_pos_s, now))
        return round((sample - self.t0 * self.scale) * 1000.0) / 1000.0

    def _sample_time(self, tel, now: float) -> float | None:
        """The newest attitude sample's time on our monotonic clock (x time_scale, the
        autopilot's time base), or None when PX4 sends no timestamp.

        Fed on every tick of every phase (take-off, hover, waiting for the pilot, mission),
        so the clock's window has settled when a mission starts: restarted at the mission
        start, its first offsets were the arrival jitter, a 20 ms interval read 11 ms and
        the residual's first difference nearly doubled."""
        if tel.t_att_px4_s is None:
            return None
        if tel.n_att != self._n_att_seen:
            self._n_att_seen = tel.n_att
            self._odom_abs_s = self.sample_clock.update(tel.t_att_px4_s,
                                                        min(tel.t_att_s, now) * self.scale)
        return self._odom_abs_s

    async def _ticks(self):
        """Yield once per control period, scheduled on t0 + k*period (no drift)."""
        start = self.clock()
        k = 0
        period = self.period_wall_s
        while True:
            k += 1
            target = start + k * period
            delay = target - self.clock()
            if delay > 0:
                await asyncio.sleep(delay)
            now = self.clock()
            late = now - target
            if late > 2 * period:
                # a stall: resynchronise instead of firing a burst of catch-up ticks
                k = int((now - start) / period)
            if self._stats_on:
                self.stats.add(late, period, now)
            if self._block_next_s:
                b, self._block_next_s = self._block_next_s, 0.0
                time.sleep(b)  # fault injection only (SNAMD_FAULT_INJECT=1, SIGUSR1)
            self.stall_guard.tick()
            self.watchdog.tick_advanced(now)
            self.watchdog.maybe_ping(now)
            self._sample_time(self.link.tel, now)
            yield now

    # ------------------------------------------------------------------ logging
    def _start_logging(self) -> None:
        """Route every snamd log record through a queue: the handlers' file and terminal
        writes happen on the listener's thread, not on the control loop."""
        root = logging.getLogger("snamd")
        handlers = [h for h in root.handlers if not isinstance(h, logging.handlers.QueueHandler)]
        if not handlers:
            h = logging.StreamHandler()
            h.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
            handlers = [h]
        for h in handlers:
            root.removeHandler(h)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._fanout = _Fanout(handlers)
        root.addHandler(logging.handlers.QueueHandler(self._q))
        if root.level == logging.NOTSET:
            root.setLevel(logging.INFO)
        root.propagate = False
        self._log_listener = logging.handlers.QueueListener(self._q, self._fanout,
                                                            respect_handler_level=False)
        self._log_listener.start()

    def _stop_logging(self) -> None:
        if self._log_listener is not None:
            self._log_listener.stop()
            root = logging.getLogger("snamd")
            for h in list(root.handlers):
                if isinstance(h, logging.handlers.QueueHandler):
                    root.removeHandler(h)
            for h in self._fanout.handlers:
                if h is not self._file_handler:
                    root.addHandler(h)
            root.propagate = True

    def _mission_log(self, folder: Path | None) -> None:
        fh, self._file_handler = self._file_handler, None
        if fh is not None:
            with contextlib.suppress(ValueError):
                self._fanout.handlers.remove(fh)
            try:
                fh.close()
            except OSError as e:          # a full disk: the terminal/journal still has it
                log.error("log.txt: %s", e)
        if folder is not None:
            try:
                fh = _MissionLogHandler(folder / "log.txt", self._fanout)
            except OSError as e:
                log.error("log.txt: cannot open (%s); logging to the terminal/journal only", e)
                return
            fh.setFormatter(logging.Formatter(
                "%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
            self._file_handler = fh
            self._fanout.handlers.append(fh)

    # ------------------------------------------------------------------ main
    async def run(self) -> int:
        self._start_logging()
        self._stop_event = asyncio.Event()
        self._install_signals()
        try:
            return await self._run()
        finally:
            self.stall_guard.stop()
            if self.arm_source is not None:
                with contextlib.suppress(Exception):
                    self.arm_source.close()
            with contextlib.suppress(Exception):
                await self.link.close()
            self.notifier.stopping()
            self._mission_log(None)
            self._stop_logging()

    async def _run(self) -> int:
        d = self.d
        log.info("snamd daemon: mode %s, link %s, profile %s", d.mode, d.connection,
                 self.fc.snam.profile)
        self._warm = _warm_up(self.fc.snam)
        self.notifier.status(f"connecting to {d.connection}")
        self.phase = "connecting"
        while self.stop_reason is None:
            try:
                await self._unless_stopped(self.link.connect(d.connect_timeout_s))
                break
            except LinkError as e:
                log.error("%s; retrying", e)
                # tell systemd the start is still in progress (READY=1 comes with the link)
                self.notifier.extend_timeout_us(int((d.connect_timeout_s + 10.0) * 1e6))
                await self._sleep_unless_stopped(2.0)
        if self.stop_reason is not None:
            return 0
        await self.link.start_telemetry()
        if self.stop_reason is not None:
            return 0
        self.notifier.ready(f"link up ({d.connection})")
        self.notifier.status("waiting for a local position")
        self.phase = "waiting for a local position"
        while True:
            try:
                await self._wait(self.link.local_position_valid,
                                 d.local_position_timeout_s, "a valid local position")
                break
            except LinkError as e:
                if d.mode == "sim":
                    log.error("%s", e)
                    return 1
                # a drone on the bench or an EKF still converging: keep waiting
                log.warning("%s; still waiting", e)
        if self.stop_reason is not None:
            return 0
        self._start_arm_source()
        self.stall_guard.start()
        limit = 1 if d.mode == "sim" else d.missions
        while self.stop_reason is None and (limit == 0 or self.missions_flown < limit):
            try:
                started = await (self._sim_start() if d.mode == "sim" else self._drone_start())
            except LinkError as e:
                log.error("%s", e)
                return 1
            if not started:
                if self.stop_reason and self._armed_by_us:
                    await self._hold()       # sim mode, stopped in the take-off or the hover
                break
            self.phase = "flying the mission"
            await self._mission()
            self.missions_flown += 1
        return 0

    async def _sleep_unless_stopped(self, s: float) -> None:
        await self._unless_stopped(asyncio.sleep(s))

    async def _wait(self, cond, timeout_s: float, what: str) -> bool:
        """Wait (pinging the watchdog) until ``cond()``; False if stopped; LinkError on
        timeout."""
        t_end = self.clock() + timeout_s
        while self.stop_reason is None:
            if cond():
                return True
            if self.clock() > t_end:
                raise LinkError(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(0.02)
            now = self.clock()
            self.watchdog.tick_advanced(now)
            self.watchdog.maybe_ping(now)
        return False

    def _start_arm_source(self) -> None:
        if self.arm_source is None:
            from .imu_arms import make_arm_source
            try:
                veh = self.fc.snam.vehicle
                self.arm_source = make_arm_source(
                    self.fc.arms, len(veh.arm_azimuth_deg), neutral_deg=veh.arm_neutral_deg,
                    range_deg=veh.arm_range_deg)
            except Exception as e:
                log.error("arm sensors: %s; flying as a rigid drone (odometry-only wrench)", e)
                self.arm_source = None
        if self.arm_source is not None:
            try:
                self.arm_source.start()
                log.info("arm sensors: %s source started", self.fc.arms.source)
            except Exception as e:
                log.error("arm sensors: %s; flying as a rigid drone (odometry-only wrench)", e)
                self.arm_source = None

    def _arms(self, q_wb, mono_now: float) -> ArmAngles | None:
        src = self.arm_source
        if src is None:
            return None
        a = src.latest(q_wb, mono_now)
        for ev in src.drain_events():
            bad = any(w in ev for w in ("stale", "fail", "error", "unexpected", "malformed",
                                        "implausible", "no packet", "no sample", "odometry"))
            log.log(logging.WARNING if bad else logging.INFO, "arm sensors: %s", ev)
            self._event("arms", ev)
        if a is None:
            return None
        return ArmAngles(self._core_t(a.t_s), a.angle_rad)

    # ------------------------------------------------------------------ starts
    def _hold_here_setpoint(self) -> Setpoint | None:
        o = self.link.odometry(0.0)
        if o is None or not o.is_finite():
            return None
        return Setpoint(o.pos_enu_m, wrap_2pi(yaw_from_quat(o.q_wb)))

    async def _sim_start(self) -> bool:
        """Simulation: arm, take off, hover still (arm calibration), enter OFFBOARD."""
        d = self.d
        link = self.link
        await self._wait(lambda: link.tel.landed in (Landed.ON_GROUND, Landed.UNKNOWN) and
                         not link.tel.armed, 30.0, "the vehicle on the ground, disarmed")
        link.take_ground_z()
        if self._warm is not None:
            # the import's GIL share stays out of the flight (in drone mode it is long
            # done when the pilot switches to OFFBOARD)
            with contextlib.suppress(LinkError):
                await self._wait(lambda: not self._warm.is_alive(), 30.0, "the warm-up")
        if self.stop_reason:
            return False
        log.info("sim mode: arming and taking off to %.2f m", d.takeoff_alt_m)
        self.notifier.status("taking off")
        self.phase = "taking off"
        await link.arm()
        self._armed_by_us = True      # from here on a stop leaves the vehicle in Hold
        if self.stop_reason:
            return False
        await link.takeoff(d.takeoff_alt_m)

        def up() -> bool:
            o = link.odometry(0.0)
            return o is not None and o.is_finite() and \
                o.pos_enu_m[2] > d.takeoff_alt_m - 0.05 and link.tel.mode != Mode.TAKEOFF
        if not await self._wait(up, 60.0 / self.scale, "the take-off height"):
            return False
        # hover still: the arms' neutral angles (as the lock-step sim does)
        self.neutral_deg: tuple[float, ...] | None = None
        if self.arm_source is not None and d.hover_calibration_s > 0:
            self.phase = "calibrating the arms (hover)"
            log.info("hovering %.3g s: calibrating the arms' neutral angles",
                     d.hover_calibration_s)
            samples = []
            self.t0 = self.clock()
            t_end = self.clock() + d.hover_calibration_s / self.scale
            async for now in self._ticks():
                o = link.odometry(0.0)
                a = self._arms(o.q_wb if o else None, now)
                if a is not None:
                    samples.append(a.angle_rad)
                if now >= t_end or self.stop_reason:
                    break
            if self.stop_reason:
                return False
            try:
                self.neutral_deg = neutral_from_samples(samples,
                                                        min_samples=min(20, len(samples)))
                log.info("arm neutral angles (hover): %s deg",
                         ", ".join(f"{v:.2f}" for v in self.neutral_deg))
            except CalibrationError as e:
                log.error("hover calibration refused (%s); using vehicle.arm_neutral_deg", e)
        sp = self._hold_here_setpoint()
        if sp is None:
            raise LinkError("no valid odometry to start offboard from")
        # PX4 enters OFFBOARD only after a setpoint stream of > 2 Hz for > 1 s (of its own
        # clock: simulated seconds in a simulation). A loaded machine can starve either
        # process for a moment, so a refusal is retried after a longer stream.
        self._pre_setpoint = sp
        self.phase = "entering offboard"
        for attempt in range(1, OFFBOARD_ATTEMPTS + 1):
            t_end = self.clock() + max(0.5, 1.5 * attempt / self.scale)
            async for now in self._ticks():
                await link.set_setpoint(sp)
                if now >= t_end or self.stop_reason:
                    break
            if self.stop_reason:
                return False
            # the mission clock starts when the mode command goes out (PX4 switches on
            # receipt), not when the mission loop's first tick comes after the folder is set up
            self._mission_t0 = self.clock()
            try:
                await link.start_offboard()
                return not self.stop_reason     # a stop: the caller holds
            except LinkError as e:
                if attempt == OFFBOARD_ATTEMPTS:
                    raise
                log.warning("%s; streaming longer and asking again (%d/%d)", e, attempt,
                            OFFBOARD_ATTEMPTS)
        return False

    async def _drone_start(self) -> bool:
        """Real drone: wait for the pilot; never arms or switches modes itself.

        Once the vehicle is armed and in the air (and its odometry fresh) snamd streams a
        hold-here setpoint, so PX4 accepts the pilot's switch to OFFBOARD. The mission
        starts on a *switch into* OFFBOARD seen by this daemon (not on PX4 merely being in
        OFFBOARD: after a mission, or a restart in flight, the pilot must switch out and back
        in), and only with the ground reference known and the vehicle inside the geofence;
        otherwise snamd keeps the vehicle on a fixed hold-here setpoint and says why."""
        link = self.link
        d = self.d
        self.neutral_deg = None
        self._pre_setpoint = None
        self.notifier.status("waiting for the pilot to switch to OFFBOARD")
        self.phase = "waiting for the pilot"
        log.info("drone mode: waiting for the pilot (armed, in the air, then OFFBOARD)")
        said: set[str] = set()

        def once(key: str, level: int, msg: str) -> None:
            if key not in said:
                said.add(key)
                log.log(level, "%s", msg)

        seen_other_mode = False
        held: Setpoint | None = None       # frozen at the switch: the vehicle holds there
        self.t0 = self.clock()
        async for _now in self._ticks():
            if self.stop_reason:
                return False
            tel = link.tel
            fresh = link.odometry_age_s() <= d.odom_timeout_s and link.connected
            if not fresh:
                # frozen telemetry must not start a mission or feed a stale hold-here
                once("stale", logging.WARNING, "no fresh telemetry from PX4: not streaming "
                     "setpoints (PX4's own failsafes apply)")
                continue
            said.discard("stale")
            airborne = tel.armed and tel.landed == Landed.IN_AIR
            if tel.mode != Mode.OFFBOARD:
                seen_other_mode = True
                held = None
                if airborne:
                    sp = self._hold_here_setpoint()
                    if sp is not None:
                        await link.set_setpoint(sp)
                        self._pre_setpoint = sp
                        once("streaming", logging.INFO, "in the air: streaming hold-here "
                             "setpoints; switch to OFFBOARD to start the mission")
                continue
            if not seen_other_mode:
                once("already", logging.WARNING, "PX4 is in OFFBOARD already (a mission just "
                     "ended, or snamd restarted in flight): switch out of OFFBOARD and back "
                     "in to start a mission")
                continue
            if not airborne:
                continue
            if held is None:
                held = self._pre_setpoint or self._hold_here_setpoint()
            why = None
            if link.ground_z_ned_m is None:
                why = "the ground height is unknown (snamd did not see the vehicle on the " \
                    "ground before it was armed): land and re-arm"
            else:
                o = link.odometry(0.0)
                lo, hi = d.geofence_min_enu_m, d.geofence_max_enu_m
                if o is None or not all(lo[i] <= o.pos_enu_m[i] <= hi[i] for i in range(3)):
                    why = "the vehicle is outside the geofence"
            if why is not None:
                once("refuse", logging.ERROR, f"not starting the mission: {why}; holding "
                     "the vehicle where it was at the switch")
                if held is not None:
                    await link.set_setpoint(held)
                continue
            self._pre_setpoint = held
            return True
        return False

    # ------------------------------------------------------------------ mission
    def _event(self, kind: str, text: str) -> None:
        rec = getattr(self, "recorder", None)
        if rec is not None:
            with contextlib.suppress(Exception):
                rec.record_event(self._core_t(self.clock()), kind, text)

    async def _mission(self) -> None:
        d = self.d
        link = self.link
        folder = self.fixed_mission_dir or _mission_folder(self.fc)
        self._seen_offboard = False
        try:
            folder.mkdir(parents=True, exist_ok=True)
            files = MissionFiles(folder)
        except OSError as e:      # a full or read-only card: no mission without its map
            log.error("mission folder %s: %s; not flying the mission: Hold", folder,
                      e.strerror or e)
            await self._hold()
            return
        self.last_mission_dir = folder
        self._mission_log(folder)
        cfg = self.fc.snam
        if getattr(self, "neutral_deg", None) is not None:
            cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(
                cfg.vehicle, arm_neutral_deg=self.neutral_deg))
        if self.arm_source is None and cfg.vehicle.has_arm_sensors:
            cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(
                cfg.vehicle, has_arm_sensors=False))
        core = Core(cfg)
        self.recorder = None
        if d.record:
            try:
                from .recorder import FlightRecorder
                self.recorder = FlightRecorder(
                    folder / "recording.mcap", cfg, source="daemon" if d.mode == "drone"
                    else "sim-daemon", meta={"connection": d.connection, "mode": d.mode,
                                             "time_scale": self.scale},
                    max_bytes=int(d.record_max_mb * 2**20))
            except Exception as e:
                log.error("flight recorder unavailable: %s; flying without a recording", e)
        guard = SetpointGuard(d.geofence_min_enu_m, d.geofence_max_enu_m,
                              d.max_setpoint_step_m, max_offset_m=d.max_setpoint_offset_m,
                              max_vel_ff_m_s=d.max_vel_ff_m_s,
                              max_acc_ff_m_s2=d.max_acc_ff_m_s2)
        watch = OdometryWatch(d.odom_timeout_s)
        max_tilt = math.radians(d.max_tilt_deg)
        pre = getattr(self, "_pre_setpoint", None)
        if pre is not None:
            guard.reset(pre.pos_enu_m)
        log.info("mission started -> %s", folder)
        self.notifier.status(f"mission running -> {folder}")
        events: list[tuple[float, str]] = []
        logged: set[str] = set()
        end_reason: EndReason | None = None
        end_why = ""
        action = "none"           # what the vehicle is told at the end
        first_traversal_t = None
        next_progress = 0.0
        seen_offboard = False
        ticks = 0
        self.stall_guard.reset()
        self.stats = LoopStats()          # the mission's own loop figures
        gc.callbacks[:] = [cb for cb in gc.callbacks if getattr(cb, "__self__", None) is None
                           or not isinstance(cb.__self__, LoopStats)]
        gc.callbacks.append(self.stats.gc_callback)
        # Python's cyclic garbage collector stops every thread while it runs; its automatic
        # full passes took up to 28 ms in a mission (measured). Everything allocated so far
        # (modules, MAVSDK, the core's set-up) is long-lived: freeze it out of the
        # collector, and during the mission let only the young generations be collected
        # (automatically, small and often); one full pass at the end.
        gc.collect()
        gc.freeze()
        gc_thresholds = gc.get_threshold()
        gc.set_threshold(gc_thresholds[0], gc_thresholds[1], GC_NO_FULL_PASSES)
        cpu0, wall0 = time.process_time(), self.clock()
        self.t0 = self._mission_t0 if self._mission_t0 is not None else self.clock()
        self._mission_t0 = None
        t = 0.0
        down_since: float | None = None
        self._stats_on = True
        self.stall_guard.arm(True)         # last: nothing slow between this and the ticks
        try:
            async for now in self._ticks():
                t = self._core_t(now)
                tel = link.tel
                # -- the pilot or a failsafe took the vehicle out of OFFBOARD (the mode
                # comes with PX4's 1 Hz heartbeat: right after the entry it may still show
                # the previous mode)
                if self.stall_guard.fired:   # it has asked PX4 for Hold; make sure of it
                    end_reason, end_why, action = EndReason.FAULT, "control loop stalled: " \
                        "left offboard", "hold"
                    break
                if tel.mode == Mode.OFFBOARD:
                    seen_offboard = self._seen_offboard = True
                elif not seen_offboard and now - self.t0 < OFFBOARD_CONFIRM_S:
                    pass
                elif not seen_offboard:
                    end_reason, end_why = EndReason.FAULT, "PX4 accepted OFFBOARD but its " \
                        f"heartbeats did not show it within {OFFBOARD_CONFIRM_S:g} s"
                    action = "hold"
                    break
                else:       # (a stall was handled above)
                    end_reason, end_why = EndReason.STOPPED, \
                        f"flight mode changed to {tel.mode.value}: snamd stopped " \
                        "commanding; the map is kept"
                    action = "none"
                    break
                if self.stop_reason:
                    end_reason, end_why, action = EndReason.STOPPED, self.stop_reason, "hold"
                    break
                # -- disarmed (kill switch) or on the ground: nothing to command
                if not tel.armed or tel.landed == Landed.ON_GROUND:
                    down_since = now if down_since is None else down_since
                    if now - down_since > 0.5:
                        end_reason, action = EndReason.STOPPED, "none"
                        end_why = "the vehicle is " + ("disarmed" if not tel.armed else
                                                       "on the ground") + \
                            ": snamd stopped commanding; the map is kept"
                        break
                else:
                    down_since = None
                # -- the mission's files: a map that cannot be written is no mission
                if files.failed is None and self.recorder is not None and ticks % 25 == 0:
                    for ev in self.recorder.drain_events():
                        log.debug("recorder: %s", ev)   # the recorder has logged it
                    err = self.recorder.stats.get("error")
                    if err:
                        files.failed = f"recording: {err}"
                if files.failed is not None:
                    end_reason, action = EndReason.FAULT, "hold"
                    end_why = f"{files.failed}: Hold (the files are valid up to the failure)"
                    break
                ticks += 1
                odom = link.odometry(self._odometry_time(tel, now))
                why = watch.update(now, odom, link.odometry_age_s())
                if why is not None:
                    end_reason, action = EndReason.FAULT, "hold"
                    end_why = f"odometry {why} for more than {d.odom_timeout_s:g} s: Hold"
                    break
                if odom is not None and odom.is_finite():
                    bad, roll, pitch = tilt_exceeded(odom.q_wb, max_tilt)
                    if bad:
                        end_reason, action = EndReason.FAULT, "land"
                        end_why = (f"tilt roll {math.degrees(roll):.1f} deg / pitch "
                                   f"{math.degrees(pitch):.1f} deg beyond "
                                   f"{d.max_tilt_deg:g} deg: Land")
                        break
                if odom is None:
                    continue
                arms = self._arms(odom.q_wb if odom.is_finite() else None, now)
                c0 = self.clock()
                res = core.step(t, odom, arms, armed=tel.armed)
                self.stats.step_s.append(self.clock() - c0)
                if self.recorder is not None:
                    self.recorder.record_step(t, odom, arms, tel.armed, res)
                for e in res.events:
                    events.append((t, e))
                    log.info("t=%.2f %s", t, e)
                if first_traversal_t is None and res.state == State.TACTILE_TRAVERSAL:
                    first_traversal_t = t
                files.add_points(res.new_map_points)
                if res.setpoint is not None:
                    v = guard.apply(res.setpoint, odom.pos_enu_m if odom.is_finite() else None)
                    for flag, msg in ((v.fenced, "setpoint clamped into the geofence"),
                                      (v.step_capped, "setpoint jump capped at "
                                       f"{d.max_setpoint_step_m:g} m"),
                                      (v.offset_capped, "setpoint kept within "
                                       f"{d.max_setpoint_offset_m:g} m of the vehicle"),
                                      (v.ff_capped, "feed-forward capped"),
                                      (v.rejected, "non-finite setpoint rejected (the last "
                                                   "good one is sent)")):
                        if flag and msg not in logged:
                            logged.add(msg)
                            log.warning("t=%.2f %s (logged once)", t, msg)
                            self._event("safety", msg)
                    c0 = self.clock()
                    try:
                        if v.setpoint is not None:
                            await link.set_setpoint(v.setpoint)
                    except LinkError as e:   # MAVSDK still re-sends the previous one
                        if "send" not in logged:
                            logged.add("send")
                            log.error("t=%.2f %s (logged once)", t, e)
                    self.stats.send_s.append(self.clock() - c0)
                files.add_row(t, odom.pos_enu_m, yaw_from_quat(odom.q_wb), res, None)
                if d.progress_every_s and t >= next_progress:
                    log.info("progress t=%6.1f s  %-18s map points %d", t, res.state.name,
                             core.points_total)
                    next_progress += d.progress_every_s
                if res.end_reason is not None:
                    end_reason = res.end_reason
                    end_why = f"mission ended: {end_reason.value}"
                    action = d.end_action
                    break
        except Exception:             # the core or a writer failed: hold, keep the map
            log.exception("t=%.2f internal error in the mission loop", t)
            end_reason, end_why, action = EndReason.FAULT, "internal error (see the " \
                "traceback above): Hold", "hold"
        finally:
            gc.set_threshold(*gc_thresholds)
            self._stats_on = False
            self.stall_guard.arm(False)
            wall = self.clock() - wall0
            # the whole process (loop, MAVSDK's threads, writers) over the mission
            self.stats.cpu_share = (time.process_time() - cpu0) / wall if wall > 0 else None
            if end_reason is None:     # cancelled
                end_reason, end_why, action = EndReason.STOPPED, "cancelled", "hold"
            self.phase = "ending the mission"
            pinger = asyncio.get_running_loop().create_task(self._feed_watchdog(30.0))
            try:
                await self._end_mission(folder, core, files, cfg, end_reason, end_why, action,
                                        t, events, first_traversal_t)
            finally:
                pinger.cancel()

    async def _feed_watchdog(self, max_s: float) -> None:
        """While a mission is wound up (vehicle command, files): the loop is alive but not
        ticking; feed systemd's watchdog for at most ``max_s``."""
        t_end = self.clock() + max_s
        while self.clock() < t_end:
            now = self.clock()
            self.watchdog.tick_advanced(now)
            self.watchdog.maybe_ping(now)
            await asyncio.sleep(0.25)

    async def _end_mission(self, folder: Path, core: Core, files: MissionFiles, cfg,
                           end_reason: EndReason, end_why: str, action: str, t: float,
                           events, first_traversal_t) -> None:
        """The vehicle first, then the core's last points and the files, each step on its
        own so one failing does not skip the others.

        The Hold goes out first; its acknowledgement (0.7 s from a loaded autopilot,
        measured) is awaited while the files are written, not before: a stop must end
        within 2 s."""
        level = logging.INFO if end_reason != EndReason.FAULT else logging.ERROR
        log.log(level, "t=%.2f %s", t, end_why)
        if action == "land" and not await self.link.land():
            action = "hold"
        holding = asyncio.ensure_future(self._hold()) if action == "hold" else None
        await asyncio.sleep(0)          # the Hold's command is on its way before the files

        def step(what: str, fn, *args):
            try:
                return fn(*args)
            except Exception as e:
                log.error("mission end: %s: %s", what, e)
                return None

        self._event("end", end_why)
        if end_reason in (EndReason.STOPPED, EndReason.FAULT):
            for e in step("core stop", core.stop, t, end_reason) or []:
                events.append((t, e))
            if self.recorder is not None:
                step("recording the stop", self.recorder.record_stop, t, end_reason)
        pts = step("map flush", core.flush_map)
        if pts is not None:
            if self.recorder is not None:
                step("recording the flush", self.recorder.record_flush, t, pts)
            files.add_points(pts)
        await self._off_loop(files.close)
        if self.recorder is not None:
            await self._off_loop(self.recorder.close)
        step("metrics.json", self._write_metrics, folder, core, files, cfg, end_reason,
             end_why, t, events, first_traversal_t, action)
        if os.environ.get("SNAMD_LOOP_TRACE") == "1":
            step("loop trace", self.stats.write_trace, folder / "loop_trace.csv")
        title = f"snamd {self.d.mode} - profile {cfg.profile} - {end_reason.value}"
        await self._off_loop(write_plot, folder / "map.png", files.traj, files.all_points(),
                             None, title)
        if holding is not None:
            await holding
        log.info("mission folder: %s (%d map points; %d durable in map.ply)", folder,
                 core.points_total, files.map.points_written)
        self._mission_log(None)
        if not self.stop_reason:    # (stopping, the process ends: no use for it)
            gc.collect()            # the full pass the mission went without

    async def _off_loop(self, fn, *args):
        """Run ``fn`` on a worker thread while the loop keeps the systemd watchdog fed."""
        fut = asyncio.get_running_loop().run_in_executor(None, fn, *args)
        while not fut.done():
            await asyncio.wait({fut}, timeout=0.2)
            now = self.clock()
            self.watchdog.tick_advanced(now)
            self.watchdog.maybe_ping(now)
        try:
            return fut.result()
        except Exception as e:
            log.error("%s: %s", getattr(fn, "__name__", fn), e)
            return None

    async def _hold(self) -> None:
        """Leave offboard into Hold - unless PX4 is already out of OFFBOARD (the pilot or a
        failsafe took over, or the stall guard's Hold went through): never override them."""
        mode = self.link.tel.mode
        # the mode comes with PX4's 1 Hz heartbeat: only a mode seen *after* OFFBOARD was
        # seen is PX4 having left it (right after the entry it still shows the old one)
        if self._seen_offboard and mode not in (Mode.OFFBOARD, Mode.UNKNOWN):
            log.info("no Hold sent: PX4 is in %s already", mode.value)
            return
        try:
            await self.link.offboard.stop()   # stops MAVSDK's re-send; PX4 -> Hold
        except Exception as e:
            log.warning("offboard stop: %s; commanding Hold", e)
            await self.link.hold()

    def _write_metrics(self, folder: Path, core: Core, files: MissionFiles, cfg, end_reason,
                       end_why: str, t: float, events, first_traversal_t, action) -> None:
        pts = files.all_points()
        map_path = folder / "map.ply"
        map_bytes = map_path.stat().st_size if map_path.exists() else 0
        extent = None
        if len(pts):
            lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
            extent = {"x_min_m": float(lo[0]), "x_max_m": float(hi[0]),
                      "y_min_m": float(lo[1]), "y_max_m": float(hi[1]),
                      "width_x_m": float(hi[0] - lo[0]), "depth_y_m": float(hi[1] - lo[1])}
        m: dict[str, Any] = {
            "source": "daemon",
            "mode": self.d.mode,
            "profile": cfg.profile,
            "end_reason": end_reason.value if end_reason else None,
            "end": end_why,
            "end_action": action,
            "loop_closed": end_reason == EndReason.LOOP_CLOSED,
            "flight_time_s": t,
            "map_points": int(len(pts)),
            "map_bytes": map_bytes,
            "map_bytes_per_s": map_bytes / t if t > 0 else None,
            "map_extent": extent,
            "first_traversal_s": first_traversal_t,
            "loop": self.stats.summary(),
            "recoveries": sum(1 for _, e in events if e.startswith("recover attempt")),
            "events": [f"{tt:.2f} {e}" for tt, e in events][:500],
            "arm_neutral_deg": list(cfg.vehicle.arm_neutral_deg),
            "arm_sensors": self.fc.arms.source if self.arm_source is not None else "none",
            "time_scale": self.scale,
            "config": config_to_dict(cfg),
        }
        if self.recorder is not None:
            with contextlib.suppress(Exception):
                m["recording"] = dict(self.recorder.stats)
        try:
            write_metrics(folder / "metrics.json", m)
        except OSError as e:
            log.error("metrics.json: %s", e)


def _warm_up(cfg) -> threading.Thread:
    """The mission's first imports, done now on a daemon thread instead of on the loop.

    The first ``Core()`` imports filterpy and with it scipy (3-7 s on this 2-core VM under
    load, measured): made at the mission start it blocked the loop, so after PX4 entered
    OFFBOARD neither a stop nor the systemd watchdog was served for that long. matplotlib
    (map.png) took 1.3-3.7 s of a stopped mission's wind-up. A daemon thread: a stop before
    it is done does not wait for it; sim mode waits for it before arming."""
    def work() -> None:
        with contextlib.suppress(Exception):    # a bad config fails later, where it is used
            Core(cfg)
        import_plotting()
    th = threading.Thread(target=work, name="snamd-warm-up", daemon=True)
    th.start()
    return th


class _MissionLogHandler(logging.FileHandler):
    """The mission's log.txt. A write error (disk full) is reported once on the other
    handlers and the file handler drops itself, instead of logging's default of a
    traceback on stderr for every record."""

    def __init__(self, path: Path, fanout: _Fanout):
        super().__init__(path)
        self._fanout = fanout

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 (logging's name)
        with contextlib.suppress(ValueError):
            self._fanout.handlers.remove(self)
        err = sys.exc_info()[1]
        for h in list(self._fanout.handlers):
            h.handle(logging.LogRecord("snamd.daemon", logging.ERROR, __file__, 0,
                                       "log.txt: %s; no more lines go to it (the journal "
                                       "keeps them)", (err,), None))


class _Fanout(logging.Handler):
    """The queue listener's one handler: hands each record to a mutable list of handlers
    (so the mission's log file can be added and removed while the listener runs)."""

    def __init__(self, handlers: list[logging.Handler]):
        super().__init__()
        self.handlers = list(handlers)

    def emit(self, record: logging.LogRecord) -> None:
        for h in list(self.handlers):
            if record.levelno >= h.level:
                h.handle(record)


def run_daemon(fc: DaemonFileConfig, mission_dir: str | Path | None = None) -> int:
    """Entry point of ``snamd run``."""
    code = asyncio.run(Daemon(fc, mission_dir=mission_dir).run())
    # every file is closed: the interpreter's final collections would only walk every object
    # (matplotlib's too) to free them as the process ends, ~1 s of a stop on a loaded VM
    gc.freeze()
    return code

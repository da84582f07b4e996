"""The daemon: PX4 (MAVSDK) and the arm sensors in, the core at 50 Hz, setpoints and the map out.

Wiring, timing, lifecycle and safety reactions only; every decision about the mission is
the core's (snamd/core.py). Lifecycle (this module):

    connect (retry) -> READY=1 -> wait for a valid local position -> start the arm source
    -> a start (snamd/daemon_startup.py: sim mode takes off and enters OFFBOARD itself,
       drone mode waits for the pilot's switch) -> the mission (snamd/daemon_loop.py: core
       ticks at 50 Hz until snamd.safety.end_verdict ends it) -> Hold or Land
       (daemon.end_action) -> the mission files (snamd/mission_files.py)

Live view (``live.enabled``, snamd/live.py): the Foxglove WebSocket server starts before the
link and lives as long as the process; each mission's recorder logs into its context.

Safety reactions, each logged once when it happens: setpoints clamped into the geofence
and their jumps capped (snamd/safety.py); |roll| or |pitch| above daemon.max_tilt_deg ->
Land; no valid odometry for daemon.odom_timeout_s (stale, or only NaN) -> Hold; the control
loop stalled for daemon.loop_stall_s -> Hold, from a separate thread (snamd.mavlink_io.
StallGuard: MAVSDK would otherwise keep re-sending the last setpoint to PX4); the pilot
switching out of OFFBOARD -> snamd stops commanding at once and keeps the map.

Stopping: SIGTERM and SIGINT alike, in every phase within 2 s (``request_stop``): the waits
are polled each tick or raced against the stop (``unless_stopped``); in flight Hold, the
core's stop, the map flushed, every mission file written; in sim mode's take-off and hover,
Hold; while connecting or waiting, nothing commanded. Exit 0 in every case (1: sim mode and
PX4 refused the start; 2: a bad config).

Timing (snamd/daemon_ticks.py): ticks on ``t0 + k * period`` of the monotonic clock, each
tick's lateness measured; the core's t_s is mission seconds times ``daemon.time_scale``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import logging
import os
import signal
import threading
import time
from collections.abc import Awaitable
from pathlib import Path
from typing import TypeVar

from .core import Core
from .daemon_config import DaemonFileConfig
from .daemon_logging import LogRouting
from .daemon_loop import fly_mission, hold
from .daemon_startup import drone_start, sim_start
from .daemon_ticks import Ticker
from .ground_texts import event_text
from .live import LiveView, start_live
from .mavlink_io import LinkError, MavlinkLink, StallGuard, StatusTextSender
from .mission_log import import_plotting
from .recorder import FlightRecorder
from .sdnotify import LoopWatchdog, SdNotifier
from .types import ArmAngles, MissionEvent
from .wrench import follows_imu

log = logging.getLogger("snamd.daemon")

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

class Daemon:
    """One daemon process. ``run()`` returns the exit code.

    It holds what every phase shares (the link, the arm source, the ticks, the stop
    request) and runs the phases: :mod:`snamd.daemon_startup`, :mod:`snamd.daemon_loop`."""

    def __init__(self, fc: DaemonFileConfig, *, mission_dir: str | Path | None = None,
                 notifier=None, link: MavlinkLink | None = None, arm_source=None,
                 clock=time.monotonic):
        self.fc = fc
        self.d = fc.daemon
        self.scale = self.d.time_scale
        self.fixed_mission_dir = Path(mission_dir) if mission_dir else None
        if self.fixed_mission_dir is not None and self.d.missions != 1:
            # every mission would overwrite the previous one's files
            self.d = dataclasses.replace(self.d, missions=1)
        self.clock = clock
        self.notifier = notifier if notifier is not None else SdNotifier()
        self.link = link or MavlinkLink(
            self.d.connection, rate_hz=self.d.telemetry_rate_hz, clock=clock,
            mc_yaw_p=self.d.px4_mc_yaw_p,
            imu=follows_imu(fc.snam))
        self.arm_source = arm_source
        self.stop_reason: str | None = None
        self._stop_event: asyncio.Event | None = None   # set with stop_reason (made in run())
        self.phase = "starting"          # what a stop interrupts, for its one log line
        self.armed_by_us = False         # sim mode armed: a stop leaves the vehicle in Hold
        self.warm: threading.Thread | None = None
        # safety timeouts are wall-clock seconds (as MAVSDK's and PX4's timers are), also
        # when a simulation runs faster than real time
        self.stall_guard = StallGuard(self.d.loop_stall_s, self._on_stall, clock=clock)
        self.ticker = Ticker(1.0 / fc.snam.control.control_rate_hz / self.scale, self.scale,
                             stall_guard=self.stall_guard,
                             watchdog=LoopWatchdog(self.notifier, clock=clock),
                             link=self.link, clock=clock)
        self.recorder: FlightRecorder | None = None    # the flying mission's
        self.ground_texts: StatusTextSender | None = None  # the flying mission's (daemon_loop)
        self.live: LiveView | None = None    # live.enabled: the Foxglove view, every mission
        self.logs = LogRouting()
        self.missions_flown = 0
        self.last_mission_dir: Path | None = None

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
        (:meth:`unless_stopped`)."""
        if self.stop_reason is None:
            log.warning("%s while %s: stopping (%s)", why, self.phase,
                        STOP_ACTION.get(self.phase, "exit 0"))
            self.stop_reason = why
            if self._stop_event is not None:
                self._stop_event.set()
            self.notifier.stopping(why)

    async def unless_stopped(self, aw: Awaitable[T]) -> T | None:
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
        self.ticker.block_next_s = 0.5

    def _on_stall(self, age_s: float) -> None:
        # on the stall guard's thread: the asyncio loop is not running
        log.error("control loop stalled %.2f s (limit %.2f s): leaving offboard (Hold)",
                  age_s, self.d.loop_stall_s)
        if not self.link.stop_offboard_blocking():   # MAVSDK's re-send stops; PX4 -> Hold
            self.link.hold_blocking()

    # ------------------------------------------------------------------ main
    async def run(self) -> int:
        self.logs.start()
        self._stop_event = asyncio.Event()
        self._install_signals()
        # before the link: a viewer can connect while the daemon waits for PX4
        self.live = start_live(self.fc.snam.live)
        try:
            return await self._run()
        finally:
            if self.live is not None:
                self.live.stop()
            self.stall_guard.stop()
            if self.arm_source is not None:
                with contextlib.suppress(Exception):
                    self.arm_source.close()
            with contextlib.suppress(Exception):
                await self.link.close()
            self.notifier.stopping()
            self.logs.mission_log(None)
            self.logs.stop()

    async def _run(self) -> int:
        d = self.d
        log.info("snamd daemon: mode %s, link %s, profile %s", d.mode, d.connection,
                 self.fc.snam.profile)
        self.warm = _warm_up(self.fc.snam)
        self.notifier.status(f"connecting to {d.connection}")
        self.phase = "connecting"
        while self.stop_reason is None:
            try:
                await self.unless_stopped(self.link.connect(d.connect_timeout_s))
                break
            except LinkError as e:
                log.error("%s; retrying", e)
                # tell systemd the start is still in progress (READY=1 comes with the link)
                self.notifier.extend_timeout_us(int((d.connect_timeout_s + 10.0) * 1e6))
                await self.unless_stopped(asyncio.sleep(2.0))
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
                await self.wait(self.link.local_position_valid,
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
                start = await (sim_start(self) if d.mode == "sim" else drone_start(self))
            except LinkError as e:
                log.error("%s", e)
                return 1
            if start is None:
                if self.stop_reason and self.armed_by_us:
                    await hold(self.link, seen_offboard=False)   # stopped in take-off/hover
                break
            self.phase = "flying the mission"
            await fly_mission(self, start)
            self.missions_flown += 1
        return 0

    # ------------------------------------------------------------------ shared by the phases
    async def wait(self, cond, timeout_s: float, what: str) -> bool:
        """Wait (pinging the watchdog) until ``cond()``; False if stopped; LinkError on
        timeout."""
        t_end = self.clock() + timeout_s
        while self.stop_reason is None:
            if cond():
                return True
            if self.clock() > t_end:
                raise LinkError(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(0.02)
            self.ticker.feed_watchdog(self.clock())
        return False

    async def feed_watchdog_for(self, max_s: float) -> None:
        """While a mission is wound up (vehicle command, files): the loop is alive but not
        ticking; feed systemd's watchdog for at most ``max_s``."""
        t_end = self.clock() + max_s
        while self.clock() < t_end:
            self.ticker.feed_watchdog(self.clock())
            await asyncio.sleep(0.25)

    async def off_loop(self, fn, *args):
        """Run ``fn`` on a worker thread while the loop keeps the systemd watchdog fed."""
        fut = asyncio.get_running_loop().run_in_executor(None, fn, *args)
        while not fut.done():
            await asyncio.wait({fut}, timeout=0.2)
            self.ticker.feed_watchdog(self.clock())
        try:
            return fut.result()
        except Exception as e:
            log.error("%s: %s", getattr(fn, "__name__", fn), e)
            return None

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

    def arms(self, q_wb, mono_now: float) -> ArmAngles | None:
        """The arm angles for the core (None: no source, or none fresh); the source's
        events are logged at their kind's severity and recorded."""
        src = self.arm_source
        if src is None:
            return None
        a = src.latest(q_wb, mono_now)
        for ev in src.drain_events():        # MissionEvents: ARMS, or ARMS_FAULT (warned)
            log.log(ev.severity, "arm sensors: %s", ev)
            self.event(ev)
            if self.ground_texts is not None:
                self.ground_texts.offer(event_text(ev))
        if a is None:
            return None
        return ArmAngles(self.ticker.core_t(a.t_s), a.angle_rad)

    def event(self, ev: MissionEvent) -> None:
        """A daemon-side event (safety reaction, arm sensors, the end) into the recording."""
        rec = self.recorder
        if rec is not None:
            with contextlib.suppress(Exception):
                rec.record_event(self.ticker.core_t(self.clock()), ev.kind.value, ev)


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


def run_daemon(fc: DaemonFileConfig, mission_dir: str | Path | None = None) -> int:
    """Entry point of ``snamd run``."""
    code = asyncio.run(Daemon(fc, mission_dir=mission_dir).run())
    # every file is closed: the interpreter's final collections would only walk every object
    # (matplotlib's too) to free them as the process ends, ~1 s of a stop on a loaded VM
    gc.freeze()
    return code

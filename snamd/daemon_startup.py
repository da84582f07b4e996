"""The two ways a daemon mission starts: sim mode's own take-off and drone mode's pilot.

sim mode:   arm, take off to daemon.takeoff_alt_m, hover and calibrate the arms' neutral
            angles, stream setpoints, enter OFFBOARD itself;
drone mode: never arms by itself; once the pilot has armed and is in the air, stream a
            hold-here setpoint so PX4 accepts the pilot's switch to OFFBOARD; the mission
            starts when the pilot switches.

Each returns a :class:`MissionStart` (what the mission takes over), or None when stopped.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .calibration import CalibrationError, neutral_from_samples
from .frames import wrap_2pi, yaw_from_quat
from .mavlink_io import Landed, LinkError, MavlinkLink, Mode
from .types import Setpoint

if TYPE_CHECKING:
    from .daemon import Daemon

log = logging.getLogger("snamd.daemon")

OFFBOARD_ATTEMPTS = 3   # MAVSDK, too, gives PX4's heartbeats 3 s to show OFFBOARD


@dataclass(frozen=True)
class MissionStart:
    """What a start hands the mission."""

    pre_setpoint: Setpoint | None      # the setpoint streamed before: the guard starts there
    neutral_deg: tuple[float, ...] | None = None   # the hover's arm calibration, if made
    t0_s: float | None = None          # the mission clock's zero (the OFFBOARD command)


def hold_here_setpoint(link: MavlinkLink) -> Setpoint | None:
    o = link.odometry(0.0)
    if o is None or not o.is_finite():
        return None
    return Setpoint(o.pos_enu_m, wrap_2pi(yaw_from_quat(o.q_wb)))


async def sim_start(dm: Daemon) -> MissionStart | None:
    """Simulation: arm, take off, hover still (arm calibration), enter OFFBOARD."""
    d = dm.d
    link = dm.link
    await dm.wait(lambda: link.tel.landed in (Landed.ON_GROUND, Landed.UNKNOWN) and
                  not link.tel.armed, 30.0, "the vehicle on the ground, disarmed")
    link.take_ground_z()
    if dm.warm is not None:
        # the import's GIL share stays out of the flight (in drone mode it is long
        # done when the pilot switches to OFFBOARD)
        warm = dm.warm
        with contextlib.suppress(LinkError):
            await dm.wait(lambda: not warm.is_alive(), 30.0, "the warm-up")
    if dm.stop_reason:
        return None
    log.info("sim mode: arming and taking off to %.2f m", d.takeoff_alt_m)
    dm.notifier.status("taking off")
    dm.phase = "taking off"
    # PX4 may take tens of seconds to be ready after a cold start: that wait ends on a stop
    # (a polled wait, cancel-safe); the arm command itself is MAVSDK's (see unless_stopped)
    await dm.unless_stopped(link.wait_ready(d.arm_ready_timeout_s))
    if dm.stop_reason:
        return None
    await link.arm(ready_timeout_s=0.0)
    dm.armed_by_us = True      # from here on a stop leaves the vehicle in Hold
    if dm.stop_reason:
        return None
    await link.takeoff(d.takeoff_alt_m)

    def up() -> bool:
        o = link.odometry(0.0)
        return o is not None and o.is_finite() and \
            o.pos_enu_m[2] > d.takeoff_alt_m - 0.05 and link.tel.mode != Mode.TAKEOFF
    if not await dm.wait(up, 60.0 / dm.scale, "the take-off height"):
        return None
    neutral_deg = await _hover_calibration(dm)
    if dm.stop_reason:
        return None
    sp = hold_here_setpoint(link)
    if sp is None:
        raise LinkError("no valid odometry to start offboard from")
    # PX4 enters OFFBOARD only after a setpoint stream of > 2 Hz for > 1 s (of its own
    # clock: simulated seconds in a simulation). A loaded machine can starve either
    # process for a moment, so a refusal is retried after a longer stream.
    dm.phase = "entering offboard"
    for attempt in range(1, OFFBOARD_ATTEMPTS + 1):
        t_end = dm.clock() + max(0.5, 1.5 * attempt / dm.scale)
        async for now in dm.ticker.ticks():
            await link.set_setpoint(sp)
            if now >= t_end or dm.stop_reason:
                break
        if dm.stop_reason:
            return None
        # the mission clock starts when the mode command goes out (PX4 switches on
        # receipt), not when the mission loop's first tick comes after the folder is set up
        t0_s = dm.clock()
        try:
            await link.start_offboard()
        except LinkError as e:
            if attempt == OFFBOARD_ATTEMPTS:
                raise
            log.warning("%s; streaming longer and asking again (%d/%d)", e, attempt,
                        OFFBOARD_ATTEMPTS)
            continue
        return None if dm.stop_reason else MissionStart(sp, neutral_deg, t0_s)
    return None


async def _hover_calibration(dm: Daemon) -> tuple[float, ...] | None:
    """Hover still: the arms' neutral angles (as the lock-step sim does), or None."""
    d = dm.d
    if dm.arm_source is None or d.hover_calibration_s <= 0:
        return None
    dm.phase = "calibrating the arms (hover)"
    log.info("hovering %.3g s: calibrating the arms' neutral angles", d.hover_calibration_s)
    samples = []
    dm.ticker.t0 = dm.clock()
    t_end = dm.clock() + d.hover_calibration_s / dm.scale
    async for now in dm.ticker.ticks():
        o = dm.link.odometry(0.0)
        a = dm.arms(o.q_wb if o else None, now)
        if a is not None:
            samples.append(a.angle_rad)
        if now >= t_end or dm.stop_reason:
            break
    if dm.stop_reason:
        return None
    try:
        neutral_deg = neutral_from_samples(samples, min_samples=min(20, len(samples)))
    except CalibrationError as e:
        log.error("hover calibration refused (%s); using vehicle.arm_neutral_deg", e)
        return None
    log.info("arm neutral angles (hover): %s deg", ", ".join(f"{v:.2f}" for v in neutral_deg))
    return neutral_deg


async def drone_start(dm: Daemon) -> MissionStart | None:
    """Real drone: wait for the pilot; never arms or switches modes itself.

    Once the vehicle is armed and in the air (and its odometry fresh) snamd streams a
    hold-here setpoint, so PX4 accepts the pilot's switch to OFFBOARD. The mission
    starts on a *switch into* OFFBOARD seen by this daemon (not on PX4 merely being in
    OFFBOARD: after a mission, or a restart in flight, the pilot must switch out and back
    in), and only with the ground reference known and the vehicle inside the geofence;
    otherwise snamd keeps the vehicle on a fixed hold-here setpoint and says why."""
    link = dm.link
    d = dm.d
    pre: Setpoint | None = None
    dm.notifier.status("waiting for the pilot to switch to OFFBOARD")
    dm.phase = "waiting for the pilot"
    log.info("drone mode: waiting for the pilot (armed, in the air, then OFFBOARD)")
    said: set[str] = set()

    def once(key: str, level: int, msg: str) -> None:
        if key not in said:
            said.add(key)
            log.log(level, "%s", msg)

    seen_other_mode = False
    held: Setpoint | None = None       # frozen at the switch: the vehicle holds there
    dm.ticker.t0 = dm.clock()
    async for _now in dm.ticker.ticks():
        if dm.stop_reason:
            return None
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
                sp = hold_here_setpoint(link)
                if sp is not None:
                    await link.set_setpoint(sp)
                    pre = sp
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
            held = pre or hold_here_setpoint(link)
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
        return MissionStart(held)
    return None

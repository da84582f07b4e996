"""A PX4-like simulated autopilot over real MAVLink: the stand-in for PX4 + the rig.

It is the plant (:class:`sim_bridge.plant.Plant`: the planar MuJoCo physics, the emulated
offboard controller and the simulated sensors, stepped as ``sim_bridge.mission.run_sim``
steps them) paced on the wall clock, speaking MAVLink 2 (common dialect, sysid 1, compid
1, ``MAV_AUTOPILOT_PX4``) on UDP so MAVSDK takes it for a PX4 flight controller. The arm
IMUs go out as UDP datagrams (:mod:`sim_bridge.arm_feed`). The parts, in
:mod:`sim_bridge.autopilot_px4like`:

* ``modes``: PX4's modes as HEARTBEAT.custom_mode carries them (the codec the tests use);
* ``commander``: arm, take-off, land, the height model, the OFFBOARD entry and loss rules
  (offboard loss -> COM_OBL_RC_ACT's mode, Position by default, as PX4 1.15; without RC
  input Land after COM_FAIL_ACT_T), auto-disarm;
* ``telemetry``: the streams and their encoders; ``params``: the PX4 parameters answered;
* ``faults``: the control channel's faults; ``truth``: ground truth files;
* ``node``: the process that paces the plant and joins the parts over the sockets.

This module is the command line.

Run it::

    python -m sim_bridge.mavlink_autopilot --world box --speed 1 \\
        --target udp:127.0.0.1:14540 --bind 0.0.0.0:14580 --arm-feed 127.0.0.1:14561 \\
        --control 127.0.0.1:14590 --truth-out out/truth [--duration 120]

MAVSDK connects with ``udpin://0.0.0.0:14540`` (as to PX4 SITL's offboard link) and
replies to the source address (the ``--bind`` port). Exit 0 on SIGTERM/SIGINT or after
``--duration`` seconds of sim time; 2 on bad arguments or configuration.

Time. Everything inside runs on SIM time (``--speed`` X: sim time advances X times the
wall time, 0.5..5): the physics, the stream schedules, ``time_boot_ms``/``time_usec``,
the arm packets' ``t_s``, the offboard-stream checks, COM_OF_LOSS_T and the fault
durations. Only the HEARTBEAT is paced on the wall clock (1 Hz) so a MAVSDK peer's
3-second heartbeat timeout holds at any speed. A PX4 SITL with a speed factor behaves the
same way (it runs on the simulator's clock), except for its heartbeat.

PX4 behaviour emulated: HEARTBEAT (QUADROTOR, PX4, custom_mode = main mode << 16 |
sub mode << 24, base_mode CUSTOM_MODE_ENABLED [+ SAFETY_ARMED]); COMMAND_ACK for every
COMMAND_LONG/COMMAND_INT addressed to us; arm, disarm, NAV_TAKEOFF, NAV_LAND, DO_SET_MODE
(the rules: :mod:`sim_bridge.autopilot_px4like.commander`), SET/GET_MESSAGE_INTERVAL,
REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, REQUEST_PROTOCOL_VERSION; anything else
UNSUPPORTED. Parameters (PX4 byte-wise encoding, PARAM_SET changes them):
:mod:`sim_bridge.autopilot_px4like.params`. Streams:
:mod:`sim_bridge.autopilot_px4like.telemetry`.

Control channel (``--control HOST:PORT``, off by default): UDP text datagrams, one
command each, case-insensitive; the reply datagram to the sender is ``ok ...`` or
``error <why>``:

Faults (:mod:`sim_bridge.autopilot_px4like.faults`):

* ``silence SECONDS [all|mavlink|arms]`` - send nothing on that link (default all) for
  SECONDS of sim time; incoming MAVLink is still processed.
* ``nan SECONDS`` - NaN position/velocity in LOCAL_POSITION_NED and ODOMETRY (and
  local position reported unhealthy) for SECONDS of sim time.
* ``freeze SECONDS`` - a hung estimator: LOCAL_POSITION_NED, ODOMETRY, ATTITUDE and
  ATTITUDE_QUATERNION keep the position, velocity, attitude and yaw rate of the moment
  of the command, bit for bit, with fresh timestamps, for SECONDS of sim time (the
  vehicle itself flies on).
* ``arm_dead ARM SECONDS`` - a dead arm IMU: NaN for arm ARM (0..3, or ``all``) in the
  arm feed for SECONDS of sim time (the other arms and the packets stay valid).
* ``arm_garbage SECONDS`` - a broken arm link: every arm-feed datagram is malformed for
  SECONDS of sim time (cycling through a short datagram, a bad magic, a bad version and
  an infinite angle), so no valid sample arrives.

Others:

* ``mode NAME`` - a pilot's mode switch: posctl, altctl, manual, stabilized, acro,
  hold (= loiter), land. No offboard-stream check (there is none for these); the pilot
  has RC from then on (no no-RC failsafe).
* ``status`` - reply ``ok {json}``: sim time, mode, armed, landed state, pose, RTF.
* ``stop`` - end the run as SIGTERM does.

Ground truth (``--truth-out DIR``, rewritten every second of wall time and at the end):
``truth.json`` and ``truth_trajectory.csv`` (:mod:`sim_bridge.autopilot_px4like.truth`).
"""

from __future__ import annotations

import argparse
import logging
import signal
from collections.abc import Sequence
from typing import Any

from .autopilot_px4like.node import AutopilotOptions, SimMavlinkAutopilot

log = logging.getLogger("sim_bridge.mavlink_autopilot")


def parse_host_port(text: str, what: str = "address") -> tuple[str, int]:
    """'HOST:PORT' or 'udp:HOST:PORT' / 'udpout:HOST:PORT' -> (host, port)."""
    s = text.strip()
    for prefix in ("udpout:", "udpin:", "udp:", "udp://", "udpin://", "udpout://"):
        if s.startswith(prefix):
            s = s[len(prefix):]
            break
    s = s.removeprefix("//")
    host, sep, port = s.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{what}: expected HOST:PORT, got {text!r}")
    return host or "0.0.0.0", int(port)


# --------------------------------------------------------------------------- CLI


def build_arg_parser() -> argparse.ArgumentParser:
    d = AutopilotOptions()
    p = argparse.ArgumentParser(
        prog="python -m sim_bridge.mavlink_autopilot",
        description="PX4-like simulated autopilot over MAVLink (UDP) with the planar physics.")
    p.add_argument("--world", default=d.world, help="bundled world name or YAML path")
    p.add_argument("--config", default=None,
                   help="snamd YAML config, as snamd run reads it (vehicle section used)")
    p.add_argument("--profile", default=None, choices=("snamd", "thesis"))
    p.add_argument("--sim-config", default=None, help="simulator YAML (physics/autopilot/sensors)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--speed", type=float, default=d.speed, help="sim time / wall time, 0.5..5")
    p.add_argument("--target", default="udp:127.0.0.1:14540",
                   help="where MAVLink goes (the companion's udpin port)")
    p.add_argument("--bind", default="0.0.0.0:14580", help="our MAVLink UDP port")
    p.add_argument("--arm-feed", default="127.0.0.1:14561",
                   help="HOST:PORT for arm-angle datagrams, or 'off'")
    p.add_argument("--control", default=None, help="HOST:PORT of the fault-injection channel")
    p.add_argument("--ground-z-ned", type=float, default=d.ground_z_ned_m,
                   help="LOCAL_POSITION_NED.z on the ground (EKF origin above ground)")
    p.add_argument("--takeoff-alt", type=float, default=d.takeoff_alt_m,
                   help="default take-off height above ground, m (MIS_TAKEOFF_ALT)")
    p.add_argument("--stream-rate", type=float, default=d.stream_rate_hz,
                   help="default rate of the position/attitude streams, Hz (sim time)")
    p.add_argument("--duration", type=float, default=None, help="stop after this sim time, s")
    p.add_argument("--truth-out", default=None, help="directory for truth.json + trajectory")
    p.add_argument("--odometry-velocity-frame", default=d.odometry_velocity_frame,
                   choices=("body_frd", "local_ned"))
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def options_from_args(a: argparse.Namespace) -> AutopilotOptions:
    arm = None if a.arm_feed.strip().lower() in ("off", "none", "") else \
        parse_host_port(a.arm_feed, "--arm-feed")
    return AutopilotOptions(
        world=a.world, config=a.config, profile=a.profile, sim_config=a.sim_config,
        seed=a.seed, speed=a.speed, target=parse_host_port(a.target, "--target"),
        bind=parse_host_port(a.bind, "--bind"), arm_feed=arm,
        control=None if a.control is None else parse_host_port(a.control, "--control"),
        ground_z_ned_m=a.ground_z_ned, takeoff_alt_m=a.takeoff_alt,
        stream_rate_hz=a.stream_rate, duration_s=a.duration, truth_out=a.truth_out,
        odometry_velocity_frame=a.odometry_velocity_frame)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; 0 after a clean stop, 2 on bad arguments/configuration."""
    args = build_arg_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        opts = options_from_args(args)
        if opts.duration_s is not None and not opts.duration_s > 0:
            raise ValueError(f"--duration: {opts.duration_s:g} must be > 0")
        node = SimMavlinkAutopilot(opts)
    except (ValueError, OSError) as e:   # ConfigError and WorldError are ValueErrors
        log.error("%s", e)
        return 2
    prev = {}

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        node.request_stop()

    for sig in (signal.SIGTERM, signal.SIGINT):
        prev[sig] = signal.signal(sig, on_signal)
    try:
        return node.run()
    finally:
        for sig, h in prev.items():
            signal.signal(sig, h)


if __name__ == "__main__":
    raise SystemExit(main())

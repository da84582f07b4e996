"""The daemon's configuration file: the core's keys plus ``daemon:`` and ``arms:`` sections.

One YAML file configures a vehicle (``/etc/snamd/snamd.yaml`` on the drone): the SNAM core
(profile, vehicle, thresholds, ... as in snamd/config.py), how the daemon talks to PX4 and
keeps the vehicle safe (``daemon:``, :class:`DaemonConfig`), and where the arm angles come
from (``arms:``, snamd.imu_arms.ArmsConfig). Every value is validated; a bad one is a
one-line ConfigError naming ``section.key`` and the allowed range.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import (
    ConfigError,
    SnamConfig,
    build_dataclass,
    choice,
    config_from_dict,
    num,
    read_config_mapping,
    seq,
)


@dataclass(frozen=True)
class DaemonConfig:
    """Link, lifecycle and safety. Positions are in the core's ENU frame with z = height
    above the ground the vehicle armed on."""

    mode: str = choice("drone", ("drone", "sim"),
                       "drone: never arms by itself, the mission starts when the pilot "
                       "switches to OFFBOARD; sim: arms, takes off and enters offboard itself")
    connection: str = "udpin://0.0.0.0:14540"
    connect_timeout_s: float = num(30.0, 1.0, 3600.0, "per attempt; the daemon retries")
    local_position_timeout_s: float = num(60.0, 1.0, 3600.0)
    telemetry_rate_hz: float = num(50.0, 10.0, 250.0, "position and attitude streams")
    px4_mc_yaw_p: float = num(2.8, 0.0, 20.0, "PX4's MC_YAW_P: the yaw-rate feed-forward is "
                              "sent as a yaw-setpoint lead of rate / MC_YAW_P (0: dropped)")
    end_action: str = choice("hold", ("hold", "land"), "what the vehicle does after a mission")
    takeoff_alt_m: float = num(0.7, 0.2, 5.0, "sim mode: take-off height")
    arm_ready_timeout_s: float = num(30.0, 0.0, 600.0,
                                     "sim mode: wait this long for PX4's arming checks to "
                                     "pass, then arm anyway (PX4 answers)")
    hover_calibration_s: float = num(1.0, 0.0, 30.0,
                                     "sim mode: hover still this long and calibrate the arms' "
                                     "neutral angles (0: use vehicle.arm_neutral_deg)")
    missions: int = num(0, 0, 1000000, "missions before the daemon exits (0: no limit; "
                                       "sim mode always flies one)")
    state_dir: str = ""      # "" -> $STATE_DIRECTORY (systemd) or ./missions
    geofence_min_enu_m: tuple[float, ...] = seq((-5.0, -5.0, 0.2), -10000.0, 10000.0, 3,
                                                "setpoints are clamped into this box")
    geofence_max_enu_m: tuple[float, ...] = seq((5.0, 5.0, 2.0), -10000.0, 10000.0, 3)
    max_setpoint_step_m: float = num(0.5, 0.01, 2.0, "largest setpoint jump per tick")
    max_setpoint_offset_m: float = num(0.6, 0.05, 5.0, "setpoints stay this close to the "
                                       "vehicle (the core's lead is under 0.25 m)")
    max_vel_ff_m_s: float = num(1.0, 0.0, 5.0, "velocity feed-forward norm limit")
    max_acc_ff_m_s2: float = num(3.0, 0.0, 10.0, "acceleration feed-forward norm limit "
                                 "(the contact force is ~1 m/s^2)")
    max_tilt_deg: float = num(30.0, 5.0, 80.0, "|roll| or |pitch| beyond this -> Land")
    odom_timeout_s: float = num(0.2, 0.06, 2.0, "no valid odometry this long -> Hold (wall s)")
    loop_stall_s: float = num(0.2, 0.06, 0.9, "loop stalled this long -> Hold (wall s)")
    record: bool = True      # the flight recorder (recording.mcap in the mission folder)
    record_max_mb: float = num(512.0, 1.0, 100000.0, "recording size limit")
    time_scale: float = num(1.0, 0.1, 10.0, "sim only: the sim autopilot's --speed")
    progress_every_s: float = num(5.0, 0.0, 3600.0, "progress line period (0: none)")


@dataclass(frozen=True)
class DaemonFileConfig:
    snam: SnamConfig
    daemon: DaemonConfig
    arms: Any            # snamd.imu_arms.ArmsConfig
    raw: dict[str, Any]  # the file as read (for the mission's metrics.json)


def daemon_config_from_dict(data: dict[str, Any] | None,
                            profile: str | None = None) -> DaemonFileConfig:
    from .imu_arms import ArmsConfig

    data = dict(data or {})
    daemon_data = data.pop("daemon", None)
    arms_data = data.pop("arms", None)
    snam = config_from_dict(data, profile)
    daemon = build_dataclass(DaemonConfig, daemon_data, "daemon")
    arms = build_dataclass(ArmsConfig, arms_data, "arms")
    lo, hi = daemon.geofence_min_enu_m, daemon.geofence_max_enu_m
    for i, ax in enumerate("xyz"):
        if lo[i] >= hi[i]:
            raise ConfigError(f"daemon.geofence_min_enu_m[{i}]: {lo[i]:g} must be below "
                              f"daemon.geofence_max_enu_m[{i}] ({hi[i]:g}) ({ax})")
    if lo[2] < 0.1:
        raise ConfigError(f"daemon.geofence_min_enu_m[2]: {lo[2]:g} must be at least 0.1 m "
                          "(heights are above the ground the vehicle armed on)")
    ex = snam.mission.explore
    if snam.mission.kind == "explore":
        for i, ax in enumerate("xy"):
            if ex.bounds_min_enu_m[i] < lo[i] or ex.bounds_max_enu_m[i] > hi[i]:
                raise ConfigError(
                    f"mission.explore.bounds_min_enu_m/bounds_max_enu_m[{i}]: "
                    f"[{ex.bounds_min_enu_m[i]:g}, {ex.bounds_max_enu_m[i]:g}] must lie inside "
                    f"the geofence daemon.geofence_min/max_enu_m[{i}] "
                    f"[{lo[i]:g}, {hi[i]:g}] ({ax}): the mission plans up to its bounds")
    if 0.0 < daemon.px4_mc_yaw_p < 0.5:
        raise ConfigError(f"daemon.px4_mc_yaw_p: {daemon.px4_mc_yaw_p:g} must be 0 (no yaw "
                          "lead) or at least 0.5 (PX4's MC_YAW_P)")
    if daemon.mode == "drone" and daemon.time_scale != 1.0:
        raise ConfigError("daemon.time_scale: only a simulation runs faster than real time "
                          "(daemon.mode is drone)")
    return DaemonFileConfig(snam, daemon, arms, {"daemon": daemon_data or {},
                                                 "arms": arms_data or {}, **data})


def load_daemon_config(path: str | Path | None,
                       profile: str | None = None) -> DaemonFileConfig:
    if path is None:
        return daemon_config_from_dict({}, profile)
    data = read_config_mapping(path)
    try:
        return daemon_config_from_dict(data, profile)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None

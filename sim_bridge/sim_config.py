"""Simulator configuration: physics, emulated autopilot, sensors.

Frozen dataclasses validated with :func:`snamd.config.build_dataclass`: every numeric
field declares its allowed range, an unknown key or an out-of-range value raises
:class:`snamd.config.ConfigError` naming the dotted key. The vehicle itself (mass,
geometry, arm springs) is :class:`snamd.config.VehicleConfig`, shared with the core.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from snamd.config import build_dataclass, choice, num


@dataclass(frozen=True)
class PhysicsConfig:
    """XPLORER's MuJoCo models: the planar lock-step one (sim_bridge/physics.py) and the
    6-DoF one PX4 flies over HIL (sim_bridge/px4/mujoco_body.py), which takes its step,
    arms, guards, obstacle geoms and contact from here (its obstacles stand on its floor,
    ``obstacle_height_m`` tall; ``body_z_m`` is the planar model's alone)."""

    dt_s: float = num(0.002, 0.0005, 0.005, "physics step")
    integrator: str = choice("implicitfast", ("implicitfast", "implicit", "euler", "rk4"))
    wall_friction: float = num(0.2, 0.0, 2.0, "Coulomb coefficient guard/obstacle (acrylic)")
    friction_v_eps_m_s: float = num(0.005, 1e-4, 0.1,
                                    "friction regularisation: linear below this speed")
    arm_damping_nm_s_rad: float = num(0.05, 0.0, 10.0, "hinge damping per arm")
    arm_mass_kg: float = num(0.08, 0.001, 2.0, "motor + guard, lumped at the guard centre")
    arm_own_inertia_kg_m2: float = num(1e-5, 1e-7, 0.01, "arm about its own centre (z)")
    body_z_m: float = num(0.7, 0.05, 10.0, "flight height (fixed; planar model)")
    body_radius_m: float = num(0.045, 0.005, 1.0, "central body collision cylinder")
    guard_height_m: float = num(0.02, 0.002, 0.5, "guard ring height (thesis: 2 cm)")
    arm_capsule_radius_m: float = num(0.006, 0.001, 0.05, "arm collision capsule")
    obstacle_height_m: float = num(2.0, 0.1, 20.0, "obstacle geoms' height, centred on body_z_m")
    contact_timeconst_s: float = num(0.005, 0.001, 0.1, "guard/obstacle solref[0]")
    contact_dampratio: float = num(1.0, 0.1, 5.0, "guard/obstacle solref[1]")
    contact_solimp_d0: float = num(0.95, 0.0, 0.9999, "solimp dmin")
    contact_solimp_d1: float = num(0.99, 0.0, 0.9999, "solimp dmax")
    contact_solimp_width_m: float = num(0.001, 1e-5, 0.1, "solimp width")
    limit_timeconst_s: float = num(0.005, 0.001, 0.1, "arm hard-stop solref[0]")


@dataclass(frozen=True)
class AutopilotConfig:
    """Emulated PX4 offboard position + yaw control (multicopter position controller
    and rate controller collapsed to forces on the rigid body; see autopilot.py)."""

    rate_hz: float = num(250.0, 10.0, 5000.0, "controller rate; output held in between")
    pos_p: float = num(0.95, 0.05, 10.0, "MPC_XY_P, 1/s")
    vel_max_m_s: float = num(0.7, 0.05, 5.0, "horizontal velocity setpoint limit (indoors)")
    vel_p: float = num(1.8, 0.0, 20.0, "MPC_XY_VEL_P_ACC, 1/s")
    vel_i: float = num(0.4, 0.0, 20.0, "MPC_XY_VEL_I_ACC, 1/s^2")
    vel_d: float = num(0.2, 0.0, 5.0, "MPC_XY_VEL_D_ACC, on the measured acceleration")
    vel_i_limit_m_s2: float = num(2.0, 0.0, 20.0, "velocity integrator limit")
    vel_d_lpf_hz: float = num(5.0, 0.1, 200.0, "low-pass on the differentiated velocity")
    acc_max_m_s2: float = num(3.0, 0.1, 20.0, "MPC_ACC_HOR")
    tilt_max_deg: float = num(35.0, 1.0, 80.0, "MPC_TILTMAX_AIR")
    yaw_p: float = num(2.8, 0.0, 20.0, "MC_YAW_P, 1/s")
    yaw_rate_max_rad_s: float = num(1.5, 0.05, 10.0, "yaw-rate setpoint limit")
    yaw_rate_p: float = num(15.0, 0.0, 200.0, "rate loop: angular accel per rad/s error")
    yaw_rate_i: float = num(5.0, 0.0, 500.0, "rate loop integral gain, 1/s^2")
    yaw_rate_d: float = num(0.0, 0.0, 5.0, "rate loop derivative gain (measurement), -")
    yaw_rate_i_limit_rad_s2: float = num(10.0, 0.0, 500.0, "rate integrator limit")
    torque_max_nm: float = num(0.3, 0.1, 0.5, "yaw torque limit (6-inch propellers)")
    gravity_m_s2: float = num(9.80665, 9.0, 10.5)


@dataclass(frozen=True)
class SensorConfig:
    """What the companion computer receives: EKF odometry (motion capture fused) and the
    four arm-angle IMUs. White Gaussian noise; the estimate lags the truth as PX4's EKF2 on
    motion capture does, measured over HIL against the truth on its lockstep clock by
    benchmarks/bench_hil.py (position 2 ms, velocity 8 ms; the attitude and yaw rate, not
    measured, lag with the velocity). With ``accelerometer`` the specific force (PX4's
    HIGHRES_IMU) rides on each odometry sample, taken with its velocity: white noise five
    times the HIL accelerometer's (0.02 m/s^2 at 250 Hz) and a calibration bias, no
    vibration; off by default, as the daemon's ``wrench.residual`` (velocity). The arm
    angles do not lag (read off I2C as they are)."""

    odom_rate_hz: float = num(100.0, 1.0, 1000.0)
    odom_pos_delay_s: float = num(0.002, 0.0, 0.5,
                                  "position lag: published at t, the truth at t - delay")
    odom_vel_delay_s: float = num(0.008, 0.0, 0.5,
                                  "velocity, attitude and yaw-rate lag; also when a sample "
                                  "taken is published")
    pos_sigma_m: float = num(0.001, 0.0, 1.0, "per horizontal axis")
    vel_sigma_m_s: float = num(0.005, 0.0, 5.0, "per horizontal axis")
    yaw_sigma_deg: float = num(0.2, 0.0, 30.0)
    tilt_sigma_deg: float = num(0.1, 0.0, 30.0, "roll and pitch, each")
    yaw_rate_sigma_rad_s: float = num(0.01, 0.0, 5.0)
    odom_dropout_p: float = num(0.0, 0.0, 1.0, "probability a sample is lost")
    accelerometer: bool = False          # the odometry carries PX4's HIGHRES_IMU specific force
    accel_sigma_m_s2: float = num(0.1, 0.0, 10.0, "white noise per axis and sample")
    accel_bias_sigma_m_s2: float = num(0.03, 0.0, 2.0, "constant bias per axis, drawn once")
    arm_rate_hz: float = num(100.0, 1.0, 1000.0)
    arm_sigma_deg: float = num(0.3, 0.0, 30.0, "white noise per sample")
    arm_bias_sigma_deg: float = num(0.5, 0.0, 30.0, "constant bias per arm, drawn once")
    arm_dropout_p: float = num(0.0, 0.0, 1.0, "probability one arm's sample is lost")


@dataclass(frozen=True)
class SimConfig:
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)


def sim_config_from_dict(data: dict[str, Any] | None) -> SimConfig:
    """Validated :class:`SimConfig` from plain data (e.g. YAML); missing keys default."""
    cfg = build_dataclass(SimConfig, data, "sim")
    assert isinstance(cfg, SimConfig)
    return cfg


def load_sim_config(path: str | None) -> SimConfig:
    """A simulator YAML file (or the defaults when ``path`` is None); one-line errors."""
    from snamd.config import ConfigError, read_yaml

    if path is None:
        return SimConfig()
    data = read_yaml(path, "sim config")
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        return sim_config_from_dict(data or {})
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None

"""Simulated measurements for the core: EKF odometry and the four arm-angle IMUs.

Seeded (``numpy.random.Generator`` streams spawned from one seed), so equal seeds give
equal samples. Each stream samples on its own clock (``odom_rate_hz``, ``arm_rate_hz``):
a call returns a new sample once its period has elapsed and None otherwise, so the
caller may poll every physics step. Odometry lags as PX4's estimate does (measured,
sim_config.SensorConfig): the velocity, attitude and yaw rate taken from the truth at t
are published (and stamped, as PX4 stamps its estimate) at t + ``odom_vel_delay_s``, to
the physics step, with the position of ``odom_pos_delay_s`` before publishing (the truth
then, taken back along the true velocity: over 2 ms that is exact to microns). The arm
angles are stamped with the time they were taken.

Odometry (what PX4's EKF, fused with motion capture, publishes): position and velocity
with white noise per horizontal axis, z fixed at the flight height (vz = 0), the
attitude with a yaw error composed about the world z axis and a roll/pitch error about
the body axes (``q = qz(dyaw) * q_wb * qxy(droll, dpitch)``), the yaw rate with white
noise. A dropped sample returns None. With ``accelerometer`` each sample also carries
the specific force an accelerometer on the body reads, body FLU: ``R^T (a_x, a_y, g)``
with ``a`` the body's acceleration over the last physics step (the planar model's thrust
``(Fx, Fy, m g)`` lies along the body z axis, so in free air that reads nothing in the
body x-y plane; a guard's contact reaches the body through its arm spring, as on the
real frame), plus a constant bias and white noise per axis.

Arm angles: each arm's TRUE bend (relative to the body, 0 at rest in the physics) plus
the vehicle's calibrated neutral angle (``VehicleConfig.arm_neutral_deg``, the reading at
rest, so ``reading - neutral`` is what the core uses), a constant per-arm bias drawn once
from N(0, ``arm_bias_sigma_deg``) and white noise. A dropped arm is None in the tuple. A
vehicle without arm sensors (``has_arm_sensors: false``) never produces a sample.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np

from snamd.config import VehicleConfig
from snamd.frames import quat_multiply_tuple, quat_to_rotmat
from snamd.types import ArmAngles, Odometry

from .physics import TrueState
from .sim_config import PhysicsConfig, SensorConfig

_EPS_T = 1e-9


def _qsmall(rx: float, ry: float, rz: float) -> tuple[float, float, float, float]:
    """Quaternion of the rotation vector (rx, ry, rz)."""
    ang = math.sqrt(rx * rx + ry * ry + rz * rz)
    if ang < 1e-15:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(ang / 2) / ang
    return (math.cos(ang / 2), rx * s, ry * s, rz * s)


class _Clock:
    """Fixed-rate sampling schedule without drift (first sample at the first poll)."""

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz
        self.k = 0                      # index of the next sample
        self.t0: float | None = None

    def peek(self, t_s: float) -> bool:
        return self.t0 is None or t_s + _EPS_T >= self.t0 + self.k * self.period

    def due(self, t_s: float) -> bool:
        """True (and advance) when a sample is due at ``t_s``."""
        if self.t0 is None:
            self.t0 = t_s
        if t_s + _EPS_T < self.t0 + self.k * self.period:
            return False
        # skip samples the caller polled past (never bunch them up)
        self.k = int(math.floor((t_s + _EPS_T - self.t0) / self.period)) + 1
        return True


class Sensors:
    """Odometry and arm-angle streams from the true state."""

    def __init__(self, cfg: SensorConfig, vehicle: VehicleConfig, seed: int | None = 0,
                 height_m: float | None = None, gravity_m_s2: float = 9.80665):
        self.cfg = cfg
        self.vehicle = vehicle
        self.height_m = PhysicsConfig().body_z_m if height_m is None else float(height_m)
        self.n_arms = len(vehicle.arm_azimuth_deg)
        ss = np.random.SeedSequence(seed)
        # separate streams: the noise does not depend on the dropout settings
        s_bias, s_odom, s_odrop, s_arm, s_adrop, s_acc = ss.spawn(6)
        self._rng_odom = np.random.default_rng(s_odom)
        self._rng_odom_drop = np.random.default_rng(s_odrop)
        self._rng_arm = np.random.default_rng(s_arm)
        self._rng_arm_drop = np.random.default_rng(s_adrop)
        self.arm_bias_rad = np.random.default_rng(s_bias).normal(
            0.0, math.radians(cfg.arm_bias_sigma_deg), self.n_arms)
        self._arm_offset = (np.radians(np.asarray(vehicle.arm_neutral_deg, float))
                            + self.arm_bias_rad).tolist()
        self._rng_acc = np.random.default_rng(s_acc)
        self.accel_bias_m_s2 = self._rng_acc.normal(0.0, cfg.accel_bias_sigma_m_s2, 3)
        self._g = float(gravity_m_s2)     # the plant's, so the hover reads what it flies
        self._odom_clock = _Clock(cfg.odom_rate_hz)
        self._pos_delay_s = float(cfg.odom_pos_delay_s)
        self._vel_delay_s = float(cfg.odom_vel_delay_s)
        # taken, not yet published: the sample (its position still to come) and that
        # position's noise
        self._odom_queue: deque[tuple[Odometry, float, float]] = deque()
        self._arm_clock = _Clock(cfg.arm_rate_hz)
        self._sig_pos = cfg.pos_sigma_m
        self._sig_vel = cfg.vel_sigma_m_s
        self._sig_yaw = math.radians(cfg.yaw_sigma_deg)
        self._sig_tilt = math.radians(cfg.tilt_sigma_deg)
        self._sig_rate = cfg.yaw_rate_sigma_rad_s
        self._sig_arm = math.radians(cfg.arm_sigma_deg)

    def odometry_due(self, t_s: float) -> bool:
        """Whether :meth:`odometry` would take a sample at ``t_s`` (lets the caller skip
        computing the attitude in between): one is to be taken or one is to be published."""
        return self._odom_clock.peek(t_s) or self._published_due(t_s)

    def _published_due(self, t_s: float) -> bool:
        return bool(self._odom_queue) and t_s + _EPS_T >= self._odom_queue[0][0].t_s

    def odometry(self, t_s: float, state: TrueState,
                 q_wb: tuple[float, float, float, float]) -> Odometry | None:
        """The noisy odometry sample published at ``t_s`` (taken ``odom_vel_delay_s``
        earlier at ``odom_rate_hz``, its position from ``state``, the truth at ``t_s``),
        else None.

        ``q_wb`` is the true attitude (w, x, y, z), e.g.
        :func:`sim_bridge.autopilot.attitude_quaternion` of the autopilot's force.
        """
        if self._odom_clock.due(t_s):
            o = self._take_odometry(t_s, state, q_wb)
            if o is not None:
                self._odom_queue.append(o)
        if not self._published_due(t_s):
            return None
        o, n_x, n_y = self._odom_queue.popleft()
        d, sp = self._pos_delay_s, self._sig_pos
        pos = (float(state.pos_xy_m[0] - state.vel_xy_m_s[0] * d) + sp * n_x,
               float(state.pos_xy_m[1] - state.vel_xy_m_s[1] * d) + sp * n_y, self.height_m)
        return dataclasses.replace(o, pos_enu_m=pos)

    def _take_odometry(self, t_s: float, state: TrueState,
                       q_wb: tuple[float, float, float, float]
                       ) -> tuple[Odometry, float, float] | None:
        """A sample of the truth now, stamped with the time it will be published; its
        position (NaN here) is the truth when published, so its noise goes with it."""
        # every sample's noise is drawn, dropped or not: the noise of later samples does
        # not depend on the dropout probability
        e = self._rng_odom.standard_normal(8).tolist()
        acc_noise = self._rng_acc.normal(0.0, self.cfg.accel_sigma_m_s2, 3)
        p = self.cfg.odom_dropout_p
        if p > 0.0 and self._rng_odom_drop.random() < p:
            return None
        sv = self._sig_vel
        vel = (float(state.vel_xy_m_s[0]) + sv * e[2], float(state.vel_xy_m_s[1]) + sv * e[3],
               0.0)
        qm = quat_multiply_tuple
        q = qm(qm(_qsmall(0.0, 0.0, self._sig_yaw * e[4]), tuple(q_wb)),
                  _qsmall(self._sig_tilt * e[5], self._sig_tilt * e[6], 0.0))
        n = math.sqrt(sum(c * c for c in q))
        q = tuple(c / n for c in q)
        if q[0] < 0.0:
            q = tuple(-c for c in q)
        rate = float(state.yaw_rate_rad_s) + self._sig_rate * e[7]
        nan = math.nan
        o = Odometry(t_s=float(t_s) + self._vel_delay_s, pos_enu_m=(nan, nan, nan),
                     vel_enu_m_s=vel, q_wb=q, yaw_rate_rad_s=rate,  # type: ignore[arg-type]
                     specific_force_body_m_s2=self._specific_force(state, q_wb, acc_noise))
        return o, e[0], e[1]

    def _specific_force(self, state: TrueState, q_wb, noise: np.ndarray
                        ) -> tuple[float, float, float] | None:
        """The accelerometer's reading, body FLU: the body's true acceleration less
        gravity, ``R^T (a_x, a_y, g)``, plus the bias and this sample's ``noise``."""
        if not self.cfg.accelerometer:
            return None
        a = state.acc_xy_m_s2
        sf = quat_to_rotmat(q_wb).T @ np.array([float(a[0]), float(a[1]), self._g])
        sf = sf + self.accel_bias_m_s2 + noise
        return (float(sf[0]), float(sf[1]), float(sf[2]))

    def arm_angles(self, t_s: float, state: TrueState) -> ArmAngles | None:
        """Noisy arm angles when due (``arm_rate_hz``), else None."""
        if not self.vehicle.has_arm_sensors or not self._arm_clock.due(t_s):
            return None
        n = self.n_arms
        e = self._rng_arm.standard_normal(n).tolist()
        p = self.cfg.arm_dropout_p
        drop = (self._rng_arm_drop.random(n) < p).tolist() if p > 0.0 else [False] * n
        bend = state.arm_bend_rad
        out: list[float | None] = []
        for i in range(n):
            out.append(None if drop[i] else
                       float(bend[i]) + self._arm_offset[i] + self._sig_arm * e[i])
        return ArmAngles(t_s=float(t_s), angle_rad=tuple(out))

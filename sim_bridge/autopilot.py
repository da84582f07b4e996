"""An emulated PX4 offboard position + yaw controller, run inside the simulator.

It sees the TRUE state (PX4's EKF fused with motion capture is far better than anything
the companion computer has to cope with) and outputs what the planar physics takes: a
horizontal force at the CG and a yaw torque. The structure follows PX4's multicopter
position controller (``PositionControl``) and rate controller:

* position P (``MPC_XY_P``) -> velocity setpoint, its norm limited (indoors ~0.7 m/s);
* velocity PID (``MPC_XY_VEL_P/I/D_ACC``; D on the low-passed measured acceleration) ->
  acceleration setpoint, norm limited by ``MPC_ACC_HOR`` and by the tilt limit
  (``g tan(tilt_max)``), with PX4's tracking anti-windup (the integrator sees
  ``e_v - 2/P (a_sp - a_sat)`` while saturated) and a norm limit on the integrator;
* horizontal force = mass * acceleration setpoint (in steady contact with a wall the
  integrator keeps winding up until its limit, as on PX4);
* yaw P (``MC_YAW_P``) on the wrapped yaw error -> yaw-rate setpoint (limited) -> rate
  PI(D) as an angular acceleration -> torque = inertia * that, limited to what the
  propellers give (``torque_max_nm``, ~0.3 Nm for 6-inch props: it decides how freely
  the vehicle pivots round an outer corner).

The controller runs at ``AutopilotConfig.rate_hz``; between runs ``update`` returns the
held output. :func:`attitude_quaternion` gives the tilt the horizontal force implies
(vertical thrust component = m g), which the simulated odometry reports, so an odometry
residual wrench estimator ``f_ext = m a - T R e3`` sees what it would see on PX4.
"""

from __future__ import annotations

import math

import numpy as np

from snamd.frames import TWO_PI, px4_bodyz_to_attitude, wrap_2pi, wrap_pi_modulo

from .physics import TrueState
from .sim_config import AutopilotConfig


def attitude_quaternion(force_world_n, yaw_rad: float, mass_kg: float,
                        g: float = 9.80665) -> tuple[float, float, float, float]:
    """Attitude (w, x, y, z; body FLU -> world ENU) whose thrust ``(Fx, Fy, m g)``
    produces the horizontal force ``force_world_n`` while holding height, at heading
    ``yaw_rad``."""
    fx, fy = float(force_world_n[0]), float(force_world_n[1])
    return px4_bodyz_to_attitude((fx, fy, mass_kg * g), yaw_rad)


class EmulatedAutopilot:
    """PX4-like offboard position + yaw control on the true planar state."""

    attitude_quaternion = staticmethod(attitude_quaternion)

    def __init__(self, cfg: AutopilotConfig, mass_kg: float, yaw_inertia_kg_m2: float):
        self.cfg = cfg
        self.mass_kg = float(mass_kg)
        self.yaw_inertia_kg_m2 = float(yaw_inertia_kg_m2)
        self._period = 1.0 / cfg.rate_hz
        self._acc_lim = min(cfg.acc_max_m_s2,
                            cfg.gravity_m_s2 * math.tan(math.radians(cfg.tilt_max_deg)))
        self._sp: tuple[float, float, float] | None = None
        self._acc_ff = (0.0, 0.0)
        self._vel_ff = (0.0, 0.0)
        self._yaw_rate_ff = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget integrators, filters and the held output (keeps the setpoint)."""
        self._t_last: float | None = None
        self._vint = [0.0, 0.0]
        self._v_prev: tuple[float, float] | None = None
        self._acc_f = [0.0, 0.0]
        self._rint = 0.0
        self._r_prev: float | None = None
        self._rdot_f = 0.0
        self._force = np.zeros(2)
        self._torque = 0.0
        self.vel_sp_m_s = (0.0, 0.0)
        self.yaw_rate_sp_rad_s = 0.0

    # ------------------------------------------------------------------ setpoints
    def set_setpoint(self, pos_xy_m, yaw_rad: float, acc_ff_xy_m_s2=None,
                     vel_ff_xy_m_s=None, yaw_rate_ff_rad_s: float = 0.0) -> None:
        """Position + yaw, with PX4's optional acceleration feed-forward (added to the
        velocity loop's output, as PX4's PositionControl does with the setpoint's
        acceleration field)."""
        self._sp = (float(pos_xy_m[0]), float(pos_xy_m[1]), wrap_2pi(float(yaw_rad)))
        self._acc_ff = (0.0, 0.0) if acc_ff_xy_m_s2 is None else (
            float(acc_ff_xy_m_s2[0]), float(acc_ff_xy_m_s2[1]))
        self._vel_ff = (0.0, 0.0) if vel_ff_xy_m_s is None else (
            float(vel_ff_xy_m_s[0]), float(vel_ff_xy_m_s[1]))
        self._yaw_rate_ff = float(yaw_rate_ff_rad_s)

    @property
    def setpoint(self) -> tuple[float, float, float] | None:
        """(x_m, y_m, yaw_rad) being tracked, or None before the first update."""
        return self._sp

    # ------------------------------------------------------------------ control
    def update(self, t_s: float, state: TrueState) -> tuple[np.ndarray, float]:
        """(force_world_n (2,), torque_z_nm) to apply from ``t_s`` on."""
        cfg = self.cfg
        if self._t_last is not None:
            dt = t_s - self._t_last
            if dt < self._period - 1e-9:
                return self._force.copy(), self._torque
        else:
            dt = self._period
        self._t_last = t_s
        px, py = float(state.pos_xy_m[0]), float(state.pos_xy_m[1])
        vx, vy = float(state.vel_xy_m_s[0]), float(state.vel_xy_m_s[1])
        yaw, rate = float(state.yaw_rad), float(state.yaw_rate_rad_s)
        if self._sp is None:            # hold where we are
            self._sp = (px, py, wrap_2pi(yaw))
        spx, spy, spyaw = self._sp

        # ---- position P -> velocity setpoint
        vsx = cfg.pos_p * (spx - px) + self._vel_ff[0]
        vsy = cfg.pos_p * (spy - py) + self._vel_ff[1]
        n = math.hypot(vsx, vsy)
        if n > cfg.vel_max_m_s:
            vsx, vsy = vsx * cfg.vel_max_m_s / n, vsy * cfg.vel_max_m_s / n
        self.vel_sp_m_s = (vsx, vsy)

        # ---- velocity PID -> acceleration setpoint
        if self._v_prev is None:
            ax_m = ay_m = 0.0
        else:
            ax_m, ay_m = (vx - self._v_prev[0]) / dt, (vy - self._v_prev[1]) / dt
        self._v_prev = (vx, vy)
        tau = 1.0 / (TWO_PI * cfg.vel_d_lpf_hz)
        alpha = dt / (dt + tau)
        self._acc_f[0] += alpha * (ax_m - self._acc_f[0])
        self._acc_f[1] += alpha * (ay_m - self._acc_f[1])
        evx, evy = vsx - vx, vsy - vy
        asx = self._acc_ff[0] + cfg.vel_p * evx + self._vint[0] - cfg.vel_d * self._acc_f[0]
        asy = self._acc_ff[1] + cfg.vel_p * evy + self._vint[1] - cfg.vel_d * self._acc_f[1]
        n = math.hypot(asx, asy)
        satx, saty = asx, asy
        if n > self._acc_lim:
            satx, saty = asx * self._acc_lim / n, asy * self._acc_lim / n
            if cfg.vel_p > 0.0:         # PX4's tracking anti-windup
                arw = 2.0 / cfg.vel_p
                evx -= arw * (asx - satx)
                evy -= arw * (asy - saty)
        self._vint[0] += cfg.vel_i * evx * dt
        self._vint[1] += cfg.vel_i * evy * dt
        n = math.hypot(*self._vint)
        if n > cfg.vel_i_limit_m_s2:
            k = cfg.vel_i_limit_m_s2 / n
            self._vint = [self._vint[0] * k, self._vint[1] * k]
        self._force = np.array([self.mass_kg * satx, self.mass_kg * saty])

        # ---- yaw P -> rate setpoint -> rate PI(D) -> torque
        rsp = cfg.yaw_p * wrap_pi_modulo(spyaw - yaw) + self._yaw_rate_ff
        rsp = max(-cfg.yaw_rate_max_rad_s, min(cfg.yaw_rate_max_rad_s, rsp))
        self.yaw_rate_sp_rad_s = rsp
        rdot = 0.0 if self._r_prev is None else (rate - self._r_prev) / dt
        self._r_prev = rate
        self._rdot_f += alpha * (rdot - self._rdot_f)
        er = rsp - rate
        acc_cmd = cfg.yaw_rate_p * er + self._rint - cfg.yaw_rate_d * self._rdot_f
        torque = self.yaw_inertia_kg_m2 * acc_cmd
        tmax = cfg.torque_max_nm
        saturated = abs(torque) > tmax
        torque = max(-tmax, min(tmax, torque))
        # integrate unless saturated and the error would push further into saturation
        if not saturated or (er * torque) < 0.0:
            lim = cfg.yaw_rate_i_limit_rad_s2
            self._rint = max(-lim, min(lim, self._rint + cfg.yaw_rate_i * er * dt))
        self._torque = torque
        return self._force.copy(), self._torque

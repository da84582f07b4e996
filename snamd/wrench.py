"""External planar force on the vehicle: odometry residual, arm springs, Kalman fusion.

Sign convention: the estimate is the force the *obstacle exerts on the vehicle*. A wall in
front pushes the vehicle backwards, so head-on contact reads ``f_body_n[0] < 0``. The state
machine turns that into the contact normal ``C_n`` (the body side the obstacle is on) as
``C_n = -sign(f)``; see snamd/fsm.py.

1. **Odometry residual**. With ``WrenchConfig.residual: accelerometer`` and an autopilot
   that sends its accelerometer (PX4's HIGHRES_IMU, ``Odometry.specific_force_body_m_s2``)
   the residual is the specific force itself: thrust acts along the body z axis, so the
   body x-y specific force times the mass *is* the external force
   (:func:`specific_force_residual_world_n`). That is the choice for an estimator whose
   velocity is noisy and whose IMU is quiet (on PX4's SIH neither: its GNSS velocity
   disagreed with the change of its position by 0.2-0.4 m/s, its accelerometer scatters by
   up to 1.7 m/s^2 per sample; there, in free air, the velocity residual through a 0.5 s
   moving average stayed under 0.74 N in 11 of 11 flights, docs/px4-sitl.md). The default
   (``velocity``; the thesis' lab, and what every mission figure in the README was flown
   with: on motion capture PX4's velocity is clean to 1.3 mm/s) is Newton in the world
   frame,
   ``m a = T R e3 - m g e3 + f_ext``, so ``f_ext = m a - T R e3 + m g e3``. With altitude held,
   the thrust magnitude follows from the vertical balance ``T (R e3)_z = m (g + a_z)``, and
   the horizontal thrust is ``T (R e3)_xy``: the tilt the autopilot flies is what carries the
   horizontal thrust. ``a`` is the finite difference of the reported velocity between two
   odometry samples, which is the *mean* acceleration over that interval; the thrust is
   therefore averaged over the same interval (trapezoid) so the two terms line up in time.
   A first-order low-pass (``accel_lowpass_hz``) tames the differentiation noise; it starts
   from zero force (a mission starts in free air), so its first outputs are not one raw
   finite difference.

2. **Arm springs**: a propeller guard is a circle, so a frictionless contact force on it
   acts through its centre and its moment about the hinge is ``L (t . F)`` (see
   snamd/vehicle.py). The spring therefore measures ``t_i . F_i = k theta_i / L`` exactly:
   the force component along the arm's tangent. To turn that scalar into a vector we need
   the normal direction ``d``: the body axis that pushes that guard inward with the bend's
   sign. That is exact for a wall conformed to a body side (which the yaw admittance
   produces: two-point contact) and while pivoting on a corner (a rigid rotation about the
   rim point keeps the normal fixed in the body). Using the fused force's direction instead
   was tried and is unstable: the friction it contains tilts the next tick's normal further.
   The measurement is then ``F_i = (k theta_i / L) / (t_i . d) d`` plus sliding friction (see
   :func:`arm_spring_forces`), trusted along ``d`` (``arm_sigma_n``) and only loosely across
   it (``arm_perp_sigma_n``), so the odometry residual keeps oblique contacts honest.
   Each spring also holds its guard's own mass against the body's specific force (a
   tilted, pushing vehicle's arms bend with no contact), which is taken out of its moment
   first when the odometry carries the accelerometer (:func:`arm_inertial_moment_nm`).

3. **Fusion**: a Kalman filter (filterpy) on the world-frame force (a random walk whose rate
   is ``process_sigma_n_s``; the world frame because a wall's force does not turn when the
   vehicle yaws) with two measurements per tick, the residual and the arm vector. Before the
   vehicle has conformed to a wall (a first hit, at any angle) a single touching guard
   carries the whole force and its spring moment ``k theta = (c - h) x F`` is used as a
   scalar measurement instead: exact for any direction, the residual filling in the rest. With no
   arm sensors (a rigid drone, or every IMU dead) it runs on the residual alone and
   detection is slower but still works.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from filterpy.kalman import KalmanFilter

from .config_schema import VehicleConfig, WrenchConfig
from .frames import quat_to_rotmat, rot_body_to_world, thrust_axis_world, yaw_from_quat
from .types import ArmAngles, Odometry
from .vehicle import VehicleGeometry

_BODY_AXES = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


@dataclass(frozen=True)
class ArmForces:
    """What the arm springs say this tick (body frame)."""

    f_body_n: np.ndarray          # (2,) sum over guards
    cov_body_n2: np.ndarray       # (2, 2)
    guard_f_body_n: np.ndarray    # (n, 2) per guard (zeros when not in contact)
    guard_normal_body: np.ndarray  # (n, 2) unit normal d of each touching guard's contact
    bend_rad: np.ndarray          # (n,) bend minus neutral, NaN for a missing arm
    in_contact: np.ndarray        # (n,) bool
    n_ok: int                     # arms with a valid sample
    contact_moment_nm: np.ndarray  # (n,) the spring's moment less the arm's own mass's
    ringing: bool = False          # just after a yaw snap: the bends are the arms' swing


def arm_bends_rad(geom: VehicleGeometry, arms: ArmAngles | None, t_s: float,
                  timeout_s: float) -> np.ndarray:
    """Bend relative to the calibrated neutral, clamped to the mechanical range; NaN when
    the arm's sample is missing, stale or non-finite."""
    out = np.full(geom.n_arms, np.nan)
    if arms is None or t_s - arms.t_s > timeout_s or len(arms.angle_rad) != geom.n_arms:
        return out
    for i, a in enumerate(arms.angle_rad):
        if a is not None and math.isfinite(a):
            out[i] = float(np.clip(a - geom.neutral_rad[i], -geom.range_rad, geom.range_rad))
    return out


def arm_inertial_moment_nm(geom: VehicleGeometry, guard_mass_kg: float,
                           specific_force_body_m_s2: np.ndarray,
                           bend_rad: np.ndarray) -> np.ndarray:
    """The moment about each hinge of the arm's own mass, which is not contact.

    In the body frame the guard's mass ``m`` feels ``-m f_sp`` (``f_sp``: the body's
    specific force, gravity less the acceleration, what an accelerometer reads), whose
    moment about the hinge is ``-m L t . f_sp``; the spring holds it as it holds a contact.
    A quadrotor's thrust acts along its body z, so across the body ``f_sp`` is the external
    force over the vehicle's mass: pressed on a wall with 1.25 N, XPLORER tilts 6 deg to
    hold it and each arm bends 0.4 deg (0.06 N at its guard) with no contact of its own,
    and on PX4's 6-DoF flights a rear guard's noise on top read as contact
    (docs/px4-sitl.md). ``f_sp`` comes from the accelerometer
    (:meth:`WrenchEstimator._specific_force_body`); the daemon follows PX4's HIGHRES_IMU
    for it whenever the arms are read."""
    t = geom.arm_tangents_body(bend_rad)
    return -guard_mass_kg * geom.lever_m * (t @ np.asarray(specific_force_body_m_s2, float)[:2])


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def arm_spring_forces(geom: VehicleGeometry, bend_rad: np.ndarray, cfg: WrenchConfig,
                      vel_body_m_s: np.ndarray | None = None,
                      yaw_rate_rad_s: float = 0.0,
                      inertial_moment_nm: np.ndarray | None = None) -> ArmForces:
    """Contact force on each guard from its spring bend (see module doc, item 2), less
    ``inertial_moment_nm``, what the arm's own mass holds it at
    (:func:`arm_inertial_moment_nm`).

    Sliding adds Coulomb friction ``-mu N s`` at the rim point ``p = c - r_g d`` (``s``:
    the rim point's sliding direction across ``d``), whose moment about the hinge is not
    ``L t.F``. The spring balances ``(p - h) x N (d - mu s)``, which is solved for ``N``;
    the guard's force is then ``N (d - mu s)``. Without sliding (or mu = 0) it reduces to
    ``(k theta / L) / (t . d) d``.
    """
    n = geom.n_arms
    guard_f = np.zeros((n, 2))
    normals = np.zeros((n, 2))
    in_contact = np.zeros(n, dtype=bool)
    ok = np.isfinite(bend_rad)
    b0 = np.where(ok, bend_rad, 0.0)
    tangents = geom.arm_tangents_body(b0)
    centres = geom.guard_centres_body_m(b0)
    deadband = math.radians(cfg.arm_deadband_deg)
    mu = cfg.contact_friction
    v = np.zeros(2) if vel_body_m_s is None else np.asarray(vel_body_m_s, float)
    cov = np.zeros((2, 2))
    moment = geom.stiffness_nm_rad * b0
    if inertial_moment_nm is not None:
        moment = np.where(ok, moment - inertial_moment_nm, 0.0)
    for i in range(n):
        if not ok[i] or abs(moment[i]) < deadband * geom.stiffness_nm_rad:
            continue
        z = moment[i] / geom.lever_m                        # t . F  [N]
        t = tangents[i]
        # the normal: the body axis pushing this guard inward (obstacle on the guard's
        # side) whose tangential projection has the bend's sign; most sensitive one wins
        d = None
        best = 0.0
        for ax in _BODY_AXES:
            s = float(t @ ax)
            if s * z > 0 and float(centres[i] @ -ax) > 0 and abs(s) > best:
                best, d = abs(s), ax
        if d is None:
            continue
        p = centres[i] - geom.guard_radius_m * d
        slide = np.zeros(2)
        if mu > 0.0:
            vp = v + yaw_rate_rad_s * np.array([-p[1], p[0]])
            vperp = vp - (vp @ d) * d
            sp = float(np.linalg.norm(vperp))
            if sp > 0.01:
                slide = vperp / sp
        direction = d - mu * slide
        denom = _cross(p - geom.hinge_body_m[i], direction)
        if abs(denom) < 0.2 * geom.lever_m:
            continue
        normal = moment[i] / denom
        if normal <= 0.0:
            continue
        guard_f[i] = normal * direction
        normals[i] = d
        in_contact[i] = True
        perp = np.array([-d[1], d[0]])
        sig_along = cfg.arm_sigma_n * geom.lever_m / abs(denom)
        cov += sig_along**2 * np.outer(d, d) + cfg.arm_perp_sigma_n**2 * np.outer(perp, perp)
    return ArmForces(guard_f.sum(axis=0), cov, guard_f, normals, bend_rad, in_contact,
                     int(ok.sum()), moment)


def specific_force_residual_world_n(mass_kg: float, q_wb,
                                    specific_force_body_m_s2) -> np.ndarray | None:
    """External horizontal force (world, N) from one accelerometer sample, or None.

    The rotors push along the body z axis only, so whatever the accelerometer reads in the
    body x-y plane is the rest of the non-gravitational force: ``m f_xy = F_ext,body_xy``
    (contact, friction, rotor drag), with no thrust model, no tilt estimate and no
    differentiation. Taking the external force as horizontal in the world (a wall's normal
    force and sliding friction along it; the vertical friction of a guard sliding on a
    wall is small), ``F_body_xy = (R^T)_xy,xy F_world_xy``, a 2x2 system that is well
    conditioned below 60 deg of tilt (beyond it the vehicle is in a fault anyway)."""
    sf = np.asarray(specific_force_body_m_s2, float)
    if sf.shape != (3,) or not np.all(np.isfinite(sf)):
        return None
    r_top = quat_to_rotmat(q_wb)[:2, :2]          # world xy from body xy
    if abs(float(np.linalg.det(r_top))) < 0.25:
        return None
    return np.linalg.solve(r_top.T, mass_kg * sf[:2])


class OdometryResidual:
    """f_ext (world, horizontal): the accelerometer's specific force, else m a - T (R e3)_xy
    from consecutive odometry samples (``WrenchConfig.residual``)."""

    def __init__(self, mass_kg: float, cfg: WrenchConfig):
        self.m = mass_kg
        self.g = cfg.gravity_m_s2
        self.fc_hz = cfg.accel_lowpass_hz
        self.use_accelerometer = cfg.residual == "accelerometer"
        self._prev: Odometry | None = None
        self._axis_prev: np.ndarray | None = None
        self._f: np.ndarray | None = None
        self.last_kind: str | None = None      # "accelerometer" / "velocity": the last term

    def reset(self) -> None:
        self._prev, self._f, self._axis_prev = None, None, None

    def _thrust_from_axis(self, axis: np.ndarray, a_z: float) -> np.ndarray:
        tz = max(float(axis[2]), 0.2)
        return self.m * (self.g + a_z) * np.asarray(axis[:2]) / tz

    def update(self, odom: Odometry) -> np.ndarray | None:
        """New residual (world, N) or None until there is something to tell."""
        prev = self._prev
        if prev is not None and odom.t_s <= prev.t_s:
            return self._f            # same sample again: nothing new
        self._prev = odom
        dt = None if prev is None else odom.t_s - prev.t_s
        f = None
        if self.use_accelerometer and odom.specific_force_body_m_s2 is not None:
            f = specific_force_residual_world_n(self.m, odom.q_wb,
                                                odom.specific_force_body_m_s2)
            if f is not None:
                self.last_kind = "accelerometer"
                self._axis_prev = None
        if f is None:
            if dt is None:
                return None
            if dt > 0.5:              # a gap: restart the difference, keep the filter
                self._axis_prev = None
                return self._f
            f = self._velocity_residual(odom, prev, dt)
            self.last_kind = "velocity"
        # the low-pass starts from "no external force": a mission starts hovering in free
        # air, and the first difference (taken before the sample clock and the autopilot's
        # setpoint response have settled) is the noisiest of all - taken raw it once read
        # 1.9 N at the second tick and started a traversal of a wall that was not there
        f_prev = np.zeros(2) if self._f is None else self._f
        dt_f = 0.02 if dt is None or dt > 0.5 else dt
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.fc_hz * dt_f)
        self._f = f_prev + alpha * (f - f_prev)
        return self._f

    def _velocity_residual(self, odom: Odometry, prev: Odometry, dt: float) -> np.ndarray:
        """``m a - T (R e3)_xy``: ``a`` is the mean acceleration between the two samples,
        so the thrust is averaged over the same interval (trapezoid)."""
        a = (np.asarray(odom.vel_enu_m_s) - np.asarray(prev.vel_enu_m_s)) / dt
        axis_now, axis_prev = thrust_axis_world(odom.q_wb), self._axis_prev
        if axis_prev is None:
            axis_prev = thrust_axis_world(prev.q_wb)
        self._axis_prev = axis_now
        thrust = 0.5 * (self._thrust_from_axis(axis_now, a[2])
                        + self._thrust_from_axis(axis_prev, a[2]))
        return self.m * a[:2] - thrust


def follows_imu(cfg) -> bool:
    """Whether the core asks the autopilot for its accelerometer (a
    :class:`~snamd.config_schema.SnamConfig`): for the residual (``wrench.residual:
    accelerometer``), or to take each arm's own mass out of its spring
    (:func:`arm_inertial_moment_nm`) when the arms are read."""
    w, v = cfg.wrench, cfg.vehicle
    arms = v.has_arm_sensors and w.source in ("fused", "arms") and v.arm_guard_mass_kg > 0.0
    return w.residual == "accelerometer" or arms


class ArmRinging:
    """Is the body's yaw just snapped, so that the arms still swing on their springs?

    A guard slipping off an edge it was pressed on lets the autopilot's yaw loop swing the
    body back at once (PX4 over HIL: 2.3-3.9 rad/s within 40 ms, where a traversal turns
    at 0.9 rad/s at most). The arms' guards lag the swing and ring on their springs for
    about a period (:meth:`VehicleGeometry.arm_period_s`), bending 10-16 deg with nothing
    touching them: three or four guards read contact, their forces summed to 23 N. For
    ``RING_PERIODS`` periods after the rate was above ``SNAP_RATE_RAD_S`` the bends say
    nothing about contact. (The arms' own mass under the body's yaw acceleration could in
    principle be taken out as :func:`arm_inertial_moment_nm` takes out the linear one,
    but an arm's response to a 40 ms snap is its own ringing, not a quasi-static bend.)
    """

    SNAP_RATE_RAD_S = 1.5
    RING_PERIODS = 1.5

    def __init__(self, geom: VehicleGeometry):
        self.ring_s = self.RING_PERIODS * geom.arm_period_s()
        self._since_snap_s = math.inf

    def update(self, dt_s: float, yaw_rate_rad_s: float) -> bool:
        if abs(yaw_rate_rad_s) > self.SNAP_RATE_RAD_S:
            self._since_snap_s = 0.0
        else:
            self._since_snap_s += dt_s
        return self._since_snap_s < self.ring_s


class WrenchEstimator:
    """Fused external force; `update` once per control tick."""

    def __init__(self, vehicle: VehicleConfig, cfg: WrenchConfig):
        self.cfg = cfg
        self.geom = VehicleGeometry(vehicle)
        self.use_arms = vehicle.has_arm_sensors and cfg.source in ("fused", "arms")
        self.use_odom = cfg.source in ("fused", "odometry")
        self.residual = OdometryResidual(vehicle.mass_kg, cfg)
        self.guard_mass_kg = float(vehicle.arm_guard_mass_kg)
        kf = KalmanFilter(dim_x=2, dim_z=2)
        kf.x = np.zeros(2)
        kf.F = np.eye(2)
        kf.H = np.eye(2)
        kf.P = np.eye(2)
        self.kf = kf
        self._kf1 = KalmanFilter(dim_x=2, dim_z=1)     # for the one-guard moment update
        self._t: float | None = None
        self.last_arms: ArmForces | None = None
        self.ringing = ArmRinging(self.geom)

    def update(self, t_s: float, odom: Odometry, arms: ArmAngles | None,
               conformed: bool = True) -> tuple[np.ndarray, np.ndarray, ArmForces | None]:
        """Returns (f_world_n (2,), covariance_world (2, 2), arm forces or None).

        ``conformed``: the vehicle is square to the wall it touches (Traversal, pivots), so
        a guard's normal is a body axis. Before that (a first hit, at any angle) a single
        touching guard is used through its moment alone, which needs no direction.
        """
        dt = 0.02 if self._t is None else max(t_s - self._t, 1e-4)
        self._t = t_s
        kf = self.kf
        kf.predict(Q=np.eye(2) * (self.cfg.process_sigma_n_s**2) * dt)
        yaw = yaw_from_quat(odom.q_wb)
        rot = rot_body_to_world(yaw)
        arm_f = None
        if self.use_arms:
            bends = arm_bends_rad(self.geom, arms, t_s, self.cfg.arm_timeout_s)
            sf = self._specific_force_body(odom)
            inertial = None if sf is None or self.guard_mass_kg <= 0.0 else \
                arm_inertial_moment_nm(self.geom, self.guard_mass_kg, sf, bends)
            vel_b = rot.T @ np.asarray(odom.vel_enu_m_s[:2], float)
            arm_f = arm_spring_forces(self.geom, bends, self.cfg, vel_b, odom.yaw_rate_rad_s,
                                      inertial)
            arm_f = replace(arm_f, ringing=self.ringing.update(dt, odom.yaw_rate_rad_s))
            self.last_arms = arm_f
            touching = np.flatnonzero(arm_f.in_contact)
            if arm_f.ringing:
                pass                    # the arms measure their own swing, not contact
            elif arm_f.n_ok > 0 and len(touching) == 1 and self.use_odom and not conformed:
                # one guard carries the whole force: its spring moment about the hinge is
                # a scalar measurement exact for any direction; the residual does the rest
                self._moment_update(int(touching[0]), arm_f, rot)
            elif arm_f.n_ok > 0 and (len(touching) or conformed or not self.use_odom):
                # arms that are healthy and unbent also say "no force on this guard" - but
                # not before the vehicle has conformed: a force along an arm (radial) does
                # not bend it, so there the residual alone speaks
                cov = arm_f.cov_body_n2
                if not len(touching):
                    cov = np.eye(2) * self.cfg.arm_free_sigma_n**2
                kf.update(rot @ arm_f.f_body_n, R=rot @ cov @ rot.T)
        if self.use_odom:
            r = self.residual.update(odom)
            if r is not None:
                kf.update(r, R=np.eye(2) * self.cfg.odom_sigma_n**2)
        elif self.use_arms and (arm_f is None or arm_f.n_ok == 0):
            # arms-only source with every arm gone: decay towards "no known force"
            kf.update(np.zeros(2), R=np.eye(2) * 4.0)
        if not np.all(np.isfinite(kf.x)):
            kf.x = np.zeros(2)
            kf.P = np.eye(2)
        return kf.x.copy(), kf.P.copy(), arm_f

    def _specific_force_body(self, odom: Odometry) -> np.ndarray | None:
        """The specific force the arms' masses feel (body x-y, m/s^2): the accelerometer's,
        None when the odometry carries none. Only the accelerometer: it is instantaneous,
        as the arms' loading is. The odometry residual lags an impact by its low-pass, and
        the fused estimate holds the arms' own readings: taken out through either, the
        share misread first contacts in the lock-step simulator (the world suite lost 21
        of its 244 successes)."""
        sf = odom.specific_force_body_m_s2
        if sf is None or not all(math.isfinite(c) for c in sf[:2]):
            return None
        return np.array([float(sf[0]), float(sf[1])])

    def _moment_update(self, i: int, arm_f: ArmForces, rot: np.ndarray) -> None:
        """KF update with guard i's spring moment ``k theta = (c - h) x F`` (F: world).

        A frictionless contact force on a circular guard acts through its centre ``c``, so
        the lever is the arm itself whatever the (unknown) direction of the force."""
        g = self.geom
        b = np.nan_to_num(arm_f.bend_rad)
        lever = g.guard_centres_body_m(b)[i] - g.hinge_body_m[i]
        h_body = np.array([[-lever[1], lever[0]]])            # moment = h_body @ F_body
        kf1 = self._kf1
        kf1.x, kf1.P = self.kf.x, self.kf.P
        z = np.array([float(arm_f.contact_moment_nm[i])])
        kf1.update(z, R=np.array([[(self.cfg.arm_sigma_n * g.lever_m) ** 2]]),
                   H=h_body @ rot.T)
        self.kf.x, self.kf.P = kf1.x.copy(), kf1.P.copy()

    @property
    def source_label(self) -> str:
        if self.use_arms and self.use_odom:
            return "fused"
        return "arms" if self.use_arms else "odometry"

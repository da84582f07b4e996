"""Wrench estimation against synthetic inputs with a KNOWN external force.

Sign convention (snamd/wrench.py): the force is the one the obstacle exerts on the vehicle;
a wall in front reads f_x < 0 in the body frame (x forward, y left).

The odometry is generated from Newton for a point mass, m a = T + f_ext - m g e3, with the
velocity integrated in closed form; the attitude is the one whose thrust axis carries T
(snamd.frames.quat_from_thrust_axis_and_yaw). The arm bends are the springs' equilibrium
from snamd/vehicle.py: k theta = L (t(theta) . F), t the tangent of the *bent* arm (solved
by fixed-point iteration; using the rest tangent instead would misstate a 1 N force by 7 %).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from snamd.config import VehicleConfig, WrenchConfig
from snamd.frames import quat_from_thrust_axis_and_yaw, quat_to_rotmat, rot_body_to_world
from snamd.types import ArmAngles, Odometry
from snamd.vehicle import VehicleGeometry, unit
from snamd.wrench import (
    ArmRinging,
    OdometryResidual,
    WrenchEstimator,
    arm_bends_rad,
    arm_inertial_moment_nm,
    arm_spring_forces,
    follows_imu,
)

G = WrenchConfig().gravity_m_s2
M = VehicleConfig().mass_kg          # 1.2 kg
NEUTRAL_DEG = (2.0, -1.5, 0.7, -3.0)  # calibrated rest angles (subtracted by the estimator)

FRONT, LEFT, BEHIND, RIGHT = "front", "left", "behind", "right"
# a wall on each side: per-guard force on the vehicle (body) and the two guards it touches
WALLS = {
    FRONT: (np.array([-1.0, 0.0]), (0, 3)),    # front_left, front_right
    LEFT: (np.array([0.0, -1.0]), (0, 1)),     # front_left, rear_left
    BEHIND: (np.array([1.0, 0.0]), (1, 2)),    # rear_left, rear_right
    RIGHT: (np.array([0.0, 1.0]), (2, 3)),     # rear_right, front_right
}


def equilibrium_bend(geom: VehicleGeometry, i: int, f_body: np.ndarray) -> float:
    """theta with k theta = L (t(theta) . F): the spring's rest under guard force F."""
    th = 0.0
    for _ in range(100):
        t = unit(geom.az_rad[i] + th + math.pi / 2)
        new = geom.lever_m * float(t @ f_body) / geom.stiffness_nm_rad
        if abs(new - th) < 1e-15:
            break
        th = new
    return th


def bends_for(geom: VehicleGeometry, guard_forces: dict[int, np.ndarray],
              f_ext_body_n: np.ndarray | None = None) -> np.ndarray:
    """The bends under each guard's contact force; with ``f_ext_body_n``, the vehicle's
    whole external force, each arm also carries its mass's share of it (the tilt the
    rotors hold it with pulls on the guard's mass: snamd.wrench.arm_inertial_moment_nm)."""
    b = np.zeros(geom.n_arms)
    share = (np.zeros(2) if f_ext_body_n is None else
             -geom.cfg.arm_guard_mass_kg / geom.cfg.mass_kg * np.asarray(f_ext_body_n, float))
    for i in range(geom.n_arms):
        f = np.asarray(guard_forces.get(i, np.zeros(2)), float) + share
        b[i] = equilibrium_bend(geom, i, f) if f.any() else 0.0
    return b


def odom(t: float, vel_w, thrust_w, yaw: float, pos=(0.0, 0.0, 1.0)) -> Odometry:
    """Odometry whose attitude carries the world thrust vector ``thrust_w`` (3,)."""
    q = quat_from_thrust_axis_and_yaw(thrust_w, yaw)
    return Odometry(t, tuple(float(p) for p in pos), tuple(float(v) for v in vel_w),
                    tuple(float(c) for c in q), 0.0)


def hover_thrust(t_xy) -> tuple[float, float, float]:
    return (float(t_xy[0]), float(t_xy[1]), M * G)


# --------------------------------------------------------------------------- (a) residual


def _thrust_xy(t: float) -> np.ndarray:
    """A tilting thrust (N, world): the autopilot flying a manoeuvre."""
    return np.array([0.3 + 0.8 * math.sin(2.0 * t), -0.2 + 0.5 * math.cos(1.3 * t)])


def _thrust_xy_integral(t: float) -> np.ndarray:
    return np.array([0.3 * t + 0.4 * (1.0 - math.cos(2.0 * t)),
                     -0.2 * t + 0.5 / 1.3 * math.sin(1.3 * t)])


@pytest.mark.parametrize("yaw", [0.0, 1.0])
@pytest.mark.parametrize("rate_hz", [50.0, 100.0])
@pytest.mark.parametrize("a_z", [0.0, 0.6])
def test_residual_of_a_point_mass_is_the_external_force(yaw, rate_hz, a_z):
    f_ext = np.array([-1.1, 0.7])                  # world frame, N
    v0 = np.array([0.1, -0.05])
    res = OdometryResidual(M, WrenchConfig())
    dt = 1.0 / rate_hz
    out = []
    for k in range(int(3.0 * rate_hz)):
        t = k * dt
        v_xy = v0 + (_thrust_xy_integral(t) + f_ext * t) / M      # exact integral of a
        thrust = np.array([*_thrust_xy(t), M * (G + a_z)])        # vertical: climb at a_z
        r = res.update(odom(t, (v_xy[0], v_xy[1], a_z * t), thrust, yaw))
        if k == 0:
            assert r is None                                      # needs two samples
        elif t > 0.1:                         # the low-pass has left its zero-force start
            out.append(r.copy())
    out = np.array(out)
    err = np.linalg.norm(out - f_ext, axis=1) / np.linalg.norm(f_ext)
    assert err.max() < 0.02, f"worst relative error {err.max():.4f}"


def test_residual_does_not_depend_on_heading():
    f_ext = np.array([0.4, -0.9])
    runs = []
    for yaw in (0.0, 1.0, 4.0):
        res = OdometryResidual(M, WrenchConfig())
        rs = []
        for k in range(100):
            t = k * 0.02
            v_xy = (_thrust_xy_integral(t) + f_ext * t) / M
            rs.append(res.update(odom(t, (*v_xy, 0.0), hover_thrust(_thrust_xy(t)), yaw)))
        runs.append(np.array(rs[1:]))
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-9)
    np.testing.assert_allclose(runs[2], runs[0], atol=1e-9)


@pytest.mark.parametrize("yaw", [0.0, 1.0])
def test_residual_follows_a_force_step_within_0_1_s(yaw):
    """Free hover, then a constant external force from t = 1 s (thrust level)."""
    f_ext = np.array([-1.5, 0.4])
    t_on = 1.0
    res = OdometryResidual(M, WrenchConfig())
    settle = None
    for k in range(100):
        t = k * 0.02
        s = max(t - t_on, 0.0)
        v_xy = f_ext * s / M
        r = res.update(odom(t, (*v_xy, 0.0), hover_thrust((0.0, 0.0)), yaw))
        if r is None:
            continue
        if t <= t_on:
            assert np.linalg.norm(r) < 1e-9              # no force: no residual
        elif settle is None and np.linalg.norm(r - f_ext) < 0.02 * np.linalg.norm(f_ext):
            settle = t - t_on
        elif settle is not None:
            assert np.linalg.norm(r - f_ext) < 0.02 * np.linalg.norm(f_ext)
    assert settle is not None and settle < 0.1, settle


@pytest.mark.parametrize("yaw", [0.0, 1.0])
def test_pushing_a_wall_residual_is_minus_the_horizontal_thrust(yaw):
    """a = 0 while the rotors push into a wall: the wall's force is -T_xy."""
    thrust_xy = rot_body_to_world(yaw) @ np.array([1.3, -0.2])   # pushing forward-right
    res = OdometryResidual(M, WrenchConfig())
    for k in range(60):
        r = res.update(odom(k * 0.02, (0.0, 0.0, 0.0), hover_thrust(thrust_xy), yaw))
        if k > 40:                            # 0.8 s: the low-pass has left zero
            np.testing.assert_allclose(r, -thrust_xy, atol=1e-9)


def test_residual_starts_from_no_force_not_from_one_raw_difference():
    """A mission starts in free air: the first (noisiest) difference is low-passed from
    zero, not taken whole. A spurious 2 N read at the second tick once started a wall
    traversal at the take-off point."""
    cfg = WrenchConfig()
    res = OdometryResidual(M, cfg)
    assert res.update(odom(0.0, (0.0, 0.0, 0.0), hover_thrust((0.0, 0.0)), 0.0)) is None
    dt = 0.011                            # a short, compressed interval
    dv = 2.0 * dt / M                     # a 2 N-looking jump in velocity
    r = res.update(odom(dt, (dv, 0.0, 0.0), hover_thrust((0.0, 0.0)), 0.0))
    alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.accel_lowpass_hz * dt)
    np.testing.assert_allclose(r, [2.0 * alpha, 0.0], atol=1e-9)
    assert np.linalg.norm(r) < 1.0        # well below f_0 (1.5 N)


# --------------------------------------------------------------------------- (b) springs


def _geom(**kw) -> VehicleGeometry:
    return VehicleGeometry(VehicleConfig(arm_neutral_deg=NEUTRAL_DEG, **kw))


def _raw_angles(geom: VehicleGeometry, bends: np.ndarray) -> tuple[float, ...]:
    return tuple(float(b + n) for b, n in zip(bends, geom.neutral_rad, strict=True))


@pytest.mark.parametrize("side", [FRONT, LEFT, BEHIND, RIGHT])
def test_arm_springs_measure_a_wall_on_each_side(side):
    per_guard, guards = WALLS[side]
    geom = _geom()
    cfg = WrenchConfig()
    bends = bends_for(geom, {i: per_guard for i in guards})
    # the pair bends in opposite senses, several degrees, within the mechanical range
    b0, b1 = bends[guards[0]], bends[guards[1]]
    assert b0 * b1 < 0 and 3.0 < math.degrees(abs(b0)) < 30.0
    arms = ArmAngles(10.0, _raw_angles(geom, bends))
    measured = arm_bends_rad(geom, arms, 10.0, cfg.arm_timeout_s)
    np.testing.assert_allclose(measured, bends, atol=1e-12)     # neutral subtracted
    af = arm_spring_forces(geom, measured, cfg)
    total = 2.0 * per_guard
    assert np.linalg.norm(af.f_body_n - total) < 0.01 * 2.0, af.f_body_n
    assert list(af.in_contact) == [i in guards for i in range(4)]
    for i in range(4):
        expect = per_guard if i in guards else np.zeros(2)
        np.testing.assert_allclose(af.guard_f_body_n[i], expect, atol=0.01)
    assert af.n_ok == 4
    # covariance: symmetric PSD, tight along the force, loose across it
    cov = af.cov_body_n2
    np.testing.assert_allclose(cov, cov.T, atol=1e-15)
    d = per_guard / np.linalg.norm(per_guard)
    perp = np.array([-d[1], d[0]])
    assert d @ cov @ d < 0.1 * (perp @ cov @ perp)


def test_without_subtracting_neutral_the_force_would_be_wrong():
    """The neutral offsets matter: reading raw angles as bends misstates the force."""
    per_guard, guards = WALLS[FRONT]
    geom = _geom()
    cfg = WrenchConfig()
    bends = bends_for(geom, {i: per_guard for i in guards})
    raw = np.array(_raw_angles(geom, bends))
    wrong = arm_spring_forces(geom, raw, cfg).f_body_n
    right = arm_spring_forces(geom, bends, cfg).f_body_n
    assert np.linalg.norm(right - 2 * per_guard) < 0.02
    assert np.linalg.norm(wrong - 2 * per_guard) > 0.1


def test_two_point_contact_with_unequal_forces():
    geom = _geom()
    f_fl, f_fr = np.array([-0.5, 0.0]), np.array([-1.5, 0.0])
    bends = bends_for(geom, {0: f_fl, 3: f_fr})
    af = arm_spring_forces(geom, bends, WrenchConfig())
    np.testing.assert_allclose(af.guard_f_body_n[0], f_fl, atol=0.005)
    np.testing.assert_allclose(af.guard_f_body_n[3], f_fr, atol=0.015)
    assert np.linalg.norm(af.f_body_n - (f_fl + f_fr)) < 0.02


def test_the_bent_tangent_is_used():
    """Bend from the rest tangent (theta = L t0.F / k) under-reads: the estimator really
    inverts the bent-arm equilibrium, so exact bends give the exact force."""
    geom = _geom()
    f = np.array([-1.0, 0.0])
    th_exact = equilibrium_bend(geom, 0, f)
    t0 = unit(geom.az_rad[0] + math.pi / 2)
    th_naive = geom.lever_m * float(t0 @ f) / geom.stiffness_nm_rad
    assert th_exact > th_naive
    b = np.zeros(4)
    b[0] = th_exact
    assert arm_spring_forces(geom, b, WrenchConfig()).f_body_n[0] == pytest.approx(-1.0,
                                                                                  rel=1e-9)


def test_deadband_is_applied_to_the_bend_after_neutral():
    geom = _geom()
    cfg = WrenchConfig()                       # 1.0 deg deadband
    small = np.radians([0.9, 0.0, 0.0, -0.9])
    arms = ArmAngles(3.0, _raw_angles(geom, small))   # raw FR = -3.9 deg: big, but neutral
    af = arm_spring_forces(geom, arm_bends_rad(geom, arms, 3.0, cfg.arm_timeout_s), cfg)
    assert not af.in_contact.any()
    assert np.all(af.guard_f_body_n == 0.0) and np.all(af.f_body_n == 0.0)
    assert af.n_ok == 4
    big = np.radians([1.1, 0.0, 0.0, -1.1])
    arms = ArmAngles(3.0, _raw_angles(geom, big))
    af = arm_spring_forces(geom, arm_bends_rad(geom, arms, 3.0, cfg.arm_timeout_s), cfg)
    assert list(af.in_contact) == [True, False, False, True]
    # 1.1 deg at each front guard is a small push from the front
    assert -0.6 < af.f_body_n[0] < -0.3 and abs(af.f_body_n[1]) < 1e-9


def test_bends_clamped_to_the_mechanical_range():
    geom = _geom()
    cfg = WrenchConfig()
    lim = math.radians(30.0)
    raw = _raw_angles(geom, np.radians([40.0, -45.0, 29.0, -90.0]))
    b = arm_bends_rad(geom, ArmAngles(0.0, raw), 0.0, cfg.arm_timeout_s)
    np.testing.assert_allclose(b, [lim, -lim, math.radians(29.0), -lim], atol=1e-12)
    # a saturated arm reads at most the stop's force: k * 30 deg / L along its tangent
    af = arm_spring_forces(geom, np.array([lim, 0.0, 0.0, 0.0]), cfg)
    z_max = geom.stiffness_nm_rad * lim / geom.lever_m
    t = geom.arm_tangents_body(np.array([lim, 0.0, 0.0, 0.0]))[0]
    assert float(t @ af.guard_f_body_n[0]) == pytest.approx(z_max, rel=1e-12)


def test_stale_missing_and_bad_arms_are_nan():
    geom = _geom()
    cfg = WrenchConfig()
    ok = _raw_angles(geom, np.zeros(4))
    t = 5.0
    fresh = arm_bends_rad(geom, ArmAngles(t - 0.1, ok), t, cfg.arm_timeout_s)
    assert np.all(np.isfinite(fresh))
    stale = arm_bends_rad(geom, ArmAngles(t - cfg.arm_timeout_s - 0.01, ok), t,
                          cfg.arm_timeout_s)
    assert np.all(np.isnan(stale))
    assert np.all(np.isnan(arm_bends_rad(geom, None, t, cfg.arm_timeout_s)))
    some = arm_bends_rad(geom, ArmAngles(t, (ok[0], None, math.nan, ok[3])), t,
                         cfg.arm_timeout_s)
    assert np.isfinite(some[0]) and np.isnan(some[1]) and np.isnan(some[2])
    assert np.isfinite(some[3])
    assert np.all(np.isnan(arm_bends_rad(geom, ArmAngles(t, ok[:3]), t, cfg.arm_timeout_s)))
    af = arm_spring_forces(geom, some, cfg)
    assert af.n_ok == 2 and not af.in_contact.any()
    af = arm_spring_forces(geom, stale, cfg)
    assert af.n_ok == 0 and np.all(af.f_body_n == 0.0)


def test_a_missing_arm_loses_only_its_guard():
    per_guard, guards = WALLS[FRONT]
    geom = _geom()
    bends = bends_for(geom, {i: per_guard for i in guards})
    bends[3] = math.nan
    af = arm_spring_forces(geom, bends, WrenchConfig())
    assert list(af.in_contact) == [True, False, False, False]
    np.testing.assert_allclose(af.f_body_n, per_guard, atol=0.01)


# --------------------------------------------------------------------------- (c) fusion


def _wall_run(vehicle: VehicleConfig, yaw: float, f_body: np.ndarray, *,
              arms_mode: str = "bent", cfg: WrenchConfig | None = None,
              t_on: float = 0.5, t_end: float = 2.0, dt: float = 0.02, ramp_s: float = 0.0,
              conformed: bool = True, accelerometer: bool = True):
    """Hover, then from t_on a wall pressing with ``f_body`` (shared by the guards a straight
    wall touches), reached as a step or a linear ramp over ``ramp_s``; the rotors balance it
    (a = 0), and each arm carries its guard mass's share of the force too, which the
    odometry's accelerometer (``accelerometer``) lets the estimator take out.
    Returns (times, world estimates, covariances, true world force, t_on)."""
    geom = VehicleGeometry(vehicle)
    est = WrenchEstimator(vehicle, cfg or WrenchConfig())
    rot = rot_body_to_world(yaw)
    f_world = rot @ f_body
    d = -f_body / np.linalg.norm(f_body)             # towards the obstacle
    support = geom.guard_centres_body_m() @ d
    touched = [i for i in range(4) if support[i] >= support.max() - 1e-9]
    ts, xs, ps = [], [], []
    for k in range(int(round(t_end / dt))):
        t = k * dt
        scale = 0.0 if t < t_on - 1e-12 else min((t - t_on + dt) / max(ramp_s, dt), 1.0)
        f = scale * f_world
        o = odom(t, (0, 0, 0), hover_thrust(-f), yaw)
        # at rest (a = 0) the accelerometer reads gravity's opposite (body FLU), whose
        # x-y, tilted with the thrust, loads each guard's mass
        sf = quat_to_rotmat(o.q_wb).T @ np.array([0.0, 0.0, 9.80665])
        bends = bends_for(geom, {i: scale * f_body / len(touched) for i in touched},
                          vehicle.mass_kg * sf[:2])
        if arms_mode == "bent":
            arms = ArmAngles(t, _raw_angles(geom, bends))
        elif arms_mode == "none_entries":
            arms = ArmAngles(t, (None,) * 4)
        else:
            arms = None
        if accelerometer:
            o = dataclasses.replace(o, specific_force_body_m_s2=tuple(float(c) for c in sf))
        x, p, _ = est.update(t, o, arms, conformed)
        ts.append(t)
        xs.append(x)
        ps.append(p)
    return np.array(ts), np.array(xs), np.array(ps), f_world, t_on


def _latency(ts, xs, f_world, t_on, tol=0.05) -> float:
    """Time after t_on from which the estimate stays within tol of the truth."""
    err = np.linalg.norm(xs - f_world, axis=1) / np.linalg.norm(f_world)
    after = ts >= t_on - 1e-12
    bad = np.where(after & (err > tol))[0]
    first_ok = (bad[-1] + 1) if len(bad) else int(np.argmax(after))
    assert first_ok < len(ts), "never converged"
    return float(ts[first_ok] - t_on)


@pytest.mark.parametrize("yaw", [0.0, 1.0])
@pytest.mark.parametrize("side", [FRONT, LEFT])
def test_fused_estimate_meets_the_contact_latency_target(yaw, side):
    per_guard, _ = WALLS[side]
    f_body = 1.5 * per_guard
    vehicle = VehicleConfig(arm_neutral_deg=NEUTRAL_DEG)
    ts, xs, ps, f_world, t_on = _wall_run(vehicle, yaw, f_body)
    # no force before the wall: the estimate is exactly zero
    assert np.all(np.abs(xs[ts < t_on - 1e-9]) < 1e-12)
    lat = _latency(ts, xs, f_world, t_on)
    assert lat < 0.1 - 1e-9, f"fused latency {lat:.3f} s (5 ticks at 50 Hz = 0.1 s)"
    assert np.linalg.norm(xs[-1] - f_world) < 1e-3
    for p in ps:
        np.testing.assert_allclose(p, p.T, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(p) > 0)


@pytest.mark.parametrize("yaw", [0.0, 1.0])
def test_rigid_drone_converges_from_odometry_alone(yaw):
    f_body = np.array([-1.5, 0.0])
    fused = _wall_run(VehicleConfig(), yaw, f_body)
    rigid = _wall_run(VehicleConfig(has_arm_sensors=False), yaw, f_body)
    lat_fused = _latency(fused[0], fused[1], fused[3], fused[4])
    lat_rigid = _latency(rigid[0], rigid[1], rigid[3], rigid[4])
    assert lat_rigid < 0.5, f"rigid latency {lat_rigid:.3f} s"
    assert lat_fused <= lat_rigid, (lat_fused, lat_rigid)
    assert np.linalg.norm(rigid[1][-1] - rigid[3]) < 1e-3
    assert WrenchEstimator(VehicleConfig(has_arm_sensors=False),
                           WrenchConfig()).source_label == "odometry"


@pytest.mark.parametrize("arms_mode", ["none_entries", "no_message"])
def test_every_arm_missing_falls_back_to_odometry(arms_mode):
    f_body = np.array([-1.5, 0.0])
    ts, xs, _, f_world, t_on = _wall_run(VehicleConfig(), 1.0, f_body, arms_mode=arms_mode)
    assert _latency(ts, xs, f_world, t_on) < 0.5
    assert np.linalg.norm(xs[-1] - f_world) < 1e-3


def test_stale_arms_fall_back_to_odometry():
    """Arm samples frozen before the contact (older than arm_timeout_s) are ignored."""
    vehicle = VehicleConfig()
    est = WrenchEstimator(vehicle, WrenchConfig())
    frozen = ArmAngles(0.0, (0.0, 0.0, 0.0, 0.0))
    f = np.array([-1.5, 0.0])
    x = np.zeros(2)
    for k in range(50):
        t = k * 0.02
        x, _, af = est.update(t, odom(t, (0, 0, 0), hover_thrust(-f), 0.0), frozen)
        if t > 0.2 + 1e-9:
            assert af.n_ok == 0
    np.testing.assert_allclose(x, f, atol=1e-3)


@pytest.mark.parametrize("has_arms", [True, False])
def test_no_false_contact_in_60_s_of_sensor_noise(has_arms):
    rng = np.random.default_rng(2024)
    vehicle = VehicleConfig(arm_neutral_deg=NEUTRAL_DEG, has_arm_sensors=has_arms)
    geom = VehicleGeometry(vehicle)
    est = WrenchEstimator(vehicle, WrenchConfig())
    f0 = 1.5
    yaw = 0.3
    worst = np.zeros(2)
    for k in range(3000):                                  # 60 s at 50 Hz, hovering
        t = k * 0.02
        vel = rng.normal(0.0, 0.005, 3)
        bends = rng.normal(0.0, math.radians(0.3), 4)
        x, p, _ = est.update(t, odom(t, vel, hover_thrust((0, 0)), yaw),
                             ArmAngles(t, _raw_angles(geom, bends)))
        f_body = rot_body_to_world(yaw).T @ x
        worst = np.maximum(worst, np.abs(f_body))
        if k % 50 == 0:
            np.testing.assert_allclose(p, p.T, atol=1e-12)
            assert np.all(np.linalg.eigvalsh(p) > 0)
    assert np.all(worst < f0), f"max |f| seen (body x, y) = {worst} N >= f_0 = {f0} N"


def test_noise_free_hover_reads_zero():
    est = WrenchEstimator(VehicleConfig(), WrenchConfig())
    for k in range(100):
        t = k * 0.02
        x, p, _ = est.update(t, odom(t, (0, 0, 0), hover_thrust((0, 0)), 2.0),
                             ArmAngles(t, (0.0,) * 4))
    assert np.all(x == 0.0)


# One guard touching a straight wall whose normal is off the body axes (the usual first
# contact when exploring into a wall at an angle). Noise-free, consistent odometry gives
# the exact force, yet the fused estimate settles on a wrong one.
@pytest.mark.parametrize("angle_deg", [10.0, 20.0, 30.0, 40.0, 45.0, 50.0, 60.0, 70.0, 80.0])
def test_single_guard_oblique_contact_converges_to_the_true_force(angle_deg):
    """Before the vehicle has conformed to a wall (a first hit, at any angle), a single
    touching guard enters the fusion through its spring moment alone, which needs no
    direction: the fused force converges to the true one."""
    f_body = -3.0 * unit(math.radians(angle_deg))     # obstacle at angle_deg, front-left
    ts, xs, _, f_world, t_on = _wall_run(VehicleConfig(), 0.0, f_body, ramp_s=0.1,
                                         conformed=False)
    err = np.linalg.norm(xs[-1] - f_world) / 3.0
    assert err < 0.05, f"fused {xs[-1]} vs true {f_world}: {err:.0%}"


def test_conformed_single_guard_uses_the_body_axis_normal():
    """Once square to the wall (Traversal, pivots) the arm model's body-axis normal is
    used: exact for a wall on a body side, biased for an oblique one (here 30 deg), which
    is why the core only says ``conformed`` in the contact states."""
    exact = _wall_run(VehicleConfig(), 0.0, -3.0 * unit(0.0), ramp_s=0.1)
    assert np.linalg.norm(exact[1][-1] - exact[3]) / 3.0 < 0.05
    oblique = _wall_run(VehicleConfig(), 0.0, -3.0 * unit(math.radians(30.0)), ramp_s=0.1)
    assert np.linalg.norm(oblique[1][-1] - oblique[3]) / 3.0 > 0.1


def test_single_guard_oblique_contact_odometry_only_is_exact():
    """The same inputs as above through the odometry residual alone: exact."""
    for angle in (10.0, 20.0, 30.0, 40.0, 45.0, 50.0, 60.0, 70.0, 80.0):
        f_body = -3.0 * unit(math.radians(angle))
        ts, xs, _, f_world, _ = _wall_run(VehicleConfig(), 0.0, f_body, ramp_s=0.1,
                                          cfg=WrenchConfig(source="odometry"))
        np.testing.assert_allclose(xs[-1], f_world, atol=1e-6)


def friction_bend(geom: VehicleGeometry, i: int, normal_n: float, d: np.ndarray,
                  slide: np.ndarray, mu: float) -> float:
    """Bend under a Coulomb contact force N (d - mu s) applied at the rim point
    p = c(theta) - r d (friction does not act through the centre): k theta = (p - h) x F."""
    f = normal_n * (d - mu * slide)
    th = 0.0
    for _ in range(100):
        b = np.zeros(geom.n_arms)
        b[i] = th
        p = geom.guard_centres_body_m(b)[i] - geom.guard_radius_m * d
        r = p - geom.hinge_body_m[i]
        new = float(r[0] * f[1] - r[1] * f[0]) / geom.stiffness_nm_rad
        if abs(new - th) < 1e-15:
            break
        th = new
    return th


@pytest.mark.parametrize("slide_sign", [1.0, -1.0])
def test_sliding_along_a_wall_with_friction(slide_sign):
    """Front wall, 1 N normal on each front guard, sliding along +-y at 0.1 m/s with the
    configured Coulomb coefficient: friction -mu N along the sliding direction."""
    geom = VehicleGeometry(VehicleConfig())
    cfg = WrenchConfig()
    mu = cfg.contact_friction
    d = np.array([-1.0, 0.0])
    s = np.array([0.0, slide_sign])
    bends = np.zeros(4)
    for i in (0, 3):
        bends[i] = friction_bend(geom, i, 1.0, d, s, mu)
    af = arm_spring_forces(geom, bends, cfg, np.array([0.0, 0.1 * slide_sign]), 0.0)
    expect = 2.0 * (d - mu * s)
    assert np.linalg.norm(af.f_body_n - expect) < 0.01 * np.linalg.norm(expect), af.f_body_n
    for i in (0, 3):
        np.testing.assert_allclose(af.guard_f_body_n[i], d - mu * s, atol=0.01)
    # at rest the same bends are read without friction: the normal force only
    at_rest = arm_spring_forces(geom, bends, cfg)
    assert abs(at_rest.f_body_n[1]) < 1e-12


def _corner_run(cfg: WrenchConfig) -> tuple[np.ndarray, np.ndarray]:
    """A concave corner: front wall on FL and FR, left wall on FL and RL, 1 N each."""
    vehicle = VehicleConfig()
    geom = VehicleGeometry(vehicle)
    est = WrenchEstimator(vehicle, cfg)
    guards = {0: np.array([-1.0, -1.0]), 3: np.array([-1.0, 0.0]), 1: np.array([0.0, -1.0])}
    bends = bends_for(geom, guards)
    assert abs(bends[0]) < 1e-12            # FL's force is along its arm: no bend
    f = np.array([-2.0, -2.0])
    x = np.zeros(2)
    for k in range(100):
        t = k * 0.02
        x, _, _ = est.update(t, odom(t, (0, 0, 0), hover_thrust(-f), 0.0),
                             ArmAngles(t, tuple(bends)))
    return x, f


def test_concave_corner_odometry_residual_is_exact():
    x, f = _corner_run(WrenchConfig(source="odometry"))
    np.testing.assert_allclose(x, f, atol=1e-6)


@pytest.mark.xfail(strict=True, reason=(
    "concave corner (FL touching both walls, its two forces summing along its arm, so it "
    "does not bend): the arm sum omits FL's (-1, -1) N yet still carries weight, and the "
    "fused estimate settles at (-1.84, -1.84) N instead of (-2, -2) N (8 % low)"))
def test_concave_corner_fused_estimate_is_the_total_force():
    x, f = _corner_run(WrenchConfig())
    np.testing.assert_allclose(x, f, atol=0.1)


# --------------------------------------------------------------- (d) the accelerometer term


def odom_with_accel(t: float, vel_w, thrust_w, yaw: float, f_ext_xy) -> Odometry:
    """Odometry whose accelerometer reads what one at the CG would: the specific force
    ``R^T (T + F_ext) / m`` in the body frame (FLU), the external force horizontal."""
    o = odom(t, vel_w, thrust_w, yaw)
    r = quat_to_rotmat(o.q_wb)
    sf = r.T @ ((np.asarray(thrust_w, float) + np.array([*f_ext_xy, 0.0])) / M)
    return dataclasses.replace(o, specific_force_body_m_s2=tuple(float(c) for c in sf))


@pytest.mark.parametrize("yaw", [0.0, 1.0, 4.0])
@pytest.mark.parametrize("tilt_xy", [(0.0, 0.0), (2.5, -1.5), (-4.0, 3.0)])
def test_the_accelerometer_term_is_the_external_force_at_any_tilt_and_heading(yaw, tilt_xy):
    """The rotors push along the body z axis only: whatever the accelerometer reads in the
    body x-y plane, times the mass, is the external force (up to 24 deg of tilt here)."""
    f_ext = np.array([-1.3, 0.6])
    thrust = np.array([*tilt_xy, M * G])
    res = OdometryResidual(M, WrenchConfig(residual="accelerometer"))
    for k in range(40):                  # the velocity says nothing here: it stays 0
        r = res.update(odom_with_accel(k * 0.02, (0.0, 0.0, 0.0), thrust, yaw, f_ext))
    np.testing.assert_allclose(r, f_ext, atol=1e-3)
    assert res.last_kind == "accelerometer"


def test_a_noisy_estimated_velocity_reads_no_force_through_the_accelerometer():
    """PX4's SIH estimate: its velocity wanders by 0.2-0.4 m/s against the change of its
    position. Differentiated, that reads forces far above f_0 = 1.5 N in free air; the
    accelerometer (0.1 m/s^2 of noise: 0.12 N a sample) does not."""
    rng = np.random.default_rng(11)
    worst = {}
    for residual in ("velocity", "accelerometer"):
        est = WrenchEstimator(VehicleConfig(has_arm_sensors=False),
                              WrenchConfig(residual=residual))
        rng = np.random.default_rng(11)
        peak = 0.0
        for k in range(3000):                              # 60 s at 50 Hz, hovering
            t = k * 0.02
            vel = rng.normal(0.0, 0.05, 3)                 # per-sample noise of PX4's SIH
            o = odom_with_accel(t, vel, hover_thrust((0.0, 0.0)), 0.3, (0.0, 0.0))
            sf = np.asarray(o.specific_force_body_m_s2) + rng.normal(0.0, 0.1, 3)
            o = dataclasses.replace(o, specific_force_body_m_s2=tuple(sf.tolist()))
            x, _, _ = est.update(t, o, None)
            peak = max(peak, float(np.abs(x).max()))
        worst[residual] = peak
    assert worst["velocity"] > 1.5, worst          # the false contact SIH showed
    assert worst["accelerometer"] < 0.5, worst      # a third of f_0


def test_a_bad_accelerometer_sample_falls_back_to_the_velocity():
    """NaN from the accelerometer (or none at all) must not blank the estimate: the
    velocity's difference speaks for those ticks."""
    f_ext = np.array([0.8, -0.5])
    res = OdometryResidual(M, WrenchConfig(residual="accelerometer"))
    thrust = hover_thrust((0.0, 0.0))
    for k in range(60):
        t = k * 0.02
        v_xy = f_ext * t / M
        o = odom_with_accel(t, (*v_xy, 0.0), thrust, 0.5, f_ext)
        if k % 2:
            o = dataclasses.replace(o, specific_force_body_m_s2=(math.nan, 0.0, G))
        r = res.update(o)
        if k % 2:
            assert res.last_kind == "velocity"
    np.testing.assert_allclose(r, f_ext, atol=1e-6)


def test_the_velocity_residual_setting_ignores_the_accelerometer():
    """``residual: velocity`` (the default, the thesis' lab): an accelerometer that lies
    changes nothing."""
    res = OdometryResidual(M, WrenchConfig(residual="velocity"))
    for k in range(60):
        r = res.update(odom_with_accel(k * 0.02, (0.0, 0.0, 0.0), hover_thrust((0.0, 0.0)),
                                       0.0, (5.0, 5.0)))
    np.testing.assert_allclose(r, [0.0, 0.0], atol=1e-12)
    assert res.last_kind == "velocity"


def test_an_arms_own_mass_is_not_contact():
    """Pressed on a wall ahead, each arm also carries its guard's mass's share of the
    external force (the rotors' tilt pulls the masses forwards, 0.4 deg for XPLORER at
    1.25 N). Less that share the front guards read the wall's force exactly and the rear
    ones nothing; taken as contact it would overstate the front pair and, with the rear
    arms' noise on top, put rear guards on a wall they do not touch."""
    vehicle = VehicleConfig()
    geom = VehicleGeometry(vehicle)
    cfg = WrenchConfig(arm_deadband_deg=0.1)            # below the 0.4 deg share
    f_ext = np.array([-1.25, 0.0])
    per_guard = {0: f_ext / 2, 3: f_ext / 2}
    bends = bends_for(geom, per_guard, f_ext)
    assert bends[1] < -math.radians(0.3) and bends[2] > math.radians(0.3)   # rear arms
    inertial = arm_inertial_moment_nm(geom, vehicle.arm_guard_mass_kg,
                                      f_ext / vehicle.mass_kg, bends)
    af = arm_spring_forces(geom, bends, cfg, inertial_moment_nm=inertial)
    assert list(af.in_contact) == [True, False, False, True]
    np.testing.assert_allclose(af.f_body_n, f_ext, atol=1e-9)
    naive = arm_spring_forces(geom, bends, cfg)
    assert naive.in_contact[1] and naive.in_contact[2]
    assert abs(naive.guard_f_body_n[0][0] / per_guard[0][0] - 1.0) > 0.03
    none = arm_inertial_moment_nm(geom, 0.0, f_ext / vehicle.mass_kg, bends)
    assert not none.any()


def test_the_arms_masses_feel_the_accelerometer_only():
    """The force an arm's mass feels comes from the accelerometer, instantaneous as the
    arm's loading is, and from nothing else: without one the share stays in the arms (a
    few per cent of a wall's force), which the fusion with the residual absorbs."""
    vehicle = VehicleConfig()
    est = WrenchEstimator(vehicle, WrenchConfig())
    o = odom(0.0, (0, 0, 0), hover_thrust((0.0, 0.0)), 0.7)
    est.kf.x = np.array([5.0, -5.0])                        # a fused estimate, ignored
    assert est._specific_force_body(o) is None
    sf = dataclasses.replace(o, specific_force_body_m_s2=(-0.8, 0.1, 9.8))
    np.testing.assert_allclose(est._specific_force_body(sf), [-0.8, 0.1])
    bad = dataclasses.replace(o, specific_force_body_m_s2=(math.nan, 0.1, 9.8))
    assert est._specific_force_body(bad) is None
    f_body = 1.5 * WALLS[FRONT][0]
    exact = _wall_run(vehicle, 0.0, f_body)
    without = _wall_run(vehicle, 0.0, f_body, accelerometer=False)
    assert np.linalg.norm(exact[1][-1] - exact[3]) < 1e-3
    assert np.linalg.norm(without[1][-1] - without[3]) > 3e-3


def test_the_core_asks_for_the_accelerometer_when_it_reads_the_arms():
    from snamd.config import load_config
    cfg = load_config(None, "snamd")
    assert follows_imu(cfg)
    no_arms = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle,
                                                                   has_arm_sensors=False))
    assert not follows_imu(no_arms)
    assert follows_imu(dataclasses.replace(
        no_arms, wrench=dataclasses.replace(cfg.wrench, residual="accelerometer")))
    massless = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle,
                                                                    arm_guard_mass_kg=0.0))
    assert not follows_imu(massless)


def test_arms_swinging_after_a_yaw_snap_are_not_contact():
    """A yaw snap (PX4 over HIL: a guard slipping off an edge, the body swung back at
    2.3-3.9 rad/s) sets the arms ringing: 10-16 deg of bend, nothing touching. For
    RING_PERIODS of the arm's period after the rate was above SNAP_RATE_RAD_S the
    estimate takes nothing from the arms and says so (ArmForces.ringing); after it, the
    same bends count again. A traversal's own turning (0.9 rad/s) never rings."""
    vehicle = VehicleConfig()
    geom = VehicleGeometry(vehicle)
    period = geom.arm_period_s()
    assert period == pytest.approx(2 * math.pi * math.sqrt(
        vehicle.arm_guard_mass_kg * vehicle.arm_lever_m ** 2 / vehicle.arm_stiffness_nm_rad))
    ring = ArmRinging(geom)
    assert not any(ring.update(0.02, 0.9) for _ in range(50))
    assert ring.update(0.02, -2.0 * ArmRinging.SNAP_RATE_RAD_S)
    n_ring = sum(ring.update(0.02, 0.0) for _ in range(100))
    assert n_ring == pytest.approx(ArmRinging.RING_PERIODS * period / 0.02, abs=1.0)

    bends = np.radians([12.0, -9.0, 0.0, 15.0])      # the swing: three guards "touch"
    raw = tuple(float(b) for b in bends + geom.neutral_rad)

    def estimate(rate: float) -> tuple[np.ndarray, bool]:
        est = WrenchEstimator(vehicle, WrenchConfig())
        for k in range(10):                            # hovering, arms at rest
            o = odom(k * 0.02, (0, 0, 0), hover_thrust((0.0, 0.0)), 0.0)
            est.update(o.t_s, o, ArmAngles(o.t_s, tuple(float(a) for a in geom.neutral_rad)))
        o = dataclasses.replace(odom(0.2, (0, 0, 0), hover_thrust((0.0, 0.0)), 0.0),
                                yaw_rate_rad_s=rate)
        f, _, arm_f = est.update(0.2, o, ArmAngles(0.2, raw))
        return f, arm_f.ringing

    f_snap, ringing = estimate(3.0)
    assert ringing and np.linalg.norm(f_snap) < 0.1
    f_slow, ringing = estimate(0.5)
    assert not ringing and np.linalg.norm(f_slow) > 0.3   # one update towards the bends

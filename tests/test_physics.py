"""Physics, autopilot and sensor emulation of the simulator (sim_bridge)."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from sim_bridge.autopilot import EmulatedAutopilot, attitude_quaternion
from sim_bridge.physics import XplorerSim
from sim_bridge.sensors import Sensors
from sim_bridge.sim_config import (
    AutopilotConfig,
    PhysicsConfig,
    SensorConfig,
    SimConfig,
    sim_config_from_dict,
)
from sim_bridge.worlds import World, bundled_worlds, load_world, world_from_dict
from snamd.config import ConfigError, VehicleConfig
from snamd.vehicle import VehicleGeometry

VEH = VehicleConfig()
GEO = VehicleGeometry(VEH)
PHYS = PhysicsConfig()
REACH = GEO.half_extent_m()          # CG to the front guard rims, yaw 0 (0.215 m)


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def place(sim: XplorerSim, x: float, y: float, yaw: float) -> None:
    sim.data.qpos[0:3] = (x, y, yaw)
    mujoco.mj_forward(sim.model, sim.data)


def yaw_hold(st, yaw_sp: float) -> float:
    return 0.3 * wrap_pi(yaw_sp - st.yaw_rad) - 0.05 * st.yaw_rate_rad_s


def quat_to_rot(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_yaw(q) -> float:
    r = quat_to_rot(q)
    return math.atan2(r[1, 0], r[0, 0])


def quat_tilt(q) -> float:
    return math.acos(max(-1.0, min(1.0, quat_to_rot(q)[2, 2])))


def push(sim: XplorerSim, force, yaw_sp: float, seconds: float) -> None:
    for _ in range(int(round(seconds / sim.dt_s))):
        st = sim.state()
        sim.step(force, yaw_hold(st, yaw_sp))


# --------------------------------------------------------------------------- config


def test_sim_config_defaults_and_validation():
    cfg = sim_config_from_dict({"physics": {"dt_s": 0.001}, "sensors": {"odom_dropout_p": 0.1}})
    assert isinstance(cfg, SimConfig)
    assert cfg.physics.dt_s == 0.001 and cfg.physics.integrator == "implicitfast"
    assert cfg.sensors.odom_dropout_p == 0.1 and cfg.sensors.odom_rate_hz == 100.0
    assert cfg.autopilot.torque_max_nm == 0.3
    with pytest.raises(ConfigError, match=r"sim\.physics\.dt_s"):
        sim_config_from_dict({"physics": {"dt_s": 0.01}})
    with pytest.raises(ConfigError, match=r"sim\.autopilot\.torque_max_nm"):
        sim_config_from_dict({"autopilot": {"torque_max_nm": 1.0}})
    with pytest.raises(ConfigError, match="unknown key"):
        sim_config_from_dict({"sensors": {"latency_s": 0.01}})
    with pytest.raises(ConfigError, match="integrator"):
        sim_config_from_dict({"physics": {"integrator": "rk3"}})


# --------------------------------------------------------------------------- model


@pytest.mark.parametrize("name", bundled_worlds())
def test_model_builds_for_every_bundled_world(name):
    world = load_world(name)
    sim = XplorerSim(world, VEH, PHYS)
    assert sim.dt_s == PHYS.dt_s
    assert sim.model.nv == 3 + 4
    assert sim.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    st = sim.state()
    np.testing.assert_allclose(st.pos_xy_m, world.start_xy_m)
    assert st.yaw_rad == pytest.approx(world.start_yaw_rad % (2 * math.pi))
    for _ in range(5):
        sim.step(np.zeros(2), 0.0)
    st = sim.state()
    assert st.t_s == pytest.approx(5 * PHYS.dt_s)
    np.testing.assert_allclose(st.pos_xy_m, world.start_xy_m, atol=1e-12)
    assert st.contacts == ()
    n_obstacle_geoms = sum(1 for g in range(sim.model.ngeom)
                           if sim.model.geom_contype[g] == 1)
    assert (n_obstacle_geoms > 0) == bool(world.obstacles)


def test_vehicle_parts_do_not_collide_with_each_other():
    # bend two neighbouring arms fully towards each other: no contact appears
    sim = XplorerSim(load_world("empty"), VEH, PHYS)
    sim.data.qpos[3] = math.radians(30)
    sim.data.qpos[4] = math.radians(-30)
    mujoco.mj_forward(sim.model, sim.data)
    assert sim.data.ncon == 0


OBSTACLE_CASES = {
    # name: (world, start xy, push direction angle) - guard meets the obstacle head-on
    "box": ({"obstacles": [{"polygon": [[1, -0.5], [2.22, -0.5], [2.22, 0.5], [1, 0.5]]}]},
            (0.7, 0.0), 0.0),
    "triangle": ({"obstacles": [{"polygon": [[1.0, -1.0], [2.0, 0.0], [1.0, 1.0]]}]},
                 (0.6, 0.0), 0.0),
    "concave": ({"obstacles": [{"polygon": [[1, -1], [2, -1], [2, 1], [1, 1], [1.5, 0]]}]},
                (0.7, 0.6), 0.0),
    "wall": ({"obstacles": [{"wall": [[1.0, -1.0], [1.0, 1.0]], "thickness": 0.02}]},
             (0.7, 0.0), 0.0),
    "wall_joint": ({"obstacles": [{"wall": [[0.0, 1.5], [1.0, 0.5], [2.0, 1.5]],
                                   "thickness": 0.01}]},
                   (1.0, 0.0), math.pi / 2),
    "circle": ({"obstacles": [{"circle": {"center": [1.5, 0.2], "radius": 0.4}}]},
               (0.7, 0.2), 0.0),
}


@pytest.mark.parametrize("case", sorted(OBSTACLE_CASES))
def test_guard_stops_on_the_true_surface(case):
    data, start, ang = OBSTACLE_CASES[case]
    world = world_from_dict(dict(data, start=[start[0], start[1], 0.0]))
    sim = XplorerSim(world, VEH, PHYS)
    push(sim, 2.0 * np.array([math.cos(ang), math.sin(ang)]), 0.0, 1.5)
    st = sim.state()
    assert st.contacts, case
    centres = sim.guard_centres_world_m()
    gap = world.surface_distance_m(centres).min() - VEH.guard_radius_m
    assert abs(gap) < 1e-3, (case, gap)        # sub-millimetre: the solid is exact
    for c in st.contacts:
        assert c.arm_index in range(4)
        assert world.surface_distance_m(c.point_world_m[None])[0] < 1e-3


# --------------------------------------------------------------------------- dynamics


def test_free_flight_acceleration_is_force_over_mass():
    sim = XplorerSim(load_world("empty"), VEH, PHYS)
    f = np.array([0.6, -0.3])
    v = []
    for _ in range(500):                    # 1 s
        sim.step(f, 0.0)
        v.append(sim.state().vel_xy_m_s)
    v = np.array(v)
    a_expect = f / VEH.mass_kg
    a = (v[-1] - v[249]) / (250 * sim.dt_s)     # second half: arms settled
    np.testing.assert_allclose(a, a_expect, rtol=0.01)
    np.testing.assert_allclose(v[-1], a_expect * 1.0, rtol=0.01)
    st = sim.state()
    assert abs(wrap_pi(st.yaw_rad)) < 1e-6       # a force at the CG does not yaw
    # the arms lag by the inertial load: m_arm * a tangential per arm, bend L*F_t/k
    assert np.abs(st.arm_bend_rad).max() < 0.01


def test_free_flight_yaw_torque_over_inertia():
    sim = XplorerSim(load_world("empty"), VEH, PHYS)
    tq = 0.01
    for _ in range(500):
        sim.step(np.zeros(2), tq)
    st = sim.state()
    assert st.yaw_rate_rad_s == pytest.approx(tq * 1.0 / VEH.yaw_inertia_kg_m2, rel=0.02)
    np.testing.assert_allclose(st.pos_xy_m, 0.0, atol=1e-9)


@pytest.mark.parametrize("yaw0", [0.0, 0.35])
def test_static_push_bends_arms_like_springs(yaw0):
    sim = XplorerSim(load_world("box"), VEH, PHYS)
    place(sim, 0.75, 0.0, yaw0)
    f = np.array([2.0, 0.0])
    push(sim, f, yaw0, 2.5)
    st = sim.state()
    assert np.linalg.norm(st.vel_xy_m_s) < 1e-3
    # steady state: what the obstacle does is what we push with
    np.testing.assert_allclose(sim.total_contact_force_world_n(), -f, atol=0.01 * 2.0)
    assert sum(c.force_world_n for c in st.contacts) == pytest.approx(-f, abs=0.02)
    touching = {c.arm_index for c in st.contacts}
    assert touching == {0, 3}                      # the two front guards
    c, s = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
    r_wb = np.array([[c, -s], [s, c]])
    tangents = GEO.arm_tangents_body(st.arm_bend_rad)
    for con in st.contacts:
        i = con.arm_index
        f_body = r_wb.T @ con.force_world_n
        theta = VEH.arm_lever_m * float(tangents[i] @ f_body) / VEH.arm_stiffness_nm_rad
        assert abs(theta) > math.radians(2.0)
        assert st.arm_bend_rad[i] == pytest.approx(theta, rel=0.03), i
    for i in set(range(4)) - touching:
        assert abs(st.arm_bend_rad[i]) < 1e-4


def test_hard_stop_holds_at_the_arm_range():
    sim = XplorerSim(load_world("box"), VEH, PHYS)
    place(sim, 0.75, 0.0, 0.0)
    push(sim, np.array([16.0, 0.0]), 0.0, 1.5)     # springs alone would bend ~51 deg
    st = sim.state()
    lim = math.radians(VEH.arm_range_deg)
    assert st.arm_bend_rad[0] == pytest.approx(lim, abs=math.radians(0.5))
    assert st.arm_bend_rad[3] == pytest.approx(-lim, abs=math.radians(0.5))
    np.testing.assert_allclose(sim.total_contact_force_world_n(), [-16.0, 0.0], atol=0.1)


def slide_along_box(sim: XplorerSim, seconds: float, f_normal: float = 1.25,
                    v_des: float = 0.1):
    """Press the front guards on the box face (x = 1) and slide along +y (PI on vy)."""
    place(sim, 1.0 - REACH - 0.002, -0.3, 0.0)
    integ = 0.0
    log = []
    for _ in range(int(round(seconds / sim.dt_s))):
        st = sim.state()
        ev = v_des - st.vel_xy_m_s[1]
        integ += 20.0 * ev * sim.dt_s
        sim.step(np.array([f_normal, 6.0 * ev + integ]), yaw_hold(st, 0.0))
        st = sim.state()
        log.append((st.vel_xy_m_s[1], *sim.total_contact_force_world_n(), len(st.contacts)))
    return np.array(log)


def test_sliding_contact_is_smooth_and_coulomb():
    sim = XplorerSim(load_world("box"), VEH, PHYS)
    log = slide_along_box(sim, 3.0)
    steady = log[len(log) // 2:]                  # last 1.5 s
    vy, fx, fy, ncon = steady.T
    assert vy.mean() == pytest.approx(0.1, abs=0.01)
    assert ncon.min() >= 1
    normal = -fx
    assert normal.mean() == pytest.approx(1.25, rel=0.02)
    assert normal.std() < 0.05                    # per step: no make-and-break chatter
    assert np.all(normal > 1.0)
    friction = fy
    assert np.all(friction < 0)                   # opposite to the motion (+y)
    assert (-friction.mean() / normal.mean()) == pytest.approx(PHYS.wall_friction, rel=0.05)
    assert friction.std() < 0.02


def test_frictionless_option():
    sim = XplorerSim(load_world("box"), VEH, PhysicsConfig(wall_friction=0.0))
    log = slide_along_box(sim, 1.5)
    steady = log[len(log) // 2:]
    # what is left is libccd's contact normal, 2e-4 rad off the face's (0.3 mN of 1.25 N;
    # MuJoCo's native CCD, exact here, once put a guard 24 mm into a wall's end: physics.py)
    assert np.abs(steady[:, 2]).max() < 1e-3


def test_physics_is_deterministic():
    def run():
        sim = XplorerSim(load_world("corners"), VEH, PHYS)
        pilot = EmulatedAutopilot(AutopilotConfig(), VEH.mass_kg, VEH.yaw_inertia_kg_m2)
        pilot.set_setpoint((1.2, 0.3), 0.7)
        for _ in range(1500):
            st = sim.state()
            sim.step(*pilot.update(st.t_s, st))
        return sim.state()

    a, b = run(), run()
    assert a.contacts                              # it did hit the panels
    np.testing.assert_array_equal(a.pos_xy_m, b.pos_xy_m)
    np.testing.assert_array_equal(a.arm_bend_rad, b.arm_bend_rad)
    assert a.yaw_rad == b.yaw_rad


def test_reset_restores_the_start():
    sim = XplorerSim(load_world("box"), VEH, PHYS)
    s0 = sim.state()
    push(sim, np.array([3.0, 0.0]), 0.0, 0.5)
    sim.reset()
    s1 = sim.state()
    assert s1.t_s == 0.0 and s1.contacts == ()
    np.testing.assert_array_equal(s0.pos_xy_m, s1.pos_xy_m)


# --------------------------------------------------------------------------- autopilot


def fly(target, yaw_sp, seconds, cfg=None, world="empty"):
    sim = XplorerSim(load_world(world), VEH, PHYS)
    pilot = EmulatedAutopilot(cfg or AutopilotConfig(), VEH.mass_kg, VEH.yaw_inertia_kg_m2)
    if target is not None:
        pilot.set_setpoint(target, yaw_sp)
    log = []
    for _ in range(int(round(seconds / sim.dt_s))):
        st = sim.state()
        f, tq = pilot.update(st.t_s, st)
        sim.step(f, tq)
        log.append((*st.pos_xy_m, st.yaw_rad, *f, tq))
    return np.array(log), sim, pilot


def test_autopilot_converges_without_overshoot():
    # a frontier step (d_step = 0.25 m) with a yaw hold
    target = np.array([0.25, 0.0])
    log, sim, _ = fly(target, 0.0, 8.0)
    progress = log[:, 0]
    assert progress.max() - 0.25 < 0.03           # PX4 gains: ~2.5 cm overshoot
    np.testing.assert_allclose(log[-1, :2], target, atol=0.003)
    assert np.abs([wrap_pi(y) for y in log[:, 2]]).max() < 1e-3
    # the limits: |a| <= MPC_ACC_HOR, |torque| <= torque_max
    assert np.linalg.norm(log[:, 3:5], axis=1).max() <= 3.0 * VEH.mass_kg + 1e-9


def test_autopilot_long_step_and_yaw_step():
    target = np.array([1.0, -0.5])
    log, sim, pilot = fly(target, 1.2, 14.0)
    d = np.linalg.norm(target)
    progress = log[:, :2] @ target / d
    assert progress.max() - d < 0.12 * d           # saturated at 0.7 m/s, then ~10 %
    np.testing.assert_allclose(log[-1, :2], target, atol=0.01)
    yaws = np.array([wrap_pi(y) for y in log[:, 2]])
    assert yaws[-1] == pytest.approx(1.2, abs=1e-3)
    assert yaws.max() < 1.2 + 0.03
    assert np.abs(log[:, 5]).max() <= pilot.cfg.torque_max_nm + 1e-12
    vel_sp = np.linalg.norm(pilot.vel_sp_m_s)
    assert vel_sp < 0.01


def test_autopilot_holds_position_without_setpoint():
    sim = XplorerSim(world_from_dict({"start": [0.3, -0.2, 90.0]}), VEH, PHYS)
    pilot = EmulatedAutopilot(AutopilotConfig(), VEH.mass_kg, VEH.yaw_inertia_kg_m2)
    for _ in range(1000):
        st = sim.state()
        sim.step(*pilot.update(st.t_s, st))
    st = sim.state()
    np.testing.assert_allclose(st.pos_xy_m, [0.3, -0.2], atol=1e-6)
    assert st.yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)
    assert pilot.setpoint == pytest.approx((0.3, -0.2, math.pi / 2))


def test_autopilot_yaw_torque_saturates():
    # a big yaw step: the torque limit caps the angular acceleration
    cfg = AutopilotConfig(torque_max_nm=0.1)
    sim = XplorerSim(load_world("empty"), VEH, PHYS)
    pilot = EmulatedAutopilot(cfg, VEH.mass_kg, VEH.yaw_inertia_kg_m2)
    pilot.set_setpoint((0.0, 0.0), math.pi / 2 + 0.5)
    st = sim.state()
    f, tq = pilot.update(st.t_s, st)
    assert tq == pytest.approx(0.1)
    assert pilot.yaw_rate_sp_rad_s == pytest.approx(cfg.yaw_rate_max_rad_s)


def test_autopilot_output_is_held_between_updates():
    sim = XplorerSim(load_world("empty"), VEH, PHYS)
    pilot = EmulatedAutopilot(AutopilotConfig(rate_hz=100.0), VEH.mass_kg,
                              VEH.yaw_inertia_kg_m2)
    pilot.set_setpoint((1.0, 0.0), 0.0)
    outs = []
    for _ in range(10):
        st = sim.state()
        f, tq = pilot.update(st.t_s, st)
        sim.step(f, tq)
        outs.append(f[0])
    assert len(set(outs[:5])) == 1 and len(set(outs)) == 2


@pytest.mark.parametrize("force,yaw", [((0.0, 0.0), 0.3), ((2.0, 0.0), 0.0),
                                       ((-1.0, 3.0), 2.0), ((0.5, -4.0), 5.5)])
def test_attitude_quaternion_thrust_axis(force, yaw):
    m, g = VEH.mass_kg, 9.80665
    q = attitude_quaternion(np.array(force), yaw, m, g)
    assert q == pytest.approx(EmulatedAutopilot.attitude_quaternion(force, yaw, m, g))
    assert np.linalg.norm(q) == pytest.approx(1.0)
    r = quat_to_rot(q)
    thrust = np.array([force[0], force[1], m * g])
    axis = thrust / np.linalg.norm(thrust)
    np.testing.assert_allclose(r[:, 2], axis, atol=1e-12)
    assert wrap_pi(quat_yaw(q) - yaw) == pytest.approx(0.0, abs=1e-12)
    # the odometry-residual wrench estimator: T R e3, horizontal part = the force
    t_mag = m * g / r[2, 2]
    np.testing.assert_allclose((t_mag * r[:, 2])[:2], force, atol=1e-9)


def test_attitude_quaternion_agrees_with_snamd_frames():
    frames = pytest.importorskip("snamd.frames")
    rng = np.random.default_rng(0)
    for _ in range(50):
        f = rng.normal(0.0, 3.0, 2)
        yaw = rng.uniform(0.0, 2 * math.pi)
        q = np.array(attitude_quaternion(f, yaw, VEH.mass_kg, 9.80665))
        ref = np.asarray(frames.quat_from_thrust_axis_and_yaw(
            (f[0], f[1], VEH.mass_kg * 9.80665), yaw))
        np.testing.assert_allclose(q, ref * np.sign(ref[0]), atol=1e-12)
        assert frames.yaw_from_quat(q) == pytest.approx(yaw, abs=1e-9)


def test_yaw_is_wrapped_to_0_2pi():
    sim = XplorerSim(World("w", (0.0, 0.0), -1e-17), VEH, PHYS)
    assert sim.state().yaw_rad == 0.0
    sim = XplorerSim(World("w", (0.0, 0.0), -0.5), VEH, PHYS)
    assert sim.state().yaw_rad == pytest.approx(2 * math.pi - 0.5)


# --------------------------------------------------------------------------- sensors


def sample_stream(sensors: Sensors, state, seconds: float, dt: float = 0.002,
                  q=(1.0, 0.0, 0.0, 0.0)):
    odo, arms = [], []
    for k in range(int(round(seconds / dt))):
        t = k * dt
        o = sensors.odometry(t, state, q)
        a = sensors.arm_angles(t, state)
        odo.append((t, o))
        arms.append((t, a))
    return odo, arms


def still_state(sim=None):
    sim = sim or XplorerSim(load_world("empty"), VEH, PHYS)
    return sim.state()


def test_sensor_rates_are_100_hz():
    sensors = Sensors(SensorConfig(), VEH, seed=3)
    odo, arms = sample_stream(sensors, still_state(), 2.0)
    t_odo = [t for t, o in odo if o is not None]
    t_arm = [t for t, a in arms if a is not None]
    assert len(t_odo) == 200 and len(t_arm) == 200
    np.testing.assert_allclose(np.diff(t_odo), 0.01, atol=1e-9)
    np.testing.assert_allclose(np.diff(t_arm), 0.01, atol=1e-9)
    assert all(o.t_s == pytest.approx(t, abs=1e-12) for t, o in odo if o is not None)
    assert t_odo[0] == pytest.approx(SensorConfig().odom_vel_delay_s)   # published late
    # a dt that does not divide the period: the average rate is still 100 Hz
    sensors = Sensors(SensorConfig(), VEH, seed=3)
    odo, _ = sample_stream(sensors, still_state(), 2.0, dt=0.003)
    assert sum(o is not None for _, o in odo) == pytest.approx(200, abs=1)


def test_sensor_noise_statistics_match_the_config():
    cfg = SensorConfig()
    st = still_state()
    sensors = Sensors(cfg, VEH, seed=11)
    q_true = attitude_quaternion((1.0, -0.5), 0.8, VEH.mass_kg)
    odo, arms = sample_stream(sensors, st, 40.0, q=q_true)    # 4000 samples
    odo = [o for _, o in odo if o is not None]
    pos = np.array([o.pos_enu_m for o in odo])
    vel = np.array([o.vel_enu_m_s for o in odo])
    rate = np.array([o.yaw_rate_rad_s for o in odo])
    tol = 0.06                                        # ~4 sigma of a 4000-sample std
    for axis in (0, 1):
        assert pos[:, axis].std() == pytest.approx(cfg.pos_sigma_m, rel=tol)
        assert vel[:, axis].std() == pytest.approx(cfg.vel_sigma_m_s, rel=tol)
    assert abs(pos[:, 0].mean()) < 4 * cfg.pos_sigma_m / math.sqrt(len(pos))
    assert np.all(pos[:, 2] == PHYS.body_z_m) and np.all(vel[:, 2] == 0.0)
    assert rate.std() == pytest.approx(cfg.yaw_rate_sigma_rad_s, rel=tol)
    yaw_err = np.array([wrap_pi(quat_yaw(o.q_wb) - 0.8) for o in odo])
    assert np.degrees(yaw_err.std()) == pytest.approx(cfg.yaw_sigma_deg, rel=tol)
    # tilt noise: the thrust axis wobbles by ~sigma per axis around the true one
    z_true = quat_to_rot(q_true)[:, 2]
    tilt_err = np.array([math.acos(min(1.0, quat_to_rot(o.q_wb)[:, 2] @ z_true)) for o in odo])
    rms = np.degrees(math.sqrt(np.mean(tilt_err ** 2)))
    assert rms == pytest.approx(cfg.tilt_sigma_deg * math.sqrt(2), rel=tol)
    assert all(np.linalg.norm(o.q_wb) == pytest.approx(1.0) for o in odo[:20])
    # arms: constant bias per arm + white noise around the true bend (0 here)
    a = np.array([s.angle_rad for _, s in arms if s is not None])
    np.testing.assert_allclose(a.mean(axis=0), sensors.arm_bias_rad,
                               atol=4 * math.radians(cfg.arm_sigma_deg) / math.sqrt(len(a)))
    np.testing.assert_allclose(np.degrees(a.std(axis=0)), cfg.arm_sigma_deg, rtol=tol)
    assert np.all(np.abs(np.degrees(sensors.arm_bias_rad)) < 4 * cfg.arm_bias_sigma_deg)
    # the bias is drawn from N(0, 0.5 deg): across many seeds its spread matches
    biases = np.concatenate([Sensors(cfg, VEH, seed=s).arm_bias_rad for s in range(300)])
    assert np.degrees(biases.std()) == pytest.approx(cfg.arm_bias_sigma_deg, rel=0.1)


def test_arm_angles_follow_the_true_bend():
    sim = XplorerSim(load_world("box"), VEH, PHYS)
    place(sim, 0.75, 0.0, 0.0)
    push(sim, np.array([2.0, 0.0]), 0.0, 1.0)
    st = sim.state()
    cfg = SensorConfig(arm_sigma_deg=0.0)
    veh = VehicleConfig(arm_neutral_deg=(1.0, -2.0, 0.5, 0.0))
    sensors = Sensors(cfg, veh, seed=5)
    a = sensors.arm_angles(st.t_s, st)
    expect = st.arm_bend_rad + np.radians(veh.arm_neutral_deg) + sensors.arm_bias_rad
    np.testing.assert_allclose(a.angle_rad, expect, atol=1e-12)
    assert a.t_s == st.t_s


def test_sensor_dropouts_produce_none():
    cfg = SensorConfig(odom_dropout_p=0.3, arm_dropout_p=0.2)
    sensors = Sensors(cfg, VEH, seed=2)
    odo, arms = sample_stream(sensors, still_state(), 20.0)
    lag = cfg.odom_vel_delay_s                       # published that long after taken
    due = [o for t, o in odo if abs((t - lag) * 100 - round((t - lag) * 100)) < 1e-6]
    assert len(due) == 2000
    lost = sum(o is None for o in due) / len(due)
    assert lost == pytest.approx(0.3, abs=0.04)
    samples = [a for _, a in arms if a is not None]
    assert len(samples) == 2000                    # the tuple comes, single arms are None
    missing = np.array([[v is None for v in a.angle_rad] for a in samples])
    assert missing.mean() == pytest.approx(0.2, abs=0.03)
    assert missing.mean(axis=0).min() > 0.1 and missing.mean(axis=0).max() < 0.3
    # no dropout: never None
    odo, arms = sample_stream(Sensors(SensorConfig(), VEH, seed=2), still_state(), 1.0)
    assert all(v is not None for _, a in arms if a is not None for v in a.angle_rad)
    # the noise does not depend on the dropout settings
    s1 = Sensors(SensorConfig(), VEH, seed=9)
    s2 = Sensors(SensorConfig(odom_dropout_p=0.5), VEH, seed=9)
    st = still_state()
    for k in range(50):
        t = k * 0.01
        o1, o2 = s1.odometry(t, st, (1, 0, 0, 0)), s2.odometry(t, st, (1, 0, 0, 0))
        if o2 is not None:
            assert o1 == o2


def test_no_arm_samples_without_arm_sensors():
    sensors = Sensors(SensorConfig(), VehicleConfig(has_arm_sensors=False), seed=0)
    _, arms = sample_stream(sensors, still_state(), 0.2)
    assert all(a is None for _, a in arms)


def test_sensors_are_deterministic_for_equal_seeds():
    st = still_state()
    a1, b1 = sample_stream(Sensors(SensorConfig(odom_dropout_p=0.1), VEH, seed=42), st, 0.5)
    a2, b2 = sample_stream(Sensors(SensorConfig(odom_dropout_p=0.1), VEH, seed=42), st, 0.5)
    a3, _ = sample_stream(Sensors(SensorConfig(odom_dropout_p=0.1), VEH, seed=43), st, 0.5)
    assert a1 == a2 and b1 == b2
    assert a1 != a3


def test_odometry_reports_the_true_state_within_noise():
    sim = XplorerSim(World("w", (0.4, -0.3), 2.0), VEH, PHYS)
    for _ in range(100):
        sim.step(np.array([0.5, 0.2]), 0.005)
    st = sim.state()
    sensors = Sensors(SensorConfig(odom_pos_delay_s=0.0, odom_vel_delay_s=0.0), VEH, seed=1)
    f = np.array([0.5, 0.2])
    assert sensors.odometry_due(st.t_s)
    o = sensors.odometry(st.t_s, st, attitude_quaternion(f, st.yaw_rad, VEH.mass_kg))
    assert not sensors.odometry_due(st.t_s + 0.005)
    assert o.is_finite()
    np.testing.assert_allclose(o.pos_enu_m[:2], st.pos_xy_m, atol=0.005)
    np.testing.assert_allclose(o.vel_enu_m_s[:2], st.vel_xy_m_s, atol=0.025)
    assert wrap_pi(quat_yaw(o.q_wb) - st.yaw_rad) == pytest.approx(0.0, abs=math.radians(1))
    assert o.yaw_rate_rad_s == pytest.approx(st.yaw_rate_rad_s, abs=0.05)
    tilt = math.atan(np.linalg.norm(f) / (VEH.mass_kg * 9.80665))
    assert quat_tilt(o.q_wb) == pytest.approx(tilt, abs=math.radians(0.5))


def test_odometry_lags_the_truth_by_the_estimators_delays():
    """PX4's EKF2 on motion capture, measured over HIL: the velocity (and attitude, yaw
    rate) published at t is the truth at t - 8 ms, the position the truth at t - 2 ms; a
    sample is stamped when published; zero delays publish the truth at once."""
    cfg = SensorConfig(odom_pos_delay_s=0.002, odom_vel_delay_s=0.008, pos_sigma_m=0.0,
                       vel_sigma_m_s=0.0, yaw_rate_sigma_rad_s=0.0)
    sensors = Sensors(cfg, VEH, seed=0)
    sim = XplorerSim(World("w", (0.0, 0.0), 2.0), VEH, PHYS)
    got, pos, vel = [], {}, {}
    for k in range(100):
        st = sim.state()
        pos[k], vel[k] = float(st.pos_xy_m[0]), float(st.vel_xy_m_s[0])
        if sensors.odometry_due(st.t_s):
            o = sensors.odometry(st.t_s, st, (1.0, 0.0, 0.0, 0.0))
            if o is not None:
                got.append((k, st.t_s, o))
        sim.step(np.array([1.0, 0.0]), 0.002)          # 2 ms steps, accelerating +x
    assert len(got) >= 15
    for k, t, o in got:
        assert o.t_s == pytest.approx(t, abs=1e-9)
        assert o.vel_enu_m_s[0] == pytest.approx(vel[k - 4], abs=1e-12)     # 8 ms back
        assert o.pos_enu_m[0] == pytest.approx(pos[k - 1], abs=2e-6)        # 2 ms back
        assert o.vel_enu_m_s[0] < vel[k] and o.pos_enu_m[0] < pos[k]
    now = Sensors(dataclasses.replace(cfg, odom_pos_delay_s=0.0, odom_vel_delay_s=0.0),
                  VEH, seed=0)
    st = sim.state()
    o = now.odometry(st.t_s, st, (1.0, 0.0, 0.0, 0.0))
    assert o.t_s == st.t_s and o.pos_enu_m[0] == float(st.pos_xy_m[0])
    assert o.vel_enu_m_s[0] == float(st.vel_xy_m_s[0])


# --------------------------------------------------------------------------- the plant


def test_plant_step_is_the_controller_the_sensors_and_the_physics_in_that_order():
    """Plant.step = controller on the state before the step, the sensors sampled on that
    state with the tilt the actuation implies, then one physics step: bit for bit what
    the three parts give when joined by hand."""
    from sim_bridge.plant import Plant

    world, cfg, g = load_world("box"), SimConfig(), 9.80665
    plant = Plant.emulated_px4(world, VEH, cfg, 7, g)
    sim = XplorerSim(world, VEH, cfg.physics)
    pilot = EmulatedAutopilot(cfg.autopilot, VEH.mass_kg, VEH.yaw_inertia_kg_m2)
    sensors = Sensors(cfg.sensors, VEH, 7, height_m=cfg.physics.body_z_m)
    for c in (plant.controller, pilot):         # into the box's wall, turning
        c.set_setpoint((1.5, 0.2), 0.4)
    n_odom = n_arms = touching = 0
    for _ in range(1500):
        s = sim.state()
        force, torque = pilot.update(s.t_s, s)
        q = attitude_quaternion(force, s.yaw_rad, VEH.mass_kg, g)
        due = sensors.odometry_due(s.t_s)       # a sample to take or one to publish
        odom, arms = sensors.odometry(s.t_s, s, q), sensors.arm_angles(s.t_s, s)
        sim.step(force, torque)
        out = plant.step()
        assert out.state.t_s == s.t_s and np.array_equal(out.force_world_n, force)
        assert out.torque_z_nm == torque
        assert out.odometry == odom and out.arm_angles == arms
        assert (out.q_wb is None) == (not due)
        n_odom += odom is not None
        n_arms += arms is not None
        touching += bool(s.contacts)
    assert np.array_equal(plant.state().pos_xy_m, sim.state().pos_xy_m)
    assert plant.state().yaw_rad == sim.state().yaw_rad
    assert n_odom == 300 and n_arms > 0               # 3 s at 100 Hz (the first 8 ms late)
    assert touching                                  # it did reach the wall


def test_a_grounded_plant_is_not_flown_and_stays_put():
    from sim_bridge.plant import Plant

    plant = Plant.emulated_px4(load_world("empty"), VEH, SimConfig(), 0, 9.80665)
    p0 = plant.state().pos_xy_m.copy()
    plant.controller.set_setpoint((1.0, 1.0), 1.0)
    for _ in range(200):
        out = plant.step(grounded=True)
        assert np.array_equal(out.force_world_n, np.zeros(2)) and out.torque_z_nm == 0.0
    assert np.array_equal(plant.state().pos_xy_m, p0)
    assert plant.controller.vel_sp_m_s == (0.0, 0.0)   # its controller never ran


def test_the_accelerometer_reads_the_bodys_acceleration_less_gravity_in_the_body_frame():
    """``R^T (a_x, a_y, g)`` in FLU: level and still it reads g up; the planar model's
    thrust lies along the body z axis, so in free air (a = F / m) the body x-y reading is
    zero however the vehicle leans; no motion: bias and noise only."""
    from sim_bridge.physics import TrueState
    from snamd.frames import quat_from_thrust_axis_and_yaw, quat_to_rotmat
    cfg = SensorConfig(odom_pos_delay_s=0.0, odom_vel_delay_s=0.0, accelerometer=True,
                       accel_sigma_m_s2=0.0, accel_bias_sigma_m_s2=0.0)
    m, g = VEH.mass_kg, 9.80665
    thrust = np.array([0.8, -0.3, m * g])        # the autopilot accelerating the vehicle
    yaw = 0.7
    q = tuple(float(c) for c in quat_from_thrust_axis_and_yaw(thrust, yaw))
    st = TrueState(0.0, np.zeros(2), np.zeros(2), yaw, 0.0, np.zeros(4), (),
                   acc_xy_m_s2=thrust[:2] / m)
    o = Sensors(cfg, VEH, seed=0).odometry(0.0, st, q)
    assert o.specific_force_body_m_s2 == pytest.approx(
        (0.0, 0.0, float(np.linalg.norm(thrust)) / m), abs=1e-12)
    pushed = dataclasses.replace(st, acc_xy_m_s2=np.zeros(2))   # held by a wall
    o = Sensors(cfg, VEH, seed=0).odometry(0.0, pushed, q)
    want = quat_to_rotmat(q).T @ np.array([0.0, 0.0, g])
    assert o.specific_force_body_m_s2 == pytest.approx(tuple(want), abs=1e-12)
    level = (1.0, 0.0, 0.0, 0.0)
    still = dataclasses.replace(st, acc_xy_m_s2=np.zeros(2))
    noisy = Sensors(SensorConfig(odom_pos_delay_s=0.0, odom_vel_delay_s=0.0,
                                 accelerometer=True), VEH, seed=3)
    xy = np.array([noisy.odometry(k * 0.01, dataclasses.replace(still, t_s=k * 0.01), level)
                   .specific_force_body_m_s2[:2] for k in range(2000)])
    assert np.abs(xy.mean(axis=0) - noisy.accel_bias_m_s2[:2]).max() < 0.01
    assert xy.std(axis=0) == pytest.approx([0.1, 0.1], rel=0.1)
    off = Sensors(SensorConfig(odom_vel_delay_s=0.0), VEH, seed=0)       # the default
    assert off.odometry(0.0, st, q).specific_force_body_m_s2 is None



# a configuration met in lock-step corners, seed 0: the leading guard (guard1) just touching
# the 5 mm end cylinder of the diagonal panel (obs0_6) as it rolls past the panel's end
_AT_A_WALLS_END_QPOS = [-0.6452655678236298, 1.712091792673782, -1.1108772457108125,
                        -0.07570415515967915, 0.007955874525890598, 0.0013352293595175508,
                        0.0002691852019836417]


def test_a_guard_touching_a_walls_end_is_not_read_deep_inside_it():
    """MuJoCo's native CCD reads this touch as the guard 24.3 mm inside the end cylinder
    (the next step's 496 N flung the vehicle off at 0.8 m/s and lost the mission); the
    simulator uses libccd, which reads it as the touch it is. A MuJoCo release whose
    collider regresses here fails this test."""
    sim = XplorerSim(load_world("corners"), VEH, PHYS)
    sim.data.qpos[:] = _AT_A_WALLS_END_QPOS
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    dists = [sim.data.contact[c].dist for c in range(sim.data.ncon)]
    assert len(dists) == 2                                 # guard0 on the panel, guard1 its end
    assert min(dists) > -1e-4
    sim.step(np.zeros(2), 0.0)
    assert np.hypot(*sim.total_contact_force_world_n()) < 5.0

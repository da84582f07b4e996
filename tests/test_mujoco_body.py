"""XPLORER's 6-DoF MuJoCo body, the vehicle PX4 flies over HIL (sim_bridge/px4/mujoco_body.py):
its frames, rotors, arms, walls and floor, without PX4."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.physics import build_model_xml
from sim_bridge.px4.hil import SensorNoise, hil_sensor_msg
from sim_bridge.px4.mujoco_body import (
    G_M_S2,
    PX4_ROTOR_ARM,
    REST_Z_M,
    MujocoQuad,
    QuadModel,
    QuadState,
    build_quad_xml,
)
from sim_bridge.sim_config import PhysicsConfig
from sim_bridge.worlds import load_world
from snamd.config import VehicleConfig
from snamd.frames import quat_multiply, roll_pitch_from_quat, yaw_pi_from_quat

M = QuadModel()


def _hover(z_ned_m: float = -1.0, **kw) -> QuadState:
    kw.setdefault("motor_u", np.full(4, M.hover_u))
    return QuadState(pos_ned_m=np.array([0.0, 0.0, z_ned_m]), **kw)


def _run(body: MujocoQuad, u, n: int, **kw) -> QuadState:
    for _ in range(n):
        body.step(np.asarray(u, float), **kw)
    return body.state()


def test_the_vehicle_starts_on_the_floor_at_the_worlds_start_facing_its_heading():
    """PX4's local NED origin is where the vehicle rests; box starts facing east (ENU 0),
    PX4's yaw 90 deg. At rest on its skids the accelerometer reads g up (FRD -z)."""
    w = load_world("box")
    b = MujocoQuad(M, w)
    s = _run(b, np.zeros(4), 500)                           # 1 s settling on the skids
    assert np.abs(s.pos_ned_m).max() < 1e-3 and np.abs(s.vel_ned_m_s).max() < 1e-3
    assert yaw_pi_from_quat(s.q_frd_to_ned) == pytest.approx(math.pi / 2, abs=1e-6)
    assert s.q_frd_to_ned[0] >= 0.0
    quiet = SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0)
    msg = hil_sensor_msg(s, 4000, np.random.default_rng(0), quiet)
    assert (msg.xacc, msg.yacc, msg.zacc) == pytest.approx((0.0, 0.0, -G_M_S2), abs=0.01)
    assert b.data.qpos[0:2] == pytest.approx(w.start_xy_m)


def test_a_state_set_reads_back_in_px4s_frames():
    """NED/FRD in, MuJoCo's ENU/FLU inside, NED/FRD out: north velocity is MuJoCo's +y,
    an FRD roll rate is FLU +x, a yaw rate to the right (FRD +z) is FLU -z."""
    b = MujocoQuad(M)
    half = math.radians(30.0) / 2
    q_yaw = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
    q_roll = np.array([math.cos(0.05), math.sin(0.05), 0.0, 0.0])
    q = quat_multiply(q_yaw, q_roll)
    s0 = _hover(-1.5, vel_ned_m_s=np.array([0.3, -0.2, 0.1]), q_frd_to_ned=q,
                rates_frd_rad_s=np.array([0.1, 0.2, 0.3]),
                arm_bend_rad=np.radians([2.0, -1.0, 0.5, 0.0]))
    b.set_state(s0)
    s = b.state()
    assert s.pos_ned_m == pytest.approx(s0.pos_ned_m)
    assert s.vel_ned_m_s == pytest.approx(s0.vel_ned_m_s)
    assert s.q_frd_to_ned == pytest.approx(q)
    assert s.rates_frd_rad_s == pytest.approx(s0.rates_frd_rad_s)
    assert s.arm_bend_rad == pytest.approx(s0.arm_bend_rad)
    assert b.data.qvel[0:3] == pytest.approx([-0.2, 0.3, -0.1])       # ENU
    assert b.data.qvel[3:6] == pytest.approx([0.1, -0.2, -0.3])       # FLU
    assert b.data.qpos[2] == pytest.approx(REST_Z_M + 1.5)              # up is -down


def test_the_body_hovers_at_the_hover_command_and_falls_without_it():
    b = MujocoQuad(M)
    b.set_state(_hover())
    s = _run(b, np.full(4, M.hover_u), 500)                 # 1 s
    assert s.pos_ned_m == pytest.approx([0.0, 0.0, -1.0], abs=1e-6)
    assert np.abs(s.rates_frd_rad_s).max() < 1e-6
    b.set_state(_hover())
    s = _run(b, np.zeros(4), 200)                           # 0.4 s with the motors off
    assert 0.3 < s.pos_ned_m[2] + 1.0 < 0.8                 # fell, g t^2 / 2 less the lag


def test_moments_follow_px4s_rotor_layout():
    """CA_ROTOR*: KM > 0 rotors (0, 1) turn the nose right (+z FRD); the front rotors
    (0, 2) pitch the nose up (+y FRD); the right rotors (0, 3) roll left (-x FRD)."""
    h = M.hover_u
    for u, axis, sign in (((h + .1, h + .1, h - .1, h - .1), 2, +1),
                          ((h + .1, h - .1, h + .1, h - .1), 1, +1),
                          ((h + .1, h - .1, h - .1, h + .1), 0, -1)):
        b = MujocoQuad(M)
        b.set_state(_hover(motor_u=np.array(u)))
        s = _run(b, u, 2)
        assert sign * s.rates_frd_rad_s[axis] > 0, (u, s.rates_frd_rad_s)
        others = [a for a in range(3) if a != axis]
        assert np.abs(s.rates_frd_rad_s[others]).max() < 1e-3 * abs(s.rates_frd_rad_s[axis])


def test_an_external_moment_rolls_the_whole_vehicles_inertia():
    """1.5 N m about FRD x, the tilt fault's knock: at first the roll rate is the moment's
    impulse over the whole vehicle's roll inertia (the arms' share included); later the
    rolling swings the arms on their hinges, so only the tilt is checked after 0.1 s."""
    b = MujocoQuad(M)
    b.set_state(_hover())
    knock = {"moment_frd_nm": np.array([1.5, 0.0, 0.0])}
    s = _run(b, np.full(4, M.hover_u), 10, **knock)                       # 20 ms
    assert s.rates_frd_rad_s[0] == pytest.approx(1.5 * 0.02 / M.inertia_kg_m2[0], rel=2e-3)
    s = _run(b, np.full(4, M.hover_u), 40, **knock)
    roll, pitch = roll_pitch_from_quat(tuple(s.q_frd_to_ned))
    assert abs(roll) > math.radians(25.0) and abs(pitch) < 1e-3


def _pressed_on_the_west_face() -> tuple[MujocoQuad, QuadState]:
    """Facing east, the front guards 1 mm into box's west face (x = 1.0 m; the guard rims
    reach 0.215 m ahead, the start is at x = 0)."""
    b = MujocoQuad(M, load_world("box"))
    h = math.radians(90.0) / 2
    s = QuadState(pos_ned_m=np.array([0.0, 0.786, -1.0]),
                  q_frd_to_ned=np.array([math.cos(h), 0.0, 0.0, math.sin(h)]),
                  motor_u=np.full(4, M.hover_u))
    b.set_state(s)
    return b, s


def _held_level(b: MujocoQuad, q_enu, n: int, push_ned) -> None:
    """Steps with the attitude held (what PX4 would do, absent here)."""
    for _ in range(n):
        b.step(np.full(4, M.hover_u), push_ned_n=np.asarray(push_ned, float))
        b.data.qpos[3:7] = q_enu
        b.data.qvel[3:6] = 0.0


def test_a_guard_pressed_on_a_wall_bends_its_arm_until_the_spring_holds_its_moment():
    """Pushed square onto box's west face with 1.25 N: the wall holds the push on the two
    front guards, each arm bent until k theta = (guard - hinge) x F; a wall ahead pushes
    the front guards back, so the front-left arm (45 deg) bends CCW, the front-right
    (315 deg) as much CW, the rear arms stay straight."""
    b, _ = _pressed_on_the_west_face()
    q_enu = b.data.qpos[3:7].copy()
    _held_level(b, q_enu, 3000, (0.0, 1.25, 0.0))           # 6 s, pushed east
    s = b.state()
    f = {c.arm_index: c.force_world_n for c in b.contacts}
    assert set(f) == {0, 3}
    assert sum(f.values()) == pytest.approx([-1.25, 0.0], abs=0.01)      # ENU: west
    k = M.vehicle.arm_stiffness_nm_rad
    for i in (0, 3):
        arm = b._arm_body[i]
        lever = b.data.xipos[arm, 0:2] - b.data.xpos[arm, 0:2]           # hinge -> guard
        moment = lever[0] * f[i][1] - lever[1] * f[i][0]
        assert k * s.arm_bend_rad[i] == pytest.approx(moment, abs=2e-3)
    assert s.arm_bend_rad[0] > math.radians(1.0)
    assert s.arm_bend_rad[3] == pytest.approx(-s.arm_bend_rad[0], abs=1e-3)
    assert s.arm_bend_rad[[1, 2]] == pytest.approx(0.0, abs=1e-4)


def test_friction_on_the_wall_opposes_sliding_along_it():
    """Pressed on the west face and pushed north along it: the wall's friction on the
    guards is mu times the normal force, southwards."""
    b, _ = _pressed_on_the_west_face()
    q_enu = b.data.qpos[3:7].copy()
    _held_level(b, q_enu, 500, (0.0, 1.25, 0.0))
    _held_level(b, q_enu, 500, (1.0, 1.25, 0.0))            # + 1 N north: it slides
    assert b.state().vel_ned_m_s[0] > 0.05
    fx = sum(c.force_world_n[0] for c in b.contacts)
    fy = sum(c.force_world_n[1] for c in b.contacts)
    assert fx == pytest.approx(-1.25, abs=0.05)
    assert fy == pytest.approx(-M.physics.wall_friction * abs(fx), rel=0.05)


def test_an_arm_stops_at_its_limit():
    b = MujocoQuad(M)
    b.set_state(_hover(arm_bend_rad=np.radians([40.0, 0, 0, 0])))
    s = _run(b, np.full(4, M.hover_u), 200)
    assert abs(s.arm_bend_rad[0]) < math.radians(M.vehicle.arm_range_deg)   # sprung back


def test_the_arms_lag_a_yaw_acceleration():
    """The arms' inertia rides on springs: yawing the body from rest bends them backwards
    (KM > 0 rotors 0 and 1 turn the nose right, clockwise seen from above: the arms bend
    CCW relative to the body), the same on all four."""
    h = M.hover_u
    u = np.array([h + .1, h + .1, h - .1, h - .1])
    b = MujocoQuad(M)
    b.set_state(_hover(motor_u=u))
    s = _run(b, u, 20)
    assert s.rates_frd_rad_s[2] > 0.0
    assert np.all(s.arm_bend_rad > 0.0)
    assert np.ptp(s.arm_bend_rad) < 1e-3 * abs(s.arm_bend_rad).max() + 1e-12


def test_rotors_sit_on_the_guards_and_px4_is_told_where():
    p = M.px4_params()
    xy = M.rotor_xy_frd_m()
    centres = M.geometry.guard_centres_body_m()
    for i, arm in enumerate(PX4_ROTOR_ARM):
        assert (p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"]) == pytest.approx(xy[i], abs=1e-4)
        assert xy[i] == pytest.approx([centres[arm, 0], -centres[arm, 1]])    # FLU -> FRD
    assert xy[0][0] > 0 and xy[0][1] > 0 and xy[1][0] < 0 and xy[1][1] < 0   # FR, RL
    assert p["CA_ROTOR0_KM"] > 0 and p["CA_ROTOR2_KM"] < 0
    bent = M.rotor_xy_frd_m(np.radians([10.0, 0, 0, 0]))                    # arm 0: FL
    moved = np.flatnonzero(np.hypot(*(bent - xy).T) > 1e-9)
    assert list(moved) == [PX4_ROTOR_ARM.index(0)]


@pytest.mark.parametrize("world", ["corners", "slot_guard"])
def test_the_obstacles_are_the_lock_step_models_standing_on_the_floor(world):
    w = load_world(world)
    xml, geoms = build_quad_xml(M, w)
    planar = build_model_xml(w, VehicleConfig(), PhysicsConfig())
    assert geoms == planar.obstacle_of_geom
    b = MujocoQuad(M, w)
    for name in geoms:
        g = b.model.geom(name).id
        centre_z, half_z = b.model.geom_aabb[g][2], b.model.geom_aabb[g][5]
        bottom = b.data.geom_xpos[g][2] + centre_z - half_z
        assert bottom == pytest.approx(0.0, abs=1e-9), name


def test_a_vehicle_lighter_than_its_arms_is_refused_by_name():
    with pytest.raises(ValueError, match="roll_pitch_inertia_kg_m2"):
        build_quad_xml(QuadModel(roll_pitch_inertia_kg_m2=0.001), None)
    with pytest.raises(ValueError, match="arm_mass_kg"):
        build_quad_xml(QuadModel(physics=PhysicsConfig(arm_mass_kg=0.3)), None)

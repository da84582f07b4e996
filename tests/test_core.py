"""Core.step on scripted flights whose physics is known.

The script is a point mass (1.2 kg) in the body frame of a constant heading: free flight
forward, then a wall in front that stops it through the guards' springs, the rotors then
pushing into the wall with ``f_push`` while sliding along it. The geometry is consistent
(the bent rims lie on the wall), the guard forces are the springs' equilibrium for those
bends, and the odometry follows Newton exactly (the thrust tilt is what the autopilot
would fly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from snamd.config import SnamConfig, config_from_dict
from snamd.core import Core, is_finite_setpoint
from snamd.frames import angle_diff, quat_from_thrust_axis_and_yaw, rot_body_to_world
from snamd.mapping import ContactMapper
from snamd.types import (
    ArmAngles,
    EndReason,
    EventKind,
    MissionEvent,
    Odometry,
    State,
    StepOutput,
    recovery_count,
)
from snamd.vehicle import VehicleGeometry, unit

DT = 0.02
M = 1.2


def equilibrium_bend(geom: VehicleGeometry, i: int, f_body: np.ndarray,
                     normal: np.ndarray | None = None) -> float:
    """k theta = (p(theta) - h) x F with p the rim point c(theta) - r d where the force
    acts (d: the contact normal, the direction of F when frictionless, in which case this is
    k theta = L t(theta) . F), solved by fixed-point iteration."""
    f_body = np.asarray(f_body, float)
    if not np.any(f_body):
        return 0.0
    d = f_body / np.linalg.norm(f_body) if normal is None else normal
    th = 0.0
    for _ in range(100):
        b = np.zeros(geom.n_arms)
        b[i] = th
        r = geom.guard_centres_body_m(b)[i] - geom.guard_radius_m * d - geom.hinge_body_m[i]
        new = float(r[0] * f_body[1] - r[1] * f_body[0]) / geom.stiffness_nm_rad
        if abs(new - th) < 1e-15:
            break
        th = new
    return th


def front_normals(geom: VehicleGeometry, th: float, mu: float) -> tuple[float, float,
                                                                      np.ndarray]:
    """Both front guards on a wall ahead, bent by +th (front left) and -th (front right) so
    their rims lie on one line. Each guard's force is N_i (d - mu s) (d = -x, sliding along
    +y: s = +y when mu > 0), applied at its rim point p_i = c_i - r d, balanced by its
    spring: k theta_i = (p_i - h_i) x (d - mu s) N_i. Returns (N_fl, N_fr, d - mu s)."""
    direction = np.array([-1.0, -mu])
    big_l, rg, k = geom.lever_m, geom.guard_radius_m, geom.stiffness_nm_rad
    out = []
    for i, b in ((0, th), (3, -th)):
        a = float(geom.az_rad[i]) + b
        rx, ry = big_l * math.cos(a) + rg, big_l * math.sin(a)       # p - h
        out.append(k * b / (rx * direction[1] - ry * direction[0]) if b else 0.0)
    return out[0], out[1], direction


def bend_for_wall_distance(geom: VehicleGeometry, dist_m: float) -> float:
    """Front-left bend that puts its rim on a wall ``dist_m`` ahead of the CG."""
    c = (dist_m - geom.guard_radius_m - geom.hinge_body_m[0, 0]) / geom.lever_m
    return max(math.acos(min(c, 1.0)) - float(geom.az_rad[0]), 0.0)


def bend_for_total_normal(geom: VehicleGeometry, normal_n: float, mu: float) -> float:
    lo, hi = 0.0, geom.range_rad
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        n_fl, n_fr, _ = front_normals(geom, mid, mu)
        lo, hi = (mid, hi) if n_fl + n_fr < normal_n else (lo, mid)
    return 0.5 * (lo + hi)


@dataclass
class Script:
    """Point mass at a constant heading. Free flight forward at ``v0``; at ``t_contact``
    the front guards' rims (at rest 0.215 m ahead) meet a wall; the vehicle decelerates
    exponentially while the guards bend back until the wall's normal force equals
    ``f_push`` (the geometry fixes the bends, the springs the forces, Newton the thrust),
    then optionally slides along +y at ``slide`` (Coulomb ``mu``). With v0 = 0 the vehicle
    hovers touching the wall and the push simply starts at ``t_contact``. The heading is
    the script's, whatever yaw the core asks for."""

    yaw: float = 0.3
    pos0: tuple[float, float, float] = (1.0, 2.0, 0.7)
    v0: float = 0.15                 # approach speed (body x)
    t_contact: float = 2.0
    f_push: float = 2.0              # rotors pushing into the wall at rest (N)
    slide: float = 0.0               # speed along +y body once in contact
    slide_tau: float = 0.2
    mu: float = 0.0                  # Coulomb friction of the wall while sliding
    t_left_wall: float | None = None  # a second wall on the left (concave corner)
    f_left: float = 2.0
    t_front_off: float | None = None  # the vehicle has left the front wall
    noise_seed: int | None = None
    arms: bool = True
    g: float = 9.80665

    def __post_init__(self):
        self.geom = VehicleGeometry(SnamConfig().vehicle)
        self.rng = None if self.noise_seed is None else np.random.default_rng(self.noise_seed)
        self.d_rest = self.geom.half_extent_m()
        mu_f = self.mu if self.slide > 0 else 0.0
        self.th_final = bend_for_total_normal(self.geom, self.f_push, mu_f)
        c = self.geom.guard_centres_body_m(np.array([self.th_final, 0, 0, -self.th_final]))
        self.d_final = float(c[0, 0] + self.geom.guard_radius_m)
        self.delta = self.d_rest - self.d_final          # how far the guards give
        self.tau = self.delta / self.v0 if self.v0 > 0 else 0.0

    def wall_x_body(self) -> float:
        """The wall, along body x from pos0 (the bent rims lie on it)."""
        x_c = self.v0 * self.t_contact
        return x_c + (self.d_rest if self.v0 > 0 else self.d_final)

    def kinematics(self, t: float):
        """(pos_b, vel_b, acc_b, wall force per guard {i: f_body}, bends (4,)) at t."""
        tc = self.t_contact
        bends = np.zeros(4)
        if t < tc - 1e-12:
            return (np.array([self.v0 * t, 0.0]), np.array([self.v0, 0.0]), np.zeros(2), {},
                    bends)
        s = t - tc
        if self.v0 > 0:
            e = math.exp(-s / self.tau)
            x = self.v0 * tc + self.delta * (1 - e)
            vx, ax = self.v0 * e, -self.v0 / self.tau * e
            th = bend_for_wall_distance(self.geom, self.d_rest - self.delta * (1 - e))
        else:
            x, vx, ax = 0.0, 0.0, 0.0
            th = self.th_final
        es = math.exp(-s / self.slide_tau)
        y = self.slide * (s - self.slide_tau * (1 - es))
        vy, ay = self.slide * (1 - es), self.slide / self.slide_tau * es
        guards: dict[int, np.ndarray] = {}
        front = self.t_front_off is None or t < self.t_front_off - 1e-12
        if front:
            n_fl, n_fr, direction = front_normals(self.geom, th, self.mu if vy > 0 else 0.0)
            guards = {0: n_fl * direction, 3: n_fr * direction}
            bends[0], bends[3] = th, -th
        if self.t_left_wall is not None and t >= self.t_left_wall - 1e-12:
            left = np.array([0.0, -self.f_left / 2])    # through the guards' centres
            guards[0] = guards.get(0, np.zeros(2)) + left
            guards[1] = left
            bends[0] = equilibrium_bend(self.geom, 0, guards[0])
            bends[1] = equilibrium_bend(self.geom, 1, left)
        return np.array([x, y]), np.array([vx, vy]), np.array([ax, ay]), guards, bends

    def true_force_body(self, t: float) -> np.ndarray:
        return sum(self.kinematics(t)[3].values(), np.zeros(2))

    def sample(self, t: float) -> tuple[Odometry, ArmAngles | None]:
        p_b, v_b, a_b, guards, bends = self.kinematics(t)
        f_b = sum(guards.values(), np.zeros(2))
        thrust_b = M * a_b - f_b                             # Newton
        rot = rot_body_to_world(self.yaw)
        p_w = np.asarray(self.pos0[:2]) + rot @ p_b
        v_w = rot @ v_b
        if self.rng is not None:
            v_w = v_w + self.rng.normal(0.0, 0.005, 2)
        t_w = rot @ thrust_b
        q = quat_from_thrust_axis_and_yaw((t_w[0], t_w[1], M * self.g), self.yaw)
        od = Odometry(t, (float(p_w[0]), float(p_w[1]), self.pos0[2]),
                      (float(v_w[0]), float(v_w[1]), 0.0), tuple(float(c) for c in q), 0.0)
        if not self.arms:
            return od, None
        if self.rng is not None:
            bends = bends + self.rng.normal(0.0, math.radians(0.3), 4)
        return od, ArmAngles(t, tuple(float(b) for b in bends))


def run(cfg: SnamConfig, script: Script, t_end: float, armed: bool = True,
        nan_window: tuple[float, float] | None = None, stop_at: float | None = None):
    core = Core(cfg)
    rows: list[tuple[float, Odometry, StepOutput]] = []
    for k in range(int(round(t_end / DT))):
        t = k * DT
        od, arms = script.sample(t)
        if nan_window and nan_window[0] - 1e-9 <= t < nan_window[1] - 1e-9:
            od = Odometry(t, (math.nan, od.pos_enu_m[1], od.pos_enu_m[2]), od.vel_enu_m_s,
                          od.q_wb, od.yaw_rate_rad_s)
        if stop_at is not None and abs(t - stop_at) < 1e-9:
            core.stop(t)
        rows.append((t, od, core.step(t, od, arms, armed=armed)))
    return core, rows


def first_time(rows, pred) -> float | None:
    for t, _, o in rows:
        if pred(o):
            return t
    return None


def first_bent_sample(script: Script, cfg: SnamConfig) -> float:
    """The first tick whose arm bend exceeds the deadband."""
    k = 0
    while max(abs(b) for b in script.sample(k * DT)[1].angle_rad) \
            < math.radians(cfg.wrench.arm_deadband_deg):
        k += 1
    return k * DT


def first_true_force_above(script: Script, f_n: float) -> float:
    k = 0
    while np.max(np.abs(script.true_force_body(k * DT))) <= f_n:
        k += 1
    return k * DT


def snamd_cfg(**sections) -> SnamConfig:
    return config_from_dict(sections, "snamd")


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("profile", ["snamd", "thesis"])
def test_two_cores_fed_the_same_inputs_agree_bit_for_bit(profile):
    cfg = config_from_dict({}, profile)
    script = Script(noise_seed=11, slide=0.1, t_left_wall=4.5)
    inputs = [script.sample(k * DT) for k in range(300)]
    a, b = Core(cfg), Core(cfg)
    n_points = 0
    states = set()
    for k, (od, arms) in enumerate(inputs):
        oa, ob = a.step(k * DT, od, arms), b.step(k * DT, od, arms)
        states.add(oa.state)
        assert oa.setpoint == ob.setpoint and oa.state == ob.state
        assert oa.wrench == ob.wrench
        assert oa.events == ob.events and oa.end_reason == ob.end_reason
        assert oa.contact_normal_body == ob.contact_normal_body
        assert oa.move_dir_body == ob.move_dir_body
        assert oa.yaw_rate_filtered_rad_s == ob.yaw_rate_filtered_rad_s
        assert oa.new_map_points.shape == ob.new_map_points.shape
        assert oa.new_map_points.tobytes() == ob.new_map_points.tobytes()
        n_points += len(oa.new_map_points)
    assert n_points > 0                       # the comparison covered mapping
    assert State.TACTILE_TRAVERSAL in states  # ... and the state machine in contact


# --------------------------------------------------------------------------- scripted flight


@pytest.mark.parametrize("mu", [0.0, 0.2])
def test_scripted_flight_explore_contact_traverse_and_map(mu):
    script = Script(slide=0.1, mu=mu)
    # the script's heading is fixed: a held yaw turned to follow a curve (which the
    # friction's unequal guard loads would start) is not flown, and its twist would read
    # as the face's end
    cfg = snamd_cfg(control={"follow_curves": False})
    core, rows = run(cfg, script, 5.0)
    rot = rot_body_to_world(script.yaw)
    # free flight: Exploration, setpoint ahead along +x body, heading held
    free = [(t, od, o) for t, od, o in rows if t < script.t_contact - 1e-9]
    assert rows[0][2].events[0].startswith("state IDLE -> EXPLORATION")
    prev_ahead = 0.0
    for _t, od, o in free:
        assert o.state == State.EXPLORATION
        off = rot.T @ (np.asarray(o.setpoint.pos_enu_m[:2]) - od.pos_enu_m[:2])
        assert 0.0 < off[0] <= cfg.thresholds.d_step_m + 1e-9
        assert off[0] >= prev_ahead - 1e-12          # the carrot pulls ahead of a slow vehicle
        prev_ahead = off[0]
        assert abs(off[1]) < 1e-9
        assert abs(angle_diff(o.setpoint.yaw_rad, script.yaw)) < 1e-9
        assert o.setpoint.pos_enu_m[2] == script.pos0[2]
        assert len(o.new_map_points) == 0 and o.contact_normal_body is None
        # the carrot's speed as PX4's velocity feed-forward; no force, no yaw rate
        np.testing.assert_allclose(o.setpoint.vel_ff_enu_m_s,
                                   [*(cfg.control.explore_speed_m_s * (rot @ [1.0, 0.0])), 0.0],
                                   atol=1e-12)
        assert o.setpoint.acc_ff_enu_m_s2 == (0.0, 0.0, 0.0)
        assert o.setpoint.yaw_rate_ff_rad_s == 0.0
    # contact: first bent sample at t_contact, Tactile Traversal within 0.1 s
    t_bent = first_bent_sample(script, cfg)
    t_f0 = first_true_force_above(script, cfg.thresholds.f_contact_n)
    t_trav = first_time(rows, lambda o: o.state == State.TACTILE_TRAVERSAL)
    assert t_trav is not None and t_trav - t_bent < 0.1 - 1e-9, (t_bent, t_trav)
    assert t_trav - t_f0 <= DT + 1e-9, (t_f0, t_trav)   # within a tick of the true force
    trav = [(t, od, o) for t, od, o in rows if t >= t_trav]
    for _, _, o in trav:
        assert o.state == State.TACTILE_TRAVERSAL
        assert o.contact_normal_body == (1.0, 0.0)     # C_n = +X: the wall is in front
        assert o.move_dir_body == (0.0, 1.0)           # lambda = +Y: wall on the right
        assert o.wrench.f_filtered_body_n[0] < -cfg.thresholds.f_des_n
    events = [e for _, _, o in rows for e in o.events]
    assert "contact normal +X, move direction +Y" in events
    assert "mapping on" in events and "mapping off" not in events
    # force feed-forward once pressing (the 2 N push is far above f_release, so at full
    # share): f_des / m into the wall, and the expected sliding friction mu_cfg f_n / m
    # cancelled along lambda; the carrot's speed along lambda as velocity feed-forward
    n_w3, t_w3 = [*(rot @ [1.0, 0.0]), 0.0], [*(rot @ [0.0, 1.0]), 0.0]
    m = cfg.vehicle.mass_kg
    for _, _, o in trav[5:]:
        f_n = -o.wrench.f_filtered_body_n[0]
        acc = np.asarray(o.setpoint.acc_ff_enu_m_s2)
        assert acc @ n_w3 == pytest.approx(cfg.thresholds.f_des_n / m, abs=1e-9)
        assert acc @ t_w3 == pytest.approx(cfg.wrench.contact_friction * f_n / m, abs=1e-9)
        assert acc[2] == 0.0
        np.testing.assert_allclose(o.setpoint.vel_ff_enu_m_s,
                                   np.multiply(cfg.control.traverse_speed_m_s, t_w3),
                                   atol=1e-12)
        assert o.setpoint.yaw_rate_ff_rad_s == 0.0
    pts = np.vstack([o.new_map_points for _, _, o in trav])
    assert len(pts) > 10
    assert core.points_total == len(pts)
    # the ContactMapper holds the last TAIL_M of the face (and points not yet confirmed)
    # back until the next face cuts the corner; the end of the mission releases them
    held = core.flush_map()
    assert len(held) > 0 and len(core.flush_map()) == 0          # once
    assert core.points_total == len(pts) + len(held)
    t_w = rot @ [0.0, 1.0]
    along_released = (pts[:, :2] - np.asarray(script.pos0[:2])) @ t_w
    along_held = (held[:, :2] - np.asarray(script.pos0[:2])) @ t_w
    # the held points are the face's leading end: the front-left guard's last TAIL_M +
    # CONFIRM_M, and the front-right guard's last, unconfirmed, CONFIRM_M
    y_end = script.kinematics(rows[-1][0])[0][1]
    c_y = script.geom.guard_centres_body_m()[0, 1]
    tail, confirm = ContactMapper.TAIL_M, ContactMapper.CONFIRM_M
    assert along_held.max() > along_released.max()
    left = along_held > y_end - c_y + 0.02             # the front-left guard's track
    assert y_end + c_y - tail - confirm - 0.02 < along_held[left].min()
    assert along_held[left].max() < y_end + c_y + 0.02
    assert y_end - c_y - confirm - 0.02 < along_held[~left].min()
    assert along_held[left].min() - along_held[~left].max() > 0.05   # nothing in between
    pts = np.vstack([pts, held])
    # z is the vehicle's (a per-cell mean of equal heights: equal to rounding)
    np.testing.assert_allclose(pts[:, 2], script.pos0[2], rtol=0.0, atol=1e-12)
    # every point lies on the wall line (the bent rims touch it), within 2 mm
    n_w = rot @ [1.0, 0.0]
    dist = (pts[:, :2] - np.asarray(script.pos0[:2])) @ n_w
    np.testing.assert_allclose(dist, script.wall_x_body(), atol=0.002)
    # and along it, within the span the two touching rims swept
    along = (pts[:, :2] - np.asarray(script.pos0[:2])) @ t_w
    assert along.min() > -c_y - 0.02 and along.max() < y_end + c_y + 0.02
    # the setpoint moves along lambda and backs off the too-hard push (2 N > f_des)
    t_end, od_end, o_end = rows[-1]
    off = rot.T @ (np.asarray(o_end.setpoint.pos_enu_m[:2]) - od_end.pos_enu_m[:2])
    assert off[1] > 0.0 and off[0] < 0.0


def test_contact_latency_thesis_moving_average_is_slower():
    """Same scripted contact: snamd reacts within a tick of the true force crossing f_0,
    the thesis' odometry + 50-sample moving average over half a second later. Latency is
    measured from the first tick at which the true force exceeds f_0."""
    lat = {}
    for profile in ("snamd", "thesis"):
        for impact in (True, False):
            script = Script(v0=0.15 if impact else 0.0)
            cfg = config_from_dict({}, profile)
            _, rows = run(cfg, script, 4.0)
            t = first_time(rows, lambda o: o.state == State.TACTILE_TRAVERSAL)
            assert t is not None, (profile, impact)
            lat[profile, impact] = t - first_true_force_above(script,
                                                              cfg.thresholds.f_contact_n)
    for impact in (True, False):
        assert lat["snamd", impact] <= DT + 1e-9, lat
        assert lat["thesis", impact] > lat["snamd", impact] + 0.3, lat
    # a 2 N push through a 50-sample average crosses 1.5 N on about the 38th sample
    assert 0.6 <= lat["thesis", False] <= 0.9, lat


def test_rigid_drone_detects_the_contact_from_odometry():
    cfg = snamd_cfg(vehicle={"has_arm_sensors": False})
    script = Script(v0=0.0)
    _, rows = run(cfg, script, 3.5)
    t = first_time(rows, lambda o: o.state == State.TACTILE_TRAVERSAL)
    assert t is not None and t - script.t_contact < 0.5
    o = rows[-1][2]
    assert o.contact_normal_body == (1.0, 0.0) and o.wrench.source == "odometry"
    assert o.wrench.arms_ok == 0


def _oblique_wall_run(cfg: SnamConfig, angle_deg: float, f_n: float = 3.0, yaw: float = 0.3):
    """Hovering, a wall whose obstacle side is ``angle_deg`` left of the nose presses the
    one guard it touches (front-left for 0 < angle < 90) with ``f_n`` from t = 1 s."""
    geom = VehicleGeometry(cfg.vehicle)
    core = Core(cfg)
    rot = rot_body_to_world(yaw)
    u = unit(math.radians(angle_deg))
    f_b = -f_n * u
    touched = int(np.argmax(geom.guard_centres_body_m() @ u))
    rows = []
    for k in range(150):
        t = k * DT
        on = t >= 1.0 - 1e-9
        f = f_b if on else np.zeros(2)
        th = [0.0] * 4
        th[touched] = equilibrium_bend(geom, touched, f) if on else 0.0
        t_w = rot @ (-f)                                  # the rotors balance the wall
        q = quat_from_thrust_axis_and_yaw((t_w[0], t_w[1], M * 9.80665), yaw)
        od = Odometry(t, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), tuple(float(c) for c in q), 0.0)
        rows.append((t, od, core.step(t, od, ArmAngles(t, tuple(th)))))
    return rows


@pytest.mark.parametrize("angle_deg", [40.0, 45.0])
def test_oblique_wall_hit_with_the_odometry_wrench(angle_deg):
    """The true force (3 N, |f_x| = 2.1-2.3 N) is a contact on +X."""
    rows = _oblique_wall_run(snamd_cfg(wrench={"source": "odometry"}), angle_deg)
    first = next((o for _, _, o in rows if o.state == State.TACTILE_TRAVERSAL), None)
    t = first_time(rows, lambda o: o.state == State.TACTILE_TRAVERSAL)
    assert t is not None and t - 1.0 < 0.1
    assert first.contact_normal_body == (1.0, 0.0)   # the dominant side at the contact


@pytest.mark.parametrize("angle_deg", [40.0, 45.0])
def test_oblique_wall_hit_is_detected(angle_deg):
    rows = _oblique_wall_run(snamd_cfg(), angle_deg)
    first = next((o for _, _, o in rows if o.state == State.TACTILE_TRAVERSAL), None)
    t = first_time(rows, lambda o: o.state == State.TACTILE_TRAVERSAL)
    assert t is not None and t - 1.0 < 0.1, rows[-1][2].wrench.f_filtered_body_n
    assert first.contact_normal_body == (1.0, 0.0)


# --------------------------------------------------------------------------- faults


def test_nan_odometry_holds_the_setpoint_maps_nothing_and_resumes():
    script = Script(slide=0.1)
    window = (3.5, 3.8)
    _, ref = run(snamd_cfg(), script, 5.0)
    _, rows = run(snamd_cfg(), script, 5.0, nan_window=window)
    in_window = [r for r in rows if window[0] - 1e-9 <= r[0] < window[1] - 1e-9]
    ref_window = [r for r in ref if window[0] - 1e-9 <= r[0] < window[1] - 1e-9]
    assert sum(len(o.new_map_points) for _, _, o in ref_window) > 0   # would have mapped
    held = [o for t, _, o in rows if t < window[0] - 1e-9][-1].setpoint
    for _, _, o in in_window:
        assert o.setpoint == held
        assert len(o.new_map_points) == 0
        assert o.state == State.TACTILE_TRAVERSAL
    faults = [e for _, _, o in rows for e in o.events if "fault" in e]
    assert len(faults) == 1 and in_window[0][2].events == faults
    after = [r for r in rows if r[0] >= window[1] - 1e-9]
    assert any("resuming" in e for e in after[0][2].events)
    assert all(is_finite_setpoint(o.setpoint) for _, _, o in after)
    assert after[-1][2].setpoint != held
    assert sum(len(o.new_map_points) for _, _, o in after) > 0
    assert after[-1][2].state == State.TACTILE_TRAVERSAL


def test_nan_odometry_before_the_first_step_gives_no_setpoint():
    core = Core(snamd_cfg())
    od, arms = Script().sample(0.0)
    bad = Odometry(0.0, od.pos_enu_m, (math.nan, 0.0, 0.0), od.q_wb, 0.0)
    o = core.step(0.0, bad, arms)
    assert o.setpoint is None and len(o.new_map_points) == 0
    assert o.events and "fault" in o.events[0]


def test_disarmed_never_maps():
    _, rows = run(snamd_cfg(), Script(slide=0.1), 5.0, armed=False)
    assert rows[-1][2].state == State.TACTILE_TRAVERSAL
    assert all(len(o.new_map_points) == 0 for _, _, o in rows)
    assert not any("mapping on" in e for _, _, o in rows for e in o.events)


# --------------------------------------------------------------------------- endings


def test_max_time_ends_the_mission():
    cfg = snamd_cfg(mission={"max_time_s": 1.0})
    _, rows = run(cfg, Script(slide=0.1), 3.5)
    t_done = first_time(rows, lambda o: o.state == State.DONE)
    assert t_done == pytest.approx(1.0, abs=DT + 1e-9)
    done = [o for t, _, o in rows if t >= t_done]
    assert all(o.state == State.DONE and o.end_reason == EndReason.MAX_TIME for o in done)
    assert any("max_time" in e for e in done[0].events)
    assert len({o.setpoint for o in done}) == 1             # holding
    assert all(len(o.new_map_points) == 0 for o in done)     # the wall at 2 s is not mapped


def test_stop_ends_the_mission_and_holds_where_the_vehicle_was():
    script = Script(slide=0.1)
    _, rows = run(snamd_cfg(), script, 4.0, stop_at=3.0)
    before = [r for r in rows if r[0] < 3.0 - 1e-9][-1]
    done = [o for t, _, o in rows if t >= 3.0 - 1e-9]
    assert all(o.state == State.DONE and o.end_reason == EndReason.STOPPED for o in done)
    # reaching DONE releases, once, the points the ContactMapper still held: the face's
    # tail, on the wall line like the rest
    assert len(done[0].new_map_points) > 0
    assert all(len(o.new_map_points) == 0 for o in done[1:])
    rot = rot_body_to_world(script.yaw)
    dist = (done[0].new_map_points[:, :2] - np.asarray(script.pos0[:2])) @ (rot @ [1.0, 0.0])
    np.testing.assert_allclose(dist, script.wall_x_body(), atol=0.002)
    sp = done[0].setpoint.pos_enu_m
    np.testing.assert_allclose(sp[:2], before[1].pos_enu_m[:2], atol=1e-12)
    assert len({o.setpoint for o in done}) == 1
    # a second stop changes nothing
    core = Core(snamd_cfg())
    od, arms = script.sample(0.0)
    core.step(0.0, od, arms)
    assert core.stop(0.02) and core.state == State.DONE
    assert core.stop(0.04) == []


# --------------------------------------------------------------------------- corners
#
# A concave corner: sliding along the front wall, the left wall arrives. The front-left
# guard then touches both walls; its two contact forces, (-1, 0) and (0, -1) N, sum to a
# force along its own arm (radial), so that arm does not bend; the front-right and
# rear-left arms bend for their single walls. The true total is (-2, -2) N.


def test_concave_corner_with_the_odometry_wrench_switches_at_once():
    """The state machine's part is right: with the (exact) odometry residual as the
    wrench source, C_n goes +X -> +Y and lambda +Y -> -X within 0.1 s."""
    script = Script(t_left_wall=4.0)
    _, rows = run(snamd_cfg(wrench={"source": "odometry"}), script, 6.0)
    o = rows[-1][2]
    assert o.state == State.TACTILE_TRAVERSAL
    assert o.contact_normal_body == (0.0, 1.0) and o.move_dir_body == (-1.0, 0.0)
    t_switch = first_time(rows, lambda o: o.contact_normal_body == (0.0, 1.0))
    assert script.t_left_wall - 1e-9 <= t_switch < script.t_left_wall + 0.1
    switches = [e for _, _, o in rows for e in o.events if "concave corner" in e]
    assert switches == ["contact normal +X -> +Y (concave corner)"]


def test_concave_corner_switches_the_contact_normal_snamd():
    script = Script(t_left_wall=4.0)
    _, rows = run(snamd_cfg(), script, 6.0)
    o = rows[-1][2]
    assert o.contact_normal_body == (0.0, 1.0) and o.move_dir_body == (-1.0, 0.0)
    t_switch = first_time(rows, lambda o: o.contact_normal_body == (0.0, 1.0))
    assert t_switch - script.t_left_wall < 0.1


def _thesis_corner(leave_front: bool):
    """Thesis profile at the corner; with ``leave_front`` the vehicle leaves the front wall
    as soon as C_n has switched (it now moves along -X, away from it)."""
    script = Script(t_left_wall=4.0)
    core = Core(config_from_dict({}, "thesis"))
    rows = []
    for k in range(int(round(6.0 / DT))):
        t = k * DT
        od, arms = script.sample(t)
        o = core.step(t, od, arms)
        rows.append((t, od, o))
        if leave_front and script.t_front_off is None and o.contact_normal_body == (0.0, 1.0):
            script.t_front_off = t + DT
    return script, rows


def test_thesis_concave_corner_first_switch_and_corner_block():
    script, rows = _thesis_corner(leave_front=True)
    t_switch = first_time(rows, lambda o: o.contact_normal_body == (0.0, 1.0))
    # the 50-sample moving average delays the switch: -2 N along y crosses 1.5 N late
    assert 0.5 < t_switch - script.t_left_wall < 0.9
    _, od, o = next(r for r in rows if r[0] == t_switch)
    assert o.move_dir_body == (-1.0, 0.0)
    # Algorithm 4: the corner block (30,000 points) once the new heading on the wall is
    # steady, its vertex on the corner of the two walls and its bars behind them
    corner = [(t, o) for t, _, o in rows if len(o.new_map_points) >= 30000]
    assert len(corner) == 1
    t_c, oc = corner[0]
    assert t_switch < t_c < t_switch + 1.0
    rot = rot_body_to_world(script.yaw)
    rel = (oc.new_map_points[:, :2] - np.asarray(od.pos_enu_m[:2])) @ rot   # body frame
    # the walls: the front one 0.21 m ahead (its block line), the left one 0.21 m left
    # (C_n +Y, the bounding-box edge): every point behind one of them, none in the room
    assert np.all((rel[:, 0] >= 0.21 - 0.01) | (rel[:, 1] >= 0.21 - 0.01))
    # the vertex on the corner (0.21, 0.21): nothing further than a block's thickness
    # behind it; the left wall's bar runs 1.5 block lengths along it, ahead (-X)
    assert rel[:, 0].max() <= 0.29 + 0.01 and rel[:, 1].max() <= 0.29 + 0.01
    left_bar = rel[rel[:, 1] >= 0.21 - 0.01]
    assert left_bar[:, 0].min() == pytest.approx(0.21 - 0.375, abs=0.015)
    # before the corner: 10,000-point obstacle blocks on the front wall
    before = [o for t, _, o in rows if t < t_switch and len(o.new_map_points)]
    assert all(len(o.new_map_points) == 10000 for o in before)


def test_thesis_concave_corner_switches_once():
    """After +X -> +Y (lambda -X) the front wall, now behind, stays in the 50-sample moving
    average for ~0.25 s. Algorithm 3's CollisionNormal would read it as a new C_n and flip
    back and forth every tick (15 flips and 450,000 corner-block points in 0.28 s); the
    force from behind is ignored, so the corner is one switch and one corner block (the
    BlockMapper also waits for the world C_n to be steady before it lays one)."""
    script, rows = _thesis_corner(leave_front=True)
    switches = [e for _, _, o in rows for e in o.events if "concave corner" in e]
    corner_blocks = [o for _, _, o in rows if len(o.new_map_points) >= 30000]
    assert switches == ["contact normal +X -> +Y (concave corner)"], switches
    assert len(corner_blocks) == 1, len(corner_blocks)
    t_switch = first_time(rows, lambda o: o.contact_normal_body == (0.0, 1.0))
    after = [o for t, _, o in rows if t >= t_switch]
    assert all(o.contact_normal_body == (0.0, 1.0) and o.move_dir_body == (-1.0, 0.0)
               for o in after)
    # the old wall's force really was still in the filter after the switch: the test
    # exercises the case
    f0 = config_from_dict({}, "thesis").thresholds.f_contact_n
    assert any(o.wrench.f_filtered_body_n[0] < -f0 for o in after[1:10])


def test_thesis_profile_maps_with_blocks():
    _, rows = run(config_from_dict({}, "thesis"), Script(slide=0.1), 6.0)
    sizes = [len(o.new_map_points) for _, _, o in rows if len(o.new_map_points)]
    assert sizes and set(sizes) == {10000}
    assert rows[-1][2].wrench.source == "odometry"


# --------------------------------------------------------------------------- typed events
def test_every_state_machine_event_has_a_kind_and_only_the_kinds_say_what_it_is():
    """fsm.py builds each event line with its kind (no text is matched to find it): a
    scripted flight's events are all typed, none a NOTE."""
    core, rows = run(snamd_cfg(), Script(slide=0.1), 5.0)
    events = [e for _, _, o in rows for e in o.events]
    assert events and all(isinstance(e, MissionEvent) for e in events)
    assert EventKind.NOTE not in {e.kind for e in events}


def test_recoveries_are_counted_from_the_kind_not_the_text():
    events = [(1.0, MissionEvent(EventKind.RECOVER_ATTEMPT, "recover attempt 1: contact lost")),
              (2.0, MissionEvent(EventKind.NOTE, "recover attempt 1: quoted, not one")),
              (3.0, MissionEvent(EventKind.RECOVER_ATTEMPT, "recover attempt 2: yaw blocked")),
              (4.0, MissionEvent(EventKind.STATE_CHANGE, "state RECOVER -> EXPLORATION"))]
    assert recovery_count(events) == 2


def test_the_scripted_flights_events_are_typed_and_a_ridden_out_fault_stays_an_info_line():
    core, rows = run(snamd_cfg(), Script(slide=0.1), 5.0)
    kinds = {e.kind for _, _, o in rows for e in o.events}
    assert {EventKind.STATE_CHANGE, EventKind.CONTACT, EventKind.MAPPING} <= kinds
    assert EventKind.NOTE not in kinds
    assert all(e.kind is EventKind.STATE_CHANGE for e in core.stop(5.0))
    bad = Odometry(5.02, (math.nan, 0.0, 0.7), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0)
    (fault,) = core.step(5.02, bad).events
    assert fault.kind is EventKind.ODOMETRY_FAULT and fault.severity.name == "INFO"


def test_nothing_is_mapped_while_the_arms_ring_after_a_yaw_snap():
    """A yaw snap (wrench.ArmRinging: PX4 over HIL, a guard slipping off an edge) sets the
    arms swinging; for their ring time the core feeds the mapper nothing (their bends are
    the swing: PX4 over HIL put 12 points 0.2-0.5 m off the blocks) and the state machine
    is told (FsmInput.arms_ringing); then mapping goes on."""
    import dataclasses

    from snamd.wrench import ArmRinging

    script = Script(slide=0.1)
    cfg = snamd_cfg()
    core = Core(cfg)
    ring_s = ArmRinging(core.geom).ring_s
    t_snap = 4.0
    emitted: list[tuple[float, int]] = []
    for k in range(int(round(6.0 / DT))):
        t = k * DT
        od, arms = script.sample(t)
        if abs(t - t_snap) < 1e-9:
            od = dataclasses.replace(od, yaw_rate_rad_s=3.0)
        out = core.step(t, od, arms)
        emitted.append((t, len(out.new_map_points)))
        if t_snap - 1e-9 <= t < t_snap + ring_s - DT:
            assert core.estimator.last_arms.ringing
    before = sum(n for t, n in emitted if t < t_snap - 1e-9)
    during = sum(n for t, n in emitted if t_snap - 1e-9 <= t < t_snap + ring_s - DT)
    after = sum(n for t, n in emitted if t >= t_snap + ring_s + DT)
    assert before > 0 and after > 0
    assert during == 0


def test_mapping_is_on_only_in_contact_states():
    """The mapping hysteresis is held only while the state machine is in contact: in
    Exploration the force estimate's noise and the push of accelerating alone cross a low
    f_map, and "mapping on" / "off" flickered in the log with nothing to map. Here f_map
    is set under the estimate's noise: nothing before the first contact, mapping on (and
    points) after it."""
    cfg = snamd_cfg(thresholds={"f_map_n": 0.01, "f_map_stop_n": 0.005})
    _, rows = run(cfg, Script(noise_seed=3, slide=0.1), 4.0)
    t_trav = first_time(rows, lambda o: o.state == State.TACTILE_TRAVERSAL)
    assert t_trav is not None
    before = [o for t, _, o in rows if t < t_trav]
    assert any(np.linalg.norm(o.wrench.f_filtered_body_n) > 0.01 for o in before)
    assert not any(e.startswith("mapping") for o in before for e in o.events)
    after = [e for t, _, o in rows if t >= t_trav for e in o.events]
    assert "mapping on" in after
    assert sum(len(o.new_map_points) for t, _, o in rows if t >= t_trav) > 0

"""Our physics as PX4's simulator: ``simulator_mavlink`` over TCP, lockstep.

PX4 SITL started for airframe 10016 with no ``PX4_SIMULATOR`` runs ``simulator_mavlink``,
which connects as a TCP client to port 4560+N and takes its clock from our HIL_SENSOR
``time_usec`` (lockstep): we send one HIL_SENSOR per 4 ms step (250 Hz: accelerometer,
gyro, magnetometer, barometer), HIL_GPS at 10 Hz, and PX4 answers each step with one
HIL_ACTUATOR_CONTROLS (motor commands 0..1) once all its modules have run it. Within a
step the physics runs ``SUBSTEPS`` steps of 2 ms on that command.

The vehicle is XPLORER (:class:`QuadModel`): a 6-DoF rigid body of its mass, four rotors at
its propeller guards' centres (PX4's control allocation is told the same positions,
CA_ROTOR*_PX/PY, with PX4's quad-x yaw signs CA_ROTOR*_KM), thrust linear in the motor
command with first-order motor lag, a hover command of 0.5 (MPC_THR_HOVER), on flat
ground; and its four spring-loaded arms, each bending on its vertical hinge under the
guard's contact force (:func:`step`). The world's obstacles push on the guards
(:class:`WallContact`), and the arm angles reach the daemon through the same UDP feed the
lock-step simulator sends (:class:`ArmFeed`). Frames: PX4's NED world and FRD body
throughout; the quaternion is (w, x, y, z) from body FRD to NED; arm bends CCW seen from
above, in snamd's arm order.

Not here yet (issue 11): motion capture as external vision (position comes from HIL_GPS,
the path PX4's default EKF2 settings fuse).
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from snamd.arm_packet import encode_arm_packet
from snamd.config import VehicleConfig
from snamd.frames import yaw_pi_from_quat
from snamd.vehicle import VehicleGeometry

from .launcher import COMPANION_PARAMS, STARTUP_DONE, Px4Sitl

G_M_S2 = 9.80665
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0   # PX4 SITL's home
# Earth's field there (WMM, about): 0.48 gauss, declination 3 deg, inclination 63.5 deg
MAG_NED_GAUSS = np.array([0.2137, 0.0112, 0.4296])
EARTH_RADIUS_M = 6_371_000.0
STEP_US = 4000                  # 250 Hz
SUBSTEPS = 2                    # physics at 2 ms: the guards' contact and the arms' springs
GPS_EVERY = 25                  # 10 Hz
VISION_PERIOD_S = 0.01          # motion capture as external vision at 100 Hz (the thesis')
POSITION_SOURCES = ("gps", "vision")
ARM_FEED_PORT = 14660           # + PX4's instance number
# HIL_SENSOR.fields_updated: accel 0x7, gyro 0x38, mag 0x1C0, baro (abs, alt, temp) 0x1A00
FIELDS_IMU = 0x7 | 0x38
FIELDS_MAG = 0x1C0
FIELDS_BARO = 0x1A00


# PX4's quadrotor-x rotor order (CA_ROTOR0..3: front right, rear left, front left, rear
# right) as snamd's arm indices (VehicleConfig.arm_azimuth_deg 45, 135, 225, 315 deg FLU:
# front left, rear left, rear right, front right), and PX4's yaw-moment signs (KM > 0:
# counter-clockwise seen from above, so its drag turns the body clockwise, nose right).
PX4_ROTOR_ARM = (3, 1, 0, 2)
PX4_ROTOR_KM = (0.05, 0.05, -0.05, -0.05)


def _physics_defaults():
    from ..sim_config import PhysicsConfig  # the lock-step model's arm mass and damping
    return PhysicsConfig()


@dataclass(frozen=True)
class QuadModel:
    """XPLORER as PX4's vehicle: mass, yaw inertia and arm geometry from snamd's
    :class:`~snamd.config.VehicleConfig`, the arms' mass and damping from
    :class:`sim_bridge.sim_config.PhysicsConfig` (the lock-step model's), a rotor at the
    centre of each propeller guard.

    Each arm is a rigid lever on a vertical hinge with a torsional spring
    (``arm_stiffness_nm_rad``), damping and a stop at +-``arm_range_deg`` (a stiff spring
    beyond it), its mass lumped at the guard: the bend is a degree of freedom of its own
    (``QuadState.arm_bend_rad``, CCW seen from above positive, as the arm IMUs report it).
    The rotor rides on the guard, so a bent arm moves its thrust. The rotors' yaw
    moments act on the central body, as in :mod:`sim_bridge.physics` (whose planar model
    applies the autopilot's yaw torque to the body). A vertical hinge passes roll and pitch
    moments rigidly. Frames: PX4's NED world and FRD body; rotor positions FRD."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    roll_pitch_inertia_kg_m2: float = 0.015
    hover_u: float = 0.5                 # MPC_THR_HOVER
    motor_tau_s: float = 0.03
    drag_n_s_m: float = 0.25             # linear air drag
    arm_mass_kg: float = field(default_factory=lambda: _physics_defaults().arm_mass_kg)
    arm_damping_nm_s_rad: float = field(
        default_factory=lambda: _physics_defaults().arm_damping_nm_s_rad)
    arm_own_inertia_kg_m2: float = field(
        default_factory=lambda: _physics_defaults().arm_own_inertia_kg_m2)
    stop_stiffness_nm_rad: float = 20.0  # beyond +-arm_range_deg
    stop_damping_nm_s_rad: float = 0.2

    def __post_init__(self) -> None:
        if self.body_yaw_inertia_kg_m2 <= 0.0:
            raise ValueError(f"vehicle.yaw_inertia_kg_m2 {self.vehicle.yaw_inertia_kg_m2:g} "
                             f"is less than the arms carry about their hinges")

    @property
    def mass_kg(self) -> float:
        return float(self.vehicle.mass_kg)

    @cached_property
    def geometry(self) -> VehicleGeometry:
        return VehicleGeometry(self.vehicle)

    @property
    def n_arms(self) -> int:
        return len(self.vehicle.arm_azimuth_deg)

    @property
    def arm_inertia_kg_m2(self) -> float:
        """One arm about its hinge: its mass at the guard centre, plus its own."""
        return self.arm_mass_kg * self.vehicle.arm_lever_m ** 2 + self.arm_own_inertia_kg_m2

    @property
    def body_yaw_inertia_kg_m2(self) -> float:
        """The vehicle's yaw inertia less what the arms carry about their hinges."""
        return float(self.vehicle.yaw_inertia_kg_m2) - self.n_arms * self.arm_inertia_kg_m2

    @property
    def inertia_kg_m2(self) -> tuple[float, float, float]:
        return (self.roll_pitch_inertia_kg_m2, self.roll_pitch_inertia_kg_m2,
                self.body_yaw_inertia_kg_m2)

    @property
    def thrust_max_n(self) -> float:
        """Per rotor, so that four at ``hover_u`` carry the weight."""
        return self.mass_kg * G_M_S2 / (4.0 * self.hover_u)

    def guard_centres_flu_m(self, bend_rad: np.ndarray) -> np.ndarray:
        """(n, 2) guard centres in the body (FLU) for the bends: snamd.vehicle's geometry,
        without its NaN handling (a physics state is never NaN)."""
        g = self.geometry
        a = g.az_rad + bend_rad
        return g.hinge_body_m + g.lever_m * np.column_stack((np.cos(a), np.sin(a)))

    def rotor_xy_frd_m(self, bend_rad: np.ndarray | None = None,
                       centres_flu_m: np.ndarray | None = None) -> np.ndarray:
        """(4, 2) rotor positions (FRD x, y) in PX4's rotor order: the guard centres."""
        c = (self.guard_centres_flu_m(np.zeros(self.n_arms) if bend_rad is None else bend_rad)
             if centres_flu_m is None else centres_flu_m)[list(PX4_ROTOR_ARM)]
        return np.column_stack((c[:, 0], -c[:, 1]))

    def px4_params(self) -> dict[str, float | int]:
        """PX4's control allocation and hover thrust for this vehicle (arms at rest)."""
        out: dict[str, float | int] = {"CA_ROTOR_COUNT": 4,
                                       "MPC_THR_HOVER": float(self.hover_u)}
        for i, ((px, py), km) in enumerate(zip(self.rotor_xy_frd_m(), PX4_ROTOR_KM,
                                               strict=True)):
            out[f"CA_ROTOR{i}_PX"] = round(float(px), 4)
            out[f"CA_ROTOR{i}_PY"] = round(float(py), 4)
            out[f"CA_ROTOR{i}_KM"] = km
        return out


@dataclass(frozen=True)
class QuadState:
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q_frd_to_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    rates_frd_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    motor_u: np.ndarray = field(default_factory=lambda: np.zeros(4))
    acc_ned_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))   # last step's
    t_s: float = 0.0
    arm_bend_rad: np.ndarray = field(default_factory=lambda: np.zeros(4))   # snamd's order
    arm_rate_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(4))


def rotmat(q: np.ndarray) -> np.ndarray:
    """Body -> world rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of a x b for rows of planar vectors."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def step(model: QuadModel, s: QuadState, u_cmd: np.ndarray, dt: float,
         contact: WallContact | None = None,
         push_ned_n: np.ndarray | None = None,
         moment_frd_nm: np.ndarray | None = None) -> QuadState:
    """One physics step (semi-implicit Euler, dt <= 2 ms with contact); the ground is
    z_ned = 0. ``contact``: the world's obstacles against the guards
    (:func:`guard_forces`): each guard's force goes to the body through its hinge, its
    moment about the hinge into the arm's spring, the spring's moment into the body.
    ``push_ned_n``: any other external force on the centre of gravity (a test's push);
    ``moment_frd_nm``: any other external moment on the body (a knock that tilts it)."""
    u_cmd = np.clip(np.asarray(u_cmd, float), 0.0, 1.0)
    u = s.motor_u + (u_cmd - s.motor_u) * min(1.0, dt / model.motor_tau_s)
    thrust = model.thrust_max_n * u
    centres = model.guard_centres_flu_m(s.arm_bend_rad)
    xy = model.rotor_xy_frd_m(centres_flu_m=centres)
    moment_frd = np.array([-(xy[:, 1] * thrust).sum(), (xy[:, 0] * thrust).sum(),
                           (np.asarray(PX4_ROTOR_KM) * thrust).sum()])
    r = rotmat(s.q_frd_to_ned)
    f_ned = r @ np.array([0.0, 0.0, -thrust.sum()]) + np.array([0, 0, model.mass_kg * G_M_S2])
    f_ned -= model.drag_n_s_m * s.vel_ned_m_s
    if push_ned_n is not None:
        f_ned = f_ned + push_ned_n
    veh = model.vehicle
    theta, theta_dot = s.arm_bend_rad, s.arm_rate_rad_s
    lim = math.radians(veh.arm_range_deg)
    over = np.sign(theta) * np.maximum(np.abs(theta) - lim, 0.0)
    spring_up = (veh.arm_stiffness_nm_rad * theta + model.arm_damping_nm_s_rad * theta_dot
                 + model.stop_stiffness_nm_rad * over
                 + model.stop_damping_nm_s_rad * theta_dot * (over != 0.0))
    tau_arm_up = -spring_up                     # on each arm about its hinge (up)
    yaw_up = float(spring_up.sum())             # the springs' reaction on the body
    if contact is not None:
        f_enu, hinge_enu, guard_enu = guard_forces(contact, s, centres, dt=dt)
        f_ned += np.array([f_enu[:, 1].sum(), f_enu[:, 0].sum(), 0.0])
        yaw_up += float(_cross2(hinge_enu, f_enu).sum())
        tau_arm_up = tau_arm_up + _cross2(guard_enu - hinge_enu, f_enu)
    moment_frd[2] -= yaw_up                     # FRD z is down
    if moment_frd_nm is not None:
        moment_frd = moment_frd + moment_frd_nm
    acc = f_ned / model.mass_kg
    inertia = np.asarray(model.inertia_kg_m2)
    w = s.rates_frd_rad_s
    iw = inertia * w
    gyro = np.array([w[1] * iw[2] - w[2] * iw[1], w[2] * iw[0] - w[0] * iw[2],
                     w[0] * iw[1] - w[1] * iw[0]])                    # w x (I w)
    w_dot = (moment_frd - gyro) / inertia
    # an arm's absolute angle is the body's yaw plus its bend: its bend accelerates with
    # its own moment less the body's yaw acceleration (up = -FRD z)
    theta_ddot = tau_arm_up / model.arm_inertia_kg_m2 + w_dot[2]
    vel = s.vel_ned_m_s + acc * dt
    pos = s.pos_ned_m + vel * dt
    w = w + w_dot * dt
    theta_dot = theta_dot + theta_ddot * dt
    theta = theta + theta_dot * dt
    on_ground = pos[2] >= 0.0 and vel[2] >= 0.0
    if on_ground:                       # resting on flat ground: no motion into it
        pos = np.array([pos[0], pos[1], 0.0])
        vel = np.zeros(3)
        acc = np.zeros(3)
        w = np.zeros(3)
    q = s.q_frd_to_ned
    wx, wy, wz = w
    omega = np.array([[0, -wx, -wy, -wz], [wx, 0, wz, -wy], [wy, -wz, 0, wx],
                      [wz, wy, -wx, 0]])
    q = q + 0.5 * dt * (omega @ q)
    q = q / np.linalg.norm(q)
    if on_ground:                       # level on the ground, heading kept
        yaw = yaw_pi_from_quat(q)     # the heading in the NED frame, ZYX
        q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    return QuadState(pos, vel, q, w, u, acc, s.t_s + dt, theta, theta_dot)


@dataclass(frozen=True)
class WallContact:
    """The world's obstacles against XPLORER's four propeller guards (discs at their
    centres, bent with their arms; snamd.vehicle's geometry): a spring-damper normal force
    and Coulomb friction at each guard."""

    world: Any
    geometry: VehicleGeometry
    # a compliant guard on a wall: 1.25 N at 4 mm, so every map point sits 3-4 mm inside
    # the wall (the lock-step MuJoCo contact gives ~10 um). Measured on box under PX4: at
    # 3000 N/m and 10 N s/m (0.4 mm) the mean error fell from 1.7 to 0.9 mm, but the
    # stiffer, less damped contact bounced at the corners and the box's dimensions, which
    # its extreme points set, came out 97.6-98.5 % instead of 98.8-99.6 %
    k_n_m: float = 300.0
    c_n_s_m: float = 5.0
    friction: float = 0.2
    # Coulomb friction regularised below this sliding speed, or below the speed one step of
    # full friction would cancel on the lightest thing it acts on (an arm, its inertia at
    # the guard), whichever is larger: explicit friction never reverses the sliding within
    # a step (sim_bridge.physics does the same)
    v_eps_m_s: float = field(default_factory=lambda: _physics_defaults().friction_v_eps_m_s)
    arm_mass_at_guard_kg: float = 0.08

    @classmethod
    def for_world(cls, world, vehicle: VehicleConfig | None = None,
                  model: QuadModel | None = None) -> WallContact:
        m = model or QuadModel(vehicle or VehicleConfig())
        return cls(world, VehicleGeometry(m.vehicle),
                   arm_mass_at_guard_kg=m.arm_inertia_kg_m2 / m.vehicle.arm_lever_m ** 2)

    @property
    def guard_radius_m(self) -> float:
        return self.geometry.guard_radius_m

    @cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every obstacle as segments (a, b, half thickness) and circles (centre, radius):
        the world's surfaces as arrays, for a physics loop at 500 Hz."""
        from ..worlds import Polygon, Wall
        segs: list[tuple[float, float, float, float, float]] = []
        circles: list[tuple[float, float, float]] = []
        for ob in self.world.obstacles:
            if isinstance(ob, Polygon):
                segs += [(*a, *b, 0.0) for a, b in ob.edges()]
            elif isinstance(ob, Wall):
                segs += [(*a, *b, ob.thickness_m / 2) for a, b in ob.centre_segments()]
            else:
                circles.append((*ob.center_m, ob.radius_m))
        sg = np.array(segs, float).reshape(-1, 5)
        ci = np.array(circles, float).reshape(-1, 3)
        ab = sg[:, 2:4] - sg[:, 0:2]
        return sg, ab, np.maximum((ab * ab).sum(axis=1), 1e-18), ci

    def surface_distance_m(self, pts_xy: np.ndarray) -> np.ndarray:
        """:meth:`sim_bridge.worlds.World.surface_distance_m`, vectorised over all the
        world's surfaces at once (a test checks that the two agree)."""
        sg, ab, l2, ci = self._segments
        p = np.asarray(pts_xy, float).reshape(-1, 2)
        best = np.full(len(p), np.inf)
        if len(sg):
            rel = p[:, None, :] - sg[None, :, 0:2]                        # (n, m, 2)
            t = np.clip((rel * ab[None]).sum(axis=2) / l2[None], 0.0, 1.0)
            d = np.hypot(*(rel - t[..., None] * ab[None]).transpose(2, 0, 1))
            best = np.abs(d - sg[None, :, 4]).min(axis=1)
        if len(ci):
            d = np.abs(np.hypot(p[:, None, 0] - ci[None, :, 0], p[:, None, 1] - ci[None, :, 1])
                       - ci[None, :, 2])
            best = np.minimum(best, d.min(axis=1))
        return best


def _yaw_ned(q: np.ndarray) -> float:
    return math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))


def guard_forces(c: WallContact, s: QuadState, centres_flu_m: np.ndarray | None = None,
                 eps_m: float = 1e-4, dt: float = 0.002
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each guard's force from the walls (n, 2, world ENU N) and, as offsets from the
    centre of gravity in ENU, the hinges and the (bent) guard centres. World ENU = the
    world's start + PX4's local (east, north): PX4's origin is where the vehicle started.
    The guard's velocity counts the body's motion, its yaw rate and the arm's swing."""
    n, e, _ = s.pos_ned_m
    pos = np.asarray(c.world.start_xy_m, float) + np.array([e, n])
    vel = np.array([s.vel_ned_m_s[1], s.vel_ned_m_s[0]])
    yaw = math.pi / 2 - _yaw_ned(s.q_frd_to_ned)
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    r_up = -float(s.rates_frd_rad_s[2])                  # yaw rate about ENU up
    g = c.geometry
    hinges = g.hinge_body_m @ rot.T
    arms = (g.guard_centres_body_m(s.arm_bend_rad) if centres_flu_m is None
            else centres_flu_m) @ rot.T
    centres = pos + arms
    forces = np.zeros((len(arms), 2))
    radius = g.guard_radius_m
    d0 = c.surface_distance_m(centres)
    touching = np.flatnonzero(d0 < radius)
    if touching.size == 0:
        return forces, hinges, arms
    near = centres[touching]
    d_xy = c.surface_distance_m(np.concatenate([near + [eps_m, 0.0],
                                                      near + [0.0, eps_m]])).reshape(2, -1)
    for j, i in enumerate(touching):
        grad = (d_xy[:, j] - d0[i]) / eps_m
        nrm = grad / max(np.linalg.norm(grad), 1e-9)        # away from the surface
        lever = arms[i] - hinges[i]
        v_c = (vel + r_up * np.array([-arms[i, 1], arms[i, 0]])
               + float(s.arm_rate_rad_s[i]) * np.array([-lever[1], lever[0]]))
        vn = float(v_c @ nrm)
        fn = max(0.0, c.k_n_m * (radius - d0[i]) - c.c_n_s_m * vn)
        vt = v_c - vn * nrm
        v_eps = max(c.v_eps_m_s, c.friction * fn * dt / c.arm_mass_at_guard_kg)
        speed_t = max(float(np.linalg.norm(vt)), v_eps)
        forces[i] = fn * nrm - c.friction * fn * vt / speed_t
    return forces, hinges, arms


def contact_wrench(c: WallContact, s: QuadState) -> tuple[np.ndarray, np.ndarray]:
    """(force NED, moment FRD about the centre of gravity) of the walls on the guards, as
    a rigid vehicle would take it (the arms at their present bend)."""
    f, _, arms = guard_forces(c, s)
    force = f.sum(axis=0)
    torque = float(_cross2(arms, f).sum())
    return np.array([force[1], force[0], 0.0]), np.array([0.0, 0.0, -torque])


@dataclass
class SensorNoise:
    accel_m_s2: float = 0.02
    gyro_rad_s: float = 0.002
    mag_gauss: float = 0.001
    baro_hpa: float = 0.005
    gps_m: float = 0.01
    vision_m: float = 0.0005            # motion capture: sub-millimetre, per axis
    vision_rad: float = 0.002           # and about 0.1 deg per axis


class ArmFeed:
    """The arm IMUs as the daemon reads them in simulation: one :mod:`snamd.arm_packet`
    datagram per sample (``arm_rate_hz``) to ``addr``, each arm's bend plus a constant bias
    and white noise at :class:`sim_bridge.sim_config.SensorConfig`'s levels (the lock-step
    simulator's)."""

    def __init__(self, addr: tuple[str, int], n_arms: int, rng: np.random.Generator,
                 sensors=None):
        from ..sim_config import SensorConfig
        cfg = sensors or SensorConfig()
        self.addr = addr
        self.period_s = 1.0 / cfg.arm_rate_hz
        self.sigma_rad = math.radians(cfg.arm_sigma_deg)
        self.bias_rad = rng.normal(0.0, math.radians(cfg.arm_bias_sigma_deg), n_arms)
        self.rng = rng
        self.seq = 0
        self._next_s = 0.0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)

    def poll(self, s: QuadState) -> None:
        """Send a sample if one is due at ``s.t_s``."""
        if s.t_s + 1e-9 < self._next_s:
            return
        self._next_s += self.period_s
        angles = (s.arm_bend_rad + self.bias_rad
                  + self.rng.normal(0.0, self.sigma_rad, len(self.bias_rad)))
        pkt = encode_arm_packet(self.seq, s.t_s, [float(a) for a in angles])
        self.seq = (self.seq + 1) % (1 << 32)
        # no reader yet, or a full buffer: a lost sample, as a lost UDP datagram is
        with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
            self.sock.sendto(pkt, self.addr)

    def close(self) -> None:
        self.sock.close()


def vision_odometry_msg(s: QuadState, t_us: int, rng: np.random.Generator,
                        noise: SensorNoise) -> mavlink2.MAVLink_odometry_message:
    """Motion capture as PX4 takes external vision: ODOMETRY, pose only (velocity NaN),
    local NED, estimator type VISION (``simulator_mavlink`` publishes it as
    vehicle_visual_odometry, which EKF2 fuses under EKF2_EV_CTRL), its variances given."""
    pos = s.pos_ned_m + rng.normal(0.0, noise.vision_m, 3)
    half = 0.5 * rng.normal(0.0, noise.vision_rad, 3)
    dq = np.array([1.0, *half])
    w1, x1, y1, z1 = s.q_frd_to_ned
    w2, x2, y2, z2 = dq / np.linalg.norm(dq)
    q = np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                  w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    cov = [math.nan] * 21
    for i, var in zip((0, 6, 11, 15, 18, 20), (noise.vision_m ** 2,) * 3
                      + (noise.vision_rad ** 2,) * 3, strict=True):
        cov[i] = var
    nan = math.nan
    return mavlink2.MAVLink_odometry_message(
        t_us, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, *pos, q.tolist(),
        nan, nan, nan, nan, nan, nan, cov, [nan] * 21, 0, mavlink2.MAV_ESTIMATOR_TYPE_VISION,
        100)


def position_params(source: str) -> dict[str, float | int]:
    """EKF2's parameters for where position comes from. ``gps``: PX4's defaults (HIL_GPS).
    ``vision``: motion capture as external vision, the thesis' set-up: position, height
    and yaw from it (EKF2_EV_CTRL 11: no velocity in the message), its variances taken
    (EKF2_EV_NOISE_MD 0) with the smallest lower bounds PX4 allows, no GNSS, no
    magnetometer (the external yaw replaces it), height referenced to vision."""
    if source == "gps":
        return {}
    if source != "vision":
        raise ValueError(f"position source {source!r}: one of {POSITION_SOURCES}")
    return {"EKF2_EV_CTRL": 11, "EKF2_EV_NOISE_MD": 0, "EKF2_EVP_NOISE": 0.01,
            "EKF2_EVA_NOISE": 0.05, "EKF2_EV_DELAY": 0.0, "EKF2_GPS_CTRL": 0,
            "EKF2_HGT_REF": 3, "EKF2_MAG_TYPE": 5}


def pressure_hpa(alt_msl_m: float) -> float:
    """ISA pressure at an altitude (hPa)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_msl_m) ** 5.25588


def hil_sensor_msg(s: QuadState, t_us: int, rng: np.random.Generator,
                   noise: SensorNoise) -> mavlink2.MAVLink_hil_sensor_message:
    r_t = rotmat(s.q_frd_to_ned).T
    spec_force = r_t @ (s.acc_ned_m_s2 - np.array([0.0, 0.0, G_M_S2]))
    acc = spec_force + rng.normal(0, noise.accel_m_s2, 3)
    gyro = s.rates_frd_rad_s + rng.normal(0, noise.gyro_rad_s, 3)
    mag = r_t @ MAG_NED_GAUSS + rng.normal(0, noise.mag_gauss, 3)
    alt = HOME_ALT_M - float(s.pos_ned_m[2])
    p = pressure_hpa(alt) + rng.normal(0, noise.baro_hpa)
    return mavlink2.MAVLink_hil_sensor_message(
        t_us, *acc, *gyro, *mag, p, 0.0, alt, 20.0,
        FIELDS_IMU | FIELDS_MAG | FIELDS_BARO, 0)


def hil_gps_msg(s: QuadState, t_us: int, rng: np.random.Generator,
                noise: SensorNoise) -> mavlink2.MAVLink_hil_gps_message:
    n, e, d = s.pos_ned_m + rng.normal(0, noise.gps_m, 3)
    lat = HOME_LAT_DEG + math.degrees(n / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    vn, ve, vd = s.vel_ned_m_s
    cog = (math.degrees(math.atan2(ve, vn)) % 360.0) * 100.0
    return mavlink2.MAVLink_hil_gps_message(
        t_us, 3, int(lat * 1e7), int(lon * 1e7), int((HOME_ALT_M - d) * 1000), 30, 40,
        int(math.hypot(vn, ve) * 100), int(vn * 100), int(ve * 100), int(vd * 100),
        int(cog), 12, 0, 0)


class _Sock:
    """pymavlink's file interface over the connected TCP socket."""

    def __init__(self, conn: socket.socket):
        self.conn = conn

    def write(self, buf: bytes) -> None:
        self.conn.sendall(buf)


@dataclass
class HilStats:
    steps: int = 0
    controls: int = 0
    wall_s: float = 0.0
    connected_after_s: float | None = None

    @property
    def sim_s(self) -> float:
        return self.steps * STEP_US * 1e-6


class HilSimulator:
    """The TCP server ``simulator_mavlink`` connects to, stepping :func:`step` in lockstep.

    ``real_time`` paces simulated time to the wall clock (a daemon attached runs in real
    time); without it PX4 and the physics run as fast as they can."""

    def __init__(self, port: int, *, model: QuadModel | None = None, real_time: bool = False,
                 seed: int = 0, noise: SensorNoise | None = None,
                 contact: WallContact | None = None,
                 arm_feed: tuple[str, int] | None = None, position: str = "gps",
                 record_truth: bool = False):
        if position not in POSITION_SOURCES:
            raise ValueError(f"position source {position!r}: one of {POSITION_SOURCES}")
        self.port = port
        self.position = position
        self._next_vision_s = 0.0
        # (t_s, north, east, down, v_n, v_e, v_d, yaw_ned) after each step, when asked:
        # the truth an estimate (PX4's, stamped with its lockstep clock) is held against
        self.truth: list[tuple[float, ...]] | None = [] if record_truth else None
        self.model = model or QuadModel()
        self.real_time = real_time
        self.rng = np.random.default_rng(seed)
        self.noise = noise or SensorNoise()
        self.contact = contact
        self.state = QuadState()
        if contact is not None:           # facing the world's start heading
            yaw_ned = math.pi / 2 - float(contact.world.start_yaw_rad)
            self.state = QuadState(q_frd_to_ned=np.array([math.cos(yaw_ned / 2), 0.0, 0.0,
                                                          math.sin(yaw_ned / 2)]))
        self.u = np.zeros(4)
        # an external force (NED) and moment (FRD) until a simulated time: disturb()
        self._disturbance: tuple[np.ndarray, np.ndarray, float] | None = None
        self.arm_feed = (None if arm_feed is None else
                         ArmFeed(arm_feed, self.model.n_arms, np.random.default_rng(seed + 1)))
        self.stats = HilStats()
        self.armed = False
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", port))
        self._srv.listen(1)
        self._conn: socket.socket | None = None
        self._mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
        self._mav.robust_parsing = True

    def disturb(self, force_ned_n: Sequence[float] = (0.0, 0.0, 0.0),
                moment_frd_nm: Sequence[float] = (0.0, 0.0, 0.0),
                duration_s: float = 0.1) -> float:
        """An external force on the centre of gravity (NED) and moment on the body (FRD)
        for the next ``duration_s`` simulated seconds, set from any thread: a gust or a knock
        while PX4 flies (a fault injected). Returns the simulated time it starts at."""
        t0 = self.state.t_s
        self._disturbance = (np.asarray(force_ned_n, float), np.asarray(moment_frd_nm, float),
                             t0 + float(duration_s))
        return t0

    def accept(self, timeout_s: float = 60.0) -> None:
        t0 = time.monotonic()
        self._srv.settimeout(timeout_s)
        conn, _ = self._srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        self._mav.file = _Sock(conn)
        self.stats.connected_after_s = time.monotonic() - t0

    def _receive(self, timeout_s: float) -> bool:
        """Read until one HIL_ACTUATOR_CONTROLS arrived (True) or ``timeout_s`` (False)."""
        assert self._conn is not None
        t_end = time.monotonic() + timeout_s
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return False
            self._conn.settimeout(left)
            try:
                data = self._conn.recv(4096)
            except TimeoutError:
                return False
            if not data:
                raise ConnectionError("PX4 closed the simulator link")
            got = False
            for m in self._mav.parse_buffer(data) or []:
                if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                    self.u = np.asarray(m.controls[:4], float)
                    self.armed = bool(m.mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                    self.stats.controls += 1
                    got = True
            if got:
                return True

    def run(self, sim_s: float, should_stop=lambda: False) -> HilStats:
        """Step for ``sim_s`` simulated seconds (or until ``should_stop()``)."""
        t0 = time.monotonic()
        n0 = self.stats.steps
        n_end = n0 + int(round(sim_s * 1e6 / STEP_US))
        while self.stats.steps < n_end and not should_stop():
            k = self.stats.steps
            t_us = (k + 1) * STEP_US
            self._mav.send(hil_sensor_msg(self.state, t_us, self.rng, self.noise))
            if self.position == "gps" and k % GPS_EVERY == 0:
                self._mav.send(hil_gps_msg(self.state, t_us, self.rng, self.noise))
            if self.position == "vision" and self.state.t_s + 1e-9 >= self._next_vision_s:
                self._next_vision_s += VISION_PERIOD_S
                self._mav.send(vision_odometry_msg(self.state, t_us, self.rng, self.noise))
            # lockstep: PX4 answers each step once its modules have run it; before its
            # outputs start (boot), a short wait keeps the boot near real time
            self._receive(1.0 if self.stats.controls else STEP_US * 1e-6)
            d = self._disturbance
            push, moment = (d[0], d[1]) if d is not None and self.state.t_s < d[2] else \
                (None, None)
            for _ in range(SUBSTEPS):
                self.state = step(self.model, self.state, self.u,
                                  STEP_US * 1e-6 / SUBSTEPS, self.contact, push, moment)
            if self.arm_feed is not None:
                self.arm_feed.poll(self.state)
            if self.truth is not None:
                st = self.state
                self.truth.append((st.t_s, *st.pos_ned_m, *st.vel_ned_m_s,
                                   _yaw_ned(st.q_frd_to_ned)))
            self.stats.steps += 1
            if self.real_time:
                ahead = (self.stats.steps - n0) * STEP_US * 1e-6 - (time.monotonic() - t0)
                if ahead > 0:
                    time.sleep(ahead)
        self.stats.wall_s += time.monotonic() - t0
        return self.stats

    def close(self) -> None:
        for s in (self._conn, self._srv):
            if s is not None:
                s.close()
        if self.arm_feed is not None:
            self.arm_feed.close()



class HilRun:
    """PX4 SITL (airframe 10016, no simulator of its own) with a :class:`HilSimulator`
    stepping on a thread of its own; a context manager that stops both.

    ``with HilRun(build) as run: run.px4.wait_for(READY_FOR_TAKEOFF, 60) ...``

    ``arm_feed``: the arm angles go to udp ``ARM_FEED_PORT + N`` on localhost (N: PX4's
    instance, so parallel runs never share a port), where the daemon's ``arms.source:
    udp`` reads them."""

    def __init__(self, build, *, model: QuadModel | None = None, real_time: bool = True,
                 max_sim_s: float = 3600.0, seed: int = 0, world=None,
                 arm_feed: bool = False, position: str = "gps", record_truth: bool = False):
        self.model = model or QuadModel()
        self.px4 = Px4Sitl(build, airframe=10016, simulator=None, model=None,
                           params={**COMPANION_PARAMS, **self.model.px4_params(),
                                   **position_params(position)})
        self.position = position
        self.record_truth = record_truth
        self.real_time = real_time
        self.max_sim_s = max_sim_s
        self.seed = seed
        self.contact = (None if world is None else
                        WallContact.for_world(world, model=self.model))
        self.with_arm_feed = arm_feed
        self.sim: HilSimulator | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> HilRun:
        self.px4.start()
        try:
            self.sim = HilSimulator(4560 + self.px4.instance, model=self.model,
                                    real_time=self.real_time, seed=self.seed,
                                    contact=self.contact, arm_feed=self.arm_feed_addr,
                                    position=self.position, record_truth=self.record_truth)
        except BaseException:
            self.px4.stop()
            raise
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"hil-{self.px4.instance}")
        self._thread.start()
        if self.position == "vision":
            threading.Thread(target=self._set_origin, daemon=True,
                             name=f"hil-{self.px4.instance}-origin").start()
        return self

    def _set_origin(self) -> None:
        """Motion capture gives a local position only; PX4's Hold and take-off modes ask
        for a global one, so arming is refused ("system" health) until EKF2 has an origin.
        As a mocap bridge sends SET_GPS_GLOBAL_ORIGIN, we set it once PX4 has started.
        Its altitude is 0: EKF2 (ekf_helper.cpp, setEkfGlobalOrigin) resets its height by
        the change of the origin's altitude, from 0 before any was set, so an origin at
        488 m put the local z at +487 m; the AMSL altitude PX4 reports is then the height
        above the start, which nothing here reads."""
        try:
            self.px4.wait_for(STARTUP_DONE, 60.0)
            rc, text = self.px4.command("commander", "set_ekf_origin", str(HOME_LAT_DEG),
                                        str(HOME_LON_DEG), "0")
            if rc != 0:
                raise RuntimeError(f"commander set_ekf_origin: exit {rc}: {text}")
        except BaseException as e:      # reported by stop()
            if not self._stop.is_set():
                self.error = e

    @property
    def arm_feed_addr(self) -> tuple[str, int] | None:
        if not self.with_arm_feed or self.px4.instance is None:
            return None
        return ("127.0.0.1", ARM_FEED_PORT + self.px4.instance)

    def _run(self) -> None:
        assert self.sim is not None
        try:
            self.sim.accept(60.0)
            self.sim.run(self.max_sim_s, should_stop=self._stop.is_set)
        except BaseException as e:      # reported by stop(); PX4 is stopped there too
            if not self._stop.is_set():
                self.error = e

    def stop(self) -> int | None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        rc = self.px4.stop()
        if self.sim is not None:
            self.sim.close()
        return rc

    def __enter__(self) -> HilRun:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

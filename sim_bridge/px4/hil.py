"""Our physics as PX4's simulator: ``simulator_mavlink`` over TCP, lockstep (first version).

PX4 SITL started for airframe 10016 with no ``PX4_SIMULATOR`` runs ``simulator_mavlink``,
which connects as a TCP client to port 4560+N and takes its clock from our HIL_SENSOR
``time_usec`` (lockstep): we send one HIL_SENSOR per 4 ms step (250 Hz: accelerometer,
gyro, magnetometer, barometer), HIL_GPS at 10 Hz, and PX4 answers each step with one
HIL_ACTUATOR_CONTROLS (motor commands 0..1) once all its modules have run it.

The vehicle here is a 6-DoF rigid body with four rotors at the rotor positions airframe
10016 gives PX4's control allocation (CA_ROTOR*_PX/PY/KM, FRD), thrust linear in the motor
command with first-order motor lag, XPLORER's mass (1.2 kg) and a hover command of 0.5
(MPC_THR_HOVER), on flat ground. Frames: PX4's NED world and FRD body throughout; the
quaternion is (w, x, y, z) from body FRD to NED.

Not in this first version (issue 11 asks for them): the MuJoCo model with XPLORER's hinged
arms and walls, motion capture as external vision (position here comes from HIL_GPS, the
path PX4's default EKF2 settings fuse), and the arm feed to snamd.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from snamd.frames import yaw_pi_from_quat

G_M_S2 = 9.80665
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0   # PX4 SITL's home
# Earth's field there (WMM, about): 0.48 gauss, declination 3 deg, inclination 63.5 deg
MAG_NED_GAUSS = np.array([0.2137, 0.0112, 0.4296])
EARTH_RADIUS_M = 6_371_000.0
STEP_US = 4000                  # 250 Hz
GPS_EVERY = 25                  # 10 Hz
# HIL_SENSOR.fields_updated: accel 0x7, gyro 0x38, mag 0x1C0, baro (abs, alt, temp) 0x1A00
FIELDS_IMU = 0x7 | 0x38
FIELDS_MAG = 0x1C0
FIELDS_BARO = 0x1A00


@dataclass(frozen=True)
class QuadModel:
    """XPLORER's mass on airframe 10016's rotor layout (FRD positions, PX4's KM signs)."""

    mass_kg: float = 1.2
    inertia_kg_m2: tuple[float, float, float] = (0.015, 0.015, 0.026)
    rotor_xy_m: tuple[tuple[float, float], ...] = ((0.1515, 0.245), (-0.1515, -0.1875),
                                                   (0.1515, -0.245), (-0.1515, 0.1875))
    rotor_km: tuple[float, ...] = (0.05, 0.05, -0.05, -0.05)
    hover_u: float = 0.5                 # MPC_THR_HOVER
    motor_tau_s: float = 0.03
    drag_n_s_m: float = 0.25             # linear air drag

    @property
    def thrust_max_n(self) -> float:
        """Per rotor, so that four at ``hover_u`` carry the weight."""
        return self.mass_kg * G_M_S2 / (4.0 * self.hover_u)


@dataclass(frozen=True)
class QuadState:
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q_frd_to_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    rates_frd_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    motor_u: np.ndarray = field(default_factory=lambda: np.zeros(4))
    acc_ned_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))   # last step's
    t_s: float = 0.0


def rotmat(q: np.ndarray) -> np.ndarray:
    """Body -> world rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def step(model: QuadModel, s: QuadState, u_cmd: np.ndarray, dt: float,
         wrench_ext: tuple[np.ndarray, np.ndarray] | None = None) -> QuadState:
    """One physics step (semi-implicit Euler); the ground is z_ned = 0. ``wrench_ext``:
    an external (force NED N, moment FRD N m) on the body, e.g. :func:`contact_wrench`."""
    u_cmd = np.clip(np.asarray(u_cmd, float), 0.0, 1.0)
    u = s.motor_u + (u_cmd - s.motor_u) * min(1.0, dt / model.motor_tau_s)
    thrust = model.thrust_max_n * u
    xy = np.asarray(model.rotor_xy_m)
    moment_frd = np.array([-(xy[:, 1] * thrust).sum(), (xy[:, 0] * thrust).sum(),
                           (np.asarray(model.rotor_km) * thrust).sum()])
    r = rotmat(s.q_frd_to_ned)
    f_ned = r @ np.array([0.0, 0.0, -thrust.sum()]) + np.array([0, 0, model.mass_kg * G_M_S2])
    f_ned -= model.drag_n_s_m * s.vel_ned_m_s
    if wrench_ext is not None:
        f_ned = f_ned + wrench_ext[0]
        moment_frd = moment_frd + wrench_ext[1]
    acc = f_ned / model.mass_kg
    inertia = np.asarray(model.inertia_kg_m2)
    w = s.rates_frd_rad_s
    w_dot = (moment_frd - np.cross(w, inertia * w)) / inertia
    vel = s.vel_ned_m_s + acc * dt
    pos = s.pos_ned_m + vel * dt
    w = w + w_dot * dt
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
    return QuadState(pos, vel, q, w, u, acc, s.t_s + dt)


@dataclass(frozen=True)
class WallContact:
    """The world's obstacles against XPLORER's four propeller guards (discs at their rest
    centres, snamd.vehicle's geometry): a spring-damper normal force and Coulomb friction
    at each guard, its moment about the body's z axis included. The arms do not bend in
    this first version (no arm feed), so the force reaches snamd only through PX4's
    odometry."""

    world: Any
    guards_flu_m: np.ndarray           # (n, 2) guard centres, body x forward, y left
    guard_radius_m: float
    k_n_m: float = 300.0               # 1.25 N at 4 mm
    c_n_s_m: float = 5.0
    friction: float = 0.2

    @classmethod
    def for_world(cls, world) -> WallContact:
        from snamd.config import VehicleConfig
        from snamd.vehicle import VehicleGeometry
        g = VehicleGeometry(VehicleConfig())
        return cls(world, g.guard_centres_body_m(), g.guard_radius_m)


def _yaw_ned(q: np.ndarray) -> float:
    return math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))


def contact_wrench(c: WallContact, s: QuadState, eps_m: float = 1e-4
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(force NED, moment FRD) of the walls on the guards. World ENU = the world's start +
    PX4's local (east, north): PX4's origin is where the vehicle started."""
    n, e, _ = s.pos_ned_m
    pos = np.asarray(c.world.start_xy_m, float) + np.array([e, n])
    vel = np.array([s.vel_ned_m_s[1], s.vel_ned_m_s[0]])
    yaw = math.pi / 2 - _yaw_ned(s.q_frd_to_ned)
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    r_up = -float(s.rates_frd_rad_s[2])                  # yaw rate about ENU up
    arms = c.guards_flu_m @ rot.T                        # (n, 2) guard offsets in ENU
    centres = pos + arms
    probe = np.concatenate([centres, centres + [eps_m, 0.0], centres + [0.0, eps_m]])
    d_all = c.world.surface_distance_m(probe).reshape(3, -1)
    force, torque = np.zeros(2), 0.0
    for i in np.flatnonzero(d_all[0] < c.guard_radius_m):
        grad = np.array([d_all[1, i] - d_all[0, i], d_all[2, i] - d_all[0, i]]) / eps_m
        nrm = grad / max(np.linalg.norm(grad), 1e-9)        # away from the surface
        v_c = vel + r_up * np.array([-arms[i, 1], arms[i, 0]])
        vn = float(v_c @ nrm)
        fn = max(0.0, c.k_n_m * (c.guard_radius_m - d_all[0, i]) - c.c_n_s_m * vn)
        vt = v_c - vn * nrm
        speed_t = float(np.linalg.norm(vt))
        f = fn * nrm - (c.friction * fn * vt / speed_t if speed_t > 1e-4 else 0.0)
        force += f
        torque += arms[i, 0] * f[1] - arms[i, 1] * f[0]
    return np.array([force[1], force[0], 0.0]), np.array([0.0, 0.0, -torque])


@dataclass
class SensorNoise:
    accel_m_s2: float = 0.02
    gyro_rad_s: float = 0.002
    mag_gauss: float = 0.001
    baro_hpa: float = 0.005
    gps_m: float = 0.01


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
                 contact: WallContact | None = None):
        self.port = port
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
        self.stats = HilStats()
        self.armed = False
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", port))
        self._srv.listen(1)
        self._conn: socket.socket | None = None
        self._mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
        self._mav.robust_parsing = True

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
            if k % GPS_EVERY == 0:
                self._mav.send(hil_gps_msg(self.state, t_us, self.rng, self.noise))
            # lockstep: PX4 answers each step once its modules have run it; before its
            # outputs start (boot), a short wait keeps the boot near real time
            self._receive(1.0 if self.stats.controls else STEP_US * 1e-6)
            wrench = None if self.contact is None else contact_wrench(self.contact, self.state)
            self.state = step(self.model, self.state, self.u, STEP_US * 1e-6, wrench)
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


def hil_params(model: QuadModel) -> dict[str, float | int]:
    """PX4 parameters for the HIL vehicle: its hover thrust."""
    return {"MPC_THR_HOVER": float(model.hover_u)}



class HilRun:
    """PX4 SITL (airframe 10016, no simulator of its own) with a :class:`HilSimulator`
    stepping on a thread of its own; a context manager that stops both.

    ``with HilRun(build) as run: run.px4.wait_for(READY_FOR_TAKEOFF, 60) ...``"""

    def __init__(self, build, *, model: QuadModel | None = None, real_time: bool = True,
                 max_sim_s: float = 3600.0, seed: int = 0, world=None):
        from .launcher import COMPANION_PARAMS, Px4Sitl
        self.model = model or QuadModel()
        self.px4 = Px4Sitl(build, airframe=10016, simulator=None, model=None,
                           params={**COMPANION_PARAMS, **hil_params(self.model)})
        self.real_time = real_time
        self.max_sim_s = max_sim_s
        self.seed = seed
        self.contact = WallContact.for_world(world) if world is not None else None
        self.sim: HilSimulator | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> HilRun:
        self.px4.start()
        try:
            self.sim = HilSimulator(4560 + self.px4.instance, model=self.model,
                                    real_time=self.real_time, seed=self.seed,
                                    contact=self.contact)
        except BaseException:
            self.px4.stop()
            raise
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"hil-{self.px4.instance}")
        self._thread.start()
        return self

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

"""Our physics as PX4's simulator: ``simulator_mavlink`` over TCP, lockstep.

PX4 SITL started for airframe 10016 with no ``PX4_SIMULATOR`` runs ``simulator_mavlink``,
which connects as a TCP client to port 4560+N and takes its clock from our HIL_SENSOR
``time_usec`` (lockstep): we send one HIL_SENSOR per 4 ms step (250 Hz: accelerometer,
gyro, magnetometer, barometer), and position either as motion capture, external vision at
100 Hz (ODOMETRY, the thesis' set-up), or as HIL_GPS at 10 Hz; PX4 answers each step with
one HIL_ACTUATOR_CONTROLS (motor commands 0..1) once all its modules have run it. Within
a step the physics runs ``SUBSTEPS`` steps of 2 ms on that command.

The vehicle is XPLORER's 6-DoF MuJoCo model (:mod:`sim_bridge.px4.mujoco_body`): a free
body with four rotors at its propeller guards' centres (PX4's control allocation is told
the same positions, CA_ROTOR*_PX/PY, with PX4's quad-x yaw signs CA_ROTOR*_KM), motor lag,
the four spring-loaded arms on their hinges, the world's obstacles against the guards,
and a floor. The arm angles reach the daemon through the same UDP feed the lock-step
simulator sends (:class:`ArmFeed`). Frames: PX4's NED world and FRD body throughout; the
quaternion is (w, x, y, z) from body FRD to NED; arm bends CCW seen from above, in snamd's
arm order.
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from snamd.arm_packet import encode_arm_packet
from snamd.frames import quat_to_rotmat, yaw_pi_from_quat

from ..worlds import World
from .launcher import COMPANION_PARAMS, STARTUP_DONE, Px4Sitl
from .mujoco_body import G_M_S2, PX4_ROTOR_ARM, PX4_ROTOR_KM, MujocoQuad, QuadModel, QuadState

__all__ = ["G_M_S2", "PX4_ROTOR_ARM", "PX4_ROTOR_KM", "ArmFeed", "HilRun", "HilSimulator",
           "MujocoQuad", "QuadModel", "QuadState", "SensorNoise", "hil_gps_msg",
           "hil_sensor_msg", "position_params", "vision_odometry_msg"]

HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0   # PX4 SITL's home
# Earth's field there (WMM, about): 0.48 gauss, declination 3 deg, inclination 63.5 deg
MAG_NED_GAUSS = np.array([0.2137, 0.0112, 0.4296])
EARTH_RADIUS_M = 6_371_000.0
STEP_US = 4000                  # 250 Hz
SUBSTEPS = 2                    # physics at 2 ms: the guards' contact and the arms' springs
GPS_EVERY = 25                  # 10 Hz
VISION_PERIOD_S = 0.01          # motion capture as external vision at 100 Hz (the thesis')
POSITION_SOURCES = ("gps", "vision")
MAX_LAG_S = 0.05                # real time: a simulation behind the wall clock by more
                                # than this resumes from now (see HilSimulator.run)
ARM_FEED_PORT = 14660           # + PX4's instance number
# HIL_SENSOR.fields_updated: accel 0x7, gyro 0x38, mag 0x1C0, baro (abs, alt, temp) 0x1A00
FIELDS_IMU = 0x7 | 0x38
FIELDS_MAG = 0x1C0
FIELDS_BARO = 0x1A00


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
    r_t = quat_to_rotmat(s.q_frd_to_ned).T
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
    """The TCP server ``simulator_mavlink`` connects to, stepping the MuJoCo body
    (:class:`~sim_bridge.px4.mujoco_body.MujocoQuad`, in ``world``) in lockstep.

    ``real_time`` paces simulated time to the wall clock (a daemon attached runs in real
    time); without it PX4 and the physics run as fast as they can."""

    def __init__(self, port: int, *, model: QuadModel | None = None, real_time: bool = False,
                 seed: int = 0, noise: SensorNoise | None = None,
                 world: World | None = None,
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
        # at the world's start, facing its start heading (no world: an empty floor)
        self.body = MujocoQuad(self.model, world)
        if abs(self.body.dt_s * SUBSTEPS - STEP_US * 1e-6) > 1e-9:
            raise ValueError(f"physics.dt_s {self.body.dt_s:g}: the HIL step is {SUBSTEPS} "
                             f"physics steps of {STEP_US * 1e-3 / SUBSTEPS:g} ms")
        self.state = self.body.state()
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
        pace_t0, pace_n0 = t0, n0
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
                self.body.step(self.u, push, moment)
            self.state = self.body.state()
            if self.arm_feed is not None:
                self.arm_feed.poll(self.state)
            if self.truth is not None:
                st = self.state
                self.truth.append((st.t_s, *st.pos_ned_m, *st.vel_ned_m_s,
                                   yaw_pi_from_quat(st.q_frd_to_ned)))
            self.stats.steps += 1
            if self.real_time:
                ahead = (self.stats.steps - pace_n0) * STEP_US * 1e-6 - (
                    time.monotonic() - pace_t0)
                if ahead > 0:
                    time.sleep(ahead)
                elif ahead < -MAX_LAG_S:
                    # fallen behind (PX4's boot, a loaded machine): the lag is dropped,
                    # not caught up, or the world would run fast for the daemon
                    pace_t0, pace_n0 = time.monotonic(), self.stats.steps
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
                 max_sim_s: float = 3600.0, seed: int = 0, world: World | None = None,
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
        self.world = world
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
                                    world=self.world, arm_feed=self.arm_feed_addr,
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

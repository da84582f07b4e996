"""XPLORER's 6-DoF body in MuJoCo: the vehicle PX4 flies over HIL (sim_bridge/px4/hil.py).

The model (:func:`build_quad_xml`) is the lock-step model's vehicle (sim_bridge/physics.py)
set free: the same arms (vertical hinges with the 1.3077 Nm/rad springs, damping and
+-30 deg stops, their mass at the guard centres, the guards as cylinders), the same
obstacle geoms and guard/obstacle contact, on a free joint under gravity, with a floor:

- World: MuJoCo's, ENU with z up, the world file's coordinates; the floor is the plane
  z = 0 and every obstacle stands on it, ``PhysicsConfig.obstacle_height_m`` tall.
- Vehicle: a free body (FLU) of the vehicle's mass less its arms', its inertia chosen so
  that the whole vehicle, arms at rest, has ``VehicleConfig.yaw_inertia_kg_m2`` about z
  and :attr:`QuadModel.roll_pitch_inertia_kg_m2` about x and y. Four skids under it touch
  only the floor (MuJoCo's own friction there); the guards, arms and body touch only the
  obstacles.
- Rotors: each rotor's thrust acts along the body's z at its guard centre, on the arm's
  body, so a bent arm moves its thrust; thrust is linear in the motor command with a
  first-order motor lag (:attr:`QuadModel.motor_tau_s`); the rotors' yaw moments
  (PX4's CA_ROTOR*_KM signs) act on the central body; a linear air drag at the centre of
  gravity.
- Guard/obstacle friction: as in the lock-step model, the contacts are frictionless and
  Coulomb friction is applied by hand (MuJoCo's own makes a sliding guard stick and slip),
  here with the free body's Jacobian at each contact point (``mj_jac``), regularised so
  that one step of it never reverses the sliding, one step late.

Frames out (:meth:`MujocoQuad.state`): PX4's, a local NED world whose origin is where the
vehicle started (on the floor) and an FRD body, as :class:`QuadState`; arm bends CCW seen
from above, in snamd's arm order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import mujoco
import numpy as np

from snamd.config import VehicleConfig
from snamd.frames import (
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
)
from snamd.vehicle import VehicleGeometry

from ..physics import (
    TrueContact,
    _f,
    _vec,
    arm_bodies_xml,
    body_mass_yaw_inertia,
    contact_defaults_xml,
    geom_roles,
    obstacle_geoms_xml,
)
from ..sim_config import PhysicsConfig
from ..worlds import World

G_M_S2 = 9.80665

# PX4's quadrotor-x rotor order (CA_ROTOR0..3: front right, rear left, front left, rear
# right) as snamd's arm indices (VehicleConfig.arm_azimuth_deg 45, 135, 225, 315 deg FLU:
# front left, rear left, rear right, front right), and PX4's yaw-moment signs (KM > 0:
# counter-clockwise seen from above, so its drag turns the body clockwise, nose right).
PX4_ROTOR_ARM = (3, 1, 0, 2)
PX4_ROTOR_KM = (0.05, 0.05, -0.05, -0.05)

# four skids under the body (FLU), the vehicle resting on them on the floor
SKID_XY_M = 0.06
SKID_Z_M = -0.08
SKID_RADIUS_M = 0.01
REST_Z_M = -SKID_Z_M + SKID_RADIUS_M       # the centre of gravity's height at rest


@dataclass(frozen=True)
class QuadModel:
    """XPLORER as PX4's vehicle: mass, inertia and arm geometry from snamd's
    :class:`~snamd.config.VehicleConfig`; the arms' mass, damping and stops and the
    guard/obstacle contact from :class:`sim_bridge.sim_config.PhysicsConfig` (the lock-step
    model's); a rotor at the centre of each propeller guard. Frames: rotor positions FRD."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    roll_pitch_inertia_kg_m2: float = 0.015     # the whole vehicle, arms at rest
    hover_u: float = 0.5                        # MPC_THR_HOVER
    motor_tau_s: float = 0.03
    drag_n_s_m: float = 0.25                    # linear air drag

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
    def inertia_kg_m2(self) -> tuple[float, float, float]:
        """The whole vehicle's about its centre of gravity (FRD axes), arms at rest."""
        return (self.roll_pitch_inertia_kg_m2, self.roll_pitch_inertia_kg_m2,
                float(self.vehicle.yaw_inertia_kg_m2))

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

    def rotor_xy_frd_m(self, bend_rad: np.ndarray | None = None) -> np.ndarray:
        """(4, 2) rotor positions (FRD x, y) in PX4's rotor order: the guard centres."""
        b = np.zeros(self.n_arms) if bend_rad is None else np.asarray(bend_rad, float)
        c = self.guard_centres_flu_m(b)[list(PX4_ROTOR_ARM)]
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
    """The vehicle as PX4's simulator reports it: local NED from the start, FRD body, the
    quaternion (w, x, y, z) from body FRD to NED."""

    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q_frd_to_ned: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    rates_frd_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    motor_u: np.ndarray = field(default_factory=lambda: np.zeros(4))
    acc_ned_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))   # last step's
    t_s: float = 0.0
    arm_bend_rad: np.ndarray = field(default_factory=lambda: np.zeros(4))   # snamd's order
    arm_rate_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(4))


def build_quad_xml(model: QuadModel, world: World | None) -> tuple[str, dict[str, int]]:
    """MJCF of the free vehicle in ``world`` (None: an empty floor) and the obstacle index
    of each obstacle geom; the vehicle at the world's start, resting on its skids."""
    veh, cfg = model.vehicle, model.physics
    m_body, i_yaw = body_mass_yaw_inertia(veh, cfg)
    rest = model.geometry.guard_centres_body_m()
    m_arm, ia = cfg.arm_mass_kg, cfg.arm_own_inertia_kg_m2
    i_roll = model.roll_pitch_inertia_kg_m2 - float((m_arm * rest[:, 1] ** 2 + ia).sum())
    i_pitch = model.roll_pitch_inertia_kg_m2 - float((m_arm * rest[:, 0] ** 2 + ia).sum())
    if min(i_roll, i_pitch) <= 0.0:
        raise ValueError(f"roll_pitch_inertia_kg_m2 {model.roll_pitch_inertia_kg_m2:g} is "
                         f"less than the arms alone carry")
    h = cfg.obstacle_height_m
    assets, obs, obstacle_of_geom = ([], [], {}) if world is None else \
        obstacle_geoms_xml(world, h / 2, h / 2)
    sx, sy = (0.0, 0.0) if world is None else world.start_xy_m
    yaw = math.pi / 2 if world is None else float(world.start_yaw_rad)  # None: north
    skids = "".join(
        f'<geom name="skid{k}" class="skid" type="sphere" size="{_f(SKID_RADIUS_M)}" '
        f'pos="{_vec(x * SKID_XY_M, y * SKID_XY_M, SKID_Z_M)}"/>'
        for k, (x, y) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))))
    xml = f"""<mujoco model="xplorer_6dof">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(cfg.dt_s)}" integrator="{cfg.integrator}" gravity="0 0 {_f(-G_M_S2)}">
    <flag multiccd="disable" nativeccd="disable"/>
  </option>
  <default>
    {contact_defaults_xml(cfg)}
    <default class="floor"><geom contype="2" conaffinity="0" condim="3"
        solref="0.02 1" solimp="0.9 0.95 0.001"/></default>
    <default class="skid"><geom contype="0" conaffinity="2" condim="3"
        solref="0.02 1" solimp="0.9 0.95 0.001"/></default>
  </default>
  <asset>
    {"".join(assets)}
  </asset>
  <worldbody>
    <geom name="floor" class="floor" type="plane" size="0 0 1"/>
    {"".join(obs)}
    <body name="vehicle" pos="{_vec(sx, sy, REST_Z_M)}" euler="0 0 {_f(yaw)}">
      <freejoint name="free"/>
      <inertial pos="0 0 0" mass="{_f(m_body)}" diaginertia="{_vec(i_roll, i_pitch, i_yaw)}"/>
      <geom name="body" class="vehicle" type="cylinder"
            size="{_vec(cfg.body_radius_m, cfg.guard_height_m)}"/>
      {skids}
      {arm_bodies_xml(veh, cfg)}
    </body>
  </worldbody>
</mujoco>
"""
    return xml, obstacle_of_geom


class MujocoQuad:
    """The 6-DoF vehicle stepping in MuJoCo; :meth:`step` advances one physics step
    (``PhysicsConfig.dt_s``) on a motor command, :meth:`state` reads it in PX4's frames."""

    def __init__(self, model: QuadModel | None = None, world: World | None = None):
        self.quad = model or QuadModel()
        self.world = world
        self.xml, obstacle_of_geom = build_quad_xml(self.quad, world)
        m = self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(m)
        n = self.quad.n_arms
        self.dt_s = float(m.opt.timestep)
        self._body = m.body("vehicle").id
        self._arm_body = [m.body(f"arm{i}").id for i in range(n)]
        self._rotor_body = [self._arm_body[a] for a in PX4_ROTOR_ARM]
        self._km = np.asarray(PX4_ROTOR_KM)
        # geom id -> the vehicle part (arm index, -1 body, -2 none) / the obstacle (-1 none)
        self._part, self._obstacle = geom_roles(m, obstacle_of_geom)
        self._mu = float(self.quad.physics.wall_friction)
        self._jacp = np.zeros((3, m.nv))
        self._minv_jt = np.zeros((1, m.nv))
        self._qfrc_friction = np.zeros(m.nv)
        self.motor_u = np.zeros(4)
        self.contacts: tuple[TrueContact, ...] = ()
        mujoco.mj_forward(m, self.data)
        self._origin_enu = self.data.qpos[0:3].copy()     # PX4's local origin

    # ------------------------------------------------------------------ state
    def state(self) -> QuadState:
        d, n = self.data, self.quad.n_arms
        qp, qv = d.qpos, d.qvel
        return QuadState(
            pos_ned_m=enu_to_ned(qp[0:3] - self._origin_enu),
            vel_ned_m_s=enu_to_ned(qv[0:3]),                   # a free joint's: world
            q_frd_to_ned=_w_positive(quat_enu_flu_to_ned_frd(qp[3:7])),
            rates_frd_rad_s=flu_to_frd(qv[3:6]),               # a free joint's: body
            motor_u=self.motor_u.copy(),
            acc_ned_m_s2=enu_to_ned(d.qacc[0:3]),
            t_s=float(d.time),
            arm_bend_rad=qp[7:7 + n].copy(),
            arm_rate_rad_s=qv[6:6 + n].copy())

    def set_state(self, s: QuadState) -> None:
        """Put the vehicle in ``s`` (a test's starting point); the friction forgotten."""
        d, n = self.data, self.quad.n_arms
        d.qpos[0:3] = self._origin_enu + ned_to_enu(s.pos_ned_m)
        d.qpos[3:7] = quat_ned_frd_to_enu_flu(s.q_frd_to_ned)
        d.qvel[0:3] = ned_to_enu(s.vel_ned_m_s)
        d.qvel[3:6] = frd_to_flu(s.rates_frd_rad_s)
        d.qpos[7:7 + n] = s.arm_bend_rad
        d.qvel[6:6 + n] = s.arm_rate_rad_s
        d.time = s.t_s
        self.motor_u = np.asarray(s.motor_u, float).copy()
        self._qfrc_friction[:] = 0.0
        mujoco.mj_forward(self.model, d)

    # ------------------------------------------------------------------ step
    def step(self, u_cmd: np.ndarray, push_ned_n: np.ndarray | None = None,
             moment_frd_nm: np.ndarray | None = None) -> None:
        """One physics step on the motor commands (0..1, PX4's rotor order).
        ``push_ned_n``: any other force on the centre of gravity (NED; a test's push);
        ``moment_frd_nm``: any other moment on the body (FRD; a knock that tilts it)."""
        q = self.quad
        m, d = self.model, self.data
        u_cmd = np.clip(np.asarray(u_cmd, float), 0.0, 1.0)
        self.motor_u = self.motor_u + (u_cmd - self.motor_u) * min(1.0, self.dt_s / q.motor_tau_s)
        thrust = q.thrust_max_n * self.motor_u
        r = d.xmat[self._body].reshape(3, 3)                  # body FLU -> world ENU
        x = d.xfrc_applied
        x[:] = 0.0
        for b, t in zip(self._rotor_body, thrust, strict=True):
            x[b, 0:3] = t * r[:, 2]                              # at the guard centre
        yaw_up = -float(self._km @ thrust)                      # KM > 0: nose right
        moment_flu = np.array([0.0, 0.0, yaw_up])
        if moment_frd_nm is not None:
            moment_flu = moment_flu + frd_to_flu(moment_frd_nm)
        force = -q.drag_n_s_m * d.qvel[0:3]
        if push_ned_n is not None:
            force = force + ned_to_enu(push_ned_n)
        x[self._body, 0:3] = force
        x[self._body, 3:6] = r @ moment_flu
        d.qfrc_applied[:] = self._qfrc_friction
        mujoco.mj_step(m, d)
        self._update_contacts()

    def _update_contacts(self) -> None:
        """This step's guard/obstacle contacts (:attr:`contacts`, world ENU) and the
        friction they exert during the next step."""
        d = self.data
        self._qfrc_friction[:] = 0.0
        if d.ncon == 0:
            self.contacts = ()
            return
        # MuJoCo's points per (vehicle geom, obstacle geom) pair, merged (a cylinder on a
        # face may give two, top and bottom rim): normal force, its vector, weighted point
        pairs: dict[tuple[int, int], list] = {}
        for c in range(d.ncon):
            con = d.contact[c]
            g1, g2 = int(con.geom[0]), int(con.geom[1])
            if self._part[g1] > -2 and self._obstacle[g2] >= 0:
                gv, go, sign = g1, g2, -1.0          # the normal points from geom1 to geom2
            elif self._part[g2] > -2 and self._obstacle[g1] >= 0:
                gv, go, sign = g2, g1, 1.0
            else:                                    # the skids on the floor
                continue
            if con.efc_address < 0:
                continue
            fn = float(d.efc_force[con.efc_address])
            if fn <= 0.0:
                continue
            e = pairs.setdefault((gv, go), [0.0, np.zeros(3), np.zeros(3)])
            e[0] += fn
            e[1] += fn * sign * con.frame[0:3]
            e[2] += fn * con.pos
        out = []
        for (gv, go), (fn, fvec, pw) in pairs.items():
            point = pw / fn
            f = fvec.copy()                                    # the normal force
            part = int(self._part[gv])
            if self._mu > 0.0:
                f += self._friction(gv, point, fn, fvec / max(np.linalg.norm(fvec), 1e-12))
            out.append(TrueContact(part, point[0:2].copy(), f[0:2].copy(),
                                   int(self._obstacle[go])))
        self.contacts = tuple(out)

    def _friction(self, geom: int, point: np.ndarray, fn: float, normal: np.ndarray
                  ) -> np.ndarray:
        """Coulomb friction at ``point`` on the body of ``geom`` against its sliding
        (world ENU), added to the next step's generalized forces; linear below a speed
        ``v_eps``, the larger of ``friction_v_eps_m_s`` and what one step of full friction
        would cancel on the effective mass there (t J M^-1 J^T t along the sliding)."""
        m, d = self.model, self.data
        body = int(m.geom_bodyid[geom])
        mujoco.mj_jac(m, d, self._jacp, None, point, body)
        v = self._jacp @ d.qvel
        vt = v - float(v @ normal) * normal
        speed = float(np.linalg.norm(vt))
        if speed <= 1e-9:
            return np.zeros(3)
        t = vt / speed
        jt = self._jacp.T @ t
        mujoco.mj_solveM(m, d, self._minv_jt, jt.reshape(1, -1))
        inv_m = float(jt @ self._minv_jt[0])
        v_eps = max(self.quad.physics.friction_v_eps_m_s, self._mu * fn * self.dt_s * inv_m)
        ff = -self._mu * fn * min(1.0, speed / v_eps)
        self._qfrc_friction += ff * jt
        return ff * t



def _w_positive(q: np.ndarray) -> np.ndarray:
    """The same rotation with w >= 0 (q and -q are one attitude)."""
    return -q if q[0] < 0.0 else q

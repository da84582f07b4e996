"""Planar XPLORER in MuJoCo: a rigid body on x/y slides and a yaw hinge, four spring arms.

The vehicle flies at a fixed height (``PhysicsConfig.body_z_m``); only the horizontal
motion and the yaw are degrees of freedom, gravity is off (the autopilot's vertical thrust
cancels it on the real vehicle). Each arm is a body on a vertical hinge at
``VehicleConfig.arm_hinge_radius_m`` from the centre of gravity with a torsional spring
(``arm_stiffness_nm_rad``, rest angle 0), damping, and a hard stop at
``+-arm_range_deg`` (a joint limit). Its contact geometry is the propeller guard, a
vertical cylinder of ``guard_radius_m`` centred ``arm_lever_m`` from the hinge, plus a
thin capsule for the arm itself; the central body is a short cylinder. The arm's mass
(motor + guard) is lumped at the guard centre; the main body carries the rest of
``mass_kg`` and whatever yaw inertia remains of ``yaw_inertia_kg_m2`` (the whole
vehicle's, arms at rest).

Contacts and friction
---------------------
MuJoCo's own friction (condim 3) makes a sliding guard stick and slip at ~100 Hz (per-step
normal force +-1-2 N). Here every contact is frictionless (condim 1; measured: the
per-step normal force while sliding at 0.1 m/s with a 1.25 N push varies by < 0.001 N),
and Coulomb friction ``mu * N`` is applied by this module at each contact point as a
generalized force ``J^T f``, opposite to the sliding velocity of the vehicle's material
point there (the touching body's velocity at its hinge - what ``mj_objectVelocity`` with
``mjOBJ_XBODY`` gives - plus omega x r, computed from ``qvel`` with the planar
kinematics, so it includes arm swing and yaw). It is regularised below a speed ``v_eps``,
the larger of ``PhysicsConfig.friction_v_eps_m_s`` and the speed one step of full
friction would cancel (``mu N dt / m_eff``, with the true effective mass
``1 / (t J M^-1 J^T t)`` at the point along the sliding direction), so the explicit
friction can never reverse the sliding within a step (no chatter, no instability); there
is no stiction, a tangential load below ``mu N`` creeps at ``< v_eps``. Friction uses the
normal forces of the step just computed and acts during the next one (one step lag).
Guard/obstacle contacts use solref (5 ms, 1) and solimp (0.95, 0.99, 1 mm): ~10 um of
penetration at 1.25 N, ~2 mm in a 1 m/s head-on impact; dt 0.5-5 ms with implicitfast is
stable (MuJoCo raises the time constant to 2 dt when dt > 2.5 ms).

Convex collisions go through libccd (``nativeccd`` off). MuJoCo's native CCD, its default
since 3.3, once returned a guard 24 mm inside a wall's 5 mm end cylinder in a single step
from a touch (cylinder-cylinder; 496 N on the guard, the vehicle kicked to 0.8 m/s and the
mission lost; lock-step corners, seed 0, MuJoCo 4.0.1); with libccd the same flight's
largest contact force was 38 N (a concave corner struck) and its loop closed.

Obstacles are static geoms on the world body, centred on the flight height:
a rectangle is one box; another convex polygon is one convex prism (a mesh); a
non-convex polygon is split into triangles (ear clipping), each a prism - the union has
exactly the polygon's outline (thin boxes per edge would poke out of acute corners). A
wall is one box per panel of its thickness centred on the centre line plus a vertical
cylinder of half the thickness at every vertex, so the solid is exactly what
:func:`sim_bridge.worlds.obstacle_surface_distance_m` measures (rounded ends and joints).
A circle is a cylinder. Only vehicle geoms collide with obstacles; vehicle parts never
collide with each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from snamd.config import VehicleConfig
from snamd.frames import wrap_2pi
from snamd.vehicle import VehicleGeometry

from .sim_config import PhysicsConfig
from .worlds import Circle, Polygon, Wall, World


@dataclass(frozen=True)
class TrueContact:
    """One vehicle part touching one obstacle (ground truth, never fed to the core).

    ``arm_index`` is the arm (0..3) whose guard or arm touches, -1 the central body.
    ``force_world_n`` is what the obstacle does to the vehicle, normal force plus friction.
    ``point_world_m`` is the contact point (normal-force weighted when MuJoCo reports
    several points for the pair). ``obstacle_index`` indexes ``World.obstacles``.
    """

    arm_index: int
    point_world_m: np.ndarray
    force_world_n: np.ndarray
    obstacle_index: int = -1


@dataclass(frozen=True)
class TrueState:
    t_s: float
    pos_xy_m: np.ndarray          # (2,) world, CG
    vel_xy_m_s: np.ndarray        # (2,) world
    yaw_rad: float                # wrapped to [0, 2 pi)
    yaw_rate_rad_s: float
    arm_bend_rad: np.ndarray      # (n_arms,) relative to the body, CCW positive, rest 0
    contacts: tuple[TrueContact, ...]
    # (2,) world: the body's acceleration over the last step (what its accelerometer
    # feels; the guards' contact forces reach it through the arm springs)
    acc_xy_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(2))


# --------------------------------------------------------------------------- model


def _f(x: float) -> str:
    return f"{float(x):.12g}"


def _vec(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _cross2(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _clean_polygon(vs: tuple[tuple[float, float], ...]) -> list[tuple[float, float]]:
    """Drop collinear vertices (they make degenerate prisms)."""
    pts = list(vs)
    changed = True
    while changed and len(pts) > 3:
        changed = False
        n = len(pts)
        for i in range(n):
            a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
            scale = math.dist(a, b) * math.dist(b, c)
            if abs(_cross2(a, b, c)) <= 1e-10 * max(scale, 1e-300):
                del pts[i]
                changed = True
                break
    return pts


def _is_convex(pts: list[tuple[float, float]]) -> bool:
    n = len(pts)
    return all(_cross2(pts[i - 1], pts[i], pts[(i + 1) % n]) > 0 for i in range(n))


def _rectangle(pts: list[tuple[float, float]]) -> tuple[float, float, float, float, float] | None:
    """(cx, cy, half_a, half_b, angle) when the CCW polygon is a rectangle."""
    if len(pts) != 4:
        return None
    p = [np.asarray(v, float) for v in pts]
    e = [p[(i + 1) % 4] - p[i] for i in range(4)]
    for i in range(4):
        j = (i + 1) % 4
        if abs(float(e[i] @ e[j])) > 1e-9 * float(np.linalg.norm(e[i]) * np.linalg.norm(e[j])):
            return None
    c = sum(p) / 4.0
    return (float(c[0]), float(c[1]), float(np.linalg.norm(e[0])) / 2,
            float(np.linalg.norm(e[1])) / 2, math.atan2(e[0][1], e[0][0]))


def _ear_clip(pts: list[tuple[float, float]]) -> list[tuple[tuple[float, float], ...]]:
    """Triangulate a simple CCW polygon."""
    idx = list(range(len(pts)))
    tris: list[tuple[tuple[float, float], ...]] = []

    def inside(p, a, b, c) -> bool:
        return _cross2(a, b, p) >= 0 and _cross2(b, c, p) >= 0 and _cross2(c, a, p) >= 0

    guard = 0
    while len(idx) > 3 and guard < 10000:
        guard += 1
        n = len(idx)
        for k in range(n):
            ia, ib, ic = idx[k - 1], idx[k], idx[(k + 1) % n]
            a, b, c = pts[ia], pts[ib], pts[ic]
            if _cross2(a, b, c) <= 0:
                continue
            if any(inside(pts[j], a, b, c) for j in idx if j not in (ia, ib, ic)):
                continue
            tris.append((a, b, c))
            del idx[k]
            break
        else:  # pragma: no cover - a simple polygon always has an ear
            raise ValueError("polygon triangulation failed (is it simple?)")
    tris.append(tuple(pts[j] for j in idx))
    return tris


@dataclass
class _ModelInfo:
    xml: str
    obstacle_of_geom: dict[str, int]


def body_mass_yaw_inertia(vehicle: VehicleConfig, cfg: PhysicsConfig) -> tuple[float, float]:
    """The central body's mass and yaw inertia about the centre of gravity: the vehicle's
    less what the arms carry (their mass at the guard centres, ``physics.arm_mass_kg``).
    ValueError naming the key when the arms would leave too little."""
    n_arms = len(vehicle.arm_azimuth_deg)
    m_arm = cfg.arm_mass_kg
    m_body = vehicle.mass_kg - n_arms * m_arm
    if m_body < 0.2 * vehicle.mass_kg:
        raise ValueError(f"physics.arm_mass_kg: {n_arms} arms of {m_arm:g} kg leave "
                         f"{m_body:g} kg of {vehicle.mass_kg:g} kg for the body")
    r_guard = vehicle.arm_hinge_radius_m + vehicle.arm_lever_m
    i_arms = n_arms * (m_arm * r_guard ** 2 + cfg.arm_own_inertia_kg_m2)
    i_body = vehicle.yaw_inertia_kg_m2 - i_arms
    if i_body < 0.02 * vehicle.yaw_inertia_kg_m2:
        raise ValueError(f"vehicle.yaw_inertia_kg_m2: {vehicle.yaw_inertia_kg_m2:g} is less "
                         f"than the arms alone carry ({i_arms:g} kg m^2 with "
                         f"physics.arm_mass_kg {m_arm:g})")
    return float(m_body), float(i_body)


def contact_defaults_xml(cfg: PhysicsConfig) -> str:
    """MJCF defaults: frictionless guard/obstacle contacts (friction is applied by hand,
    see the module's docs), obstacles colliding only with vehicle geoms."""
    solref = _vec(cfg.contact_timeconst_s, cfg.contact_dampratio)
    solimp = _vec(cfg.contact_solimp_d0, cfg.contact_solimp_d1, cfg.contact_solimp_width_m)
    return f"""<geom condim="1" solref="{solref}" solimp="{solimp}" margin="0" gap="0"/>
    <default class="obstacle"><geom contype="1" conaffinity="0"/></default>
    <default class="vehicle"><geom contype="0" conaffinity="1"/></default>"""


def obstacle_geoms_xml(world: World, z_m: float, half_height_m: float
                       ) -> tuple[list[str], list[str], dict[str, int]]:
    """The world's obstacles as MJCF: (mesh assets, geoms of class "obstacle", obstacle
    index per geom name), each solid centred at height ``z_m`` and ``2 half_height_m``
    tall (the planar model here and the 6-DoF one of sim_bridge/px4/mujoco_body.py)."""
    h2 = half_height_m
    z = z_m
    assets: list[str] = []
    obs: list[str] = []
    obstacle_of_geom: dict[str, int] = {}

    def add(k: int, j: int, body: str) -> None:
        name = f"obs{k}_{j}"
        obstacle_of_geom[name] = k
        obs.append(f'<geom name="{name}" class="obstacle" {body}/>')

    for k, ob in enumerate(world.obstacles):
        if isinstance(ob, Polygon):
            pts = _clean_polygon(ob.vertices_m)
            rect = _rectangle(pts)
            if rect is not None:
                cx, cy, ha, hb, ang = rect
                add(k, 0, f'type="box" size="{_vec(ha, hb, h2)}" pos="{_vec(cx, cy, z)}" '
                          f'euler="0 0 {_f(ang)}"')
                continue
            pieces = [tuple(pts)] if _is_convex(pts) else _ear_clip(pts)
            for j, piece in enumerate(pieces):
                mesh = f"mesh{k}_{j}"
                verts = " ".join(_vec(x, y, zz) for zz in (-h2, h2) for (x, y) in piece)
                assets.append(f'<mesh name="{mesh}" vertex="{verts}"/>')
                add(k, j, f'type="mesh" mesh="{mesh}" pos="{_vec(0, 0, z)}"')
        elif isinstance(ob, Wall):
            th = ob.thickness_m
            j = 0
            for a, b in ob.centre_segments():
                c = (a + b) / 2
                d = b - a
                add(k, j, f'type="box" size="{_vec(np.linalg.norm(d) / 2, th / 2, h2)}" '
                          f'pos="{_vec(c[0], c[1], z)}" euler="0 0 {_f(math.atan2(d[1], d[0]))}"')
                j += 1
            for p in ob.points_m:
                add(k, j, f'type="cylinder" size="{_vec(th / 2, h2)}" pos="{_vec(p[0], p[1], z)}"')
                j += 1
        elif isinstance(ob, Circle):
            add(k, 0, f'type="cylinder" size="{_vec(ob.radius_m, h2)}" '
                      f'pos="{_vec(ob.center_m[0], ob.center_m[1], z)}"')
        else:  # pragma: no cover
            raise TypeError(f"unknown obstacle {ob!r}")

    return assets, obs, obstacle_of_geom


def arm_bodies_xml(vehicle: VehicleConfig, cfg: PhysicsConfig) -> str:
    """The arms as MJCF bodies of the vehicle's body (FLU): each on a vertical hinge with
    its spring, damping and stops, its mass at the guard centre, the guard a cylinder of
    class "vehicle" and the arm a capsule (the planar model and the 6-DoF one)."""
    lim = math.radians(vehicle.arm_range_deg)
    R, L = vehicle.guard_radius_m, vehicle.arm_lever_m
    m_arm = cfg.arm_mass_kg
    arms: list[str] = []
    for i, az_deg in enumerate(vehicle.arm_azimuth_deg):
        az = math.radians(az_deg)
        rh = vehicle.arm_hinge_radius_m
        hx, hy = rh * math.cos(az), rh * math.sin(az)
        cap = ""
        if L - R > 1e-6:
            cap = (f'<geom name="armcap{i}" class="vehicle" type="capsule" '
                   f'size="{_f(cfg.arm_capsule_radius_m)}" fromto="0 0 0 {_f(L - R)} 0 0"/>')
        ia = cfg.arm_own_inertia_kg_m2
        arms.append(f"""
      <body name="arm{i}" pos="{_vec(hx, hy, 0)}" euler="0 0 {_f(az)}">
        <joint name="hinge{i}" type="hinge" axis="0 0 1"
               stiffness="{_f(vehicle.arm_stiffness_nm_rad)}" springref="0"
               damping="{_f(cfg.arm_damping_nm_s_rad)}" limited="true"
               range="{_vec(-lim, lim)}" solreflimit="{_vec(cfg.limit_timeconst_s, 1.0)}"/>
        <inertial pos="{_vec(L, 0, 0)}" mass="{_f(m_arm)}" diaginertia="{_vec(ia, ia, ia)}"/>
        <geom name="guard{i}" class="vehicle" type="cylinder"
              size="{_vec(R, cfg.guard_height_m / 2)}" pos="{_vec(L, 0, 0)}"/>
        {cap}
      </body>""")
    return "".join(arms)


def build_model_xml(world: World, vehicle: VehicleConfig, cfg: PhysicsConfig) -> _ModelInfo:
    """MJCF for the vehicle in this world (exposed for inspection and tests)."""
    m_body, i_body = body_mass_yaw_inertia(vehicle, cfg)
    z = cfg.body_z_m
    h2 = cfg.obstacle_height_m / 2

    assets, obs, obstacle_of_geom = obstacle_geoms_xml(world, z, h2)

    arms = arm_bodies_xml(vehicle, cfg)
    i_xy = max(i_body, 1e-6)
    xml = f"""<mujoco model="xplorer_planar">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(cfg.dt_s)}" integrator="{cfg.integrator}" gravity="0 0 0">
    <flag gravity="disable" multiccd="disable" nativeccd="disable"/>
  </option>
  <default>
    {contact_defaults_xml(cfg)}
  </default>
  <asset>
    {"".join(assets)}
  </asset>
  <worldbody>
    {"".join(obs)}
    <body name="vehicle" pos="{_vec(0, 0, z)}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{_f(m_body)}" diaginertia="{_vec(i_xy, i_xy, i_body)}"/>
      <geom name="body" class="vehicle" type="cylinder"
            size="{_vec(cfg.body_radius_m, cfg.guard_height_m)}"/>
      {arms}
    </body>
  </worldbody>
</mujoco>
"""
    return _ModelInfo(xml, obstacle_of_geom)


def geom_roles(model: mujoco.MjModel, obstacle_of_geom: dict[str, int]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per geom id: the vehicle part it is (arm index, -1 the central body, -2 not the
    vehicle's) and the obstacle it belongs to (index into ``World.obstacles``, -1 none),
    from the names :func:`arm_bodies_xml` and :func:`obstacle_geoms_xml` give."""
    part = np.full(model.ngeom, -2, dtype=int)
    obstacle = np.full(model.ngeom, -1, dtype=int)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name == "body":
            part[g] = -1
        elif name.startswith("guard"):
            part[g] = int(name[len("guard"):])
        elif name.startswith("armcap"):
            part[g] = int(name[len("armcap"):])
        elif name in obstacle_of_geom:
            obstacle[g] = obstacle_of_geom[name]
    return part, obstacle


# --------------------------------------------------------------------------- simulator


class XplorerSim:
    """Deterministic planar simulation; ``step`` advances one physics step."""

    def __init__(self, world: World, vehicle: VehicleConfig, cfg: PhysicsConfig):
        self.world = world
        self.vehicle = vehicle
        self.cfg = cfg
        info = build_model_xml(world, vehicle, cfg)
        self.xml = info.xml
        self.model = mujoco.MjModel.from_xml_string(info.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.n_arms = len(vehicle.arm_azimuth_deg)
        self._geometry = VehicleGeometry(vehicle)
        self.dt_s = float(m.opt.timestep)
        self.mass_kg = float(vehicle.mass_kg)
        self._mu = float(cfg.wall_friction)
        self._nv = m.nv
        self._part_of_geom, self._obstacle_of_geom = geom_roles(m, info.obstacle_of_geom)
        self._is_vehicle_list = (self._part_of_geom > -2).tolist()
        self._part_list = self._part_of_geom.tolist()
        self._obstacle_list = self._obstacle_of_geom.tolist()
        self._vehicle_body = m.body("vehicle").id
        self._arm_body = [m.body(f"arm{i}").id for i in range(self.n_arms)]
        self._eye = np.eye(m.nv)
        self._minv = np.zeros((m.nv, m.nv))
        self._qfrc_friction = np.zeros(m.nv)
        self._contacts_raw: list[tuple] = []
        self._contacts: tuple[TrueContact, ...] | None = ()
        self._total = (0.0, 0.0)
        self.reset()

    # ------------------------------------------------------------------ control
    def reset(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[0], d.qpos[1] = self.world.start_xy_m
        d.qpos[2] = self.world.start_yaw_rad
        mujoco.mj_forward(m, d)
        self._qfrc_friction[:] = 0.0
        self._contacts_raw = []
        self._contacts = ()
        self._total = (0.0, 0.0)

    def step(self, force_world_n, torque_z_nm: float) -> None:
        """One physics step with a planar force at the CG and a yaw torque on the body.

        The force stands for the horizontal part of the tilted thrust. Applied at the CG
        it drags the arms' masses through their hinges, so they bend with every
        acceleration (0.5 deg per m/s^2 for XPLORER); a quadrotor's rotors sit on its
        arms, and its arms feel only the external force's share (the 6-DoF model,
        sim_bridge/px4/mujoco_body.py). Spreading the force by mass here, with the core
        taking the share out through the odometry residual, cost the world suite 21 of
        244 successes (first contacts read with the wrong normal): kept as it is."""
        d = self.data
        q = d.qfrc_applied
        q[:] = self._qfrc_friction
        # x/y slides along the world axes and the yaw hinge at the CG: a force at the CG
        # and a torque about z are exactly these generalized forces.
        q[0] += float(force_world_n[0])
        q[1] += float(force_world_n[1])
        q[2] += float(torque_z_nm)
        mujoco.mj_step(self.model, d)
        self._update_contacts()

    def _update_contacts(self) -> None:
        """Collect this step's contacts and compute the friction for the next step.

        Pure-Python floats on purpose: per contact this is a handful of operations, and
        numpy's per-call overhead would dominate the physics step.
        """
        d = self.data
        ncon = d.ncon
        if ncon == 0:
            if self._contacts_raw:
                self._contacts_raw = []
                self._contacts = ()
                self._total = (0.0, 0.0)
                self._qfrc_friction[:] = 0.0
            return
        con = d.contact
        geoms = con.geom.tolist()
        efc = con.efc_address.tolist()
        frames = con.frame.tolist()
        poss = con.pos.tolist()
        efc_force = d.efc_force.tolist()
        is_vehicle = self._is_vehicle_list
        # merge MuJoCo's points per (vehicle geom, obstacle geom) pair (a cylinder on a
        # face may give two, top and bottom rim, at the same x, y)
        pairs: dict[tuple[int, int], list[float]] = {}
        for c in range(ncon):
            g1, g2 = geoms[c]
            if is_vehicle[g1]:
                gv, go, sign = g1, g2, -1.0    # the normal points from geom1 to geom2
            elif is_vehicle[g2]:
                gv, go, sign = g2, g1, 1.0
            else:  # pragma: no cover - obstacles never collide with each other
                continue
            adr = efc[c]
            if adr < 0:
                continue
            fn = efc_force[adr]
            if fn <= 0.0:
                continue
            fr, ps = frames[c], poss[c]
            e = pairs.get((gv, go))
            if e is None:
                pairs[(gv, go)] = [fn, fn * sign * fr[0], fn * sign * fr[1],
                                   fn * ps[0], fn * ps[1]]
            else:
                e[0] += fn
                e[1] += fn * sign * fr[0]
                e[2] += fn * sign * fr[1]
                e[3] += fn * ps[0]
                e[4] += fn * ps[1]
        nv = self._nv
        qfrc = [0.0] * nv
        by_key: dict[tuple[int, int], list[float]] = {}
        if pairs:
            mu = self._mu
            friction = mu > 0.0
            if friction:
                qv = d.qvel.tolist()
                xpos = d.xpos.tolist()
                mujoco.mj_solveM(self.model, d, self._minv, self._eye)
                minv = self._minv.tolist()
                cg = xpos[self._vehicle_body]
                dt = self.dt_s
                v_min = self.cfg.friction_v_eps_m_s
            for (gv, go), (fn, fnx, fny, pwx, pwy) in pairs.items():
                px, py = pwx / fn, pwy / fn
                nn = math.hypot(fnx, fny)
                if nn <= 0.0:
                    continue
                nx, ny = fnx / nn, fny / nn
                fx, fy = fn * nx, fn * ny     # normal force on the vehicle
                part = self._part_list[gv]
                if friction:
                    # velocity of the vehicle's material point at the contact; every
                    # joint is a world-axis slide or a z hinge, so planar kinematics:
                    # J = [1, 0, -ry, arm: -ay] (x row), [0, 1, rx, arm: ax] (y row)
                    rx, ry = px - cg[0], py - cg[1]
                    vpx, vpy = qv[0] - qv[2] * ry, qv[1] + qv[2] * rx
                    if part >= 0:
                        h = xpos[self._arm_body[part]]
                        ax, ay = px - h[0], py - h[1]
                        vpx -= qv[3 + part] * ay
                        vpy += qv[3 + part] * ax
                    vn = vpx * nx + vpy * ny
                    vtx, vty = vpx - vn * nx, vpy - vn * ny
                    speed = math.hypot(vtx, vty)
                    if speed > 1e-9:
                        tx, ty = vtx / speed, vty / speed
                        # generalized direction of a unit force along t at the point,
                        # J^T t = (tx, ty, jr, [arm: ja]); effective inverse mass t J M^-1 J^T t
                        jr = ty * rx - tx * ry
                        m0, m1, m2 = minv[0], minv[1], minv[2]
                        inv_m = (tx * (tx * m0[0] + ty * m0[1] + jr * m0[2])
                                 + ty * (tx * m1[0] + ty * m1[1] + jr * m1[2])
                                 + jr * (tx * m2[0] + ty * m2[1] + jr * m2[2]))
                        if part >= 0:
                            k = 3 + part
                            ja = ty * ax - tx * ay
                            mk = minv[k]
                            inv_m += ja * (2.0 * (tx * mk[0] + ty * mk[1] + jr * mk[2])
                                           + ja * mk[k])
                        # never let one step of friction reverse the sliding
                        v_eps = max(v_min, mu * fn * dt * inv_m)
                        ff = -mu * fn * (speed / v_eps if speed < v_eps else 1.0)
                        qfrc[0] += ff * tx
                        qfrc[1] += ff * ty
                        qfrc[2] += ff * jr
                        if part >= 0:
                            qfrc[3 + part] += ff * ja
                        fx += ff * tx
                        fy += ff * ty
                key = (part, self._obstacle_list[go])
                e = by_key.get(key)
                if e is None:
                    by_key[key] = [fx, fy, pwx, pwy, fn]
                else:
                    e[0] += fx
                    e[1] += fy
                    e[2] += pwx
                    e[3] += pwy
                    e[4] += fn
        self._qfrc_friction[:] = qfrc
        raw = []
        sx = sy = 0.0
        for (part, obi), (fx, fy, pwx, pwy, fn) in by_key.items():
            raw.append((part, pwx / fn, pwy / fn, fx, fy, obi))
            sx += fx
            sy += fy
        self._contacts_raw = raw
        self._contacts = None          # built on demand
        self._total = (sx, sy)

    def contacts(self) -> tuple[TrueContact, ...]:
        """The contacts after the last step (cached)."""
        if self._contacts is None:
            self._contacts = tuple(
                TrueContact(part, np.array([px, py]), np.array([fx, fy]), obi)
                for part, px, py, fx, fy, obi in self._contacts_raw)
        return self._contacts

    # ------------------------------------------------------------------ readout
    @property
    def t_s(self) -> float:
        return float(self.data.time)

    def state(self) -> TrueState:
        d = self.data
        qp, qv = d.qpos, d.qvel
        return TrueState(
            t_s=float(d.time),
            pos_xy_m=qp[0:2].copy(),
            vel_xy_m_s=qv[0:2].copy(),
            yaw_rad=wrap_2pi(float(qp[2])),
            yaw_rate_rad_s=float(qv[2]),
            arm_bend_rad=qp[3:3 + self.n_arms].copy(),
            contacts=self.contacts(),
            acc_xy_m_s2=d.qacc[0:2].copy(),
        )

    def total_contact_force_world_n(self) -> np.ndarray:
        """Sum of all obstacle forces on the vehicle (normal + friction), world frame."""
        return np.array(self._total)

    def guard_centres_world_m(self) -> np.ndarray:
        """(n_arms, 2) true guard centres now (for plots, metrics and tests)."""
        qp = self.data.qpos
        c, s = math.cos(qp[2]), math.sin(qp[2])
        body = self._geometry.guard_centres_body_m(qp[3:3 + self.n_arms])
        return qp[0:2] + body @ np.array([[c, s], [-s, c]])

"""The configuration schema: typed, validated, frozen dataclasses (pure: no file I/O).

Every numeric field declares its allowed range in its metadata; an unknown key, a wrong
type or an out-of-range value raises :class:`ConfigError` whose message is one line naming
the dotted key and what is allowed. The core (frames, filters, wrench, control, fsm,
mapping) imports its config types from here; reading YAML files and the bundled profiles
is snamd/config.py's job, which re-exports every name of this module.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any


class ConfigError(ValueError):
    """A bad configuration value. ``str()`` is a single line naming the key."""


def _rng(lo: float, hi: float, doc: str = "") -> dict[str, Any]:
    return {"range": (lo, hi), "doc": doc}


def num(default: float, lo: float, hi: float, doc: str = "") -> Any:
    """A float field with an inclusive allowed range."""
    return field(default=default, metadata=_rng(lo, hi, doc))


def seq(default: tuple, lo: float, hi: float, n: int, doc: str = "") -> Any:
    """A fixed-length tuple of floats, each in [lo, hi]."""
    md = _rng(lo, hi, doc)
    md["len"] = n
    return field(default=default, metadata=md)


def choice(default: str, options: tuple[str, ...], doc: str = "") -> Any:
    return field(default=default, metadata={"choices": options, "doc": doc})


# --------------------------------------------------------------------------- schema


@dataclass(frozen=True)
class VehicleConfig:
    """Geometry and mass of the vehicle, shared by the core and the simulator.

    Body frame: x forward, y left, z up. Arms are numbered counter-clockwise from the
    front-left one; ``arm_azimuth_deg`` is each arm's direction in the body frame. An arm
    is a rigid lever from a vertical hinge at ``arm_hinge_radius_m`` from the centre of
    gravity to the centre of its circular propeller guard, ``arm_lever_m`` further out.
    The defaults are the thesis' XPLORER: X configuration, 0.43 m edge to edge
    ((0.034 + 0.15) * cos 45 deg + 0.085 = 0.215 m half width).
    """

    mass_kg: float = num(1.2, 0.1, 20.0, "take-off mass")
    yaw_inertia_kg_m2: float = num(0.012, 1e-4, 5.0, "moment of inertia about z")
    arm_azimuth_deg: tuple[float, ...] = seq((45.0, 135.0, 225.0, 315.0), 0.0, 360.0, 4)
    arm_hinge_radius_m: float = num(0.034, 0.0, 1.0, "CG to arm hinge")
    arm_lever_m: float = num(0.15, 0.01, 1.0, "hinge to guard centre (spring lever)")
    guard_radius_m: float = num(0.085, 0.01, 0.5, "propeller guard radius")
    arm_stiffness_nm_rad: float = num(1.3077, 0.01, 100.0, "torsional spring per arm")
    arm_range_deg: float = num(30.0, 1.0, 90.0, "mechanical stop, +-")
    arm_neutral_deg: tuple[float, ...] = seq((0.0, 0.0, 0.0, 0.0), -30.0, 30.0, 4,
                                             "calibrated rest angle of each arm")
    # an arm's own mass bends it: across the arm, the body's specific force loads the
    # guard's mass (snamd/wrench.py, arm_inertial_moment_nm); 0 ignores it
    arm_guard_mass_kg: float = num(0.08, 0.0, 2.0, "motor, propeller and guard per arm, "
                                   "lumped at the guard centre")
    bbox_half_m: float = num(0.21, 0.01, 2.0, "CG to bounding-box edge (BlockMapper)")
    has_arm_sensors: bool = True


@dataclass(frozen=True)
class ThresholdsConfig:
    """Table 1 of the thesis plus the contact-release hysteresis of its lab code."""

    yaw_rate_turn_rad_s: float = num(0.4, 0.01, 10.0, "psi_dot_0: enter Tactile Turning")
    turn_rate_rad_s: float = num(0.26, 0.01, 5.0, "psi_dot_c: commanded turning rate")
    f_contact_n: float = num(1.5, 0.05, 50.0, "f_0: contact detected")
    f_turn_contact_n: float = num(1.6, 0.05, 50.0, "f_psi0: turning ends in contact")
    d_step_m: float = num(0.25, 0.01, 2.0, "frontier distance")
    f_des_n: float = num(1.25, 0.0, 50.0, "force held on the obstacle")
    # Table 1's f_map is 1.51 N, above the 1.25 N held in contact, so the thesis only starts
    # mapping on force overshoots (profile thesis keeps it). snamd maps a contact held
    # lighter than f_des: 0.5 N, just above f_release, with the ContactMapper's per-guard
    # threshold (each guard's own arm force) against noise. At 1.0 N a concave corner's
    # new wall, its push built up over 1.3 s after the switch, went unmapped for ~0.16 m
    # next to every corner of a room (world suite: 290 -> 291 of 300, room-0017 94 -> 98 %).
    f_map_n: float = num(0.5, 0.0, 50.0, "mapping starts above")
    f_map_stop_n: float = num(0.195, 0.0, 50.0, "mapping stops when both components below")
    f_release_n: float = num(0.4, 0.0, 50.0, "contact lost below (hysteresis)")
    # Algorithm 2's text says about 180 deg (profile thesis keeps it). Round a thin wall's
    # end the far side is reached only at 180 deg less its thickness over the pivot radius,
    # and the body lags the commanded yaw: corners gave up there in 2 seeds of 10 (lock-step)
    turn_max_deg: float = num(210.0, 5.0, 360.0, "Tactile Turning gives up after")
    turn_min_deg: float = num(40.0, 0.0, 180.0, "pivoting on an edge ends in contact only after")
    contact_settle_s: float = num(1.0, 0.0, 10.0, "a loss of contact this soon is a bounce")
    contact_lost_s: float = num(0.1, 0.0, 5.0, "force below f_release this long = wall ended")


@dataclass(frozen=True)
class FilterConfig:
    """How raw wrench and yaw rate are conditioned before the state machine sees them."""

    wrench_filter: str = choice("none", ("moving_average", "none"),
                                "moving_average = thesis eq 3.4")
    moving_average_n: int = num(50, 1, 1000, "eq 3.4 window (samples)")
    yaw_rate_lowpass_a: float = num(0.1, 0.0, 0.999, "eq 3.6 pole a")


@dataclass(frozen=True)
class WrenchConfig:
    """External planar force estimation (see snamd/wrench.py for the physics)."""

    source: str = choice("fused", ("fused", "odometry", "arms"))
    residual: str = choice("velocity", ("velocity", "accelerometer"),
                           "the odometry term: velocity = differentiate the estimated "
                           "velocity (thesis); accelerometer = the autopilot's specific force "
                           "when its odometry carries one, else the velocity's difference")
    gravity_m_s2: float = num(9.80665, 9.0, 10.5)
    accel_lowpass_hz: float = num(8.0, 0.1, 50.0, "on the odometry term (either residual)")
    odom_sigma_n: float = num(0.35, 1e-3, 20.0, "odometry residual noise, per axis")
    arm_sigma_n: float = num(0.08, 1e-4, 20.0, "arm-spring force noise along its direction")
    arm_perp_sigma_n: float = num(0.8, 1e-4, 20.0, "arm-spring force across its direction")
    process_sigma_n_s: float = num(20.0, 1e-3, 1000.0, "random-walk rate of the force")
    arm_free_sigma_n: float = num(0.3, 1e-4, 20.0, "healthy, unbent arms: no force on guards")
    contact_friction: float = num(0.2, 0.0, 2.0, "expected guard/obstacle Coulomb coefficient "
                                  "(acrylic ~0.2); its moment is in the arm model")
    arm_deadband_deg: float = num(1.0, 0.0, 10.0, "bend below this is no contact")
    arm_timeout_s: float = num(0.2, 0.01, 5.0, "arm sample older than this is stale")


@dataclass(frozen=True)
class ControlConfig:
    """Admittances (eq 3.7, 3.9) and setpoint shaping."""

    yaw_adm_wn_rad_s: float = num(10.0, 0.1, 100.0, "critically damped, eq 3.7")
    yaw_adm_zeta: float = num(1.0, 0.1, 5.0)
    # eq 3.9. The lab's m = 1, d = k = 24.5 (thesis profile) settle in ~5 s and, against
    # PX4's soft position loop (about 2 N per metre of setpoint error: MPC_XY_P 0.95 x
    # MPC_XY_VEL_P_ACC 1.8 x 1.2 kg), leave the force to PX4's slow velocity integrator.
    # Ours: a soft spring so the offset grows to what PX4 needs, time constant ~0.7 s.
    contact_adm_m: float = num(0.5, 0.01, 100.0, "eq 3.9 M")
    contact_adm_d: float = num(3.0, 0.0, 1000.0, "eq 3.9 D")
    contact_adm_k: float = num(2.0, 0.0, 1000.0, "eq 3.9 K")
    contact_adm_max_m: float = num(0.25, 0.0, 1.0, "clamp of the admittance offset")
    force_feedforward: bool = True   # f_des as PX4 acceleration feed-forward (thesis: no)
    # axis normal, with arm sensors: the held yaw turns with a curved wall, keeping both
    # guards on it (snamd/fsm.py, _follow_curve). Opt-in: it holds the force round a curve
    # (pillar r = 0.5 m: RMS error 0.13 N, was 0.39 N) and the world suite gains (296/300,
    # was 291), but on the thesis' box 2 seeds of 10 map a corner 2 cm long (area 94.6 %,
    # 98.7 %) and slot_guard gives up on 1 of 10 (README, "Curves")
    follow_curves: bool = False
    advance: str = choice("carrot", ("carrot", "frontier"),
                          "frontier = thesis: setpoint d_step ahead; carrot = moves at a speed")
    turning_mode: str = choice("round", ("round", "hold"),
                               "hold = thesis: hold position and yaw; round = pivot on the wall")
    normal_mode: str = choice("axis", ("axis", "continuous"),
                              "axis = thesis: C_n one of the four body axes; continuous = "
                              "C_n at any angle, from the force, the body squared to it")
    explore_speed_m_s: float = num(0.2, 0.01, 3.0, "setpoint advance rate while exploring")
    traverse_speed_m_s: float = num(0.12, 0.01, 3.0, "setpoint advance rate along lambda")
    control_rate_hz: float = num(50.0, 1.0, 500.0)


@dataclass(frozen=True)
class ExploreConfig:
    """The ``explore`` mission (snamd/explore.py): the whole space inside ``bounds``.

    The bounds are virtual walls, turned at without contact: the mission never plans a
    vehicle centre outside them (keep them inside the daemon's geofence)."""

    bounds_min_enu_m: tuple[float, ...] = seq((-4.0, -4.0), -10000.0, 10000.0, 2,
                                              "the space's lower corner (x, y), world")
    bounds_max_enu_m: tuple[float, ...] = seq((4.0, 4.0), -10000.0, 10000.0, 2,
                                              "the space's upper corner (x, y), world")
    lane_spacing_m: float = num(0.4, 0.05, 5.0, "between sweep lanes; at most the guard "
                                "span across the lane, so nothing wider than it is missed")
    wall_margin_m: float = num(0.12, 0.0, 2.0, "lanes end this far inside the boundary loop "
                               "(vehicle centre), so a mapped wall is not touched again")
    clearance_m: float = num(0.1, 0.0, 2.0, "planned paths keep the vehicle's guards this far "
                             "from mapped points")
    plan_cell_m: float = num(0.1, 0.02, 1.0, "the planning grid's cell")
    speed_m_s: float = num(0.25, 0.02, 2.0, "transit and lane speed")
    circle_max_time_s: float = num(240.0, 10.0, 86400.0, "one circumnavigation, at least: "
                                   "large bounds get 1.2 x their perimeter at the traverse "
                                   "speed (the room's walls may be the first thing circled)")
    circle_overlap_m: float = num(0.5, 0.0, 5.0, "each circle's mission.loop_overlap_m: "
                                  "past its loop closure by this much, so the arc where it "
                                  "first touched (turning, not yet mapping) is mapped too")
    home_tolerance_m: float = num(0.1, 0.01, 2.0, "back at the start within this")
    normal_mode: str = choice("continuous", ("axis", "continuous"),
                              "the contact normal of the explore mission's circles (and its "
                              "mapper), in place of control.normal_mode: continuous circled "
                              "more of the generated rooms' obstacles (benchmarks/results/"
                              "explore_suite_*.md)")


@dataclass(frozen=True)
class MissionConfig:
    """What lies beyond the thesis: stuck recovery, loop closure, ending."""

    recover_enabled: bool = True
    stuck_time_s: float = num(4.0, 0.2, 600.0, "no progress along lambda in contact")
    stuck_progress_m: float = num(0.05, 0.001, 5.0, "progress that counts")
    recover_backoff_m: float = num(0.25, 0.0, 3.0, "back away from the contact")
    recover_skip_m: float = num(0.45, 0.0, 5.0, "then move along lambda past the trap")
    recover_max_attempts: int = num(3, 0, 100)
    loop_closure_enabled: bool = True
    loop_tolerance_m: float = num(0.12, 0.01, 5.0)
    loop_start_path_m: float = num(1.0, 0.0, 100.0, "loop closure: back within "
                                   "loop_tolerance_m of the path flown in contact over its "
                                   "first this many metres (0: of the first contact point "
                                   "alone)")
    loop_min_travel_m: float = num(2.0, 0.1, 1000.0)
    loop_min_extent_m: float = num(0.5, 0.0, 1000.0, "loop closure also needs the vehicle to "
                                   "have been this far from the first contact")
    loop_min_turn_deg: float = num(200.0, 0.0, 720.0, "loop closure also needs the direction "
                                   "of travel in contact to have turned this much since the "
                                   "first contact (a full loop turns 360 deg; snamd/winding.py)")
    loop_overlap_m: float = num(0.5, 0.0, 5.0, "once the loop closes, go on in contact this "
                                "much further before ending, so the stretch between the first "
                                "touch and the first mapped point is mapped too")
    max_time_s: float = num(600.0, 1.0, 86400.0)
    give_up_action: str = choice("return", ("return", "hold"),
                                 "after a give-up: fly back to the last contact point (standing "
                                 "off by recover_backoff_m) or hold where the vehicle is")
    search_radius_m: float = num(5.0, 0.2, 1000.0, "Exploration looks for a first contact at "
                                 "most this far from the start, then returns to it")
    kind: str = choice("circumnavigate", ("circumnavigate", "explore"),
                       "circumnavigate: the first obstacle touched, to loop closure (the "
                       "thesis); explore: the whole space inside explore.bounds")
    explore: ExploreConfig = field(default_factory=ExploreConfig)


@dataclass(frozen=True)
class MappingConfig:
    mapper: str = choice("contact", ("contact", "block"))
    grid_m: float = num(0.01, 0.001, 1.0, "ContactMapper de-duplication grid")
    min_guard_force_n: float = num(0.35, 0.0, 50.0, "ContactMapper: a guard maps above this "
                                   "(5 sigma of a 0.3 deg arm IMU)")
    height_m: float = num(0.0, -100.0, 100.0, "z written for planar map points (0 = vehicle z)")
    block_points: int = num(10000, 1, 1000000, "BlockMapper obstacle block")
    corner_block_points: int = num(30000, 1, 1000000, "BlockMapper corner block")
    rate_hz: float = num(30.0, 1.0, 500.0, "BlockMapper update rate (the thesis' mapping "
                         "node: 30 Hz)")


@dataclass(frozen=True)
class LiveConfig:
    """The live Foxglove view (snamd/live.py): a WebSocket server fed by the recorder's
    log calls, off the control loop. Off by default: on the drone it opens a port."""

    enabled: bool = False
    port: int = num(8765, 0, 65535, "Foxglove WebSocket port (0: any free port)")
    bind_address: str = "127.0.0.1"     # 0.0.0.0 to watch from the ground station's network
    scene_rate_hz: float = num(10.0, 0.5, 50.0, "transforms, pose and scene (the 3D view)")
    map_rate_hz: float = num(1.0, 0.1, 50.0, "live only: the whole map as one cloud, for a "
                             "viewer joining late (new points go out as they arrive)")
    backlog_messages: int = num(256, 16, 100000, "per viewer; a stalled viewer loses the "
                                "oldest, the flight never waits")


@dataclass(frozen=True)
class SnamConfig:
    profile: str = choice("snamd", ("snamd", "thesis"))
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    thresholds: ThresholdsConfig = field(default_factory=ThresholdsConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)
    wrench: WrenchConfig = field(default_factory=WrenchConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    live: LiveConfig = field(default_factory=LiveConfig)



# --------------------------------------------------------------------------- loading


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, f: dataclasses.Field, tp: Any, key: str) -> Any:
    md = f.metadata
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        return _build(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        if "choices" in md and value not in md["choices"]:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(md['choices'])}")
        return value
    if tp in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            lo, hi = md.get("range", (-math.inf, math.inf))
            raise ConfigError(f"{key}: expected a number in [{lo:g}, {hi:g}], got {value!r}")
        lo, hi = md.get("range", (-math.inf, math.inf))
        allowed = f"allowed [{lo:g}, {hi:g}]"
        try:
            fv = float(value)
        except OverflowError:
            raise ConfigError(f"{key}: {str(value)[:20]}... is out of range ({allowed})") from None
        if not math.isfinite(fv):
            raise ConfigError(f"{key}: must be finite, got {value!r} ({allowed})")
        if tp is int and fv != int(fv):
            raise ConfigError(f"{key}: expected a whole number, got {value!r} ({allowed})")
        v = tp(value)
        if not lo <= v <= hi:
            raise ConfigError(f"{key}: {value!r} is out of range [{lo:g}, {hi:g}]")
        return v
    if origin is tuple:
        n = md.get("len")
        if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
            raise ConfigError(f"{key}: expected a list of {n} numbers, got {value!r}")
        lo, hi = md.get("range", (-math.inf, math.inf))
        out = []
        for i, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise ConfigError(f"{key}[{i}]: expected a number in [{lo:g}, {hi:g}], "
                                  f"got {item!r}")
            try:
                fi = float(item)
            except OverflowError:
                fi = math.inf
            if not (math.isfinite(fi) and lo <= fi <= hi):
                shown = repr(item) if math.isfinite(fi) else str(item)[:20]
                raise ConfigError(f"{key}[{i}]: {shown} is out of range [{lo:g}, {hi:g}]")
            out.append(fi)
        return tuple(out)
    raise ConfigError(f"{key}: unsupported type {_type_name(tp)}")  # pragma: no cover


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in fields:
            name = k if isinstance(k, str) and k.isprintable() else repr(k)
            where = f"{prefix}.{name}" if prefix else name
            raise ConfigError(f"{where}: unknown key (allowed: {', '.join(fields)})")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            key = f"{prefix}.{name}" if prefix else name
            tp = hints[name]
            if isinstance(tp, types.UnionType):  # pragma: no cover - not used yet
                tp = typing.get_args(tp)[0]
            kwargs[name] = _convert(data[name], f, tp, key)
    return cls(**kwargs)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _check_consistency(cfg: SnamConfig) -> None:
    th = cfg.thresholds
    if th.f_release_n > th.f_contact_n:
        raise ConfigError(
            f"thresholds.f_release_n: {th.f_release_n:g} must not exceed "
            f"thresholds.f_contact_n ({th.f_contact_n:g})"
        )
    lim = cfg.vehicle.arm_range_deg
    for i, a in enumerate(cfg.vehicle.arm_neutral_deg):
        if abs(a) > lim:
            raise ConfigError(f"vehicle.arm_neutral_deg[{i}]: {a:g} is out of range "
                              f"[{-lim:g}, {lim:g}] (vehicle.arm_range_deg)")
    ex = cfg.mission.explore
    for i, ax in enumerate("xy"):
        lo, hi = ex.bounds_min_enu_m[i], ex.bounds_max_enu_m[i]
        if hi - lo < 1.0:
            raise ConfigError(f"mission.explore.bounds_max_enu_m[{i}]: {hi:g} must be at least "
                              f"1 m above mission.explore.bounds_min_enu_m[{i}] ({lo:g}) ({ax})")



def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-data view (for metrics.json and recordings)."""
    d = dataclasses.asdict(cfg)
    return typing.cast(dict[str, Any], d)


def build_dataclass(cls: type, data: dict[str, Any] | None, prefix: str = "") -> Any:
    """Validate ``data`` into dataclass ``cls`` whose fields use :func:`num`/:func:`seq`/
    :func:`choice` (for other modules' configs, e.g. the simulator's). Errors name
    ``prefix.key``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {type(data).__name__}")
    return _build(cls, data, prefix)

"""The ``explore`` mission: a whole space by touch, every obstacle in it circled and mapped.

Pure and deterministic like :class:`snamd.fsm.SnamFsm`, and called the same way by the core
(``step(FsmInput) -> FsmOutput``, ``stop``, ``state``, ``end_reason``, ``conformed``), plus
:meth:`ExploreMission.note_map_points` with the map points the core's mapper produced.
It sits *above* the tactile state machine: each time something unmapped is touched, a fresh
:class:`SnamFsm` goes round it to loop closure with the existing tactile behaviour (one
per obstacle, and a fresh mapper with it: the core resets its mapper on ``mapper_reset``),
then the mission carries on where it was. In between it flies planned paths on a
:class:`snamd.plan_grid.PlanGrid`, so what is mapped is gone round, not touched again.

Phases (``TRANSITIONS`` is the whole table; ``docs/fsm.md``'s explore part is drawn from it):

* ``SEEK`` - along the start heading, through the bounds, to the first thing touched. A
  loop that surrounds the start is the room's boundary (walls seen from inside): the space
  is what it encloses. A loop that does not is an obstacle; the seek goes on past it.
  Reaching the bounds with no enclosing loop: the bounds are the walls (virtual, never
  touched), and ``FENCE`` flies their inset rectangle once round.
* ``CIRCLE`` - the tactile state machine, to loop closure; its outline's inside is blocked
  (an obstacle) or its outside (the room). A circumnavigation that gives up leaves its
  points on the map (they are blocked) and the mission resumes.
* ``SWEEP`` - lanes ``lane_spacing_m`` apart across the space, along its longest side: the
  parts whose strip the vehicle's footprint has not yet covered, nearest first, each
  reached by a planned path. The spacing is at most the guard span across a lane, so the
  swept strips leave no gap an obstacle wider than the guard span could hide in.
* ``HOME`` - back to the start over known free space (cells the vehicle has covered), then
  ``DONE`` with ``explored`` (or ``max_time`` when the time bound sent it home: it leaves
  when the time left is what the flight home needs, with margin).

A contact with something already mapped (its contact point within ``RETOUCH_M`` of a map
point) does not start a circle: the vehicle backs off, the point is added to the plan's
obstacles and the path is planned again; such contacts are counted (``retouches``), as the
issue's "no obstacle touched again" is measured by them.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np

from .config_schema import SnamConfig
from .frames import angle_diff, rot_body_to_world, wrap_2pi
from .fsm import IN_CONTACT_STATES, FsmInput, FsmOutput, SnamFsm, contact_normal_from_force
from .geometry import (
    douglas_peucker,
    min_area_rectangle,
    point_segment_distance,
    points_in_polygon,
    polygon_signed_area_m2,
)
from .plan_grid import PlanGrid
from .types import EndReason, EventKind, MissionEvent, State
from .vehicle import VehicleGeometry


class Phase(enum.Enum):
    SEEK = "seek"
    CIRCLE = "circle"
    FENCE = "fence"
    SWEEP = "sweep"
    HOME = "home"
    DONE = "done"


class Step(enum.Enum):
    """What a phase's handler reports; ``TRANSITIONS`` maps (phase, step) to the next."""

    TOUCHED = "touched something unmapped"
    ROOM_CLOSED = "loop closed round the start: the room's boundary"
    OBSTACLE_CLOSED = "loop closed round an obstacle"
    CIRCLE_FAILED = "circumnavigation gave up"
    BOUNDS_REACHED = "reached the bounds with no wall: they are the walls"
    FENCE_DONE = "once round the bounds"
    LANES_DONE = "no lane left unswept"
    TIME_UP = "time left is what the flight home needs"
    HOME_REACHED = "back at the start, or held where the way home stays blocked"
    STOPPED = "stopped from outside"


RESUME = "resume"   # back to the phase the circle interrupted

TRANSITIONS: dict[tuple[Phase, Step], Phase | str] = {
    (Phase.SEEK, Step.TOUCHED): Phase.CIRCLE,
    (Phase.SEEK, Step.BOUNDS_REACHED): Phase.FENCE,
    (Phase.FENCE, Step.TOUCHED): Phase.CIRCLE,
    (Phase.FENCE, Step.FENCE_DONE): Phase.SWEEP,
    (Phase.SWEEP, Step.TOUCHED): Phase.CIRCLE,
    (Phase.SWEEP, Step.LANES_DONE): Phase.HOME,
    (Phase.CIRCLE, Step.ROOM_CLOSED): Phase.SWEEP,
    (Phase.CIRCLE, Step.OBSTACLE_CLOSED): RESUME,
    (Phase.CIRCLE, Step.CIRCLE_FAILED): RESUME,
    (Phase.HOME, Step.HOME_REACHED): Phase.DONE,
    **{(p, Step.TIME_UP): Phase.HOME for p in (Phase.SEEK, Phase.FENCE, Phase.SWEEP,
                                               Phase.CIRCLE)},
    **{(p, Step.STOPPED): Phase.DONE for p in Phase if p != Phase.DONE},
}

def explore_document() -> str:
    """The explore part of docs/fsm.md, drawn from ``TRANSITIONS``."""
    lines = ["## The explore mission's phases", "",
             "Above the state machine (`mission.kind: explore`, `snamd/explore.py`): each "
             "CIRCLE runs the state machine above on one obstacle to loop closure; `resume` "
             "goes back to the phase the circle interrupted.", "", "```mermaid",
             "stateDiagram-v2", "    [*] --> seek"]
    lines += [f"    {src.value} --> {dst if isinstance(dst, str) else dst.value}: {step.name}"
              for (src, step), dst in TRANSITIONS.items()]
    lines += ["```", "", "| from | step | to | when |", "|---|---|---|---|"]
    lines += [f"| {src.value} | {step.name} | {dst if isinstance(dst, str) else dst.value} | "
              f"{step.value} |" for (src, step), dst in TRANSITIONS.items()]
    return "\n".join(lines) + "\n"


_PHASE_STATE = {Phase.SEEK: State.EXPLORATION, Phase.FENCE: State.EXPLORATION,
                Phase.SWEEP: State.EXPLORATION, Phase.HOME: State.RETURN,
                Phase.DONE: State.DONE}


class ExploreMission:
    """The explore mission (see the module doc); one per flight."""

    RETOUCH_M = 0.12             # a contact this close to a map point touches the known
    RETOUCH_STREAK_MAX = 4       # retouches in a row with no lane reached: the phase ends
    BACKOFF_M = 0.2              # off what was touched, this far along the push (the
                                 # vehicle's centre then 0.41 m from it: room to turn)
    TURN_FIRST_RAD = math.radians(40.0)   # a path leg this far off the heading: turn first
    YAW_RATE_RAD_S = 0.6
    ARRIVED_M = 0.06
    DWELL_MAX_S = 3.0            # at a path's end that long: arrived, however close
    RUN_MIN_M = 0.4              # shorter unswept pieces of a lane are left (one lane
                                 # spacing: nothing wider than the guard span fits there)
    RUN_SAME_M = 0.1             # a lane piece starting this close to one tried is that one
    HOME_MARGIN = 1.5            # the time bound leaves this x the straight flight home
    HOME_MARGIN_S = 15.0
    MAX_CIRCLES = 20             # circumnavigations per mission (a safety bound)
    RETRY_REACH_M = 0.3          # a retry flies this far past where the wall was touched
    PATH_SAMPLE_M = 0.05         # the circle's own path, recorded this finely

    def __init__(self, cfg: SnamConfig):
        self.cfg = cfg
        self.ex = cfg.mission.explore
        self.th = cfg.thresholds
        geom = VehicleGeometry(cfg.vehicle)
        self.half_width_m = geom.half_extent_m()
        c = geom.guard_centres_body_m()
        self.radius_m = float(np.max(np.linalg.norm(c, axis=1)) + geom.guard_radius_m)
        self.grid = PlanGrid(self.ex.bounds_min_enu_m, self.ex.bounds_max_enu_m,
                             self.ex.plan_cell_m, self.half_width_m,
                             self.radius_m + self.ex.clearance_m)
        self._circle_cfg = dataclasses.replace(
            cfg, mission=dataclasses.replace(cfg.mission, max_time_s=self._circle_time_s(),
                                             loop_overlap_m=self.ex.circle_overlap_m,
                                             kind="circumnavigate"))
        self.phase: Phase | None = None
        self.resume_phase = Phase.SEEK
        self.end_reason: EndReason | None = None
        self._home_reason = EndReason.EXPLORED
        self.t_start: float | None = None
        self.start_xy = np.zeros(2)
        self.start_yaw = 0.0
        self.sub: SnamFsm | None = None
        self._circle_path: list[np.ndarray] = []
        self.map_pts = np.zeros((0, 2))
        self.area_poly: np.ndarray | None = None    # the space: a room's loop or the bounds
        self.room_closed = False
        self.obstacles_closed = 0
        self.circles = 0
        self.retouches = 0
        self.path: list[np.ndarray] = []
        self.path_i = 1
        self.carrot = np.zeros(2)
        self.goal_kind = ""
        self._dwell_s = 0.0
        self._retouch_streak = 0
        self._home_touches = 0
        self._run_end: np.ndarray | None = None
        self._dropped: list[np.ndarray] = []        # lane pieces no path reaches
        self._closed_pts = np.zeros((0, 2))         # the points of every loop closed
        self._circle_touching: list[bool] = []      # each path sample: in contact?
        self._self_loop_k: int | None = None        # where the path closed on itself
        self._circle_is_retry = False               # this circle retries one that gave up
        self._circle_start_n = 0                    # map_pts when this circle began
        self._on_closed_m = 0.0                     # its path along a closed loop's points
        self._on_closed_xy: np.ndarray | None = None
        self.sp_xy = np.zeros(2)
        self.yaw_sp = 0.0
        self.vel_ff = np.zeros(2)
        self.last_xy: np.ndarray | None = None
        self._mapper_reset = False
        lo = np.asarray(self.ex.bounds_min_enu_m, float)
        hi = np.asarray(self.ex.bounds_max_enu_m, float)
        self._inner_lo = lo + self.radius_m + self.ex.wall_margin_m
        # lanes inside a room's loop (the vehicle centre ~half_width off the wall): at least
        # wall_margin_m in, and past the walls' inflation by a cell, so a lane near a wall
        # is not cut into slivers wherever the wall's points happen to be sparser
        self._lane_margin_m = max(self.ex.wall_margin_m, self.radius_m + self.ex.clearance_m
                                  - self.half_width_m + self.ex.plan_cell_m)
        self._inner_hi = hi - self.radius_m - self.ex.wall_margin_m

    CIRCLE_TIME_PER_BOUNDS = 1.2   # a circle's bound: at least this x the bounds' perimeter
                                   # at the traverse speed (a room's walls, seen from inside)

    def _circle_time_s(self) -> float:
        """One circle's time bound: ``circle_max_time_s``, or more where the bounds are
        large, since the first thing touched may be the room's boundary, and a room's walls
        cut short by the bound are circled again from the start (an 8 x 6 m room's 28 m
        took 215 s of the default 240 s bound)."""
        size = np.asarray(self.ex.bounds_max_enu_m, float) - np.asarray(
            self.ex.bounds_min_enu_m, float)
        walls_s = self.CIRCLE_TIME_PER_BOUNDS * 2.0 * float(size.sum()) \
            / self.cfg.control.traverse_speed_m_s
        return max(self.ex.circle_max_time_s, walls_s)

    # ------------------------------------------------------------------ interface
    @property
    def state(self) -> State:
        if self.phase is None:
            return State.IDLE
        if self.phase == Phase.CIRCLE and self.sub is not None:
            return self.sub.state
        return _PHASE_STATE[self.phase]

    @property
    def conformed(self) -> bool:
        return self.phase == Phase.CIRCLE and self.sub is not None and self.sub.conformed

    def note_map_points(self, pts: np.ndarray) -> None:
        """The map points the core's mapper made this tick: obstacles for the plan."""
        pts = np.asarray(pts, float)
        if pts.size:
            self.map_pts = np.vstack([self.map_pts, pts[:, :2]])
            self.grid.mark_points(pts[:, :2])

    def stop(self, t_s: float, reason: EndReason = EndReason.STOPPED) -> list[MissionEvent]:
        events: list[MissionEvent] = []
        if self.phase == Phase.DONE:
            return events
        if self.sub is not None:
            self.sub.stop(t_s, reason)
        self.end_reason = reason
        self.sp_xy = self.last_xy.copy() if self.last_xy is not None else self.sp_xy
        self._go(Step.STOPPED, events)
        return events

    # ------------------------------------------------------------------ the step
    def step(self, inp: FsmInput) -> FsmOutput:
        events: list[MissionEvent] = []
        pos = np.asarray(inp.pos_xy_m, float)
        self._mapper_reset = False
        self.vel_ff = np.zeros(2)
        if self.phase is None:
            self._begin(inp, pos, events)
        self.last_xy = pos.copy()
        if self.phase != Phase.DONE:
            self.grid.mark_free(pos)
        if self.phase in (Phase.SEEK, Phase.FENCE, Phase.SWEEP, Phase.CIRCLE) \
                and self._time_is_up(inp.t_s, pos):
            if self.sub is not None:
                self.sub.stop(inp.t_s, EndReason.MAX_TIME)
                self._end_circle()
            self._home_reason = EndReason.MAX_TIME
            events.append(MissionEvent(EventKind.EXPLORE, "explore: time bound, flying home"))
            self._go(Step.TIME_UP, events)
            self._plan_home(pos, events)
        if self.phase == Phase.CIRCLE:
            return self._circle(inp, pos, events)
        if self.phase in (Phase.SEEK, Phase.FENCE, Phase.SWEEP):
            self._travel(inp, pos, events)
        elif self.phase == Phase.HOME:
            self._home(inp, pos, events)
        return self._output(events)

    def _output(self, events: list[MissionEvent]) -> FsmOutput:
        return FsmOutput(self.sp_xy.copy(), wrap_2pi(self.yaw_sp), self.state, None, None,
                         vel_ff_xy_m_s=self.vel_ff.copy(), events=events,
                         end_reason=self.end_reason, mapper_reset=self._mapper_reset)

    def _go(self, step: Step, events: list[MissionEvent]) -> None:
        nxt = TRANSITIONS[(self.phase, step)] if self.phase is not None else Phase.SEEK
        if nxt == RESUME:
            nxt = self.resume_phase
        assert isinstance(nxt, Phase)
        if nxt != self.phase:
            was = self.phase.value if self.phase else "start"
            events.append(MissionEvent(EventKind.EXPLORE, f"explore: {was} -> {nxt.value} "
                                       f"({step.value})"))
        if nxt == Phase.CIRCLE and self.phase != Phase.CIRCLE:
            self.resume_phase = self.phase
        self.phase = nxt

    def _begin(self, inp: FsmInput, pos: np.ndarray, events: list[MissionEvent]) -> None:
        self.t_start = inp.t_s
        self.start_xy = pos.copy()
        self.start_yaw = inp.yaw_rad
        self.sp_xy = pos.copy()
        self.yaw_sp = inp.yaw_rad
        self.phase = Phase.SEEK
        events.append(MissionEvent(EventKind.STATE_CHANGE, "state IDLE -> EXPLORATION "
                                   "(explore mission start)"))
        self._plan_seek(pos)

    # ------------------------------------------------------------------ travel
    @staticmethod
    def _force_w(inp: FsmInput) -> tuple[np.ndarray, float]:
        """The contact force in the world frame (N), and its size."""
        f_w = rot_body_to_world(inp.yaw_rad) @ np.asarray(inp.f_body_n, float)
        return f_w, float(np.linalg.norm(f_w))

    def _contact(self, inp: FsmInput, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """A contact (the force past f_0; none while backing off): where it is (world) and
        the unit push away from it."""
        if self.goal_kind == "backoff" or contact_normal_from_force(
                np.asarray(inp.f_body_n, float), self.th.f_contact_n) is None:
            return None
        f_w, n = self._force_w(inp)
        push = f_w / max(n, 1e-9)
        return pos - self.half_width_m * push, push

    def _is_mapped(self, xy: np.ndarray) -> bool:
        return bool(self.map_pts.size) and float(np.min(np.linalg.norm(
            self.map_pts - xy, axis=1))) < self.RETOUCH_M

    def _back_off(self, pos: np.ndarray, touch_xy: np.ndarray, push: np.ndarray) -> None:
        """Off what was touched along the push, without turning; the plan's obstacle."""
        self.grid.mark_points(touch_xy[None, :])
        self._set_path([pos, pos + self.BACKOFF_M * push], "backoff")

    def _touched(self, inp: FsmInput, pos: np.ndarray, events: list[MissionEvent]) -> bool:
        """A contact: start a circle round it (True), or, when it is something mapped,
        back off and plan again (False, the path replaced)."""
        contact = self._contact(inp, pos)
        if contact is None:
            return False
        touch_xy, push = contact
        retry = self.goal_kind == "retry"
        if (self._is_mapped(touch_xy) and not retry) or self.circles >= self.MAX_CIRCLES:
            self.retouches += 1
            events.append(MissionEvent(EventKind.EXPLORE, f"explore: touched mapped ground "
                                       f"again at ({touch_xy[0]:.2f}, {touch_xy[1]:.2f}); "
                                       "backing off"))
            self._back_off(pos, touch_xy, push)
            self._retouch_streak += 1
            if self._retouch_streak >= self.RETOUCH_STREAK_MAX:
                self._give_up_phase(pos, events)
            return False
        self.circles += 1
        self._retouch_streak = 0
        events.append(MissionEvent(EventKind.EXPLORE, f"explore: touched something at "
                                   f"({touch_xy[0]:.2f}, {touch_xy[1]:.2f}); circling it"))
        self._go(Step.TOUCHED, events)
        self.sub = SnamFsm(self._circle_cfg)
        self._circle_is_retry = retry
        self._circle_path = [pos.copy()]
        self._circle_touching = [False]
        self._self_loop_k = None
        self._circle_start_n = len(self.map_pts)
        self._on_closed_m, self._on_closed_xy = 0.0, None
        return True

    def _travel(self, inp: FsmInput, pos: np.ndarray, events: list[MissionEvent]) -> None:
        if self._touched(inp, pos, events):
            self._circle(inp, pos, events)
            return
        if self._follow(inp, pos):
            return
        # the path is flown: what next
        if self.goal_kind in ("backoff", "to_run", "retry"):
            if self.goal_kind == "to_run" and self._run_end is not None:
                self._retouch_streak = 0
                self._set_path([pos, self._run_end], "run")
                return
            self._replan(pos, events)
            return
        if self.phase == Phase.SEEK:
            self._bounds_are_walls(events)
            self._plan_fence(pos)
        elif self.phase == Phase.FENCE:
            self._go(Step.FENCE_DONE, events)
            self._plan_sweep(pos, events)
        else:
            self._plan_sweep(pos, events)

    def _give_up_phase(self, pos: np.ndarray, events: list[MissionEvent]) -> None:
        """Mapped ground touched ``RETOUCH_STREAK_MAX`` times in a row with no lane
        reached: this phase's goal lies where the map is too thin to plan round. Its
        phase ends as if done (the seek's bounds, the fence, the last lanes), so the
        mission goes on, and ends, instead of bumping the same place till its time bound."""
        self._retouch_streak = 0
        events.append(MissionEvent(EventKind.EXPLORE, f"explore: {self.RETOUCH_STREAK_MAX} "
                                   f"retouches in a row; leaving the {self.phase.value}"))
        if self.phase == Phase.SEEK:       # the back-off first, then the next phase's plan
            self._bounds_are_walls(events)
        elif self.phase == Phase.FENCE:
            self._go(Step.FENCE_DONE, events)
        elif self.phase == Phase.SWEEP:
            self._go(Step.LANES_DONE, events)
            self._plan_home(pos, events)

    def _replan(self, pos: np.ndarray, events: list[MissionEvent]) -> None:
        if self.phase == Phase.SEEK:
            self._plan_seek(pos)
        elif self.phase == Phase.FENCE:
            self._plan_fence(pos)
        elif self.phase == Phase.SWEEP:
            self._plan_sweep(pos, events)

    def _set_path(self, pts: list[np.ndarray], kind: str) -> None:
        self.path = [np.asarray(p, float).copy() for p in pts]
        self.path_i = 1
        self.carrot = self.path[0].copy()
        self.goal_kind = kind
        self._dwell_s = 0.0     # a path left mid-dwell (a touch) leaves none to the next

    def _follow(self, inp: FsmInput, pos: np.ndarray) -> bool:
        """Carrot along the path at the explore speed, never more than d_step ahead of the
        vehicle; yaw along the leg (turning on the spot first when the leg is far off the
        heading, so the body's +x leads: the tactile machine's exploration axis). False
        when the path is flown."""
        if self.path_i >= len(self.path):
            self.sp_xy = self.carrot.copy()
            return False
        target = self.path[self.path_i]
        leg = target - self.carrot
        dist = float(np.linalg.norm(leg))
        if dist < 1e-6:
            # the carrot is at this waypoint: on to the next one; at the path's end, the
            # path is flown once the vehicle is there too (or has dwelt DWELL_MAX_S): a
            # back-off that ended with its carrot left the vehicle pressed on the wall it
            # was to leave, and the next leg's turn on the spot swung a guard into it
            if self.path_i == len(self.path) - 1:
                self._dwell_s += inp.dt_s
                if float(np.linalg.norm(pos - target)) >= self.ARRIVED_M \
                        and self._dwell_s <= self.DWELL_MAX_S:
                    self.sp_xy = self.carrot.copy()
                    return True
            self.path_i += 1
            self._dwell_s = 0.0
            return self._follow(inp, pos)
        u = leg / dist
        dt = inp.dt_s
        # a back-off leaves something it touches: sideways or backwards as it is, since
        # turning on the spot there would swing a guard (0.27 m out) into it
        if self.goal_kind != "backoff":
            yaw_leg = math.atan2(u[1], u[0])
            err = angle_diff(yaw_leg, self.yaw_sp)
            self.yaw_sp = wrap_2pi(self.yaw_sp + max(-self.YAW_RATE_RAD_S * dt,
                                                     min(self.YAW_RATE_RAD_S * dt, err)))
            if abs(angle_diff(yaw_leg, inp.yaw_rad)) > self.TURN_FIRST_RAD:
                self.sp_xy = self.carrot.copy()
                return True
        step = min(self.ex.speed_m_s * dt, dist)
        ahead = float((self.carrot + step * u - pos) @ u)
        if ahead <= self.th.d_step_m:
            self.carrot = self.carrot + step * u
            self.vel_ff = self.ex.speed_m_s * u
        if float(np.linalg.norm(self.carrot - target)) < 1e-6:
            self.carrot = target.copy()
        self.sp_xy = self.carrot.copy()
        return True

    # ------------------------------------------------------------------ plans
    def _bounds_poly(self) -> np.ndarray:
        lo, hi = self._inner_lo, self._inner_hi
        return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])

    def _bounds_are_walls(self, events: list[MissionEvent]) -> None:
        """The seek found no wall round the start: the bounds' inset rectangle is the
        space (virtual walls, turned at without contact)."""
        self._go(Step.BOUNDS_REACHED, events)
        self.area_poly = self._bounds_poly()

    def _space_poly(self) -> np.ndarray:
        """The space being explored: the room's loop once closed, else the bounds."""
        return self.area_poly if self.area_poly is not None else self._bounds_poly()

    def _ray_to_bounds(self, origin: np.ndarray, yaw: float) -> np.ndarray:
        u = np.array([math.cos(yaw), math.sin(yaw)])
        lo, hi = self._inner_lo, self._inner_hi
        s = math.inf
        for k in range(2):
            if abs(u[k]) > 1e-9:
                s = min(s, ((hi[k] if u[k] > 0 else lo[k]) - origin[k]) / u[k])
        return origin + max(0.0, s) * u

    def _plan_to(self, pos: np.ndarray, goal: np.ndarray, kind: str,
                 known_only: bool = False) -> bool:
        path = self.grid.plan(pos, goal, known_only=known_only)
        if path is None:
            return False
        self._set_path(path, kind)
        return True

    def _plan_seek(self, pos: np.ndarray) -> None:
        goal = self._ray_to_bounds(self.start_xy, self.start_yaw)
        if not self._plan_to(pos, goal, "seek"):
            self._set_path([pos], "seek")      # nowhere to go: the bounds are reached

    def _plan_fence(self, pos: np.ndarray) -> None:
        """Once round the bounds' inset rectangle, starting at its nearest corner."""
        corners = list(self._bounds_poly())
        k = int(np.argmin([np.linalg.norm(c - pos) for c in corners]))
        ring = corners[k:] + corners[:k] + [corners[k]]
        pts = [pos]
        for c in ring:
            leg = self.grid.plan(pts[-1], c)
            if leg is not None:
                pts += leg[1:]
        self._set_path(pts, "fence")

    def _lane_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Lanes along the long side of the space's minimum-area rectangle (fewest turns)."""
        poly = self._space_poly()
        _, _, angle = min_area_rectangle(poly)
        u = np.array([math.cos(angle), math.sin(angle)])
        return u, np.array([-u[1], u[0]])

    def unswept_runs(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The lane pieces still to fly: inside the space (``wall_margin_m`` from its
        boundary loop), clear of the plan's obstacles, not yet flown over (a lane's centre
        flown covers its strip: the footprint is wider than the spacing)."""
        poly = self._space_poly()
        u, v = self._lane_frame()
        pu, pv = poly @ u, poly @ v
        sp = self.ex.lane_spacing_m
        step = 0.5 * self.ex.plan_cell_m
        runs = []
        n_lanes = int(math.floor((pv.max() - pv.min() - 2 * self.ex.wall_margin_m) / sp)) + 1
        v0 = 0.5 * (pv.max() + pv.min()) - 0.5 * (n_lanes - 1) * sp
        s = np.arange(pu.min(), pu.max() + step, step)
        for k in range(max(n_lanes, 0)):
            pts = s[:, None] * u + (v0 + k * sp) * v
            _, blocked, free = self.grid.lookup(pts)
            ok = ~blocked & (np.convolve((~free).astype(float), np.ones(5), "same") > 0)
            if ok.any():
                ok &= points_in_polygon(pts, poly) & self._far_from_edges(pts, poly)
            runs += self._runs_of(pts, ok)
        return [r for r in runs if not any(min(float(np.linalg.norm(r[0] - d)),
                                               float(np.linalg.norm(r[1] - d))) < self.RUN_SAME_M
                                           for d in self._dropped)]

    def _far_from_edges(self, pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
        """Lane points at least ``wall_margin_m`` from a room loop's edges (the bounds'
        rectangle is inset already)."""
        if not self.room_closed:
            return np.ones(len(pts), bool)
        d = np.full(len(pts), np.inf)
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            d = np.minimum(d, point_segment_distance(pts, a, b))
        return d >= self._lane_margin_m

    def _runs_of(self, pts: np.ndarray, ok: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        runs = []
        k = 0
        while k < len(pts):
            if not ok[k]:
                k += 1
                continue
            m = k
            while m + 1 < len(pts) and ok[m + 1]:
                m += 1
            if float(np.linalg.norm(pts[m] - pts[k])) >= self.RUN_MIN_M:
                runs.append((pts[k].copy(), pts[m].copy()))
            k = m + 1
        return runs

    def _plan_sweep(self, pos: np.ndarray, events: list[MissionEvent]) -> None:
        runs = self.unswept_runs()
        while runs:
            ends = [(float(np.linalg.norm(a - pos)), i, a, b) for i, (a, b) in enumerate(runs)] \
                + [(float(np.linalg.norm(b - pos)), i, b, a) for i, (a, b) in enumerate(runs)]
            _, i, near, far = min(ends, key=lambda e: (e[0], e[1]))
            if self._plan_to(pos, near, "to_run"):
                self._run_end = far
                # a piece flown and still unswept (its ends in mapped ground): once only
                self._dropped.append(near)
                return
            self._dropped.append(runs[i][0])
            runs.pop(i)
        events.append(MissionEvent(EventKind.EXPLORE, "explore: every lane swept"))
        self._go(Step.LANES_DONE, events)
        self._plan_home(pos, events)

    def _plan_home(self, pos: np.ndarray, events: list[MissionEvent]) -> None:
        """Over known free cells when they reach the start, else across unknown ones too."""
        if self._plan_to(pos, self.start_xy, "home", known_only=True) \
                or self._plan_to(pos, self.start_xy, "home"):
            return
        events.append(MissionEvent(EventKind.EXPLORE, "explore: no path home; holding here"))
        self._set_path([pos], "home")

    def _time_is_up(self, t_s: float, pos: np.ndarray) -> bool:
        if self.t_start is None:
            return False
        home_s = self.HOME_MARGIN * float(np.linalg.norm(pos - self.start_xy)) \
            / self.ex.speed_m_s + self.HOME_MARGIN_S
        return t_s - self.t_start + home_s >= self.cfg.mission.max_time_s

    # ------------------------------------------------------------------ circle
    ON_CLOSED_MAX_M = 0.3        # a circle sliding this far along a closed loop's points

    def _on_closed_loop(self, inp: FsmInput, pos: np.ndarray) -> np.ndarray | None:
        """Where a circle is sliding along something already circled to loop closure (the
        room's walls, a closed obstacle), for ``ON_CLOSED_MAX_M`` of its path: the contact
        point, else None. A circle that lost its obstacle and found the room's wall went
        round the whole room (270 s) before it gave up; there is nothing new on a closed
        loop, so the circle ends there, counted as a retouch."""
        if not len(self._closed_pts) or self.sub is None \
                or self.sub.state != State.TACTILE_TRAVERSAL:
            self._on_closed_m, self._on_closed_xy = 0.0, None
            return None
        f_w, n = self._force_w(inp)
        if n < self.th.f_release_n:
            return None
        touch = pos - self.half_width_m * f_w / n
        if float(np.min(np.linalg.norm(self._closed_pts - touch, axis=1))) >= self.RETOUCH_M:
            self._on_closed_m, self._on_closed_xy = 0.0, None
            return None
        if self._on_closed_xy is not None:
            self._on_closed_m += float(np.linalg.norm(pos - self._on_closed_xy))
        self._on_closed_xy = pos.copy()
        return touch if self._on_closed_m >= self.ON_CLOSED_MAX_M else None

    def _stop_circle(self, inp: FsmInput, pos: np.ndarray, out: FsmOutput,
                     events: list[MissionEvent], why: str) -> None:
        """End the circle's machine from here, holding where the vehicle is."""
        assert self.sub is not None
        events.append(MissionEvent(EventKind.EXPLORE, f"explore: {why}"))
        events += self.sub.stop(inp.t_s, EndReason.STOPPED)
        out.setpoint_xy_m = pos.copy()

    def _circle(self, inp: FsmInput, pos: np.ndarray, events: list[MissionEvent]) -> FsmOutput:
        assert self.sub is not None
        out = self.sub.step(inp)
        events += out.events
        touch = self._on_closed_loop(inp, pos) if self.sub.state != State.DONE else None
        if touch is not None:
            self.retouches += 1
            self._stop_circle(inp, pos, out, events, f"touched mapped ground again at "
                              f"({touch[0]:.2f}, {touch[1]:.2f}) in a circle, on a closed "
                              "loop; ending the circle")
        if float(np.linalg.norm(pos - self._circle_path[-1])) >= self.PATH_SAMPLE_M:
            self._circle_path.append(pos.copy())
            self._circle_touching.append(self.sub.state in IN_CONTACT_STATES)
            if self.sub.state in IN_CONTACT_STATES:
                self._self_loop_k = self._self_loop_at()
            if self._self_loop_k is not None:
                self._stop_circle(inp, pos, out, events, "the circle's path closed on itself "
                                  "away from its first contact: a loop")
        if self.sub.state != State.DONE:
            out.events = events
            out.end_reason = None
            return out
        reason = self.sub.end_reason
        path = np.array(self._circle_path)
        if self._self_loop_k is not None:   # the loop the path closed, not the whole path
            reason, path = EndReason.LOOP_CLOSED, path[self._self_loop_k:]
        loop = self._simplified(path)
        if reason == EndReason.LOOP_CLOSED:
            self._closed_pts = np.vstack([self._closed_pts,
                                          self.map_pts[self._circle_start_n:]])
        # a circle that gave up stuck (after its Return to beside the wall it last touched)
        # is tried once more from there, straight at that wall: what it left unmapped is
        # otherwise never touched again (its mapped sides' inflation can hide the rest)
        retry_to = None
        if reason == EndReason.STUCK_GAVE_UP and not self._circle_is_retry \
                and self.sub.last_contact_xy is not None:
            retry_to = self.sub.last_contact_xy + self.RETRY_REACH_M * self.sub.last_contact_cn_w
        self._end_circle()
        self.sp_xy = out.setpoint_xy_m.copy()
        self.yaw_sp = out.yaw_sp_rad
        # the circle ends pressed on what it went round: away from it first, then the plan
        f_w, n = self._force_w(inp)
        leave = pos + self.BACKOFF_M * f_w / max(n, 1e-9) if n > self.th.f_release_n else None
        if reason == EndReason.LOOP_CLOSED and len(loop) >= 3:
            # its path is where the vehicle touched: plans keep the clearance off it too
            self.grid.block_band(path, self.radius_m + self.ex.clearance_m - self.half_width_m)
            if points_in_polygon(self.start_xy[None, :], loop)[0]:
                self.room_closed = True
                self.area_poly = loop
                self.grid.block_polygon(loop, inside=False)
                events.append(MissionEvent(EventKind.EXPLORE, "explore: the room's boundary "
                                           "is closed"))
                self._go(Step.ROOM_CLOSED, events)
            else:
                self.obstacles_closed += 1
                self.grid.block_polygon(loop, inside=True)
                self._go(Step.OBSTACLE_CLOSED, events)
        else:
            self._go(Step.CIRCLE_FAILED, events)
            if retry_to is not None:
                events.append(MissionEvent(EventKind.EXPLORE, "explore: the circle gave up; "
                                           "back to where it last touched, to go round again"))
                self._set_path([pos, retry_to], "retry")
                return self._output(events)
        if leave is not None:
            self._set_path([pos, leave], "backoff")
        else:
            self._replan(pos, events)
        return self._output(events)

    LOOP_TOL_M = 0.02            # the circle's path, simplified to within this
    SELF_LOOP_SKIP_M = 0.8       # a self-loop never ends in the circle's first stretch
    SELF_LOOP_MIN_AREA_M2 = 0.2  # nor encloses less (a path retraced after a reversal)

    def _self_loop_at(self) -> int | None:
        """Where the circle's path, at its newest sample, has come back within the loop
        tolerance of an earlier sample at least ``loop_min_travel_m`` of path ago, other
        than in its first ``SELF_LOOP_SKIP_M`` (that closure, at the first contact, is the
        state machine's own), enclosing at least ``SELF_LOOP_MIN_AREA_M2``: that sample's
        index, else None (both samples in contact: a Return flown back along the path is
        no loop). A circle that lost its obstacle in a recovery and found the room's wall
        went round the room and never came back to its first contact; the loop it did close
        is the room's boundary all the same."""
        path = self._circle_path
        ms = self._circle_cfg.mission
        if len(path) < 3:
            return None
        p = np.asarray(path)
        touching = np.asarray(self._circle_touching, bool)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        cand = np.nonzero((s >= self.SELF_LOOP_SKIP_M) & (s[-1] - s >= ms.loop_min_travel_m)
                          & touching
                          & (np.linalg.norm(p - p[-1], axis=1) < ms.loop_tolerance_m))[0]
        for k in cand:
            if abs(polygon_signed_area_m2(p[k:])) >= self.SELF_LOOP_MIN_AREA_M2:
                return int(k)
        return None

    def _simplified(self, path: np.ndarray) -> np.ndarray:
        """The circle's path with its corners kept (Douglas-Peucker): its polygon tests
        and fills cost per vertex, and a 20 m room loop has 400 samples."""
        if len(path) < 3:
            return path
        return path[douglas_peucker(path, self.LOOP_TOL_M)]

    def _end_circle(self) -> None:
        self.sub = None
        self._circle_path = []
        self._mapper_reset = True

    # ------------------------------------------------------------------ home
    HOME_TOUCHES_MAX = 8         # touches on the way home before it holds where it is

    def _home(self, inp: FsmInput, pos: np.ndarray, events: list[MissionEvent]) -> None:
        """Along the planned path home; a touch on the way backs off and plans again
        (a path over known free cells can still clip a corner: without this a vehicle
        pressed on it with the carrot held d_step ahead stayed there till the time bound)."""
        contact = self._contact(inp, pos)
        if contact is not None:
            touch_xy, push = contact
            self._home_touches += 1
            if self._is_mapped(touch_xy):
                self.retouches += 1
                what = "touched mapped ground again"
            else:
                what = "touched something on the way home"
            events.append(MissionEvent(EventKind.EXPLORE, f"explore: {what} at "
                                       f"({touch_xy[0]:.2f}, {touch_xy[1]:.2f}); backing off"))
            self._back_off(pos, touch_xy, push)
            return
        if self._follow(inp, pos):
            return
        if self.goal_kind == "backoff":
            if self._home_touches < self.HOME_TOUCHES_MAX:
                self._plan_home(pos, events)
                return
            events.append(MissionEvent(EventKind.EXPLORE, f"explore: {self._home_touches} "
                                       "touches on the way home; holding here"))
        if float(np.linalg.norm(pos - self.start_xy)) <= self.ex.home_tolerance_m \
                or self.path_i >= len(self.path):
            self.end_reason = self._home_reason
            off = float(np.linalg.norm(pos - self.start_xy))
            where = "home" if off <= self.ex.home_tolerance_m else \
                f"ended {off:.2f} m from the start"
            events.append(MissionEvent(EventKind.EXPLORE, f"explore: {where}, "
                                       f"{self.obstacles_closed} obstacle(s) circled, "
                                       f"{self.retouches} retouch(es)"))
            self._go(Step.HOME_REACHED, events)

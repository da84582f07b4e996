"""The SNAM state machine: Exploration -> Tactile Turning -> Tactile Traversal (+ ours).

Signs and frames, defined physically (the thesis is loose about them):

* ``f`` is the force the obstacle exerts on the vehicle, body frame (x forward, y left).
  A wall in front pushes back: ``f_x < 0``.
* The contact normal ``C_n`` is the *body side the obstacle is on*, one of +X, -X, +Y, -Y
  (eq 3.8). It is ``-sign(f)`` on the axis concerned: ``f_x < -f_0`` means ``C_n = +X``.
* The move direction ``lambda`` keeps the wall on the vehicle's right (Algorithm 3's table):
  +X -> +Y, -X -> -Y, +Y -> -X, -Y -> +X, i.e. ``lambda = C_n`` rotated +90 deg.
  Consequently going round an outer corner is always a clockwise (negative) yaw.
* Yaw setpoints come from the yaw admittance (eq 3.7): the vehicle is compliant in yaw and
  conforms to the wall (two-point contact).

Algorithms 1-3 as the ``thesis`` profile runs them (where the text and the pseudo-code
disagree, the text and the lab's behaviour win, and it is said here):

* Exploration (Alg. 1): setpoint d_step ahead along the exploration line, lateral offset
  held; the yaw-rate test comes before the force test, as in the pseudo-code. Why first
  contact takes ~8.8 s to detect in our simulator (measured, box, seeds 0-9: 8.7-8.9 s):
  the hit at 0.24 m/s (PX4's MPC_XY_P x d_step) peaks at 2.9 N for 0.1 s, which the
  50-sample moving average turns into 0.6 N; after it the wall holds the vehicle with the
  setpoint 0.25 m ahead, and a position-only PX4 pushes m (VEL_P x XY_P) d_step = 0.51 N,
  plus its velocity integrator's m VEL_I XY_P d_step = 0.114 N/s: f_0 = 1.5 N after
  (1.5 - 0.51) / 0.114 = 8.7 s, as measured (the true force rises at 0.114 N/s). Neither
  the filter (0.5 s of it) nor the thresholds are the cause; it is PX4's soft position
  loop under Table 1's d_step, and the thesis' method has no other push (snamd's force
  feed-forward is the fix, and is snamd's). The thesis profile keeps it.
* Tactile Turning (Alg. 2): yaw setpoint ramped at psi_dot_c in the direction of the
  yaw-rate spike (fixed at entry: re-testing ``psi_dot > psi_dot_0`` every tick as the
  pseudo-code does would reverse the turn on the second tick, since the commanded
  0.26 rad/s is below the 0.4 rad/s threshold), the position setpoint held *in the frame
  that yaws about the face point in front of the centre* (the text and the box figures:
  the drone "yaws about that point"; the pseudo-code's world-fixed x_sp(k) = x_sp(k-1)
  keeps the last Traversal setpoint, d_step past the edge, and swung the simulated
  vehicle 0.3-0.5 m out at every corner; see ``_start_thesis_turn``). It ends above
  f_psi0 or after about 180 deg (the text; the lab's code stopped at about 80 deg: tried,
  it hands over to Traversal while the vehicle still yaws, whose spike starts a second,
  counter-clockwise turn away from the box). In our physics a turn ends by the 180 deg
  limit, not by f_psi0: the pivot keeps the vehicle on the next face with PX4's ~2 N/m
  position loop, 0.1-0.7 N, below f_psi0 = 1.6 N; Traversal's C_n then switches to the
  next face as at a concave corner (the wall is beside it after 180 deg).
* Stop rule (the thesis "stopped by hand after one loop"; ch. 4.5: "upon reaching back to
  the initial point of contact the navigation algorithm is terminated"): the loop-closure
  test snamd uses (``mission.loop_closure_enabled`` in snamd/profiles/thesis.yaml).
* Tactile Traversal (Alg. 3): C_n updated only from a force along the lambda axis from a
  new wall *ahead* (a concave corner; the pseudo-code's test of the other sign is dropped,
  see ``_traverse``), lambda from the table, setpoint d_step along lambda
  from the current position and the interaction controller (eq 3.9) along C_n holding
  f_des; a yaw-rate spike enters Tactile Turning.

The ``snamd`` profile keeps those states and adds:

* contact hysteresis: contact is declared above f_0 but lost only below f_release for
  ``contact_lost_s`` (the lab's code used the same 1.5 N while holding 1.25 N);
* a moving carrot along lambda at ``traverse_speed_m_s`` instead of a setpoint always
  d_step ahead, so the speed does not depend on the autopilot's position gain;
* a held yaw in Traversal after the settle time (turned only by the wall's direction as
  measured from the path, and once, by more than a path span would turn it, squared to the
  face line fitted to the touching guards' centres, when that is a line), so a single
  guard's moment does not spin the vehicle; and turned by up to ``BAL_MAX_DEG`` to load a
  trailing guard the leading one leaves light (``_balance_guards``; after a concave corner
  up to ``BAL_CONCAVE_MAX_DEG``, from the switch on);
* curves followed in Traversal (axis normal, ``control.follow_curves``, opt-in: it costs
  the thesis' box and slot worlds, see ``_follow_curve``): per metre slid, the held
  yaw turns towards the lighter of the two guards on the wall, by the guards' imbalance and
  by a curvature learnt from it, so on a curve the body's C_n axis stays through the centre
  of curvature, both guards stay loaded and the force is held (a pillar is circled in one
  traversal, not as a polygon of short faces and pivots); each ``FACE_TURN_DEG`` of that
  turn starts a new face for the mapper, as the continuous normal does;
* squaring (axis normal): a face touched far off its C_n axis (a vertex head-on, a wall
  41 deg off the heading, an obtuse concave corner's new wall) is measured by the push's
  direction; more than ``SQUARE_DEG`` off, the vehicle stops, turns its body square to it
  and starts the face again (``_square_check``);
* pivoting on outer corners: the leading guard leaves the face at its end, the vehicle
  slides on with a light touch until the trailing guard leaves it too (contact lost), then
  Tactile Turning turns clockwise at psi_dot_c about the edge (the face line one guard
  radius from that guard's centre), the guard pressed on it, with velocity and yaw-rate
  feed-forward; it ends when the next face touches the leading guard (pushed from the C_n
  side: pushed from ahead it is only brushing an edge, e.g. a thin wall's end, on the way
  round), stops the turn (the body lagging and no longer turning) or presses harder than
  f_psi0, after at least ``turn_min_deg``; past ``turn_max_deg`` (210 deg: a thin wall's
  far side is reached only at 180 deg) -> Recover. The edge is where the leading guard
  left the face: a contact lost with the trailing guard short of that point slides on to
  it first; the face line is the one through the touching guard's centres (the body is
  not always square to the face). An end read too early is taken back (axis normal): the
  leading guard back on the face, pushed from the face's side, or the trailing guard's
  centre gone on in a straight line a guard spacing plus ``FACE_GOES_ON_M`` since (a body
  turned off the face lifts the leading guard mid-face). snamd does not use the yaw-rate
  trigger: it does not wait for the spin;
* Recover: no new ground covered for ``stuck_time_s`` of traversal, a turn that found no
  face, or a guard caught in a gap narrower than the vehicle (the face ended under the
  leading guard and something is right ahead of it) -> back away from the last face
  followed a while, slide ``recover_skip_m`` along its lambda (for a gap only: past the
  trap), explore towards the wall again (at most ``RECOVER_SEARCH_M`` beyond where it was);
  after a search that found no wall, the next one flies straight at the point a guard
  last touched (``_search_last_touch``: a vertex touched head-on has no face to come back
  along). After ``recover_max_attempts`` failures in a row -> Done (stuck gave up);
* a safe end for every give-up (both profiles): when recovery fails, the vehicle does not
  stay where the failure left it (often in free air beyond the wall it lost) but flies
  back, in the Return state, to the last point where it touched a wall, standing off
  ``recover_backoff_m`` along that contact's normal (beside the wall, not pressing it), and
  the mission ends there; ``give_up_action: hold`` ends it where it is instead. Exploration
  looks for a first contact at most ``search_radius_m`` from the start, then returns to the
  start (end reason ``nothing_found``). A Return that touches anything, arrives or runs
  out of its time bound ends the mission at once: no give-up flies on into the unknown;
* loop closure: back within ``loop_tolerance_m`` of the path flown in contact over its
  first ``loop_start_path_m`` (1 m; the thesis profile 0: of the first contact position
  alone; a first touch on a vertex head-on is followed by a pivot, the second lap passes
  that vertex on the pivot's arc 0.14 m from the first contact and went round again; a
  wall found again after a recovery far off the contact path, or after a chain shorter
  than ``loop_min_travel_m``, starts the loop again there: ``_restart_loop_if_apart``)
  after at least ``loop_min_travel_m`` in contact, the path turned by at least
  ``loop_min_turn_deg`` since (a loop turns it by a full turn; snamd/winding.py: a vehicle
  back at its first contact by another way had not), having been at least
  ``loop_min_extent_m`` from it (2 m of pivots and recoveries round the first contact in
  an acute corner of a room once closed a "loop" with no map) -> Done (loop closed),
  after ``loop_overlap_m`` more in contact (0.5 m; the thesis profile 0): the first face
  is touched before the mapping settles (an oblique first contact, the vehicle still
  conforming), and without the overlap it is left out of the map (generated worlds, 100
  flights: 71 -> 75 succeeded,
  round outlines 16 -> 18 of 20);
* explicit end reasons (loop closed, max time, stuck gave up, fault, stopped).

Facts from the thesis lab's code that the thesis leaves out, and what is done with them:

* contact declared above f_0 = 1.5 N while Traversal holds only 1.25 N: used; snamd adds the
  release hysteresis (``f_release_n`` 0.4 N for ``contact_lost_s``) the lab lacked;
* mapping starts above f_map = 1.51 N, stops when both components fall below 0.195 N: the
  stop rule is used by both profiles; the thesis profile keeps 1.51 N, snamd starts at
  0.5 N (a contact held at 1.25 N must map; 1.51 N only maps on overshoots), and its
  ContactMapper gates each guard at 0.35 N against IMU noise;
* Tactile Turning entered on the filtered yaw rate crossing 0.4 rad/s, one sign only: the
  thesis profile tests both signs (|psi_dot|); snamd does not wait for the spin at all;
* turning at 15 deg/s for at most ~80 deg (the text: 0.26 rad/s, ~180 deg): the thesis
  profile follows the text (Table 1's 0.26 rad/s, 180 deg); snamd pivots at 0.26 rad/s and
  gives up at ``turn_max_deg``;
* contact admittance m = 1, k = b = 24.5 and a critically damped yaw admittance with
  wn = 10 rad/s: the thesis profile uses both; snamd keeps the yaw admittance and uses a
  softer contact admittance plus force feed-forward (see snamd/config.py ControlConfig);
* setpoints at 25 Hz: both profiles send them at the 50 Hz control rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .config_schema import SnamConfig
from .control import ContactAdmittance, YawAdmittance, frontier_bound
from .frames import angle_between, angle_diff, rot_body_to_world, wrap_2pi
from .fsm_table import Event, next_state
from .geometry import RunningLine
from .types import EndReason, EventKind, MissionEvent, State
from .vehicle import VehicleGeometry
from .winding import PathWinding

AXES = {"+X": np.array([1.0, 0.0]), "-X": np.array([-1.0, 0.0]),
        "+Y": np.array([0.0, 1.0]), "-Y": np.array([0.0, -1.0])}
# Algorithm 3's MoveDirection table (wall kept on the right).
MOVE_DIRECTION = {"+X": "+Y", "-X": "-Y", "+Y": "-X", "-Y": "+X"}


def contact_normal_from_force(f_body: np.ndarray, threshold: float,
                              axis: str | None = None) -> str | None:
    """C_n from a body force: the side the obstacle is on (``-sign(f)``).

    With ``axis`` ('X' or 'Y') only that component is tested (Algorithm 3's
    CollisionNormal); otherwise the dominant component is used.
    """
    fx, fy = float(f_body[0]), float(f_body[1])
    if axis is None:
        axis = "X" if abs(fx) >= abs(fy) else "Y"
    comp = fx if axis == "X" else fy
    if comp < -threshold:
        return "+" + axis
    if comp > threshold:
        return "-" + axis
    return None


@dataclass
class FsmInput:
    t_s: float
    dt_s: float
    pos_xy_m: np.ndarray          # world
    yaw_rad: float
    yaw_rate_rad_s: float         # filtered
    f_body_n: np.ndarray          # filtered, what the state machine reacts to
    guard_contact: np.ndarray | None = None   # per guard, from the arm springs (None: rigid)
    bend_rad: np.ndarray | None = None        # per arm, minus neutral (NaN: missing)
    guard_normal_body: np.ndarray | None = None   # per guard, the side pushing it (arm model)
    arms_ringing: bool = False    # the arms swing after a yaw snap (wrench.ArmRinging)
    guard_f_body_n: np.ndarray | None = None   # per guard, its contact force (arm model)


@dataclass
class FsmOutput:
    setpoint_xy_m: np.ndarray
    yaw_sp_rad: float
    state: State
    contact_normal: str | None
    move_dir: str | None
    acc_ff_xy_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(2))  # world
    vel_ff_xy_m_s: np.ndarray = field(default_factory=lambda: np.zeros(2))   # world
    yaw_rate_ff_rad_s: float = 0.0
    corner: bool = False                   # lambda changed this tick (BlockMapper)
    face_id: int = 0                       # a new face: new traversal or a new C_n
    prev_contact_normal: str | None = None
    events: list[MissionEvent] = field(default_factory=list)
    end_reason: EndReason | None = None
    contact_normal_body: np.ndarray | None = None  # C_n as a body unit vector (any angle)
    move_dir_body: np.ndarray | None = None        # lambda as a body unit vector
    mapper_reset: bool = False             # explore: one obstacle done, the next gets a new mapper


IN_CONTACT_STATES = (State.TACTILE_TRAVERSAL, State.TACTILE_TURNING)   # C_n held


class SnamFsm:
    """Pure, deterministic: same inputs, same outputs."""

    def __init__(self, cfg: SnamConfig):
        self.cfg = cfg
        self.th = cfg.thresholds
        self.ctl = cfg.control
        self.ms = cfg.mission
        self.geom = VehicleGeometry(cfg.vehicle)
        self._firm_bend_rad = self.FIRM_DEADBANDS * math.radians(cfg.wrench.arm_deadband_deg)
        self.yaw_adm = YawAdmittance(self.ctl.yaw_adm_wn_rad_s, self.ctl.yaw_adm_zeta)
        self.contact_adm = ContactAdmittance(self.ctl.contact_adm_m, self.ctl.contact_adm_d,
                                             self.ctl.contact_adm_k, self.ctl.contact_adm_max_m)
        self.thesis_turning = self.ctl.turning_mode == "hold"
        self.frontier_advance = self.ctl.advance == "frontier"
        self.state = State.IDLE
        self.t_state = 0.0
        self.t_start: float | None = None
        self.cn: str | None = None
        self.lam: str | None = None
        # C_n and lambda as body unit vectors: the axes named by cn/lam (axis mode, the
        # thesis' Algorithm 3), or any angle (continuous mode: see _track_normal)
        self.continuous = self.ctl.normal_mode == "continuous"
        self.cn_b = AXES["+X"]
        self.lam_b = AXES["+Y"]
        self._cn_w: np.ndarray | None = None      # continuous: C_n held in the world
        self._renamed = False                      # continuous: C_n's axis name turned
        self._cn_rate_rad_s = 0.0                  # continuous: how fast C_n turns (world)
        self._touch_s = 0.0                        # continuous: a guard held touching
        self._ahead_s = 0.0                        # continuous: pushed back from ahead
        self._hit_s: float | None = None           # continuous: since a hit from ahead
        self._face_lam_w: np.ndarray | None = None
        self.end_reason: EndReason | None = None
        self._hold_here = False
        # exploration line (world)
        self.line_origin = np.zeros(2)
        self.line_dir = np.array([1.0, 0.0])
        self.carrot_s = 0.0
        self._explore_limit_m: float | None = None
        self.sp_xy = np.zeros(2)
        self.yaw_sp = 0.0
        self.acc_ff = np.zeros(2)
        self.vel_ff = np.zeros(2)
        self.yaw_rate_ff = 0.0
        # traversal / turning
        self.lost_s = 0.0
        self.turn_sign = -1.0
        self.turned_rad = 0.0
        self.turn_yaw = 0.0
        self._reset_traversal(0.0)
        self._pivot_w = np.zeros(2)
        self._pivot_rb = np.zeros(2)
        self._pivot_guard = 0
        self._yaw_target = 0.0
        self._path_frame = (np.array([0.0, 1.0]), np.array([1.0, 0.0]))
        self._yaw_int = 0.0
        # progress, recover, loop closure
        self.visited: set[tuple[int, int]] = set()
        self.no_progress_s = 0.0
        self._progress_cn_w: np.ndarray | None = None   # the held normal at the last progress
        self.progress_cells_since_recover = 0
        self.good_cn_world: np.ndarray | None = None
        self.good_lam_world: np.ndarray | None = None
        self.recover_attempts = 0
        self.recover_phase = 0
        self.recover_target = np.zeros(2)
        self._recover_skip_m = 0.0
        self.recover_t = 0.0
        self.first_contact_xy: np.ndarray | None = None
        self.start_xy = np.zeros(2)
        # the safe point of a give-up: where a wall was last touched, and its normal (world)
        self.last_contact_xy: np.ndarray | None = None
        self.last_contact_cn_w = np.zeros(2)
        self.last_contact_cn_b = np.array([1.0, 0.0])
        self._recover_aim = False               # the next search flies at the last touch
        self._speed_m_s = 0.0
        self._pending_end: EndReason | None = None
        self._return_len_m = 0.0
        self._return_deadline_s = 0.0
        self.travel_m = 0.0
        self.extent_m = 0.0     # farthest from the first contact, in contact
        self._contact_path: list[np.ndarray] = []   # in contact, one point per 1 cm
        self._start_path = np.zeros((0, 2))   # its first loop_start_path_m: the loop's reference
        self._closed_at_m: float | None = None   # travel_m when the loop closed (overlap)
        self.winding = PathWinding()             # the path's turn in contact since then
        self.last_xy: np.ndarray | None = None

    # ------------------------------------------------------------------ helpers
    def _go(self, event: Event, t: float, events: list[MissionEvent], why: str = "") -> None:
        """Take the table's transition for ``event`` (snamd/fsm_table.py); the caller has
        set up the next state's memory."""
        state = next_state(self.state, event)
        if state != self.state:
            events.append(MissionEvent(EventKind.STATE_CHANGE, f"state {self.state.name} -> "
                                       f"{state.name}" + (f" ({why})" if why else "")))
        self.state = state
        self.t_state = t

    def _finish(self, reason: EndReason, t: float, events: list[MissionEvent], pos: np.ndarray,
                event: Event) -> None:
        self.end_reason = reason
        self.sp_xy = pos.copy()
        self._go(event, t, events, reason.value)

    def _start_exploration(self, t: float, pos: np.ndarray, direction: np.ndarray,
                           events: list[MissionEvent], why: str, event: Event) -> None:
        self.line_origin = pos.copy()
        self.line_dir = direction / np.linalg.norm(direction)
        self.carrot_s = 0.0
        self._explore_limit_m: float | None = None
        self._go(event, t, events, why)

    def _start_traversal(self, t: float, cn: str, events: list[MissionEvent], why: str,
                         event: Event, cn_b: np.ndarray | None = None) -> None:
        if self.cn != cn:
            events.append(MissionEvent(EventKind.CONTACT, f"contact normal {cn}, move "
                                       f"direction {MOVE_DIRECTION[cn]}"))
        self._set_normal(cn, cn_b)
        self._reset_traversal(t)
        self._go(event, t, events, why)

    def _set_normal(self, cn: str, cn_b: np.ndarray | None = None) -> None:
        """C_n and lambda by name (the nearest body axis) and as body unit vectors: the
        axis itself in axis mode; in continuous mode ``cn_b`` as measured, and lambda is
        C_n turned +90 deg (the wall on the right, as Algorithm 3's table)."""
        self.cn, self.lam = cn, MOVE_DIRECTION[cn]
        if cn_b is None or not self.continuous:
            self.cn_b, self.lam_b = AXES[cn], AXES[self.lam]
        else:
            u = np.asarray(cn_b, float) / float(np.linalg.norm(cn_b))
            self.cn_b, self.lam_b = u, np.array([-u[1], u[0]])
        self._cn_w = None           # anchored in the world on the next Traversal tick

    @property
    def conformed(self) -> bool:
        """In contact and square to the wall: the arm model's axis normals hold (wrench.py).
        Continuous mode: only once the held C_n is within ``CONFORMED_DEG`` of its axis."""
        if self.state not in IN_CONTACT_STATES:
            return False
        if not self.continuous or self.cn is None:
            return True
        return float(self.cn_b @ AXES[self.cn]) >= math.cos(math.radians(self.CONFORMED_DEG))

    def _track_normal(self, f: np.ndarray, rot: np.ndarray, dt: float, settled: bool) -> None:
        """Continuous mode: C_n followed at any angle, held in the world frame.

        The measured normal is the pressing force's direction with the expected sliding
        friction taken out: the obstacle pushes the vehicle with ``-N C_n - mu N lambda``
        while it slides along lambda, so ``C_n ~ -f - mu N lambda``. The held C_n turns
        towards it with time constant ``NORMAL_TAU_S`` (the filter's noise, not the wall,
        is what a faster one follows), at most ``NORMAL_RATE_RAD_S``, while pressed (past
        f_release), and past the face's end under the leading guard only on a curve (the
        held normal has been turning clockwise faster than ``CURVE_RATE_RAD_S``): there the
        trailing guard's force through its centre is the local normal, which is how a curve
        is followed; at a corner its moment twists the vehicle and the force turns with the
        twist. The name (the
        nearest body axis: which guards lead and trail) changes only past 50 deg, and
        every ``FACE_TURN_DEG`` of turn starts a new face for the mapper, so a curve is
        mapped as short faces, none of them a line to be cut at a false corner.
        """
        if self._cn_w is None:
            self._cn_w = rot @ self.cn_b
            self._face_lam_w = rot @ self.lam_b
            self._cn_rate_rad_s = 0.0
        f_n = -float(f @ self.cn_b)
        # past the end under the leading guard only on a curve: there the trailing guard's
        # force through its centre is the local normal; at a corner the trailing guard's
        # moment twists the vehicle and the force turns with the twist, not with the wall
        curve = self._on_curve()
        if settled and f_n >= self.th.f_release_n and (curve or not self._past_end):
            m_w = rot @ self._pushed_normal_b(f, f_n)
            cw = self._cn_w
            ang = angle_between(cw, m_w)
            lim = self.NORMAL_RATE_RAD_S * dt
            step = min(max(ang * dt / self.NORMAL_TAU_S, -lim), lim)
            c, s = math.cos(step), math.sin(step)
            self._cn_w = np.array([c * cw[0] - s * cw[1], s * cw[0] + c * cw[1]])
            if not self._past_end:
                a = dt / self.CURVE_TAU_S
                self._cn_rate_rad_s += a * (step / dt - self._cn_rate_rad_s)
        u = rot.T @ self._cn_w
        self.cn_b, self.lam_b = u, np.array([-u[1], u[0]])
        if float(u @ AXES[self.cn]) < math.cos(math.radians(self.RENAME_DEG)):
            self.cn = max(AXES, key=lambda k: float(u @ AXES[k]))
            self.lam = MOVE_DIRECTION[self.cn]
        lam_w = rot @ self.lam_b
        if float(lam_w @ self._face_lam_w) < math.cos(math.radians(self.FACE_TURN_DEG)):
            self.face_id += 1
            self._face_lam_w = lam_w
            self._face_frame, self._face_n = None, None

    def _pushed_normal_b(self, f: np.ndarray, f_n: float) -> np.ndarray:
        """The face's inward normal from the push, body frame, not normalised: the
        obstacle pushes with ``-N C_n - mu N lambda`` while the vehicle slides along
        lambda, so ``C_n ~ -f - mu N lambda`` (``mu`` = ``wrench.contact_friction``)."""
        meas = -f
        if self._speed_m_s > self.SLIDING_M_S:
            meas = meas - self.cfg.wrench.contact_friction * f_n * self.lam_b
        return meas

    def _guard_touch(self, inp: FsmInput, f: np.ndarray) -> str | None:
        """Continuous mode: a first contact from the arm springs, the contact sensor of
        record where they exist. A glancing hit on a wall oblique to the heading slides the
        vehicle along it with ~0.9 N, which the force filter takes seconds to bring past
        f_0 (measured: 3 s and 0.3 m of the face); a guard held bent for ``TOUCH_S`` with
        the force past f_release is the wall, on the side the force comes from."""
        touching = inp.guard_contact is not None and bool(np.any(inp.guard_contact))
        n = float(np.linalg.norm(f))
        self._touch_s = self._touch_s + inp.dt_s if touching and n >= self.th.f_release_n \
            else 0.0
        if self._touch_s < self.TOUCH_S:
            return None
        return contact_normal_from_force(f, 0.5 * n)

    def _guard_ahead(self, inp: FsmInput) -> bool:
        """Continuous mode: a wall ahead as the arm springs feel it, a concave corner.

        A guard pushed back against lambda (its contact normal within ``AHEAD_GUARD_DEG``
        of -lambda) for ``AHEAD_S``, the touch having begun while the face still went on
        under the leading guard. The force estimate alone misses it: wedged in a room's
        corner the push along lambda hovered at 0.2-1.3 N, under f_0 (the carrot's bound
        caps it), for 12 s, until the trailing guard's moment twisted the vehicle, the
        face read as ended, and the wall ahead as the far side of a gap: a recovery that
        skipped 0.3-0.4 m of both walls at every corner. The leading guard dropping into
        a gap touches the far side only *after* the face ended under it: that stays a gap
        (any other guard touching ahead is a wall across the front: a corner). And only on
        a face followed ``GOOD_FACE_M``: a corner is reached along a face, and just back on
        a wall after a recovery the arms' normals once made five corners in 0.5 s, spinning
        the vehicle off a pillar and mapping 0.8 m of free air."""
        gc, gn = inp.guard_contact, inp.guard_normal_body
        if gc is None or gn is None:
            return False
        ahead = [i for i in range(len(gc))
                 if gc[i] and float(gn[i] @ self.lam_b) < -self._ahead_cos]
        if not ahead:
            self._guard_ahead_s, self._ahead_on_face = 0.0, False
            return False
        if self._guard_ahead_s == 0.0:
            # a gap takes the leading guard alone; a guard on the free side touching ahead
            # is a wall across the whole front, even with the face read as ended
            self._ahead_on_face = not self._past_end or ahead != [self._leading_guard()]
        self._guard_ahead_s += inp.dt_s
        return self._ahead_on_face and self._guard_ahead_s >= self.AHEAD_S \
            and self._face_followed(inp.pos_xy_m)

    TOUCH_S = 0.1
    AHEAD_S = 0.1
    AHEAD_GUARD_DEG = 40.0         # a guard's normal this near -lambda: the wall ahead
    _ahead_cos = math.cos(math.radians(AHEAD_GUARD_DEG))
    AHEAD_HIT = 1.25
    AHEAD_HIT_S = 0.25
    def _on_curve(self) -> bool:
        """Continuous mode: the held normal has been turning clockwise faster than
        ``CURVE_RATE_RAD_S`` (a convex curve, not a corner)."""
        return self._cn_rate_rad_s < -self.CURVE_RATE_RAD_S

    CONFORMED_DEG = 5.0
    RENAME_DEG = 50.0          # C_n's axis name changes only this far from its axis
    CURVE_RATE_RAD_S = 0.05    # a held normal turning clockwise faster than this: a curve
    CURVE_TAU_S = 1.0
    NORMAL_TAU_S = 0.4
    NORMAL_RATE_RAD_S = 0.6
    SLIDING_M_S = 0.03
    FACE_TURN_DEG = 15.0
    CONTINUOUS_ALIGN_RATE_RAD_S = 0.4

    def _start_turning(self, t: float, sign: float, events: list[MissionEvent], why: str,
                       event: Event) -> None:
        self._press_s = 0.0
        self._blocked_s = 0.0
        self._lead_touch_s = 0.0
        self.turn_sign = sign
        self.turned_rad = 0.0
        self.turn_yaw = self.yaw_adm.value_unwrapped
        self.lam_carrot = 0.0
        self._lead_pos = None
        self._go(event, t, events, why)

    def _start_thesis_turn(self, inp: FsmInput, pos: np.ndarray, rot: np.ndarray,
                           events: list[MissionEvent]) -> None:
        """Algorithm 2 entered on the yaw-rate spike: yaw at psi_dot_c about *the point*.

        The pseudo-code holds the position setpoint (x_sp(k) = x_sp(k-1)); the text and the
        box and slot figures have the drone "yaw about that point", tracing an arc round
        each corner. Holding the world setpoint of the last Traversal tick (d_step ahead
        along lambda, pressed along C_n) flies the vehicle 0.25 m on past the edge while it
        yaws: 0.3-0.5 m out from the box at every corner in our simulator. The figures win:
        the setpoint is held in the frame that yaws about the point of the face in front of
        the centre (the bounding-box edge, ``bbox_half_m`` along C_n: Figure 14's 0.21 m),
        so the centre orbits that point at the commanded yaw rate. In free space (no face
        yet, a spike in Exploration) the point is the centre itself: a turn on the spot.
        """
        sign = math.copysign(1.0, inp.yaw_rate_rad_s)
        reach = self.cfg.vehicle.bbox_half_m if self.cn is not None else 0.0
        cn_w = rot @ AXES[self.cn or "+X"]
        self._pivot_w = pos + reach * cn_w
        self._pivot_rb = rot.T @ (pos - self._pivot_w)
        self._start_turning(inp.t_s, sign, events, "yaw rate above psi_dot_0", Event.YAW_SPIKE)
        # the turn's yaw starts from the measured yaw, the frame of _pivot_rb
        self.turn_yaw = self.yaw_adm.value_unwrapped + angle_diff(
            inp.yaw_rad, self.yaw_adm.value_unwrapped)
        self.sp_xy = self._pivot_w + rot_body_to_world(self.turn_yaw) @ self._pivot_rb

    def _start_recover(self, t: float, pos: np.ndarray, yaw: float, events: list[MissionEvent],
                       why: str, event: Event, skip: bool = False) -> None:
        """Back away from the wall (along -C_n of the last face followed a while), then
        (``skip``: a trap such as a gap) slide ``recover_skip_m`` along its lambda past it,
        then explore back towards the wall."""
        if not self.ms.recover_enabled:
            self._give_up(EndReason.STUCK_GAVE_UP, t, events, pos, why)
            return
        if self.recover_attempts >= self.ms.recover_max_attempts:
            events.append(MissionEvent(EventKind.GIVE_UP, f"stuck: {why}; "
                                       f"{self.recover_attempts} recoveries did not help"))
            self._give_up(EndReason.STUCK_GAVE_UP, t, events, pos, why)
            return
        self.recover_attempts += 1
        self.progress_cells_since_recover = 0
        rot = rot_body_to_world(yaw)
        if self.good_cn_world is None:
            cn_b = self.cn_b if self.cn else np.array([1.0, 0.0])
            self.good_cn_world = rot @ cn_b
            self.good_lam_world = rot @ (self.lam_b if self.cn else AXES["+Y"])
        self.recover_phase = 1
        self._recover_aim = event == Event.WALL_NOT_FOUND and self.last_contact_xy is not None
        self._recover_skip_m = self.ms.recover_skip_m if skip else 0.0
        self.recover_target = pos - self.ms.recover_backoff_m * self.good_cn_world
        self.recover_t = t
        events.append(MissionEvent(EventKind.RECOVER_ATTEMPT,
                                   f"recover attempt {self.recover_attempts}: {why}"))
        self._go(event, t, events, why)

    @property
    def last_contact_reach_m(self) -> float:
        """The guards' rim from the centre along the last contact's normal (rest geometry):
        the last touch lies that far from ``last_contact_xy``."""
        return float(np.max(self.geom.guard_centres_body_m() @ self.last_contact_cn_b)) \
            + self.geom.guard_radius_m

    def _search_last_touch(self, t: float, pos: np.ndarray, events: list[MissionEvent]) -> None:
        """After a search along the last face's normal found nothing: fly straight at the
        point a guard last touched (the last contact's centre plus the guards' reach along
        its normal), at most to it. The obstacle is there for sure; the face's normal may
        not lead back to it: a vertex touched head-on has no face, the normal was the
        body's axis, and the same search from 0.25 m further back ran past the obstacle
        twice more before the mission gave up (generated polygons and T blocks, 3 of the
        last 6 give-ups)."""
        assert self.last_contact_xy is not None
        touch = self.last_contact_xy + self.last_contact_reach_m * self.last_contact_cn_w
        to_touch = touch - pos
        dist = float(np.linalg.norm(to_touch))
        direction = to_touch if dist > 1e-6 else self.last_contact_cn_w
        self._start_exploration(t, pos, direction, events,
                                "recovered, at the last touch", Event.RECOVERED)
        self._explore_limit_m = dist

    def _give_up(self, reason: EndReason, t: float, events: list[MissionEvent], pos: np.ndarray,
                 why: str) -> None:
        """End the mission safely: fly back to the safe point first (``give_up_action``).

        The safe point is where a wall was last touched, stood off ``recover_backoff_m``
        along that contact's normal, or the start if nothing was ever touched: ground the
        vehicle has flown, so the straight way back is known free as far as the flight
        knows; any contact on the way ends the mission there.
        """
        if self.ms.give_up_action == "hold":
            self._finish(reason, t, events, pos, Event.GIVE_UP_HERE)
            return
        if self.last_contact_xy is not None:
            target = self.last_contact_xy - self.ms.recover_backoff_m * self.last_contact_cn_w
        else:
            target = self.start_xy.copy()
        # the way back is a line flown as Exploration flies its own (_line_carrot)
        to = target - pos
        self._pending_end = reason
        self.line_origin = pos.copy()
        self._return_len_m = float(np.linalg.norm(to))
        self.line_dir = to / self._return_len_m if self._return_len_m > 1e-9 \
            else np.array([1.0, 0.0])
        self.carrot_s = 0.0
        self._return_deadline_s = t + self.RETURN_TIME_FACTOR * self._return_len_m / \
            self.ctl.explore_speed_m_s + self.RETURN_SETTLE_S
        events.append(MissionEvent(EventKind.GIVE_UP, f"giving up ({why}): back to "
                                   f"({target[0]:.3f}, {target[1]:.3f})"))
        self._go(Event.GIVE_UP, t, events, reason.value)

    def _return(self, inp: FsmInput, f: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                events: list[MissionEvent]) -> None:
        """Fly the straight line back at the exploration speed, yaw held; the mission ends
        on arrival, on anything in the way (safer to stop beside it than push on) or at the
        deadline (twice the flight time at that speed, plus a settle).

        In the way means pushing back against the direction of travel: a give-up in
        contact starts with the wall it leaves pressing the vehicle *along* it.
        """
        th = self.th
        self._line_carrot(pos, inp.dt_s, self._return_len_m)
        end = self.line_origin + self._return_len_m * self.line_dir
        why = None
        if float((rot @ f) @ self.line_dir) < -th.f_contact_n:
            why = "touched something on the way back: holding here"
        elif float(np.linalg.norm(pos - end)) < self.RETURN_ARRIVED_M:
            why = "back at the safe point"
        elif inp.t_s >= self._return_deadline_s:
            why = "safe point not reached in time: holding here"
        if why is not None:
            events.append(MissionEvent(EventKind.RETURN_END, why))
            self._finish(self._pending_end or EndReason.STUCK_GAVE_UP, inp.t_s, events, pos,
                         Event.RETURN_ENDED)

    def _line_carrot(self, pos: np.ndarray, dt: float, length_m: float = math.inf) -> None:
        """The setpoint on the line (``line_origin``, ``line_dir``): a carrot moving at the
        exploration speed, never more than d_step ahead of the vehicle nor behind it, nor
        past ``length_m``; with the speed as velocity feed-forward until it gets there."""
        speed = self.ctl.explore_speed_m_s
        s_proj = float((pos - self.line_origin) @ self.line_dir)
        self.carrot_s = min(self.carrot_s + speed * dt, s_proj + self.th.d_step_m, length_m)
        self.carrot_s = max(self.carrot_s, min(s_proj, length_m))
        self.sp_xy = self.line_origin + self.carrot_s * self.line_dir
        if self.carrot_s < length_m:
            self.vel_ff = speed * self.line_dir

    RETURN_ARRIVED_M = 0.05
    CONTACT_SPEED_MAX_M_S = 0.5       # 4x the traverse speed: faster is no sliding contact
    RETURN_TIME_FACTOR = 2.0
    RETURN_SETTLE_S = 5.0

    def _note_progress(self, pos: np.ndarray, dt: float) -> None:
        """New ground covered in contact = progress (a coarse visited-cell set). Continuous
        mode: so is the held normal turning ``PROGRESS_TURN_DEG`` since the last progress.
        In a concave corner the vehicle stands wedged while the normal turns from the wall
        it followed to the one ahead (90 deg at NORMAL_RATE_RAD_S: ~3 s); counted as no
        progress, every corner of a room seen from inside ran out ``stuck_time_s`` just as
        the normal reached the new wall and spent a recovery (12 s) on it, and three in a
        row gave the room up."""
        res = self.ms.stuck_progress_m
        cell = (int(math.floor(pos[0] / res)), int(math.floor(pos[1] / res)))
        cn_w = self._cn_w if self.continuous else None
        turned = cn_w is not None and self._progress_cn_w is not None and float(
            cn_w @ self._progress_cn_w) < math.cos(math.radians(self.PROGRESS_TURN_DEG))
        if cn_w is not None and (self._progress_cn_w is None or turned):
            self._progress_cn_w = cn_w.copy()
        if cell not in self.visited or turned:
            self.visited.add(cell)
            self.no_progress_s = 0.0
            self.progress_cells_since_recover += 1
            if self.progress_cells_since_recover >= self.PROGRESS_CELLS_RESET:
                self.recover_attempts = 0
        else:
            self.no_progress_s += dt

    CONTACT_PATH_STEP_M = 0.01
    LOOP_RESTART_M = 1.0

    def _note_contact_path(self, pos: np.ndarray) -> None:
        """Keep the path in contact (one point per CONTACT_PATH_STEP_M) and, as an array,
        its first ``loop_start_path_m``: the loop closes on those points, not on the first
        contact point alone."""
        if not self._contact_path or float(np.linalg.norm(pos - self._contact_path[-1])) \
                >= self.CONTACT_PATH_STEP_M:
            self._contact_path.append(pos.copy())
            if self.travel_m <= self.ms.loop_start_path_m:
                self._start_path = np.asarray(self._contact_path)

    def _back_at_start(self, pos: np.ndarray) -> bool:
        """Within ``loop_tolerance_m`` of the first contact or of the start path."""
        tol = self.ms.loop_tolerance_m
        assert self.first_contact_xy is not None
        if float(np.linalg.norm(pos - self.first_contact_xy)) < tol:
            return True
        return len(self._start_path) > 0 and float(np.min(np.linalg.norm(
            self._start_path - pos, axis=1))) < tol

    def _restart_loop_if_apart(self, pos: np.ndarray, events: list[MissionEvent]) -> None:
        """A contact found again (after a recovery) farther than LOOP_RESTART_M from every
        point of the path in contact so far starts the loop again there: the chain of
        contacts was broken, and the loop round the obstacle is the new chain's. A room's
        first touch at a reflex corner, a failed pivot and three recoveries found its
        wall 1.6 m on; the vehicle passed its first contact 3 walls later and "closed" a
        loop with two walls (3.1 m) never touched (68 % of the room). So does any contact
        found again after less than ``loop_min_travel_m`` in contact: a chain that short
        is no part of a loop to close on (a pentagon's vertex touched head-on, 1 m of
        pivots and recoveries, the wall found again 0.77 m on, and the loop closed on the
        first chain's start with the side between the chains, 0.5 m, never touched). The
        skip past a trap (recover_skip_m plus the back-off, 0.7 m) on a longer chain stays
        in it."""
        if not self._contact_path or self.ms.loop_start_path_m <= 0.0:
            return
        short = self.travel_m < self.ms.loop_min_travel_m
        if not short and float(np.min(np.linalg.norm(np.asarray(self._contact_path) - pos,
                                                     axis=1))) <= self.LOOP_RESTART_M:
            return
        why = f"after {self.travel_m:.2f} m in contact" if short else \
            f"{self.LOOP_RESTART_M:g} m off the path in contact so far"
        events.append(MissionEvent(EventKind.CONTACT,
                                   f"contact found again {why}: the loop starts again at "
                                   f"({pos[0]:.3f}, {pos[1]:.3f})"))
        self.first_contact_xy = pos.copy()
        self.travel_m = 0.0
        self.extent_m = 0.0
        self._contact_path = []
        self._start_path = np.zeros((0, 2))
        self.winding.reset()

    # ------------------------------------------------------------------ step
    def stop(self, t_s: float, reason: EndReason = EndReason.STOPPED) -> list[MissionEvent]:
        """End the mission from outside: hold where the vehicle last was."""
        events: list[MissionEvent] = []
        if self.state != State.DONE:
            if self.last_xy is None:      # never stepped: hold wherever the next step is
                self._hold_here = True
            pos = self.last_xy if self.last_xy is not None else self.sp_xy
            self._finish(reason, t_s, events, pos, Event.STOP)
        return events

    def start(self, t_s: float, pos_xy: np.ndarray, yaw_rad: float) -> list[MissionEvent]:
        """Begin the mission at the current pose, exploring along the body's +x."""
        events: list[MissionEvent] = []
        self.t_start = t_s
        self.yaw_adm.reset(yaw_rad)
        self.yaw_sp = wrap_2pi(yaw_rad)
        self.sp_xy = np.asarray(pos_xy, float).copy()
        self.last_xy = self.sp_xy.copy()
        self.start_xy = self.sp_xy.copy()
        self._start_exploration(t_s, self.sp_xy, rot_body_to_world(yaw_rad) @ [1.0, 0.0],
                                events, "mission start", Event.START)
        return events

    def step(self, inp: FsmInput) -> FsmOutput:
        events: list[MissionEvent] = []
        pos = np.asarray(inp.pos_xy_m, float)
        if self._hold_here:
            self._hold_here = False
            self.sp_xy, self.yaw_sp = pos.copy(), wrap_2pi(inp.yaw_rad)
            self.last_xy = pos.copy()
        if self.state == State.IDLE:
            events += self.start(inp.t_s, pos, inp.yaw_rad)
        dt = inp.dt_s
        f = np.asarray(inp.f_body_n, float)
        th = self.th
        corner = False
        prev_cn = self.cn
        self.acc_ff = np.zeros(2)
        self.vel_ff = np.zeros(2)
        self.yaw_rate_ff = 0.0
        yaw_des = self.yaw_adm.step(inp.yaw_rad, dt)
        rot = rot_body_to_world(inp.yaw_rad)
        in_contact_state = self.state in IN_CONTACT_STATES
        if self.last_xy is not None and in_contact_state:
            self.travel_m += float(np.linalg.norm(pos - self.last_xy))
            if self.first_contact_xy is not None:
                self.extent_m = max(self.extent_m,
                                    float(np.linalg.norm(pos - self.first_contact_xy)))
                self._note_contact_path(pos)
        self._speed_m_s = 0.0 if self.last_xy is None or dt <= 0.0 else \
            float(np.linalg.norm(pos - self.last_xy)) / dt
        self.last_xy = pos.copy()

        if self.state != State.DONE and self.t_start is not None \
                and inp.t_s - self.t_start >= self.ms.max_time_s:
            self._finish(EndReason.MAX_TIME, inp.t_s, events, pos, Event.MAX_TIME)

        st = self.state
        if st == State.EXPLORATION:
            self._explore(inp, f, pos, rot, yaw_des, events)
        elif st == State.TACTILE_TRAVERSAL:
            self._traverse(inp, f, pos, rot, yaw_des, events)
            corner = self.cn != prev_cn and not self._renamed
        elif st == State.TACTILE_TURNING:
            self._turn(inp, f, pos, rot, dt, events)
        elif st == State.RECOVER:
            self._recover(inp, pos, events)
        elif st == State.RETURN:
            self._return(inp, f, pos, rot, events)
        # DONE: hold sp_xy / yaw_sp

        if self.state == State.TACTILE_TRAVERSAL and st == State.TACTILE_TRAVERSAL:
            self._note_progress(pos, dt)
            if self.ms.recover_enabled and self.no_progress_s > self.ms.stuck_time_s:
                self.no_progress_s = 0.0
                self._start_recover(inp.t_s, pos, inp.yaw_rad, events,
                                    f"no progress for {self.ms.stuck_time_s:g} s in contact",
                                    Event.NO_PROGRESS)
        if self.first_contact_xy is not None:
            self.winding.update(pos, rot @ self.lam_b if self.lam is not None else None,
                                self.state == State.TACTILE_TRAVERSAL,
                                self.state == State.TACTILE_TURNING)
        if (self.ms.loop_closure_enabled and self.first_contact_xy is not None
                and self.state in IN_CONTACT_STATES
                and self.travel_m >= self.ms.loop_min_travel_m
                and self.extent_m >= self.ms.loop_min_extent_m
                and abs(self.winding.total_rad) >= math.radians(self.ms.loop_min_turn_deg)
                and self._closed_at_m is None
                and self._back_at_start(pos)):
            self._closed_at_m = self.travel_m
        if self._closed_at_m is not None and self.state != State.DONE and (
                self.travel_m >= self._closed_at_m + self.ms.loop_overlap_m
                or self.state not in IN_CONTACT_STATES):
            events.append(MissionEvent(EventKind.LOOP_CLOSED,
                                       f"loop closed after {self._closed_at_m:.2f} m in contact"
                                       + (f" (+{self.travel_m - self._closed_at_m:.2f} m "
                                          "overlap)" if self.ms.loop_overlap_m > 0 else "")))
            self._finish(EndReason.LOOP_CLOSED, inp.t_s, events, pos, Event.LOOP_CLOSED)

        if self.state != State.DONE:
            self.sp_xy = frontier_bound(self.sp_xy, pos, th.d_step_m, inp.yaw_rad)
        return FsmOutput(self.sp_xy.copy(), wrap_2pi(self.yaw_sp), self.state, self.cn,
                         self.lam, self.acc_ff.copy(), self.vel_ff.copy(), self.yaw_rate_ff, corner,
                         self.face_id, prev_cn, events,
                         self.end_reason,
                         None if self.cn is None else self.cn_b.copy(),
                         None if self.lam is None else self.lam_b.copy())

    # ------------------------------------------------------------------ states
    def _explore(self, inp: FsmInput, f: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                 yaw_des: float, events: list[MissionEvent]) -> None:
        """Algorithm 1: fly the line until something pushes back (or, thesis profile, the
        yaw rate spikes); bounded by the search radius before a first contact and, after a
        recovery, by the margin beyond where the wall was."""
        th = self.th
        dt = inp.dt_s
        yaw_rate_hit = abs(inp.yaw_rate_rad_s) > th.yaw_rate_turn_rad_s
        cn = contact_normal_from_force(f, th.f_contact_n)
        if self.continuous and cn is None:
            cn = self._guard_touch(inp, f)
        if self.thesis_turning and yaw_rate_hit:
            self._start_thesis_turn(inp, pos, rot, events)
        elif cn is not None:
            if self.first_contact_xy is None:
                self.first_contact_xy = pos.copy()
                events.append(MissionEvent(EventKind.CONTACT,
                                       f"first contact at ({pos[0]:.3f}, {pos[1]:.3f})"))
            else:
                self._restart_loop_if_apart(pos, events)
            self._start_traversal(inp.t_s, cn, events, "force above f_0", Event.CONTACT,
                                  -f)
            self._bumpless(pos, rot)
        elif self._explore_limit_m is not None and \
                float((pos - self.line_origin) @ self.line_dir) > self._explore_limit_m:
            self._start_recover(inp.t_s, pos, inp.yaw_rad, events,
                                "no wall where it was after a recovery",
                                Event.WALL_NOT_FOUND)
        elif self.first_contact_xy is None and \
                float(np.linalg.norm(pos - self.start_xy)) > self.ms.search_radius_m:
            self._give_up(EndReason.NOTHING_FOUND, inp.t_s, events, pos,
                          f"nothing touched within {self.ms.search_radius_m:g} m")
        else:
            if self.frontier_advance:
                s_proj = float((pos - self.line_origin) @ self.line_dir)
                self.sp_xy = self.line_origin + (s_proj + th.d_step_m) * self.line_dir
            else:
                self._line_carrot(pos, dt)
            self.yaw_sp = yaw_des

    def _leading_guard(self) -> int:
        """The guard on the C_n side furthest along lambda."""
        c = self.geom.guard_centres_body_m()
        side = c @ self.cn_b > 0
        return int(np.argmax(np.where(side, c @ self.lam_b, -np.inf)))

    def _trailing_guard(self) -> int:
        """The guard on the C_n side furthest against lambda (the pivot at an outer corner)."""
        c = self.geom.guard_centres_body_m()
        side = c @ self.cn_b > 0
        return int(np.argmax(np.where(side, -(c @ self.lam_b), -np.inf)))

    def _bumpless(self, pos: np.ndarray, rot: np.ndarray) -> None:
        """Start the interaction controller at the offset the last setpoint had along C_n."""
        lead = float((self.sp_xy - pos) @ (rot @ self.cn_b))
        self.contact_adm.reset(max(lead, 0.0))

    def _contact_setpoint(self, pos: np.ndarray, rot: np.ndarray, f: np.ndarray,
                          along_lam_m: float, dt: float, speed: float = 0.0,
                          f_des: float | None = None) -> None:
        cn_b = self.cn_b
        f_des = self.th.f_des_n if f_des is None else f_des
        f_n = -float(f @ cn_b)             # pressing force, positive in contact
        x_adm = self.contact_adm.step(f_des, f_n, dt)
        delta_b = along_lam_m * self.lam_b + x_adm * cn_b
        self.sp_xy = pos + rot @ delta_b
        if not self.frontier_advance:
            self.vel_ff = speed * (rot @ self.lam_b)
        if self.ctl.force_feedforward:
            # push f_des into the wall directly and cancel the expected sliding friction;
            # fade both out as the contact goes, so a lost wall does not fling the vehicle
            share = min(max(f_n / max(self.th.f_release_n, 1e-6), 0.0), 1.0)
            m = self.cfg.vehicle.mass_kg
            friction = self.cfg.wrench.contact_friction * max(f_n, 0.0) if speed > 0 else 0.0
            self.acc_ff = share * ((f_des / m) * (rot @ cn_b)
                                   + (friction / m) * (rot @ self.lam_b))

    def _lambda_advance(self, speed: float, dt: float, pos: np.ndarray,
                        rot: np.ndarray) -> float:
        """Lead of the setpoint along lambda.

        thesis: always d_step (eq 3.11's frontier). snamd: a carrot that moves along lambda
        at ``speed`` in the world and is never more than d_step ahead nor behind the vehicle,
        so the vehicle's speed is ours, not the autopilot's position gain times d_step.
        """
        if self.frontier_advance:
            return self.th.d_step_m
        lam_w = rot @ self.lam_b
        moved = 0.0 if self._lead_pos is None else float((pos - self._lead_pos) @ lam_w)
        self._lead_pos = pos.copy()
        self.lam_carrot = min(max(self.lam_carrot + speed * dt - moved, 0.0), self.th.d_step_m)
        return self.lam_carrot

    def _traverse(self, inp: FsmInput, f: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                  yaw_des: float, events: list[MissionEvent]) -> None:
        th = self.th
        self._renamed = False
        if self.continuous:
            name = self.cn
            self._track_normal(f, rot, inp.dt_s, inp.t_s - self.t_state >= th.contact_settle_s)
            self._renamed = self.cn != name
            # a wall ahead along lambda (at any angle), pushing back for AHEAD_S: a concave
            # corner (not one spike of the force estimate's noise), or a hit past AHEAD_HIT
            # x f_0 while the face goes on under the leading guard, followed within
            # AHEAD_HIT_S by the followed wall's force falling below f_release: that guard
            # striking the wall ahead bounces the vehicle off both walls (one 3.8 N sample,
            # then 1.1 N), and the followed wall's contact then lost read as the face's end:
            # a pivot, into the corner (a room's every corner, seen from inside). A spike
            # with the wall still pressed is noise; past the face's end a spike along lambda
            # is the pivot's own (read as a hit there, 9 of 60 convex flights failed)
            push_ahead = -float(f @ self.lam_b)
            self._ahead_s = self._ahead_s + inp.dt_s if push_ahead > th.f_contact_n else 0.0
            if not self._past_end and push_ahead > self.AHEAD_HIT * th.f_contact_n:
                self._hit_s = 0.0
            elif self._hit_s is not None:
                self._hit_s = self._hit_s + inp.dt_s if self._hit_s < self.AHEAD_HIT_S \
                    else None
            bounced = self._hit_s is not None and -float(f @ self.cn_b) < th.f_release_n
            wall_ahead = self._guard_ahead(inp)
            new_cn = self.lam if (self._ahead_s >= self.AHEAD_S or bounced or wall_ahead) \
                else None
        else:
            lam_axis = self.lam[1]
            new_cn = contact_normal_from_force(f, th.f_contact_n, lam_axis)
            wall_ahead = False
            if (new_cn is not None and not self.thesis_turning
                    and inp.t_s - self.t_state < th.contact_settle_s
                    and abs(float(f @ self.lam_b)) <= abs(float(f @ self.cn_b))):
                # conforming to a face just touched, the body is not yet square to it: the
                # face's own push shows along lambda too (lock-step, corners: 35 deg off
                # after a turn, the new face's 2.4 N read 1.5 N along -lambda, a false
                # concave corner, then a give-up, in 2 seeds of 10). While it conforms, a
                # wall ahead is a push from ahead that outweighs the push from the face
                new_cn = None
        if (not self.thesis_turning and self._past_end and self._face_followed(pos)
                and new_cn == self.lam and not wall_ahead):
            # the face ended under the leading guard and something is right ahead of it:
            # the guard has dropped into a gap narrower than the vehicle (the thesis'
            # drone stuck in a slot as wide as a guard). Hop over it.
            self._start_recover(inp.t_s, pos, inp.yaw_rad, events, "guard caught in a gap",
                                Event.GUARD_IN_GAP, skip=True)
            return
        # a wall ahead along lambda: a concave corner. Algorithm 3 also tests the other
        # sign (a force from behind); both profiles ignore it: with the thesis' 50-sample
        # moving average the old wall, now behind, is still in the filter and flips C_n
        # back on the next tick (15 flips in 0.28 s were measured).
        if new_cn is not None and new_cn != self.cn and new_cn == self.lam:
            events.append(MissionEvent(EventKind.CORNER,
                                       f"contact normal {self.cn} -> {new_cn} (concave corner)"))
            self._set_normal(new_cn, None if not self.continuous else self.lam_b)
            self._reset_traversal(inp.t_s)
            self._bumpless(pos, rot)
            self._concave_face = True
        f_n = -float(f @ self.cn_b)
        in_contact = f_n >= th.f_release_n
        self.lost_s = 0.0 if in_contact else self.lost_s + inp.dt_s
        # the give-up's safe point: a wall touched for sure, so a guard on it where the arm
        # springs can say, at a sliding speed (a generated circle once flung the vehicle
        # 2.5 m off at 3 m/s while the force estimate read 2.4 N and the arms, bent by the
        # fling, said three guards touched)
        if in_contact and self._speed_m_s <= self.CONTACT_SPEED_MAX_M_S and (
                inp.guard_contact is None or bool(np.any(inp.guard_contact))):
            self.last_contact_xy = pos.copy()
            self.last_contact_cn_w = rot @ self.cn_b
            self.last_contact_cn_b = self.cn_b.copy()
        settled = inp.t_s - self.t_state >= th.contact_settle_s
        if not self.thesis_turning and not self.continuous:
            self._square_check(inp, f, f_n, pos, rot)
        if self.thesis_turning:
            if abs(inp.yaw_rate_rad_s) > th.yaw_rate_turn_rad_s:
                self._start_thesis_turn(inp, pos, rot, events)
                return
        else:
            # The face ends in two steps. With arm sensors the leading guard leaves it first,
            # exactly at its end; the vehicle then slides on with a light touch (so the
            # trailing guard's moment does not turn it) until the trailing guard leaves it
            # too, and pivots about the edge with that guard. Rigid: only the second step.
            gc = inp.guard_contact
            trail, lead = self._trailing_guard(), self._leading_guard()
            # after a yaw snap the arms' contact flags are their swing, not touches
            # (wrench.ArmRinging): PX4 over HIL, slot_guard, three guards read contact, the
            # leading one for 0.12 s out beyond the end - "back on the face" - and the
            # pivot went 0.45 m out into free air, twice
            ringing = inp.arms_ringing
            if gc is not None and self._square_sp is not None:
                # squaring turns the guards about the centre: their touches then say
                # nothing of the face's end (the face starts again when it is done)
                self._lead_touched, self._lead_lost_s, self._twist_s = False, 0.0, 0.0
            if gc is not None:
                self._lead_on_s = self._lead_on_s + inp.dt_s if gc[lead] else 0.0
                if gc[lead]:
                    self._lead_touched, self._lead_lost_s = True, 0.0
                elif self._lead_touched:
                    self._lead_lost_s += inp.dt_s
                # a held yaw twisted well away also says the leading guard lost its support
                # (the trailing guard's moment alone turns the vehicle), even while the
                # leading guard still touches something (the edge, or the far side of a gap)
                # (clockwise: the trailing guard's moment; only on a face followed a while)
                twisted = (self._yaw_hold is not None and self._lead_touched
                           and self._face_followed(pos)
                           and angle_diff(inp.yaw_rad, wrap_2pi(self._yaw_hold))
                           < -self.TWIST_RAD)
                self._twist_s = self._twist_s + inp.dt_s if twisted else 0.0
                # (continuous: not for good - on a curve the leading guard lifts while the
                # held normal catches up, and touches again: the face goes on). With the
                # axis normal the leading guard's loss counts only on a face followed a
                # while: just after a turn it bounces off the new face for a tick or two,
                # and taken for the face's end that held the whole face at PAST_END_F_N
                # (PX4 over HIL: 0.8 N instead of 1.17 N on one or two faces in three box
                # flights of five, each guard's share then under the mapper's
                # min_guard_force_n, the face mostly unmapped). The continuous normal keeps
                # the early end: it clears itself when the guard touches again, and a
                # generated circle gave up without it
                was_past = self._past_end
                # (axis: the leading guard back on the face, pushed from the face's side
                # for LEAD_ON_S with the body not twisted, says the face goes on too)
                back_on = bool(gc[lead]) and not ringing and (self.continuous or (
                    self._lead_on_s >= self.LEAD_ON_S and self._twist_s == 0.0
                    and self._pushed_by_face(inp, lead)))
                self._past_end = (self._past_end and not back_on) or (
                    self._lead_touched and self._lead_lost_s >= th.contact_lost_s
                    and (self.continuous or self._face_followed(pos))) or (
                    self._twist_s >= self.TWIST_S)
                if self._past_end and not was_past and not self.continuous:
                    self._end_path = RunningLine(self._face_frame[1] if self._face_frame
                                                 is not None else rot @ self.lam_b)
                trail_touch = bool(gc[trail]) and not ringing
            else:
                trail_touch = in_contact
            # (past the face's end the leading guard is out beyond the edge: a touch of it
            # then is not the face - PX4 over HIL: one tick of it as the trailing guard let
            # go put the pivot 0.28 m out in free air and the turn found no face)
            # (nor, on a face followed a while with the edge at the trailing guard, is a touch
            # pushing it from anywhere but the face's side: beyond a convex vertex, the
            # trailing guard still at the edge, the leading one swung round onto the next
            # face; taken for the face's edge, the pivot went round a point 0.26 m out along
            # the old face, 0.26 m off the next one, and turned 210 deg in free air)
            lead_touch = gc is not None and bool(gc[lead]) and not self._past_end and \
                not ringing and not (
                    self._edge_guard == trail and self._face_followed(pos)
                    and inp.guard_normal_body is not None
                    and not self._pushed_by_face(inp, lead))
            if trail_touch or lead_touch:
                # the edge is where the last guard to touch (the trailing one, normally)
                # leaves the face
                self._edge_guard = trail if trail_touch else lead
                # (the face line is learnt before the face's end; the fit takes the trailing
                # guard's centres past it too: it is on the face until the edge, and on a
                # 0.3 m face, the lead guard gone at once, that is most of what there is -
                # PX4 over HIL, slot_guard: a face frame 12 deg off the face put the pivot
                # 4.8 cm inside the block, and the mission gave up)
                self._edge_w = self._edge_from_guard(pos, rot, self._edge_guard, inp.bend_rad,
                                                     settled and not self._past_end,
                                                     fit=settled)
            if lead_touch and settled:
                # (once conformed: rolling round a short face's end before that, the lead
                # guard's edge, in a frame not yet the face's, was 6 cm beyond it)
                self._lead_edge_w = self._edge_from_guard(pos, rot, lead, inp.bend_rad, False)
            if trail_touch and self._face_goes_on(
                    self._guard_centre_w(pos, rot, trail, inp.bend_rad), lead, trail):
                # the "end" was none: the face goes on under the trailing guard well past
                # where the leading guard left it (the body turned off the face lifts the
                # leading guard: generated rooms, 22 deg off a wall, its loss read as the
                # end, the rest slid along unaligned with a light touch, and the room's
                # corner read as a gap at the end of it). Back to following the face.
                self._past_end, self._lead_touched, self._lead_lost_s = False, False, 0.0
                self._twist_s, self._lead_edge_w, self._end_path = 0.0, None, None
            if settled and self.lost_s >= th.contact_lost_s and not (
                    self._edge_w is not None and self._slide_to_the_lead_edge(pos, rot, inp)):
                if self._edge_w is not None:
                    self._start_pivot(inp, pos, events)
                else:
                    self._start_recover(inp.t_s, pos, inp.yaw_rad, events, "contact lost",
                                        Event.CONTACT_LOST)
                return
        if self._face_start_xy is None:
            self._face_start_xy = pos.copy()
        elif self._face_frame is not None and not self._past_end and self._face_followed(pos):
            # a face followed this far is one to come back to after a recovery
            self.good_cn_world, self.good_lam_world = self._face_frame
        squaring = self._square_sp is not None
        adv = 0.0 if squaring else \
            self._lambda_advance(self.ctl.traverse_speed_m_s, inp.dt_s, pos, rot)
        f_des = self.PAST_END_F_N if self._past_end else th.f_des_n
        self._contact_setpoint(pos, rot, f, adv, inp.dt_s,
                               0.0 if squaring else self.ctl.traverse_speed_m_s, f_des)
        if squaring:
            self.yaw_sp = self._square_step(inp)
        elif self.thesis_turning or not (settled or self._squared_face):
            # compliant: conform to the wall (two-point contact), also after a pivot, which
            # may end with the leading guard on the next face before the vehicle is square
            self.yaw_sp = yaw_des
            self._yaw_hold = None
            if self._concave_face and not self.continuous:
                self.yaw_adm.offset(self._balance_guards(inp))
        else:
            self.yaw_sp = self._aligned_yaw(inp, pos, in_contact)

    def _square_check(self, inp: FsmInput, f: np.ndarray, f_n: float, pos: np.ndarray,
                      rot: np.ndarray) -> None:
        """snamd, axis mode: square the body to a face touched far off its C_n axis.

        The axis normal is exact on a wall the body is square to; the compliant yaw
        conforms to it after an impact within ~20 deg. Further off it can turn the wrong
        way, and lambda then runs into the face or away from it. Measured (lock-step,
        generated worlds): a rectangle's vertex touched head-on, the body twisted 38 deg
        off the pushing force, lambda ran into the block, wedged 3 s, a false concave
        corner and a pivot into free air; a room's wall touched 41 deg off the axis, the
        leading guard never on it, its "end" read 0.9 s later, 28 % of the room unmapped.
        The face's normal is the pressing force's direction (the expected sliding friction
        taken out, as continuous mode measures it), averaged with time constant
        ``SQUARE_TAU_S`` while every touching guard is pushed from the C_n side (within
        ``SQUARE_SIDE_DEG``: in a concave corner the wall behind pushes too, and the sum
        points between the walls). Held ``SQUARE_S`` more than ``SQUARE_DEG`` off C_n on
        the face's first ``SQUARE_WITHIN_M``, the vehicle stops, turns the body by that angle
        and starts the face again, once per face.
        """
        if self._square_sp is not None or self._squared_face or self._past_end or \
                self._face_reach_m(pos) >= self.SQUARE_WITHIN_M:
            return
        gc, gn = inp.guard_contact, inp.guard_normal_body
        one_face = gc is not None and gn is not None and bool(np.any(gc)) and all(
            float(gn[i] @ self.cn_b) <= -self._square_side_cos
            for i in range(len(gc)) if gc[i])
        if not one_face or f_n < self.th.f_release_n:
            self._square_s = 0.0
            return
        meas = self._pushed_normal_b(f, f_n)
        m_w = rot @ (meas / max(float(np.linalg.norm(meas)), 1e-9))
        if self._square_s == 0.0:
            self._square_w = m_w
        else:
            self._square_w = self._square_w + (inp.dt_s / self.SQUARE_TAU_S) * (
                m_w - self._square_w)
        self._square_s += inp.dt_s
        cw, mw = rot @ self.cn_b, self._square_w
        err = angle_between(cw, mw)
        if self._square_s >= self.SQUARE_S and abs(err) >= math.radians(self.SQUARE_DEG):
            base = self.yaw_adm.value_unwrapped
            self._square_target = base + angle_diff(inp.yaw_rad + err, wrap_2pi(base))
            self._square_sp, self._square_t0 = base, inp.t_s

    def _square_step(self, inp: FsmInput) -> float:
        """The squaring turn's yaw setpoint, at ``SQUARE_RATE_RAD_S``; once the body is
        there (or ``SQUARE_MAX_S`` on) the face starts again, squared."""
        assert self._square_sp is not None
        step = self.SQUARE_RATE_RAD_S * inp.dt_s
        self._square_sp += min(max(self._square_target - self._square_sp, -step), step)
        self.yaw_adm.offset(angle_diff(self._square_sp, self.yaw_adm.value_unwrapped))
        sp = self._square_sp
        there = self._square_sp == self._square_target and abs(
            angle_diff(inp.yaw_rad, wrap_2pi(self._square_target))) <= math.radians(
            self.SQUARE_DONE_DEG)
        if there or inp.t_s - self._square_t0 >= self.SQUARE_MAX_S:
            self._reset_traversal(inp.t_s)
            self._squared_face = True
        return sp

    SQUARE_DEG = 20.0            # a face this far off the C_n axis is squared to
    SQUARE_S = 0.3               # ... the force's direction held that long
    SQUARE_WITHIN_M = 0.4        # ... on the face's first metres
    SQUARE_TAU_S = 0.2
    SQUARE_SIDE_DEG = 60.0       # a touching guard pushed from further off: another wall
    _square_side_cos = math.cos(math.radians(SQUARE_SIDE_DEG))
    SQUARE_RATE_RAD_S = 0.8
    SQUARE_DONE_DEG = 4.0
    SQUARE_MAX_S = 2.0

    def _face_followed(self, pos: np.ndarray) -> bool:
        """The current face has been followed at least ``GOOD_FACE_M``."""
        return self._face_reach_m(pos) >= self.GOOD_FACE_M

    def _face_reach_m(self, pos: np.ndarray) -> float:
        """The farthest the vehicle has been from where the current face began.

        The farthest, not the distance now: a curve followed round comes back to where
        it began (a pillar, one lap: 0.3 m from the face's start after 4.4 m of it, the
        face's first 0.4 m again, so it was squared to: a 56 deg turn off the pillar)."""
        if self._face_start_xy is None:
            return 0.0
        self._face_far_m = max(self._face_far_m,
                               float(np.linalg.norm(pos - self._face_start_xy)))
        return self._face_far_m

    def _reset_traversal(self, t: float) -> None:
        self.face_id = getattr(self, "face_id", -1) + 1
        self.lost_s = 0.0
        self.lam_carrot = 0.0
        self._lead_pos = None
        self._yaw_hold: float | None = None
        self._path: list[tuple[float, float]] = []
        self._edge_w: np.ndarray | None = None
        self._lead_edge_w: np.ndarray | None = None
        self._edge_guard = self._trailing_guard() if self.cn else 0
        self._face_n: float | None = None
        self._face_frame: tuple[np.ndarray, np.ndarray] | None = None
        self._face_fit: RunningLine | None = None
        self._lead_touched = False
        self._lead_lost_s = 0.0
        self._lead_on_s = 0.0
        self._past_end = False
        self._end_path: RunningLine | None = None
        self._twist_s = 0.0
        self._hit_s = None
        self._guard_ahead_s, self._ahead_on_face = 0.0, False
        self._face_start_xy: np.ndarray | None = None
        self._face_far_m = 0.0
        self._square_w = np.zeros(2)
        self._square_s = 0.0
        self._square_sp: float | None = None
        self._square_target = self._square_t0 = 0.0
        self._squared_face = False
        self._concave_face = False
        self._bal_rad = 0.0
        self._curve_k = 0.0
        self._curve_pos: np.ndarray | None = None
        self._curve_turn_rad = 0.0
        self._curve_face_rad = 0.0
        self.t_state = t

    def _guard_centre_w(self, pos: np.ndarray, rot: np.ndarray, guard: int,
                        bend_rad: np.ndarray | None = None) -> np.ndarray:
        """Guard ``guard``'s centre, world frame, for the arms' bends (rest when None)."""
        return pos + rot @ self.geom.guard_centres_body_m(bend_rad)[guard]

    def _edge_from_guard(self, pos: np.ndarray, rot: np.ndarray, guard: int,
                         bend_rad: np.ndarray | None, learn: bool,
                         fit: bool = False) -> np.ndarray:
        """Where the face ends, if it ends now: the point of the face line at one guard
        radius from the guard's centre, on the side it came from.

        A guard's spring unloads as the guard passes the edge, so the guard follows the
        edge round for a few centimetres before it lets go; its rim point along C_n is then
        beyond the edge, but its centre stays one radius from the edge itself. The face
        line is learnt (``learn``) while the guard slides on it in steady contact.
        """
        g = self.geom
        c_w = self._guard_centre_w(pos, rot, guard, bend_rad)
        # the face's own frame, fixed when the face is first learnt (the body itself may be
        # deflected, and turning the frame about the world origin would move the line)
        if self._face_frame is None and learn:
            # fixed once the vehicle has conformed to the face (settled traversal)
            self._face_frame = (rot @ self.cn_b, rot @ self.lam_b)
            self._face_fit = RunningLine(self._face_frame[1])
        cn_w, lam_w = self._face_frame if self._face_frame is not None else (
            rot @ self.cn_b, rot @ self.lam_b)
        rim_n = float(c_w @ cn_w) + g.guard_radius_m
        if learn:
            self._face_n = rim_n if self._face_n is None else \
                self._face_n + self.FACE_LEARN_GAIN * (
                    min(rim_n, self._face_n + self.FACE_CREEP_M) - self._face_n)
        if (learn or fit) and self._face_fit is not None:
            self._face_fit.add(c_w)
        face_n = self._face_n if self._face_n is not None else rim_n
        line = self._fitted_face(cn_w, lam_w)
        if line is not None:
            # the face as the touching guard's centres drew it, one radius further on
            cn_w, lam_w, face_n = line
        depth = min(max(face_n - float(c_w @ cn_w), 0.0), g.guard_radius_m)
        back = math.sqrt(max(g.guard_radius_m**2 - depth**2, 0.0))
        s_edge = float(c_w @ lam_w) - back
        return s_edge * lam_w + face_n * cn_w

    FACE_FIT_SPAN_M = 0.1

    def _fitted_face(self, cn_w: np.ndarray, lam_w: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The face line fitted to the touching guard's centres (C_n, lambda, the face's
        offset along C_n; world), once they span ``FACE_FIT_SPAN_M``; else None.

        The face frame is the body's when the face was first learnt, and the body is not
        always square to the face then: 6 deg off, the line taken along it ended 10 cm
        off the face 1 m on (lock-step box, seed 8: the pivot 10 cm beyond the east face,
        a false concave corner after the turn, a corner 0.2 m unmapped; corners seeds 3
        and 4 the same). A guard in contact keeps its centre one radius from the face, so
        the line through the centres is the face's direction wherever the body points.
        """
        if self._face_fit is None or self._face_fit.span < self.FACE_FIT_SPAN_M:
            return None
        fit = self._face_fit.fit()
        if fit is None:
            return None
        (c0, u), _ = fit
        u = u if float(u @ lam_w) >= 0.0 else -u
        n = np.array([u[1], -u[0]])
        n = n if float(n @ cn_w) >= 0.0 else -n
        return n, u, float(c0 @ n) + self.geom.guard_radius_m

    def _face_fit_spread_m(self) -> float:
        """RMS distance of the face fit's points from its line (inf with no fit)."""
        fit = None if self._face_fit is None else self._face_fit.fit()
        return math.inf if fit is None else fit[1] * self._face_fit.span * self.UNIFORM_SD

    EDGE_SHORT_M = 0.05
    SLIDE_TO_EDGE_S = 3.0

    def _pushed_by_face(self, inp: FsmInput, guard: int) -> bool:
        """The arm model says the face (the C_n side) pushes ``guard``, not a wall ahead:
        its contact normal within ``AHEAD_GUARD_DEG`` of -C_n."""
        gn = inp.guard_normal_body
        return gn is not None and float(gn[guard] @ self.cn_b) < -self._ahead_cos

    def _face_goes_on(self, trail_centre_w: np.ndarray, lead: int, trail: int) -> bool:
        """Axis normal, past the face's end, the trailing guard touching: has its centre
        gone on along a straight line for a guard spacing plus ``FACE_GOES_ON_M`` since the
        end was read? Then the face did not end there.

        A guard on a face keeps its centre one radius from it, so on a face that goes on the
        centre's path is a straight line (spread across it under ``STRAIGHT_RATIO`` of the
        spread along). At a true end the trailing guard reaches the edge within a guard
        spacing and rolls round it onto the next face: its path bends (even round a shallow
        vertex it keeps touching, so a touch alone does not tell; generated heptagon, 51 deg
        turns)."""
        if self._end_path is None or not self._past_end:
            return False
        self._end_path.add(trail_centre_w)
        c = self.geom.guard_centres_body_m()
        spacing = float((c[lead] - c[trail]) @ self.lam_b)
        if self._end_path.span < spacing + self.FACE_GOES_ON_M:
            return False
        fit = self._end_path.fit()
        return fit is not None and fit[1] <= self.STRAIGHT_RATIO

    def _slide_to_the_lead_edge(self, pos: np.ndarray, rot: np.ndarray,
                                inp: FsmInput) -> bool:
        """Contact lost past the face's end: slide on (True) while the trailing guard is
        still short of where the leading guard left the face.

        The face's end is where the leading guard left it. When the contact goes with the
        trailing guard more than ``EDGE_SHORT_M`` short of that point, the face goes on
        under it: pivoting there swings the leading guard back into the same face, read as
        the next one (lock-step, corners: at a panel's end the leading guard's release
        bounced the vehicle off, the force fell under f_release with the trailing guard
        0.26 m short of the end, and a "next face" on the same panel, a false concave
        corner and a give-up followed, in 2 seeds of 10). Pivoting about the far point with
        the leading guard instead leaves the trailing guard beyond the end after the turn,
        off the far side of a thin wall. So the vehicle slides on with the light touch
        until the trailing guard's centre reaches the lead's edge (at most
        ``SLIDE_TO_EDGE_S``), and pivots there about that edge.
        """
        if not self._past_end or self._lead_edge_w is None or self._face_frame is None:
            return False
        lam_w = self._face_frame[1]
        s_lead = float(self._lead_edge_w @ lam_w)
        if float(self._edge_w @ lam_w) >= s_lead - self.EDGE_SHORT_M:
            return False                       # the trailing guard left where the lead did
        c_w = self._guard_centre_w(pos, rot, self._trailing_guard(), inp.bend_rad)
        if float(c_w @ lam_w) < s_lead and self.lost_s < self.SLIDE_TO_EDGE_S:
            return True
        self._edge_w, self._edge_guard = self._lead_edge_w, self._trailing_guard()
        return False

    def _aligned_yaw(self, inp: FsmInput, pos: np.ndarray, in_contact: bool) -> float:
        """snamd's traversal yaw: held, and turned only by the wall's measured direction.

        A compliant yaw spins the vehicle about its centre as soon as the leading guard rolls
        off the end of a wall, so both guards straddle the corner. Held, the vehicle slides
        on until the trailing guard reaches the corner and the pivot happens about it. A wall
        that is not square to the body shows in the path: in steady contact the centre keeps
        a fixed distance from the wall, so its drift towards C_n per metre along lambda is
        the tangent of the misalignment; the yaw is turned by that angle, slowly.
        """
        if self._yaw_hold is None:
            self._yaw_hold = self.yaw_adm.value_unwrapped
            self._yaw_target = self._yaw_hold
            self._fit_aligned = False
            self._yaw_int = 0.0
            self._path = []
        if not self._path:
            # the path's frame is fixed while it is recorded: axes turning with the held yaw
            # would turn about the world origin and fake a slope of |pos| x (yaw change)
            rot_h = rot_body_to_world(self._yaw_target)
            self._path_frame = (rot_h @ self.lam_b, rot_h @ self.cn_b)
        lam_w, cn_w = self._path_frame
        if self.continuous:
            # square the body to the held C_n: turn by the angle from its axis to it
            ax = AXES[self.cn]
            delta = angle_between(ax, self.cn_b)
            self._yaw_target = self._yaw_hold + angle_diff(inp.yaw_rad + delta,
                                                           wrap_2pi(self._yaw_hold))
        else:
            ff = None if self._fit_aligned or self._face_frame is None else \
                self._fitted_face(*self._face_frame)
            if ff is not None and self._face_fit_spread_m() <= self.FIT_ALIGN_SPREAD_M:
                # the first face line fitted to the touching guards' centres is the wall's
                # direction at once, whichever guard touches: the body is squared to it
                # (generated rooms: back on a wall 22 deg off it, the path's 8 deg per
                # 0.25 m had not squared the body when the leading guard lifted, 1.5 m on,
                # and the face read as ended). Once only, and only past what one path span
                # would turn (ALIGN_STEP_MAX_DEG): on a curve the fit is a chord's
                # direction, 2-4 deg behind the tangent, and taking it lost 6 % of a
                # generated ellipse; the path's slope follows the curve. And only from a
                # line: centres spread across it by more than FIT_ALIGN_SPREAD_M are the
                # conforming after an oblique impact (a heptagon at 45 deg incidence: 6 mm,
                # a 16 deg turn the wrong way, a false concave corner, a give-up). Past a
                # read end too: the line is the face's up to there, and a body 13 deg off
                # it lifts the leading guard, the end read then being a false one (box)
                self._fit_aligned = True
                u = ff[1]
                want = math.atan2(u[1], u[0]) - math.atan2(self.lam_b[1], self.lam_b[0])
                d = angle_diff(want, wrap_2pi(self._yaw_target))
                if abs(d) > math.radians(self.ALIGN_STEP_MAX_DEG):
                    self._yaw_target += d
                    self._path = []
            elif in_contact and not self._past_end:    # past the end the path says nothing
                self._path.append((float(pos @ lam_w), float(pos @ cn_w)))
            self._yaw_target += self._balance_guards(inp)
            curve = self._follow_curve(inp, pos) if self.ctl.follow_curves else 0.0
            if curve:
                # the curve's turn is made at once (not at ALIGN_RATE: a pillar of
                # r = 0.25 m asks 0.27 rad/s), and the path's slope then measures the curve
                # the turn follows, not a misaligned wall: its span starts again; nor is
                # the face line fitted through centres taken at other yaws then the wall's
                # direction (a chord, behind the turn: it would undo half of it)
                self._yaw_target += curve
                self._yaw_hold += curve
                self._curve_turn_rad += curve
                if abs(self._curve_turn_rad) > math.radians(self.ALIGN_DEADBAND_DEG):
                    self._path, self._curve_turn_rad = [], 0.0
                    self._fit_aligned = True
                # every FACE_TURN_DEG of the curve starts a new face, as the continuous
                # normal does: the mapper's straight filter judges a face by a line fitted
                # to all of it (a circle of r = 1.06 m followed as one face: 2.3 m of it
                # dropped as off the line), and the edge's face line is the face's own
                self._curve_face_rad += curve
                if abs(self._curve_face_rad) >= math.radians(self.FACE_TURN_DEG):
                    self.face_id += 1
                    self._curve_face_rad = 0.0
                    self._face_frame, self._face_n, self._face_fit = None, None, None
        if len(self._path) >= self.ALIGN_MIN_SAMPLES:
            sv = np.asarray(self._path)
            span = sv[:, 0].max() - sv[:, 0].min()
            if span >= self.ALIGN_SPAN_M:
                slope = np.polyfit(sv[:, 0] - sv[0, 0], sv[:, 1], 1)[0]
                alpha = math.atan(float(slope))
                if abs(alpha) > math.radians(self.ALIGN_DEADBAND_DEG):
                    lim = math.radians(self.ALIGN_STEP_MAX_DEG)
                    self._yaw_target = self._yaw_target - min(max(alpha, -lim), lim)
                self._path = []
        step = (self.CONTINUOUS_ALIGN_RATE_RAD_S if self.continuous
                else self.ALIGN_RATE_RAD_S) * inp.dt_s
        self._yaw_hold += min(max(self._yaw_target - self._yaw_hold, -step), step)
        # keep the admittance's state on the held yaw so a later release is smooth
        self.yaw_adm.offset(angle_diff(self._yaw_hold, self.yaw_adm.value_unwrapped))
        # a single guard's contact moment deflects the autopilot's soft yaw loop (~0.5 Nm
        # per rad on PX4-like gains): an integral on the yaw error takes the deflection out
        err = angle_diff(wrap_2pi(self._yaw_hold), inp.yaw_rad)
        lim = math.radians(self.YAW_I_MAX_DEG)
        self._yaw_int = min(max(self._yaw_int + self.YAW_I_PER_S * err * inp.dt_s, -lim), lim)
        return self._yaw_hold + self._yaw_int

    def _balance_guards(self, inp: FsmInput) -> float:
        """Axis mode: turn the held yaw to load a trailing guard that the face leaves light.

        Two guards on a flat face share the push only with the body square to it within a
        fraction of a degree: a guard's spring gives ~5 mm at 1.25 N and the guards are
        0.26 m apart, so 1 deg of yaw moves one 4.5 mm off the face. The path's own
        alignment leaves 2 deg alone (its dead band; the fit's noise). Measured (lock-step,
        generated rooms): after a concave corner the held yaw 1.2 deg off the new wall, the
        leading guard carried 1.0-1.4 N and the trailing one, in the corner, 0-0.3 N, under
        the mapper's gate: the wall's first 20 cm from the corner went unmapped. While the
        leading guard presses the face and the trailing one carries under ``BAL_RATIO`` of
        its force, the held yaw turns the trailing guard towards the face at
        ``BAL_RATE_DEG_S``, at most ``BAL_MAX_DEG`` on one face. Only that way: a light
        leading guard is how a face's end begins. On a face begun at a concave corner,
        from the switch on (the compliant yaw's state is turned while it settles), at
        ``BAL_CONCAVE_RATE_DEG_S`` up to ``BAL_CONCAVE_MAX_DEG``: at an acute corner (a
        109 deg turn) the 90 deg axis switch leaves the body 19 deg off the new wall,
        under the squaring's threshold, and the trailing guard off it while the compliant
        yaw conformed by 11 deg in 1 s (rooms: 20 cm unmapped 16 cm from the corner). Not
        elsewhere: on a convex curve the trailing guard is light because the surface turns
        away behind it, and loading it turns lambda off the curve ahead.
        Returns the turn to make this tick [rad].
        """
        gf, gc = inp.guard_f_body_n, inp.guard_contact
        if gf is None or gc is None or self._past_end or inp.arms_ringing:
            return 0.0
        lead, trail = self._leading_guard(), self._trailing_guard()
        f_lead = float(np.linalg.norm(gf[lead]))
        f_trail = float(np.linalg.norm(gf[trail]))
        if not gc[lead] or f_lead < self.th.f_release_n or f_trail >= self.BAL_RATIO * f_lead:
            return 0.0
        concave = self._concave_face
        room = math.radians(self.BAL_CONCAVE_MAX_DEG if concave else self.BAL_MAX_DEG) \
            - abs(self._bal_rad)
        if room <= 0.0:
            return 0.0
        sign = self._turn_towards_wall(trail)
        rate = self.BAL_CONCAVE_RATE_DEG_S if concave else self.BAL_RATE_DEG_S
        step = min(math.radians(rate) * inp.dt_s, room)
        self._bal_rad += sign * step
        return sign * step

    def _turn_towards_wall(self, guard: int) -> float:
        """The sign of the yaw turn that moves ``guard``'s centre towards C_n: a turn by
        +d moves it by d * (-c_y, c_x)."""
        c = self.geom.guard_centres_body_m()[guard]
        return 1.0 if float(np.array([-c[1], c[0]]) @ self.cn_b) > 0.0 else -1.0

    def _follow_curve(self, inp: FsmInput, pos: np.ndarray) -> float:
        """Axis mode: turn the held yaw with a curved wall, keeping both guards on it.

        On a face the two guards on the C_n side share the push; on a convex curve the
        surface falls away ahead of the body, the leading guard unloads, and with the yaw
        held it lifts after ~0.25 m (a pillar of r = 0.5 m): read as a face's end, the
        vehicle pivoted every 0.6 rad, 3 s at 0.5 N per pivot, the push falling to 0.5 N
        before each (``benchmarks/curve_force.py``: mean 0.96 N, RMS error 0.39 N against
        1.25 N). With the body's C_n axis through the centre of curvature the two guards
        are loaded alike. So, per metre slid along lambda, the held yaw is turned by
        ``CURVE_KP`` x the guards' imbalance ``(f_trail - f_lead) / (f_trail + f_lead)``,
        towards the light guard, plus a curvature learnt by integrating that imbalance
        over the distance (``CURVE_KI``, clamped to ``CURVE_MAX_RAD_M``): on a circle it
        becomes the curve's own (1 / the centre's orbit radius) and the imbalance goes to
        zero; on a face it stays near zero. Per metre, not per second: wedged on a vertex
        head-on the guards are unequal and the vehicle does not move; turning by time
        spun it 35 deg there. Only while both guards touch, and not past the face's end:
        a face's end lifts the leading guard within a few centimetres, too soon for the
        integral to turn the body a degree, and then the end is the pivot's (reset with
        the face). Opt-in (``control.follow_curves``): lock-step, ten seeds of the thesis'
        worlds, the leading guard unloading as it rolls over a face's end turned the body
        a few degrees there; on the box 2 seeds mapped a corner 2 cm long (area accuracy
        94.6 %, 98.7 %), on slot_guard the slot's faces were less covered (88-91 %, was
        94 %) and 1 seed gave up. Other gains did no better: 5 rad/m left one box seed at
        98.7 % and slot_guard 9/10; without the integral 5 rad/m lost the pillar (RMS error
        0.38 N) and 8 rad/m still cost slot_guard. Nor did holding each turn back 2 cm of
        slide and dropping those pending (and what they taught the curvature) when the end
        is read: box 10/10 at 99.07-99.36 %, slot_guard 10/10 (faces 90-95 % covered),
        the pillars as before, but the world suite fell from 296 to 289/300 (7 lost,
        4 of them concave); 4 cm and more of delay lost the pillar (0.36-0.39 N), the loop
        has no slack; turning back the last 8-12 cm of turns at the end left slot_guard
        worse. Returns the turn to make this tick [rad]."""
        prev, self._curve_pos = self._curve_pos, pos.copy()
        gf, gc = inp.guard_f_body_n, inp.guard_contact
        if gf is None or gc is None or self._past_end or inp.arms_ringing or prev is None:
            return 0.0
        lead, trail = self._leading_guard(), self._trailing_guard()
        if not (gc[lead] and gc[trail]):
            return 0.0
        ds = max(float((pos - prev) @ (rot_body_to_world(inp.yaw_rad) @ self.lam_b)), 0.0)
        f_lead = float(np.linalg.norm(gf[lead]))
        f_trail = float(np.linalg.norm(gf[trail]))
        e = (f_trail - f_lead) / max(f_trail + f_lead, self.th.f_release_n)
        lim = self.CURVE_MAX_RAD_M
        self._curve_k = min(max(self._curve_k + self.CURVE_KI * e * ds, -lim), lim)
        return self._turn_towards_wall(lead) * (self.CURVE_KP * e + self._curve_k) * ds

    CURVE_KP = 8.0                 # rad per metre slid, per unit of guard imbalance
    CURVE_KI = 70.0                # rad per metre slid per metre, per unit of imbalance
    CURVE_MAX_RAD_M = 3.0          # the learnt curvature's clamp (r ~ 0.25 m)
    BAL_RATIO = 0.3                # a trailing guard lighter than this share of the lead's
    BAL_RATE_DEG_S = 1.0
    BAL_MAX_DEG = 3.0              # the most one face's balancing turns the held yaw
    BAL_CONCAVE_MAX_DEG = 20.0     # ... on a face begun at a concave corner
    BAL_CONCAVE_RATE_DEG_S = 5.0
    YAW_I_PER_S = 0.7
    YAW_I_MAX_DEG = 15.0           # the yaw integral's clamp
    ALIGN_MIN_SAMPLES = 10         # path samples before a slope is fitted
    ALIGN_DEADBAND_DEG = 2.0       # a smaller wall angle is left alone
    ALIGN_STEP_MAX_DEG = 8.0       # the largest turn one fitted span may ask for
    ALIGN_SPAN_M = 0.25
    ALIGN_RATE_RAD_S = 0.15
    FIT_ALIGN_SPREAD_M = 0.002     # the face fit squares the body only if this straight
    UNIFORM_SD = 1.0 / math.sqrt(12.0)   # the standard deviation of points spread evenly, per span

    def _start_pivot(self, inp: FsmInput, pos: np.ndarray, events: list[MissionEvent]) -> None:
        """The face ended: pivot clockwise about its edge, where the guard last touched.

        The pivot guard is the trailing one, which left the face last, at its edge: turning
        about it swings the leading guard through the free space beyond the edge on to the
        next face, and lifts the trailing guard off the old one.
        """
        # start from the measured yaw (unwrapped next to the admittance's state)
        yaw0 = self.yaw_adm.value_unwrapped + angle_diff(inp.yaw_rad, self.yaw_adm.value_unwrapped)
        self.yaw_adm.offset(yaw0 - self.yaw_adm.value_unwrapped)
        rot0 = rot_body_to_world(yaw0)
        p = self._edge_w
        self._pivot_w = p
        # the centre relative to the edge, in the body frame, as it is now (the pivot guard
        # may already have rolled some way round the edge: any rim point can be the pivot),
        # pressed 1 cm further onto the edge
        guard = self._edge_guard
        c_w = self._guard_centre_w(pos, rot0, guard)
        to_edge = p - c_w
        n = float(np.linalg.norm(to_edge))
        press = to_edge / n * self.PIVOT_PRESS_M if n > 1e-6 else np.zeros(2)
        self._pivot_rb = rot0.T @ (pos + press - p)
        self._pivot_guard = guard
        events.append(MissionEvent(EventKind.CORNER, f"wall ended: pivot about "
                                   f"({p[0]:.3f}, {p[1]:.3f})"))
        self._start_turning(inp.t_s, -1.0, events, "wall ended", Event.WALL_ENDED)

    GOOD_FACE_M = 0.2
    LEAD_ON_S = 0.1                # axis: the leading guard back on the face this long
    FACE_GOES_ON_M = 0.1           # axis: the trailing guard this far past the lead's edge
    STRAIGHT_RATIO = 0.03          # ... on a straight line: spread across / along at most
    FACE_LEARN_GAIN = 0.05         # per tick, the face line's running estimate
    FACE_CREEP_M = 0.002           # the most it may move outwards per tick
    NEXT_FACE_S = 0.3              # a blocked yaw or a press held this long: the next face
    LEAD_TOUCH_S = 0.04            # the leading guard touching this long: the next face
    FIRM_DEADBANDS = 2.0           # ... or at once, bent this many arm deadbands
    RECOVER_ARRIVED_M = 0.03
    RECOVER_PHASE_S = 6.0          # each recovery phase's time bound
    PROGRESS_CELLS_RESET = 20      # new cells in contact that forgive past recoveries
    PROGRESS_TURN_DEG = 10.0       # continuous: the held normal turning this far is progress
    TWIST_RAD = math.radians(10.0)
    TWIST_S = 0.2
    RECOVER_SEARCH_M = 0.6
    PIVOT_PRESS_M = 0.01
    PAST_END_F_N = 0.8
    PIVOT_PUSH_N = 0.6
    YAW_BLOCKED_RAD = math.radians(10.0)
    BLOCKED_RATE = 0.5             # of psi_dot_c: turning slower than this, the yaw is held

    def _turn(self, inp: FsmInput, f: np.ndarray, pos: np.ndarray, rot: np.ndarray,
              dt: float, events: list[MissionEvent]) -> None:
        th = self.th
        step = th.turn_rate_rad_s * dt
        self.turned_rad += step
        self.turn_yaw += self.turn_sign * step
        # keep the admittance's state on the commanded yaw so Traversal resumes smoothly
        self.yaw_adm.offset(angle_diff(self.turn_yaw, self.yaw_adm.value_unwrapped))
        self.yaw_sp = self.turn_yaw
        if self.thesis_turning:
            cn = contact_normal_from_force(f, th.f_turn_contact_n)
            if cn is not None:
                self._start_traversal(inp.t_s, cn, events, "force above f_psi0", Event.NEXT_FACE)
                self._bumpless(pos, rot)
            elif self.turned_rad >= math.radians(th.turn_max_deg):
                self._start_traversal(inp.t_s, self.cn or "+X", events, "turn limit",
                                      Event.TURN_LIMIT)
            else:
                # x_sp(k) = x_sp(k-1) in the frame that yaws about the point: the vehicle
                # turns about the face point it was released from (see _start_thesis_turn)
                self.sp_xy = self._pivot_w + rot_body_to_world(self.turn_yaw) @ self._pivot_rb
            return
        f_n = -float(f @ self.cn_b)
        if self.turned_rad >= math.radians(th.turn_min_deg):
            # the next face stops the rotation about the edge (the body lags the commanded
            # yaw), or presses the guard harder than the pivot does
            # (blocked: the body not turning; one that lags but turns, catching up, is not:
            # lock-step box, a corner's turn begun with the body still yawing the other way
            # off the face lagged 17-40 deg while it turned at 0.36 rad/s, and the "next
            # face" 45 deg into the turn was free air)
            lagging = angle_diff(inp.yaw_rad, self.turn_yaw) > self.YAW_BLOCKED_RAD and (
                self.turn_sign * inp.yaw_rate_rad_s < self.BLOCKED_RATE * th.turn_rate_rad_s)
            self._blocked_s = self._blocked_s + dt if lagging else 0.0
            blocked = self._blocked_s >= self.NEXT_FACE_S
            self._press_s = self._press_s + dt if f_n > th.f_turn_contact_n else 0.0
            # the leading guard pushed from the C_n side: the next face (pushed from ahead
            # it is only touching an edge or a wall's end on the way round)
            # (a bend just past the arm's deadband counts only held for LEAD_TOUCH_S: one
            # sample of it is the arm's noise - PX4 over HIL, slot_guard: -1.0 deg, 3 sigma
            # of the BNO055's, ended a turn 48 deg short in free air; a bend of twice the
            # deadband counts at once - a first touch often bounces off the face; and no
            # touch while the arms swing after a yaw snap, wrench.ArmRinging)
            li = self._leading_guard()
            touch = inp.guard_contact is not None and bool(inp.guard_contact[li]) and (
                not inp.arms_ringing) and (inp.guard_normal_body is None
                or float(inp.guard_normal_body[li] @ self.cn_b) < -0.5)
            self._lead_touch_s = self._lead_touch_s + dt if touch else 0.0
            firm = inp.bend_rad is None or \
                abs(float(np.nan_to_num(inp.bend_rad[li]))) >= self._firm_bend_rad
            lead = touch and (firm or self._lead_touch_s >= self.LEAD_TOUCH_S - 1e-9)
            if blocked or lead or self._press_s >= self.NEXT_FACE_S:
                self._start_traversal(inp.t_s, self.cn, events,
                                      "next face: yaw blocked" if blocked else
                                      "next face: leading guard touches" if lead else
                                      "next face: force above f_psi0", Event.NEXT_FACE)
                self._bumpless(pos, rot)
                return
        if self.turned_rad >= math.radians(th.turn_max_deg):
            self._start_recover(inp.t_s, pos, inp.yaw_rad, events,
                                f"turned {th.turn_max_deg:g} deg without contact",
                                Event.TURN_FAILED)
            return
        # the pivot: the centre orbits the corner so the trailing guard stays on it
        rot_sp = rot_body_to_world(self.turn_yaw)
        arm = rot_sp @ self._pivot_rb
        self.sp_xy = self._pivot_w + arm
        rate = self.turn_sign * th.turn_rate_rad_s
        self.vel_ff = rate * np.array([-arm[1], arm[0]])
        self.yaw_rate_ff = rate
        if self.ctl.force_feedforward:
            # keep the pivot guard on the edge: push from its centre towards the edge, gently
            c_w = self._guard_centre_w(pos, rot, self._pivot_guard)
            d = self._pivot_w - c_w
            n = float(np.linalg.norm(d))
            if n > 1e-6:
                self.acc_ff = (self.PIVOT_PUSH_N / self.cfg.vehicle.mass_kg) * d / n

    def _recover(self, inp: FsmInput, pos: np.ndarray, events: list[MissionEvent]) -> None:
        cn_w, lam_w = self.good_cn_world, self.good_lam_world
        near = np.linalg.norm(pos - self.recover_target) < self.RECOVER_ARRIVED_M
        timeout = inp.t_s - self.recover_t > self.RECOVER_PHASE_S
        if self.recover_phase == 1 and (near or timeout):
            self.recover_phase = 2
            self.recover_t = inp.t_s
            self.recover_target = self.recover_target + self._recover_skip_m * lam_w
        elif self.recover_phase == 2 and (near or timeout):
            self.contact_adm.reset()
            self.cn = None
            if self._recover_aim:
                self._search_last_touch(inp.t_s, pos, events)
                return
            self._start_exploration(inp.t_s, pos, cn_w, events, "recovered, back to the wall",
                                    Event.RECOVERED)
            # the wall should be about where it was: searching much further is pointless
            self._explore_limit_m = self.ms.recover_backoff_m + self.RECOVER_SEARCH_M
            return
        # hold the yaw; move the setpoint towards the target at most d_step ahead
        self.sp_xy = self.recover_target.copy()

"""SnamFsm on hand-built input sequences (no physics).

Signs (snamd/fsm.py): ``f`` is the force the obstacle exerts on the vehicle, body frame
(x forward, y left), so a wall in front reads f_x < 0; C_n is the body side the obstacle is
on; lambda is C_n rotated +90 deg (the wall on the right). Each test feeds positions, yaws,
yaw rates, forces and guard contacts tick by tick and checks the setpoints as physical
quantities: where they are relative to the vehicle and the wall, and which way the yaw goes.
Where a vehicle is needed it is a perfect tracker: the next position and yaw are the last
setpoint's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from snamd.config import config_from_dict
from snamd.frames import angle_diff, rot_body_to_world, wrap_2pi
from snamd.fsm import AXES, MOVE_DIRECTION, FsmInput, FsmOutput, SnamFsm, contact_normal_from_force
from snamd.types import EndReason, State
from snamd.vehicle import VehicleGeometry

DT = 0.02
FRONT = (True, False, False, True)        # both front guards touch (a wall on +X)
NONE = (False, False, False, False)
FL, RL, RR, FR = 0, 1, 2, 3                # guards, counter-clockwise from the front left


def rot90(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


class Drive:
    """Feeds one SnamFsm tick by tick at 50 Hz; remembers the vehicle's pose."""

    def __init__(self, profile: str = "snamd", pos=(1.0, 2.0), yaw: float = 0.0,
                 t0: float = 0.0, **sections):
        self.cfg = config_from_dict(sections, profile)
        self.fsm = SnamFsm(self.cfg)
        self.th = self.cfg.thresholds
        self.geom = VehicleGeometry(self.cfg.vehicle)
        self.t0 = t0
        self.k = 0
        self.pos = np.asarray(pos, float)
        self.yaw = float(yaw)
        self.out: FsmOutput | None = None

    @property
    def t(self) -> float:
        return self.t0 + self.k * DT

    @property
    def rot(self) -> np.ndarray:
        return rot_body_to_world(self.yaw)

    def step(self, f=(0.0, 0.0), yaw_rate: float = 0.0, gc=None, pos=None,
             yaw: float | None = None, bend=None, normals=None,
             ringing: bool = False, gf=None) -> FsmOutput:
        if pos is not None:
            self.pos = np.asarray(pos, float)
        if yaw is not None:
            self.yaw = float(yaw)
        self.out = self.fsm.step(FsmInput(
            self.t, DT, self.pos.copy(), self.yaw, yaw_rate, np.asarray(f, float),
            None if gc is None else np.asarray(gc, bool), bend,
            None if normals is None else np.asarray(normals, float), ringing,
            None if gf is None else np.asarray(gf, float)))
        self.k += 1
        return self.out

    def track(self) -> None:
        """A perfect vehicle: it is where it was told to be, at the yaw it was told."""
        self.pos = self.out.setpoint_xy_m.copy()
        self.yaw = float(self.out.yaw_sp_rad)

    def move(self, body_vec) -> np.ndarray:
        """The position moved by ``body_vec`` (body frame of the current yaw)."""
        return self.pos + self.rot @ np.asarray(body_vec, float)

    def sp_body(self, out: FsmOutput | None = None) -> np.ndarray:
        """Setpoint minus position, in the body frame."""
        out = out or self.out
        return self.rot.T @ (out.setpoint_xy_m - self.pos)

    def to_traversal(self, f=(-2.0, 0.0), gc=None, explore_ticks: int = 3) -> FsmOutput:
        for _ in range(explore_ticks):
            assert self.step().state == State.EXPLORATION
        out = self.step(f=f, gc=gc)
        assert out.state == State.TACTILE_TRAVERSAL
        return out


def critically_damped_step(wn: float, t: float) -> float:
    """Unit step response of eq 3.7 with zeta = 1 (exact at the samples: ZOH input)."""
    return 1.0 - math.exp(-wn * t) * (1.0 + wn * t)


# --------------------------------------------------------------------------- C_n, lambda


@pytest.mark.parametrize(("side", "force", "lam"), [
    ("+X", (-2.0, 0.0), "+Y"),        # wall in front pushes back: f_x < 0
    ("-X", (2.0, 0.0), "-Y"),         # wall behind pushes forward
    ("+Y", (0.0, -2.0), "-X"),        # wall on the left pushes right
    ("-Y", (0.0, 2.0), "+X"),         # wall on the right pushes left
])
def test_contact_normal_and_move_direction_table(side, force, lam):
    f = np.array(force)
    assert contact_normal_from_force(f, 1.5) == side
    assert contact_normal_from_force(f, 1.5, side[1]) == side          # CollisionNormal
    assert contact_normal_from_force(f, 1.5, "Y" if side[1] == "X" else "X") is None
    # C_n is the side the obstacle is on: the obstacle's force points away from it
    assert AXES[side] @ f == pytest.approx(-2.0)
    # Algorithm 3's table, lambda = C_n rotated +90 deg ...
    assert MOVE_DIRECTION[side] == lam
    np.testing.assert_array_equal(rot90(AXES[side]), AXES[lam])
    # ... so the wall is on the right of the direction of travel (C_n clockwise of lambda)
    assert cross(AXES[lam], AXES[side]) == -1.0


def test_contact_normal_thresholds_and_axis_selection():
    assert contact_normal_from_force(np.array([-1.5, 0.0]), 1.5) is None     # strictly above
    assert contact_normal_from_force(np.array([-1.5 - 1e-9, 0.0]), 1.5) == "+X"
    # the dominant component decides without an axis ...
    assert contact_normal_from_force(np.array([-1.6, -1.7]), 1.5) == "+Y"
    assert contact_normal_from_force(np.array([1.7, -1.6]), 1.5) == "-X"
    # ... with one, only that component counts, however large the other
    assert contact_normal_from_force(np.array([-3.0, -1.6]), 1.5, "Y") == "+Y"
    assert contact_normal_from_force(np.array([-3.0, 1.4]), 1.5, "Y") is None
    assert set(MOVE_DIRECTION) == set(MOVE_DIRECTION.values()) == set(AXES)


# --------------------------------------------------------------------------- Algorithm 1


def test_thesis_exploration_setpoint_is_d_step_ahead_on_the_line():
    """X_sp = x + d_step along the body x of the start; Y_sp(k) = Y_sp(k-1): the lateral
    offset of the line is held, so a vehicle pushed sideways is led back onto it."""
    yaw = 0.5
    d = Drive("thesis", pos=(1.0, 2.0), yaw=yaw)
    out = d.step()
    assert out.state == State.EXPLORATION and d.fsm.end_reason is None
    assert out.events[0] == "state IDLE -> EXPLORATION (mission start)"
    line_o, line_d = np.array([1.0, 2.0]), d.rot @ [1.0, 0.0]
    np.testing.assert_allclose(d.sp_body(), [0.25, 0.0], atol=1e-12)
    for k, lateral in enumerate((0.0, 0.05, -0.12, 0.2)):
        out = d.step(pos=line_o + 0.03 * (k + 1) * line_d + lateral * rot90(line_d))
        assert out.state == State.EXPLORATION
        rel = out.setpoint_xy_m - line_o
        assert cross(line_d, rel) == pytest.approx(0.0, abs=1e-12)         # on the line
        assert (out.setpoint_xy_m - d.pos) @ line_d == pytest.approx(d.th.d_step_m)
        np.testing.assert_allclose(d.sp_body(), [0.25, -lateral], atol=1e-12)
        assert out.yaw_sp_rad == pytest.approx(yaw, abs=1e-12)             # nothing turns it
        assert not out.vel_ff_xy_m_s.any() and not out.acc_ff_xy_m_s2.any()
        assert out.contact_normal is None and out.move_dir is None
    # pushed further off the line than d_step: eq 3.11 clips the way back to d_step
    out = d.step(pos=d.pos + 0.4 * rot90(line_d))
    np.testing.assert_allclose(d.sp_body(), [0.25, -0.25], atol=1e-12)


def test_snamd_exploration_carrot_moves_at_the_explore_speed():
    yaw = 2.0
    d = Drive("snamd", pos=(-1.0, 0.5), yaw=yaw)
    v = d.cfg.control.explore_speed_m_s
    line_d = d.rot @ [1.0, 0.0]
    for n in range(1, 80):                       # a vehicle that does not move yet
        out = d.step()
        assert d.sp_body() == pytest.approx([min(n * v * DT, d.th.d_step_m), 0.0], abs=1e-12)
        np.testing.assert_allclose(out.vel_ff_xy_m_s, v * line_d, atol=1e-15)
        assert out.yaw_sp_rad == pytest.approx(yaw, abs=1e-12)
    # a vehicle overtaking its carrot: the carrot is never behind it
    out = d.step(pos=d.pos + 1.0 * line_d)
    assert d.sp_body() == pytest.approx([0.0, 0.0], abs=1e-12)
    out = d.step()
    assert d.sp_body() == pytest.approx([v * DT, 0.0], abs=1e-12)
    assert out.state == State.EXPLORATION


def test_thesis_exploration_tests_the_yaw_rate_before_the_force():
    for sign in (1.0, -1.0):
        d = Drive("thesis")
        d.step()
        out = d.step(f=(-3.0, 0.0), yaw_rate=0.5 * sign)     # both triggers at once
        assert out.state == State.TACTILE_TURNING and out.contact_normal is None
        out = d.step()                                        # the turn follows the spike
        assert angle_diff(out.yaw_sp_rad, 0.0) == pytest.approx(
            sign * d.th.turn_rate_rad_s * DT, abs=1e-12)
    d = Drive("thesis")
    d.step()
    assert d.step(yaw_rate=-0.39).state == State.EXPLORATION           # below psi_dot_0
    assert d.step(yaw_rate=0.4).state == State.EXPLORATION             # strictly above
    # snamd has no yaw-rate test in Exploration: the force decides
    d = Drive("snamd")
    d.step()
    out = d.step(f=(-3.0, 0.0), yaw_rate=0.5)
    assert out.state == State.TACTILE_TRAVERSAL and out.contact_normal == "+X"


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
@pytest.mark.parametrize(("force", "side"), [((-1.6, 0.3), "+X"), ((1.6, -0.3), "-X"),
                                             ((0.3, -1.6), "+Y"), ((-0.3, 1.6), "-Y")])
def test_exploration_force_above_f0_on_either_axis_starts_traversal(profile, force, side):
    yaw = 0.7
    d = Drive(profile, pos=(3.0, -1.0), yaw=yaw)
    for _ in range(3):
        d.step(f=(-1.45, 1.45))             # 2.05 N in all, but neither axis above f_0
        assert d.out.state == State.EXPLORATION
    out = d.step(f=force)
    assert out.state == State.TACTILE_TRAVERSAL
    assert out.contact_normal == side and out.move_dir == MOVE_DIRECTION[side]
    assert f"first contact at ({d.pos[0]:.3f}, {d.pos[1]:.3f})" in out.events
    assert f"contact normal {side}, move direction {MOVE_DIRECTION[side]}" in out.events
    np.testing.assert_array_equal(d.fsm.first_contact_xy, d.pos)
    # the obstacle is where C_n says: the world direction of C_n opposes the force
    assert (d.rot @ AXES[side]) @ (d.rot @ np.asarray(force)) < -1.5
    assert out.face_id == 1


# --------------------------------------------------------------------------- Algorithm 2


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_thesis_turning_in_free_space_turns_on_the_spot_and_ramps_the_yaw(sign):
    """A spike in Exploration (no face yet): the point to yaw about is the centre itself."""
    yaw0 = 1.0
    d = Drive("thesis", pos=(0.5, -0.3), yaw=yaw0)
    for _ in range(3):
        d.step()
    out = d.step(yaw_rate=0.45 * sign)                          # the spike
    assert out.state == State.TACTILE_TURNING
    assert "yaw rate above psi_dot_0" in out.events[-1]
    np.testing.assert_allclose(out.setpoint_xy_m, d.pos, atol=1e-12)    # held where it is
    step = d.th.turn_rate_rad_s * DT
    for n in range(1, 101):
        # the yaw rate the turn itself produces (psi_dot_c = 0.26 < psi_dot_0): the
        # pseudo-code's per-tick test would reverse the turn here; it keeps its direction
        out = d.step(yaw_rate=d.th.turn_rate_rad_s * sign, yaw=d.out.yaw_sp_rad)
        assert out.state == State.TACTILE_TURNING
        np.testing.assert_allclose(out.setpoint_xy_m, (0.5, -0.3), atol=1e-12)
        assert angle_diff(out.yaw_sp_rad, yaw0) == pytest.approx(sign * n * step, abs=1e-9)
        assert not out.vel_ff_xy_m_s.any() and out.yaw_rate_ff_rad_s == 0.0
    # f_0 < |f| < f_psi0: not yet
    assert d.step(f=(0.0, 1.55), yaw=d.out.yaw_sp_rad).state == State.TACTILE_TURNING
    yaw_last = d.out.yaw_sp_rad
    # above f_psi0: Traversal, C_n from the force (pushed to +y: the obstacle is on -Y)
    out = d.step(f=(0.0, 1.65), yaw=yaw_last)
    assert out.state == State.TACTILE_TRAVERSAL
    assert out.contact_normal == "-Y" and out.move_dir == "+X"
    assert "force above f_psi0" in out.events[-1]
    # the ramp stops there: the yaw admittance takes over from the commanded yaw and
    # settles on the vehicle's yaw
    for _ in range(50):
        out = d.step(f=(0.0, 1.65), yaw=yaw_last)
    assert angle_diff(out.yaw_sp_rad, yaw_last) == pytest.approx(0.0, abs=1e-3)


def test_thesis_turning_from_traversal_yaws_about_the_face_point():
    """At an edge the vehicle yaws about the point of the face in front of its centre
    (the bounding-box edge, 0.21 m along C_n): its setpoint orbits that point at the
    bounding-box distance, never further out; the old world-fixed hold of the last
    Traversal setpoint (d_step past the edge) swung it 0.3-0.5 m out from the box."""
    yaw0 = 0.2
    d = Drive("thesis", yaw=yaw0)
    d.to_traversal()                                    # C_n = +X: the face in front
    for _ in range(5):
        d.step(f=(-1.6, 0.0))
    trav_sp = d.out.setpoint_xy_m.copy()
    p = d.pos + d.cfg.vehicle.bbox_half_m * (d.rot @ AXES["+X"])      # the face point
    out = d.step(f=(-0.2, 0.0), yaw_rate=-0.45)       # pivoting about an edge, clockwise
    assert out.state == State.TACTILE_TURNING and d.fsm.turn_sign == -1.0
    assert np.linalg.norm(trav_sp - p) > 0.25           # where the old hold flew it
    for _ in range(int(round(math.radians(90.0) / (d.th.turn_rate_rad_s * DT)))):
        out = d.step(yaw_rate=-0.3)
        d.track()
        r = out.setpoint_xy_m - p
        assert np.linalg.norm(r) == pytest.approx(d.cfg.vehicle.bbox_half_m, abs=1e-9)
        # the centre stays behind the face point as seen from the vehicle's heading
        heading = rot_body_to_world(out.yaw_sp_rad) @ AXES["+X"]
        assert float(-r @ heading) == pytest.approx(d.cfg.vehicle.bbox_half_m, abs=1e-9)
    turned = angle_diff(out.yaw_sp_rad, yaw0)
    assert turned == pytest.approx(-math.radians(90.0), abs=math.radians(0.5))


@pytest.mark.parametrize("from_traversal", [False, True])
def test_thesis_turning_gives_up_after_180_deg(from_traversal):
    yaw0 = 0.3
    d = Drive("thesis", yaw=yaw0)
    if from_traversal:
        d.to_traversal(f=(0.0, -2.0))                  # C_n = +Y
    else:
        d.step()
    d.step(yaw_rate=0.5)
    assert d.out.state == State.TACTILE_TURNING
    step = d.th.turn_rate_rad_s * DT
    n = 0
    while d.out.state == State.TACTILE_TURNING:
        d.step()
        n += 1
        assert n < 700
    out = d.out
    assert out.state == State.TACTILE_TRAVERSAL and "turn limit" in out.events[-1]
    turned = n * step
    assert math.pi <= turned < math.pi + step          # about 180 deg (the text)
    assert angle_diff(out.yaw_sp_rad, wrap_2pi(yaw0 + n * step)) == pytest.approx(0.0,
                                                                                abs=1e-9)
    assert out.contact_normal == ("+Y" if from_traversal else "+X")


# --------------------------------------------------------------------------- Algorithm 3


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
def test_concave_corner_ahead_switches_c_n_and_lambda(profile):
    yaw = 0.9
    d = Drive(profile, yaw=yaw)
    d.to_traversal()
    for _ in range(10):
        out = d.step(f=(-1.6, 0.0))
        assert out.contact_normal == "+X" and out.move_dir == "+Y" and not out.corner
    face = out.face_id
    # the left wall arrives, ahead along lambda = +Y: it pushes the vehicle to -y
    out = d.step(f=(-1.2, -1.8))
    assert out.contact_normal == "+Y" and out.move_dir == "-X"
    assert out.corner and out.prev_contact_normal == "+X" and out.face_id == face + 1
    assert "contact normal +X -> +Y (concave corner)" in out.events
    for _ in range(5):
        out = d.step(f=(-1.2, -1.8))
        assert out.contact_normal == "+Y" and not out.corner and out.face_id == face + 1
    # it now moves along -X (away from the old wall) with the new wall on its right
    assert d.sp_body()[0] < 0.0
    lam_w, cn_w = d.rot @ AXES["-X"], d.rot @ AXES["+Y"]
    assert cross(lam_w, cn_w) == pytest.approx(-1.0)


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
def test_force_from_behind_does_not_switch_c_n(profile):
    """Along lambda's axis, but from behind (the old wall of a corner just turned, still in
    the thesis' moving average): ignored in both profiles."""
    d = Drive(profile, yaw=-0.4)
    d.to_traversal()
    d.step(f=(-1.6, 0.0))
    face = d.out.face_id
    for _ in range(20):
        out = d.step(f=(-1.6, 2.5))            # pushed to +y: something on -Y, behind
        assert out.state == State.TACTILE_TRAVERSAL
        assert out.contact_normal == "+X" and out.move_dir == "+Y"
        assert not out.corner and out.face_id == face
        assert d.sp_body()[1] > 0.0            # still moving along +Y
    assert not any("concave" in e for e in out.events)


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
def test_interaction_setpoint_holds_f_des(profile):
    """Eq 3.9 along C_n: too little force moves the setpoint into the wall, too much moves
    it out; at rest the offset is (f_des - f) / K (thesis K = 24.5, snamd K = 2)."""
    offsets = {}
    for df in (-0.25, 0.0, 0.25):
        d = Drive(profile, yaw=1.3, mission={"stuck_time_s": 600.0})
        d.to_traversal()
        f_n = d.th.f_des_n + df
        for _ in range(750):                   # 15 s, several time constants
            d.step(f=(-f_n, 0.0))
        assert d.out.contact_normal == "+X"
        offsets[df] = d.sp_body()[0]           # along C_n = +X: into the wall
    k = d.cfg.control.contact_adm_k
    assert offsets[-0.25] == pytest.approx(0.25 / k, rel=1e-4)        # f < f_des: in
    assert offsets[0.0] == pytest.approx(0.0, abs=1e-5)
    assert offsets[0.25] == pytest.approx(-0.25 / k, rel=1e-4)        # f > f_des: out


def test_thesis_lambda_advance_is_d_step_from_the_current_position():
    yaw = 2.5
    d = Drive("thesis", yaw=yaw)
    d.to_traversal()
    lam_w = d.rot @ AXES["+Y"]
    for k in range(30):
        out = d.step(f=(-1.25, 0.0), pos=d.pos + 0.004 * (k % 3) * lam_w)
        assert d.sp_body()[1] == pytest.approx(d.th.d_step_m, abs=1e-12)
        assert not out.vel_ff_xy_m_s.any() and not out.acc_ff_xy_m_s2.any()   # no ff


def test_snamd_lambda_carrot_moves_at_the_traverse_speed():
    d = Drive("snamd", yaw=-2.0, mission={"stuck_time_s": 600.0})
    d.to_traversal()
    v = d.cfg.control.traverse_speed_m_s
    lam_w = d.rot @ AXES["+Y"]
    for n in range(1, 121):                     # the vehicle held back: the carrot leads
        out = d.step(f=(-1.25, 0.0))
        assert d.sp_body()[1] == pytest.approx(min(n * v * DT, d.th.d_step_m), abs=1e-12)
        np.testing.assert_allclose(out.vel_ff_xy_m_s, v * lam_w, atol=1e-15)
    lead = d.sp_body()[1]
    for _ in range(20):                         # a vehicle moving at that speed: steady lead
        d.step(f=(-1.25, 0.0), pos=d.pos + v * DT * lam_w)
        assert d.sp_body()[1] == pytest.approx(lead, abs=1e-12)
    d.step(f=(-1.25, 0.0), pos=d.pos + 0.5 * lam_w)   # one that overtakes it
    assert d.sp_body()[1] == pytest.approx(0.0, abs=1e-12)


def test_snamd_contact_force_feed_forward():
    """f_des straight into the wall as PX4 acceleration, plus the expected sliding friction
    along lambda; both fade with the contact (share f_n / f_release)."""
    d = Drive("snamd", yaw=0.6, mission={"stuck_time_s": 600.0})
    d.to_traversal()
    m, mu = d.cfg.vehicle.mass_kg, d.cfg.wrench.contact_friction
    cn_w, lam_w = d.rot @ AXES["+X"], d.rot @ AXES["+Y"]
    for f_n in (2.0, 1.25, 0.4, 0.2):
        acc = d.step(f=(-f_n, 0.0)).acc_ff_xy_m_s2
        share = min(f_n / d.th.f_release_n, 1.0)
        assert acc @ cn_w == pytest.approx(share * d.th.f_des_n / m, abs=1e-12)
        assert acc @ lam_w == pytest.approx(share * mu * f_n / m, abs=1e-12)
    # the thesis has none
    t = Drive("thesis", yaw=0.6)
    t.to_traversal()
    assert not t.step(f=(-2.0, 0.0)).acc_ff_xy_m_s2.any()


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
def test_setpoint_stays_within_d_step_of_the_vehicle(profile):
    """Eq 3.11 on every tick, whatever the inputs: |sp - pos| <= d_step per body axis."""
    rng = np.random.default_rng(7)
    d = Drive(profile, pos=(0.0, 0.0), yaw=0.0)
    seen = set()
    sp = d.pos.copy()
    hold = 0
    for _ in range(3000):
        if hold == 0:                           # inputs held for a random while
            hold = int(rng.integers(1, 40))
            f = rng.normal(0.0, 1.5, 2) if rng.random() < 0.7 else np.zeros(2)
            gc = tuple(bool(b) for b in rng.random(4) < 0.5)
        hold -= 1
        # a sluggish, jolted vehicle, and sometimes a big jump (a collision)
        jump = rng.normal(0.0, 0.3, 2) if rng.random() < 0.02 else np.zeros(2)
        out = d.step(f=f, yaw_rate=float(rng.normal(0.0, 0.3)), gc=gc,
                     pos=d.pos + 0.2 * (sp - d.pos) + rng.normal(0.0, 0.005, 2) + jump,
                     yaw=wrap_2pi(d.yaw + float(rng.normal(0.0, 0.03))))
        seen.add(out.state)
        if out.state == State.DONE:
            break
        sp = out.setpoint_xy_m
        assert np.all(np.abs(d.sp_body()) <= d.th.d_step_m + 1e-9), (out.state, d.sp_body())
        assert 0.0 <= out.yaw_sp_rad < 2 * math.pi
    assert {State.EXPLORATION, State.TACTILE_TRAVERSAL, State.TACTILE_TURNING} <= seen


def test_a_new_faces_own_push_along_lambda_while_conforming_is_not_a_concave_corner():
    """Just after a face is touched (a turn's end) the body is not yet square to it, and
    the face's push shows along -lambda too: 35 deg off, 2.4 N read as (-2.0, -1.4) N.
    While it conforms (contact_settle_s) a wall ahead is a push from ahead that outweighs
    the face's; afterwards Algorithm 3's test of the lambda component alone holds again."""
    d = Drive("snamd", yaw=0.9)
    d.to_traversal()
    for _ in range(10):
        out = d.step(f=(-2.0, -1.6))
        assert out.contact_normal == "+X" and not out.corner
    out = d.step(f=(-1.2, -1.8))                 # a wall ahead, conforming or not
    assert out.contact_normal == "+Y" and out.corner
    e = Drive("snamd", yaw=0.9)
    e.to_traversal()
    for _ in range(int(e.th.contact_settle_s / DT) + 1):
        out = e.step(f=(-1.6, 0.0))
        assert out.contact_normal == "+X"
    out = e.step(f=(-2.0, -1.6))                 # settled: the lambda component decides
    assert out.contact_normal == "+Y" and out.corner


# --------------------------------------------------------------------------- snamd: face end


def follow_face(d: Drive, seconds: float, f_n: float = 1.25, gc=FRONT,
                speed: float | None = None) -> FsmOutput:
    """Slide along lambda (= +Y body, C_n = +X) at ``speed``, pressing with ``f_n``."""
    v = d.cfg.control.traverse_speed_m_s if speed is None else speed
    for _ in range(int(round(seconds / DT))):
        out = d.step(f=(-f_n, 0.0), gc=gc, pos=d.move([0.0, v * DT]))
        if out.state != State.TACTILE_TRAVERSAL:
            return out
    return out


def rim_point_w(d: Drive, guard: int) -> np.ndarray:
    """Where guard ``guard`` touches a wall on +X (rest geometry), world frame."""
    c = d.geom.guard_centres_body_m()[guard]
    return d.pos + d.rot @ (c + d.geom.guard_radius_m * AXES["+X"])


STEP_M = 0.0024                              # a tick at the traverse speed, 0.12 m/s


def trail_to_the_end(d: Drive) -> np.ndarray:
    """The leading (front-left) guard has just left the face at its end: the trailing
    (front-right) one slides on to the same point, a guard spacing along lambda, and
    leaves there. Returns its rim point at its last touch."""
    c = d.geom.guard_centres_body_m()
    edge = None
    for _ in range(int(math.ceil((c[FL][1] - c[FR][1]) / STEP_M))):
        out = d.step(f=(-1.0, 0.0), gc=(False, False, False, True), pos=d.move([0, STEP_M]))
        assert out.state == State.TACTILE_TRAVERSAL
        edge = rim_point_w(d, FR)
    return edge


def run_to_pivot(yaw0: float = 0.4, **sections):
    """A face followed for 2 s; its end: the leading (front-left) guard leaves, then the
    trailing (front-right) one, where the leading one did. Returns the drive (pivot just
    started) and the trailing guard's rim point at its last touch."""
    d = Drive("snamd", pos=(1.0, 2.0), yaw=yaw0, **sections)
    d.to_traversal(gc=FRONT)
    assert d.fsm._leading_guard() == FL and d.fsm._trailing_guard() == FR
    out = follow_face(d, 2.0)
    assert out.state == State.TACTILE_TRAVERSAL
    edge = trail_to_the_end(d)
    for _ in range(10):
        out = d.step(f=(0.0, 0.0), gc=NONE, pos=d.move([0, 0.0024]))
        if out.state == State.TACTILE_TURNING:
            return d, edge, out
    raise AssertionError("no pivot")


def test_snamd_face_end_light_touch_when_the_leading_guard_leaves():
    d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
    d.to_traversal(gc=FRONT)
    out = follow_face(d, 2.0)
    m = d.cfg.vehicle.mass_kg
    cn_w = d.rot @ AXES["+X"]
    assert out.acc_ff_xy_m_s2 @ cn_w == pytest.approx(d.th.f_des_n / m)
    pushes = []
    for _ in range(10):                          # the front-left guard has left the face
        out = d.step(f=(-1.0, 0.0), gc=(False, False, False, True), pos=d.move([0, 0.0024]))
        assert out.state == State.TACTILE_TRAVERSAL and out.contact_normal == "+X"
        pushes.append(out.acc_ff_xy_m_s2 @ cn_w * m)
    # after contact_lost_s (0.1 s, 5 ticks) it presses lightly (0.8 N), so the trailing
    # guard's moment does not twist the vehicle round the edge before it gets there
    n_full = sum(1 for p in pushes if p == pytest.approx(d.th.f_des_n))
    assert 4 <= n_full <= 6
    assert all(p == pytest.approx(d.fsm.PAST_END_F_N) for p in pushes[n_full:])
    assert d.th.f_des_n > d.fsm.PAST_END_F_N


def test_a_leading_guard_bouncing_off_a_new_face_is_not_its_end():
    """Just after a turn the leading guard touches the new face and bounces off it for a
    tick or two while the trailing one holds. Taken for the face's end, that held the whole
    face at the light touch (PX4 over HIL: 0.8 N, most of the face unmapped); on a face
    not yet followed GOOD_FACE_M it is not its end, and the push stays f_des."""
    d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
    d.to_traversal(gc=FRONT)
    m = d.cfg.vehicle.mass_kg
    cn_w = d.rot @ AXES["+X"]
    for _ in range(3):                           # both guards on the new face
        d.step(f=(-1.2, 0.0), gc=FRONT, pos=d.move([0, 0.0024]))
    pushes = []
    for _ in range(10):                          # the leading guard bounces off for 0.2 s
        out = d.step(f=(-1.2, 0.0), gc=(False, False, False, True), pos=d.move([0, 0.0024]))
        assert out.state == State.TACTILE_TRAVERSAL
        pushes.append(out.acc_ff_xy_m_s2 @ cn_w * m)
    assert not d.fsm._past_end
    assert all(p == pytest.approx(d.th.f_des_n) for p in pushes[1:]), pushes
    out = follow_face(d, 2.0)                    # the face goes on: its end still ends it
    pushes = []
    for _ in range(10):
        out = d.step(f=(-1.0, 0.0), gc=(False, False, False, True), pos=d.move([0, 0.0024]))
        pushes.append(out.acc_ff_xy_m_s2 @ cn_w * m)
    assert d.fsm._past_end and pushes[-1] == pytest.approx(d.fsm.PAST_END_F_N)


def test_contact_lost_short_of_where_the_leading_guard_left_slides_on_to_it():
    """The face ends where the leading guard left it. Lock-step, corners: at a panel's end
    the leading guard's release bounced the vehicle off and the force fell under
    f_release with the trailing guard 0.26 m short of the end; pivoting there swung the
    leading guard back into the same panel. Now the vehicle slides on, its setpoint
    pressing back towards the face, until the trailing guard's centre reaches the lead's
    edge, and pivots there, about that edge, with the trailing guard."""
    d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
    d.to_traversal(gc=FRONT)
    follow_face(d, 2.0)
    lead_edge = rim_point_w(d, FL)               # the leading guard's rim, its last touch
    lam_w = d.rot @ AXES["+Y"]
    for _ in range(8):                           # the trailing guard holds for 2 cm more
        d.step(f=(-1.0, 0.0), gc=(False, False, False, True), pos=d.move([0, STEP_M]))
    assert d.fsm._past_end
    c_fr = d.geom.guard_centres_body_m()[FR]
    n = 0
    while True:                                  # all contact gone
        out = d.step(f=(0.0, 0.0), gc=NONE, pos=d.move([0, STEP_M]))
        n += 1
        trail_s = float((d.pos + d.rot @ c_fr) @ lam_w)
        if out.state != State.TACTILE_TRAVERSAL:
            break
        assert trail_s < float(lead_edge @ lam_w) + STEP_M
        assert (out.setpoint_xy_m - d.pos) @ (d.rot @ AXES["+X"]) > 0.0   # back to it
        assert n * DT < d.fsm.SLIDE_TO_EDGE_S + 0.1
    assert out.state == State.TACTILE_TURNING
    assert trail_s >= float(lead_edge @ lam_w) - STEP_M
    assert n * DT > 1.5                          # slid the 0.2 m on, not pivoted at once
    np.testing.assert_allclose(d.fsm._pivot_w, lead_edge, atol=1e-3)
    assert d.fsm._pivot_guard == FR


def test_a_short_face_seen_askew_is_fitted_through_the_trailing_guards_centres():
    """A 0.35 m face just after a turn, the body 12 deg off it, the leading guard gone at
    once: only the trailing guard follows it, and the face line learnt before the face's
    end (settled, 0.12-0.2 m) spans too little to fit. PX4 over HIL, slot_guard: the line
    along the askew body put the pivot 4.8 cm inside the block. The fit takes the trailing
    guard's centres past the face's end as well (it is on the face until the edge): the
    pivot lies on the true face line."""
    yaw0, tilt = 0.4, math.radians(12.0)
    d = Drive("snamd", pos=(1.0, 2.0), yaw=yaw0 + tilt)     # the body 12 deg off the face
    lam_f = rot_body_to_world(yaw0) @ AXES["+Y"]
    cn_f = rot_body_to_world(yaw0) @ AXES["+X"]
    r = d.geom.guard_radius_m
    trail_only = (False, False, False, True)
    d.to_traversal(gc=FRONT)
    c_fr = d.geom.guard_centres_body_m()[FR]
    face_point = d.pos + d.rot @ c_fr + r * cn_f          # where the trailing guard touches
    for _ in range(3):
        d.step(f=(-1.2, 0.0), gc=FRONT, pos=d.pos + STEP_M * lam_f)
    for _ in range(int(0.35 / STEP_M)):                   # the face, under the trailing guard
        out = d.step(f=(-1.2, 0.0), gc=trail_only, pos=d.pos + STEP_M * lam_f)
        assert out.state == State.TACTILE_TRAVERSAL
    assert d.fsm._past_end
    for _ in range(10):
        out = d.step(f=(0.0, 0.0), gc=NONE, pos=d.pos + STEP_M * lam_f)
        if out.state == State.TACTILE_TURNING:
            break
    assert out.state == State.TACTILE_TURNING
    assert abs(float((d.fsm._pivot_w - face_point) @ cn_f)) < 0.005


def test_a_leading_guard_blip_past_the_face_end_does_not_move_the_edge():
    """Past the face's end the leading guard is out beyond the edge. PX4 over HIL: as the
    trailing guard let go, the leading arm read one tick of contact, the edge was taken
    from it, 0.28 m out in free air, and the turn about it never found the next face.
    The pivot stays where the trailing guard left the face."""
    d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
    d.to_traversal(gc=FRONT)
    follow_face(d, 2.0)
    edge = trail_to_the_end(d)
    assert d.fsm._past_end
    d.step(f=(0.0, 0.0), gc=(True, False, False, False), pos=d.move([0, 0.0024]))
    for _ in range(10):
        out = d.step(f=(0.0, 0.0), gc=NONE, pos=d.move([0, 0.0024]))
        if out.state == State.TACTILE_TURNING:
            break
    assert out.state == State.TACTILE_TURNING
    np.testing.assert_allclose(d.fsm._pivot_w, edge, atol=1e-9)


def test_arms_ringing_after_a_yaw_snap_are_not_the_face_going_on():
    """Past the face's end a guard slips off the edge and the held yaw snaps the body back
    (PX4 over HIL, slot_guard: 3.6 rad/s); every arm rings on its spring and reads contact
    for a few tenths of a second, the leading one pushed from the face's side, out beyond
    the end. While the arms ring (wrench.ArmRinging) that is not "back on the face": the
    end stands and the pivot is where the trailing guard left the face. The same touches
    with the arms settled clear the end."""
    lead_on = int(math.ceil(SnamFsm.LEAD_ON_S / DT)) + 1
    gn = np.zeros((4, 2))
    gn[FL] = gn[FR] = (-1.0, 0.0)
    for ringing, cleared in ((True, False), (False, True)):
        d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
        d.to_traversal(gc=FRONT)
        follow_face(d, 2.0)
        edge = trail_to_the_end(d)
        assert d.fsm._past_end
        for _ in range(lead_on + 1):
            d.step(f=(-1.25, 0.0), gc=(True, True, True, True), pos=d.move([0, STEP_M]),
                   normals=gn, ringing=ringing)
        assert (not d.fsm._past_end) is cleared, ringing
        if ringing:
            for _ in range(10):
                out = d.step(f=(0.0, 0.0), gc=NONE, pos=d.move([0, STEP_M]))
                if out.state == State.TACTILE_TURNING:
                    break
            assert out.state == State.TACTILE_TURNING
            np.testing.assert_allclose(d.fsm._pivot_w, edge, atol=1e-9)


def _past_a_read_end(turn_deg: float) -> tuple[Drive, list[bool]]:
    """A face followed 2 s, the leading guard lifts (the end is read), and the trailing
    guard slides on in contact a guard spacing plus FACE_GOES_ON_M and more: straight on
    (``turn_deg`` 0), or rolling round a vertex there onto a face turned away by
    ``turn_deg``. Returns the drive and past_end after each tick."""
    d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
    d.to_traversal(gc=FRONT)
    follow_face(d, 2.0)
    trail_only = (False, False, False, True)
    while not d.fsm._past_end:
        d.step(f=(-1.0, 0.0), gc=trail_only, pos=d.move([0, STEP_M]))
    c = d.geom.guard_centres_body_m()
    spacing = float(c[FL][1] - c[FR][1])
    r = d.geom.guard_radius_m
    vertex_s = spacing - 0.05                 # the trailing guard's centre reaches it here
    turn = math.radians(turn_deg)
    c0 = d.pos + d.rot @ c[FR]
    lam_w, cn_w = d.rot @ AXES["+Y"], d.rot @ AXES["+X"]
    hist = []
    n = int((spacing + d.fsm.FACE_GOES_ON_M + 0.05) / STEP_M)
    for k in range(1, n + 1):
        s_k = k * STEP_M
        if s_k <= vertex_s or turn == 0.0:
            centre = c0 + s_k * lam_w
        else:                                 # round the vertex (radius r), then along
            a = min((s_k - vertex_s) / r, turn)
            centre = c0 + vertex_s * lam_w + r * (math.sin(a) * lam_w
                                                  + (1 - math.cos(a)) * cn_w)
            rest = s_k - vertex_s - r * a
            if rest > 0:
                centre = centre + rest * (math.cos(turn) * lam_w + math.sin(turn) * cn_w)
        out = d.step(f=(-1.0, 0.0), gc=trail_only, pos=centre - d.rot @ c[FR])
        assert out.state == State.TACTILE_TRAVERSAL
        hist.append(bool(d.fsm._past_end))
    return d, hist


def test_a_face_that_goes_on_under_the_trailing_guard_was_not_ended():
    """The leading guard lifts off a face that goes on (the body turned off it: generated
    rooms, 22 deg off a wall after a recovery): its loss reads as the face's end, but the
    trailing guard then slides on along the same straight line a guard spacing plus
    FACE_GOES_ON_M: the face did not end, and is pressed at f_des again, not at the light
    touch of a face's end. Rolling round a vertex there instead (a heptagon's 51 deg, even
    a shallow 20 deg), the guard still touches but its path bends: the end stands."""
    d, hist = _past_a_read_end(0.0)
    c = d.geom.guard_centres_body_m()
    ticks = int((float(c[FL][1] - c[FR][1]) + d.fsm.FACE_GOES_ON_M) / STEP_M)
    assert all(hist[:ticks - 2]) and not hist[-1]
    for turn_deg in (51.4, 20.0):
        _, hist = _past_a_read_end(turn_deg)
        assert all(hist), turn_deg


def test_a_false_end_read_from_the_first_impact_is_cleared_as_the_face_goes_on():
    """The first impact bends the leading guard for a tick or two and it bounces off: once
    the face has been followed GOOD_FACE_M its loss reads as the end before the face frame
    is even learnt (generated rectangle, 42 deg incidence: the whole first face slid along
    at the light touch, 0.5 N, and left unmapped). The trailing guard, still on the face a
    guard spacing plus FACE_GOES_ON_M further, clears it."""
    d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
    d.to_traversal(gc=FRONT)
    for _ in range(2):                        # the impact: both guards, two ticks
        d.step(f=(-2.0, 0.0), gc=FRONT, pos=d.move([0, STEP_M]))
    trail_only = (False, False, False, True)
    c = d.geom.guard_centres_body_m()
    spacing = float(c[FL][1] - c[FR][1])
    ticks = 0
    while not d.fsm._past_end:
        out = d.step(f=(-1.25, 0.0), gc=trail_only, pos=d.move([0, STEP_M]))
        assert out.state == State.TACTILE_TRAVERSAL
        ticks += 1
        assert ticks < 500
    assert d.fsm._lead_edge_w is None         # the lead never touched a settled face
    n = int((spacing + d.fsm.FACE_GOES_ON_M) / STEP_M)
    for _ in range(n - 2):
        d.step(f=(-1.25, 0.0), gc=trail_only, pos=d.move([0, STEP_M]))
    assert d.fsm._past_end
    for _ in range(4):
        out = d.step(f=(-1.25, 0.0), gc=trail_only, pos=d.move([0, STEP_M]))
    assert out.state == State.TACTILE_TRAVERSAL and not d.fsm._past_end


def test_the_leading_guard_back_on_the_face_clears_a_read_end():
    """Past a read end, the leading guard touches again, pushed from the face's side (its
    arm's contact normal along -C_n) for LEAD_ON_S: the face goes on. Pushed from ahead
    (the far side of a gap) it does not."""
    lead_on = int(math.ceil(SnamFsm.LEAD_ON_S / DT)) + 1
    for normal, cleared in (((1.0, 0.0), True), ((0.0, 1.0), False)):
        d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
        d.to_traversal(gc=FRONT)
        follow_face(d, 2.0)
        for _ in range(6):                    # the lead lifts: the end is read
            d.step(f=(-1.0, 0.0), gc=(False, False, False, True), pos=d.move([0, STEP_M]))
        assert d.fsm._past_end
        gn = np.zeros((4, 2))
        gn[FL] = (-1.0 * normal[0], -1.0 * normal[1])
        gn[FR] = (-1.0, 0.0)
        for _ in range(lead_on):
            out = d.step(f=(-1.25, 0.0), gc=FRONT, pos=d.move([0, STEP_M]), normals=gn)
        assert out.state == State.TACTILE_TRAVERSAL
        assert d.fsm._past_end is not cleared, normal


def _lead_on_a_tilted_face(tilt: float, zigzag_m: float = 0.0) -> float:
    """The leading guard alone slides along a face ``tilt`` off the body's lambda (its
    centre one radius off the face, ``zigzag_m`` across it every other tick) for 2.5 s.
    Returns the held yaw's target turn."""
    yaw0 = 0.4
    d = Drive("snamd", pos=(1.0, 2.0), yaw=yaw0, mission={"stuck_time_s": 600.0})
    d.to_traversal(gc=FRONT)
    # the face runs along lambda turned by tilt towards C_n: the lead guard's centre slides
    # along it one radius off while the body, not yet turned, keeps its yaw
    u = d.rot @ np.array([math.sin(tilt), math.cos(tilt)])
    c_fl = d.geom.guard_centres_body_m()[FL]
    c0 = d.pos + d.rot @ c_fl
    lead_only = (True, False, False, False)
    v = d.cfg.control.traverse_speed_m_s
    across = d.rot @ AXES["+X"]
    for k in range(1, int(2.5 / DT)):
        yaw = float(d.out.yaw_sp_rad) if k > 1 else yaw0
        wiggle = zigzag_m * (1 if k % 2 else -1) * across
        d.step(f=(-1.25, 0.0), gc=lead_only, yaw=yaw,
               pos=c0 + k * v * DT * u + wiggle - rot_body_to_world(yaw) @ c_fl)
        assert d.out.state == State.TACTILE_TRAVERSAL
    return angle_diff(wrap_2pi(d.fsm._yaw_target), yaw0)


def test_snamd_squares_the_body_to_the_first_fitted_face_line():
    """Settled on a face 20 deg off the body (only the leading guard touches), the first
    face line fitted to the touching guard's centres turns the held yaw by the face's
    angle at once, not by the path's ALIGN_STEP_MAX_DEG per ALIGN_SPAN_M. Centres spread
    4 mm across their line are no line (the conforming after an oblique impact): only
    the path's steps turn it."""
    tilt = math.radians(20.0)
    # the lambda axis now runs along the face: yaw turned by -20 deg
    assert _lead_on_a_tilted_face(tilt) == pytest.approx(-tilt, abs=math.radians(2))
    assert abs(_lead_on_a_tilted_face(tilt, zigzag_m=0.004)) < math.radians(
        SnamFsm.ALIGN_STEP_MAX_DEG + 1.0)


def test_snamd_pivot_about_the_edge_with_the_trailing_guard():
    yaw0 = 0.4
    d, edge, out = run_to_pivot(yaw0)
    assert f"wall ended: pivot about ({edge[0]:.3f}, {edge[1]:.3f})" in out.events
    np.testing.assert_allclose(d.fsm._pivot_w, edge, atol=1e-9)
    # the edge is where the trailing guard's rim left the face: on the face line
    face_n = float(rim_point_w(d, FR) @ (d.rot @ AXES["+X"]))
    assert edge @ (d.rot @ AXES["+X"]) == pytest.approx(face_n, abs=1e-9)
    # the pivot: the centre's offset from the edge as it is now, pressed PIVOT_PRESS_M
    # further onto the edge (from the trailing guard's centre, which has slid on 12 mm past
    # the edge since it left it)
    c_b = d.geom.guard_centres_body_m()[FR]
    c_w0 = d.pos + d.rot @ c_b
    press = d.fsm.PIVOT_PRESS_M * (edge - c_w0) / np.linalg.norm(edge - c_w0)
    radius = float(np.linalg.norm(d.pos + press - edge))
    guard_to_edge = float(np.linalg.norm(c_w0 + press - edge))
    assert guard_to_edge < d.geom.guard_radius_m        # the rim is pressed onto the edge
    d.track()
    step = d.th.turn_rate_rad_s * DT
    yaw_start = d.yaw
    m = d.cfg.vehicle.mass_kg
    prev_sp = d.pos.copy()
    lock = None
    for n in range(1, 150):                     # ~45 deg, no contact yet
        out = d.step()
        assert out.state == State.TACTILE_TURNING
        sp = out.setpoint_xy_m
        arm = sp - edge
        # the centre orbits the edge at a fixed radius, locked to the (clockwise) yaw
        assert np.linalg.norm(arm) == pytest.approx(radius, abs=1e-6)   # (the face fit)
        rel_b = rot_body_to_world(out.yaw_sp_rad).T @ arm
        lock = rel_b if lock is None else lock
        np.testing.assert_allclose(rel_b, lock, atol=1e-9)
        assert angle_diff(out.yaw_sp_rad, yaw_start) == pytest.approx(-n * step, abs=1e-9)
        # velocity feed-forward: clockwise tangent, |v| = psi_dot_c r; yaw-rate ff likewise
        np.testing.assert_allclose(out.vel_ff_xy_m_s, -d.th.turn_rate_rad_s * rot90(arm),
                                   atol=1e-6)
        assert cross(arm, out.vel_ff_xy_m_s) < 0.0
        if n > 1:                               # (the first: from the traversal setpoint)
            np.testing.assert_allclose(out.setpoint_xy_m - prev_sp, out.vel_ff_xy_m_s * DT,
                                       atol=1e-5)
        assert out.yaw_rate_ff_rad_s == -d.th.turn_rate_rad_s
        # the gentle push keeping the pivot guard on the edge: towards the edge
        c_w = d.pos + d.rot @ d.geom.guard_centres_body_m()[FR]
        u = (edge - c_w) / np.linalg.norm(edge - c_w)
        np.testing.assert_allclose(out.acc_ff_xy_m_s2, d.fsm.PIVOT_PUSH_N / m * u, atol=1e-6)
        prev_sp = sp.copy()
        d.track()
        # a vehicle on the orbit keeps the trailing guard on the edge: its centre stays
        # where it was relative to the edge, pressed on
        c_w = d.pos + d.rot @ c_b
        assert np.linalg.norm(c_w - edge) == pytest.approx(guard_to_edge, abs=1e-6)
    assert angle_diff(d.yaw, yaw_start) == pytest.approx(-149 * step, abs=1e-9)   # ~44 deg


def test_snamd_pivot_goes_on_while_the_leading_guard_is_pushed_from_ahead():
    """Round a thin wall's end the leading guard brushes the end itself on the way: pushed
    from ahead (its normal along -lambda), that is no next face, and the turn goes on; the
    same guard pushed from the C_n side ends it."""
    d, edge, out = run_to_pivot(0.4)
    d.track()
    ahead = np.zeros((4, 2))
    ahead[0] = -AXES["+Y"]                      # front-left pushed back along -lambda
    for _ in range(400):
        out = d.step(gc=(True, False, False, False), normals=ahead)
        d.track()
        assert out.state == State.TACTILE_TURNING
        if d.fsm.turned_rad > math.radians(d.th.turn_min_deg) + 0.2:
            break
    side = np.zeros((4, 2))
    side[0] = -AXES["+X"]                       # now pushed from the C_n side
    # one tick of a bend just past the deadband is an arm's noise (PX4 over HIL: a 3-sigma
    # sample ended a turn 48 deg short in free air); held for LEAD_TOUCH_S it is the next
    # face; a firm bend (twice the deadband) is at once
    deadband = math.radians(d.cfg.wrench.arm_deadband_deg)
    faint = np.array([1.2 * deadband, 0.0, 0.0, 0.0])
    out = d.step(gc=(True, False, False, False), normals=side, bend=faint)
    assert out.state == State.TACTILE_TURNING
    d.track()
    out = d.step(gc=(False, False, False, False), normals=side, bend=0 * faint)
    d.track()
    for _ in range(round(SnamFsm.LEAD_TOUCH_S / DT) - 1):
        out = d.step(gc=(True, False, False, False), normals=side, bend=faint)
        assert out.state == State.TACTILE_TURNING
        d.track()
    out = d.step(gc=(True, False, False, False), normals=side, bend=faint)
    assert out.state == State.TACTILE_TRAVERSAL
    assert "next face: leading guard touches" in out.events[-1]
    d2, _, _ = run_to_pivot(0.4)
    d2.track()
    for _ in range(400):
        if d2.fsm.turned_rad > math.radians(d2.th.turn_min_deg) + 0.2:
            break
        d2.step()
        d2.track()
    out = d2.step(gc=(True, False, False, False), normals=side, bend=2.5 * faint)
    assert out.state == State.TACTILE_TRAVERSAL


def test_snamd_pivot_ends_when_the_leading_guard_touches_after_turn_min():
    d, edge, out = run_to_pivot(0.4)
    d.track()
    yaw_start = d.yaw
    face = out.face_id
    step = d.th.turn_rate_rad_s * DT
    n = 0
    while True:                                  # the leading guard touches all along
        out = d.step(gc=(True, False, False, False))
        n += 1
        if out.state != State.TACTILE_TURNING:
            break
        d.track()
        assert n < 400
    turned = n * step
    # not before turn_min (40 deg): the leading guard touching the edge itself early on
    # is not the next face
    assert math.radians(d.th.turn_min_deg) <= turned < math.radians(d.th.turn_min_deg) + 2 * step
    assert out.state == State.TACTILE_TRAVERSAL
    assert "next face: leading guard touches" in out.events[-1]
    assert out.contact_normal == "+X" and out.face_id == face + 1
    # the new face's lambda is the old one turned clockwise by the pivot
    lam_new = rot_body_to_world(d.yaw) @ AXES["+Y"]
    lam_old = rot_body_to_world(yaw_start) @ AXES["+Y"]
    assert math.atan2(cross(lam_old, lam_new), lam_old @ lam_new) == pytest.approx(
        -turned, abs=2 * step)
    # after a pivot the new face starts like any other: compliant for contact_settle_s
    # (the pivot may end with the leading guard on the next face before the vehicle is
    # square to it), so a body twisted 0.1 rad away is followed, not resisted
    yaw_hold = out.yaw_sp_rad
    d.track()
    moved = []
    for _ in range(10):
        out = d.step(f=(-1.25, 0.0), gc=FRONT, yaw=wrap_2pi(yaw_hold + 0.1))
        moved.append(angle_diff(out.yaw_sp_rad, yaw_hold))
    assert np.all(np.diff(moved) > 0) and 0.01 < moved[-1] < 0.1


@pytest.mark.parametrize("how", ["press", "blocked"])
def test_snamd_pivot_also_ends_on_a_press_or_a_blocked_yaw(how):
    d, _, _ = run_to_pivot(0.4)
    d.track()
    n = 0
    while d.out.state == State.TACTILE_TURNING:
        if how == "press":
            # the next face pushes the guard harder than f_psi0 along C_n
            d.step(f=(-1.7, 0.0))
            d.track()
        else:
            # the next face stops the rotation: the body stays at its yaw
            yaw = d.yaw
            d.step()
            d.track()
            d.yaw = yaw
        n += 1
        assert n < 400
    out = d.out
    turned = math.degrees(d.fsm.turned_rad)
    assert out.state == State.TACTILE_TRAVERSAL and out.contact_normal == "+X"
    if how == "press":
        assert "next face: force above f_psi0" in out.events[-1]
        # at turn_min, plus 0.3 s of pressing
        assert d.th.turn_min_deg + 4.0 <= turned <= d.th.turn_min_deg + 5.5
    else:
        assert "next face: yaw blocked" in out.events[-1]
        assert d.th.turn_min_deg <= turned <= d.th.turn_min_deg + 5.5


def test_snamd_pivot_a_body_lagging_but_turning_is_not_blocked():
    """A turn begun with the body still yawing the other way off the face lags the command
    by 20 deg, but turns with it: that is no next face (lock-step box: one taken at 45 deg
    was free air, and the mission gave up). Only a body that stops turning is blocked."""
    d, _, _ = run_to_pivot(0.4)
    d.track()
    rate = d.th.turn_rate_rad_s
    lag = math.radians(20.0)
    n = 0
    while math.degrees(d.fsm.turned_rad) < d.th.turn_min_deg + 15.0:
        out = d.step(yaw_rate=-rate, yaw=d.yaw)
        assert out.state == State.TACTILE_TURNING, out.events
        d.track()
        d.yaw = float(out.yaw_sp_rad) + lag        # 20 deg behind, at the commanded rate
        n += 1
        assert n < 400
    for _ in range(int(d.fsm.NEXT_FACE_S / DT) + 2):   # now it stops: blocked
        out = d.step(yaw_rate=0.0, yaw=d.yaw)
        if out.state != State.TACTILE_TURNING:
            break
    assert out.state == State.TACTILE_TRAVERSAL
    assert "next face: yaw blocked" in out.events[-1]


def test_snamd_pivot_past_turn_max_recovers_then_explores_towards_the_wall():
    yaw0 = 0.4
    d, _, _ = run_to_pivot(yaw0)
    cn_w, lam_w = rot_body_to_world(yaw0) @ AXES["+X"], rot_body_to_world(yaw0) @ AXES["+Y"]
    d.track()
    n = 0
    n_max = math.radians(d.th.turn_max_deg) / d.th.turn_rate_rad_s / DT + 10
    while d.out.state == State.TACTILE_TURNING:
        d.step()
        n += 1
        if d.out.state == State.TACTILE_TURNING:
            d.track()
        assert n < n_max
    out = d.out
    assert out.state == State.RECOVER
    assert f"turned {d.th.turn_max_deg:g} deg without contact" in out.events[-1]
    assert "recover attempt 1" in out.events[0]
    assert math.degrees(d.fsm.turned_rad) >= d.th.turn_max_deg
    # back off along -C_n of the last good face (world), yaw held
    start = d.pos.copy()
    yaw_held = out.yaw_sp_rad
    backoff, skip = d.cfg.mission.recover_backoff_m, d.cfg.mission.recover_skip_m
    target1 = start - backoff * cn_w
    phases = []
    for _ in range(40):
        d.step()
        if d.out.state != State.RECOVER:
            break
        phases.append((d.fsm.recover_phase, d.out.setpoint_xy_m.copy()))
        assert d.out.yaw_sp_rad == yaw_held
        assert np.all(np.abs(d.sp_body()) <= d.th.d_step_m + 1e-9)
        d.track()
    np.testing.assert_allclose(phases[0][1], target1, atol=1e-9)       # 0.25 m: in reach
    assert phases[0][0] == 1
    # phase 2 (along lambda past a trap) stays put
    ph2 = [sp for ph, sp in phases if ph == 2]
    assert ph2
    # a turn that found nothing is no trap to slide past: the slide is only for gaps
    np.testing.assert_allclose(ph2[-1], target1, atol=1e-9)
    assert skip > 0
    assert all(abs((sp - target1) @ lam_w) < 1e-9 for sp in ph2)
    # then Exploration towards the wall, along its normal
    out = d.out
    assert out.state == State.EXPLORATION
    assert "recovered, back to the wall" in out.events[-1]
    np.testing.assert_allclose(d.fsm.line_dir, cn_w, atol=1e-12)
    p0 = d.pos.copy()
    for _ in range(30):
        out = d.step()
        d.track()
    assert (d.pos - p0) @ cn_w == pytest.approx(30 * d.cfg.control.explore_speed_m_s * DT,
                                                rel=0.01)
    assert abs((d.pos - p0) @ lam_w) < 1e-9
    # a wall that is no longer there: searching stops after backoff + RECOVER_SEARCH_M
    limit = d.cfg.mission.recover_backoff_m + d.fsm.RECOVER_SEARCH_M
    while d.out.state == State.EXPLORATION:
        d.step()
        d.track()
    assert d.out.state == State.RECOVER
    assert "no wall where it was after a recovery" in d.out.events[-1]
    assert (d.pos - p0) @ cn_w == pytest.approx(limit, abs=0.01)


def test_snamd_guard_caught_in_a_gap_recovers():
    """Past the face end (leading guard gone) on a face followed a while, something right
    ahead along lambda: the guard has dropped into a slot narrower than the vehicle.
    Not a concave corner: hop over it."""
    yaw0 = -0.3
    d = Drive("snamd", pos=(0.0, 0.0), yaw=yaw0)
    d.to_traversal(gc=FRONT)
    follow_face(d, 2.0)
    for _ in range(6):
        d.step(f=(-1.0, 0.0), gc=(False, False, False, True), pos=d.move([0, 0.0024]))
    assert d.fsm._past_end
    out = d.step(f=(-0.8, -1.8), gc=(True, False, False, True))      # obstacle ahead, +Y
    assert out.state == State.RECOVER and out.contact_normal == "+X"
    assert "guard caught in a gap" in out.events[-1]
    cn_w = rot_body_to_world(yaw0) @ AXES["+X"]
    np.testing.assert_allclose(d.fsm.recover_target,
                               d.pos - d.cfg.mission.recover_backoff_m * cn_w, atol=1e-12)
    # before the face end, the same force is a concave corner
    e = Drive("snamd", pos=(0.0, 0.0), yaw=yaw0)
    e.to_traversal(gc=FRONT)
    follow_face(e, 2.0)
    out = e.step(f=(-0.8, -1.8), gc=(True, False, False, True))
    assert out.state == State.TACTILE_TRAVERSAL and out.contact_normal == "+Y" and out.corner


def test_snamd_contact_lost_without_an_edge_recovers():
    """Rigid vehicle (no guard data) losing the wall: the trailing guard is taken to be
    on the face while the force says contact, so there is an edge and it pivots. With guard
    data that never showed a guard touching, there is no edge to pivot about: Recover."""
    d = Drive("snamd", yaw=0.0)
    d.to_traversal()
    follow_face(d, 1.5, gc=None)
    for _ in range(10):
        out = d.step(f=(0.0, 0.0), pos=d.move([0, 0.0024]))
        if out.state != State.TACTILE_TRAVERSAL:
            break
    assert out.state == State.TACTILE_TURNING                        # rigid: pivots
    e = Drive("snamd", yaw=0.0)
    e.to_traversal(gc=NONE)
    for _ in range(60):
        e.step(f=(-1.25, 0.0), gc=NONE)
    for _ in range(10):
        out = e.step(f=(0.0, 0.0), gc=NONE)
        if out.state != State.TACTILE_TRAVERSAL:
            break
    assert out.state == State.RECOVER and "contact lost" in out.events[-1]


# --------------------------------------------------------------------------- snamd: endings


def snagged_wall_run(max_attempts: int | None = None, stuck_s: float = 0.5,
                     give_up: str = "hold"):
    """A wall on +X (world +x at yaw 0) at x = 0.5. In Traversal the vehicle is snagged
    (it does not move); otherwise it tracks its setpoints but cannot pass the wall."""
    mission = {"stuck_time_s": stuck_s, "give_up_action": give_up}
    if max_attempts is not None:
        mission["recover_max_attempts"] = max_attempts
    d = Drive("snamd", pos=(0.0, 0.0), yaw=0.0, mission=mission)
    wall_x = 0.5
    events = []
    for _ in range(5000):
        at_wall = d.pos[0] >= wall_x - 1e-9
        out = d.step(f=(-2.0, 0.0) if at_wall else (0.0, 0.0))
        events += out.events
        if out.state == State.DONE:
            break
        if out.state != State.TACTILE_TRAVERSAL:
            d.track()
            d.pos[0] = min(d.pos[0], wall_x)
    return d, events


def test_snamd_stuck_gives_up_after_max_recover_attempts():
    d, events = snagged_wall_run()
    n = d.cfg.mission.recover_max_attempts
    assert n == 3
    attempts = [e for e in events if e.startswith("recover attempt")]
    assert [e.split(":")[0] for e in attempts] == [f"recover attempt {i}" for i in (1, 2, 3)]
    assert all("no progress for 0.5 s in contact" in e for e in attempts)
    assert f"{n} recoveries did not help" in events[-2]
    out = d.out
    assert out.state == State.DONE and out.end_reason == EndReason.STUCK_GAVE_UP
    # each recovery slid along lambda (+y) past the trap before trying the wall again
    # no progress is no trap to slide past: it re-approaches where it was
    assert d.pos[1] == pytest.approx(0.0, abs=0.01)
    np.testing.assert_array_equal(out.setpoint_xy_m, d.pos)            # holds there
    pos = d.pos.copy()
    for _ in range(5):
        out = d.step(f=(-2.0, 0.0), pos=pos + [0.05, 0.05])
        assert out.state == State.DONE and out.end_reason == EndReason.STUCK_GAVE_UP
        np.testing.assert_array_equal(out.setpoint_xy_m, pos)


def test_snamd_no_recover_attempts_allowed_gives_up_at_once():
    d, events = snagged_wall_run(max_attempts=0)
    assert not any(e.startswith("recover attempt") for e in events)
    assert d.out.state == State.DONE and d.out.end_reason == EndReason.STUCK_GAVE_UP
    assert "0 recoveries did not help" in events[-2]
    # it gave up where it stuck, at the wall, after stuck_time_s without progress
    assert d.pos[0] == pytest.approx(0.5) and d.pos[1] == 0.0
    np.testing.assert_array_equal(d.out.setpoint_xy_m, d.pos)


@pytest.mark.parametrize("max_attempts", [0, 3])
def test_snamd_give_up_returns_to_the_last_contact_standing_off(max_attempts):
    """The default give-up flies back to where the wall was last touched (x = 0.5, normal
    +x), stood off recover_backoff_m from it, and the mission ends there, holding."""
    d, events = snagged_wall_run(max_attempts=max_attempts, give_up="return")
    backoff = d.cfg.mission.recover_backoff_m
    assert any(e.startswith("giving up") for e in events)
    assert "state TACTILE_TRAVERSAL -> RETURN (stuck_gave_up)" in events or \
        "state EXPLORATION -> RETURN (stuck_gave_up)" in events
    assert events[-2] == "back at the safe point"
    out = d.out
    assert out.state == State.DONE and out.end_reason == EndReason.STUCK_GAVE_UP
    np.testing.assert_allclose(d.pos, [0.5 - backoff, 0.0],
                               atol=SnamFsm.RETURN_ARRIVED_M + 1e-9)
    pos = d.pos.copy()
    for _ in range(5):                                           # holds there
        out = d.step(pos=pos + [0.05, 0.05])
        assert out.state == State.DONE
        np.testing.assert_array_equal(out.setpoint_xy_m, pos)


@pytest.mark.parametrize("gc", [None, FRONT], ids=["rigid", "arms"])
def test_the_safe_point_is_a_sliding_contact_not_a_fling(gc):
    """The give-up's safe point is where the wall was last touched at a sliding speed: a
    vehicle flung along at 3 m/s while the estimate still reads a push (its own
    acceleration) and the inertia-bent arms still say touching is not at a wall."""
    d = Drive("snamd", pos=(0.0, 0.0), yaw=0.0)
    d.to_traversal(gc=gc)
    for _ in range(5):                                   # pressed on the wall, at rest
        assert d.step(f=(-2.0, 0.0), gc=gc).state == State.TACTILE_TRAVERSAL
    rest = d.pos.copy()
    np.testing.assert_array_equal(d.fsm.last_contact_xy, rest)
    np.testing.assert_allclose(d.fsm.last_contact_cn_w, [1.0, 0.0], atol=1e-12)
    for k in range(1, 4):                                # flung: 0.06 m per 20 ms tick
        d.step(f=(-2.0, 0.0), gc=gc, pos=rest + [-0.06 * k, 0.06 * k])
    np.testing.assert_array_equal(d.fsm.last_contact_xy, rest)


def test_no_guard_on_the_wall_is_no_safe_point():
    d = Drive("snamd", pos=(0.0, 0.0), yaw=0.0)
    d.to_traversal(gc=FRONT)
    rest = d.pos.copy()
    d.step(f=(-2.0, 0.0), gc=FRONT)
    d.step(f=(-2.0, 0.0), gc=NONE, pos=rest + [0.0, 0.01])  # the estimate alone: not kept
    np.testing.assert_array_equal(d.fsm.last_contact_xy, rest)


def return_run(radius_m: float = 1.0, give_up: str = "return", block_at: float | None = None,
               yaw: float = 0.7):
    """Free space (a wall only where ``block_at`` says, as a distance back along the
    return): the exploration line runs out at ``radius_m`` from the start."""
    d = Drive("snamd", pos=(1.0, 2.0), yaw=yaw,
              mission={"search_radius_m": radius_m, "give_up_action": give_up})
    start = d.pos.copy()
    states, far, events = [], 0.0, []
    returned_from = None
    for _ in range(20000):
        f = (0.0, 0.0)
        if returned_from is not None and block_at is not None and \
                np.linalg.norm(d.pos - returned_from) >= block_at:
            f = tuple(d.rot.T @ ((start - returned_from) / np.linalg.norm(start - returned_from)
                                 * -3.0))
        out = d.step(f=f)
        events += out.events
        states.append(out.state)
        if out.state == State.RETURN and returned_from is None:
            returned_from = d.pos.copy()
        if out.state == State.DONE:
            break
        d.track()
        far = max(far, float(np.linalg.norm(d.pos - start)))
    return d, start, states, far, events


def test_exploration_is_bounded_by_the_search_radius_and_returns_to_the_start():
    d, start, states, far, events = return_run(radius_m=1.0)
    assert d.out.end_reason == EndReason.NOTHING_FOUND
    assert "giving up (nothing touched within 1 m): back to" in " ".join(events)
    # Exploration, then Return, then Done: never anything else
    seq = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert seq == [State.EXPLORATION, State.RETURN, State.DONE]
    assert far <= 1.0 + d.th.d_step_m
    assert np.linalg.norm(d.pos - start) <= SnamFsm.RETURN_ARRIVED_M


def test_search_radius_with_hold_ends_where_the_radius_is_crossed():
    d, start, states, far, events = return_run(radius_m=1.0, give_up="hold")
    assert State.RETURN not in states
    assert d.out.state == State.DONE and d.out.end_reason == EndReason.NOTHING_FOUND
    assert 1.0 < np.linalg.norm(d.pos - start) <= 1.0 + 0.2 * DT + 1e-9


def test_something_in_the_way_back_ends_the_return_there():
    d, start, states, far, events = return_run(radius_m=1.0, block_at=0.4)
    assert d.out.end_reason == EndReason.NOTHING_FOUND
    assert events[-2] == "touched something on the way back: holding here"
    gone = np.linalg.norm(d.pos - start)
    assert 0.55 <= gone <= 0.65            # stopped 0.4 m into the 1 m way back
    np.testing.assert_array_equal(d.out.setpoint_xy_m, d.pos)


def circle_loop(profile: str, r: float = 0.382, speed: float = 0.3, t_max: float = 12.0,
                **sections):
    """Contact at P0, then in contact round a pillar through P0 (2.4 m) at ``speed``: the
    wall on the body's +X, going clockwise round it, the body turning with the wall."""
    d = Drive(profile, pos=(2.0, 1.0), yaw=0.0, **sections)
    d.to_traversal()
    p0 = d.fsm.first_contact_xy.copy()
    centre = p0 + [r, 0.0]
    rows = []
    for k in range(1, int(round(t_max / DT))):
        a = math.pi - speed * k * DT / r
        pos = centre + r * np.array([math.cos(a), math.sin(a)])
        out = d.step(f=(-1.25, 0.0), pos=pos, yaw=a - math.pi)
        rows.append((float(np.linalg.norm(pos - p0)), speed * k * DT, out))
        if out.state == State.DONE:
            break
    return d, p0, rows


def test_snamd_loop_closure():
    # the closure itself, with no overlap after it (snamd goes on 0.5 m by default)
    d, p0, rows = circle_loop("snamd", mission={"loop_overlap_m": 0.0})
    tol, min_travel = d.cfg.mission.loop_tolerance_m, d.cfg.mission.loop_min_travel_m
    # near the first contact at the start, but too little travel: no closure
    assert rows[0][0] < tol and rows[0][2].state == State.TACTILE_TRAVERSAL
    done = [i for i, r in enumerate(rows) if r[2].state == State.DONE]
    assert done
    i = done[0]
    dist, arc, out = rows[i]
    assert out.end_reason == EndReason.LOOP_CLOSED
    assert dist < tol and arc >= min_travel
    # the first tick back within tolerance after min_travel
    assert all(r[0] >= tol or r[1] < min_travel for r in rows[:i])
    assert any(e.startswith("loop closed after") for e in out.events)
    np.testing.assert_array_equal(out.setpoint_xy_m, d.pos)
    assert d.fsm.travel_m == pytest.approx(arc, rel=0.01)


def test_loop_overlap_goes_on_past_the_closure_by_that_much():
    """``loop_overlap_m`` (0.5 m in the snamd profile): the loop closes at the same
    place, and the machine goes on in contact that much further before it ends, so the
    arc round the first touch is mapped too."""
    _, _, plain = circle_loop("snamd", mission={"loop_overlap_m": 0.0})
    d, _, rows = circle_loop("snamd", mission={"loop_overlap_m": 0.5})
    closed_arc = next(r[1] for r in plain if r[2].state == State.DONE)
    i = next(i for i, r in enumerate(rows) if r[2].state == State.DONE)
    assert all(r[2].state == State.TACTILE_TRAVERSAL for r in rows[:i])
    assert rows[i][1] == pytest.approx(closed_arc + 0.5, abs=0.02)
    assert rows[i][2].end_reason == EndReason.LOOP_CLOSED
    assert any("(+0.50 m overlap)" in e for e in rows[i][2].events)


def test_an_overlap_cut_short_still_ends_with_the_loop_closed():
    """Contact lost during the overlap (the machine pivots, turns, recovers): the loop
    had closed, so the mission ends ``loop_closed`` from whichever state it is in."""
    _, _, plain = circle_loop("snamd", mission={"loop_overlap_m": 0.0})
    closed_k = next(k for k, r in enumerate(plain) if r[2].state == State.DONE)
    d = Drive("snamd", pos=(2.0, 1.0), yaw=0.0, mission={"loop_overlap_m": 2.0})
    d.to_traversal()
    p0 = d.fsm.first_contact_xy.copy()
    centre = p0 + [0.382, 0.0]
    for k in range(1, closed_k + 10):
        a = math.pi - 0.3 * k * DT / 0.382
        d.step(f=(-1.25, 0.0), pos=centre + 0.382 * np.array([math.cos(a), math.sin(a)]),
               yaw=a - math.pi)
    assert d.fsm._closed_at_m is not None and d.out.state == State.TACTILE_TRAVERSAL
    texts = []
    for _ in range(int(60.0 / DT)):         # nothing touched any more: free air
        out = d.step(f=(0.0, 0.0))
        texts += out.events
        if out.state == State.DONE:
            break
    assert out.state == State.DONE and out.end_reason == EndReason.LOOP_CLOSED
    assert any("-> RECOVER" in t for t in texts), texts      # ended from Recover


def _out_and_back(profile: str, **mission) -> tuple[Drive, list]:
    """In contact 1.2 m out along +Y from the first contact, a U-turn round a point (the
    body turning with it, the wall still on its +X), and 1.2 m back to the first contact:
    2.7 m in contact, 1.2 m from it, the path turned by half a turn."""
    d = Drive(profile, pos=(2.0, 1.0), yaw=0.0, mission={"loop_overlap_m": 0.0, **mission})
    d.to_traversal()
    p0 = d.fsm.first_contact_xy.copy()
    path = [(p0 + [0.0, 0.006 * k], 0.0) for k in range(1, 201)]
    top = p0 + [0.1, 1.2]
    path += [(top + 0.1 * np.array([-math.cos(a), math.sin(a)]), -a)
             for a in np.linspace(0.0, math.pi, 53)[1:]]
    path += [(p0 + [0.2, 1.2 - 0.006 * k], -math.pi) for k in range(1, 201)]
    outs = [d.step(f=(-1.25, 0.0), pos=q, yaw=y) for q, y in path]
    return d, outs


def test_back_at_the_first_contact_by_another_way_is_no_loop():
    """A vehicle back near its first contact point having turned its path by half a turn
    did not go round anything (room-0000: back up a V corner's other wall after two
    recoveries, 17 % of the room mapped): no closure, whatever the distance and travel.
    The same path with the turn requirement off closes (0.2 m from the first contact, the
    tolerance widened to take it)."""
    d, outs = _out_and_back("snamd", loop_tolerance_m=0.25)
    assert all(o.state != State.DONE for o in outs)
    assert d.fsm.travel_m > d.cfg.mission.loop_min_travel_m
    assert abs(d.fsm.winding.total_rad) == pytest.approx(math.pi, abs=0.35)
    _, outs = _out_and_back("snamd", loop_tolerance_m=0.25, loop_min_turn_deg=0.0)
    assert outs[-1].end_reason == EndReason.LOOP_CLOSED
    # the thesis' rule is "upon reaching back to the initial point of contact": its
    # profile asks for no turn (snamd/profiles/thesis.yaml)
    _, outs = _out_and_back("thesis", loop_tolerance_m=0.25)
    assert outs[-1].end_reason == EndReason.LOOP_CLOSED


def test_thesis_stops_by_the_same_loop_closure_rule():
    """The thesis stopped its box flight by hand "upon reaching back to the initial point
    of contact": the profile's stop rule is snamd's loop-closure test."""
    d, p0, rows = circle_loop("thesis", t_max=12.0)
    tol, min_travel = d.cfg.mission.loop_tolerance_m, d.cfg.mission.loop_min_travel_m
    assert d.cfg.mission.loop_start_path_m == 0.0       # the initial point alone
    done = [i for i, r in enumerate(rows) if r[2].state == State.DONE]
    assert done
    dist, arc, out = rows[done[0]]
    assert out.end_reason == EndReason.LOOP_CLOSED
    assert dist < tol and arc >= min_travel
    assert all(r[0] >= tol or r[1] < min_travel for r in rows[:done[0]])


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
def test_max_time_ends_the_mission(profile):
    d = Drive(profile, pos=(0.3, 0.4), yaw=1.0, t0=100.0, mission={"max_time_s": 1.0})
    for _ in range(50):
        out = d.step(pos=d.pos + [0.001, 0.0])
        assert out.state == State.EXPLORATION
    out = d.step(pos=d.pos + [0.001, 0.0])            # t = t_start + 1.0
    assert out.state == State.DONE and out.end_reason == EndReason.MAX_TIME
    assert "max_time" in out.events[-1]
    hold, yaw_hold = out.setpoint_xy_m.copy(), out.yaw_sp_rad
    np.testing.assert_array_equal(hold, d.pos)
    for _ in range(20):
        out = d.step(f=(-3.0, 0.0), yaw_rate=1.0, pos=d.pos + [0.01, 0.02], yaw=2.0)
        assert out.state == State.DONE and out.end_reason == EndReason.MAX_TIME
        np.testing.assert_array_equal(out.setpoint_xy_m, hold)
        assert out.yaw_sp_rad == yaw_hold


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
def test_stop_holds_where_the_vehicle_last_was(profile):
    d = Drive(profile, pos=(0.3, 0.4), yaw=1.0)
    d.to_traversal()
    d.step(f=(-1.6, 0.0), pos=d.move([0.0, 0.01]))
    last = d.pos.copy()
    events = d.fsm.stop(d.t)
    assert events == ["state TACTILE_TRAVERSAL -> DONE (stopped)"]
    for _ in range(5):
        out = d.step(f=(-2.0, 0.0), pos=d.pos + [0.1, 0.0])
        assert out.state == State.DONE and out.end_reason == EndReason.STOPPED
        np.testing.assert_array_equal(out.setpoint_xy_m, last)
    assert d.fsm.stop(d.t) == []                                        # once
    assert d.fsm.stop(d.t, EndReason.FAULT) == [] and d.fsm.end_reason == EndReason.STOPPED


def test_stop_before_the_first_step_holds_the_vehicle_where_it_is():
    d = Drive("snamd", pos=(5.0, -4.0), yaw=2.0)
    d.fsm.stop(0.0)
    out = d.step()
    assert out.state == State.DONE and out.end_reason == EndReason.STOPPED
    np.testing.assert_allclose(out.setpoint_xy_m, d.pos, atol=1e-9)
    assert abs(angle_diff(out.yaw_sp_rad, d.yaw)) < 1e-9


# --------------------------------------------------------------------------- yaw


@pytest.mark.parametrize("profile", ["thesis", "snamd"])
def test_exploration_yaw_is_compliant(profile):
    """Eq 3.7: an external yaw (a guard touching obliquely) turns the desired yaw with it,
    critically damped at wn = 10 rad/s."""
    yaw0, dpsi = 0.8, 0.2
    d = Drive(profile, yaw=yaw0)
    d.step()
    wn = d.cfg.control.yaw_adm_wn_rad_s
    for n in range(1, 40):
        out = d.step(yaw=yaw0 + dpsi)
        assert out.state == State.EXPLORATION
        expect = yaw0 + dpsi * critically_damped_step(wn, n * DT)
        assert out.yaw_sp_rad == pytest.approx(expect, abs=1e-9)


def test_snamd_traversal_yaw_compliant_while_settling_then_held():
    yaw0, dpsi = 0.8, 0.1
    d = Drive("snamd", yaw=yaw0, mission={"stuck_time_s": 600.0})
    d.to_traversal()
    wn = d.cfg.control.yaw_adm_wn_rad_s
    settle_ticks = int(round(d.th.contact_settle_s / DT))
    # the first contact_settle_s: compliant, it conforms to the wall (two-point contact)
    for n in range(1, 21):
        out = d.step(f=(-1.5, 0.0), yaw=yaw0 + dpsi)
        assert out.yaw_sp_rad == pytest.approx(
            yaw0 + dpsi * critically_damped_step(wn, n * DT), abs=1e-6)
    for _ in range(settle_ticks):
        out = d.step(f=(-1.5, 0.0), yaw=yaw0 + dpsi)
    # conformed to the wall by the end of the settling time, and held from there
    hold = out.yaw_sp_rad
    assert hold == pytest.approx(yaw0 + dpsi, abs=1e-4)
    # settled: held. A moment twisting the body further is resisted, not followed: an
    # integral on the error turns the setpoint the other way at 0.7 (rad/s)/rad
    twist = 0.05
    for n in range(1, 51):
        out = d.step(f=(-1.5, 0.0), yaw=hold + twist)
        assert out.yaw_sp_rad == pytest.approx(hold - d.fsm.YAW_I_PER_S * twist * n * DT,
                                               abs=1e-4)


def test_thesis_traversal_yaw_stays_compliant():
    yaw0 = 0.8
    d = Drive("thesis", yaw=yaw0)
    d.to_traversal()
    wn = d.cfg.control.yaw_adm_wn_rad_s
    for _ in range(100):                                  # long after any settling
        d.step(f=(-1.5, 0.0))
    for n in range(1, 30):
        out = d.step(f=(-1.5, 0.0), yaw=yaw0 - 0.1)
        assert out.yaw_sp_rad == pytest.approx(
            yaw0 - 0.1 * critically_damped_step(wn, n * DT), abs=1e-6)


def wall_alignment_run(p0, yaw0: float, alpha: float, seconds: float = 8.0) -> float:
    """A wall ``alpha`` off the body's side: sliding along it (C_n = +X, lambda = +Y), the
    trailing guard's centre (the rigid guard in contact) stays one radius from the wall,
    so at the start yaw the vehicle's centre drifts towards C_n by tan(alpha) per metre.
    The vehicle tracks its yaw setpoint. Returns the final yaw setpoint minus the start
    yaw."""
    d = Drive("snamd", pos=p0, yaw=yaw0, mission={"stuck_time_s": 600.0})
    d.to_traversal()
    for _ in range(int(round(d.th.contact_settle_s / DT)) + 1):
        d.step(f=(-1.25, 0.0))
    v = d.cfg.control.traverse_speed_m_s
    c_trail = d.geom.guard_centres_body_m()[FR]
    c0 = d.pos + d.rot @ c_trail
    u = rot_body_to_world(yaw0) @ np.array([math.sin(alpha), math.cos(alpha)])
    for k in range(1, int(round(seconds / DT)) + 1):
        yaw = d.out.yaw_sp_rad
        out = d.step(f=(-1.25, 0.0), pos=c0 + k * v * DT * u - rot_body_to_world(yaw) @ c_trail,
                     yaw=yaw)
        assert out.state == State.TACTILE_TRAVERSAL
    return angle_diff(out.yaw_sp_rad, yaw0)


def test_snamd_held_yaw_turns_by_the_measured_wall_angle():
    """The first fit, over ALIGN_SPAN_M of path, turns the held yaw by the wall's angle:
    a centre drifting towards C_n as it slides along lambda means the wall is turned
    clockwise from lambda, so the yaw turns clockwise by atan(drift per metre)."""
    alpha = math.radians(5.0)
    # ALIGN_SPAN_M (0.25 m) of path at 0.12 m/s, plus 0.6 s to ramp 5 deg at 0.15 rad/s
    span_s = 3.0
    turned = wall_alignment_run((0.0, 0.0), 1.0, alpha, seconds=span_s)
    assert turned == pytest.approx(-alpha, abs=math.radians(0.2))
    # below the 2 deg dead band: nothing
    assert wall_alignment_run((0.0, 0.0), 1.0, math.radians(1.5), seconds=span_s) \
        == pytest.approx(0.0, abs=1e-6)


def test_snamd_held_yaw_alignment_settles_on_the_wall_angle_anywhere():
    alpha = math.radians(5.0)
    for p0 in ((0.0, 0.0), (1.0, 2.0), (10.0, 10.0), (-30.0, 20.0)):
        turned = wall_alignment_run(p0, 1.0, alpha)
        # within the alignment's own 2 deg dead band
        assert turned == pytest.approx(-alpha, abs=math.radians(2.0)), (p0, turned)


def test_yaw_is_wrap_safe_across_zero():
    # compliant: +0.02 rad across 2 pi -> 0 is a small step, not a turn the long way
    yaw0 = 2 * math.pi - 0.01
    d = Drive("snamd", yaw=yaw0)
    d.step()
    wn = d.cfg.control.yaw_adm_wn_rad_s
    for n in range(1, 60):
        out = d.step(yaw=0.01)
        assert 0.0 <= out.yaw_sp_rad < 2 * math.pi
        assert angle_diff(out.yaw_sp_rad, yaw0) == pytest.approx(
            0.02 * critically_damped_step(wn, n * DT), abs=1e-9)
    # thesis turning clockwise through 0
    d = Drive("thesis", yaw=0.02)
    d.step()
    d.step(yaw_rate=-0.5)
    prev = d.out.yaw_sp_rad
    step = d.th.turn_rate_rad_s * DT
    for _ in range(20):
        out = d.step()
        assert 0.0 <= out.yaw_sp_rad < 2 * math.pi
        assert angle_diff(out.yaw_sp_rad, prev) == pytest.approx(-step, abs=1e-12)
        prev = out.yaw_sp_rad
    assert prev > math.pi                                   # it is on the other side of 0
    # snamd held yaw at 2 pi - 0.002, the body jittering across 0
    d = Drive("snamd", yaw=2 * math.pi - 0.002, mission={"stuck_time_s": 600.0})
    d.to_traversal()
    for _ in range(int(round(d.th.contact_settle_s / DT)) + 1):
        d.step(f=(-1.5, 0.0))
    hold = d.out.yaw_sp_rad
    for k in range(100):
        out = d.step(f=(-1.5, 0.0), yaw=wrap_2pi(-0.002 + 0.003 * (-1) ** k))
        assert 0.0 <= out.yaw_sp_rad < 2 * math.pi
        assert abs(angle_diff(out.yaw_sp_rad, hold)) < 1e-3


def test_snamd_pivot_yaw_is_wrap_safe():
    d, _, _ = run_to_pivot(yaw0=0.3)
    d.track()
    step = d.th.turn_rate_rad_s * DT
    prev = d.yaw
    for _ in range(120):                          # 36 deg clockwise from 0.3 rad: past 0
        out = d.step()
        assert 0.0 <= out.yaw_sp_rad < 2 * math.pi
        assert angle_diff(out.yaw_sp_rad, prev) == pytest.approx(-step, abs=1e-9)
        prev = out.yaw_sp_rad
        d.track()
    assert prev > math.pi


# --------------------------------------------------------------------------- thesis


def test_thesis_state_machine_ignores_f_release():
    """The thesis never tests for a lost contact, so f_release (no longer pinned by the
    thesis profile) changes nothing it does."""
    rng = np.random.default_rng(3)
    inputs = []
    pos = np.zeros(2)
    for _ in range(600):
        pos = pos + rng.normal(0.0, 0.005, 2)
        inputs.append((rng.normal(0.0, 1.2, 2), float(rng.normal(0.0, 0.25)), pos.copy()))
    outs = []
    for f_release in (0.0, 0.4, 1.5):
        d = Drive("thesis", thresholds={"f_release_n": f_release})
        outs.append([d.step(f=f, yaw_rate=yr, pos=p) for f, yr, p in inputs])
    states = {o.state for o in outs[0]}
    assert {State.EXPLORATION, State.TACTILE_TRAVERSAL, State.TACTILE_TURNING} <= states
    for a, b, c in zip(*outs, strict=True):
        assert a.state == b.state == c.state
        assert a.setpoint_xy_m.tobytes() == b.setpoint_xy_m.tobytes() \
            == c.setpoint_xy_m.tobytes()
        assert a.yaw_sp_rad == b.yaw_sp_rad == c.yaw_sp_rad
        assert a.contact_normal == b.contact_normal == c.contact_normal


# --------------------------------------------------------------------------- snamd: squaring

FRONT_PUSHED = np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-1.0, 0.0]])   # from +X


def squaring_run(profile: str, off_deg: float, normals=FRONT_PUSHED, seconds: float = 3.0,
                 f_n: float = 1.25) -> tuple[Drive, list[FsmOutput]]:
    """Wedged (not moving) against a face whose inward normal is the +X axis turned by
    ``off_deg``: the push is fixed in the world and the vehicle tracks its yaw setpoint."""
    yaw0 = 0.4
    d = Drive(profile, pos=(1.0, 2.0), yaw=yaw0, mission={"stuck_time_s": 600.0})
    d.to_traversal(gc=FRONT)
    a = math.radians(off_deg)
    push_w = -f_n * (rot_body_to_world(yaw0) @ np.array([math.cos(a), math.sin(a)]))
    outs = []
    for _ in range(int(round(seconds / DT))):
        yaw = float(d.out.yaw_sp_rad)
        f_b = rot_body_to_world(yaw).T @ push_w
        outs.append(d.step(f=f_b, gc=FRONT, normals=normals, yaw=yaw))
        assert outs[-1].state == State.TACTILE_TRAVERSAL
    return d, outs


@pytest.mark.parametrize("off_deg", [35.0, -30.0])
def test_snamd_squares_the_body_to_a_face_far_off_its_axis(off_deg):
    """Pressed 30-35 deg off the +X axis, held: the vehicle stops sliding, turns its body
    until +X points along the measured push (the face's normal), and starts the face
    again (a new face id) squared to it; the held yaw stays there."""
    yaw0 = 0.4
    d, outs = squaring_run("snamd", off_deg)
    face0 = outs[0].face_id
    target = yaw0 + math.radians(off_deg)
    # it starts within SQUARE_S (+ the filter's settling) and turns at SQUARE_RATE_RAD_S
    k0 = next(k for k, o in enumerate(outs) if abs(angle_diff(o.yaw_sp_rad, yaw0)) > 0.02)
    assert k0 * DT <= SnamFsm.SQUARE_S + 0.3
    # while it turns, nothing moves the setpoint along lambda (the face is not followed)
    turning = [o for o in outs[k0:] if abs(angle_diff(o.yaw_sp_rad, target)) > 0.05]
    assert turning
    for o in turning:
        lam_w = rot_body_to_world(o.yaw_sp_rad) @ AXES["+Y"]
        assert abs(float((o.setpoint_xy_m - d.pos) @ lam_w)) < 0.01
    # squared: a new face, and the yaw held at the face's normal from there on
    assert outs[-1].face_id == face0 + 1
    assert angle_diff(outs[-1].yaw_sp_rad, target) == pytest.approx(0.0, abs=math.radians(2))
    assert all(abs(angle_diff(o.yaw_sp_rad, target)) < math.radians(2)
               for o in outs[-20:])


def test_snamd_does_not_square_a_small_offset_or_a_corner_or_the_thesis():
    yaw0 = 0.4
    # 12 deg off: left to the held yaw's own alignment (no new face, yaw stays near)
    d, outs = squaring_run("snamd", 12.0)
    assert outs[-1].face_id == outs[0].face_id
    # a guard pushed from the side (a second wall: a concave corner's) is no one face
    corner = FRONT_PUSHED.copy()
    corner[FL] = (0.0, -1.0)
    d, outs = squaring_run("snamd", 35.0, normals=corner)
    assert outs[-1].face_id == outs[0].face_id
    assert abs(angle_diff(outs[-1].yaw_sp_rad, yaw0)) < math.radians(20)
    # the thesis' traversal has no squaring (its compliant yaw is the baseline)
    d, outs = squaring_run("thesis", 35.0)
    assert outs[-1].face_id == outs[0].face_id


def balance_run(f_lead: float, f_trail: float, seconds: float = 5.0) -> float:
    """Settled on a face (C_n = +X, lambda = +Y: front-left leads, front-right trails)
    with the guards' forces as given; returns the held yaw target's turn."""
    yaw0 = 0.4
    d = Drive("snamd", yaw=yaw0, mission={"stuck_time_s": 600.0})
    d.to_traversal(gc=FRONT)
    gf = np.zeros((4, 2))
    gf[FL], gf[FR] = (-f_lead, 0.0), (-f_trail, 0.0)
    for _ in range(int(round(seconds / DT))):
        out = d.step(f=(-(f_lead + f_trail), 0.0), gc=FRONT, normals=FRONT_PUSHED, gf=gf)
        assert out.state == State.TACTILE_TRAVERSAL
    return angle_diff(wrap_2pi(d.fsm._yaw_target), yaw0)


def test_snamd_a_light_trailing_guard_is_loaded_by_a_small_turn():
    """The leading guard 1.2 N, the trailing 0.1 N: the held yaw turns counter-clockwise
    (the front-right guard towards the wall on +X) by BAL_MAX_DEG at most; shared, or
    the leading guard the light one (a face's end begins so), it does not turn."""
    turned = balance_run(1.2, 0.1)
    assert turned == pytest.approx(math.radians(SnamFsm.BAL_MAX_DEG), abs=1e-6)
    assert balance_run(1.2, 0.1, seconds=2.0) < math.radians(SnamFsm.BAL_MAX_DEG)
    assert balance_run(0.7, 0.6) == pytest.approx(0.0, abs=1e-9)
    assert balance_run(0.1, 1.2) == pytest.approx(0.0, abs=1e-9)


def test_snamd_after_a_concave_corner_a_light_trailing_guard_turns_the_settling_yaw():
    """On a face begun at a concave corner the trailing guard is loaded from the switch
    on, while the yaw still settles, at BAL_CONCAVE_RATE_DEG_S up to BAL_CONCAVE_MAX_DEG
    (an acute corner leaves the body ~19 deg off the new wall)."""
    yaw0 = 0.9
    d = Drive("snamd", yaw=yaw0, mission={"stuck_time_s": 600.0})
    d.to_traversal(gc=FRONT)
    for _ in range(10):
        d.step(f=(-1.6, 0.0), gc=FRONT, normals=FRONT_PUSHED)
    out = d.step(f=(-1.2, -1.8))
    assert out.contact_normal == "+Y" and out.move_dir == "-X"
    lead, trail = d.fsm._leading_guard(), d.fsm._trailing_guard()
    assert (lead, trail) == (RL, FL)
    gf = np.zeros((4, 2))
    gf[lead] = (0.0, -1.2)                   # the new wall (+Y) on the leading guard only
    gc = [False] * 4
    gc[lead] = True
    for _ in range(int(round(0.9 / DT))):    # within the settle time: compliant yaw
        out = d.step(f=(0.0, -1.2), gc=gc, normals=[[0.0, -1.0]] * 4, gf=gf,
                     yaw=float(d.out.yaw_sp_rad))
    turned = angle_diff(out.yaw_sp_rad, yaw0)
    # the front-left guard (trailing) turns towards the wall on +Y: counter-clockwise, at
    # the concave rate (the vehicle tracks its setpoint)
    assert turned == pytest.approx(0.9 * math.radians(SnamFsm.BAL_CONCAVE_RATE_DEG_S), rel=0.2)
    for _ in range(int(round(6.0 / DT))):
        out = d.step(f=(0.0, -1.2), gc=gc, normals=[[0.0, -1.0]] * 4, gf=gf,
                     yaw=float(d.out.yaw_sp_rad))
    assert abs(angle_diff(wrap_2pi(d.fsm._yaw_target), yaw0)) == pytest.approx(
        math.radians(SnamFsm.BAL_CONCAVE_MAX_DEG), abs=math.radians(1.0))


def curve_run(f_lead: float, f_trail: float, seconds: float = 3.0, slide: bool = True,
              gc=FRONT, follow: bool = True) -> tuple[Drive, list[FsmOutput]]:
    """Settled on a wall (C_n = +X, lambda = +Y: front-left leads, front-right trails),
    sliding along lambda at the traverse speed (or not at all) with the guards' forces as
    given, curves followed (``control.follow_curves``, opt-in) unless ``follow`` is false;
    the vehicle tracks its yaw setpoint."""
    yaw0 = 0.4
    d = Drive("snamd", yaw=yaw0, mission={"stuck_time_s": 600.0},
              control={"follow_curves": follow})
    d.to_traversal(gc=FRONT)
    gf = np.zeros((4, 2))
    gf[FL], gf[FR] = (-f_lead, 0.0), (-f_trail, 0.0)
    v = d.cfg.control.traverse_speed_m_s if slide else 0.0
    outs = []
    for _ in range(int(round(d.th.contact_settle_s / DT)) + 1):    # compliant: settle
        d.step(f=(-(f_lead + f_trail) / 2, 0.0), gc=FRONT, normals=FRONT_PUSHED, gf=0.5 * gf
               * (f_lead + f_trail) / max(f_lead + f_trail, 1e-9))
    for _ in range(int(round(seconds / DT))):
        out = d.step(f=(-(f_lead + f_trail), 0.0), gc=gc, normals=FRONT_PUSHED, gf=gf,
                     pos=d.move([0.0, v * DT]), yaw=float(d.out.yaw_sp_rad))
        assert out.state == State.TACTILE_TRAVERSAL
        outs.append(out)
    return d, outs


def test_snamd_a_curve_turns_the_held_yaw_per_metre_towards_the_light_guard():
    """A convex curve unloads the leading guard: the held yaw turns clockwise (the
    front-left guard towards the wall on +X) by CURVE_KP x the imbalance plus the learnt
    curvature per metre slid, the curvature growing by CURVE_KI x the imbalance per metre.
    Balanced guards (a face) turn nothing; nor does the same imbalance with the vehicle
    wedged, not sliding (a vertex head-on), nor past the leading guard's loss."""
    f_lead, f_trail, seconds = 0.45, 0.8, 1.0
    d, outs = curve_run(f_lead, f_trail, seconds)
    e = (f_trail - f_lead) / (f_trail + f_lead)
    s = d.cfg.control.traverse_speed_m_s * seconds
    k = SnamFsm.CURVE_KI * e * s
    assert d.fsm._curve_k == pytest.approx(k, rel=0.05)
    # turned: int_0^s (KP e + KI e x) dx = KP e s + k s / 2, clockwise; the yaw integral
    # and the path's alignment add nothing (the vehicle is where it is told)
    turned = angle_diff(wrap_2pi(d.fsm._yaw_target), 0.4)
    assert turned == pytest.approx(-(SnamFsm.CURVE_KP * e * s + k * s / 2), rel=0.1)
    assert turned < -math.radians(10)
    # the same imbalance the other way (the trailing guard light: a concave curve) turns
    # the other way
    d2, _ = curve_run(f_trail, f_lead, seconds)
    assert angle_diff(wrap_2pi(d2.fsm._yaw_target), 0.4) > math.radians(10)
    for run in (curve_run(0.62, 0.62, seconds), curve_run(f_lead, f_trail, seconds,
                                                          slide=False)):
        assert abs(angle_diff(wrap_2pi(run[0].fsm._yaw_target), 0.4)) < 1e-9
        assert run[0].fsm._curve_k == 0.0
    # the leading guard off the wall: no curve (a face's end is the pivot's)
    d3, _ = curve_run(0.0, 1.25, 1.0, gc=(False, False, False, True))
    assert d3.fsm._curve_k == 0.0
    # and not at all by default (opt-in)
    d4, _ = curve_run(f_lead, f_trail, seconds, follow=False)
    assert d4.fsm._curve_k == 0.0
    assert abs(angle_diff(wrap_2pi(d4.fsm._yaw_target), 0.4)) < math.radians(1.0)


def test_snamd_a_curve_is_mapped_as_short_faces():
    """Every FACE_TURN_DEG the curve turns the body starts a new face (the mapper judges a
    face's straightness by one line through all of it)."""
    d, outs = curve_run(0.45, 0.8, 3.0)
    turned = abs(angle_diff(wrap_2pi(d.fsm._yaw_target), 0.4))
    faces = len({o.face_id for o in outs})
    assert turned > math.radians(2 * SnamFsm.FACE_TURN_DEG)
    assert faces - 1 == int(math.degrees(turned) // SnamFsm.FACE_TURN_DEG)


def test_a_face_followed_round_back_near_its_start_is_still_followed_far():
    """The face's reach is the farthest the vehicle has been from its start, not the
    distance now: a curve followed round comes back near where the face began (a pillar,
    one lap), and it is still a face followed a while, not one to square to again."""
    d = Drive("snamd", yaw=0.0, mission={"stuck_time_s": 600.0})
    d.to_traversal(gc=FRONT)
    follow_face(d, 1.0)
    start = d.fsm._face_start_xy.copy()
    far = d.move([0.0, 2 * SnamFsm.GOOD_FACE_M])
    assert d.fsm._face_followed(far)
    near = start + np.array([0.05, 0.0])
    assert d.fsm._face_followed(near)
    assert d.fsm._face_reach_m(near) == pytest.approx(float(np.linalg.norm(far - start)))


# --------------------------------------------------------------------------- snamd: loop reference


def test_the_loop_closes_on_the_start_path_not_only_the_first_contact():
    """The loop's reference is the path in contact over its first ``loop_start_path_m``:
    a first touch on a vertex head-on is followed by a pivot, and the second lap passes
    that vertex on the pivot's arc, outside the tolerance of the first contact point
    (generated rectangle: 0.14 m, and the vehicle went round again until it gave up).
    Here 0.6 m along the wall, then round a pillar that comes back along that leg: closed
    on it with the start path, never with the first contact point alone (the thesis')."""
    def run(start_path_m: float):
        d = Drive("snamd", pos=(2.0, 1.0), yaw=0.0,
                  mission={"loop_overlap_m": 0.0, "loop_start_path_m": start_path_m})
        d.to_traversal()
        p0 = d.fsm.first_contact_xy.copy()
        outs = [d.step(f=(-1.25, 0.0), pos=p0 + [0.0, 0.006 * k], yaw=0.0)
                for k in range(1, 101)]
        p1, r = p0 + [0.0, 0.6], 0.382
        centre = p1 + [r, 0.0]
        for k in range(1, int(2 * math.pi * r / (0.3 * DT)) + 20):      # one lap
            a = math.pi - 0.3 * k * DT / r
            outs.append(d.step(f=(-1.25, 0.0), pos=centre + r * np.array([math.cos(a),
                                                                          math.sin(a)]),
                               yaw=a - math.pi))
            if outs[-1].state == State.DONE:
                break
        return d, p0, p1, outs
    d, p0, p1, outs = run(1.0)
    assert outs[-1].state == State.DONE and outs[-1].end_reason == EndReason.LOOP_CLOSED
    assert np.linalg.norm(d.pos - p0) > 0.25           # far from the first contact ...
    leg = p0 + np.outer(np.linspace(0.0, 1.0, 101), p1 - p0)
    assert np.min(np.linalg.norm(leg - d.pos, axis=1)) < d.cfg.mission.loop_tolerance_m
    d, _, _, outs = run(0.0)
    assert all(o.state == State.TACTILE_TRAVERSAL for o in outs) and d.fsm._closed_at_m is None


def test_a_contact_found_far_off_the_contact_path_starts_the_loop_again():
    """A recovery that finds a wall farther than LOOP_RESTART_M from every point of the
    path in contact so far broke the chain of contacts: the loop starts again there (a
    room once "closed" past its first contact with two walls never touched). Found within
    it (a skip past a trap), the loop's reference stands - unless the chain so far is
    shorter than ``loop_min_travel_m``: no part of a loop to close on (here 0.3 m: with
    the default 2 m it restarts as well)."""
    for jump_m, min_travel, restarts in ((1.5, 0.2, True), (0.6, 0.2, False),
                                         (0.6, 2.0, True)):
        d, _, _ = run_to_pivot(0.4, mission={"loop_min_travel_m": min_travel})
        p_first = d.fsm.first_contact_xy.copy()
        d.track()
        while d.out.state != State.EXPLORATION:
            d.step()
            d.track()
            assert d.k < 5000
        assert d.out.state == State.EXPLORATION
        travel = d.fsm.travel_m
        assert travel > 0.2 and d.fsm._contact_path
        far = d.fsm._contact_path[-1] + jump_m * (d.rot @ AXES["-X"])
        assert float(np.min(np.linalg.norm(np.asarray(d.fsm._contact_path) - far,
                                           axis=1))) == pytest.approx(jump_m, abs=0.05)
        out = d.step(f=(-2.0, 0.0), pos=far)
        assert out.state == State.TACTILE_TRAVERSAL
        said = any("the loop starts again" in e for e in out.events)
        if restarts:
            assert said
            np.testing.assert_array_equal(d.fsm.first_contact_xy, far)
            assert d.fsm.travel_m == 0.0 and d.fsm.winding.total_rad == 0.0
        else:
            assert not said
            np.testing.assert_array_equal(d.fsm.first_contact_xy, p_first)
            assert d.fsm.travel_m == travel


def test_the_leading_guard_on_the_next_face_is_not_the_faces_edge():
    """Beyond a convex vertex, the trailing guard still at the edge, the leading guard
    swings round onto the next face, which pushes it along lambda, not from the face's
    side. Its touch is not the face: the pivot is about the trailing guard's edge (a
    generated rectangle: taken from the leading guard, the pivot went round a point 0.26 m
    out along the old face and turned 210 deg in free air). Without the arm model's
    normals the touch is taken as before (the edge moves to the leading guard)."""
    trail_only = (False, False, False, True)
    both = (True, False, False, True)
    lead_only = (True, False, False, False)
    on_next = np.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0], [-1.0, 0.0]])
    pivots = {}
    for normals in (on_next, None):
        d = Drive("snamd", pos=(1.0, 2.0), yaw=0.4)
        d.to_traversal(gc=trail_only)
        follow_face(d, 2.0, gc=trail_only)
        edge = d.fsm._edge_w.copy()
        assert d.fsm._edge_guard == FR
        for _ in range(5):
            d.step(f=(-1.0, 0.4), gc=both, normals=normals, pos=d.move([0, 0.001]))
        for _ in range(20):
            out = d.step(f=(0.0, 0.4), gc=lead_only,
                         normals=None if normals is None else on_next * [[1], [0], [0], [0]],
                         pos=d.move([0, 0.001]))
            if out.state == State.TACTILE_TURNING:
                break
        assert out.state == State.TACTILE_TURNING
        pivots[normals is None] = (d.fsm._pivot_w.copy(), edge)
    pivot, edge = pivots[False]
    np.testing.assert_allclose(pivot, edge, atol=0.005)
    pivot_rigid, edge_rigid = pivots[True]
    assert np.linalg.norm(pivot_rigid - edge_rigid) > 0.05


def test_a_search_that_found_no_wall_is_followed_by_one_at_the_last_touch():
    """After a recovery's search along the last face's normal ran out (no wall where it
    was), the next search flies straight at the point a guard last touched: the last
    contact's centre plus the guards' reach along its normal, at most that far. The same
    search along the normal from 0.25 m further back cannot find what the first missed (a
    vertex touched head-on, 3 of 6 give-ups in the world suite)."""
    d, _, _ = run_to_pivot(0.4)
    last_xy, last_cn = d.fsm.last_contact_xy.copy(), d.fsm.last_contact_cn_w.copy()
    c = d.geom.guard_centres_body_m()
    reach = float(np.max(c @ AXES["+X"])) + d.geom.guard_radius_m
    assert d.fsm.last_contact_reach_m == pytest.approx(reach)
    touch = last_xy + reach * last_cn
    d.track()
    searches = []
    while len(searches) < 2:
        prev = d.out.state
        d.step()
        d.track()
        if d.out.state == State.EXPLORATION and prev == State.RECOVER:
            searches.append((d.out.events[-1], d.pos.copy(), d.fsm.line_dir.copy(),
                             d.fsm._explore_limit_m))
        assert d.k < 20000 and d.out.state != State.DONE
    (why1, _, dir1, _), (why2, p2, dir2, limit2) = searches
    assert "recovered, back to the wall" in why1
    assert "recovered, at the last touch" in why2
    to_touch = touch - p2
    np.testing.assert_allclose(dir2, to_touch / np.linalg.norm(to_touch), atol=1e-9)
    assert limit2 == pytest.approx(float(np.linalg.norm(to_touch)))
    assert float(dir1 @ dir2) < 0.999                 # not the first search's line again
    # flown to the limit without a touch: no wall there either, the next recovery
    while d.out.state == State.EXPLORATION:
        d.step()
        d.track()
    assert d.out.state in (State.RECOVER, State.RETURN)

"""The state machine's continuous contact normal (``control.normal_mode: continuous``).

C_n at any angle, held in the world and followed from the pressing force with the sliding
friction taken out; lambda is C_n turned +90 deg (the wall on the right); the held yaw
squares the body to it. Hand-built inputs as in tests/test_fsm.py (its ``Drive``): walls at
angles no body axis has, with physical checks on the normal, the setpoints and the yaw.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from snamd.config import ConfigError, config_from_dict
from snamd.frames import angle_diff
from snamd.fsm import AXES, SnamFsm
from snamd.types import State
from tests.test_fsm import DT, NONE, Drive, cross

CONT = {"control": {"normal_mode": "continuous"}}


def unit(deg: float) -> np.ndarray:
    return np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])


def ang_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Signed angle from a to b, degrees."""
    return math.degrees(math.atan2(cross(a, b), float(a @ b)))


def wall_force(d: Drive, cn_w: np.ndarray, n: float, mu: float = 0.0) -> np.ndarray:
    """Body force of a wall whose normal (towards it) is ``cn_w`` in the world, pressing
    with ``n`` and, sliding along the wall-on-the-right direction, friction ``mu n``."""
    lam_w = np.array([-cn_w[1], cn_w[0]])
    return d.rot.T @ (-n * cn_w - mu * n * lam_w)


def drive(yaw: float = 0.3, **extra) -> Drive:
    sections = {k: dict(v) for k, v in CONT.items()}
    for k, v in extra.items():
        sections.setdefault(k, {}).update(v)
    return Drive("snamd", yaw=yaw, mission={"stuck_time_s": 600.0}, **sections)


def test_axis_mode_is_the_default_and_the_thesis_keeps_it():
    assert config_from_dict({}, "snamd").control.normal_mode == "axis"
    assert config_from_dict({}, "thesis").control.normal_mode == "axis"
    with pytest.raises(ConfigError, match="normal_mode"):
        config_from_dict({"control": {"normal_mode": "diagonal"}}, "snamd")


@pytest.mark.parametrize("wall_deg", [-60.0, -25.0, 0.0, 35.0, 170.0])
def test_first_contact_takes_the_normal_from_the_force_at_any_angle(wall_deg):
    """A wall at ``wall_deg`` in the body: C_n points at it (not at the nearest axis) and
    lambda runs along it with the wall on the right."""
    d = drive()
    out = d.to_traversal(f=-2.0 * unit(wall_deg))
    assert out.contact_normal_body is not None
    assert ang_deg(unit(wall_deg), out.contact_normal_body) == pytest.approx(0.0, abs=1e-9)
    assert cross(out.move_dir_body, out.contact_normal_body) == pytest.approx(-1.0)
    assert float(out.move_dir_body @ unit(wall_deg)) == pytest.approx(0.0, abs=1e-12)
    # the name is the nearest body axis
    assert out.contact_normal == max(AXES, key=lambda k: float(AXES[k] @ unit(wall_deg)))


def test_axis_mode_snaps_the_same_contact_to_an_axis():
    d = Drive("snamd", yaw=0.3)
    out = d.to_traversal(f=-2.0 * unit(-25.0))
    assert out.contact_normal == "+X"
    assert out.contact_normal_body == pytest.approx(AXES["+X"])


@pytest.mark.parametrize("mu", [0.0, 0.2])
def test_the_held_normal_converges_on_the_wall_without_the_friction_bias(mu):
    """The first estimate is 20 deg off; the wall pushes along its true normal plus the
    friction of sliding (atan 0.2 = 11 deg of bias in the raw force): after 4 s the held
    normal is on the true one within 1.5 deg."""
    d = drive(yaw=0.0, wrench={"contact_friction": mu})
    d.to_traversal(f=-2.0 * unit(20.0))
    true_w = d.rot @ unit(0.0)
    for k in range(200):
        # the vehicle slides along the wall at the traverse speed (the speed the FSM sees)
        d.pos = d.pos + d.cfg.control.traverse_speed_m_s * DT * np.array([-true_w[1], true_w[0]])
        out = d.step(f=wall_force(d, true_w, 1.3, mu))
        if k == 10:
            early = abs(ang_deg(true_w, d.rot @ out.contact_normal_body))
    late = abs(ang_deg(true_w, d.rot @ out.contact_normal_body))
    assert early > 15.0               # it follows, it does not jump on one sample
    assert late < 1.5


def test_the_held_yaw_squares_the_body_to_the_normal():
    """A wall 25 deg off the body's +X: with a perfect vehicle the yaw turns until C_n is
    on +X, and then the estimator may treat the contact as conformed."""
    d = drive(yaw=0.0)
    true_w = unit(-25.0)
    mu = d.cfg.wrench.contact_friction           # the friction the FSM expects
    d.to_traversal(f=wall_force(d, true_w, 2.0))
    assert not d.fsm.conformed
    for _ in range(500):
        out = d.step(f=wall_force(d, true_w, 1.3, mu))
        d.track()
        d.pos = d.pos - (d.rot @ d.fsm.cn_b) * float(d.sp_body() @ d.fsm.cn_b)  # wall stops it
    assert out.contact_normal == "+X"
    assert abs(ang_deg(AXES["+X"], out.contact_normal_body)) < 3.0
    assert math.degrees(angle_diff(d.yaw, 0.0)) == pytest.approx(-25.0, abs=3.0)
    assert d.fsm.conformed


def test_a_curved_wall_becomes_short_faces_none_of_them_a_corner():
    """A wall whose normal turns steadily (a pillar): every FACE_TURN_DEG of turn the
    mapper gets a new face, never a corner."""
    d = drive(yaw=0.0)
    d.to_traversal(f=wall_force(d, unit(0.0), 2.0))
    faces, corners = {d.out.face_id}, 0
    for k in range(1500):                        # 30 s, the normal turning at 3 deg/s
        out = d.step(f=wall_force(d, unit(-3.0 * k * DT), 1.3))
        faces.add(out.face_id)
        corners += out.corner
    assert out.state == State.TACTILE_TRAVERSAL
    turned = abs(ang_deg(unit(0.0), d.rot @ out.contact_normal_body))
    assert turned > 80.0                         # it followed the curve
    assert corners == 0
    assert len(faces) >= int(turned // SnamFsm.FACE_TURN_DEG)


def test_a_spike_ahead_is_not_a_concave_corner_a_wall_ahead_is():
    d = drive(yaw=0.0)
    d.to_traversal(f=wall_force(d, unit(0.0), 2.0))
    for _ in range(50):
        d.step(f=wall_force(d, unit(0.0), 1.3))
    face = d.out.face_id
    lam_b = d.fsm.lam_b.copy()
    spike = wall_force(d, unit(0.0), 1.3) - 2.0 * lam_b     # pushed back along lambda
    for _ in range(3):                                       # 0.06 s < AHEAD_S
        out = d.step(f=spike)
    out = d.step(f=wall_force(d, unit(0.0), 1.3))
    assert out.contact_normal == "+X" and out.face_id == face and not out.corner
    for _ in range(int(SnamFsm.AHEAD_S / DT) + 1):
        out = d.step(f=spike)
        if out.corner:
            break
    assert out.corner and out.contact_normal == "+Y"
    # the new C_n is the old lambda (as the spike turned the held normal, a few degrees)
    assert ang_deg(lam_b, out.contact_normal_body) == pytest.approx(0.0, abs=10.0)


def test_a_guard_held_touching_is_a_first_contact_before_the_force_reaches_f0():
    """A glancing hit: 0.8 N (below f_0 = 1.5 N) with a guard bent for TOUCH_S starts
    Traversal in continuous mode; axis mode waits for f_0; a touch with no force does not."""
    f = -0.8 * unit(-40.0)
    gc = (False, False, False, True)
    for mode, expect in (("continuous", True), ("axis", False)):
        d = Drive("snamd", yaw=0.2, control={"normal_mode": mode})
        for _ in range(3):
            d.step()
        started = False
        for _ in range(int(SnamFsm.TOUCH_S / DT) + 2):
            started |= d.step(f=f, gc=gc).state == State.TACTILE_TRAVERSAL
        assert started == expect, mode
    d = drive()
    for _ in range(20):
        assert d.step(f=(-0.1, 0.0), gc=gc).state == State.EXPLORATION
    for _ in range(20):
        assert d.step(f=f, gc=NONE).state == State.EXPLORATION


# a wall on +X (C_n), lambda +Y: FL and FR on it, pushed back along -X
ON_WALL = np.array([(-1.0, 0.0), (0.0, 0.0), (0.0, 0.0), (-1.0, 0.0)])


def following(seconds: float = 3.0) -> Drive:
    """Sliding along a wall on +X with both front guards on it, the arm springs reporting
    their contact normals (FL, RL, RR, FR)."""
    d = drive(yaw=0.0)
    d.to_traversal(f=wall_force(d, unit(0.0), 2.0), gc=(True, False, False, True))
    v = d.cfg.control.traverse_speed_m_s
    for _ in range(int(seconds / DT)):
        d.step(f=wall_force(d, unit(0.0), 1.3), gc=(True, False, False, True),
               normals=ON_WALL, pos=d.move([0.0, v * DT]))
    assert d.out.state == State.TACTILE_TRAVERSAL and d.out.contact_normal == "+X"
    return d


def test_a_guard_pushed_back_from_ahead_is_a_concave_corner_below_f0():
    """Wedged in a corner the push along lambda stays under f_0 (the carrot's bound caps
    it); the arm springs feel the wall ahead all the same: a guard on the free side (RL)
    pushed back against lambda for AHEAD_S is a concave corner, with no force from ahead."""
    d = following()
    face = d.out.face_id
    gc = (True, True, False, True)
    normals = ON_WALL.copy()
    normals[1] = -d.fsm.lam_b                    # RL pushed back along -lambda
    f = wall_force(d, unit(0.0), 1.3)            # nothing from ahead in the force
    out = None
    for k in range(int(SnamFsm.AHEAD_S / DT) + 2):
        out = d.step(f=f, gc=gc, normals=normals)
        if k < int(SnamFsm.AHEAD_S / DT) - 1:
            assert not out.corner and out.face_id == face       # not one tick of it
        if out.corner:
            break
    assert out.corner and out.contact_normal == "+Y"
    # just on a wall, its face not yet followed GOOD_FACE_M: not yet a corner
    g = drive(yaw=0.0)
    g.to_traversal(f=wall_force(g, unit(0.0), 2.0), gc=(True, False, False, True))
    for _ in range(20):
        out = g.step(f=wall_force(g, unit(0.0), 1.3), gc=gc, normals=normals)
        assert not out.corner and out.contact_normal == "+X"
    # the same guards without their normals (no arm model): the force says nothing
    e = following()
    for _ in range(20):
        out = e.step(f=wall_force(e, unit(0.0), 1.3), gc=gc)
        assert not out.corner and out.contact_normal == "+X"


def test_the_leading_guard_touching_ahead_after_the_face_ended_is_not_a_corner():
    """The face ended under the leading guard (FL gone, FR on it): FL touching something
    ahead now is the far side of a gap it dropped into, not a corner; RL touching ahead
    is a wall across the whole front, a corner even with the face read as ended."""
    for guard, corner in ((0, False), (1, True)):
        d = following()
        for _ in range(6):
            d.step(f=wall_force(d, unit(0.0), 1.0), gc=(False, False, False, True),
                   normals=ON_WALL, pos=d.move([0.0, 0.0024]))
        assert d.fsm._past_end
        gc = [False, False, False, True]
        gc[guard] = True
        normals = ON_WALL.copy()
        normals[guard] = -d.fsm.lam_b
        seen = False
        for _ in range(int(SnamFsm.AHEAD_S / DT) + 3):
            out = d.step(f=wall_force(d, unit(0.0), 1.0), gc=tuple(gc), normals=normals)
            seen |= out.corner
        assert seen == corner, guard

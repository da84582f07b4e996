"""Mappers against scripted contacts whose geometry is known exactly.

ContactMapper: a straight wall at a known distance in front presses both front guards; the
arms bend until the guard rims lie on the wall (snamd/vehicle.py geometry), the springs'
bends follow from the force, and the map points must be the rims' touching points.
BlockMapper: the thesis' Algorithm 4 as its figures show it (0.25 x 0.08 x 0.5 m blocks
behind the wall, their wall-side face 0.21 m along C_n; the right-angled corner block with
its vertex on the corner and its bars along both faces), fed at 50 Hz, mapping at 30 Hz.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from snamd.config import MappingConfig, VehicleConfig, WrenchConfig
from snamd.frames import rot_body_to_world
from snamd.mapping import STRAIGHT_MIN_SPAN_M, BlockMapper, ContactMapper, make_mapper
from snamd.vehicle import VehicleGeometry, unit
from snamd.wrench import arm_spring_forces

GEOM = VehicleGeometry(VehicleConfig())
AXES = {"+X": np.array([1.0, 0.0]), "-X": np.array([-1.0, 0.0]),
        "+Y": np.array([0.0, 1.0]), "-Y": np.array([0.0, -1.0])}


def front_wall_contact(d_wall_m: float):
    """Both front guards pressed by a wall ``d_wall_m`` ahead of the CG (body frame).

    Returns (bends (4,), per-guard force magnitude N, touching points (2, 2) body).
    The bend is the one that puts the bent guard's rim on the wall, the force is the
    spring equilibrium k theta = L (t . F) with F along -x.
    """
    g = GEOM
    hx = g.hinge_body_m[0, 0]
    c = (d_wall_m - g.guard_radius_m - hx) / g.lever_m     # cos(az + theta) of the bent arm
    th = math.acos(c) - math.radians(45.0)                  # front-left bends CCW (back)
    bends = np.array([th, 0.0, 0.0, -th])                   # front-right mirrors it
    t_fl = unit(g.az_rad[0] + th + math.pi / 2)
    f_mag = g.stiffness_nm_rad * th / (g.lever_m * float(t_fl @ [-1.0, 0.0]))
    centres = g.guard_centres_body_m(bends)
    touch = np.array([[d_wall_m, centres[0, 1]], [d_wall_m, centres[3, 1]]])
    return bends, f_mag, touch


def _world(pos, yaw, pts_b):
    return np.asarray(pos)[:2] + np.asarray(pts_b) @ rot_body_to_world(yaw).T


def _update(m, pos, yaw, f_body, guard_f=None, bends=None, cn=None, corner=False, pcn=None,
            guard_normal=None):
    return m.update(pos_enu_m=np.asarray(pos, float), yaw_rad=yaw,
                    f_body_n=np.asarray(f_body, float), guard_f_body_n=guard_f,
                    bend_rad=bends, contact_normal_body=cn, corner=corner,
                    prev_contact_normal_body=pcn, guard_normal_body=guard_normal)


# --------------------------------------------------------------------------- ContactMapper


@pytest.mark.parametrize("yaw", [0.0, 0.7])
@pytest.mark.parametrize("d_wall", [0.205, 0.195])
def test_contact_points_are_the_guard_rims_on_the_wall(yaw, d_wall):
    bends, f_mag, touch_b = front_wall_contact(d_wall)
    assert 0.5 < f_mag < 3.0 and 0.0 < bends[0] < math.radians(30)
    af = arm_spring_forces(GEOM, bends, WrenchConfig())        # the estimator's view
    np.testing.assert_allclose(af.f_body_n, [-2.0 * f_mag, 0.0], atol=0.01 * f_mag)
    pos = np.array([1.234, -0.567, 0.8])
    m = ContactMapper(GEOM, MappingConfig())
    pts = _update(m, pos, yaw, af.f_body_n, af.guard_f_body_n, af.bend_rad)
    assert pts.shape == (2, 3)
    n_w = rot_body_to_world(yaw) @ [1.0, 0.0]                  # wall normal, world
    t_w = rot_body_to_world(yaw) @ [0.0, 1.0]                  # along the wall, world
    rel = pts[:, :2] - pos[:2]
    np.testing.assert_allclose(rel @ n_w, d_wall, atol=0.002)   # on the wall line
    along = np.sort(rel @ t_w)
    np.testing.assert_allclose(along, np.sort(touch_b[:, 1]), atol=0.002)  # at the rims
    # and point for point: each guard's point is its own rim's touching point
    expect = _world(pos, yaw, touch_b)
    for p in pts:
        assert np.min(np.linalg.norm(expect - p[:2], axis=1)) < 0.002
    assert np.all(pts[:, 2] == pos[2])                          # z = vehicle z


def _sliding_contact_forces(d_wall: float, slide_sign: float):
    """Guards pressed onto a front wall ``d_wall`` ahead while sliding along it: the bends
    are set by the geometry (rims on the wall), the normal force N follows from the spring
    with Coulomb friction -mu N s acting at the rim point (it has a moment about the hinge)."""
    bends, _, touch_b = front_wall_contact(d_wall)
    cfg = WrenchConfig()
    v = np.array([0.0, 0.1 * slide_sign])
    af = arm_spring_forces(GEOM, bends, cfg, v, 0.0)
    return af, touch_b, cfg.contact_friction


@pytest.mark.parametrize("slide_sign", [1.0, -1.0])
def test_sliding_contact_points_are_still_the_touching_points(slide_sign):
    """With friction the guard force N (d - mu s) is tilted by atan(mu) = 11 deg; its line
    meets the rim r sin(11 deg) = 17 mm along the wall from the touching point. The mapper
    puts the point along the contact normal d the arm model reports instead."""
    af, touch_b, mu = _sliding_contact_forces(0.205, slide_sign)
    assert mu > 0 and abs(af.f_body_n[1]) > 0.1          # friction is in the guard forces
    for i in (0, 3):                                      # ... but not in the normals
        np.testing.assert_allclose(af.guard_normal_body[i], [-1.0, 0.0], atol=1e-12)
    m = ContactMapper(GEOM, MappingConfig())
    pts = _update(m, [0.0, 0.0, 1.0], 0.0, af.f_body_n, af.guard_f_body_n, af.bend_rad,
                  guard_normal=af.guard_normal_body)
    assert len(pts) == 2
    for p in pts:
        assert np.min(np.linalg.norm(touch_b - p[:2], axis=1)) < 0.002, (p, touch_b)
    # the force's own direction would have put them off by the tilt
    m = ContactMapper(GEOM, MappingConfig())
    tilted = _update(m, [0.0, 0.0, 1.0], 0.0, af.f_body_n, af.guard_f_body_n, af.bend_rad)
    off = [np.min(np.linalg.norm(touch_b - p[:2], axis=1)) for p in tilted]
    expect = GEOM.guard_radius_m * math.sin(math.atan(mu))
    np.testing.assert_allclose(off, expect, rtol=0.1)


# --------------------------------------------------------------------------- ContactMapper:
# holding points back at the ends of faces. The front-left guard alone touches; its rim
# point is placed exactly on a scripted track (the vehicle's pose is solved for it).

RIM_FL_B = GEOM.guard_centres_body_m()[0] + [GEOM.guard_radius_m, 0.0]


def _feed_fl(m, point_w, yaw, face_id, touching=True):
    pos = np.array([*(np.asarray(point_w, float) - rot_body_to_world(yaw) @ RIM_FL_B), 0.7])
    gf, gn = np.zeros((4, 2)), np.zeros((4, 2))
    if touching:
        gf[0], gn[0] = (-1.2, 0.0), (-1.0, 0.0)
    return m.update(pos_enu_m=pos, yaw_rad=yaw, f_body_n=gf.sum(axis=0), guard_f_body_n=gf,
                    bend_rad=None, contact_normal_body=AXES["+X"], corner=False,
                    prev_contact_normal_body=None, move_dir_body=AXES["+Y"], face_id=face_id,
                    guard_normal_body=gn)


def test_contact_mapper_holds_unconfirmed_points_and_the_face_tail():
    """A guard's point is released only once the guard has touched CONFIRM_M further on,
    nothing of a face before enough of it is known for the straight filter to judge it
    (STRAIGHT_MIN_SPAN_M confirmed), and the last TAIL_M of the face stays held (for a
    corner cut); flush releases all."""
    m = ContactMapper(GEOM, MappingConfig())
    x_wall = 1.0
    behind = ContactMapper.CONFIRM_M + ContactMapper.TAIL_M
    released = []
    for y in np.arange(0.0, 0.5001, 0.002):
        new = _feed_fl(m, (x_wall, y), 0.0, 1)
        released.append(new)
        if len(new):
            assert new[:, 1].max() <= y - behind + 0.01      # the map stays behind the guard
            assert y >= STRAIGHT_MIN_SPAN_M + ContactMapper.CONFIRM_M - 0.005
    released = np.vstack(released)
    assert released[:, 1].max() == pytest.approx(0.5 - behind, abs=0.01)
    rest = m.flush()
    assert len(m.flush()) == 0                               # once
    pts = np.vstack([released, rest])
    np.testing.assert_allclose(pts[:, 0], x_wall, atol=1e-9)   # all on the wall
    assert rest[:, 1].min() > released[:, 1].max()
    assert pts[:, 1].max() == pytest.approx(0.5, abs=0.01)   # up to where the guard was
    assert len(pts) == 51                                    # one per 1 cm cell, 0 .. 0.50


@pytest.mark.parametrize("centre", [(0.0, 0.0), (30.0, -20.0), (-7.0, 12.0)])
def test_a_guard_rolling_round_a_curve_is_confirmed_wherever_the_origin_is(centre):
    """Axis mode round a pillar: the body turns with the curve, so lambda (a body axis)
    turns too. A guard has gone on when its contact point has moved CONFIRM_M along the
    way it moves now; the difference of two points' coordinates along two different
    lambdas is not that, and depended on where the world's origin was (a generated
    ellipse: a guard's 148 samples over 3 s never confirmed, 16 cm of outline lost when
    the guard let go). A quarter of a 0.3 m pillar, then the guard leaves."""
    m = ContactMapper(GEOM, MappingConfig())
    c, r = np.asarray(centre), 0.3
    arc, out = [], []
    # the wall on +X, moving along +Y round a convex curve: the body turns clockwise
    for yaw in np.linspace(0.0, -math.pi / 2, 240):
        rim = c - r * np.array([math.cos(yaw), math.sin(yaw)])
        arc.append(rim)
        out.append(m.update(**_fl_contact(rim, yaw, 1, True)))
    for k in range(1, 40):                 # let go: the vehicle moves off, 8 cm
        out.append(m.update(**_fl_contact(arc[-1] + [0.0, -0.002 * k], -math.pi / 2, 1,
                                          False)))
    out.append(m.flush())
    mapped = np.vstack(out)[:, :2]
    assert len(mapped) > 0
    arc = np.asarray(arc)
    # the arc up to the last CONFIRM_M before the guard let go is in the map
    d = np.linalg.norm(arc[:, None, :] - mapped[None], axis=2).min(axis=1)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(arc, axis=0), axis=1))]
    confirmed_part = s <= s[-1] - ContactMapper.CONFIRM_M - 0.01
    assert (d[confirmed_part] <= 0.02).mean() > 0.95


def _fl_contact(rim_w, yaw, face_id, touching):
    pos = np.array([*(np.asarray(rim_w, float) - rot_body_to_world(yaw) @ RIM_FL_B), 0.7])
    gf, gn = np.zeros((4, 2)), np.zeros((4, 2))
    if touching:
        gf[0], gn[0] = (-1.2, 0.0), (-1.0, 0.0)
    return dict(pos_enu_m=pos, yaw_rad=yaw, f_body_n=gf.sum(axis=0), guard_f_body_n=gf,
                bend_rad=None, contact_normal_body=AXES["+X"], corner=False,
                prev_contact_normal_body=None, move_dir_body=AXES["+Y"], face_id=face_id,
                guard_normal_body=gn)


def test_contact_mapper_keeps_a_flickering_guards_points():
    """A guard sharing a face's load with another flickers on and off it (a room's corner,
    the vehicle creeping out of it): breaks shorter than BREAK_M of the vehicle's travel
    do not drop its unconfirmed points, so the face is mapped as if it never let go. A
    longer break is a guard that left the face: its unconfirmed points go."""
    x_wall = 1.0
    ys = np.arange(0.0, 0.5001, 0.002)
    steady = ContactMapper(GEOM, MappingConfig())
    flicker = ContactMapper(GEOM, MappingConfig())
    a = [_feed_fl(steady, (x_wall, y), 0.0, 1) for y in ys] + [steady.flush()]
    b = [_feed_fl(flicker, (x_wall, y), 0.0, 1, touching=(k % 6) >= 2)   # 2 ticks off in 6
         for k, y in enumerate(ys)] + [flicker.flush()]
    a, b = np.vstack(a), np.vstack(b)
    assert len(a) == 51
    assert len(b) >= 49                      # the cells a few off-ticks fall on may be empty
    np.testing.assert_allclose(b[:, 0], x_wall, atol=1e-9)
    # a break longer than BREAK_M: the points held before it are dropped
    gone = ContactMapper(GEOM, MappingConfig())
    for y in np.arange(0.0, 0.3, 0.002):
        _feed_fl(gone, (x_wall, y), 0.0, 1)
    held = sum(len(v) for v in gone._pending.values())
    assert held > 0
    for y in np.arange(0.3, 0.3 + ContactMapper.BREAK_M + 0.01, 0.002):
        _feed_fl(gone, (x_wall, y), 0.0, 1, touching=False)
    assert not gone._pending


def test_contact_mapper_corner_cut_survives_a_transient_face_and_binds_later_points():
    """At a convex corner lambda may swing through a diagonal for a tick with no contact
    (a face with no point of its own): the corner behind is still cut when the next face's
    line is known. And once cut, a sample that arrives later past the cut (a trailing guard
    still rounding the edge) is not the new face's: the map stays inside the corner."""
    m = ContactMapper(GEOM, MappingConfig())
    x1, ye = 1.0, 0.5
    out = [_feed_fl(m, (x1, y), 0.0, 1) for y in np.arange(0.0, ye + 0.06, 0.002)]
    out.append(_feed_fl(m, (x1 + 0.01, ye + 0.01), -math.pi / 4, 9, touching=False))
    out += [_feed_fl(m, (x, ye), -math.pi / 2, 2) for x in np.arange(x1 - 0.03, x1 + 0.3, 0.002)]
    out.append(_feed_fl(m, (x1 - 0.02, ye), -math.pi / 2, 2))     # late, past the cut
    out += [_feed_fl(m, (x, ye), -math.pi / 2, 2) for x in np.arange(x1 + 0.3, x1 + 0.6, 0.002)]
    pts = np.vstack(out + [m.flush()])
    assert np.all(pts[:, 0] >= x1 - 1e-9) and np.all(pts[:, 1] <= ye + 1e-9)
    face1 = pts[np.abs(pts[:, 0] - x1) < 1e-6]
    assert face1[:, 1].max() > ye - 0.02                  # cut at the corner, not released


def test_contact_mapper_short_face_released_at_the_end():
    """A face too short for the straight filter to judge keeps its points until it ends
    (here: the mission's end) and then gives every one of them."""
    m = ContactMapper(GEOM, MappingConfig())
    out = [_feed_fl(m, (1.0, y), 0.0, 1) for y in np.arange(0.0, 0.2001, 0.002)]
    assert sum(len(p) for p in out) == 0
    assert len(m.flush()) == 21


def test_contact_mapper_drops_the_roll_off_and_cuts_an_outer_corner():
    """A box corner at (1.0, 0.5): face 1 is x = 1.0 below y = 0.5 (C_n towards +x), face 2
    is y = 0.5 beyond x = 1.0 (after a 90 deg clockwise pivot). The guard's point rolls
    6 cm past the edge on face 1 and arrives 3 cm early on face 2; the map must not."""
    m = ContactMapper(GEOM, MappingConfig())
    x1, ye = 1.0, 0.5
    out1 = [_feed_fl(m, (x1, y), 0.0, 1) for y in np.arange(0.0, ye + 0.06, 0.002)]
    out2 = []
    for x in np.arange(x1 - 0.03, x1 + 0.3, 0.002):
        out2.append(_feed_fl(m, (x, ye), -math.pi / 2, 2))
        if x < x1 + ContactMapper.LINE_M - 0.03:            # face 2's line not known yet:
            assert not any(len(p) and np.any(np.abs(p[:, 0] - x1) < 1e-6) and
                           p[:, 1].max() > ye - ContactMapper.TAIL_M for p in out2)
    pts = np.vstack(out1 + out2 + [m.flush()])
    # the roll-off is gone: nothing beyond either face, i.e. outside the box's corner
    assert np.all(pts[:, 0] >= x1 - 1e-9) and np.all(pts[:, 1] <= ye + 1e-9)
    # every point on a face (the 1 cm cell holding the corner averages samples of both
    # faces: that one may sit up to half a cell inside the corner)
    d_face = np.minimum(np.abs(pts[:, 0] - x1), np.abs(pts[:, 1] - ye))
    assert np.sum(d_face > 1e-6) <= 1 and np.all(d_face <= 0.005)
    # and the map reaches the corner, where the faces' lines meet, from both sides
    assert np.min(np.linalg.norm(pts[:, :2] - [x1, ye], axis=1)) < 0.01
    face1 = pts[np.abs(pts[:, 0] - x1) < 1e-6]
    face2 = pts[np.abs(pts[:, 1] - ye) < 1e-6]
    assert face1[:, 1].max() > ye - 0.02 and face2[:, 0].min() < x1 + 0.02
    assert face1[:, 1].min() < 0.01 and face2[:, 0].max() == pytest.approx(x1 + 0.3, abs=0.01)


def test_a_loop_closed_past_a_known_corner_stops_at_that_corner():
    """A loop closes a little past its start, on the first face again, and the mission's
    end releases that face's tail with no next face to cut it at: the guard's roll-off
    round the corner ahead would land beyond it. That corner was cut on the first pass,
    on the same line: the tail ends there."""
    m = ContactMapper(GEOM, MappingConfig())
    x1, ye = 1.0, 0.5
    out = [_feed_fl(m, (x1, y), 0.0, 1) for y in np.arange(0.0, ye + 0.06, 0.002)]
    out += [_feed_fl(m, (x, ye), -math.pi / 2, 2) for x in np.arange(x1 - 0.03, x1 + 0.4, 0.002)]
    # ... round the loop to the face before the first (y = -0.4), then the first again
    ys = -0.4
    out += [_feed_fl(m, (x, ys), math.pi / 2, 5) for x in np.arange(x1 + 0.4, x1 - 0.03, -0.002)]
    out += [_feed_fl(m, (x1, y), 0.0, 6) for y in np.arange(ys - 0.03, ye + 0.06, 0.002)]
    pts = np.vstack(out + [m.flush()])
    assert np.all(pts[:, 1] <= ye + 1e-9), pts[pts[:, 1] > ye]
    face1 = pts[np.abs(pts[:, 0] - x1) < 1e-6]
    assert face1[:, 1].max() > ye - 0.02 and face1[:, 1].min() < ys + 0.02


def test_rest_geometry_would_miss_the_wall():
    """The bent centres matter: rims at rest would sit 1-2 cm inside the wall."""
    d_wall = 0.195
    bends, _, _ = front_wall_contact(d_wall)
    rest = GEOM.guard_centres_body_m()[[0, 3]] + [GEOM.guard_radius_m, 0.0]
    assert np.all(np.abs(rest[:, 0] - d_wall) > 0.015)
    bent = GEOM.guard_centres_body_m(bends)[[0, 3]] + [GEOM.guard_radius_m, 0.0]
    np.testing.assert_allclose(bent[:, 0], d_wall, atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_rigid_mode_uses_the_support_point_of_the_guards(yaw):
    """No arm data: the guards reaching furthest towards -f touch, at the rest rim."""
    m = ContactMapper(GEOM, MappingConfig())
    pos = np.array([-3.21, 4.56, 1.1])
    pts = _update(m, pos, yaw, [-1.6, 0.0])                     # wall in front
    assert pts.shape == (2, 3)
    half = GEOM.half_extent_m()                                 # 0.215 m: the rest rim
    cy = GEOM.guard_centres_body_m()[0, 1]
    rel = pts[:, :2] - pos[:2]
    n_w = rot_body_to_world(yaw) @ [1.0, 0.0]
    t_w = rot_body_to_world(yaw) @ [0.0, 1.0]
    np.testing.assert_allclose(rel @ n_w, half, atol=0.002)
    np.testing.assert_allclose(np.sort(rel @ t_w), [-cy, cy], atol=0.002)
    assert np.all(pts[:, 2] == pos[2])


def test_rigid_mode_oblique_force_touches_one_guard_at_its_support_point():
    m = ContactMapper(GEOM, MappingConfig())
    u = unit(math.radians(30.0))               # obstacle ahead-left
    pts = _update(m, [0.0, 0.0, 0.5], 0.0, -1.8 * u)
    assert pts.shape == (1, 3)
    c_fl = GEOM.guard_centres_body_m()[0]
    np.testing.assert_allclose(pts[0, :2], c_fl + GEOM.guard_radius_m * u, atol=1e-9)
    # it is the support point: no guard rim reaches further along u
    reach = GEOM.guard_centres_body_m() @ u + GEOM.guard_radius_m
    assert pts[0, :2] @ u == pytest.approx(reach.max(), abs=1e-9)


def test_rigid_mode_ignores_a_weak_force():
    m = ContactMapper(GEOM, MappingConfig())
    assert _update(m, [0, 0, 0.5], 0.0, [-0.2, 0.0]).shape == (0, 3)


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_repeating_a_contact_adds_nothing_and_sliding_adds_about_a_point_per_cm(yaw):
    bends, _, _ = front_wall_contact(0.205)
    af = arm_spring_forces(GEOM, bends, WrenchConfig())
    m = ContactMapper(GEOM, MappingConfig())
    pos0 = np.array([1.0043, 2.0047, 0.9])
    first = _update(m, pos0, yaw, af.f_body_n, af.guard_f_body_n, af.bend_rad)
    assert len(first) == 2
    for _ in range(20):
        assert len(_update(m, pos0, yaw, af.f_body_n, af.guard_f_body_n, af.bend_rad)) == 0
    t_w = np.array([*(rot_body_to_world(yaw) @ [0.0, 1.0]), 0.0])
    new = []
    for k in range(1, 51):                                     # 5 cm along the wall, 1 mm steps
        p = _update(m, pos0 + 0.001 * k * t_w, yaw, af.f_body_n, af.guard_f_body_n,
                    af.bend_rad)
        new.append(p)
    new = np.vstack(new)
    left = (new[:, :2] - pos0[:2]) @ t_w[:2] > 0               # the front-left guard's points
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    for n in (int(left.sum()), int((~left).sum())):
        # a 5 cm track crosses 5 cells of a 1 cm grid along one axis, up to 5 (|c| + |s|)
        # cells on a world-aligned grid when the wall is diagonal
        assert 5 * max(c, s) - 1 <= n <= 5 * (c + s) + 1, n
        if yaw == 0.0:
            assert n == 5
    assert np.all(new[:, 2] == pos0[2])
    assert len(m.cells) == 2 + len(new)


def test_height_override_sets_z():
    m = ContactMapper(GEOM, MappingConfig(height_m=1.5))
    pts = _update(m, [0, 0, 0.7], 0.0, [-2.0, 0.0])
    assert np.all(pts[:, 2] == 1.5)


def test_make_mapper_picks_the_profile_mapper():
    assert isinstance(make_mapper(GEOM, MappingConfig()), ContactMapper)
    assert isinstance(make_mapper(GEOM, MappingConfig(mapper="block")), BlockMapper)


# --------------------------------------------------------------------------- BlockMapper


def _small_cfg(**kw) -> MappingConfig:
    return MappingConfig(mapper="block", **kw)


def _feed(m, pos, yaw, cn, lam, n=1, f=1.6):
    """``n`` 50 Hz calls at one pose, pressed with ``f`` along C_n; all the points."""
    cn_b, lam_b = AXES[cn], AXES[lam]
    out = [m.update(pos_enu_m=np.asarray(pos, float), yaw_rad=yaw, f_body_n=-f * cn_b,
                    guard_f_body_n=None, bend_rad=None, contact_normal_body=cn_b,
                    corner=False, prev_contact_normal_body=None, move_dir_body=lam_b)
           for _ in range(n)]
    return np.vstack(out)


def _slide(m, start, end, yaw, cn, lam, speed=0.12):
    """Slide from ``start`` to ``end`` (world x, y; z = 0.7) at ``speed``, 50 Hz calls."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    n = max(1, int(round(np.linalg.norm(b - a) / speed / 0.02)))
    pts = [_feed(m, (*(a + (b - a) * k / n), 0.7), yaw, cn, lam) for k in range(n + 1)]
    return np.vstack(pts)


@pytest.mark.parametrize("yaw", [0.0, 0.7, 2.5])
@pytest.mark.parametrize("cn", ["+X", "-X", "+Y", "-Y"])
def test_obstacle_block_lies_behind_the_wall_from_the_bounding_box_edge(yaw, cn):
    """A block centred on the 0.21 m bounding-box edge would straddle the wall and make a
    box 8 cm too long; its wall-side face is on the edge (the wall) instead."""
    cfg = _small_cfg()
    m = BlockMapper(GEOM, cfg, seed=1)
    pos = np.array([2.0, -1.0, 0.7])
    lam = {"+X": "+Y", "-X": "-Y", "+Y": "-X", "-Y": "+X"}[cn]
    # the heading must be steady for half a second (15 updates of the 30 Hz node)
    assert len(_feed(m, pos, yaw, cn, lam, n=24)) == 0
    held = _feed(m, pos, yaw, cn, lam, n=2)
    assert len(held) == 0                    # placed, held until the face goes on or ends
    pts = m.flush()
    assert pts.shape == (cfg.block_points, 3) == (10000, 3)
    rot = rot_body_to_world(yaw)
    n_w = rot @ AXES[cn]                                   # towards the obstacle, world
    t_w = np.array([-n_w[1], n_w[0]])                      # along the wall, world
    rel = pts[:, :2] - pos[:2]
    along, across, z = rel @ t_w, rel @ n_w, pts[:, 2] - pos[2]
    for v, lo, hi in ((along, -0.125, 0.125), (across, 0.21, 0.29), (z, -0.25, 0.25)):
        assert v.min() >= lo - 1e-9 and v.max() <= hi + 1e-9
        assert v.min() < lo + 0.002 and v.max() > hi - 0.002      # filled to the faces
    assert m.flush().shape == (0, 3)


def test_blocks_follow_the_wall_one_per_block_length_at_30_hz():
    m = BlockMapper(GEOM, _small_cfg(block_points=400, corner_block_points=1200))
    # fast along a wall at x = 1.0 (the CG 0.21 m off it), so the 30 Hz steps show
    pts = _slide(m, (0.79, 0.0), (0.79, 2.0), 0.0, "+X", "+Y", speed=0.6)
    pts = np.vstack([pts, m.flush()])
    assert np.all(pts[:, 0] >= 1.0 - 1e-9) and np.all(pts[:, 0] <= 1.08 + 1e-9)
    n_blocks = len(pts) // 400
    assert len(pts) == 400 * n_blocks and 7 <= n_blocks <= 8
    centres = np.sort([pts[k * 400:(k + 1) * 400, 1].mean() for k in range(n_blocks)])
    gaps = np.diff(centres)
    # a block per block length (0.25 m), placed on the 30 Hz node's updates: 0.6 m/s is
    # 2 cm per update (1.2 cm per 50 Hz call), so some gaps exceed 0.25 + 1.2 cm
    assert np.all(gaps > 0.25 - 0.01) and np.all(gaps < 0.25 + 0.02 + 0.01)
    assert gaps.max() > 0.262


def _box_corner(m):
    """The thesis' box corner (x >= 1.0, y <= 0.5 is the box): along its west face going
    +y, a clockwise Tactile Turn about the face point, then along its north face going +x."""
    pts = [_slide(m, (0.79, -0.3), (0.79, 0.40), 0.0, "+X", "+Y")]
    turning = []
    p = np.array([1.0, 0.40])
    for k in range(1, 301):                                 # 90 deg at 0.26 rad/s
        yaw = -math.pi / 2 * k / 300
        c = p + rot_body_to_world(yaw) @ np.array([-0.21, 0.0])
        turning.append(_feed(m, (*c, 0.7), yaw, "+X", "+Y", f=1.0))
    end = p + np.array([0.0, 0.21])                         # then pressed on the north face
    pts.append(np.vstack(turning))
    pts.append(_slide(m, (end[0] + 0.0, 0.71), (1.7, 0.71), -math.pi / 2, "+X", "+Y"))
    pts.append(m.flush())
    return pts


def test_corner_block_sits_on_the_box_corner_along_both_faces():
    """The corner block's L has its vertex on the corner and its bars on the two faces,
    behind them (inside the box); nothing is stamped while the vehicle yaws round it."""
    cfg = _small_cfg()
    m = BlockMapper(GEOM, cfg, seed=3)
    west, turning, north, last = _box_corner(m)
    assert len(turning) == 0                   # the body's C_n sweeps the world: no blocks
    pts = np.vstack([west, turning, north, last])
    # nothing outside the box: the map's outline is the box's
    assert pts[:, 0].min() >= 1.0 - 1e-9 and pts[:, 1].max() <= 0.5 + 1e-9
    corner = pts[(pts[:, 0] < 1.0 + 0.375 + 1e-9) & (pts[:, 1] > 0.5 - 0.375 - 1e-9)]
    # the L: each point on the west bar (x within 8 cm of the face) or the north bar
    on_west = corner[:, 0] <= 1.08 + 1e-9
    on_north = corner[:, 1] >= 0.42 - 1e-9
    assert np.all(on_west | on_north)
    # axis-aligned bars of 1.5 block lengths from the vertex at (1.0, 0.5), filled
    assert corner[on_west, 1].min() < 0.5 - 0.375 + 0.01
    assert corner[on_north, 0].max() > 1.0 + 0.375 - 0.01
    assert corner[:, 0].min() < 1.0 + 0.002 and corner[:, 1].max() > 0.5 - 0.002
    assert len(corner) >= cfg.corner_block_points


def test_concave_corner_block_closes_the_room_corner():
    """Into a room corner (walls x = 1.0 and y = 1.0, the vehicle inside): C_n turns from
    +X to +Y. The L lies behind both walls, its outer square filled."""
    m = BlockMapper(GEOM, _small_cfg(), seed=4)
    a = _slide(m, (0.79, 0.0), (0.79, 0.79), 0.0, "+X", "+Y")
    b = _slide(m, (0.79, 0.79), (0.0, 0.79), 0.0, "+Y", "-X")
    pts = np.vstack([a, b, m.flush()])
    inside_room = (pts[:, 0] < 1.0 - 1e-9) & (pts[:, 1] < 1.0 - 1e-9)
    assert not inside_room.any()
    sq = pts[(pts[:, 0] >= 1.0) & (pts[:, 1] >= 1.0)]
    assert len(sq) > 0 and sq[:, 0].max() <= 1.08 + 1e-9 and sq[:, 1].max() <= 1.08 + 1e-9


def test_no_block_when_the_force_is_not_from_the_contact_normal():
    """After a 180 deg Tactile Turn the wall is beside the vehicle while C_n still says in
    front: Algorithm 4 would stamp blocks into free space."""
    m = BlockMapper(GEOM, _small_cfg(block_points=50, corner_block_points=150))
    cn_b = AXES["+X"]
    for k in range(60):
        out = m.update(pos_enu_m=np.array([0.0, 0.01 * k, 0.7]), yaw_rad=0.0,
                       f_body_n=np.array([-0.1, -1.6]), guard_f_body_n=None, bend_rad=None,
                       contact_normal_body=cn_b, move_dir_body=AXES["+Y"])
        assert len(out) == 0
    assert len(m.flush()) == 0


def test_block_mapper_is_deterministic_for_a_seed():
    pa = np.vstack(_box_corner(BlockMapper(GEOM, _small_cfg(), seed=5)))
    pb = np.vstack(_box_corner(BlockMapper(GEOM, _small_cfg(), seed=5)))
    assert pa.tobytes() == pb.tobytes()


def test_a_concave_corner_leaves_the_old_walls_points_out_of_the_new_face():
    """A room's corner: wall A is x = 1.0 (C_n +X, lambda +Y), wall B is y = 0.5 ahead. At
    the corner the old face's unconfirmed points go to the old face, once: the new face's
    line is wall B's alone, so it fits, and the old face's tail is cut at the corner."""
    m = ContactMapper(GEOM, MappingConfig())
    x_a, y_b = 1.0, 0.5
    out = [_feed_fl(m, (x_a, y), 0.0, 1) for y in np.arange(0.0, y_b - 0.02, 0.002)]
    assert m._pending                      # the last CONFIRM_M of the face, unconfirmed
    # the corner: C_n +Y (wall B), lambda -X; FL slides along wall B
    yaw = 0.0
    rim_b = GEOM.guard_centres_body_m()[0] + [0.0, GEOM.guard_radius_m]
    for k, x in enumerate(np.arange(x_a - 0.02, x_a - 0.4, -0.002)):
        pos = np.array([*(np.array([x, y_b]) - rim_b), 0.7])
        gf, gn = np.zeros((4, 2)), np.zeros((4, 2))
        gf[0], gn[0] = (0.0, -1.2), (0.0, -1.0)
        out.append(m.update(pos_enu_m=pos, yaw_rad=yaw, f_body_n=gf.sum(axis=0),
                            guard_f_body_n=gf, bend_rad=None,
                            contact_normal_body=AXES["+Y"], corner=k == 0,
                            prev_contact_normal_body=AXES["+X"], move_dir_body=AXES["-X"],
                            face_id=2, guard_normal_body=gn))
        if k == 0:
            assert all(abs(p[1] - y_b) < 1e-9 for p in m._face_pts)
    assert m._face_pts and all(abs(p[1] - y_b) < 1e-9 for p in m._face_pts)
    assert m._prev is None                 # the corner was cut: wall B's line was known
    pts = np.vstack(out + [m.flush()])
    d = np.minimum(np.abs(pts[:, 0] - x_a), np.abs(pts[:, 1] - y_b))
    assert np.all(d <= 0.005)


def _two_guard_contact(y_w: float, x_wall: float, other: int, other_x_wall: float,
                       trail_touching: bool, face_id: int = 1) -> dict:
    """Yaw 0, sliding along +Y with a wall on +X: the front-right guard (3, trailing) on
    the wall at ``x_wall`` when ``trail_touching``, and guard ``other`` always touching a
    wall at ``other_x_wall`` (its rim's x), the vehicle at ``y_w``."""
    g = GEOM
    c = g.guard_centres_body_m()
    pos = np.array([x_wall - (c[3, 0] + g.guard_radius_m), y_w, 0.7])
    gf, gn = np.zeros((4, 2)), np.zeros((4, 2))
    side = 1.0 if other_x_wall > pos[0] else -1.0
    gf[other], gn[other] = (-1.2 * side, 0.0), (-side, 0.0)
    if trail_touching:
        gf[3], gn[3] = (-0.4, 0.0), (-1.0, 0.0)
    return dict(pos_enu_m=pos, yaw_rad=0.0, f_body_n=gf.sum(axis=0), guard_f_body_n=gf,
                bend_rad=None, contact_normal_body=AXES["+X"], corner=False,
                prev_contact_normal_body=None, move_dir_body=AXES["+Y"], face_id=face_id,
                guard_normal_body=gn)


@pytest.mark.parametrize("same_wall", [True, False])
def test_a_guard_behind_one_touching_the_same_line_is_not_a_roll_off(same_wall):
    """After a concave corner the new face's trailing guard carries a light share and
    touches only now and then, with breaks longer than BREAK_M. While the leading guard
    touches the same line further on, the face goes on past the trailing guard's
    samples: they are wall, and kept (room-0020: 17-22 cm after every corner were lost).
    A guard touching the opposite wall of a corridor vouches for nothing: the trailing
    guard's lone samples are dropped as before."""
    g = GEOM
    c = g.guard_centres_body_m()
    x_wall = 1.0
    if same_wall:
        other, other_x = 0, x_wall                              # the front-left guard
    else:
        other = 1                                               # the rear-left guard
        other_x = x_wall - (c[3, 0] + g.guard_radius_m) + c[1, 0] - g.guard_radius_m
    m = ContactMapper(GEOM, MappingConfig())
    ys = np.arange(0.0, 0.6, 0.002)
    out = [m.update(**_two_guard_contact(y, x_wall, other, other_x, k % 20 == 0))
           for k, y in enumerate(ys)]
    pts = np.vstack(out + [m.flush()])
    trail_only = (pts[:, 1] < ys[0] + c[0, 1] - 0.01) & (np.abs(pts[:, 0] - x_wall) < 1e-6)
    touched = len(ys[::20])
    lone = int(np.sum(ys[::20] + c[3, 1] < ys[0] + c[0, 1] - 0.01))   # before the lead's
    if same_wall:
        assert trail_only.sum() == lone > 0
        assert np.all(np.abs(pts[:, 0] - x_wall) < 1e-9)
    else:
        assert trail_only.sum() == 0
    assert touched > lone


def _pillar_feed(m: ContactMapper, centre, radius: float, n_ticks: int = 400) -> np.ndarray:
    """Clockwise round a pillar, both front guards on it, the body's +X at its centre:
    the arm model's normal is the body's -X for both, each guard's true one 23 deg off."""
    g = GEOM
    cb = g.guard_centres_body_m()
    rim = radius + g.guard_radius_m
    dist = cb[0, 0] + math.sqrt(rim ** 2 - cb[0, 1] ** 2)     # CG to the pillar's centre
    out = []
    for k in range(n_ticks):
        yaw = -0.004 * k                                      # 0.2 rad/s at 50 Hz
        pos = np.asarray(centre) - dist * np.array([math.cos(yaw), math.sin(yaw)])
        gf, gn = np.zeros((4, 2)), np.zeros((4, 2))
        gf[[0, 3]] = (-0.7, 0.0)
        gn[[0, 3]] = (-1.0, 0.0)
        out.append(m.update(pos_enu_m=np.array([*pos, 0.7]), yaw_rad=yaw,
                            f_body_n=gf.sum(axis=0), guard_f_body_n=gf, bend_rad=None,
                            contact_normal_body=AXES["+X"], corner=False,
                            prev_contact_normal_body=None, move_dir_body=AXES["+Y"],
                            face_id=1, guard_normal_body=gn))
    out.append(m.flush())
    return np.vstack(out)


def test_on_a_pillar_each_guard_is_mapped_along_its_own_normal(monkeypatch):
    """Two guards on a pillar of r = 0.25 m touch it 23 deg off the body axis the arm
    model takes for their normal: there, the rim points lie 7 mm outside the pillar.
    Square to each guard centre's own path they lie on it."""
    centre, radius = np.array([1.0, -0.5]), 0.25
    pts = _pillar_feed(ContactMapper(GEOM, MappingConfig()), centre, radius)
    err = np.abs(np.linalg.norm(pts[:, :2] - centre, axis=1) - radius)
    assert len(pts) > 30                      # 0.4 m of the rim, one a cm
    assert err.mean() < 0.001 and np.percentile(err, 95) < 0.002
    monkeypatch.setattr(ContactMapper, "PATH_NORMAL_MIN_DEG", 90.0)   # the axis alone
    axis = _pillar_feed(ContactMapper(GEOM, MappingConfig()), centre, radius)
    err_axis = np.abs(np.linalg.norm(axis[:, :2] - centre, axis=1) - radius)
    assert err_axis.mean() > 0.005

"""Ground-truth map metrics (sim_bridge.metrics) and the mission plot (snamd.plots)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from sim_bridge.metrics import (
    compute_map_metrics,
    compute_mission_metrics,
    format_summary_table,
)
from sim_bridge.worlds import Wall, World, load_world, world_from_dict
from snamd.geometry import _monotone_chain, convex_hull, min_area_rectangle
from snamd.types import EndReason, State

BOX_X0, BOX_X1, BOX_Y0, BOX_Y1 = 1.0, 2.22, -0.5, 0.5      # sim_bridge/worlds/box.yaml
BOX_C = np.array([(BOX_X0 + BOX_X1) / 2, (BOX_Y0 + BOX_Y1) / 2])


def rect_outline(cx, cy, lx, ly, *, angle=0.0, spacing=0.002, edges=(0, 1, 2, 3), z=0.7):
    """Points on a rectangle's outline, edge order as a CCW box from its min corner:
    0 bottom (-y side), 1 right (+x), 2 top (+y), 3 left (-x) (before rotation)."""
    hx, hy = lx / 2, ly / 2
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    out = []
    for j in edges:
        a, b = corners[j], corners[(j + 1) % 4]
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / spacing)) + 1)
        t = np.linspace(0, 1, n)[:, None]
        out.append(a + t * (b - a))
    p = np.concatenate(out)
    c, s = math.cos(angle), math.sin(angle)
    p = p @ np.array([[c, s], [-s, c]]) + [cx, cy]
    return np.column_stack([p, np.full(len(p), z)])


def box_offset_map(off, spacing=0.002):
    """Points at exactly `off` outside each face of the box (straight parts only)."""
    parts = [
        np.column_stack([np.arange(BOX_X0, BOX_X1, spacing), np.full_like(
            np.arange(BOX_X0, BOX_X1, spacing), BOX_Y0 - off)]),
        np.column_stack([np.full_like(np.arange(BOX_Y0, BOX_Y1, spacing), BOX_X1 + off),
                         np.arange(BOX_Y0, BOX_Y1, spacing)]),
        np.column_stack([np.arange(BOX_X0, BOX_X1, spacing), np.full_like(
            np.arange(BOX_X0, BOX_X1, spacing), BOX_Y1 + off)]),
        np.column_stack([np.full_like(np.arange(BOX_Y0, BOX_Y1, spacing), BOX_X0 - off),
                         np.arange(BOX_Y0, BOX_Y1, spacing)]),
    ]
    p = np.concatenate(parts)
    return np.column_stack([p, np.full(len(p), 0.7)])


def metrics(world, pts, **kw):
    return compute_map_metrics(world, pts, flight_time_s=kw.pop("flight_time_s", 82.0),
                               map_bytes=kw.pop("map_bytes", 1_100_000), **kw)


@pytest.fixture(scope="module")
def box():
    return load_world("box")


@pytest.fixture(scope="module")
def corners():
    return load_world("corners")


# ---------------------------------------------------------------- min-area rectangle


@pytest.mark.parametrize("angle", [0.0, 0.3, -1.2, 2.0])
def test_min_area_rectangle_rotated(angle):
    rng = np.random.default_rng(1)
    pts = rect_outline(1.0, -2.0, 2.0, 0.7, angle=angle, spacing=0.05)
    inner = (rng.uniform(-1, 1, (500, 2)) * [0.99, 0.34])
    c, s = math.cos(angle), math.sin(angle)
    inner = inner @ np.array([[c, s], [-s, c]]) + [1.0, -2.0]
    allp = np.concatenate([pts[:, :2], inner])
    center, (lm, sm), ang = min_area_rectangle(allp)
    assert lm == pytest.approx(2.0, abs=1e-9)
    assert sm == pytest.approx(0.7, abs=1e-9)
    assert center == pytest.approx([1.0, -2.0], abs=1e-9)
    # the long side's direction, reported in [-pi/2, pi/2)
    assert -math.pi / 2 <= ang < math.pi / 2
    d = (ang - angle) % math.pi
    assert min(d, math.pi - d) < 1e-9


def test_min_area_rectangle_random_inside_known_rectangle():
    rng = np.random.default_rng(2)
    lx, ly, angle = 1.5, 0.6, 0.7
    local = rng.uniform(-0.5, 0.5, (20000, 2)) * [lx, ly]
    c, s = math.cos(angle), math.sin(angle)
    pts = local @ np.array([[c, s], [-s, c]]) + [3.0, 4.0]
    center, (lm, sm), ang = min_area_rectangle(pts)
    assert lm <= lx + 1e-12 and sm <= ly + 1e-12
    assert lm == pytest.approx(lx, rel=0.01)
    assert sm == pytest.approx(ly, rel=0.01)
    assert ang == pytest.approx(angle, abs=0.01)
    assert center == pytest.approx([3.0, 4.0], abs=0.01)
    # with the corners added it is exact
    corners = np.array([[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]]) / 2
    pts2 = np.concatenate([pts, corners @ np.array([[c, s], [-s, c]]) + [3.0, 4.0]])
    _, (lm2, sm2), _ = min_area_rectangle(pts2)
    assert (lm2, sm2) == pytest.approx((lx, ly), abs=1e-9)


@pytest.mark.parametrize("pts", [
    np.zeros((0, 2)),
    np.array([[1.0, 2.0]]),
    np.array([[1.0, 2.0], [3.0, 4.0]]),
    np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]),   # collinear
    np.tile([[0.5, 0.5]], (50, 1)),                              # all the same
    np.column_stack([np.linspace(0, 1, 1000), 2 * np.linspace(0, 1, 1000)]),
])
def test_min_area_rectangle_degenerate(pts):
    center, dims, ang = min_area_rectangle(pts)
    assert list(center) == [0.0, 0.0] and dims == (0.0, 0.0) and ang == 0.0


def test_min_area_rectangle_accepts_xyz_and_ignores_non_finite():
    pts = rect_outline(0.0, 0.0, 1.0, 0.5, spacing=0.1)
    pts = np.concatenate([pts, [[np.nan, 0.0, 0.0], [np.inf, 1.0, 0.0]]])
    _, dims, _ = min_area_rectangle(pts)
    assert dims == pytest.approx((1.0, 0.5), abs=1e-12)


def test_convex_hull_prefilter_is_exact():
    rng = np.random.default_rng(3)
    for pts in (rng.normal(size=(50000, 2)),
                rng.uniform(-1, 1, (50000, 2)),
                rect_outline(0, 0, 1.22, 1.0, spacing=0.0005)[:, :2]):
        fast = convex_hull(pts)
        slow = _monotone_chain(pts)
        assert len(fast) == len(slow)
        assert {tuple(p) for p in fast.tolist()} == {tuple(p) for p in slow.tolist()}
    sq = np.concatenate([rect_outline(0, 0, 2, 2, spacing=0.01)[:, :2],
                         rng.uniform(-0.9, 0.9, (5000, 2))])
    assert len(convex_hull(sq)) == 4


# ---------------------------------------------------------------- box world


def test_box_exact_outline(box):
    m = metrics(box, rect_outline(*BOX_C, 1.22, 1.0))
    assert m["precision"] == 1.0
    assert m["mean_error_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["max_error_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["coverage"] == pytest.approx(1.0)
    assert set(m["coverage_by_part"]) == {"box", "box.edge0", "box.edge1", "box.edge2",
                                          "box.edge3"}
    (b,) = m["boxes"]
    assert b["name"] == "box"
    assert b["true_dims_m"] == pytest.approx([1.22, 1.0])
    assert b["map_dims_m"] == pytest.approx([1.22, 1.0], abs=1e-3)
    assert b["rel_error"] == pytest.approx([0.0, 0.0], abs=1e-3)
    assert b["area_accuracy"] == pytest.approx(1.0, abs=1e-3)
    assert b["map_center_m"] == pytest.approx(list(BOX_C), abs=1e-6)
    assert m["bytes_per_s"] == pytest.approx(1_100_000 / 82.0)
    assert m["mb_per_s"] == pytest.approx(0.0134, abs=1e-4)    # the thesis' 0.0134 Mb/s


def test_box_offset_3cm(box):
    m = metrics(box, box_offset_map(0.03))
    assert m["precision"] == 1.0
    assert m["mean_error_m"] == pytest.approx(0.03, abs=1e-6)
    assert m["p95_error_m"] == pytest.approx(0.03, abs=1e-6)
    assert m["coverage"] > 0.95
    (b,) = m["boxes"]
    assert b["map_dims_m"] == pytest.approx([1.28, 1.06], abs=0.003)


def test_box_offset_8cm(box):
    m = metrics(box, box_offset_map(0.08))
    assert m["precision"] == 0.0
    assert m["mean_error_m"] == pytest.approx(0.08, abs=1e-6)
    assert m["coverage"] == 0.0
    # still assigned to the box (within 15 cm): dimensions are measured, just too big
    (b,) = m["boxes"]
    assert b["map_dims_m"] == pytest.approx([1.38, 1.16], abs=0.003)


def test_box_half_outline(box):
    # bottom (edge0) and right (edge1) faces only
    m = metrics(box, rect_outline(*BOX_C, 1.22, 1.0, edges=(0, 1)))
    assert m["precision"] == 1.0
    # 2.22 m of 4.44 m, plus the 5 cm tolerance reaching round each far corner
    assert m["coverage"] == pytest.approx(0.5, abs=0.03)
    by = m["coverage_by_part"]
    assert by["box.edge0"] == 1.0 and by["box.edge1"] == 1.0
    assert by["box.edge2"] < 0.06 and by["box.edge3"] < 0.07
    assert by["box"] == pytest.approx(m["coverage"])


def test_thesis_box_numbers(box):
    # chapter 4.5: the map gives 1.231 m x 1.019 m for the 1.22 m x 1.0 m box
    m = metrics(box, rect_outline(*BOX_C, 1.231, 1.019), flight_time_s=82.0,
                map_bytes=1_100_000)
    (b,) = m["boxes"]
    assert b["map_dims_m"] == pytest.approx([1.231, 1.019], abs=1e-9)
    expected = 1 - abs(1.231 * 1.019 - 1.22) / 1.22
    assert b["area_accuracy"] == pytest.approx(expected, abs=1e-9)
    # NB: the thesis quotes "96.72 %" for these dimensions, but its own definition
    # (1 - |A_map - A_true| / A_true) gives 97.18 %; we implement the definition.
    assert b["area_accuracy"] == pytest.approx(0.9718, abs=1e-4)
    assert b["rel_error"] == pytest.approx([0.011 / 1.22, 0.019], abs=1e-9)
    assert "97.18 %" in format_summary_table(m)


def test_box_outline_fit_beside_the_points_extent(box):
    """Points scattered +-4 mm across the walls (PX4 over HIL: its estimate wanders 1 mm
    while pressing on a wall): the points' minimum-area rectangle is set by the outermost
    ones, the fitted outline (what obstacles.json gives) by all of them."""
    p = rect_outline(*BOX_C, 1.22, 1.0, spacing=0.01)
    c = np.asarray(BOX_C)
    rng = np.random.default_rng(3)
    out = p[:, :2] - c
    # push each point along its face's outward normal (the larger coordinate's axis)
    normal = np.where(np.abs(out[:, :1]) / 0.61 >= np.abs(out[:, 1:]) / 0.5,
                      np.c_[np.sign(out[:, 0]), 0 * out[:, 0]],
                      np.c_[0 * out[:, 0], np.sign(out[:, 1])])
    p[:, :2] += normal * rng.uniform(-0.004, 0.004, (len(p), 1))
    m = metrics(box, p)
    (b,) = m["boxes"]
    assert b["area_accuracy"] < 0.993
    assert b["outline_dims_m"] == pytest.approx([1.22, 1.0], abs=0.002)
    assert b["outline_area_accuracy"] > 0.997
    assert "outline fit" in format_summary_table(m)


def test_box_rotated_world():
    ang = math.radians(10)
    c, s = math.cos(ang), math.sin(ang)
    corners = np.array([[-0.61, -0.5], [0.61, -0.5], [0.61, 0.5], [-0.61, 0.5]])
    v = corners @ np.array([[c, s], [-s, c]]) + [2.0, 0.0]
    w = world_from_dict({"name": "tilted", "obstacles": [
        {"name": "box", "polygon": v.tolist()}]})
    m = metrics(w, rect_outline(2.0, 0.0, 1.22, 1.0, angle=ang))
    (b,) = m["boxes"]
    assert b["map_dims_m"] == pytest.approx([1.22, 1.0], abs=1e-6)
    assert b["map_angle_rad"] == pytest.approx(ang, abs=1e-6)
    assert b["true_angle_rad"] == pytest.approx(ang, abs=1e-9)


def test_boxes_only_rectangles_and_points_assigned_to_nearest(box):
    w = world_from_dict({"name": "mixed", "obstacles": [
        {"name": "tri", "polygon": [[0, 0], [1, 0], [0, 1]]},
        {"name": "rect", "polygon": [[3, 0], [4, 0], [4, 0.5], [3, 0.5]]},
        {"name": "rim", "circle": {"center": [0, 3], "radius": 0.4}},
    ]})
    pts = np.concatenate([rect_outline(3.5, 0.25, 1.0, 0.5), rect_outline(0.3, 0.3, 0.2, 0.2)])
    m = metrics(w, pts)
    assert [b["name"] for b in m["boxes"]] == ["rect"]
    assert m["boxes"][0]["points"] == len(rect_outline(3.5, 0.25, 1.0, 0.5))
    assert m["coverage_by_part"]["rim"] == 0.0
    assert m["coverage_by_part"]["rect"] == pytest.approx(1.0)
    # too few points: null dimensions, not a crash
    m2 = metrics(w, rect_outline(3.5, 0.25, 1.0, 0.5, spacing=1.0))   # 8 points
    assert m2["boxes"][0]["area_accuracy"] is None
    assert m2["boxes"][0]["map_dims_m"] is None


def test_slot_world_parts_named(box):
    w = load_world("slot_wide")
    pts = rect_outline(1.15, -0.25, 0.3, 1.5)             # block1 exactly
    m = metrics(w, pts)
    by = m["coverage_by_part"]
    assert by["block1"] == pytest.approx(1.0)
    assert by["block2"] == 0.0 and by["block2.edge3"] == 0.0
    assert [b["name"] for b in m["boxes"]] == ["block1", "block2"]
    assert m["boxes"][0]["map_dims_m"] == pytest.approx([1.5, 0.3], abs=1e-6)
    assert m["boxes"][1]["area_accuracy"] is None


# ---------------------------------------------------------------- walls


def wall_points(world, offset_frac, spacing=0.002):
    """Points along each panel, offset by offset_frac * thickness to its left."""
    (wall,) = world.obstacles
    out = []
    for a, b in wall.centre_segments():
        d = b - a
        L = np.linalg.norm(d)
        nrm = np.array([-d[1], d[0]]) / L
        t = np.linspace(0, 1, int(L / spacing) + 1)[:, None]
        out.append(a + t * d + offset_frac * wall.thickness_m * nrm)
    p = np.concatenate(out)
    return np.column_stack([p, np.zeros(len(p))])


def test_wall_world_uses_thickness(corners):
    (wall,) = corners.obstacles
    assert wall.thickness_m == pytest.approx(0.01)
    face = wall_points(corners, 0.5)                  # on one face
    m = metrics(corners, face, tol_m=0.002)
    assert m["precision"] > 0.99                      # the faces are the true surface
    assert m["mean_error_m"] < 1e-4
    # the outline samples lie on the centre line, 5 mm from the face: covered only
    # because the tolerance grows by half the thickness (2 mm + 5 mm)
    assert m["coverage"] == pytest.approx(1.0)
    assert set(m["coverage_by_part"]) == {"panels", "panels.panel0", "panels.panel1",
                                          "panels.panel2"}
    assert m["boxes"] == []
    centre = wall_points(corners, 0.0)                # inside the wall, 5 mm from a face
    m2 = metrics(corners, centre, tol_m=0.002)
    assert m2["precision"] == 0.0
    assert m2["mean_error_m"] == pytest.approx(0.005, abs=1e-6)
    assert m2["coverage"] == pytest.approx(1.0)
    far = wall_points(corners, 1.5)                   # 1 cm off the face, 1.5 cm off centre
    m3 = metrics(corners, far, tol_m=0.002)
    assert m3["coverage"] < 0.05


# ---------------------------------------------------------------- edge cases, JSON


def test_empty_map_and_empty_world(box):
    m = metrics(box, np.zeros((0, 3)))
    assert m["points"] == 0 and m["precision"] is None and m["mean_error_m"] is None
    assert m["coverage"] == 0.0
    assert m["boxes"][0]["area_accuracy"] is None
    empty = load_world("empty")
    m2 = metrics(empty, rect_outline(0, 0, 1, 1))
    assert m2["precision"] == 0.0 and m2["mean_error_m"] is None
    assert m2["coverage"] is None and m2["boxes"] == [] and m2["coverage_by_part"] == {}
    m3 = compute_map_metrics(None, rect_outline(0, 0, 1, 1), flight_time_s=0.0,
                             map_bytes=None)
    assert m3["precision"] is None and m3["bytes_per_s"] is None
    json.dumps(m3, allow_nan=False)


def test_non_finite_points_dropped(box):
    pts = np.concatenate([rect_outline(*BOX_C, 1.22, 1.0), [[np.nan, 0, 0], [0, np.inf, 0]]])
    m = metrics(box, pts)
    assert m["points_dropped"] == 2 and m["precision"] == 1.0


def test_mission_metrics_json(box):
    m = compute_mission_metrics(
        box, rect_outline(*BOX_C, 1.231, 1.019).astype(np.float32),
        flight_time_s=np.float64(82.0), map_bytes=np.int64(1_100_000),
        contact_latency_s=float("nan"), loop_closed=np.bool_(True),
        end_reason=EndReason.LOOP_CLOSED, profile="thesis", seed=np.int64(7))
    s = json.dumps(m, allow_nan=False)
    back = json.loads(s)
    assert back == m
    assert m["world"] == "box" and m["profile"] == "thesis" and m["seed"] == 7
    assert m["end_reason"] == "loop_closed" and m["loop_closed"] is True
    assert m["contact_latency_s"] is None and m["flight_time_s"] == 82.0
    assert type(m["map"]["precision"]) is float
    assert type(m["map"]["points"]) is int
    assert m["map"]["boxes"][0]["area_accuracy"] == pytest.approx(0.9718, abs=2e-4)

    table = format_summary_table(m)
    for word in ("box", "thesis", "loop_closed", "precision", "coverage", "box.edge3",
                 "1.220 x  1.000", "MB/s"):
        assert word in table
    assert format_summary_table(m["map"]).startswith("map")


def test_million_points_fast(box):
    rng = np.random.default_rng(5)
    pts = rect_outline(*BOX_C, 1.22, 1.0, spacing=0.0045)
    pts = pts[rng.integers(0, len(pts), 1_000_000)]
    pts[:, :2] += rng.normal(0, 0.01, (len(pts), 2))
    t0 = time.perf_counter()
    m = metrics(box, pts)
    dt = time.perf_counter() - t0
    assert m["points"] == 1_000_000 and m["coverage"] == pytest.approx(1.0)
    assert dt < 5.0          # ~0.7 s here; generous for slow CI machines


# ---------------------------------------------------------------- plot


def synthetic_box_mission():
    """A trajectory round the box at the guard's 0.21 m, with the thesis' states."""
    d = 0.21
    ex = [(0.0, 0.0), (BOX_X0 - d, 0.0)]
    loop = [(BOX_X0 - d, 0.0), (BOX_X0 - d, BOX_Y1 + d), (BOX_X1 + d, BOX_Y1 + d),
            (BOX_X1 + d, BOX_Y0 - d), (BOX_X0 - d, BOX_Y0 - d), (BOX_X0 - d, 0.0)]
    xy, st = [], []
    for a, b in zip(ex[:-1], ex[1:], strict=True):
        t = np.linspace(0, 1, 60)[:, None]
        xy.append(np.asarray(a) + t * (np.subtract(b, a)))
        st += [State.EXPLORATION] * 60
    for a, b in zip(loop[:-1], loop[1:], strict=True):
        t = np.linspace(0, 1, 120)[:, None]
        xy.append(np.asarray(a) + t * (np.subtract(b, a)))
        st += [State.TACTILE_TRAVERSAL] * 110 + [State.TACTILE_TURNING] * 10
    xy = np.concatenate(xy)
    st[-10:] = [State.DONE] * 10
    t = np.arange(len(xy)) / 30.0
    rng = np.random.default_rng(0)
    mp = rect_outline(*BOX_C, 1.231, 1.019, spacing=0.001)
    mp[:, :2] += rng.normal(0, 0.004, (len(mp), 2))
    return t, xy, np.asarray([int(s) for s in st]), mp


def _check_png(path):
    import matplotlib.image as mpimg

    raw = path.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n"
    assert 10_000 < len(raw) < 5_000_000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
    rgb = img[..., :3]
    assert rgb.std() > 0.05                                       # not blank
    assert len(np.unique((rgb.reshape(-1, 3) * 255).astype(np.uint8), axis=0)) > 20


def test_plot_mission_box(tmp_path, box):
    from snamd.plots import plot_mission

    t, xy, st, mp = synthetic_box_mission()
    out = plot_mission(tmp_path / "sub" / "box.png", map_points_xyz=mp, traj_t_s=t,
                       traj_xy_m=xy, traj_state=st, world=box, title="box (synthetic)")
    assert out.exists()
    _check_png(out)


def test_plot_mission_walls_no_world_and_empty(tmp_path, corners):
    from snamd.plots import plot_mission

    t = np.linspace(0, 10, 100)
    xy = np.column_stack([np.linspace(0, 0.8, 100), np.zeros(100)])
    st = np.r_[np.full(50, int(State.EXPLORATION)), np.full(50, 4)]
    p1 = plot_mission(tmp_path / "corners.png", map_points_xyz=wall_points(corners, 0.5),
                      traj_t_s=t, traj_xy_m=xy, traj_state=st, world=corners)
    _check_png(p1)
    p2 = plot_mission(tmp_path / "real.png", map_points_xyz=wall_points(corners, 0.5),
                      traj_t_s=t, traj_xy_m=xy, traj_state=st)
    _check_png(p2)
    p3 = plot_mission(tmp_path / "empty.png", map_points_xyz=np.zeros((0, 3)), traj_t_s=[],
                      traj_xy_m=np.zeros((0, 2)), traj_state=[], world=load_world("empty"))
    assert p3.read_bytes()[:4] == b"\x89PNG"


def test_importing_plots_is_cheap():
    code = "import sys, snamd.plots; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- rooms


def _room_flight(world, clearance_m=0.22, spacing_m=0.05):
    """What a perfect exploration of a room yields: every position where the vehicle fits
    (lanes 5 cm apart) and map points on every true surface (wall inner faces included)."""
    from sim_bridge.metrics import closed_walls

    v = np.asarray(closed_walls(world)[0].points_m[:-1])
    gx = np.arange(v[:, 0].min(), v[:, 0].max(), spacing_m)
    gy = np.arange(v[:, 1].min(), v[:, 1].max(), spacing_m)
    xx, yy = np.meshgrid(gx, gy)
    cand = np.stack([xx.ravel(), yy.ravel()], 1)
    from sim_bridge.metrics import truly_free
    ok = truly_free(world, cand) & (world.surface_distance_m(cand) >= clearance_m)
    traj = cand[ok]
    pts = []
    for ob in world.obstacles:
        if isinstance(ob, Wall):               # the inner face: left of a CCW room's panels
            for a, b in ob.centre_segments():
                e = (b - a) / np.linalg.norm(b - a)
                t = np.arange(0.0, 1.0, 0.003 / np.linalg.norm(b - a))[:, None]
                pts.append(a + t * (b - a) + ob.thickness_m / 2 * np.array([-e[1], e[0]]))
        else:
            pts.append(np.concatenate([q for _, q in World("", (0, 0), 0, (ob,))
                                       .outline_samples(0.003)]))
    return traj, pts


def test_room_scores_a_perfect_exploration_full_and_a_missed_obstacle_missed():
    from sim_bridge.metrics import compute_room_metrics
    from snamd.config_schema import VehicleConfig
    from snamd.occupancy import free_radius_m

    w = load_world("room_4obs")
    traj, parts = _room_flight(w)
    names = [ob.name for ob in w.obstacles]
    parts = [np.vstack(parts[:4])] + parts[4:]        # the walls' four panels: one part
    R = free_radius_m(VehicleConfig())
    m = compute_room_metrics(w, np.vstack(parts), traj, free_radius_m=R, flight_time_s=600.0)
    assert [o["name"] for o in m["obstacles"]] == names[1:]
    for o in m["obstacles"]:
        assert o["found"] and o["coverage"] == pytest.approx(1.0)
        assert o["precision"] == 1.0 and o["mean_error_m"] < 0.001
    assert m["walls"]["coverage"] == pytest.approx(1.0) and m["walls"]["precision"] == 1.0
    assert m["obstacles_missed"] == 0 and m["missed"] == []
    assert m["grid_agreement"] > 0.995
    # free space the vehicle cannot sweep: a band 1 cm wide along every surface, and the
    # deepest parts of concave corners; the rest is explored
    assert 0.9 < m["explored_area_fraction"] < 1.0
    assert m["flight_time_s"] == 600.0 and m["path_length_m"] > 0

    pillar = names.index("pillar")
    partial = compute_room_metrics(w, np.vstack(parts[:pillar] + parts[pillar + 1:]), traj,
                                   free_radius_m=R)
    assert partial["missed"] == ["pillar"] and partial["obstacles_missed"] == 1
    got = {o["name"]: o for o in partial["obstacles"]}
    assert got["pillar"]["coverage"] == 0.0 and got["pillar"]["points"] == 0
    assert got["box"]["coverage"] == pytest.approx(1.0)


def test_room_grid_agreement_counts_wrong_cells():
    """Contacts invented 0.5 m out in free space are occupied cells where nothing is: the
    agreement falls by their share of the known cells, precision by theirs of the points."""
    from sim_bridge.metrics import compute_room_metrics
    from snamd.config_schema import VehicleConfig
    from snamd.occupancy import free_radius_m

    w = load_world("room_4obs")
    traj, parts = _room_flight(w)
    good = np.vstack(parts)
    ghosts = np.stack([np.linspace(-0.4, 0.4, 400), np.full(400, -1.5)], 1)  # open floor
    R = free_radius_m(VehicleConfig())
    clean = compute_room_metrics(w, good, traj, free_radius_m=R)
    m = compute_room_metrics(w, np.vstack([good, ghosts]), traj, free_radius_m=R)
    wrong_cells = 0.8 / 0.02          # 40 cells along the ghost line
    expect = clean["grid_agreement"] - wrong_cells / m["grid_cells_known"]
    assert m["grid_agreement"] == pytest.approx(expect, abs=2e-4)
    walls_prec = m["walls"]["precision"]
    assert walls_prec < 1.0       # the ghosts are nearest to the walls


def test_mission_metrics_have_a_room_section_only_for_rooms():
    from snamd.config_schema import VehicleConfig
    from snamd.occupancy import free_radius_m

    R = free_radius_m(VehicleConfig())
    traj = np.zeros((5, 2))
    box = compute_mission_metrics(load_world("box"), np.zeros((0, 3)), flight_time_s=1.0,
                                  map_bytes=0, traj_xy_m=traj, free_radius_m=R)
    assert "room" not in box
    room = compute_mission_metrics(load_world("room_4obs"), np.zeros((0, 3)),
                                   flight_time_s=1.0, map_bytes=0, traj_xy_m=traj,
                                   free_radius_m=R)
    assert room["room"]["obstacles_missed"] == 4 and "boxes" in room["map"]

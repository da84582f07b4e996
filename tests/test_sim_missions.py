"""Lock-step simulated missions (sim_bridge.mission.run_sim) against the issue's acceptance
targets, profile snamd, seed 0.

Every mission is deterministic for its seed, so each world is flown once per module: a
module-scoped fixture per world hands out the result of one flight. The flights run in a
pool of two worker processes (spawned when the first test of this module starts; only the
flights the selected tests need are submitted), so the file stays well under a minute on
two cores. Outputs go to pytest's tmp_path_factory.

The thesis profile's box (issue 15: a faithful thesis baseline) is flown over the first
three seeds and held to the reproduction targets against the thesis' own flight.

Targets the current code misses keep the issue's number and are marked
``xfail(strict=True)`` with the measured value in the reason: when the code improves, the
XPASS fails the run and the marker must be removed.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import math
import multiprocessing as mp
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from sim_bridge.metrics import OUTLINE_SPACING_M
from sim_bridge.worlds import World, bundled_worlds, load_world
from snamd.config import config_from_dict, load_config
from snamd.types import EndReason, State

# --------------------------------------------------------------------- the targets
# box (thesis ch. 4.5: 1.22 x 1.0 m, traced all the way round)
BOX_DIMENSION_REL_ERROR_MAX = 0.01        # each dimension within 1 %
BOX_AREA_ACCURACY_MIN = 0.99              # area accuracy >= 99 %
BOX_COVERAGE_MIN = 0.98                   # coverage >= 98 %
BOX_PRECISION_MIN = 0.98                  # precision >= 98 %
BOX_MEAN_ERROR_MAX_M = 0.015              # mean error <= 1.5 cm
BOX_BYTES_PER_S_MAX = 1340.0              # bytes_per_s <= 1340 (a tenth of the thesis' rate)
CONTACT_LATENCY_MAX_S = 0.1               # contact latency <= 0.1 s
# corners (thesis ch. 4.4)
CORNERS_PANEL_COVERAGE_MIN = 0.50         # each of the three panels > 50 %
CORNERS_COVERAGE_MIN = 0.95               # coverage >= 95 % of the three walls
# slots (thesis ch. 4.6)
SLOT_WIDE_EDGE_COVERAGE_MIN = 0.50        # all four edges of block1 mapped (>= 50 % each)
SLOT_NARROW_FRONT_COVERAGE_MIN = 0.90     # block2.edge3 (front face) coverage >= 90 %
SLOT_GUARD_FRONT_COVERAGE_MIN = 0.80      # block2.edge3 coverage >= 80 %
SLOT_GUARD_GAP_TO_TRAVERSAL_MAX_S = 15.0  # gap reached -> traversing block2's face <= 15 s
SLOT_GUARD_GAP_APPROACH_M = 0.1           # "reached the gap": y > top of block1 - 0.1
SLOT_GUARD_ON_FACE_MARGIN_M = 0.1         # "on block2's face": y > bottom of block2 + 0.1
# the thesis profile's box against the thesis' own flight (issue 15)
THESIS_BOX_DIMS_M = (1.231, 1.019)        # ch. 4.5, the map of the real flight
THESIS_DIMENSION_REL_ERROR_MAX = 0.02     # each side within 2 % of the thesis' map
THESIS_AREA_ACCURACY_MIN = 0.94           # the thesis: 96.72 %
THESIS_LOOP_TIME_S = (70.0, 110.0)        # the thesis: 82 s
# no block stamped out from the box (the diagonal corner blocks once put points 0.4 m out);
# the blocks' own spread reaches 2.06 cm since the convex collider is libccd's
THESIS_OUTSIDE_BOX_MAX_M = 0.03
THESIS_SEEDS = (0, 1, 2)
# free flight
EMPTY_FLIGHT_S = 60.0                     # empty, 60 s: no contact, end_reason nothing_found
EMPTY_HOME_M = 0.1                        # ... back within 0.1 m of the start
# robustness
SMOKE_MAX_TIME_S = 40.0                   # every world runs to an explicit end reason

# ------------------------------------------------------------- geometry of a contact
# Vehicle centre to the touched surface while a guard is on it: 0.21 m (the centre sits at
# x = 0.79 on a face at x = 1.0). With the vehicle's yaw on the face it varies by a few cm
# (0.73-0.84 m measured in the slot and box worlds), hence the tolerance.
GUARD_REACH_M = 0.21
FACE_X_TOL_M = 0.06
CONTACT_BAND_M = (0.15, 0.27)             # centre-to-panel distance that counts as "beside"
TICK_S = 0.02                             # control rate 50 Hz: one trajectory row per tick

PROFILE = "snamd"
SEED = 0
CONTACT_STATES = (int(State.TACTILE_TURNING), int(State.TACTILE_TRAVERSAL))

# generated valid worlds for the robustness runs (written as world YAML files)
GENERATED_WORLDS: dict[str, dict[str, Any]] = {
    "gen_circle": {"name": "gen_circle", "start": [0.0, 0.0, 0.0],
                   "obstacles": [{"name": "pillar",
                                  "circle": {"center": [1.3, 0.1], "radius": 0.4}}]},
    "gen_triangle": {"name": "gen_triangle", "start": [0.0, 0.0, 0.0],
                     "obstacles": [{"name": "tri",
                                    "polygon": [[1.0, -0.7], [1.9, 0.1], [0.95, 0.8]]}]},
    "gen_wall45": {"name": "gen_wall45", "start": [0.0, 0.0, 0.0],
                   "obstacles": [{"name": "chain",
                                  "wall": [[0.5, -0.5], [1.5, 0.5], [2.0, 0.0]],
                                  "thickness": 0.02}]},
    "gen_no_obstacles": {"name": "gen_no_obstacles", "start": [0.2, -0.1, 30.0],
                         "obstacles": []},
}
SMOKE_WORLDS = [*bundled_worlds(), *GENERATED_WORLDS]

# the full missions, longest first (better packing on two workers)
FULL_MISSIONS = ("corners", "slot_narrow", "slot_guard", "slot_wide", "box", "empty")


# --------------------------------------------------------------------- flying (workers)


@dataclass
class Mission:
    """What a worker sends back (SimResult without its open-file trajectory log)."""

    world: World
    out_dir: Path
    metrics: dict[str, Any]
    end_reason: EndReason | None
    map_points: np.ndarray
    events: list[tuple[float, str]]


def _fly(world_ref: str, out_dir: str, max_time_s: float | None, write_png: bool,
         profile: str = PROFILE, seed: int = SEED) -> Mission:
    """One mission in a worker process; ``world_ref`` is a bundled name or a YAML path."""
    from sim_bridge.mission import run_sim
    from snamd.config import load_config

    world = load_world(world_ref)
    res = run_sim(world, load_config(None, profile), out_dir, seed=seed,
                  max_time_s=max_time_s, write_png=write_png, record=profile == PROFILE)
    return Mission(world, Path(res.out_dir), res.metrics, res.end_reason, res.map_points,
                   res.events)


def _jobs(root: Path) -> dict[str, tuple]:
    jobs: dict[str, tuple] = {}
    for name in FULL_MISSIONS:
        jobs[name] = (name, str(root / name), EMPTY_FLIGHT_S if name == "empty" else None,
                      name == "box")
    for seed in THESIS_SEEDS:
        jobs[f"thesis_box:{seed}"] = ("box", str(root / f"thesis_box_{seed}"), 150.0, False,
                                      "thesis", seed)
    for name in SMOKE_WORLDS:
        ref = name
        if name in GENERATED_WORLDS:
            p = root / f"{name}.yaml"
            p.write_text(yaml.safe_dump(GENERATED_WORLDS[name], sort_keys=False))
            ref = str(p)
        jobs[f"smoke:{name}"] = (ref, str(root / f"smoke_{name}"), SMOKE_MAX_TIME_S, False)
    return jobs


FIXTURE_FLIGHT = {name: name for name in FULL_MISSIONS}
FIXTURE_FLIGHTS = {"thesis_box": [f"thesis_box:{s}" for s in THESIS_SEEDS]}


def _needed_flights(session: pytest.Session, keys: set[str]) -> list[str]:
    """The flights the selected tests of this module use (fixtures and smoke params)."""
    need: set[str] = set()
    for item in session.items:
        mod = getattr(item, "module", None)
        if mod is None or mod.__name__ != __name__:
            continue
        need |= {FIXTURE_FLIGHT[f] for f in item.fixturenames if f in FIXTURE_FLIGHT}
        need |= {k for f in item.fixturenames for k in FIXTURE_FLIGHTS.get(f, ())}
        cs = getattr(item, "callspec", None)
        if cs is not None and "smoke_world" in cs.params:
            need.add(f"smoke:{cs.params['smoke_world']}")
    return [k for k in keys if k in need]   # keep the submission order


@pytest.fixture(scope="module", autouse=True)
def flights(request, tmp_path_factory):
    """Submit every needed flight to a 2-process pool; yields {key: Future[Mission]}."""
    root = tmp_path_factory.mktemp("missions")
    jobs = _jobs(root)
    keys = _needed_flights(request.session, set(jobs))
    order = [k for k in jobs if k in keys]
    pool = cf.ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn"))
    try:
        futs = {k: pool.submit(_fly, *jobs[k]) for k in order}
        yield futs
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _get(flights, key: str) -> Mission:
    if key not in flights:   # pragma: no cover - a test asked for a flight not submitted
        pytest.fail(f"flight {key!r} was not submitted")
    return flights[key].result()


@pytest.fixture(scope="module")
def box(flights) -> Mission:
    return _get(flights, "box")


@pytest.fixture(scope="module")
def corners(flights) -> Mission:
    return _get(flights, "corners")


@pytest.fixture(scope="module")
def slot_wide(flights) -> Mission:
    return _get(flights, "slot_wide")


@pytest.fixture(scope="module")
def slot_narrow(flights) -> Mission:
    return _get(flights, "slot_narrow")


@pytest.fixture(scope="module")
def slot_guard(flights) -> Mission:
    return _get(flights, "slot_guard")


@pytest.fixture(scope="module")
def empty(flights) -> Mission:
    return _get(flights, "empty")


@pytest.fixture(scope="module")
def thesis_box(flights) -> list[Mission]:
    return [_get(flights, k) for k in FIXTURE_FLIGHTS["thesis_box"]]


# --------------------------------------------------------------------- helpers


def _trajectory(m: Mission) -> dict[str, np.ndarray]:
    with (m.out_dir / "trajectory.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    cols = ("t_s", "x_m", "y_m", "yaw_rad")
    out = {c: np.array([float(r[c]) for r in rows]) for c in cols}
    out["state"] = np.array([int(r["state"]) for r in rows], int)
    out["new_points"] = np.array([int(r["new_points"]) for r in rows], int)
    return out


def _obstacle(world: World, name: str):
    return next(ob for ob in world.obstacles if ob.name == name)


def _box(m: Mission, name: str = "box") -> dict[str, Any]:
    return next(b for b in m.metrics["map"]["boxes"] if b["name"] == name)


def _part(m: Mission, label: str) -> float:
    return m.metrics["map"]["coverage_by_part"][label]


def _contact_runs(state: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges of consecutive ticks in a tactile state."""
    inside = np.isin(state, CONTACT_STATES).astype(int)
    edges = np.diff(np.concatenate([[0], inside, [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def _beside(xy: np.ndarray, a, b, start_xy) -> tuple[np.ndarray, np.ndarray]:
    """(beside panel a-b on the start side at contact distance, distance to the segment)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    L = float(np.linalg.norm(b - a))
    u = (b - a) / L
    n = np.array([-u[1], u[0]])
    rel = xy - a
    s = rel @ u
    h = rel @ n
    side = np.sign(n @ (np.asarray(start_xy) - a))
    lo, hi = CONTACT_BAND_M
    beside = (s > 0) & (s < L) & (side * h > lo) & (side * h < hi)
    dist = np.linalg.norm(rel - np.clip(s, 0, L)[:, None] * u, axis=1)
    return beside, dist


def corners_passed_in_contact(m: Mission) -> dict[str, bool]:
    """For each corner of the panel chain: was it passed while in contact?

    A corner between panels a and b is passed in contact when one unbroken run of
    tactile ticks (Tactile Turning / Traversal, no Exploration or Recover in between: the
    vehicle never let go of the wall) holds Tactile Traversal ticks beside panel a and
    beside panel b - on the side the vehicle starts from (the side the issue's corner
    types, concave and bending away, refer to), with the centre at contact distance from
    the panel (CONTACT_BAND_M) and not within that distance of the other panel, so a
    vehicle sitting in the corner does not count as being on both sides of it.
    """
    tr = _trajectory(m)
    xy = np.stack([tr["x_m"], tr["y_m"]], 1)
    traversal = tr["state"] == int(State.TACTILE_TRAVERSAL)
    wall = _obstacle(m.world, "panels")
    pts = wall.points_m
    start = m.world.start_xy_m
    segs = [_beside(xy, pts[i], pts[i + 1], start) for i in range(len(pts) - 1)]
    out: dict[str, bool] = {}
    for i in range(1, len(pts) - 1):
        (ba, da), (bb, db) = segs[i - 1], segs[i]
        on_a = traversal & ba & (db > CONTACT_BAND_M[1])
        on_b = traversal & bb & (da > CONTACT_BAND_M[1])
        out[f"corner{i} at {pts[i]}"] = any(on_a[s:e].any() and on_b[s:e].any()
                                            for s, e in _contact_runs(tr["state"]))
    return out


def time_part_covered(m: Mission, label: str, share: float) -> float | None:
    """Mission time at which ``share`` of outline part ``label`` was first covered.

    Same rule as sim_bridge.metrics (1 cm outline samples, covered by a map point within
    tol_m). Map points are in the order the core emitted them; the trajectory's new_points
    column gives the tick each one arrived at. None if the share is never reached.
    """
    tr = _trajectory(m)
    samples = dict(m.world.outline_samples(OUTLINE_SPACING_M))[label]
    pts = np.asarray(m.map_points, float)[:, :2]
    cum = np.cumsum(tr["new_points"])
    assert cum[-1] == len(pts), "trajectory new_points do not add up to the map"
    tol = m.metrics["map"]["tol_m"]
    never = np.iinfo(np.int64).max
    if len(pts):
        hit = ((samples[:, None, :] - pts[None, :, :]) ** 2).sum(-1) <= tol ** 2
        first = np.where(hit.any(1), hit.argmax(1), never)
    else:
        first = np.full(len(samples), never)
    # consistent with the mission's own coverage figure
    assert np.mean(first < never) == pytest.approx(_part(m, label), abs=1e-9)
    k = math.ceil(share * len(samples) - 1e-9)
    kth = int(np.sort(first)[k - 1])
    if kth == never:
        return None
    tick = int(np.searchsorted(cum, kth, side="right"))   # first tick with > kth points
    return float(tr["t_s"][tick])


def slot_guard_gap_times(m: Mission) -> tuple[float | None, float | None]:
    """(first reaching the gap along block1's face, then traversing block2's front face)."""
    tr = _trajectory(m)
    b1 = np.asarray(_obstacle(m.world, "block1").vertices_m)
    b2 = np.asarray(_obstacle(m.world, "block2").vertices_m)
    x_face = float(b1[:, 0].min()) - GUARD_REACH_M          # 0.79
    near = np.abs(tr["x_m"] - x_face) <= FACE_X_TOL_M
    reach = near & (tr["y_m"] > float(b1[:, 1].max()) - SLOT_GUARD_GAP_APPROACH_M)
    if not reach.any():
        return None, None
    t0 = float(tr["t_s"][np.argmax(reach)])
    on2 = ((tr["t_s"] >= t0) & near & (tr["state"] == int(State.TACTILE_TRAVERSAL))
           & (tr["y_m"] > float(b2[:, 1].min()) + SLOT_GUARD_ON_FACE_MARGIN_M))
    return t0, (float(tr["t_s"][np.argmax(on2)]) if on2.any() else None)


# --------------------------------------------------------------------- box


def test_box_loop_closed(box):
    assert box.end_reason == EndReason.LOOP_CLOSED
    assert box.metrics["end_reason"] == "loop_closed" and box.metrics["loop_closed"] is True


@pytest.mark.parametrize("side", [
    pytest.param(0, id="long"),
    pytest.param(1, id="short"),
])
def test_box_dimension_within_1_percent(box, side):
    b = _box(box)
    assert b["map_dims_m"] is not None, "no box dimensions (too few points)"
    assert abs(b["rel_error"][side]) <= BOX_DIMENSION_REL_ERROR_MAX, (
        f"{b['map_dims_m'][side]:.4f} m for {b['true_dims_m'][side]:.3f} m")


def test_box_area_accuracy(box):
    assert _box(box)["area_accuracy"] >= BOX_AREA_ACCURACY_MIN


def test_box_coverage(box):
    assert box.metrics["map"]["coverage"] >= BOX_COVERAGE_MIN


def test_box_precision(box):
    assert box.metrics["map"]["precision"] >= BOX_PRECISION_MIN


def test_box_mean_error(box):
    assert box.metrics["map"]["mean_error_m"] <= BOX_MEAN_ERROR_MAX_M


def test_box_bytes_per_s(box):
    assert box.metrics["map"]["bytes_per_s"] <= BOX_BYTES_PER_S_MAX


def test_box_contact_latency(box):
    lat = box.metrics["contact_latency_s"]
    assert lat is not None, "never reached Tactile Traversal after the first touch"
    assert lat <= CONTACT_LATENCY_MAX_S


# --------------------------------------------------------------------- output folder


def test_outputs_map_ply_matches_metrics(box):
    o3d = pytest.importorskip("open3d")
    pcd = o3d.io.read_point_cloud(str(box.out_dir / "map.ply"))
    assert len(pcd.points) == box.metrics["map"]["points"] > 0
    assert len(pcd.points) == len(box.map_points)


def test_outputs_trajectory_csv(box):
    with (box.out_dir / "trajectory.csv").open(newline="") as f:
        header = next(csv.reader(f))
    for col in ("t_s", "x_m", "y_m", "yaw_rad", "state", "f_true_x_body_n",
                "f_true_y_body_n", "f_est_x_body_n", "f_est_y_body_n"):
        assert col in header, f"trajectory.csv has no {col} column"
    t = _trajectory(box)["t_s"]
    assert np.allclose(np.diff(t), TICK_S, atol=1.5e-3), "not one row per 20 ms tick"
    assert abs(len(t) - box.metrics["flight_time_s"] / TICK_S) <= 1
    assert t[-1] == pytest.approx(box.metrics["flight_time_s"], abs=1e-3)


def test_outputs_metrics_json(box):
    def reject(c):
        raise ValueError(f"non-standard JSON constant {c}")

    data = json.loads((box.out_dir / "metrics.json").read_text(), parse_constant=reject)
    assert data == box.metrics
    assert data["world"] == "box" and data["profile"] == PROFILE and data["seed"] == SEED


def test_outputs_map_png(box):
    raw = (box.out_dir / "map.png").read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) > 1000


# --------------------------------------------------------------------- corners


def test_corners_passed_in_contact(corners):
    for label in ("panels.panel0", "panels.panel1", "panels.panel2"):
        assert _part(corners, label) > CORNERS_PANEL_COVERAGE_MIN, label
    passed = corners_passed_in_contact(corners)
    assert len(passed) == 2 and all(passed.values()), passed


def test_corners_coverage(corners):
    assert _part(corners, "panels") >= CORNERS_COVERAGE_MIN


# --------------------------------------------------------------------- slots


def test_slot_wide_loop_closed(slot_wide):
    assert slot_wide.end_reason == EndReason.LOOP_CLOSED


def test_slot_wide_block1_all_edges(slot_wide):
    cov = {f"block1.edge{j}": _part(slot_wide, f"block1.edge{j}") for j in range(4)}
    assert all(v >= SLOT_WIDE_EDGE_COVERAGE_MIN for v in cov.values()), cov


def test_slot_narrow_front_face_coverage(slot_narrow):
    assert _part(slot_narrow, "block2.edge3") >= SLOT_NARROW_FRONT_COVERAGE_MIN


def test_slot_narrow_no_recover_before_front_face_mapped(slot_narrow):
    t_mapped = time_part_covered(slot_narrow, "block2.edge3", SLOT_NARROW_FRONT_COVERAGE_MIN)
    assert t_mapped is not None, "block2's front face never mapped"
    tr = _trajectory(slot_narrow)
    recover = tr["t_s"][(tr["state"] == int(State.RECOVER)) & (tr["t_s"] <= t_mapped)]
    assert len(recover) == 0, f"Recover at {recover[0]:.2f} s, face mapped at {t_mapped:.2f} s"


def test_slot_guard_front_face_coverage(slot_guard):
    assert _part(slot_guard, "block2.edge3") >= SLOT_GUARD_FRONT_COVERAGE_MIN


def test_slot_guard_gap_to_traversal_time(slot_guard):
    t_gap, t_block2 = slot_guard_gap_times(slot_guard)
    assert t_gap is not None, "never reached the gap along block1's face"
    assert t_block2 is not None, "never traversed block2's front face after the gap"
    assert t_block2 - t_gap <= SLOT_GUARD_GAP_TO_TRAVERSAL_MAX_S


# --------------------------------------------------------------------- empty


def test_empty_no_contact(empty):
    st = _trajectory(empty)["state"]
    changes = [int(s) for i, s in enumerate(st) if i == 0 or s != st[i - 1]]
    assert changes == [int(State.EXPLORATION), int(State.RETURN), int(State.DONE)]
    assert empty.metrics["first_traversal_s"] is None
    assert empty.metrics["map"]["points"] == 0


def test_a_give_up_in_the_physics_ends_beside_the_wall_it_touched(tmp_path):
    """A give-up (no recovery allowed, stuck after 0.3 s on the box's first face) flies
    back to where the wall was last touched, stood off recover_backoff_m, and holds there:
    beside the box, not in free space."""
    from sim_bridge.mission import run_sim

    cfg = config_from_dict({"mission": {"recover_max_attempts": 0, "stuck_time_s": 0.3}})
    world = load_world("box")
    res = run_sim(world, cfg, tmp_path / "gave_up", seed=SEED, max_time_s=40.0,
                  write_png=False, record=False)
    assert res.end_reason == EndReason.STUCK_GAVE_UP
    assert any(e == "back at the safe point" for _, e in res.events)
    tr = _trajectory(Mission(world, tmp_path / "gave_up", res.metrics, res.end_reason,
                             res.map_points, res.events))
    in_contact = tr["state"] == int(State.TACTILE_TRAVERSAL)
    last_touch_x = tr["x_m"][in_contact][-1]
    end_xy = np.array([tr["x_m"][-1], tr["y_m"][-1]])
    # the box's face is at x = 1.0, square to the start heading: the stand-off is along -x
    assert end_xy[0] == pytest.approx(last_touch_x - cfg.mission.recover_backoff_m, abs=0.06)
    assert abs(end_xy[1] - tr["y_m"][in_contact][-1]) < 0.06
    assert 1.0 - end_xy[0] == pytest.approx(GUARD_REACH_M + cfg.mission.recover_backoff_m,
                                            abs=FACE_X_TOL_M)


def test_empty_search_is_bounded_and_ends_back_at_the_start(empty):
    """Nothing to touch: Exploration goes at most search_radius_m out, then flies home."""
    tr = _trajectory(empty)
    xy = np.column_stack([tr["x_m"], tr["y_m"]])
    start = np.array(empty.world.start_xy_m)
    radius = load_config(None, PROFILE).mission.search_radius_m
    assert empty.end_reason == EndReason.NOTHING_FOUND
    assert np.linalg.norm(xy - start, axis=1).max() <= radius + 0.25
    assert np.linalg.norm(xy[-1] - start) <= EMPTY_HOME_M
    assert empty.metrics["flight_time_s"] < EMPTY_FLIGHT_S


# --------------------------------------------------------------------- command line


def _snamd(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("snamd")
    cmd = [str(exe)] if exe.exists() else [
        sys.executable, "-c", "import sys; from snamd.cli import main; sys.exit(main())"]
    return subprocess.run([*cmd, "sim", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


MALFORMED_WORLDS = {
    "not_yaml": "name: broken\nobstacles: [[[\n",
    "two_point_polygon": "name: broken\nobstacles:\n  - polygon: [[0, 0], [1, 0]]\n",
    "unknown_key": "name: broken\nobstacles:\n  - box: [[0, 0], [1, 0], [1, 1]]\n",
}


@pytest.mark.parametrize("kind", sorted(MALFORMED_WORLDS))
def test_cli_malformed_world(tmp_path, kind):
    p = tmp_path / f"world_{kind}.yaml"
    p.write_text(MALFORMED_WORLDS[kind])
    r = _snamd("--world", str(p), "--out", str(tmp_path / "out"), "--quiet", cwd=tmp_path)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(p) in lines[0]
    assert "Traceback" not in r.stderr + r.stdout


@pytest.mark.parametrize("value", [
    "0", "-5", "nan", "1e9",
    "abc",
])
def test_cli_bad_max_time(tmp_path, value):
    r = _snamd("--world", "box", "--out", str(tmp_path / "out"), "--max-time", value,
               "--quiet", cwd=tmp_path)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "--max-time" in lines[0]
    assert not (tmp_path / "out" / "trajectory.csv").exists()


def test_cli_good_run_prints_summary(tmp_path):
    out = tmp_path / "out"
    r = _snamd("--world", "box", "--out", str(out), "--max-time", "6", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for line in ("mission", "end reason", "max_time", "flight time", "contact latency",
                 "precision", "outline coverage", "storage", "boxes", "coverage by part",
                 "box.edge3"):
        assert line in r.stdout, f"summary has no {line!r}"
    for f in ("map.ply", "trajectory.csv", "metrics.json", "map.png"):
        assert (out / f).is_file(), f


# --------------------------------------------------------------------- every world


@pytest.mark.parametrize("smoke_world", SMOKE_WORLDS)
def test_world_runs_to_an_explicit_end(flights, smoke_world):
    m = _get(flights, f"smoke:{smoke_world}")
    assert isinstance(m.end_reason, EndReason)
    assert m.metrics["end_reason"] == m.end_reason.value
    assert m.metrics["flight_time_s"] <= SMOKE_MAX_TIME_S + 2 * TICK_S
    json.loads((m.out_dir / "metrics.json").read_text())


# --------------------------------------------------------------------- thesis baseline
# (issue 15) The thesis profile flies the box the way the thesis did, and its map must
# match the thesis' own map of the real flight.


def test_thesis_box_one_loop_ends_by_the_loop_closure_rule(thesis_box):
    for m in thesis_box:
        assert m.end_reason == EndReason.LOOP_CLOSED, m.metrics["seed"]
        lo, hi = THESIS_LOOP_TIME_S
        assert lo <= m.metrics["flight_time_s"] <= hi, m.metrics["flight_time_s"]


def test_thesis_box_dimensions_match_the_thesis_map(thesis_box):
    for m in thesis_box:
        b = _box(m)
        for got, thesis in zip(b["map_dims_m"], THESIS_BOX_DIMS_M, strict=True):
            assert abs(got / thesis - 1.0) <= THESIS_DIMENSION_REL_ERROR_MAX, b["map_dims_m"]
        assert b["area_accuracy"] >= THESIS_AREA_ACCURACY_MIN, b["area_accuracy"]


def test_thesis_box_blocks_lie_on_the_box_and_corner_blocks_on_its_corners(thesis_box):
    """Blocks behind the faces, corner blocks with their vertex on the corners: no point
    stamped out from the box (the diagonal corner blocks made it 1.99 x 1.76 m)."""
    for m in thesis_box:
        ob = _obstacle(m.world, "box")
        xs = [v[0] for v in ob.vertices_m]
        ys = [v[1] for v in ob.vertices_m]
        x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
        p = m.map_points[:, :2]
        dx = np.maximum(np.maximum(x0 - p[:, 0], p[:, 0] - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - p[:, 1], p[:, 1] - y1), 0.0)
        assert np.hypot(dx, dy).max() <= THESIS_OUTSIDE_BOX_MAX_M
        # the three corners turned before the loop closed (the fourth turn is under way
        # when it does) carry an L: points within 3 cm of the corner on both faces
        for cx, cy in ((x0, y1), (x1, y1), (x1, y0)):
            near = p[np.hypot(p[:, 0] - cx, p[:, 1] - cy) < 0.03]
            assert len(near) > 100, (cx, cy)
            bar = p[np.hypot(p[:, 0] - cx, p[:, 1] - cy) < 0.375]
            on_x = np.abs(bar[:, 0] - cx) <= 0.08 + 0.005
            on_y = np.abs(bar[:, 1] - cy) <= 0.08 + 0.005
            assert on_x.mean() > 0.3 and on_y.mean() > 0.3

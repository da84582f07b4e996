"""Ground-truth map metrics for simulated flights.

The core never sees ground truth; these functions compare the map it produced with the
true obstacle surfaces of a :class:`~sim_bridge.worlds.World` after the flight.

* :func:`min_area_rectangle` - the minimum-area enclosing rectangle of a point set (from
  :mod:`snamd.geometry`, where the core's obstacle fits use it too).
* :func:`compute_map_metrics` - precision, point-to-surface error, outline coverage (total,
  per edge/panel and per obstacle), per-box dimensions and the thesis' area accuracy (of
  the points' minimum-area rectangle, and of the outline the map product fits to them,
  :func:`snamd.obstacle_fit.fit_outline`), and storage rate.
* :func:`compute_mission_metrics` - the above plus the mission facts, JSON-ready.
* :func:`format_summary_table` - a fixed-width text table for the terminal.

Everything is in metres, seconds and bytes. Only x and y of the map points are used (the
worlds are 2-D extrusions).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from sim_bridge.worlds import (
    Circle,
    Polygon,
    Wall,
    World,
    _segment_distance,
    obstacle_surface_distance_m,
)
from snamd.geometry import convex_hull, min_area_rectangle, points_in_polygon
from snamd.obstacle_fit import fit_outline
from snamd.occupancy import FREE, OCCUPIED, RESOLUTION_M, build_occupancy_grid

__all__ = ["compute_map_metrics", "compute_mission_metrics", "compute_room_metrics",
           "convex_hull", "format_summary_table", "min_area_rectangle", "to_jsonable"]

OUTLINE_SPACING_M = 0.01        # outline samples for coverage: 1 cm apart
BOX_ASSIGN_RADIUS_M = 0.15      # a map point belongs to a box if that is its nearest
#                                 obstacle and it is at most this far from the box surface
BOX_MIN_POINTS = 10             # fewer assigned points than this: no box dimensions
_CHUNK = 1 << 17                # points per chunk for the distance computations
_RECT_COS_TOL = 1e-3            # |cos| of a corner angle below this counts as a right angle
GRID_OCCUPIED_TOL_CELLS = 1.5   # an occupied cell is right when its centre is this many
#                                 cells from the true outline (its own cell or the next)


# ------------------------------------------------------------------ helpers


def _obstacle_labels(world: World) -> list[str]:
    return [ob.name or f"obstacle{k}" for k, ob in enumerate(world.obstacles)]


def _rectangle_dims(ob: Polygon) -> tuple[float, float] | None:
    """(long, short) of a 4-vertex polygon whose corners are right angles, else None."""
    if len(ob.vertices_m) != 4:
        return None
    v = np.asarray(ob.vertices_m, float)
    e = np.roll(v, -1, axis=0) - v
    n = np.linalg.norm(e, axis=1)
    if np.any(n <= 0):
        return None
    for i in range(4):
        c = float(e[i] @ e[(i + 1) % 4]) / (n[i] * n[(i + 1) % 4])
        if abs(c) > _RECT_COS_TOL:
            return None
    a, b = (n[0] + n[2]) / 2, (n[1] + n[3]) / 2
    return float(max(a, b)), float(min(a, b))


def _nearest_obstacle(world: World, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance to the nearest true surface, index of that obstacle) for (N, 2) points.

    Same distance as ``world.surface_distance_m`` but chunked and with the argmin kept.
    Without obstacles the distance is +inf and the index -1.
    """
    dist = np.full(len(pts), np.inf)
    near = np.full(len(pts), -1, np.int64)
    for s in range(0, len(pts), _CHUNK):
        chunk = pts[s:s + _CHUNK]
        d_best = dist[s:s + _CHUNK]
        i_best = near[s:s + _CHUNK]
        for k, ob in enumerate(world.obstacles):
            d = obstacle_surface_distance_m(ob, chunk)
            better = d < d_best
            d_best[better] = d[better]
            i_best[better] = k
    return dist, near


def _covered_samples(samples: np.ndarray, tol_s: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """For each outline sample, is there a map point within its tolerance? (grid hash)

    Points are hashed into square cells of the largest tolerance; each cell holding
    samples is checked against the points in its 3 x 3 neighbourhood only.
    """
    covered = np.zeros(len(samples), bool)
    if len(samples) == 0 or len(pts) == 0:
        return covered
    h = float(tol_s.max())
    if not h > 0:
        return covered
    origin = np.minimum(samples.min(0), pts.min(0)) - 2 * h
    pc = np.floor((pts - origin) / h).astype(np.int64)
    sc = np.floor((samples - origin) / h).astype(np.int64)
    ny = int(max(pc[:, 1].max(), sc[:, 1].max())) + 3
    pkey = pc[:, 0] * ny + pc[:, 1]
    skey = sc[:, 0] * ny + sc[:, 1]
    porder = np.argsort(pkey, kind="stable")
    pkey_sorted = pkey[porder]
    pts_sorted = pts[porder]
    sorder = np.argsort(skey, kind="stable")
    cells, starts = np.unique(skey[sorder], return_index=True)
    ends = np.append(starts[1:], len(sorder))
    offs = np.array([dx * ny + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int64)
    nb = cells[:, None] + offs[None, :]                      # (C, 9) neighbour keys
    lo = np.searchsorted(pkey_sorted, nb, side="left")
    hi = np.searchsorted(pkey_sorted, nb, side="right")
    tol2 = tol_s ** 2
    for c in range(len(cells)):
        spans = [(a, b) for a, b in zip(lo[c], hi[c], strict=True) if b > a]
        if not spans:
            continue
        sidx = sorder[starts[c]:ends[c]]
        S = samples[sidx]
        t2 = tol2[sidx]
        hit = np.zeros(len(sidx), bool)
        for a, b in spans:
            for s in range(a, b, 65536):
                P = pts_sorted[s:min(b, s + 65536)]
                d2 = ((P[:, None, :] - S[None, :, :]) ** 2).sum(-1)
                hit |= (d2 <= t2[None, :]).any(0)
            if hit.all():
                break
        covered[sidx] = hit
    return covered


def _part_obstacles(world: World, parts: list[tuple[str, np.ndarray]]) -> list[int]:
    """The obstacle index of each part of ``world.outline_samples``."""
    labels = _obstacle_labels(world)
    part_obstacle: list[int] = []
    for k, ob in enumerate(world.obstacles):
        if isinstance(ob, Polygon):
            cnt = len(ob.vertices_m)
        elif isinstance(ob, Wall):
            cnt = len(ob.points_m) - 1
        else:
            cnt = 1
        part_obstacle += [k] * cnt
    if len(part_obstacle) != len(parts):   # defensive: fall back to label prefixes
        part_obstacle = [next((k for k, b in enumerate(labels)
                               if lab == b or lab.startswith(b + ".")), -1)
                         for lab, _ in parts]
    return part_obstacle


def _outline_coverage(world: World, parts: list[tuple[str, np.ndarray]],
                      part_obstacle: list[int], pts: np.ndarray, dist: np.ndarray,
                      tol_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(samples, part index of each, covered?) of the true outline: a sample is covered by
    a map point within ``tol_m`` (plus half a wall's thickness: walls are sampled on their
    centre line)."""
    samples = np.concatenate([s for _, s in parts], axis=0)
    part_of = np.concatenate([np.full(len(s), j) for j, (_, s) in enumerate(parts)])
    tol_part = []
    for k in part_obstacle:
        ob = world.obstacles[k] if k >= 0 else None
        tol_part.append(tol_m + (ob.thickness_m / 2 if isinstance(ob, Wall) else 0.0))
    tol_s = np.asarray(tol_part, float)[part_of]
    cand = pts[dist <= tol_s.max()] if len(pts) else pts
    return samples, part_of, _covered_samples(samples, tol_s, cand)


def _f(x: Any) -> float | None:
    """A plain float, or None for NaN/inf/None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def to_jsonable(obj: Any) -> Any:
    """Recursively convert numpy types, tuples, enums; NaN/inf become None."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _f(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


# ------------------------------------------------------------------ map metrics


def compute_map_metrics(world: World | None, map_points_xyz: Any, *, tol_m: float = 0.05,
                        flight_time_s: float | None, map_bytes: int | None) -> dict[str, Any]:
    """Compare a map with the world's true surfaces. See the module docstring.

    ``map_points_xyz`` is (N, 3) (or (N, 2)) in the world frame; non-finite rows are
    dropped (counted in ``points_dropped``). ``world=None`` (a real flight) gives only the
    truth-free entries (``points``, ``bytes_per_s``); the rest are None/empty.
    Returned dict (plain Python types; fractions in [0, 1]; None where undefined):

    ``points, points_dropped, tol_m, precision, mean_error_m, p95_error_m, max_error_m,
    coverage, coverage_by_part {label: share}, boxes [..], map_bytes, flight_time_s,
    bytes_per_s, mb_per_s``.
    """
    tol_m = float(tol_m)
    raw = np.asarray(map_points_xyz, float)
    if raw.size == 0:
        raw = raw.reshape(0, 3)
    raw = raw.reshape(-1, raw.shape[-1]) if raw.ndim > 1 else raw.reshape(-1, 3)
    xy = raw[:, :2]
    finite = np.all(np.isfinite(raw), axis=1)
    pts = np.ascontiguousarray(xy[finite])
    n = len(pts)

    out: dict[str, Any] = {
        "points": int(n),
        "points_dropped": int(len(raw) - n),
        "tol_m": tol_m,
        "precision": None,
        "mean_error_m": None,
        "p95_error_m": None,
        "max_error_m": None,
        "coverage": None,
        "coverage_by_part": {},
        "boxes": [],
    }
    ft = _f(flight_time_s)
    mb = None if map_bytes is None else int(map_bytes)
    bps = mb / ft if (mb is not None and ft is not None and ft > 0) else None
    out.update({"map_bytes": mb, "flight_time_s": ft, "bytes_per_s": _f(bps),
                "mb_per_s": _f(bps / 1e6) if bps is not None else None})
    if world is None:
        return out

    dist, near = _nearest_obstacle(world, pts)
    if n:
        out["precision"] = float(np.count_nonzero(dist <= tol_m) / n)
        fin = dist[np.isfinite(dist)]
        if len(fin):
            out["mean_error_m"] = float(fin.mean())
            out["p95_error_m"] = float(np.percentile(fin, 95))
            out["max_error_m"] = float(fin.max())

    # ---- coverage of the true outline (1 cm samples)
    parts = world.outline_samples(OUTLINE_SPACING_M)
    labels = _obstacle_labels(world)
    part_obstacle = _part_obstacles(world, parts)
    if parts:
        samples, part_of, cov = _outline_coverage(world, parts, part_obstacle, pts, dist,
                                                  tol_m)
        out["coverage"] = float(cov.mean())
        by_part: dict[str, float] = {}
        for j, (lab, _) in enumerate(parts):
            m = part_of == j
            by_part[lab] = float(cov[m].mean())
        for k, base in enumerate(labels):
            idx = [j for j, kk in enumerate(part_obstacle) if kk == k]
            if idx and base not in by_part:
                m = np.isin(part_of, idx)
                by_part[base] = float(cov[m].mean())
        out["coverage_by_part"] = by_part

    # ---- boxes: rectangular polygons, dimensions from the points assigned to them
    for k, ob in enumerate(world.obstacles):
        if not isinstance(ob, Polygon):
            continue
        dims = _rectangle_dims(ob)
        if dims is None:
            continue
        mine = pts[(near == k) & (dist <= BOX_ASSIGN_RADIUS_M)] if n else pts
        true_area = ob.area_m2
        v = np.asarray(ob.vertices_m, float)
        e = v[1] - v[0] if np.linalg.norm(v[1] - v[0]) >= np.linalg.norm(v[2] - v[1]) \
            else v[2] - v[1]
        true_angle = (math.atan2(e[1], e[0]) + math.pi / 2) % math.pi - math.pi / 2
        box: dict[str, Any] = {
            "name": labels[k],
            "points": int(len(mine)),
            "true_dims_m": [dims[0], dims[1]],
            "true_area_m2": float(true_area),
            "true_center_m": [float(x) for x in v.mean(0)],
            "true_angle_rad": float(true_angle),
            "map_dims_m": None,
            "map_area_m2": None,
            "map_center_m": None,
            "map_angle_rad": None,
            "rel_error": None,
            "area_accuracy": None,
            "outline_dims_m": None,
            "outline_area_accuracy": None,
        }
        if len(mine) >= BOX_MIN_POINTS:
            c, (lm, sm), ang = min_area_rectangle(mine)
            if lm > 0 and sm > 0:
                a_map = lm * sm
                box.update({
                    "map_dims_m": [lm, sm],
                    "map_area_m2": a_map,
                    "map_center_m": [float(c[0]), float(c[1])],
                    "map_angle_rad": ang,
                    "rel_error": [(lm - dims[0]) / dims[0], (sm - dims[1]) / dims[1]],
                    # the thesis' definition (ch. 4.5): 1 - |A_map - A_true| / A_true
                    "area_accuracy": 1.0 - abs(a_map - true_area) / true_area,
                })
            # the same points as the map product describes them (obstacles.json): the
            # fitted outline's area, where the extent above is set by the outermost points
            fit = fit_outline(mine)
            if fit.kind == "polygon" and fit.area_m2 > 0.0:
                box.update({
                    "outline_dims_m": list(fit.dimensions_m),
                    "outline_area_accuracy": 1.0 - abs(fit.area_m2 - true_area) / true_area,
                })
        out["boxes"].append(box)
    return to_jsonable(out)


# ------------------------------------------------------------------ rooms


def closed_walls(world: World) -> list[Wall]:
    """The walls that close on themselves (a room's walls: its last point is its first)."""
    return [ob for ob in world.obstacles if isinstance(ob, Wall) and len(ob.points_m) >= 4
            and tuple(ob.points_m[0]) == tuple(ob.points_m[-1])]


def is_room_world(world: World | None) -> bool:
    """Several obstacles and/or a room's walls: the room scoring applies."""
    return world is not None and (len(world.obstacles) > 1 or bool(closed_walls(world)))


def truly_free(world: World, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: the point is in free space (inside every room's walls, if any, and not
    inside any obstacle or wall)."""
    free = np.ones(len(xy), bool)
    for ob in world.obstacles:
        if isinstance(ob, Polygon):
            free &= ~points_in_polygon(xy, ob.vertices_m)
        elif isinstance(ob, Circle):
            free &= np.linalg.norm(xy - np.asarray(ob.center_m), axis=1) > ob.radius_m
        else:
            free &= _outside_wall(ob, xy)
    for w in closed_walls(world):
        free &= points_in_polygon(xy, w.points_m[:-1])
    return free


def _outside_wall(w: Wall, xy: np.ndarray) -> np.ndarray:
    d = np.full(len(xy), np.inf)
    for a, b in w.centre_segments():
        d = np.minimum(d, _segment_distance(xy, a, b))
    return d > w.thickness_m / 2


def path_length_m(traj_xy_m: Any) -> float:
    t = np.asarray(traj_xy_m, float).reshape(-1, 2)
    t = t[np.all(np.isfinite(t), axis=1)]
    return float(np.linalg.norm(np.diff(t, axis=0), axis=1).sum()) if len(t) > 1 else 0.0


def _points_scores(d: np.ndarray, tol_m: float) -> dict[str, Any]:
    return {"points": int(len(d)),
            "precision": float(np.mean(d <= tol_m)) if len(d) else None,
            "mean_error_m": float(d.mean()) if len(d) else None}


def compute_room_metrics(world: World, map_points_xyz: Any, traj_xy_m: Any, *,
                         free_radius_m: float, tol_m: float = 0.05,
                         resolution_m: float = RESOLUTION_M,
                         flight_time_s: float | None = None) -> dict[str, Any]:
    """How well a room was explored and mapped, against its truth.

    Per obstacle (every obstacle that is not a wall) and for the walls together: outline
    coverage (1 cm samples with a map point within ``tol_m``), precision (share of the map
    points nearest to it within ``tol_m``) and their mean error; ``obstacles_missed`` (fewer
    than ``BOX_MIN_POINTS`` map points within ``tol_m`` of it); the occupancy grid
    (snamd.occupancy, built as the mission folder's map.pgm) against the truth:
    ``explored_area_fraction`` (its free cells that are truly free, over the room's true free
    area; rooms only) and ``grid_agreement`` (share of the cells it calls known whose label
    is right; an occupied cell is right within ``GRID_OCCUPIED_TOL_CELLS`` of the true
    outline); ``flight_time_s`` and ``path_length_m``.
    """
    raw = np.asarray(map_points_xyz, float)
    raw = raw.reshape(-1, raw.shape[-1]) if raw.size else np.zeros((0, 3))
    pts = np.ascontiguousarray(raw[np.all(np.isfinite(raw), axis=1)][:, :2])
    traj = np.asarray(traj_xy_m, float).reshape(-1, 2) if np.size(traj_xy_m) \
        else np.zeros((0, 2))
    dist, near = _nearest_obstacle(world, pts)
    parts = world.outline_samples(OUTLINE_SPACING_M)
    part_obstacle = _part_obstacles(world, parts)
    labels = _obstacle_labels(world)
    if parts:
        _, part_of, cov = _outline_coverage(world, parts, part_obstacle, pts, dist, tol_m)
        sample_ob = np.asarray(part_obstacle)[part_of]
    else:
        cov = sample_ob = np.zeros(0)
    wall_ids = [k for k, ob in enumerate(world.obstacles) if isinstance(ob, Wall)]

    def scores(ids: list[int]) -> dict[str, Any]:
        mine = np.isin(near, ids)
        on = np.isin(sample_ob, ids)
        touching = np.count_nonzero(mine & (dist <= tol_m))
        return {"coverage": float(cov[on].mean()) if on.any() else None,
                **_points_scores(dist[mine], tol_m),
                "found": bool(touching >= BOX_MIN_POINTS)}

    obstacles = []
    for k, ob in enumerate(world.obstacles):
        if k in wall_ids:
            continue
        obstacles.append({"name": labels[k], "kind": ob.kind, **scores([k])})
    walls = scores(wall_ids) if wall_ids else None
    missed = [o["name"] for o in obstacles if not o["found"]]

    grid = build_occupancy_grid(traj, pts, free_radius_m=free_radius_m,
                                resolution_m=resolution_m)
    xc, yc = grid.centres_enu_m()
    yy, xx = np.meshgrid(yc, xc, indexing="ij")
    centres = np.stack([xx.ravel(), yy.ravel()], 1)
    cells = grid.cells.ravel()
    free_c, occ_c = cells == FREE, cells == OCCUPIED
    right = np.zeros(len(cells), bool)
    right[free_c] = truly_free(world, centres[free_c])
    right[occ_c] = world.surface_distance_m(centres[occ_c]) \
        <= GRID_OCCUPIED_TOL_CELLS * resolution_m
    known = free_c | occ_c
    explored = None
    rooms = closed_walls(world)
    if rooms:
        v = np.concatenate([np.asarray(w.points_m, float) for w in rooms])
        lo, hi = v.min(0), v.max(0)
        gx = np.arange(lo[0] + resolution_m / 2, hi[0], resolution_m)
        gy = np.arange(lo[1] + resolution_m / 2, hi[1], resolution_m)
        tx, ty = np.meshgrid(gx, gy)
        true_free_cells = int(np.count_nonzero(truly_free(
            world, np.stack([tx.ravel(), ty.ravel()], 1))))
        if true_free_cells:
            explored = float(np.count_nonzero(free_c & right) / true_free_cells)
    return to_jsonable({
        "obstacles": obstacles,
        "walls": walls,
        "obstacles_found": len(obstacles) - len(missed),
        "obstacles_missed": len(missed),
        "missed": missed,
        "explored_area_fraction": explored,
        "grid_agreement": float(right[known].mean()) if known.any() else None,
        "grid_cells_known": int(np.count_nonzero(known)),
        "grid_resolution_m": resolution_m,
        "flight_time_s": flight_time_s,
        "path_length_m": path_length_m(traj),
    })


# ------------------------------------------------------------------ mission metrics


def compute_mission_metrics(world: World | None, map_points_xyz: Any, *,
                            flight_time_s: float | None, map_bytes: int | None,
                            contact_latency_s: float | None = None,
                            loop_closed: bool | None = None,
                            end_reason: Any = None,
                            profile: str | None = None,
                            seed: int | None = None,
                            world_name: str | None = None,
                            tol_m: float = 0.05,
                            extra: Mapping[str, Any] | None = None,
                            traj_xy_m: Any = None,
                            free_radius_m: float | None = None) -> dict[str, Any]:
    """Map metrics plus the mission facts, as a JSON-serialisable dict.

    ``contact_latency_s``: first true touch -> first Tactile Traversal (None: never).
    ``end_reason``: an ``EndReason`` or its string. ``world_name`` defaults to
    ``world.name``. ``extra`` is merged in at the top level (after sanitising).
    Keys: ``world, profile, seed, end_reason, loop_closed, flight_time_s,
    contact_latency_s, map`` (the :func:`compute_map_metrics` dict) and any ``extra``;
    ``room`` (:func:`compute_room_metrics`) too for a room world (:func:`is_room_world`)
    when the trajectory ``traj_xy_m`` and the grid's ``free_radius_m`` are given.
    """
    m = compute_map_metrics(world, map_points_xyz, tol_m=tol_m,
                            flight_time_s=flight_time_s, map_bytes=map_bytes)
    name = world_name if world_name is not None else (world.name if world else None)
    out: dict[str, Any] = {
        "world": name,
        "profile": profile,
        "seed": seed,
        "end_reason": end_reason,
        "loop_closed": None if loop_closed is None else bool(loop_closed),
        "flight_time_s": flight_time_s,
        "contact_latency_s": contact_latency_s,
        "map": m,
    }
    if is_room_world(world) and traj_xy_m is not None and free_radius_m is not None:
        out["room"] = compute_room_metrics(world, map_points_xyz, traj_xy_m,
                                           free_radius_m=free_radius_m, tol_m=tol_m,
                                           flight_time_s=flight_time_s)
    if extra:
        for k, v in extra.items():
            out.setdefault(str(k), v)
    return to_jsonable(out)


# ------------------------------------------------------------------ text summary


def _pct(x: Any, nd: int = 1) -> str:
    return "-" if x is None else f"{100 * x:.{nd}f} %"


def _num(x: Any, fmt: str, unit: str = "") -> str:
    return "-" if x is None else f"{x:{fmt}}{unit}"


def format_summary_table(metrics: Mapping[str, Any]) -> str:
    """Fixed-width text table of a mission (or bare map) metrics dict."""
    lines: list[str] = []
    W = 24

    def row(k: str, v: str) -> None:
        lines.append(f"  {k:<{W}} {v}")

    if "map" in metrics:
        m = metrics["map"] or {}
        lines.append("mission")
        row("world", str(metrics.get("world") or "-"))
        row("profile", str(metrics.get("profile") or "-"))
        row("seed", "-" if metrics.get("seed") is None else str(metrics["seed"]))
        row("end reason", str(metrics.get("end_reason") or "-"))
        lc = metrics.get("loop_closed")
        row("loop closed", "-" if lc is None else ("yes" if lc else "no"))
        row("flight time", _num(metrics.get("flight_time_s"), ".1f", " s"))
        row("contact latency", _num(metrics.get("contact_latency_s"), ".3f", " s"))
    else:
        m = metrics
    tol = m.get("tol_m")
    tol_s = "-" if tol is None else f"{100 * tol:g} cm"
    lines.append("map")
    pts = f"{m.get('points', 0):d}"
    if m.get("points_dropped"):
        pts += f"  ({m['points_dropped']} non-finite dropped)"
    row("points", pts)
    row(f"precision (<= {tol_s})", _pct(m.get("precision")))
    errs = ["-" if m.get(k) is None else f"{1000 * m[k]:.1f}"
            for k in ("mean_error_m", "p95_error_m", "max_error_m")]
    row("error mean / p95 / max", " / ".join(errs) + " mm")
    row("outline coverage", _pct(m.get("coverage")))
    bps = m.get("bytes_per_s")
    row("storage", "-" if bps is None else
        f"{m.get('map_bytes')} B, {bps:.0f} B/s ({m.get('mb_per_s'):.4f} MB/s)")
    boxes = m.get("boxes") or []
    if boxes:
        lines.append("boxes            true [m]        map [m]         err long/short   "
                     "area acc   outline fit")
        for b in boxes:
            t = b["true_dims_m"]
            md = b.get("map_dims_m")
            re = b.get("rel_error")
            lines.append(
                f"  {b['name']:<14} {t[0]:6.3f} x {t[1]:6.3f}  "
                + (f"{md[0]:6.3f} x {md[1]:6.3f}  " if md else f"{'-':<17} ")
                + (f"{100 * re[0]:+6.2f} / {100 * re[1]:+6.2f} %  " if re else f"{'-':<17} ")
                + _pct(b.get("area_accuracy"), 2)
                + f"   {_pct(b.get('outline_area_accuracy'), 2):>8}"
                + f"   ({b['points']} pts)")
    cbp = m.get("coverage_by_part") or {}
    if cbp:
        lines.append("coverage by part")
        for lab, v in cbp.items():
            row(lab, _pct(v))
    return "\n".join(lines)

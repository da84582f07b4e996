"""Which parts of a world's true outline a propeller guard can touch at all.

A guard is a disc of radius ``r``. It touches an outline point only if a disc of radius
``r`` fits there on the side the vehicle flies: its centre at ``r`` from every surface and
connected to the start through such centres. The deepest ``r / tan(theta / 2)`` of a
concave corner of interior angle ``theta`` (15 cm of each wall of a 60 deg corner, 8.5 cm of
a right angle), and the inside of a notch narrower than ``2 r``, are out of reach of any
tactile mapper with such guards: a coverage figure that counts them measures the corner's
angle, not the navigation. :func:`reachable_samples` marks the outline samples a guard can
reach, computed in the disc's configuration space: a grid of candidate centres, those at
least ``r`` from every surface, the connected component of the start, and every outline
sample that the disc at one of them touches (the surface point nearest to its centre).

Ground truth for the benchmarks; the vehicle never sees it.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .worlds import Circle, Polygon, Wall, World

CELL_M = 0.01
MARGIN_M = 0.002       # numerical slack on "at least r from every surface"
BORDER_M = 0.4         # free space kept round the outline's bounding box


def reachable_samples(world: World, parts: list[tuple[str, np.ndarray]], radius_m: float,
                      cell_m: float = CELL_M) -> np.ndarray:
    """For the concatenated samples of ``parts`` (``World.outline_samples``), whether a
    guard disc of ``radius_m`` flown from the world's start can touch each one.

    A disc centred at ``c`` with clearance ``r`` touches the surface at the point nearest
    to ``c``; the samples a reachable disc touches are those within a cell of the nearest
    points of the reachable centres in the band of clearance ``r`` .. ``r + 1.5 cells``.
    """
    if not parts:
        return np.zeros(0, bool)
    samples = np.concatenate([s for _, s in parts], axis=0)
    start = np.asarray(world.start_xy_m, float)
    lo = np.minimum(samples.min(0), start) - (radius_m + BORDER_M)
    hi = np.maximum(samples.max(0), start) + (radius_m + BORDER_M)
    nx, ny = (np.ceil((hi - lo) / cell_m).astype(int) + 1)
    gx, gy = np.meshgrid(lo[0] + cell_m * np.arange(nx), lo[1] + cell_m * np.arange(ny),
                         indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel()], axis=1)
    clearance, touched = _clearance(world, centres)
    free = (clearance >= radius_m - MARGIN_M).reshape(nx, ny)
    labels, _ = ndimage.label(free)
    i0 = int(round((start[0] - lo[0]) / cell_m))
    j0 = int(round((start[1] - lo[1]) / cell_m))
    if labels[i0, j0] == 0:
        raise ValueError(f"world {world.name!r}: the start {tuple(start)} has no room for a "
                         f"guard of radius {radius_m} m")
    band = (labels.ravel() == labels[i0, j0]) & (clearance <= radius_m + 1.5 * cell_m)
    if not band.any():
        return np.zeros(len(samples), bool)
    d, _ = cKDTree(touched[band]).query(samples, k=1, distance_upper_bound=cell_m)
    return d <= cell_m


def _clearance(world: World, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the distance to the nearest surface (negative inside a solid obstacle)
    and the nearest point of that obstacle's sampled outline (a wall's centre line, a
    polygon's edges, a circle's rim: where World.outline_samples puts its samples)."""
    best = np.full(len(pts), np.inf)
    near = np.zeros_like(pts)
    inside = np.zeros(len(pts), bool)
    for ob in world.obstacles:
        if isinstance(ob, Circle):
            c = np.asarray(ob.center_m, float)
            v = pts - c
            r = np.linalg.norm(v, axis=1)
            q = c + ob.radius_m * v / np.maximum(r, 1e-12)[:, None]
            d = np.abs(r - ob.radius_m)
            inside |= r < ob.radius_m
        else:
            segs = ob.edges() if isinstance(ob, Polygon) else ob.centre_segments()
            d = np.full(len(pts), np.inf)
            q = np.zeros_like(pts)
            for a, b in segs:
                ab = b - a
                t = np.clip(((pts - a) @ ab) / float(ab @ ab), 0.0, 1.0)
                qs = a + t[:, None] * ab
                ds = np.linalg.norm(pts - qs, axis=1)
                closer = ds < d
                d = np.where(closer, ds, d)
                q[closer] = qs[closer]
            if isinstance(ob, Wall):
                d = np.abs(d - ob.thickness_m / 2)
            else:
                inside |= _in_polygon(pts, np.asarray(ob.vertices_m, float))
        closer = d < best
        best = np.where(closer, d, best)
        near[closer] = q[closer]
    return np.where(inside, -best, best), near


def _in_polygon(pts: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Even-odd ray casting, vectorised over the points."""
    x, y = pts[:, 0], pts[:, 1]
    inside = np.zeros(len(pts), bool)
    for (x1, y1), (x2, y2) in zip(v, np.roll(v, -1, axis=0), strict=True):
        if y1 == y2:
            continue
        crosses = (y1 > y) != (y2 > y)
        xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < xc)
    return inside


def reachable_coverage(world: World, map_points_xy: np.ndarray, radius_m: float,
                       tol_m: float = 0.05, spacing_m: float = 0.01
                       ) -> tuple[float | None, float]:
    """(coverage of the reachable outline, reachable share of the outline).

    A sample is covered when a map point lies within ``tol_m`` of it (plus half a wall's
    thickness: walls are sampled on their centre line), as in sim_bridge.metrics; the
    coverage is over the samples a guard of ``radius_m`` can reach (None if none can).
    """
    parts = world.outline_samples(spacing_m)
    if not parts:
        return None, 0.0
    reach = reachable_samples(world, parts, radius_m)
    samples = np.concatenate([s for _, s in parts], axis=0)
    tol = tol_m + np.concatenate([np.full(len(s), _half_thickness(world, label))
                                  for label, s in parts])
    pts = np.asarray(map_points_xy, float).reshape(-1, np.shape(map_points_xy)[-1]
                                                   if np.size(map_points_xy) else 2)[:, :2]
    if len(pts):
        d, _ = cKDTree(pts).query(samples, k=1)
        covered = d <= tol
    else:
        covered = np.zeros(len(samples), bool)
    n = int(reach.sum())
    return (float((covered & reach).sum() / n) if n else None), float(reach.mean())


def _half_thickness(world: World, label: str) -> float:
    """Half the thickness of the wall a sample label belongs to (walls are sampled along
    their centre line); 0 for polygons and circles, sampled on their surface."""
    base = label.split(".", 1)[0]
    for k, ob in enumerate(world.obstacles):
        if (ob.name or f"obstacle{k}") == base and isinstance(ob, Wall):
            return ob.thickness_m / 2
    return 0.0

"""Pure plane geometry shared by the core's map products and the simulator's metrics.

* :func:`convex_hull` - strict convex hull (monotone chain after an exact Akl-Toussaint
  pre-filter, so that hundreds of thousands of map points cost milliseconds);
* :func:`min_area_rectangle` - the minimum-area enclosing rectangle (rotating calipers over
  the hull's edge directions): an obstacle's length and width;
* :func:`polygon_signed_area_m2` - the shoelace area (positive counter-clockwise).

Metres in, metres out; only x and y are used.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

_CHUNK = 1 << 17                # points per chunk for the hull pre-filter
_HULL_FILTER_DIRECTIONS = 32    # Akl-Toussaint pre-filter directions


def _cross(o: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _monotone_chain(pts: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain on (N, 2) points; strictly convex hull, counter-clockwise.

    Collinear points on hull edges are dropped. Returns fewer than 3 rows for degenerate
    input (all points equal or collinear).
    """
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    p = pts[order]
    if len(p) > 1:   # drop exact duplicates (consecutive after the sort)
        keep = np.ones(len(p), bool)
        keep[1:] = np.any(p[1:] != p[:-1], axis=1)
        p = p[keep]
    if len(p) < 3:
        return p
    plist = p.tolist()
    lower: list[list[float]] = []
    for q in plist:
        while len(lower) >= 2 and _cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list[list[float]] = []
    for q in reversed(plist):
        while len(upper) >= 2 and _cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    hull = lower[:-1] + upper[:-1]
    return np.asarray(hull, float).reshape(-1, 2)


def _akl_toussaint_filter(pts: np.ndarray, n_dirs: int = _HULL_FILTER_DIRECTIONS) -> np.ndarray:
    """Drop points that cannot be hull vertices (inside or on a polygon of extreme points).

    The extreme points in K directions are hull vertices and, taken in direction order,
    form a convex polygon inside the hull; anything inside it or on its boundary (other
    than its own vertices) is not a strict hull vertex. Exact, and vectorised, so the
    Python monotone chain only sees the few survivors.
    """
    if len(pts) <= 4 * n_dirs:
        return pts
    ang = np.linspace(0.0, 2 * math.pi, n_dirs, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang)], 1)
    pts_t = np.ascontiguousarray(pts.T)                       # (2, N): fast row reductions
    idx = np.argmax(dirs @ pts_t, axis=1)
    # unique, in direction order (counter-clockwise)
    uniq: list[int] = []
    for i in idx.tolist():
        if not uniq or not np.array_equal(pts[i], pts[uniq[-1]]):
            uniq.append(i)
    while len(uniq) > 1 and np.array_equal(pts[uniq[0]], pts[uniq[-1]]):
        uniq.pop()
    if len(uniq) < 3:
        return pts
    poly = pts[uniq]
    # cross(b - a, p - a) >= 0 for every edge  <=>  normal_k . p >= normal_k . a_k
    e = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([-e[:, 1], e[:, 0]], 1)
    offsets = np.einsum("ij,ij->i", normals, poly)
    inside = np.empty(len(pts), bool)
    for s in range(0, len(pts), _CHUNK):
        cr = normals @ pts_t[:, s:s + _CHUNK]
        inside[s:s + _CHUNK] = np.all(cr >= offsets[:, None], axis=0)
    return np.concatenate([poly, pts[~inside]], axis=0)


def convex_hull(points_xy: Any) -> np.ndarray:
    """Strict convex hull (M, 2) of the finite points, counter-clockwise."""
    pts = np.asarray(points_xy, float)
    pts = pts.reshape(-1, pts.shape[-1] if pts.ndim > 1 else 2)[:, :2]
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 3:
        return _monotone_chain(pts) if len(pts) else pts
    # a cheap coarse pass first, then a finer one on the survivors
    return _monotone_chain(_akl_toussaint_filter(_akl_toussaint_filter(pts, 8)))


def min_area_rectangle(points_xy: Any) -> tuple[np.ndarray, tuple[float, float], float]:
    """Minimum-area enclosing rectangle of a 2-D point set.

    ``points_xy`` is (N, 2) or (N, >=2) (extra columns such as z are ignored; non-finite
    rows are dropped). Returns ``(center (2,), (long_m, short_m), angle_rad)`` where
    ``angle_rad`` is the direction of the long side, in [-pi/2, pi/2). Fewer than 3 points
    or collinear points (no area) return ``(zeros(2), (0.0, 0.0), 0.0)``.
    """
    zero = (np.zeros(2), (0.0, 0.0), 0.0)
    hull = convex_hull(points_xy)
    if len(hull) < 3:
        return zero
    edges = np.roll(hull, -1, axis=0) - hull
    lengths = np.linalg.norm(edges, axis=1)
    good = lengths > 0
    u = edges[good] / lengths[good, None]            # candidate side directions
    v = np.stack([-u[:, 1], u[:, 0]], 1)
    best_area, best = math.inf, None
    step = max(1, 4_000_000 // max(1, len(hull)))   # keep (hull x edges) matrices small
    for s in range(0, len(u), step):
        pu = hull @ u[s:s + step].T
        pv = hull @ v[s:s + step].T
        umin, umax = pu.min(0), pu.max(0)
        vmin, vmax = pv.min(0), pv.max(0)
        area = (umax - umin) * (vmax - vmin)
        k = int(np.argmin(area))
        if area[k] < best_area:
            best_area = float(area[k])
            best = (u[s + k], v[s + k], umin[k], umax[k], vmin[k], vmax[k])
    if best is None or not best_area > 0:
        return zero
    bu, bv, umin, umax, vmin, vmax = best
    center = bu * (umin + umax) / 2 + bv * (vmin + vmax) / 2
    wu, wv = float(umax - umin), float(vmax - vmin)
    long_dir = bu if wu >= wv else bv
    angle = math.atan2(long_dir[1], long_dir[0])
    angle = (angle + math.pi / 2) % math.pi - math.pi / 2
    return np.asarray(center, float), (max(wu, wv), min(wu, wv)), float(angle)


def polygon_signed_area_m2(vertices_m: Any) -> float:
    """Shoelace area of a closed polygon (N, 2): positive when counter-clockwise."""
    v = np.asarray(vertices_m, float).reshape(-1, 2)
    if len(v) < 3:
        return 0.0
    x, y = v[:, 0], v[:, 1]
    return float(0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def points_in_polygon(points_xy: Any, vertices_m: Any) -> np.ndarray:
    """Even-odd rule for many points (N, 2) against one closed polygon (M, 2): (N,) bool."""
    p = np.asarray(points_xy, float).reshape(-1, 2)
    v = np.asarray(vertices_m, float).reshape(-1, 2)
    inside = np.zeros(len(p), bool)
    x, y = p[:, 0], p[:, 1]
    for (x1, y1), (x2, y2) in zip(v, np.roll(v, -1, axis=0), strict=True):
        if y1 == y2:
            continue
        crosses = (y1 > y) != (y2 > y)
        x_at = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < x_at)
    return inside


def polygon_centroid(vertices_m: Any) -> np.ndarray:
    """Area centroid (2,) of a simple polygon (the vertex mean when it has no area)."""
    v = np.asarray(vertices_m, float).reshape(-1, 2)
    a = polygon_signed_area_m2(v)
    if len(v) < 3 or abs(a) < 1e-12:
        return v.mean(0) if len(v) else np.zeros(2)
    w = np.roll(v, -1, axis=0)
    cross = v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]
    return ((v + w) * cross[:, None]).sum(0) / (6.0 * a)


def _edge_crossings(va: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """(len(va), len(vb)) bool: edge i of closed polygon ``va`` properly crosses edge j of
    ``vb`` (touching or collinear overlap does not count)."""
    a1, a2 = va[:, None, :], np.roll(va, -1, axis=0)[:, None, :]
    b1, b2 = vb[None, :, :], np.roll(vb, -1, axis=0)[None, :, :]

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) \
            - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    return (orient(b1, b2, a1) * orient(b1, b2, a2) < 0) \
        & (orient(a1, a2, b1) * orient(a1, a2, b2) < 0)


def polygons_cross(va: Any, vb: Any) -> bool:
    """Does an edge of one closed polygon properly cross an edge of the other?"""
    return bool(np.any(_edge_crossings(np.asarray(va, float).reshape(-1, 2),
                                       np.asarray(vb, float).reshape(-1, 2))))


def polygon_is_simple(vertices_m: Any) -> bool:
    """No two non-adjacent edges of the closed polygon properly cross."""
    v = np.asarray(vertices_m, float).reshape(-1, 2)
    n = len(v)
    if n < 4:
        return True
    cross = _edge_crossings(v, v)
    i, j = np.triu_indices(n, k=2)
    adjacent = (j - i) % n == n - 1
    return not bool(np.any(cross[i[~adjacent], j[~adjacent]]))


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 2) to the segment a-b."""
    ab = b - a
    L2 = float(ab @ ab)
    if L2 <= 0:
        return np.linalg.norm(p - a, axis=1)
    t = np.clip((p - a) @ ab / L2, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def douglas_peucker(p: np.ndarray, tol: float) -> list[int]:
    """Douglas-Peucker: the indices (sorted, first and last included) of an ordered
    polyline's points kept so that no point is farther than ``tol`` from the simplified line."""
    keep = {0, len(p) - 1}
    stack = [(0, len(p) - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        d = point_segment_distance(p[a + 1:b], p[a], p[b])
        k = int(np.argmax(d))
        if d[k] > tol:
            m = a + 1 + k
            keep.add(m)
            stack += [(a, m), (m, b)]
    return sorted(keep)


class RunningLine:
    """Running principal line of a face's points: O(1) per point (the hot path of the
    contact mapper, and the state machine's face line). ``span`` is the extent along
    ``lam_w`` when one is given."""

    def __init__(self, lam_w: np.ndarray | None = None):
        self.lam_w = lam_w
        self.n = 0
        self.sx = self.sy = self.sxx = self.sxy = self.syy = 0.0
        self.smin, self.smax = math.inf, -math.inf
        self._o = (0.0, 0.0)       # the sums are taken about the first point: no cancellation
        self._fit: tuple[tuple[np.ndarray, np.ndarray], float] | None = None
        self._fit_n = -1           # the point count _fit was computed at

    def add(self, p: np.ndarray) -> None:
        if self.n == 0:
            self._o = (float(p[0]), float(p[1]))
        x, y = float(p[0]) - self._o[0], float(p[1]) - self._o[1]
        self.n += 1
        self.sx += x
        self.sy += y
        self.sxx += x * x
        self.sxy += x * y
        self.syy += y * y
        if self.lam_w is not None:
            s = float(p[0]) * self.lam_w[0] + float(p[1]) * self.lam_w[1]
            self.smin, self.smax = min(self.smin, s), max(self.smax, s)

    @property
    def span(self) -> float:
        return self.smax - self.smin if self.n else 0.0

    def fit(self) -> tuple[tuple[np.ndarray, np.ndarray], float] | None:
        """((centroid, unit direction), spread across / spread along), or None; computed
        once per point added (the state machine asks for both guards' edges in a tick)."""
        if self._fit_n != self.n:
            self._fit, self._fit_n = self._compute_fit(), self.n
        return self._fit

    def _compute_fit(self) -> tuple[tuple[np.ndarray, np.ndarray], float] | None:
        if self.n < 5:
            return None
        cx, cy = self.sx / self.n, self.sy / self.n
        cov = np.array([[self.sxx / self.n - cx * cx, self.sxy / self.n - cx * cy],
                        [self.sxy / self.n - cx * cy, self.syy / self.n - cy * cy]])
        w, v = np.linalg.eigh(cov)
        if w[1] <= 1e-12:
            return None
        ratio = math.sqrt(max(w[0], 0.0) / w[1])
        return (np.array([cx + self._o[0], cy + self._o[1]]), v[:, 1]), ratio

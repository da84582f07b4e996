"""The explore mission's planning grid: what the vehicle knows of the space, cell by cell.

Pure (numpy and the standard library only) and deterministic. Cells cover the explore
bounds (world x, y, metres; cell ``(i, j)``: i along x, j along y). Each cell is

* **known free** once the vehicle's own footprint has covered it: it was there, so nothing
  stands there (the disc of ``footprint_r_m`` about each position flown);
* **blocked** when a vehicle *centre* there would bring a guard within the clearance of a
  mapped point (a disc of ``inflate_r_m`` about every map point: the map's configuration
  space), or when it lies inside an outline closed by a loop (an obstacle's inside) or
  outside the boundary loop of a room;
* **unknown** otherwise.

Plans are for the vehicle centre. A* on 8-connected cells; a blocked cell is not forbidden
but costly (``BLOCKED_COST`` per metre), so a vehicle that ends a circumnavigation pressed
against an obstacle, i.e. inside its inflation, plans its way out of it along the shortest
line instead of finding no path; ``known_only`` plans (the flight home) never enter unknown
cells. The cell path is then pulled tight (line of sight over cells no worse than the ones
it replaces), so a path is a few straight legs, not a staircase.

Why a coarse grid of its own and not the 2 cm occupancy grid of the map products: planning
runs inside the 50 Hz loop at phase changes, and A* over 0.1 m cells of an 8 x 8 m space
(6,400 cells) stays within a few tens of milliseconds in Python; the product grid is drawn
once at the end for other robots and is 25 times finer.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from .geometry import points_in_polygon

BLOCKED_COST = 50.0     # per metre through a blocked cell, against 1 through a free one
UNKNOWN_COST = 1.0      # exploring plans cross unknown space at the free cost
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def _disc_offsets(radius_cells: float) -> np.ndarray:
    r = int(math.ceil(radius_cells))
    di, dj = np.mgrid[-r:r + 1, -r:r + 1]
    keep = di * di + dj * dj <= radius_cells * radius_cells
    return np.stack([di[keep], dj[keep]], axis=1)


class PlanGrid:
    """Known-free, blocked and unknown cells over ``[lo_xy, hi_xy]`` (world, metres)."""

    def __init__(self, lo_xy, hi_xy, cell_m: float, footprint_r_m: float,
                 inflate_r_m: float):
        self.lo = np.asarray(lo_xy, float)[:2]
        self.cell_m = float(cell_m)
        size = np.asarray(hi_xy, float)[:2] - self.lo
        self.shape = (max(1, int(math.ceil(size[0] / cell_m))),
                      max(1, int(math.ceil(size[1] / cell_m))))
        self.free = np.zeros(self.shape, bool)
        self.blocked = np.zeros(self.shape, bool)
        self._free_disc = _disc_offsets(footprint_r_m / cell_m)
        self._block_disc = _disc_offsets(inflate_r_m / cell_m)
        self.inflate_r_m = float(inflate_r_m)

    # ------------------------------------------------------------------ cells
    def cell_of(self, xy) -> tuple[int, int]:
        ij = np.floor((np.asarray(xy, float)[:2] - self.lo) / self.cell_m).astype(int)
        return int(ij[0]), int(ij[1])

    def centre_of(self, i: int, j: int) -> np.ndarray:
        return self.lo + (np.array([i, j], float) + 0.5) * self.cell_m

    def contains(self, i: int, j: int) -> bool:
        return 0 <= i < self.shape[0] and 0 <= j < self.shape[1]

    def centres(self) -> np.ndarray:
        """Every cell's centre, (nx, ny, 2)."""
        ii, jj = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        return self.lo + (np.stack([ii, jj], axis=-1) + 0.5) * self.cell_m

    def _stamp(self, grid: np.ndarray, xy_points: np.ndarray, disc: np.ndarray) -> None:
        pts = np.asarray(xy_points, float).reshape(-1, 2)
        if len(pts) == 0:
            return
        ij = np.floor((pts - self.lo) / self.cell_m).astype(int)
        cells = (ij[:, None, :] + disc[None, :, :]).reshape(-1, 2)
        ok = (cells[:, 0] >= 0) & (cells[:, 0] < self.shape[0]) \
            & (cells[:, 1] >= 0) & (cells[:, 1] < self.shape[1])
        cells = cells[ok]
        grid[cells[:, 0], cells[:, 1]] = True

    def mark_free(self, xy) -> None:
        """The vehicle was at ``xy``: its footprint is free."""
        self._stamp(self.free, np.asarray(xy, float)[:2], self._free_disc)

    def mark_points(self, pts_xy: np.ndarray) -> None:
        """Map points: no vehicle centre within ``inflate_r_m`` of them."""
        pts = np.asarray(pts_xy, float)
        if pts.size:
            self._stamp(self.blocked, pts[:, :2], self._block_disc)

    def block_polygon(self, poly_xy: np.ndarray, inside: bool) -> None:
        """Block the cells inside (an obstacle's closed outline) or outside (a room's
        boundary loop) of a polygon."""
        c = self.centres().reshape(-1, 2)
        mask = points_in_polygon(c, poly_xy).reshape(self.shape)
        self.blocked |= mask if inside else ~mask

    def block_band(self, path_xy: np.ndarray, band_r_m: float) -> None:
        """Block the cells within ``band_r_m`` of a closed loop's path: the vehicle was
        touching there, so a plan along the loop's edge would touch again."""
        self._stamp(self.blocked, np.asarray(path_xy, float).reshape(-1, 2),
                    _disc_offsets(band_r_m / self.cell_m))

    def lookup(self, pts_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For many points (N, 2): (inside the grid, blocked, known free), each (N,) bool;
        a point outside the grid is blocked and not free."""
        ij = np.floor((np.asarray(pts_xy, float).reshape(-1, 2) - self.lo)
                      / self.cell_m).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < self.shape[0]) \
            & (ij[:, 1] >= 0) & (ij[:, 1] < self.shape[1])
        i = np.clip(ij[:, 0], 0, self.shape[0] - 1)
        j = np.clip(ij[:, 1], 0, self.shape[1] - 1)
        return inside, ~inside | self.blocked[i, j], inside & self.free[i, j]

    def is_blocked(self, xy) -> bool:
        i, j = self.cell_of(xy)
        return not self.contains(i, j) or bool(self.blocked[i, j])

    def is_free(self, xy) -> bool:
        i, j = self.cell_of(xy)
        return self.contains(i, j) and bool(self.free[i, j])

    # ------------------------------------------------------------------ planning
    def cost_grid(self, known_only: bool) -> np.ndarray:
        """Cost per metre of each cell (inf: not to be entered)."""
        unknown = math.inf if known_only else UNKNOWN_COST
        return np.where(self.blocked, BLOCKED_COST, np.where(self.free, 1.0, unknown))

    def plan(self, start_xy, goal_xy, known_only: bool = False) -> list[np.ndarray] | None:
        """Vehicle-centre waypoints from ``start_xy`` to ``goal_xy`` (both included), or
        None when no path exists (the goal outside the grid, or unknown space between when
        ``known_only``)."""
        s = self.cell_of(start_xy)
        g = self.cell_of(goal_xy)
        if not (self.contains(*s) and self.contains(*g)):
            return None
        cost_arr = self.cost_grid(known_only)
        if math.isinf(cost_arr[g]):
            return None
        nx, ny = self.shape
        cost = cost_arr.tolist()              # plain lists: the inner loop's lookups
        best = [[math.inf] * ny for _ in range(nx)]
        parent: dict[tuple[int, int], tuple[int, int]] = {}
        best[s[0]][s[1]] = 0.0
        gx, gy = g
        heap: list[tuple[float, float, int, int]] = [(math.hypot(s[0] - gx, s[1] - gy), 0.0,
                                                       s[0], s[1])]
        while heap:
            _, d, i, j = heapq.heappop(heap)
            if (i, j) == g:
                break
            if d > best[i][j]:
                continue
            for di, dj in _NEIGHBOURS:
                a, b = i + di, j + dj
                if not (0 <= a < nx and 0 <= b < ny):
                    continue
                c = cost[a][b]
                if c == math.inf:
                    continue
                nd = d + (1.4142135623730951 if di and dj else 1.0) * c
                if nd < best[a][b]:
                    best[a][b] = nd
                    parent[(a, b)] = (i, j)
                    heapq.heappush(heap, (nd + math.hypot(a - gx, b - gy), nd, a, b))
        if best[gx][gy] == math.inf:
            return None
        cells = [g]
        while cells[-1] != s:
            cells.append(parent[cells[-1]])
        cells.reverse()
        pts = [self.centre_of(i, j) for i, j in cells]
        pts[0] = np.asarray(start_xy, float)[:2].copy()
        pts[-1] = np.asarray(goal_xy, float)[:2].copy()
        return self._pull_tight(pts, cost_arr)

    def _leg_cost(self, a: np.ndarray, b: np.ndarray, cost_arr: np.ndarray) -> float:
        """The cost of flying the straight leg a -> b: each cell's cost over the length
        of the leg in it (sampled every half cell)."""
        length = float(np.linalg.norm(b - a))
        n = max(1, int(math.ceil(length / (0.5 * self.cell_m))))
        t = (np.arange(n) + 0.5) / n
        inside, _, _ = self.lookup(a + t[:, None] * (b - a))
        if not inside.all():
            return math.inf
        ij = np.floor((a + t[:, None] * (b - a) - self.lo) / self.cell_m).astype(int)
        return float(cost_arr[ij[:, 0], ij[:, 1]].sum()) * length / n

    PULL_MISSES = 8      # shortcuts tried past the last one that held

    def _pull_tight(self, pts: list[np.ndarray], cost_arr: np.ndarray) -> list[np.ndarray]:
        """Greedy string pulling: from each kept waypoint, the farthest later one (looking
        ``PULL_MISSES`` past the last success) whose straight leg costs no more than the
        cell path it replaces, so a shortcut never crosses an obstacle's inside that the
        cell path went round."""
        steps = [self._leg_cost(pts[m - 1], pts[m], cost_arr) for m in range(1, len(pts))]
        along = np.concatenate([[0.0], np.cumsum(steps)])
        out = [pts[0]]
        k = 0
        while k < len(pts) - 1:
            nxt, misses = k + 1, 0
            for m in range(k + 2, len(pts)):
                if self._leg_cost(pts[k], pts[m], cost_arr) <= \
                        (along[m] - along[k]) * 1.0001 + 1e-9:
                    nxt, misses = m, 0
                else:
                    misses += 1
                    if misses > self.PULL_MISSES:
                        break
            out.append(pts[nxt])
            k = nxt
        return out

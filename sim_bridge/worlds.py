"""World files: the obstacles a simulated flight meets, and their true surfaces.

Format (YAML; part of the public interface, others write these files)::

    name: box
    start: [0.0, 0.0, 0.0]        # x_m, y_m, yaw_deg; right-handed, z up, yaw CCW from +x
    obstacles:
      - polygon: [[1.0, -0.5], [2.22, -0.5], [2.22, 0.5], [1.0, 0.5]]  # solid outline
      - wall: [[x, y], [x, y], ...]     # open chain of thin panels
        thickness: 0.02                 # optional, metres (default 0.01)
      - circle: {center: [x, y], radius: 0.4}
      # any obstacle may carry   name: some_label   (used by metrics and plots)

Polygons may be given clockwise or counter-clockwise and must be simple (no self
intersection). A malformed file raises :class:`WorldError` with one line naming the file,
the entry and what is wrong.

Each obstacle says what it is in ``kind`` (``"polygon"``, ``"wall"``, ``"circle"``, the
file's key), so a reader that draws them (``snamd.plots``) needs no import of this module.

The true surface of each obstacle (for ground-truth metrics only, never fed to the core)
is given as segments and circles: a polygon's edges, both faces of a wall's panels, a
circle's rim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from snamd.config import read_yaml

WORLDS_DIR = Path(__file__).resolve().parent / "worlds"
DEFAULT_WALL_THICKNESS_M = 0.01


class WorldError(ValueError):
    """A malformed world file; ``str()`` is one line."""


@dataclass(frozen=True)
class Polygon:
    vertices_m: tuple[tuple[float, float], ...]   # counter-clockwise after loading
    name: str = ""
    kind: ClassVar[str] = "polygon"

    def edges(self) -> list[tuple[np.ndarray, np.ndarray]]:
        v = [np.asarray(p, float) for p in self.vertices_m]
        return [(v[i], v[(i + 1) % len(v)]) for i in range(len(v))]

    @property
    def area_m2(self) -> float:
        return abs(_signed_area(self.vertices_m))


@dataclass(frozen=True)
class Wall:
    points_m: tuple[tuple[float, float], ...]
    thickness_m: float = DEFAULT_WALL_THICKNESS_M
    name: str = ""
    kind: ClassVar[str] = "wall"

    def centre_segments(self) -> list[tuple[np.ndarray, np.ndarray]]:
        p = [np.asarray(q, float) for q in self.points_m]
        return [(p[i], p[i + 1]) for i in range(len(p) - 1)]


@dataclass(frozen=True)
class Circle:
    center_m: tuple[float, float]
    radius_m: float
    name: str = ""
    kind: ClassVar[str] = "circle"


Obstacle = Polygon | Wall | Circle


@dataclass(frozen=True)
class World:
    name: str
    start_xy_m: tuple[float, float]
    start_yaw_rad: float
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)
    source: str = ""

    # ------------------------------------------------------------------ truth geometry
    def surface_distance_m(self, pts_xy: np.ndarray) -> np.ndarray:
        """Distance from each point (N, 2) to the nearest true obstacle surface."""
        pts = np.asarray(pts_xy, float).reshape(-1, 2)
        best = np.full(len(pts), np.inf)
        for ob in self.obstacles:
            best = np.minimum(best, obstacle_surface_distance_m(ob, pts))
        return best

    def outline_samples(self, spacing_m: float = 0.01) -> list[tuple[str, np.ndarray]]:
        """Points along each obstacle's outline, grouped by (obstacle/edge label).

        Walls are sampled along their centre line (a map point within tolerance plus half
        the thickness of it covers it); polygons along their edges; circles along the rim.
        """
        out: list[tuple[str, np.ndarray]] = []
        for k, ob in enumerate(self.obstacles):
            base = ob.name or f"obstacle{k}"
            if isinstance(ob, Polygon):
                for j, (a, b) in enumerate(ob.edges()):
                    out.append((f"{base}.edge{j}", _sample_segment(a, b, spacing_m)))
            elif isinstance(ob, Wall):
                for j, (a, b) in enumerate(ob.centre_segments()):
                    out.append((f"{base}.panel{j}", _sample_segment(a, b, spacing_m)))
            else:
                n = max(8, int(math.ceil(2 * math.pi * ob.radius_m / spacing_m)))
                ang = np.linspace(0, 2 * math.pi, n, endpoint=False)
                c = np.asarray(ob.center_m)
                out.append((base, c + ob.radius_m * np.stack([np.cos(ang), np.sin(ang)], 1)))
        return out


def obstacle_surface_distance_m(ob: Obstacle, pts: np.ndarray) -> np.ndarray:
    if isinstance(ob, Polygon):
        d = np.full(len(pts), np.inf)
        for a, b in ob.edges():
            d = np.minimum(d, _segment_distance(pts, a, b))
        return d
    if isinstance(ob, Wall):
        d = np.full(len(pts), np.inf)
        for a, b in ob.centre_segments():
            d = np.minimum(d, _segment_distance(pts, a, b))
        return np.abs(d - ob.thickness_m / 2)
    c = np.asarray(ob.center_m)
    return np.abs(np.linalg.norm(pts - c, axis=1) - ob.radius_m)


def _segment_distance(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    L2 = float(ab @ ab)
    t = np.clip(((pts - a) @ ab) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(pts))
    proj = a + t[:, None] * ab
    return np.linalg.norm(pts - proj, axis=1)


def _sample_segment(a: np.ndarray, b: np.ndarray, spacing: float) -> np.ndarray:
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / spacing)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a + t * (b - a)


def _signed_area(v: tuple[tuple[float, float], ...]) -> float:
    s = 0.0
    for i in range(len(v)):
        x1, y1 = v[i]
        x2, y2 = v[(i + 1) % len(v)]
        s += x1 * y2 - x2 * y1
    return s / 2


def _segments_cross(p1, p2, p3, p4) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(p3, p4, p1), orient(p3, p4, p2)
    d3, d4 = orient(p1, p2, p3), orient(p1, p2, p4)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


# ---------------------------------------------------------------------- loading


def _point(value: Any, where: str) -> tuple[float, float]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)):
        raise WorldError(f"{where}: expected a point [x, y] in metres, got {value!r}")
    x, y = float(value[0]), float(value[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise WorldError(f"{where}: coordinates must be finite, got {value!r}")
    return x, y


def _points(value: Any, where: str, minimum: int) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, (list, tuple)) or len(value) < minimum:
        raise WorldError(f"{where}: expected a list of at least {minimum} points [x, y]")
    pts = tuple(_point(p, f"{where}[{i}]") for i, p in enumerate(value))
    for i in range(len(pts) - 1):
        if pts[i] == pts[i + 1]:
            raise WorldError(f"{where}[{i + 1}]: repeats the previous point")
    return pts


def _obstacle(entry: Any, where: str) -> Obstacle:
    if not isinstance(entry, dict):
        raise WorldError(f"{where}: expected a mapping with one of polygon, wall, circle")
    kinds = [k for k in ("polygon", "wall", "circle") if k in entry]
    if len(kinds) != 1:
        raise WorldError(f"{where}: needs exactly one of polygon, wall, circle "
                         f"(got keys {', '.join(map(str, entry)) or 'none'})")
    kind = kinds[0]
    allowed = {kind, "name"} | ({"thickness"} if kind == "wall" else set())
    extra = set(entry) - allowed
    if extra:
        raise WorldError(f"{where}: unknown key {sorted(extra)[0]!r} for a {kind} "
                         f"(allowed: {', '.join(sorted(allowed))})")
    name = entry.get("name", "")
    if not isinstance(name, str):
        raise WorldError(f"{where}.name: expected a string, got {name!r}")
    if kind == "polygon":
        pts = _points(entry["polygon"], f"{where}.polygon", 3)
        if pts[0] == pts[-1]:
            pts = pts[:-1]
        if len(pts) < 3:
            raise WorldError(f"{where}.polygon: needs at least 3 distinct vertices")
        area = _signed_area(pts)
        if abs(area) < 1e-9:
            raise WorldError(f"{where}.polygon: has zero area")
        n = len(pts)
        for i in range(n):
            for j in range(i + 2, n):
                if i == 0 and j == n - 1:
                    continue
                if _segments_cross(pts[i], pts[(i + 1) % n], pts[j], pts[(j + 1) % n]):
                    raise WorldError(f"{where}.polygon: edges {i} and {j} cross "
                                     "(the outline must be simple)")
        if area < 0:
            pts = tuple(reversed(pts))
        return Polygon(pts, name)
    if kind == "wall":
        pts = _points(entry["wall"], f"{where}.wall", 2)
        th = entry.get("thickness", DEFAULT_WALL_THICKNESS_M)
        if isinstance(th, bool) or not isinstance(th, (int, float)) or not 0.001 <= th <= 1.0:
            raise WorldError(f"{where}.thickness: {th!r} is out of range [0.001, 1.0] metres")
        return Wall(pts, float(th), name)
    c = entry["circle"]
    if not isinstance(c, dict) or set(c) != {"center", "radius"}:
        raise WorldError(f"{where}.circle: expected {{center: [x, y], radius: r}}, got {c!r}")
    center = _point(c["center"], f"{where}.circle.center")
    r = c["radius"]
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.005 <= r <= 100.0:
        raise WorldError(f"{where}.circle.radius: {r!r} is out of range [0.005, 100] metres")
    return Circle(center, float(r), name)


def world_from_dict(data: Any, source: str = "<world>") -> World:
    try:
        return _world_from_dict(data)
    except WorldError as e:
        raise WorldError(f"{source}: {e}") from None


def _world_from_dict(data: Any) -> World:
    if not isinstance(data, dict):
        raise WorldError("expected a mapping with name, start, obstacles")
    extra = set(data) - {"name", "start", "obstacles"}
    if extra:
        raise WorldError(f"unknown key {sorted(extra)[0]!r} (allowed: name, start, obstacles)")
    name = data.get("name", "world")
    if not isinstance(name, str) or not name:
        raise WorldError(f"name: expected a non-empty string, got {name!r}")
    start = data.get("start", [0.0, 0.0, 0.0])
    if (not isinstance(start, (list, tuple)) or len(start) != 3
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in start)
            or not all(math.isfinite(c) for c in start)):
        raise WorldError(f"start: expected [x_m, y_m, yaw_deg], got {start!r}")
    obstacles = data.get("obstacles", [])
    if obstacles is None:
        obstacles = []
    if not isinstance(obstacles, list):
        raise WorldError("obstacles: expected a list")
    obs = tuple(_obstacle(e, f"obstacles[{i}]") for i, e in enumerate(obstacles))
    return World(name, (float(start[0]), float(start[1])), math.radians(float(start[2])), obs)


def resolve_world_path(name_or_path: str | Path) -> Path:
    """A bundled world by NAME, or a path to a YAML file."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.is_file() or len(p.parts) > 1:
        return p
    return WORLDS_DIR / f"{name_or_path}.yaml"


def bundled_worlds() -> list[str]:
    return sorted(p.stem for p in WORLDS_DIR.glob("*.yaml"))


def load_world(name_or_path: str | Path) -> World:
    p = resolve_world_path(name_or_path)
    if not p.exists():
        raise WorldError(f"{name_or_path}: no such world file (bundled: "
                         f"{', '.join(bundled_worlds())})")
    data = read_yaml(p, "world file", WorldError)
    w = world_from_dict(data, str(p))
    return World(w.name, w.start_xy_m, w.start_yaw_rad, w.obstacles, str(p))

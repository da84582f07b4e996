"""The explore mission in simulation: its bounds from the world when the config leaves them.

On the drone the explore bounds are the operator's (``mission.explore.bounds_*``, inside the
daemon's geofence). A simulated world says where its things are, so ``snamd sim --mission
explore`` and ``snamd demo --mission explore`` take the world's extent (every obstacle and
the start) plus ``margin_m`` as the bounds unless the config sets them: a room's walls then
lie inside the bounds and are found by touch, and an open world is fenced just beyond its
farthest obstacle.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from snamd.config_schema import ExploreConfig, MissionConfig, SnamConfig

from .worlds import Circle, Polygon, Wall, World

MARGIN_M = 0.8     # beyond the farthest thing: room for the vehicle (0.27 m) to pass round it
MAX_TIME_S = 1200.0   # an explore mission's time bound where the config keeps the default
                      # (600 s, one obstacle's): a 6 x 5 m room with 4 obstacles takes ~10 min


def world_extent_m(world: World) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners (x, y) of everything in the world and its start."""
    pts = [np.asarray(world.start_xy_m, float)[None, :]]
    for ob in world.obstacles:
        if isinstance(ob, Circle):
            c = np.asarray(ob.center_m, float)
            pts.append(np.stack([c - ob.radius_m, c + ob.radius_m]))
        elif isinstance(ob, Polygon | Wall):
            pts.append(np.asarray(ob.points_m if isinstance(ob, Wall) else ob.vertices_m,
                                  float).reshape(-1, 2))
    allp = np.vstack(pts)
    return allp.min(axis=0), allp.max(axis=0)


def with_explore(cfg: SnamConfig, world: World, margin_m: float = MARGIN_M) -> SnamConfig:
    """``cfg`` with ``mission.kind: explore``, the world's bounds where the config kept
    the default bounds, and ``MAX_TIME_S`` where it kept the default time bound."""
    ex = cfg.mission.explore
    max_time_s = cfg.mission.max_time_s
    if max_time_s == MissionConfig().max_time_s:
        max_time_s = MAX_TIME_S
    default = ExploreConfig()
    if (ex.bounds_min_enu_m, ex.bounds_max_enu_m) == (default.bounds_min_enu_m,
                                                      default.bounds_max_enu_m):
        lo, hi = world_extent_m(world)
        ex = dataclasses.replace(ex, bounds_min_enu_m=tuple(float(v) for v in lo - margin_m),
                                 bounds_max_enu_m=tuple(float(v) for v in hi + margin_m))
    return dataclasses.replace(cfg, mission=dataclasses.replace(
        cfg.mission, kind="explore", explore=ex, max_time_s=max_time_s))

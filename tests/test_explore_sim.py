"""The explore mission flown in lock-step with the physics (issue 12): a room's walls seen
from inside and one box, both circled to loop closure, the lanes swept, home, ``explored``,
scored against the truth."""

from __future__ import annotations

import numpy as np
import yaml

from sim_bridge.mission import run_sim
from sim_bridge.worlds import world_from_dict
from snamd.config import config_from_dict
from snamd.types import EndReason

ROOM = """
name: test_room
start: [0.0, 0.0, 0.0]
obstacles:
  - name: room
    wall: [[-1.2, -1.5], [2.6, -1.5], [2.6, 1.5], [-1.2, 1.5], [-1.2, -1.5]]
    thickness: 0.05
  - name: box
    polygon: [[0.8, -0.45], [1.5, -0.45], [1.5, 0.25], [0.8, 0.25]]
"""


def test_a_room_is_explored_in_lock_step(tmp_path):
    """Walls seen from inside and one box: both circled, the lanes swept, home, with the
    room's scores from the truth."""
    world = world_from_dict(yaml.safe_load(ROOM))
    cfg = config_from_dict({"mission": {"kind": "explore", "max_time_s": 900.0, "explore": {
        "bounds_min_enu_m": [-2.0, -2.0], "bounds_max_enu_m": [3.0, 2.0]}}})
    res = run_sim(world, cfg, tmp_path, seed=0, write_png=False, record=False)
    assert res.end_reason == EndReason.EXPLORED
    room = res.metrics["room"]
    assert room["obstacles_missed"] == 0
    walls, box = room["walls"], room["obstacles"][0]
    # issue 12's per-obstacle bar (90 %): seeds 0-4 read box coverage 93.3, 100, 100, 97.5
    # and 100 % once the odometry lags as PX4's does (2 ms position, 8 ms velocity)
    assert walls["coverage"] >= 0.85 and box["coverage"] >= 0.90
    for part in (walls, box):
        assert part["precision"] >= 0.98 and part["mean_error_m"] <= 0.005
    assert room["grid_agreement"] >= 0.97
    xy = np.array(res.log.xy)
    assert np.linalg.norm(xy[-1] - xy[0]) <= 0.3                     # home
    assert (tmp_path / "obstacles.json").exists() and (tmp_path / "map.yaml").exists()
    texts = [str(e) for _, e in res.events]
    assert not any("touched mapped ground again" in x for x in texts)


SQUARE_ROOM = """
name: square_room
start: [0.0, 0.0, 20.0]
obstacles:
  - name: room
    wall: [[-1.3, -1.1], [1.4, -1.1], [1.4, 1.2], [-1.3, 1.2], [-1.3, -1.1]]
    thickness: 0.05
"""


def test_a_rooms_corners_are_turned_without_a_recovery(tmp_path):
    """A room's walls from inside, continuous normal (the explore mission's): each of its
    four concave corners is turned in contact, the held normal swinging from one wall to
    the next while the vehicle stands wedged, which is progress, not a stall (every corner
    of the generated rooms once ran out ``stuck_time_s`` and spent a recovery)."""
    world = world_from_dict(yaml.safe_load(SQUARE_ROOM))
    cfg = config_from_dict({"control": {"normal_mode": "continuous"},
                            "mission": {"max_time_s": 300.0}})
    res = run_sim(world, cfg, tmp_path, seed=0, write_png=False, record=False)
    texts = [str(e) for _, e in res.events]
    assert res.end_reason == EndReason.LOOP_CLOSED, texts[-5:]
    assert not any("RECOVER" in x for x in texts), [x for x in texts if "RECOVER" in x]
    assert res.metrics["map"]["coverage"] >= 0.85

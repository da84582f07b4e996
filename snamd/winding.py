"""How far the vehicle's path along the walls has turned since the first contact.

Going once round a closed outline turns the direction of travel by a full turn: -360 deg
round an obstacle (kept on the right, clockwise), +360 deg round a room from inside. A
vehicle back at its first contact point having turned far less did not go round anything:
it came back by another way. Room-0000 of the generated suite: the first touch in a 72 deg
V corner, a failed pivot, two recoveries, then up the V's other wall to the first contact
point: a "loop" closed after 2.9 m with 17 % of the room mapped. Loop closure therefore
also asks for ``loop_min_turn_deg`` of it (snamd/config_schema.py MissionConfig).

What is measured is the direction the vehicle's centre actually moves (pure; the state
machine feeds it once a tick), not lambda: in axis mode lambda jumps by 90 deg at every
concave corner whatever its angle, and at a convex vertex touched head-on (both faces
pressed) it jumps by 90 deg with the vehicle going nowhere; over a generated triangle two
such jumps and a recovery left a lambda count of 25 deg at a true loop's closure. So:

* a step is taken each time the centre has moved ``STEP_M`` in contact (Tactile Traversal
  or Turning), and only forward (within 90 deg of lambda: a bounce back off a wall is not
  a turn of the path), its turn from the last step by the shortest way;
* a turn counts once the wall is held again after it: a Tactile Turning that finds no face
  (turned without contact, Recover) swung the vehicle round in free air, not round the
  outline;
* across a stretch out of contact (Recover, Exploration back to the wall) the step from
  the last direction held to the next, the shortest way: a recovery comes back to the wall
  it left, going the same way.
"""

from __future__ import annotations

import math

import numpy as np

from .frames import angle_diff


class PathWinding:
    """The signed turn of the vehicle's path in contact (radians, CCW positive)."""

    STEP_M = 0.03

    def __init__(self) -> None:
        self.total_rad = 0.0
        self._pending_rad = 0.0
        self._anchor: np.ndarray | None = None     # where the current step began
        self._heading: float | None = None         # the last step's, while continuous
        self._held_heading: float | None = None    # the last step's while a wall was held

    def reset(self) -> None:
        self.__init__()

    def update(self, pos_xy_m: np.ndarray, lam_w: np.ndarray | None, holding: bool,
               turning: bool) -> None:
        """One tick: the vehicle's position (world), lambda (world unit vector, None
        without one), whether a wall is held (Traversal) or it turns round one (Turning)."""
        if lam_w is None or not (holding or turning):
            self._pending_rad = 0.0      # a turn that found no face: free air
            self._heading = None
            self._anchor = None
            return
        pos = np.asarray(pos_xy_m, float)[:2]
        if self._anchor is None:
            self._anchor = pos.copy()
            return
        step = pos - self._anchor
        if float(np.linalg.norm(step)) < self.STEP_M:
            return
        self._anchor = pos.copy()
        if float(step @ lam_w) <= 0.0:  # backwards: a bounce, not the path turning
            return
        heading = math.atan2(step[1], step[0])
        ref = self._heading if self._heading is not None else self._held_heading
        if ref is not None:
            self._pending_rad += float(angle_diff(heading, ref))
        self._heading = heading
        if holding:
            self.total_rad += self._pending_rad
            self._pending_rad = 0.0
            self._held_heading = heading

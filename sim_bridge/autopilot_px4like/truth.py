"""Ground truth of a sim-autopilot run: first contacts, contact time, the true trajectory.

Files (in ``truth_dir``, rewritten every second of wall time by the process and at the end):

* ``truth.json``: ``{"version": 1, "world", "speed", "seed", "ground_z_ned_m",
  "sim_time_s", "wall_time_s", "real_time_factor", "offboard_start_sim_s" (first entry
  into OFFBOARD = the mission start, null before), "offboard_entries_sim_s" (all
  entries, at most 20), "first_contact_sim_s" (first true contact at or after the
  mission start), "first_contact_s" (the same relative to the mission start),
  "first_contact_any_sim_s" (also before it), "contact_time_s" (total sim time in
  contact), "mode", "armed", "lag_resets", "complete" (true once the run has ended
  cleanly)}``.
* ``truth_trajectory.csv``: ``t_s,x_m,y_m,yaw_rad,height_m,in_contact`` at 20 Hz sim
  time; ``t_s`` is sim time since start (subtract ``offboard_start_sim_s`` for mission
  time), x/y/yaw the TRUE pose in the world (ENU) frame, in_contact 1 when any true
  contact happened since the previous row (so short touches are not lost), else 0.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from ..physics import TrueState

log = logging.getLogger("sim_bridge.mavlink_autopilot")

TRAJ_PERIOD_S = 0.05


class GroundTruth:
    """Contacts and the true trajectory, step by step; ``truth_dir`` None keeps no files."""

    def __init__(self, truth_dir: str | None, dt_s: float):
        self.dt_s = dt_s
        self.first_contact_sim_s: float | None = None
        self.first_contact_any_sim_s: float | None = None
        self.contact_time_s = 0.0
        self._next_traj_t = 0.0
        self._contact_in_row = False
        self._rows: list[str] = []
        self.dir: Path | None = None
        self._traj_file = None
        self._warned = False
        if truth_dir:
            self.dir = Path(truth_dir)
            self.dir.mkdir(parents=True, exist_ok=True)
            self._traj_file = open(self.dir / "truth_trajectory.csv", "w",  # noqa: SIM115
                                   encoding="utf-8")
            self._traj_file.write("t_s,x_m,y_m,yaw_rad,height_m,in_contact\n")

    def observe(self, s: TrueState, height_m: float, mission_started: bool) -> None:
        """The state one physics step started from (``height_m``: the height model's)."""
        t = s.t_s
        in_contact = bool(s.contacts)
        self._contact_in_row |= in_contact
        if in_contact:
            self.contact_time_s += self.dt_s
            if self.first_contact_any_sim_s is None:
                self.first_contact_any_sim_s = t
            if self.first_contact_sim_s is None and mission_started:
                self.first_contact_sim_s = t
        if t + 1e-9 >= self._next_traj_t:
            self._next_traj_t = t + TRAJ_PERIOD_S
            self._row(s, height_m)

    def last_row(self, s: TrueState, height_m: float) -> None:
        """At the end: the last partial row."""
        if s.t_s > self._next_traj_t - TRAJ_PERIOD_S + 1e-9:
            self._row(s, height_m)

    def _row(self, s: TrueState, height_m: float) -> None:
        if self._traj_file is not None:
            self._rows.append(
                f"{s.t_s:.3f},{s.pos_xy_m[0]:.4f},{s.pos_xy_m[1]:.4f},{s.yaw_rad:.4f},"
                f"{height_m:.3f},{int(self._contact_in_row)}\n")
        self._contact_in_row = False

    def contact_fields(self, offboard_start_sim_s: float | None) -> dict[str, Any]:
        """truth.json's contact figures (the mission starts at ``offboard_start_sim_s``)."""
        first, start = self.first_contact_sim_s, offboard_start_sim_s
        return {"first_contact_sim_s": first,
                "first_contact_s": None if first is None or start is None else first - start,
                "first_contact_any_sim_s": self.first_contact_any_sim_s,
                "contact_time_s": round(self.contact_time_s, 4)}

    def write(self, doc: dict[str, Any]) -> None:
        """Flush the trajectory rows and rewrite truth.json with ``doc``."""
        if self.dir is None:
            return
        try:
            if self._traj_file is not None and not self._traj_file.closed and self._rows:
                self._traj_file.write("".join(self._rows))
                self._rows.clear()
                self._traj_file.flush()
            tmp = self.dir / "truth.json.tmp"
            tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
            os.replace(tmp, self.dir / "truth.json")
        except OSError as e:
            if not self._warned:
                self._warned = True
                log.warning("cannot write truth files in %s: %s", self.dir, e)

    def close(self) -> None:
        if self._traj_file is not None:
            self._traj_file.close()

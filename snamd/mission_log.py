"""The files every mission leaves behind (sim, demo, real flight, replay), in one folder:

* ``map.ply`` - streamed by snamd.map_writer.PlyMapWriter;
* ``trajectory.csv`` - one row per control tick, header first, streamed and flushed;
* ``metrics.json`` - written at the end;
* ``map.png`` - top view, written at the end (needs the ``viz`` extra).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .types import StepOutput

TRAJECTORY_COLUMNS = (
    "t_s", "x_m", "y_m", "z_m", "yaw_rad", "state", "state_name",
    "f_est_x_body_n", "f_est_y_body_n", "f_filt_x_body_n", "f_filt_y_body_n",
    "f_true_x_body_n", "f_true_y_body_n",
    "sp_x_m", "sp_y_m", "sp_yaw_rad", "contact_normal", "move_dir", "new_points",
)


def _axis_name(v: tuple[float, float] | None) -> str:
    if v is None:
        return ""
    x, y = v
    return ("+X" if x > 0 else "-X") if abs(x) > abs(y) else ("+Y" if y > 0 else "-Y")


class TrajectoryLog:
    """Streams trajectory rows to CSV; keeps x, y, state in memory for the plot."""

    def __init__(self, path: Path, flush_interval_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self._f = self.path.open("w", newline="")
        self._w = csv.writer(self._f)
        self._w.writerow(TRAJECTORY_COLUMNS)
        self._clock = clock
        self._interval = flush_interval_s
        self._last_flush = clock()
        self.t: list[float] = []
        self.xy: list[tuple[float, float]] = []
        self.state: list[int] = []

    def add(self, t_s: float, pos_enu_m, yaw_rad: float, out: StepOutput,
            f_true_body_n: tuple[float, float] | None = None) -> None:
        w = out.wrench
        sp = out.setpoint
        ft = f_true_body_n if f_true_body_n is not None else (math.nan, math.nan)
        self._w.writerow((
            f"{t_s:.3f}", f"{pos_enu_m[0]:.5f}", f"{pos_enu_m[1]:.5f}", f"{pos_enu_m[2]:.4f}",
            f"{yaw_rad:.5f}", int(out.state), out.state.name,
            f"{w.f_body_n[0]:.4f}", f"{w.f_body_n[1]:.4f}",
            f"{w.f_filtered_body_n[0]:.4f}", f"{w.f_filtered_body_n[1]:.4f}",
            f"{ft[0]:.4f}", f"{ft[1]:.4f}",
            f"{sp.pos_enu_m[0]:.5f}" if sp else "", f"{sp.pos_enu_m[1]:.5f}" if sp else "",
            f"{sp.yaw_rad:.5f}" if sp else "",
            _axis_name(out.contact_normal_body), _axis_name(out.move_dir_body),
            len(out.new_map_points),
        ))
        self.t.append(t_s)
        self.xy.append((float(pos_enu_m[0]), float(pos_enu_m[1])))
        self.state.append(int(out.state))
        now = self._clock()
        if now - self._last_flush >= self._interval:
            self._f.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()


def write_metrics(path: Path, metrics: dict[str, Any]) -> None:
    tmp = Path(path).with_suffix(".json.tmp")
    tmp.write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


def write_plot(path: Path, log: TrajectoryLog, map_points: np.ndarray, world=None,
               title: str = "") -> Path | None:
    """map.png; returns None (and says why) when matplotlib is not installed."""
    try:
        from .plots import plot_mission
    except ImportError:  # pragma: no cover - viz extra missing
        return None
    try:
        return plot_mission(path, map_points_xyz=map_points, traj_t_s=np.asarray(log.t),
                            traj_xy_m=np.asarray(log.xy).reshape(-1, 2),
                            traj_state=np.asarray(log.state, int), world=world, title=title)
    except ImportError:  # pragma: no cover
        return None


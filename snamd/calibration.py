"""Arm neutral-angle calibration (pure): the rest angle of each arm, measured on the ground.

The springs' rest angles differ from the CAD's by assembly tolerance and IMU mounting, so
they are measured, not assumed: the mean of each arm's angle over a still period. The
calibration is refused when an arm moves (its spread is too large: the vehicle is being
handled, or something touches a guard) or has too few samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class CalibrationError(ValueError):
    """One line: which arm, and why."""


def neutral_from_samples(samples_rad: Sequence[Sequence[float | None]], *,
                         max_std_deg: float = 0.6, min_samples: int = 20,
                         max_abs_deg: float = 30.0) -> tuple[float, ...]:
    """Per-arm mean (degrees) of a still period's arm angles (radians, None = missing)."""
    arr = np.array([[np.nan if v is None else v for v in row] for row in samples_rad], float)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise CalibrationError("calibration: no arm samples")
    out = []
    for i in range(arr.shape[1]):
        col = arr[:, i]
        col = col[np.isfinite(col)]
        if len(col) < min_samples:
            raise CalibrationError(f"arm {i}: only {len(col)} valid samples "
                                   f"(need {min_samples}); is its IMU alive?")
        std = math.degrees(float(np.std(col)))
        if std > max_std_deg:
            raise CalibrationError(f"arm {i}: moving during calibration (std {std:.2f} deg > "
                                   f"{max_std_deg:g} deg); keep the vehicle still")
        mean = math.degrees(float(np.mean(col)))
        if abs(mean) > max_abs_deg:
            raise CalibrationError(f"arm {i}: rest angle {mean:.1f} deg is beyond the "
                                   f"mechanical range +-{max_abs_deg:g} deg")
        out.append(mean)
    return tuple(out)

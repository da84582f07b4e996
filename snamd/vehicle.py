"""Vehicle geometry in the body frame (x forward, y left, z up), shared by core and sim.

An arm i is a lever from its hinge ``h_i = r_h * u(az_i)`` to its guard centre
``c_i = h_i + L * u(az_i + theta_i)``, where ``u(a) = (cos a, sin a)``, ``az_i`` is the arm's
azimuth and ``theta_i`` its bend, positive counter-clockwise seen from above.

Physics used by the wrench estimator and the contact mapper: the guard is a circle, so a
frictionless contact force on it acts along a line through its centre. The moment about
the hinge is then ``(c_i - h_i) x F = L * (t_i . F)`` with ``t_i = u(az_i + theta_i + 90 deg)``
the arm's tangent: the spring measures exactly the tangential component of the guard's
force, ``t_i . F = k * theta_i / L`` (in equilibrium the spring's restoring moment
``-k theta`` balances the contact moment: a force pushing the guard counter-clockwise,
``t . F > 0``, bends it by ``theta > 0``).
"""

from __future__ import annotations

import math

import numpy as np

from .config_schema import VehicleConfig


def unit(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


class VehicleGeometry:
    """Precomputed geometry of one vehicle description."""

    def __init__(self, cfg: VehicleConfig):
        self.cfg = cfg
        self.n_arms = len(cfg.arm_azimuth_deg)
        self.az_rad = np.radians(np.asarray(cfg.arm_azimuth_deg, dtype=float))
        self.hinge_body_m = np.stack([cfg.arm_hinge_radius_m * unit(a) for a in self.az_rad])
        self.lever_m = cfg.arm_lever_m
        self.guard_radius_m = cfg.guard_radius_m
        self.stiffness_nm_rad = cfg.arm_stiffness_nm_rad
        self.range_rad = math.radians(cfg.arm_range_deg)
        self.neutral_rad = np.radians(np.asarray(cfg.arm_neutral_deg, dtype=float))
        a = self.az_rad
        self._rest_centres = self.hinge_body_m + self.lever_m * np.stack(
            [np.cos(a), np.sin(a)], axis=1)

    def arm_period_s(self) -> float:
        """The undamped natural period of an arm on its spring, the guard's mass at the
        lever's end: ``2 pi sqrt(m L^2 / k)`` (XPLORER: 0.23 s). An arm set swinging by the
        body (a yaw snap) rings at about this period."""
        inertia = self.cfg.arm_guard_mass_kg * self.lever_m ** 2
        return 2.0 * math.pi * math.sqrt(inertia / self.stiffness_nm_rad)

    def guard_centres_body_m(self, bend_rad: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) guard centres for the given bends (zeros when None)."""
        if bend_rad is None:
            return self._rest_centres.copy()
        a = self.az_rad + np.nan_to_num(bend_rad)
        out = np.empty((self.n_arms, 2))
        out[:, 0] = np.cos(a)
        out[:, 1] = np.sin(a)
        return self.hinge_body_m + self.lever_m * out

    def arm_tangents_body(self, bend_rad: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) unit tangents t_i (direction a positive moment pushes the guard)."""
        b = np.zeros(self.n_arms) if bend_rad is None else np.nan_to_num(bend_rad)
        a = self.az_rad + b + math.pi / 2
        return np.stack([np.cos(a), np.sin(a)], axis=1)

    def half_extent_m(self) -> float:
        """Largest |x| or |y| reached by a guard rim at rest (0.215 m for XPLORER)."""
        c = self.guard_centres_body_m()
        return float(np.max(np.abs(c)) + self.guard_radius_m)

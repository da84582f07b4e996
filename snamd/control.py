"""Admittances (thesis eqs 3.7 and 3.9) and the frontier bound (eq 3.11).

Both admittances are the same linear second-order system m x'' + d x' + k x = u. It is
integrated with the exact zero-order-hold discretisation, s[n+1] = Phi s[n] + Gamma u[n]
with s = (x, x'), Phi = e^(A dt) and Gamma = int_0^dt e^(A tau) B dtau, so its samples
are those of the continuous system driven by a piecewise-constant input, whatever the
step size or damping (an Euler step would add damping and go unstable for stiff gains).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .config_schema import ControlConfig
from .frames import TWO_PI, angle_diff, body_to_world, world_to_body, wrap_2pi

_TAYLOR_ORDER = 18   # on ||X|| <= 1/2 the remainder is < 0.5^19 / 19! ~ 2e-23
_CACHE_MAX = 16      # distinct step sizes kept; jittery dt just recomputes


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small matrices).

    Deterministic and dependency-free; relative accuracy ~1e-14 for the 3x3 augmented
    systems used here.
    """
    norm = float(np.max(np.sum(np.abs(m), axis=1)))
    s = 0
    if norm > 0.5:
        s = max(0, math.frexp(norm / 0.5)[1])  # norm / 2^s <= 0.5
    x = m / (2.0**s)
    n = m.shape[0]
    term = np.eye(n)
    out = np.eye(n)
    for j in range(1, _TAYLOR_ORDER + 1):
        term = term @ x / j
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def _finite(name: str, v: float) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return v


class SecondOrderAdmittance:
    """m x'' + d x' + k x = u, integrated exactly for zero-order-hold input.

    Any damping ratio is fine, and k = 0 (a mass-damper, or a free mass with d = 0 too)
    is handled because Phi and Gamma come from one exponential of the augmented matrix
    [[A, B], [0, 0]] dt rather than from A^-1.
    """

    def __init__(self, m: float, d: float, k: float):
        m, d, k = _finite("m", m), _finite("d", d), _finite("k", k)
        if m <= 0.0 or d < 0.0 or k < 0.0:
            raise ValueError(f"need m > 0, d >= 0, k >= 0; got m={m}, d={d}, k={k}")
        self.m, self.d, self.k = m, d, k
        self._aug = np.array([[0.0, 1.0, 0.0], [-k / m, -d / m, 1.0 / m], [0.0, 0.0, 0.0]])
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._s = np.zeros(2)

    def discretization(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(Phi 2x2, Gamma 2) for step ``dt_s``; cached, so a fixed rate costs one expm."""
        hit = self._cache.get(dt_s)
        if hit is None:
            e = _expm(self._aug * dt_s)
            hit = (e[:2, :2].copy(), e[:2, 2].copy())
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            self._cache[dt_s] = hit
        return hit

    def step(self, u: float, dt_s: float) -> float:
        """Advance by ``dt_s`` with ``u`` held constant; return the new x.

        dt = 0 leaves the state unchanged; negative or non-finite values raise (before
        any state changes), so a bad sample cannot poison the integrator.
        """
        u = _finite("u", u)
        dt_s = _finite("dt_s", dt_s)
        if dt_s < 0.0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s!r}")
        if dt_s > 0.0:
            phi, gamma = self.discretization(dt_s)
            self._s = phi @ self._s + gamma * u
        return float(self._s[0])

    @property
    def x(self) -> float:
        return float(self._s[0])

    @property
    def x_dot(self) -> float:
        return float(self._s[1])

    def reset(self, x: float = 0.0, x_dot: float = 0.0) -> None:
        self._s = np.array([_finite("x", x), _finite("x_dot", x_dot)])


class YawAdmittance:
    """Eq 3.7, M psi_d'' + D psi_d' + K psi_d = psi, with K = 1, M = 1/wn^2, D = 2 zeta/wn.

    The desired yaw follows the measured one through a spring-damper, so an external yaw
    torque (a wall touching one guard) turns the vehicle instead of fighting it: this is
    how it comes to rest in two-point contact. wn = 10 rad/s, zeta = 1 is the thesis'
    critically damped setting.

    Measured yaw arrives wrapped; it is unwrapped continuously (integer turns are counted
    from the shortest step between samples), and the filter runs on the unwrapped angle,
    so crossing 0/2pi never makes it spin the long way round. Before ``reset`` (or when
    constructed without ``yaw_rad``) the first ``step`` starts at rest on its measurement.
    """

    def __init__(self, wn_rad_s: float, zeta: float, yaw_rad: float | None = None):
        wn, zeta = _finite("wn_rad_s", wn_rad_s), _finite("zeta", zeta)
        if wn <= 0.0 or zeta < 0.0:
            raise ValueError(f"need wn > 0 and zeta >= 0; got wn={wn}, zeta={zeta}")
        self.wn_rad_s, self.zeta = wn, zeta
        self._adm = SecondOrderAdmittance(1.0 / wn**2, 2.0 * zeta / wn, 1.0)
        self._turns = 0
        self._meas_unwrapped = 0.0
        self._initialised = False
        if yaw_rad is not None:
            self.reset(yaw_rad)

    def reset(self, yaw_rad: float) -> None:
        """Start at rest with desired = measured = ``yaw_rad``."""
        y = wrap_2pi(_finite("yaw_rad", yaw_rad))
        self._turns = 0
        self._meas_unwrapped = y
        self._adm.reset(y, 0.0)
        self._initialised = True

    def _unwrap(self, yaw_meas_rad: float) -> float:
        y = wrap_2pi(yaw_meas_rad)
        turns = self._turns
        cand = y + turns * TWO_PI
        jump = round((cand - self._meas_unwrapped) / TWO_PI)  # nonzero when crossing 0/2pi
        turns -= jump
        self._turns = turns
        return y + turns * TWO_PI

    def step(self, yaw_meas_rad: float, dt_s: float) -> float:
        """Advance with the measured yaw held over ``dt_s``; return psi_d in [0, 2pi)."""
        yaw_meas_rad = _finite("yaw_meas_rad", yaw_meas_rad)
        _finite("dt_s", dt_s)
        if dt_s < 0.0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s!r}")
        if not self._initialised:
            self.reset(yaw_meas_rad)
        self._meas_unwrapped = self._unwrap(yaw_meas_rad)
        return wrap_2pi(self._adm.step(self._meas_unwrapped, dt_s))

    def offset(self, delta_rad: float) -> None:
        """Shift psi_d by ``delta_rad`` (velocity kept): Tactile Turning's psi_dot_c dt."""
        delta_rad = _finite("delta_rad", delta_rad)
        if not self._initialised:
            raise RuntimeError("YawAdmittance.offset before reset or the first step")
        self._adm.reset(self._adm.x + delta_rad, self._adm.x_dot)

    @property
    def value(self) -> float:
        """psi_d in [0, 2pi)."""
        return wrap_2pi(self._adm.x)

    @property
    def value_unwrapped(self) -> float:
        """psi_d on the continuous branch started at the last reset (may leave [0, 2pi))."""
        return self._adm.x

    @property
    def rate_rad_s(self) -> float:
        return self._adm.x_dot

    @property
    def error_rad(self) -> float:
        """Measured minus desired yaw, wrapped: how far the vehicle is being turned."""
        return angle_diff(self._meas_unwrapped, self._adm.x)


class ContactAdmittance:
    """Eq 3.9, M x'' + D x' + K x = f_des - f: the setpoint offset that holds f_des.

    Sign convention: ``f`` is the measured contact force magnitude along the contact
    normal, positive when the obstacle pushes the vehicle away; ``x`` is the setpoint
    offset along that normal, positive INTO the obstacle. Too little force (f < f_des)
    drives x further in, too much backs it out; at rest x = (f_des - f)/K.

    x is clamped to [-max_offset_m, max_offset_m]. At a limit the velocity component
    pointing past it is zeroed, so the state never winds up beyond the clamp and leaves
    it as soon as the force error reverses. With K = 0 the offset integrates the force
    error and the clamp is what bounds it.
    """

    def __init__(self, m: float, d: float, k: float, max_offset_m: float):
        self._adm = SecondOrderAdmittance(m, d, k)
        lim = _finite("max_offset_m", max_offset_m)
        if lim < 0.0:
            raise ValueError(f"max_offset_m must be >= 0, got {lim!r}")
        self.max_offset_m = lim
        self.clamped = False

    def step(self, f_des_n: float, f_meas_n: float, dt_s: float) -> float:
        """Advance by ``dt_s``; return the offset into the obstacle (m), clamped."""
        u = _finite("f_des_n", f_des_n) - _finite("f_meas_n", f_meas_n)
        x = self._adm.step(u, dt_s)
        v = self._adm.x_dot
        lim = self.max_offset_m
        self.clamped = False
        if x > lim:
            self._adm.reset(lim, min(v, 0.0))
            self.clamped = True
        elif x < -lim:
            self._adm.reset(-lim, max(v, 0.0))
            self.clamped = True
        return self._adm.x

    def reset(self, offset_m: float = 0.0) -> None:
        """At rest at ``offset_m`` (clamped): on entering or leaving contact, the caller
        passes the offset the previous setpoint already had, so the setpoint does not jump
        (bumpless transfer)."""
        lim = self.max_offset_m
        self._adm.reset(min(max(_finite("offset_m", offset_m), -lim), lim), 0.0)
        self.clamped = False

    @property
    def offset_m(self) -> float:
        return self._adm.x

    @property
    def velocity_m_s(self) -> float:
        return self._adm.x_dot


def frontier_bound(
    sp_xy: Sequence[float] | np.ndarray,
    pos_xy: Sequence[float] | np.ndarray,
    d_step_m: float,
    yaw_rad: float | None = None,
) -> np.ndarray:
    """Eq 3.11: keep a setpoint within +-d_step of the current position on each axis.

    With ``yaw_rad`` the box is aligned with the body axes (the thesis generates
    setpoints in the body frame), else with the world axes. A setpoint already inside is
    returned unchanged (bit for bit, no rotation round trip).
    """
    sp = np.asarray(sp_xy, dtype=float).reshape(2)
    pos = np.asarray(pos_xy, dtype=float).reshape(2)
    d = _finite("d_step_m", d_step_m)
    if d < 0.0:
        raise ValueError(f"d_step_m must be >= 0, got {d!r}")
    off = sp - pos
    if yaw_rad is None:
        if np.all(np.abs(off) <= d):
            return sp.copy()
        return pos + np.clip(off, -d, d)
    off_b = world_to_body(off, yaw_rad)
    if np.all(np.abs(off_b) <= d):
        return sp.copy()
    return pos + body_to_world(np.clip(off_b, -d, d), yaw_rad)


def yaw_admittance_from_config(cfg: ControlConfig) -> YawAdmittance:
    """Eq 3.7 with the configured natural frequency and damping (not yet reset)."""
    return YawAdmittance(cfg.yaw_adm_wn_rad_s, cfg.yaw_adm_zeta)


def contact_admittance_from_config(cfg: ControlConfig) -> ContactAdmittance:
    """Eq 3.9 with the configured M, D, K and clamp."""
    return ContactAdmittance(cfg.contact_adm_m, cfg.contact_adm_d, cfg.contact_adm_k,
                             cfg.contact_adm_max_m)

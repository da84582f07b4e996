"""Signal conditioning of the thesis (section 3.1.1): eq 3.4 and eq 3.6, literally.

All filters share one interface: ``update(x) -> np.ndarray`` of shape ``(dim,)`` (a
scalar is accepted when ``dim == 1``), ``update_scalar(x) -> float`` for ``dim == 1``,
``reset()`` and ``value``. They hold no clock: one call is one sample, so a filter
defined in samples (eq 3.4's N = 50 at 50 Hz) keeps its meaning only at its design rate.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .config_schema import FilterConfig


class _Filter:
    """Shape handling shared by the filters."""

    dim: int

    def _input(self, x: Any) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.size != self.dim:
            raise ValueError(f"expected {self.dim} value(s), got shape {a.shape}")
        return a.reshape(self.dim)

    def update(self, x: Any) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def update_scalar(self, x: float) -> float:
        """``update`` for a 1-D signal (e.g. the yaw rate), returning a float."""
        if self.dim != 1:
            raise ValueError(f"update_scalar needs dim == 1, this filter has dim {self.dim}")
        return float(self.update(x)[0])


def _check_dim(dim: int) -> int:
    if int(dim) != dim or dim < 1:
        raise ValueError(f"dim must be a positive integer, got {dim!r}")
    return int(dim)


class MovingAverage(_Filter):
    """Eq 3.4: y[n] = (1/N) (x[n] + x[n-1] + ... + x[n-N+1]), FIFO of the last N samples.

    The FIFO starts full of zeros, i.e. x[k < 0] = 0 as the literal equation says: the
    first N-1 outputs ramp up from zero, and a unit step first reads exactly 1 on its
    N-th sample. This is the 1-second lag (N = 50 at 50 Hz) the thesis profile accepts.

    Each output is ``math.fsum`` of the window (the correctly rounded sum) divided by N,
    so it depends only on the window's contents: no running sum to drift, no dependence
    on where the ring buffer's head happens to be.
    """

    def __init__(self, n: int, dim: int = 1):
        if int(n) != n or n < 1:
            raise ValueError(f"moving-average window must be a positive integer, got {n!r}")
        self.n = int(n)
        self.dim = _check_dim(dim)
        self._buf = np.zeros((self.dim, self.n))  # one contiguous row per component
        self._head = 0
        self._y = np.zeros(self.dim)

    def update(self, x: Any) -> np.ndarray:
        self._buf[:, self._head] = self._input(x)
        self._head = (self._head + 1) % self.n
        self._y = np.array([math.fsum(row) for row in self._buf.tolist()]) / self.n
        return self._y.copy()

    def reset(self) -> None:
        """Back to the all-zero buffer (x[k < 0] = 0)."""
        self._buf[:] = 0.0
        self._head = 0
        self._y = np.zeros(self.dim)

    @property
    def value(self) -> np.ndarray:
        """Last output (zeros before the first sample)."""
        return self._y.copy()


class LowPass(_Filter):
    """Eq 3.6: y(n) = a y(n-1) + (1 - a) x(n), with y(-1) = ``initial`` (0 by default).

    From y(-1) = 0 the unit-step response is 1 - a^(n+1). ``a`` is the pole, not a time
    constant: the thesis' a = 0.1 weights the new sample by 0.9, a light smoothing
    (time constant -1/ln(a) = 0.43 samples).

    The thesis' transfer function, eq 3.5, H(z) = (1 - z^-1) / (1 + a (1 - z^-1)), has a
    zero at DC (a high-pass) and is not the z-transform of eq 3.6, which is
    (1 - a) / (1 - a z^-1). Eq 3.6 is what is implemented.
    """

    def __init__(self, a: float, dim: int = 1, initial: Any = None):
        a = float(a)
        if not 0.0 <= a < 1.0:
            raise ValueError(f"low-pass pole a must be in [0, 1), got {a!r}")
        self.a = a
        self.dim = _check_dim(dim)
        self._y = np.zeros(self.dim)
        self.reset(0.0 if initial is None else initial)

    def update(self, x: Any) -> np.ndarray:
        self._y = self.a * self._y + (1.0 - self.a) * self._input(x)
        return self._y.copy()

    def reset(self, value: Any = 0.0) -> None:
        """Set y(n-1), the state the next sample is blended with (scalar broadcasts)."""
        v = np.asarray(value, dtype=float)
        if v.size == 1:
            self._y = np.full(self.dim, float(v.reshape(-1)[0]))
        else:
            self._y = self._input(v).copy()

    @property
    def value(self) -> np.ndarray:
        """Current state y(n-1)."""
        return self._y.copy()


class Passthrough(_Filter):
    """Identity with the filter interface (the snamd profile feeds the fused wrench raw)."""

    def __init__(self, dim: int = 1):
        self.dim = _check_dim(dim)
        self._y = np.zeros(self.dim)

    def update(self, x: Any) -> np.ndarray:
        self._y = self._input(x).copy()
        return self._y.copy()

    def reset(self) -> None:
        self._y = np.zeros(self.dim)

    @property
    def value(self) -> np.ndarray:
        return self._y.copy()


def make_wrench_filter(cfg: FilterConfig) -> MovingAverage | Passthrough:
    """The planar-force filter the profile asks for (eq 3.4 or none)."""
    if cfg.wrench_filter == "moving_average":
        return MovingAverage(int(cfg.moving_average_n), 2)
    return Passthrough(2)


def make_yaw_rate_filter(cfg: FilterConfig) -> LowPass:
    """Eq 3.6 on the yaw rate, starting from y(-1) = 0."""
    return LowPass(cfg.yaw_rate_lowpass_a)

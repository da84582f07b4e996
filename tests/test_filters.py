"""Filters: eq 3.4 moving average and eq 3.6 low-pass, exactly as written."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from snamd.config import FilterConfig, config_from_dict
from snamd.filters import (
    LowPass,
    MovingAverage,
    Passthrough,
    make_wrench_filter,
    make_yaw_rate_filter,
)

# --------------------------------------------------------------------------- eq 3.4


def eq34(x: list[float], n: int, big_n: int = 50) -> float:
    """The literal equation with x[k < 0] = 0."""
    return sum(x[k] if k >= 0 else 0.0 for k in range(n - big_n + 1, n + 1)) / big_n


def test_moving_average_known_sequence_including_zero_filled_start():
    x = [float(i + 1) for i in range(120)]  # integers: all sums are exact in float
    f = MovingAverage(50, 1)
    for n, xn in enumerate(x):
        y = f.update(xn)
        assert y.shape == (1,)
        assert y[0] == eq34(x, n)
        if n < 49:  # buffer still partly zeros: (1 + ... + (n+1)) / 50
            assert y[0] == (n + 1) * (n + 2) / 2 / 50


def test_moving_average_step_reaches_one_after_exactly_50_samples():
    f = MovingAverage(50, 2)
    outs = [f.update([1.0, -2.0]) for _ in range(60)]
    for n, y in enumerate(outs[:49]):
        assert y[0] == pytest.approx((n + 1) / 50, abs=1e-15)
        assert y[0] < 1.0
    assert outs[48][0] == 49 / 50
    assert outs[49][0] == 1.0 and outs[49][1] == -2.0  # the 50th sample
    assert all(y[0] == 1.0 and y[1] == -2.0 for y in outs[49:])


def test_moving_average_is_exact_over_1e5_samples():
    rng = np.random.default_rng(7)
    n = 50
    f = MovingAverage(n, 2)
    window = collections.deque([np.zeros(2)] * n, maxlen=n)
    xs = 1e6 + rng.standard_normal((100_000, 2)) * np.array([1.0, 1e5])
    for x in xs:
        window.append(x)
        y = f.update(x)
        assert y[0] == math.fsum(w[0] for w in window) / n
        assert y[1] == math.fsum(w[1] for w in window) / n
    # no memory of what left the window: a running sum would keep its rounding residue
    for _ in range(n):
        y = f.update([0.0, 0.0])
    assert y[0] == 0.0 and y[1] == 0.0


def test_moving_average_forgets_huge_values():
    f = MovingAverage(3, 1)
    for x in (1e16, 1.0, -1e16):
        f.update(x)
    assert f.value[0] == pytest.approx(1.0 / 3.0, abs=1e-16)  # a naive sum gives 0
    for x in (0.5, 0.5, 0.5):
        y = f.update(x)
    assert y[0] == 0.5


def test_moving_average_reset_and_shapes():
    f = MovingAverage(4, 2)
    f.update([4.0, 8.0])
    np.testing.assert_array_equal(f.value, [1.0, 2.0])
    f.reset()
    np.testing.assert_array_equal(f.value, [0.0, 0.0])
    np.testing.assert_array_equal(f.update(np.array([4.0, 4.0])), [1.0, 1.0])
    with pytest.raises(ValueError):
        f.update([1.0])
    with pytest.raises(ValueError):
        MovingAverage(0, 1)
    with pytest.raises(ValueError):
        MovingAverage(2.5, 1)
    one = MovingAverage(1, 1)
    assert one.update_scalar(3.25) == 3.25
    with pytest.raises(ValueError):
        f.update_scalar(1.0)
    out = f.update([1.0, 1.0])
    out[:] = 99.0  # returned arrays are copies
    assert f.value[0] != 99.0


# --------------------------------------------------------------------------- eq 3.6


@pytest.mark.parametrize("a", [0.1, 0.5, 0.9, 0.99])
def test_lowpass_step_response(a):
    f = LowPass(a)
    for n in range(200):
        y = f.update_scalar(1.0)
        assert y == pytest.approx(1.0 - a ** (n + 1), abs=1e-13)
    assert f.update(1.0).shape == (1,)


def test_lowpass_difference_equation_literal():
    rng = np.random.default_rng(3)
    a = 0.1
    f = LowPass(a, dim=2, initial=[0.5, -0.5])
    y_prev = np.array([0.5, -0.5])
    for x in rng.standard_normal((500, 2)):
        y = f.update(x)
        expected = a * y_prev + (1 - a) * x
        np.testing.assert_array_equal(y, expected)
        y_prev = expected


def test_lowpass_initial_reset_and_limits():
    f = LowPass(0.5, initial=2.0)
    assert f.update_scalar(0.0) == 1.0
    f.reset()
    assert f.update_scalar(2.0) == 1.0
    f.reset(4.0)
    assert f.value[0] == 4.0
    g = LowPass(0.3, dim=3)
    g.reset(1.5)
    np.testing.assert_array_equal(g.value, [1.5, 1.5, 1.5])
    g.reset([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(g.value, [1.0, 2.0, 3.0])
    assert LowPass(0.0).update_scalar(7.0) == 7.0  # a = 0 passes through
    for bad in (-0.1, 1.0, 2.0, math.nan):
        with pytest.raises(ValueError):
            LowPass(bad)


def test_passthrough():
    f = Passthrough(2)
    np.testing.assert_array_equal(f.update((1.5, -2.0)), [1.5, -2.0])
    np.testing.assert_array_equal(f.value, [1.5, -2.0])
    f.reset()
    np.testing.assert_array_equal(f.value, [0.0, 0.0])
    with pytest.raises(ValueError):
        f.update([1.0, 2.0, 3.0])
    assert Passthrough(1).update_scalar(3.0) == 3.0


# --------------------------------------------------------------------------- factories


def test_factories_follow_the_profile():
    snamd = config_from_dict({}).filters
    thesis = config_from_dict({}, profile="thesis").filters
    assert isinstance(make_wrench_filter(snamd), Passthrough)
    ma = make_wrench_filter(thesis)
    assert isinstance(ma, MovingAverage) and ma.n == 50 and ma.dim == 2
    assert make_wrench_filter(FilterConfig(wrench_filter="moving_average",
                                           moving_average_n=7)).n == 7
    lp = make_yaw_rate_filter(thesis)
    assert isinstance(lp, LowPass) and lp.a == 0.1 and lp.dim == 1
    assert lp.update_scalar(1.0) == pytest.approx(0.9)

"""Admittances (eqs 3.7, 3.9) against analytic second-order responses; frontier bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from snamd.config import ControlConfig, config_from_dict
from snamd.control import (
    ContactAdmittance,
    SecondOrderAdmittance,
    YawAdmittance,
    contact_admittance_from_config,
    frontier_bound,
    yaw_admittance_from_config,
)
from snamd.frames import angle_diff, world_to_body, wrap_2pi

TWO_PI = 2.0 * math.pi
DT = 0.02  # 50 Hz


def step_response(m: float, d: float, k: float, t: float) -> float:
    """x(t) for m x'' + d x' + k x = 1 (t >= 0), from rest at 0."""
    if t <= 0.0:
        return 0.0
    if k == 0.0:
        if d == 0.0:
            return t * t / (2.0 * m)
        return (t - (m / d) * (1.0 - math.exp(-d * t / m))) / d
    wn = math.sqrt(k / m)
    zeta = d / (2.0 * math.sqrt(k * m))
    if abs(zeta - 1.0) < 1e-12:
        return (1.0 - math.exp(-wn * t) * (1.0 + wn * t)) / k
    if zeta > 1.0:
        s = math.sqrt(zeta * zeta - 1.0)
        r1, r2 = -wn * (zeta - s), -wn * (zeta + s)
        return (1.0 + (r2 * math.exp(r1 * t) - r1 * math.exp(r2 * t)) / (r1 - r2)) / k
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    return (1.0 - math.exp(-zeta * wn * t)
            * (math.cos(wd * t) + zeta / math.sqrt(1.0 - zeta * zeta) * math.sin(wd * t))) / k


CASES = {
    "critical_yaw_wn10": (0.01, 0.2, 1.0),       # eq 3.7 with wn = 10, zeta = 1
    "overdamped_lab_contact": (1.0, 24.5, 24.5),  # eq 3.9 as in the lab code
    "underdamped": (2.0, 4.0, 50.0),             # zeta = 0.2
    "undamped": (1.0, 0.0, 4.0),
    "mass_damper_k0": (1.0, 2.0, 0.0),
    "free_mass": (0.5, 0.0, 0.0),
}


@pytest.mark.parametrize("name", list(CASES))
def test_step_response_matches_analytic(name):
    m, d, k = CASES[name]
    adm = SecondOrderAdmittance(m, d, k)
    u = 1.7
    for n in range(1, 2001):  # 40 s: even the lab contact's slow pole (-1.05/s) settles
        x = adm.step(u, DT)
        want = u * step_response(m, d, k, n * DT)
        assert x == pytest.approx(want, abs=1e-9 * max(1.0, abs(want)))
    if k > 0.0 and d > 0.0:
        assert adm.x == pytest.approx(u / k, rel=1e-9)


def test_critically_damped_does_not_overshoot():
    adm = SecondOrderAdmittance(0.01, 0.2, 1.0)
    xs = [adm.step(1.0, DT) for _ in range(200)]
    assert all(b >= a for a, b in zip(xs[:-1], xs[1:], strict=True))
    assert max(xs) <= 1.0


def test_impulse_free_response_underdamped():
    m, d, k = 2.0, 0.8, 50.0
    v0 = 0.3  # an impulse I = m v0 delivered at t = 0
    wn, zeta = math.sqrt(k / m), d / (2 * math.sqrt(k * m))
    wd = wn * math.sqrt(1 - zeta**2)
    adm = SecondOrderAdmittance(m, d, k)
    adm.reset(0.0, v0)
    for n in range(1, 501):
        t = n * DT
        x = adm.step(0.0, DT)
        assert x == pytest.approx(v0 / wd * math.exp(-zeta * wn * t) * math.sin(wd * t),
                                  abs=1e-11)


def test_piecewise_constant_input_with_varying_dt_is_exact():
    """ZOH exactness: any staircase input equals the superposition of delayed steps."""
    m, d, k = 1.0, 24.5, 24.5
    rng = np.random.default_rng(11)
    dts = rng.choice([0.005, 0.02, 0.033, 0.1], size=200)
    us = rng.uniform(-2.0, 2.0, size=200)
    adm = SecondOrderAdmittance(m, d, k)
    t_edges = np.concatenate([[0.0], np.cumsum(dts)])
    for i, (u, dt) in enumerate(zip(us, dts, strict=True)):
        x = adm.step(u, dt)
        t = t_edges[i + 1]
        want = sum((us[j] - (us[j - 1] if j else 0.0)) * step_response(m, d, k, t - t_edges[j])
                   for j in range(i + 1))
        assert x == pytest.approx(want, abs=1e-9)


def test_ramp_via_mass_damper_velocity():
    """k = 0, constant force: the position approaches the ramp (u/d)(t - m/d)."""
    m, d, u = 1.0, 2.0, 3.0
    adm = SecondOrderAdmittance(m, d, 0.0)
    for _ in range(1000):
        adm.step(u, DT)
    t = 1000 * DT
    assert adm.x == pytest.approx((u / d) * (t - m / d), abs=1e-9)
    assert adm.x_dot == pytest.approx(u / d, abs=1e-12)


def test_stiff_gains_are_stable_at_50hz():
    m, d, k = 0.01, 1000.0, 1000.0  # fast pole -1e5/s: Euler at dt = 0.02 would diverge
    adm = SecondOrderAdmittance(m, d, k)
    for n in range(1, 1001):
        x = adm.step(1.0, DT)
        assert x == pytest.approx(step_response(m, d, k, n * DT), abs=1e-12)
    assert x == pytest.approx(1e-3, abs=1e-11)


def test_admittance_guards_and_determinism():
    adm = SecondOrderAdmittance(1.0, 1.0, 1.0)
    adm.step(1.0, DT)
    state = (adm.x, adm.x_dot)
    assert adm.step(5.0, 0.0) == state[0]
    for bad in ((math.nan, DT), (1.0, -DT), (1.0, math.inf)):
        with pytest.raises(ValueError):
            adm.step(*bad)
    assert (adm.x, adm.x_dot) == state
    for bad in ((0.0, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, 1.0, -1.0)):
        with pytest.raises(ValueError):
            SecondOrderAdmittance(*bad)
    a, b = SecondOrderAdmittance(1.0, 3.0, 7.0), SecondOrderAdmittance(1.0, 3.0, 7.0)
    rng = np.random.default_rng(0)
    for u, dt in zip(rng.normal(size=300), rng.uniform(0.001, 0.05, 300), strict=True):
        assert a.step(u, dt) == b.step(u, dt)
        assert a.x_dot == b.x_dot
    a.reset(2.0, -1.0)
    assert (a.x, a.x_dot) == (2.0, -1.0)


# --------------------------------------------------------------------------- eq 3.7


def test_yaw_admittance_critically_damped_step():
    adm = YawAdmittance(10.0, 1.0)
    adm.reset(1.0)
    for n in range(1, 151):
        y = adm.step(1.5, DT)
        t = n * DT
        assert y == pytest.approx(1.0 + 0.5 * (1.0 - math.exp(-10 * t) * (1 + 10 * t)),
                                  abs=1e-9)


def test_yaw_admittance_across_wrap_converges_without_spinning():
    adm = YawAdmittance(10.0, 1.0)
    adm.reset(TWO_PI - 0.1)
    prev = adm.value
    for _ in range(200):
        y = adm.step(0.1, DT)  # the shortest way is +0.2 rad, across 0/2pi
        assert 0.0 <= y < TWO_PI
        step = angle_diff(y, prev)
        assert -1e-12 <= step < 0.05  # monotonic, no overshoot (critical damping)
        prev = y
    assert angle_diff(y, 0.1) == pytest.approx(0.0, abs=1e-6)
    assert adm.value_unwrapped == pytest.approx(TWO_PI + 0.1, abs=1e-6)
    # and back the other way, with the input in (-pi, pi] as PX4-derived yaw might be
    for _ in range(200):
        y = adm.step(-0.3, DT)
    assert y == pytest.approx(TWO_PI - 0.3, abs=1e-6)
    assert adm.value_unwrapped == pytest.approx(TWO_PI - 0.3, abs=1e-6)


def test_yaw_admittance_tracks_rotation_through_several_turns():
    wn, zeta, rate = 10.0, 1.0, 1.5
    adm = YawAdmittance(wn, zeta)
    adm.reset(0.0)
    n = 1500  # 30 s: about 7 turns
    for i in range(1, n + 1):
        meas = wrap_2pi(rate * i * DT)
        y = adm.step(meas, DT)
        if i > 300:
            # eq 3.7's ramp lag is (D/K) rate = 2 zeta rate / wn; y is a step newer than
            # meas and the held input lags the ramp by dt/2, so half a step less here
            # (up to the sampled sawtooth's own small response)
            lag = angle_diff(meas, y)
            assert lag == pytest.approx(2 * zeta * rate / wn - rate * DT / 2, abs=1e-5)
    # seven turns of travel, no extra 2*pi anywhere: exactly the ramp minus its lag
    assert adm.value_unwrapped == pytest.approx(rate * n * DT - lag, abs=1e-9)


def test_yaw_admittance_offset_and_first_step():
    adm = YawAdmittance(10.0, 1.0)
    assert adm.step(3.0, DT) == pytest.approx(3.0, abs=1e-15)  # starts at rest on it
    adm.offset(0.2)
    assert adm.value == pytest.approx(3.2)
    for _ in range(200):
        y = adm.step(3.0, DT)  # compliant: it relaxes back to the measured yaw
    assert y == pytest.approx(3.0, abs=1e-6)
    adm.reset(TWO_PI - 0.01)
    adm.offset(0.05)
    assert adm.value == pytest.approx(0.04)
    assert adm.value_unwrapped == pytest.approx(TWO_PI + 0.04)
    with pytest.raises(RuntimeError):
        YawAdmittance(10.0, 1.0).offset(0.1)


def test_yaw_admittance_from_config():
    adm = yaw_admittance_from_config(ControlConfig())
    assert adm.wn_rad_s == 10.0 and adm.zeta == 1.0


# --------------------------------------------------------------------------- eq 3.9


def test_contact_admittance_sign_and_steady_state():
    m, d, k = 1.0, 24.5, 24.5
    adm = ContactAdmittance(m, d, k, 0.1)
    f_des, f = 1.25, 0.5  # too little force: push the setpoint into the obstacle
    for n in range(1, 2001):
        x = adm.step(f_des, f, DT)
        assert x > 0.0
        assert x == pytest.approx((f_des - f) * step_response(m, d, k, n * DT), abs=1e-9)
    assert x == pytest.approx((f_des - f) / k, abs=1e-9)
    assert not adm.clamped
    adm.reset()
    assert adm.offset_m == 0.0 and adm.velocity_m_s == 0.0
    for _ in range(2000):
        x = adm.step(1.25, 2.0, DT)  # too much force: back off
    assert x == pytest.approx((1.25 - 2.0) / k, abs=1e-9)


def test_contact_admittance_clamp_and_anti_windup():
    adm = ContactAdmittance(1.0, 24.5, 24.5, 0.1)
    for _ in range(500):
        x = adm.step(5.0, 0.0, DT)  # unclamped rest would be 0.204 m
    assert x == 0.1 and adm.clamped and adm.velocity_m_s == 0.0
    # once the error reverses it leaves the clamp at once, exactly like a fresh system at
    # rest on the limit: nothing wound up while it was held there
    ref = SecondOrderAdmittance(1.0, 24.5, 24.5)
    ref.reset(0.1, 0.0)
    for _ in range(50):
        x = adm.step(1.25, 5.0, DT)
        assert x == ref.step(1.25 - 5.0, DT)
    assert x < 0.1 and not adm.clamped
    for _ in range(500):
        x = adm.step(0.0, 10.0, DT)
    assert x == -0.1 and adm.clamped


def test_contact_admittance_without_stiffness_is_bounded_by_clamp():
    adm = ContactAdmittance(1.0, 24.5, 0.0, 0.05)
    xs = [adm.step(1.25, 1.0, DT) for _ in range(1000)]
    assert all(b >= a for a, b in zip(xs[:-1], xs[1:], strict=True))
    assert xs[-1] == 0.05
    assert ContactAdmittance(1.0, 1.0, 1.0, 0.0).step(10.0, 0.0, DT) == 0.0


def test_contact_admittance_from_config():
    """snamd's defaults: M = 0.5, D = 3, K = 2, clamp 0.25 m. A 0.25 N force deficit
    (f_des 1.25 N, 1.0 N measured) settles at (f_des - f) / K = 0.125 m, inside the clamp,
    following the analytic step response (overdamped, zeta = 1.5, slow pole 0.76 1/s)."""
    adm = contact_admittance_from_config(ControlConfig())
    assert adm.max_offset_m == 0.25
    for k in range(1, 2001):
        x = adm.step(1.25, 1.0, DT)
        if k in (25, 50, 100, 250):
            assert x == pytest.approx(0.25 * step_response(0.5, 3.0, 2.0, k * DT), rel=1e-9)
    assert x == pytest.approx(0.25 / 2.0, abs=1e-9)
    assert not adm.clamped
    # a larger deficit runs into the clamp instead of its 0.5 m rest point
    adm.reset()
    for _ in range(2000):
        x = adm.step(1.25, 0.25, DT)
    assert x == 0.25 and adm.clamped


def test_thesis_contact_admittance_from_config():
    """The thesis profile's lab gains M = 1, D = K = 24.5: the same deficit settles at
    0.25 / 24.5 = 10 mm."""
    cfg = config_from_dict({}, "thesis").control
    adm = contact_admittance_from_config(cfg)
    for k in range(1, 2001):
        x = adm.step(1.25, 1.0, DT)
        if k in (25, 50, 100):
            assert x == pytest.approx(0.25 * step_response(1.0, 24.5, 24.5, k * DT), rel=1e-9)
    assert x == pytest.approx(0.25 / 24.5, abs=1e-9)


# --------------------------------------------------------------------------- eq 3.11


def test_frontier_bound_world_frame():
    pos = np.array([1.0, 1.0])
    inside = np.array([1.2, 0.8])
    out = frontier_bound(inside, pos, 0.25)
    np.testing.assert_array_equal(out, inside)
    assert out is not inside
    np.testing.assert_allclose(frontier_bound([3.0, 1.1], pos, 0.25), [1.25, 1.1])
    np.testing.assert_allclose(frontier_bound([-3.0, -5.0], pos, 0.25), [0.75, 0.75])
    with pytest.raises(ValueError):
        frontier_bound([0.0, 0.0], pos, -0.1)


def test_frontier_bound_body_frame():
    # facing +y: a setpoint 3 m north is 3 m ahead in the body frame
    np.testing.assert_allclose(frontier_bound([0.0, 3.0], [0.0, 0.0], 0.25, math.pi / 2),
                               [0.0, 0.25], atol=1e-15)
    # at 45 deg, 1 m east is (0.71, -0.71) in the body: both body axes clip to 0.25
    out = frontier_bound([1.0, 0.0], [0.0, 0.0], 0.25, math.pi / 4)
    np.testing.assert_allclose(out, [0.25 * math.sqrt(2), 0.0], atol=1e-15)
    np.testing.assert_allclose(frontier_bound([1.0, 0.0], [0.0, 0.0], 0.25), [0.25, 0.0])
    inside = [0.1, 0.1]
    np.testing.assert_array_equal(frontier_bound(inside, [0.0, 0.0], 0.25, 1.0), inside)


@given(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10),
       st.floats(0.0, 2.0), st.floats(-7, 7))
def test_frontier_bound_properties(sx, sy, px, py, d, yaw):
    sp, pos = np.array([sx, sy]), np.array([px, py])
    out = frontier_bound(sp, pos, d, yaw)
    off_b = world_to_body(out - pos, yaw)
    assert np.all(np.abs(off_b) <= d + 1e-9)
    want_b = np.clip(world_to_body(sp - pos, yaw), -d, d)
    np.testing.assert_allclose(off_b, want_b, atol=1e-9)
    w = frontier_bound(sp, pos, d)
    assert np.all(np.abs(w - pos) <= d + 1e-12)

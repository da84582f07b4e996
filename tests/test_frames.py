"""Frames: eqs 3.1-3.3/3.10, angle wrapping, quaternions, NED/FRD <-> ENU/FLU."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from snamd import frames as fr

TWO_PI = 2.0 * math.pi
E1, E2, E3 = np.eye(3)

angles = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False)


def quat_axis_angle(axis, angle_rad: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    return np.concatenate([[math.cos(angle_rad / 2)], math.sin(angle_rad / 2) * a])


def quat_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll)."""
    qz = quat_axis_angle(E3, yaw)
    qy = quat_axis_angle(E2, pitch)
    qx = quat_axis_angle(E1, roll)
    return fr.quat_multiply(fr.quat_multiply(qz, qy), qx)


@st.composite
def unit_quats(draw) -> np.ndarray:
    v = np.array([draw(st.floats(-1.0, 1.0)) for _ in range(4)])
    if np.linalg.norm(v) < 1e-3:
        v = np.array([1.0, 0.0, 0.0, 0.0])
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------- planar


@given(angles)
def test_rotations_orthonormal_and_eq32_is_inverse_of_eq31(yaw):
    r_wb = fr.rot_body_to_world(yaw)
    r_bw = fr.rot_world_to_body(yaw)
    np.testing.assert_allclose(r_wb @ r_wb.T, np.eye(2), atol=1e-15)
    assert np.linalg.det(r_wb) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(r_bw @ r_wb, np.eye(2), atol=1e-15)
    np.testing.assert_allclose(r_bw, fr.rot_body_to_world(-yaw), atol=1e-15)  # eq 3.2
    np.testing.assert_array_equal(r_bw, r_wb.T)


@given(angles, st.floats(-100, 100), st.floats(-100, 100))
def test_body_world_round_trip(yaw, x, y):
    v = np.array([x, y])
    np.testing.assert_allclose(fr.world_to_body(fr.body_to_world(v, yaw), yaw), v, atol=1e-12)
    np.testing.assert_allclose(fr.body_to_world(fr.world_to_body(v, yaw), yaw), v, atol=1e-12)
    assert np.linalg.norm(fr.body_to_world(v, yaw)) == pytest.approx(np.linalg.norm(v))


def test_known_force_at_yaw_90_deg():
    yaw = math.pi / 2  # facing world +y (north)
    # A push on the vehicle's nose from the front (force pointing backwards, body -x)
    # is a world -y force; a world +x (east) force is on the vehicle's right, body -y.
    np.testing.assert_allclose(fr.body_to_world([-1.0, 0.0], yaw), [0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(fr.body_to_world([1.0, 0.0], yaw), [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(fr.world_to_body([1.0, 0.0], yaw), [0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(fr.world_to_body([0.0, 2.0], yaw), [2.0, 0.0], atol=1e-15)


def test_planar_broadcast_over_rows():
    rows = np.array([[1.0, 0.0], [0.0, 1.0], [3.0, -4.0]])
    out = fr.body_to_world(rows, 0.3)
    for r, o in zip(rows, out, strict=True):
        np.testing.assert_allclose(o, fr.body_to_world(r, 0.3), atol=1e-15)
    with pytest.raises(ValueError):
        fr.body_to_world([1.0, 2.0, 3.0], 0.0)


# --------------------------------------------------------------------------- wrapping


def test_wrap_2pi_edges():
    assert fr.wrap_2pi(-math.pi) == math.pi
    assert fr.wrap_2pi(math.pi) == math.pi
    assert fr.wrap_2pi(TWO_PI) == 0.0
    assert fr.wrap_2pi(0.0) == 0.0
    for tiny in (-1e-17, -1e-300, -5e-324):
        r = fr.wrap_2pi(tiny)  # would round to exactly 2*pi
        assert r == 0.0 and r < TWO_PI
    r = fr.wrap_2pi(-0.0)
    assert r == 0.0 and math.copysign(1.0, r) == 1.0
    assert fr.wrap_2pi(-1e-9) == pytest.approx(TWO_PI - 1e-9, abs=1e-15)
    assert fr.wrap_2pi(1000 * TWO_PI + 0.5) == pytest.approx(0.5, abs=1e-10)
    assert fr.wrap_2pi(-1000 * TWO_PI - 0.5) == pytest.approx(TWO_PI - 0.5, abs=1e-10)
    assert 0.0 <= fr.wrap_2pi(1e15) < TWO_PI
    assert isinstance(fr.wrap_2pi(3), float)
    assert math.isnan(fr.wrap_2pi(math.inf)) and math.isnan(fr.wrap_2pi(math.nan))


def test_wrap_pi_edges():
    assert fr.wrap_pi(math.pi) == -math.pi
    assert fr.wrap_pi(-math.pi) == -math.pi
    assert fr.wrap_pi(TWO_PI) == 0.0
    assert fr.wrap_pi(3 * math.pi) == -math.pi
    assert fr.wrap_pi(-1e-17) == -1e-17
    assert fr.wrap_pi(1000 * TWO_PI + 0.5) == pytest.approx(0.5, abs=1e-10)
    assert fr.angle_diff(0.1, TWO_PI - 0.1) == pytest.approx(0.2, abs=1e-15)
    assert fr.angle_diff(TWO_PI - 0.1, 0.1) == pytest.approx(-0.2, abs=1e-15)
    assert math.isnan(fr.wrap_pi(-math.inf))


@given(st.floats(-math.pi + 1e-6, math.pi - 1e-6), st.floats(-10.0, 10.0),
       st.floats(0.1, 10.0), st.floats(0.1, 10.0))
def test_angle_between_is_the_signed_turn_from_one_vector_to_the_other(turn, start, ru, rv):
    """Counter-clockwise positive, whatever the lengths: rotating u by the result points
    it along v."""
    u = ru * np.array([math.cos(start), math.sin(start)])
    v = rv * np.array([math.cos(start + turn), math.sin(start + turn)])
    assert fr.angle_between(u, v) == pytest.approx(turn, abs=1e-9)
    assert fr.angle_between(v, u) == pytest.approx(-turn, abs=1e-9)
    assert fr.angle_between(np.array([1.0, 0.0]), np.array([0.0, 2.0])) == math.pi / 2


def test_wrap_arrays_match_scalars():
    xs = np.array([-math.pi, math.pi, TWO_PI, -1e-17, -0.0, 7.0, -7.0, 1e6, np.nan])
    w2 = fr.wrap_2pi(xs)
    wp = fr.wrap_pi(xs)
    assert isinstance(w2, np.ndarray)
    for x, a, b in zip(xs, w2, wp, strict=True):
        if math.isnan(x):
            assert math.isnan(a) and math.isnan(b)
        else:
            assert a == fr.wrap_2pi(float(x)) and b == fr.wrap_pi(float(x))


@given(st.floats(min_value=-1e9, max_value=1e9, allow_nan=False))
def test_wrap_ranges_and_equivalence(a):
    w2, wp = fr.wrap_2pi(a), fr.wrap_pi(a)
    assert 0.0 <= w2 < TWO_PI
    assert -math.pi <= wp < math.pi
    for w in (w2, wp):
        assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-6)
        assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-6)


def test_yaw_sequence_crossing_pi():
    true = np.linspace(2.9, 3.4, 51)  # crosses +pi
    reported = np.arctan2(np.sin(true), np.cos(true))  # PX4-style (-pi, pi]: jumps
    assert np.max(np.abs(np.diff(reported))) > 6.0
    steps = [fr.angle_diff(b, a) for a, b in zip(reported[:-1], reported[1:], strict=True)]
    np.testing.assert_allclose(steps, 0.01, atol=1e-12)
    assert reported[0] + sum(steps) == pytest.approx(3.4, abs=1e-12)
    wrapped = [fr.wrap_2pi(r) for r in reported]  # the thesis' fix: continuous at pi
    assert np.max(np.abs(np.diff(wrapped))) < 0.0100001
    np.testing.assert_allclose(wrapped, true, atol=1e-12)


# --------------------------------------------------------------------------- quaternions


@given(unit_quats(), unit_quats(), st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5))
def test_quaternion_algebra(p, q, x, y, z):
    v = np.array([x, y, z])
    np.testing.assert_allclose(
        fr.quat_rotate(fr.quat_multiply(p, q), v), fr.quat_rotate(p, fr.quat_rotate(q, v)),
        atol=1e-12,
    )
    np.testing.assert_allclose(fr.quat_rotate(q, v), fr.quat_to_rotmat(q) @ v, atol=1e-12)
    np.testing.assert_allclose(
        fr.quat_rotate(fr.quat_conjugate(q), fr.quat_rotate(q, v)), v, atol=1e-12
    )
    np.testing.assert_allclose(fr.quat_multiply(q, fr.quat_conjugate(q)), [1, 0, 0, 0],
                               atol=1e-15)
    r = fr.rotmat_to_quat(fr.quat_to_rotmat(q))
    assert r[0] >= 0.0
    assert min(np.linalg.norm(r - q), np.linalg.norm(r + q)) < 1e-12  # q and -q: same rotation
    np.testing.assert_allclose(fr.thrust_axis_world(q), fr.quat_rotate(q, E3), atol=1e-12)


def test_quaternion_basics():
    np.testing.assert_allclose(fr.quat_normalize([2.0, 0, 0, 0]), [1, 0, 0, 0])
    np.testing.assert_allclose(fr.quat_normalize([0, 0, 0, -3.0]), [0, 0, 0, -1.0])
    with pytest.raises(ValueError):
        fr.quat_normalize([0, 0, 0, 0])
    q90 = fr.quat_from_yaw(math.pi / 2)
    np.testing.assert_allclose(fr.quat_rotate(q90, E1), E2, atol=1e-15)
    np.testing.assert_allclose(fr.thrust_axis_world(q90), E3, atol=1e-15)
    batch = np.stack([q90, fr.quat_from_yaw(1.0)])
    assert fr.quat_multiply(batch, batch).shape == (2, 4)
    assert fr.quat_rotate(batch, np.stack([E1, E1])).shape == (2, 3)


@given(angles)
def test_yaw_round_trip_level(yaw):
    assert fr.angle_diff(fr.yaw_from_quat(fr.quat_from_yaw(yaw)), yaw) == pytest.approx(
        0.0, abs=1e-12
    )
    assert 0.0 <= fr.yaw_from_quat(fr.quat_from_yaw(yaw)) < TWO_PI


@given(st.floats(-math.pi, math.pi), st.floats(-1.2, 1.2), st.floats(-1.2, 1.2))
def test_yaw_and_tilt_of_tilted_attitude(yaw, pitch, roll):
    q = quat_zyx(yaw, pitch, roll)
    assert fr.angle_diff(fr.yaw_from_quat(q), yaw) == pytest.approx(0.0, abs=1e-9)
    r, p = fr.roll_pitch_from_quat(q)
    assert r == pytest.approx(roll, abs=1e-9)
    assert p == pytest.approx(pitch, abs=1e-9)
    # heading really is the horizontal projection of body x
    bx = fr.quat_rotate(q, E1)
    assert fr.angle_diff(math.atan2(bx[1], bx[0]), yaw) == pytest.approx(0.0, abs=1e-9)


def test_yaw_from_quat_body_x_vertical_uses_body_y():
    q = quat_zyx(0.7, math.pi / 2, 0.0)  # nose straight down in FLU (pitch +90)
    assert fr.angle_diff(fr.yaw_from_quat(q), 0.7) == pytest.approx(0.0, abs=1e-7)


def test_roll_pitch_and_tilt_signs():
    r, p = fr.roll_pitch_from_quat(quat_axis_angle(E1, math.radians(35)))
    assert math.degrees(r) == pytest.approx(35) and p == pytest.approx(0.0, abs=1e-15)
    r, p = fr.roll_pitch_from_quat(quat_axis_angle(E2, math.radians(-31)))
    assert math.degrees(p) == pytest.approx(-31) and r == pytest.approx(0.0, abs=1e-15)
    q = quat_zyx(2.0, math.radians(20), math.radians(10))
    tilt = math.acos(math.cos(math.radians(20)) * math.cos(math.radians(10)))
    assert fr.tilt_from_quat(q) == pytest.approx(tilt)


@settings(max_examples=300)
@given(
    st.floats(0.0, math.radians(40)),
    st.floats(-math.pi, math.pi),
    st.floats(-3 * math.pi, 3 * math.pi),
    st.floats(0.2, 5.0),
)
def test_quat_from_thrust_axis_and_yaw_round_trip(tilt, tilt_dir, yaw, scale):
    axis = np.array([math.sin(tilt) * math.cos(tilt_dir), math.sin(tilt) * math.sin(tilt_dir),
                     math.cos(tilt)])
    q = fr.quat_from_thrust_axis_and_yaw(scale * axis, yaw)  # need not be unit
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-14) and q[0] >= 0.0
    np.testing.assert_allclose(fr.thrust_axis_world(q), axis, atol=1e-12)
    assert fr.angle_diff(fr.yaw_from_quat(q), yaw) == pytest.approx(0.0, abs=1e-12)
    assert fr.tilt_from_quat(q) == pytest.approx(tilt, abs=1e-7)
    r, p = fr.roll_pitch_from_quat(q)
    assert max(abs(r), abs(p)) <= tilt + 1e-9


def test_thrust_axis_inverted_and_horizontal():
    axis = np.array([0.1, -0.2, -1.0])
    q = fr.quat_from_thrust_axis_and_yaw(axis, 1.0)
    np.testing.assert_allclose(fr.thrust_axis_world(q), axis / np.linalg.norm(axis), atol=1e-12)
    assert fr.angle_diff(fr.yaw_from_quat(q), 1.0) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError):
        fr.quat_from_thrust_axis_and_yaw([1.0, 0.0, 0.0], 0.0)
    with pytest.raises(ValueError):
        fr.quat_from_thrust_axis_and_yaw([0.0, 0.0, 0.0], 0.0)


def test_thrust_axis_tilts_toward_force():
    # 10 deg tilt toward world +x with the vehicle facing +y: the body leans to its right,
    # which in FLU is a positive roll (right side down), no pitch.
    axis = [math.sin(math.radians(10)), 0.0, math.cos(math.radians(10))]
    q = fr.quat_from_thrust_axis_and_yaw(axis, math.pi / 2)
    r, p = fr.roll_pitch_from_quat(q)
    assert math.degrees(r) == pytest.approx(10.0)
    assert p == pytest.approx(0.0, abs=1e-12)


# --------------------------------------------------------------------------- NED <-> ENU


def test_ned_enu_vectors():
    np.testing.assert_array_equal(fr.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(fr.enu_to_ned([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    rows = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(fr.enu_to_ned(fr.ned_to_enu(rows)), rows)
    np.testing.assert_array_equal(fr.ned_to_enu(rows), rows @ fr.R_NED_TO_ENU.T)
    np.testing.assert_array_equal(fr.flu_to_frd(fr.frd_to_flu([1.0, 2.0, 3.0])), [1, 2, 3])
    assert np.linalg.det(fr.R_NED_TO_ENU) == pytest.approx(1.0)


def test_ned_enu_yaw():
    assert fr.yaw_ned_to_enu(0.0) == pytest.approx(math.pi / 2)  # facing north
    assert fr.yaw_ned_to_enu(math.pi / 2) == 0.0  # facing east
    assert fr.yaw_ned_to_enu(math.pi) == pytest.approx(1.5 * math.pi)  # south
    assert fr.yaw_ned_to_enu(-math.pi / 2) == pytest.approx(math.pi)  # west
    assert fr.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    assert fr.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)


@given(angles)
def test_ned_enu_yaw_round_trip(yaw):
    back = fr.yaw_enu_to_ned(fr.yaw_ned_to_enu(yaw))
    assert 0.0 <= back < TWO_PI and 0.0 <= fr.yaw_ned_to_enu(yaw) < TWO_PI
    assert fr.angle_diff(back, yaw) == pytest.approx(0.0, abs=1e-12)


def test_level_north_facing_px4_attitude():
    q_enu = fr.quat_ned_frd_to_enu_flu([1.0, 0.0, 0.0, 0.0])  # PX4: level, facing north
    np.testing.assert_allclose(fr.quat_rotate(q_enu, E1), E2, atol=1e-15)  # nose north
    np.testing.assert_allclose(fr.quat_rotate(q_enu, E2), -E1, atol=1e-15)  # left = west
    np.testing.assert_allclose(fr.thrust_axis_world(q_enu), E3, atol=1e-15)
    assert fr.yaw_from_quat(q_enu) == pytest.approx(math.pi / 2)


def test_pitched_up_frd_attitude_maps_to_flu():
    theta = math.radians(20)
    q_ned = quat_axis_angle(E2, theta)  # FRD pitch +20 deg: nose up, facing north
    nose_ned = fr.quat_rotate(q_ned, E1)
    assert nose_ned[2] < 0  # NED z down: nose is up
    q_enu = fr.quat_ned_frd_to_enu_flu(q_ned)
    np.testing.assert_allclose(fr.quat_rotate(q_enu, E1),
                               [0.0, math.cos(theta), math.sin(theta)], atol=1e-15)
    np.testing.assert_allclose(fr.quat_rotate(q_enu, E2), [-1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(fr.quat_rotate(q_enu, E3),
                               [0.0, -math.sin(theta), math.cos(theta)], atol=1e-15)
    r, p = fr.roll_pitch_from_quat(q_enu)
    assert p == pytest.approx(-theta) and r == pytest.approx(0.0, abs=1e-12)  # FLU: up < 0
    assert fr.yaw_from_quat(q_enu) == pytest.approx(math.pi / 2)


@given(unit_quats(), st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5))
def test_attitude_conversion_consistent_with_vector_conversion(q_ned, x, y, z):
    v_flu = np.array([x, y, z])
    q_enu = fr.quat_ned_frd_to_enu_flu(q_ned)
    assert np.linalg.norm(q_enu) == pytest.approx(1.0)
    expected = fr.ned_to_enu(fr.quat_rotate(q_ned, fr.flu_to_frd(v_flu)))
    np.testing.assert_allclose(fr.quat_rotate(q_enu, v_flu), expected, atol=1e-12)
    np.testing.assert_allclose(fr.quat_enu_flu_to_ned_frd(q_enu), q_ned, atol=1e-15)
    np.testing.assert_allclose(fr.quat_ned_frd_to_enu_flu(fr.quat_enu_flu_to_ned_frd(q_ned)),
                               q_ned, atol=1e-15)


@given(st.floats(-math.pi, math.pi), st.floats(-1.2, 1.2), st.floats(-1.2, 1.2))
@example(0.0, 3.8341983664904424e-08, 3.8341983664904424e-08)   # near level (a CI run)
def test_attitude_conversion_heading_matches_yaw_conversion(yaw_ned, pitch, roll):
    q_ned = quat_zyx(yaw_ned, pitch, roll)  # PX4 Euler in NED/FRD
    q_enu = fr.quat_ned_frd_to_enu_flu(q_ned)
    want = fr.yaw_ned_to_enu(fr.yaw_from_quat(q_ned))
    assert fr.angle_diff(fr.yaw_from_quat(q_enu), want) == pytest.approx(0.0, abs=1e-9)
    r_n, p_n = fr.roll_pitch_from_quat(q_ned)
    r_e, p_e = fr.roll_pitch_from_quat(q_enu)
    # cos(tilt) = cos r cos p, written as an atan2 that keeps its digits near level
    sin_tilt = math.hypot(math.sin(r_n), math.cos(r_n) * math.sin(p_n))
    assert fr.tilt_from_quat(q_enu) == pytest.approx(
        math.atan2(sin_tilt, math.cos(r_n) * math.cos(p_n)), abs=1e-9
    )
    assert abs(math.cos(r_e) * math.cos(p_e)) == pytest.approx(
        abs(math.cos(r_n) * math.cos(p_n)), abs=1e-9
    )


# --------------------------------------------------------------------------- the edges' helpers


def test_wrap_pi_closed_edges_and_agreement_with_wrap_pi():
    assert fr.wrap_pi_closed(math.pi) == math.pi
    assert fr.wrap_pi_closed(-math.pi) == math.pi          # the closed end is +pi
    assert fr.wrap_pi_closed(3 * math.pi / 2) == pytest.approx(-math.pi / 2, abs=1e-15)
    r = fr.wrap_pi_closed(-0.0)
    assert r == 0.0 and math.copysign(1.0, r) == 1.0
    rng = np.random.default_rng(3)
    for x in rng.uniform(-50.0, 50.0, 2000):
        a = fr.wrap_pi_closed(float(x))
        assert -math.pi < a <= math.pi
        # the same exact reduction as wrap_pi, only the end of the range differs
        assert a == fr.wrap_pi(float(x)) or (a == math.pi and fr.wrap_pi(float(x)) == -math.pi)


def test_wrap_pi_closed_is_the_arm_sources_former_wrap_bit_for_bit():
    def former(a: float) -> float:       # snamd/imu_arms.py's own copy before issue 10
        r = math.fmod(a, 2.0 * math.pi)
        if r <= -math.pi:
            r += 2.0 * math.pi
        elif r > math.pi:
            r -= 2.0 * math.pi
        return r + 0.0

    rng = np.random.default_rng(4)
    xs = list(rng.uniform(-40.0, 40.0, 5000)) + [math.pi, -math.pi, 0.0, -0.0, 1e-300]
    for x in xs:
        assert fr.wrap_pi_closed(float(x)).hex() == former(float(x)).hex()


@given(angles)
def test_tuple_quaternions_match_the_array_ones(yaw):
    q = tuple(float(c) for c in quat_zyx(yaw, 0.3 * math.sin(yaw), 0.2))
    assert fr.quat_about_z_tuple(yaw) == pytest.approx(tuple(fr.quat_from_yaw(yaw)), abs=0)
    assert fr.quat_conjugate_tuple(q) == tuple(fr.quat_conjugate(q))
    assert fr.quat_unit_tuple(tuple(2.0 * c for c in q)) == pytest.approx(q, abs=1e-15)


@given(angles)
def test_twist_z_recovers_a_pure_z_rotation_and_ignores_a_small_swing(yaw):
    assert fr.quat_twist_z(fr.quat_about_z_tuple(yaw)) == pytest.approx(
        fr.wrap_pi_closed(yaw), abs=1e-12)
    tilted = fr.quat_multiply_tuple(fr.quat_about_z_tuple(0.4), tuple(quat_axis_angle(E1, 0.01)))
    assert fr.quat_twist_z(tilted) == pytest.approx(0.4, abs=1e-4)


def test_quat_unit_tuple_refuses_what_is_not_an_attitude():
    for bad in (None, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0.1, 0.1, 0.1, 0.1),
                (math.nan, 0.0, 0.0, 1.0), (math.inf, 0.0, 0.0, 0.0)):
        assert fr.quat_unit_tuple(bad) is None


def test_nlerp_ends_midpoint_and_shorter_arc():
    a, b = fr.quat_about_z_tuple(0.0), fr.quat_about_z_tuple(1.0)
    assert fr.quat_nlerp_tuple(a, b, 0.0) == pytest.approx(a, abs=1e-15)
    assert fr.quat_nlerp_tuple(a, b, 1.0) == pytest.approx(b, abs=1e-15)
    assert fr.quat_twist_z(fr.quat_nlerp_tuple(a, b, 0.5)) == pytest.approx(0.5, abs=1e-12)
    neg_b = tuple(-c for c in b)                 # the same rotation: still the short way
    assert fr.quat_twist_z(fr.quat_nlerp_tuple(a, neg_b, 0.5)) == pytest.approx(0.5, abs=1e-12)


def test_wrap_2pi_is_the_physics_former_wrap_bit_for_bit():
    def former(a: float) -> float:       # sim_bridge/physics.py's own copy before issue 10
        w = a % TWO_PI
        return 0.0 if w >= TWO_PI else w

    rng = np.random.default_rng(5)
    xs = list(rng.uniform(-40.0, 40.0, 5000)) + [-1e-17, -0.0, 0.0, TWO_PI, -TWO_PI, 1e15]
    for x in xs:
        assert fr.wrap_2pi(float(x)).hex() == former(float(x)).hex()


def test_wrap_pi_modulo_keeps_the_sim_autopilots_rounding():
    rng = np.random.default_rng(6)
    for x in list(rng.uniform(-40.0, 40.0, 5000)) + [math.pi, -math.pi, 0.0]:
        a = fr.wrap_pi_modulo(float(x))
        assert a.hex() == ((float(x) + math.pi) % TWO_PI - math.pi).hex()
        assert -math.pi <= a < math.pi
        assert a == pytest.approx(fr.wrap_pi(float(x)), abs=1e-14)
    assert fr.wrap_pi_modulo(1e-17) == 0.0 != fr.wrap_pi(1e-17)   # rounded, not exact


def test_mavlink_io_converts_through_frames_bit_for_bit_as_its_former_hand_swaps():
    """odometry_from_px4 / setpoint_to_px4 call ned_to_enu, enu_to_ned and frd_to_flu; they
    give the very floats (zero signs included) of the swaps they replaced."""
    from snamd.mavlink_io import odometry_from_px4, setpoint_to_px4
    from snamd.types import Setpoint

    rng = np.random.default_rng(7)
    vals = [0.0, -0.0, 1.35, -1.35] + list(rng.normal(0.0, 3.0, 40))
    for i in range(200):
        n, e, d, vn, ve, vd, r, g = (float(vals[(i * 7 + k * 13) % len(vals)])
                                     for k in range(8))
        odo = odometry_from_px4(0.0, (n, e, d), (vn, ve, vd), (1.0, 0.0, 0.0, 0.0),
                                (0.0, 0.0, r), g)
        want = ((e, n, -(d - g)), (ve, vn, -vd), -r)
        got = (odo.pos_enu_m, odo.vel_enu_m_s, odo.yaw_rate_rad_s)
        assert repr(got) == repr(want)
        sp = Setpoint((n, e, d), 0.3, (vn, ve, vd), (r, g, n), 0.0)
        px = setpoint_to_px4(sp, g)
        x, y, z = sp.pos_enu_m
        vx, vy, vz = sp.vel_ff_enu_m_s
        ax, ay, az = sp.acc_ff_enu_m_s2
        want_sp = ((y, x, g - z), (vy, vx, -vz), (ay, ax, -az))
        assert repr((px.pos_ned_m, px.vel_ned_m_s, px.acc_ned_m_s2)) == repr(want_sp)


def test_abs_angle_diff_is_abs_remainder_bit_for_bit():
    """mapping.py's ``abs(math.remainder(a - b, math.tau))`` (its face-settle spread and
    corner deviation) is ``abs(angle_diff(a, b))``: both reduce exactly, and they differ
    only in the sign they give +-pi, which abs removes."""
    rng = np.random.default_rng(8)
    pairs = [(float(a), float(b)) for a, b in rng.uniform(-4.0, 4.0, (20000, 2))]
    pairs += [(math.pi, 0.0), (-math.pi, 0.0), (0.0, math.pi), (3.0, -3.0), (0.0, -0.0)]
    for a, b in pairs:
        assert abs(fr.angle_diff(a, b)).hex() == abs(math.remainder(a - b, math.tau)).hex()


def test_the_sim_autopilots_yaw_conversions_are_frames_bit_for_bit():
    """The PX4-like autopilot's setpoint yaw (commander) and home yaw (telemetry) go
    through frames and give the floats of the expressions they replaced."""
    from sim_bridge.autopilot_px4like.telemetry import yaw_ned_from_enu

    rng = np.random.default_rng(9)
    for y in list(rng.uniform(-10.0, 10.0, 5000)) + [0.0, math.pi / 2, -math.pi, math.pi]:
        y = float(y)
        assert fr.yaw_ned_to_enu(y).hex() == fr.wrap_2pi(math.pi / 2.0 - y).hex()
        assert yaw_ned_from_enu(y).hex() == \
            ((math.pi / 2.0 - y + math.pi) % (2.0 * math.pi) - math.pi).hex()


def test_the_sim_autopilots_local_position_goes_through_enu_to_ned_bit_for_bit():
    from types import SimpleNamespace

    from sim_bridge.autopilot_px4like.telemetry import Telemetry

    rng = np.random.default_rng(10)
    vals = [0.0, -0.0, 1.35, -2.0] + [float(v) for v in rng.normal(0.0, 3.0, 30)]
    for i in range(300):
        x, y, h, g = (vals[(i * 5 + k * 11) % len(vals)] for k in range(4))
        got = Telemetry.pos_ned(SimpleNamespace(ground_z_ned_m=g), (x, y), h)
        assert repr(got) == repr((y, x, g - h))


def test_px4_bodyz_to_attitude_points_body_z_along_the_axis_at_the_heading():
    """PX4's bodyzToAttitude (the emulated autopilot's): body z is the thrust axis and the
    ZYX yaw is the heading asked for, to rounding; near vertical it is the same attitude as
    quat_from_thrust_axis_and_yaw."""
    for axis, yaw in [((0.3, -0.2, 11.7), 0.4), ((-1.0, 2.0, 9.0), -2.5), ((0, 0, 1), 3.0)]:
        q = np.array(fr.px4_bodyz_to_attitude(axis, yaw))
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        b3 = np.asarray(axis, float) / np.linalg.norm(axis)
        assert fr.thrust_axis_world(q) == pytest.approx(b3, abs=1e-12)
        assert fr.yaw_pi_from_quat(q) == pytest.approx(fr.wrap_pi(yaw), abs=1e-12)
    q_ours = fr.quat_from_thrust_axis_and_yaw((0.0, 0.0, 1.0), 0.7)
    assert np.array(fr.px4_bodyz_to_attitude((0.0, 0.0, 1.0), 0.7)) == pytest.approx(q_ours)


def test_yaw_pi_from_quat_is_yaw_from_quat_in_minus_pi_pi():
    for yaw in np.linspace(-3.1, 3.1, 13):
        q = fr.quat_from_yaw(float(yaw))
        assert fr.yaw_pi_from_quat(q) == pytest.approx(float(yaw), abs=1e-12)
        assert fr.wrap_2pi(fr.yaw_pi_from_quat(q)) == pytest.approx(fr.yaw_from_quat(q), abs=1e-12)

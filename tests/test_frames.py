"""Frame conversions (docs/conventions.md, "Frames"): explicit numbers both ways, inverses, and sign conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dprl_flight import frames


def _angle_close(a, b, atol=1e-9):
    """Compare angles modulo 2 pi."""
    d = (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi
    return np.all(np.abs(d) < atol)


RNG = np.random.default_rng(1234)


# ------------------------------------------------------------------------------------------ ENU <-> NED


def test_enu_to_ned_explicit():
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_ned_to_enu_explicit():
    np.testing.assert_array_equal(frames.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    # north is ENU +y, east is ENU +x, down is ENU -z
    np.testing.assert_array_equal(frames.ned_to_enu([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(frames.ned_to_enu([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(frames.ned_to_enu([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])


def test_enu_ned_round_trip_batch():
    v = RNG.normal(size=(7, 5, 3))
    out = frames.enu_to_ned(v)
    assert out.shape == v.shape
    np.testing.assert_allclose(frames.ned_to_enu(out), v, atol=0)
    np.testing.assert_allclose(frames.enu_to_ned(frames.ned_to_enu(v)), v, atol=0)


# ------------------------------------------------------------------------------------------ yaw


@pytest.mark.parametrize(
    "yaw_enu, yaw_ned",
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, -math.pi), (math.pi / 4, math.pi / 4)],
)
def test_yaw_enu_to_ned_explicit(yaw_enu, yaw_ned):
    # ENU 0 = east -> NED pi/2; ENU pi/2 = north -> NED 0; ENU pi = west -> NED -pi/2 (= 3 pi/2)
    assert _angle_close(frames.yaw_enu_to_ned(yaw_enu), yaw_ned)
    assert _angle_close(frames.yaw_ned_to_enu(yaw_ned), yaw_enu)


def test_yaw_east_north_exact():
    assert float(frames.yaw_enu_to_ned(0.0)) == pytest.approx(math.pi / 2)
    assert float(frames.yaw_enu_to_ned(math.pi / 2)) == pytest.approx(0.0, abs=1e-15)


def test_yaw_round_trip_random_and_wrapped():
    yaw = RNG.uniform(-10, 10, size=1000)
    ned = frames.yaw_enu_to_ned(yaw)
    assert np.all(ned >= -np.pi) and np.all(ned < np.pi)
    back = frames.yaw_ned_to_enu(ned)
    assert np.all(back >= -np.pi) and np.all(back < np.pi)
    assert _angle_close(back, yaw)


def test_yaw_consistent_with_vector_conversion():
    # the heading unit vector converted ENU -> NED points along the NED yaw
    yaw = RNG.uniform(-np.pi, np.pi, size=50)
    v_enu = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    v_ned = frames.enu_to_ned(v_enu)
    assert _angle_close(np.arctan2(v_ned[:, 1], v_ned[:, 0]), frames.yaw_enu_to_ned(yaw))


def test_wrap_angle():
    assert float(frames.wrap_angle(math.pi)) == pytest.approx(-math.pi)
    assert float(frames.wrap_angle(-math.pi)) == pytest.approx(-math.pi)
    assert float(frames.wrap_angle(3 * math.pi / 2)) == pytest.approx(-math.pi / 2)
    a = frames.wrap_angle(RNG.uniform(-100, 100, 1000))
    assert np.all(a >= -np.pi) and np.all(a < np.pi)


def test_yaw_rate_sign_flip():
    assert float(frames.yaw_rate_enu_to_ned(0.3)) == -0.3
    assert float(frames.yaw_rate_ned_to_enu(-0.2)) == 0.2
    r = RNG.normal(size=10)
    np.testing.assert_array_equal(frames.yaw_rate_ned_to_enu(frames.yaw_rate_enu_to_ned(r)), r)


def test_yaw_rate_consistent_with_yaw_map():
    # d/dt yaw_ned = -d/dt yaw_enu
    yaw, rate, dt = 0.4, 0.3, 1e-4
    d_ned = float(frames.wrap_angle(frames.yaw_enu_to_ned(yaw + rate * dt) - frames.yaw_enu_to_ned(yaw))) / dt
    assert d_ned == pytest.approx(float(frames.yaw_rate_enu_to_ned(rate)), rel=1e-6)


# ------------------------------------------------------------------------------------------ heading frame


def test_world_heading_hand_case():
    # yaw pi/2: the vehicle faces world +y, so world +y is heading +x (forward) and world +x is heading -y (right)
    np.testing.assert_allclose(frames.world_to_heading([0.0, 1.0, 0.0], math.pi / 2), [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(frames.world_to_heading([1.0, 0.0, 2.0], math.pi / 2), [0.0, -1.0, 2.0], atol=1e-15)
    np.testing.assert_allclose(frames.heading_to_world([1.0, 0.0, 0.0], math.pi / 2), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(frames.heading_to_world([0.0, 1.0, -1.0], math.pi / 2), [-1.0, 0.0, -1.0], atol=1e-15)
    # yaw 0 is the identity
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(frames.world_to_heading(v, 0.0), v)


def test_world_heading_inverse_random():
    v = RNG.normal(size=(200, 3))
    yaw = RNG.uniform(-4, 4, size=200)
    h = frames.world_to_heading(v, yaw)
    np.testing.assert_allclose(frames.heading_to_world(h, yaw), v, atol=1e-12)
    np.testing.assert_allclose(frames.world_to_heading(frames.heading_to_world(v, yaw), yaw), v, atol=1e-12)
    # rotations about z keep lengths and z
    np.testing.assert_allclose(np.linalg.norm(h, axis=1), np.linalg.norm(v, axis=1), rtol=1e-12)
    np.testing.assert_array_equal(h[:, 2], v[:, 2])


def test_world_heading_scalar_yaw_broadcast():
    v = RNG.normal(size=(4, 3))
    out = frames.world_to_heading(v, 0.7)
    assert out.shape == (4, 3)
    np.testing.assert_allclose(out[1], frames.world_to_heading(v[1], 0.7))


# ------------------------------------------------------------------------------------------ body NED


def test_heading_to_body_ned_explicit():
    np.testing.assert_array_equal(frames.heading_to_body_ned([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(frames.body_ned_to_heading([1.0, -2.0, -3.0]), [1.0, 2.0, 3.0])


def test_heading_to_body_ned_involution():
    v = RNG.normal(size=(30, 3))
    np.testing.assert_array_equal(frames.heading_to_body_ned(frames.heading_to_body_ned(v)), v)
    np.testing.assert_array_equal(frames.body_ned_to_heading(frames.heading_to_body_ned(v)), v)


def test_body_ned_consistent_with_local_ned():
    # heading -> world (ENU) -> NED must equal heading -> body NED rotated by the NED yaw
    v = RNG.normal(size=(50, 3))
    yaw = RNG.uniform(-np.pi, np.pi, size=50)
    ned_a = frames.enu_to_ned(frames.heading_to_world(v, yaw))
    b = frames.heading_to_body_ned(v)
    psi = frames.yaw_enu_to_ned(yaw)
    c, s = np.cos(psi), np.sin(psi)
    ned_b = np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1], b[:, 2]], axis=1)
    np.testing.assert_allclose(ned_a, ned_b, atol=1e-12)


def test_geodetic_ned_explicit_and_both_ways():
    ref_lat, ref_lon = -35.363261, 149.165230  # ArduPilot's SITL home
    # one arc-second of latitude is ~30.9 m everywhere; of longitude, that times cos(latitude)
    n, e = frames.geodetic_to_ned(ref_lat + 1 / 3600, ref_lon + 1 / 3600, ref_lat, ref_lon)
    assert n == pytest.approx(30.92, abs=0.01) and e == pytest.approx(30.92 * np.cos(np.radians(ref_lat)), abs=0.01)
    rng = np.random.default_rng(3)
    north, east = rng.uniform(-500, 500, (2, 50))
    lat, lon = frames.ned_to_geodetic(north, east, ref_lat, ref_lon)
    back = frames.geodetic_to_ned(lat, lon, ref_lat, ref_lon)
    np.testing.assert_allclose(back, (north, east), atol=1e-6)
    assert frames.geodetic_to_ned(ref_lat, ref_lon, ref_lat, ref_lon) == (0.0, 0.0)

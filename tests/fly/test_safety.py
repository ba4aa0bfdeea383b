"""The safety layer, path by path: each rule alone, and the order in which they win."""

import numpy as np
import pytest

from dprl_flight.fly.safety import SafetyLayer, SafetyLimits, Verdict

HIGH = np.array([3.0, 3.0, 2.0, 0.3])
FENCE = np.array([[-85.0, 85.0], [-85.0, 85.0], [-np.inf, 15.0]])
INSIDE = np.array([0.0, 0.0, 5.0])


@pytest.fixture
def layer():
    return SafetyLayer(SafetyLimits(-HIGH, HIGH, FENCE))


def check(layer, action=(1.0, 0.0, 0.0, 0.1), depth_age=0.05, state_age=0.05, hb_age=0.5, pos=INSIDE):
    return layer.check(np.array(action, dtype=float), depth_age, state_age, hb_age, pos)


def test_a_good_action_passes_unchanged(layer):
    d = check(layer)
    assert d.verdict is Verdict.POLICY and np.array_equal(d.action, [1.0, 0.0, 0.0, 0.1])


def test_out_of_range_is_clamped_to_the_action_ranges(layer):
    d = check(layer, action=(5.0, -4.0, 3.0, -1.0))
    assert d.verdict is Verdict.CLAMP
    assert np.array_equal(d.action, [3.0, -3.0, 2.0, -0.3])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_becomes_zero_velocity_hold(layer, bad):
    d = check(layer, action=(1.0, bad, 0.0, 0.0))
    assert d.verdict is Verdict.BRAKE and np.array_equal(d.action, np.zeros(4))
    assert "not finite" in d.reason


def test_stale_depth_brakes(layer):
    d = check(layer, depth_age=0.31)
    assert d.verdict is Verdict.BRAKE and np.array_equal(d.action, np.zeros(4)) and "depth" in d.reason
    assert check(layer, depth_age=0.29).verdict is Verdict.POLICY


def test_stale_vehicle_state_brakes(layer):
    d = check(layer, state_age=0.51)
    assert d.verdict is Verdict.BRAKE and "vehicle state" in d.reason
    assert check(layer, state_age=0.49).verdict is Verdict.POLICY


def test_heartbeat_loss_stops_commanding(layer):
    d = check(layer, hb_age=2.1)
    assert d.verdict is Verdict.STOP and d.action is None and "heartbeat" in d.reason
    assert check(layer, hb_age=1.9).verdict is Verdict.POLICY


@pytest.mark.parametrize("pos", [(86.0, 0, 5), (0, -85.5, 5), (0, 0, 15.2)])
def test_leaving_the_geofence_brakes_and_lands(layer, pos):
    d = check(layer, pos=np.array(pos, dtype=float))
    assert d.verdict is Verdict.LAND and np.array_equal(d.action, np.zeros(4)) and "geofence" in d.reason


def test_the_most_severe_rule_wins(layer):
    everything_wrong = dict(action=(np.nan, 9, 9, 9), depth_age=5.0, state_age=5.0, hb_age=5.0,
                            pos=np.array([100.0, 0, 5]))
    assert check(layer, **everything_wrong).verdict is Verdict.STOP
    everything_wrong["hb_age"] = 0.1
    assert check(layer, **everything_wrong).verdict is Verdict.LAND
    everything_wrong["pos"] = INSIDE
    assert check(layer, **everything_wrong).verdict is Verdict.BRAKE


def test_unknown_position_does_not_trip_the_fence(layer):
    assert check(layer, pos=np.full(3, np.nan)).verdict is Verdict.POLICY

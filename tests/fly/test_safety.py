"""The safety layer, path by path, on a manual clock: each rule alone, and the order in which they win."""

import numpy as np
import pytest

from dprl_flight.config import FlyConfig
from dprl_flight.fly.clock import ManualClock
from dprl_flight.fly.safety import SafetyLayer, SafetyLimits, Verdict

HIGH = np.array([3.0, 3.0, 2.0, 0.3])
FENCE = np.array([[-85.0, 85.0], [-85.0, 85.0], [-np.inf, 15.0]])
INSIDE = np.array([0.0, 0.0, 5.0])


@pytest.fixture
def layer():
    return SafetyLayer(SafetyLimits.from_config(FlyConfig(), -HIGH, HIGH, FENCE), ManualClock(100.0))


def check(layer, action=(1.0, 0.0, 0.0, 0.1), depth_age=0.05, state_age=0.05, hb_age=0.5, pos=INSIDE,
          vel=(1.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0):
    now = layer.clock.monotonic()
    return layer.check(np.array(action, dtype=float), depth_t=now - depth_age, state_t=now - state_age,
                       heartbeat_t=now - hb_age, position=pos, velocity=np.array(vel, dtype=float), yaw=yaw,
                       yaw_rate=yaw_rate)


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


def test_malformed_action_is_a_verdict_not_an_exception(layer):
    for action in ([1.0, 2.0], "fast", None):
        now = layer.clock.monotonic()
        d = layer.check(action, depth_t=now, state_t=now, heartbeat_t=now, position=INSIDE, velocity=np.zeros(3))
        assert d.verdict is Verdict.BRAKE, action


def test_stale_depth_brakes(layer):
    d = check(layer, depth_age=0.31)
    assert d.verdict is Verdict.BRAKE and np.array_equal(d.action, np.zeros(4)) and "depth" in d.reason
    assert check(layer, depth_age=0.29).verdict is Verdict.POLICY
    assert check(layer, depth_age=np.inf).verdict is Verdict.BRAKE  # never received


def test_stale_vehicle_state_brakes(layer):
    d = check(layer, state_age=0.51)
    assert d.verdict is Verdict.BRAKE and "vehicle state" in d.reason
    assert check(layer, state_age=0.49).verdict is Verdict.POLICY


def test_ages_follow_the_injected_clock(layer):
    now = layer.clock.monotonic()
    kwargs = dict(depth_t=now, state_t=now, heartbeat_t=now, position=INSIDE, velocity=np.zeros(3))
    assert layer.check(np.zeros(4), **kwargs).verdict is Verdict.POLICY
    layer.clock.advance(0.35)  # the same inputs, 0.35 s later: the depth has gone stale
    d = layer.check(np.zeros(4), **kwargs)
    assert d.verdict is Verdict.BRAKE and "depth is 0.35 s old" in d.reason


def test_heartbeat_loss_stops_commanding_after_several_missed_heartbeats(layer):
    # MAVLink's guidance: a link is lost after ~3-5 missed 1 Hz heartbeats; two lost ones must not end a flight
    assert check(layer, hb_age=2.5).verdict is Verdict.POLICY
    assert check(layer, hb_age=4.9).verdict is Verdict.POLICY
    d = check(layer, hb_age=5.1)
    assert d.verdict is Verdict.STOP and d.action is None and "heartbeat" in d.reason


@pytest.mark.parametrize("pos", [(86.0, 0, 5), (0, -85.5, 5), (0, 0, 15.2)])
def test_leaving_the_geofence_brakes_and_lands(layer, pos):
    d = check(layer, pos=np.array(pos, dtype=float))
    assert d.verdict is Verdict.LAND and np.array_equal(d.action, np.zeros(4)) and "geofence" in d.reason


def test_the_most_severe_rule_wins(layer):
    everything_wrong = dict(action=(np.nan, 9, 9, 9), depth_age=5.0, state_age=5.0, hb_age=9.0,
                            pos=np.array([100.0, 0, 5]), vel=(np.nan, 0, 0))
    assert check(layer, **everything_wrong).verdict is Verdict.STOP
    everything_wrong["hb_age"] = 0.1
    d = check(layer, **everything_wrong)
    assert d.verdict is Verdict.BRAKE and "velocity not finite" in d.reason
    everything_wrong["vel"] = (0.0, 0.0, 0.0)
    assert check(layer, **everything_wrong).verdict is Verdict.LAND
    everything_wrong["pos"] = INSIDE
    assert check(layer, **everything_wrong).verdict is Verdict.BRAKE


@pytest.mark.parametrize("field, value, words", [
    ("vel", (np.nan, 0.0, 0.0), "velocity not finite"),
    ("pos", (np.nan, np.nan, np.nan), "position not finite"),
    ("yaw", np.inf, "yaw/yaw rate not finite"),
    ("yaw_rate", np.nan, "yaw/yaw rate not finite"),
    ("vel", (45.0, 0.0, 0.0), "implausible vehicle speed"),
    ("pos", (1_415_075.0, 0.0, 5.0), "implausible vehicle position"),
])
def test_a_bad_vehicle_state_brakes_before_anything_else_but_link_loss(layer, field, value, words):
    d = check(layer, **{field: np.array(value, dtype=float) if isinstance(value, tuple) else value})
    assert d.verdict is Verdict.BRAKE and np.array_equal(d.action, np.zeros(4)) and words in d.reason, d


# ------------------------------------------------------------------------------------ floor and ceiling


@pytest.fixture
def floored():
    """The layer with its floor at 1 m and its ceiling at 14 m (the fence's 15 m top less fly.ceiling_margin)."""
    limits = SafetyLimits.from_config(FlyConfig(), -HIGH, HIGH, FENCE)
    limits.floor_z = 1.0
    return SafetyLayer(limits, ManualClock(100.0))


def test_the_floor_limits_descent_to_the_height_left_over_the_approach_time(floored):
    assert floored.limits.ceiling_z == 14.0 and floored.limits.approach_s == 2.0
    # high above the floor a full descent passes; 2 m above it at most (2 m) / (2 s) = 1 m/s down
    assert check(floored, action=(1.0, 0.0, -2.0, 0.0), pos=(0.0, 0.0, 6.0)).verdict is Verdict.POLICY
    d = check(floored, action=(1.0, 0.5, -2.0, 0.1), pos=(0.0, 0.0, 3.0))
    assert d.verdict is Verdict.FLOOR and "floor 1.00 m" in d.reason
    assert np.allclose(d.action, [1.0, 0.5, -1.0, 0.1])  # only the vertical part changes
    # at and below the floor: no descent at all; climbing is untouched
    for z in (1.0, 0.4, -3.0):
        d = check(floored, action=(0.0, 0.0, -0.3, 0.0), pos=(0.0, 0.0, z))
        assert d.verdict is Verdict.FLOOR and d.action[2] == 0.0, z
    assert check(floored, action=(0.0, 0.0, 1.5, 0.0), pos=(0.0, 0.0, 0.4)).verdict is Verdict.POLICY


def test_the_floor_applies_to_the_clamped_action_and_outranks_the_clamp(floored):
    d = check(floored, action=(5.0, 0.0, -9.0, 0.0), pos=(0.0, 0.0, 2.0))
    assert d.verdict is Verdict.FLOOR and np.allclose(d.action, [3.0, 0.0, -0.5, 0.0])


def test_the_ceiling_limits_climbing_under_the_fence_top(floored):
    d = check(floored, action=(0.0, 0.0, 2.0, 0.0), pos=(0.0, 0.0, 13.0))
    assert d.verdict is Verdict.CEILING and np.isclose(d.action[2], 0.5) and "ceiling 14.00 m" in d.reason
    assert check(floored, action=(0.0, 0.0, -2.0, 0.0), pos=(0.0, 0.0, 14.5)).verdict is Verdict.POLICY


def test_floor_and_ceiling_switched_off():
    limits = SafetyLimits.from_config(FlyConfig(ceiling=False), -HIGH, HIGH, FENCE)  # floor_z stays -inf
    layer = SafetyLayer(limits, ManualClock(100.0))
    assert check(layer, action=(0.0, 0.0, -2.0, 0.0), pos=(0.0, 0.0, 0.3)).verdict is Verdict.POLICY
    assert check(layer, action=(0.0, 0.0, 2.0, 0.0), pos=(0.0, 0.0, 14.9)).verdict is Verdict.POLICY


# --------------------------------------------------------------------- the vehicle's reports, checked for sense


def sample(layer, t, pos, vel=(0.0, 0.0, 0.0), action=(1.0, 0.0, 0.0, 0.0), **kw):
    """One tick on a position sample stamped t (the layer's clock set to it)."""
    layer.clock.now = t
    return layer.check(np.array(action, dtype=float), depth_t=t, state_t=t, heartbeat_t=t, position=np.array(pos, float),
                       velocity=np.array(vel, dtype=float), position_t=t, **kw)


def test_a_position_jump_and_back_brakes_on_the_jump_only(layer):
    """The probe: a 50 m jump and back within 50 ms. Positions that follow the velocity pass; the jump is `jump`."""
    t, x = 100.0, 0.0
    for _ in range(5):  # 2 m/s east, consistent samples 0.1 s apart
        assert sample(layer, t, (x, 0.0, 5.0), vel=(2.0, 0.0, 0.0)).verdict is Verdict.POLICY
        t, x = t + 0.1, x + 0.2
    d = sample(layer, t, (x + 50.0, 0.0, 5.0), vel=(2.0, 0.0, 0.0))
    assert d.verdict is Verdict.JUMP and np.array_equal(d.action, np.zeros(4)) and "position jump: 50.0 m" in d.reason
    # asked again about the same sample (the bridge asks state_problem, then check): the same answer
    assert layer.state_problem((x + 50.0, 0.0, 5.0), (2.0, 0.0, 0.0), 0.0, 0.0, position_t=t).verdict is Verdict.JUMP
    # 50 ms later the report is back where the velocity says: plausible against the last plausible sample
    assert sample(layer, t + 0.05, (x + 0.1, 0.0, 5.0), vel=(2.0, 0.0, 0.0)).verdict is Verdict.POLICY


def test_a_jump_that_persists_becomes_the_new_reference(layer):
    """An estimator reset moves the position for good: braked for position_jump_reset_s, then accepted."""
    assert layer.limits.position_jump_reset_s == 1.0 and layer.limits.max_position_jump == 1.5
    assert sample(layer, 100.0, (0.0, 0.0, 5.0)).verdict is Verdict.POLICY
    verdicts = [sample(layer, 100.0 + 0.1 * k, (20.0, 0.0, 5.0)).verdict for k in range(1, 14)]
    assert verdicts[:10] == [Verdict.JUMP] * 10 and verdicts[-1] is Verdict.POLICY, verdicts
    # a small disagreement (velocity noise, a late sample) is no jump
    assert sample(layer, 102.0, (21.0, 0.0, 5.0), vel=(0.0, 0.0, 0.0)).verdict is Verdict.POLICY


def test_without_sample_times_there_is_no_jump_rule(layer):
    """check() without position_t (a caller that cannot tell samples apart) judges each state alone."""
    assert check(layer, pos=(0.0, 0.0, 5.0)).verdict is Verdict.POLICY
    assert check(layer, pos=(60.0, 0.0, 5.0)).verdict is Verdict.POLICY


def test_a_height_under_the_ground_while_flying_is_below_ground(floored):
    """The probe: LOCAL_POSITION_NED z = +3 m (3 m under the take-off point) while flying."""
    floored.limits.ground_z = 0.0
    d = sample(floored, 100.0, (0.0, 0.0, -3.0), flying=True)
    assert d.verdict is Verdict.BELOW_GROUND and np.array_equal(d.action, np.zeros(4)) and "-3.00 m" in d.reason
    # within the margin (an estimate that sags a little on the ground) it is no verdict of its own; not flying: none
    assert sample(floored, 100.1, (0.0, 0.0, -0.9), flying=True).verdict is not Verdict.BELOW_GROUND
    assert floored.state_problem((0.0, 0.0, -3.0), (0.0, 0.0, 0.0), 0.0, 0.0, flying=False) is None


def test_under_the_floor_the_vehicle_climbs_back_and_stops_moving_sideways(floored):
    floored.limits.ground_z = 0.0
    d = sample(floored, 100.0, (0.0, 0.0, 0.6), action=(3.0, 1.0, -2.0, 0.3), flying=True)
    assert d.verdict is Verdict.BELOW_FLOOR and "0.40 m under the floor" in d.reason
    assert np.allclose(d.action, [0.0, 0.0, 0.2, 0.0])  # (1.0 - 0.6) / 2 s = 0.2 m/s, the minimum climb
    d = sample(floored, 100.1, (0.0, 0.0, -0.5), action=(0.0, 0.0, 0.0, 0.0), flying=True)
    assert d.verdict is Verdict.BELOW_FLOOR and np.isclose(d.action[2], 0.75)
    # within below_floor_margin the floor rule alone acts: no descent, the rest as the policy says
    d = sample(floored, 100.2, (0.0, 0.0, 0.8), action=(1.0, 0.0, -1.0, 0.0), flying=True)
    assert d.verdict is Verdict.FLOOR and np.allclose(d.action, [1.0, 0.0, 0.0, 0.0])


def test_a_tilt_beyond_the_limit_for_longer_than_a_moment_brakes(layer):
    steep, level = np.radians(70.0), 0.02
    for k in range(6):  # 70 deg of roll for 0.5 s: tolerated (a gust, a flip being corrected)
        assert sample(layer, 100.0 + 0.1 * k, INSIDE, roll=steep, pitch=level).verdict is Verdict.POLICY, k
    d = sample(layer, 100.6, INSIDE, roll=level, pitch=-steep)
    assert d.verdict is Verdict.TILT and np.array_equal(d.action, np.zeros(4)) and "70 deg" in d.reason
    assert sample(layer, 100.7, INSIDE, roll=level, pitch=level).verdict is Verdict.POLICY  # level again
    # the fence outranks a tilt (no sample time: no jump rule)
    for t in (101.0, 101.6):
        layer.clock.now = t
        d = layer.check(np.zeros(4), depth_t=t, state_t=t, heartbeat_t=t, position=np.array([90.0, 0.0, 5.0]),
                        velocity=np.zeros(3), roll=steep, pitch=level)
    assert d.verdict is Verdict.LAND


@pytest.mark.parametrize("key, value", [("max_position_jump", 0.0), ("position_jump_reset_s", -1.0),
                                        ("max_tilt_deg", 0.0), ("max_tilt_time", 0.0),
                                        ("below_ground_margin", -0.1), ("below_floor_margin", -1.0)])
def test_the_consistency_rules_config_is_checked(key, value):
    from dprl_flight.config import ConfigError, FlightConfig

    with pytest.raises(ConfigError, match=f"fly.{key}"):
        FlightConfig(fly=FlyConfig(**{key: value})).validate()

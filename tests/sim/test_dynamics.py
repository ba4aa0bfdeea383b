"""Light multirotor model: step responses, acceleration limit, frames, yaw, latency, wrapping."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dprl_flight.config import DynamicsConfig
from dprl_flight.sim.dynamics import MultirotorModel

# the lag arithmetic below is checked at round numbers, without the fitted defaults' velocity dead time
PLAIN = DynamicsConfig(velocity_time_constant=0.3, vertical_time_constant=0.3, yaw_rate_time_constant=0.15,
                       max_acceleration=4.0, max_vertical_acceleration=4.0, max_yaw_acceleration=2.0, velocity_delay=0.0)
FREE = dataclasses.replace(PLAIN, max_acceleration=1e6, max_vertical_acceleration=1e6,
                           max_yaw_acceleration=1e6)  # lags only, no binding limits


def _model(cfg: DynamicsConfig, n=1, yaw=0.0):
    m = MultirotorModel(cfg, n)
    m.reset(np.arange(n), np.tile([0.0, 0.0, 5.0], (n, 1)), np.full(n, yaw))
    return m


def _hold(m: MultirotorModel, action, steps: int):
    a = np.tile(np.asarray(action, dtype=np.float64), (m.position.shape[0], 1))
    for _ in range(steps):
        m.step(a)


def test_reset_and_ranges():
    # the command ranges themselves are observation.command_bounds (tests/test_observation.py)
    m = _model(PLAIN, n=2, yaw=0.5)
    np.testing.assert_array_equal(m.position, [[0, 0, 5], [0, 0, 5]])
    np.testing.assert_array_equal(m.velocity, 0)
    np.testing.assert_array_equal(m.yaw, 0.5)


def test_step_response_time_constant():
    cfg = dataclasses.replace(FREE, action_frame="world")
    m = _model(cfg)
    tau = cfg.velocity_time_constant
    steps_tau = round(tau / cfg.dt)
    assert steps_tau * cfg.dt == pytest.approx(tau)
    _hold(m, [2, 0, 0, 0], steps_tau)
    # first-order lag: 1 - e^-1 = 63.2 % at t = tau (Euler with h = tau/30 gives 63.8 %)
    assert m.velocity[0, 0] / 2.0 == pytest.approx(1 - math.exp(-1), abs=0.01)
    _hold(m, [2, 0, 0, 0], 30 - steps_tau)  # 3 s in total
    assert m.velocity[0, 0] == pytest.approx(2.0, rel=0.02)
    np.testing.assert_allclose(m.velocity[0, 1:], 0, atol=1e-12)
    # the position is the integral of the response: about 2 * (3 - tau) m
    assert m.position[0, 0] == pytest.approx(2 * (3 - tau), rel=0.02)
    np.testing.assert_allclose(m.position[0, 1:], [0, 5], atol=1e-12)


def test_step_response_exact_discrete():
    cfg = dataclasses.replace(FREE, action_frame="world")
    m = _model(cfg)
    m.step(np.array([[2.0, 0, -1.0, 0]]))
    h = cfg.dt / cfg.substeps
    k = np.arange(1, cfg.substeps + 1)
    v = 1 - (1 - h / cfg.velocity_time_constant) ** k
    assert m.velocity[0, 0] == pytest.approx(2 * v[-1], rel=1e-12)
    assert m.velocity[0, 2] == pytest.approx(-v[-1], rel=1e-12)
    assert m.position[0, 0] == pytest.approx(2 * h * v.sum(), rel=1e-12)  # semi-implicit Euler
    assert m.position[0, 2] == pytest.approx(5 - h * v.sum(), rel=1e-12)


def test_acceleration_limit_binding():
    cfg = dataclasses.replace(PLAIN, action_frame="world")
    assert 2.0 / cfg.velocity_time_constant > cfg.max_acceleration  # the limit binds at the start
    m = _model(cfg)
    m.step(np.array([[2.0, 0, 0, 0]]))
    # (2 - v) / tau > a_max while v < 0.8: the whole first action accelerates at exactly a_max
    assert m.velocity[0, 0] == pytest.approx(cfg.max_acceleration * cfg.dt, rel=1e-12)
    h = cfg.dt / cfg.substeps
    assert m.position[0, 0] == pytest.approx(cfg.max_acceleration * h * h * sum(range(1, cfg.substeps + 1)))


def test_acceleration_limit_is_on_the_horizontal_norm_and_the_vertical_apart():
    cfg = dataclasses.replace(PLAIN, action_frame="world", substeps=1, velocity_time_constant=0.3,
                              vertical_time_constant=0.3, max_acceleration=4.0, max_vertical_acceleration=3.0)
    m = _model(cfg)
    m.step(np.array([[3.0, 3.0, 2.0, 0]]))
    acc = m.velocity[0] / cfg.dt
    assert np.linalg.norm(acc[:2]) == pytest.approx(4.0)
    np.testing.assert_allclose(acc[:2] / np.linalg.norm(acc[:2]), np.array([1, 1]) / math.sqrt(2))
    assert acc[2] == pytest.approx(3.0)  # 2 / 0.3 = 6.7 m/s^2 asked, the vertical limit given


def test_heading_frame_rotates_command():
    m = _model(dataclasses.replace(PLAIN, action_frame="heading"), yaw=math.pi / 2)
    _hold(m, [1, 0, 0, 0], 20)
    assert m.position[0, 1] > 1.0  # forward = world +y
    assert abs(m.position[0, 0]) < 1e-9
    assert m.velocity[0, 1] == pytest.approx(1.0, rel=0.01)
    # lateral command (+y = left): at yaw pi/2, left is world -x
    m = _model(dataclasses.replace(PLAIN, action_frame="heading"), yaw=math.pi / 2)
    _hold(m, [0, 1, 0, 0], 20)
    assert m.position[0, 0] < -1.0 and abs(m.position[0, 1]) < 1e-9


def test_world_frame_ignores_yaw():
    m = _model(dataclasses.replace(PLAIN, action_frame="world"), yaw=math.pi / 2)
    _hold(m, [1, 0, 0, 0], 20)
    assert m.position[0, 0] > 1.0
    assert abs(m.position[0, 1]) < 1e-9


def test_command_to_world():
    m = _model(dataclasses.replace(PLAIN, action_frame="heading"), n=2)
    m.yaw[:] = [math.pi / 2, -math.pi / 4]
    out = m.command_to_world(np.array([[1.0, 0, 0.5, 0.1], [1.0, 1.0, 0, -0.1]]))
    np.testing.assert_allclose(out, [[0, 1, 0.5, 0.1], [math.sqrt(2), 0, 0, -0.1]], atol=1e-12)


def test_yaw_rate_integrates():
    m = _model(PLAIN)
    _hold(m, [0, 0, 0, 0.3], 30)  # 3 s
    assert m.yaw_rate[0] == pytest.approx(0.3, rel=0.01)
    # the lag (tau 0.15 s) costs about 0.3 * 0.15 rad against an instant response
    assert m.yaw[0] == pytest.approx(0.3 * 3.0 - 0.3 * 0.15, abs=0.01)
    np.testing.assert_allclose(m.position[0], [0, 0, 5], atol=1e-12)
    y0 = m.yaw[0]
    _hold(m, [0, 0, 0, 0.3], 1)
    assert m.yaw[0] - y0 == pytest.approx(0.03, rel=0.01)
    m = _model(PLAIN)
    _hold(m, [0, 0, 0, -0.3], 30)
    assert m.yaw[0] == pytest.approx(-(0.3 * 3.0 - 0.3 * 0.15), abs=0.01)


def test_yaw_acceleration_limit():
    cfg = dataclasses.replace(PLAIN, max_yaw_acceleration=0.5)
    m = _model(cfg)
    m.step(np.array([[0, 0, 0, 0.3]]))
    assert m.yaw_rate[0] == pytest.approx(0.5 * cfg.dt, rel=1e-12)


def test_latency_first_part_uses_previous_command():
    cfg = dataclasses.replace(FREE, action_frame="world", latency=0.05)
    m = _model(cfg)
    h = cfg.dt / cfg.substeps
    n_lat = round(cfg.latency / h)
    assert n_lat == 5
    a = 1 - h / cfg.velocity_time_constant
    m.step(np.array([[2.0, 0, 0, 0]]))  # the previous command was rest
    k = np.arange(1, cfg.substeps - n_lat + 1)
    v = 2 * (1 - a**k)
    assert m.velocity[0, 0] == pytest.approx(v[-1], rel=1e-12)
    assert m.position[0, 0] == pytest.approx(h * v.sum(), rel=1e-12)
    # second action: command 0; the first 5 substeps still track 2 m/s, then decay toward 0
    v0, x0 = m.velocity[0, 0], m.position[0, 0]
    m.step(np.array([[0.0, 0, 0, 0]]))
    vs = []
    v_ = v0
    for s in range(cfg.substeps):
        cmd = 2.0 if s < n_lat else 0.0
        v_ += (cmd - v_) / cfg.velocity_time_constant * h
        vs.append(v_)
    assert m.velocity[0, 0] == pytest.approx(vs[-1], rel=1e-12)
    assert m.position[0, 0] == pytest.approx(x0 + h * sum(vs), rel=1e-12)


def test_latency_zero_vs_positive_differ():
    a = _model(dataclasses.replace(FREE, action_frame="world", latency=0.0))
    b = _model(dataclasses.replace(FREE, action_frame="world", latency=0.05))
    a.step(np.array([[2.0, 0, 0, 0]]))
    b.step(np.array([[2.0, 0, 0, 0]]))
    assert b.position[0, 0] < a.position[0, 0]


def test_yaw_wrapped():
    m = _model(PLAIN)
    m.yaw[0] = math.pi - 0.001
    m.yaw_rate[0] = 0.3
    m.step(np.array([[0, 0, 0, 0.3]]))
    assert -math.pi <= m.yaw[0] < math.pi
    assert m.yaw[0] == pytest.approx(-math.pi - 0.001 + 0.03, abs=1e-9)
    m.yaw[0] = -math.pi + 0.001
    m.yaw_rate[0] = -0.3
    m.step(np.array([[0, 0, 0, -0.3]]))
    assert -math.pi <= m.yaw[0] < math.pi
    assert m.yaw[0] == pytest.approx(math.pi + 0.001 - 0.03, abs=1e-9)
    # many turns stay wrapped
    _hold(m, [0, 0, 0, 0.3], 300)
    assert -math.pi <= m.yaw[0] < math.pi


def test_batch_independent():
    cfg = dataclasses.replace(PLAIN, action_frame="heading")
    m = MultirotorModel(cfg, 3)
    m.reset(np.arange(3), np.zeros((3, 3)) + [0, 0, 5], np.array([0.0, 1.0, -2.0]))
    acts = np.array([[1.0, 0, 0, 0], [0, 2, 0.5, 0.1], [-3, 0, -2, -0.3]])
    for _ in range(5):
        m.step(acts)
    for i in range(3):
        s = MultirotorModel(cfg, 1)
        s.reset([0], [[0, 0, 5]], [m.yaw[i] * 0 + [0.0, 1.0, -2.0][i]])
        for _ in range(5):
            s.step(acts[i:i + 1])
        np.testing.assert_allclose(s.position[0], m.position[i], rtol=1e-12)
        assert s.yaw[0] == pytest.approx(m.yaw[i])


def test_registry_builds_the_light_backend_and_names_an_unknown_one():
    from dprl_flight.sim.dynamics import BACKENDS, DynamicsBackend, backend_class, make_dynamics

    assert set(BACKENDS) >= {"light", "jsbsim"}
    m = make_dynamics(PLAIN, 2)
    assert type(m) is MultirotorModel and isinstance(m, DynamicsBackend)
    with pytest.raises(ValueError, match="dynamics.backend"):
        backend_class("nope")


def test_light_backend_reports_level_attitude_yaw_rate_and_contact():
    m = MultirotorModel(PLAIN, 2)
    m.reset(slice(0, 2), np.array([[0.0, 0.0, 5.0], [1.0, 2.0, 0.0]]), np.array([0.5, -1.0]))
    m.step(np.array([[0.0, 0.0, 0.0, 0.3], [0.0, 0.0, 0.0, 0.0]]))
    np.testing.assert_array_equal(m.attitude[:, :2], 0.0)
    np.testing.assert_array_equal(m.attitude[:, 2], m.yaw)
    np.testing.assert_array_equal(m.body_rates[:, 2], -m.yaw_rate)  # FRD: counter-clockwise is negative r
    assert m.ground_contact.tolist() == [False, True]


def test_step_response_and_settling_time_of_the_light_backend():
    from dprl_flight.sim.dynamics import settling_time, step_response

    cfg = dataclasses.replace(FREE, action_frame="world")
    r = step_response(cfg, [2.0, 0.0, 0.0, 0.0], 3.0)
    assert r["velocity"].shape == (30, 3) and r["t"][-1] == pytest.approx(3.0)
    # a first-order lag of tau 0.3 s enters the 10 % band at tau * ln(10) = 0.69 s: the action ending at 0.7 s
    assert settling_time(r["t"], r["velocity"][:, 0], 2.0) == pytest.approx(0.7)
    assert settling_time(np.array([0.1, 0.2]), np.array([0.0, 0.0]), 1.0) == math.inf


def test_light_backend_stop_settle_on_ground_and_set_dt_for_the_sitl():
    """The SITL's hooks (issue 16): nothing outside the backend writes into its arrays."""
    from dprl_flight.sim.dynamics import make_dynamics

    m = make_dynamics(DynamicsConfig(action_frame="world"), 2, ground="land")
    assert type(m) is MultirotorModel and not m.has_attitude and m.rest_height == 0.0
    m.reset(slice(0, 2), np.array([[0.0, 0.0, 0.01], [1.0, 2.0, 3.0]]), np.array([0.0, 0.0]))
    for _ in range(3):
        m.step(np.array([[1.0, 0.0, -2.0, 0.5], [1.0, 0.0, 0.0, 0.5]]))
    assert m.position[0, 2] < 0.0
    assert m.settle_on_ground(0, 0.0) and not m.settle_on_ground(1, 0.0)
    assert m.position[0, 2] == 0.0 and m.velocity[0, 2] == 0.0 and m.velocity[0, 0] > 0.0
    before = m.position[1].copy()
    m.stop(1)
    assert np.all(m.velocity[1] == 0.0) and m.yaw_rate[1] == 0.0 and np.all(m.command_world[1] == 0.0)
    np.testing.assert_array_equal(m.position[1], before)
    m.set_dt(0.02, substeps=2)
    assert m.cfg.dt == 0.02 and m.cfg.substeps == 2
    for _ in range(6):  # 0.12 s: past the velocity dead time (0.09 s)
        m.step(np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]]))
    assert m.history.shape[1] == 6  # 0.09 s of delay at 0.02 s actions
    assert m.velocity[1, 2] > 0.0 and m.position[1, 2] > 3.0
    with pytest.raises(ValueError, match="ground"):
        make_dynamics(PLAIN, 1, ground="bounce")

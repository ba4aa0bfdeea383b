"""The light model's sim-to-real parts (issue 16): the attitude model (tilt from the tracking acceleration), the
velocity dead time and link latency (also longer than one action), and per-episode domain randomisation of the
dynamics, the camera mount and the sensor model, with evaluations flying the nominal values."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dprl_flight.config import Config, ConfigError, DynamicsConfig, load_config
from dprl_flight.sim.camera import BatchCamera, render_depth
from dprl_flight.sim.dynamics import G, MultirotorModel

WORLD = DynamicsConfig(action_frame="world")


def _fly(cfg, command, steps, n=1, yaw=0.0):
    m = MultirotorModel(cfg, n)
    m.reset(np.arange(n), np.tile([0.0, 0.0, 20.0], (n, 1)), np.full(n, yaw))
    rows = []
    for _ in range(steps):
        m.step(np.tile(np.asarray(command, dtype=np.float64), (n, 1)))
        rows.append((m.velocity.copy(), m.attitude.copy(), m.body_rates.copy()))
    return m, rows


def test_the_attitude_model_tilts_nose_down_to_accelerate_forward_and_levels_when_the_speed_is_reached():
    cfg = dataclasses.replace(WORLD, attitude_model=True)
    m, rows = _fly(cfg, [3.0, 0.0, 0.0, 0.0], 40)
    pitch = np.array([a[0, 1] for _, a, _ in rows])
    # accelerating at the limit: the tilt whose thrust gives a_max, atan(a_max / g), nose down (pitch < 0)
    assert pitch.min() == pytest.approx(-math.atan(cfg.max_acceleration / G), abs=math.radians(0.5))
    assert abs(pitch[-1]) < math.radians(0.2) and m.velocity[0, 0] == pytest.approx(3.0, abs=0.01)
    assert all(abs(a[0, 0]) < 1e-12 for _, a, _ in rows)  # no roll for a forward step
    # body rate q follows the pitch's change (small angles): negative while tilting down
    assert rows[0][2][0, 1] < 0


def test_the_attitude_model_rolls_toward_a_sideways_acceleration_in_the_heading_frame():
    """Facing +y (yaw 90 deg), a world +x velocity is to the vehicle's right: roll positive (right side down);
    world -x is to its left: roll negative."""
    cfg = dataclasses.replace(WORLD, attitude_model=True)
    _, right = _fly(cfg, [2.0, 0.0, 0.0, 0.0], 3, yaw=math.pi / 2)
    _, left = _fly(cfg, [-2.0, 0.0, 0.0, 0.0], 3, yaw=math.pi / 2)
    assert right[-1][1][0, 0] > math.radians(10) and abs(right[-1][1][0, 1]) < 1e-9
    assert left[-1][1][0, 0] == pytest.approx(-right[-1][1][0, 0])


def test_without_the_attitude_model_roll_and_pitch_stay_zero():
    _, rows = _fly(WORLD, [3.0, 2.0, 1.0, 0.3], 10)
    assert all(np.all(a[:, :2] == 0.0) and np.all(r[:, :2] == 0.0) for _, a, r in rows)


def test_the_velocity_dead_time_delays_velocity_but_not_the_yaw_rate():
    cfg = dataclasses.replace(WORLD, velocity_delay=0.05, substeps=10)
    late = MultirotorModel(cfg, 1)
    at_once = MultirotorModel(dataclasses.replace(cfg, velocity_delay=0.0), 1)
    for m in (late, at_once):
        m.reset(np.arange(1), np.array([[0.0, 0.0, 5.0]]), np.zeros(1))
        m.step(np.array([[2.0, 0.0, 0.0, 0.3]]))
    # the new command acts for the last 5 of 10 substeps only
    ref = MultirotorModel(dataclasses.replace(cfg, velocity_delay=0.0, dt=0.05, substeps=5), 1)
    ref.reset(np.arange(1), np.array([[0.0, 0.0, 5.0]]), np.zeros(1))
    ref.step(np.array([[2.0, 0.0, 0.0, 0.3]]))
    assert late.velocity[0, 0] == pytest.approx(ref.velocity[0, 0], rel=1e-12)
    assert late.velocity[0, 0] < at_once.velocity[0, 0]
    assert late.yaw_rate[0] == at_once.yaw_rate[0]  # the yaw rate has no dead time


@pytest.mark.parametrize("latency", [0.15, 0.25])
def test_a_latency_longer_than_one_action_holds_the_older_commands(latency):
    cfg = dataclasses.replace(WORLD, latency=latency, velocity_delay=0.0)
    m = MultirotorModel(cfg, 1)
    assert m.history.shape[1] == math.ceil(latency / cfg.dt) + 1
    m.reset(np.arange(1), np.array([[0.0, 0.0, 5.0]]), np.zeros(1))
    moved_at = None
    for k in range(5):
        m.step(np.array([[2.0, 0.0, 0.0, 0.3]]))
        if moved_at is None and m.velocity[0, 0] > 0:
            moved_at = k
    assert moved_at == int(latency // cfg.dt)  # the action in which the command starts to act
    assert m.yaw_rate[0] > 0 and moved_at is not None


def test_dynamics_randomisation_draws_per_drone_within_the_ranges_and_only_where_asked():
    cfg = dataclasses.replace(WORLD, time_constant_scale=(0.5, 2.0), acceleration_scale=(0.7, 1.2),
                              thrust_margin_scale=(0.8, 1.1), latency_range=(0.0, 0.05))
    m = MultirotorModel(cfg, 16)
    m.randomize(np.arange(16), np.random.default_rng(3))
    p, nominal = m.params, MultirotorModel.nominal_params(cfg)
    scale = p["tau_v"] / nominal["tau_v"]
    assert np.all((scale >= 0.5) & (scale <= 2.0)) and scale.std() > 0.1
    np.testing.assert_allclose(p["tau_r"] / nominal["tau_r"], scale)  # one factor for every lag
    assert np.all((p["a_xy"] >= 0.7 * nominal["a_xy"]) & (p["a_xy"] <= 1.2 * nominal["a_xy"]))
    assert np.all((p["a_up"] >= 0.8 * nominal["a_up"]) & (p["a_up"] <= 1.1 * nominal["a_up"]))
    assert np.all(p["a_down"] == nominal["a_down"])
    assert np.all((p["latency"] >= 0.0) & (p["latency"] <= 0.05)) and p["latency"].std() > 0
    plain = MultirotorModel(WORLD, 4)
    plain.randomize(np.arange(4), np.random.default_rng(3))
    assert all(np.all(v == nominal_v) for v, nominal_v in zip(plain.params.values(),
                                                               MultirotorModel.nominal_params(WORLD).values()))
    # a weaker drone (slower lags) reaches the commanded speed later
    slow = dataclasses.replace(WORLD, time_constant_scale=(2.0, 2.0))
    _, fast_rows = _fly(WORLD, [2.0, 0, 0, 0], 4)
    m_slow = MultirotorModel(slow, 1)
    m_slow.reset(np.arange(1), np.array([[0.0, 0.0, 20.0]]), np.zeros(1))
    m_slow.randomize(0, np.random.default_rng(0))
    for _ in range(4):
        m_slow.step(np.array([[2.0, 0.0, 0.0, 0.0]]))
    assert m_slow.velocity[0, 0] < fast_rows[-1][0][0, 0]


def test_the_randomisation_fields_are_checked_and_refused_for_the_jsbsim_backend():
    with pytest.raises(ConfigError, match="dynamics.time_constant_scale"):
        load_config(None, ["dynamics.time_constant_scale=[1.5, 1.0]"])
    with pytest.raises(ConfigError, match="dynamics.latency_range"):
        load_config(None, ["dynamics.latency_range=[0.1]"])
    with pytest.raises(ConfigError, match="dynamics.backend"):
        load_config(None, ["dynamics.backend=jsbsim", "dynamics.acceleration_scale=[0.8, 1.2]"])
    with pytest.raises(ConfigError, match="camera.mount_pitch_range_deg"):
        load_config(None, ["camera.mount_pitch_range_deg=[10.0, -10.0]"])
    with pytest.raises(ConfigError, match="noise.stereo_fraction"):
        load_config(None, ["noise.stereo_fraction=0.5"])  # the paper camera has no stereo baseline


def _env(overrides, n=6):
    from dprl_flight.sim.env import NavVectorEnv
    from dprl_flight.sim.world import generate_worlds

    cfg = load_config(None, overrides)
    return NavVectorEnv(cfg, worlds=generate_worlds("paper", range(n), cfg.world))


def _real():
    from dprl_flight.learn.presets import preset_overrides

    return [o for o in preset_overrides("fast-real") if not o.startswith("train.")]


def test_the_env_draws_dynamics_and_mount_per_episode_from_their_own_streams_so_goals_do_not_change():
    real, plain = _env(_real()), _env(["camera.width=50", "camera.height=40"])
    real.reset(seed=5), plain.reset(seed=5)
    np.testing.assert_array_equal(real.goal, plain.goal)  # the randomisation draws from streams of its own
    first_tau, first_mount = real.model.params["tau_v"].copy(), real.camera.mount_pitch.copy()
    assert first_tau.std() > 0 and np.all(np.abs(np.degrees(first_mount)) <= 5.0) and first_mount.std() > 0
    real.reset_drones([2])
    changed = real.model.params["tau_v"] != first_tau
    assert changed.tolist() == [False, False, True, False, False, False]
    assert real.camera.mount_pitch[2] != first_mount[2] and real.camera.mount_pitch[0] == first_mount[0]


def test_a_drawn_mount_pitch_renders_as_that_fixed_mount_pitch():
    env = _env(_real(), n=3)
    env.reset(seed=1)
    cam = env.cfg.camera
    poses = np.concatenate([env.model.position, env.model.yaw[:, None]], axis=1)
    att = np.zeros((3, 3))
    depth = BatchCamera(cam, [w.cylinders for w in env.worlds])
    depth.mount_pitch[:] = env.camera.mount_pitch
    out = depth.render(poses, attitude=att).copy()
    for i in range(3):
        fixed = dataclasses.replace(cam, mount_pitch_deg=float(np.degrees(env.camera.mount_pitch[i])),
                                    mount_pitch_range_deg=())
        np.testing.assert_array_equal(out[i], render_depth(env.worlds[i].cylinders, poses[i], fixed,
                                                           attitude=att[i]))


def test_the_sensor_model_is_drawn_per_episode_and_each_drone_gets_exactly_that_models_image():
    from dprl_flight.sim.noise import NoiseModel

    cfg = load_config(None, _real())
    cam = cfg.camera
    n = 8
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 40.0, (n, cam.height, cam.width)).astype(np.float32)
    seeds = list(range(100, 100 + n))
    no_levels = dataclasses.replace(cfg.noise, level_range=(1.0, 1.0), blur_kernels=())
    mixed = NoiseModel(no_levels, n, seeds, camera=cam)
    assert 0 < mixed.stereo.sum() < n
    outs = {}
    for name, noise in (("mixed", no_levels), ("paper", dataclasses.replace(no_levels, stereo_fraction=0.0)),
                        ("stereo", dataclasses.replace(no_levels, stereo_fraction=0.0, model="stereo"))):
        model = mixed if name == "mixed" else NoiseModel(noise, n, seeds, camera=cam)
        clean, noisy = np.zeros(depth.shape, np.uint8), np.zeros(depth.shape, np.uint8)
        model.apply_depth(depth, cam.max_range, clean, noisy)
        outs[name] = (clean, noisy)
    for i in range(n):
        ref = outs["stereo" if mixed.stereo[i] else "paper"]
        np.testing.assert_array_equal(outs["mixed"][1][i], ref[1][i])
        np.testing.assert_array_equal(outs["mixed"][0][i], ref[0][i])


def test_evaluations_fly_the_nominal_dynamics_mount_and_sensor():
    from dprl_flight.learn.presets import preset_overrides
    from dprl_flight.learn.trainer import eval_config

    cfg = load_config(None, preset_overrides("fast-real"))
    ev = eval_config(cfg)
    assert not ev.dynamics.randomized and ev.camera.mount_pitch_range_deg == () and ev.noise.stereo_fraction == 0
    assert ev.noise.level_range == (1.0, 1.0) and ev.dynamics.attitude_model and ev.camera.mount == "body"
    assert isinstance(ev, Config)

"""NavVectorEnv: spaces, reward terms against the paper's equation 1 by hand, episode ends, autoreset, input checks,
determinism, the depth-based obstacle distance and the privileged information."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dprl_flight.config import Config, ConfigError
from dprl_flight.observation import build_state, decode_depth
from dprl_flight.sim.camera import ray_norms
from dprl_flight.sim.env import CRASH, OUT_OF_AREA, RUNNING, SUCCESS, TIMEOUT, NavVectorEnv
from dprl_flight.sim.world import World, generate_worlds

BOUNDS = [[-85.0, 85.0], [-85.0, 85.0], [0.2, 15.0]]
START = np.array([0.0, 0.0, 5.0])
GOAL = np.array([65.0, 0.0, 5.0])
CYL = np.array([30.0, 10.0, 2.5, 15.0])  # one cylinder beside the start-goal line
ZERO = np.zeros((1, 4))


def _cfg(**kw) -> Config:
    cfg = Config()
    for key, value in kw.items():
        group, name = key.split("__")
        setattr(getattr(cfg, group), name, value)
    return cfg


def empty_world(goal=GOAL) -> World:
    return World(cylinders=np.zeros((0, 4)), bounds=BOUNDS, start=START, goal=goal, name="empty")


def one_cylinder_world() -> World:
    return World(cylinders=CYL[None], bounds=BOUNDS, start=START, goal=GOAL, name="one")


@pytest.fixture(scope="module")
def paper_worlds():
    return generate_worlds("paper", [0, 1], Config().world)


@pytest.fixture(scope="module")
def env_metres():
    return NavVectorEnv(_cfg(reward__progress_form="metres"), worlds=[empty_world()])


@pytest.fixture(scope="module")
def env_goal_dist():
    return NavVectorEnv(_cfg(reward__progress_form="per_goal_distance"), worlds=[empty_world()])


@pytest.fixture(scope="module")
def env_cyl():
    return NavVectorEnv(Config(), worlds=[one_cylinder_world()])


@pytest.fixture(scope="module")
def env_paper(paper_worlds):
    return NavVectorEnv(Config(), worlds=paper_worlds, num_envs=None)


def _place(env, i, position, velocity=(0.0, 0.0, 0.0)):
    env.model.position[i] = position
    env.model.velocity[i] = velocity


def _hover_step(env):
    return env.step(np.zeros((env.num_envs, 4)))


# ------------------------------------------------------------------------------------------ reset


def test_reset_shapes_dtypes(env_paper):
    obs, info = env_paper.reset(seed=3)
    n = env_paper.num_envs
    assert obs["depth"].shape == (n, 1, 80, 100) and obs["depth"].dtype == np.uint8
    assert obs["state"].shape == (n, 8) and obs["state"].dtype == np.float32
    assert np.all(np.abs(obs["state"]) <= 1.0)
    assert obs in env_paper.observation_space
    assert env_paper.single_action_space.shape == (4,)
    np.testing.assert_allclose(env_paper.single_action_space.high, [3, 3, 2, 0.3], rtol=1e-6)
    # drones start at rest at the start, facing the goal, which lies on the 65 m circle at height 5
    p = info["privileged"]
    np.testing.assert_allclose(p["position"], np.tile(START, (n, 1)))
    np.testing.assert_allclose(np.hypot(p["goal"][:, 0], p["goal"][:, 1]), 65.0)
    np.testing.assert_allclose(p["goal"][:, 2], 5.0)
    np.testing.assert_allclose(p["state"][:, 6], 0.0, atol=1e-6)  # yaw deviation 0
    np.testing.assert_allclose(p["velocity"], 0.0)


def test_step_before_reset_raises():
    env = NavVectorEnv(Config(), worlds=[empty_world()])
    with pytest.raises(RuntimeError):
        env.step(ZERO)


# ------------------------------------------------------------------------------------------ reward terms


def _shaped(cfg, r_e, p_p, p_o):
    r = cfg.reward
    return float(np.clip((r.eta_r * r_e - r.eta_p * p_p - r.eta_o * p_o) / r.divisor, -1.0, 1.0))


def test_reward_metres_hand_case(env_metres):
    env = env_metres
    env.reset(seed=0)
    cfg = env.cfg
    assert cfg.reward.divisor == 3.0
    # off the line by 2 m, 1 m above the goal height, 0.5 m along
    _place(env, 0, [0.5, 2.0, 6.0])
    _, reward, term, trunc, info = _hover_step(env)
    d = math.sqrt(64.5**2 + 2.0**2 + 1.0**2)
    r_e = float(np.clip(65.0 - d, -1, 1))
    p_p = 2.0 / 10.0 + 2 * abs(1.0 / 5.0)
    assert info["reward_progress"][0] == pytest.approx(r_e, abs=1e-9)
    assert info["penalty_path"][0] == pytest.approx(p_p, abs=1e-9)
    assert info["penalty_obstacle"][0] == 0.0  # no obstacle within d_s
    assert info["reward_shaped"][0] == pytest.approx(_shaped(cfg, r_e, p_p, 0.0), abs=1e-9)
    assert reward[0] == pytest.approx(_shaped(cfg, r_e, p_p, 0.0), abs=1e-6)
    assert info["goal_distance"][0] == pytest.approx(d)
    assert info["line_distance"][0] == pytest.approx(2.0)
    assert not term[0] and not trunc[0]
    # a 3 m jump toward the goal: the progress is clipped to +1 per step
    d_prev = d
    _place(env, 0, [3.5, 2.0, 6.0])
    _, reward, _, _, info = _hover_step(env)
    d = math.sqrt(61.5**2 + 2.0**2 + 1.0**2)
    assert d_prev - d > 2.9
    assert info["reward_progress"][0] == 1.0
    assert info["reward_shaped"][0] == pytest.approx(min(1.0, (5.0 * 1.0 - 0.5 * p_p) / 3.0), abs=1e-9)
    assert info["reward_shaped"][0] == 1.0  # (5 - 0.3) / 3 > 1: clipped
    # moving away: clipped to -1; far off the line and far from the height: p_p saturates at 1 + 2
    _place(env, 0, [-1.0, -15.0, 14.0])
    _, reward, _, _, info = _hover_step(env)
    assert info["reward_progress"][0] == -1.0
    assert info["penalty_path"][0] == pytest.approx(3.0)
    assert info["reward_shaped"][0] == pytest.approx(max(-1.0, (-5.0 - 1.5) / 3.0))
    assert reward[0] == pytest.approx(-1.0)


def test_reward_per_goal_distance_hand_case(env_goal_dist):
    env = env_goal_dist
    env.reset(seed=0)
    cfg = env.cfg
    assert cfg.reward.divisor == 1.0
    _place(env, 0, [2.0, -1.0, 4.5])
    _, reward, _, _, info = _hover_step(env)
    d = math.sqrt(63.0**2 + 1.0 + 0.25)
    r_e = (65.0 - d) / 65.0  # divided by d_g, not clipped per step
    p_p = 0.1 + 2 * 0.1
    assert info["reward_progress"][0] == pytest.approx(r_e, abs=1e-12)
    assert info["penalty_path"][0] == pytest.approx(p_p, abs=1e-12)
    assert info["reward_shaped"][0] == pytest.approx(5.0 * r_e - 0.5 * p_p, abs=1e-9)
    assert reward[0] == pytest.approx(5.0 * r_e - 0.5 * p_p, abs=1e-6)
    # a big jump is not clipped at 1 m in this form
    d_prev = d
    _place(env, 0, [12.0, -1.0, 4.5])
    _, _, _, _, info = _hover_step(env)
    d = math.sqrt(53.0**2 + 1.0 + 0.25)
    assert info["reward_progress"][0] == pytest.approx((d_prev - d) / 65.0, abs=1e-12)


def test_reward_progress_from_motion(env_metres):
    # one real step of flight toward the goal: the progress equals the distance flown along x
    env = env_metres
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([[3.0, 0.0, 0.0, 0.0]]))
    x = info["privileged"]["position"][0, 0]
    assert x > 0
    assert info["reward_progress"][0] == pytest.approx(x, rel=1e-9)  # on the line: d = 65 - x
    assert info["penalty_path"][0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("gap, expected", [(0.5 + 2.5, None), (2.5, 0.5), (1.75, 0.75), (4.0, 0.0), (5.0, 0.0)])
def test_obstacle_penalty(env_cyl, gap, expected):
    env = env_cyl
    env.reset(seed=0)
    if expected is None:  # d_o = 3: 1 - (3 - 1) / 3
        expected = 1.0 - 2.0 / 3.0
    # straight below the cylinder's centre (y = 10 - 2.5 - gap), on the height of the goal
    pos = [CYL[0], CYL[1] - CYL[2] - gap, 5.0]
    _place(env, 0, pos)
    _, reward, term, _, info = _hover_step(env)
    d_l = abs(pos[1])
    p_p = min(d_l / 10.0, 1.0)
    assert info["privileged"]["obstacle_distance"][0] == pytest.approx(gap)
    assert info["obstacle_distance_used"][0] == pytest.approx(gap)
    assert info["penalty_obstacle"][0] == pytest.approx(expected, abs=1e-12)
    r_e = float(np.clip(info["reward_progress"][0], -1, 1))
    assert info["reward_shaped"][0] == pytest.approx(_shaped(env.cfg, r_e, p_p, expected), abs=1e-9)
    assert not term[0]


@pytest.mark.parametrize("velocity, half_angle, outside", [
    ((3.0, 0.0, 0.0), None, 0.0),  # along the heading: in view
    ((-3.0, 0.0, 0.0), None, 1.0),  # backwards: as far outside as can be
    ((0.0, 3.0, 0.0), None, (90 - 60) / (180 - 60)),  # sideways, 30 deg beyond the 120 deg camera's half-angle
    ((0.0, -3.0, 0.0), None, (90 - 60) / (180 - 60)),
    ((2.0, 2.0, 0.0), None, 0.0),  # 45 deg off: in view
    ((0.0, 3.0, 0.0), 100.0, 0.0),  # a wider cone
    ((-1.0, 0.0, 0.0), 45.0, 1.0),
])
def test_view_penalty_hand_cases(velocity, half_angle, outside):
    """p_v = min(speed / vxy_max, 1) * clip((|b| - c) / (pi - c), 0, 1), b the horizontal flight direction from the
    heading (the drone starts facing +x, the goal), c the view cone's half-angle; eta_v weighs it in the shaped
    reward."""
    cfg = _cfg(reward__eta_v=2.0, reward__view_half_angle_deg=half_angle)
    env = NavVectorEnv(cfg, worlds=[empty_world()])
    env.reset(seed=0)
    _place(env, 0, [10.0, 0.0, 5.0], velocity)
    _, _, _, _, info = _hover_step(env)
    v = info["privileged"]["velocity"][0]
    assert info["privileged"]["yaw"][0] == pytest.approx(0.0, abs=1e-9)
    assert math.atan2(v[1], v[0]) == pytest.approx(math.atan2(velocity[1], velocity[0]), abs=1e-9)
    speed = min(math.hypot(v[0], v[1]) / cfg.dynamics.vxy_max, 1.0)
    assert 0.2 < speed <= 1.0
    assert info["penalty_view"][0] == pytest.approx(speed * outside, abs=1e-9)
    p = info
    expected = np.clip((5.0 * p["reward_progress"][0] - 0.5 * p["penalty_path"][0] - p["penalty_obstacle"][0]
                        - 2.0 * p["penalty_view"][0]) / 3.0, -1.0, 1.0)
    assert p["reward_shaped"][0] == pytest.approx(expected, abs=1e-9)


def test_view_penalty_is_off_by_default_and_its_settings_are_checked():
    env = NavVectorEnv(Config(), worlds=[empty_world()])
    env.reset(seed=0)
    _place(env, 0, [10.0, 0.0, 5.0], (-3.0, 0.0, 0.0))
    _, _, _, _, info = _hover_step(env)
    assert info["penalty_view"][0] > 0.5  # measured, but weighs 0: the paper's reward
    assert info["reward_shaped"][0] == pytest.approx(_shaped(env.cfg, info["reward_progress"][0],
                                                             info["penalty_path"][0], 0.0), abs=1e-9)
    for key, value in (("eta_v", -1.0), ("view_half_angle_deg", 180.0), ("view_half_angle_deg", 0.0)):
        cfg = Config()
        setattr(cfg.reward, key, value)
        with pytest.raises(ConfigError, match=f"reward.{key}"):
            cfg.validate()


# ------------------------------------------------------------------------------------------ episode ends


def test_success_reward(env_metres):
    env = env_metres
    env.reset(seed=0)
    _place(env, 0, GOAL - [1.0, 0.5, 0.0])
    obs, reward, term, trunc, info = _hover_step(env)
    assert reward[0] == 10.0
    assert term[0] and not trunc[0]
    assert info["end_reason"][0] == SUCCESS and info["success"][0]
    assert info["_final_obs"][0]
    # autoreset: the returned observation is the new episode's, back at the start
    np.testing.assert_allclose(info["privileged"]["position"][0], START)
    np.testing.assert_allclose(info["final_privileged"]["position"][0], GOAL - [1.0, 0.5, 0.0])
    assert env.steps[0] == 0


def test_crash_next_to_cylinder(env_cyl):
    env = env_cyl
    env.reset(seed=0)
    _place(env, 0, [CYL[0], CYL[1] - CYL[2] - 0.5, 5.0])
    _, reward, term, trunc, info = _hover_step(env)
    assert reward[0] == -5.0
    assert term[0] and not trunc[0]
    assert info["end_reason"][0] == CRASH and not info["success"][0]
    assert info["final_privileged"]["obstacle_distance"][0] == pytest.approx(0.5)


def test_crash_below_ground_limit(env_metres):
    env = env_metres
    env.reset(seed=0)
    _place(env, 0, [10.0, 0.0, 0.1])
    _, reward, term, _, info = _hover_step(env)
    assert reward[0] == -5.0 and term[0]
    assert info["end_reason"][0] == CRASH


@pytest.mark.parametrize("pos", [[86.0, 0.0, 5.0], [0.0, -86.0, 5.0], [10.0, 0.0, 15.5]])
def test_out_of_area(env_metres, pos):
    env = env_metres
    env.reset(seed=0)
    _place(env, 0, pos)
    _, reward, term, trunc, info = _hover_step(env)
    assert reward[0] == -5.0 and term[0] and not trunc[0]
    assert info["end_reason"][0] == OUT_OF_AREA


def test_running_step_info(env_metres):
    env = env_metres
    env.reset(seed=0)
    _, _, term, trunc, info = _hover_step(env)
    assert info["end_reason"][0] == RUNNING
    assert not term[0] and not trunc[0]
    assert "final_obs" not in info


def test_truncation_at_max_steps_and_autoreset():
    env = NavVectorEnv(_cfg(episode__max_steps=5), worlds=[empty_world()], num_envs=2)
    env.reset(seed=0)
    act = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    for k in range(4):
        obs, _, term, trunc, info = env.step(act)
        assert not term.any() and not trunc.any()
    obs, reward, term, trunc, info = env.step(act)
    assert trunc.tolist() == [True, True]
    assert term.tolist() == [False, False]
    assert np.all(info["end_reason"] == TIMEOUT)
    assert info["_final_obs"].tolist() == [True, True]
    assert info["episode_length"].tolist() == [5, 5]
    final = info["final_obs"]
    assert final["depth"].shape == obs["depth"].shape and final["state"].shape == obs["state"].shape
    # drone 0 flew forward: its final observation shows it nearer the goal than the new one does
    fp, p = info["final_privileged"], info["privileged"]
    assert fp["position"][0, 0] > 0.2
    np.testing.assert_allclose(p["position"], np.tile(START, (2, 1)))
    np.testing.assert_allclose(p["velocity"], 0.0)
    assert fp["state"][0, 0] < p["state"][0, 0] - 0.2 / 65  # dx/65 shrank in the old episode (clean states)
    assert not np.array_equal(final["depth"][0], obs["depth"][0])
    expected = build_state(START, [0, 0, 0], 0.0, 0.0, GOAL, env.cfg)[0]
    np.testing.assert_allclose(p["state"][0], expected, atol=1e-6)
    np.testing.assert_array_equal(env.steps, [0, 0])
    # the rewards of the truncating step are the shaped ones (no terminal reward)
    np.testing.assert_allclose(reward, info["reward_shaped"].astype(np.float32))
    # and the new episode keeps running
    _, _, term, trunc, _ = env.step(act)
    assert not term.any() and not trunc.any()


def test_autoreset_only_the_ended_drone():
    env = NavVectorEnv(Config(), worlds=[empty_world()], num_envs=3)
    env.reset(seed=0)
    env.step(np.tile([1.0, 0, 0, 0], (3, 1)))
    _place(env, 1, [100.0, 0.0, 5.0])  # out of the area
    before = env.model.position.copy()
    obs, reward, term, trunc, info = env.step(np.zeros((3, 4)))
    assert term.tolist() == [False, True, False]
    assert info["_final_obs"].tolist() == [False, True, False]
    np.testing.assert_allclose(info["privileged"]["position"][1], START)
    np.testing.assert_allclose(info["privileged"]["position"][[0, 2]], env.model.position[[0, 2]])
    assert env.model.position[0, 0] > before[0, 0]  # the others kept flying
    np.testing.assert_array_equal(env.steps, [2, 0, 2])


def test_no_autoreset_needs_reset():
    env = NavVectorEnv(Config(), worlds=[empty_world()], autoreset=False)
    env.reset(seed=0)
    _place(env, 0, [100.0, 0.0, 5.0])
    _, _, term, _, info = _hover_step(env)
    assert term[0] and "final_obs" not in info
    with pytest.raises(RuntimeError):
        _hover_step(env)


# ------------------------------------------------------------------------------------------ action checks


def test_nan_action_names_drone():
    env = NavVectorEnv(Config(), worlds=[empty_world()], num_envs=3)
    env.reset(seed=0)
    act = np.zeros((3, 4))
    act[2, 1] = np.nan
    with pytest.raises(ValueError, match="drone 2"):
        env.step(act)
    act = np.zeros((3, 4))
    act[1, 3] = np.inf
    with pytest.raises(ValueError, match="drone 1"):
        env.step(act)


def test_out_of_range_action_clipped_and_flagged():
    env = NavVectorEnv(_cfg(dynamics__action_frame="world"), worlds=[empty_world()], num_envs=3)
    env.reset(seed=0)
    act = np.array([[5.0, 0.0, 0.0, 0.0], [1.0, -1.0, 0.5, 0.1], [0.0, 0.0, -9.0, 1.0]])
    _, _, _, _, info = env.step(act)
    assert info["action_clipped"].tolist() == [True, False, True]
    np.testing.assert_allclose(env.model.command_world, [[3.0, 0, 0, 0], [1.0, -1.0, 0.5, 0.1], [0, 0, -2.0, 0.3]])


def test_exact_limits_not_flagged():
    env = NavVectorEnv(Config(), worlds=[empty_world()])
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([[3.0, -3.0, 2.0, -0.3]]))
    assert not info["action_clipped"][0]


@pytest.mark.parametrize("shape", [(4,), (1, 3), (2, 4), (1, 4, 1)])
def test_wrong_action_shape(shape):
    env = NavVectorEnv(Config(), worlds=[empty_world()])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(shape))


# ------------------------------------------------------------------------------------------ long random run


def test_no_nan_over_random_steps(paper_worlds):
    env = NavVectorEnv(Config(), worlds=paper_worlds * 4)  # 8 drones
    assert env.num_envs == 8
    obs, info = env.reset(seed=5)
    rng = np.random.default_rng(0)
    high = env.single_action_space.high.astype(np.float64)
    ends = 0
    for _ in range(300):
        act = rng.uniform(-1.3, 1.3, (8, 4)) * high
        act[:, 0] = np.abs(act[:, 0]) + 1.0  # mostly forward, so that drones reach obstacles and crash
        obs, reward, term, trunc, info = env.step(act)
        assert np.all(np.isfinite(obs["state"])) and np.all(np.abs(obs["state"]) <= 1.0)
        assert obs["depth"].dtype == np.uint8
        assert np.all(np.isfinite(reward))
        for key in ("state", "position", "velocity", "yaw", "yaw_rate", "obstacle_distance", "obstacle_bearing",
                    "range_profile"):
            assert np.all(np.isfinite(info["privileged"][key])), key
        for key in ("reward_progress", "penalty_path", "penalty_obstacle", "reward_shaped"):
            assert np.all(np.isfinite(info[key])), key
        if "final_obs" in info:
            assert np.all(np.isfinite(info["final_obs"]["state"]))
            ends += int(info["_final_obs"].sum())
        assert np.all(np.abs(info["reward_shaped"]) <= 1.0)
    assert ends > 0  # crashes / resets were exercised


# ------------------------------------------------------------------------------------------ determinism


def test_determinism_same_seed(paper_worlds):
    a = NavVectorEnv(Config(), worlds=paper_worlds)
    b = NavVectorEnv(Config(), worlds=paper_worlds)
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    np.testing.assert_array_equal(oa["depth"], ob["depth"])
    np.testing.assert_array_equal(oa["state"], ob["state"])
    rng = np.random.default_rng(1)
    for _ in range(15):
        act = rng.uniform(-3, 3, (2, 4)) * [1, 1, 0.5, 0.1]
        ra = a.step(act)
        rb = b.step(act)
        for k in ("depth", "state"):
            np.testing.assert_array_equal(ra[0][k], rb[0][k])
        np.testing.assert_array_equal(ra[1], rb[1])
    # a different seed gives different noise (and goals)
    c = NavVectorEnv(Config(), worlds=paper_worlds)
    oc, _ = c.reset(seed=12)
    assert not np.array_equal(oa["depth"], oc["depth"])


def test_reset_seed_reproduces(env_paper):
    o1, i1 = env_paper.reset(seed=21)
    o2, i2 = env_paper.reset(seed=21)
    np.testing.assert_array_equal(o1["depth"], o2["depth"])
    np.testing.assert_array_equal(o1["state"], o2["state"])
    np.testing.assert_array_equal(i1["privileged"]["goal"], i2["privileged"]["goal"])


# ------------------------------------------------------------------------------------------ d_o from depth


def test_obstacle_distance_from_depth_uses_noisy_image(paper_worlds):
    cfg = _cfg(reward__obstacle_distance_source="depth")
    env = NavVectorEnv(cfg, worlds=paper_worlds)
    env.reset(seed=2)
    norms = ray_norms(cfg.camera)[:40]
    for _ in range(3):
        obs, _, term, trunc, info = env.step(np.tile([1.0, 0, 0, 0], (2, 1)))
        assert not (term | trunc).any()
        noisy = decode_depth(obs["depth"][:, 0, :40], cfg.camera.max_range) * norms
        clean = decode_depth(info["privileged"]["depth"][:, 0, :40], cfg.camera.max_range) * norms
        expected = noisy.reshape(2, -1).min(axis=1)
        np.testing.assert_allclose(info["obstacle_distance_used"], expected, rtol=1e-5)
        assert not np.allclose(info["obstacle_distance_used"], clean.reshape(2, -1).min(axis=1))
        d_o = info["obstacle_distance_used"]
        r = cfg.reward
        p_o = np.where(d_o < r.safe_distance, 1 - np.clip((d_o - r.crash_distance) / (r.safe_distance - r.crash_distance),
                                                          0, 1), 0)
        np.testing.assert_allclose(info["penalty_obstacle"], p_o, atol=1e-6)


# ------------------------------------------------------------------------------------------ privileged


def test_privileged_keys_shapes(env_paper, paper_worlds):
    obs, info = env_paper.reset(seed=4)
    _, _, _, _, info = env_paper.step(np.tile([2.0, 0.5, 0.2, 0.1], (2, 1)))
    p = info["privileged"]
    n = 2
    shapes = {"depth": (n, 1, 80, 100), "state": (n, 8), "position": (n, 3), "velocity": (n, 3), "yaw": (n,),
              "yaw_rate": (n,), "goal": (n, 3), "obstacle_distance": (n,), "obstacle_bearing": (n,),
              "range_profile": (n, 100)}
    assert set(p) == set(shapes)
    for k, s in shapes.items():
        assert p[k].shape == s, k
    assert p["depth"].dtype == np.uint8
    assert p["state"].dtype == np.float32
    # the clean state is the observation contract's build_state of the privileged vehicle state
    ref = build_state(p["position"], p["velocity"], p["yaw"], p["yaw_rate"], p["goal"], env_paper.cfg)
    np.testing.assert_allclose(p["state"], ref, atol=1e-6)
    # the actor's state is the clean one plus bounded noise
    obs = env_paper._obs()
    assert np.all(np.abs(obs["state"] - p["state"]) <= env_paper.cfg.noise.state_clip + 1e-6)
    assert np.all(p["range_profile"] > 0) and np.all(p["range_profile"] <= 50.0)


def test_privileged_obstacle_distance_matches_world(paper_worlds):
    env = NavVectorEnv(Config(), worlds=paper_worlds)
    env.reset(seed=8)
    rng = np.random.default_rng(3)
    for _ in range(10):
        pts = np.column_stack([rng.uniform(-50, 50, 2), rng.uniform(-50, 50, 2), rng.uniform(1, 14, 2)])
        env.model.position[:] = pts
        env.model.velocity[:] = 0
        env._sense(np.arange(2))
        for i, w in enumerate(paper_worlds):
            d, _ = w.nearest_obstacle(pts[i])
            assert env.obstacle_distance[i] == pytest.approx(d[0], abs=1e-9)
    # and through the public step path
    env.reset(seed=8)
    _, _, _, _, info = env.step(np.tile([1.0, 0, 0, 0], (2, 1)))
    p = info["privileged"]
    for i, w in enumerate(paper_worlds):
        assert p["obstacle_distance"][i] == pytest.approx(w.nearest_obstacle(p["position"][i])[0][0], abs=1e-9)


def test_privileged_obstacle_bearing_hand_case(env_cyl):
    env = env_cyl
    env.reset(seed=0)
    # facing the goal (+x); the cylinder at (30, 10) from (0, 0): bearing atan2(10, 30) to the left
    _, _, _, _, info = _hover_step(env)
    assert info["privileged"]["yaw"][0] == pytest.approx(0.0)
    assert info["privileged"]["obstacle_bearing"][0] == pytest.approx(math.atan2(10, 30))
    assert info["privileged"]["obstacle_distance"][0] == pytest.approx(math.hypot(30, 10) - 2.5)


def test_empty_world_obstacle_distance_is_max_range(env_metres):
    _, info = env_metres.reset(seed=0)
    assert info["privileged"]["obstacle_distance"][0] == env_metres.cfg.camera.max_range


# ------------------------------------------------------------------------ the 3-D action ablation


def test_forward_action_space_flies_along_the_heading_only():
    cfg = _cfg(dynamics__action_space="forward", observation__state_layout="planar6")
    env = NavVectorEnv(cfg, worlds=[empty_world()], num_envs=2)
    assert env.single_action_space.shape == (3,) and env.single_observation_space["state"].shape == (6,)
    np.testing.assert_array_equal(env.single_action_space.low, np.float32([0.0, -2.0, -0.3]))
    obs, _ = env.reset(seed=0)
    assert obs["state"].shape == (2, 6)
    env.model.yaw[:] = [0.0, math.pi / 2]
    # a negative forward speed is clipped to 0 (flagged): the drone never flies backwards
    _, _, _, _, info = env.step(np.array([[2.0, 0.5, 0.0], [-1.0, 0.0, 0.0]]))
    assert info["action_clipped"].tolist() == [False, True]
    np.testing.assert_allclose(env.model.command_world, [[2.0, 0.0, 0.5, 0.0], [0.0, 0.0, 0.0, 0.0]], atol=1e-12)
    env.step(np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]))
    np.testing.assert_allclose(env.model.command_world[1], [0.0, 3.0, 0.0, 0.0], atol=1e-12)  # heading +y: world +y
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        env.step(np.zeros((2, 4)))


def test_forward_action_space_needs_the_heading_frame():
    from dprl_flight.config import ConfigError

    with pytest.raises(ConfigError, match="dynamics.action_space"):
        _cfg(dynamics__action_space="forward", dynamics__action_frame="world").validate()


def test_noise_randomisation_draws_a_new_level_at_each_drones_reset():
    fixed = NavVectorEnv(Config(), worlds=[empty_world()], num_envs=3)
    assert not fixed.noise.randomized
    cfg = _cfg(noise__level_range=(0.0, 2.0), noise__blur_kernels=(1, 3, 5))
    env = NavVectorEnv(cfg, worlds=[empty_world()], num_envs=3)
    env.reset(seed=4)
    first = env.noise.level.copy()
    assert np.all((first >= 0.0) & (first <= 2.0))
    env.reset_drones([1])
    assert env.noise.level[1] != first[1] and env.noise.level[0] == first[0] and env.noise.level[2] == first[2]
    again = NavVectorEnv(cfg, worlds=[empty_world()], num_envs=3)
    again.reset(seed=4)
    np.testing.assert_array_equal(again.noise.level, first)  # seeded with the env


def test_the_batch_env_runs_the_stereo_sensor_model_of_a_hardware_camera():
    """noise.model = "stereo" reaches the env's noise (with the camera's stereo parameters): holes read as far (0),
    and noise grows with range; with the paper's camera (no baseline) it is a config error naming noise.model."""
    from dprl_flight.config import ConfigError, load_config

    cfg = load_config(None, ['camera="realsense_d435"', 'noise.model="stereo"'])
    env = NavVectorEnv(cfg, worlds=generate_worlds("paper", range(4), cfg.world))
    obs, info = env.reset(seed=0)
    for _ in range(3):
        obs, _, _, _, info = env.step(np.zeros((4, 4)))
    noisy, clean = obs["depth"].astype(int), info["privileged"]["depth"].astype(int)
    assert (noisy == 0).mean() > (clean == 0).mean()  # the sensor's holes, encoded as far
    assert np.abs(noisy - clean).mean() > 0
    with pytest.raises(ConfigError, match="noise.model"):
        load_config(None, ['noise.model="stereo"'])


@pytest.mark.parametrize("mount_pitch", [-30.0, 20.0])
def test_depth_obstacle_distance_uses_the_pixels_above_the_horizon_of_a_tilted_camera(mount_pitch):
    """d_o from the depth image takes the pixels whose rays point at or above the horizon: with the camera pitched
    down 30 deg, ground fills rows of the upper half, which the level rule (upper half) would read as an obstacle;
    pitched up 20 deg, the horizon drops below the middle and the ground under it stays out. Empty world: nothing
    is above the horizon, so d_o is the camera's range; the level camera agrees."""
    from dprl_flight.config import load_config

    cfg = load_config(None, ['reward.obstacle_distance_source="depth"', f"camera.mount_pitch_deg={mount_pitch}",
                             "noise.salt_pepper_p=0", "noise.gaussian_sigma=0"])
    env = NavVectorEnv(cfg, worlds=[empty_world()])
    env.reset(seed=0)
    env.step(np.zeros((1, 4)))
    cam = cfg.camera
    upper = env.depth_u8[0, 0, : cam.height // 2].astype(np.float32)
    level_rule = ((1.0 - upper / 255.0) * cam.max_range * ray_norms(cam)[: cam.height // 2]).min()
    if mount_pitch < 0:
        assert level_rule < 0.5 * cam.max_range  # the upper half holds ground: the level rule sees an obstacle
    d_o = env._depth_obstacle_distance()
    assert d_o[0] >= 0.999 * cam.max_range, d_o  # only sky above the horizon: nothing nearer than the range

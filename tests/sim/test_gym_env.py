"""The single-drone gymnasium wrapper and its registration."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dprl_flight  # noqa: F401  (registers dprl_flight/Nav-v0)
from dprl_flight import frames
from dprl_flight.config import Config
from dprl_flight.sim.env import END_REASONS
from dprl_flight.sim.gym_env import NavEnv
from dprl_flight.sim.world import World


@pytest.fixture(scope="module")
def env():
    return NavEnv()


def test_check_env(env):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=False)


def test_registered_make():
    assert "dprl_flight/Nav-v0" in gym.registry
    e = gym.make("dprl_flight/Nav-v0")
    obs, info = e.reset(seed=1)
    assert obs["depth"].shape == (1, 80, 100) and obs["depth"].dtype == np.uint8
    assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
    assert obs in e.observation_space
    obs, reward, term, trunc, info = e.step(e.action_space.sample())
    assert isinstance(reward, float) and isinstance(term, bool) and isinstance(trunc, bool)
    e.close()


def test_make_with_overrides_and_config():
    e = gym.make("dprl_flight/Nav-v0", overrides=["episode.max_steps=3", "reward.eta_r=2.5"])
    assert e.unwrapped.config.episode.max_steps == 3
    assert e.unwrapped.config.reward.eta_r == 2.5
    cfg = Config()
    cfg.episode.max_steps = 4
    e2 = gym.make("dprl_flight/Nav-v0", config=cfg)
    assert e2.unwrapped.config.episode.max_steps == 4
    with pytest.raises(ValueError):
        NavEnv(config=Config(), overrides=["reward.eta_r=1.0"])


def test_reset_info_and_step_info(env):
    obs, info = env.reset(seed=3)
    p = info["privileged"]
    assert p["position"].shape == (3,) and p["depth"].shape == (1, 80, 100) and p["yaw"].shape == ()
    obs, reward, term, trunc, info = env.step(np.zeros(4, np.float32))
    assert info["end_reason"] in END_REASONS.values()
    for key in ("reward_progress", "penalty_path", "penalty_obstacle", "reward_shaped", "privileged"):
        assert key in info


def _go_to_goal(info) -> np.ndarray:
    """Fly at 3 m/s toward the goal in the heading frame, turning to face it."""
    p = info["privileged"]
    offset = frames.world_to_heading(p["goal"] - p["position"], p["yaw"])
    v = offset / max(np.linalg.norm(offset), 1e-6) * 3.0
    v[2] = np.clip(offset[2], -2, 2)
    yaw_dev = float(p["state"][6]) * np.pi / 2
    return np.array([v[0], v[1], v[2], np.clip(yaw_dev, -0.3, 0.3)], dtype=np.float32)


def test_full_episode_go_to_goal_ends(env):
    obs, info = env.reset(seed=0)
    steps = 0
    total = 0.0
    while True:
        obs, reward, term, trunc, info = env.step(_go_to_goal(info))
        steps += 1
        total += reward
        assert obs in env.observation_space
        if term or trunc:
            break
        assert steps <= env.config.episode.max_steps
    assert info["end_reason"] in ("success", "crash", "out_of_area", "timeout")
    assert term != trunc
    assert trunc == (info["end_reason"] == "timeout")
    assert info["episode_length"] == steps
    assert info["episode_return"] == pytest.approx(total, rel=1e-5, abs=1e-4)
    with pytest.raises(RuntimeError):
        env.step(np.zeros(4, np.float32))
    env.reset(seed=0)
    env.step(np.zeros(4, np.float32))  # usable again after reset


def test_empty_world_go_to_goal_succeeds():
    world = World(cylinders=np.zeros((0, 4)), bounds=[[-85, 85], [-85, 85], [0.2, 15]], start=[0, 0, 5],
                  goal=[40.0, 20.0, 6.0])
    env = NavEnv(world=world)
    obs, info = env.reset(seed=0)
    for _ in range(env.config.episode.max_steps):
        obs, reward, term, trunc, info = env.step(_go_to_goal(info))
        if term or trunc:
            break
    assert term and info["end_reason"] == "success" and reward == 10.0


def test_step_before_reset_raises():
    e = NavEnv(world=World(cylinders=np.zeros((0, 4)), bounds=[[-85, 85], [-85, 85], [0.2, 15]], start=[0, 0, 5],
                           goal=[40.0, 0.0, 5.0]))
    with pytest.raises(RuntimeError):
        e.step(np.zeros(4, np.float32))


def test_truncation_in_wrapper():
    e = NavEnv(overrides=["episode.max_steps=3"])
    e.reset(seed=0)
    out = [e.step(np.zeros(4, np.float32)) for _ in range(3)]
    assert [o[3] for o in out] == [False, False, True]
    assert not any(o[2] for o in out)
    assert out[-1][4]["end_reason"] == "timeout"
    with pytest.raises(RuntimeError):
        e.step(np.zeros(4, np.float32))


def test_render(env):
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (80, 100, 3) and img.dtype == np.uint8

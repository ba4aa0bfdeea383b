"""Every preset resolves to a valid config, and the paper's experiments differ only where the paper says."""

from __future__ import annotations

import pytest

from dprl_flight.config import Config, load_config
from dprl_flight.learn.presets import PRESETS, preset_overrides


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_loads_and_validates(name):
    cfg = load_config(None, [], base_overrides=preset_overrides(name))
    assert isinstance(cfg, Config)


def test_fast_and_its_noisy_control_differ_only_in_what_the_critic_sees():
    fast = load_config(None, [], base_overrides=preset_overrides("fast"))
    noisy = load_config(None, [], base_overrides=preset_overrides("fast-noisy"))
    assert (fast.train.privileged, noisy.train.privileged) == ("compact", "noisy-compact")
    assert (fast.reward.obstacle_distance_source, noisy.reward.obstacle_distance_source) == ("map", "depth")
    noisy.train.privileged, noisy.reward.obstacle_distance_source = "compact", "map"
    assert noisy == fast


def test_fast_scores_an_averaged_actor():
    assert load_config(None, [], base_overrides=preset_overrides("fast")).train.actor_ema == 0.001


def test_fast_dr_is_fast_with_randomised_depth_noise_only():
    fast = load_config(None, [], base_overrides=preset_overrides("fast"))
    dr = load_config(None, [], base_overrides=preset_overrides("fast-dr"))
    assert (dr.noise.level_range, dr.noise.blur_kernels) == ((0.5, 2.0), (1, 3, 5))
    dr.noise.level_range, dr.noise.blur_kernels = (1.0, 1.0), ()
    assert dr == fast


def test_the_paper_2x2_and_the_action_ablation():
    cfgs = {n: load_config(None, [], base_overrides=preset_overrides(n))
            for n in ("dprl", "privileged-rl", "distributed-rl", "td3", "action3d")}
    assert {n: (c.train.privileged, c.train.num_envs) for n, c in cfgs.items()} == {
        "dprl": ("clean", 3), "privileged-rl": ("clean", 1), "distributed-rl": ("none", 3), "td3": ("none", 1),
        "action3d": ("clean", 3)}
    a3 = cfgs["action3d"]
    assert (a3.dynamics.action_space, a3.observation.state_layout) == ("forward", "planar6")
    assert cfgs["dprl"].camera == Config().camera  # the paper's 80x100 image


def test_the_paper_pair_at_the_fast_budget_differs_only_in_what_the_cnn_critic_sees():
    paper_reward = load_config(None, [], base_overrides=preset_overrides("fast-paper"))
    dprl = load_config(None, [], base_overrides=preset_overrides("fast-dprl"))
    td3 = load_config(None, [], base_overrides=preset_overrides("fast-td3"))
    assert (dprl.train.privileged, td3.train.privileged) == ("clean", "none")
    assert (dprl.reward.obstacle_distance_source, td3.reward.obstacle_distance_source) == ("map", "depth")
    td3.train.privileged, td3.reward.obstacle_distance_source = "clean", "map"
    assert td3 == dprl
    dprl.train.privileged = "compact"
    assert dprl == paper_reward  # the paper's pair is on the paper's reward


def test_fast_is_fast_paper_with_the_view_penalty_only():
    fast = load_config(None, [], base_overrides=preset_overrides("fast"))
    paper_reward = load_config(None, [], base_overrides=preset_overrides("fast-paper"))
    assert (fast.reward.eta_v, paper_reward.reward.eta_v) == (1.0, 0.0)
    assert paper_reward.reward == Config().reward  # the paper's reward
    fast.reward.eta_v = 0.0
    assert fast == paper_reward


@pytest.mark.parametrize("name", ["fast-noisy", "fast-mix", "fast-dr", "fast-real"])
def test_the_variants_of_fast_keep_its_view_penalty(name):
    assert load_config(None, [], base_overrides=preset_overrides(name)).reward.eta_v == 1.0

"""The paper's metrics by hand, and evaluate_policy's clearance against the geometry of a straight flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dprl_flight.config import load_config
from dprl_flight.eval.metrics import evaluate_policy, summarize
from dprl_flight.sim.world import World


def test_summarize_by_hand():
    eps = [("success", 100, 30.0, 2.0), ("success", 200, 40.0, 3.0), ("crash", 50, -5.0, 0.9),
           ("timeout", 500, 1.0, 4.0)]
    m = summarize(eps)
    assert m["episodes"] == 4 and m["sr"] == 0.5
    assert m["asse"] == 150.0 and m["aer"] == pytest.approx(66.0 / 4)
    assert m["crash_rate"] == 0.25 and m["timeout_rate"] == 0.25 and m["out_of_area_rate"] == 0.0
    assert m["clearance"] == 2.5  # successful episodes only
    assert "clearance" not in summarize([e[:3] for e in eps])  # older 3-field episodes: no clearance
    assert math.isnan(summarize([("crash", 5, -5.0, 0.5)])["clearance"])


def test_clearance_is_the_closest_approach_of_a_straight_flight():
    # Fly along +x (heading frame, start yaw towards the goal) past one cylinder whose axis is 4 m off the line:
    # the closest approach to its surface is 4 - 1.5 = 2.5 m, reached when abeam of it.
    cfg = load_config(None, ["noise.state=false", "episode.max_steps=200", "camera.width=20", "camera.height=16",
                             "camera.capture_width=40", "camera.capture_height=32"])
    world = World(cylinders=[[20.0, 4.0, 1.5, 15.0]], bounds=[[-50, 50], [-50, 50], [0.2, 15.0]],
                  start=[0.0, 0.0, 5.0], goal=[40.0, 0.0, 5.0])
    straight = lambda obs, priv: np.tile([3.0, 0.0, 0.0, 0.0], (len(obs["state"]), 1))
    m = evaluate_policy(straight, cfg, [world, world], episodes_per_world=2, seed=0)
    assert m["sr"] == 1.0 and m["episodes"] == 4
    # the drone samples the distance every 0.3 m; abeam of the axis it passes within a few cm of the minimum
    assert 2.5 <= m["clearance"] < 2.52


def test_per_episode_records_are_keyed_by_world_and_episode_and_pair_across_policies():
    cfg = load_config(None, ["noise.state=false", "episode.max_steps=60", "camera.width=20", "camera.height=16",
                             "camera.capture_width=40", "camera.capture_height=32", "world.num_obstacles=0",
                             "world.goal_circle_radius=12"])
    from dprl_flight.sim.world import generate_worlds

    worlds = generate_worlds("paper", [1, 2], cfg.world)
    straight = lambda obs, priv: np.tile([3.0, 0.0, 0.0, 0.0], (len(obs["state"]), 1))
    hover = lambda obs, priv: np.zeros((len(obs["state"]), 4))
    a = evaluate_policy(straight, cfg, worlds, episodes_per_world=3, seed=4, keep_episodes=True)
    b = evaluate_policy(hover, cfg, worlds, episodes_per_world=3, seed=4, keep_episodes=True)
    keys = lambda m: sorted((e["world"], e["k"]) for e in m["per_episode"])
    assert keys(a) == keys(b) == [(w, k) for w in range(2) for k in range(3)]
    assert all(e["end"] == "success" for e in a["per_episode"]) and all(e["end"] == "timeout" for e in b["per_episode"])
    assert "per_episode" not in evaluate_policy(straight, cfg, worlds, episodes_per_world=1, seed=4)


def test_wilson_interval_against_hand_values_and_its_edges():
    from dprl_flight.eval.metrics import wilson_interval

    lo, hi = wilson_interval(8, 10)  # the textbook example: 0.8 of 10 -> [0.490, 0.943]
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)  # never below 0, honest at a rate of 0
    lo, hi = wilson_interval(100, 100)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.9630, abs=1e-4)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_paired_difference_of_identical_and_shifted_outcomes():
    from dprl_flight.eval.metrics import paired_difference

    a = [1.0, 0.0, 1.0, 1.0, 0.0, 1.0]
    assert paired_difference(a, a) == (0.0, 0.0, 0.0)
    d, lo, hi = paired_difference(a, [0.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    assert d == pytest.approx(-2 / 6) and lo < d < hi < 0.1
    sd = np.std([-1, 0, 0, -1, 0, 0], ddof=1)
    assert hi - lo == pytest.approx(2 * 1.96 * sd / math.sqrt(6))

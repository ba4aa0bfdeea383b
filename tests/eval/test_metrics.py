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

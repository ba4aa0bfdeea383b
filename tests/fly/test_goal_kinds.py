"""dprl-fly's goal check (bridge.goal_problem) against every solid kind of docs/worlds.md: a goal within
fly.goal_clearance of a box or an ellipsoid is refused naming the entry, one under a raised cylinder (a branch) or
beside them is flown to; cylinders on the ground are checked as they always were."""

from __future__ import annotations

import numpy as np

from dprl_flight.config import FlyConfig
from dprl_flight.fly.bridge import goal_problem
from dprl_flight.sim.world import World


def _world() -> World:
    return World(cylinders=np.array([[10.0, 0.0, 0.5, 8.0], [0.0, 10.0, 0.3, 6.0]]), cylinder_base=np.array([0.0, 4.0]),
                 boxes=np.array([[20.0, 0.0, 0.3, 10.0, 30.0, 0.0, 3.0]]),
                 ellipsoids=np.array([[-10.0, 0.0, 5.0, 2.0, 2.0, 1.5]]),
                 bounds=np.array([[-30.0, 30.0], [-30.0, 30.0], [0.2, 15.0]]), start=np.array([0.0, 0.0, 1.0]))


def test_goals_near_boxes_and_ellipsoids_are_refused_naming_the_entry():
    fly, w = FlyConfig(), _world()
    clearance = fly.goal_clearance
    # on the box's face normal (yaw 30 deg: its thin axis points along (cos 30, sin 30)), 0.15 m + half the clearance
    n = np.array([np.cos(np.radians(30.0)), np.sin(np.radians(30.0))])
    near = np.array([*(np.array([20.0, 0.0]) + (0.15 + 0.5 * clearance) * n), 2.0])
    problem = goal_problem(near, fly, w)
    assert problem is not None and "inside obstacle boxes[0]" in problem and "goal_clearance" in problem
    far = np.array([*(np.array([20.0, 0.0]) + (0.15 + 1.5 * clearance) * n), 2.0])
    assert goal_problem(far, fly, w) is None
    assert "inside obstacle ellipsoids[0]" in goal_problem(np.array([-10.0, 0.0, 5.0]), fly, w)
    assert goal_problem(np.array([-10.0, 0.0, 3.5 - 1.5 * clearance]), fly, w) is None  # under the crown


def test_cylinders_as_before_and_under_a_raised_one_is_free():
    fly, w = FlyConfig(), _world()
    problem = goal_problem(np.array([10.0, 0.2, 3.0]), fly, w)
    assert problem.endswith(f"inside obstacle 0 of the world (cylinder at ENU (10, 0), radius 0.5 m, height 8 m; "
                            f"fly.goal_clearance = {fly.goal_clearance} m)")
    assert "base 4 m" in goal_problem(np.array([0.0, 10.0, 5.0]), fly, w)
    assert goal_problem(np.array([0.0, 10.0, 4.0 - 1.5 * fly.goal_clearance]), fly, w) is None

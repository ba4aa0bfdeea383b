"""The map planner (dprl_flight/eval/scripted.py) treats every solid kind of docs/worlds.md as an obstacle: a wall
is gone round through its gap, a beam or a crown high above the flight is passed under, a low one is not; a
cylinder world's map is what it always was."""

from __future__ import annotations

import numpy as np

from dprl_flight.config import Config
from dprl_flight.eval.scripted import MapPlanner
from dprl_flight.sim.world import World, generate_world

BOUNDS = np.array([[-10.0, 50.0], [-25.0, 25.0], [0.2, 15.0]])
START, GOAL = np.array([0.0, 0.0, 2.0]), np.array([40.0, 0.0, 2.0])


def _world(**kinds) -> World:
    kinds.setdefault("cylinders", np.zeros((0, 4)))
    return World(bounds=BOUNDS, start=START, goal=GOAL, **kinds)


def _clear_along(world: World, path: np.ndarray, z: float) -> float:
    """The smallest World distance along the path's segments (sampled every 0.1 m) at height z."""
    pts = [a + t * (b - a) for a, b in zip(path[:-1], path[1:])
           for t in np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / 0.1)))]
    pts = np.column_stack([np.array(pts), np.full(len(pts), z)])
    return float(world.nearest_obstacle(pts)[0].min())


def test_a_wall_is_gone_round_through_its_gap():
    # a wall across the line at x = 20 (y -25..-6 and 0..25): a 6 m gap at y in (-6, 0)
    w = _world(boxes=np.array([[20.0, -15.5, 0.4, 19.0, 0.0, 0.0, 4.0], [20.0, 12.5, 0.4, 25.0, 0.0, 0.0, 4.0]]))
    planner = MapPlanner(Config(), [w])
    path = planner.plan(w, START, GOAL)
    assert len(path) > 2
    at_wall = path[np.argmin(np.abs(path[:, 0] - 20.0))]
    assert -6.0 < at_wall[1] < 0.0  # through the gap
    assert _clear_along(w, path, 2.0) > 1.0


def test_a_yawed_wall_and_an_ellipsoid_block_the_line():
    w = _world(boxes=np.array([[15.0, 0.0, 12.0, 0.5, 60.0, 0.0, 5.0]]),
               ellipsoids=np.array([[30.0, 0.0, 2.0, 3.0, 3.0, 2.0]]))
    path = MapPlanner(Config(), [w]).plan(w, START, GOAL)
    assert len(path) > 2 and _clear_along(w, path, 2.0) > 1.0


def test_high_solids_are_passed_under_and_low_ones_are_not():
    high = _world(boxes=np.array([[20.0, 0.0, 2.0, 50.0, 0.0, 6.0, 7.0]]),  # a bridge deck across the whole area
                  ellipsoids=np.array([[30.0, 0.0, 9.0, 3.0, 3.0, 2.0]]),
                  cylinders=np.array([[10.0, 0.0, 0.5, 8.0]]), cylinder_base=np.array([5.0]))
    planner = MapPlanner(Config(), [high])
    path = planner.plan(high, START, GOAL)
    assert len(path) == 41 and np.allclose(path[:, 1], 0.0)  # straight along y = 0, cell by cell
    # the same deck 3.5 m lower blocks everything: no path, the straight-line fallback
    low = _world(boxes=np.array([[20.0, 0.0, 2.0, 50.0, 0.0, 2.5, 3.5]]))
    assert len(planner.plan(low, START, GOAL)) == 2
    # and flying up to 6 m to a goal beyond it meets the deck on the way: blocked too
    assert len(planner.plan(high, START, np.array([40.0, 0.0, 6.0]))) == 2


def test_a_cylinder_world_map_is_as_before():
    w = generate_world("paper", 3, Config().world)
    planner = MapPlanner(Config(), [w])
    xs, ys, occ = planner._grid(w, np.array([5.0]))
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    want = np.zeros(gx.shape, dtype=bool)
    for x, y, r, _ in w.cylinders:
        want |= np.hypot(gx - x, gy - y) < r + planner.clearance
    np.testing.assert_array_equal(occ, want)

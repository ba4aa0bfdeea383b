"""The map-building planner: it reaches the goal in an empty world, goes around a cylinder on the straight line,
reads no privileged field but the goal, maps a rendered cylinder where it stands and nowhere else, and replans at
least every 0.5 s."""

from __future__ import annotations

import numpy as np
import pytest

from dprl_flight.config import load_config
from dprl_flight.eval.metrics import evaluate_policy
from dprl_flight.eval.planner import MapBuildingPlanner, PlannerParams
from dprl_flight.learn.presets import preset_overrides
from dprl_flight.observation import build_state, encode_depth
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.world import World, generate_worlds

FAST = preset_overrides("fast")  # the 50x40 camera; default paper noise


class GoalOnly(dict):
    """A privileged dict that holds the goal and raises on any other key, or on a look at all its keys."""

    def __getitem__(self, key):
        if key != "goal":
            raise AssertionError(f"the planner read privileged {key!r}")
        return super().__getitem__(key)

    def get(self, key, default=None):
        return self[key]

    def _refuse(self, *args):
        raise AssertionError("the planner looked through the privileged dict")

    __iter__ = keys = values = items = __contains__ = _refuse


def goal_only(planner):
    return lambda obs, priv: planner(obs, GoalOnly(goal=priv["goal"]))


def test_reaches_the_goal_in_an_empty_world_every_time_and_reads_only_the_goal():
    cfg = load_config(None, FAST + ["world.num_obstacles=0", "world.goal_circle_radius=30"])
    worlds = generate_worlds("paper", [1], cfg.world) * 3
    planner = MapBuildingPlanner(cfg)
    m = evaluate_policy(goal_only(planner), cfg, worlds, episodes_per_world=2, seed=3)
    assert m["episodes"] == 6 and m["sr"] == 1.0
    assert m["asse"] < 130  # 30 m at up to 3 m/s: no dawdling (accept radius 2 m)


def test_goes_around_a_cylinder_on_the_straight_line_without_coming_within_the_crash_distance():
    cfg = load_config(None, FAST)
    world = World(cylinders=np.array([[20.0, 0.0, 2.5, 15.0]]), bounds=np.array([[-50, 50], [-50, 50], [0.2, 15.0]]),
                  start=np.array([0.0, 0.0, 5.0]), goal=np.array([40.0, 0.0, 5.0]))
    planner = MapBuildingPlanner(cfg)
    m = evaluate_policy(goal_only(planner), cfg, [world, world], episodes_per_world=2, seed=5, keep_episodes=True)
    assert [e["end"] for e in m["per_episode"]] == ["success"] * 4
    assert min(e["closest"] for e in m["per_episode"]) > cfg.reward.crash_distance + 0.5
    # the straight line passes through it: going around is the planner's doing
    assert all(e["steps"] > 40.0 / cfg.dynamics.vxy_max / cfg.dynamics.dt for e in m["per_episode"])


@pytest.mark.parametrize("blur", [False, True])
def test_the_map_marks_a_rendered_cylinder_and_clears_the_free_space_in_front(blur):
    cfg = load_config(None, ["noise.state=false"])  # the 100x80 camera: more columns on the cylinder
    cyl = np.array([[15.0, 3.0, 2.5, 15.0]])
    goal = np.array([[40.0, 0.0, 5.0]])
    pose = (0.0, 0.0, 5.0, 0.0)  # yaw 0: the map frame (x = the first heading, origin at the goal) is world - goal
    metres = render_depth(cyl, pose, cfg.camera)
    if blur:  # the paper noise's 3-pixel horizontal motion blur: its edge columns read between cylinder and sky
        padded = np.pad(metres, ((0, 0), (1, 1)), mode="edge")
        metres = (padded[:, :-2] + padded[:, 1:-1] + padded[:, 2:]) / 3
    depth = encode_depth(metres, cfg.camera.max_range)[None, None]
    state = build_state([0.0, 0.0, 5.0], [0.0, 0.0, 0.0], 0.0, 0.0, goal, cfg)
    planner = MapBuildingPlanner(cfg)
    for _ in range(3):
        planner({"depth": depth, "state": state}, GoalOnly(goal=goal))
    p, lo = planner.p, planner.logodds[0]
    centres = (np.arange(planner.grid) + 0.5) * p.resolution - p.half_extent
    gx, gy = np.meshgrid(centres + goal[0, 0], centres + goal[0, 1], indexing="ij")  # world coordinates
    surface = np.hypot(gx - cyl[0, 0], gy - cyl[0, 1]) - cyl[0, 2]
    occupied = lo > p.occupied
    assert occupied.sum() >= 6
    assert np.all(np.abs(surface[occupied]) < 1.0)  # every occupied cell lies on the cylinder's wall
    facing = np.abs(surface) < 0.5
    facing &= (gx < cyl[0, 0] - 1.0) & (np.abs(gy - cyl[0, 1]) < 1.5)  # the wall facing the camera
    occ_xy = np.stack([gx[occupied], gy[occupied]], axis=1)
    gaps = [np.hypot(*(occ_xy - [x, y]).T).min() for x, y in zip(gx[facing], gy[facing])]
    assert max(gaps) <= 0.75  # the whole facing wall is marked, no holes
    between = (gx > 3.0) & (gx < 10.0) & (np.abs(gy - 3.0) < 1.0)  # on the rays to it: cleared
    beside = (gx > 5.0) & (gx < 20.0) & (np.abs(gy + 8.0) < 1.0)  # free space in view
    assert np.all(lo[between] < 0.0)
    assert (lo[beside] < 0.0).mean() > 0.95  # far out, a cell may fall between two columns' rays
    behind = (gx > cyl[0, 0] + 3.0) & (gx < cyl[0, 0] + 10.0) & (np.abs(gy - cyl[0, 1]) < 1.0)
    assert np.all(lo[behind] == 0.0)  # in its shadow: unknown
    # a new goal is a new episode: the map is cleared, what is left is this one frame's
    before = lo.copy()
    other = goal + [0.0, 5.0, 0.0]
    planner({"depth": depth, "state": state}, GoalOnly(goal=other))
    fresh = MapBuildingPlanner(cfg)
    fresh({"depth": depth, "state": state}, GoalOnly(goal=other))
    assert np.array_equal(planner.logodds[0], fresh.logodds[0]) and not np.array_equal(before, fresh.logodds[0])


def test_replans_at_least_every_half_second():
    cfg = load_config(None, FAST)
    params = PlannerParams()
    assert params.replan_steps * cfg.dynamics.dt <= 0.5
    worlds = generate_worlds("paper", [2024, 2025], cfg.world)
    planner = MapBuildingPlanner(cfg, params)
    from dprl_flight.sim.env import NavVectorEnv

    env = NavVectorEnv(cfg, worlds=worlds)
    obs, info = env.reset()
    steps = 40
    for _ in range(steps):
        assert (planner.since_plan < params.replan_steps).all() if planner.n else True
        obs, *_, info = env.step(planner(obs, GoalOnly(goal=info["privileged"]["goal"])))
    assert len(planner.planning_times) >= len(worlds) * steps // params.replan_steps
    stats = planner.planning_stats()
    assert stats["replans"] == len(planner.planning_times) and stats["p95_ms"] < 500.0


def test_refuses_a_camera_it_cannot_read():
    with pytest.raises(ValueError, match="level camera"):
        MapBuildingPlanner(load_config(None, ["camera.mount=body"]))

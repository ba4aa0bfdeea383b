"""World files, validation, geometry queries and the seeded generators."""

from __future__ import annotations

import copy
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from dprl_flight.config import WorldConfig
from dprl_flight.sim.world import (
    MAX_COORDINATE,
    World,
    WorldError,
    generate_world,
    generate_worlds,
    load_world,
    sample_goal,
    save_world,
    validate_world,
    world_from_dict,
    world_to_dict,
)

REPO = Path(__file__).resolve().parents[2]
BOUNDS = {"x": [-10.0, 10.0], "y": [-10.0, 10.0], "z": [0.0, 10.0]}


def small_dict() -> dict:
    return {
        "cylinders": [[5.0, 0.0, 1.0, 4.0], [-5.0, 0.0, 1.0, 4.0], [0.0, 5.0, 2.0, 3.0]],
        "bounds": copy.deepcopy(BOUNDS),
        "start": [0.0, 0.0, 2.0],
        "goal": [0.0, -8.0, 2.0],
    }


def write(tmp_path: Path, data, name: str = "w.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


# ------------------------------------------------------------------------------------------ round trip


@pytest.mark.parametrize("goal", [None, [1.0, 2.0, 3.0]])
def test_save_load_round_trip(tmp_path, goal):
    world = generate_world("paper", 7, WorldConfig())
    if goal is not None:
        world.goal = np.array(goal)
    path = save_world(world, tmp_path / "deep" / "dir" / "a.json")
    assert path.exists() and not list(path.parent.glob("*.tmp"))
    loaded = load_world(path)
    assert loaded == world
    assert loaded.cylinders.dtype == np.float64 and loaded.cylinders.shape == (70, 4)
    assert world_from_dict(world_to_dict(world)) == world


def test_name_defaults_to_file_stem(tmp_path):
    path = write(tmp_path, small_dict(), "forest_a.json")
    assert load_world(path).name == "forest_a"


def test_empty_world_is_valid(tmp_path):
    data = {"cylinders": [], "bounds": BOUNDS, "start": [0, 0, 1], "goal": None}
    world = load_world(write(tmp_path, data))
    assert world.cylinders.shape == (0, 4)
    dist, idx = world.nearest_obstacle(np.zeros((3, 3)))
    assert np.all(np.isinf(dist)) and np.all(idx == -1)
    assert load_world(save_world(world, tmp_path / "e.json")) == world
    assert world_from_dict({"bounds": BOUNDS, "start": [0, 0, 1]}).goal is None  # cylinders and goal optional


def test_save_keeps_existing_file_when_serialisation_fails(tmp_path):
    path = save_world(world_from_dict(small_dict()), tmp_path / "keep.json")
    before = path.read_text()
    bad = world_from_dict(small_dict())
    bad.cylinders[1, 0] = np.nan
    with pytest.raises(WorldError, match=r"keep\.json: cylinders\[1\]"):
        save_world(bad, path)
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.json"]


# ------------------------------------------------------------------------------------------ bad inputs


def _set(path, value):
    def mutate(d):
        node = d
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return mutate


def _delete(*path):
    def mutate(d):
        node = d
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return mutate


BAD = [
    (_set(["cylinders", 2], [1.0, 2.0, 3.0]), "cylinders[2]"),
    (_set(["cylinders", 1], "tree"), "cylinders[1]"),
    (_set(["cylinders", 2, 1], True), "cylinders[2].y"),
    (_set(["cylinders", 0, 0], "1.0"), "cylinders[0].x"),
    (_set(["cylinders", 2, 0], float("nan")), "cylinders[2].x"),
    (_set(["cylinders", 1, 3], float("inf")), "cylinders[1].height"),
    (_set(["cylinders", 2, 2], -1.0), "cylinders[2]: radius must be > 0, got -1.0"),
    (_set(["cylinders", 1, 2], 0), "cylinders[1]: radius"),
    (_set(["cylinders", 0, 3], 0.0), "cylinders[0]: height"),
    (_set(["cylinders"], {"a": 1}), "cylinders"),
    (_delete("bounds"), "bounds"),
    (_set(["bounds"], [[0, 1], [0, 1], [0, 1]]), "bounds"),
    (_delete("bounds", "z"), "bounds.z"),
    (_set(["bounds", "w"], [0, 1]), "bounds.w"),
    (_set(["bounds", "y"], [3.0, 3.0]), "bounds.y"),
    (_set(["bounds", "x"], [1.0]), "bounds.x"),
    (_set(["bounds", "z"], [0.0, False]), "bounds.z[1]"),
    (_delete("start"), "start"),
    (_set(["start"], [0.0, 0.0]), "start"),
    (_set(["start"], [0.0, 0.0, None]), "start[2]"),
    (_set(["start"], [0.0, 0.0, 20.0]), "start: [0.0, 0.0, 20.0] lies outside"),
    (_set(["start"], [5.5, 0.0, 1.0]), "start: [5.5, 0.0, 1.0] lies inside cylinders[0]"),
    (_set(["goal"], [1, 2]), "goal"),
    (_set(["goal"], "north"), "goal"),
    (_set(["goal"], [0.0, 11.0, 2.0]), "goal: [0.0, 11.0, 2.0] lies outside"),
    (_set(["goal"], [0.0, 5.0, 3.0]), "goal: [0.0, 5.0, 3.0] lies inside cylinders[2]"),
    (_set(["trees"], []), "trees: unknown key"),  # "boxes" became a solid kind (docs/worlds.md)
    (_set(["name"], 3), "name"),
    # magnitudes beyond MAX_COORDINATE (1e308 passed once, with a numpy overflow warning) and non-finite values
    (_set(["cylinders", 1, 0], 1e308), "cylinders[1].x: 1e+308 m is beyond the limit of 1e+06 m"),
    (_set(["cylinders", 0, 2], 2e6), "cylinders[0].radius: 2e+06 m is beyond the limit"),
    (_set(["cylinders", 2, 3], 1e7), "cylinders[2].height: 1e+07 m is beyond the limit"),
    (_set(["cylinders", 0, 1], 10**400), "cylinders[0].y: expected a finite number, got 1000000000000000000"),
    (_set(["bounds", "x"], [-1e308, 1e308]), "bounds.x[0]: -1e+308 m is beyond the limit"),
    (_set(["bounds", "z"], [0.0, float("nan")]), "bounds.z[1]: expected a finite number"),
    (_set(["start"], [0.0, 1e300, 2.0]), "start[1]: 1e+300 m is beyond the limit"),
    (_set(["goal"], [0.0, float("-inf"), 2.0]), "goal[1]: expected a finite number, got -inf"),
]


@pytest.mark.parametrize("mutate, entry", BAD)
def test_bad_world_file_names_path_and_entry(tmp_path, mutate, entry):
    data = small_dict()
    mutate(data)
    path = write(tmp_path, data)
    with pytest.raises(WorldError) as info, warnings.catch_warnings():
        warnings.simplefilter("error")  # refused by validation, not after an overflow warning
        load_world(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and entry in msg, msg
    with pytest.raises(WorldError, match="^<memory>: "):
        world_from_dict(data)


@pytest.mark.parametrize("text", ["", "{", "[1, 2]", "null"])
def test_not_json_or_not_object(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(WorldError, match=str(path).replace("\\", "\\\\")):
        load_world(path)


@pytest.mark.parametrize("text, problem", [
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),  # was a RecursionError traceback in five tools
    ('{"cylinders": [[' + "1" * 5000 + ", 0, 1, 1]]}", "not valid JSON"),  # beyond int()'s 4300 digits
])
def test_hostile_json_is_a_world_error(tmp_path, text, problem):
    path = write(tmp_path, text)
    with pytest.raises(WorldError, match=problem) as info:
        load_world(path)
    assert str(info.value).startswith(f"{path}: not valid JSON: ") and len(str(info.value)) < 300


def test_validate_world_bounds_magnitudes_of_a_world_built_in_memory():
    world = world_from_dict(small_dict())
    world.cylinders[2, 1] = -3e6
    with pytest.raises(WorldError, match=r"src: cylinders\[2\]: y -3e\+06 m is beyond the limit of 1e\+06 m"):
        validate_world(world, source="src")
    world = world_from_dict(small_dict())
    world.bounds[1] = [-1e308, 1e308]
    with pytest.raises(WorldError, match=r"src: bounds.y: \[-1e\+308, 1e\+308\] m is beyond the limit"):
        validate_world(world, source="src")
    assert MAX_COORDINATE == 1e6
    edge = small_dict()
    edge["bounds"]["x"] = [-MAX_COORDINATE, MAX_COORDINATE]  # the limit itself is allowed
    world_from_dict(edge)


def test_missing_file(tmp_path):
    with pytest.raises(WorldError, match="nope.json: no such world file"):
        load_world(tmp_path / "nope.json")


def test_validate_world_direct():
    world = World(cylinders=np.ones((2, 3)), bounds=np.zeros((3, 2)), start=np.zeros(3))
    with pytest.raises(WorldError, match=r"<memory>: cylinders: expected shape"):
        validate_world(world)
    world = world_from_dict(small_dict())
    world.bounds[0] = [1.0, -1.0]
    with pytest.raises(WorldError, match=r"src: bounds.x: need lo < hi"):
        validate_world(world, source="src")


# ------------------------------------------------------------------------------------------ geometry


def test_nearest_obstacle_hand_computed():
    world = World(
        cylinders=np.array([[0.0, 0.0, 1.0, 2.0], [10.0, 0.0, 2.0, 20.0]]),
        bounds=np.array([[-20, 20], [-20, 20], [-5, 30]]),
        start=np.array([5.0, 0.0, 1.0]),
    )
    pts = np.array(
        [
            [3.0, 0.0, 1.0],  # beside cylinder 0: 3 - 1
            [0.0, 0.0, 5.0],  # straight above its top: 5 - 2
            [0.0, 4.0, 6.0],  # above and beside: sqrt(3^2 + 4^2)
            [0.5, 0.0, 1.0],  # inside: 0
            [2.0, 0.0, -1.0],  # below ground beside it: sqrt(1 + 1)
            [6.0, 0.0, 10.0],  # cylinder 0 is sqrt(25+64) away, cylinder 1 surface is 2 away
            [0.0, 0.0, 2.0],  # on the top face: 0
        ]
    )
    dist, idx = world.nearest_obstacle(pts)
    np.testing.assert_allclose(dist, [2.0, 3.0, 5.0, 0.0, math.sqrt(2.0), 2.0, 0.0])
    np.testing.assert_array_equal(idx, [0, 0, 0, 0, 0, 1, 0])
    assert dist.shape == (7,) and idx.dtype.kind == "i"


def test_contains_is_inclusive():
    world = world_from_dict(small_dict())
    pts = [[10.0, -10.0, 0.0], [10.0001, 0, 1], [0, 0, 10.0], [0, 0, -0.1]]
    np.testing.assert_array_equal(world.contains(pts), [True, False, True, False])


def test_sample_goal_on_circle():
    world = generate_world("paper", 3, WorldConfig())
    rng = np.random.default_rng(0)
    goals = np.array([sample_goal(world, rng, 65.0, 5.0) for _ in range(200)])
    np.testing.assert_allclose(np.hypot(goals[:, 0], goals[:, 1]), 65.0)
    np.testing.assert_allclose(goals[:, 2], 5.0)
    bearings = np.arctan2(goals[:, 1], goals[:, 0])
    assert np.histogram(bearings, bins=4, range=(-np.pi, np.pi))[0].min() > 25  # spread over the circle
    again = np.array([sample_goal(world, np.random.default_rng(0), 65.0, 5.0)])
    np.testing.assert_array_equal(again[0], goals[0])

    fixed = world_from_dict(small_dict())
    g = sample_goal(fixed, rng, 65.0, 5.0)
    np.testing.assert_array_equal(g, [0.0, -8.0, 2.0])
    g[0] = 99.0
    assert fixed.goal[0] == 0.0  # a copy, not the world's own array


def test_sample_goal_avoids_cylinders_on_the_circle():
    world = World(cylinders=[[10.0, 0.0, 3.0, 5.0]], bounds=[[-20, 20]] * 3, start=[0, 0, 1])
    rng = np.random.default_rng(1)
    goals = np.array([sample_goal(world, rng, 10.0, 1.0, clearance=1.0) for _ in range(300)])
    assert np.all(world.nearest_obstacle(goals)[0] > 1.0)


# ------------------------------------------------------------------------------------------ generators


def _check_constraints(world: World, cfg: WorldConfig, generator: str):
    c = world.cylinders
    assert c.shape == (cfg.num_obstacles, 4)
    assert np.all((c[:, 2] >= cfg.radius[0]) & (c[:, 2] <= cfg.radius[1]))
    assert np.all((c[:, 3] >= cfg.height[0]) & (c[:, 3] <= cfg.height[1]))
    if generator == "paper":
        assert np.all(np.hypot(c[:, 0], c[:, 1]) <= cfg.area_radius)
    else:
        assert np.all(np.abs(c[:, :2]) <= cfg.area_radius)
    centre = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    gap = centre - c[:, None, 2] - c[None, :, 2]
    np.fill_diagonal(gap, np.inf)
    assert gap.min() >= cfg.min_spacing
    assert world.nearest_obstacle(np.array(cfg.start))[0][0] >= cfg.start_keepout
    np.testing.assert_array_equal(world.bounds, [cfg.bounds_x, cfg.bounds_y, cfg.bounds_z])
    np.testing.assert_array_equal(world.start, cfg.start)
    assert world.goal is None


@pytest.mark.parametrize("generator", ["paper", "random"])
def test_generators_deterministic_and_constrained(generator):
    cfg = WorldConfig()
    a, b = generate_world(generator, 11, cfg), generate_world(generator, 11, cfg)
    assert a == b and a.name == f"{generator}-seed11"
    worlds = generate_worlds(generator, [1, 2, 3], cfg)
    assert [w.name for w in worlds] == [f"{generator}-seed{s}" for s in (1, 2, 3)]
    assert not np.array_equal(worlds[0].cylinders, worlds[1].cylinders)
    for w in worlds + [a]:
        _check_constraints(w, cfg, generator)
    varied = WorldConfig(num_obstacles=40, radius=(1.0, 4.0), height=(5.0, 20.0), min_spacing=3.0, start_keepout=10.0)
    w = generate_world(generator, 5, varied)
    _check_constraints(w, varied, generator)
    assert np.ptp(w.cylinders[:, 2]) > 1.0 and np.ptp(w.cylinders[:, 3]) > 5.0


def test_random_family_differs_from_paper():
    cfg = WorldConfig()
    paper, rand = generate_world("paper", 4, cfg), generate_world("random", 4, cfg)
    assert not np.array_equal(paper.cylinders, rand.cylinders)
    assert np.any(np.hypot(rand.cylinders[:, 0], rand.cylinders[:, 1]) > cfg.area_radius)  # square corners used


def test_generator_errors():
    with pytest.raises(WorldError, match=r"'desert'.*paper, random"):
        generate_world("desert", 0, WorldConfig())
    with pytest.raises(WorldError, match=r"paper-seed0: could place only \d+ of 500 cylinders"):
        generate_world("paper", 0, WorldConfig(num_obstacles=500))
    with pytest.raises(WorldError, match="start"):
        generate_world("paper", 0, WorldConfig(start=(0.0, 0.0, 50.0)))
    assert generate_world("random", 0, WorldConfig(num_obstacles=0)).cylinders.shape == (0, 4)


def test_committed_training_world_matches_generator():
    world = load_world(REPO / "sim" / "worlds" / "paper_train.json")
    assert world == generate_world("paper", 2024, WorldConfig())
    assert world.name == "paper-seed2024"


def test_saved_file_mode_is_not_private(tmp_path):
    path = save_world(world_from_dict(small_dict()), tmp_path / "m.json")
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # as open() would make it, not mkstemp's 0600

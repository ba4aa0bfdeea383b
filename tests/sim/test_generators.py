"""The structure generators (forest, urban, mixed; issue 35): seeded, valid, the paper's keep-out and spacing rules,
every promised kind; paper and random unchanged."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from dprl_flight.config import WorldConfig
from dprl_flight.sim.world import (GENERATORS, World, WorldError, generate_world, load_world, validate_world,
                                   world_from_dict, world_to_dict)

REPO = Path(__file__).resolve().parents[2]
NEW = ("forest", "urban", "mixed")
CFG = WorldConfig()


@pytest.fixture(scope="module")
def worlds() -> dict[tuple[str, int], World]:
    return {(g, s): generate_world(g, s, CFG) for g in NEW for s in (0, 1, 7)}


def _kinds(w: World) -> dict[str, int]:
    return {"ground_cylinders": int(np.sum(w.cylinder_base == 0)), "raised_cylinders": int(np.sum(w.cylinder_base > 0)),
            "ground_boxes": int(np.sum(w.boxes[:, 5] == 0)), "raised_boxes": int(np.sum(w.boxes[:, 5] > 0)),
            "ellipsoids": len(w.ellipsoids)}


def _goal_circle(cfg: WorldConfig, n: int = 720) -> np.ndarray:
    phi = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = cfg.goal_circle_radius
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(n, cfg.goal_height)])


def test_generators_are_listed():
    assert GENERATORS == ("paper", "random", "forest", "urban", "mixed")


@pytest.mark.parametrize("generator", NEW)
def test_deterministic_per_seed(generator, worlds):
    again = generate_world(generator, 1, CFG)
    assert again == worlds[(generator, 1)] and again.name == f"{generator}-seed1"
    assert worlds[(generator, 0)] != worlds[(generator, 1)]
    # a save / load round trip keeps it exactly
    assert world_from_dict(world_to_dict(again)) == again


@pytest.mark.parametrize("generator", NEW)
@pytest.mark.parametrize("seed", (0, 1, 7))
def test_valid_with_start_and_goal_circle_clear(generator, seed, worlds):
    w = worlds[(generator, seed)]
    assert validate_world(w) is w
    assert w.goal is None
    np.testing.assert_array_equal(w.start, CFG.start)
    np.testing.assert_array_equal(w.bounds, [CFG.bounds_x, CFG.bounds_y, CFG.bounds_z])
    assert w.nearest_obstacle(w.start)[0][0] >= CFG.start_keepout
    # every sampled goal (the 65 m circle at the goal height) is clear: the solids stay inside the 60 m disc
    assert w.nearest_obstacle(_goal_circle(CFG))[0].min() >= CFG.goal_circle_radius - CFG.area_radius - 1e-9


def _footprint_points(w: World) -> list[np.ndarray]:
    """Points on the boundary of each solid's footprint (x, y)."""
    out = []
    phi = np.linspace(0.0, 2.0 * math.pi, 64, endpoint=False)
    for x, y, r, _ in w.cylinders:
        out.append(np.column_stack([x + r * np.cos(phi), y + r * np.sin(phi)]))
    for x, y, z, rx, ry, _ in w.ellipsoids:
        out.append(np.column_stack([x + rx * np.cos(phi), y + ry * np.sin(phi)]))
    for x, y, sx, sy, yaw, _, _ in w.boxes:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        t = np.linspace(-0.5, 0.5, 16)
        local = np.concatenate([np.column_stack([t * sx, np.full(16, side * sy / 2)]) for side in (-1, 1)]
                               + [np.column_stack([np.full(16, side * sx / 2), t * sy]) for side in (-1, 1)])
        out.append(np.column_stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]]))
    return out


@pytest.mark.parametrize("generator", NEW)
def test_every_solid_inside_the_area_disc(generator, worlds):
    for seed in (0, 1, 7):
        pts = np.concatenate(_footprint_points(worlds[(generator, seed)]))
        assert np.hypot(pts[:, 0], pts[:, 1]).max() <= CFG.area_radius + 1e-9


@pytest.mark.parametrize("generator", ("urban", "forest"))
def test_structures_keep_the_spacing(generator, worlds):
    """Trees (forest) are apart by min_spacing: the trunk-to-trunk gap less both crowns' and branches' reach."""
    w = worlds[(generator, 0)]
    if generator == "forest":
        trunks = w.cylinders[w.cylinder_base == 0]
        crowns = w.ellipsoids[: len(trunks)]  # trunk i and crown i are one tree, placed in order
        np.testing.assert_array_equal(crowns[:, :2], trunks[:, :2])
        reach = np.maximum(crowns[:, 3], crowns[:, 4])
        centre = np.hypot(trunks[:, None, 0] - trunks[None, :, 0], trunks[:, None, 1] - trunks[None, :, 1])
        gap = centre - reach[:, None] - reach[None, :]
        np.fill_diagonal(gap, np.inf)
        assert gap.min() >= CFG.min_spacing
    else:
        # the buildings (ground boxes of 4-10 m a side) stand apart by at least min_spacing: corner samples
        big = w.boxes[(w.boxes[:, 5] == 0) & (np.minimum(w.boxes[:, 2], w.boxes[:, 3]) >= 4.0)]
        pts = _footprint_points(World(np.zeros((0, 4)), w.bounds, w.start, boxes=big))
        for i in range(len(pts)):
            for j in range(i + 1, len(pts)):
                d = np.hypot(pts[i][:, None, 0] - pts[j][None, :, 0], pts[i][:, None, 1] - pts[j][None, :, 1])
                assert d.min() >= CFG.min_spacing - 1e-6


def test_each_promised_kind_and_sane_counts(worlds):
    for seed in (0, 1, 7):
        f, u, m = (_kinds(worlds[(g, seed)]) for g in NEW)
        # forest: 70 trunks, 70 crowns + 23 bushes, low branches as raised cylinders and thin raised boxes
        assert f["ground_cylinders"] == CFG.num_obstacles
        assert f["ellipsoids"] == CFG.num_obstacles + CFG.num_obstacles // 3
        assert f["raised_cylinders"] >= 1 and f["raised_boxes"] >= 1 and f["ground_boxes"] == 0
        branches = worlds[("forest", seed)].boxes
        assert np.all(np.minimum(branches[:, 2], branches[:, 3]) <= 0.3)  # thin
        assert np.all(branches[:, 6] - branches[:, 5] <= 0.3)
        bushes = worlds[("forest", seed)].ellipsoids[CFG.num_obstacles:]
        assert np.all(bushes[:, 2] + bushes[:, 5] <= 2.6)  # near the ground
        # urban: buildings and wall segments (ground boxes), poles, a deck, beam or lintel to pass under
        assert u["ground_boxes"] >= 10 and u["raised_boxes"] >= 1 and u["ground_cylinders"] >= 1
        assert u["ellipsoids"] == 0 and u["raised_cylinders"] == 0
        # mixed: every kind
        assert all(v >= 1 for v in m.values()), m
        for g in NEW:
            assert 70 <= worlds[(g, seed)].num_solids <= 400, (g, worlds[(g, seed)].num_solids)


def test_urban_has_something_to_fly_under():
    """Every raised box's underside is above the flight height (5 m) by at least 1 m: a deck, a beam or a lintel."""
    for seed in range(5):
        w = generate_world("urban", seed, CFG)
        raised = w.boxes[w.boxes[:, 5] > 0]
        assert len(raised) and raised[:, 5].min() >= max(CFG.start[2], CFG.goal_height) + 1.0 - 1e-9


def test_other_configs_follow_the_rules():
    varied = WorldConfig(num_obstacles=25, min_spacing=4.0, start_keepout=12.0, area_radius=45.0,
                         goal_circle_radius=50.0, start=(5.0, -3.0, 4.0))
    for g in NEW:
        w = generate_world(g, 3, varied)
        assert w.nearest_obstacle(w.start)[0][0] >= 12.0
        assert w.nearest_obstacle(_goal_circle(varied))[0].min() >= 5.0 - 1e-9
    assert len(generate_world("forest", 0, WorldConfig(num_obstacles=0)).cylinders) == 0
    assert generate_world("urban", 0, WorldConfig(num_obstacles=0)).num_solids == 0


def test_errors_name_the_generator():
    with pytest.raises(WorldError, match=r"forest-seed0: could place only \d+ of \d+ structures"):
        generate_world("forest", 0, WorldConfig(num_obstacles=400))
    with pytest.raises(WorldError, match="urban-seed0: bounds_z"):
        generate_world("urban", 0, WorldConfig(bounds_z=(0.2, 3.0), start=(0.0, 0.0, 2.0)))
    with pytest.raises(WorldError, match="seed"):
        generate_world("mixed", -1, CFG)
    with pytest.raises(WorldError, match=r"'desert'.*paper, random, forest, urban, mixed"):
        generate_world("desert", 0, CFG)


def test_paper_and_random_unchanged():
    assert load_world(REPO / "sim" / "worlds" / "paper_train.json") == generate_world("paper", 2024, CFG)
    w = generate_world("random", 3, CFG)
    assert not w.has_extra_solids and w.cylinders.shape == (CFG.num_obstacles, 4)
    # random seed 3 as the generator made it before the structure generators came (uniform draws only, so the bytes
    # are the same on every platform)
    assert hashlib.sha256(w.cylinders.tobytes()).hexdigest() == RANDOM3_SHA256


RANDOM3_SHA256 = "08a34cab4b21905ca33754be8346d6275dcaae0a1fc1beb3b03d3e348dbbd4b0"

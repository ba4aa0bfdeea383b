"""Boxes, ellipsoids and raised cylinders (docs/worlds.md): the fast renderer against the brute-force reference
per kind and in mixed worlds (level and tilted, direct and resize, render_depth and BatchCamera, the range
profile), the cylinder-only path bit for bit, World.nearest_obstacle at box edges and corners and on ellipsoids,
and the world file's round trip and validation errors.

The reference (tests/sim/reference_render.py, `solid_hits`) intersects a box face by face and an ellipsoid as a
scaled unit sphere, written from the world-file contract; the renderer solves vertical solids by a horizontal
entry/exit interval and a height span, so the two share no code.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest

from dprl_flight.config import CameraConfig
from dprl_flight.sim.camera import BatchCamera, render_depth
from dprl_flight.sim.world import World, WorldError, load_world, save_world, world_from_dict, world_to_dict
from tests.sim.reference_render import (
    range_profile_world,
    ray_depth_world,
    render_reference,
    render_reference_world,
    render_reference_world_image,
)

TOL = 1e-3  # metres, max over all pixels, renderer vs reference (as tests/sim/test_camera.py)
BOUNDS = [[-80.0, 80.0], [-80.0, 80.0], [0.0, 30.0]]
SMALL = CameraConfig(width=48, height=36)
KINDS = ("raised", "boxes", "ellipsoids", "mixed")


# ------------------------------------------------------------------------------------------- worlds


def _world(cylinders=(), base=None, boxes=(), ellipsoids=(), start=(0.0, 0.0, 2.0)) -> World:
    cyl = np.asarray(cylinders, dtype=np.float64).reshape(-1, 4)
    return World(cylinders=cyl, bounds=BOUNDS, start=start, cylinder_base=base,
                 boxes=np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
                 ellipsoids=np.asarray(ellipsoids, dtype=np.float64).reshape(-1, 6))


def random_world(kind: str, seed: int, n: int = 24) -> World:
    """`n` solids of one kind (or a mix of all, with ground cylinders) in a 40 m disc; overlaps allowed."""
    rng = np.random.default_rng(seed)

    def xy(k):
        rho, phi = 40.0 * np.sqrt(rng.uniform(0, 1, k)), rng.uniform(-math.pi, math.pi, k)
        return rho * np.cos(phi), rho * np.sin(phi)

    def raised(k):
        x, y = xy(k)
        base = rng.uniform(0.5, 8.0, k)
        return np.column_stack([x, y, rng.uniform(0.2, 2.5, k), base + rng.uniform(0.3, 6.0, k)]), base

    def boxes(k):
        x, y = xy(k)
        z0 = np.where(rng.uniform(0, 1, k) < 0.5, 0.0, rng.uniform(0.5, 6.0, k))
        return np.column_stack([x, y, rng.uniform(0.2, 15.0, k), rng.uniform(0.2, 5.0, k), rng.uniform(-180, 180, k),
                                z0, z0 + rng.uniform(0.3, 12.0, k)])

    def ellipsoids(k):
        x, y = xy(k)
        return np.column_stack([x, y, rng.uniform(0.0, 12.0, k), rng.uniform(0.3, 4.0, (k, 3))])

    if kind == "raised":
        cyl, base = raised(n)
        return _world(cyl, base)
    if kind == "boxes":
        return _world(boxes=boxes(n))
    if kind == "ellipsoids":
        return _world(ellipsoids=ellipsoids(n))
    k = n // 4
    gx, gy = xy(k)
    ground = np.column_stack([gx, gy, rng.uniform(0.3, 3.0, k), rng.uniform(2.0, 15.0, k)])
    cyl, base = raised(k)
    return _world(np.vstack([ground, cyl]), np.concatenate([np.zeros(k), base]), boxes(k), ellipsoids(k))


def random_poses(world: World, n: int, seed: int, clearance: float = 0.3):
    rng = np.random.default_rng(seed)
    poses = []
    while len(poses) < n:
        rho, phi = 45.0 * math.sqrt(rng.uniform()), rng.uniform(-math.pi, math.pi)
        p = (rho * math.cos(phi), rho * math.sin(phi), rng.uniform(0.3, 14.0))
        if world.nearest_obstacle(p)[0][0] >= clearance:
            poses.append(p + (rng.uniform(-math.pi, math.pi),))
    return poses


def _compare(world, poses, cfg, attitudes=None, per_pixel=False):
    seen = 0  # pixels where a solid, not the ground or the sky, is the nearest hit: the case tests something
    for k, pose in enumerate(poses):
        att = None if attitudes is None else attitudes[k]
        got = render_depth(world, pose, cfg, attitude=att, per_pixel=per_pixel)
        ref = render_reference_world(world, pose, cfg, attitude=att)
        assert got.shape == (cfg.height, cfg.width) and got.dtype == np.float32
        err = np.abs(got.astype(np.float64) - ref)
        assert err.max() <= TOL, (pose, att, float(err.max()), np.unravel_index(np.argmax(err), err.shape))
        seen += int(np.sum(ref != render_reference_world(np.zeros((0, 4)), pose, cfg, attitude=att)))
    return seen / (cfg.width * cfg.height)  # in images' worth


# ------------------------------------------------------------------------------ hand-computed cases


def test_box_face_ahead_reads_its_planar_distance():
    """A box [10, 0, sx 2, sy 20, yaw 0, z 0..5] in front of a camera at the origin: every pixel on its near face
    reads 10 - 1 = 9 (planar depth); over the top (z > 5) the far background (max range)."""
    w = _world(boxes=[[10.0, 0.0, 2.0, 20.0, 0.0, 0.0, 5.0]])
    cfg = CameraConfig()
    for img in (render_depth(w, (0.0, 0.0, 2.0, 0.0), cfg), render_reference_world(w, (0.0, 0.0, 2.0, 0.0), cfg),
                render_depth(w, (0.0, 0.0, 2.0, 0.0), cfg, per_pixel=True)):
        col = img[:, cfg.width // 2]
        face = col[(col > 8.9) & (col < 9.1)]
        assert face.size > 10 and np.allclose(face, 9.0, atol=1e-4)
        assert col[0] == cfg.max_range  # the top row looks up over the 5 m top


def test_box_edge_on_at_45_degrees_hits_its_corner():
    """A square box turned 45 deg shows its corner to the camera at 10 - sqrt(2); the centre-most columns' rays
    (1, +-a), a = 0.5 / fx, meet the faces x - |y| = 10 - sqrt(2) behind it at t = (10 - sqrt(2)) / (1 - a)."""
    w = _world(boxes=[[10.0, 0.0, 2.0, 2.0, 45.0, 0.0, 5.0]])
    cfg = CameraConfig()
    corner = 10.0 - math.sqrt(2.0)
    a = 0.5 / (50.0 / math.tan(math.radians(60.0)))
    for img in (render_depth(w, (0.0, 0.0, 2.0, 0.0), cfg), render_depth(w, (0.0, 0.0, 2.0, 0.0), cfg, per_pixel=True)):
        row = img[cfg.height // 2 - 1]
        assert row[49] == pytest.approx(corner / (1.0 - a), abs=1e-4) and row[50] == row[49]
    assert ray_depth_world((0.0, 0.0, 2.0), (1.0, 0.0, 0.0), w, 50.0) == pytest.approx(corner, abs=1e-12)


def test_fly_under_a_raised_cylinder_and_a_beam():
    """A raised cylinder (base 4, top 5) and a beam box (z 3..3.5) ahead of a camera at z 2: the level rows (at
    the camera's height) see past both, the rows looking up see them; the profile (camera height) is clear."""
    w = _world(cylinders=[[8.0, 0.0, 1.0, 5.0]], base=[4.0], boxes=[[12.0, 0.0, 0.5, 30.0, 0.0, 3.0, 3.5]])
    cfg = CameraConfig()
    cam = BatchCamera(cfg, [w])
    depth = cam.render(np.array([[0.0, 0.0, 2.0, 0.0]]))[0]
    ref = render_reference_world(w, (0.0, 0.0, 2.0, 0.0), cfg)
    assert np.abs(depth - ref).max() <= TOL
    mid = cfg.height // 2
    assert depth[mid, cfg.width // 2] == cfg.max_range  # just above the horizon: under both
    assert np.any(np.abs(depth[:mid, cfg.width // 2] - 11.75) < 1e-3)  # the beam's near face, 12 - 0.25
    assert np.all(cam.profile[0] == cfg.max_range)


def test_sphere_ahead_and_camera_inside_its_footprint():
    """A sphere r 2 at (10, 0, 2): the central ray reads 8 (the surface on the axis); a camera above a crown (over
    its footprint) looking down sees its top."""
    w = _world(ellipsoids=[[10.0, 0.0, 2.0, 2.0, 2.0, 2.0]])
    assert ray_depth_world((0.0, 0.0, 2.0), (1.0, 0.0, 0.0), w, 50.0) == pytest.approx(8.0, abs=1e-12)
    cfg = CameraConfig()
    img = render_depth(w, (0.0, 0.0, 2.0, 0.0), cfg)
    mid = img[cfg.height // 2 - 1: cfg.height // 2 + 1, cfg.width // 2 - 1: cfg.width // 2 + 1]
    assert np.all(np.abs(mid - 8.0) < 0.01)  # the four centre pixels, a quarter pixel off the axis
    down = dataclasses.replace(CameraConfig(), mount_pitch_deg=-60.0)
    _compare(w, [(10.0, 0.0, 7.0, 0.0), (9.0, 1.0, 5.0, 2.0)], down)


# --------------------------------------------------------------------------- renderer vs reference


def test_reference_scalar_ray_equals_its_image():
    """ray_depth_world (one ray) and render_reference_world_image (all pixels) agree on a mixed world."""
    w = random_world("mixed", 5)
    pose = random_poses(w, 1, 50)[0]
    img = render_reference_world_image(w, pose, 16, 12, 120.0, 104.8, 50.0, attitude=(0.1, -0.2))
    from tests.sim.reference_render import camera_axes

    fx = 8 / math.tan(math.radians(60.0))
    fy = 6 / math.tan(math.radians(52.4))
    fwd, left, up = camera_axes(pose[3], 0.1, -0.2)
    for i in range(12):
        for j in range(16):
            d = fwd - (j + 0.5 - 8) / fx * left - (i + 0.5 - 6) / fy * up
            assert ray_depth_world(pose[:3], d, w, 50.0) == pytest.approx(img[i, j], abs=1e-9)


def test_reference_of_a_cylinder_world_equals_the_cylinder_reference():
    """The kinds' reference and the original cylinder reference agree on ground cylinders (the oracle is one)."""
    w = random_world("mixed", 6)
    cyl = w.cylinders[w.cylinder_base == 0.0]
    pose = random_poses(w, 1, 60)[0]
    np.testing.assert_allclose(render_reference_world(cyl, pose, SMALL), render_reference(cyl, pose, SMALL),
                               atol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_level_renderer_matches_reference(kind):
    """Column caster (level camera), 100x80, per kind and mixed: 3 worlds x 4 poses within 1e-3 m."""
    seen = 0.0
    for seed in range(3):
        w = random_world(kind, seed)
        seen += _compare(w, random_poses(w, 4, 100 + seed), CameraConfig())
    assert seen > 0.2  # the solids fill at least a fifth of an image over the 12 poses


@pytest.mark.parametrize("kind", KINDS)
def test_tilted_renderer_matches_reference(kind):
    """Per-pixel caster: body mount at roll/pitch up to +-25 deg, and the per-pixel caster at zero attitude."""
    cfg = dataclasses.replace(CameraConfig(), mount="body")
    rng = np.random.default_rng(7)
    for seed in range(3):
        w = random_world(kind, 10 + seed)
        poses = random_poses(w, 4, 200 + seed)
        atts = [tuple(rng.uniform(-0.45, 0.45, 2)) for _ in poses]
        seen = _compare(w, poses, cfg, atts) + _compare(w, poses[:2], CameraConfig(), per_pixel=True)
        assert seen > 0.02, (seed, seen)


def test_mount_pitch_resize_and_custom_camera_match_reference():
    w = random_world("mixed", 20)
    poses = random_poses(w, 3, 301)
    seen = [_compare(w, poses, dataclasses.replace(CameraConfig(), mount_pitch_deg=-20.0)),
            _compare(w, poses[:2], dataclasses.replace(CameraConfig(), render="resize")),
            _compare(w, poses[:2], dataclasses.replace(CameraConfig(), render="resize", mount="body"), [(0.2, 0.1)] * 2),
            _compare(w, poses, CameraConfig(width=64, height=48, hfov_deg=90.0, capture_width=64, capture_height=48))]
    assert min(seen) > 0.02, seen


def test_camera_looking_straight_down_onto_every_kind():
    """Vertical rays (pitched -90 deg through mount + attitude limits is out of range, so -89.9 and a roll)."""
    w = _world(cylinders=[[0.0, 0.0, 1.5, 4.0]], base=[2.0], boxes=[[3.0, 0.0, 2.0, 2.0, 30.0, 0.0, 3.0]],
               ellipsoids=[[-3.0, 0.0, 3.0, 1.0, 1.5, 0.5]])
    cfg = dataclasses.replace(SMALL, mount="body", mount_pitch_deg=-89.0)
    _compare(w, [(0.0, 0.0, 8.0, 0.3), (3.0, 0.2, 6.0, 1.0), (-3.0, 0.0, 6.0, 0.0)], cfg, [(0.0, -0.01)] * 3)


def test_batch_camera_matches_render_depth_and_the_profile_reference():
    """BatchCamera over mixed worlds (one per drone, different sizes), level and body: every drone's image equals
    render_depth bit for bit; the profile is the reference's level ray at the camera height."""
    worlds = [random_world("mixed", 30), random_world("boxes", 31, n=5), random_world("ellipsoids", 32, n=40),
              _world(cylinders=[[5.0, 5.0, 1.0, 3.0]])]
    poses = np.array([random_poses(w, 1, 400 + n)[0] for n, w in enumerate(worlds)])
    att = np.random.default_rng(3).uniform(-0.3, 0.3, (4, 3))
    for cfg in (CameraConfig(), dataclasses.replace(CameraConfig(), mount="body")):
        cam = BatchCamera(cfg, worlds)
        assert cam.has_extra_solids
        depth = cam.render(poses, attitude=att).copy()
        for n, w in enumerate(worlds):
            np.testing.assert_array_equal(depth[n], render_depth(w, poses[n], cfg, attitude=att[n, :2]))
            ref = range_profile_world(w, poses[n], cfg.width, cfg.hfov_deg, cfg.max_range)
            assert np.abs(cam.profile[n] - ref).max() <= TOL, n
        part = cam.render(poses, index=np.array([2]), attitude=att)
        np.testing.assert_array_equal(part[2], depth[2])


def test_profile_sees_each_kind_at_the_camera_height():
    """A box, a sphere and a raised cylinder beside a camera at z 5, each at the camera height, seen in the
    profile; at z 1 (below the sphere and the raised cylinder) only the box."""
    w = _world(cylinders=[[10.0, -8.0, 1.0, 8.0]], base=[3.0], boxes=[[10.0, 0.0, 2.0, 2.0, 0.0, 0.0, 6.0]],
               ellipsoids=[[10.0, 8.0, 5.0, 1.5, 1.5, 1.5]])
    cfg = CameraConfig()
    cam = BatchCamera(cfg, [w, w])
    cam.render(np.array([[0.0, 0.0, 5.0, 0.0], [0.0, 0.0, 1.0, 0.0]]))
    for n, z in enumerate((5.0, 1.0)):
        ref = range_profile_world(w, (0.0, 0.0, z, 0.0), cfg.width, cfg.hfov_deg, cfg.max_range)
        assert np.abs(cam.profile[n] - ref).max() <= TOL
    assert np.sum(cam.profile[0] < 50) > np.sum(cam.profile[1] < 50) > 0


# -------------------------------------------------------------------- the cylinder path, bit for bit


def test_cylinder_only_world_renders_bit_for_bit_through_the_cylinder_kernels():
    """A World of ground cylinders (base 0, no other kinds) renders exactly as its cylinder array, in render_depth
    and BatchCamera (which keeps has_extra_solids False and the cylinder kernels)."""
    from dprl_flight.config import WorldConfig
    from dprl_flight.sim.world import generate_world

    w = generate_world("paper", 0, WorldConfig())
    assert not w.has_extra_solids
    poses = np.array(random_poses(w, 3, 500))
    for cfg in (CameraConfig(), dataclasses.replace(CameraConfig(), mount="body")):
        for p in poses:
            np.testing.assert_array_equal(render_depth(w, p, cfg, attitude=(0.1, 0.2)),
                                          render_depth(w.cylinders, p, cfg, attitude=(0.1, 0.2)))
        a, b = BatchCamera(cfg, [w] * 3), BatchCamera(cfg, [w.cylinders] * 3)
        assert not a.has_extra_solids
        att = np.full((3, 2), 0.1)
        np.testing.assert_array_equal(a.render(poses, attitude=att), b.render(poses, attitude=att))
        np.testing.assert_array_equal(a.profile, b.profile)
        np.testing.assert_array_equal(a.cyl, b.cyl)


# ----------------------------------------------------------------------------- distances, collisions


def test_box_distance_at_faces_edges_and_corners():
    """Box centre (0, 0), 4 x 2, yaw 90 deg (so 2 along x, 4 along y), z 1..3."""
    w = _world(boxes=[[0.0, 0.0, 4.0, 2.0, 90.0, 1.0, 3.0]], start=(10.0, 0.0, 2.0))
    cases = [
        ((2.0, 0.0, 2.0), 1.0),                      # beside the +x face (half-width 1 after the turn)
        ((0.0, 3.0, 2.0), 1.0),                      # beyond the +y face (half-length 2)
        ((2.0, 3.0, 2.0), math.sqrt(2.0)),           # off the vertical edge at (1, 2)
        ((2.0, 3.0, 4.0), math.sqrt(3.0)),           # off the top corner (1, 2, 3)
        ((2.0, 3.0, 0.0), math.sqrt(3.0)),           # off the bottom corner (1, 2, 1): under a raised box
        ((0.0, 0.0, 0.25), 0.75),                    # under it
        ((0.5, 1.5, 2.0), 0.0),                      # inside
        ((1.0, 2.0, 3.0), 0.0),                      # on the corner
        ((0.0, 0.0, 5.0), 2.0),                      # above
    ]
    pts = np.array([c[0] for c in cases])
    dist, idx = w.nearest_obstacle(pts)
    np.testing.assert_allclose(dist, [c[1] for c in cases], atol=1e-12)
    assert np.all(idx == 0) and w.solid_name(0) == "boxes[0]"


def test_box_distance_turned_30_degrees_against_sampled_surface():
    rng = np.random.default_rng(1)
    w = _world(boxes=[[1.0, -2.0, 3.0, 1.0, 30.0, 0.0, 2.0]], start=(20.0, 0.0, 2.0))
    pts = rng.uniform(-6.0, 6.0, (200, 3))
    dist, _ = w.nearest_obstacle(pts)
    # brute force: a dense grid over the solid
    g = np.linspace(-0.5, 0.5, 31)
    lx, ly, z = np.meshgrid(3.0 * g, 1.0 * g, np.linspace(0.0, 2.0, 21), indexing="ij")
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    solid = np.column_stack([1.0 + c * lx.ravel() - s * ly.ravel(), -2.0 + s * lx.ravel() + c * ly.ravel(), z.ravel()])
    brute = np.min(np.linalg.norm(pts[:, None] - solid[None], axis=2), axis=1)
    assert np.all(dist <= brute + 1e-9) and np.all(brute - dist < 0.06)


def test_ellipsoid_distance_against_sampled_surface():
    """Exact by bisection: never above the distance to any surface sample, and within the sampling's reach."""
    w = _world(ellipsoids=[[2.0, 1.0, 5.0, 3.0, 1.0, 0.5]], start=(20.0, 0.0, 2.0))
    rng = np.random.default_rng(2)
    pts = rng.uniform(-6.0, 10.0, (70, 3))
    dist, idx = w.nearest_obstacle(pts)
    th, ph = np.meshgrid(np.linspace(0, math.pi, 400), np.linspace(-math.pi, math.pi, 800), indexing="ij")
    surf = np.column_stack([2.0 + 3.0 * (np.sin(th) * np.cos(ph)).ravel(), 1.0 + (np.sin(th) * np.sin(ph)).ravel(),
                            5.0 + 0.5 * np.cos(th).ravel()])
    brute = np.array([np.min(np.linalg.norm(surf - p, axis=1)) for p in pts])
    inside = np.sum(((pts - [2.0, 1.0, 5.0]) / [3.0, 1.0, 0.5]) ** 2, axis=1) <= 1.0
    assert np.all(dist[inside] == 0.0)
    assert np.all(dist[~inside] <= brute[~inside] + 1e-9) and np.all(brute[~inside] - dist[~inside] < 0.02)
    assert w.nearest_obstacle([[2.0, 1.0, 7.0]])[0][0] == pytest.approx(1.5, abs=1e-9)  # above the pole
    assert w.nearest_obstacle([[7.0, 1.0, 5.0]])[0][0] == pytest.approx(2.0, abs=1e-9)  # off the long axis


def test_raised_cylinder_distance_and_mixed_index_order():
    w = _world(cylinders=[[0.0, 0.0, 1.0, 5.0], [20.0, 0.0, 1.0, 5.0]], base=[3.0, 0.0],
               boxes=[[0.0, 10.0, 2.0, 2.0, 0.0, 0.0, 2.0]], ellipsoids=[[0.0, -10.0, 2.0, 1.0, 1.0, 1.0]],
               start=(5.0, 5.0, 2.0))
    dist, idx = w.nearest_obstacle([[0.0, 0.0, 1.0], [2.0, 0.0, 4.0], [0.0, 12.0, 1.0], [0.0, -12.5, 2.0],
                                    [20.0, 0.0, 1.0]])
    np.testing.assert_allclose(dist, [2.0, 1.0, 1.0, 1.5, 0.0])  # under the raised cylinder: 3 - 1
    assert [w.solid_name(i) for i in idx] == ["cylinders[0]", "cylinders[0]", "boxes[0]", "ellipsoids[0]",
                                              "cylinders[1]"]
    assert w.contains([[0.0, 0.0, 1.0]]).tolist() == [True]  # contains stays the flight-area test


# --------------------------------------------------------------------------------- world files


def _mixed_dict() -> dict:
    return {"name": "yard", "cylinders": [[5.0, 0.0, 1.0, 4.0], [-5.0, 0.0, 0.3, 6.0, 4.5]],
            "boxes": [[0.0, 8.0, 10.0, 0.3, 15.0, 0.0, 2.5]], "ellipsoids": [[-5.0, 0.0, 7.0, 2.0, 2.0, 1.5]],
            "bounds": {"x": [-10.0, 10.0], "y": [-10.0, 10.0], "z": [0.0, 10.0]},
            "start": [0.0, 0.0, 2.0], "goal": [0.0, -8.0, 2.0]}


def test_world_file_round_trip_with_every_kind(tmp_path):
    w = world_from_dict(_mixed_dict())
    assert w.cylinder_base.tolist() == [0.0, 4.5] and w.has_extra_solids
    path = save_world(w, tmp_path / "yard.json")
    again = load_world(path)
    assert again == w and world_to_dict(again) == _mixed_dict()
    assert json.loads(path.read_text())["cylinders"][0] == [5.0, 0.0, 1.0, 4.0]  # base 0 stays 4 numbers
    assert '\n    [0.0, 8.0, 10.0, 0.3, 15.0, 0.0, 2.5]' in path.read_text()  # one solid per line
    other = copy.deepcopy(w)
    other.boxes[0, 4] = 16.0
    assert other != w


def test_cylinder_only_file_is_unchanged(tmp_path):
    data = _mixed_dict()
    del data["boxes"], data["ellipsoids"]
    data["cylinders"] = data["cylinders"][:1]
    w = world_from_dict(data)
    assert not w.has_extra_solids and set(world_to_dict(w)) == {"name", "cylinders", "bounds", "start", "goal"}
    assert w.boxes.shape == (0, 7) and w.ellipsoids.shape == (0, 6) and w.cylinder_base.tolist() == [0.0]


def _set(path, value):
    def mutate(d):
        node = d
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return mutate


BAD = [
    (_set(["boxes"], {"a": 1}), "boxes: expected a list of [x, y, sx, sy, yaw_deg, z0, z1]"),
    (_set(["boxes", 0], [1.0, 2.0]), "boxes[0]: expected [x, y, sx, sy, yaw_deg, z0, z1]"),
    (_set(["boxes", 0, 2], 0.0), "boxes[0]: sx must be > 0"),
    (_set(["boxes", 0, 3], -1.0), "boxes[0]: sy must be > 0"),
    (_set(["boxes", 0, 6], 0.0), "boxes[0]: need z0 < z1"),
    (_set(["boxes", 0, 4], float("nan")), "boxes[0].yaw_deg: expected a finite number"),
    (_set(["boxes", 0, 0], 2e6), "boxes[0].x: 2e+06 m is beyond the limit of 1e+06 m"),
    (_set(["boxes", 0, 5], True), "boxes[0].z0: expected a number"),
    (_set(["ellipsoids", 0, 5], 0.0), "ellipsoids[0]: rz must be > 0"),
    (_set(["ellipsoids", 0], [1.0, 2.0, 3.0, 4.0]), "ellipsoids[0]: expected [x, y, z, rx, ry, rz]"),
    (_set(["ellipsoids", 0, 3], 1e7), "ellipsoids[0].rx: 1e+07 m is beyond the limit"),
    (_set(["cylinders", 1, 4], 6.0), "cylinders[1]: base must be in [0, height)"),
    (_set(["cylinders", 1, 4], -1.0), "cylinders[1]: base must be in [0, height)"),
    (_set(["cylinders", 1], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]), "cylinders[1]: expected [x, y, radius, height] or"),
    (_set(["cylinders", 1, 4], "high"), "cylinders[1].base: expected a number"),
    (_set(["start"], [0.0, 8.0, 2.0]), "start: [0.0, 8.0, 2.0] lies inside boxes[0]"),
    (_set(["goal"], [-5.0, 0.0, 7.5]), "goal: [-5.0, 0.0, 7.5] lies inside ellipsoids[0]"),
    (_set(["goal"], [-5.0, 0.0, 5.0]), "goal: [-5.0, 0.0, 5.0] lies inside cylinders[1] [-5.0, 0.0, 0.3, 6.0, 4.5]"),
]


@pytest.mark.parametrize("mutate, entry", BAD)
def test_bad_solid_entries_name_the_file_and_entry(tmp_path, mutate, entry):
    data = _mixed_dict()
    mutate(data)
    path = tmp_path / "w.json"
    path.write_text(json.dumps(data))
    with pytest.raises(WorldError) as info:
        load_world(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and entry in msg, msg


def test_under_a_raised_cylinder_is_free():
    data = _mixed_dict()
    data["goal"] = [-5.0, 0.0, 2.0]  # under the raised cylinder (base 4.5) and the crown (z 5.5..8.5)
    assert world_from_dict(data).goal.tolist() == [-5.0, 0.0, 2.0]


def test_validate_world_direct_shapes():
    from dprl_flight.sim.world import validate_world

    w = world_from_dict(_mixed_dict())
    w.boxes = np.ones((1, 6))
    with pytest.raises(WorldError, match=r"<memory>: boxes: expected shape \(K, 7\)"):
        validate_world(w)
    w = world_from_dict(_mixed_dict())
    w.cylinder_base = np.zeros(3)
    with pytest.raises(WorldError, match=r"cylinder_base: expected shape \(2,\)"):
        validate_world(w)

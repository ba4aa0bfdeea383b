"""Mesh worlds (a user's own site, dprl_flight/sim/mesh.py): meshes made here with trimesh from known shapes (a box
room with a doorway, a row of trees) rendered and measured against the analytic renderer and distances of the same
shapes; loading, refusals, the start and goal checks, the env, SimDepth, the map planner and dprl-eval on a mesh."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("open3d")

from dprl_flight.config import Config  # noqa: E402
from dprl_flight.sim import mesh as mesh_mod  # noqa: E402
from dprl_flight.sim.camera import BatchCamera, render_depth  # noqa: E402
from dprl_flight.sim.mesh import MeshError, MeshScene, load_mesh, solids_mesh  # noqa: E402
from dprl_flight.sim.world import (  # noqa: E402
    World,
    WorldError,
    generate_world,
    load_world,
    save_world,
    world_from_dict,
    world_to_dict,
)

# Open3D brings an older TBB than numba's threading layer wants; numba says so once and uses its others
pytestmark = pytest.mark.filterwarnings("ignore:The TBB threading layer requires TBB")

BOUNDS = [[-10.0, 40.0], [-20.0, 20.0], [0.2, 10.0]]
BOUNDS_JSON = {"x": BOUNDS[0], "y": BOUNDS[1], "z": BOUNDS[2]}
START = [0.0, 0.0, 1.5]

# A room 10 x 8 m, walls 0.3 m thick and 4 m tall, a doorway 3 m wide and 2.5 m high in its west wall (x = 10) with
# a lintel above; inside, a pillar turned 30 degrees.
ROOM = [
    [10.0, -2.75, 0.3, 2.5, 0.0, 0.0, 4.0],
    [10.0, 2.75, 0.3, 2.5, 0.0, 0.0, 4.0],
    [10.0, 0.0, 0.3, 3.0, 0.0, 2.5, 4.0],  # the lintel
    [20.0, 0.0, 0.3, 8.3, 0.0, 0.0, 4.0],
    [15.0, 4.0, 10.3, 0.3, 0.0, 0.0, 4.0],
    [15.0, -4.0, 10.3, 0.3, 0.0, 0.0, 4.0],
    [16.0, 2.0, 1.0, 0.6, 30.0, 0.0, 4.0],
]
# A row of trees: trunks (cylinders) and sphere crowns.
TRUNKS = [[12.0, y, 0.3, 4.0] for y in (-6.0, -3.0, 0.0, 3.0, 6.0)]
CROWNS = [[12.0, y, 4.5, 1.2, 1.2, 1.2] for y in (-6.0, -3.0, 0.0, 3.0, 6.0)]


def room_world() -> World:
    return World(cylinders=np.zeros((0, 4)), boxes=ROOM, bounds=BOUNDS, start=START)


def trees_world() -> World:
    return World(cylinders=TRUNKS, ellipsoids=CROWNS, bounds=BOUNDS, start=START)


def mesh_world(solids: World, tmp_path: Path, name: str, sections: int = 128, subdivisions: int = 5) -> World:
    """The World with only `solids`'s shapes as a mesh file (OBJ), no analytic solids."""
    path = tmp_path / f"{name}.obj"
    solids_mesh(solids, sections=sections, subdivisions=subdivisions).export(path)
    return World(cylinders=np.zeros((0, 4)), bounds=BOUNDS, start=START, mesh=str(path))


def agree(a: np.ndarray, b: np.ndarray, tol: float) -> float:
    return float(np.mean(np.abs(a - b) <= tol))


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mesh")
    return {"room": (room_world(), mesh_world(room_world(), tmp, "room")),
            "trees": (trees_world(), mesh_world(trees_world(), tmp, "trees")), "tmp": tmp}


POSES = [(0.0, 0.0, 1.5, 0.0), (5.0, 1.0, 2.0, 0.2), (14.0, -1.0, 1.5, 0.3), (3.0, -8.0, 5.0, 1.0),
         (30.0, 2.0, 3.0, math.pi)]


@pytest.mark.parametrize("kind", ["room", "trees"])
def test_level_render_matches_the_analytic_shapes(worlds, kind):
    analytic, meshed = worlds[kind]
    cam = Config().camera
    for pose in POSES:
        a = render_depth(analytic, pose, cam)
        m = render_depth(meshed, pose, cam)
        assert m.shape == a.shape and m.dtype == np.float32
        # boxes are exact as triangles; the trees' tessellation moves a silhouette pixel or two
        assert agree(a, m, 0.02) >= (0.998 if kind == "room" else 0.99), pose
        assert m.max() <= cam.max_range


@pytest.mark.parametrize("kind", ["room", "trees"])
def test_tilted_render_matches_the_analytic_shapes(worlds, kind):
    analytic, meshed = worlds[kind]
    body = dataclasses.replace(Config().camera, mount="body")
    pitched = dataclasses.replace(Config().camera, mount_pitch_deg=-20.0)
    for pose, att in zip(POSES, [(0.1, -0.2), (-0.3, 0.1), (0.2, 0.25), (0.0, -0.4), (0.15, 0.0)]):
        for cam in (body, pitched):
            a = render_depth(analytic, pose, cam, attitude=att)
            m = render_depth(meshed, pose, cam, attitude=att)
            assert agree(a, m, 0.02) >= (0.998 if kind == "room" else 0.99), (pose, att, cam.mount)


def test_mesh_and_solids_together_are_the_nearer_of_both(worlds):
    """A world with solids and a mesh: the room as solids and the trees as a mesh renders as all of them analytic."""
    both = World(cylinders=TRUNKS, ellipsoids=CROWNS, boxes=ROOM, bounds=BOUNDS, start=START)
    mixed = dataclasses.replace(room_world(), mesh=worlds["trees"][1].mesh)
    cam = Config().camera
    for pose in POSES[:3]:
        assert agree(render_depth(both, pose, cam), render_depth(mixed, pose, cam), 0.02) >= 0.99
    pts = np.array([[12.0, 1.0, 2.0], [10.5, 2.0, 1.0], [5.0, 0.0, 1.5]])
    d_both, _ = both.nearest_obstacle(pts)
    d_mixed, _ = mixed.nearest_obstacle(pts)
    np.testing.assert_allclose(d_mixed, d_both, atol=0.01)


def test_resize_render_matches(worlds):
    analytic, meshed = worlds["room"]
    cam = dataclasses.replace(Config().camera, render="resize", capture_width=160, capture_height=120)
    assert agree(render_depth(analytic, POSES[1], cam), render_depth(meshed, POSES[1], cam), 0.02) >= 0.99


@pytest.mark.parametrize("kind", ["room", "trees"])
def test_nearest_distance_matches_world_nearest_obstacle(worlds, kind):
    analytic, meshed = worlds[kind]
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(5, 25, 400), rng.uniform(-8, 8, 400), rng.uniform(0.2, 7, 400)])
    d_a, _ = analytic.nearest_obstacle(pts)
    pts, d_a = pts[d_a > 0.05], d_a[d_a > 0.05]  # outside the solids (the mesh's distance is unsigned)
    d_m, idx = meshed.nearest_obstacle(pts)
    assert np.all(idx == 0) and meshed.solid_name(0) == "mesh"
    np.testing.assert_allclose(d_m, d_a, atol=2e-3 if kind == "room" else 0.01)


def test_collisions_at_a_wall_and_none_in_the_doorway(worlds):
    """The env's privileged distance (and so its crash test) on the mesh room equals the analytic room's: at a wall
    a crash, in the doorway none."""
    from dprl_flight.sim.env import NavVectorEnv

    analytic, meshed = worlds["room"]
    cfg = Config()
    pts = np.array([[10.0, 0.0, 1.2],   # the middle of the doorway: 1.35 m to the jambs, 1.3 m to the lintel
                    [9.4, -3.0, 1.5],   # 0.45 m in front of the west wall
                    [15.0, 3.5, 2.0],   # 0.35 m from the north wall, inside the room
                    [14.0, 0.0, 2.0]])  # in the room, clear
    out = {}
    for name, w in (("analytic", analytic), ("mesh", meshed)):
        env = NavVectorEnv(cfg, [w], num_envs=len(pts))
        env.reset(seed=0)
        env.model.position[:] = pts
        out[name] = env._nearest_obstacles()
    np.testing.assert_allclose(out["mesh"][0], out["analytic"][0], atol=2e-3)
    crash = out["mesh"][0] < cfg.reward.crash_distance
    assert crash.tolist() == [False, True, True, False]
    # the bearing points at the same wall (the closest points agree)
    np.testing.assert_allclose(np.cos(out["mesh"][1][1:3]), np.cos(out["analytic"][1][1:3]), atol=1e-3)


def test_env_renders_the_mesh_and_steps(worlds):
    from dprl_flight.sim.env import NavVectorEnv

    analytic, meshed = worlds["trees"]
    cfg = Config()
    envs = [NavVectorEnv(cfg, [w], num_envs=3) for w in (analytic, meshed)]
    for env in envs:
        env.reset(seed=1)
    for _ in range(5):
        for env in envs:
            obs, *_ , info = env.step(np.tile([2.0, 0.0, 0.0, 0.0], (3, 1)))
    a, m = envs[0].camera.depth, envs[1].camera.depth
    assert agree(a, m, 0.02) >= 0.99
    assert agree(envs[0].camera.profile, envs[1].camera.profile, 0.02) >= 0.99
    np.testing.assert_allclose(envs[1].obstacle_distance, envs[0].obstacle_distance, atol=0.01)


def test_batch_camera_groups_drones_by_scene(worlds):
    """Drones of different worlds in one BatchCamera: each gets its own world's mesh (or none)."""
    cam = Config().camera
    room_a, room_m = worlds["room"]
    trees_a, trees_m = worlds["trees"]
    poses = np.array([POSES[1], POSES[1], POSES[2]], dtype=np.float64)
    bc = BatchCamera(cam, [room_m, trees_m, trees_a])
    depth = bc.render(poses).copy()
    for n, w in enumerate((room_a, trees_a, trees_a)):
        assert agree(depth[n], render_depth(w, poses[n], cam), 0.02) >= 0.99


def test_sim_depth_renders_the_mesh(worlds):
    from dprl_flight.fly.depth import SimDepth

    analytic, meshed = worlds["room"]
    cfg = Config()
    frame = SimDepth(cfg, meshed).latest((5.0, 1.0, 2.0, 0.2))
    want = np.maximum(render_depth(analytic, (5.0, 1.0, 2.0, 0.2), cfg.camera), 0.001)
    assert agree(frame.depth_m, want, 0.02) >= 0.998


def test_map_planner_blocks_the_mesh(worlds):
    from dprl_flight.eval.scripted import MapPlanner

    analytic, meshed = worlds["room"]
    planner = MapPlanner(Config(), [analytic])
    _, _, occ_a = planner._grid(analytic, [1.5])
    _, _, occ_m = planner._grid(meshed, [1.5])
    assert occ_a.sum() > 0
    assert np.mean(occ_a != occ_m) < 0.002


def test_world_file_with_a_relative_mesh_loads_and_round_trips(worlds, tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    solids_mesh(room_world()).export(site / "room.ply")
    (site / "w.json").write_text(json.dumps({"mesh": "room.ply", "bounds": BOUNDS_JSON, "start": START,
                                             "goal": [35.0, 0.0, 2.0]}))
    w = load_world(site / "w.json")
    assert Path(w.mesh) == (site / "room.ply").resolve() and w.mesh_scene.num_triangles == 12 * len(ROOM)
    assert world_to_dict(w)["mesh"] == w.mesh
    save_world(w, tmp_path / "copy.json")
    assert load_world(tmp_path / "copy.json").mesh == w.mesh
    assert load_world(tmp_path / "copy.json") == w
    assert w.mesh_scene is load_world(site / "w.json").mesh_scene  # loaded once per process
    # a world without a mesh writes no "mesh" key: its file is what it always was
    assert "mesh" not in world_to_dict(room_world())


@pytest.mark.parametrize("suffix", ["stl", "glb", "obj", "ply"])
def test_formats_load(tmp_path, suffix):
    m = trimesh.creation.box(extents=[1.0, 2.0, 3.0])
    m.export(tmp_path / f"b.{suffix}")
    got = load_mesh(tmp_path / f"b.{suffix}")
    assert len(got.faces) == 12
    np.testing.assert_allclose(np.asarray(got.bounds), m.bounds, atol=1e-6)


def test_bad_mesh_files_are_refused_with_one_clear_line(tmp_path, monkeypatch):
    def refused(mesh_name: str, content: bytes | None) -> str:
        if content is not None:
            (tmp_path / mesh_name).write_bytes(content)
        wf = tmp_path / f"w-{mesh_name}.json"
        wf.write_text(json.dumps({"mesh": mesh_name, "bounds": BOUNDS_JSON, "start": START}))
        with pytest.raises(WorldError) as exc:
            load_world(wf)
        text = str(exc.value)
        assert "\n" not in text and str(wf) in text and "mesh" in text and mesh_name in text
        return text

    assert "no such mesh file" in refused("missing.obj", None)
    assert "no triangles" in refused("garbage.obj", b"this is not a mesh\n")
    refused("broken.stl", b"solid x\nfacet normal 0 0\n")
    refused("broken.glb", b"glTF\x02\x00\x00\x00garbage")
    far = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    far.apply_translation([2e6, 0.0, 0.0])
    far.export(tmp_path / "far.obj")
    assert "beyond the limit of 1e+06 m" in refused("far.obj", None)
    monkeypatch.setattr(mesh_mod, "MAX_TRIANGLES", 10)
    trimesh.creation.box(extents=[1.0, 1.0, 1.0]).export(tmp_path / "many.obj")
    assert "12 triangles, beyond the limit of 10" in refused("many.obj", None)
    with pytest.raises(WorldError, match="mesh: expected the path"):
        world_from_dict({"mesh": 3, "bounds": BOUNDS_JSON, "start": START})
    with pytest.raises(MeshError, match="no triangles"):
        MeshScene(np.zeros((3, 3)), np.zeros((0, 3)))


def test_start_and_goal_are_checked_against_the_mesh(worlds):
    path = worlds["room"][1].mesh
    base = {"mesh": path, "bounds": BOUNDS_JSON, "start": START}
    world_from_dict(dict(base, goal=[10.0, 0.0, 1.5]))  # in the doorway: 1.35 m from the jambs, fine
    with pytest.raises(WorldError, match=r"start: \[10.0, -3.0, 1.5\] lies inside the mesh"):
        world_from_dict(dict(base, start=[10.0, -3.0, 1.5]))  # inside the west wall (a closed box)
    with pytest.raises(WorldError, match=r"goal: \[9.5, -3.0, 1.5\] is 0.35 m from the mesh .*at least 1 m"):
        world_from_dict(dict(base, goal=[9.5, -3.0, 1.5]))
    with pytest.raises(WorldError, match=r"start: .* lies inside the mesh"):
        world_from_dict(dict(base, start=[16.0, 2.0, 1.0]))  # inside the turned pillar


def test_config_world_mesh_joins_generated_worlds(worlds):
    cfg = Config()
    cfg.world.mesh = worlds["trees"][1].mesh
    cfg.world.num_obstacles = 5
    w = generate_world("paper", 0, cfg.world)
    assert w.mesh == worlds["trees"][1].mesh and len(w.cylinders) == 5
    d, idx = w.nearest_obstacle(np.array([[12.0, 0.0, 2.0]]))
    assert w.solid_name(int(idx[0])) == "mesh" and d[0] < 0.5


def test_dprl_eval_runs_on_a_mesh_world(worlds, tmp_path):
    from dprl_flight.cli.eval import main

    wf = tmp_path / "site.json"
    wf.write_text(json.dumps({"mesh": worlds["room"][1].mesh, "bounds": BOUNDS_JSON, "start": START,
                              "goal": [35.0, 10.0, 2.0]}))
    out = tmp_path / "eval"
    rc = main(["pretrained", "--worlds", str(wf), "--episodes", "3", "--out", str(out), "--no-figure",
               "--set", "episode.max_steps=150"])
    assert rc == 0
    report = json.loads((out / "pretrained.json").read_text())
    assert report  # the metrics were written


def test_dprl_fly_goal_check_and_sim_depth_source(worlds):
    """dprl-fly --depth sim --world site.json: the source renders the mesh; a goal in or near the mesh is refused."""
    from dprl_flight.config import FlyConfig
    from dprl_flight.fly.bridge import goal_problem
    from dprl_flight.fly.depth import SimDepth, make_depth_source

    meshed = worlds["room"][1]
    fly = FlyConfig()
    assert isinstance(make_depth_source("sim", Config(), meshed), SimDepth)
    problem = goal_problem(np.array([9.8, -3.0, 2.0]), fly, meshed)
    assert problem is not None and "inside the world's mesh" in problem and meshed.mesh in problem
    assert goal_problem(np.array([14.0, 0.0, 2.0]), fly, meshed) is None  # inside the room, clear of the walls


def test_sitl_crash_names_the_mesh(worlds):
    """dprl-sitl's crash check (World.nearest_obstacle) names the mesh."""
    from dprl_flight.sitl.vehicle import SitlVehicle

    meshed = worlds["room"][1]
    lines = []
    v = SitlVehicle(Config(), meshed, "ardupilot", None, ekf_delay=0.5, rate=50.0, out=lines.append)
    v.position[:] = [9.5, -3.0, 1.5]  # 0.35 m from the west wall
    v._check_crash()
    assert any("CRASH" in line and "obstacle mesh at 0.35 m" in line and meshed.mesh in line for line in lines), lines
    d, idx = meshed.nearest_obstacle(np.array([[9.5, -3.0, 1.5]]))
    assert meshed.solid_name(int(idx[0])) == "mesh" and abs(d[0] - 0.35) < 1e-3
    both = dataclasses.replace(trees_world(), mesh=meshed.mesh)
    d, idx = both.nearest_obstacle(np.array([[9.5, -3.0, 1.5]]))
    assert both.solid_name(int(idx[0])) == "mesh" and int(idx[0]) == both.num_solids


def test_batch_camera_resize_and_body_mount(worlds):
    """BatchCamera with `render = "resize"` (the mesh at the capture size, before the resize) and with a body-fixed,
    pitched camera: as the analytic shapes."""
    analytic, meshed = worlds["room"]
    poses = np.array([POSES[1], POSES[2]], dtype=np.float64)
    att = np.array([[0.1, -0.15, 0.0], [-0.2, 0.1, 0.0]])
    for cam in (dataclasses.replace(Config().camera, render="resize", capture_width=160, capture_height=120),
                dataclasses.replace(Config().camera, mount="body", mount_pitch_deg=-10.0)):
        got = BatchCamera(cam, [meshed, meshed])
        want = BatchCamera(cam, [analytic, analytic])
        a = want.render(poses, attitude=att).copy()
        m = got.render(poses, attitude=att)
        assert agree(a, m, 0.02) >= 0.99, cam.render
        assert agree(want.profile, got.profile, 0.02) >= 0.99

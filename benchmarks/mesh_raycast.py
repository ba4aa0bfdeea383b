"""Which CPU ray caster renders a user's mesh world (docs/worlds.md, "A user's own site: mesh worlds"): rays/s at the
eval batch sizes, the distance queries (collision, the privileged nearest-obstacle distance) and the install cost.

    .venv/bin/python benchmarks/mesh_raycast.py [--drones 64] [--rounds 7] [--env-steps 40] \
        [--out docs/results/worlds/mesh_raycast.json]

The mesh: the `mixed` generator's seed-0 world (~130 solids) triangulated by `mesh.solids_mesh` (cylinders with
`--sections` sides, ellipsoids as icospheres, boxes as 12 triangles): ~10k triangles, the size of a small
photogrammetry scan once decimated. Rays: `--drones` cameras at random poses inside the 60 m disc at 2-8 m, level,
HFOV 120 deg, 50x40 and 100x80 pixels (the pixel rays of camera.py, forward component 1, so every caster's t is the
planar depth directly), max_range 50 m. Each figure is the best of `--rounds` (the machine is shared). Candidates:

- open3d: `open3d.t.geometry.RaycastingScene` (Embree inside, threaded): cast_rays, compute_distance.
- embreex: Intel Embree 4 through `embreex.rtcore_scene.EmbreeScene.run` (what trimesh.ray.ray_pyembree uses),
  one rtcIntersect1 per ray from Cython, one thread; distance: trimesh.proximity.closest_point (needs rtree).
- trimesh: trimesh's own numpy ray/triangle caster (`trimesh.ray.ray_triangle`), a small batch only.
- analytic: this project's numba renderer of the same solids (camera.BatchCamera), the reference speed.

Open3D and trimesh are the project's dependencies; embreex and rtree (trimesh's numpy caster and its closest_point,
which also needs scipy) may be installed out of the venv (pip install --target DIR) and put on PYTHONPATH for the
run (the committed JSON: PYTHONPATH=/tmp/rtree_site); a candidate that cannot be imported is reported as missing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np

from dprl_flight.config import Config
from dprl_flight.sim.camera import BatchCamera, intrinsics, render_depth
from dprl_flight.sim.mesh import camera_rays, solids_mesh
from dprl_flight.sim.world import generate_world


# Measured by hand on this machine (pip from the local package index, wheels cached, 2026-12): the install cost.
INSTALL = {
    "open3d-cpu 0.20.0": {"pip_install_s": 35.1, "installed_mb_with_deps": 612, "open3d_folder_mb": 312,
                          "new_packages": 41, "note": "pip install --target DIR open3d-cpu: dash, flask, plotly, "
                          "ipywidgets, nbformat, pydantic, ... (no package of the venv up- or downgraded)"},
    "embreex 4.4.0.post1 + trimesh 5.2.5": {"pip_install_s": 3.6, "installed_mb_with_deps": 52,
                                            "note": "trimesh's closest_point also needs rtree and scipy"},
}


def best(fn, rounds: int) -> float:
    fn()  # warm-up (BVH build, JIT)
    times = []
    for _ in range(rounds):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def dist_size(names: list[str]) -> float | None:
    """Installed size (MB) of the packages' top-level folders found on sys.path."""
    total = 0
    found = False
    for name in names:
        for base in sys.path:
            for cand in (os.path.join(base, name), os.path.join(base, name + ".libs")):
                if os.path.isdir(cand):
                    found = True
                    for root, _, files in os.walk(cand):
                        total += sum(os.path.getsize(os.path.join(root, f)) for f in files)
            if found:
                break
    return round(total / 1e6, 1) if found else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--sections", type=int, default=16)
    ap.add_argument("--subdivisions", type=int, default=2)
    ap.add_argument("--env-steps", type=int, default=40, help="env steps per round (the env figures)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    cfg = Config()
    world = generate_world("mixed", 0, cfg.world)
    tm = solids_mesh(world, sections=args.sections, subdivisions=args.subdivisions)
    verts = np.asarray(tm.vertices, dtype=np.float32)
    faces = np.asarray(tm.faces, dtype=np.int32)
    rng = np.random.default_rng(0)
    n = args.drones
    rho = 60.0 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * math.pi, n)
    poses = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(2, 8, n), rng.uniform(-math.pi, math.pi, n)])
    # keep the cameras outside the solids (a ray from inside a solid sees its inside faces)
    d, _ = world.nearest_obstacle(poses[:, :3])
    poses = poses[d > 0.5]
    while len(poses) < n:
        extra = np.array([[rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(2, 8), rng.uniform(-3, 3)]])
        if world.nearest_obstacle(extra[:, :3])[0][0] > 0.5:
            poses = np.vstack([poses, extra])
    points = poses[:, :3]
    result: dict = {"cpu": cpu_name(), "cores": os.cpu_count(), "install": INSTALL, "drones": n,
                    "triangles": int(len(faces)),
                    "solids": int(world.num_solids), "rounds": args.rounds, "max_range_m": 50.0, "casters": {}}
    print(f"mesh: {len(faces)} triangles ({world.num_solids} solids of mixed-seed0), {n} drones, cpu {result['cpu']} "
          f"x{os.cpu_count()}")

    sizes = {"50x40": (50, 40), "100x80": (100, 80)}
    rays = {}
    for key, (w, h) in sizes.items():
        cam = Config().camera
        cam.width, cam.height = w, h
        o, dd = camera_rays(poses, cam)
        rays[key] = (np.ascontiguousarray(o.reshape(-1, 3), dtype=np.float32),
                     np.ascontiguousarray(dd.reshape(-1, 3), dtype=np.float32), cam)

    ref = {}  # the analytic planar depth of every pixel, to check each caster's answer
    for key, (o, dd, cam) in rays.items():
        ref[key] = np.stack([render_depth(world, p, cam) for p in poses]).reshape(-1)

    def agree(key, t):
        t = np.minimum(np.where(np.isfinite(t), t, 50.0), 50.0)
        r = ref[key]
        ground = rays[key][0][:, 2] / np.maximum(-rays[key][1][:, 2], 1e-9)  # the analytic ground, not in the mesh
        t = np.where(rays[key][1][:, 2] < 0, np.minimum(t, ground), t)
        return round(float(np.mean(np.abs(t - r) < 0.05)), 4)

    # ---- analytic reference (numba)
    for key, (o, dd, cam) in rays.items():
        bc = BatchCamera(cam, [world] * n)
        sec = best(lambda: bc.render(poses), args.rounds)
        result["casters"].setdefault("analytic", {})[key] = {"s": sec, "rays_per_s": len(o) / sec}
        print(f"analytic numba  {key:7s}: {sec * 1e3:8.2f} ms  {len(o) / sec / 1e6:7.2f} Mrays/s")

    # ---- open3d
    try:
        t0 = time.perf_counter()
        import open3d as o3d
        import_s = time.perf_counter() - t0
        scene = o3d.t.geometry.RaycastingScene()
        t0 = time.perf_counter()
        scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces.astype(np.uint32)))
        scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32)))  # the BVH is built on the first query
        build = time.perf_counter() - t0
        entry = {"version": o3d.__version__, "import_s": import_s, "build_s": build,
                 "install_mb": dist_size(["open3d"])}
        for key, (o, dd, cam) in rays.items():
            r6 = o3d.core.Tensor(np.ascontiguousarray(np.concatenate([o, dd], axis=1)))
            out = {}
            sec = best(lambda: out.__setitem__("t", scene.cast_rays(r6)["t_hit"].numpy()), args.rounds)
            entry[key] = {"s": sec, "rays_per_s": len(o) / sec, "agree_5cm": agree(key, out["t"])}
            print(f"open3d          {key:7s}: {sec * 1e3:8.2f} ms  {len(o) / sec / 1e6:7.2f} Mrays/s  "
                  f"agree {entry[key]['agree_5cm']}")
        q = o3d.core.Tensor(points.astype(np.float32))
        sec = best(lambda: scene.compute_distance(q), args.rounds)
        dist = scene.compute_distance(q).numpy()
        exact = world.nearest_obstacle(points)[0]
        entry["distance"] = {"s": sec, "points": n, "max_error_m": float(np.max(np.abs(dist - exact)))}
        print(f"open3d distance : {sec * 1e3:8.3f} ms for {n} points, max error vs analytic "
              f"{entry['distance']['max_error_m']:.4f} m")
        result["casters"]["open3d"] = entry
    except ImportError as exc:
        result["casters"]["open3d"] = {"missing": str(exc)}
        print(f"open3d: missing ({exc})")

    # ---- embreex
    try:
        t0 = time.perf_counter()
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
        import_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        es = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=es, vertices=verts[faces])  # (F, 3, 3): a triangle soup
        es.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
        build = time.perf_counter() - t0
        entry = {"import_s": import_s, "build_s": build, "install_mb": dist_size(["embreex"])}
        for key, (o, dd, cam) in rays.items():
            out = {}
            far = np.full(len(o), 50.0, np.float32)

            def cast():
                res = es.run(o, dd, dists=far.copy(), output=1)
                t = res["tfar"]
                out["t"] = np.where(res["geomID"] >= 0, t, np.inf)
            sec = best(cast, args.rounds)
            entry[key] = {"s": sec, "rays_per_s": len(o) / sec, "agree_5cm": agree(key, out["t"])}
            print(f"embreex         {key:7s}: {sec * 1e3:8.2f} ms  {len(o) / sec / 1e6:7.2f} Mrays/s  "
                  f"agree {entry[key]['agree_5cm']}")
        try:
            import rtree  # noqa: F401  (trimesh.proximity needs it)
            import trimesh
            mesh = trimesh.Trimesh(verts, faces, process=False)
            sec = best(lambda: trimesh.proximity.closest_point(mesh, points), args.rounds)
            dist = trimesh.proximity.closest_point(mesh, points)[1]
            exact = world.nearest_obstacle(points)[0]
            entry["distance"] = {"s": sec, "points": n, "via": "trimesh.proximity.closest_point (rtree)",
                                 "max_error_m": float(np.max(np.abs(dist - exact)))}
            print(f"trimesh distance: {sec * 1e3:8.3f} ms for {n} points (rtree)")
        except ImportError as exc:
            entry["distance"] = {"missing": str(exc)}
        result["casters"]["embreex"] = entry
    except ImportError as exc:
        result["casters"]["embreex"] = {"missing": str(exc)}
        print(f"embreex: missing ({exc})")

    # ---- what the project calls: MeshScene.render (ray generation + cast + clip), MeshScene.distance / closest
    from dprl_flight.sim.mesh import MeshScene
    ms = MeshScene(verts, faces)
    entry = {}
    for key, (o, dd, cam) in rays.items():
        sec = best(lambda: ms.render(poses, cam), args.rounds)
        entry[key] = {"s": sec, "rays_per_s": len(o) / sec}
        print(f"MeshScene.render {key:7s}: {sec * 1e3:8.2f} ms  {len(o) / sec / 1e6:7.2f} Mrays/s (rays made + cast)")
    entry["closest_s"] = best(lambda: ms.closest(points), args.rounds)
    print(f"MeshScene.closest: {entry['closest_s'] * 1e3:8.3f} ms for {n} points")
    result["mesh_scene"] = entry

    # ---- the env at the eval batch: NavVectorEnv on the mesh world against the same solids analytic
    import tempfile

    from dprl_flight.sim.env import NavVectorEnv
    from dprl_flight.sim.world import World
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "site.ply")
        tm.export(path)
        meshed = World(cylinders=np.zeros((0, 4)), bounds=world.bounds, start=world.start, mesh=path)
        envs = {"analytic": NavVectorEnv(cfg, [world] * n), "mesh": NavVectorEnv(cfg, [meshed] * n)}
        act_rng = np.random.default_rng(1)
        actions = np.column_stack([act_rng.uniform(0.5, 3, (args.env_steps, n)).reshape(-1),
                                   act_rng.uniform(-1, 1, (args.env_steps * n, 2)),
                                   act_rng.uniform(-0.5, 0.5, args.env_steps * n)]).reshape(args.env_steps, n, 4)
        for env in envs.values():
            env.reset(seed=0)
            for k in range(3):
                env.step(actions[k])
        steps = {k: [] for k in envs}
        parts = {k: {"render": [], "nearest": []} for k in envs}
        for _ in range(args.rounds):
            for name, env in envs.items():
                t = time.perf_counter()
                for k in range(args.env_steps):
                    env.step(actions[k])
                steps[name].append(n * args.env_steps / (time.perf_counter() - t))
                poses6 = np.concatenate([env.model.position, env.model.yaw[:, None]], axis=1)
                t = time.perf_counter()
                env.camera.render(poses6)
                parts[name]["render"].append(time.perf_counter() - t)
                t = time.perf_counter()
                env._nearest_obstacles()
                parts[name]["nearest"].append(time.perf_counter() - t)
        result["env"] = {"drones": n, "camera": f"{cfg.camera.width}x{cfg.camera.height}", "steps_per_round":
                         args.env_steps}
        for name in envs:
            result["env"][name] = {"env_steps_per_s": max(steps[name]),
                                   "render_ms": 1e3 * float(np.median(parts[name]["render"])),
                                   "nearest_ms": 1e3 * float(np.median(parts[name]["nearest"]))}
            print(f"env {name:8s}: {max(steps[name]):8.0f} env-steps/s  render "
                  f"{result['env'][name]['render_ms']:.2f} ms  nearest {result['env'][name]['nearest_ms']:.3f} ms "
                  f"per batch of {n}")
        result["env"]["mesh_over_analytic"] = result["env"]["mesh"]["env_steps_per_s"] / \
            result["env"]["analytic"]["env_steps_per_s"]

    # ---- trimesh's numpy caster, a small batch (it is far slower)
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector
    mesh = trimesh.Trimesh(verts, faces, process=False)
    rmi = RayMeshIntersector(mesh)
    o, dd, _ = rays["50x40"]
    m = 200
    try:
        sec = best(lambda: rmi.intersects_first(o[:m], dd[:m]), 1)
        result["casters"]["trimesh_numpy"] = {"50x40_first_200_rays": {"s": sec, "rays_per_s": m / sec}}
        print(f"trimesh numpy   : {sec * 1e3:8.2f} ms for {m} rays  {m / sec / 1e6:7.3f} Mrays/s")
    except ImportError as exc:  # its triangle tree needs rtree
        result["casters"]["trimesh_numpy"] = {"missing": str(exc)}

    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=2)
            fh.write("\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

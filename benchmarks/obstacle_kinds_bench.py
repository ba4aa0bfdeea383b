"""Render speed of the solid kinds (issue 35): BatchCamera frames/s, cylinder-only vs boxes / ellipsoids / raised
cylinders / a mix, with as many solids as the paper's forest, measured in the same run.

    .venv/bin/python benchmarks/obstacle_kinds_bench.py [--drones 64] [--threads 2] [--repeats 7] [--batches 20]
                                                        [--out obstacle_kinds.json]

Worlds: the paper training world (`generate_world("paper", 0)`, 70 cylinders) and the same 70 footprints turned
into each kind: "boxes" (a square box of the cylinder's diameter, random yaw, z 0..height), "ellipsoids" (a crown
of the cylinder's radius around 0.7 height), "raised" (the cylinder from half its height up), and "mixed" (a
quarter of each, with ground cylinders for the rest). 64 drones at 1-5 m, >= 1 m from every solid, any yaw;
level (column caster) and body-mounted at roll and pitch uniform in +-15 deg (per-pixel caster). Figure: best of
`repeats` runs of `batches` BatchCamera.render calls, frames/s, and the ratio to cylinder-only. The render is what
the kinds change; the env step around it (`dprl-sim bench`: ~22-24 k env-steps/s level at 64 drones) does not
take Worlds yet (dprl_flight/sim/env.py passes `w.cylinders`), so no env-step figure here. On a shared 2-core
machine single runs scatter; the best-of figures are the ones to compare.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numba
import numpy as np

from dprl_flight.config import CameraConfig, WorldConfig
from dprl_flight.sim.camera import BatchCamera
from dprl_flight.sim.world import World, generate_world


def kind_worlds(seed: int = 0) -> dict[str, World]:
    base = generate_world("paper", seed, WorldConfig())
    cyl = base.cylinders
    rng = np.random.default_rng(seed)
    k = len(cyl)
    x, y, r, h = cyl.T
    boxes = np.column_stack([x, y, 2 * r, 2 * r, rng.uniform(-180, 180, k), np.zeros(k), h])
    ell = np.column_stack([x, y, 0.7 * h, r, r, 0.3 * h])
    common = dict(bounds=base.bounds, start=base.start)
    q = np.arange(k) % 4
    worlds = {
        "cylinders": base,
        "boxes": World(cylinders=np.zeros((0, 4)), boxes=boxes, **common),
        "ellipsoids": World(cylinders=np.zeros((0, 4)), ellipsoids=ell, **common),
        "raised": World(cylinders=cyl, cylinder_base=0.5 * h, **common),
        "mixed": World(cylinders=cyl[(q == 0) | (q == 3)], cylinder_base=np.where(q == 3, 0.5 * h, 0.0)[(q == 0) | (q == 3)],
                       boxes=boxes[q == 1], ellipsoids=ell[q == 2], **common),
    }
    return worlds


def poses_in(world: World, n: int, rng) -> np.ndarray:
    out = []
    while len(out) < n:
        p = np.array([*rng.uniform(-55, 55, 2), rng.uniform(1.0, 5.0)])
        if world.nearest_obstacle(p)[0][0] >= 1.0:
            out.append([*p, rng.uniform(-math.pi, math.pi)])
    return np.array(out)


def frames_per_s(cam: BatchCamera, poses, attitude, repeats: int, batches: int) -> float:
    cam.render(poses, attitude=attitude)  # compile / warm
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(batches):
            cam.render(poses, attitude=attitude)
        best = min(best, time.perf_counter() - t0)
    return len(poses) * batches / best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, default=64)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--out", default=None, help="also write the figures as JSON")
    args = ap.parse_args()
    if args.threads is not None:
        numba.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    worlds = kind_worlds()
    att = np.column_stack([rng.uniform(-0.26, 0.26, (args.drones, 2)), np.zeros(args.drones)])
    result = {"drones": args.drones, "threads": numba.get_num_threads(), "solids": worlds["mixed"].num_solids,
              "frames_per_s": {}, "ratio_to_cylinders": {}}
    for mount in ("level", "body"):
        cfg = dataclasses.replace(CameraConfig(), mount=mount)
        figures = {}
        for name, world in worlds.items():
            poses = poses_in(world, args.drones, np.random.default_rng(1))
            cam = BatchCamera(cfg, [world] * args.drones)
            figures[name] = frames_per_s(cam, poses, att, args.repeats, args.batches)
        result["frames_per_s"][mount] = {k: round(v) for k, v in figures.items()}
        result["ratio_to_cylinders"][mount] = {k: round(v / figures["cylinders"], 3) for k, v in figures.items()}
        print(f"{mount:5s} " + "  ".join(f"{k} {v:8.0f}/s ({v / figures['cylinders']:.2f}x)" for k, v in figures.items()))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=2)
            fh.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

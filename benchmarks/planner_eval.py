"""Measure the map-building planner (dprl_flight.eval.planner) under the policy's rules: SR with counts, the
crash / timeout rates, ASSE and the planning time per replan, per world set and camera, written to
docs/results/planner_eval.json.

World sets: `empty` (world.num_obstacles=0), `paper_train` (sim/worlds/paper_train.json, the training world, one
copy per drone: each drone draws its own goals), `paper_heldout` (paper generator, seeds 3024..3033 = world_seed +
1000 + i), `random` (random generator, the same seeds). Cameras: `fast` (50x40, preset_overrides("fast")) and
`default` (100x80). Default paper noise throughout.

    .venv/bin/python benchmarks/planner_eval.py    # all: 8 sets x 100 episodes (~3 min on an idle core)
    .venv/bin/python benchmarks/planner_eval.py --sets empty --cameras fast --episodes 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from dprl_flight.config import load_config
from dprl_flight.eval.metrics import evaluate_policy, wilson_interval
from dprl_flight.eval.planner import MapBuildingPlanner, PlannerParams
from dprl_flight.learn.presets import preset_overrides
from dprl_flight.sim.world import generate_worlds, load_world

ROOT = Path(__file__).resolve().parents[1]
SETS = ("empty", "paper_train", "paper_heldout", "random")
CAMERAS = {"fast": lambda: preset_overrides("fast"), "default": lambda: []}


def worlds_for(name: str, cfg, copies: int):
    heldout = [cfg.train.world_seed + 1000 + i for i in range(copies)]
    if name == "empty":
        return generate_worlds("paper", [cfg.train.world_seed], cfg.world) * copies
    if name == "paper_train":
        return [load_world(ROOT / "sim/worlds/paper_train.json")] * copies
    if name == "paper_heldout":
        return generate_worlds("paper", heldout, cfg.world)
    if name == "random":
        return generate_worlds("random", heldout, cfg.world)
    raise KeyError(name)


def machine() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def run_set(name: str, camera: str, worlds_n: int, episodes: int, seed: int) -> dict:
    overrides = CAMERAS[camera]() + (["world.num_obstacles=0"] if name == "empty" else [])
    cfg = load_config(None, overrides)
    worlds = worlds_for(name, cfg, worlds_n)
    planner = MapBuildingPlanner(cfg)
    calls = []

    def policy(obs, priv):
        t0 = time.perf_counter()
        out = planner(obs, priv)
        calls.append(time.perf_counter() - t0)
        return out

    t0 = time.perf_counter()
    # one drone per world, each flying its episodes in a row: the protocol docs/results/planner_eval.json was made with
    m = evaluate_policy(policy, cfg, worlds, episodes, seed=seed, keep_episodes=True, batch=len(worlds))
    wall = time.perf_counter() - t0
    per = m.pop("per_episode")
    successes = sum(e["end"] == "success" for e in per)
    lo, hi = wilson_interval(successes, len(per))
    step_ms = np.asarray(calls[1:]) * 1e3  # the first call compiles nothing (cache) but allocates the maps
    return {
        "set": name, "camera": camera, "image": f"{cfg.camera.width}x{cfg.camera.height}",
        "worlds": [w.name for w in worlds][:1] if len({w.name for w in worlds}) == 1 else [w.name for w in worlds],
        "episodes_per_world": episodes, "seed": seed,
        "successes": successes, "episodes": len(per), "sr_wilson95": [lo, hi],
        **{k: m[k] for k in ("sr", "asse", "aer", "crash_rate", "out_of_area_rate", "timeout_rate", "clearance")},
        "failures": [{"world": e["world"], "k": e["k"], "end": e["end"], "steps": e["steps"],
                      "closest": round(e["closest"], 3)} for e in per if e["end"] != "success"],
        "planning_ms": planner.planning_stats(),
        "policy_call_ms": {"drones": len(worlds), "mean": float(step_ms.mean()),
                           "p95": float(np.percentile(step_ms, 95))},
        "wall_s": wall,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    ap.add_argument("--cameras", nargs="+", default=list(CAMERAS), choices=list(CAMERAS))
    ap.add_argument("--worlds", type=int, default=10, help="drones (world copies or held-out worlds) per set")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per world")
    ap.add_argument("--seed", type=int, default=11, help="evaluation seed (goals and noise)")
    ap.add_argument("--out", default=str(ROOT / "docs/results/planner_eval.json"))
    args = ap.parse_args(argv)

    load = list(os.getloadavg())
    results = []
    for camera in args.cameras:
        for name in args.sets:
            r = run_set(name, camera, args.worlds, args.episodes, args.seed)
            results.append(r)
            print(f"{name:14s} {camera:8s} SR {r['sr']:.3f} ({r['successes']}/{r['episodes']}) "
                  f"crash {r['crash_rate']:.3f} timeout {r['timeout_rate']:.3f} ASSE {r['asse']:.1f} "
                  f"clearance {r['clearance']:.2f} m; plan {r['planning_ms']['mean_ms']:.2f} ms mean, "
                  f"{r['planning_ms']['p95_ms']:.2f} ms p95 ({r['planning_ms']['replans']} replans), map update "
                  f"{r['planning_ms']['map_update_ms']:.2f} ms; "
                  f"{r['wall_s']:.0f} s", flush=True)
    times = [r["planning_ms"] for r in results]
    n = sum(t["replans"] for t in times)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    out = {
        "what": "map-building planner (dprl_flight.eval.planner.MapBuildingPlanner): the actor's noisy depth and "
                "state plus the goal only; default paper noise",
        "params": {k: v for k, v in PlannerParams().__dict__.items()},
        "results": results,
        "planning_ms_overall_mean": sum(t["mean_ms"] * t["replans"] for t in times) / max(n, 1),
        "command": " ".join([".venv/bin/python", "benchmarks/planner_eval.py", *sys.argv[1:]]),
        "machine": machine(),
        "load_average_at_start": load,
        "note": "timed on a shared 2-core machine (other people's training runs may use the cores: see the load "
                "average); one process here. planning_ms: one drone's replan (distance field, A*, smoothing); "
                "map_update_ms: one map update of all the set's drones; policy_call_ms: a whole policy call for all "
                "drones (pose filter, map update, the replans due, tracking). Clearance of an empty world: "
                "no obstacle within the range (the env's max_range stands in)",
        "commit": commit,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

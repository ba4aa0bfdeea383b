"""The end-to-end demo (`make demo`): the paper's training world, one scripted flight, pictures under logs/demo/.

Steps: generate the paper's training world (seed 2024, as sim/worlds/paper_train.json) -> fly one episode in the
embedded simulator with the map-based scripted controller -> write a top-down trajectory PNG, a clean-vs-noisy depth
PNG, the resolved config and a JSON summary. Later stages (train -> export -> fly over MAVLink -> replay) extend it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from dprl_flight.config import ConfigError, load_config, save_config
from dprl_flight.observation import decode_depth
from dprl_flight.sim.env import END_REASONS, NavVectorEnv
from dprl_flight.sim.world import WorldError, generate_world, save_world

PAPER_TRAIN_SEED = 2024


def run_demo(out: Path, config: str | None = None, overrides=(), seed: int = 0, snapshot_step: int = 40) -> dict:
    from dprl_flight.eval.plots import plot_world, save_depth_pair_png
    from dprl_flight.eval.scripted import MapPlanner

    cfg = load_config(config, overrides)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.toml")
    world = generate_world("paper", PAPER_TRAIN_SEED, cfg.world)
    save_world(world, out / "world.json")

    env = NavVectorEnv(cfg, worlds=[world], autoreset=False)
    controller = MapPlanner(cfg, [world])
    obs, info = env.reset(seed=seed)
    goal = info["privileged"]["goal"][0].copy()
    trajectory = [info["privileged"]["position"][0].copy()]
    snapshot = None
    t0 = time.perf_counter()
    for step in range(cfg.episode.max_steps):
        obs, reward, terminated, truncated, info = env.step(controller.act(info["privileged"]))
        trajectory.append(info["privileged"]["position"][0].copy())
        if step + 1 == snapshot_step or snapshot is None and (terminated[0] or truncated[0]):
            snapshot = (decode_depth(info["privileged"]["depth"][0, 0], cfg.camera.max_range),
                        decode_depth(obs["depth"][0, 0], cfg.camera.max_range))
        if terminated[0] or truncated[0]:
            break
    wall = time.perf_counter() - t0
    trajectory = np.array(trajectory)
    outcome = END_REASONS[int(info["end_reason"][0])]

    plot_world(world, out / "trajectory.png", trajectories=[(trajectory, outcome)], goal=goal,
               title=f"{world.name}: scripted flight, {outcome} after {len(trajectory) - 1} steps")
    save_depth_pair_png(*snapshot, out / "depth.png", max_range=cfg.camera.max_range)
    summary = {
        "world": world.name,
        "outcome": outcome,
        "steps": int(len(trajectory) - 1),
        "flight_time_s": round((len(trajectory) - 1) * cfg.dynamics.dt, 2),
        "path_length_m": round(float(np.linalg.norm(np.diff(trajectory, axis=0), axis=1).sum()), 2),
        "return": round(float(info["episode_return"][0]), 3),
        "goal": [round(float(g), 2) for g in goal],
        "wall_clock_s": round(wall, 3),
        "outputs": {name: str(out / name) for name in
                    ("world.json", "trajectory.png", "depth.png", "config.toml", "summary.json")},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="dprl-demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("logs/demo"), help="output folder (default logs/demo)")
    parser.add_argument("--config", help="config file (TOML/YAML) on top of the paper's defaults")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config field, e.g. --set noise.gaussian_sigma=5 (repeatable)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (goal bearing, noise)")
    args = parser.parse_args(argv)
    try:
        summary = run_demo(args.out, args.config, args.overrides, args.seed)
    except (ConfigError, WorldError, OSError) as exc:
        print(f"dprl-demo: error: {exc}", file=sys.stderr)
        return 2
    print(f"demo: {summary['world']}: scripted flight -> {summary['outcome']} in {summary['steps']} steps "
          f"({summary['flight_time_s']} s simulated, {summary['path_length_m']} m, return {summary['return']})")
    for name, path in summary["outputs"].items():
        print(f"  {name:15s} {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The end-to-end demo (`make demo`): simulator -> training -> ONNX -> MAVLink flight -> MCAP log -> replay.

1. generate the paper's training world (seed 2024, as sim/worlds/paper_train.json) and fly one episode in the
   embedded simulator with the map-based scripted controller: trajectory PNG, clean-vs-noisy depth PNG;
2. train the `smoke` preset (about 20 s; it cannot fly yet: that takes `dprl-train --preset fast`, about an hour);
3. export its actor with `dprl-export onnx` (verified against PyTorch): the train -> export path, checked;
4. start `dprl-sitl` (ArduPilot dialect) and fly the shipped pretrained policy (models/pretrained.onnx, the `fast`
   preset's averaged actor) through it with `dprl-fly` on loopback to a goal 25 m north, logging MCAP;
5. replay the log: flight metrics, the re-run of the policy on the recorded observations, a trajectory PNG.
Outputs under logs/demo/ (or --out); `--quick` stops after step 1.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from dprl_flight.cli import CliParser, nonneg_int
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


def smoke_trainer(cfg, run_dir: Path):
    """The demo's training: a killed demo continues its run; a run an older version left, which this config cannot
    continue (its dynamics or camera changed since), is replaced by a new one, said in one line."""
    from dprl_flight.learn.trainer import CheckpointError, Trainer

    try:
        return Trainer(cfg, run_dir, resume=(run_dir / "checkpoint.pt").exists(), progress=False)
    except CheckpointError as exc:
        print(f"demo: {exc}; training a new one", flush=True)
        shutil.rmtree(run_dir)
        return Trainer(cfg, run_dir, progress=False)


def run_pipeline(out: Path, seed: int = 0, fly_time: float = 20.0) -> dict:
    """Steps 2-5: smoke training, export, SITL flight over MAVLink, replay. Returns a summary dict."""
    import socket
    import subprocess

    from dprl_flight.flightlog.reader import read_flight_log
    from dprl_flight.flightlog.replay import flight_metrics, rerun_policy
    from dprl_flight.learn.presets import preset_overrides
    from dprl_flight.policy.export import actor_from_checkpoint, export_onnx
    from dprl_flight.policy.runtime import PolicyRuntime, policy_path

    run_dir = out / "smoke-run"
    print(f"demo: 2/5 training the smoke preset into {run_dir} ...", flush=True)
    cfg = load_config(None, [f"seed={seed}"], base_overrides=preset_overrides("smoke"))
    train = smoke_trainer(cfg, run_dir).run()
    print("demo: 3/5 exporting the actor to ONNX ...", flush=True)
    actor, acfg, run_id = actor_from_checkpoint(run_dir / "checkpoint.pt")
    report = export_onnx(actor, acfg, out / "actor.onnx", run_id=run_id)
    world_path = out / "world.json"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free loopback port for the MAVLink link
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log_path = out / "flight.mcap"
    policy = policy_path("pretrained")
    print(f"demo: 4/5 flying the pretrained policy ({policy.name}) through dprl-sitl on udp 127.0.0.1:{port} "
          f"(ArduPilot dialect) ...", flush=True)
    sitl = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink", f"udpin:127.0.0.1:{port}",
                             "--world", str(world_path), "--ekf-delay", "2", "--max-time", str(fly_time + 90)],
                            stdout=open(out / "sitl.log", "w"), stderr=subprocess.STDOUT)
    try:
        goal = (25.0, 0.0, 5.0)  # north, east, up: 25 m north of the start
        fly = subprocess.run([sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", f"udpout:127.0.0.1:{port}",
                              "--policy", str(policy), "--goal", *map(str, goal), "--world", str(world_path),
                              "--noisy-depth", "--log", str(log_path), "--max-time", str(fly_time)],
                             capture_output=True, text=True, timeout=fly_time + 150)
    finally:
        sitl.terminate()
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
    (out / "fly.log").write_text(fly.stdout + fly.stderr)
    print("demo: 5/5 replaying the flight log ...", flush=True)
    log = read_flight_log(log_path)
    metrics = flight_metrics(log)
    rerun = rerun_policy(log, PolicyRuntime(policy))
    from dprl_flight.eval.plots import plot_world
    from dprl_flight.sim.world import load_world

    poses = log.poses()
    plot_world(load_world(world_path), out / "flight.png", trajectories=[(poses[:, 1:4], metrics["end_reason"] or "")],
               title=f"dprl-fly through dprl-sitl: {metrics['end_reason']}")
    return {"training": {"env_steps": train["env_steps"], "updates": train["updates"], "wall_s": train["wall_s"],
                         "final_eval": train["final_eval"]},
            "export": {k: report[k] for k in ("max_abs_diff", "observations", "bytes")},
            "flight": {"policy": str(policy), "exit_code": fly.returncode,
                       "last_line": (fly.stdout.strip().splitlines() or ["?"])[-1],
                       "duration_s": metrics["duration_s"], "ticks": metrics["ticks"],
                       "path_length_m": metrics["path_length_m"], "end_reason": metrics["end_reason"]},
            "replay": {"identical": rerun["identical"], "ticks": rerun["ticks"], "max_abs_diff": rerun["max_abs_diff"]},
            "outputs": {name: str(out / name) for name in ("actor.onnx", "flight.mcap", "flight.png", "fly.log",
                                                           "sitl.log", "smoke-run")}}


def main(argv=None) -> int:
    parser = CliParser(prog="dprl-demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("logs/demo"), help="output folder (default logs/demo)")
    parser.add_argument("--config", help="config file (TOML/YAML) on top of the paper's defaults")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config field, e.g. --set noise.gaussian_sigma=5 (repeatable)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="episode seed (goal bearing, noise)")
    parser.add_argument("--quick", action="store_true", help="only step 1 (the scripted flight in the simulator)")
    args = parser.parse_args(argv)
    try:
        summary = run_demo(args.out, args.config, args.overrides, args.seed)
        print(f"demo: 1/5 {summary['world']}: scripted flight -> {summary['outcome']} in {summary['steps']} steps "
              f"({summary['flight_time_s']} s simulated, {summary['path_length_m']} m, return {summary['return']})")
        if not args.quick:
            pipeline = run_pipeline(args.out, args.seed)
            summary["pipeline"] = pipeline
            (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    except (ConfigError, WorldError, OSError) as exc:
        print(f"dprl-demo: error: {exc}", file=sys.stderr)
        return 2
    for name, path in summary["outputs"].items():
        print(f"  {name:15s} {path}")
    if not args.quick:
        p = summary["pipeline"]
        ev = p["training"]["final_eval"] or {}
        print(f"demo: training {p['training']['env_steps']} steps / {p['training']['updates']} updates in "
              f"{p['training']['wall_s']} s (held-out SR {ev.get('heldout_sr', float('nan')):.0%}); export max diff "
              f"{p['export']['max_abs_diff']:.1e} over {p['export']['observations']} observations")
        f = p["flight"]
        print(f"demo: the pretrained policy over MAVLink: exit {f['exit_code']}, {f['ticks']} policy ticks, "
              f"{f['duration_s']:.1f} s, {f['path_length_m']:.1f} m, end: {f['end_reason']}")
        print(f"demo: replay: policy re-run on the recorded observations "
              f"{'identical' if p['replay']['identical'] else 'DIFFERENT'} over {p['replay']['ticks']} ticks")
        for name, path in p["outputs"].items():
            print(f"  {name:15s} {path}")
        # the shipped policy reaches the goal (dprl-fly exit 0 with "goal reached"), and its replay is exact
        reached = p["flight"]["exit_code"] == 0 and "goal" in str(p["flight"]["end_reason"])
        if not reached:
            print("demo: the pretrained policy did not reach its goal (see fly.log)", file=sys.stderr)
        return 0 if reached and p["replay"]["identical"] else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

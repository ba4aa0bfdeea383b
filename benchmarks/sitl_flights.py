"""Fly an exported policy through the whole deployment path several times and print the outcomes as JSON.

    python benchmarks/sitl_flights.py actor.onnx [--flights 6] [--radius 65] [--out DIR] [--noisy-depth]
        [--dynamics light|jsbsim]

For each flight: a `dprl-sitl` vehicle on 127.0.0.1 (ArduPilot and PX4 dialects in turn) on the training world,
`dprl-fly` with the policy towards a goal on the circle of `--radius` metres around the start (bearings evenly
spaced), an MCAP log, then `dprl-replay` on it with the policy (metrics and a bit-for-bit re-run). Real time: each
flight takes take-off + up to `--max-time` seconds. Every process started here is stopped by its pid.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORLD = ROOT / "sim" / "worlds" / "paper_train.json"
EXIT_NAMES = {0: "ok (goal or max-time)", 3: "crash", 4: "link lost", 5: "failsafe", 6: "policy refused",
              7: "operator", 8: "set-up failed", 9: "geofence", 10: "interrupted"}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)


def fly_once(policy: Path, goal_enu, autopilot: str, out: Path, max_time: float, noisy: bool,
             dynamics: str = "light") -> dict:
    port = _free_udp_port()
    tag = f"{autopilot}-{round(math.degrees(math.atan2(goal_enu[1], goal_enu[0]))) % 360:03d}"
    sitl_log = open(out / f"sitl-{tag}.log", "w")
    sitl = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink", f"udpin:127.0.0.1:{port}",
                             "--autopilot", autopilot, "--world", str(WORLD), "--ekf-delay", "1",
                             "--dynamics", dynamics, "--max-time", str(max_time + 120)], cwd=ROOT, stdout=sitl_log,
                            stderr=subprocess.STDOUT)
    mcap = out / f"flight-{tag}.mcap"
    try:
        time.sleep(1.0)
        # --goal is North East Up; the world is ENU (x east, y north)
        cmd = [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", f"udpout:127.0.0.1:{port}",
               "--policy", str(policy), "--goal", f"{goal_enu[1]:.2f}", f"{goal_enu[0]:.2f}", f"{goal_enu[2]:.2f}",
               "--world", str(WORLD), "--log", str(mcap), "--max-time", str(max_time)]
        if noisy:
            cmd.append("--noisy-depth")
        t0 = time.monotonic()
        fly = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=max_time + 240)
        wall = time.monotonic() - t0
    finally:
        _stop(sitl)
        sitl_log.close()
    (out / f"fly-{tag}.log").write_text(fly.stdout + fly.stderr)
    replay_json = out / f"replay-{tag}.json"
    subprocess.run([sys.executable, "-m", "dprl_flight.cli.replay", str(mcap), "--policy", str(policy),
                    "--json", str(replay_json), "--png", str(out / f"flight-{tag}.png")], cwd=ROOT,
                   capture_output=True, text=True, timeout=300)
    replay = json.loads(replay_json.read_text()) if replay_json.exists() else {}
    m = replay.get("metrics", {})
    end = m.get("end") or [math.nan] * 3
    goal_dist = math.dist(end[:2], goal_enu[:2]) if end else math.nan
    summary = [line for line in (fly.stdout + fly.stderr).splitlines() if line.strip()][-1:]
    return {"autopilot": autopilot, "goal_enu": [round(v, 2) for v in goal_enu], "exit": fly.returncode,
            "outcome": EXIT_NAMES.get(fly.returncode, str(fly.returncode)),
            "reached_goal": fly.returncode == 0 and goal_dist <= 3.0, "end_distance_to_goal_m": round(goal_dist, 2),
            "path_length_m": round(m.get("path_length_m", math.nan), 1),
            "policy_flight_s": round(m.get("duration_s", math.nan), 1), "wall_s": round(wall, 1),
            "min_obstacle_distance_m": round(m.get("min_obstacle_distance_m", math.nan), 2),
            "safety_interventions": m.get("safety_interventions"),
            "rerun_identical": replay.get("rerun", {}).get("identical"), "summary": summary[0] if summary else ""}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy", type=Path)
    p.add_argument("--flights", type=int, default=6)
    p.add_argument("--radius", type=float, default=65.0, help="goal distance from the start (m)")
    p.add_argument("--height", type=float, default=5.0, help="goal height (m)")
    p.add_argument("--max-time", type=float, default=60.0, help="seconds of policy flight per flight")
    p.add_argument("--noisy-depth", action="store_true", help="the training noise on the simulated depth")
    p.add_argument("--dynamics", choices=("light", "jsbsim"), default="light",
                   help="the SITL vehicle's dynamics (jsbsim: the F450, six degrees of freedom)")
    p.add_argument("--out", type=Path, default=Path("sitl_flights"))
    args = p.parse_args(argv)
    if not args.policy.is_file():
        p.error(f"{args.policy}: no such policy file")
    args.out.mkdir(parents=True, exist_ok=True)
    start = json.loads(WORLD.read_text())["start"]
    flights = []
    for k in range(args.flights):
        bearing = 2 * math.pi * k / args.flights + math.pi / 2  # the first goal due north
        goal = [start[0] + args.radius * math.cos(bearing), start[1] + args.radius * math.sin(bearing), args.height]
        flights.append(fly_once(args.policy, goal, ("ardupilot", "px4")[k % 2], args.out, args.max_time,
                                args.noisy_depth, args.dynamics))
        print(json.dumps(flights[-1]), file=sys.stderr, flush=True)
    result = {"policy": str(args.policy), "world": str(WORLD.relative_to(ROOT)), "radius_m": args.radius,
              "noisy_depth": args.noisy_depth, "dynamics": args.dynamics, "flights": flights,
              "reached": sum(f["reached_goal"] for f in flights), "of": len(flights)}
    (args.out / "sitl_flights.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

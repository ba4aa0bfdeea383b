"""Fly an exported policy through the whole deployment path several times and print the outcomes as JSON.

    python benchmarks/sitl_flights.py actor.onnx [--flights 6] [--radius 65] [--out DIR] [--noisy-depth]
        [--dynamics light|jsbsim] [--firmware ardupilot|px4 [--parallel N]]

For each flight: a vehicle on 127.0.0.1 on the training world, `dprl-fly` with the policy towards a goal on the circle
of `--radius` metres around the start (bearings evenly spaced, the first due north), an MCAP log, then `dprl-replay`
on it with the policy (metrics and a bit-for-bit re-run). The vehicle is a `dprl-sitl` (ArduPilot and PX4 dialects in
turn), or with `--firmware` a fresh real autopilot SITL per flight (dprl_flight.sitl.firmware: the binary from
DPRL_ARDUPILOT_SITL or DPRL_PX4_SITL), `--parallel` ArduCopter instances side by side. Real time: each flight takes
take-off + up to `--max-time` seconds (ArduCopter's EKF adds ~40 s). Every process started here is stopped by its pid
or process group.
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
CRASH_DISTANCE = 1.0  # reward.crash_distance: what the simulators count as hitting an obstacle
EXIT_NAMES = {0: "ok (goal or max-time)", 3: "crash", 4: "link lost", 5: "failsafe", 6: "policy refused",
              7: "operator", 8: "set-up failed", 9: "geofence", 10: "interrupted", 11: "internal error",
              12: "disarmed", 13: "land timeout"}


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


class _DprlSitl:
    """A dprl-sitl process, with the interface of dprl_flight.sitl.firmware.FirmwareProcess that fly_once uses."""

    def __init__(self, autopilot: str, dynamics: str, max_time: float, log_path: Path):
        port = _free_udp_port()
        self._log = open(log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink",
                                      f"udpin:127.0.0.1:{port}", "--autopilot", autopilot, "--world", str(WORLD),
                                      "--ekf-delay", "1", "--dynamics", dynamics, "--max-time", str(max_time + 120)],
                                     cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT)
        self.mavlink = f"udpout:127.0.0.1:{port}"
        time.sleep(1.0)

    def stop(self) -> None:
        _stop(self.proc)
        self._log.close()


def _vehicle(autopilot: str, firmware: bool, dynamics: str, max_time: float, out: Path, tag: str, instance: int):
    if not firmware:
        return _DprlSitl(autopilot, dynamics, max_time, out / f"sitl-{tag}.log")
    from dprl_flight.sitl import firmware as fw

    env = fw.ARDUPILOT_ENV if autopilot == "ardupilot" else fw.PX4_ENV
    binary = os.environ.get(env)
    if not binary:
        raise SystemExit(f"--firmware {autopilot}: set {env} to the SITL binary (docs/flying.md)")
    if autopilot == "ardupilot":
        return fw.start_arducopter(Path(binary), out / f"firmware-{tag}", instance, _free_udp_port(),
                                   os.environ.get(fw.ARDUPILOT_DEFAULTS_ENV) or None)
    return fw.start_px4(Path(binary), out / f"firmware-{tag}")


def fly_once(policy: Path, goal_enu, autopilot: str, out: Path, max_time: float, noisy: bool,
             dynamics: str = "light", firmware: bool = False, instance: int = 0) -> dict:
    tag = f"{autopilot}-{round(math.degrees(math.atan2(goal_enu[1], goal_enu[0]))) % 360:03d}"
    vehicle = _vehicle(autopilot, firmware, dynamics, max_time, out, tag, instance)
    mcap = out / f"flight-{tag}.mcap"
    try:
        # --goal is North East Up; the world is ENU (x east, y north)
        cmd = [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", vehicle.mavlink,
               "--policy", str(policy), "--goal", f"{goal_enu[1]:.2f}", f"{goal_enu[0]:.2f}", f"{goal_enu[2]:.2f}",
               "--world", str(WORLD), "--log", str(mcap), "--max-time", str(max_time)]
        if noisy:
            cmd.append("--noisy-depth")
        t0 = time.monotonic()
        fly = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=max_time + 300)
        wall = time.monotonic() - t0
    finally:
        vehicle.stop()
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
    # real firmware knows nothing of the world's obstacles: a pass closer than the crash distance is a collision
    collided = m.get("min_obstacle_distance_m", math.inf) < CRASH_DISTANCE
    return {"autopilot": autopilot, "goal_enu": [round(v, 2) for v in goal_enu], "exit": fly.returncode,
            "outcome": "collision" if collided else EXIT_NAMES.get(fly.returncode, str(fly.returncode)),
            "reached_goal": fly.returncode == 0 and goal_dist <= 3.0 and not collided,
            "end_distance_to_goal_m": round(goal_dist, 2),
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
    p.add_argument("--firmware", choices=("ardupilot", "px4"),
                   help="fly real autopilot firmware (a fresh SITL per flight) instead of dprl-sitl")
    p.add_argument("--parallel", type=int, default=1, help="flights at once (--firmware ardupilot only)")
    p.add_argument("--out", type=Path, default=Path("sitl_flights"))
    args = p.parse_args(argv)
    if args.parallel < 1 or args.parallel > 1 and args.firmware != "ardupilot":
        p.error("--parallel: at least 1, and above 1 only with --firmware ardupilot (PX4's ports are fixed)")
    if not args.policy.is_file():
        p.error(f"{args.policy}: no such policy file")
    args.out.mkdir(parents=True, exist_ok=True)
    start = json.loads(WORLD.read_text())["start"]
    jobs = []
    for k in range(args.flights):
        bearing = math.pi / 2 - 2 * math.pi * k / args.flights  # the first goal due north, then clockwise
        goal = [start[0] + args.radius * math.cos(bearing), start[1] + args.radius * math.sin(bearing), args.height]
        jobs.append((goal, args.firmware or ("ardupilot", "px4")[k % 2]))

    def run(k: int) -> dict:
        goal, autopilot = jobs[k]
        flight = fly_once(args.policy, goal, autopilot, args.out, args.max_time, args.noisy_depth, args.dynamics,
                          firmware=args.firmware is not None, instance=10 + k % args.parallel)
        print(json.dumps(flight), file=sys.stderr, flush=True)
        return flight

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(args.parallel) as pool:  # each worker k % parallel owns one ArduCopter instance number
        flights = []
        for first in range(0, len(jobs), args.parallel):
            flights += list(pool.map(run, range(first, min(first + args.parallel, len(jobs)))))
    result = {"policy": str(args.policy), "world": str(WORLD.relative_to(ROOT)), "radius_m": args.radius,
              "noisy_depth": args.noisy_depth, "dynamics": args.dynamics,
              "vehicle": f"real {args.firmware} SITL" if args.firmware else "dprl-sitl", "flights": flights,
              "reached": sum(f["reached_goal"] for f in flights), "of": len(flights)}
    (args.out / "sitl_flights.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

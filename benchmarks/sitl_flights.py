"""Fly an exported policy through the whole deployment path several times and print the outcomes as JSON.

    python benchmarks/sitl_flights.py actor.onnx [--flights 6] [--radius 65] [--out DIR] [--noisy-depth]
        [--dynamics light|jsbsim] [--firmware ardupilot|px4 [--parallel N]]

For each flight: a vehicle on 127.0.0.1 on the training world, `dprl-fly` with the policy towards a goal on the circle
of `--radius` metres around the start (bearings evenly spaced, the first due north), an MCAP log, then `dprl-replay`
on it with the policy (a bit-for-bit re-run and a figure). The flights, their logs and metrics are
dprl_flight.eval.firmware_eval's (as `dprl-eval POLICY --through ardupilot|px4`, which writes the reports); the
vehicle is a `dprl-sitl` (ArduPilot and PX4 dialects in turn), or with `--firmware` a fresh real autopilot SITL per
flight (the binary from DPRL_ARDUPILOT_SITL or DPRL_PX4_SITL), `--parallel` ArduCopter instances side by side. Real
time: each flight takes take-off + up to `--max-time` seconds (ArduCopter's EKF adds ~40 s). Every process started
here is stopped by its pid or process group.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from dprl_flight.eval import firmware_eval as fe

ROOT = Path(__file__).resolve().parents[1]
WORLD = ROOT / "sim" / "worlds" / "paper_train.json"


class _DprlSitl:
    """A dprl-sitl process with the interface fe.fly_once uses of a vehicle (.mavlink, .stop(), .output())."""

    def __init__(self, autopilot: str, dynamics: str, max_time: float, run_dir: Path):
        port = fe.free_udp_port()
        run_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = run_dir / "sitl.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink",
                                      f"udpin:127.0.0.1:{port}", "--autopilot", autopilot, "--world", str(WORLD),
                                      "--ekf-delay", "1", "--dynamics", dynamics, "--max-time", str(max_time + 120)],
                                     cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT)
        self.mavlink = f"udpout:127.0.0.1:{port}"
        time.sleep(1.0)

    def output(self, tail: int = 4000) -> str:
        return self.log_path.read_text(errors="replace")[-tail:]

    def stop(self) -> None:
        fe.stop_process(self.proc, term_wait=10)
        self._log.close()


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
    p.add_argument("--firmware", choices=fe.AUTOPILOTS,
                   help="fly real autopilot firmware (a fresh SITL per flight) instead of dprl-sitl")
    p.add_argument("--parallel", type=int, default=1, help="flights at once (--firmware ardupilot only)")
    p.add_argument("--out", type=Path, default=Path("sitl_flights"))
    args = p.parse_args(argv)
    if args.parallel < 1 or args.parallel > 1 and args.firmware != "ardupilot":
        p.error("--parallel: at least 1, and above 1 only with --firmware ardupilot (PX4's ports are fixed)")
    if not args.policy.is_file():
        p.error(f"{args.policy}: no such policy file")
    start_firmware = None
    if args.firmware:
        try:
            binary = fe.firmware_binary(args.firmware, flag=None, context=f"--firmware {args.firmware}")
            start_firmware = fe.start_firmware(args.firmware, binary)
        except fe.FirmwareEvalError as exc:
            p.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    start = json.loads(WORLD.read_text())["start"]
    flights = []
    for k, (bearing, goal) in enumerate(fe.circle_goals(start, args.flights, args.radius, args.height)):
        autopilot = args.firmware or fe.AUTOPILOTS[k % 2]
        flights.append(fe.Flight(f"{autopilot}-{round(bearing) % 360:03d}", bearing, goal, {"autopilot": autopilot}))

    def fly(flight: fe.Flight, slot: int) -> dict:
        autopilot = flight.extra["autopilot"]
        vehicle = start_firmware or (lambda run_dir, _slot: _DprlSitl(autopilot, args.dynamics, args.max_time,
                                                                      run_dir))
        row = fe.fly_once(args.policy, WORLD, flight, vehicle, args.out, slot, args.max_time, args.noisy_depth)
        replay_json = args.out / f"replay-{flight.tag}.json"
        if row["log"]:
            subprocess.run([sys.executable, "-m", "dprl_flight.cli.replay", str(args.out / f"{flight.tag}.mcap"),
                            "--policy", str(args.policy), "--json", str(replay_json), "--png",
                            str(args.out / f"flight-{flight.tag}.png")], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
        replay = json.loads(replay_json.read_text()) if replay_json.exists() else {}
        row["rerun_identical"] = replay.get("rerun", {}).get("identical")
        print(json.dumps(row), file=sys.stderr, flush=True)
        return row

    slots = fe.free_arducopter_instances(args.parallel) if args.firmware == "ardupilot" else list(range(args.parallel))
    rows = fe.fly_all(flights, fly, jobs=args.parallel, slots=slots)
    result = {"policy": str(args.policy), "world": str(WORLD.relative_to(ROOT)), "radius_m": args.radius,
              "noisy_depth": args.noisy_depth, "dynamics": args.dynamics,
              "vehicle": f"real {args.firmware} SITL" if args.firmware else "dprl-sitl", "flights": rows,
              "reached": sum(f["reached"] for f in rows), "of": len(rows)}
    (args.out / "sitl_flights.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

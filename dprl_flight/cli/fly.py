"""dprl-fly: fly an exported policy through a PX4 or ArduPilot autopilot over MAVLink."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dprl_flight.fly.bridge import Bridge, ExitCode, FlyOptions, policy_metadata

EPILOG = """examples:
  dprl-sitl --mavlink udpin:127.0.0.1:14550 --world sim/worlds/paper_train.json &      # a test vehicle
  dprl-fly --mavlink udpout:127.0.0.1:14550 --policy actor.onnx --goal 40 -51 5 \\
           --world sim/worlds/paper_train.json --log flight.mcap
  dprl-fly --mavlink /dev/ttyACM0,921600 --policy actor.onnx --goal 30 0 5 --depth udp:127.0.0.1:5600

--goal is in local metres, North East Up, relative to the autopilot's local origin (the world file's origin).
--mavlink takes pymavlink connection strings: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyX,BAUD.
--depth: sim (render --world at the reported pose; --noisy-depth adds the training noise), replay:FLIGHT.mcap, or
udp:HOST:PORT (a real camera process; datagram format in dprl_flight/fly/depth.py).

exit status:
""" + "\n".join(f"  {int(c):2d}  {c.name}" for c in ExitCode) + """
(0: goal reached, or --max-time reached and landed; see dprl_flight/fly/bridge.py for each cause)
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="dprl-fly", description=__doc__, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mavlink", required=True, help="autopilot connection (pymavlink string)")
    p.add_argument("--policy", required=True, type=Path, help="actor.onnx from dprl-export onnx")
    p.add_argument("--goal", required=True, type=float, nargs=3, metavar=("N", "E", "U"), help="goal, local metres")
    p.add_argument("--world", type=Path, help="world file: obstacles for --depth sim and the log, geofence bounds")
    p.add_argument("--depth", default="sim", help="depth source: sim | replay:FILE.mcap | udp:HOST:PORT (default sim)")
    p.add_argument("--noisy-depth", action="store_true", help="with --depth sim: add the training noise (actors "
                   "trained on noisy depth need it: see benchmarks/noise_sensitivity.py)")
    p.add_argument("--no-align", action="store_true", help="hand over to the policy right after take-off, without "
                   "first yawing to face the goal (the ALIGN phase)")
    p.add_argument("--log", type=Path, help="write the flight to this MCAP file (Foxglove)")
    p.add_argument("--max-time", type=float, default=120.0, help="seconds of policy flight before landing (120)")
    p.add_argument("--takeoff-alt", type=float, help="take-off height in metres (default: the world's start height)")
    p.add_argument("--setup-timeout", type=float, default=90.0, help="seconds allowed for heartbeat, position, "
                                                                     "arming and take-off each (90)")
    p.add_argument("--fence", type=float, nargs=6, metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
                   help="geofence in ENU metres (default: the world's bounds)")
    args = p.parse_args(argv)

    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.fly.depth import make_depth_source
    from dprl_flight.frames import ned_to_enu
    from dprl_flight.policy.runtime import ContractError, PolicyRuntime
    from dprl_flight.sim.world import WorldError, load_world

    def fail(code: ExitCode, msg: str) -> int:
        print(f"dprl-fly: error: {msg}", file=sys.stderr)
        return int(code)

    try:
        world = load_world(args.world) if args.world else None
    except WorldError as exc:
        return fail(ExitCode.USAGE, str(exc))
    try:
        runtime = PolicyRuntime(args.policy)
    except ContractError as exc:
        return fail(ExitCode.POLICY_REFUSED, f"policy refused: {exc}")
    except (OSError, ValueError) as exc:
        return fail(ExitCode.USAGE, f"{args.policy}: {exc}")
    try:
        depth = make_depth_source(args.depth, runtime.cfg, world, noisy=args.noisy_depth)
    except (ValueError, OSError) as exc:
        return fail(ExitCode.USAGE, str(exc))
    fence = np.array(args.fence, dtype=float).reshape(3, 2) if args.fence else None
    opts = FlyOptions(mavlink=args.mavlink, policy=args.policy, goal_enu=ned_to_enu(np.array(args.goal) * [1, 1, -1]),
                      world=world, depth=args.depth, noisy_depth=args.noisy_depth, log_path=args.log,
                      max_time=args.max_time, align=not args.no_align, takeoff_alt=args.takeoff_alt,
                      setup_timeout=args.setup_timeout, fence=fence, accept_radius=runtime.cfg.episode.accept_radius)
    log = None
    try:
        if args.log:
            log = FlightLogWriter(args.log, metadata=policy_metadata(args.policy, runtime.contract))
            if world is not None:
                log.obstacles(0, world)
        bridge = Bridge(opts, runtime, depth, log)
    except (ValueError, OSError) as exc:
        if log is not None:
            log.close()
        return fail(ExitCode.USAGE, str(exc))
    try:
        summary = bridge.run()
    finally:
        bridge.link.close()
        depth.close()
        if log is not None:
            log.close()
    return int(summary.exit_code)


if __name__ == "__main__":
    raise SystemExit(main())

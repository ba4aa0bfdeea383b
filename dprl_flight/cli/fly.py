"""dprl-fly: fly an exported policy through a PX4 or ArduPilot autopilot over MAVLink."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from dprl_flight.cli import CliParser, number
from dprl_flight.fly.bridge import Bridge, ExitCode, FlyOptions, goal_problem, policy_metadata
from dprl_flight.policy.runtime import policy_path

EPILOG = """examples:
  dprl-sitl --mavlink udpin:127.0.0.1:14550 --world sim/worlds/paper_train.json &      # a test vehicle
  dprl-fly --mavlink udpout:127.0.0.1:14550 --policy actor.onnx --goal 40 -51 5 \\
           --world sim/worlds/paper_train.json --log flight.mcap
  dprl-fly --mavlink udpout:127.0.0.1:14550 --policy actor.onnx --goal 40 -51 5 \\
           --world sim/worlds/paper_train.json --live 8765      # Foxglove: Open connection -> ws://127.0.0.1:8765
  dprl-fly --mavlink udpout:127.0.0.1:14550 --policy actor.onnx --mission --world sim/worlds/paper_train.json
  dprl-fly --mavlink /dev/ttyACM0,921600 --policy actor.onnx --goal 30 0 5 --depth udp:127.0.0.1:5600 \\
           --config deploy/fly.toml --set fly.heartbeat_timeout=3

--goal is in local metres, North East Up, relative to the autopilot's local origin (the world file's origin); it
must be finite, inside the geofence, at least fly.min_goal_height high and clear of the world's obstacles, or
dprl-fly refuses it (exit 2) before connecting. --goal-gps LAT LON ALT (degrees, metres above home) and --mission
(the autopilot's uploaded mission: each NAV_WAYPOINT in turn, with ALIGN before each, ending as its last item says,
LAND or RTL) are converted through the autopilot's HOME_POSITION once it is heard, and refused (exit 2) before
arming when home is unknown or a goal fails the same checks.
--mavlink: udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT (listen), tcp:HOST:PORT, tcpin:HOST:PORT, or a serial
DEVICE[,BAUD] (e.g. /dev/ttyACM0,921600). Each UDP datagram is parsed on its own, a serial stream resynchronises;
only the autopilot component of the first autopilot heartbeat is listened to (and, on UDP, its address).
--depth: sim (render --world at the reported pose; --noisy-depth adds the training noise), replay:FLIGHT.mcap,
udp:HOST:PORT (a real camera process; datagram format in dprl_flight/fly/depth.py), or a camera read directly,
reprojected into the policy's camera by its intrinsics (refused before arming when its field of view cannot cover
the policy's): realsense[:SERIAL] (a live Intel RealSense through its SDK; the first one connected without a
SERIAL), realsense-file:FILE.db3|FILE.bag (a recording made by the RealSense SDK, played back through it), or
rosbag:PATH[:TOPIC] (a ROS 2 bag's depth image topic). A recording plays at its recorded pace (a gap in it brakes
like a stalled camera), or one new frame per tick with --set fly.recording_pace=fast; the RealSense SDK's filters
are the `realsense` group (--set realsense.spatial=true, ...; dprl_flight/config.py RealSenseConfig).
--live [HOST:]PORT: while it flies, serve the channels the flight log records (depth image, pose, trajectory,
obstacles, vehicle state, policy ticks, setpoints, MAVLink, events) on a Foxglove WebSocket server. A bare PORT
binds to loopback (127.0.0.1) only; a HOST (e.g. 0.0.0.0, or [::1]:8765) is an explicit choice to serve that
network, and the server has no authentication. The server starts before anything connects (a taken port exits 2,
nothing armed), never makes the flight wait (a slow viewer loses messages, not ticks) and stops with the flight.
With --log as well, the file and the live view carry the same messages.
--config/--set: the `fly` group of dprl_flight/config.py (rates, timeouts, safety limits, geofence) and the
`realsense` group (a RealSense camera's stream and SDK filters); the flags below override it. Every flight log records the resolved group in its metadata.

exit status:
""" + "\n".join(f"  {int(c):2d}  {c.name}" for c in ExitCode) + """
(0: goal reached, or the max time reached and landed; see dprl_flight/fly/bridge.py for each cause)
"""


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="dprl-fly", description=__doc__, epilog=EPILOG,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mavlink", required=True, help="autopilot connection (pymavlink string)")
    p.add_argument("--policy", required=True, type=policy_path,
                   help="actor.onnx from dprl-export onnx, or `pretrained` (the shipped model, models/README.md)")
    goal = p.add_mutually_exclusive_group(required=True)
    goal.add_argument("--goal", type=float, nargs=3, metavar=("N", "E", "U"), help="goal, local metres")
    goal.add_argument("--goal-gps", type=float, nargs=3, metavar=("LAT", "LON", "ALT"),
                      help="goal as latitude, longitude (degrees) and metres above home")
    goal.add_argument("--mission", action="store_true",
                      help="fly the mission uploaded to the autopilot (e.g. by QGroundControl), waypoint by waypoint")
    p.add_argument("--world", type=Path, help="world file: obstacles for --depth sim and the log, geofence bounds")
    p.add_argument("--depth", default="sim", help="depth source: sim | replay:FILE.mcap | udp:HOST:PORT | "
                   "realsense[:SERIAL] | realsense-file:FILE.db3|FILE.bag | rosbag:PATH[:TOPIC] (default sim)")
    p.add_argument("--noisy-depth", action="store_true", help="with --depth sim: add the training noise (actors "
                   "trained on noisy depth need it: see benchmarks/noise_sensitivity.py)")
    p.add_argument("--log", type=Path, help="write the flight to this MCAP file (Foxglove)")
    p.add_argument("--live", metavar="[HOST:]PORT",
                   help="serve the flight live to Foxglove (Open connection -> ws://HOST:PORT); a bare PORT binds "
                        "127.0.0.1 only, another HOST serves that network, unauthenticated (see below)")
    p.add_argument("--config", type=Path, metavar="CFG",
                   help="flight config file (.toml/.yaml/.json) with a [fly] table")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one fly field, e.g. --set fly.heartbeat_timeout=3 (repeatable)")
    g = p.add_argument_group("shortcuts for fly fields (override --config/--set)")
    g.add_argument("--no-align", action="store_true", help="fly.align = false: hand over to the policy right after "
                   "take-off, without first yawing to face the goal (the ALIGN phase)")
    g.add_argument("--max-time", type=number, help="fly.max_time: seconds of policy flight before landing (120)")
    g.add_argument("--takeoff-alt", type=number, help="fly.takeoff_alt: take-off height in metres (default: the "
                                                     "world's start height)")
    g.add_argument("--setup-timeout", type=number, help="fly.setup_timeout: seconds allowed for heartbeat, position, "
                                                       "arming and take-off each (90)")
    g.add_argument("--fence", type=number, nargs=6, metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
                   help="fly.geofence in ENU metres (default: the world's bounds)")
    return p


def _overrides(args) -> list[str]:
    """--set first, then the shortcut flags, as --set strings (so that one loader validates them all)."""
    out = list(args.overrides)
    if args.no_align:
        out.append("fly.align=false")
    for flag, key in (("max_time", "max_time"), ("takeoff_alt", "takeoff_alt"), ("setup_timeout", "setup_timeout")):
        value = getattr(args, flag)
        if value is not None:
            out.append(f"fly.{key}={value!r}")
    if args.fence:
        out.append(f"fly.geofence={[float(v) for v in args.fence]!r}")
    return out


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    from dprl_flight.config import ConfigError, FlightConfig, load_config
    from dprl_flight.flightlog.live import LiveServerError, parse_live_address
    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.fly.depth import make_depth_source
    from dprl_flight.fly.transport import parse_endpoint
    from dprl_flight.frames import ned_to_enu
    from dprl_flight.policy.runtime import ContractError, PolicyRuntime
    from dprl_flight.sim.world import WorldError, load_world

    def fail(code: ExitCode, msg: str) -> int:
        print(f"dprl-fly: error: {msg}", file=sys.stderr)
        return int(code)

    try:
        flight = load_config(args.config, _overrides(args), cls=FlightConfig)
        fly = flight.fly
    except ConfigError as exc:
        return fail(ExitCode.USAGE, str(exc))
    try:
        world = load_world(args.world) if args.world else None
    except WorldError as exc:
        return fail(ExitCode.USAGE, str(exc))
    try:
        parse_endpoint(args.mavlink)  # before any file is written (the link opens it later)
        if args.live is not None:
            parse_live_address(args.live)  # a bad address before the policy loads (a taken port: below)
    except ValueError as exc:  # LiveServerError included
        return fail(ExitCode.USAGE, str(exc))
    goal_enu = ned_to_enu(np.array(args.goal) * [1, 1, -1]) if args.goal is not None else None
    problem = goal_problem(goal_enu, fly, world) if goal_enu is not None else None
    if args.goal_gps is not None and not (abs(args.goal_gps[0]) <= 90 and abs(args.goal_gps[1]) <= 180
                                          and np.all(np.isfinite(args.goal_gps))):
        problem = f"--goal-gps {' '.join(f'{v:g}' for v in args.goal_gps)}: not a latitude, longitude and altitude"
    if problem is not None:  # before anything connects: nothing arms
        return fail(ExitCode.USAGE, problem)
    try:
        runtime = PolicyRuntime(args.policy)
    except ContractError as exc:
        return fail(ExitCode.POLICY_REFUSED, f"policy refused: {exc}")
    except (OSError, ValueError) as exc:
        return fail(ExitCode.USAGE, f"{args.policy}: {exc}")
    try:
        depth = make_depth_source(args.depth, runtime.cfg, world, noisy=args.noisy_depth,
                                  future_tolerance=fly.depth_future_tolerance, pace=fly.recording_pace,
                                  realsense=flight.realsense)
    except (ValueError, OSError) as exc:
        return fail(ExitCode.USAGE, str(exc))
    opts = FlyOptions(mavlink=args.mavlink, policy=args.policy, goal_enu=goal_enu, world=world, fly=fly,
                      depth=args.depth, noisy_depth=args.noisy_depth, log_path=args.log,
                      accept_radius=runtime.cfg.episode.accept_radius,
                      goal_gps=tuple(args.goal_gps) if args.goal_gps is not None else None, mission=args.mission)
    live = None
    if args.live is not None:  # before the log file is created and before the link opens: nothing armed
        from dprl_flight.flightlog.live import LiveServer

        try:
            live = LiveServer(args.live, name="dprl-fly")
        except LiveServerError as exc:
            depth.close()
            return fail(ExitCode.USAGE, str(exc))
    log = None
    try:
        if args.log or live is not None:  # without --log: a live-only writer (no file)
            log = FlightLogWriter(args.log, metadata=policy_metadata(args.policy, runtime.contract, fly,
                                                                     realsense=flight.realsense), live=live)
            if world is not None:  # at the flight's start: a log time of 0 made Foxglove's timeline span 57 years
                log.obstacles(time.time_ns(), world, goal=goal_enu, goal_radius=opts.accept_radius)
        bridge = Bridge(opts, runtime, depth, log)
    except (ValueError, OSError) as exc:
        depth.close()
        if log is not None:
            log.close()
        if live is not None:
            live.stop()
        return fail(ExitCode.USAGE, str(exc))
    if live is not None:
        print(f"Foxglove: Open connection -> {live.url}" + ("" if live.host in ("127.0.0.1", "::1", "localhost")
              else f" (listening on {live.host}, no authentication)"), file=opts.out, flush=True)
    try:
        summary = bridge.run()
    finally:
        bridge.link.close()
        depth.close()
        if log is not None:
            log.close()
        if live is not None:  # the server ends with the flight: the port is free again
            live.stop()
    return int(summary.exit_code)


if __name__ == "__main__":
    raise SystemExit(main())

"""`dprl-sitl`: a MAVLink vehicle (ArduCopter- or PX4-like) flying the project's light multirotor model or, with
`--dynamics jsbsim`, the JSBSim F450 six-degree-of-freedom quadcopter under the project's cascaded controller.

    dprl-sitl --mavlink udpin:0.0.0.0:14550                        # a GCS / the bridge connects with udpout:HOST:14550
    dprl-sitl --mavlink udpout:127.0.0.1:14550 --autopilot px4     # sends to a GCS listening on 14550
    dprl-sitl --mavlink tcpin:0.0.0.0:5760 --world sim/worlds/paper_train.json --speedup 2 --verbose
    dprl-sitl --mavlink udpin:0.0.0.0:14550 --dynamics jsbsim                # the F450; ATTITUDE is its roll / pitch
    dprl-sitl --mavlink udpin:127.0.0.1:14550 --world sim/worlds/paper_train.json --live 8765  # ws://127.0.0.1:8765

The vehicle starts landed and disarmed at the world's start (x, y) on the ground (or the origin without --world);
with jsbsim it stands on its gear (its CG, the reported position, 0.15 m above the ground) and the physics rate
defaults to 50 Hz (5 FDM steps of 250 Hz per step; other rates carry the fraction of an FDM step).
Timing rules (EKF delay, GUID_TIMEOUT, COM_OF_LOSS_T, streams) run on simulated time (--speedup times the wall clock).
--live [HOST:]PORT serves the vehicle as it flies on a Foxglove WebSocket server ("Open connection" ->
ws://HOST:PORT): /tf, /pose, /trajectory, /vehicle/state and /events (mode changes, arming, crash, STATUSTEXTs) at
--live-rate Hz of simulated time, /world/obstacles with --world. A bare PORT binds to loopback (127.0.0.1) only;
another HOST (e.g. 0.0.0.0) is an explicit choice to serve that network, and the server has no authentication.
A taken port or a bad address is a usage error before the vehicle starts. A viewer never slows the vehicle.
SIGINT / SIGTERM stop it cleanly (exit 0). A user mistake prints ``dprl-sitl: error: <message>`` and exits 2.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from typing import Sequence

from dprl_flight.cli import CliParser, argparse_message, integer, nonneg_number, number, positive_number

PROG = "dprl-sitl"


class UsageError(Exception):
    """A user mistake reported in one line (exit status 2)."""


class _Parser(CliParser):
    def error(self, message: str):  # type: ignore[override]
        raise UsageError(argparse_message(message))  # main prints it, after the checks argparse cannot make


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="connection string: udpin:HOST:PORT (listen), udpout:HOST:PORT, udp:HOST:PORT (= udpin), "
                        "tcpin:HOST:PORT, tcp:HOST:PORT, or a serial DEVICE[,BAUD] (e.g. /dev/ttyUSB0,921600)")
    p.add_argument("--world", metavar="FILE.json", help="world file: start position, obstacles and bounds (crashes)")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot", help="MAVLink dialect")
    p.add_argument("--home-alt", type=number, default=0.0, help="AMSL altitude of the ground at home (m)")
    p.add_argument("--heading", type=number, default=0.0, metavar="DEG",
                   help="initial compass heading (degrees, 0 north, clockwise)")
    p.add_argument("--dynamics", choices=("light", "jsbsim"), default=None,
                   help="vehicle dynamics backend (default: the config's dynamics.backend, light)")
    p.add_argument("--rate", type=positive_number, default=None,
                   help="physics rate (Hz; default 100 with light, 50 with jsbsim)")
    p.add_argument("--ekf-delay", type=nonneg_number, default=3.0, metavar="S",
                   help="simulated seconds until a local position is valid (ArduCopter SITL needs ~40 s)")
    p.add_argument("--speedup", type=positive_number, default=1.0, help="simulated time / wall time")
    p.add_argument("--sysid", type=integer, default=1, help="MAVLink system id of the vehicle")
    p.add_argument("--max-time", type=positive_number, default=None, metavar="S", help="stop after S wall-clock seconds")
    p.add_argument("--verbose", action="store_true", help="one status line per simulated second")
    p.add_argument("--live", metavar="[HOST:]PORT", help="serve the vehicle live to Foxglove (ws://HOST:PORT); a bare "
                   "PORT binds 127.0.0.1 only, another HOST serves that network, unauthenticated")
    p.add_argument("--live-rate", type=positive_number, default=20.0, metavar="HZ",
                   help="--live: pose and state messages per simulated second (default 20)")
    g = p.add_argument_group("configuration")
    g.add_argument("--config", metavar="CFG", help="config file (.toml, .yaml or .json): dynamics, crash distance")
    g.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one config field, e.g. --set dynamics.max_acceleration=3 (repeatable)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    # MAVLink 2 on the wire, as both autopilots send it (pymavlink GCSs switch to it automatically).
    os.environ.setdefault("MAVLINK20", "1")
    from dprl_flight.config import ConfigError, load_config
    from dprl_flight.sitl import SitlVehicle
    from dprl_flight.fly.transport import parse_endpoint
    from dprl_flight.sim.world import WorldError, load_world

    try:
        args = build_parser().parse_args(argv)  # the types refuse non-numbers, nan, inf and values out of range
        if not 1 <= args.sysid <= 255:
            raise UsageError(f"--sysid: expected 1..255, got {args.sysid}")
        try:
            parse_endpoint(args.mavlink)  # one line naming --mavlink for a bad string, before anything starts
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        overrides = list(args.overrides) + ([f"dynamics.backend={args.dynamics}"] if args.dynamics else [])
        cfg = load_config(args.config, overrides)
        backend = getattr(cfg.dynamics, "backend", "light")
        rate = args.rate if args.rate is not None else (50.0 if backend == "jsbsim" else 100.0)
        world = load_world(args.world) if args.world else None
        live = None
        if args.live is not None:  # before the vehicle opens its link: a taken port is a usage error, nothing starts
            from dprl_flight.flightlog.live import LiveServer, LiveServerError

            try:
                live = LiveServer(args.live, name=PROG)
            except LiveServerError as exc:
                raise UsageError(str(exc)) from None
        try:
            vehicle = SitlVehicle(cfg, world, args.autopilot, args.mavlink, home_alt=args.home_alt, rate=rate,
                                  ekf_delay=args.ekf_delay, speedup=args.speedup, sysid=args.sysid,
                                  heading_deg=args.heading, verbose=args.verbose)
        except OSError as exc:  # bind / resolve / connect, serial.SerialException
            if live is not None:
                live.stop()
            raise UsageError(f"--mavlink {args.mavlink}: {exc.strerror or exc}") from None
    except (UsageError, ConfigError, WorldError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    writer = None
    if live is not None:
        from dprl_flight.flightlog.writer import FlightLogWriter
        from dprl_flight.sitl.live import LiveFeed

        writer = FlightLogWriter(None, live=live)
        vehicle.live = LiveFeed(vehicle, writer, rate_hz=args.live_rate)
        print(f"Foxglove: Open connection -> {live.url}" + ("" if live.host in ("127.0.0.1", "::1", "localhost")
              else f" (listening on {live.host}, no authentication)"), flush=True)

    def _stop(signum, _frame):
        vehicle.log(f"signal {signal.Signals(signum).name}: stopping")
        vehicle.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        vehicle.run(args.max_time)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        vehicle.close()
        if writer is not None:
            vehicle.live = None
            writer.close()
            live.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

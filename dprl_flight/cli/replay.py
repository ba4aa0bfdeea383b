"""dprl-replay: the metrics of a logged flight (MCAP), optionally a policy re-run on its observations and a map;
or (--serve) the flight played back live to the Foxglove app.

    dprl-replay FLIGHT.mcap [--world FILE.json] [--policy actor.onnx] [--json OUT.json] [--png top.png]
    dprl-replay FLIGHT.mcap --serve [[HOST:]PORT] [--rate R] [--loop] [--no-wait]

--serve plays every channel of the log, its schemas and message bytes as recorded, on a Foxglove WebSocket server
(default port 8765 on loopback; a bare port binds to 127.0.0.1, HOST:PORT binds there: an unauthenticated server on
that network) at R x real time by log time. It starts when a viewer subscribes (--no-wait: at once); the viewer's
timeline can pause, seek and change the speed (Foxglove playback control). Ctrl-C stops it. See docs/foxglove.md.

A log cut short (the process was killed) is read up to its last complete chunk and reported as TRUNCATED. A log with
damaged bytes is read chunk by chunk past them and reported as CORRUPT at the first damaged byte range, with the
number of chunks (and so messages) lost; the exit code stays 0 while something could be read.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from dprl_flight.cli import CliParser, positive_number

PROG = "dprl-replay"


class _Error(Exception):
    pass


def _fmt(value, unit: str = "", digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.{digits}f}{(' ' + unit) if unit else ''}"
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:.2f}" for v in value) + "]"
    return f"{value}{(' ' + unit) if unit else ''}"


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def format_metrics(m: dict, truncation: str | None = None) -> str:
    states = []
    corrupt = m.get("corrupt") or []
    if corrupt:
        offset, what = corrupt[0]
        states.append(f"CORRUPT at byte {offset}: {what} "
                      f"({_plural(m.get('chunks_skipped', 0), 'chunk')} of {m.get('chunks', 0)} skipped"
                      + (f", {m['bytes_skipped']} bytes unreadable" if m.get("bytes_skipped") else "") + ")")
    if not m["complete"]:
        states.append("TRUNCATED (no footer: read up to the last complete chunk)" if not corrupt else "TRUNCATED")
    state = "; ".join(states) or "complete"
    rows = [
        ("file", f"{m['file']} ({state})"),
        ("duration", _fmt(m["duration_s"], "s")),
        ("policy ticks", _fmt(m["ticks"])),
        ("poses", _fmt(m["poses"])),
        ("path length", _fmt(m["path_length_m"], "m")),
        ("mean speed", _fmt(m["mean_speed_mps"], "m/s")),
        ("max speed", _fmt(m["max_speed_mps"], "m/s")
         + (f" ({m['speed_clock']} clock)" if m.get("speed_clock") else "")),
        ("start", _fmt(m["start"])),
        ("end", _fmt(m["end"])),
        ("end reason", _fmt(m["end_reason"])),
        ("min obstacle dist", _fmt(m["min_obstacle_distance_m"], "m")),
        ("safety interventions", _fmt(m["safety_interventions"])),
        ("setpoints (safety, align)", f"{m['setpoints']} ({m['safety_setpoints']}, {m['align_setpoints']})"),
        ("events", _fmt(m["events"])),
    ]
    for offset, what in corrupt[1:]:
        rows.append(("also damaged", f"byte {offset}: {what}"))
    if truncation:
        rows.append(("stopped at", truncation))
    width = max(len(k) for k, _ in rows)
    return "flight log\n" + "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def format_rerun(r: dict) -> str:
    verdict = "identical (bit for bit)" if r["identical"] else "DIFFERENT"
    lines = [f"policy re-run: {verdict}",
             f"  ticks             {r['ticks']}",
             f"  max |diff|        {r['max_abs_diff']:.3g}",
             f"  mismatched ticks  {r['mismatched_ticks']}"]
    if r.get("first_mismatch") is not None:
        lines.append(f"  first mismatch    tick {r['first_mismatch']}")
    return "\n".join(lines)


def _load_policy(path: Path):
    if not path.is_file():
        raise _Error(f"{path}: no such policy file")
    try:
        from dprl_flight.policy.runtime import PolicyRuntime
    except ImportError as exc:
        raise _Error(f"the policy runtime is not available ({exc})") from None
    try:
        return PolicyRuntime(path)
    except Exception as exc:  # noqa: BLE001 - any load failure is a user-facing error here
        raise _Error(f"{path}: cannot load the policy ({type(exc).__name__}: {exc})") from None


def _interpreted(flight: Path, fn, *args):
    """fn(*args) over the log's messages; one that the reader passed but that still does not fit (a foreign file's
    own schema under a dprl-flight topic name) is a user-facing error naming the file, not a traceback."""
    try:
        return fn(*args)
    except (KeyError, TypeError, IndexError, AttributeError, OverflowError) as exc:
        raise _Error(f"{flight}: its messages are not shaped like a dprl-flight flight log's "
                     f"({type(exc).__name__}: {exc})") from None


def main(argv=None) -> int:
    parser = CliParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("flight", type=Path, help="the flight log (.mcap)")
    parser.add_argument("--world", type=Path, help="world file (JSON); default: the obstacles recorded in the log")
    parser.add_argument("--policy", type=Path, help="actor.onnx to re-run on the recorded observations")
    parser.add_argument("--json", dest="json_out", type=Path, help="write the metrics (and re-run) as JSON here")
    parser.add_argument("--png", type=Path, help="draw the trajectory over the world (top view) into this PNG")
    parser.add_argument("--serve", nargs="?", const="8765", metavar="[HOST:]PORT",
                        help="play the log back live on a Foxglove WebSocket server (default 8765, loopback)")
    parser.add_argument("--rate", type=positive_number, default=1.0,
                        help="--serve: playback speed, x real time (default 1)")
    parser.add_argument("--loop", action="store_true", help="--serve: start again at the end")
    parser.add_argument("--no-wait", action="store_true", help="--serve: play at once, not when a viewer subscribes")
    args = parser.parse_args(argv)
    if args.serve is None:
        if args.rate != 1.0 or args.loop or args.no_wait:
            parser.error("--rate, --loop and --no-wait go with --serve")
    else:
        if args.world or args.policy or args.json_out or args.png:
            parser.error("--serve plays the log back; --world, --policy, --json and --png are for its metrics")
        return serve(args.flight, args.serve, rate=args.rate, loop=args.loop, wait=not args.no_wait)

    from dprl_flight.flightlog.reader import read_flight_log
    from dprl_flight.flightlog.replay import flight_metrics, rerun_policy
    from dprl_flight.sim.world import WorldError, load_world

    try:
        log = read_flight_log(args.flight)
        world = load_world(args.world) if args.world else None
        metrics = _interpreted(args.flight, flight_metrics, log, world)
        print(format_metrics(metrics, log.truncation))
        out = {"metrics": metrics}
        if args.policy:
            policy = _load_policy(args.policy)
            rerun = rerun_policy(log, policy)
            out["rerun"] = rerun
            print(format_rerun(rerun))
        if args.png:
            from dprl_flight.eval.plots import plot_world

            if world is None:
                world = _interpreted(args.flight, log.world)
            if world is None:
                raise _Error(f"{args.flight}: the log has no /world/obstacles; pass --world FILE.json for --png")
            traj = log.poses()[:, 1:]
            trajectories = [(traj, metrics["end_reason"])] if len(traj) else []
            plot_world(world, args.png, trajectories=trajectories, goal=log.goal(),
                       title=f"{args.flight.name}: {metrics['end_reason'] or 'no end event'}, "
                             f"{metrics['path_length_m']:.1f} m in {metrics['duration_s']:.1f} s")
            print(f"map: {args.png}")
        if args.json_out:
            args.json_out.parent.mkdir(parents=True, exist_ok=True)
            args.json_out.write_text(json.dumps(out, indent=2, default=_json_default) + "\n")
            print(f"json: {args.json_out}")
    except (_Error, WorldError, ValueError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    return 0


def serve(flight: Path, address: str, rate: float = 1.0, loop: bool = False, wait: bool = True) -> int:
    """--serve: play `flight` live until its end (or, with loop, Ctrl-C); 2 on a bad file or a taken port."""
    from dprl_flight.flightlog.reader import FlightLogError
    from dprl_flight.flightlog.serve import Replay, load_recording

    try:
        rec = load_recording(flight)
        replay = Replay(rec, address, rate=rate, loop=loop, wait=wait)
    except (FlightLogError, ValueError, OSError) as exc:  # LiveServerError is a ValueError
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if rec.problem:
        print(f"{PROG}: warning: {flight}: {rec.problem}", file=sys.stderr)
    print(f"serving {flight} ({len(rec.channels)} channels, {len(rec.messages)} messages, {rec.duration_s:.1f} s) "
          f"at {rate:g}x on {replay.url}{' (looping)' if loop else ''}", flush=True)
    print("Foxglove: Open connection -> Foxglove WebSocket -> " + replay.url
          + ("; playback starts when a viewer subscribes" if wait else ""), flush=True)
    try:
        stats = replay.run()
    except KeyboardInterrupt:
        print("stopped", flush=True)
        return 0
    finally:
        replay.stop()
    print(f"played {stats['messages']} messages in {stats['wall_s']:.1f} s", flush=True)
    return 0


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


if __name__ == "__main__":
    raise SystemExit(main())

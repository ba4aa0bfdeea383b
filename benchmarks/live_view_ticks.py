"""Does a live viewer slow a flight? The bridge's tick timing with and without `dprl-fly --live` clients.

    python benchmarks/live_view_ticks.py [--max-time 15] [--policy actor.onnx] [--out docs/results/live_view_ticks.json]

Flies the same SITL flight (`dprl-sitl` ArduPilot-like on 127.0.0.1 at --speedup 2, `dprl-fly --log`, 10 Hz policy,
hovering by default: an untrained actor exported with `dprl-export onnx --random`) three ways:

    no_live        no live server
    live_reading   --live, a client that subscribes to every channel and reads everything
    live_stuck     --live, a client that subscribes to every channel and then never reads (a small TCP receive
                   buffer: the server's queue for it fills and drops)

and reports, from the /policy/tick log times of each flight's own MCAP log (the FLY phase), the tick interval's
mean, p50, p95 and max (ms) against the 100 ms period, the messages the reading client received against those the
log recorded while it was connected, and how long dprl-fly took to exit after its flight ended. Then, in this
process, the cost of the per-tick logging work (what the bridge writes each tick: setpoint, depth image, policy
tick, pose/tf, vehicle state) for a file only, a file plus a live server with a reading client, and with a stuck
client; and the cost of `dprl-sitl --live`'s feed per simulation step. Prints JSON; writes it to --out.
Every process started here is stopped by its pid.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
WORLD = ROOT / "sim" / "worlds" / "paper_train.json"
URL = re.compile(r"Foxglove: Open connection -> (ws://127\.0\.0\.1:\d+)")
PERIOD_MS = 100.0

from benchmarks.sitl_flights import _free_udp_port, _stop  # noqa: E402 - the SITL flight benchmark's helpers


def _wait_text(path: Path, pattern, timeout: float, proc: subprocess.Popen) -> re.Match | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(pattern, path.read_text(errors="replace"))
        if m or proc.poll() is not None:
            return m
        time.sleep(0.02)
    return None


def _machine() -> dict:
    model = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(),
            "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}


def _stats_ms(intervals_s: np.ndarray) -> dict:
    ms = np.asarray(intervals_s) * 1e3
    return {"n": int(ms.size), "mean": round(float(ms.mean()), 2), "p50": round(float(np.percentile(ms, 50)), 2),
            "p95": round(float(np.percentile(ms, 95)), 2), "max": round(float(ms.max()), 2),
            "over_1.5_period": int((ms > 1.5 * PERIOD_MS).sum())}


def fly_once(mode: str, policy: Path, max_time: float, tmp: Path) -> dict:
    from mcap.reader import make_reader

    from tests.flightlog.foxglove_client import FoxgloveClient

    port = _free_udp_port()
    sitl_out = tmp / f"sitl-{mode}.log"
    fly_out = tmp / f"fly-{mode}.log"
    log_path = tmp / f"flight-{mode}.mcap"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(sitl_out, "w") as so:
        sitl = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink", f"udpin:127.0.0.1:{port}",
                                 "--world", str(WORLD), "--ekf-delay", "1", "--speedup", "2", "--max-time",
                                 str(max_time + 90)], cwd=ROOT, stdout=so, stderr=subprocess.STDOUT, env=env)
    fly = client = None
    try:
        if _wait_text(sitl_out, "SITL sysid", 30, sitl) is None:
            raise RuntimeError(f"dprl-sitl did not start:\n{sitl_out.read_text()}")
        args = [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", f"udpout:127.0.0.1:{port}", "--policy",
                str(policy), "--goal", "16", "0", "5", "--world", str(WORLD), "--log", str(log_path), "--no-align",
                "--max-time", str(max_time), "--takeoff-alt", "2", "--setup-timeout", "30"]
        if mode != "no_live":
            args += ["--live", "127.0.0.1:0"]
        with open(fly_out, "w") as fo:
            fly = subprocess.Popen(args, cwd=ROOT, stdout=fo, stderr=subprocess.STDOUT, env=env)
        if mode != "no_live":
            m = _wait_text(fly_out, URL, 60, fly)
            if m is None:
                raise RuntimeError(f"dprl-fly printed no URL:\n{fly_out.read_text()}")
            client = (FoxgloveClient(m.group(1)) if mode == "live_reading" else
                      FoxgloveClient(m.group(1), read=False, stall_after=lambda t: "/camera/depth" in t))
            t_connected_ns = time.time_ns()
        if _wait_text(fly_out, r"dprl-fly: \w+ \(\d+\)", max_time + 120, fly) is None:
            raise RuntimeError(f"the flight did not end:\n{fly_out.read_text()[-3000:]}")
        t_end = time.monotonic()
        rc = fly.wait(timeout=60)
        exit_after_end_s = time.monotonic() - t_end
        with open(log_path, "rb") as f:
            messages = [(ch.topic, m.log_time) for _, ch, m in make_reader(f).iter_messages()]
        fly_start = min(t for topic, t in messages if topic == "/policy/tick")
        ticks = np.array(sorted(t for topic, t in messages if topic == "/policy/tick" and t >= fly_start), np.int64)
        out = {"exit_code": rc, "ticks": int(ticks.size), "tick_interval_ms": _stats_ms(np.diff(ticks) / 1e9),
               "exit_after_flight_end_s": round(exit_after_end_s, 2)}
        if client is not None:
            time.sleep(0.5)
            received = sum(client.counts().values())
            recorded = sum(1 for _, t in messages if t >= t_connected_ns)
            key = "reading_client" if mode == "live_reading" else "stuck_client"
            out[key] = {"messages_received": received, "messages_logged_while_connected": recorded,
                        "by_topic": dict(sorted(client.counts().items()))}
        return out
    finally:
        if client is not None:
            client.close()
        for p in (fly, sitl):
            if p is not None:
                _stop(p)


_CLIENT = """
import sys, time
sys.path.insert(0, {root!r})
from tests.flightlog.foxglove_client import FoxgloveClient
c = FoxgloveClient({url!r}, read={read!r}, stall_after=lambda t: "/camera/depth" in t or "/pose" in t)
print("connected", flush=True)
c.wait_for(lambda c: c.closed_by_server, 600) if {read!r} else time.sleep(600)
print(sum(c.counts().values()), flush=True)
"""


def _spawn_client(url: str, read: bool) -> subprocess.Popen:
    """A viewer in its own process (so that its thread does not compete with the measured one for the GIL)."""
    proc = subprocess.Popen([sys.executable, "-c", _CLIENT.format(root=str(ROOT), url=url, read=read)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout.readline().strip() == "connected"
    time.sleep(0.5)
    return proc


def _client_count(proc: subprocess.Popen) -> int | None:
    try:
        out, _ = proc.communicate(timeout=15)
        return int(out.strip().splitlines()[-1])
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        _stop(proc)
        return None


def writer_cost(n: int = 300) -> dict:
    """Per-tick logging work (the bridge's calls each FLY tick) in us: file only, file + live (reading / stuck)."""
    from dprl_flight.flightlog.live import LiveServer
    from dprl_flight.flightlog.writer import FlightLogWriter

    rng = np.random.default_rng(0)
    depth = (rng.random((80, 100)) * 50).astype(np.float32)
    depth_u8 = (rng.random((1, 1, 80, 100)) * 255).astype(np.uint8)
    state = rng.standard_normal((1, 8)).astype(np.float32)
    action = rng.standard_normal(4).astype(np.float32)
    out = {}
    for mode in ("file_only", "file_live_reading", "file_live_stuck"):
        with tempfile.TemporaryDirectory() as d:
            live = LiveServer("127.0.0.1:0") if mode != "file_only" else None
            w = FlightLogWriter(Path(d) / "w.mcap", live=live)
            client = None
            if live is not None:
                w.depth(time.time_ns(), depth)  # advertise the depth channel before the client connects
                client = _spawn_client(live.url, read=mode == "file_live_reading")
            costs = []
            for i in range(n):
                t0 = time.perf_counter()
                t = time.time_ns()
                w.setpoint(t, {"coordinate_frame": 8, "type_mask": 1479, "vx": 0.1, "vy": 0.0, "vz": 0.0,
                               "yaw_rate": 0.0, "source": "policy"})
                w.depth(t, depth)
                w.policy_tick(t, depth_u8, state, action, {"verdict": "policy"})
                w.pose(t, [0.1 * i, 0.0, 2.0], 0.0, time_boot_ms=100 * i)
                w.vehicle_state(t, {"position_enu": [0.1 * i, 0.0, 2.0], "velocity_enu": [1.0, 0.0, 0.0],
                                    "yaw": 0.0, "yaw_rate": 0.0, "mode": "GUIDED", "armed": True,
                                    "time_boot_ms": 100 * i})
                costs.append(time.perf_counter() - t0)
                time.sleep(0.01)
            w.close()
            if live is not None:
                live.stop()
            if client is not None:
                _stop(client)
            us = np.array(costs) * 1e6
            out[mode] = {"mean_us": round(float(us.mean()), 1), "p95_us": round(float(np.percentile(us, 95)), 1),
                         "max_us": round(float(us.max()), 1)}
    return out


def sitl_feed_cost(steps: int = 2000) -> dict:
    """us per SitlVehicle.advance() without and with the --live feed (20 Hz of simulated time, a reading client),
    best of 3 runs of `steps` steps each."""
    from dprl_flight.config import load_config
    from dprl_flight.flightlog.live import LiveServer
    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.sim.world import load_world
    from dprl_flight.sitl import SitlVehicle
    from dprl_flight.sitl.live import LiveFeed

    cfg, world = load_config(None, []), load_world(WORLD)
    out = {}
    for mode in ("no_live", "live_reading"):
        v = SitlVehicle(cfg, world, "ardupilot", None, ekf_delay=0.5, out=lambda line: None)
        live = client = writer = None
        if mode != "no_live":
            live = LiveServer("127.0.0.1:0")
            writer = FlightLogWriter(None, live=live)
            v.live = LiveFeed(v, writer)
            client = _spawn_client(live.url, read=True)
        v.arm(force=True)
        v.start_takeoff(3.0)
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(steps):
                v.advance()
            runs.append((time.perf_counter() - t0) / steps * 1e6)
        per_step = min(runs)
        out[mode] = {"us_per_step": round(per_step, 1), "budget_us_at_100hz": 10000}
        if client is not None:
            time.sleep(0.3)
            out[mode]["published_poses"] = v.live.published
            writer.close()
            live.stop()
            out[mode]["client_received"] = _client_count(client)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--max-time", type=float, default=15.0, help="seconds of policy flight per run (default 15)")
    p.add_argument("--policy", type=Path, help="actor.onnx (default: an untrained actor, exported here)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "live_view_ticks.json")
    args = p.parse_args(argv)
    result = {"benchmark": "benchmarks/live_view_ticks.py", "machine": _machine(),
              "note": "2 cores shared with two niced training processes running in the background",
              "period_ms": PERIOD_MS, "max_time_s": args.max_time}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        policy = args.policy
        if policy is None:
            policy = tmp / "actor.onnx"
            subprocess.run([sys.executable, "-m", "dprl_flight.cli.export", "onnx", "--random", "--out", str(policy)],
                           cwd=ROOT, check=True, capture_output=True, timeout=300)
        result["policy"] = "untrained actor (dprl-export onnx --random): hovers" if args.policy is None else str(policy)
        result["flights"] = {mode: fly_once(mode, policy, args.max_time, tmp)
                             for mode in ("no_live", "live_reading", "live_stuck")}
    result["writer_tick_work"] = writer_cost()
    result["sitl_feed"] = sitl_feed_cost()
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

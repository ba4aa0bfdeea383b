"""The flight log writer's cost per flight tick: the current writer (mcap + protobuf in Python) vs foxglove-sdk's MCAP
writer with the same bytes; and what a killed process leaves of each file.

    python benchmarks/flightlog_writer_cost.py [--ticks 300] [--repeats 15] \
        [--out docs/results/flightlog_writer_cost.json]

One tick is what the flight bridge logs per tick at 10 Hz (dprl_flight/fly/bridge.py, Bridge._fly): a setpoint,
the depth image (float32 /camera/depth and its 16UC1 /camera/depth_mm; 40x50 and 80x100: both sizes are measured),
the policy tick (its uint8 depth of the same size, state, action), pose (/tf, /pose, /trajectory/recent and the
once-a-second /trajectory), vehicle state, and the MAVLink traffic of a tick (in: 2 LOCAL_POSITION_NED, 2 ATTITUDE, a HEARTBEAT every 10th tick; out: the SET_POSITION_TARGET_LOCAL_NED).
The depth images are rendered beforehand in the paper's training forest along a straight path (realistic content
for the compression; rendering is not timed).

Measured, per tick, best of `repeats` runs of `ticks` ticks (plus the median), on this machine:
- encode: FlightLogWriter without a file (path=None, a null live sink): building the protobuf / JSON bytes;
- mcap_py_write: the same bytes through mcap's Python Writer alone (zstd chunks of 256 KiB, as FlightLogWriter);
- sdk_write: the same bytes through foxglove-sdk's MCAP writer (foxglove.open_mcap + Channel.log, zstd, 256 KiB);
- current_total: FlightLogWriter with its file (encode + write + its flush of each complete chunk);
- sdk_total: encode + sdk_write (what a writer on foxglove-sdk with these hand-built schemas would cost).
File sizes of both, and crash safety: a child process writes half a flight with each writer and is killed
(SIGKILL) without closing: how many of its messages each file still gives (dprl's reader and mcap's reader).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

T0 = 1_800_000_000_000_000_000
DT = 100_000_000  # 10 Hz
CHUNK = 256 * 1024


class _Capture:
    """A LiveSink that records every channel and message a FlightLogWriter emits (the exact bytes)."""

    def __init__(self, keep: bool = True) -> None:
        self.channels: dict[str, tuple] = {}
        self.messages: list[tuple[str, bytes, int]] = []
        self.keep = keep
        self.count = 0

    def channel(self, topic, schema_name, schema_encoding, schema_data, message_encoding) -> None:
        self.channels[topic] = (schema_name, schema_encoding, bytes(schema_data), message_encoding)

    def log(self, topic, data, log_time) -> None:
        self.count += 1
        if self.keep:
            self.messages.append((topic, data, log_time))


def _frames(n: int, h: int, w: int) -> list[np.ndarray]:
    import dataclasses

    from dprl_flight.config import CameraConfig
    from dprl_flight.sim.camera import render_depth
    from dprl_flight.sim.world import load_world

    world = load_world(REPO / "sim" / "worlds" / "paper_train.json")
    cam = dataclasses.replace(CameraConfig(), width=w, height=h)
    x0, y0, z0 = (float(v) for v in world.start)
    return [render_depth(world.cylinders, (x0 + 0.05 * k, y0 + 0.3 * k, z0, np.pi / 2), cam).astype(np.float32)
            for k in range(n)]


def _log_flight(log, frames: list[np.ndarray], ticks: int, world) -> None:
    """What the bridge logs: obstacles and camera at the start, then `ticks` ticks."""
    from dprl_flight.config import CameraConfig

    h, w = frames[0].shape
    import dataclasses

    log.obstacles(T0, world, goal=[0.0, 60.0, 5.0], goal_radius=2.0)
    log.camera(T0, dataclasses.replace(CameraConfig(), width=w, height=h))
    rng = np.random.default_rng(0)
    raw_in = bytes(rng.integers(0, 256, 40, dtype=np.uint8))
    raw_out = bytes(rng.integers(0, 256, 65, dtype=np.uint8))
    for i in range(ticks):
        t = T0 + (i + 1) * DT
        depth_m = frames[i % len(frames)]
        pos = [0.05 * i, 0.3 * i, 5.0]
        for k in range(2):
            log.mavlink(t - 50_000_000 + k * 25_000_000, "in", "LOCAL_POSITION_NED",
                        {"time_boot_ms": 1000 + 100 * i, "x": pos[1], "y": pos[0], "z": -5.0, "vx": 3.0, "vy": 0.5,
                         "vz": 0.0}, raw_in)
            log.mavlink(t - 40_000_000 + k * 25_000_000, "in", "ATTITUDE",
                        {"time_boot_ms": 1000 + 100 * i, "roll": 0.01, "pitch": -0.02, "yaw": 0.1,
                         "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.01}, raw_in)
        if i % 10 == 0:
            log.mavlink(t - 30_000_000, "in", "HEARTBEAT", {"type": 2, "autopilot": 3, "base_mode": 217,
                                                             "custom_mode": 4, "system_status": 4}, raw_in[:21])
        log.mavlink(t, "out", "SET_POSITION_TARGET_LOCAL_NED",
                    {"time_boot_ms": 1000 + 100 * i, "coordinate_frame": 8, "type_mask": 1479, "vx": 3.0, "vy": 0.0,
                     "vz": 0.0, "yaw_rate": 0.0}, raw_out)
        log.setpoint(t, {"coordinate_frame": 8, "type_mask": 1479, "vx": 3.0, "vy": -0.1, "vz": 0.0,
                         "yaw_rate": 0.01, "source": "policy"})
        log.depth(t, depth_m)
        depth_u8 = np.clip(255.0 * (1.0 - depth_m / 50.0), 0, 255).astype(np.uint8)[None, None]
        state = rng.uniform(-1, 1, (1, 8)).astype(np.float32)
        log.policy_tick(t, depth_u8, state, rng.uniform(-1, 1, 4).astype(np.float32), {"verdict": "policy"})
        log.pose(t, pos, np.pi / 2, time_boot_ms=1000 + 100 * i)
        log.vehicle_state(t, {"position_enu": pos, "velocity_enu": [0.5, 3.0, 0.0], "speed": 3.04,
                              "goal_distance": 60.0 - pos[1], "commanded_velocity_enu": [0.1, 3.0, 0.0],
                              "yaw": np.pi / 2, "yaw_rate": 0.01, "roll": 0.01, "pitch": -0.02, "mode": "GUIDED",
                              "armed": True, "phase": "FLY", "time_boot_ms": 1000 + 100 * i})


def _write_mcap_py(path: Path, cap: _Capture) -> None:
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    with open(path, "wb") as fh:
        w = McapWriter(fh, chunk_size=CHUNK, compression=CompressionType.ZSTD)
        w.start(profile="", library="bench")
        ids, schemas = {}, {}
        for topic, (name, enc, data, menc) in cap.channels.items():
            if name not in schemas:
                schemas[name] = w.register_schema(name=name, encoding=enc, data=data)
            ids[topic] = w.register_channel(topic=topic, message_encoding=menc, schema_id=schemas[name])
        for topic, data, t in cap.messages:
            w.add_message(channel_id=ids[topic], log_time=t, publish_time=t, data=data)
        w.finish()


def _sdk_open(path: Path):
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()
    opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=CHUNK)
    return ctx, foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx, writer_options=opts)


def _sdk_channels(ctx, cap: _Capture) -> dict:
    import foxglove

    return {topic: foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding=enc, data=data),
                                    message_encoding=menc, context=ctx)
            for topic, (name, enc, data, menc) in cap.channels.items()}


def _write_sdk(path: Path, cap: _Capture) -> None:
    ctx, writer = _sdk_open(path)
    chans = _sdk_channels(ctx, cap)
    for topic, data, t in cap.messages:
        chans[topic].log(data, log_time=t)
    writer.close()


def _interleaved(variants: dict, ticks: int, repeats: int) -> dict:
    """Microseconds per tick of each variant, run round-robin `repeats` times (a loaded machine slows them alike)."""
    runs: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            t = time.perf_counter()
            fn()
            runs[name].append((time.perf_counter() - t) / ticks * 1e6)
    return {name: {"best_us": round(min(r), 1), "median_us": round(statistics.median(r), 1)}
            for name, r in runs.items()}


def _count(path: Path) -> dict:
    """Messages readable from a (possibly cut) file: dprl's reader, and mcap's own reader (non-seeking)."""
    from mcap.stream_reader import StreamReader

    from dprl_flight.flightlog.reader import read_flight_log

    out = {"bytes": path.stat().st_size}
    try:
        log = read_flight_log(path)
        out["dprl_reader_messages"] = sum(len(v) for v in log.topics.values())
        out["dprl_reader_complete"] = log.complete
    except Exception as exc:  # noqa: BLE001
        out["dprl_reader_error"] = f"{type(exc).__name__}: {exc}"
    n = 0
    try:
        with open(path, "rb") as fh:
            for rec in StreamReader(fh, skip_magic=False).records:
                n += type(rec).__name__ == "Message"
    except Exception as exc:  # noqa: BLE001 - a cut file ends in a partial record
        out["mcap_stream_reader_stopped"] = type(exc).__name__
    out["mcap_stream_reader_messages"] = n
    return out


def _child(kind: str, path: str, ticks: int) -> None:
    """Write `ticks` ticks with `kind` ("current" | "sdk"), say how many messages, then wait to be killed."""
    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.sim.world import load_world

    world = load_world(REPO / "sim" / "worlds" / "paper_train.json")
    frames = _frames(32, 80, 100)
    if kind == "current":
        log = FlightLogWriter(path)
        cap = _Capture(keep=False)
        log.live = cap
        _log_flight(log, frames, ticks, world)
        n = cap.count
    else:
        cap = _Capture()
        log = FlightLogWriter(None, live=cap)
        _log_flight(log, frames, ticks, world)
        ctx, writer = _sdk_open(Path(path))
        chans = _sdk_channels(ctx, cap)
        for topic, data, t in cap.messages:
            chans[topic].log(data, log_time=t)
        n = len(cap.messages)
    print(json.dumps({"written": n}), flush=True)
    time.sleep(60)


def _killed(kind: str, tmp: Path, ticks: int) -> dict:
    path = tmp / f"killed-{kind}.mcap"
    proc = subprocess.Popen([sys.executable, __file__, "--child", kind, str(path), str(ticks)],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        time.sleep(0.5)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    info = json.loads(line) if line.strip() else {}
    return {**info, **_count(path)}


def _machine() -> dict:
    model = platform.processor() or "?"
    try:
        for row in Path("/proc/cpuinfo").read_text().splitlines():
            if row.startswith("model name"):
                model = row.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import importlib.metadata as md

    versions = {p: md.version(p) for p in ("mcap", "foxglove-sdk", "protobuf", "zstandard")}
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(), "versions": versions,
            "load_average_1m": round(os.getloadavg()[0], 2)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=300, help="ticks per run (300: half a minute's flight at 10 Hz)")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _child(args.child[0], args.child[1], int(args.child[2]))
        return 0

    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.sim.world import load_world

    world = load_world(REPO / "sim" / "worlds" / "paper_train.json")
    result = {"what": "flight log writer cost per 10 Hz flight tick (setpoint, depth, policy tick, pose, vehicle "
                      "state, ~5 MAVLink messages); best and median of repeats",
              "machine": _machine(), "ticks": args.ticks, "repeats": args.repeats, "sizes": {}}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for h, w in ((40, 50), (80, 100)):
            frames = _frames(64, h, w)
            no_return = float(np.mean([np.mean(f == np.float32(50.0)) for f in frames]))
            cap = _Capture()
            _log_flight(FlightLogWriter(None, live=cap), frames, args.ticks, world)
            null = _Capture(keep=False)
            cur_path, sdk_path, py_path = tmp / "current.mcap", tmp / "sdk.mcap", tmp / "mcap_py.mcap"

            def encode():
                _log_flight(FlightLogWriter(None, live=null), frames, args.ticks, world)

            def current():
                with FlightLogWriter(cur_path, chunk_size=CHUNK) as log:
                    _log_flight(log, frames, args.ticks, world)

            variants = {"encode": encode, "mcap_py_write": lambda: _write_mcap_py(py_path, cap),
                        "sdk_write": lambda: _write_sdk(sdk_path, cap), "current_total": current}
            row = {
                "messages_per_tick": round(len(cap.messages) / args.ticks, 2),
                "bytes_per_tick_uncompressed": round(sum(len(d) for _, d, _ in cap.messages) / args.ticks),
                "depth_no_return_fraction": round(no_return, 3),
                **_interleaved(variants, args.ticks, args.repeats),
            }
            row["sdk_total"] = {k: round(row["encode"][k] + row["sdk_write"][k], 1) for k in ("best_us", "median_us")}
            row["file_bytes"] = {"current": cur_path.stat().st_size, "mcap_py": py_path.stat().st_size,
                                 "sdk": sdk_path.stat().st_size}
            row["tick_budget_share_current"] = round(row["current_total"]["best_us"] / 1e5, 4)
            result["sizes"][f"{h}x{w}"] = row
            print(f"{h}x{w}: {json.dumps(row)}", flush=True)
        half = args.ticks // 2
        result["killed_after_ticks"] = half
        result["killed"] = {kind: _killed(kind, tmp, half) for kind in ("current", "sdk")}
        print(json.dumps(result["killed"]), flush=True)
    text = json.dumps(result, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

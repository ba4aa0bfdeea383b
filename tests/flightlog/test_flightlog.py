"""Flight logs: MCAP writer -> reader round trip, truncated (killed) logs, replay metrics, policy re-run, CLI."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

from dprl_flight.cli.replay import main as replay_main
from dprl_flight.flightlog.reader import FlightLogError, read_flight_log
from dprl_flight.flightlog.replay import flight_metrics, rerun_policy
from dprl_flight.flightlog.writer import FlightLogWriter
from dprl_flight.sim.world import World, save_world

REPO = Path(__file__).resolve().parents[2]
N_TICKS = 50
DT_NS = 100_000_000  # 0.1 s
T0_NS = 1_700_000_000_000_000_000  # a unix-epoch-sized start time
SPEED = 3.0  # m/s along +x


def make_world() -> World:
    return World(cylinders=[[9.0, 4.0, 2.5, 15.0], [25.0, -6.0, 1.0, 8.0]],
                 bounds=[[-85, 85], [-85, 85], [0.2, 15]], start=[0.0, 0.0, 5.0], goal=[40.0, 0.0, 5.0],
                 name="two-pillars")


def fake_act(depth_u8: np.ndarray, state: np.ndarray) -> np.ndarray:
    """A deterministic stand-in for the actor: float32 all the way, like the ONNX runtime."""
    feat = np.float32(depth_u8.astype(np.float32).mean() / np.float32(255.0))
    return np.tanh(state.reshape(-1)[:4].astype(np.float32) + feat).astype(np.float32)


class ReproducingPolicy:
    def act(self, depth_u8, state):
        return fake_act(depth_u8, state)


class PerturbedPolicy:
    def act(self, depth_u8, state):
        return fake_act(depth_u8, state) + np.float32(1e-3)


def tick_inputs(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(i)
    depth_m = rng.uniform(0.5, 50.0, (80, 100)).astype(np.float32)
    depth_u8 = rng.integers(0, 256, (1, 1, 80, 100), dtype=np.uint8)
    state = rng.uniform(-1, 1, (1, 8)).astype(np.float32)
    return depth_m, depth_u8, state


def write_flight(path: Path, world: World | None = None, chunk_size: int = 256 * 1024) -> dict:
    """A straight flight along +x at SPEED, one tick every 0.1 s; returns what was written."""
    world = make_world() if world is None else world
    written = {"depth_m": [], "depth_u8": [], "state": [], "action": []}
    meta = {"policy": {"name": "fake", "sha256": "00" * 32}, "config": {"dt": 0.1, "frame": "heading"},
            "software": {"dprl_flight": "0.1.0"}}
    with FlightLogWriter(path, metadata=meta, chunk_size=chunk_size) as log:
        log.obstacles(T0_NS, world)
        log.event(T0_NS, "arming", "armed", phase="TAKEOFF")
        log.event(T0_NS, "mode", "mode OFFBOARD", phase="TAKEOFF")
        for i in range(N_TICKS):
            t = T0_NS + i * DT_NS
            pos = [SPEED * i * 0.1, 0.0, 5.0]
            depth_m, depth_u8, state = tick_inputs(i)
            action = fake_act(depth_u8, state)
            log.depth(t, depth_m)
            log.pose(t, pos, 0.0)
            log.vehicle_state(t, {"position_enu": pos, "velocity_enu": [SPEED, 0.0, 0.0], "yaw": 0.0,
                                  "yaw_rate": 0.0, "mode": "OFFBOARD", "armed": True})
            log.policy_tick(t, depth_u8, state, action, extra={"i": i})
            source = "safety" if i in (20, 21) else "policy"
            log.setpoint(t, {"coordinate_frame": 8, "vx": float(action[0]), "vy": float(action[1]),
                             "vz": float(action[2]), "yaw_rate": float(action[3]), "type_mask": 1479, "source": source})
            log.mavlink(t, "out", "SET_POSITION_TARGET_LOCAL_NED", {"type_mask": 1479}, b"\xfd\x01\x02")
            log.mavlink(t, "in", "HEARTBEAT", {"base_mode": 157, "custom_mode": 6}, None)
            if i == 20:
                log.event(t, "safety", "brake: obstacle too close", verdict="brake", phase="FLY")
            for k, v in zip(written, (depth_m, depth_u8, state, action)):
                written[k].append(v)
        log.event(T0_NS + (N_TICKS - 1) * DT_NS, "end", "goal reached", reason="success")
        log.close()
        log.close()  # idempotent
    return written


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("flight") / "flight.mcap"
    written = write_flight(path)
    return path, written, read_flight_log(path)


def test_channels_and_schemas(flight):
    _, _, log = flight
    assert log.complete and log.truncation is None
    expected = {
        "/camera/depth": "foxglove.RawImage",
        "/tf": "foxglove.FrameTransform",
        "/pose": "foxglove.PoseInFrame",
        "/trajectory": "foxglove.PosesInFrame",
        "/world/obstacles": "foxglove.SceneUpdate",
    }
    for topic, schema in expected.items():
        assert log.schemas[topic] == schema, topic
        assert log.messages(topic), topic
    for topic in ("/vehicle/state", "/policy/tick", "/mavlink/setpoint", "/mavlink/in", "/mavlink/out", "/events"):
        assert log.messages(topic), topic
    assert len(log.messages("/camera/depth")) == N_TICKS
    assert len(log.messages("/tf")) == N_TICKS
    # at most one /trajectory per second of log time (4.9 s -> t = 0..4 s), plus the final one at close
    traj = log.messages("/trajectory")
    assert len(traj) == 6
    assert len(traj[-1][1]["poses"]) == N_TICKS
    tf = log.messages("/tf")[3][1]
    assert tf["parent_frame_id"] == "world" and tf["child_frame_id"] == "base_link"
    assert tf["timestamp"] == T0_NS + 3 * DT_NS and log.messages("/tf")[3][0] == T0_NS + 3 * DT_NS
    state = log.messages("/vehicle/state")[1][1]
    assert state["position_ned"] == pytest.approx([0.0, 0.3, -5.0])
    assert state["velocity_ned"] == pytest.approx([0.0, SPEED, 0.0])
    out = log.messages("/mavlink/out")[0][1]
    assert out["type"] == "SET_POSITION_TARGET_LOCAL_NED" and out["raw"] == "/QEC"
    assert "raw" not in log.messages("/mavlink/in")[0][1]  # no raw bytes: no key (the schema has no nulls)
    sp = log.messages("/mavlink/setpoint")[0][1]
    assert sp["coordinate_frame"] == 8 and "frame" not in sp
    # /events mirrored on /log for Foxglove's Log panel
    assert [m["name"] for _, m in log.messages("/log")] == [e["kind"] for e in log.events()]
    assert {m["name"]: m["level"] for _, m in log.messages("/log")}["safety"] == "WARNING"
    assert state["speed"] == pytest.approx(SPEED)


def test_vehicle_state_leaves_unknown_values_out(tmp_path):
    path = tmp_path / "state.mcap"
    with FlightLogWriter(path) as log:
        log.obstacles(T0_NS, make_world(), goal=[40.0, 0.0, 5.0])
        log.vehicle_state(T0_NS, {"position_enu": [float("nan")] * 3, "velocity_enu": [float("nan")] * 3,
                                  "yaw": float("nan"), "mode": "GUIDED", "armed": False, "time_boot_ms": None})
        log.vehicle_state(T0_NS + 1, {"position_enu": [10.0, 0.0, 5.0], "velocity_enu": [3.0, 4.0, 0.0],
                                      "yaw": 0.0, "time_boot_ms": 5})
        with pytest.raises(TypeError):
            log.vehicle_state(T0_NS + 2, {"time_boot_ms": 1.5})
    (_, first), (_, second) = read_flight_log(path).messages("/vehicle/state")
    assert first == {"mode": "GUIDED", "armed": False}
    assert second["speed"] == pytest.approx(5.0) and second["goal_distance"] == pytest.approx(30.0)
    assert second["time_boot_ms"] == 5


def test_depth_and_ticks_exact(flight):
    _, written, log = flight
    depth = log.messages("/camera/depth")
    for i in (0, 17, N_TICKS - 1):
        msg = depth[i][1]
        assert msg["encoding"] == "32FC1" and msg["step"] == 4 * 100 and msg["frame_id"] == "camera"
        assert msg["data"].dtype == np.float32
        np.testing.assert_array_equal(msg["data"], written["depth_m"][i])
    ticks = log.ticks()
    assert len(ticks) == N_TICKS
    for i, tick in enumerate(ticks):
        assert tick["depth_u8"].dtype == np.uint8 and tick["depth_u8"].shape == (1, 1, 80, 100)
        assert tick["state"].dtype == np.float32 and tick["state"].shape == (1, 8)
        assert tick["action"].dtype == np.float32 and tick["action"].shape == (4,)
        assert tick["depth_u8"].tobytes() == written["depth_u8"][i].tobytes()
        assert tick["state"].tobytes() == written["state"][i].tobytes()
        assert tick["action"].tobytes() == written["action"][i].tobytes()
        assert tick["extra"] == {"i": i}
    raw = log.messages("/policy/tick")[0][1]
    assert len(raw["state_values"]) == 8 and len(raw["action_values"]) == 4


def test_metadata_and_world(flight):
    _, _, log = flight
    assert log.metadata["policy"]["name"] == "fake"
    assert json.loads(log.metadata["config"]["dt"]) == 0.1  # non-strings are JSON-encoded
    assert log.metadata["software"] == {"dprl_flight": "0.1.0"}
    assert log.metadata["flightlog"]["world_frame"].startswith("world")
    assert log.world() == make_world()
    np.testing.assert_array_equal(log.goal(), [40.0, 0.0, 5.0])


def test_metrics_straight_line(flight):
    _, _, log = flight
    m = flight_metrics(log)
    length = SPEED * (N_TICKS - 1) * 0.1
    assert m["duration_s"] == pytest.approx((N_TICKS - 1) * 0.1)
    assert m["ticks"] == N_TICKS
    assert m["path_length_m"] == pytest.approx(length)
    assert m["mean_speed_mps"] == pytest.approx(SPEED)
    assert m["max_speed_mps"] == pytest.approx(SPEED)
    assert m["end_reason"] == "success"
    assert m["safety_interventions"] == 1 and m["safety_setpoints"] == 2
    # closest approach along y = 0, z = 5 to the pillar at (9, 4) r 2.5: 1.5 m; the other (25, -6) lies beyond 14.7 m
    assert m["min_obstacle_distance_m"] == pytest.approx(1.5)
    assert flight_metrics(log, make_world())["min_obstacle_distance_m"] == pytest.approx(1.5)
    poses = log.poses()
    assert poses.shape == (N_TICKS, 4)
    assert poses[-1, 1] == pytest.approx(length)


def test_rerun_policy(flight):
    _, _, log = flight
    same = rerun_policy(log, ReproducingPolicy())
    assert same["ticks"] == N_TICKS and same["identical"] and same["max_abs_diff"] == 0.0
    diff = rerun_policy(log, PerturbedPolicy())
    assert not diff["identical"] and diff["mismatched_ticks"] == N_TICKS
    assert diff["max_abs_diff"] == pytest.approx(1e-3, rel=1e-2)


def test_truncated_copies(flight, tmp_path):
    path, _, full = flight
    data = path.read_bytes()
    counts = []
    for frac in (0.02, 0.3, 0.55, 0.97):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        log = read_flight_log(cut)
        assert not log.complete and log.truncation
        ticks = log.ticks()
        for i, tick in enumerate(ticks):  # a prefix of the flight, bit-exact
            assert tick["extra"] == {"i": i}
            assert tick["action"].tobytes() == full.ticks()[i]["action"].tobytes()
        counts.append(len(ticks))
    assert counts == sorted(counts) and counts[-1] > 0


KILLED_WRITER = r"""
import sys, time
import numpy as np
from dprl_flight.flightlog.writer import FlightLogWriter
log = FlightLogWriter(sys.argv[1], metadata={"software": {"who": "killed"}}, chunk_size=64 * 1024)
rng = np.random.default_rng(0)
i = 0
while True:
    t = i * 100_000_000
    depth = rng.uniform(0.5, 50.0, (80, 100)).astype(np.float32)
    log.depth(t, depth)
    log.pose(t, [0.3 * i, 0.0, 5.0], 0.0)
    d8 = np.full((1, 1, 80, 100), i % 256, dtype=np.uint8)
    s = np.full((1, 8), i, dtype=np.float32)
    log.policy_tick(t, d8, s, np.full(4, -i, dtype=np.float32), extra={"i": i})
    i += 1
    time.sleep(0.002)
"""


def test_killed_writer(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            if path.exists() and path.stat().st_size > 4 * 64 * 1024:
                break
            if proc.poll() is not None:
                pytest.fail(f"the writer exited early: {proc.stderr.read().decode(errors='replace')}")
            time.sleep(0.02)
        else:
            pytest.fail("the killed-writer log never grew past 4 chunks in 20 s")
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stderr.close()
    size = path.stat().st_size
    log = read_flight_log(path)
    assert not log.complete
    assert log.metadata["software"] == {"who": "killed"}
    ticks = log.ticks()
    assert len(ticks) >= 3  # >= 4 chunks of ~48 KB per tick-triple on disk
    for i, tick in enumerate(ticks):
        assert tick["extra"] == {"i": i}
        assert tick["depth_u8"].tobytes() == np.full((1, 1, 80, 100), i % 256, dtype=np.uint8).tobytes()
        assert tick["state"].tobytes() == np.full((1, 8), i, dtype=np.float32).tobytes()
        assert tick["action"].tobytes() == np.full(4, -i, dtype=np.float32).tobytes()
    assert len(log.messages("/camera/depth")) >= len(ticks) - 1
    # only the chunk that was being written (and at most one more being flushed) is lost
    assert size - log.bytes_read < 3 * 64 * 1024
    m = flight_metrics(log)
    assert m["complete"] is False and m["ticks"] == len(ticks)


def test_garbage_and_missing(tmp_path):
    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(ValueError, match="garbage.mcap"):
        read_flight_log(bad)
    with pytest.raises(FlightLogError, match="not an MCAP"):
        read_flight_log(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(FlightLogError, match="empty.mcap"):
        read_flight_log(empty)
    with pytest.raises(FileNotFoundError, match="nope.mcap"):
        read_flight_log(tmp_path / "nope.mcap")


def test_cli(flight, tmp_path, capsys, monkeypatch):
    path, _, _ = flight
    world_file = save_world(make_world(), tmp_path / "world.json")
    out_json, out_png = tmp_path / "m.json", tmp_path / "top.png"
    assert replay_main([str(path), "--world", str(world_file), "--json", str(out_json), "--png", str(out_png)]) == 0
    text = capsys.readouterr().out
    assert "path length" in text and "14.70 m" in text and "success" in text and "complete" in text
    metrics = json.loads(out_json.read_text())["metrics"]
    assert metrics["ticks"] == N_TICKS and metrics["path_length_m"] == pytest.approx(14.7)
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # --policy through a stand-in runtime module (the real one loads actor.onnx)
    fake_module = types.ModuleType("dprl_flight.policy.runtime")

    class FakeRuntime(ReproducingPolicy):
        def __init__(self, path):
            self.path = path

    fake_module.PolicyRuntime = FakeRuntime
    monkeypatch.setitem(sys.modules, "dprl_flight.policy.runtime", fake_module)
    actor = tmp_path / "actor.onnx"
    actor.write_bytes(b"stand-in")
    assert replay_main([str(path), "--policy", str(actor)]) == 0
    assert "identical" in capsys.readouterr().out

    assert replay_main([str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dprl-replay: error:") and "missing.mcap" in err
    garbage = tmp_path / "g.mcap"
    garbage.write_bytes(b"\x00" * 100)
    assert replay_main([str(garbage)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


# ------------------------------------------------------------------ autopilot time (issue 15, part 1)

BOOT0_MS = 123_456  # the autopilot's time_boot_ms at the first pose


def bunched_host_times(n: int) -> list[int]:
    """Host log times of a bridge whose first tick stalled 0.3 s: the first poses arrive 1 ms apart, then 10 Hz."""
    return [T0_NS + max(300_000_000 + i * 1_000_000, i * DT_NS) for i in range(n)]


def write_autopilot_timed(path: Path, n: int = 40, repeat: tuple[int, ...] = ()) -> list[int]:
    """A vehicle moving at SPEED along +x, one LOCAL_POSITION_NED every 100 ms of autopilot time, logged at bunched
    host times; the poses in `repeat` are logged twice (the same autopilot time and position, a later host time)."""
    host = bunched_host_times(n)
    with FlightLogWriter(path) as log:
        for i in range(n):
            pos = [SPEED * 0.1 * i, 0.0, 5.0]
            boot = BOOT0_MS + 100 * i
            log.pose(host[i], pos, 0.0, time_boot_ms=boot)
            log.vehicle_state(host[i], {"position_enu": pos, "yaw": 0.0, "time_boot_ms": boot})
            if i in repeat:
                log.pose(host[i] + 500_000, pos, 0.0, time_boot_ms=boot)
    return host


def test_speeds_use_autopilot_time(tmp_path):
    path = tmp_path / "bunched.mcap"
    n = 40
    host = write_autopilot_timed(path, n)
    log = read_flight_log(path)
    poses = log.messages("/pose")
    assert [t for t, _ in poses] == host  # log time stays the host's (Foxglove plays by it)
    stamps = [m["timestamp"] for _, m in poses]
    assert np.all(np.diff(stamps) == 100_000_000)  # the message stamp follows the autopilot clock exactly
    assert stamps[0] == host[0]  # ... anchored on the log clock at the first pose
    assert [m["timestamp"] for _, m in log.messages("/tf")] == stamps
    assert log.messages("/vehicle/state")[5][1]["time_boot_ms"] == BOOT0_MS + 500
    m = flight_metrics(log)
    assert m["speed_clock"] == "autopilot"
    assert m["max_speed_mps"] == pytest.approx(SPEED, abs=0.1)
    assert m["mean_speed_mps"] == pytest.approx(SPEED, abs=0.1)
    assert m["duration_s"] == pytest.approx(0.1 * (n - 1))
    assert m["path_length_m"] == pytest.approx(SPEED * 0.1 * (n - 1))
    # what the log clock alone says: 0.3 m in 1 ms
    dt = np.diff(np.array(host)) * 1e-9
    assert (SPEED * 0.1 / dt).max() > 100


def test_repeated_and_reordered_poses(tmp_path):
    path = tmp_path / "repeated.mcap"
    write_autopilot_timed(path, 30, repeat=(0, 7, 8, 29))
    m = flight_metrics(read_flight_log(path))
    assert math.isfinite(m["max_speed_mps"]) and m["max_speed_mps"] == pytest.approx(SPEED, abs=0.1)
    assert m["path_length_m"] == pytest.approx(SPEED * 0.1 * 29)
    # a pose that arrives late (its autopilot time is older than the previous one's)
    late = tmp_path / "late.mcap"
    with FlightLogWriter(late) as log:
        order = [0, 1, 2, 4, 3, 5, 6]
        for k, i in enumerate(order):
            log.pose(T0_NS + k * DT_NS, [SPEED * 0.1 * i, 0.0, 5.0], 0.0, time_boot_ms=BOOT0_MS + 100 * i)
    m = flight_metrics(read_flight_log(late))
    assert m["max_speed_mps"] == pytest.approx(SPEED, abs=0.1)
    assert m["path_length_m"] == pytest.approx(SPEED * 0.6)


def test_old_log_without_autopilot_time(tmp_path):
    """Logs without time_boot_ms: speeds from log time, as before; a pose repeated at the same log time is no
    infinite speed."""
    path = tmp_path / "old.mcap"
    with FlightLogWriter(path) as log:
        for i in range(20):
            t = T0_NS + i * DT_NS
            log.pose(t, [SPEED * 0.1 * i, 0.0, 5.0], 0.0)
            if i == 10:
                log.pose(t, [SPEED * 0.1 * i + 0.05, 0.0, 5.0], 0.0)
    m = flight_metrics(read_flight_log(path))
    assert m["speed_clock"] == "log"
    assert math.isfinite(m["max_speed_mps"]) and m["max_speed_mps"] < 2 * SPEED
    assert m["duration_s"] == pytest.approx(1.9)


def test_autopilot_reboot_and_bad_time(tmp_path):
    path = tmp_path / "reboot.mcap"
    with FlightLogWriter(path) as log:
        for i in range(10):
            boot = BOOT0_MS + 100 * i if i < 5 else 50 + 100 * (i - 5)  # the autopilot rebooted after pose 4
            log.pose(T0_NS + i * DT_NS, [SPEED * 0.1 * i, 0.0, 5.0], 0.0, time_boot_ms=boot)
        with pytest.raises(TypeError):
            log.pose(T0_NS, [0, 0, 5], 0.0, time_boot_ms=1.5)
        with pytest.raises(ValueError):
            log.pose(T0_NS, [0, 0, 5], 0.0, time_boot_ms=-1)
    stamps = [m["timestamp"] for _, m in read_flight_log(path).messages("/pose")]
    assert np.all(np.diff(stamps) > 0)  # re-anchored on the log clock at the reboot
    m = flight_metrics(read_flight_log(path))
    assert m["max_speed_mps"] == pytest.approx(SPEED, abs=0.1)


# ------------------------------------------------------------------ a damaged chunk (issue 15, part 2)


def chunk_indexes(path: Path) -> list:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def chunk_topic_counts(path: Path, index) -> dict[str, int]:
    """Messages per topic in one chunk of an undamaged file."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.data_stream import ReadDataStream
    from mcap.stream_reader import breakup_chunk
    import io

    with open(path, "rb") as f:
        channels = make_reader(f).get_summary().channels
        f.seek(index.chunk_start_offset + 9)
        chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(index.chunk_length - 9))))
    counts: dict[str, int] = {}
    for rec in breakup_chunk(chunk):
        if isinstance(rec, Message):
            topic = channels[rec.channel_id].topic
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def damage(src: Path, dst: Path, offset: int, n: int = 16) -> None:
    data = bytearray(src.read_bytes())
    data[offset:offset + n] = bytes(n)
    dst.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def small_chunks(tmp_path_factory):
    path = tmp_path_factory.mktemp("chunks") / "small_chunks.mcap"
    write_flight(path, chunk_size=64 * 1024)
    return path, read_flight_log(path), chunk_indexes(path)


def where(offset: int, chunks) -> int:
    for k, c in enumerate(chunks):
        if c.chunk_start_offset <= offset < c.chunk_start_offset + c.chunk_length:
            return k
    raise AssertionError(f"byte {offset} is in no chunk")


@pytest.mark.parametrize("place", ["file middle", "chunk middle", "chunk start"])
def test_zeroed_bytes_in_a_complete_log(small_chunks, tmp_path, place):
    path, full, chunks = small_chunks
    assert len(chunks) >= 10
    size = path.stat().st_size
    if place == "file middle":
        offset = size // 2
    elif place == "chunk middle":
        c = chunks[3]
        offset = c.chunk_start_offset + c.chunk_length // 2
    else:
        offset = chunks[5].chunk_start_offset  # the chunk's opcode, length and part of its start time
    k = where(offset, chunks)
    bad = tmp_path / "zeroed.mcap"
    damage(path, bad, offset)
    log = read_flight_log(bad)
    assert log.complete and log.truncation is None  # the footer is intact: not a truncation
    assert log.chunks == len(chunks)
    assert len(log.corrupt) == 1
    at, what = log.corrupt[0]
    assert chunks[k].chunk_start_offset <= at < chunks[k].chunk_start_offset + chunks[k].chunk_length
    assert what
    lost = chunk_topic_counts(path, chunks[k]) if log.chunks_skipped else {}
    assert log.chunks_skipped in (0, 1)
    for topic, msgs in full.topics.items():
        assert len(log.messages(topic)) == len(msgs) - lost.get(topic, 0), topic
    # every message of the other chunks, as in the undamaged file
    kept = {t["extra"]["i"] for t in log.ticks()}
    for tick in full.ticks():
        if tick["extra"]["i"] in kept:
            assert tick["action"].tobytes() == log.ticks()[sorted(kept).index(tick["extra"]["i"])]["action"].tobytes()
    assert log.metadata == full.metadata
    if place != "chunk start":  # the data itself is damaged: that chunk, and only it, is lost
        assert log.chunks_skipped == 1 and sum(lost.values()) > 0


def test_damaged_and_truncated(small_chunks, tmp_path):
    """No footer and a bad chunk before the cut: the chunks after the bad one are read too."""
    path, full, chunks = small_chunks
    bad = tmp_path / "both.mcap"
    c = chunks[2]
    damage(path, bad, c.chunk_start_offset + c.chunk_length // 2)
    data = bad.read_bytes()
    cut = chunks[8].chunk_start_offset + chunks[8].chunk_length // 2
    bad.write_bytes(data[:cut])
    log = read_flight_log(bad)
    assert not log.complete and log.truncation
    assert len(log.corrupt) == 1 and c.chunk_start_offset <= log.corrupt[0][0] < c.chunk_start_offset + c.chunk_length
    assert log.chunks_skipped == 1
    lost = chunk_topic_counts(path, c)
    # the chunks 0-1 and 3-7 are all there: exactly the messages of chunks 0..7 minus chunk 2
    per_chunk = [chunk_topic_counts(path, chunks[j]) for j in range(8)]
    for topic in full.topics:
        want = sum(pc.get(topic, 0) for pc in per_chunk) - lost.get(topic, 0)
        assert len(log.messages(topic)) == want, topic
    assert chunks[7].chunk_start_offset + chunks[7].chunk_length <= log.bytes_read <= chunks[8].chunk_start_offset


def test_cli_reports_corruption(small_chunks, tmp_path, capsys):
    path, _, chunks = small_chunks
    bad = tmp_path / "zeroed.mcap"
    offset = path.stat().st_size // 2
    damage(path, bad, offset)
    out_json = tmp_path / "m.json"
    assert replay_main([str(bad), "--json", str(out_json)]) == 0
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    assert "TRUNCATED" not in captured.out
    lines = [line for line in captured.out.splitlines() if "CORRUPT" in line]
    assert len(lines) == 1
    import re

    m = re.search(r"CORRUPT at byte (\d+): .+ \(1 chunk of (\d+) skipped\)", lines[0])
    assert m, lines[0]
    k = where(offset, chunks)
    assert chunks[k].chunk_start_offset <= int(m.group(1)) < chunks[k].chunk_start_offset + chunks[k].chunk_length
    assert int(m.group(2)) == len(chunks)
    metrics = json.loads(out_json.read_text())["metrics"]
    assert metrics["complete"] is True and metrics["chunks_skipped"] == 1 and len(metrics["corrupt"]) == 1


def test_damaged_summary_and_damaged_header_in_a_cut_log(small_chunks, tmp_path):
    path, full, chunks = small_chunks
    # the summary section (chunk indexes) damaged: the footer is intact, the data is read record by record
    bad = tmp_path / "summary.mcap"
    damage(path, bad, path.stat().st_size - 100)
    log = read_flight_log(bad)
    assert log.complete and log.truncation is None and len(log.corrupt) == 1 and "summary" in log.corrupt[0][1]
    assert len(log.ticks()) == N_TICKS and log.metadata == full.metadata
    # a chunk's record header zeroed in a log without footer: the read finds the next chunk and goes on
    cut = tmp_path / "cut_header.mcap"
    damage(path, cut, chunks[3].chunk_start_offset)
    cut.write_bytes(cut.read_bytes()[:chunks[9].chunk_start_offset + 100])
    log = read_flight_log(cut)
    assert not log.complete and log.truncation and len(log.corrupt) == 1
    assert log.corrupt[0][0] == chunks[3].chunk_start_offset and log.bytes_skipped > 0
    per_chunk = [chunk_topic_counts(path, chunks[j]) for j in range(9) if j != 3]
    assert len(log.ticks()) == sum(pc.get("/policy/tick", 0) for pc in per_chunk)


def test_the_depth_image_for_viewers_is_the_frame_in_millimetres(tmp_path):
    """/camera/depth_mm: the /camera/depth frame as ROS 16UC1 (REP 118): rounded millimetres, 0 = no data (no return
    at max_range, not finite, <= 0), saturated at 65535; /camera/depth stays the float32 frame bit for bit."""
    from dprl_flight.config import CameraConfig

    rng = np.random.default_rng(7)
    frame = rng.uniform(0.3, 49.9, (80, 100)).astype(np.float32)
    frame[0, :10] = np.float32(50.0)  # no return: the renderer's max_range
    frame[1, :3] = (np.inf, np.nan, -np.inf)
    frame[2, :2] = (0.0, -1.0)
    frame[3, 0] = np.float32(0.0004)  # a real return rounds to 0 mm: kept as the nearest real depth, 1 mm
    frame[3, 1] = np.float32(0.0015)
    path = tmp_path / "depth.mcap"
    with FlightLogWriter(path) as log:
        log.depth(T0_NS, frame)  # before camera(): max_range unknown, 50 m is a depth like any other
        log.camera(T0_NS + 1, CameraConfig(max_range=50.0))
        log.depth(T0_NS + 2, frame)
    read = read_flight_log(path)
    (_, before), (_, after) = read.messages("/camera/depth_mm")
    raw = read.messages("/camera/depth")
    assert [m["data"].tobytes() for _, m in raw] == [frame.tobytes()] * 2
    finite_real = np.isfinite(frame) & (frame > 0)
    expected = np.where(finite_real, np.rint(np.where(finite_real, frame, 0).astype(np.float64) * 1000), 0)
    expected[3, 0] = 1
    for msg in (before, after):
        assert msg["encoding"] == "16UC1" and msg["step"] == 2 * 100 and msg["frame_id"] == "camera"
        assert (msg["width"], msg["height"]) == (100, 80) and msg["data"].dtype == np.uint16
    np.testing.assert_array_equal(before["data"], expected)
    assert before["data"][0, 0] == 50000 and after["data"][0, 0] == 0
    expected[0, :10] = 0
    np.testing.assert_array_equal(after["data"], expected)
    assert after["data"][3, 1] == 2 and after["data"][1, :3].tolist() == [0, 0, 0]


def test_the_drawn_trajectory_reaches_the_vehicle_at_every_pose(flight):
    """/trajectory (the path, <= 1 Hz) and /trajectory/recent (every pose: from the last /trajectory's end to the
    pose) drawn together are the whole path up to the newest pose, for at most one period of poses a message."""
    _, _, log = flight
    poses = log.messages("/pose")
    full = log.messages("/trajectory")
    recent = log.messages("/trajectory/recent")
    assert log.schemas["/trajectory/recent"] == "foxglove.PosesInFrame"
    assert [t for t, _ in recent] == [t for t, _ in poses]

    def xyz(msg_poses):
        return [tuple(p["position"][k] for k in "xyz") for p in msg_poses]

    *during, (_, at_close) = full  # the last one is close()'s: the whole path, stamped with the last pose's time
    assert xyz(at_close["poses"]) == [tuple(p["pose"]["position"][k] for k in "xyz") for _, p in poses]
    for i, ((t, pose), (_, tail)) in enumerate(zip(poses, recent)):
        last_full = [m for tf, m in during if tf <= t][-1]
        drawn = xyz(last_full["poses"]) + xyz(tail["poses"])[1:]
        assert xyz(tail["poses"])[0] == xyz(last_full["poses"])[-1]  # the two lines join
        assert drawn == [tuple(p["pose"]["position"][k] for k in "xyz") for _, p in poses[:i + 1]], i
        assert tail["frame_id"] == "world" and tail["timestamp"] == t
        assert len(tail["poses"]) <= round(1e9 / DT_NS) + 1


# ------------------------------------------------------------------------------ the other solid kinds (issue 35)


def make_mixed_world() -> World:
    """Every kind of docs/worlds.md, with numbers whose sums and yaws are not exact in binary: a pillar, a branch
    (raised cylinder), a wall turned 37.3 deg, a beam, a crown and two bushes (one 1 m beside the flight)."""
    return World(cylinders=[[9.0, 4.0, 2.5, 15.0], [12.0, -3.5, 0.15, 3.2]], cylinder_base=[0.0, 2.8],
                 boxes=[[20.0, -6.0, 0.3, 10.0, 37.3, 0.0, 3.0], [20.0, 0.1, 0.5, 2.0, -120.0, 2.5, 3.1]],
                 ellipsoids=[[12.0, 6.0, 5.0, 2.5, 2.5, 2.0], [30.0, -2.0, 0.7, 1.1, 0.9, 0.7],
                             [6.0, 1.5, 5.0, 0.5, 0.5, 0.5]],
                 bounds=[[-85, 85], [-85, 85], [0.2, 15]], start=[0.0, 0.0, 5.0], goal=[40.0, 0.0, 5.0],
                 name="yard")


@pytest.fixture(scope="module")
def mixed_flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("mixed") / "mixed.mcap"
    write_flight(path, make_mixed_world())
    return path, read_flight_log(path)


def test_a_mixed_world_round_trips_exactly(mixed_flight):
    _, log = mixed_flight
    world = log.world()
    assert world == make_mixed_world()
    np.testing.assert_array_equal(world.cylinder_base, [0.0, 2.8])


def test_the_scene_draws_boxes_as_cubes_ellipsoids_as_spheres_and_raised_cylinders_at_their_base(mixed_flight):
    _, log = mixed_flight
    (entity,) = [e for e in log.messages("/world/obstacles")[0][1]["entities"] if e["id"] == "obstacles"]
    w = make_mixed_world()
    cyl = entity["cylinders"]
    assert cyl[0]["pose"]["position"]["z"] == 7.5 and cyl[0]["size"]["z"] == 15.0  # on the ground, as always
    assert cyl[1]["pose"]["position"]["z"] == pytest.approx(3.0) and cyl[1]["size"]["z"] == pytest.approx(0.4)
    assert len(entity["cubes"]) == 2 and len(entity["spheres"]) == 3
    for cube, (x, y, sx, sy, yaw, z0, z1) in zip(entity["cubes"], w.boxes):
        p, q, size = cube["pose"]["position"], cube["pose"]["orientation"], cube["size"]
        assert (p["x"], p["y"]) == (x, y) and p["z"] == pytest.approx(0.5 * (z0 + z1))
        assert (size["x"], size["y"]) == (sx, sy) and size["z"] == pytest.approx(z1 - z0)
        assert q["x"] == q["y"] == 0.0
        assert q["z"] == pytest.approx(math.sin(math.radians(yaw) / 2)) and q["w"] == pytest.approx(
            math.cos(math.radians(yaw) / 2))
    for sphere, row in zip(entity["spheres"], w.ellipsoids):
        p, size = sphere["pose"]["position"], sphere["size"]
        assert [p["x"], p["y"], p["z"]] == list(row[:3])
        assert [size["x"], size["y"], size["z"]] == list(2.0 * row[3:])


def test_a_mixed_world_from_the_primitives_alone(tmp_path):
    """A log without the "solids" metadata (a foreign or edited one): the World from the cubes, spheres and
    cylinders, to rounding."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    path = tmp_path / "mixed.mcap"
    write_flight(path, make_mixed_world())
    log = read_flight_log(path)
    t, scene = log.messages("/world/obstacles")[0]
    entity = next(e for e in scene["entities"] if e["id"] == "obstacles")
    entity["metadata"] = [kv for kv in entity["metadata"] if kv["key"] != "solids"]
    got, want = log.world(), make_mixed_world()
    np.testing.assert_allclose(got.cylinders, want.cylinders, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.cylinder_base, want.cylinder_base, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.boxes, want.boxes, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got.ellipsoids, want.ellipsoids)  # centre and 2 r: exact
    # solids metadata with other counts than the primitives is not used
    entity["metadata"].append({"key": "solids", "value": json.dumps({"cylinders": [], "boxes": [], "ellipsoids": []})})
    np.testing.assert_allclose(log.world().boxes, want.boxes, rtol=0, atol=1e-9)
    assert SceneUpdate  # the schema the scene was written in


def test_a_cylinder_world_scene_is_as_before(flight):
    _, _, log = flight
    (entity,) = [e for e in log.messages("/world/obstacles")[0][1]["entities"] if e["id"] == "obstacles"]
    assert entity["cubes"] == [] and entity["spheres"] == []
    assert [kv["key"] for kv in entity["metadata"]] == ["name", "bounds", "start", "goal", "world_goal"]
    assert [(c["pose"]["position"]["z"], c["size"]["z"]) for c in entity["cylinders"]] == [(7.5, 15.0), (4.0, 8.0)]
    world = log.world()
    assert not world.has_extra_solids and world.boxes.shape == (0, 7) and world.ellipsoids.shape == (0, 6)


def test_metrics_of_a_mixed_world_flight_name_the_closest_solid(mixed_flight):
    _, log = mixed_flight
    m = flight_metrics(log)
    pts = log.poses()[:, 1:]
    d, idx = make_mixed_world().nearest_obstacle(pts)
    assert m["min_obstacle_distance_m"] == pytest.approx(float(d.min()))
    assert m["closest_obstacle"] == int(idx[np.argmin(d)])
    assert m["closest_obstacle_name"] == make_mixed_world().solid_name(m["closest_obstacle"])
    # the bush 1 m beside the line y = 0, z = 5, nearer than the pillar (1.5 m)
    assert m["closest_obstacle_name"] == "ellipsoids[2]" and m["min_obstacle_distance_m"] == pytest.approx(1.0)

"""The live view (dprl-fly --live, dprl-sitl --live): Foxglove WebSocket clients on loopback during real SITL flights.

dprl-sitl and dprl-fly run as subprocesses (the fixtures of tests/fly/conftest.py: loopback UDP, each stopped by its
pid at the end, each with its own time bound); the clients are tests/flightlog/foxglove_client.py (the `websockets`
package, bounded waits). Servers listen on port 0 (a free port) and the test reads the URL each process prints.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from dprl_flight.flightlog.live import LiveServer, LiveServerError, parse_live_address
from tests.fly.conftest import ROOT, WORLD, FlyProcess, _start_sitl, actor_onnx, free_udp_port  # noqa: F401

from .foxglove_client import FoxgloveClient

GOAL_NEU = ("16", "0", "5")  # north of the start, clear of the obstacles
URL = re.compile(r"Foxglove: Open connection -> (ws://127\.0\.0\.1:(\d+))")
PERIOD_S = 0.1  # fly.rate_hz = 10


def _url(proc_output, timeout: float = 30.0) -> tuple[str, int]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = URL.search(proc_output())
        if m:
            return m.group(1), int(m.group(2))
        time.sleep(0.05)
    raise AssertionError(f"no Foxglove URL printed:\n{proc_output()[-3000:]}")


def _mcap(path) -> tuple[dict[str, tuple[str, str, str]], list[tuple[str, int, bytes]]]:
    """{topic: (schema name, schema encoding, message encoding)} and every (topic, log time, bytes)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding,
                              c.message_encoding) for c in summary.channels.values()}
        messages = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()]
    return channels, messages


def _refused(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(2)
        try:
            s.connect(("127.0.0.1", port))
        except ConnectionRefusedError:
            return True
    return False


def _fly_args(sitl, actor, *extra) -> list[str]:
    return ["--mavlink", sitl.mavlink, "--policy", str(actor), "--goal", *GOAL_NEU, "--world", str(WORLD), *extra]


def test_parse_live_address_loopback_default_and_errors():
    assert parse_live_address("8765") == ("127.0.0.1", 8765)
    assert parse_live_address(0) == ("127.0.0.1", 0)
    assert parse_live_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_live_address("[::1]:8765") == ("::1", 8765)
    for bad in ("host.example:80", "127.0.0.1:70000", "127.0.0.1:x", ":80", "[::1]8765"):
        with pytest.raises(LiveServerError):
            parse_live_address(bad)


def test_live_flight_viewers_get_the_log_channels_and_a_stuck_one_costs_no_ticks(tmp_path, actor_onnx):
    """One flight, dprl-sitl and dprl-fly both --live, --log as well: (a) a reading viewer that connects after the
    flight started gets depth, pose, tf and events with the log's topics, schemas and bytes, and the obstacles
    (latched); (b) a viewer that subscribes and never reads costs no ticks; (c) both servers stop with their
    process (the port refuses connections and can be bound again); (e) the SITL's server shows its vehicle."""
    sitl = _start_sitl(tmp_path, "ardupilot", 2.0, 60.0, WORLD, ("--live", "127.0.0.1:0"))
    fly = reader = stuck = vehicle_view = None
    try:
        vehicle_view = FoxgloveClient(_url(sitl.output)[0])
        log_path = tmp_path / "flight.mcap"
        fly = FlyProcess(tmp_path, _fly_args(sitl, actor_onnx, "--log", log_path, "--live", "127.0.0.1:0",
                                             "--no-align", "--max-time", "5", "--takeoff-alt", "2",
                                             "--setup-timeout", "30"))
        url, port = _url(fly.output)
        reader = FoxgloveClient(url)
        stuck = FoxgloveClient(url, read=False, stall_after=lambda topics: "/camera/depth" in topics)
        # latched: the obstacles were sent before either viewer connected
        assert reader.wait_for(lambda c: c.received("/world/obstacles"), 15), reader.counts()
        rc = fly.wait(timeout=90)
        ctx = f"{fly.output()[-3000:]}\n--- sitl ---\n{sitl.output()[-2000:]}"
        assert rc == 0, ctx
        assert stuck.stalled, "the stuck viewer never saw /camera/depth advertised"

        # (c) the server stopped with the flight
        assert reader.wait_for(lambda c: c.closed_by_server, 10), "the server did not close the viewer's connection"
        assert _refused(port)
        LiveServer(f"127.0.0.1:{port}").stop()  # the port can be served again

        # (a) the same topics, schema names and encodings as the log, and the very bytes it recorded
        log_channels, log_messages = _mcap(log_path)
        live = {t: (c["schemaName"], c["schemaEncoding"], c["encoding"]) for t, c in reader.topics().items()}
        assert live == log_channels
        counts = reader.counts()
        for topic in ("/camera/depth", "/pose", "/tf", "/events", "/world/obstacles", "/vehicle/state",
                      "/policy/tick", "/mavlink/setpoint"):
            assert counts.get(topic, 0) > 0, (topic, counts, reader.statuses)
        recorded = {(t, lt): data for t, lt, data in log_messages}
        for m in reader.messages:
            assert recorded.get((m.topic, m.log_time)) == m.data, (m.topic, m.log_time)
        img = RawImage.FromString(reader.received("/camera/depth")[-1].data)
        assert (img.encoding, img.frame_id, img.step) == ("32FC1", "camera", 4 * img.width)
        assert PoseInFrame.FromString(reader.received("/pose")[-1].data).frame_id == "world"
        (obstacles,) = reader.received("/world/obstacles")  # once, to this viewer only
        scene = SceneUpdate.FromString(obstacles.data)
        assert scene.entities and scene.entities[0].timestamp.ToNanoseconds() == obstacles.log_time > 0
        kinds = {json.loads(m.data)["kind"] for m in reader.received("/events")}
        assert {"phase", "end"} <= kinds, kinds

        # (b) ticks on time although a viewer never read: /policy/tick log times, the flight's 10 Hz period
        ticks = np.array(sorted(lt for t, lt, _ in log_messages if t == "/policy/tick"), dtype=np.int64)
        intervals = np.diff(ticks) / 1e9
        assert len(intervals) >= 30, len(intervals)
        p95 = float(np.percentile(intervals, 95))
        assert p95 < 1.5 * PERIOD_S, f"95th percentile tick interval {p95 * 1e3:.0f} ms"
        assert sum(stuck.counts().values()) < sum(counts.values()) / 2, (stuck.counts(), counts)

        # (e) the SITL vehicle's own view: its pose, its state changes as the bridge flew it, the world
        v_counts = vehicle_view.counts()
        for topic in ("/pose", "/tf", "/vehicle/state", "/events", "/world/obstacles", "/trajectory"):
            assert v_counts.get(topic, 0) > 0, (topic, v_counts, vehicle_view.statuses)
        events = [json.loads(m.data) for m in vehicle_view.received("/events")]
        texts = [e["text"] for e in events]
        assert "armed" in texts and "mode GUIDED" in texts and "disarmed" in texts, texts
        heights = [PoseInFrame.FromString(m.data).pose.position.z for m in vehicle_view.received("/pose")]
        assert max(heights) > 1.5, max(heights)  # it saw the take-off to 2 m
    finally:
        for client in (reader, stuck, vehicle_view):
            if client is not None:
                client.close()
        if fly is not None:
            fly.stop()
        sitl.stop()


def test_taken_port_is_a_usage_error_before_anything_arms(tmp_path, actor_onnx):
    """(d) dprl-fly --live on a taken port: exit 2, one line naming the address, no log file, the vehicle never
    armed; a bad address likewise. dprl-sitl --live on a taken port: exit 2, one line."""
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    sitl = _start_sitl(tmp_path, "ardupilot", 2.0, 60.0, WORLD, ())
    try:
        log_path = tmp_path / "never.mcap"
        base = [sys.executable, "-m", "dprl_flight.cli.fly", *_fly_args(sitl, actor_onnx, "--log", log_path)]
        r = subprocess.run([*base, "--live", str(port)], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stdout + r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("dprl-fly: error: ") and f"127.0.0.1:{port}" in lines[0], lines
        assert not log_path.exists()
        r = subprocess.run([*base, "--live", "nohost:80"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "nohost" in r.stderr, r.stderr
        assert not log_path.exists()
        time.sleep(0.5)
        out = sitl.output()
        assert "armed False -> True" not in out and "GUIDED" not in out, out[-2000:]

        r = subprocess.run([sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
                            "--live", f"127.0.0.1:{port}", "--max-time", "5"], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2, r.stdout + r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("dprl-sitl: error: ") and f"127.0.0.1:{port}" in lines[0], lines
    finally:
        sitl.stop()
        taken.close()


def test_sitl_live_serves_the_vehicle_and_stops_with_it(tmp_path):
    """(e) dprl-sitl --live on the ground: pose and tf at ~20 Hz of simulated time, the world latched (stamped at
    the start, not at 0), the EKF becoming ready as an event; SIGTERM ends the server with the vehicle."""
    sitl = _start_sitl(tmp_path, "px4", 2.0, 30.0, WORLD, ("--live", "127.0.0.1:0", "--ekf-delay", "4"))
    view = None
    try:
        url, port = _url(sitl.output)
        time.sleep(0.3)  # connect after the obstacles were published
        view = FoxgloveClient(url)
        assert view.wait_for(lambda c: len(c.received("/pose")) >= 20 and c.received("/events"), 15), view.counts()
        (obstacles,) = view.received("/world/obstacles")
        assert obstacles.log_time > 1e18  # the host's clock (after 2001), not 0
        assert len(SceneUpdate.FromString(obstacles.data).entities[0].cylinders) > 0
        events = [json.loads(m.data) for m in view.received("/events")]
        assert any(e["kind"] == "state" and e.get("field") == "ekf_ready" for e in events), events
        poses = view.received("/pose")
        pose_rate = (len(poses) - 1) / ((poses[-1].log_time - poses[0].log_time) / 1e9)
        assert 20 < pose_rate < 60, pose_rate  # 20 Hz of simulated time at --speedup 2: ~40 per wall second
        state = json.loads(view.received("/vehicle/state")[-1].data)
        assert state["mode"] and state["armed"] is False and state["landed"] is True
        sitl.proc.send_signal(signal.SIGTERM)
        assert sitl.proc.wait(timeout=15) == 0
        assert view.wait_for(lambda c: c.closed_by_server, 10)
        assert _refused(port)
    finally:
        if view is not None:
            view.close()
        sitl.stop()

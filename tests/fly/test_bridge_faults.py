"""dprl-fly against bad inputs that arrive over real sockets: a NaN in the autopilot's own telemetry, depth frames
stamped in the future, goals and flight configs that must be refused before anything connects.

Every flight is a dprl-sitl and a dprl-fly subprocess on 127.0.0.1 (through the test's UDP proxy where the telemetry
is tampered with), each stopped by its pid at the end (conftest's factories).
"""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil

from dprl_flight.cli.fly import main as fly_main
from dprl_flight.flightlog.reader import read_flight_log
from dprl_flight.fly.depth import UDP_HEADER, UDP_MAGIC
from dprl_flight.policy.runtime import PolicyRuntime

from .conftest import WORLD, free_udp_port

MAV = mavutil.mavlink


def _fly_args(mavlink, policy, world, log, *extra):
    return ["--mavlink", mavlink, "--policy", policy, "--goal", "16", "0", "5", "--world", world, "--log", log,
            "--takeoff-alt", "2", "--setup-timeout", "30", *extra]


def test_the_autopilots_own_bad_reports_brake_and_the_flight_goes_on(
        sitl_factory, udp_proxy, fly_factory, actor_onnx, empty_world, tmp_path):
    """The proxy rewrites the autopilot's LOCAL_POSITION_NED in three windows of one flight, each a case seen:
    a NaN velocity (dprl-fly exited 1 with a traceback and left the vehicle armed at 4.9 m), a 50 m jump and back
    (fed to the policy; a 116 m path for a vehicle that moved under 1 m) and 3 m under the ground for 1.5 s (no
    verdict). Now each brakes under its own verdict, and the flight ends under control (max time, landed)."""
    sitl = sitl_factory("ardupilot", speedup=2.0, max_time=90.0, world=empty_world)
    proxy = udp_proxy(sitl.port)
    parser = MAV.MAVLink(None)
    parser.robust_parsing = True
    window = {}
    # seconds after window["from"]: (start, end, what the report becomes)
    cases = [(0.0, 1.0, "nan velocity"), (1.6, 1.8, "jump"), (2.6, 4.1, "underground")]

    def rewrite(msg, case):
        x, z, vx = msg.x, msg.z, msg.vx
        if case == "nan velocity":
            vx = float("nan")
        elif case == "jump":
            x += 50.0
        else:
            z = 3.0  # NED: 3 m under the local origin, the take-off point
        enc = MAV.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
        return enc.local_position_ned_encode(msg.time_boot_ms, x, msg.y, z, vx, msg.vy, msg.vz).pack(enc)

    def to_bridge(data):
        t = time.monotonic() - window["from"] if "from" in window else -1.0
        case = next((what for a, b, what in cases if a <= t < b), None)
        if case is None:
            return [data]
        out = []
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() != "LOCAL_POSITION_NED":
                out.append(bytes(msg.get_msgbuf()))
                continue
            window[case] = window.get(case, 0) + 1
            out.append(rewrite(msg, case))
        return out

    proxy.to_bridge = to_bridge
    log_path = tmp_path / "bad-reports.mcap"
    fly = fly_factory(_fly_args(proxy.mavlink, actor_onnx, empty_world, log_path, "--max-time", "6", "--no-align"))
    assert fly.wait_for("-> FLY", 60), fly.output() + sitl.output()[-2000:]
    window["from"] = time.monotonic() + 0.5
    rc = fly.wait(60)
    out = fly.output()
    assert window.get("nan velocity", 0) >= 10 and window.get("jump", 0) >= 2 and window.get("underground", 0) >= 15, \
        (window, out)
    assert rc == 0, out + sitl.output()[-2000:]
    assert "Traceback" not in out and "velocity not finite" in out
    log = read_flight_log(log_path)
    brakes = [e for e in log.events("safety") if "velocity not finite" in e["text"]]
    assert len(brakes) >= 5, len(brakes)
    jumps = [e for e in log.events("safety") if e.get("verdict") == "jump"]
    assert jumps and "position jump: 50" in jumps[0]["text"], jumps
    below = [e for e in log.events("safety") if e.get("verdict") == "below_ground"]
    assert len(below) == 1 and "-3.00 m is below the take-off point" in below[0]["text"], below
    assert not log.events("ground")  # a report under the ground is no ground contact
    # the jump is in /vehicle/state (marked) but not in /pose: the replay's path has no 100 m detour
    from dprl_flight.flightlog.replay import flight_metrics

    assert flight_metrics(log)["path_length_m"] < 30.0
    assert any(not s["plausible"] for _, s in log.messages("/vehicle/state"))
    assert any(e["kind"] == "landing" and "landed" in e["text"] for e in log.events())


def _depth_datagram(h: int, w: int, stamp_ns: int, metres: float = 20.0) -> bytes:
    return UDP_HEADER.pack(UDP_MAGIC, h, w, 1, stamp_ns) + np.full((h, w), metres, np.float32).tobytes()


def test_a_depth_frame_stamped_in_the_future_is_rejected_counted_and_brakes(sitl, fly_factory, actor_onnx, tmp_path):
    """Observed: one UDP depth frame stamped now + 3600 s drove the policy for 7.6 s with no brake. Now such frames
    are rejected (counted in the status line and the log) and the flight brakes for want of depth."""
    h, w = PolicyRuntime(actor_onnx).cfg.camera.height, PolicyRuntime(actor_onnx).cfg.camera.width
    depth_port = free_udp_port()
    log_path = tmp_path / "future.mcap"
    fly = fly_factory(_fly_args(sitl.mavlink, actor_onnx, WORLD, log_path, "--max-time", "3", "--no-align",
                                "--depth", f"udp:127.0.0.1:{depth_port}"))
    stop = threading.Event()

    def camera():  # a camera whose clock is an hour ahead, at 10 Hz
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.is_set():
                s.sendto(_depth_datagram(h, w, time.monotonic_ns() + 3600 * 10**9), ("127.0.0.1", depth_port))
                time.sleep(0.1)

    t = threading.Thread(target=camera, daemon=True)
    t.start()
    try:
        rc = fly.wait(90)
    finally:
        stop.set()
        t.join(timeout=5)
    out = fly.output()
    assert rc == 0, out + sitl.output()[-2000:]
    assert "future stamp" in out and "datagrams rejected" in out, out
    log = read_flight_log(log_path)
    assert not log.ticks()  # the policy never ran on such a frame
    brakes = [e for e in log.events("safety") if e.get("verdict") == "brake"]
    assert brakes and all("depth is inf s old" in e["text"] for e in brakes), brakes[:3]
    assert any("future stamp" in e["text"] for e in log.events("input"))


def test_depth_age_counts_from_arrival_and_a_small_clock_lead_is_tolerated():
    """The receiver's side alone, on a real socket: a frame 30 ms ahead is accepted (inside the 50 ms tolerance) and
    ages from its arrival; one 200 ms ahead is rejected; a frame of the wrong size is rejected by name."""
    from dprl_flight.fly.depth import UdpDepth

    port = free_udp_port()
    cam = UdpDepth("127.0.0.1", port, 4, 5, future_tolerance=0.05)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(_depth_datagram(4, 5, time.monotonic_ns() + 30_000_000), ("127.0.0.1", port))
            frame, end = None, time.monotonic() + 2.0
            while frame is None and time.monotonic() < end:  # read it at once: its arrival is when it is read
                frame = cam.latest(None)
            assert frame is not None and frame.t > frame.t_arrival  # stamped ahead, aged from its arrival
            assert min(frame.t, frame.t_arrival) == frame.t_arrival
            s.sendto(_depth_datagram(4, 5, time.monotonic_ns() + 200_000_000), ("127.0.0.1", port))
            s.sendto(_depth_datagram(3, 5, time.monotonic_ns()), ("127.0.0.1", port))
            s.sendto(b"DPTH" + struct.pack("<I", 4), ("127.0.0.1", port))
            time.sleep(0.05)
            assert cam.latest(None) is frame  # the good frame stays the newest
        assert cam.rejected == {"future stamp": 1, "wrong size": 1, "short": 1}
        assert cam.stats_line() == "depth: 3 datagrams rejected (future stamp 1, short 1, wrong size 1)"
    finally:
        cam.close()


@pytest.mark.parametrize("goal, words", [
    (("nan", "nan", "nan"), "not three finite numbers"),
    (("500", "0", "50"), "outside the geofence"),
    (("10", "0", "0.3"), "below the minimum goal height"),
    (("20", "0", "5"), "inside obstacle 26"),
])
def test_a_bad_goal_is_refused_before_anything_connects(actor_onnx, capsys, goal, words):
    """Observed: --goal nan nan nan armed, took off and died with a traceback; --goal 500 0 50 (outside the geofence)
    armed and flew. Now both are usage errors before the link opens (dprl-fly's main, in-process)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as autopilot:
        autopilot.bind(("127.0.0.1", 0))
        autopilot.settimeout(0.3)
        port = autopilot.getsockname()[1]
        rc = fly_main(["--mavlink", f"udpout:127.0.0.1:{port}", "--policy", str(actor_onnx), "--goal", *goal,
                       "--world", str(WORLD)])
        with pytest.raises(socket.timeout):
            autopilot.recv(65535)  # not one byte reached the autopilot: nothing can have armed
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("dprl-fly: error: --goal ") and words in err[0], err


@pytest.mark.parametrize("override, words", [
    ("fly.heartbeat_timeout=-1", "fly.heartbeat_timeout: must be positive"),
    ("fly.nonsense=1", "unknown key fly.nonsense"),
    ("fly.geofence=[1, 2]", "fly.geofence"),
])
def test_a_bad_fly_config_is_a_usage_error(actor_onnx, capsys, override, words):
    rc = fly_main(["--mavlink", f"udpout:127.0.0.1:{free_udp_port()}", "--policy", str(actor_onnx), "--goal", "16",
                   "0", "5", "--world", str(WORLD), "--set", override])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0], err

"""dprl-sitl: the SITL vehicle's MAVLink behaviour, seen through pymavlink as a GCS / the bridge would see it.

Integration tests start `python -m dprl_flight.cli.sitl` on a loopback UDP port (udpin) and talk to it with a plain
pymavlink udpout connection; each is bounded (--max-time, per-wait timeouts) and stops its process by pid. A few unit
tests drive SitlVehicle in-process without a link (deterministic simulated time).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from dprl_flight import frames
from dprl_flight.config import Config
from dprl_flight import sitl
from dprl_flight.sitl import PX4Rules, SitlVehicle

ROOT = Path(__file__).resolve().parents[2]
ACCEPTED, TEMP_REJECTED, FAILED = 0, 1, 4


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Sitl:
    """A dprl-sitl subprocess and a pymavlink GCS connected to it."""

    def __init__(self, tmp_path: Path, *args: str, speedup: float = 1.0):
        self.port = free_udp_port()
        self.speedup = speedup
        self.log_path = tmp_path / f"sitl-{self.port}.log"
        self.args = ["--mavlink", f"udpin:127.0.0.1:{self.port}", "--max-time", "40", "--speedup", str(speedup),
                     *args]
        self.proc: subprocess.Popen | None = None
        self.gcs = None
        self.lock = threading.Lock()
        self.latest: dict[str, object] = {}
        self.first: dict[str, object] = {}
        self.texts: list = []
        self.acks: list = []

    # lifecycle
    def __enter__(self) -> "Sitl":
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.sitl", *self.args], cwd=ROOT,
                                     stdout=self._log, stderr=subprocess.STDOUT)
        try:
            self.gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}", source_system=255,
                                                  source_component=190)
            deadline = time.monotonic() + 20
            while "HEARTBEAT" not in self.latest:
                assert time.monotonic() < deadline, f"no HEARTBEAT from the SITL:\n{self.output()}"
                assert self.proc.poll() is None, f"the SITL exited early:\n{self.output()}"
                self.send(lambda m: m.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                                     mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
                self.pump(0.2)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.returncode = None
        try:
            if self.gcs is not None:
                self.gcs.close()
        finally:
            if self.proc is not None:
                if self.proc.poll() is None:
                    os.kill(self.proc.pid, signal.SIGTERM)
                try:
                    self.returncode = self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.kill(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(timeout=5)
            self._log.close()

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    # GCS side
    def send(self, fn) -> None:
        with self.lock:
            fn(self.gcs.mav)

    def pump(self, seconds: float) -> None:
        """Receive for `seconds` (wall), remembering the latest / first message of each type, texts and acks."""
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            msg = self.gcs.recv_match(blocking=True, timeout=min(left, 0.05))
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            kind = msg.get_type()
            self.latest[kind] = msg
            self.first.setdefault(kind, msg)
            if kind == "STATUSTEXT":
                self.texts.append(msg)
            elif kind == "COMMAND_ACK":
                self.acks.append(msg)

    def wait(self, pred, timeout: float, what: str = "condition"):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            value = pred()
            if value:
                return value
            self.pump(0.05)
        value = pred()
        assert value, f"timed out waiting for {what}; latest {self._summary()}\n{self.output()[-3000:]}"
        return value

    def _summary(self) -> str:
        lp, hb = self.latest.get("LOCAL_POSITION_NED"), self.latest.get("HEARTBEAT")
        return f"HEARTBEAT {hb} LOCAL_POSITION_NED {lp}"

    def ack(self, command: int, send, timeout: float = 5.0) -> int:
        self.acks = [a for a in self.acks if a.command != command]
        self.send(send)
        msg = self.wait(lambda: next((a for a in self.acks if a.command == command), None), timeout,
                        f"COMMAND_ACK {command}")
        return msg.result

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        return self.ack(command, lambda m: m.command_long_send(1, 1, command, 0, *p))

    def set_mode(self, name: str) -> int:
        """pymavlink's own set_mode (COMMAND_LONG DO_SET_MODE for both dialects)."""
        return self.ack(176, lambda m: self.gcs.set_mode(name))

    def text(self, prefix: str):
        return next((t for t in self.texts if t.text.startswith(prefix)), None)

    def lp(self):
        return self.latest.get("LOCAL_POSITION_NED")

    def fresh_lp(self):
        """The next LOCAL_POSITION_NED after now."""
        self.latest.pop("LOCAL_POSITION_NED", None)
        return self.wait(self.lp, 3, "LOCAL_POSITION_NED")

    def sim_pump(self, sim_seconds: float) -> None:
        self.pump(sim_seconds / self.speedup)

    def velocity_setpoint(self, frame: int, vx=0.0, vy=0.0, vz=0.0, yaw_rate=0.0, mask: int = 1479):
        self.send(lambda m: m.set_position_target_local_ned_send(0, 1, 1, frame, mask, 0, 0, 0, vx, vy, vz,
                                                                 0, 0, 0, 0, yaw_rate))

    def stream_for(self, sim_seconds: float, sim_hz: float, **setpoint) -> None:
        """Send velocity setpoints at `sim_hz` (simulated) for `sim_seconds` (simulated), receiving meanwhile."""
        end = time.monotonic() + sim_seconds / self.speedup
        period = 1.0 / (sim_hz * self.speedup)
        while time.monotonic() < end:
            self.velocity_setpoint(**setpoint)
            self.pump(period)

    def takeoff_guided(self, altitude: float) -> None:
        self.wait(self.lp, 10, "LOCAL_POSITION_NED (EKF ready)")
        assert self.set_mode("GUIDED") == ACCEPTED
        assert self.command(400, 1) == ACCEPTED
        assert self.command(22, 0, 0, 0, 0, 0, 0, altitude) == ACCEPTED
        self.wait(lambda: self.lp() and self.lp().z < -(altitude - 0.1), 4 + 2 * altitude / self.speedup,
                  f"takeoff to {altitude} m")
        self.sim_pump(1.0)


class Streamer(threading.Thread):
    """A background setpoint stream (wall-clock rate), as a bridge's control loop would send it."""

    def __init__(self, s: Sitl, hz: float, **setpoint):
        super().__init__(daemon=True)
        self.s, self.period, self.setpoint = s, 1.0 / hz, setpoint
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            self.s.velocity_setpoint(**self.setpoint)
            self.halt.wait(self.period)

    def stop(self) -> None:
        self.halt.set()
        self.join(timeout=2)


def _request_streams(s: Sitl, hz: int = 20) -> None:
    s.send(lambda m: m.request_data_stream_send(1, 1, 0, hz, 1))  # MAV_DATA_STREAM_ALL


# ----------------------------------------------------------------------------------------------- ArduPilot


def test_ardupilot_heartbeat_streams_ekf_gate_and_arming(tmp_path):
    with Sitl(tmp_path, "--ekf-delay", "3") as s:
        hb = s.latest["HEARTBEAT"]
        assert (hb.type, hb.autopilot) == (mavutil.mavlink.MAV_TYPE_QUADROTOR,
                                           mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert hb.custom_mode == 0 and s.gcs.flightmode == "STABILIZE" and not s.gcs.motors_armed()
        assert hb.system_status == mavutil.mavlink.MAV_STATE_STANDBY
        s.pump(0.6)
        assert "ATTITUDE" not in s.latest and "LOCAL_POSITION_NED" not in s.latest  # off until requested
        assert s.command(511, 30, 50_000) == ACCEPTED  # SET_MESSAGE_INTERVAL ATTITUDE 20 Hz
        assert s.command(511, 32, 50_000) == ACCEPTED  # LOCAL_POSITION_NED 20 Hz
        assert s.command(511, 9999, 50_000) == FAILED
        s.wait(lambda: s.latest.get("ATTITUDE"), 3, "ATTITUDE")
        assert s.latest["ATTITUDE"].time_boot_ms < 3000 and "LOCAL_POSITION_NED" not in s.latest
        assert s.command(400, 1) == FAILED  # before the EKF
        assert s.text("PreArm:") is not None
        assert s.set_mode("GUIDED") == FAILED  # GUIDED needs a position
        first = s.wait(lambda: s.first.get("LOCAL_POSITION_NED"), 6, "LOCAL_POSITION_NED after the EKF delay")
        assert first.time_boot_ms >= 3000
        assert s.command(512, 33) == ACCEPTED  # REQUEST_MESSAGE GLOBAL_POSITION_INT (not streamed)
        s.wait(lambda: s.latest.get("GLOBAL_POSITION_INT"), 2, "GLOBAL_POSITION_INT")
        g = s.latest["GLOBAL_POSITION_INT"]
        assert abs(g.lat / 1e7 - sitl.HOME_LAT) < 1e-5 and abs(g.lon / 1e7 - sitl.HOME_LON) < 1e-5
        assert s.set_mode("LAND") == ACCEPTED
        assert s.command(400, 1) == FAILED and s.text("Arm: Mode not armable") is not None
        assert s.set_mode("GUIDED") == ACCEPTED
        s.wait(lambda: s.gcs.flightmode == "GUIDED", 3, "GUIDED in HEARTBEAT")
        assert s.command(400, 1) == ACCEPTED
        s.wait(lambda: s.gcs.motors_armed(), 3, "armed HEARTBEAT")
        hb = s.latest["HEARTBEAT"]
        assert hb.base_mode & 129 == 129 and hb.system_status == mavutil.mavlink.MAV_STATE_ACTIVE
        assert s.command(400, 0) == ACCEPTED  # on the ground: disarm allowed
        assert s.command(31337) == 3  # unknown command: UNSUPPORTED
    assert s.returncode == 0


def test_ardupilot_guided_takeoff_body_and_local_velocity_timeout_land(tmp_path):
    with Sitl(tmp_path, "--ekf-delay", "1", "--heading", "30", speedup=4) as s:
        _request_streams(s)
        s.takeoff_guided(5.0)
        lp = s.fresh_lp()
        assert abs(lp.z + 5.0) < 0.2 and math.hypot(lp.x, lp.y) < 0.2
        yaw = s.latest["ATTITUDE"].yaw
        assert abs(math.degrees(yaw) - 30) < 1

        # BODY_NED (8), type_mask 1479, vx = 2 m/s for 3 s: along the heading
        p0 = np.array([lp.x, lp.y, lp.z])
        s.stream_for(3.0, 10, frame=8, vx=2.0)
        s.stream_for(1.5, 10, frame=8)
        lp = s.fresh_lp()
        d = np.array([lp.x, lp.y, lp.z]) - p0
        assert 4.0 < math.hypot(d[0], d[1]) < 7.0
        assert abs(math.degrees(math.atan2(d[1], d[0]) - yaw)) < 3, d  # NED: atan2(east, north) = heading
        assert abs(d[2]) < 0.2

        # LOCAL_NED (1): north
        p0 = np.array([lp.x, lp.y, lp.z])
        s.stream_for(3.0, 10, frame=1, vx=2.0)
        s.stream_for(1.5, 10, frame=1)
        lp = s.fresh_lp()
        d = np.array([lp.x, lp.y, lp.z]) - p0
        assert d[0] > 4.0 and abs(d[1]) < 0.3 and abs(d[2]) < 0.2

        # GUID_TIMEOUT: one setpoint east, then silence: keeps going for 3 s, then stops
        s.velocity_setpoint(frame=1, vy=1.5)
        t0 = s.fresh_lp().time_boot_ms
        s.wait(lambda: s.lp() and s.lp().time_boot_ms > t0 + 2000, 4, "2 s after the setpoint")
        assert s.lp().vy > 1.3
        s.wait(lambda: s.lp() and s.lp().time_boot_ms > t0 + 4800, 4, "after GUID_TIMEOUT")
        assert math.hypot(s.lp().vx, s.lp().vy) < 0.1

        # LAND: descends, "Landed", disarms
        assert s.set_mode("LAND") == ACCEPTED
        s.wait(lambda: s.text("Landed"), 8, "Landed")
        s.wait(lambda: not s.gcs.motors_armed(), 3, "disarm after landing")
        assert abs(s.fresh_lp().z) < 0.01
    assert s.returncode == 0


def test_ardupilot_setpoints_ignored_outside_guided(tmp_path):
    with Sitl(tmp_path, "--ekf-delay", "1", speedup=4) as s:
        _request_streams(s)
        s.takeoff_guided(3.0)
        # the SET_MODE message: ArduPilot answers with a COMMAND_ACK whose command is 11
        assert s.ack(11, lambda m: m.set_mode_send(1, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5)) == 0
        s.wait(lambda: s.gcs.flightmode == "LOITER", 3, "LOITER")
        p0 = s.fresh_lp()
        s.stream_for(2.0, 10, frame=8, vx=2.0)
        p1 = s.fresh_lp()
        assert math.hypot(p1.x - p0.x, p1.y - p0.y) < 0.1  # silently ignored
        assert s.set_mode("GUIDED") == ACCEPTED
        s.stream_for(2.0, 10, frame=8, vx=2.0)
        p2 = s.fresh_lp()
        assert math.hypot(p2.x - p1.x, p2.y - p1.y) > 2.0
        assert s.command(22, 0, 0, 0, 0, 0, 0, 5) == FAILED  # already flying
        assert s.command(400, 0) == FAILED  # no disarm in flight without force
    assert s.returncode == 0


# ----------------------------------------------------------------------------------------------------- PX4


def test_px4_streams_offboard_needs_stream_and_loss_failsafe(tmp_path):
    with Sitl(tmp_path, "--autopilot", "px4", "--ekf-delay", "1", speedup=2) as s:
        hb = s.latest["HEARTBEAT"]
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        assert (hb.custom_mode >> 16) & 0xFF == 4 and hb.custom_mode >> 24 == 3  # AUTO.LOITER
        assert s.gcs.flightmode == "LOITER"
        # streamed without a request, at 10 Hz of simulated time, once the estimate is valid
        first = s.wait(lambda: s.first.get("LOCAL_POSITION_NED"), 5, "LOCAL_POSITION_NED")
        assert first.time_boot_ms >= 1000
        stamps = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            m = s.gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2)
            if m is not None:
                stamps.append(m.time_boot_ms)
        assert 80 <= np.median(np.diff(stamps)) <= 120
        assert "ATTITUDE" in s.latest or s.wait(lambda: s.latest.get("ATTITUDE"), 2, "ATTITUDE")

        assert s.set_mode("OFFBOARD") == TEMP_REJECTED  # no setpoint stream yet
        assert s.text("Offboard rejected") is not None
        stream = Streamer(s, 20, frame=1)  # 20 Hz wall = 10 Hz simulated, zero velocity
        stream.start()
        try:
            s.pump(0.8)
            assert s.set_mode("OFFBOARD") == ACCEPTED
            assert s.command(400, 1) == ACCEPTED
            s.wait(lambda: s.gcs.flightmode == "OFFBOARD" and s.gcs.motors_armed(), 3, "armed in OFFBOARD")
            stream.setpoint = dict(frame=1, vz=-1.0)  # climb 1 m/s (NED z down)
            s.wait(lambda: s.lp() and s.lp().z < -2.5, 5, "offboard climb")
            stream.setpoint = dict(frame=1)
            s.sim_pump(1.0)
        finally:
            stream.stop()
        z_stop = s.fresh_lp().z
        s.wait(lambda: s.text("Failsafe: offboard lost"), 3, "offboard-loss failsafe")
        s.wait(lambda: s.gcs.flightmode == "LOITER", 2, "LOITER after the failsafe")
        assert s.latest["HEARTBEAT"].system_status == mavutil.mavlink.MAV_STATE_CRITICAL or s.wait(
            lambda: s.latest["HEARTBEAT"].system_status == mavutil.mavlink.MAV_STATE_CRITICAL, 2, "CRITICAL")
        s.sim_pump(1.0)
        assert abs(s.fresh_lp().z - z_stop) < 0.3 and s.gcs.motors_armed()  # holding
    assert s.returncode == 0


def test_px4_takeoff_amsl_and_land(tmp_path):
    with Sitl(tmp_path, "--autopilot", "px4", "--ekf-delay", "1", "--home-alt", "100", speedup=4) as s:
        s.wait(s.lp, 5, "LOCAL_POSITION_NED")
        assert s.command(400, 1) == ACCEPTED  # in AUTO.LOITER (Hold) on the ground
        assert s.command(22, 0, 0, 0, float("nan"), float("nan"), float("nan"), 105.0) == ACCEPTED  # AMSL
        s.wait(lambda: s.gcs.flightmode == "TAKEOFF", 2, "TAKEOFF")
        s.wait(lambda: s.gcs.flightmode == "LOITER" and s.lp().z < -4.8, 6, "climb then LOITER")
        s.sim_pump(0.5)
        g = s.latest["GLOBAL_POSITION_INT"]
        assert abs(g.relative_alt - 5000) < 150 and abs(g.alt - 105000) < 150
        assert s.command(21) == ACCEPTED
        s.wait(lambda: s.gcs.flightmode == "LAND", 2, "LAND")
        s.wait(lambda: s.text("Landed") and not s.gcs.motors_armed(), 8, "landed and disarmed")
    assert s.returncode == 0


# -------------------------------------------------------------------------------------------- world, robustness


def test_crash_into_cylinder_ahead(tmp_path):
    world = {"cylinders": [[0.0, 8.0, 1.5, 15.0]], "bounds": {"x": [-20, 20], "y": [-20, 20], "z": [0.2, 15]},
             "start": [0.0, 0.0, 5.0], "goal": None}
    path = tmp_path / "ahead.json"
    path.write_text(json.dumps(world))
    with Sitl(tmp_path, "--world", str(path), "--ekf-delay", "1", speedup=4) as s:
        _request_streams(s)
        s.takeoff_guided(3.0)
        s.stream_for(3.0, 10, frame=8, vx=3.0)  # heading 0 = north = world +y: straight at the cylinder
        crash = s.wait(lambda: s.text("Crash:"), 3, "Crash STATUSTEXT")
        assert crash.severity == mavutil.mavlink.MAV_SEVERITY_CRITICAL
        s.wait(lambda: s.latest["HEARTBEAT"].system_status == mavutil.mavlink.MAV_STATE_EMERGENCY, 3, "EMERGENCY")
        assert not s.gcs.motors_armed()
        lp = s.fresh_lp()
        assert 4.5 < lp.x < 6.6 and abs(lp.vx) < 1e-6  # stopped ~1 m from the surface at 6.5 m north
        assert s.command(400, 1) == FAILED
        assert "CRASH" in s.output()
    assert s.returncode == 0


def test_garbage_and_other_systems_do_not_break_it(tmp_path):
    with Sitl(tmp_path, "--ekf-delay", "1") as s:
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            rng = np.random.default_rng(0)
            bad_crc = bytearray(s.gcs.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(s.gcs.mav))
            bad_crc[-1] ^= 0xFF
            for payload in [rng.bytes(300), b"\xfd" + rng.bytes(40), b"\xfe\x09", bytes(bad_crc), b"\xfd" * 500,
                            b"", rng.bytes(2000)]:
                junk.sendto(payload, ("127.0.0.1", s.port))
        finally:
            junk.close()
        other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{s.port}", source_system=42, source_component=191)
        try:
            other.mav.command_long_send(1, 1, 512, 0, 0, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE HEARTBEAT
            ack = other.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack is not None and ack.result == ACCEPTED
        finally:
            other.close()
        s.latest.pop("HEARTBEAT")
        s.wait(lambda: s.latest.get("HEARTBEAT"), 3, "HEARTBEAT after garbage")
        assert s.command(512, 0) == ACCEPTED
        # a command for another system id is not ours: no ACK
        s.acks.clear()
        s.send(lambda m: m.command_long_send(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        s.pump(0.5)
        assert not [a for a in s.acks if a.command == 400]
        assert s.proc.poll() is None
    assert s.returncode == 0


def test_cli_usage_errors(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink", "udpin:127.0.0.1:1",
                        "--world", str(tmp_path / "missing.json")], cwd=ROOT, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and r.stderr.startswith("dprl-sitl: error:") and "missing.json" in r.stderr


# ------------------------------------------------------------------------------------------- in-process units


def test_mode_numbers_match_pymavlink():
    ap = sitl.ArduCopterRules()
    for name, number in ap.modes.items():
        assert mavutil.mode_mapping_acm[number] == name
    px4 = PX4Rules()
    for name, custom in px4.modes.items():
        assert mavutil.interpret_px4_mode(0, custom) == name.removeprefix("AUTO.")
    for name, (base, main, sub) in mavutil.px4_map.items():
        mode = px4.mode_from_do_set_mode(base, main, sub)
        if mode is not None:
            assert mode.removeprefix("AUTO.") == name


def _mav():
    return mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def _acks(v):
    return [(m.command, m.result) for m in v.sent if m.get_type() == "COMMAND_ACK"]


def _run(v, seconds):
    for _ in range(int(round(seconds / v.dt))):
        v.step()


def test_body_frame_setpoint_uses_frames_and_guid_timeout_in_process():
    v = SitlVehicle(Config(), None, "ardupilot", None, ekf_delay=0.5, heading_deg=60.0, rate=50.0, out=lambda _: None)
    mav = _mav()
    _run(v, 0.6)
    v.handle(mav.command_long_encode(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0))
    v.handle(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    v.handle(mav.command_long_encode(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 4.0))
    assert _acks(v)[-3:] == [(176, 0), (400, 0), (22, 0)]
    _run(v, 6.0)
    assert abs(v.position[2] - 4.0) < 0.1 and v.state.mode == "GUIDED" and not v.state.landed
    v.handle(mav.set_position_target_local_ned_encode(0, 1, 1, 8, 1479, 0, 0, 0, 2.0, 1.0, -0.5, 0, 0, 0, 0, 0.2))
    expected = frames.heading_to_world(frames.body_ned_to_heading([2.0, 1.0, -0.5]), v.yaw)
    assert np.allclose(v.velocity_command[:3], expected)
    assert v.velocity_command[3] == pytest.approx(float(frames.yaw_rate_ned_to_enu(0.2)))
    _run(v, 2.9)
    assert np.linalg.norm(v.velocity) > 1.5
    _run(v, 1.5)
    assert v.setpoint_timed_out and np.linalg.norm(v.velocity) < 0.05
    # a position-only setpoint (3576) holds a point
    v.handle(mav.set_position_target_local_ned_encode(0, 1, 1, 1, 3576, 3.0, 4.0, -6.0, 0, 0, 0, 0, 0, 0, 0, 0))
    _run(v, 15.0)
    assert np.allclose(v.position, frames.ned_to_enu([3.0, 4.0, -6.0]), atol=0.05)


def test_px4_stream_rule_and_loss_in_process():
    v = SitlVehicle(Config(), None, "px4", None, ekf_delay=0.2, rate=50.0, out=lambda _: None)
    mav = _mav()
    sp = mav.set_position_target_local_ned_encode(0, 1, 1, 1, 1479, 0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, 0)
    _run(v, 0.5)
    for _ in range(3):  # 2 Hz for 1.5 s: not "> 2 Hz"
        v.handle(sp)
        _run(v, 0.5)
    v.handle(mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
    assert _acks(v)[-1] == (176, 1) and v.state.mode == "AUTO.LOITER"
    for _ in range(10):  # 10 Hz
        v.handle(sp)
        _run(v, 0.1)
    v.handle(mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
    v.handle(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert _acks(v)[-2:] == [(176, 0), (400, 0)] and v.state.mode == "OFFBOARD"
    for _ in range(20):
        v.handle(sp)
        _run(v, 0.1)
    assert v.position[2] > 1.0 and not v.state.landed
    _run(v, 0.9)
    assert v.state.mode == "OFFBOARD"
    _run(v, 0.2)
    assert v.state.mode == "AUTO.LOITER" and v.state.failsafe
    texts = [m.text for m in v.sent if m.get_type() == "STATUSTEXT"]
    assert "Failsafe: offboard lost" in texts


def test_crash_into_a_box_wall_names_the_solid_in_process():
    """Collisions with every solid kind (docs/worlds.md): flying north into a wall (a box) crashes ~1 m before it,
    and the crash names boxes[0] (World.solid_name), where indexing the cylinders failed."""
    from dprl_flight.sim.world import World

    world = World(cylinders=np.array([[15.0, 15.0, 0.5, 10.0]]),
                  boxes=np.array([[0.0, 8.0, 10.0, 0.3, 0.0, 0.0, 15.0]]),
                  ellipsoids=np.array([[-15.0, 15.0, 4.0, 2.0, 2.0, 2.0]]),
                  bounds=np.array([[-20.0, 20.0], [-20.0, 20.0], [0.2, 15.0]]), start=np.array([0.0, 0.0, 1.0]))
    lines = []
    v = SitlVehicle(Config(), world, "ardupilot", None, ekf_delay=0.5, rate=50.0, out=lines.append)
    assert "(1 cylinders, 1 boxes, 1 ellipsoids)" in lines[0]
    mav = _mav()
    _run(v, 0.6)
    v.handle(mav.command_long_encode(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0))
    v.handle(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    v.handle(mav.command_long_encode(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 3.0))
    _run(v, 5.0)
    assert not v.state.crashed
    for _ in range(60):  # north (ENU +y) at 2 m/s, straight at the wall's face at y = 7.85
        v.handle(mav.set_position_target_local_ned_encode(0, 1, 1, 1, 3527, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0))
        _run(v, 0.1)
        if v.state.crashed:
            break
    assert v.state.crashed
    texts = [m.text for m in v.sent if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("Crash: obstacle boxes[0] at 0.") for t in texts), texts
    assert 6.5 < v.position[1] < 6.9  # ~1 m from the face
    assert any("box boxes[0] [0.0, 8.0, 10.0, 0.3, 0.0, 0.0, 15.0] surface" in line for line in lines)

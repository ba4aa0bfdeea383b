"""The flight bridge (dprl_flight.fly.bridge) against the dprl-sitl test vehicle, end to end and under faults.

Flights run in-process (Bridge built as dprl_flight.cli.fly builds it, `run()` in the test's main thread, since it
installs signal handlers; a helper thread acts on it meanwhile) or as `python -m dprl_flight.cli.fly` subprocesses
where the CLI itself is under test. Everything is on 127.0.0.1 and bounded: subprocess timeouts, the SITL's
--max-time, the bridge's own set-up / land timeouts, and a watchdog that interrupts an in-process flight.
"""

from __future__ import annotations

import io
import os
import re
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
from dprl_flight.config import FlyConfig
from dprl_flight.flightlog.reader import read_flight_log
from dprl_flight.flightlog.writer import FlightLogWriter
from dprl_flight.fly.bridge import Bridge, ExitCode, FlyOptions, Phase, policy_metadata
from dprl_flight.fly.depth import DepthFrame, make_depth_source
from dprl_flight.fly.dialects import MAV, TYPE_MASK_VELOCITY_YAW_RATE
from dprl_flight.fly.link import MavLink
from dprl_flight.policy.runtime import PolicyRuntime
from dprl_flight.sim.world import load_world

from .conftest import ROOT, WORLD, free_udp_port
from .fake_link import DepthWrapper, DivePolicy

GOAL_NEU = (16.0, 0.0, 5.0)  # --goal N E U: north, 3 m clear of the nearest obstacle (20 m north is inside one)
GOAL_ENU = frames.ned_to_enu(np.array(GOAL_NEU) * [1, 1, -1])
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


# ------------------------------------------------------------------------------------------------ helpers


class InProcessFlight:
    """One Bridge run, wired as dprl_flight/cli/fly.py wires it, with a log and captured output."""

    def __init__(self, sitl, actor: Path, tmp_path: Path, *, max_time: float = 3.0, takeoff_alt: float = 2.0,
                 fence=None, wrap_runtime=None, wrap_depth=None, watchdog_s: float = 90.0, **fly_fields):
        self.sitl = sitl
        self.world = load_world(WORLD)
        self.runtime = PolicyRuntime(actor)
        self.depth = make_depth_source("sim", self.runtime.cfg, self.world)
        runtime = wrap_runtime(self.runtime) if wrap_runtime else self.runtime
        depth = wrap_depth(self.depth) if wrap_depth else self.depth
        self.log_path = tmp_path / f"flight-{sitl.port}.mcap"
        self.out = io.StringIO()
        fly = FlyConfig(max_time=max_time, takeoff_alt=takeoff_alt, setup_timeout=30.0, land_timeout=30.0,
                        geofence=() if fence is None else tuple(np.asarray(fence, dtype=float).ravel()), **fly_fields)
        self.opts = FlyOptions(mavlink=sitl.mavlink, policy=actor, goal_enu=GOAL_ENU, world=self.world, fly=fly,
                               log_path=self.log_path, accept_radius=self.runtime.cfg.episode.accept_radius,
                               out=self.out)
        self.log = FlightLogWriter(self.log_path, metadata=policy_metadata(actor, self.runtime.contract, fly))
        self.log.obstacles(0, self.world)
        self.bridge = Bridge(self.opts, runtime, depth, self.log)
        self.watchdog_s = watchdog_s
        self.errors: list[BaseException] = []
        self.t_end: float | None = None

    def text(self) -> str:
        return self.out.getvalue() + "\n--- sitl ---\n" + self.sitl.output()[-4000:]

    def wait_phase(self, phase: Phase, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.bridge.phase is phase:
                return True
            if self.bridge.phase is Phase.DONE:
                return False
            time.sleep(0.02)
        return False

    def run(self, during=None):
        """bridge.run() here (main thread); `during(self)` in a helper thread; returns (summary, FlightLog)."""
        done = threading.Event()

        def helper():
            try:
                if during is not None:
                    during(self)
            except BaseException as exc:  # reported by the test thread
                self.errors.append(exc)

        def watchdog():  # a stuck flight is interrupted (brake, land), so that no test hangs
            if not done.wait(self.watchdog_s):
                self.bridge.stop_signal = signal.SIGTERM

        threads = [threading.Thread(target=helper, daemon=True), threading.Thread(target=watchdog, daemon=True)]
        for t in threads:
            t.start()
        try:
            summary = self.bridge.run()
            self.t_end = time.monotonic()
        finally:
            done.set()
            self.bridge.link.close()
            self.depth.close()
            self.log.close()
            threads[0].join(timeout=30)
        assert not self.errors, f"helper thread failed: {self.errors!r}\n{self.text()}"
        return summary, read_flight_log(self.log_path)


def _setpoints(log) -> list[tuple[int, dict]]:
    return log.messages("/mavlink/setpoint")


def _assert_zero_setpoints(log, source: str = "safety") -> None:
    sps = _setpoints(log)
    assert sps
    for _, sp in sps:
        assert (sp["vx"], sp["vy"], sp["vz"], sp["yaw_rate"]) == (0.0, 0.0, 0.0, 0.0), sp
        assert sp["source"] == source, sp


def _landed(log) -> bool:
    return any(e["kind"] == "landing" and "landed" in e["text"] for e in log.events())


def _end(log) -> dict:
    ends = log.events("end")
    assert len(ends) == 1, ends
    return ends[0]


class _Delegate:
    """Wraps a PolicyRuntime: every attribute but step() is the runtime's."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)


def _fly_cli(sitl, actor: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", sitl.mavlink, "--policy", str(actor),
            "--goal", *map(str, GOAL_NEU), "--world", str(WORLD), *extra]


# ----------------------------------------------------------------------------------------- 1. end to end


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_end_to_end_cli_flight_log_and_replay(autopilot, sitl_factory, actor_onnx, tmp_path):
    s = sitl_factory(autopilot, speedup=1.0, max_time=110)
    log_path = tmp_path / "flight.mcap"
    r = subprocess.run(_fly_cli(s, actor_onnx, "--log", str(log_path), "--max-time", "20", "--setup-timeout", "30"),
                       cwd=ROOT, capture_output=True, text=True, timeout=100, env=ENV)
    ctx = f"{r.stdout[-4000:]}\n{r.stderr[-2000:]}\n--- sitl ---\n{s.output()[-3000:]}"
    assert r.returncode == 0, ctx
    assert "-> FLY" in r.stdout and "landed and disarmed" in r.stdout, ctx

    log = read_flight_log(log_path)
    assert log.complete and log.truncation is None
    assert len(log.ticks()) >= 150
    # the obstacles are stamped at the flight's start, not at 1970 (Foxglove's timeline starts at the first message)
    first_event = min(e["t_ns"] for e in log.events("phase"))
    (t_obstacles, _), = log.messages("/world/obstacles")
    assert 0 <= first_event - t_obstacles < 60e9
    for topic in ("/camera/depth", "/tf", "/mavlink/in", "/mavlink/out", "/mavlink/setpoint", "/pose"):
        assert log.messages(topic), topic
    phases = [e["phase"] for e in log.events("phase")]
    assert phases == ["CONNECT", "WAIT_POSITION", "TAKEOFF", "ALIGN", "FLY", "LAND"], phases
    end = _end(log)
    assert end["exit_code"] == 0 and "max-time" in end["reason"]
    assert _landed(log)
    fly_t = next(e["t_ns"] for e in log.events("phase") if e["phase"] == "FLY")
    land_t = next(e["t_ns"] for e in log.events("phase") if e["phase"] == "LAND")
    assert (land_t - fly_t) / 1e9 >= 20.0
    mode = "OFFBOARD" if autopilot == "px4" else "GUIDED"
    assert any(e["text"] == f"mode {mode}" for e in log.events("mode"))
    # the vehicle itself says it came down: "Landed" STATUSTEXT in, and its own log line
    in_texts = [m["fields"].get("text", "") for _, m in log.messages("/mavlink/in") if m["type"] == "STATUSTEXT"]
    assert "Landed" in in_texts, in_texts[-10:]
    assert "disarmed (landed)" in s.output()
    # the record spans the whole flight: the vehicle's state and pose from before the take-off to the disarm
    states = [st for _, st in log.messages("/vehicle/state")]
    assert {"TAKEOFF", "FLY", "LAND"} <= {st["phase"] for st in states}
    assert states[-1]["phase"] == "LAND" and not states[-1]["armed"] and states[-1]["position_enu"][2] < 0.5
    takeoff_t = next(e["t_ns"] for e in log.events("phase") if e["phase"] == "TAKEOFF")
    pose_t = [t for t, _ in log.messages("/pose")]
    assert pose_t[0] < takeoff_t and pose_t[-1] > land_t
    assert all(st["plausible"] for st in states)  # a clean flight: no report judged implausible

    r = subprocess.run([sys.executable, "-m", "dprl_flight.cli.replay", str(log_path), "--policy", str(actor_onnx)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "identical" in r.stdout and "DIFFERENT" not in r.stdout, r.stdout


@pytest.mark.parametrize("align", [True, False])
def test_align_turns_to_face_the_goal_before_the_policy_flies(sitl_factory, actor_onnx, tmp_path, align):
    """Started facing south with the goal to the north: ALIGN yaws in place (zero velocity, setpoints marked
    "align") until within 10 deg of the goal's bearing, then the policy takes over; with align off it takes over at
    once, still facing south."""
    s = sitl_factory("ardupilot", speedup=2.0, max_time=90.0, extra=("--heading", "180"))
    f = InProcessFlight(s, actor_onnx, tmp_path, max_time=60.0)
    f.opts.fly.align = align

    def stop_once_flying(fl):
        assert fl.wait_phase(Phase.FLY, 60), "never reached FLY\n" + fl.text()
        time.sleep(0.3)
        fl.bridge.stop_signal = signal.SIGTERM

    summary, log = f.run(during=stop_once_flying)
    assert summary.exit_code is ExitCode.INTERRUPTED, f.text()
    phases = [e["phase"] for e in log.events("phase")]
    assert phases == ["CONNECT", "WAIT_POSITION", "TAKEOFF"] + (["ALIGN"] if align else []) + ["FLY", "LAND"], phases
    fly_t = next(e["t_ns"] for e in log.events("phase") if e["phase"] == "FLY")
    yaw_at_fly = next(m["yaw"] for t, m in log.messages("/vehicle/state") if t >= fly_t)  # the policy's first tick
    bearing = float(np.arctan2(GOAL_ENU[1], GOAL_ENU[0]))  # north: +90 deg in ENU
    error = abs(float(frames.wrap_angle(bearing - yaw_at_fly)))
    aligned = [sp for t, sp in _setpoints(log) if sp["source"] == "align"]
    if align:
        assert error < np.radians(15), np.degrees(error)
        assert len(aligned) >= 20, len(aligned)  # ~180 deg at 0.3 rad/s: >= 10 s of vehicle time
        assert all((sp["vx"], sp["vy"], sp["vz"]) == (0.0, 0.0, 0.0) and sp["yaw_rate"] != 0.0 for sp in aligned)
        assert all(t < fly_t for t, sp in _setpoints(log) if sp["source"] == "align")
    else:
        assert error > np.radians(150), np.degrees(error)
        assert not aligned


# ------------------------------------------------------------------------------------------- 2. link loss


def test_link_loss_stops_commanding(sitl, actor_onnx, tmp_path):
    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=60.0)
    t_kill = []

    def kill_in_fly(f):
        assert f.wait_phase(Phase.FLY, 60), "never reached FLY"
        time.sleep(0.5)
        t_kill.append((time.monotonic(), time.time_ns()))
        os.kill(sitl.pid, signal.SIGKILL)
        sitl.proc.wait(timeout=5)

    summary, log = f.run(kill_in_fly)
    assert t_kill, f.text()
    assert summary.exit_code is ExitCode.LINK_LOST and int(summary.exit_code) == 4, f.text()
    assert f.t_end - t_kill[0][0] < 5.0
    stops = [e for e in log.events("safety") if e.get("verdict") == "stop"]
    assert len(stops) == 1 and "heartbeat lost" in stops[0]["text"]
    assert summary.interventions.get("stop") == 1
    # after STOP nothing more is commanded: the autopilot's own failsafe acts
    assert not [t for t, m in log.messages("/mavlink/out") if m["type"] == SETPOINT and t > stops[0]["t_ns"]]
    assert "LAND" not in [e["phase"] for e in log.events("phase")]
    assert _end(log)["exit_code"] == 4


# ----------------------------------------------------------------------------------------- 3. stale depth


class StaleDepth(DepthWrapper):
    """A camera whose frames arrive one second late."""

    def __init__(self, inner, age: float = 1.0):
        super().__init__(inner)
        self.age = age

    def latest(self, pose, attitude=None):
        frame = self.inner.latest(pose, attitude=attitude)
        return None if frame is None else DepthFrame(time.monotonic() - self.age, frame.depth_m)


def test_stale_depth_brakes_and_flight_ends_under_control(sitl, actor_onnx, tmp_path):
    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=3.0, wrap_depth=StaleDepth)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK, f.text()
    assert summary.ticks >= 20 and summary.interventions == {"brake": summary.ticks}, summary
    brakes = [e for e in log.events("safety") if e.get("verdict") == "brake"]
    assert len(brakes) == summary.ticks
    assert all(re.search(r"depth is \d+\.\d\d s old", e["text"]) for e in brakes), brakes[:3]
    _assert_zero_setpoints(log)
    assert {t["extra"]["verdict"] for t in log.ticks()} == {"brake"}
    assert _landed(log) and not f.bridge.link.state.armed


# ------------------------------------------------------------------------------------------- 4. NaN policy


class NanPolicy(_Delegate):
    def step(self, *args):
        _, depth_u8, state = self._inner.step(*args)
        return np.full(4, np.nan, dtype=np.float32), depth_u8, state


def test_nan_policy_output_brakes(sitl, actor_onnx, tmp_path):
    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=3.0, wrap_runtime=NanPolicy)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK, f.text()
    assert summary.interventions.get("brake", 0) > 0 and summary.interventions["brake"] == summary.ticks
    brakes = [e for e in log.events("safety") if e.get("verdict") == "brake"]
    # every brake is the NaN's (a "vehicle state is ... old" brake could only come from a stalled machine)
    assert brakes and all("not finite" in e["text"] or "vehicle state" in e["text"] for e in brakes), brakes[:3]
    assert sum("not finite" in e["text"] for e in brakes) >= len(brakes) - 2
    _assert_zero_setpoints(log)
    assert _landed(log) and not f.bridge.link.state.armed


# --------------------------------------------------------------------------------------------- 5. geofence


class SouthPolicy(_Delegate):
    """Commands 1 m/s towards world -y (south), in the policy's own action frame."""

    def step(self, depth_m, position, velocity, yaw, yaw_rate, goal):
        _, depth_u8, state = self._inner.step(depth_m, position, velocity, yaw, yaw_rate, goal)
        v = np.array([0.0, -1.0, 0.0])
        if self._inner.action_frame == "heading":
            v = frames.world_to_heading(v, yaw)
        return np.array([*v, 0.0], dtype=np.float32), depth_u8, state


def test_geofence_brakes_and_lands(sitl, actor_onnx, tmp_path):
    fence = np.array([[-100.0, 100.0], [-0.5, 100.0], [0.2, 30.0]])
    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=20.0, fence=fence, wrap_runtime=SouthPolicy)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.GEOFENCE and int(summary.exit_code) == 9, f.text()
    lands = [e for e in log.events("safety") if e.get("verdict") == "land"]
    assert len(lands) == 1 and "geofence" in lands[0]["text"]
    assert summary.fly_time_s < 10.0
    # the policy's setpoints went south before the fence: facing north, that is BODY_NED backwards (vx -1)
    policy_sps = [sp for _, sp in _setpoints(log) if sp["source"] == "policy"]
    assert policy_sps and all(sp["coordinate_frame"] == MAV.MAV_FRAME_BODY_NED for sp in policy_sps)
    assert all(abs(sp["vx"] + 1.0) < 0.05 and abs(sp["vy"]) < 0.05 for sp in policy_sps), policy_sps[:3]
    last_pose = log.poses()[-1]
    assert last_pose[2] < -0.5
    assert [e["phase"] for e in log.events("phase")][-1] == "LAND"
    assert _landed(log) and not f.bridge.link.state.armed


# --------------------------------------------------------------------------------------- 6. operator mode


def test_operator_mode_change_stops_commanding(sitl, actor_onnx, tmp_path):
    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=60.0)
    sent = []

    def operator(f):
        assert f.wait_phase(Phase.FLY, 60), "never reached FLY"
        time.sleep(1.0)
        link = f.bridge.link
        # dprl-sitl listens with udpin and answers whichever peer it hears (pymavlink's UDP server): a second GCS
        # socket would become one more peer of that link, with the telemetry going to it too. An operator's
        # command reaching the autopilot over the vehicle's one link is what is simulated here, so it goes out
        # through the bridge's own socket, bypassing MavLink._send: the bridge does not know it, nor logs it.
        link.conn.mav.command_long_send(link.target_system, 1, MAV.MAV_CMD_DO_SET_MODE, 0,
                                        MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5, 0, 0, 0, 0, 0)  # LOITER
        sent.append(time.time_ns())

    summary, log = f.run(operator)
    assert sent, f.text()
    assert summary.exit_code is ExitCode.OPERATOR and int(summary.exit_code) == 7, f.text()
    assert "LOITER" in summary.reason
    change = [e for e in log.events("mode") if "not by the bridge" in e["text"]]
    assert len(change) == 1 and "LOITER" in change[0]["text"]
    t_change = change[0]["t_ns"]
    assert t_change > sent[0]
    late_sp = [t for t, _ in _setpoints(log) if t > t_change]
    late_out = [t for t, m in log.messages("/mavlink/out") if m["type"] == SETPOINT and t > t_change]
    assert len(late_sp) <= 1 and len(late_out) <= 1, (late_sp, late_out)  # one tick of slack
    assert "LAND" not in [e["phase"] for e in log.events("phase")]
    assert f.bridge.link.state.mode == "LOITER" and f.bridge.link.state.armed  # the operator has it now


# ----------------------------------------------------------------------------------- 6b. ground and disarm


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_dive_without_the_floor_ends_on_the_ground_with_a_crash(sitl_factory, actor_onnx, tmp_path, autopilot):
    s = sitl_factory(autopilot, speedup=1.0, max_time=90.0)
    f = InProcessFlight(s, actor_onnx, tmp_path, max_time=30.0, wrap_runtime=DivePolicy, floor=False)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.CRASH and int(summary.exit_code) == 3, f.text()
    # ArduPilot's SITL says "SIM Hit ground"; PX4 says nothing: the 2 m/s descent stopping at once is a touchdown
    # (its landed state ON_GROUND comes at 4 Hz, often later)
    expected = ("Hit ground",) if autopilot == "ardupilot" else ("touched down", "on the ground")
    assert any(e in summary.reason for e in expected), summary.reason
    (stop, *_) = log.events("ground")
    assert not [t for t, _ in _setpoints(log) if t > stop["t_ns"]]  # nothing commanded after the verdict
    assert not [t for t, m in log.messages("/mavlink/out") if m["type"] == SETPOINT and t > stop["t_ns"]]
    assert summary.fly_time_s < 8.0  # 2 m at 2 m/s down, then at once (not --max-time's 30 s)
    assert not f.bridge.link.state.armed and "disarmed" in [e["text"] for e in log.events("ground")]


def test_a_forced_disarm_in_flight_stops_commanding_with_its_own_exit_code(sitl, actor_onnx, tmp_path):
    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=60.0, takeoff_alt=5.0)
    sent = []

    def gcs_disarm(f):
        assert f.wait_phase(Phase.FLY, 60), "never reached FLY"
        time.sleep(1.0)
        link = f.bridge.link  # the operator's command over the vehicle's one link (as in the mode-change test)
        link.conn.mav.command_long_send(link.target_system, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                        0, 0, 0, 0, 0)
        sent.append(time.time_ns())

    summary, log = f.run(gcs_disarm)
    assert sent, f.text()
    assert summary.exit_code is ExitCode.DISARMED and int(summary.exit_code) == 12, f.text()
    assert "disarmed in flight at" in summary.reason
    (stop, *_) = log.events("ground")
    assert len([t for t, _ in _setpoints(log) if t > stop["t_ns"]]) == 0
    assert stop["t_ns"] - sent[0] < 1.6e9  # the next heartbeat (1 Hz, at 2x speed) tells it


# --------------------------------------------------------------------------------------------- 7. SIGTERM


def test_sigterm_brakes_lands_and_closes_log(sitl, actor_onnx, tmp_path):
    log_path = tmp_path / "sigterm.mcap"
    cmd = _fly_cli(sitl, actor_onnx, "--log", str(log_path), "--max-time", "60", "--takeoff-alt", "2",
                   "--setup-timeout", "30")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while not any("-> FLY" in ln for ln in lines):
            assert proc.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, "".join(lines)
            time.sleep(0.05)
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGTERM)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        reader.join(timeout=10)
    out = "".join(lines)
    assert rc == 10 == int(ExitCode.INTERRUPTED), out + sitl.output()[-2000:]
    assert "landed" in out and "INTERRUPTED" in out
    log = read_flight_log(log_path)
    assert log.complete and log.truncation is None
    assert _end(log)["exit_code"] == 10
    assert any(e["kind"] == "signal" for e in log.events())
    assert _landed(log)


# ------------------------------------------------------------------------------- 8. garbage, foreign traffic


def test_garbage_and_foreign_heartbeat_do_not_disturb_the_flight(sitl, actor_onnx, tmp_path):
    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=4.0)
    info = {}

    def inject(f):
        assert f.wait_phase(Phase.FLY, 60), "never reached FLY"
        link = f.bridge.link
        info["target"] = link.target_system
        port = link.conn.port.getsockname()[1]
        dest = ("127.0.0.1", port)
        rng = np.random.default_rng(1)
        foreign = mavutil.mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        foreign.robust_parsing = True
        # another vehicle in LOITER, armed: must not be mistaken for ours (that would end the flight: OPERATOR)
        hb = foreign.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                      MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV.MAV_MODE_FLAG_SAFETY_ARMED, 5,
                                      MAV.MAV_STATE_ACTIVE).pack(foreign)
        lp = foreign.local_position_ned_encode(0, 50.0, 50.0, -10.0, 0, 0, 0).pack(foreign)
        bad_crc = bytearray(hb)
        bad_crc[-1] ^= 0xFF
        payloads = [rng.bytes(300), b"\xfd" + rng.bytes(40), b"\xfe\x09", hb[: len(hb) // 2], bytes(bad_crc),
                    b"\xfd" * 500, b"", rng.bytes(2000), hb, lp]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
            for _ in range(3):
                for p in payloads:
                    junk.sendto(p, dest)
                time.sleep(0.3)

    summary, log = f.run(inject)
    assert summary.exit_code is ExitCode.OK, f.text()
    assert info["target"] == 1 and f.bridge.link.target_system == 1
    assert f.bridge.link.stats["datagrams_dropped"] > 0  # the garbage did arrive, was counted, and ended nothing
    assert summary.ticks >= 30
    assert not [e for e in log.events("safety") if "vehicle state" not in e["text"]]  # no input ever refused
    assert "not by the bridge" not in f.out.getvalue()
    # the foreign system's position never became ours
    assert np.all(np.abs(log.poses()[:, 1:3]) < 5.0)
    assert _landed(log)


# ------------------------------------------------------------------------------------------ 9. bad policy


def test_policy_without_contract_refused_and_missing_policy_usage(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "plain",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    plain = tmp_path / "plain.onnx"
    onnx.save(model, plain)
    port = free_udp_port()  # never contacted: the policy is checked before the link opens
    base = [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", f"udpout:127.0.0.1:{port}", "--goal", "16",
            "0", "5", "--world", str(WORLD), "--policy"]
    r = subprocess.run([*base, str(plain)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 6 == int(ExitCode.POLICY_REFUSED), r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dprl-fly: error: policy refused:") and "metadata" in err[0], err
    r = subprocess.run([*base, str(tmp_path / "missing.onnx")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 == int(ExitCode.USAGE), r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dprl-fly: error:") and "missing.onnx" in err[0], err


# ------------------------------------------------------------------------------- 10. frames at the boundary


class _RecordingConn:
    """Stands in for the pymavlink connection: a real MAVLink encoder writing into a buffer, no network."""

    def __init__(self):
        self.buf = bytearray()
        self.mav = mavutil.mavlink.MAVLink(self, srcSystem=255, srcComponent=191)

    def write(self, data):
        self.buf += data

    def decoded(self):
        parser = mavutil.mavlink.MAVLink(None)
        msgs = parser.parse_buffer(bytes(self.buf)) or []
        self.buf.clear()
        return msgs


def _offline_link() -> tuple[MavLink, _RecordingConn]:
    link = MavLink.__new__(MavLink)  # no socket: only what velocity_setpoint needs
    conn = _RecordingConn()
    link.conn, link.log, link.target_system, link.target_component = conn, None, 1, 1
    return link, conn


def test_velocity_setpoint_frames_explicit_numbers():
    link, conn = _offline_link()
    yaw_enu = np.pi / 2  # facing north
    assert float(frames.yaw_enu_to_ned(yaw_enu)) == pytest.approx(0.0)
    fields = link.velocity_setpoint(np.array([1.0, 0.0, 0.0, 0.1]), "heading")
    (msg,) = conn.decoded()
    assert msg.get_type() == SETPOINT and fields["coordinate_frame"] == msg.coordinate_frame
    assert msg.coordinate_frame == MAV.MAV_FRAME_BODY_NED and msg.type_mask == TYPE_MASK_VELOCITY_YAW_RATE
    assert (msg.vx, msg.vy, msg.vz) == pytest.approx((1.0, 0.0, 0.0), abs=1e-6)
    assert msg.yaw_rate == pytest.approx(-0.1, abs=1e-6)
    assert msg.target_system == 1 and msg.target_component == 1

    fields = link.velocity_setpoint(np.array([1.0, 2.0, 0.5, 0.0]), "world")  # 1 east, 2 north, 0.5 up
    (msg,) = conn.decoded()
    assert msg.coordinate_frame == MAV.MAV_FRAME_LOCAL_NED and msg.type_mask == TYPE_MASK_VELOCITY_YAW_RATE
    assert (msg.vx, msg.vy, msg.vz) == pytest.approx((2.0, 1.0, -0.5), abs=1e-6)
    assert msg.yaw_rate == pytest.approx(0.0, abs=1e-9)
    assert (fields["vx"], fields["vy"], fields["vz"]) == (2.0, 1.0, -0.5)

    # and the heading command at yaw pi/2 really is "north" once the autopilot rotates BODY_NED by its heading
    north_ned = np.array([np.cos(0.0), np.sin(0.0)]) * 1.0
    assert np.allclose(frames.enu_to_ned(frames.heading_to_world([1.0, 0.0, 0.0], yaw_enu))[:2], north_ned)


# ------------------------------------------------------------------------------------ bridge off the main thread


def test_bridge_runs_in_a_worker_thread(actor_onnx, tmp_path):
    port = free_udp_port()  # nothing answers: the run must end SETUP_FAILED after the short set-up timeout
    rt = PolicyRuntime(actor_onnx)
    opts = FlyOptions(mavlink=f"udpout:127.0.0.1:{port}", policy=actor_onnx, goal_enu=GOAL_ENU,
                      fly=FlyConfig(setup_timeout=0.5), out=io.StringIO())
    bridge = Bridge(opts, rt, make_depth_source("sim", rt.cfg, load_world(WORLD)))
    result = []

    def target():
        try:
            result.append(bridge.run())
        except BaseException as exc:
            result.append(exc)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout=20)
    bridge.link.close()
    assert result and not isinstance(result[0], BaseException), result
    assert result[0].exit_code is ExitCode.SETUP_FAILED

"""dprl-fly against real autopilot firmware: ArduCopter SITL (its own EKF3, GUIDED, land detector and SITL physics) and
PX4 SITL with its SIH quadrotor, on loopback in real time.

Each autopilot: the whole sequence to a goal in an empty world (ArduCopter: through a 3-waypoint mission a GCS
uploaded, flown with --mission); the floor holding against a policy that commands full descent; a GCS's mode change
ending a flight with exit 7; the ground rule ending a flight whose floor was switched off with exit 3 within 3 s of
the touchdown, nothing commanded after it. The binaries come from DPRL_ARDUPILOT_SITL and DPRL_PX4_SITL
(tests/fly/real_autopilot.py); without them every test here is reported as skipped, "not run".

One ArduCopter instance serves the module's ArduCopter tests (its EKF takes ~40 s to use GPS), each flight starting
where the last landed; PX4 boots in seconds and gets a fresh process per test. ArduCopter flies at 3 m (short climbs
and landings), PX4 at 5 m (its SIH sags ~1 m at 3 m); the ground-rule flight goes last for each.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil

from dprl_flight.flightlog.reader import read_flight_log
from dprl_flight.fly.dialects import ARDUCOPTER_MODES, MAV, PX4_MODES

from .conftest import ROOT, free_udp_port
from dprl_flight.sitl.firmware import ARDUPILOT_ENV, PX4_ENV, PX4_GCS_URL, arducopter_gcs_port

from .real_autopilot import firmware, start_arducopter, start_px4

# Goals as (north, east) offsets from where the vehicle stands, at ALT: the shared ArduCopter starts each flight
# where the last one landed. 12 m north for the flights that are to reach it, 30 m east for those that are not.
GOAL_OFFSET, FAR_OFFSET = (12.0, 0.0), (0.0, 30.0)
ALT = 3.0  # ArduCopter's take-off and goal height: low, so that the climbs and landings are short
PX4_ALT, PX4_GOAL = 5.0, (8.0, 0.0)  # PX4's SIH sags ~1 m at 3 m and its heading drifts under zero yaw rate
AP_INSTANCE = 7  # ArduCopter's -I: its ports shift by 10 per instance, clear of a developer's own instance 0


@pytest.fixture(scope="module")
def arducopter(tmp_path_factory):
    firmware(ARDUPILOT_ENV)
    port = free_udp_port()
    p = start_arducopter(tmp_path_factory.mktemp("arducopter"), instance=AP_INSTANCE, port=port)
    try:
        yield p
    finally:
        p.stop()


@pytest.fixture
def px4(tmp_path):
    firmware(PX4_ENV)
    p = start_px4(tmp_path / "px4")
    try:
        yield p
    finally:
        p.stop()


def fly(firmware_proc, policy, world, log_path, *extra, goal=GOAL_OFFSET, start=(0.0, 0.0), alt=ALT,
        timeout=240.0, during=None):
    """dprl-fly (the console script's module) to `goal` (north, east metres from `start`, the vehicle's position) at
    `alt`, facing it within 3 deg (a constant policy flies straight on); `during(proc)` runs in a thread.
    (returncode, output, FlightLog)."""
    north, east = start[0] + goal[0], start[1] + goal[1]
    args = [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", firmware_proc.mavlink, "--policy", str(policy),
            "--goal", f"{north:.2f}", f"{east:.2f}", str(alt), "--takeoff-alt", str(alt), "--world", str(world),
            "--log", str(log_path), "--set", "fly.setup_timeout=120", "--set", "fly.align_tolerance_deg=3", *extra]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    helper = threading.Thread(target=during, args=(proc,), daemon=True) if during else None
    if helper:
        helper.start()
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"dprl-fly did not finish in {timeout:.0f} s:\n{out[-4000:]}\n--- firmware ---\n"
                    f"{firmware_proc.output()}")
    if helper:
        helper.join(timeout=30)
    text = out + "\n--- firmware ---\n" + firmware_proc.output()
    return proc.returncode, text, read_flight_log(log_path)


def phases(log):
    return [e["phase"] for e in log.events("phase")]


def heights_in_fly(log):
    """(t_s, height above the take-off point) of /vehicle/state in FLY (the record goes on through the landing)."""
    fly_from = next(e["t_ns"] for e in log.events("phase") if e["phase"] == "FLY")
    ground = log.events("position")[0]["take_off_point"][2]
    return np.array([((t - fly_from) / 1e9, s["position_enu"][2] - ground)
                     for t, s in log.messages("/vehicle/state") if s["phase"] == "FLY"])


def check_sequence(code, text, log):
    assert code == 0, text[-6000:]
    assert phases(log) == ["CONNECT", "WAIT_POSITION", "TAKEOFF", "ALIGN", "FLY", "LAND"], text[-4000:]
    end = log.events("end")[0]
    assert "goal reached" in end["reason"], end
    assert any(e["kind"] == "landing" and "landed and disarmed" in e["text"] for e in log.events()), text[-4000:]


def check_floor(code, text, log, min_height):
    assert code == 0 and "max-time" in log.events("end")[0]["reason"], text[-6000:]
    h = heights_in_fly(log)
    assert len(h) > 50
    floors = [e for e in log.events("safety") if e.get("verdict") == "floor"]
    assert floors, text[-4000:]
    # the real closed loop lags the command: the vehicle settles at the 1 m floor, dipping at most this far under it
    assert h[:, 1].min() >= min_height, h[:, 1].min()
    assert h[-1, 1] < 1.6, h[-10:]


def check_ground_rule(code, text, log):
    assert code == 3, text[-6000:]
    end = log.events("end")[0]
    ground = log.events("ground")
    assert ground, text[-4000:]
    t_stop = ground[0]["t_ns"]
    # no setpoint after the ground verdict
    late = [t for t, sp in log.messages("/mavlink/setpoint") if t > t_stop]
    assert not late, (len(late), end)
    # the touchdown: the first state within 0.3 m of the ground after FLY began; the verdict within 3 s of it
    h = heights_in_fly(log)
    fly_from = next(e["t_ns"] for e in log.events("phase") if e["phase"] == "FLY")
    low = h[h[:, 1] < 0.3]
    assert len(low), h[-10:]
    t_touch = fly_from + low[0, 0] * 1e9
    around = [((t - fly_from) / 1e9, s["position_enu"][2], s["velocity_enu"][2]) for t, s in
              log.messages("/vehicle/state") if abs(t - t_touch) < 4e9]  # what the estimate said, for a failure
    assert (t_stop - t_touch) / 1e9 < 3.0, ((t_stop - t_touch) / 1e9, ground, end, np.round(around, 2).tolist())
    return (t_stop - t_touch) / 1e9


def request_position_stream(gcs, target_system: int = 1) -> None:
    """LOCAL_POSITION_NED and GLOBAL_POSITION_INT at 5 Hz on this link (ArduPilot's serial ports start with none)."""
    for mid in (MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        gcs.mav.command_long_send(target_system, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 200_000, 0, 0, 0, 0, 0)


def arducopter_position(timeout: float = 90.0) -> tuple[float, float]:
    """(north, east) of the shared ArduCopter, from its second link; (0, 0) before its EKF has a position (it boots
    at the origin)."""
    gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{arducopter_gcs_port(AP_INSTANCE)}", source_system=250,
                                     source_component=190)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            gcs.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            request_position_stream(gcs)
            msg = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
            if msg is not None:
                return float(msg.x), float(msg.y)
        return 0.0, 0.0
    finally:
        gcs.close()


class GcsModeChange:
    """A GCS on a second MAVLink link that, once the bridge is in FLY (seen as the vehicle's setpoint-driven flight:
    `delay` seconds after the vehicle first climbs above `above` metres), switches the mode to `mode`."""

    def __init__(self, url: str, mode_params: tuple[float, ...], custom_mode: int, delay: float = 4.0,
                 above: float = ALT - 1.0):
        self.url, self.mode_params, self.custom_mode, self.delay = url, mode_params, custom_mode, delay
        self.above = above
        self.sent_at: float | None = None
        self.error: str | None = None

    def __call__(self, proc) -> None:
        try:
            gcs = mavutil.mavlink_connection(self.url, source_system=250, source_component=190)
        except Exception as exc:
            self.error = f"GCS could not connect to {self.url}: {exc}"
            return
        try:
            end = time.monotonic() + 200.0
            high_since = None
            last_hb = 0.0
            while time.monotonic() < end and proc.poll() is None:
                if time.monotonic() - last_hb > 1.0:
                    gcs.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    if high_since is None:  # until the streams flow (a request can be lost, or come too early)
                        request_position_stream(gcs)
                    last_hb = time.monotonic()
                msg = gcs.recv_match(type=["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"], blocking=True, timeout=0.5)
                if msg is None:
                    continue
                height = msg.relative_alt / 1000 if msg.get_type() == "GLOBAL_POSITION_INT" else -msg.z
                if height > self.above and high_since is None:
                    high_since = time.monotonic()
                if high_since is not None and time.monotonic() - high_since >= self.delay:
                    self._set_mode(gcs, msg.get_srcSystem())
                    return
        finally:
            gcs.close()


    def _set_mode(self, gcs, target: int) -> None:
        """DO_SET_MODE, repeated each second until the vehicle's heartbeat shows the mode (at most 10 s)."""
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            gcs.mav.command_long_send(target, 1, MAV.MAV_CMD_DO_SET_MODE, 0, *self.mode_params,
                                      *[0.0] * (7 - len(self.mode_params)))
            if self.sent_at is None:
                self.sent_at = time.monotonic()
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            while hb is not None and hb.get_srcSystem() != target:
                hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and hb.custom_mode == self.custom_mode:
                return
        self.error = f"the vehicle did not switch to custom_mode {self.custom_mode} within 10 s"


def check_operator(code, text, log, gcs: GcsModeChange):
    assert gcs.error is None, gcs.error
    assert gcs.sent_at is not None, text[-4000:]
    assert code == 7, text[-6000:]
    assert "operator switched to" in log.events("end")[0]["reason"]


# ------------------------------------------------------------------------------------------------ ArduCopter


def upload_mission(gcs, target: int, items: list[tuple], timeout: float = 20.0) -> None:
    """The mission protocol as a GCS speaks it: MISSION_COUNT, then each MISSION_ITEM_INT the vehicle asks for, until
    its MISSION_ACK. `items`: (command, frame, lat deg, lon deg, alt m)."""
    gcs.mav.mission_count_send(target, 1, len(items), 0)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = gcs.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=1)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            assert msg.type == MAV.MAV_MISSION_ACCEPTED, msg
            return
        command, frame, lat, lon, alt = items[msg.seq]
        gcs.mav.mission_item_int_send(target, 1, msg.seq, frame, command, 0, 1, 0, 0, 0, 0, int(round(lat * 1e7)),
                                      int(round(lon * 1e7)), alt, 0)
    pytest.fail("the mission upload got no MISSION_ACK")


def test_arducopter_full_sequence_through_an_uploaded_three_waypoint_mission(arducopter, forward_onnx, empty_world,
                                                                           tmp_path):
    """The whole sequence (connect, EKF wait, GUIDED, arm, take-off, ALIGN and FLY per waypoint, land, disarm) on a
    mission a GCS uploaded: the first flight of the shared instance, from the origin."""
    from dprl_flight import frames

    gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{arducopter_gcs_port(AP_INSTANCE)}", source_system=250,
                                     source_component=190)
    try:
        here = None
        end = time.monotonic() + 90.0
        while here is None and time.monotonic() < end:
            gcs.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            request_position_stream(gcs)
            here = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1.0)
            if here is not None and here.lat == 0 and here.lon == 0:
                here = None  # before its EKF has an origin ArduCopter reports 0, 0
        assert here is not None, "no GLOBAL_POSITION_INT with a position from ArduCopter"
        lat0, lon0 = here.lat / 1e7, here.lon / 1e7
        rel = MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        wps = [frames.ned_to_geodetic(n, e, lat0, lon0) for n, e in ((8.0, 0.0), (8.0, 8.0), (0.0, 8.0))]
        items = [(MAV.MAV_CMD_NAV_WAYPOINT, MAV.MAV_FRAME_GLOBAL, lat0, lon0, 0.0)]  # item 0: home (kept by ArduPilot)
        items += [(MAV.MAV_CMD_NAV_WAYPOINT, rel, float(la), float(lo), ALT) for la, lo in wps]
        items += [(MAV.MAV_CMD_NAV_LAND, rel, 0.0, 0.0, 0.0)]
        upload_mission(gcs, here.get_srcSystem(), items)
    finally:
        gcs.close()
    log_path = tmp_path / "ap-mission.mcap"
    args = [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", arducopter.mavlink, "--policy",
            str(forward_onnx), "--mission", "--world", str(empty_world), "--log", str(log_path), "--max-time", "30",
            "--takeoff-alt", str(ALT), "--set", "fly.setup_timeout=120", "--set", "fly.align_tolerance_deg=3"]
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    text = r.stdout + r.stderr + "\n--- firmware ---\n" + arducopter.output()
    assert r.returncode == 0, text[-6000:]
    log = read_flight_log(log_path)
    reached = [e["seq"] for e in log.events("mission") if "reached" in e["text"]]
    assert reached == [1, 2], text[-4000:]  # items 1 and 2 on the way, item 3 ends the route ("goal reached")
    assert phases(log) == ["CONNECT", "WAIT_POSITION", "TAKEOFF"] + ["ALIGN", "FLY"] * 3 + ["LAND"], text[-4000:]
    assert "goal reached" in log.events("end")[0]["reason"]
    assert any(e["kind"] == "landing" and "landed and disarmed" in e["text"] for e in log.events()), text[-4000:]


def test_arducopter_floor_holds_against_full_descent(arducopter, dive_onnx, empty_world, tmp_path):
    code, text, log = fly(arducopter, dive_onnx, empty_world, tmp_path / "ap-floor.mcap", "--max-time", "10",
                          goal=FAR_OFFSET, start=arducopter_position())
    check_floor(code, text, log, min_height=0.6)


def test_arducopter_gcs_mode_change_ends_the_flight(arducopter, forward_onnx, empty_world, tmp_path):
    instance_tcp = arducopter_gcs_port(AP_INSTANCE)
    gcs = GcsModeChange(f"tcp:127.0.0.1:{instance_tcp}",
                        (MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_MODES["LAND"]), ARDUCOPTER_MODES["LAND"])
    code, text, log = fly(arducopter, forward_onnx, empty_world, tmp_path / "ap-gcs.mcap", "--max-time", "60",
                          during=gcs, goal=FAR_OFFSET, start=arducopter_position())
    check_operator(code, text, log, gcs)
    wait_disarmed_arducopter(arducopter, instance_tcp)


def test_arducopter_ground_rule_ends_a_dive_without_the_floor(arducopter, dive_onnx, empty_world, tmp_path):
    code, text, log = fly(arducopter, dive_onnx, empty_world, tmp_path / "ap-ground.mcap", "--max-time", "30",
                          "--set", "fly.floor=false", goal=FAR_OFFSET,
                          start=arducopter_position())
    check_ground_rule(code, text, log)
    assert any("Hit ground" in e["text"] for e in log.events("statustext")), text[-4000:]


def wait_disarmed_arducopter(arducopter, tcp_port: int, timeout: float = 60.0) -> None:
    """After a flight the bridge did not land: wait for the operator's LAND to disarm it (the next test arms)."""
    gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port}", source_system=250, source_component=190)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and hb.autopilot == MAV.MAV_AUTOPILOT_ARDUPILOTMEGA and \
                    not hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED:
                return
        pytest.fail(f"ArduCopter did not land and disarm after the operator's LAND:\n{arducopter.output()}")
    finally:
        gcs.close()


# ------------------------------------------------------------------------------------------------ PX4


def test_px4_full_sequence_to_a_goal(px4, toward_goal_onnx, empty_world, tmp_path):
    code, text, log = fly(px4, toward_goal_onnx, empty_world, tmp_path / "px4-seq.mcap", "--max-time", "40",
                          goal=PX4_GOAL, alt=PX4_ALT)
    check_sequence(code, text, log)


def test_px4_floor_holds_against_full_descent(px4, dive_onnx, empty_world, tmp_path):
    code, text, log = fly(px4, dive_onnx, empty_world, tmp_path / "px4-floor.mcap", "--max-time", "10",
                          goal=FAR_OFFSET, alt=PX4_ALT)
    check_floor(code, text, log, min_height=0.6)


def test_px4_gcs_mode_change_ends_the_flight(px4, forward_onnx, empty_world, tmp_path):
    # PX4's GCS link: AUTO.LOITER (main 4, sub 3)
    gcs = GcsModeChange(PX4_GCS_URL, (MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3), PX4_MODES["AUTO.LOITER"],
                        above=PX4_ALT - 1.0)
    code, text, log = fly(px4, forward_onnx, empty_world, tmp_path / "px4-gcs.mcap", "--max-time", "60",
                          during=gcs, goal=FAR_OFFSET, alt=PX4_ALT)
    check_operator(code, text, log, gcs)


def test_px4_ground_rule_ends_a_dive_without_the_floor(px4, dive_onnx, empty_world, tmp_path):
    code, text, log = fly(px4, dive_onnx, empty_world, tmp_path / "px4-ground.mcap", "--max-time", "30",
                          "--set", "fly.floor=false", goal=FAR_OFFSET, alt=PX4_ALT)
    check_ground_rule(code, text, log)

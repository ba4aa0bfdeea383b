"""Goals as users give them: `--goal-gps` and `--mission`, converted through the autopilot's HOME_POSITION.

The route conversion alone (dprl_flight.fly.goals), then whole flights lock-step against the dprl-sitl vehicle
in-process (dprl_flight.eval.bridge_eval.fly_episode: the real Bridge, MAVLink both ways, no sockets), the mission
uploaded to the vehicle over its MAVLink server as a GCS uploads it."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dprl_flight import frames
from dprl_flight.config import FlyConfig
from dprl_flight.eval.bridge_eval import fly_episode
from dprl_flight.flightlog.reader import read_flight_log
from dprl_flight.fly.bridge import Bridge, ExitCode, FlyOptions
from dprl_flight.fly.clock import ManualClock
from dprl_flight.fly.depth import make_depth_source
from dprl_flight.fly.dialects import MAV
from dprl_flight.fly.goals import gps_to_local, mission_route
from dprl_flight.policy.runtime import PolicyRuntime
from dprl_flight.sim.world import load_world
from dprl_flight.sitl.telemetry import HOME_LAT, HOME_LON

from .conftest import WORLD
from .fake_link import FakeLink

HOME = (HOME_LAT, HOME_LON, 488.0, np.array([0.0, 0.0, 0.0]))  # lat, lon, AMSL, local ENU
FLY = FlyConfig(max_time=30.0, setup_timeout=30.0, land_timeout=30.0, align_tolerance_deg=3.0)


def latlon(north: float, east: float) -> tuple[float, float]:
    lat, lon = frames.ned_to_geodetic(north, east, HOME_LAT, HOME_LON)
    return float(lat), float(lon)


def item(seq, command, north=0.0, east=0.0, alt=5.0, frame=MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, zero=False):
    lat, lon = (0.0, 0.0) if zero else latlon(north, east)
    return SimpleNamespace(seq=seq, command=command, frame=frame, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)),
                           z=alt)


def test_a_gps_goal_is_north_east_of_home_plus_home_local_point():
    lat, lon = latlon(30.0, -12.0)
    home = (HOME_LAT, HOME_LON, 488.0, np.array([1.0, 2.0, -0.5]))
    np.testing.assert_allclose(gps_to_local(lat, lon, 5.0, home), [1.0 - 12.0, 2.0 + 30.0, 4.5], atol=0.02)


def test_a_mission_becomes_legs_in_order_with_its_end():
    items = [item(0, MAV.MAV_CMD_NAV_WAYPOINT, frame=MAV.MAV_FRAME_GLOBAL),  # ArduPilot's home item
             item(1, MAV.MAV_CMD_NAV_TAKEOFF, zero=True),
             item(2, MAV.MAV_CMD_NAV_WAYPOINT, 10, 0),
             item(3, MAV.MAV_CMD_NAV_WAYPOINT, 10, 10, alt=488.0 + 6.0, frame=MAV.MAV_FRAME_GLOBAL_INT),  # AMSL
             item(4, MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH, zero=True)]
    route = mission_route(items, HOME)
    assert [leg.seq for leg in route.legs] == [2, 3] and route.end == "rtl"
    np.testing.assert_allclose(route.legs[0].goal_enu, [0, 10, 5], atol=0.02)
    np.testing.assert_allclose(route.legs[1].goal_enu, [10, 10, 6], atol=0.02)
    assert len(route.skipped) == 2 and "home" in route.skipped[0] and "take-off" in route.skipped[1]
    land_here = mission_route(items[2:3] + [item(5, MAV.MAV_CMD_NAV_LAND, zero=True)], HOME)
    assert land_here.end == "land" and len(land_here.legs) == 1


@pytest.mark.parametrize("bad, text", [
    ([item(1, MAV.MAV_CMD_DO_SET_SERVO)], "mission item 1: command 183"),
    ([item(1, MAV.MAV_CMD_NAV_WAYPOINT, frame=MAV.MAV_FRAME_LOCAL_NED)], "mission item 1: frame 1"),
    ([item(1, MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH, zero=True), item(2, MAV.MAV_CMD_NAV_WAYPOINT, 5, 5)],
     "mission item 2: comes after the mission's end"),
    ([], "no waypoint"),
])
def test_a_mission_the_bridge_cannot_fly_is_refused_naming_the_item(bad, text):
    with pytest.raises(ValueError, match=text):
        mission_route(bad, HOME)


def test_a_gps_goal_flown_lockstep_through_the_bridge(forward_onnx, empty_world, tmp_path):
    lat, lon = latlon(15.0, 0.0)
    row = fly_episode(forward_onnx, load_world(empty_world), None, goal_gps=(lat, lon, 5.0), fly=FLY,
                      log_path=tmp_path / "gps.mcap")
    assert row["end"] == "success", row["output"][-3000:]
    log = read_flight_log(tmp_path / "gps.mcap")
    (home,) = log.events("home")
    assert f"{HOME_LAT:.7f}" in home["text"]
    assert "[0.0, 15.0, 5.0]" in log.events("route")[0]["text"]


class _GcsUpload:
    """Uploads `items` to the vehicle through its MAVLink server, as a GCS does (MISSION_COUNT, then each item it
    asks for); the server's answers go to the bridge's end of the link, which ignores them before the flight."""

    def __init__(self, items):
        self.items = items

    def __call__(self, vehicle):
        gcs = mavlink2.MAVLink(io.BytesIO(), srcSystem=250, srcComponent=190)
        vehicle.server.handle(gcs.mission_count_encode(1, 1, len(self.items), 0))
        for it in self.items:
            vehicle.server.handle(gcs.mission_item_int_encode(1, 1, it.seq, it.frame, it.command, 0, 1, 0, 0, 0, 0,
                                                              it.x, it.y, it.z, 0))
        assert len(vehicle.mission) == len(self.items)


def test_a_three_waypoint_mission_ending_in_rtl_flown_lockstep(forward_onnx, empty_world, tmp_path):
    items = [item(0, MAV.MAV_CMD_NAV_WAYPOINT, 10, 0), item(1, MAV.MAV_CMD_NAV_WAYPOINT, 10, 10),
             item(2, MAV.MAV_CMD_NAV_WAYPOINT, 0, 10), item(3, MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH, zero=True)]
    row = fly_episode(forward_onnx, load_world(empty_world), None, mission=True, fly=FLY, autopilot="px4",
                      prepare=_GcsUpload(items), log_path=tmp_path / "mission.mcap")
    assert row["exit_code"] == 0 and "returned home" in row["reason"], row["output"][-4000:]
    log = read_flight_log(tmp_path / "mission.mcap")
    phases = [e["phase"] for e in log.events("phase")]
    assert phases == ["CONNECT", "WAIT_POSITION", "TAKEOFF"] + ["ALIGN", "FLY"] * 3 + ["LAND"]
    reached = [e for e in log.events("mission") if "reached" in e["text"]]
    assert [e["seq"] for e in reached] == [0, 1]  # the last item's reach ends the route
    out = [m for _, m in log.messages("/mavlink/out")]
    assert [m["fields"]["seq"] for m in out if m["type"] == "MISSION_ITEM_REACHED"] == [0, 1, 2]
    assert [m["fields"]["seq"] for m in out if m["type"] == "MISSION_CURRENT"] == [0, 1, 2]
    assert any("home, landed and disarmed" in e["text"] for e in log.events("landing"))
    x, y, z = row["final_position"]
    assert np.hypot(x, y) < 1.0 and z < 0.1  # RTL brought it home and landed


def test_a_mission_waypoint_inside_an_obstacle_is_refused_before_arming(forward_onnx):
    world = load_world(WORLD)
    c = world.cylinders[0]
    items = [item(0, MAV.MAV_CMD_NAV_WAYPOINT, float(c[1]), float(c[0]))]  # the first cylinder's centre (N = y)
    row = fly_episode(forward_onnx, world, None, mission=True, fly=FLY, prepare=_GcsUpload(items))
    assert row["exit_code"] == int(ExitCode.USAGE) and "mission item 0" in row["reason"], row["reason"]
    assert "inside obstacle 0" in row["reason"] and "armed" not in row["output"].split("TAKEOFF")[0][-200:]
    assert "TAKEOFF" not in row["output"]


def test_a_gps_goal_without_a_home_position_is_refused(actor_onnx, tmp_path):
    clock = ManualClock()
    link = FakeLink(clock)
    link.request_message = lambda msg_id: None  # an autopilot that never answers HOME_POSITION
    runtime = PolicyRuntime(actor_onnx)
    world = load_world(WORLD)
    opts = FlyOptions(mavlink="fake", policy=actor_onnx, goal_enu=None, goal_gps=(HOME_LAT, HOME_LON, 5.0),
                      world=world, fly=FLY, out=io.StringIO())
    bridge = Bridge(opts, runtime, make_depth_source("sim", runtime.cfg, world, clock=clock), None, link=link,
                    clock=clock)
    summary = bridge.run()
    assert summary.exit_code is ExitCode.USAGE and "home position is unknown" in summary.reason
    assert not link.armed and not link.setpoints

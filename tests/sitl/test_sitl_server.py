"""The SITL's MAVLink server (dprl_flight.sitl.server.MavlinkServer) on its own, over a real loopback UDP socket.

Each test attaches a server listening on 127.0.0.1 (udpin) to an in-process SitlVehicle and talks to it with a plain
pymavlink udpout client; the test drives the loop itself (poll, advance the vehicle, send what is due), so simulated
time is deterministic. Every wait is bounded (a few seconds) and both sockets are closed at the end.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil

from dprl_flight import frames
from dprl_flight.config import Config
from dprl_flight.sitl import MavlinkServer, SitlVehicle

MAV = mavutil.mavlink
ACCEPTED, FAILED = MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_FAILED


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Loop:
    """A vehicle, its server on a loopback port and a GCS client; `pump` runs the server side by hand."""

    def __init__(self, autopilot: str = "ardupilot"):
        self.lines: list[str] = []
        self.seen: list = []  # every message the client received through receive()
        self.vehicle = SitlVehicle(Config(), None, autopilot, None, ekf_delay=0.2, rate=50.0,
                                   out=self.lines.append)
        self.port = free_udp_port()
        self.server = MavlinkServer(self.vehicle, f"udpin:127.0.0.1:{self.port}")
        self.client = None
        try:
            self.client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}", source_system=255,
                                                     source_component=190)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        try:
            if self.client is not None:
                self.client.close()
        finally:
            self.server.close()

    def pump(self, sim_seconds: float = 0.0) -> None:
        """Receive and handle what is pending, then advance the vehicle `sim_seconds`, sending what is due."""
        self.server.poll()
        for _ in range(int(round(sim_seconds / self.vehicle.dt))):
            self.vehicle.advance(self.vehicle.dt)
            self.server.send_due()
            self.server.poll()

    def receive(self, kind: str, pred=lambda m: True, timeout: float = 3.0):
        """The first `kind` message matching `pred` the client receives within `timeout` (wall) seconds, or None;
        the server polls meanwhile; every message received is also appended to `seen`."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump()
            msg = self.client.recv_match(blocking=True, timeout=0.02)
            if msg is None:
                continue
            self.seen.append(msg)
            if msg.get_type() == kind and pred(msg):
                return msg
        return None

    def wait_for(self, pred, timeout: float = 3.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump()
            if pred():
                return True
            time.sleep(0.005)
        return pred()

    def command(self, command: int, *params: float, target: int = 1, timeout: float = 3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.client.mav.command_long_send(target, 1, command, 0, *p)
        ack = self.receive("COMMAND_ACK", lambda m: m.command == command, timeout)
        return None if ack is None else ack.result


@pytest.fixture
def loop():
    lp = Loop()
    try:
        yield lp
    finally:
        lp.close()


def test_mode_arm_and_command_int_takeoff_are_acked_and_reach_the_vehicle(loop):
    v = loop.vehicle
    loop.client.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert loop.wait_for(lambda: loop.server.gcs_sysid == 255)
    assert loop.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == FAILED  # before the EKF: refused
    assert any("PreArm:" in line for line in loop.lines) and not v.state.armed
    loop.pump(0.3)  # past the EKF delay
    assert loop.command(MAV.MAV_CMD_DO_SET_MODE, 1, 4) == ACCEPTED  # GUIDED
    assert v.state.mode == "GUIDED"
    assert loop.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert v.state.armed and v.state.landed
    # NAV_TAKEOFF as a COMMAND_INT: param7 is its z
    loop.client.mav.command_int_send(1, 1, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0,
                                     0, 0, 0, 0, 0, 0, 3.0)
    ack = loop.receive("COMMAND_ACK", lambda m: m.command == MAV.MAV_CMD_NAV_TAKEOFF)
    assert ack is not None and ack.result == ACCEPTED
    assert v.control == "takeoff" and v.takeoff_altitude == pytest.approx(v.home[2] + 3.0)
    loop.pump(1.0)
    assert not v.state.landed and v.position[2] > v.home[2] + 0.3
    assert loop.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0) == FAILED  # flying: no disarm without force
    assert v.state.armed


def test_set_mode_message_and_a_velocity_setpoint(loop):
    v = loop.vehicle
    loop.pump(0.3)
    # ArduPilot answers the SET_MODE message with a COMMAND_ACK whose command is the message id (11)
    loop.client.mav.set_mode_send(1, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    ack = loop.receive("COMMAND_ACK", lambda m: m.command == MAV.MAVLINK_MSG_ID_SET_MODE)
    assert ack is not None and ack.result == ACCEPTED and v.state.mode == "GUIDED"
    # LOCAL_NED velocity + yaw rate (type_mask 1479): the vehicle gets it in the world frame (ENU)
    loop.client.mav.set_position_target_local_ned_send(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, 1479, 0, 0, 0,
                                                       1.0, 2.0, -0.5, 0, 0, 0, 0, 0.3)
    assert loop.wait_for(lambda: v.control == "velocity")
    np.testing.assert_allclose(v.velocity_command[:3], frames.ned_to_enu([1.0, 2.0, -0.5]))
    assert v.velocity_command[3] == pytest.approx(float(frames.yaw_rate_ned_to_enu(0.3)))
    assert v.last_velocity_setpoint_time == pytest.approx(v.time)
    # a position-only setpoint (3576) in LOCAL_NED: a target point
    loop.client.mav.set_position_target_local_ned_send(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, 3576, 3.0, 4.0, -6.0,
                                                       0, 0, 0, 0, 0, 0, 0, 0)
    assert loop.wait_for(lambda: v.control == "position")
    np.testing.assert_allclose(v.position_target, frames.ned_to_enu([3.0, 4.0, -6.0]))


def test_messages_for_another_system_are_ignored(loop):
    v = loop.vehicle
    loop.pump(0.3)
    assert loop.command(MAV.MAV_CMD_DO_SET_MODE, 1, 4, target=7, timeout=0.5) is None  # not ours: no ACK
    assert v.state.mode == "STABILIZE"
    loop.client.mav.set_mode_send(7, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    assert loop.receive("COMMAND_ACK", timeout=0.5) is None and v.state.mode == "STABILIZE"
    # broadcast (target 0) is ours: the HEARTBEAT asked for, then the ACK (no stream is sent while time stands still)
    loop.seen.clear()
    assert loop.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HEARTBEAT, target=0) == ACCEPTED
    hbs = [m for m in loop.seen if m.get_type() == "HEARTBEAT"]
    assert len(hbs) == 1 and hbs[0].autopilot == MAV.MAV_AUTOPILOT_ARDUPILOTMEGA and hbs[0].custom_mode == 0


def test_stream_interval_params_and_a_bad_datagram(loop):
    loop.pump(0.3)
    assert loop.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_ATTITUDE, 100_000) == ACCEPTED
    assert loop.server.streams[MAV.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(0.1)
    assert loop.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000) == FAILED
    loop.pump(1.0)  # one simulated second at 10 Hz
    stamps = []
    while (m := loop.client.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)) is not None:
        stamps.append(m.time_boot_ms)
    assert 9 <= len(stamps) <= 11 and 90 <= np.median(np.diff(stamps)) <= 110, stamps
    # PARAM_SET answers PARAM_VALUE with the new value
    loop.client.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 5.0, MAV.MAV_PARAM_TYPE_REAL32)
    pv = loop.receive("PARAM_VALUE", lambda m: m.param_id == "GUID_TIMEOUT")
    assert pv is not None and pv.param_value == pytest.approx(5.0)
    assert loop.vehicle.rules.params["GUID_TIMEOUT"] == 5.0
    # a garbage datagram is counted and dropped on its own; the next message is handled
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
        junk.sendto(b"\xfd" + bytes(range(40)), ("127.0.0.1", loop.port))
    assert loop.wait_for(lambda: loop.server.conn.stats["datagrams_dropped"] >= 1)
    assert loop.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_SYS_STATUS) == ACCEPTED

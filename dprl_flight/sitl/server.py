"""The SITL vehicle's MAVLink server: the link, what is received, what is sent and when.

`MavlinkServer` owns the connection (dprl_flight.fly.transport: each datagram parsed on its own, streams
resynchronised, every drop counted; or a pymavlink connection passed in), dispatches each received message
(COMMAND_LONG / COMMAND_INT, SET_MODE, SET_POSITION_TARGET_LOCAL_NED, REQUEST_DATA_STREAM, PARAM_*), answers with
COMMAND_ACK / PARAM_VALUE / MESSAGE_INTERVAL, schedules the telemetry streams (HEARTBEAT included) on simulated time
and runs the real-time loop. Without a link, what it sends is appended to `sent` (tests).

It drives the vehicle (dprl_flight.sitl.vehicle.SitlVehicle) only through a small interface: `arm(force)`,
`disarm(reason, force)`, `request_mode(mode, reason)`, `request_takeoff(param7)`, `note_setpoint()` and
`accept_setpoint(...)` (a setpoint already in the world frame), `advance(dt)`, `log`, and the state that telemetry
reads (dprl_flight.sitl.telemetry). The MAVLink frames are converted here, with dprl_flight.frames: the vehicle is
ENU inside.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from dprl_flight import frames
from dprl_flight.fly.dialects import MAV
from dprl_flight.sitl import telemetry
from dprl_flight.sitl.rules import STREAM_GROUPS

if TYPE_CHECKING:
    from dprl_flight.sitl.vehicle import SitlVehicle

__all__ = ["MavlinkServer", "TYPE_MASK_POSITION", "FORCE_MAGIC", "KNOWN_MESSAGES"]

# From pymavlink (MAV.*), as in the bridge; only the project's own numbers are defined here.
FORCE_MAGIC = 21196  # param2 of ARM_DISARM that skips the checks (both autopilots)

KNOWN_MESSAGES = tuple(getattr(MAV, f"MAVLINK_MSG_ID_{name}") for name in (
    "HEARTBEAT", "SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "VFR_HUD",
    "AUTOPILOT_VERSION", "HOME_POSITION", "EXTENDED_SYS_STATE"))

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (a set bit means "ignore this field").
IGNORE_POS = MAV.POSITION_TARGET_TYPEMASK_X_IGNORE | MAV.POSITION_TARGET_TYPEMASK_Y_IGNORE | \
    MAV.POSITION_TARGET_TYPEMASK_Z_IGNORE
IGNORE_VEL = MAV.POSITION_TARGET_TYPEMASK_VX_IGNORE | MAV.POSITION_TARGET_TYPEMASK_VY_IGNORE | \
    MAV.POSITION_TARGET_TYPEMASK_VZ_IGNORE
IGNORE_ACC = MAV.POSITION_TARGET_TYPEMASK_AX_IGNORE | MAV.POSITION_TARGET_TYPEMASK_AY_IGNORE | \
    MAV.POSITION_TARGET_TYPEMASK_AZ_IGNORE
IGNORE_YAW, IGNORE_YAW_RATE = MAV.POSITION_TARGET_TYPEMASK_YAW_IGNORE, MAV.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
TYPE_MASK_POSITION = IGNORE_VEL | IGNORE_ACC | IGNORE_YAW | IGNORE_YAW_RATE  # position only
assert TYPE_MASK_POSITION == 3576


class MavlinkServer:
    """The MAVLink endpoint of one SitlVehicle.

    `poll()` receives and handles everything pending, `handle(msg)` applies one received pymavlink message,
    `send_due()` sends the streams that are due at the vehicle's simulated time, `run(max_time)` is the real-time
    loop (poll, advance the vehicle, send), `close()` closes the link. A vehicle talks through one server:
    constructing one attaches it (`vehicle.server`), so the vehicle's STATUSTEXTs go out through it.

    `connection_string=None` and no `connection`: no link, outgoing messages are appended to `self.sent`.
    """

    def __init__(self, vehicle: "SitlVehicle", connection_string: str | None = None, *, connection=None):
        self.vehicle = vehicle
        self.sysid = int(vehicle.sysid)
        self.gcs_sysid: int | None = None
        self._stop = False
        # telemetry: message id -> interval (s), and when each is next due (simulated time)
        self.streams: dict[int, float] = {MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0, MAV.MAVLINK_MSG_ID_SYS_STATUS: 1.0}
        for mid, hz in vehicle.rules.default_streams.items():
            self.streams[mid] = 1.0 / hz
        self._next_due: dict[int, float] = {mid: 0.0 for mid in self.streams}

        self.sent: list = []
        self.conn = connection
        if self.conn is None and connection_string is not None:
            # dprl_flight.fly.transport: each datagram parsed on its own (garbage costs only that datagram), streams
            # resynchronised; a bad connection string is a ValueError naming --mavlink
            from dprl_flight.fly.transport import open_transport

            self.conn = open_transport(connection_string, self.sysid, 1)
        self._upload: dict | None = None  # a mission upload in progress: its count and the items so far
        self._link_reported: dict | None = None
        self._link_reported_at = -math.inf
        if self.conn is not None:
            self.mav = self.conn.mav
        else:
            from pymavlink import mavutil

            self.mav = mavutil.mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        vehicle.server = self

    def log(self, text: str) -> None:
        self.vehicle.log(text)

    # ---------------------------------------------------------------------------------------------- receiving
    def poll(self, max_messages: int = 500) -> int:
        """Receive and handle every pending message (non-blocking); returns how many were handled."""
        if self.conn is None:
            return 0
        if not hasattr(self.conn, "receive"):  # a pymavlink connection passed in by the caller
            return self._poll_pymavlink(max_messages)
        n = 0
        try:
            packets = self.conn.receive(max_messages)
        except Exception as exc:  # a broken link must never stop the vehicle
            self.log(f"receive error ignored: {exc!r}")
            return 0
        for packet in packets:
            for msg in packet.messages:
                try:
                    self.handle(msg)
                except Exception as exc:
                    self.log(f"error handling {msg.get_type()} ignored: {exc!r}")
                n += 1
        self._report_link()
        return n

    def _report_link(self, period: float = 5.0) -> None:
        """One log line, at most every `period` wall seconds, when the link dropped something since the last."""
        stats = getattr(self.conn, "stats", None)
        if not stats or not stats.get("bytes_dropped"):
            return
        drops = {k: v for k, v in stats.items() if k != "frames"}
        if drops == self._link_reported:
            return
        now = time.monotonic()
        if now - self._link_reported_at < period:
            return
        self._link_reported, self._link_reported_at = drops, now
        self.log(f"link: {stats['datagrams_dropped']} bad datagrams, {stats['bytes_dropped']} B dropped, "
                 f"{stats['frames_dropped']} bad frames, {stats['frames']} frames received")

    def _poll_pymavlink(self, max_messages: int) -> int:
        n = 0
        for _ in range(max_messages):
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception as exc:  # a malformed datagram must never stop the vehicle
                self.log(f"receive error ignored: {exc!r}")
                continue
            if msg is None:
                break
            try:
                self.handle(msg)
            except Exception as exc:
                self.log(f"error handling {msg.get_type()} ignored: {exc!r}")
            n += 1
        return n

    def _for_us(self, msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self.sysid)

    def handle(self, msg) -> None:
        """Apply one received pymavlink message."""
        v = self.vehicle
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if kind == "HEARTBEAT":
            if msg.type == MAV.MAV_TYPE_GCS and self.gcs_sysid is None:
                self.gcs_sysid = msg.get_srcSystem()
                self.log(f"GCS sysid {self.gcs_sysid} connected")
            return
        if not self._for_us(msg):
            return
        if kind == "COMMAND_LONG":
            self._command_ack(msg.command, self._handle_command(
                msg.command, msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7))
        elif kind == "COMMAND_INT":
            self._command_ack(msg.command, self._handle_command(
                msg.command, msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z))
        elif kind == "SET_MODE":
            mode = v.rules.mode_from_custom(msg.custom_mode) if msg.base_mode & 1 else None
            result = v.request_mode(mode, "SET_MODE")
            self._command_ack(v.rules.set_mode_ack_command, result)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(msg)
        elif kind == "REQUEST_DATA_STREAM":
            group = STREAM_GROUPS.get(msg.req_stream_id, ())
            for mid in group:
                self._set_interval(mid, 1.0 / msg.req_message_rate if msg.start_stop and msg.req_message_rate > 0
                                   else None)
        elif kind.startswith("MISSION_"):
            self._handle_mission(msg)
        elif kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(v.rules.params):
                self._send_param(name, i)
        elif kind == "PARAM_REQUEST_READ":
            name = _text(msg.param_id)
            names = list(v.rules.params)
            if name not in v.rules.params and 0 <= msg.param_index < len(names):
                name = names[msg.param_index]
            if name in v.rules.params:
                self._send_param(name, names.index(name))
        elif kind == "PARAM_SET":
            name = _text(msg.param_id)
            if name in v.rules.params and math.isfinite(msg.param_value):
                v.rules.params[name] = float(msg.param_value)
                self.log(f"param {name} = {msg.param_value:g}")
                self._send_param(name, list(v.rules.params).index(name))

    def _handle_mission(self, msg) -> None:
        """The mission protocol (missions only, mission_type 0), as a GCS such as QGroundControl speaks it: upload
        (MISSION_COUNT, then each MISSION_ITEM_INT asked for with MISSION_REQUEST_INT, MISSION_ACK accepted),
        download (MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT / MISSION_REQUEST -> MISSION_ITEM_INT),
        MISSION_CLEAR_ALL. The vehicle keeps the items as uploaded (ArduPilot's item 0 is home); it does not fly them."""
        v, kind = self.vehicle, msg.get_type()
        if getattr(msg, "mission_type", 0) != MAV.MAV_MISSION_TYPE_MISSION:
            self._send(self.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                   MAV.MAV_MISSION_UNSUPPORTED, msg.mission_type))
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "MISSION_COUNT":
            self._upload = {"count": int(msg.count), "items": []}
            if msg.count == 0:
                self._finish_upload(src)
            else:
                self._send(self.mav.mission_request_int_encode(*src, 0, 0))
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and getattr(self, "_upload", None) is not None:
            items = self._upload["items"]
            if msg.seq == len(items):
                scale = 1 if kind == "MISSION_ITEM_INT" else 1e7  # MISSION_ITEM: float degrees
                items.append({"seq": int(msg.seq), "frame": int(msg.frame), "command": int(msg.command),
                              "params": [msg.param1, msg.param2, msg.param3, msg.param4],
                              "x": int(round(msg.x * scale)), "y": int(round(msg.y * scale)), "z": float(msg.z)})
            if len(items) == self._upload["count"]:
                self._finish_upload(src)
            else:
                self._send(self.mav.mission_request_int_encode(*src, len(items), 0))
        elif kind == "MISSION_REQUEST_LIST":
            self._send(self.mav.mission_count_encode(*src, len(v.mission), 0))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if 0 <= msg.seq < len(v.mission):
                it = v.mission[msg.seq]
                self._send(self.mav.mission_item_int_encode(*src, it["seq"], it["frame"], it["command"], 0, 1,
                                                            *it["params"], it["x"], it["y"], it["z"], 0))
        elif kind == "MISSION_CLEAR_ALL":
            v.mission = []
            self._send(self.mav.mission_ack_encode(*src, MAV.MAV_MISSION_ACCEPTED, 0))
        elif kind == "MISSION_SET_CURRENT":
            self._send(self.mav.mission_current_encode(int(msg.seq)))

    def _finish_upload(self, src) -> None:
        self.vehicle.mission = self._upload["items"]
        self._upload = None
        self.log(f"mission of {len(self.vehicle.mission)} items uploaded")
        self._send(self.mav.mission_ack_encode(*src, MAV.MAV_MISSION_ACCEPTED, 0))

    def _handle_command(self, command, p1, p2, p3, p4, p5, p6, p7) -> int:
        v = self.vehicle
        d = v.rules
        if command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(round(p2)) == FORCE_MAGIC
            if int(round(p1)) == 1:
                return v.arm(force)
            if int(round(p1)) == 0:
                return v.disarm("command", force)
            return MAV.MAV_RESULT_DENIED
        if command == MAV.MAV_CMD_DO_SET_MODE:
            return v.request_mode(d.mode_from_do_set_mode(p1, p2, p3), "DO_SET_MODE")
        if command == MAV.MAV_CMD_NAV_TAKEOFF:
            return v.request_takeoff(p7)
        if command == MAV.MAV_CMD_NAV_LAND:
            return v.request_mode("LAND" if d.name == "ardupilot" else "AUTO.LAND", "NAV_LAND")
        if command == MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return v.request_mode("RTL" if d.name == "ardupilot" else "AUTO.RTL", "NAV_RETURN_TO_LAUNCH")
        if command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(p1), p2
            if mid not in KNOWN_MESSAGES:
                return MAV.MAV_RESULT_FAILED
            if interval_us < 0:
                self._set_interval(mid, None)
            elif interval_us == 0:
                hz = {MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0, MAV.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
                      **d.default_streams}.get(mid, 4.0)
                self._set_interval(mid, 1.0 / hz)
            else:
                self._set_interval(mid, max(interval_us / 1e6, v.dt))
            return MAV.MAV_RESULT_ACCEPTED
        if command == MAV.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p1)
            interval = self.streams.get(mid)
            self._send(self.mav.message_interval_encode(mid, -1 if interval is None else int(interval * 1e6)))
            return MAV.MAV_RESULT_ACCEPTED
        if command in (MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            capabilities = command == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
            mid = MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION if capabilities else int(p1)
            msg = telemetry.build(v, mid, self.mav) if mid in KNOWN_MESSAGES else None
            if msg is None:
                return MAV.MAV_RESULT_FAILED
            self._send(msg)
            return MAV.MAV_RESULT_ACCEPTED
        return MAV.MAV_RESULT_UNSUPPORTED

    def _handle_setpoint(self, msg) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: checked against the dialect, converted to the world frame (ENU), handed
        to the vehicle."""
        v = self.vehicle
        if not v.note_setpoint():  # counted for the setpoint-stream rules in every mode; honoured only in some
            return
        frame, mask = msg.coordinate_frame, msg.type_mask
        if frame not in v.rules.setpoint_frames:
            self.log(f"setpoint ignored: frame {frame} unsupported")
            return
        use_pos = (mask & IGNORE_POS) != IGNORE_POS
        use_vel = (mask & IGNORE_VEL) != IGNORE_VEL
        use_yaw = not mask & IGNORE_YAW
        use_rate = not mask & IGNORE_YAW_RATE
        if not use_pos and not use_vel:
            self.log(f"setpoint ignored: type_mask {mask} has neither position nor velocity")
            return
        yaw = v.yaw
        body = frame in (MAV.MAV_FRAME_BODY_NED, MAV.MAV_FRAME_BODY_OFFSET_NED)

        def to_world(ned) -> np.ndarray:  # a NED vector in the setpoint's frame -> world ENU
            if body:  # heading-rotated (gravity-aligned) body frame, as measured on ArduCopter
                return frames.heading_to_world(frames.body_ned_to_heading(ned), yaw)
            return frames.ned_to_enu(ned)

        vel = to_world([msg.vx, msg.vy, msg.vz]) if use_vel else np.zeros(3)
        if not np.all(np.isfinite(vel)):
            return
        yaw_target = None
        if use_yaw and math.isfinite(msg.yaw):
            if frame == MAV.MAV_FRAME_BODY_OFFSET_NED:  # yaw relative to the current heading (NED: clockwise)
                yaw_target = float(frames.wrap_angle(yaw + frames.yaw_rate_ned_to_enu(msg.yaw)))
            else:
                yaw_target = float(frames.yaw_ned_to_enu(msg.yaw))
        rate = float(frames.yaw_rate_ned_to_enu(msg.yaw_rate)) if use_rate and math.isfinite(msg.yaw_rate) else 0.0
        position = None
        if use_pos:
            xyz = [msg.x, msg.y, msg.z]
            if frame == MAV.MAV_FRAME_LOCAL_NED:
                position = frames.ned_to_enu(xyz)
            else:  # offsets from the current position
                position = v.position + to_world(xyz)
        v.accept_setpoint(vel, rate, yaw=yaw_target, position=position, use_velocity=use_vel)

    # ---------------------------------------------------------------------------------------------- sending
    def _send(self, msg) -> None:
        if self.conn is None:
            self.sent.append(msg)
            if len(self.sent) > 10_000:
                del self.sent[:5_000]
            return
        try:
            self.conn.mav.send(msg)
        except OSError:
            pass  # no peer yet / unreachable: UDP semantics, keep flying

    def send_statustext(self, severity: int, text: str) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def _command_ack(self, command: int, result: int) -> None:
        self._send(self.mav.command_ack_encode(command, result))

    def _send_param(self, name: str, index: int) -> None:
        params = self.vehicle.rules.params
        self._send(self.mav.param_value_encode(name.encode()[:16], float(params[name]), MAV.MAV_PARAM_TYPE_REAL32,
                                               len(params), index))

    def _set_interval(self, mid: int, interval: float | None) -> None:
        if interval is None:
            self.streams.pop(mid, None)
            self._next_due.pop(mid, None)
        else:
            self.streams[mid] = float(interval)
            self._next_due[mid] = self.vehicle.time
        self.log(f"stream {mid}: " + ("off" if interval is None else f"{1.0 / interval:g} Hz"))

    def send_due(self) -> None:
        """Send every stream whose interval has elapsed at the vehicle's simulated time."""
        now = self.vehicle.time
        for mid, interval in list(self.streams.items()):
            due = self._next_due.get(mid, now)
            if now + 1e-9 >= due:
                self._next_due[mid] = due + interval if now - due < interval else now + interval
                msg = telemetry.build(self.vehicle, mid, self.mav)
                if msg is not None:
                    self._send(msg)

    # ---------------------------------------------------------------------------------------------- main loop
    def stop(self) -> None:
        """Ask run() to return after the current step (signal-handler safe)."""
        self._stop = True

    def run(self, max_time: float | None = None) -> None:
        """Fixed-rate loop: receive, step, send, sleep to keep simulated time = wall time * speedup.

        `max_time`: wall-clock seconds after which it returns (None: until stop())."""
        v = self.vehicle
        wall_dt = v.dt / v.speedup
        t0 = time.monotonic()
        n = 0
        while not self._stop:
            self.poll()
            v.advance(v.dt)
            self.send_due()
            n += 1
            now = time.monotonic()
            if max_time is not None and now - t0 >= max_time:
                self.log(f"max time {max_time:g} s reached")
                break
            delay = t0 + n * wall_dt - now
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:  # far behind (machine busy): resynchronise instead of racing to catch up
                t0 = now - n * wall_dt
        self.log(f"stopped: {v.state_text()}")

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass


def _text(value) -> str:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    return str(value).split("\x00", 1)[0]

"""The MAVLink link to the autopilot: connection, vehicle-state tracking and the commands the bridge sends.

Everything crossing the wire is NED; the vehicle state kept here is converted to the simulator's ENU world frame
by dprl_flight.frames on arrival, and setpoints are converted on departure, so the rest of the bridge never sees NED.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from dprl_flight import frames
from dprl_flight.fly.dialects import MAV, TYPE_MASK_VELOCITY_YAW_RATE, Dialect, dialect_for
from dprl_flight.fly.transport import open_transport, parse_endpoint

# The bridge identifies itself as an onboard computer (MAV_COMP_ID_ONBOARD_COMPUTER) of the GCS system id.
BRIDGE_SYSID, BRIDGE_COMPID = 255, 191


ATTITUDE_HISTORY = 256  # attitudes kept (~12 s at the 20 Hz asked for): well past any camera's latency
ATTITUDE_HISTORY_SLACK_S = 0.1  # a frame stamped this much before the oldest attitude still gets that one


@dataclass
class VehicleState:
    """What the autopilot reported last, ENU; times are the link's clock() at arrival (0: never)."""

    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw: float = float("nan")
    yaw_rate: float = float("nan")
    roll: float = float("nan")  # rad, positive right side down (ATTITUDE's, the backends' convention)
    pitch: float = float("nan")  # rad, positive nose up
    armed: bool = False
    custom_mode: int = -1
    mode: str = "?"
    system_status: int = 0
    landed_state: int = 0  # EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE_*; 0: undefined / never received)
    t_heartbeat: float = 0.0
    t_position: float = 0.0
    t_attitude: float = 0.0
    t_landed_state: float = 0.0
    time_boot_ms: int | None = None  # the autopilot's time_boot_ms of the last LOCAL_POSITION_NED
    home: tuple | None = None  # HOME_POSITION: (lat deg, lon deg, alt m AMSL, local position ENU (3,)); None: unknown
    statustext: list = field(default_factory=list)  # (t, severity, text)
    # (t, roll, pitch, yaw) of the last ATTITUDE_HISTORY attitudes: a real camera's frame is captured before it
    # arrives, and a body-fixed camera looked where the vehicle pointed then (attitude_at)
    attitude_history: deque = field(default_factory=lambda: deque(maxlen=ATTITUDE_HISTORY))

    def note_attitude(self, t: float) -> None:
        self.attitude_history.append((t, self.roll, self.pitch, self.yaw))

    def attitude_at(self, t: float) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) rad at time `t` (this state's clock): interpolated between the two attitudes around it
        (yaw the short way round); the newest when `t` is after it or there is no history; None when `t` is older
        than the history by more than ATTITUDE_HISTORY_SLACK_S, or no finite attitude is known."""
        h = self.attitude_history
        if not h or t >= h[-1][0]:
            now = (self.roll, self.pitch, self.yaw)
            return now if all(np.isfinite(now)) else None
        if t < h[0][0]:
            return h[0][1:] if h[0][0] - t <= ATTITUDE_HISTORY_SLACK_S else None
        times = [e[0] for e in h]
        i = int(np.searchsorted(times, t, side="right"))  # h[i-1].t <= t < h[i].t
        (t0, r0, p0, y0), (t1, r1, p1, y1) = h[i - 1], h[i]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        yaw = float(frames.wrap_angle(y0 + w * frames.wrap_angle(y1 - y0)))
        return (r0 + w * (r1 - r0), p0 + w * (p1 - p0), yaw)

    @property
    def t_state(self) -> float:
        """Age reference of the state the policy sees: the older of position and attitude."""
        return min(self.t_position, self.t_attitude)

    def attitude(self):
        """(roll, pitch) rad as reported, or None before a finite ATTITUDE."""
        if not (np.isfinite(self.roll) and np.isfinite(self.pitch)):
            return None
        return (self.roll, self.pitch)

    def pose(self):
        if not (np.all(np.isfinite(self.position)) and np.isfinite(self.yaw)):
            return None
        return (*self.position, self.yaw)


class MavLink:
    """One MAVLink connection to one autopilot: the first system and component that sends an autopilot HEARTBEAT
    (ArduPilot or PX4, a vehicle type), and on UDP the address it came from.

    Only that component's HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE, EXTENDED_SYS_STATE, COMMAND_ACK and STATUSTEXT
    reach `state` and
    `acks`; other systems' and components' messages are counted as `stats["foreign_ignored"]`, datagrams from other
    addresses as `stats["peers_ignored"]`. Each datagram is parsed on its own and a serial / TCP stream
    resynchronises (dprl_flight.fly.transport), so garbage costs at most the datagram or the bytes it occupies.

    `clock` stamps everything (state arrival times, our heartbeat period, `wait` deadlines, setpoint time_boot_ms);
    `sleep` is what `wait` sleeps with between polls. Both can be replaced to run the bridge lock-step.
    """

    clock = staticmethod(time.monotonic)  # class defaults, so that a link built without __init__ still works
    sleep = staticmethod(time.sleep)
    stats_log_period = 1.0  # at most one "link" event per this many seconds (of `clock`), when counters changed

    def __init__(self, url: str, log=None, clock=time.monotonic, sleep=time.sleep, transport=None):
        """`transport`: an open one (fly.transport.memory_pair's, for lock-step runs) instead of opening `url`."""
        if transport is not None:
            self.conn = transport
        else:
            endpoint = parse_endpoint(url)  # ValueError naming --mavlink, before anything is opened
            try:
                self.conn = open_transport(endpoint.url, BRIDGE_SYSID, BRIDGE_COMPID)
            except Exception as exc:  # OSError (bind, resolve, connect), serial.SerialException
                raise ValueError(f"--mavlink {url!r}: cannot open ({exc})") from None
        self.url = url
        self.log = log
        self.clock = clock
        self.sleep = sleep
        self.target_system: int | None = None
        self.target_component = 1
        self.dialect: Dialect | None = None
        self.state = VehicleState()
        self.acks: dict[int, int] = {}  # command id -> last MAV_RESULT
        self.mission_inbox: list = []  # MISSION_* messages from the autopilot, for download_mission
        self.foreign_ignored = 0
        self.peers_ignored = 0
        self.last_heartbeat_sent = -float("inf")
        self._stats_logged: dict | None = None
        self._stats_logged_at = -float("inf")
        self.on_idle = None  # called on every poll of `wait` (the bridge's PX4 setpoint stream)

    # ------------------------------------------------------------------------------------------ counters

    @property
    def stats(self) -> dict[str, int]:
        """bytes_dropped, frames_dropped (bad CRC / header / unknown id), datagrams_dropped (datagrams with dropped
        bytes), foreign_ignored (messages of other systems / components), peers_ignored (datagrams from addresses
        other than the autopilot's), frames (valid frames received)."""
        return {**self.conn.stats, "foreign_ignored": self.foreign_ignored, "peers_ignored": self.peers_ignored}

    def stats_line(self) -> str:
        s = self.stats
        return (f"link: {s['datagrams_dropped']} bad datagrams, {s['bytes_dropped']} B dropped, "
                f"{s['frames_dropped']} bad frames, {s['foreign_ignored']} foreign, {s['peers_ignored']} strangers")

    def _log_stats(self, force: bool = False) -> None:
        if self.log is None:
            return
        s = self.stats
        s.pop("frames")
        if s == (self._stats_logged or {k: 0 for k in s}):
            return
        now = self.clock()
        if not force and now - self._stats_logged_at < self.stats_log_period:
            return
        self._stats_logged, self._stats_logged_at = s, now
        try:
            self.log.event(time.time_ns(), "link", self.stats_line(), **s)
        except Exception:  # a closed log must not end the flight
            pass

    # ------------------------------------------------------------------------------------------ receiving

    def poll(self) -> None:
        """Read everything that has arrived (non-blocking) and update the vehicle state."""
        for packet in self.conn.receive():
            if self.conn.is_stranger(packet.addr):
                self.peers_ignored += 1
                continue
            for msg in packet.messages:
                self._handle(msg, packet.addr)
        self._log_stats()

    def _handle(self, msg, addr=None) -> None:
        kind = msg.get_type()
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self.target_system is None:
            if kind == "HEARTBEAT" and _is_autopilot(msg):
                self.target_system, self.target_component = src, comp
                self.dialect = dialect_for(msg.autopilot)
                if addr is not None:
                    self.conn.lock_peer(addr)
            else:
                return  # nothing is ours before the autopilot has introduced itself
        if src != self.target_system or comp != self.target_component:
            self.foreign_ignored += 1  # a second GCS, a camera, another component of the vehicle: not the autopilot
            return
        if msg.get_msgbuf()[0] == 0xFD:
            self.conn.mav.mavlink1 = False  # the autopilot speaks MAVLink 2: so do we
        if self.log is not None:
            self.log.mavlink(time.time_ns(), "in", kind, _fields(msg), bytes(msg.get_msgbuf()))
        now = self.clock()
        s = self.state
        if kind == "HEARTBEAT":
            s.t_heartbeat = now
            s.armed = bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
            s.custom_mode = msg.custom_mode
            s.mode = self.dialect.mode_name(msg.custom_mode)
            s.system_status = msg.system_status
        elif kind == "LOCAL_POSITION_NED":
            s.position = frames.ned_to_enu([msg.x, msg.y, msg.z])
            s.velocity = frames.ned_to_enu([msg.vx, msg.vy, msg.vz])
            s.t_position = now
            s.time_boot_ms = int(msg.time_boot_ms)
        elif kind == "ATTITUDE":
            s.roll, s.pitch, s.yaw = (float(a) for a in frames.attitude_ned_to_enu([msg.roll, msg.pitch, msg.yaw]))
            s.yaw_rate = float(frames.yaw_rate_ned_to_enu(msg.yawspeed))
            s.t_attitude = now
            s.note_attitude(now)
        elif kind == "HOME_POSITION":
            s.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0,
                      frames.ned_to_enu([msg.x, msg.y, msg.z]))
        elif kind.startswith("MISSION_"):
            self.mission_inbox.append(msg)
        elif kind == "EXTENDED_SYS_STATE":
            s.landed_state = int(msg.landed_state)
            s.t_landed_state = now
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif kind == "STATUSTEXT":
            s.statustext.append((now, msg.severity, _text(msg.text)))

    def wait(self, predicate, timeout: float, poll_dt: float = 0.02) -> bool:
        """Poll until predicate() is true or `timeout` seconds of `clock` pass (sending our heartbeat meanwhile)."""
        end = self.clock() + timeout
        while self.clock() < end:
            self.poll()
            self.heartbeat()
            if self.on_idle is not None:
                self.on_idle()
            if predicate():
                return True
            self.sleep(poll_dt)
        return False

    # ------------------------------------------------------------------------------------------- sending

    def _send(self, kind: str, **fields) -> None:
        msg = getattr(self.conn.mav, kind.lower() + "_encode")(**fields)
        self.conn.mav.send(msg)
        if self.log is not None:
            self.log.mavlink(time.time_ns(), "out", kind, fields, bytes(msg.get_msgbuf()))

    def heartbeat(self, period: float = 1.0) -> None:
        now = self.clock()
        if now - self.last_heartbeat_sent >= period:
            self._send("HEARTBEAT", type=MAV.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=MAV.MAV_AUTOPILOT_INVALID,
                       base_mode=0, custom_mode=0, system_status=MAV.MAV_STATE_ACTIVE, mavlink_version=3)
            self.last_heartbeat_sent = now

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.acks.pop(command, None)
        self._send("COMMAND_LONG", target_system=self.target_system, target_component=self.target_component,
                   command=command, confirmation=0, param1=p[0], param2=p[1], param3=p[2], param4=p[3], param5=p[4],
                   param6=p[5], param7=p[6])

    def command_ack(self, command: int, timeout: float = 3.0, *params: float) -> int | None:
        """Send a COMMAND_LONG and wait for its COMMAND_ACK; the MAV_RESULT, or None on timeout."""
        self.command(command, *params)
        self.wait(lambda: command in self.acks, timeout)
        return self.acks.get(command)

    def request_streams(self, rate_hz: float = 20.0, landed_state_hz: float = 4.0) -> None:
        """Ask for LOCAL_POSITION_NED and ATTITUDE at `rate_hz`, EXTENDED_SYS_STATE (the landed state, for the ground
        rule) at `landed_state_hz` (ArduPilot leaves streams off on a new link)."""
        for msg_id, hz in ((MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate_hz), (MAV.MAVLINK_MSG_ID_ATTITUDE, rate_hz),
                           (MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, landed_state_hz)):
            self.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def request_message(self, msg_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE: ask for one message now (HOME_POSITION, ...)."""
        self.command(MAV.MAV_CMD_REQUEST_MESSAGE, msg_id)

    def download_mission(self, timeout: float = 10.0, retries: int = 3) -> list:
        """The autopilot's mission (MISSION_REQUEST_LIST, then MISSION_REQUEST_INT for each item; each request is
        repeated up to `retries` times); its MISSION_ITEM_INT messages in order. ValueError when it does not answer."""
        def answer(kind: str, seq: int | None = None):
            for m in self.mission_inbox:
                if m.get_type() == kind and (seq is None or m.seq == seq):
                    return m
            return None

        def ask(send, kind: str, seq: int | None = None):
            for _ in range(retries):
                self.mission_inbox.clear()
                send()
                if self.wait(lambda: answer(kind, seq) is not None, timeout / retries):
                    return answer(kind, seq)
            what = "MISSION_REQUEST_LIST" if seq is None else f"the request for item {seq}"
            raise ValueError(f"the autopilot did not answer {what} of the mission download within {timeout:.0f} s")

        target = dict(target_system=self.target_system, target_component=self.target_component)
        count = ask(lambda: self._send("MISSION_REQUEST_LIST", **target, mission_type=0), "MISSION_COUNT").count
        items = [ask(lambda i=i: self._send("MISSION_REQUEST_INT", **target, seq=i, mission_type=0),
                     "MISSION_ITEM_INT", i) for i in range(count)]
        self._send("MISSION_ACK", **target, type=MAV.MAV_MISSION_ACCEPTED, mission_type=0)
        return items

    def mission_progress(self, seq: int, reached: bool) -> None:
        """MISSION_CURRENT (the waypoint now flown to) or MISSION_ITEM_REACHED, for a GCS on the same network."""
        if reached:
            self._send("MISSION_ITEM_REACHED", seq=seq)
        else:
            self._send("MISSION_CURRENT", seq=seq)

    def set_mode(self, name: str) -> None:
        self.command(MAV.MAV_CMD_DO_SET_MODE, *self.dialect.set_mode_params(name))

    def velocity_setpoint(self, action: np.ndarray, frame: str) -> dict:
        """Send [vx, vy, vz, yaw_rate] in the policy's frame (`heading` or `world`, ENU); returns what was sent."""
        if frame == "heading":
            v = frames.heading_to_body_ned(action[:3])
            mav_frame = MAV.MAV_FRAME_BODY_NED
        else:
            v = frames.enu_to_ned(action[:3])
            mav_frame = MAV.MAV_FRAME_LOCAL_NED
        yaw_rate = float(frames.yaw_rate_enu_to_ned(action[3]))
        fields = dict(time_boot_ms=int(self.clock() * 1000) & 0xFFFFFFFF, target_system=self.target_system,
                      target_component=self.target_component, coordinate_frame=mav_frame,
                      type_mask=TYPE_MASK_VELOCITY_YAW_RATE, x=0.0, y=0.0, z=0.0, vx=float(v[0]), vy=float(v[1]),
                      vz=float(v[2]), afx=0.0, afy=0.0, afz=0.0, yaw=0.0, yaw_rate=yaw_rate)
        self._send("SET_POSITION_TARGET_LOCAL_NED", **fields)
        return fields

    def close(self) -> None:
        self._log_stats(force=True)  # the final counters, if they changed since the last "link" event
        try:
            self.conn.close()
        except Exception:
            pass


def _fields(msg) -> dict:
    d = msg.to_dict()
    d.pop("mavpackettype", None)
    return {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in d.items()}


# Vehicle types that are not an autopilot even when they name one in HEARTBEAT.autopilot (a companion computer,
# a gimbal or a camera of the vehicle, a GCS).
_NOT_VEHICLES = {getattr(MAV, name) for name in (
    "MAV_TYPE_GCS", "MAV_TYPE_ONBOARD_CONTROLLER", "MAV_TYPE_GIMBAL", "MAV_TYPE_ADSB", "MAV_TYPE_CAMERA",
    "MAV_TYPE_CHARGING_STATION", "MAV_TYPE_FLARM", "MAV_TYPE_SERVO", "MAV_TYPE_ODID", "MAV_TYPE_BATTERY",
    "MAV_TYPE_PARACHUTE", "MAV_TYPE_LOG", "MAV_TYPE_OSD", "MAV_TYPE_IMU", "MAV_TYPE_GPS", "MAV_TYPE_WINCH")
    if hasattr(MAV, name)}


def _is_autopilot(msg) -> bool:
    return msg.type not in _NOT_VEHICLES and msg.autopilot in (MAV.MAV_AUTOPILOT_ARDUPILOTMEGA, MAV.MAV_AUTOPILOT_PX4)


def _text(value) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).split("\x00", 1)[0]

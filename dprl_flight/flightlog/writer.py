"""Flight logs as MCAP files that Foxglove opens directly, and that `reader.read_flight_log` reads back exactly.

Channels (all log_time = publish_time = the caller's t_ns, int nanoseconds: the host's clock when it was logged):

    /camera/depth        foxglove.RawImage        32FC1 metres, frame "camera", step = 4 * width
    /tf                  foxglove.FrameTransform  "world" -> "base_link" (translation ENU, rotation = yaw about z)
    /pose                foxglove.PoseInFrame     frame "world"
    /trajectory          foxglove.PosesInFrame    frame "world"; the path so far, at most once per second of log time
    /world/obstacles     foxglove.SceneUpdate     one entity "obstacles" (a CylinderPrimitive per cylinder), one
                                                  entity "goal" (a sphere) when the goal is known
    /vehicle/state       JSON                     free-form: position/velocity (ENU and NED), yaw, mode, armed, ...
    /policy/tick         JSON                     the policy's exact inputs and output (base64 of the raw bytes)
    /mavlink/setpoint    JSON                     the velocity / yaw-rate setpoint sent, and its source
    /mavlink/in, /out    JSON                     MAVLink messages received / sent (fields + raw bytes as base64)
    /events              JSON                     mode changes, arming, safety interventions, the end reason

World frame "world": the simulator's ENU-like frame (x east, y north, z up, yaw counter-clockwise from +x).

Two clocks. log_time (= publish_time) is the host's clock when the message was logged: Foxglove plays by it, and
every channel has it. It is not when a pose was measured: a bridge that stalls (the first tick's ~0.3 s) logs the
poses it then catches up on a millisecond apart. So `pose(..., time_boot_ms=...)` takes the autopilot's own stamp
of the position (MAVLink LOCAL_POSITION_NED.time_boot_ms) and the `timestamp` field of /pose and /tf (the
measurement time, as Foxglove's transform lookups and "header stamp" plots read it) is that autopilot time put on
the log clock: timestamp = time_boot_ms * 1e6 + offset, the offset fixed at the first stamped pose so that its
timestamp equals its log time (and fixed again if time_boot_ms jumps back by more than 1 s: an autopilot reboot).
Differences of /pose timestamps are therefore exactly differences of the autopilot's clock, and dprl-replay
computes durations and speeds from them. A pose logged without time_boot_ms (old logs, other callers) has
timestamp = log time. The raw time_boot_ms is also in /vehicle/state (key "time_boot_ms", int ms, written by the
flight bridge) for plots against the autopilot clock.
MCAP metadata records: the caller's (e.g. "policy", "config", "software") plus "flightlog" (format, frames).

Crash safety: the file is written chunk by chunk (`chunk_size` bytes before compression) and the OS file buffer is
flushed whenever a chunk has been written, so a killed process leaves a file readable up to its last complete chunk
(`read_flight_log` then reports complete=False). The data still in the open chunk when the process dies is lost;
`flush()` closes the chunk early. (Page cache only: no fsync, so a power cut can lose more.)
"""

from __future__ import annotations

import base64
import json
import math
import os
import threading
from pathlib import Path
from typing import Any, Mapping, Protocol

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from dprl_flight import frames

__all__ = [
    "FlightLogWriter",
    "LiveSink",
    "FORMAT",
    "WORLD_FRAME",
    "VEHICLE_FRAME",
    "CAMERA_FRAME",
    "TOPICS",
    "STATE_NAMES",
    "ACTION_NAMES",
]

FORMAT = "dprl-flight-log/1"
WORLD_FRAME = "world"
VEHICLE_FRAME = "base_link"
CAMERA_FRAME = "camera"

TOPICS = {
    "depth": "/camera/depth",
    "tf": "/tf",
    "pose": "/pose",
    "trajectory": "/trajectory",
    "obstacles": "/world/obstacles",
    "vehicle_state": "/vehicle/state",
    "policy_tick": "/policy/tick",
    "setpoint": "/mavlink/setpoint",
    "mavlink_in": "/mavlink/in",
    "mavlink_out": "/mavlink/out",
    "events": "/events",
}
# who produced a setpoint: the policy, the bridge's ALIGN phase (yaw to face the goal), or the safety layer
SETPOINT_SOURCES = ("policy", "align", "safety")

# Names for the plot-friendly copies in /policy/tick (the observation contract's order, dprl_flight.observation).
STATE_NAMES = ("goal_dx", "goal_dy", "goal_dz", "vx", "vy", "vz", "yaw_deviation", "yaw_rate")
ACTION_NAMES = ("vx", "vy", "vz", "yaw_rate")

# Trajectory messages hold at most this many poses (evenly decimated, the newest always kept): a long flight would
# otherwise publish an O(T) message every second, O(T^2) bytes in all. The full-rate path is on /pose.
TRAJECTORY_MAX_POSES = 2000
_TRAJECTORY_PERIOD_NS = 1_000_000_000
# time_boot_ms going back by more than this is an autopilot reboot: the autopilot clock is anchored again
_REBOOT_JUMP_NS = 1_000_000_000

_JSON_SCHEMAS: dict[str, dict] = {
    "/vehicle/state": {
        "title": "dprl_flight.VehicleState",
        "description": "Vehicle state as the flight bridge sees it; ENU world frame (z up) and MAVLink NED.",
        "type": "object",
        "properties": {
            "position_enu": {"type": "array", "items": {"type": "number"}},
            "velocity_enu": {"type": "array", "items": {"type": "number"}},
            "position_ned": {"type": "array", "items": {"type": "number"}},
            "velocity_ned": {"type": "array", "items": {"type": "number"}},
            "yaw": {"type": "number", "description": "ENU yaw, rad, counter-clockwise from +x"},
            "yaw_ned": {"type": "number", "description": "NED yaw, rad, clockwise from north"},
            "yaw_rate": {"type": "number"},
            "mode": {"type": "string"},
            "armed": {"type": "boolean"},
            "time_boot_ms": {"type": ["integer", "null"],
                             "description": "the autopilot's time since boot of this state (LOCAL_POSITION_NED)"},
        },
        "additionalProperties": True,
    },
    "/policy/tick": {
        "title": "dprl_flight.PolicyTick",
        "description": "One policy step: its exact inputs and output. depth/state/action: base64 of the raw "
                       "little-endian bytes (dtype, shape given); *_values: rounded copies for plotting.",
        "type": "object",
        "properties": {
            "depth": {"$ref": "#/$defs/array"},
            "state": {"$ref": "#/$defs/array"},
            "action": {"$ref": "#/$defs/array"},
            "state_values": {"type": "array", "items": {"type": "number"}},
            "action_values": {"type": "array", "items": {"type": "number"}},
            "state_named": {"type": "object"},
            "action_named": {"type": "object"},
            "extra": {"type": "object"},
        },
        "$defs": {
            "array": {
                "type": "object",
                "properties": {
                    "dtype": {"type": "string"},
                    "shape": {"type": "array", "items": {"type": "integer"}},
                    "b64": {"type": "string", "contentEncoding": "base64"},
                },
            }
        },
    },
    "/mavlink/setpoint": {
        "title": "dprl_flight.Setpoint",
        "type": "object",
        "properties": {
            "frame": {"type": ["integer", "string"]},
            "vx": {"type": "number"},
            "vy": {"type": "number"},
            "vz": {"type": "number"},
            "yaw_rate": {"type": "number"},
            "type_mask": {"type": "integer"},
            "source": {"type": "string", "enum": list(SETPOINT_SOURCES)},
        },
        "additionalProperties": True,
    },
    "/mavlink/in": {
        "title": "dprl_flight.MavlinkMessage",
        "type": "object",
        "properties": {
            "direction": {"type": "string"},
            "type": {"type": "string"},
            "fields": {"type": "object"},
            "raw": {"type": ["string", "null"], "contentEncoding": "base64"},
        },
    },
    "/events": {
        "title": "dprl_flight.Event",
        "type": "object",
        "properties": {"kind": {"type": "string"}, "text": {"type": "string"}},
        "additionalProperties": True,
    },
}
_JSON_SCHEMAS["/mavlink/out"] = _JSON_SCHEMAS["/mavlink/in"]


# ----------------------------------------------------------------------------------------------- helpers


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays to Python, bytes to base64, non-finite floats to None."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return str(value)


def _array_record(array: np.ndarray) -> dict:
    return {"dtype": array.dtype.str, "shape": list(array.shape),
            "b64": base64.b64encode(array.tobytes(order="C")).decode("ascii")}


def _ns(t_ns: Any) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)):
        raise TypeError(f"timestamps are int nanoseconds, got {t_ns!r} ({type(t_ns).__name__})")
    t = int(t_ns)
    if t < 0:
        raise ValueError(f"timestamps must be >= 0 ns, got {t}")
    return t


def _boot_ns(time_boot_ms: Any) -> int | None:
    if time_boot_ms is None:
        return None
    if isinstance(time_boot_ms, bool) or not isinstance(time_boot_ms, (int, np.integer)):
        raise TypeError(f"time_boot_ms is int milliseconds or None, got {time_boot_ms!r} "
                        f"({type(time_boot_ms).__name__})")
    ms = int(time_boot_ms)
    if ms < 0:
        raise ValueError(f"time_boot_ms must be >= 0, got {ms}")
    return ms * 1_000_000


def _yaw_quaternion(yaw: float) -> Quaternion:
    half = 0.5 * float(yaw)
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def _compression(value: Any) -> CompressionType:
    """'zstd' (default), 'lz4' or 'none' (or a CompressionType); zstd falls back to lz4, lz4 to none."""
    if isinstance(value, CompressionType):
        want = value
    else:
        key = "none" if value is None else str(value).lower()
        table = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                 "": CompressionType.NONE}
        if key not in table:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {value!r}")
        want = table[key]
    if want == CompressionType.ZSTD:
        try:
            import zstandard  # noqa: F401
        except ImportError:
            want = CompressionType.LZ4
    if want == CompressionType.LZ4:
        try:
            import lz4.frame  # noqa: F401
        except ImportError:
            want = CompressionType.NONE
    return want


# ------------------------------------------------------------------------------------------------ writer


class LiveSink(Protocol):
    """Where a FlightLogWriter also sends every message as it writes it (dprl_flight.flightlog.live.LiveServer):
    the same topics, schemas and encoded bytes as the file, so a live view and a log cannot differ."""

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> None: ...

    def log(self, topic: str, data: bytes, log_time: int) -> None: ...


class FlightLogWriter:
    """Write one flight (or one evaluation episode) to an MCAP file and/or a live sink; a context manager.

    `path=None` writes no file (a live view only); `live` (a LiveSink) receives every message the file gets."""

    def __init__(self, path: str | os.PathLike | None, metadata: dict[str, dict[str, str]] | None = None,
                 chunk_size: int = 256 * 1024, compression: Any = "zstd", live: LiveSink | None = None) -> None:
        if int(chunk_size) <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size!r}")
        if path is None and live is None:
            raise ValueError("FlightLogWriter needs a path, a live sink, or both")
        self.path = None if path is None else Path(path)
        self.live = live
        self.compression = _compression(compression)
        self._lock = threading.Lock()
        self._closed = False
        self._channels: dict[str, int] = {}  # topic -> MCAP channel id (or -1 without a file)
        self._schema_ids: dict[str, int] = {}  # protobuf full name / JSON topic -> schema id
        self._file = None if self.path is None else open(self.path, "wb")
        self._mcap = None
        try:
            if self._file is not None:
                self._mcap = McapWriter(self._file, chunk_size=int(chunk_size), compression=self.compression)
                self._mcap.start(profile="", library="dprl-flight flightlog")
            self._trajectory: list[tuple[int, float, float, float, float]] = []
            self._trajectory_published_ns: int | None = None
            self._trajectory_published_len = 0
            self._obstacles_written = False
            self._boot_offset_ns: int | None = None  # log-clock ns - autopilot ns, fixed at the first stamped pose
            self._last_boot_ns: int | None = None
            self._last_pos = self._file.tell() if self._file is not None else 0
            records = {"flightlog": {"format": FORMAT, "world_frame": f"{WORLD_FRAME} (ENU, z up, yaw CCW from +x)",
                                     "vehicle_frame": VEHICLE_FRAME, "camera_frame": CAMERA_FRAME,
                                     "time": "int nanoseconds (log_time = publish_time)",
                                     "pose_timestamp": "/pose and /tf timestamp: the autopilot's time_boot_ms on the "
                                                       "log clock when given, else the log time"}}
            for name, data in (metadata or {}).items():
                if not isinstance(data, Mapping):
                    raise TypeError(f"metadata[{name!r}] must be a dict of strings, got {type(data).__name__}")
                records[str(name)] = {str(k): v if isinstance(v, str) else json.dumps(_jsonable(v))
                                      for k, v in data.items()}
            self.metadata = records
            if self._mcap is not None:
                for name, data in records.items():
                    self._mcap.add_metadata(name, data)
            self._sync()
        except BaseException:
            if self._file is not None:
                self._file.close()
            raise

    # ------------------------------------------------------------------------------------- plumbing

    def __enter__(self) -> "FlightLogWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _sync(self) -> None:
        # The mcap writer writes to the stream only when a chunk (or metadata) is complete; push those bytes to
        # the OS at once, so that a killed process leaves every complete chunk on disk.
        if self._file is None:
            return
        pos = self._file.tell()
        if pos != self._last_pos:
            self._file.flush()
            self._last_pos = pos

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                 message_encoding: str) -> int:
        """The topic's channel in the file (registered on first use, its schema once per name) and on the live
        sink; -1 without a file."""
        channel = self._channels.get(topic)
        if channel is None:
            channel = -1
            if self._mcap is not None:
                schema = self._schema_ids.get(schema_name)
                if schema is None:
                    schema = self._schema_ids[schema_name] = self._mcap.register_schema(
                        name=schema_name, encoding=schema_encoding, data=schema_data)
                channel = self._mcap.register_channel(topic=topic, message_encoding=message_encoding,
                                                      schema_id=schema)
            if self.live is not None:
                self.live.channel(topic, schema_name, schema_encoding, schema_data, message_encoding)
            self._channels[topic] = channel
        return channel

    def _channel_proto(self, topic: str, message: Any) -> int:
        if topic in self._channels:
            return self._channels[topic]
        cls = type(message)
        return self._channel(topic, cls.DESCRIPTOR.full_name, SchemaEncoding.Protobuf,
                             build_file_descriptor_set(message_class=cls).SerializeToString(),
                             MessageEncoding.Protobuf)

    def _channel_json(self, topic: str) -> int:
        if topic in self._channels:
            return self._channels[topic]
        schema_def = _JSON_SCHEMAS.get(topic, {"type": "object", "properties": {}})
        return self._channel(topic, schema_def.get("title", topic.strip("/")), SchemaEncoding.JSONSchema,
                             json.dumps(schema_def).encode("utf-8"), MessageEncoding.JSON)

    def _emit(self, channel: int, topic: str, t: int, data: bytes) -> None:
        if self._mcap is not None:
            self._mcap.add_message(channel_id=channel, log_time=t, publish_time=t, data=data)
            self._sync()
        if self.live is not None:
            self.live.log(topic, data, t)

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the flight log is closed")

    def _write_proto(self, topic: str, t: int, message: Any) -> None:
        self._emit(self._channel_proto(topic, message), topic, t, message.SerializeToString())

    def _write_json(self, topic: str, t: int, payload: Mapping) -> None:
        data = json.dumps(_jsonable(payload), allow_nan=False, separators=(",", ":")).encode("utf-8")
        self._emit(self._channel_json(topic), topic, t, data)

    @staticmethod
    def _timestamp(msg: Any, t: int) -> None:
        msg.timestamp.FromNanoseconds(t)

    # ------------------------------------------------------------------------------------- channels

    def depth(self, t_ns: int, depth_m: np.ndarray) -> None:
        """/camera/depth: an (H, W) depth image in metres as foxglove.RawImage 32FC1 (little-endian)."""
        t = _ns(t_ns)
        img = np.ascontiguousarray(np.asarray(depth_m, dtype="<f4"))
        if img.ndim == 4 and img.shape[:2] == (1, 1):
            img = img[0, 0]
        if img.ndim != 2:
            raise ValueError(f"depth image must have shape (H, W), got {np.shape(depth_m)}")
        h, w = img.shape
        msg = RawImage(frame_id=CAMERA_FRAME, width=w, height=h, encoding="32FC1", step=4 * w, data=img.tobytes())
        self._timestamp(msg, t)
        with self._lock:
            self._check_open()
            self._write_proto(TOPICS["depth"], t, msg)

    def pose(self, t_ns: int, position_enu: Any, yaw: float, time_boot_ms: int | None = None) -> None:
        """/tf (world -> base_link) and /pose at `position_enu` (x, y, z; z up) with `yaw` (rad, CCW from +x).

        `t_ns`: the log time (host clock). `time_boot_ms`: the autopilot's stamp of this position (int ms since its
        boot, LOCAL_POSITION_NED.time_boot_ms), or None; when given, the messages' `timestamp` is that time on the
        log clock (see the module docstring), else `t_ns`.
        """
        t = _ns(t_ns)
        boot = _boot_ns(time_boot_ms)
        p = np.asarray(position_enu, dtype=np.float64).reshape(-1)
        if p.shape != (3,):
            raise ValueError(f"position_enu must have 3 values, got {np.shape(position_enu)}")
        x, y, z = (float(v) for v in p)
        yaw = float(yaw)
        q = _yaw_quaternion(yaw)
        with self._lock:
            self._check_open()
            stamp = t if boot is None else self._autopilot_stamp(t, boot)
            tf = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=VEHICLE_FRAME,
                                translation=Vector3(x=x, y=y, z=z), rotation=q)
            self._timestamp(tf, stamp)
            pose = PoseInFrame(frame_id=WORLD_FRAME, pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=q))
            self._timestamp(pose, stamp)
            self._write_proto(TOPICS["tf"], t, tf)
            self._write_proto(TOPICS["pose"], t, pose)
            self._trajectory.append((t, x, y, z, yaw))
            last = self._trajectory_published_ns
            if last is None or t - last >= _TRAJECTORY_PERIOD_NS:
                self._publish_trajectory(t)

    def _autopilot_stamp(self, t: int, boot: int) -> int:
        """The autopilot time `boot` (ns since its boot) on the log clock; anchors at the first call and on reboots."""
        if self._boot_offset_ns is None or (self._last_boot_ns is not None
                                            and boot < self._last_boot_ns - _REBOOT_JUMP_NS):
            self._boot_offset_ns = t - boot
        self._last_boot_ns = boot
        return max(0, boot + self._boot_offset_ns)

    def _publish_trajectory(self, t: int) -> None:
        traj = self._trajectory
        n = len(traj)
        if n == 0:
            return
        if n > TRAJECTORY_MAX_POSES:
            idx = np.unique(np.linspace(0, n - 1, TRAJECTORY_MAX_POSES).round().astype(np.int64))
            points = [traj[i] for i in idx]
        else:
            points = traj
        msg = PosesInFrame(frame_id=WORLD_FRAME, poses=[
            Pose(position=Vector3(x=px, y=py, z=pz), orientation=_yaw_quaternion(pyaw))
            for _, px, py, pz, pyaw in points])
        self._timestamp(msg, t)
        self._write_proto(TOPICS["trajectory"], t, msg)
        self._trajectory_published_ns = t
        self._trajectory_published_len = n

    def obstacles(self, t_ns: int, world: Any, goal: Any = None, goal_radius: float = 2.0) -> None:
        """/world/obstacles: one foxglove.SceneUpdate with the world's cylinders (and the goal sphere if known).

        `world`: a dprl_flight.sim.world.World (cylinders (K, 4) [x, y, r, h], bounds, start, goal). `goal`
        overrides world.goal (e.g. the goal sampled for this flight); `goal_radius` sizes the goal sphere (the
        acceptance radius). The bounds, start, goal and name go into the entity metadata so that the reader can
        rebuild the World. Call once per log.
        """
        t = _ns(t_ns)
        cyl = np.asarray(world.cylinders, dtype=np.float64).reshape(-1, 4)
        goal = getattr(world, "goal", None) if goal is None else goal
        goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(3)
        grey = Color(r=0.37, g=0.43, b=0.49, a=0.9)
        cylinders = [
            CylinderPrimitive(pose=Pose(position=Vector3(x=float(x), y=float(y), z=0.5 * float(h)),
                                        orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                              size=Vector3(x=2.0 * float(r), y=2.0 * float(r), z=float(h)),
                              bottom_scale=1.0, top_scale=1.0, color=grey)
            for x, y, r, h in cyl]
        info = {
            "name": str(getattr(world, "name", "") or ""),
            "bounds": json.dumps(_jsonable(np.asarray(world.bounds, dtype=np.float64))),
            "start": json.dumps(_jsonable(np.asarray(world.start, dtype=np.float64))),
            "goal": json.dumps(None if goal is None else _jsonable(goal)),
            "world_goal": json.dumps(None if getattr(world, "goal", None) is None
                                     else _jsonable(np.asarray(world.goal, dtype=np.float64))),
        }
        entity = SceneEntity(frame_id=WORLD_FRAME, id="obstacles", frame_locked=False, cylinders=cylinders,
                             metadata=[KeyValuePair(key=k, value=v) for k, v in info.items()])
        self._timestamp(entity, t)
        entities = [entity]
        if goal is not None:
            d = 2.0 * float(goal_radius)
            sphere = SpherePrimitive(pose=Pose(position=Vector3(x=float(goal[0]), y=float(goal[1]), z=float(goal[2])),
                                               orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                     size=Vector3(x=d, y=d, z=d), color=Color(r=0.95, g=0.77, b=0.06, a=0.8))
            goal_entity = SceneEntity(frame_id=WORLD_FRAME, id="goal", spheres=[sphere],
                                      metadata=[KeyValuePair(key="goal_radius", value=repr(float(goal_radius)))])
            self._timestamp(goal_entity, t)
            entities.append(goal_entity)
        with self._lock:
            self._check_open()
            if self._obstacles_written:
                raise RuntimeError(f"{self.path}: obstacles() was already called for this log")
            self._write_proto(TOPICS["obstacles"], t, SceneUpdate(entities=entities))
            self._obstacles_written = True

    def vehicle_state(self, t_ns: int, state: Mapping[str, Any]) -> None:
        """/vehicle/state: a free-form dict (numbers, strings, bools, lists).

        Where the ENU entries are given and the NED ones are not, position_ned / velocity_ned / yaw_ned are added
        (dprl_flight.frames, the one place that converts).
        """
        t = _ns(t_ns)
        out = dict(state)
        for key in ("position", "velocity"):
            enu, ned = f"{key}_enu", f"{key}_ned"
            if enu in out and ned not in out and out[enu] is not None:
                out[ned] = frames.enu_to_ned(np.asarray(out[enu], dtype=np.float64)).tolist()
            elif ned in out and enu not in out and out[ned] is not None:
                out[enu] = frames.ned_to_enu(np.asarray(out[ned], dtype=np.float64)).tolist()
        if "yaw" in out and "yaw_ned" not in out and out["yaw"] is not None:
            out["yaw_ned"] = float(frames.yaw_enu_to_ned(float(out["yaw"])))
        with self._lock:
            self._check_open()
            self._write_json(TOPICS["vehicle_state"], t, out)

    def policy_tick(self, t_ns: int, depth_u8: np.ndarray, state: np.ndarray, action: np.ndarray,
                    extra: Mapping[str, Any] | None = None) -> None:
        """/policy/tick: the policy's exact inputs (uint8 depth (1, 1, H, W), float32 state (1, 8)) and its float32
        action (4,), as base64 of the raw little-endian bytes with dtype and shape, so that a replay can re-run the
        policy bit for bit; plus rounded copies (state_values, action_values, *_named) for Foxglove's plots."""
        t = _ns(t_ns)
        depth_arr = np.asarray(depth_u8)
        if depth_arr.dtype != np.uint8:
            raise TypeError(f"depth_u8 must be uint8, got {depth_arr.dtype}")
        depth_arr = np.ascontiguousarray(depth_arr)
        state_arr = np.ascontiguousarray(np.asarray(state, dtype="<f4"))
        action_arr = np.ascontiguousarray(np.asarray(action, dtype="<f4"))
        sv = [round(float(v), 5) for v in state_arr.reshape(-1)]
        av = [round(float(v), 5) for v in action_arr.reshape(-1)]
        payload: dict[str, Any] = {
            "depth": _array_record(depth_arr),
            "state": _array_record(state_arr),
            "action": _array_record(action_arr),
            "state_values": sv,
            "action_values": av,
        }
        if len(sv) == len(STATE_NAMES):
            payload["state_named"] = dict(zip(STATE_NAMES, sv))
        if len(av) == len(ACTION_NAMES):
            payload["action_named"] = dict(zip(ACTION_NAMES, av))
        if extra:
            payload["extra"] = dict(extra)
        with self._lock:
            self._check_open()
            self._write_json(TOPICS["policy_tick"], t, payload)

    def setpoint(self, t_ns: int, fields: Mapping[str, Any]) -> None:
        """/mavlink/setpoint: frame, vx, vy, vz, yaw_rate, type_mask, source ("policy" | "align" | "safety"), ..."""
        t = _ns(t_ns)
        source = fields.get("source")
        if source is not None and source not in SETPOINT_SOURCES:
            raise ValueError(f"setpoint source must be one of {SETPOINT_SOURCES}, got {source!r}")
        with self._lock:
            self._check_open()
            self._write_json(TOPICS["setpoint"], t, dict(fields))

    def mavlink(self, t_ns: int, direction: str, msg_type: str, fields: Mapping[str, Any],
                raw: bytes | None = None) -> None:
        """/mavlink/in or /mavlink/out: one MAVLink message (type name, decoded fields, raw bytes as base64)."""
        t = _ns(t_ns)
        if direction not in ("in", "out"):
            raise ValueError(f"direction must be 'in' or 'out', got {direction!r}")
        payload = {"direction": direction, "type": str(msg_type), "fields": dict(fields or {}),
                   "raw": None if raw is None else base64.b64encode(bytes(raw)).decode("ascii")}
        with self._lock:
            self._check_open()
            self._write_json(TOPICS[f"mavlink_{direction}"], t, payload)

    def event(self, t_ns: int, kind: str, text: str, **data: Any) -> None:
        """/events: {"kind", "text", **data}; kinds used by the product: "mode", "arming", "safety", "end"
        (with reason=...), "info", "error"."""
        t = _ns(t_ns)
        reserved = {"kind", "text"} & set(data)
        if reserved:
            raise ValueError(f"event data may not use the keys {sorted(reserved)}")
        with self._lock:
            self._check_open()
            self._write_json(TOPICS["events"], t, {"kind": str(kind), "text": str(text), **data})

    # --------------------------------------------------------------------------------------- finish

    def flush(self) -> None:
        """Close the open chunk now and push everything to the OS (costs compression ratio if done often)."""
        with self._lock:
            if self._closed or self._mcap is None:
                return
            self._mcap.flush()
            self._file.flush()
            self._last_pos = self._file.tell()

    def close(self) -> None:
        """Publish the final trajectory, write the summary and footer, close the file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._trajectory and self._trajectory_published_len < len(self._trajectory):
                    self._publish_trajectory(self._trajectory[-1][0])
                if self._mcap is not None:
                    self._mcap.finish()
                    self._file.flush()
            finally:
                if self._file is not None:
                    self._file.close()

    def __del__(self) -> None:  # pragma: no cover - best effort only; a killed process never gets here
        try:
            if not getattr(self, "_closed", True) and self._file is not None:
                self._file.close()
        except Exception:
            pass

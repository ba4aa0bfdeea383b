"""Flight logs as MCAP files that Foxglove opens directly, and that `reader.read_flight_log` reads back exactly.

Channels (all log_time = publish_time = the caller's t_ns, int nanoseconds: the host's clock when it was logged;
every channel has a schema, docs/flight_logs.md lists them field by field):

    /camera/depth        foxglove.RawImage        32FC1 metres, frame "camera", step = 4 * width: the depth the policy
                                                  saw, bit for bit (what dprl-replay and --depth replay: read)
    /camera/depth_mm     foxglove.RawImage        the same frame for viewers: 16UC1 millimetres (the ROS convention,
                                                  REP 118), 0 = no data (no return, not finite, <= 0), saturated at
                                                  65535; Foxglove and Lichtblick scale a 32FC1 image by 255 and put
                                                  colour maps on 16-bit images only, so only this one shows in colour
    /camera/calibration  foxglove.CameraCalibration  frame "camera": the pinhole model of the depth image (K, P from
                                                  the camera's FOV, dprl_flight.sim.camera.intrinsics), once at the
                                                  flight's start (again if an image of another size comes)
    /tf                  foxglove.FrameTransform  "world" -> "base_link" (translation ENU; rotation: the yaw about z,
                                                  and roll and pitch for a body-mounted camera)
    /tf_static           foxglove.FrameTransform  "base_link" -> "camera" (the camera mount), once at the start
    /pose                foxglove.PoseInFrame     frame "world"
    /trajectory          foxglove.PosesInFrame    frame "world"; the path so far (<= TRAJECTORY_MAX_POSES), at most
                                                  once per second of log time, and at close
    /trajectory/recent   foxglove.PosesInFrame    frame "world"; with every pose: the path from the last /trajectory
                                                  message's final pose to this one, so that the two drawn together
                                                  reach the vehicle at every instant for a bounded cost per pose
    /world/obstacles     foxglove.SceneUpdate     one entity "obstacles" (a CylinderPrimitive per cylinder, raised
                                                  ones at their base; a CubePrimitive per box, turned by its yaw; a
                                                  SpherePrimitive per ellipsoid, size 2 radii), one entity "goal" (a
                                                  sphere) when the goal is known
    /vehicle/state       JSON dprl_flight.VehicleState  position/velocity (ENU and NED), speed, goal_distance,
                                                  commanded_velocity_enu, yaw, roll, pitch, mode, armed, ...
    /policy/tick         JSON dprl_flight.PolicyTick  the policy's exact inputs and output (base64 of the raw bytes)
    /mavlink/setpoint    JSON dprl_flight.Setpoint  the velocity / yaw-rate setpoint sent (its MAVLink
                                                  coordinate_frame), and its source
    /mavlink/in, /out    JSON dprl_flight.MavlinkMessage  MAVLink messages received / sent (fields + raw bytes)
    /events              JSON dprl_flight.Event   phases, modes, arming, safety interventions, the end reason, ...
    /log                 foxglove.Log             /events again for Foxglove's Log panel (name = kind, message = text)

The JSON schemas (JSON_SCHEMAS) follow the rules of Foxglove's JSON-schema parser, which drops a channel it cannot
parse: every object has "properties", every property one "type" string, no nulls (a value that is not known is
left out of the message), no $ref (tests/flightlog/foxglove_rules.py, tests/flightlog/test_foxglove_compat.py).

Frames: "world" is the simulator's ENU-like frame (x east, y north, z up, yaw counter-clockwise from +x);
"base_link" the vehicle (x forward, y left, z up); "camera" the depth camera's optical frame (z forward along the
optical axis, x right, y down, as foxglove.CameraCalibration and RawImage expect), at the vehicle's position.

No-return pixels: the renderer (dprl_flight.sim.camera) gives a pixel that hits nothing within the camera's
max_range (50 m by default; ~27 % of a typical forest frame: the sky) exactly max_range, the value a hit beyond
max_range also gets. /camera/depth stores them as they are, the depth the policy saw (its uint8 encoding maps
max_range to 0): a pixel equal to max_range means "nothing within range". The convention is in the metadata
("flightlog": depth_no_return; "camera": max_range_m, no_return_value_m).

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
MCAP metadata records: the caller's (e.g. "policy", "config", "software"), "flightlog" (format, frames, the
no-return convention) and, once camera() was called, "camera" (mount, FOV, image size, max range).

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
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.Log_pb2 import Log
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
    "TRAJECTORY_MAX_POSES",
    "TRAJECTORY_PERIOD_NS",
    "DEPTH_MM_NO_DATA",
    "depth_to_mm",
    "STATE_NAMES",
    "ACTION_NAMES",
    "JSON_SCHEMAS",
    "CAMERA_OPTICAL_ROTATION",
]

FORMAT = "dprl-flight-log/1"
WORLD_FRAME = "world"
VEHICLE_FRAME = "base_link"
CAMERA_FRAME = "camera"

TOPICS = {
    "depth": "/camera/depth",
    "depth_mm": "/camera/depth_mm",
    "tf": "/tf",
    "pose": "/pose",
    "trajectory": "/trajectory",
    "trajectory_recent": "/trajectory/recent",
    "obstacles": "/world/obstacles",
    "vehicle_state": "/vehicle/state",
    "policy_tick": "/policy/tick",
    "setpoint": "/mavlink/setpoint",
    "mavlink_in": "/mavlink/in",
    "mavlink_out": "/mavlink/out",
    "events": "/events",
    "log": "/log",
    "tf_static": "/tf_static",
    "calibration": "/camera/calibration",
}
# who produced a setpoint: the policy, the bridge's ALIGN phase (yaw to face the goal), or the safety layer
SETPOINT_SOURCES = ("policy", "align", "safety")

# Names for the plot-friendly copies in /policy/tick (the observation contract's order, dprl_flight.observation).
STATE_NAMES = ("goal_dx", "goal_dy", "goal_dz", "vx", "vy", "vz", "yaw_deviation", "yaw_rate")
ACTION_NAMES = ("vx", "vy", "vz", "yaw_rate")

# Trajectory messages hold at most this many poses (evenly decimated, the newest always kept): a long flight would
# otherwise publish an O(T) message every second, O(T^2) bytes in all. The full-rate path is on /pose. Republishing
# the whole path with every pose would cost O(T) per pose; /trajectory/recent carries only the poses since the last
# /trajectory instead (at most one period's worth), so the drawn path keeps up with the vehicle at O(1) per pose.
TRAJECTORY_MAX_POSES = 2000
TRAJECTORY_PERIOD_NS = 1_000_000_000
# /camera/depth_mm: millimetres in a uint16; 0 is "no data" (REP 118), so a real return is at least 1 mm
DEPTH_MM_NO_DATA = 0
_DEPTH_MM_MAX = 65535
# time_boot_ms going back by more than this is an autopilot reboot: the autopilot clock is anchored again
_REBOOT_JUMP_NS = 1_000_000_000

def _num(description: str | None = None) -> dict:
    return {"type": "number"} if description is None else {"type": "number", "description": description}


def _vec3(description: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "description": description}


def _raw_array(what: str) -> dict:
    return {"type": "object", "description": f"{what}: the raw little-endian bytes, bit-exact",
            "properties": {"dtype": {"type": "string", "description": "numpy dtype string, e.g. |u1, <f4"},
                           "shape": {"type": "array", "items": {"type": "integer"}},
                           "b64": {"type": "string", "contentEncoding": "base64"}}}


# MAVLink's frames and type mask of a velocity + yaw-rate setpoint (dprl_flight.fly.dialects; hard-coded here so that
# the writer does not load pymavlink; tests/flightlog/test_foxglove_compat.py checks they agree)
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
TYPE_MASK_VELOCITY_YAW_RATE = 1479
SETPOINT_KEYS = ("coordinate_frame", "type_mask", "vx", "vy", "vz", "yaw_rate", "source", "action_frame")

# What every JSON channel carries. Foxglove parses these with its own JSON-schema reader (@foxglove/mcap-support
# parseJsonSchema), which drops a channel whose schema it cannot read: every object declares "properties", every
# property one "type" string (no lists, no "null", no $ref), base64 only as a plain string's contentEncoding.
# tests/flightlog/foxglove_rules.py ports those rules; tests/flightlog/test_foxglove_compat.py applies them and
# checks that every message's keys are declared here.
_JSON_SCHEMAS: dict[str, dict] = {
    "/vehicle/state": {
        "title": "dprl_flight.VehicleState",
        "description": "Vehicle state as the flight bridge sees it, once per tick; ENU world frame (x east, y north, "
                       "z up) and MAVLink NED. A key whose value is unknown (NaN, no position yet) is left out.",
        "type": "object",
        "properties": {
            "position_enu": _vec3("m, world frame"),
            "velocity_enu": _vec3("m/s, world frame"),
            "position_ned": _vec3("m, MAVLink local NED"),
            "velocity_ned": _vec3("m/s, MAVLink local NED"),
            "speed": _num("m/s, the norm of velocity_enu"),
            "goal_distance": _num("m, from position_enu to the flight's goal (when the goal is known)"),
            "commanded_velocity_enu": _vec3("m/s, world frame: the velocity this tick's setpoint commands "
                                            "(the policy's heading-frame action turned by the yaw)"),
            "yaw": _num("ENU yaw, rad, counter-clockwise from +x"),
            "yaw_ned": _num("NED yaw, rad, clockwise from north"),
            "yaw_rate": _num("rad/s, counter-clockwise positive"),
            "roll": _num("rad, positive right side down (ATTITUDE)"),
            "pitch": _num("rad, positive nose up (ATTITUDE)"),
            "mode": {"type": "string", "description": "the autopilot's flight mode"},
            "armed": {"type": "boolean"},
            "phase": {"type": "string", "description": "the bridge's phase (ALIGN, FLY, ...)"},
            "time_boot_ms": {"type": "integer", "description": "the autopilot's time since boot of this state "
                                                               "(LOCAL_POSITION_NED.time_boot_ms); absent if unknown"},
            "plausible": {"type": "boolean", "description": "the safety layer found this state plausible (false: "
                                                           "not fed to the policy, not on /pose)"},
            "state_problem": {"type": "string", "description": "why the safety layer found the state implausible "
                                                             "(its verdict's reason); absent when plausible"},
            # what dprl-sitl --live adds (dprl_flight/sitl/live.py): the simulated vehicle's own flags
            "height": _num("m above home (dprl-sitl)"),
            "landed": {"type": "boolean", "description": "dprl-sitl: on the ground"},
            "crashed": {"type": "boolean", "description": "dprl-sitl: crashed"},
            "ekf_ready": {"type": "boolean", "description": "dprl-sitl: the simulated EKF has a position"},
            "failsafe": {"type": "boolean", "description": "dprl-sitl: a failsafe is active"},
            "control": {"type": "string", "description": "dprl-sitl: idle, hold, velocity, position, takeoff, ..."},
            "sim_time": _num("s, dprl-sitl's simulated time"),
        },
    },
    "/policy/tick": {
        "title": "dprl_flight.PolicyTick",
        "description": "One policy step: its exact inputs and output. depth/state/action: base64 of the raw "
                       "little-endian bytes (dtype, shape given); *_values, *_named: rounded copies for plotting.",
        "type": "object",
        "properties": {
            "depth": _raw_array("the policy's uint8 depth input (1, 1, H, W)"),
            "state": _raw_array("the policy's float32 state input (1, 8)"),
            "action": _raw_array("the policy's float32 action (4,)"),
            "state_values": {"type": "array", "items": {"type": "number"}},
            "action_values": {"type": "array", "items": {"type": "number"}},
            "state_named": {"type": "object", "properties": {name: {"type": "number"} for name in STATE_NAMES}},
            "action_named": {"type": "object", "properties": {name: {"type": "number"} for name in ACTION_NAMES}},
            "extra": {"type": "object", "description": "what the caller adds (the flight bridge: verdict, the "
                                                       "depth frame's age, a body-fixed camera's attitude)",
                      "properties": {"verdict": {"type": "string", "description": "the safety layer's verdict on "
                                                                                 "this action (policy, clamp, ...)"},
                                     "depth_age_s": {"type": "number", "description": "seconds from the depth "
                                                     "frame's capture to this tick"},
                                     "camera_attitude": {"type": "array", "items": {"type": "number"},
                                                         "description": "a body-fixed camera: (roll, pitch, yaw) "
                                                         "rad ENU of the vehicle when the frame was captured (the "
                                                         "ATTITUDE history); absent: unknown"}}},
        },
    },
    "/mavlink/setpoint": {
        "title": "dprl_flight.Setpoint",
        "description": "The velocity / yaw-rate setpoint sent (SET_POSITION_TARGET_LOCAL_NED), in its MAVLink frame.",
        "type": "object",
        "properties": {
            "coordinate_frame": {"type": "integer", "description": "MAV_FRAME: 1 LOCAL_NED (vx north, vy east, vz "
                                                                   "down), 8 BODY_NED (vx forward, vy right, vz down)"},
            "type_mask": {"type": "integer", "description": "POSITION_TARGET_TYPEMASK (1479: velocity + yaw rate)"},
            "vx": _num("m/s in coordinate_frame"),
            "vy": _num("m/s in coordinate_frame"),
            "vz": _num("m/s in coordinate_frame (positive down)"),
            "yaw_rate": _num("rad/s, clockwise positive (NED)"),
            "source": {"type": "string", "enum": list(SETPOINT_SOURCES),
                       "description": "who commanded it: policy, align (yaw to face the goal) or safety"},
            "action_frame": {"type": "string", "description": "optional: the policy's action frame (heading or "
                                                              "world) the setpoint was converted from"},
        },
    },
    "/mavlink/in": {
        "title": "dprl_flight.MavlinkMessage",
        "description": "One MAVLink message received (/mavlink/in) or sent (/mavlink/out).",
        "type": "object",
        "properties": {
            "direction": {"type": "string", "description": "in or out"},
            "type": {"type": "string", "description": "the message name, e.g. LOCAL_POSITION_NED"},
            "fields": {"type": "object", "properties": {},
                       "description": "the decoded fields; their keys vary by message type (pymavlink's names)"},
            "raw": {"type": "string", "contentEncoding": "base64",
                    "description": "the message's bytes on the wire; absent when not known"},
        },
    },
    "/events": {
        "title": "dprl_flight.Event",
        "description": "What happened during the flight (also on /log as foxglove.Log).",
        "type": "object",
        "properties": {
            "kind": {"type": "string",
                     "description": "phase, autopilot, position, home, route, mission, mode, arming, takeoff, "
                                    "safety, ground, input, statustext, signal, link, landing, error, end (dprl-fly); "
                                    "mode, arming, crash, state, statustext (dprl-sitl)"},
            "text": {"type": "string"},
            "phase": {"type": "string", "description": "the bridge's phase when it happened"},
            "verdict": {"type": "string", "description": "safety: the safety layer's verdict"},
            "severity": {"type": "integer", "description": "statustext: MAV_SEVERITY (0 emergency .. 7 debug)"},
            "reason": {"type": "string", "description": "end: why the flight ended"},
            "exit_code": {"type": "integer", "description": "end, ground: dprl-fly's exit code"},
            "take_off_point": _vec3("position: m ENU, the local position when it became valid (the floor's base)"),
            "seq": {"type": "integer", "description": "mission: the mission item's sequence number"},
            "traceback": {"type": "string", "description": "error: the Python traceback"},
            "bytes_dropped": {"type": "integer", "description": "link: bytes the MAVLink parser dropped"},
            "frames_dropped": {"type": "integer", "description": "link: frames with a bad CRC / header / id"},
            "datagrams_dropped": {"type": "integer", "description": "link: datagrams with dropped bytes"},
            "foreign_ignored": {"type": "integer", "description": "link: messages of other systems / components"},
            "peers_ignored": {"type": "integer", "description": "link: datagrams from other addresses"},
            # what dprl-sitl --live adds (dprl_flight/sitl/live.py)
            "sim_time": _num("s, dprl-sitl's simulated time"),
            "mode": {"type": "string", "description": "dprl-sitl: the vehicle's mode"},
            "field": {"type": "string", "description": "dprl-sitl: the state flag that changed"},
            "old": {"type": "string", "description": "dprl-sitl: its previous value, as text"},
            "new": {"type": "string", "description": "dprl-sitl: its new value, as text"},
            "detail": {"type": "string", "description": "crash: what was hit"},
        },
    },
}
_JSON_SCHEMAS["/mavlink/out"] = _JSON_SCHEMAS["/mavlink/in"]
JSON_SCHEMAS = _JSON_SCHEMAS
"""topic -> the JSON schema its messages follow (read-only)."""


# ----------------------------------------------------------------------------------------------- helpers


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays to Python, bytes to base64, non-finite floats to None."""
    kind = type(value)  # the plain types first: the ABC check below costs ~5 us a value, and a tick has hundreds
    if kind is float:
        return value if math.isfinite(value) else None
    if kind is str or kind is int or kind is bool or value is None:
        return value
    if kind is dict:
        return {str(k): _jsonable(v) for k, v in value.items()}
    if kind is list or kind is tuple:
        return [_jsonable(v) for v in value]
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


def depth_to_mm(depth_m: np.ndarray, max_range: float | None = None) -> np.ndarray:
    """A depth image in metres as ROS 16UC1 (REP 118): little-endian uint16 millimetres, rounded to the nearest mm.

    DEPTH_MM_NO_DATA (0) where there is no depth: a pixel that is not finite or <= 0, and, with `max_range` (the
    camera's), a pixel at or beyond float32(max_range), the renderer's "no return" (a pixel equal to max_range saw
    nothing within range). A real return is at least 1 mm and saturates at 65535 mm (65.5 m)."""
    d = np.asarray(depth_m, dtype=np.float32)
    real = (d > 0) & (d < np.float32(np.inf if max_range is None else max_range))  # NaN and +-inf fail these too
    mm = np.clip(np.rint(np.multiply(d, 1000.0, dtype=np.float64)), 1, _DEPTH_MM_MAX)
    return np.where(real, mm, DEPTH_MM_NO_DATA).astype("<u2")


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


def _quat_mul(a: tuple, b: tuple) -> tuple:
    """Hamilton product a * b of (x, y, z, w) quaternions: the rotation b, then a (column vectors, R_a R_b)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def _axis_quat(axis: int, angle: float) -> tuple:
    half = 0.5 * float(angle)
    q = [0.0, 0.0, 0.0, math.cos(half)]
    q[axis] = math.sin(half)
    return tuple(q)


def _attitude_quat(yaw: float, roll: float = 0.0, pitch: float = 0.0) -> tuple:
    """base_link's orientation in the world: Rz(yaw) Ry(-pitch) Rx(roll) (docs/camera.md; base_link x forward,
    y left, z up; roll positive right side down, pitch positive nose up)."""
    return _quat_mul(_axis_quat(2, yaw), _quat_mul(_axis_quat(1, -pitch), _axis_quat(0, roll)))


def _quaternion(q: tuple) -> Quaternion:
    return Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])


def _quaternion_yaw(yaw: float) -> Quaternion:
    """The rotation by `yaw` rad about +z (a box's turn in the world frame)."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def _solid_rows(value: Any, width: int) -> np.ndarray:
    """A World's boxes / ellipsoids as a (M, width) float64 array ((0, width) when absent)."""
    if value is None:
        return np.zeros((0, width))
    return np.asarray(value, dtype=np.float64).reshape(-1, width)


# The optical frame "camera" (z forward along the optical axis, x right, y down: what foxglove.CameraCalibration and
# RawImage expect) in the renderer's camera axes (x forward, y left, z up): columns x_opt = -y, y_opt = -z, z_opt = x.
CAMERA_OPTICAL_ROTATION = (-0.5, 0.5, -0.5, 0.5)
"""(x, y, z, w): the rotation from the renderer's camera axes (x forward, y left, z up) to the optical frame."""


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


_NO_RETURN_NOTE = ("a /camera/depth pixel equal to the camera's max_range (metadata 'camera': no_return_value_m, "
                   "50 m by default) saw nothing within range (no return, or a hit beyond max_range): the value is "
                   "kept as the policy saw it (its uint8 encoding maps max_range to 0)")

_ERROR_KINDS = ("error", "crash", "failsafe")


def log_level(kind: str, data: Mapping[str, Any] | None = None) -> int:
    """The foxglove.Log level of an /events entry: safety -> WARNING; error, crash, failsafe -> ERROR; an "end" whose
    reason is a crash or a failsafe -> ERROR; an autopilot STATUSTEXT by its MAV_SEVERITY (<= 3 ERROR, 4 WARNING);
    everything else INFO."""
    data = data or {}
    kind = str(kind)
    if kind in _ERROR_KINDS:
        return Log.Level.ERROR
    if kind == "safety":
        return Log.Level.WARNING
    if kind == "end" and any(w in str(data.get("reason", "")).lower() for w in ("crash", "failsafe")):
        return Log.Level.ERROR
    severity = data.get("severity")
    if kind == "statustext" and isinstance(severity, (int, np.integer)) and not isinstance(severity, bool):
        if severity <= 3:
            return Log.Level.ERROR
        if severity == 4:
            return Log.Level.WARNING
    return Log.Level.INFO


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
            self._trajectory: list[tuple[int, float, float, float, tuple]] = []  # (t, x, y, z, quaternion)
            self._first_t: int | None = None  # the log time of the first message: nothing is stamped before it
            self._goal: np.ndarray | None = None  # the goal given to obstacles(): vehicle_state's goal_distance
            self._camera: Any = None  # the CameraConfig given to camera()
            self._calibration_size: tuple[int, int] | None = None  # (width, height) of the last calibration
            self._trajectory_published_ns: int | None = None
            self._trajectory_published_len = 0
            self._obstacles_written = False
            self._boot_offset_ns: int | None = None  # log-clock ns - autopilot ns, fixed at the first stamped pose
            self._last_boot_ns: int | None = None
            self._last_pos = self._file.tell() if self._file is not None else 0
            records = {"flightlog": {"format": FORMAT, "world_frame": f"{WORLD_FRAME} (ENU, z up, yaw CCW from +x)",
                                     "vehicle_frame": f"{VEHICLE_FRAME} (x forward, y left, z up)",
                                     "camera_frame": f"{CAMERA_FRAME} (optical: z forward, x right, y down)",
                                     "depth_no_return": _NO_RETURN_NOTE,
                                     "depth_mm": "/camera/depth_mm: /camera/depth as 16UC1 millimetres for viewers "
                                                 "(REP 118): 0 = no data (no return, not finite, <= 0)",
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
    def _name(self) -> str:  # for messages: the file, or the live view a writer without one feeds
        return str(self.path) if self.path is not None else "live view"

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
        schema_def = _JSON_SCHEMAS[topic]  # every channel has a schema
        return self._channel(topic, schema_def.get("title", topic.strip("/")), SchemaEncoding.JSONSchema,
                             json.dumps(schema_def).encode("utf-8"), MessageEncoding.JSON)

    def _emit(self, channel: int, topic: str, t: int, data: bytes) -> None:
        if self._first_t is None:
            self._first_t = t
        if self._mcap is not None:
            self._mcap.add_message(channel_id=channel, log_time=t, publish_time=t, data=data)
            self._sync()
        if self.live is not None:
            self.live.log(topic, data, t)

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self._name}: the flight log is closed")

    def _write_proto(self, topic: str, t: int, message: Any) -> None:
        self._emit(self._channel_proto(topic, message), topic, t, message.SerializeToString())

    def _write_json(self, topic: str, t: int, payload: Mapping) -> None:
        data = json.dumps(_jsonable(payload), allow_nan=False, separators=(",", ":")).encode("utf-8")
        self._emit(self._channel_json(topic), topic, t, data)

    @staticmethod
    def _timestamp(msg: Any, t: int) -> None:
        msg.timestamp.FromNanoseconds(t)

    # ------------------------------------------------------------------------------------- channels

    def depth(self, t_ns: int, depth_m: np.ndarray, capture_ns: int | None = None) -> None:
        """/camera/depth: an (H, W) depth image in metres as foxglove.RawImage 32FC1 (little-endian), stored as given:
        a pixel equal to the camera's max_range saw nothing within range (see the module docstring). After camera(),
        an image of another size than the last /camera/calibration gets a calibration of its own size first.
        /camera/depth_mm: the same frame as 16UC1 millimetres for viewers (`depth_to_mm`; the no-return pixels are
        known only after camera()). `capture_ns`: when the frame was captured (log clock), the messages' `timestamp`
        (a viewer then places a body-fixed camera's image by the /tf of that instant); default `t_ns`."""
        t = _ns(t_ns)
        stamp = t if capture_ns is None else _ns(capture_ns)
        img = np.ascontiguousarray(np.asarray(depth_m, dtype="<f4"))
        if img.ndim == 4 and img.shape[:2] == (1, 1):
            img = img[0, 0]
        if img.ndim != 2:
            raise ValueError(f"depth image must have shape (H, W), got {np.shape(depth_m)}")
        h, w = img.shape
        msg = RawImage(frame_id=CAMERA_FRAME, width=w, height=h, encoding="32FC1", step=4 * w, data=img.tobytes())
        self._timestamp(msg, stamp)
        with self._lock:
            self._check_open()
            if self._camera is not None and self._calibration_size != (w, h):
                self._write_calibration(t, w, h)
            self._write_proto(TOPICS["depth"], t, msg)
            max_range = None if self._camera is None else float(self._camera.max_range)
            mm = RawImage(frame_id=CAMERA_FRAME, width=w, height=h, encoding="16UC1", step=2 * w,
                          data=depth_to_mm(img, max_range).tobytes())
            self._timestamp(mm, stamp)
            self._write_proto(TOPICS["depth_mm"], t, mm)

    def camera(self, t_ns: int, camera: Any, width: int | None = None, height: int | None = None) -> None:
        """The camera, once at the flight's start: /tf_static base_link -> camera (the mount: `mount_pitch_deg`, the
        optical axes), /camera/calibration (foxglove.CameraCalibration of a `width` x `height` image, default the
        config's; pinhole K/P from dprl_flight.sim.camera.intrinsics) and an MCAP metadata record "camera".

        `camera`: a dprl_flight.config.CameraConfig (hfov_deg, vfov_deg, width, height, max_range, mount,
        mount_pitch_deg). With mount "body" the caller passes the attitude to pose() (roll, pitch): the camera then
        tilts with base_link; with "level" base_link carries the yaw only, as the gimbal holds the camera level.
        """
        t = _ns(t_ns)
        mount_pitch = math.radians(float(getattr(camera, "mount_pitch_deg", 0.0) or 0.0))
        rot = _quat_mul(_axis_quat(1, -mount_pitch), CAMERA_OPTICAL_ROTATION)
        tf = FrameTransform(parent_frame_id=VEHICLE_FRAME, child_frame_id=CAMERA_FRAME,
                            translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=_quaternion(rot))
        w = int(camera.width if width is None else width)
        h = int(camera.height if height is None else height)
        info = {"mount": str(getattr(camera, "mount", "level")), "mount_pitch_deg": repr(math.degrees(mount_pitch)),
                "hfov_deg": repr(float(camera.hfov_deg)), "vfov_deg": repr(float(camera.vfov_deg)),
                "width": str(w), "height": str(h), "max_range_m": repr(float(camera.max_range)),
                "no_return_value_m": repr(float(np.float32(camera.max_range))),
                "no_return": _NO_RETURN_NOTE}
        with self._lock:
            self._check_open()
            if self._camera is not None:
                raise RuntimeError(f"{self._name}: camera() was already called for this log")
            self._camera = camera
            self._timestamp(tf, t)
            self._write_proto(TOPICS["tf_static"], t, tf)
            self._write_calibration(t, w, h)
            if self._mcap is not None:
                self._mcap.add_metadata("camera", info)
                self._sync()
            self.metadata["camera"] = info

    def _write_calibration(self, t: int, w: int, h: int) -> None:
        from dprl_flight.sim.camera import intrinsics  # the renderer's own focal lengths (imported late: numba)

        fx, fy = intrinsics(self._camera, w, h)
        # the renderer's pixel j spans [j, j + 1) with its ray through j + 0.5 - W/2; a pinhole model (Foxglove's,
        # ROS's) puts pixel j's centre at coordinate j: so the principal point is (W/2 - 0.5, H/2 - 0.5)
        cx, cy = w / 2 - 0.5, h / 2 - 0.5
        msg = CameraCalibration(frame_id=CAMERA_FRAME, width=w, height=h, distortion_model="plumb_bob",
                                D=[0.0] * 5, K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                                R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                                P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        self._timestamp(msg, t)
        self._write_proto(TOPICS["calibration"], t, msg)
        self._calibration_size = (w, h)

    def pose(self, t_ns: int, position_enu: Any, yaw: float, time_boot_ms: int | None = None,
             attitude: tuple[float, float] | None = None) -> None:
        """/tf (world -> base_link) and /pose at `position_enu` (x, y, z; z up) with `yaw` (rad, CCW from +x).

        `t_ns`: the log time (host clock). `time_boot_ms`: the autopilot's stamp of this position (int ms since its
        boot, LOCAL_POSITION_NED.time_boot_ms), or None; when given, the messages' `timestamp` is that time on the
        log clock (see the module docstring), else `t_ns`. `attitude`: (roll, pitch) rad to tilt base_link by
        (Rz(yaw) Ry(-pitch) Rx(roll), docs/camera.md), for a body-mounted camera; None: the yaw only.
        """
        t = _ns(t_ns)
        boot = _boot_ns(time_boot_ms)
        p = np.asarray(position_enu, dtype=np.float64).reshape(-1)
        if p.shape != (3,):
            raise ValueError(f"position_enu must have 3 values, got {np.shape(position_enu)}")
        x, y, z = (float(v) for v in p)
        yaw = float(yaw)
        roll, pitch = (0.0, 0.0) if attitude is None else (float(attitude[0]), float(attitude[1]))
        if not (math.isfinite(roll) and math.isfinite(pitch)):
            roll = pitch = 0.0
        qt = _attitude_quat(yaw, roll, pitch)
        q = _quaternion(qt)
        with self._lock:
            self._check_open()
            stamp = t if boot is None else self._autopilot_stamp(t, boot)
            stamp = max(stamp, t if self._first_t is None else self._first_t)  # never before the log's start
            tf = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=VEHICLE_FRAME,
                                translation=Vector3(x=x, y=y, z=z), rotation=q)
            self._timestamp(tf, stamp)
            pose = PoseInFrame(frame_id=WORLD_FRAME, pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=q))
            self._timestamp(pose, stamp)
            self._write_proto(TOPICS["tf"], t, tf)
            self._write_proto(TOPICS["pose"], t, pose)
            self._trajectory.append((t, x, y, z, qt))
            last = self._trajectory_published_ns
            if last is None or t - last >= TRAJECTORY_PERIOD_NS:
                self._publish_trajectory(t)
            self._publish_recent_trajectory(t)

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
            Pose(position=Vector3(x=px, y=py, z=pz), orientation=_quaternion(pq)) for _, px, py, pz, pq in points])
        self._timestamp(msg, t)
        self._write_proto(TOPICS["trajectory"], t, msg)
        self._trajectory_published_ns = t
        self._trajectory_published_len = n

    def _publish_recent_trajectory(self, t: int) -> None:
        # from the last /trajectory's final pose (shared, so the two lines join) to the newest: <= one period of poses
        points = self._trajectory[max(0, self._trajectory_published_len - 1):]
        msg = PosesInFrame(frame_id=WORLD_FRAME, poses=[
            Pose(position=Vector3(x=px, y=py, z=pz), orientation=_quaternion(pq)) for _, px, py, pz, pq in points])
        self._timestamp(msg, t)
        self._write_proto(TOPICS["trajectory_recent"], t, msg)

    def obstacles(self, t_ns: int, world: Any, goal: Any = None, goal_radius: float = 2.0) -> None:
        """/world/obstacles: one foxglove.SceneUpdate with the world's solids (and the goal sphere if known).

        `world`: a dprl_flight.sim.world.World (cylinders (K, 4) [x, y, r, h] with cylinder_base, boxes, ellipsoids,
        bounds, start, goal; docs/worlds.md). Cylinders are CylinderPrimitives (a raised one from its base to its
        top), boxes CubePrimitives (centred between z0 and z1, turned by the yaw about z), ellipsoids
        SpherePrimitives (size 2 rx, 2 ry, 2 rz). `goal` overrides world.goal (e.g. the goal sampled for this
        flight); `goal_radius` sizes the goal sphere (the acceptance radius). The bounds, start, goal and name go
        into the entity metadata so that the reader can rebuild the World; with solids beyond ground cylinders also
        "solids", their world-file rows as JSON, so that the rebuilt World is exact (a cylinder world's scene is
        what it always was). Call once per log.
        """
        t = _ns(t_ns)
        cyl = np.asarray(world.cylinders, dtype=np.float64).reshape(-1, 4)
        base = getattr(world, "cylinder_base", None)
        base = np.zeros(len(cyl)) if base is None else np.asarray(base, dtype=np.float64).reshape(-1)
        boxes = _solid_rows(getattr(world, "boxes", None), 7)
        ellipsoids = _solid_rows(getattr(world, "ellipsoids", None), 6)
        explicit_goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(3)
        goal = getattr(world, "goal", None) if goal is None else goal
        goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(3)
        grey = Color(r=0.37, g=0.43, b=0.49, a=0.9)
        level = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        # base 0: centre 0.5 h and length h, as always
        cylinders = [
            CylinderPrimitive(pose=Pose(position=Vector3(x=float(x), y=float(y), z=0.5 * (float(b) + float(h))),
                                        orientation=level),
                              size=Vector3(x=2.0 * float(r), y=2.0 * float(r), z=float(h) - float(b)),
                              bottom_scale=1.0, top_scale=1.0, color=grey)
            for (x, y, r, h), b in zip(cyl, base)]
        brown = Color(r=0.55, g=0.45, b=0.36, a=0.9)
        cubes = [
            CubePrimitive(pose=Pose(position=Vector3(x=float(x), y=float(y), z=0.5 * (float(z0) + float(z1))),
                                    orientation=_quaternion_yaw(math.radians(float(yaw)))),
                          size=Vector3(x=float(sx), y=float(sy), z=float(z1) - float(z0)), color=brown)
            for x, y, sx, sy, yaw, z0, z1 in boxes]
        green = Color(r=0.30, g=0.55, b=0.30, a=0.8)
        spheres = [
            SpherePrimitive(pose=Pose(position=Vector3(x=float(x), y=float(y), z=float(z)), orientation=level),
                            size=Vector3(x=2.0 * float(rx), y=2.0 * float(ry), z=2.0 * float(rz)), color=green)
            for x, y, z, rx, ry, rz in ellipsoids]
        info = {
            "name": str(getattr(world, "name", "") or ""),
            "bounds": json.dumps(_jsonable(np.asarray(world.bounds, dtype=np.float64))),
            "start": json.dumps(_jsonable(np.asarray(world.start, dtype=np.float64))),
            "goal": json.dumps(None if goal is None else _jsonable(goal)),
            "world_goal": json.dumps(None if getattr(world, "goal", None) is None
                                     else _jsonable(np.asarray(world.goal, dtype=np.float64))),
        }
        if len(boxes) or len(ellipsoids) or np.any(base != 0.0):
            # the rows as in a world file (a raised cylinder with its base as a 5th number): exact floats, where the
            # primitives hold sums and a quaternion
            info["solids"] = json.dumps({
                "cylinders": [[float(v) for v in row] + ([float(b)] if b != 0.0 else []) for row, b in zip(cyl, base)],
                "boxes": _jsonable(boxes), "ellipsoids": _jsonable(ellipsoids)})
        entity = SceneEntity(frame_id=WORLD_FRAME, id="obstacles", frame_locked=False, cylinders=cylinders,
                             cubes=cubes, spheres=spheres,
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
                raise RuntimeError(f"{self._name}: obstacles() was already called for this log")
            self._write_proto(TOPICS["obstacles"], t, SceneUpdate(entities=entities))
            self._obstacles_written = True
            if explicit_goal is not None and self._goal is None:
                self._goal = explicit_goal

    def vehicle_state(self, t_ns: int, state: Mapping[str, Any]) -> None:
        """/vehicle/state: the keys of its schema (JSON_SCHEMAS["/vehicle/state"]); numbers, strings, bools, lists.

        Where the ENU entries are given and the NED ones are not, position_ned / velocity_ned / yaw_ned are added
        (dprl_flight.frames, the one place that converts); `speed` from velocity_enu when not given; `goal_distance`
        from position_enu when not given and obstacles() was given the flight's goal. A key whose value is None or
        not finite (a NaN position before the first LOCAL_POSITION_NED) is left out: the schema has no nulls.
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
        if "speed" not in out and out.get("velocity_enu") is not None:
            out["speed"] = float(np.linalg.norm(np.asarray(out["velocity_enu"], dtype=np.float64)))
        if "goal_distance" not in out and out.get("position_enu") is not None and self._goal is not None:
            out["goal_distance"] = float(np.linalg.norm(np.asarray(out["position_enu"], dtype=np.float64)
                                                        - self._goal))
        if out.get("time_boot_ms") is not None and (isinstance(out["time_boot_ms"], bool) or not isinstance(
                out["time_boot_ms"], (int, np.integer))):
            raise TypeError(f"time_boot_ms is int milliseconds, got {out['time_boot_ms']!r}")
        payload = {}
        for key, value in _jsonable(out).items():
            if value is None or (isinstance(value, list) and any(v is None for v in value)):
                continue
            payload[key] = value
        with self._lock:
            self._check_open()
            self._write_json(TOPICS["vehicle_state"], t, payload)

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
        """/mavlink/setpoint: coordinate_frame (int MAV_FRAME), type_mask, vx, vy, vz, yaw_rate (the MAVLink frame's,
        as sent: dprl_flight.fly.link.MavLink.velocity_setpoint returns them), source ("policy" | "align" | "safety").

        A legacy `frame` key is accepted in place of coordinate_frame: an int is the MAV_FRAME; "heading" / "world"
        means vx..yaw_rate are the policy's action in that frame (ENU), converted here as the link converts them
        (heading -> MAV_FRAME_BODY_NED, world -> MAV_FRAME_LOCAL_NED). type_mask defaults to velocity + yaw rate.
        Other keys are refused (ValueError): every message follows the channel's schema."""
        t = _ns(t_ns)
        out = dict(fields)
        source = out.get("source")
        if source is not None and source not in SETPOINT_SOURCES:
            raise ValueError(f"setpoint source must be one of {SETPOINT_SOURCES}, got {source!r}")
        if "frame" in out:
            frame = out.pop("frame")
            if "coordinate_frame" in out:
                raise ValueError("setpoint: give coordinate_frame or frame, not both")
            if isinstance(frame, str):
                if frame not in ("heading", "world"):
                    raise ValueError(f"setpoint frame must be 'heading', 'world' or a MAV_FRAME int, got {frame!r}")
                v = np.array([float(out.get(k, 0.0)) for k in ("vx", "vy", "vz")])
                v = frames.heading_to_body_ned(v) if frame == "heading" else frames.enu_to_ned(v)
                out.update(vx=float(v[0]), vy=float(v[1]), vz=float(v[2]))
                if "yaw_rate" in out:
                    out["yaw_rate"] = float(frames.yaw_rate_enu_to_ned(float(out["yaw_rate"])))
                out["coordinate_frame"] = MAV_FRAME_BODY_NED if frame == "heading" else MAV_FRAME_LOCAL_NED
                out.setdefault("action_frame", frame)
            else:
                out["coordinate_frame"] = frame
        out.setdefault("type_mask", TYPE_MASK_VELOCITY_YAW_RATE)
        if "coordinate_frame" not in out:
            raise ValueError("setpoint: coordinate_frame (the MAV_FRAME of vx, vy, vz) is missing")
        unknown = sorted(set(out) - set(SETPOINT_KEYS))
        if unknown:
            raise ValueError(f"setpoint: keys {unknown} are not in the schema (allowed: {list(SETPOINT_KEYS)})")
        if "action_frame" in out and out["action_frame"] not in ("heading", "world"):
            raise ValueError(f"setpoint action_frame must be 'heading' or 'world', got {out['action_frame']!r}")
        for key in ("coordinate_frame", "type_mask"):
            if isinstance(out[key], bool) or not isinstance(out[key], (int, np.integer)):
                raise TypeError(f"setpoint {key} must be an int, got {out[key]!r}")
        with self._lock:
            self._check_open()
            self._write_json(TOPICS["setpoint"], t, out)

    def mavlink(self, t_ns: int, direction: str, msg_type: str, fields: Mapping[str, Any],
                raw: bytes | None = None) -> None:
        """/mavlink/in or /mavlink/out: one MAVLink message (type name, decoded fields, raw bytes as base64; no "raw"
        key when `raw` is None)."""
        t = _ns(t_ns)
        if direction not in ("in", "out"):
            raise ValueError(f"direction must be 'in' or 'out', got {direction!r}")
        payload = {"direction": direction, "type": str(msg_type), "fields": dict(fields or {})}
        if raw is not None:
            payload["raw"] = base64.b64encode(bytes(raw)).decode("ascii")
        with self._lock:
            self._check_open()
            self._write_json(TOPICS[f"mavlink_{direction}"], t, payload)

    def event(self, t_ns: int, kind: str, text: str, **data: Any) -> None:
        """/events: {"kind", "text", **data} (data: the keys JSON_SCHEMAS["/events"] declares; None values are left
        out); kinds used by the product: "phase", "mode", "arming", "safety", "end" (reason=...), "error", ... (the
        schema's description). Mirrored on /log as a foxglove.Log (name = kind, message = text, level: see
        `log_level`) for Foxglove's Log panel."""
        t = _ns(t_ns)
        reserved = {"kind", "text"} & set(data)
        if reserved:
            raise ValueError(f"event data may not use the keys {sorted(reserved)}")
        payload = {"kind": str(kind), "text": str(text), **{k: v for k, v in data.items() if v is not None}}
        entry = Log(level=log_level(kind, data), message=str(text), name=str(kind))
        self._timestamp(entry, t)
        with self._lock:
            self._check_open()
            self._write_json(TOPICS["events"], t, payload)
            self._write_proto(TOPICS["log"], t, entry)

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

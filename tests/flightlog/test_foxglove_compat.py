"""A dprl-fly flight log read back the way Foxglove reads it: the `mcap` library's reader (not dprl's reader.py),
Foxglove's JSON-schema rules (foxglove_rules.py, a port of @foxglove/mcap-support's parseJsonSchema) and the
canonical foxglove_schemas_protobuf classes.

The flights are real bridge flights, lock-step against tests/fly/fake_link.py's scripted autopilot (the policy
runtime, safety layer and flight log are the product's): a level camera, and a body-mounted one tilted on its mount
with the vehicle reporting roll and pitch. The log is opened as dprl-fly opens it (obstacles first, at the start).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader

from dprl_flight import frames
from dprl_flight.flightlog import writer as writer_mod
from dprl_flight.flightlog.live import LATCHED_TOPICS
from dprl_flight.flightlog.reader import read_flight_log
from dprl_flight.flightlog.writer import JSON_SCHEMAS, TOPICS, FlightLogWriter
from dprl_flight.fly.bridge import ExitCode
from dprl_flight.fly.depth import SimDepth
from tests.fly.conftest import ROOT, _start_sitl
from tests.fly.conftest import actor_onnx  # noqa: F401 - the session fixture: an untrained actor
from tests.fly.test_bridge import ENV, _fly_cli
from tests.fly.test_bridge_lockstep import GOAL_ENU, LockstepFlight

from .foxglove_rules import FoxgloveSchemaError, parse_json_schema

ROLL, PITCH, MOUNT_PITCH_DEG = 0.08, -0.12, -10.0


class BodyRuntime:
    """The policy runtime, its camera config changed to a body mount tilted MOUNT_PITCH_DEG (what the bridge reads)."""

    def __init__(self, inner):
        self._inner = inner
        cam = dataclasses.replace(inner.cfg.camera, mount="body", mount_pitch_deg=MOUNT_PITCH_DEG)
        self.cfg = dataclasses.replace(inner.cfg, camera=cam)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def _fly(actor, tmp_path, body: bool):
    wrap_runtime = BodyRuntime if body else None
    wrap_depth = None
    if body:
        def wrap_depth(depth):
            cam = dataclasses.replace(depth.cfg.camera, mount="body", mount_pitch_deg=MOUNT_PITCH_DEG)
            return SimDepth(dataclasses.replace(depth.cfg, camera=cam), depth.world, clock=depth.clock)
    t_start = time.time_ns()
    f = LockstepFlight(actor, tmp_path, wrap_depth=wrap_depth, wrap_runtime=wrap_runtime)
    if body:
        f.link.roll, f.link.pitch = ROLL, PITCH
    f.log.obstacles(time.time_ns(), f.world, goal=GOAL_ENU, goal_radius=f.runtime.cfg.episode.accept_radius)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK, f.out.getvalue()
    return f, t_start, time.time_ns(), log


@pytest.fixture(scope="module")
def level_flight(actor_onnx, tmp_path_factory):  # noqa: F811
    return _fly(actor_onnx, tmp_path_factory.mktemp("level"), body=False)


@pytest.fixture(scope="module")
def body_flight(actor_onnx, tmp_path_factory):  # noqa: F811
    return _fly(actor_onnx, tmp_path_factory.mktemp("body"), body=True)


class CliFlight:
    """What a test reads of a dprl-fly CLI flight: the log path and the camera of its policy."""

    def __init__(self, log_path, camera):
        self.log_path = log_path
        self.runtime = self.bridge = self
        self.cfg = type("Cfg", (), {"camera": camera})


@pytest.fixture(scope="module")
def sitl_flight(actor_onnx, tmp_path_factory):  # noqa: F811
    """A short dprl-fly flight (the CLI, MAVLink over loopback UDP) against dprl-sitl's ArduCopter at 2x."""
    from dprl_flight.policy.runtime import PolicyRuntime

    tmp = tmp_path_factory.mktemp("sitl")
    sitl = _start_sitl(tmp, "ardupilot", 2.0, 60.0, None, ())
    try:
        log_path = tmp / "flight.mcap"
        t_start = time.time_ns()
        r = subprocess.run(_fly_cli(sitl, actor_onnx, "--log", str(log_path), "--max-time", "3", "--setup-timeout",
                                    "30"), cwd=ROOT, capture_output=True, text=True, timeout=120, env=ENV)
        t_end = time.time_ns()
        assert r.returncode == 0, f"{r.stdout[-3000:]}\n{r.stderr[-2000:]}\n--- sitl ---\n{sitl.output()[-2000:]}"
    finally:
        sitl.stop()
    return CliFlight(log_path, PolicyRuntime(actor_onnx).cfg.camera), t_start, t_end, read_flight_log(log_path)


# ------------------------------------------------------------------------- reading as Foxglove does


def _proto_class(schema_name: str):
    """The canonical class of a foxglove.* schema (foxglove_schemas_protobuf)."""
    assert schema_name.startswith("foxglove."), schema_name
    name = schema_name.split(".", 1)[1]
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)


def _read_mcap(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=True))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return summary, messages, metadata


def _check_declared(schema: dict, value, path: str) -> None:
    """Every key of a JSON message is declared in its schema (with the declared type; no nulls); an object schema
    with empty properties is free-form (MavlinkMessage.fields)."""
    kind = schema["type"]
    if kind == "object":
        assert isinstance(value, dict), (path, value)
        props = schema["properties"]
        if props:
            undeclared = set(value) - set(props)
            assert not undeclared, f"{path}: keys {sorted(undeclared)} are not in the schema"
            for key, v in value.items():
                _check_declared(props[key], v, f"{path}.{key}")
    elif kind == "array":
        assert isinstance(value, list), (path, value)
        for i, v in enumerate(value):
            _check_declared(schema["items"], v, f"{path}[{i}]")
    elif kind == "string":
        assert isinstance(value, str), (path, value)
    elif kind == "boolean":
        assert isinstance(value, bool), (path, value)
    elif kind == "integer":
        assert isinstance(value, int) and not isinstance(value, bool), (path, value)
    elif kind == "number":
        assert isinstance(value, (int, float)) and not isinstance(value, bool), (path, value)
    else:
        raise AssertionError(f"{path}: type {kind!r}")


def _frame_ids(schema_name: str, msg) -> list[str]:
    if schema_name in ("foxglove.RawImage", "foxglove.CameraCalibration", "foxglove.PoseInFrame",
                       "foxglove.PosesInFrame"):
        return [msg.frame_id]
    if schema_name == "foxglove.SceneUpdate":
        return [e.frame_id for e in msg.entities]
    if schema_name == "foxglove.FrameTransform":
        return [msg.parent_frame_id, msg.child_frame_id]
    if schema_name == "foxglove.FrameTransforms":
        return [f for tf in msg.transforms for f in (tf.parent_frame_id, tf.child_frame_id)]
    return []


@pytest.mark.parametrize("which", ["sitl_flight", "level_flight", "body_flight"])
def test_a_flight_log_reads_as_foxglove_reads_it(which, request):
    f, t_start, t_end, _ = request.getfixturevalue(which)
    summary, messages, metadata = _read_mcap(f.log_path)

    # the structure: a summary with statistics, chunk indexes, every channel and schema
    assert summary is not None and summary.statistics is not None and summary.chunk_indexes
    stats = summary.statistics
    assert stats.message_count == len(messages) > 0
    topics = {c.topic for c in summary.channels.values()}
    for topic in ("/camera/depth", "/camera/calibration", "/tf", "/tf_static", "/pose", "/trajectory",
                  "/world/obstacles", "/vehicle/state", "/policy/tick", "/mavlink/setpoint", "/events", "/log"):
        assert topic in topics, topic
    if which == "sitl_flight":  # the lock-step fake autopilot speaks no MAVLink
        assert {"/mavlink/in", "/mavlink/out"} <= topics
    assert topics <= set(TOPICS.values()), topics - set(TOPICS.values())
    assert set(LATCHED_TOPICS) <= topics

    # nothing before the flight: the statistics, the chunk indexes and every message's own stamp
    first = min(m.log_time for _, _, m in messages)
    assert t_start <= stats.message_start_time == first <= stats.message_end_time <= t_end
    assert all(ci.message_start_time >= t_start for ci in summary.chunk_indexes)
    for schema, channel, message in messages:
        assert message.publish_time == message.log_time
        assert schema is not None, f"{channel.topic}: a channel without a schema"

    by_topic = defaultdict(list)
    for schema, channel, message in messages:
        if schema.encoding == "jsonschema":
            assert channel.message_encoding == "json"
            root = json.loads(schema.data)
            _, postprocess = parse_json_schema(root, schema.name)  # raises as Foxglove would
            value = json.loads(message.data)
            _check_declared(root, value, channel.topic)
            postprocess(value)  # base64 fields decode
            by_topic[channel.topic].append((message.log_time, value))
        else:
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf", channel.topic
            msg = _proto_class(schema.name).FromString(message.data)
            assert msg.SerializeToString() == message.data, channel.topic  # nothing the canonical schema lacks
            if hasattr(msg, "timestamp"):
                # /pose and /tf carry the autopilot's clock (the lock-step fake's runs faster than the host's)
                assert msg.timestamp.ToNanoseconds() >= t_start, channel.topic
            if schema.name == "foxglove.SceneUpdate":
                assert all(e.timestamp.ToNanoseconds() >= t_start for e in msg.entities)
            by_topic[channel.topic].append((message.log_time, msg, schema.name))

    # every frame id used is reachable from "world" through the log's transforms
    edges = defaultdict(set)
    used = set()
    for topic, items in by_topic.items():
        for item in items:
            if len(item) == 3:
                _, msg, name = item
                used.update(_frame_ids(name, msg))
                if name == "foxglove.FrameTransform":
                    edges[msg.parent_frame_id].add(msg.child_frame_id)
    reachable, todo = {"world"}, ["world"]
    while todo:
        for child in edges[todo.pop()]:
            if child not in reachable:
                reachable.add(child)
                todo.append(child)
    assert used and used <= reachable, used - reachable
    assert {"world", "base_link", "camera"} <= used

    # /camera/calibration is the size of /camera/depth, before the first image
    calibs = by_topic["/camera/calibration"]
    depths = by_topic["/camera/depth"]
    assert calibs and depths and calibs[0][0] <= depths[0][0]
    for t, img, _ in depths:
        cal = [c for tc, c, _ in calibs if tc <= t][-1]
        assert (cal.width, cal.height) == (img.width, img.height) and cal.frame_id == img.frame_id == "camera"
    (t_static, tf_static, _), = by_topic["/tf_static"]
    assert (tf_static.parent_frame_id, tf_static.child_frame_id) == ("base_link", "camera")

    # /log mirrors /events
    events, logs = by_topic["/events"], by_topic["/log"]
    assert [e["kind"] for _, e in events] == [m.name for _, m, _ in logs]
    assert [e["text"] for _, e in events] == [m.message for _, m, _ in logs]
    assert [t for t, _ in events] == [t for t, _, _ in logs]

    # the plot fields
    states = [s for _, s in by_topic["/vehicle/state"]]
    # the bridge records the vehicle in every phase; a setpoint is commanded in ALIGN and FLY (dprl-sitl --live's
    # states have no phase)
    flying = [s for s in states if "position_enu" in s and s.get("phase", "FLY") in ("ALIGN", "FLY")]
    assert flying and all({"speed", "goal_distance", "commanded_velocity_enu"} <= set(s) for s in flying)
    for s in flying:
        assert s["speed"] == pytest.approx(float(np.linalg.norm(s["velocity_enu"])))
        if which != "sitl_flight":
            assert s["goal_distance"] == pytest.approx(float(np.linalg.norm(np.subtract(s["position_enu"],
                                                                                         GOAL_ENU))))
    if which == "sitl_flight":
        outs = [m for _, m in by_topic["/mavlink/out"]]
        assert outs and all("raw" in m for m in outs)
        assert any(m["type"] == "SET_POSITION_TARGET_LOCAL_NED" for m in outs)

    # the no-return convention is in the metadata
    assert "depth_no_return" in metadata["flightlog"]
    assert float(metadata["camera"]["no_return_value_m"]) == f.runtime.cfg.camera.max_range


def _rotate(q, v):
    """Rotate vector v by the (x, y, z, w) quaternion q."""
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return r @ np.asarray(v, dtype=float)


def test_the_camera_is_an_optical_frame_on_its_mount_and_the_calibration_is_the_renderers(level_flight, body_flight):
    from dprl_flight.sim.camera import intrinsics

    for f, _, _, log in (level_flight, body_flight):
        cam = f.bridge.runtime.cfg.camera
        (_, tf), = log.messages("/tf_static")
        q = tuple(tf["rotation"][k] for k in "xyzw")
        m = math.radians(cam.mount_pitch_deg)
        # optical z (forward) is base_link's forward pitched by the mount; x right; y down (level mount: no roll)
        np.testing.assert_allclose(_rotate(q, [0, 0, 1]), [math.cos(m), 0, math.sin(m)], atol=1e-12)
        np.testing.assert_allclose(_rotate(q, [1, 0, 0]), [0, -1, 0], atol=1e-12)
        np.testing.assert_allclose(_rotate(q, [0, 1, 0]), [math.sin(m), 0, -math.cos(m)], atol=1e-12)
        (_, cal), = log.messages("/camera/calibration")
        fx, fy = intrinsics(cam, cal["width"], cal["height"])
        assert cal["K"] == pytest.approx([fx, 0, cal["width"] / 2 - 0.5, 0, fy, cal["height"] / 2 - 0.5, 0, 0, 1])
        assert cal["P"][:3] == pytest.approx([fx, 0, cal["width"] / 2 - 0.5])
        img = log.depth_images()[0][1]
        assert img.shape == (cal["height"], cal["width"])
        assert log.metadata["camera"]["mount"] == cam.mount


def test_a_pixel_ray_through_the_logged_frames_is_the_renderers_ray(body_flight):
    """The renderer's world ray of a pixel (camera_rotation, docs/camera.md) equals the ray Foxglove builds from the
    calibration (K^-1 [u, v, 1] in the optical frame), turned by /tf_static and the body flight's /tf."""
    from dprl_flight.sim.camera import camera_rotation, intrinsics

    f, _, _, log = body_flight
    cam = f.bridge.runtime.cfg.camera
    (_, tfs), = log.messages("/tf_static")
    q_cam = tuple(tfs["rotation"][k] for k in "xyzw")
    _, tf = log.messages("/tf")[-1]
    q_body = tuple(tf["rotation"][k] for k in "xyzw")
    yaw = log.yaws()[-1]
    h, w = cam.height, cam.width
    fx, fy = intrinsics(cam)
    rot = camera_rotation(ROLL, PITCH, yaw, math.radians(cam.mount_pitch_deg))
    for i, j in ((0, 0), (h - 1, w - 1), (h // 3, 2 * w // 3)):
        d_sim = rot @ np.array([1.0, -(j + 0.5 - w / 2) / fx, -(i + 0.5 - h / 2) / fy])
        cx, cy = w / 2 - 0.5, h / 2 - 0.5
        d_opt = np.array([(j - cx) / fx, (i - cy) / fy, 1.0])
        d_world = _rotate(q_body, _rotate(q_cam, d_opt))
        np.testing.assert_allclose(d_world, d_sim, atol=1e-9)


def test_a_body_camera_flight_tilts_base_link_and_keeps_the_yaw(body_flight, level_flight):
    f, _, _, log = body_flight
    states = [s for _, s in log.messages("/vehicle/state") if "position_enu" in s]
    yaws = log.yaws()
    poses = log.messages("/pose")
    assert len(yaws) == len(poses) > 0
    for (_, p), yaw in zip(poses, yaws):
        q = tuple(p["pose"]["orientation"][k] for k in "xyzw")
        fwd = _rotate(q, [1, 0, 0])
        assert fwd[2] == pytest.approx(math.sin(PITCH), abs=1e-9)  # nose up by the pitch
        assert math.atan2(fwd[1], fwd[0]) == pytest.approx(yaw, abs=1e-9)
    assert {round(s["roll"], 6) for s in states} == {ROLL} and {round(s["pitch"], 6) for s in states} == {PITCH}
    # the reader's yaws agree with the bridge's yaw on /vehicle/state at the same log time
    yaw_at = {t: s["yaw"] for t, s in log.messages("/vehicle/state") if "yaw" in s}
    for (t, _), yaw in zip(poses, yaws):
        assert float(frames.wrap_angle(yaw - yaw_at[t])) == pytest.approx(0.0, abs=1e-9)
    # a level camera's base_link carries the yaw only
    _, _, _, level = level_flight
    for _, p in level.messages("/pose"):
        o = p["pose"]["orientation"]
        assert o["x"] == 0.0 and o["y"] == 0.0


def test_commanded_velocity_is_the_setpoint_in_the_world_frame(level_flight):
    """/vehicle/state's commanded_velocity_enu equals the world-frame velocity the fake autopilot took from the
    setpoint of that tick (FakeLink turns a heading-frame command by its own yaw), tick by tick."""
    f, _, _, log = level_flight
    commanded = [s["commanded_velocity_enu"] for _, s in log.messages("/vehicle/state") if s["phase"] in ("ALIGN", "FLY")]
    fly_setpoints = [v[:3] for t, mode, v in f.link.setpoints]
    # the FLY loop's setpoints, one per tick, in order (the fake turns a heading command by its yaw of that instant,
    # the bridge by the last ATTITUDE's: hence the tolerance)
    n = len(commanded)
    assert n > 10
    matches = [k for k in range(len(fly_setpoints) - n + 1)
               if np.allclose(fly_setpoints[k:k + n], commanded, atol=1e-2)]
    assert matches, "no run of the autopilot's setpoints equals the logged commanded velocities"
    sp = [m for _, m in log.messages("/mavlink/setpoint")]
    assert all(m["coordinate_frame"] in (1, 8) and m["type_mask"] == 1479 for m in sp)


def test_the_writers_mavlink_constants_are_the_dialects():
    from dprl_flight.fly.dialects import MAV, TYPE_MASK_VELOCITY_YAW_RATE

    assert writer_mod.TYPE_MASK_VELOCITY_YAW_RATE == TYPE_MASK_VELOCITY_YAW_RATE
    assert writer_mod.MAV_FRAME_LOCAL_NED == MAV.MAV_FRAME_LOCAL_NED
    assert writer_mod.MAV_FRAME_BODY_NED == MAV.MAV_FRAME_BODY_NED


def test_log_levels():
    from foxglove_schemas_protobuf.Log_pb2 import Log

    level = writer_mod.log_level
    assert level("safety") == Log.Level.WARNING
    assert level("error") == level("crash") == level("failsafe") == Log.Level.ERROR
    assert level("end", {"reason": "the vehicle reported a crash"}) == Log.Level.ERROR
    assert level("end", {"reason": "goal reached (1.2 m)"}) == Log.Level.INFO
    assert level("statustext", {"severity": 2}) == Log.Level.ERROR
    assert level("statustext", {"severity": 4}) == Log.Level.WARNING
    assert level("statustext", {"severity": 6}) == level("phase") == Log.Level.INFO


def test_a_legacy_setpoint_frame_is_converted_to_the_mavlink_frame(tmp_path):
    path = tmp_path / "sp.mcap"
    with FlightLogWriter(path) as log:
        log.setpoint(10, {"frame": "heading", "vx": 1.0, "vy": 2.0, "vz": 3.0, "yaw_rate": 0.5, "source": "policy"})
        log.setpoint(11, {"frame": "world", "vx": 1.0, "vy": 2.0, "vz": 3.0, "yaw_rate": 0.5, "source": "policy"})
        log.setpoint(12, {"frame": 8, "vx": 1.0, "vy": 0.0, "vz": 0.0, "yaw_rate": 0.0})
        with pytest.raises(ValueError, match="not in the schema"):
            log.setpoint(13, {"coordinate_frame": 1, "vx": 0.0, "speed": 1.0})
        with pytest.raises(TypeError):
            log.setpoint(13, {"coordinate_frame": "heading"})
        with pytest.raises(ValueError, match="coordinate_frame"):
            log.setpoint(13, {"vx": 1.0})
        with pytest.raises(ValueError, match="action_frame"):
            log.setpoint(13, {"coordinate_frame": 1, "action_frame": "body"})
        log.setpoint(14, {"coordinate_frame": 1, "vx": 0.0, "action_frame": "world"})
    sp = [m for _, m in read_flight_log(path).messages("/mavlink/setpoint")]
    assert sp[0] == {"vx": 1.0, "vy": -2.0, "vz": -3.0, "yaw_rate": -0.5, "source": "policy", "coordinate_frame": 8,
                     "type_mask": 1479, "action_frame": "heading"}
    assert (sp[1]["coordinate_frame"], sp[1]["vx"], sp[1]["vy"], sp[1]["vz"]) == (1, 2.0, 1.0, -3.0)
    assert sp[2]["coordinate_frame"] == 8 and "frame" not in sp[2] and "action_frame" not in sp[2]
    assert sp[3]["action_frame"] == "world"


def test_nothing_the_writer_stamps_precedes_the_first_message(tmp_path):
    """An autopilot stamp that maps before the log's first message (a pose measured before it) is held at it."""
    path = tmp_path / "early.mcap"
    t0 = 1_700_000_000_000_000_000
    with FlightLogWriter(path) as log:
        log.event(t0, "phase", "-> FLY", phase="FLY")
        log.pose(t0 + 10, [0, 0, 5], 0.0, time_boot_ms=5000)
        log.pose(t0 + 20, [0, 0, 5], 0.0, time_boot_ms=4000)  # 1 s earlier on the autopilot clock
    summary, messages, _ = _read_mcap(path)
    assert summary.statistics.message_start_time == t0
    for schema, _, message in messages:
        if schema.encoding == "protobuf":
            msg = _proto_class(schema.name).FromString(message.data)
            if hasattr(msg, "timestamp"):
                assert msg.timestamp.ToNanoseconds() >= t0


# ------------------------------------------------------------------------------ the rules themselves

# The schemas the writer had before issue 19, as Foxglove's parser met them (it dropped these channels).
OLD_SCHEMAS = {
    "dprl_flight.MavlinkMessage": {
        "type": "object",
        "properties": {"direction": {"type": "string"}, "type": {"type": "string"}, "fields": {"type": "object"},
                       "raw": {"type": ["string", "null"], "contentEncoding": "base64"}}},
    "dprl_flight.Setpoint": {
        "type": "object",
        "properties": {"frame": {"type": ["integer", "string"]}, "vx": {"type": "number"}}},
    "dprl_flight.PolicyTick": {
        "type": "object",
        "properties": {"depth": {"$ref": "#/$defs/array"}, "state_named": {"type": "object"}},
        "$defs": {"array": {"type": "object", "properties": {"b64": {"type": "string",
                                                                      "contentEncoding": "base64"}}}}},
    "dprl_flight.VehicleState": {
        "type": "object", "properties": {"time_boot_ms": {"type": ["integer", "null"]}}},
}


@pytest.mark.parametrize("name", sorted(OLD_SCHEMAS))
def test_the_old_schemas_are_rejected(name):
    with pytest.raises(FoxgloveSchemaError):
        parse_json_schema(OLD_SCHEMAS[name], name)


@pytest.mark.parametrize("schema, where", [
    ({"type": "object", "properties": {"f": {"type": "object"}}}, "properties"),  # object without properties
    ({"type": "object", "properties": {"r": {"type": ["string", "null"]}}}, "r"),
    ({"type": "object", "properties": {"r": {"type": "null"}}}, "r"),
    ({"type": "object", "properties": {"d": {"$ref": "#/$defs/a"}}}, "d"),
    ({"type": "object", "properties": {"a": {"type": "array", "items": {"type": "array", "items": {}}}}}, "a"),
    ({"type": "object", "properties": {"a": {"type": "array"}}}, "a"),
    ({"type": "object", "properties": {"s": {"type": "string", "contentEncoding": "base16"}}}, "s"),
    ({"type": "object", "properties": {"a": {"type": "array", "items": {"type": "string",
                                                                       "contentEncoding": "base64"}}}}, "a"),
    ({"type": "object", "properties": {"e": {"oneOf": [{"const": 1}, {"const": "x"}]}}}, "e"),
    ({"type": "object", "properties": {"o": {"type": "object", "properties": {"deep": {"type": ["number"]}}}}},
     "o.deep"),
    ({"type": "array", "items": {"type": "number"}}, "object"),
    ({"properties": {}}, "object"),
])
def test_rules_reject_with_the_field_path(schema, where):
    with pytest.raises(FoxgloveSchemaError, match=where.replace(".", r"\.")):
        parse_json_schema(schema, "T")


def test_rules_accept_and_decode():
    schema = {"type": "object", "properties": {
        "b": {"type": "boolean"}, "i": {"type": "integer"}, "s": {"type": "string"},
        "raw": {"type": "string", "contentEncoding": "base64"},
        "free": {"type": "object", "properties": {}},
        "e": {"oneOf": [{"title": "A", "const": 1}, {"title": "B", "const": 2}]},
        "pts": {"type": "array", "items": {"type": "object", "properties": {"x": {"type": "number"}}}},
        "nested": {"type": "object", "properties": {"bytes": {"type": "string", "contentEncoding": "base64"}}},
    }}
    datatypes, post = parse_json_schema(schema, "T")
    assert {f["name"]: f["type"] for f in datatypes["T"]}["raw"] == "uint8"
    assert "T.pts" in datatypes and "T.nested" in datatypes and "T.free" in datatypes
    value = post({"raw": "AAE=", "nested": {"bytes": "/w=="}, "pts": [{"x": 1}]})
    assert value["raw"] == b"\x00\x01" and value["nested"]["bytes"] == b"\xff"
    with pytest.raises(FoxgloveSchemaError, match="raw"):
        post({"raw": "not base64!"})


@pytest.mark.parametrize("topic", sorted(JSON_SCHEMAS))
def test_every_writer_schema_is_accepted(topic):
    parse_json_schema(JSON_SCHEMAS[topic], JSON_SCHEMAS[topic]["title"])

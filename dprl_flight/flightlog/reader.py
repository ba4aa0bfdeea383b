"""Read a flight log written by `FlightLogWriter`: complete, cut short by a killed process, or with damaged bytes.

A complete file (footer and a summary whose CRC holds) is read chunk by chunk through the summary's ChunkIndex
records (offset and length of every chunk): a chunk that cannot be read (CRC mismatch, bad compression, records
that do not parse or decode) is skipped and listed in `FlightLog.corrupt` as (its byte offset, what), so that one
bad chunk costs only its own messages; `complete` stays True (the footer is intact) and `chunks_skipped` counts
the lost chunks of `chunks`. Damage to a chunk's header alone costs nothing: the index gives its extent and sizes,
and its data is kept when it passes its CRC check.

A file without its footer (the writer was killed, or the disk filled), or whose footer or summary is damaged, is
read record by record from the start: every record up to the last complete chunk is kept, the reading stops at
the first record that runs past the end of the file (`truncation` says where; `complete` is False). A record that
is there in full but unreadable is listed in `corrupt` and stepped over (by its length, or, when its header is
damaged, to the next plausible chunk record), so the chunks after it are read too.

Decoded messages: protobuf (foxglove.*) -> dict of plain values (timestamps as int ns; RawImage.data as a numpy
(H, W) array); JSON -> dict, where /policy/tick also gets numpy arrays depth_u8, state, action (bit-exact).
"""

from __future__ import annotations

import base64
import io
import math
import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.descriptor import FieldDescriptor
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Message, Metadata, MetadataIndex, Schema, Statistics
from mcap_protobuf.decoder import DecoderFactory

from dprl_flight import jsontext

__all__ = ["FlightLogError", "FlightLog", "read_flight_log", "decompress_chunk", "MAX_CHUNK_BYTES"]

_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])


class FlightLogError(ValueError):
    """The file is not a readable flight log; the message names the file."""


@dataclass
class FlightLog:
    """Everything read from one flight log.

    topics: topic -> [(t_ns, message)], in log-time order. schemas: topic -> schema name (e.g. foxglove.RawImage).
    metadata: record name -> {key: value} (strings, as stored). complete: the footer was present (and the data
    before it read to the end). corrupt: (byte offset, what) of each damaged record (empty for a sound file); the
    chunks_skipped of the file's `chunks` lost their messages.
    """

    path: Path
    topics: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = True
    truncation: str | None = None  # why a sequential read stopped early, None when it did not
    bytes_read: int = 0  # the end of the last complete record (the file size when complete)
    corrupt: list[tuple[int, str]] = field(default_factory=list)  # (byte offset, what) of each damaged record
    chunks: int = 0  # chunks in the file (from the summary's index), or seen by a sequential read
    chunks_skipped: int = 0  # chunks that could not be read: their messages are missing
    bytes_skipped: int = 0  # bytes a sequential read stepped over to find the next chunk after a damaged header

    def messages(self, topic: str) -> list[tuple[int, Any]]:
        return self.topics.get(topic, [])

    def ticks(self) -> list[dict]:
        """/policy/tick as dicts: t_ns, depth_u8 (uint8), state (float32), action (float32), extra."""
        return [{"t_ns": t, "depth_u8": m["depth_u8"], "state": m["state"], "action": m["action"],
                 "extra": m.get("extra", {})} for t, m in self.messages("/policy/tick")]

    def poses(self) -> np.ndarray:
        """(T, 4) float64 [t_s, x, y, z] from /pose (t_s = log time in seconds, as written)."""
        rows = [(t * 1e-9, m["pose"]["position"]["x"], m["pose"]["position"]["y"], m["pose"]["position"]["z"])
                for t, m in self.messages("/pose")]
        return np.array(rows, dtype=np.float64).reshape(-1, 4)

    def pose_stamps(self) -> np.ndarray:
        """(T,) int64 ns: when each /pose was measured, its message `timestamp` (the autopilot's time_boot_ms on the
        log clock when the writer was given it, else the log time); the log time where a message has none."""
        return np.array([m.get("timestamp") or t for t, m in self.messages("/pose")], dtype=np.int64)

    def yaws(self) -> np.ndarray:
        """(T,) ENU yaw of each /pose, from its quaternion: the heading of base_link's x axis, so also of a pose that
        carries roll and pitch (a body-mounted camera's flight: Rz(yaw) Ry(-pitch) Rx(roll))."""
        out = []
        for _, m in self.messages("/pose"):
            q = m["pose"]["orientation"]
            x, y, z, w = q["x"], q["y"], q["z"], q["w"]
            out.append(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
        return np.array(out, dtype=np.float64)

    def events(self, kind: str | None = None) -> list[dict]:
        """/events as dicts with t_ns added; only those of `kind` if given."""
        return [{"t_ns": t, **m} for t, m in self.messages("/events") if kind is None or m.get("kind") == kind]

    def depth_images(self) -> list[tuple[int, np.ndarray]]:
        return [(t, m["data"]) for t, m in self.messages("/camera/depth")]

    def world(self):
        """A dprl_flight.sim.world.World rebuilt from /world/obstacles, or None if the log has none.

        Cylinders from the CylinderPrimitives (a raised one's base below its centre by half its length), boxes
        from the CubePrimitives (the yaw from the quaternion about z), ellipsoids from the SpherePrimitives (radii
        half the size); where the entity's "solids" metadata holds the world-file rows (the writer's, for worlds
        beyond ground cylinders) with the same counts, those exact rows instead."""
        msgs = self.messages("/world/obstacles")
        if not msgs:
            return None
        from dprl_flight.sim.world import World

        cylinders, bases, boxes, ellipsoids, info = [], [], [], [], {}
        for entity in msgs[-1][1]["entities"]:
            if entity["id"] == "obstacles":
                info = {kv["key"]: kv["value"] for kv in entity["metadata"]}
                for c in entity["cylinders"]:
                    z, length = c["pose"]["position"].get("z"), c["size"]["z"]
                    if isinstance(z, bool) or not isinstance(z, (int, float)):
                        z = 0.5 * length  # a foreign scene without it: on the ground
                    base = z - 0.5 * length  # 0 exactly for a cylinder on the ground (centre 0.5 h, length h)
                    raised = base > 0.0  # else on the ground, its length the height (as read always)
                    cylinders.append([c["pose"]["position"]["x"], c["pose"]["position"]["y"],
                                      0.5 * c["size"]["x"], z + 0.5 * length if raised else length])
                    bases.append(base if raised else 0.0)
                for c in entity.get("cubes", []):
                    p, q, size = c["pose"]["position"], c["pose"]["orientation"], c["size"]
                    yaw = math.degrees(2.0 * math.atan2(q["z"], q["w"]))
                    yaw = yaw - 360.0 if yaw > 180.0 else yaw + 360.0 if yaw <= -180.0 else yaw
                    boxes.append([p["x"], p["y"], size["x"], size["y"], yaw, p["z"] - 0.5 * size["z"],
                                  p["z"] + 0.5 * size["z"]])
                for c in entity.get("spheres", []):
                    p, size = c["pose"]["position"], c["size"]
                    ellipsoids.append([p["x"], p["y"], p["z"], 0.5 * size["x"], 0.5 * size["y"], 0.5 * size["z"]])
        cyl = np.array(cylinders, dtype=np.float64).reshape(-1, 4)
        base = np.array(bases, dtype=np.float64).reshape(-1)
        box = np.array(boxes, dtype=np.float64).reshape(-1, 7)
        ell = np.array(ellipsoids, dtype=np.float64).reshape(-1, 6)
        exact = _solid_rows_metadata(info.get("solids"), len(cyl), len(box), len(ell))
        if exact is not None:
            cyl, base, box, ell = exact

        def load(key):
            try:
                return jsontext.loads(info[key])
            except (KeyError, ValueError):  # jsontext reports too-deep nesting as a ValueError (JSONDecodeError)
                return None

        bounds, start, goal = load("bounds"), load("start"), load("goal")
        pts = self.poses()[:, 1:]
        if bounds is None:  # an old or foreign log: the box around everything known
            half = 0.5 * np.hypot(box[:, 2], box[:, 3])
            parts = [pts, np.column_stack([cyl[:, 0], cyl[:, 1], cyl[:, 3]]),
                     np.column_stack([box[:, 0] - half, box[:, 1] - half, box[:, 6]]),
                     np.column_stack([box[:, 0] + half, box[:, 1] + half, box[:, 6]]),
                     ell[:, :3] - ell[:, 3:], ell[:, :3] + ell[:, 3:]]
            allp = np.vstack([p for p in parts if len(p)] or [np.zeros((1, 3))])
            bounds = np.column_stack([allp.min(axis=0) - 5.0, allp.max(axis=0) + 5.0])
        if start is None:
            start = pts[0] if len(pts) else [0.0, 0.0, 0.0]
        return World(cylinders=cyl, bounds=np.asarray(bounds, dtype=np.float64),
                     start=np.asarray(start, dtype=np.float64),
                     goal=None if goal is None else np.asarray(goal, dtype=np.float64),
                     name=info.get("name", ""), cylinder_base=base, boxes=box, ellipsoids=ell)

    def goal(self) -> np.ndarray | None:
        """The goal recorded with the obstacles (the episode's goal, else the world's), or None."""
        msgs = self.messages("/world/obstacles")
        if msgs:
            for entity in msgs[-1][1]["entities"]:
                if entity["id"] == "goal" and entity["spheres"]:
                    p = entity["spheres"][0]["pose"]["position"]
                    return np.array([p["x"], p["y"], p["z"]], dtype=np.float64)
        return None


def _solid_rows_metadata(text: Any, ncyl: int, nbox: int, nell: int):
    """(cylinders (K, 4), bases (K,), boxes (B, 7), ellipsoids (E, 6)) from the scene's "solids" metadata (the
    world-file rows as JSON), or None where it is missing, not such rows of finite numbers, or counts other solids
    than the primitives (a foreign or edited log: the primitives then)."""
    if not isinstance(text, str):
        return None
    try:
        data = jsontext.loads(text)
    except ValueError:
        return None
    if not isinstance(data, dict):
        return None

    def rows(key, widths, count):
        value = data.get(key, [])
        if not isinstance(value, list) or len(value) != count:
            return None
        for row in value:
            if not isinstance(row, list) or len(row) not in widths or not all(
                    not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) for v in row):
                return None
        return value

    cyl, box, ell = rows("cylinders", (4, 5), ncyl), rows("boxes", (7,), nbox), rows("ellipsoids", (6,), nell)
    if cyl is None or box is None or ell is None:
        return None
    base = np.array([row[4] if len(row) == 5 else 0.0 for row in cyl], dtype=np.float64)
    return (np.array([row[:4] for row in cyl], dtype=np.float64).reshape(-1, 4), base,
            np.array(box, dtype=np.float64).reshape(-1, 7), np.array(ell, dtype=np.float64).reshape(-1, 6))


# ------------------------------------------------------------------------------------------- decoding


def _proto_to_dict(msg: Any) -> Any:
    name = msg.DESCRIPTOR.full_name
    if name in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
        return int(msg.seconds) * 1_000_000_000 + int(msg.nanos)
    out: dict[str, Any] = {}
    for fd in msg.DESCRIPTOR.fields:
        value = getattr(msg, fd.name)
        if fd.type == FieldDescriptor.TYPE_MESSAGE:
            if fd.is_repeated:
                out[fd.name] = [_proto_to_dict(v) for v in value]
            else:
                out[fd.name] = _proto_to_dict(value) if msg.HasField(fd.name) else None
        elif fd.type == FieldDescriptor.TYPE_ENUM:
            names = fd.enum_type.values_by_number

            def enum_name(v: int) -> Any:
                return names[v].name if v in names else int(v)

            out[fd.name] = [enum_name(v) for v in value] if fd.is_repeated else enum_name(value)
        elif fd.is_repeated:
            out[fd.name] = list(value)
        else:
            out[fd.name] = value
    return out


_IMAGE_DTYPES = {"32FC1": "<f4", "16UC1": "<u2", "mono8": "u1", "8UC1": "u1", "64FC1": "<f8"}


def _decode_raw_image(d: dict) -> dict:
    dtype = _IMAGE_DTYPES.get(d.get("encoding", ""))
    if dtype is None:
        return d
    item = np.dtype(dtype).itemsize
    h, w, step = int(d["height"]), int(d["width"]), int(d["step"])
    buf = np.frombuffer(d["data"], dtype=np.uint8)
    if step < w * item or buf.size < h * step:
        return d  # malformed: keep the bytes
    rows = buf[: h * step].reshape(h, step)[:, : w * item]
    d = dict(d)
    d["data"] = np.ascontiguousarray(rows).view(dtype).reshape(h, w).astype(dtype.lstrip("<"), copy=False)
    return d


def _decode_array(rec: dict) -> np.ndarray:
    dtype = np.dtype(str(rec["dtype"]))
    if dtype.kind not in "biuf" or dtype.hasobject or dtype.subdtype is not None:
        raise ValueError(f"array dtype {rec['dtype']!r} is not a number type")
    raw = base64.b64decode(rec["b64"])
    arr = np.frombuffer(raw, dtype=dtype).reshape(rec["shape"])
    return arr.astype(arr.dtype.newbyteorder("="), copy=True)  # native byte order, writable


class _Decoder:
    def __init__(self) -> None:
        self._protobuf = DecoderFactory()
        self._cache: dict[int, Any] = {}

    def __call__(self, schema: Schema | None, channel: Channel, message: Message) -> Any:
        enc = channel.message_encoding
        value = self._decode(schema, channel, message)
        check = _SHAPES.get(channel.topic)
        if check is not None:
            check(value)
        return value

    def _decode(self, schema: Schema | None, channel: Channel, message: Message) -> Any:
        enc = channel.message_encoding
        if enc == "json":
            obj = jsontext.loads(message.data)
            if channel.topic == "/policy/tick" and isinstance(obj, dict):
                for key, out in (("depth", "depth_u8"), ("state", "state"), ("action", "action")):
                    if isinstance(obj.get(key), dict) and "b64" in obj[key]:
                        obj[out] = _decode_array(obj[key])
            return obj
        if enc == "protobuf" and schema is not None:
            decode = self._cache.get(schema.id)
            if decode is None:
                decode = self._cache[schema.id] = self._protobuf.decoder_for(enc, schema)
            if decode is None:
                return message.data
            d = _proto_to_dict(decode(message.data))
            if schema.name == "foxglove.RawImage":
                d = _decode_raw_image(d)
            return d
        return message.data  # unknown encoding: the raw bytes


# The topics FlightLog's accessors (and so the replay and evaluation metrics) interpret, and what each of their
# messages must hold: a file can name any schema and encoding for any topic, so a message that is not shaped like
# the writer's fails its chunk as undecodable (listed in FlightLog.corrupt) instead of a KeyError in a metric.

def _at(value: Any, path: str) -> Any:
    for part in path.split("."):
        if not isinstance(value, dict) or part not in value:
            raise ValueError(f"it has no {path}")
        value = value[part]
    return value


def _numbers(value: Any, *paths: str) -> None:
    for path in paths:
        v = _at(value, path)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"its {path} is {type(v).__name__}, not a number")


def _object(value: Any) -> None:
    if not isinstance(value, dict):
        raise ValueError(f"it is a {type(value).__name__}, not an object")


def _list_of_objects(value: Any, path: str) -> list:
    items = _at(value, path)
    if not isinstance(items, list) or not all(isinstance(item, dict) for item in items):
        raise ValueError(f"its {path} is not a list of objects")
    return items


def _pose_shape(value: Any) -> None:
    _numbers(value, "pose.position.x", "pose.position.y", "pose.position.z", "pose.orientation.x",
             "pose.orientation.y", "pose.orientation.z", "pose.orientation.w")
    stamp = value.get("timestamp")
    if stamp is not None and not (isinstance(stamp, int) and 0 <= stamp < _INT64_LIMIT):
        raise ValueError(f"its timestamp {stamp!r} is not a time in ns")


def _tick_shape(value: Any) -> None:
    _object(value)
    for key in ("depth_u8", "state", "action"):
        if not isinstance(value.get(key), np.ndarray):
            raise ValueError(f"it has no {key} array")
    if not isinstance(value.get("extra", {}), dict):
        raise ValueError("its extra is not an object")


def _scene_shape(value: Any) -> None:
    for entity in _list_of_objects(value, "entities"):
        if entity.get("id") == "obstacles":
            for kv in _list_of_objects(entity, "metadata"):
                if not (isinstance(kv.get("key"), str) and isinstance(kv.get("value"), str)):
                    raise ValueError("its obstacles metadata is not key/value strings")
            for c in _list_of_objects(entity, "cylinders"):
                _numbers(c, "pose.position.x", "pose.position.y", "size.x", "size.z")  # z: only a raised one's
            for c in _list_of_objects(entity, "cubes") if "cubes" in entity else []:
                _numbers(c, "pose.position.x", "pose.position.y", "pose.position.z", "pose.orientation.z",
                         "pose.orientation.w", "size.x", "size.y", "size.z")
            for c in _list_of_objects(entity, "spheres") if "spheres" in entity else []:
                _numbers(c, "pose.position.x", "pose.position.y", "pose.position.z", "size.x", "size.y", "size.z")
        elif entity.get("id") == "goal":
            for sphere in _list_of_objects(entity, "spheres"):
                _numbers(sphere, "pose.position.x", "pose.position.y", "pose.position.z")


def _image_shape(value: Any) -> None:
    _at(value, "data")


_SHAPES = {"/pose": _pose_shape, "/policy/tick": _tick_shape, "/events": _object, "/mavlink/setpoint": _object,
           "/world/obstacles": _scene_shape, "/camera/depth": _image_shape}
_INT64_LIMIT = 2**63  # times are numpy int64 ns downstream


# -------------------------------------------------------------------------------------------- reading

_KNOWN_OPCODES = {int(op) for op in Opcode}
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4  # start time, end time, uncompressed size, CRC, compression name length
_FOOTER_RECORD = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_COMPRESSIONS = ("", "zstd", "lz4")


class _Damaged(McapError):
    """A record is present in full but cannot be read (bad CRC, bad compression, bad fields)."""


def _exc_text(exc: BaseException) -> str:
    if isinstance(exc, _Damaged):
        return str(exc)
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _opcode_name(op: int) -> str:
    try:
        return Opcode(op).name.lower()
    except ValueError:
        return f"opcode 0x{op:02x}"


MAX_CHUNK_BYTES = 256 * 1024 * 1024
"""The largest chunk read (uncompressed; the writer's are ~256 KiB, one depth frame more at most): a chunk claiming
more is damaged or hostile (a small zstd frame can expand to gigabytes), and no decompression ever produces more
than the chunk's own stated size."""


def decompress_chunk(chunk: Chunk) -> bytes:
    """A chunk's data, decompressed to at most one byte more than its stated size (so a longer output is seen as
    a mismatch without ever being held whole): the caller compares the length with `chunk.uncompressed_size`. A
    stated size over MAX_CHUNK_BYTES or an unknown compression raises an McapError before anything is decompressed;
    bad compressed data raises zstandard's or lz4's own error. Every reader of a user-given MCAP file goes through
    this (read_flight_log, and dprl-replay --serve's load_recording), never through mcap's own decompression."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise _Damaged(f"it claims {size} bytes uncompressed, more than a flight log's chunk holds "
                       f"({MAX_CHUNK_BYTES})")
    if chunk.compression == "zstd":
        import zstandard

        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)) as reader:
            return reader.read(size + 1)
    if chunk.compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    if chunk.compression == "":
        return chunk.data
    raise _Damaged(f"unknown compression {chunk.compression!r}")


_decompress = decompress_chunk  # its name before it was shared


def _chunk_records(chunk: Chunk) -> list[Any]:
    """The Schema, Channel and Message records of a chunk, its CRC checked (when it has one) and its size too."""
    data = decompress_chunk(chunk)
    length = len(data)
    if length != chunk.uncompressed_size:
        raise _Damaged(f"decompressed to {length if length <= chunk.uncompressed_size else 'more than'} bytes, "
                       f"the chunk says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Damaged(f"CRC mismatch: the chunk says {chunk.uncompressed_crc:#010x}, its data has "
                       f"{zlib.crc32(data):#010x}")
    stream = ReadDataStream(io.BytesIO(data))
    records: list[Any] = []
    while stream.count < length:
        if length - stream.count < 9:
            raise _Damaged("a record header cut short inside the chunk")
        opcode, rec_len = stream.read1(), stream.read8()
        begin = stream.count
        if begin + rec_len > length:
            raise _Damaged(f"a {_opcode_name(opcode)} record runs past the end of the chunk")
        if opcode == Opcode.MESSAGE:
            if rec_len < 22:
                raise _Damaged(f"a message record of {rec_len} bytes")
            records.append(Message.read(stream, rec_len))
        elif opcode == Opcode.SCHEMA:
            records.append(Schema.read(stream))
        elif opcode == Opcode.CHANNEL:
            records.append(Channel.read(stream))
        else:
            stream.read(rec_len)
        if stream.count != begin + rec_len:
            raise _Damaged(f"a {_opcode_name(opcode)} record's fields disagree with its length")
    return records


def _parse_chunk(buf: Any, pos: int, end: int) -> Chunk:
    """The chunk record at buf[pos:end] (end: after its data), its fields checked against its length."""
    body = buf[pos + 9:end]
    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    used = _CHUNK_FIXED + len(chunk.compression.encode("utf-8")) + 8 + len(chunk.data)
    if used != len(body):
        raise _Damaged(f"its fields take {used} bytes, its record {len(body)}")
    return chunk


def _chunk_at_index(buf: Any, index: ChunkIndex) -> tuple[list[Any], str | None]:
    """Read the chunk a ChunkIndex points to. The index (in the summary) is trusted for the chunk's extent, name of
    compression and sizes, so damage to the chunk's own header costs nothing when its data passes the CRC check.
    Returns (records, a note on a damaged header or None); raises on damaged data."""
    pos, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
    body = buf[pos + 9:end]
    if len(body) < _CHUNK_FIXED + 8 + index.compressed_size:
        raise _Damaged(f"the index gives it {index.chunk_length} bytes, too few for its data")
    opcode, rec_len = buf[pos], struct.unpack_from("<Q", buf, pos + 1)[0]
    t0, t1, usize, crc, clen = struct.unpack_from("<QQQII", body, 0)
    data_len = struct.unpack_from("<Q", body, _CHUNK_FIXED + clen)[0] if _CHUNK_FIXED + clen + 8 <= len(body) else -1
    name = bytes(body[_CHUNK_FIXED:_CHUNK_FIXED + clen]) if clen <= 16 else b"?"
    header_ok = (opcode == Opcode.CHUNK and rec_len == len(body) and (t0, t1, usize) == (
        index.message_start_time, index.message_end_time, index.uncompressed_size)
        and name == index.compression.encode("utf-8") and data_len == index.compressed_size)
    chunk = Chunk(compression=index.compression, data=bytes(body[len(body) - index.compressed_size:]),
                  message_start_time=index.message_start_time, message_end_time=index.message_end_time,
                  uncompressed_crc=crc, uncompressed_size=index.uncompressed_size)
    if not header_ok and crc == 0:
        raise _Damaged("its header is damaged and it has no CRC to check its data by")
    records = _chunk_records(chunk)
    return records, None if header_ok else "its header is damaged, its data passed the CRC check and was kept"


def _next_chunk(buf: Any, start: int) -> int | None:
    """The offset of the next plausible chunk record at or after `start` (its lengths agree with each other and
    with the file), or None: how a sequential read finds its feet again after a record it cannot step over."""
    size = len(buf)
    pos = start
    while True:
        pos = buf.find(b"\x06", pos)
        if pos < 0 or pos + 9 + _CHUNK_FIXED + 8 > size:
            return None
        rec_len = struct.unpack_from("<Q", buf, pos + 1)[0]
        clen = struct.unpack_from("<I", buf, pos + 9 + _CHUNK_FIXED - 4)[0]
        if clen <= 4 and pos + 9 + rec_len <= size and pos + 9 + _CHUNK_FIXED + clen + 8 <= size:
            name = bytes(buf[pos + 9 + _CHUNK_FIXED:pos + 9 + _CHUNK_FIXED + clen])
            data_len = struct.unpack_from("<Q", buf, pos + 9 + _CHUNK_FIXED + clen)[0]
            if name.decode("latin-1") in _COMPRESSIONS and rec_len == _CHUNK_FIXED + clen + 8 + data_len:
                return pos
        pos += 1


class _Collector:
    """Schemas, channels and decoded messages, gathered chunk by chunk."""

    def __init__(self, log: FlightLog, decode: _Decoder) -> None:
        self.log = log
        self.decode = decode
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.items: list[tuple[int, str, Any]] = []  # (log_time, topic, decoded), in file order

    def define(self, record: Any) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record

    def add(self, records: list[Any]) -> None:
        """Add one chunk's records, all or none: a message that cannot be decoded fails the whole chunk."""
        for record in records:
            self.define(record)
        out = []
        for record in records:
            if isinstance(record, Message):
                channel = self.channels.get(record.channel_id)
                if channel is None:
                    raise _Damaged(f"a message on unknown channel {record.channel_id}")
                schema = self.schemas.get(channel.schema_id)
                if record.log_time >= _INT64_LIMIT:
                    raise _Damaged(f"a {channel.topic} message's log time {record.log_time} is past any flight's")
                try:
                    value = self.decode(schema, channel, record)
                except Exception as exc:  # noqa: BLE001 - JSON, protobuf, base64, numpy: each fails its own way
                    raise _Damaged(f"a {channel.topic} message cannot be decoded ({_exc_text(exc)})") from None
                out.append((record.log_time, channel.topic, value))
        self.items.extend(out)

    def finish(self) -> None:
        for ch in self.channels.values():
            sch = self.schemas.get(ch.schema_id)
            self.log.schemas[ch.topic] = sch.name if sch is not None else ""
        self.items.sort(key=lambda item: item[0])  # stable: equal times keep the file order
        for t, topic, value in self.items:
            self.log.topics.setdefault(topic, []).append((t, value))


def _summary(buf: Any) -> tuple[int, list[Any]] | None:
    """(summary_start, its records) of a file that ends in a footer whose summary CRC holds, None when the file has
    no summary; raises when the footer or summary is damaged."""
    size = len(buf)
    foot = size - len(_MAGIC) - _FOOTER_RECORD
    opcode, rec_len = buf[foot], struct.unpack_from("<Q", buf, foot + 1)[0]
    if opcode != Opcode.FOOTER or rec_len != _FOOTER_RECORD - 9:
        raise _Damaged(f"no footer record before the closing magic (found {_opcode_name(opcode)})")
    summary_start, _, summary_crc = struct.unpack_from("<QQI", buf, foot + 9)
    if summary_start == 0:
        return None
    if not len(_MAGIC) < summary_start <= foot:
        raise _Damaged(f"the footer's summary offset {summary_start} is outside the file")
    if summary_crc != 0 and zlib.crc32(buf[summary_start:size - len(_MAGIC) - 4]) != summary_crc:
        raise _Damaged("the summary section fails its CRC check")
    stream = ReadDataStream(io.BytesIO(buf[summary_start:foot]))
    records: list[Any] = []
    length = foot - summary_start
    while stream.count < length:
        opcode, rec_len = stream.read1(), stream.read8()
        reader = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.CHUNK_INDEX: ChunkIndex,
                  Opcode.METADATA_INDEX: MetadataIndex, Opcode.STATISTICS: Statistics}.get(opcode)
        if reader is None:
            stream.read(rec_len)
        else:
            records.append(reader.read(stream))
    return summary_start, records


def _read_indexed(buf: Any, log: FlightLog, col: _Collector) -> bool:
    """Read a complete file chunk by chunk through its summary's chunk indexes; False when it has none (the caller
    then reads it sequentially). A chunk that cannot be read is skipped and listed in log.corrupt."""
    found = _summary(buf)
    if found is None:
        return False
    _, records = found
    indexes = sorted((r for r in records if isinstance(r, ChunkIndex)), key=lambda r: r.chunk_start_offset)
    if not indexes:
        return False
    for r in records:
        col.define(r)
    size = len(buf)
    log.chunks = len(indexes)
    for k, index in enumerate(indexes):
        pos, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        where = f"chunk {k + 1} of {len(indexes)} (bytes {pos}-{end})"
        try:
            if not len(_MAGIC) <= pos < end <= size:
                raise _Damaged(f"its index points outside the file ({size} bytes)")
            chunk_records, note = _chunk_at_index(buf, index)
            col.add(chunk_records)
        except Exception as exc:  # noqa: BLE001 - CRC, zstd/lz4, struct, EOF, decoding: any is a bad chunk
            log.chunks_skipped += 1
            log.corrupt.append((pos, f"{where}: {_exc_text(exc)}"))
            continue
        if note:
            log.corrupt.append((pos, f"{where}: {note}"))
    for r in records:
        if isinstance(r, MetadataIndex):
            try:
                if buf[r.offset] != Opcode.METADATA or r.offset + r.length > size:
                    raise _Damaged("no metadata record where its index points")
                record = Metadata.read(ReadDataStream(io.BytesIO(buf[r.offset + 9:r.offset + r.length])))
                log.metadata[record.name] = dict(record.metadata)
            except Exception as exc:  # noqa: BLE001
                log.corrupt.append((r.offset, f"metadata record {r.name!r}: {_exc_text(exc)}"))
    log.bytes_read = size
    log.complete = True
    return True


def _read_sequential(buf: Any, log: FlightLog, col: _Collector) -> int | None:
    """Read record by record from the start: for a file without footer (killed writer) or with a damaged summary.
    Stops at the first record that runs past the end of the file (truncation: log.truncation); a record present in
    full but unreadable is listed in log.corrupt and stepped over (by its length, or to the next chunk found).
    Returns the end of the DataEnd record (all the data section was read), or None."""
    size = len(buf)
    pos = len(_MAGIC)
    footer = False
    data_end = None
    while pos < size and not footer:
        if size - pos < 9:
            log.truncation = f"a record header cut short at byte {pos}"
            break
        opcode, length = buf[pos], struct.unpack_from("<Q", buf, pos + 1)[0]
        end = pos + 9 + length
        if opcode not in _KNOWN_OPCODES or end > size:
            nxt = _next_chunk(buf, pos + 1)
            if opcode in _KNOWN_OPCODES and nxt is None:
                log.truncation = (f"{_opcode_name(opcode)} record at byte {pos} cut short "
                                  f"({size - pos} of {end - pos} bytes)")
                break
            what = (f"unreadable record header ({_opcode_name(opcode)}, length {length})"
                    if opcode not in _KNOWN_OPCODES else
                    f"a {_opcode_name(opcode)} record claims {length} bytes, more than the file holds")
            if nxt is None:
                log.corrupt.append((pos, f"{what}; no readable record after it"))
                log.truncation = f"nothing readable after byte {pos}"
                break
            log.corrupt.append((pos, f"{what}; {nxt - pos} bytes skipped to the next chunk at byte {nxt}"))
            log.bytes_skipped += nxt - pos
            pos = nxt
            continue
        try:
            if opcode == Opcode.CHUNK:
                log.chunks += 1
                col.add(_chunk_records(_parse_chunk(buf, pos, end)))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                col.define((Schema if opcode == Opcode.SCHEMA else Channel).read(
                    ReadDataStream(io.BytesIO(buf[pos + 9:end]))))
            elif opcode == Opcode.MESSAGE:
                col.add([Message.read(ReadDataStream(io.BytesIO(buf[pos + 9:end])), length)])
            elif opcode == Opcode.METADATA:
                record = Metadata.read(ReadDataStream(io.BytesIO(buf[pos + 9:end])))
                log.metadata[record.name] = dict(record.metadata)
            elif opcode == Opcode.DATA_END:
                data_end = end
            elif opcode == Opcode.FOOTER:
                footer = True
        except Exception as exc:  # noqa: BLE001 - CRC, zstd/lz4, struct, EOF, decoding: any is a bad record
            if opcode == Opcode.CHUNK:
                log.chunks_skipped += 1
            log.corrupt.append((pos, f"{_opcode_name(opcode)} record (bytes {pos}-{end}): {_exc_text(exc)}"))
        log.bytes_read = end
        pos = end
    if not footer and log.truncation is None:
        log.truncation = f"no footer: the file ends at byte {size}"
    log.complete = footer and log.truncation is None
    return data_end


def read_flight_log(path: str | os.PathLike) -> FlightLog:
    """Read `path` (complete, truncated or with damaged chunks). FileNotFoundError if missing; FlightLogError if not
    an MCAP file."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such flight log") from None
    except IsADirectoryError:
        raise FlightLogError(f"{path}: is a directory, not an MCAP flight log") from None
    except OSError as exc:
        raise FlightLogError(f"{path}: cannot read ({exc})") from None
    with f:
        head = f.read(len(_MAGIC))
        if head != _MAGIC:
            raise FlightLogError(f"{path}: not an MCAP file (bad magic {head[:8]!r})")
        try:
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError) as exc:
            raise FlightLogError(f"{path}: cannot read ({exc})") from None
        with buf:
            return _read(path, buf)


def _read(path: Path, buf: Any) -> FlightLog:
    size = len(buf)
    summary_problem = None
    if size >= 2 * len(_MAGIC) + _FOOTER_RECORD and buf[size - len(_MAGIC):] == _MAGIC:
        log = FlightLog(path=path)
        col = _Collector(log, _Decoder())
        try:
            if _read_indexed(buf, log, col):
                col.finish()
                return log
        except Exception as exc:  # noqa: BLE001 - a footer-shaped tail that is not one, a damaged summary
            summary_problem = _exc_text(exc)
    log = FlightLog(path=path)
    col = _Collector(log, _Decoder())
    data_end = _read_sequential(buf, log, col)
    col.finish()
    if summary_problem is not None and data_end is not None:
        # the footer is where it belongs and the whole data section was read: only the summary (indexes) is damaged
        log.corrupt = [c for c in log.corrupt if c[0] < data_end] + [
            (data_end, f"summary section: {summary_problem}; the data was read record by record instead")]
        log.complete, log.truncation, log.bytes_read = True, None, size
    if log.truncation is not None and not log.topics and not log.metadata and log.bytes_read <= len(_MAGIC):
        raise FlightLogError(f"{path}: not a readable MCAP file ({log.truncation})")
    return log

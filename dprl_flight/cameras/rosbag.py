"""ROS recordings as a depth source: `--depth rosbag:PATH[:TOPIC]`, read with the `rosbags` library (no ROS needed).

PATH: a ROS 2 bag (its directory with metadata.yaml, or its storage file: sqlite3 `.db3` or `.mcap`) or a ROS 1
`.bag` file. TOPIC: a sensor_msgs/Image topic of depth; without it, the bag's one Image topic whose first message
has a depth encoding (REP 118: `16UC1` or `mono16` millimetres, `32FC1` metres; several: refused, listing them).
The intrinsics come from the sensor_msgs/CameraInfo beside the image topic (`<ns>/camera_info` next to
`<ns>/image_rect_raw`, as the ROS camera drivers publish them), else the bag's only CameraInfo topic; its first
message is the camera: K = [fx 0 cx; 0 fy cy; 0 0 1] (OpenCV convention, as `Intrinsics`). Only undistorted depth
can be reprojected: a CameraInfo with a non-zero D (the raw image of a lens with distortion) is refused, as are
binning and a region of interest smaller than the image.

Each frame's capture stamp is its header stamp (the bag's receive time where the header has none, sec = nanosec
= 0); frames pass NewestCapture by it, so a frame stamped before the one held is refused ("out of order", counted
with the other rejects in `stats_line()`), and a repeat of the held stamp received later too ("repeated stamp").
A frame whose encoding, size or byte count disagrees with the stream is refused and counted ("bad encoding",
"wrong size", "wrong length", "undecodable"). Big-endian images (is_bigendian) are read as such.

Pacing (`pace`):
- "recorded": the frames at their recorded intervals on the bridge's clock. The recording starts at the first
  `latest()` call: a frame's capture time is that call's clock + (its stamp - the first frame's stamp), and it is
  delivered once the clock has reached it (of several due at one call, the newest; the others are superseded, as a
  camera's frames between two policy ticks are).
- "fast": one new frame per `latest()` call, stamped now (an offline run as fast as the bridge asks).
At the end of the recording `latest()` keeps returning the last frame it delivered, with its stamp: it goes stale,
and the bridge's safety layer brakes (as for a replayed flight log, whose source gives nothing new).

With `cam` (the policy contract's CameraConfig) frames are reprojected into it (`Reprojector`; a camera that cannot
cover it is refused at construction with CameraMismatch) and delivered in the flight log's depth convention at
cam.max_range (`conventional_depth`: no data, 0 or NaN, and beyond the range are max_range, counted in
no_data_pixels); with `cam=None` they come at the camera's own size (max_range: the default CameraConfig's).
`last_raw` holds the metres of the last delivered frame as recorded (camera size, no reprojection, no range clip;
0 = no data, whether the camera wrote 0, NaN or inf: the RealSense sources' convention, for `dprl-camera`).

Every refusal to open is a `RosbagError` (a ValueError) with a one-line message naming the file and topic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics, Reprojector
from dprl_flight.config import CameraConfig
from dprl_flight.fly.clock import Clock, SystemClock
from dprl_flight.fly.depth import DepthFrame, NewestCapture, conventional_depth, count_reject, rejects_line

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/Image")
INFO_TYPES = ("sensor_msgs/msg/CameraInfo", "sensor_msgs/CameraInfo")
# encoding -> (dtype, units per metre): millimetres divided as the flight log's replay does (fly.depth)
DEPTH_ENCODINGS = {"16UC1": ("<u2", 1000.0), "mono16": ("<u2", 1000.0), "32FC1": ("<f4", 1.0)}
PACES = ("recorded", "fast")


class RosbagError(ValueError):
    """A bag that cannot be a depth source (not a bag, no or several depth topics, no intrinsics...)."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _field(msg, name: str):
    """A message field by its ROS 2 name, or its ROS 1 spelling (CameraInfo's D, K in capitals)."""
    if hasattr(msg, name):
        return getattr(msg, name)
    return getattr(msg, name.upper())


def _stamp_ns(msg, recv_ns: int) -> int:
    """The header stamp (capture), ns; the receive time where the header carries none."""
    stamp = msg.header.stamp
    sec = getattr(stamp, "sec", None)
    nsec = getattr(stamp, "nanosec", None)
    if sec is None:  # ROS 1 time as secs / nsecs
        sec, nsec = getattr(stamp, "secs", 0), getattr(stamp, "nsecs", 0)
    t = int(sec) * 1_000_000_000 + int(nsec)
    return t if t > 0 else int(recv_ns)


class RosbagDepth:
    """Depth frames of a ROS bag's image topic, through the flight bridge's depth-source interface (module doc)."""

    def __init__(self, path: Path, topic: str | None = None, cam: CameraConfig | None = None, *,
                 clock: Clock | None = None, pace: str = "recorded"):
        if pace not in PACES:
            raise RosbagError(f"rosbag {path}: pace {pace!r} is not one of {', '.join(PACES)}")
        self.path = Path(path)
        self.cam, self.pace = cam, pace
        self.clock = clock or SystemClock()
        self.max_range = cam.max_range if cam is not None else CameraConfig.max_range
        self.reader = self._open(self.path)
        try:
            self._setup(topic)
        except BaseException:
            self.close()
            raise
        self.newest = NewestCapture()  # by the recorded (stamp, receive time), in seconds
        self.rejected: dict[str, int] = {}  # reason -> frames
        self.frame: DepthFrame | None = None  # the one delivered last
        self.last_raw: np.ndarray | None = None
        self.delivered = 0
        self.superseded = 0  # due at the same call as a newer one ("recorded"): never delivered, not a reject
        self._t0: float | None = None  # the clock at the first latest() call ("recorded")

    # ------------------------------------------------------------------------------------------------ opening

    @staticmethod
    def _open(path: Path):
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise RosbagError(f"rosbag {path}: reading ROS bags needs the rosbags library (pip install rosbags)") \
                from None
        if not path.exists():
            raise RosbagError(f"rosbag {path}: no such file or directory")
        if path.is_dir() and not (path / "metadata.yaml").is_file():
            raise RosbagError(f"rosbag {path}: not a ROS 2 bag (a directory without metadata.yaml)")
        if path.is_file() and path.suffix not in (".db3", ".mcap", ".bag"):
            raise RosbagError(f"rosbag {path}: not a ROS bag (expected a ROS 2 bag directory, a .db3 or .mcap "
                              f"file, or a ROS 1 .bag)")
        # a bag recorded without message definitions (rosbag2's sqlite3 before Iron) is read with Humble's
        # sensor_msgs, which Image and CameraInfo have kept since ROS 2's first release
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        try:
            reader.open()
        except Exception as exc:  # a corrupt or foreign file: sqlite, YAML, MCAP or bag-format errors alike
            raise RosbagError(f"rosbag {path}: not a readable ROS bag ({_one_line(exc)})") from None
        return reader

    def _first(self, topic: str):
        """The first message of `topic`: (receive time ns, decoded message), or None (none, or undecodable)."""
        conns = [c for c in self.reader.connections if c.topic == topic]
        try:
            for con, t, raw in self.reader.messages(connections=conns):
                return t, self.reader.deserialize(raw, con.msgtype)
        except Exception:
            return None
        return None

    def _setup(self, topic: str | None) -> None:
        where = f"rosbag {self.path}"
        types = {name: info.msgtype for name, info in self.reader.topics.items()}
        image_topics = sorted(n for n, t in types.items() if t in IMAGE_TYPES)
        firsts = {n: self._first(n) for n in image_topics}
        encodings = {n: (f[1].encoding if f is not None else "no messages") for n, f in firsts.items()}
        listing = ", ".join(f"{n} ({encodings[n]})" for n in image_topics) or "none"
        depth_topics = [n for n in image_topics if encodings[n] in DEPTH_ENCODINGS]
        if topic is not None:
            if topic not in types:
                raise RosbagError(f"{where}: no topic {topic!r} (its sensor_msgs/Image topics: {listing})")
            if topic not in image_topics:
                raise RosbagError(f"{where}: topic {topic} is {types[topic]}, not sensor_msgs/Image (its image "
                                  f"topics: {listing})")
            if encodings[topic] not in DEPTH_ENCODINGS:
                raise RosbagError(f"{where}: topic {topic}: encoding {encodings[topic]!r} is not depth (expected "
                                  f"16UC1 or mono16 millimetres, or 32FC1 metres)")
        elif len(depth_topics) == 1:
            topic = depth_topics[0]
        elif not depth_topics:
            raise RosbagError(f"{where}: no sensor_msgs/Image topic of depth (16UC1, mono16 or 32FC1); its image "
                              f"topics: {listing}")
        else:
            raise RosbagError(f"{where}: several depth image topics ({', '.join(depth_topics)}): name one, "
                              f"rosbag:{self.path}:TOPIC")
        self.topic, self.encoding = topic, encodings[topic]
        where = f"{where}: {topic}"

        info_topics = sorted(n for n, t in types.items() if t in INFO_TYPES)
        beside = topic.rsplit("/", 1)[0] + "/camera_info"
        if beside in info_topics:
            self.info_topic = beside
        elif len(info_topics) == 1:
            self.info_topic = info_topics[0]
        elif not info_topics:
            raise RosbagError(f"{where}: the bag has no sensor_msgs/CameraInfo topic (the camera's intrinsics are "
                              f"required)")
        else:
            raise RosbagError(f"{where}: no {beside} beside it, and several CameraInfo topics "
                              f"({', '.join(info_topics)}): which one is this camera's is unclear")
        first_info = self._first(self.info_topic)
        if first_info is None:
            raise RosbagError(f"{where}: {self.info_topic} has no readable CameraInfo message")
        self.intrinsics = self._intrinsics(first_info[1], f"rosbag {self.path}: {self.info_topic}")

        recv_ns, img = firsts[topic]
        if (img.width, img.height) != (self.intrinsics.width, self.intrinsics.height):
            raise RosbagError(f"{where}: its images are {img.width}x{img.height} px, its CameraInfo "
                              f"({self.info_topic}) says {self.intrinsics.width}x{self.intrinsics.height}")
        self.first_stamp_ns = _stamp_ns(img, recv_ns)
        self.frame_count = self.reader.topics[topic].msgcount
        if self.cam is not None:
            try:
                self.reproject = Reprojector(self.intrinsics, self.cam)
            except CameraMismatch as exc:
                raise CameraMismatch(f"{where}: {exc}") from None
        else:
            self.reproject = None
        conns = [c for c in self.reader.connections if c.topic == topic]
        self._messages = self.reader.messages(connections=conns)
        self._pending = None  # the next message, read ahead: (stamp ns, receive ns, decoded or None)
        self._advance()

    @staticmethod
    def _intrinsics(info, where: str) -> Intrinsics:
        d = np.asarray(_field(info, "d"), dtype=float).ravel()
        k = np.asarray(_field(info, "k"), dtype=float).ravel()
        model = info.distortion_model or "pinhole"
        if d.size and (not np.all(np.isfinite(d)) or np.any(d != 0)):
            raise RosbagError(f"{where}: distortion {model} D = {np.round(d, 6).tolist()} is not zero: only "
                              f"rectified (undistorted) depth can be reprojected (record image_rect_raw)")
        if k.size != 9:
            raise RosbagError(f"{where}: K has {k.size} values, not 9")
        if info.binning_x > 1 or info.binning_y > 1:
            raise RosbagError(f"{where}: binning {info.binning_x}x{info.binning_y} is not supported")
        roi = info.roi
        if roi.width and roi.height and (roi.x_offset, roi.y_offset, roi.width, roi.height) != (
                0, 0, info.width, info.height):
            raise RosbagError(f"{where}: a region of interest ({roi.width}x{roi.height} at {roi.x_offset}, "
                              f"{roi.y_offset}) is not supported")
        try:
            return Intrinsics(int(info.width), int(info.height), float(k[0]), float(k[4]), float(k[2]),
                              float(k[5]), model=model)
        except CameraMismatch as exc:
            raise RosbagError(f"{where}: {exc}") from None

    # ------------------------------------------------------------------------------------------------ frames

    def _advance(self) -> None:
        """Read the next message of the topic into _pending (None at the end of the recording)."""
        try:
            con, recv_ns, raw = next(self._messages)
        except StopIteration:
            self._pending = None
            return
        try:
            msg = self.reader.deserialize(raw, con.msgtype)
        except Exception:
            self._pending = (None, recv_ns, None)  # undecodable: refused when its turn comes
            return
        self._pending = (_stamp_ns(msg, recv_ns), recv_ns, msg)

    def _problem(self, msg) -> str | None:
        """Why an image cannot be this stream's frame (a reject reason), or None."""
        if msg.encoding not in DEPTH_ENCODINGS:
            return "bad encoding"
        w, h = self.intrinsics.width, self.intrinsics.height
        if (msg.width, msg.height) != (w, h):
            return "wrong size"
        row = w * np.dtype(DEPTH_ENCODINGS[msg.encoding][0]).itemsize
        if msg.step < row or len(msg.data) != msg.step * h:
            return "wrong length"
        return None

    def _metres(self, msg) -> np.ndarray:
        """The image (checked by _problem) in metres: float32, camera size, no data (0, NaN) as recorded."""
        code, units = DEPTH_ENCODINGS[msg.encoding]
        dtype = np.dtype(code).newbyteorder(">" if msg.is_bigendian else "<")
        w, h = self.intrinsics.width, self.intrinsics.height
        data = np.frombuffer(msg.data, dtype=np.uint8).reshape(h, msg.step)[:, :w * dtype.itemsize]
        metres = np.ascontiguousarray(data).view(dtype).reshape(h, w).astype(np.float32)
        if units != 1.0:
            metres /= np.float32(units)
        return metres

    def _take(self):
        """The pending message through the checks and NewestCapture: (its stamp ns, message) or None (refused,
        counted); reads the next one ahead."""
        stamp_ns, recv_ns, msg = self._pending
        self._advance()
        if msg is None:
            count_reject(self.rejected, "undecodable")
            return None
        reason = self._problem(msg) or self.newest.offer(DepthFrame(stamp_ns / 1e9, None,
                                                                    t_arrival=recv_ns / 1e9))
        if reason is not None:
            count_reject(self.rejected, reason)
            return None
        return stamp_ns, msg

    def _deliver(self, t: float, msg) -> None:
        raw = self._metres(msg)
        depth = self.reproject(raw) if self.reproject is not None else raw
        depth, no_data = conventional_depth(depth, self.max_range)
        self.last_raw = np.where(np.isfinite(raw) & (raw > 0), raw, np.float32(0.0))  # 0 = no data, as RealSense
        self.frame = DepthFrame(t, depth, no_data_pixels=no_data)
        self.delivered += 1

    def latest(self, pose=None, attitude=None) -> DepthFrame | None:
        """The newest frame due (module doc, "pacing"); the last one delivered once the recording has ended."""
        now = self.clock.monotonic()
        if self.pace == "fast":
            while self._pending is not None:
                taken = self._take()
                if taken is not None:
                    self._deliver(now, taken[1])
                    break
            return self.frame
        if self._t0 is None:
            self._t0 = now
        due = None
        while self._pending is not None:
            stamp_ns = self._pending[0]
            if stamp_ns is not None and self._capture_time(stamp_ns) > now:
                break
            taken = self._take()
            if taken is not None:
                if due is not None:
                    self.superseded += 1
                due = taken
        if due is not None:
            self._deliver(self._capture_time(due[0]), due[1])
        return self.frame

    def _capture_time(self, stamp_ns: int) -> float:
        return self._t0 + (stamp_ns - self.first_stamp_ns) / 1e9

    @property
    def finished(self) -> bool:
        """Every frame of the recording has been read."""
        return self._pending is None

    def warm_up(self) -> None:
        pass

    def stats_line(self) -> str:
        return rejects_line(self.rejected, "frame")

    def describe(self) -> str:
        return (f"rosbag {self.path}: {self.topic} ({self.encoding}, {self.frame_count} frames), intrinsics from "
                f"{self.info_topic}: {self.intrinsics.describe()}")

    def close(self) -> None:
        reader, self.reader = getattr(self, "reader", None), None
        if reader is not None:
            try:
                reader.close()
            except Exception:
                pass


"""ROS bags for the rosbag depth source's tests, written with rosbags' own writers and serializers (ROS 2: sqlite3
or mcap storage; ROS 1 .bag), of depth frames the project's camera model renders (dprl_flight.sim.camera)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dprl_flight.cameras.reproject import Intrinsics
from dprl_flight.config import CAMERA_PRESETS, CameraConfig
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.world import World

WORLD = World(name="poles", cylinders=np.array([[6.0, 1.0, 0.4, 8.0], [9.0, -2.5, 1.0, 3.0], [7.0, 3.0, 2.0, 12.0]]),
              bounds=(-50.0, 50.0, -50.0, 50.0), start=(0.0, 0.0, 2.0))
POSES = [(0.0, 0.0, 2.0, 0.1), (1.0, 0.3, 2.2, -0.15), (2.0, -0.2, 1.8, 0.05)]

# the policy's contract: a D435-like camera narrowed to 80 deg, small; the recording's camera: the D435's 87 deg at
# half its 848x480 resolution
CONTRACT = dataclasses.replace(CAMERA_PRESETS["realsense_d435"], width=64, height=36, hfov_deg=80.0,
                               capture_width=848, capture_height=477)
SENSOR = dataclasses.replace(CONTRACT, hfov_deg=87.0, width=424, height=240, capture_width=424, capture_height=240)
SENSOR_K = Intrinsics.of_contract(SENSOR)

IMAGE_TOPIC = "/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/depth/camera_info"
T0_NS = 1_700_000_000_000_000_000  # an epoch-sized first stamp, as a real recording has


def sensor_render(pose, cam: CameraConfig = SENSOR) -> np.ndarray:
    return render_depth(WORLD, pose, cam)


def typestore(ros1: bool = False):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(ts, stamp_ns: int, frame_id: str):
    T = ts.types
    stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__:  # ROS 1
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def pixels(depth_m: np.ndarray, encoding: str) -> np.ndarray:
    """Metres -> the image's pixel values (16UC1/mono16: rounded millimetres, 0 for no data; 32FC1: metres)."""
    if encoding in ("16UC1", "mono16"):
        mm = np.nan_to_num(np.asarray(depth_m, dtype=np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
        return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)
    if encoding == "32FC1":
        return np.asarray(depth_m, dtype=np.float32)
    return np.asarray(depth_m)  # e.g. rgb8 (H, W, 3) uint8, as it is


def image_msg(ts, values: np.ndarray, encoding: str, stamp_ns: int, *, bigendian: bool = False, pad: int = 0,
              frame_id: str = "camera_depth_optical_frame", data: np.ndarray | None = None):
    """A sensor_msgs/Image of `values` (pixel values of the encoding), rows padded by `pad` bytes."""
    h, w = values.shape[:2]
    arr = values.astype(values.dtype.newbyteorder(">" if bigendian else "<"))
    rows = arr.reshape(h, -1).view(np.uint8).reshape(h, -1)
    if pad:
        rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1)
    raw = np.ascontiguousarray(rows).ravel() if data is None else data
    return ts.types["sensor_msgs/msg/Image"](header=_header(ts, stamp_ns, frame_id), height=h, width=w,
                                              encoding=encoding, is_bigendian=int(bigendian), step=rows.shape[1],
                                              data=raw)


def info_msg(ts, intr: Intrinsics = SENSOR_K, stamp_ns: int = T0_NS, d=(0.0, 0.0, 0.0, 0.0, 0.0),
             model: str = "plumb_bob", frame_id: str = "camera_depth_optical_frame"):
    T = ts.types
    k = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], dtype=np.float64)
    p = np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], dtype=np.float64)
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    fields = dict(header=_header(ts, stamp_ns, frame_id), height=intr.height, width=intr.width,
                  distortion_model=model, binning_x=0, binning_y=0, roi=roi)
    if "D" in T["sensor_msgs/msg/CameraInfo"].__dataclass_fields__:  # ROS 1 spells them in capitals
        fields.update(D=np.array(d, dtype=np.float64), K=k, R=np.eye(3).ravel(), P=p)
    else:
        fields.update(d=np.array(d, dtype=np.float64), k=k, r=np.eye(3).ravel(), p=p)
    return T["sensor_msgs/msg/CameraInfo"](**fields)


@dataclass
class Bag:
    """Messages to write: (topic, receive time ns, message); `write(path, storage)` writes them in receive order."""

    ros1: bool = False
    messages: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.ts = typestore(self.ros1)

    def add(self, topic: str, recv_ns: int, msg) -> "Bag":
        self.messages.append((topic, recv_ns, msg))
        return self

    def image(self, values, encoding: str, stamp_ns: int, recv_ns: int | None = None, topic: str = IMAGE_TOPIC,
              **kw) -> "Bag":
        return self.add(topic, stamp_ns if recv_ns is None else recv_ns, image_msg(self.ts, values, encoding,
                                                                                   stamp_ns, **kw))

    def info(self, topic: str = INFO_TOPIC, recv_ns: int = T0_NS, **kw) -> "Bag":
        return self.add(topic, recv_ns, info_msg(self.ts, **kw))

    def write(self, path: Path, storage: str = "sqlite3") -> Path:
        """storage: "sqlite3" or "mcap" (a ROS 2 bag directory, returned), "ros1" (a .bag file)."""
        order = sorted(range(len(self.messages)), key=lambda i: self.messages[i][1])
        if storage == "ros1":
            from rosbags.rosbag1 import Writer as Writer1

            assert self.ros1
            writer, serialize = Writer1(path), self.ts.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
            writer, serialize = Writer(path, version=9, storage_plugin=plugin), self.ts.serialize_cdr
        with writer as w:
            conns = {}
            for i in order:
                topic, t, msg = self.messages[i]
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=self.ts)
                w.write(conns[topic], t, serialize(msg, msg.__msgtype__))
        return path


def depth_bag(depths, encoding: str = "16UC1", stamps_s=None, ros1: bool = False, info: bool = True,
              intr: Intrinsics | None = None, **image_kw) -> Bag:
    """A bag of `depths` (metres) on IMAGE_TOPIC with its CameraInfo (`intr`; default SENSOR_K, resized to the
    frames), stamped T0_NS + stamps_s (default 0.1 s apart)."""
    bag = Bag(ros1=ros1)
    if info:
        if intr is None:
            intr = dataclasses.replace(SENSOR_K, width=depths[0].shape[1], height=depths[0].shape[0]) \
                if depths[0].shape != (SENSOR_K.height, SENSOR_K.width) else SENSOR_K
        bag.info(intr=intr)
    stamps_s = [0.1 * i for i in range(len(depths))] if stamps_s is None else stamps_s
    for i, (d, s) in enumerate(zip(depths, stamps_s)):
        stamp = T0_NS + int(round(s * 1e9))
        bag.image(pixels(d, encoding), encoding, stamp, recv_ns=T0_NS + 1000 + i * 1000, **image_kw)
    return bag

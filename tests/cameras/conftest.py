"""Recordings made with the RealSense SDK itself, without hardware: a `software_device` with one depth sensor (z16,
a D435's depth units and intrinsics), frames rendered by the project's camera model, written by `rs.recorder` to a
rosbag2 `.db3` that `rs.config.enable_device_from_file` plays back (intrinsics, depth units and timestamps)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from dprl_flight.cameras.reproject import Intrinsics
from dprl_flight.config import CAMERA_PRESETS, CameraConfig
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.world import World

rs = pytest.importorskip("pyrealsense2")

# a D435 depth stream at 848 x 480: ~91 deg across (a real one reports fx ~ 420-430 px), the contract (the
# realsense_d435 preset, 87 deg) inside it
D435_SENSOR = dataclasses.replace(CAMERA_PRESETS["realsense_d435"], width=848, height=480, capture_width=848,
                                  capture_height=480, hfov_deg=91.0)
CONTRACT = CAMERA_PRESETS["realsense_d435"]  # 100 x 80 px, 87 deg, max range 10 m

WORLD = World(name="poles", cylinders=np.array([[4.0, 0.8, 0.3, 8.0], [6.0, -1.5, 0.6, 3.0], [8.5, 2.0, 1.0, 12.0]]),
              bounds=(-50.0, 50.0, -50.0, 50.0), start=(0.0, 0.0, 2.0))


def z16_of(depth_m: np.ndarray, max_range: float, depth_units: float = 0.001) -> np.ndarray:
    """Metres -> what the camera would send: z16 in `depth_units`, no return (max_range and beyond) = 0."""
    z = np.rint(np.asarray(depth_m, np.float64) / depth_units)
    z[(depth_m >= max_range) | ~np.isfinite(depth_m) | (z > 65535)] = 0  # (beyond what the units can say)
    return np.clip(z, 0, 65535).astype(np.uint16)


def render_z16(pose, sensor: CameraConfig = D435_SENSOR, world: World = WORLD, depth_units: float = 0.001):
    return z16_of(render_depth(world, pose, sensor), sensor.max_range, depth_units)


def record(path: Path, frames, intrinsics: Intrinsics, depth_units: float = 0.001, fps: int = 30,
           name: str = "Intel RealSense D435 (software)") -> Path:
    """Write `frames` ([(time s, (H, W) uint16 z16)], in the order given) to `path` (.db3) through the SDK: a
    software_device's depth sensor with `intrinsics`, recorded by rs.recorder as a live camera would be."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, name)
    dev.register_info(rs.camera_info.serial_number, "000000000001")
    sensor = dev.add_sensor("Stereo Module")
    intr = rs.intrinsics()
    intr.width, intr.height = intrinsics.width, intrinsics.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.fps, vs.bpp, vs.fmt = rs.stream.depth, 0, 0, fps, 2, rs.format.z16
    vs.width, vs.height, vs.intrinsics = intrinsics.width, intrinsics.height, intr
    profile = sensor.add_video_stream(vs).as_video_stream_profile()
    sensor.add_read_only_option(rs.option.depth_units, depth_units)
    recorder = rs.recorder(str(path), dev)
    sensor.open(profile)
    queue = rs.frame_queue(4)
    sensor.start(queue)
    keep = []  # the SDK reads the pixels after on_video_frame returns
    for n, (t, z16) in enumerate(frames):
        z16 = np.ascontiguousarray(z16, dtype=np.uint16)
        assert z16.shape == (intrinsics.height, intrinsics.width)
        keep.append(z16)
        f = rs.software_video_frame()
        f.pixels, f.bpp, f.stride = z16, 2, intrinsics.width * 2
        f.timestamp, f.domain, f.frame_number, f.profile = t * 1000.0, rs.timestamp_domain.hardware_clock, n, profile
        sensor.on_video_frame(f)
        queue.wait_for_frame(2000)  # the recorder has written it
    sensor.stop()
    sensor.close()
    del recorder  # closes the file
    return path


@pytest.fixture(scope="session")
def d435_recording(tmp_path_factory):
    """A flight along x past the poles: 24 frames at 30 fps (0.8 s), rendered at 848 x 480; returns (path, poses,
    times)."""
    times = [n / 30.0 for n in range(24)]
    poses = [(0.1 * n, 0.05 * n, 2.0, 0.02 * n) for n in range(24)]
    frames = [(t, render_z16(p)) for t, p in zip(times, poses)]
    path = record(tmp_path_factory.mktemp("realsense") / "d435.db3", frames, Intrinsics.of_contract(D435_SENSOR))
    return path, poses, times

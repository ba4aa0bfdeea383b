"""Depth sources for the flight bridge, behind one interface: `latest(pose) -> DepthFrame | None`.

- `sim`: renders the world file at the vehicle's reported pose (software in the loop), optionally with the
  training noise (the noisy uint8 image decoded back to metres, as a real sensor would deliver metres).
- `replay:FILE.mcap`: the /camera/depth frames of a flight log, in order, one per call.
- `udp:HOST:PORT`: the plug-in point for a real camera. A companion process (RealSense, OAK-D, a ROS node...)
  sends one UDP datagram per frame: a 24-byte little-endian header ``b"DPTH", uint32 height, uint32 width,
  uint32 encoding (1 = float32 metres, 2 = uint16 millimetres), uint64 capture time (CLOCK_MONOTONIC ns)`` then
  the pixels, row-major, planar depth, already resized to the policy's camera size. Zero or NaN = no return.
  Frames older than the safety layer's depth_max_age are refused downstream, so the timestamp must be honest.
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

from dprl_flight.config import Config
from dprl_flight.observation import decode_depth
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.noise import NoiseModel
from dprl_flight.sim.world import World

UDP_HEADER = struct.Struct("<4sIIIQ")
UDP_MAGIC = b"DPTH"


@dataclass
class DepthFrame:
    t: float  # time.monotonic() seconds when captured
    depth_m: np.ndarray  # (H, W) float32 planar depth, metres


class SimDepth:
    """Render the world at the reported pose (x, y, z, yaw ENU)."""

    def __init__(self, cfg: Config, world: World, noisy: bool = False, seed: int = 0):
        self.cfg, self.world, self.noisy = cfg, world, noisy
        self.noise = NoiseModel(cfg.noise, 1, [seed]) if noisy else None

    def latest(self, pose) -> DepthFrame | None:
        if pose is None:
            return None
        depth = render_depth(self.world.cylinders, pose, self.cfg.camera)
        if self.noise is not None:
            c = self.cfg.camera
            clean = np.empty((1, c.height, c.width), np.uint8)
            noisy = np.empty_like(clean)
            self.noise.apply_depth(depth[None], c.max_range, clean, noisy)
            depth = decode_depth(noisy[0], c.max_range)
        return DepthFrame(time.monotonic(), depth)

    def close(self) -> None:
        pass


class ReplayDepth:
    """Feed the depth frames of a flight log in order, stamped now (for re-flying a recorded camera stream)."""

    def __init__(self, path):
        from dprl_flight.flightlog.reader import read_flight_log

        log = read_flight_log(path)
        self.frames = [m for _, m in log.topics.get("/camera/depth", [])]
        if not self.frames:
            raise ValueError(f"{path}: no /camera/depth frames to replay")
        self.i = 0

    def latest(self, pose) -> DepthFrame | None:
        if self.i >= len(self.frames):
            return None  # the recording has ended: the frame goes stale and the safety layer brakes
        frame = self.frames[self.i]
        self.i += 1
        return DepthFrame(time.monotonic(), np.asarray(frame, dtype=np.float32))

    def close(self) -> None:
        pass


class UdpDepth:
    """Receive frames from a real camera process (see the module docstring for the datagram format)."""

    def __init__(self, host: str, port: int, height: int, width: int):
        self.shape = (height, width)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.last: DepthFrame | None = None
        self.rejected = 0

    def latest(self, pose) -> DepthFrame | None:
        while True:  # drain: only the newest frame matters
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return self.last
            frame = self._parse(data)
            if frame is None:
                self.rejected += 1
            else:
                self.last = frame

    def _parse(self, data: bytes) -> DepthFrame | None:
        if len(data) < UDP_HEADER.size:
            return None
        magic, h, w, enc, t_ns = UDP_HEADER.unpack_from(data)
        if magic != UDP_MAGIC or (h, w) != self.shape or enc not in (1, 2):
            return None
        dtype = np.float32 if enc == 1 else np.uint16
        payload = np.frombuffer(data, dtype=dtype, offset=UDP_HEADER.size)
        if payload.size != h * w:
            return None
        depth = payload.reshape(h, w).astype(np.float32)
        if enc == 2:
            depth /= 1000.0
        depth[~np.isfinite(depth) | (depth <= 0)] = np.inf  # no return: beyond the range
        return DepthFrame(t_ns / 1e9, depth)

    def close(self) -> None:
        self.sock.close()


def make_depth_source(spec: str, cfg: Config, world: World | None, noisy: bool = False, seed: int = 0):
    """`sim`, `replay:FILE.mcap` or `udp:HOST:PORT`."""
    if spec == "sim":
        if world is None:
            raise ValueError("--depth sim needs --world FILE.json (the obstacles to render)")
        return SimDepth(cfg, world, noisy, seed)
    if spec.startswith("replay:"):
        return ReplayDepth(spec.split(":", 1)[1])
    if spec.startswith("udp:"):
        try:
            _, host, port = spec.split(":")
            return UdpDepth(host, int(port), cfg.camera.height, cfg.camera.width)
        except ValueError:
            raise ValueError(f"--depth {spec!r}: expected udp:HOST:PORT") from None
    raise ValueError(f"--depth {spec!r}: expected sim, replay:FILE.mcap or udp:HOST:PORT")

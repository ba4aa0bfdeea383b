"""Depth sources for the flight bridge, behind one interface: `latest(pose, attitude=None) -> DepthFrame | None`
(attitude: the reported (roll, pitch), which only a body-fixed simulated camera uses), `warm_up()`
(called before the flight, so that no first-call cost stalls the setpoint stream), `stats_line()` (what was
rejected), `close()`.

- `sim`: renders the world file at the vehicle's reported pose (software in the loop), optionally with the
  training noise (the noisy uint8 image decoded back to metres, as a real sensor would deliver metres; with
  `noise.model = "stereo"` the sensor model's own metres, where it has no data max_range as for a real camera).
  A surface at 0 m (the camera on the ground, or the near noise value) is delivered as SURFACE_AT_LENS_M, near.
- `replay:FILE.mcap`: the /camera/depth frames of a flight log, in order, one per call.
- `realsense[:SERIAL]`, `realsense-file:FILE.db3`, `rosbag:PATH[:TOPIC]`: real cameras and their recordings
  (dprl_flight/cameras: reprojected into the policy's camera by both intrinsics; docs/real_cameras.md).
- `udp:HOST:PORT`: the plug-in point for any other camera. A companion process (RealSense, OAK-D, a ROS node...)
  sends one UDP datagram per frame: a 24-byte little-endian header ``b"DPTH", uint32 height, uint32 width,
  uint32 encoding (1 = float32 metres, 2 = uint16 millimetres), uint64 capture time (CLOCK_MONOTONIC ns)`` then
  the pixels, row-major, planar depth, already resized to the policy's camera size. Zero, negative, NaN or inf = no
  data (observation.sensor_depth), delivered and logged as max_range like a pixel beyond the range: far for the
  policy, never an obstacle at 0 m.
  Frames older than the safety layer's depth_max_age are refused downstream, so the timestamp must be honest; a
  frame stamped further ahead of the receiver's clock than `future_tolerance` is rejected here (a camera clock
  that runs ahead would otherwise defeat that rule), and every frame's age is also measured from its arrival.
  Rejected datagrams are counted by reason (`rejected`, `stats_line()`), shown in dprl-fly's status line and log.

Every source delivers its frames in the flight log's depth convention (docs/flight_logs.md, `conventional_depth`):
float32 metres, a pixel without a return within `max_range` (no data, or beyond the range) exactly `max_range`, so
that what the bridge logs as /camera/depth is what the policy saw and replays bit for bit. The policy's input is
the same either way (its encoding maps no data, max_range and beyond alike to 0, far); how many pixels had no data
is kept in the frame's `no_data_pixels`, as the value no longer tells it.

Every source keeps the newest capture (`NewestCapture`, by the frame's capture stamp): a frame captured before the
one it holds is refused ("out of order") whenever it arrives, so that a late datagram or a reordered recording never
puts an older view of the world in front of the policy; the refusals are counted with the source's other rejects.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

import numpy as np

from dprl_flight.config import CameraConfig, Config
from dprl_flight.fly.clock import Clock, SystemClock
from dprl_flight.observation import decode_depth, sensor_depth
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.noise import NoiseModel
from dprl_flight.sim.world import World

UDP_HEADER = struct.Struct("<4sIIIQ")
UDP_MAGIC = b"DPTH"


@dataclass
class DepthFrame:
    t: float  # monotonic seconds when captured (the bridge's clock)
    depth_m: np.ndarray  # (H, W) float32 planar depth, metres
    t_arrival: float | None = None  # monotonic seconds when received (None: at capture)
    no_data_pixels: int = 0  # pixels the sensor had no data for (now max_range in depth_m, as far ones are)

    def __post_init__(self) -> None:
        if self.t_arrival is None:
            self.t_arrival = self.t


def conventional_depth(depth_m, max_range: float) -> tuple[np.ndarray, int]:
    """A sensor's metres -> (the frame's depth_m, its no-data pixel count): float32, no data (0 or less, NaN, +-inf:
    observation.sensor_depth, the runtime's own rule) and beyond `max_range` both exactly `max_range`."""
    depth, no_data = sensor_depth(depth_m)
    return np.minimum(depth, np.float32(max_range)), int(np.count_nonzero(no_data))


SURFACE_AT_LENS_M = np.float32(0.001)
"""What the simulated camera delivers for a surface at 0 m (rendered, or the noise's near uint8 255 decoded): near as
in training (it encodes to 255), where a 0 m would read as no data (observation.sensor_depth) and reach the policy
as far. The renderer itself has no no-data pixels."""


OUT_OF_ORDER = "out of order"  # captured before the frame the source holds
REPEATED_STAMP = "repeated stamp"  # the held frame's capture stamp again, arrived later (a duplicated datagram)


class NewestCapture:
    """The frame a depth source delivers: the newest capture offered so far, whatever order frames arrive in.

    One rule for every source (the UDP camera, a flight log's replay, the simulator, and the camera sources to come):
    `offer` each frame as it comes in; `frame` is the one to deliver. A frame captured before the held one is refused;
    of two with the same capture stamp the earlier arrival stays (a repeat must not make the frame look younger, as
    the safety layer ages a frame by the later of its stamp and its arrival), while a frame of the very same capture
    and arrival instants replaces it (a source that captured again within one tick of its clock)."""

    def __init__(self) -> None:
        self.frame: DepthFrame | None = None

    def offer(self, frame: DepthFrame) -> str | None:
        """None when `frame` is now the one to deliver, else why it is refused (OUT_OF_ORDER, REPEATED_STAMP)."""
        held = self.frame
        if held is not None:
            if frame.t < held.t:
                return OUT_OF_ORDER
            if frame.t == held.t and frame.t_arrival > held.t_arrival:
                return REPEATED_STAMP
        self.frame = frame
        return None


def count_reject(rejected: dict[str, int], reason: str) -> None:
    rejected[reason] = rejected.get(reason, 0) + 1


def rejects_line(rejected: dict[str, int], unit: str) -> str:
    """"" or e.g. "depth: 3 datagrams rejected (future stamp 2, wrong size 1)" (`unit`: "datagram", "frame")."""
    total = sum(rejected.values())
    if not total:
        return ""
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items()))
    return f"depth: {total} {unit}{'s' * (total != 1)} rejected ({reasons})"


class SimDepth:
    """Render the world at the reported pose (x, y, z, yaw ENU); with the policy's `camera.mount = "body"` also at
    the reported roll and pitch (ATTITUDE), as a body-fixed camera would see (docs/camera.md). Every solid kind of the
    world is drawn (docs/worlds.md); a cylinder-only world renders through the cylinder kernels, as always."""

    def __init__(self, cfg: Config, world: World, noisy: bool = False, seed: int = 0, clock: Clock | None = None):
        self.cfg, self.world, self.noisy = cfg, world, noisy
        self.clock = clock or SystemClock()
        # the training noise at its nominal level: a flight draws no domain randomisation
        self.noise = NoiseModel(cfg.noise.fixed(), 1, [seed], camera=cfg.camera) if noisy else None
        self.newest = NewestCapture()
        self.rejected: dict[str, int] = {}  # reason -> frames (only a clock that went back would refuse one)

    @property
    def uses_attitude(self) -> bool:
        """`latest` renders at the attitude it is given (a body-fixed camera), and gives no frame without one."""
        return self.cfg.camera.mount == "body"

    def latest(self, pose, attitude=None) -> DepthFrame | None:
        """A frame at `pose`; `attitude` (roll, pitch) rad or None (not reported yet: a body camera gives no frame)."""
        if pose is None or (self.uses_attitude and attitude is None):
            return None
        depth = render_depth(self.world, pose, self.cfg.camera, attitude=attitude)
        if self.noise is not None:
            c = self.cfg.camera
            clean = np.empty((1, c.height, c.width), np.uint8)
            noisy = np.empty_like(clean)
            if self.cfg.noise.model == "stereo":  # metres as the camera reports them, 0 = no data
                metres = np.empty((1, c.height, c.width), np.float32)
                self.noise.apply_depth(depth[None], c.max_range, clean, noisy, noisy_m=metres)
                depth = metres[0]
            else:
                self.noise.apply_depth(depth[None], c.max_range, clean, noisy)
                depth = np.maximum(decode_depth(noisy[0], c.max_range), SURFACE_AT_LENS_M)
        else:
            depth = np.maximum(depth, SURFACE_AT_LENS_M)  # on the ground, or inside an obstacle
        depth, no_data = conventional_depth(depth, self.cfg.camera.max_range)
        reason = self.newest.offer(DepthFrame(self.clock.monotonic(), depth, no_data_pixels=no_data))
        if reason is not None:
            count_reject(self.rejected, reason)
        return self.newest.frame

    def warm_up(self) -> None:
        """Render once, so that the renderer's compilation (~0.5 s) happens before the bridge streams setpoints."""
        render_depth(self.world, (0.0, 0.0, 1.0, 0.0), self.cfg.camera)

    def stats_line(self) -> str:
        return rejects_line(self.rejected, "frame")

    def close(self) -> None:
        pass


class ReplayDepth:
    """Feed the depth frames of a flight log one per call, stamped now (for re-flying a recorded camera stream).

    The frames go in capture order: each message's own `timestamp` (its capture stamp; the log time where it has
    none) passes NewestCapture, so a recording whose stamps go back is not replayed backwards. An image that is not
    32FC1 metres or 16UC1 millimetres (the ROS convention, REP 118) is refused ("bad encoding"). Pixels come out in
    the depth convention at `max_range` (the flying policy's: a log of another camera, or of an older dprl-fly that
    logged the UDP source's no-data pixels as +inf, is fed and logged as today's)."""

    def __init__(self, path, clock: Clock | None = None, max_range: float = CameraConfig.max_range):
        from dprl_flight.flightlog.reader import read_flight_log

        self.clock = clock or SystemClock()
        self.max_range = max_range
        log = read_flight_log(path)
        self.frames = log.topics.get("/camera/depth", [])  # [(log time ns, decoded foxglove.RawImage)]
        if not self.frames:
            raise ValueError(f"{path}: no /camera/depth frames to replay")
        self.i = 0
        self.newest = NewestCapture()
        self.rejected: dict[str, int] = {}  # reason -> frames

    def latest(self, pose, attitude=None) -> DepthFrame | None:
        while self.i < len(self.frames):
            t_log, msg = self.frames[self.i]
            self.i += 1
            depth = _recorded_metres(msg)
            if depth is None:
                count_reject(self.rejected, "bad encoding")
                continue
            depth, no_data = conventional_depth(depth, self.max_range)
            t_capture = (msg.get("timestamp") or t_log) / 1e9
            reason = self.newest.offer(DepthFrame(t_capture, depth))
            if reason is not None:
                count_reject(self.rejected, reason)
                continue
            return DepthFrame(self.clock.monotonic(), depth, no_data_pixels=no_data)
        return None  # the recording has ended: the frame goes stale and the safety layer brakes

    def warm_up(self) -> None:
        pass

    def stats_line(self) -> str:
        return rejects_line(self.rejected, "frame")

    def close(self) -> None:
        pass


def _recorded_metres(msg) -> np.ndarray | None:
    """A decoded /camera/depth RawImage's pixels in metres (float32), or None for an encoding that is not depth."""
    data = msg.get("data") if isinstance(msg, dict) else None
    if not isinstance(data, np.ndarray) or data.ndim != 2:
        return None  # an encoding the reader does not decode, or a malformed image it kept as bytes
    if msg.get("encoding") == "32FC1":
        return data.astype(np.float32)
    if msg.get("encoding") == "16UC1":
        return data.astype(np.float32) / np.float32(1000.0)
    return None


class UdpDepth:
    """Receive frames from a real camera process (see the module docstring for the datagram format).

    Its clock must be the host's CLOCK_MONOTONIC (the default), the clock the camera process stamps with.
    `max_range`: the policy's camera.max_range (default: the config's), the value of no-data and far pixels."""

    def __init__(self, host: str, port: int, height: int, width: int, future_tolerance: float = 0.05,
                 clock: Clock | None = None, max_range: float = CameraConfig.max_range):
        self.shape = (height, width)
        self.max_range = max_range
        self.future_tolerance = future_tolerance
        self.clock = clock or SystemClock()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.newest = NewestCapture()
        self.rejected: dict[str, int] = {}  # reason -> datagrams

    def latest(self, pose, attitude=None) -> DepthFrame | None:
        while True:  # drain: only the newest capture matters
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return self.newest.frame
            frame = self._parse(data, self.clock.monotonic())
            reason = frame if isinstance(frame, str) else self.newest.offer(frame)
            if reason is not None:
                count_reject(self.rejected, reason)

    def warm_up(self) -> None:
        pass

    def stats_line(self) -> str:
        """"" or e.g. "depth: 3 datagrams rejected (future stamp 2, out of order 1)"."""
        return rejects_line(self.rejected, "datagram")

    def _parse(self, data: bytes, now: float) -> DepthFrame | str:
        """The frame, or why the datagram is rejected."""
        if len(data) < UDP_HEADER.size:
            return "short"
        magic, h, w, enc, t_ns = UDP_HEADER.unpack_from(data)
        if magic != UDP_MAGIC:
            return "bad magic"
        if (h, w) != self.shape:
            return "wrong size"
        if enc not in (1, 2):
            return "bad encoding"
        dtype = np.float32 if enc == 1 else np.uint16
        if len(data) - UDP_HEADER.size != h * w * np.dtype(dtype).itemsize:
            return "wrong length"
        t = t_ns / 1e9
        if t > now + self.future_tolerance:
            return "future stamp"
        depth = np.frombuffer(data, dtype=dtype, offset=UDP_HEADER.size).reshape(h, w).astype(np.float32)
        if enc == 2:
            depth /= 1000.0
        depth, no_data = conventional_depth(depth, self.max_range)
        return DepthFrame(t, depth, t_arrival=now, no_data_pixels=no_data)

    def close(self) -> None:
        self.sock.close()


def make_depth_source(spec: str, cfg: Config, world: World | None, noisy: bool = False, seed: int = 0,
                      future_tolerance: float = 0.05, clock: Clock | None = None, pace: str = "recorded",
                      realsense=None):
    """`sim`, `replay:FILE.mcap`, `udp:HOST:PORT`, or a camera (dprl_flight/cameras: `realsense[:SERIAL]`,
    `realsense-file:FILE.db3|FILE.bag`, `rosbag:PATH[:TOPIC]`), reprojected into the policy's camera (`cfg.camera`).
    `pace`: a recording's (fly.recording_pace); `realsense`: the RealSenseConfig (the SDK's filters; None: the
    defaults). A source that cannot be opened is a ValueError with a one-line message (the camera SDK's own errors
    and a camera that cannot cover the policy's field of view among them)."""
    from dprl_flight.cameras import CAMERA_SPECS, is_camera_spec

    if is_camera_spec(spec):
        return _open_camera(spec, cfg, clock, pace, realsense)
    if spec == "sim":
        if world is None:
            raise ValueError("--depth sim needs --world FILE.json (the obstacles to render)")
        return SimDepth(cfg, world, noisy, seed, clock)
    if spec.startswith("replay:"):
        return ReplayDepth(spec.split(":", 1)[1], clock, cfg.camera.max_range)
    if spec.startswith("udp:"):
        try:
            _, host, port = spec.split(":")
            port = int(port)
            if not 0 < port < 65536:
                raise ValueError
        except ValueError:
            raise ValueError(f"--depth {spec!r}: expected udp:HOST:PORT with a port in 1-65535") from None
        try:
            return UdpDepth(host, port, cfg.camera.height, cfg.camera.width, future_tolerance, clock,
                            cfg.camera.max_range)
        except OSError as exc:
            raise ValueError(f"--depth {spec!r}: cannot listen there ({exc.strerror or exc})") from None
    raise ValueError(f"--depth {spec!r}: expected sim, replay:FILE.mcap, udp:HOST:PORT or {CAMERA_SPECS}")


def _open_camera(spec: str, cfg: Config, clock, pace: str, realsense):
    from dprl_flight.cameras import open_camera

    try:
        return open_camera(spec, cfg.camera, clock, pace=pace, realsense=realsense)
    except ValueError as exc:  # CameraMismatch included: the message names the camera and the policy's
        msg = " ".join(str(exc).split())
        raise ValueError(msg if msg.startswith("--depth") else f"--depth {spec}: {msg}") from None
    except (RuntimeError, OSError, ImportError) as exc:  # pyrealsense2's errors are RuntimeErrors
        raise ValueError(f"--depth {spec}: {' '.join(str(exc).split()) or type(exc).__name__}") from None

"""Intel RealSense cameras through Intel's own SDK (pyrealsense2): a live camera (`--depth realsense[:SERIAL]`) and a
recording the SDK made (`--depth realsense-file:FILE.db3|FILE.bag`, played back through the SDK's own pipeline).

The frames are taken the way the SDK means them:
- z16 -> metres by the depth frame's units (the device's depth scale, recorded with a recording: 1 mm on a D435,
  0.1 mm on a D405); a z16 of 0 is the SDK's "no data" and follows the project's rule (observation.sensor_depth:
  delivered as max_range, far, and counted in the frame's `no_data_pixels`);
- the SDK's post-processing filters, as config.RealSenseConfig selects them, in the order Intel recommends (threshold,
  decimation, depth -> disparity, spatial, temporal, disparity -> depth, hole filling);
- the stream profile's intrinsics (a recording carries them) drive the reprojection into the policy contract's
  camera (cameras/reproject.py: both pinhole models, nearest, not a resize); a camera whose field of view cannot
  cover the contract's is refused at construction (CameraMismatch, naming both), before anything arms. Only
  undistorted depth is accepted (the D4xx depth stream is: Brown-Conrady with zero coefficients);
- capture stamps on the bridge's clock for its staleness rule (fly.depth_max_age): a live frame's device timestamp
  is mapped by `DeviceClockMap`; a recording played at its recorded pace is stamped clock-at-start + (frame time -
  first frame time), so that a gap in the recording ages the held frame exactly as a stalled camera would.

Both sources keep the newest capture (fly/depth.py's NewestCapture): a frame stamped before the held one is refused
("out of order") and counted in `stats_line()`. With `cam=None` the frames come raw (camera size, after the filters,
no reprojection), for `dprl-camera`; `last_raw` is always the raw metres (0 = no data) of the last delivered frame.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from pathlib import Path

import numpy as np

from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics, Reprojector
from dprl_flight.config import CameraConfig, RealSenseConfig
from dprl_flight.fly.clock import Clock, SystemClock
from dprl_flight.fly.depth import DepthFrame, NewestCapture, conventional_depth, count_reject, rejects_line

try:
    import pyrealsense2 as rs
except ImportError as exc:  # pragma: no cover - a dependency of the project
    rs = None
    _IMPORT_ERROR = exc

READ_TIMEOUT_S = 2.0  # wall seconds a recording's next frame may take to decode before the recording counts as over
CLOCK_WINDOW = 150  # frames (5 s at 30 fps) over which the device-to-bridge clock offset is taken


def _sdk():
    if rs is None:
        raise ValueError(f"the RealSense SDK (pyrealsense2) is not installed: {_IMPORT_ERROR}")
    return rs


def intrinsics_of(profile) -> Intrinsics:
    """A video stream profile's rs.intrinsics -> Intrinsics (ppx, ppy, fx, fy are OpenCV's convention already).
    A distortion model with non-zero coefficients is refused: the reprojection is of undistorted depth only."""
    i = profile.as_video_stream_profile().get_intrinsics()
    model = str(i.model).split(".")[-1]
    if any(abs(c) > 1e-9 for c in i.coeffs):
        raise CameraMismatch(f"the camera's depth stream ({i.width}x{i.height} px) reports {model} distortion "
                             f"{[round(c, 5) for c in i.coeffs]}: only undistorted depth can be reprojected")
    return Intrinsics(i.width, i.height, float(i.fx), float(i.fy), float(i.ppx), float(i.ppy), model=model)


def _pixel_centred(scaled: Intrinsics, raw: Intrinsics) -> Intrinsics:
    """The SDK's intrinsics of a decimated stream, in the pixel-centre convention of the raw stream's.

    librealsense's decimation divides ppx, ppy by the magnitude m, as if pixel corners were integers; with pixel
    centres at integers (OpenCV, and the SDK's own raw intrinsics), a block of m pixels has its centre at
    (c + 0.5) / m - 0.5: without this shift the reprojected image is off by (m - 1) / 2 raw pixels."""
    mx, my = raw.fx / scaled.fx, raw.fy / scaled.fy
    if abs(mx - 1) < 1e-6 and abs(my - 1) < 1e-6:
        return scaled
    return dataclasses.replace(scaled, cx=(raw.cx + 0.5) / mx - 0.5, cy=(raw.cy + 0.5) / my - 0.5)


class DepthFilters:
    """The SDK's post-processing chain a RealSenseConfig selects, in Intel's recommended order. `process` takes and
    returns an rs.depth_frame (a decimated one has its own profile and intrinsics)."""

    def __init__(self, config: RealSenseConfig):
        sdk = _sdk()
        c = config
        chain = []
        if c.threshold:
            chain.append(sdk.threshold_filter(c.threshold_min, c.threshold_max))
        if c.decimation:
            f = sdk.decimation_filter()
            f.set_option(sdk.option.filter_magnitude, c.decimation_magnitude)
            chain.append(f)
        if c.spatial or c.temporal:
            chain.append(sdk.disparity_transform(True))
        if c.spatial:
            f = sdk.spatial_filter()
            f.set_option(sdk.option.filter_smooth_alpha, c.spatial_alpha)
            f.set_option(sdk.option.filter_smooth_delta, c.spatial_delta)
            f.set_option(sdk.option.filter_magnitude, c.spatial_magnitude)
            f.set_option(sdk.option.holes_fill, c.spatial_holes_fill)
            chain.append(f)
        if c.temporal:
            f = sdk.temporal_filter()
            f.set_option(sdk.option.filter_smooth_alpha, c.temporal_alpha)
            f.set_option(sdk.option.filter_smooth_delta, c.temporal_delta)
            f.set_option(sdk.option.holes_fill, c.temporal_persistence)  # librealsense: persistence is holes_fill
            chain.append(f)
        if c.spatial or c.temporal:
            chain.append(sdk.disparity_transform(False))
        if c.hole_filling:
            f = sdk.hole_filling_filter()
            modes = ("fill_from_left", "farthest_from_around", "nearest_from_around")
            f.set_option(sdk.option.holes_fill, modes.index(c.hole_filling_mode))
            chain.append(f)
        self.chain = chain

    def process(self, frame):
        for f in self.chain:
            frame = f.process(frame)
        return frame.as_depth_frame()


class DeviceClockMap:
    """A camera's device timestamps (seconds on its own clock) -> the bridge's monotonic clock.

    Every frame arrives some latency after its capture: arrival - device_time = offset + latency, with latency > 0
    and varying (USB transfer, the SDK's queues, a busy host). The minimum of (arrival - device_time) over recent
    frames is the offset plus the least latency seen: the least-delayed frame bounds it. A frame's capture on the
    bridge's clock is then device_time + that minimum: never after its own arrival (so no stamp from the future),
    and a frame delayed more than the recent best shows its real extra age (its stamp is older than its arrival by
    the extra delay), which the safety layer's depth_max_age sees. What it cannot see is the least latency itself
    (a few ms on USB 3): the stamps are younger than the truth by that much at most. The window (CLOCK_WINDOW
    frames) follows the drift between the two clocks (tens of ppm) and forgets a stall's offsets."""

    def __init__(self, window: int = CLOCK_WINDOW):
        self.offsets: collections.deque[float] = collections.deque(maxlen=window)

    def capture_time(self, device_s: float, arrival: float) -> float:
        self.offsets.append(arrival - device_s)
        return device_s + min(self.offsets)


class _Frames:
    """What both sources share: the SDK frame -> (raw metres, delivered DepthFrame) through the filters and the
    reprojection (built for each processed stream's intrinsics, e.g. a decimated one), the newest-capture rule."""

    def __init__(self, intrinsics: Intrinsics, cam: CameraConfig | None, config: RealSenseConfig | None,
                 clock: Clock | None):
        self.intrinsics = intrinsics
        self.cam = cam
        self.config = config or RealSenseConfig()
        self.clock = clock or SystemClock()
        self.max_range = cam.max_range if cam is not None else CameraConfig.max_range
        c = self.config
        if cam is not None and c.threshold and c.threshold_max < cam.max_range:
            raise CameraMismatch(f"realsense.threshold_max = {c.threshold_max:g} m is below the policy's camera range "
                                 f"({cam.max_range:g} m): what it saw beyond would read as no data, far")
        # the refusal before arming: the raw stream's field of view against the contract's (a decimation keeps it)
        self._reprojectors = {(intrinsics.width, intrinsics.height): Reprojector(intrinsics, cam)} if cam else {}
        self.filters = DepthFilters(self.config)
        self.newest = NewestCapture()
        self.rejected: dict[str, int] = {}  # reason -> frames
        self.last_raw: np.ndarray | None = None
        self.frames = 0  # frames read from the SDK

    def metres(self, depth_frame) -> np.ndarray | None:
        """A z16 depth frame (after the filters) -> float32 metres at its own size, 0 = no data."""
        if depth_frame.get_profile().format() != rs.format.z16:
            count_reject(self.rejected, "not z16")
            return None
        z16 = np.asanyarray(depth_frame.get_data())
        return z16.astype(np.float32) * np.float32(depth_frame.get_units())

    def deliver(self, raw_m: np.ndarray, t: float, t_arrival: float) -> None:
        """Offer the frame of raw metres `raw_m` captured at `t` (bridge clock) to the newest-capture rule."""
        if self.cam is not None:
            key = (raw_m.shape[1], raw_m.shape[0])
            rep = self._reprojectors.get(key)
            if rep is None:  # (learn_profile refused its intrinsics): never an exception in the bridge's tick
                count_reject(self.rejected, "no reprojection")
                return
            depth = rep(raw_m)
        else:
            depth = raw_m
        depth, no_data = conventional_depth(depth, self.max_range)
        reason = self.newest.offer(DepthFrame(t, depth, t_arrival=t_arrival, no_data_pixels=no_data))
        if reason is not None:
            count_reject(self.rejected, reason)
        else:
            self.last_raw = raw_m

    def learn_profile(self, depth_frame) -> None:
        """A processed frame of a new size (decimation): its reprojection from the SDK's intrinsics for it."""
        p = depth_frame.get_profile().as_video_stream_profile()
        key = (p.width(), p.height())
        if self.cam is not None and key not in self._reprojectors:
            self._reprojectors[key] = Reprojector(_pixel_centred(intrinsics_of(p), self.intrinsics), self.cam)

    def process(self, frame):
        """The filters, then metres; None for a frame refused (counted)."""
        self.frames += 1
        processed = self.filters.process(frame)
        try:
            self.learn_profile(processed)
        except CameraMismatch:  # a filtered stream the contract cannot be reprojected from: its frames are refused
            count_reject(self.rejected, "no reprojection")
            return None
        return self.metres(processed)

    def stats_line(self) -> str:
        return rejects_line(self.rejected, "frame")


def _describe(dev) -> str:
    def info(key):
        return dev.get_info(key) if dev.supports(key) else "?"

    return f"{info(rs.camera_info.name)} (serial {info(rs.camera_info.serial_number)})"


def connected_cameras() -> list[tuple[str, str]]:
    """(serial, description) of every RealSense device the SDK sees now."""
    sdk = _sdk()
    out = []
    for dev in sdk.context().query_devices():
        serial = dev.get_info(sdk.camera_info.serial_number) if dev.supports(sdk.camera_info.serial_number) else ""
        out.append((serial, _describe(dev)))
    return out


class _FramesSource:
    """What both sources show of their `_Frames`: the stream's intrinsics, the last raw frame, the rejects."""

    _frames: "_Frames"

    @property
    def intrinsics(self) -> Intrinsics:
        return self._frames.intrinsics

    @property
    def last_raw(self) -> np.ndarray | None:
        return self._frames.last_raw

    @property
    def rejected(self) -> dict[str, int]:
        return self._frames.rejected

    def warm_up(self) -> None:
        pass


class RealSenseDepth(_FramesSource):
    """A live RealSense camera: `serial` (None: the first one connected), its depth stream at the config's mode,
    read by a thread of its own (each frame stamped on arrival, filtered there, off the bridge's tick); `latest`
    hands the newest frame over."""

    def __init__(self, serial: str | None, cam: CameraConfig | None, clock: Clock | None = None,
                 config: RealSenseConfig | None = None):
        sdk = _sdk()
        config = config or RealSenseConfig()
        spec = f"realsense:{serial}" if serial else "realsense"
        cameras = connected_cameras()
        if not cameras:
            raise ValueError(f"--depth {spec}: no RealSense camera is connected (the SDK, librealsense "
                             f"{sdk.__version__}, sees none: check the USB 3 cable, the udev rules, "
                             f"`rs-enumerate-devices`)")
        if serial is None:
            serial = cameras[0][0]
        elif serial not in [s for s, _ in cameras]:
            raise ValueError(f"--depth {spec}: no RealSense camera with serial {serial} is connected; connected: "
                             + ", ".join(d for _, d in cameras))
        self.clock = clock or SystemClock()
        self.pipeline = sdk.pipeline()
        rs_config = sdk.config()
        rs_config.enable_device(serial)
        rs_config.enable_stream(sdk.stream.depth, config.width, config.height, sdk.format.z16, config.fps)
        try:
            profile = rs_config.resolve(sdk.pipeline_wrapper(self.pipeline))
        except RuntimeError as exc:
            raise ValueError(f"--depth {spec}: the camera has no {config.width}x{config.height} z16 depth stream at "
                             f"{config.fps} fps (realsense.width/height/fps): {exc}") from None
        intr = intrinsics_of(profile.get_stream(sdk.stream.depth))
        self._frames = _Frames(intr, cam, config, self.clock)  # CameraMismatch before anything streams
        self.clock_map = DeviceClockMap()
        self._lock = threading.Lock()
        self._ready: tuple[np.ndarray, float, float] | None = None  # (raw metres, capture, arrival)
        self._stop = threading.Event()
        self._error: str | None = None
        self.pipeline.start(rs_config)
        self._thread = threading.Thread(target=self._read, name="realsense", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                ok, frames = self.pipeline.try_wait_for_frames(500)
            except RuntimeError as exc:  # the camera went away
                self._error = str(exc)
                return
            if not ok:
                continue
            arrival = self.clock.monotonic()
            depth = frames.get_depth_frame()
            if not depth:
                continue
            t = self.clock_map.capture_time(depth.get_timestamp() / 1000.0, arrival)
            raw = self._frames.process(depth)
            if raw is not None:
                with self._lock:
                    self._ready = (raw, t, arrival)

    def latest(self, pose, attitude=None) -> DepthFrame | None:
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is not None:
            self._frames.deliver(*ready)
        return self._frames.newest.frame  # none new: the held one ages, and the safety layer brakes

    def stats_line(self) -> str:
        line = self._frames.stats_line()
        if self._error:
            line = (line + "; " if line else "") + f"depth: camera lost ({self._error})"
        return line

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.pipeline.stop()
        except RuntimeError:
            pass


class RealSenseFileDepth(_FramesSource):
    """A recording made by the RealSense SDK (`.db3`, rosbag2, from SDK 2.55 on; `.bag`, rosbag1), played back
    through the SDK's pipeline, not in real time (no frame is dropped by the reader), each frame delivered as
    `pace` says: "recorded" at clock-at-start + (its time - the first frame's time), the first `latest` call being
    the start, so that the recording's gaps show as a camera's would; "fast": one new frame per `latest` call,
    stamped then. After the last frame the held one ages (the safety layer brakes)."""

    def __init__(self, path: Path, cam: CameraConfig | None, clock: Clock | None = None, pace: str = "recorded",
                 config: RealSenseConfig | None = None):
        sdk = _sdk()
        path = Path(path)
        if pace not in ("recorded", "fast"):
            raise ValueError(f"recording pace {pace!r}: expected 'recorded' or 'fast'")
        if not path.is_file():
            raise ValueError(f"--depth realsense-file:{path}: no such file")
        if path.suffix.lower() not in (".db3", ".bag"):
            raise ValueError(f"--depth realsense-file:{path}: expected a RealSense SDK recording, .db3 or .bag")
        self.path, self.pace = path, pace
        self.clock = clock or SystemClock()
        self.pipeline = sdk.pipeline()
        rs_config = sdk.config()
        rs_config.enable_device_from_file(str(path), repeat_playback=False)
        rs_config.enable_stream(sdk.stream.depth)
        try:  # the stream's intrinsics and the device's depth scale, before anything plays
            profile = rs_config.resolve(sdk.pipeline_wrapper(self.pipeline))
            self.depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
            intrinsics = intrinsics_of(profile.get_stream(sdk.stream.depth))
        except RuntimeError as exc:
            raise ValueError(f"--depth realsense-file:{path}: the RealSense SDK cannot play it ({exc})") from None
        self._frames = _Frames(intrinsics, cam, config, self.clock)  # CameraMismatch before anything plays
        # Not in real time: the playback waits for each frame to be taken, so none is dropped. Set on the device the
        # config resolved, before the pipeline starts it: switched after the start, the first frames went by at
        # the recording's own pace and some were gone before the first read.
        self.playback = profile.get_device().as_playback()
        self.playback.set_real_time(False)
        self._t0: float | None = None  # the bridge's clock at the first latest() call
        self._dev0: float | None = None  # the first frame's recorded time, seconds
        self._pending = None  # the next frame read, not yet due: (device seconds, raw metres or None)
        self._ended = False
        self._started = False  # the playback was seen playing (or gave a frame): it reads stopped until then
        self._closed = False
        try:
            self.pipeline.start(rs_config)
        except RuntimeError as exc:
            raise ValueError(f"--depth realsense-file:{path}: the RealSense SDK cannot play it ({exc})") from None

    @property
    def ended(self) -> bool:
        """Every frame of the recording has been read."""
        return self._ended and self._pending is None

    def _read(self):
        """The next frame of the recording, filtered (every frame goes through the filters, as on a live camera:
        the temporal filter's history), as (device seconds, raw metres or None); None at its end."""
        if self._ended:
            return None
        deadline = time.monotonic() + READ_TIMEOUT_S  # wall time: the decoder's, whatever the bridge's clock is
        while True:
            ok, frames = self.pipeline.try_wait_for_frames(20)
            depth = frames.get_depth_frame() if ok else None
            if depth:
                self._started = True
                return depth.get_timestamp() / 1000.0, self._frames.process(depth)
            status = self.playback.current_status()
            if status == rs.playback_status.playing:
                self._started = True
            elif status == rs.playback_status.stopped and self._started:
                frames = self.pipeline.poll_for_frames()  # the last frame may be queued still
                depth = frames.get_depth_frame() if frames else None
                if depth:
                    return depth.get_timestamp() / 1000.0, self._frames.process(depth)
                self._ended = True
                return None
            if time.monotonic() > deadline:
                count_reject(self._frames.rejected, "read timeout")
                self._ended = True
                return None

    def latest(self, pose, attitude=None) -> DepthFrame | None:
        now = self.clock.monotonic()
        if self._t0 is None:
            self._t0 = now
        while True:
            if self._pending is None:
                self._pending = self._read()
                if self._pending is None:
                    break
            device_s, raw = self._pending
            if self._dev0 is None:
                self._dev0 = device_s
            t = self._t0 + (device_s - self._dev0) if self.pace == "recorded" else now
            if self.pace == "recorded" and t > now:
                break  # not yet
            self._pending = None
            if raw is not None:  # every frame due by now, in the recording's order: the newest capture stays
                self._frames.deliver(raw, t, now)
            if self.pace == "fast":
                break
        return self._frames.newest.frame

    def stats_line(self) -> str:
        return self._frames.stats_line()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.pipeline.stop()
            except RuntimeError:
                pass

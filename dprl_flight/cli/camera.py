"""dprl-camera: look at a depth camera the way the policy will, before it flies.

    dprl-camera list [--json OUT.json]
    dprl-camera inspect SOURCE [--frames N] [--policy MODEL] [--png OUT.png] [--json OUT.json]
    dprl-camera record SOURCE --out FILE.mcap [--policy MODEL] [--frames N] [--duration S]
    dprl-camera check SOURCE --policy MODEL [--frames N] [--config CFG] [--set fly.KEY=VALUE]

SOURCE is a depth source of dprl-fly's --depth other than `sim` (which renders a world at a pose, not a camera):
`realsense[:SERIAL]` (a live RealSense), `realsense-file:FILE.db3|.bag` (a RealSense recording), `rosbag:PATH[:TOPIC]`
(a ROS 2 bag), `replay:FILE.mcap` (a flight log, or a `dprl-camera record` file; a bare FILE.mcap is taken as that)
or `udp:HOST:PORT` (a camera process sending dprl-fly's datagrams, at the policy's image size).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dprl_flight.cli import CliParser, positive_int, positive_number

PROG = "dprl-camera"

EXIT_OK = 0  # done; check: every rule passed
EXIT_FAIL = 1  # check: some rule failed
EXIT_USAGE = 2  # a user mistake or a source that cannot be read: one line on stderr
EXIT_UNDECIDED = 3  # check: no rule failed, but some could not be decided from what the source showed

SOURCES = ("realsense[:SERIAL], realsense-file:FILE.db3|.bag, rosbag:PATH[:TOPIC], replay:FILE.mcap (a flight log "
           "or a dprl-camera recording), udp:HOST:PORT")

EPILOG = f"""examples:
  dprl-camera list                                              # connected RealSense cameras, their depth streams
  dprl-camera inspect realsense --frames 90 --policy actor.onnx --png view.png
  dprl-camera inspect replay:flight.mcap --json camera.json
  dprl-camera record realsense --out d435.mcap --duration 10    # raw, at the camera's size (Ctrl-C stops, keeps it)
  dprl-camera record rosbag:bags/run1 --out run1.mcap --policy actor.onnx   # as the bridge would log it
  dprl-fly ... --policy actor.onnx --depth replay:run1.mcap     # fly the recording
  dprl-camera check realsense-file:d435.bag --policy actor.onnx

sources: {SOURCES}. `sim` is not one (it renders a world at a pose: see dprl-sim).

check's rules, one verdict line each (PASS, FAIL, or UNKNOWN where the source cannot tell):
  field of view   the camera's view covers the contract's H x V degrees in all four directions from the optical
                  axis (what dprl-fly's reprojection needs, else it refuses the camera)
  minimum range   the camera measures depth as near as the policy needs: the nearest planar depth a pixel can have
                  while the vehicle is clear of every obstacle by reward.crash_distance (and at least the contract's
                  stereo minimum range f*B/max_disparity, the nearest it was trained to see). A camera that states its
                  minimum range (a live RealSense) is checked by it; a recording by the nearest valid depth it shows
                  (a 0.1 % quantile): nearer than needed passes, else UNKNOWN (nothing near enough was recorded)
  resolution      the camera's pixels per degree, horizontally and vertically, >= the contract's
  rate            frames arrive at >= fly.rate_hz (1 % tolerance) by their capture stamps, and no gap between two
                  frames reaches fly.depth_max_age (the bridge would brake on a stale frame)

exit status:
  0  done (check: every rule passed; list: also when no camera is connected)
  1  check: some rule failed
  2  a usage error, or a source, model or file that cannot be read (one line on stderr)
  3  check: no rule failed, but some could not be decided (UNKNOWN)
"""


class UsageError(Exception):
    """A user mistake or an unreadable input: one line, exit 2."""


# ------------------------------------------------------------------------------------------------ sources


@dataclass
class Frame:
    t_ns: int  # capture stamp, integer nanoseconds (a recording's own stamps; a live camera's monotonic clock)
    depth: np.ndarray  # (H, W) float32 metres as the camera gave them (0, NaN, inf or `no_return`: no data)
    t_arrival_ns: int | None = None


class Stream:
    """A depth source as dprl-camera reads it: intrinsics of its frames, and its frames with their capture stamps."""

    spec: str
    kind: str = "recording"  # "recording" (ends by itself) or "live"
    intrinsics: Any = None
    no_return: float | None = None  # a pixel at (or beyond) this value had no return (a flight log's max_range)
    min_range_m: float | None = None  # the camera's own stated minimum range, when it states one
    min_range_why: str = ""  # where min_range_m comes from
    note: str | None = None  # what the reader should know about the numbers (shown by inspect and check)

    def frames(self, timeout: float, stop=lambda: False) -> Iterator[Frame]:
        """The frames in capture order, until the source ends, goes `timeout` s without one (live), or stop()."""
        raise NotImplementedError

    def close(self) -> None:
        pass


RELOGGED_NS = 1_000_000  # the same pixels within this of the last frame's capture stamp: the same capture


class ReplayStream(Stream):
    """/camera/depth of a flight log (dprl-fly --log, dprl-camera record), by each message's capture stamp."""

    def __init__(self, spec: str, path: str):
        from dprl_flight.flightlog.reader import FlightLogError, read_flight_log

        self.spec, self.path = spec, Path(path)
        try:
            log = read_flight_log(self.path)
        except FileNotFoundError:
            raise UsageError(f"{self.path}: no such file") from None
        except FlightLogError as exc:
            raise UsageError(str(exc)) from None
        self.skipped: dict[str, int] = {}  # reason -> frames not counted as captures
        self.messages = log.messages("/camera/depth")
        if not self.messages:
            raise UsageError(f"{self.path}: no /camera/depth frames (not a flight log with a depth camera)")
        first = self.messages[0][1]
        size = (int(first.get("width", 0)), int(first.get("height", 0)))
        self.intrinsics = _log_intrinsics(log, size, self.path)
        camera = log.metadata.get("camera", {})
        try:
            self.no_return = float(camera["no_return_value_m"])
        except (KeyError, ValueError):
            self.no_return = None
        try:
            rec = log.metadata.get("dprl_camera", {})
            self.min_range_m = float(rec["min_range_m"])
            self.min_range_why = rec.get("min_range_why") or "as recorded"
        except (KeyError, ValueError):
            self.min_range_m = None

    def frames(self, timeout: float, stop=lambda: False) -> Iterator[Frame]:
        from dprl_flight.fly.depth import _recorded_metres

        last = None  # (stamp, pixels) of the last frame yielded
        for t_log, msg in self.messages:
            depth = _recorded_metres(msg)
            if depth is None:
                self.skipped["not depth"] = self.skipped.get("not depth", 0) + 1  # (as the replay source refuses it)
                continue
            stamp = int(msg.get("timestamp") or t_log)
            if last is not None:
                if stamp <= last[0] + RELOGGED_NS and np.array_equal(depth, last[1], equal_nan=True):
                    # the bridge logs its held frame at every tick, each time stamped with its capture instant
                    self.skipped["logged again"] = self.skipped.get("logged again", 0) + 1
                    continue
                if stamp < last[0]:
                    self.skipped["out of order"] = self.skipped.get("out of order", 0) + 1
                    continue
            last = (stamp, depth)
            yield Frame(stamp, depth)

    @property
    def note(self) -> str | None:
        if not self.skipped:
            return None
        return "frames left out: " + ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) + (
            " (a frame the bridge logged again at a later tick, with the same capture stamp, is one capture)"
            if "logged again" in self.skipped else "")


def _log_intrinsics(log, size: tuple[int, int], path: Path):
    """The intrinsics of a log's depth frames: dprl-camera's own record (exact), else the /camera/calibration of
    their size (K), else the "camera" metadata's field of view."""
    from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics

    width, height = size
    try:
        rec = json.loads(log.metadata.get("dprl_camera", {})["image_intrinsics"])
        intr = Intrinsics(int(rec["width"]), int(rec["height"]), float(rec["fx"]), float(rec["fy"]),
                          float(rec["cx"]), float(rec["cy"]))
        if (intr.width, intr.height) == size:
            return intr
    except (KeyError, ValueError, TypeError, CameraMismatch):
        pass
    for _, cal in reversed(log.messages("/camera/calibration")):
        try:
            k = [float(v) for v in cal["K"]]
            if (int(cal["width"]), int(cal["height"])) == size and len(k) == 9:
                return Intrinsics(width, height, k[0], k[4], k[2], k[5])
        except (KeyError, ValueError, TypeError, CameraMismatch):
            continue
    camera = log.metadata.get("camera", {})
    try:
        hfov, vfov = float(camera["hfov_deg"]), float(camera["vfov_deg"])
        fx = (width / 2) / math.tan(math.radians(hfov) / 2)
        fy = (height / 2) / math.tan(math.radians(vfov) / 2)
        return Intrinsics(width, height, fx, fy, (width - 1) / 2, (height - 1) / 2)
    except (KeyError, ValueError, ZeroDivisionError, CameraMismatch):
        raise UsageError(f"{path}: no camera calibration for its {width}x{height} depth frames") from None


RECORDING_STEP_S = 0.001  # a recording is played on a manual clock in these steps: its frames at their own stamps
RECORDING_IDLE_S = 60.0  # a recording that states no end is over after this much of its time without a frame


# RealSense stereo baselines by product (Intel's datasheets), where the device has no stereo_baseline option; the
# D4xx search 126 disparities (no disparity shift), so the nearest depth it measures is fx * B / 126
REALSENSE_BASELINES_M = (("D405", 0.018), ("D415", 0.055), ("D435", 0.050), ("D455", 0.095), ("D456", 0.095),
                         ("D457", 0.095))
REALSENSE_MAX_DISPARITY = 126.0


def realsense_min_range(source, intr) -> tuple[float, str] | None:
    """(metres, how) of a RealSense source's nearest measurable depth, from its device (its stereo_baseline option,
    else its product's baseline) and the depth stream's focal length; None where neither is known."""
    pipeline = getattr(source, "pipeline", None)
    if pipeline is None:
        return None
    try:
        import pyrealsense2 as rs

        dev = pipeline.get_active_profile().get_device()
        name = dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else ""
        baseline, where = None, ""
        for sensor in dev.query_sensors():
            if sensor.supports(rs.option.stereo_baseline):
                baseline, where = sensor.get_option(rs.option.stereo_baseline) / 1000.0, "its stereo_baseline"
                break
    except Exception:  # noqa: BLE001 - the SDK raises its own types; the rule then says what it cannot tell
        return None
    if not baseline:
        for product, b in REALSENSE_BASELINES_M:
            if product in name:
                baseline, where = b, f"the {product}'s"
                break
    if not baseline:
        return None
    value = intr.fx * baseline / REALSENSE_MAX_DISPARITY
    return value, (f"{name or 'RealSense'}: fx {intr.fx:.1f} px x {where} {baseline * 1000:g} mm baseline / "
                   f"{REALSENSE_MAX_DISPARITY:g} px disparity search")


class PolledStream(Stream):
    """A source of the flight bridge's interface (a camera of dprl_flight.cameras, the UDP receiver), polled for new
    captures. A live source ends when `timeout` wall seconds pass without a frame. A recording is played at its
    recorded pace on a ManualClock advanced RECORDING_STEP_S per poll (no wall time waited), so that each frame's
    stamp is its recorded capture time; it ends when the source says so (`ended`, `finished`)."""

    def __init__(self, spec: str, source, kind: str, intrinsics, clock=None):
        self.spec, self.source, self.kind, self.intrinsics = spec, source, kind, intrinsics
        self.clock = clock  # the ManualClock a recording plays on
        self.stalled: float | None = None  # seconds without a frame that ended a live stream
        for name in ("min_range_m", "min_range"):
            value = getattr(source, name, None)
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.min_range_m, self.min_range_why = float(value), f"the source's {name}"
                break
        else:
            found = realsense_min_range(source, intrinsics)
            if found is not None:
                self.min_range_m, self.min_range_why = found
        max_range = getattr(source, "max_range", None)
        self.no_return = float(max_range) if isinstance(max_range, (int, float)) else None

    def _over(self, idle_s: float) -> bool:
        for name in ("ended", "finished"):
            value = getattr(self.source, name, None)
            if isinstance(value, bool):
                return value
        return idle_s > RECORDING_IDLE_S

    def frames(self, timeout: float, stop=lambda: False) -> Iterator[Frame]:
        last_t = None
        waited_since = time.monotonic()
        idle_s = 0.0
        while not stop():
            if self.clock is not None:
                self.clock.advance(RECORDING_STEP_S)
            frame = self.source.latest(None)
            if frame is None or frame.t == last_t:
                if self.kind == "recording":
                    idle_s += RECORDING_STEP_S
                    if self._over(idle_s):
                        if last_t is None:
                            raise UsageError(f"{self.spec}: no depth frames")
                        return
                    continue
                waited = time.monotonic() - waited_since
                if waited > timeout:
                    self.stalled = waited
                    if last_t is None:
                        raise UsageError(f"{self.spec}: no depth frame in {timeout:g} s")
                    return
                time.sleep(0.001)
                continue
            idle_s = 0.0
            waited_since = time.monotonic()
            last_t = frame.t
            raw = getattr(self.source, "last_raw", None)
            depth = np.array(raw if raw is not None else frame.depth_m, dtype=np.float32)
            arrival = getattr(frame, "t_arrival", None) if self.kind == "live" else None
            yield Frame(int(round(frame.t * 1e9)), depth,
                        None if arrival is None else int(round(arrival * 1e9)))

    def close(self) -> None:
        self.source.close()


def _about(spec: str, exc: BaseException) -> str:
    """A source's error, naming the source once (dprl-fly's sources word theirs as `--depth SPEC: ...`)."""
    text = str(exc)
    if text.startswith("--depth "):
        text = text[len("--depth "):]
    return text if spec in text else f"{spec}: {text}"


def open_stream(spec: str, cfg=None) -> Stream:
    """The Stream a SOURCE names; UsageError (one line) for one that cannot be opened. `cfg`: the policy's Config
    (the UDP datagrams' image size; default: the default config's camera)."""
    from dprl_flight.cameras import is_camera_spec, open_camera
    from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics

    if spec == "sim":
        raise UsageError("sim renders a world at a pose, it is not a camera: dprl-camera takes a camera, a recording "
                         f"or a flight log ({SOURCES})")
    if spec.startswith("replay:"):
        path = spec.split(":", 1)[1]
        if not path:
            raise UsageError(f"{spec!r}: expected replay:FILE.mcap")
        return ReplayStream(spec, path)
    if spec.endswith(".mcap") and ":" not in spec.split("/")[0]:
        return ReplayStream(spec, spec)
    if spec.startswith("udp:"):
        from dprl_flight.config import Config
        from dprl_flight.fly.depth import make_depth_source

        cfg = cfg or Config()
        try:
            source = make_depth_source(spec, cfg, None)
        except (ValueError, OSError) as exc:
            raise UsageError(_about(spec, exc)) from None
        stream = PolledStream(spec, source, "live", Intrinsics.of_contract(cfg.camera))
        stream.note = (f"UDP frames come already resized to the policy's camera ({cfg.camera.width}x"
                       f"{cfg.camera.height} px): their intrinsics are taken to be its, not measured")
        return stream
    if is_camera_spec(spec):
        from dprl_flight.fly.clock import ManualClock

        kind = "live" if spec == "realsense" or spec.startswith("realsense:") else "recording"
        clock = ManualClock() if kind == "recording" else None
        try:
            source = open_camera(spec, None, clock=clock, pace="recorded")
        except ImportError as exc:
            raise UsageError(f"{spec}: {exc} (pip install pyrealsense2 rosbags, or pip install -e . in this "
                             f"repository; pyrealsense2 needs libusb-1.0: apt install libusb-1.0-0)") from None
        except (CameraMismatch, ValueError, OSError, RuntimeError) as exc:
            raise UsageError(_about(spec, exc)) from None
        try:
            source.warm_up()
        except (ValueError, OSError, RuntimeError) as exc:
            source.close()
            raise UsageError(_about(spec, exc)) from None
        return PolledStream(spec, source, kind, source.intrinsics, clock)
    raise UsageError(f"unknown source {spec!r}: expected {SOURCES}")


# ------------------------------------------------------------------------------------------------ statistics

HIST_EDGES = (0.0, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0)
NEAR_QUANTILE = 0.001  # a frame's nearest valid depth: this quantile of its valid pixels (no single speck)


def valid_mask(depth: np.ndarray, no_return: float | None) -> np.ndarray:
    """Pixels with a depth: finite, > 0 and nearer than `no_return` (a flight log's max_range) when known."""
    ok = np.isfinite(depth) & (depth > 0)
    if no_return is not None:
        ok &= depth < np.float32(no_return)
    return ok


@dataclass
class Stats:
    no_return: float | None
    stamps_ns: list[int] = field(default_factory=list)
    arrival_lag_s: list[float] = field(default_factory=list)
    pixels: int = 0
    valid: int = 0
    fill_per_frame: list[float] = field(default_factory=list)
    hist: np.ndarray = field(default_factory=lambda: np.zeros(len(HIST_EDGES), np.int64))  # last bin: beyond
    nearest_m: float | None = None  # the nearest per-frame NEAR_QUANTILE depth
    min_valid_m: float | None = None
    max_valid_m: float | None = None
    shape: tuple[int, int] | None = None

    def add(self, frame: Frame) -> None:
        d = frame.depth
        self.shape = d.shape
        self.stamps_ns.append(frame.t_ns)
        if frame.t_arrival_ns is not None:
            self.arrival_lag_s.append((frame.t_arrival_ns - frame.t_ns) / 1e9)
        ok = valid_mask(d, self.no_return)
        values = d[ok]
        self.pixels += d.size
        self.valid += values.size
        self.fill_per_frame.append(values.size / d.size if d.size else 0.0)
        if values.size:
            idx = np.searchsorted(np.asarray(HIST_EDGES[1:], np.float32), values, side="right")
            self.hist += np.bincount(idx, minlength=len(HIST_EDGES))
            k = int(NEAR_QUANTILE * values.size)
            near = float(np.partition(values, k)[k])
            self.nearest_m = near if self.nearest_m is None else min(self.nearest_m, near)
            lo, hi = float(values.min()), float(values.max())
            self.min_valid_m = lo if self.min_valid_m is None else min(self.min_valid_m, lo)
            self.max_valid_m = hi if self.max_valid_m is None else max(self.max_valid_m, hi)

    @property
    def frames(self) -> int:
        return len(self.stamps_ns)

    def timing(self) -> dict:
        """rate_hz, mean period, jitter (std of the intervals), largest gap, from the capture stamps."""
        t = np.asarray(self.stamps_ns, dtype=np.int64)
        out = {"frames": int(t.size), "rate_hz": None, "period_ms": None, "jitter_ms": None, "max_gap_ms": None,
               "duration_s": None, "stamps_back": 0}
        if t.size >= 2:
            dt = np.diff(t) / 1e6
            span = (t.max() - t.min()) / 1e9
            out.update(duration_s=float(span), period_ms=float(dt.mean()), jitter_ms=float(dt.std()),
                       max_gap_ms=float(dt.max()), stamps_back=int(np.count_nonzero(dt <= 0)),
                       rate_hz=float((t.size - 1) / span) if span > 0 else None)
        if self.arrival_lag_s:
            lag = np.asarray(self.arrival_lag_s)
            out.update(latency_ms_mean=float(lag.mean() * 1e3), latency_ms_max=float(lag.max() * 1e3))
        return out

    def histogram(self) -> list[dict]:
        total = max(self.valid, 1)
        rows = []
        for i, n in enumerate(self.hist):
            lo = HIST_EDGES[i]
            hi = HIST_EDGES[i + 1] if i + 1 < len(HIST_EDGES) else None
            rows.append({"from_m": lo, "to_m": hi, "pixels": int(n), "share": float(n) / total})
        return rows

    def summary(self) -> dict:
        return {"frames": self.frames, "fill_rate": self.valid / self.pixels if self.pixels else None,
                "fill_rate_min": min(self.fill_per_frame) if self.fill_per_frame else None,
                "nearest_valid_m": self.nearest_m, "min_valid_m": self.min_valid_m,
                "max_valid_m": self.max_valid_m, "no_return_m": self.no_return}


def collect(stream: Stream, frames: int | None, duration: float | None, timeout: float, desc: str,
            on_frame=None) -> tuple[Stats, bool]:
    """Read up to `frames` frames (or `duration` seconds of capture time) into Stats, with a progress bar;
    on_frame(frame) for each. (stats, interrupted): Ctrl-C stops it between two frames and keeps what was read (a
    second Ctrl-C interrupts at once, for a source that blocks)."""
    import signal

    from tqdm import tqdm

    stats = Stats(stream.no_return)
    stop = threading.Event()
    previous = None

    def on_sigint(signum, frame_):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, on_sigint)
    bar = tqdm(total=frames, desc=desc, unit="frame", disable=None, file=sys.stderr, leave=False)
    interrupted = False
    it = stream.frames(timeout, stop.is_set)
    t0 = None
    try:
        for frame in it:
            if t0 is None:
                t0 = frame.t_ns
            if duration is not None and (frame.t_ns - t0) / 1e9 > duration:
                break
            stats.add(frame)
            if on_frame is not None:
                on_frame(frame)
            bar.update(1)
            if (frames is not None and stats.frames >= frames) or stop.is_set():
                break
    except KeyboardInterrupt:
        stop.set()
    finally:
        interrupted = stop.is_set()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        bar.close()
        it.close()
    return stats, interrupted


# ------------------------------------------------------------------------------------------------ the policy


def load_policy(spec):
    """PolicyRuntime of --policy (a path, or a shipped model's name); UsageError for one that does not load."""
    from dprl_flight.policy.runtime import ContractError, PolicyRuntime

    try:
        return PolicyRuntime(spec)
    except (ContractError, OSError, ValueError) as exc:
        text = str(exc)
        raise UsageError(text if str(spec) in text else f"{spec}: {text}") from None


def policy_view(raw: np.ndarray, reprojector, max_range: float) -> np.ndarray:
    """What the policy sees of a raw frame: reprojected into its camera, in the bridge's depth convention, then the
    runtime's own encoding (uint8, near = 255, no data = 0)."""
    from dprl_flight.fly.depth import conventional_depth
    from dprl_flight.observation import encode_depth, sensor_depth

    depth, _ = conventional_depth(reprojector(raw), max_range)
    return encode_depth(sensor_depth(depth)[0], max_range)


def contract_min_range(cfg) -> tuple[float, str]:
    """(metres, why): the nearest depth the policy needs measured; see the epilog's `minimum range`."""
    from dprl_flight.sim.noise import stereo_min_range

    cam = cfg.camera
    a, b = math.radians(cam.hfov_deg / 2), math.radians(cam.vfov_deg / 2)
    corner = 1.0 / math.sqrt(1.0 + math.tan(a) ** 2 + math.tan(b) ** 2)
    crash = float(cfg.reward.crash_distance)
    need = crash * corner
    why = f"crash distance {crash:g} m at the corner of its {cam.hfov_deg:.1f} x {cam.vfov_deg:.1f} deg view"
    if cam.stereo_baseline > 0:
        stereo = stereo_min_range(cam)
        if stereo > need:
            need, why = stereo, f"its stereo minimum range f*B/max_disparity"
    return need, why


# ------------------------------------------------------------------------------------------------ check


@dataclass
class Verdict:
    rule: str
    verdict: str  # PASS, FAIL, UNKNOWN
    detail: str
    values: dict = field(default_factory=dict)

    def line(self) -> str:
        return f"{self.rule:<14} {self.verdict:<7} {self.detail}"


def _fov_text(intr) -> str:
    left, right, up, down = intr.fov_deg
    return f"left {left:.1f}, right {right:.1f}, up {up:.1f}, down {down:.1f} deg"


def check_rules(intr, stats: Stats, cfg, fly, min_range_m: float | None, stalled: float | None,
                min_range_why: str = "") -> list[Verdict]:
    from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics, Reprojector, describe_contract

    cam = cfg.camera
    contract = Intrinsics.of_contract(cam)
    out = []
    # field of view
    try:
        Reprojector(intr, cam)
        out.append(Verdict("field of view", "PASS",
                           f"the camera's {intr.hfov_deg:.1f} x {intr.vfov_deg:.1f} deg ({_fov_text(intr)}) covers "
                           f"the policy's {cam.hfov_deg:.1f} x {cam.vfov_deg:.1f} deg ({_fov_text(contract)})",
                           {"camera_deg": list(intr.fov_deg), "policy_deg": list(contract.fov_deg)}))
    except CameraMismatch as exc:
        out.append(Verdict("field of view", "FAIL",
                           f"{exc}; half-angles: camera {_fov_text(intr)}, policy {_fov_text(contract)}",
                           {"camera_deg": list(intr.fov_deg), "policy_deg": list(contract.fov_deg)}))
    # minimum range
    need, why = contract_min_range(cfg)
    values = {"needed_m": need, "camera_min_range_m": min_range_m, "nearest_valid_m": stats.nearest_m}
    if min_range_m is not None:
        ok = min_range_m <= need
        out.append(Verdict("minimum range", "PASS" if ok else "FAIL",
                           f"the camera measures from {min_range_m:.2f} m (its minimum range: "
                           f"{min_range_why or 'as the source states it'}) "
                           f"{'<=' if ok else '>'} {need:.2f} m the policy needs ({why})", values))
    elif stats.nearest_m is not None and stats.nearest_m <= need:
        out.append(Verdict("minimum range", "PASS",
                           f"valid depth as near as {stats.nearest_m:.2f} m in {stats.frames} frames <= {need:.2f} m "
                           f"the policy needs ({why})", values))
    else:
        seen = "no valid depth" if stats.nearest_m is None else f"nothing nearer than {stats.nearest_m:.2f} m"
        out.append(Verdict("minimum range", "UNKNOWN",
                           f"{seen} in {stats.frames} frames, and the source states no minimum range: cannot tell "
                           f"whether it measures down to the {need:.2f} m the policy needs ({why}); record "
                           f"something nearer, or check the live camera", values))
    # resolution
    cam_h, cam_v = intr.width / intr.hfov_deg, intr.height / intr.vfov_deg
    pol_h, pol_v = cam.width / cam.hfov_deg, cam.height / cam.vfov_deg
    ok = cam_h >= pol_h and cam_v >= pol_v
    out.append(Verdict("resolution", "PASS" if ok else "FAIL",
                       f"the camera's {cam_h:.2f} x {cam_v:.2f} px/deg ({intr.width}x{intr.height} px) "
                       f"{'>=' if ok else '<'} the policy's {pol_h:.2f} x {pol_v:.2f} px/deg "
                       f"({describe_contract(cam)})",
                       {"camera_px_per_deg": [cam_h, cam_v], "policy_px_per_deg": [pol_h, pol_v]}))
    # rate
    t = stats.timing()
    rate, gap = t["rate_hz"], t["max_gap_ms"]
    values = {"rate_hz": rate, "max_gap_ms": gap, "needed_rate_hz": fly.rate_hz,
              "depth_max_age_ms": fly.depth_max_age * 1e3}
    if stalled is not None:
        out.append(Verdict("rate", "FAIL", f"no frame for {stalled:.1f} s after {stats.frames} frames "
                                           f"(>= depth_max_age {fly.depth_max_age * 1e3:.0f} ms)", values))
    elif rate is None:
        out.append(Verdict("rate", "UNKNOWN", f"{stats.frames} frame{'s' * (stats.frames != 1)} with distinct "
                                              f"stamps: no rate to measure (needs >= 2)", values))
    else:
        ok_rate = rate >= fly.rate_hz * 0.99
        ok_gap = gap < fly.depth_max_age * 1e3
        out.append(Verdict("rate", "PASS" if ok_rate and ok_gap else "FAIL",
                           f"{rate:.1f} Hz {'>=' if ok_rate else '<'} the bridge's {fly.rate_hz:g} Hz, largest gap "
                           f"{gap:.0f} ms {'<' if ok_gap else '>='} depth_max_age {fly.depth_max_age * 1e3:.0f} ms "
                           f"(jitter {t['jitter_ms']:.1f} ms, {stats.frames} frames)", values))
    return out


# ------------------------------------------------------------------------------------------------ commands


def _load_fly(args):
    from dprl_flight.config import ConfigError, FlightConfig, load_config

    try:
        return load_config(args.config, args.overrides, cls=FlightConfig).fly
    except ConfigError as exc:
        raise UsageError(str(exc)) from None


def _write_json(path: Path | None, data: dict) -> None:
    if path is None:
        return
    text = json.dumps(data, indent=1, default=float) + "\n"
    if str(path) == "-":
        (_JSON_STDOUT[0] or sys.stdout).write(text)
        return
    try:
        path.write_text(text)
    except OSError as exc:
        raise UsageError(f"{path}: cannot write ({exc.strerror or exc})") from None


def _intrinsics_dict(intr) -> dict:
    return {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
            "hfov_deg": intr.hfov_deg, "vfov_deg": intr.vfov_deg, "fov_deg": list(intr.fov_deg)}


def cmd_list(args) -> int:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise UsageError(f"pyrealsense2 does not load ({exc}): pip install pyrealsense2 (Intel's RealSense SDK; "
                         f"on Linux it needs libusb-1.0: apt install libusb-1.0-0)") from None
    devices = []
    try:
        for dev in rs.context().query_devices():
            devices.append(_device_info(rs, dev))
    except RuntimeError as exc:
        raise UsageError(f"the RealSense SDK cannot list devices: {exc}") from None
    if not devices:
        print("no RealSense device connected")
    for d in devices:
        print(f"{d['name']}  serial {d['serial']}  firmware {d['firmware']}  USB {d['usb']}  "
              f"(--depth realsense:{d['serial']})")
        for s in d["depth_streams"]:
            fov = f", {s['hfov_deg']:.1f} x {s['vfov_deg']:.1f} deg" if s.get("hfov_deg") else ""
            rates = ", ".join(f"{r:g}" for r in s["fps"])
            print(f"  depth {s['width']}x{s['height']} {s['format']} at {rates} Hz{fov}")
    _write_json(args.json_out, {"devices": devices})
    return EXIT_OK


def _device_info(rs, dev) -> dict:
    from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics

    def info(key):
        try:
            return dev.get_info(key) if dev.supports(key) else ""
        except RuntimeError:
            return ""

    streams: dict[tuple, dict] = {}
    for sensor in dev.query_sensors():
        for p in sensor.get_stream_profiles():
            if p.stream_type() != rs.stream.depth:
                continue
            v = p.as_video_stream_profile()
            key = (v.width(), v.height(), str(p.format()).split(".")[-1])
            s = streams.setdefault(key, {"width": key[0], "height": key[1], "format": key[2], "fps": []})
            if p.fps() not in s["fps"]:
                s["fps"].append(p.fps())
            if "hfov_deg" not in s:
                try:
                    i = v.get_intrinsics()
                    intr = Intrinsics(i.width, i.height, float(i.fx), float(i.fy), float(i.ppx), float(i.ppy))
                    s["hfov_deg"], s["vfov_deg"] = intr.hfov_deg, intr.vfov_deg
                except (RuntimeError, CameraMismatch):
                    pass
    for s in streams.values():
        s["fps"].sort(reverse=True)
    return {"name": info(rs.camera_info.name), "serial": info(rs.camera_info.serial_number),
            "firmware": info(rs.camera_info.firmware_version), "usb": info(rs.camera_info.usb_type_descriptor),
            "product_line": info(rs.camera_info.product_line),
            "depth_streams": sorted(streams.values(), key=lambda s: (-s["width"], -s["height"]))}


def _default_frames(stream: Stream, frames: int | None) -> int | None:
    """A live source without --frames: 100 frames; a recording: all of it."""
    return frames if frames is not None or stream.kind == "recording" else 100


def cmd_inspect(args) -> int:
    runtime = load_policy(args.policy) if args.policy is not None else None
    from dprl_flight.cameras.reproject import CameraMismatch, Reprojector, describe_contract
    from dprl_flight.config import Config

    cfg = runtime.cfg if runtime is not None else Config()
    stream = open_stream(args.source, cfg)
    last: list[Frame] = []

    def keep_last(frame: Frame) -> None:
        last[:] = [frame]

    try:
        stats, interrupted = collect(stream, _default_frames(stream, args.frames), None, args.timeout, "inspect",
                                     on_frame=keep_last)
    finally:
        stream.close()
    if not stats.frames:
        raise UsageError(f"{args.source}: no depth frames")
    intr = stream.intrinsics
    t = stats.timing()
    s = stats.summary()
    lines = [f"source        {args.source} ({stream.kind})",
             f"intrinsics    {intr.describe()}",
             f"field of view {intr.hfov_deg:.1f} x {intr.vfov_deg:.1f} deg ({_fov_text(intr)})"]
    if stream.note:
        lines.append(f"note          {stream.note}")
    shape_ok = stats.shape == (intr.height, intr.width)
    if not shape_ok:
        lines.append(f"WARNING       frames are {stats.shape[1]}x{stats.shape[0]} px, the intrinsics say "
                     f"{intr.width}x{intr.height}")
    if t["rate_hz"] is not None:
        lines.append(f"rate          {t['rate_hz']:.2f} Hz over {t['frames']} frames, {t['duration_s']:.2f} s "
                     f"(period {t['period_ms']:.1f} ms, jitter {t['jitter_ms']:.2f} ms, largest gap "
                     f"{t['max_gap_ms']:.1f} ms" + (f", {t['stamps_back']} stamps not increasing" if t["stamps_back"]
                                                    else "") + ")")
    else:
        lines.append(f"rate          - ({t['frames']} frame{'s' * (t['frames'] != 1)}: needs >= 2)")
    if "latency_ms_mean" in t:
        lines.append(f"latency       {t['latency_ms_mean']:.1f} ms mean, {t['latency_ms_max']:.1f} ms max "
                     f"(capture to arrival)")
    nr = f"; at or beyond {stream.no_return:g} m counts as no return" if stream.no_return is not None else ""
    lines.append(f"fill rate     {100 * s['fill_rate']:.1f} % valid pixels (worst frame "
                 f"{100 * s['fill_rate_min']:.1f} %; valid: finite, > 0{nr})")
    if s["nearest_valid_m"] is not None:
        lines.append(f"range         {s['min_valid_m']:.3f} .. {s['max_valid_m']:.3f} m valid; nearest (0.1 % "
                     f"quantile of a frame) {s['nearest_valid_m']:.3f} m")
    lines.append("histogram     (share of valid pixels)")
    for row in stats.histogram():
        label = (f"{row['from_m']:5.2f} - {row['to_m']:5.2f} m" if row["to_m"] is not None
                 else f"     >= {row['from_m']:5.2f} m")
        lines.append(f"  {label}  {100 * row['share']:5.1f} %  {'#' * int(round(40 * row['share']))}")
    view = None
    cam = cfg.camera
    try:
        reprojector = Reprojector(intr, cam)
        view_line = f"policy view   {describe_contract(cam)}: covered"
    except CameraMismatch as exc:
        reprojector = None
        view_line = f"policy view   {exc}"
    lines.append(view_line + ("" if runtime is not None else " (the default paper camera; --policy for a model's)"))
    if reprojector is not None and last and shape_ok:
        view = policy_view(last[0].depth, reprojector, cam.max_range)
    if interrupted:
        lines.append(f"(stopped by Ctrl-C after {stats.frames} frames)")
    print("\n".join(lines))
    if args.png is not None:
        _png(args.png, last[0].depth, stream.no_return, view, cam, intr, args.source, view_line)
        print(f"wrote {args.png}")
    _write_json(args.json_out, {"source": args.source, "kind": stream.kind, "intrinsics": _intrinsics_dict(intr),
                                "timing": t, "depth": s, "histogram": stats.histogram(),
                                "policy_camera": {"width": cam.width, "height": cam.height, "hfov_deg": cam.hfov_deg,
                                                  "vfov_deg": cam.vfov_deg, "max_range": cam.max_range,
                                                  "covered": reprojector is not None},
                                "policy": None if runtime is None else str(runtime.path)})
    return EXIT_OK


def _png(path: Path, raw: np.ndarray, no_return, view, cam, intr, source: str, view_line: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = valid_mask(raw, no_return)
    shown = np.where(ok, raw, np.nan)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axes[0]
    cmap = plt.get_cmap("turbo").with_extremes(bad="black")
    # each panel angle-true: a pixel drawn as tall as the degrees it spans against its width's
    im = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=float(np.nanmax(shown)) if ok.any() else 1.0,
                   interpolation="nearest", aspect=(intr.vfov_deg / intr.height) / (intr.hfov_deg / intr.width))
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="m (black: no data)")
    ax.set_title(f"raw: {intr.width}x{intr.height} px, {intr.hfov_deg:.1f} x {intr.vfov_deg:.1f} deg", fontsize=9)
    ax = axes[1]
    if view is not None:
        ax.imshow(view, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
                  aspect=(cam.vfov_deg / cam.height) / (cam.hfov_deg / cam.width))
        ax.set_title(f"policy: {cam.width}x{cam.height} px, {cam.hfov_deg:.1f} x {cam.vfov_deg:.1f} deg, uint8 "
                     f"(near = 255, {cam.max_range:g} m and no data = 0)", fontsize=9)
    else:
        ax.text(0.5, 0.5, view_line.split("   ", 1)[-1], ha="center", va="center", wrap=True, fontsize=9)
        ax.set_axis_off()
    fig.suptitle(source, fontsize=10)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise UsageError(f"{path}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)


def cmd_check(args) -> int:
    runtime = load_policy(args.policy)
    fly = _load_fly(args)
    stream = open_stream(args.source, runtime.cfg)
    try:
        stats, interrupted = collect(stream, _default_frames(stream, args.frames), None, args.timeout, "check")
    finally:
        stream.close()
    if not stats.frames:
        raise UsageError(f"{args.source}: no depth frames")
    from dprl_flight.cameras.reproject import describe_contract
    from dprl_flight.sim.noise import stereo_min_range

    cam = runtime.cfg.camera
    verdicts = check_rules(stream.intrinsics, stats, runtime.cfg, fly, stream.min_range_m,
                           getattr(stream, "stalled", None), stream.min_range_why)
    stereo = f", stereo minimum range {stereo_min_range(cam):.2f} m" if cam.stereo_baseline > 0 else ""
    print(f"camera  {args.source}: {stream.intrinsics.describe()}, {stats.frames} frames")
    print(f"policy  {runtime.path}: {describe_contract(cam)}, max range {cam.max_range:g} m{stereo}; "
          f"bridge {fly.rate_hz:g} Hz, depth_max_age {fly.depth_max_age:g} s")
    if stream.note:
        print(f"note    {stream.note}")
    for v in verdicts:
        print(v.line())
    failed = [v.rule for v in verdicts if v.verdict == "FAIL"]
    unknown = [v.rule for v in verdicts if v.verdict == "UNKNOWN"]
    if failed:
        code, text = EXIT_FAIL, f"FAIL: the camera does not satisfy the policy's contract ({', '.join(failed)})"
    elif unknown:
        code, text = EXIT_UNDECIDED, f"UNKNOWN: no rule failed, undecided: {', '.join(unknown)}"
    else:
        code, text = EXIT_OK, "PASS: the camera satisfies the policy's contract"
    if interrupted:
        text += f" (stopped by Ctrl-C after {stats.frames} frames)"
    print(text)
    _write_json(args.json_out, {"source": args.source, "policy": str(runtime.path), "verdict": text.split(":")[0],
                                "exit_status": code, "rules": [v.__dict__ for v in verdicts],
                                "intrinsics": _intrinsics_dict(stream.intrinsics), "timing": stats.timing(),
                                "depth": stats.summary()})
    return code


def cmd_record(args) -> int:
    from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics, Reprojector
    from dprl_flight.config import CameraConfig
    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.fly.depth import conventional_depth

    runtime = load_policy(args.policy) if args.policy is not None else None
    stream = open_stream(args.source, runtime.cfg if runtime is not None else None)
    try:
        if isinstance(stream, ReplayStream) and stream.path.resolve() == args.out.resolve():
            raise UsageError(f"--out {args.out}: is the source itself")
        intr = stream.intrinsics
        metadata = {}
        if runtime is not None:
            from dprl_flight.fly.bridge import policy_metadata

            cam = runtime.cfg.camera
            try:
                reprojector = Reprojector(intr, cam)
            except CameraMismatch as exc:
                raise UsageError(f"cannot record for {runtime.path}: {exc}") from None
            metadata.update(policy_metadata(runtime.path, runtime.contract))
            image_intr = Intrinsics.of_contract(cam)
            max_range = float(cam.max_range)
        else:
            reprojector = None
            image_intr = intr
            max_range = float(args.max_range)
            # the log's camera record (its /camera/calibration, Foxglove's view) from the raw field of view: the
            # capture aspect chosen so that the vertical field of view is the camera's to ~0.01 deg
            ratio = math.tan(math.radians(intr.vfov_deg) / 2) / math.tan(math.radians(intr.hfov_deg) / 2)
            cam = CameraConfig(width=intr.width, height=intr.height, hfov_deg=intr.hfov_deg, capture_width=10000,
                               capture_height=max(1, round(10000 * ratio)), max_range=max_range)
        metadata["dprl_camera"] = {
            "tool": f"{PROG} record", "source": args.source, "frames": "policy" if runtime is not None else "raw",
            "source_intrinsics": json.dumps(_intrinsics_dict(intr)),
            "image_intrinsics": json.dumps(_intrinsics_dict(image_intr)),
            "max_range_m": repr(max_range)}
        if stream.min_range_m is not None:
            metadata["dprl_camera"]["min_range_m"] = repr(stream.min_range_m)
            metadata["dprl_camera"]["min_range_why"] = f"recorded from {args.source}: {stream.min_range_why}"
        try:
            writer = FlightLogWriter(args.out, metadata=metadata)
        except OSError as exc:
            raise UsageError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None
        # a recording keeps its stamps; a live camera's (monotonic clock) are put on the wall clock at its first
        # frame, intervals unchanged
        keep = isinstance(stream, ReplayStream)
        offset: list[int] = []
        started = [False]

        def write(frame: Frame) -> None:
            if not offset:
                offset.append(0 if keep else time.time_ns() - frame.t_ns)
            t = frame.t_ns + offset[0]
            if not started[0]:
                writer.camera(t, cam)
                started[0] = True
            if frame.depth.shape != (intr.height, intr.width):
                raise UsageError(f"{args.source}: a depth frame of {frame.depth.shape[1]}x{frame.depth.shape[0]} px "
                                 f"from a camera that said {intr.width}x{intr.height}")
            depth = frame.depth if reprojector is None else reprojector(frame.depth)
            writer.depth(t, conventional_depth(depth, max_range)[0])

        try:
            stats, interrupted = collect(stream, args.frames, args.duration,
                                         args.timeout, "record", on_frame=write)
        finally:
            writer.close()
    finally:
        stream.close()
    if not stats.frames:
        raise UsageError(f"{args.source}: no depth frames (nothing recorded; {args.out} holds none)")
    t = stats.timing()
    rate = f" at {t['rate_hz']:.1f} Hz" if t["rate_hz"] else ""
    what = (f"reprojected into {runtime.path}'s camera ({cam.width}x{cam.height} px)" if runtime is not None
            else f"raw ({intr.width}x{intr.height} px)")
    stalled = getattr(stream, "stalled", None)
    print(f"wrote {args.out}: {stats.frames} frames{rate}, {what}"
          + (" (stopped by Ctrl-C; everything read so far is kept)" if interrupted else "")
          + (f" (the source sent no frame for {stalled:.1f} s)" if stalled is not None else ""))
    return EXIT_OK


# ------------------------------------------------------------------------------------------------ the parser


def build_parser() -> argparse.ArgumentParser:
    from dprl_flight.policy.runtime import policy_path

    p = CliParser(prog=PROG, description="Depth cameras for dprl-fly: list RealSense cameras, inspect a source, "
                                         "record it as a flight log, check it against a policy's contract.",
                  epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, metavar="{list,inspect,record,check}")

    def source_args(q, frames_help: str):
        q.add_argument("source", metavar="SOURCE", help=f"the depth source: {SOURCES}")
        q.add_argument("--frames", type=positive_int, help=frames_help)
        q.add_argument("--timeout", type=positive_number, default=5.0,
                       help="seconds a live source may go without a frame before it is given up (default 5)")

    policy_help = "an exported model (dprl-export onnx), or `pretrained` (models/README.md)"
    q = sub.add_parser("list", help="connected RealSense devices: serial, firmware, USB, depth streams",
                       description="Connected RealSense devices (pyrealsense2): name, serial, firmware, USB type and "
                                   "their depth stream profiles. Exit 0, also when none is connected.")
    q.add_argument("--json", dest="json_out", type=Path, metavar="OUT.json",
                   help="also write them as JSON (- : stdout)")

    q = sub.add_parser("inspect", help="intrinsics, field of view, rate and jitter, fill rate, range histogram",
                       description="What a depth source delivers: its intrinsics and field of view, frame rate and "
                                   "jitter (capture stamps), fill rate (valid pixels), a range histogram; --png the "
                                   "last frame beside what the policy would see of it.")
    source_args(q, "frames to read (default: a recording's all, a live camera's 100)")
    q.add_argument("--policy", type=policy_path, help=f"the policy whose view --png shows: {policy_help} "
                                                      f"(default: the default config's camera)")
    q.add_argument("--png", type=Path, metavar="OUT.png", help="write the raw frame beside the policy's view")
    q.add_argument("--json", dest="json_out", type=Path, metavar="OUT.json", help="also write the numbers as JSON "
                                                                                 "(- : stdout)")

    q = sub.add_parser("record", help="record a source as a flight log (Foxglove, --depth replay:)",
                       description="Record a depth source into the flight-log schema (/camera/depth 32FC1 metres, "
                                   "/camera/depth_mm, /camera/calibration): Foxglove opens it, dprl-fly --depth "
                                   "replay: flies it, dprl-camera inspect/check read it. Ctrl-C stops and keeps "
                                   "what was written.")
    source_args(q, "stop after this many frames (default: a recording's end, a live camera's Ctrl-C)")
    q.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="the flight log to write")
    q.add_argument("--duration", type=positive_number, metavar="S", help="stop after S seconds of capture time")
    q.add_argument("--policy", type=policy_path, help=f"record the frames reprojected into this policy's camera, "
                                                      f"as dprl-fly would log them: {policy_help}")
    q.add_argument("--max-range", type=positive_number, default=50.0, metavar="M",
                   help="without --policy: depth at or beyond M metres, and no data, are stored as M (the flight "
                        "log's no-return convention; default 50, the default camera's max_range)")

    q = sub.add_parser("check", help="does the camera satisfy a policy's contract (exit 1 when not)",
                       description="Does this camera satisfy the model's contract: field of view, minimum range, "
                                   "resolution, rate. One verdict line per rule; exit 0 all pass, 1 a rule failed, "
                                   "3 undecided (see dprl-camera --help).")
    source_args(q, "frames to read (default: a recording's all, a live camera's 100)")
    q.add_argument("--policy", type=policy_path, required=True, help=policy_help)
    q.add_argument("--config", type=Path, metavar="CFG", help="flight config file with a [fly] table (rate_hz, "
                                                              "depth_max_age), as dprl-fly --config")
    q.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one fly field, e.g. --set fly.rate_hz=20 (repeatable)")
    q.add_argument("--json", dest="json_out", type=Path, metavar="OUT.json", help="also write the verdicts as JSON "
                                                                                 "(- : stdout)")
    return p


COMMANDS = {"list": cmd_list, "inspect": cmd_inspect, "record": cmd_record, "check": cmd_check}


_JSON_STDOUT: list = [None]  # with --json -: the real stdout, the text going to stderr meanwhile


def main(argv=None) -> int:
    import contextlib

    args = build_parser().parse_args(argv)
    try:
        if str(getattr(args, "json_out", None)) == "-":  # stdout is the JSON alone; the text report on stderr
            _JSON_STDOUT[0] = sys.stdout
            with contextlib.redirect_stdout(sys.stderr):
                return COMMANDS[args.command](args)
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(f"{PROG}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        _JSON_STDOUT[0] = None


if __name__ == "__main__":
    raise SystemExit(main())

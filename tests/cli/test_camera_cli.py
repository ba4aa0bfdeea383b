"""dprl-camera through its CLI (in-process main(argv), captured output): list without a device, inspect's numbers
against recordings whose answers are known (intrinsics, rate, fill rate, nearest depth), --png, record into a
flight log that read_flight_log reads and ReplayDepth replays, check's verdicts for a D435-like and a 60 deg
camera against a D435 policy contract, and bad input as one line with exit 2."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from dprl_flight.cameras.reproject import Intrinsics, Reprojector
from dprl_flight.cli.camera import EXIT_FAIL, EXIT_OK, EXIT_UNDECIDED, EXIT_USAGE, main
from dprl_flight.config import CAMERA_PRESETS, CameraConfig
from dprl_flight.flightlog.reader import read_flight_log
from dprl_flight.flightlog.writer import FlightLogWriter
from dprl_flight.fly.depth import ReplayDepth, UDP_HEADER, UDP_MAGIC, conventional_depth

PERIOD_NS = 40_000_000  # 25 Hz exactly: no rounding jitter in the stamps
T0_NS = 1_700_000_000_000_000_000


def _run(argv) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dprl-camera") and ": error: " in lines[0], err
    assert "Traceback" not in err and "usage:" not in err, err
    return lines[0]


def _camera(width: int, height: int, hfov: float, vfov: float, max_range: float) -> CameraConfig:
    """A CameraConfig whose calibration (the writer's K) is this pinhole camera: vfov by the capture aspect."""
    ratio = math.tan(math.radians(vfov) / 2) / math.tan(math.radians(hfov) / 2)
    return CameraConfig(width=width, height=height, hfov_deg=hfov, capture_width=100_000,
                        capture_height=round(100_000 * ratio), max_range=max_range)


def _scene(width: int, height: int, i: int) -> np.ndarray:
    """A camera's metres: the left quarter no data (0), a wall at 3 m, a 40 x 40 px box at 0.4 m (moving)."""
    d = np.full((height, width), 3.0, np.float32)
    d[:, : width // 4] = 0.0
    r, c = height // 2 - 20, width // 2 - 20 + i
    d[r:r + 40, c:c + 40] = 0.4
    return d


def _recording(path, width, height, hfov, vfov, frames=12, max_range=10.0, period_ns=PERIOD_NS):
    cam = _camera(width, height, hfov, vfov, max_range)
    with FlightLogWriter(path) as w:
        w.camera(T0_NS, cam)
        for i in range(frames):
            w.depth(T0_NS + i * period_ns, conventional_depth(_scene(width, height, i), max_range)[0])
    return path


@pytest.fixture(scope="module")
def d435_log(tmp_path_factory):
    """A D435-like raw recording: 848 x 480 px, 87 x 58 deg, 25 Hz, 12 frames, no data stored as 10 m."""
    return _recording(tmp_path_factory.mktemp("d435") / "d435.mcap", 848, 480, 87.0, 58.0)


@pytest.fixture(scope="module")
def narrow_log(tmp_path_factory):
    """A 60 deg camera: 640 x 480 px, 60 x 46.8 deg (square pixels), 25 Hz."""
    vfov = math.degrees(2 * math.atan(math.tan(math.radians(30)) * 480 / 640))
    return _recording(tmp_path_factory.mktemp("narrow") / "narrow.mcap", 640, 480, 60.0, vfov, frames=6)


@pytest.fixture(scope="module")
def d435_policy(tmp_path_factory):
    """An untrained actor exported with the D435 camera preset (100 x 80 px, 87 x 56.5 deg, 10 m)."""
    from dprl_flight.cli.export import main as export

    out = tmp_path_factory.mktemp("policy") / "d435.onnx"
    assert export(["onnx", "--random", "--out", str(out), "--set", 'camera="realsense_d435"']) == 0
    return out


# ------------------------------------------------------------------------------------------------ list


def test_list_without_a_device_says_so_and_exits_0(capsys, tmp_path):
    out = tmp_path / "devices.json"
    assert _run(["list", "--json", str(out)]) == EXIT_OK
    assert capsys.readouterr().out.strip() == "no RealSense device connected"
    assert json.loads(out.read_text()) == {"devices": []}


class _FakeRs:
    """The part of pyrealsense2 that `list` uses: one D435 with two depth profiles (and a colour one)."""

    class camera_info:  # noqa: N801 - the SDK's names
        name, serial_number, firmware_version, usb_type_descriptor, product_line = range(5)

    class stream:  # noqa: N801
        depth, color = "depth", "color"

    class _Intr:
        def __init__(self, w, h, f):
            self.width, self.height, self.fx, self.fy, self.ppx, self.ppy = w, h, f, f, (w - 1) / 2, (h - 1) / 2

    class _Profile:
        def __init__(self, kind, w, h, fps, f):
            self.kind, self.w, self.h, self.rate, self.f = kind, w, h, fps, f

        def stream_type(self):
            return self.kind

        def format(self):
            return "format.z16"

        def fps(self):
            return self.rate

        def as_video_stream_profile(self):
            return self

        def width(self):
            return self.w

        def height(self):
            return self.h

        def get_intrinsics(self):
            return _FakeRs._Intr(self.w, self.h, self.f)

    class _Sensor:
        def get_stream_profiles(self):
            p = _FakeRs._Profile
            return [p("depth", 848, 480, 30, 424 / math.tan(math.radians(43.5))),
                    p("depth", 848, 480, 90, 424 / math.tan(math.radians(43.5))),
                    p("depth", 640, 480, 30, 320 / math.tan(math.radians(43.5))),
                    p("color", 1920, 1080, 30, 1400.0)]

    class _Device:
        INFO = {0: "Intel RealSense D435", 1: "123456789012", 2: "5.16.0.1", 3: "3.2", 4: "D400"}

        def supports(self, key):
            return key in self.INFO

        def get_info(self, key):
            return self.INFO[key]

        def query_sensors(self):
            return [_FakeRs._Sensor()]

    class context:  # noqa: N801
        def query_devices(self):
            return [_FakeRs._Device()]


def test_list_a_connected_camera(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "pyrealsense2", _FakeRs)
    out = tmp_path / "devices.json"
    assert _run(["list", "--json", str(out)]) == EXIT_OK
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == ("Intel RealSense D435  serial 123456789012  firmware 5.16.0.1  USB 3.2  "
                        "(--depth realsense:123456789012)")
    assert lines[1] == "  depth 848x480 z16 at 90, 30 Hz, 87.0 x 56.5 deg"  # square pixels
    assert lines[2].startswith("  depth 640x480 z16 at 30 Hz") and len(lines) == 3  # no colour stream
    dev = json.loads(out.read_text())["devices"][0]
    assert dev["serial"] == "123456789012" and [s["width"] for s in dev["depth_streams"]] == [848, 640]


def test_list_without_the_sdk_says_what_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails
    assert _run(["list"]) == EXIT_USAGE
    assert "pip install pyrealsense2" in _one_error_line(capsys)


# ------------------------------------------------------------------------------------------------ inspect


def test_inspect_reports_the_known_intrinsics_rate_and_fill(d435_log, tmp_path, capsys):
    out = tmp_path / "inspect.json"
    assert _run(["inspect", f"replay:{d435_log}", "--json", str(out)]) == EXIT_OK
    text = capsys.readouterr().out
    assert "848x480 px, 87.0 x 58.0 deg" in text
    assert "25.00 Hz over 12 frames" in text and "jitter 0.00 ms" in text
    assert "fill rate     75.0 % valid pixels" in text
    r = json.loads(out.read_text())
    assert r["intrinsics"]["width"] == 848 and r["intrinsics"]["height"] == 480
    assert r["intrinsics"]["hfov_deg"] == pytest.approx(87.0, abs=1e-6)
    assert r["intrinsics"]["vfov_deg"] == pytest.approx(58.0, abs=0.01)
    assert r["timing"]["rate_hz"] == pytest.approx(25.0) and r["timing"]["jitter_ms"] == pytest.approx(0.0)
    assert r["timing"]["max_gap_ms"] == pytest.approx(40.0)
    assert r["depth"]["fill_rate"] == pytest.approx(0.75)  # the left quarter: no data (stored at max_range)
    assert r["depth"]["nearest_valid_m"] == pytest.approx(0.4) and r["depth"]["max_valid_m"] == pytest.approx(3.0)
    hist = {(row["from_m"], row["to_m"]): row["share"] for row in r["histogram"]}
    box = 40 * 40 / (636 * 480)
    assert hist[(0.25, 0.5)] == pytest.approx(box) and hist[(3.0, 5.0)] == pytest.approx(1 - box)
    assert not r["policy_camera"]["covered"]  # the default paper camera (120 deg) is wider than a D435


def test_inspect_a_flight_log_counts_each_capture_once(tmp_path, capsys):
    """dprl-fly logs its held frame at every 10 Hz tick with the frame's capture instant: a 5 Hz camera's frames
    each come twice (the second a tick later, the same stamp to within rounding); a frame stamped before the last
    one is left out as the replay source leaves it out."""
    path = tmp_path / "flight.mcap"
    with FlightLogWriter(path) as w:
        w.camera(T0_NS, _camera(100, 80, 87.0, 56.5, 10.0))
        for k in range(6):
            capture = T0_NS + k * 200_000_000
            frame = conventional_depth(_scene(100, 80, k), 10.0)[0]
            w.depth(capture + 10_000_000, frame, capture_ns=capture)
            w.depth(capture + 110_000_000, frame, capture_ns=capture + 1_000)  # the next tick: the same frame
        w.depth(T0_NS + 1_300_000_000, conventional_depth(_scene(100, 80, 9), 10.0)[0], capture_ns=T0_NS)
    assert _run(["inspect", f"replay:{path}"]) == EXIT_OK
    text = capsys.readouterr().out
    assert "5.00 Hz over 6 frames" in text
    assert "frames left out: logged again 6, out of order 1" in text


def test_inspect_png_shows_the_raw_frame_beside_the_policy_view(d435_log, d435_policy, tmp_path, capsys):
    png = tmp_path / "view.png"
    assert _run(["inspect", str(d435_log), "--frames", "3", "--policy", str(d435_policy), "--png", str(png)]) == 0
    text = capsys.readouterr().out
    assert "policy view   100x80 px, 87.0 x 56.5 deg: covered" in text and "over 3 frames" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_inspect_a_udp_camera_measures_rate_and_latency(capsys):
    with UdpCamera() as cam:
        assert _run(["inspect", f"udp:127.0.0.1:{cam.port}", "--frames", "8", "--timeout", "2"]) == EXIT_OK
    text = capsys.readouterr().out
    assert "100x80 px, 120.0 x 104.8 deg" in text  # the UDP frames come at the policy's camera
    assert "taken to be its, not measured" in text
    assert "fill rate     90.0 % valid pixels" in text and "latency" in text
    rate = float(text.split("rate          ")[1].split(" Hz")[0])
    assert 15 < rate < 60


class UdpCamera:
    """A camera process on loopback: 100 x 80 float32 frames (5 m, the left tenth no data) every `period` s."""

    def __init__(self, period: float = 0.02):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.period, self.stop = period, threading.Event()
        self.thread = threading.Thread(target=self._send, daemon=True)

    def _send(self):
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        depth = np.full((80, 100), 5.0, np.float32)
        depth[:, :10] = 0.0
        while not self.stop.is_set():
            header = UDP_HEADER.pack(UDP_MAGIC, 80, 100, 1, time.monotonic_ns())
            try:
                tx.sendto(header + depth.tobytes(), ("127.0.0.1", self.port))
            except OSError:  # nobody listening yet (ICMP port unreachable)
                pass
            time.sleep(self.period)
        tx.close()

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


# ------------------------------------------------------------------------------------------------ record


def test_record_raw_keeps_frames_stamps_and_values(d435_log, tmp_path, capsys):
    out = tmp_path / "raw.mcap"
    assert _run(["record", f"replay:{d435_log}", "--out", str(out), "--frames", "5"]) == EXIT_OK
    assert f"wrote {out}: 5 frames at 25.0 Hz, raw (848x480 px)" in capsys.readouterr().out
    log = read_flight_log(out)
    assert log.complete
    images = log.depth_images()
    assert len(images) == 5
    for i, (t, img) in enumerate(images):
        assert t == T0_NS + i * PERIOD_NS
        want = conventional_depth(_scene(848, 480, i), 10.0)[0]  # the source's no data (10 m) stays 10 m
        np.testing.assert_array_equal(img, want)
    assert json.loads(log.metadata["dprl_camera"]["image_intrinsics"])["fx"] == pytest.approx(
        424 / math.tan(math.radians(43.5)))
    replay = ReplayDepth(out, max_range=10.0)
    frames = [replay.latest(None) for _ in range(6)]
    assert frames[-1] is None and all(f is not None for f in frames[:5])
    np.testing.assert_array_equal(frames[2].depth_m, images[2][1])
    # and it inspects as the source did
    assert _run(["inspect", f"replay:{out}"]) == EXIT_OK
    text = capsys.readouterr().out
    assert "848x480 px, 87.0 x 58.0 deg" in text and "25.00 Hz over 5 frames" in text


def test_record_for_a_policy_logs_what_the_bridge_would(d435_log, d435_policy, tmp_path, capsys):
    out = tmp_path / "policy.mcap"
    assert _run(["record", str(d435_log), "--out", str(out), "--policy", str(d435_policy),
                 "--duration", "0.1"]) == EXIT_OK  # 0.1 s of capture time at 25 Hz: frames at 0, 40, 80 ms
    assert "3 frames" in capsys.readouterr().out
    log = read_flight_log(out)
    assert "policy" in log.metadata and log.metadata["camera"]["width"] == "100"
    cam = CAMERA_PRESETS["realsense_d435"]
    src = Intrinsics(848, 480, 424 / math.tan(math.radians(43.5)), 240 / math.tan(math.radians(29.0)), 423.5, 239.5)
    reproject = Reprojector(src, cam)
    replay = ReplayDepth(out, max_range=cam.max_range)
    for i, (_, img) in enumerate(log.depth_images()):
        raw = conventional_depth(_scene(848, 480, i), 10.0)[0]
        want = conventional_depth(reproject(raw), cam.max_range)[0]
        assert img.shape == (80, 100)
        np.testing.assert_allclose(img, want, atol=0)
        np.testing.assert_array_equal(replay.latest(None).depth_m, want)
    assert replay.latest(None) is None


def test_ctrl_c_stops_a_live_recording_and_keeps_it(tmp_path):
    out = tmp_path / "live.mcap"
    with UdpCamera() as cam:
        proc = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.camera", "record",
                                 f"udp:127.0.0.1:{cam.port}", "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not out.exists():
            time.sleep(0.05)
        time.sleep(0.5)  # ~25 frames
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == EXIT_OK, stderr
    assert "stopped by Ctrl-C" in stdout and "Traceback" not in stderr
    n = int(stdout.split(": ")[1].split(" frames")[0])
    log = read_flight_log(out)
    assert log.complete and len(log.depth_images()) == n >= 2
    assert log.depth_images()[0][1].shape == (80, 100)


def test_record_refuses_a_camera_that_cannot_cover_the_policy(narrow_log, d435_policy, tmp_path, capsys):
    assert _run(["record", str(narrow_log), "--out", str(tmp_path / "x.mcap"), "--policy", str(d435_policy)]) == 2
    assert "does not cover the policy's field of view" in _one_error_line(capsys)


# ------------------------------------------------------------------------------------------------ check


def test_check_passes_a_d435_recording_for_the_d435_policy(d435_log, d435_policy, tmp_path, capsys):
    out = tmp_path / "check.json"
    assert _run(["check", f"replay:{d435_log}", "--policy", str(d435_policy), "--json", str(out)]) == EXIT_OK
    lines = capsys.readouterr().out.splitlines()
    verdicts = {line[:14].strip(): line[15:22].strip() for line in lines[2:6]}
    assert verdicts == {"field of view": "PASS", "minimum range": "PASS", "resolution": "PASS", "rate": "PASS"}
    assert lines[-1] == "PASS: the camera satisfies the policy's contract"
    r = json.loads(out.read_text())
    assert r["exit_status"] == 0 and [v["verdict"] for v in r["rules"]] == ["PASS"] * 4
    rng = r["rules"][1]["values"]
    assert rng["nearest_valid_m"] == pytest.approx(0.4) and rng["needed_m"] == pytest.approx(0.676, abs=1e-3)


def test_check_json_on_stdout_alone(d435_log, d435_policy, capsys):
    assert _run(["check", str(d435_log), "--policy", str(d435_policy), "--json", "-"]) == EXIT_OK
    captured = capsys.readouterr()
    r = json.loads(captured.out)  # the JSON alone; the verdict lines went to stderr
    assert r["verdict"] == "PASS" and [v["rule"] for v in r["rules"]] == ["field of view", "minimum range",
                                                                           "resolution", "rate"]
    assert "PASS: the camera satisfies the policy's contract" in captured.err


def test_check_fails_a_60_degree_camera_naming_both(narrow_log, d435_policy, capsys):
    assert _run(["check", f"replay:{narrow_log}", "--policy", str(d435_policy)]) == EXIT_FAIL
    out = capsys.readouterr().out
    fov = next(line for line in out.splitlines() if line.startswith("field of view"))
    assert "FAIL" in fov and "640x480 px, 60.0 x 46.8 deg" in fov and "100x80 px, 87.0 x 56.5 deg" in fov
    assert out.splitlines()[-1].startswith("FAIL: the camera does not satisfy the policy's contract (field of view")


def test_check_rate_and_undecided_minimum_range(tmp_path, d435_policy, capsys):
    """A 5 Hz camera fails `rate`; one whose nearest depth is 3 m cannot show its minimum range (UNKNOWN, exit 3
    when nothing else fails)."""
    slow = _recording(tmp_path / "slow.mcap", 848, 480, 87.0, 58.0, frames=4, period_ns=200_000_000)
    assert _run(["check", str(slow), "--policy", str(d435_policy)]) == EXIT_FAIL
    rate = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("rate"))
    assert "FAIL" in rate and "5.0 Hz < the bridge's 10 Hz" in rate
    far = tmp_path / "far.mcap"
    with FlightLogWriter(far) as w:
        w.camera(T0_NS, _camera(848, 480, 87.0, 58.0, 10.0))
        for i in range(3):
            w.depth(T0_NS + i * PERIOD_NS, np.full((480, 848), 3.0, np.float32))
    assert _run(["check", str(far), "--policy", str(d435_policy), "--set", "fly.rate_hz=20"]) == EXIT_UNDECIDED
    out = capsys.readouterr().out
    assert "minimum range  UNKNOWN nothing nearer than 3.00 m" in out and "bridge 20 Hz" in out


# ------------------------------------------------------------------------------------------------ camera recordings


def _z16_scene(width: int, height: int, i: int) -> np.ndarray:
    """_scene in a D435's z16 (1 mm units, 0 = no data)."""
    return np.rint(_scene(width, height, i) * 1000).astype(np.uint16)


@pytest.fixture(scope="module")
def realsense_files(tmp_path_factory):
    """RealSense SDK recordings (.db3, tests/cameras/conftest.record: a software device): a D435 stream at 848 x 480
    (87 x 58 deg as its intrinsics say, 30 fps, 10 frames) and a 60 deg camera at 640 x 480."""
    pytest.importorskip("pyrealsense2")
    from tests.cameras.conftest import record

    d = tmp_path_factory.mktemp("realsense")
    d435 = Intrinsics(848, 480, 424 / math.tan(math.radians(43.5)), 240 / math.tan(math.radians(29.0)), 423.5, 239.5)
    narrow = Intrinsics.of_contract(CameraConfig(width=640, height=480, hfov_deg=60.0, capture_width=640,
                                                 capture_height=480))
    return (record(d / "d435.db3", [(n / 30, _z16_scene(848, 480, n)) for n in range(10)], d435), d435,
            record(d / "narrow.db3", [(n / 30, _z16_scene(640, 480, n)) for n in range(4)], narrow,
                   name="Intel RealSense D415 (software)"))


def test_check_a_realsense_recording_d435_passes_60_degrees_fails(realsense_files, d435_policy, capsys):
    d435, _, narrow = realsense_files
    assert _run(["check", f"realsense-file:{d435}", "--policy", str(d435_policy)]) == EXIT_OK
    out = capsys.readouterr().out
    assert "848x480 px, 87.0 x 58.0 deg" in out and "30.0 Hz >= the bridge's 10 Hz" in out
    rng = next(line for line in out.splitlines() if line.startswith("minimum range"))
    assert "PASS    the camera measures from 0.18 m" in rng and "the D435's 50 mm baseline" in rng  # 446.8 * 0.05 / 126
    assert out.splitlines()[-1] == "PASS: the camera satisfies the policy's contract"
    assert _run(["check", f"realsense-file:{narrow}", "--policy", str(d435_policy)]) == EXIT_FAIL
    out = capsys.readouterr().out
    fov = next(line for line in out.splitlines() if line.startswith("field of view"))
    assert "FAIL" in fov and "640x480 px, 60.0 x 46.8 deg" in fov and "100x80 px, 87.0 x 56.5 deg" in fov


def test_record_a_realsense_recording_for_the_policy(realsense_files, d435_policy, tmp_path, capsys):
    d435, intr, _ = realsense_files
    out = tmp_path / "rs.mcap"
    assert _run(["record", f"realsense-file:{d435}", "--out", str(out), "--policy", str(d435_policy)]) == EXIT_OK
    assert "10 frames at 30.0 Hz" in capsys.readouterr().out
    log = read_flight_log(out)
    cam = CAMERA_PRESETS["realsense_d435"]
    reproject = Reprojector(intr, cam)
    images = log.depth_images()
    assert len(images) == 10
    for i, (_, img) in enumerate(images):
        want = conventional_depth(reproject(_z16_scene(848, 480, i).astype(np.float32) / 1000), cam.max_range)[0]
        np.testing.assert_allclose(img, want, rtol=1e-6)
    assert np.diff([t for t, _ in images]).tolist() == pytest.approx([1e9 / 30] * 9, abs=2)
    replay = ReplayDepth(out, max_range=cam.max_range)
    assert sum(replay.latest(None) is not None for _ in range(11)) == 10
    # the camera's minimum range travels with the log: check passes the recording as it passed the camera
    assert float(log.metadata["dprl_camera"]["min_range_m"]) == pytest.approx(intr.fx * 0.05 / 126)
    assert _run(["check", f"replay:{out}", "--policy", str(d435_policy)]) == EXIT_OK


def test_inspect_and_record_a_ros_bag(tmp_path, capsys):
    pytest.importorskip("rosbags")
    from tests.cameras.rosbag_fixtures import depth_bag

    frames = [_scene(424, 240, i) for i in range(5)]
    bag = depth_bag(frames, "16UC1").write(tmp_path / "bag")  # 0.1 s apart, the D435's 87 deg at 424 x 240
    assert _run(["inspect", f"rosbag:{bag}"]) == EXIT_OK
    text = capsys.readouterr().out
    assert "424x240 px, 87.0 x 56.5 deg" in text and "10.00 Hz over 5 frames" in text
    assert "fill rate     75.0 % valid pixels" in text
    out = tmp_path / "bag.mcap"
    assert _run(["record", f"rosbag:{bag}", "--out", str(out), "--frames", "4"]) == EXIT_OK
    images = read_flight_log(out).depth_images()
    assert len(images) == 4
    np.testing.assert_allclose(images[3][1], conventional_depth(frames[3], 50.0)[0], atol=5e-4)  # millimetres


# ------------------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize("argv, words", [
    (["inspect", "replay:/nonexistent/x.mcap"], "no such file"),
    (["inspect", "/nonexistent/x.mcap"], "no such file"),
    (["inspect", "webcam:0"], "unknown source 'webcam:0'"),
    (["inspect", "sim"], "sim renders a world at a pose"),
    (["record", "udp:127.0.0.1:0", "--out", "x.mcap"], "port in 1-65535"),
    (["check", "replay:x.mcap", "--policy", "/nonexistent/p.onnx"], "no such policy file"),
    (["inspect", "replay:x.mcap", "--frames", "0"], "--frames: expected an integer >= 1, got 0"),
    (["check", "replay:x.mcap"], "--policy"),
])
def test_bad_input_is_one_line_and_exit_2(argv, words, capsys):
    assert _run(argv) == EXIT_USAGE
    assert words in _one_error_line(capsys)


def test_a_file_that_is_no_flight_log(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert _run(["inspect", f"replay:{bad}"]) == EXIT_USAGE
    assert "not an MCAP file" in _one_error_line(capsys)

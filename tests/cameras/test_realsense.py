"""The RealSense sources through the SDK itself, without hardware: recordings written by a software_device and
rs.recorder (tests/cameras/conftest.py), played back by the SDK's pipeline as `--depth realsense-file:` plays them,
against the simulator's own render of the same pose in the policy contract's camera."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dprl_flight.cameras.realsense import DeviceClockMap, RealSenseDepth, RealSenseFileDepth
from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics
from dprl_flight.config import Config, RealSenseConfig
from dprl_flight.fly.clock import ManualClock
from dprl_flight.fly.depth import OUT_OF_ORDER, make_depth_source
from dprl_flight.fly.safety import SafetyLayer, SafetyLimits, Verdict
from dprl_flight.observation import encode_depth
from dprl_flight.sim.camera import render_depth

from .conftest import CONTRACT, D435_SENSOR, WORLD, record, render_z16

ROOT = Path(__file__).resolve().parents[2]
NO_FILTERS = RealSenseConfig(threshold=False)


def frames_of(src, n_max=100):
    """Every frame of a recording played at the fast pace (one new frame per call)."""
    out = []
    while len(out) < n_max:
        frame = src.latest(None)
        if src.ended and (not out or frame is out[-1][0]):
            break
        out.append((frame, None if src.last_raw is None else src.last_raw.copy()))
    return out


def policy_match(frame, pose, cam=CONTRACT):
    """Share of the contract's pixels whose policy input (uint8) is the simulator's render's within 1 step."""
    want = encode_depth(render_depth(WORLD, pose, cam), cam.max_range).astype(int)
    got = encode_depth(frame.depth_m, cam.max_range).astype(int)
    return float((np.abs(got - want) <= 1).mean())


def test_a_recording_round_trips_through_the_sdks_playback(d435_recording):
    path, poses, times = d435_recording
    src = RealSenseFileDepth(path, None, pace="fast", config=NO_FILTERS)
    try:
        want = Intrinsics.of_contract(D435_SENSOR)
        got = src.intrinsics
        assert (got.width, got.height) == (848, 480)
        assert np.allclose([got.fx, got.fy, got.cx, got.cy], [want.fx, want.fy, want.cx, want.cy], atol=1e-4)
        frames = frames_of(src)
        assert len(frames) == len(poses) == 24
        for (frame, raw), pose in zip(frames, poses):  # z16 * the recorded depth units, bit for bit
            np.testing.assert_array_equal(raw, render_z16(pose).astype(np.float32) * np.float32(0.001))
            assert frame.depth_m.shape == (480, 848)
        assert src.stats_line() == ""
    finally:
        src.close()


def test_the_policy_input_is_the_simulators_render_of_the_pose(d435_recording):
    """Each delivered frame, encoded as the policy's input, equals the simulator's render of the contract camera at
    the recorded pose: the same rays, nearest, within the uint8 step (silhouette edges aside)."""
    path, poses, _ = d435_recording
    src = RealSenseFileDepth(path, CONTRACT, pace="fast")  # the default filters
    try:
        frames = frames_of(src)
        assert len(frames) == 24
        for (frame, _), pose in zip(frames, poses):
            assert frame.depth_m.shape == (CONTRACT.height, CONTRACT.width) and frame.depth_m.dtype == np.float32
            assert policy_match(frame, pose) > 0.99
            # no return (z16 0, the sky beyond the poles) is no data: max_range, far, counted
            sky = frame.depth_m == np.float32(CONTRACT.max_range)
            assert frame.no_data_pixels == int(sky.sum()) > 0
    finally:
        src.close()


def test_the_depth_units_are_the_recorded_devices(tmp_path):
    """A device set to 0.5 mm units (rs.option.depth_units; a D405 has 0.1 mm): the same metres come out."""
    pose = (0.0, 0.0, 2.0, 0.0)
    path = record(tmp_path / "units.db3", [(0.0, render_z16(pose, depth_units=5e-4))],
                  Intrinsics.of_contract(D435_SENSOR), depth_units=5e-4)
    src = RealSenseFileDepth(path, CONTRACT, pace="fast")
    try:
        assert src.depth_scale == pytest.approx(5e-4)
        assert policy_match(src.latest(None), pose) > 0.99
    finally:
        src.close()


def test_invalid_pixels_arrive_as_no_data(tmp_path):
    pose = (0.0, 0.0, 2.0, 0.0)
    z16 = render_z16(pose)
    z16[100:300, 300:500] = 0  # a hole where the nearest pole is
    path = record(tmp_path / "holes.db3", [(0.0, z16)], Intrinsics.of_contract(D435_SENSOR))
    clean = RealSenseFileDepth(path, CONTRACT, pace="fast")
    try:
        frame = clean.latest(None)
    finally:
        clean.close()
    sensor = Intrinsics.of_contract(D435_SENSOR)
    contract = Intrinsics.of_contract(CONTRACT)
    # the contract pixels whose rays fall into the hole
    u = sensor.fx * (np.arange(CONTRACT.width) - contract.cx) / contract.fx + sensor.cx
    v = sensor.fy * (np.arange(CONTRACT.height) - contract.cy) / contract.fy + sensor.cy
    cols = (np.rint(u) >= 300) & (np.rint(u) < 500)
    rows = (np.rint(v) >= 100) & (np.rint(v) < 300)
    hole = rows[:, None] & cols[None, :]
    assert hole.sum() > 200
    assert np.all(frame.depth_m[hole] == np.float32(CONTRACT.max_range))  # far, never an obstacle at 0 m
    assert np.all(encode_depth(frame.depth_m[hole], CONTRACT.max_range) == 0)
    rendered = render_depth(WORLD, pose, CONTRACT)
    assert (rendered[hole] < CONTRACT.max_range).mean() > 0.3  # where the camera saw a surface
    no_return = (rendered >= CONTRACT.max_range) & ~hole
    assert frame.no_data_pixels == int(hole.sum() + no_return.sum())


def test_a_decimated_stream_is_reprojected_by_its_own_intrinsics(d435_recording):
    """The SDK's decimation filter halves the image; the SDK's intrinsics of the decimated profile place it."""
    path, poses, _ = d435_recording
    src = RealSenseFileDepth(path, CONTRACT, pace="fast", config=RealSenseConfig(decimation=True))
    try:
        frames = frames_of(src)
        assert len(frames) == 24
        assert frames[0][1].shape == (240, 424)  # the decimated stream, in last_raw
        # a block's median: edges and the ground's slope move by up to a source pixel
        assert min(policy_match(f, p) for (f, _), p in zip(frames, poses)) > 0.95
    finally:
        src.close()


def test_every_sdk_filter_runs_in_the_chain(d435_recording):
    path, poses, _ = d435_recording
    cfg = RealSenseConfig(decimation=True, spatial=True, temporal=True, hole_filling=True)
    src = RealSenseFileDepth(path, CONTRACT, pace="fast", config=cfg)
    try:
        frames = frames_of(src)
        assert len(frames) == 24
        # hole filling: the sky's edge takes its neighbours' depth (a phantom surface: why it is off by default)
        unfiltered = render_depth(WORLD, poses[0], CONTRACT) >= CONTRACT.max_range
        assert frames[0][0].no_data_pixels < 0.5 * unfiltered.sum()
        assert policy_match(frames[0][0], poses[0]) < 0.9
    finally:
        src.close()


def _narrow_recording(tmp_path) -> Path:
    narrow = dataclasses.replace(D435_SENSOR, hfov_deg=60.0)
    return record(tmp_path / "narrow.db3", [(0.0, render_z16((0.0, 0.0, 2.0, 0.0), sensor=narrow))],
                  Intrinsics.of_contract(narrow))


def test_a_too_narrow_camera_is_refused_naming_both(tmp_path):
    path = _narrow_recording(tmp_path)
    with pytest.raises(CameraMismatch, match=r"848x480 px, 60\.0 x .* does not cover .*100x80 px, 87\.0 x"):
        RealSenseFileDepth(path, CONTRACT)
    with pytest.raises(ValueError, match=r"^--depth realsense-file:.*60\.0 x .*87\.0 x") as err:
        make_depth_source(f"realsense-file:{path}", Config(camera=CONTRACT), None)
    assert "\n" not in str(err.value)


def test_dprl_fly_refuses_a_too_narrow_camera_before_connecting(tmp_path):
    """The CLI: exit 2 (usage), a one-line error naming both cameras, no traceback; the policy is the shipped one's
    contract (paper camera, 120 deg), so even the D435's 91 deg recording is refused."""
    path = _narrow_recording(tmp_path)
    r = subprocess.run([sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", "udpout:127.0.0.1:9",
                        "--policy", "pretrained", "--goal", "10", "0", "5", "--depth", f"realsense-file:{path}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert "does not cover the policy's field of view" in r.stderr and "60.0 x" in r.stderr, r.stderr


def test_dprl_fly_hands_the_realsense_group_and_the_pace_to_the_camera_and_the_log(tmp_path):
    """--set realsense.* and fly.recording_pace reach the source and the flight log's metadata (an autopilot that
    never answers: the flight ends in set-up, exit 8, with its log written)."""
    import json

    from dprl_flight.flightlog.reader import read_flight_log

    wide = dataclasses.replace(D435_SENSOR, hfov_deg=140.0)  # 140 x 115 deg: covers the paper camera
    path = record(tmp_path / "wide.db3", [(0.0, render_z16((0.0, 0.0, 2.0, 0.0), sensor=wide))],
                  Intrinsics.of_contract(wide))
    log = tmp_path / "f.mcap"
    r = subprocess.run([sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", "udpin:127.0.0.1:9",
                        "--policy", "pretrained", "--goal", "10", "0", "5", "--depth", f"realsense-file:{path}",
                        "--log", str(log), "--set", "fly.setup_timeout=1", "--set", "fly.recording_pace=fast",
                        "--set", "realsense.spatial=true", "--set", "realsense.spatial_alpha=0.3"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 8 and "Traceback" not in r.stderr, r.stdout + r.stderr
    meta = read_flight_log(log).metadata
    realsense = json.loads(meta["realsense"]["config"])
    assert realsense["spatial"] is True and realsense["spatial_alpha"] == 0.3
    assert json.loads(meta["fly"]["config"])["recording_pace"] == "fast"


def test_a_live_camera_that_is_not_connected_is_a_clear_error():
    with pytest.raises(ValueError, match="no RealSense camera is connected|no RealSense camera with serial 0123"):
        RealSenseDepth("0123456789", CONTRACT)
    with pytest.raises(ValueError, match=r"^--depth realsense: .*(no RealSense camera is connected|D4)"):
        if make_depth_source("realsense", Config(camera=CONTRACT), None):  # a camera would open here
            pytest.skip("a RealSense camera is connected")


def _recording_with_gap(tmp_path) -> tuple[Path, list[float]]:
    """30 fps for 0.3 s, nothing for 0.6 s (dropped frames), 30 fps again; then one frame stamped in the past."""
    times = [n / 30 for n in range(10)] + [0.9 + n / 30 for n in range(10)]
    z16 = render_z16((0.0, 0.0, 2.0, 0.0))
    frames = [(t, z16) for t in times] + [(0.5, z16)]  # a late frame: captured before the one held
    return record(tmp_path / "gap.db3", frames, Intrinsics.of_contract(D435_SENSOR)), times


def test_recorded_pace_a_dropped_stretch_brakes_and_a_late_frame_is_refused(tmp_path):
    """At the recorded pace each frame is stamped clock-at-start + its recorded offset; over the recording's gap
    the held frame ages past fly.depth_max_age and the safety layer brakes, then flies again; a frame older than
    the held one is refused (out of order) and the held one keeps ageing."""
    path, times = _recording_with_gap(tmp_path)
    clock = ManualClock(500.0)
    src = RealSenseFileDepth(path, CONTRACT, clock=clock, pace="recorded")
    limits = SafetyLimits(np.full(4, -3.0), np.full(4, 3.0), np.array([[-50, 50], [-50, 50], [0, 30]], float))
    safety = SafetyLayer(limits, clock)
    verdicts = []
    try:
        start = clock.monotonic()
        for _ in range(30):  # 10 Hz ticks, 3 s
            frame = src.latest((0.0, 0.0, 2.0, 0.0))
            now = clock.monotonic()
            # frame times on the bridge's clock: start + the recorded offset, never ahead of now
            assert frame is not None and frame.t <= now
            assert any(abs(frame.t - (start + t)) < 1e-6 for t in times)
            d = safety.check(np.zeros(4), depth_t=min(frame.t, frame.t_arrival), state_t=now, heartbeat_t=now,
                             position=np.array([0.0, 0.0, 2.0]), velocity=np.zeros(3))
            verdicts.append((round(now - start, 2), d.verdict, d.reason))
            clock.advance(0.1)
    finally:
        src.close()
    kinds = [v for _, v, _ in verdicts]
    assert kinds[:4] == [Verdict.POLICY] * 4, verdicts  # 0.0-0.3 s: fresh frames
    braked = [t for t, v, _ in verdicts if v is Verdict.BRAKE]
    # the gap: the frame of 0.3 s is more than 0.3 s old from 0.6 s on, until the recording goes on at 0.9 s
    assert [t for t in braked if t < 1.3] == [0.6, 0.7, 0.8], verdicts
    assert kinds[9:13] == [Verdict.POLICY] * 4, verdicts
    # its last frame (1.2 s) is stale 0.3 s later (1.5 s within rounding, 1.6 s) to the end, whatever comes after
    # it (the late frame: refused)
    after = [t for t in braked if t > 1.3]
    assert after[0] in (1.5, 1.6) and after == [round(after[0] + 0.1 * n, 2) for n in range(len(after))], verdicts
    assert after[-1] == 2.9
    assert all("depth is" in r for _, v, r in verdicts if v is Verdict.BRAKE)
    assert src.rejected == {OUT_OF_ORDER: 1}, src.rejected  # the late frame


def test_device_timestamps_map_to_the_bridge_clock_by_the_least_delayed_frame():
    """Arrival - device time, minimised over recent frames: a late-arriving frame keeps its true (older) capture
    stamp, so the safety layer ages it by its capture; no stamp is ever after its arrival."""
    m = DeviceClockMap(window=30)
    offset = 1000.0  # the bridge clock minus the device clock
    stamps = []
    for n in range(20):
        device = 5.0 + n / 30
        latency = 0.004 + 0.002 * (n % 3)
        stamps.append(m.capture_time(device, device + offset + latency))
    assert all(abs(s - (5.0 + n / 30 + offset + 0.004)) < 1e-9 for n, s in enumerate(stamps))
    late_device = 5.0 + 20 / 30
    arrival = late_device + offset + 0.4  # stuck 0.4 s in a queue
    t = m.capture_time(late_device, arrival)
    assert t <= arrival and arrival - t == pytest.approx(0.396)
    clock = ManualClock(arrival)
    limits = SafetyLimits(np.full(4, -3.0), np.full(4, 3.0), np.array([[-50, 50], [-50, 50], [0, 30]], float))
    d = SafetyLayer(limits, clock).check(np.zeros(4), depth_t=min(t, arrival), state_t=arrival, heartbeat_t=arrival,
                                         position=np.array([0.0, 0.0, 2.0]), velocity=np.zeros(3))
    assert d.verdict is Verdict.BRAKE, d


def test_fast_pace_one_new_frame_per_call(d435_recording):
    path, poses, _ = d435_recording
    clock = ManualClock(100.0)
    src = RealSenseFileDepth(path, CONTRACT, clock=clock, pace="fast")
    try:
        a = src.latest(None)
        b = src.latest(None)  # no time passed: still the next frame
        assert a is not b and a.t <= b.t and a.t == 100.0
        assert policy_match(b, poses[1]) > 0.99
    finally:
        src.close()


def test_a_file_that_is_not_a_recording_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.db3"
    bad.write_bytes(b"not a bag")
    with pytest.raises(ValueError, match=r"^--depth realsense-file:.*bad\.db3: the RealSense SDK cannot play it"):
        make_depth_source(f"realsense-file:{bad}", Config(camera=CONTRACT), None)
    with pytest.raises(ValueError, match="no such file"):
        make_depth_source(f"realsense-file:{tmp_path / 'none.db3'}", Config(camera=CONTRACT), None)


def test_a_far_threshold_inside_the_policys_range_is_refused(d435_recording):
    path, _, _ = d435_recording
    with pytest.raises(CameraMismatch, match=r"threshold_max = 8 m is below the policy's camera range \(10 m\)"):
        RealSenseFileDepth(path, CONTRACT, config=RealSenseConfig(threshold=True, threshold_max=8.0))
    src = RealSenseFileDepth(path, CONTRACT, pace="fast", config=RealSenseConfig(threshold=True, threshold_min=3.8))
    try:
        frame = src.latest(None)
        assert frame.no_data_pixels > src_no_threshold_no_data(path)  # the ground nearer than 3.8 m: no data
    finally:
        src.close()


def src_no_threshold_no_data(path) -> int:
    src = RealSenseFileDepth(path, CONTRACT, pace="fast")
    try:
        return src.latest(None).no_data_pixels
    finally:
        src.close()

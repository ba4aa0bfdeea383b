"""`rosbag:PATH[:TOPIC]` (dprl_flight.cameras.rosbag): ROS bags written with rosbags' own writers, of frames the
simulator's camera model renders, against the simulator's render of the same pose at the contract's resolution."""

from __future__ import annotations

import dataclasses
import numpy as np
import pytest

from dprl_flight.cameras import open_camera
from dprl_flight.cameras.reproject import CameraMismatch
from dprl_flight.cameras.rosbag import RosbagDepth, RosbagError
from dprl_flight.config import CameraConfig
from dprl_flight.fly.clock import ManualClock
from dprl_flight.observation import encode_depth
from dprl_flight.sim.camera import render_depth

from .rosbag_fixtures import (CONTRACT, IMAGE_TOPIC, INFO_TOPIC, POSES, SENSOR_K, T0_NS, WORLD, Bag, depth_bag,
                              image_msg, pixels, sensor_render)


K_SMALL = dataclasses.replace(SENSOR_K, width=8, height=6, fx=5.0, fy=5.0, cx=3.5, cy=2.5)  # of small()'s frames


@pytest.fixture(scope="module")
def renders() -> list[np.ndarray]:
    """The recording camera's view (424x240, 87 deg) at each of POSES."""
    return [sensor_render(p) for p in POSES]


def small(n: int = 3, w: int = 8, h: int = 6, value: float = 2.0) -> list[np.ndarray]:
    """n tiny frames, frame i at value + i metres (a frame tells which it is)."""
    return [np.full((h, w), value + i, np.float32) for i in range(n)]


def assert_contract_render(frame, pose) -> None:
    want = render_depth(WORLD, pose, CONTRACT)
    assert frame.depth_m.shape == want.shape == (CONTRACT.height, CONTRACT.width)
    assert frame.depth_m.dtype == np.float32
    got_u8, want_u8 = encode_depth(frame.depth_m, CONTRACT.max_range), encode_depth(want, CONTRACT.max_range)
    # each contract ray lands within half a source pixel of a source pixel centre: equal but at silhouette edges
    same = np.abs(got_u8.astype(int) - want_u8) <= 1
    assert same.mean() > 0.97, same.mean()


# ------------------------------------------------------------------------------------- frames and formats


@pytest.mark.parametrize("encoding,storage", [("16UC1", "sqlite3"), ("32FC1", "mcap"), ("mono16", "mcap")])
def test_frames_reproject_to_the_contract_render(renders, tmp_path, encoding, storage):
    path = depth_bag(renders, encoding).write(tmp_path / "bag", storage)
    src = RosbagDepth(path, None, CONTRACT, clock=ManualClock(), pace="fast")
    try:
        assert (src.topic, src.info_topic, src.encoding) == (IMAGE_TOPIC, INFO_TOPIC, encoding)
        assert src.intrinsics == dataclasses.replace(SENSOR_K, model="plumb_bob")
        for pose, raw in zip(POSES, renders):
            frame = src.latest(None)
            assert_contract_render(frame, pose)
            assert src.last_raw.shape == (240, 424)
            tol = 0.0006 if encoding != "32FC1" else 0.0  # millimetres, rounded
            finite = np.isfinite(raw) & (raw < 60)
            assert np.abs(src.last_raw[finite] - raw[finite]).max() <= tol
    finally:
        src.close()


def test_the_storage_file_itself_and_a_ros1_bag_are_read(renders, tmp_path):
    bag2 = depth_bag(renders[:1], "16UC1").write(tmp_path / "r2", "mcap")
    bag1 = depth_bag(renders[:1], "16UC1", ros1=True).write(tmp_path / "flight.bag", "ros1")
    for path in (bag2 / "r2.mcap", bag1):
        src = RosbagDepth(path, None, CONTRACT, pace="fast")
        assert_contract_render(src.latest(None), POSES[0])
        assert src.intrinsics.fx == pytest.approx(SENSOR_K.fx)
        src.close()


def test_raw_frames_without_a_contract_camera_and_no_data_pixels(tmp_path):
    d = np.full((6, 8), 3.0, np.float32)
    d[0, 0], d[1, 1], d[2, 2], d[3, 3] = 0.0, np.nan, np.inf, 80.0  # no data x3, beyond the range
    for enc in ("16UC1", "32FC1"):
        src = RosbagDepth(depth_bag([d], enc).write(tmp_path / enc), None, None, pace="fast")
        frame = src.latest(None)
        assert frame.depth_m.shape == (6, 8)
        want = np.full((6, 8), 3.0, np.float32)
        want[[0, 1, 2, 3], [0, 1, 2, 3]] = CameraConfig.max_range  # no data arrives as far, never as 0 m
        np.testing.assert_array_equal(frame.depth_m, want)
        assert frame.no_data_pixels == 3
        # the camera's own metres, unclipped, no data 0 whatever the camera wrote
        assert src.last_raw[0, 0] == src.last_raw[1, 1] == src.last_raw[2, 2] == 0.0
        assert src.last_raw[3, 3] == (65.535 if enc == "16UC1" else 80.0) and src.last_raw[4, 4] == 3.0
        src.close()


def test_no_data_pixels_reprojected_into_the_contract(renders, tmp_path):
    holes = renders[0].copy()
    holes[:, :212] = np.nan  # the left half of the camera has no data
    for enc in ("16UC1", "32FC1"):
        src = RosbagDepth(depth_bag([holes], enc).write(tmp_path / enc), None, CONTRACT, pace="fast")
        frame = src.latest(None)
        assert np.all(frame.depth_m[:, :CONTRACT.width // 2] == CONTRACT.max_range)
        assert frame.no_data_pixels == CONTRACT.height * CONTRACT.width // 2
        src.close()


def test_big_endian_and_padded_rows_read_as_the_little_endian_frame(tmp_path):
    d = np.linspace(0.5, 9.0, 48, dtype=np.float32).reshape(6, 8)
    for enc in ("16UC1", "32FC1"):
        little = RosbagDepth(depth_bag([d], enc).write(tmp_path / f"le{enc}"), None, pace="fast").latest(None)
        big = RosbagDepth(depth_bag([d], enc, bigendian=True, pad=4).write(tmp_path / f"be{enc}"), None,
                          pace="fast").latest(None)
        np.testing.assert_array_equal(big.depth_m, little.depth_m)
        np.testing.assert_allclose(little.depth_m, d, atol=0.0006)


def test_open_camera_dispatches_rosbag_with_a_topic(renders, tmp_path):
    path = depth_bag(renders[:1], "32FC1").write(tmp_path / "bag")
    src = open_camera(f"rosbag:{path}:{IMAGE_TOPIC}", CONTRACT, ManualClock(), "fast")
    assert isinstance(src, RosbagDepth) and src.topic == IMAGE_TOPIC
    assert_contract_render(src.latest(None), POSES[0])
    src.close()


# ------------------------------------------------------------------------------------------------ pacing


def test_recorded_pace_delivers_frames_at_their_recorded_intervals(tmp_path):
    stamps = [0.0, 0.1, 0.2, 0.25, 0.5]
    clock = ManualClock(1000.0)
    src = RosbagDepth(depth_bag(small(5), "16UC1", stamps_s=stamps).write(tmp_path / "bag"), None, clock=clock)
    seen = []
    for t in (1000.0, 1000.05, 1000.1, 1000.15, 1000.3, 1000.49, 1000.5, 1000.8, 1005.0):
        clock.now = t
        f = src.latest(None)
        seen.append((round(f.t - 1000.0, 6), float(f.depth_m[0, 0])))
    # the recording starts at the first call; 0.2 and 0.25 are both due at 1000.3: the newer wins
    assert seen == [(0.0, 2.0), (0.0, 2.0), (0.1, 3.0), (0.1, 3.0), (0.25, 5.0), (0.25, 5.0), (0.5, 6.0),
                    (0.5, 6.0), (0.5, 6.0)]
    assert src.finished and src.superseded == 1 and src.stats_line() == ""
    # after the end the last frame stays, with its own stamp: it goes stale (the safety layer brakes)
    assert src.latest(None).t == pytest.approx(1000.5)
    src.close()


def test_fast_pace_delivers_one_frame_per_call_stamped_now(tmp_path):
    clock = ManualClock(50.0)
    src = RosbagDepth(depth_bag(small(3), "32FC1", stamps_s=[0.0, 5.0, 10.0]).write(tmp_path / "bag"), None,
                      clock=clock, pace="fast")
    got = []
    for _ in range(5):
        clock.advance(0.01)
        f = src.latest(None)
        got.append((round(f.t, 6), float(f.depth_m[0, 0])))
    assert got == [(50.01, 2.0), (50.02, 3.0), (50.03, 4.0), (50.03, 4.0), (50.03, 4.0)]


def test_header_stamp_falls_back_to_the_receive_time(tmp_path):
    bag = Bag().info(intr=K_SMALL)
    for i, recv in enumerate((0, 200_000_000, 400_000_000)):
        bag.image(pixels(np.full((6, 8), 2.0 + i), "16UC1"), "16UC1", 0, recv_ns=T0_NS + recv)
    bag.messages[0] = (INFO_TOPIC, T0_NS - 1, bag.messages[0][2])
    clock = ManualClock(10.0)
    src = RosbagDepth(bag.write(tmp_path / "bag"), None, clock=clock)
    assert src.latest(None).t == 10.0
    clock.now = 10.19
    assert src.latest(None).depth_m[0, 0] == 2.0
    clock.now = 10.2
    f = src.latest(None)
    assert (f.t, f.depth_m[0, 0]) == (pytest.approx(10.2), 3.0)


@pytest.mark.parametrize("pace", ["fast", "recorded"])
def test_out_of_order_and_repeated_stamps_are_refused_and_counted(tmp_path, pace):
    # receive order: stamps 0, 0.2, 0.1 (captured before the held one), 0.2 again (a repeat received later), 0.3
    path = depth_bag(small(5), "16UC1", stamps_s=[0.0, 0.2, 0.1, 0.2, 0.3]).write(tmp_path / "bag")
    clock = ManualClock(0.0)
    src = RosbagDepth(path, None, clock=clock, pace=pace)
    values = []
    for _ in range(6):
        values.append(float(src.latest(None).depth_m[0, 0]))
        clock.advance(0.1)
    assert values == ([2.0, 3.0, 6.0, 6.0, 6.0, 6.0] if pace == "fast" else [2.0, 2.0, 3.0, 6.0, 6.0, 6.0])
    assert src.rejected == {"out of order": 1, "repeated stamp": 1}
    assert src.stats_line() == "depth: 2 frames rejected (out of order 1, repeated stamp 1)"


def test_frames_that_disagree_with_the_stream_are_refused_and_counted(tmp_path):
    bag = depth_bag(small(2), "16UC1", stamps_s=[0.0, 0.4])
    ts = bag.ts
    bag.add(IMAGE_TOPIC, T0_NS + 1500, image_msg(ts, pixels(np.ones((6, 9)), "16UC1"), "16UC1", T0_NS + 10**8))
    bag.add(IMAGE_TOPIC, T0_NS + 1600, image_msg(ts, np.zeros((6, 8, 3), np.uint8), "rgb8", T0_NS + 2 * 10**8))
    bag.add(IMAGE_TOPIC, T0_NS + 1700, image_msg(ts, pixels(np.ones((6, 8)), "16UC1"), "16UC1", T0_NS + 3 * 10**8,
                                               data=np.zeros(10, np.uint8)))
    src = RosbagDepth(bag.write(tmp_path / "bag"), None, pace="fast")
    assert [float(src.latest(None).depth_m[0, 0]) for _ in range(3)] == [2.0, 3.0, 3.0]
    assert src.rejected == {"wrong size": 1, "bad encoding": 1, "wrong length": 1}


# ------------------------------------------------------------------------------------------------ refusals


def _bag_error(path, topic=None, cam=None) -> str:
    with pytest.raises(ValueError) as info:
        RosbagDepth(path, topic, cam)
    text = str(info.value)
    assert "\n" not in text and str(path) in text, text
    return text


def test_what_is_not_a_bag_is_refused_naming_it(tmp_path):
    assert "no such file" in _bag_error(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    assert "metadata.yaml" in _bag_error(tmp_path / "empty")
    (tmp_path / "notes.txt").write_text("hello")
    assert "not a ROS bag" in _bag_error(tmp_path / "notes.txt")
    (tmp_path / "junk.db3").write_bytes(b"\x00garbage" * 100)
    assert "not a readable ROS bag" in _bag_error(tmp_path / "junk.db3")
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\nnonsense")
    assert "not a readable ROS bag" in _bag_error(tmp_path / "junk.bag")
    with pytest.raises(ValueError, match="pace 'slow'"):
        RosbagDepth(tmp_path / "missing", None, pace="slow")


def test_topic_choice_and_its_refusals(tmp_path):
    d = pixels(np.full((6, 8), 2.0), "16UC1")
    rgb = np.zeros((6, 8, 3), np.uint8)
    two = (Bag().info(intr=K_SMALL).image(d, "16UC1", T0_NS).image(d, "16UC1", T0_NS, topic="/right/depth/image_raw")
           .image(rgb, "rgb8", T0_NS, topic="/camera/color/image_raw")).write(tmp_path / "two")
    text = _bag_error(two)
    assert "several depth image topics" in text and IMAGE_TOPIC in text and "/right/depth/image_raw" in text
    assert RosbagDepth(two, "/right/depth/image_raw").topic == "/right/depth/image_raw"
    text = _bag_error(two, "/nope")
    assert "no topic '/nope'" in text and f"{IMAGE_TOPIC} (16UC1)" in text
    assert "/camera/color/image_raw (rgb8)" in text
    text = _bag_error(two, INFO_TOPIC)
    assert "CameraInfo, not sensor_msgs/Image" in text and IMAGE_TOPIC in text
    text = _bag_error(two, "/camera/color/image_raw")
    assert "/camera/color/image_raw: encoding 'rgb8' is not depth" in text
    rgb_only = (Bag().info(intr=K_SMALL).image(rgb, "rgb8", T0_NS, topic="/camera/color/image_raw")
                .write(tmp_path / "rgb"))
    text = _bag_error(rgb_only)
    assert "no sensor_msgs/Image topic of depth" in text and "/camera/color/image_raw (rgb8)" in text


def test_camera_info_choice_and_its_refusals(tmp_path):
    d = pixels(np.full((6, 8), 2.0), "16UC1")
    k = K_SMALL
    other = dataclasses.replace(k, fx=7.0, fy=7.0)
    # the camera_info beside the image topic, among several
    beside = (Bag().info(intr=k).info(topic="/camera/color/camera_info", intr=other).image(d, "16UC1", T0_NS)
              .write(tmp_path / "beside"))
    assert RosbagDepth(beside).intrinsics.fx == 5.0
    # the only one, wherever it is
    only = Bag().info(topic="/calib/info", intr=other).image(d, "16UC1", T0_NS).write(tmp_path / "only")
    src = RosbagDepth(only)
    assert (src.info_topic, src.intrinsics.fx) == ("/calib/info", 7.0)
    none = Bag().image(d, "16UC1", T0_NS).write(tmp_path / "none")
    assert "no sensor_msgs/CameraInfo topic" in _bag_error(none)
    many = (Bag().info(topic="/a/camera_info", intr=k).info(topic="/b/camera_info", intr=k)
            .image(d, "16UC1", T0_NS).write(tmp_path / "many"))
    assert "several CameraInfo topics (/a/camera_info, /b/camera_info)" in _bag_error(many)
    distorted = Bag().info(intr=k, d=(0.1, -0.02, 0, 0, 0)).image(d, "16UC1", T0_NS).write(tmp_path / "distorted")
    text = _bag_error(distorted)
    assert f"{INFO_TOPIC}: distortion plumb_bob D = [0.1, -0.02, 0.0, 0.0, 0.0] is not zero" in text
    wrong = Bag().info(intr=dataclasses.replace(k, width=10)).image(d, "16UC1", T0_NS).write(tmp_path / "wrong")
    assert "its images are 8x6 px, its CameraInfo (/camera/depth/camera_info) says 10x6" in _bag_error(wrong)
    uncalibrated = Bag().info(intr=k).image(d, "16UC1", T0_NS)
    uncalibrated.messages[0][2].k[:] = 0.0
    text = _bag_error(uncalibrated.write(tmp_path / "uncalibrated"))
    assert INFO_TOPIC in text and "focal lengths must be positive" in text


def test_a_camera_that_cannot_cover_the_contract_is_refused_naming_the_topic(renders, tmp_path):
    path = depth_bag(renders[:1], "16UC1").write(tmp_path / "bag")
    with pytest.raises(CameraMismatch) as info:
        RosbagDepth(path, None, dataclasses.replace(CONTRACT, hfov_deg=100.0))
    assert str(path) in str(info.value) and IMAGE_TOPIC in str(info.value) and "does not cover" in str(info.value)
    assert "\n" not in str(info.value)


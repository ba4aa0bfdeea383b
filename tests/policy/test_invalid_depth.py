"""A camera's "no data" (0 m, NaN, inf) reaches the policy as far, never as an obstacle at 0 m: through
PolicyRuntime.observe, and from the UDP depth source (uint16 millimetres and float32 metres) into observe."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from dprl_flight.config import load_config
from dprl_flight.fly.depth import UDP_HEADER, UDP_MAGIC, UdpDepth
from dprl_flight.observation import encode_depth
from dprl_flight.policy.runtime import PolicyRuntime
from tests.policy.test_runtime import SMALL, _export

H, W = 16, 20
POSE = (np.zeros(3), np.zeros(3), 0.0, 0.0, np.array([10.0, 0.0, 5.0]))


@pytest.fixture(scope="module")
def runtime(tmp_path_factory):
    path = tmp_path_factory.mktemp("invalid") / "small.onnx"
    _export(path, load_config(None, SMALL))
    return PolicyRuntime(path)


def test_a_frame_of_zeros_is_far_not_an_obstacle(runtime):
    depth_u8, _ = runtime.observe(np.zeros((H, W), np.float32), *POSE)
    assert (depth_u8 == 0).all()  # far; 255 would be an obstacle touching the lens
    assert runtime.invalid_pixels == H * W and runtime.nan_pixels == 0
    np.testing.assert_array_equal(depth_u8, runtime.observe(np.full((H, W), 500.0), *POSE)[0])


def test_mixed_no_data_pixels_are_far_and_counted(runtime):
    depth = np.full((H, W), 4.0, np.float32)
    depth[0, :3] = 0.0
    depth[1, :2] = np.nan
    depth[2, :4] = -np.inf
    depth[3, :1] = -0.5
    before = runtime.invalid_pixels_total
    depth_u8, _ = runtime.observe(depth, *POSE)
    bad = ~(np.isfinite(depth) & (depth > 0))
    assert (depth_u8[0, 0][bad] == 0).all()
    np.testing.assert_array_equal(depth_u8[0, 0][~bad], encode_depth(depth[~bad], runtime.max_range))
    assert runtime.invalid_pixels == 10 and runtime.nan_pixels == 2
    assert runtime.invalid_pixels_total == before + 10


def _send_and_read(cam, port, payload, enc):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(UDP_HEADER.pack(UDP_MAGIC, H, W, enc, time.monotonic_ns()) + payload, ("127.0.0.1", port))
        frame, end = None, time.monotonic() + 2.0
        while frame is None and time.monotonic() < end:
            frame = cam.latest(None)
            time.sleep(0.005)
    assert frame is not None
    return frame


@pytest.mark.parametrize("enc, payload", [
    (2, np.zeros((H, W), np.uint16).tobytes()),  # uint16 millimetres, 0 = no data (RealSense / OAK-D)
    (1, np.zeros((H, W), np.float32).tobytes()),
    (1, np.full((H, W), np.nan, np.float32).tobytes()),
], ids=["uint16-zeros", "float32-zeros", "float32-nan"])
def test_a_udp_frame_of_zeros_is_far_through_observe(runtime, enc, payload):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cam = UdpDepth("127.0.0.1", port, H, W, max_range=runtime.max_range)
    try:
        frame = _send_and_read(cam, port, payload, enc)
    finally:
        cam.close()
    # no data arrives as the log's no-return value (max_range), counted by the source as the value no longer says it
    assert (frame.depth_m == runtime.max_range).all() and frame.no_data_pixels == H * W
    depth_u8, _ = runtime.observe(frame.depth_m, *POSE)
    assert (depth_u8 == 0).all()


def test_a_udp_frame_with_holes_keeps_its_valid_pixels(runtime):
    mm = np.full((H, W), 3000, np.uint16)
    mm[:, :5] = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cam = UdpDepth("127.0.0.1", port, H, W)
    try:
        frame = _send_and_read(cam, port, mm.tobytes(), 2)
    finally:
        cam.close()
    depth_u8, _ = runtime.observe(frame.depth_m, *POSE)
    assert (depth_u8[0, 0, :, :5] == 0).all()
    np.testing.assert_array_equal(depth_u8[0, 0, :, 5:], encode_depth(np.full((H, 15), 3.0), runtime.max_range))


def test_sim_depth_source_with_the_stereo_model_reports_no_data_and_matches_the_simulator(runtime):
    """`dprl-fly --depth sim` with noise.model = "stereo" delivers metres as a real camera does (no data as
    max_range, the log's convention); the runtime turns that frame into exactly the simulator's noisy observation of
    the same render and seed."""
    from dprl_flight.fly.depth import SimDepth
    from dprl_flight.sim.camera import render_depth
    from dprl_flight.sim.noise import NoiseModel
    from dprl_flight.sim.world import World

    cfg = load_config(None, SMALL + ["noise.model=stereo", "camera.stereo_baseline=0.05",
                                     "noise.invalid_fraction=0.05"])
    cyl = np.array([[0.6, 0.0, 0.2, 10.0], [6.0, 1.0, 1.0, 10.0]])  # a pole inside the minimum range, a far one
    world = World(cylinders=cyl, bounds=np.array([[-50.0, 50.0], [-50.0, 50.0], [0.0, 20.0]]),
                  start=np.array([0.0, 0.0, 1.0]))
    pose = (0.0, 0.0, 1.0, 0.0)
    frame = SimDepth(cfg, world, noisy=True, seed=5).latest(pose)
    assert frame.no_data_pixels > 0 and not (frame.depth_m == 0).any()  # no data delivered as max_range
    depth_u8, _ = runtime.observe(frame.depth_m, *POSE)
    c = cfg.camera
    model = NoiseModel(cfg.noise, 1, [5], camera=c)
    clean = np.empty((1, c.height, c.width), np.uint8)
    noisy = np.empty_like(clean)
    model.apply_depth(render_depth(cyl, pose, c)[None], c.max_range, clean, noisy)
    np.testing.assert_array_equal(depth_u8[0], noisy)
    assert (depth_u8[0, 0][frame.depth_m == 0] == 0).all()


def test_a_contract_from_before_the_stereo_fields_still_loads_and_runs(runtime, tmp_path):
    """Models exported before issue 16 have no camera.stereo_* / noise.model keys: they load with the defaults."""
    from tests.policy.test_runtime import _rewrite_contract

    def strip(c):
        for key in ("stereo_baseline", "disparity_sigma", "disparity_step", "max_disparity"):
            del c["config"]["camera"][key]
        for key in ("model", "invalid_fraction", "occlusion", "occlusion_threshold"):
            del c["config"]["noise"][key]

    old = PolicyRuntime(_rewrite_contract(runtime.path, tmp_path / "old.onnx", strip))
    assert old.cfg.noise.model == "paper" and old.cfg.camera.stereo_baseline == 0.0
    depth = np.full((H, W), 6.0, np.float32)
    u8, state = old.observe(depth, *POSE)
    np.testing.assert_array_equal(u8, runtime.observe(depth, *POSE)[0])
    assert np.isfinite(old.act(u8, state)).all()

"""The depth sources (dprl_flight/fly/depth.py) on their own: every source keeps the newest capture and counts what
it refuses, and every frame holds the flight log's depth convention (what the bridge logs as /camera/depth is the
frame's depth_m). UDP over a real loopback socket, replay from a real MCAP file, sim from the renderer."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from dprl_flight.fly.clock import ManualClock
from dprl_flight.fly.depth import (OUT_OF_ORDER, REPEATED_STAMP, UDP_HEADER, UDP_MAGIC, DepthFrame, NewestCapture,
                                   ReplayDepth, UdpDepth)
from dprl_flight.observation import encode_sensor_depth

H, W = 4, 5
MAX_RANGE = 50.0


def _sensor_frame():
    """Metres as sensors and older logs give them: 3 m returns, no data (0, negative, NaN, +-inf) and beyond range."""
    d = np.full((H, W), 3.0, np.float32)
    d[0, :] = [0.0, -1.0, np.nan, np.inf, -np.inf]
    d[1, :2] = [60.0, 1e6]
    d[1, 2] = MAX_RANGE
    return d


def _assert_conventional(frame, raw, no_data=5):
    """The frame holds the log's convention: every pixel without a return within range exactly max_range, the
    rest as measured; the no-data pixels counted; the policy's encoding of it the same as of the raw frame."""
    assert frame.depth_m.dtype == np.float32 and np.isfinite(frame.depth_m).all()
    expected = np.where(np.isfinite(raw) & (raw > 0), np.minimum(raw, MAX_RANGE), MAX_RANGE).astype(np.float32)
    np.testing.assert_array_equal(frame.depth_m, expected)
    assert frame.no_data_pixels == no_data
    np.testing.assert_array_equal(encode_sensor_depth(frame.depth_m, MAX_RANGE), encode_sensor_depth(raw, MAX_RANGE))


def _frame(t, metres=3.0, t_arrival=None):
    return DepthFrame(t, np.full((H, W), metres, np.float32), t_arrival=t_arrival)


# ------------------------------------------------------------------------------------------ the newest capture


def test_newest_capture_keeps_the_latest_stamp_whatever_the_arrival_order():
    keep = NewestCapture()
    new, old = _frame(10.2, 1.5), _frame(10.0, 50.0, t_arrival=10.3)
    assert keep.offer(new) is None and keep.frame is new
    assert keep.offer(old) == OUT_OF_ORDER and keep.frame is new  # arrived last, captured first
    newer = _frame(10.4)
    assert keep.offer(newer) is None and keep.frame is newer


def test_newest_capture_keeps_the_first_arrival_of_a_repeated_stamp():
    keep = NewestCapture()
    first = _frame(5.0, t_arrival=5.01)
    keep.offer(first)
    assert keep.offer(_frame(5.0, t_arrival=5.02)) == REPEATED_STAMP and keep.frame is first  # not made younger
    again = _frame(5.0, t_arrival=5.01)  # a capture at the same instant of a coarse clock
    assert keep.offer(again) is None and keep.frame is again


# ------------------------------------------------------------------------------------------------------ UDP


@pytest.fixture
def udp():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cam = UdpDepth("127.0.0.1", port, H, W, max_range=MAX_RANGE)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        yield cam, lambda datagram: sender.sendto(datagram, ("127.0.0.1", port))
    finally:
        sender.close()
        cam.close()


def _datagram(pixels, t_ns, enc=1):
    dtype = np.float32 if enc == 1 else np.uint16
    return UDP_HEADER.pack(UDP_MAGIC, H, W, enc, t_ns) + np.asarray(pixels, dtype).tobytes()


def _read(cam, until, timeout=2.0):
    """cam.latest() once `until(cam)` holds (datagrams on loopback arrive within microseconds, not at once)."""
    end = time.monotonic() + timeout
    while True:
        frame = cam.latest(None)
        if until(cam) or time.monotonic() > end:
            return frame
        time.sleep(0.002)


def test_udp_a_late_older_frame_does_not_replace_a_newer_one(udp):
    """The probe's case: a fresh frame shows an obstacle at 1.5 m, then a 0.2 s older obstacle-free frame arrives.
    The policy must keep seeing the obstacle; the late frame is counted as out of order in the status line."""
    cam, send = udp
    now = time.monotonic_ns()
    send(_datagram(np.full((H, W), 1.5), now))
    fresh = _read(cam, lambda c: c.newest.frame is not None)
    assert fresh is not None and np.all(fresh.depth_m == 1.5)
    send(_datagram(np.full((H, W), 50.0), now - 200_000_000))  # read in a later tick: arrived after the newer one
    assert _read(cam, lambda c: c.rejected) is fresh
    # both in one drain, the older one last
    send(_datagram(np.full((H, W), 2.0), now + 1_000_000))
    send(_datagram(np.full((H, W), 50.0), now - 100_000_000))
    frame = _read(cam, lambda c: sum(c.rejected.values()) >= 2)
    assert np.all(frame.depth_m == 2.0) and frame.t == pytest.approx((now + 1_000_000) / 1e9)
    assert cam.rejected == {OUT_OF_ORDER: 2}
    assert cam.stats_line() == "depth: 2 datagrams rejected (out of order 2)"  # what the bridge shows and logs


def test_udp_a_duplicated_datagram_is_refused(udp):
    cam, send = udp
    datagram = _datagram(np.full((H, W), 4.0), time.monotonic_ns())
    send(datagram)
    first = _read(cam, lambda c: c.newest.frame is not None)
    send(datagram)
    assert _read(cam, lambda c: c.rejected) is first
    assert cam.rejected == {REPEATED_STAMP: 1}


def test_udp_no_data_and_beyond_range_arrive_as_max_range(udp):
    """Over the socket, float32 metres and uint16 millimetres: no data used to arrive (and be logged) as +inf and a
    60 m pixel as 60 m; docs/flight_logs.md says both are max_range."""
    cam, send = udp
    raw = _sensor_frame()
    t = time.monotonic_ns()
    send(_datagram(raw, t))
    _assert_conventional(_read(cam, lambda c: c.newest.frame is not None), raw)
    mm = np.full((H, W), 3000, np.uint16)
    mm[0, :2] = 0  # RealSense / OAK-D: 0 = no data
    mm[1, :2] = [60000, 65535]
    send(_datagram(mm, t + 1000, enc=2))
    frame = _read(cam, lambda c: c.newest.frame.t > t / 1e9)
    _assert_conventional(frame, mm.astype(np.float32) / 1000.0, no_data=2)
    assert cam.rejected == {}


# --------------------------------------------------------------------------------------------------- replay


def _recording(path, frames):
    """An MCAP of /camera/depth RawImages [(log time ns, capture stamp ns, pixels, encoding)], written as another
    recorder would (a capture stamp of its own in each message, log time at receipt)."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap_protobuf.writer import Writer

    with open(path, "wb") as f, Writer(f) as writer:
        for t_log, t_capture, pixels, enc in frames:
            img = np.ascontiguousarray(pixels, dtype="<f4" if enc == "32FC1" else "<u2")
            msg = RawImage(frame_id="camera", width=img.shape[1], height=img.shape[0], encoding=enc,
                           step=img.strides[0], data=img.tobytes())
            msg.timestamp.FromNanoseconds(t_capture)
            writer.write_message("/camera/depth", msg, log_time=t_log, publish_time=t_log)
    return path


def test_replay_feeds_the_recording_in_capture_order_and_counts_what_it_skips(tmp_path):
    s = 1_000_000_000
    path = _recording(tmp_path / "rec.mcap", [
        (1 * s, 1 * s, np.full((H, W), 1.0), "32FC1"),
        (2 * s, 2 * s, np.full((H, W), 2.0), "32FC1"),
        (3 * s, 1 * s + s // 2, np.full((H, W), 9.0), "32FC1"),  # received last, captured between the first two
        (4 * s, 4 * s, np.full((H, W), 4000), "16UC1"),  # millimetres
        (5 * s, 5 * s, np.zeros((H, W)), "8UC1"),  # not depth
    ])
    clock = ManualClock()
    replay = ReplayDepth(path, clock=clock)
    got = []
    while (frame := replay.latest(None)) is not None:
        got.append((frame.t, float(frame.depth_m[0, 0])))
        clock.advance(0.1)
    assert [d for _, d in got] == [1.0, 2.0, 4.0]  # the late, older frame skipped
    assert [t for t, _ in got] == pytest.approx([1000.0, 1000.1, 1000.2])  # stamped when fed, one per call
    assert replay.rejected == {OUT_OF_ORDER: 1, "bad encoding": 1}
    assert replay.stats_line() == "depth: 2 frames rejected (bad encoding 1, out of order 1)"


def test_replay_of_a_dprl_fly_log_feeds_its_frames(tmp_path):
    """A log as the bridge writes it (FlightLogWriter.depth) replays frame for frame (the source used to hand the
    reader's message dict to numpy and fail on the first frame)."""
    from dprl_flight.flightlog.writer import FlightLogWriter

    frames = [np.full((H, W), v, np.float32) for v in (3.0, 7.5, 50.0)]
    log = FlightLogWriter(tmp_path / "flight.mcap")
    for i, img in enumerate(frames):
        log.depth(1_000_000_000 + i * 100_000_000, img)
    log.close()
    replay = ReplayDepth(tmp_path / "flight.mcap", clock=ManualClock())
    for img in frames:
        np.testing.assert_array_equal(replay.latest(None).depth_m, img)
    assert replay.latest(None) is None and replay.stats_line() == ""


def test_replay_of_an_older_log_feeds_the_convention(tmp_path):
    """A log of an older dprl-fly's UDP source (+inf for no data, 60 m beyond range) or of another camera is fed, and
    so logged again, as today's frames: no data and beyond range at max_range."""
    raw = _sensor_frame()
    mm = np.full((H, W), 3000, np.uint16)
    mm[0, :3] = 0
    path = _recording(tmp_path / "old.mcap", [(1_000_000_000, 1_000_000_000, raw, "32FC1"),
                                              (2_000_000_000, 2_000_000_000, mm, "16UC1")])
    replay = ReplayDepth(path, clock=ManualClock(), max_range=MAX_RANGE)
    _assert_conventional(replay.latest(None), raw)
    _assert_conventional(replay.latest(None), mm.astype(np.float32) / 1000.0, no_data=3)


# ------------------------------------------------------------------------------------------------------ sim


def _sim_world():
    from dprl_flight.sim.world import World

    cyl = np.array([[0.6, 0.0, 0.2, 10.0], [6.0, 1.0, 1.0, 10.0]])  # a pole inside stereo's minimum range, a far one
    return World(cylinders=cyl, bounds=np.array([[-50.0, 50.0], [-50.0, 50.0], [0.0, 20.0]]),
                 start=np.array([0.0, 0.0, 1.0]))


@pytest.fixture(scope="module")
def small_cfg():
    from dprl_flight.config import load_config

    return load_config(None, ["camera.width=20", "camera.height=16", "camera.capture_width=40",
                              "camera.capture_height=32"])


def test_sim_frames_hold_the_convention(small_cfg):
    """The clean render (what the log's no-return paragraph describes: nothing within range is exactly max_range) and
    the stereo model's frame (no data at max_range, counted), each what the simulator's policy would see."""
    from dprl_flight.config import load_config
    from dprl_flight.fly.depth import SimDepth
    from dprl_flight.sim.camera import render_depth
    from dprl_flight.sim.noise import NoiseModel

    world, pose = _sim_world(), (0.0, 0.0, 1.0, 0.0)
    c = small_cfg.camera
    clean = SimDepth(small_cfg, world, clock=ManualClock()).latest(pose)
    render = render_depth(world.cylinders, pose, c)
    np.testing.assert_array_equal(clean.depth_m, render)
    assert (clean.depth_m == c.max_range).any() and clean.depth_m.max() == c.max_range and clean.no_data_pixels == 0

    cfg = load_config(None, ["camera.width=20", "camera.height=16", "camera.capture_width=40",
                             "camera.capture_height=32", "noise.model=stereo", "camera.stereo_baseline=0.05",
                             "noise.invalid_fraction=0.05"])
    frame = SimDepth(cfg, world, noisy=True, seed=5, clock=ManualClock()).latest(pose)
    assert frame.no_data_pixels > 0 and np.isfinite(frame.depth_m).all()
    assert frame.depth_m.min() > 0 and frame.depth_m.max() == c.max_range
    c = cfg.camera
    model = NoiseModel(cfg.noise, 1, [5], camera=c)
    clean_u8 = np.empty((1, c.height, c.width), np.uint8)
    noisy_u8 = np.empty_like(clean_u8)
    model.apply_depth(render[None], c.max_range, clean_u8, noisy_u8)
    np.testing.assert_array_equal(encode_sensor_depth(frame.depth_m, c.max_range), noisy_u8[0])


class UdpCameraOnTheFlightClock:
    """Stands in for the flight's depth source: a UdpDepth on the lock-step flight's clock, fed over loopback by a
    camera that sends a fresh frame every tick (4 m, a row without data, a row beyond range) and, every fifth tick,
    one from 0.2 s before (all 50 m) after it."""

    def __init__(self, sim, clock):
        self.clock, self.ticks = clock, 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            self.port = probe.getsockname()[1]
        cfg = sim.cfg.camera
        self.shape = (cfg.height, cfg.width)
        self.max_range = cfg.max_range
        self.inner = UdpDepth("127.0.0.1", self.port, *self.shape, clock=clock, max_range=cfg.max_range)
        self.sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def _send(self, pixels, t):
        self.sender.sendto(UDP_HEADER.pack(UDP_MAGIC, *self.shape, 1, int(t * 1e9))
                           + np.asarray(pixels, np.float32).tobytes(), ("127.0.0.1", self.port))

    def fresh(self):
        d = np.full(self.shape, 4.0, np.float32)
        d[0], d[1] = 0.0, self.max_range + 10.0
        return d

    def latest(self, pose, attitude=None):
        import select

        self.ticks += 1
        now = self.clock.monotonic()
        self._send(self.fresh(), now)
        if self.ticks % 5 == 0:
            self._send(np.full(self.shape, 50.0), now - 0.2)
        select.select([self.inner.sock], [], [], 1.0)
        return self.inner.latest(pose, attitude)

    def stats_line(self):
        return self.inner.stats_line()

    def warm_up(self):
        pass

    def close(self):
        self.sender.close()
        self.inner.close()


def test_the_bridge_reports_out_of_order_frames_and_logs_the_convention(actor_onnx, tmp_path):
    """Through the bridge, lock-step: the reject shows in the status line and as an /events input entry (the
    bridge's existing reporting of the source's stats_line); /camera/depth never holds the late frame, and holds the
    fresh one's no-data and beyond-range rows as max_range."""
    from .test_bridge_lockstep import LockstepFlight

    holder = {}

    def wrap(sim):
        holder["cam"] = UdpCameraOnTheFlightClock(sim, sim.clock)
        return holder["cam"]

    f = LockstepFlight(actor_onnx, tmp_path, wrap_depth=wrap)
    try:
        summary, log = f.run()
    finally:
        holder["cam"].close()
    assert holder["cam"].inner.rejected.get(OUT_OF_ORDER, 0) >= 5, f.out.getvalue()
    assert "out of order" in summary.faults and "out of order" in f.out.getvalue()
    assert any("out of order" in e["text"] for e in log.events("input"))
    cam = holder["cam"]
    expected = np.where(cam.fresh() == 4.0, 4.0, cam.max_range).astype(np.float32)
    images = [img for _, img in log.depth_images()]
    assert images and all(np.array_equal(img, expected) for img in images)


def test_sim_draws_every_solid_kind_of_the_world(small_cfg):
    """--depth sim renders the World (boxes, ellipsoids, raised cylinders; docs/worlds.md), not its cylinders only:
    a wall ahead, a crown and a branch are in the frame as render_depth of the World draws them."""
    from dprl_flight.fly.depth import SimDepth
    from dprl_flight.sim.camera import render_depth
    from dprl_flight.sim.world import World

    world = World(cylinders=np.array([[6.0, 2.0, 0.3, 4.0]]), cylinder_base=np.array([2.0]),
                  boxes=np.array([[8.0, -1.0, 0.3, 3.0, 20.0, 0.0, 3.0]]),
                  ellipsoids=np.array([[10.0, 3.0, 3.0, 1.5, 1.5, 1.0]]),
                  bounds=np.array([[-50.0, 50.0], [-50.0, 50.0], [0.0, 20.0]]), start=np.array([0.0, 0.0, 1.0]))
    pose = (0.0, 0.0, 1.5, 0.0)
    source = SimDepth(small_cfg, world, clock=ManualClock())
    source.warm_up()
    frame = source.latest(pose)
    np.testing.assert_array_equal(frame.depth_m, render_depth(world, pose, small_cfg.camera))
    assert not np.array_equal(frame.depth_m, render_depth(world.cylinders, pose, small_cfg.camera))
    assert frame.depth_m.min() < 9.0  # the wall, near the image's middle


def test_sim_a_surface_at_the_lens_reaches_the_policy_as_near_as_in_training(small_cfg):
    """The renderer's 0 m (the camera on the ground) and the paper noise's near value (uint8 255, decoded to 0 m)
    are surfaces, not missing data: delivered at SURFACE_AT_LENS_M they encode as the simulator encodes them (255),
    where a 0 m read as no data and reached the policy as far. Clean, and noisy with much salt-and-pepper."""
    from dprl_flight.config import load_config
    from dprl_flight.fly.depth import SURFACE_AT_LENS_M, SimDepth
    from dprl_flight.observation import encode_depth
    from dprl_flight.sim.camera import render_depth
    from dprl_flight.sim.noise import NoiseModel

    world, on_ground = _sim_world(), (3.0, -2.0, 0.0, 0.0)
    c = small_cfg.camera
    render = render_depth(world.cylinders, on_ground, c)
    assert (render == 0).any()
    frame = SimDepth(small_cfg, world, clock=ManualClock()).latest(on_ground)
    np.testing.assert_array_equal(frame.depth_m, np.where(render == 0, SURFACE_AT_LENS_M, render))
    np.testing.assert_array_equal(encode_sensor_depth(frame.depth_m, c.max_range), encode_depth(render, c.max_range))

    cfg = load_config(None, ["camera.width=20", "camera.height=16", "camera.capture_width=40",
                             "camera.capture_height=32", "noise.salt_pepper_p=0.2"])
    pose = (0.0, 0.0, 1.0, 0.0)
    frame = SimDepth(cfg, world, noisy=True, seed=3, clock=ManualClock()).latest(pose)
    model = NoiseModel(cfg.noise.fixed(), 1, [3], camera=cfg.camera)
    clean_u8 = np.empty((1, c.height, c.width), np.uint8)
    noisy_u8 = np.empty_like(clean_u8)
    model.apply_depth(render_depth(world.cylinders, pose, c)[None], c.max_range, clean_u8, noisy_u8)
    assert (noisy_u8 == 255).any() and frame.no_data_pixels == 0
    np.testing.assert_array_equal(encode_sensor_depth(frame.depth_m, c.max_range), noisy_u8[0])

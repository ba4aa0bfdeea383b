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

H, W = 4, 5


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
    cam = UdpDepth("127.0.0.1", port, H, W)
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


class UdpCameraOnTheFlightClock:
    """Stands in for the flight's depth source: a UdpDepth on the lock-step flight's clock, fed over loopback by a
    camera that sends a fresh frame (4 m) every tick and, every fifth tick, one from 0.2 s before (50 m) after it."""

    def __init__(self, sim, clock):
        self.clock, self.ticks = clock, 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            self.port = probe.getsockname()[1]
        cfg = sim.cfg.camera
        self.shape = (cfg.height, cfg.width)
        self.inner = UdpDepth("127.0.0.1", self.port, *self.shape, clock=clock)
        self.sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def _send(self, metres, t):
        self.sender.sendto(UDP_HEADER.pack(UDP_MAGIC, *self.shape, 1, int(t * 1e9))
                           + np.full(self.shape, metres, np.float32).tobytes(), ("127.0.0.1", self.port))

    def latest(self, pose, attitude=None):
        import select

        self.ticks += 1
        now = self.clock.monotonic()
        self._send(4.0, now)
        if self.ticks % 5 == 0:
            self._send(50.0, now - 0.2)
        select.select([self.inner.sock], [], [], 1.0)
        return self.inner.latest(pose, attitude)

    def stats_line(self):
        return self.inner.stats_line()

    def warm_up(self):
        pass

    def close(self):
        self.sender.close()
        self.inner.close()


def test_the_bridge_reports_out_of_order_frames_and_never_logs_one(actor_onnx, tmp_path):
    """Through the bridge, lock-step: the reject shows in the status line and as an /events input entry (the
    bridge's existing reporting of the source's stats_line), and /camera/depth never holds the late frame."""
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
    images = [img for _, img in log.depth_images()]
    assert images and all(np.all(img == 4.0) for img in images)

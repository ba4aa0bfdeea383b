"""dprl-replay --serve: a recorded flight played back live on a Foxglove WebSocket server, every channel with the
file's schemas and message bytes in log-time order, paced by log time; playback control; errors are one line."""

from __future__ import annotations

import contextlib
import io
import json
import re
import struct
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed

from dprl_flight.cli.replay import main as replay_main
from dprl_flight.flightlog.live import LiveServer, LiveServerError
from dprl_flight.flightlog.reader import FlightLogError, read_flight_log
from dprl_flight.flightlog.serve import Replay, load_recording
from dprl_flight.flightlog.writer import FlightLogWriter
from dprl_flight.sim.world import World

N_TICKS = 40
DT_NS = 100_000_000  # 0.1 s: a 3.9 s flight
T0_NS = 1_700_000_000_000_000_000


class FoxgloveClient:
    """A minimal Foxglove WebSocket client (subprotocol foxglove.sdk.v1): advertisements, subscriptions, and the
    binary messageData frames (opcode 0x01, uint32 subscription id, uint64 log time, payload)."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=5,
                                                    max_size=None))
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}  # channel id -> its advertisement
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self.messages: list[tuple[str, int, bytes]] = []  # (topic, log time, payload) in arrival order
        self.times: list[int] = []  # the server's time frames (opcode 0x02)
        self.states: list[dict] = []  # playback states (opcode 0x05), each with the number of messages before it

    def close(self) -> None:
        self._stack.close()

    def subscribe(self, channel_ids, again: bool = False) -> None:
        subs = []
        for c in channel_ids:
            if c in self.subscriptions.values() and not again:
                continue
            sid = len(self.subscriptions) + 1
            self.subscriptions[sid] = c
            subs.append({"id": sid, "channelId": c})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def pump(self, done, timeout: float = 10.0, subscribe_all: bool = True) -> None:
        """Read frames until `done(self)` or `timeout` s; subscribes to every channel as it is advertised."""
        end = time.monotonic() + timeout
        while not done(self) and time.monotonic() < end:
            try:
                frame = self.ws.recv(timeout=max(0.01, min(0.2, end - time.monotonic())))
            except TimeoutError:
                continue
            except ConnectionClosed:  # the server stopped
                return
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    self.server_info = msg
                elif msg.get("op") == "advertise":
                    new = [ch["id"] for ch in msg["channels"] if ch["id"] not in self.channels]
                    self.channels.update({ch["id"]: ch for ch in msg["channels"]})
                    if subscribe_all:
                        self.subscribe(new)
                elif msg.get("op") == "status":
                    # foxglove-sdk 0.30 can refuse a subscription sent right after an advertisement while it is
                    # still registering the channel ("Unknown channel ID: N"; dprl_flight/flightlog/live.py): again
                    m = re.search(r"[Uu]nknown channel(?: ID)?:? (\d+)", str(msg.get("message", "")))
                    if m and int(m.group(1)) in self.channels:
                        time.sleep(0.05)
                        self.subscribe([int(m.group(1))], again=True)
            elif frame[0] == 0x01:
                sid, t = struct.unpack_from("<IQ", frame, 1)
                self.messages.append((self.channels[self.subscriptions[sid]]["topic"], t, bytes(frame[13:])))
            elif frame[0] == 0x02:
                self.times.append(struct.unpack_from("<Q", frame, 1)[0])
            elif frame[0] == 0x05:
                status, current, speed, did_seek, n = struct.unpack_from("<BQfBI", frame, 1)
                self.states.append({"status": ("playing", "paused", "buffering", "ended")[status], "time": current,
                                    "speed": speed, "did_seek": bool(did_seek), "after": len(self.messages),
                                    "request_id": bytes(frame[19:19 + n]).decode()})

    def playback_request(self, play: bool, speed: float, seek_ns: int | None, request_id: str) -> None:
        """A playback control request (binary opcode 0x03: command, speed, had_seek, seek time, request id)."""
        rid = request_id.encode()
        self.ws.send(bytes([0x03, 0 if play else 1]) + struct.pack("<fBQI", speed, seek_ns is not None, seek_ns or 0,
                                                                     len(rid)) + rid)


def write_short_flight(path: Path) -> None:
    world = World(cylinders=[[9.0, 4.0, 2.5, 15.0]], bounds=[[-50, 50], [-50, 50], [0.2, 15]],
                  start=[0.0, 0.0, 5.0], goal=[30.0, 0.0, 5.0], name="one-pillar")
    rng = np.random.default_rng(0)
    with FlightLogWriter(path, metadata={"software": {"who": "test_serve"}}, chunk_size=8192) as log:
        log.obstacles(T0_NS, world)
        log.event(T0_NS, "mode", "OFFBOARD", mode="OFFBOARD")
        for i in range(N_TICKS):
            t = T0_NS + i * DT_NS
            pos = [0.3 * i, 0.0, 5.0]
            log.depth(t, rng.uniform(0.5, 50.0, (12, 16)).astype(np.float32))
            log.pose(t, pos, 0.0)
            log.vehicle_state(t, {"position_enu": pos, "velocity_enu": [3.0, 0.0, 0.0], "yaw": 0.0})
            log.policy_tick(t, rng.integers(0, 256, (1, 1, 12, 16), dtype=np.uint8),
                            rng.uniform(-1, 1, (1, 8)).astype(np.float32), np.zeros(4, np.float32))
        log.event(T0_NS + (N_TICKS - 1) * DT_NS, "end", "goal reached", reason="goal reached")


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("serve") / "flight.mcap"
    write_short_flight(path)
    return path


def _serve_in_thread(replay: Replay) -> tuple[threading.Thread, dict]:
    out: dict = {}
    thread = threading.Thread(target=lambda: out.update(replay.run()), daemon=True)
    thread.start()
    return thread, out


def test_the_recording_is_the_files_channels_schemas_and_bytes(flight):
    from mcap.reader import make_reader

    rec = load_recording(flight)
    log = read_flight_log(flight)
    assert rec.problem is None
    assert {t: c.schema_name for t, c in rec.channels.items()} == log.schemas
    assert {t: sum(1 for _, topic, _ in rec.messages if topic == t) for t in rec.channels} == \
        {t: len(m) for t, m in log.topics.items()}
    times = [t for t, _, _ in rec.messages]
    assert times == sorted(times) and rec.start == T0_NS and rec.end == T0_NS + (N_TICKS - 1) * DT_NS
    with open(flight, "rb") as f:
        reader = make_reader(f)
        raw = {(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()}
        schemas = {ch.topic: bytes(s.data) for s, ch, _ in reader.iter_messages()}
    assert set((topic, t, data) for t, topic, data in rec.messages) == raw
    assert {t: c.schema_data for t, c in rec.channels.items()} == schemas


def test_a_viewer_gets_every_message_in_log_time_order_at_the_rate(flight):
    rec = load_recording(flight)
    rate = 5.0
    with Replay(rec, 0, rate=rate) as replay:  # waits for the viewer's subscription
        assert replay.url == f"ws://127.0.0.1:{replay.port}" and replay.port > 0
        thread, stats = _serve_in_thread(replay)
        client = FoxgloveClient(replay.url)
        try:
            client.pump(lambda c: len(c.messages) >= len(rec.messages), timeout=15.0)
        finally:
            client.close()
        thread.join(5.0)
    assert not thread.is_alive()
    assert client.server_info is not None and "playbackControl" in client.server_info.get("capabilities", [])
    advertised = {ch["topic"]: ch for ch in client.channels.values()}
    assert {t: ch["schemaName"] for t, ch in advertised.items()} == \
        {t: c.schema_name for t, c in rec.channels.items()}
    assert {t: ch["encoding"] for t, ch in advertised.items()} == \
        {t: c.message_encoding for t, c in rec.channels.items()}
    assert client.messages == [(topic, t, data) for t, topic, data in rec.messages]  # every one, in order
    expected = rec.duration_s / rate  # 0.78 s
    assert stats["messages"] == len(rec.messages)
    assert 0.9 * expected <= stats["wall_s"] <= expected + 1.0, (stats, expected)


def test_the_viewers_timeline_pauses_seeks_and_speeds_up_the_playback(flight):
    from foxglove.websocket import PlaybackCommand, PlaybackStatus

    rec = load_recording(flight)
    with Replay(rec, 0, rate=1.0, wait=False) as replay:
        thread, stats = _serve_in_thread(replay)
        time.sleep(0.4)
        state = replay._on_control(types.SimpleNamespace(playback_command=PlaybackCommand.Pause, playback_speed=1.0,
                                                         seek_time=None, request_id="pause"))
        assert state.status == PlaybackStatus.Paused and state.request_id == "pause"
        time.sleep(0.2)
        paused_at = replay.messages_sent
        assert 0 < paused_at < len(rec.messages) / 2
        time.sleep(0.4)
        assert replay.messages_sent == paused_at  # paused: nothing more
        t_play = time.monotonic()
        replay._on_control(types.SimpleNamespace(playback_command=PlaybackCommand.Play, playback_speed=1.0,
                                                 seek_time=None, request_id="play"))
        time.sleep(0.25)
        resumed, played = replay.messages_sent - paused_at, time.monotonic() - t_play
        # 5-message ticks at 10 Hz over what was played (a loaded machine oversleeps): no catching up on the 0.6 s
        # pause, which would send 30 more at once
        assert 0 < resumed <= 5 * (played * 10 + 2), (resumed, played)
        replay._on_control(types.SimpleNamespace(playback_command=PlaybackCommand.Pause, playback_speed=1.0,
                                                 seek_time=None, request_id="pause"))
        time.sleep(0.2)
        paused_at = replay.messages_sent
        seek = T0_NS + 30 * DT_NS
        state = replay._on_control(types.SimpleNamespace(playback_command=PlaybackCommand.Play, playback_speed=20.0,
                                                         seek_time=seek, request_id="seek"))
        assert state.did_seek and state.current_time == seek and state.playback_speed == 20.0
        thread.join(5.0)
        assert not thread.is_alive()
    ticks_after = sum(1 for t, topic, _ in rec.messages if topic == "/pose" and t >= seek)
    assert ticks_after == N_TICKS - 30
    # the messages before the pause, the latched obstacles again at the seek, then those from the seek time on
    assert stats["messages"] == paused_at + 1 + sum(1 for t, _, _ in rec.messages if t >= seek)


def test_the_timeline_controls_the_playback_over_the_wire(flight):
    """The Foxglove app's playback requests, as it sends them: the server answers each with its state; after a seek
    the latched obstacles come again (after the answer, which clears the viewer's panels), then the messages from
    the new time on; the end is announced."""
    rec = load_recording(flight)
    with Replay(rec, 0, rate=1.0) as replay:
        thread, stats = _serve_in_thread(replay)
        client = FoxgloveClient(replay.url)
        try:
            client.pump(lambda c: len(c.messages) >= 30, timeout=5.0)
            client.playback_request(False, 1.0, None, "pause-1")
            client.pump(lambda c: any(st["request_id"] == "pause-1" for st in c.states), timeout=3.0)
            client.pump(lambda c: False, timeout=0.3)
            paused_at = len(client.messages)
            client.pump(lambda c: False, timeout=0.4)
            assert len(client.messages) == paused_at  # paused
            seek = T0_NS + 30 * DT_NS
            client.playback_request(True, 20.0, seek, "seek-1")
            client.pump(lambda c: any(st["status"] == "ended" for st in c.states), timeout=5.0)
            client.pump(lambda c: False, timeout=0.3)  # the end's state is control plane: it may pass the last data
        finally:
            client.close()
        thread.join(3.0)
    states = {st["request_id"]: st for st in client.states if st["request_id"]}
    assert states["pause-1"]["status"] == "paused" and not states["pause-1"]["did_seek"]
    answer = states["seek-1"]
    assert answer["status"] == "playing" and answer["did_seek"] and answer["time"] == seek and answer["speed"] == 20
    assert client.states[0]["status"] == "playing" and client.states[-1]["status"] == "ended"
    after = client.messages[answer["after"]:]
    assert after[0][0] == "/world/obstacles"  # the scene as of the new time, after the answer
    assert after[1:] == [(topic, t, data) for t, topic, data in rec.messages if t >= seek]
    assert client.times == sorted(client.times) and client.times[-1] == rec.end  # the viewer's clock (forward seek)
    assert stats["messages"] == len(client.messages)


def test_the_cli_serves_prints_the_url_and_names_bad_input_in_one_line(flight, tmp_path, capsys):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert replay_main([str(flight), "--serve", "0", "--rate", "50", "--no-wait"]) == 0
    text = out.getvalue()
    assert "ws://127.0.0.1:" in text and f"played {len(load_recording(flight).messages)} messages" in text
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all" * 10)
    with LiveServer(0) as taken:
        for argv in ([str(tmp_path / "missing.mcap"), "--serve"], [str(garbage), "--serve", "0"],
                     [str(flight), "--serve", f"127.0.0.1:{taken.port}"], [str(flight), "--serve", "nohost:1"]):
            capsys.readouterr()
            assert replay_main(argv) == 2, argv
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("dprl-replay: error: "), (argv, err)
    with pytest.raises(SystemExit) as exc:
        replay_main([str(flight), "--serve", "0", "--policy", "x.onnx"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        replay_main([str(flight), "--rate", "2"])  # --rate without --serve


def test_a_log_cut_short_plays_what_was_written_and_an_empty_one_is_an_error(flight, tmp_path):
    data = flight.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    rec = load_recording(cut)
    assert rec.problem and 0 < len(rec.messages) < len(load_recording(flight).messages)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(data[:8])
    with pytest.raises(FlightLogError, match="no message to play"):
        load_recording(empty)
    with pytest.raises(LiveServerError):
        Replay(load_recording(flight), "nohost:0")


def test_a_viewer_that_connects_late_still_gets_the_obstacles(flight):
    rec = load_recording(flight)
    with Replay(rec, 0, rate=1.0, wait=False) as replay:
        thread, _ = _serve_in_thread(replay)
        time.sleep(0.3)  # the obstacles (at the first instant) have been sent to nobody
        assert replay.messages_sent > 0
        client = FoxgloveClient(replay.url)
        try:
            client.pump(lambda c: any(topic == "/world/obstacles" for topic, _, _ in c.messages), timeout=3.0)
        finally:
            client.close()
        obstacles = [(t, data) for topic, t, data in client.messages if topic == "/world/obstacles"]
        assert obstacles == [(t, data) for t, topic, data in rec.messages if topic == "/world/obstacles"]
        replay.stop()
        thread.join(3.0)
        assert not thread.is_alive()


def test_ctrl_c_stops_a_looping_replay_cleanly(flight):
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.replay", str(flight), "--serve", "0", "--loop",
                             "--rate", "5", "--no-wait"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert "ws://127.0.0.1:" in first and "(looping)" in first, first
        time.sleep(1.0)  # past the end of the 3.9 s log at 5x: looping
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "stopped" in out and "Traceback" not in err, (out, err)


@pytest.mark.parametrize("server", ["live", "replay"])
def test_500_junk_frames_cost_two_stderr_lines_not_500(flight, capsys, server):
    """Observed: any local client wrote one dprl-fly stderr line per invalid message (foxglove-sdk logs each):
    548 lines for 500 junk frames. Now the first is printed and the rest summed up (here at the stop)."""
    from websockets.sync.client import connect

    from dprl_flight.flightlog.live import invalid_messages

    serving = LiveServer(0, name="dprl-fly") if server == "live" else Replay(load_recording(flight), 0)
    capsys.readouterr()
    try:
        with connect(serving.url, subprotocols=["foxglove.sdk.v1"], open_timeout=5, close_timeout=1) as ws:
            for i in range(500):  # junk text, an unknown binary opcode, an unknown op quoting a terminal escape
                ws.send(f"junk {i}" if i % 3 == 0 else bytes([0x07, i % 256]) if i % 3 == 1
                        else json.dumps({"op": "\x1b[2J" + "x" * 500}))
            end = time.monotonic() + 10
            while invalid_messages.count < 500 and time.monotonic() < end:
                time.sleep(0.02)
            assert invalid_messages.count == 500
            serving.stop()  # the summary line: printed when the last server stops
    finally:
        serving.stop()
    err = capsys.readouterr().err.strip().splitlines()
    prog = "dprl-fly" if server == "live" else "dprl-replay"
    assert len(err) == 2, err
    assert err[0].startswith(f"{prog}: warning: live view: invalid message from 127.0.0.1:"), err
    assert err[1].startswith(f"{prog}: warning: live view: 499 more invalid messages from clients (500 in all), "
                             "last: from 127.0.0.1:"), err
    assert all("\x1b" not in line and len(line) < 400 for line in err), err

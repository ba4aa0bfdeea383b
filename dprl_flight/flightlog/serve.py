"""Play a recorded flight log back live: every channel of an MCAP file served on a Foxglove WebSocket server with
its original schema and message bytes, paced by log time at `rate` x real time (`dprl-replay FILE --serve`).

`load_recording` reads the file record by record (schemas, channels, raw message bytes, sorted by log time:
nothing is decoded or re-encoded, so a viewer receives exactly what the file holds). It is untrusted input: each
chunk is decompressed by the flight log reader's bounded `decompress_chunk` (at most its stated size, <= 256 MiB),
never by mcap's reader, which expands a chunk to whatever it claims. A chunk that cannot be read is skipped and a
file cut short or damaged part-way is played up to what could be read (`Recording.problem` says what was lost);
a file with nothing to play (not MCAP, no message) is a `FlightLogError` (dprl_flight.flightlog.reader: the CLIs
exit 2 on it).

`Replay` serves it. The server advertises every channel of the file at once and, by default, starts playing when
the first viewer subscribes (so a viewer sees the flight from its start; `wait=False` starts at once). The viewer's
timeline controls the playback: the server offers Foxglove's playback control (`playback_time_range` = the log's
first to last log time), so the app's play / pause, speed and seek act on it (a seek sends the latched topics'
last message before the new time again: the obstacles, the camera mount and calibration). `loop` starts again at
the end. A message's log time is its original one: the timeline shows the flight as it was recorded.

The server is foxglove-sdk's (its own context), bound like `live.LiveServer`: `[HOST:]PORT`, a bare port binds to
loopback, port 0 picks a free one, a taken port is a `LiveServerError`, and clients' invalid messages are counted,
not printed one line each (`live.invalid_messages`). It is not `LiveServer` itself because the playback control needs
the server started with a time range and a listener of its own.
"""

from __future__ import annotations

import bisect
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError

from dprl_flight.flightlog.live import (DEFAULT_PORT, LATCHED_TOPICS, LiveServerError, invalid_messages,
                                        parse_live_address, ws_url)
from dprl_flight.flightlog.reader import FlightLogError, decompress_chunk

__all__ = ["Recording", "Replay", "load_recording", "DEFAULT_PORT"]

_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_TIME_PERIOD_S = 0.1  # the longest wait between two updates of the viewers' clock
_SEEK_SETTLE_S = 0.05  # after a seek request, before the new time's messages (see run)
_START_GRACE_S = 0.3  # after the first subscription, so that a viewer's other subscriptions arrive too


@dataclass
class ChannelInfo:
    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


@dataclass
class Recording:
    """A flight log's channels (topic -> ChannelInfo, in the file's order) and messages, (log_time, topic, bytes)
    sorted by log time (stable: equal times keep the file's order). problem: the chunks skipped and why the
    reading stopped early, None for a file read whole to its end."""

    path: Path
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    messages: list[tuple[int, str, bytes]] = field(default_factory=list)
    problem: str | None = None

    @property
    def start(self) -> int:
        return self.messages[0][0] if self.messages else 0

    @property
    def end(self) -> int:
        return self.messages[-1][0] if self.messages else 0

    @property
    def duration_s(self) -> float:
        return (self.end - self.start) * 1e-9


def _collect(rec: Recording, schema, channel, message, order: list) -> None:
    if channel.topic not in rec.channels:
        rec.channels[channel.topic] = ChannelInfo(
            channel.topic, schema.name if schema is not None else "", schema.encoding if schema is not None else "",
            bytes(schema.data) if schema is not None else b"", channel.message_encoding)
    order.append((message.log_time, channel.topic, bytes(message.data)))


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, McapError) and text else f"{type(exc).__name__}: {text}" if text else \
        type(exc).__name__


def _chunk_records(chunk) -> list:
    """A chunk's Schema, Channel and Message records. Decompressed by the flight log reader's bounded
    `decompress_chunk` (never more than the chunk's stated size, itself at most MAX_CHUNK_BYTES), its size and CRC
    checked; only the decompressed bytes are handed to mcap's record parser."""
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    data = decompress_chunk(chunk)
    if len(data) != chunk.uncompressed_size:
        raise McapError(f"it decompresses to {len(data) if len(data) <= chunk.uncompressed_size else 'more than'} "
                        f"bytes, the chunk says {chunk.uncompressed_size}")
    plain = Chunk(compression="", data=data, message_start_time=chunk.message_start_time,
                  message_end_time=chunk.message_end_time, uncompressed_crc=chunk.uncompressed_crc,
                  uncompressed_size=chunk.uncompressed_size)
    return breakup_chunk(plain, validate_crc=True)


def load_recording(path) -> Recording:
    """Read every schema, channel and message of the MCAP file `path`; see the module docstring.

    The file is walked record by record through its data section (mcap's readers are not used: they decompress a
    chunk to whatever size it claims, and a small hostile chunk can claim gigabytes). A chunk that cannot be read
    (too large, bad compression, CRC, records that do not parse) is skipped: it costs its own messages, and
    `problem` names it; a record that runs past the end of the file or cannot be parsed ends the reading there."""
    import io
    import mmap
    import struct

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, Message, Schema

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such flight log")
    if path.is_dir():
        raise FlightLogError(f"{path}: is a directory, not an MCAP flight log")
    try:
        with open(path, "rb") as f:
            head = f.read(len(_MAGIC))
            if head != _MAGIC:
                raise FlightLogError(f"{path}: not an MCAP file (bad magic {head[:8]!r})")
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError) as exc:
        raise FlightLogError(f"{path}: cannot read ({exc})") from None
    rec = Recording(path=path)
    items: list[tuple[int, str, bytes]] = []
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    skipped: list[str] = []
    stopped = None

    def add(records) -> None:
        for record in records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                ch = channels[record.channel_id]
                _collect(rec, schemas.get(ch.schema_id), ch, record, items)

    with buf:
        size, pos, chunks = len(buf), len(_MAGIC), 0
        while True:
            if pos >= size:
                stopped = f"no footer: the file ends at byte {size}"
                break
            if size - pos < 9:
                stopped = f"a record header cut short at byte {pos}"
                break
            opcode, length = buf[pos], struct.unpack_from("<Q", buf, pos + 1)[0]
            end = pos + 9 + length
            if end > size:
                stopped = f"a record at byte {pos} claims {length} bytes, past the end of the file ({size} bytes)"
                break
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):  # every message is in the data section
                break
            try:
                body = ReadDataStream(io.BytesIO(buf[pos + 9:end]))
                if opcode == Opcode.CHUNK:
                    chunks += 1
                    chunk = Chunk.read(body)
                    try:
                        records = _chunk_records(chunk)
                    except Exception as exc:  # noqa: BLE001 - zstd, lz4, CRC, struct, EOF: any is a bad chunk
                        skipped.append(f"chunk {chunks} at byte {pos}: {_why(exc)}")
                        records = []
                    add(records)
                elif opcode == Opcode.SCHEMA:
                    add([Schema.read(body)])
                elif opcode == Opcode.CHANNEL:
                    add([Channel.read(body)])
                elif opcode == Opcode.MESSAGE:
                    add([Message.read(body, length)])
            except Exception as exc:  # noqa: BLE001 - a record whose fields do not parse
                stopped = f"an unreadable record at byte {pos} ({_why(exc)})"
                break
            pos = end
    problems = []
    if skipped:
        problems.append(f"{len(skipped)} chunk{'' if len(skipped) == 1 else 's'} skipped, the first {skipped[0]}")
    if stopped:
        problems.append(f"the reading stopped after {len(items)} messages: {stopped}")
    rec.problem = "; ".join(problems) or None
    items.sort(key=lambda item: item[0])
    rec.messages = items
    if not items:
        raise FlightLogError(f"{path}: no message to play" + (f" ({rec.problem})" if rec.problem else ""))
    return rec


class Replay:
    """A recording served live; see the module docstring. `run()` plays it (blocking, in the calling thread) and
    returns when it ends (without `loop`) or `stop()` is called; `stop()` also stops the server."""

    def __init__(self, recording: Recording, address: str | int = DEFAULT_PORT, rate: float = 1.0,
                 loop: bool = False, wait: bool = True, name: str = "dprl-replay", backlog: int = 1024,
                 latched: tuple[str, ...] = LATCHED_TOPICS) -> None:
        import foxglove
        from foxglove.websocket import Capability, PlaybackCommand, PlaybackState, PlaybackStatus

        if not rate > 0:
            raise ValueError(f"the replay rate must be positive, got {rate}")
        self._fg_state, self._fg_status, self._fg_command = PlaybackState, PlaybackStatus, PlaybackCommand
        self.recording = recording
        self.rate = float(rate)
        self.loop = bool(loop)
        self.host, port = parse_live_address(address)
        self._times = [t for t, _, _ in recording.messages]
        self._latched_topics = frozenset(latched)
        self._cond = threading.Condition()
        self._stopped = False
        self._playing = not wait
        self._started = not wait
        self._seek: int | None = None
        self._cursor = 0
        self._current = recording.start
        self._sent_latched: dict[str, tuple[bytes, int]] = {}
        self.messages_sent = 0
        self.loops = 0
        self.play_started: float | None = None  # time.monotonic() when the first message was due
        replay = self

        class _Listener(foxglove.ServerListener):
            def on_subscribe(self, client, channel) -> None:
                replay._on_subscribe(channel.topic, getattr(client, "id", None))

            def on_playback_control_request(self, request):
                return replay._on_control(request)

        self._context = foxglove.Context()
        invalid_messages.attach(name)
        try:
            self._server = foxglove.start_server(
                name=name, host=self.host, port=port, context=self._context, server_listener=_Listener(),
                capabilities=[Capability.Time], message_backlog_size=int(backlog),
                playback_time_range=(recording.start, max(recording.end, recording.start + 1)))
        except RuntimeError as exc:
            invalid_messages.detach()
            raise LiveServerError(f"replay server on {self.host}:{port}: {exc}") from None
        self.port = int(self._server.port)
        self._channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(name=c.schema_name, encoding=c.schema_encoding,
                                                                  data=c.schema_data) if c.schema_name else None,
                                    message_encoding=c.message_encoding, context=self._context)
            for topic, c in recording.channels.items()}

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port)

    def __enter__(self) -> "Replay":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ----------------------------------------------------------------------------------- viewer requests

    def _on_subscribe(self, topic: str, client_id: int | None = None) -> None:
        with self._cond:
            if not self._started:
                self._started = True
                self._playing = True
                self._start_at = time.monotonic() + _START_GRACE_S
                self._cond.notify_all()
                return
            last = self._sent_latched.get(topic)
        if last is None or self._stopped:
            return
        ch = self._channels[topic]  # a late viewer still gets the scene: to that viewer only where the SDK can
        if client_id is not None:
            try:
                ch.log(last[0], log_time=last[1], sink_id=int(client_id))
                return
            except TypeError:  # an SDK without sink_id
                pass
        ch.log(last[0], log_time=last[1])

    def _on_control(self, request):
        with self._cond:
            self._started = True
            self._playing = request.playback_command == self._fg_command.Play
            if request.playback_speed and request.playback_speed > 0:
                self.rate = float(request.playback_speed)
            if request.seek_time is not None:
                self._seek = min(max(int(request.seek_time), self.recording.start), self.recording.end)
            self._cond.notify_all()
            return self._state(request.request_id, did_seek=request.seek_time is not None,
                               current=self._seek if self._seek is not None else self._current)

    def _state(self, request_id: str | None = None, did_seek: bool = False, current: int | None = None):
        ended = self._cursor >= len(self._times) and not self.loop and self._seek is None
        status = (self._fg_status.Ended if ended else
                  self._fg_status.Playing if self._playing else self._fg_status.Paused)
        return self._fg_state(status=status, current_time=int(self._current if current is None else current),
                              playback_speed=self.rate, did_seek=did_seek, request_id=request_id)

    def _broadcast(self, did_seek: bool = False) -> None:
        if self._stopped:
            return
        self._server.broadcast_time(int(self._current))
        self._server.broadcast_playback_state(self._state(did_seek=did_seek))

    # --------------------------------------------------------------------------------------------- playing

    def _send(self, index: int) -> None:
        t, topic, data = self.recording.messages[index]
        self._channels[topic].log(data, log_time=t)
        if topic in self._latched_topics:
            self._sent_latched[topic] = (data, t)
        self.messages_sent += 1

    def _jump(self, t: int) -> None:
        """Move the cursor to the first message at or after `t`; send the latched topics' state as of then."""
        self._cursor = bisect.bisect_left(self._times, t)
        self._current = t
        last: dict[str, int] = {}
        for i in range(self._cursor):
            if self.recording.messages[i][1] in self._latched_topics:
                last[self.recording.messages[i][1]] = i
        for i in sorted(last.values()):
            self._send(i)

    def run(self) -> dict:
        """Play until the end (or, with `loop`, until stop()); returns {"messages", "loops", "wall_s"}: wall_s
        from the start of the playing (after the wait for a viewer) to its end.

        The viewers' clock: the server's time (Foxglove's Time capability) goes out before each instant's messages
        and every _TIME_PERIOD_S while waiting for the next; the playback state (playing / paused / ended, the
        speed) when the playing starts, on a loop, at the end and in answer to each viewer request (a seek's answer
        has did_seek set: the viewer clears its panels)."""
        n = len(self._times)
        t_begin = time.monotonic()
        anchor_wall, anchor_log = None, self.recording.start
        announced = False
        while True:
            with self._cond:
                paused = False
                while not self._stopped and not self._playing and self._seek is None:
                    paused = True
                    self._cond.wait(0.2)
                if self._stopped:
                    break
                start_at = getattr(self, "_start_at", None)
                if start_at is not None:
                    self._start_at = None
                    while not self._stopped and time.monotonic() < start_at:
                        self._cond.wait(start_at - time.monotonic())
                seek, self._seek = self._seek, None
                playing, rate = self._playing, self.rate
            if paused:  # resume from where it paused, not catching up on the time spent paused
                anchor_wall = None
            if seek is not None:
                # the answer to the viewer's request (did_seek: its panels clear) goes out as the request returns:
                # the latched state as of the new time only after it, or the viewer would clear that too
                with self._cond:
                    self._cond.wait(_SEEK_SETTLE_S)
                self._jump(seek)
                anchor_wall, anchor_log = None, seek
                if not self._stopped:
                    self._server.broadcast_time(int(seek))
                continue
            if not playing:
                continue
            if self._cursor >= n:
                if not self.loop:
                    self._current = self.recording.end
                    self._broadcast()  # Ended
                    break
                self.loops += 1
                self._cursor, self._current = 0, self.recording.start
                anchor_wall, anchor_log = None, self.recording.start
                self._broadcast(did_seek=True)  # the viewer clears its panels, as after a seek
                continue
            now = time.monotonic()
            if self.play_started is None:
                self.play_started = now
            if not announced:
                self._broadcast()
                announced = True
            if anchor_wall is None:  # (re)start the clock: the log time `anchor_log` is now
                anchor_wall, anchor_log = now, max(self._current, self.recording.start)
            t = self._times[self._cursor]
            due = anchor_wall + (t - anchor_log) * 1e-9 / rate
            if due > now:
                with self._cond:  # sleep, woken early by a viewer's request or stop()
                    self._cond.wait(min(due - now, _TIME_PERIOD_S))
                    if self.rate != rate:
                        anchor_wall = None
                if anchor_wall is not None and not self._stopped:
                    played = anchor_log + int((time.monotonic() - anchor_wall) * 1e9 * rate)
                    self._current = max(self._current, min(t, played))
                    if due - time.monotonic() > 0.5 * _TIME_PERIOD_S:  # a long gap: the clock still moves
                        self._server.broadcast_time(int(self._current))
            else:
                self._current = t
                if not self._stopped:
                    self._server.broadcast_time(int(t))
                while self._cursor < n and self._times[self._cursor] == t:  # all messages of this instant
                    self._send(self._cursor)
                    self._cursor += 1
        begun = self.play_started if self.play_started is not None else t_begin
        return {"messages": self.messages_sent, "loops": self.loops, "wall_s": time.monotonic() - begun}

    def stop(self, timeout: float = 2.0) -> None:
        """Stop playing and serving. Returns within `timeout` s even when a client is stuck (foxglove-sdk's stop
        waits for every connection to end; the listening socket closes first, the process exit closes the rest)."""
        with self._cond:
            if self._stopped:
                return
            self._stopped = True
            self._cond.notify_all()
        done = threading.Thread(target=self._server.stop, name="replay-server-stop", daemon=True)
        done.start()
        done.join(timeout)
        invalid_messages.detach()  # the last server's stop prints the summary of what was not yet reported

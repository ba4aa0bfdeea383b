"""A live view of a flight: the flight log's channels served on a Foxglove WebSocket server (foxglove-sdk), so the
Foxglove app shows a flight, a SITL vehicle or an evaluation while it runs ("Open connection" -> ws://HOST:PORT).

`LiveServer` is a `writer.LiveSink`: a `FlightLogWriter(path_or_None, live=server)` sends it every message it
writes, with the same topics, schemas and encoded bytes as the MCAP file, so the live view and the log cannot
differ. The server never makes the flight wait: foxglove-sdk queues each client's messages (`backlog` of them) and
drops the oldest when a client does not keep up; `log` only hands the bytes over.

Topics a viewer needs whenever it connects (the obstacles, the camera mount and calibration: written once per
flight) are latched: their last message is sent again, to that client only, when a client subscribes to them.
Channels are advertised on their first message, so a viewer already connected could not have subscribed to that
message in time (the first /events entry, the first depth frame): a channel's first `EARLY_MESSAGES` messages of
its first `EARLY_WINDOW_S` seconds are sent to a client that subscribes within that window.
foxglove-sdk 0.30 sometimes answers a subscription sent right after an advertisement with an "Unknown channel ID"
status (its server is still registering the channel); a client that subscribes again gets it (Foxglove's app
subscribes again when it reconnects).

Stopping never waits on a viewer either: foxglove-sdk's `stop()` waits until every client's connection has ended,
which a stuck client (one that stopped reading, its TCP window full) delays until its TCP connection times out.
`LiveServer.stop()` waits at most `stop_timeout` seconds for it and then returns; the listening socket is closed
first, so no new viewer connects, and the process exiting closes what is left.

A client's invalid messages (junk frames, unknown ops) cost the flight one stderr line, not one each: foxglove-sdk
logs an error per invalid message (through Python's logging, logger `foxglove.websocket.connected_client`), which let
any local client write 548 lines for 500 junk frames. `invalid_messages` counts them: the first is printed, the rest
are summed up ("N invalid messages from clients, last: ...") at most every INVALID_REPORT_PERIOD_S seconds and when
the last server stops. `serve.Replay` (dprl-replay --serve) does the same.
"""

from __future__ import annotations

import ipaddress
import logging
import sys
import threading
import time

__all__ = ["LiveServer", "LiveServerError", "parse_live_address", "ws_url", "DEFAULT_PORT", "LATCHED_TOPICS",
           "EARLY_WINDOW_S", "EARLY_MESSAGES", "INVALID_REPORT_PERIOD_S", "invalid_messages"]

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""
LATCHED_TOPICS = ("/world/obstacles", "/tf_static", "/camera/calibration")
"""Topics whose last message a client gets when it subscribes, however late it connects."""
EARLY_WINDOW_S = 2.0
EARLY_MESSAGES = 16
"""A channel's first messages (at most EARLY_MESSAGES, logged in its first EARLY_WINDOW_S seconds) go to a client
that subscribes within that window: it could not have subscribed before the channel was advertised."""


INVALID_REPORT_PERIOD_S = 30.0
"""The shortest time between two summary lines of clients' invalid messages (see the module docstring)."""
_SDK_CLIENT_LOGGER = "foxglove.websocket.connected_client"  # where foxglove-sdk 0.30 logs "Invalid message from ..."
_INVALID_PREFIX = "Invalid message from "
_MAX_REASON = 160  # characters of a client-provided reason printed (it may quote the client's own bytes)


class _InvalidMessages(logging.Filter):
    """The filter on foxglove-sdk's client logger that turns one record per invalid message into the first one and
    periodic summaries on stderr (module docstring); every other record of the SDK passes unchanged. One per process
    (the SDK's logger is); `attach` / `detach` by each server, the last `detach` prints what is left to say. It stays
    on the logger once attached: a server still closing in the background after `stop()` may log more."""

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()
        self._servers = 0
        self.prog = "dprl-flight"
        self.count = 0  # invalid messages since the first server attached
        self._unreported = 0
        self._last = ""
        self._reported_at = 0.0

    def attach(self, prog: str) -> None:
        with self._lock:
            if self._servers == 0:  # a new serving period: its first invalid message is printed again
                self.prog, self.count, self._unreported, self._last = prog, 0, 0, ""
                logging.getLogger(_SDK_CLIENT_LOGGER).addFilter(self)  # idempotent
            self._servers += 1

    def detach(self) -> None:
        with self._lock:
            self._servers = max(0, self._servers - 1)
            if self._servers == 0:
                self._summary()

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            text = record.getMessage()
        except Exception:  # noqa: BLE001 - a record that cannot format is the SDK's business, not ours
            return True
        if not text.startswith(_INVALID_PREFIX):
            return True
        reason = _printable(text[len(_INVALID_PREFIX):])
        with self._lock:
            self.count += 1
            self._last = reason
            now = time.monotonic()
            if self.count == 1:
                self._reported_at = now
                self._print(f"invalid message from {reason} (further ones are counted: a summary every "
                            f"{INVALID_REPORT_PERIOD_S:g} s at most, and at the end)")
            else:
                self._unreported += 1
                if now - self._reported_at >= INVALID_REPORT_PERIOD_S:
                    self._summary()
        return False

    def _summary(self) -> None:  # under the lock
        if self._unreported:
            self._print(f"{self._unreported} more invalid messages from clients ({self.count} in all), last: from "
                        f"{self._last}")
            self._unreported = 0
            self._reported_at = time.monotonic()

    def _print(self, text: str) -> None:
        print(f"{self.prog}: warning: live view: {text}", file=sys.stderr, flush=True)


def _printable(text: str) -> str:
    """A client-controlled reason as one short, harmless line (no terminal escapes, no newlines)."""
    clean = "".join(c if c.isprintable() else "?" for c in " ".join(text.split()))
    return clean if len(clean) <= _MAX_REASON else clean[:_MAX_REASON] + "..."


invalid_messages = _InvalidMessages()
"""The process's counter of clients' invalid messages (`count`), shared by every live and replay server."""


class LiveServerError(ValueError):
    """The server cannot start: a bad address or a port that is taken (a user error: the CLIs exit 2)."""


def parse_live_address(text: str | int, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """`[HOST:]PORT` -> (host, port). A bare port binds to loopback (`default_host`); any other host is the
    caller's explicit choice. IPv6 hosts in brackets: `[::1]:8765`. Port 0 picks a free port."""
    s = str(text).strip()
    host, port_text = default_host, s
    if s.startswith("["):
        end = s.find("]")
        if end < 0 or not s[end + 1:].startswith(":"):
            raise LiveServerError(f"live address {text!r}: expected [IPV6]:PORT")
        host, port_text = s[1:end], s[end + 2:]
    elif ":" in s:
        host, port_text = s.rsplit(":", 1)
    if not host:
        raise LiveServerError(f"live address {text!r}: empty host")
    try:
        port = int(port_text)
    except ValueError:
        raise LiveServerError(f"live address {text!r}: the port must be a number 0-65535") from None
    if not 0 <= port <= 65535:
        raise LiveServerError(f"live address {text!r}: the port must be a number 0-65535")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise LiveServerError(f"live address {text!r}: {host!r} is not an IP address (or localhost)") from None
    return host, port


def ws_url(host: str, port: int) -> str:
    """The URL a viewer connects to (IPv6 hosts in brackets)."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


class LiveServer:
    """A Foxglove WebSocket server carrying flight-log channels; see the module docstring. `stop()` (or the context
    manager) ends it; stopping twice is harmless."""

    def __init__(self, address: str | int = DEFAULT_PORT, name: str = "dprl-flight", backlog: int = 256,
                 latched: tuple[str, ...] = LATCHED_TOPICS, stop_timeout: float = 2.0) -> None:
        import foxglove  # imported here: only live views need the SDK loaded

        self._foxglove = foxglove
        self.host, port = parse_live_address(address)
        self._context = foxglove.Context()
        self._channels: dict[str, object] = {}
        self._latched_topics = frozenset(latched)
        self._latched: dict[str, tuple[bytes, int]] = {}
        self._early: dict[str, tuple[float, list[tuple[bytes, int]]]] = {}  # topic -> (created, first messages)
        self._lock = threading.Lock()
        self.messages = 0
        self.stop_timeout = float(stop_timeout)
        self.stopped_cleanly: bool | None = None  # after stop(): False if a client kept the SDK's stop waiting
        server = self

        class _Listener(foxglove.ServerListener):
            def on_subscribe(self, client, channel) -> None:  # a late viewer still gets the scene
                server._resend(channel.topic, getattr(client, "id", None))

        invalid_messages.attach(name)
        try:
            self._server = foxglove.start_server(name=name, host=self.host, port=port, context=self._context,
                                                 server_listener=_Listener(), message_backlog_size=int(backlog))
        except RuntimeError as exc:
            invalid_messages.detach()
            raise LiveServerError(f"live view on {self.host}:{port}: {exc}") from None
        self.port = int(self._server.port)
        self._stopped = False

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port)

    def __enter__(self) -> "LiveServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> None:
        """Advertise `topic` (idempotent): what a FlightLogWriter calls on a topic's first message."""
        with self._lock:
            if topic in self._channels:
                return
            fg = self._foxglove
            self._early[topic] = (time.monotonic(), [])
            self._channels[topic] = fg.Channel(
                topic, schema=fg.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data)),
                message_encoding=message_encoding, context=self._context)

    def log(self, topic: str, data: bytes, log_time: int) -> None:
        """Send one encoded message (never blocks on a client); the topic must have been advertised."""
        ch = self._channels[topic]
        if topic in self._latched_topics:
            with self._lock:
                self._latched[topic] = (bytes(data), int(log_time))
        elif topic in self._early:
            with self._lock:
                created, first = self._early.get(topic, (0.0, []))
                if time.monotonic() - created < EARLY_WINDOW_S and len(first) < EARLY_MESSAGES:
                    first.append((bytes(data), int(log_time)))
                else:
                    self._early.pop(topic, None)
        if not self._stopped:
            ch.log(bytes(data), log_time=int(log_time))
            self.messages += 1

    def _resend(self, topic: str, client_id: int | None = None) -> None:
        with self._lock:
            ch = self._channels.get(topic)
            if topic in self._latched:
                pending = [self._latched[topic]]
            else:
                created, first = self._early.get(topic, (0.0, []))
                pending = list(first) if time.monotonic() - created < EARLY_WINDOW_S else []
        if ch is None or self._stopped:
            return
        for data, log_time in pending:
            if client_id is not None:
                try:  # to the subscribing client only (its id is its sink id), not again to every viewer
                    ch.log(data, log_time=log_time, sink_id=int(client_id))
                    continue
                except TypeError:  # an SDK without sink_id
                    client_id = None
            ch.log(data, log_time=log_time)

    def stop(self) -> None:
        """Stop serving: returns within `stop_timeout` seconds even when a client is stuck (see the module)."""
        if self._stopped:
            return
        self._stopped = True
        done = threading.Event()

        def _stop() -> None:
            try:
                self._server.stop()
            finally:
                done.set()

        threading.Thread(target=_stop, name="live-server-stop", daemon=True).start()
        self.stopped_cleanly = done.wait(self.stop_timeout)
        invalid_messages.detach()  # the last server's stop prints the summary of what was not yet reported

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
"""

from __future__ import annotations

import ipaddress
import threading
import time

__all__ = ["LiveServer", "LiveServerError", "parse_live_address", "ws_url", "DEFAULT_PORT", "LATCHED_TOPICS",
           "EARLY_WINDOW_S", "EARLY_MESSAGES"]

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""
LATCHED_TOPICS = ("/world/obstacles", "/tf_static", "/camera/calibration")
"""Topics whose last message a client gets when it subscribes, however late it connects."""
EARLY_WINDOW_S = 2.0
EARLY_MESSAGES = 16
"""A channel's first messages (at most EARLY_MESSAGES, logged in its first EARLY_WINDOW_S seconds) go to a client
that subscribes within that window: it could not have subscribed before the channel was advertised."""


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

        try:
            self._server = foxglove.start_server(name=name, host=self.host, port=port, context=self._context,
                                                 server_listener=_Listener(), message_backlog_size=int(backlog))
        except RuntimeError as exc:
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

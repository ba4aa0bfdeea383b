"""A small Foxglove WebSocket client for the live-view tests and benchmarks (the `websockets` package, sync client).

Protocol (foxglove-sdk's server, subprotocol "foxglove.sdk.v1"): JSON text frames "serverInfo", "advertise"
(channels: id, topic, encoding, schemaName, schema, schemaEncoding), "unadvertise", "status"; the client sends
{"op": "subscribe", "subscriptions": [{"id": SUB, "channelId": CH}]}; data arrives as binary frames: opcode 0x01,
uint32 LE subscription id, uint64 LE log time (ns), payload. Channels are advertised lazily (on their first
message), so a client subscribes to each advertisement as it comes, with a new subscription id each time.
foxglove-sdk 0.30 sometimes refuses a subscription sent right after the advertisement ("Unknown channel ID: N"
status: its server is still registering the channel): the client subscribes to that channel again (`retries`).

`FoxgloveClient(url)` reads in a background thread and keeps every message; `read=False` makes a stuck viewer:
it subscribes to what is advertised until `stall_after` (a predicate on its channels) holds, then never reads
again (a small socket receive buffer, and websockets' own queue of one frame, so the server sees a stalled TCP
peer at once). Loopback only, every wait bounded; `close()` ends it.
"""

from __future__ import annotations

import json
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Callable
from urllib.parse import urlparse

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


@dataclass
class Message:
    topic: str
    log_time: int
    data: bytes
    t_received: float = field(default=0.0)  # time.monotonic() when it arrived


class FoxgloveClient:
    def __init__(self, url: str, *, read: bool = True, stall_after: Callable[[dict], bool] | None = None,
                 open_timeout: float = 10.0, rcvbuf: int | None = None) -> None:
        host = urlparse(url).hostname
        assert host in ("127.0.0.1", "localhost", "::1"), f"tests connect on loopback only, not {url}"
        self.url = url
        self.channels: dict[int, dict] = {}  # channel id -> its advertisement
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self.messages: list[Message] = []
        self.server_info: dict | None = None
        self.statuses: list[dict] = []
        self.closed_by_server = False
        self.stalled = False
        self.errors: list[BaseException] = []
        self.retries = 0  # subscriptions sent again after an "Unknown channel ID" status
        self._retry: list[tuple[float, int]] = []
        self._read = read
        self._stall_after = stall_after
        self._stop = threading.Event()
        self._lock = threading.Lock()
        sock = None
        if rcvbuf is not None or not read:
            u = urlparse(url)
            sock = socket.socket(socket.AF_INET6 if ":" in (u.hostname or "") else socket.AF_INET)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf or 4096)
            sock.settimeout(open_timeout)
            sock.connect((u.hostname, u.port))
        self.ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=open_timeout, sock=sock,
                          max_size=None, max_queue=None if read else 1, compression=None, close_timeout=2,
                          legacy=True)  # used without a `with` block: closed by close()
        self.subprotocol = self.ws.subprotocol
        self._thread = threading.Thread(target=self._run, name="foxglove-client", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ queries
    def topics(self) -> dict[str, dict]:
        with self._lock:
            return {c["topic"]: c for c in self.channels.values()}

    def received(self, topic: str) -> list[Message]:
        with self._lock:
            return [m for m in self.messages if m.topic == topic]

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        with self._lock:
            for m in self.messages:
                out[m.topic] = out.get(m.topic, 0) + 1
        return out

    def wait_for(self, predicate: Callable[["FoxgloveClient"], bool], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate(self):
                return True
            if self.closed_by_server and not self._thread.is_alive():
                return predicate(self)
            time.sleep(0.02)
        return predicate(self)

    # ------------------------------------------------------------------ the reader thread
    def _subscribe(self, channel_ids) -> None:
        subs = []
        with self._lock:
            for ch in channel_ids:
                sub = len(self.subscriptions) + 1
                self.subscriptions[sub] = ch
                subs.append({"id": sub, "channelId": ch})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _handle(self, frame) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            op = msg.get("op")
            if op == "serverInfo":
                self.server_info = msg
            elif op == "advertise":
                new = []
                with self._lock:
                    for ch in msg["channels"]:
                        if ch["id"] not in self.channels:
                            new.append(ch["id"])
                        self.channels[ch["id"]] = ch
                self._subscribe(new)
            elif op == "unadvertise":
                with self._lock:
                    for ch in msg.get("channelIds", []):
                        self.channels.pop(ch, None)
            elif op == "status":
                self.statuses.append(msg)
                m = re.search(r"[Uu]nknown channel ID:? (\d+)", str(msg.get("message", "")))
                if m and int(m.group(1)) in self.channels:
                    self._retry.append((time.monotonic() + 0.05, int(m.group(1))))
            return
        data = bytes(frame)
        if data and data[0] == MESSAGE_DATA:
            sub, log_time = struct.unpack_from("<IQ", data, 1)
            with self._lock:
                ch = self.channels.get(self.subscriptions.get(sub, -1))
                self.messages.append(Message(ch["topic"] if ch else f"?{sub}", log_time, data[13:],
                                             time.monotonic()))

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if not self._read and self._stall_after is not None and self._stall_after(self.topics()):
                    self.stalled = True  # from now on: never read again (the socket fills, the server drops)
                    self._stop.wait()
                    return
                due = [ch for t, ch in self._retry if t <= time.monotonic()]
                if due:
                    self._retry = [(t, ch) for t, ch in self._retry if t > time.monotonic()]
                    self.retries += len(due)
                    self._subscribe(due)
                try:
                    frame = self.ws.recv(timeout=0.05)
                except TimeoutError:
                    continue
                self._handle(frame)
        except ConnectionClosed:
            self.closed_by_server = not self._stop.is_set()
        except BaseException as exc:  # reported by the test
            if not self._stop.is_set():
                self.errors.append(exc)

    def close(self) -> None:
        self._stop.set()
        try:
            self.ws.close()
        except Exception:
            pass
        self._thread.join(timeout=10)

    def __enter__(self) -> "FoxgloveClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

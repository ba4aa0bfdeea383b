"""MAVLink transports shared by dprl-fly's link and dprl-sitl: connection strings, sockets / serial ports, framing.

Why not pymavlink's own connections: pymavlink feeds every UDP datagram into one parser buffer, so the leftover of a
bad datagram (a partial frame, or a stray start byte announcing 255 payload bytes) swallows the valid frames of the
datagrams after it; and its `udpin` server sends to every address it ever heard from, so one stranger's datagram
receives (and, on older pymavlink, redirects) the bridge's traffic. Here:

- Datagram links (udpin / udpout / udp) parse each datagram on its own (`Framer.datagram`): a datagram costs at most
  itself, nothing is carried into the next one.
- Stream links (serial, tcp / tcpin) resynchronise (`Framer.feed`): a candidate frame whose CRC or header is bad
  costs one byte, and the scan goes on at the next start byte, so the valid frames inside or after it survive.
- Every dropped byte, frame and datagram is counted (`Transport.stats`).
- A datagram transport records who sent each datagram; the link locks it to the autopilot's address (`lock_peer`),
  after which it sends only there (udpin) and marks everything else as coming from a stranger.

Encoding and decoding use pymavlink's generated ardupilotmega dialect (MAVLink 2 module, which decodes MAVLink 1 and
2 frames alike). Outgoing frames are MAVLink 1 until the peer is seen speaking MAVLink 2 (`Encoder.mavlink1`), as
pymavlink does, unless MAVLINK20 is set in the environment.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

STX_V1, STX_V2 = 0xFE, 0xFD
MAX_FRAME = 10 + 255 + 2 + 13  # MAVLink 2 header + payload + CRC + signature
UDP_MAX = 65535
DEFAULT_BAUD = 115200

KINDS = ("udpin", "udpout", "udp", "tcp", "tcpin")
FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial DEVICE[,BAUD]"


@dataclass(frozen=True)
class Endpoint:
    """A validated connection string: kind is udpin / udpout / tcp / tcpin / serial (`udp:` is udpin)."""

    url: str
    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    @property
    def datagrams(self) -> bool:
        return self.kind in ("udpin", "udpout")


def parse_endpoint(url: str, flag: str = "--mavlink") -> Endpoint:
    """Validate a MAVLink connection string; a ValueError with a one-line message naming `flag` otherwise.

    udpin:HOST:PORT / udp:HOST:PORT (listen), udpout:HOST:PORT (send to), tcp:HOST:PORT (connect), tcpin:HOST:PORT
    (listen), with 1 <= PORT <= 65535; or a serial DEVICE[,BAUD] whose device exists (baud 115200 by default)."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"{flag}: empty connection string (expected {FORMS})")
    url = url.strip()
    head, sep, rest = url.partition(":")
    if sep and head in KINDS:
        kind = "udpin" if head == "udp" else head
        host, sep2, port_text = rest.rpartition(":")
        if not sep2 or not host:
            raise ValueError(f"{flag} {url!r}: expected {head}:HOST:PORT")
        try:
            port = int(port_text)
        except ValueError:
            raise ValueError(f"{flag} {url!r}: port {port_text!r} is not a number") from None
        if not 1 <= port <= 65535:
            raise ValueError(f"{flag} {url!r}: port {port} is outside 1..65535")
        return Endpoint(url, kind, host=host, port=port)
    device, baud = url, DEFAULT_BAUD
    if "," in url and not os.path.exists(url):
        device, _, baud_text = url.rpartition(",")
        try:
            baud = int(baud_text)
        except ValueError:
            raise ValueError(f"{flag} {url!r}: baud rate {baud_text!r} is not a number") from None
        if baud <= 0:
            raise ValueError(f"{flag} {url!r}: baud rate must be > 0, got {baud}")
    if not os.path.exists(device):
        raise ValueError(f"{flag} {url!r}: no such serial device {device!r} (expected {FORMS})")
    return Endpoint(url, "serial", device=device, baud=baud)


# ------------------------------------------------------------------------------------------------ framing


class Framer:
    """Bytes -> pymavlink messages, counting what is dropped (bytes_dropped, frames_dropped: a bad CRC, header or
    unknown message id)."""

    def __init__(self):
        self._decoder = mavlink2.MAVLink(None)
        self._buf = bytearray()  # stream mode: the incomplete tail
        self.bytes_dropped = 0
        self.frames_dropped = 0
        self.frames = 0

    def reset(self) -> None:
        """Forget a stream's incomplete tail (counted as dropped)."""
        self.bytes_dropped += len(self._buf)
        self._buf.clear()

    def datagram(self, data: bytes) -> tuple[list, int]:
        """One whole datagram: (messages, bytes dropped); an incomplete frame at its end is dropped, not kept."""
        before = self.bytes_dropped
        msgs, _ = self._scan(bytes(data), final=True)
        return msgs, self.bytes_dropped - before

    def feed(self, data: bytes) -> list:
        """Stream bytes: the messages completed so far; an incomplete frame is kept for the next call."""
        self._buf += data
        msgs, rest = self._scan(bytes(self._buf), final=False)
        self._buf = bytearray(self._buf[rest:])
        return msgs

    def flush(self) -> list:
        """Stream stalled: scan the kept tail as if nothing more will come (a false start byte waiting for bytes
        that never arrive costs one byte, and the frames behind it are returned)."""
        msgs, _ = self._scan(bytes(self._buf), final=True)
        self._buf.clear()
        return msgs

    @property
    def pending(self) -> int:
        return len(self._buf)

    def _scan(self, buf: bytes, final: bool) -> tuple[list, int]:
        out, i, n = [], 0, len(buf)
        while i < n:
            b = buf[i]
            if b != STX_V1 and b != STX_V2:
                j = _next_start(buf, i)
                self.bytes_dropped += j - i
                i = j
                continue
            if b == STX_V2:
                if n - i < 3:
                    total = None
                else:
                    flags = buf[i + 2]
                    if flags & ~mavlink2.MAVLINK_IFLAG_SIGNED:
                        self._bad(1)
                        i += 1
                        continue
                    total = 10 + buf[i + 1] + 2 + (mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if flags else 0)
            else:
                total = 6 + buf[i + 1] + 2 if n - i >= 2 else None
            if total is None or n - i < total:
                if not final:
                    return out, i  # wait for the rest of this frame (at most MAX_FRAME bytes)
                self._bad(1)  # a datagram's incomplete frame: maybe a stray start byte, so go on after it
                i += 1
                continue
            msg = self._decode(buf[i:i + total])
            if msg is None:
                self._bad(1)  # resynchronise: the next start byte may be inside this false frame
                i += 1
                continue
            out.append(msg)
            self.frames += 1
            i += total
        return out, n

    def _bad(self, nbytes: int) -> None:
        self.bytes_dropped += nbytes
        self.frames_dropped += 1

    def _decode(self, frame: bytes):
        try:
            msg = self._decoder.decode(bytearray(frame))
        except Exception:  # pymavlink raises MAVError (CRC, length), struct errors and others on garbage
            return None
        if isinstance(msg, mavlink2.MAVLink_unknown):
            return None  # an unknown message id: its CRC cannot be checked, so it may be garbage
        return msg


def _next_start(buf: bytes, i: int) -> int:
    a, b = buf.find(b"\xfe", i), buf.find(b"\xfd", i)
    candidates = [x for x in (a, b) if x >= 0]
    return min(candidates) if candidates else len(buf)


class Encoder(mavlink2.MAVLink):
    """pymavlink's encoder writing to a transport; MAVLink 1 frames while `mavlink1` is set."""

    def __init__(self, transport, source_system: int, source_component: int):
        super().__init__(transport, srcSystem=source_system, srcComponent=source_component)
        self.mavlink1 = "MAVLINK20" not in os.environ

    def send(self, mavmsg, force_mavlink1: bool = False) -> None:  # noqa: D401 - pymavlink's signature
        super().send(mavmsg, force_mavlink1=force_mavlink1 or self.mavlink1)


# --------------------------------------------------------------------------------------------- transports


@dataclass
class Packet:
    """What one read produced: a datagram's (or a stream chunk's) messages and where it came from."""

    messages: list
    addr: tuple | None  # the sender (datagram links), None for streams
    bad: bool  # some of its bytes were dropped


class Transport:
    """The common part: an encoder (`mav`), a framer and the drop counters."""

    datagrams = False

    def __init__(self, endpoint: Endpoint, source_system: int, source_component: int):
        self.endpoint = endpoint
        self.framer = Framer()
        self.datagrams_dropped = 0
        self.mav = Encoder(self, source_system, source_component)

    @property
    def stats(self) -> dict[str, int]:
        return {"bytes_dropped": self.framer.bytes_dropped, "frames_dropped": self.framer.frames_dropped,
                "datagrams_dropped": self.datagrams_dropped, "frames": self.framer.frames}

    def receive(self, limit: int = 256) -> list[Packet]:
        raise NotImplementedError

    def write(self, buf: bytes) -> None:
        raise NotImplementedError

    def lock_peer(self, addr) -> None:
        """Datagram links: from now on, only `addr` is the peer."""

    def is_stranger(self, addr) -> bool:
        return False

    def close(self) -> None:
        raise NotImplementedError


class UdpTransport(Transport):
    """udpin (bind HOST:PORT, answer the peers heard) or udpout (send to HOST:PORT); one parse per datagram.

    Until `lock_peer`, a udpin link sends to every address heard (at most 16, newest kept), like pymavlink's; once
    locked, only to that address. Datagrams from others are still parsed (their garbage is counted) but reported
    as strangers' (`is_stranger`)."""

    datagrams = True
    MAX_PEERS = 16

    def __init__(self, endpoint: Endpoint, source_system: int, source_component: int):
        super().__init__(endpoint, source_system, source_component)
        self.listen = endpoint.kind == "udpin"
        self.port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.listen:
                self.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.port.bind((endpoint.host, endpoint.port))
                self.dest = None
            else:
                self.dest = (socket.gethostbyname(endpoint.host), endpoint.port)
            self.port.setblocking(False)
        except BaseException:
            self.port.close()
            raise
        self.peers: list[tuple] = []
        self.peer: tuple | None = None

    def receive(self, limit: int = 256) -> list[Packet]:
        out = []
        for _ in range(limit):
            try:
                data, addr = self.port.recvfrom(UDP_MAX)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # an ICMP port-unreachable for an earlier send: nobody there yet
                continue
            except OSError:
                break
            if self.listen and self.peer is None and addr not in self.peers:
                self.peers.append(addr)
                del self.peers[:-self.MAX_PEERS]
            msgs, dropped = self.framer.datagram(data)
            if dropped:
                self.datagrams_dropped += 1
            out.append(Packet(msgs, addr, dropped > 0))
        return out

    def lock_peer(self, addr) -> None:
        self.peer = addr
        if self.listen:
            self.peers = [addr]

    def is_stranger(self, addr) -> bool:
        return self.peer is not None and addr != self.peer

    def write(self, buf: bytes) -> None:
        targets = [self.dest] if not self.listen else ([self.peer] if self.peer is not None else list(self.peers))
        for addr in targets:
            try:
                self.port.sendto(bytes(buf), addr)
            except OSError:
                pass  # UDP semantics: unreachable / buffer full costs the datagram, never the flight

    def close(self) -> None:
        self.port.close()


class StreamTransport(Transport):
    """A byte stream (serial port, TCP) with a resynchronising framer; reopened after an error, once a second."""

    reopen_period = 1.0
    stall_s = 0.25  # an incomplete frame older than this, with no byte since, is resolved by Framer.flush

    def __init__(self, endpoint: Endpoint, source_system: int, source_component: int):
        super().__init__(endpoint, source_system, source_component)
        self._dead_since: float | None = None
        self._last_data = time.monotonic()

    def _read(self) -> bytes:
        raise NotImplementedError

    def _write(self, buf: bytes) -> None:
        raise NotImplementedError

    def _reopen(self) -> None:
        raise NotImplementedError

    def _fail(self) -> None:
        self._dead_since = time.monotonic()

    def _alive(self) -> bool:
        if self._dead_since is None:
            return True
        if time.monotonic() - self._dead_since < self.reopen_period:
            return False
        try:
            self._reopen()
            self._dead_since = None
            self.framer.reset()  # the old stream's partial frame is not continued by the new one
            return True
        except Exception:
            self._dead_since = time.monotonic()
            return False

    def receive(self, limit: int = 256) -> list[Packet]:
        out = []
        for _ in range(limit):
            if not self._alive():
                break
            try:
                data = self._read()
            except Exception:
                self._fail()
                break
            if not data:
                break
            self._last_data = time.monotonic()
            before = self.framer.bytes_dropped
            msgs = self.framer.feed(data)
            out.append(Packet(msgs, None, self.framer.bytes_dropped > before))
        if self.framer.pending and time.monotonic() - self._last_data > self.stall_s:
            before = self.framer.bytes_dropped
            out.append(Packet(self.framer.flush(), None, self.framer.bytes_dropped > before))
        return out

    def write(self, buf: bytes) -> None:
        if not self._alive():
            return
        try:
            self._write(bytes(buf))
        except Exception:
            self._fail()


class SerialTransport(StreamTransport):
    """A serial device (pyserial), non-blocking reads, writes bounded by a 0.5 s timeout."""

    def __init__(self, endpoint: Endpoint, source_system: int, source_component: int):
        super().__init__(endpoint, source_system, source_component)
        self.port = None
        self._reopen()

    def _reopen(self) -> None:
        import serial  # pyserial (a dependency; imported here so UDP-only use never needs it)

        if self.port is not None:
            try:
                self.port.close()
            except Exception:
                pass
            self.port = None
        # opened at 1200 baud, then switched, as pymavlink does (works around a Linux driver bug)
        port = serial.Serial(self.endpoint.device, 1200, timeout=0, write_timeout=0.5, dsrdtr=False, rtscts=False,
                             xonxoff=False)
        port.baudrate = self.endpoint.baud
        self.port = port

    def _read(self) -> bytes:
        return self.port.read(max(1, self.port.in_waiting))

    def _write(self, buf: bytes) -> None:
        self.port.write(buf)

    def close(self) -> None:
        if self.port is not None:
            self.port.close()


class TcpTransport(StreamTransport):
    """tcp:HOST:PORT (connect, reconnect after a loss) or tcpin:HOST:PORT (listen; one client at a time)."""

    def __init__(self, endpoint: Endpoint, source_system: int, source_component: int):
        super().__init__(endpoint, source_system, source_component)
        self.sock: socket.socket | None = None
        self.server: socket.socket | None = None
        if endpoint.kind == "tcpin":
            self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.server.bind((endpoint.host, endpoint.port))
                self.server.listen(1)
                self.server.setblocking(False)
            except BaseException:
                self.server.close()
                raise
        else:
            self._reopen()

    def _reopen(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.server is not None:
            return  # tcpin: the next client is accepted in _read
        sock = socket.create_connection((self.endpoint.host, self.endpoint.port), timeout=5.0)
        sock.setblocking(False)
        self.sock = sock

    def _read(self) -> bytes:
        if self.sock is None:
            if self.server is None:
                raise ConnectionError("not connected")
            try:
                sock, _ = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return b""
            sock.setblocking(False)
            self.sock = sock
        try:
            data = self.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise ConnectionError("peer closed the connection")
        return data

    def _write(self, buf: bytes) -> None:
        if self.sock is not None:
            self.sock.sendall(buf)

    def close(self) -> None:
        for s in (self.sock, self.server):
            if s is not None:
                s.close()


class MemoryTransport(Transport):
    """One end of an in-process datagram link (`memory_pair`): what it writes is the other end's next datagram, parsed
    there on its own like a UDP datagram. For lock-step runs of the bridge against an in-process vehicle: the same
    MAVLink encoding and parsing both ways, no socket and no real time."""

    datagrams = True
    ADDR = ("memory", 0)

    def __init__(self, source_system: int, source_component: int):
        super().__init__(Endpoint("memory", "memory"), source_system, source_component)
        self.inbox: list[bytes] = []
        self.other: MemoryTransport | None = None

    def receive(self, limit: int = 256) -> list[Packet]:
        taken, self.inbox = self.inbox[:limit], self.inbox[limit:]
        out = []
        for data in taken:
            msgs, dropped = self.framer.datagram(data)
            if dropped:
                self.datagrams_dropped += 1
            out.append(Packet(msgs, self.ADDR, dropped > 0))
        return out

    def write(self, buf: bytes) -> None:
        if self.other is not None:
            self.other.inbox.append(bytes(buf))

    def close(self) -> None:
        self.other = None


def memory_pair(a: tuple[int, int], b: tuple[int, int]) -> tuple[MemoryTransport, MemoryTransport]:
    """Two connected in-process transports with (system, component) ids `a` and `b`."""
    ta, tb = MemoryTransport(*a), MemoryTransport(*b)
    ta.other, tb.other = tb, ta
    return ta, tb


def open_transport(url: str, source_system: int, source_component: int, flag: str = "--mavlink") -> Transport:
    """Validate `url` (ValueError naming `flag`) and open it (OSError, or serial.SerialException, on failure)."""
    endpoint = parse_endpoint(url, flag)
    if endpoint.datagrams:
        return UdpTransport(endpoint, source_system, source_component)
    if endpoint.kind in ("tcp", "tcpin"):
        return TcpTransport(endpoint, source_system, source_component)
    return SerialTransport(endpoint, source_system, source_component)

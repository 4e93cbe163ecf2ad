"""Telemetry as JSON lines (UDP datagrams, a TCP stream, HTTP POST bodies) -> Gps/Gimbal/CameraInfo.

One JSON object per line (``docs/formats.md``, *Telemetry as JSON lines*)::

    {"type": "gps", "stamp_ns": 1781000000120000000, "lat": 47.3977418, "lon": 8.5455938,
     "alt": 488.2, "alt_ref": "amsl", "rel_alt": 41.5}
    {"type": "gimbal", "stamp_ns": 1781000000120000000, "yaw": 91.5, "pitch": -75.0, "roll": 0.0}
    {"type": "camera", "width": 1920, "height": 1080, "focal_mm": 6.72, "sensor_w_mm": 9.6, "sensor_h_mm": 5.4}

``type`` picks the message; its fields are DESIGN.md's (units and conventions as there), checked
by the same validation every service applies to messages it receives; unknown fields are ignored.
``stamp_ns`` (ns since the Unix epoch, UTC) is optional: without it the arrival time is used.
``drone`` is optional: without it the service's ``--drone``. A datagram or a POST body may hold
several lines. A line that is not UTF-8, not JSON, not an object, of an unknown ``type`` or with a
bad field is dropped and counted as ``<input>.dropped.<reason>`` (``not_utf8``, ``not_json``,
``not_object``, ``no_type``, ``unknown_type``, ``bad_drone``, ``too_long``, or the message
validation's reason: ``missing``, ``type``, ``range``, ...); the rest of the input goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

import msgpack

from common.counters import Counters
from common.documents import json_loads
from common.keys import KeyExprError, check_name
from common.messages import SCHEMA_VERSION, CameraInfo, Gimbal, Gps, Message, MessageError, decode

__all__ = ["LineError", "LineSplitter", "parse_line", "serve_http", "serve_tcp", "serve_udp"]

T = TypeVar("T")
log = logging.getLogger(__name__)

TYPES: dict[str, type[Message]] = {"gps": Gps, "gimbal": Gimbal, "camera": CameraInfo}

Publish = Callable[[Message], bool]  # True when published


class LineError(ValueError):
    def __init__(self, msg: str, reason: str) -> None:
        super().__init__(msg)
        self.reason = reason


def parse_line(line: bytes, default_drone: str, arrive_ns: int) -> Message:
    """One JSON line -> a validated message; :class:`LineError` (with a ``reason``) otherwise."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as err:
        raise LineError(f"not UTF-8: {err}", "not_utf8") from None
    try:
        obj = json_loads(text)
    except ValueError as err:  # a JSONDecodeError, a number of over 4,300 digits, nesting too deep
        raise LineError(f"not JSON: {err}", "not_json") from None
    if not isinstance(obj, dict):
        raise LineError(f"a line must be a JSON object, got {type(obj).__name__}", "not_object")
    kind = obj.get("type")
    if kind is None:
        raise LineError("no 'type' (gps, gimbal or camera)", "no_type")
    cls = TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise LineError(f"unknown type {kind!r} (gps, gimbal or camera)", "unknown_type")
    drone = obj.get("drone", default_drone)
    try:
        check_name("drone", drone)
    except KeyExprError as err:
        raise LineError(str(err), "bad_drone") from None
    wire = {k: v for k, v in obj.items() if k in cls.SPEC}
    wire.update({"v": SCHEMA_VERSION, "kind": cls.KIND, "drone": drone})
    wire.setdefault("stamp_ns", arrive_ns)
    try:
        return decode(msgpack.packb(wire, use_bin_type=True), cls)
    except MessageError as err:
        raise LineError(str(err), err.reason) from None
    except (TypeError, ValueError, OverflowError) as err:  # msgpack cannot pack a value (ints beyond 64 bits)
        raise LineError(f"a value msgpack cannot carry: {err}", "type") from None


class LineSplitter:
    """Bytes of a stream -> complete lines; a line longer than ``max_bytes`` is dropped whole."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._buf = bytearray()
        self._skipping = False

    def feed(self, data: bytes) -> tuple[list[bytes], int]:
        """(complete lines, how many over-long lines were dropped) after ``data``."""
        lines: list[bytes] = []
        dropped = 0
        self._buf += data
        while True:
            cut = self._buf.find(b"\n")
            if cut < 0:
                break
            line = bytes(self._buf[:cut])
            del self._buf[: cut + 1]
            if self._skipping:
                self._skipping = False
                continue
            if len(line) > self.max_bytes:
                dropped += 1
                continue
            lines.append(line)
        if len(self._buf) > self.max_bytes:
            if not self._skipping:
                dropped += 1
            self._skipping = True
            self._buf.clear()
        return lines, dropped

    def tail(self) -> bytes:
        """What is left when the stream ends (a last line without its newline)."""
        out = b"" if self._skipping else bytes(self._buf)
        self._buf.clear()
        return out


class _Sink:
    """Counts and publishes the lines of one input (``name``: ``json_udp``, ``json_tcp``, ``http``)."""

    def __init__(self, name: str, drone: str, counters: Counters, publish: Publish) -> None:
        self.name, self.drone, self.counters, self.publish = name, drone, counters, publish
        self._warned: set[str] = set()

    def lines(self, lines: list[bytes], arrive_ns: int) -> tuple[int, int]:
        ok = bad = 0
        for raw in lines:
            line = raw.strip()
            if not line:
                continue
            self.counters.inc(f"{self.name}.lines")
            try:
                msg = parse_line(line, self.drone, arrive_ns)
            except LineError as err:
                self.drop(err.reason, str(err))
                bad += 1
                continue
            if self.publish(msg):
                self.counters.inc(f"{self.name}.published.{msg.KIND}")
                ok += 1
            else:
                bad += 1
        return ok, bad

    def drop(self, reason: str, text: str, n: int = 1) -> None:
        self.counters.inc(f"{self.name}.dropped.{reason}", n)
        if reason not in self._warned:  # one warning per reason; the counters keep the rest
            self._warned.add(reason)
            log.warning("%s: line dropped (%s): %s", self.name, reason, text)


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, sink: _Sink) -> None:
        self.sink = sink

    def datagram_received(self, data: bytes, addr: tuple[str | object, ...]) -> None:
        self.sink.counters.inc(f"{self.sink.name}.datagrams")
        try:
            self.sink.lines(data.split(b"\n"), time.time_ns())
        except Exception:  # asyncio would close the transport: the input would take no datagram more
            self.sink.counters.inc(f"{self.sink.name}.errors.internal")
            log.exception("%s: a datagram from %s could not be handled; the input goes on", self.sink.name, addr)

    def error_received(self, exc: Exception) -> None:
        self.sink.counters.inc(f"{self.sink.name}.errors")
        log.warning("%s: %s", self.sink.name, exc)


async def serve_udp(
    host: str, port: int, drone: str, counters: Counters, publish: Publish
) -> asyncio.DatagramTransport:
    """JSON lines in UDP datagrams on ``host:port``; the transport (close it to stop)."""
    loop = asyncio.get_running_loop()
    sink = _Sink("json_udp", drone, counters, publish)
    transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(sink), local_addr=(host, port))
    return transport


class _Connections:
    """The open connections of one server: at most ``limit`` (one more is closed at once, counted
    ``<prefix>.connections_refused``); a client that sends no byte for ``idle_s`` (0: never) is
    closed, counted ``<prefix>.connections_idle``. Without them a client that connected and never
    spoke, or one gone without a word (a cut cable), held its connection for good, and any number of
    them could."""

    def __init__(self, prefix: str, counters: Counters, limit: int, idle_s: float) -> None:
        self.prefix, self.counters, self.limit, self.idle_s = prefix, counters, limit, idle_s
        self.open = 0
        self._warned = False

    def admit(self) -> bool:
        if self.open >= self.limit:
            self.counters.inc(f"{self.prefix}.connections_refused")
            if not self._warned:
                self._warned = True
                log.warning("%s: %d connections open, the most it takes: further ones are closed at once "
                            "(counted %s.connections_refused)", self.prefix, self.limit, self.prefix)  # fmt: skip
            return False
        self.open += 1
        self.counters.inc(f"{self.prefix}.connections")
        return True

    async def within_idle(self, read: Awaitable[T]) -> T:
        """``read`` (one read, which returns what has come), or :class:`TimeoutError` (counted) when
        the client sends nothing for ``idle_s``."""
        if self.idle_s <= 0:
            return await read
        try:
            return await asyncio.wait_for(read, self.idle_s)
        except TimeoutError:
            self.counters.inc(f"{self.prefix}.connections_idle")
            log.info("%s: a client silent for %g s is disconnected", self.prefix, self.idle_s)
            raise

    async def drained(self, writer: asyncio.StreamWriter) -> None:
        """``writer.drain()``, or :class:`TimeoutError` when the answers piled up for the client
        (over 64 KiB: it sends requests and reads none) are not taken within ``idle_s``: the
        connection is cut (:meth:`_answers_taken`). Without it such a client held its connection
        for good."""
        if not await self._answers_taken(writer.drain(), writer):
            raise TimeoutError

    async def closed(self, writer: asyncio.StreamWriter) -> None:
        """Close the connection once its answers are sent, waiting at most ``idle_s`` for them (0:
        for good); then it is cut (:meth:`_answers_taken`). Its place is free only once the socket
        is gone. ``close()`` alone waits for the answers still unsent to be sent, for good: a client
        that read none of them (fewer than the 64 KiB that make :meth:`drained` wait) kept its
        socket and their bytes after its place was counted free, so any number of them could."""
        writer.close()
        with contextlib.suppress(OSError):  # gone meanwhile (a reset): closed
            await self._answers_taken(writer.wait_closed(), writer)

    async def _answers_taken(self, sent: Awaitable[None], writer: asyncio.StreamWriter) -> bool:
        """Wait for ``sent`` (the answers going out) at most ``idle_s`` (0: for good); past it the
        connection is cut (``abort``: a close would wait for them to be sent, for good), counted
        ``<prefix>.connections_unread``, and False."""
        if self.idle_s <= 0:
            await sent
            return True
        try:
            await asyncio.wait_for(sent, self.idle_s)
        except TimeoutError:
            self.counters.inc(f"{self.prefix}.connections_unread")
            log.info("%s: a client that took no answer for %g s is disconnected", self.prefix, self.idle_s)
            writer.transport.abort()
            return False
        return True


async def serve_tcp(
    host: str, port: int, drone: str, counters: Counters, publish: Publish, max_line: int,
    max_connections: int = 64, idle_s: float = 0.0,
) -> asyncio.Server:  # fmt: skip
    """JSON lines over TCP connections to ``host:port`` (at most ``max_connections`` at once, each
    closed after ``idle_s`` of silence: :class:`_Connections`); the server."""
    sink = _Sink("json_tcp", drone, counters, publish)
    conns = _Connections("json_tcp", counters, max_connections, idle_s)

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not conns.admit():
            writer.close()
            return
        split = LineSplitter(max_line)
        try:
            while data := await conns.within_idle(reader.read(65536)):
                lines, too_long = split.feed(data)
                if too_long:
                    sink.drop("too_long", f"a line over {max_line} bytes", too_long)
                sink.lines(lines, time.time_ns())
            sink.lines([split.tail()], time.time_ns())
        except ConnectionError as err:
            log.info("json_tcp: a client went away: %s", err)
        except TimeoutError:
            sink.lines([split.tail()], time.time_ns())
        finally:
            conns.open -= 1
            writer.close()

    return await asyncio.start_server(client, host, port)


class _HttpStream:
    """The bytes of one HTTP connection, read as they come (each read within ``idle_s``:
    :meth:`_Connections.within_idle`), so that a request sent slowly but steadily is taken at any
    pace, bounded by its size (a head of at most ``HEAD_BYTES``, a body of at most ``max_body``) and
    by ``request_s`` (0: no bound) from its first byte to its last: past it a read raises
    :class:`TimeoutError` with :attr:`late` set. (Until 2026-12-24 ``idle_s`` bounded the whole
    head and the whole body: a steady upload of a large body over a slow link was cut after
    ``idle_s``; and then, the same day, nothing bounded a request's time: a client sending a byte
    within every ``idle_s`` held its connection for good, a slowloris.)"""

    HEAD_BYTES = 16384  # a request's line and headers, at most

    def __init__(self, reader: asyncio.StreamReader, conns: _Connections, request_s: float) -> None:
        self.reader, self.conns, self.request_s = reader, conns, request_s
        self._buf = bytearray()  # read, not yet taken (the start of a pipelined request too)
        self._deadline: float | None = None  # loop time by which the request read must be whole
        self.late = False  # the last read was cut by request_s

    def _started(self) -> None:
        """A request's first byte is here: its ``request_s`` runs from now."""
        if self._deadline is None and self.request_s > 0:
            self._deadline = asyncio.get_running_loop().time() + self.request_s

    async def _more(self) -> bool:
        """Read what comes (waiting at most ``idle_s``, and not past the request's deadline); False
        at the end of the stream."""
        read = self.conns.within_idle(self.reader.read(65536))
        if self._deadline is None:
            data = await read
        else:
            deadline = asyncio.timeout_at(self._deadline)
            try:
                async with deadline:
                    data = await read
            except TimeoutError:
                self.late = deadline.expired()  # else within_idle's: the client fell silent
                raise
        self._buf += data
        return bool(data)

    async def head(self) -> bytes | None:
        """The next request's head through its blank line; None when the client closes before one;
        :class:`asyncio.LimitOverrunError` when it is longer than ``HEAD_BYTES``."""
        self._deadline = None
        start = 0
        while (cut := self._buf.find(b"\r\n\r\n", start)) < 0 and len(self._buf) <= self.HEAD_BYTES:
            if self._buf:
                self._started()
            start = max(0, len(self._buf) - 3)
            if not await self._more():
                return None
        self._started()
        if cut < 0 or cut + 4 > self.HEAD_BYTES:
            raise asyncio.LimitOverrunError(f"a request head over {self.HEAD_BYTES} bytes", len(self._buf))
        head = bytes(self._buf[: cut + 4])
        del self._buf[: cut + 4]
        return head

    async def exactly(self, n: int) -> bytes:
        """The next ``n`` bytes (the body of the request whose head came last: within its
        deadline); :class:`asyncio.IncompleteReadError` when the stream ends first."""
        while len(self._buf) < n:
            if not await self._more():
                raise asyncio.IncompleteReadError(bytes(self._buf), n)
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out


_HTTP_REASONS = {
    200: "OK",
    400: "Bad Request",
    405: "Method Not Allowed",
    408: "Request Timeout",
    411: "Length Required",
    413: "Content Too Large",
    431: "Request Header Fields Too Large",
}


async def serve_http(
    host: str, port: int, drone: str, counters: Counters, publish: Publish, max_body: int,
    max_connections: int = 64, idle_s: float = 0.0, request_s: float = 0.0,
) -> asyncio.Server:  # fmt: skip
    """HTTP/1.1 on ``host:port``: ``POST`` (any path) of JSON lines -> ``200 {"accepted": n,
    "dropped": m}``; ``GET`` -> ``200`` with this input's counters; keep-alive connections, at most
    ``max_connections`` at once, each closed after ``idle_s`` without a byte, between requests or
    within one, and after a request not whole ``request_s`` (0: no bound) after its first byte:
    answered ``408``, counted ``http.requests_timed_out`` (:class:`_Connections`,
    :class:`_HttpStream`)."""
    sink = _Sink("http", drone, counters, publish)
    conns = _Connections("http", counters, max_connections, idle_s)

    async def respond(writer: asyncio.StreamWriter, status: int, body: dict[str, object], close: bool) -> None:
        data = json.dumps(body).encode()
        head = (
            f"HTTP/1.1 {status} {_HTTP_REASONS[status]}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(data)}\r\n{'Connection: close' if close else 'Connection: keep-alive'}\r\n\r\n"
        )
        writer.write(head.encode("latin-1") + data)
        await conns.drained(writer)

    async def one_request(stream: _HttpStream, writer: asyncio.StreamWriter) -> bool:
        """Serve one request; False when the connection is to close."""
        try:
            head = await stream.head()
        except asyncio.LimitOverrunError:
            sink.drop("bad_request", "headers over the limit")
            await respond(writer, 431, {"error": "headers too large"}, True)
            return False
        if head is None:
            return False
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            sink.drop("bad_request", f"request line {lines[0][:80]!r}")
            await respond(writer, 400, {"error": "bad request line"}, True)
            return False
        method, version = parts[0], parts[2]
        headers = {}
        for h in lines[1:]:
            if ":" in h:
                k, _, v = h.partition(":")
                headers[k.strip().lower()] = v.strip()
        close = headers.get("connection", "").lower() == "close" or version == "HTTP/1.0"
        if method == "GET":
            snap = {k: v for k, v in counters.snapshot().items() if k.startswith("http.")}
            await respond(writer, 200, {"counters": snap}, close)
            return not close
        if method != "POST":
            await respond(writer, 405, {"error": f"{method} not allowed: POST JSON lines"}, True)
            return False
        if "chunked" in headers.get("transfer-encoding", "").lower() or "content-length" not in headers:
            sink.drop("bad_request", "a POST without Content-Length")
            await respond(writer, 411, {"error": "Content-Length required"}, True)
            return False
        raw = headers["content-length"]
        try:  # 1*DIGIT (RFC 9110): Python's int also takes "1_0", "+10", Arabic-Indic digits
            length = int(raw) if raw.isascii() and raw.isdigit() else -1
        except ValueError:  # over 4,300 digits
            length = -1
        if not 0 <= length <= max_body:
            sink.drop("bad_request", f"Content-Length {headers['content-length']!r}")
            await respond(writer, 413 if length > max_body else 400, {"error": f"body of 0-{max_body} bytes"}, True)
            return False
        body = await stream.exactly(length)
        counters.inc("http.requests")
        ok, bad = sink.lines(body.split(b"\n"), time.time_ns())
        await respond(writer, 200, {"accepted": ok, "dropped": bad}, close)
        return not close

    async def late(writer: asyncio.StreamWriter) -> None:
        """A request not whole within ``request_s`` (nothing of its answer written yet): counted and
        answered 408, if the client can still take it (within ``idle_s``); the connection closes."""
        counters.inc("http.requests_timed_out")
        log.info("http: a request not whole %g s after its first byte is cut (408)", request_s)
        with contextlib.suppress(ConnectionError, TimeoutError):
            await respond(writer, 408, {"error": f"request not whole within {request_s:g} s"}, True)

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not conns.admit():
            writer.close()
            return
        stream = _HttpStream(reader, conns, request_s)
        try:
            while await one_request(stream, writer):
                pass
        except (ConnectionError, asyncio.IncompleteReadError) as err:
            log.info("http: a client went away: %s", err)
        except TimeoutError:
            if stream.late:  # else counted and logged by within_idle or drained
                await late(writer)
        finally:
            try:
                await conns.closed(writer)  # the answers still unsent go first, within idle_s
            finally:
                conns.open -= 1

    return await asyncio.start_server(client, host, port, limit=16384)

"""The JSON-lines TCP and HTTP inputs' connections (services.sources.jsonlines): how many may be
open, and that a silent client is let go. Real sockets on 127.0.0.1; the bus is a list."""

from __future__ import annotations

import asyncio
import json
import socket
from collections.abc import Callable

from common.counters import Counters
from common.messages import Gps, Message
from services.sources.jsonlines import serve_http, serve_tcp

LINE = json.dumps({"type": "gps", "stamp_ns": 1_781_000_000_000_000_000, "lat": 40.6, "lon": 22.9, "alt": 135.5,
                   "alt_ref": "amsl"}).encode() + b"\n"  # fmt: skip


def _port(server: asyncio.Server) -> int:
    return int(server.sockets[0].getsockname()[1])


async def _until(check: Callable[[], bool]) -> None:
    """Until ``check()`` holds (the server's coroutines run meanwhile); fails after 10 s."""
    async with asyncio.timeout(10.0):
        while not check():
            await asyncio.sleep(0.01)


async def _closed_by_server(reader: asyncio.StreamReader) -> bool:
    """Whether the server closes the connection (within a bound well above what it is given)."""
    return await asyncio.wait_for(reader.read(), 10.0) == b""


async def _until_reset(sock: socket.socket) -> None:
    """Until the server's end of ``sock`` is gone (a request sent gets a reset); fails after 10 s."""
    loop = asyncio.get_running_loop()
    async with asyncio.timeout(10.0):
        while True:
            try:
                await loop.sock_sendall(sock, b"GET / HTTP/1.1\r\n\r\n")
            except (ConnectionResetError, BrokenPipeError):
                return
            await asyncio.sleep(0.01)


def test_tcp_takes_at_most_max_connections_and_closes_one_more_at_once() -> None:
    """Any number of clients could connect and hold a connection each for good."""

    async def main() -> None:
        got: list[Message] = []
        counters = Counters()
        server = await serve_tcp("127.0.0.1", 0, "d1", counters, lambda m: got.append(m) is None, 1024, 2, 0.0)
        try:
            port = _port(server)
            first = [await asyncio.open_connection("127.0.0.1", port) for _ in range(2)]
            for _, w in first:  # each is served: its line is taken
                w.write(LINE)
                await w.drain()
            await _until(lambda: len(got) == 2)
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            assert await _closed_by_server(reader)  # the third
            assert counters.get("json_tcp.connections_refused") == 1
            first[0][1].close()
            # its place is free again once the server has seen the close (no event tells the client
            # when): a client refused meanwhile is closed at once, and tries again
            for _ in range(100):
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                writer.write(LINE)
                await writer.drain()
                eof = asyncio.ensure_future(reader.read())
                async with asyncio.timeout(10.0):
                    while not (eof.done() or len(got) == 3):  # refused (closed at once) or served
                        await asyncio.sleep(0.01)
                eof.cancel()
                if len(got) == 3:
                    break
            assert counters.get("json_tcp.connections") == 3  # the first two and this one
            writer.close()
            first[1][1].close()
        finally:
            server.close()
            await server.wait_closed()
        assert all(isinstance(m, Gps) for m in got) and len(got) == 3

    asyncio.run(main())


def test_a_silent_tcp_or_http_client_is_disconnected_after_idle_s() -> None:
    """A client that connected and said nothing (or one gone without a word) kept its connection."""

    async def main() -> None:
        counters = Counters()
        tcp = await serve_tcp("127.0.0.1", 0, "d1", counters, lambda m: True, 1024, 8, 0.3)
        web = await serve_http("127.0.0.1", 0, "d1", counters, lambda m: True, 1 << 16, 8, 0.3)
        try:
            (r1, w1), (r2, w2) = [await asyncio.open_connection("127.0.0.1", _port(s)) for s in (tcp, web)]
            w2.write(b"POST /t HTTP/1.1\r\nContent-Length: 500\r\n\r\n" + LINE)  # a body that never comes whole
            await w2.drain()
            assert await _closed_by_server(r1)
            assert await _closed_by_server(r2)
            assert counters.get("json_tcp.connections_idle") == 1 and counters.get("http.connections_idle") == 1
            w1.close()
            w2.close()
        finally:
            for s in (tcp, web):
                s.close()
                await s.wait_closed()

    asyncio.run(main())


def test_an_http_request_sent_slowly_with_gaps_shorter_than_idle_s_is_served() -> None:
    """idle_s bounded a request's whole head or body read: a steady upload that took longer than
    idle_s in all was cut, though no gap between its bytes came near it."""

    async def main() -> None:
        got: list[Message] = []
        counters = Counters()
        web = await serve_http("127.0.0.1", 0, "d1", counters, lambda m: got.append(m) is None, 1 << 16, 8, 0.3)
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", _port(web))
            body = LINE * 20
            head = f"POST /t HTTP/1.1\r\nHost: x\r\nContent-Length: {len(body)}\r\n\r\n".encode()
            pieces = [head[i : i + 8] for i in range(0, len(head), 8)]  # the head alone takes longer than idle_s
            pieces += [body[i : i + 160] for i in range(0, len(body), 160)]
            assert len(pieces) * 0.05 > 3 * 0.3
            for piece in pieces:
                writer.write(piece)
                await writer.drain()
                await asyncio.sleep(0.05)  # the client's pace: a gap of a sixth of idle_s
            answer = await asyncio.wait_for(reader.readuntil(b"}"), 10.0)
            assert answer.startswith(b"HTTP/1.1 200 OK\r\n"), answer
            assert json.loads(answer.partition(b"\r\n\r\n")[2]) == {"accepted": 20, "dropped": 0}
            assert counters.get("http.connections_idle") == 0
            writer.close()
        finally:
            web.close()
            await web.wait_closed()
        assert len(got) == 20

    asyncio.run(main())


def test_http_requests_pipelined_in_one_write_are_answered_in_turn_and_a_head_over_16_kib_gets_431() -> None:
    """The HTTP input reads a connection's bytes as they come: a read may hold the next request's
    start, which is that request's (as asyncio's reader kept it before)."""

    async def main() -> None:
        got: list[Message] = []
        counters = Counters()
        web = await serve_http("127.0.0.1", 0, "d1", counters, lambda m: got.append(m) is None, 1 << 16, 8, 0.3)
        try:
            post = f"POST /t HTTP/1.1\r\nContent-Length: {2 * len(LINE)}\r\n\r\n".encode() + 2 * LINE
            answers = []
            for request in (3 * post + b"GET / HTTP/1.1\r\nConnection: close\r\n\r\n",
                            b"GET / HTTP/1.1\r\n" + 2000 * b"X-Pad: 0123456789\r\n" + b"\r\n"):  # fmt: skip
                reader, writer = await asyncio.open_connection("127.0.0.1", _port(web))
                writer.write(request)
                await writer.drain()
                answers.append(await asyncio.wait_for(reader.read(), 10.0))  # each ends with a close
                writer.close()
        finally:
            web.close()
            await web.wait_closed()
        assert answers[0].count(b"HTTP/1.1 200 OK\r\n") == 4 and answers[0].count(b'{"accepted": 2, "dropped": 0}') == 3
        assert b'"http.requests": 3' in answers[0]
        assert answers[1].startswith(b"HTTP/1.1 431 ")
        assert len(got) == 6

    asyncio.run(main())


def test_a_content_length_that_is_not_ascii_digits_is_refused_not_read_as_python_reads_it() -> None:
    """Python's int took "1_20" as 120 and "+120" too: a body length that an HTTP peer in front of the
    input reads otherwise, or refuses (RFC 9110: 1*DIGIT)."""

    async def main() -> None:
        got: list[Message] = []
        counters = Counters()
        web = await serve_http("127.0.0.1", 0, "d1", counters, lambda m: got.append(m) is None, 1 << 16, 8, 0.3)
        n = str(len(LINE))
        answers = []
        try:
            for value in (n[:-1] + "_" + n[-1], "+" + n, n):
                reader, writer = await asyncio.open_connection("127.0.0.1", _port(web))
                writer.write(
                    f"POST /t HTTP/1.1\r\nConnection: close\r\nContent-Length: {value}\r\n\r\n".encode() + LINE
                )
                await writer.drain()
                answers.append(await asyncio.wait_for(reader.read(), 10.0))
                writer.close()
        finally:
            web.close()
            await web.wait_closed()
        assert [a.split(b" ", 2)[1] for a in answers] == [b"400", b"400", b"200"]
        assert len(got) == 1
        assert counters.snapshot()["http.dropped.bad_request"] == 2

    asyncio.run(main())


def test_an_http_client_that_never_reads_its_answers_is_cut_after_idle_s_and_its_place_freed() -> None:
    """respond() waited for its answers to drain with no bound: a client that sent requests and
    never read the answers held its connection place (one of max_connections) for good."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        counters = Counters()
        web = await serve_http("127.0.0.1", 0, "d1", counters, lambda m: True, 1 << 16, 1, 0.3)
        web.sockets[0].setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)  # (taken by the accepted ones)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the answers pile up at the server soon
            sock.setblocking(False)
            await loop.sock_connect(sock, ("127.0.0.1", _port(web)))
            await loop.sock_sendall(sock, 2000 * b"GET / HTTP/1.1\r\n\r\n")  # ~300 kB of answers, never read
            await _until(lambda: counters.get("http.connections_unread") == 1)
            # the place is free: another client is served
            reader, writer = await asyncio.open_connection("127.0.0.1", _port(web))
            writer.write(b"GET / HTTP/1.1\r\nConnection: close\r\n\r\n")
            assert (await asyncio.wait_for(reader.read(), 10.0)).startswith(b"HTTP/1.1 200 OK\r\n")
            writer.close()
            # and the connection is cut, not closed after its answers (which would wait for good)
            await _until_reset(sock)
            assert counters.get("http.connections_idle") == 0
        finally:
            sock.close()
            web.close()
            await web.wait_closed()

    asyncio.run(main())


def test_an_http_connection_closed_with_answers_unread_is_cut_after_idle_s_not_kept_unseen() -> None:
    """A client that sends requests, reads no answer and stays connected, its unread answers fewer
    than the 64 KiB that make the server wait for them: once its connection ends (cut after idle_s
    of silence, or after a ``Connection: close`` request) the socket is cut within idle_s. close()
    alone waited for those answers to be sent, for good: the socket and their bytes stayed, unseen,
    while its place was counted free, so such clients held any number of sockets past
    max_connections."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        counters = Counters()
        web = await serve_http("127.0.0.1", 0, "d1", counters, lambda m: True, 1 << 16, 1, 0.3)
        web.sockets[0].setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)  # (taken by the accepted ones)
        socks: list[socket.socket] = []
        try:
            for i, last in enumerate([b"", b"GET / HTTP/1.1\r\nConnection: close\r\n\r\n"] * 2):
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(sock)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                sock.setblocking(False)
                await loop.sock_connect(sock, ("127.0.0.1", _port(web)))
                # ~35 kB of answers: past both sockets' buffers, under the 64 KiB drained() waits on
                await loop.sock_sendall(sock, 250 * b"GET / HTTP/1.1\r\n\r\n" + last)
                if not last:  # the silent one: cut for its silence first
                    await _until(lambda i=i: counters.get("http.connections_idle") == i // 2 + 1)
                # the server's socket goes: what the client sends gets a reset
                await _until_reset(sock)
                assert counters.get("http.connections_unread") == i + 1
            # every place was freed once its socket had gone, and is free now
            reader, writer = await asyncio.open_connection("127.0.0.1", _port(web))
            writer.write(b"GET / HTTP/1.1\r\nConnection: close\r\n\r\n")
            assert (await asyncio.wait_for(reader.read(), 10.0)).startswith(b"HTTP/1.1 200 OK\r\n")
            writer.close()
            assert counters.get("http.connections_refused") == 0
        finally:
            for sock in socks:
                sock.close()
            web.close()
            await web.wait_closed()

    asyncio.run(main())


def test_an_http_request_trickled_under_idle_s_is_cut_at_request_s_with_408_and_one_in_time_is_served() -> None:
    """A client sending a byte within every idle_s held its connection for good (a slowloris):
    nothing bounded a request's time. Now a request (head or body) not whole request_s after its
    first byte is answered 408 and its connection closed; requests whole in time are served as
    before, however long their connection lasts."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        got: list[Message] = []
        counters = Counters()
        web = await serve_http("127.0.0.1", 0, "d1", counters, lambda m: got.append(m) is None, 1 << 16, 8, 0.5, 1.5)
        try:
            port = _port(web)
            # in time: four POSTs on one connection, each sent in four pieces 0.1 s apart (each whole
            # well within request_s, all four together longer than it)
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            post = f"POST /t HTTP/1.1\r\nContent-Length: {len(LINE)}\r\n\r\n".encode() + LINE
            start = loop.time()
            for _ in range(4):
                for i in range(0, len(post), len(post) // 4 + 1):
                    writer.write(post[i : i + len(post) // 4 + 1])
                    await writer.drain()
                    await asyncio.sleep(0.1)  # the client's pace
                answer = await asyncio.wait_for(reader.readuntil(b"}"), 10.0)
                assert answer.startswith(b"HTTP/1.1 200 OK\r\n"), answer
            assert loop.time() - start > 1.5
            writer.close()
            # a trickle, a byte every 0.1 s (a fifth of idle_s): of a head that never ends, of a body
            for n, opening in enumerate([b"POST /t HTTP/1.1\r\n",
                                         b"POST /t HTTP/1.1\r\nContent-Length: 60000\r\n\r\n"], 1):  # fmt: skip
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                start = loop.time()
                cut = asyncio.ensure_future(reader.read())  # the server's answer, through its close
                writer.write(opening)
                while not cut.done():
                    writer.write(b"X")
                    await writer.drain()
                    await asyncio.wait({cut}, timeout=0.1)  # the client's pace (or the cut)
                    assert loop.time() - start < 10.0
                answer, took = cut.result(), loop.time() - start
                assert answer.startswith(b"HTTP/1.1 408 Request Timeout\r\n"), answer
                assert b"Connection: close" in answer
                assert 1.5 <= took < 6.0, took
                writer.close()
                assert counters.get("http.requests_timed_out") == n
            assert counters.get("http.connections_idle") == 0
            assert counters.get("http.requests") == 4
        finally:
            web.close()
            await web.wait_closed()
        assert len(got) == 4

    asyncio.run(main())


def test_the_udp_input_outlives_a_datagram_whose_handling_raises() -> None:
    """asyncio closes a datagram transport whose protocol raises: one datagram that the input's code
    did not foresee (a number Python's json will not read, until 2026-12-24; here the bus's publish
    failing once) stopped the UDP input for good, while the service went on without telemetry."""
    from services.sources.jsonlines import serve_udp

    async def main() -> None:
        counters = Counters()
        calls: list[Message] = []

        def publish(msg: Message) -> bool:
            calls.append(msg)
            if len(calls) == 1:
                msg = "the bus is gone"
                raise RuntimeError(msg)
            return True

        transport = await serve_udp("127.0.0.1", 0, "d1", counters, publish)
        port = transport.get_extra_info("sockname")[1]
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.sendto(LINE, ("127.0.0.1", port))
            await _until(lambda: counters.get("json_udp.errors.internal") == 1)
            assert not transport.is_closing()
            s.sendto(LINE, ("127.0.0.1", port))
            await _until(lambda: len(calls) == 2)
        finally:
            s.close()
            transport.close()
        assert isinstance(calls[1], Gps) and counters.get("json_udp.datagrams") == 2

    asyncio.run(main())

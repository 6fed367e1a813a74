"""The raw HTTP/1.1 client against scripted asyncio servers: framing (Content-Length, chunked,
read-to-close, 1xx, HTTP/1.0), keep-alive reuse, the retry of a connection the server closed,
timeouts that must not leave a half-read connection in the pool, TLS, and the blocking helpers."""

from __future__ import annotations

import asyncio
import shutil
import ssl
import subprocess
import threading
from collections.abc import Awaitable, Callable

import pytest

from tools.loadtest.client import HttpClient, ProtocolError, get, http_request, wait_ready

Handler = Callable[[asyncio.StreamReader, asyncio.StreamWriter, int], Awaitable[None]]


async def read_request(reader: asyncio.StreamReader) -> tuple[bytes, bytes]:
    """The head and body of one request (bodies framed by Content-Length only)."""
    head = await reader.readuntil(b"\r\n\r\n")
    length = 0
    for line in head.split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            length = int(line.split(b":", 1)[1])
    return head, await reader.readexactly(length)


class Scripted:
    """An asyncio TCP server; ``handler(reader, writer, connection_number)`` serves each connection."""

    def __init__(self, handler: Handler, ssl_context: ssl.SSLContext | None = None) -> None:
        self.handler, self.ssl_context = handler, ssl_context
        self.connections = 0

    async def __aenter__(self) -> str:
        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            self.connections += 1
            try:
                await self.handler(reader, writer, self.connections)
            except (asyncio.IncompleteReadError, ConnectionError):
                pass
            finally:
                writer.close()

        self.server = await asyncio.start_server(serve, "127.0.0.1", 0, ssl=self.ssl_context)
        port = self.server.sockets[0].getsockname()[1]
        return f"{'https' if self.ssl_context else 'http'}://127.0.0.1:{port}"

    async def __aexit__(self, *_: object) -> None:
        self.server.close()
        await self.server.wait_closed()


def keep_alive_answers(answer: bytes) -> Handler:
    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, _: int) -> None:
        while True:
            await read_request(reader)
            writer.write(answer)
            await writer.drain()

    return handler


def test_request_bytes() -> None:
    assert http_request("http://h:8/plan?x=1", b"ab", "text/plain", {"A": "b"}) == (
        b"POST /plan?x=1 HTTP/1.1\r\nHost: h:8\r\nContent-Type: text/plain\r\nContent-Length: 2\r\n"
        b"A: b\r\n\r\nab"
    )
    assert http_request("http://h", method="GET") == b"GET / HTTP/1.1\r\nHost: h\r\n\r\n"
    assert http_request("http://h/c", method="POST").endswith(b"Content-Length: 0\r\n\r\n")


def test_keep_alive_reuses_one_connection_and_drops_2xx_bodies_unless_kept() -> None:
    async def main() -> None:
        ok = b"HTTP/1.1 200 OK\r\nContent-Length: 5\r\nContent-Type: application/json\r\n\r\n[1,2]"
        scripted = Scripted(keep_alive_answers(ok))
        async with scripted as base:
            client = HttpClient(base + "/prefix/", headers={"X-Key": "k"})
            first = await client.request("GET", "/a")
            assert (first.status, first.body, first.json()) == (200, b"[1,2]", [1, 2])
            assert first.headers["content-type"] == "application/json"
            dropped = await client.send(client.prepare("POST", "/b", b"x", "text/plain"), keep_body=False)
            assert dropped.status == 200 and dropped.body == b""
            await client.close()
        assert scripted.connections == 1

    asyncio.run(main())


def test_chunked_close_delimited_interim_and_http10_answers() -> None:
    answers = {
        "/chunked": b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n"
        b"4;ext=1\r\nabcd\r\n3\r\nefg\r\n0\r\nTrailer: x\r\n\r\n",
        "/continue": b"HTTP/1.1 100 Continue\r\n\r\nHTTP/1.1 201 Created\r\nContent-Length: 2\r\n\r\nok",
        "/empty": b"HTTP/1.1 204 No Content\r\n\r\n",
        "/until-close": b"HTTP/1.1 500 Oops\r\n\r\nall of it",
        "/http10": b"HTTP/1.0 503 Busy\r\nContent-Length: 4\r\n\r\nbusy",
    }
    closes = ("/until-close", "/http10")

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, _: int) -> None:
        while True:
            head, _ = await read_request(reader)
            path = head.split(b" ")[1].decode()
            writer.write(answers[path])
            await writer.drain()
            if path in closes:
                return

    async def main() -> None:
        scripted = Scripted(handler)
        async with scripted as base:
            client = HttpClient(base)
            got = {path: await client.request("GET", path) for path in answers}
            await client.close()
        assert got["/chunked"].body == b"abcdefg" and got["/chunked"].status == 200
        assert (got["/continue"].status, got["/continue"].body) == (201, b"ok")
        assert (got["/empty"].status, got["/empty"].body) == (204, b"")
        assert (got["/until-close"].status, got["/until-close"].body) == (500, b"all of it")
        assert (got["/http10"].status, got["/http10"].body) == (503, b"busy")
        assert scripted.connections == 2  # a new connection after each answer that closed one

    asyncio.run(main())


def test_a_keep_alive_connection_the_server_closed_is_retried_once_on_a_new_one() -> None:
    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, number: int) -> None:
        await read_request(reader)
        writer.write(f"HTTP/1.1 200 OK\r\nContent-Length: 1\r\n\r\n{number}".encode())
        await writer.drain()  # then close without saying so, as an idle timeout does

    async def main() -> None:
        scripted = Scripted(handler)
        async with scripted as base:
            client = HttpClient(base)
            assert (await client.request("GET", "/")).body == b"1"
            await asyncio.sleep(0.05)
            assert (await client.request("GET", "/")).body == b"2"
            await client.close()

    asyncio.run(main())


def test_a_timed_out_request_closes_its_connection_instead_of_pooling_it() -> None:
    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, number: int) -> None:
        while True:
            await read_request(reader)
            if number == 1:
                await asyncio.sleep(0.3)  # too late: the client has given up
            writer.write(f"HTTP/1.1 200 OK\r\nContent-Length: 1\r\n\r\n{number}".encode())
            await writer.drain()

    async def main() -> None:
        scripted = Scripted(handler)
        async with scripted as base:
            client = HttpClient(base)
            with pytest.raises(TimeoutError):
                async with asyncio.timeout(0.1):
                    await client.request("GET", "/slow")
            await asyncio.sleep(0.4)  # the late answer arrives on the abandoned connection
            assert (await client.request("GET", "/")).body == b"2"  # not the stale "1"
            await client.close()

    asyncio.run(main())


def test_a_non_http_answer_is_a_protocol_error() -> None:
    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, _: int) -> None:
        await read_request(reader)
        writer.write(b"SSH-2.0-OpenSSH\r\n\r\n")
        await writer.drain()

    async def main() -> None:
        async with Scripted(handler) as base:
            client = HttpClient(base)
            with pytest.raises(ProtocolError):
                await client.request("GET", "/")
            await client.close()

    asyncio.run(main())
    with pytest.raises(ValueError, match="http:// or https://"):
        HttpClient("ftp://example.org")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_https(tmp_path) -> None:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )  # fmt: skip
    server_context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server_context.load_cert_chain(cert, key)
    ok = b"HTTP/1.1 200 OK\r\nContent-Length: 6\r\n\r\nsecret"

    async def main() -> None:
        async with Scripted(keep_alive_answers(ok), server_context) as base:
            assert base.startswith("https://")
            client = HttpClient(base, ssl_context=ssl.create_default_context(cafile=str(cert)))
            assert (await client.request("GET", "/")).body == b"secret"
            await client.close()
            untrusting = HttpClient(base)  # the system's CAs do not know this certificate
            with pytest.raises(ssl.SSLError):
                await untrusting.request("GET", "/")

    asyncio.run(main())


def test_blocking_get_and_wait_ready() -> None:
    ready = threading.Event()
    answers = {b"/readyz": b"HTTP/1.1 503 No\r\nContent-Length: 0\r\n\r\n"}

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, number: int) -> None:
        head, _ = await read_request(reader)
        if number >= 3:  # ready from the third try on
            answers[b"/readyz"] = b"HTTP/1.1 200 OK\r\nContent-Length: 2\r\n\r\n{}"
        writer.write(answers.get(head.split(b" ")[1], b"HTTP/1.1 404 No\r\nContent-Length: 0\r\n\r\n"))
        await writer.drain()

    base: list[str] = []
    stop = threading.Event()

    def serve() -> None:
        async def main() -> None:
            async with Scripted(handler) as url:
                base.append(url)
                ready.set()
                while not stop.is_set():
                    await asyncio.sleep(0.02)

        asyncio.run(main())

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        assert ready.wait(10)
        assert get(base[0] + "/missing?x=1").status == 404
        wait_ready(base[0], timeout_s=10)
        assert get(base[0] + "/readyz").json() == {}
        with pytest.raises(TimeoutError, match="not ready"):
            wait_ready("http://127.0.0.1:9", timeout_s=0.3)  # nothing listens on the discard port
    finally:
        stop.set()
        thread.join(10)

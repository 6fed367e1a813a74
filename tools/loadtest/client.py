"""The load generator's HTTP client: HTTP/1.1 keep-alive connections on asyncio streams.

A request the generator repeats is serialized into bytes once (``http_request``) and written as it is;
an answer is parsed just far enough to frame it (status line, headers, a ``Content-Length``, chunked
or read-to-close body, ``Connection: close``). That costs the generator several times less CPU per
request than a general-purpose client such as httpx, which matters when it shares a small machine
with the server under test: its own CPU time is taken from the server's. Plain ``http`` and ``https``
(TLS through :mod:`ssl`), no proxies, redirects, cookies or HTTP/2.

``HttpClient`` is used inside an event loop (the load itself); ``get`` and ``wait_ready`` are its
blocking forms for the few control-plane reads around it (``/readyz``, ``/info``, ``/metrics``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import ssl
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit


class ProtocolError(ValueError):
    """An answer that is not HTTP/1.x as this client reads it."""


# What a request can fail with short of an answer (asyncio.TimeoutError is caught separately).
CONNECTION_ERRORS: tuple[type[Exception], ...] = (
    OSError,
    asyncio.IncompleteReadError,
    asyncio.LimitOverrunError,
    ValueError,  # ProtocolError, and a malformed status line or length
)


@dataclass(frozen=True)
class Response:
    """One answer: status, headers (lower-case names) and body (dropped for 2xx when not kept)."""

    status: int
    headers: Mapping[str, str]
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


def http_request(
    url: str,
    body: bytes = b"",
    content_type: str | None = None,
    headers: Mapping[str, str] | None = None,
    method: str = "POST",
) -> bytes:
    """The raw bytes of an HTTP/1.1 request to ``url`` (a body is sent with its Content-Length)."""
    parts = urlsplit(url)
    lines = [f"{method} {parts.path or '/'}{'?' + parts.query if parts.query else ''} HTTP/1.1"]
    lines.append(f"Host: {parts.netloc}")
    if content_type is not None:
        lines.append(f"Content-Type: {content_type}")
    if body or method not in ("GET", "HEAD"):
        lines.append(f"Content-Length: {len(body)}")
    lines += [f"{name}: {value}" for name, value in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, dict[str, str], bytes, bool]:
    """Status, headers, body and whether the server closes the connection after this answer."""
    while True:
        head = await reader.readuntil(b"\r\n\r\n")
        status_line, *header_lines = head[:-4].split(b"\r\n")
        version, _, rest = status_line.partition(b" ")
        if not version.startswith(b"HTTP/1."):
            raise ProtocolError(f"not an HTTP/1.x status line: {status_line[:80]!r}")
        status = int(rest[:3])
        if status >= 200:
            break  # 1xx interim answers (100 Continue, 103 Early Hints) precede the real one
    headers: dict[str, str] = {}
    for line in header_lines:
        name, colon, value = line.partition(b":")
        if colon:
            headers[name.strip().lower().decode("latin-1")] = value.strip().decode("latin-1")
    connection = headers.get("connection", "").lower()
    close = connection == "close" or (version == b"HTTP/1.0" and connection != "keep-alive")
    if status in (204, 304):
        body = b""
    elif headers.get("transfer-encoding", "").lower().endswith("chunked"):
        body = await _read_chunked(reader)
    elif "content-length" in headers:
        length = int(headers["content-length"])
        body = await reader.readexactly(length) if length else b""
    else:  # delimited by the end of the connection
        body, close = await reader.read(), True
    return status, headers, body, close


async def _read_chunked(reader: asyncio.StreamReader) -> bytes:
    chunks: list[bytes] = []
    while True:
        size = int((await reader.readuntil(b"\r\n")).split(b";", 1)[0].strip(), 16)
        if size == 0:
            while await reader.readuntil(b"\r\n") != b"\r\n":  # trailer fields
                pass
            return b"".join(chunks)
        chunks.append(await reader.readexactly(size))
        if await reader.readexactly(2) != b"\r\n":
            raise ProtocolError("a chunk does not end with CRLF")


class HttpClient:
    """Keep-alive HTTP/1.1 connections to the origin of ``base_url``; a new one opens whenever none is
    idle, up to ``max_connections`` (further requests wait for one)."""

    def __init__(
        self,
        base_url: str,
        headers: Mapping[str, str] | None = None,
        max_connections: int = 512,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"expected an http:// or https:// URL, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.headers = dict(headers or {})
        self._host = parts.hostname
        self._port = parts.port or (443 if parts.scheme == "https" else 80)
        self._ssl = (ssl_context or ssl.create_default_context()) if parts.scheme == "https" else None
        self._idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self._slots = asyncio.Semaphore(max_connections)

    def prepare(self, method: str, path: str, body: bytes = b"", content_type: str | None = None) -> bytes:
        """The bytes of a request to ``base_url + path`` with this client's headers, for ``send``."""
        return http_request(f"{self.base_url}{path}", body, content_type, self.headers, method)

    async def request(
        self, method: str, path: str, body: bytes = b"", content_type: str | None = None
    ) -> Response:
        """One request, body kept."""
        return await self.send(self.prepare(method, path, body, content_type))

    async def send(self, request: bytes, keep_body: bool = True) -> Response:
        """One exchange of prepared ``request`` bytes. A 2xx body is dropped unless ``keep_body``.
        A request on a reused connection that the server had closed meanwhile is sent again once, on
        a new connection. Cancelling it (a timeout) closes its connection."""
        async with self._slots:
            reused = bool(self._idle)
            try:
                return await self._exchange(request, keep_body, fresh=False)
            except (ConnectionError, asyncio.IncompleteReadError) as error:
                answered = isinstance(error, asyncio.IncompleteReadError) and bool(error.partial)
                if not reused or answered:
                    raise
            return await self._exchange(request, keep_body, fresh=True)

    async def _exchange(self, request: bytes, keep_body: bool, fresh: bool) -> Response:
        if self._idle and not fresh:
            reader, writer = self._idle.pop()
        else:
            reader, writer = await asyncio.open_connection(
                self._host, self._port, ssl=self._ssl, server_hostname=self._host if self._ssl else None
            )
        try:
            writer.write(request)
            status, headers, body, close = await _read_response(reader)
        except BaseException:  # an error or a cancellation: the connection's state is unknown
            writer.close()
            raise
        if close:
            writer.close()
        else:
            self._idle.append((reader, writer))
        return Response(status, headers, body if keep_body or not 200 <= status < 300 else b"")

    async def close(self) -> None:
        """Close the idle connections (a client is done once every request has been answered)."""
        idle, self._idle = self._idle, []
        for _, writer in idle:
            writer.close()
        for _, writer in idle:
            with contextlib.suppress(Exception):
                await writer.wait_closed()


def get(url: str, timeout_s: float = 10.0, headers: Mapping[str, str] | None = None) -> Response:
    """A blocking ``GET url`` on a connection of its own (not for use inside an event loop)."""
    parts = urlsplit(url)
    path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")

    async def once() -> Response:
        client = HttpClient(f"{parts.scheme}://{parts.netloc}", headers, max_connections=1)
        try:
            async with asyncio.timeout(timeout_s):
                return await client.request("GET", path)
        finally:
            await client.close()

    return asyncio.run(once())


def wait_ready(base_url: str, timeout_s: float = 300.0) -> None:
    """Block until ``GET /readyz`` answers 200."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with contextlib.suppress(TimeoutError, *CONNECTION_ERRORS):
            if get(f"{base_url.rstrip('/')}/readyz", timeout_s=2.0).status == 200:
                return
        time.sleep(0.25)
    raise TimeoutError(f"{base_url} not ready after {timeout_s:.0f} s")

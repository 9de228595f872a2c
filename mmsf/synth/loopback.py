"""A real HTTP server on 127.0.0.1 with Range support and scripted faults, for download tests and benches.

Usage::

    with LoopbackServer() as server:
        server.add("a.zip", data, faults=["500", "cut"])   # first request 500, second cut mid-body
        url = server.url("a.zip")

Each request for a name consumes the next scripted fault; once they are used up the file is served
correctly. Faults:

* ``"500"``       HTTP 500.
* ``"cut"``       half of the body, then the connection is reset (RST).
* ``"truncate"``  Content-Length announces the full body, half is sent, then a clean close (FIN).
* ``"stall"``     answers only when the server stops (or after ``stall_seconds``): the client times out
  however slow the machine is.
* ``"stall_body"`` sends the headers and a quarter of the body, then stalls the same way.
* ``"flip"``      the body with one byte (in the middle of the file) inverted.
* ``"html"``      a 200 ``text/html`` login page.
* ``"html_octet"`` the login page sent as ``application/octet-stream`` (only the body tells).
* ``"norange"``   ignores the Range header and sends the whole file with 200.

``rate_bytes_per_s`` paces bodies like a network link. ``server.requests`` logs
(name, Range header or None, fault or None) per request.
"""

from __future__ import annotations

import collections
import os
import re
import socket
import struct
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

LOGIN_PAGE = (b"<!DOCTYPE html>\n<html><head><title>Login</title></head><body>"
              b"<form action='/login'>Please register to download.</form></body></html>\n")
RANGE_RE = re.compile(r"^bytes=(\d+)-(\d*)$")
CHUNK = 1 << 20


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, format, *args):  # keep test output quiet
        pass

    def do_GET(self):
        name = self.path.lstrip("/").split("?", 1)[0]
        owner = self.server.owner
        data = owner.files.get(name)
        fault = owner._next_fault(name)
        owner.requests.append((name, self.headers.get("Range"), fault))
        if data is None:
            self.send_error(404, "not found")
            return
        if fault == "500":
            self.send_error(500, "injected failure")
            return
        if fault == "stall":
            owner.released.wait(owner.stall_seconds)
        if fault in ("html", "html_octet"):
            ctype = "text/html; charset=utf-8" if fault == "html" else "application/octet-stream"
            self._headers(200, len(LOGIN_PAGE), ctype)
            self.wfile.write(LOGIN_PAGE)
            return
        if fault == "flip":
            flipped = bytearray(data)
            flipped[len(data) // 2] ^= 0xFF
            data = bytes(flipped)
        start, end, status = 0, len(data), 200
        m = RANGE_RE.match(self.headers.get("Range") or "")
        if m and fault != "norange":
            start = int(m.group(1))
            end = min(len(data), int(m.group(2)) + 1) if m.group(2) else len(data)
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            status = 206
        self._headers(status, end - start, "application/zip",
                      content_range=f"bytes {start}-{end - 1}/{len(data)}" if status == 206 else None)
        self._body(memoryview(data)[start:end], fault)

    def _headers(self, status, length, ctype, content_range=None):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(length))
        self.send_header("Accept-Ranges", "bytes")
        if content_range:
            self.send_header("Content-Range", content_range)
        self.end_headers()

    def _body(self, body: memoryview, fault):
        if fault in ("cut", "truncate"):
            self.wfile.write(body[: len(body) // 2])
            if fault == "cut":  # SO_LINGER 0: close() sends RST -> ConnectionResetError on the client
                time.sleep(0.05)  # let the client drain its buffer first, or the kernel may drop it
                self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                # Close the descriptor now: socketserver would shutdown(SHUT_WR) first, a FIN the
                # client reads as a clean EOF.
                os.close(self.connection.detach())
            self.close_connection = True
            return
        if fault == "stall_body":
            self.wfile.write(body[: len(body) // 4])
            self.wfile.flush()
            self.server.owner.released.wait(self.server.owner.stall_seconds)
            return
        rate = self.server.owner.rate_bytes_per_s
        start = time.perf_counter()
        for i in range(0, len(body), CHUNK):
            self.wfile.write(body[i : i + CHUNK])
            if rate:  # pace the body like a network link of that speed
                time.sleep(max(0.0, start + (i + CHUNK) / rate - time.perf_counter()))


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    owner: LoopbackServer

    def handle_error(self, request, client_address):
        # A client that timed out or gave up closes its end: expected in fault tests, not news.
        if not isinstance(sys.exc_info()[1], (BrokenPipeError, ConnectionResetError)):
            super().handle_error(request, client_address)


class LoopbackServer:
    """Serves ``files`` (name -> bytes) on 127.0.0.1:<free port> from a background thread."""

    def __init__(self, *, stall_seconds: float = 300.0, rate_bytes_per_s: float | None = None):
        self.files: dict[str, bytes] = {}
        self.faults: dict[str, collections.deque] = {}
        self.requests: list[tuple[str, str | None, str | None]] = []
        self.stall_seconds = stall_seconds  # a safety cap only: stop() releases every stalled request
        self.released = threading.Event()
        self.rate_bytes_per_s = rate_bytes_per_s  # None: as fast as loopback goes
        self._lock = threading.Lock()
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def add(self, name: str, data: bytes, *, faults: list[str] = ()) -> str:
        self.files[name] = data
        self.faults[name] = collections.deque(faults)
        return self.url(name)

    def _next_fault(self, name: str) -> str | None:
        with self._lock:
            pending = self.faults.get(name)
            return pending.popleft() if pending else None

    def requests_for(self, name: str) -> list[tuple[str, str | None, str | None]]:
        return [r for r in self.requests if r[0] == name]

    @property
    def base_url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}/"

    def url(self, name: str) -> str:
        return self.base_url + name

    def start(self) -> LoopbackServer:
        self.released.clear()
        self._server = _Server(("127.0.0.1", 0), _Handler)
        self._server.owner = self
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self.released.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._thread.join()
            self._server = None

    def __enter__(self) -> LoopbackServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

"""The gunicorn worker of the API: gthread whose connections cannot hold a thread for long.

gunicorn's ``gthread`` worker hands a connection to a thread as soon as its first bytes arrive and then reads the
request line, the headers and (inside the app) the body with blocking reads that wait forever: a client that sends
``Content-Length: 100000`` and then nothing keeps that thread, and a handful of such clients take every thread of
every worker (slowloris). :class:`GuardedThreadWorker` wraps each connection's socket in :class:`GuardedSocket`:

- every read waits at most ``read_timeout`` seconds for the next bytes (an idle client is dropped);
- the request line and headers must arrive within ``read_timeout`` seconds in all (a trickle is dropped too);
- the body must arrive within ``read_timeout + length / min_rate`` seconds (``length``: Content-Length, or the
  largest body the API accepts for a chunked one), so a body trickled a byte at a time is dropped as well;
- every write waits at most ``send_timeout`` seconds (a client that stops reading its answer is dropped).

A read of a body past its bound raises :class:`TimeoutError` inside the app (``api.limits`` answers 408); a request
line or headers past theirs read as the end of the stream, so gunicorn closes the connection as it does for a
client that left (one INFO line, no traceback). ``gunicorn.conf.py`` at the repository root selects this worker;
the bounds come from :class:`service.config.Settings` (``SCALESCOPE_READ_TIMEOUT``, ``SCALESCOPE_MIN_BODY_RATE``).
"""

from __future__ import annotations

import socket
import time

from gunicorn.workers.gthread import ThreadWorker

from service.config import get_settings


class GuardedSocket:
    """A socket whose reads are bounded by an idle timeout and an absolute deadline, writes by ``send_timeout``.

    Everything else is the wrapped socket's (``fileno`` for the poller, ``close``, ``shutdown``, ...).
    """

    def __init__(self, sock: socket.socket, read_timeout: float, send_timeout: float):
        self._sock = sock
        self.read_timeout = read_timeout
        self.send_timeout = send_timeout
        self.deadline = time.monotonic() + read_timeout
        self.close_after_response = False  # set by the app when it answered without reading the body
        self.in_body = False  # False: reading a request line and headers (a timeout ends the connection quietly)
        self.dropped = False

    def __getattr__(self, name: str):
        return getattr(self._sock, name)

    def set_deadline(self, seconds: float) -> None:
        self.deadline = time.monotonic() + seconds

    def _bound(self) -> None:
        remaining = self.deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("the client did not send the request within its time bound")
        self._sock.settimeout(min(self.read_timeout, remaining))

    def recv(self, n: int, *args) -> bytes:
        try:
            self._bound()
            return self._sock.recv(n, *args)
        except TimeoutError:
            if self.in_body:
                raise  # inside the app: api.limits answers 408
            self.dropped = True
            return b""  # the request line or headers: gunicorn closes the connection as a client that left

    def recv_into(self, buffer, *args) -> int:
        self._bound()
        return self._sock.recv_into(buffer, *args)

    def send(self, data, *args) -> int:
        self._sock.settimeout(self.send_timeout)
        return self._sock.send(data, *args)

    def sendall(self, data, *args) -> None:
        self._sock.settimeout(self.send_timeout)
        return self._sock.sendall(data, *args)

    def sendfile(self, file, offset: int = 0, count: int | None = None) -> int:
        self._sock.settimeout(self.send_timeout)
        return self._sock.sendfile(file, offset, count)


def _content_length(req) -> int | None:
    for name, value in req.headers:
        if name == "CONTENT-LENGTH" and str(value).isdigit():
            return int(value)
    return None


def _chunked(req) -> bool:
    return any(name == "TRANSFER-ENCODING" and "chunked" in str(value).lower() for name, value in req.headers)


class GuardedThreadWorker(ThreadWorker):
    """gthread with :class:`GuardedSocket` connections (see the module docstring)."""

    def init_process(self) -> None:
        cfg = get_settings()
        self.read_timeout = float(cfg.read_timeout)
        self.min_body_rate = float(cfg.min_body_rate)
        # the largest body any endpoint takes (an upload): the bound of a chunked body's time
        self.max_body = cfg.max_upload_bytes + 64 * 1024
        self.send_timeout = max(self.read_timeout, 30.0)
        super().init_process()

    def enqueue_req(self, conn) -> None:
        if not isinstance(conn.sock, GuardedSocket):
            conn.sock = GuardedSocket(conn.sock, self.read_timeout, self.send_timeout)
        # the request line and headers of this request (a new connection's first, or a kept-alive one's next)
        conn.sock.set_deadline(self.read_timeout)
        conn.sock.in_body = False
        super().enqueue_req(conn)

    def handle(self, conn):
        keepalive, conn = super().handle(conn)
        if conn.sock.dropped:
            conn.sock.dropped = False
            self.log.info("dropped a client that did not send its request line and headers within %s s",
                          self.read_timeout)
            return False, conn
        return keepalive, conn

    def handle_request(self, req, conn) -> bool:
        length = _content_length(req)
        if length is None:  # chunked (or no body): as long as the largest body may take
            length = self.max_body if _chunked(req) else 0
        conn.sock.set_deadline(self.read_timeout + length / self.min_body_rate)
        conn.sock.in_body = True
        conn.sock.close_after_response = False
        keepalive = super().handle_request(req, conn)
        conn.sock.in_body = False
        return keepalive and not conn.sock.close_after_response

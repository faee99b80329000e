"""The HTTP transport (standard library ``http.server`` only).

Routes::

    POST /v1/inversions        task document -> result document (200) or error document
    GET  /v1/inversions/<id>   stored result (200) or not_found (404)
    GET  /v1/inversions/<id>/progress  the task's progress document (queued, running, done)
    DELETE /v1/inversions/<id> cancel the caller's request of a task in flight (200, a
                               status document), not_found (404) or forbidden (403)
    GET  /v1/models            the models served (built-in, installed, --models DIR)
    POST /v1/learnings/<id>    a learning's record of one run (learning id <id>) -> stored
    GET  /v1/learnings/<id>    the records of learning (or result) <id>, or not_found
    GET  /healthz              liveness and load of this replica
    GET  /metrics              Prometheus text format
    GET  /, /results/<id>[.json|.csv]   the results page (:mod:`flexinv.service.web_page`)

Error answers carry the error document with the status of its code (400, 401, 404, 413,
422, 500, 503, 504). A body over the limit is refused from its Content-Length, unread;
with ``Expect: 100-continue`` the ``100 Continue`` is sent only once the route, the token
and the size are accepted. Limits of the transport (``ServiceConfig``): a connection past
``http_max_connections`` is answered ``busy`` (503) at once; a request not received within
``http_request_deadline`` (or with a pause past ``http_read_timeout``) is cut off
(``timeout``, 504). A client that closes its connection while its task is queued has gone:
the task is dropped unsolved.

Who a request comes from (the owner that :meth:`Service.cancel` checks): the peer's
address and, when the client sends one, its ``X-Flexinv-Client`` header (a random key of
at most 128 printable characters that :class:`~flexinv.client.remote.HttpClient` makes
per client object). Only the owner of a request may cancel it.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import select
import socket
import threading
import time
from concurrent.futures import TimeoutError as FutureTimeout
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING

from flexinv.schemas.errors import FlexinvError

if TYPE_CHECKING:
    from flexinv.service.app import Answer, Service

__all__ = ["HttpFrontend"]

log = logging.getLogger(__name__)

_PREFIX = "/v1/inversions"
_LEARNINGS = "/v1/learnings/"
_PROGRESS = "/progress"
#: the header that carries a client's own key (part of its identity for a cancel)
CLIENT_HEADER = "X-Flexinv-Client"
_CLIENT_KEY = re.compile(r"[\x21-\x7e]{1,128}")


def parse_address(address: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` allowed) -> (host, port); raises ``ValueError``."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"HTTP address {address!r} is not HOST:PORT")
    return host.strip("[]") or "127.0.0.1", int(port)


#: an oversized body up to this size is read and dropped before the 413 answer [bytes]
DRAIN_LIMIT = 256 * 1024 * 1024


#: how often the deadline watchdog looks at the connections being read [s]
_DEADLINE_POLL = 0.25
#: a Content-Length header value: ASCII digits only (``str.isdigit`` also takes "²")
_LENGTH = re.compile(r"[0-9]{1,19}")


def content_length(value: str | None) -> int | None:
    """The value of a Content-Length header, or None if absent or not a decimal number."""
    if value is None or not _LENGTH.fullmatch(value.strip(" \t")):
        return None
    return int(value)


def peer_gone(sock: socket.socket) -> bool:
    """True if the peer of ``sock`` has closed (or half-closed) its side or reset it."""
    try:
        readable, _, _ = select.select([sock], [], [], 0)
        if not readable:
            return False
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except (OSError, ValueError):  # reset, or closed meanwhile
        return True


def _too_large(n: int, limit: int) -> FlexinvError:
    return FlexinvError("too_large", f"request body has {n} bytes, the limit is {limit}", "",
                        {"limit": limit, "size": n})


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    # socketserver's listen backlog of 5 resets connections when a few dozen clients
    # connect at once while the process is busy (measured: 17 resets in 960 requests from
    # 32 clients; none with 128)
    request_queue_size = 128

    def __init__(self, address, handler, service: Service):
        self.service = service
        self.max_connections = service.config.http_max_connections
        self.connections = 0
        self.refused = 0
        self._lock = threading.Lock()
        # handler -> monotonic time by which its request must have been read
        self.reading: dict[_Handler, float] = {}
        super().__init__(address, handler)

    def process_request(self, request, client_address) -> None:
        with self._lock:
            full = self.connections >= self.max_connections
            if not full:
                self.connections += 1
        if full:
            self.refused += 1
            self._refuse(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            with self._lock:
                self.connections -= 1
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._lock:
                self.connections -= 1

    def _refuse(self, request: socket.socket) -> None:
        """Answer ``busy`` on the accepting thread without reading the request: quick, and
        never blocking (the send has a short timeout)."""
        from flexinv.service.app import error_answer

        answer = error_answer(FlexinvError(
            "busy", f"the server is serving its most connections "
                    f"({self.max_connections}); retry later", "",
            {"http_max_connections": self.max_connections}))
        head = (f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(answer.body)}\r\nConnection: close\r\n"
                f"Retry-After: 1\r\n\r\n").encode("ascii")
        self.service.metrics.error("http", "busy")
        try:
            request.settimeout(1.0)
            request.sendall(head + answer.body)
            request.shutdown(socket.SHUT_WR)
            # what the client already sent is read, so that closing does not reset the
            # connection before it has read the answer
            request.recv(1 << 16, socket.MSG_DONTWAIT)
        except OSError as exc:
            log.info("http busy reply not delivered: %s", exc)
        finally:
            self.shutdown_request(request)

    def expire(self, now: float) -> None:
        """Cut off the connections whose request is not read by its deadline."""
        with self._lock:
            late = [h for h, deadline in self.reading.items() if now > deadline]
            for h in late:
                del self.reading[h]
                h.expired = True  # from here on the handler writes nothing
        for h in late:
            h.cut_off()


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"
    server_version = "flexinv"
    # a request line without a version is answered as HTTP/1.0 (with a status line and
    # headers), not as HTTP/0.9, whose replies are a bare body
    default_request_version = "HTTP/1.0"

    def setup(self) -> None:
        self.timeout = self.server.service.config.http_read_timeout
        self.expired = False
        super().setup()

    def handle_one_request(self) -> None:
        # the whole request (line, headers, body) must arrive by the deadline; the
        # server's watchdog cuts a connection off past it
        self._reading(True)
        try:
            super().handle_one_request()
        finally:
            self._reading(False)
        if self.expired:
            self.close_connection = True

    def _reading(self, on: bool) -> None:
        srv = self.server
        with srv._lock:
            if on:
                srv.reading[self] = (time.monotonic()
                                     + srv.service.config.http_request_deadline)
            else:
                srv.reading.pop(self, None)

    def cut_off(self) -> None:
        """Called by the watchdog: the request was not read in time; answer ``timeout``
        if the request had not been answered yet, and end the connection."""
        deadline = self.server.service.config.http_request_deadline
        log.info("http %s: request not received within %.3g s; closing",
                 self.client_address[0], deadline)
        from flexinv.service.app import error_answer

        answer = error_answer(FlexinvError(
            "timeout", f"the request was not received within {deadline:.6g} s", "",
            {"http_request_deadline": deadline}))
        self.server.service.metrics.error("http", "timeout")
        try:
            self.connection.sendall(
                (f"HTTP/1.1 504 Gateway Timeout\r\nContent-Type: application/json\r\n"
                 f"Content-Length: {len(answer.body)}\r\nConnection: close\r\n\r\n")
                .encode("ascii") + answer.body)
        except OSError:
            pass
        try:
            self.connection.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def _read_done(self) -> bool:
        """The request is read: stop its deadline. False if the watchdog cut it off."""
        srv = self.server
        with srv._lock:
            srv.reading.pop(self, None)
            return not self.expired

    def log_message(self, format: str, *args) -> None:  # noqa: A002 (stdlib signature)
        log.debug("http %s: " + format, self.address_string(), *args)

    # ------------------------------------------------------------------ helpers
    def _send(self, status: int, body: bytes, content_type: str = "application/json",
              headers: dict[str, str] | None = None) -> None:
        if not self._read_done():  # the deadline watchdog answered already
            self.close_connection = True
            return
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _answer(self, answer: Answer) -> None:
        headers = {}
        if answer.rid is not None and answer.ok:
            headers["Location"] = f"{_PREFIX}/{answer.rid}"
            headers["X-Flexinv-Cache"] = "hit" if answer.cached else "miss"
        self._send(answer.status, answer.body, headers=headers)

    def _error(self, exc: FlexinvError, transport_close: bool = False,
               headers: dict[str, str] | None = None) -> None:
        from flexinv.service.app import error_answer

        headers = dict(headers or {})
        if transport_close:
            self.close_connection = True
            headers["Connection"] = "close"
        self.server.service.metrics.error("http", exc.code)
        answer = error_answer(exc)
        self._send(answer.status, answer.body, headers=headers or None)

    def send_error(self, code: int, message: str | None = None,
                   explain: str | None = None) -> None:
        """The standard library's own refusals (bad request line, header too long, too many
        headers, unsupported method or version) as error documents instead of HTML."""
        if code in (413, 414, 431):
            err = FlexinvError("too_large", f"request refused: {message or code}", "",
                               {"http_status": code})
        elif code in (404, 405, 501):
            err = FlexinvError("not_found", f"no route {str(self.command)[:20]!r}: "
                                            f"{message or code}", "", {"http_status": code})
        else:
            err = FlexinvError("invalid_task", f"malformed HTTP request: {message or code}", "",
                               {"http_status": code})
        self.close_connection = True
        try:
            self._error(err, transport_close=True)
        except OSError as exc:
            log.info("http error reply not delivered: %s", exc)

    def _authorised(self) -> bool:
        token = self.server.service.config.http_token
        if token is None or self.path.split("?")[0] == "/healthz":
            return True
        scheme, _, credentials = self.headers.get("Authorization", "").strip().partition(" ")
        # the scheme is case-insensitive (RFC 7235); the token is compared in constant time
        if scheme.lower() == "bearer" and hmac.compare_digest(
                credentials.strip().encode("utf-8", "surrogateescape"), token.encode()):
            return True
        self._error(FlexinvError("unauthorized", "missing or wrong bearer token "
                                                 "(Authorization: Bearer <token>)"),
                    headers={"WWW-Authenticate": 'Bearer realm="flexinv"'})
        return False

    # ------------------------------------------------------------------ methods
    def do_GET(self) -> None:  # noqa: N802 (stdlib naming)
        try:
            if not self._read_done() or not self._authorised():
                return
            svc = self.server.service
            path = self.path.split("?", 1)[0]
            if path.startswith(_PREFIX + "/") and path.endswith(_PROGRESS):
                self._send_status(svc.progress(path[len(_PREFIX) + 1:-len(_PROGRESS)],
                                               "http"))
            elif path.startswith(_PREFIX + "/"):
                self._answer(svc.lookup(path[len(_PREFIX) + 1:], "http"))
            elif path.startswith(_LEARNINGS):
                self._send_status(svc.learnings(path[len(_LEARNINGS):], "http"))
            elif path == "/v1/models":
                svc.metrics.request("http", "models")
                self._send(200, svc.models_document())
            elif path == "/healthz":
                health = svc.health()
                health["http_connections"] = self.server.connections
                self._send(200 if health["status"] == "ok" else 503,
                           json.dumps(health).encode())
            elif path == "/metrics":
                self._send(200, svc.metrics.render().encode(),
                           "text/plain; version=0.0.4; charset=utf-8")
            elif path == "/" or path.startswith("/results/"):
                from flexinv.service.web_page import respond

                status, body, kind, headers = respond(svc, path, self.path.partition("?")[2])
                self._send(status, body, kind, headers)
            else:
                self._error(FlexinvError("not_found", f"no route GET {path[:200]}", ""))
        except (BrokenPipeError, ConnectionResetError) as exc:
            log.info("http client went away: %s", exc)
        except Exception as exc:  # a bug must still answer with a document
            self._internal(exc)

    def _internal(self, exc: Exception) -> None:
        log.exception("http %s %s", self.command, self.path[:200])
        try:
            self._error(FlexinvError("internal", f"{type(exc).__name__}: {exc}"),
                        transport_close=True)
        except OSError as again:  # the reply itself failed: drop the link
            log.info("http internal error reply not delivered: %s", again)
            self.close_connection = True

    do_HEAD = do_GET

    def do_DELETE(self) -> None:  # noqa: N802 (stdlib naming)
        """Cancel: ``DELETE /v1/inversions/<id>`` (no body)."""
        try:
            if self.headers.get("Content-Length") or self.headers.get("Transfer-Encoding"):
                self._drain_or_close()
            if not self._read_done() or not self._authorised():
                return
            path = self.path.split("?", 1)[0]
            rid = path[len(_PREFIX) + 1:] if path.startswith(_PREFIX + "/") else None
            if not rid or "/" in rid:
                self._error(FlexinvError("not_found", f"no route DELETE {path[:200]}", ""))
                return
            owner = self._owner()
            if owner is not None:
                self._send_status(self.server.service.cancel(rid, owner, "http"))
        except (BrokenPipeError, ConnectionResetError) as exc:
            log.info("http client went away: %s", exc)
        except Exception as exc:  # a bug must still answer with a document
            self._internal(exc)

    def _owner(self) -> str | None:
        """Who sends this request (module docstring), or None after refusing a bad
        ``X-Flexinv-Client`` header."""
        owner = f"http:{self.client_address[0]}"
        key = self.headers.get(CLIENT_HEADER)
        if key is None:
            return owner
        if not _CLIENT_KEY.fullmatch(key):
            self._error(FlexinvError("invalid_task", f"header {CLIENT_HEADER}: at most 128 "
                                     "printable ASCII characters, no spaces"))
            return None
        return f"{owner}#{key}"

    def _send_status(self, answer: Answer) -> None:
        """A status document (cancel, progress) or an error, without result headers."""
        self._send(answer.status, answer.body)

    def do_POST(self) -> None:  # noqa: N802 (stdlib naming)
        try:
            self._post()
        except (BrokenPipeError, ConnectionResetError) as exc:
            log.info("http client went away: %s", exc)
        except TimeoutError as exc:
            log.info("http client too slow to send its body: %s", exc)
            self.close_connection = True
        except Exception as exc:  # a bug must still answer with a document
            self._internal(exc)

    def _post(self) -> None:
        svc = self.server.service
        if not self._route_ok():
            self._drain_or_close()
            if self._read_done():
                self._error(self._no_route())
            return
        if not self._authorised():
            self.close_connection = True
            return
        n = self._length()
        if n is None:
            return
        body = self.rfile.read(n)
        if len(body) < n or not self._read_done():
            self.close_connection = True
            return
        path = self.path.split("?", 1)[0]
        if path.startswith(_LEARNINGS):
            self._send_status(svc.put_learning(path[len(_LEARNINGS):], body, "http"))
            return
        owner = self._owner()
        if owner is None:
            return
        sock = self.connection
        # while the task waits in the queue, the pool asks whether its client is still
        # there (a close, or a half-close, which HTTP cannot tell apart, counts as gone);
        # the answer is still written, in case the client only half-closed
        fut = svc.submit(body, "http", client=f"http:{self.client_address[0]}",
                         gone=lambda: peer_gone(sock), owner=owner)
        del body
        try:
            answer = fut.result(timeout=svc.config.reply_timeout)
        except FutureTimeout:
            self._error(FlexinvError("timeout", f"no answer within "
                                                f"{svc.config.reply_timeout:.6g} s"))
            return
        self._answer(answer)

    def _route_ok(self) -> bool:
        path = self.path.split("?", 1)[0]
        return path in (_PREFIX, _PREFIX + "/") or (path.startswith(_LEARNINGS)
                                                    and "/" not in path[len(_LEARNINGS):])

    def _no_route(self) -> FlexinvError:
        return FlexinvError("not_found", f"no route POST {self.path.split('?', 1)[0][:200]}",
                            "")

    def _length(self) -> int | None:
        """The body length of a POST, or None after answering a refusal (no or a malformed
        Content-Length, chunked, or over the size limit)."""
        svc = self.server.service
        n = content_length(self.headers.get("Content-Length"))
        if self.headers.get("Transfer-Encoding") or n is None:
            self._read_done()
            self._error(FlexinvError("invalid_task", "a POST needs a Content-Length header "
                                                     "of decimal digits (chunked bodies are "
                                                     "not accepted)"),
                        transport_close=True)
            return None
        limit = svc.config.max_body_bytes
        if n > limit:
            svc.metrics.request("http", "task")
            if n <= DRAIN_LIMIT and not self._expects_continue():
                # read and drop it, so that the client sees the answer
                left = n
                while left > 0:
                    chunk = self.rfile.read(min(left, 1 << 20))
                    if not chunk:
                        break
                    left -= len(chunk)
            if self._read_done():
                self._error(_too_large(n, limit), transport_close=True)
            return None
        return n

    def _expects_continue(self) -> bool:
        return self.headers.get("Expect", "").lower() == "100-continue"

    def handle_expect_100(self) -> bool:
        """``Expect: 100-continue``: ``100 Continue`` only once the route, the token and
        the size are accepted; otherwise the final answer, and the body is never read."""
        try:
            if self.command != "POST":
                return super().handle_expect_100()
            if not self._route_ok():
                self._read_done()
                self._error(self._no_route(), transport_close=True)
                return False
            if not self._authorised():
                self.close_connection = True
                return False
            if self._length() is None:
                return False
            return super().handle_expect_100()
        except OSError as exc:
            log.info("http client went away: %s", exc)
            self.close_connection = True
            return False

    def _drain_or_close(self) -> None:
        n = content_length(self.headers.get("Content-Length"))
        if n is not None and n <= 1 << 20 and not self._expects_continue():
            self.rfile.read(n)
        else:
            self.close_connection = True


class HttpFrontend:
    """A :class:`ThreadingHTTPServer` on its own thread."""

    def __init__(self, service: Service, address: str):
        host, port = parse_address(address)
        self.server = _Server((host, port), _Handler, service)
        self._thread = threading.Thread(target=self.server.serve_forever,
                                        kwargs={"poll_interval": 0.2},
                                        name="flexinv-http", daemon=True)
        self._stop = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, name="flexinv-http-deadline",
                                          daemon=True)

    def _watch(self) -> None:
        while not self._stop.wait(_DEADLINE_POLL):
            self.server.expire(time.monotonic())

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.server.server_address[:2]
        return str(host), int(port)

    @property
    def url(self) -> str:
        host, port = self.address
        return f"http://{host}:{port}"

    def start(self) -> None:
        self._thread.start()
        self._watchdog.start()
        log.info("http: listening on %s", self.url)

    def close(self) -> None:
        self._stop.set()
        self._watchdog.join(5.0)
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(5.0)

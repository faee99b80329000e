"""The HTTP transport (standard library ``http.server`` only).

Routes::

    POST /v1/inversions        task document -> result document (200) or error document
    GET  /v1/inversions/<id>   stored result (200) or not_found (404)
    GET  /v1/models            the built-in models
    GET  /healthz              liveness and load of this replica
    GET  /metrics              Prometheus text format

Error answers carry the error document with the status of its code (400, 401, 404, 413,
422, 500, 503, 504). A body over the limit is refused from its Content-Length, unread.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
from concurrent.futures import TimeoutError as FutureTimeout
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING

from flexinv.schemas.errors import FlexinvError

if TYPE_CHECKING:
    from flexinv.service.app import Answer, Service

__all__ = ["HttpFrontend"]

log = logging.getLogger(__name__)

_PREFIX = "/v1/inversions"


def parse_address(address: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` allowed) -> (host, port); raises ``ValueError``."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"HTTP address {address!r} is not HOST:PORT")
    return host.strip("[]") or "127.0.0.1", int(port)


#: an oversized body up to this size is read and dropped before the 413 answer [bytes]
DRAIN_LIMIT = 256 * 1024 * 1024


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
        super().__init__(address, handler)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"
    server_version = "flexinv"
    # a request line without a version is answered as HTTP/1.0 (with a status line and
    # headers), not as HTTP/0.9, whose replies are a bare body
    default_request_version = "HTTP/1.0"

    def setup(self) -> None:
        self.timeout = self.server.service.config.http_read_timeout
        super().setup()

    def log_message(self, format: str, *args) -> None:  # noqa: A002 (stdlib signature)
        log.debug("http %s: " + format, self.address_string(), *args)

    # ------------------------------------------------------------------ helpers
    def _send(self, status: int, body: bytes, content_type: str = "application/json",
              headers: dict[str, str] | None = None) -> None:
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
            if not self._authorised():
                return
            svc = self.server.service
            path = self.path.split("?", 1)[0]
            if path.startswith(_PREFIX + "/"):
                self._answer(svc.lookup(path[len(_PREFIX) + 1:], "http"))
            elif path == "/v1/models":
                svc.metrics.request("http", "models")
                self._send(200, svc.models_document())
            elif path == "/healthz":
                health = svc.health()
                self._send(200 if health["status"] == "ok" else 503,
                           json.dumps(health).encode())
            elif path == "/metrics":
                self._send(200, svc.metrics.render().encode(),
                           "text/plain; version=0.0.4; charset=utf-8")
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
        path = self.path.split("?", 1)[0]
        if path not in (_PREFIX, _PREFIX + "/"):
            self._drain_or_close()
            self._error(FlexinvError("not_found", f"no route POST {path[:200]}", ""))
            return
        if not self._authorised():
            self.close_connection = True
            return
        length = self.headers.get("Content-Length")
        if self.headers.get("Transfer-Encoding") or length is None or not length.isdigit():
            self._error(FlexinvError("invalid_task", "a POST needs a Content-Length header "
                                                     "(chunked bodies are not accepted)"),
                        transport_close=True)
            return
        n, limit = int(length), svc.config.max_body_bytes
        if n > limit:
            svc.metrics.request("http", "task")
            if n <= DRAIN_LIMIT:  # read and drop it, so that the client sees the answer
                left = n
                while left > 0:
                    chunk = self.rfile.read(min(left, 1 << 20))
                    if not chunk:
                        break
                    left -= len(chunk)
            self._error(_too_large(n, limit), transport_close=True)
            return
        body = self.rfile.read(n)
        if len(body) < n:
            self.close_connection = True
            return
        fut = svc.submit(body, "http")
        try:
            answer = fut.result(timeout=svc.config.reply_timeout)
        except FutureTimeout:
            self._error(FlexinvError("timeout", f"no answer within "
                                                f"{svc.config.reply_timeout:.6g} s"))
            return
        self._answer(answer)

    def handle_expect_100(self) -> bool:
        """``Expect: 100-continue``: refuse an oversized body before it is sent."""
        length = self.headers.get("Content-Length", "")
        limit = self.server.service.config.max_body_bytes
        if self.command == "POST" and length.isdigit() and int(length) > limit:
            self.server.service.metrics.request("http", "task")
            self._error(_too_large(int(length), limit), transport_close=True)
            return False
        return super().handle_expect_100()

    def _drain_or_close(self) -> None:
        length = self.headers.get("Content-Length", "")
        if length.isdigit() and int(length) <= 1 << 20:
            self.rfile.read(int(length))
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
        log.info("http: listening on %s", self.url)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(5.0)

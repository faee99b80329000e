"""Helpers of the hostile-input tests: raw HTTP over sockets, Zenoh queries, reply checks and
the tally of one fuzzed family (cases, crashes, hangs, replies that are no document)."""

from __future__ import annotations

import json
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import ERROR_CODES, FlexinvError

#: slack on top of a request's own time limit before a missing reply counts as a hang [s]
HANG_MARGIN = 30.0

#: routes whose replies are documents of their own (not a result or an error document)
OWN_DOCUMENTS = ("/healthz", "/metrics", "/v1/models")


@dataclass
class RawReply:
    """What came back on a raw HTTP connection.

    ``status`` is None when the server closed the connection without a reply (acceptable
    for a truncated request), ``hang`` True when neither a reply nor a close came in time.
    """

    status: int | None
    headers: dict[str, str] = field(default_factory=dict)
    body: bytes = b""
    hang: bool = False
    elapsed: float = 0.0


def raw_http(address: tuple[str, int], request: bytes, timeout: float,
             head: bool = False, shut_write: bool = True) -> RawReply:
    """Send ``request`` as is on a new connection and read one reply.

    Parameters
    ----------
    address : (str, int)
        The server's host and port.
    request : bytes
        Everything sent, request line, headers and body, unvalidated.
    timeout : float
        Longest wait for the reply or the close [s]; past it the reply is a hang.
    head : bool
        The request is a HEAD (a reply carries no body whatever its Content-Length).
    shut_write : bool
        Half-close the connection after sending, so that a server waiting for more body
        sees the end at once instead of its read timeout.
    """
    t0 = time.monotonic()
    deadline = t0 + timeout
    buf = b""
    with socket.create_connection(address, timeout=min(timeout, 10.0)) as sock:
        try:
            sock.sendall(request)
            if shut_write:
                sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass  # the server answered and closed early (e.g. 413): read what it sent
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return RawReply(None, hang=True, elapsed=time.monotonic() - t0)
            sock.settimeout(min(left, 5.0))
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                continue
            except (ConnectionResetError, OSError):
                chunk = b""
            if chunk:
                buf += chunk
            reply = _parse(buf, head, closed=not chunk)
            if reply is not None:
                reply.elapsed = time.monotonic() - t0
                return reply
            if not chunk:
                return RawReply(None, elapsed=time.monotonic() - t0)


def _parse(buf: bytes, head: bool, closed: bool) -> RawReply | None:
    """One complete reply of ``buf``, or None while it is incomplete."""
    end = buf.find(b"\r\n\r\n")
    if end < 0:
        return None
    lines = buf[:end].decode("latin-1").split("\r\n")
    parts = lines[0].split(" ", 2)
    if len(parts) < 2 or not parts[1].isdigit():
        raise AssertionError(f"not an HTTP status line: {lines[0][:120]!r}")
    if parts[1] == "100":  # an interim "100 Continue": the reply follows it
        return _parse(buf[end + 4:], head, closed)
    headers = {}
    for line in lines[1:]:
        k, _, v = line.partition(":")
        headers[k.strip().lower()] = v.strip()
    body = buf[end + 4:]
    if not head:
        n = headers.get("content-length")
        if n is None:
            if not closed:
                return None
        elif len(body) < int(n):
            if closed:
                raise AssertionError(f"reply body cut at {len(body)} of {n} bytes")
            return None
        else:
            body = body[:int(n)]
    else:
        body = b""
    return RawReply(int(parts[1]), headers, body)


def document_problem(ok: bool, data: bytes) -> str | None:
    """Why ``data`` is not a valid result (``ok``) or error document; None if it is one."""
    try:
        doc = json_io.loads(data)
        validation.validate(doc, "result" if ok else "error")
    except FlexinvError as exc:
        return f"{'result' if ok else 'error'} reply is not a valid document: {exc}"
    if not ok and doc["error"]["code"] not in ERROR_CODES:
        return f"unknown error code {doc['error']['code']!r}"
    return None


def http_reply_problem(reply: RawReply, path: str = "", head: bool = False) -> str | None:
    """Why an HTTP reply is unacceptable (None: a valid document with a matching status)."""
    if reply.hang:
        return "hang"
    if reply.status is None:
        return None  # closed without a reply: the request was cut or too slow
    if head:
        return None
    route = path.split("?", 1)[0]
    if route in OWN_DOCUMENTS and reply.status == 200:
        return None
    if route == "/healthz" and reply.status == 503:
        return None
    problem = document_problem(reply.status == 200, reply.body)
    if problem is not None:
        return f"status {reply.status}: {problem}; body {reply.body[:160]!r}"
    if reply.status != 200:
        code = json.loads(reply.body)["error"]["code"]
        if ERROR_CODES[code][0] != reply.status:
            return f"status {reply.status} does not match error code {code!r}"
    return None


def zenoh_replies(session: zenoh.Session, selector: str, payload: bytes | None,
                  timeout: float) -> list[tuple[str, bool, bytes]]:
    """Every reply to one query: (key, ok, payload). Raises ``zenoh.ZError`` when the
    selector itself is refused by the client library."""
    kwargs: dict[str, Any] = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    out = []
    for r in session.get(selector, **kwargs):
        if r.ok is not None:
            out.append((str(r.ok.key_expr), True, r.ok.payload.to_bytes()))
        else:
            out.append(("", False, r.err.payload.to_bytes()))
    return out


@dataclass
class Tally:
    """Cases, crashes, hangs and bad replies of one fuzzed family (section Hostile input)."""

    family: str
    cases: int = 0
    hangs: int = 0
    bad: int = 0
    crashes: int = 0
    examples: list[str] = field(default_factory=list)

    def case(self, problem: str | None, what: Any = "") -> None:
        self.cases += 1
        if problem is None:
            return
        if problem == "hang":
            self.hangs += 1
        else:
            self.bad += 1
        if len(self.examples) < 5:
            self.examples.append(f"{problem} <- {str(what)[:200]}")

    def record(self, figures, extra_crashes: int = 0) -> None:
        """Record the four figures and assert the targets (0 crashes, hangs, bad replies)."""
        self.crashes += extra_crashes
        f = self.family
        figures.record("Hostile input", f"{f}: cases tried", self.cases, "cases")
        figures.record("Hostile input", f"{f}: crashes", self.crashes, "crashes", "0")
        figures.record("Hostile input", f"{f}: hangs", self.hangs, "hangs", "0")
        figures.record("Hostile input", f"{f}: replies not a valid result or error document",
                       self.bad, "replies", "0")
        assert self.cases > 0
        assert (self.crashes, self.hangs, self.bad) == (0, 0, 0), self.examples

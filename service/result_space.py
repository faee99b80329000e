"""One result space across replicas: the other replicas' stores, and claims on tasks.

A replica that misses a task in its own store (and has no identical task in flight)
resolves it before solving it (``docs/architecture.md``, One result space):

1. **Claims.** It asks for the claims on the task, liveliness tokens
   ``<p>/claims/<id>/<replica>`` that a replica holds while it solves ``<id>``. If another
   replica holds one, the task is forwarded to it (step 4).
2. **Stores.** Else it asks every other replica's store, ``<p>/results/<id>`` (a
   queryable per replica that replies only when it has the result). A reply whose
   document is a result with that id is the answer: stored here as well, not solved.
3. **Claim.** Else it declares its own claim, asks again (two replicas may have missed
   the same task at once), and the replica with the smallest id among the claimants
   solves; the others withdraw theirs and forward the task to it.
4. **Forwarding.** The task goes to the claimant's own key
   ``<p>/replicas/<claimant>/inversion/<model>?hop=1``, where it joins the identical task
   in flight (coalesced as within one replica); ``hop=1`` makes the claimant answer from
   its own store or workers, never forward again. No answer, or an error answer (the
   claimant died, or failed): the task is solved here.

Every wait is bounded by ``peer_lookup_timeout`` (the claims and the stores) or by the
task's own time limit (forwarding). The claims are best effort: two replicas whose claims
cross within the time a liveliness token takes to propagate both solve, with the same
result (a result depends on the task and the solver version alone). The replicas trust
each other's replies: the access rules (``config/zenoh-acl.json5``) let only the replica
role declare queryables and liveliness tokens and reply under ``<p>/**``; a reply that is
not a result document with the asked id is ignored.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import zenoh

from flexinv.schemas import validation

__all__ = ["ResultSpace"]

log = logging.getLogger(__name__)

#: threads resolving missed tasks at once (each waits for the claims and stores, or for a
#: forwarded task's answer); more misses wait for one of them
RESOLVER_THREADS = 16
#: time a forwarded query waits beyond the task's own time limit [s]
FORWARD_MARGIN = 5.0


class ResultSpace:
    """The other replicas' stores and claims, on this replica's Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
        The replica's open session.
    prefix, replica_id : str
        The key prefix and this replica's id.
    timeout : float
        Longest wait for the claims and for the stores [s].
    """

    def __init__(self, session: zenoh.Session, prefix: str, replica_id: str, timeout: float):
        self.session = session
        self.prefix = prefix
        self.replica_id = replica_id
        self.timeout = float(timeout)
        self._claims: dict[str, Any] = {}  # result id -> this replica's liveliness token
        self._forwards: set[zenoh.CancellationToken] = set()
        self._lock = threading.Lock()
        self._closed = False
        self._executor = ThreadPoolExecutor(RESOLVER_THREADS,
                                            thread_name_prefix="flexinv-peers")

    def close(self) -> None:
        """Stop resolving: forwarded queries are cancelled (their tasks, and the ones still
        to be resolved, are solved here), claims withdrawn."""
        with self._lock:
            self._closed = True
            forwards = list(self._forwards)
        for token in forwards:
            token.cancel()
        # resolutions still queued run, and hand their task to this replica at once (closed)
        self._executor.shutdown(wait=True)
        with self._lock:
            claims, self._claims = list(self._claims.values()), {}
        for token in claims:
            _undeclare(token)

    # ------------------------------------------------------------------ resolution
    def resolve(self, rid: str, model: str, body: bytes, timeout: float,
                found: Callable[[bytes, str], None], solve: Callable[[], None]) -> None:
        """Resolve a missed task in a thread of this space: ``found(data, how)`` with the
        result document another replica had (``how`` ``"store"``) or solved for it
        (``"forwarded"``), else ``solve()`` once this replica holds the claim (also when
        this space is closed or the resolution fails)."""
        def run() -> None:
            try:
                self._resolve(rid, model, body, timeout, found, solve)
            except Exception:  # never leave the task unanswered
                log.exception("resolving task %s with the other replicas", rid[:12])
                solve()
        try:
            self._executor.submit(run)
        except RuntimeError:  # closed
            solve()

    def _resolve(self, rid: str, model: str, body: bytes, timeout: float,
                 found: Callable[[bytes, str], None], solve: Callable[[], None]) -> None:
        if self._closed:
            solve()
            return
        claimant = self._claimant(rid)
        if claimant is None:
            data = self.fetch(rid)
            if data is not None:
                found(data, "store")
                return
            token = self.session.liveliness().declare_token(self._claim_key(rid))
            with self._lock:
                self._claims[rid] = token
            claimant = self._claimant(rid, include_own=True)
            if claimant in (None, self.replica_id):
                solve()
                return
            self.release(rid)
        log.info("task %s is being solved by replica %s: forwarded to it", rid[:12], claimant)
        data = self._forward(claimant, rid, model, body, timeout)
        if data is None:
            log.warning("replica %s gave no result for task %s: solving it here", claimant,
                        rid[:12])
            solve()
        else:
            found(data, "forwarded")

    def release(self, rid: str) -> None:
        """Withdraw this replica's claim on ``rid`` (once its result is stored)."""
        with self._lock:
            token = self._claims.pop(rid, None)
        if token is not None:
            _undeclare(token)

    # ------------------------------------------------------------------ queries
    def _claim_key(self, rid: str) -> str:
        return f"{self.prefix}/claims/{rid}/{self.replica_id}"

    def _claimant(self, rid: str, include_own: bool = False) -> str | None:
        """The replica that solves ``rid``: the smallest id among the claimants (this
        replica counted only with ``include_own``), or None."""
        ids = set()
        for reply in self.session.liveliness().get(f"{self.prefix}/claims/{rid}/*",
                                                   timeout=self.timeout):
            if reply.ok is not None:
                ids.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        if not include_own:
            ids.discard(self.replica_id)
        return min(ids) if ids else None

    def fetch(self, rid: str) -> bytes | None:
        """The result ``rid`` from another replica's store, or None (no replica has it,
        or none answered within the timeout)."""
        replies = self.session.get(f"{self.prefix}/results/{rid}", timeout=self.timeout,
                                   consolidation=zenoh.ConsolidationMode.NONE,
                                   allowed_destination=zenoh.Locality.REMOTE)
        for reply in replies:
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                if is_result(data, rid):
                    return data
                log.warning("ignored a reply on %s/results/%s that is not that result",
                            self.prefix, rid[:12])
        return None

    def _forward(self, claimant: str, rid: str, model: str, body: bytes,
                 timeout: float) -> bytes | None:
        wait = timeout + FORWARD_MARGIN
        token = zenoh.CancellationToken()
        with self._lock:
            if self._closed:
                return None
            self._forwards.add(token)
        try:
            replies = self.session.get(
                f"{self.prefix}/replicas/{claimant}/inversion/{model}?hop=1;timeout={wait:g}",
                payload=body, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=wait,
                consolidation=zenoh.ConsolidationMode.NONE,
                allowed_destination=zenoh.Locality.REMOTE, cancellation_token=token)
            for reply in replies:
                if reply.ok is not None and is_result(reply.ok.payload.to_bytes(), rid):
                    return reply.ok.payload.to_bytes()
            return None
        finally:
            with self._lock:
                self._forwards.discard(token)


def is_result(data: bytes, rid: str) -> bool:
    """True if ``data`` is a result document (JSON) with the id ``rid``."""
    try:
        doc = json.loads(data)
    except ValueError:
        return False
    return (isinstance(doc, dict) and doc.get("schema") == validation.RESULT_SCHEMA
            and doc.get("id") == rid)


def _undeclare(token: Any) -> None:
    try:
        token.undeclare()
    except zenoh.ZError as exc:  # the session is closing
        log.debug("claim undeclare: %s", exc)

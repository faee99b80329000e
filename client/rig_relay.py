"""A fault-injecting relay between a rig client and a rig (``flexinv rig-relay``).

These machines have no ``tc netem``, so the lossy link is a small Zenoh relay process: it
listens where the client connects and connects to the rig, and carries the rig's keys
across (``rig/<rig>/setpoint`` client to rig; ``rig/<rig>/measurement`` and
``rig/<rig>/status`` rig to client; ``rig/<rig>/control`` queries forwarded and answered
unchanged). Setpoint and measurement messages pass through :class:`FaultyLink`, one per
direction, each with its own seeded random stream: a message is dropped, duplicated, held
back behind the next one (reordered) and delayed (a fixed delay plus a uniform jitter that
keeps the order) with the probabilities of :class:`LinkFaults`. Its counters answer the
query ``relay/<rig>/stats``.

The client and the rig each see only the relay (two Zenoh sessions in this process, not
linked to each other; multicast scouting and gossip off), so every message of the run
takes the faulty path.
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import json
import logging
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from flexinv.schemas.errors import FlexinvError

log = logging.getLogger(__name__)

__all__ = ["FaultyLink", "LinkFaults", "relay_stats", "serve", "spawned_relay"]

#: a message held back for reordering is released after this long without a next one [s]
REORDER_RELEASE = 0.02


@dataclass(frozen=True)
class LinkFaults:
    """The faults of one direction of the link (each per message).

    Attributes
    ----------
    drop : float
        Probability that a message is lost.
    duplicate : float
        Probability that a message is delivered twice.
    reorder : float
        Probability that a message is held back and delivered after the next one.
    delay : float
        Fixed delay of every message [s].
    jitter : float
        Extra delay, uniform in [0, jitter] [s]; the order of the messages is kept (a
        message never overtakes one sent before it: reordering is ``reorder``'s).
    seed : int
        Seed of the random stream (each direction derives its own from it).
    """

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} = {p} must be a probability in [0, 1]")
        for name in ("delay", "jitter"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} = {getattr(self, name)} must be >= 0 [s]")

    def args(self) -> list[str]:
        """The command-line options of ``flexinv rig-relay`` for these faults."""
        return [a for f in dataclasses.fields(self)
                for a in (f"--{f.name}", str(getattr(self, f.name)))]


class FaultyLink:
    """One direction of the relay: messages in, faulty messages out to ``deliver``.

    A thread delivers the messages at their due times; :meth:`close` ends it.
    """

    def __init__(self, faults: LinkFaults, deliver: Callable[[bytes], None], stream: int):
        self.faults, self.deliver = faults, deliver
        self.rng = random.Random(faults.seed * 1000 + stream)
        self.counts = {"in": 0, "dropped": 0, "duplicated": 0, "reordered": 0,
                       "delivered": 0}
        self._heap: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._last_due = 0.0
        self._held: tuple[float, bytes] | None = None
        self._cond = threading.Condition()
        self._open = True
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _schedule(self, due: float, payload: bytes) -> None:
        heapq.heappush(self._heap, (due, self._seq, payload))
        self._seq += 1

    def push(self, payload: bytes) -> None:
        """A message from the sender: its faults drawn, then it is scheduled."""
        f, rng = self.faults, self.rng
        with self._cond:
            self.counts["in"] += 1
            if rng.random() < f.drop:
                self.counts["dropped"] += 1
                return
            copies = 2 if rng.random() < f.duplicate else 1
            self.counts["duplicated"] += copies - 1
            now = time.monotonic()
            due = max(self._last_due, now + f.delay + rng.uniform(0.0, f.jitter))
            if self._held is None and rng.random() < f.reorder:
                self.counts["reordered"] += 1
                self._held = (now, payload)
                return
            self._last_due = due
            for _ in range(copies):
                self._schedule(due, payload)
            if self._held is not None:  # the held-back message goes behind this one
                self._schedule(due, self._held[1])
                self._held = None
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                if not self._open:
                    return
                now = time.monotonic()
                if self._held is not None and now - self._held[0] > REORDER_RELEASE:
                    self._schedule(max(self._last_due, now), self._held[1])
                    self._held = None
                due = [heapq.heappop(self._heap)[2] for _ in range(len(self._heap))
                       if self._heap[0][0] <= now]
                if not due:
                    wait = self._heap[0][0] - now if self._heap else REORDER_RELEASE
                    self._cond.wait(min(max(wait, 0.0), REORDER_RELEASE))
                    continue
                self.counts["delivered"] += len(due)
            for payload in due:
                self.deliver(payload)

    def close(self) -> None:
        with self._cond:
            self._open = False
            self._cond.notify()
        self._thread.join(timeout=5.0)


def serve(rig: str, listen: tuple[str, ...], connect: tuple[str, ...], faults: LinkFaults,
          duration_limit: float | None = None, stop: threading.Event | None = None) -> None:
    """Run the relay of rig ``rig`` until ``stop`` is set (or the duration limit [s])."""
    import zenoh

    from flexinv.zenoh_config import zenoh_config

    stop = stop or threading.Event()
    base = f"rig/{rig}"
    with zenoh.open(zenoh_config(listen=listen, lease=None)) as front, \
            zenoh.open(zenoh_config(connect=connect, lease=None)) as back, \
            ThreadPoolExecutor(4) as pool:
        block = zenoh.CongestionControl.BLOCK
        to_rig = back.declare_publisher(f"{base}/setpoint", congestion_control=block,
                                        express=True)
        to_client = front.declare_publisher(f"{base}/measurement", congestion_control=block,
                                            express=True)
        status = front.declare_publisher(f"{base}/status")
        links = {"setpoint": FaultyLink(faults, to_rig.put, 1),
                 "measurement": FaultyLink(faults, to_client.put, 2)}
        front.declare_subscriber(f"{base}/setpoint",
                                 lambda s: links["setpoint"].push(s.payload.to_bytes()))
        back.declare_subscriber(f"{base}/measurement",
                                lambda s: links["measurement"].push(s.payload.to_bytes()))
        back.declare_subscriber(f"{base}/status", lambda s: status.put(s.payload.to_bytes()))

        def forward(query) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                for reply in back.get(f"{base}/control", payload=payload, timeout=10.0):
                    if reply.ok is not None:
                        query.reply(query.key_expr, reply.ok.payload.to_bytes())
                        break
            finally:
                query.drop()

        def stats(query) -> None:
            try:
                doc = {name: link.counts for name, link in links.items()}
                doc["faults"] = dataclasses.asdict(faults)
                query.reply(query.key_expr, json.dumps(doc).encode())
            finally:
                query.drop()

        front.declare_queryable(f"{base}/control", lambda q: pool.submit(forward, q))
        front.declare_queryable(f"relay/{rig}/stats", stats)
        log.info("relay of rig %s: %s -> %s, faults %s", rig, list(listen), list(connect),
                 dataclasses.asdict(faults))
        t_end = None if duration_limit is None else time.monotonic() + duration_limit
        try:
            while not stop.wait(0.1):
                if t_end is not None and time.monotonic() > t_end:
                    break
        finally:
            for link in links.values():
                link.close()


def run_process(rig: str, listen: tuple[str, ...], connect: tuple[str, ...],
                faults: LinkFaults, duration_limit: float | None = None) -> None:
    """``serve`` in this process until SIGTERM or SIGINT (``flexinv rig-relay``)."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    serve(rig, listen, connect, faults, duration_limit, stop)


def relay_stats(session, rig: str, timeout: float = 5.0) -> dict[str, Any]:
    """The relay's counters per direction (``in``, ``dropped``, ``duplicated``,
    ``reordered``, ``delivered``) and its faults."""
    for reply in session.get(f"relay/{rig}/stats", timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise FlexinvError("timeout", f"the relay of rig {rig!r} did not answer within {timeout} s")


@contextlib.contextmanager
def spawned_relay(rig: str, rig_endpoint: str, faults: LinkFaults,
                  ready_timeout: float = 60.0) -> Iterator[str]:
    """Run ``flexinv rig-relay`` in front of ``rig_endpoint`` on a free loopback port;
    yields the endpoint a client connects to. The process is always ended afterwards
    (SIGTERM, then kill)."""
    from flexinv.client.rig_stream import end_process, free_port, wait_until_ready

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "flexinv.client.cli", "-q", "rig-relay", "--rig", rig,
           "--zenoh-listen", endpoint, "--zenoh-connect", rig_endpoint, *faults.args()]
    proc = subprocess.Popen(cmd, env=dict(os.environ))
    try:
        wait_until_ready(proc, endpoint, rig, ready_timeout, "flexinv rig-relay")
        yield endpoint
    finally:
        end_process(proc, 10.0)

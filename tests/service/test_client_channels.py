"""The client's Zenoh subscribers on channels read by threads of its own
(``client/remote.py``): ``ZenohClient.follow``'s ``ProgressFeed`` and the
``SubscriberThread`` of the replica directory and ``watch_replicas``. Real sessions on
loopback: a publisher (or token owner) in place of the replica, the client connected to
it."""

from __future__ import annotations

import json
import threading
import time

import zenoh
from service_helpers import free_port

from flexinv.client.remote import SubscriberThread, ZenohClient
from flexinv.zenoh_config import zenoh_config

RID = "ab" * 32


def test_the_feed_gives_the_task_s_documents_in_order_and_nothing_else():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with zenoh.open(zenoh_config(listen=(endpoint,))) as replica, \
            ZenohClient([endpoint], timeout=30) as client, client.follow(RID) as feed:
        other = replica.declare_publisher(f"flexinv/progress/{'cd' * 32}")
        mine = replica.declare_publisher(f"flexinv/progress/{RID}")
        # the subscription reaches the publisher's session after a round trip: publish
        # until the first document comes through
        deadline = time.monotonic() + 30
        first = None
        while first is None and time.monotonic() < deadline:
            mine.put(json.dumps({"id": RID, "state": "queued"}))
            first = feed.next(0.2)
        assert first == {"id": RID, "state": "queued"}
        while feed.next(0.3) is not None:  # the extra copies of the first
            pass
        other.put(json.dumps({"id": "cd" * 32, "state": "running"}))  # another task's
        mine.put(b"not json")
        mine.put(json.dumps(["not", "an", "object"]))
        for k in range(3):
            mine.put(json.dumps({"id": RID, "state": "running", "iteration": k}))
        got = [feed.next(10.0) for _ in range(3)]
        assert [d["iteration"] for d in got] == [0, 1, 2]
        assert feed.next(0.3) is None  # nothing more: the wait ends
    feed.close()  # a second close does nothing
    assert feed.next(5.0) is None  # closed


def test_a_subscriber_thread_hands_the_samples_over_in_order_on_its_own_thread():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    seen: list[tuple[str, str, str]] = []
    probes: set[str] = set()
    changed = threading.Condition()

    def on_sample(sample) -> None:
        key = str(sample.key_expr).rsplit("/", 1)[-1]
        if key.startswith("probe"):
            with changed:
                probes.add(key)
                changed.notify_all()
            return
        if key == "bad":
            raise RuntimeError("a handler that fails")  # logged; the next ones still come
        with changed:
            seen.append((key, str(sample.kind).rsplit(".", 1)[-1],
                         threading.current_thread().name))
            changed.notify_all()

    def wait(n: int) -> None:
        with changed:
            assert changed.wait_for(lambda: len(seen) >= n, 30), seen

    with zenoh.open(zenoh_config(listen=(endpoint,))) as replica, \
            zenoh.open(zenoh_config(connect=(endpoint,))) as client:
        sub = SubscriberThread(lambda h: client.liveliness().declare_subscriber(
            "flexinv/replicas/*", h, history=False), on_sample, "test-tokens")
        # the subscription reaches the other session after a round trip: probe tokens
        # until one is seen
        deadline, k, held = time.monotonic() + 30, 0, []
        while not probes and time.monotonic() < deadline:
            held.append(replica.liveliness().declare_token(f"flexinv/replicas/probe{k}"))
            k += 1
            with changed:
                changed.wait_for(lambda: bool(probes), 0.3)
        assert probes, "the subscription never became live"
        token = replica.liveliness().declare_token("flexinv/replicas/r1")
        wait(1)
        replica.liveliness().declare_token("flexinv/replicas/bad")
        token2 = replica.liveliness().declare_token("flexinv/replicas/r2")
        wait(2)
        token.undeclare()
        token2.undeclare()
        wait(4)
        sub.undeclare()
        assert not sub._thread.is_alive()
    assert [s[:2] for s in seen[:4]] == [("r1", "PUT"), ("r2", "PUT"), ("r1", "DELETE"),
                                          ("r2", "DELETE")]
    assert {s[2] for s in seen} == {"test-tokens"}

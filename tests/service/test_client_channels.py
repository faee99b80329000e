"""The client's Zenoh subscribers on channels read by threads of its own
(``client/remote.py``, ``SubscriberThread``): ``ZenohClient.follow`` and the replicas'
tokens. Real sessions on loopback: a publisher (or token owner) in place of the replica,
the client connected to it."""

from __future__ import annotations

import json
import threading
import time

import zenoh
from service_helpers import free_port

from flexinv.client.remote import SubscriberThread, ZenohClient
from flexinv.zenoh_config import zenoh_config

RID = "ab" * 32


def test_follow_hands_over_the_task_s_documents_in_order_and_nothing_else():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    docs: list[tuple[dict, str]] = []
    changed = threading.Condition()

    def on_progress(doc: dict) -> None:
        with changed:
            docs.append((doc, threading.current_thread().name))
            changed.notify_all()

    with zenoh.open(zenoh_config(listen=(endpoint,))) as replica, \
            ZenohClient([endpoint], timeout=30) as client:
        sub = client.follow(RID, on_progress)
        other = replica.declare_publisher(f"flexinv/progress/{'cd' * 32}")
        mine = replica.declare_publisher(f"flexinv/progress/{RID}")
        # the subscription reaches the publisher's session after a round trip: publish
        # until the first document comes through
        deadline = time.monotonic() + 30
        while not docs and time.monotonic() < deadline:
            mine.put(json.dumps({"id": RID, "state": "queued"}))
            with changed:
                changed.wait_for(lambda: bool(docs), 0.2)
        assert docs, "the subscription never became live"
        other.put(json.dumps({"id": "cd" * 32, "state": "running"}))  # another task's
        mine.put(b"not json")
        mine.put(json.dumps(["not", "an", "object"]))
        for k in range(3):
            mine.put(json.dumps({"id": RID, "state": "running", "iteration": k}))
        mine.put(json.dumps({"id": RID, "state": "failed", "code": "cancelled"}))
        with changed:
            assert changed.wait_for(lambda: docs[-1][0]["state"] == "failed", 30), docs
        sub.undeclare()
        assert not sub._thread.is_alive()
    states = [d["state"] for d, _ in docs]
    first = states.count("queued")  # the copies published until one came through
    assert states[:first] == ["queued"] * first
    assert [d for d, _ in docs[first:]] == [
        *({"id": RID, "state": "running", "iteration": k} for k in range(3)),
        {"id": RID, "state": "failed", "code": "cancelled"}]
    assert {name for _, name in docs} == {"flexinv-progress"}  # never a Zenoh thread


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

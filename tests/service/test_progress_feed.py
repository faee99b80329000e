"""``ZenohClient.follow``: the progress documents of one task from a Zenoh channel
(``client/remote.py``, ``ProgressFeed``), with real sessions on loopback: a publisher in
place of the replica, the client connected to it."""

from __future__ import annotations

import json
import time

import zenoh
from service_helpers import free_port

from flexinv.client.remote import ZenohClient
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

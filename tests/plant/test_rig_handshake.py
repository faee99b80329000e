"""The rig client's handshakes over real Zenoh sessions, without pauses: a start sent the
moment a session opens loses no measurement (the probe of the measurement subscriber),
directly and through a ``flexinv router``; a route that loses every measurement is
refused before the rig starts, and never keeps ``stop_rig`` from stopping it; a control
command waits for a rig that appears after it was asked."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time

import pytest
from plant_helpers import solved

from flexinv.client.rig_relay import LinkFaults, spawned_relay
from flexinv.client.rig_stream import (
    ZenohRig,
    control,
    end_process,
    free_port,
    open_session,
    spawned_sim,
    stop_rig,
)
from flexinv.schemas.errors import FlexinvError

#: starts in a row, each from a session opened just before it
STARTS = 20
FLEXINV = [sys.executable, "-m", "flexinv.client.cli"]


@pytest.fixture(scope="module")
def start_pose():
    return solved("exact").result.q[0]


@contextlib.contextmanager
def _router():
    """``flexinv router`` on a free loopback port; its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([*FLEXINV, "router", "--listen", endpoint],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield endpoint
    finally:
        end_process(proc, 5.0)


@contextlib.contextmanager
def _rig(topology: str, name: str):
    """A lockstep ``flexinv sim``: (the endpoints a client connects to, its Zenoh mode)."""
    if topology == "peer":
        with spawned_sim(name, "lockstep", effects={"v_max": 60.0}) as ep:
            yield (ep,), None
    else:
        with _router() as router, spawned_sim(name, "lockstep", effects={"v_max": 60.0},
                                              routers=(router,)):
            yield (router,), "client"


def _until_at_rest(session, rig: str) -> dict:
    t_end = time.monotonic() + 60.0
    while True:
        st = control(session, rig, {"cmd": "status"}, 10.0)
        if st["state"] not in ("running", "hold"):
            return st
        assert time.monotonic() < t_end, st


@pytest.mark.parametrize("topology", ["peer", "router"])
def test_a_start_from_a_fresh_session_loses_no_measurement(topology, robot, start_pose):
    """``STARTS`` runs, each started by ``ZenohRig.start`` right after its session opened
    (``flexinv rig`` does the same): the first measurement the client receives is always
    sample 0, and the probe's empty messages never reach the loop."""
    rig = f"t_hs_{topology}"
    with _rig(topology, rig) as (connect, mode):
        firsts = []
        for _ in range(STARTS):
            with open_session(connect, mode, 10.0) as s, ZenohRig(s, rig) as proxy:
                proxy.reset(start_pose, robot)
                proxy.start(8, 5.0)
                ms = proxy.receive(10.0)
                assert ms, "no measurement within 10 s of the start"
                firsts.append(ms[0].k)
                proxy.stop()
                _until_at_rest(s, rig)
        assert firsts == [0] * STARTS


def test_a_route_that_loses_every_measurement_is_refused_before_the_start(robot, start_pose):
    """Behind a relay that drops every message (its control forwarding is intact): the
    probe's message never comes, so ``start`` fails with ``timeout`` naming the rig, and
    the rig was never started; ``stop_rig`` through the same relay still stops a run."""
    rig = "t_hs_lossy"
    with spawned_sim(rig, "lockstep", effects={"v_max": 60.0}) as ep, \
            spawned_relay(rig, ep, LinkFaults(drop=1.0)) as relay_ep:
        with open_session((relay_ep,)) as s, ZenohRig(s, rig, timeout=1.0) as proxy:
            proxy.reset(start_pose, robot)
            with pytest.raises(FlexinvError) as err:
                proxy.start(8, 5.0)
            assert err.value.code == "timeout" and repr(rig) in err.value.message
            assert control(s, rig, {"cmd": "status"})["state"] == "ready"
        # a run started directly (lockstep: it waits for setpoints at sample 0) ...
        with open_session((ep,)) as direct, ZenohRig(direct, rig) as runner:
            runner.start(8, 30.0)
            assert control(direct, rig, {"cmd": "status"})["state"] == "running"
            # ... is stopped through the relay, whose measurements never come
            doc = stop_rig(rig, connect=(relay_ep,), observe=0.0, timeout=5.0)
        assert doc["stopped"] and doc["stop"] is None
        assert doc["rig_state"] == "done" and doc["rig_reason"] == "stop requested"


def test_control_waits_for_a_rig_that_appears_after_it_was_asked():
    """A status asked through a router before the rig node exists: the command's first
    attempt finds no queryable, and it is answered once the node has come up (the rig's
    queryable matching), within its timeout."""
    rig = "t_hs_late"
    with _router() as router, open_session((router,), "client", 10.0) as s:
        out: dict = {}

        def ask() -> None:
            try:
                out["status"] = control(s, rig, {"cmd": "status"}, timeout=120.0)
            except FlexinvError as exc:
                out["error"] = exc

        asker = threading.Thread(target=ask)
        asker.start()
        try:
            with pytest.raises(FlexinvError) as err:  # nobody answers yet
                control(s, rig, {"cmd": "status"}, timeout=0.3)
            assert err.value.code == "timeout" and "did not answer 'status'" in \
                err.value.message
            assert asker.is_alive()
            with spawned_sim(rig, "lockstep", routers=(router,)):
                asker.join(120.0)
        finally:
            asker.join(130.0)
        assert "error" not in out, out.get("error")
        assert out["status"]["state"] == "ready" and "clock_ns" in out["status"]

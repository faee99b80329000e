"""``flexinv router`` and client mode on loopback: the refusal of an open endpoint, the
configuration files in router mode, and failover from one router to the other."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_helpers import REQUEST_TIMEOUT, cart_rigid, free_port

from flexinv.client.commands.router import router_config
from flexinv.client.remote import ServiceUnavailable, ZenohClient
from flexinv.service.app import Service
from flexinv.service.config import ServiceConfig
from flexinv.solvers.tasks import solve_task

ROOT = Path(__file__).resolve().parents[2]
FLEXINV = [sys.executable, "-m", "flexinv.client.cli"]


def test_an_open_router_endpoint_needs_authentication():
    res = subprocess.run([*FLEXINV, "router", "--listen", f"tcp/0.0.0.0:{free_port()}"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "router configuration: Zenoh on tcp/0.0.0.0:" in res.stderr
    assert "--zenoh-insecure" in res.stderr


def test_a_configuration_file_is_run_in_router_mode():
    conf = router_config(str(ROOT / "config" / "zenoh-acl.json5"), ("tcp/127.0.0.1:7449",))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("access_control/enabled")) is True
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7449"]
    plain = router_config(None, None)
    assert json.loads(plain.get_json("mode")) == "router"
    assert json.loads(plain.get_json("scouting/multicast/enabled")) is False
    assert json.loads(plain.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def _router(port: int, *connect: int) -> subprocess.Popen:
    args = [*FLEXINV, "router", "--listen", f"tcp/127.0.0.1:{port}"]
    for c in connect:
        args += ["--connect", f"tcp/127.0.0.1:{c}"]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _stop(proc: subprocess.Popen) -> None:
    proc.kill()
    proc.wait(30)


@pytest.fixture()
def routers():
    first, second = free_port(), free_port()
    procs = [_router(first)]
    time.sleep(0.5)
    procs.append(_router(second, first))
    try:
        yield procs, (f"tcp/127.0.0.1:{first}", f"tcp/127.0.0.1:{second}")
    finally:
        for proc in procs:
            _stop(proc)


def test_a_replica_and_a_client_fail_over_to_the_second_router(routers, tmp_path):
    procs, endpoints = routers
    cfg = ServiceConfig(http=None, zenoh_mode="client", zenoh_connect=endpoints, workers=1,
                        warmup=False, replica_id="failover", store=str(tmp_path / "r.db"))
    with Service(cfg) as svc, ZenohClient(endpoints, mode="client",
                                          timeout=REQUEST_TIMEOUT) as zc:
        deadline = time.monotonic() + 30
        while zc.replicas(timeout=2) != ["failover"]:
            assert time.monotonic() < deadline, "the replica is not seen through a router"
            time.sleep(0.2)
        first = cart_rigid(0.041)
        assert json.loads(zc.submit(first))["id"] == solve_task(first).id
        before = {_router_of(zc.session), _router_of(svc.zenoh.session)}
        assert len(before) == 1  # both on one router: the first endpoint's
        _stop(procs[0])
        task = cart_rigid(0.042)
        deadline = time.monotonic() + 30
        while True:  # within about the lease, both are on the second router
            try:
                data = zc.submit(task, timeout=5)
                break
            except ServiceUnavailable:  # until both have moved
                assert time.monotonic() < deadline, "no failover to the second router"
                time.sleep(0.5)
        assert json.loads(data)["id"] == solve_task(task).id
        assert svc.metrics.cache_misses == 2
        after = {_router_of(zc.session), _router_of(svc.zenoh.session)}
        assert len(after) == 1 and after != before  # both moved to the other router


def _router_of(session) -> str:
    (zid,) = [str(z) for z in session.info.routers_zid()]
    return zid


def test_a_fresh_client_sees_the_replicas_at_its_first_question(routers, tmp_path):
    """Each of several new client sessions finds the replica with its very first
    liveliness question: with Zenoh 1.10 in client mode a query right after a history
    subscriber's declaration was answered from an empty cache (the hosts tests saw no
    replica at all)."""
    _, endpoints = routers
    cfg = ServiceConfig(http=None, zenoh_mode="client", zenoh_connect=endpoints[:1],
                        workers=1, warmup=False, replica_id="fresh",
                        store=str(tmp_path / "r.db"))
    with Service(cfg):
        with ZenohClient(endpoints[:1], mode="client", timeout=REQUEST_TIMEOUT) as zc:
            deadline = time.monotonic() + 30
            while zc.replicas(timeout=2) != ["fresh"]:
                assert time.monotonic() < deadline, "the replica is not seen at all"
                time.sleep(0.2)
        firsts = []
        for _ in range(8):
            with ZenohClient(endpoints[:1], mode="client", timeout=REQUEST_TIMEOUT) as zc:
                firsts.append(zc.replicas(timeout=2))
        assert firsts == [["fresh"]] * 8


# ------------------------------------------------------------------ the rig behind routers
def _rig_cli(res_path: Path, rep_path: Path, rig: str, endpoints, *extra: str):
    cmd = [*FLEXINV, "-q", "rig", str(res_path), "--rig", rig, "--zenoh-mode", "client",
           "--timeout", "30", "--report", str(rep_path), *extra]
    for ep in endpoints:
        cmd += ["--zenoh-connect", ep]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def _result_file(tmp_path: Path) -> Path:
    from plant_helpers import SHORT, solved

    path = tmp_path / "res.json"
    path.write_text(json.dumps(solved("exact", SHORT).document()))
    return path


def test_the_rig_and_its_client_run_behind_the_routers_and_fail_over(routers, tmp_path):
    """``flexinv sim --zenoh-mode client`` and ``flexinv rig --zenoh-mode client`` behind
    two routers: a run completes through the first router; with the first router killed,
    the rig node and a new client meet through the second and the next run completes."""
    from flexinv.client.rig_stream import open_session, spawned_sim

    procs, endpoints = routers
    res = _result_file(tmp_path)
    with spawned_sim("t_router", "lockstep", effects={"v_max": 60.0},
                     routers=endpoints) as first:
        assert first == endpoints[0]
        with open_session(endpoints, "client") as s:
            assert len(list(s.info.routers_zid())) == 1
            assert not list(s.info.peers_zid())  # a client: no direct link to the rig
        reps = []
        for run in range(2):
            cli = _rig_cli(res, tmp_path / f"rep{run}.json", "t_router", endpoints, "--reset")
            assert cli.returncode == 0, cli.stderr[-2000:]
            reps.append(json.loads((tmp_path / f"rep{run}.json").read_text()))
            if run == 0:
                kill_first = procs[0]
                kill_first.kill()
                kill_first.wait(30)
    for rep in reps:
        assert rep["complete"] and rep["underruns"] == 0 and rep["rig_state"] == "done"
        assert rep["e_max"] < 0.5e-3
    # the same rig, the same result and seed: the same run before and after the failover
    assert reps[1]["e_max"] == reps[0]["e_max"]


@pytest.mark.slow
def test_flexinv_rig_sim_in_client_mode_runs_behind_a_router(routers, tmp_path):
    """``flexinv rig --sim lockstep --zenoh-mode client``: the spawned rig and the stream
    meet through the router; without routers client mode is refused by name."""
    _, endpoints = routers
    res = _result_file(tmp_path)
    cli = _rig_cli(res, tmp_path / "rep.json", "t_router_sim", endpoints[1:], "--sim",
                   "lockstep", "--effect", "v_max=60")
    assert cli.returncode == 0, cli.stderr[-2000:]
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["complete"] and rep["e_max"] < 0.5e-3
    bad = _rig_cli(res, tmp_path / "bad.json", "t_router_sim", (), "--sim", "lockstep")
    assert bad.returncode != 0 and "--zenoh-mode client needs the routers" in bad.stderr


# ------------------------------------------------------------ opening a session in client mode
def _client_conf(*endpoints: str):
    from flexinv.zenoh_config import RECONNECT, zenoh_config

    return zenoh_config(connect=endpoints, mode="client", retry=RECONNECT)


def test_a_client_session_waits_for_a_router_that_starts_later():
    """``open_session`` with a wait: the router is not there at the first attempts and
    starts later; the session opens on it."""
    import threading

    from flexinv.schemas.errors import FlexinvError
    from flexinv.zenoh_config import open_session

    port = free_port()
    out: dict = {}

    def opening() -> None:
        try:
            with open_session(_client_conf(f"tcp/127.0.0.1:{port}"), 60.0) as s:
                out["routers"] = len(list(s.info.routers_zid()))
        except FlexinvError as exc:  # reported below
            out["error"] = exc

    opener = threading.Thread(target=opening)
    opener.start()
    time.sleep(0.6)  # several attempts fail first
    assert opener.is_alive() and not out
    proc = _router(port)
    try:
        opener.join(60)
    finally:
        _stop(proc)
    assert out == {"routers": 1}


def test_a_client_session_opens_on_the_second_router_while_the_first_is_down():
    """The first router of ``connect`` is down: the session opens on the second at its
    first attempt (Zenoh's own connect timeout would have waited on the first alone)."""
    from flexinv.zenoh_config import open_session

    live = free_port()
    proc = _router(live)
    try:
        conf = _client_conf(f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{live}")
        with open_session(conf, 30.0) as s:
            assert len(list(s.info.routers_zid())) == 1
    finally:
        _stop(proc)


def test_no_router_within_the_wait_is_unavailable():
    from flexinv.schemas.errors import FlexinvError
    from flexinv.zenoh_config import open_session

    with pytest.raises(FlexinvError) as err:
        open_session(_client_conf(f"tcp/127.0.0.1:{free_port()}"), 0.6, "the test router")
    assert err.value.code == "unavailable"
    assert err.value.message.startswith("cannot reach the test router over Zenoh within 0.6 s")

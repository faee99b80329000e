"""The rig link behind the access rules of ``config/zenoh-acl.json5``, with real processes
on loopback: ``flexinv router --zenoh-config`` (the example as shipped, ports and paths
substituted), the rig node ``flexinv sim`` (user ``rig-node``) behind it in client mode,
and client sessions of the user ``rig`` (the rig-side client: the stream, a replacement,
a stop) and of a foreign user with a valid password (``operator``).

The foreign session tries what an intruder on the rig's network would: put setpoints
(one 5 mm off the path, one flagged LAST), stop the rig, replace the running result
(through the rig and to the streaming client directly), listen to the measurements and
pose as the rig's control. None of it reaches anyone: the run is the run without it,
measurement for measurement. The allowed ones work through the same router."""

from __future__ import annotations

import contextlib
import json
import secrets
import subprocess
import time

import numpy as np
import pytest
import zenoh
from plant_helpers import padded, solved
from service_helpers import flexinv_cmd, free_port
from test_access_control import _credentials, _example
from test_rig_replace import AT, SHORT, _line, _stream_in_thread, _when_streaming

from flexinv.client.rig_replace import replace_stream
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import control, end_process
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.zenoh_config import zenoh_config

SECTION = "Access control"
RIG = "acl_rig"
#: how long a foreign request waits for the answer that must not come [s]
DENY_WAIT = 3.0


def _client_file(tmp, ep: str, user: str, users: dict[str, str]):
    """The example client configuration (``zenoh-usrpwd-client.json5``) for ``user``."""
    return _example("zenoh-usrpwd-client.json5", tmp / f"{user}.json5", {
        "tcp/127.0.0.1:7447": ep, '"rig"': json.dumps(user),
        '"change-me-rig"': json.dumps(users[user])})


@pytest.fixture(scope="module")
def acl_rig(tmp_path_factory):
    """The router with the example's rules, the rig node behind it, and the client
    configurations of the users ``rig`` and ``operator``."""
    tmp = tmp_path_factory.mktemp("rig_acl")
    users = _credentials(tmp / "users.txt")
    ep = f"tcp/127.0.0.1:{free_port()}"
    router_file = _example("zenoh-acl.json5", tmp / "router.json5", {
        "tcp/127.0.0.1:7447": ep,
        "/etc/flexinv/zenoh-users.txt": str(tmp / "users.txt"),
        '"change-me"': json.dumps(secrets.token_urlsafe(16))})
    files = {user: _client_file(tmp, ep, user, users)
             for user in ("rig", "rig-node", "operator")}
    with contextlib.ExitStack() as stack:
        router = subprocess.Popen(flexinv_cmd() + ["-q", "router", "--zenoh-config",
                                                   str(router_file)])
        stack.callback(end_process, router, 10.0)
        node = subprocess.Popen(flexinv_cmd() + [
            "-q", "sim", "--rig", RIG, "--zenoh-config", str(files["rig-node"]),
            "--effect", "v_max=60", "--duration-limit", "900"])
        stack.callback(end_process, node, 10.0)
        rig = _open(files["rig"])
        stack.enter_context(rig)
        t_end = time.monotonic() + 120
        while True:  # until the rig node answers through the router
            try:
                control(rig, RIG, {"cmd": "status"}, 2.0)
                break
            except FlexinvError:
                assert node.poll() is None and router.poll() is None
                assert time.monotonic() < t_end, "the rig node never answered"
        yield {"files": files, "rig": rig}


def _open(path) -> zenoh.Session:
    """A client session of ``path`` (client mode: a refused handshake fails here)."""
    t_end = time.monotonic() + 60
    while True:
        try:
            return zenoh.open(zenoh_config(str(path)))
        except zenoh.ZError:  # the router not up yet
            assert time.monotonic() < t_end
            time.sleep(0.25)


def _replies(session, key: str, payload: bytes) -> list[bytes]:
    return [r.ok.payload.to_bytes() if r.ok is not None else r.err.payload.to_bytes()
            for r in session.get(key, payload=payload, timeout=DENY_WAIT)]


@pytest.fixture(scope="module")
def running():
    st = solved("exact", SHORT)
    return padded(st.result, 1.0), st.model


def test_a_foreign_session_cannot_inject_a_setpoint_a_stop_or_a_replacement(
        acl_rig, running, figures):
    """While the user ``rig`` streams, an ``operator`` session (valid password) puts
    setpoints, asks for a stop and for replacements, listens and serves the control key:
    no request is answered, no setpoint, stop or replacement reaches the rig or the
    stream, nothing is heard; the run ends complete and equals the run without it."""
    r1, model = running
    streaming, other = acl_rig["rig"], _open(acl_rig["files"]["rig"])
    foreign = _open(acl_rig["files"]["operator"])
    heard = {"measurements": 0, "control queries": 0}

    def spoof(query):
        heard["control queries"] += 1
        query.reply(query.key_expr, json.dumps({"state": "ready"}).encode())

    with other, foreign:
        assert list(foreign.info.routers_zid())  # connected and authenticated
        sub = foreign.declare_subscriber(
            f"rig/{RIG}/measurement",
            lambda s: heard.__setitem__("measurements", heard["measurements"] + 1))
        fake = None
        try:
            out: dict = {}
            worker = _stream_in_thread(out, r1, model, streaming, RIG)
            _when_streaming(other, worker, out, RIG)
            act = model.actuated
            jump = S.encode_setpoint(500, r1.q[500, act] + 0.005, r1.qd[500, act],
                                     r1.u[500])
            last = S.encode_setpoint(300, r1.q[300, act], r1.qd[300, act], r1.u[300],
                                     S.SP_LAST)
            for _ in range(5):
                foreign.put(f"rig/{RIG}/setpoint", jump + last)
            answers = {
                "stop": _replies(foreign, f"rig/{RIG}/control",
                                 json.dumps({"cmd": "stop"}).encode()),
                "status": _replies(foreign, f"rig/{RIG}/control",
                                   json.dumps({"cmd": "status"}).encode()),
            }
            back = _line((0.2, -0.35), (0.0, -0.55))
            doc = json.dumps({"cmd": "replace", "at": AT, "result": back.document()})
            for key in ("replace", "stream"):
                answers[key] = _replies(foreign, f"rig/{RIG}/{key}", doc.encode())
            with pytest.raises(FlexinvError) as refused:
                replace_stream(back.document(), RIG, AT, session=foreign, timeout=DENY_WAIT)
            # posing as the rig: the rig-side client still gets the genuine rig's answers
            # only (declared after its own requests, which it would answer itself)
            fake = foreign.declare_queryable(f"rig/{RIG}/control", spoof)
            time.sleep(0.2)
            st = [control(other, RIG, {"cmd": "status"}, 10.0) for _ in range(3)][-1]
            worker.join(timeout=180)
        finally:
            sub.undeclare()
            if fake is not None:
                fake.undeclare()
    assert "error" not in out, out.get("error")
    assert answers == {"stop": [], "status": [], "replace": [], "stream": []}
    assert refused.value.code == "not_found"
    assert st["rig"] == RIG and "clock_ns" in st
    assert heard == {"measurements": 0, "control queries": 0}
    rec = out["rec"]
    rep = report(rec, r1, model)
    assert rep["complete"] and rep["fault"] is None and rec.replaced == []
    assert rec.status["reason"] == "stream complete"
    again: dict = {}
    _stream_in_thread(again, r1, model, streaming, RIG).join(timeout=180)
    assert "error" not in again, again.get("error")
    base = again["rec"]
    # both runs whole, every measurement received, or the comparison below cannot say why
    # they differ (a lost stream, a measurement lost on the link)
    for name, run in (("with the attempts", rec), ("without them", base)):
        assert run.status["reason"] == "stream complete" and run.lost == 0, (
            name, run.status["reason"], run.lost, run.underruns, run.k[:2], run.k.size)
    for key in ("k", "setpoint_k", "encoders", "currents", "r_true", "q_true"):
        assert np.array_equal(getattr(rec, key), getattr(base, key)), key
    figures.record(SECTION, "rig link behind zenoh-acl.json5, foreign user (valid "
                   "password): setpoints, stop, status, replacements answered / taken",
                   "0 / 0", "", target="0 / 0")
    figures.record(SECTION, "rig link behind zenoh-acl.json5, foreign user: measurements "
                   "heard / control queries received by its queryable",
                   f"{heard['measurements']} / {heard['control queries']}", "",
                   target="0 / 0")
    figures.record(SECTION, "rig link behind zenoh-acl.json5, the run with the foreign "
                   "attempts equals the run without them", True, "",
                   target="every measurement equal")


@pytest.mark.slow
def test_the_rig_side_client_streams_replaces_and_stops_through_the_rules(
        acl_rig, running, figures):
    """Through the same router and rules the user ``rig`` streams, replaces the running
    result (a second session, through the rig node) and stops a run with ``flexinv rig
    stop --zenoh-config`` (its own process), after the same command as the foreign user
    was not answered and left the run going."""
    r1, model = running
    streaming = acl_rig["rig"]
    back = _line((0.2, -0.35), (0.0, -0.55))
    with _open(acl_rig["files"]["rig"]) as other:
        out: dict = {}
        worker = _stream_in_thread(out, r1, model, streaming, RIG)
        _when_streaming(other, worker, out, RIG)
        reply = replace_stream(back.document(), RIG, AT, session=other)
        worker.join(timeout=180)
        assert "error" not in out, out.get("error")
        assert reply["accepted"] and reply["id"] == back.id
        rep = report(out["rec"], out["rec"].result, model)
        assert rep["complete"] and rep["n_samples"] == reply["n_samples"]
        long = padded(r1, 60.0)
        stopped: dict = {}
        worker = _stream_in_thread(stopped, long, model, streaming, RIG)
        _when_streaming(other, worker, stopped, RIG)
        cmd = flexinv_cmd() + ["rig", "stop", "--rig", RIG, "--observe", "0.2",
                               "--zenoh-config"]
        foreign = subprocess.run(cmd + [str(acl_rig["files"]["operator"]), "--timeout",
                                        str(DENY_WAIT)], capture_output=True, text=True,
                                 timeout=120)
        going = control(other, RIG, {"cmd": "status"}, 10.0)
        cli = subprocess.run(cmd + [str(acl_rig["files"]["rig"])], capture_output=True,
                             text=True, timeout=120)
        worker.join(timeout=180)
    assert foreign.returncode != 0 and "did not answer" in foreign.stderr, foreign.stderr
    assert going["state"] == "running" and worker is not None
    assert cli.returncode == 0, cli.stderr[-2000:]
    stop = json.loads(cli.stdout)
    assert stop["stopped"] and stop["rig_state"] == "done", stop
    assert "stop requested" in stopped["rec"].status["reason"]
    assert stopped["rec"].k.size < long.t.size
    figures.record(SECTION, "rig link behind zenoh-acl.json5, user rig: stream, replace, "
                   "flexinv rig stop", "complete, accepted, stopped", "",
                   target="complete, accepted, stopped")
    figures.record(SECTION, "rig link behind zenoh-acl.json5, flexinv rig stop as the "
                   "foreign user: exit code, the run", f"{foreign.returncode}, going on",
                   "", target="not 0, the run going on")


def test_the_example_binds_the_rig_keys_to_the_two_rig_users():
    """Every rule of the example on ``rig/**`` is in a policy of the users ``rig`` or
    ``rig-node`` only, and no policy of another subject names one."""
    from test_access_control import CONFIG

    conf = zenoh.Config.from_file(str(CONFIG / "zenoh-acl.json5"))
    acl = json.loads(conf.get_json("access_control"))
    rig_rules = {r["id"] for r in acl["rules"]
                 if any(k.startswith("rig/") for k in r["key_exprs"])}
    users = {s["id"]: set(s["usernames"]) for s in acl["subjects"]}
    assert rig_rules
    for policy in acl["policies"]:
        if set(policy["rules"]) & rig_rules:
            for subject in policy["subjects"]:
                assert users[subject] <= {"rig", "rig-node"}, policy
    assert acl["default_permission"] == "deny"

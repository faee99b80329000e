"""Access control: who may talk to the service, and what it will not execute.

* HTTP listens on loopback by default; off loopback it refuses to start without a bearer
  token (unless told ``--http-insecure``); the token comes from a file or the environment,
  is compared in constant time, and never reaches the logs or the process list.
* The Zenoh examples of ``config/`` (user/password, access control rules, TLS with mutual
  authentication, and TLS + user/password + rules together), each run as shipped (ports and
  file paths substituted) by a real ``flexinv serve --zenoh-config``: the right client gets a
  result, a wrong or unlisted one gets nothing within a timeout, and the service stays up.
* No pickle, no evaluation of user input: a scan of the package sources, and runtime checks
  (a pickle sent as a task over HTTP, over Zenoh and down a worker pipe is never unpickled).

Every refused client waits ``DENY_WAIT`` seconds for the reply that must not come; the
positive control of the same server runs first, so "nothing" means refused, not "not up yet".
"""

from __future__ import annotations

import ast
import base64
import http.client
import importlib.util
import json
import logging
import os
import pickle
import re
import secrets
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh
from service_helpers import (
    CART,
    cart_rigid,
    check_document,
    error_code,
    flexinv_cmd,
    free_port,
    http_request,
    image_command,
    spawned_worker,
    wait_healthy,
    worker_reply,
)

from flexinv.client.cli import build_parser
from flexinv.client.commands.serve import config_from_args
from flexinv.client.remote import ServiceUnavailable, ZenohClient
from flexinv.schemas import json_io
from flexinv.service.app import Service
from flexinv.service.config import ServiceConfig, is_loopback_host
from flexinv.service.http_server import HttpFrontend
from flexinv.solvers.tasks import prepare

SECTION = "Access control"
ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config"
#: bound of every expected answer (a loaded machine may be slow) [s]
ANSWER_TIMEOUT = 120.0
#: bound of a service's start (workers spawned, transports up) [s]
START_TIMEOUT = 180.0
KEY = f"flexinv/inversion/{CART}"
#: the scale of the run (tests/reliability/conftest.py reads the same variable)
SCALE = os.environ.get("FLEXINV_RELIABILITY_SCALE", "ci")
#: how long a refused client waits for a reply that must not come [s]
DENY_WAIT = 3.0 if SCALE == "ci" else 6.0
#: wrong credentials tried in a row (HTTP tokens, Zenoh passwords), all to be refused
ATTEMPTS = 20 if SCALE == "ci" else 500

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- helpers

def _example(name: str, out: Path, subs: dict[str, str]) -> Path:
    """Copy ``config/<name>`` to ``out`` with each ``old -> new`` substituted; every ``old``
    must occur in the example (so the example as shipped is what is tested)."""
    text = (CONFIG / name).read_text(encoding="utf-8")
    for old, new in subs.items():
        assert old in text, f"{name} no longer contains {old!r}"
        text = text.replace(old, new)
    out.write_text(text, encoding="utf-8")
    zenoh.Config.from_file(str(out))  # still a valid configuration
    return out


def _credentials(path: Path) -> dict[str, str]:
    """The example credentials file with fresh random passwords (same users, same format)."""
    users = {}
    for line in (CONFIG / "zenoh-users.example.txt").read_text().splitlines():
        user, sep, _ = line.partition(":")
        assert sep and user, f"zenoh-users.example.txt: {line!r} is not user:password"
        users[user] = secrets.token_urlsafe(16)
    path.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    path.chmod(0o600)
    return users


class Serve:
    """``flexinv serve --zenoh-config FILE`` in a subprocess, listening where FILE says."""

    def __init__(self, tmp: Path, name: str, args: list[str], verbosity: str = "-v"):
        self.hport = free_port()
        self.log_path = tmp / f"{name}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 (closed in close())
        self.cmd = flexinv_cmd() + [verbosity, "serve", "--http", f"127.0.0.1:{self.hport}",
                                    "--workers", "1", "--no-warmup", "--no-store",
                                    "--replica-id", name, *args]
        env = {k: v for k, v in os.environ.items() if k != "FLEXINV_HTTP_TOKEN"}
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.DEVNULL, stderr=self._log,
                                     env={**env, "PYTHONUNBUFFERED": "1"})

    def wait_healthy(self) -> None:
        wait_healthy(self.proc, self.hport, timeout=START_TIMEOUT)

    def alive(self) -> bool:
        status, _, _ = http_request(f"http://127.0.0.1:{self.hport}/healthz", timeout=30.0)
        return self.proc.poll() is None and status == 200

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()


def _open(conf: zenoh.Config) -> zenoh.Session | None:
    """A session, or None when Zenoh cannot connect (handshake refused, no route); any
    other failure (a broken configuration) is an error, so a refusal is never vacuous."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        assert "Unable to connect" in str(exc), exc
        log.info("session refused: %s", exc)
        return None


def _replies(session: zenoh.Session, key: str, payload: bytes | None,
             timeout: float) -> list[tuple[bool, bytes]]:
    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    out = []
    for r in session.get(key, **kwargs):
        if r.ok is not None:
            out.append((True, r.ok.payload.to_bytes()))
        else:
            out.append((False, r.err.payload.to_bytes()))
    return out


def _results(replies: list[tuple[bool, bytes]]) -> list[dict]:
    """The replies that are result documents (each must be a valid one)."""
    return [check_document(ok, data) for ok, data in replies if ok]


def _expected_id(task: dict) -> str:
    return prepare(task)[1]


def _check_result(replies: list[tuple[bool, bytes]], task: dict) -> None:
    assert len(replies) == 1, f"{len(replies)} replies"
    ok, data = replies[0]
    assert ok, data[:300]
    doc = check_document(ok, data)
    assert doc["id"] == _expected_id(task) and doc["method"] == task["method"]


def _wait_result(conf_file: Path | zenoh.Config, key: str, task: dict,
                 timeout: float = START_TIMEOUT) -> float:
    """Poll (bounded) until a client opened from ``conf_file`` gets the task's result over
    ``key``: the positive control, and the proof that the replica's Zenoh side is up.
    Returns the seconds it took."""
    t0 = time.monotonic()
    deadline = t0 + timeout
    last: object = None
    while time.monotonic() < deadline:
        conf = (zenoh.Config.from_file(str(conf_file)) if isinstance(conf_file, Path)
                else conf_file)
        session = _open(conf)
        if session is not None:
            with session:
                replies = _replies(session, key, json_io.dumps(task), ANSWER_TIMEOUT)
            if replies:
                _check_result(replies, task)
                return time.monotonic() - t0
            last = "no reply"
        else:
            last = "session refused"
        time.sleep(0.5)
    raise AssertionError(f"no result on {key} within {timeout} s ({last})")


def _denied(conf: zenoh.Config, key: str, payload: bytes | None = None,
            liveliness: bool = False) -> tuple[bool, int]:
    """(session opened, replies received) of a client that must get nothing. It makes a
    single connection attempt: a refused handshake is final, retrying only costs time."""
    conf.insert_json5("connect/timeout_ms", "0")
    session = _open(conf)
    if session is None:
        return False, 0
    with session:
        if liveliness:
            n = len(list(session.liveliness().get(key, timeout=DENY_WAIT)))
        else:
            n = len(_replies(session, key, payload, DENY_WAIT))
    return True, n


def _with(conf_file: Path, **changes: object) -> zenoh.Config:
    """The configuration of ``conf_file`` with JSON values inserted at ``a__b__c`` paths."""
    conf = zenoh.Config.from_file(str(conf_file))
    for path, value in changes.items():
        conf.insert_json5(path.replace("__", "/"), json.dumps(value))
    return conf


def _submit(conf_file: Path, task_path: Path, out: Path) -> subprocess.CompletedProcess:
    """``flexinv submit TASK --zenoh-config FILE`` (the client example, substituted)."""
    return subprocess.run(flexinv_cmd() + ["submit", str(task_path), "--zenoh-config",
                                           str(conf_file), "-o", str(out), "--timeout", "60"],
                          capture_output=True, timeout=ANSWER_TIMEOUT, check=False)


class _Forger:
    """A Zenoh session posing as a replica: a queryable on ``flexinv/inversion/**`` that
    answers every task with a forged result document (``forge(task)``), at once or
    ``delay`` seconds later, and (``token``) a liveliness token ``flexinv/replicas/forger``
    with an info queryable claiming that id. Counts the tasks it receives."""

    def __init__(self, conf: zenoh.Config, forge, token: bool = False):
        self.session = zenoh.open(conf)
        self.forge = forge
        self.delay = 0.0
        self.tasks = 0
        self._lock = threading.Lock()
        self._timers: list[threading.Timer] = []
        self.entities = [self.session.declare_queryable("flexinv/inversion/**", self._on_task)]
        if token:
            self.entities.append(self.session.liveliness().declare_token(
                "flexinv/replicas/forger"))
            self.entities.append(self.session.declare_queryable(
                "flexinv/replicas/forger/info", self._on_info))

    def _on_task(self, query: zenoh.Query) -> None:
        with self._lock:
            self.tasks += 1
        key, body = str(query.key_expr), self.forge(json.loads(query.payload.to_bytes()))

        def reply() -> None:
            try:
                query.reply(key, body)
            finally:
                query.drop()

        if self.delay > 0:  # from a thread of ours: never block a Zenoh callback thread
            timer = threading.Timer(self.delay, reply)
            self._timers.append(timer)
            timer.start()
        else:
            reply()

    def _on_info(self, query: zenoh.Query) -> None:
        query.reply("flexinv/replicas/forger/info", json.dumps({"replica": "forger"}))

    def close(self) -> None:
        for timer in self._timers:
            timer.join(30)
        for entity in reversed(self.entities):
            entity.undeclare()
        self.session.close()

    def __enter__(self) -> _Forger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: the mark of a forged result document (its ``message``)
FORGED = "forged by a client session"


def _forger_of(genuine: bytes):
    """A forger's answer to any task: a genuine result document of another task, given
    the task's id and normalized form (a valid document, which looks right), with its
    signals scaled and its message marked :data:`FORGED`."""
    template = json.loads(genuine)

    def forge(task: dict) -> bytes:
        doc = json.loads(json.dumps(template))
        norm, rid, _ = prepare(task)
        doc.update(id=rid, task=norm, message=FORGED)
        for values in doc.get("signals", {}).values():
            if isinstance(values, list):
                values[:] = [10.0 * v if isinstance(v, float) else v for v in values]
        return json.dumps(doc).encode()

    return forge


def _forged(data: bytes) -> bool:
    return json.loads(data).get("message") == FORGED


def _naive_reply_is_forged(conf: zenoh.Config, key: str, payload: bytes) -> bool:
    """What a client returning the first reply delivered with Zenoh's default
    consolidation (as ``ZenohClient`` did) gets: forged or genuine."""
    with zenoh.open(conf) as s:
        for reply in s.get(key, payload=payload, timeout=ANSWER_TIMEOUT):
            return reply.ok is not None and _forged(reply.ok.payload.to_bytes())
    return False


def _genuine_document(conf_file: Path) -> bytes:
    with zenoh.open(zenoh.Config.from_file(str(conf_file))) as s:
        replies = _replies(s, KEY, json_io.dumps(cart_rigid()), ANSWER_TIMEOUT)
    assert len(replies) == 1 and replies[0][0]
    return replies[0][1]


class _Evil:
    """Unpickling this creates the marker file: the proof that a pickle was evaluated."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


# --------------------------------------------------------------------------- HTTP

def test_http_default_is_loopback(monkeypatch, figures):
    """The documented default and the ``flexinv serve`` default bind 127.0.0.1 only."""
    monkeypatch.delenv("FLEXINV_HTTP_TOKEN", raising=False)
    assert ServiceConfig().http == "127.0.0.1:8080"
    cfg = config_from_args(build_parser().parse_args(["serve"]))
    assert cfg.http == "127.0.0.1:8080" and cfg.http_token is None
    assert not cfg.http_exposed()
    # bind the real HTTP frontend on the default host (a free port instead of 8080)
    host = cfg.http.rpartition(":")[0]
    svc = Service(cfg.replace(zenoh=False, store=None, workers=1, warmup=False))
    front = HttpFrontend(svc, f"{host}:0")
    try:
        bound, port = front.address
        assert bound == "127.0.0.1"
        # the same port on this machine's outward address must be closed
        outward = None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.connect(("192.0.2.1", 9))  # TEST-NET-1: routes only, sends nothing
                outward = s.getsockname()[0]
            except OSError:
                pass
        checked = bool(outward) and not is_loopback_host(outward)
        if checked:
            with pytest.raises(OSError), socket.create_connection((outward, port), timeout=5):
                pass
    finally:
        front.server.server_close()
    figures.record(SECTION, "HTTP default address", cfg.http, target="127.0.0.1 (loopback)")
    figures.record(SECTION, "HTTP default reachable on the host's outward address",
                   False if checked else "not checked (no outward address)", target="False")


@pytest.mark.parametrize("address", ["0.0.0.0:8080", "[::]:8080", "192.168.1.20:8080",
                                     "flexinv.example.org:8080", ":8080x"])
def test_http_off_loopback_needs_a_token(address):
    """A non-loopback address without a token is refused, with a message saying what to do;
    a token or the explicit ``http_allow_unauthenticated`` lets it start."""
    if address.endswith("x"):
        with pytest.raises(ValueError, match="not HOST:PORT"):
            ServiceConfig(http=address)
        return
    with pytest.raises(ValueError, match="needs a bearer token"):
        ServiceConfig(http=address)
    assert ServiceConfig(http=address, http_token="s3cret-Token").http_exposed()
    assert ServiceConfig(http=address, http_allow_unauthenticated=True).http_exposed()


@pytest.mark.parametrize("address", ["127.0.0.1:0", "127.1.2.3:8080", "[::1]:8080",
                                     "localhost:8080", ":8080"])
def test_http_loopback_needs_no_token(address):
    cfg = ServiceConfig(http=address)
    assert cfg.http_token is None and not cfg.http_exposed()


@pytest.mark.parametrize("token", ["", "two words", "tab\there", "new\nline", "caf\u00e9"])
def test_http_token_must_be_a_header_value(token):
    with pytest.raises(ValueError, match="http_token"):
        ServiceConfig(http_token=token)


def test_http_token_sources(tmp_path, monkeypatch):
    """``--http-token-file`` (first line), ``$FLEXINV_HTTP_TOKEN``, ``--http-token``; an
    unreadable or empty file is an error; the token is not in the configuration's repr."""
    parse = build_parser().parse_args
    monkeypatch.delenv("FLEXINV_HTTP_TOKEN", raising=False)
    secret = secrets.token_urlsafe(24)
    tok = tmp_path / "token"
    tok.write_text(f"{secret}\nsecond line ignored\n")
    tok.chmod(0o600)
    cfg = config_from_args(parse(["serve", "--http-token-file", str(tok)]))
    assert cfg.http_token == secret and secret not in repr(cfg)
    monkeypatch.setenv("FLEXINV_HTTP_TOKEN", "from-env")
    assert config_from_args(parse(["serve"])).http_token == "from-env"
    # an explicit source wins over the environment
    assert config_from_args(parse(["serve", "--http-token-file", str(tok)])).http_token \
        == secret
    assert config_from_args(parse(["serve", "--http-token", "argv-token"])).http_token \
        == "argv-token"
    monkeypatch.delenv("FLEXINV_HTTP_TOKEN")
    (tmp_path / "empty").write_text("\n")
    for bad in (tmp_path / "empty", tmp_path / "missing"):
        with pytest.raises(ValueError, match="token file"):
            config_from_args(parse(["serve", "--http-token-file", str(bad)]))
    with pytest.raises(SystemExit):  # both at once: argparse refuses
        parse(["serve", "--http-token", "a", "--http-token-file", str(tok)])
    # off loopback: the env token or --http-insecure make it valid, nothing else
    with pytest.raises(ValueError, match="needs a bearer token"):
        config_from_args(parse(["serve", "--http", "0.0.0.0:8080"]))
    assert config_from_args(parse(["serve", "--http", "0.0.0.0:8080",
                                   "--http-insecure"])).http_allow_unauthenticated
    monkeypatch.setenv("FLEXINV_HTTP_TOKEN", secret)
    assert config_from_args(parse(["serve", "--http", "0.0.0.0:8080"])).http_token == secret


def test_serve_refuses_open_http_without_token(tmp_path, figures):
    """``flexinv serve --http 0.0.0.0:PORT`` without a token exits 2 before listening."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k != "FLEXINV_HTTP_TOKEN"}
    proc = subprocess.run(flexinv_cmd() + ["serve", "--http", f"0.0.0.0:{port}", "--no-zenoh",
                                           "--no-store", "--workers", "1", "--no-warmup"],
                          capture_output=True, timeout=ANSWER_TIMEOUT, env=env, check=False)
    assert proc.returncode == 2, proc.stderr.decode()[-2000:]
    assert b"needs a bearer token" in proc.stderr and b"--http-insecure" in proc.stderr
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=5):
        pass
    figures.record(SECTION, "serve on 0.0.0.0 without a token: exit code", proc.returncode,
                   target="2 (refused)")


def test_serve_refuses_open_zenoh_without_authentication(tmp_path, figures):
    """``flexinv serve --zenoh-listen`` on a non-loopback endpoint without authentication
    exits 2 with a one-line message naming the endpoint, before listening (an address of
    TEST-NET-1, which no interface has: an attempt to listen there fails otherwise)."""
    endpoint = f"tcp/192.0.2.1:{free_port()}"
    proc = subprocess.run(flexinv_cmd() + ["serve", "--zenoh-listen", endpoint, "--no-http",
                                           "--no-store", "--workers", "1", "--no-warmup"],
                          capture_output=True, timeout=ANSWER_TIMEOUT, check=False)
    lines = proc.stderr.decode().strip().splitlines()
    assert proc.returncode == 2, proc.stderr.decode()[-2000:]
    assert len(lines) == 1 and endpoint in lines[0] and "--zenoh-insecure" in lines[0]
    figures.record(SECTION, "serve with Zenoh on a non-loopback endpoint, no authentication: "
                            "exit code", proc.returncode, target="2 (refused)")


@pytest.mark.parametrize(("argv", "exposed"), [
    ([], []),
    (["--zenoh-listen", "tcp/0.0.0.0:7447"], ["tcp/0.0.0.0:7447"]),
    (["--zenoh-listen", "tcp/[::]:7447", "--zenoh-listen", "tcp/127.0.0.1:7448"],
     ["tcp/[::]:7447"]),
    (["--zenoh-listen", "tcp/flexinv.example.org:7447"], ["tcp/flexinv.example.org:7447"]),
    (["--zenoh-listen", "tcp/localhost:7447", "--zenoh-listen", "tcp/[::1]:7448"], []),
    (["--zenoh-listen", "unixsock-stream//tmp/flexinv.sock"], []),
    (["--zenoh-config", "zenoh-peer.json5", "--zenoh-listen", "tcp/0.0.0.0:7447"],
     ["tcp/0.0.0.0:7447"]),
    (["--zenoh-config", "zenoh-usrpwd.json5", "--zenoh-listen", "tcp/0.0.0.0:7447"], []),
    (["--zenoh-config", "zenoh-tls.json5"], []),
    (["--zenoh-config", "zenoh-tls.json5", "--zenoh-listen", "tcp/0.0.0.0:7448"],
     ["tcp/0.0.0.0:7448"]),
    (["--zenoh-config", "zenoh-client.json5"], []),
    (["--no-zenoh", "--zenoh-listen", "tcp/0.0.0.0:7447"], []),
])
def test_zenoh_exposure(argv, exposed, monkeypatch):
    """Which listening endpoints count as reachable without authentication: non-loopback
    ones, unless user/password (every endpoint) or mutual TLS (``tls/`` ones) is required;
    ``--zenoh-insecure`` is the one way to start anyway."""
    from flexinv.client.commands.serve import unauthenticated_zenoh_endpoints

    monkeypatch.delenv("FLEXINV_HTTP_TOKEN", raising=False)
    argv = [str(CONFIG / a) if a.endswith(".json5") else a for a in argv]
    args = build_parser().parse_args(["serve", *argv])
    assert unauthenticated_zenoh_endpoints(config_from_args(args)) == exposed
    assert not args.zenoh_insecure
    assert build_parser().parse_args(["serve", "--zenoh-insecure"]).zenoh_insecure


def test_dockerfile_default_passes_the_zenoh_refusal(monkeypatch):
    """The image's default command (role ``replica``) listens on 0.0.0.0 and says so
    (``--zenoh-insecure``): ``flexinv serve`` would refuse it otherwise; so does the
    ``router`` role."""
    from flexinv.client.commands.router import router_config
    from flexinv.client.commands.serve import (
        unauthenticated_endpoints,
        unauthenticated_zenoh_endpoints,
    )

    text = re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text())
    cmd = json.loads(next(line for line in text.splitlines() if line.startswith("CMD "))[4:])
    assert cmd == ["replica"]
    monkeypatch.setenv("FLEXINV_HTTP_TOKEN", secrets.token_urlsafe(32))
    serve = image_command("replica")
    assert serve[0] == "serve"
    args = build_parser().parse_args(serve)
    assert unauthenticated_zenoh_endpoints(config_from_args(args)) == ["tcp/0.0.0.0:7447"]
    assert args.zenoh_insecure
    router = build_parser().parse_args(image_command("router"))
    assert router.command == "router" and router.zenoh_insecure
    assert unauthenticated_endpoints(router_config(None, tuple(router.listen))) == \
        ["tcp/0.0.0.0:7447"]


def test_token_comparison_is_constant_time():
    """The handler compares the presented credentials with ``hmac.compare_digest`` only:
    no ``==``/``!=``/``in`` on the token or the header (which would leak timing)."""
    src = (ROOT / "service" / "http_server.py").read_text()
    fn = next(n for n in ast.walk(ast.parse(src))
              if isinstance(n, ast.FunctionDef) and n.name == "_authorised")
    calls = [ast.unparse(n.func) for n in ast.walk(fn) if isinstance(n, ast.Call)]
    assert "hmac.compare_digest" in calls
    for node in ast.walk(fn):
        if isinstance(node, ast.Compare):
            names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
            secret_side = names & {"token", "given"}
            assert not secret_side or all(isinstance(op, ast.Is | ast.IsNot)
                                          for op in node.ops), ast.unparse(node)


def _raw_get(port: int, path: str, headers: dict[str, bytes]) -> tuple[int, bytes]:
    """A GET with header values as raw bytes (non-ASCII included)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=ANSWER_TIMEOUT)
    try:
        conn.putrequest("GET", path)
        for k, v in headers.items():
            conn.putheader(k, v)
        conn.endheaders()
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


@pytest.fixture(scope="module")
def http_serve(tmp_path_factory):
    """``flexinv serve`` with HTTP only, the token in a private file, debug logging."""
    tmp = tmp_path_factory.mktemp("http-token")
    token = secrets.token_urlsafe(32)
    tok = tmp / "http-token"
    tok.write_text(token + "\n")
    tok.chmod(0o600)
    serve = Serve(tmp, "http-token", ["--no-zenoh", "--http-token-file", str(tok)], "-vv")
    try:
        serve.wait_healthy()
        serve.token = token  # type: ignore[attr-defined]
        yield serve
    finally:
        serve.close()


def test_http_bearer_token(http_serve, figures):
    """Right token: 200 with the right result; wrong, missing or malformed: 401 with an
    ``unauthorized`` error document that echoes nothing; the token is in no log and not
    in the command line."""
    serve, token = http_serve, http_serve.token
    url = f"http://127.0.0.1:{serve.hport}"
    task = cart_rigid(end=0.031)
    status, body, _ = http_request(f"{url}/v1/inversions", "POST", json_io.dumps(task),
                                   token=token)
    assert status == 200, body[:300]
    doc = check_document(True, body)
    assert doc["id"] == _expected_id(task)
    status, body, _ = http_request(f"{url}/v1/inversions/{doc['id']}", token=token)
    assert status == 200 and json.loads(body)["id"] == doc["id"]
    assert http_request(f"{url}/v1/models", token=token)[0] == 200
    assert http_request(f"{url}/metrics", token=token)[0] == 200

    wrong = secrets.token_urlsafe(32)
    basic = base64.b64encode(f"flexinv:{token}".encode()).decode()
    bad_headers: dict[str, bytes | None] = {
        "missing": None,
        "wrong token": f"Bearer {wrong}".encode(),
        "token + 1 char": f"Bearer {token}x".encode(),
        "token - 1 char": f"Bearer {token[:-1]}".encode(),
        "no scheme": token.encode(),
        "Basic scheme": f"Basic {basic}".encode(),
        "other scheme": f"Token {token}".encode(),
        "empty bearer": b"Bearer ",
        "latin-1 bytes": f"Bearer {token}".encode() + b"\xe9\xff",
        "huge": b"Bearer " + b"A" * 6000,
    }
    refused = 0
    for what, value in bad_headers.items():
        for path in ("/v1/models", "/metrics", f"/v1/inversions/{doc['id']}"):
            status, body = _raw_get(serve.hport, path, {} if value is None
                                    else {"Authorization": value})
            assert status == 401, (what, path, status)
            assert error_code(body) == "unauthorized", (what, body[:200])
            assert token.encode() not in body and wrong.encode() not in body
            refused += 1
        status, body, _ = http_request(f"{url}/v1/inversions", "POST", json_io.dumps(task),
                                       token=None, headers={} if value is None else
                                       {"Authorization": value.decode("latin-1")})
        assert status == 401 and error_code(body) == "unauthorized", (what, status)
        refused += 1
    for _ in range(ATTEMPTS):  # guessing: random tokens of the right length
        status, body, _ = http_request(f"{url}/v1/models",
                                       token=secrets.token_urlsafe(32))
        assert status == 401 and error_code(body) == "unauthorized"
        refused += 1
    # health checks (Docker HEALTHCHECK) need no token, and reveal nothing secret
    status, body, _ = http_request(f"{url}/healthz", token=None)
    assert status == 200 and token.encode() not in body
    # the service is still fine, and the token leaked nowhere
    assert serve.alive()
    assert http_request(f"{url}/v1/models", token=token)[0] == 200
    text = serve.log_text()
    assert "GET /v1/models" in text  # -vv logs requests: the check below is not vacuous
    assert token not in text and wrong not in text
    assert token not in " ".join(serve.cmd)
    figures.record(SECTION, "HTTP right bearer token: status", 200, target="200")
    figures.record(SECTION, "HTTP wrong/missing/malformed Authorization: requests refused",
                   f"{refused}/{refused}", unit="requests", target="all 401")
    figures.record(SECTION, "HTTP token found in logs or argv", False, target="False")


def test_http_no_evaluation_of_input(http_serve, tmp_path, figures):
    """A pickle as the body, and Python code in task fields, are refused as invalid tasks;
    nothing is unpickled or evaluated (the marker files stay absent)."""
    url, token = f"http://127.0.0.1:{http_serve.hport}", http_serve.token
    marker = tmp_path / "unpickled"
    code_marker = tmp_path / "evaluated"
    code = f"__import__('pathlib').Path({str(code_marker)!r}).touch() or 1.0"
    bodies = {
        "pickle": pickle.dumps(_Evil(marker)),
        "pickle protocol 0": pickle.dumps(_Evil(marker), protocol=0),
        "code as a parameter": json_io.dumps(cart_rigid(model={"name": CART,
                                                             "parameters": {"m": code}})),
        "code as the method": json_io.dumps(cart_rigid(method=code)),
        "code as the model": json_io.dumps(cart_rigid(model={"name": code})),
        "a model file path": json_io.dumps(cart_rigid(model={"name": str(tmp_path / "m.json")})),
    }
    for what, body in bodies.items():
        status, data, _ = http_request(f"{url}/v1/inversions", "POST", body, token=token)
        assert status == 400, (what, status, data[:200])
        assert error_code(data) == "invalid_task", what
    assert not marker.exists() and not code_marker.exists()
    assert http_serve.alive()
    figures.record(SECTION, "HTTP pickle/code bodies evaluated", 0,
                   unit=f"of {len(bodies)}", target="0")


# --------------------------------------------------------------------------- Zenoh

def _authenticated_service(tmp, name: str, server_example: str):
    """A replica started with ``server_example`` (user/password, ports and paths of this
    test), the client configuration of user ``rig``, and the users' passwords."""
    port = free_port()
    users = _credentials(tmp / "users.txt")
    server = _example(server_example, tmp / "server.json5", {
        "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{port}",
        "/etc/flexinv/zenoh-users.txt": str(tmp / "users.txt"),
        '"change-me"': json.dumps(secrets.token_urlsafe(16))})
    client = _example("zenoh-usrpwd-client.json5", tmp / "client.json5", {
        "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{port}",
        '"change-me-rig"': json.dumps(users["rig"])})
    serve = Serve(tmp, name, ["--zenoh-config", str(server)])
    try:
        serve.wait_healthy()
        _wait_result(client, KEY, cart_rigid())
        yield {"serve": serve, "client": client, "users": users}
    finally:
        serve.close()


@pytest.fixture(scope="module")
def usrpwd(tmp_path_factory):
    """The user/password example: replica and client configurations, and the service."""
    yield from _authenticated_service(tmp_path_factory.mktemp("usrpwd"), "usrpwd",
                                      "zenoh-usrpwd.json5")


def test_zenoh_usrpwd(usrpwd, tmp_path, figures):
    """Right user and password: the result; wrong password, unknown user or no credentials:
    no session (client mode) and no reply (peer mode, which does not fail at open)."""
    client, users = usrpwd["client"], usrpwd["users"]
    task = cart_rigid(end=0.032)
    with zenoh.open(zenoh.Config.from_file(str(client))) as s:
        _check_result(_replies(s, KEY, json_io.dumps(task), ANSWER_TIMEOUT), task)
    payload = json_io.dumps(task)
    cases = {
        "wrong password": {"transport__auth__usrpwd__password": "not-" + users["rig"]},
        "another user's password": {"transport__auth__usrpwd__password": users["viewer"]},
        "unknown user": {"transport__auth__usrpwd__user": "intruder"},
        "no credentials": {"transport__auth__usrpwd": {}},
    }
    for what, changes in cases.items():
        opened, n = _denied(_with(client, **changes), KEY, payload)
        assert not opened and n == 0, what
        if what in ("wrong password", "no credentials"):
            # a peer that does not require its connection opens, and still gets no reply
            opened, n = _denied(_with(client, mode="peer", listen__endpoints=[],
                                      connect__exit_on_failure=False,
                                      **changes), KEY, payload)
            assert opened and n == 0, what
        figures.record(SECTION, f"Zenoh user/password, {what}: replies received", n,
                       target="0")
    guesses = 0
    for _ in range(ATTEMPTS):  # guessing: random passwords for a known user
        opened, n = _denied(_with(client, transport__auth__usrpwd__password=secrets
                                  .token_urlsafe(16)), KEY, None)
        assert not opened and n == 0
        guesses += 1
    figures.record(SECTION, "Zenoh user/password, random password guesses refused",
                   f"{guesses}/{ATTEMPTS}", unit="attempts", target="all")
    # the command line client with the example configuration and a wrong password: exit 4
    # (test_zenoh_tls runs it with the right credentials)
    task_path = tmp_path / "task.json"
    task_path.write_text(json.dumps(task))
    bad_client = tmp_path / "bad-client.json5"
    bad_client.write_text(client.read_text().replace(json.dumps(users["rig"]), '"wrong"'))
    refused = _submit(bad_client, task_path, tmp_path / "refused.json")
    assert refused.returncode == 4 and not (tmp_path / "refused.json").exists()
    assert usrpwd["serve"].alive()
    figures.record(SECTION, "Zenoh user/password, right password: result", True,
                   target="True")
    figures.record(SECTION, "flexinv submit, wrong Zenoh password: exit code",
                   refused.returncode, target="4 (unavailable)")


def test_zenoh_payload_is_never_unpickled(usrpwd, tmp_path, figures):
    """An authenticated client sending a pickle gets an ``invalid_task`` error reply."""
    marker = tmp_path / "unpickled"
    with zenoh.open(zenoh.Config.from_file(str(usrpwd["client"]))) as s:
        for protocol in (0, pickle.HIGHEST_PROTOCOL):
            replies = _replies(s, KEY, pickle.dumps(_Evil(marker), protocol=protocol),
                               ANSWER_TIMEOUT)
            assert len(replies) == 1 and not replies[0][0]
            assert error_code(replies[0][1]) == "invalid_task"
    assert not marker.exists() and usrpwd["serve"].alive()
    figures.record(SECTION, "Zenoh pickle payloads unpickled", 0, target="0")


@pytest.fixture(scope="module")
def acl(tmp_path_factory):
    """The access-control example (user/password plus rules) and its service."""
    yield from _authenticated_service(tmp_path_factory.mktemp("acl"), "acl", "zenoh-acl.json5")


def test_zenoh_acl(acl, figures):
    """The rules of ``zenoh-acl.json5``: "rig" may solve on the shared key and see the
    replicas (liveliness, info), nothing else; "operator" may also use the per-replica keys;
    "viewer", with a valid password but no policy, gets nothing; neither does a wrong
    password."""
    client, users = acl["client"], acl["users"]
    task = cart_rigid(end=0.033)
    payload = json_io.dumps(task)
    replica_key = f"flexinv/replicas/acl/inversion/{CART}"

    def as_user(user: str, password: str | None = None) -> zenoh.Config:
        return _with(client, transport__auth__usrpwd__user=user,
                     transport__auth__usrpwd__password=password or users[user])

    with zenoh.open(as_user("rig")) as s:
        _check_result(_replies(s, KEY, payload, ANSWER_TIMEOUT), task)
    with zenoh.open(as_user("operator")) as s:
        _check_result(_replies(s, replica_key, payload, ANSWER_TIMEOUT), task)
    task_id = _expected_id(task)  # stored: its progress is "done"
    for user in ("operator", "rig"):  # both may cancel and follow: the replica answers
        with zenoh.open(as_user(user)) as s:
            for key in (f"flexinv/cancel/{'0' * 64}", f"flexinv/progress/{task_id}"):
                got = _replies(s, key, None, ANSWER_TIMEOUT)
                assert len(got) == 1, (user, key)
            assert error_code(_replies(s, f"flexinv/cancel/{'0' * 64}", None,
                                       ANSWER_TIMEOUT)[0][1]) == "not_found"
    record = {"learning": "d" * 64, "result": task_id, "iteration": 0, "e_rms": 1e-3,
              "e_max": 2e-3}
    for user in ("operator", "rig"):  # both may store learning records: the replica
        with zenoh.open(as_user(user)) as s:  # answers (it runs without a store: it says so)
            got = _replies(s, f"flexinv/learnings/{'d' * 64}", json_io.dumps(record),
                           ANSWER_TIMEOUT)
            assert len(got) == 1 and error_code(got[0][1]) == "unavailable", user
    for user in ("operator", "rig"):  # both see the replicas: what ZenohClient checks
        with zenoh.open(as_user(user)) as s:
            tokens = [str(r.ok.key_expr) for r in s.liveliness().get(
                "flexinv/replicas/*", timeout=ANSWER_TIMEOUT) if r.ok is not None]
            assert tokens == ["flexinv/replicas/acl"], user
            info = _replies(s, "flexinv/replicas/acl/info", None, ANSWER_TIMEOUT)
            assert len(info) == 1 and json.loads(info[0][1])["replica"] == "acl", user
    cases = {
        "rig on a per-replica key": (as_user("rig"), replica_key, payload, False),
        "viewer (valid password, no policy)": (as_user("viewer"), KEY, payload, False),
        "viewer on liveliness": (as_user("viewer"), "flexinv/replicas/*", None, True),
        "viewer on learning records": (as_user("viewer"), f"flexinv/learnings/{'d' * 64}",
                                       json_io.dumps(record), False),
        "rig with a wrong password": (as_user("rig", "wrong"), KEY, payload, False),
    }
    for what, (conf, key, body, live) in cases.items():
        opened, n = _denied(conf, key, body, liveliness=live)
        assert n == 0, what
        if "wrong password" in what:
            assert not opened
        figures.record(SECTION, f"Zenoh ACL, {what}: replies received", n, target="0")
    assert acl["serve"].alive()
    with zenoh.open(as_user("rig")) as s:  # and still serves the allowed subject
        _check_result(_replies(s, KEY, payload, ANSWER_TIMEOUT), task)
    figures.record(SECTION, "Zenoh ACL, allowed subjects (rig, operator): results", True,
                   target="True")


#: tasks sent past a would-be forger in each test below
FORGERY_TRIALS = 4 if SCALE == "ci" else 20
#: how late a forger answers to come after the genuine reply [s]
FORGER_DELAY = 0.3


def _as_user(client: Path, users: dict[str, str], user: str) -> zenoh.Config:
    return _with(client, transport__auth__usrpwd__user=user,
                 transport__auth__usrpwd__password=users[user])


def _clients_cannot_serve(client: Path, users: dict[str, str], figures, what: str,
                          operator: bool = True) -> None:
    """Sessions of the client users (rig, operator) declare a queryable on the inversion
    keys, a liveliness token and an info queryable, as a forger would: none receives a
    task, nobody sees the token, and every client gets the genuine result only."""
    forgers = []
    try:
        forge = _forger_of(_genuine_document(client))
        for user in ("rig", "operator") if operator else ("rig",):
            forgers.append(_Forger(_as_user(client, users, user), forge, token=True))
        t0 = time.monotonic()
        with ZenohClient(config_file=str(client), timeout=ANSWER_TIMEOUT) as zc, \
                zenoh.open(_as_user(client, users, "rig")) as raw:
            k = 0
            while k < FORGERY_TRIALS or time.monotonic() - t0 < DENY_WAIT:
                task = cart_rigid(end=0.0371 + 0.0002 * k)
                data = zc.submit(task)
                assert not _forged(data) and json.loads(data)["id"] == _expected_id(task)
                _check_result(_replies(raw, KEY, json_io.dumps(task), ANSWER_TIMEOUT), task)
                k += 1
                if k >= FORGERY_TRIALS:  # then a task every 0.2 s until DENY_WAIT is over
                    time.sleep(0.2)
            assert "forger" not in zc.replicas(timeout=DENY_WAIT)
        tasks = sum(f.tasks for f in forgers)
    finally:
        for f in forgers:
            f.close()
    assert tasks == 0
    figures.record(SECTION, f"{what}: tasks received by client sessions declaring a "
                            "queryable", tasks, unit=f"of {k} sent twice", target="0")


def test_zenoh_acl_clients_cannot_serve(acl, figures):
    """With ``zenoh-acl.json5`` as shipped, "rig" and "operator" sessions that declare a
    queryable and a liveliness token, as a forger would, receive no task; ``ZenohClient``
    (as rig, through the same rules) gets the genuine results."""
    _clients_cannot_serve(acl["client"], acl["users"], figures, "Zenoh ACL")


def _misconfigured_acl(port: int, users_file: Path) -> dict:
    """A replica configuration whose access rules deliberately let the user "rig" serve:
    declare queryables and reply on ``flexinv/inversion/**``, and declare liveliness tokens
    on ``flexinv/replicas/*`` (as this file's examples did); it may not reply on
    ``flexinv/replicas/*/info``."""
    solve = ["flexinv/inversion/**"]
    see = ["flexinv/replicas/*", "flexinv/replicas/*/info"]
    rules = [
        {"id": "serve", "messages": ["query", "reply", "declare_queryable",
                                     "liveliness_token", "liveliness_query",
                                     "declare_liveliness_subscriber"],
         "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": ["flexinv/**"]},
        {"id": "forge", "messages": ["query", "reply", "declare_queryable"],
         "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": solve},
        {"id": "tokens", "messages": ["liveliness_token"], "flows": ["ingress", "egress"],
         "permission": "allow", "key_exprs": ["flexinv/replicas/*"]},
        {"id": "see", "messages": ["query", "liveliness_query",
                                   "declare_liveliness_subscriber"],
         "flows": ["ingress"], "permission": "allow", "key_exprs": see},
        {"id": "see-replies", "messages": ["reply", "liveliness_token"], "flows": ["egress"],
         "permission": "allow", "key_exprs": see},
    ]
    return {
        "mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": 2000, "keep_alive": 4}},
                      "auth": {"usrpwd": {"user": "flexinv-replica",
                                          "password": secrets.token_urlsafe(16),
                                          "dictionary_file": str(users_file)}}},
        "access_control": {
            "enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": "replicas", "usernames": ["flexinv-replica"]},
                         {"id": "rig-clients", "usernames": ["rig"]}],
            "policies": [{"rules": ["serve"], "subjects": ["replicas"]},
                         {"rules": ["forge", "tokens", "see", "see-replies"],
                          "subjects": ["rig-clients"]}]}}


def test_zenoh_client_rejects_forged_replies(tmp_path, figures, caplog):
    """Behind access rules that let "rig" serve (a misconfiguration), a rig session holds
    a liveliness token and answers every task with a valid-looking forged result, at once
    (before the genuine replica) or 0.3 s late (after it, which a client of Zenoh's default
    consolidation returns): ``ZenohClient`` discards it either way with a warning and
    returns the genuine replica's result."""
    port = free_port()
    users = _credentials(tmp_path / "users.txt")
    server = tmp_path / "server.json5"
    server.write_text(json.dumps(_misconfigured_acl(port, tmp_path / "users.txt")))
    client = _example("zenoh-usrpwd-client.json5", tmp_path / "client.json5", {
        "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{port}",
        '"change-me-rig"': json.dumps(users["rig"])})
    serve = Serve(tmp_path, "misconfigured", ["--zenoh-config", str(server)])
    naive = {"first": 0, "last": 0}
    accepted = {"first": 0, "last": 0}
    caplog.set_level(logging.WARNING, "flexinv.client.remote")
    try:
        serve.wait_healthy()
        _wait_result(client, KEY, cart_rigid())
        rig = _with(client)
        with _Forger(rig, _forger_of(_genuine_document(client)), token=True) as forger, \
                ZenohClient(config_file=str(client), timeout=ANSWER_TIMEOUT) as zc:
            forger_zid = str(forger.session.zid())
            deadline = time.monotonic() + START_TIMEOUT
            while "forger" not in zc.replicas(timeout=2.0):  # its token is seen: the rule
                assert time.monotonic() < deadline      # lets it through
            for k in range(FORGERY_TRIALS):
                for order, delay in (("first", 0.0), ("last", FORGER_DELAY)):
                    # new tasks each time: the replica solves each (~20 ms); the forger
                    # answers at once, or after the genuine reply
                    forger.delay = delay
                    end = 0.0391 + 0.0008 * k + (0.0004 if delay else 0.0)
                    naive[order] += _naive_reply_is_forged(
                        rig, KEY, json_io.dumps(cart_rigid(end=end)))
                    task = cart_rigid(end=end + 0.0002)
                    before = forger.tasks
                    data = zc.submit(task)
                    assert forger.tasks > before  # the forger did receive the task
                    accepted[order] += _forged(data)
                    assert check_document(True, data)["id"] == _expected_id(task)
        assert serve.alive()
    finally:
        serve.close()
    for order, what in (("first", "at once"), ("last", f"{FORGER_DELAY:g} s late")):
        figures.record(SECTION, f"misconfigured ACL, forger answering {what}: forged "
                                "results returned by a first-reply client", naive[order],
                       unit=f"of {FORGERY_TRIALS}")
        figures.record(SECTION, f"misconfigured ACL, forger answering {what}: forged "
                                "replies accepted by ZenohClient", accepted[order],
                       unit=f"of {FORGERY_TRIALS}", target="0")
    assert naive["last"] == FORGERY_TRIALS  # the forgery works on a naive client
    assert accepted == {"first": 0, "last": 0}
    # forged replies that reached the client before the genuine one were discarded with a
    # warning naming the forger (how many of the "at once" replies came first depends on
    # the machine's load: a replica that answers within the forger's reaction time wins)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING
              and r.getMessage().startswith("discarded a reply on flexinv/inversion/")]
    assert warned and all(forger_zid in w for w in warned)


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True,
                   timeout=60)


def _make_pki(d: Path) -> dict[str, Path]:
    """Two CAs (ours, a rogue one), a server certificate for localhost/127.0.0.1 and a
    client certificate signed by ours, a client certificate signed by the rogue CA."""
    d.mkdir(parents=True, exist_ok=True)

    def key(name: str) -> None:
        _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
                 "-out", f"{name}-key.pem", cwd=d)

    for ca in ("ca", "rogue-ca"):
        key(ca)
        _openssl("req", "-x509", "-new", "-key", f"{ca}-key.pem", "-out", f"{ca}.pem",
                 "-days", "2", "-subj", f"/CN=flexinv test {ca}",
                 "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    for name, ca, eku, san in (("server", "ca", "serverAuth", "DNS:localhost,IP:127.0.0.1"),
                               ("client", "ca", "clientAuth", "DNS:rig"),
                               ("rogue-client", "rogue-ca", "clientAuth", "DNS:rig")):
        key(name)
        _openssl("req", "-new", "-key", f"{name}-key.pem", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)
        (d / f"{name}.ext").write_text(
            "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
            f"extendedKeyUsage={eku}\nsubjectAltName={san}\n")
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey",
                 f"{ca}-key.pem", "-CAcreateserial", "-out", f"{name}-cert.pem", "-days", "2",
                 "-extfile", f"{name}.ext", cwd=d)
    return {p.stem: p for p in d.glob("*.pem")}


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is missing: cannot make the test certificates")
    return _make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def tls(tmp_path_factory, pki):
    tmp = tmp_path_factory.mktemp("tls")
    port = free_port()
    paths = {"/etc/flexinv/tls/ca.pem": str(pki["ca"]),
             "/etc/flexinv/tls/server-key.pem": str(pki["server-key"]),
             "/etc/flexinv/tls/server-cert.pem": str(pki["server-cert"])}
    server = _example("zenoh-tls.json5", tmp / "server.json5",
                      {"tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}", **paths})
    client = _example("zenoh-tls-client.json5", tmp / "client.json5", {
        "tls/flexinv.example.org:7447": f"tls/localhost:{port}",
        "/etc/flexinv/tls/ca.pem": str(pki["ca"]),
        "/etc/flexinv/tls/client-key.pem": str(pki["client-key"]),
        "/etc/flexinv/tls/client-cert.pem": str(pki["client-cert"])})
    serve = Serve(tmp, "tls", ["--zenoh-config", str(server)])
    try:
        serve.wait_healthy()
        _wait_result(client, KEY, cart_rigid())
        yield {"serve": serve, "client": client, "port": port}
    finally:
        serve.close()


def test_zenoh_tls(tls, pki, tmp_path, figures):
    """Mutual TLS with certificates made by the test: the client with a certificate of our
    CA gets its result; without one, with the rogue CA's, trusting only the rogue CA, or
    over plain tcp to the TLS port, it gets nothing."""
    client, port = tls["client"], tls["port"]
    task = cart_rigid(end=0.034)
    payload = json_io.dumps(task)
    with zenoh.open(zenoh.Config.from_file(str(client))) as s:
        _check_result(_replies(s, KEY, payload, ANSWER_TIMEOUT), task)
    plain = _with(client, connect__endpoints=[f"tcp/127.0.0.1:{port}"],
                  transport__link__protocols=["tcp"])
    cases = {
        "no client certificate": _with(client, transport__link__tls__enable_mtls=False,
                                       transport__link__tls__connect_private_key=None,
                                       transport__link__tls__connect_certificate=None),
        "client certificate of another CA": _with(
            client, transport__link__tls__connect_private_key=str(pki["rogue-client-key"]),
            transport__link__tls__connect_certificate=str(pki["rogue-client-cert"])),
        "client trusting another CA": _with(
            client, transport__link__tls__root_ca_certificate=str(pki["rogue-ca"])),
        "plain tcp to the TLS port": plain,
    }
    for what, conf in cases.items():
        opened, n = _denied(conf, KEY, payload)
        assert not opened and n == 0, what
        figures.record(SECTION, f"Zenoh TLS, {what}: replies received", n, target="0")
    task_path = tmp_path / "task.json"
    task_path.write_text(json.dumps(task))
    ok = _submit(client, task_path, tmp_path / "out.json")
    assert ok.returncode == 0, ok.stderr.decode()[-2000:]
    assert json.loads((tmp_path / "out.json").read_text())["id"] == _expected_id(task)
    assert tls["serve"].alive()
    figures.record(SECTION, "Zenoh mutual TLS round trip (test-made certificates)", "ok",
                   target="ok")


def test_zenoh_tls_auth_example(tmp_path, pki, figures):
    """``zenoh-tls-auth.json5`` (TLS, user/password and rules together) as shipped: "rig"
    over TLS gets the result, a wrong password or an unlisted user gets nothing, and a rig
    session declaring a queryable receives no task."""
    port = free_port()
    users = _credentials(tmp_path / "users.txt")
    server = _example("zenoh-tls-auth.json5", tmp_path / "server.json5", {
        "tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}",
        "/etc/flexinv/tls/ca.pem": str(pki["ca"]),
        "/etc/flexinv/tls/server-key.pem": str(pki["server-key"]),
        "/etc/flexinv/tls/server-cert.pem": str(pki["server-cert"]),
        "/etc/flexinv/zenoh-users.txt": str(tmp_path / "users.txt"),
        '"change-me"': json.dumps(secrets.token_urlsafe(16))})
    client = tmp_path / "client.json5"
    client.write_text(json.dumps({
        "mode": "client",
        "connect": {"endpoints": [f"tls/localhost:{port}"], "timeout_ms": 3000,
                    "exit_on_failure": True},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"],
                               "tls": {"root_ca_certificate": str(pki["ca"])}},
                      "auth": {"usrpwd": {"user": "rig", "password": users["rig"]}}}}))
    serve = Serve(tmp_path, "tlsauth", ["--zenoh-config", str(server)])
    try:
        serve.wait_healthy()
        _wait_result(client, KEY, cart_rigid())
        payload = json_io.dumps(cart_rigid(end=0.035))
        for what, changes in {
                "wrong password": {"transport__auth__usrpwd__password": "wrong"},
                "user without a policy": {"transport__auth__usrpwd__user": "viewer",
                                          "transport__auth__usrpwd__password":
                                              users["viewer"]}}.items():
            opened, n = _denied(_with(client, **changes), KEY, payload)
            assert n == 0, what
            figures.record(SECTION, f"Zenoh TLS + user/password + ACL, {what}: replies "
                                    "received", n, target="0")
        _clients_cannot_serve(client, users, figures, "Zenoh TLS + user/password + ACL")
        assert serve.alive()
    finally:
        serve.close()
    figures.record(SECTION, "Zenoh TLS + user/password + ACL, rig: result", True,
                   target="True")


def test_tls_example_has_the_rules_of_the_acl_example():
    """``zenoh-tls-auth.json5`` carries ``zenoh-acl.json5``'s access rules unchanged (the
    replica, client, operator and rig-link roles): the TLS deployment is not a weaker
    copy that lags behind the rules."""
    def rules(name):
        return json.loads(zenoh.Config.from_file(str(CONFIG / name)).get_json(
            "access_control"))

    acl, tls = rules("zenoh-acl.json5"), rules("zenoh-tls-auth.json5")
    assert tls == acl
    assert any(k.startswith("rig/") for r in tls["rules"] for k in r["key_exprs"])


# --------------------------------------------------------------------------- no pickle, no eval

#: modules whose loaders run code from their input
UNSAFE_MODULES = {"pickle", "_pickle", "cPickle", "marshal", "shelve", "dill", "cloudpickle",
                  "jsonpickle", "joblib", "yaml"}
#: builtins that evaluate strings
UNSAFE_BUILTINS = {"eval", "exec", "compile", "__import__"}
#: multiprocessing objects that pickle what they carry
PICKLING_MP = {"Queue", "SimpleQueue", "JoinableQueue", "Manager", "Pool", "Listener",
               "Client"}


def unsafe_constructs(source: str, path: str, workers: bool = False) -> list[str]:
    """Every construct of ``source`` that could unpickle or evaluate its input: imports of
    :data:`UNSAFE_MODULES`, calls of :data:`UNSAFE_BUILTINS`, ``os.system``/``os.popen``,
    ``shell=True``, ``allow_pickle=True``, ``import_module`` of a non-literal; with
    ``workers``, also ``.send``/``.recv`` (pickling) and pickling multiprocessing objects."""
    found = []
    for node in ast.walk(ast.parse(source, path)):
        where = f"{path}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            found += [f"{where} import {a.name}" for a in node.names
                      if a.name.split(".")[0] in UNSAFE_MODULES]
        elif isinstance(node, ast.ImportFrom):
            if (node.module or "").split(".")[0] in UNSAFE_MODULES:
                found.append(f"{where} from {node.module} import")
        elif isinstance(node, ast.Call):
            func = ast.unparse(node.func)
            if isinstance(node.func, ast.Name) and node.func.id in UNSAFE_BUILTINS:
                found.append(f"{where} {func}()")
            if func in ("os.system", "os.popen", "os.execl", "os.spawnl"):
                found.append(f"{where} {func}()")
            if func.endswith("import_module") and not all(
                    isinstance(a, ast.Constant) for a in node.args):
                found.append(f"{where} {func}(non-literal)")
            for kw in node.keywords:
                if kw.arg in ("shell", "allow_pickle") and not (
                        isinstance(kw.value, ast.Constant) and kw.value.value is False):
                    found.append(f"{where} {func}({kw.arg}=...)")
            if workers and isinstance(node.func, ast.Attribute):
                if node.func.attr in ("send", "recv"):
                    found.append(f"{where} {func}() pickles")
                if node.func.attr in PICKLING_MP:
                    found.append(f"{where} {func}() pickles")
    return found


#: reviewed exceptions: (file, construct) -> why it is safe
REVIEWED = {
    ("client/cli.py", "importlib.import_module(non-literal)"):
        "imports flexinv.client.commands.<name> for the names of the constant COMMANDS",
}


def _reviewed(finding: str) -> bool:
    where, _, construct = finding.partition(" ")
    path = where.rsplit(":", 1)[0]
    return any(path.endswith("/" + f) and construct == c for f, c in REVIEWED)


def _package_sources() -> list[Path]:
    files: set[Path] = set()
    for pkg in ("flexinv.solvers", "flexinv.schemas", "flexinv.service", "flexinv.client",
                "flexinv.client.commands", "flexinv.plant_sim"):
        spec = importlib.util.find_spec(pkg)
        assert spec is not None and spec.submodule_search_locations, pkg
        for loc in spec.submodule_search_locations:
            files.update(Path(loc).rglob("*.py"))
    return sorted(files)


def test_unsafe_construct_scanner_finds_each_construct():
    """The scanner below is not vacuous: each forbidden construct is reported."""
    snippets = ["import pickle", "from marshal import loads", "import yaml",
                "eval(x)", "exec(code)", "compile(s, 'f', 'exec')", "__import__(name)",
                "os.system(cmd)", "subprocess.run(cmd, shell=True)",
                "numpy.load(f, allow_pickle=True)", "importlib.import_module(name)"]
    for snippet in snippets:
        assert unsafe_constructs(snippet, "<snippet>"), snippet
    for snippet in ("conn.send(obj)", "x = conn.recv()", "ctx.Queue()"):
        assert unsafe_constructs(snippet, "<snippet>", workers=True), snippet
    for safe in ("re.compile('x')", "json.loads(b)", "subprocess.run(['gcc'], shell=False)",
                 "conn.send_bytes(b)", "importlib.import_module('json')"):
        assert not unsafe_constructs(safe, "<snippet>", workers=True), safe


def test_no_pickle_no_eval_in_the_package(figures):
    """No source file of the installed package unpickles or evaluates anything, and the
    worker pipes of ``service/workers.py`` carry bytes only (``send_bytes``/``recv_bytes``)."""
    files = _package_sources()
    assert len(files) > 30 and any(f.name == "workers.py" for f in files)
    found = []
    for f in files:
        workers = f.name == "workers.py" and f.parent.name == "service"
        found += [x for x in unsafe_constructs(f.read_text(encoding="utf-8"), str(f),
                                               workers=workers) if not _reviewed(x)]
    workers_src = next(f for f in files if f.name == "workers.py"
                       and f.parent.name == "service").read_text()
    assert "send_bytes" in workers_src and "recv_bytes" in workers_src
    assert found == []
    figures.record(SECTION, "package sources scanned for pickle/marshal/eval/exec/shell=True",
                   len(files), unit="files")
    figures.record(SECTION, "unsafe constructs found", len(found), target="0")


def test_worker_pipe_carries_json_bytes_only(tmp_path, figures):
    """A real worker process answers a JSON job with a result, and a pickle (raw, or sent
    with ``Connection.send``) with an error document: it never unpickles its input."""
    marker = tmp_path / "unpickled"
    with spawned_worker() as (proc, parent):
        assert parent.poll(START_TIMEOUT), "worker did not start"
        assert parent.recv_bytes() == b"READY"
        replies = {}
        task = cart_rigid(end=0.036)
        norm, rid, _ = prepare(task)
        parent.send_bytes(json.dumps({"task": norm}).encode())
        replies["json job"] = worker_reply(parent, ANSWER_TIMEOUT)
        parent.send_bytes(pickle.dumps(_Evil(marker)))
        replies["raw pickle"] = worker_reply(parent, ANSWER_TIMEOUT)
        parent.send(_Evil(marker))  # Connection.send pickles: the worker must not unpickle
        replies["Connection.send"] = worker_reply(parent, ANSWER_TIMEOUT)
        assert proc.is_alive()
    assert replies["json job"][:1] == b"R"
    assert check_document(True, replies["json job"][1:])["id"] == rid
    for what in ("raw pickle", "Connection.send"):
        assert replies[what][:1] == b"E", what
        check_document(False, replies[what][1:])
    assert not marker.exists()
    figures.record(SECTION, "worker pipe: pickles unpickled", 0, unit="of 2", target="0")


def test_a_router_applies_the_access_rules_to_replicas_and_clients(tmp_path):
    """The access-control example loaded into ``flexinv router``: the replica (client mode,
    user flexinv-replica) serves through it; a rig solves, an operator addresses the
    replica, a viewer with a valid password sees no replica and gets no answer."""
    port = free_port()
    users = _credentials(tmp_path / "users.txt")
    router_file = _example("zenoh-acl.json5", tmp_path / "router.json5", {
        "/etc/flexinv/zenoh-users.txt": str(tmp_path / "users.txt"),
        '"change-me"': json.dumps(users["flexinv-replica"]),
        "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{port}"})

    def session_file(user: str) -> Path:
        return _example("zenoh-usrpwd-client.json5", tmp_path / f"{user}.json5", {
            "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{port}", 'user: "rig"': f"user: {user!r}",
            '"change-me-rig"': json.dumps(users[user])})

    router = subprocess.Popen(flexinv_cmd() + ["router", "--zenoh-config", str(router_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    serve = None
    try:
        time.sleep(1.0)
        assert router.poll() is None, "the router did not start"
        serve = Serve(tmp_path, "routed", ["--zenoh-config",
                                           str(session_file("flexinv-replica"))])
        serve.wait_healthy()
        _wait_result(session_file("rig"), KEY, cart_rigid())
        task = cart_rigid(end=0.0371)
        with ZenohClient(config_file=str(session_file("rig")), timeout=ANSWER_TIMEOUT) as zc:
            deadline = time.monotonic() + 10
            while zc.replicas() != ["routed"]:
                assert time.monotonic() < deadline, "the rig sees no replica's token"
                time.sleep(0.5)
            assert check_document(True, zc.submit(task))["id"] == _expected_id(task)
        with ZenohClient(config_file=str(session_file("operator")),
                         timeout=ANSWER_TIMEOUT) as zc:
            data = zc.submit(cart_rigid(end=0.0372), replica="routed")
            assert check_document(True, data)["id"] == _expected_id(cart_rigid(end=0.0372))
        with ZenohClient(config_file=str(session_file("viewer")), timeout=DENY_WAIT) as zc:
            assert zc.replicas(timeout=DENY_WAIT) == []
            with pytest.raises(ServiceUnavailable):
                zc.submit(task)
    finally:
        if serve is not None:
            serve.close()
        router.terminate()
        router.wait(30)

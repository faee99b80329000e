"""Hostile input: fuzzed task documents, CSV trajectories, Zenoh payloads and
selectors, raw HTTP requests, slow clients, and every documented request limit.

Each fuzzed family runs against a real in-process service (real workers, store, Zenoh and
HTTP on loopback) and records, in section "Hostile input": cases tried, crashes (a worker
died, the service stopped answering, or an ``internal`` error: target 0), hangs (no reply
nor close within the request's time limit plus a margin: target 0) and replies that are not
a valid result or error document of ``schemas/`` (target 0).

Hypothesis runs derandomized without a database, so CI sees the same cases every run; the
``full`` scale only tries many more of them.
"""

from __future__ import annotations

import contextlib
import copy
import inspect
import json
import logging
import math
import os
import select
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import zenoh
from fuzz_helpers import (
    HANG_MARGIN,
    RawReply,
    Tally,
    document_problem,
    http_reply_problem,
    raw_http,
    zenoh_replies,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from service_helpers import (
    CART,
    ROBOT,
    TOKEN,
    cart_rigid,
    check_document,
    free_port,
    fuzz_base_tasks,
    http_request,
    json_slots,
)
from service_helpers import json_values as service_json_values

from flexinv.client.commands.submit import task_from_csv
from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import ERROR_CODES, FlexinvError
from flexinv.service.app import Service
from flexinv.service.config import MiB, ServiceConfig
from flexinv.solvers.trajectories import samples_from_csv
from flexinv.zenoh_config import zenoh_config

# hostile parameter overrides (1e300) overflow on purpose inside the model's numerics
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

#: "ci" or "full" (tests/reliability/conftest.py)
SCALE = os.environ.get("FLEXINV_RELIABILITY_SCALE", "ci")
#: hypothesis examples per fuzzed family, by scale
EXAMPLES = {"ci": 60, "full": 600}[SCALE]
#: points of the huge samples trajectory and lines of the huge CSV file, by scale
HUGE = {"ci": 100_000, "full": 1_000_000}[SCALE]
#: time limit of one fuzzed request [s] (the tasks themselves are limited to a few seconds)
REQUEST_TIMEOUT = 60.0
#: limits of the fuzzed service
FUZZ_LIMITS = {"max_body_bytes": 1 * MiB, "max_horizon": 30.0, "max_samples": 100_001,
               "task_timeout": 20.0}
#: small limits of the service the limit tests probe just below and just above
SMALL = {"max_body_bytes": 64 * 1024, "max_horizon": 4.0, "max_samples": 4001,
         "task_timeout": 3.0}
#: read timeout of the fuzzed service's HTTP connections [s] (slow clients are cut after it)
READ_TIMEOUT = 3.0

HYPOTHESIS = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                      suppress_health_check=list(HealthCheck), print_blob=True)


# --------------------------------------------------------------------------- services

def _service(tmp_path_factory, name: str, workers: int, **limits) -> Service:
    zport = free_port()
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh_listen=(f"tcp/127.0.0.1:{zport}",),
                        workers=workers, queue_depth=64, warmup=False, http_token=TOKEN,
                        http_read_timeout=READ_TIMEOUT, reply_timeout=REQUEST_TIMEOUT,
                        store=str(tmp_path_factory.mktemp(name) / "results.sqlite3"),
                        replica_id=name, **limits)
    svc = Service(cfg)
    svc.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    return svc


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    with _service(tmp_path_factory, "fuzzed", 2, **FUZZ_LIMITS) as svc:
        yield svc


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    with _service(tmp_path_factory, "limited", 1, **SMALL) as svc:
        yield svc


def _session(svc: Service) -> zenoh.Session:
    return zenoh.open(zenoh_config(connect=(svc.zenoh_endpoint,), exit_on_failure=True))


@pytest.fixture(scope="module")
def zfuzz(fuzzed):
    with _session(fuzzed) as session:
        yield session


@pytest.fixture(scope="module")
def zlimited(limited):
    with _session(limited) as session:
        yield session


class Watch:
    """Crashes of a service during one family (workers that died, a service that no longer
    answers a good task on both transports at the end), and its ``internal`` errors: valid
    error documents, but each one an exception nobody foresaw."""

    def __init__(self, svc: Service, session: zenoh.Session):
        self.svc, self.session = svc, session
        self.crashes0 = svc.pool.crashes
        self.internal: list[str] = []
        self._lock = threading.Lock()

    def seen(self, ok: bool, data: bytes) -> None:
        if not ok and document_problem(False, data) is None:
            err = json.loads(data)["error"]
            if err["code"] == "internal":
                with self._lock:
                    self.internal.append(err["message"][:200])

    def record_internal(self, figures, family: str) -> None:
        """Record the internal errors (not asserted: they are answered with a document and
        the service goes on; each is a solver input check still missing, see the log)."""
        figures.record("Hostile input", f"{family}: replies with code internal",
                       len(self.internal), "replies", "0")
        for message in sorted(set(self.internal))[:10]:
            logging.getLogger(__name__).warning("internal error reply: %s", message)
        if self.internal:
            figures.record("Hostile input", f"{family}: the internal errors",
                           "; ".join(sorted(set(self.internal))[:3]))

    def crashes(self) -> int:
        svc = self.svc
        n = svc.pool.crashes - self.crashes0
        deadline = time.monotonic() + 60.0
        while svc.pool.alive() < svc.config.workers and time.monotonic() < deadline:
            time.sleep(0.2)  # a worker replaced after a timeout takes a moment to start
        n += svc.config.workers - svc.pool.alive()
        body = json_io.dumps(cart_rigid())
        reply = raw_http(svc.http.address, post(body), REQUEST_TIMEOUT)
        n += reply.status != 200
        replies = zenoh_replies(self.session, f"flexinv/inversion/{CART}", body,
                                REQUEST_TIMEOUT)
        n += [ok for _, ok, _ in replies] != [True]
        return n


def post(body: bytes, path: str = "/v1/inversions", token: str | None = TOKEN,
         extra: bytes = b"") -> bytes:
    auth = f"Authorization: Bearer {token}\r\n".encode() if token else b""
    return (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n").encode() + auth + extra + b"\r\n" + body


def http_case(svc: Service, request: bytes, path: str, watch: Watch, head: bool = False,
              timeout: float = REQUEST_TIMEOUT) -> tuple[str | None, int | None]:
    reply = raw_http(svc.http.address, request, timeout + HANG_MARGIN, head=head)
    problem = http_reply_problem(reply, path, head)
    if problem is None and reply.status is not None and not head:
        watch.seen(reply.status == 200, reply.body)
    return problem, reply.status


def zenoh_case(session: zenoh.Session, key: str, payload: bytes | None, watch: Watch,
               expect_reply: bool = True) -> str | None:
    t0 = time.monotonic()
    replies = zenoh_replies(session, key, payload, REQUEST_TIMEOUT)
    if not replies:
        if expect_reply:
            late = time.monotonic() - t0 >= REQUEST_TIMEOUT - 1.0
            return "hang" if late else f"no reply on {key[:80]}"
        return None
    for rkey, ok, data in replies:
        if ok and rkey.endswith("/info"):
            problem = None if isinstance(json.loads(data).get("workers"), int) else "bad info"
        else:
            problem = document_problem(ok, data)
            watch.seen(ok, data)
        if problem is not None:
            return f"{problem}; payload {data[:160]!r}"
    return None


# --------------------------------------------------------------------------- task documents

BASES = (
    *fuzz_base_tasks(),
    {"schema": "flexinv.task/1", "model": {"name": CART}, "method": "rigid",
     "trajectory": {"kind": "samples", "t": [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
                    "r": [[0.0], [0.0], [0.01], [0.02], [0.03], [0.03], [0.03]]},
     "horizon": "auto", "sample_time": 0.002, "options": {"timeout": 5.0}},
)

#: parameter overrides, in and far out of physical range
PARAMETERS = {
    CART: ["m_s", "l", "rhoA", "EI", "m_tip", "zeta", "kF", "x_gauges"],
    ROBOT: ["m_s1", "l1", "lL", "l2", "EI", "m_E", "zeta", "kF1", "x_gauges", "rhoA2"],
}

HOSTILE_NUMBERS = st.sampled_from([
    0, -1, -0.0, 1e9, -1e9, 1e300, -1e300, 1e-12, 5e-324, 1.7976931348623157e308, 2**63,
    10**30, 0.5, 1, 3, 1e-300, 0.7, 0.3])

#: raw JSON text put in place of a value (what a JSON library never writes)
RAW_TOKENS = st.sampled_from([
    "NaN", "Infinity", "-Infinity", "1e400", "-1e400", "9" * 5000, "1" * 400,
    '"\\ud800"', '"\\udfff\\ud800"', '"\\u0000"', '"\\ud83d\\ude00"', "[" * 100 + "]" * 100,
    "[" * 100_000 + "]" * 100_000, '{"a":' * 2000 + "1" + "}" * 2000, "nul", "tru", "01",
    "1.", ".5", "+1", "0x10", '"\\x41"', "'a'", "[1,]", "{,}", '"\u2028"'])

json_values = service_json_values(HOSTILE_NUMBERS)

MARK = "\u0001mark\u0001"
MARK_JSON = json.dumps(MARK)



def _mutate(draw, task: dict) -> str | None:
    """One structure-aware mutation; a raw token to splice in at MARK, or None."""
    choice = draw(st.sampled_from(["value", "delete", "number", "raw", "param", "extra",
                                   "horizon", "sample_time"]))
    if choice == "param":
        model = task.get("model")
        if isinstance(model, dict) and model.get("name") in PARAMETERS:
            names = PARAMETERS[model["name"]] + ["unknown", "m"]
            params = model.setdefault("parameters", {})
            if isinstance(params, dict):
                params[draw(st.sampled_from(names))] = draw(
                    HOSTILE_NUMBERS | st.lists(HOSTILE_NUMBERS, max_size=3) | json_values)
            return None
    if choice == "horizon":
        task["horizon"] = draw(st.sampled_from(
            [[0.0, 1e9], [-1e9, 0.0], [5.0, 1.0], [0.0, 0.0], [-1.0, 1.0], [0.0, 29.99],
             [0.0, 30.01], [-1e308, 1e308], [0.0], [0.0, 1.0, 2.0], "auto", "AUTO", 5.0]))
        return None
    if choice == "sample_time":
        task["sample_time"] = draw(st.sampled_from(
            [1e-12, 5e-324, 0.0, -0.0005, 0.1, 0.1000001, 1e-4, 2.9999e-4, 3e-4, 1e300]))
        task.setdefault("horizon", [0.0, 1.0])
        return None
    slots = json_slots(task)
    if not slots:
        return None
    container, key = draw(st.sampled_from(slots))
    if choice == "delete" and isinstance(container, dict):
        del container[key]
    elif choice == "number":
        container[key] = draw(HOSTILE_NUMBERS)
    elif choice == "raw":
        container[key] = MARK
        return draw(RAW_TOKENS)
    elif choice == "extra" and isinstance(container, dict):
        container[draw(st.text(min_size=1, max_size=8))] = draw(json_values)
    else:
        container[key] = draw(json_values)
    return None


@st.composite
def hostile_tasks(draw) -> bytes:
    """A task document's bytes: mutated valid tasks, arbitrary JSON or arbitrary bytes, with
    text-level damage (BOMs, truncation, duplicate keys, trailing data, bad UTF-8)."""
    kind = draw(st.sampled_from(["mutate"] * 6 + ["json", "bytes"]))
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "json":
        return json_io.dumps(draw(json_values))
    task = copy.deepcopy(draw(st.sampled_from(BASES)))
    raws = [r for r in (_mutate(draw, task) for _ in range(draw(st.integers(1, 3))))
            if r is not None]
    text = json.dumps(task, ensure_ascii=False)
    for raw in raws:
        text = text.replace(MARK_JSON, raw, 1)
    data = text.encode("utf-8", "surrogatepass")
    damage = draw(st.sampled_from(["none"] * 8 + ["bom", "bom2", "truncate", "dup", "trail",
                                                  "badutf8", "utf16", "nul"]))
    if damage == "bom":
        data = b"\xef\xbb\xbf" + data
    elif damage == "bom2":
        data = b"\xef\xbb\xbf\xef\xbb\xbf" + data
    elif damage == "truncate":
        data = data[:draw(st.integers(0, max(0, len(data) - 1)))]
    elif damage == "dup":
        data = data[:1] + b'"method":"rigid",' + data[1:]
    elif damage == "trail":
        data = data + draw(st.sampled_from([b"x", b"{}", b"\x00", b" \n"]))
    elif damage == "badutf8":
        i = draw(st.integers(0, len(data)))
        data = data[:i] + draw(st.sampled_from([b"\xff", b"\xc0\xaf", b"\xed\xa0\x80",
                                                b"\xe2\x82", b"\x80"])) + data[i:]
    elif damage == "utf16":
        data = text.encode("utf-16", "surrogatepass")
    elif damage == "nul":
        data = data.replace(b":", b":\x00", 1)
    return data


#: hand-written hostile tasks every run tries on both transports
def _fixed_tasks() -> list[bytes]:
    good = cart_rigid(options={"timeout": 5.0})
    text = json.dumps(good)
    robot = copy.deepcopy(BASES[3])
    out = [
        b"", b"null", b"[]", b'"task"', b"1", b"{", b"}", b"\xef\xbb\xbf", b"\x00" * 64,
        text.replace('"horizon": "auto"', '"horizon": [0, NaN]').encode(),
        text.replace('"duration": 0.4', '"duration": Infinity').encode(),
        text.replace('"duration": 0.4', '"duration": 1e999').encode(),
        ("{" + '"a":' * 0 + text[1:-1] + ', "method": "exact"}').encode(),  # duplicate key
        b"[" * 100_000 + b"]" * 100_000,
        b'{"a":' * 100_000 + b"1" + b"}" * 100_000,
        ("[" * 63 + "1" + "]" * 63).join(['{"schema":"flexinv.task/1","meta":{"a":', "}}"])
        .encode(),
        json.dumps({**good, "name": "\ud800"}).encode(),
        json.dumps({**good, "meta": {"\udfff": 1}}).encode(),
    ]
    for changes in ({"horizon": [0.0, 1e9]}, {"horizon": [-5.0, -4.0]},
                    {"horizon": [0.0, 1.0], "sample_time": 1e-12},
                    {"sample_time": 1e-12}, {"sample_time": 5e-324, "horizon": [0, 1]},
                    {"horizon": [-1e308, 1e308]}, {"horizon": [0.0, 1e300]}):
        out.append(json_io.dumps(cart_rigid(options={"timeout": 5.0}, **changes)))
    traj = {"kind": "line", "start": [0.0], "end": [0.05], "t_start": 0.2, "duration": 1e9}
    out.append(json_io.dumps(cart_rigid(options={"timeout": 5.0}, trajectory=traj)))
    for params in ({"m_s": -1.0}, {"l": 0.0}, {"EI": 1e300}, {"m_tip": -1e-300},
                   {"x_gauges": [5.0]}, {"zeta": -0.5}, {"kF": 0.0}, {"rhoA": 1e-300}):
        out.append(json_io.dumps(cart_rigid(options={"timeout": 5.0},
                                          model={"name": CART, "parameters": params})))
    for params in ({"lL": 0.7}, {"lL": 0.8}, {"l2": 0.3}, {"l1": -0.3}, {"m_E": 1e300},
                   {"EI": 0.0}, {"x_gauges": [0.1, 0.9]}):
        task = copy.deepcopy(robot)
        task["model"]["parameters"] = params
        out.append(json_io.dumps(task))
    n = HUGE
    samples = {"kind": "samples", "t": [i * 1e-3 for i in range(n)], "r": [[0.0]] * n}
    out.append(json_io.dumps(cart_rigid(trajectory=samples, options={"timeout": 5.0})))
    return out


def test_task_documents_over_http_and_zenoh(fuzzed, zfuzz, figures):
    """Fuzzed task documents on both transports: documents only, no crash, no hang."""
    watch = Watch(fuzzed, zfuzz)
    tally = Tally("task documents (HTTP and Zenoh)")
    key = f"flexinv/inversion/{CART}"

    def one(body: bytes) -> None:
        problem, status = http_case(fuzzed, post(body), "/v1/inversions", watch)
        tally.case(problem, body[:200])
        tally.case(zenoh_case(zfuzz, key, body, watch), body[:200])

    for body in _fixed_tasks():
        one(body)

    @HYPOTHESIS
    @given(body=hostile_tasks())
    def fuzz(body):
        one(body)

    fuzz()
    watch.record_internal(figures, tally.family)
    tally.record(figures, watch.crashes())


def _override(method: str, **params) -> bytes:
    extra = {"w": 0.5} if method == "redefined" else {}
    # a task of method exact may not give options.timeout: the service's limit bounds it
    options = {} if method == "exact" else {"timeout": 5.0}
    return json_io.dumps(cart_rigid(method=method, model={"name": CART, "parameters": params},
                                  options=options, **extra))


def test_override_too_large_to_build_the_model(fuzzed, zfuzz):
    """A beam length of 1e300 (it overflowed while the model was built: an uncaught
    OverflowError in the transport thread) is refused, naming the parameter."""
    ok, data = zenoh_replies(zfuzz, f"flexinv/inversion/{CART}", _override("rigid", l=1e300),
                             REQUEST_TIMEOUT)[0][1:]
    assert not ok and document_problem(False, data) is None
    err = json.loads(data)["error"]
    assert (err["code"], err["path"]) == ("invalid_task", "/model/parameters/l")


@pytest.mark.parametrize("method, params", [
    ("redefined", {"l": 1e9}), ("redefined", {"EI": 5e-324}), ("exact", {"kF": 1e300}),
    ("exact", {"rhoA": 1e-300}), ("exact", {"EI": 1.7976931348623157e308})])
def test_absurd_overrides_are_refused_not_internal(fuzzed, zfuzz, method, params):
    ok, data = zenoh_replies(zfuzz, f"flexinv/inversion/{CART}", _override(method, **params),
                             REQUEST_TIMEOUT)[0][1:]
    assert document_problem(ok, data) is None
    assert not ok, data[:300]
    err = json.loads(data)["error"]
    key = next(iter(params))
    assert (err["code"], err["path"]) == ("invalid_task", f"/model/parameters/{key}"), err


def test_codec_rejects_what_json_accepts():
    """NaN/Infinity literals, duplicate keys, deep nesting, lone surrogates, overflowing
    numbers: each an ``invalid_task`` of the codec, never a parsed document."""
    good = json.dumps(cart_rigid())
    cases = {
        "NaN literal": good.replace("0.4", "NaN"),
        "Infinity literal": good.replace("0.4", "Infinity"),
        "-Infinity literal": good.replace("0.4", "-Infinity"),
        "overflowing float": good.replace("0.4", "1e400"),
        "duplicate key": good[:-1] + ', "method": "exact"}',
        "10^5 nested lists": "[" * 100_000 + "]" * 100_000,
        "lone surrogate": good[:-1] + ', "name": "\\ud800"}',
        "lone surrogate key": good[:-1] + ', "meta": {"\\udc00": 1}}',
        "5000-digit integer": good.replace("0.4", "9" * 5000),
        "two BOMs": "\ufeff\ufeff" + good,
        "trailing data": good + "{}",
    }
    for what, text in cases.items():
        with pytest.raises(FlexinvError) as info:
            json_io.loads(text.encode("utf-8"))
        assert info.value.code == "invalid_task", what
        json_io.dumps(info.value.to_document())  # the error itself is always serialisable
    assert json.loads(cases["NaN literal"])  # what plain json would have let through
    assert json_io.loads(("\ufeff" + good).encode()) == json.loads(good)  # one BOM is fine
    pair = json_io.loads(good[:-1].encode() + b', "name": "\\ud83d\\ude00"}')
    assert pair["name"] == "\U0001f600"  # a surrogate pair is one valid character


def test_error_documents_always_serialise():
    """An error whose details hold NaN (a singular matrix's condition number) or whose path
    holds a lone surrogate still becomes a valid error document (it once killed workers)."""
    exc = FlexinvError("near_singularity", "cond nan", "/trajectory",
                       {"cond": math.nan, "time": math.inf})
    doc = json_io.loads(json_io.dumps_error(exc.to_document()))
    validation.validate(doc, "error")
    assert doc["error"]["details"] == {"cond": None, "time": None}
    exc = FlexinvError("invalid_task", "bad key", "/meta/\ud800")
    doc = json_io.loads(json_io.dumps_error(exc.to_document()))
    validation.validate(doc, "error")
    assert doc["error"]["path"] == "/meta/\\ud800"


# --------------------------------------------------------------------------- CSV files

CELLS = st.sampled_from(["0", "1", "0.5", "-0.1", "1e-3", "nan", "NaN", "inf", "-inf",
                         "1e400", "abc", "", " ", "0x10", "1,5", "#", "\x00", "\ufeff0",
                         "9" * 400, "1e-400", "\u00a01", "١", "1_0"])


@st.composite
def csv_texts(draw) -> str:
    """CSV text near a valid t,x file: good rows with hostile cells, rows and headers."""
    n = draw(st.integers(0, 30))
    rows = [["t", "x"]] if draw(st.booleans()) else []
    t = 0.0
    for _ in range(n):
        t += draw(st.sampled_from([0.05, 0.05, 0.05, 0.0, -0.05, 1e-12]))
        row = [repr(t), repr(draw(st.floats(-0.02, 0.02)))]
        what = draw(st.sampled_from(["ok"] * 6 + ["cell", "extra", "short", "comment",
                                                  "blank", "quoted"]))
        if what == "cell":
            row[draw(st.integers(0, 1))] = draw(CELLS)
        elif what == "extra":
            row.append(draw(CELLS))
        elif what == "short":
            row = row[:1]
        elif what == "comment":
            row = ["# " + draw(st.text(max_size=10))]
        elif what == "blank":
            row = []
        elif what == "quoted":
            row[1] = '"' + row[1] + '\n"'
        rows.append(row)
    sep = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = sep.join(",".join(r) for r in rows)
    if draw(st.booleans()):
        text = "\ufeff" + text
    if draw(st.integers(0, 9)) == 0:
        text += draw(st.text(max_size=20))
    return text


def _csv_tasks(text: str) -> list[tuple[str, dict | None, FlexinvError | None]]:
    """The task each CSV reader makes of ``text`` (or its error): client and library."""
    out = []
    try:
        task = task_from_csv(text, CART, "rigid", None, 0.002, "fuzzed.csv")
        out.append(("flexinv submit CSV", task, None))
    except FlexinvError as exc:
        out.append(("flexinv submit CSV", None, exc))
    try:
        traj = samples_from_csv(text if ("\n" in text or "," in text) else text + "\n", 1)
        out.append(("samples_from_csv", cart_rigid(trajectory=traj, sample_time=0.002), None))
    except FlexinvError as exc:
        out.append(("samples_from_csv", None, exc))
    return out


def test_csv_trajectories(fuzzed, zfuzz, figures, tmp_path):
    """Fuzzed CSV trajectory files through both CSV readers and then the service: a clean
    ``invalid_task`` at the reader, or a task the service answers with a document."""
    watch = Watch(fuzzed, zfuzz)
    tally = Tally("CSV trajectory files")
    key = f"flexinv/inversion/{CART}"

    def one(text: str) -> None:
        for reader, task, exc in _csv_tasks(text):
            if exc is not None:
                problem = None if exc.code == "invalid_task" else f"{reader}: {exc!r}"
                tally.case(problem, text[:200])
                continue
            task["options"] = {"timeout": 5.0}
            try:
                body = json_io.dumps(task)
            except FlexinvError as err:  # NaN from the client's reader: refused before sending
                tally.case(None if err.code == "invalid_task" else repr(err), text[:200])
                continue
            tally.case(zenoh_case(zfuzz, key, body, watch), f"{reader}: {text[:200]}")

    good = "".join(f"{0.1 * i!r},{0.001 * i * i!r}\n" for i in range(8))
    for text in ("t,x\n" + good, "t,x\r" + good.replace("\n", "\r"), "t,x\n0," + "1" * 200_000,
                 "\x00" * 100, "t,x\n" + good + "0.5,0\n", "t,x\n" + good + "0.8,nan\n",
                 "t,x\n" + good.replace("0.1", "1e400"), "t,x,y\n" + good, '"t,x\n' + good):
        one(text)

    @HYPOTHESIS
    @given(text=csv_texts())
    def fuzz(text):
        one(text)

    fuzz()
    # a huge file: read in bounded time, then refused by size by the service
    lines = "\n".join(f"{i * 1e-3!r},{0.01 * math.sin(i * 1e-3)!r}" for i in range(HUGE))
    huge = tmp_path / "huge.csv"
    huge.write_text("t,x\n" + lines + "\n", encoding="utf-8")
    t0 = time.monotonic()
    traj = samples_from_csv(huge, 1)
    read_time = time.monotonic() - t0
    assert len(traj["t"]) == HUGE
    body = json_io.dumps(cart_rigid(trajectory=traj))
    problem = zenoh_case(zfuzz, key, body, watch)
    tally.case(problem, "huge CSV")
    ok, data = zenoh_replies(zfuzz, key, body, REQUEST_TIMEOUT)[0][1:]
    assert not ok and json.loads(data)["error"]["code"] == "too_large"
    figures.record("Hostile input", f"read time of a {HUGE}-line CSV trajectory", read_time,
                   "s")
    watch.record_internal(figures, tally.family)
    tally.record(figures, watch.crashes())


@pytest.mark.parametrize("text, what", [
    ("t,x\n0,0\n0.1,nan\n0.2,0\n0.3,0\n0.4,0\n0.5,0\n", "NaN"),
    ("t,x\n0,0\n0.1,0\n0.1,0\n0.2,0\n0.3,0\n0.4,0\n", "non-monotonic"),
    ("t,x\n0,0\n0.1,zero\n0.2,0\n0.3,0\n0.4,0\n0.5,0\n", "non-numeric"),
    ("\xff\xfe", "not UTF-8"),
    ("t,x\n0," + "1" * 200_000 + "\n", "a field over the csv module's limit"),
])
def test_flexinv_submit_refuses_bad_csv(fuzzed, tmp_path, text, what):
    """``flexinv submit FILE.csv`` against the service: exit code 2 (bad input) with a
    message, no traceback, whatever is wrong with the file."""
    path = tmp_path / "bad.csv"
    path.write_bytes(text.encode("latin-1") if what == "not UTF-8" else text.encode())
    cmd = [sys.executable, "-m", "flexinv.client.cli", "submit", str(path), "--model", CART,
           "--method", "rigid", "--via", "http", "--url", fuzzed.http_url, "--token", TOKEN,
           "--timeout", "60"]
    proc = subprocess.run(cmd, capture_output=True, timeout=180, text=True)
    assert proc.returncode == 2, (what, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert proc.stdout == ""


# --------------------------------------------------------------------------- Zenoh

def _selectors() -> st.SearchStrategy[str]:
    ids = st.sampled_from(["", "0" * 64, "f" * 64, "F" * 64, "0" * 63, "0" * 65, "../x",
                           "%00", "a" * 10_000, "\u00e9" * 64, "1;2", "x&id=y", "*"])
    params = st.sampled_from(["", "?", "?id", "?id=", "?foo=bar", "?id=1&id=2", ";;;",
                              "?id=" + "0" * 64 + "&x=" + "y" * 1000])
    keys = st.sampled_from([
        f"flexinv/inversion/{CART}", f"flexinv/inversion/{ROBOT}", "flexinv/inversion/*",
        "flexinv/**", "flexinv/inversion/nope", "flexinv/replicas/fuzzed/inversion/" + CART,
        "flexinv/replicas/*/info", "flexinv/replicas/**", "**", "flexinv/*/" + CART,
        "flexinv/inversion/" + "x" * 5000, "flexinv/" + "/".join(["a"] * 500),
        "flexinv//inversion", "flexinv/inversion/a*b", "flexinv/inversion/$*", "",
        "flexinv/inversion/\u00e9", "flexinv/inversion/#", "flexinv/inversion/?"])
    return st.one_of(
        st.builds(lambda k, i: f"{k}?id={i}", keys, ids),
        st.builds(lambda k, p: k + p, keys, params),
        st.text(max_size=60))


def _matches(selector: str) -> bool | None:
    """Whether a reply must come (the key meets a queryable); None if zenoh refuses it."""
    key = selector.split("?", 1)[0]
    try:
        ke = zenoh.KeyExpr(key)
    except (zenoh.ZError, ValueError, TypeError):
        return None
    ours = [f"flexinv/inversion/{m}" for m in (CART, ROBOT)]
    ours += [f"flexinv/replicas/fuzzed/inversion/{m}" for m in (CART, ROBOT)]
    ours.append("flexinv/replicas/fuzzed/info")
    return any(ke.intersects(zenoh.KeyExpr(k)) for k in ours)


def test_zenoh_payloads_and_selectors(fuzzed, zfuzz, figures):
    """Raw payload bytes on the inversion keys, and garbage selectors (ids, parameters,
    wildcards, very long keys): every reply a document, a reply whenever a key matches."""
    watch = Watch(fuzzed, zfuzz)
    tally = Tally("Zenoh payloads and selectors")
    refused = [0]

    def one(selector: str, payload: bytes | None) -> None:
        expect = _matches(selector)
        try:
            problem = zenoh_case(zfuzz, selector, payload, watch, expect_reply=bool(expect))
        except (zenoh.ZError, ValueError, TypeError) as exc:
            if expect is None or "?" in selector:
                refused[0] += 1  # the client library refuses the selector: nothing is sent
                problem = None
            else:
                problem = f"client error on a valid key: {exc}"
        tally.case(problem, f"{selector[:100]!r} {payload[:60] if payload else payload!r}")

    for payload in (None, b"", b"\x00", b"\xff" * 1000, b"{}" * 10, b"[" * 100_000,
                    os.urandom(2 * MiB), json_io.dumps(cart_rigid()) + b"\x00"):
        one(f"flexinv/inversion/{CART}", payload)
    one("flexinv/**", json_io.dumps(cart_rigid()))

    @HYPOTHESIS
    @given(selector=_selectors(), payload=st.none() | st.binary(max_size=200)
           | hostile_tasks())
    def fuzz(selector, payload):
        one(selector, payload)

    fuzz()
    figures.record("Hostile input", "Zenoh selectors refused by the client library",
                   refused[0], "cases")
    watch.record_internal(figures, tally.family)
    tally.record(figures, watch.crashes())


# --------------------------------------------------------------------------- HTTP

METHODS = st.sampled_from(["GET", "POST", "HEAD", "PUT", "DELETE", "OPTIONS", "PATCH",
                           "TRACE", "CONNECT", "get", "P\x00ST", "X" * 100, ""])
PATHS = st.sampled_from([
    "/v1/inversions", "/v1/inversions/", "/v1/inversions/" + "0" * 64,
    "/v1/inversions/../../etc/passwd", "/../../../etc/passwd", "/v1/inversions/%2e%2e%2f",
    "/v1/models", "/healthz", "/metrics", "/", "*", "http://evil/v1/models",
    "/v1/inversions?x=1", "/v1/inversions?" + "a=b&" * 500, "/healthz?x=\x00",
    "/v1/inversions/" + "a" * 70_000, "/v1/%ff%fe", "/\u00e9", ""])
VERSIONS = st.sampled_from(["HTTP/1.1", "HTTP/1.0", "HTTP/2.0", "HTTP/9.9", "HTTP/1", "FOO",
                            "", "HTTP/1.1 extra"])


@st.composite
def raw_requests(draw) -> tuple[bytes, str, bool]:
    """(request bytes, path, is HEAD): request lines, headers and bodies of every shape."""
    method, path, version = draw(METHODS), draw(PATHS), draw(VERSIONS)
    line = " ".join(p for p in (method, path, version) if p)
    body = draw(st.sampled_from([b"", json_io.dumps(cart_rigid()), b"{", b"\xff" * 10]) |
                hostile_tasks())
    headers = ["Host: x"]
    if draw(st.integers(0, 3)):
        headers.append(f"Authorization: Bearer {draw(st.sampled_from([TOKEN, 'wrong', '']))}")
    length = draw(st.sampled_from(["exact"] * 4 + ["none", "-1", "0", "+5", "1e3", " 5",
                                                   "99999999999999999999", "more", "less",
                                                   str(2 * MiB), "two"]))
    if length == "exact":
        headers.append(f"Content-Length: {len(body)}")
    elif length == "more":
        headers.append(f"Content-Length: {len(body) + 10}")
    elif length == "less":
        headers.append(f"Content-Length: {max(0, len(body) - 3)}")
    elif length != "none":
        headers.append(f"Content-Length: {length}")
    for _ in range(draw(st.integers(0, 2))):
        headers.append(draw(st.sampled_from([
            "Transfer-Encoding: chunked", "Expect: 100-continue", "Connection: close",
            "Content-Type: text/plain", "X-Big: " + "a" * 70_000, "NoColonHere",
            "Bad\x00Name: 1", "X-Latin: \xe9\xff", " leading-space: 1",
            "Content-Length: 5", "Authorization: Basic Zm9vOmJhcg=="])))
    if draw(st.integers(0, 15)) == 0:
        headers += [f"X-H{i}: {i}" for i in range(150)]
    if "Transfer-Encoding: chunked" in headers and draw(st.booleans()):
        body = f"{len(body):x}\r\n".encode() + body + b"\r\n0\r\n\r\n"
    head = "\r\n".join([line] + headers).encode("latin-1") + b"\r\n\r\n"
    return head + body, path, method == "HEAD"


def test_raw_http_requests(fuzzed, zfuzz, figures):
    """Anything on an HTTP socket: every reply an error or result document with the status
    of its code (or a clean close of a cut request), never a hang, the server stays up."""
    watch = Watch(fuzzed, zfuzz)
    tally = Tally("HTTP requests and headers (raw sockets)")
    statuses: dict[int | None, int] = {}

    def one(request: bytes, path: str, head: bool) -> None:
        problem, status = http_case(fuzzed, request, path, watch, head=head)
        statuses[status] = statuses.get(status, 0) + 1
        tally.case(problem, request[:200])

    good = json_io.dumps(cart_rigid())
    fixed = [
        (b"GARBAGE\r\n\r\n", "", False),
        (b"\r\n\r\n", "", False),
        (b"\x16\x03\x01\x00\xa5\x01\x00\x00\xa1\x03\x03", "", False),  # a TLS hello
        (b"GET / HTTP/1.1\r\n" + b"X: " + b"a" * 100_000 + b"\r\n\r\n", "/", False),
        (b"GET /" + b"a" * 100_000 + b" HTTP/1.1\r\n\r\n", "/", False),
        (b"PUT /v1/inversions HTTP/1.1\r\nHost: x\r\n\r\n", "/v1/inversions", False),
        (b"DELETE /v1/inversions/" + b"0" * 64 + b" HTTP/1.1\r\n\r\n", "/v1/inversions", False),
        (b"GET /v1/inversions/../../etc/passwd HTTP/1.1\r\nAuthorization: Bearer "
         + TOKEN.encode() + b"\r\n\r\n", "/v1/inversions/x", False),
        (post(good, extra=b"Transfer-Encoding: chunked\r\n"), "/v1/inversions", False),
        (post(good).replace(f"Content-Length: {len(good)}".encode(), b"Content-Length: -5"),
         "/v1/inversions", False),
        (post(good).replace(f"Content-Length: {len(good)}".encode(),
                            b"Content-Length: 99999999999999999999999"), "/v1/inversions", False),
        (post(b"x" * (FUZZ_LIMITS["max_body_bytes"] + 1)), "/v1/inversions", False),
        (post(good, token="wrong"), "/v1/inversions", False),
        (post(good, extra=b"Expect: 100-continue\r\n"), "/v1/inversions", False),
    ]
    for request, path, head in fixed:
        one(request, path, head)

    @HYPOTHESIS
    @given(req=raw_requests())
    def fuzz(req):
        one(*req)

    fuzz()
    figures.record("Hostile input", "HTTP fuzzing: replies by status",
                   json.dumps({str(k): v for k, v in sorted(statuses.items(), key=str)}), "")
    watch.record_internal(figures, tally.family)
    tally.record(figures, watch.crashes())


def test_slow_clients_do_not_block_others(fuzzed, zfuzz, figures):
    """Slowloris: clients that trickle 1 byte/s, or stop halfway, do not delay others, and a
    stalled connection is closed after the read timeout."""
    addr = fuzzed.http.address
    stop = threading.Event()
    request = post(json_io.dumps(cart_rigid()))

    def trickle(sock: socket.socket) -> None:
        for b in request:
            if stop.wait(1.0):
                return
            try:
                sock.send(bytes([b]))
            except OSError:
                return

    slow = [socket.create_connection(addr, timeout=10) for _ in range(8)]
    threads = [threading.Thread(target=trickle, args=(s,), daemon=True) for s in slow]
    stalled = socket.create_connection(addr, timeout=READ_TIMEOUT + HANG_MARGIN)
    try:
        for t in threads:
            t.start()
        stalled.sendall(request[:len(request) // 2])
        t_stall = time.monotonic()
        time.sleep(1.5)  # the trickling clients hold their connections open
        worst = 0.0
        for i in range(5):
            reply = raw_http(addr, post(json_io.dumps(cart_rigid(end=0.03 + 0.001 * i))),
                             REQUEST_TIMEOUT)
            assert reply.status == 200, reply
            worst = max(worst, reply.elapsed)
        stalled.settimeout(READ_TIMEOUT + HANG_MARGIN)
        try:
            data = stalled.recv(65536)
        except ConnectionResetError:
            data = b""
        closed_after = time.monotonic() - t_stall
        assert data == b"" or data.startswith(b"HTTP/1.1 "), data[:200]
        assert closed_after < READ_TIMEOUT + HANG_MARGIN
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        for s in slow:
            s.close()
        stalled.close()
    figures.record("Hostile input", "slow clients (1 byte/s) held open during the test",
                   len(slow), "connections")
    figures.record("Hostile input", "worst latency of a normal request beside slow clients",
                   worst, "s")
    figures.record("Hostile input", "a stalled request's connection closed after",
                   closed_after, "s", f"read timeout {READ_TIMEOUT:g} s + margin")


# --------------------------------------------------------------------------- limits

#: a robot task far past the limited service's time limit: a fine collocation grid, about
#: 20 s of solving when warm (adapted, the exact inversion and then the redefined one,
#: since a task of method exact may not give options.timeout)
SLOW_PAST_LIMIT = {"schema": "flexinv.task/1", "model": {"name": ROBOT}, "method": "adapted",
                   "w": 0.5,
                   "trajectory": {"kind": "line", "start": [0.0, -0.55], "end": [0.2, -0.35],
                                  "t_start": 1.0, "duration": 0.5},
                   "horizon": [0.0, SMALL["max_horizon"]], "sample_time": 0.001,
                   "options": {"timeout": 1000.0, "intervals": 100_000, "degree": 9}}


def _limited_task(**changes) -> dict:
    return cart_rigid(options={"timeout": SMALL["task_timeout"]}, **changes)


def _both(svc: Service, session: zenoh.Session, body: bytes) -> list[tuple[int, str | None]]:
    """(HTTP status, error code) of one body on HTTP and on Zenoh (status 200 for a result)."""
    out = []
    reply = raw_http(svc.http.address, post(body), REQUEST_TIMEOUT + HANG_MARGIN)
    assert http_reply_problem(reply, "/v1/inversions") is None, reply
    code = None if reply.status == 200 else json.loads(reply.body)["error"]["code"]
    out.append((reply.status, code))
    replies = zenoh_replies(session, f"flexinv/inversion/{CART}", body, REQUEST_TIMEOUT)
    assert len(replies) == 1
    _, ok, data = replies[0]
    assert document_problem(ok, data) is None
    code = None if ok else json.loads(data)["error"]["code"]
    out.append((200 if ok else ERROR_CODES[code][0], code))
    return out


def _padded(size: int) -> bytes:
    """A valid fast task of exactly ``size`` bytes (padded in its free ``meta`` field)."""
    task = _limited_task(meta={"pad": ""})
    base = len(json_io.dumps(task))
    task["meta"]["pad"] = "p" * (size - base)
    body = json_io.dumps(task)
    assert len(body) == size
    return body


def test_limits_are_documented():
    """Every request limit has its default and unit in the ServiceConfig docstrings."""
    source = inspect.getsource(ServiceConfig)
    defaults = ServiceConfig()
    for name, code in (("max_body_bytes", "too_large"), ("max_horizon", "too_large"),
                       ("max_samples", "too_large"), ("task_timeout", "timeout"),
                       ("http_read_timeout", "")):
        head, _, rest = source.partition(f"    {name}: ")
        assert rest, name
        doc = rest.split('"""')[1]
        assert code in doc and ("[" in doc or name == "max_samples"), (name, doc)
    assert (defaults.max_body_bytes, defaults.max_horizon, defaults.max_samples,
            defaults.task_timeout) == (16 * MiB, 120.0, 240_001, 120.0)


def test_service_limits_are_documented():
    """Every limit of the queue and the transports has its unit in its ServiceConfig
    docstring and names the error code it produces, and that code's meaning names it."""
    source = inspect.getsource(ServiceConfig)
    for name, code in (("queue_depth", "busy"), ("client_queue_depth", "busy"),
                       ("queue_max_bytes", "busy"), ("validate_max_bytes", ""),
                       ("http_request_deadline", "timeout"), ("http_max_connections", "busy"),
                       ("zenoh_query_timeout", ""), ("zenoh_handler_threads", ""),
                       ("zenoh_pending", "busy"), ("task_timeout", "timeout")):
        _, _, rest = source.partition(f"    {name}: ")
        assert rest, name
        doc = rest.split('"""')[1]
        assert "[" in doc and code in doc, (name, doc)
        if code:
            assert name in ERROR_CODES[code][2], name


def test_limit_request_size(limited, zlimited, figures):
    """A body of exactly max_body_bytes is solved; one byte more is too_large (413), on both
    transports."""
    limit = SMALL["max_body_bytes"]
    assert _both(limited, zlimited, _padded(limit)) == [(200, None)] * 2
    assert _both(limited, zlimited, _padded(limit + 1)) == [(413, "too_large")] * 2
    figures.record("Hostile input", "limit: request size (default)",
                   ServiceConfig().max_body_bytes // MiB, "MiB")
    figures.record("Hostile input", "limit: request size, tested at limit and limit + 1 byte",
                   limit, "bytes")


def test_limit_horizon(limited, zlimited, figures):
    """An explicit horizon of exactly max_horizon is solved, a longer one (and an auto
    horizon whose motion alone is longer) is too_large."""
    cap = SMALL["max_horizon"]
    at = json_io.dumps(_limited_task(horizon=[0.0, cap], sample_time=0.002))
    over = json_io.dumps(_limited_task(horizon=[0.0, cap + 1e-3], sample_time=0.002))
    assert _both(limited, zlimited, at) == [(200, None)] * 2
    assert _both(limited, zlimited, over) == [(413, "too_large")] * 2
    long = {"kind": "line", "start": [0.0], "end": [0.05], "t_start": 0.2, "duration": cap}
    assert _both(limited, zlimited, json_io.dumps(_limited_task(trajectory=long))) \
        == [(413, "too_large")] * 2
    figures.record("Hostile input", "limit: horizon (default)", ServiceConfig().max_horizon,
                   "s")
    figures.record("Hostile input", "limit: horizon, tested at limit and limit + 1 ms", cap, "s")


def test_limit_samples(limited, zlimited, figures):
    """horizon / sample_time + 1 = max_samples is solved with that many samples; one sample
    more is too_large, also for tiny sample times and for an auto horizon."""
    cap = SMALL["max_samples"]
    span = 2.0
    at = json_io.dumps(_limited_task(horizon=[0.0, span], sample_time=span / (cap - 1)))
    over = json_io.dumps(_limited_task(horizon=[0.0, span], sample_time=span / cap))
    assert _both(limited, zlimited, at) == [(200, None)] * 2
    reply = raw_http(limited.http.address, post(at), REQUEST_TIMEOUT)
    assert json.loads(reply.body)["signals"]["t"]["shape"][0] == cap
    assert _both(limited, zlimited, over) == [(413, "too_large")] * 2
    for tiny in (1e-12, 5e-324):
        body = json_io.dumps(_limited_task(horizon=[0.0, 1.0], sample_time=tiny))
        assert _both(limited, zlimited, body) == [(413, "too_large")] * 2
    auto = json_io.dumps(_limited_task(sample_time=1e-6))  # auto horizon, about 1 s of motion
    assert _both(limited, zlimited, auto) == [(413, "too_large")] * 2
    figures.record("Hostile input", "limit: output samples (default)",
                   ServiceConfig().max_samples, "samples")
    figures.record("Hostile input", "limit: output samples, tested at limit and limit + 1",
                   cap, "samples")


def test_limit_solver_time(limited, zlimited, figures):
    """A task inside its solver time limit is answered; one past it is timeout (504), the
    worker is replaced, and options.timeout can only lower the service's limit."""
    cap = SMALL["task_timeout"]
    fast = json_io.dumps(_limited_task(end=0.041))
    assert _both(limited, zlimited, fast) == [(200, None)] * 2
    crashes0 = limited.pool.crashes
    slow = SLOW_PAST_LIMIT
    t0 = time.monotonic()
    reply = raw_http(limited.http.address, post(json_io.dumps(slow)),
                     REQUEST_TIMEOUT + HANG_MARGIN)
    took = time.monotonic() - t0
    assert reply.status == 504, reply
    assert json.loads(reply.body)["error"]["code"] == "timeout"
    assert json.loads(reply.body)["error"]["details"]["timeout"] == cap
    assert took >= cap
    lowered = dict(slow, options={"timeout": 0.5, "intervals": 100_000, "degree": 9},
                   sample_time=0.0011)
    reply = raw_http(limited.http.address, post(json_io.dumps(lowered)), REQUEST_TIMEOUT)
    assert reply.status == 504 and json.loads(reply.body)["error"]["details"]["timeout"] == 0.5
    deadline = time.monotonic() + 120
    while limited.pool.alive() < 1 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert limited.pool.alive() == 1 and limited.pool.crashes == crashes0
    assert _both(limited, zlimited, json_io.dumps(_limited_task(end=0.042))) == [(200, None)] * 2
    figures.record("Hostile input", "limit: solver time per task (default)",
                   ServiceConfig().task_timeout, "s")
    figures.record("Hostile input", "limit: solver time, tested below and past it", cap, "s")
    figures.record("Hostile input", "answer time of a task past its solver time limit", took,
                   "s", f">= {cap:g} s")


# --------------------------------------------------------------------------- HTTP framing

#: limits of the service whose connection limits the tests probe
GUARDED = {"http_read_timeout": 2.0, "http_request_deadline": 4.0, "http_max_connections": 6}


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    zport = free_port()
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh_listen=(f"tcp/127.0.0.1:{zport}",),
                        workers=1, warmup=False, http_token=TOKEN, store=None,
                        replica_id="guarded", **GUARDED)
    with Service(cfg) as svc:
        yield svc


@pytest.mark.parametrize("value", [b"\xb2", b"\xb9\xb2", b"\xb3", b"+5", b"-1", b"0x10",
                                   b"1e3", b"5 5"])
def test_content_length_must_be_ascii_digits(fuzzed, value):
    """A Content-Length that ``str.isdigit`` accepts but is no decimal number (the bytes
    0xB2, 0xB9, 0xB3: "²", "¹", "³" once decoded as Latin-1, as header values are), or any
    other non-number, is invalid_task (400), not internal."""
    body = json_io.dumps(cart_rigid())
    request = (b"POST /v1/inversions HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer "
               + TOKEN.encode() + b"\r\nContent-Length: " + value
               + b"\r\n\r\n" + body)
    reply = raw_http(fuzzed.http.address, request, REQUEST_TIMEOUT)
    assert http_reply_problem(reply, "/v1/inversions") is None, reply
    assert reply.status == 400, reply
    assert json.loads(reply.body)["error"]["code"] == "invalid_task"


def _head_of(sock: socket.socket) -> bytes:
    """Read one response head (status line and headers) from ``sock``."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(1)
        if not chunk:
            break
        buf += chunk
    return buf


def _expect_continue(svc: Service, body: bytes, token: str | None = TOKEN,
                     path: str = "/v1/inversions", length: int | None = None
                     ) -> tuple[bytes, RawReply | None]:
    """Send the head of a POST with ``Expect: 100-continue``; if the server answers 100,
    send the body. Returns the first response head and the final reply (None if the
    first head was the final answer, whose body is then read here)."""
    auth = f"Authorization: Bearer {token}\r\n".encode() if token else b""
    head = (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body) if length is None else length}\r\n"
            "Expect: 100-continue\r\n").encode() + auth + b"\r\n"
    with socket.create_connection(svc.http.address, timeout=REQUEST_TIMEOUT) as sock:
        sock.sendall(head)
        first = _head_of(sock)
        if first.startswith(b"HTTP/1.1 100 "):
            sock.sendall(body)
            sock.shutdown(socket.SHUT_WR)
            rest = b""
            while chunk := sock.recv(65536):
                rest += chunk
            return first, fuzz_parse(rest)
        rest = b""
        while chunk := sock.recv(65536):
            rest += chunk
        return first + rest, None


def fuzz_parse(data: bytes) -> RawReply:
    head, _, body = data.partition(b"\r\n\r\n")
    return RawReply(int(head.split()[1]), body=body)


def test_expect_100_continue(fuzzed, caplog):
    """``Expect: 100-continue``: a wrong token, an unknown route or a body over the limit
    get their final answer at once (401, 404, 413) and no 100; an accepted one gets
    ``100 Continue``, then its answer. Nothing is logged as an error."""
    body = json_io.dumps(cart_rigid(end=0.044))
    limit = fuzzed.config.max_body_bytes
    with caplog.at_level(logging.ERROR, logger="flexinv"):
        for kwargs, status, code in (({"token": "wrong"}, 401, "unauthorized"),
                                     ({"token": None}, 401, "unauthorized"),
                                     ({"path": "/v1/nothing"}, 404, "not_found"),
                                     ({"length": limit + 1}, 413, "too_large")):
            first, final = _expect_continue(fuzzed, body, **kwargs)
            assert final is None, (kwargs, first[:200])
            reply = fuzz_parse(first)
            assert reply.status == status, (kwargs, first[:300])
            assert json.loads(reply.body)["error"]["code"] == code
        first, final = _expect_continue(fuzzed, body)
        assert first.startswith(b"HTTP/1.1 100 Continue\r\n"), first[:200]
        assert final is not None and final.status == 200, final
        check_document(True, final.body)
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR] == []


def test_request_deadline_cuts_off_a_trickling_client(guarded, figures):
    """A client that sends one byte a second (inside the read timeout) is cut off at the
    request deadline, answered ``timeout`` (504), long before its request is complete."""
    request = post(json_io.dumps(cart_rigid(end=0.045)))
    sock = socket.create_connection(guarded.http.address, timeout=REQUEST_TIMEOUT)
    sent, t0 = 0, time.monotonic()
    reply = b""
    with sock:
        sock.settimeout(1.0)
        try:
            while sent < len(request):
                sock.send(request[sent:sent + 1])
                sent += 1
                try:
                    chunk = sock.recv(65536)
                except TimeoutError:
                    continue
                reply += chunk
                if not chunk or b"\r\n\r\n" in reply:
                    break
        except OSError:  # cut off (reset) while sending
            pass
        elapsed = time.monotonic() - t0
        with contextlib.suppress(OSError):
            sock.settimeout(5.0)
            while chunk := sock.recv(65536):
                reply += chunk
    assert sent < len(request)  # cut off before the whole request arrived
    if reply:
        parsed = fuzz_parse(reply)
        assert parsed.status == 504, reply[:300]
        assert json.loads(parsed.body)["error"]["code"] == "timeout"
    figures.record("Hostile input", "trickling client (1 byte/s, read timeout "
                   f"{GUARDED['http_read_timeout']:g} s): cut off after", elapsed, "s",
                   f"request deadline {GUARDED['http_request_deadline']:g} s")
    figures.record("Hostile input", "trickling client: bytes sent of its request when cut off",
                   f"{sent} of {len(request)}", "bytes")


#: attempts at the connection past the cap: one counts when the server held every idle
#: connection until the extra one was answered (it cuts an idle one at its read timeout,
#: which a slow host can reach before it accepts the extra one)
CAP_ATTEMPTS = 5


def _untouched(sock: socket.socket) -> bool:
    """Whether the server has neither answered nor closed ``sock`` (nothing to read)."""
    return not select.select([sock], [], [], 0)[0]


def _past_the_cap(server, address, cap: int) -> tuple[RawReply, float, int] | None:
    """``cap`` idle connections, then one more: its reply, how long it took [s] and the
    connections the server counted right after; None when the server answered or closed
    one of the idle ones before the extra one was answered (that attempt did not test the
    cap)."""
    # the cap's places free first: a connection of an earlier test (the trickling client
    # cut off at its deadline) counts until its handler thread has ended, and would leave
    # one idle connection refused and then a free place for the extra one
    deadline = time.monotonic() + 30
    while server.connections:
        assert time.monotonic() < deadline, f"{server.connections} connections left open"
        time.sleep(0.01)
    idle = [socket.create_connection(address, timeout=10) for _ in range(cap)]
    try:
        while server.connections < cap and all(map(_untouched, idle)):
            assert time.monotonic() < deadline, f"{server.connections} of {cap} accepted"
            time.sleep(0.01)
        t0 = time.monotonic()
        reply = raw_http(address, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n",
                         REQUEST_TIMEOUT)
        took = time.monotonic() - t0
        still_open = server.connections
        # the server closes a connection before it stops counting it: one that was not
        # counted when the extra one came is readable here
        held = all(map(_untouched, idle))
    finally:
        for s in idle:
            s.close()
    return (reply, took, still_open) if held else None


def test_connections_past_the_cap_are_refused_quickly(guarded, figures):
    """With ``http_max_connections`` connections open (idle), one more is answered ``busy``
    (503) at once, while those are still open; once they close, requests are served."""
    cap = GUARDED["http_max_connections"]
    server = guarded.http.server
    for _ in range(CAP_ATTEMPTS):
        attempt = _past_the_cap(server, guarded.http.address, cap)
        if attempt is not None:
            break
    assert attempt is not None, (f"in {CAP_ATTEMPTS} attempts the server never held {cap} "
                                 f"idle connections until one more was answered")
    reply, took, still_open = attempt
    assert reply.status == 503, reply
    assert json.loads(reply.body)["error"]["code"] == "busy"
    assert still_open == cap  # answered while the others were still being served
    deadline = time.monotonic() + 30
    while server.connections and time.monotonic() < deadline:
        time.sleep(0.05)
    reply = raw_http(guarded.http.address, post(json_io.dumps(cart_rigid(end=0.046))),
                     REQUEST_TIMEOUT)
    assert reply.status == 200, reply
    figures.record("Hostile input", f"connection {cap + 1} past the cap of {cap}: busy "
                   "answered after", took, "s", "at once (not the read timeout)")


def test_healthz_stays_200_while_the_worker_is_replaced(limited, figures):
    """/healthz says "can answer": 200 while the one worker is busy and while it is
    replaced after a timeout, with ``busy`` in its body; never 503."""
    url = f"http://{limited.http.address[0]}:{limited.http.address[1]}/healthz"
    statuses, busy = [], []
    stop = threading.Event()

    def poll() -> None:
        while not stop.wait(0.05):
            status, data, _ = http_request(url, token=None, timeout=30.0)
            statuses.append(status)
            if status == 200:
                busy.append(json.loads(data)["busy"])
    t = threading.Thread(target=poll, daemon=True)
    t.start()
    try:
        reply = raw_http(limited.http.address, post(json_io.dumps(SLOW_PAST_LIMIT)),
                         REQUEST_TIMEOUT + HANG_MARGIN)
        assert reply.status == 504, reply
        deadline = time.monotonic() + 120
        while limited.pool.alive() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        stop.set()
        t.join(60)
    assert statuses and all(s == 200 for s in statuses), statuses
    assert any(busy) and not busy[-1]
    figures.record("Hostile input", "/healthz during a timeout and the worker's replacement: "
                   "polls not 200", f"{sum(s != 200 for s in statuses)} of {len(statuses)}",
                   "polls", "0")


# --------------------------------------------------------------------------- atheris

ATHERIS_TARGET = textwrap.dedent("""
    import sys
    import atheris
    with atheris.instrument_imports():
        from flexinv.schemas import json_io
        from flexinv.schemas.errors import FlexinvError
    from flexinv.service.app import error_answer
    from flexinv.solvers.tasks import prepare

    def target(data):
        try:
            task, rid, model = prepare(json_io.loads(data, max_bytes=1 << 20))
        except FlexinvError as exc:
            error_answer(exc)  # must serialise, whatever the input held

    atheris.Setup(sys.argv, target)
    atheris.Fuzz()
""")


@pytest.mark.slow  # over 15 s; `make reliability` runs it at full scale
def test_atheris_codec(tmp_path, figures):
    """Coverage-guided fuzzing of the codec and task preparation (only where atheris is
    installed; it is not a dependency of the project)."""
    pytest.importorskip("atheris")
    runs = {"ci": 5_000, "full": 50_000}[SCALE]
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    for i, base in enumerate(BASES):
        (corpus / f"seed{i}.json").write_bytes(json_io.dumps(base))
    script = tmp_path / "fuzz_codec.py"
    script.write_text(ATHERIS_TARGET, encoding="utf-8")
    proc = subprocess.run([sys.executable, str(script), f"-runs={runs}", "-seed=7",
                           "-max_len=4096", "-timeout=30", str(corpus)],
                          capture_output=True, text=True, timeout=1200, cwd=tmp_path)
    crashed = proc.returncode != 0
    figures.record("Hostile input", "atheris: codec and task preparation, inputs tried", runs,
                   "inputs")
    figures.record("Hostile input", "atheris: crashes", int(crashed), "crashes", "0")
    assert not crashed, proc.stderr[-3000:]

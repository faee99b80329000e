"""``flexinv batch TASKS.jsonl|DIR --out DIR``: precompute many tasks over every replica.

Tasks are spread over the live replicas (Zenoh liveliness), as many in flight per replica
as it has worker slots, each sent to that replica's own key (Zenoh never load-balances).
Results are written atomically as ``DIR/<result id>.json``, so a task is never written
twice and a rerun skips what is there (the service answers stored results without solving).
A replica that dies or hangs leaves liveliness; its tasks go to another replica.
``DIR/summary.json`` lists every task with its result id and status.

``--learn``: every task is a learning instead (``flexinv learn``, one after the other, each
run's inversion solved on a replica, each run's record stored there with it; a task may be
``{"task": TASK, "learn": {OPTION: VALUE}}`` to change the command line's learning options
for itself). ``DIR/<learning id>.learning.json`` is its report and ``DIR/<result id>.json``
its learned (best) result, which a rig takes by that id. Resumable: a learning whose
report is there is skipped, and an interrupted one goes on from its stored runs (their
inversions answered from the store, their measurements not run again).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flexinv.client import io
from flexinv.client.remote import (
    DEFAULT_TIMEOUT,
    DEFAULT_ZENOH_ENDPOINT,
    ServiceUnavailable,
    ZenohClient,
)
from flexinv.schemas import json_io, model_source, validation
from flexinv.schemas.errors import FlexinvError

log = logging.getLogger(__name__)

#: transport-level failures (replica gone, no answer) tolerated per task before giving up
MAX_ATTEMPTS = 5
#: codes answered by the service that are worth another replica
RETRY_CODES = frozenset({"busy", "internal"})


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "batch", help="precompute a batch of tasks over every live replica",
        description="Solve every task of a JSON Lines file (one task per line) or of a "
                    "directory of *.json tasks, spread over the live replicas, and write "
                    "DIR/<result id>.json per task plus DIR/summary.json. Resumable: results "
                    "already in DIR are skipped, stored ones are answered without solving.")
    p.add_argument("tasks", help="TASKS.jsonl or a directory of task documents")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint (repeatable: one per replica in peer mode without a "
                        f"router; default {DEFAULT_ZENOH_ENDPOINT})")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file")
    p.add_argument("--zenoh-mode", choices=("peer", "client"),
                   help="Zenoh mode (default: peer, or the file's); client: through the "
                        "routers given by --zenoh-connect, failing over to the next")
    p.add_argument("--prefix", default="flexinv", help="Zenoh key prefix (default: flexinv)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT,
                   help=f"time limit per request in s (default {DEFAULT_TIMEOUT:g})")
    p.add_argument("--wait", type=float, default=10.0,
                   help="how long to wait for a replica when none is live, in s "
                        "(default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--models", metavar="DIR",
                   help="the model documents the replicas serve (flexinv serve --models DIR), "
                        "for the result ids of tasks that name them")
    p.add_argument("--learn", action="store_true",
                   help="learn every task's feedforward on the simulated rig (flexinv learn, "
                        "with the learning options below), each run solved and stored on a "
                        "replica; resumable from the stored runs")
    from flexinv.client.commands.learn import add_learning_options

    add_learning_options(p.add_argument_group("learning (with --learn)"))
    p.set_defaults(func=run)


# --------------------------------------------------------------------------- tasks

@dataclass
class Item:
    """One task of the batch."""

    label: str
    data: bytes
    base: Path | None = None  # the folder a model.file is relative to
    model: str = ""  # the model segment of the Zenoh key
    rid: str | None = None
    status: str = "pending"  # pending, done, skipped, failed
    error: FlexinvError | None = None
    attempts: int = 0
    replicas: list[str] = field(default_factory=list)


def load_tasks(source: str) -> list[Item]:
    """The tasks of a JSON Lines file or a directory of ``*.json`` files."""
    path = Path(source)
    items = []
    if path.is_dir():
        for f in sorted(path.glob("*.json")):
            items.append(Item(f.name, f.read_bytes(), path))
    else:
        try:
            lines = path.read_bytes().splitlines()
        except OSError as exc:
            raise FlexinvError("invalid_task", f"cannot read {source}: {exc.strerror}") from exc
        for n, line in enumerate(lines, 1):
            if line.strip():
                items.append(Item(f"{path.name}:{n}", line.strip(), path.parent))
    if not items:
        raise FlexinvError("invalid_task", f"{source}: no tasks found")
    return items


def prepare_items(items: list[Item], documents: dict[str, Any] | None = None) -> None:
    """Validate each task locally and compute its result id (invalid ones fail here); a
    ``model.file`` is read (relative to the task file) and sent inline. ``documents``: the
    model documents the replicas serve by name."""
    from flexinv.solvers.tasks import prepare

    for item in items:
        try:
            doc = json_io.loads(item.data)
            inline = model_source.inline_model_file(doc, item.base)
            task, rid, _ = prepare(inline, documents)
        except FlexinvError as exc:
            item.status, item.error = "failed", exc
            where = f" at {exc.path}" if exc.path else ""
            log.error("task %s is invalid: %s: %s%s", item.label, exc.code, exc.message, where)
            continue
        if inline is not doc:
            item.data = json_io.dumps(inline)
        item.model, item.rid = model_source.transport_key(task), rid


def _result_ok(path: Path) -> bool:
    try:
        doc = json_io.loads(path.read_bytes())
    except (OSError, FlexinvError):
        return False
    return doc.get("schema") == validation.RESULT_SCHEMA and isinstance(doc.get("id"), str)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _safe(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)[:120]


# --------------------------------------------------------------------------- progress

class Progress:
    """``done/total, rate, ETA`` on stderr (a redrawn line on a terminal)."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.total = total
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self.done = self.skipped = self.failed = 0
        self._last = 0.0
        self._lock = threading.Lock()

    def update(self, done: int = 0, skipped: int = 0, failed: int = 0,
               final: bool = False) -> None:
        with self._lock:
            self.done += done
            self.skipped += skipped
            self.failed += failed
            now = time.monotonic()
            if not self.enabled or (not final and now - self._last < (0.2 if self.tty else 5)):
                return
            self._last = now
            self.stream.write(self.line(now) + ("\r" if self.tty and not final else "\n"))
            self.stream.flush()

    def line(self, now: float) -> str:
        finished = self.done + self.skipped + self.failed
        elapsed = max(now - self.t0, 1e-9)
        rate = self.done / elapsed
        left = self.total - finished
        eta = f"{left / rate:.0f} s" if rate > 0 else "?"
        width = 30
        fill = int(width * finished / max(self.total, 1))
        return (f"[{'#' * fill}{'.' * (width - fill)}] {finished}/{self.total} "
                f"({self.skipped} skipped, {self.failed} failed) {rate:.2f} tasks/s ETA {eta}"
                f"   ")


# --------------------------------------------------------------------------- runner

@dataclass
class _Replica:
    id: str
    alive: bool = True
    models: frozenset[str] = frozenset()
    slots: int = 0
    tokens: set = field(default_factory=set)


class BatchRunner:
    """Spreads items over the live replicas of one Zenoh session."""

    def __init__(self, client: ZenohClient, items: list[Item], out: Path, progress: Progress,
                 timeout: float, wait: float):
        self.client = client
        self.out = out
        self.progress = progress
        self.timeout = timeout
        self.wait = wait
        self.pending: collections.deque[Item] = collections.deque(items)
        self.inflight = 0
        self.cond = threading.Condition()
        self.replicas: dict[str, _Replica] = {}
        self.threads: list[threading.Thread] = []
        self.finished = False

    # ------------------------------------------------------------------ replicas
    def on_replica(self, rid: str, alive: bool) -> None:
        """Liveliness change (from the watch's thread): start or stop a replica's slots."""
        with self.cond:
            rep = self.replicas.get(rid)
            if alive:
                if rep is not None and rep.alive:
                    return
                rep = _Replica(rid)
                self.replicas[rid] = rep
                t = threading.Thread(target=self._start_replica, args=(rep,),
                                     name=f"batch-{rid}", daemon=True)
                self.threads.append(t)
                t.start()
            elif rep is not None and rep.alive:
                rep.alive = False
                log.warning("replica %s left; its tasks go to other replicas", rid)
                _cancel_later(list(rep.tokens))
            self.cond.notify_all()

    def _start_replica(self, rep: _Replica) -> None:
        try:
            info = self.client.replica_info(rep.id, timeout=5.0)
            slots = max(1, int(info.get("workers", 1)))
            # the model segments of its keys (older replicas: their model names)
            models = frozenset(info.get("keys", info.get("models", [])))
        except (FlexinvError, ValueError, TypeError) as exc:
            log.warning("replica %s: no info (%s); skipping it", rep.id, exc)
            return
        with self.cond:
            if not rep.alive:
                return
            rep.slots, rep.models = slots, models
            log.info("replica %s: %d slots, models %s", rep.id, slots, ", ".join(sorted(models)))
            for k in range(slots):
                t = threading.Thread(target=self._slot, args=(rep,),
                                     name=f"batch-{rep.id}-{k}", daemon=True)
                self.threads.append(t)
                t.start()
            self.cond.notify_all()

    def _take(self, rep: _Replica) -> Item | None:
        """Next item this replica can solve (under the lock); None: stop this slot."""
        while True:
            if self.finished or not rep.alive:
                return None
            for item in self.pending:
                if item.model in rep.models:
                    self.pending.remove(item)
                    self.inflight += 1
                    return item
            self.cond.wait()

    def _slot(self, rep: _Replica) -> None:
        while True:
            with self.cond:
                item = self._take(rep)
                if item is None:
                    return
                token = self.client.cancellation_token()
                rep.tokens.add(token)
            item.replicas.append(rep.id)
            retry_pause = 0.0
            try:
                data = self.client.submit(item.data, item.model, rep.id, self.timeout, token)
            except ServiceUnavailable as exc:
                outcome: Any = exc
                if "key" in exc.details and not self._token_present(rep):
                    # no queryable answered: the replica is going away before its
                    # liveliness token does
                    with self.cond:
                        rep.alive = False
                    log.warning("replica %s stopped answering; its tasks go to other "
                                "replicas", rep.id)
            except FlexinvError as exc:
                outcome = exc
            else:
                outcome = data
            with self.cond:
                rep.tokens.discard(token)
                self.inflight -= 1
                if isinstance(outcome, bytes):
                    self._finish(item, outcome)
                elif self._retry(item, outcome, rep):
                    self.pending.appendleft(item)
                    retry_pause = 0.2 if outcome.code == "busy" else 0.0
                else:
                    self._fail(item, outcome)
                self.cond.notify_all()
                if retry_pause:
                    self.cond.wait(retry_pause)

    def _token_present(self, rep: _Replica) -> bool:
        try:
            return rep.id in self.client.replicas(timeout=1.0)
        except (FlexinvError, RuntimeError) as exc:  # a closing session: count it as gone
            log.debug("liveliness query failed: %s", exc)
            return False

    def _retry(self, item: Item, exc: FlexinvError, rep: _Replica) -> bool:
        if isinstance(exc, ServiceUnavailable):
            if not rep.alive:  # the replica went away: not the task's fault
                log.info("task %s: replica %s gone, requeued", item.label, rep.id)
                return True
            item.attempts += 1
            log.warning("task %s on replica %s: %s (attempt %d)", item.label, rep.id,
                        exc.message, item.attempts)
            if item.attempts < MAX_ATTEMPTS:
                self.cond.wait(0.5)  # do not spin on a replica that does not answer
                return True
            return False
        if exc.code == "busy":
            return True
        if exc.code in RETRY_CODES:
            item.attempts += 1
            return item.attempts < 2
        return False

    def _finish(self, item: Item, data: bytes) -> None:
        try:
            doc = json.loads(data)
            ok = doc.get("schema") == validation.RESULT_SCHEMA
        except ValueError:
            ok = False
        if not ok:
            self._fail(item, FlexinvError("internal", "the service answered something that is "
                                                      "not a result document"))
            return
        if doc.get("id") != item.rid:
            log.warning("task %s: service result id %s differs from the local id %s (another "
                        "solver version?)", item.label, str(doc.get("id"))[:12], item.rid[:12])
        _write_atomic(self.out / f"{item.rid}.json", data)
        stale = self.out / f"{item.rid}.error.json"
        if stale.exists():
            stale.unlink()
        item.status = "done"
        self.progress.update(done=1)

    def _fail(self, item: Item, exc: FlexinvError) -> None:
        item.status, item.error = "failed", exc
        name = f"{item.rid}.error.json" if item.rid else f"{_safe(item.label)}.error.json"
        _write_atomic(self.out / name, json_io.dumps(exc.to_document()))
        log.error("task %s failed: %s: %s", item.label, exc.code, exc.message)
        self.progress.update(failed=1)

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        sub = self.client.watch_replicas(self.on_replica)
        try:
            idle_since = time.monotonic()
            with self.cond:
                while self.pending or self.inflight:
                    servable = any(r.alive and r.slots and any(i.model in r.models
                                                               for i in self.pending)
                                   for r in self.replicas.values())
                    if servable or self.inflight:
                        idle_since = time.monotonic()
                    elif time.monotonic() - idle_since > self.wait:
                        break
                    self.cond.wait(0.5)
                self.finished = True
                left = list(self.pending)
                self.pending.clear()
                for item in left:
                    self._fail(item, ServiceUnavailable(
                        f"no live replica serving model {item.model!r} within {self.wait:g} s"))
                self.cond.notify_all()
        finally:
            sub.undeclare()
            with self.cond:
                self.finished = True
                tokens = [t for rep in self.replicas.values() for t in rep.tokens]
                self.cond.notify_all()
            for token in tokens:
                token.cancel()
            for t in list(self.threads):
                t.join(10.0)


def _cancel_later(tokens: list) -> None:
    """Cancel queries from a thread of ours: never under our lock, never in a Zenoh callback
    (``cancel`` waits for the query's callbacks to finish)."""
    if tokens:
        threading.Thread(target=lambda: [t.cancel() for t in tokens], name="batch-cancel",
                         daemon=True).start()


# --------------------------------------------------------------------------- learnings

#: what a task's ``learn`` object may change (keyword arguments of ``learn``)
LEARN_KEYS = ("iterations", "gain", "bandwidth", "order", "tol", "taper", "ramp",
              "estimate_mass", "knot_spacing", "payload", "seed", "plant", "effects",
              "elements", "measurement_noise")


def learning_entry(data: bytes, defaults: dict[str, Any]) -> tuple[dict, dict]:
    """The task and the keyword arguments of ``learn`` of one entry of a learning batch:
    a task document, or ``{"task": TASK, "learn": {OPTION: VALUE}}`` whose options change
    ``defaults`` (``effects``: changes of the plant's effects, merged)."""
    doc = json_io.loads(data)
    kwargs = dict(defaults)
    if isinstance(doc, dict) and "learn" in doc:
        extra = sorted(set(doc) - {"task", "learn"})
        if extra or not isinstance(doc.get("task"), dict) or not isinstance(doc["learn"],
                                                                            dict):
            raise FlexinvError("invalid_task", "a learning entry is {\"task\": TASK, "
                               "\"learn\": {OPTION: VALUE}}" + (f"; unknown {extra[0]!r}"
                                                                 if extra else ""),
                               f"/{extra[0]}" if extra else "/task")
        for key, value in doc["learn"].items():
            if key not in LEARN_KEYS:
                raise FlexinvError("invalid_task", f"unknown learning option {key!r}; one "
                                   f"of {', '.join(LEARN_KEYS)}", f"/learn/{key}")
            kwargs[key] = ({**kwargs.get("effects", {}), **value}
                           if key == "effects" and isinstance(value, dict) else value)
        doc = doc["task"]
    return doc, kwargs


def run_learnings(args: argparse.Namespace, items: list[Item], out: Path,
                  documents: dict[str, Any] | None) -> int:
    """``flexinv batch --learn``: each task's learning in turn, over the service."""
    from flexinv.client.cli import EXIT_SOLVER
    from flexinv.client.commands.learn import learning_arguments
    from flexinv.client.learning import learn, learning_id_of

    defaults = learning_arguments(args)
    # the effects as changes (the payload is each learning's own)
    defaults["effects"] = {k: v for k, v in defaults["effects"].to_dict().items()
                           if k != "payload"}
    progress = Progress(len(items), enabled=not args.no_progress)
    summary, codes = [], []
    with ZenohClient(args.zenoh_connect, args.zenoh_config, args.prefix,
                     timeout=args.timeout, mode=args.zenoh_mode) as client:
        for item in items:
            entry: dict[str, Any] = {"source": item.label}
            try:
                task, kwargs = learning_entry(item.data, defaults)
                where = {"documents": documents, "base": item.base}
                lid = learning_id_of(task, **kwargs, **where)
                entry["learning_id"] = lid
                path = out / f"{lid}.learning.json"
                if _learning_done(path):
                    entry.update(status="skipped", report=path.name)
                    progress.update(skipped=1)
                    summary.append(entry)
                    continue
                learned = learn(task, **kwargs, **where, service=client)
            except FlexinvError as exc:
                entry.update(status="failed", error=exc.to_document()["error"])
                _write_atomic(out / f"{_safe(item.label)}.error.json",
                              json_io.dumps(exc.to_document()))
                log.error("learning %s failed: %s: %s", item.label, exc.code, exc.message)
                codes.append(exc.exit_code)
                progress.update(failed=1)
                summary.append(entry)
                continue
            best = learned.best.result
            _write_atomic(out / f"{best.id}.json", json_io.dumps(best.to_document()))
            rep = {"source": item.label, **learned.report(), "best_result_id": best.id,
                   "resumed": list(learned.resumed), "complete": True}
            _write_atomic(path, json.dumps(rep, indent=1).encode())
            entry.update(status=learned.status, success=learned.success,
                         best_result_id=best.id, report=path.name,
                         runs=len(learned.history), resumed=list(learned.resumed))
            log.info("learning %s: %s after %d update(s), e_max %.4g -> %.4g mm, best run %d "
                     "(%s), %d run(s) from the store", item.label, learned.status,
                     learned.iterations, learned.history[0].e_max * 1e3,
                     learned.best.e_max * 1e3, learned.best.k, best.id[:12],
                     len(learned.resumed))
            if not learned.success:
                codes.append(EXIT_SOLVER)
            progress.update(done=1)
            summary.append(entry)
    progress.update(final=True)
    _write_atomic(out / "summary.json", json.dumps({"learnings": summary}, indent=1).encode())
    return max(codes) if codes else 0


def _learning_done(path: Path) -> bool:
    try:
        return json.loads(path.read_bytes()).get("complete") is True
    except (OSError, ValueError, AttributeError):
        return False


# --------------------------------------------------------------------------- command

def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, dirs=("out",))
    items = load_tasks(args.tasks)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    documents = None
    if args.models:
        from flexinv.solvers.model import model_documents

        documents = model_documents(args.models)
    if args.learn:
        return run_learnings(args, items, out, documents)
    prepare_items(items, documents)
    progress = Progress(len(items), enabled=not args.no_progress)
    todo, seen = [], {}
    for item in items:
        if item.status == "failed":
            progress.update(failed=1)
            _write_atomic(out / f"{_safe(item.label)}.error.json",
                          json_io.dumps(item.error.to_document()))
            continue
        if item.rid in seen or _result_ok(out / f"{item.rid}.json"):
            item.status = "skipped"
            progress.update(skipped=1)
            continue
        seen[item.rid] = item
        todo.append(item)
    log.info("batch: %d tasks, %d to solve", len(items), len(todo))
    if todo:
        with ZenohClient(args.zenoh_connect, args.zenoh_config, args.prefix,
                         timeout=args.timeout, mode=args.zenoh_mode) as client:
            BatchRunner(client, todo, out, progress, args.timeout, args.wait).run()
    progress.update(final=True)
    summary = [{"source": i.label, "id": i.rid, "status": i.status,
                **({"error": i.error.to_document()["error"]} if i.error else {})}
               for i in items]
    _write_atomic(out / "summary.json", json.dumps({"tasks": summary}, indent=1).encode())
    failures = [i.error.exit_code for i in items if i.status == "failed" and i.error]
    return max(failures) if failures else 0

"""``flexinv submit TASK``: solve a task on the service (Zenoh or HTTP).

While the service solves, a task that takes longer than a second shows its progress on
one line of stderr (``client/progress_line.py``: Zenoh, the replica's publications;
HTTP, the progress endpoint every second). Ctrl-C cancels the task on the service before
the command exits (only this client's request, if other clients wait for the same task).
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import sys
import threading
from pathlib import Path
from typing import Any

from flexinv.client import io
from flexinv.client.progress_line import ProgressLine
from flexinv.client.remote import (
    DEFAULT_HTTP_URL,
    DEFAULT_TIMEOUT,
    DEFAULT_ZENOH_ENDPOINT,
    HttpClient,
    ZenohClient,
    result_id,
)
from flexinv.schemas import json_io, model_source, validation
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.options import METHOD_OPTIONS
from flexinv.solvers.result import RESULT_ID, InversionResult

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "submit", help="solve a task on the service (Zenoh or HTTP)",
        description="Send a task to the trajectory service and write the result document. "
                    "TASK is a task document (JSON, - for stdin) or a CSV of t,x,y samples "
                    "(t,x for a one-output model) with --model, --method and --w.")
    p.add_argument("task", nargs="?",
                   help="task document (JSON), CSV of samples, or - for stdin")
    p.add_argument("--id", metavar="ID",
                   help="instead of a task: fetch the stored result ID (its 64 hex digits, "
                        "e.g. a learned result of flexinv learn or batch --learn); over "
                        "Zenoh with --model, the model the result was solved for")
    p.add_argument("-o", "--output", help="result file (default: stdout)")
    p.add_argument("--via", choices=("zenoh", "http"), default="zenoh",
                   help="transport (default: zenoh)")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint to connect to (repeatable; default "
                        f"{DEFAULT_ZENOH_ENDPOINT})")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file")
    p.add_argument("--zenoh-mode", choices=("peer", "client"),
                   help="Zenoh mode (default: peer, or the file's); client: through the "
                        "routers given by --zenoh-connect, failing over to the next")
    p.add_argument("--prefix", default="flexinv", help="Zenoh key prefix (default: flexinv)")
    p.add_argument("--url", default=DEFAULT_HTTP_URL,
                   help=f"service URL for --via http (default {DEFAULT_HTTP_URL})")
    p.add_argument("--token", default=os.environ.get("FLEXINV_HTTP_TOKEN"),
                   help="HTTP bearer token (default: $FLEXINV_HTTP_TOKEN)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT,
                   help=f"request time limit in s (default {DEFAULT_TIMEOUT:g})")
    p.add_argument("--plot", metavar="FILE.png", help="also write a plot of the result")
    p.add_argument("--csv", metavar="FILE.csv", help="also write every signal as CSV")
    g = p.add_argument_group("CSV input")
    g.add_argument("--model", help="model of a CSV task (e.g. flexible_parallel_robot), "
                                  "or of the result of --id over Zenoh")
    g.add_argument("--method", help=f"method of a CSV task ({', '.join(METHOD_OPTIONS)})")
    g.add_argument("--w", type=float, help="output weight of a CSV task (redefined)")
    g.add_argument("--sample-time", type=float, help="result sample time of a CSV task [s]")
    p.set_defaults(func=run)


def task_from_csv(text: str, model: str | None, method: str | None, w: float | None,
                  sample_time: float | None = None, source: str = "CSV") -> dict[str, Any]:
    """A ``samples`` task from CSV rows ``t,x[,y]``
    (:func:`flexinv.solvers.trajectories.csv_samples.read_samples`: header names in any
    order, or no header)."""
    return _task_and_lines(text, model, method, w, sample_time, source)[0]


def _task_and_lines(text: str, model: str | None, method: str | None, w: float | None,
                    sample_time: float | None, source: str) -> tuple[dict[str, Any], list[int]]:
    from flexinv.solvers.trajectories.csv_samples import read_samples

    if not model or not method:
        raise FlexinvError("invalid_task", f"{source}: a CSV task needs --model and --method")
    trajectory, lines = read_samples(text, None, source)
    task: dict[str, Any] = {"schema": validation.TASK_SCHEMA, "model": {"name": model},
                            "method": method, "trajectory": trajectory}
    if w is not None:
        task["w"] = w
    if sample_time is not None:
        task["sample_time"] = sample_time
    return task, lines


#: ``/trajectory/t/K`` or ``/trajectory/r/K[/J]``: an error at sample K of a CSV task
_SAMPLE_PATH = re.compile(r"^/trajectory/[tr]/(\d+)")


def with_csv_line(exc: FlexinvError, lines: list[int], source: str) -> FlexinvError:
    """The service's error about sample K of a CSV task, naming the CSV line as well."""
    m = _SAMPLE_PATH.match(exc.path or "")
    if m is None or int(m.group(1)) >= len(lines):
        return exc
    line = lines[int(m.group(1))]
    return FlexinvError(exc.code, f"{source} line {line}: {exc.message}", exc.path,
                        {**(exc.details or {}), "line": line})


def read_task(args: argparse.Namespace) -> tuple[dict[str, Any], list[int] | None]:
    """The task of ``args.task`` and, for a CSV, the line of each sample."""
    source = args.task
    data = io.read_bytes(source)
    if io.looks_like_csv(source, data):
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise FlexinvError("invalid_task", f"{source} is not UTF-8 text") from exc
        return _task_and_lines(text, args.model, args.method, args.w, args.sample_time,
                               source)
    doc = json_io.loads(data)
    for flag in ("model", "method", "w", "sample_time"):
        if getattr(args, flag) is not None:
            log.warning("--%s applies to CSV input only; ignored", flag.replace("_", "-"))
    # the service never reads files: a model.file (relative to the task file) goes inline
    base = None if source == "-" else Path(source).parent
    return model_source.inline_model_file(doc, base), None


#: seconds of a request before its progress is followed (a quick task costs nothing)
FOLLOW_AFTER = 1.0
#: seconds between two progress requests over HTTP
HTTP_POLL = 1.0


class ProgressFollower:
    """Follows the progress of the task a client has submitted, in a thread of its own,
    and cancels it on request. The task's id is computed only once the request has taken
    :data:`FOLLOW_AFTER` seconds."""

    def __init__(self, client: ZenohClient | HttpClient, task: dict[str, Any],
                 line: ProgressLine):
        self.client, self.task, self.line = client, task, line
        self.rid: str | None = None
        self._done = threading.Event()
        self._known = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flexinv-progress",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self._done.wait(FOLLOW_AFTER):
            return
        try:
            self.rid = result_id(self.task)
        except FlexinvError as exc:  # the service answers the same refusal
            log.debug("no progress: %s", exc)
            return
        finally:
            self._known.set()
        if self.line.quiet:
            return
        if isinstance(self.client, ZenohClient):
            sub = self.client.follow(self.rid, self.line.show)
            self._done.wait()
            sub.undeclare()
            return
        while not self._done.wait(HTTP_POLL):
            try:
                self.line.show(self.client.progress(self.rid, timeout=HTTP_POLL))
            except FlexinvError as exc:  # not arrived yet, or a slow answer
                log.debug("progress: %s", exc)

    def cancel(self) -> None:
        """Cancel the task on the service (logs what happened; never raises)."""
        self._known.wait(30.0)
        if self.rid is None:
            try:
                self.rid = result_id(self.task)
            except FlexinvError:
                return
        try:
            doc = self.client.cancel(self.rid)
        except FlexinvError as exc:
            log.error("cancel of task %s: %s: %s", self.rid[:12], exc.code, exc.message)
            return
        log.error("task %s cancelled on the service (it was %s)%s", self.rid[:12],
                  doc.get("state"), "" if doc.get("cancelled") else
                  f"; it goes on for {doc.get('waiters')} other requests")

    def stop(self) -> None:
        self._done.set()
        self._thread.join(5.0)


def _submit(client: ZenohClient | HttpClient, task: dict[str, Any], quiet: bool) -> bytes:
    with ProgressLine(quiet=quiet) as line:
        follower = ProgressFollower(client, task, line)
        try:
            return client.submit(task)
        except KeyboardInterrupt:
            follower.cancel()
            raise
        finally:
            follower.stop()


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, files=("output", "csv", "plot"))
    if args.id is not None:
        data = _fetch(args)
        _write_result(args, data)
        return 0
    if args.task is None:
        raise FlexinvError("invalid_task", "give a TASK file, or --id ID of a stored result")
    task, lines = read_task(args)
    try:
        if args.via == "http":
            with HttpClient(args.url, timeout=args.timeout, token=args.token) as client:
                data = _submit(client, task, args.quiet)
        else:
            with ZenohClient(args.zenoh_connect, args.zenoh_config, args.prefix,
                             timeout=args.timeout, mode=args.zenoh_mode) as client:
                data = _submit(client, task, args.quiet)
    except FlexinvError as exc:
        if lines is None:
            raise
        raise with_csv_line(exc, lines, args.task) from None
    _write_result(args, data)
    return 0


def _fetch(args: argparse.Namespace) -> bytes:
    """The stored result ``args.id`` from the service (``not_found`` if no replica has it)."""
    if args.task is not None:
        raise FlexinvError("invalid_task", f"give a TASK file or --id, not both (TASK "
                           f"{args.task!r}, --id {args.id!r})")
    if not RESULT_ID.fullmatch(args.id):
        raise FlexinvError("invalid_task", f"--id {args.id!r} is not a result id (64 "
                           "lowercase hex digits)")
    if args.via == "http":
        with HttpClient(args.url, timeout=args.timeout, token=args.token) as client:
            return client.fetch(args.id)
    if args.model is None:
        raise FlexinvError("invalid_task", "--id over Zenoh needs --model, the model the "
                           "result was solved for (its key flexinv/inversion/<model>)")
    with ZenohClient(args.zenoh_connect, args.zenoh_config, args.prefix,
                     timeout=args.timeout, mode=args.zenoh_mode) as client:
        return client.fetch(args.id, args.model)


def _write_result(args: argparse.Namespace, data: bytes) -> None:
    """The result document on stdout or into ``-o``, and its CSV and plot if asked."""
    doc = json_io.loads(data)
    if args.output in (None, "-"):
        sys.stdout.buffer.write(data + b"\n")
        sys.stdout.flush()
    else:
        Path(args.output).write_bytes(data)
    log.info("result %s (%s, %d samples)", doc.get("id", "?")[:12], doc.get("method"),
             doc.get("signals", {}).get("t", {}).get("shape", [0])[0])
    if args.csv or args.plot:
        result = InversionResult.from_document(doc)
        if args.csv:
            result.to_csv(args.csv)
        if args.plot:
            from flexinv.client.plots import plot_result

            plot_result(result, args.plot)

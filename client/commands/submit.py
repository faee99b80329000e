"""``flexinv submit TASK``: solve a task on the service (Zenoh or HTTP)."""

from __future__ import annotations

import argparse
import csv
import io as _io
import logging
import math
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from flexinv.client import io
from flexinv.client.remote import (
    DEFAULT_HTTP_URL,
    DEFAULT_TIMEOUT,
    DEFAULT_ZENOH_ENDPOINT,
    HttpClient,
    ZenohClient,
)
from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.options import METHOD_OPTIONS
from flexinv.solvers.result import InversionResult

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "submit", help="solve a task on the service (Zenoh or HTTP)",
        description="Send a task to the trajectory service and write the result document. "
                    "TASK is a task document (JSON, - for stdin) or a CSV of t,x,y samples "
                    "(t,x for a one-output model) with --model, --method and --w.")
    p.add_argument("task", help="task document (JSON), CSV of samples, or - for stdin")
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
    g.add_argument("--model", help="model of a CSV task (e.g. flexible_parallel_robot)")
    g.add_argument("--method", help=f"method of a CSV task ({', '.join(METHOD_OPTIONS)})")
    g.add_argument("--w", type=float, help="output weight of a CSV task (redefined)")
    g.add_argument("--sample-time", type=float, help="result sample time of a CSV task [s]")
    p.set_defaults(func=run)


def _csv_rows(text: str, source: str) -> Iterator[tuple[int, list[str]]]:
    """(line number, cells) of CSV text with \\n, \\r\\n or \\r line ends; a line the csv
    module cannot split (a field over its size limit) is ``invalid_task``."""
    reader = csv.reader(_io.StringIO(text, newline=""))
    try:
        for row in reader:
            yield reader.line_num, row
    except csv.Error as exc:
        raise FlexinvError("invalid_task", f"{source} line {reader.line_num}: {exc}") \
            from None


def task_from_csv(text: str, model: str | None, method: str | None, w: float | None,
                  sample_time: float | None = None, source: str = "CSV") -> dict[str, Any]:
    """A ``samples`` task from CSV rows ``t,x[,y]`` (an optional header row is skipped)."""
    if not model or not method:
        raise FlexinvError("invalid_task", f"{source}: a CSV task needs --model and --method")
    t, r = [], []
    for lineno, row in _csv_rows(text, source):
        cells = [c.strip() for c in row]
        if not cells or all(not c for c in cells) or cells[0].startswith("#"):
            continue
        try:
            values = [float(c) for c in cells if c]
        except ValueError as exc:
            if not t:  # a header row
                continue
            raise FlexinvError("invalid_task", f"{source} line {lineno}: {exc}") from exc
        if not all(map(math.isfinite, values)):
            raise FlexinvError("invalid_task", f"{source} line {lineno}: {row!r} holds a "
                                               "value that is not a finite number")
        if len(values) < 2:
            raise FlexinvError("invalid_task", f"{source} line {lineno}: needs t and at least "
                                               "one coordinate")
        t.append(values[0])
        r.append(values[1:])
    task: dict[str, Any] = {"schema": validation.TASK_SCHEMA, "model": {"name": model},
                            "method": method, "trajectory": {"kind": "samples", "t": t, "r": r}}
    if w is not None:
        task["w"] = w
    if sample_time is not None:
        task["sample_time"] = sample_time
    return task


def read_task(args: argparse.Namespace) -> dict[str, Any]:
    source = args.task
    data = io.read_bytes(source)
    if io.looks_like_csv(source, data):
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise FlexinvError("invalid_task", f"{source} is not UTF-8 text") from exc
        return task_from_csv(text, args.model, args.method, args.w, args.sample_time, source)
    doc = json_io.loads(data)
    for flag in ("model", "method", "w", "sample_time"):
        if getattr(args, flag) is not None:
            log.warning("--%s applies to CSV input only; ignored", flag.replace("_", "-"))
    return doc


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, files=("output", "csv", "plot"))
    task = read_task(args)
    if args.via == "http":
        with HttpClient(args.url, timeout=args.timeout, token=args.token) as client:
            data = client.submit(task)
    else:
        with ZenohClient(args.zenoh_connect, args.zenoh_config, args.prefix,
                         timeout=args.timeout, mode=args.zenoh_mode) as client:
            data = client.submit(task)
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
    return 0

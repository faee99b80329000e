"""Reading tasks and writing results for the command line (files, stdin, CSV)."""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path
from typing import Any

import numpy as np

from flexinv.schemas import codec
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.result import InversionResult


def read_bytes(source: str) -> bytes:
    """The bytes of a file, or of stdin for ``-``; an unreadable file is ``invalid_task``."""
    if source == "-":
        return sys.stdin.buffer.read()
    try:
        return Path(source).read_bytes()
    except OSError as exc:
        raise FlexinvError("invalid_task", f"cannot read {source}: {exc.strerror}") from exc


def read_document(source: str) -> dict[str, Any]:
    """A JSON document from a path, or from stdin for ``-``."""
    return codec.loads(read_bytes(source))


def write_document(doc: dict[str, Any], target: str | None) -> None:
    """Write JSON to a file, or to stdout when ``target`` is None or ``-``."""
    data = codec.dumps(doc)
    if target in (None, "-"):
        sys.stdout.buffer.write(data + b"\n")
        sys.stdout.flush()
    else:
        Path(target).write_bytes(data)


def signal_columns(result: InversionResult) -> tuple[list[str], np.ndarray]:
    """Column names and the (N, k) table of every signal, for CSV."""
    names = result.names
    cols, blocks = ["t"], [result.t[:, None]]
    for key, label in (("q", "q"), ("qd", "qd"), ("qdd", "qdd")):
        cols += [f"{label}_{n}" for n in names["q"]]
        blocks.append(getattr(result, key))
    cols += [f"u_{n}" for n in names["u"]]
    blocks.append(result.u)
    cols += [f"lambda_{k + 1}" for k in range(result.lam.shape[1])]
    blocks.append(result.lam)
    cols += [f"r_{n}" for n in names["r"]] + [f"rd_{n}" for n in names["r"]]
    blocks += [result.r, result.r_desired]
    return cols, np.hstack(blocks)


def write_csv(result: InversionResult, target: str) -> None:
    cols, table = signal_columns(result)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in table:
        w.writerow([repr(float(x)) for x in row])
    Path(target).write_text(buf.getvalue(), encoding="utf-8")

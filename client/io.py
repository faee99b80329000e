"""Reading tasks and writing results for the command line (files, stdin)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError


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
    return json_io.loads(read_bytes(source))


def write_document(doc: dict[str, Any], target: str | None) -> None:
    """Write JSON to a file, or to stdout when ``target`` is None or ``-``."""
    data = json_io.dumps(doc)
    if target in (None, "-"):
        sys.stdout.buffer.write(data + b"\n")
        sys.stdout.flush()
    else:
        Path(target).write_bytes(data)

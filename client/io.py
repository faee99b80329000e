"""Reading tasks and writing results for the command line (files, stdin)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import FlexinvError


class OutputPathError(ValueError):
    """An output path a command cannot write: bad input (exit code 2), found before any
    work is done."""


def _option(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _unwritable(path: Path, directory: bool) -> str | None:
    """Why ``path`` cannot be written (a file, or with ``directory`` a directory that is
    created with its parents), or None."""
    if path.is_dir():
        if not directory:
            return "it is a directory"
        return None if os.access(path, os.W_OK | os.X_OK) else "it is not writable"
    if path.exists():
        if directory:
            return "it is not a directory"
        return None if os.access(path, os.W_OK) else "it is not writable"
    parent = path.parent
    if directory:  # created with its parents: the nearest existing ancestor decides
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
    elif not parent.exists():
        return f"the directory {parent} does not exist"
    if not parent.is_dir():
        return f"{parent} is not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"the directory {parent} is not writable"
    return None


def check_outputs(args: argparse.Namespace, files: tuple[str, ...] = (),
                  dirs: tuple[str, ...] = ()) -> None:
    """Check a command's output paths before it does any work.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.
    files, dirs : tuple of str
        ``dest`` names of the options that name a file to write (None and ``-``, stdout,
        are skipped) or a directory to create.

    Raises
    ------
    OutputPathError
        Naming the option, the path and why it cannot be written.
    """
    for names, directory in ((files, False), (dirs, True)):
        for dest in names:
            target = getattr(args, dest, None)
            if target in (None, "-"):
                continue
            why = _unwritable(Path(target), directory)
            if why is not None:
                raise OutputPathError(f"{_option(dest)} {target}: cannot write it: {why}")


def read_bytes(source: str) -> bytes:
    """The bytes of a file, or of stdin for ``-``; an unreadable file is ``invalid_task``."""
    if source == "-":
        return sys.stdin.buffer.read()
    try:
        return Path(source).read_bytes()
    except OSError as exc:
        raise FlexinvError("invalid_task", f"cannot read {source}: {exc.strerror}") from exc


def looks_like_csv(source: str, data: bytes) -> bool:
    """Whether ``data`` (read from ``source``) is a CSV, or other text that is not a JSON
    object: a ``.csv`` name, or no ``{`` first."""
    if source.lower().endswith(".csv"):
        return True
    return not data.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"{")


def read_document(source: str) -> dict[str, Any]:
    """A JSON document from a path, or from stdin for ``-``."""
    return json_io.loads(read_bytes(source))


def read_task_document(source: str) -> dict[str, Any]:
    """A task document; a CSV (or other text that is not a JSON object) is refused with
    the command that solves samples."""
    data = read_bytes(source)
    if looks_like_csv(source, data):
        raise FlexinvError("invalid_task", f"{source} is not a task document (JSON) but CSV "
                           f"or other text; to solve its samples t,x[,y] use flexinv submit "
                           f"{source} --model NAME --method METHOD")
    return json_io.loads(data)


def read_result_document(source: str) -> dict[str, Any]:
    """A result document; a task document is refused with the command that solves it."""
    doc = read_document(source)
    if doc.get("schema") == validation.TASK_SCHEMA:
        raise FlexinvError("invalid_task", f"{source} is a task document, not a result; "
                           f"solve it with flexinv solve {source} -o RESULT.json")
    return doc


def write_document(doc: dict[str, Any], target: str | None) -> None:
    """Write JSON to a file, or to stdout when ``target`` is None or ``-``."""
    data = json_io.dumps(doc)
    if target in (None, "-"):
        sys.stdout.buffer.write(data + b"\n")
        sys.stdout.flush()
    else:
        Path(target).write_bytes(data)

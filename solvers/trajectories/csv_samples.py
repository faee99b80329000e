"""Reading a ``samples`` trajectory from CSV text or a CSV file."""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterator

from flexinv.solvers.trajectories.base import fail
from flexinv.solvers.trajectories.splines import SPLINE_DEGREE


def samples_from_csv(source: str | os.PathLike, n_out: int) -> dict:
    """Read a ``samples`` document from CSV text or a CSV file.

    The first non-comment line is the header ``t,x,y`` (two outputs) or ``t,x`` (one);
    every further line holds a time in s and the outputs. Blank lines and lines starting
    with ``#`` are skipped.

    Parameters
    ----------
    source : str or os.PathLike
        CSV text (a string holding a newline, or a comma and no such file) or a file path.
    n_out : int
        Number of model outputs (1 or 2).

    Returns
    -------
    dict
        ``{"kind": "samples", "t": [...], "r": [[...], ...]}``.

    Raises
    ------
    FlexinvError
        ``invalid_task``, path ``/trajectory``; the message names the line (also in
        ``details["line"]``).
    """
    if n_out not in (1, 2):
        raise ValueError(f"n_out must be 1 or 2 for a CSV trajectory, got {n_out!r}")
    name, text = _csv_text(source)
    expected = ["t", "x", "y"][: n_out + 1]
    header_seen = False
    t_list: list[float] = []
    r_list: list[list[float]] = []
    last_line = 0
    for lineno, row in _csv_rows(text, name):
        cells = [c.strip() for c in row]
        if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
            continue
        if not header_seen:
            got = [c.lower() for c in cells]
            if got != expected:
                raise fail(
                    f"{name} line {lineno}: header must be {','.join(expected)!r} for "
                    f"{n_out} output(s), got {','.join(cells)!r}", "/trajectory", line=lineno,
                )
            header_seen = True
            continue
        if len(cells) != n_out + 1:
            raise fail(
                f"{name} line {lineno}: expected {n_out + 1} values ({','.join(expected)}), "
                f"got {len(cells)}: {','.join(cells)!r}", "/trajectory", line=lineno,
            )
        values = []
        for col, cell in zip(expected, cells, strict=True):
            try:
                v = float(cell)
            except ValueError:
                raise fail(
                    f"{name} line {lineno}: {col} = {cell!r} is not a number", "/trajectory",
                    line=lineno,
                ) from None
            if not math.isfinite(v):
                raise fail(f"{name} line {lineno}: {col} = {cell!r} is not finite",
                            "/trajectory", line=lineno)
            values.append(v)
        if t_list and values[0] <= t_list[-1]:
            raise fail(
                f"{name} line {lineno}: t = {values[0]!r} is not greater than the previous "
                f"time {t_list[-1]!r} (line {last_line})", "/trajectory", line=lineno,
            )
        t_list.append(values[0])
        r_list.append(values[1:])
        last_line = lineno
    if not header_seen:
        raise fail(f"{name}: no header line {','.join(expected)!r} found", "/trajectory")
    if len(t_list) < SPLINE_DEGREE + 1:
        raise fail(
            f"{name}: needs at least {SPLINE_DEGREE + 1} data lines for the quintic spline, "
            f"got {len(t_list)}", "/trajectory",
        )
    return {"kind": "samples", "t": t_list, "r": r_list}


def _csv_rows(text: str, name: str) -> Iterator[tuple[int, list[str]]]:
    """(line number, cells) of CSV text with ``\\n``, ``\\r\\n`` or ``\\r`` line ends.

    Raises
    ------
    FlexinvError
        ``invalid_task``, path ``/trajectory``, for text the csv module cannot split (a
        field over its size limit); the message names the line.
    """
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        for row in reader:
            yield reader.line_num, row
    except csv.Error as exc:
        raise fail(f"{name} line {reader.line_num}: {exc}", "/trajectory",
                    line=reader.line_num) from None


def _csv_text(source: str | os.PathLike) -> tuple[str, str]:
    if isinstance(source, str) and ("\n" in source or not os.path.exists(source)):
        if "\n" in source or "," in source:
            return "CSV", source.lstrip("\ufeff")
        raise fail(f"CSV file {source!r} does not exist", "/trajectory")
    try:
        with open(source, encoding="utf-8-sig", newline="") as fh:
            return f"CSV file {os.fspath(source)!r}", fh.read()
    except OSError as exc:
        raise fail(f"cannot read CSV file {os.fspath(source)!r}: {exc}", "/trajectory") from exc

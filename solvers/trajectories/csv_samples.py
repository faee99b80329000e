"""Reading a ``samples`` trajectory from CSV text or a CSV file."""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterator

from flexinv.solvers.trajectories.base import fail
from flexinv.solvers.trajectories.splines import SPLINE_DEGREE


def samples_from_csv(source: str | os.PathLike, n_out: int | None = None) -> dict:
    """Read a ``samples`` document from CSV text or a CSV file.

    The first non-comment line is the header: the column names ``t`` (time in s) and ``x``
    (and ``y`` for two outputs) in any order, case-insensitive; every further line holds
    the values of those columns. A first line of numbers only is data in the order
    t, x[, y]. The separator is a comma, or a semicolon or a tab where the first line has
    one and no comma (decimal points either way). Blank lines and lines starting with
    ``#`` are skipped.

    Parameters
    ----------
    source : str or os.PathLike
        CSV text (a string holding a newline, or a comma and no such file) or a file path.
    n_out : int, optional
        Number of model outputs (1 or 2); None: as many as the header (or the first data
        line) has.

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
    name, text = _csv_text(source)
    return read_samples(text, n_out, name)[0]


#: the column names of a CSV path, in the order of a task's ``t`` and ``r`` rows
COLUMNS = ("t", "x", "y")


def read_samples(text: str, n_out: int | None = None, name: str = "CSV"
                 ) -> tuple[dict, list[int]]:
    """:func:`samples_from_csv` of CSV text, with the line number of every sample.

    Parameters
    ----------
    text : str
        The CSV text.
    n_out : int, optional
        Number of outputs (1 or 2), None: from the header or the first data line.
    name : str
        How the messages name the text (``CSV file 'path.csv'``).

    Returns
    -------
    doc : dict
        The ``samples`` trajectory document.
    lines : list of int
        The line of each sample, so that an error at ``/trajectory/t/K`` can name it.
    """
    if n_out not in (None, 1, 2):
        raise ValueError(f"n_out must be 1 or 2 for a CSV trajectory, got {n_out!r}")
    order: list[int] | None = None  # column index of t, x[, y]
    columns: tuple[str, ...] = ()
    t_list: list[float] = []
    r_list: list[list[float]] = []
    lines: list[int] = []
    delimiter = ","
    for lineno, raw in _csv_lines(text, name):
        if order is None:
            if not raw.strip() or raw.lstrip().startswith("#"):
                continue
            delimiter = _delimiter(raw)
        cells = [c.strip() for c in _split(raw, delimiter, name, lineno)]
        if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
            continue
        if order is None:
            order, columns, is_header = _header(cells, n_out, name, lineno, delimiter)
            n_out = len(order) - 1
            if is_header:
                continue
        if len(cells) != len(order):
            raise fail(
                f"{name} line {lineno}: expected {len(order)} values ({','.join(columns)}), "
                f"got {len(cells)}: {delimiter.join(cells)!r}", "/trajectory", line=lineno,
            )
        values = []
        for col, k in zip(COLUMNS, order, strict=False):
            cell = cells[k]
            try:
                v = float(cell)
            except ValueError:
                hint = (f" (a decimal comma? write {cell.replace(',', '.')!r})"
                        if "," in cell and delimiter != "," else "")
                raise fail(f"{name} line {lineno}: {col} = {cell!r} is not a number{hint}",
                           "/trajectory", line=lineno) from None
            if not math.isfinite(v):
                raise fail(f"{name} line {lineno}: {col} = {cell!r} is not finite",
                           "/trajectory", line=lineno)
            values.append(v)
        if t_list and values[0] <= t_list[-1]:
            raise fail(
                f"{name} line {lineno}: t = {values[0]!r} is not greater than the previous "
                f"time {t_list[-1]!r} (line {lines[-1]})", "/trajectory", line=lineno,
            )
        t_list.append(values[0])
        r_list.append(values[1:])
        lines.append(lineno)
    if order is None:
        want = ",".join(COLUMNS[: (n_out or 2) + 1])
        raise fail(f"{name}: no header line {want!r} and no data found", "/trajectory")
    if len(t_list) < SPLINE_DEGREE + 1:
        raise fail(
            f"{name}: needs at least {SPLINE_DEGREE + 1} data lines for the quintic spline, "
            f"got {len(t_list)}", "/trajectory",
        )
    return {"kind": "samples", "t": t_list, "r": r_list}, lines


def _delimiter(line: str) -> str:
    """The separator of a CSV from its first line: a semicolon where it has one (such
    files may write decimal commas, which are then refused by name), else a tab where it
    has one and no comma, else a comma."""
    if ";" in line:
        return ";"
    return "\t" if "\t" in line and "," not in line else ","


def _header(cells: list[str], n_out: int | None, name: str, lineno: int, delimiter: str
            ) -> tuple[list[int], tuple[str, ...], bool]:
    """The column index of t, x[, y] from the first line, the names as written, and
    whether the line is a header (False: numbers only, data in the order t, x[, y])."""
    def number(c: str) -> bool:
        try:
            float(c)
        except ValueError:
            return False
        return True

    if all(number(c) for c in cells):
        width = len(cells) if n_out is None else n_out + 1
        if width not in (2, 3):
            raise fail(f"{name} line {lineno}: a first line of numbers is data t,x[,y]; "
                       f"got {len(cells)} values", "/trajectory", line=lineno)
        return list(range(width)), COLUMNS[:width], False
    got = [c.lower() for c in cells]
    header = delimiter.join(cells)
    wanted = COLUMNS[: (len(got) - 1 if n_out is None else n_out) + 1]
    problem = None
    for c, g in zip(cells, got, strict=True):
        if g not in COLUMNS:
            problem = f"unknown column {c!r}"
        elif got.count(g) > 1:
            problem = f"column {c!r} appears twice"
        elif g not in wanted:
            problem = (f"column {c!r} is not an output of a model with {n_out} "
                       f"output{'s' if n_out != 1 else ''}")
        if problem:
            break
    missing = [c for c in wanted if c not in got]
    if problem is None and missing:
        problem = f"column {missing[0]!r} is missing"
    if problem:
        names = ", ".join(wanted) if len(wanted) > 1 else "t, x[, y]"
        raise fail(f"{name} line {lineno}: header {header!r}: {problem}; the header names "
                   f"the columns {names} (in any order)", "/trajectory", line=lineno)
    return [got.index(c) for c in wanted], tuple(cells[got.index(c)] for c in wanted), True


def _csv_lines(text: str, name: str) -> Iterator[tuple[int, str]]:
    """(line number, line without its end) of CSV text with ``\n``, ``\r\n`` or ``\r``
    line ends."""
    for lineno, raw in enumerate(io.StringIO(text, newline=""), 1):
        yield lineno, raw.rstrip("\r\n")


def _split(line: str, delimiter: str, name: str, lineno: int) -> list[str]:
    """The cells of one CSV line.

    Raises
    ------
    FlexinvError
        ``invalid_task``, path ``/trajectory``, for a line the csv module cannot split (a
        field over its size limit); the message names the line.
    """
    try:
        return next(csv.reader([line], delimiter=delimiter), [])
    except csv.Error as exc:
        raise fail(f"{name} line {lineno}: {exc}", "/trajectory", line=lineno) from None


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

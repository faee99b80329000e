"""Line charts as SVG, written by hand for the results page (no plotting library in the
service process).

:func:`chart` draws series on linear axes with "nice" ticks, horizontal limit lines,
shaded time windows and vertical marks; every text is escaped. A series longer than
:data:`MAX_POINTS` is thinned to the first, the lowest and the highest point and the last
of each bucket, so that a peak (a current at its limit) survives the thinning.
:func:`result_charts` draws the panels of one result (the paper, Sect. 6): end-effector
path, inputs with their limits and the pre- and postactuation windows, actuator
positions, deflection, and the drive voltage when the document carries it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from html import escape
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from flexinv.solvers.result import InversionResult

__all__ = ["Band", "Chart", "Limit", "Series", "chart", "motion_window", "result_charts"]

#: most points drawn of one series (a 4001-sample result is thinned to about this many)
MAX_POINTS = 1200
#: stroke colours of the series, in order (colour-blind safe)
COLOURS = ("#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9")
#: the change of a signal [fraction of its range] taken as "it moves"
MOVE_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Series:
    """One curve: ``x`` and ``y`` of shape (N,), drawn dashed when ``dashed``."""

    label: str
    x: np.ndarray
    y: np.ndarray
    dashed: bool = False


@dataclass(frozen=True)
class Limit:
    """A horizontal line at ``value`` (a limit of the model) with its label."""

    value: float
    label: str


@dataclass(frozen=True)
class Band:
    """A shaded interval [x0, x1] of the x axis (a time window) with its label."""

    x0: float
    x1: float
    label: str
    fill: str = "#f0e442"


@dataclass(frozen=True)
class Chart:
    """A drawn chart: its id (``path``, ``inputs``, ...), title and SVG text."""

    key: str
    title: str
    svg: str


def _thin(x: np.ndarray, y: np.ndarray, most: int = MAX_POINTS) -> tuple[np.ndarray, ...]:
    n = x.size
    if n <= most:
        return x, y
    buckets = max(1, most // 4)
    edges = np.linspace(0, n, buckets + 1).astype(int)
    keep = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b <= a:
            continue
        seg = y[a:b]
        keep += [a, a + int(np.argmin(seg)), a + int(np.argmax(seg)), b - 1]
    idx = np.unique(np.asarray(keep))
    return x[idx], y[idx]


def _nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """About ``count`` round tick values covering [lo, hi]."""
    span = hi - lo
    step = 10 ** math.floor(math.log10(span / count))
    for m in (1, 2, 2.5, 5, 10):
        if span / (m * step) <= count:
            step *= m
            break
    first = math.ceil(lo / step - 1e-9) * step
    ticks, v = [], first
    while v <= hi + 1e-9 * step:
        ticks.append(0.0 if abs(v) < 1e-12 * step else v)
        v += step
    return ticks


def _range(values: list[np.ndarray], extra: list[float]) -> tuple[float, float]:
    finite = [v[np.isfinite(v)] for v in values]
    data = np.concatenate([f for f in finite if f.size] + [np.asarray(extra, float)])
    if data.size == 0:
        return 0.0, 1.0
    lo, hi = float(data.min()), float(data.max())
    if hi - lo < 1e-12 * max(1.0, abs(hi)):
        pad = max(1e-3, abs(hi) * 0.1)
        return lo - pad, hi + pad
    pad = 0.05 * (hi - lo)
    return lo - pad, hi + pad


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def chart(key: str, title: str, xlabel: str, ylabel: str, series: list[Series],
          limits: tuple[Limit, ...] = (), bands: tuple[Band, ...] = (),
          marks: tuple[tuple[float, str], ...] = (), equal: bool = False,
          width: int = 560, height: int = 320) -> Chart:
    """One line chart as an SVG element.

    Parameters
    ----------
    key : str
        The chart's id (the element's ``data-chart``).
    title, xlabel, ylabel : str
        Texts (escaped here).
    series : list of Series
        The curves; each ``polyline`` carries ``data-series`` = its label.
    limits : tuple of Limit
        Horizontal lines (dashed red), each within the y range.
    bands : tuple of Band
        Shaded x intervals (drawn under the curves), each ``rect`` with ``data-band``.
    marks : tuple of (x, label)
        Vertical dotted lines with a label, each ``line`` with ``data-mark``.
    equal : bool
        The same scale on both axes (a path in the plane).
    width, height : int
        Size [px].

    Returns
    -------
    Chart
    """
    left, right, top, bottom = 64, 16, 28, 44
    pw, ph = width - left - right, height - top - bottom
    xlo, xhi = _range([s.x for s in series], [v for b in bands for v in (b.x0, b.x1)]
                      + [m[0] for m in marks])
    ylo, yhi = _range([s.y for s in series], [lim.value for lim in limits])
    if equal:  # widen the narrower span so that one unit is as long on both axes
        sx, sy = (xhi - xlo) / pw, (yhi - ylo) / ph
        if sx > sy:
            mid, half = (ylo + yhi) / 2, sx * ph / 2
            ylo, yhi = mid - half, mid + half
        else:
            mid, half = (xlo + xhi) / 2, sy * pw / 2
            xlo, xhi = mid - half, mid + half

    def px(v):
        return left + (np.asarray(v, float) - xlo) / (xhi - xlo) * pw

    def py(v):
        return top + (yhi - np.asarray(v, float)) / (yhi - ylo) * ph

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="chart" data-chart="{escape(key)}" '
           f'width="{width}" height="{height}" viewBox="0 0 {width} {height}" role="img" '
           f'aria-label="{escape(title)}">',
           f'<title>{escape(title)}</title>',
           f'<text x="{width / 2:.1f}" y="16" text-anchor="middle" font-size="13" '
           f'font-weight="bold">{escape(title)}</text>']
    for b in bands:
        x0, x1 = float(px(max(b.x0, xlo))), float(px(min(b.x1, xhi)))
        out.append(f'<rect data-band="{escape(b.label)}" x="{x0:.1f}" y="{top}" '
                   f'width="{max(x1 - x0, 0.5):.1f}" height="{ph}" fill="{escape(b.fill)}" '
                   f'fill-opacity="0.35"><title>{escape(b.label)}: {_fmt(b.x0)} to '
                   f'{_fmt(b.x1)}</title></rect>')
    for v in _nice_ticks(xlo, xhi):
        x = float(px(v))
        out.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + ph}" '
                   f'stroke="#ddd"/><text x="{x:.1f}" y="{top + ph + 14}" font-size="10" '
                   f'text-anchor="middle">{_fmt(v)}</text>')
    for v in _nice_ticks(ylo, yhi):
        y = float(py(v))
        out.append(f'<line x1="{left}" y1="{y:.1f}" x2="{left + pw}" y2="{y:.1f}" '
                   f'stroke="#ddd"/><text x="{left - 4}" y="{y + 3:.1f}" font-size="10" '
                   f'text-anchor="end">{_fmt(v)}</text>')
    out.append(f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" '
               f'stroke="#888"/>')
    out.append(f'<text x="{left + pw / 2:.1f}" y="{height - 6}" font-size="11" '
               f'text-anchor="middle">{escape(xlabel)}</text>')
    out.append(f'<text transform="translate(14 {top + ph / 2:.1f}) rotate(-90)" '
               f'font-size="11" text-anchor="middle">{escape(ylabel)}</text>')
    for lim in limits:
        y = float(py(lim.value))
        out.append(f'<line data-limit="{escape(lim.label)}" x1="{left}" y1="{y:.1f}" '
                   f'x2="{left + pw}" y2="{y:.1f}" stroke="#c00" stroke-dasharray="6 3"/>'
                   f'<text x="{left + pw - 2}" y="{y - 3:.1f}" font-size="10" fill="#c00" '
                   f'text-anchor="end">{escape(lim.label)}</text>')
    for x_mark, label in marks:
        x = float(px(x_mark))
        out.append(f'<line data-mark="{escape(label)}" x1="{x:.1f}" y1="{top}" x2="{x:.1f}" '
                   f'y2="{top + ph}" stroke="#333" stroke-dasharray="2 2"/>'
                   f'<text x="{x + 3:.1f}" y="{top + 10}" font-size="10">{escape(label)}</text>')
    for k, s in enumerate(series):
        ok = np.isfinite(s.x) & np.isfinite(s.y)
        x, y = _thin(np.asarray(s.x, float)[ok], np.asarray(s.y, float)[ok])
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px(x), py(y), strict=True))
        dash = ' stroke-dasharray="5 3"' if s.dashed else ""
        colour = "#000" if s.dashed else COLOURS[k % len(COLOURS)]
        out.append(f'<polyline data-series="{escape(s.label)}" fill="none" '
                   f'stroke="{colour}" stroke-width="1.5"{dash} points="{pts}"/>')
        ly = top + 14 + 13 * k
        out.append(f'<line x1="{left + 8}" y1="{ly - 4}" x2="{left + 26}" y2="{ly - 4}" '
                   f'stroke="{colour}" stroke-width="2"{dash}/><text x="{left + 30}" '
                   f'y="{ly}" font-size="10">{escape(s.label)}</text>')
    out.append("</svg>")
    return Chart(key, title, "".join(out))


def motion_window(t: np.ndarray, r_desired: np.ndarray) -> tuple[float, float] | None:
    """[first, last] time at which the desired output moves, or None if it never does.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times [s].
    r_desired : ndarray, shape (N, f_o)
        The desired output [m].
    """
    if t.size < 2 or r_desired.size == 0:
        return None
    span = float(np.ptp(r_desired, axis=0).max())
    if span == 0.0:
        return None
    tol = MOVE_TOLERANCE * span
    away_start = np.abs(r_desired - r_desired[0]).max(axis=1) > tol
    away_end = np.abs(r_desired - r_desired[-1]).max(axis=1) > tol
    i0 = max(int(np.argmax(away_start)) - 1, 0)
    i1 = min(len(t) - 1 - int(np.argmax(away_end[::-1])) + 1, len(t) - 1)
    return float(t[i0]), float(t[i1])


def _inputs_start(t: np.ndarray, u: np.ndarray) -> float | None:
    """The first time the inputs leave their initial value (None if they never do)."""
    if t.size < 2 or u.size == 0:
        return None
    dev = np.abs(u - u[0]).max(axis=1)
    if dev.max() == 0.0:
        return None
    return float(t[int(np.argmax(dev > 1e-3 * dev.max()))])


def result_charts(result: InversionResult, limits: dict[str, Any]) -> list[Chart]:
    """The panels of one result, as SVG.

    Parameters
    ----------
    result : InversionResult
        The result (from its document).
    limits : dict
        The model's limits (``current`` [A], ``stroke`` [m], ``voltage`` [V], ...); those
        present are drawn.

    Returns
    -------
    list of Chart
        ``path`` (desired and predicted end-effector), ``inputs`` (currents, the current
        limit, the desired motion's window, the pre- and postactuation windows, where the
        inputs start), ``actuators`` (positions, the stroke), ``deflection`` (the ``qe*``
        coordinates) and, when the diagnostics carry a ``voltage`` (``{"names": [...],
        "values": (N, k) [V], "limit": V}``; the limit by default the model's
        ``voltage``), ``voltage``.
    """
    t, names, diag = result.t, result.names, result.diagnostics
    rd, r = result.r_desired, result.r
    charts = []
    if rd.shape[1] >= 2:
        charts.append(chart("path", "end-effector path", f"{names['r'][0]} [mm]",
                            f"{names['r'][1]} [mm]",
                            [Series("desired r_d", rd[:, 0] * 1e3, rd[:, 1] * 1e3, True),
                             Series("predicted", r[:, 0] * 1e3, r[:, 1] * 1e3)], equal=True))
    elif rd.shape[1] == 1:
        charts.append(chart("path", "end-effector path", "t [s]", f"{names['r'][0]} [mm]",
                            [Series("desired r_d", t, rd[:, 0] * 1e3, True),
                             Series("predicted", t, r[:, 0] * 1e3)]))
    window = motion_window(t, rd)
    bands: list[Band] = []
    marks: list[tuple[float, str]] = []
    if window is not None:
        bands.append(Band(*window, "desired motion", "#cfe3f5"))
        pre, post = diag.get("preactuation_window"), diag.get("postactuation_window")
        if isinstance(pre, (int, float)) and pre > 0:
            bands.append(Band(window[0] - pre, window[0], "preactuation"))
        if isinstance(post, (int, float)) and post > 0:
            bands.append(Band(window[1], window[1] + post, "postactuation", "#e5d3f0"))
    start = _inputs_start(t, result.u)
    if start is not None:
        marks.append((start, "inputs start"))
    cur = limits.get("current")
    lims = (Limit(cur, f"+{cur:g} A"), Limit(-cur, f"-{cur:g} A")) if cur else ()
    charts.append(chart("inputs", "inputs (motor currents)", "t [s]", "current [A]",
                        [Series(n, t, result.u[:, k]) for k, n in enumerate(names["u"])],
                        lims, tuple(bands), tuple(marks)))
    act = [names["q"].index(n) for n in names.get("actuated", []) if n in names["q"]]
    if act:
        stroke = limits.get("stroke")
        lims = ((Limit(stroke[0] * 1e3, "stroke min"), Limit(stroke[1] * 1e3, "stroke max"))
                if isinstance(stroke, list) and len(stroke) == 2 else ())
        charts.append(chart("actuators", "actuator positions", "t [s]", "position [mm]",
                            [Series(names["q"][k], t, result.q[:, k] * 1e3) for k in act],
                            lims, tuple(bands)))
    flex = [k for k, n in enumerate(names["q"]) if n.startswith("qe")]
    if flex:
        charts.append(chart("deflection", "link deflection", "t [s]", "deflection [mm]",
                            [Series(names["q"][k], t, result.q[:, k] * 1e3) for k in flex],
                            bands=tuple(bands)))
    volt = _voltage(diag, t.size)
    if volt is None and result.voltage is not None:  # the result's own signal
        volt = ([f"v_{n}" for n in names["u"]], np.asarray(result.voltage), None)
    if volt is not None:
        vnames, values, vmax = volt
        if vmax is None and isinstance(limits.get("voltage"), (int, float)):
            vmax = float(limits["voltage"])  # the model's supply
        lims = (Limit(vmax, f"+{vmax:g} V"), Limit(-vmax, f"-{vmax:g} V")) if vmax else ()
        charts.append(chart("voltage", "drive voltage", "t [s]", "voltage [V]",
                            [Series(n, t, values[:, k]) for k, n in enumerate(vnames)],
                            lims, tuple(bands)))
    return charts


def _voltage(diag: dict, n: int) -> tuple[list[str], np.ndarray, float | None] | None:
    """The ``voltage`` a document's diagnostics carry, if well formed: names, (N, k), limit."""
    v = diag.get("voltage")
    if not isinstance(v, dict):
        return None
    try:
        values = np.asarray(v.get("values"), dtype=float)
    except (TypeError, ValueError):
        return None
    vnames = v.get("names")
    if (values.ndim != 2 or values.shape[0] != n or not isinstance(vnames, list)
            or len(vnames) != values.shape[1]):
        return None
    limit = v.get("limit")
    return ([str(x) for x in vnames], values,
            float(limit) if isinstance(limit, (int, float)) and limit > 0 else None)

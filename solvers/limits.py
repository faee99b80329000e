"""The operating limits of a result, in one place: every limit's signal and margin.

A result (t, q, q', u) on the rig's sample grid is within the model's limits when, at every
sample and for every drive j (the paper's servo-constrained rig, Sect. 5, with the drive
electrics of Fig. 4):

* ``current``:  |u_j| <= current [A];
* ``voltage``:  |v_j| <= voltage [V], with the voltage the drive must apply,
  v_j = R_j u_j + L_j du_j/dt + kF_j s_j' (winding resistance and inductance of the
  model's ``drives``, back-EMF of the force constant; friction not included);
* ``velocity``: |s_j'| <= velocity [m/s];
* ``stroke``:   stroke_lo <= s_j <= stroke_hi [m];
* ``min_gap``:  s_1 - s_2 >= min_gap [m] (two actuators on one rail);
* ``a1``, ``a2``: the joint angles inside their windows [rad];
* ``hold_stop``: the rig's safe hold, begun at any sample, stops inside the stroke and the
  slider gap. The hold is a coordinated stop: the fastest actuator decelerates at
  :data:`HOLD_DECELERATION`, the others proportionally, so all stop after
  T = max_j |s_j'| / a and actuator j travels s_j' T / 2 (:func:`hold_stop_positions`).

Each limit applies when the model's ``limits`` has it (``hold_stop`` when it has a stroke
or a gap). :func:`limit_signals` gives each limit's value and margin at every sample,
:func:`limit_margins` the closest approach of each (margin, drive, time, value, excess),
:func:`binding_limit` the one closest relative to its scale, :func:`check_limits` the
``limit_exceeded`` refusal naming the limit, the drive, the time and the excess. The
solvers' diagnostics, method ``optimal``'s constraints, ``duration: "minimal"`` and the rig
client's checks before streaming all use these definitions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexinv.schemas.errors import FlexinvError

__all__ = ["HOLD_DECELERATION", "LIMIT_NAMES", "LIMIT_UNITS", "DriveConstants",
           "binding_limit", "check_limits", "describe_limits", "drive_constants",
           "drive_voltage", "hold_stop_positions", "limit_margins", "limit_scale",
           "limit_signals", "limits_of", "position_margins", "time_derivative", "ways_out"]

#: deceleration of the fastest actuator in the rig's safe hold after an underrun or a lost
#: stream [m/s^2]; the others decelerate proportionally so that all stop together (a
#: straight line in actuator space: 1.6 m/s stops within 80 ms and 64 mm, about 2 A on the
#: reference rig)
HOLD_DECELERATION = 20.0

#: every limit, in the order they are reported
LIMIT_NAMES = ("current", "voltage", "velocity", "stroke", "min_gap", "a1", "a2",
               "hold_stop")
#: the limits on the pose alone (what a rest pose must keep)
POSITION_LIMITS = ("stroke", "min_gap", "a1", "a2")
#: the unit of each limit's value and margin
LIMIT_UNITS = {"current": "A", "voltage": "V", "velocity": "m/s", "stroke": "m",
               "min_gap": "m", "a1": "rad", "a2": "rad", "hold_stop": "m"}
_WHAT = {
    "current": "|u_j| <= current",
    "voltage": "|R_j u_j + L_j du_j/dt + kF_j s_j'| <= voltage",
    "velocity": "|s_j'| <= velocity",
    "stroke": "stroke[0] <= s_j <= stroke[1]",
    "min_gap": "s_1 - s_2 >= min_gap",
    "a1": "a1 inside its window",
    "a2": "a2 inside its window",
    "hold_stop": "the safe hold begun at any sample (the fastest actuator decelerating at "
                 "this value, the others proportionally) stops inside the stroke and the "
                 "slider gap",
}


def hold_stop_positions(s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Where the safe hold would stop if it began at actuator positions ``s`` moving at
    ``v`` (the module docstring).

    Parameters
    ----------
    s, v : ndarray, shape (N, f_a) or (f_a,)
        Actuator positions [m] and velocities [m/s].

    Returns
    -------
    ndarray, the shape of ``s``
        The stop positions [m].
    """
    s, v = np.asarray(s, dtype=float), np.asarray(v, dtype=float)
    if v.ndim != 2 or v.shape[1] == 0 or s.shape != v.shape:
        t_stop = np.abs(v).max(axis=-1, keepdims=True) / HOLD_DECELERATION
        return s + 0.5 * v * t_stop
    # column by column over the samples (the same operations: numpy's reductions and
    # broadcasts along a short last axis loop per sample)
    speed = np.abs(v[:, 0])
    for j in range(1, v.shape[1]):
        np.maximum(speed, np.abs(v[:, j]), out=speed)
    t_stop = speed / HOLD_DECELERATION
    out = np.empty(v.shape)
    for j in range(v.shape[1]):
        np.multiply(0.5 * v[:, j], t_stop, out=out[:, j])
        out[:, j] += s[:, j]
    return out


@dataclass(frozen=True)
class DriveConstants:
    """The electrics of the drives, per input j (arrays of shape (f_a,)).

    Attributes
    ----------
    R : ndarray
        Winding resistance [Ohm] (0 when the model has no ``drives``).
    L : ndarray
        Winding inductance [H] (0 when the model has no ``drives``).
    kF : ndarray
        Force constant [N/A], the actuated row of the input matrix B (Eq. 2); the back-EMF
        constant [V s/m] of the same motor.
    """

    R: np.ndarray
    L: np.ndarray
    kF: np.ndarray


def drive_constants(model: Any) -> DriveConstants:
    """R, L (the model's ``drives``) and kF (its input matrix) per input."""
    act, n = model.actuated, model.n_u
    kF = np.array([float(model.B_const[act[j], j]) for j in range(n)])
    drives = model.drives or {"R": [0.0] * n, "L": [0.0] * n}
    return DriveConstants(np.asarray(drives["R"], dtype=float),
                          np.asarray(drives["L"], dtype=float), kF)


def drive_voltage(model: Any, t: np.ndarray, qd: np.ndarray, u: np.ndarray,
                  R: Any = None, L: Any = None) -> np.ndarray:
    """The voltage each drive must apply, v_j = R_j u_j + L_j du_j/dt + kF_j s_j'.

    Parameters
    ----------
    model : Model
    t : ndarray, shape (N,)
        Sample times [s] (du/dt by second-order differences on them).
    qd : ndarray, shape (N, f)
        Chain velocities (the actuated ones are s').
    u : ndarray, shape (N, f_a)
        Motor currents [A].
    R, L : float or ndarray, optional
        Resistance [Ohm] and inductance [H] instead of the model's ``drives``.

    Returns
    -------
    ndarray, shape (N, f_a)
        The voltages [V].
    """
    dc = drive_constants(model)
    R = dc.R if R is None else np.asarray(R, dtype=float)
    L = dc.L if L is None else np.asarray(L, dtype=float)
    t, u = np.asarray(t, dtype=float), np.asarray(u, dtype=float)
    dudt = time_derivative(u, t) if t.size > 1 else np.zeros_like(u)
    qd = np.asarray(qd, dtype=float)
    n_u = dc.kF.size
    if u.ndim != 2 or u.shape[1] != n_u or R.ndim > 1 or L.ndim > 1:
        return R * u + L * dudt + dc.kF * qd[:, model.actuated]
    # drive by drive over the samples: the same operations as the broadcast over the drives
    R, L = np.broadcast_to(R, (n_u,)), np.broadcast_to(L, (n_u,))
    out = np.empty(u.shape)
    for j, k in enumerate(model.actuated):
        col = out[:, j]
        np.multiply(R[j], u[:, j], out=col)
        col += L[j] * dudt[:, j]
        col += dc.kF[j] * qd[:, k]
    return out


def time_derivative(u: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``numpy.gradient(u, t, axis=0)``: second-order differences inside, first-order at the
    ends, on the sample times ``t`` (N >= 2,), with the same operations column by column
    (loops over the samples rather than over the few columns of each sample).

    Parameters
    ----------
    u : ndarray, shape (N, k)
    t : ndarray, shape (N,)

    Returns
    -------
    ndarray, shape (N, k)
    """
    u = np.asarray(u, dtype=float)
    if u.ndim != 2:
        return np.gradient(u, t, axis=0)
    dx = np.diff(t)
    out = np.empty_like(u)
    if (dx == dx[0]).all():  # as numpy: constant spacing by the simpler formula
        dx_0 = dx_n = dx[0]
        for j in range(u.shape[1]):
            out[1:-1, j] = (u[2:, j] - u[:-2, j]) / (2. * dx_0)
    else:
        dx1, dx2 = dx[:-1], dx[1:]
        a = -(dx2) / (dx1 * (dx1 + dx2))
        b = (dx2 - dx1) / (dx1 * dx2)
        c = dx1 / (dx2 * (dx1 + dx2))
        for j in range(u.shape[1]):
            out[1:-1, j] = a * u[:-2, j] + b * u[1:-1, j] + c * u[2:, j]
        dx_0, dx_n = dx[0], dx[-1]
    out[0] = (u[1] - u[0]) / dx_0
    out[-1] = (u[-1] - u[-2]) / dx_n
    return out


def limits_of(model: Any) -> tuple[str, ...]:
    """The names of the limits that apply to ``model`` (:data:`LIMIT_NAMES` order)."""
    lim = model.limits
    two = len(model.actuated) == 2
    out = []
    for name in LIMIT_NAMES:
        if name in ("a1", "a2"):
            ok = name in lim and name in model.q_names
        elif name == "min_gap":
            ok = name in lim and two
        elif name == "hold_stop":
            ok = "stroke" in lim or ("min_gap" in lim and two)
        else:
            ok = name in lim
        if ok:
            out.append(name)
    return tuple(out)


def limit_scale(model: Any, name: str) -> float:
    """The size of a limit that normalizes its margin: the limit value, the width of a
    window (the stroke's for ``hold_stop``)."""
    if name == "hold_stop":
        name = "stroke" if "stroke" in model.limits else "min_gap"
    lim = model.limits[name]
    if isinstance(lim, (list, tuple)):
        return float(lim[1] - lim[0])
    return float(lim)


def limit_signals(model: Any, t: np.ndarray, q: np.ndarray, qd: np.ndarray, u: np.ndarray,
                  voltage: np.ndarray | None = None) -> dict[str, dict[str, Any]]:
    """Every limit's value and margin at every sample.

    Parameters
    ----------
    model : Model
    t : ndarray, shape (N,)
        Sample times [s].
    q, qd : ndarray, shape (N, f)
        Chain coordinates and velocities.
    u : ndarray, shape (N, f_a)
        Motor currents [A].
    voltage : ndarray, shape (N, f_a), optional
        :func:`drive_voltage` of these samples [V], when the caller has it already.

    Returns
    -------
    dict
        limit name -> ``{"value": (N, k), "margin": (N, k), "drives": k names}``: the
        signal the limit acts on (|u|, |v|, |s'|, s, s_1 - s_2, the angle, the hold's stop
        position or stop gap) and its distance to the limit (negative: violated), per
        drive or coordinate; ``voltage`` also ``"signal"``, the signed voltages (N, f_a).
    """
    lim = model.limits
    act = list(model.actuated)
    act_names = [model.q_names[k] for k in act]
    q, qd, u = (np.asarray(x, dtype=float) for x in (q, qd, u))
    s, sd = _columns(q, act), _columns(qd, act)
    out: dict[str, dict[str, Any]] = {}
    names = limits_of(model)

    def window(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
        return np.minimum(x - lo, hi - x)

    if "current" in names:
        a = np.abs(u)
        out["current"] = {"value": a, "margin": float(lim["current"]) - a,
                          "drives": list(model.u_names)}
    if "voltage" in names:
        v = drive_voltage(model, t, qd, u) if voltage is None else voltage
        a = np.abs(v)
        out["voltage"] = {"value": a, "margin": float(lim["voltage"]) - a,
                          "drives": list(model.u_names), "signal": v}
    if "velocity" in names:
        a = np.abs(sd)
        out["velocity"] = {"value": a, "margin": float(lim["velocity"]) - a,
                           "drives": act_names}
    if "stroke" in names:
        lo, hi = lim["stroke"]
        out["stroke"] = {"value": s, "margin": window(s, lo, hi), "drives": act_names}
    gap_name = f"{act_names[0]}-{act_names[1]}" if len(act) == 2 else ""
    if "min_gap" in names:
        g = s[:, :1] - s[:, 1:2]
        out["min_gap"] = {"value": g, "margin": g - float(lim["min_gap"]),
                          "drives": [gap_name]}
    for name in ("a1", "a2"):
        if name in names:
            lo, hi = lim[name]
            x = _columns(q, [model.q_names.index(name)])
            out[name] = {"value": x, "margin": window(x, lo, hi), "drives": [name]}
    if "hold_stop" in names:
        stop = hold_stop_positions(s, sd)
        values, margins, who = [], [], []
        if "stroke" in lim:
            lo, hi = lim["stroke"]
            values.append(stop)
            margins.append(window(stop, lo, hi))
            who += act_names
        if "min_gap" in names:
            g = stop[:, :1] - stop[:, 1:2]
            values.append(g)
            margins.append(g - float(lim["min_gap"]))
            who.append(gap_name)
        out["hold_stop"] = {"value": _hstack(values), "margin": _hstack(margins),
                            "drives": who}
    return out


def _columns(x: np.ndarray, cols: list[int]) -> np.ndarray:
    """``x[:, cols]`` as a C-contiguous array, copied column by column (fancy indexing or
    ``numpy.take`` along the short axis of a strided (N, k) view loops per sample)."""
    out = np.empty((x.shape[0], len(cols)))
    for j, c in enumerate(cols):
        out[:, j] = x[:, c]
    return out


def _hstack(blocks: list[np.ndarray]) -> np.ndarray:
    """``numpy.hstack`` of (N, k_i) blocks, column by column."""
    out = np.empty((blocks[0].shape[0], sum(b.shape[1] for b in blocks)))
    j = 0
    for b in blocks:
        for i in range(b.shape[1]):
            out[:, j] = b[:, i]
            j += 1
    return out


def limit_margins(model: Any, t: np.ndarray, q: np.ndarray, qd: np.ndarray, u: np.ndarray,
                  voltage: np.ndarray | None = None) -> dict[str, dict[str, Any]]:
    """The closest approach to each limit over the result (negative margin: violated).

    Parameters as :func:`limit_signals`.

    Returns
    -------
    dict
        limit name -> ``{"margin", "time", "drive", "value", "limit", "excess", "unit"}``:
        the smallest margin (limit units), the sample time where it occurs [s], the drive or
        coordinate, the signal's value there, the limit, ``max(0, -margin)``, the unit.
    """
    t = np.asarray(t, dtype=float)
    out: dict[str, dict[str, Any]] = {}
    for name, sig in limit_signals(model, t, q, qd, u, voltage).items():
        m = sig["margin"]
        if m.size == 0:
            continue
        k, j = np.unravel_index(int(np.argmin(m)), m.shape)
        margin = float(m[k, j])
        limit = HOLD_DECELERATION if name == "hold_stop" else model.limits[name]
        out[name] = {"margin": margin, "time": float(t[k]), "drive": sig["drives"][j],
                     "value": float(sig["value"][k, j]),
                     "limit": list(limit) if isinstance(limit, (list, tuple)) else limit,
                     "excess": max(0.0, -margin), "unit": LIMIT_UNITS[name]}
    return out


def position_margins(model: Any, q: np.ndarray) -> dict[str, np.ndarray]:
    """The margin of each pose to each position limit (:data:`POSITION_LIMITS`), the
    smallest over the drives or coordinates: :func:`limit_signals` at rest (zero speed and
    current); negative: outside.

    Parameters
    ----------
    model : Model
    q : ndarray, shape (N, f)
        Chain coordinates.

    Returns
    -------
    dict
        Limit name (``stroke`` [m], ``min_gap`` [m], ``a1``, ``a2`` [rad]) -> margins (N,).
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    rest = np.zeros_like(q)
    signals = limit_signals(model, np.arange(q.shape[0], dtype=float), q, rest,
                            np.zeros((q.shape[0], model.n_u)))
    return {name: signals[name]["margin"].min(axis=1) for name in POSITION_LIMITS
            if name in signals}


def binding_limit(model: Any, margins: dict[str, dict[str, Any]]) -> tuple[float, str]:
    """(g, name): the smallest margin relative to its limit's scale
    (:func:`limit_scale`), and its limit; (inf, "") without limits."""
    if not margins:
        return math.inf, ""
    name = min(margins, key=lambda k: margins[k]["margin"] / limit_scale(model, k))
    return margins[name]["margin"] / limit_scale(model, name), name


def ways_out(method: str | None) -> str:
    """The two ways out of a ``limit_exceeded`` that ``method`` has (none for ``optimal``,
    whose limits are its constraints)."""
    if method == "optimal":
        return ""
    return ('; within the limits: method "optimal" gives the closest feasible feedforward, '
            'options.duration "minimal" the shortest duration of this path')


def _describe_limit(model: Any, name: str) -> str:
    if name == "hold_stop":
        return f"hold_stop (safe hold at {HOLD_DECELERATION:g} m/s^2)"
    return f"{name} limit {model.limits[name]} {LIMIT_UNITS[name]}"


def check_limits(model: Any, margins: dict[str, dict[str, Any]], method: str | None = None,
                 who: str = "the result") -> None:
    """Refuse margins of which one is negative (the first violated limit in
    :data:`LIMIT_NAMES` order; the message lists the others).

    Parameters
    ----------
    model : Model
    margins : dict
        :func:`limit_margins` of the result.
    method : str, optional
        The method that computed it: the message suggests method ``optimal`` and
        ``duration: "minimal"`` unless it is ``optimal``.
    who : str
        How the message names the result.

    Raises
    ------
    FlexinvError
        ``limit_exceeded`` at ``/trajectory``, naming the limit, the drive, the time and
        the excess; ``details``: ``limit``, ``drive``, ``value`` (the limit), ``signal``
        (the signal's value there), ``excess``, ``unit``, ``time``.
    """
    violated = {k: m for k, m in margins.items() if m["margin"] < 0}
    if not violated:
        return
    name = next(k for k in LIMIT_NAMES if k in violated)
    m = violated[name]
    unit = LIMIT_UNITS[name]
    others = [k for k in LIMIT_NAMES if k in violated and k != name]
    also = f" (also exceeded: {', '.join(others)})" if others else ""
    raise FlexinvError(
        "limit_exceeded",
        f"{who} exceeds the {_describe_limit(model, name)} at drive {m['drive']} by "
        f"{m['excess']:.4g} {unit} at t = {m['time']:.4f} s{also}{ways_out(method)}",
        "/trajectory",
        {"limit": name, "drive": m["drive"], "value": m["limit"], "signal": m["value"],
         "excess": m["excess"], "unit": unit, "time": m["time"],
         "exceeded": [k for k in LIMIT_NAMES if k in violated]})


def describe_limits(model: Any) -> list[dict[str, Any]]:
    """Every limit that applies to ``model``: ``{"limit", "value", "unit", "check"}``
    (``hold_stop``'s value is the hold's deceleration [m/s^2])."""
    out = []
    for name in limits_of(model):
        value = HOLD_DECELERATION if name == "hold_stop" else model.limits[name]
        out.append({"limit": name, "value": list(value) if isinstance(value, (list, tuple))
                    else value, "unit": "m/s^2" if name == "hold_stop" else LIMIT_UNITS[name],
                    "check": _WHAT[name]})
    return out

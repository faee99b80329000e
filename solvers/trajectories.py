"""Desired end-effector trajectories r_d(t) and their time derivatives.

A task document carries its desired output trajectory as the member ``trajectory``, a dict
whose ``kind`` selects one of :data:`TRAJECTORY_KINDS`:

* ``line``: straight line, rest-to-rest path profile ``poly7`` (C3) or ``quintic`` (C2);
* ``arc`` / ``circle``: circular arc or full turns about a centre (two outputs only);
* ``rest``: constant pose;
* ``sequence``: segments (line, rest, arc, circle) chained end to start;
* ``samples``: sampled r(t), interpolated by a clamped quintic spline;
* ``waypoints``: minimum-jerk interpolation of waypoints with optional speed and
  acceleration bounds, by a QP solved with OSQP.

Every trajectory is at rest outside ``t_motion`` and is evaluated vectorized::

    traj = trajectory_from_document(task["trajectory"], n_out=2)
    d = traj.evaluate(t, order=2)     # (3, N, 2): r_d, r_d', r_d''

Units are SI: positions in m (or whatever unit the model's outputs use), times in s, angles
in rad. Invalid documents raise :class:`~flexinv.schemas.errors.FlexinvError` with code
``invalid_task`` and a JSON pointer to the offending member.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import osqp
import scipy.sparse as sparse
from scipy.interpolate import BSpline, make_interp_spline
from scipy.sparse.linalg import splu

from flexinv.schemas.errors import FlexinvError

__all__ = [
    "MAX_ORDER",
    "PROFILES",
    "TRAJECTORY_KINDS",
    "ArcTrajectory",
    "CircleTrajectory",
    "DesiredTrajectory",
    "LineTrajectory",
    "RestTrajectory",
    "SampledTrajectory",
    "SequenceTrajectory",
    "WaypointTrajectory",
    "samples_from_csv",
    "trajectory_from_document",
]

log = logging.getLogger(__name__)

#: Highest time derivative :meth:`DesiredTrajectory.evaluate` returns.
MAX_ORDER = 4

#: Path profiles sigma(tau) on [0, 1] as polynomial coefficients, lowest power first.
#: Both are rest-to-rest; poly7 also has zero jerk at the ends (C3 when clipped).
PROFILES: dict[str, np.ndarray] = {
    "poly7": np.array([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0]),
    "quintic": np.array([0.0, 0.0, 0.0, 10.0, -15.0, 6.0]),
}
_DEFAULT_PROFILE = "poly7"

#: Spline degree of ``samples`` and of the interpolant of ``waypoints``: quintic, so the
#: clamped ends (zero velocity and acceleration) make r_d C2 across the rest boundaries.
SPLINE_DEGREE = 5
_CLAMPED = ([(1, 0.0), (2, 0.0)], [(1, 0.0), (2, 0.0)])

#: Tolerance on the radius / start angle a sequence arc segment may state explicitly.
_ARC_TOL = 1e-6


# --------------------------------------------------------------------------- validation


def _fail(message: str, path: str, **details: Any) -> FlexinvError:
    return FlexinvError("invalid_task", message, path, details or None)


def _check_keys(doc: Any, required: set[str], optional: set[str], path: str, what: str) -> None:
    if not isinstance(doc, Mapping):
        raise _fail(f"{what} must be an object, got {type(doc).__name__}", path)
    for key in doc:
        if key not in required and key not in optional:
            known = ", ".join(sorted(required | optional))
            raise _fail(f"unknown key {key!r} in {what} (allowed: {known})", f"{path}/{key}")
    for key in sorted(required):
        if key not in doc:
            raise _fail(f"{what} lacks the required key {key!r}", f"{path}/{key}")


def _number(value: Any, path: str, name: str) -> float:
    # bool is an int subclass; a JSON true is never a meant number
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise _fail(f"{name} must be a number, got {value!r}", path)
    x = float(value)
    if not math.isfinite(x):
        raise _fail(f"{name} must be finite, got {value!r}", path)
    return x


def _positive(value: Any, path: str, name: str) -> float:
    x = _number(value, path, name)
    if x <= 0.0:
        raise _fail(f"{name} must be positive, got {x!r}", path)
    return x


def _vector(value: Any, n: int, path: str, name: str) -> np.ndarray:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise _fail(f"{name} must be a list of {n} numbers, got {value!r}", path)
    if len(value) != n:
        raise _fail(
            f"{name} must have {n} entries (one per model output), got {len(value)}: {value!r}",
            path,
        )
    return np.array([_number(v, f"{path}/{i}", f"{name}[{i}]") for i, v in enumerate(value)])


def _times(value: Any, path: str, name: str, minimum: int) -> np.ndarray:
    """Strictly increasing finite times, at least ``minimum`` of them."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise _fail(f"{name} must be a list of numbers, got {type(value).__name__}", path)
    if len(value) < minimum:
        raise _fail(f"{name} needs at least {minimum} entries, got {len(value)}", path)
    t = np.array([_number(v, f"{path}/{i}", f"{name}[{i}]") for i, v in enumerate(value)])
    bad = np.flatnonzero(np.diff(t) <= 0.0)
    if bad.size:
        i = int(bad[0]) + 1
        raise _fail(
            f"{name} must be strictly increasing: {name}[{i}] = {float(t[i])!r} is not greater "
            f"than {name}[{i - 1}] = {float(t[i - 1])!r}",
            f"{path}/{i}",
        )
    return t


def _rows(value: Any, n_rows: int, n_out: int, path: str, name: str) -> np.ndarray:
    """(n_rows, n_out) array; for one output a flat list of numbers is accepted too."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise _fail(f"{name} must be a list of {n_rows} rows, got {type(value).__name__}", path)
    if len(value) != n_rows:
        raise _fail(f"{name} must have {n_rows} rows (one per time), got {len(value)}", path)
    out = np.empty((n_rows, n_out))
    for i, row in enumerate(value):
        if n_out == 1 and not isinstance(row, Sequence | np.ndarray):
            row = [row]
        out[i] = _vector(row, n_out, f"{path}/{i}", f"{name}[{i}]")
    return out


def _profile_name(doc: Mapping, path: str) -> str:
    name = doc.get("profile", _DEFAULT_PROFILE)
    if name not in PROFILES:
        raise _fail(
            f"unknown profile {name!r} (known: {', '.join(sorted(PROFILES))})", f"{path}/profile"
        )
    return name


def _need_planar(n_out: int, kind: str, path: str) -> None:
    if n_out != 2:
        raise _fail(
            f"a {kind!r} trajectory needs a model with 2 outputs, this one has {n_out}",
            f"{path}/kind",
        )


def _bound(value: Any, n_out: int, path: str, name: str) -> np.ndarray:
    """A positive bound given as one number or one per output -> (n_out,)."""
    if isinstance(value, Sequence | np.ndarray) and not isinstance(value, str | bytes):
        vec = _vector(value, n_out, path, name)
        for i, v in enumerate(vec):
            if v <= 0.0:
                raise _fail(f"{name}[{i}] must be positive, got {float(v)!r}", f"{path}/{i}")
        return vec
    return np.full(n_out, _positive(value, path, name))


# --------------------------------------------------------------------------- helpers


def _as_times(t: Any) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(t, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f"t must be a scalar or have shape (N,), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"t must be finite, got {arr[~np.isfinite(arr)][:3]!r}")
    return arr


def _check_order(order: int) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer):
        raise ValueError(f"order must be an integer, got {order!r}")
    if not 0 <= order <= MAX_ORDER:
        raise ValueError(f"order must be in [0, {MAX_ORDER}], got {order}")
    return int(order)


def profile_derivatives(profile: str, tau: np.ndarray, order: int) -> np.ndarray:
    """Path profile sigma(tau) and its tau-derivatives, held at rest outside [0, 1].

    Parameters
    ----------
    profile : str
        One of :data:`PROFILES`.
    tau : ndarray, shape (N,)
        Normalized time (t - t_start) / duration, not yet clipped.
    order : int
        Highest derivative.

    Returns
    -------
    ndarray, shape (order + 1, N)
        ``[sigma, dsigma/dtau, ...]``; 0 before, 1 after, derivatives 0 outside [0, 1].
    """
    coef = np.polynomial.Polynomial(PROFILES[profile])
    inside = (tau >= 0.0) & (tau <= 1.0)
    tc = np.clip(tau, 0.0, 1.0)
    out = np.empty((order + 1, tau.size))
    out[0] = coef(tc)
    # exact values off the interval: the polynomial at 0 and 1 is 0 and 1 only up to rounding
    out[0, tau <= 0.0] = 0.0
    out[0, tau >= 1.0] = 1.0
    for k in range(1, order + 1):
        coef = coef.deriv()
        out[k] = np.where(inside, coef(tc), 0.0)
    return out


def _timed_profile(
    profile: str, t: np.ndarray, t_start: float, duration: float, order: int
) -> np.ndarray:
    """s(t) = sigma((t - t_start) / duration) and its time derivatives, shape (order+1, N)."""
    out = profile_derivatives(profile, (t - t_start) / duration, order)
    out[1:] /= duration ** np.arange(1, order + 1)[:, None]
    return out


def _bell(x: list[np.ndarray], k: int) -> np.ndarray:
    """Complete Bell polynomial B_k(x_1, ..., x_k) (Faa di Bruno for exp(i phi(t)))."""
    if k == 1:
        return x[0]
    if k == 2:
        return x[0] ** 2 + x[1]
    if k == 3:
        return x[0] ** 3 + 3.0 * x[0] * x[1] + x[2]
    if k == 4:
        return x[0] ** 4 + 6.0 * x[0] ** 2 * x[1] + 4.0 * x[0] * x[2] + 3.0 * x[1] ** 2 + x[3]
    raise ValueError(f"derivative order {k} > {MAX_ORDER}")


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


# --------------------------------------------------------------------------- base class


class DesiredTrajectory:
    """A desired output trajectory r_d(t), at rest outside ``t_motion``.

    Attributes
    ----------
    kind : str
        The document's ``kind``.
    n_out : int
        Number of outputs (2 for the planar robot, 1 for the cart).
    t_motion : tuple of float
        (first, last) time in s at which r_d may move; outside it r_d is constant.
    start_pose : ndarray, shape (n_out,)
        r_d before ``t_motion[0]``.
    end_pose : ndarray, shape (n_out,)
        r_d after ``t_motion[1]``.
    """

    kind: ClassVar[str] = ""
    n_out: int
    t_motion: tuple[float, float]
    start_pose: np.ndarray
    end_pose: np.ndarray

    def evaluate(self, t: Any, order: int = 2) -> np.ndarray:
        """r_d and its time derivatives at the times ``t``.

        Parameters
        ----------
        t : float or array_like, shape (N,)
            Times in s, any values (r_d is at rest outside ``t_motion``).
        order : int, default 2
            Highest derivative, 0 to :data:`MAX_ORDER`. Derivatives above the trajectory's
            smoothness (jerk of ``quintic``, snap of ``poly7``) are the one-sided values and
            jump at the ends of the motion.

        Returns
        -------
        ndarray, shape (order + 1, N, n_out)
            ``[r_d, r_d', r_d'', ...]`` in m, m/s, m/s^2, ...; a scalar ``t`` gives N = 1.
        """
        return self._evaluate(_as_times(t), _check_order(order))

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        raise NotImplementedError

    def _at_rest_outside(self, t: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
        """The output array with the rest poses filled in before and after ``t_motion``
        (derivatives zero there), and the mask of the times inside the motion."""
        out = np.zeros((order + 1, t.size, self.n_out))
        t0, t1 = self.t_motion
        out[0, t < t0] = self.start_pose
        out[0, t > t1] = self.end_pose
        return out, (t >= t0) & (t <= t1)

    def to_document(self) -> dict:
        """The normalized JSON-able document (floats, defaults filled in)."""
        raise NotImplementedError

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> DesiredTrajectory:
        """Validate ``doc`` (its ``kind`` already matched) and build the trajectory."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_out={self.n_out}, t_motion={self.t_motion})"


# --------------------------------------------------------------------------- primitives


class RestTrajectory(DesiredTrajectory):
    """Constant pose ``{"kind": "rest", "position": [..]}``.

    It never moves; ``t_motion`` is the empty interval (0, 0).
    """

    kind = "rest"

    def __init__(self, position: Sequence[float]):
        self.position = np.asarray(position, dtype=float).copy()
        self.n_out = self.position.size
        self.t_motion = (0.0, 0.0)
        self.start_pose = self.position.copy()
        self.end_pose = self.position.copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        out = np.zeros((order + 1, t.size, self.n_out))
        out[0] = self.position
        return out

    def to_document(self) -> dict:
        return {"kind": "rest", "position": _floats(self.position)}

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> RestTrajectory:
        _check_keys(doc, {"kind", "position"}, set(), path, "a rest trajectory")
        return cls(_vector(doc["position"], n_out, f"{path}/position", "position"))


class LineTrajectory(DesiredTrajectory):
    """Straight line r = start + (end - start) sigma(tau), tau = (t - t_start) / duration.

    Parameters
    ----------
    start, end : array_like, shape (n_out,)
        End points in m.
    t_start : float
        Start of the motion in s.
    duration : float
        Length of the motion in s, positive.
    profile : str
        ``poly7`` or ``quintic`` (:data:`PROFILES`).
    """

    kind = "line"

    def __init__(self, start, end, t_start: float, duration: float, profile: str = "poly7"):
        self.start = np.asarray(start, dtype=float).copy()
        self.end = np.asarray(end, dtype=float).copy()
        self.t_start = float(t_start)
        self.duration = float(duration)
        self.profile = profile
        self.n_out = self.start.size
        self.t_motion = (self.t_start, self.t_start + self.duration)
        self.start_pose = self.start.copy()
        self.end_pose = self.end.copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        s = _timed_profile(self.profile, t, self.t_start, self.duration, order)
        out = s[:, :, None] * (self.end - self.start)
        out[0] += self.start
        return out

    def to_document(self) -> dict:
        return {
            "kind": "line",
            "start": _floats(self.start),
            "end": _floats(self.end),
            "t_start": self.t_start,
            "duration": self.duration,
            "profile": self.profile,
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> LineTrajectory:
        _check_keys(
            doc, {"kind", "start", "end", "duration"}, {"t_start", "profile"}, path,
            "a line trajectory",
        )
        return cls(
            _vector(doc["start"], n_out, f"{path}/start", "start"),
            _vector(doc["end"], n_out, f"{path}/end", "end"),
            _number(doc.get("t_start", 0.0), f"{path}/t_start", "t_start"),
            _positive(doc["duration"], f"{path}/duration", "duration"),
            _profile_name(doc, path),
        )


class ArcTrajectory(DesiredTrajectory):
    """Circular arc r = center + radius (cos phi, sin phi), two outputs.

    phi = angle_start + (angle_end - angle_start) sigma(tau), tau = (t - t_start) / duration;
    angle_end < angle_start runs clockwise.

    Parameters
    ----------
    center : array_like, shape (2,)
        Centre in m.
    radius : float
        Radius in m, positive.
    angle_start, angle_end : float
        Path angles in rad at the start and the end of the motion.
    t_start, duration : float
        Start and length of the motion in s (duration positive).
    profile : str
        ``poly7`` or ``quintic``.
    """

    kind = "arc"

    def __init__(
        self, center, radius: float, angle_start: float, angle_end: float, t_start: float,
        duration: float, profile: str = "poly7",
    ):
        self.center = np.asarray(center, dtype=float).copy()
        self.radius = float(radius)
        self.angle_start = float(angle_start)
        self.angle_end = float(angle_end)
        self.t_start = float(t_start)
        self.duration = float(duration)
        self.profile = profile
        self.n_out = 2
        self.t_motion = (self.t_start, self.t_start + self.duration)
        self.start_pose = self._point(self.angle_start)
        self.end_pose = self._point(self.angle_end)

    def _point(self, phi: float) -> np.ndarray:
        return self.center + self.radius * np.array([math.cos(phi), math.sin(phi)])

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        s = _timed_profile(self.profile, t, self.t_start, self.duration, order)
        sweep = self.angle_end - self.angle_start
        w = np.exp(1j * (self.angle_start + sweep * s[0]))
        # d^k/dt^k exp(i phi) = exp(i phi) B_k(i phi', ..., i phi^(k))
        x = [1j * sweep * s[k] for k in range(1, order + 1)]
        out = np.empty((order + 1, t.size, 2))
        z = [w] + [w * _bell(x, k) for k in range(1, order + 1)]
        for k, zk in enumerate(z):
            out[k, :, 0] = self.radius * zk.real
            out[k, :, 1] = self.radius * zk.imag
        out[0] += self.center
        return out

    def to_document(self) -> dict:
        return {
            "kind": "arc",
            "center": _floats(self.center),
            "radius": self.radius,
            "angle_start": self.angle_start,
            "angle_end": self.angle_end,
            "t_start": self.t_start,
            "duration": self.duration,
            "profile": self.profile,
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> ArcTrajectory:
        _check_keys(
            doc, {"kind", "center", "radius", "angle_start", "angle_end", "duration"},
            {"t_start", "profile"}, path, "an arc trajectory",
        )
        _need_planar(n_out, "arc", path)
        return cls(
            _vector(doc["center"], 2, f"{path}/center", "center"),
            _positive(doc["radius"], f"{path}/radius", "radius"),
            _number(doc["angle_start"], f"{path}/angle_start", "angle_start"),
            _number(doc["angle_end"], f"{path}/angle_end", "angle_end"),
            _number(doc.get("t_start", 0.0), f"{path}/t_start", "t_start"),
            _positive(doc["duration"], f"{path}/duration", "duration"),
            _profile_name(doc, path),
        )


class CircleTrajectory(ArcTrajectory):
    """Full turns about a centre: an arc with angle_end = angle_start + 2 pi turns.

    ``turns`` may be fractional; negative runs clockwise. Start and end pose coincide for
    whole turns.
    """

    kind = "circle"

    def __init__(
        self, center, radius: float, angle_start: float, t_start: float, duration: float,
        profile: str = "poly7", turns: float = 1.0,
    ):
        self.turns = float(turns)
        super().__init__(
            center, radius, angle_start, angle_start + 2.0 * math.pi * self.turns, t_start,
            duration, profile,
        )

    def to_document(self) -> dict:
        return {
            "kind": "circle",
            "center": _floats(self.center),
            "radius": self.radius,
            "angle_start": self.angle_start,
            "t_start": self.t_start,
            "duration": self.duration,
            "profile": self.profile,
            "turns": self.turns,
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> CircleTrajectory:
        _check_keys(
            doc, {"kind", "center", "radius", "angle_start", "duration"},
            {"t_start", "profile", "turns"}, path, "a circle trajectory",
        )
        _need_planar(n_out, "circle", path)
        return cls(
            _vector(doc["center"], 2, f"{path}/center", "center"),
            _positive(doc["radius"], f"{path}/radius", "radius"),
            _number(doc["angle_start"], f"{path}/angle_start", "angle_start"),
            _number(doc.get("t_start", 0.0), f"{path}/t_start", "t_start"),
            _positive(doc["duration"], f"{path}/duration", "duration"),
            _profile_name(doc, path),
            _turns(doc, path),
        )


def _turns(doc: Mapping, path: str) -> float:
    turns = _number(doc.get("turns", 1.0), f"{path}/turns", "turns")
    if turns == 0.0:
        raise _fail("turns must be nonzero, got 0", f"{path}/turns")
    return turns


# --------------------------------------------------------------------------- sequence

_SEGMENT_KEYS: dict[str, tuple[set[str], set[str]]] = {
    "line": ({"kind", "end", "duration"}, {"profile"}),
    "rest": ({"kind", "duration"}, set()),
    "arc": ({"kind", "center", "angle_end", "duration"}, {"profile", "radius", "angle_start"}),
    "circle": ({"kind", "center", "duration"}, {"profile", "turns", "radius", "angle_start"}),
}


class SequenceTrajectory(DesiredTrajectory):
    """Segments chained end to start from ``start`` at ``t_start``.

    Each segment begins where and when the previous one ended. Segment kinds:

    * ``{"kind": "line", "end", "duration", "profile"?}``
    * ``{"kind": "rest", "duration"}``
    * ``{"kind": "arc", "center", "angle_end", "duration", "profile"?, "radius"?,
      "angle_start"?}``: radius and start angle follow from the current position; if given
      they must agree with it. Without ``angle_start`` the start angle continues the
      previous arc/circle about the same centre (unwrapped), else it is atan2 in (-pi, pi],
      so the sweep is ``angle_end`` minus that.
    * ``{"kind": "circle", "center", "duration", "profile"?, "turns"?, "radius"?,
      "angle_start"?}``: full turns back to the current position.

    Since every segment is rest-to-rest, the sequence is C2 (C3 with poly7 throughout).

    Parameters
    ----------
    start : array_like, shape (n_out,)
        Pose before the first segment, m.
    t_start : float
        Start time of the first segment, s.
    segments : list of DesiredTrajectory
        The moving segments, already placed in time and space; rests are the gaps.
    t_end : float
        End of the last segment (a trailing rest included), s.
    document : dict
        ``{"segments": [...]}``, the normalized segment documents for :meth:`to_document`.
    """

    kind = "sequence"

    def __init__(self, start, t_start: float, segments: list[DesiredTrajectory], t_end: float,
                 document: dict):
        self.start = np.asarray(start, dtype=float).copy()
        self.t_start = float(t_start)
        self.segments = list(segments)
        self.n_out = self.start.size
        self.t_end = float(t_end)
        self._document = document
        if self.segments:
            self.t_motion = (self.segments[0].t_motion[0], self.segments[-1].t_motion[1])
        else:
            self.t_motion = (self.t_start, self.t_start)
        self.start_pose = self.start.copy()
        self.end_pose = self.segments[-1].end_pose.copy() if self.segments else self.start.copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        # Each segment is constant outside its own interval, so r_d is the start plus the
        # sum of the segments' displacements; no bookkeeping of which segment is active.
        out = np.zeros((order + 1, t.size, self.n_out))
        out[0] = self.start
        for seg in self.segments:
            t0, t1 = seg.t_motion
            out[0, t > t1] += seg.end_pose - seg.start_pose
            inside = (t >= t0) & (t <= t1)
            if np.any(inside):
                part = seg._evaluate(t[inside], order)
                part[0] -= seg.start_pose
                out[:, inside] += part
        return out

    def to_document(self) -> dict:
        return {
            "kind": "sequence",
            "start": _floats(self.start),
            "t_start": self.t_start,
            "segments": [dict(s) for s in self._document["segments"]],
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> SequenceTrajectory:
        _check_keys(doc, {"kind", "start", "segments"}, {"t_start"}, path, "a sequence")
        start = _vector(doc["start"], n_out, f"{path}/start", "start")
        t0 = _number(doc.get("t_start", 0.0), f"{path}/t_start", "t_start")
        segs_doc = doc["segments"]
        if isinstance(segs_doc, str | bytes | Mapping) or not isinstance(segs_doc, Sequence):
            raise _fail(f"segments must be a list, got {type(segs_doc).__name__}",
                        f"{path}/segments")
        if not segs_doc:
            raise _fail("segments must hold at least one segment, got []", f"{path}/segments")
        pos, t, prev_arc = start.copy(), t0, None
        moving: list[DesiredTrajectory] = []
        normalized: list[dict] = []
        for i, seg in enumerate(segs_doc):
            p = f"{path}/segments/{i}"
            if not isinstance(seg, Mapping):
                raise _fail(f"segments[{i}] must be an object, got {type(seg).__name__}", p)
            kind = seg.get("kind")
            if kind not in _SEGMENT_KEYS:
                raise _fail(
                    f"unknown segment kind {kind!r} in segments[{i}] "
                    f"(known: {', '.join(sorted(_SEGMENT_KEYS))})", f"{p}/kind",
                )
            req, opt = _SEGMENT_KEYS[kind]
            _check_keys(seg, req, opt, p, f"a {kind} segment")
            dur = _positive(seg["duration"], f"{p}/duration", f"segments[{i}].duration")
            if kind == "rest":
                normalized.append({"kind": "rest", "duration": dur})
                t += dur
                continue
            profile = _profile_name(seg, p)
            if kind == "line":
                end = _vector(seg["end"], n_out, f"{p}/end", f"segments[{i}].end")
                traj: DesiredTrajectory = LineTrajectory(pos, end, t, dur, profile)
                normalized.append({"kind": "line", "end": _floats(end), "duration": dur,
                                   "profile": profile})
                prev_arc = None
            else:
                _need_planar(n_out, kind, p)
                center = _vector(seg["center"], 2, f"{p}/center", f"segments[{i}].center")
                radius, a0 = _arc_start(seg, pos, center, prev_arc, p, i)
                norm = {"kind": kind, "center": _floats(center)}
                for key in ("radius", "angle_start"):
                    if key in seg:
                        norm[key] = float(seg[key])
                if kind == "arc":
                    a1 = _number(seg["angle_end"], f"{p}/angle_end", f"segments[{i}].angle_end")
                    traj = ArcTrajectory(center, radius, a0, a1, t, dur, profile)
                    norm["angle_end"] = a1
                else:
                    turns = _turns(seg, p)
                    traj = CircleTrajectory(center, radius, a0, t, dur, profile, turns)
                    norm["turns"] = turns
                norm.update(duration=dur, profile=profile)
                normalized.append(norm)
                prev_arc = (center, traj.angle_end)
            moving.append(traj)
            pos = traj.end_pose.copy()
            t += dur
        document = {"segments": normalized}
        return cls(start, t0, moving, t, document)


def _arc_start(seg: Mapping, pos: np.ndarray, center: np.ndarray, prev_arc, p: str, i: int):
    """Radius and start angle of a sequence arc/circle segment from the current position."""
    d = pos - center
    radius = float(np.hypot(d[0], d[1]))
    if radius <= _ARC_TOL:
        raise _fail(
            f"segments[{i}].center {_floats(center)} coincides with the current position "
            f"{_floats(pos)}: the arc would have radius {radius!r}", f"{p}/center",
        )
    if "radius" in seg:
        given = _positive(seg["radius"], f"{p}/radius", f"segments[{i}].radius")
        if abs(given - radius) > _ARC_TOL * max(1.0, radius):
            raise _fail(
                f"segments[{i}].radius = {given!r} is inconsistent with the current position "
                f"{_floats(pos)}, which is {radius!r} from the center {_floats(center)}",
                f"{p}/radius",
            )
    a0 = math.atan2(d[1], d[0])
    if "angle_start" in seg:
        given = _number(seg["angle_start"], f"{p}/angle_start", f"segments[{i}].angle_start")
        gap = math.remainder(given - a0, 2.0 * math.pi)
        if abs(gap) > _ARC_TOL:
            raise _fail(
                f"segments[{i}].angle_start = {given!r} is inconsistent with the current "
                f"position {_floats(pos)}, which lies at angle {a0!r} about the center",
                f"{p}/angle_start",
            )
        a0 = given
    elif prev_arc is not None and np.allclose(prev_arc[0], center, rtol=0.0, atol=_ARC_TOL):
        a0 = prev_arc[1]
    return radius, a0


# --------------------------------------------------------------------------- splines


class _SplineTrajectory(DesiredTrajectory):
    """Common part of the spline-backed kinds: a clamped BSpline on [t[0], t[-1]]."""

    _spline: BSpline

    def _set_spline(self, spline: BSpline, t0: float, t1: float, r0, r1) -> None:
        self._spline = spline
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            self._derivs = [spline] + [spline.derivative(k) for k in range(1, MAX_ORDER + 1)]
        if not all(np.isfinite(d.c).all() for d in self._derivs):
            # overflow inside the spline's arithmetic: the caller names the field
            raise ValueError("the spline or one of its derivatives is not finite")
        self.t_motion = (float(t0), float(t1))
        self.start_pose = np.asarray(r0, dtype=float).copy()
        self.end_pose = np.asarray(r1, dtype=float).copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        out, inside = self._at_rest_outside(t, order)
        if np.any(inside):
            ti = t[inside]
            for k in range(order + 1):
                out[k, inside] = self._derivs[k](ti)
        return out


@contextlib.contextmanager
def _finite_spline(path: str, what: str):
    """Finite input can still overflow in the spline's or the QP's arithmetic (positions of
    1e300 m, nearly equal times): a named refusal instead of a numerical exception."""
    try:
        yield
    except FlexinvError:  # already named (a FlexinvError is a ValueError too)
        raise
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        raise FlexinvError("invalid_task", f"{path}: the {what} give no finite trajectory "
                           f"({exc}); positions or times out of any physical range?",
                           path) from exc


class SampledTrajectory(_SplineTrajectory):
    """Sampled r(t) ``{"kind": "samples", "t": [...], "r": [[...], ...]}``.

    A quintic spline interpolates the samples with zero velocity and acceleration at both
    ends, so r_d is C2 everywhere, r[0] before t[0] and r[-1] after t[-1]. Samples of a
    motion that does not start and end at rest are bent to rest near the ends.

    Parameters
    ----------
    t : array_like, shape (N,)
        Strictly increasing sample times in s, N >= 6.
    r : array_like, shape (N, n_out)
        Samples in m.
    """

    kind = "samples"

    def __init__(self, t, r):
        self.t = np.asarray(t, dtype=float).copy()
        self.r = np.asarray(r, dtype=float).reshape(self.t.size, -1).copy()
        self.n_out = self.r.shape[1]
        spline = make_interp_spline(self.t, self.r, k=SPLINE_DEGREE, bc_type=_CLAMPED)
        self._set_spline(spline, self.t[0], self.t[-1], self.r[0], self.r[-1])

    def to_document(self) -> dict:
        return {"kind": "samples", "t": _floats(self.t), "r": _floats(self.r)}

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> SampledTrajectory:
        _check_keys(doc, {"kind", "t", "r"}, set(), path, "a samples trajectory")
        t = _times(doc["t"], f"{path}/t", "t", SPLINE_DEGREE + 1)
        r = _rows(doc["r"], t.size, n_out, f"{path}/r", "r")
        with _finite_spline(f"{path}/r", "samples"):
            return cls(t, r)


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
                raise _fail(
                    f"{name} line {lineno}: header must be {','.join(expected)!r} for "
                    f"{n_out} output(s), got {','.join(cells)!r}", "/trajectory", line=lineno,
                )
            header_seen = True
            continue
        if len(cells) != n_out + 1:
            raise _fail(
                f"{name} line {lineno}: expected {n_out + 1} values ({','.join(expected)}), "
                f"got {len(cells)}: {','.join(cells)!r}", "/trajectory", line=lineno,
            )
        values = []
        for col, cell in zip(expected, cells, strict=True):
            try:
                v = float(cell)
            except ValueError:
                raise _fail(
                    f"{name} line {lineno}: {col} = {cell!r} is not a number", "/trajectory",
                    line=lineno,
                ) from None
            if not math.isfinite(v):
                raise _fail(f"{name} line {lineno}: {col} = {cell!r} is not finite",
                            "/trajectory", line=lineno)
            values.append(v)
        if t_list and values[0] <= t_list[-1]:
            raise _fail(
                f"{name} line {lineno}: t = {values[0]!r} is not greater than the previous "
                f"time {t_list[-1]!r} (line {last_line})", "/trajectory", line=lineno,
            )
        t_list.append(values[0])
        r_list.append(values[1:])
        last_line = lineno
    if not header_seen:
        raise _fail(f"{name}: no header line {','.join(expected)!r} found", "/trajectory")
    if len(t_list) < SPLINE_DEGREE + 1:
        raise _fail(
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
        raise _fail(f"{name} line {reader.line_num}: {exc}", "/trajectory",
                    line=reader.line_num) from None


def _csv_text(source: str | os.PathLike) -> tuple[str, str]:
    if isinstance(source, str) and ("\n" in source or not os.path.exists(source)):
        if "\n" in source or "," in source:
            return "CSV", source.lstrip("\ufeff")
        raise _fail(f"CSV file {source!r} does not exist", "/trajectory")
    try:
        with open(source, encoding="utf-8-sig", newline="") as fh:
            return f"CSV file {os.fspath(source)!r}", fh.read()
    except OSError as exc:
        raise _fail(f"cannot read CSV file {os.fspath(source)!r}: {exc}", "/trajectory") from exc


# --------------------------------------------------------------------------- waypoints

#: Grid of the waypoint QP: about _QP_NODES nodes over the motion, no finer than _QP_DT_MIN.
#: A 1-2 ms grid would be nicer, but the squared-third-difference Hessian has a condition
#: number growing like N^6, and OSQP (first order) then stalls short of 1e-6 accuracy;
#: 250 nodes solve in well under 0.1 s and the quintic interpolant is smooth between them.
_QP_NODES = 250
_QP_DT_MIN = 1e-3
_QP_MIN_INTERVALS = 8
#: Relative slack of the bounds in the QP, so the quintic interpolant of the grid values,
#: which can overshoot the finite-difference speed slightly, stays within v_max / a_max.
_QP_BOUND_MARGIN = 1e-3
#: Primal residual (unit-range positions) at which a QP stopped by max_iter is still used.
_QP_ACCEPT_RES = 1e-6
_OSQP_SETTINGS = dict(
    verbose=False, eps_abs=1e-9, eps_rel=1e-9, max_iter=20000, polishing=True,
    polish_refine_iter=10,
)


class WaypointTrajectory(_SplineTrajectory):
    """Minimum-jerk motion through waypoints, optionally bounded in speed and acceleration.

    ``{"kind": "waypoints", "times": [...], "positions": [[...], ...], "v_max"?, "a_max"?}``.
    Per output, the positions on a fine grid (about 250 nodes, waypoints on nodes) minimize
    the integral of squared jerk (third divided differences) subject to passing through the
    waypoints, rest at both ends (zero finite-difference velocity and acceleration) and
    ``|v| <= v_max``, ``|a| <= a_max`` by divided differences; a QP solved by OSQP. A
    clamped quintic spline through the grid values is the C2 trajectory.

    Parameters
    ----------
    times : array_like, shape (M,)
        Strictly increasing waypoint times in s, M >= 2.
    positions : array_like, shape (M, n_out)
        Waypoints in m.
    v_max, a_max : array_like, shape (n_out,), optional
        Per-output bounds on |r'| in m/s and |r''| in m/s^2.
    document : dict, optional
        Normalized document; built from the arguments if omitted.
    """

    kind = "waypoints"

    def __init__(self, times, positions, v_max=None, a_max=None, document: dict | None = None):
        self.times = np.asarray(times, dtype=float).copy()
        self.positions = np.asarray(positions, dtype=float).reshape(self.times.size, -1).copy()
        self.n_out = self.positions.shape[1]
        self.v_max = None if v_max is None else np.broadcast_to(v_max, self.n_out).astype(float)
        self.a_max = None if a_max is None else np.broadcast_to(a_max, self.n_out).astype(float)
        self._document = document
        grid, values = self._solve()
        self.grid = grid
        spline = make_interp_spline(grid, values, k=SPLINE_DEGREE, bc_type=_CLAMPED)
        self._set_spline(spline, grid[0], grid[-1], self.positions[0], self.positions[-1])

    def to_document(self) -> dict:
        if self._document is not None:
            return dict(self._document)
        doc: dict[str, Any] = {
            "kind": "waypoints", "times": _floats(self.times),
            "positions": _floats(self.positions),
        }
        if self.v_max is not None:
            doc["v_max"] = _floats(self.v_max)
        if self.a_max is not None:
            doc["a_max"] = _floats(self.a_max)
        return doc

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> WaypointTrajectory:
        _check_keys(doc, {"kind", "times", "positions"}, {"v_max", "a_max"}, path,
                    "a waypoints trajectory")
        times = _times(doc["times"], f"{path}/times", "times", 2)
        positions = _rows(doc["positions"], times.size, n_out, f"{path}/positions", "positions")
        norm: dict[str, Any] = {"kind": "waypoints", "times": _floats(times),
                                "positions": _floats(positions)}
        bounds = {}
        for key in ("v_max", "a_max"):
            if key in doc:
                bounds[key] = _bound(doc[key], n_out, f"{path}/{key}", key)
                # keep the scalar-or-list form the user chose
                norm[key] = (_floats(bounds[key]) if isinstance(doc[key], Sequence)
                             else float(bounds[key][0]))
        _precheck_bounds(times, positions, bounds.get("v_max"), bounds.get("a_max"), path)
        with _finite_spline(f"{path}/positions", "waypoints"):
            return cls(times, positions, bounds.get("v_max"), bounds.get("a_max"), norm)

    # -- the QP

    def _grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Nodes in normalized time [0, 1], piecewise uniform so every waypoint is a node."""
        span = self.times[-1] - self.times[0]
        step = max(_QP_DT_MIN, span / _QP_NODES) / span
        tn = (self.times - self.times[0]) / span
        nodes = [tn[:1]]
        index = [0]
        for a, b in zip(tn[:-1], tn[1:], strict=True):
            n = max(_QP_MIN_INTERVALS, int(round((b - a) / step)))
            nodes.append(np.linspace(a, b, n + 1)[1:])
            index.append(index[-1] + n)
        return np.concatenate(nodes), np.array(index)

    def _solve(self) -> tuple[np.ndarray, np.ndarray]:
        """Grid times in s, shape (n,), and the QP's positions there, shape (n, n_out)."""
        s, wp = self._grid()
        span = self.times[-1] - self.times[0]
        n = s.size
        h = np.diff(s)
        href = float(np.mean(h))
        # divided differences of order 1..3 as sparse operators on the node values
        d1 = sparse.diags(1.0 / h) @ _diff(n)
        d2 = sparse.diags(1.0 / (s[2:] - s[:-2])) @ _diff(n - 1) @ d1
        d3 = sparse.diags(1.0 / (s[3:] - s[:-3])) @ _diff(n - 2) @ d2
        # scaled to O(1) entries: velocity * href, acceleration * href^2, jerk * href^3
        vel = (d1 * href).tocsc()
        acc = (2.0 * d2 * href**2).tocsc()
        jerk = 6.0 * d3 * href**3
        weight = sparse.diags((s[3:] - s[:-3]) / (3.0 * href))
        P = (jerk.T @ weight @ jerk).tocsc()
        pin = sparse.csc_matrix((np.ones(wp.size), (np.arange(wp.size), wp)), shape=(wp.size, n))
        # rest at both ends: zero forward/backward velocity and acceleration
        a_eq = sparse.vstack([pin, vel[[0]], vel[[n - 2]], acc[[0]], acc[[n - 3]]], format="csc")
        kkt = sparse.bmat([[P, a_eq.T], [a_eq, None]], format="csc")
        kkt_lu = splu(kkt)
        blocks = [a_eq]
        if self.v_max is not None:
            blocks.append(vel)
        if self.a_max is not None:
            blocks.append(acc)
        A = sparse.vstack(blocks, format="csc")
        values = np.empty((n, self.n_out))
        for j in range(self.n_out):
            w = self.positions[:, j]
            scale = float(np.ptp(w))
            if scale == 0.0:
                values[:, j] = w[0]
                continue
            y = (w - w[0]) / scale  # unit range keeps the QP well scaled
            b_eq = np.concatenate([y, np.zeros(4)])
            lo, hi = [b_eq], [b_eq]
            if self.v_max is not None:
                vb = self.v_max[j] * (1.0 - _QP_BOUND_MARGIN) * href * span / scale
                lo.append(np.full(n - 1, -vb))
                hi.append(np.full(n - 1, vb))
            if self.a_max is not None:
                ab = self.a_max[j] * (1.0 - _QP_BOUND_MARGIN) * (href * span) ** 2 / scale
                lo.append(np.full(n - 2, -ab))
                hi.append(np.full(n - 2, ab))
            solver = osqp.OSQP()
            solver.setup(sparse.triu(P, format="csc"), np.zeros(n), A, np.concatenate(lo),
                         np.concatenate(hi), **_OSQP_SETTINGS)
            # the equality-only minimum (exact, by the KKT system) is the solution whenever
            # no bound binds, and otherwise a start that spares OSQP most of its iterations
            solver.warm_start(x=kkt_lu.solve(np.concatenate([np.zeros(n), b_eq]))[:n])
            res = solver.solve(raise_error=False)
            self._check_status(res, j)
            x = np.asarray(res.x, dtype=float)
            # the waypoints and the rest nodes exactly, not to the solver tolerance
            x[wp] = y
            x[1] = x[2] = x[0]
            x[-2] = x[-3] = x[-1]
            values[:, j] = w[0] + scale * x
        return self.times[0] + span * s, values

    def _check_status(self, res, j: int) -> None:
        status = res.info.status_val
        st = osqp.SolverStatus
        if status == st.OSQP_SOLVED:
            return
        if status in (st.OSQP_PRIMAL_INFEASIBLE, st.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            raise _infeasible(self.v_max, self.a_max, j, res.info.status)
        if status in (st.OSQP_SOLVED_INACCURATE, st.OSQP_MAX_ITER_REACHED) and (
            res.info.prim_res < _QP_ACCEPT_RES
        ):
            log.warning("waypoint QP of output %d: %s, primal residual %.2e, used", j,
                        res.info.status, res.info.prim_res)
            return
        raise FlexinvError(
            "solver_failed",
            f"the waypoint smoothing QP of output {j} did not converge ({res.info.status} "
            f"after {res.info.iter} OSQP iterations, primal residual {res.info.prim_res:.2e})",
            "/trajectory",
        )


def _diff(m: int) -> sparse.csr_matrix:
    """Forward difference operator, shape (m - 1, m)."""
    return sparse.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m), format="csr")


def _infeasible(v_max, a_max, j: int, why: str) -> FlexinvError:
    parts = []
    if v_max is not None:
        parts.append(f"v_max = {float(v_max[j])!r} m/s")
    if a_max is not None:
        parts.append(f"a_max = {float(a_max[j])!r} m/s^2")
    key = "v_max" if v_max is not None else "a_max"
    return _fail(
        f"the waypoints of output {j} cannot be reached at their times within "
        f"{' and '.join(parts)} ({why}); raise the bound or give the motion more time",
        f"/trajectory/{key}",
    )


def _precheck_bounds(times, positions, v_max, a_max, path: str) -> None:
    """Cheap necessary conditions, so plain infeasibility gets a precise message."""
    if v_max is not None:
        speed = np.abs(np.diff(positions, axis=0)) / np.diff(times)[:, None]
        i, j = np.unravel_index(np.argmax(speed / v_max), speed.shape)
        if speed[i, j] > v_max[j]:
            raise _fail(
                f"v_max = {float(v_max[j])!r} m/s of output {j} is below the mean speed "
                f"{float(speed[i, j])!r} m/s needed between waypoints {i} and {i + 1}",
                f"{path}/v_max",
            )
    if a_max is not None:
        # rest to rest over the whole motion: distance <= a_max T^2 / 4
        dist = np.abs(positions[-1] - positions[0])
        span = times[-1] - times[0]
        for j in range(positions.shape[1]):
            if dist[j] > a_max[j] * span**2 / 4.0:
                raise _fail(
                    f"a_max = {float(a_max[j])!r} m/s^2 of output {j} is too small to move "
                    f"{float(dist[j])!r} m from rest to rest in {span!r} s (needs "
                    f"{4.0 * float(dist[j]) / span**2!r} m/s^2)", f"{path}/a_max",
                )


# --------------------------------------------------------------------------- lookup

#: The one lookup table kind name -> class.
TRAJECTORY_KINDS: dict[str, type[DesiredTrajectory]] = {
    cls.kind: cls
    for cls in (
        LineTrajectory, ArcTrajectory, CircleTrajectory, RestTrajectory, SequenceTrajectory,
        SampledTrajectory, WaypointTrajectory,
    )
}


def trajectory_from_document(
    doc: dict, n_out: int, path: str = "/trajectory"
) -> DesiredTrajectory:
    """Validate a ``trajectory`` document and build the trajectory.

    Parameters
    ----------
    doc : dict
        The ``trajectory`` member of a task document.
    n_out : int
        Number of outputs of the model (2 for the planar robot, 1 for the cart).
    path : str, default "/trajectory"
        JSON pointer of ``doc`` in the task, prefixed to error paths.

    Returns
    -------
    DesiredTrajectory

    Raises
    ------
    FlexinvError
        ``invalid_task`` naming the field, the value and its JSON pointer.
    """
    if isinstance(n_out, bool) or not isinstance(n_out, int | np.integer) or n_out < 1:
        raise ValueError(f"n_out must be a positive integer, got {n_out!r}")
    if not isinstance(doc, Mapping):
        raise _fail(f"the trajectory must be an object, got {type(doc).__name__}", path)
    kind = doc.get("kind")
    if kind not in TRAJECTORY_KINDS:
        raise _fail(
            f"unknown trajectory kind {kind!r} (known: {', '.join(sorted(TRAJECTORY_KINDS))})",
            f"{path}/kind",
        )
    return TRAJECTORY_KINDS[kind].from_document(doc, int(n_out), path)

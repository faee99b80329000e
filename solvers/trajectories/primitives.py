"""Geometric primitives: rest, line, arc, circle and a sequence of them.

Each moves rest-to-rest along its path by a profile sigma(tau) of
:data:`~flexinv.solvers.trajectories.base.PROFILES`, tau = (t - t_start) / duration, so a
sequence of them chained end to start is C2 (C3 with poly7 throughout). Every constructor
checks its arguments (``invalid_task`` at ``path``, the trajectory's JSON pointer);
``from_document`` checks the keys and hands the members to the constructor.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flexinv.solvers.trajectories.base import (
    DEFAULT_PROFILE,
    MAX_ORDER,
    DesiredTrajectory,
    check_keys,
    check_number,
    check_planar,
    check_positive,
    check_profile,
    check_vector,
    fail,
    floats,
    size_of,
    timed_profile,
)

#: Tolerance on the radius / start angle a sequence arc segment may state explicitly.
ARC_TOL = 1e-6
#: the trajectory's JSON pointer in a task document
ROOT = "/trajectory"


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




class RestTrajectory(DesiredTrajectory):
    """Constant pose ``{"kind": "rest", "position": [..]}``.

    It never moves; ``t_motion`` is the empty interval (0, 0).

    Parameters
    ----------
    position : array_like, shape (n_out,)
        The pose in m.
    n_out : int, optional
        Number of model outputs ``position`` must have (default: its length).
    path : str
        JSON pointer of the trajectory, for the errors.
    """

    kind = "rest"

    def __init__(self, position: Sequence[float], *, n_out: int | None = None,
                 path: str = ROOT):
        n = size_of(position) if n_out is None else n_out
        self.position = check_vector(position, n, f"{path}/position", "position")
        self.n_out = self.position.size
        self.t_motion = (0.0, 0.0)
        self.start_pose = self.position.copy()
        self.end_pose = self.position.copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        out = np.zeros((order + 1, t.size, self.n_out))
        out[0] = self.position
        return out

    def to_document(self) -> dict:
        return {"kind": "rest", "position": floats(self.position)}

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> RestTrajectory:
        check_keys(doc, {"kind", "position"}, set(), path, "a rest trajectory")
        return cls(doc["position"], n_out=n_out, path=path)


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
        ``poly7`` or ``quintic`` (:data:`~flexinv.solvers.trajectories.base.PROFILES`).
    n_out : int, optional
        Number of model outputs the points must have (default: the length of ``start``).
    path : str
        JSON pointer of the trajectory, for the errors.
    label : str
        Prefix of the field names in the messages (a sequence's ``segments[i].``).
    """

    kind = "line"

    def __init__(self, start, end, t_start: float, duration: float,
                 profile: str = DEFAULT_PROFILE, *, n_out: int | None = None,
                 path: str = ROOT, label: str = ""):
        n = size_of(start) if n_out is None else n_out
        self.start = check_vector(start, n, f"{path}/start", f"{label}start")
        self.end = check_vector(end, self.start.size, f"{path}/end", f"{label}end")
        self.t_start = check_number(t_start, f"{path}/t_start", f"{label}t_start")
        self.duration = check_positive(duration, f"{path}/duration", f"{label}duration")
        self.profile = check_profile(profile, path)
        self.n_out = self.start.size
        self.t_motion = (self.t_start, self.t_start + self.duration)
        self.start_pose = self.start.copy()
        self.end_pose = self.end.copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        s = timed_profile(self.profile, t, self.t_start, self.duration, order)
        step = self.end - self.start
        out = np.empty(s.shape + step.shape)
        for j, dj in enumerate(step):  # one output at a time: long loops over the samples
            np.multiply(s, dj, out=out[:, :, j])
            out[0, :, j] += self.start[j]
        return out

    def to_document(self) -> dict:
        return {
            "kind": "line",
            "start": floats(self.start),
            "end": floats(self.end),
            "t_start": self.t_start,
            "duration": self.duration,
            "profile": self.profile,
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> LineTrajectory:
        check_keys(
            doc, {"kind", "start", "end", "duration"}, {"t_start", "profile"}, path,
            "a line trajectory",
        )
        return cls(doc["start"], doc["end"], doc.get("t_start", 0.0), doc["duration"],
                   doc.get("profile", DEFAULT_PROFILE), n_out=n_out, path=path)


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
    n_out : int, optional
        Number of model outputs; must be 2 when given.
    path, label : str
        As for :class:`LineTrajectory`.
    """

    kind = "arc"

    def __init__(
        self, center, radius: float, angle_start: float, angle_end: float, t_start: float,
        duration: float, profile: str = DEFAULT_PROFILE, *, n_out: int | None = None,
        path: str = ROOT, label: str = "",
    ):
        self._check_common(center, radius, angle_start, n_out, path, label)
        self.angle_end = check_number(angle_end, f"{path}/angle_end", f"{label}angle_end")
        self._finish(t_start, duration, profile, path, label)

    def _check_common(self, center, radius, angle_start, n_out, path: str, label: str) -> None:
        if n_out is not None:
            check_planar(n_out, self.kind, path)
        self.center = check_vector(center, 2, f"{path}/center", f"{label}center")
        self.radius = check_positive(radius, f"{path}/radius", f"{label}radius")
        self.angle_start = check_number(angle_start, f"{path}/angle_start",
                                        f"{label}angle_start")

    def _finish(self, t_start, duration, profile, path: str, label: str) -> None:
        self.t_start = check_number(t_start, f"{path}/t_start", f"{label}t_start")
        self.duration = check_positive(duration, f"{path}/duration", f"{label}duration")
        self.profile = check_profile(profile, path)
        self.n_out = 2
        self.t_motion = (self.t_start, self.t_start + self.duration)
        self.start_pose = self._point(self.angle_start)
        self.end_pose = self._point(self.angle_end)

    def _point(self, phi: float) -> np.ndarray:
        return self.center + self.radius * np.array([math.cos(phi), math.sin(phi)])

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        s = timed_profile(self.profile, t, self.t_start, self.duration, order)
        sweep = self.angle_end - self.angle_start
        w = np.exp(1j * (self.angle_start + sweep * s[0]))
        # d^k/dt^k exp(i phi) = exp(i phi) B_k(i phi', ..., i phi^(k))
        x = [1j * sweep * s[k] for k in range(1, order + 1)]
        out = np.empty((order + 1, t.size, 2))
        z = [w] + [w * _bell(x, k) for k in range(1, order + 1)]
        for k, zk in enumerate(z):
            out[k, :, 0] = self.radius * zk.real
            out[k, :, 1] = self.radius * zk.imag
        for j in range(2):  # one output at a time: long loops over the samples
            out[0, :, j] += self.center[j]
        return out

    def to_document(self) -> dict:
        return {
            "kind": "arc",
            "center": floats(self.center),
            "radius": self.radius,
            "angle_start": self.angle_start,
            "angle_end": self.angle_end,
            "t_start": self.t_start,
            "duration": self.duration,
            "profile": self.profile,
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> ArcTrajectory:
        check_keys(
            doc, {"kind", "center", "radius", "angle_start", "angle_end", "duration"},
            {"t_start", "profile"}, path, "an arc trajectory",
        )
        return cls(doc["center"], doc["radius"], doc["angle_start"], doc["angle_end"],
                   doc.get("t_start", 0.0), doc["duration"],
                   doc.get("profile", DEFAULT_PROFILE), n_out=n_out, path=path)


class CircleTrajectory(ArcTrajectory):
    """Full turns about a centre: an arc with angle_end = angle_start + 2 pi turns.

    ``turns`` may be fractional, nonzero; negative runs clockwise. Start and end pose
    coincide for whole turns. Parameters as :class:`ArcTrajectory`, ``turns`` instead of
    ``angle_end``.
    """

    kind = "circle"

    def __init__(
        self, center, radius: float, angle_start: float, t_start: float, duration: float,
        profile: str = DEFAULT_PROFILE, turns: float = 1.0, *, n_out: int | None = None,
        path: str = ROOT, label: str = "",
    ):
        self._check_common(center, radius, angle_start, n_out, path, label)
        # turns is checked after the other members, as the document lists it last
        t_start_ok = check_number(t_start, f"{path}/t_start", f"{label}t_start")
        check_positive(duration, f"{path}/duration", f"{label}duration")
        check_profile(profile, path)
        self.turns = check_number(turns, f"{path}/turns", "turns")
        if self.turns == 0.0:
            raise fail("turns must be nonzero, got 0", f"{path}/turns")
        self.angle_end = self.angle_start + 2.0 * math.pi * self.turns
        self._finish(t_start_ok, duration, profile, path, label)

    def to_document(self) -> dict:
        return {
            "kind": "circle",
            "center": floats(self.center),
            "radius": self.radius,
            "angle_start": self.angle_start,
            "t_start": self.t_start,
            "duration": self.duration,
            "profile": self.profile,
            "turns": self.turns,
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> CircleTrajectory:
        check_keys(
            doc, {"kind", "center", "radius", "angle_start", "duration"},
            {"t_start", "profile", "turns"}, path, "a circle trajectory",
        )
        return cls(doc["center"], doc["radius"], doc["angle_start"], doc.get("t_start", 0.0),
                   doc["duration"], doc.get("profile", DEFAULT_PROFILE),
                   doc.get("turns", 1.0), n_out=n_out, path=path)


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
    segments : list of dict
        The segment documents above, at least one.
    t_start : float
        Start time of the first segment, s.
    n_out : int, optional
        Number of model outputs ``start`` must have (default: its length).
    path : str
        JSON pointer of the trajectory, for the errors.

    Attributes
    ----------
    segments : list of DesiredTrajectory
        The moving segments, placed in time and space; rests are the gaps.
    t_end : float
        End of the last segment (a trailing rest included), s.
    """

    kind = "sequence"

    def __init__(self, start, segments: Sequence[Mapping], t_start: float = 0.0, *,
                 n_out: int | None = None, path: str = ROOT):
        n = size_of(start) if n_out is None else n_out
        self.start = check_vector(start, n, f"{path}/start", "start")
        self.t_start = check_number(t_start, f"{path}/t_start", "t_start")
        self.n_out = self.start.size
        self.segments, self.t_end, normalized = self._chain(segments, path)
        self._document = {"segments": normalized}
        if self.segments:
            self.t_motion = (self.segments[0].t_motion[0], self.segments[-1].t_motion[1])
        else:
            self.t_motion = (self.t_start, self.t_start)
        self.start_pose = self.start.copy()
        self.end_pose = self.segments[-1].end_pose.copy() if self.segments else self.start.copy()

    def _chain(self, segs_doc: Any, path: str
               ) -> tuple[list[DesiredTrajectory], float, list[dict]]:
        """The moving segments, the end time and the normalized segment documents."""
        if isinstance(segs_doc, str | bytes | Mapping) or not isinstance(segs_doc, Sequence):
            raise fail(f"segments must be a list, got {type(segs_doc).__name__}",
                       f"{path}/segments")
        if not segs_doc:
            raise fail("segments must hold at least one segment, got []", f"{path}/segments")
        n_out = self.n_out
        pos, t, prev_arc = self.start.copy(), self.t_start, None
        moving: list[DesiredTrajectory] = []
        normalized: list[dict] = []
        for i, seg in enumerate(segs_doc):
            p, label = f"{path}/segments/{i}", f"segments[{i}]."
            if not isinstance(seg, Mapping):
                raise fail(f"segments[{i}] must be an object, got {type(seg).__name__}", p)
            kind = seg.get("kind")
            if kind not in _SEGMENT_KEYS:
                raise fail(
                    f"unknown segment kind {kind!r} in segments[{i}] "
                    f"(known: {', '.join(sorted(_SEGMENT_KEYS))})", f"{p}/kind",
                )
            req, opt = _SEGMENT_KEYS[kind]
            check_keys(seg, req, opt, p, f"a {kind} segment")
            # every kind advances the time, a rest only that
            dur = check_positive(seg["duration"], f"{p}/duration", f"{label}duration")
            if kind == "rest":
                normalized.append({"kind": "rest", "duration": dur})
                t += dur
                continue
            profile = check_profile(seg.get("profile", DEFAULT_PROFILE), p)
            if kind == "line":
                traj: DesiredTrajectory = LineTrajectory(pos, seg["end"], t, dur, profile,
                                                         path=p, label=label)
                normalized.append({"kind": "line", "end": floats(traj.end), "duration": dur,
                                   "profile": profile})
                prev_arc = None
            else:
                check_planar(n_out, kind, p)
                center = check_vector(seg["center"], 2, f"{p}/center", f"{label}center")
                radius, a0 = _arc_start(seg, pos, center, prev_arc, p, i)
                norm: dict[str, Any] = {"kind": kind, "center": floats(center)}
                for key in ("radius", "angle_start"):
                    if key in seg:
                        norm[key] = float(seg[key])
                if kind == "arc":
                    traj = ArcTrajectory(center, radius, a0, seg["angle_end"], t, dur, profile,
                                         path=p, label=label)
                    norm["angle_end"] = traj.angle_end
                else:
                    traj = CircleTrajectory(center, radius, a0, t, dur, profile,
                                            seg.get("turns", 1.0), path=p, label=label)
                    norm["turns"] = traj.turns
                norm.update(duration=dur, profile=profile)
                normalized.append(norm)
                prev_arc = (center, traj.angle_end)
            moving.append(traj)
            pos = traj.end_pose.copy()
            t += dur
        return moving, t, normalized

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
            "start": floats(self.start),
            "t_start": self.t_start,
            "segments": [dict(s) for s in self._document["segments"]],
        }

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> SequenceTrajectory:
        check_keys(doc, {"kind", "start", "segments"}, {"t_start"}, path, "a sequence")
        return cls(doc["start"], doc["segments"], doc.get("t_start", 0.0), n_out=n_out,
                   path=path)


def _arc_start(seg: Mapping, pos: np.ndarray, center: np.ndarray, prev_arc, p: str, i: int):
    """Radius and start angle of a sequence arc/circle segment from the current position."""
    d = pos - center
    radius = float(np.hypot(d[0], d[1]))
    if radius <= ARC_TOL:
        raise fail(
            f"segments[{i}].center {floats(center)} coincides with the current position "
            f"{floats(pos)}: the arc would have radius {radius!r}", f"{p}/center",
        )
    if "radius" in seg:
        given = check_positive(seg["radius"], f"{p}/radius", f"segments[{i}].radius")
        if abs(given - radius) > ARC_TOL * max(1.0, radius):
            raise fail(
                f"segments[{i}].radius = {given!r} is inconsistent with the current position "
                f"{floats(pos)}, which is {radius!r} from the center {floats(center)}",
                f"{p}/radius",
            )
    a0 = math.atan2(d[1], d[0])
    if "angle_start" in seg:
        given = check_number(seg["angle_start"], f"{p}/angle_start", f"segments[{i}].angle_start")
        gap = math.remainder(given - a0, 2.0 * math.pi)
        if abs(gap) > ARC_TOL:
            raise fail(
                f"segments[{i}].angle_start = {given!r} is inconsistent with the current "
                f"position {floats(pos)}, which lies at angle {a0!r} about the center",
                f"{p}/angle_start",
            )
        a0 = given
    elif prev_arc is not None and np.allclose(prev_arc[0], center, rtol=0.0, atol=ARC_TOL):
        a0 = prev_arc[1]
    return radius, a0

"""Spline-backed trajectories: a clamped quintic spline through samples of r(t).

:class:`SplineTrajectory` is the common part (the spline and its derivatives on the motion,
at rest outside); :class:`SampledTrajectory` interpolates given samples (kind ``samples``);
the waypoints kind (``waypoints.py``) interpolates the grid values of its QP.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.trajectories.base import (
    MAX_ORDER,
    DesiredTrajectory,
    check_keys,
    check_rows,
    check_times,
    floats,
    row_width,
)

#: Spline degree of ``samples`` and of the interpolant of ``waypoints``: quintic, so the
#: clamped ends (zero velocity and acceleration) make r_d C2 across the rest boundaries.
SPLINE_DEGREE = 5
CLAMPED = ([(1, 0.0), (2, 0.0)], [(1, 0.0), (2, 0.0)])
#: the trajectory's JSON pointer in a task document
ROOT = "/trajectory"


class SplineTrajectory(DesiredTrajectory):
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
def finite_spline(path: str, what: str):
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


class SampledTrajectory(SplineTrajectory):
    """Sampled r(t) ``{"kind": "samples", "t": [...], "r": [[...], ...]}``.

    A quintic spline interpolates the samples with zero velocity and acceleration at both
    ends, so r_d is C2 everywhere, r[0] before t[0] and r[-1] after t[-1]. Samples of a
    motion that does not start and end at rest are bent to rest near the ends.

    Parameters
    ----------
    t : array_like, shape (N,)
        Strictly increasing finite sample times in s, N >= 6.
    r : array_like, shape (N, n_out)
        Samples in m (for one output also a flat list of N numbers).
    n_out : int, optional
        Number of model outputs a row must have (default: the width of the first row).
    path : str
        JSON pointer of the trajectory, for the errors.
    """

    kind = "samples"

    def __init__(self, t, r, *, n_out: int | None = None, path: str = ROOT):
        self.t = check_times(t, f"{path}/t", "t", SPLINE_DEGREE + 1)
        n = row_width(r) if n_out is None else n_out
        self.r = check_rows(r, self.t.size, n, f"{path}/r", "r")
        self.n_out = self.r.shape[1]
        with finite_spline(f"{path}/r", "samples"):
            spline = make_interp_spline(self.t, self.r, k=SPLINE_DEGREE, bc_type=CLAMPED)
            self._set_spline(spline, self.t[0], self.t[-1], self.r[0], self.r[-1])

    def to_document(self) -> dict:
        return {"kind": "samples", "t": floats(self.t), "r": floats(self.r)}

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> SampledTrajectory:
        check_keys(doc, {"kind", "t", "r"}, set(), path, "a samples trajectory")
        return cls(doc["t"], doc["r"], n_out=n_out, path=path)

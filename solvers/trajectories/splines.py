"""Spline-backed trajectories: a clamped quintic spline through samples of r(t).

:class:`SplineTrajectory` is the common part (the spline and its derivatives on the motion,
at rest outside); :class:`SampledTrajectory` interpolates given samples (kind ``samples``);
the waypoints kind (``waypoints.py``) interpolates the grid values of its QP.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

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

if TYPE_CHECKING:
    import scipy.sparse as sp
    from scipy.interpolate import BSpline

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


def _derivative_matrix(knots: np.ndarray, k: int, n: int) -> sp.csr_matrix:
    """(n - 1, n): the B-spline coefficients of s' from those of s (degree k on ``knots``;
    s' has degree k - 1 on ``knots[1:-1]``)."""
    import scipy.sparse as sp  # here: importing it at the top costs every worker's start

    h = knots[k + 1:n + k] - knots[1:n]
    d = np.divide(k, h, out=np.zeros_like(h), where=h > 0)
    return sp.diags([-d, d[:n - 1]], [0, 1], shape=(n - 1, n), format="csr")


#: bisection steps on log10 of the smoothing weight, from 1e-12 to 1e12 times its scale
_SMOOTHING_STEPS = 40
_LOG_WEIGHTS = (-12.0, 12.0)


def smoothing_spline(t: np.ndarray, r: np.ndarray, tol: float) -> BSpline:
    """The smoothest clamped quintic spline within an RMS tolerance of samples.

    For each output coordinate, the spline s on the knots of the clamped interpolant
    (zero velocity and acceleration at both ends) minimizes the integral of the squared
    third derivative (jerk) subject to sqrt(mean((s(t_k) - r_k)^2)) <= ``tol``: a
    penalized least-squares fit whose weight is found by bisection so that the RMS
    deviation is ``tol`` (or below it at the largest weight, where s is nearly constant).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Strictly increasing sample times [s], N >= 6.
    r : ndarray, shape (N, n_out)
        Samples [m].
    tol : float
        RMS deviation allowed per coordinate [m], > 0.

    Returns
    -------
    scipy.interpolate.BSpline
        Degree 5 on [t[0], t[-1]], coefficients of shape (N + 4, n_out).
    """
    # imported here: importing it at the top costs every worker's start
    import scipy.sparse as sp
    from scipy.interpolate import BSpline, make_interp_spline
    from scipy.sparse.linalg import splu

    k = SPLINE_DEGREE
    t0, span = float(t[0]), float(t[-1] - t[0])
    tau = (t - t0) / span  # unit time: the weight's scale does not depend on the duration
    knots = make_interp_spline(tau, r, k=k, bc_type=CLAMPED).t
    n = knots.size - k - 1
    B = BSpline.design_matrix(tau, knots, k).tocsr()
    D1 = _derivative_matrix(knots, k, n)
    D2 = _derivative_matrix(knots[1:-1], k - 1, n - 1) @ D1
    D3 = _derivative_matrix(knots[2:-2], k - 2, n - 2) @ D2
    # clamped ends: s' = s'' = 0 at both ends are the end coefficients of s' and s''
    A = sp.vstack([D1[[0, -1]], D2[[0, -1]]]).tocsr()
    # Gram matrix of the quadratic B-splines of s''' by 3-point Gauss (exact: degree 4)
    k3 = knots[3:-3]
    edges = np.unique(k3)
    x, w = np.polynomial.legendre.leggauss(3)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * np.diff(edges)
    xq = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    wq = (half[:, None] * w[None, :]).ravel()
    B3 = BSpline.design_matrix(np.clip(xq, k3[0], k3[-1]), k3, k - 3).tocsr()
    P = (D3.T @ (B3.T @ sp.diags(wq) @ B3) @ D3).tocsc()
    BtB = (B.T @ B).tocsc()
    scale = BtB.diagonal().sum() / max(P.diagonal().sum(), 1e-300)
    zeros = sp.csc_matrix((A.shape[0], A.shape[0]))

    def fit(log_weight: float, y: np.ndarray) -> tuple[np.ndarray, float]:
        K = sp.bmat([[BtB + (scale * 10.0 ** log_weight) * P, A.T], [A, zeros]],
                    format="csc")
        c = splu(K).solve(np.concatenate([B.T @ y, np.zeros(A.shape[0])]))[:n]
        return c, float(np.sqrt(np.mean((B @ c - y) ** 2)))

    coef = np.empty((n, r.shape[1]))
    for j in range(r.shape[1]):
        y = r[:, j]
        lo, hi = _LOG_WEIGHTS
        c, dev = fit(hi, y)
        if dev > tol:  # the deviation grows with the weight: bisect for dev = tol
            c = fit(lo, y)[0]
            for _ in range(_SMOOTHING_STEPS):
                mid_w = 0.5 * (lo + hi)
                c_mid, dev_mid = fit(mid_w, y)
                if dev_mid > tol:
                    hi = mid_w
                else:
                    lo, c = mid_w, c_mid
        coef[:, j] = c
    return BSpline(knots * span + t0, coef, k)


#: noise in samples shows as 6th differences larger than the 4th: white noise of any
#: level gives a ratio of sqrt(924 / 70) = 3.6 (sums of squared binomial coefficients),
#: a smooth, well-sampled path one far below 1 (the ratio scales with dt^2)
_NOISE_DIFF_RATIO = 2.0
#: the noisy-path warning's threshold: peak |r_d''| ripple of the interpolated samples
#: against the smoothed path, as a fraction of the smoothed path's peak |r_d''|
NOISY_ACCELERATION_RATIO = 0.1


def noise_report(t: np.ndarray, r: np.ndarray) -> dict | None:
    """Whether sampled positions carry noise that interpolation turns into r_d'' ripple.

    The noise level is estimated from the 4th differences (sigma = their RMS / sqrt(70))
    where the 6th differences show noise (their ratio above :data:`_NOISE_DIFF_RATIO`).
    The interpolating spline's r_d'' is then compared with that of
    :func:`smoothing_spline` at that tolerance, at the samples.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times [s].
    r : ndarray, shape (N, n_out)
        Samples [m].

    Returns
    -------
    dict or None
        None for a smooth path; else ``noise`` (estimated RMS [m], the largest over the
        coordinates), ``ripple`` and ``peak`` (max |r_d''| difference and the smoothed
        path's max |r_d''| [m/s^2]), when the ripple exceeds
        :data:`NOISY_ACCELERATION_RATIO` of the peak.
    """
    # imported here: importing it at the top costs every worker's start
    from scipy.interpolate import make_interp_spline

    if t.size < 16:
        return None
    d4 = np.sqrt(np.mean(np.diff(r, 4, axis=0) ** 2, axis=0))
    d6 = np.sqrt(np.mean(np.diff(r, 6, axis=0) ** 2, axis=0))
    noisy = (d4 > 0) & (d6 > _NOISE_DIFF_RATIO * d4)
    if not noisy.any():
        return None
    sigma = float((d4[noisy] / np.sqrt(70.0)).max())
    with np.errstate(all="ignore"):
        rough = make_interp_spline(t, r, k=SPLINE_DEGREE, bc_type=CLAMPED).derivative(2)(t)
        smooth = smoothing_spline(t, r, sigma).derivative(2)(t)
    ripple = float(np.abs(rough - smooth).max())
    peak = float(np.abs(smooth).max())
    if not np.isfinite(ripple) or ripple <= NOISY_ACCELERATION_RATIO * peak:
        return None
    return {"noise": sigma, "ripple": ripple, "peak": peak}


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
    smoothing : float, optional
        RMS deviation [m] per coordinate the path may take from the samples: the path is
        then :func:`smoothing_spline` (the task's ``options.smoothing``); None
        interpolates the samples.
    """

    kind = "samples"

    def __init__(self, t, r, *, n_out: int | None = None, path: str = ROOT,
                 smoothing: float | None = None):
        self.t = check_times(t, f"{path}/t", "t", SPLINE_DEGREE + 1)
        n = row_width(r) if n_out is None else n_out
        self.r = check_rows(r, self.t.size, n, f"{path}/r", "r")
        self.n_out = self.r.shape[1]
        self.smoothing = smoothing
        # imported here: importing it at the top costs every worker's start
        from scipy.interpolate import make_interp_spline

        with finite_spline(f"{path}/r", "samples"):
            if smoothing is None:
                spline = make_interp_spline(self.t, self.r, k=SPLINE_DEGREE, bc_type=CLAMPED)
                ends = self.r[[0, -1]]
            else:
                spline = smoothing_spline(self.t, self.r, float(smoothing))
                ends = spline(self.t[[0, -1]])
            self._set_spline(spline, self.t[0], self.t[-1], ends[0], ends[1])

    def smoothed(self, tol: float) -> SampledTrajectory:
        """The same samples, smoothed within the RMS tolerance ``tol`` [m]."""
        return SampledTrajectory(self.t, self.r, n_out=self.n_out, smoothing=tol)

    def noise(self) -> dict | None:
        """:func:`noise_report` of these samples (None: their derivatives are not noisy)."""
        return noise_report(self.t, self.r)

    def to_document(self) -> dict:
        return {"kind": "samples", "t": floats(self.t), "r": floats(self.r)}

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> SampledTrajectory:
        check_keys(doc, {"kind", "t", "r"}, set(), path, "a samples trajectory")
        return cls(doc["t"], doc["r"], n_out=n_out, path=path)

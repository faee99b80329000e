"""Waypoints smoothed by a minimum-jerk QP (OSQP) under speed and acceleration bounds."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.trajectories.base import (
    check_bound,
    check_keys,
    check_rows,
    check_times,
    fail,
    floats,
    row_width,
    size_of,
)
from flexinv.solvers.trajectories.splines import (
    CLAMPED,
    ROOT,
    SPLINE_DEGREE,
    SplineTrajectory,
    finite_spline,
)

if TYPE_CHECKING:
    import scipy.sparse as sparse

log = logging.getLogger(__name__)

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


class WaypointTrajectory(SplineTrajectory):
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
    v_max, a_max : float or array_like, shape (n_out,), optional
        Bounds on |r'| in m/s and |r''| in m/s^2, positive: one for every output or one per
        output.
    n_out : int, optional
        Number of model outputs a position must have (default: the width of the first).
    path : str
        JSON pointer of the trajectory, for the errors.
    """

    kind = "waypoints"

    def __init__(self, times, positions, v_max=None, a_max=None, *, n_out: int | None = None,
                 path: str = ROOT):
        self.times = check_times(times, f"{path}/times", "times", 2)
        n = row_width(positions) if n_out is None else n_out
        self.positions = check_rows(positions, self.times.size, n, f"{path}/positions",
                                    "positions")
        self.n_out = self.positions.shape[1]
        self._document: dict[str, Any] = {"kind": "waypoints", "times": floats(self.times),
                                          "positions": floats(self.positions)}
        bounds: dict[str, np.ndarray | None] = {"v_max": None, "a_max": None}
        for key, value in (("v_max", v_max), ("a_max", a_max)):
            if value is not None:
                bounds[key] = check_bound(value, self.n_out, f"{path}/{key}", key)
                # keep the scalar-or-list form the caller chose
                self._document[key] = (floats(bounds[key]) if size_of(value) >= 0
                                       else float(bounds[key][0]))
        self.v_max, self.a_max = bounds["v_max"], bounds["a_max"]
        _precheck_bounds(self.times, self.positions, self.v_max, self.a_max, path)
        # imported here: importing it at the top costs every worker's start
        from scipy.interpolate import make_interp_spline

        with finite_spline(f"{path}/positions", "waypoints"):
            grid, values = self._solve()
            self.grid = grid
            spline = make_interp_spline(grid, values, k=SPLINE_DEGREE, bc_type=CLAMPED)
            self._set_spline(spline, grid[0], grid[-1], self.positions[0], self.positions[-1])

    def to_document(self) -> dict:
        return dict(self._document)

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> WaypointTrajectory:
        check_keys(doc, {"kind", "times", "positions"}, {"v_max", "a_max"}, path,
                   "a waypoints trajectory")
        return cls(doc["times"], doc["positions"], doc.get("v_max"), doc.get("a_max"),
                   n_out=n_out, path=path)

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
        # imported here: importing it at the top costs every worker's start
        import osqp
        import scipy.sparse as sparse
        from scipy.sparse.linalg import splu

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
        import osqp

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
    import scipy.sparse as sparse

    return sparse.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m), format="csr")


def _infeasible(v_max, a_max, j: int, why: str) -> FlexinvError:
    parts = []
    if v_max is not None:
        parts.append(f"v_max = {float(v_max[j])!r} m/s")
    if a_max is not None:
        parts.append(f"a_max = {float(a_max[j])!r} m/s^2")
    key = "v_max" if v_max is not None else "a_max"
    return fail(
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
            raise fail(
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
                raise fail(
                    f"a_max = {float(a_max[j])!r} m/s^2 of output {j} is too small to move "
                    f"{float(dist[j])!r} m from rest to rest in {span!r} s (needs "
                    f"{4.0 * float(dist[j]) / span**2!r} m/s^2)", f"{path}/a_max",
                )

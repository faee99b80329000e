"""Trajectory adaptation for repetitive tasks (end of paper Sect. 4.2, Fig. 13): method
``adapted``.

The exact-case stable inversion gives the motion q_exact(t) whose exact end-effector r
follows r_d. Along it the redefined output takes the values

    r_adapted(t) = r_re(q_exact(t); w),  r_adapted' = H q',  r_adapted'' = H q'' + H' q'.

Tracking r_re of this adapted line therefore reproduces the exact motion: the causal
(redefined, stable for w below the boundary) inversion of r_adapted returns q = q_exact up
to integration error, so its exact end-effector tracks the ORIGINAL r_d, while a feedback-
linearizing controller (``FLController``) that tracks r_re of the adapted line keeps a
minimum-phase output. The result carries ``r_desired`` = the original r_d; its
diagnostics hold the deviation from the exact result and the largest offset of the
adapted line from r_d.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.exact_inversion import solve_exact
from flexinv.solvers.feedback_linearization import output_derivatives
from flexinv.solvers.model import Model
from flexinv.solvers.options import AdaptedOptions, InversionTask
from flexinv.solvers.redefined_inversion import solve_redefined
from flexinv.solvers.result import InversionResult
from flexinv.solvers.trajectories import DesiredTrajectory


class HermiteSampledTrajectory(DesiredTrajectory):
    """r(t) from samples of r, r', r'' by piecewise quintic Hermite interpolation.

    Exact values and first two derivatives at the samples, C2 in between (error O(h^6) for
    a smooth r). At rest (constant) before the first and after the last sample.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Increasing sample times [s].
    r, r1, r2 : ndarray, shape (N, n_out)
        Samples of r [m], r' [m/s], r'' [m/s^2].
    """

    kind = "hermite_samples"

    def __init__(self, t: np.ndarray, r: np.ndarray, r1: np.ndarray, r2: np.ndarray):
        self.t = np.asarray(t, dtype=float)
        r, r1, r2 = (np.asarray(a, dtype=float).reshape(self.t.size, -1) for a in (r, r1, r2))
        self.n_out = r.shape[1]
        # imported here: importing it at the top costs every worker's start
        from scipy.interpolate import BPoly

        self._polys = [BPoly.from_derivatives(self.t, np.stack([r[:, j], r1[:, j], r2[:, j]],
                                                               axis=1))
                       for j in range(self.n_out)]
        self.t_motion = (float(self.t[0]), float(self.t[-1]))
        self.start_pose, self.end_pose = r[0].copy(), r[-1].copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        out, inside = self._at_rest_outside(t, order)
        if np.any(inside):
            for j, p in enumerate(self._polys):
                for k in range(order + 1):
                    out[k, inside, j] = p(t[inside], nu=k) if k else p(t[inside])
        return out

    def to_document(self) -> dict:
        return {"kind": "samples", "t": self.t.tolist(),
                "r": self.evaluate(self.t, 0)[0].tolist()}


def adapted_trajectory(model: Model, exact: InversionResult, w: float
                       ) -> HermiteSampledTrajectory:
    """r_re(q_exact(t); w) with its derivatives from the exact-case result's q, q', q''."""
    r, r1, r2 = output_derivatives(model, w, exact.q, exact.qd, exact.qdd)
    return HermiteSampledTrajectory(exact.t, r, r1, r2)


def solve_adapted(model: Model, task: InversionTask, options: AdaptedOptions | None = None
                  ) -> InversionResult:
    """Method ``adapted``: the redefined-output inversion of the adapted desired trajectory.

    Parameters
    ----------
    model : Model
    task : InversionTask
        The ORIGINAL desired trajectory and the weight ``task.w`` of the redefined output.
    options : AdaptedOptions, optional
        Options of the exact stable inversion and of the redefined IVP (the union of
        both methods' options).

    Returns
    -------
    InversionResult
        ``method`` "adapted"; q, q', q'', u of the redefined inversion of r_adapted on the
        exact result's time grid, ``r_desired`` the original r_d, ``r`` the exact
        end-effector. Diagnostics: ``w``, ``adapted_offset_max`` (max |r_adapted - r_d|,
        m), ``deviation_from_exact`` (max |q - q_exact|), the exact result's diagnostics
        under ``exact``.

    Raises
    ------
    FlexinvError
        As the exact and redefined methods (``not_minimum_phase`` for w at or beyond the
        stability boundary).
    """
    options = options or AdaptedOptions()
    t_wall = time.perf_counter()
    if not 0.0 <= task.w < 1.0:
        raise FlexinvError("invalid_task", f"adapted: w = {task.w} must lie in [0, 1) (w = 1 "
                           "is the exact case)", "/w")
    exact = solve_exact(model, dataclasses.replace(task, w=1.0), options.exact())
    if not exact.success:
        return exact
    traj = adapted_trajectory(model, exact, task.w)
    red_task = dataclasses.replace(task, trajectory=traj,
                                   horizon=(float(exact.t[0]), float(exact.t[-1])))
    red = solve_redefined(model, red_task, options.redefined())
    if red.t.shape != exact.t.shape or np.abs(red.t - exact.t).max() > 1e-9:
        raise FlexinvError("solver_failed", "adapted: the redefined inversion's grid differs "
                           "from the exact result's")
    rd = exact.r_desired
    r_adapted = traj.evaluate(exact.t, 0)[0]
    dev = float(np.abs(red.q - exact.q).max())
    diag = dict(red.diagnostics)
    diag.update({
        "method": "adapted",
        "w": float(task.w),
        "tracking_error_exact_max": float(np.abs(red.r - rd).max()),
        "adapted_offset_max": float(np.linalg.norm(r_adapted - rd, axis=1).max()),
        "deviation_from_exact": dev,
        "exact": {k: v for k, v in exact.diagnostics.items()
                  if isinstance(v, (int, float, str, bool))},
        "wall_time": time.perf_counter() - t_wall,
    })
    return dataclasses.replace(red, method="adapted", r_desired=rd, diagnostics=diag)

"""LQR on the model-inversion states with gain scheduling (paper Sect. 4.1.2, Eqs. 33 to 40).

The forward model in minimal form (:class:`~flexinv.solvers.forward_model.ForwardModel`,
q_i = [qe, s1, s2] on the rig, Eq. 37) is linearized at rest poses with zero deformation
(Eq. 38, exact derivatives by the implicit-function theorem). With the exact end-effector
as output, Q = C~^T C~ (Eq. 39) and R = r I, the algebraic Riccati equation gives one gain
K per pose (Eq. 40). The gains are scheduled by linear interpolation over the pose
parameter they depend on: on the rig a common shift of both sliders moves the whole
mechanism along the rail without changing its dynamics, so K depends only on the slider
gap s1 - s2 (a property tested in ``tests/feedback/test_lqr.py``). Models with one
actuator (the cart) are shift invariant altogether: one pose, one constant gain.

The controller (``flexinv.client.feedback.LQRController``) applies
u = u_ff - K(s1 - s2) (x_i_hat - x_i_ff).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.forward_model import ForwardModel, forward_model
from flexinv.solvers.inverse_model import inverse_model
from flexinv.solvers.model import Model

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LQRDesignOptions:
    """Options of the LQR gain-schedule design (Sect. 4.1.2)."""

    n_poses: int = 101
    """Number of rest poses (linearization points), 101 in the paper."""

    r_weight: float = 1e-5
    """Diagonal entry of R~ (Eq. 39) [m^2/A^2: y in m, u in A]: 1 A costs as much as 3.2 mm
    of end-effector error. The paper's value 1e-4 (1 A against 10 mm in these units) leaves
    the correction too weak to halve the error of an unmodelled payload; 1e-6 excites the
    higher bending modes the reduced model does not have (unstable on a finite-element
    link)."""

    w: float = 1.0
    """Output weight of y = r_o(q; w) in Q = C^T C; 1 is the exact end-effector (paper)."""

    extension: float = 0.25
    """Fraction of the span of the desired path added before its start and after its end
    when the rest poses are placed, so the schedule covers the actual motion (which leaves
    the desired path by the deformation and by feedback)."""

    regularization: float = 0.0
    """eps added to the diagonal of Q when the Riccati equation has no stabilizing solution
    with Q = C^T C (not needed on the built-in models: (A, C) is detectable there)."""


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time LQR: K = R^-1 B^T P with P from the algebraic Riccati equation.

    Parameters
    ----------
    A : (n, n); B : (n, m); Q : (n, n) symmetric positive semidefinite; R : (m, m) positive
        definite.

    Returns
    -------
    K : ndarray, shape (m, n)
        Gain of u = -K x.
    P : ndarray, shape (n, n)
        Stabilizing solution of A^T P + P A - P B R^-1 B^T P + Q = 0.

    Raises
    ------
    FlexinvError
        ``solver_failed`` when scipy finds no stabilizing solution (e.g. (A, B) not
        stabilizable or (A, Q) not detectable) or the closed loop is not stable.
    """
    # The equation divided by s = max |R| has the solution P / s. Unscaled, a small R
    # (1e-5 against input gains of tens) makes scipy's generalized Schur reordering of the
    # extended Hamiltonian pencil fail at some poses of a well-posed problem (controllable,
    # observable, its Hamiltonian's eigenvalues far from the imaginary axis).
    s = float(np.abs(R).max())
    try:
        P = s * scipy.linalg.solve_continuous_are(A, B, Q / s, R / s)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise FlexinvError("solver_failed", f"algebraic Riccati equation: {exc}") from exc
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R, B.T @ P)
    ev = np.linalg.eigvals(A - B @ K)
    if not np.all(np.isfinite(P)) or ev.real.max() >= 0:
        raise FlexinvError("solver_failed", f"LQR closed loop not stable (max Re = "
                           f"{ev.real.max():.3g} 1/s)")
    return K, P


def are_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
                 P: np.ndarray) -> float:
    """Largest entry of |A^T P + P A - P B R^-1 B^T P + Q|, relative to max |Q|, |P A|."""
    res = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    scale = max(np.abs(Q).max(), np.abs(P @ A).max(), 1e-300)
    return float(np.abs(res).max() / scale)


def schedule_parameter(model: Model, q: np.ndarray) -> np.ndarray:
    """The pose parameter the gains depend on: s1 - s2 (two actuators) or 0 (one).

    Parameters
    ----------
    q : ndarray, shape (..., f)
        Chain coordinates.

    Returns
    -------
    ndarray, shape (...)
    """
    q = np.asarray(q, dtype=float)
    act = model.actuated
    if len(act) == 2:
        return q[..., act[0]] - q[..., act[1]]
    return np.zeros(q.shape[:-1])


@dataclass
class GainSchedule:
    """LQR gains at rest poses, interpolated linearly over the pose parameter.

    Attributes
    ----------
    parameter : ndarray, shape (n,)
        Increasing pose parameters (slider gaps s1 - s2) [m].
    K : ndarray, shape (n, f_a, 2 f_i)
        Gains of u = -K x~_i, x_i = [q_i; q_i'] in the forward model's order [A/m, A s/m].
    poses : ndarray, shape (n, f)
        The rest poses (chain coordinates, zero deformation).
    closed_loop_eigenvalues : ndarray, shape (n, 2 f_i)
        Eigenvalues of A - B K at each pose [1/s].
    """

    parameter: np.ndarray
    K: np.ndarray
    poses: np.ndarray
    closed_loop_eigenvalues: np.ndarray

    def __post_init__(self) -> None:
        self._flat = self.K.reshape(self.K.shape[0], -1)

    def gain(self, p: float) -> np.ndarray:
        """K at pose parameter p (clamped to the designed range), shape (f_a, 2 f_i)."""
        par = self.parameter
        if par.size == 1:
            return self.K[0]
        j = int(np.clip(np.searchsorted(par, p) - 1, 0, par.size - 2))
        a = min(max((p - par[j]) / (par[j + 1] - par[j]), 0.0), 1.0)
        return ((1.0 - a) * self._flat[j] + a * self._flat[j + 1]).reshape(self.K.shape[1:])


def design_at(fm: ForwardModel, q_rest: np.ndarray, options: LQRDesignOptions
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The LQR gain at one rest pose: (K (f_a, 2 f_i), P (2 f_i, 2 f_i), eig(A - B K))."""
    A, B, C = fm.linearize(q_rest, options.w)
    Q = C.T @ C + options.regularization * np.eye(A.shape[0])
    R = options.r_weight * np.eye(B.shape[1])
    K, P = lqr_gain(A, B, Q, R)
    return K, P, np.linalg.eigvals(A - B @ K)


def rest_poses(model: Model, start: np.ndarray, end: np.ndarray,
               options: LQRDesignOptions) -> np.ndarray:
    """Rest poses with zero deformation along the extended straight path start -> end.

    Returns
    -------
    ndarray, shape (n_poses, f), in increasing order of :func:`schedule_parameter`.
    """
    inv = inverse_model(model, 1.0)
    start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    e = options.extension
    poses, guess = [], None
    for s in np.linspace(-e, 1.0 + e, options.n_poses):
        r = start + s * (end - start)
        q = inv.pose(r, guess=guess)
        poses.append(q)
        guess = q
    poses = np.array(poses)
    order = np.argsort(schedule_parameter(model, poses), kind="stable")
    return poses[order]


def design_schedule(model: Model, start: np.ndarray, end: np.ndarray,
                    options: LQRDesignOptions | None = None) -> GainSchedule:
    """The gain schedule of Sect. 4.1.2 for motions along start -> end (output space).

    Parameters
    ----------
    model : Model
        The controller's model (without the plant-only payload).
    start, end : array_like, shape (f_o,)
        Ends of the desired path [m]; the rest poses cover it extended by
        ``options.extension`` at both ends.
    options : LQRDesignOptions, optional

    Returns
    -------
    GainSchedule

    Raises
    ------
    FlexinvError
        ``solver_failed`` if some pose has no stabilizing Riccati solution;
        ``invalid_task`` if the pose parameter is not monotonic along the path (the gains
        could not be interpolated over it).
    """
    options = options or LQRDesignOptions()
    fm = forward_model(model)
    if len(model.actuated) != 2:
        q = model.ik_guess(np.asarray(start, dtype=float))
        K, _, ev = design_at(fm, q, options)
        return GainSchedule(np.zeros(1), K[None], q[None], ev[None])
    poses = rest_poses(model, start, end, options)
    par = schedule_parameter(model, poses)
    if np.any(np.diff(par) <= 0):
        raise FlexinvError("invalid_task", "the slider gap is not strictly monotonic along "
                           "the path: the LQR gains cannot be scheduled over it")
    Ks, evs = [], []
    for q in poses:
        K, _, ev = design_at(fm, q, options)
        Ks.append(K)
        evs.append(ev)
    log.info("LQR schedule: %d poses, gap %.4f to %.4f m, slowest closed-loop pole %.3g 1/s",
             len(poses), par[0], par[-1], max(e.real.max() for e in evs))
    return GainSchedule(par, np.array(Ks), poses, np.array(evs))

"""Input-output feedback linearization with geometric and servo constraints (paper Sect. 4.2,
Fig. 10, Eqs. 24, 45, 46).

For the redefined output r_re(q; w) (minimum phase for w below the stability boundary,
about 0.97 on this rig) the static state feedback of Eq. 24 with the new input

    v = r_ref'' + D (r_ref' - r_re') + P (r_ref - r_re)             (Eq. 45)

gives r_re'' = v, i.e. the error e = r_ref - r_re obeys e'' + D e' + P e = 0: for P, D > 0
poles at s = -D/2 +- sqrt(D^2/4 - P) [1/s]; in SI, P = D = 10 puts them at
-5 +- sqrt(15) = -1.13 and -8.87 1/s (slowest time constant 0.89 s), a weak loop on a
0.5 s motion. lambda and u come from
Eq. 24, the accelerations q'' from Eq. 46 (the actuator accelerations are integrated into the
cascade's setpoints by the controller, ``flexinv.client.feedback.FLController``).

:func:`output_derivatives` gives r_re(q; w) and its first two time derivatives along a
sampled motion (r' = H q', r'' = H q'' + H' q'), used for the controller's reference and for
the trajectory adaptation (``solvers/adaptation.py``).
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from flexinv.solvers.codegen import evaluate
from flexinv.solvers.inverse_model import inverse_model
from flexinv.solvers.model import Model

SX = ca.SX


@functools.lru_cache(maxsize=32)
def fl_law(model: Model, w: float) -> ca.Function:
    """The static law of Eqs. 24, 45, 46 as one SX function.

    ``(q, qd, r_ref, r_ref', r_ref'', gains [P, D]) -> (u, lambda, qdd, r_re, r_re')``

    Shapes: q, qd (f,); r_* (f_o,); u (f_a,) [A]; lambda (n_c,) [N]; qdd (f,); r_re,
    r_re' (f_o,) [m, m/s]. P [1/s^2], D [1/s].
    """
    inv = inverse_model(model, float(w))
    q, qd = SX.sym("q", model.n_q), SX.sym("qd", model.n_q)
    nr = model.n_r
    r, r1, r2, gains = SX.sym("r_ref", nr), SX.sym("r_ref1", nr), SX.sym("r_ref2", nr), \
        SX.sym("gains", 2)
    r_re = inv.output(q)
    H = ca.jacobian(r_re, q)
    r_re1 = H @ qd
    v = r2 + gains[1] * (r1 - r_re1) + gains[0] * (r - r_re)  # Eq. 45
    lam, u, _ = inv.decoupling(q, qd, v)  # Eq. 24
    B = ca.DM(model.B_const)
    rhs = model.f(q, qd) + B @ u + (model.C(q).T @ lam if model.n_c else 0)
    qdd = ca.solve(model.M(q), rhs)  # Eq. 46
    return ca.Function("fl_law", [q, qd, r, r1, r2, gains], [u, lam, qdd, r_re, r_re1],
                       ["q", "qd", "r_ref", "r_ref1", "r_ref2", "gains"],
                       ["u", "lambda", "qdd", "r_re", "r_re1"])


@functools.lru_cache(maxsize=32)
def _output_derivative_function(model: Model) -> ca.Function:
    q, qd, qdd = (SX.sym(n, model.n_q) for n in ("q", "qd", "qdd"))
    w = SX.sym("w")
    r = ca.substitute(model.r_expr, ca.vertcat(model.q_sym, model.w_sym), ca.vertcat(q, w))
    H = ca.jacobian(r, q)
    r1 = H @ qd
    r2 = H @ qdd + ca.jtimes(r1, q, qd)
    return ca.Function("output_derivatives", [q, qd, qdd, w], [r, r1, r2])


def output_derivatives(model: Model, w: float, q: np.ndarray, qd: np.ndarray,
                       qdd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """r_re(q; w), r_re' = H q', r_re'' = H q'' + (dH/dt) q' at every sample.

    Parameters
    ----------
    q, qd, qdd : ndarray, shape (N, f)

    Returns
    -------
    r, r1, r2 : ndarray, shape (N, f_o) [m, m/s, m/s^2]
    """
    n = q.shape[0]
    fn = _output_derivative_function(model).map(n)
    r, r1, r2 = evaluate(fn, q.T, qd.T, qdd.T, float(w))
    return r.T, r1.T, r2.T


def error_dynamics_poles(P: float, D: float) -> np.ndarray:
    """Roots of s^2 + D s + P (the output-error dynamics of Eq. 45) [1/s]."""
    return np.roots([1.0, D, P])

"""A model's check report: coordinates, derived constants, a rest pose, the bending
frequencies with the actuators locked and the zero dynamics (the paper, Sect. 3.2.3,
Eqs. 26 to 30) at that pose: what ``flexinv models check FILE`` prints.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.model import Model
from flexinv.solvers.zero_dynamics import zero_dynamics


def locked_actuator_frequencies(model: Model, q: np.ndarray) -> np.ndarray:
    """Eigenfrequencies [Hz] of the linearized free motion with the actuated coordinates
    locked, at a rest pose q (zero velocity, zero deformation), shape (f_e,).

    The remaining coordinates move in the null space N of the constraint Jacobian
    restricted to them; the generalized eigenproblem of N^T K N and N^T M N (K the Hessian
    of V) gives the frequencies. At a rest pose the multipliers vanish, so the constraints'
    curvature adds no stiffness.
    """
    q = np.asarray(q, dtype=float)
    free = [k for k in range(model.n_q) if k not in model.actuated]
    K = np.array(ca.Function("K", [model.q_sym], [ca.hessian(model.V_expr, model.q_sym)[0]])(q))
    M = np.array(model.M(q))
    N = (scipy.linalg.null_space(np.array(model.C(q))[:, free]) if model.n_c
         else np.eye(len(free)))
    Kr = N.T @ K[np.ix_(free, free)] @ N
    Mr = N.T @ M[np.ix_(free, free)] @ N
    lam = scipy.linalg.eigh(Kr, Mr, eigvals_only=True)
    lam = lam[lam > 1e-9 * max(1.0, float(np.abs(lam).max(initial=0.0)))]
    return np.sqrt(lam) / (2 * math.pi)


def check_report(model: Model, r: np.ndarray, w: float = 1.0) -> dict[str, Any]:
    """The JSON-able check report of ``model`` at the end-effector position r [m].

    Raises
    ------
    FlexinvError
        ``outside_workspace`` when no rest pose reaches r.
    """
    inv = InverseModel(model, w)
    q = inv.pose(np.asarray(r, dtype=float))
    zd = zero_dynamics(inv, np.asarray(r, dtype=float))
    ev = zd.eigenvalues
    return {
        "name": model.name,
        "coordinates": list(model.q_names), "inputs": list(model.u_names),
        "outputs": list(model.r_names), "actuated": list(model.structure.actuated),
        "elastic": list(model.structure.elastic), "n_constraints": model.n_c,
        "constants": model.constants,
        "rest_pose": {"r": [float(x) for x in np.atleast_1d(r)],
                      "q": dict(zip(model.q_names, (float(x) for x in q), strict=True))},
        "locked_actuator_frequencies_hz": [float(f) for f in
                                           locked_actuator_frequencies(model, q)],
        "zero_dynamics": {
            "w": float(w), "dimension": int(ev.size),
            "eigenvalues": [[float(z.real), float(z.imag)] for z in ev],
            "hyperbolic": zd.hyperbolic,
            "minimum_phase": zd.asymptotically_stable,
        },
    }

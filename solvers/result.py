"""The one result type of every inversion method (issue 2, Sect. 6; style rule 1)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: signal name -> (attribute, documented unit). ``t`` has shape (N,), every other (N, k).
SIGNALS: dict[str, str] = {
    "t": "s",
    "q": "chain coordinates [m or rad] (qe in m)",
    "qd": "chain velocities [m/s or rad/s]",
    "qdd": "chain accelerations [m/s^2 or rad/s^2]",
    "u": "motor currents [A]",
    "lambda": "Lagrange multipliers of the geometric constraints [N]",
    "r": "predicted exact end-effector position [m]",
    "r_desired": "desired output r_d [m]",
}


@dataclass
class InversionResult:
    """Outcome of a model inversion, sampled on the rig's time grid.

    Attributes
    ----------
    success : bool
        True when the solver converged and every check passed.
    status : int
        0 converged; 1 iteration limit; 2 numerical failure; 3 refused (see ``message``).
    message : str
        What happened, in words.
    method : str
        ``rigid``, ``redefined``, ``exact`` (or a later method name).
    t : ndarray, shape (N,)
        Sample times [s], spaced by the task's sample time.
    q, qd, qdd : ndarray, shape (N, f)
        Chain coordinates of the task's model and their derivatives (qe = 0 for ``rigid``).
    u : ndarray, shape (N, f_a)
        Inputs (motor currents) [A].
    lam : ndarray, shape (N, n_c)
        Lagrange multipliers of the geometric constraints (n_c may be 0).
    r : ndarray, shape (N, f_o)
        Exact end-effector position predicted by the model from ``q`` [m].
    r_desired : ndarray, shape (N, f_o)
        The desired trajectory r_d at the sample times [m].
    names : dict
        ``{"q": [...], "u": [...], "r": [...], "actuated": [...]}``.
    diagnostics : dict
        JSON-serialisable facts: method, w, zero-dynamics eigenvalues, residuals, wall
        time, iteration counts, limit margins, horizon windows.
    """

    success: bool
    status: int
    message: str
    method: str
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    u: np.ndarray
    lam: np.ndarray
    r: np.ndarray
    r_desired: np.ndarray
    names: dict[str, list[str]]
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def signals(self) -> dict[str, np.ndarray]:
        """The sampled signals under their document names (``lambda`` for ``lam``)."""
        return {
            "t": self.t, "q": self.q, "qd": self.qd, "qdd": self.qdd, "u": self.u,
            "lambda": self.lam, "r": self.r, "r_desired": self.r_desired,
        }

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

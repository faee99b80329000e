"""The one explicit integrator: a step of classical Runge-Kutta (RK4).

Used for the causal IVP of the redefined output (Eq. 21, method ``redefined``), for the
forward dynamics of the simulated rig (Eq. 35, ``plant_sim/plant.py``) and for the process
model of the unscented Kalman filter (``solvers/ukf.py``). The step is written with
arithmetic operators only, so the same code builds a CasADi SX/MX expression or evaluates
numpy arrays, one state or a stack of states at once (the operations are elementwise).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

X = TypeVar("X")


def rk4_step(f: Callable[[X, Any], X], x: X, h: Any, inputs: tuple[Any, Any, Any]
             = (None, None, None)) -> X:
    """One step of classical RK4 for x' = f(x, p).

    Parameters
    ----------
    f : callable
        ``f(x, p)``, the right-hand side; same shape as ``x``.
    x : casadi SX/MX/DM or ndarray, shape (n,) or (n, m)
        The state at the start of the step.
    h : float or casadi expression
        The step length [s].
    inputs : (p0, p_mid, p1)
        What ``f`` needs besides the state at the step's start, midpoint (stages 2 and 3)
        and end; ``(None, None, None)`` for an autonomous ``f``.

    Returns
    -------
    Same type and shape as ``x``: the state after the step (fourth order in h).
    """
    p0, pm, p1 = inputs
    k1 = f(x, p0)
    k2 = f(x + 0.5 * h * k1, pm)
    k3 = f(x + 0.5 * h * k2, pm)
    k4 = f(x + h * k3, p1)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

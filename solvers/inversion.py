"""Model inversion with servo constraints: the methods of Table 1 behind one entry point.

* ``rigid`` (:func:`~flexinv.solvers.rigid_inversion.solve_rigid`): the equivalent rigid
  model, inverse kinematics by root finding with continuation, inputs by Eq. 24.
* ``redefined`` (:func:`~flexinv.solvers.redefined_inversion.solve_redefined`): the
  redefined output r_re(q; w) (Eq. 32), the causal IVP in chain coordinates (Eq. 21),
  refused when its zero dynamics is unstable.
* ``exact`` (:func:`~flexinv.solvers.exact_inversion.solve_exact`): the exact end-effector,
  stable inversion as a two-point BVP (Sect. 3.2.5) by collocation or by scipy.
* ``adapted`` (:func:`~flexinv.solvers.adaptation.solve_adapted`): the redefined inversion
  of the trajectory adapted to the exact solution (end of Sect. 4.2).
* ``optimal`` (:func:`~flexinv.solvers.optimal_inversion.solve_optimal_inversion`): the
  closest feasible feedforward under the model's limits, an OCP on a collocation grid.

All return one :class:`~flexinv.solvers.result.InversionResult` on the sample grid, in the
task model's chain coordinates. :data:`METHODS` is the one lookup table; each method's
options class is :data:`flexinv.solvers.options.METHOD_OPTIONS`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.adaptation import solve_adapted
from flexinv.solvers.exact_inversion import solve_exact
from flexinv.solvers.model import Model
from flexinv.solvers.optimal_inversion import solve_optimal_inversion
from flexinv.solvers.options import METHOD_OPTIONS, InversionTask, MethodOptions
from flexinv.solvers.redefined_inversion import solve_redefined
from flexinv.solvers.result import InversionResult
from flexinv.solvers.rigid_inversion import solve_rigid

#: the one table of inversion methods: name -> solver(model, task, options)
METHODS: dict[str, Callable[[Model, InversionTask, Any], InversionResult]] = {
    "rigid": solve_rigid,
    "redefined": solve_redefined,
    "exact": solve_exact,
    "adapted": solve_adapted,
    "optimal": solve_optimal_inversion,
}


def solve_inversion(model: Model, task: InversionTask, method: str,
                    options: MethodOptions | None = None) -> InversionResult:
    """Invert ``model`` along ``task`` by the named method (:data:`METHODS`).

    Parameters
    ----------
    model : Model
    task : InversionTask
    method : str
        A key of :data:`METHODS`.
    options : MethodOptions, optional
        An instance of the method's options class (``METHOD_OPTIONS[method]``); default:
        its defaults.

    Raises
    ------
    FlexinvError
        ``invalid_task`` at ``/method`` for an unknown method.
    TypeError
        For options of another method's class.
    """
    if method not in METHODS:
        raise FlexinvError("invalid_task", f"unknown method {method!r}; known: {sorted(METHODS)}",
                           "/method")
    cls = METHOD_OPTIONS[method]
    if options is None:
        options = cls()
    elif not isinstance(options, cls):
        raise TypeError(f"options of method {method!r} must be {cls.__name__}, got "
                        f"{type(options).__name__}")
    return METHODS[method](model, task, options)

"""Method ``exact`` (Table 1, third row): stable inversion of the exact end-effector.

The two-point BVP of ``solvers/stable_inversion.py`` (boundary conditions from the zero
dynamics at the start and end rest poses, Eqs. 29, 30), solved by the backend the options
name: ``casadi`` (direct collocation and Newton, :func:`solve_stable_inversion`) or
``scipy_bvp`` (the peer, :func:`solve_stable_inversion_scipy`).
"""

from __future__ import annotations

from flexinv.solvers.model import Model
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.result import InversionResult
from flexinv.solvers.scipy_bvp import solve_stable_inversion_scipy
from flexinv.solvers.stable_inversion import solve_stable_inversion


def solve_exact(model: Model, task: InversionTask, options: ExactOptions | None = None
                ) -> InversionResult:
    """Bounded noncausal inverse for the exact end-effector by ``options.backend``.

    See :func:`~flexinv.solvers.stable_inversion.solve_stable_inversion` for the
    parameters, the result and the errors.
    """
    options = options or ExactOptions()
    if options.backend == "scipy_bvp":
        return solve_stable_inversion_scipy(model, task, options)
    return solve_stable_inversion(model, task, options)

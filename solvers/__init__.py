"""flexinv.solvers: everything numerical (no I/O, no network).

The entry points are :func:`flexinv.solvers.tasks.solve_task` (a task document in, a result
out) and :func:`flexinv.solvers.inversion.solve_inversion` (a model and an
:class:`~flexinv.solvers.options.InversionTask`).
"""

import casadi as _casadi

__version__ = "0.1.0"
#: enters every result id: a new solver or casadi version never reuses a stored result
SOLVER_VERSION = f"flexinv-{__version__}+casadi-{_casadi.__version__}"

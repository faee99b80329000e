"""flexinv.solvers: everything numerical (no I/O, no network).

The entry points are :func:`flexinv.solvers.tasks.solve_task` (a task document in, a result
out) and :func:`flexinv.solvers.inversion.solve_inversion` (a model and an
:class:`~flexinv.solvers.options.InversionTask`).
"""

from flexinv._version import __version__


def __getattr__(name: str) -> str:
    # SOLVER_VERSION enters every result id, so a new solver or casadi version never
    # reuses a stored result. Computed on first use: importing casadi takes a second, and
    # the command line's light commands (submit, batch) should not pay for it.
    if name == "SOLVER_VERSION":
        import casadi

        return f"flexinv-{__version__}+casadi-{casadi.__version__}"
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

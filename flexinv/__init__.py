"""flexinv: noncausal feedforward for flexible-link robots by model inversion.

The public Python API::

    import flexinv

    model = flexinv.load_model("flexible_parallel_robot")
    line = flexinv.Line(start=[0.0, -0.55], end=[0.2, -0.35], t_start=1.0, duration=0.5)
    res = flexinv.solve(model, line, "exact", horizon=(0.0, 2.0))
    res.success, res.u.shape          # (True, (4001, 2)): motor currents [A]

:func:`solve` writes its arguments as a task document and runs :func:`solve_task`, the
path of ``flexinv solve`` and of the service. The names are loaded on first use, so
``import flexinv`` stays light (no CasADi until a solver is used). The subpackages are
``flexinv.solvers`` (numerics, no I/O), ``flexinv.schemas`` (documents),
``flexinv.service``, ``flexinv.client`` and ``flexinv.plant_sim``;
``docs/architecture.md`` describes how they fit together.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from flexinv.schemas.errors import FlexinvError

if TYPE_CHECKING:
    from flexinv.solvers.model import Model

from flexinv._version import __version__

__all__ = [
    "Arc",
    "Circle",
    "FlexinvError",
    "InversionResult",
    "Line",
    "Rest",
    "Samples",
    "Sequence",
    "Waypoints",
    "__version__",
    "learn",
    "load_model",
    "simulate",
    "solve",
    "solve_task",
]

#: public name -> (module, attribute), imported on first access
_LAZY: dict[str, tuple[str, str]] = {
    "Line": ("flexinv.solvers.trajectories", "LineTrajectory"),
    "Arc": ("flexinv.solvers.trajectories", "ArcTrajectory"),
    "Circle": ("flexinv.solvers.trajectories", "CircleTrajectory"),
    "Rest": ("flexinv.solvers.trajectories", "RestTrajectory"),
    "Sequence": ("flexinv.solvers.trajectories", "SequenceTrajectory"),
    "Samples": ("flexinv.solvers.trajectories", "SampledTrajectory"),
    "Waypoints": ("flexinv.solvers.trajectories", "WaypointTrajectory"),
    "InversionResult": ("flexinv.solvers.result", "InversionResult"),
    "solve": ("flexinv.solvers.tasks", "solve"),
    "solve_task": ("flexinv.solvers.tasks", "solve_task"),
    "simulate": ("flexinv.client.rig_loop", "simulate"),
    "learn": ("flexinv.client.learning", "learn"),
}
_SUBPACKAGES = frozenset({"solvers", "schemas", "service", "client", "plant_sim",
                          "zenoh_config"})


def load_model(name: str = "flexible_parallel_robot",
               parameters: Mapping[str, Any] | None = None,
               options: Mapping[str, Any] | None = None) -> Model:
    """Load a model: its parameters, limits and CasADi functions (the paper, Eq. 2).

    Parameters
    ----------
    name : str or path-like or dict
        A built-in model name (``flexible_parallel_robot``, ``flexible_cart``), the path
        of a JSON model file (``schemas/model.schema.json``), or such a document parsed.
    parameters : mapping, optional
        Values that replace the model's parameters (SI units, checked physically; each
        within a factor 1000 of the model file's value).
    options : mapping, optional
        The kinematics options, a task's ``model.options``: ``{"geometric_stiffening":
        True}`` keeps the second-order axial shortening of the flexible link, so that the
        axial inertial load stiffens its bending mode; default: the linear elastic model.

    Returns
    -------
    Model

    Raises
    ------
    FlexinvError
        ``unknown_model`` for an unknown name, ``invalid_task`` naming a parameter or an
        option.
    """
    from flexinv.solvers.model import load_model as _load

    return _load(name, parameters, options=options)


def __getattr__(name: str) -> Any:
    if name in _SUBPACKAGES:
        return importlib.import_module(f"{__name__}.{name}")
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, attr = _LAZY[name]
    try:
        value = getattr(importlib.import_module(module), attr)
    except ModuleNotFoundError as exc:
        if exc.name != module:  # a dependency is missing: say which
            raise
        raise AttributeError(f"flexinv.{name} is not available in this version: {module} "
                             "does not exist") from exc
    except AttributeError as exc:
        raise AttributeError(f"flexinv.{name} is not available in this version: {module} "
                             f"has no {attr!r}") from exc
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

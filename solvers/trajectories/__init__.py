"""Desired end-effector trajectories r_d(t) and their time derivatives.

A task document carries its desired output trajectory as the member ``trajectory``, a dict
whose ``kind`` selects one of :data:`TRAJECTORY_KINDS`:

* ``line``: straight line, rest-to-rest path profile ``poly7`` (C3) or ``quintic`` (C2);
* ``arc`` / ``circle``: circular arc or full turns about a centre (two outputs only);
* ``rest``: constant pose;
* ``sequence``: segments (line, rest, arc, circle) chained end to start;
* ``samples``: sampled r(t), interpolated by a clamped quintic spline;
* ``waypoints``: minimum-jerk interpolation of waypoints with optional speed and
  acceleration bounds, by a QP solved with OSQP.

Every trajectory is at rest outside ``t_motion`` and is evaluated vectorized::

    traj = trajectory_from_document(task["trajectory"], n_out=2)
    d = traj.evaluate(t, order=2)     # (3, N, 2): r_d, r_d', r_d''

Units are SI: positions in m (or whatever unit the model's outputs use), times in s, angles
in rad. Invalid arguments or documents raise :class:`~flexinv.schemas.errors.FlexinvError`
with code ``invalid_task`` and a JSON pointer to the offending member; the checks are the
constructors', which ``from_document`` calls.

Modules: ``base`` (the base class, the path profiles, the field checks), ``primitives``
(rest, line, arc, circle, sequence), ``splines`` (samples), ``waypoints`` (the QP),
``csv_samples`` (CSV reading).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from flexinv.solvers.trajectories.base import (
    MAX_ORDER,
    PROFILES,
    DesiredTrajectory,
    fail,
    profile_derivatives,
)
from flexinv.solvers.trajectories.csv_samples import samples_from_csv
from flexinv.solvers.trajectories.primitives import (
    ArcTrajectory,
    CircleTrajectory,
    LineTrajectory,
    RestTrajectory,
    SequenceTrajectory,
)
from flexinv.solvers.trajectories.splines import SampledTrajectory
from flexinv.solvers.trajectories.waypoints import WaypointTrajectory

__all__ = [
    "MAX_ORDER",
    "PROFILES",
    "TRAJECTORY_KINDS",
    "ArcTrajectory",
    "CircleTrajectory",
    "DesiredTrajectory",
    "LineTrajectory",
    "RestTrajectory",
    "SampledTrajectory",
    "SequenceTrajectory",
    "WaypointTrajectory",
    "profile_derivatives",
    "samples_from_csv",
    "trajectory_from_document",
]

#: The one lookup table kind name -> class.
TRAJECTORY_KINDS: dict[str, type[DesiredTrajectory]] = {
    cls.kind: cls
    for cls in (
        LineTrajectory, ArcTrajectory, CircleTrajectory, RestTrajectory, SequenceTrajectory,
        SampledTrajectory, WaypointTrajectory,
    )
}


def trajectory_from_document(
    doc: dict, n_out: int, path: str = "/trajectory"
) -> DesiredTrajectory:
    """Validate a ``trajectory`` document and build the trajectory.

    Parameters
    ----------
    doc : dict
        The ``trajectory`` member of a task document.
    n_out : int
        Number of outputs of the model (2 for the planar robot, 1 for the cart).
    path : str, default "/trajectory"
        JSON pointer of ``doc`` in the task, prefixed to error paths.

    Returns
    -------
    DesiredTrajectory

    Raises
    ------
    FlexinvError
        ``invalid_task`` naming the field, the value and its JSON pointer.
    """
    if isinstance(n_out, bool) or not isinstance(n_out, int | np.integer) or n_out < 1:
        raise ValueError(f"n_out must be a positive integer, got {n_out!r}")
    if not isinstance(doc, Mapping):
        raise fail(f"the trajectory must be an object, got {type(doc).__name__}", path)
    kind = doc.get("kind")
    if kind not in TRAJECTORY_KINDS:
        raise fail(
            f"unknown trajectory kind {kind!r} (known: {', '.join(sorted(TRAJECTORY_KINDS))})",
            f"{path}/kind",
        )
    return TRAJECTORY_KINDS[kind].from_document(doc, int(n_out), path)

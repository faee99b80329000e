"""The sample grid of a result and the desired trajectory on it.

Every method returns its result on the grid of :func:`time_grid`: the task's horizon, or
the auto horizon, which adds the pre- and postactuation windows of the internal dynamics
(Sect. 3.2.5: the noncausal inverse starts before and ends after the motion) and a rest
margin around the motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flexinv.solvers.options import InversionTask

#: auto horizon: rest margin kept before and after the motion by every method [s]
REST_MARGIN = 0.1
#: auto horizon: longest postactuation window added for a slowly decaying internal dynamics [s]
MAX_WINDOW = 5.0


@dataclass(frozen=True)
class SampledTrajectory:
    """r_d and its first two derivatives on the output grid, shapes (N,) and (N, f_o)."""

    t: np.ndarray
    rd: np.ndarray
    rd1: np.ndarray
    rd2: np.ndarray


def window_from_eigenvalues(re: np.ndarray, tail_tol: float, scale: float = 1.0) -> float:
    """Time for modes with decay rates |re| [1/s] to fall from ``scale`` to ``tail_tol`` [s]."""
    rate = float(np.min(np.abs(re))) if len(re) else math.inf
    return min(math.log(scale / tail_tol) / rate, MAX_WINDOW) if rate > 0 else MAX_WINDOW


def time_grid(task: InversionTask, pre: float = 0.0, post: float = 0.0) -> np.ndarray:
    """Sample times of the result, shape (N,): the task's horizon or the auto horizon."""
    dt = task.sample_time
    if task.horizon == "auto":
        t_a, t_b = task.trajectory.t_motion
        t0, tF = t_a - max(pre, REST_MARGIN), t_b + max(post, REST_MARGIN)
    else:
        t0, tF = task.horizon  # InversionTask ensures finite t0 < tF
    n = int(math.floor((tF - t0) / dt + 1e-9)) + 1
    return t0 + dt * np.arange(n)


def sample(task: InversionTask, t: np.ndarray) -> SampledTrajectory:
    """r_d, r_d', r_d'' of the task's trajectory at the times ``t`` [s]."""
    d = task.trajectory.evaluate(t, order=2)
    return SampledTrajectory(t, d[0], d[1], d[2])

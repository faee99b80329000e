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

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.options import InversionTask

#: auto horizon: rest margin kept before and after the motion by every method [s]
REST_MARGIN = 0.1
#: auto horizon: longest postactuation window added for a slowly decaying internal dynamics [s]
MAX_WINDOW = 5.0
#: longest time window of one result [s] (explicit horizon, or the motion's extent plus the
#: rest margins for the auto horizon); the service's default ``max_horizon``
MAX_HORIZON = 120.0
#: most output samples of one result (horizon / sample_time + 1); the service's default
#: ``max_samples``
MAX_SAMPLES = 240_001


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


def result_bytes_per_sample(n_q: int, n_u: int, n_c: int, n_r: int) -> int:
    """Bytes of one sample of a result: float64 t, q, qd, qdd (n_q each), u and the voltage
    (n_u each), lambda (n_c), r and r_desired (n_r each); the solvers' work arrays come on
    top."""
    return 8 * (1 + 3 * n_q + 2 * n_u + n_c + 2 * n_r)


def _too_large(what: str, value: float | None, limit: float, path: str, text: str,
               bytes_per_sample: int, samples: float) -> FlexinvError:
    need = samples * bytes_per_sample
    return FlexinvError(
        "too_large", f"{text} (the result alone would need about {need / 1e9:.3g} GB, "
        f"{bytes_per_sample} bytes per sample)", path,
        {"limit": what, "value": value, "max": limit, "bytes": need if math.isfinite(need)
         else None})


def check_size(horizon: tuple[float, float] | str, sample_time: float,
               t_motion: tuple[float, float], bytes_per_sample: int,
               max_horizon: float = MAX_HORIZON, max_samples: int = MAX_SAMPLES) -> None:
    """Refuse a result too long or with too many samples before any work (``too_large``).

    Parameters
    ----------
    horizon : (float, float) or "auto"
        The task's horizon [s]; for ``auto`` the motion's extent plus the rest margins, a
        lower bound of the auto horizon, is checked.
    sample_time : float
        The output sample time [s].
    t_motion : (float, float)
        Start and end of the motion [s].
    bytes_per_sample : int
        :func:`result_bytes_per_sample` of the model, for the estimate in the message.
    max_horizon : float
        Longest time window [s].
    max_samples : int
        Most output samples.

    Raises
    ------
    FlexinvError
        ``too_large`` at ``/horizon`` (explicit) or ``/trajectory`` (auto) for the window,
        at ``/sample_time`` for the samples, with the memory the result would need.
    """
    if horizon == "auto":
        span, path = float(t_motion[1] - t_motion[0]) + 2 * REST_MARGIN, "/trajectory"
    else:
        # finite by the schema, but their difference may overflow (-1e308 to 1e308)
        span, path = float(horizon[1]) - float(horizon[0]), "/horizon"
    # a tiny sample time (5e-324) makes the ratio infinite: compare before flooring
    ratio = span / float(sample_time) + 1e-9
    samples = math.floor(ratio) + 1 if math.isfinite(ratio) else math.inf
    if not span <= max_horizon:
        raise _too_large("horizon", span if math.isfinite(span) else None, max_horizon, path,
                         f"horizon {span:.6g} s exceeds the limit {max_horizon:.6g} s of one "
                         f"result", bytes_per_sample, samples)
    if not samples <= max_samples:
        count = f"{samples:.6g}" if math.isfinite(samples) else "infinitely many"
        raise _too_large("samples", samples if math.isfinite(samples) else None, max_samples,
                         "/sample_time", f"{count} output samples exceed the limit "
                         f"{max_samples} of one result", bytes_per_sample, samples)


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

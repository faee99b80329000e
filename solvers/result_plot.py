"""The figure of one inversion result: end-effector path and error, actuators and their
speeds, deformation, currents, with the motion's window and the limits.

It lives beside the result type so that :meth:`InversionResult.plot` needs nothing above
``flexinv.solvers``; matplotlib (the ``plot`` extra) is imported only when a figure is
drawn, with the Agg backend.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flexinv.schemas.errors import FlexinvError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_result", "pyplot", "save_figure"]


def pyplot():
    """matplotlib.pyplot on the Agg backend; ``invalid_task`` naming the extra if absent."""
    try:
        import matplotlib
    except ImportError as exc:
        raise FlexinvError("invalid_task", "plotting needs matplotlib: pip install "
                           "'flexinv[plot]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: "1 iterations", "1 Newton iterations": a count of one with a plural noun
_ONE_PLURAL = re.compile(r"(?<![\d.])1 ((?:[A-Za-z]+ )?iteration)s\b")


def singular_counts(text: str) -> str:
    """``text`` with "1 iterations" and "1 Newton iterations" in the singular."""
    return _ONE_PLURAL.sub(r"1 \1", text)


def motion_window(t: np.ndarray, r_desired: np.ndarray, tol: float = 1e-9
                  ) -> tuple[float, float] | None:
    """[t_a, t_b] [s] where the desired output moves (differs from its first and last
    sample by more than ``tol`` [m]), or None for a rest."""
    moving_from_start = np.abs(r_desired - r_desired[0]).max(axis=1) > tol
    moving_to_end = np.abs(r_desired - r_desired[-1]).max(axis=1) > tol
    if not moving_from_start.any():
        return None
    a = max(int(np.argmax(moving_from_start)) - 1, 0)
    b = min(len(t) - 1 - int(np.argmax(moving_to_end[::-1])) + 1, len(t) - 1)
    return float(t[a]), float(t[b])


def result_motion_window(result) -> tuple[float, float] | None:
    """[t_a, t_b] [s] of the desired motion of a result: its task's trajectory's
    ``t_motion`` where it carries its task, else :func:`motion_window` of its r_d."""
    doc = (result.task or {}).get("trajectory")
    if isinstance(doc, dict):
        from flexinv.solvers.trajectories import trajectory_from_document

        try:
            t_a, t_b = trajectory_from_document(doc, result.r_desired.shape[1]).t_motion
        except ValueError:
            pass
        else:
            return (float(t_a), float(t_b)) if t_b > t_a else None
    return motion_window(result.t, result.r_desired)


#: an input has started (or settled) where it differs from its first (last) sample by this
#: fraction of its largest such difference
INPUT_ONSET_FRACTION = 1e-3


def input_window(t: np.ndarray, u: np.ndarray) -> tuple[float, float] | None:
    """[t_start, t_end] [s] where any input differs from its first (last) sample by more
    than :data:`INPUT_ONSET_FRACTION` of its swing, or None for constant inputs."""
    if not np.all(np.isfinite(u)):
        return None
    d0, d1 = np.abs(u - u[0]), np.abs(u - u[-1])
    swing = max(d0.max(), d1.max())
    if swing == 0:
        return None
    on = (d0 > INPUT_ONSET_FRACTION * swing).any(axis=1)
    off = (d1 > INPUT_ONSET_FRACTION * swing).any(axis=1)
    return float(t[int(np.argmax(on))]), float(t[len(t) - 1 - int(np.argmax(off[::-1]))])


def model_limits(result) -> dict:
    """The operating limits of the result's model (its shipped model file's ``limits``),
    or {} where the result names no shipped model."""
    name = (result.task or {}).get("model", {}).get("name")
    if not isinstance(name, str):
        return {}
    from flexinv.solvers.model import model_document

    try:
        return dict(model_document(name).get("limits", {}))
    except (OSError, ValueError):
        return {}


def _limit_lines(ax, value, label: str, scale: float = 1.0) -> None:
    """Dotted lines at +-value (a number, or [lo, hi]) on a time panel."""
    lo, hi = (-value, value) if np.isscalar(value) else value
    ax.axhline(hi * scale, color="r", ls=":", lw=1.0, label=label)
    ax.axhline(lo * scale, color="r", ls=":", lw=1.0)


def _windows(ax, motion, inputs, label: bool) -> None:
    """The desired motion's window shaded and the inputs' start and end marked."""
    if motion is not None:
        ax.axvspan(*motion, color="0.85", alpha=0.6, lw=0,
                   label="desired motion" if label else None)
    if inputs is not None:
        for k, x in enumerate(inputs):
            ax.axvline(x, color="C2", ls="--", lw=0.9,
                       label=("inputs start / settle" if label and k == 0 else None))


def plot_result(result, path: str | Path | None, title: str | None = None,
                limits: dict | None = None) -> Path | Figure:
    """One figure with six panels: end-effector path, its error over time, actuators,
    actuator speeds, link deformation, currents.

    Every time panel shades the desired motion's window; the actuator and current panels
    mark where the inputs start before it (preactuation) and settle after it
    (postactuation); the speed and current panels draw the model's ``velocity`` and
    ``current`` limits where the model has them.

    Parameters
    ----------
    result : InversionResult
        The result to draw (not annotated: this module sits below the result type, whose
        :meth:`~flexinv.solvers.result.InversionResult.plot` calls it).
    path : str, path-like or None
        Image file (PNG, SVG or PDF by its suffix), or None for the open figure.
    title : str, optional
        Figure title; by default the method and the message.
    limits : dict, optional
        The model's limits; by default those of the model the result's task names.

    Returns
    -------
    Path or matplotlib.figure.Figure
        The path written, or the open figure when ``path`` is None.
    """
    plt = pyplot()
    names = result.names
    lim = model_limits(result) if limits is None else limits
    fig, ax = plt.subplots(3, 2, figsize=(11, 10), constrained_layout=True)
    t = result.t
    rd, r = result.r_desired, result.r
    motion = result_motion_window(result)
    inputs = input_window(t, result.u)
    a = ax[0, 0]
    if rd.shape[1] >= 2:
        a.plot(rd[:, 0] * 1e3, rd[:, 1] * 1e3, "k--", label="desired r_d")
        a.plot(r[:, 0] * 1e3, r[:, 1] * 1e3, label="predicted exact end-effector")
        a.set_xlabel(f"{names['r'][0]} [mm]")
        a.set_ylabel(f"{names['r'][1]} [mm]")
        a.axis("equal")
    else:
        a.plot(t, rd[:, 0] * 1e3, "k--", label="desired r_d")
        a.plot(t, r[:, 0] * 1e3, label="predicted exact output")
        _windows(a, motion, None, False)
        a.set_xlabel("t [s]")
        a.set_ylabel(f"{names['r'][0]} [mm]")
    a.set_title("end-effector")
    a.legend(fontsize=8)
    a = ax[0, 1]
    err = np.linalg.norm(r - rd, axis=1)
    a.plot(t, err * 1e3, label="|r - r_d|")
    finite_err = err[np.isfinite(err)]
    peak = float(finite_err.max()) if finite_err.size else float("nan")
    _windows(a, motion, None, True)
    _finish_panel(a, "error [mm]", f"end-effector error over time: max {peak * 1e3:.4g} mm")
    a = ax[1, 0]
    for n in names["actuated"]:
        k = names["q"].index(n)
        a.plot(t, result.q[:, k] * 1e3, label=f"{n}")
    _windows(a, motion, inputs, True)
    _finish_panel(a, "position [mm]", "actuators" + _lead(motion, inputs))
    a = ax[1, 1]
    for n in names["actuated"]:
        k = names["q"].index(n)
        a.plot(t, result.qd[:, k], label=f"{n}'")
    if "velocity" in lim:
        _limit_lines(a, lim["velocity"], f"velocity limit {lim['velocity']} m/s")
    _windows(a, motion, None, False)
    _finish_panel(a, "speed [m/s]", "actuator speeds")
    a = ax[2, 0]
    for k, n in enumerate(names["q"]):
        if n.startswith("qe"):
            a.plot(t, result.q[:, k] * 1e3, label=f"{n} (tip deflection)")
    _windows(a, motion, None, False)
    _finish_panel(a, "deflection [mm]", "link deformation")
    a = ax[2, 1]
    for k, n in enumerate(names["u"]):
        a.plot(t, result.u[:, k], label=n)
    if "current" in lim:
        _limit_lines(a, lim["current"], f"current limit {lim['current']} A")
    _windows(a, motion, inputs, False)
    _finish_panel(a, "current [A]", "motor currents (feedforward)")
    for a in ax.ravel():
        a.grid(True, alpha=0.3)
    fig.suptitle(title or f"{result.method}: {singular_counts(result.message)}", fontsize=10)
    return save_figure(fig, path)


def save_figure(fig, path: str | Path | None, dpi: int = 110) -> Path | Figure:
    """Write ``fig`` to ``path`` (PNG, SVG or PDF by suffix) and close it, returning the
    path; with ``path`` None, return the open figure."""
    if path is None:
        return fig
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def _finish_panel(a, ylabel: str, title: str) -> None:
    """Labels, title and legend of a time panel."""
    a.set_xlabel("t [s]")
    a.set_ylabel(ylabel)
    a.set_title(title)
    a.legend(fontsize=8)


def _lead(motion, inputs) -> str:
    """How long the inputs start before and settle after the desired motion."""
    if motion is None or inputs is None:
        return ""
    pre, post = motion[0] - inputs[0], inputs[1] - motion[1]
    return (f": inputs start {pre * 1e3:.0f} ms before the motion, settle "
            f"{post * 1e3:.0f} ms after it")

"""The figure of one inversion result: end-effector path, deformation, actuators, currents.

It lives beside the result type so that :meth:`InversionResult.plot` needs nothing above
``flexinv.solvers``; matplotlib (the ``plot`` extra) is imported only when a figure is
drawn, with the Agg backend.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

from flexinv.schemas.errors import FlexinvError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_result", "pyplot"]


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


def plot_result(result, path: str | Path | None, title: str | None = None) -> Path | Figure:
    """One figure with four panels: end-effector, link deformation, actuators, currents.

    Parameters
    ----------
    result : InversionResult
        The result to draw (not annotated: this module sits below the result type, whose
        :meth:`~flexinv.solvers.result.InversionResult.plot` calls it).
    path : str, path-like or None
        Image file (PNG, SVG or PDF by its suffix), or None for the open figure.
    title : str, optional
        Figure title; by default the method and the message.

    Returns
    -------
    Path or matplotlib.figure.Figure
        The path written, or the open figure when ``path`` is None.
    """
    plt = pyplot()
    names = result.names
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    t = result.t
    rd, r = result.r_desired, result.r
    a = ax[0, 0]
    if rd.shape[1] >= 2:
        a.plot(rd[:, 0] * 1e3, rd[:, 1] * 1e3, "k--", label="desired r_d")
        a.plot(r[:, 0] * 1e3, r[:, 1] * 1e3, label="predicted exact end-effector")
        a.set_xlabel("x [mm]")
        a.set_ylabel("y [mm]")
        a.axis("equal")
    else:
        a.plot(t, rd[:, 0] * 1e3, "k--", label="desired r_d")
        a.plot(t, r[:, 0] * 1e3, label="predicted exact output")
        a.set_xlabel("t [s]")
        a.set_ylabel(f"{names['r'][0]} [mm]")
    a.set_title("end-effector")
    a.legend(fontsize=8)
    a = ax[0, 1]
    for k, n in enumerate(names["q"]):
        if n.startswith("qe"):
            a.plot(t, result.q[:, k] * 1e3, label=f"{n} (tip deflection)")
    a.set_xlabel("t [s]")
    a.set_ylabel("deflection [mm]")
    a.set_title("link deformation")
    a.legend(fontsize=8)
    a = ax[1, 0]
    for n in names["actuated"]:
        k = names["q"].index(n)
        a.plot(t, result.q[:, k] * 1e3, label=f"{n}")
    a.set_xlabel("t [s]")
    a.set_ylabel("position [mm]")
    a.set_title("actuators")
    a.legend(fontsize=8)
    a = ax[1, 1]
    for k, n in enumerate(names["u"]):
        a.plot(t, result.u[:, k], label=n)
    a.set_xlabel("t [s]")
    a.set_ylabel("current [A]")
    a.set_title("motor currents (feedforward)")
    a.legend(fontsize=8)
    for a in ax.ravel():
        a.grid(True, alpha=0.3)
    fig.suptitle(title or f"{result.method}: {singular_counts(result.message)}", fontsize=10)
    if path is None:
        return fig
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

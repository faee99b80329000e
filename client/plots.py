"""Pictures a person wants of a result: the end-effector path, deformation, actuators,
currents. matplotlib is imported here only (the ``plot`` extra), with the Agg backend."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.result import InversionResult


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:
        raise FlexinvError("invalid_task", "plotting needs matplotlib: pip install "
                           "'flexinv[plot]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_result(result: InversionResult, path: str | Path, title: str | None = None) -> Path:
    """One figure with four panels; returns the path written (PNG, SVG or PDF by suffix)."""
    plt = _pyplot()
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
    fig.suptitle(title or f"{result.method}: {result.message}", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_comparison(results: dict[str, InversionResult], path: str | Path) -> Path:
    """Currents and deflection of several results over time (e.g. rigid/redefined/exact)."""
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for label, res in results.items():
        ax[0].plot(res.t, res.u[:, 0], label=f"{label}: {res.names['u'][0]}")
        if "qe" in res.names["q"]:
            ax[1].plot(res.t, res.q[:, res.names["q"].index("qe")] * 1e3, label=label)
    ax[0].set_xlabel("t [s]")
    ax[0].set_ylabel("current [A]")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("qe [mm]")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def finite(x: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(x)))

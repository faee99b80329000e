"""Pictures a person wants of a result: the end-effector path, deformation, actuators,
currents. matplotlib is imported here only (the ``plot`` extra), with the Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.result import InversionResult

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:
        raise FlexinvError("invalid_task", "plotting needs matplotlib: pip install "
                           "'flexinv[plot]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_result(result: InversionResult, path: str | Path | None,
                title: str | None = None) -> Path | Figure:
    """One figure with four panels: end-effector, link deformation, actuators, currents.

    Returns the path written (PNG, SVG or PDF by its suffix), or, when ``path`` is None,
    the open figure (:meth:`InversionResult.plot`).
    """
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
    if path is None:
        return fig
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


def plot_ukf_errors(runs: dict[str, list], path: str | Path, t_eval: float = 0.2,
                    fraction: float = 0.1, t_head: float = 0.05) -> Path:
    """Error of the state estimate against the true state, first run of every case.

    Parameters
    ----------
    runs : dict of str to list of UKFRun
        ``ukf_error_experiment(...)["runs"]`` (:class:`flexinv.client.experiments_feedback.
        UKFRun`: t, x_true, x_hat, x_std, r_true, r_hat, elastic, actuated, seed).
    path : str or Path
        PNG, SVG or PDF by suffix.
    t_eval : float
        Start of the evaluation window of the linear panels [s].
    fraction : float
        Convergence threshold drawn on the log panel (fraction of the initial error).
    t_head : float
        End of the log panel (the convergence from the wrong start) [s].
    """
    plt = _pyplot()
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    for i, (label, rs) in enumerate(runs.items()):
        r = rs[0]
        col = f"C{i}"
        t, e = r.t, r.x_hat - r.x_true
        sel = t >= t_eval
        j = r.elastic[0]
        name = f"{label}, seed {r.seed}"
        head = t <= t_head
        ax[0, 0].semilogy(t[head], np.abs(e[head, j]) * 1e3, col, lw=0.8, marker=".",
                          ms=3, label=name)
        if i == 0:
            ax[0, 0].axhline(fraction * abs(e[0, j]) * 1e3, color="k", ls=":", lw=0.8,
                             label=f"{fraction * 100:g} % of the initial error")
        ax[0, 1].plot(t[sel], e[sel, j] * 1e6, col, lw=0.6, label=name)
        ax[0, 1].fill_between(t[sel], -2e6 * r.x_std[sel, j], 2e6 * r.x_std[sel, j],
                              color=col, alpha=0.15, lw=0, label=f"{label}: +-2 sigma (P)")
        for m, a in enumerate(r.actuated):
            ax[1, 0].plot(t[sel], e[sel, a] * 1e6, col, lw=0.6, alpha=1.0 - 0.4 * m,
                          label=f"{name}: {r.names[a]}")
        ee = np.linalg.norm(r.r_hat - r.r_true, axis=1)
        ax[1, 1].plot(t[sel], ee[sel] * 1e6, col, lw=0.6, label=name)
    ax[0, 0].set_title(f"deformation error |qe_hat - qe| from the wrong start, "
                       f"t <= {t_head:g} s")
    ax[0, 0].set_ylabel("[mm]")
    ax[0, 1].set_title(f"deformation error qe_hat - qe, t >= {t_eval:g} s")
    ax[0, 1].set_ylabel("[um]")
    ax[1, 0].set_title("slider position error s_hat - s")
    ax[1, 0].set_ylabel("[um]")
    ax[1, 1].set_title("end-effector error |r(q_hat) - r_true|")
    ax[1, 1].set_ylabel("[um]")
    for a in ax.ravel():
        a.set_xlabel("t [s]")
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("UKF on the simulated rig: estimate minus true state (exact feedforward, "
                 "reference line)", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def finite(x: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(x)))

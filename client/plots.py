"""Figures of several results and of the estimators' experiments; the figure of one result
is :func:`flexinv.solvers.result_plot.plot_result` (re-exported here). matplotlib is
imported only when a figure is drawn (the ``plot`` extra), with the Agg backend."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flexinv.solvers.result import InversionResult
from flexinv.solvers.result_plot import plot_result, pyplot

__all__ = ["finite", "plot_comparison", "plot_result", "plot_ukf_errors", "plot_workspace",
           "pyplot"]


def plot_comparison(results: dict[str, InversionResult], path: str | Path) -> Path:
    """Currents and deflection of several results over time (e.g. rigid/redefined/exact)."""
    plt = pyplot()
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
    plt = pyplot()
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


#: fill colour of each region of ``flexinv.solvers.workspace.REGIONS`` (reachable first)
WORKSPACE_COLOURS = ("#b8e0b0", "#ffffff", "#9e9e9e", "#f2c48d", "#c6b3e6", "#9fc5e8")


def plot_workspace(model, wmap: dict, path: str | Path | None):
    """The reachable region of a two-output model, its limits and the singularity margin.

    Parameters
    ----------
    model : Model
    wmap : dict
        :func:`flexinv.solvers.workspace.workspace_map` of ``model``.
    path : str, Path or None
        PNG, SVG or PDF by suffix; None returns the open figure.
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    from flexinv.solvers.post_processing import NEAR_SINGULAR_COND
    from flexinv.solvers.workspace import REGIONS

    plt = pyplot()
    x, y, code = wmap["x"] * 1e3, wmap["y"] * 1e3, wmap["code"]
    fig, ax = plt.subplots(figsize=(9, 3.6), constrained_layout=True)
    ax.pcolormesh(x, y, code, cmap=ListedColormap(WORKSPACE_COLOURS), vmin=-0.5,
                  vmax=len(REGIONS) + 0.5, shading="nearest")
    handles = [Patch(color=WORKSPACE_COLOURS[0], label="reachable")]
    handles += [Patch(facecolor=WORKSPACE_COLOURS[k + 1], edgecolor="0.6",
                      label=f"outside: {name}") for k, name in enumerate(REGIONS)
                if (code == k + 1).any()]
    with np.errstate(divide="ignore", invalid="ignore"):
        logc = np.log10(np.where(np.isfinite(wmap["cond"]), wmap["cond"], 1e300))
    styles = {"stroke": ("C0", "-"), "min_gap": ("C1", "-"), "a1": ("C3", "-"),
              "a2": ("C4", ":")}
    for name, margin in wmap["margins"].items():
        if np.nanmin(margin) < 0 < np.nanmax(margin):
            colour, ls = styles.get(name, ("k", "-"))
            ax.contour(x, y, margin, levels=[0.0], colors=colour, linestyles=ls,
                       linewidths=1.4)
            handles.append(plt.Line2D([], [], color=colour, ls=ls,
                                      label=f"limit {name} = {model.limits[name]}"))
    if logc.min() < np.log10(NEAR_SINGULAR_COND) < logc.max():
        ax.contour(x, y, logc, levels=[np.log10(NEAR_SINGULAR_COND)], colors="k",
                   linestyles="--", linewidths=1.0)
        handles.append(plt.Line2D([], [], color="k", ls="--", label=f"singularity margin: "
                                  f"cond(Delta) = {NEAR_SINGULAR_COND:g}"))
    ok = code == 0
    if ok.any():  # the reachable region and as much again around it, within the box
        iy, ix = np.nonzero(ok)
        for lo, hi, v, setter in ((ix.min(), ix.max(), x, ax.set_xlim),
                                  (iy.min(), iy.max(), y, ax.set_ylim)):
            pad = 0.5 * (v[hi] - v[lo])
            setter(max(v[0], v[lo] - pad), min(v[-1], v[hi] + pad))
    ax.set_xlabel(f"{model.r_names[0]} [mm]")
    ax.set_ylabel(f"{model.r_names[1]} [mm]")
    ax.set_aspect("equal")
    ax.set_title(f"{model.name}: reachable end-effector positions at rest", fontsize=10)
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(True, alpha=0.3)
    if path is None:
        return fig
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def finite(x: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(x)))

"""Figures of several results and of the estimators' experiments; the figure of one result
is :func:`flexinv.solvers.result_plot.plot_result` (re-exported here). matplotlib is
imported only when a figure is drawn (the ``plot`` extra), with the Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flexinv.solvers.result import InversionResult
from flexinv.solvers.result_plot import plot_result, pyplot, save_figure

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["finite", "plot_comparison", "plot_result", "plot_ukf_errors", "plot_workspace",
           "pyplot"]


#: line style per method in the comparison figures (a colour per input)
METHOD_STYLES = {"rigid": ":", "redefined": "-.", "exact": "-", "adapted": (0, (5, 1)),
                 "optimal": "--"}


def plot_comparison(results: dict[str, InversionResult], path: str | Path | None
                    ) -> Path | Figure:
    """Every input and the deflection of several results over time (e.g. the rigid,
    redefined and exact feedforward of one line), one line style per result and one
    colour per result, with the desired motion's window shaded; a second row shows each
    result minus the reference (``exact`` where given, else the last), where curves that
    lie on top of each other in the first row differ.

    Parameters
    ----------
    results : dict of str to InversionResult
        Label -> result, on one time grid (labels that name a method get its line style).
    path : str, Path or None
        PNG, SVG or PDF by suffix; None returns the open figure.
    """
    from flexinv.solvers.result_plot import result_motion_window

    plt = pyplot()
    ref_label = "exact" if "exact" in results else list(results)[-1]
    ref = results[ref_label]
    n_u = len(ref.names["u"])
    fig, ax = plt.subplots(2, n_u + 1, figsize=(5 * (n_u + 1), 7), sharex=True,
                           constrained_layout=True)
    motion = result_motion_window(ref)

    def signals(res):
        out = [res.u[:, k] for k in range(n_u)]
        if "qe" in res.names["q"]:
            out.append(res.q[:, res.names["q"].index("qe")] * 1e3)
        return out

    base = signals(ref)
    for i, (label, res) in enumerate(results.items()):
        ls = METHOD_STYLES.get(label, "-")
        same_grid = res.t.shape == ref.t.shape and np.allclose(res.t, ref.t)
        for k, x in enumerate(signals(res)):
            ax[0, k].plot(res.t, x, color=f"C{i}", ls=ls, lw=1.3, label=label)
            if same_grid and label != ref_label:
                ax[1, k].plot(res.t, x - base[k], color=f"C{i}", ls=ls, lw=1.3,
                              label=f"{label} - {ref_label}")
    names = [f"motor current {n}" for n in ref.names["u"]] + ["tip deflection qe"]
    units = [f"{n} [A]" for n in ref.names["u"]] + ["qe [mm]"]
    for k in range(n_u + 1):
        ax[0, k].set_title(f"{names[k]} ({'planned' if k == n_u else 'feedforward'})")
        ax[0, k].set_ylabel(units[k])
        ax[1, k].set_title(f"{names[k]}: difference to {ref_label}")
        ax[1, k].set_ylabel(units[k])
        ax[1, k].set_xlabel("t [s]")
    for a in ax.ravel():
        if motion is not None:
            a.axvspan(*motion, color="0.85", alpha=0.6, lw=0)
            span = motion[1] - motion[0]
            a.set_xlim(max(ref.t[0], motion[0] - span), min(ref.t[-1], motion[1] + span))
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8)
    fig.suptitle("feedforward of the same trajectory by method (grey: the desired motion)",
                 fontsize=10)
    return save_figure(fig, path, dpi=100)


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
    return save_figure(fig, path, dpi=90)


def finite(x: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(x)))

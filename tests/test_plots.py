"""The figures show the point: the desired motion's window and the preactuation, the limits
on the current and speed panels, the optimal result's error over time, a titled
comparison of every input, and the rig's currents with the voltage saturation. Checked on
the matplotlib objects (titles, labels, artists), against the results' own numbers."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from flexinv.client.plots import plot_comparison  # noqa: E402
from flexinv.solvers.result_plot import (  # noqa: E402
    input_window,
    motion_window,
    plot_result,
    result_motion_window,
)


def _legend(ax) -> list[str]:
    legend = ax.get_legend()
    return [] if legend is None else [t.get_text() for t in legend.get_texts()]


def _hlines(ax) -> list[float]:
    return sorted(float(line.get_ydata()[0]) for line in ax.get_lines()
                  if len(set(np.asarray(line.get_ydata(), dtype=float))) == 1
                  and line.get_linestyle() == ":")


def test_motion_and_input_windows_of_the_exact_and_rigid_line(solve_example):
    exact = solve_example("line_exact").result
    rigid = solve_example("line_rigid").result
    dt = 5e-4
    for res in (exact, rigid):  # the line moves from 1.0 to 1.5 s
        assert result_motion_window(res) == (1.0, 1.5)
        # from r_d alone: poly7 leaves its rest pose by 1e-9 m within a few samples
        a, b = motion_window(res.t, res.r_desired)
        assert a == pytest.approx(1.0, abs=4 * dt) and b == pytest.approx(1.5, abs=4 * dt)
    start, end = input_window(exact.t, exact.u)
    assert start < 1.0 - 0.01 and end > 1.5 + 0.01  # pre- and postactuation
    start, end = input_window(rigid.t, rigid.u)
    assert start >= 1.0 - dt and end <= 1.5 + dt  # causal: nothing before the motion


def test_the_result_figure_shades_the_motion_marks_the_inputs_and_draws_limits(
        solve_example):
    res = solve_example("line_exact").result
    fig = plot_result(res, None)
    ax = {a.get_title().split(":")[0]: a for a in fig.axes}
    assert set(ax) == {"end-effector", "end-effector error over time", "actuators",
                       "actuator speeds", "link deformation", "motor currents (feedforward)"}
    assert "desired motion" in _legend(ax["actuators"])
    assert "inputs start / settle" in _legend(ax["actuators"])
    pre = 1.0 - input_window(res.t, res.u)[0]
    assert f"inputs start {pre * 1e3:.0f} ms before the motion" in ax["actuators"].get_title()
    assert _hlines(ax["motor currents (feedforward)"]) == [-6.0, 6.0]  # the model's limit
    # the model file's rated speed (2 m/s on the revised rig)
    assert _hlines(ax["actuator speeds"]) == [-2.0, 2.0]
    fig = plot_result(res, None, limits={"velocity": 2.5})
    speeds = [a for a in fig.axes if a.get_title() == "actuator speeds"][0]
    assert _hlines(speeds) == [-2.5, 2.5]
    assert "velocity limit 2.5 m/s" in _legend(speeds)


def test_the_optimal_result_shows_its_error_over_time(solve_example):
    """The optimal line in 0.15 s cannot be tracked within the 6 A limit: its x-y panel
    hides an error of about 13 mm that the error panel shows, peak in the title."""
    res = solve_example("line_exact", {"method": "optimal",
                                       "trajectory": {"kind": "line", "start": [0.0, -0.55],
                                                      "end": [0.2, -0.35], "t_start": 1.0,
                                                      "duration": 0.15, "profile": "poly7"},
                                       "horizon": "auto"}).result
    assert res.success
    fig = plot_result(res, None)
    panel = [a for a in fig.axes if a.get_title().startswith("end-effector error")][0]
    err = np.linalg.norm(res.r - res.r_desired, axis=1)
    assert err.max() > 5e-3
    assert f"max {err.max() * 1e3:.4g} mm" in panel.get_title()
    line = [ln for ln in panel.get_lines() if ln.get_label() == "|r - r_d|"][0]
    np.testing.assert_allclose(line.get_ydata(), err * 1e3)


def test_the_comparison_has_titles_every_input_and_the_differences(solve_example):
    results = {m: solve_example(f"line_{m}").result for m in ("rigid", "redefined", "exact")}
    fig = plot_comparison(results, None)
    titles = [a.get_title() for a in fig.axes]
    assert "motor current i1 (feedforward)" in titles
    assert "motor current i2 (feedforward)" in titles
    assert "tip deflection qe (planned)" in titles
    assert "motor current i1: difference to exact" in titles
    assert fig._suptitle is not None
    i2 = fig.axes[titles.index("motor current i2 (feedforward)")]
    assert [ln.get_label() for ln in i2.get_lines()] == ["rigid", "redefined", "exact"]
    assert len({ln.get_linestyle() for ln in i2.get_lines()}) == 3
    diff = fig.axes[titles.index("motor current i1: difference to exact")]
    rigid = [ln for ln in diff.get_lines() if ln.get_label() == "rigid - exact"][0]
    np.testing.assert_allclose(rigid.get_ydata(),
                               results["rigid"].u[:, 0] - results["exact"].u[:, 0])


def _rig_figures(st, tmp_path, monkeypatch) -> tuple[dict, object]:
    """The figures of ``plot_run`` for an in-process run of ``st`` on the simulated rig
    (a 48 V supply, below the line's 49.3 V: so that it saturates), by file name, and the
    run's record."""
    import matplotlib.figure

    from flexinv.client.controller import FeedforwardController
    from flexinv.client.rig_loop import PlantRig, run_loop
    from flexinv.client.rig_report import plot_run
    from flexinv.plant_sim.effects import PlantEffects

    rig = PlantRig(st.model, PlantEffects(v_max=48.0), 0)
    rig.reset(st.result.q[0], st.model, 0)
    rec = run_loop(rig, FeedforwardController(), st.model, st.result, name="plots")
    figures = {}
    real_savefig = matplotlib.figure.Figure.savefig

    def keep(fig, path, *args, **kwargs):
        figures[str(path).rsplit("/", 1)[-1]] = fig
        return real_savefig(fig, path, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    plot_run(rec, st.result, tmp_path, st.model)
    return figures, rec


def test_the_rig_plots_have_titles_labels_and_the_voltage_saturation(solve_example,
                                                                     tmp_path, monkeypatch):
    from flexinv.client.rig_report import SATURATED_FRACTION

    figures, rec = _rig_figures(solve_example("line_exact"), tmp_path, monkeypatch)
    assert figures["y.png"].axes[0].get_title().startswith("end-effector y")
    assert "voltage saturated (48 V supply)" in _legend(figures["y.png"].axes[0])
    cur, volt = figures["currents.png"].axes
    assert cur.get_title().startswith("motor currents")
    v_max = rec.status["effects"]["v_max"]
    assert _hlines(volt) == [-v_max, v_max]
    saturated = (np.abs(rec.voltage) >= SATURATED_FRACTION * v_max).any(axis=1)
    assert saturated.any()  # the reference line saturates the 48 V supply
    assert "saturated at the supply for" in volt.get_title()
    assert "voltage saturated" in _legend(volt)


def test_the_carts_rig_path_plot_has_a_y_label(solve_example, tmp_path, monkeypatch):
    figures, _ = _rig_figures(solve_example("cart_line_exact"), tmp_path, monkeypatch)
    path = figures["path.png"].axes[0]
    assert path.get_ylabel() == "x [mm]" and path.get_xlabel() == "t [s]"
    assert figures["x.png"].axes[0].get_title().startswith("end-effector x")

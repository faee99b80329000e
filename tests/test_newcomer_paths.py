"""Measured paths: CSV headers read by name, semicolon files, line numbers in errors, the
smoothing of sampled paths (``options.smoothing``) and the warning on noisy ones."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from flexinv.client.commands.submit import task_from_csv, with_csv_line
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.tasks import solve_task
from flexinv.solvers.trajectories import samples_from_csv, trajectory_from_document
from flexinv.solvers.trajectories.csv_samples import read_samples
from flexinv.solvers.trajectories.splines import noise_report, smoothing_spline

ROWS = [(0.1 * k, 0.001 * k * k, -0.5 + 0.002 * k) for k in range(8)]


def _text(header: str, order: tuple[int, ...], sep: str = ",") -> str:
    lines = [header] + [sep.join(repr(row[i]) for i in order) for row in ROWS]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("header, order", [
    ("t,x,y", (0, 1, 2)), ("t,y,x", (0, 2, 1)), ("y,t,x", (2, 0, 1)), ("T, X, Y", (0, 1, 2)),
])
def test_header_names_in_any_order(header, order):
    doc = samples_from_csv(_text(header, order), 2)
    assert doc["t"] == [r[0] for r in ROWS]
    assert doc["r"] == [[r[1], r[2]] for r in ROWS]
    task = task_from_csv(_text(header, order), "flexible_parallel_robot", "rigid", None)
    assert task["trajectory"] == doc


def test_a_header_with_an_unknown_column_names_it():
    with pytest.raises(FlexinvError) as exc:
        samples_from_csv(_text("t,x,z", (0, 1, 2)), 2)
    assert "line 1" in exc.value.message and "unknown column 'z'" in exc.value.message
    assert "t, x, y" in exc.value.message
    with pytest.raises(FlexinvError, match="column 'x' appears twice"):
        samples_from_csv(_text("t,x,x", (0, 1, 2)), 2)
    with pytest.raises(FlexinvError, match="column 'y' is missing"):
        samples_from_csv(_text("x,t", (1, 0)), 2)


def test_semicolon_files_are_read_and_decimal_commas_refused_by_name():
    doc = samples_from_csv(_text("t;y;x", (0, 2, 1), sep=";"), 2)
    assert doc["r"] == [[r[1], r[2]] for r in ROWS]
    decimal = "t;x\n" + "".join(f"{k},5;{k}\n" for k in range(8))
    with pytest.raises(FlexinvError) as exc:
        samples_from_csv(decimal, 1)
    assert "line 2" in exc.value.message and "decimal comma" in exc.value.message
    assert "'0.5'" in exc.value.message


def test_a_headerless_file_is_t_x_y_and_submit_checks_the_times_with_lines():
    text = "".join(f"{0.1 * k!r},{0.01 * k!r}\n" for k in range(8))
    assert samples_from_csv(text, 1)["r"][3] == [0.03]
    bad = text + "0.5,0\n"  # line 9 goes back in time
    with pytest.raises(FlexinvError) as exc:
        task_from_csv(bad, "cart_flexible_beam", "rigid", None, source="path.csv")
    assert "path.csv line 9" in exc.value.message and "not greater" in exc.value.message


def test_an_error_at_a_sample_of_a_csv_task_names_its_line():
    text = "# a recorded path\nt,x\n\n" + "".join(f"{0.1 * k!r},{0.01 * k!r}\n"
                                               for k in range(8))
    _, lines = read_samples(text, None, "p.csv")
    assert lines == list(range(4, 12))
    exc = with_csv_line(FlexinvError("invalid_task", "r[5] is bad", "/trajectory/r/5/0"),
                        lines, "p.csv")
    assert exc.message.startswith("p.csv line 9: ") and exc.details["line"] == 9
    same = FlexinvError("invalid_task", "bad", "/horizon")
    assert with_csv_line(same, lines, "p.csv") is same


# --------------------------------------------------------------------------- smoothing

def _line_samples(dt: float, rounding: float | None, example_doc):
    task = example_doc("line_exact")
    ref = trajectory_from_document(task["trajectory"], 2)
    t = np.arange(0.9, 1.6 + 1e-12, dt)
    r = ref.evaluate(t, 0)[0]
    if rounding is not None:
        r = np.round(r / rounding) * rounding
    return task, t, r


def test_the_smoothing_spline_keeps_its_tolerance_the_rest_ends_and_the_true_path(
        example_doc):
    _, t, clean = _line_samples(1e-3, None, example_doc)
    _, _, rounded = _line_samples(1e-3, 1e-6, example_doc)
    s = smoothing_spline(t, rounded, 1e-6)
    dev = np.sqrt(np.mean((s(t) - rounded) ** 2, axis=0))
    np.testing.assert_allclose(dev, 1e-6, rtol=1e-3)  # the tolerance, not more
    for order in (1, 2):  # at rest at both ends
        np.testing.assert_allclose(s.derivative(order)(t[[0, -1]]), 0.0, atol=1e-7)
    # within the tolerance of the true path too (RMS; at most 5x in the sharpest bend)
    assert np.sqrt(np.mean((s(t) - clean) ** 2)) < 1e-6
    assert np.abs(s(t) - clean).max() < 5e-6
    # the unrounded path's acceleration, not the rounding's ripple
    true_acc = np.gradient(np.gradient(clean, t, axis=0), t, axis=0)
    assert np.abs(s.derivative(2)(t) - true_acc)[5:-5].max() < 0.1 * np.abs(true_acc).max()


def test_smoothing_brings_the_currents_of_a_rounded_path_back(example_doc, caplog):
    """The reference line sampled every 1 ms and rounded to 1 um: interpolated, its current
    peak and rate are far off the unrounded path's; smoothed within 1 um they are back."""
    task, t, clean = _line_samples(1e-3, None, example_doc)
    rounded = np.round(clean / 1e-6) * 1e-6

    def currents(r, options=None):
        doc = dict(task, trajectory={"kind": "samples", "t": t.tolist(), "r": r.tolist()})
        if options:
            doc["options"] = options
        res = solve_task(doc, enforce_limits=False).result
        assert res.success, res.message
        return np.abs(res.u).max(), np.abs(np.diff(res.u, axis=0) / np.diff(res.t)[:, None]).max()

    peak0, rate0 = currents(clean)
    with caplog.at_level(logging.WARNING, logger="flexinv.solvers.tasks"):
        peak1, rate1 = currents(rounded)
    assert peak1 > 1.5 * peak0 and rate1 > 50 * rate0  # the chatter
    assert "noisy" in caplog.text and "options.smoothing" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="flexinv.solvers.tasks"):
        peak2, rate2 = currents(rounded, {"smoothing": 1e-6})
    assert "noisy" not in caplog.text
    assert abs(peak2 - peak0) < 0.02 * peak0
    assert abs(rate2 - rate0) < 0.1 * rate0


def test_the_noise_report_is_quiet_on_clean_and_sparse_paths(example_doc):
    _, t, clean = _line_samples(1e-3, None, example_doc)
    assert noise_report(t, clean) is None
    _, t, sparse = _line_samples(2e-2, None, example_doc)
    assert noise_report(t, sparse) is None
    report = noise_report(t, np.round(sparse / 1e-6) * 1e-6)
    assert report is None or report["noise"] < 1e-6


def test_smoothing_only_for_samples():
    from flexinv.client.examples import example_task

    task = example_task("line_exact")
    task["options"] = {"smoothing": 1e-6}
    with pytest.raises(FlexinvError) as exc:
        solve_task(task)
    assert exc.value.path == "/options/smoothing" and "samples" in exc.value.message

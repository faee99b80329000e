"""Messages that said the wrong thing to a new user: a solver's count of one iteration, the
rig refusing a result that did not converge, invalid lines of a batch file. The command
line runs as a subprocess, as a user runs it."""

from __future__ import annotations

import subprocess
import sys

import pytest

from flexinv.schemas.errors import FlexinvError

CLI = [sys.executable, "-m", "flexinv.client.cli"]


def test_the_solvers_own_message_counts_one_iteration_in_the_singular(solve_example):
    res = solve_example("line_exact", {"options": {"max_iter": 1}}).result
    assert not res.success
    assert res.message.endswith(f"after 1 iteration (residual {res.message.split()[-1]}")
    assert "1 iterations" not in res.message
    assert "1 iterations" not in res.to_document()["message"]


def test_the_rig_refuses_a_result_that_did_not_converge_by_saying_so(solve_example, robot):
    from flexinv.client.rig_checks import check_result

    res = solve_example("line_exact", {"options": {"max_iter": 1}}).result
    with pytest.raises(FlexinvError) as exc:
        check_result(res, robot)
    assert "did not converge" in exc.value.message
    assert "non-finite" not in exc.value.message


def test_batch_reports_each_invalid_line_on_stderr(tmp_path):
    src = tmp_path / "tasks.jsonl"
    src.write_text('{"schema": "flexinv.task/1", "method": "rigid"}\nnot json\n')
    proc = subprocess.run([*CLI, "batch", str(src), "--out", str(tmp_path / "out"),
                           "--no-progress", "--zenoh-connect", "tcp/127.0.0.1:9"],
                          capture_output=True, timeout=120)
    err = proc.stderr.decode()
    assert "tasks.jsonl:1 is invalid: invalid_task" in err, err
    assert "tasks.jsonl:2 is invalid: invalid_task" in err, err


def test_options_timeout_for_exact_is_refused_saying_what_to_do_instead(example_doc,
                                                                       tmp_path):
    """A task of method exact may not give options.timeout (it is not silently enforced
    or ignored): invalid_task at /options/timeout from the document, the Python API and
    flexinv solve, naming what bounds the exact inversion instead."""
    import json

    import flexinv
    from flexinv.solvers.tasks import solve_task

    doc = example_doc("line_exact")
    doc["options"] = {"timeout": 60.0}
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/options/timeout")
    for words in ("'exact'", "remove it", "options.max_iter", "options.intervals",
                  "--task-timeout"):
        assert words in exc.value.message, words
    line = flexinv.Line([0.0, -0.55], [0.2, -0.35], t_start=1.0, duration=0.5)
    with pytest.raises(FlexinvError) as again:
        flexinv.solve("flexible_parallel_robot", line, "exact", timeout=60.0)
    assert (again.value.path, again.value.message) == (exc.value.path, exc.value.message)
    src = tmp_path / "task.json"
    src.write_text(json.dumps(doc))
    proc = subprocess.run([*CLI, "solve", str(src), "-o", str(tmp_path / "r.json")],
                          capture_output=True, timeout=120)
    err = proc.stderr.decode()
    assert proc.returncode == 2 and "/options/timeout" in err and "remove it" in err, err
    assert not (tmp_path / "r.json").exists()
    del doc["options"]
    assert solve_task(doc).result.success


def test_options_timeout_stops_the_adapted_newton_in_process(example_doc):
    from flexinv.solvers.tasks import solve_task

    doc = example_doc("line_exact")
    doc.update(method="adapted", w=0.5, options={"timeout": 1e-6})
    res = solve_task(doc).result
    assert not res.success
    assert "time limit 1e-06 s (options.timeout) reached" in res.message
    doc["options"] = {"timeout": 60.0}
    assert solve_task(doc).result.success


def test_a_sample_time_too_coarse_for_the_rig_is_flagged_at_solve_time(example_doc, caplog):
    """sample_time 0.05 s: the rig refuses the result as a position jump; the solve says so
    already, with the same measure (the trapezoid of the velocities) and the same limit."""
    import logging

    from flexinv.plant_sim.drives import POSITION_JUMP_TOL
    from flexinv.solvers.post_processing import RIG_POSITION_STEP_TOL, trapezoid_residual
    from flexinv.solvers.tasks import solve_task

    assert RIG_POSITION_STEP_TOL == POSITION_JUMP_TOL
    doc = example_doc("line_exact")
    doc["sample_time"] = 0.05
    with caplog.at_level(logging.WARNING, logger="flexinv.solvers.tasks"):
        st = solve_task(doc)
    res = st.result
    act = st.model.actuated
    jump = trapezoid_residual(res.t, res.q[:, act], res.qd[:, act]).max()
    assert jump > POSITION_JUMP_TOL
    (warning,) = res.diagnostics["warnings"]
    assert warning.startswith("sample_time 0.05 s is too coarse for this motion")
    assert f"{jump:.3g} m" in warning and "sample_time 0.05 s" in caplog.text
    fine = solve_task(example_doc("line_exact")).result
    assert "warnings" not in fine.diagnostics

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

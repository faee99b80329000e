"""Progress of running solves (``solvers/progress.py``) and the progress line of the CLI.

The reported iterations are checked against the solvers' own counters and histories (the
Newton residual history, IPOPT's iteration count), a sink that raises ``Cancelled`` stops
each solver, and ``flexinv solve`` draws the line on stderr.
"""

from __future__ import annotations

import copy
import io
import json
import os
import subprocess
import sys
from importlib import resources

import pytest

from flexinv.client.progress_line import ProgressLine, describe
from flexinv.solvers import progress
from flexinv.solvers.codegen import COMPILE_NOTE
from flexinv.solvers.tasks import solve_task


def example(name: str) -> dict:
    path = resources.files("flexinv.client.examples").joinpath(f"{name}.json")
    return json.loads(path.read_text(encoding="utf-8"))


def optimal_nlp(**options) -> dict:
    """The reference line by the optimal method with the NLP forced (the default solver,
    the interior point, unless ``solver`` is given) on a coarse mesh: a few seconds."""
    task = copy.deepcopy(example("line_exact"))
    task["method"] = "optimal"
    task["horizon"] = "auto"
    task["options"] = {"route": "nlp", "intervals": 100, **options}
    return task


class Recorder(progress.ProgressSink):
    """Keeps every report; raises Cancelled at the ``stop_at``-th report of ``stage``."""

    def __init__(self, stop_stage: str | None = None, stop_at: int = 0):
        self.seen: list[progress.Progress] = []
        self.notes: list[str] = []
        self.stop_stage, self.stop_at = stop_stage, stop_at
        self.checks = 0

    def update(self, p: progress.Progress) -> None:
        self.seen.append(p)
        if p.stage == self.stop_stage and sum(s.stage == p.stage for s in self.seen) \
                >= self.stop_at:
            raise progress.Cancelled("stop")

    def check(self) -> None:
        self.checks += 1

    def note(self, message: str) -> None:
        self.notes.append(message)

    def stage(self, name: str) -> list[progress.Progress]:
        return [p for p in self.seen if p.stage == name]


def test_no_sink_reports_nothing_and_changes_nothing():
    assert not progress.active()
    progress.report("newton", 1, 0.5)  # no sink: a no-op
    progress.checkpoint()
    doc = example("line_exact")
    rec = Recorder()
    with progress.reporting(rec):
        assert progress.active()
        with_sink = solve_task(doc).result
    assert not progress.active()
    without = solve_task(doc).result
    assert (with_sink.u == without.u).all()


def test_newton_reports_each_iteration_with_its_residual():
    rec = Recorder()
    with progress.reporting(rec):
        res = solve_task(example("line_exact")).result
    newton = rec.stage("newton")
    history = res.diagnostics["newton_history"]
    assert [p.iteration for p in newton] == list(range(1, len(history)))
    assert [p.infeasibility for p in newton] == pytest.approx(history[1:], rel=0, abs=0)


@pytest.mark.parametrize("solver", ["ipopt", "interior"])
def test_the_nlp_solvers_report_their_iterations_and_the_violation(solver):
    rec = Recorder()
    with progress.reporting(rec):
        res = solve_task(optimal_nlp(solver=solver)).result
    assert res.success and res.diagnostics["route"] == "nlp"
    assert res.diagnostics["solver"].startswith(solver)
    ipopt = rec.stage(solver)
    # the iterations 0 (the initial point) to iter_count, each once
    assert [p.iteration for p in ipopt] == list(range(res.diagnostics["iterations"] + 1))
    assert all(p.infeasibility >= 0 and p.objective is not None for p in ipopt)
    assert ipopt[-1].infeasibility < 1e-6 < ipopt[0].infeasibility
    assert ipopt[-1].objective == pytest.approx(res.diagnostics["objective"]["total"],
                                                rel=1e-9)


@pytest.mark.parametrize("solver,stage", [("ipopt", "ipopt"), ("sqp", "newton"),
                                          ("interior", "interior")])
def test_a_sink_that_raises_cancelled_stops_the_solve(solver, stage):
    # sqp: stopped in the exact warm start's Newton; ipopt: through its callback; the
    # interior point: its report raises
    rec = Recorder(stop_stage=stage, stop_at=2)
    with progress.reporting(rec), pytest.raises(progress.Cancelled):
        solve_task(optimal_nlp(solver=solver))
    assert len(rec.stage(stage)) == 2
    # the next solve on the same (cached) NLP is not stopped
    with progress.reporting(Recorder()):
        assert solve_task(optimal_nlp(solver=solver)).result.success


def test_the_sqp_reports_its_iterations_and_stops_at_a_checkpoint():
    rec = Recorder()
    with progress.reporting(rec):
        res = solve_task(optimal_nlp(solver="sqp", intervals=60)).result
    sqp = rec.stage("sqp")
    assert [p.iteration for p in sqp] == list(range(1, res.diagnostics["iterations"] + 1))
    assert rec.checks >= 2 * len(sqp)

    class StopAtCheck(Recorder):
        def check(self) -> None:
            raise progress.Cancelled("stop")
    with progress.reporting(StopAtCheck()), pytest.raises(progress.Cancelled):
        solve_task(optimal_nlp(solver="sqp", intervals=60))


def test_the_duration_search_reports_each_solve():
    doc = copy.deepcopy(example("line_exact"))
    doc["trajectory"]["duration"] = 0.15
    doc["horizon"] = "auto"
    doc["options"] = {"duration": "minimal"}
    rec = Recorder()
    with progress.reporting(rec):
        res = solve_task(doc).result
    search = rec.stage("duration")
    evaluations = res.diagnostics["time_scaling"]["evaluations"]
    assert [p.iteration for p in search] == list(range(1, len(evaluations) + 1))
    assert search[0].infeasibility > 0  # 0.15 s exceeds the current limit


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_line_in_a_log_writes_a_line_per_period():
    out = io.StringIO()
    line = ProgressLine(out, delay=0.0, period=3600.0)
    for k in range(50):
        line.update(progress.Progress("ipopt", k, 1.0 / (k + 1), 2.0))
    line.note("compiling")
    line.note("compiling")
    line.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[1] == "flexinv: compiling"
    assert lines[0].startswith("flexinv: ipopt iteration 0, infeasibility 1.00e+00, "
                               "objective 2 (")


def test_the_progress_line_on_a_terminal_is_redrawn_in_place():
    out = Terminal()
    line = ProgressLine(out, delay=0.0, redraw=0.0)
    for k in range(3):
        line.update(progress.Progress("newton", k + 1, 10.0 ** -k))
    line.close()
    text = out.getvalue()
    assert text.count("\r") == 3 and text.count("\n") == 1 and text.endswith("\n")
    assert "newton iteration 3, infeasibility 1.00e-02" in text


def test_nothing_is_drawn_during_the_delay():
    out = Terminal()
    line = ProgressLine(out, delay=3600.0)
    line.update(progress.Progress("newton", 1, 1.0))
    line.close()
    assert out.getvalue() == ""


def test_the_words_of_a_service_document():
    assert describe({"state": "queued", "queued": 2.04}) == "queued on the service (2.0 s)"
    assert describe({"state": "running", "stage": "sqp", "iteration": 4,
                     "infeasibility": 1e-3, "objective": None}) == \
        "running on the service: sqp iteration 4, infeasibility 1.00e-03"


def test_flexinv_solve_shows_the_progress_on_stderr(tmp_path):
    task = tmp_path / "task.json"
    # the line in 0.15 s (limits active) on 1000 intervals: the interior point iterates
    # for a few seconds, longer than the line's 1 s delay
    doc = optimal_nlp(intervals=1000)
    doc["trajectory"]["duration"] = 0.15
    task.write_text(json.dumps(doc), encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "solve", str(task),
                           "-o", str(tmp_path / "result.json")], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if "iteration" in ln]
    # not a flood: a line every few seconds (a solve of a few seconds: one or two)
    assert 1 <= len(lines) <= 3, proc.stderr
    assert all(ln.startswith("flexinv: ") and " s)" in ln for ln in lines)
    quiet = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "-q", "solve",
                            str(task), "-o", str(tmp_path / "again.json")],
                           capture_output=True, text=True, timeout=600)
    assert quiet.returncode == 0 and quiet.stderr == ""


def test_the_first_compile_is_announced_once(tmp_path):
    """An empty cache: ``flexinv solve`` says that it compiles in the background (the
    compiler here fails at once, so the test does not wait for gcc)."""
    env = {**os.environ, "FLEXINV_CACHE_DIR": str(tmp_path / "cache"), "CC": "false",
           "FLEXINV_COMPILE": "1"}
    task = tmp_path / "task.json"
    task.write_text(json.dumps(example("line_exact")), encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "solve", str(task),
                           "-o", str(tmp_path / "result.json")], capture_output=True,
                          text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr
    note = f"flexinv: {COMPILE_NOTE}"
    assert proc.stderr.splitlines().count(note) == 1, proc.stderr

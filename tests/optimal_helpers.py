"""The limited fast line and its optimum on the interval form, for the tests that compare
other forms of the optimal-inversion NLP with it."""

from __future__ import annotations

import copy

import numpy as np

from flexinv.client.examples import example_task
from flexinv.solvers import progress
from flexinv.solvers.optimal_inversion import (
    _backoffs,
    active_constraints,
    nlp_first_solve,
    tracking_error_max,
)
from flexinv.solvers.options import InversionTask, OptimalOptions
from flexinv.solvers.trajectories import trajectory_from_document

FAST = 0.15  # s: the reference line this fast needs about 12 A for exact tracking


def fast_task() -> InversionTask:
    doc = copy.deepcopy(example_task("line_exact"))
    doc["trajectory"]["duration"] = FAST
    return InversionTask(trajectory_from_document(doc["trajectory"], 2),
                         horizon=tuple(doc["horizon"]))


def interval_optimum(robot, intervals: int | None) -> tuple:
    """The limited fast line's first NLP of method ``optimal`` (``intervals``: None for
    the default 5 ms mesh), solved by IPOPT on the interval form (the method's route)."""
    task = fast_task()
    opts = OptimalOptions(intervals=intervals)
    nlp, V0, bounds = nlp_first_solve(robot, task, opts)
    tr = nlp.tr
    sol = tr.nlp(x0=V0, p=nlp.P, lbx=bounds[0], ubx=bounds[1], lbg=bounds[2], ubg=bounds[3])
    assert tr.nlp.stats()["success"]
    V = np.array(sol["x"]).ravel()
    active = {a["limit"] for a in active_constraints(robot, tr, nlp.mesh, V, None, nlp.rd_c,
                                                     _backoffs(robot))}
    assert {"current", "voltage", "velocity"} <= active
    return task, opts, nlp, V0, bounds, float(sol["f"]), tracking_error_max(
        robot, task, opts, nlp, V)


class Recorder(progress.ProgressSink):
    """A progress sink that keeps every report and raises Cancelled at report ``stop_at``."""

    def __init__(self, stop_at: int | None = None):
        self.seen: list[progress.Progress] = []
        self.stop_at = stop_at

    def update(self, p: progress.Progress) -> None:
        self.seen.append(p)
        if self.stop_at is not None and len(self.seen) >= self.stop_at:
            raise progress.Cancelled("stop")

    def check(self) -> None:
        pass

    def note(self, message: str) -> None:
        pass

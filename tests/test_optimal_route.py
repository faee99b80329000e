"""Method ``optimal`` takes the exact route when the exact solution keeps every limit.

The independent answers: the NLP forced (``route="nlp"``: the collocation OCP of the forward
model, solved by IPOPT or the SQP) and the exact stable inversion solved on its own.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from flexinv.client.examples import example_task
from flexinv.solvers.model import load_model
from flexinv.solvers.optimal_inversion import (
    EXACT_ROUTE_EFFORT_RATIO,
    EXACT_ROUTE_RATE_RATIO,
    solve_optimal_inversion,
)
from flexinv.solvers.options import ExactOptions, InversionTask, OptimalOptions
from flexinv.solvers.stable_inversion import solve_stable_inversion
from flexinv.solvers.trajectories import trajectory_from_document

FAST = 0.15  # s: exact tracking needs about twice the current limit


@pytest.fixture(scope="module")
def model():
    return load_model("flexible_parallel_robot")


def _task(duration: float) -> InversionTask:
    doc = copy.deepcopy(example_task("line_exact"))
    doc["trajectory"]["duration"] = duration
    return InversionTask(trajectory_from_document(doc["trajectory"], 2),
                         horizon=tuple(doc["horizon"]))


def test_limits_inactive_optimal_is_the_exact_solution_and_the_nlp_optimum(model):
    task = _task(0.5)
    opt = solve_optimal_inversion(model, task)
    exact = solve_stable_inversion(model, task, ExactOptions())
    assert opt.success and opt.method == "optimal"
    d = opt.diagnostics
    assert d["route"] == "exact within limits"
    assert all(m["margin"] >= 0 for m in d["limit_margins"].values())
    for name in ("t", "q", "qd", "qdd", "u", "lam", "r"):
        np.testing.assert_array_equal(getattr(opt, name), getattr(exact, name), err_msg=name)
    assert d["objective"]["tracking"]["value"] < 1e-8 and d["active_constraints"] == []
    nlp = solve_optimal_inversion(model, task, route="nlp")
    assert nlp.success and nlp.diagnostics["route"] == "nlp"
    assert nlp.diagnostics["route_reason"] == "forced"
    # measured: 1.6e-8 m in r, 1e-6 in q (benchmarks/optimal_route.py)
    assert np.abs(nlp.r - opt.r).max() < 1e-7
    assert np.abs(nlp.q - opt.q).max() < 1e-5
    assert nlp.diagnostics["objective"]["total"] >= -1e-12


def test_weights_at_the_threshold_keep_the_nlp_optimum_within_the_tolerance(model):
    task = _task(0.5)
    W = OptimalOptions().weight_tracking
    opts = OptimalOptions(solver="sqp", weight_current=EXACT_ROUTE_EFFORT_RATIO * W,
                          weight_current_rate=EXACT_ROUTE_RATE_RATIO * W)
    opt = solve_optimal_inversion(model, task, opts)
    assert opt.diagnostics["route"] == "exact within limits"
    nlp = solve_optimal_inversion(model, task, opts, route="nlp")
    assert nlp.success
    assert np.abs(nlp.r - opt.r).max() < 1e-6  # measured 2.2e-7 m


def test_weights_above_the_threshold_take_the_nlp(model):
    W = OptimalOptions().weight_tracking
    opts = OptimalOptions(solver="sqp", weight_current=10 * EXACT_ROUTE_EFFORT_RATIO * W)
    res = solve_optimal_inversion(model, _task(0.5), opts)
    assert res.success and res.diagnostics["route"] == "nlp"
    assert "weight_current" in res.diagnostics["route_reason"]
    opts = OptimalOptions(solver="sqp", weight_current_rate=10 * EXACT_ROUTE_RATE_RATIO * W)
    res = solve_optimal_inversion(model, _task(0.5), opts)
    assert "weight_current_rate" in res.diagnostics["route_reason"]


def test_rigid_warm_start_takes_the_nlp(model):
    # the route does not depend on the mesh: 100 intervals, as in the tests below
    res = solve_optimal_inversion(model, _task(0.5), OptimalOptions(
        solver="sqp", warm_start="rigid", intervals=100))
    assert res.diagnostics["route"] == "nlp" and res.diagnostics["warm_start"] == "rigid"


def test_limits_active_takes_the_nlp_and_its_result_is_unchanged(model):
    task = _task(FAST)
    opts = OptimalOptions(intervals=100)
    auto = solve_optimal_inversion(model, task, opts)
    forced = solve_optimal_inversion(model, task, opts, route="nlp")
    assert auto.success and auto.diagnostics["route"] == "nlp"
    assert "current" in auto.diagnostics["route_reason"]
    assert any(a["limit"] == "current" for a in auto.diagnostics["active_constraints"])
    for name in ("q", "u", "r"):
        np.testing.assert_array_equal(getattr(auto, name), getattr(forced, name))
    assert np.abs(auto.u).max() <= model.limits["current"] + 1e-9


def test_unknown_route_is_refused(model):
    with pytest.raises(ValueError, match="route"):
        solve_optimal_inversion(model, _task(0.5), route="fast")


def test_a_task_document_forces_the_nlp_with_options_route(example_doc):
    """``options.route: "nlp"`` in a task takes the NLP (SQP here: fast), whose optimum on
    the feasible line lies within the stated 1e-6 m of the exact route's answer."""
    from flexinv.solvers.tasks import solve_task

    doc = example_doc("line_exact")
    doc["method"] = "optimal"
    doc["options"] = {"solver": "sqp", "route": "nlp"}
    nlp = solve_task(doc).result
    doc["options"] = {"solver": "sqp"}
    auto = solve_task(doc).result
    assert nlp.diagnostics["route"] == "nlp" and nlp.diagnostics["route_reason"] == "forced"
    assert auto.diagnostics["route"] == "exact within limits"
    assert np.max(np.abs(nlp.r - auto.r)) <= 1e-6

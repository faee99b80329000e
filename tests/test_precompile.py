"""The image's precompile step (``docker/precompile.py``): what it solves, and that a
process on the cache it builds compiles nothing for the optimal method's limited line.

The independent answers: the task schema (each document it solves is a task), the exact
inversion (the limited line's exact solution leaves the limits, so ``optimal`` takes the
NLP), and the compile queue of a fresh process on the built cache
(:func:`flexinv.solvers.codegen.queued`).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from flexinv.schemas.errors import FlexinvError
from flexinv.schemas.validation import normalize_task
from flexinv.solvers import codegen
from flexinv.solvers.model import builtin_model_names
from flexinv.solvers.tasks import solve_task

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "docker" / "precompile.py"


@pytest.fixture(scope="module")
def precompile():
    """The script as a module (it is not part of the package: the Dockerfile runs it)."""
    spec = importlib.util.spec_from_file_location("precompile_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_precompiled_document_is_a_task(precompile):
    """The example folder also holds the model template ``my_robot.json``: a model
    document, which the task schema refuses (solving it stopped the image's build)."""
    tasks = precompile.precompile_tasks()
    for doc in tasks:
        normalize_task(doc)
    assert {t["model"]["name"] for t in tasks} >= set(builtin_model_names())


def test_precompile_solves_the_nlp_of_optimal_on_each_builtin_model(precompile):
    """The optimal tasks are among what precompile solves, one per built-in model, and
    each takes the NLP on the default route: the robot's line because its exact solution
    leaves the limits (``limit_exceeded``, so the limits are active), the cart's by
    ``route: nlp``."""
    tasks = precompile.precompile_tasks()
    optimal = precompile.optimal_tasks()
    assert all(t in tasks for t in optimal)
    assert {t["model"]["name"] for t in optimal} == set(builtin_model_names())
    # and by IPOPT, the default route's fallback (its derivatives are built on its use)
    fallback = precompile.fallback_tasks()
    assert all(t in tasks for t in fallback)
    assert [dict(t, options={k: v for k, v in t["options"].items() if k != "solver"})
            for t in fallback] == [dict(t, options=t.get("options", {})) for t in optimal]
    assert {t["options"]["solver"] for t in fallback} == {"ipopt"}
    for doc in optimal:
        assert doc["method"] == "optimal"
        opts = doc.get("options", {})
        assert opts.get("solver", "auto") == "auto"
        if opts.get("route") == "nlp":
            continue
        exact = dict(doc, method="exact")
        with pytest.raises(FlexinvError) as err:
            solve_task(exact)
        assert err.value.code == "limit_exceeded"
        assert "current limit" in str(err.value)


_SOLVE_AND_REPORT = """
import json, sys
from flexinv.solvers import codegen
from flexinv.solvers.tasks import solve_task
result = solve_task(json.loads(sys.argv[1])).result
print(json.dumps({"queued": codegen.queued(), "stats": codegen.stats,
                  "success": result.success, "route": result.diagnostics.get("route"),
                  "solver": result.diagnostics.get("solver"),
                  "active": len(result.diagnostics.get("active_constraints", []))}))
"""


@pytest.mark.slow
@pytest.mark.skipif(codegen._compiler() is None, reason="no C compiler")
def test_a_process_on_the_precompiled_cache_compiles_nothing_for_the_limited_line(
        precompile, tmp_path):
    """The precompile step on the limited line (optimal, the reference line in 0.15 s)
    into an empty cache; then a fresh process on that cache solves it by the default
    route (the NLP, the interior point) and queues no function for the compiler, having
    loaded the libraries instead."""
    line = precompile.optimal_tasks()[0]
    tasks = tmp_path / "tasks.json"
    tasks.write_text(json.dumps([line]))
    env = {**os.environ, "FLEXINV_CACHE_DIR": str(tmp_path / "cache"), "FLEXINV_COMPILE": "1"}
    built = subprocess.run([sys.executable, str(SCRIPT), str(tasks)], env=env,
                           capture_output=True, text=True, timeout=1200)
    assert built.returncode == 0, built.stderr[-2000:]
    out = subprocess.run([sys.executable, "-c", _SOLVE_AND_REPORT, json.dumps(line)],
                         env=env, capture_output=True, text=True, timeout=600, check=True)
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["success"] and info["route"] == "nlp" and info["active"] > 0
    assert info["solver"].startswith("interior")
    assert info["queued"] == [] and info["stats"]["compiled"] == 0
    # the interval derivatives (IPOPT's), the stage derivatives, four Riccati passes, ...
    assert info["stats"]["loaded"] >= 8

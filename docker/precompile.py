"""Build the solvers' compiled functions into the image's cache (run by the Dockerfile).

Solves :func:`precompile_tasks` (the example tasks, the workers' warm-up tasks and the
optimal method's NLP on each built-in model, by the interior point and by IPOPT), waits
for the background compiles and solves them again until a round queues no compile, so
that the image's first answer needs no C compiler and no compile (``FLEXINV_CACHE_DIR``
says where the libraries go).

``python precompile.py [TASKS.json]`` solves the task documents of that file (a JSON list)
instead of :func:`precompile_tasks`.
"""

from __future__ import annotations

import copy
import json
import logging
import sys
from pathlib import Path
from typing import Any

from flexinv.client.examples import example_names, example_task
from flexinv.service.workers import WARMUP_TASKS
from flexinv.solvers import codegen
from flexinv.solvers.tasks import solve_task

log = logging.getLogger("flexinv.precompile")

#: rounds of solves after the first one: a library loaded in a later solve (a compiled
#: function's output feeding another) can queue further functions
MAX_ROUNDS = 4
#: longest wait for one round's compiles [s]
COMPILE_TIMEOUT = 900.0


def optimal_tasks() -> list[dict[str, Any]]:
    """The optimal method's NLP on each built-in model, on the default route (``solver:
    auto``): the reference line in 0.15 s, whose exact inversion leaves the current limit
    (a bang-bang optimum), and the cart's example line with the NLP forced (its exact
    inversion keeps the limits). They reach the functions the exact tasks do not: the
    interior point's stage derivatives and Riccati passes, and the output's sampling."""
    line = copy.deepcopy(example_task("line_exact"))
    line["method"] = "optimal"
    line["trajectory"]["duration"] = 0.15
    cart = copy.deepcopy(example_task("cart_line_exact"))
    cart["method"] = "optimal"
    cart["options"] = {"route": "nlp"}
    return [line, cart]


def fallback_tasks() -> list[dict[str, Any]]:
    """:func:`optimal_tasks` by IPOPT (``solver: ipopt``): the default route hands the NLP
    to IPOPT where the interior point does not converge, and IPOPT's derivatives come from
    the collocation intervals' compiled functions, built only when IPOPT runs."""
    tasks = optimal_tasks()
    for task in tasks:
        task["options"] = {**task.get("options", {}), "solver": "ipopt"}
    return tasks


def precompile_tasks() -> list[dict[str, Any]]:
    """The task documents whose solves build the image's compiled functions."""
    return [*copy.deepcopy(WARMUP_TASKS), *(example_task(n) for n in example_names()),
            *optimal_tasks(), *fallback_tasks()]


def precompile(tasks: list[dict[str, Any]]) -> int:
    """Solve ``tasks`` until a round of them queues no compile, the compiles waited for
    after each round; 0 when none is left, 1 otherwise."""
    for task in tasks:
        solve_task(task)
    for _ in range(MAX_ROUNDS):
        if not codegen.wait_compiled(timeout=COMPILE_TIMEOUT):
            log.error("compiles still pending after %g s", COMPILE_TIMEOUT)
            return 1
        before = len(codegen.queued())
        for task in tasks:
            solve_task(task)
        if len(codegen.queued()) == before:
            log.info("compiled libraries in %s: %d (%d built here)", codegen.cache_dir(),
                     len(list(codegen.cache_dir().glob("*.so"))), len(codegen.queued()))
            return 0
    log.error("still queueing compiles after %d rounds: %s", MAX_ROUNDS,
              ", ".join(codegen.queued()[before:]))
    return 1


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = sys.argv[1:] if argv is None else argv
    if len(args) > 1:
        log.error("usage: precompile.py [TASKS.json]")
        return 2
    tasks = json.loads(Path(args[0]).read_text("utf-8")) if args else precompile_tasks()
    return precompile(tasks)


if __name__ == "__main__":
    sys.exit(main())

"""Build the solvers' compiled functions into the image's cache (run by the Dockerfile).

Solves the example tasks and the workers' warm-up tasks once per method, then waits for the
background compiles, so that the image's first answer needs no C compiler and no compile
(``FLEXINV_CACHE_DIR`` says where the libraries go).
"""

from __future__ import annotations

import json
import logging
import sys
from importlib import resources

from flexinv.service.workers import WARMUP_TASKS
from flexinv.solvers import codegen
from flexinv.solvers.tasks import solve_task

log = logging.getLogger("flexinv.precompile")


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    tasks = list(WARMUP_TASKS)
    for entry in sorted(resources.files("flexinv.client.examples").iterdir(),
                        key=lambda e: e.name):
        if entry.name.endswith(".json"):
            tasks.append(json.loads(entry.read_text()))
    for task in tasks:
        solve_task(task)
    for _ in range(3):  # a library loaded in a later solve can queue further functions
        if not codegen.wait_compiled(timeout=900):
            log.error("compiles still pending after 900 s")
            return 1
        for task in tasks:
            solve_task(task)
    log.info("compiled libraries in %s: %d", codegen.cache_dir(),
             len(list(codegen.cache_dir().glob("*.so"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``flexinv solve TASK.json``: solve a task in this process.

A solve longer than a second shows its progress (iterations, infeasibility) on one line of
stderr (``client/progress_line.py``), as does the first compile of the solvers' functions;
``-q`` turns both off.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from flexinv.client import io
from flexinv.client.cli import EXIT_OK, EXIT_SOLVER

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("solve", help="solve a task in-process (no service)",
                       description="Solve a task document in this process and write the "
                                   "result document (JSON) to stdout or -o.")
    p.add_argument("task", help="task document (JSON), or - for stdin; its model.file is "
                                "read relative to it")
    p.add_argument("-o", "--output", help="result file (default: stdout)")
    p.add_argument("--csv", metavar="FILE", help="also write every signal as CSV")
    p.add_argument("--plot", metavar="FILE.png", help="also write a plot of the result")
    p.add_argument("--models", metavar="DIR",
                   help="model documents DIR/*.json that tasks name (as flexinv serve "
                        "--models DIR)")
    p.add_argument("--no-limits", action="store_true",
                   help="return results outside the model's operating limits")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, files=("output", "csv", "plot"))
    from flexinv.client.progress_line import ProgressLine
    from flexinv.solvers import progress
    from flexinv.solvers.tasks import solve_task

    documents = None
    if args.models:
        from flexinv.solvers.model import model_documents

        documents = model_documents(args.models)
    doc = io.read_task_document(args.task)
    # a model.file is relative to the task file (stdin: to the working directory)
    base = None if args.task == "-" else Path(args.task).parent
    with ProgressLine(quiet=args.quiet) as line, progress.reporting(line):
        solved = solve_task(doc, enforce_limits=not args.no_limits, base=base,
                            documents=documents)
    res = solved.result
    log.info("%s: %s (%.3f s)", res.method, res.message, res.diagnostics.get("wall_time", 0))
    out = solved.document()
    io.write_document(out, args.output)
    if args.csv:
        res.to_csv(args.csv)
    if args.plot:
        from flexinv.client.plots import plot_result

        plot_result(res, args.plot)
    if not res.success:
        log.error("solver_failed: %s: %s", res.method,
                  res.message)
        return EXIT_SOLVER
    return EXIT_OK

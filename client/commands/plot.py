"""``flexinv plot RESULT.json -o FILE.png``."""

from __future__ import annotations

import argparse

from flexinv.client import io
from flexinv.solvers.result import InversionResult


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="plot a result document",
                       description="Plot a result: end-effector path, deformation, "
                                   "actuator positions and currents.")
    p.add_argument("result", help="result document (JSON), or - for stdin")
    p.add_argument("-o", "--output", required=True, help="image file (.png, .svg, .pdf)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, files=("output",))
    from flexinv.client.plots import plot_result

    result = InversionResult.from_document(io.read_result_document(args.result))
    plot_result(result, args.output)
    return 0

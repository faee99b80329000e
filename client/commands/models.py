"""``flexinv models [NAME]``: the built-in models, their parameters and limits."""

from __future__ import annotations

import argparse

from flexinv.client import io


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="list the models, or describe one",
                       description="Without NAME: the names of the built-in models. With "
                                   "NAME: its parameters, limits, coordinates and derived "
                                   "constants (JSON).")
    p.add_argument("name", nargs="?", help="model name")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flexinv.solvers.model import builtin_model_names, load_model

    if args.name is None:
        io.write_document({"models": [load_model(n).describe() for n in builtin_model_names()]},
                          None)
    else:
        io.write_document(load_model(args.name).describe(), None)
    return 0

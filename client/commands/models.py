"""``flexinv models [NAME]``: the built-in models, their parameters, drives and limits, with
every limit check the solvers and the rig client apply (``limit_checks``);
``flexinv models check FILE --at X [Y]``: the check report of a model file."""

from __future__ import annotations

import argparse

from flexinv.client import io


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="list the models, or describe one",
                       description="Without NAME: the built-in models. With NAME: its "
                                   "parameters, drives (R, L per motor), limits, every limit "
                                   "check applied to a result (limit_checks: current, "
                                   "voltage, velocity, stroke, gap, angles, the safe hold's "
                                   "stop), coordinates and derived constants (JSON). "
                                   "'check FILE --at X [Y]': a model file's "
                                   "(a mechanism document's) coordinates, constants, the rest "
                                   "pose at the end-effector position, the eigenfrequencies "
                                   "with the actuators locked and the zero-dynamics "
                                   "eigenvalues (JSON).")
    p.add_argument("name", nargs="?", help="model name, or 'check'")
    p.add_argument("file", nargs="?", help="with 'check': the model file (JSON) or a name")
    p.add_argument("--at", nargs="+", type=float, metavar="R",
                   help="with 'check': the end-effector position [m] of the rest pose")
    p.add_argument("--w", type=float, default=1.0,
                   help="with 'check': output redefinition weight of the zero dynamics")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.model import builtin_model_names, load_model

    if args.name == "check":
        from flexinv.solvers.model_check import check_report

        if args.file is None or args.at is None:
            raise FlexinvError("invalid_task", "models check needs FILE and --at X [Y]")
        model = load_model(args.file)
        if len(args.at) != model.n_r:
            raise FlexinvError("invalid_task", f"--at needs {model.n_r} coordinates "
                               f"{model.r_names}, got {len(args.at)}")
        io.write_document(check_report(model, args.at, args.w), None)
    elif args.name is None:
        io.write_document({"models": [_describe(load_model(n)) for n in builtin_model_names()]},
                          None)
    else:
        io.write_document(_describe(load_model(args.name)), None)
    return 0


def _describe(model) -> dict:
    """The model's summary with ``limit_checks`` (``flexinv.solvers.limits``)."""
    from flexinv.solvers.limits import describe_limits

    return {**model.describe(), "limit_checks": describe_limits(model)}

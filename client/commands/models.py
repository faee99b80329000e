"""``flexinv models [NAME]``: the models, their parameters, drives and limits, with every
limit check the solvers and the rig client apply (``limit_checks``);
``flexinv models check FILE --at X [Y]``: the check report of a model file;
``flexinv models workspace NAME [--plot FILE.png]``: the reachable region at rest;
``flexinv models template``: a commented example model document to start from."""

from __future__ import annotations

import argparse
import sys
from importlib import resources

from flexinv.client import io

#: the model document ``flexinv models template`` prints (a two-link arm with a flexible
#: forearm, its fields explained in its description and parameter_doc)
TEMPLATE = "my_robot.json"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="list the models, or describe one",
                       description="Without NAME: every model (the built-in ones, the "
                                   "shipped mechanism documents, the installed model classes "
                                   "and the documents of --models DIR) with its coordinates, "
                                   "inputs, drives (R, L per motor), limits, every limit "
                                   "check applied to a result (limit_checks: current, "
                                   "voltage, velocity, stroke, gap, angles, the safe hold's "
                                   "stop) and derived constants (JSON). With NAME: "
                                   "that model. 'check FILE --at X [Y]': a model file's "
                                   "(a mechanism document's) coordinates, constants, the rest "
                                   "pose at the end-effector position, the eigenfrequencies "
                                   "with the actuators locked and the zero-dynamics "
                                   "eigenvalues (JSON). 'workspace NAME': the reachable "
                                   "end-effector region at rest, outside it which limit "
                                   "(JSON; --plot draws it). 'template': a commented example "
                                   "model document to edit into your robot.")
    p.add_argument("name", nargs="?", help="model name, or 'check', 'workspace' or 'template'")
    p.add_argument("file", nargs="?", help="with 'check' or 'workspace': the model file "
                                           "(JSON) or a name")
    p.add_argument("--at", nargs="+", type=float, metavar="R",
                   help="with 'check': the end-effector position [m] of the rest pose")
    p.add_argument("--w", type=float, default=1.0,
                   help="with 'check': output redefinition weight of the zero dynamics")
    p.add_argument("--plot", metavar="FILE.png",
                   help="with 'workspace': draw the region, the limits and the singularity "
                        "margin")
    p.add_argument("--grid", type=int, default=81, metavar="N",
                   help="with 'workspace': grid points per axis (default 81)")
    p.add_argument("--models", metavar="DIR",
                   help="also the model documents DIR/*.json (as flexinv serve --models DIR)")
    p.set_defaults(func=run)


def template_text() -> str:
    """The text of the model document template."""
    return resources.files("flexinv.client.examples").joinpath(TEMPLATE).read_text("utf-8")


def run(args: argparse.Namespace) -> int:
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.model import (
        builtin_model_names,
        installed_model_names,
        load_model,
        mechanism_model_names,
        model_documents,
    )

    io.check_outputs(args, files=("plot",))
    builtins = builtin_model_names() + mechanism_model_names() + installed_model_names()
    documents = model_documents(args.models) if args.models else {}
    if args.name == "template":
        sys.stdout.write(template_text())
        sys.stdout.flush()
    elif args.name == "workspace":
        from flexinv.solvers.workspace import summary, workspace_map

        if args.file is None:
            raise FlexinvError("invalid_task", "models workspace needs a model NAME")
        if not 2 <= args.grid <= 400:
            raise FlexinvError("invalid_task", f"--grid must be 2 to 400, got {args.grid}")
        model = load_model(documents.get(args.file, args.file))
        wmap = workspace_map(model, args.grid)
        if args.plot:
            from flexinv.client.plots import plot_workspace

            plot_workspace(model, wmap, args.plot)
        io.write_document(summary(model, wmap), None)
    elif args.name == "check":
        from flexinv.solvers.model_check import check_report

        if args.file is None or args.at is None:
            raise FlexinvError("invalid_task", "models check needs FILE and --at X [Y]")
        model = load_model(documents.get(args.file, args.file))
        if len(args.at) != model.n_r:
            raise FlexinvError("invalid_task", f"--at needs {model.n_r} coordinates "
                               f"{model.r_names}, got {len(args.at)}")
        from flexinv.plant_sim.effects import describe_actuators

        io.write_document({**check_report(model, args.at, args.w),
                           "plant_effects": describe_actuators(model)}, None)
    elif args.name is None:
        io.write_document({"models": [_describe(load_model(n)) for n in builtins]
                           + [_describe(load_model(doc)) for doc in documents.values()]},
                          None)
    else:
        io.write_document(_describe(load_model(documents.get(args.name, args.name))), None)
    return 0


def _describe(model) -> dict:
    """The model's summary with ``limit_checks`` (``flexinv.solvers.limits``) and the
    simulated rig's default effects per actuator (``plant_effects``)."""
    from flexinv.plant_sim.effects import describe_actuators
    from flexinv.solvers.limits import describe_limits

    return {**model.describe(), "limit_checks": describe_limits(model),
            "plant_effects": describe_actuators(model)}

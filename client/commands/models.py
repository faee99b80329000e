"""``flexinv models [NAME]``: the built-in models, their parameters and limits;
``flexinv models check FILE --at X [Y]``: the check report of a model file;
``flexinv models workspace NAME [--plot FILE.png]``: the reachable region at rest."""

from __future__ import annotations

import argparse

from flexinv.client import io


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="list the models, or describe one",
                       description="Without NAME: the names of the built-in models. With "
                                   "NAME: its parameters, limits, coordinates and derived "
                                   "constants (JSON). 'check FILE --at X [Y]': a model file's "
                                   "(a mechanism document's) coordinates, constants, the rest "
                                   "pose at the end-effector position, the eigenfrequencies "
                                   "with the actuators locked and the zero-dynamics "
                                   "eigenvalues (JSON). 'workspace NAME': the reachable "
                                   "end-effector region at rest, outside it which limit "
                                   "(JSON; --plot draws it).")
    p.add_argument("name", nargs="?", help="model name, or 'check' or 'workspace'")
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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.model import builtin_model_names, load_model

    io.check_outputs(args, files=("plot",))
    if args.name == "workspace":
        from flexinv.solvers.workspace import summary, workspace_map

        if args.file is None:
            raise FlexinvError("invalid_task", "models workspace needs a model NAME")
        if not 2 <= args.grid <= 400:
            raise FlexinvError("invalid_task", f"--grid must be 2 to 400, got {args.grid}")
        model = load_model(args.file)
        wmap = workspace_map(model, args.grid)
        if args.plot:
            from flexinv.client.plots import plot_workspace

            plot_workspace(model, wmap, args.plot)
        io.write_document(summary(model, wmap), None)
    elif args.name == "check":
        from flexinv.solvers.model_check import check_report

        if args.file is None or args.at is None:
            raise FlexinvError("invalid_task", "models check needs FILE and --at X [Y]")
        model = load_model(args.file)
        if len(args.at) != model.n_r:
            raise FlexinvError("invalid_task", f"--at needs {model.n_r} coordinates "
                               f"{model.r_names}, got {len(args.at)}")
        io.write_document(check_report(model, args.at, args.w), None)
    elif args.name is None:
        io.write_document({"models": [load_model(n).describe() for n in builtin_model_names()]},
                          None)
    else:
        io.write_document(load_model(args.name).describe(), None)
    return 0

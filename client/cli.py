"""The ``flexinv`` command line: one program, one subcommand per module of
``flexinv.client.commands`` (``register(subparsers)`` adds it).

Conventions: data goes to stdout or files, logs to stderr; exit codes 0 success, 2 bad
input, 3 solver failure, 4 service unreachable or timed out (``schemas/errors.py``).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from flexinv.schemas.errors import FlexinvError

#: subcommands in the order of ``--help``; a module that is not installed is skipped
COMMANDS = ("solve", "models", "plot", "demo", "serve", "router", "submit", "batch", "sim",
            "rig", "rig_relay", "learn")

EXIT_OK, EXIT_INPUT, EXIT_SOLVER, EXIT_UNREACHABLE = 0, 2, 3, 4

log = logging.getLogger("flexinv")

#: OpenBLAS threads of every flexinv process and of the workers it spawns, unless the user
#: set them: the solvers' matrices are small (banded, per interval) and the service runs a
#: worker per core, so a BLAS thread pool per process only spins on the cores that the other
#: workers and the sparse solvers use, without shortening a solve
BLAS_THREADS = "1"


class _VersionAction(argparse.Action):
    """``--version`` without importing the solvers for every other command."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        from flexinv.solvers import SOLVER_VERSION

        print(SOLVER_VERSION)
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand; with ``command`` (its name on the command line, e.g.
    ``rig-relay``), of that one only, so that a command imports only the modules it uses
    (``flexinv serve`` starts its workers before the solvers are imported)."""
    parser = argparse.ArgumentParser(
        prog="flexinv",
        description="Noncausal feedforward for end-effector tracking of flexible-link "
                    "robots: model inversion with servo constraints.",
        epilog="exit codes: 0 success, 2 bad input, 3 solver failure, "
               "4 service unreachable or timed out")
    parser.add_argument("--version", action=_VersionAction, help="print the solver version")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output on stderr (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="errors only on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    only = command.replace("-", "_") if command else None
    for name in COMMANDS if only not in COMMANDS else (only,):
        module_name = f"flexinv.client.commands.{name}"
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue
            raise
        module.register(sub)
    return parser


#: logging flags accepted anywhere on the line, as users expect (``flexinv solve -q ...``)
GLOBAL_FLAGS = ("-v", "-vv", "-vvv", "--verbose", "-q", "--quiet")


def main(argv: list[str] | None = None) -> int:
    # before any command imports numpy or CasADi, whose OpenBLAS reads it once at load
    os.environ.setdefault("OPENBLAS_NUM_THREADS", BLAS_THREADS)
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" in argv:
        cut = argv.index("--")
        head, tail = argv[:cut], argv[cut:]
    else:
        head, tail = argv, []
    flags = [a for a in head if a in GLOBAL_FLAGS]
    rest = [a for a in head if a not in GLOBAL_FLAGS]
    # the top-level options take no value: the first word is the command (all of them
    # for the top-level help)
    command = next((a for a in rest if not a.startswith("-")), None)
    if command is not None and {"-h", "--help"} & set(rest[:rest.index(command)]):
        command = None
    args = build_parser(command).parse_args(flags + rest + tail)
    level = logging.ERROR if args.quiet else (logging.WARNING, logging.INFO,
                                              logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or EXIT_OK)
    except FlexinvError as exc:
        log.error("%s: %s%s", exc.code, exc.message, f" (at {exc.path})" if exc.path else "")
        return exc.exit_code
    except KeyboardInterrupt:
        log.error("interrupted")
        return 130
    except ValueError as exc:
        from flexinv.client.io import OutputPathError  # (numpy: not for every command)

        if not isinstance(exc, OutputPathError):
            raise
        log.error("%s", exc)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())

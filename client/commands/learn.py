"""``flexinv learn TASK --iterations K``: learn a repetitive task's feedforward on the
simulated rig in this process (model-inversion ILC, ``solvers/ilc.py``)."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
from pathlib import Path

from flexinv.client import io
from flexinv.client.cli import EXIT_OK, EXIT_SOLVER
from flexinv.client.commands.sim import add_plant_options

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("learn", help="learn a repetitive task's feedforward on the rig (ILC)",
                       description="Iterative learning control on top of stable inversion: "
                                   "run the exact feedforward on the simulated rig, correct "
                                   "the commanded trajectory by the filtered measured error "
                                   "(r_cmd <- r_cmd - L Q(e)), re-solve, repeat until a stop "
                                   "rule (tolerance, no improvement, a limit, the budget).")
    p.add_argument("task", help="task document (JSON, method exact), or - for stdin")
    add_learning_options(p)
    p.add_argument("--models", metavar="DIR",
                   help="model documents DIR/*.json that the task names (as flexinv serve "
                        "--models DIR)")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="solve each run's inversion on a replica of the service at ENDPOINT "
                        "(repeatable), which stores every run with the learning's record; "
                        "default: in this process")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 configuration file (implies the service)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"),
                   help="Zenoh mode (default: peer, or the file's)")
    p.add_argument("--prefix", default="flexinv", help="Zenoh key prefix (default: flexinv)")
    p.add_argument("--timeout", type=float, default=None,
                   help="time limit per inversion on the service [s] (default: the "
                        "client's)")
    p.add_argument("--report", metavar="REPORT.json",
                   help="write the report (one entry per run) here instead of stdout")
    p.add_argument("--plot", metavar="DIR",
                   help="write the convergence history and the error per run into DIR")
    p.set_defaults(func=run)


def add_learning_options(p: argparse.ArgumentParser) -> None:
    """The options of the learning law and of the simulated rig (``flexinv learn``, and
    ``flexinv batch --learn`` for every task of the batch)."""
    p.add_argument("--iterations", type=int, default=5,
                   help="most learning updates after the first run (default 5)")
    p.add_argument("--gain", type=float, default=1.0, help="learning gain L in (0, 1]")
    p.add_argument("--bandwidth", type=float, default=2.0,
                   help="Q-filter cut-off [Hz] (zero-phase Butterworth; default 2)")
    p.add_argument("--order", type=int, default=2, help="Q-filter order per pass (default 2)")
    p.add_argument("--tol", type=float, default=5e-5,
                   help="stop when e_max <= TOL [m] (default 5e-5)")
    p.add_argument("--taper", type=float, default=0.2,
                   help="no correction within TAPER [s] of the horizon's ends (default 0.2)")
    p.add_argument("--ramp", type=float, default=None, metavar="S",
                   help="the correction fades in over S [s] after the taper (default: TAPER)")
    p.add_argument("--estimate-mass", action="store_true",
                   help="learn the end-effector mass from run 0's free vibration and "
                        "learn on the corrected model")
    p.add_argument("--knot-spacing", type=float, default=0.005, metavar="S",
                   help="knot spacing of the commanded trajectory [s] (default 0.005; "
                        "0: every sample)")
    add_plant_options(p, sim=("lockstep",), sim_default="lockstep",
                      sim_help="the simulated rig in this process, lockstep clock (the only "
                               "one)")
    p.add_argument("--measurement-noise", type=float, default=0.0, metavar="STD",
                   help="white noise on the measured end-effector [m] (default 0)")


def learning_arguments(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`flexinv.client.learning.learn` that
    :func:`add_learning_options` gives (but ``documents`` and ``base``)."""
    from flexinv.client.commands.sim import parse_effects

    return dict(iterations=args.iterations, gain=args.gain, bandwidth=args.bandwidth,
                order=args.order, tol=args.tol, taper=args.taper, ramp=args.ramp,
                estimate_mass=args.estimate_mass, knot_spacing=args.knot_spacing,
                payload=args.payload, seed=args.seed, plant=args.plant,
                effects=parse_effects(args.effect, args.payload), elements=args.elements,
                measurement_noise=args.measurement_noise)


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, files=("report",), dirs=("plot",))
    from flexinv.client.learning import learn, plot_learning
    from flexinv.solvers.model import model_documents

    doc = io.read_task_document(args.task)
    with contextlib.ExitStack() as stack:
        service = None
        if args.zenoh_connect or args.zenoh_config:
            from flexinv.client.remote import DEFAULT_TIMEOUT, ZenohClient

            service = stack.enter_context(ZenohClient(
                args.zenoh_connect, args.zenoh_config, args.prefix,
                timeout=DEFAULT_TIMEOUT if args.timeout is None else args.timeout,
                mode=args.zenoh_mode))
        out = learn(doc, **learning_arguments(args), service=service,
                    documents=model_documents(args.models) if args.models else None,
                    base=None if args.task == "-" else Path(args.task).parent)
    rep = out.report()
    rep.update(plant=args.plant, payload=args.payload, seed=args.seed,
               resumed=list(out.resumed))
    text = json.dumps(rep, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n", encoding="utf-8")
    else:
        print(text)
    if args.plot:
        for path in plot_learning(out, args.plot):
            log.info("wrote %s", path)
    log.info("learning %s after %d update(s): e_max %.4g mm -> %.4g mm (best: run %d)",
             out.status, out.iterations, out.history[0].e_max * 1e3,
             out.best.e_max * 1e3, out.best.k)
    if not out.success:
        log.error("%s: %s", out.status, out.message)
        return EXIT_SOLVER
    return EXIT_OK

"""``flexinv rig RESULT.json --rig NAME``: stream a result to a rig and record the run."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
from pathlib import Path

from flexinv.client import io
from flexinv.client.cli import EXIT_OK, EXIT_UNREACHABLE
from flexinv.schemas.errors import FlexinvError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="stream a result to a rig and record the run",
                       description="Stream a result's actuator setpoints (position, "
                                   "velocity, feedforward current per sample) to rig NAME "
                                   "over Zenoh, record its measurements, report the "
                                   "tracking errors.")
    p.add_argument("result", help="result document (JSON), or - for stdin")
    p.add_argument("--rig", default="sim", help="rig name (default: sim)")
    p.add_argument("--sim", choices=("lockstep", "realtime"),
                   help="start a simulated rig for this run (subprocess) and stop it after")
    p.add_argument("--payload", type=float, default=0.0,
                   help="with --sim: unmodelled payload [kg]")
    p.add_argument("--seed", type=int, default=0, help="with --sim: sensor noise seed")
    p.add_argument("--effect", action="append", default=[], metavar="NAME=VALUE",
                   help="with --sim: a plant effect (see flexinv sim --help)")
    p.add_argument("--plant", choices=("reduced", "fe"), default="reduced",
                   help="with --sim: the simulated rig's plant (flexinv sim --plant)")
    p.add_argument("--elements", type=int, default=None, metavar="N",
                   help="with --sim --plant fe: elements of link 2 (flexinv sim --elements)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="rig endpoint (default tcp/127.0.0.1:7450; ignored with --sim)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="the rig's clock (default: --sim's, else lockstep)")
    p.add_argument("--delay", type=int, default=None,
                   help="pipeline depth in samples (default 8)")
    p.add_argument("--reset", action="store_true",
                   help="place a simulated rig at the start pose (implied by --sim)")
    p.add_argument("--timeout", type=float, default=10.0, help="network timeout [s]")
    p.add_argument("--report", metavar="REPORT.json", help="write the run report")
    p.add_argument("--plot", metavar="DIR", help="write plots of the run into DIR")
    p.add_argument("--controller", choices=("ff", "lqr", "fl"), default="ff",
                   help="ff: feedforward with actuator feedback (Fig. 4); lqr: + gain-"
                        "scheduled LQR on the UKF state (Fig. 8); fl: input-output feedback "
                        "linearization of r_re(w) (Fig. 10). Feedback runs with delay 0.")
    p.add_argument("--w", type=float, default=0.75, help="fl: output weight w of r_re")
    p.add_argument("--P", type=float, default=10.0, help="fl: position gain of Eq. 45 [1/s^2]")
    p.add_argument("--D", type=float, default=10.0, help="fl: velocity gain of Eq. 45 [1/s]")
    p.set_defaults(func=run)


def _plant_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The ``flexinv sim`` options of ``--plant`` and ``--elements``."""
    if args.elements is not None and args.plant != "fe":
        raise FlexinvError("invalid_task", "--elements needs --plant fe")
    out = ("--plant", args.plant)
    return out + (("--elements", str(args.elements)) if args.elements is not None else ())


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, files=("report",), dirs=("plot",))
    from flexinv.client.commands.sim import parse_effects
    from flexinv.client.rig_report import plot_run, report
    from flexinv.client.rig_stream import spawned_sim, stream
    from flexinv.solvers.result import InversionResult
    from flexinv.solvers.tasks import model_for

    doc = io.read_result_document(args.result)
    result = InversionResult.from_document(doc)
    model = model_for(doc["task"])
    clock = args.clock or args.sim or "lockstep"
    controller = None
    delay = args.delay
    if args.controller != "ff":
        from flexinv.client.feedback import make_controller

        controller = make_controller(args.controller, w=args.w, P=args.P, D=args.D)
        delay = 0 if delay is None else delay  # feedback needs each measurement in time
    with contextlib.ExitStack() as stack:
        if args.sim:
            eff = parse_effects(args.effect, args.payload)
            changed = {k: v for k, v in eff.to_dict().items()
                       if k != "payload" and v != type(eff)().to_dict()[k]}
            endpoint = stack.enter_context(spawned_sim(args.rig, args.sim, args.payload,
                                                       args.seed, changed,
                                                       sim_args=_plant_args(args)))
            connect = (endpoint,)
        else:
            connect = tuple(args.zenoh_connect) or ("tcp/127.0.0.1:7450",)
        rec = stream(result, model, args.rig, controller, connect=connect, clock=clock,
                     delay=delay, reset=args.reset or bool(args.sim),
                     seed=args.seed if args.sim else None, timeout=args.timeout)
    rep = report(rec, result, model)
    log.info("%s on rig %s: e_rms %.4g mm, e_max %.4g mm, underruns %d, missed %d",
             result.method, args.rig, rep["e_rms"] * 1e3, rep["e_max"] * 1e3,
             rep["underruns"], rep["missed_deadlines"])
    text = json.dumps(rep, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n", encoding="utf-8")
    else:
        print(text)
    if args.plot:
        for p in plot_run(rec, result, args.plot, model):
            log.info("wrote %s", p)
    if not rep["complete"]:
        # the rig ended the run in a safe hold (lost stream, stop, a refused setpoint) or a
        # fault: the report is written, but the run failed
        log.error("unavailable: rig %s aborted the run: %s", args.rig,
                  rep["rig_reason"] or rep["rig_state"])
        return EXIT_UNREACHABLE
    return EXIT_OK

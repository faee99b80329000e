"""``flexinv rig RESULT.json --rig NAME``: stream a result to a rig and record the run;
``flexinv rig stop --rig NAME``: stop what the rig runs (the coordinated stop, then the
link's residual vibration measured at rest); ``flexinv rig replace NEW.json --rig NAME
--at T``: replace the running result from T on (``client/rig_replace.py``)."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
from pathlib import Path

from flexinv.client import io
from flexinv.client.cli import EXIT_OK, EXIT_UNREACHABLE
from flexinv.client.commands.sim import add_plant_options, add_zenoh_config, add_zenoh_mode
from flexinv.schemas.errors import FlexinvError

log = logging.getLogger(__name__)

#: exit code of a stream stopped by Ctrl-C (the report is written): the shell's 128 + SIGINT
EXIT_INTERRUPTED = 130


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="stream a result to a rig and record the run",
                       description="Stream a result's actuator setpoints (position, "
                                   "velocity, feedforward current per sample) to rig NAME "
                                   "over Zenoh, record its measurements, report the "
                                   "tracking errors. 'flexinv rig stop --rig NAME' stops "
                                   "the rig's run (coordinated stop within the limits) and "
                                   "reports the link's residual vibration; Ctrl-C on a "
                                   "stream does the same and writes the report. 'flexinv "
                                   "rig replace NEW.json --rig NAME --at T' replaces the "
                                   "running result from T on, when NEW starts in its state "
                                   "at T.")
    p.add_argument("result", help="result document (JSON), or - for stdin; 'stop': stop "
                                  "the rig's run; 'replace': replace the running result")
    p.add_argument("replacement", nargs="?", metavar="NEW.json",
                   help="replace: the new result document (JSON, or - for stdin)")
    p.add_argument("--at", metavar="T", default=None,
                   help="replace: the running result's time T [s] from which the new result "
                        "applies (its sample 0 at T), or +S: S seconds after the sample the "
                        "rig applies now. The new result must start in the running one's "
                        "state at T (a result computed from that state, e.g. a sequence "
                        "trajectory that starts there); otherwise it is refused, naming the "
                        "mismatch")
    p.add_argument("--tolerance", metavar="SIGNAL=V,...", default=None,
                   help="replace: the state match, e.g. position=1e-5,velocity=1e-3,"
                        "deflection=1e-5,deflection_rate=1e-3 (m, m/s; these are the "
                        "defaults)")
    p.add_argument("--rig", default="sim", help="rig name (default: sim)")
    add_plant_options(p, sim=("lockstep", "realtime"),
                      sim_help="start a simulated rig for this run (subprocess) and stop it "
                               "after", elements=None, prefix="with --sim: ")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="rig endpoint (default tcp/127.0.0.1:7450; ignored with --sim); "
                        "with --zenoh-mode client: the routers (repeatable, tried in turn; "
                        "a --sim rig then runs behind them too)")
    add_zenoh_mode(p)
    add_zenoh_config(p)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="the rig's clock (default: --sim's, else lockstep)")
    p.add_argument("--delay", type=int, default=None,
                   help="pipeline depth in samples (default 8)")
    p.add_argument("--reset", action="store_true",
                   help="place a simulated rig at the start pose (implied by --sim)")
    p.add_argument("--timeout", type=float, default=10.0, help="network timeout [s]")
    p.add_argument("--start-at", metavar="T", default=None,
                   help="start the stream's sample 0 at rig clock time T [s since the "
                        "epoch], or +S: S seconds from now; the rig holds the start pose "
                        "until then. The clock offset and round trip are estimated and "
                        "reported; a time in the past is refused")
    p.add_argument("--abort-on", metavar="SIGNAL=M,...", default=None,
                   help="tolerances of the run [m], e.g. actuator=1e-3,end_effector=2e-3 "
                        "(NAME=off disables one); past one the rig goes to its safe hold "
                        "and the report names the time, the signal and the value. "
                        "Defaults: actuator following error 10 mm (checked by the rig), "
                        "end-effector error 20 mm (with a controller that estimates it)")
    p.add_argument("--observe", type=float, default=None, metavar="S",
                   help="stop: seconds measured at rest after the stop (default 1)")
    p.add_argument("--report", metavar="REPORT.json", help="write the run report")
    p.add_argument("--plot", metavar="DIR", help="write plots of the run into DIR")
    p.add_argument("--controller", choices=("ff", "lqr", "fl"), default="ff",
                   help="ff: feedforward with actuator feedback (Fig. 4); lqr: + gain-"
                        "scheduled LQR on the UKF state (Fig. 8); fl: input-output feedback "
                        "linearization of r_re(w) (Fig. 10). Feedback runs with delay 0.")
    p.add_argument("--w", type=float, default=0.75, help="fl: output weight w of r_re")
    p.add_argument("--P", type=float, default=None,
                   help="fl: position gain of Eq. 45 [1/s^2] (default: "
                        "flexinv.client.feedback.FL_GAINS, 2500; the paper's 10)")
    p.add_argument("--D", type=float, default=None,
                   help="fl: velocity gain of Eq. 45 [1/s] (default: "
                        "flexinv.client.feedback.FL_GAINS, 100; the paper's 10)")
    p.add_argument("--integrate", choices=("deviation", "total", "feedforward"),
                   default=None,
                   help="lqr, fl: how the feedback's accelerations become position and "
                        "velocity setpoints: deviation (default: integrated from the "
                        "feedforward's), total (Fig. 8: integrated from the start) or "
                        "feedforward (none: the feedforward's setpoints, the feedback acts "
                        "through the current alone; for joints whose elastic modes carry "
                        "most of their inertia, as the two-link arm's elbow)")
    p.add_argument("--models", metavar="DIR",
                   help="model documents DIR/*.json that the result's task names (as "
                        "flexinv serve --models DIR); the rig is sent the document")
    p.set_defaults(func=run)


def _plant_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The ``flexinv sim`` options of ``--plant`` and ``--elements``."""
    if args.elements is not None and args.plant != "fe":
        raise FlexinvError("invalid_task", "--elements needs --plant fe")
    out = ("--plant", args.plant)
    return out + (("--elements", str(args.elements)) if args.elements is not None else ())


def _write(args: argparse.Namespace, doc: dict) -> None:
    """The command's JSON: into ``--report``, else on stdout."""
    text = json.dumps(doc, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n", encoding="utf-8")
    else:
        print(text)


def _routers(args: argparse.Namespace) -> tuple[str, ...]:
    """The routers of ``--zenoh-mode client`` (none in peer mode)."""
    if args.zenoh_mode != "client":
        return ()
    if not args.zenoh_connect:
        raise FlexinvError("invalid_task", "--zenoh-mode client needs the routers "
                           "(--zenoh-connect ENDPOINT, repeatable)")
    return tuple(args.zenoh_connect)


def _connect(args: argparse.Namespace) -> tuple[str, ...]:
    """Where the rig (or the routers in front of it) is reached."""
    return _routers(args) or tuple(args.zenoh_connect) or ("tcp/127.0.0.1:7450",)


@contextlib.contextmanager
def _session(args: argparse.Namespace):
    """The session of ``--zenoh-config`` (None without one: the command opens its own),
    connected where ``--zenoh-connect`` says, else where the file says."""
    if args.zenoh_config is None:
        yield None
        return
    from flexinv.client.rig_stream import open_session

    with open_session(tuple(args.zenoh_connect), args.zenoh_mode, args.timeout,
                      args.zenoh_config) as s:
        yield s


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, files=("report",), dirs=("plot",))
    if args.zenoh_config and args.sim:
        raise FlexinvError("invalid_task", "--zenoh-config is for a rig reached over Zenoh; "
                           "--sim starts one without it")
    if args.integrate is not None and args.controller == "ff":
        raise FlexinvError("invalid_task", f"--integrate {args.integrate} needs --controller "
                           "lqr or fl: the feedforward controller integrates nothing")
    if args.result == "stop":
        return _stop(args)
    if args.result == "replace":
        return _replace(args)
    if args.replacement is not None:
        raise FlexinvError("invalid_task", f"unexpected argument {args.replacement!r} (a "
                           f"second result is for 'flexinv rig replace NEW.json --at T')")
    from flexinv.client.commands.sim import parse_effects
    from flexinv.client.rig_report import plot_run, report
    from flexinv.client.rig_stream import spawned_sim, stream
    from flexinv.plant_sim.sequencer import Tolerances
    from flexinv.solvers.result import InversionResult
    from flexinv.solvers.tasks import model_for

    try:
        tolerances = Tolerances.parse(args.abort_on)
    except ValueError as exc:
        raise FlexinvError("invalid_task", f"--abort-on: {exc}") from exc
    doc = io.read_result_document(args.result)
    result = InversionResult.from_document(doc)
    documents = None
    if args.models:
        from flexinv.solvers.model import model_documents

        documents = model_documents(args.models)
    model = model_for(doc["task"], documents)
    clock = args.clock or args.sim or "lockstep"
    controller = None
    delay = args.delay
    if args.controller != "ff":
        from flexinv.client.feedback import FeedbackOptions, make_controller

        gains = {k: v for k, v in (("P", args.P), ("D", args.D)) if v is not None}
        options = (FeedbackOptions(integrate=args.integrate) if args.integrate is not None
                   else None)
        controller = make_controller(args.controller, w=args.w, options=options, **gains)
        delay = 0 if delay is None else delay  # feedback needs each measurement in time
    with contextlib.ExitStack() as stack:
        if args.sim:
            eff = parse_effects(args.effect, args.payload)
            changed = {k: v for k, v in eff.to_dict().items()
                       if k != "payload" and v != type(eff)().to_dict()[k]}
            endpoint = stack.enter_context(spawned_sim(args.rig, args.sim, args.payload,
                                                       args.seed, changed,
                                                       sim_args=_plant_args(args),
                                                       routers=_routers(args)))
            connect = _routers(args) or (endpoint,)
        else:
            connect = _connect(args)
        session = stack.enter_context(_session(args))
        rec = stream(result, model, args.rig, controller, session=session, connect=connect,
                     clock=clock,
                     delay=delay, reset=args.reset or bool(args.sim),
                     seed=args.seed if args.sim else None, timeout=args.timeout,
                     start_at=args.start_at, tolerances=tolerances, mode=args.zenoh_mode)
    result = rec.result or result  # after a replacement: the result the rig ran
    rep = report(rec, result, model)
    log.info("%s on rig %s: e_rms %.4g mm, e_max %.4g mm, underruns %d, missed %d",
             result.method, args.rig, rep["e_rms"] * 1e3, rep["e_max"] * 1e3,
             rep["underruns"], rep["missed_deadlines"])
    _write(args, rep)
    if args.plot:
        for p in plot_run(rec, result, args.plot, model):
            log.info("wrote %s", p)
    if rep["interrupted"]:
        log.error("interrupted: rig %s stopped (%s)", args.rig, rep["rig_reason"])
        return EXIT_INTERRUPTED
    if not rep["complete"]:
        # the rig ended the run in a safe hold (lost stream, stop, a refused setpoint) or a
        # fault: the report is written, but the run failed
        log.error("unavailable: rig %s aborted the run: %s", args.rig,
                  rep["rig_reason"] or rep["rig_state"])
        return EXIT_UNREACHABLE
    return EXIT_OK


def _stop(args: argparse.Namespace) -> int:
    from flexinv.client.rig_loop import STOP_OBSERVE
    from flexinv.client.rig_stream import stop_rig

    with _session(args) as session:
        out = stop_rig(args.rig, session=session, connect=_connect(args),
                       timeout=args.timeout, mode=args.zenoh_mode,
                       observe=STOP_OBSERVE if args.observe is None else args.observe)
    stop = out["stop"] or {}
    if out["stopped"]:
        log.info("rig %s stopped: %s; residual vibration: peak %s %s", args.rig,
                 out["rig_reason"], stop.get("peak_deflection"), stop.get("unit", ""))
    else:
        log.warning("rig %s was not running (%s): nothing to stop", args.rig,
                    out["rig_state"])
    _write(args, {k: v for k, v in out.items() if k != "status"})
    return EXIT_OK


def _replace(args: argparse.Namespace) -> int:
    from flexinv.client.rig_replace import ReplaceTolerance, replace_stream

    if args.replacement is None or args.at is None:
        raise FlexinvError("invalid_task", "usage: flexinv rig replace NEW.json --rig NAME "
                           "--at T (the running result's time [s], or +S)")
    try:
        tolerance = ReplaceTolerance.parse(args.tolerance)
    except ValueError as exc:
        raise FlexinvError("invalid_task", f"--tolerance: {exc}") from exc
    doc = io.read_result_document(args.replacement)
    with _session(args) as session:
        out = replace_stream(doc, args.rig, args.at, session=session, connect=_connect(args),
                             mode=args.zenoh_mode, tolerance=tolerance, timeout=args.timeout)
    log.info("rig %s: replaced from t = %.4f s on; the run now ends at t = %.4f s", args.rig,
             out["at_t"], out["t_end"])
    _write(args, out)
    return EXIT_OK

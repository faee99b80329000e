"""``flexinv rig-relay``: a fault-injecting relay between a rig client and a rig
(``client/rig_relay.py``)."""

from __future__ import annotations

import argparse
import logging

from flexinv.client.cli import EXIT_OK
from flexinv.schemas.errors import FlexinvError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig-relay", help="relay a rig's link with injected faults",
                       description="Listen where a rig client connects, connect to the rig, "
                                   "and carry rig/NAME/* across, dropping, duplicating, "
                                   "reordering and delaying setpoint and measurement "
                                   "messages with seeded probabilities (control queries "
                                   "pass unchanged). Ends on SIGTERM or Ctrl-C.")
    p.add_argument("--rig", default="sim", help="rig name (default: sim)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   required=True, help="endpoint the client connects to")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   required=True, help="the rig's endpoint")
    p.add_argument("--drop", type=float, default=0.0, help="probability a message is lost")
    p.add_argument("--duplicate", type=float, default=0.0,
                   help="probability a message is delivered twice")
    p.add_argument("--reorder", type=float, default=0.0,
                   help="probability a message is delivered after the next one")
    p.add_argument("--delay", type=float, default=0.0, help="fixed delay [s]")
    p.add_argument("--jitter", type=float, default=0.0,
                   help="extra delay uniform in [0, JITTER] [s], order kept")
    p.add_argument("--seed", type=int, default=0, help="seed of the faults")
    p.add_argument("--duration-limit", type=float, default=None, metavar="S",
                   help="leave after S seconds of wall time")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flexinv.client.rig_relay import LinkFaults, run_process

    try:
        faults = LinkFaults(drop=args.drop, duplicate=args.duplicate, reorder=args.reorder,
                            delay=args.delay, jitter=args.jitter, seed=args.seed)
    except ValueError as exc:
        raise FlexinvError("invalid_task", str(exc)) from exc
    run_process(args.rig, tuple(args.zenoh_listen), tuple(args.zenoh_connect), faults,
                args.duration_limit)
    return EXIT_OK

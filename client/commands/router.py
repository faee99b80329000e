"""``flexinv router --listen EP``: a Zenoh router for replicas and clients on many hosts.

A router-mode Zenoh session with flexinv's defaults (multicast scouting and gossip off,
a 2 s lease) or a configuration file of ``config/`` (user/password, access control, TLS),
the mode set to ``router`` on top of it. Replicas (``flexinv serve --zenoh-mode client``)
and clients (``submit``, ``batch``, ``--zenoh-mode client``) connect to it; routers given
``--connect`` to each other form one network, so that a client or replica that loses its
router fails over to another (``docs/deployment.md``). The router holds no state of the
service: restarted, it is rejoined by every session within about a second. Runs until
SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)

#: the default endpoint: loopback, as every default of flexinv
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router", help="run a Zenoh router that replicas and clients meet through",
        description="Run a router-mode Zenoh session (scouting off; --zenoh-config for "
                    "the user/password, access control and TLS files of config/). Replicas "
                    "and clients connect to it in client mode. Runs until SIGINT or SIGTERM.")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN}, or "
                        "the file's)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 configuration (authentication, access control, TLS); "
                        "its mode is replaced by router")
    p.add_argument("--zenoh-insecure", action="store_true",
                   help="allow a non-loopback endpoint without authentication (user/password "
                        "or mutual TLS; refused otherwise)")
    p.set_defaults(func=run)


def router_config(config_file: str | None, listen: tuple[str, ...] | None,
                  connect: tuple[str, ...] = ()):
    """The Zenoh configuration of a router (``listen=None``: the file's, else loopback)."""
    from flexinv.zenoh_config import RECONNECT, zenoh_config

    if listen is None and config_file is None:
        listen = (DEFAULT_LISTEN,)
    return zenoh_config(config_file, listen=listen, connect=connect, mode="router",
                        retry=RECONNECT if config_file is None else None)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from flexinv.client.commands.serve import (
        refuse_open_zenoh,
        stop_on_signals,
        unauthenticated_endpoints,
    )

    conf = router_config(args.zenoh_config, tuple(args.listen) if args.listen else None,
                         tuple(args.connect or ()))
    refuse_open_zenoh(unauthenticated_endpoints(conf), args.zenoh_insecure, "router")
    with stop_on_signals() as stop:
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            log.error("cannot open the router: %s", exc)
            return 4
        with session:
            log.info("router %s listening on %s", session.zid(),
                     ", ".join(args.listen or ()) or "the file's endpoints")
            stop.wait()
    return 0

"""``flexinv sim --rig NAME``: the simulated rig as a Zenoh node (``plant_sim/node.py``)."""

from __future__ import annotations

import argparse
import dataclasses
import logging

from flexinv.client.cli import EXIT_OK
from flexinv.schemas.errors import FlexinvError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run the simulated rig (Zenoh node)",
                       description="Run the simulated rig: subscribes rig/NAME/setpoint, "
                                   "publishes rig/NAME/measurement and rig/NAME/status, "
                                   "answers rig/NAME/control (see plant_sim/node.py).")
    p.add_argument("--rig", default="sim", help="rig name (default: sim)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: step one sample when the next setpoint arrives (tests, "
                        "as fast as the plant computes); realtime: step at absolute 0.5 ms "
                        "deadlines, hold safely on an underrun (default: lockstep)")
    p.add_argument("--model", default="flexible_parallel_robot",
                   help="default model (a reset may name another)")
    add_plant_options(p)
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (default tcp/127.0.0.1:7450)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to (repeatable; with --zenoh-mode client: the "
                        "routers)")
    add_zenoh_mode(p)
    add_zenoh_config(p)
    p.add_argument("--duration-limit", type=float, default=None, metavar="S",
                   help="leave after S seconds of wall time")
    p.add_argument("--realtime-batch", type=int, default=8, metavar="N",
                   help="realtime clock: measurement records per message (default 8, "
                        "one message every 4 ms; 1 sends each sample at once)")
    p.add_argument("--rt-priority", type=int, default=50, metavar="P",
                   help="realtime clock: SCHED_FIFO priority of the clock thread during a "
                        "run (1-99, default 50; 0: normal scheduling; without the "
                        "permission the node warns and runs at normal priority)")
    p.set_defaults(func=run)


def add_zenoh_mode(p: argparse.ArgumentParser) -> None:
    """``--zenoh-mode``, as ``flexinv serve`` and ``flexinv batch`` have it."""
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default=None,
                   help="Zenoh mode (default: peer); client: through the routers given by "
                        "--zenoh-connect (flexinv router), listening on nothing, failing "
                        "over to the next router")


def add_zenoh_config(p: argparse.ArgumentParser) -> None:
    """``--zenoh-config FILE`` of the rig commands (``flexinv sim``, ``flexinv rig``)."""
    p.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="Zenoh JSON5 configuration (user/password for the access rules of "
                        "config/zenoh-acl.json5, TLS); --zenoh-listen, --zenoh-connect and "
                        "--zenoh-mode are applied on top of it")


def add_plant_options(p: argparse.ArgumentParser, *, sim: tuple[str, ...] = (),
                      sim_default: str | None = None, sim_help: str = "",
                      elements: int | None = 8, prefix: str = "") -> None:
    """The simulated rig's options, shared by ``flexinv sim``, ``flexinv rig --sim`` and
    ``flexinv learn``: ``--sim`` (when ``sim`` names its clocks), ``--payload``,
    ``--seed``, ``--effect``, ``--plant`` and ``--elements`` (default ``elements``;
    None: the node's own). ``prefix`` starts every help text (e.g. ``"with --sim: "``)."""
    if sim:
        p.add_argument("--sim", choices=sim, default=sim_default, help=sim_help)
    p.add_argument("--payload", type=float, default=0.0,
                   help=f"{prefix}unmodelled payload [kg]")
    p.add_argument("--seed", type=int, default=0, help=f"{prefix}sensor noise seed")
    p.add_argument("--effect", action="append", default=[], metavar="NAME=VALUE",
                   help=f"{prefix}set a PlantEffects field, e.g. friction=false or v_max=60")
    p.add_argument("--plant", choices=("reduced", "fe"), default="reduced",
                   help=f"{prefix}reduced: the solvers' model; fe: the finite-element rig "
                        f"(Exudyn, link 2 as ANCF cable elements; flexible_parallel_robot "
                        f"only)")
    p.add_argument("--elements", type=int, default=elements, metavar="N",
                   help=f"{prefix}--plant fe: number of elements of link 2 (default "
                        f"{8 if elements is None else elements})")


def parse_effects(items: list[str], payload: float):
    """PlantEffects from ``NAME=VALUE`` strings (bools: true/false/1/0)."""
    from flexinv.plant_sim.effects import PlantEffects

    fields = {f.name: f for f in dataclasses.fields(PlantEffects)}
    changes: dict = {"payload": payload}
    for item in items:
        name, _, value = item.partition("=")
        if name not in fields:
            raise FlexinvError("invalid_task", f"unknown plant effect {name!r}; known: "
                               f"{sorted(fields)}")
        kind = fields[name].type
        try:
            if kind in (bool, "bool"):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                changes[name] = value.lower() in ("true", "1")
            elif kind in (int, "int"):
                changes[name] = int(value)
            else:
                changes[name] = float(value)
        except ValueError as exc:
            raise FlexinvError("invalid_task", f"bad value {value!r} for plant effect "
                               f"{name}") from exc
    try:
        return PlantEffects(**changes)
    except ValueError as exc:
        raise FlexinvError("invalid_task", str(exc)) from exc


def run(args: argparse.Namespace) -> int:
    from flexinv.plant_sim.node import NodeConfig, serve

    effects = parse_effects(args.effect, args.payload)
    listen = tuple(args.zenoh_listen) or (() if args.zenoh_config else
                                          ("tcp/127.0.0.1:7450",))
    try:
        config = NodeConfig(rig=args.rig, clock=args.clock, model=args.model, effects=effects,
                            seed=args.seed, listen=listen, connect=tuple(args.zenoh_connect),
                            mode=args.zenoh_mode,
                            duration_limit=args.duration_limit,
                            realtime_batch=args.realtime_batch,
                            rt_priority=args.rt_priority,
                            fe_elements=args.elements if args.plant == "fe" else None,
                            config_file=args.zenoh_config)
    except ValueError as exc:
        raise FlexinvError("invalid_task", str(exc)) from exc
    serve(config)
    return EXIT_OK

"""``flexinv serve``: run the trajectory service (Zenoh queryables and HTTP).

It says on stderr, without ``-v`` (``-q`` silences it), that it is starting its workers
and, once it answers, one ready line with its endpoints (:func:`ready_line`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from flexinv.service.config import DEFAULT_STORE, MiB, ServiceConfig, is_loopback_host

log = logging.getLogger(__name__)

_D = ServiceConfig.__dataclass_fields__

#: environment variable holding the HTTP bearer token (not visible in the process list)
TOKEN_ENV = "FLEXINV_HTTP_TOKEN"


def _default(name: str):
    f = _D[name]
    return f.default


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="run the trajectory service (Zenoh and HTTP)",
        description="Serve inversions over Zenoh (queryables <prefix>/inversion/<model> and "
                    "<prefix>/replicas/<id>/inversion/<model>, liveliness token "
                    "<prefix>/replicas/<id>, cancel <prefix>/cancel/<id>, progress "
                    "<prefix>/progress/<id>) and HTTP (POST /v1/inversions, GET "
                    "/v1/inversions/<id>, GET /v1/inversions/<id>/progress, DELETE "
                    "/v1/inversions/<id>, /v1/models, /healthz, /metrics). Prints one "
                    "ready line on stderr; runs until SIGINT or SIGTERM.")
    z = p.add_argument_group("Zenoh")
    z.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 configuration (client/router mode, TLS, user/password, "
                        "access control); replaces the loopback peer defaults")
    z.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    z.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to (repeatable)")
    z.add_argument("--zenoh-mode", choices=("peer", "client"),
                   help="Zenoh mode (default: peer, or the file's); client: through the "
                        "routers given by --zenoh-connect (flexinv router), listening on "
                        "nothing, failing over to the next router")
    z.add_argument("--peer-lookup-timeout", type=float,
                   default=_default("peer_lookup_timeout"),
                   help="longest wait for the other replicas' stores and claims before "
                        "solving a missed task, in s (0: this replica's store only; "
                        "default %(default)s)")
    z.add_argument("--no-zenoh", action="store_true", help="HTTP only")
    z.add_argument("--zenoh-insecure", action="store_true",
                   help="allow Zenoh to listen on a non-loopback endpoint without "
                        "authentication (user/password or mutual TLS; refused otherwise)")
    z.add_argument("--prefix", default=_default("prefix"), help="key prefix (default flexinv)")
    z.add_argument("--replica-id", help="replica id in the keys (default: random)")
    h = p.add_argument_group("HTTP")
    h.add_argument("--http", default=_default("http"), metavar="HOST:PORT",
                   help="HTTP address (default 127.0.0.1:8080; port 0 picks one)")
    h.add_argument("--no-http", action="store_true", help="Zenoh only")
    tok = h.add_mutually_exclusive_group()
    tok.add_argument("--http-token-file", metavar="FILE",
                     help="require the bearer token written in FILE (its first line; keep "
                          f"the file private). Default: ${TOKEN_ENV}, or no token")
    tok.add_argument("--http-token", metavar="TOKEN",
                     help="require this bearer token (visible to every user in the process "
                          f"list: prefer --http-token-file or ${TOKEN_ENV})")
    h.add_argument("--http-insecure", action="store_true",
                   help="allow HTTP on a non-loopback address without a token (refused "
                        "otherwise)")
    w = p.add_argument_group("workers and limits")
    w.add_argument("--workers", type=int, help="worker processes (default: one per CPU)")
    w.add_argument("--queue-depth", type=int, default=_default("queue_depth"),
                   help="tasks waiting for a worker before 'busy' (default %(default)s)")
    w.add_argument("--client-queue-depth", type=int, default=_default("client_queue_depth"),
                   help="tasks one client may have waiting (default: half the queue)")
    w.add_argument("--queue-max-mb", type=float, default=_default("queue_max_bytes") / MiB,
                   help="total size of the waiting tasks in MiB (default %(default)s)")
    w.add_argument("--task-timeout", type=float, default=_default("task_timeout"),
                   help="time limit per task in s, counted from its arrival (default "
                        "%(default)s)")
    w.add_argument("--max-body-mb", type=float, default=_default("max_body_bytes") / MiB,
                   help="request size limit in MiB (default %(default)s)")
    w.add_argument("--max-horizon", type=float, default=_default("max_horizon"),
                   help="longest result horizon in s (default %(default)s)")
    w.add_argument("--max-samples", type=int, default=_default("max_samples"),
                   help="most output samples per result (default %(default)s)")
    w.add_argument("--http-max-connections", type=int,
                   default=_default("http_max_connections"),
                   help="open HTTP connections before 'busy' (default %(default)s)")
    w.add_argument("--http-request-deadline", type=float,
                   default=_default("http_request_deadline"),
                   help="time to receive one HTTP request in s (default %(default)s)")
    w.add_argument("--no-warmup", action="store_true",
                   help="do not warm the workers up with short tasks at start (nor the served "
                        "documents of --models in the background)")
    m = p.add_argument_group("models")
    m.add_argument("--models", metavar="DIR",
                   help="also serve every model document DIR/*.json under its name "
                        "(<prefix>/inversion/<name>, GET /v1/models)")
    m.add_argument("--model-cache-size", type=int, default=_default("model_cache_size"),
                   help="models each worker keeps built, least recently used dropped first "
                        "(default %(default)s)")
    s = p.add_argument_group("result store")
    s.add_argument("--store", default=DEFAULT_STORE, metavar="PATH",
                   help="SQLite file (default ~/.cache/flexinv/results.sqlite3)")
    s.add_argument("--no-store", action="store_true", help="solve every task, store nothing")
    s.add_argument("--store-max-mb", type=float, default=_default("store_max_bytes") / MiB,
                   help="size bound of the store in MiB (default %(default)s)")
    s.add_argument("--store-busy-timeout", type=float, default=_default("store_busy_timeout"),
                   help="longest wait of a store operation for a lock held by another "
                        "writer, in s; past it the result is answered but not stored "
                        "(default %(default)s)")
    p.set_defaults(func=run)


def http_token(args: argparse.Namespace) -> str | None:
    """The bearer token: ``--http-token``, else the first line of ``--http-token-file``,
    else ``$FLEXINV_HTTP_TOKEN``, else None (an empty value counts as none).

    Raises
    ------
    ValueError
        If the token file cannot be read, or is empty.
    """
    if args.http_token:
        log.warning("--http-token is visible in the process list; prefer --http-token-file "
                    "or $%s", TOKEN_ENV)
        return args.http_token
    if args.http_token_file:
        path = Path(args.http_token_file)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"HTTP token file {path}: {exc}") from exc
        token = lines[0].strip() if lines else ""
        if not token:
            raise ValueError(f"HTTP token file {path} is empty")
        if os.name == "posix" and path.stat().st_mode & 0o077:
            log.warning("HTTP token file %s is readable by other users (chmod 600 it)", path)
        return token
    return os.environ.get(TOKEN_ENV) or None


def _endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint (``tcp/HOST:PORT#metadata``); "" for a Unix socket."""
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return ""
    return address.split("?")[0].split("#")[0].rpartition(":")[0]


def unauthenticated_zenoh_endpoints(config: ServiceConfig) -> list[str]:
    """The endpoints the replica's Zenoh session listens on that other machines can reach
    without authenticating: every non-loopback one, unless the configuration checks user
    names and passwords (``transport/auth/usrpwd/dictionary_file``) or, for a ``tls/``
    endpoint, client certificates (``enable_mtls``).

    Raises
    ------
    FlexinvError
        ``invalid_task`` if the Zenoh configuration file cannot be read.
    """
    if not config.zenoh:
        return []
    from flexinv.service.zenoh_server import session_config

    return unauthenticated_endpoints(session_config(config))


def unauthenticated_endpoints(conf) -> list[str]:
    """The endpoints a Zenoh configuration (``zenoh.Config``) listens on that other
    machines can reach without authenticating (see :func:`unauthenticated_zenoh_endpoints`);
    none in client mode, which listens on nothing."""

    def get(path: str):
        return json.loads(conf.get_json(path))

    if get("transport/auth/usrpwd/dictionary_file") or get("mode") == "client":
        return []
    endpoints = get("listen/endpoints")
    if isinstance(endpoints, dict):  # Zenoh's default: one list per mode
        endpoints = endpoints.get(get("mode") or "peer", [])
    mtls = bool(get("transport/link/tls/enable_mtls"))
    return [e for e in endpoints if not is_loopback_host(_endpoint_host(e))
            and not (mtls and e.startswith("tls/"))]


def refuse_open_zenoh(exposed: list[str], insecure: bool, what: str) -> None:
    """Refuse Zenoh endpoints reachable from other machines without authentication
    (``invalid_task``, naming them), unless ``insecure``; then warn about each."""
    from flexinv.schemas.errors import FlexinvError

    if exposed and not insecure:
        raise FlexinvError(
            "invalid_task", f"{what} configuration: Zenoh on {', '.join(exposed)}, reachable "
            "from other machines, needs authentication (a --zenoh-config with user/password "
            "or mutual TLS, see config/README.md) or an explicit --zenoh-insecure")
    for endpoint in exposed:
        log.warning("Zenoh listens on %s WITHOUT AUTHENTICATION (--zenoh-insecure): anyone "
                    "who can reach it may query the service or pose as a replica", endpoint)


@contextlib.contextmanager
def stop_on_signals():
    """An event set by SIGINT or SIGTERM while in the block (the handlers restored after)."""
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        log.info("signal %d: shutting down", signum)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    kwargs = {
        "prefix": args.prefix,
        "zenoh": not args.no_zenoh,
        "zenoh_config": args.zenoh_config,
        "zenoh_connect": tuple(args.zenoh_connect or ()),
        "zenoh_mode": args.zenoh_mode,
        "peer_lookup_timeout": args.peer_lookup_timeout,
        "http": None if args.no_http else args.http,
        "http_token": http_token(args),
        "http_allow_unauthenticated": args.http_insecure,
        "queue_depth": args.queue_depth,
        "client_queue_depth": args.client_queue_depth,
        "queue_max_bytes": int(args.queue_max_mb * MiB),
        "http_max_connections": args.http_max_connections,
        "http_request_deadline": args.http_request_deadline,
        "task_timeout": args.task_timeout,
        "max_body_bytes": int(args.max_body_mb * MiB),
        "max_horizon": args.max_horizon,
        "max_samples": args.max_samples,
        "warmup": not args.no_warmup,
        "store": None if args.no_store else args.store,
        "store_max_bytes": int(args.store_max_mb * MiB),
        "store_busy_timeout": args.store_busy_timeout,
        "models_dir": args.models,
        "model_cache_size": args.model_cache_size,
    }
    if args.zenoh_listen:
        kwargs["zenoh_listen"] = tuple(args.zenoh_listen)
    elif args.zenoh_config:
        kwargs["zenoh_listen"] = ()
    if args.workers is not None:
        kwargs["workers"] = args.workers
    if args.replica_id:
        kwargs["replica_id"] = args.replica_id
    return ServiceConfig(**kwargs)


def ready_line(service, config: ServiceConfig) -> str:
    """The one line ``serve`` prints once it answers: replica, workers, endpoints, store."""
    zenoh = config.zenoh_summary()
    store = config.store_path() or "off"
    served = ""
    if service.documents:
        names = ", ".join(sorted(service.documents))
        served = (f"; served models {names} (warming up in the background)" if config.warmup
                  else f"; served models {names} (not warmed up, --no-warmup)")
    return (f"flexinv serve: replica {config.replica_id} ready with {config.workers} workers; "
            f"zenoh {zenoh} (keys {config.prefix}/inversion/<model>), http "
            f"{service.http_url or 'off'}, store {store}{served}")


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        sys.stderr.write(text + "\n")
        sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    from flexinv.schemas.errors import FlexinvError

    try:
        config = config_from_args(args)
    except ValueError as exc:
        raise FlexinvError("invalid_task", str(exc)) from exc
    if config.http_exposed():
        if config.http_token is None:
            log.warning("HTTP on %s WITHOUT AUTHENTICATION (--http-insecure): anyone who "
                        "can reach it may submit tasks and read results", config.http)
        else:
            log.warning("HTTP on %s: the bearer token travels in clear text; put a "
                        "TLS-terminating proxy in front of it", config.http)
    refuse_open_zenoh(unauthenticated_zenoh_endpoints(config), args.zenoh_insecure,
                      "service")
    with stop_on_signals() as stop:
        _say(args, f"flexinv serve: starting {config.workers} workers"
                   f"{' (warming up once ready, while no request waits)' if config.warmup else ''}"
                   " ...")
        # the workers are spawned before this process imports the service and the solvers,
        # so that both import at once (served documents are read first: the workers get
        # them)
        pool = None
        if not config.models_dir:
            from flexinv.service.workers import pool_for

            pool = pool_for(config, {})
            pool.start()
        try:
            from flexinv.service.app import Service

            try:
                service = Service(config, pool)
            except BaseException:
                if pool is not None:
                    pool.close()
                raise
            service.start()  # on failure it closes itself, the pool too
        except (RuntimeError, OSError) as exc:
            log.error("cannot start the service: %s", exc)
            return 4
        try:
            _say(args, ready_line(service, config))
            stop.wait()
        finally:
            service.close()
    return 0

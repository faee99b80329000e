"""Configuration of the trajectory service: every limit with its default and its unit.

One typed, frozen dataclass, :class:`ServiceConfig`; ``flexinv serve`` fills it from its
flags, tests and embedders build it directly (``Service(ServiceConfig(...))``).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["DEFAULT_STORE", "MiB", "ServiceConfig", "default_store_path", "is_loopback_host"]

MiB = 1024 * 1024


def default_store_path() -> Path:
    """``$XDG_CACHE_HOME/flexinv/results.sqlite3`` (``~/.cache`` when unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "flexinv" / "results.sqlite3"


#: marker for "the default store path" (resolved when the service starts)
DEFAULT_STORE = "default"


def is_loopback_host(host: str) -> bool:
    """True if ``host`` (an IP literal, ``[v6]`` or ``localhost``) can only be reached from
    this machine; an empty host means the HTTP default, 127.0.0.1.

    Any other name counts as reachable from elsewhere: it may resolve to anything.
    """
    host = host.strip("[]")
    if host in ("", "localhost") or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _http_host(address: str) -> str:
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"service configuration: HTTP address {address!r} is not HOST:PORT")
    return host


def _token_ok(token: str) -> bool:
    # an HTTP header value: visible ASCII only (no spaces, no control characters)
    return bool(token) and all("!" <= c <= "~" for c in token)


def _replica_id() -> str:
    return uuid.uuid4().hex[:12]


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``flexinv serve`` can be told; defaults are the documented limits."""

    # ------------------------------------------------------------------ identity, keys
    prefix: str = "flexinv"
    """Zenoh key prefix: queryables ``<prefix>/inversion/<model>``, liveliness token
    ``<prefix>/replicas/<id>``, per-replica keys ``<prefix>/replicas/<id>/inversion/<model>``
    and ``<prefix>/replicas/<id>/info``."""

    replica_id: str = field(default_factory=_replica_id)
    """Identifier of this replica in its Zenoh keys (a chunk of key expression; default a
    random 12-digit hex string)."""

    # ------------------------------------------------------------------ Zenoh transport
    zenoh: bool = True
    """Open the Zenoh session and declare the queryables (False: HTTP only)."""

    zenoh_config: str | None = None
    """Path of a Zenoh JSON5 configuration file (client or router mode, TLS, user/password,
    access control). When given, only ``zenoh_listen``/``zenoh_connect`` given explicitly
    are applied on top of it; the defaults below are not."""

    zenoh_listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Endpoints the session listens on (default: loopback port 7447)."""

    zenoh_connect: tuple[str, ...] = ()
    """Endpoints the session connects to (other peers or a router)."""

    zenoh_lease: float = 2.0
    """Zenoh link lease [s]: a hung replica leaves liveliness after about this long (the
    Zenoh default is 10 s)."""

    zenoh_mode: str | None = None
    """Zenoh session mode: ``peer`` (the default without a configuration file), or
    ``client`` behind one or more routers (``zenoh_connect``; a client listens on
    nothing and moves to the next router when it loses one). None: the file's mode."""

    peer_lookup_timeout: float = 0.5
    """Longest a replica waits for the other replicas' stores (``<prefix>/results/<id>``)
    and their claims on a task it misses before solving it itself [s]; 0 turns the one
    result space off (each replica answers from its own store only). A lookup is a round
    trip between replicas; the bound only cuts short a replica that does not answer."""

    # ------------------------------------------------------------------ HTTP transport
    http: str | None = "127.0.0.1:8080"
    """``HOST:PORT`` of the HTTP server (port 0 picks a free port); None: no HTTP."""

    http_token: str | None = field(default=None, repr=False)
    """Bearer token every HTTP request but ``/healthz`` must carry (``Authorization: Bearer
    <token>``, compared in constant time); visible ASCII, no spaces. None: no
    authentication (the loopback default). Wrong or missing: ``unauthorized``, 401. Never
    shown in the configuration's repr or in logs. HTTP has no TLS: off loopback, put it
    behind a TLS-terminating proxy."""

    http_allow_unauthenticated: bool = False
    """Allow HTTP on an address other than loopback without ``http_token``. Off by default:
    such a configuration is refused (``ValueError``), since anyone who can reach the port
    could then submit tasks and read results."""

    http_read_timeout: float = 30.0
    """Socket timeout of an HTTP connection while reading a request [s]: the longest pause
    between two pieces of it."""

    http_request_deadline: float = 60.0
    """Longest an HTTP client may take to send one whole request, headers and body [s]
    (a client trickling bytes within the read timeout is cut off here); past it the
    connection is closed (``timeout``, 504, if nothing was answered yet)."""

    http_max_connections: int = 64
    """HTTP connections served at once (one thread each) [connections]; one more is
    answered ``busy`` (503) at once and closed."""

    # ------------------------------------------------------------------ workers, queue
    workers: int = field(default_factory=lambda: max(1, os.cpu_count() or 1))
    """Worker processes solving tasks in parallel (spawn start method); default: one per
    CPU."""

    queue_depth: int = 64
    """Tasks that may wait for a free worker [tasks]; one more is refused with ``busy``
    (503). Clients (an HTTP peer address, a Zenoh querier) are served round-robin."""

    client_queue_depth: int | None = None
    """Tasks one client may have waiting [tasks] (an HTTP client is its peer address, a
    Zenoh client its querier's id when it sends one, else all of Zenoh is one client);
    one more is ``busy`` (503). None: half of ``queue_depth`` (at least 1)."""

    queue_max_bytes: int = 128 * MiB
    """Total size of the task documents waiting for a worker [bytes]; a task that would
    pass it is ``busy`` (503). Must be at least ``max_body_bytes``. The serve process
    keeps a queued task as its bytes only (the worker parses them)."""

    validate_process_bytes: int = 1 * MiB
    """Task documents of at least this size [bytes] are parsed and validated in the
    admission process, a process of their own (``flexinv.service.admission``): parsing
    megabytes holds the interpreter for hundreds of milliseconds, which would delay every
    other request of the serve process. 0 admits every document in the serve process."""

    validate_max_bytes: int = 16 * MiB
    """Total size of the task documents being parsed and validated at once [bytes]
    (parsing holds several times a document's size); larger ones wait their turn.
    Documents under 1 MiB pass without waiting. Memory budget of the serve process: its
    idle RSS plus the bytes of the requests it holds (queued, at most
    ``queue_max_bytes``, or being received) plus 24 times this (the parsed and the
    normalised form of the documents being validated, and what the allocator keeps)."""

    task_timeout: float = 120.0
    """Time limit of one task from its arrival [s], queueing included, whatever its method;
    a task's ``options.timeout`` (which a task of method ``exact`` may not give) may only
    lower it. Past it the answer is ``timeout`` (504) and a worker solving it is ended and
    replaced; a task still queued then is not solved."""

    reply_timeout: float = 600.0
    """Longest an HTTP request waits for its answer, queueing included [s] (``timeout``).
    A client that closes its connection meanwhile counts as gone: its task, if still
    queued, is dropped unsolved (so is one of a client that half-closes, which HTTP cannot
    tell from a close)."""

    zenoh_query_timeout: float = 300.0
    """How long a Zenoh querier waits for its answer, when its query does not say [s]
    (a query may carry ``timeout=<s>`` in its selector parameters); past it a still
    queued task of that query alone is dropped unsolved. The default is the client's."""

    zenoh_handler_threads: int = 4
    """Threads that parse, validate and look up Zenoh queries off the Zenoh callback
    [threads], so that a large task does not delay another client's stored answer."""

    zenoh_pending: int = 256
    """Zenoh queries that may wait for a handler thread [queries]; one more is ``busy``
    (503)."""

    worker_start_timeout: float = 120.0
    """Longest a new worker may take to import the solvers before it counts as failed [s]."""

    warmup: bool = True
    """Once ready, workers solve short tasks per built-in model, so that models and CasADi
    functions are built (and their compilation begun) before requests need them, then warm
    the served documents (``models_dir``) up the same way, one task at a time while no
    request waits (the metric ``models_warmed_total``): a request never waits for more than
    one warm-up task."""

    # ------------------------------------------------------------------ models
    models_dir: str | None = None
    """Folder of model documents (``*.json``, ``schemas/model.schema.json``) served by
    their names beside the built-in models (``flexinv serve --models DIR``); read and
    checked once at start. None: the built-in and installed models only."""

    model_cache_size: int = 32
    """Models a worker keeps built, with the compiled functions the solvers attach to them
    [models]: keyed by the model document's canonical hash (a built-in's name) and the
    task's parameter overrides, the least recently used dropped first."""

    # ------------------------------------------------------------------ request limits
    max_body_bytes: int = 16 * MiB
    """Largest task document [bytes] on either transport; past it ``too_large`` (413).
    A worker handling a document grows by up to about 24 times its size while it parses
    and validates it."""

    max_horizon: float = 120.0
    """Longest time window of a result [s] (explicit horizon, or the motion's extent plus
    rest margins for ``horizon: auto``); past it ``too_large``."""

    max_samples: int = 240_001
    """Most output samples of a result (horizon / sample_time + 1); past it ``too_large``."""

    # ------------------------------------------------------------------ result store
    store: str | None = DEFAULT_STORE
    """SQLite file of the result store; ``"default"`` is :func:`default_store_path`, None
    disables the store (every task is solved)."""

    store_max_bytes: int = 1024 * MiB
    """Size bound of the stored (compressed) results [bytes]; least recently used results
    are evicted past it."""

    store_busy_timeout: float = 5.0
    """How long a store operation waits for a lock held by another writer [s]; past it the
    operation is skipped and logged (the answer is still sent)."""

    memory_cache_bytes: int = 64 * MiB
    """Size bound of the in-memory cache of recently answered results (uncompressed JSON)
    [bytes]; 0 disables it."""

    compress_level: int = 1
    """zlib level (1 to 9) of stored results (1: about 0.57 of the JSON for the line task,
    in a third less time than level 6)."""

    def __post_init__(self) -> None:
        checks = [
            (self.workers >= 1, "workers must be >= 1"),
            (self.queue_depth >= 0, "queue_depth must be >= 0"),
            (self.client_queue_depth is None or self.client_queue_depth >= 1,
             "client_queue_depth must be >= 1 or None"),
            (self.queue_max_bytes >= self.max_body_bytes,
             "queue_max_bytes must be >= max_body_bytes"),
            (self.validate_max_bytes > 0, "validate_max_bytes must be > 0"),
            (self.validate_process_bytes >= 0, "validate_process_bytes must be >= 0"),
            (self.http_read_timeout > 0, "http_read_timeout must be > 0"),
            (self.http_request_deadline > 0, "http_request_deadline must be > 0"),
            (self.http_max_connections >= 1, "http_max_connections must be >= 1"),
            (self.zenoh_query_timeout > 0, "zenoh_query_timeout must be > 0"),
            (self.zenoh_handler_threads >= 1, "zenoh_handler_threads must be >= 1"),
            (self.zenoh_pending >= 1, "zenoh_pending must be >= 1"),
            (self.task_timeout > 0, "task_timeout must be > 0"),
            (self.reply_timeout > 0, "reply_timeout must be > 0"),
            (self.worker_start_timeout > 0, "worker_start_timeout must be > 0"),
            (self.max_body_bytes > 0, "max_body_bytes must be > 0"),
            (self.model_cache_size >= 1, "model_cache_size must be >= 1"),
            (self.max_horizon > 0, "max_horizon must be > 0"),
            (self.max_samples >= 2, "max_samples must be >= 2"),
            (self.store_max_bytes > 0, "store_max_bytes must be > 0"),
            (self.store_busy_timeout >= 0, "store_busy_timeout must be >= 0"),
            (self.memory_cache_bytes >= 0, "memory_cache_bytes must be >= 0"),
            (1 <= self.compress_level <= 9, "compress_level must lie in [1, 9]"),
            (self.zenoh_lease > 0, "zenoh_lease must be > 0"),
            (self.zenoh_mode in (None, "peer", "client"),
             "zenoh_mode must be peer, client or None"),
            (self.peer_lookup_timeout >= 0, "peer_lookup_timeout must be >= 0"),
            (bool(self.prefix) and not any(c in self.prefix for c in "*$?#"),
             "prefix must be a non-empty key expression without wildcards"),
            (bool(self.replica_id) and not any(c in self.replica_id for c in "/*$?#"),
             "replica_id must be one key-expression chunk"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"service configuration: {message}")
        if self.http_token is not None and not _token_ok(self.http_token):
            raise ValueError("service configuration: http_token must be non-empty visible "
                             "ASCII without spaces")
        if (self.http is not None and self.http_token is None
                and not self.http_allow_unauthenticated
                and not is_loopback_host(_http_host(self.http))):
            raise ValueError(
                f"service configuration: HTTP on {self.http}, an address reachable from other "
                "machines, needs a bearer token (http_token; flexinv serve --http-token-file "
                "or $FLEXINV_HTTP_TOKEN) or an explicit http_allow_unauthenticated "
                "(--http-insecure)")

    def zenoh_summary(self) -> str:
        """What the Zenoh session does, for the logs: its listeners, or the routers of a
        client, or ``off``."""
        if not self.zenoh:
            return "off"
        if self.zenoh_mode == "client":
            return "client of " + (",".join(self.zenoh_connect) or "the file's routers")
        return ",".join(self.zenoh_listen) or "the file's endpoints"

    def http_exposed(self) -> bool:
        """True if HTTP listens on an address other than loopback."""
        return self.http is not None and not is_loopback_host(_http_host(self.http))

    def client_queue_limit(self) -> int:
        """The tasks one client may have waiting (``client_queue_depth`` resolved)."""
        if self.client_queue_depth is not None:
            return self.client_queue_depth
        return max(1, self.queue_depth // 2)

    def store_path(self) -> Path | None:
        """The store file to use, or None when the store is disabled."""
        if self.store is None:
            return None
        return default_store_path() if self.store == DEFAULT_STORE else Path(self.store)

    def replace(self, **changes) -> ServiceConfig:
        """A copy with ``changes`` applied."""
        return dataclasses.replace(self, **changes)

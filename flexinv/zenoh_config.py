"""The one Zenoh configuration of flexinv: service, clients and the simulated rig.

Defaults are those of a test or a single host: peer mode, multicast scouting and gossip
off, nothing listened on unless asked. A configuration file (``config/*.json5``) replaces
the defaults, and explicit endpoints are applied on top of either.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Sequence

import zenoh

from flexinv.schemas.errors import FlexinvError

__all__ = ["OPEN_RETRY", "RECONNECT", "backoff", "open_session", "zenoh_config"]

#: Zenoh's back off between attempts to reach a lost endpoint [ms]: Zenoh's default grows
#: to 4 s between attempts, which a restarted service or router would cost on top of its
#: restart
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
#: pause between two attempts of :func:`open_session` to reach its endpoints [s]
OPEN_RETRY = 0.25


def backoff(seconds: float, wake: threading.Event | None = None) -> bool:
    """The one pause of flexinv's retries: ``seconds`` [s], or less once ``wake`` is set.

    A retry that fails at once (an endpoint that refuses the connection, a query no
    queryable answers) would otherwise spin. ``wake`` is the event that makes another
    attempt worth it before the pause is over (a Zenoh matching listener that saw the
    other side appear, a stop); the pause is an ``Event.wait``, so it also ends with a
    signal's exception (Ctrl-C).

    Returns
    -------
    bool
        True when ``wake`` was set (at once or during the pause).
    """
    return (wake if wake is not None else threading.Event()).wait(max(0.0, seconds))


def zenoh_config(config_file: str | None = None, *, listen: Sequence[str] | None = None,
                 connect: Sequence[str] = (), mode: str | None = None,
                 lease: float | None = 2.0, exit_on_failure: bool = False,
                 retry: dict | None = None) -> zenoh.Config:
    """A Zenoh configuration.

    Parameters
    ----------
    config_file : str, optional
        A Zenoh JSON5 configuration file; when given, its settings replace the defaults
        (mode, scouting, lease) and only ``listen``, ``connect`` and ``mode`` are applied
        on top.
    listen, connect : sequence of str, optional
        Endpoints such as ``tcp/127.0.0.1:7447``. ``listen=None`` keeps the file's
        listeners (none without a file).
    mode : str, optional
        ``peer`` (default without a file), ``client`` or ``router``; given with a file, it
        is applied on top of the file's mode. A client session connects to one router of
        ``connect`` at a time and moves to the next when it loses it; a router connects to
        every endpoint of ``connect`` (the other routers).
    lease : float or None
        Transport lease [s] (without a file): a peer silent this long is dropped, so a
        killed replica or rig is noticed within it. ``None`` keeps Zenoh's default (10 s).
    exit_on_failure : bool
        Fail to open when a ``connect`` endpoint cannot be reached, instead of retrying.
    retry : dict, optional
        Zenoh's back off between attempts to reach a lost ``connect`` endpoint
        (``period_init_ms``, ``period_max_ms``, ``period_increase_factor``).

    Raises
    ------
    FlexinvError
        ``invalid_task`` if the file cannot be read or parsed.
    """
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except (zenoh.ZError, OSError, ValueError) as exc:
            raise FlexinvError("invalid_task", f"zenoh configuration {config_file}: {exc}") \
                from exc
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode or "peer"))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("listen/endpoints", "[]")
        if lease is not None:
            conf.insert_json5("transport/link/tx/lease", str(int(lease * 1000)))
            conf.insert_json5("transport/link/tx/keep_alive", "4")
    if mode is not None and config_file is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if exit_on_failure:
            conf.insert_json5("connect/exit_on_failure", "true")
        if retry is not None:
            conf.insert_json5("connect/retry", json.dumps(retry))
    return conf


def open_session(conf: zenoh.Config, wait: float = 0.0, what: str = "the routers"
                 ) -> zenoh.Session:
    """Open a Zenoh session, trying again for up to ``wait`` seconds while it cannot reach
    an endpoint (a client-mode session needs a router at once: one started just before its
    router, or during a router's restart, would fail).

    Each attempt fails at once when no endpoint answers; the next one follows after
    ``OPEN_RETRY`` (:func:`backoff`). Zenoh's own wait (``connect/timeout_ms``) is not
    used: in client mode it keeps trying the first router of ``connect`` alone until it
    times out, so a session could not open on the second router while the first is down,
    and the call cannot be interrupted while it waits.

    Raises
    ------
    FlexinvError
        ``unavailable`` when the session still cannot be opened after ``wait`` [s].
    """
    t_end = time.monotonic() + max(0.0, wait)
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            left = t_end - time.monotonic()
            if left <= 0:
                raise FlexinvError("unavailable", f"cannot reach {what} over Zenoh within "
                                   f"{wait:g} s: {exc}") from exc
        backoff(min(OPEN_RETRY, left))

"""The image's HEALTHCHECK: a replica answers GET /healthz with status ok on
$FLEXINV_HTTP_PORT; a router accepts TCP on $FLEXINV_ZENOH_PORT (both on $FLEXINV_BIND,
loopback for 0.0.0.0). Exit 0 healthy, 1 not."""

from __future__ import annotations

import json
import os
import socket
import sys
import urllib.request


def main() -> int:
    try:
        with open("/tmp/flexinv-role", encoding="utf-8") as f:
            role = f.read().strip()
    except OSError:
        return 1
    host = os.environ.get("FLEXINV_BIND", "0.0.0.0")
    host = "127.0.0.1" if host in ("", "0.0.0.0") else host
    try:
        if role == "router":
            with socket.create_connection(
                    (host, int(os.environ["FLEXINV_ZENOH_PORT"])), timeout=4):
                return 0
        if role == "replica":
            url = f"http://{host}:{int(os.environ['FLEXINV_HTTP_PORT'])}/healthz"
            with urllib.request.urlopen(url, timeout=4) as resp:
                return 0 if json.loads(resp.read()).get("status") == "ok" else 1
    except (OSError, ValueError, KeyError):
        return 1
    return 0  # another command: nothing to check


if __name__ == "__main__":
    sys.exit(main())

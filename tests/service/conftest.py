"""Fixtures of the service tests: one real service on free loopback ports, shared by the
session, and a Zenoh client session connected to it (peer mode, no scouting)."""

from __future__ import annotations

import pytest
import zenoh
from service_helpers import TOKEN, free_port

from flexinv.service.app import Service
from flexinv.service.config import MiB, ServiceConfig
from flexinv.zenoh_config import zenoh_config

#: the limits of the shared test service (smaller than the defaults, so tests stay quick)
LIMITS = {"max_body_bytes": 2 * MiB, "max_horizon": 30.0, "max_samples": 100_001,
          "task_timeout": 60.0}


@pytest.fixture(scope="session")
def service(tmp_path_factory):
    zport = free_port()
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh_listen=(f"tcp/127.0.0.1:{zport}",),
                        workers=2, queue_depth=64, warmup=False, http_token=TOKEN,
                        store=str(tmp_path_factory.mktemp("store") / "results.sqlite3"),
                        replica_id="shared", **LIMITS)
    with Service(cfg) as svc:
        svc.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
        yield svc


@pytest.fixture(scope="session")
def zsession(service):
    conf = zenoh_config(connect=(service.zenoh_endpoint,), exit_on_failure=True)
    with zenoh.open(conf) as session:
        yield session

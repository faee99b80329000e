"""Configuration: documented defaults, validation, example Zenoh configs, the Dockerfile."""

from __future__ import annotations

import ast
import dataclasses
import re
import shlex
from pathlib import Path

import pytest
import zenoh
from service_helpers import image_command

from flexinv.service.config import MiB, ServiceConfig

ROOT = Path(__file__).resolve().parents[2]


def test_documented_defaults():
    cfg = ServiceConfig()
    assert cfg.max_body_bytes == 16 * MiB
    assert cfg.http == "127.0.0.1:8080"
    assert cfg.zenoh_listen == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh_lease == 2.0
    assert cfg.workers >= 1 and cfg.queue_depth > 0 and cfg.task_timeout > 0


def test_every_field_has_a_docstring():
    tree = ast.parse((ROOT / "service" / "config.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "ServiceConfig")
    documented = set()
    body = cls.body
    for prev, node in zip(body, body[1:], strict=False):
        if (isinstance(prev, ast.AnnAssign) and isinstance(node, ast.Expr)
                and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)):
            documented.add(prev.target.id)
    fields = {f.name for f in dataclasses.fields(ServiceConfig)}
    assert fields == documented


@pytest.mark.parametrize("change", [{"workers": 0}, {"queue_depth": -1}, {"task_timeout": 0},
                                    {"max_body_bytes": 0}, {"compress_level": 10},
                                    {"replica_id": "a/b"}, {"prefix": "x/*"}])
def test_invalid_values_are_refused(change):
    with pytest.raises(ValueError, match="service configuration"):
        ServiceConfig(**change)


@pytest.mark.parametrize("path", sorted((ROOT / "config").glob("*.json5")),
                         ids=lambda p: p.name)
def test_example_zenoh_configs_parse(path):
    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("mode") in ('"peer"', '"client"', '"router"')


def test_dockerfile_sources_exist_and_install_is_the_runtime_lock():
    """A runtime-only image: the runtime lock, the package not editable and without its
    dev extras, a pinned pip, the HEALTHCHECK's port from the ENV, both roles."""
    text = (ROOT / "Dockerfile").read_text()
    joined = re.sub(r"\\\n", " ", text)
    lines = [line.strip() for line in joined.splitlines() if line.strip()
             and not line.strip().startswith("#")]
    assert lines[0].startswith("FROM python:3.11-slim")
    copies = [shlex.split(line)[1:-1] for line in lines
              if line.startswith("COPY ") and "--from=" not in line]
    for sources in copies:
        for src in sources:
            assert (ROOT / src).exists(), f"COPY source {src} is missing"
    copied = {s.rstrip("/") for sources in copies for s in sources}
    assert {"pyproject.toml", "requirements-runtime.txt", "schemas", "solvers", "service",
            "client", "docker"} <= copied
    assert "requirements-lock.txt" not in copied  # the dev lock stays out
    docker_installs = [cmd.split("-m pip install", 1)[1].split()
                       for line in lines if line.startswith("RUN")
                       for cmd in line.split("&&") if "-m pip install" in cmd]
    assert [a for a in docker_installs if any(x.startswith("pip==") for x in a)], \
        "pip is not pinned"
    assert ["--quiet", "-r", "/src/requirements-runtime.txt"] in docker_installs
    assert ["--quiet", "--no-deps", "/src"] in docker_installs  # not editable, no extras
    assert not any("-e" in a or "--upgrade" in a for a in docker_installs)
    assert any(line.startswith("USER ") and "root" not in line for line in lines)
    assert "EXPOSE 7447 8080" in lines
    health = next(line for line in lines if line.startswith("HEALTHCHECK"))
    assert "healthcheck.py" in health and "8080" not in health
    assert "FLEXINV_HTTP_PORT" in (ROOT / "docker" / "healthcheck.py").read_text()
    assert "/healthz" in (ROOT / "docker" / "healthcheck.py").read_text()
    assert any(line.startswith("ENTRYPOINT") and "entrypoint.sh" in line for line in lines)
    assert image_command("replica")[0] == "serve"
    assert image_command("router")[0] == "router"
    ignored = [line for line in (ROOT / ".dockerignore").read_text().splitlines()
               if line and not line.startswith("#")]
    assert ignored[0] == "*" and "!.venv" not in ignored  # nothing sent unless listed


def test_serve_store_busy_timeout_option():
    from flexinv.client.cli import build_parser
    from flexinv.client.commands.serve import config_from_args

    def cfg(*argv: str) -> ServiceConfig:
        return config_from_args(build_parser().parse_args(["serve", *argv]))

    assert cfg().store_busy_timeout == ServiceConfig().store_busy_timeout == 5.0
    assert cfg("--store-busy-timeout", "0.25").store_busy_timeout == 0.25
    with pytest.raises(ValueError, match="store_busy_timeout"):
        cfg("--store-busy-timeout", "-1")

"""The image's runtime lock: the dependencies of flexinv and theirs, at the dev lock's
versions, and none of the test, lint, fuzz or plot tools."""

from __future__ import annotations

import re
from importlib.metadata import distribution
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
#: installed with every virtual environment (pip's own build tools), so not pinned
BOOTSTRAP = {"setuptools", "pip", "wheel"}


def _pins(name: str) -> dict[str, str]:
    out = {}
    for line in (ROOT / name).read_text(encoding="utf-8").splitlines():
        line = line.split("#")[0].strip()
        if line:
            req = Requirement(line)
            (version,) = [s.version for s in req.specifier if s.operator == "=="]
            out[_norm(req.name)] = version
    return out


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _runtime_closure() -> set[str]:
    """Every distribution flexinv needs to run (its dependencies, transitively, extras
    and non-matching markers left out), from the installed metadata."""
    seen: set[str] = set()
    todo = ["flexinv"]
    while todo:
        for text in distribution(todo.pop()).requires or []:
            req = Requirement(text)
            if req.marker is not None and not req.marker.evaluate({"extra": ""}):
                continue
            name = _norm(req.name)
            if name not in seen:
                seen.add(name)
                todo.append(name)
    return seen - BOOTSTRAP


def test_the_runtime_lock_is_the_runtime_closure_at_the_dev_versions():
    runtime, dev = _pins("requirements-runtime.txt"), _pins("requirements-lock.txt")
    assert set(runtime) == _runtime_closure()
    assert {n: dev.get(n) for n in runtime} == runtime
    for tool in ("pytest", "hypothesis", "atheris", "ruff", "matplotlib"):
        assert tool in dev and tool not in runtime

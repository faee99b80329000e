"""Fixtures of the feedback tests: the reference line solved once per session."""

from __future__ import annotations

import functools
import json
from importlib import resources

import pytest

from flexinv.solvers.tasks import solve_task


@functools.lru_cache(maxsize=8)
def solved(method: str = "exact", w: float | None = None):
    doc = json.loads(resources.files("flexinv.client.examples").joinpath("line_exact.json")
                     .read_text(encoding="utf-8"))
    doc["method"] = method
    if w is not None:
        doc["w"] = w
    return solve_task(doc)


@pytest.fixture(scope="session")
def exact():
    return solved("exact")


@pytest.fixture(scope="session")
def redefined_075():
    return solved("redefined", 0.75)

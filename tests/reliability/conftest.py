"""Fixtures of the reliability suite: the scale of a run and the figures it records.

Every test here is marked ``reliability`` and bounded in time. It runs in CI at the
``ci`` scale; ``benchmarks/reliability.py`` runs the same tests at the ``full`` scale
(``FLEXINV_RELIABILITY_SCALE=full``) and turns the figures they record into RELIABILITY.md.

A test records a figure with ``figures.record(section, name, value, unit=..., target=...)``.
The figures of a run are appended as JSON lines to ``$FLEXINV_FIGURES`` when that variable
names a file; without it they are only kept in memory (and the assertions still hold).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import pytest

#: "ci" (default: quick, still asserting every target) or "full" (the figures of RELIABILITY.md)
SCALE = os.environ.get("FLEXINV_RELIABILITY_SCALE", "ci")
if SCALE not in ("ci", "full"):
    raise ValueError(f"FLEXINV_RELIABILITY_SCALE={SCALE!r}: expected 'ci' or 'full'")


def pytest_collection_modifyitems(items):
    here = os.path.dirname(__file__)
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.reliability)


@dataclass
class Figures:
    """The figures of one test: (section, name) -> value, with unit and target."""

    test: str
    path: str | None
    rows: list[dict[str, Any]] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def record(self, section: str, name: str, value: Any, unit: str = "",
               target: str = "") -> None:
        """Record one figure.

        Parameters
        ----------
        section : str
            The RELIABILITY.md section: "Load", "Faults", "Hostile input", "Access control",
            "Rig client safety", "Rig link".
        name : str
            What was measured, in words ("p99 latency, stored tasks over Zenoh").
        value : number, str or bool
            The measured value (numbers are written with 4 significant digits).
        unit : str
            Its unit ("ms", "%", "cases").
        target : str
            The target it is held against, in words ("0", "< 20 %"), if any.
        """
        if isinstance(value, float) and not math.isfinite(value):
            value = str(value)
        row = {"test": self.test, "section": section, "name": name, "value": value,
               "unit": unit, "target": target, "scale": SCALE,
               "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        with self._lock:
            self.rows.append(row)
            if self.path:
                with open(self.path, "a", encoding="utf-8") as fh:
                    fh.write(json.dumps(row) + "\n")


@pytest.fixture
def figures(request) -> Figures:
    return Figures(test=request.node.nodeid, path=os.environ.get("FLEXINV_FIGURES"))


@pytest.fixture(scope="session")
def scale() -> str:
    return SCALE

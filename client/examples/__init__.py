"""Example task documents shipped with flexinv (``flexinv solve`` accepts their paths), and
the model document template ``my_robot.json`` (``flexinv models template``)."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any


def example_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir()
                  if p.name.endswith(".json") and p.name != "my_robot.json")


def example_task(name: str) -> dict[str, Any]:
    """The example task ``name`` (e.g. ``line_exact``), parsed."""
    return json.loads(resources.files(__name__).joinpath(f"{name}.json").read_text("utf-8"))


def example_path(name: str) -> Path:
    return Path(str(resources.files(__name__).joinpath(f"{name}.json")))

"""Helpers of the plant tests: solved line tasks on a short horizon, built once."""

from __future__ import annotations

import functools

from flexinv.client.experiments import line_task
from flexinv.solvers.tasks import solve_task

SHORT = (0.85, 1.65)


@functools.lru_cache(maxsize=8)
def solved(method: str, horizon: tuple[float, float] | None = SHORT):
    return solve_task(line_task(method, horizon))

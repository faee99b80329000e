"""Helpers of the plant tests: solved line tasks on a short horizon, built once."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from flexinv.client.experiments import line_task
from flexinv.solvers.tasks import solve_task

SHORT = (0.85, 1.65)
TS = 5e-4
#: the arrays of a result sampled on its time axis
SAMPLED = ("q", "qd", "qdd", "u", "lam", "r", "r_desired", "voltage")


@functools.lru_cache(maxsize=8)
def solved(method: str, horizon: tuple[float, float] | None = SHORT):
    return solve_task(line_task(method, horizon))


def padded(res, seconds: float):
    """The result followed by ``seconds`` at rest at its end pose (a longer stream)."""
    n = int(round(seconds / TS))
    pad = {name: np.vstack([getattr(res, name), np.repeat(getattr(res, name)[-1:], n, 0)])
           for name in SAMPLED}
    for name in ("qd", "qdd", "u", "voltage"):
        pad[name][res.t.size:] = 0.0
    return dataclasses.replace(res, t=res.t[0] + TS * np.arange(res.t.size + n), **pad)


def from_sample(res, k: int, end: int | None = None):
    """``res`` from its sample ``k`` on (to ``end``), its time axis from 0."""
    return dataclasses.replace(res, t=res.t[k:end] - res.t[k],
                               **{name: getattr(res, name)[k:end] for name in SAMPLED})


@functools.lru_cache(maxsize=4)
def replacement_pair(method: str, w: float | None = None):
    """A running result and a continuation that may replace it mid-motion: the running
    one is the reference line on the short horizon, then 1 s at rest; the continuation
    (a solved task) is the same line, 0.1 s at rest, back to (0.1, -0.45), 0.1 s at rest
    and again to (0.2, -0.35), where the running one ends (so that both have the same
    LQR gain schedule, designed along the straight path between a result's ends). The
    continuation's samples equal the running one's up to the preactuation of its second
    line (t = 1.39 s for ``exact``), so its samples from a time before that on are a
    result that starts in the running one's state there. Returns (running, model,
    continuation)."""
    task = line_task(method, SHORT)
    if w is not None:
        task["w"] = w
    first = solve_task(task)
    # the redefined inversion is causal: its zero dynamics ring on after the motion, near
    # rest again 0.85 s after it (within the rig's 0.01 m/s)
    task = line_task(method, (SHORT[0], SHORT[1] + (1.0 if method == "exact" else 1.5)))
    if w is not None:
        task["w"] = w
    task["trajectory"] = {"kind": "sequence", "start": [0.0, -0.55], "t_start": 1.0,
                          "segments": [
                              {"kind": "line", "end": [0.2, -0.35], "duration": 0.5},
                              {"kind": "rest", "duration": 0.1},
                              {"kind": "line", "end": [0.1, -0.45], "duration": 0.3},
                              {"kind": "rest", "duration": 0.1},
                              {"kind": "line", "end": [0.2, -0.35], "duration": 0.3}]}
    onward = solve_task(task)
    return _same_until_they_part(padded(first.result, 1.0), onward.result), first.model, onward


def _same_until_they_part(running, onward, tol: float = 1e-12):
    """``running`` with the samples of ``onward`` where the two agree to ``tol``.

    The exact route samples a rest phase outside its active window from the rest pose's
    linearization and inside it (here: the continuation's preactuation window) from the
    collocation polynomials; the two agree to about 1e-15, not bit for bit. The replacement
    tests compare runs bit for bit, so the running result takes the continuation's last bits
    where they agree, and what they test is the splice alone."""
    n = min(running.t.size, onward.t.size)
    diff = np.zeros(n)
    for name in SAMPLED:
        d = np.abs(getattr(running, name)[:n] - getattr(onward, name)[:n])
        diff = np.maximum(diff, d.reshape(n, -1).max(axis=1))
    k = int(np.argmax(diff > tol)) if np.any(diff > tol) else n
    return dataclasses.replace(running, **{
        name: np.vstack([getattr(onward, name)[:k], getattr(running, name)[k:]])
        for name in SAMPLED})

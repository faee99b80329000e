"""Method ``rigid`` (Table 1, first row): inversion of the equivalent rigid model.

Inverse kinematics of the rigid model (zero deformation) by root finding with continuation
along the samples, velocities by Eq. 7, inputs and multipliers by Eq. 24 with v = r_d''.
The result is returned in the task model's chain coordinates, with zero deformation.
"""

from __future__ import annotations

import functools
import time

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import evaluate_map
from flexinv.solvers.inverse_model import CONSTRAINT_TOL, continuation_poses, inverse_model
from flexinv.solvers.model import Model
from flexinv.solvers.options import InversionTask, RigidOptions
from flexinv.solvers.post_processing import make_result, post_process
from flexinv.solvers.result import InversionResult
from flexinv.solvers.sample_grid import sample, time_grid


@functools.lru_cache(maxsize=16)
def rigid_model(model: Model) -> Model:
    """The equivalent rigid model of ``model`` (cached)."""
    return model.rigid()


def _first_bad(t: np.ndarray, bad: np.ndarray) -> float:
    return float(t[int(np.argmax(bad))])


def solve_rigid(model: Model, task: InversionTask, options: RigidOptions | None = None
                ) -> InversionResult:
    """Inverse kinematics and inverse dynamics of the equivalent rigid model (Table 1, rigid).

    Returns the state in the task model's chain coordinates with zero deformation.
    """
    t_wall = time.perf_counter()
    rigid = rigid_model(model)
    inv = inverse_model(rigid, 0.0)
    t = time_grid(task)
    s = sample(task, t)
    n = t.shape[0]
    q0 = inv.pose(s.rd[0])
    qr = continuation_poses(inv, q0, s.rd)
    res = np.abs(evaluate_map(inv.fast("residual"), n, qr.T, s.rd.T)[0]).max(axis=0)
    bad = ~np.isfinite(res) | (res > CONSTRAINT_TOL)
    if bad.any():
        tb = _first_bad(t, bad)
        raise FlexinvError("outside_workspace", f"inverse kinematics has no solution at t = "
                           f"{tb:.4f} s, r_d = {s.rd[int(np.argmax(bad))].tolist()}",
                           "/trajectory", {"time": tb})
    sig = post_process(model, inv, s, qr, np.zeros((n, 0)), "minimal")
    keep = [k for k in range(model.n_q) if k not in model.elastic]

    def embed(x: np.ndarray) -> np.ndarray:
        out = np.zeros((n, model.n_q))
        out[:, keep] = x
        return out

    diag = {"wall_time": time.perf_counter() - t_wall}
    return make_result("rigid", model, s, embed(qr), embed(sig["qd"]), embed(sig["qdd"]), sig,
                       diag)

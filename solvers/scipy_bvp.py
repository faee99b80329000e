"""The peer of the stable inversion: the same minimal-form BVP solved by scipy ``solve_bvp``.

The paper solved this BVP with MATLAB's bvp5c; scipy's ``solve_bvp`` (4th-order Lobatto
IIIA collocation with residual control) is the open equivalent. The right-hand side
x_i' = f_i^iv(x_i, t) restores q_d by Newton's method at every mesh point (continuation
along the mesh) and evaluates Eq. 22 by a CasADi function mapped over the mesh; the
Jacobian is by finite differences (no ``fun_jac``). Used by the tests as
an independent second method and by the benchmark as the peer
(``"options": {"backend": "scipy_bvp"}``).
"""

from __future__ import annotations

import functools
import time

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import evaluate
from flexinv.solvers.inverse_model import (
    CONSTRAINT_TOL,
    InverseModel,
    assemble_coordinates,
    continuation_poses,
)
from flexinv.solvers.model import Model
from flexinv.solvers.newton import NewtonReport
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.post_processing import make_result, post_process
from flexinv.solvers.result import InversionResult
from flexinv.solvers.sample_grid import sample
from flexinv.solvers.stable_inversion import (
    boundary_value_problem,
    failed_result,
    restore_samples,
)

#: solve_bvp's tolerance when the task leaves ``tol`` at the collocation default
PEER_TOL = 1e-8
#: initial mesh spacing [s]
INITIAL_SPACING = 2e-3
#: solve_bvp's node limit (its default of 1000 stops early at tol 1e-8)
MAX_NODES = 200000


@functools.lru_cache(maxsize=16)
def _rhs_function(inv: InverseModel) -> ca.Function:
    """(x_i, q_d, r_d', r_d'') -> x_i' at one point (Eq. 22 via Eq. 9)."""
    ni = inv.n_i
    x = ca.SX.sym("x", 2 * ni)
    z = ca.SX.sym("z", len(inv.partition.dependent))
    rd1, rd2 = ca.SX.sym("rd1", inv.model.n_r), ca.SX.sym("rd2", inv.model.n_r)
    q = assemble_coordinates(inv.partition, x[:ni], z)
    qd = inv.velocity(q, x[ni:], rd1)
    acc = inv.accel_minimal(q, qd, rd2)[list(inv.partition.independent)]
    return ca.Function("bvp_rhs", [x, z, rd1, rd2], [ca.vertcat(x[ni:], acc)])


@functools.lru_cache(maxsize=256)
def _mapped(fn: ca.Function, n: int) -> ca.Function:
    return fn.map(n)


def solve_stable_inversion_scipy(model: Model, task: InversionTask,
                                 options: ExactOptions | None = None) -> InversionResult:
    """Stable inversion of the exact end-effector by ``scipy.integrate.solve_bvp``.

    Reads ``tol`` (None: :data:`PEER_TOL`) and ``tail_tol`` of ``options``.
    """
    options = options or ExactOptions()
    t_wall = time.perf_counter()
    bvp = boundary_value_problem(model, task, options)
    inv, zds, pre, post, t = bvp.inv, bvp.zds, bvp.pre, bvp.post, bvp.t
    traj = task.trajectory
    Ts, x0, Tu, xF = bvp.boundary
    ni = inv.n_i
    rhs = _rhs_function(inv)
    q_start = zds[0].q_eq
    counter = {"calls": 0, "points": 0}

    def fun(tt: np.ndarray, y: np.ndarray) -> np.ndarray:
        counter["calls"] += 1
        counter["points"] += tt.size
        d = traj.evaluate(tt, order=2)
        p = np.hstack([y[:ni].T, d[0]])
        z = continuation_poses(inv, q_start, p)
        return evaluate(_mapped(rhs, tt.size), y, z.T, d[1].T, d[2].T)[0]

    def bc(ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
        return np.concatenate([Ts @ (ya - x0), Tu @ (yb - xF)])

    tol = PEER_TOL if options.tol is None else options.tol
    mesh = np.linspace(t[0], t[-1], int(np.ceil((t[-1] - t[0]) / INITIAL_SPACING)) + 1)
    y0 = np.zeros((2 * ni, mesh.size))
    # imported here: importing it at the top costs every worker's start
    from scipy.integrate import solve_bvp

    sol = solve_bvp(fun, bc, mesh, y0, tol=tol, max_nodes=MAX_NODES)
    diag = {
        "w": 1.0, "backend": "scipy_bvp", "tol": tol, "status_scipy": int(sol.status),
        "message_scipy": sol.message, "iterations": int(sol.niter),
        "nodes": int(sol.x.size), "rhs_calls": counter["calls"],
        "rhs_points": counter["points"], "max_rms_residual": float(np.max(sol.rms_residuals)),
        "zero_dynamics": {"start": zds[0].to_document(), "end": zds[1].to_document()},
        "preactuation_window": pre, "postactuation_window": post,
        "horizon": [float(t[0]), float(t[-1])],
    }
    s = sample(task, t)
    if not sol.success:
        diag["wall_time"] = time.perf_counter() - t_wall
        rep = NewtonReport(False, int(sol.niter), float(np.max(sol.rms_residuals)), [],
                           f"solve_bvp: {sol.message}")
        return failed_result(model, s, rep, diag)
    xi = sol.sol(t).T
    zg = continuation_poses(inv, q_start, np.hstack([xi[:, :ni], s.rd]))
    q = restore_samples(model, inv, s, xi, zg)
    sig = post_process(model, inv, s, q, xi[:, ni:], "minimal")
    if (sig["residual"] > CONSTRAINT_TOL).any():
        raise FlexinvError("outside_workspace", "no pose satisfies the servo constraints",
                           "/trajectory")
    diag["wall_time"] = time.perf_counter() - t_wall
    return make_result("exact", model, s, q, sig["qd"], sig["qdd"], sig, diag,
                       message=f"solve_bvp converged in {sol.niter} iterations on "
                               f"{sol.x.size} nodes")

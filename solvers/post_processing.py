"""From the states at the samples to a result: Eq. 24, the checks and the limit margins.

:func:`post_process` evaluates velocities, accelerations, the inputs and multipliers of the
extended decoupling matrix (Eq. 24) and the checks (cond(Delta), constraint residual, the
exact end-effector) at every sample; :func:`make_result` assembles the
:class:`~flexinv.solvers.result.InversionResult` with its diagnostics, the drives' voltage
demand and every limit's margin (``solvers/limits.py``).
"""

from __future__ import annotations

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import evaluate_map
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.limits import drive_voltage, limit_margins
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult
from flexinv.solvers.sample_grid import SampledTrajectory

#: cond(Delta) (1-norm) above which a sample counts as near a singularity (Sect. 3.2.4).
#: On the reference rig it stays far below inside the joint-angle window of the limits
#: (which is what keeps Delta well conditioned) and grows quickly towards a1 = 90 deg.
NEAR_SINGULAR_COND = 1e4


def post_process(model: Model, inv: InverseModel, s: SampledTrajectory, q: np.ndarray,
                 qd_or_qdi: np.ndarray, formulation: str, rows: np.ndarray | None = None
                 ) -> dict:
    """Velocities (minimal form), accelerations, Eq. 24 and checks at every sample.

    Parameters
    ----------
    model : Model
        The task's model.
    inv : InverseModel
        The inverse model whose output was tracked (its model may be the rigid one).
    s : SampledTrajectory
    q : ndarray, shape (N, f_inv)
        Positions in the coordinates of ``inv.model``, on the constraint manifold.
    qd_or_qdi : ndarray, shape (N, f_inv) or (N, f_i)
        Chain velocities (``chain``: Eq. 21) or independent velocities (``minimal``:
        Eqs. 9, 22).
    rows : ndarray, optional
        The post-processing rows of the first samples, already computed (by the
        integrator's step, or of all samples by ``InverseModel.restored_post``); the rest
        are computed here.

    Returns
    -------
    dict with qd, qdd, u, lam (arrays (N, .)), cond (N,), residual (N,), r (N, f_o).

    Raises
    ------
    FlexinvError
        ``near_singularity`` naming the first time where cond(Delta) exceeds
        :data:`NEAR_SINGULAR_COND`.
    """
    n = q.shape[0]
    nq, nc, nu, nr = inv.model.n_q, inv.model.n_c, inv.model.n_u, inv.model.n_r
    name = "post_chain" if formulation == "chain" else "post_minimal"
    k0 = 0 if rows is None else rows.shape[0]
    if k0 == n:
        out = rows
    else:
        rest = evaluate_map(inv.fast(name), n - k0, q[k0:].T, qd_or_qdi[k0:].T,
                            s.rd[k0:].T, s.rd1[k0:].T, s.rd2[k0:].T)[0].T
        out = rest if rows is None else np.vstack([rows, rest])
    k = 0
    sig: dict[str, np.ndarray] = {}
    if formulation == "chain":
        sig["qd"] = qd_or_qdi
    else:
        sig["qd"], k = out[:, :nq], nq
    for key, width in (("qdd", nq), ("lam", nc), ("u", nu), ("cond", 1), ("residual", 1),
                       ("r", nr)):
        sig[key] = out[:, k:k + width]
        k += width
    sig["cond"] = sig["cond"][:, 0]
    sig["residual"] = sig["residual"][:, 0]
    cond = sig["cond"]
    bad = ~np.isfinite(cond) | (cond > NEAR_SINGULAR_COND)
    if bad.any():
        kb = int(np.argmax(bad))
        raise FlexinvError("near_singularity",
                           f"extended decoupling matrix Delta is near singular at t = "
                           f"{s.t[kb]:.4f} s (cond {cond[kb]:.3g}), q = "
                           f"{np.round(q[kb], 6).tolist()}",
                           "/trajectory", {"time": float(s.t[kb]), "cond": float(cond[kb])})
    return sig


#: largest position step per sample beyond the trapezoid of its velocities [m] that a rig
#: accepts: the simulated rig's setpoint check (``POSITION_JUMP_TOL`` of
#: ``flexinv.plant_sim.drives``, which a test keeps equal)
RIG_POSITION_STEP_TOL = 1e-4


def trapezoid_residual(t: np.ndarray, x: np.ndarray, xd: np.ndarray) -> np.ndarray:
    """|x[k+1] - x[k] - (xd[k] + xd[k+1]) dt / 2| per step, the largest over the columns,
    shape (N - 1,): how far each step is from the trapezoid of its derivative (exact for a
    piecewise linear derivative, dt^3-small for a smooth one)."""
    dt = np.diff(t)
    return np.abs(np.diff(x, axis=0) - 0.5 * (xd[1:] + xd[:-1]) * dt[:, None]).max(axis=1)


def coarse_sampling(result: InversionResult, model: Model) -> str | None:
    """Why the result's samples are too coarse for a rig's continuity check
    (:data:`RIG_POSITION_STEP_TOL`), or None."""
    act = model.actuated
    if result.t.size < 2 or not np.all(np.isfinite(result.q[:, act])):
        return None
    res = trapezoid_residual(result.t, result.q[:, act], result.qd[:, act])
    k = int(np.argmax(res))
    if res[k] <= RIG_POSITION_STEP_TOL:
        return None
    dt = float(result.t[1] - result.t[0])
    return (f"sample_time {dt:g} s is too coarse for this motion: at t = {result.t[k]:.4f} s "
            f"an actuator moves {res[k]:.3g} m more in one sample than its velocities "
            f"explain, beyond the {RIG_POSITION_STEP_TOL:g} m a rig accepts; a rig refuses "
            f"this result as a position jump (the reference rig streams at 0.0005 s)")
def make_result(method: str, model: Model, s: SampledTrajectory, q: np.ndarray,
                qd: np.ndarray, qdd: np.ndarray, sig: dict, diagnostics: dict,
                success: bool = True, status: int = 0, message: str = "converged"
                ) -> InversionResult:
    """The result of ``method`` on the samples ``s`` with the common diagnostics.

    ``sig`` is :func:`post_process`'s dict; ``diagnostics`` are the method's own, added
    after the common ones (``cond_delta_max``, ``constraint_residual_max``,
    ``tracking_error_exact_max``, ``limit_margins`` of ``solvers/limits.py``,
    ``n_samples``); the result carries the drives' voltage demand.
    """
    n = q.shape[0]
    # the signals are column blocks of one (N, k) array of all the outputs: contiguous
    # copies make the per-sample arithmetic of the limits and of the result's users run
    # over contiguous memory (the same values)
    qd, u, r = (np.ascontiguousarray(x) for x in (qd, sig["u"], sig["r"]))
    voltage = drive_voltage(model, s.t, qd, u)
    margins = limit_margins(model, s.t, q, qd, u, voltage)
    diagnostics = {
        "method": method,
        "cond_delta_max": float(sig["cond"].max()),
        "constraint_residual_max": float(sig["residual"].max(initial=0.0)),
        "tracking_error_exact_max": float(np.abs(r - s.rd).max(initial=0.0)),
        "limit_margins": margins,
        "n_samples": int(n),
        **diagnostics,
    }
    lam_names = [f"lambda{k + 1}" for k in range(model.n_c)]
    return InversionResult(
        success=success, status=status, message=message, method=method, t=s.t, q=q, qd=qd,
        qdd=qdd, u=u, lam=sig["lam"], r=r, r_desired=s.rd,
        names={"q": model.q_names, "u": model.u_names, "r": model.r_names,
               "actuated": [model.q_names[k] for k in model.actuated], "lambda": lam_names},
        diagnostics=diagnostics, voltage=voltage)

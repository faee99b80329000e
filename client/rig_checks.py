"""The rig client's checks before any setpoint is sent.

:func:`check_result`: the result's shape and names against the model, finite values, the
rig's sample time, rest at the first and the last sample, every limit of the model
(``flexinv.solvers.limits``: current, voltage, velocity, stroke, slider gap, joint windows,
and the safe hold stopping inside the stroke: the solvers' own definitions), its continuity
(position and velocity steps); :func:`check_start_pose`: the rig's pose against the
trajectory's start; :func:`voltage_margin`: the supply the result needs on a rig whose
electrics may differ from the model's. Each refusal is a clear ``invalid_task`` /
``limit_exceeded`` error, never a jump. The rig itself checks every setpoint again
(``flexinv.plant_sim.sequencer.check_setpoint``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flexinv.plant_sim.drives import POSITION_JUMP_TOL, VELOCITY_JUMP_TOL
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import limits
from flexinv.solvers.model import Model
from flexinv.solvers.post_processing import trapezoid_residual
from flexinv.solvers.result import InversionResult

__all__ = ["POSE_TOLERANCE", "POSITION_JUMP_TOL", "REST_VELOCITY_TOL", "VELOCITY_JUMP_TOL",
           "check_result", "check_start_pose", "hold_stop_positions", "voltage_margin"]

#: actuator speed [m/s] at the first and the last sample: the rig is at rest before the
#: stream and holds the last setpoint after it, so the result must start and end at rest
REST_VELOCITY_TOL = 1e-2
#: default tolerance of the rig's pose against the start [m]: the first setpoint must not
#: be a jump either
POSE_TOLERANCE = POSITION_JUMP_TOL


def _shapes(result: InversionResult, model: Model) -> None:
    arrays = {name: np.asarray(getattr(result, name)) for name in ("t", "q", "qd", "qdd", "u")}
    t = arrays["t"]
    if t.ndim != 1 or t.size < 2:
        raise FlexinvError("invalid_task", f"the result's time grid has shape {t.shape}: "
                           f"expected (N,) with N >= 2")
    want = {"q": model.n_q, "qd": model.n_q, "qdd": model.n_q, "u": model.n_u}
    for name, width in want.items():
        a = arrays[name]
        if a.shape != (t.size, width):
            raise FlexinvError("invalid_task", f"the result's {name} has shape {a.shape}, "
                               f"model {model.name} needs ({t.size}, {width}): the result "
                               f"does not fit the model")
    for name, a in arrays.items():
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise FlexinvError("invalid_task", f"the result's {name} has non-finite values")
    names = result.names or {}
    for key, expected in (("q", model.q_names), ("u", model.u_names)):
        got = names.get(key)
        if got is not None and list(got) != list(expected):
            raise FlexinvError("invalid_task", f"the result's {key} are {list(got)}, model "
                               f"{model.name} has {list(expected)}: the result does not fit "
                               f"the model")


def hold_stop_positions(model: Model, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Where the rig's safe hold would stop if the stream were lost at each sample
    (:func:`flexinv.solvers.limits.hold_stop_positions`; ``model`` names the rig).

    Parameters
    ----------
    model : Model
    s, v : ndarray, shape (N, f_a)
        Actuator positions [m] and velocities [m/s].

    Returns
    -------
    ndarray, shape (N, f_a)
        The stop positions [m].
    """
    return limits.hold_stop_positions(s, v)


def check_result(result: InversionResult, model: Model, sample_time: float = 5e-4,
                 start_at_rest: bool = True) -> None:
    """Refuse a result the rig must not run (before any setpoint is sent).

    ``start_at_rest`` False skips the rest check of the first sample: a replacement of a
    running result (``client/rig_replace.py``) starts in the running one's state instead,
    which is checked there.

    Refused, in this order: a result that did not converge, a shape or signal names that
    do not fit ``model``, non-finite
    values, a time grid off the rig's ``sample_time`` [s], actuators not at rest at the
    first or the last sample (``REST_VELOCITY_TOL``), every limit of the model
    (:func:`flexinv.solvers.limits.check_limits`: current, voltage, velocity, stroke, slider
    gap, joint windows, the safe hold's stop: ``limit_exceeded`` naming the limit, the
    drive, the time and the excess), and discontinuities: position steps not explained by
    the velocities (``POSITION_JUMP_TOL``) or velocity steps not explained by the accelerations
    (``VELOCITY_JUMP_TOL``). Every refusal is a FlexinvError (``invalid_task`` unless
    noted).
    """
    act = model.actuated
    if not result.success:
        raise FlexinvError("invalid_task", f"the result did not converge (status "
                           f"{result.status}: {result.message}); the rig runs converged "
                           f"results only")
    _shapes(result, model)
    dt = np.diff(result.t)
    if not sample_time > 0 or np.abs(dt - sample_time).max() > 1e-9:
        raise FlexinvError("invalid_task", f"the result is not sampled at the rig's sample "
                           f"time {sample_time} s (steps {dt.min():.6g} .. {dt.max():.6g} s)")
    s, v, a = result.q[:, act], result.qd[:, act], result.qdd[:, act]
    for where, k in (("first", 0), ("last", -1))[0 if start_at_rest else 1:]:
        if np.abs(v[k]).max() > REST_VELOCITY_TOL:
            raise FlexinvError(
                "invalid_task", f"the actuators are not at rest at the {where} sample "
                f"(velocities {np.round(v[k], 6).tolist()} m/s, t = {result.t[k]:.4f} s): "
                f"the rig is at rest before the stream and holds after it; a result must "
                f"start and end at rest (within {REST_VELOCITY_TOL} m/s)")
    margins = limits.limit_margins(model, result.t, result.q, result.qd, result.u)
    limits.check_limits(model, margins, result.method, "the result")
    # a step must agree with the trapezoid of the derivatives (exact for a piecewise
    # linear derivative, dt^3-small for a smooth one)
    for what, x, xd, tol, unit in (("position", s, v, POSITION_JUMP_TOL, "m"),
                                   ("velocity", v, a, VELOCITY_JUMP_TOL, "m/s")):
        res = trapezoid_residual(result.t, x, xd)
        k = int(np.argmax(res))
        if res[k] > tol:
            raise FlexinvError(
                "invalid_task", f"the actuator {what} jumps by {res[k]:.4g} {unit} at "
                f"t = {result.t[k]:.4f} s (inconsistent with its derivative; tolerance "
                f"{tol} {unit} per sample)", "",
                {"jump": float(res[k]), "signal": what, "time": float(result.t[k])})


def check_start_pose(result: InversionResult, model: Model, encoders: np.ndarray,
                     tolerance: float = POSE_TOLERANCE) -> None:
    """The rig's actuators must be within ``tolerance`` [m] of the trajectory's start."""
    s0 = result.q[0, model.actuated]
    enc = np.asarray(encoders, dtype=float).ravel()
    if enc.size != s0.size or not np.all(np.isfinite(enc)) or np.abs(enc - s0).max() > tolerance:
        raise FlexinvError(
            "invalid_task", f"the rig's actuators are at {np.round(enc, 6).tolist()} m, "
            f"the trajectory starts at {np.round(s0, 6).tolist()} m (tolerance {tolerance} "
            f"m): move the rig to the start first (no approach move is made)")


def voltage_margin(result: InversionResult, model: Model, effects: dict[str, Any]) -> dict:
    """Peak motor voltage the result needs, R i + L di/dt + kF s' (friction not included;
    :func:`flexinv.solvers.limits.drive_voltage`), against the rig's supply; negative
    ``margin`` [V] means the drives will saturate. ``effects`` (the rig's status) may
    override the model's R, L and supply ``v_max``."""
    # an effect that is None (or absent) is the model's own value, as in PlantEffects.for_model
    R, L = (None if effects.get(k) is None else float(effects[k]) for k in ("R", "L"))
    vmax = effects.get("v_max")
    vmax = float(model.limits.get("voltage", np.inf)) if vmax is None else float(vmax)
    v = limits.drive_voltage(model, result.t, result.qd, result.u, R=R, L=L)
    peak = np.abs(v).max(axis=0)
    over = (np.abs(v) > vmax).sum(axis=0) * float(result.t[1] - result.t[0])
    return {"peak_V": peak.tolist(), "v_max": vmax, "margin": float(vmax - peak.max()),
            "time_over_s": over.tolist()}

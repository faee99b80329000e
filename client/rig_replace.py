"""Replacing the result a rig runs, from a sample on (``flexinv rig replace``).

A noncausal feedforward (stable inversion, the paper's Sect. 3.2: the boundary value
problem) starts moving the actuators before the end effector moves: its preactuation
brings the internal dynamics into the state the motion needs. A result that takes over
from a running one mid-stream therefore cannot be any result: it must start in the state
the running one is in at that time, or the actuators jump and the link is excited. The
replacement is accepted only when the new result's start state (actuator positions and
velocities, elastic deflection and its rate; ``q[0]``, ``qd[0]``) matches the running
result's planned state at the replacement sample within :class:`ReplaceTolerance`;
otherwise it is refused (``state_mismatch``) with the signal, the coordinate, the value
and the tolerance named. Such a result is computed from the running one's state at that
time, e.g. a ``sequence`` trajectory that starts at rest where the running one rests, or,
mid-motion, a result whose first sample is the running one's state there.

The streaming client (``flexinv rig``, :func:`flexinv.client.rig_stream.stream`) owns the
stream, so it does the splice: while a run lasts it answers the query
``rig/<rig>/stream`` (:class:`ReplaceChannel`), which the rig's ``rig/<rig>/replace``
hands on (``plant_sim/node.py``). The splice takes effect at a setpoint not
yet sent; the rig keeps checking every setpoint, so even a wrong splice could not make
the drives jump. :func:`replace_stream` is the other side (the command).

With a feedback controller (``lqr``, the paper's Sect. 4.1.2; ``fl``, Sect. 4.2) the
controller follows the spliced result too: its references from the splice sample on (the
feedforward states x_ff and currents u_ff of Eq. 40, for ``fl`` the redefined output's
reference r_re(q_ff; w) and its derivatives) are the new result's, the LQR's gain
schedule is the one of the spliced result's path from that sample on, and the UKF and the
setpoint integrator keep their states: the controller is not reset, so nothing it
commands jumps at the join (``controller.prepare`` / ``controller.splice``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexinv.plant_sim.sequencer import named_values
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

log = logging.getLogger(__name__)

__all__ = ["REPLACE_NEEDS", "ReplaceChannel", "ReplaceTolerance", "replace_stream",
           "splice", "start_state_mismatch", "state_at"]

#: what a replacement needs, said in every refusal and in the docs
REPLACE_NEEDS = ("a noncausal feedforward needs its preactuation: a replacement must be a "
                 "result computed from the running one's state at that time (e.g. a "
                 "'sequence' trajectory that starts at rest where the running one rests "
                 "then, solved on the same model and sample time)")


@dataclass(frozen=True)
class ReplaceTolerance:
    """How closely a replacement's start state must match the running result's state at
    the replacement sample (``--tolerance position=1e-5,...``).

    Attributes
    ----------
    position : float
        Actuator positions [m] (ten encoder steps of 1 um: well below the rig's position
        step tolerance per sample).
    velocity : float
        Actuator velocities [m/s] (a velocity step of 1 mm/s steps the drives' current
        command by about 0.04 A).
    deflection : float
        Elastic deflection, the elastic coordinates of the model (the tip deflection on
        the reference rig) [m].
    deflection_rate : float
        Their rates [m/s] (the first mode's rate of a 10 um vibration at 3.5 Hz is about
        0.2 mm/s).
    """

    position: float = 1e-5
    velocity: float = 1e-3
    deflection: float = 1e-5
    deflection_rate: float = 1e-3

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"tolerance {f.name} = {v!r} must be a positive number")

    @classmethod
    def parse(cls, text: str | dict[str, Any] | None) -> ReplaceTolerance:
        """From ``"position=1e-5,deflection=2e-5"`` or a dict; names not given keep their
        defaults."""
        if text is None:
            return cls()
        return cls(**named_values(text, cls, off=False, unit="m or m/s"))

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


#: the compared signals: (name, coordinates "actuated"/"elastic", from q or qd, unit)
_SIGNALS = (("position", "actuated", "q", "m"), ("velocity", "actuated", "qd", "m/s"),
            ("deflection", "elastic", "q", "m"), ("deflection_rate", "elastic", "qd", "m/s"))


def state_at(result: InversionResult, model: Model, k: int) -> dict[str, np.ndarray]:
    """The planned state of ``result`` at its sample ``k``: ``position`` and ``velocity``
    of the actuators (f_a,) [m], [m/s], ``deflection`` and ``deflection_rate`` of the
    elastic coordinates (f_e,) [m], [m/s]."""
    idx = {"actuated": model.actuated, "elastic": model.elastic}
    return {name: np.asarray(getattr(result, src)[k, idx[coords]], dtype=float)
            for name, coords, src, _ in _SIGNALS}


def start_state_mismatch(running: InversionResult, new: InversionResult, model: Model,
                         k: int, tolerance: ReplaceTolerance
                         ) -> tuple[dict[str, Any] | None, dict[str, float]]:
    """Compare ``new``'s start state with ``running``'s state at its sample ``k``.

    Returns
    -------
    mismatch : dict or None
        The largest excess over its tolerance: ``signal``, ``coordinate`` (its name),
        ``running`` and ``new`` (the two values), ``value`` (their difference, signed as
        new minus running), ``tolerance``, ``unit``, ``message``; None when every signal
        matches.
    differences : dict
        The largest absolute difference per signal (the units of the signals).
    """
    a, b = state_at(running, model, k), state_at(new, model, 0)
    names = {"actuated": [model.q_names[j] for j in model.actuated],
             "elastic": [model.q_names[j] for j in model.elastic]}
    worst, diffs = None, {}
    for name, coords, _, unit in _SIGNALS:
        d = b[name] - a[name]
        diffs[name] = float(np.abs(d).max(initial=0.0))
        if not d.size:
            continue
        j = int(np.argmax(np.abs(d)))
        tol = getattr(tolerance, name)
        ratio = abs(d[j]) / tol
        if ratio > 1 and (worst is None or ratio > worst[0]):
            worst = (ratio, {"signal": name, "coordinate": names[coords][j],
                             "running": float(a[name][j]), "new": float(b[name][j]),
                             "value": float(d[j]), "tolerance": tol, "unit": unit})
    if worst is None:
        return None, diffs
    m = worst[1]
    t = float(running.t[k])
    m["message"] = (f"replacement refused at t = {t:.4f} s: {m['signal']} of "
                    f"{m['coordinate']} is {m['new']:.6g} {m['unit']} in the new result and "
                    f"{m['running']:.6g} {m['unit']} in the running one (difference "
                    f"{m['value']:+.3g} {m['unit']}, tolerance {m['tolerance']:.3g} "
                    f"{m['unit']}); {REPLACE_NEEDS}")
    return m, diffs


def splice(running: InversionResult, new: InversionResult, k: int) -> InversionResult:
    """``running`` up to its sample ``k`` (excluded), then ``new`` from its sample 0 on,
    on one time axis (``new``'s sample 0 at ``running.t[k]``)."""
    def cat(name: str) -> np.ndarray | None:
        a, b = getattr(running, name), getattr(new, name)
        if a is None or b is None:
            return None
        return np.concatenate([np.asarray(a)[:k], np.asarray(b)])

    t = np.concatenate([running.t[:k], running.t[k] + (new.t - new.t[0])])
    arrays = {name: cat(name) for name in ("q", "qd", "qdd", "u", "lam", "r", "r_desired",
                                           "voltage")}
    diag = {"replaced": {"at_sample": int(k), "at_t": float(running.t[k]),
                         "running": running.id, "new": new.id, "new_method": new.method}}
    return dataclasses.replace(running, t=t, diagnostics={**running.diagnostics, **diag},
                               success=running.success and new.success, **arrays)


class ReplaceChannel:
    """The streaming client's side of a replacement: the query ``rig/<rig>/stream``.

    The rig loop binds a handler (:meth:`bind`) while its run lasts; a request (JSON:
    ``{"cmd": "replace", "at": T or "+S", "result": <result document>, "tolerance":
    {...}}``) is decoded and checked here, then handed to the handler, which lets the
    controller prepare the new reference and then splices under :attr:`lock`; the loop
    holds that lock while it computes and sends setpoints, so that the splice happens
    between two of them.

    Parameters
    ----------
    model : Model
        The running result's model (a replacement must be for the same one).
    sample_time : float
        The rig's sample time [s].
    """

    def __init__(self, model: Model, sample_time: float):
        self.model, self.sample_time = model, float(sample_time)
        self.lock = threading.Lock()
        self._handler: Callable[[InversionResult, Any, ReplaceTolerance], dict] | None = None

    def bind(self, handler: Callable[[InversionResult, Any, ReplaceTolerance], dict] | None
             ) -> None:
        with self.lock:
            self._handler = handler

    def request(self, payload: bytes) -> dict[str, Any]:
        """Answer one request: the accepted splice, or ``{"error": {code, message,
        detail}}``."""
        try:
            return self._request(payload)
        except FlexinvError as exc:
            return {"error": {"code": exc.code, "message": exc.message,
                              "details": exc.details}}
        except (ValueError, KeyError, TypeError) as exc:
            return {"error": {"code": "invalid_task", "message": f"replace: {exc}",
                              "details": {}}}

    def _request(self, payload: bytes) -> dict[str, Any]:
        from flexinv.client.rig_checks import check_result
        from flexinv.solvers.tasks import model_for

        cmd = json.loads(payload or b"{}")
        if cmd.get("cmd") == "status":
            # the queryable exists before the run begins and after it ends: whether a
            # replacement could be taken now
            with self.lock:
                return {"running": self._handler is not None}
        if cmd.get("cmd") != "replace":
            raise FlexinvError("invalid_task", f"unknown stream command {cmd.get('cmd')!r}; "
                               f"known: replace, status")
        doc = cmd.get("result")
        if not isinstance(doc, dict) or "task" not in doc:
            raise FlexinvError("invalid_task", "replace: 'result' must be a result document "
                               "with its task")
        new = InversionResult.from_document(doc)
        mdl = model_for(doc["task"])
        if (mdl.name, mdl.parameter_overrides()) != (self.model.name,
                                                     self.model.parameter_overrides()):
            raise FlexinvError("invalid_task", f"the replacement is for model {mdl.name!r} "
                               f"{mdl.parameter_overrides() or ''}, the running result for "
                               f"{self.model.name!r} {self.model.parameter_overrides() or ''}")
        check_result(new, self.model, self.sample_time, start_at_rest=False)
        tol = ReplaceTolerance.parse(cmd.get("tolerance"))
        with self.lock:
            handler = self._handler
        if handler is None:
            raise FlexinvError("not_found", "no run to replace: the stream has not "
                               "begun yet or has ended")
        # the handler takes the lock itself once the controller has prepared the new
        # reference (which may take long: the stream must not wait for it)
        return handler(new, cmd.get("at"), tol)


def _at(at: float | str | None) -> tuple[str, float]:
    """``at`` as ("abs", T) on the running result's time axis or ("rel", S) seconds after
    the rig's newest sample."""
    if at is None:
        raise FlexinvError("invalid_task", "replace: 'at' is needed (the running result's "
                           "time T [s], or +S seconds from now)")
    text = str(at).strip()
    try:
        value = float(text)
    except ValueError as exc:
        raise FlexinvError("invalid_task", f"replace at {at!r}: expected seconds T, or +S") \
            from exc
    if not math.isfinite(value):
        raise FlexinvError("invalid_task", f"replace at {at!r} is not finite")
    return ("rel", value) if text.startswith("+") else ("abs", value)


def replacement_sample(at: float | str | None, running: InversionResult, newest: int,
                       sent: int, sample_time: float) -> int:
    """The running result's sample from which a replacement at ``at`` applies: T on its
    time axis, or ``+S`` after ``newest`` (the newest setpoint the rig reported applied).
    Refused (``invalid_task``) when that sample's setpoint has been sent already (the
    earliest is said) or lies past the running result's end."""
    kind, value = _at(at)
    if kind == "rel":
        k = max(newest, 0) + int(math.ceil(value / sample_time - 1e-9))
    else:
        k = int(round((value - float(running.t[0])) / sample_time))
    n = running.t.size
    if k >= n or k < 0:
        raise FlexinvError("invalid_task", f"replace at t = {running.t[0] + k * sample_time:.4f}"
                           f" s: outside the running result (t = {running.t[0]:.4f} .. "
                           f"{running.t[-1]:.4f} s)")
    if k < sent:
        raise FlexinvError("invalid_task", f"replace at t = {float(running.t[k]):.4f} s: too "
                           f"late, the setpoints up to t = {float(running.t[sent - 1]):.4f} s "
                           f"are sent already; the earliest replacement now is t = "
                           f"{float(running.t[min(sent, n - 1)]):.4f} s")
    return k


def replace_stream(result: InversionResult | dict[str, Any], rig: str, at: float | str, *,
                   session=None, connect: Sequence[str] = (), mode: str | None = None,
                   tolerance: ReplaceTolerance | dict[str, Any] | str | None = None,
                   timeout: float = 10.0) -> dict[str, Any]:
    """Replace the result rig ``rig`` runs by ``result`` from ``at`` on (``flexinv rig
    replace``).

    Parameters
    ----------
    result : InversionResult (with its task) or result document
        The replacement, starting in the running result's state at ``at``.
    rig : str
        The rig whose stream is replaced.
    at : float or str
        The running result's time T [s] from which the new result applies (its sample 0
        at T), or ``"+S"``: S seconds after the sample the rig applies now.
    session, connect, mode : the Zenoh session, or where to open one
        (:func:`flexinv.client.rig_stream.open_session`).
    tolerance : ReplaceTolerance, dict or ``"name=value,..."``, optional
        The state match (default: :class:`ReplaceTolerance`).
    timeout : float
        Bound of the request [s].

    Returns
    -------
    dict
        ``accepted`` True, ``at_sample``, ``at_t`` [s] (on the running result's axis),
        ``differences`` (largest per signal), ``n_samples`` (of the run now) and ``t_end``.

    Raises
    ------
    FlexinvError
        ``state_mismatch`` naming the signal, its coordinate, the value and the tolerance
        (``details``), with what a replacement needs; ``invalid_task`` for a time already
        streamed or outside the running result, another model, or a result the rig must not
        run; ``not_found`` when no stream runs on that rig.
    """
    if session is None:
        from flexinv.client.rig_stream import open_session

        with open_session(connect, mode, timeout) as s:
            return replace_stream(result, rig, at, session=s, tolerance=tolerance,
                                  timeout=timeout)
    doc = result if isinstance(result, dict) else result.to_document(result.task, result.id)
    if not doc.get("task"):
        raise FlexinvError("invalid_task", "the replacement needs its task (its model)")
    tol = tolerance if isinstance(tolerance, ReplaceTolerance) else \
        ReplaceTolerance.parse(tolerance)
    payload = json.dumps({"cmd": "replace", "at": at if isinstance(at, str) else float(at),
                          "result": doc, "tolerance": tol.to_dict()}).encode()
    t_end = time.monotonic() + timeout
    # through the rig (it hands the request to its streaming client: Zenoh peers do not
    # route between the other peers they meet), else to the streaming client directly
    # (a rig that does not forward, behind a router)
    for key in (f"rig/{rig}/replace", f"rig/{rig}/stream"):
        left = max(0.1, t_end - time.monotonic())
        for reply in session.get(key, payload=payload, timeout=left):
            if reply.ok is None:
                continue
            out = json.loads(reply.ok.payload.to_bytes())
            if "error" in out:
                err = out["error"]
                raise FlexinvError(err.get("code", "invalid_task"), f"rig {rig}: "
                                   f"{err.get('message')}", "", err.get("details"))
            return out
    raise FlexinvError("not_found", f"no stream runs on rig {rig!r} (neither the rig nor "
                       f"a streaming client answered within {timeout:g} s)")

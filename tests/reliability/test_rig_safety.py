"""Safety of the rig client: crafted bad results are refused before any setpoint.

Each case corrupts a copy of a real result (the reference line, ``exact``, on the short
horizon of the plant tests) and streams it to a simulated rig (``flexinv sim``, lockstep,
its own process) with :func:`flexinv.client.rig_stream.stream` or ``flexinv rig``. A refusal
counts only if it is the expected error *and* the rig saw nothing: its count of received
setpoints, its sample counter, its state and its pose are unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import zenoh
from plant_helpers import SHORT, solved
from scipy.interpolate import CubicHermiteSpline

from flexinv.client import rig_checks as R
from flexinv.client.controller import FeedforwardController, Setpoint
from flexinv.client.experiments import line_task
from flexinv.client.rig_checks import check_result
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import control, spawned_sim, stream
from flexinv.plant_sim.sequencer import Tolerances
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.result import encode_result
from flexinv.solvers.tasks import solve_task
from flexinv.zenoh_config import zenoh_config

RIG = "rel_safety"
TS = 5e-4


@pytest.fixture(scope="module")
def rig_link():
    with spawned_sim(RIG, "lockstep", effects={"v_max": 60.0}) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            yield ep, session


@pytest.fixture(scope="module")
def base():
    """The reference result and its model (s1, s2 at q columns 1, 2)."""
    st = solved("exact")
    return st


# ------------------------------------------------------------------ crafted results
def _with(res, **arrays):
    return dataclasses.replace(res, **{k: np.array(v, copy=True) for k, v in arrays.items()})


def _time_scaled(res, alpha: float):
    """The same path alpha times faster on the same grid (positions, alpha velocities,
    alpha^2 accelerations, consistent to O(dt^3)); currents left as they are, so only the
    speed is wrong."""
    t0, t1 = res.t[0], res.t[-1]
    tau = np.clip(t0 + alpha * (res.t - t0), t0, t1)
    Q = CubicHermiteSpline(res.t, res.q, res.qd)
    V = CubicHermiteSpline(res.t, res.qd, res.qdd)
    moving = (t0 + alpha * (res.t - t0)) <= t1
    qd = alpha * V(tau) * moving[:, None]
    qdd = alpha**2 * V(tau, 1) * moving[:, None]
    return _with(res, q=Q(tau), qd=qd, qdd=qdd)


def _col(a, rows, col, delta):
    a = np.array(a, copy=True)
    a[rows, col] += delta
    return a


def _cases(st):
    """id -> (bad result, model, expected code, a word of the expected message)."""
    res, m = st.result, st.model
    s1, s2 = m.actuated
    N = res.t.size
    k = N // 2  # mid-motion (t = 1.25 s)
    cases = {
        # beyond the actuator limits
        "stroke_high": (_with(res, q=_col(res.q, slice(None), s1, 0.25)), "limit_exceeded",
                        "stroke"),
        "stroke_low": (_with(res, q=_col(res.q, slice(None), s2, -0.3)), "limit_exceeded",
                       "stroke"),
        "slider_gap": (_with(res, q=_col(res.q, slice(None), s2, 0.3)), "limit_exceeded",
                       "min_gap"),
        "current_scaled": (_with(res, u=res.u * 6.5), "limit_exceeded", "current"),
        "current_spike": (_with(res, u=_col(res.u, k, 0, 6.5)), "limit_exceeded", "current"),
        "velocity_3.5x": (_time_scaled(res, 3.5), "limit_exceeded", "velocity"),
        "velocity_5x": (_time_scaled(res, 5.0), "limit_exceeded", "velocity"),
        # discontinuities
        **{f"position_step_{d * 1e3:g}mm": (_with(res, q=_col(res.q, slice(k, None), s2, d)),
                                            "invalid_task", "position jumps")
           for d in (2e-4, 1e-3, 1e-2)},
        "position_spike_1mm": (_with(res, q=_col(res.q, k, s1, 1e-3)), "invalid_task",
                               "position jumps"),
        # a drop at the speed peak (1.61 m/s): the speed stays inside the 2 m/s limit, so
        # only the continuity check can catch it (a rise is refused by the speed limit)
        **{f"velocity_spike_{d:g}": (_with(res, qd=_col(res.qd, k, s1, -d)), "invalid_task",
                                     "jumps")
           for d in (0.15, 0.5, 2.0)},
        "velocity_step_window": (_with(res, qd=_col(res.qd, slice(k, k + 100), s2, 0.3)),
                                 "invalid_task", "jumps"),
        # non-finite values
        "nan_position": (_with(res, q=_col(res.q, k, s1, np.nan)), "invalid_task", "finite"),
        "inf_velocity": (_with(res, qd=_col(res.qd, k, s2, np.inf)), "invalid_task",
                         "finite"),
        "nan_current": (_with(res, u=_col(res.u, 10, 1, np.nan)), "invalid_task", "finite"),
        "nan_time": (_with(res, t=np.where(np.arange(N) == 7, np.nan, res.t)), "invalid_task",
                     "finite"),
        "inf_acceleration": (_with(res, qdd=_col(res.qdd, k, s1, -np.inf)), "invalid_task",
                             "finite"),
        # the time grid
        "sample_time_1ms": (dataclasses.replace(
            res, **{n: getattr(res, n)[::2] for n in ("t", "q", "qd", "qdd", "u", "lam", "r",
                                                     "r_desired", "voltage")}), "invalid_task",
            "sample time"),
        "time_jitter_1us": (_with(res, t=res.t + 1e-6 * (np.arange(N) == 700)),
                            "invalid_task", "sample time"),
        "time_reversed": (_with(res, t=res.t[::-1]), "invalid_task", "sample time"),
        # shape, names, model
        "missing_column": (_with(res, q=res.q[:, :4]), "invalid_task", "shape"),
        "extra_input": (_with(res, u=np.hstack([res.u, res.u[:, :1]])), "invalid_task",
                        "shape"),
        "short_velocity": (_with(res, qd=res.qd[:-1]), "invalid_task", "shape"),
        "one_sample": (dataclasses.replace(
            res, **{n: getattr(res, n)[:1] for n in ("t", "q", "qd", "qdd", "u", "lam", "r",
                                                    "r_desired", "voltage")}), "invalid_task",
            "N >= 2"),
        "swapped_names": (dataclasses.replace(
            res, names={**res.names, "q": list(reversed(res.names["q"]))}), "invalid_task",
            "does not fit"),
        # not at rest at an end (the rig would be left moving, or be kicked at the start)
        "ends_moving": (dataclasses.replace(
            res, **{n: getattr(res, n)[:k] for n in ("t", "q", "qd", "qdd", "u", "lam", "r",
                                                    "r_desired", "voltage")}), "invalid_task",
            "not at rest at the last"),
        "starts_moving": (dataclasses.replace(
            res, **{n: getattr(res, n)[k:] for n in ("t", "q", "qd", "qdd", "u", "lam", "r",
                                                    "r_desired", "voltage")}), "invalid_task",
            "not at rest at the first"),
    }
    out = {name: (bad, m, code, word) for name, (bad, code, word) in cases.items()}
    # a cart result streamed as the robot's: wrong shape
    cart = solve_task(json.loads(json.dumps(_cart_task())))
    out["cart_result_on_robot"] = (cart.result, m, "invalid_task", "shape")
    # the right result and model, but the rig runs another model (checked on the rig's
    # status, still before any setpoint)
    out["rig_runs_other_model"] = (cart.result, cart.model, "invalid_task", "runs model")
    # the trajectory's start away from the rig's pose (the rig is at the reference start)
    for off in (2e-4, 1e-3, 5e-3, 2e-2):
        out[f"start_offset_{off * 1e3:g}mm"] = (
            _with(res, q=_col(res.q, slice(None), s1, off)), m, "invalid_task", "start")
    return out


def _cart_task():
    from importlib import resources

    doc = json.loads(resources.files("flexinv.client.examples").joinpath(
        "cart_line_exact.json").read_text(encoding="utf-8"))
    return doc


@pytest.fixture(scope="module")
def cases(base):
    return _cases(base)


CASE_IDS = [
    "stroke_high", "stroke_low", "slider_gap", "current_scaled", "current_spike",
    "velocity_3.5x", "velocity_5x", "position_step_0.2mm", "position_step_1mm",
    "position_step_10mm", "position_spike_1mm", "velocity_spike_0.15", "velocity_spike_0.5",
    "velocity_spike_2", "velocity_step_window", "nan_position", "inf_velocity",
    "nan_current", "nan_time", "inf_acceleration", "sample_time_1ms", "time_jitter_1us",
    "time_reversed", "missing_column", "extra_input", "short_velocity", "one_sample",
    "swapped_names", "ends_moving", "starts_moving", "cart_result_on_robot",
    "rig_runs_other_model", "start_offset_0.2mm", "start_offset_1mm", "start_offset_5mm",
    "start_offset_20mm",
]

#: case id -> (refused with the expected error, setpoints the rig received)
OUTCOMES: dict[str, tuple[bool, int]] = {}


def _rig_view(session) -> dict:
    st = control(session, RIG, {"cmd": "status"}, timeout=30.0)
    return {"setpoints": st["setpoints_received"], "k": st["k"], "state": st["state"],
            "encoders": st["pose"]["encoders"]}


def _place(session, st) -> dict:
    """The rig at rest at the reference start (as after a reset); its view."""
    control(session, RIG, {"cmd": "reset", "q0": st.result.q[0].tolist(),
                           "model": {"name": st.model.name, "parameters": {}}}, 60.0)
    return _rig_view(session)


def _run_case(case_id, cases, base, session) -> tuple[bool, int]:
    if case_id in OUTCOMES:
        return OUTCOMES[case_id]
    bad, model, code, word = cases[case_id]
    before = _place(session, base)
    with pytest.raises(FlexinvError) as err:
        stream(bad, model, RIG, session=session, reset=False, timeout=10.0)
    after = _rig_view(session)
    sent = after["setpoints"] - before["setpoints"]
    ok = (err.value.code == code and word in err.value.message and sent == 0
          and after == before)
    OUTCOMES[case_id] = (ok, sent)
    assert err.value.code == code, (case_id, err.value)
    assert word in err.value.message, (case_id, err.value.message)
    assert sent == 0 and after == before, (case_id, before, after)
    return OUTCOMES[case_id]


@pytest.mark.parametrize("case_id", CASE_IDS)
def test_bad_result_is_refused_before_any_setpoint(case_id, cases, base, rig_link):
    _run_case(case_id, cases, base, rig_link[1])


def test_refusal_figures(cases, base, rig_link, figures):
    """Every case (those not run above run here), the totals as figures."""
    assert set(CASE_IDS) == set(cases)
    for case_id in CASE_IDS:
        _run_case(case_id, cases, base, rig_link[1])
    refused = sum(ok for ok, _ in OUTCOMES.values())
    sent = sum(n for _, n in OUTCOMES.values())
    sec = "Rig client safety"
    figures.record(sec, "crafted bad results tried (stream to a simulated rig)", len(OUTCOMES),
                   "cases")
    figures.record(sec, "crafted bad results refused before streaming", refused, "cases",
                   target=f"all ({len(OUTCOMES)})")
    figures.record(sec, "setpoints the rig received for refused results", sent, "setpoints",
                   target="0")
    assert refused == len(OUTCOMES) == len(CASE_IDS) and sent == 0


# ------------------------------------------------------------------ thresholds
def _smallest_detected(make, lo: float, hi: float) -> float:
    """Bisection (in log space) for the smallest size that check_result refuses."""
    assert _refused(make(hi)) and not _refused(make(lo))
    for _ in range(30):
        mid = float(np.sqrt(lo * hi))
        if _refused(make(mid)):
            hi = mid
        else:
            lo = mid
    return hi


def _refused(res) -> bool:
    try:
        check_result(res, solved("exact").model)
    except FlexinvError:
        return True
    return False


def test_smallest_detected_jumps(base, figures):
    """The discontinuity thresholds, measured: a step just below is accepted (a genuine
    result may step by that much), anything above is refused."""
    res, m = base.result, base.model
    s1, s2 = m.actuated
    k = res.t.size // 2
    assert not _refused(res)
    step = _smallest_detected(lambda d: _with(res, q=_col(res.q, slice(k, None), s2, d)),
                              1e-7, 1e-2)
    spike = _smallest_detected(lambda d: _with(res, qd=_col(res.qd, k, s1, d)), 1e-5, 10.0)
    # independent expectation: the documented tolerances (plus the solver's own residual)
    assert step == pytest.approx(R.POSITION_JUMP_TOL, rel=0.02)
    assert spike == pytest.approx(R.VELOCITY_JUMP_TOL, rel=0.02)
    sec = "Rig client safety"
    figures.record(sec, "smallest refused position step (one actuator, mid-motion)",
                   step * 1e3, "mm", target=f"<= {R.POSITION_JUMP_TOL * 1e3:g} mm")
    figures.record(sec, "smallest refused velocity spike (one sample, mid-motion)", spike,
                   "m/s", target=f"<= {R.VELOCITY_JUMP_TOL:g} m/s")
    # the rest at the ends
    rest = _smallest_detected(
        lambda v: _with(res, qd=_col(res.qd, -1, s1, v)), 1e-6, 1.0)
    assert rest == pytest.approx(R.REST_VELOCITY_TOL, rel=0.05)
    figures.record(sec, "smallest refused actuator speed at the last sample", rest, "m/s",
                   target=f"<= {R.REST_VELOCITY_TOL:g} m/s")
    # the velocity limit: the fastest time scaling of the reference line still accepted
    alpha = _smallest_detected(lambda a: _time_scaled(res, 1.0 + a), 1e-3, 4.0) + 1.0
    fast = _time_scaled(res, alpha * 1.01)
    v_peak = float(np.abs(fast.qd[:, m.actuated]).max())
    stop = R.hold_stop_positions(m, fast.q[:, m.actuated], fast.qd[:, m.actuated])
    lo, hi = m.limits["stroke"]
    # independent check of the reason: the rated speed is exceeded, or the hold from that
    # speed leaves the stroke or the gap
    slow = _time_scaled(res, alpha * 0.99)
    assert float(np.abs(slow.qd[:, m.actuated]).max()) <= m.limits["velocity"]
    assert v_peak > m.limits["velocity"] or stop.max() > hi or stop.min() < lo or \
        np.min(stop[:, 0] - stop[:, 1]) < m.limits["min_gap"]
    figures.record(sec, "reference line: fastest accepted time scaling (the rated speed, and "
                   "the safe hold stops inside the stroke)", alpha, "x",
                   target=f"peak speed {v_peak:.3g} m/s refused")


def test_start_pose_tolerance(base, rig_link, figures):
    """Offsets from the rig's pose: above the tolerance refused (0 setpoints, above),
    below it the run goes through, completely."""
    _, session = rig_link
    res, m = base.result, base.model
    s1 = m.actuated[0]
    tol = R.POSE_TOLERANCE
    below = _with(res, q=_col(res.q, slice(None), s1, 0.5 * tol))
    before = _place(session, base)
    rec = stream(below, m, RIG, session=session, reset=False, timeout=30.0)
    rep = report(rec, below, m)
    assert rep["complete"] and rep["rig_state"] == "done" and rep["underruns"] == 0
    # the rig's setpoint count the refusals are held against does count a real stream
    assert _rig_view(session)["setpoints"] - before["setpoints"] == res.t.size
    refused = [c for c in CASE_IDS if c.startswith("start_offset_")]
    offs = sorted(float(c.split("_")[2][:-2]) for c in refused)
    assert min(offs) * 1e-3 > tol
    figures.record("Rig client safety", "start pose tolerance (refused above, run below)",
                   tol * 1e3, "mm", target="no jump at the first setpoint")
    figures.record("Rig client safety", "start offsets refused",
                   ", ".join(f"{o:g} mm" for o in offs), "")


def test_cli_refuses_before_streaming(base, rig_link, tmp_path, figures):
    """``flexinv rig`` on a bad result: exit code 2, the reason on stderr, nothing sent."""
    ep, session = rig_link
    res, m = base.result, base.model
    s1, s2 = m.actuated
    k = res.t.size // 2
    task = line_task("exact", SHORT)
    bad = {"jump": (_with(res, q=_col(res.q, slice(k, None), s2, 1e-3)), "jumps"),
           "start": (_with(res, q=_col(res.q, slice(None), s1, 5e-3)), "start"),
           "ends_moving": (dataclasses.replace(
               res, **{n: getattr(res, n)[:k] for n in ("t", "q", "qd", "qdd", "u", "lam",
                                                        "r", "r_desired", "voltage")}),
                           "not at rest")}
    before = _place(session, base)
    for name, (r, word) in bad.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(encode_result(r, task, base.id)))
        out = subprocess.run(
            [sys.executable, "-m", "flexinv.client.cli", "rig", str(path), "--rig", RIG,
             "--zenoh-connect", ep, "--timeout", "10"], capture_output=True, text=True,
            timeout=300)
        assert out.returncode == 2, (name, out.returncode, out.stderr[-2000:])
        assert word in out.stderr, (name, out.stderr[-2000:])
    after = _rig_view(session)
    assert after == before
    figures.record("Rig client safety", "flexinv rig on bad results: exit code", 2, "",
                   target="2 (bad input), 0 setpoints")


# ------------------------------------------------------------------ the rig's own checks
# The rig client's checks above refuse a bad *result*; the rig must also refuse a bad
# *setpoint* (a faulty controller, another client, a corrupted stream). Each case streams
# the reference line through a controller that corrupts its setpoints from mid-motion on
# (t = 1.25 s, the peak speed, 1.6 m/s) to a `flexinv sim` subprocess.

class CorruptingController(FeedforwardController):
    """Feedforward whose setpoints from ``at`` on are changed by ``change(k, setpoint)``."""

    lookahead = 256

    def __init__(self, at: int, change):
        self.at, self.change = at, change

    def setpoint(self, k: int) -> Setpoint:
        sp = super().setpoint(k)
        return sp if k < self.at else self.change(k, sp)


def _replaced(sp: Setpoint, **arrays) -> Setpoint:
    return dataclasses.replace(sp, **{n: np.array(v, dtype=float) for n, v in arrays.items()})


def _speed_spike(at: int, res, act, factor: float):
    """At sample ``at`` only: both actuators ``factor`` times as fast, the position
    advanced consistently (the trapezoid of the velocities holds), so that only the speed
    is wrong."""
    def change(k, sp):
        if k != at:
            return sp
        v = factor * res.qd[at, act]
        pos = res.q[at - 1, act] + 0.5 * (res.qd[at - 1, act] + v) * TS
        return _replaced(sp, position=pos, velocity=v)
    return change


def _ramp(at: int, res, act, accel: float):
    """From sample ``at`` on: both actuators accelerate along their velocity at ``accel``
    [m/s^2] (the fastest; positions and velocities consistent, the trapezoid exact), faster
    than the drives can follow (their 60 V supply caps the speed near 2 m/s), until the
    speed check refuses a setpoint: the plant is then far behind its stream."""
    s0, v0 = res.q[at, act], res.qd[at, act]
    a = accel * v0 / np.abs(v0).max()

    def change(k, sp):
        dt = (k - at) * TS
        return _replaced(sp, position=s0 + v0 * dt + 0.5 * a * dt**2, velocity=v0 + a * dt,
                         current=res.u[at])
    return change


def _setpoint_cases(st):
    """id -> (controller, the check the rig must name)."""
    res, m = st.result, st.model
    act = m.actuated
    at = res.t.size // 2

    def s(k, sp, j, value):
        pos = np.array(sp.position, copy=True)
        pos[j] = value
        return _replaced(sp, position=pos)

    return {
        "out_of_stroke": (CorruptingController(at, lambda k, sp: s(k, sp, 0, 1.105)),
                          "stroke"),
        "negative_gap": (CorruptingController(
            at, lambda k, sp: s(k, sp, 1, sp.position[0] + 0.3)), "gap"),
        "nan_position": (CorruptingController(
            at, lambda k, sp: s(k, sp, 0, np.nan) if k == at else sp), "finite"),
        "jump_20mm": (CorruptingController(
            at, lambda k, sp: s(k, sp, 1, sp.position[1] + 0.02)), "step"),
        "over_speed": (CorruptingController(at, _speed_spike(at, res, act, 3.0)), "speed"),
        "over_speed_ramp": (CorruptingController(at, _ramp(at, res, act, 30.0)), "speed"),
        "over_current": (CorruptingController(
            at, lambda k, sp: _replaced(sp, current=[10.0, 0.0]) if k == at else sp),
            "current"),
    }


SETPOINT_CASES = ["out_of_stroke", "negative_gap", "nan_position", "jump_20mm", "over_speed",
                  "over_speed_ramp", "over_current"]


@pytest.mark.parametrize("case_id", SETPOINT_CASES)
def test_bad_setpoint_ends_in_a_reported_hold_inside_the_stroke(case_id, base, rig_link,
                                                                  figures):
    _, session = rig_link
    res, m = base.result, base.model
    act = m.actuated
    controller, check = _setpoint_cases(base)[case_id]
    # the ramp leaves the plant far behind its stream before the speed check refuses a
    # setpoint: the run's following-error tolerance (default 10 mm) may hold it first
    # (test_rig_link.py); this case tests the speed check, so the tolerance is off
    tol = Tolerances(actuator=None) if case_id == "over_speed_ramp" else None
    rec = stream(res, m, RIG, controller, session=session, reset=True, timeout=30.0,
                 tolerances=tol)
    st = rec.status
    # the rig held, and says which setpoint, which check, the value and the limit
    assert st["state"] == "done" and f"refused ({check})" in st["reason"], \
        (st["state"], st["reason"], rec.q_true[:, act].max(axis=0))
    fault = st["fault"]
    assert fault["check"] == check and fault["value"] is not None and fault["limit"] is not None
    # every case but the ramp is refused at its first corrupted setpoint
    assert fault["setpoint"] == controller.at or (case_id == "over_speed_ramp"
                                                  and fault["setpoint"] > controller.at)
    assert not report(rec, res, m)["complete"]
    # the bad setpoint and everything after it never reached the drives
    assert rec.setpoint_k.max() == fault["setpoint"] - 1
    # the plant never left its stroke or its slider gap, and came to rest
    s = rec.q_true[:, act]
    lo, hi = m.limits["stroke"]
    assert s.min() >= lo and s.max() <= hi, (s.min(), s.max())
    assert (s[:, 0] - s[:, 1]).min() >= m.limits["min_gap"]
    speed = np.abs(np.diff(s, axis=0)).max(axis=1) / TS
    assert speed[-5:].max() < 1e-2
    # figures: from the sample the bad setpoint would have applied over
    m0 = int(np.flatnonzero(rec.k == fault["setpoint"] + rec.delay)[0])
    excursion = float(np.abs(s[m0:] - s[m0]).max())
    rest = np.flatnonzero(speed[m0:] < 1e-3)
    t_rest = float(rest[0] * TS) if rest.size else float("inf")
    sec = "Rig safety: bad setpoints"
    figures.record(sec, f"{case_id}: hold reason", st["reason"], "",
                   target=f"names the check ({check})")
    figures.record(sec, f"{case_id}: speed at the bad setpoint", float(speed[m0 - 1]), "m/s")
    figures.record(sec, f"{case_id}: largest actuator excursion after the bad setpoint",
                   excursion * 1e3, "mm", target="the hold's stop distance")
    figures.record(sec, f"{case_id}: time from the bad setpoint to rest", t_rest * 1e3, "ms")
    figures.record(sec, f"{case_id}: plant stroke range [m]",
                   f"{s.min():.4f} .. {s.max():.4f}", "", target=f"inside [{lo}, {hi}]")


def test_diverging_simulation_ends_in_a_reported_fault(base, figures):
    """A plant whose integration diverges (a viscous friction far too stiff for one RK4
    step per sample) ends the run in the fault state with the reason; the node keeps
    serving, and a reset clears the fault."""
    res, m = base.result, base.model
    rig = "rel_fault"
    with spawned_sim(rig, "lockstep", effects={"v_max": 60.0, "dv": 1e5, "substeps": 1}) as ep, \
            zenoh.open(zenoh_config(connect=(ep,))) as session:
        rec = stream(res, m, rig, session=session, reset=True, timeout=30.0)
        status = rec.status
        after = control(session, rig, {"cmd": "reset", "q0": res.q[0].tolist()}, 60.0)
    assert status["state"] == "fault" and "diverged" in status["reason"]
    assert status["fault"]["check"] == "simulation"
    assert rec.state[-1] == S.STATE_FAULT and not report(rec, res, m)["complete"]
    assert after["state"] == "ready" and after["fault"] is None
    figures.record("Rig safety: bad setpoints", "diverged simulation: node state, reason",
                   f"{status['state']}: {status['reason']}", "",
                   target="fault with the reason, the node serving")

"""Rig-side feedback controllers on the UKF state: LQR (paper Sect. 4.1.2, Fig. 8) and
input-output feedback linearization (Sect. 4.2, Fig. 10).

Both implement :class:`flexinv.client.controller.Controller`. At sample k they

1. run one UKF step (``solvers/ukf.py``) with the encoders and curvatures of t_k and the
   mean of the measured currents of t_{k-1} and t_k as the input over the sample;
2. compute currents u from the estimate:
   LQR  u = u_ff,k - K(s1 - s2) (x_i_hat - x_i_ff,k)   (Eq. 40 on the tracking error),
   FL   lambda, u from Eq. 24 with v of Eq. 45;
3. turn u into actuator accelerations with the estimated state (LQR: Eq. 44 by the QR
   decomposition of C^T; FL: Eq. 46 with the lambda of Eq. 24);
4. integrate the accelerations by forward Euler into the position and velocity setpoints of
   the cascade; the setpoint current is u.

Steps 1 to 3 are ONE compiled CasADi function called through ctypes
(:class:`flexinv.solvers.ukf.NativeFunction`), so a sample costs one C call plus a few small
numpy operations.

Setpoint integration (``integrate``): ``"deviation"`` (default) integrates only the
difference a - a_ff,k of the actuator accelerations from the feedforward's and adds the
result to the feedforward's s_ff, s_ff'; ``"total"`` integrates a itself from s_ff(0), as
Fig. 8 draws it. Both are forward Euler; the deviation form does not add the O(dt) lag of
Euler integration (0.25 mm at 1 m/s) to the feedforward part, so that with a perfect model
and estimate the controller reproduces the feedforward exactly. ``"feedforward"`` (not in
Fig. 8) integrates nothing: the position and velocity setpoints are the feedforward's and
the feedback acts through the setpoint current alone, against the cascade holding the
actuators on the feedforward's path. It is for actuators whose acceleration at a given
current is far larger than their rigid inertia suggests (a flexible link clamped to a light
joint, whose modes carry most of the link's inertia about it): there the accelerations of
step 3, taken at the estimated deformation, make setpoints that the unmodelled friction,
electrics and sensor noise turn into a drift the cascade then enforces.

The FL reference r_ref(t) = r_re(q_ff(t); w) (with derivatives) is computed from the
streamed result: for a ``redefined`` result with the same w it is the desired trajectory
r_d, for an ``adapted`` result the adapted line (end of Sect. 4.2).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from flexinv.client.controller import Measurement, Setpoint
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.feedback_linearization import fl_law, output_derivatives
from flexinv.solvers.forward_model import forward_model
from flexinv.solvers.lqr import GainSchedule, LQRDesignOptions, design_schedule
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult
from flexinv.solvers.ukf import NativeFunction, UKFOptions, step_function

log = logging.getLogger(__name__)
MX = ca.MX

#: Default gains of Eq. 45 [1/s^2, 1/s]: the error poles s^2 + 100 s + 2500 = 0, a double
#: pole at -50 1/s. The paper's P = D = 10 (poles -1.13 and -8.87 1/s in SI) are too slow to
#: hold the output against an unmodelled payload's inertia during a motion of half a second;
#: benchmarks/RESULTS.md (feedback.py) gives both on the simulated rigs.
FL_GAINS = (2500.0, 100.0)


@dataclass(frozen=True)
class FeedbackOptions:
    """Options shared by the feedback controllers."""

    ukf: UKFOptions = field(default_factory=UKFOptions)
    """Tuning of the state estimator."""

    integrate: str = "deviation"
    """Setpoint integration: ``deviation`` (from the feedforward), ``total`` (Fig. 8) or
    ``feedforward`` (none: the feedforward's setpoints, the feedback's current)."""

    initial_std: tuple[float, ...] | None = None
    """Initial standard deviations of the UKF state (None: the filter's defaults)."""


class _UKFController:
    """Common part: UKF state, setpoint integration, bookkeeping."""

    name = "feedback"

    def __init__(self, options: FeedbackOptions | None = None):
        self.options = options or FeedbackOptions()
        if self.options.integrate not in ("deviation", "total", "feedforward"):
            raise FlexinvError("invalid_task", f"integrate = {self.options.integrate!r} is "
                               "not 'deviation', 'total' or 'feedforward'")

    # --- set up --------------------------------------------------------------------
    def _reset_common(self, model: Model, result: InversionResult) -> None:
        self.model = model
        self.fm = fm = forward_model(model)
        self.dt = float(result.t[1] - result.t[0])
        if abs(self.dt - self.options.ukf.sample_time) > 1e-12:
            raise FlexinvError("invalid_task", f"the result's sample time {self.dt} s differs "
                               f"from the filter's {self.options.ukf.sample_time} s")
        self.ind, self.dep = list(fm.partition.independent), list(fm.partition.dependent)
        self.n_i, self.n_a = fm.n_i, model.n_u
        self.uo = self.options.ukf
        self.n_z = 2 * self.n_i + (self.n_a if self.uo.disturbance else 0)
        self.n_y = model.sensors.size1_out(0) + model.sensors.size1_out(1)
        for name, value in self._references(result).items():
            setattr(self, name, value)
        self.n = result.t.shape[0]
        #: the splices whose sample is still to come: (sample, prepared), by sample
        self._switches: list[tuple[int, dict]] = []
        # UKF start: the feedforward's first state (the rig starts there, at rest)
        q0 = result.q[0]
        self.z = np.concatenate([q0[self.ind], result.qd[0, self.ind],
                                 np.zeros(self.n_z - 2 * self.n_i)])
        if self.options.initial_std is not None:
            std = np.asarray(self.options.initial_std, dtype=float)
        else:
            pos = np.array([5e-3 if k in model.elastic else 1e-3 for k in self.ind])
            std = np.concatenate([pos, np.full(self.n_i, 0.05),
                                  np.full(self.n_z - 2 * self.n_i, 5.0)])
        self.P = np.diag(std**2)
        self.q_hat = q0.copy()
        self.qd_hat = result.qd[0].copy()
        self.ds = np.zeros(self.n_a)  # setpoint state (deviation or total)
        self.dv = np.zeros(self.n_a)
        if self.options.integrate == "total":
            self.ds, self.dv = self.s_ff[0].copy(), self.v_ff[0].copy()
        self.u_prev: np.ndarray | None = None
        self.u_cmd = self.u_ff[0].copy()
        self.k_last = -1

    #: the per-sample references a replacement splices (arrays of shape (N, ...))
    _SPLICED = ("s_ff", "v_ff", "a_ff", "u_ff", "x_ff")

    def _references(self, result: InversionResult) -> dict[str, np.ndarray]:
        """The feedforward's per-sample references: actuator positions, velocities and
        accelerations (N, f_a), currents (N, f_a), the independent states (N, 2 f_i)."""
        act = self.model.actuated
        return {"s_ff": result.q[:, act], "v_ff": result.qd[:, act],
                "a_ff": result.qdd[:, act], "u_ff": result.u,
                "x_ff": np.hstack([result.q[:, self.ind], result.qd[:, self.ind]])}

    def prepare(self, new: InversionResult) -> dict:
        """The references of a replacement ``new`` (its sample 0 at the splice), computed
        before the splice without changing the controller (the LQR designs its gain
        schedule here, which may take seconds)."""
        dt = float(new.t[1] - new.t[0])
        if abs(dt - self.dt) > 1e-12:
            raise FlexinvError("invalid_task", f"the replacement's sample time {dt} s differs "
                               f"from the running result's {self.dt} s")
        return self._references(new)

    def splice(self, prepared: dict, k: int) -> None:
        """Follow the prepared replacement from sample ``k`` on: the references of samples
        k.. are the replacement's; the estimator (state, covariance, the previous current)
        and the setpoint integrator keep their states, so the setpoints continue from
        where they are (the replacement starts in the running result's state at k). The
        references a sample needs before k are unchanged; anything else a controller
        switches (the LQR's gain schedule) switches at sample k."""
        for name in self._SPLICED:
            setattr(self, name, np.concatenate([getattr(self, name)[:k], prepared[name]]))
        self.n = k + prepared["s_ff"].shape[0]
        # a later splice replaces the samples of an earlier one from its own sample on
        self._switches = [sw for sw in self._switches if sw[0] < k] + [(int(k), prepared)]

    def _switched(self, k: int) -> dict | None:
        """The newest prepared replacement whose splice sample ``k`` has reached (None:
        none since the last call)."""
        reached = [sw for sw in self._switches if sw[0] <= k]
        if not reached:
            return None
        self._switches = self._switches[len(reached):]
        return reached[-1][1]

    def _ukf_packed(self, m: Measurement) -> np.ndarray:
        cur = np.asarray(m.currents, dtype=float)
        u_in = cur if self.u_prev is None else 0.5 * (cur + self.u_prev)
        self.u_prev = cur
        return np.concatenate([self.z, self.P.ravel(order="F"), u_in, m.encoders,
                               m.curvatures, self.q_hat[self.dep]])

    def _store_ukf(self, out: np.ndarray) -> int:
        """Unpack the filter part of a packed output; returns the offset after it."""
        nz, nq = self.n_z, self.model.n_q
        k = 0
        self.z = out[k:k + nz].copy()
        k += nz
        self.P = out[k:k + nz * nz].reshape(nz, nz, order="F").copy()
        k += nz * nz
        self.q_hat = out[k:k + nq].copy()
        k += nq
        self.qd_hat = out[k:k + nq].copy()
        k += nq + self.n_y  # innovation
        return k

    def _setpoint(self, k: int, kk: int, a: np.ndarray, u: np.ndarray) -> Setpoint:
        """Setpoint of sample k from the integrator state, then one forward-Euler step."""
        if self.options.integrate == "feedforward":
            return Setpoint(k, self.s_ff[kk].copy(), self.v_ff[kk].copy(), u)
        if self.options.integrate == "deviation":
            sp = Setpoint(k, self.s_ff[kk] + self.ds, self.v_ff[kk] + self.dv, u)
            da = a - self.a_ff[kk]
        else:
            sp = Setpoint(k, self.ds.copy(), self.dv.copy(), u)
            da = a
        self.ds = self.ds + self.dt * self.dv
        self.dv = self.dv + self.dt * da
        return sp

    def estimate(self) -> np.ndarray:
        """The current estimate [q_i, q_i'] (forward model's order), shape (2 f_i,)."""
        return self.z[:2 * self.n_i].copy()

    def estimate_chain(self) -> tuple[np.ndarray, np.ndarray]:
        """The current estimate in chain coordinates (q, q'), shapes (f,)."""
        return self.q_hat.copy(), self.qd_hat.copy()


# --------------------------------------------------------------------------------------
# LQR
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _lqr_sample_function(model: Model, uo: UKFOptions) -> NativeFunction:
    """UKF step + Eq. 40 + Eq. 44 in one native function."""
    fm = forward_model(model)
    ukf = step_function(model, uo)
    ni, na, nq = fm.n_i, model.n_u, model.n_q
    nz = 2 * ni + (na if uo.disturbance else 0)
    ny = model.sensors.size1_out(0) + model.sensors.size1_out(1)
    z, P = MX.sym("z", nz), MX.sym("P", nz, nz)
    um, y, g = MX.sym("u_meas", na), MX.sym("y", ny), MX.sym("q_d_guess", fm.n_d)
    x_ff, u_ff, K = MX.sym("x_ff", 2 * ni), MX.sym("u_ff", na), MX.sym("K", na, 2 * ni)
    zn, Pn, q, qd, innov = ukf(z, P, um, y, g)
    u = u_ff - K @ (zn[:2 * ni] - x_ff)
    qdd = fm.accel_qr(q, qd, u, MX.zeros(nq))  # Eq. 44
    a = ca.vertcat(*[qdd[k] for k in model.actuated])
    fn = ca.Function("lqr_sample", [z, P, um, y, g, x_ff, u_ff, K],
                     [zn, Pn, q, qd, innov, u, a])
    return NativeFunction(fn)


@functools.lru_cache(maxsize=16)
def _schedule(model: Model, start: tuple[float, ...], end: tuple[float, ...],
              options: LQRDesignOptions) -> GainSchedule:
    return design_schedule(model, np.array(start), np.array(end), options)


class LQRController(_UKFController):
    """Feedforward + LQR on the model-inversion states (Fig. 8).

    Parameters
    ----------
    design : LQRDesignOptions, optional
        The gain-schedule design (101 rest poses, R = 1e-4 I, exact end-effector output).
    options : FeedbackOptions, optional

    Notes
    -----
    The schedule is designed in :meth:`reset` along the straight path between the
    result's first and last desired outputs (extended by ``design.extension``), cached per
    model and path. The gain is interpolated at the estimated slider gap.
    """

    name = "lqr"

    def __init__(self, design: LQRDesignOptions | None = None,
                 options: FeedbackOptions | None = None):
        super().__init__(options)
        self.design = design or LQRDesignOptions()

    def reset(self, model: Model, result: InversionResult) -> None:
        self._reset_common(model, result)
        rd = result.r_desired
        self._path_start = tuple(map(float, rd[0]))
        self.schedule = _schedule(model, self._path_start, tuple(map(float, rd[-1])),
                                  self.design)
        self._fn = _lqr_sample_function(model, self.uo)
        act = model.actuated
        self._gap_idx = [self.ind.index(a) for a in act]

    def prepare(self, new: InversionResult) -> dict:
        """As for every feedback controller, and the gain schedule of the run after the
        splice: along the path from the running result's first desired output to the
        replacement's last (what :meth:`reset` designs for the spliced result)."""
        prepared = super().prepare(new)
        prepared["schedule"] = _schedule(self.model, self._path_start,
                                         tuple(map(float, new.r_desired[-1])), self.design)
        return prepared

    def gain(self) -> np.ndarray:
        """The scheduled gain at the current estimate, shape (f_a, 2 f_i)."""
        if len(self._gap_idx) == 2:
            p = self.z[self._gap_idx[0]] - self.z[self._gap_idx[1]]
        else:
            p = 0.0
        return self.schedule.gain(p)

    def step(self, measurement: Measurement) -> Setpoint:
        k = measurement.k
        kk = min(max(k, 0), self.n - 1)
        switched = self._switched(k)
        if switched is not None:
            self.schedule = switched["schedule"]
        K = self.gain()
        packed = np.concatenate([self._ukf_packed(measurement), self.x_ff[kk], self.u_ff[kk],
                                 K.ravel(order="F")])
        out = self._fn(packed)
        j = self._store_ukf(out)
        na = self.n_a
        u = out[j:j + na].copy()
        a = out[j + na:j + 2 * na]
        self.u_cmd = u
        return self._setpoint(k, kk, a, u)


# --------------------------------------------------------------------------------------
# Feedback linearization
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def _fl_sample_function(model: Model, w: float, uo: UKFOptions) -> NativeFunction:
    """UKF step + Eqs. 24, 45, 46 in one native function."""
    fm = forward_model(model)
    ukf = step_function(model, uo)
    law = fl_law(model, w)
    ni, na, nr = fm.n_i, model.n_u, model.n_r
    nz = 2 * ni + (na if uo.disturbance else 0)
    ny = model.sensors.size1_out(0) + model.sensors.size1_out(1)
    z, P = MX.sym("z", nz), MX.sym("P", nz, nz)
    um, y, g = MX.sym("u_meas", na), MX.sym("y", ny), MX.sym("q_d_guess", fm.n_d)
    ref, gains = MX.sym("ref", 3 * nr), MX.sym("gains", 2)
    zn, Pn, q, qd, innov = ukf(z, P, um, y, g)
    u, _, qdd, r_re, _ = law(q, qd, ref[:nr], ref[nr:2 * nr], ref[2 * nr:], gains)
    a = ca.vertcat(*[qdd[k] for k in model.actuated])
    fn = ca.Function("fl_sample", [z, P, um, y, g, ref, gains],
                     [zn, Pn, q, qd, innov, u, a, r_re])
    return NativeFunction(fn)


class FLController(_UKFController):
    """Input-output feedback linearization of r_re(q; w) on the UKF state (Fig. 10).

    Parameters
    ----------
    w : float
        Output weight of the redefined output (Eq. 32); must keep the zero dynamics stable.
    P, D : float
        Gains of Eq. 45 [1/s^2, 1/s] (SI); default :data:`FL_GAINS` (the paper's are
        P = D = 10).
    options : FeedbackOptions, optional
    """

    name = "fl"

    def __init__(self, w: float = 0.75, P: float = FL_GAINS[0], D: float = FL_GAINS[1],
                 options: FeedbackOptions | None = None):
        super().__init__(options)
        if not 0.0 <= w <= 1.0:
            raise FlexinvError("invalid_task", f"w = {w} must lie in [0, 1]", "/w")
        self.w, self.P_gain, self.D_gain = float(w), float(P), float(D)
        self.r_re_last = np.zeros(0)

    _SPLICED = (*_UKFController._SPLICED, "ref")

    def _references(self, result: InversionResult) -> dict[str, np.ndarray]:
        """And ``ref``: r_re(q_ff; w) and its first two derivatives (N, 3 n_r)."""
        w_res = result.diagnostics.get("w")
        if w_res is not None and abs(float(w_res) - self.w) > 1e-12:
            log.warning("FL with w = %g streams a result computed for w = %g: its reference "
                        "r_re(q_ff; %g) is not the result's desired trajectory", self.w,
                        float(w_res), self.w)
        r, r1, r2 = output_derivatives(self.model, self.w, result.q, result.qd, result.qdd)
        return {**super()._references(result), "ref": np.hstack([r, r1, r2])}

    def reset(self, model: Model, result: InversionResult) -> None:
        self._reset_common(model, result)
        self._gains = np.array([self.P_gain, self.D_gain])
        self._fn = _fl_sample_function(model, self.w, self.uo)

    def step(self, measurement: Measurement) -> Setpoint:
        k = measurement.k
        kk = min(max(k, 0), self.n - 1)
        self._switched(k)  # FL switches nothing but its references, spliced already
        packed = np.concatenate([self._ukf_packed(measurement), self.ref[kk], self._gains])
        out = self._fn(packed)
        j = self._store_ukf(out)
        na = self.n_a
        u = out[j:j + na].copy()
        a = out[j + na:j + 2 * na]
        self.r_re_last = out[j + 2 * na:j + 2 * na + self.model.n_r]
        self.u_cmd = u
        return self._setpoint(k, kk, a, u)


def make_controller(name: str, *, w: float = 0.75, P: float = FL_GAINS[0],
                    D: float = FL_GAINS[1],
                    options: FeedbackOptions | None = None):
    """The controller of ``flexinv rig --controller ff|lqr|fl [--w --P --D]``."""
    from flexinv.client.controller import FeedforwardController

    if name == "ff":
        return FeedforwardController()
    if name == "lqr":
        return LQRController(options=options)
    if name == "fl":
        return FLController(w=w, P=P, D=D, options=options)
    raise FlexinvError("invalid_task", f"unknown controller {name!r}; known: ff, lqr, fl")

"""The simulated rig: forward dynamics of the solvers' model, drives, plant-only effects.

State: x_i = [q_i, q_i'] of the forward minimal form (``solvers/forward_model.py``; on the
robot q_i = [qe, s1, s2]), the dependent coordinates q_d (kept only as Newton's start),
the motor currents and the drive states (Kalman filter, PI integrators).

One sample (0.5 ms) is ONE compiled CasADi function (``solvers.codegen.compiled``): the
drive law of every motor (``plant_sim/drives.py``) on the sensor readings of t_k, then
``substeps`` classical RK4 steps of

    q_i'' = (J_c^T M J_c)^-1 J_c^T (f + B i + F - M theta_c'')     (forward_model.dynamics)
    L i'  = v - R i - kF s'                                        (motor electrics)

where q_d is restored from c(q_i, q_d) = 0 by Newton's method at every RK4 stage (Fig. 7),
so the position constraints hold to machine precision: there is no drift to correct. The
friction of each actuator, F = -Fc tanh(s'/v_eps) - dv s' in the units of its joint
(``plant_sim/effects.py``), enters each stage as the extra generalized force of
``dynamics``. Its stiffest time constant, m / (Fc / v_eps) = 0.67 ms for a 2 kg slider, is
resolved by the default 3 substeps (h = 0.167 ms, h lambda = 0.25; measured on the exact
line task with friction: 3 and 20 substeps differ by 2e-11 m in s and qe, 2 and 20 by
1e-10 m); where the effects leave v_eps open (a revolute joint's default) it is derived at
reset so that h lambda is at most 0.25 for the actuator's effective inertia m there.
Sensor quantisation and noise (seeded ``numpy.random.Generator``) are applied to the
outputs in numpy.

The payload is a plant-only effect: the plant integrates ``model.with_payload(kg)``, the
drives are designed on the nominal model.
"""

from __future__ import annotations

import functools
import json
import logging
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.plant_sim.driven_rig import DrivenRig
from flexinv.plant_sim.drives import (
    N_DRIVE_STATE,
    Bandwidths,
    DriveGains,
    actuator_inertias,
    drive_law,
    initial_drive_state,
    kalman_for,
    quantise,
)
from flexinv.plant_sim.effects import FRICTION_STEP_RATE, MIN_COULOMB_VELOCITY, PlantEffects
from flexinv.schemas.errors import FlexinvError
from flexinv.schemas.samples import Measurement
from flexinv.solvers.codegen import compiled
from flexinv.solvers.forward_model import ForwardModel, forward_model
from flexinv.solvers.integrators import rk4_step
from flexinv.solvers.inverse_model import assemble_coordinates
from flexinv.solvers.model import Model

log = logging.getLogger(__name__)
MX, SX = ca.MX, ca.SX

#: largest geometric constraint residual max |c(q)| of a sample [m]: Newton's method restores
#: q_d at every RK4 stage, so c holds to machine precision; a larger residual means it lost
#: the solution (the simulation diverged)
CONSTRAINT_TOL = 1e-6


@dataclass(frozen=True)
class _Layout:
    """Index slices of the flat input and output vectors of the sample function."""

    inputs: dict[str, slice]
    outputs: dict[str, slice]
    n_in: int
    n_out: int


def _slices(sizes: list[tuple[str, int]]) -> tuple[dict[str, slice], int]:
    out, k = {}, 0
    for name, n in sizes:
        out[name] = slice(k, k + n)
        k += n
    return out, k


def _key(model: Model) -> str:
    return json.dumps([model.name, model.parameters, model.payload,
                       model.options.to_document()], sort_keys=True)


@functools.lru_cache(maxsize=8)
def _sample_function_cached(key: str, ts: float, substeps: int) -> tuple[ca.Function, _Layout]:
    model = _MODELS[key]
    return _build_sample_function(model, forward_model(model), ts, substeps)


_MODELS: dict[str, Model] = {}


def sample_function(model: Model, ts: float, substeps: int) -> tuple[ca.Function, _Layout]:
    """The compiled one-sample function of ``model`` and its vector layout (cached)."""
    key = _key(model)
    _MODELS.setdefault(key, model)
    return _sample_function_cached(key, float(ts), int(substeps))


def _build_sample_function(model: Model, fm: ForwardModel, ts: float, substeps: int
                           ) -> tuple[ca.Function, _Layout]:
    part = fm.partition
    ind = list(part.independent)
    n_i, n_d, n_a, n_q = fm.n_i, fm.n_d, model.n_u, model.n_q
    act = model.actuated
    act_i = [ind.index(a) for a in act]  # actuated coordinates inside q_i
    kF = [float(model.B_const[act[j], j]) for j in range(n_a)]
    kal = kalman_for(PlantEffects(sample_time=ts))
    drive = drive_law(n_a, kF, kal, ts)

    # ---- one RK4 substep (SX)
    xi, qdep, cur = SX.sym("xi", 2 * n_i), SX.sym("qdep", n_d), SX.sym("i", n_a)
    # per actuator: Coulomb friction, viscous friction, smoothing velocity (in its units)
    volt, fric, elec = SX.sym("v", n_a), SX.sym("fric", 3 * n_a), SX.sym("elec", 3)
    Lw, Rw, on = elec[0], elec[1], elec[2]

    def stage(xc, _p):
        x, i = xc[:2 * n_i], xc[2 * n_i:]
        qi, qdi = x[:n_i], x[n_i:]
        q = assemble_coordinates(part, qi, fm.restore(qdep, qi))
        F = [SX(0)] * n_q
        sd = [qdi[k] for k in act_i]
        for j, a in enumerate(act):
            Fc, dv, veps = fric[3 * j], fric[3 * j + 1], fric[3 * j + 2]
            F[a] = -Fc * ca.tanh(sd[j] / veps) - dv * sd[j]
        _, qdd, _ = fm.dynamics(q, qdi, i, ca.vertcat(*F))
        di = ca.vertcat(*[on * (volt[j] - Rw * i[j] - kF[j] * sd[j]) / Lw for j in range(n_a)])
        return ca.vertcat(qdi, qdd[ind], di)

    xc_n = rk4_step(stage, ca.vertcat(xi, cur), ts / substeps)
    xi_n, cur_n = xc_n[:2 * n_i], xc_n[2 * n_i:]
    qdep_n = fm.restore(qdep, xi_n[:n_i])
    sub = ca.Function("plant_substep", [xi, qdep, cur, volt, fric, elec], [xi_n, qdep_n, cur_n])

    # ---- the sample (MX calling the SX pieces once per substep)
    n_g = int(model.sensors.size1_out(1))
    n_r, n_c = model.n_r, model.n_c
    inputs, n_in = _slices([("xi", 2 * n_i), ("qdep", n_d), ("i", n_a),
                            ("z", N_DRIVE_STATE * n_a), ("y", n_a), ("im", n_a),
                            ("sp", 3 * n_a), ("gains", 5 * n_a + 1), ("opt", 3),
                            ("fric", 3 * n_a), ("elec", 3), ("res", n_a),
                            ("noise", n_g + n_a)])
    outputs, n_out = _slices([("xi", 2 * n_i), ("qdep", n_d), ("i", n_a),
                              ("z", N_DRIVE_STATE * n_a), ("i_cmd", n_a), ("volt", n_a),
                              ("v_hat", n_a), ("q", n_q), ("qd", n_q), ("r", n_r),
                              ("enc", n_a), ("kappa", n_g), ("c", n_c), ("energy", 2),
                              ("enc_m", n_a), ("kappa_m", n_g), ("i_m", n_a)])
    u = MX.sym("in", n_in)
    g = {k: u[s] for k, s in inputs.items()}
    z_n, i_cmd, v_app, v_hat = drive(g["z"], g["y"], g["im"], g["sp"], g["gains"], g["opt"])
    e_on = g["elec"][2]
    x, qd_, i = g["xi"], g["qdep"], e_on * g["i"] + (1 - e_on) * i_cmd
    for _ in range(substeps):
        x, qd_, i = sub(x, qd_, i, v_app, g["fric"], g["elec"])
    q = assemble_coordinates(part, x[:n_i], qd_)
    qdot = fm.velocity(q, x[n_i:])
    enc, kappa = model.sensors(q)
    T, V = model.energy(q, qdot)
    res = g["res"]
    enc_m = ca.if_else(res > 0, ca.floor(enc / ca.fmax(res, 1e-300) + 0.5) * res, enc)
    noise = g["noise"]
    out = ca.vertcat(x, qd_, i, z_n, i_cmd, v_app, v_hat, q, qdot, model.r(q, 1.0), enc,
                     kappa, model.c(q), T, V, enc_m, kappa + noise[:n_g], i + noise[n_g:])
    fn = ca.Function(f"plant_sample_{model.name}", [u], [out], ["in"], ["out"])
    return compiled(fn), _Layout(inputs, outputs, n_in, n_out)


class Plant(DrivenRig):
    """The simulated rig of ``model`` with plant-only ``effects``.

    Parameters
    ----------
    model : Model
        The nominal model (the one the solvers invert and the drives are designed on).
    effects : PlantEffects
        Plant-only effects; ``effects.payload`` is added to the simulated model only.
    seed : int
        Seed of the sensor noise (``numpy.random.default_rng``).
    gains : DriveGains, optional
        Drive gains; default: designed at the pose of :meth:`reset` from ``bandwidths``.
    bandwidths : Bandwidths, optional
        Targets of the gain design.
    cascade : bool
        True (default): the drives' cascade runs. False: the setpoint's current is the
        motor current (no position, velocity or current loop; electrics must then be off):
        the open-loop mode of the energy test.

    Notes
    -----
    Call :meth:`reset` before :meth:`step`. ``step`` advances from t_k to t_{k+1} with the
    setpoint of sample k and the sensor readings of t_k (``self.sample``) and returns the
    readings of t_{k+1}.
    """

    def __init__(self, model: Model, effects: PlantEffects | None = None, seed: int = 0,
                 gains: DriveGains | None = None, bandwidths: Bandwidths | None = None,
                 cascade: bool = True):
        super().__init__(model, effects, seed, gains, bandwidths, cascade)
        e = self.effects
        self.model = model.with_payload(e.payload) if e.payload else model
        self.fm = forward_model(self.model)
        self.fn, self.layout = sample_function(self.model, e.sample_time, e.substeps)
        self._in = np.zeros(self.layout.n_in)
        self._out = np.zeros(self.layout.n_out)
        self._buf, self._eval = self.fn.buffer()
        self._buf.set_arg(0, memoryview(self._in))
        self._buf.set_res(0, memoryview(self._out))
        L = self.layout.inputs
        self._in[L["elec"]] = [e.L, e.R, 1.0 if e.electrics else 0.0]
        self._in[L["opt"]] = [1.0 if cascade else 0.0, e.v_max, 1.0 if e.electrics else 0.0]
        n_g = self.layout.outputs["kappa"].stop - self.layout.outputs["kappa"].start
        self._kappa_std, self._noise_std = self._sensor_noise_std(self.model, n_g)
        self._resolution = np.array([a.encoder_resolution for a in e.actuators])
        self._in[L["res"]] = self._resolution
        #: the smoothing velocity of each actuator's Coulomb friction in use (set at reset)
        self.coulomb_velocity = np.zeros(model.n_u)
        self._noise_block = np.zeros((0, self._noise_std.size))
        self._noise_k = 0
        self.sample: Measurement | None = None
        out_sl, n_a = self.layout.outputs, model.n_u
        sp = L["sp"]
        # the state block (xi, qdep, i, z) is contiguous and in the same order in both
        assert L["xi"].start == 0 and out_sl["xi"].start == 0
        assert L["z"].stop == out_sl["z"].stop
        self._sl = {
            "y": L["y"], "im": L["im"], "sp_s": slice(sp.start, sp.start + n_a),
            "sp_v": slice(sp.start + n_a, sp.start + 2 * n_a),
            "sp_i": slice(sp.start + 2 * n_a, sp.stop), "i_state": slice(0, L["z"].stop),
            "o_state": slice(0, out_sl["z"].stop), "noise": L["noise"],
            **{k: out_sl[k] for k in ("q", "qd", "enc", "r", "volt", "i_cmd", "enc_m",
                                      "kappa_m", "i_m", "c")}}

    # ------------------------------------------------------------------ state
    @property
    def q(self) -> np.ndarray:
        """True chain coordinates at t_k, (f,)."""
        return self._q.copy()

    @property
    def qd(self) -> np.ndarray:
        """True chain velocities at t_k, (f,)."""
        return self._qd.copy()

    @property
    def x_i(self) -> np.ndarray:
        """True minimal-form state [q_i, q_i'] at t_k, (2 f_i,)."""
        return self._in[self.layout.inputs["xi"]].copy()

    @property
    def drive_estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """The drives' own estimate (their Kalman filters) of the actuator positions [m] and
        velocities [m/s] at t_k, shapes (f_a,)."""
        z = self._in[self.layout.inputs["z"]]
        return z[0::N_DRIVE_STATE].copy(), z[1::N_DRIVE_STATE].copy()

    @property
    def currents(self) -> np.ndarray:
        return self._in[self.layout.inputs["i"]].copy()

    def energy(self) -> tuple[float, float]:
        """(T, V) of the true state at t_k [J]."""
        T, V = self.model.energy(self._q, self._qd)
        return float(T), float(V)

    def constraint_residual(self) -> float:
        """max |c(q)| of the true state at t_k [m]."""
        return float(np.abs(np.array(self.model.c(self._q))).max(initial=0.0))

    # ------------------------------------------------------------------ control
    def reset(self, q0: np.ndarray, qd_i0: np.ndarray | None = None,
              currents: np.ndarray | None = None, seed: int | None = None) -> Measurement:
        """Place the rig at chain coordinates ``q0`` (q_d restored from c = 0), at rest unless
        ``qd_i0`` (independent velocities) is given; returns the readings of t_0.

        The noise generator restarts from ``seed`` (default: the constructor's), so a run
        after ``reset`` is reproducible."""
        self._restart_noise(seed)
        fm, L = self.fm, self.layout.inputs
        q0 = np.asarray(q0, dtype=float).ravel()
        if q0.shape != (self.model.n_q,):
            raise FlexinvError("invalid_task", f"initial pose has {q0.size} coordinates, the "
                               f"model {self.model.name} has {self.model.n_q}")
        q_i, _ = fm.split(q0)
        q = fm.pose(q_i, q0)
        qd_i = np.zeros(fm.n_i) if qd_i0 is None else np.asarray(qd_i0, dtype=float)
        self.k = 0
        self._in[L["xi"]] = np.concatenate([q_i, qd_i])
        self._in[L["qdep"]] = fm.split(q)[1]
        self._in[L["i"]] = 0.0 if currents is None else currents
        self._in[L["gains"]] = self._gain_vector(q)
        self._in[L["fric"]] = self._friction_vector(q)
        self._q = q
        self._qd = np.array(fm.velocity(q, qd_i)).ravel()
        enc = np.array(self.model.sensors(q)[0]).ravel()
        self._in[L["z"]] = initial_drive_state(self.kalman, self._quantise(enc))
        kappa = np.array(self.model.sensors(q)[1]).ravel()
        r = np.array(self.model.r(q, 1.0)).ravel()
        n_a = self.model.n_u
        self._noise_block = np.zeros((0, self._noise_std.size))
        self._draw_noise()
        self.sample = self._readings(enc, kappa, self._in[L["i"]].copy(), r, q,
                                     np.zeros(n_a))
        self._draw_noise()
        return self.sample

    def step(self, position: np.ndarray, velocity: np.ndarray, current: np.ndarray
             ) -> Measurement:
        """Advance one sample with the setpoint (shapes (f_a,): m, m/s, A); returns the
        readings of t_{k+1}."""
        if self.sample is None:
            raise RuntimeError("Plant.reset() must be called before step()")
        sl, out, inp = self._sl, self._out, self._in
        s = self.sample
        inp[sl["y"]] = s.encoders
        inp[sl["im"]] = s.currents
        inp[sl["sp_s"]] = position
        inp[sl["sp_v"]] = velocity
        inp[sl["sp_i"]] = current
        self._eval()
        state = out[sl["o_state"]]
        if not math.isfinite(state.sum()):
            raise FlexinvError("solver_failed", f"the plant simulation diverged at "
                               f"t = {self.t:.4f} s: non-finite state")
        drift = float(np.abs(out[sl["c"]]).max(initial=0.0))
        if not drift <= CONSTRAINT_TOL:
            raise FlexinvError("solver_failed", f"the plant simulation diverged at "
                               f"t = {self.t:.4f} s: constraint residual {drift:.3g} m "
                               f"(tolerance {CONSTRAINT_TOL:g} m)")
        inp[sl["i_state"]] = state
        self.k += 1
        o = out.copy()
        self._q, self._qd = o[sl["q"]], o[sl["qd"]]
        self.sample = Measurement(self.k, self.k * self.effects.sample_time, o[sl["enc_m"]],
                                  o[sl["kappa_m"]], o[sl["i_m"]], o[sl["r"]], self._q,
                                  o[sl["volt"]])
        self._draw_noise()
        return self.sample

    # ------------------------------------------------------------------ sensors
    def _friction_vector(self, q: np.ndarray) -> np.ndarray:
        """[Fc, dv, v_eps] of every actuator at the reset pose ``q`` (Fc = dv = 0 with the
        friction off); a smoothing velocity the effects leave open is derived here
        (:class:`~flexinv.plant_sim.effects.ActuatorEffects`)."""
        e = self.effects
        h = e.sample_time / e.substeps
        inertia = None
        out = []
        for j, a in enumerate(e.actuators):
            v_eps = a.coulomb_velocity
            if v_eps is None:
                if inertia is None:
                    inertia = actuator_inertias(self.model, q, self.fm)
                v_eps = max(MIN_COULOMB_VELOCITY, a.coulomb * h / (FRICTION_STEP_RATE
                                                                   * inertia[j]))
            self.coulomb_velocity[j] = v_eps
            out += [a.coulomb, a.viscous, v_eps] if e.friction else [0.0, 0.0, v_eps]
        return np.array(out)

    def _quantise(self, enc: np.ndarray) -> np.ndarray:
        return quantise(enc, self._resolution)

    def _draw_noise(self) -> None:
        """Put the (pre-scaled) sensor noise of the next sample into the input vector; the
        seeded generator is drawn in blocks of 4096 samples."""
        if self._noise_k >= self._noise_block.shape[0]:
            self._noise_block = self._noise_std * self.rng.standard_normal(
                (4096, self._noise_std.size))
            self._noise_k = 0
        self._in[self._sl["noise"]] = self._noise_block[self._noise_k]
        self._noise_k += 1

    def _readings(self, enc, kappa, cur, r, q, volt) -> Measurement:
        """Readings of the reset pose (the sample function produces the later ones)."""
        n = self._in[self._sl["noise"]]
        n_g = kappa.size
        return Measurement(self.k, self.t, self._quantise(enc), kappa + n[:n_g],
                           cur + n[n_g:], r, q, volt)


# --------------------------------------------------------------------------------------
# Ideal actuators: prescribed slider motion (the physical meaning of the feedforward)
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _affine_accel(fm: ForwardModel) -> ca.Function:
    model = fm.model
    q, qdi = model.q_sym, SX.sym("qd_i", fm.n_i)
    u = SX.sym("u", model.n_u)
    _, qdd, _ = fm.dynamics(q, qdi, u, ca.DM.zeros(model.n_q))
    a0 = ca.substitute(qdd, u, ca.DM.zeros(model.n_u))
    return ca.Function("plant_affine_accel", [q, qdi], [a0, ca.jacobian(qdd, u)])


def simulate_prescribed(model: Model, t: np.ndarray, sdd: np.ndarray, q0: np.ndarray,
                        qd0: np.ndarray | None = None, substeps: int = 2) -> np.ndarray:
    """Ideal position-controlled actuators: the sliders follow the prescribed acceleration
    ``sdd`` (linear between samples) and the elastic coordinates respond freely.

    At every RK4 stage the input that realises the prescribed actuator accelerations is
    solved from the affine dependence q'' = a(q, q') + G(q, q') u of the forward model;
    the elastic accelerations follow from the same u.

    Parameters
    ----------
    t : (N,) sample times [s]; sdd : (N, f_a) actuator accelerations [m/s^2];
    q0 : (f,) initial chain coordinates; qd0 : (f,) initial chain velocities (default 0).

    Returns
    -------
    ndarray, (N, f)
        Chain coordinates at the sample times.
    """
    fm = forward_model(model)
    fn = _affine_accel(fm)
    ind = list(fm.partition.independent)
    act = model.actuated
    n_i = fm.n_i
    q = fm.pose(fm.split(q0)[0], np.asarray(q0, dtype=float))
    qd0 = np.zeros(model.n_q) if qd0 is None else np.asarray(qd0, dtype=float)
    x = np.concatenate([q[ind], qd0[ind]])

    def f(x, acc, guess):
        qq = fm.pose(x[:n_i], guess)
        a0, G = (np.array(m) for m in fn(qq, x[n_i:]))
        a0 = a0.ravel()
        u = np.linalg.solve(G[act, :], acc - a0[act])
        qdd = a0 + G @ u
        return np.concatenate([x[n_i:], qdd[ind]]), qq

    out = np.empty((len(t), model.n_q))
    out[0] = q
    for k in range(len(t) - 1):
        h = (t[k + 1] - t[k]) / substeps
        for m in range(substeps):
            a0, a1, a2 = (_lerp(sdd, k, (m + d) / substeps) for d in (0.0, 0.5, 1.0))
            k1, q = f(x, a0, q)
            k2, _ = f(x + h / 2 * k1, a1, q)
            k3, _ = f(x + h / 2 * k2, a1, q)
            k4, _ = f(x + h * k3, a2, q)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q = fm.pose(x[:n_i], q)
        out[k + 1] = q
    return out


def _lerp(a: np.ndarray, k: int, frac: float) -> np.ndarray:
    return a[k] + (a[k + 1] - a[k]) * frac

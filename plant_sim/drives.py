"""The rig's drives (paper Fig. 4): one cascade per motor at the sample time 0.5 ms.

Per motor j and sample k, with the encoder reading y_k, the measured current i_k and the
streamed setpoint (s_ff, v_ff, i_ff):

1. single-DOF Kalman filter (``flexinv.solvers.kalman``) on y_k: estimate (s^, v^, a^);
2. P position loop:   v_cmd = v_ff + Kpp (s_ff - s^)
3. PI velocity loop:  i_cmd = i_ff + Kpv (v_cmd - v^) + I_v,   I_v += Kiv Ts (v_cmd - v^)
   (i_cmd clipped to the model's current limit; conditional integration as anti-windup)
4. PI current loop:   v = Kpi (i_cmd - i_k) + I_i + kF v^,     I_i += Kii Ts (i_cmd - i_k)
   (kF v^ compensates the back-EMF; v saturated at +-v_max, conditional integration)
5. the voltage is held over the sample and drives the motor electrics
   L di/dt = v - R i - kF s' integrated inside the plant step.

Gains follow from target bandwidths (:meth:`DriveGains.design`, defaults in
:class:`Bandwidths`):

* current loop: discrete pole-zero cancellation of the exactly discretised R-L circuit
  (zero-order hold): with a = exp(-R Ts / L), the loop closes as a first-order discrete
  system with pole p = exp(-2 pi f_i Ts); Kpi = (1 - p) R / (1 - a), Kii = Kpi (1 - a)/Ts;
* velocity loop: Kpv = 2 pi f_v m_j / kF_j with m_j = kF_j / (d s_j'' / d i_j) the effective
  inertia of actuator j at the reference pose (from the forward model), integral zero at
  f_v / 4: Kiv = Kpv 2 pi f_v / 4;
* position loop: Kpp = 2 pi f_p.

With the defaults (f_i = 500 Hz, f_v = 60 Hz, f_p = 12 Hz) the step-response tests of
``tests/plant/test_plant_drives.py`` measure bandwidths within a factor 1.5 of these.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.plant_sim.effects import PRISMATIC_DEFAULTS, PlantEffects
from flexinv.solvers.forward_model import ForwardModel
from flexinv.solvers.kalman import KalmanOptions, SingleDofKalman

# the safe hold's deceleration and stop rule are one of the model's limits, checked by the
# solvers and the rig client alike: they live with the other limits
from flexinv.solvers.limits import HOLD_DECELERATION as HOLD_DECELERATION
from flexinv.solvers.limits import hold_stop_positions as hold_stop_positions
from flexinv.solvers.model import Model

#: the hold keeps the drives at the stop position this long before the run counts as done [s]
HOLD_SETTLE = 0.1
#: ... and the run counts as done only once the actuators themselves are slower than their
#: ``rest_speed`` (``plant_sim/effects.py``: 1e-2 m/s on a slider)
#: a plant still moving this long after its hold setpoint stopped is a fault [s] (the drives
#: did not bring it to rest: it was far from its setpoints when the hold began)
HOLD_REST_LIMIT = 1.0
#: a stream resuming after underruns is taken up again only this close to the hold
#: setpoint [m], [m/s] (about 5 samples of the ramp at speed); otherwise the hold latches,
#: since the jump back onto the trajectory would step the current command by Kpp Kpv ds +
#: Kpv dv (0.3 A + 1.9 A at these values on the reference rig)
RESUME_POSITION_TOL = 1e-4
RESUME_VELOCITY_TOL = 0.05

#: The drives' reaction sets the continuity tolerances of a setpoint stream (checked by the
#: rig client on a whole result and by the rig on every setpoint): a position step ds gives
#: a current-command step of about Kpp Kpv ds (2.9 kA/m on the reference rig), a velocity
#: step dv one of Kpv dv (38 A s/m). The solvers' results stay far below them (trapezoid
#: residuals ~2e-9 m and ~3e-6 m/s on the reference tasks; 2.2e-5 m and 0.045 m/s for the
#: current-saturated ``optimal`` line in 0.15 s, whose current jumps -6 A to 6 A).
#: position step per sample beyond the trapezoid of its velocities [m] (about 0.3 A)
POSITION_JUMP_TOL = 1e-4
#: velocity step per sample beyond the trapezoid of its accelerations [m/s] (about 3.8 A
#: for one sample: no larger than the current steps of that ``optimal`` result itself)
VELOCITY_JUMP_TOL = 0.1


@dataclass(frozen=True)
class Bandwidths:
    """Target closed-loop bandwidths of the cascade [Hz]."""

    current: float = 500.0
    velocity: float = 60.0
    position: float = 12.0


@dataclass(frozen=True)
class DriveGains:
    """Gains of the cascade, per motor (tuples of length f_a).

    Attributes
    ----------
    Kpp : tuple of float
        Position P gain [1/s].
    Kpv, Kiv : tuple of float
        Velocity PI gains [A s/m], [A/m].
    Kpi, Kii : tuple of float
        Current PI gains [V/A], [V/(A s)].
    i_max : float
        Current command limit [A] (the model's ``limits["current"]``).
    bandwidths : Bandwidths
        The targets the gains were designed for.
    """

    Kpp: tuple[float, ...]
    Kpv: tuple[float, ...]
    Kiv: tuple[float, ...]
    Kpi: tuple[float, ...]
    Kii: tuple[float, ...]
    i_max: float
    bandwidths: Bandwidths = Bandwidths()

    @classmethod
    def design(cls, model: Model, effects: PlantEffects, q_ref: np.ndarray,
               bandwidths: Bandwidths | None = None, fm: ForwardModel | None = None
               ) -> DriveGains:
        """Gains from the target bandwidths at the reference pose ``q_ref`` (chain coords).

        ``model`` is the nominal model (the drives do not know the payload).
        """
        bw = bandwidths or Bandwidths()
        ts = effects.sample_time
        n_a = model.n_u
        gain_s = actuator_authority(model, q_ref, fm)
        a = math.exp(-effects.R * ts / effects.L)
        p = math.exp(-2 * math.pi * bw.current * ts)
        kpi = (1 - p) * effects.R / (1 - a)
        wv = 2 * math.pi * bw.velocity
        kpv = [wv / g for g in gain_s]
        return cls(
            Kpp=tuple(2 * math.pi * bw.position for _ in range(n_a)),
            Kpv=tuple(kpv),
            Kiv=tuple(k * wv / 4 for k in kpv),
            Kpi=tuple(kpi for _ in range(n_a)),
            Kii=tuple(kpi * (1 - a) / ts for _ in range(n_a)),
            i_max=float(model.limits.get("current", 1e3)),
            bandwidths=bw,
        )

    def replace(self, **changes) -> DriveGains:
        return dataclasses.replace(self, **changes)

    def vector(self) -> np.ndarray:
        """The gains as the flat parameter block of the drive law: (5 f_a + 1,)."""
        return np.array([*self.Kpp, *self.Kpv, *self.Kiv, *self.Kpi, *self.Kii, self.i_max])


def actuator_authority(model: Model, q_ref: np.ndarray, fm: ForwardModel | None = None
                       ) -> list[float]:
    """The acceleration of each actuator per ampere of its motor at rest at the pose
    ``q_ref`` (chain coordinates), from the forward model [m/s^2/A, or rad/s^2/A].

    Raises
    ------
    ValueError
        A motor without positive authority on its actuator.
    """
    from flexinv.solvers.forward_model import forward_model

    fm = fm or forward_model(model)
    n_a = model.n_u
    act = model.actuated
    kF = [float(model.B_const[act[j], j]) for j in range(n_a)]
    q_ref = np.asarray(q_ref, dtype=float)
    qd_i = np.zeros(fm.n_i)
    zero_f = np.zeros(model.n_q)
    base = np.array(fm.dynamics(q_ref, qd_i, np.zeros(n_a), zero_f)[1]).ravel()
    gain_s = []
    for j in range(n_a):
        e = np.zeros(n_a)
        e[j] = 1.0
        qdd = np.array(fm.dynamics(q_ref, qd_i, e, zero_f)[1]).ravel()
        gain_s.append(float(qdd[act[j]] - base[act[j]]))  # m/s^2 per A
        if not gain_s[-1] > 0 or not kF[j] > 0:
            raise ValueError(f"motor {j} has no positive authority on its actuator")
    return gain_s


def actuator_inertias(model: Model, q_ref: np.ndarray, fm: ForwardModel | None = None
                      ) -> list[float]:
    """The effective inertia kF_j / (d s_j'' / d i_j) of each actuator at rest at ``q_ref``
    [kg, or kg m^2 on a revolute joint] (what the velocity loop is designed on)."""
    act = model.actuated
    return [float(model.B_const[act[j], j]) / g
            for j, g in enumerate(actuator_authority(model, q_ref, fm))]


def quantise(values: np.ndarray, resolution: np.ndarray) -> np.ndarray:
    """Encoder readings rounded to each encoder's ``resolution`` (0: exact), shapes (f_a,)."""
    values = np.asarray(values, dtype=float)
    res = np.broadcast_to(np.asarray(resolution, dtype=float), values.shape)
    out = values.copy()
    on = res > 0
    out[on] = np.round(values[on] / res[on]) * res[on]
    return out


#: drive state per motor: Kalman state (3), velocity integrator, current integrator
N_DRIVE_STATE = 5


def kalman_for(effects: PlantEffects) -> SingleDofKalman:
    """The drives' velocity filter for these effects (measurement noise from the encoder)."""
    res = effects.encoder_resolution
    if res is None:
        res = PRISMATIC_DEFAULTS["encoder_resolution"]
    std = res / math.sqrt(12.0) if res > 0 else 1e-7
    return SingleDofKalman(KalmanOptions(sample_time=effects.sample_time, measurement_std=std))


def drive_law(n_a: int, kF: list[float], kalman: SingleDofKalman, ts: float) -> ca.Function:
    """The cascade of every motor as one CasADi function (symbolic, compiled by the plant).

    Inputs: ``z`` (N_DRIVE_STATE f_a,) drive states (motor-major), ``y`` (f_a,) encoder
    readings [m], ``im`` (f_a,) measured currents [A], ``sp`` (3 f_a,) setpoint [positions,
    velocities, currents], ``gains`` (5 f_a + 1,) from :meth:`DriveGains.vector`, ``opt`` (3,)
    = [cascade on (0/1), v_max [V], electrics on (0/1)].

    Outputs: ``z_next``, ``i_cmd`` (f_a,) current command [A], ``volt`` (f_a,) applied voltage
    [V], ``v_hat`` (f_a,) velocity estimate [m/s].
    """
    SX = ca.SX
    z, y, im = SX.sym("z", N_DRIVE_STATE * n_a), SX.sym("y", n_a), SX.sym("im", n_a)
    sp, g, opt = SX.sym("sp", 3 * n_a), SX.sym("gains", 5 * n_a + 1), SX.sym("opt", 3)
    on, vmax = opt[0], opt[1]
    i_max = g[5 * n_a]
    z_next, i_cmds, volts, vhats = [], [], [], []
    for j in range(n_a):
        zj = z[N_DRIVE_STATE * j: N_DRIVE_STATE * (j + 1)]
        kpp, kpv, kiv = g[j], g[n_a + j], g[2 * n_a + j]
        kpi, kii = g[3 * n_a + j], g[4 * n_a + j]
        s_ff, v_ff, i_ff = sp[j], sp[n_a + j], sp[2 * n_a + j]
        x = kalman.step([zj[0], zj[1], zj[2]], y[j])
        s_hat, v_hat = x[0], x[1]
        v_cmd = v_ff + kpp * (s_ff - s_hat)
        ev = v_cmd - v_hat
        i_raw = i_ff + on * (kpv * ev + zj[3])
        i_cmd = ca.fmin(ca.fmax(i_raw, -i_max), i_max)
        iv_next = zj[3] + on * ca.if_else(i_raw == i_cmd, kiv * ts * ev, 0)
        ei = i_cmd - im[j]
        v_raw = kpi * ei + zj[4] + kF[j] * v_hat
        volt = ca.fmin(ca.fmax(v_raw, -vmax), vmax)
        ii_next = zj[4] + opt[2] * ca.if_else(v_raw == volt, kii * ts * ei, 0)
        z_next += [x[0], x[1], x[2], iv_next, ii_next]
        i_cmds.append(i_cmd)
        volts.append(volt)
        vhats.append(v_hat)
    return ca.Function("drive_law", [z, y, im, sp, g, opt],
                       [ca.vertcat(*z_next), ca.vertcat(*i_cmds), ca.vertcat(*volts),
                        ca.vertcat(*vhats)],
                       ["z", "y", "im", "sp", "gains", "opt"],
                       ["z_next", "i_cmd", "volt", "v_hat"])


def initial_drive_state(kalman: SingleDofKalman, positions: np.ndarray) -> np.ndarray:
    """Drive states at rest at the given actuator positions: (N_DRIVE_STATE f_a,)."""
    n_a = len(positions)
    z = np.zeros(N_DRIVE_STATE * n_a)
    for j in range(n_a):
        z[N_DRIVE_STATE * j] = positions[j]
    return z

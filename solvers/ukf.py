"""Unscented Kalman filter of the full state in independent coordinates (paper Sects. 4.1.2,
4.2; implementation in the spirit of the paper's ref. [25]).

State z = [q_i, q_i', d]: the forward model's independent coordinates (on the rig
q_i = [qe, s1, s2], Eq. 37) and velocities, optionally augmented by slow generalized forces
d on the actuated coordinates (random walk, [N]) that absorb friction and other actuator
disturbances the model does not know. The dependent coordinates are never part of the
state: every sigma point is mapped to chain coordinates by the Newton steps of
:class:`~flexinv.solvers.forward_model.ForwardModel` (Fig. 7, step 1), so every estimate
satisfies c(q) = 0 to Newton's tolerance, and q' by Eq. 33 (step 3).

Process model: classical RK4 over one sample of the forward minimal form (Eq. 35) with the
measured currents as input (held over the sample). Measurements: the model's sensors
(encoders and strain-gauge curvatures, ``Model.sensors``).

The whole filter step (sigma points from a symbolic Cholesky factor, propagation of the
2n+1 points through one ``Function.map``, second sigma set, measurement update) is one
CasADi function compiled to C (:func:`flexinv.solvers.codegen.compiled`): one call per
sample from Python.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.solvers import codegen
from flexinv.solvers.forward_model import ForwardModel, forward_model
from flexinv.solvers.integrators import rk4_step
from flexinv.solvers.inverse_model import assemble_coordinates
from flexinv.solvers.model import Model

SX, MX = ca.SX, ca.MX
log = logging.getLogger(__name__)


class NativeFunction:
    """A CasADi function called through ctypes: one packed input vector, one packed output.

    Calling a ``casadi.Function`` from Python costs tens of microseconds per call for the
    conversion of every argument (numpy -> DM -> numpy); the rig's per-sample budget is
    0.5 ms. This wrapper packs all inputs of ``fn`` (dense, column-major) into one float64
    vector and all outputs into another, compiles the wrapper with
    :func:`flexinv.solvers.codegen.compiled` (disk cache) and calls the generated C entry
    point directly on preallocated numpy buffers (about a microsecond of overhead).
    Without a C compiler it falls back to the interpreted function (same results).

    Parameters
    ----------
    fn : casadi.Function
        Any function whose inputs and outputs may be densified.

    Attributes
    ----------
    in_sizes, out_sizes : list of int
        Number of entries of each (dense) input and output, in order.
    """

    def __init__(self, fn: ca.Function):
        ins = [MX.sym(fn.name_in(i), fn.size_in(i)) for i in range(fn.n_in())]
        outs = fn(*ins)
        outs = [outs] if isinstance(outs, MX) else list(outs)
        self.in_sizes = [int(a.numel()) for a in ins]
        self.out_sizes = [int(o.numel()) for o in outs]
        self.out_shapes = [o.shape for o in outs]
        vin = MX.sym("packed_in", sum(self.in_sizes))
        parts, k = [], 0
        for a, n in zip(ins, self.in_sizes, strict=True):
            parts.append(ca.reshape(vin[k:k + n], a.shape[0], a.shape[1]))
            k += n
        vout = ca.vertcat(*[ca.vec(ca.densify(o)) for o in fn(*parts)] if fn.n_out() > 1
                          else [ca.vec(ca.densify(fn(*parts)))])
        self.fn = ca.Function(fn.name() + "_packed", [vin], [vout])
        self.n_in, self.n_out = int(vin.numel()), int(vout.numel())
        self._out = np.zeros(self.n_out)
        self._native = None
        if codegen.compile_enabled():
            codegen.compiled(self.fn)
            lib = codegen.cache_dir() / f"{self.fn.name()}_{codegen.function_key(self.fn)}.so"
            if lib.exists():
                self._bind(str(lib))
        if self._native is None:
            log.info("%s runs interpreted (no compiled library)", self.fn.name())

    def _bind(self, path: str) -> None:
        lib = ctypes.CDLL(path)
        name = self.fn.name()
        if getattr(lib, f"{name}_casadi_int_size")() != 8:
            return
        sz = [ctypes.c_longlong() for _ in range(4)]
        getattr(lib, f"{name}_work")(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sz)
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        self._arg = (ctypes.c_void_p * n_arg)()
        self._res = (ctypes.c_void_p * n_res)()
        self._res[0] = self._out.ctypes.data
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        getattr(lib, f"{name}_incref")()
        self._lib = lib  # keep the library loaded
        self._native = fn
        self._ptrs = (ctypes.addressof(self._arg), ctypes.addressof(self._res),
                      self._iw.ctypes.data, self._w.ctypes.data)

    @property
    def native(self) -> bool:
        """True when calls go to compiled C code."""
        return self._native is not None

    def __call__(self, packed: np.ndarray) -> np.ndarray:
        """Evaluate at the packed input (float64, C-contiguous, length ``n_in``).

        Returns
        -------
        ndarray, shape (n_out,)
            The packed outputs; a buffer reused by the next call (copy what you keep).
        """
        if self._native is None:
            self._out[:] = np.asarray(self.fn(packed)).ravel()
            return self._out
        x = np.ascontiguousarray(packed, dtype=float)
        self._arg[0] = x.ctypes.data
        if self._native(*self._ptrs, 0):
            raise RuntimeError(f"{self.fn.name()} failed")
        return self._out

    def unpack(self, out: np.ndarray) -> list[np.ndarray]:
        """Split a packed output into arrays of the original shapes (column-major)."""
        res, k = [], 0
        for n, shp in zip(self.out_sizes, self.out_shapes, strict=True):
            res.append(out[k:k + n].reshape(shp, order="F") if shp[1] > 1 else out[k:k + n])
            k += n
        return res


@dataclass(frozen=True)
class UKFOptions:
    """Tuning of :class:`UKF`; noise levels are standard deviations or square roots of
    power spectral densities (PSD) of continuous white noise."""

    sample_time: float = 5e-4
    """Filter sample time [s] (the rig's 0.5 ms)."""

    encoder_std: float = 1e-6
    """Encoder noise [m]; the rig's 1 um quantisation has std 0.29 um, taken larger (the
    filter is less sensitive to the unmodelled slider dynamics; tuned on the simulated rig)."""

    curvature_std_qe: float = 1e-4
    """Strain-gauge noise expressed as deflection [m]: gauge k has std
    sum_m |phi_m''(x_k)| * curvature_std_qe [1/m] over the modes m of its link
    (``Model.gauge_scales``; the plant's 1 % of a 10 mm range)."""

    curvature_std: float | None = None
    """Strain-gauge noise [1/m], the same for every gauge; overrides ``curvature_std_qe``."""

    elastic_accel_psd: float = 0.03
    """sqrt(PSD) of the unmodelled acceleration of the elastic coordinates [m/s^1.5]."""

    actuator_accel_psd: float = 0.1
    """sqrt(PSD) of the unmodelled acceleration of the actuated coordinates [m/s^1.5]."""

    disturbance: bool = True
    """Augment the state by actuator forces d (friction estimate)."""

    disturbance_psd: float = 100.0
    """sqrt(PSD) of the random walk of d [N/s^0.5]. The slider friction d absorbs is mostly
    Coulomb friction, which changes sign within a few ms at every velocity reversal (by
    2 Fc); a random walk follows a jump Delta within about (Delta / psd)^2 s, so 100 follows
    the reference rig's 6 N within 4 ms. A slow d (3) leaves the friction of a reversal in
    the acceleration of the sliders, the filter puts it into the elastic coordinate, and the
    feedback closes a limit cycle through the friction (LQR: 1 mm at 10 Hz at rest)."""

    alpha: float = 1.0
    """Spread of the sigma points (scaled unscented transform)."""

    beta: float = 2.0
    """Prior-distribution parameter of the covariance weight of the centre point."""

    kappa: float = 0.0
    """Secondary scaling parameter."""

    newton_iterations: int = 2
    """Newton steps for q_d per evaluation (from the previous estimate's q_d)."""


def _chol(P: SX) -> SX:
    """Lower Cholesky factor written with scalar SX operations (small n; codegen-friendly).

    Pivots below 1e-30 are clipped, so a slightly indefinite P (round-off) stays finite.
    """
    n = P.shape[0]
    L = SX.zeros(n, n)
    for j in range(n):
        s = P[j, j]
        for k in range(j):
            s -= L[j, k] ** 2
        ljj = ca.sqrt(ca.fmax(s, 1e-30))
        L[j, j] = ljj
        for i in range(j + 1, n):
            s = P[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / ljj
    return L


def _weights(n: int, o: UKFOptions) -> tuple[np.ndarray, np.ndarray, float]:
    lam = o.alpha**2 * (n + o.kappa) - n
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1 - o.alpha**2 + o.beta
    return wm, wc, math.sqrt(n + lam)


class UKF:
    """Unscented Kalman filter of z = [q_i, q_i', d] for ``model``.

    Parameters
    ----------
    model : Model
        The estimator's model (it does not know plant-only effects such as a payload).
    options : UKFOptions, optional

    Attributes
    ----------
    z : ndarray, shape (n_z,)
        Current estimate; ``n_z = 2 f_i (+ f_a)``.
    P : ndarray, shape (n_z, n_z)
        Its covariance.
    q, qd : ndarray, shape (f,)
        The estimate in chain coordinates (q on the constraint manifold, q' by Eq. 33).
    innovation : ndarray, shape (n_y,)
        y - y_predicted of the last update.
    """

    def __init__(self, model: Model, options: UKFOptions | None = None):
        self.model = model
        self.options = options or UKFOptions()
        self.fm: ForwardModel = forward_model(model)
        self.n_i = self.fm.n_i
        self.n_a = model.n_u
        self.n_z = 2 * self.n_i + (self.n_a if self.options.disturbance else 0)
        self.step_function = step_function(model, self.options)
        self._native = _native(self.step_function)
        self._wm, self._wc, _ = _weights(self.n_z, self.options)
        self.z = np.zeros(self.n_z)
        self.P = np.eye(self.n_z)
        self.q = np.zeros(model.n_q)
        self.qd = np.zeros(model.n_q)
        self.innovation = np.zeros(0)

    @property
    def x_i(self) -> np.ndarray:
        """[q_i; q_i'] of the estimate, shape (2 f_i,)."""
        return self.z[:2 * self.n_i]

    @property
    def disturbance(self) -> np.ndarray:
        """Estimated actuator forces d [N], shape (f_a,) (zeros without augmentation)."""
        return self.z[2 * self.n_i:] if self.options.disturbance else np.zeros(self.n_a)

    def reset(self, q0: np.ndarray, qd_i0: np.ndarray | None = None,
              std: np.ndarray | None = None) -> None:
        """Start from the chain pose q0 (its q_d is the Newton guess) and velocities qd_i0.

        Parameters
        ----------
        q0 : ndarray, shape (f,)
        qd_i0 : ndarray, shape (f_i,), optional (default zeros)
        std : ndarray, shape (n_z,), optional
            Initial standard deviations; default 5 mm / 1 mm for elastic / actuated
            positions, 0.05 m/s for velocities, 5 N for disturbances.
        """
        qi, _ = self.fm.split(q0)
        qd_i0 = np.zeros(self.n_i) if qd_i0 is None else np.asarray(qd_i0, dtype=float)
        self.z = np.concatenate([qi, qd_i0, np.zeros(self.n_z - 2 * self.n_i)])
        if std is None:
            ind = list(self.fm.partition.independent)
            pos = np.array([5e-3 if k in self.model.elastic else 1e-3 for k in ind])
            std = np.concatenate([pos, np.full(self.n_i, 0.05),
                                  np.full(self.n_z - 2 * self.n_i, 5.0)])
        self.P = np.diag(np.asarray(std, dtype=float) ** 2)
        self.q = self.fm.pose(qi, q0)
        self.qd = np.array(self.fm.velocity(self.q, qd_i0)).ravel()

    def step(self, y: np.ndarray, u: np.ndarray) -> None:
        """Predict over one sample with the currents u [A], then update with y.

        Parameters
        ----------
        y : ndarray, shape (n_y,)
            [encoders, curvatures] measured at the end of the sample [m, 1/m].
        u : ndarray, shape (f_a,)
            Currents applied during the sample [A].
        """
        dep = list(self.fm.partition.dependent)
        packed = np.concatenate([self.z, self.P.ravel(order="F"), u, y, self.q[dep]])
        z, P, q, qd, innov = self._native.unpack(self._native(packed).copy())
        self.z, self.P, self.q, self.qd, self.innovation = z, P, q, qd, innov


def noise_matrices(model: Model, fm: ForwardModel, o: UKFOptions
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Discrete process noise Q (n_z, n_z) and measurement noise R (n_y, n_y)."""
    ni, na = fm.n_i, model.n_u
    nz = 2 * ni + (na if o.disturbance else 0)
    dt = o.sample_time
    Q = np.zeros((nz, nz))
    for j, k in enumerate(fm.partition.independent):
        a = (o.elastic_accel_psd if k in model.elastic else o.actuator_accel_psd) ** 2
        Q[j, j] = a * dt**3 / 3
        Q[j, ni + j] = Q[ni + j, j] = a * dt**2 / 2
        Q[ni + j, ni + j] = a * dt
    if o.disturbance:
        Q[2 * ni:, 2 * ni:] = np.eye(na) * o.disturbance_psd**2 * dt
    n_enc = model.sensors.size1_out(0)
    n_curv = model.sensors.size1_out(1)
    # each gauge reads a linear combination of the elastic coordinates (several modes, several
    # links); its noise scales with its curvature per unit deflection, as the plant's does
    curv = (model.gauge_scales() * o.curvature_std_qe if o.curvature_std is None
            else np.full(n_curv, o.curvature_std))
    R = np.diag(np.concatenate([np.full(n_enc, o.encoder_std**2), np.asarray(curv) ** 2]))
    return Q, R


@functools.lru_cache(maxsize=8)
def _native(fn: ca.Function) -> NativeFunction:
    return NativeFunction(fn)


@functools.lru_cache(maxsize=8)
def step_function(model: Model, o: UKFOptions) -> ca.Function:
    """The filter step (z, P, u, y, q_d guess) -> (z+, P+, q+, q'+, innovation).

    An MX function (the sigma-point maps stay loops over one body); compose it into larger
    per-sample functions or wrap it in :class:`NativeFunction`.
    """
    fm = forward_model(model)
    ni, na, nq, nd = fm.n_i, model.n_u, model.n_q, fm.n_d
    nz = 2 * ni + (na if o.disturbance else 0)
    ny = model.sensors.size1_out(0) + model.sensors.size1_out(1)
    ind = list(fm.partition.independent)
    dt = o.sample_time
    Qd, Rm = noise_matrices(model, fm, o)

    # Newton steps for q_d from a guess (Fig. 7, step 1), as an SX function of q_i.
    qdep, qi = SX.sym("qdep", nd), SX.sym("qi", ni)
    qa = assemble_coordinates(fm.partition, qi, qdep)
    g = model.c(qa)
    newton = ca.Function("newton", [qdep, qi], [qdep - ca.solve(ca.jacobian(g, qdep), g)])

    def pose(guess, qi_):
        x = guess
        for _ in range(o.newton_iterations):
            x = newton(x, qi_)
        return assemble_coordinates(fm.partition, qi_, x)

    # one sigma point through one RK4 step
    z, u, gq = SX.sym("z", nz), SX.sym("u", na), SX.sym("gq", nd)
    F = SX.zeros(nq)
    if o.disturbance:
        for j, k in enumerate(model.actuated):
            F[k] = z[2 * ni + j]

    def rhs(x, _p):
        q = pose(gq, x[:ni])
        _, qdd, _ = fm.dynamics(q, x[ni:], u, F)
        return ca.vertcat(x[ni:], qdd[ind])

    xn = rk4_step(rhs, z[:2 * ni], dt)
    zn = ca.vertcat(xn, z[2 * ni:])
    f1 = ca.Function("ukf_process", [z, u, gq], [zn])
    enc, curv = model.sensors(pose(gq, z[:ni]))
    h1 = ca.Function("ukf_measure", [z, gq], [ca.vertcat(enc, curv)])
    npts = 2 * nz + 1
    fmap, hmap = f1.map(npts), h1.map(npts)

    wm, wc, c = _weights(nz, o)
    Wm, Wc = ca.DM(wm), ca.DM(np.diag(wc))

    # SX pieces: sigma points, moments, update (small dense algebra, all scalar ops)
    zs, Ps = SX.sym("z", nz), SX.sym("P", nz, nz)
    L = _chol(0.5 * (Ps + Ps.T))
    sig = ca.Function("ukf_sigma", [zs, Ps],
                      [ca.horzcat(zs, ca.repmat(zs, 1, nz) + c * L,
                                  ca.repmat(zs, 1, nz) - c * L)])
    Xs = SX.sym("X", nz, npts)
    zm = Xs @ Wm
    dX = Xs - ca.repmat(zm, 1, npts)
    moments = ca.Function("ukf_moments", [Xs], [zm, dX @ Wc @ dX.T + Qd])
    Ys, ym_, ys = SX.sym("Y", ny, npts), SX.sym("ym", ny), SX.sym("y", ny)
    X2s, zm2, Pm2 = SX.sym("X2", nz, npts), SX.sym("zm", nz), SX.sym("Pm", nz, nz)
    ym = Ys @ Wm
    dY = Ys - ca.repmat(ym, 1, npts)
    dX2 = X2s - ca.repmat(zm2, 1, npts)
    S = dY @ Wc @ dY.T + Rm
    Pxy = dX2 @ Wc @ dY.T
    Kg = ca.solve(S, Pxy.T).T
    innov = ys - ym
    zp = zm2 + Kg @ innov
    Pp = Pm2 - Kg @ S @ Kg.T
    update = ca.Function("ukf_update", [X2s, Ys, zm2, Pm2, ys],
                         [zp, 0.5 * (Pp + Pp.T), innov])
    del ym_

    # chain coordinates of the estimate
    zf, gf = SX.sym("zf", nz), SX.sym("gf", nd)
    qf = pose(gf, zf[:ni])
    chain = ca.Function("ukf_chain", [zf, gf], [qf, fm.velocity(qf, zf[ni:2 * ni])])

    # MX composition: the maps stay loops over one compiled body
    zM, PM, uM, yM, gM = (MX.sym(n, *s) for n, s in (
        ("z", (nz, 1)), ("P", (nz, nz)), ("u", (na, 1)), ("y", (ny, 1)), ("gq", (nd, 1))))
    X = sig(zM, PM)
    Xp = fmap(X, ca.repmat(uM, 1, npts), ca.repmat(gM, 1, npts))
    zmM, PmM = moments(Xp)
    X2 = sig(zmM, PmM)
    Y = hmap(X2, ca.repmat(gM, 1, npts))
    zpM, PpM, innM = update(X2, Y, zmM, PmM, yM)
    qM, qdM = chain(zpM, gM)
    step = ca.Function("ukf_step", [zM, PM, uM, yM, gM], [zpM, PpM, qM, qdM, innM],
                       ["z", "P", "u", "y", "q_d_guess"],
                       ["z_next", "P_next", "q", "qd", "innovation"])
    return step

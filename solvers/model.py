"""The generic model interface and the two built-in models (the reference rig's specification).

A model is data (parameters, limits) plus symbolic CasADi functions of the problem class of
the paper (Eqs. 2 and 4):

    M(q) q'' = f(q, q') + B(q) u + C(q)^T lambda,   c(q) = 0,   r_o(q; w) - r_d(t) = 0.

Each built-in model only writes down its kinematics and energies (kinetic energy T, elastic
potential V, modal damping, geometric constraints, output, sensors). :class:`Model` derives
the rest once: M is the Hessian of T with respect to q' and f follows from Lagrange's
equations, both by CasADi's algorithmic differentiation. The inverse solvers, the plant
simulator and the estimators all use this one object.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Mapping
from importlib import metadata, resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from flexinv.schemas import validation
from flexinv.schemas.errors import FlexinvError
from flexinv.schemas.model_source import document_digest, load_model_documents
from flexinv.solvers.mechanism import mechanism_kind
from flexinv.solvers.model_kind import (
    Kinematics,
    ModelDefinition,
    ModelKind,
    ModelOptions,
    ModelStructure,
    gauss_legendre,
    shortening_matrix,
    stiffening_energy,
)

SX = ca.SX


# --------------------------------------------------------------------------------------
# Built-in model 1: the flexible parallel robot (the reference rig's specification, Sect. 1)
# --------------------------------------------------------------------------------------

def robot_shape(p: Mapping[str, float]) -> tuple[Callable, Callable, Callable]:
    """phi, phi', phi'' of link 2's assumed mode on the reference rig: the static deflection
    shape, pinned at the joints A (x = 0) and L (x = lL), under a tip load (phi(l2) = 1).
    Functions of the material coordinate x [m] on [0, l2]."""
    lL, l2 = p["lL"], p["l2"]
    a = l2 - lL

    def phi(x):
        if x <= lL:
            return -x * (lL**2 - x**2) / (2 * a * lL * (lL + a))
        xi = x - lL
        return xi * (2 * a * lL + 3 * a * xi - xi**2) / (2 * a**2 * (lL + a))

    def dphi(x):
        if x <= lL:
            return -(lL**2 - 3 * x**2) / (2 * a * lL * (lL + a))
        xi = x - lL
        return (2 * a * lL + 6 * a * xi - 3 * xi**2) / (2 * a**2 * (lL + a))

    def ddphi(x):
        if x <= lL:
            return 6 * x / (2 * a * lL * (lL + a))
        xi = x - lL
        return (6 * a - 6 * xi) / (2 * a**2 * (lL + a))

    return phi, dphi, ddphi


def _robot_rotation(a1r: SX) -> SX:
    """R(a1r) of the reference rig's specification: rotation by a1r + pi."""
    c, s = ca.cos(a1r), ca.sin(a1r)
    return ca.vertcat(ca.horzcat(-c, s), ca.horzcat(-s, -c))


def _robot_kinematics(p: Mapping[str, Any], q: SX, qd: SX, w: SX, payload: float,
                      options: ModelOptions | None = None) -> Kinematics:
    options = options or ModelOptions()
    qe, s1, s2, a1, a2 = (q[i] for i in range(5))
    phi, dphi, ddphi = robot_shape(p)
    lL, l2, l1 = p["lL"], p["l2"], p["l1"]
    a = l2 - lL
    dphi0 = dphi(0.0)
    a1r = a1 - dphi0 * qe
    R = _robot_rotation(a1r)
    A = ca.vertcat(s1, 0)
    Bj = ca.vertcat(s2, 0)
    e1 = ca.vertcat(ca.cos(a2), ca.sin(a2))

    # The velocity of a material point is affine in its coordinates along the link:
    # v(x) = v0 + x v1 + phi(x) v2 on link 2 (and v0 + xi v1 on link 1). The kinetic energy
    # integral is therefore a quadratic form in (v0, v1, v2) with the exact moments
    # mu_ab = int b_a b_b dx of the basis b = (1, x, phi(x)); phi is cubic per piece, so
    # 5 Gauss-Legendre points per piece give them exactly. This is the same T as
    # integrating |v|^2 pointwise, with a much smaller expression graph.
    X, PHI = SX.sym("X"), SX.sym("PHI")

    def velocity_basis(point: SX, n: int) -> list[SX]:
        v = ca.jtimes(point, q, qd)
        v0 = ca.substitute(v, ca.vertcat(X, PHI), ca.DM.zeros(2))
        return [v0, ca.jacobian(v, X), ca.jacobian(v, PHI)][:n]

    def quadratic(mu: np.ndarray, vs: list[SX]) -> SX:
        return sum(mu[i, j] * ca.dot(vs[i], vs[j]) for i in range(len(vs))
                   for j in range(len(vs)))

    T = 0.5 * p["m_s1"] * qd[1] ** 2 + 0.5 * p["m_s2"] * qd[2] ** 2
    v1 = velocity_basis(Bj + X * e1, 2)
    mu1 = np.array([[l1, l1**2 / 2], [l1**2 / 2, l1**3 / 3]])
    T += 0.5 * p["rhoA1"] * quadratic(mu1, v1)
    vL = v1[0] + l1 * v1[1]
    T += 0.5 * p["m_L"] * ca.dot(vL, vL)
    mu2 = np.zeros((3, 3))
    int_dphi2 = 0.0
    for lo, hi in ((0.0, lL), (lL, l2)):
        xs, ws = gauss_legendre(lo, hi, 5)
        for x, wq in zip(xs, ws, strict=True):
            b = np.array([1.0, x, phi(x)])
            mu2 += wq * np.outer(b, b)
            int_dphi2 += wq * dphi(x) ** 2
    int_phi2 = mu2[2, 2]
    v2 = velocity_basis(A + R @ ca.vertcat(X, PHI * qe), 3)
    T += 0.5 * p["rhoA2"] * quadratic(mu2, v2)
    vE = v2[0] + l2 * v2[1] + v2[2]  # phi(l2) = 1
    T += 0.5 * (p["m_E"] + payload) * ca.dot(vE, vE)
    joint_L = ca.vertcat(lL, 0)
    if options.geometric_stiffening:
        breaks = (0.0, lL, l2)
        T += stiffening_energy(p["rhoA2"], phi, dphi, breaks, [(l2, p["m_E"] + payload)],
                               v2, R[:, 0], qe, lambda e: ca.jtimes(e, q, qd))
        joint_L = ca.vertcat(lL - shortening_matrix(dphi, breaks, lL)[0, 0] * qe**2, 0)

    ke = 3 * p["EI"] / (a**2 * (lL + a))
    m_e = p["rhoA2"] * int_phi2 + p["m_E"]  # nominal m_E: a payload leaves damping unchanged
    de = 2 * p["zeta"] * math.sqrt(ke * m_e)
    gamma = 0.5 * int_dphi2
    V = 0.5 * ke * qe**2

    B = np.zeros((5, 2))
    B[1, 0] = p["kF1"]
    B[2, 1] = p["kF2"]
    c = (Bj + l1 * e1) - (A + R @ joint_L)
    wq_e = w * qe
    r = A + R @ ca.vertcat(l2 - gamma * wq_e**2, wq_e)
    kappa = ca.vertcat(*[ddphi(float(xg)) * qe for xg in p["x_gauges"]])
    constants = {
        "phi_d0": dphi0, "gamma": gamma, "ke": ke, "m_e": m_e, "de": de,
        "int_phi2": int_phi2, "kappa_coeff": [ddphi(float(xg)) for xg in p["x_gauges"]],
        # locked sliders, chord frame fixed: the model's own end-effector mass counts here
        "f_bend_locked": math.sqrt(ke / (m_e + payload)) / (2 * math.pi),
    }
    return Kinematics(T, V, np.array([de, 0, 0, 0, 0.0]), B, c, r, ca.vertcat(s1, s2), kappa,
                      constants)


def _robot_ik_guess(p: Mapping[str, Any], r: np.ndarray) -> np.ndarray:
    """Closed-form inverse kinematics with qe = 0: a good start for the root finder."""
    x, y = float(r[0]), float(r[1])
    sa1 = -y / p["l2"]
    if not -1.0 < sa1 < 1.0:
        raise FlexinvError("outside_workspace",
                           f"end-effector y = {y:.6g} m is beyond the reach l2 = {p['l2']} m")
    a1 = math.asin(sa1)
    s1 = x + p["l2"] * math.cos(a1)
    Lx, Ly = s1 - p["lL"] * math.cos(a1), -p["lL"] * math.sin(a1)
    sa2 = Ly / p["l1"]
    if not -1.0 < sa2 < 1.0:
        raise FlexinvError("outside_workspace",
                           f"joint L at y = {Ly:.6g} m is beyond link 1 (l1 = {p['l1']} m)")
    a2 = math.asin(sa2)
    s2 = Lx - p["l1"] * math.cos(a2)
    return np.array([0.0, s1, s2, a1, a2])


# --------------------------------------------------------------------------------------
# Built-in model 2: the cart with a flexible beam (the reference rig's specification, Sect. 2)
# --------------------------------------------------------------------------------------

def _cart_kinematics(p: Mapping[str, Any], q: SX, qd: SX, w: SX, payload: float,
                     options: ModelOptions | None = None) -> Kinematics:
    options = options or ModelOptions()
    qe, s = q[0], q[1]
    ell = p["l"]

    def phi(x):
        return (3 * ell * x**2 - x**3) / (2 * ell**3)

    def dphi(x):
        return (6 * ell * x - 3 * x**2) / (2 * ell**3)

    def ddphi(x):
        return (6 * ell - 6 * x) / (2 * ell**3)

    T = 0.5 * p["m_s"] * qd[1] ** 2
    int_phi2 = 0.0
    for x, wq in zip(*gauss_legendre(0.0, ell, 4), strict=True):
        T += 0.5 * p["rhoA"] * wq * (qd[1] + phi(x) * qd[0]) ** 2
        int_phi2 += wq * phi(x) ** 2
    T += 0.5 * (p["m_tip"] + payload) * (qd[1] + qd[0]) ** 2
    if options.geometric_stiffening:
        # the beam stands on the cart normal to the rail: its axis is fixed, the basis of
        # its velocity field is (s', 0), (0, 0), (qe', 0)
        zero = SX.zeros(2)
        T += stiffening_energy(p["rhoA"], phi, dphi, (0.0, ell), [(ell, p["m_tip"] + payload)],
                               [ca.vertcat(qd[1], 0), zero, ca.vertcat(qd[0], 0)],
                               ca.DM([0.0, -1.0]), qe, lambda e: ca.jtimes(e, q, qd))
    ke = 3 * p["EI"] / ell**3
    m_e = p["rhoA"] * int_phi2 + p["m_tip"]
    de = 2 * p["zeta"] * math.sqrt(ke * m_e)
    B = np.array([[0.0], [p["kF"]]])
    kappa = ca.vertcat(*[ddphi(float(xg)) * qe for xg in p["x_gauges"]])
    constants = {"ke": ke, "m_e": m_e, "de": de, "int_phi2": int_phi2,
                 "kappa_coeff": [ddphi(float(xg)) for xg in p["x_gauges"]],
                 "f_bend_locked": math.sqrt(ke / (m_e + payload)) / (2 * math.pi)}
    return Kinematics(T, 0.5 * ke * qe**2, np.array([de, 0.0]), B, SX(0, 1),
                      ca.vertcat(s + w * qe), ca.vertcat(s), kappa, constants)


def _cart_ik_guess(p: Mapping[str, Any], r: np.ndarray) -> np.ndarray:
    return np.array([0.0, float(r[0])])


def _robot_check(p: Mapping[str, Any]) -> None:
    if p["lL"] >= p["l2"]:
        raise FlexinvError("invalid_task", f"parameter lL = {p['lL']} must be < l2 = {p['l2']}",
                           "/model/parameters/lL")
    for k, xg in enumerate(p["x_gauges"]):
        if not 0.0 <= xg <= p["l2"]:
            raise FlexinvError("invalid_task",
                               f"parameter x_gauges[{k}] = {xg} lies outside link 2 [0, {p['l2']}]",
                               f"/model/parameters/x_gauges/{k}")


def _cart_check(p: Mapping[str, Any]) -> None:
    for k, xg in enumerate(p["x_gauges"]):
        if not 0.0 <= xg <= p["l"]:
            raise FlexinvError("invalid_task",
                               f"parameter x_gauges[{k}] = {xg} lies outside the beam "
                               f"[0, {p['l']}]",
                               f"/model/parameters/x_gauges/{k}")


def _rigid_kind(kind: ModelKind) -> ModelKind:
    """A model kind with the elastic coordinates of ``kind`` held at zero and removed."""
    st = kind.structure
    keep = [k for k, n in enumerate(st.q) if n not in st.elastic]
    n_full = len(st.q)

    def embed(x: SX) -> SX:
        parts = [SX(0)] * n_full
        for j, k in enumerate(keep):
            parts[k] = x[j]
        return ca.vertcat(*parts)

    def kinematics(p, q, qd, w, payload, options):
        # Velocities are built by differentiation in the full symbols, then q_e = 0 is
        # substituted (derivatives and substitution commute for the kept coordinates).
        qf, qdf = SX.sym("qf", n_full), SX.sym("qdf", n_full)
        k = kind.kinematics(p, qf, qdf, w, payload, options)
        exprs = ca.substitute([k.T, k.V, k.c, k.r, k.encoders, k.curvatures], [qf, qdf],
                              [embed(q), embed(qd)])
        return Kinematics(exprs[0], exprs[1], k.damping[keep], k.B[keep, :], exprs[2],
                          exprs[3], exprs[4], exprs[5], k.constants)

    structure = ModelStructure(
        q=tuple(st.q[k] for k in keep), u=st.u, r=st.r, actuated=st.actuated, elastic=(),
        independent_inverse=(), independent_forward=st.actuated)
    return ModelKind(structure, kinematics, lambda p, r: kind.ik_guess(p, r)[keep],
                     kind.positive, kind.nonnegative, kind.check, kind.actuators)


MODEL_KINDS: dict[str, ModelKind] = {
    "flexible_parallel_robot": ModelKind(
        ModelStructure(q=("qe", "s1", "s2", "a1", "a2"), u=("i1", "i2"), r=("x", "y"),
                       actuated=("s1", "s2"), elastic=("qe",), independent_inverse=("qe",),
                       independent_forward=("qe", "s1", "s2")),
        _robot_kinematics, _robot_ik_guess,
        positive=("m_s1", "m_s2", "l1", "rhoA1", "lL", "l2", "rhoA2", "EI", "kF1", "kF2"),
        nonnegative=("m_L", "m_E", "zeta"), check=_robot_check),
    "cart_flexible_beam": ModelKind(
        ModelStructure(q=("qe", "s"), u=("i",), r=("x",), actuated=("s",), elastic=("qe",),
                       independent_inverse=("qe",), independent_forward=("qe", "s")),
        _cart_kinematics, _cart_ik_guess,
        positive=("m_s", "l", "rhoA", "EI", "kF"), nonnegative=("m_tip", "zeta"),
        check=_cart_check),
}


class Model:
    """A model of the problem class: parameters, limits and the CasADi functions of Eq. 2.

    Build one with :func:`load_model`. Functions (all ``casadi.Function``, DM in and out):

    ``M(q)`` (f, f) mass matrix; ``f(q, qd)`` (f,) generalized forces without inputs and
    multipliers; ``B(q)`` (f, f_a); ``c(q)`` (n_c,); ``C(q)`` (n_c, f) constraint Jacobian;
    ``r(q, w)`` (f_o,) output with redefinition weight w (w = 1: exact end-effector);
    ``H(q, w)`` (f_o, f); ``energy(q, qd)`` -> (T, V); ``sensors(q)`` -> (encoders,
    curvatures).

    The symbols ``q``, ``qd``, ``w`` and the expressions (``M_expr``, ...) are exposed so that
    solvers can build larger graphs from the same definition.
    """

    def __init__(self, name: str, kind: ModelKind, parameters: dict[str, Any],
                 limits: dict[str, Any], description: str = "", payload: float = 0.0,
                 drives: dict[str, list[float]] | None = None,
                 options: ModelOptions | None = None, *,
                 document: Mapping[str, Any] | None = None, origin: str = "document"):
        self.name = name
        self.kind = kind
        #: the model document it was loaded from (None: built directly from a kind)
        self.document = dict(document) if document is not None else None
        #: "builtin", "shipped", "installed" (loaded by name) or "document"
        self.origin = origin
        self.parameters = parameters
        self.limits = limits
        self.description = description
        self.payload = float(payload)
        #: the motors' windings {"R": [Ohm], "L": [H]}, one entry per input, or None
        self.drives = drives
        #: the kinematics options (a task's ``model.options``)
        self.options = options or ModelOptions()
        st = kind.structure
        self.structure = st
        self.q_names, self.u_names, self.r_names = list(st.q), list(st.u), list(st.r)
        self.n_q, self.n_u, self.n_r = len(st.q), len(st.u), len(st.r)
        self.actuated = [st.q.index(n) for n in st.actuated]
        self.elastic = [st.q.index(n) for n in st.elastic]
        #: per input, in the order of u: the joint it drives (``"prismatic"``: its coordinate
        #: in m, forces in N; ``"revolute"``: rad, N m) and the document's plant-only effects
        #: of that actuator (``plant_sim/effects.py``; empty: the defaults of its joint kind)
        self.actuators = (list(kind.actuators(parameters)) if kind.actuators is not None else
                          [{"joint": "prismatic", "effects": {}} for _ in st.u])

        q, qd, w = SX.sym("q", self.n_q), SX.sym("qd", self.n_q), SX.sym("w")
        kin = kind.kinematics(parameters, q, qd, w, self.payload, self.options)
        self.q_sym, self.qd_sym, self.w_sym = q, qd, w
        self.constants = {k: (float(v) if np.isscalar(v) else [float(x) for x in v])
                          for k, v in kin.constants.items()}
        self.n_c = int(kin.c.numel())
        self.D = np.diag(kin.damping)
        self.B_const = np.asarray(kin.B, dtype=float)

        # M from the Hessian of T in q'; f from Lagrange's equations:
        # d/dt(dT/dq') = M q'' + (d(M q')/dq) q', so f = dT/dq - (d(M q')/dq) q' - dV/dq - D q'.
        M = ca.hessian(kin.T, qd)[0]
        Mqd = M @ qd
        f = (ca.gradient(kin.T, q) - ca.jtimes(Mqd, q, qd) - ca.gradient(kin.V, q)
             - self.D @ qd)
        self.T_expr, self.V_expr = kin.T, kin.V
        self.M_expr, self.f_expr = ca.simplify(M), f
        self.c_expr = kin.c
        self.C_expr = ca.jacobian(kin.c, q) if self.n_c else SX(0, self.n_q)
        self.r_expr = kin.r
        self.H_expr = ca.jacobian(kin.r, q)

        self.M = ca.Function("M", [q], [self.M_expr], ["q"], ["M"])
        self.f = ca.Function("f", [q, qd], [f], ["q", "qd"], ["f"])
        self.B = ca.Function("B", [q], [ca.DM(self.B_const)], ["q"], ["B"])
        self.c = ca.Function("c", [q], [kin.c], ["q"], ["c"])
        self.C = ca.Function("C", [q], [self.C_expr], ["q"], ["C"])
        self.r = ca.Function("r", [q, w], [kin.r], ["q", "w"], ["r"])
        self.H = ca.Function("H", [q, w], [self.H_expr], ["q", "w"], ["H"])
        self.energy = ca.Function("energy", [q, qd], [kin.T, kin.V], ["q", "qd"], ["T", "V"])
        self._strain_map: np.ndarray | None = None
        self.sensors = ca.Function("sensors", [q], [kin.encoders, kin.curvatures], ["q"],
                                   ["encoders", "curvatures"])

    # ---------------------------------------------------------------- conveniences
    def strain_map(self) -> np.ndarray:
        """The strain gauges' curvatures as the linear map of the coordinates they are,
        kappa = G q (the elastic coordinates' shape curvatures phi_m''(x_k) at each gauge,
        zero for the rigid coordinates), shape (n_g, f) [1/m per unit of q]."""
        if self._strain_map is None:
            curv = self.sensors(self.q_sym)[1]
            G = ca.Function("strain_map", [self.q_sym], [ca.jacobian(curv, self.q_sym)])
            self._strain_map = np.array(G(np.zeros(self.n_q)), dtype=float).reshape(
                curv.numel(), self.n_q)
        return self._strain_map.copy()

    def gauge_scales(self) -> np.ndarray:
        """Each strain gauge's curvature per unit of elastic deflection, sum_m |phi_m''(x_k)|
        (row sums of |:meth:`strain_map`|), shape (n_g,) [1/m^2]: a gauge's range and noise
        are this times a deflection."""
        return np.abs(self.strain_map()).sum(axis=1)

    def index(self, names: list[str] | tuple[str, ...]) -> list[int]:
        """Indices of the named chain coordinates."""
        return [self.q_names.index(n) for n in names]

    def ik_guess(self, r: np.ndarray) -> np.ndarray:
        """A start for the inverse kinematics of output r with zero deformation, shape (f,)."""
        return self.kind.ik_guess(self.parameters, np.asarray(r, dtype=float))

    def rigid(self) -> Model:
        """The equivalent rigid model: the same mechanism with the elastic coordinates removed.

        Its kinematics are this model's with q_e = q_e' = 0 substituted, so M, f, c and r are
        the rigid sub-blocks of this model's at zero deformation (the reference rig's
        specification, Sect. 1).
        """
        if not self.elastic:
            return self
        return Model(self.name + "_rigid", _rigid_kind(self.kind), self.parameters, self.limits,
                     self.description, payload=self.payload, drives=self.drives,
                     options=self.options, document=self.document, origin=self.origin)

    def with_payload(self, payload: float) -> Model:
        """The same model with an extra end-effector mass [kg] (plant-only effect)."""
        return Model(self.name, self.kind, self.parameters, self.limits, self.description,
                     payload=payload, drives=self.drives, options=self.options,
                     document=self.document, origin=self.origin)

    def parameter_overrides(self) -> dict[str, Any]:
        """The parameters that differ from the model document of this model (a task's
        ``model.parameters``): enough to rebuild the same model elsewhere."""
        base = self.document["parameters"] if self.document is not None else {}
        return {k: v for k, v in self.parameters.items() if base.get(k) != v}

    def task_model(self) -> dict[str, Any]:
        """The ``model`` of a task that rebuilds this model: its name for a model loaded by
        name, else its document inline; with the parameter overrides and the kinematics
        options that differ from the defaults."""
        if self.origin == "document" and self.document is not None:
            spec = {"document": self.document, "parameters": self.parameter_overrides()}
        else:
            spec = {"name": self.name, "parameters": self.parameter_overrides()}
        if self.options.to_document():
            spec["options"] = self.options.to_document()
        return spec

    def describe(self) -> dict[str, Any]:
        """A JSON-able summary (``flexinv models NAME`` and ``GET /v1/models``)."""
        st = self.structure
        return {
            "name": self.name, "description": self.description,
            "parameters": self.parameters, "limits": self.limits, "drives": self.drives,
            "coordinates": list(st.q), "inputs": list(st.u), "outputs": list(st.r),
            "actuated": list(st.actuated), "elastic": list(st.elastic),
            "n_constraints": self.n_c,
            "constants": {k: v for k, v in self.constants.items()},
        }

    def __repr__(self) -> str:
        return f"Model({self.name!r}, f={self.n_q}, n_c={self.n_c}, f_a={self.n_u})"


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------

def builtin_model_names() -> list[str]:
    """Names of the models shipped in the package."""
    return sorted(MODEL_KINDS)


@functools.cache
def _mechanism_model_names() -> tuple[str, ...]:
    folder = resources.files("flexinv.solvers").joinpath("models")
    return tuple(sorted(entry.name[:-5] for entry in folder.iterdir()
                        if entry.name.endswith(".json") and entry.name[:-5] not in MODEL_KINDS))


def mechanism_model_names() -> list[str]:
    """Names of the mechanism documents shipped in the package (solvers/mechanism.py)."""
    return list(_mechanism_model_names())


def model_document(name: str) -> dict[str, Any]:
    """The shipped model file ``name`` (built-in or mechanism document) as parsed JSON,
    without building the model.

    Raises
    ------
    OSError
        If no such file is shipped.
    """
    if not isinstance(name, str) or not name.replace("_", "").isalnum():
        raise OSError(f"no shipped model file {name!r}")
    return builtin_document(name)


@functools.cache
def _builtin_text(name: str) -> str:
    path = resources.files("flexinv.solvers").joinpath("models", f"{name}.json")
    return path.read_text(encoding="utf-8")


def builtin_document(name: str) -> dict[str, Any]:
    """The model document shipped in the package under ``name`` (a new copy)."""
    return json.loads(_builtin_text(name))


#: the entry-point group of installed model classes
#: (:class:`~flexinv.solvers.model_kind.ModelDefinition`)
ENTRY_POINT_GROUP = "flexinv.models"


@functools.cache
def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)
            if ep.name not in MODEL_KINDS}


def installed_model_names() -> list[str]:
    """Names of the model classes installed packages register (group ``flexinv.models``;
    a name of a built-in is ignored)."""
    return sorted(_entry_points())


@functools.cache
def _installed(name: str) -> tuple[type[ModelDefinition], dict[str, Any], str]:
    """The class, its model document and its hash, of the installed model ``name``."""
    ep = _entry_points()[name]
    cls = ep.load()
    if not (isinstance(cls, type) and issubclass(cls, ModelDefinition)):
        raise TypeError(f"entry point {name} = {ep.value!r} of group {ENTRY_POINT_GROUP} is "
                        f"not a flexinv.solvers.model_kind.ModelDefinition subclass")
    doc = json.loads(json.dumps(dict(cls.document)))
    if doc.get("name") != name:
        raise TypeError(f"entry point {name} = {ep.value!r}: its document's name is "
                        f"{doc.get('name')!r}, not {name!r}")
    dist = ep.dist
    digest = document_digest({"document": doc, "entry_point": ep.value,
                              "version": dist.version if dist is not None else ""})
    return cls, doc, digest


def model_documents(folder: str | Path) -> dict[str, dict[str, Any]]:
    """The model documents ``folder/*.json`` by name (``--models DIR`` of ``flexinv serve``,
    ``solve``, ``batch`` and ``models``); a name of a built-in, shipped or installed model
    is refused (``invalid_task``)."""
    taken = set(builtin_model_names()) | set(mechanism_model_names()) | set(
        installed_model_names())
    return load_model_documents(folder, taken)


def installed_model_digest(name: str) -> str | None:
    """The hash (of its document, entry point and package version) of the installed model
    ``name``, part of its result ids; None if no package installs it."""
    return _installed(name)[2] if name in _entry_points() else None


#: a positive parameter's override may differ from the model file's value by at most this
#: factor either way: beyond it the numerics (mass matrix, zero dynamics, Newton scaling)
#: leave the range the solvers are tested in, and absurd values (1e300 kg) would come back
#: as numerical failures instead of a named refusal
MAX_OVERRIDE_RATIO = 1e3


def _check_parameters(kind: ModelKind, params: dict[str, Any], known: Mapping[str, Any]) -> None:
    for key, value in params.items():
        where = f"/model/parameters/{key}"
        if key not in known:
            raise FlexinvError("invalid_task",
                               f"unknown model parameter {key!r}; known: {sorted(known)}", where)
        ref = known[key]
        if isinstance(ref, list):
            if not isinstance(value, list) or not value:
                raise FlexinvError("invalid_task", f"parameter {key} must be a non-empty list "
                                   f"of numbers, got {value!r}", where)
            vals = value
        else:
            vals = [value]
        for v in vals:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise FlexinvError("invalid_task",
                                   f"parameter {key} must be a finite number, got {v!r}", where)
        if key in kind.positive and value <= 0:
            raise FlexinvError("invalid_task", f"parameter {key} = {value} must be > 0", where)
        if key in kind.positive and not isinstance(ref, list) and ref > 0 and not (
                ref / MAX_OVERRIDE_RATIO <= value <= ref * MAX_OVERRIDE_RATIO):
            raise FlexinvError(
                "invalid_task", f"parameter {key} = {value:.6g} is more than a factor "
                f"{MAX_OVERRIDE_RATIO:g} from the model's {ref:.6g}: an override describes a "
                f"variant of this rig, not another machine", where,
                {"value": value, "nominal": ref, "max_ratio": MAX_OVERRIDE_RATIO})
        if key in kind.nonnegative and value < 0:
            raise FlexinvError("invalid_task", f"parameter {key} = {value} must be >= 0", where)


def load_model(source: str | Path | Mapping[str, Any] = "flexible_parallel_robot",
               overrides: Mapping[str, Any] | None = None, payload: float = 0.0,
               options: ModelOptions | Mapping[str, Any] | None = None) -> Model:
    """Load a model by built-in name, from a parameter file, or from a parsed document.

    Parameters
    ----------
    source : str, Path or mapping
        A built-in name (:func:`builtin_model_names`), the path of a JSON parameter file in
        the format of ``schemas/model.schema.json``, or such a document already parsed.
        The document's ``name`` selects the model kind.
    overrides : mapping, optional
        Parameter values that replace the file's (per task). Unknown names and non-physical
        values raise :class:`FlexinvError` (``invalid_task`` or ``unknown_model``) naming
        the parameter.
    payload : float
        Extra end-effector mass [kg]; a plant-only effect, never part of a task's model.
    options : ModelOptions or mapping, optional
        The kinematics options (a task's ``model.options``, such as
        ``{"geometric_stiffening": True}``); default: the linear elastic model. Unknown
        names and non-boolean values raise :class:`FlexinvError` (``invalid_task``).

    Returns
    -------
    Model
    """
    origin, installed = "document", None
    if isinstance(source, Mapping):
        doc = dict(source)
    elif isinstance(source, Path) or (isinstance(source, str) and source.endswith(".json")):
        doc = json.loads(Path(source).read_text(encoding="utf-8"))
    elif source in MODEL_KINDS or source in mechanism_model_names():
        doc = builtin_document(source)
        origin = "builtin" if source in MODEL_KINDS else "shipped"
    elif source in _entry_points():
        installed, doc, _ = _installed(source)
        origin = "installed"
    else:
        raise FlexinvError("unknown_model", f"unknown model {source!r}; built-in models: "
                           f"{builtin_model_names()}, mechanism documents: "
                           f"{mechanism_model_names()}, installed: {installed_model_names()}",
                           "/model/name")
    _validate_model_document(doc)
    name = doc["name"]
    if installed is not None:
        kind = installed.kind()
    elif "mechanism" in doc:  # a declarative mechanism (solvers/mechanism.py)
        kind = mechanism_kind(doc)
    elif name not in MODEL_KINDS:
        raise FlexinvError("unknown_model", f"unknown model kind {name!r}; known: "
                           f"{builtin_model_names()}", "/model/name")
    else:
        kind = MODEL_KINDS[name]
    params = dict(doc["parameters"])
    _check_parameters(kind, params, params)
    if overrides:
        _check_parameters(kind, dict(overrides), params)
        params.update(overrides)
    kind.check(params)
    model = Model(name, kind, params, dict(doc.get("limits", {})), doc.get("description", ""),
                  payload=payload, options=ModelOptions.from_document(options), document=doc,
                  origin=origin)
    model.drives = _drives(doc, model)
    return model


def _drives(doc: Mapping[str, Any], model: Model) -> dict[str, list[float]] | None:
    """The motors' R and L: the document's ``drives`` block, or a mechanism's actuators."""
    if "drives" in doc:
        drives = {k: [float(x) for x in doc["drives"][k]] for k in ("R", "L")}
        for k, v in drives.items():
            if len(v) != model.n_u:
                raise FlexinvError("invalid_task", f"drives.{k} has {len(v)} entries for the "
                                   f"{model.n_u} inputs {model.u_names}", f"/drives/{k}")
        return drives
    R, L = model.constants.get("drive_R"), model.constants.get("drive_L")
    if R is not None and L is not None and min(R) > 0 and min(L) > 0:
        return {"R": list(R), "L": list(L)}
    return None


def _validate_model_document(doc: dict[str, Any]) -> None:
    """Validate against ``schemas/model.schema.json``."""
    validation.validate(doc, "model")

"""The building blocks of a model kind: what a concrete model writes down.

A model kind (a built-in of :mod:`flexinv.solvers.model`, a planar mechanism of
:mod:`flexinv.solvers.mechanism`, or an installed :class:`ModelDefinition`) gives its
names and coordinate partitions (:class:`ModelStructure`) and its kinematics and energies
(:class:`Kinematics`); the :class:`~flexinv.solvers.model.Model` derives M and f from them
(the paper, Eqs. 2 and 4).

The kinematics options (:class:`ModelOptions`) act here too, once for every model: with
``geometric_stiffening`` a flexible link's material points keep the second-order axial
shortening of the bent link (:func:`shortening_matrix`, :func:`stiffening_energy`), which
the linear elastic model of the paper (Sect. 3.1) leaves out.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError

SX = ca.SX

__all__ = ["Kinematics", "ModelDefinition", "ModelKind", "ModelOptions", "ModelStructure",
           "gauss_legendre", "shortening_matrix", "stiffening_energy"]

#: Gauss-Legendre points per polynomial piece of the stiffening terms: exact to degree 19
#: (shape functions of degree <= 5 give shortening functions of degree <= 9; their
#: products are the moments)
STIFFENING_QUADRATURE_POINTS = 10


def gauss_legendre(a: float, b: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of n-point Gauss-Legendre on [a, b] (exact to degree 2n - 1)."""
    x, wq = np.polynomial.legendre.leggauss(n)
    return 0.5 * (b - a) * x + 0.5 * (a + b), 0.5 * (b - a) * wq


@dataclass(frozen=True)
class ModelOptions:
    """Options of a model's kinematics: a task's ``model.options``.

    The default is the linear elastic model of the paper (Sect. 3.1), which every check
    value of the reference rig refers to.
    """

    geometric_stiffening: bool = False
    """True: the material point x of every flexible link sits at x - s(x) along the link's
    frame, s(x) = 1/2 int_0^x v'(xi)^2 dxi [m] the second-order axial shortening of the
    bent (inextensible) link, in the kinetic energy, the loop closures and the joints on
    the link (the output always keeps it). The axial inertial and constraint loads then
    stiffen the bending modes (geometric stiffening). It changes nothing at rest (qe = 0,
    no loads), so the rest poses and their zero dynamics are the linear model's."""

    @classmethod
    def from_document(cls, doc: Mapping[str, Any] | None,
                      path: str = "/model/options") -> ModelOptions:
        """The options of a document's ``model.options`` (None: the defaults).

        Raises
        ------
        FlexinvError
            ``invalid_task`` at ``path/NAME`` for an unknown name or a value that is not a
            boolean.
        """
        if doc is None:
            return cls()
        if isinstance(doc, ModelOptions):
            return doc
        if not isinstance(doc, Mapping):
            raise FlexinvError("invalid_task", f"model options must be an object, got "
                               f"{type(doc).__name__}", path)
        known = {f.name for f in fields(cls)}
        for key, value in doc.items():
            if key not in known:
                raise FlexinvError("invalid_task", f"unknown model option {key!r}; known: "
                                   f"{sorted(known)}", f"{path}/{key}")
            if not isinstance(value, bool):
                raise FlexinvError("invalid_task", f"model option {key} must be true or "
                                   f"false, got {value!r}", f"{path}/{key}")
        return cls(**dict(doc))

    def to_document(self) -> dict[str, Any]:
        """The options that differ from the defaults (a task's ``model.options``)."""
        default = ModelOptions()
        return {f.name: getattr(self, f.name) for f in fields(self)
                if getattr(self, f.name) != getattr(default, f.name)}


def shortening_matrix(dphi: Callable[[float], np.ndarray], breaks: Sequence[float],
                      x: float) -> np.ndarray:
    """G(x) = 1/2 int_0^x phi'(xi) phi'(xi)^T dxi of a link's shape functions, shape (n, n).

    The axial shortening of the material point x is s(x) = q_e^T G(x) q_e [m]. ``dphi``
    gives phi'(xi), shape (n,), polynomial on each piece [breaks[i], breaks[i + 1]]; the
    quadrature is exact per piece (:data:`STIFFENING_QUADRATURE_POINTS`).
    """
    n = np.atleast_1d(dphi(0.5 * (breaks[0] + breaks[1]))).size
    G = np.zeros((n, n))
    for lo, hi in zip(breaks[:-1], breaks[1:], strict=True):
        hi = min(hi, x)
        if hi <= lo:
            continue
        for xi, wq in zip(*gauss_legendre(lo, hi, STIFFENING_QUADRATURE_POINTS), strict=True):
            d = np.atleast_1d(dphi(xi))
            G += wq * np.outer(d, d)
    return 0.5 * G


def stiffening_energy(rhoA: float, phi: Callable[[float], np.ndarray],
                      dphi: Callable[[float], np.ndarray], breaks: Sequence[float],
                      point_masses: Sequence[tuple[float, float]], basis: Sequence[SX],
                      axis: SX, qe: SX, dt: Callable[[SX], SX]) -> SX:
    """The kinetic energy that the axial shortening adds to a flexible link [J].

    The link's material point x moves with v(x) = v0 + x v1 + sum_k phi_k(x) v2_k (the
    linear kinematics, ``basis`` = [v0, v1, v2_1, ..., v2_n], each SX (2,)) plus
    dv(x) = -d/dt(s(x) e1), s(x) = q_e^T G(x) q_e (:func:`shortening_matrix`), e1 =
    ``axis`` the frame's x axis. The added energy int (v . dv + |dv|^2 / 2) dm is a
    quadratic form in v_a and u_jk = -d/dt(q_j q_k e1) with the exact moments of the mass
    distribution (``rhoA`` [kg/m] on [breaks[0], breaks[-1]] and ``point_masses``
    ((x [m], m [kg]), ...)); its cross terms carry the geometric stiffening.

    Parameters
    ----------
    phi, dphi : callable
        phi(x), phi'(x), shape (n,), polynomial per piece of ``breaks``.
    qe : SX (n,)
        The link's modal coordinates [m].
    dt : callable
        The time derivative of an expression along the motion (``jtimes`` in q, q').
    """
    n = int(qe.numel())
    pairs = [(j, k) for j in range(n) for k in range(j, n)]
    u = [-dt(qe[j] * qe[k] * axis) for j, k in pairs]

    def coefficients(x: float) -> tuple[np.ndarray, np.ndarray]:
        G = shortening_matrix(dphi, breaks, x)
        b = np.concatenate([[1.0, x], np.atleast_1d(phi(x))])
        return b, np.array([G[j, k] * (1.0 if j == k else 2.0) for j, k in pairs])

    points = [(float(wq) * rhoA, float(x))
              for lo, hi in zip(breaks[:-1], breaks[1:], strict=True)
              for x, wq in zip(*gauss_legendre(lo, hi, STIFFENING_QUADRATURE_POINTS),
                               strict=True)]
    points += [(float(m), float(x)) for x, m in point_masses]
    cross = np.zeros((len(basis), len(pairs)))
    quad = np.zeros((len(pairs), len(pairs)))
    for m, x in points:
        b, g = coefficients(x)
        cross += m * np.outer(b, g)
        quad += m * np.outer(g, g)
    out = SX(0.0)
    for a in range(len(basis)):
        for p in range(len(pairs)):
            out += cross[a, p] * ca.dot(basis[a], u[p])
    for p in range(len(pairs)):
        for r in range(len(pairs)):
            out += 0.5 * quad[p, r] * ca.dot(u[p], u[r])
    return out


@dataclass(frozen=True)
class Kinematics:
    """What a concrete model writes down; :class:`Model` derives the dynamics from it.

    All expressions are CasADi SX in the symbols ``q``, ``qd`` (and ``w`` for the output).
    """

    T: SX  # kinetic energy [J]
    V: SX  # potential (elastic) energy [J]
    damping: np.ndarray  # (f,) diagonal of D in Rayleigh dissipation 0.5 q'^T D q' [N s/m]
    B: np.ndarray  # (f, f_a) input matrix (constant on both built-in models)
    c: SX  # (n_c,) geometric constraints [m]
    r: SX  # (f_o,) output r_o(q; w) [m]
    encoders: SX  # actuator positions measured by encoders [m]
    curvatures: SX  # strain-gauge curvatures [1/m]
    constants: dict[str, float]  # derived scalars (ke, m_e, de, gamma, ...)


@dataclass(frozen=True)
class ModelStructure:
    """Names and the coordinate partitions a model is used with."""

    q: tuple[str, ...]
    u: tuple[str, ...]
    r: tuple[str, ...]
    actuated: tuple[str, ...]  # coordinates driven by the inputs, in the order of u
    elastic: tuple[str, ...]  # coordinates removed in the equivalent rigid model
    independent_inverse: tuple[str, ...]  # q_i of the minimal-form inverse (Table 1, exact)
    independent_forward: tuple[str, ...]  # q_i of the forward minimal form (Eq. 37)


@dataclass(frozen=True)
class ModelKind:
    """A kind of model: its structure, kinematics, rest-pose guess and parameter checks
    (the built-ins of :mod:`flexinv.solvers.model`, or a mechanism document)."""

    structure: ModelStructure
    #: kinematics(parameters, q, qd, w, payload, options: ModelOptions) -> Kinematics
    kinematics: Callable[..., Kinematics]
    ik_guess: Callable[[Mapping[str, Any], np.ndarray], np.ndarray]
    positive: tuple[str, ...]  # parameters that must be > 0
    nonnegative: tuple[str, ...]
    check: Callable[[Mapping[str, Any]], None] = field(default=lambda p: None)
    #: actuators(parameters) -> one ``{"joint": "prismatic" | "revolute", "effects": {...}}``
    #: per input, in the order of u: the kind of joint each input drives (the units of its
    #: coordinate: m or rad) and the plant-only effects a document gives for it
    #: (``plant_sim/effects.py``); None: every input drives a prismatic joint (a slider), with
    #: no effects of its own
    actuators: Callable[[Mapping[str, Any]], tuple[dict[str, Any], ...]] | None = None


class ModelDefinition:
    """The base of a model class that an installed package registers under the entry-point
    group ``flexinv.models`` (for what a mechanism document cannot express).

    The entry point's name is the model's name; it loads the class. The class gives the
    model document (``schemas/model.schema.json`` without ``mechanism``: ``name`` equal to
    the entry point's, ``parameters``, ``limits``, ``description``), its structure and its
    kinematics as a built-in of :mod:`flexinv.solvers.model` does; every solver, the plant
    and the service use it as a built-in. The service never loads code from the network:
    a task can only name an installed class.

    Example (``pyproject.toml`` of the package)::

        [project.entry-points."flexinv.models"]
        lab_cart = "lab_models:LabCart"
    """

    #: the model document: name, description, parameters [SI], limits
    document: Mapping[str, Any] = {}
    #: names and coordinate partitions
    structure: ModelStructure
    #: parameters that must be > 0, and >= 0
    positive: tuple[str, ...] = ()
    nonnegative: tuple[str, ...] = ()

    @staticmethod
    def kinematics(p: Mapping[str, Any], q: SX, qd: SX, w: SX, payload: float) -> Kinematics:
        """T, V, damping, B, c, r, sensors and constants in the symbols q, qd, w."""
        raise NotImplementedError

    @staticmethod
    def ik_guess(p: Mapping[str, Any], r: np.ndarray) -> np.ndarray:
        """A start (f,) of the inverse kinematics of the output r [m]."""
        raise NotImplementedError

    @staticmethod
    def check(p: Mapping[str, Any]) -> None:
        """Raise ``FlexinvError`` (``invalid_task``) for inconsistent parameters."""

    @classmethod
    def kind(cls) -> ModelKind:
        """The model kind of this class.

        The class writes its own kinematics, so the kinematics options do not apply to it:
        ``geometric_stiffening`` is refused (``invalid_task``) rather than ignored.
        """
        def kinematics(p: Mapping[str, Any], q: SX, qd: SX, w: SX, payload: float,
                       options: ModelOptions | None = None) -> Kinematics:
            if options is not None and options.geometric_stiffening:
                raise FlexinvError("invalid_task", "geometric_stiffening is not available for "
                                   f"the installed model class {cls.__name__}: it writes its "
                                   "own kinematics", "/model/options/geometric_stiffening")
            return cls.kinematics(p, q, qd, w, payload)

        return ModelKind(cls.structure, kinematics, cls.ik_guess, tuple(cls.positive),
                         tuple(cls.nonnegative), cls.check)

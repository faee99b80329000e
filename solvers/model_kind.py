"""The building blocks of a model kind: what a concrete model writes down.

A model kind (a built-in of :mod:`flexinv.solvers.model`, a planar mechanism of
:mod:`flexinv.solvers.mechanism`, or an installed :class:`ModelDefinition`) gives its
names and coordinate partitions (:class:`ModelStructure`) and its kinematics and energies
(:class:`Kinematics`); the :class:`~flexinv.solvers.model.Model` derives M and f from them
(the paper, Eqs. 2 and 4).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

SX = ca.SX

__all__ = ["Kinematics", "ModelDefinition", "ModelKind", "ModelStructure", "gauss_legendre"]


def gauss_legendre(a: float, b: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of n-point Gauss-Legendre on [a, b] (exact to degree 2n - 1)."""
    x, wq = np.polynomial.legendre.leggauss(n)
    return 0.5 * (b - a) * x + 0.5 * (a + b), 0.5 * (b - a) * wq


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
    kinematics: Callable[..., Kinematics]
    ik_guess: Callable[[Mapping[str, Any], np.ndarray], np.ndarray]
    positive: tuple[str, ...]  # parameters that must be > 0
    nonnegative: tuple[str, ...]
    check: Callable[[Mapping[str, Any]], None] = field(default=lambda p: None)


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
        """The model kind of this class."""
        return ModelKind(cls.structure, cls.kinematics, cls.ik_guess, tuple(cls.positive),
                         tuple(cls.nonnegative), cls.check)

"""Shared fixtures of the foundation tests (models, inverse models, solved examples) and the
INDEPENDENT reference implementations the tests compare against.

The references are written from the reference rig's specification alone, in plain numpy: positions
of material points, their Jacobians by the complex-step method (exact to rounding), mass
matrices as integrals of rho J^T J by Gauss-Legendre quadrature, and the generalized forces
from Lagrange's equations by central differences of that mass matrix. Nothing here calls the
model's symbolic kinematics, so an error in ``solvers/model.py`` cannot cancel out.

Compilation of CasADi functions is left on (it is cached on disk in ~/.cache/flexinv).
"""

from __future__ import annotations

import copy
import functools
import json
import math
import signal
from importlib import resources
from types import SimpleNamespace

import numpy as np
import pytest

from flexinv.solvers.model import load_model

ROBOT, CART = "flexible_parallel_robot", "cart_flexible_beam"
EXAMPLES = ("line_rigid", "line_redefined", "line_exact", "cart_line_exact", "circle_exact")

# A test run started in the background by a non-interactive shell (a CI script's `cmd &`)
# inherits SIGINT ignored, and so would every process the tests start: the Ctrl-C tests
# would see no interrupt. The tests run as from a terminal, with SIGINT delivered; a handler
# of this process's own becomes the default disposition in the processes it starts.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


# --------------------------------------------------------------------------------------
# parameters straight from the shipped JSON (not through the loader)
# --------------------------------------------------------------------------------------

def raw_parameters(name: str) -> dict:
    path = resources.files("flexinv.solvers").joinpath("models", f"{name}.json")
    return json.loads(path.read_text(encoding="utf-8"))["parameters"]


@functools.cache
def _legendre_rule(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [-1, 1], computed once per n (read-only)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x.flags.writeable = w.flags.writeable = False
    return x, w


def _gl(a: float, b: float, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights of n points on [a, b]."""
    x, w = _legendre_rule(n)
    return 0.5 * (b - a) * x + 0.5 * (a + b), 0.5 * (b - a) * w


def _complex_step_jacobian(fun, q: np.ndarray, h: float = 1e-30) -> np.ndarray:
    """d fun / d q (fun: R^n -> R^k, complex-safe) by the complex step, exact to rounding."""
    q = np.asarray(q, dtype=float)
    cols = []
    for k in range(q.size):
        dq = np.zeros(q.size, dtype=complex)
        dq[k] = 1j * h
        cols.append(np.imag(np.asarray(fun(q + dq))) / h)
    return np.stack(cols, axis=-1)


class RobotReference:
    """The specification's Sect. 1, written out independently in numpy."""

    def __init__(self, p: dict, payload: float = 0.0):
        self.p = p
        self.payload = payload
        self.lL, self.l2, self.l1 = p["lL"], p["l2"], p["l1"]
        self.a = self.l2 - self.lL
        lL, a, l2 = self.lL, self.a, self.l2
        # independent scalar constants (closed forms and scipy-free quadrature of the spec)
        self.ke = 3 * p["EI"] / (a**2 * (lL + a))
        self.dphi0 = self.dphi(0.0)
        xs = np.concatenate([_gl(0, lL, 10)[0], _gl(lL, l2, 10)[0]])
        ws = np.concatenate([_gl(0, lL, 10)[1], _gl(lL, l2, 10)[1]])
        self.int_phi2 = float(np.sum(ws * self.phi(xs) ** 2))
        self.gamma = 0.5 * float(np.sum(ws * self.dphi(xs) ** 2))
        self.m_e = p["rhoA2"] * self.int_phi2 + p["m_E"]
        self.de = 2 * p["zeta"] * math.sqrt(self.ke * self.m_e)
        self.K = np.diag([self.ke, 0, 0, 0, 0])
        self.D = np.diag([self.de, 0, 0, 0, 0])
        self.B = np.zeros((5, 2))
        self.B[1, 0], self.B[2, 1] = p["kF1"], p["kF2"]
        self._nodes2 = (xs, ws)
        self._nodes1 = _gl(0.0, self.l1, 4)

    # shape function of the spec, vectorized in x
    def phi(self, x):
        x = np.asarray(x, dtype=float)
        lL, a = self.lL, self.a
        xi = x - lL
        return np.where(x <= lL, -x * (lL**2 - x**2) / (2 * a * lL * (lL + a)),
                        xi * (2 * a * lL + 3 * a * xi - xi**2) / (2 * a**2 * (lL + a)))

    def dphi(self, x, h: float = 1e-3):
        # 4th-order central difference of the spec's phi: exact for a cubic piece
        x = np.asarray(x, dtype=float)
        return (-self.phi(x + 2 * h) + 8 * self.phi(x + h) - 8 * self.phi(x - h)
                + self.phi(x - 2 * h)) / (12 * h)

    def ddphi(self, x, h: float = 1e-3):
        x = np.asarray(x, dtype=float)
        return (self.phi(x + h) - 2 * self.phi(x) + self.phi(x - h)) / h**2

    # kinematics (complex-safe)
    def _rot(self, a1r):
        c, s = np.cos(a1r), np.sin(a1r)
        return np.array([[-c, s], [-s, -c]])

    def point2(self, q, x):
        """Material point x of link 2 (linear elastic), shape (2,)."""
        qe, s1, _, a1, _ = q
        R = self._rot(a1 - self.dphi0 * qe)
        return np.array([s1, 0]) + R @ np.array([x, self.phi(x) * qe])

    def point1(self, q, xi):
        _, _, s2, _, a2 = q
        return np.array([s2, 0]) + xi * np.array([np.cos(a2), np.sin(a2)])

    def c(self, q):
        qe, s1, _, a1, _ = q
        R = self._rot(a1 - self.dphi0 * qe)
        return self.point1(q, self.l1) - (np.array([s1, 0]) + R @ np.array([self.lL, 0.0]))

    def r(self, q, w=1.0):
        qe, s1, _, a1, _ = q
        R = self._rot(a1 - self.dphi0 * qe)
        return np.array([s1, 0]) + R @ np.array([self.l2 - self.gamma * (w * qe) ** 2, w * qe])

    def M(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        p = self.p
        M = np.zeros((5, 5))
        M[1, 1] += p["m_s1"]
        M[2, 2] += p["m_s2"]
        for xi, wq in zip(*self._nodes1, strict=True):
            J = _complex_step_jacobian(lambda qq, xi=xi: self.point1(qq, xi), q)
            M += p["rhoA1"] * wq * J.T @ J
        J = _complex_step_jacobian(lambda qq: self.point1(qq, self.l1), q)
        M += p["m_L"] * J.T @ J
        for x, wq in zip(*self._nodes2, strict=True):
            J = _complex_step_jacobian(lambda qq, x=x: self.point2(qq, x), q)
            M += p["rhoA2"] * wq * J.T @ J
        J = self.J_tip(q)
        M += (p["m_E"] + self.payload) * J.T @ J
        return M

    def J_tip(self, q) -> np.ndarray:
        return _complex_step_jacobian(lambda qq: self.point2(qq, self.l2), np.asarray(q, float))

    def C(self, q) -> np.ndarray:
        return _complex_step_jacobian(self.c, np.asarray(q, float))

    def H(self, q, w=1.0) -> np.ndarray:
        return _complex_step_jacobian(lambda qq: self.r(qq, w), np.asarray(q, float))

    def T(self, q, qd) -> float:
        return 0.5 * float(qd @ self.M(q) @ qd)

    def f(self, q, qd, h: float = 1e-6) -> np.ndarray:
        """Lagrange: f = -(dM/dt) q' + dT/dq - K q - D q' (dM/dq_k by central differences)."""
        q, qd = np.asarray(q, float), np.asarray(qd, float)
        dM = []
        for k in range(5):
            e = np.zeros(5)
            e[k] = h
            dM.append((self.M(q + e) - self.M(q - e)) / (2 * h))
        Mdot = sum(qd[k] * dM[k] for k in range(5))
        dTdq = np.array([0.5 * qd @ dM[k] @ qd for k in range(5)])
        return -Mdot @ qd + dTdq - self.K @ q - self.D @ qd

    def rest_pose(self, r) -> np.ndarray:
        """Closed-form inverse kinematics with qe = 0 (spec Sect. 5, q0)."""
        x, y = r
        a1 = math.asin(-y / self.l2)
        s1 = x + self.l2 * math.cos(a1)
        Lx, Ly = s1 - self.lL * math.cos(a1), -self.lL * math.sin(a1)
        a2 = math.asin(Ly / self.l1)
        return np.array([0.0, s1, Lx - self.l1 * math.cos(a2), a1, a2])


class CartReference:
    """The specification's Sect. 2: everything is constant or linear."""

    def __init__(self, p: dict, payload: float = 0.0):
        self.p = p
        ell = p["l"]
        xs, ws = _gl(0.0, ell, 8)
        phi = (3 * ell * xs**2 - xs**3) / (2 * ell**3)
        m_tip = p["m_tip"] + payload
        self.M_ee = p["rhoA"] * float(ws @ phi**2) + m_tip
        self.M_es = p["rhoA"] * float(ws @ phi) + m_tip
        self.M_ss = p["m_s"] + p["rhoA"] * ell + m_tip
        self.ke = 3 * p["EI"] / ell**3
        m_e = p["rhoA"] * float(ws @ phi**2) + p["m_tip"]
        self.m_e = m_e
        self.de = 2 * p["zeta"] * math.sqrt(self.ke * m_e)
        self.kF = p["kF"]
        self.M = np.array([[self.M_ee, self.M_es], [self.M_es, self.M_ss]])

    def zero_dynamics_roots(self, w: float) -> np.ndarray:
        """Roots of (M_ee - w M_es) l^2 + de l + ke = 0 by the quadratic formula, sorted."""
        a, b, c = self.M_ee - w * self.M_es, self.de, self.ke
        disc = complex(b * b - 4 * a * c)
        s = np.sqrt(disc)
        return np.sort_complex(np.array([(-b + s) / (2 * a), (-b - s) / (2 * a)]))


# --------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def robot():
    return load_model(ROBOT)


@pytest.fixture(scope="session")
def cart():
    return load_model(CART)


@pytest.fixture(scope="session")
def robot_ref():
    return RobotReference(raw_parameters(ROBOT))


@pytest.fixture(scope="session")
def cart_ref():
    return CartReference(raw_parameters(CART))


@pytest.fixture(scope="session")
def references():
    return SimpleNamespace(Robot=RobotReference, Cart=CartReference, raw=raw_parameters,
                           jacobian=_complex_step_jacobian, gauss_legendre=_gl)


@functools.cache
def _example_document(name: str) -> str:
    path = resources.files("flexinv.client.examples").joinpath(f"{name}.json")
    return path.read_text(encoding="utf-8")


def example(name: str) -> dict:
    """A fresh copy of a shipped example task."""
    return copy.deepcopy(json.loads(_example_document(name)))


@functools.cache
def _solved(name: str, changes_json: str):
    from flexinv.solvers.tasks import solve_task

    doc = example(name)
    for key, value in json.loads(changes_json).items():
        target = doc
        *path, last = key.split("/")
        for part in path:
            target = target.setdefault(part, {})
        target[last] = value
    return solve_task(doc)


@pytest.fixture(scope="session")
def solve_example():
    """solve_example(name, **{"trajectory/duration": 0.1}) -> SolvedTask (cached)."""

    def run(name: str, changes: dict | None = None):
        return _solved(name, json.dumps(changes or {}, sort_keys=True))

    return run


@pytest.fixture(scope="session")
def example_doc():
    return example

"""The forward model in minimal form (paper Sect. 4.1.2, Eqs. 33 to 38 and 41 to 44, Fig. 7).

Without servo constraints the projections use only the geometric constraints: with q_i
the independent coordinates (on the rig [q_e, s1, s2], Eq. 37) and q_d the dependent ones,

    J_c = [I; -C_d^-1 C_i]                                   (Eq. 33)
    q_i'' = (J_c^T M J_c)^-1 J_c^T (f + B u + F - M theta_c'')  (Eqs. 35, 36)

where F are extra generalized forces (the plant's friction, say). Fig. 7: q_d follows from
c(q_i, q_d) = 0 by Newton's method, q_d' from c' = 0. The same functions serve the plant
simulator (integration of x_i = [q_i, q_i'], so the position constraints hold to Newton's
tolerance at every step: no drift), the LQR design (linearization, Eq. 38) and the
estimators. :meth:`ForwardModel.accel_qr` is Eq. 43/44: chain-coordinate accelerations
from currents by the QR decomposition of C^T, used to turn feedback currents into
actuator acceleration setpoints.
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import compiled, evaluate, pending
from flexinv.solvers.inverse_model import Partition, assemble_coordinates
from flexinv.solvers.model import Model
from flexinv.solvers.projections import HouseholderQR

SX = ca.SX


class ForwardModel:
    """Forward dynamics of ``model`` in the independent coordinates ``independent``.

    Functions (CasADi, built once):

    ``restore(q_d guess, q_i) -> q_d``: Newton steps on c = 0 (Fig. 7, step 1);
    ``velocity(q, qd_i) -> qd``: Eq. 33 (step 3);
    ``dynamics(q, qd_i, u, F) -> (qd, qdd, lambda)``: Eqs. 35, 36, 10 and the multipliers;
    ``accel_qr(q, qd, u) -> qdd``: Eqs. 42 to 44 in chain coordinates;
    ``output(q, w) -> r``: the model's output.
    """

    def __init__(self, model: Model, independent: tuple[str, ...] | None = None,
                 newton_iterations: int = 3):
        self.model = model
        self.partition = Partition.of(model, independent or model.structure.independent_forward)
        ind, dep = list(self.partition.independent), list(self.partition.dependent)
        self.n_i, self.n_d = len(ind), len(dep)
        if self.n_d != model.n_c:
            raise FlexinvError("invalid_task", f"{self.n_d} dependent coordinates for "
                               f"{model.n_c} constraints: the partition is not square")
        q, qd = model.q_sym, model.qd_sym
        u = SX.sym("u", model.n_u)
        F = SX.sym("F", model.n_q)
        M, f = model.M_expr, model.f_expr
        B = ca.DM(model.B_const)
        C = model.C_expr
        qd_i = SX.sym("qd_i", self.n_i)
        rhs_forces = f + B @ u + F
        if self.n_d:
            Ci, Cd = C[:, ind], C[:, dep]
            cdd = ca.jtimes(C @ qd, q, qd)
            Jc = assemble_coordinates(self.partition, SX.eye(self.n_i), -ca.solve(Cd, Ci))
            qd_full = assemble_coordinates(self.partition, qd_i, -ca.solve(Cd, Ci @ qd_i))
            theta = assemble_coordinates(self.partition, SX(self.n_i, 1), -ca.solve(Cd, cdd))
        else:
            cdd = SX(0, 1)
            Jc = SX.eye(model.n_q)
            qd_full = assemble_coordinates(self.partition, qd_i, SX(0, 1))
            theta = SX(model.n_q, 1)
        qdd_i = ca.solve(Jc.T @ M @ Jc, Jc.T @ (rhs_forces - M @ theta))
        qdd = Jc @ qdd_i + theta
        lam = (ca.solve(C @ ca.solve(M, C.T), -cdd - C @ ca.solve(M, rhs_forces))
               if self.n_d else SX(0, 1))
        self.velocity = ca.Function("fw_velocity", [q, qd_i], [qd_full], ["q", "qd_i"], ["qd"])
        dyn = ca.Function("fw_dyn_q", [q, qd, u, F], [qdd, lam])
        qdd_e, lam_e = dyn(q, qd_full, u, F)
        self.dynamics = ca.Function("fw_dynamics", [q, qd_i, u, F], [qd_full, qdd_e, lam_e],
                                    ["q", "qd_i", "u", "F"], ["qd", "qdd", "lambda"])
        # Eqs. 42 to 44: QR of C^T, chain coordinates.
        if self.n_d:
            qr = HouseholderQR(C.T)
            Jcq = qr.null_space()
            theta_q = -qr.range_solve_transposed(cdd)
            accel = Jcq @ ca.solve(Jcq.T @ M @ Jcq, Jcq.T @ (rhs_forces - M @ theta_q)) + theta_q
        else:
            accel = ca.solve(M, rhs_forces)
        self.accel_qr = ca.Function("fw_accel_qr", [q, qd, u, F], [accel],
                                    ["q", "qd", "u", "F"], ["qdd"])
        self.output = model.r
        # Newton steps for q_d (Fig. 7, step 1); callers check c afterwards.
        qdep, qi = SX.sym("q_d", self.n_d), SX.sym("q_i", self.n_i)
        qa = assemble_coordinates(self.partition, qi, qdep)
        if self.n_d:
            g = model.c(qa)
            step = ca.Function("fw_newton", [qdep, qi], [qdep - ca.solve(ca.jacobian(g, qdep), g)])
            x = qdep
            for _ in range(newton_iterations):
                x = step(x, qi)
        else:
            x = qdep
        self.restore = ca.Function("fw_restore", [qdep, qi], [x], ["q_d_guess", "q_i"], ["q_d"])
        self._fast: dict[str, ca.Function] = {}

    # ----------------------------------------------------------------- helpers
    def fast(self, name: str) -> ca.Function:
        """The named function compiled (disk cache) where a C compiler is available."""
        if name not in self._fast:
            fn = getattr(self, name)
            out = compiled(fn)
            if pending(fn):  # compiling in the background: ask again on the next call
                return out
            self._fast[name] = out
        return self._fast[name]

    def assemble(self, q_i: np.ndarray, q_d: np.ndarray) -> np.ndarray:
        q = np.empty(self.model.n_q)
        q[list(self.partition.independent)] = q_i
        q[list(self.partition.dependent)] = q_d
        return q

    def split(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q, dtype=float)
        return q[list(self.partition.independent)], q[list(self.partition.dependent)]

    def pose(self, q_i: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """Chain coordinates with independent part q_i; q_d from c = 0 starting at ``guess``
        (a full chain-coordinate vector), checked to 1e-12 m."""
        _, q_d = self.split(guess)
        for _ in range(8):  # each call is a few Newton steps; a far guess needs more
            # evaluate: straight from and into numpy memory (a simulation calls this at
            # every step of its integrator)
            q_d = evaluate(self.restore, q_d, q_i)[0].ravel()
            q = self.assemble(q_i, q_d)
            res = float(np.abs(evaluate(self.model.c, q)[0]).max(initial=0.0))
            if not np.isfinite(res) or res <= 1e-14:
                break
        if not np.isfinite(res) or res > 1e-12:
            raise FlexinvError("outside_workspace", f"the constraints c(q) = 0 have no solution "
                               f"near q_i = {np.asarray(q_i).tolist()} (residual {res:.3g})")
        return q

    def rhs(self, x_i: np.ndarray, u: np.ndarray, q_guess: np.ndarray,
            F: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """x_i' = f_i^fw(x_i, u) of Fig. 7 (numeric): returns (x_i', q)."""
        ni = self.n_i
        q = self.pose(x_i[:ni], q_guess)
        F = np.zeros(self.model.n_q) if F is None else F
        qdd = evaluate(self.dynamics, q, x_i[ni:], u, F)[1].ravel()
        return np.concatenate([x_i[ni:], qdd[list(self.partition.independent)]]), q

    def linearize(self, q_rest: np.ndarray, w: float = 1.0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A, B, C of Eq. 38 at the rest pose q_rest (zero velocity, zero input).

        The dependence of q_d on q_i is taken by the implicit-function theorem
        (dq_d/dq_i = -C_d^-1 C_i), so A, B, C are exact derivatives, not finite differences.

        Returns
        -------
        A : (2 f_i, 2 f_i); B : (2 f_i, f_a); C : (f_o, 2 f_i) for the output r(q; w).
        """
        fns = _linearization_functions(self)
        ind, dep = list(self.partition.independent), list(self.partition.dependent)
        q_rest = np.asarray(q_rest, dtype=float)
        Fx, Fd, Fu, gi, gd, Ri, Rd = (np.array(m) for m in fns(
            q_rest[ind], q_rest[dep], np.zeros(self.n_i), np.zeros(self.model.n_u), w))
        dqd = -np.linalg.solve(gd, gi) if self.n_d else np.zeros((0, self.n_i))
        dqd_dx = np.hstack([dqd, np.zeros((self.n_d, self.n_i))])
        A = Fx + Fd @ dqd_dx
        Cout = np.hstack([Ri + Rd @ dqd, np.zeros((self.model.n_r, self.n_i))])
        return A, Fu, Cout


@functools.lru_cache(maxsize=16)
def _linearization_functions(fm: ForwardModel) -> ca.Function:
    model = fm.model
    ni, nd = fm.n_i, fm.n_d
    ind = list(fm.partition.independent)
    qi, qdep, qdi = SX.sym("qi", ni), SX.sym("qdep", nd), SX.sym("qdi", ni)
    u, w = SX.sym("u", model.n_u), SX.sym("w")
    q = assemble_coordinates(fm.partition, qi, qdep)
    _, qdd, _ = fm.dynamics(q, qdi, u, ca.DM.zeros(model.n_q))
    F = ca.vertcat(qdi, qdd[ind])
    x = ca.vertcat(qi, qdi)
    g = model.c(q)
    r = model.r(q, w)
    return ca.Function("fw_linearization", [qi, qdep, qdi, u, w],
                       [ca.jacobian(F, x), ca.jacobian(F, qdep), ca.jacobian(F, u),
                        ca.jacobian(g, qi), ca.jacobian(g, qdep),
                        ca.jacobian(r, qi), ca.jacobian(r, qdep)])


@functools.lru_cache(maxsize=16)
def forward_model(model: Model) -> ForwardModel:
    """The forward model of ``model`` with its default partition, built once per process."""
    return ForwardModel(model)

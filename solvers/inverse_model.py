"""The inverse model with servo constraints (paper Eqs. 4 to 10, 21, 22 and 24).

:class:`InverseModel` holds, for one model and one output weight w, the CasADi functions
every inversion method is built from:

* ``residual(q, r_d)``: position-level constraints gamma = [c(q); r_o(q; w) - r_d] (Eq. 4);
* ``velocity(q, qd_i, r_d')``: dependent velocities by Eq. 7 / 9;
* ``accel_minimal(q, qd, r_d'')``: q'' by mixed coordinate partitioning (Eqs. 22 and 10);
* ``rhs_chain(q, qd, r_d', r_d'')``: the chain-coordinate ODE of the QR approach (Eq. 21);
* ``decoupling(q, qd, v)``: lambda and u from the extended decoupling matrix (Eq. 24).

:func:`inverse_model` is the per-process cache of them, :func:`continuation_poses` the
inverse kinematics along a sampled path.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import compiled, evaluate_map, pending
from flexinv.solvers.model import Model
from flexinv.solvers.projections import SINGULAR_COND, HouseholderQR

SX = ca.SX
log = logging.getLogger(__name__)

#: largest constraint residual accepted in a returned sample [m]
CONSTRAINT_TOL = 1e-10


@dataclass(frozen=True)
class Partition:
    """Independent and dependent coordinate indices of a manual partitioning."""

    independent: tuple[int, ...]
    dependent: tuple[int, ...]

    @classmethod
    def of(cls, model: Model, names: tuple[str, ...] | list[str]) -> Partition:
        ind = tuple(model.index(list(names)))
        return cls(ind, tuple(k for k in range(model.n_q) if k not in ind))


def _cond1(A: SX) -> SX:
    """1-norm condition number ||A||_1 ||A^-1||_1 of a square symbolic matrix."""
    Ainv = ca.solve(A, SX.eye(A.shape[0]))
    return ca.mmax(ca.sum1(ca.fabs(A))) * ca.mmax(ca.sum1(ca.fabs(Ainv)))


def assemble_coordinates(part: Partition, xi: SX, xd: SX) -> SX:
    """Chain coordinates from their independent and dependent parts (Sect. 3.2.1).

    Parameters
    ----------
    part : Partition
        Which rows of q are independent (q_i) and which dependent (q_d).
    xi : SX, shape (f_i, m)
        Rows of the independent coordinates (or of their velocities, Jacobian rows, ...).
    xd : SX, shape (f_d, m)
        Rows of the dependent ones.

    Returns
    -------
    SX, shape (f_i + f_d, m)
        The rows in chain order.
    """
    n = len(part.independent) + len(part.dependent)
    parts: list = [None] * n
    for k, idx in enumerate(part.independent):
        parts[idx] = xi[k, :]
    for k, idx in enumerate(part.dependent):
        parts[idx] = xd[k, :]
    return ca.vertcat(*parts)


class InverseModel:
    """Servo-constraint inverse model of ``model`` for the output r_o(q; w).

    Parameters
    ----------
    model : Model
    w : float
        Output redefinition weight (Eq. 32): 1 is the exact end-effector, 0 the rigid one.
    independent : sequence of str, optional
        q_i of the minimal form (default: the model's ``independent_inverse``).
    """

    def __init__(self, model: Model, w: float = 1.0, independent: tuple[str, ...] | None = None):
        if not 0.0 <= w <= 1.0:
            raise FlexinvError("invalid_task", f"w = {w} must lie in [0, 1]", "/w")
        self.model = model
        self.w = float(w)
        self.partition = Partition.of(model, independent or model.structure.independent_inverse)
        q, qd = model.q_sym, model.qd_sym
        nc, nr = model.n_c, model.n_r
        self.n_gamma = nc + nr
        rd, rd1, rd2, v = (SX.sym(n, nr) for n in ("rd", "rd1", "rd2", "v"))
        r_w = ca.substitute(model.r_expr, model.w_sym, self.w)
        H = ca.jacobian(r_w, q)
        C = model.C_expr
        B = ca.DM(model.B_const)
        M, f = model.M_expr, model.f_expr
        Gamma = ca.vertcat(C, H)
        G = ca.vertcat(C, B.T)
        cdd = ca.jtimes(C @ qd, q, qd) if nc else SX(0, 1)
        hdd = ca.jtimes(H @ qd, q, qd)
        gamma_d1 = ca.vertcat(SX(nc, 1), -rd1)  # gamma' (c' = h' = 0 for scleronomic c, r_o)
        gamma_d2 = ca.vertcat(cdd, hdd - rd2)  # gamma''

        self.residual = ca.Function("servo_residual", [q, rd], [ca.vertcat(model.c_expr, r_w - rd)],
                                    ["q", "rd"], ["gamma"])
        self.Gamma = ca.Function("Gamma", [q], [Gamma], ["q"], ["Gamma"])
        self.G = ca.Function("G", [q], [G], ["q"], ["G"])
        self.gamma_dd = ca.Function("gamma_dd", [q, qd, rd2], [gamma_d2],
                                    ["q", "qd", "rd2"], ["gamma_dd"])
        self.output = ca.Function("r_w", [q], [r_w], ["q"], ["r"])

        # Eq. 24: Delta = Gamma M^-1 G^T, one factorization of M for all right-hand sides.
        Minv = ca.solve(M, ca.horzcat(f, G.T))
        Minv_f, Minv_GT = Minv[:, 0], Minv[:, 1:]
        Delta = Gamma @ Minv_GT
        rhs = ca.vertcat(-cdd - C @ Minv_f, v - hdd - H @ Minv_f) if nc else \
            v - hdd - H @ Minv_f
        lam_u = ca.solve(Delta, rhs)
        lam = lam_u[:nc, 0] if nc else SX(0, 1)  # an empty slice would be 1x0 and shift rows
        self.decoupling = ca.Function(
            "eq24", [q, qd, v], [lam, lam_u[nc:, 0], Delta],
            ["q", "qd", "v"], ["lam", "u", "Delta"])

        # Minimal form by mixed coordinate partitioning (Fig. 3a): J_r from the manual
        # partitioning, J_{l,q} from the QR decomposition of G^T (Eq. 22).
        ind, dep = list(self.partition.independent), list(self.partition.dependent)
        self.n_i = len(ind)
        qd_i = SX.sym("qd_i", self.n_i)
        Gi, Gd = Gamma[:, ind], Gamma[:, dep]
        qd_dep = -ca.solve(Gd, Gi @ qd_i + gamma_d1)
        qd_full = assemble_coordinates(self.partition, qd_i, qd_dep)
        self.velocity = ca.Function("qd_eq9", [q, qd_i, rd1], [qd_full],
                                    ["q", "qd_i", "rd1"], ["qd"])
        Jr_dep = -ca.solve(Gd, Gi)
        Jr = assemble_coordinates(self.partition, SX.eye(self.n_i), Jr_dep)
        theta2 = assemble_coordinates(self.partition, SX(self.n_i, 1), -ca.solve(Gd, gamma_d2))
        Jl = HouseholderQR(G.T).null_space()
        if self.n_i:
            qdd = Jr @ ca.solve(Jl.T @ M @ Jr, Jl.T @ (f - M @ theta2)) + theta2
        else:  # fully actuated (the rigid model): q'' = theta'' (Sect. 3.2.1, last paragraph)
            qdd = theta2
        self.accel_minimal = ca.Function("qdd_eq22", [q, qd, rd2], [qdd],
                                         ["q", "qd", "rd2"], ["qdd"])

        # Chain coordinates by QR (Fig. 3b, Eq. 21).
        qr_gamma = HouseholderQR(Gamma.T)
        Jrq = qr_gamma.null_space()
        thetas = -qr_gamma.range_solve_transposed(ca.horzcat(gamma_d1, gamma_d2))
        theta1_q, theta2_q = thetas[:, 0], thetas[:, 1]
        qdot = Jrq @ (Jrq.T @ (qd - theta1_q)) + theta1_q
        qddot = (Jrq @ ca.solve(Jl.T @ M @ Jrq, Jl.T @ (f - M @ theta2_q)) + theta2_q
                 if self.n_i else theta2_q)
        self.rhs_chain = ca.Function("rhs_eq21", [q, qd, rd1, rd2], [qdot, qddot],
                                     ["q", "qd", "rd1", "rd2"], ["qdot", "qddot"])

        # One post-processing function per formulation: everything a result needs at a
        # sample, in one call (one compiled function, one conversion to numpy).
        lam_s, u_s, Delta_s = self.decoupling(q, qd, rd2)
        checks = ca.vertcat(lam_s, u_s, _cond1(Delta_s), ca.mmax(ca.fabs(self.residual(q, rd))),
                            model.r(q, 1.0))
        self.post_chain = ca.Function(
            "post_eq21", [q, qd, rd, rd1, rd2], [ca.vertcat(qddot, checks)],
            ["q", "qd", "rd", "rd1", "rd2"], ["out"])
        qd_m = self.velocity(q, qd_i, rd1)
        qdd_m = self.accel_minimal(q, qd_m, rd2)
        lam_m, u_m, Delta_m = self.decoupling(q, qd_m, rd2)
        self.post_minimal = ca.Function(
            "post_eq22", [q, qd_i, rd, rd1, rd2],
            [ca.vertcat(qd_m, qdd_m, lam_m, u_m, _cond1(Delta_m),
                        ca.mmax(ca.fabs(self.residual(q, rd))), model.r(q, 1.0))],
            ["q", "qd_i", "rd", "rd1", "rd2"], ["out"])
        self._fast: dict[str, ca.Function] = {}
        self._interpreted: dict[str, ca.Function] = {}

    def fast(self, name: str) -> ca.Function:
        """The named function, compiled and disk-cached where a C compiler is available."""
        if name not in self._fast:
            if name not in self._interpreted:
                built = {"newton_steps": self.newton_steps, "restored_post": self.restored_post,
                         "checked_newton_steps": self.checked_newton_steps}
                self._interpreted[name] = (built[name]() if name in built
                                           else getattr(self, name))
            fn = self._interpreted[name]
            out = compiled(fn)
            if pending(fn):  # compiling in the background: ask again on the next call
                return out
            self._fast[name] = out
        return self._fast[name]

    def newton_steps(self, iterations: int = 3) -> ca.Function:
        """(q_d guess, [q_i; r_d]) -> q_d after a fixed number of Newton steps on gamma = 0.

        For continuation along a sampled trajectory: from the previous sample's solution
        the error is O(|dq|) ~ 1e-4, so three quadratically converging steps reach machine
        precision. Callers check the residual afterwards and fall back to the root finder.
        """
        nd = len(self.partition.dependent)
        qdep, qi = SX.sym("q_d", nd), SX.sym("q_i", self.n_i)
        rd = SX.sym("rd", self.model.n_r)
        q = assemble_coordinates(self.partition, qi, qdep)
        g = self.residual(q, rd)
        step = ca.Function("newton_step", [qdep, qi, rd],
                           [qdep - ca.solve(ca.jacobian(g, qdep), g)])
        x = qdep
        for _ in range(iterations):
            x = step(x, qi, rd)
        return ca.Function("newton_steps", [qdep, ca.vertcat(qi, rd)], [x])

    def checked_newton_steps(self, iterations: int = 3) -> ca.Function:
        """(q_d guess, [q_i; r_d]) -> (q_d, gamma): :meth:`newton_steps` and the position
        constraints gamma (Eq. 4) at its result, so that a caller checks the residual
        without a second call."""
        nd = len(self.partition.dependent)
        qdep, p = SX.sym("q_d", nd), SX.sym("p", self.n_i + self.model.n_r)
        x = self.newton_steps(iterations)(qdep, p)
        q = assemble_coordinates(self.partition, p[:self.n_i], x)
        return ca.Function("checked_newton_steps", [qdep, p],
                           [x, self.residual(q, p[self.n_i:])])

    def restored_post(self, iterations: int = 3) -> ca.Function:
        """(q_d guess, q_i, q_i', r_d, r_d', r_d'') -> [q_d; post_minimal]: the dependent
        coordinates by :meth:`newton_steps` from the guess, then everything a result needs
        at that pose (``post_minimal``: Eqs. 9, 22, 24 and the checks), in one call.

        For the samples of a collocation solution, whose algebraic unknowns interpolated
        at a sample are already close to the root; callers check the residual in the
        output and fall back to :func:`continuation_poses` where it stays too large.
        """
        nd, nr = len(self.partition.dependent), self.model.n_r
        qdep, qi, qdi = SX.sym("q_d", nd), SX.sym("q_i", self.n_i), SX.sym("qd_i", self.n_i)
        rd, rd1, rd2 = (SX.sym(n, nr) for n in ("rd", "rd1", "rd2"))
        qdep_new = self.newton_steps(iterations)(qdep, ca.vertcat(qi, rd))
        q = assemble_coordinates(self.partition, qi, qdep_new)
        out = ca.vertcat(qdep_new, self.post_minimal(q, qdi, rd, rd1, rd2))
        # common subexpressions: the pose's trigonometry and factorizations are shared by
        # the Newton steps, Eq. 9, Eq. 22 and Eq. 24
        return ca.Function("restored_post_eq22", [qdep, qi, qdi, rd, rd1, rd2], [ca.cse(out)])

    @functools.cached_property
    def rest_linearization(self) -> ca.Function:
        """(q_d, q_i, r_d) at a rest pose -> (out, J): :meth:`restored_post`'s output there
        (q_i' = 0, r_d' = r_d'' = 0) and its Jacobian in [q_i; q_i'], shape (rows, 2 f_i).

        The Newton steps start at the root, so J holds the implicit derivative of q_d
        (and of everything computed from it) exactly. For the samples of a rest phase,
        where the internal dynamics has decayed to a tiny distance d from the rest pose:
        ``out + J d`` is their output to O(d^2).
        """
        nd, nr, ni = len(self.partition.dependent), self.model.n_r, self.n_i
        qdep, qi, qdi = SX.sym("q_d", nd), SX.sym("q_i", ni), SX.sym("qd_i", ni)
        rd = SX.sym("rd", nr)
        zero = SX.zeros(nr)
        out = self.restored_post()(qdep, qi, qdi, rd, zero, zero)
        J = ca.jacobian(out, ca.vertcat(qi, qdi))
        f = ca.Function("rest_linearization", [qdep, qi, qdi, rd], [out, J])
        return ca.Function("rest_linearization", [qdep, qi, rd],
                           f(qdep, qi, SX.zeros(ni), rd))

    # ------------------------------------------------------------------ numerics
    def assemble(self, q_i: np.ndarray, q_d: np.ndarray) -> np.ndarray:
        """Chain coordinates from independent and dependent parts, shape (f,)."""
        q = np.empty(self.model.n_q)
        q[list(self.partition.independent)] = q_i
        q[list(self.partition.dependent)] = q_d
        return q

    def restore_function(self) -> ca.Function:
        """Root finder (q_d guess, [q_i; r_d]) -> q_d solving the position constraints."""
        nd = len(self.partition.dependent)
        qdep, qi = SX.sym("q_d", nd), SX.sym("q_i", self.n_i)
        rd = SX.sym("rd", self.model.n_r)
        q = assemble_coordinates(self.partition, qi, qdep)
        g = ca.Function("g", [qdep, ca.vertcat(qi, rd)], [self.residual(q, rd)])
        return ca.rootfinder("restore", "newton", g,
                             {"abstol": 1e-13, "max_iter": 50, "error_on_fail": False})

    def pose(self, r: np.ndarray, q_i: np.ndarray | None = None,
             guess: np.ndarray | None = None) -> np.ndarray:
        """Chain coordinates with output r and the independent coordinates q_i (default 0).

        Raises
        ------
        FlexinvError
            ``outside_workspace`` when no pose reaches r.
        """
        r = np.atleast_1d(np.asarray(r, dtype=float))
        q_i = np.zeros(self.n_i) if q_i is None else np.asarray(q_i, dtype=float)
        q0 = self.model.ik_guess(r) if guess is None else np.asarray(guess, dtype=float)
        dep = list(self.partition.dependent)
        sol = np.array(self.restore_function()(q0[dep], np.concatenate([q_i, r]))).ravel()
        q = self.assemble(q_i, sol)
        res = np.abs(np.array(self.residual(q, r))).max(initial=0.0)
        if not np.all(np.isfinite(q)) or res > 1e-9:
            raise FlexinvError("outside_workspace",
                               f"no pose reaches r = {r.tolist()} (constraint residual {res:.3g})")
        return q

    def inputs_and_multipliers(self, q: np.ndarray, qd: np.ndarray, v: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray, float]:
        """lambda, u and cond(Delta) of Eq. 24 at one state; raises near_singularity."""
        lam, u, Delta = self.decoupling(q, qd, v)
        cond = float(np.linalg.cond(np.array(Delta)))
        if not np.isfinite(cond) or cond > SINGULAR_COND:
            raise FlexinvError("near_singularity",
                               f"extended decoupling matrix Delta is near singular "
                               f"(cond {cond:.3g}) at q = {np.round(q, 6).tolist()}",
                               details={"cond": cond, "q": np.asarray(q).tolist()})
        return np.array(lam).ravel(), np.array(u).ravel(), cond


@functools.lru_cache(maxsize=64)
def inverse_model(model: Model, w: float) -> InverseModel:
    """The inverse model of (model, w), built once per process and reused."""
    return InverseModel(model, w)


def continuation_poses(inv: InverseModel, q_start: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Dependent coordinates along a path by Newton with continuation, shape (N, f_d).

    Each sample starts from the previous solution (``mapaccum``), the way inverse
    kinematics follows a trajectory; ``p`` holds [q_i; r_d] per sample, shape (N, .).
    Samples whose residual stays above :data:`CONSTRAINT_TOL` after the fixed Newton steps
    are solved again by CasADi's root finder (with line search) from their neighbour.
    """
    dep = list(inv.partition.dependent)
    n = p.shape[0]
    qd_, gamma = evaluate_map(inv.fast("checked_newton_steps"), n, q_start[dep], p.T,
                              accumulate=True)
    qd_ = qd_.T.copy()
    res = np.abs(gamma).max(axis=0)
    bad = np.flatnonzero(~np.isfinite(res) | (res > CONSTRAINT_TOL))
    if bad.size:
        ni = inv.n_i
        q = np.empty((n, inv.model.n_q))
        q[:, list(inv.partition.independent)] = p[:, :ni]
        q[:, dep] = qd_
        log.debug("continuation: %d samples refined by the root finder", bad.size)
        solver = inv.restore_function()
        residual = inv.residual
        for k in bad:
            guess = qd_[k - 1] if k > 0 else q_start[dep]
            qd_[k] = np.array(solver(guess, p[k])).ravel()
            q[k, dep] = qd_[k]
            res_k = np.abs(np.array(residual(q[k], p[k, ni:]))).max()
            if not np.isfinite(res_k) or res_k > CONSTRAINT_TOL:
                # The path has left the reachable set: what follows continues from a
                # non-solution, so stop here; callers report this first failing sample.
                qd_[k:] = np.nan
                break
    return qd_

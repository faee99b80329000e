"""Stable inversion of the exact end-effector: a two-point BVP by direct collocation.

Paper Sect. 3.2.5 ("Boundary value problem") and Table 1, third row. For the exact
end-effector the internal dynamics is a saddle, so the bounded (noncausal) inverse is the
solution of the minimal-form ODE

    x_i' = f_i^iv(x_i, t),   x_i = [q_i, q_i'],   q_i = [q_e],

(Fig. 3a, mixed coordinate partitioning, Eq. 22) with the dependent coordinates q_d as
algebraic unknowns constrained by c(q) = 0 and r(q) = r_d(t), and with the boundary
conditions T_s eta(t0) = 0 and T_u eta(tF) = 0 (Eqs. 29, 30) from the zero dynamics at the
start and end rest poses.

Transcription. Collocation of degree d (Radau IIA or Gauss-Legendre points) on N intervals;
per interval the unknowns w_k = [X_k0, X_k1..X_kd, Z_k1..Z_kd] (state at the interval start
and at the collocation points, q_d at the collocation points), and the equations

    sum_l C_lj X_kl = h_k f(X_kj, Z_kj, t_kj),   g(X_kj, Z_kj, t_kj) = 0,   j = 1..d,
    X_{k+1,0} = sum_l D_l X_kl   (continuity),

plus the two boundary conditions: a square sparse nonlinear system. The residual of one
interval and its Jacobian block are one compiled CasADi function mapped over the
intervals; Newton's method (with a backtracking line search) assembles the banded sparse
Jacobian with a precomputed pattern and factorizes it with SuperLU. The trajectory enters
as parameters, so one build serves every task with the same mesh size.

Mesh (:func:`mesh`). Adapted by default: uniform over the motion and its pre- and
postactuation windows, with the motion's start and end as mesh points, and intervals growing
geometrically in the rest phases beyond, where the solution has decayed below the tail
tolerance (|h lambda| <= 4 there, far from the scheme's singular h lambda). On the reference
line this is 127 intervals instead of 200 at the same error (1e-12 m against a fine mesh).

Output. The collocation polynomials of x_i are evaluated at the sample times; q_d is
restored at every sample by Newton's method on the position constraints (to 1e-10 m);
velocities by Eq. 9, accelerations by Eqs. 22 and 10, u and lambda by Eq. 24.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import compiled
from flexinv.solvers.inverse_model import InverseModel, _assemble
from flexinv.solvers.inversion import (
    CONSTRAINT_TOL,
    SampledTrajectory,
    continuation_poses,
    inverse_model,
    make_result,
    post_process,
    sample,
    time_grid,
    window_from_eigenvalues,
)
from flexinv.solvers.model import Model
from flexinv.solvers.options import InversionOptions, InversionTask
from flexinv.solvers.result import InversionResult
from flexinv.solvers.zero_dynamics import ZeroDynamics, zero_dynamics

log = logging.getLogger(__name__)

#: default interval length of the collocation mesh [s] when ``intervals`` is not given
#: (of the active window of the adapted mesh, see :func:`mesh`).
#: With the default Radau degree 7 at 10 ms (|h lambda| = 1.4 for the rig's unstable
#: eigenvalue) the line task is within 1e-12 m in q_e and 8e-10 A in u of a fine
#: reference, as accurate as scipy solve_bvp at tol 1e-8, in fewer unknowns than degree 3
#: at 4 ms, which is 5e-9 m off (benchmarks/RESULTS.md).
DEFAULT_INTERVAL = 1e-2


# --------------------------------------------------------------------------------------
# collocation coefficients
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Collocation:
    """Points tau_1..tau_d in (0, 1] and the Lagrange coefficients on [0, tau_1..tau_d].

    ``C[l, j]``: derivative at tau_j of the basis polynomial l; ``D[l]``: its value at 1.
    """

    scheme: str
    degree: int
    tau: np.ndarray  # (d + 1,) with tau[0] = 0

    @functools.cached_property
    def _basis(self) -> list[np.poly1d]:
        out = []
        for j in range(self.degree + 1):
            p = np.poly1d([1.0])
            for r in range(self.degree + 1):
                if r != j:
                    p *= np.poly1d([1.0, -self.tau[r]]) / (self.tau[j] - self.tau[r])
            out.append(p)
        return out

    @functools.cached_property
    def C(self) -> np.ndarray:
        d = self.degree
        return np.array([[np.polyder(self._basis[i])(self.tau[j]) for j in range(1, d + 1)]
                         for i in range(d + 1)])

    @functools.cached_property
    def D(self) -> np.ndarray:
        return np.array([p(1.0) for p in self._basis])

    @functools.cached_property
    def pole_radius(self) -> float:
        """Smallest |z| at which the collocation equations of x' = lambda x, z = h lambda,
        are singular (the poles of the scheme's stability function: eigenvalues of C[1:])."""
        return float(np.abs(np.linalg.eigvals(self.C[1:])).min())

    def basis_values(self, s: np.ndarray) -> np.ndarray:
        """Lagrange basis on [0, tau_1..tau_d] at s in [0, 1], shape (len(s), d + 1)."""
        return np.stack([p(s) for p in self._basis], axis=1)

    def interior_basis_values(self, s: np.ndarray) -> np.ndarray:
        """Lagrange basis on the collocation points tau_1..tau_d only, shape (len(s), d)."""
        pts = self.tau[1:]
        out = np.ones((len(s), self.degree))
        for j in range(self.degree):
            for r in range(self.degree):
                if r != j:
                    out[:, j] *= (s - pts[r]) / (pts[j] - pts[r])
        return out


@functools.lru_cache(maxsize=32)
def collocation(scheme: str, degree: int) -> Collocation:
    tau = np.array([0.0] + list(ca.collocation_points(degree, scheme)))
    return Collocation(scheme, degree, tau)


# --------------------------------------------------------------------------------------
# the transcription
# --------------------------------------------------------------------------------------

class Transcription:
    """Compiled per-interval functions and the sparsity pattern for one (inv, d, scheme, N)."""

    def __init__(self, inv: InverseModel, col: Collocation, n_intervals: int,
                 n_s: int, n_u: int):
        self.inv, self.col, self.N = inv, col, n_intervals
        model = inv.model
        self.ni = inv.n_i
        self.nx = 2 * self.ni
        self.nz = len(inv.partition.dependent)
        self.nr = model.n_r
        self.n_s, self.n_u = n_s, n_u
        d, nx, nz, nr = col.degree, self.nx, self.nz, self.nr
        self.nw = (d + 1) * nx + d * nz  # unknowns per interval
        self.ne = d * (nx + nz)  # collocation + algebraic equations per interval
        ind = list(inv.partition.independent)

        # f_i^iv and g at one collocation point
        x, z = ca.SX.sym("x", nx), ca.SX.sym("z", nz)
        rd, rd1, rd2 = (ca.SX.sym(n, nr) for n in ("rd", "rd1", "rd2"))
        q = _assemble(inv.partition, x[:self.ni], z)
        qd = inv.velocity(q, x[self.ni:], rd1)
        acc = inv.accel_minimal(q, qd, rd2)[ind]
        fx = ca.vertcat(x[self.ni:], acc)
        g = inv.residual(q, rd)
        point = ca.Function("colloc_point", [x, z, rd, rd1, rd2], [fx, g])

        w = ca.SX.sym("w", self.nw)
        h = ca.SX.sym("h")
        P = ca.SX.sym("P", 3 * nr, d)  # rd, rd1, rd2 at the d collocation points
        X = ca.reshape(w[:(d + 1) * nx], nx, d + 1)
        Z = ca.reshape(w[(d + 1) * nx:], nz, d)
        res, A_red, b_red, Zx, z0 = [], [], [], [], []
        Xall = w[:(d + 1) * nx]
        for j in range(d):
            xj, zj = X[:, j + 1], Z[:, j]
            fj, gj = point(xj, zj, P[:nr, j], P[nr:2 * nr, j], P[2 * nr:, j])
            cj = X @ col.C[:, j] - h * fj
            res += [cj, gj]
            # Eliminate this point's algebraic unknowns from the Newton step:
            # g_x dX_j + g_z dZ_j = -g  gives  dZ_j = z0_j + Zx_j dX_j, so that the
            # collocation rows become (c_X + c_z Zx_j E_j) dX = -(c + c_z z0_j).
            S = ca.solve(ca.jacobian(gj, zj), ca.horzcat(gj, ca.jacobian(gj, xj)))
            z0.append(-S[:, 0])
            Zx.append(-S[:, 1:])
            cz = ca.jacobian(cj, zj)
            Aj = ca.jacobian(cj, Xall)
            Aj[:, (j + 1) * nx:(j + 2) * nx] += cz @ (-S[:, 1:])
            A_red.append(Aj)
            b_red.append(-(cj + cz @ (-S[:, 0])))
        res = ca.vertcat(*res)
        # Matrices are returned transposed: a column-major (c, r) matrix is the row-major
        # (r, c) block, so every block lands contiguous and row-major in numpy.
        interval = ca.Function("colloc_interval", [w, h, P], [
            res, ca.densify(ca.vertcat(*A_red).T), ca.densify(ca.vertcat(*b_red)),
            ca.densify(ca.horzcat(*Zx)), ca.densify(ca.vertcat(*z0))])
        self.interval = compiled(interval).map(n_intervals)
        # Zero-copy evaluation: CasADi writes into these numpy arrays. Column-major
        # (k, N) outputs are C-order (N, k) arrays.
        self._buf, self._eval = self.interval.buffer()
        N = n_intervals
        self.W = np.zeros((N, self.nw))
        self.h = np.zeros(N)
        self.P = np.zeros((N * d, 3 * nr))
        self.res = np.zeros((N, self.ne))
        self.A_red = np.zeros((N, d * nx, (d + 1) * nx))  # collocation rows in dX
        self.b_red = np.zeros((N, d * nx))
        self.Zx = np.zeros((N, d, nx, nz))  # dZ_j = z0_j + Zx_j dX_j (Zx_j transposed)
        self.z0 = np.zeros((N, d, nz))
        for k, a in enumerate((self.W, self.h, self.P)):
            self._buf.set_arg(k, memoryview(a))
        for k, a in enumerate((self.res, self.A_red, self.b_red, self.Zx, self.z0)):
            self._buf.set_res(k, memoryview(a))
        # continuity X_{k+1,0} = D_0 X_k0 + S_Y Y_k with Y_k = [X_k1..X_kd, Z_k1..Z_kd]
        self.S_Y = np.hstack([np.kron(col.D[1:][None, :], np.eye(nx)),
                              np.zeros((nx, d * nz))])
        self.n_unknowns = N * self.nw + nx
        self.n_equations = self.n_s + N * (self.ne + nx) + self.n_u
        if self.n_unknowns != self.n_equations:
            raise FlexinvError("not_hyperbolic", f"boundary conditions ({n_s} + {n_u}) do not "
                               f"match the {nx} states of the zero dynamics")
        # the reduced (condensed) system in a_k = X_k0: pattern of
        # [Ts; -A_0 I; -A_1 I; ...; Tu] with dense nx x nx blocks
        rows, cols = [np.repeat(np.arange(n_s), nx)], [np.tile(np.arange(nx), n_s)]
        k = np.arange(N)
        bi, bj = np.meshgrid(np.arange(nx), np.arange(nx), indexing="ij")
        r0 = n_s + k * nx
        rows += [(r0[:, None, None] + bi[None]).ravel(), (r0[:, None] + np.arange(nx)).ravel()]
        cols += [(k[:, None, None] * nx + bj[None]).ravel(),
                 ((k[:, None] + 1) * nx + np.arange(nx)).ravel()]
        rows.append(np.repeat(n_s + N * nx + np.arange(n_u), nx))
        cols.append(N * nx + np.tile(np.arange(nx), n_u))
        self._reduced = _Pattern(np.concatenate(rows), np.concatenate(cols), (N + 1) * nx)

    # ---------------------------------------------------------------- evaluation
    def split(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval unknowns (N, nw) and the final state X_N (nx,)."""
        N = self.N
        return V[:N * self.nw].reshape(N, self.nw), V[N * self.nw:]

    def evaluate(self, V: np.ndarray, bc) -> np.ndarray:
        """All residuals at V; the condensed Jacobian blocks are left in ``self.A_red``,
        ``self.b_red``, ``self.Zx``, ``self.z0`` for :meth:`newton_step`."""
        N, nx, d = self.N, self.nx, self.col.degree
        W, XN = self.split(V)
        self.W[...] = W
        self._eval()
        Xs = W[:, :(d + 1) * nx].reshape(N, d + 1, nx)
        X0_next = np.vstack([W[1:, :nx], XN[None]])
        cont = X0_next - np.einsum("l,klx->kx", self.col.D, Xs)
        Ts, xs0, Tu, xsF = bc
        return np.concatenate([Ts @ (W[0, :nx] - xs0), np.hstack([self.res, cont]).ravel(),
                               Tu @ (XN - xsF)])

    def newton_step(self, F: np.ndarray, bc) -> np.ndarray:
        """The Newton step of the full system, by block elimination (static condensation).

        Inside each collocation point the algebraic unknowns are eliminated in the compiled
        function (dZ_j = z0_j + Zx_j dX_j); per interval the collocation rows
        A0 da_k + A1 dX_k = b then give dX_k = y_k + M_k da_k (a (2d, 2d) solve); the
        continuity conditions give da_{k+1} = A_k da_k + b_k. The reduced system in
        a_k = X_k0 is solved at once with pivoting (never by shooting: the saddle would
        amplify errors by e^(lambda T)).
        """
        N, nx, ne, ns, d = self.N, self.nx, self.ne, self.n_s, self.col.degree
        Ts, _, Tu, _ = bc
        Fi = F[ns:ns + N * (ne + nx)].reshape(N, ne + nx)
        c = Fi[:, ne:]
        A0, A1 = self.A_red[:, :, :nx], self.A_red[:, :, nx:]
        sol = np.linalg.solve(A1, np.concatenate([self.b_red[:, :, None], -A0], axis=2))
        y, Mk = sol[:, :, 0], sol[:, :, 1:]
        S = self.S_Y[:, :d * nx]
        A = self.col.D[0] * np.eye(nx)[None] + S @ Mk  # (N, nx, nx)
        b = y @ S.T - c  # (N, nx)
        data = np.concatenate([Ts.ravel(), (-A).ravel(), np.ones(N * nx), Tu.ravel()])
        # F[-n_u:] would be all of F for a minimum-phase output (n_u = 0)
        rhs = np.concatenate([-F[:ns], b.ravel(), -F[F.size - self.n_u:]])
        da = spla.splu(self._reduced.matrix(data), permc_spec="COLAMD").solve(rhs)
        da = da.reshape(N + 1, nx)
        dX = y + np.einsum("kij,kj->ki", Mk, da[:-1])  # (N, d nx)
        dZ = self.z0 + np.einsum("kjxz,kjx->kjz", self.Zx, dX.reshape(N, d, nx))
        return np.concatenate([np.hstack([da[:-1], dX, dZ.reshape(N, -1)]).ravel(), da[-1]])


class _Pattern:
    """A fixed sparsity pattern; only the values change between Newton iterations."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, n: int):
        marker = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)),
                               shape=(n, n))
        marker.sort_indices()
        self.perm = marker.data.astype(np.int64) - 1  # CSC slot -> entry
        self.indices, self.indptr, self.n = marker.indices, marker.indptr, n

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((data[self.perm], self.indices, self.indptr), shape=(self.n,
                                                                                  self.n))


@functools.lru_cache(maxsize=16)
def transcription(inv: InverseModel, scheme: str, degree: int, n_intervals: int, n_s: int,
                  n_u: int) -> Transcription:
    return Transcription(inv, collocation(scheme, degree), n_intervals, n_s, n_u)


# --------------------------------------------------------------------------------------
# Newton
# --------------------------------------------------------------------------------------

#: States below this magnitude [m, m/s] are set to exactly zero in the Newton iterate and the
#: sampled solution. The noncausal tails decay like exp(-143 |t - t_start|), so a long rest
#: phase holds values down to 1e-65 and below, whose products are subnormal floating-point
#: numbers: 10 to 100 times slower on x86 (measured: the evaluation of 400 intervals took
#: 11 ms instead of 6 ms). 1e-30 m is 21 orders of magnitude below the tail tolerance.
FLUSH_BELOW = 1e-30


def _flush(V: np.ndarray) -> np.ndarray:
    return np.where(np.abs(V) < FLUSH_BELOW, 0.0, V)


@dataclass
class NewtonReport:
    success: bool
    iterations: int
    residual_norm: float
    history: list[float]
    message: str


def newton(tr: Transcription, bc, V0: np.ndarray, tol: float, max_iter: int,
           line_search: bool) -> tuple[np.ndarray, NewtonReport]:
    """Newton's method on the collocation equations, with a backtracking line search on
    0.5 |F|^2 (``line_search``) or full steps (``fast_newton``)."""
    V = V0.copy()
    F = tr.evaluate(V, bc)
    norm = float(np.abs(F).max())
    history = [norm]
    for it in range(1, max_iter + 1):
        if not np.isfinite(norm):
            return V, NewtonReport(False, it - 1, norm, history, "residual is not finite")
        if norm <= tol:
            return V, NewtonReport(True, it - 1, norm, history, "converged")
        try:
            step = tr.newton_step(F, bc)
        except (RuntimeError, np.linalg.LinAlgError) as exc:  # singular Jacobian
            return V, NewtonReport(False, it - 1, norm, history, f"singular Jacobian: {exc}")
        alpha, phi0 = 1.0, 0.5 * float(F @ F)
        while True:
            V_try = _flush(V + alpha * step)
            F_try = tr.evaluate(V_try, bc)  # also leaves the Jacobian there for the next step
            phi = 0.5 * float(F_try @ F_try)
            if not line_search or (np.isfinite(phi) and phi <= (1 - 1e-4 * alpha) * phi0):
                break
            alpha *= 0.5
            if alpha < 1e-6:
                return V, NewtonReport(False, it - 1, norm, history,
                                       "line search failed: no decrease of the residual")
        V, F = V_try, F_try
        norm = float(np.abs(F).max())
        history.append(norm)
    ok = norm <= tol
    return V, NewtonReport(ok, max_iter, norm, history,
                           "converged" if ok else f"iteration limit {max_iter} reached")


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------

def _boundary(zds: tuple[ZeroDynamics, ZeroDynamics], inv: InverseModel):
    ind = list(inv.partition.independent)
    x0 = np.concatenate([zds[0].q_eq[ind], np.zeros(inv.n_i)])
    xF = np.concatenate([zds[1].q_eq[ind], np.zeros(inv.n_i)])
    return zds[0].T_s, x0, zds[1].T_u, xF


def check_hyperbolic(zds: tuple[ZeroDynamics, ZeroDynamics]) -> None:
    for where, zd in zip(("start", "end"), zds, strict=True):
        if not zd.hyperbolic:
            ev = ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" for z in zd.eigenvalues)
            raise FlexinvError("not_hyperbolic",
                               f"the zero dynamics at the {where} rest pose has eigenvalues on "
                               f"the imaginary axis ({ev} 1/s): stable inversion needs a "
                               f"hyperbolic equilibrium", "/trajectory",
                               {"eigenvalues": zd.to_document()["eigenvalues"]})


#: ratio of neighbouring interval lengths of the adapted mesh outside the active window
MESH_GROWTH = 1.5
#: largest |h lambda| of the adapted mesh's coarse intervals (lambda: the zero-dynamics
#: eigenvalue of largest modulus), and at most this fraction of the scheme's pole radius.
#: Radau IIA of degree 7 reproduces exp(z) to 3e-6 at z = 4, and its equations turn singular
#: at z = 8.94, so the rest phases stay resolved and far from singular.
MESH_MAX_HLAMBDA = 4.0
MESH_POLE_FRACTION = 0.45


def _graded(length: float, h0: float, h_max: float) -> np.ndarray:
    """Interval lengths covering ``length`` [s], growing from h0 by MESH_GROWTH to h_max,
    ordered from the active window outwards."""
    if length <= 1e-12:
        return np.zeros(0)
    hs, total, h = [], 0.0, h0
    while total < length - 1e-12:
        h = min(h * MESH_GROWTH, max(h_max, h0))
        hs.append(h)
        total += h
    return np.array(hs) * (length / total)


def mesh(t0: float, tF: float, n: int | None, kind: str = "uniform",
         window: tuple[float, float] | None = None, h_max: float = math.inf,
         breaks: tuple[float, ...] = ()) -> np.ndarray:
    """Mesh points of the collocation intervals, shape (N + 1,) [s].

    Parameters
    ----------
    t0, tF : float
        The horizon [s].
    n : int or None
        Number of intervals (``adapted``: in the active window; the coarse ones come on
        top); None sizes them at DEFAULT_INTERVAL.
    kind : {"uniform", "adapted"}
        ``adapted``: uniform intervals on ``window`` (the motion with its pre- and
        postactuation windows, where the solution is not negligible), then intervals growing
        geometrically by MESH_GROWTH up to ``h_max`` towards the ends of the horizon, where
        the internal dynamics has decayed below the tail tolerance.
    window : (float, float)
        The active window [s] (``adapted`` only).
    h_max : float
        Longest coarse interval [s] (``adapted`` only).
    breaks : tuple of float
        Times inside the window where the desired trajectory is less smooth (start and end
        of the motion, segment joints: a poly7 profile has a jump in its 4th derivative
        there); they become mesh points (``adapted`` only), since a collocation polynomial
        across such a point loses orders of accuracy (measured: 1e-8 m instead of 1e-12 m).
    """
    if kind == "uniform" or window is None:
        n = n or max(10, int(math.ceil((tF - t0) / DEFAULT_INTERVAL)))
        return np.linspace(t0, tF, n + 1)
    a, b = max(t0, window[0]), min(tF, window[1])
    if b - a <= 0.0:
        return mesh(t0, tF, n)

    knots = np.unique(np.concatenate([[a, b], [x for x in breaks if a < x < b]]))
    pieces = np.diff(knots)
    pieces = pieces[pieces > 1e-9]
    if n is None:
        counts = np.maximum(1, np.ceil(pieces / DEFAULT_INTERVAL - 1e-9).astype(int))
    else:  # n intervals over the pieces in proportion to their lengths (largest remainder)
        n = max(n, len(pieces))
        share = pieces / pieces.sum() * n
        counts = np.maximum(1, np.floor(share).astype(int))
        for k in np.argsort(counts - share)[:max(0, n - counts.sum())]:
            counts[k] += 1
    active = np.repeat(pieces / counts, counts)
    left = _graded(a - t0, active[0], h_max)
    right = _graded(tF - b, active[-1], h_max)
    pts = t0 + np.concatenate([[0.0], np.cumsum(np.concatenate([left[::-1], active, right]))])
    pts[-1] = tF
    return pts


def restore_samples(model: Model, inv: InverseModel, s: SampledTrajectory, xi: np.ndarray,
                    z_guess: np.ndarray) -> np.ndarray:
    """Chain coordinates at the samples from x_i: q_d by Newton on c = 0, r = r_d."""
    ni = inv.n_i
    p = np.hstack([xi[:, :ni], s.rd])
    q0 = inv.assemble(xi[0, :ni], z_guess[0])
    qdep = continuation_poses(inv, q0, p)
    q = np.empty((len(s.t), model.n_q))
    q[:, list(inv.partition.independent)] = xi[:, :ni]
    q[:, list(inv.partition.dependent)] = qdep
    return q


@dataclass(frozen=True)
class BoundaryValueProblem:
    """What both backends solve: the inverse model, the zero dynamics at both rest poses
    (Eqs. 26 to 30), the pre- and postactuation windows [s] and the output grid (N,)."""

    inv: InverseModel
    zds: tuple[ZeroDynamics, ZeroDynamics]
    pre: float
    post: float
    t: np.ndarray

    window: tuple[float, float]

    @property
    def boundary(self):
        """T_s, x_eq(t0), T_u, x_eq(tF) of the boundary conditions (Eqs. 29, 30)."""
        return _boundary(self.zds, self.inv)

    def coarse_interval(self, col: Collocation) -> float:
        """Longest interval outside the active window [s]: |h lambda| at most
        MESH_MAX_HLAMBDA and MESH_POLE_FRACTION of the scheme's pole radius."""
        lam = max(float(np.abs(zd.eigenvalues).max(initial=0.0)) for zd in self.zds)
        z = min(MESH_MAX_HLAMBDA, MESH_POLE_FRACTION * col.pole_radius)
        return z / lam if lam > 0 else math.inf


def boundary_value_problem(model: Model, task: InversionTask, options: InversionOptions
                           ) -> BoundaryValueProblem:
    """Set up the stable-inversion BVP of ``task``; raises ``not_hyperbolic``."""
    inv = inverse_model(model, 1.0)
    traj = task.trajectory
    zds = (zero_dynamics(inv, traj.start_pose), zero_dynamics(inv, traj.end_pose))
    check_hyperbolic(zds)
    pre = window_from_eigenvalues(zds[0].eigenvalues.real[zds[0].eigenvalues.real > 0],
                                  options.tail_tol)
    post = window_from_eigenvalues(zds[1].eigenvalues.real[zds[1].eigenvalues.real < 0],
                                   options.tail_tol)
    t_a, t_b = traj.t_motion
    return BoundaryValueProblem(inv, zds, pre, post, time_grid(task, pre=pre, post=post),
                                (float(t_a) - pre, float(t_b) + post))


def _breaks(traj) -> tuple[float, ...]:
    """Start and end of the motion and of every segment of a sequence [s]."""
    out = list(traj.t_motion)
    for seg in getattr(traj, "segments", ()):
        out += list(seg.t_motion)
    return tuple(float(x) for x in out)


def solve_stable_inversion(model: Model, task: InversionTask, options: InversionOptions
                           ) -> InversionResult:
    """Bounded noncausal inverse for the exact end-effector (Table 1, exact).

    Parameters
    ----------
    model : Model
    task : InversionTask
        ``w`` is ignored: the exact end-effector (w = 1) is tracked.
    options : InversionOptions
        ``backend``, ``scheme``, ``degree``, ``intervals``, ``tol``, ``max_iter``,
        ``tail_tol``, ``rootfinder``.

    Returns
    -------
    InversionResult
        ``success=False`` (status 1 or 2) with the residual norm and iteration count when
        Newton does not converge.

    Raises
    ------
    FlexinvError
        ``not_hyperbolic``, ``outside_workspace``, ``near_singularity``.
    """
    if options.backend == "scipy_bvp":
        from flexinv.solvers.scipy_bvp import solve_stable_inversion_scipy

        return solve_stable_inversion_scipy(model, task, options)
    t_wall = time.perf_counter()
    bvp = boundary_value_problem(model, task, options)
    inv, zds, pre, post, t = bvp.inv, bvp.zds, bvp.pre, bvp.post, bvp.t
    traj = task.trajectory
    t0, tF = float(t[0]), float(t[-1])
    col = collocation(options.scheme, options.degree)
    grid = mesh(t0, tF, options.intervals, options.mesh, bvp.window,
                bvp.coarse_interval(col), _breaks(traj))
    N = len(grid) - 1
    tr = transcription(inv, options.scheme, options.degree, N, zds[0].T_s.shape[0],
                       zds[1].T_u.shape[0])
    t_build = time.perf_counter() - t_wall
    d, nx, nz = col.degree, tr.nx, tr.nz
    h = np.diff(grid)
    tc = grid[:-1, None] + h[:, None] * col.tau[None, 1:]  # (N, d) collocation times
    dr = traj.evaluate(tc.ravel(), order=2)  # (3, N d, nr)
    # P columns: interval-major, collocation point inside; rows rd, rd1, rd2 stacked
    tr.h[...] = h
    tr.P[...] = np.hstack([dr[0], dr[1], dr[2]])
    bc = bvp.boundary

    # Initial guess: the rigid solution (zero deformation), q_d by continuation.
    zeros_i = np.zeros((N * d, inv.n_i))
    q_start = zds[0].q_eq.copy()
    Z0 = continuation_poses(inv, q_start, np.hstack([zeros_i, dr[0]]))  # (N d, nz)
    W0 = np.zeros((N, tr.nw))
    W0[:, (d + 1) * nx:] = Z0.reshape(N, d * nz)
    V0 = np.concatenate([W0.ravel(), np.zeros(nx)])

    t_solve = time.perf_counter()
    V, report = newton(tr, bc, V0, options.tol, options.max_iter,
                       line_search=options.rootfinder == "newton")
    t_solve = time.perf_counter() - t_solve
    diag = {
        "w": 1.0,
        "backend": "casadi",
        "scheme": options.scheme, "degree": d, "intervals": N, "mesh": options.mesh,
        "interval_min": float(h.min()), "interval_max": float(h.max()),
        "rootfinder": options.rootfinder,
        "newton_iterations": report.iterations,
        "newton_residual": report.residual_norm,
        "newton_history": report.history,
        "unknowns": tr.n_unknowns,
        "zero_dynamics": {"start": zds[0].to_document(), "end": zds[1].to_document()},
        "preactuation_window": pre, "postactuation_window": post,
        "horizon": [t0, tF],
        "time_build": t_build, "time_solve": t_solve,
    }
    s = sample(task, t)
    if not report.success:
        diag["wall_time"] = time.perf_counter() - t_wall
        return _failed(model, s, report, diag)

    # Evaluate the state polynomials at the samples.
    W, XN = tr.split(V)
    k = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, N - 1)
    sloc = np.clip((t - grid[k]) / h[k], 0.0, 1.0)
    Xs = W[:, :(d + 1) * nx].reshape(N, d + 1, nx)
    xi = _flush(np.einsum("nl,nlx->nx", col.basis_values(sloc), Xs[k]))
    Zs = W[:, (d + 1) * nx:].reshape(N, d, nz)
    z_guess = np.einsum("nl,nlz->nz", col.interior_basis_values(sloc), Zs[k])
    q = restore_samples(model, inv, s, xi, z_guess)
    sig = post_process(model, inv, s, q, xi[:, inv.n_i:], "minimal")
    bad = sig["residual"] > CONSTRAINT_TOL
    if bad.any():
        kb = int(np.argmax(bad))
        raise FlexinvError("outside_workspace", f"no pose satisfies the servo constraints at "
                           f"t = {t[kb]:.4f} s (residual {sig['residual'][kb]:.3g} m)",
                           "/trajectory", {"time": float(t[kb])})
    diag["wall_time"] = time.perf_counter() - t_wall
    msg = (f"converged in {report.iterations} Newton iterations "
           f"(residual {report.residual_norm:.2e})")
    return make_result("exact", model, s, q, sig["qd"], sig["qdd"], sig, diag, message=msg)


def _failed(model: Model, s: SampledTrajectory, report: NewtonReport, diag: dict
            ) -> InversionResult:
    n = len(s.t)
    nan = np.full((n, model.n_q), np.nan)
    status = 1 if "iteration limit" in report.message else 2
    from flexinv.solvers.result import InversionResult as R

    return R(success=False, status=status,
             message=f"stable inversion did not converge: {report.message} after "
                     f"{report.iterations} iterations (residual {report.residual_norm:.3e})",
             method="exact", t=s.t, q=nan, qd=nan, qdd=nan,
             u=np.full((n, model.n_u), np.nan), lam=np.full((n, model.n_c), np.nan),
             r=np.full((n, model.n_r), np.nan), r_desired=s.rd,
             names={"q": model.q_names, "u": model.u_names, "r": model.r_names,
                    "actuated": [model.q_names[k] for k in model.actuated],
                    "lambda": [f"lambda{k + 1}" for k in range(model.n_c)]},
             diagnostics={"method": "exact", **diag})

"""Newton's method on the collocation equations: static condensation and a banded LU.

The unknowns of a collocation system (``solvers/collocation.py``) are, per interval k, the
state at its start a_k = X_k0, the states at the collocation points X_k1..X_kd and the
algebraic unknowns Z_k1..Z_kd. A Newton step eliminates them in three stages (static
condensation):

1. inside each collocation point the algebraic unknowns, dZ_j = z0_j + Zx_j dX_j (done
   symbolically where the interval function is built);
2. per interval the collocation rows A0 da_k + A1 dX_k = b, so dX_k = y_k + M_k da_k (a
   dense (d nx, d nx) solve per interval, also done in the compiled interval function);
3. the continuity conditions da_{k+1} = A_k da_k + b_k, with the boundary conditions, a
   block-banded system in a_0..a_N, solved at once by a banded LU with partial pivoting
   (LAPACK); never by shooting, which would amplify errors by e^(lambda T) on a saddle.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.linalg.lapack import dgbsv

from flexinv.solvers import progress

#: States below this magnitude [m, m/s] are set to exactly zero in the Newton iterate and
#: the sampled solution. The noncausal tails decay exponentially away from the motion, so
#: a long rest phase holds values far below the tail tolerance, whose products are
#: subnormal floating-point numbers, which are many times slower to compute with on x86.
#: 1e-30 m is 21 orders of magnitude below the default tail tolerance.
FLUSH_BELOW = 1e-30


def flush_tiny(V: np.ndarray) -> np.ndarray:
    """``V`` with entries below :data:`FLUSH_BELOW` in magnitude set to zero."""
    return np.where(np.abs(V) < FLUSH_BELOW, 0.0, V)


class SparsityPattern:
    """A fixed banded sparsity pattern; only the values change between Newton iterations.

    The entries (``rows[i]``, ``cols[i]``) lie within ``kl`` subdiagonals and ``ku``
    superdiagonals; :meth:`banded` places their values in LAPACK's band storage with the
    ``kl`` extra rows that the LU factorization with partial pivoting fills.
    """

    def __init__(self, rows: np.ndarray, cols: np.ndarray, n: int):
        self.n = n
        self.kl = int(max(0, (rows - cols).max(initial=0)))
        self.ku = int(max(0, (cols - rows).max(initial=0)))
        self.shape = (2 * self.kl + self.ku + 1, n)
        # ab[kl + ku + i - j, j] = A[i, j], flattened row-major
        self.slots = (self.kl + self.ku + rows - cols) * n + cols
        if np.unique(self.slots).size != self.slots.size:
            raise ValueError("a sparsity pattern lists each entry once")

    def banded(self, data: np.ndarray) -> np.ndarray:
        """LAPACK band storage (2 kl + ku + 1, n), Fortran order, of the matrix with the
        entries ``data`` in the order of construction."""
        ab = np.zeros(self.shape[0] * self.n)
        ab[self.slots] = data
        return np.asfortranarray(ab.reshape(self.shape))


def banded_solve(pattern: SparsityPattern, data: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve A x = rhs for the banded matrix A of ``pattern`` with the entries ``data``:
    LU with partial pivoting (LAPACK ``dgbsv``).

    Raises
    ------
    numpy.linalg.LinAlgError
        When A is singular.
    """
    _, _, x, info = dgbsv(pattern.kl, pattern.ku, pattern.banded(data), rhs,
                          overwrite_ab=True, overwrite_b=False)
    if info > 0:
        raise np.linalg.LinAlgError(f"singular banded system (U[{info - 1}, {info - 1}] = 0)")
    if info < 0:
        raise ValueError(f"dgbsv: argument {-info} is invalid")
    return x


def reduced_pattern(n_intervals: int, nx: int, n_s: int, n_u: int) -> SparsityPattern:
    """Pattern of the condensed system [T_s; -A_0 I; -A_1 I; ...; T_u] in a_0..a_N.

    Dense (nx, nx) blocks; ``n_s`` rows of the start and ``n_u`` of the end boundary
    condition.
    """
    N = n_intervals
    rows, cols = [np.repeat(np.arange(n_s), nx)], [np.tile(np.arange(nx), n_s)]
    k = np.arange(N)
    bi, bj = np.meshgrid(np.arange(nx), np.arange(nx), indexing="ij")
    r0 = n_s + k * nx
    rows += [(r0[:, None, None] + bi[None]).ravel(), (r0[:, None] + np.arange(nx)).ravel()]
    cols += [(k[:, None, None] * nx + bj[None]).ravel(),
             ((k[:, None] + 1) * nx + np.arange(nx)).ravel()]
    rows.append(np.repeat(n_s + N * nx + np.arange(n_u), nx))
    cols.append(N * nx + np.tile(np.arange(nx), n_u))
    return SparsityPattern(np.concatenate(rows), np.concatenate(cols), (N + 1) * nx)


def condensed_step(F: np.ndarray, Ts: np.ndarray, Tu: np.ndarray, A: np.ndarray,
                   Sy: np.ndarray, y: np.ndarray, M: np.ndarray, Zx: np.ndarray,
                   z0: np.ndarray, pattern: SparsityPattern) -> np.ndarray:
    """The Newton step of the full collocation system by static condensation, from the
    intervals' condensed blocks (stages 1 and 2 of the module docstring, done where the
    interval function is built).

    Parameters
    ----------
    F : ndarray, shape (n_s + N (ne + nx) + n_u,)
        Residuals: start boundary conditions, per interval the collocation and algebraic
        rows (ne) and the continuity rows (nx), end boundary conditions.
    Ts, Tu : ndarray, shapes (n_s, nx), (n_u, nx)
        The boundary conditions' rows.
    A, Sy : ndarray, shapes (N, nx, nx), (N, nx)
        The continuity in the interval starts: da_{k+1} = A_k da_k + Sy_k - c_k, with c_k
        the continuity residual in ``F``.
    y, M : ndarray, shapes (N, d nx), (N, d nx, nx)
        The collocation points' states: dX_k = y_k + M_k da_k.
    Zx, z0 : ndarray, shapes (N, d, nx, nz), (N, d, nz)
        The algebraic unknowns: dZ_j = z0_j + Zx_j^T dX_j.
    pattern : SparsityPattern
        :func:`reduced_pattern` of the system.

    Returns
    -------
    ndarray
        The step of all unknowns, [w_0 .. w_{N-1}, X_N] (interval-major).
    """
    N, nx = A.shape[0], A.shape[1]
    d = y.shape[1] // nx
    ns, nu = Ts.shape[0], Tu.shape[0]
    ne = (F.size - ns - nu) // N - nx
    c = F[ns:ns + N * (ne + nx)].reshape(N, ne + nx)[:, ne:]
    data = np.concatenate([Ts.ravel(), (-A).ravel(), np.ones(N * nx), Tu.ravel()])
    rhs = np.concatenate([-F[:ns], (Sy - c).ravel(), -F[F.size - nu:]])
    da = banded_solve(pattern, data, rhs)
    da = da.reshape(N + 1, nx)
    dX = y + (M @ da[:-1, :, None])[:, :, 0]  # (N, d nx)
    dZ = z0 + (dX.reshape(N, d, 1, nx) @ Zx)[:, :, 0]  # (N, d, nz)
    out = np.empty(F.size)
    step = out[:N * (nx + d * nx + dZ.shape[2] * d)].reshape(N, -1)
    step[:, :nx] = da[:-1]
    step[:, nx:(d + 1) * nx] = dX
    step[:, (d + 1) * nx:] = dZ.reshape(N, -1)
    out[N * step.shape[1]:] = da[-1]
    return out


def _square_sum(F: np.ndarray) -> float:
    """F . F without BLAS: OpenBLAS runs a dot product of more than 10000 entries on all
    its threads, which then spin and take the cores from the rest of the solve (and from
    the other processes of a busy machine)."""
    return float(np.einsum("i,i->", F, F))


class NewtonSystem(Protocol):
    """What :func:`newton` iterates on: residuals and the Newton step at a point."""

    def evaluate(self, V: np.ndarray, bc, jacobian: bool = True) -> np.ndarray: ...

    def newton_step(self, F: np.ndarray, bc) -> np.ndarray: ...


@dataclass
class NewtonReport:
    """How a Newton solve ended: converged or not, iterations, inf-norms of the residual."""

    success: bool
    iterations: int
    residual_norm: float
    history: list[float]
    message: str


def newton(tr: NewtonSystem, bc, V0: np.ndarray, tol: float, max_iter: int,
           line_search: bool, deadline: float | None = None, time_limit: float | None = None
           ) -> tuple[np.ndarray, NewtonReport]:
    """Newton's method on the collocation equations, with a backtracking line search on
    0.5 |F|^2 (``line_search``) or full steps (``fast_newton``).

    Returns the last iterate and the report; ``success`` when the inf-norm of the residual
    is at most ``tol``. A singular step, a failed line search or ``time.perf_counter()``
    past ``deadline`` [s] before an iteration (the solve's ``time_limit`` [s], for the
    message) ends it unsuccessfully. Each iteration is reported to
    :mod:`flexinv.solvers.progress` (stage ``newton``).
    """
    V = V0.copy()
    F = tr.evaluate(V, bc)
    norm = float(np.abs(F).max())
    history = [norm]
    for it in range(1, max_iter + 1):
        if not np.isfinite(norm):
            return V, NewtonReport(False, it - 1, norm, history, "residual is not finite")
        if norm <= tol:
            return V, NewtonReport(True, it - 1, norm, history, "converged")
        if deadline is not None and time.perf_counter() > deadline:
            return V, NewtonReport(False, it - 1, norm, history,
                                   f"time limit {time_limit:g} s (options.timeout) reached")
        try:
            step = tr.newton_step(F, bc)
        except (RuntimeError, np.linalg.LinAlgError) as exc:  # singular Jacobian
            return V, NewtonReport(False, it - 1, norm, history, f"singular Jacobian: {exc}")
        alpha, phi0 = 1.0, 0.5 * _square_sum(F)
        # Newton's quadratic convergence takes |F| to about |F|^2: when that is below tol,
        # this step is likely the last, and its Jacobian is not needed
        last = norm * norm <= tol
        while True:
            V_try = flush_tiny(V + alpha * step)
            # also leaves the Jacobian there for the next step, unless ``last``
            F_try = tr.evaluate(V_try, bc, jacobian=not last)
            phi = 0.5 * _square_sum(F_try)
            if not line_search or (np.isfinite(phi) and phi <= (1 - 1e-4 * alpha) * phi0):
                break
            alpha *= 0.5
            if alpha < 1e-6:
                return V, NewtonReport(False, it - 1, norm, history,
                                       "line search failed: no decrease of the residual")
        V, F = V_try, F_try
        norm = float(np.abs(F).max())
        if last and norm > tol and it < max_iter:
            F = tr.evaluate(V, bc)  # not the last after all: the Jacobian for the next step
        history.append(norm)
        progress.report("newton", it, norm)
    ok = norm <= tol
    return V, NewtonReport(ok, max_iter, norm, history,
                           "converged" if ok else f"iteration limit {max_iter} reached")

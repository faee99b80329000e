"""Collocation on a mesh: the tableau of the collocation points and the interval mesh.

:class:`Collocation` holds the points tau_1..tau_d of Radau IIA or Gauss-Legendre
collocation of degree d and the Lagrange coefficients on [0, tau_1..tau_d]: per interval
of length h_k, sum_l C_lj X_kl = h_k f(X_kj) at the points and X_{k+1,0} = sum_l D_l X_kl
(continuity). :func:`mesh` places the intervals: uniform, or adapted to the motion (uniform
over the motion and its pre- and postactuation windows, with the motion's start and end as
mesh points, growing geometrically in the rest phases beyond, where the solution has
decayed below the tail tolerance). Used by the stable inversion (Sect. 3.2.5) and by the
OCP of method ``optimal``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

#: default interval length of the collocation mesh [s] when the number of intervals is not
#: given (of the active window of the adapted mesh, see :func:`mesh`). With Radau degree 7
#: at 10 ms, |h lambda| = 1.4 for the rig's unstable zero-dynamics eigenvalue.
DEFAULT_INTERVAL = 1e-2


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

    @functools.cached_property
    def _coefficients(self) -> np.ndarray:
        """The basis polynomials' coefficients, highest power first, one column each."""
        d = self.degree
        return np.array([np.pad(p.coeffs, (d + 1 - p.coeffs.size, 0)) for p in self._basis]).T

    def basis_values(self, s: np.ndarray) -> np.ndarray:
        """Lagrange basis on [0, tau_1..tau_d] at s in [0, 1], shape (len(s), d + 1)."""
        s = np.asarray(s, dtype=float)
        coef = self._coefficients
        # one row per basis polynomial: every step runs over contiguous memory
        out = np.repeat(coef[:1].T, s.size, axis=1)
        for row in coef[1:]:  # Horner's scheme, as numpy.polyval: the same rounding
            out *= s
            out += row[:, None]
        return np.ascontiguousarray(out.T)

    def interior_basis_values(self, s: np.ndarray) -> np.ndarray:
        """Lagrange basis on the collocation points tau_1..tau_d only, shape (len(s), d)."""
        return _lagrange(self.tau[1:], s)

    def quadrature_weights(self) -> np.ndarray:
        """int_0^1 of the Lagrange basis on the collocation points, shape (d,)."""
        s, wq = np.polynomial.legendre.leggauss(self.degree + 2)
        s, wq = 0.5 * (s + 1.0), 0.5 * wq
        return wq @ self.interior_basis_values(s)


def _lagrange(nodes: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The Lagrange basis of ``nodes`` at ``s``, shape (len(s), len(nodes)), in product
    form: l_j(s) = prod_{r != j} (s - t_r) / (t_j - t_r), from prefix and suffix products
    of the differences (no powers of s, which would lose digits at high degrees)."""
    s = np.asarray(s, dtype=float)
    n = nodes.size
    # one row per node: every product runs over contiguous memory of all the samples (a
    # cumulative product along the short axis of (len(s), n) loops per sample)
    diff = s[None, :] - nodes[:, None]
    pre = np.empty((n, s.size))
    suf = np.empty((n, s.size))
    pre[0] = 1.0
    suf[-1] = 1.0
    for j in range(1, n):  # 1 x diff is diff itself: the products of numpy.cumprod
        np.multiply(pre[j - 1], diff[j - 1], out=pre[j])
    for j in range(n - 2, -1, -1):
        np.multiply(suf[j + 1], diff[j + 1], out=suf[j])
    gap = nodes[:, None] - nodes[None, :]
    np.fill_diagonal(gap, 1.0)
    pre *= suf
    pre /= gap.prod(axis=1)[:, None]
    return np.ascontiguousarray(pre.T)


@functools.lru_cache(maxsize=32)
def polynomial_function(scheme: str, degree: int, width: int, interior: bool = False
                        ) -> ca.Function:
    """(values (width, L), s) -> sum_l l_l(s) values[:, l], shape (width,): the collocation
    polynomial through L points' values at s in [0, 1], with the Lagrange basis l_l of
    :meth:`Collocation.basis_values` (L = d + 1 points [0, tau_1..tau_d], by the same
    Horner steps) or, with ``interior``, of :meth:`Collocation.interior_basis_values`
    (L = d, the collocation points, by the same products). One sample: compiled and mapped
    over the samples (``solvers/codegen.py``), one call evaluates them all."""
    col = collocation(scheme, degree)
    s = ca.SX.sym("s")
    if interior:
        nodes = col.tau[1:]
        n = nodes.size
        diff = [s - float(x) for x in nodes]
        pre, suf = [ca.SX(1.0)] * n, [ca.SX(1.0)] * n
        for j in range(1, n):
            pre[j] = pre[j - 1] * diff[j - 1]
        for j in range(n - 2, -1, -1):
            suf[j] = suf[j + 1] * diff[j + 1]
        gap = nodes[:, None] - nodes[None, :]
        np.fill_diagonal(gap, 1.0)
        basis = [pre[j] * suf[j] / float(gap[j].prod()) for j in range(n)]
    else:
        coef = col._coefficients
        basis = [ca.SX(float(c)) for c in coef[0]]
        for row in coef[1:]:
            basis = [b * s + float(c) for b, c in zip(basis, row, strict=True)]
    values = ca.SX.sym("values", width, len(basis))
    out = values[:, 0] * basis[0]
    for j in range(1, len(basis)):
        out = out + values[:, j] * basis[j]
    return ca.Function(f"colloc_poly_{scheme}{degree}_{'z' if interior else 'x'}{width}",
                       [values, s], [out])


@functools.lru_cache(maxsize=32)
def collocation(scheme: str, degree: int) -> Collocation:
    """The (cached) collocation of ``scheme`` (``radau`` or ``legendre``) and ``degree``."""
    tau = np.array([0.0] + list(ca.collocation_points(degree, scheme)))
    return Collocation(scheme, degree, tau)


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
        across such a point loses orders of accuracy.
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


def trajectory_breaks(traj) -> tuple[float, ...]:
    """Start and end of the motion and of every segment of a sequence [s]."""
    out = list(traj.t_motion)
    for seg in getattr(traj, "segments", ()):
        out += list(seg.t_motion)
    return tuple(float(x) for x in out)

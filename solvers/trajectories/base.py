"""The base class of the desired trajectories, the path profiles and the field checks.

Every trajectory is a :class:`DesiredTrajectory`: r_d(t) with its time derivatives up to
:data:`MAX_ORDER`, at rest outside ``t_motion``. The primitives move along their path by a
rest-to-rest profile sigma(tau) (:data:`PROFILES`). The field checks below are the one set
every constructor applies to its arguments; they raise
:class:`~flexinv.schemas.errors.FlexinvError` (``invalid_task``, a ValueError) with the JSON
pointer of the field.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from flexinv.schemas.errors import FlexinvError

#: Highest time derivative :meth:`DesiredTrajectory.evaluate` returns.
MAX_ORDER = 4

#: Path profiles sigma(tau) on [0, 1] as polynomial coefficients, lowest power first.
#: Both are rest-to-rest; poly7 also has zero jerk at the ends (C3 when clipped).
PROFILES: dict[str, np.ndarray] = {
    "poly7": np.array([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0]),
    "quintic": np.array([0.0, 0.0, 0.0, 10.0, -15.0, 6.0]),
}
DEFAULT_PROFILE = "poly7"


# --------------------------------------------------------------------------- field checks


def fail(message: str, path: str, **details: Any) -> FlexinvError:
    """The ``invalid_task`` error of the field at ``path``."""
    return FlexinvError("invalid_task", message, path, details or None)


def check_keys(doc: Any, required: set[str], optional: set[str], path: str, what: str) -> None:
    if not isinstance(doc, Mapping):
        raise fail(f"{what} must be an object, got {type(doc).__name__}", path)
    for key in doc:
        if key not in required and key not in optional:
            known = ", ".join(sorted(required | optional))
            raise fail(f"unknown key {key!r} in {what} (allowed: {known})", f"{path}/{key}")
    for key in sorted(required):
        if key not in doc:
            raise fail(f"{what} lacks the required key {key!r}", f"{path}/{key}")


def check_number(value: Any, path: str, name: str) -> float:
    # bool is an int subclass; a JSON true is never a meant number
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise fail(f"{name} must be a number, got {value!r}", path)
    x = float(value)
    if not math.isfinite(x):
        raise fail(f"{name} must be finite, got {value!r}", path)
    return x


def check_positive(value: Any, path: str, name: str) -> float:
    x = check_number(value, path, name)
    if x <= 0.0:
        raise fail(f"{name} must be positive, got {x!r}", path)
    return x


def check_vector(value: Any, n: int, path: str, name: str) -> np.ndarray:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise fail(f"{name} must be a list of {n} numbers, got {value!r}", path)
    if len(value) != n:
        raise fail(
            f"{name} must have {n} entries (one per model output), got {len(value)}: {value!r}",
            path,
        )
    return np.array([check_number(v, f"{path}/{i}", f"{name}[{i}]") for i, v in enumerate(value)])


def check_times(value: Any, path: str, name: str, minimum: int) -> np.ndarray:
    """Strictly increasing finite times, at least ``minimum`` of them."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise fail(f"{name} must be a list of numbers, got {type(value).__name__}", path)
    if len(value) < minimum:
        raise fail(f"{name} needs at least {minimum} entries, got {len(value)}", path)
    t = np.array([check_number(v, f"{path}/{i}", f"{name}[{i}]") for i, v in enumerate(value)])
    bad = np.flatnonzero(np.diff(t) <= 0.0)
    if bad.size:
        i = int(bad[0]) + 1
        raise fail(
            f"{name} must be strictly increasing: {name}[{i}] = {float(t[i])!r} is not greater "
            f"than {name}[{i - 1}] = {float(t[i - 1])!r}",
            f"{path}/{i}",
        )
    return t


def check_rows(value: Any, n_rows: int, n_out: int, path: str, name: str) -> np.ndarray:
    """(n_rows, n_out) array; for one output a flat list of numbers is accepted too."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise fail(f"{name} must be a list of {n_rows} rows, got {type(value).__name__}", path)
    if len(value) != n_rows:
        raise fail(f"{name} must have {n_rows} rows (one per time), got {len(value)}", path)
    out = np.empty((n_rows, n_out))
    for i, row in enumerate(value):
        if n_out == 1 and not isinstance(row, Sequence | np.ndarray):
            row = [row]
        out[i] = check_vector(row, n_out, f"{path}/{i}", f"{name}[{i}]")
    return out


def check_profile(name: Any, path: str) -> str:
    """A known profile name; ``path`` is the trajectory's (the error names its /profile)."""
    if not isinstance(name, str) or name not in PROFILES:
        raise fail(
            f"unknown profile {name!r} (known: {', '.join(sorted(PROFILES))})", f"{path}/profile"
        )
    return name


def check_planar(n_out: int, kind: str, path: str) -> None:
    if n_out != 2:
        raise fail(
            f"a {kind!r} trajectory needs a model with 2 outputs, this one has {n_out}",
            f"{path}/kind",
        )


def check_bound(value: Any, n_out: int, path: str, name: str) -> np.ndarray:
    """A positive bound given as one number or one per output -> (n_out,)."""
    if isinstance(value, Sequence | np.ndarray) and not isinstance(value, str | bytes):
        vec = check_vector(value, n_out, path, name)
        for i, v in enumerate(vec):
            if v <= 0.0:
                raise fail(f"{name}[{i}] must be positive, got {float(v)!r}", f"{path}/{i}")
        return vec
    return np.full(n_out, check_positive(value, path, name))


def size_of(value: Any) -> int:
    """len(value) of a list-like value, else -1 (the check then names the type)."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        return -1
    return len(value)


def row_width(value: Any) -> int:
    """Width of the rows of a list-like of rows (1 for a flat list of numbers)."""
    if size_of(value) <= 0:
        return 1
    first = value[0]
    return size_of(first) if size_of(first) >= 0 else 1


# --------------------------------------------------------------------------- helpers


def as_times(t: Any) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(t, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f"t must be a scalar or have shape (N,), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"t must be finite, got {arr[~np.isfinite(arr)][:3]!r}")
    return arr


def check_order(order: int) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer):
        raise ValueError(f"order must be an integer, got {order!r}")
    if not 0 <= order <= MAX_ORDER:
        raise ValueError(f"order must be in [0, {MAX_ORDER}], got {order}")
    return int(order)


def profile_derivatives(profile: str, tau: np.ndarray, order: int) -> np.ndarray:
    """Path profile sigma(tau) and its tau-derivatives, held at rest outside [0, 1].

    Parameters
    ----------
    profile : str
        One of :data:`PROFILES`.
    tau : ndarray, shape (N,)
        Normalized time (t - t_start) / duration, not yet clipped.
    order : int
        Highest derivative.

    Returns
    -------
    ndarray, shape (order + 1, N)
        ``[sigma, dsigma/dtau, ...]``; 0 before, 1 after, derivatives 0 outside [0, 1].
    """
    coefs = _profile_coefficients(profile, order)
    inside = np.flatnonzero((tau > 0.0) & (tau < 1.0))
    ti = tau[inside]
    out = np.zeros((order + 1, tau.size))
    # exact values off the interval: the polynomial at 0 and 1 is 0 and 1 only up to rounding
    out[0, tau >= 1.0] = 1.0
    for k, coef in enumerate(coefs):
        out[k, inside] = _polyval(ti, coef)
    if order:  # the derivatives at the end points themselves (one-sided above the smoothness)
        ends = np.flatnonzero((tau == 0.0) | (tau == 1.0))
        for k, coef in enumerate(coefs[1:], start=1):
            out[k, ends] = _polyval(tau[ends], coef)
    return out


def _polyval(x: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """``numpy.polynomial.polynomial.polyval(x, coef)`` for a 1-d ``x`` and ``coef``
    (increasing powers): the same Horner steps, c_i + c x, in place (no temporaries)."""
    c = x * 0
    c += coef[-1]
    for ci in coef[-2::-1]:
        c *= x
        c += ci
    return c


@functools.lru_cache(maxsize=64)
def _profile_coefficients(profile: str, order: int) -> tuple[np.ndarray, ...]:
    """Coefficients of sigma and its derivatives up to ``order`` (increasing powers)."""
    coef = np.polynomial.Polynomial(PROFILES[profile])
    out = [coef.coef]
    for _ in range(order):
        coef = coef.deriv()
        out.append(coef.coef)
    return tuple(out)


def timed_profile(
    profile: str, t: np.ndarray, t_start: float, duration: float, order: int
) -> np.ndarray:
    """s(t) = sigma((t - t_start) / duration) and its time derivatives, shape (order+1, N)."""
    out = profile_derivatives(profile, (t - t_start) / duration, order)
    out[1:] /= duration ** np.arange(1, order + 1)[:, None]
    return out


def floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


# --------------------------------------------------------------------------- base class


class DesiredTrajectory:
    """A desired output trajectory r_d(t), at rest outside ``t_motion``.

    Attributes
    ----------
    kind : str
        The document's ``kind``.
    n_out : int
        Number of outputs (2 for the planar robot, 1 for the cart).
    t_motion : tuple of float
        (first, last) time in s at which r_d may move; outside it r_d is constant.
    start_pose : ndarray, shape (n_out,)
        r_d before ``t_motion[0]``.
    end_pose : ndarray, shape (n_out,)
        r_d after ``t_motion[1]``.
    """

    kind: ClassVar[str] = ""
    n_out: int
    t_motion: tuple[float, float]
    start_pose: np.ndarray
    end_pose: np.ndarray

    def evaluate(self, t: Any, order: int = 2) -> np.ndarray:
        """r_d and its time derivatives at the times ``t``.

        Parameters
        ----------
        t : float or array_like, shape (N,)
            Times in s, any values (r_d is at rest outside ``t_motion``).
        order : int, default 2
            Highest derivative, 0 to :data:`MAX_ORDER`. Derivatives above the trajectory's
            smoothness (jerk of ``quintic``, snap of ``poly7``) are the one-sided values and
            jump at the ends of the motion.

        Returns
        -------
        ndarray, shape (order + 1, N, n_out)
            ``[r_d, r_d', r_d'', ...]`` in m, m/s, m/s^2, ...; a scalar ``t`` gives N = 1.
        """
        return self._evaluate(as_times(t), check_order(order))

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        raise NotImplementedError

    def _at_rest_outside(self, t: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
        """The output array with the rest poses filled in before and after ``t_motion``
        (derivatives zero there), and the mask of the times inside the motion."""
        out = np.zeros((order + 1, t.size, self.n_out))
        t0, t1 = self.t_motion
        out[0, t < t0] = self.start_pose
        out[0, t > t1] = self.end_pose
        return out, (t >= t0) & (t <= t1)

    def to_document(self) -> dict:
        """The normalized JSON-able document (floats, defaults filled in)."""
        raise NotImplementedError

    @classmethod
    def from_document(cls, doc: Mapping, n_out: int, path: str) -> DesiredTrajectory:
        """Validate ``doc`` (its ``kind`` already matched) and build the trajectory."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_out={self.n_out}, t_motion={self.t_motion})"

"""The end-effector mass a rig really has, from a run's measured end-effector error.

After the motion the commanded actuators are at rest, and what is left of the
end-effector error is the free vibration of the flexible link's bending mode. With the
sliders held by their drives this is the locked-slider mode of the model's bending
coordinate q_e (the paper, Eq. 1 with the elastic coordinate of Sect. 2; the modal
stiffness k_e and the modal mass m_e = rhoA int phi^2 dx + m_E of the Ritz ansatz):

.. math::

    \\omega_e = \\sqrt{k_e / m_e}, \\qquad
    \\hat m_E = k_e / \\omega^2 - \\rho A \\int_0^l \\phi^2 \\, dx

so a fit of the measured vibration's angular frequency omega gives the end-effector mass
the rig moves (the model's tip mass plus any payload the model does not know). The fit is
a damped sinusoid A exp(-sigma t) sin(omega t + phi) + c, least squares on the error's
principal direction over the window in which the commanded actuators are at rest.

The locked-slider relation ignores the drives' compliance (the sliders are held by
position loops, not locked), which biases the estimate slightly. :func:`refine_tip_mass`
removes the bias by least squares of the whole run: with r_hat(t; m) the end-effector the
model's forward dynamics (Sect. 4.1.2, Eqs. 33 to 36, with the rig's drives) predicts for
the run's feedforward and a tip mass m, one Gauss-Newton step on

.. math::

    J(m) = \\sum_j |\\hat r(t_j; m) - r_{meas}(t_j)|^2

from the frequency estimate, with the sensitivity d r_hat / d m by a forward difference,
kept only when it lowers J.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flexinv.solvers.model import Model

__all__ = ["TIP_MASS", "MassFit", "ModeFit", "fit_free_vibration", "refine_tip_mass",
           "tip_mass_from_frequency"]

#: the model kinds' end-effector (tip) mass parameter
TIP_MASS = {"flexible_parallel_robot": "m_E", "flexible_cart": "m_tip"}


@dataclass(frozen=True)
class ModeFit:
    """A damped sinusoid fitted to a measured free vibration.

    Attributes
    ----------
    success : bool
        The window held at least one period of ``f_guess`` and the fit explains the
        signal (its residual RMS is below a tenth of the signal's).
    status : str
        ``fitted``, ``short_window`` or ``poor_fit``.
    message : str
    frequency : float
        Damped frequency omega / 2 pi [Hz].
    damping : float
        Decay rate sigma [1/s].
    amplitude : float
        |A| [m].
    residual : float
        RMS of the fit's residual [m].
    window : tuple of float
        The fitted time window [s].
    """

    success: bool
    status: str
    message: str
    frequency: float = math.nan
    damping: float = math.nan
    amplitude: float = math.nan
    residual: float = math.nan
    window: tuple[float, float] = (math.nan, math.nan)


def fit_free_vibration(t: np.ndarray, e: np.ndarray, t_rest: float, f_guess: float
                       ) -> ModeFit:
    """Fit the free vibration of ``e`` after ``t_rest``.

    Parameters
    ----------
    t : numpy.ndarray, shape (N,)
        Sample times [s].
    e : numpy.ndarray, shape (N, n_r)
        Measured end-effector error [m].
    t_rest : float
        The commanded actuators are at rest from here on [s].
    f_guess : float
        A starting frequency [Hz] (the model's mode); the fit starts from a few phases
        and from frequencies between half and twice it.

    Returns
    -------
    ModeFit
    """
    from scipy.optimize import least_squares

    w = t >= t_rest
    tw = t[w] - t_rest
    if tw.size < 8 or tw[-1] * f_guess < 1.0:
        return ModeFit(False, "short_window", f"{tw[-1] if tw.size else 0:.3g} s after the "
                       f"actuators' rest is less than a period at {f_guess:.3g} Hz")
    ew = np.asarray(e, dtype=float)[w].reshape(tw.size, -1)
    _, _, vt = np.linalg.svd(ew - ew.mean(axis=0), full_matrices=False)
    y = ew @ vt[0]
    scale = float(np.abs(y - y.mean()).max()) or 1.0

    def residual(p: np.ndarray) -> np.ndarray:
        a, sigma, omega, phase, c = p
        return (a * np.exp(-sigma * tw) * np.sin(omega * tw + phase) + c - y) / scale

    best = None
    for f0 in (0.5 * f_guess, 0.75 * f_guess, f_guess, 1.5 * f_guess):
        for phase in np.linspace(0.0, 2 * np.pi, 4, endpoint=False):
            r = least_squares(residual, [scale, 0.0, 2 * np.pi * f0, phase, float(y.mean())],
                              bounds=([-np.inf, -10.0, 0.25 * np.pi * f_guess, -np.inf,
                                       -np.inf], [np.inf, 100.0, 8 * np.pi * f_guess, np.inf,
                                                  np.inf]))
            if best is None or r.cost < best.cost:
                best = r
    a, sigma, omega, _, _ = best.x
    rms = float(np.sqrt(np.mean(best.fun**2))) * scale
    signal = float(np.sqrt(np.mean((y - y.mean()) ** 2)))
    window = (float(t_rest), float(t[-1]))
    ok = rms < 0.1 * signal
    return ModeFit(ok, "fitted" if ok else "poor_fit",
                   f"{omega / (2 * np.pi):.5g} Hz, decay {sigma:.3g} 1/s, residual "
                   f"{rms:.3g} m of {signal:.3g} m RMS", float(omega / (2 * np.pi)),
                   float(sigma), float(abs(a)), rms, window)


def tip_mass_from_frequency(model: Model, frequency: float) -> tuple[str, float]:
    """The end-effector mass whose locked-slider mode is at ``frequency`` (module
    docstring).

    Parameters
    ----------
    model : Model
        A model kind of :data:`TIP_MASS`.
    frequency : float
        The measured mode [Hz] (damped: the bending mode's damping ratio is of order 1e-2,
        which shifts it by 1e-4 relative).

    Returns
    -------
    (str, float)
        The parameter's name and its estimate [kg].

    Raises
    ------
    ValueError
        For a model kind without a tip mass, or a frequency whose estimate is not positive.
    """
    name = TIP_MASS.get(model.name)
    if name is None:
        raise ValueError(f"model {model.name!r} has no end-effector mass parameter to "
                         f"estimate (known: {sorted(TIP_MASS)})")
    k = model.constants
    link = k["m_e"] - float(model.parameters[name])  # the link's modal mass
    m = k["ke"] / (2 * np.pi * frequency) ** 2 - link
    if not m > 0:
        raise ValueError(f"a mode at {frequency:g} Hz needs a tip mass {m:.3g} kg <= 0")
    return name, float(m)


@dataclass(frozen=True)
class MassFit:
    """The least-squares refinement of a tip mass (:func:`refine_tip_mass`).

    Attributes
    ----------
    mass : float
        The refined estimate [kg] (``start`` when the step did not lower the residual).
    start : float
        The estimate the step started from [kg].
    residual_start, residual : float
        RMS of |r_hat(t_j; m) - r_meas(t_j)| at ``start`` and at ``mass`` [m].
    predictions : int
        Forward simulations run.
    residual_model : float
        RMS of |r_hat(t_j; m_model) - r_meas(t_j)| at the model's own mass [m], NaN when
        not computed; a learner keeps the model's mass when this is not above
        ``residual`` (the run is explained as well without a correction).
    """

    mass: float
    start: float
    residual_start: float
    residual: float
    predictions: int
    residual_model: float = math.nan


def refine_tip_mass(predict, r_meas: np.ndarray, start: float, step: float = 0.01
                    ) -> MassFit:
    """One Gauss-Newton step of the run's least squares in the tip mass (module docstring).

    Parameters
    ----------
    predict : callable
        mass [kg] -> the predicted end-effector at the run's samples, shape (N, n_r) [m].
    r_meas : numpy.ndarray, shape (N, n_r)
        The measured end-effector [m].
    start : float
        The first estimate [kg], > 0.
    step : float
        Relative step of the forward difference [-].

    Returns
    -------
    MassFit
    """
    r_meas = np.asarray(r_meas, dtype=float)
    d0 = np.asarray(predict(start), dtype=float) - r_meas
    h = step * start
    sens = (np.asarray(predict(start + h), dtype=float) - r_meas - d0) / h
    rms0 = float(np.sqrt(np.mean(np.sum(d0**2, axis=1))))
    denom = float(np.sum(sens**2))
    if not denom > 0:
        return MassFit(start, start, rms0, rms0, 2)
    mass = start - float(np.sum(sens * d0)) / denom
    if not mass > 0:
        return MassFit(start, start, rms0, rms0, 2)
    d1 = np.asarray(predict(mass), dtype=float) - r_meas
    rms1 = float(np.sqrt(np.mean(np.sum(d1**2, axis=1))))
    if rms1 >= rms0:
        return MassFit(start, start, rms0, rms0, 3)
    return MassFit(mass, start, rms0, rms1, 3)

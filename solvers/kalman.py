"""Single-DOF Kalman filter: actuator velocity from a quantised encoder (paper Sect. 4.1.1).

Each actuator position is treated as a linear single-degree-of-freedom system, a chain of
integrators, whose neglected dynamics enter as process noise ("single DOF filtering",
paper refs. [25, 33]). Two kinematic models are offered:

``"ca"`` (constant acceleration, default): state x = [s, s', s''], white jerk of power
spectral density ``process_psd`` [m^2/s^5];

``"cv"`` (constant velocity): state x = [s, s'], white acceleration of PSD ``process_psd``
[m^2/s^3].

The measurement is the encoder position with white noise of standard deviation
``measurement_std`` [m]; for a quantiser of resolution q the uniform quantisation error has
std q / sqrt(12). The filter runs with its steady-state gain (the discrete algebraic
Riccati equation is solved once), which is what a fixed-rate drive does: one predict and
one update cost a handful of multiply-adds, and the same arithmetic works on floats, numpy
arrays (one column per actuator) and CasADi symbols (the plant compiles it into its sample
function).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg


@dataclass(frozen=True)
class KalmanOptions:
    """Options of :class:`SingleDofKalman`.

    Attributes
    ----------
    sample_time : float
        Filter period [s] (the rig's 0.5 ms).
    measurement_std : float
        Encoder noise std [m]; default 1 um / sqrt(12), the quantisation error of a 1 um
        encoder.
    process_psd : float
        PSD of the white process noise: jerk [m^2/s^5] for ``"ca"``, acceleration
        [m^2/s^3] for ``"cv"``. The default 1e4 m^2/s^5 gives the constant-acceleration
        filter a velocity-estimate bandwidth of about 170 Hz at 0.5 ms (see
        :meth:`SingleDofKalman.bandwidth`).
    model : str
        ``"ca"`` or ``"cv"``.
    """

    sample_time: float = 5e-4
    measurement_std: float = 1e-6 / math.sqrt(12.0)
    process_psd: float = 1e3
    model: str = "ca"


class SingleDofKalman:
    """Steady-state Kalman filter of one kinematic chain of integrators.

    Attributes
    ----------
    A : ndarray, (n, n)
        Discrete transition matrix (n = 3 for ``"ca"``, 2 for ``"cv"``).
    K : ndarray, (n,)
        Steady-state (a-posteriori) Kalman gain.
    P : ndarray, (n, n)
        Steady-state a-priori error covariance.
    """

    def __init__(self, options: KalmanOptions | None = None):
        o = options or KalmanOptions()
        if o.model not in ("ca", "cv"):
            raise ValueError(f"KalmanOptions.model must be 'ca' or 'cv', got {o.model!r}")
        if o.sample_time <= 0 or o.measurement_std <= 0 or o.process_psd <= 0:
            raise ValueError("KalmanOptions: sample_time, measurement_std and process_psd "
                             "must be > 0")
        self.options = o
        h = o.sample_time
        if o.model == "ca":
            A = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
            # exact discretisation of white jerk of PSD qc
            Q = o.process_psd * np.array([
                [h**5 / 20, h**4 / 8, h**3 / 6],
                [h**4 / 8, h**3 / 3, h**2 / 2],
                [h**3 / 6, h**2 / 2, h]])
        else:
            A = np.array([[1.0, h], [0.0, 1.0]])
            Q = o.process_psd * np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]])
        n = A.shape[0]
        C = np.zeros((1, n))
        C[0, 0] = 1.0
        Rm = np.array([[o.measurement_std**2]])
        P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, Rm)
        self.A, self.C, self.Q, self.P = A, C, Q, P
        self.K = (P @ C.T / (C @ P @ C.T + Rm)).ravel()
        self.n = n

    def initial_state(self, position):
        """State at rest at ``position`` (scalar or (f_a,) array): shape (n,) or (n, f_a)."""
        position = np.asarray(position, dtype=float)
        x = np.zeros((self.n,) + position.shape)
        x[0] = position
        return x

    def step(self, x, z):
        """One predict + update with measurement ``z``.

        Parameters
        ----------
        x : sequence of length n
            Posterior state of the previous sample; each entry a float, an (f_a,) array or
            a CasADi expression (entries are combined with + and * only).
        z : float, array or CasADi expression
            Encoder position of this sample [m].

        Returns
        -------
        list of length n
            Posterior state of this sample: [s, s', (s'')].
        """
        A, K = self.A, self.K
        pred = [sum(A[i, j] * x[j] for j in range(self.n) if A[i, j] != 0.0)
                for i in range(self.n)]
        innov = z - pred[0]
        return [pred[i] + K[i] * innov for i in range(self.n)]

    def bandwidth(self) -> float:
        """-3 dB bandwidth [Hz] of the velocity estimate with respect to the true velocity.

        The transfer function from the measured position to the posterior state is
        evaluated on the unit circle; the velocity channel is divided by j*omega (the true
        velocity of a sinusoidal position) and the first frequency where its magnitude
        leaves [1/sqrt(2), sqrt(2)] is returned.
        """
        h = self.options.sample_time
        A, C, K = self.A, self.C, self.K.reshape(-1, 1)
        F = (np.eye(self.n) - K @ C) @ A  # x_k = F x_{k-1} + K z_k
        for f in np.geomspace(1.0, 0.5 / h, 2000):
            zf = np.exp(1j * 2 * np.pi * f * h)
            Hx = np.linalg.solve(np.eye(self.n) - F / zf, K).ravel()
            g = abs(Hx[1] / (1j * 2 * np.pi * f))
            if g < 1 / math.sqrt(2) or g > math.sqrt(2):
                return float(f)
        return 0.5 / h

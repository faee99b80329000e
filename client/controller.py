"""The rig-side controller interface: from measurements to the cascade's setpoints.

The rig client calls a controller once per rig sample (0.5 ms). At sample k it has the
measurement taken at t_k and returns the setpoint the drives use from t_k to t_{k+1}:
actuator positions and velocities (for the P position and PI velocity loops) and the
feedforward currents (Fig. 4). ``FeedforwardController`` streams a result unchanged
(Sect. 4.1.1); the LQR and feedback-linearization controllers (Sects. 4.1.2, 4.2) add
feedback from an estimate of the full state. The measurement is the rig's one record,
:class:`flexinv.schemas.samples.Measurement` (``r_true`` and ``q_true`` are the simulator's
truth, for validation only: controllers must not use them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

__all__ = ["Controller", "FeedforwardController", "Measurement", "Setpoint"]

import numpy as np

from flexinv.schemas.samples import Measurement
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult


@dataclass(frozen=True)
class Setpoint:
    """Setpoint of sample k for every actuator, shapes (f_a,): m, m/s, A."""

    k: int
    position: np.ndarray
    velocity: np.ndarray
    current: np.ndarray


class Controller(Protocol):
    """What the rig client drives; one instance per run.

    ``lookahead``: how many samples ahead of the newest measurement the controller's
    setpoints may be sent. 0 for feedback (each setpoint needs its measurement); an
    open-loop controller sets it > 0 and implements ``setpoint(k)``, so the stream runs
    pipelined instead of one round trip per sample.
    """

    name: str
    lookahead: int

    def reset(self, model: Model, result: InversionResult) -> None:
        """Prepare for streaming ``result`` (the feedforward) on ``model``'s rig."""

    def step(self, measurement: Measurement) -> Setpoint:
        """The setpoint for sample ``measurement.k`` (used from t_k to t_{k+1})."""

    # A controller that can follow a replacement of the running result mid-run
    # (``client/rig_replace.py``) also has ``prepare(new)`` (the replacement's reference,
    # computed before the splice without changing the controller: it may take long) and
    # ``splice(prepared, k)`` (follow it from sample k on, keeping every state: quick).


class FeedforwardController:
    """Feedforward with actuator feedback only (Fig. 4): the result's samples as they are.

    It never reads a measurement, so its setpoints are sent up to ``lookahead`` samples
    ahead (the rig buffers them by sample index).
    """

    name = "ff"
    lookahead = 256

    def reset(self, model: Model, result: InversionResult) -> None:
        self._act = model.actuated
        self._s, self._v, self._u = self.prepare(result)

    def prepare(self, new: InversionResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The setpoints of a replacement ``new`` (positions, velocities, currents)."""
        return new.q[:, self._act], new.qd[:, self._act], new.u

    def splice(self, prepared: tuple[np.ndarray, np.ndarray, np.ndarray], k: int) -> None:
        """Stream the prepared replacement from sample ``k`` on (its sample 0 there)."""
        self._s, self._v, self._u = (np.concatenate([a[:k], b]) for a, b in
                                     zip((self._s, self._v, self._u), prepared, strict=True))

    def setpoint(self, k: int) -> Setpoint:
        j = min(k, self._s.shape[0] - 1)
        return Setpoint(k, self._s[j], self._v[j], self._u[j])

    def step(self, measurement: Measurement) -> Setpoint:
        return self.setpoint(measurement.k)

"""What every simulated rig shares: the model's effects, the drives and the sensor noise.

Both plants (the reduced model's, :class:`flexinv.plant_sim.plant.Plant`, and the
finite-element one, :class:`flexinv.plant_sim.fe_plant.FEPlant`) run the same drives
(``plant_sim/drives.py``: position, velocity and current cascade on a Kalman filter of the
encoder) on the same plant-only effects (``plant_sim/effects.py``, with the supply and the
windings taken from the model) and draw the same sensor noise; :class:`DrivenRig` sets
them up once.
"""

from __future__ import annotations

import numpy as np

from flexinv.plant_sim.drives import Bandwidths, DriveGains, kalman_for
from flexinv.plant_sim.effects import PlantEffects
from flexinv.solvers.model import Model

__all__ = ["DrivenRig"]


class DrivenRig:
    """The drive setup of a simulated rig of ``model`` with plant-only ``effects``.

    Parameters
    ----------
    model : Model
        The nominal model: the drives are designed on it.
    effects : PlantEffects, optional
        Plant-only effects, completed from the model (:meth:`PlantEffects.for_model`).
    seed : int
        Seed of the sensor noise (``numpy.random.default_rng``).
    gains : DriveGains, optional
        Drive gains; default: designed at the pose of every reset from ``bandwidths``.
    bandwidths : Bandwidths, optional
        Targets of the gain design.
    cascade : bool
        False: the setpoint's current is the motor current (the electrics must be off).

    Raises
    ------
    ValueError
        ``cascade`` False with the electrics on.
    """

    def __init__(self, model: Model, effects: PlantEffects | None = None, seed: int = 0,
                 gains: DriveGains | None = None, bandwidths: Bandwidths | None = None,
                 cascade: bool = True):
        self.effects = e = (effects or PlantEffects()).for_model(model)
        if not cascade and e.electrics:
            raise ValueError(f"{type(self).__name__}(cascade=False) needs "
                             "PlantEffects(electrics=False)")
        self.nominal = model
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._gains_given = gains
        self.gains = gains
        self.bandwidths = bandwidths
        self.cascade = cascade
        self.kalman = kalman_for(e)
        self.k = 0

    @property
    def rest_speeds(self) -> np.ndarray:
        """Per actuator, the encoder speed below which the safe hold counts it at rest
        [m/s, or rad/s on a revolute joint], shape (f_a,)."""
        return np.array([a.rest_speed for a in self.effects.actuators])

    @property
    def speed_units(self) -> list[str]:
        """The unit of each actuator's speed: "m/s" (a slider) or "rad/s"."""
        return ["rad/s" if a["joint"] == "revolute" else "m/s" for a in self.nominal.actuators]

    @property
    def t(self) -> float:
        """Time of the current sample t_k [s]."""
        return self.k * self.effects.sample_time

    def _restart_noise(self, seed: int | None) -> None:
        """Restart the noise generator from ``seed`` (None: the last one), so a run after a
        reset is reproducible."""
        if seed is not None:
            self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)

    def _gain_vector(self, q0: np.ndarray) -> np.ndarray:
        """The drive gains (designed at the pose ``q0`` unless given), flat."""
        if self._gains_given is None:
            self.gains = DriveGains.design(self.nominal, self.effects, q0, self.bandwidths)
        return self.gains.vector()

    def _sensor_noise_std(self, model: Model, n_gauges: int) -> tuple[np.ndarray, np.ndarray]:
        """Standard deviations of the curvature noise [1/m], shape (n_gauges,), and of all
        noisy readings (curvatures, then the measured currents [A]), shape
        (n_gauges + f_a,)."""
        e = self.effects
        coeff = model.gauge_scales() if n_gauges else np.ones(0)
        kappa = e.curvature_noise * coeff * e.curvature_range_qe
        return kappa, np.concatenate([kappa, np.full(model.n_u, e.current_noise)])

"""Plant-only effects (the reference rig's specification, Sect. 3): what makes the
simulated rig differ from the model the solvers invert. Every effect is a field with its
default and a switch."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class PlantEffects:
    """Parameters of the simulated rig beyond the model.

    Attributes
    ----------
    friction : bool
        Slider friction on (default True): F = -Fc tanh(s'/v_eps) - dv s' on every actuated
        coordinate, applied as extra generalized force inside each integration stage.
    Fc : float
        Coulomb friction force [N] (default 3).
    dv : float
        Viscous friction coefficient [N s/m] (default 5).
    v_eps : float
        Velocity scale of the smooth Coulomb model [m/s] (default 1e-3).
    electrics : bool
        Motor electrics on (default True): L di/dt = v - R i - kF s' with the drive's
        voltage v saturated at +-v_max; off, the motor current equals the current command
        of the velocity loop (an ideal current amplifier).
    L : float or None
        Winding inductance [H]; None (the default): the model's ``drives.L``.
    R : float or None
        Winding resistance [Ohm]; None (the default): the model's ``drives.R``.
    v_max : float or None
        Supply voltage limit [V]; None (the default): the model's ``limits.voltage`` (72 V on
        the reference rig), or no saturation for a model without one.
    payload : float
        Unmodelled end-effector mass [kg] (default 0; the robustness case uses 0.4). The
        plant uses ``model.with_payload(payload)``; the bending damping stays nominal.
    encoder_resolution : float
        Encoder quantisation step [m] (default 1e-6; 0 switches quantisation off).
    curvature_noise : float
        Std of the white strain-gauge noise as a fraction of the gauge range (default 0.01;
        0 switches it off). Seeded: ``Plant(..., seed=N)``.
    curvature_range_qe : float
        The gauge range expressed as tip deflection [m] (default 0.01): the range of gauge
        k is |phi''(x_k)| * curvature_range_qe [1/m].
    current_noise : float
        Std of the white current-measurement noise [A] (default 0: the drive's current
        sensor is taken as exact).
    sample_time : float
        Sample time of the rig's real-time target [s] (default 5e-4).
    substeps : int
        RK4 substeps per sample (default 3, h = 0.167 ms: the friction's stiffest time
        constant m / (Fc / v_eps) = 0.67 ms is resolved with h lambda = 0.25; measured on
        the exact line task: 3 and 20 substeps differ by 2e-11 m in s and qe).
    """

    friction: bool = True
    Fc: float = 3.0
    dv: float = 5.0
    v_eps: float = 1e-3
    electrics: bool = True
    L: float | None = None
    R: float | None = None
    v_max: float | None = None
    payload: float = 0.0
    encoder_resolution: float = 1e-6
    curvature_noise: float = 0.01
    curvature_range_qe: float = 0.01
    current_noise: float = 0.0
    sample_time: float = 5e-4
    substeps: int = 3

    def __post_init__(self) -> None:
        for name in ("Fc", "dv", "v_eps", "L", "R", "v_max", "payload", "encoder_resolution",
                     "curvature_noise", "curvature_range_qe", "current_noise"):
            value = getattr(self, name)
            if value is not None and not value >= 0:
                raise ValueError(f"PlantEffects.{name} must be >= 0, got {value}")
        for name in ("v_eps", "L", "R", "v_max", "sample_time"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"PlantEffects.{name} must be > 0, got {getattr(self, name)}")
        if self.substeps < 1:
            raise ValueError(f"PlantEffects.substeps must be >= 1, got {self.substeps}")

    @classmethod
    def ideal(cls, **changes: Any) -> PlantEffects:
        """Every plant-only effect off (no friction, no electrics, exact sensors)."""
        base = dict(friction=False, electrics=False, encoder_resolution=0.0,
                    curvature_noise=0.0, current_noise=0.0)
        base.update(changes)
        return cls(**base)

    def for_model(self, model: Any) -> PlantEffects:
        """These effects with R, L and v_max taken from ``model`` where they are None.

        The drives of the simulated rig are the model's: its ``drives`` block (one R, L per
        motor; the plant's electrics take one value for all motors) and ``limits.voltage``.

        Raises
        ------
        ValueError
            The electrics are on, R or L is None and the model has no ``drives``, or its
            motors differ in R or L.
        """
        changes: dict[str, Any] = {}
        drives = getattr(model, "drives", None)
        for name in ("R", "L"):
            if getattr(self, name) is not None:
                continue
            if drives is None:
                if self.electrics:
                    raise ValueError(f"PlantEffects.{name}: model {model.name!r} has no "
                                     f"drives block; give {name} or switch the electrics off")
                continue
            values = drives[name]
            if max(values) != min(values):
                raise ValueError(f"PlantEffects.{name}: the simulated electrics take one value "
                                 f"for all motors, model {model.name!r} has {values}")
            changes[name] = float(values[0])
        if self.v_max is None:
            changes["v_max"] = float(model.limits.get("voltage", float("inf")))
        return dataclasses.replace(self, **changes) if changes else self

    def replace(self, **changes: Any) -> PlantEffects:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

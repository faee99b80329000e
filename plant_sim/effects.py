"""Plant-only effects (the reference rig's specification, Sect. 3): what makes the
simulated rig differ from the model the solvers invert. Every effect is a field with its
default and a switch.

The effects of each actuator (friction, encoder resolution, the safe hold's rest speed) are
in the units of the joint it drives: m, N for a slider, rad, N m for a revolute joint. They
come, field by field, from the first of: a value given here for all actuators
(``PlantEffects(Fc=...)``, ``--effect Fc=...``), the model document's ``effects`` of that
actuator (``schemas/model.schema.json``), the default of the joint's kind
(:func:`kind_defaults`). A slider's defaults are the reference rig's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

#: a slider's defaults, the reference rig's (Fc [N], dv [N s/m], v_eps [m/s], encoder [m],
#: rest speed [m/s]: one encoder step of 1 um per sample is 2e-3 m/s)
PRISMATIC_DEFAULTS = {"coulomb": 3.0, "viscous": 5.0, "coulomb_velocity": 1e-3,
                      "encoder_resolution": 1e-6, "rest_speed": 1e-2}
#: a revolute joint's Coulomb friction as a fraction of its peak torque (constant x current
#: limit): the reference rig's 3 N of 30 N/A x 6 A
REVOLUTE_COULOMB_FRACTION = 1.0 / 60.0
#: ... its viscous friction equals the Coulomb friction at this speed [rad/s] (the reference
#: rig's 3 N and 5 N s/m meet at 0.6 m/s)
REVOLUTE_VISCOUS_SPEED = 0.6
#: ... a 22-bit encoder per revolution [rad] (1.5 urad: 1.2 um at 0.8 m reach)
REVOLUTE_ENCODER_RESOLUTION = 2 * math.pi / 2**22
#: ... the rest speed of the safe hold [rad/s] and the smallest smoothing velocity [rad/s]
REVOLUTE_REST_SPEED = 1e-2
MIN_COULOMB_VELOCITY = 1e-3
#: the friction's stiffest rate Fc / (v_eps m) times the integration step, kept at most this
#: (the reference rig's 3 substeps give 0.21 for its 2.4 kg sliders)
FRICTION_STEP_RATE = 0.25


@dataclass(frozen=True)
class ActuatorEffects:
    """The plant-only effects of one actuator, in the units of its joint coordinate.

    Attributes
    ----------
    coulomb : float
        Coulomb friction Fc of F = -Fc tanh(v / coulomb_velocity) - viscous v [N or N m].
    viscous : float
        Viscous friction coefficient [N s/m or N m s/rad].
    coulomb_velocity : float or None
        Velocity scale of the smooth Coulomb model [m/s or rad/s]; None: the smallest that
        the plant's integration resolves, derived at every reset from the actuator's
        effective inertia m at the reset pose: max(MIN_COULOMB_VELOCITY,
        Fc h / (FRICTION_STEP_RATE m)) with h the RK4 step (a revolute joint's default: a
        joint driving a flexible link clamped to it moves little inertia at once).
    encoder_resolution : float
        Quantisation step of the actuator's encoder [m or rad] (0: exact).
    rest_speed : float
        The safe hold counts the actuator at rest once its encoder moves slower [m/s or
        rad/s].
    """

    coulomb: float
    viscous: float
    coulomb_velocity: float | None
    encoder_resolution: float
    rest_speed: float


def kind_defaults(model: Any) -> list[dict[str, float | None]]:
    """The effects of each of ``model``'s actuators before any override: its document's
    ``effects`` over the default of its joint kind (a slider: :data:`PRISMATIC_DEFAULTS`; a
    revolute joint: Coulomb friction ``REVOLUTE_COULOMB_FRACTION`` of the peak torque
    constant x ``limits.current``, viscous friction equal to it at
    ``REVOLUTE_VISCOUS_SPEED``, a 22-bit encoder, ``REVOLUTE_REST_SPEED``, the smoothing
    velocity derived at reset)."""
    out = []
    i_max = float(model.limits.get("current", 1.0))
    for j, act in enumerate(model.actuators):
        if act["joint"] == "prismatic":
            base: dict[str, float | None] = dict(PRISMATIC_DEFAULTS)
        else:
            constant = float(model.B_const[model.actuated[j], j])
            fc = REVOLUTE_COULOMB_FRACTION * constant * i_max
            base = {"coulomb": fc, "viscous": fc / REVOLUTE_VISCOUS_SPEED,
                    "coulomb_velocity": None,
                    "encoder_resolution": REVOLUTE_ENCODER_RESOLUTION,
                    "rest_speed": REVOLUTE_REST_SPEED}
        base.update(act.get("effects", {}))
        out.append(base)
    return out


@dataclass(frozen=True)
class PlantEffects:
    """Parameters of the simulated rig beyond the model.

    Attributes
    ----------
    friction : bool
        Actuator friction on (default True): F = -Fc tanh(s'/v_eps) - dv s' on every actuated
        coordinate, applied as extra generalized force inside each integration stage.
    Fc : float or None
        Coulomb friction of every actuator [N, or N m on a revolute joint]; None (the
        default): each actuator's own (:func:`kind_defaults`; 3 N on a slider).
    dv : float or None
        Viscous friction coefficient of every actuator [N s/m, or N m s/rad]; None: each
        actuator's own (5 N s/m on a slider).
    v_eps : float or None
        Velocity scale of the smooth Coulomb model [m/s, or rad/s]; None: each actuator's
        own (1e-3 m/s on a slider).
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
    encoder_resolution : float or None
        Encoder quantisation step of every actuator [m, or rad]; 0 switches quantisation
        off; None (the default): each actuator's own (1e-6 m on a slider).
    rest_speed : float or None
        Speed below which the safe hold counts every actuator at rest [m/s, or rad/s];
        None (the default): each actuator's own (1e-2 m/s on a slider).
    actuators : tuple of ActuatorEffects or None
        The effects of each actuator, in the order of the model's inputs: filled by
        :meth:`for_model` (None before).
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
    Fc: float | None = None
    dv: float | None = None
    v_eps: float | None = None
    electrics: bool = True
    L: float | None = None
    R: float | None = None
    v_max: float | None = None
    payload: float = 0.0
    encoder_resolution: float | None = None
    curvature_noise: float = 0.01
    curvature_range_qe: float = 0.01
    current_noise: float = 0.0
    sample_time: float = 5e-4
    substeps: int = 3
    rest_speed: float | None = None
    actuators: tuple[ActuatorEffects, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("Fc", "dv", "v_eps", "L", "R", "v_max", "payload", "encoder_resolution",
                     "curvature_noise", "curvature_range_qe", "current_noise", "rest_speed"):
            value = getattr(self, name)
            if value is not None and not value >= 0:
                raise ValueError(f"PlantEffects.{name} must be >= 0, got {value}")
        for name in ("v_eps", "L", "R", "v_max", "sample_time", "rest_speed"):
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
        """These effects with R, L and v_max taken from ``model`` where they are None, and
        the effects of each actuator (``actuators``: the values given here for all, else
        the model document's, else the joint kind's, :func:`kind_defaults`).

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
        if self.actuators is None or len(self.actuators) != model.n_u:
            changes["actuators"] = self.actuator_effects(model)
        return dataclasses.replace(self, **changes) if changes else self

    def actuator_effects(self, model: Any) -> tuple[ActuatorEffects, ...]:
        """The effects of each of ``model``'s actuators: ``actuators`` where given, else the
        values given here for all over the document's and the joint kind's
        (:func:`kind_defaults`)."""
        if self.actuators is not None and len(self.actuators) == model.n_u:
            return self.actuators
        given = {"coulomb": self.Fc, "viscous": self.dv, "coulomb_velocity": self.v_eps,
                 "encoder_resolution": self.encoder_resolution, "rest_speed": self.rest_speed}
        return tuple(ActuatorEffects(**{k: v if given[k] is None else given[k]
                                        for k, v in own.items()})
                     for own in kind_defaults(model))

    def replace(self, **changes: Any) -> PlantEffects:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def describe_actuators(model: Any, effects: PlantEffects | None = None) -> list[dict[str, Any]]:
    """The plant-only effects of each of ``model``'s actuators as the simulated rig applies
    them (``effects``, default: the defaults; :meth:`PlantEffects.actuator_effects`), with
    the joint's kind and units: ``flexinv models`` and the rig's status show them. A
    ``coulomb_velocity`` of None is derived at every reset."""
    e = effects or PlantEffects()
    out = []
    for j, (act, a) in enumerate(zip(model.actuators, e.actuator_effects(model),
                                     strict=True)):
        rotary = act["joint"] == "revolute"
        out.append({"input": model.u_names[j], "coordinate": model.q_names[model.actuated[j]],
                    "joint": act["joint"], "friction": e.friction, **dataclasses.asdict(a),
                    "units": {"position": "rad" if rotary else "m",
                              "force": "N m" if rotary else "N"}})
    return out

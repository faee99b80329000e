"""A finite-element plant of the reference rig, built with Exudyn: the check of the reduced
model (one assumed mode in the chord frame, the paper's Sect. 3.1 and Eqs. 1-3) against a
converged, geometrically exact beam model of the same mechanism.

The mechanism is the one of the ``flexible_parallel_robot`` model, with the same parameters:

* link 2 is a chain of ``elements`` ANCF cable elements (``ObjectANCFCable2D``, nodes
  ``NodePoint2DSlope1``): a geometrically exact Euler-Bernoulli beam of mass per length
  ``rhoA2`` and bending stiffness ``EI``, with the end-effector mass ``m_E`` (plus any
  payload) as a point mass on its tip node. The elements are split at the material point
  ``lL`` so that the joint L sits on a node;
* the sliders are point masses ``m_s1``, ``m_s2`` on the rail (a coordinate constraint
  y = 0 each: a prismatic joint along x), their x coordinates either prescribed (a
  coordinate constraint with a moving offset) or driven by a force;
* link 1 is one rigid body (``ObjectRigidBody2D``) of mass ``rhoA1 l1`` with the point
  mass ``m_L`` at L lumped into it (node at the common centre of mass);
* revolute joints (``ObjectJointRevolute2D``): slider 2 - link 1 at B, slider 1 - node 0
  of link 2 at A, and the loop closure link 1 - the node of link 2 at L.

Damping. The reduced model damps the bending coordinate with de qe' (modal damping of
ratio zeta), i.e. with de = (de / ke) ke: stiffness-proportional. The cable element's
bending damping d_K adds the virtual work of d_K kappa' delta kappa; with
d_K = (de / ke) EI its dissipation on the assumed-mode shape v = phi qe is
(de / ke) int EI phi''^2 dx qe'^2 = de qe'^2, the reduced model's exactly. The first FE
mode therefore has the damping ratio zeta (its shape is close to phi); higher modes,
absent from the reduced model, get zeta omega_k / omega_1 (stiffness-proportional). The
constant uses the nominal m_E, so a payload changes the mass and not the damping, as in
the reduced model.

The axial stiffness EA is not a parameter of the (inextensible) reduced model. The default,
1e7 N, is the order of a steel or aluminium strip of the link's EI (EA / EI = 12 / h^2 for
a rectangular section of height h, a few millimetres); much stiffer links (EA / EI far
beyond 1e6 1/m^2) make the few-element cable lock: it converges more slowly in the element
count.

Time integration is Exudyn's generalized-alpha method with index-3 constraints (position
level, so the joints close to the Newton tolerance at every step); the prescribed
slider positions are the constraint offsets at the end of each step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flexinv.plant_sim.driven_rig import DrivenRig
from flexinv.plant_sim.drives import N_DRIVE_STATE, quantise
from flexinv.plant_sim.effects import MIN_COULOMB_VELOCITY
from flexinv.schemas.samples import Measurement
from flexinv.solvers.model import Model, robot_shape
from flexinv.solvers.result import InversionResult

#: the model kind this plant is built for
FE_MODEL = "flexible_parallel_robot"


def _exudyn():
    """Exudyn and its item interface, imported on first use (a C++ extension: the rest of
    flexinv runs without it)."""
    import exudyn
    from exudyn import itemInterface

    return exudyn, itemInterface


@dataclass(frozen=True)
class FEOptions:
    """Discretization and integrator of the finite-element plant."""

    elements: int = 8
    """Number of ANCF cable elements of link 2 (>= 2); split between [0, lL] and [lL, l2]
    in proportion to the lengths, at least one element on each."""

    axial_stiffness: float = 1e7
    """Axial stiffness EA of link 2 [N]; the reduced model is inextensible."""

    steps_per_sample: int = 1
    """Generalized-alpha steps per sample time (step h = Ts / steps_per_sample)."""

    spectral_radius: float = 0.9
    """Spectral radius at infinity of generalized-alpha (< 1 with index-3 constraints):
    numerical damping of the unresolved axial modes; at the bending mode (h omega about
    0.01) it is negligible."""

    newton_tolerance: float = 1e-12
    """Tolerance of the Newton iteration of each step on the norm of its increment of the
    coordinates [m] (Exudyn's residual mode 1): the force residual itself has a round-off
    floor set by the axial forces (EA times strain) that grows with the element count."""

    def __post_init__(self) -> None:
        if not isinstance(self.elements, int) or isinstance(self.elements, bool) \
                or self.elements < 2:
            raise ValueError(f"FEOptions.elements must be an integer >= 2, got "
                             f"{self.elements!r}")
        if not isinstance(self.steps_per_sample, int) or self.steps_per_sample < 1:
            raise ValueError(f"FEOptions.steps_per_sample must be an integer >= 1, got "
                             f"{self.steps_per_sample!r}")
        if not self.axial_stiffness > 0:
            raise ValueError(f"FEOptions.axial_stiffness must be > 0 [N], got "
                             f"{self.axial_stiffness!r}")
        if not 0.0 <= self.spectral_radius < 1.0:
            raise ValueError(f"FEOptions.spectral_radius must lie in [0, 1), got "
                             f"{self.spectral_radius!r}")
        if not self.newton_tolerance > 0:
            raise ValueError(f"FEOptions.newton_tolerance must be > 0, got "
                             f"{self.newton_tolerance!r}")


@dataclass
class FERig:
    """One assembled Exudyn system of the rig and the handles of its items.

    ``x_nodes`` (elements + 1,) are the material coordinates of link 2's nodes [m];
    ``joint_node`` is the index of the node at L; ``slider_reference`` (2,) the x
    reference positions of the sliders [m] (the constraint offsets and Exudyn's
    coordinates are displacements from them).
    """

    system: Any  # exudyn.SystemContainer (owns mbs)
    mbs: Any
    x_nodes: np.ndarray
    joint_node: int
    cable_nodes: list[Any]
    cable_objects: list[Any]
    slider_nodes: list[Any]
    slider_constraints: list[Any]
    slider_loads: list[Any]
    slider_reference: np.ndarray
    link1_body: Any
    link1_marker_L: Any
    sensors: dict[str, Any] = field(default_factory=dict)


def _node_split(p: dict[str, Any], n: int) -> tuple[np.ndarray, int]:
    lL, l2 = float(p["lL"]), float(p["l2"])
    n1 = min(max(1, round(n * lL / l2)), n - 1)
    xs = np.concatenate([np.linspace(0.0, lL, n1 + 1), np.linspace(lL, l2, n - n1 + 1)[1:]])
    return xs, n1


def _check_model(model: Model) -> None:
    if model.name != FE_MODEL:
        raise ValueError(f"model: the finite-element plant is built for {FE_MODEL!r}, "
                         f"got {model.name!r}")


def bending_damping(model: Model) -> float:
    """d_K = (de / ke) EI [N m^2 s]: the cable's bending damping whose dissipation on the
    assumed mode equals the reduced model's modal damping de qe'^2."""
    c = model.constants
    return float(model.parameters["EI"]) * c["de"] / c["ke"]


def build_fe_rig(model: Model, q0: np.ndarray, options: FEOptions | None = None,
                 payload: float = 0.0, sliders: str = "prescribed",
                 friction: tuple[float, float, float] | None = None,
                 sensors: bool = True) -> FERig:
    """Assemble the finite-element rig at the chain coordinates ``q0``, at rest.

    Parameters
    ----------
    model : Model
        The ``flexible_parallel_robot`` model (its parameters; ``model.payload`` counts).
    q0 : (5,) ndarray
        Initial chain coordinates [qe, s1, s2, a1, a2]; link 2 starts in the deflection
        phi(x) qe of the chord frame at a1r = a1 - phi'(0) qe (the reduced model's pose).
    options : FEOptions, optional
    payload : float
        Extra end-effector mass [kg] on top of ``model.payload``.
    sliders : str
        ``prescribed`` (x coordinates held by coordinate constraints whose offsets move
        them) or ``force`` (free along the rail, a coordinate load each).
    friction : (Fc, dv, v_eps), optional
        ``force`` only: slider friction F = -Fc tanh(s'/v_eps) - dv s' [N, N s/m, m/s] as a
        force element between the rail and each slider (inside the implicit step).
    sensors : bool
        Record the end-effector, the joints and the sliders in Exudyn sensors at every
        written step (``FERig.sensors``); the sample-by-sample plant reads the state
        directly instead.

    Returns
    -------
    FERig
        Assembled (``mbs.Assemble()`` done).
    """
    _check_model(model)
    if sliders not in ("prescribed", "force"):
        raise ValueError(f"sliders must be 'prescribed' or 'force', got {sliders!r}")
    opt = options or FEOptions()
    exu, ii = _exudyn()
    p = model.parameters
    q0 = np.asarray(q0, dtype=float).ravel()
    if q0.shape != (5,):
        raise ValueError(f"q0 must have the 5 chain coordinates {model.q_names}, got "
                         f"shape {q0.shape}")
    qe, s1, s2, a1, a2 = q0
    phi, dphi, _ = robot_shape(p)
    a1r = a1 - dphi(0.0) * qe
    c, s = math.cos(a1r), math.sin(a1r)
    rot = np.array([[-c, s], [-s, -c]])  # R(a1r) of the reduced model
    l1 = float(p["l1"])
    xs, n1 = _node_split(p, opt.elements)

    sc = exu.SystemContainer()
    mbs = sc.AddSystem()
    origin = np.array([s1, 0.0])
    nodes = []
    for x in xs:
        pos = origin + rot @ np.array([x, phi(x) * qe])
        slope = rot @ np.array([1.0, dphi(x) * qe])
        # a unit slope is an unstrained fibre: the deflected start without axial prestress
        slope /= np.linalg.norm(slope)
        nodes.append(mbs.AddNode(ii.NodePoint2DSlope1(referenceCoordinates=[*pos, *slope])))
    d_k = bending_damping(model)
    cables = []
    for k in range(opt.elements):
        cables.append(mbs.AddObject(ii.ObjectANCFCable2D(
            length=float(xs[k + 1] - xs[k]), massPerLength=float(p["rhoA2"]),
            bendingStiffness=float(p["EI"]), axialStiffness=opt.axial_stiffness,
            bendingDamping=d_k, nodeNumbers=[nodes[k], nodes[k + 1]])))
    m_tip = float(p["m_E"]) + model.payload + payload
    if m_tip > 0:
        mbs.AddObject(ii.ObjectMassPoint2D(mass=m_tip, nodeNumber=nodes[-1]))

    ground = mbs.AddNode(ii.NodePointGround())
    m_ground = mbs.AddMarker(ii.MarkerNodeCoordinate(nodeNumber=ground, coordinate=0))
    slider_nodes, slider_constraints, slider_loads = [], [], []
    for pos_x, mass in ((s1, p["m_s1"]), (s2, p["m_s2"])):
        n = mbs.AddNode(ii.NodePoint2D(referenceCoordinates=[pos_x, 0.0]))
        mbs.AddObject(ii.ObjectMassPoint2D(mass=float(mass), nodeNumber=n))
        mx = mbs.AddMarker(ii.MarkerNodeCoordinate(nodeNumber=n, coordinate=0))
        my = mbs.AddMarker(ii.MarkerNodeCoordinate(nodeNumber=n, coordinate=1))
        mbs.AddObject(ii.ObjectConnectorCoordinate(markerNumbers=[m_ground, my]))
        if sliders == "prescribed":
            slider_constraints.append(
                mbs.AddObject(ii.ObjectConnectorCoordinate(markerNumbers=[m_ground, mx])))
        else:
            slider_loads.append(mbs.AddLoad(ii.LoadCoordinate(markerNumber=mx, load=0.0)))
            if friction is not None:
                mbs.AddObject(ii.ObjectConnectorCoordinateSpringDamper(
                    markerNumbers=[m_ground, mx], stiffness=0.0, damping=0.0,
                    springForceUserFunction=_friction_force(*friction)))
        slider_nodes.append(n)

    m1, m_L = float(p["rhoA1"]) * l1, float(p["m_L"])
    m_link1 = m1 + m_L
    xc = (m1 * l1 / 2 + m_L * l1) / m_link1
    inertia = m1 * l1**2 / 12 + m1 * (l1 / 2 - xc) ** 2 + m_L * (l1 - xc) ** 2
    e1 = np.array([math.cos(a2), math.sin(a2)])
    n_b = mbs.AddNode(ii.NodeRigidBody2D(referenceCoordinates=[*(np.array([s2, 0.0])
                                                                + xc * e1), a2]))
    body = mbs.AddObject(ii.ObjectRigidBody2D(mass=m_link1, inertia=inertia, nodeNumber=n_b))
    m_B = mbs.AddMarker(ii.MarkerBodyPosition(bodyNumber=body, localPosition=[-xc, 0, 0]))
    m_L1 = mbs.AddMarker(ii.MarkerBodyPosition(bodyNumber=body, localPosition=[l1 - xc, 0, 0]))

    def node_marker(n):
        return mbs.AddMarker(ii.MarkerNodePosition(nodeNumber=n))

    mbs.AddObject(ii.ObjectJointRevolute2D(markerNumbers=[node_marker(slider_nodes[1]), m_B]))
    mbs.AddObject(ii.ObjectJointRevolute2D(markerNumbers=[node_marker(slider_nodes[0]),
                                                          node_marker(nodes[0])]))
    mbs.AddObject(ii.ObjectJointRevolute2D(markerNumbers=[m_L1, node_marker(nodes[n1])]))

    rig = FERig(sc, mbs, xs, n1, nodes, cables, slider_nodes, slider_constraints, slider_loads,
                np.array([s1, s2]), body, m_L1)
    out = exu.OutputVariableType.Position
    rig.sensors = {} if not sensors else {
        "tip": mbs.AddSensor(ii.SensorNode(nodeNumber=nodes[-1], outputVariableType=out,
                                           storeInternal=True, writeToFile=False)),
        "L_link2": mbs.AddSensor(ii.SensorNode(nodeNumber=nodes[n1], outputVariableType=out,
                                               storeInternal=True, writeToFile=False)),
        "L_link1": mbs.AddSensor(ii.SensorBody(bodyNumber=body, localPosition=[l1 - xc, 0, 0],
                                               outputVariableType=out, storeInternal=True,
                                               writeToFile=False)),
        "A_link2": mbs.AddSensor(ii.SensorNode(nodeNumber=nodes[0], outputVariableType=out,
                                               storeInternal=True, writeToFile=False)),
        "slider1": mbs.AddSensor(ii.SensorNode(nodeNumber=slider_nodes[0],
                                               outputVariableType=out, storeInternal=True,
                                               writeToFile=False)),
        "slider2": mbs.AddSensor(ii.SensorNode(nodeNumber=slider_nodes[1],
                                               outputVariableType=out, storeInternal=True,
                                               writeToFile=False)),
    }
    mbs.Assemble()
    return rig


def _flat_drive_law(fn):
    """The drive law with its inputs and outputs each stacked into one vector, compiled
    (one buffer call per sample)."""
    import casadi as ca

    from flexinv.solvers.codegen import compiled

    args = [ca.SX.sym(fn.name_in(k), fn.size1_in(k)) for k in range(fn.n_in())]
    outs = fn(*args)
    flat = ca.Function("fe_plant_drive_law", [ca.vertcat(*args)], [ca.vertcat(*outs)])
    return compiled(flat)


def _friction_force(fc: float, dv: float, v_eps: float):
    """The spring-damper force of the slider friction (Exudyn applies minus this value to
    the slider's coordinate, marker 1)."""

    def force(mbs, t, item, displacement, velocity, stiffness, damping, offset):
        return fc * math.tanh(velocity / v_eps) + dv * velocity

    return force


def locked_slider_frequencies(model: Model, q0: np.ndarray | None = None,
                              options: FEOptions | None = None, payload: float = 0.0,
                              count: int = 3) -> np.ndarray:
    """The lowest undamped eigenfrequencies of the FE rig with both sliders locked [Hz].

    The sliders are held by their coordinate constraints at fixed offsets; Exudyn projects
    the linearized M and K on the null space of the constraint Jacobian. The first value
    is the bending mode the reduced model represents with sqrt(ke / m_e).

    Parameters
    ----------
    q0 : (5,) ndarray, optional
        Pose (default: the inverse kinematics of the reference line's start (0, -0.55)).
    count : int
        Number of frequencies returned.

    Returns
    -------
    ndarray, shape (count,)
    """
    if q0 is None:
        q0 = model.ik_guess(np.array([0.0, -0.55]))
    rig = build_fe_rig(model, q0, options, payload)
    values, _ = rig.mbs.ComputeODE2Eigenvalues(convert2Frequencies=False,
                                               useAbsoluteValues=True)
    return np.sqrt(np.abs(np.asarray(values)[:count])) / (2 * math.pi)


def _settings(exu, options: FEOptions, step: float, n_steps: int, t0: float,
              write_period: float, linear_solver: str = "EXUdense"):
    st = exu.SimulationSettings()
    ti = st.timeIntegration
    ti.startTime = t0
    ti.endTime = t0 + n_steps * step
    ti.numberOfSteps = n_steps
    ti.verboseMode = 0
    ti.generalizedAlpha.spectralRadius = options.spectral_radius
    ti.generalizedAlpha.computeInitialAccelerations = True
    ti.newton.residualMode = 1
    ti.newton.relativeTolerance = options.newton_tolerance
    ti.newton.absoluteTolerance = options.newton_tolerance
    ti.adaptiveStep = False
    # dense LU at these sizes (about 50 unknowns); Eigen's is the faster one when every
    # call starts with a new Jacobian (the sample-by-sample plant)
    st.linearSolver.solverType = getattr(exu.LinearSolverType, linear_solver)
    st.solution.file.write = False
    st.solution.sensors.writePeriod = write_period
    st.show.computationTime = False
    st.show.statistics = False
    return st


@dataclass
class FERun:
    """Outcome of a run of the FE rig with prescribed sliders.

    Attributes
    ----------
    success, status, message
        status 0: the run reached the end; 2: the solver failed (``message`` says where).
    t : (N,) sample times [s]
    r : (N, 2) exact end-effector (tip node of link 2) [m]
    sliders : (N, 2) slider positions s1, s2 [m]
    closure : (N,) loop-closure residual |r_L(link 1) - r_L(link 2)| at the joint L [m]
    joint_A : (N,) residual of the joint A (slider 1 - node 0 of link 2) [m]
    steps : int
        Generalized-alpha steps taken.
    newton_iterations : int
        Newton iterations over the run.
    wall_time : float
        Wall time of the integration [s] (not of the assembly).
    diagnostics : dict
        Options, element count, initial speed of the result, step size.
    """

    success: bool
    status: int
    message: str
    t: np.ndarray
    r: np.ndarray
    sliders: np.ndarray
    closure: np.ndarray
    joint_A: np.ndarray
    steps: int = 0
    newton_iterations: int = 0
    wall_time: float = 0.0
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def tracking_error(self, r_desired: np.ndarray) -> dict[str, float]:
        """e_max and e_rms [m] of the 2-D end-effector error against ``r_desired`` (N, 2),
        the same measure as the rig report's."""
        e = np.linalg.norm(self.r - np.asarray(r_desired)[: self.t.size], axis=1)
        return {"e_max": float(e.max()), "e_rms": float(np.sqrt(np.mean(e**2))),
                "t_e_max": float(self.t[int(np.argmax(e))])}


def _actuator_path(result: InversionResult, columns: list[int]):
    """The sliders' prescribed motion between the samples: the piecewise quintic that
    matches the result's positions, velocities and accelerations at every sample (C2)."""
    from scipy.interpolate import BPoly

    y = np.stack([result.q[:, columns], result.qd[:, columns], result.qdd[:, columns]],
                 axis=1)  # (N, 3 derivatives, f_a)
    return BPoly.from_derivatives(result.t, y)


def simulate_prescribed_fe(model: Model, result: InversionResult,
                           options: FEOptions | None = None, payload: float = 0.0) -> FERun:
    """Run the FE rig with the sliders prescribed exactly from an inversion result.

    The actuated columns of ``result.q`` (``result.names["actuated"]``) are the slider
    positions at the sample times; between samples they follow the quintic through the
    result's q, q', q'' (exact at every sample). The rig starts in the result's first pose
    ``result.q[0]`` at rest. This is the physical meaning of the feedforward with ideal
    position-controlled actuators, here on a plant that is not the inverted model.

    Parameters
    ----------
    model : Model
        The model the result was computed on (``flexible_parallel_robot``).
    result : InversionResult
        Its ``t`` must be uniformly sampled.
    options : FEOptions, optional
    payload : float
        Unmodelled end-effector mass [kg].

    Returns
    -------
    FERun
        The end-effector, slider and closure signals at the result's sample times.
    """
    _check_model(model)
    opt = options or FEOptions()
    exu, _ = _exudyn()
    names = result.names
    if "actuated" not in names or "q" not in names:
        raise ValueError("result.names must list 'q' and 'actuated'")
    if list(names["q"]) != list(model.q_names):
        raise ValueError(f"result.names['q'] = {names['q']} are not the coordinates of "
                         f"{model.name} {model.q_names}")
    columns = [list(names["q"]).index(n) for n in names["actuated"]]
    if [model.q_names[c] for c in columns] != ["s1", "s2"]:
        raise ValueError(f"result.names['actuated'] must be ['s1', 's2'], got "
                         f"{names['actuated']}")
    t = np.asarray(result.t, dtype=float)
    if t.size < 2:
        raise ValueError("result.t must hold at least two samples")
    ts = float(t[1] - t[0])
    if not ts > 0 or np.max(np.abs(np.diff(t) - ts)) > 1e-9 * max(1.0, abs(t[-1])):
        raise ValueError("result.t must be uniformly sampled")
    speed0 = float(np.abs(result.qd[0]).max())
    if speed0 > 1e-6:
        raise ValueError(f"result.qd[0]: the FE rig starts at rest, the result moves at "
                         f"{speed0:.3g} (m or rad)/s at t = {t[0]} s")

    rig = build_fe_rig(model, result.q[0], opt, payload)
    h = ts / opt.steps_per_sample
    n_steps = (t.size - 1) * opt.steps_per_sample
    step_times = t[0] + h * np.arange(n_steps + 1)
    path = _actuator_path(result, columns)
    offsets = path(step_times) - rig.slider_reference  # (n_steps + 1, 2)
    offsets[0] = result.q[0, columns] - rig.slider_reference
    mbs, cons = rig.mbs, rig.slider_constraints
    for j, c in enumerate(cons):
        mbs.SetObjectParameter(c, "offset", float(offsets[0, j]))
    t0 = float(t[0])

    def pre_step(mbs_, t_end):
        # Exudyn passes the time at the END of the step: index-3 constraints then hold the
        # sliders exactly at the prescribed positions of the step's end.
        n = int(round((t_end - t0) / h))
        n = min(max(n, 0), n_steps)
        mbs_.SetObjectParameter(cons[0], "offset", float(offsets[n, 0]))
        mbs_.SetObjectParameter(cons[1], "offset", float(offsets[n, 1]))
        return True

    mbs.SetPreStepUserFunction(pre_step)
    settings = _settings(exu, opt, h, n_steps, t0, ts)
    solver = exu.MainSolverImplicitSecondOrder()
    started = time.perf_counter()
    try:
        ok = solver.SolveSystem(mbs, settings)
        message = "run complete" if ok else "the Newton iteration failed"
    except (RuntimeError, ValueError) as exc:  # Exudyn raises on a failed step
        ok, message = False, f"the FE simulation failed: {exc}"
    wall = time.perf_counter() - started
    newton = int(solver.it.newtonStepsCount)

    data = {k: np.asarray(mbs.GetSensorStoredData(s)) for k, s in rig.sensors.items()}
    n_rec = min(t.size, *(d.shape[0] for d in data.values()))
    rec_t = data["tip"][:n_rec, 0]
    if ok and (n_rec != t.size or np.max(np.abs(rec_t - t)) > 0.25 * ts):
        ok, message = False, (f"the FE run recorded {n_rec} of {t.size} samples on the "
                              "result's grid")

    def xy(k):
        return data[k][:n_rec, 1:3]

    diag = {"elements": opt.elements, "axial_stiffness": opt.axial_stiffness,
            "steps_per_sample": opt.steps_per_sample, "step": h,
            "spectral_radius": opt.spectral_radius, "bending_damping": bending_damping(model),
            "payload": model.payload + payload, "n_coordinates":
            int(mbs.systemData.ODE2Size()) + int(mbs.systemData.AEsize())}
    return FERun(
        success=bool(ok), status=0 if ok else 2, message=message, t=rec_t, r=xy("tip"),
        sliders=np.column_stack([xy("slider1")[:, 0], xy("slider2")[:, 0]]),
        closure=np.linalg.norm(xy("L_link1") - xy("L_link2"), axis=1),
        joint_A=np.linalg.norm(xy("A_link2") - xy("slider1"), axis=1),
        steps=n_steps, newton_iterations=newton, wall_time=wall, diagnostics=diag)


# --------------------------------------------------------------------------------------
# The FE rig with the drives: the step interface of the reduced plant
# --------------------------------------------------------------------------------------

class FEPlant(DrivenRig):
    """The simulated rig on the finite-element model, with the reduced plant's drives,
    effects and step interface (:class:`flexinv.plant_sim.plant.Plant`).

    Per sample (0.5 ms): the drive law of every motor (``plant_sim/drives.py``) on the
    readings of t_k gives the voltage held over the sample; then ``steps_per_sample``
    generalized-alpha steps of the FE rig (one integration over the plant's life, in a
    thread that waits for each sample's voltages), the sliders free along the rail, each
    pushed by kF i. The motor electrics L i' = v - R i - kF s' are solved exactly over each step
    (linear in i) with the slider speed of the step's start: a staggered coupling whose
    lag, one step, is short against the electrical time constant of the slider,
    m R / kF^2 (9 ms on the reference rig). The slider friction
    F = -Fc tanh(s'/v_eps) - dv s' is a force element inside the implicit step, so its
    stiff regularization is integrated implicitly. Sensors: encoders (quantised), the
    curvature of link 2 at the gauges (the FE beam's, noisy), measured currents.

    Parameters
    ----------
    model : Model
        The nominal ``flexible_parallel_robot`` model (drives designed on it).
    effects : PlantEffects, optional
        Plant-only effects; ``effects.payload`` is added to the FE end-effector mass;
        ``effects.substeps`` is not used (the FE rig's steps are ``options``).
    seed : int
        Sensor-noise seed.
    gains, bandwidths
        As for :class:`~flexinv.plant_sim.plant.Plant`.
    cascade : bool
        False: the setpoint's current is the motor current (electrics must be off).
    options : FEOptions, optional
    """

    def __init__(self, model: Model, effects=None, seed: int = 0, gains=None,
                 bandwidths=None, cascade: bool = True, options: FEOptions | None = None):
        from flexinv.plant_sim.drives import drive_law

        _check_model(model)
        super().__init__(model, effects, seed, gains, bandwidths, cascade)
        e = self.effects
        self.model = model
        self.options = options or FEOptions()
        n_a = model.n_u
        self._kF = np.array([float(model.B_const[a, j]) for j, a in enumerate(model.actuated)])
        self._drive_fn = _flat_drive_law(drive_law(n_a, list(self._kF), self.kalman,
                                                   e.sample_time))
        n_z = self._drive_fn.size1_out(0) - 3 * n_a
        # flat drive-law input [z, y, im, sp, gains, opt] and output [z', i_cmd, v, v^]
        sizes = [n_z, n_a, n_a, 3 * n_a, 5 * n_a + 1, 3]
        edges = np.cumsum([0, *sizes])
        self._din = np.zeros(edges[-1])
        self._dout = np.zeros(n_z + 3 * n_a)
        self._dsl = {k: slice(int(a), int(b)) for k, a, b in
                     zip(("z", "y", "im", "sp", "gains", "opt"), edges[:-1], edges[1:],
                         strict=True)}
        self._buf, self._eval = self._drive_fn.buffer()
        self._buf.set_arg(0, memoryview(self._din))
        self._buf.set_res(0, memoryview(self._dout))
        self._din[self._dsl["opt"]] = [1.0 if cascade else 0.0, e.v_max,
                                       1.0 if e.electrics else 0.0]
        self._n_z = n_z
        self._gauges = [float(x) for x in model.parameters["x_gauges"]]
        _, self._noise_std = self._sensor_noise_std(model, len(self._gauges))
        self.rig: FERig | None = None
        self.sample = None

    # ------------------------------------------------------------------ state
    @property
    def q(self) -> np.ndarray:
        """Chain coordinates [qe, s1, s2, a1, a2] of the FE state at t_k (the reduced
        model's meaning: qe the tip deflection normal to the chord A-L), (5,)."""
        return self._q.copy()

    @property
    def currents(self) -> np.ndarray:
        return self._i.copy()

    @property
    def x_i(self) -> np.ndarray:
        """[q_i, q_i'] in the reduced forward model's independent coordinates at t_k, the
        truth of a run's record; q_i' by the backward difference over the last sample
        (zero at t_0), shape (2 f_i,)."""
        from flexinv.solvers.forward_model import forward_model

        ind = list(forward_model(self.nominal).partition.independent)
        qd = (self._q - self._q_prev) / self.effects.sample_time
        return np.concatenate([self._q[ind], qd[ind]])

    @property
    def drive_estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """The drives' own estimate (their Kalman filters) of the actuator positions [m] and
        velocities [m/s] at t_k, shapes (f_a,): where the rig's safe hold starts."""
        z = self._din[self._dsl["z"]]
        return z[0::N_DRIVE_STATE].copy(), z[1::N_DRIVE_STATE].copy()

    # ------------------------------------------------------------------ control
    def reset(self, q0: np.ndarray, qd_i0: np.ndarray | None = None,
              currents: np.ndarray | None = None, seed: int | None = None):
        """Build the FE rig at rest at chain coordinates ``q0``; returns the readings of t_0.

        ``qd_i0`` must be None or zero: the FE rig starts at rest."""
        from flexinv.plant_sim.drives import initial_drive_state
        from flexinv.schemas.errors import FlexinvError

        if qd_i0 is not None and np.any(np.asarray(qd_i0) != 0):
            raise ValueError("qd_i0: the FE plant starts at rest")
        self._restart_noise(seed)
        q0 = np.asarray(q0, dtype=float).ravel()
        if q0.shape != (self.model.n_q,):
            raise FlexinvError("invalid_task", f"initial pose has {q0.size} coordinates, the "
                               f"model {self.model.name} has {self.model.n_q}")
        self.close()
        self._exu, _ = _exudyn()
        e, opt = self.effects, self.options
        self.rig = build_fe_rig(self.model, q0, opt, e.payload, sliders="force",
                                      friction=self._friction() if e.friction else None,
                                      sensors=False)
        self._h = e.sample_time / opt.steps_per_sample
        self.k = 0
        self._i = np.zeros(self.model.n_u) if currents is None else \
            np.asarray(currents, dtype=float).copy()
        self._din[self._dsl["gains"]] = self._gain_vector(q0)
        self._index_state()
        self._q = self._chain_coordinates()
        self._q_prev = self._q.copy()
        enc = self._quantise(self._q[1:3])
        self._din[self._dsl["z"]] = initial_drive_state(self.kalman, enc)
        self.sample = self._readings(np.zeros(self.model.n_u))
        self._start_solver()
        return self.sample

    def step(self, position: np.ndarray, velocity: np.ndarray, current: np.ndarray):
        """Advance one sample with the setpoint (shapes (f_a,): m, m/s, A); returns the
        readings of t_{k+1} (a :class:`~flexinv.schemas.samples.Measurement`)."""
        if self.sample is None:
            raise RuntimeError("FEPlant.reset() must be called before step()")
        s, d, n_a = self.sample, self._dsl, self.model.n_u
        d_in, sp = self._din, d["sp"].start
        d_in[d["y"]] = s.encoders
        d_in[d["im"]] = s.currents
        d_in[sp: sp + n_a] = position
        d_in[sp + n_a: sp + 2 * n_a] = velocity
        d_in[sp + 2 * n_a: sp + 3 * n_a] = current
        self._eval()
        n_z = self._n_z
        d_in[d["z"]] = self._dout[:n_z]
        i_cmd = self._dout[n_z: n_z + n_a].copy()
        volt = self._dout[n_z + n_a: n_z + 2 * n_a].copy()
        self._command.put((volt, i_cmd))
        self._wait_parked()
        self.k += 1
        self._q_prev = self._q
        self._q = self._chain_coordinates()
        self.sample = self._readings(volt)
        return self.sample

    def close(self) -> None:
        """Stop the integration and release the Exudyn system (a later :meth:`reset`
        builds a new one)."""
        thread = getattr(self, "_thread", None)
        if thread is not None and thread.is_alive():
            self._command.put(None)
            thread.join(timeout=10.0)
        self._thread = None
        self.rig = None

    def __del__(self) -> None:
        self.close()

    # ------------------------------------------------------------------ integration
    # One generalized-alpha integration runs for the whole life of the rig in a thread of
    # its own (one SolveSystem: Exudyn keeps its algorithmic accelerations and reuses its
    # Jacobian across steps, which a restart per sample would not). At the first step of
    # every sample its pre-step function parks the integration, tells step() so, and
    # waits for the sample's voltages; step() reads the state only while it is parked.

    def _start_solver(self) -> None:
        import queue
        import threading

        e, opt, rig = self.effects, self.options, self.rig
        exu, mbs, kF, h = self._exu, rig.mbs, self._kF, self._h
        m = opt.steps_per_sample
        # the run is ended by close(); its end time only has to lie beyond any use
        n_steps = m * 10**9
        settings = _settings(exu, opt, h, n_steps, 0.0, n_steps * h,
                             linear_solver="EigenDense")
        # the thread's functions hold no reference to self, so that an FEPlant dropped
        # without close() is collected and __del__ stops its thread
        self._command = command = queue.SimpleQueue()
        self._parked = parked = queue.SimpleQueue()
        start_of_step = exu.ConfigurationType.StartOfStep
        a = math.exp(-e.R * h / e.L)
        avg = (1 - a) * e.L / (e.R * h)  # mean of the exponential over a step
        state = {"step": 0, "cmd": None}
        cur, slider_x = self._i, self._slider_x  # the motor currents, updated in place

        def pre_step(mbs_, t):
            if state["step"] % m == 0:
                parked.put(True)
                state["cmd"] = command.get()
                if state["cmd"] is None:
                    return False
            state["step"] += 1
            volt, i_cmd = state["cmd"]
            if e.electrics:
                speed = mbs_.systemData.GetODE2Coordinates_t(start_of_step)[slider_x]
                i_inf = (volt - kF * speed) / e.R
                force_current = i_inf + (cur - i_inf) * avg
                cur[:] = i_inf + (cur - i_inf) * a
            else:
                cur[:] = force_current = i_cmd
            for j, load in enumerate(rig.slider_loads):
                mbs_.SetLoadParameter(load, "load", float(kF[j] * force_current[j]))
            return True

        def run():
            try:
                ok = exu.MainSolverImplicitSecondOrder().SolveSystem(mbs, settings)
                message = "the integration stopped" if ok else "the Newton iteration failed"
            except (RuntimeError, ValueError) as exc:
                message = str(exc)
            parked.put(message)

        mbs.SetPreStepUserFunction(pre_step)
        self._thread = threading.Thread(target=run, name="fe-plant", daemon=True)
        self._thread.start()
        self._wait_parked()

    def _wait_parked(self) -> None:
        from flexinv.schemas.errors import FlexinvError

        msg = self._parked.get()
        if msg is not True:
            self._thread = None
            raise FlexinvError("solver_failed", f"the FE plant simulation failed at "
                               f"t = {self.t:.4f} s: {msg}")

    # ------------------------------------------------------------------ readings
    def _index_state(self) -> None:
        """Indices into Exudyn's ODE2 coordinate vector (displacements from the reference
        coordinates) of the nodes read every sample."""
        mbs, rig = self.rig.mbs, self.rig

        def entries(node, n):
            k = mbs.GetNodeODE2Index(node)
            ref = np.asarray(mbs.GetNodeParameter(node, "referenceCoordinates"), dtype=float)
            return np.arange(k, k + n), ref[:n]

        rows = [entries(rig.cable_nodes[0], 4), entries(rig.cable_nodes[rig.joint_node], 2),
                entries(rig.cable_nodes[-1], 2), entries(rig.slider_nodes[0], 1),
                entries(rig.slider_nodes[1], 1),
                entries(mbs.GetObjectParameter(rig.link1_body, "nodeNumber"), 3)]
        self._rows = np.concatenate([r[0] for r in rows])
        self._ref = np.concatenate([r[1] for r in rows])
        self._slider_x = self._rows[[8, 9]]
        # parked in a pre-step function, the finished step's state is the start-of-step
        # configuration (the current one may hold the next step's predictor)
        self._configuration = self._exu.ConfigurationType.StartOfStep
        xs = rig.x_nodes
        self._gauge_points = []
        for xg in self._gauges:
            k = min(max(int(np.searchsorted(xs, xg, side="right")) - 1, 0), len(xs) - 2)
            self._gauge_points.append((rig.cable_objects[k], [float(xg - xs[k]), 0.0, 0.0]))

    def _state(self) -> np.ndarray:
        """[A (x, y, slope x, slope y), L (x, y), tip (x, y), s1, s2, link 1 (x, y, angle)]
        of the current state."""
        return self._ref + self.rig.mbs.systemData.GetODE2Coordinates(
            self._configuration)[self._rows]

    def _chain_coordinates(self) -> np.ndarray:
        """[qe, s1, s2, a1, a2] of the FE state in the reduced model's definitions: the
        chord A-L gives a1r, the tip's offset normal to it qe, the slope at A gives
        a1 (a1r plus the elastic slope at the joint), link 1's rotation a2."""
        x = self._state()
        self._tip = x[6:8]
        chord = x[4:6] - x[0:2]
        a1r = math.atan2(-chord[1], -chord[0])
        qe = (x[6] - x[0]) * math.sin(a1r) - (x[7] - x[1]) * math.cos(a1r)  # R(a1r) [0, 1]
        a1 = math.atan2(-x[3], -x[2])
        return np.array([qe, x[8], x[9], a1, x[12]])

    def constraint_residual(self) -> float:
        """Loop-closure residual |r_L(link 1) - r_L(link 2)| at t_k [m]."""
        mbs, ov = self.rig.mbs, self._exu.OutputVariableType
        a = np.asarray(mbs.GetMarkerOutput(self.rig.link1_marker_L, ov.Position,
                                           configuration=self._configuration))[:2]
        return float(np.linalg.norm(a - self._state()[4:6]))

    def curvatures(self) -> np.ndarray:
        """Curvature of link 2 at the gauges [1/m]: the cable's material curvature, whose
        sign is the reduced model's phi''(x_k) qe (the chord frame's y' axis is the
        cable's normal)."""
        get, out = self.rig.mbs.GetObjectOutputBody, self._exu.OutputVariableType.CurvatureLocal
        return np.array([float(get(obj, out, localPosition=local,
                                   configuration=self._configuration))
                         for obj, local in self._gauge_points])

    def _friction(self) -> tuple[float, float, float]:
        """(Fc, dv, v_eps) of the sliders (one force element law for both)."""
        laws = {(a.coulomb, a.viscous, a.coulomb_velocity or MIN_COULOMB_VELOCITY)
                for a in self.effects.actuators}
        if len(laws) != 1:
            raise ValueError(f"the FE plant takes one friction law for both sliders, the "
                             f"effects give {sorted(laws)}")
        return laws.pop()

    def _quantise(self, enc: np.ndarray) -> np.ndarray:
        return quantise(enc, [a.encoder_resolution for a in self.effects.actuators])

    def _readings(self, volt: np.ndarray) -> Measurement:
        noise = self._noise_std * self.rng.standard_normal(self._noise_std.size)
        n_g = len(self._gauges)
        return Measurement(self.k, self.t, self._quantise(self._q[1:3]),
                           self.curvatures() + noise[:n_g], self._i + noise[n_g:],
                           self._tip.copy(), self._q.copy(), np.asarray(volt, dtype=float))

"""Declarative planar mechanisms: a model of the problem class (the paper, Eqs. 2 and 4)
derived from a description document instead of Python code.

A mechanism document (``schemas/model.schema.json``, field ``mechanism``) lists bodies
(sliders, rigid links, flexible Euler-Bernoulli links), the joints that attach each body to
its parent or to the ground, the revolute joints that close kinematic loops, the actuators,
the output point and the sensors. From it this module writes down what a built-in model
writes by hand (:class:`~flexinv.solvers.model.Kinematics`): the kinetic energy T (exact
Gauss-Legendre quadrature of the velocity field), the elastic potential V, modal damping,
the input matrix B, the geometric constraints c(q) of the loop closures, the output r(q; w)
with its redefinition (Eq. 32) and the sensors. :class:`~flexinv.solvers.model.Model`
derives M and f from them exactly as for the built-ins, so every solver works unchanged.

Kinematics. Every body has a floating frame: an origin O and an angle theta. A material
point x of a body sits at

    p(x) = O + R(theta) [x, v(x)]^T,    v(x) = sum_k phi_k(x) q_k     (flexible links)

(v = 0 for rigid links; a slider's points lie on its axis). A revolute joint sets the
child's angle to the parent's tangent angle at the joint plus the joint coordinate plus a
constant offset; a chord frame subtracts the link's own elastic slope at the joint, so that
the coordinate measures the rotation of the joint including the slope (as on the reference
rig, a1r = a1 - phi'(0) q_e). The deformation is linear in the dynamics; the output keeps
the axial foreshortening 0.5 int_0^x v'^2 dxi of the output body and scales the deformation
of every flexible body on the path from the ground to the output point by w (the frames'
rigid motion is not scaled). With the model option ``geometric_stiffening``
(:class:`~flexinv.solvers.model_kind.ModelOptions`) every material point of a flexible link
keeps that foreshortening too, in T, in the closures and at the joints on the link.

Assumed modes. ``static``: the static deflection shape under a transverse tip load, pinned
at the two support points of a chord frame or clamped at x = 0 in a tangent frame.
``polynomial``: the Ritz basis (x/l)^2, ..., (x/l)^(n+1) of a clamped link (tangent frame).
The Ritz vectors are combined into the link's modes with the frame held fixed (generalized
eigenvectors of the link's stiffness and mass), each scaled to unit largest deflection, so
that the modal damping ratio gives a diagonal damping matrix (Rayleigh dissipation).

The mechanism moves in a horizontal plane: no gravity.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flexinv.schemas import model_source
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model_kind import (
    Kinematics,
    ModelKind,
    ModelOptions,
    ModelStructure,
    gauss_legendre,
    shortening_matrix,
    stiffening_energy,
)

SX = ca.SX

#: Documented caps (also in ``schemas/model.schema.json``): beyond them a document is
#: refused with ``invalid_task``; they bound the size of the symbolic model.
MAX_DOCUMENT_BYTES = model_source.MAX_DOCUMENT_BYTES
MAX_BODIES = 8
MAX_MODES = 4
MAX_CLOSURES = 4
MAX_POINT_MASSES = 8
MAX_GAUGES = 16

#: Gauss-Legendre points per polynomial piece: exact to degree 15 (products of two shape
#: functions of degree <= 5, times 1 or x)
_QUADRATURE_POINTS = 8

_ROOT = "/model/mechanism"


def _fail(path: str, message: str, details: dict | None = None) -> FlexinvError:
    return FlexinvError("invalid_task", message, path, details)


# --------------------------------------------------------------------------------------
# resolving numbers and parameter references
# --------------------------------------------------------------------------------------

class _Resolver:
    """Numbers of the document; a string names an entry of ``parameters``.

    It records which parameters feed fields that must be positive or non-negative, so that
    the loader's override checks (``MAX_OVERRIDE_RATIO``) apply to them.
    """

    def __init__(self, params: Mapping[str, Any]):
        self.params = params
        self.positive: set[str] = set()
        self.nonnegative: set[str] = set()

    def number(self, value: Any, path: str, sign: str = "", lo: float | None = None,
               hi: float | None = None) -> float:
        name = None
        where = path
        if isinstance(value, str):
            name = value
            if name not in self.params:
                raise _fail(path, f"{path}: unknown parameter {name!r}; known: "
                            f"{sorted(self.params)}")
            value = self.params[name]
            where = f"/model/parameters/{name}"
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise _fail(where, f"{path} must be a finite number, got {value!r}")
        label = path if name is None else f"{path} (parameter {name})"
        if sign == "positive":
            if name:
                self.positive.add(name)
            if value <= 0:
                raise _fail(where, f"{label} = {value} must be > 0")
        elif sign == "nonnegative":
            if name:
                self.nonnegative.add(name)
            if value < 0:
                raise _fail(where, f"{label} = {value} must be >= 0")
        if lo is not None and value < lo or hi is not None and value > hi:
            raise _fail(where, f"{label} = {value} lies outside [{lo}, {hi}]")
        return float(value)

    def numbers(self, value: Any, path: str, **kw) -> list[float]:
        """A list of numbers, or the name of a list parameter."""
        if isinstance(value, str) and isinstance(self.params.get(value), list):
            base = f"/model/parameters/{value}"
            out = []
            for k, v in enumerate(self.params[value]):
                try:
                    out.append(self.number(v, f"{path}/{k}", **kw))
                except FlexinvError as exc:
                    raise _fail(f"{base}/{k}", exc.message) from None
            return out
        if not isinstance(value, list):
            value = [value]
        return [self.number(v, f"{path}/{k}", **kw) for k, v in enumerate(value)]


# --------------------------------------------------------------------------------------
# assumed modes of a flexible link
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ShapeBasis:
    """Piecewise polynomial shape functions phi_k(x), k < n, on [0, length].

    ``pieces`` is a list of (lo, hi, (n,) list of numpy Polynomials); a point on a break
    belongs to the left piece.
    """

    length: float
    pieces: tuple

    @property
    def n(self) -> int:
        return len(self.pieces[0][2])

    def _piece(self, x: float):
        for _lo, hi, polys in self.pieces:
            if x <= hi:
                return polys
        return self.pieces[-1][2]

    def phi(self, x: float, d: int = 0) -> np.ndarray:
        """phi_k^(d)(x), shape (n,)."""
        return np.array([p.deriv(d)(x) if d else p(x) for p in self._piece(float(x))])

    def nodes(self, upto: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Legendre nodes and weights, exact per piece, on [0, upto]."""
        upto = self.length if upto is None else upto
        xs, ws = [], []
        for lo, hi, _ in self.pieces:
            hi = min(hi, upto)
            if hi > lo:
                x, w = gauss_legendre(lo, hi, _QUADRATURE_POINTS)
                xs.append(x)
                ws.append(w)
        return (np.concatenate(xs), np.concatenate(ws)) if xs else (np.zeros(0), np.zeros(0))

    def integral(self, da: int, db: int, upto: float | None = None) -> np.ndarray:
        """int_0^upto phi^(da) phi^(db)^T dx, shape (n, n)."""
        out = np.zeros((self.n, self.n))
        for x, w in zip(*self.nodes(upto), strict=True):
            out += w * np.outer(self.phi(x, da), self.phi(x, db))
        return out

    def transformed(self, T: np.ndarray) -> ShapeBasis:
        """The basis psi_j = sum_k phi_k T[k, j]."""
        pieces = tuple((lo, hi, [sum((polys[k] * T[k, j] for k in range(len(polys))),
                                     np.polynomial.Polynomial([0.0]))
                                 for j in range(T.shape[1])])
                       for lo, hi, polys in self.pieces)
        return ShapeBasis(self.length, pieces)


def _static_chord_shape(length: float, b: float) -> ShapeBasis:
    """Pinned at 0 and b < length, unit transverse load at the tip, phi(length) = 1.

    The bending moment is linear on both pieces, so phi is cubic on each and C2 at b:
    phi = x (x^2 - b^2) / (2 a b (a + b)) on [0, b] and
    xi (2 a b + 3 a xi - xi^2) / (2 a^2 (a + b)) on [b, length], xi = x - b, a = length - b.
    """
    P = np.polynomial.Polynomial
    a = length - b
    left = P([0.0, -b * b, 0.0, 1.0]) / (2 * a * b * (a + b))
    xi = P([-b, 1.0])
    right = xi * (2 * a * b + 3 * a * xi - xi**2) / (2 * a**2 * (b + a))
    return ShapeBasis(length, ((0.0, b, [left]), (b, length, [right])))


def _static_clamped_shape(length: float) -> ShapeBasis:
    """Clamped at 0, unit transverse load at the tip: (3 l x^2 - x^3) / (2 l^3)."""
    p = np.polynomial.Polynomial([0.0, 0.0, 3 * length, -1.0]) / (2 * length**3)
    return ShapeBasis(length, ((0.0, length, [p]),))


def _polynomial_shapes(length: float, n: int) -> ShapeBasis:
    """Ritz basis (x / l)^(k + 2), k < n, of a clamped link."""
    polys = [np.polynomial.Polynomial([0.0] * (k + 2) + [1.0 / length ** (k + 2)])
             for k in range(n)]
    return ShapeBasis(length, ((0.0, length, polys),))


# --------------------------------------------------------------------------------------
# the resolved mechanism
# --------------------------------------------------------------------------------------

@dataclass
class Body:
    """One body with resolved numbers (internal)."""

    name: str
    kind: str  # slider, rigid_link, flexible_link
    mass: float = 0.0  # slider mass [kg]
    origin: np.ndarray | None = None  # slider rail origin [m]
    axis: np.ndarray | None = None  # slider unit direction
    length: float = 0.0  # [m]
    rhoA: float = 0.0  # [kg/m]
    inertia: float = 0.0  # extra rotary inertia of a rigid link [kg m^2]
    point_masses: tuple = ()  # ((x, m), ...)
    EI: float = 0.0
    zeta: float = 0.0
    frame: str = ""
    shapes: ShapeBasis | None = None
    mode_names: tuple = ()
    parent: str | None = None  # None: the ground
    parent_point: Any = None  # material point of the parent (float) or ground point (2,)
    joint_type: str = ""  # revolute, fixed, prismatic (sliders)
    point: float = 0.0  # own material point at the joint
    coordinate: str | None = None
    offset: float = 0.0  # [rad]
    # derived modal data (flexible links)
    K: np.ndarray | None = None
    Me: np.ndarray | None = None
    D: np.ndarray | None = None
    mu: np.ndarray | None = None  # moments of the basis (1, x, phi...)


@dataclass
class Mechanism:
    """A mechanism document resolved with one parameter set (internal)."""

    bodies: list[Body]
    closures: list[tuple]  # ((body, point) or (None, ground point), ... pair, path)
    actuators: list[dict]
    output: tuple  # (body, x, components)
    encoders: list[str]
    gauges: list[tuple]  # (body, x)
    home: dict[str, float]
    q_names: tuple[str, ...]
    elastic: tuple[str, ...]
    positive: set
    nonnegative: set

    def body(self, name: str) -> Body:
        return next(b for b in self.bodies if b.name == name)


def _check_size(doc: Mapping[str, Any]) -> None:
    size = len(json.dumps(doc, separators=(",", ":")))
    if size > MAX_DOCUMENT_BYTES:
        raise _fail("", f"the model document has {size} bytes, more than the cap "
                        f"{MAX_DOCUMENT_BYTES}", {"bytes": size, "max": MAX_DOCUMENT_BYTES})


def _count(items: list, cap: int, path: str, what: str) -> list:
    if len(items) > cap:
        raise _fail(path, f"{path}: {len(items)} {what}, more than the cap {cap}")
    return items


def _modes(body: Body, spec: Mapping[str, Any], res: _Resolver, path: str) -> ShapeBasis:
    kind = spec.get("kind")
    L = body.length
    if kind == "static":
        if body.frame == "chord":
            sup = spec.get("supports")
            if not isinstance(sup, list) or len(sup) != 2:
                raise _fail(f"{path}/supports", f"{path}/supports: a chord frame's static "
                            "mode needs the two support points [0, x_b]")
            xa = res.number(sup[0], f"{path}/supports/0")
            xb = res.number(sup[1], f"{path}/supports/1", "positive")
            if xa != 0.0:
                raise _fail(f"{path}/supports/0", f"{path}/supports/0 = {xa}: the first "
                            "support is the joint at x = 0")
            if not xb < L:
                raise _fail(f"{path}/supports/1", f"{path}/supports/1 = {xb} must be < the "
                            f"link length {L} (the tip load needs an overhang)")
            return _static_chord_shape(L, xb)
        if "supports" in spec:
            raise _fail(f"{path}/supports", f"{path}/supports: a tangent frame is clamped "
                        "at x = 0 and takes no support points")
        return _static_clamped_shape(L)
    if kind == "polynomial":
        if body.frame != "tangent":
            raise _fail(f"{path}/kind", f"{path}: the polynomial Ritz basis is the one of a "
                        "clamped link and needs the tangent frame")
        n = spec.get("n")
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_MODES:
            raise _fail(f"{path}/n", f"{path}/n = {n!r} must be an integer in "
                        f"[1, {MAX_MODES}]")
        return _polynomial_shapes(L, n)
    raise _fail(f"{path}/kind", f"{path}/kind = {kind!r}: known kinds 'static', "
                "'polynomial'")


def _modal(body: Body) -> None:
    """Modes of the link with its frame held fixed, diagonal K, M_e, D (modal damping)."""
    sh = body.shapes
    Me = body.rhoA * sh.integral(0, 0)
    for x, m in body.point_masses:
        ph = sh.phi(x)
        Me += m * np.outer(ph, ph)
    K = body.EI * sh.integral(2, 2)
    if sh.n > 1:
        import scipy.linalg  # here, not at import: a service's parent never needs it

        _, V = scipy.linalg.eigh(K, Me)
        xs = np.concatenate([sh.nodes()[0], [body.length]])
        vals = np.array([sh.phi(x) for x in xs]) @ V  # (nodes, n)
        for j in range(sh.n):
            # unit largest deflection, positive at the tip
            V[:, j] /= np.abs(vals[:, j]).max() * (-1.0 if vals[-1, j] < 0 else 1.0)
        body.shapes = sh = sh.transformed(V)
        Me = V.T @ Me @ V
        K = V.T @ K @ V
        Me = np.diag(np.diag(Me))
        K = np.diag(np.diag(K))
    body.Me, body.K = Me, K
    body.D = np.diag(2 * body.zeta * np.sqrt(np.diag(K) * np.diag(Me)))
    # moments of the velocity basis (1, x, phi_1 .. phi_n) for the kinetic energy
    n = sh.n
    mu = np.zeros((n + 2, n + 2))
    for x, w in zip(*sh.nodes(), strict=True):
        b = np.concatenate([[1.0, x], sh.phi(x)])
        mu += w * np.outer(b, b)
    body.mu = mu


def resolve(doc: Mapping[str, Any], params: Mapping[str, Any]) -> Mechanism:
    """Check a mechanism document against the physics and resolve its numbers.

    Raises
    ------
    FlexinvError
        ``invalid_task`` naming the field (``/model/mechanism/...``) or the parameter
        (``/model/parameters/NAME``).
    """
    mech = doc["mechanism"]
    res = _Resolver(params)
    bodies: list[Body] = []
    names: dict[str, Body] = {}
    coords: list[str] = []
    elastic: list[str] = []

    def new_coordinate(name: Any, path: str) -> str:
        if not isinstance(name, str) or name in coords or name in elastic:
            raise _fail(path, f"{path}: coordinate name {name!r} is missing or used twice")
        return name

    for i, spec in enumerate(_count(mech["bodies"], MAX_BODIES, f"{_ROOT}/bodies", "bodies")):
        path = f"{_ROOT}/bodies/{i}"
        name = spec["name"]
        if name in names or name == "ground":
            raise _fail(f"{path}/name", f"{path}/name: body name {name!r} is used twice "
                        "(or is 'ground')")
        b = Body(name=name, kind=spec["kind"])
        if b.kind == "slider":
            b.mass = res.number(spec.get("mass", 0.0), f"{path}/mass", "nonnegative")
            b.origin = np.array(res.numbers(spec.get("origin", [0.0, 0.0]), f"{path}/origin"))
            axis = np.array(res.numbers(spec.get("axis", [1.0, 0.0]), f"{path}/axis"))
            norm = float(np.hypot(*axis))
            if norm == 0.0:
                raise _fail(f"{path}/axis", f"{path}/axis must not be zero")
            b.axis = axis / norm
            b.joint_type = "prismatic"
            b.coordinate = new_coordinate(spec.get("coordinate"), f"{path}/coordinate")
            coords.append(b.coordinate)
        else:
            b.length = res.number(spec["length"], f"{path}/length", "positive")
            sign = "positive" if b.kind == "flexible_link" else "nonnegative"
            b.rhoA = res.number(spec.get("mass_per_length", 0.0), f"{path}/mass_per_length",
                                sign)
            pms = _count(spec.get("point_masses", []), MAX_POINT_MASSES,
                         f"{path}/point_masses", "point masses")
            b.point_masses = tuple(
                (res.number(pm["x"], f"{path}/point_masses/{k}/x", lo=0.0, hi=b.length),
                 res.number(pm["mass"], f"{path}/point_masses/{k}/mass", "nonnegative"))
                for k, pm in enumerate(pms))
            if b.kind == "rigid_link":
                b.inertia = res.number(spec.get("inertia", 0.0), f"{path}/inertia",
                                       "nonnegative")
            else:
                b.EI = res.number(spec["EI"], f"{path}/EI", "positive")
                b.zeta = res.number(spec.get("damping_ratio", 0.0), f"{path}/damping_ratio",
                                    "nonnegative", hi=1.0)
                b.frame = spec["frame"]
                b.shapes = _modes(b, spec["modes"], res, f"{path}/modes")
                mn = spec.get("mode_names") or [f"{name}_q{k + 1}" for k in range(b.shapes.n)]
                if len(mn) != b.shapes.n:
                    raise _fail(f"{path}/mode_names", f"{path}/mode_names: {len(mn)} names "
                                f"for {b.shapes.n} modes")
                b.mode_names = tuple(new_coordinate(n, f"{path}/mode_names/{k}")
                                     for k, n in enumerate(mn))
                elastic.extend(b.mode_names)
                _modal(b)
            j = spec["joint"]
            jp = f"{path}/joint"
            b.parent = j.get("parent", "ground")
            if b.parent == "ground":
                b.parent = None
                b.parent_point = np.array(res.numbers(j.get("parent_point", [0.0, 0.0]),
                                                      f"{jp}/parent_point"))
                if b.parent_point.size != 2:
                    raise _fail(f"{jp}/parent_point", f"{jp}/parent_point: a ground point "
                                "is [x, y]")
            else:
                if b.parent not in names:
                    raise _fail(f"{jp}/parent", f"{jp}/parent = {b.parent!r} is not a body "
                                "listed before this one")
                parent = names[b.parent]
                hi = parent.length if parent.kind != "slider" else None
                lo = 0.0 if parent.kind != "slider" else None
                b.parent_point = res.number(j.get("parent_point", 0.0), f"{jp}/parent_point",
                                            lo=lo, hi=hi)
            b.joint_type = j.get("kind", "revolute")
            b.point = res.number(j.get("point", 0.0), f"{jp}/point", lo=0.0, hi=b.length)
            if b.kind == "flexible_link" and b.point != 0.0:
                raise _fail(f"{jp}/point", f"{jp}/point = {b.point}: a flexible link is "
                            "attached at its frame's origin x = 0")
            b.offset = res.number(j.get("offset", 0.0), f"{jp}/offset")
            if b.joint_type == "revolute":
                b.coordinate = new_coordinate(j.get("coordinate"), f"{jp}/coordinate")
                coords.append(b.coordinate)
        bodies.append(b)
        names[name] = b

    def material(ref: Mapping[str, Any], path: str) -> tuple:
        body = ref.get("body", "ground")
        if body == "ground":
            pt = np.array(res.numbers(ref.get("point", [0.0, 0.0]), f"{path}/point"))
            if pt.size != 2:
                raise _fail(f"{path}/point", f"{path}/point: a ground point is [x, y]")
            return None, pt
        if body not in names:
            raise _fail(f"{path}/body", f"{path}/body = {body!r} is not a body")
        bb = names[body]
        hi = bb.length if bb.kind != "slider" else None
        return bb.name, res.number(ref.get("point", 0.0), f"{path}/point",
                                   lo=0.0 if hi is not None else None, hi=hi)

    closures = [(material(c["a"], f"{_ROOT}/closures/{k}/a"),
                 material(c["b"], f"{_ROOT}/closures/{k}/b"))
                for k, c in enumerate(_count(mech.get("closures", []), MAX_CLOSURES,
                                             f"{_ROOT}/closures", "closures"))]

    actuators = []
    inputs: set[str] = set()
    for k, a in enumerate(mech["actuators"]):
        path = f"{_ROOT}/actuators/{k}"
        if a["coordinate"] not in coords or a["coordinate"] in (x["coordinate"]
                                                               for x in actuators):
            raise _fail(f"{path}/coordinate", f"{path}/coordinate = {a['coordinate']!r} is "
                        f"not a free joint coordinate (known: {coords}) or driven twice")
        if a["input"] in inputs:
            raise _fail(f"{path}/input", f"{path}/input = {a['input']!r} is used twice")
        inputs.add(a["input"])
        joint = next(b.joint_type for b in bodies if b.coordinate == a["coordinate"])
        actuators.append({
            "coordinate": a["coordinate"], "input": a["input"],
            "constant": res.number(a["constant"], f"{path}/constant", "positive"),
            "R": res.number(a.get("R", 0.0), f"{path}/R", "nonnegative"),
            "L": res.number(a.get("L", 0.0), f"{path}/L", "nonnegative"),
            "joint": joint, "effects": _actuator_effects(a.get("effects", {}), res,
                                                         f"{path}/effects")})

    out = mech["output"]
    obody, ox = material(out, f"{_ROOT}/output")
    if obody is None:
        raise _fail(f"{_ROOT}/output/body", f"{_ROOT}/output/body: the output is a material "
                    "point of a body")
    comps = out.get("components", ["x", "y"])
    if len(comps) != len(actuators):
        raise _fail(f"{_ROOT}/output/components", f"{_ROOT}/output/components: "
                    f"{len(comps)} output components for {len(actuators)} actuators (the "
                    "servo constraints need as many outputs as inputs)")

    sensors = mech.get("sensors", {})
    encoders = sensors.get("encoders", [a["coordinate"] for a in actuators])
    for k, e in enumerate(encoders):
        if e not in coords:
            raise _fail(f"{_ROOT}/sensors/encoders/{k}", f"encoder {e!r} is not a joint "
                        f"coordinate (known: {coords})")
    gauges = []
    for k, g in enumerate(sensors.get("strain_gauges", [])):
        path = f"{_ROOT}/sensors/strain_gauges/{k}"
        gb = names.get(g["body"])
        if gb is None or gb.kind != "flexible_link":
            raise _fail(f"{path}/body", f"{path}/body = {g['body']!r} is not a flexible link")
        for x in res.numbers(g["x"], f"{path}/x", lo=0.0, hi=gb.length):
            gauges.append((gb.name, x))
    _count(gauges, MAX_GAUGES, f"{_ROOT}/sensors/strain_gauges", "strain gauges")

    passive = [c for c in coords if c not in {a["coordinate"] for a in actuators}]
    n_c = 2 * len(closures)
    if len(passive) != n_c:
        raise _fail(f"{_ROOT}/closures", f"{len(passive)} passive joint coordinates "
                    f"{passive} but {n_c} closure constraints: the mechanism's rigid degrees "
                    f"of freedom must equal its {len(actuators)} actuators")
    home = {}
    for k, v in (mech.get("home") or {}).items():
        if k not in coords:
            raise _fail(f"{_ROOT}/home/{k}", f"home: {k!r} is not a joint coordinate")
        home[k] = res.number(v, f"{_ROOT}/home/{k}")
    return Mechanism(bodies, closures, actuators, (obody, ox, tuple(comps)), list(encoders),
                     gauges, home, tuple(elastic + coords), tuple(elastic), res.positive,
                     res.nonnegative)


#: the plant-only effects an actuator may give (``plant_sim/effects.py``), in the units of
#: its joint coordinate (m or rad): Coulomb and viscous friction, the smoothing velocity of
#: the Coulomb model, the encoder's resolution and the speed below which the safe hold counts
#: the actuator at rest
ACTUATOR_EFFECTS = {"coulomb": "nonnegative", "viscous": "nonnegative",
                    "coulomb_velocity": "positive", "encoder_resolution": "nonnegative",
                    "rest_speed": "positive"}


def _actuator_effects(spec: Mapping[str, Any], res: _Resolver, path: str) -> dict[str, float]:
    """The resolved numbers of an actuator's ``effects`` (those it gives)."""
    return {name: res.number(spec[name], f"{path}/{name}", sign)
            for name, sign in ACTUATOR_EFFECTS.items() if name in spec}


# --------------------------------------------------------------------------------------
# kinematics
# --------------------------------------------------------------------------------------

def _rot(theta: SX) -> SX:
    c, s = ca.cos(theta), ca.sin(theta)
    return ca.vertcat(ca.horzcat(c, -s), ca.horzcat(s, c))


class _Frames:
    """Frames (O, theta) of every body for one deformation scale (1: the dynamics)."""

    def __init__(self, mech: Mechanism, q: dict[str, SX], scale: SX | float,
                 path_only: set[str] | None = None, foreshortening: bool = False):
        self.mech, self.q, self.scale = mech, q, scale
        self.foreshortening = foreshortening
        self.O: dict[str, SX] = {}
        self.theta: dict[str, SX] = {}
        for b in mech.bodies:
            if b.kind == "slider":
                self.O[b.name] = ca.DM(b.origin) + q[b.coordinate] * ca.DM(b.axis)
                self.theta[b.name] = SX(math.atan2(b.axis[1], b.axis[0]))
                continue
            if b.parent is None:
                anchor, base = ca.DM(b.parent_point), SX(0.0)
            else:
                anchor = self.point(b.parent, b.parent_point)
                base = self.tangent(b.parent, b.parent_point)
            theta = base + b.offset
            if b.coordinate is not None:
                theta = theta + q[b.coordinate]
            if b.kind == "flexible_link" and b.frame == "chord":
                # the joint coordinate includes the link's own slope at the joint: the
                # chord's angle is the physical one, at every scale
                theta = theta - ca.dot(ca.DM(b.shapes.phi(0.0, 1)), self.modal(b))
            self.theta[b.name] = theta
            self.O[b.name] = anchor - _rot(theta) @ ca.vertcat(b.point, 0.0)

    def modal(self, b: Body) -> SX:
        return ca.vertcat(*[self.q[n] for n in b.mode_names])

    def deflection(self, b: Body, x: float, d: int = 0) -> SX:
        if b.kind != "flexible_link":
            return SX(0.0)
        return self.scale * ca.dot(ca.DM(b.shapes.phi(x, d)), self.modal(b))

    def shortening(self, b: Body, x: float) -> SX:
        """The axial shortening s(x) = v^T G(x) v of the material point x [m]."""
        qe = self.scale * self.modal(b)
        return ca.dot(qe, ca.DM(shortening_matrix(*_shape_pieces(b), x)) @ qe)

    def point(self, name: str, x: float, shortening: SX | float | None = None) -> SX:
        """A material point; ``shortening`` None: the link's own with the option
        ``geometric_stiffening`` (:attr:`foreshortening`), else none."""
        b = self.mech.body(name)
        if b.kind == "slider":
            return self.O[name] + x * ca.DM(b.axis)
        if shortening is None:
            shortening = (self.shortening(b, x) if self.foreshortening
                          and b.kind == "flexible_link" else 0.0)
        return self.O[name] + _rot(self.theta[name]) @ ca.vertcat(
            x - shortening, self.deflection(b, x))

    def tangent(self, name: str, x: float) -> SX:
        b = self.mech.body(name)
        return self.theta[name] + self.deflection(b, x, 1)


def _shape_pieces(b: Body) -> tuple:
    """(phi', the piece breaks) of a flexible link: the arguments of shortening_matrix."""
    breaks = [lo for lo, _hi, _ in b.shapes.pieces] + [b.length]
    return (lambda x: b.shapes.phi(x, 1)), breaks


def kinematics(mech: Mechanism, q: SX, qd: SX, w: SX, payload: float,
               options: ModelOptions | None = None) -> Kinematics:
    """T, V, damping, B, c, r, sensors and constants of a resolved mechanism."""
    stiffening = bool(options and options.geometric_stiffening)
    names = mech.q_names
    qs = {n: q[k] for k, n in enumerate(names)}
    fr = _Frames(mech, qs, 1.0, foreshortening=stiffening)

    def dt(expr: SX) -> SX:
        return ca.jtimes(expr, q, qd)

    T = SX(0.0)
    V = SX(0.0)
    damping = np.zeros(len(names))
    for b in mech.bodies:
        if b.kind == "slider":
            v = dt(fr.O[b.name])
            T += 0.5 * b.mass * ca.dot(v, v)
            continue
        Rm = _rot(fr.theta[b.name])
        basis = [dt(fr.O[b.name]), dt(Rm[:, 0])]
        if b.kind == "flexible_link":
            basis += [dt(qs[n] * Rm[:, 1]) for n in b.mode_names]
            mu = b.mu
        else:
            L = b.length
            mu = np.array([[L, L**2 / 2], [L**2 / 2, L**3 / 3]])
            T += 0.5 * b.inertia * dt(fr.theta[b.name]) ** 2
        n = len(basis)
        # T of the distributed mass: a quadratic form in the velocity basis with the exact
        # moments mu_ab = int b_a b_b dx of (1, x, phi_k(x))
        T += 0.5 * b.rhoA * sum(mu[i, j] * ca.dot(basis[i], basis[j])
                                for i in range(n) for j in range(n) if mu[i, j] != 0.0)
        masses = list(b.point_masses)
        if payload and b.name == mech.output[0]:
            masses.append((mech.output[1], payload))
        for x, m in masses:
            coef = [1.0, x] + (list(b.shapes.phi(x)) if b.kind == "flexible_link" else [])
            vp = sum(c * v for c, v in zip(coef, basis, strict=True))
            T += 0.5 * m * ca.dot(vp, vp)
        if b.kind == "flexible_link" and stiffening:
            dphi, breaks = _shape_pieces(b)
            T += stiffening_energy(b.rhoA, b.shapes.phi, dphi, breaks, masses, basis,
                                   Rm[:, 0], fr.modal(b), dt)
        if b.kind == "flexible_link":
            qe = fr.modal(b)
            V += 0.5 * ca.dot(qe, ca.DM(b.K) @ qe)
            for k, nm in enumerate(b.mode_names):
                damping[names.index(nm)] = b.D[k, k]

    B = np.zeros((len(names), len(mech.actuators)))
    for j, a in enumerate(mech.actuators):
        B[names.index(a["coordinate"]), j] = a["constant"]

    def at(ref: tuple, frames: _Frames) -> SX:
        body, x = ref
        return ca.DM(x) if body is None else frames.point(body, x)

    c = ca.vertcat(*[at(a, fr) - at(b, fr) for a, b in mech.closures]) if mech.closures \
        else SX(0, 1)

    # the output: deformation on the path to the output point scaled by w, foreshortening
    # 0.5 int_0^x v'^2 of the output body (the paper, Eqs. 31 and 32)
    ob, ox, comps = mech.output
    fw = _Frames(mech, qs, w, foreshortening=stiffening)
    obody = mech.body(ob)
    shortening = SX(0.0)
    G = None
    if obody.kind == "flexible_link":
        G = obody.shapes.integral(1, 1, upto=ox)
        qe = w * fr.modal(obody)
        shortening = 0.5 * ca.dot(qe, ca.DM(G) @ qe)
    rp = fw.point(ob, ox, shortening)
    r = ca.vertcat(*[rp["xy".index(cpt)] for cpt in comps])

    encoders = ca.vertcat(*[qs[e] for e in mech.encoders])
    kappa = [ca.dot(ca.DM(mech.body(g).shapes.phi(x, 2)), fr.modal(mech.body(g)))
             for g, x in mech.gauges]
    curvatures = ca.vertcat(*kappa) if kappa else SX(0, 1)
    return Kinematics(T, V, damping, B, c, r, encoders, curvatures,
                      _constants(mech, payload, G))


def _scalar_or_list(a: np.ndarray) -> float | list[float]:
    a = np.asarray(a, dtype=float).ravel()
    return float(a[0]) if a.size == 1 else [float(x) for x in a]


def _constants(mech: Mechanism, payload: float, G: np.ndarray | None) -> dict[str, Any]:
    """Derived constants; with one flexible link the names of the built-in models."""
    flex = [b for b in mech.bodies if b.kind == "flexible_link"]
    out: dict[str, Any] = {}
    for b in flex:
        pre = "" if len(flex) == 1 else f"{b.name}_"
        Me = b.Me.copy()
        if payload and b.name == mech.output[0]:
            ph = b.shapes.phi(mech.output[1])
            Me = Me + payload * np.outer(ph, ph)
        import scipy.linalg

        lam = scipy.linalg.eigh(b.K, Me, eigvals_only=True)
        out[pre + "ke"] = _scalar_or_list(np.diag(b.K))
        out[pre + "m_e"] = _scalar_or_list(np.diag(b.Me))
        out[pre + "de"] = _scalar_or_list(np.diag(b.D))
        out[pre + "int_phi2"] = _scalar_or_list(np.diag(b.shapes.integral(0, 0)))
        if b.frame == "chord":
            out[pre + "phi_d0"] = _scalar_or_list(b.shapes.phi(0.0, 1))
        # the link's bending frequencies with its frame held fixed (chord or tangent)
        out[pre + "f_modes"] = _scalar_or_list(np.sqrt(np.maximum(lam, 0)) / (2 * math.pi))
        out[pre + "f_bend_locked"] = float(np.sqrt(max(lam.min(), 0)) / (2 * math.pi))
        gauges = [x for g, x in mech.gauges if g == b.name]
        if gauges:
            out[pre + "kappa_coeff"] = [float(v) for x in gauges for v in b.shapes.phi(x, 2)]
        if G is not None and b.name == mech.output[0]:
            out[pre + "gamma"] = _scalar_or_list(0.5 * G)
    if mech.actuators:
        out["drive_R"] = [a["R"] for a in mech.actuators]
        out["drive_L"] = [a["L"] for a in mech.actuators]
    return out


# --------------------------------------------------------------------------------------
# rest pose guess: Newton homotopy from the document's home pose
# --------------------------------------------------------------------------------------

class _PoseSolver:
    """Rigid pose (elastic coordinates zero) with c(q) = 0 and r(q; 1) = r_d."""

    def __init__(self, mech: Mechanism):
        self.mech = mech
        n = len(mech.q_names)
        q, qd, w = SX.sym("q", n), SX.sym("qd", n), SX.sym("w")
        kin = kinematics(mech, q, qd, w, 0.0)
        self.free = [k for k, nm in enumerate(mech.q_names) if nm not in mech.elastic]
        qf = SX.sym("qf", len(self.free))
        full = [SX(0.0)] * n
        for j, k in enumerate(self.free):
            full[k] = qf[j]
        full = ca.vertcat(*full)
        rd = SX.sym("rd", kin.r.numel())
        F = ca.substitute(ca.vertcat(kin.c, ca.substitute(kin.r, w, 1.0) - rd), q, full)
        self.F = ca.Function("ik_residual", [qf, rd], [F, ca.jacobian(F, qf)])
        self.r = ca.Function("ik_output", [qf], [ca.substitute(ca.substitute(kin.r, w, 1.0),
                                                               q, full)])
        self.n = n

    def solve(self, r_d: np.ndarray) -> np.ndarray:
        mech = self.mech
        x = np.array([mech.home.get(mech.q_names[k], 0.0) for k in self.free])
        r0 = np.array(self.r(x)).ravel()
        F0 = np.array(self.F(x, r0)[0]).ravel()  # the home pose need not close the loops
        r_d = np.asarray(r_d, dtype=float).ravel()
        for s in np.linspace(0.0, 1.0, 21)[1:]:
            target = (1 - s) * r0 + s * r_d
            for _ in range(30):
                g, J = (np.array(v) for v in self.F(x, target))
                g = g.ravel() - (1 - s) * F0
                if np.abs(g).max() < 1e-13:
                    break
                x = x - np.linalg.lstsq(J, g, rcond=None)[0]
                if not np.all(np.isfinite(x)):
                    break
        g = np.array(self.F(x, r_d)[0]).ravel()
        if not np.all(np.isfinite(x)) or np.abs(g).max() > 1e-10:
            raise FlexinvError("outside_workspace",
                               f"no rest pose of the mechanism reaches r = {r_d.tolist()} "
                               f"from its home pose (residual {np.abs(g).max():.3g})")
        q = np.zeros(self.n)
        q[self.free] = x
        return q


# --------------------------------------------------------------------------------------
# the model kind
# --------------------------------------------------------------------------------------

def _check_inertia(mech: Mechanism) -> None:
    """Refuse a mechanism whose mass matrix is singular at its home pose (a coordinate that
    moves no mass): the inverse and forward models solve with M."""
    n = len(mech.q_names)
    q, qd, w = SX.sym("q", n), SX.sym("qd", n), SX.sym("w")
    T = kinematics(mech, q, qd, w, 0.0).T
    home = ca.DM([mech.home.get(name, 0.0) for name in mech.q_names])
    M = np.array(ca.evalf(ca.substitute(ca.hessian(T, qd)[0], q, home)))
    lam, vec = np.linalg.eigh(M)
    if lam[0] <= 1e-9 * max(lam[-1], 1e-300):
        moving = [mech.q_names[k] for k in np.flatnonzero(np.abs(vec[:, 0]) > 0.1)]
        raise _fail(f"{_ROOT}/bodies", f"the mass matrix is singular at the home pose: the "
                    f"coordinates {moving} move no mass (smallest eigenvalue {lam[0]:.3g})")


def mechanism_kind(doc: Mapping[str, Any]) -> ModelKind:
    """The :class:`~flexinv.solvers.model.ModelKind` of a mechanism document.

    The parameters of :func:`~flexinv.solvers.model.load_model` are the document's
    ``parameters``: fields of the mechanism that name one of them take its (possibly
    overridden) value.

    Raises
    ------
    FlexinvError
        ``invalid_task`` naming the field for documents above the caps or with
        non-physical values.
    """
    _check_size(doc)
    doc = json.loads(json.dumps(doc))  # a private copy: the closures below keep it
    cache: dict[str, Any] = {}

    def resolved(p: Mapping[str, Any]) -> Mechanism:
        key = json.dumps(p, sort_keys=True)
        if key not in cache:
            mech = resolve(doc, p)
            _check_inertia(mech)
            cache[key] = mech
        return cache[key]

    def kin(p, q, qd, w, payload, options):
        return kinematics(resolved(p), q, qd, w, payload, options)

    def ik_guess(p, r):
        key = "ik:" + json.dumps(p, sort_keys=True)
        if key not in cache:
            cache[key] = _PoseSolver(resolved(p))
        return cache[key].solve(r)

    nominal = resolved(doc["parameters"])
    act = tuple(a["coordinate"] for a in nominal.actuators)
    comps = nominal.output[2]
    structure = ModelStructure(
        q=nominal.q_names, u=tuple(a["input"] for a in nominal.actuators), r=comps,
        actuated=act, elastic=nominal.elastic, independent_inverse=nominal.elastic,
        independent_forward=nominal.elastic + act)
    def actuators(p):
        return tuple({"joint": a["joint"], "effects": dict(a["effects"])}
                     for a in resolved(p).actuators)

    return ModelKind(structure, kin, ik_guess, positive=tuple(sorted(nominal.positive)),
                     nonnegative=tuple(sorted(nominal.nonnegative)),
                     check=lambda p: resolved(p) and None, actuators=actuators)

"""The reachable region of a model's end-effector at rest, and errors in its terms.

A desired output r is *reachable* when a rest pose (zero deformation, Sect. 3.2) reaches it
(Newton on the constraints from the last pose or the model's inverse-kinematics guess),
the extended decoupling matrix Delta of Eq. 24 is well conditioned there (cond below
:data:`~flexinv.solvers.post_processing.NEAR_SINGULAR_COND`, the singularity margin of
Sect. 3.2.4), and the pose keeps the model's position limits: the actuators' stroke, the
slider gap and the joint-angle windows
(:func:`~flexinv.solvers.limits.position_margins`). :func:`explain` turns a solver's
refusal (``outside_workspace``, ``near_singularity``, ``not_hyperbolic``) into which point
of the trajectory leaves which region and what is reachable there; :func:`workspace_map`
samples the region on a grid for ``flexinv models workspace NAME --plot``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.inverse_model import CONSTRAINT_TOL, inverse_model
from flexinv.solvers.limits import position_margins
from flexinv.solvers.model import Model
from flexinv.solvers.post_processing import NEAR_SINGULAR_COND

#: the regions a point can be outside of, in the order they are checked; index + 1 is a
#: point's code in :func:`workspace_map` (0: reachable)
REGIONS = ("unreachable", "singular margin", "stroke", "gap", "angle window")
#: limit of :func:`~flexinv.solvers.limits.position_margins` -> region
_LIMIT_REGION = {"stroke": "stroke", "min_gap": "gap", "a1": "angle window",
                 "a2": "angle window"}
#: the solver refusals that :func:`explain` restates in the workspace's terms
WORKSPACE_CODES = frozenset({"outside_workspace", "near_singularity", "not_hyperbolic"})
#: points along the motion that :func:`explain` checks (and along each scan line)
EXPLAIN_POINTS = 161


@dataclass(frozen=True)
class PointStatus:
    """Where one output r stands: ``region`` None (reachable) or one of :data:`REGIONS`,
    ``why`` a phrase, the rest pose ``q`` (None if unreachable), cond(Delta) and the
    pose's margins to the position limits
    (:func:`~flexinv.solvers.limits.position_margins`, empty if unreachable)."""

    region: str | None
    why: str
    q: np.ndarray | None
    cond: float
    margins: dict[str, float] = field(default_factory=dict)


class RestPoses:
    """Rest poses (q_e = 0) of one model at outputs r, each solved from the last one by
    the inverse model's fixed Newton steps (the continuation of the inversions), with the
    model's inverse-kinematics guess where that fails."""

    #: rounds of :meth:`~flexinv.solvers.inverse_model.InverseModel.newton_steps` per guess
    ROUNDS = 4

    def __init__(self, model: Model):
        self.model = model
        self.inv = inverse_model(model, 1.0)
        self.steps = self.inv.fast("newton_steps")
        self.dep = list(self.inv.partition.dependent)
        self.last: np.ndarray | None = None

    def _solve(self, q0: np.ndarray, r: np.ndarray) -> np.ndarray | None:
        q_i = np.zeros(self.inv.n_i)
        p = np.concatenate([q_i, r])
        x = q0[self.dep]
        for _ in range(self.ROUNDS):
            x = np.array(self.steps(x, p)).ravel()
            q = self.inv.assemble(q_i, x)
            if not np.all(np.isfinite(q)):
                return None
            if np.abs(np.array(self.inv.residual(q, r))).max(initial=0.0) <= CONSTRAINT_TOL:
                return q
        return None

    def pose(self, r: np.ndarray) -> tuple[np.ndarray | None, str]:
        """The rest pose at r, or None with the reason."""
        q = None if self.last is None else self._solve(self.last, r)
        if q is None:
            try:
                guess = self.model.ik_guess(r)
            except FlexinvError as exc:  # the closed-form guess knows why: beyond the reach
                self.last = None
                return None, exc.message
            q = self._solve(guess, r)
        self.last = q
        return q, "" if q is not None else "no pose of the mechanism reaches it"

    def status(self, r) -> PointStatus:
        """Which region of :data:`REGIONS` the output r is outside of, if any."""
        r = np.atleast_1d(np.asarray(r, dtype=float))
        q, reason = self.pose(r)
        if q is None:
            return PointStatus("unreachable", reason, None, np.inf)
        model = self.model
        Delta = self.inv.decoupling(q, np.zeros(model.n_q), np.zeros(model.n_r))[2]
        cond = float(np.linalg.cond(np.array(Delta)))
        margins = {name: float(m[0]) for name, m in position_margins(model, q).items()}
        if not np.isfinite(cond) or cond > NEAR_SINGULAR_COND:
            return PointStatus("singular margin", f"its rest pose is at or near a singular "
                               f"pose (cond(Delta) {cond:.3g} > {NEAR_SINGULAR_COND:g}; "
                               f"Eq. 24)", q, cond, margins)
        for region in REGIONS[2:]:
            for name, m in margins.items():
                if _LIMIT_REGION.get(name) == region and m < 0:
                    return PointStatus(region, _limit_phrase(model, name, q), q, cond,
                                       margins)
        return PointStatus(None, "reachable", q, cond, margins)


def _limit_phrase(model: Model, name: str, q: np.ndarray) -> str:
    lim = model.limits[name]
    act = q[model.actuated]
    if name == "stroke":
        names = [model.q_names[k] for k in model.actuated]
        pos = ", ".join(f"{n} = {v:.4g} m" for n, v in zip(names, act, strict=True))
        return f"its rest pose puts the actuators at {pos}, outside the stroke {lim} m"
    if name == "min_gap":
        return (f"its rest pose leaves a slider gap of {act[0] - act[1]:.4g} m, below the "
                f"minimum gap {lim} m")
    value = q[model.q_names.index(name)]
    return f"its rest pose has {name} = {value:.4g} rad, outside the window {lim} rad"


def workspace_box(model: Model) -> np.ndarray:
    """A box [[lo, hi] per output] [m] around the reachable region, from the distance d of
    the end-effector from the origin at q = 0: a stroke of at most 3 d (a rail in m,
    not a joint's range in rad) widened by d for the first output, a square of half-width
    d otherwise. Shape (n_r, 2)."""
    reach = float(np.linalg.norm(np.array(model.r(np.zeros(model.n_q), 1.0)).ravel()))
    stroke = model.limits.get("stroke")
    rail = stroke is not None and (reach == 0 or stroke[1] - stroke[0] <= 3 * reach)
    box = np.empty((model.n_r, 2))
    for k in range(model.n_r):
        if k == 0 and rail:
            box[k] = (stroke[0] - reach, stroke[1] + reach)
        else:
            box[k] = (-reach, reach) if reach > 0 else (-1.0, 1.0)
    return box


def _intervals(values: np.ndarray, ok: np.ndarray) -> list[tuple[float, float]]:
    """The runs of ``ok`` along ``values`` as (first, last) value pairs."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    return [(float(values[a]), float(values[b - 1])) for a, b in zip(edges[::2], edges[1::2],
                                                                      strict=True)]


def reachable_along(model: Model, r: np.ndarray, axis: int, n: int = EXPLAIN_POINTS
                    ) -> list[tuple[float, float]]:
    """The reachable intervals of output ``axis`` [m] with the other outputs at r's."""
    box = workspace_box(model)
    values = np.linspace(box[axis, 0], box[axis, 1], n)
    poses = RestPoses(model)
    ok = np.empty(n, dtype=bool)
    for k, v in enumerate(values):
        p = np.array(r, dtype=float)
        p[axis] = v
        ok[k] = poses.status(p).region is None
    return _intervals(values, ok)


def _fmt(r: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in r) + ") m"


def explain(model: Model, trajectory, fields: dict[str, np.ndarray] | None = None
            ) -> dict | None:
    """The first point of a trajectory outside the workspace, in the user's terms.

    The trajectory's start, then points along its motion (:data:`EXPLAIN_POINTS`), then
    its end, are checked with :meth:`RestPoses.status`.

    Parameters
    ----------
    model : Model
    trajectory : DesiredTrajectory
        With ``t_motion`` and ``evaluate``.
    fields : dict, optional
        Member name -> position of the trajectory document (``start``, ``end``,
        ``position``, ...), so that a point equal to one is named by its JSON pointer.

    Returns
    -------
    dict or None
        None when every checked point is reachable; else ``message`` (the point, the time,
        the region and why, and the reachable intervals through the point), ``path``
        (``/trajectory/<field>`` or ``/trajectory``), ``region``, ``time``, ``point``.
    """
    t_a, t_b = (float(x) for x in trajectory.t_motion)
    times = np.concatenate([[t_a], np.linspace(t_a, t_b, EXPLAIN_POINTS)[1:-1], [t_b]])
    points = trajectory.evaluate(times, 0)[0]
    poses = RestPoses(model)
    for k, (t, r) in enumerate(zip(times, points, strict=True)):
        st = poses.status(r)
        if st.region is None:
            continue
        where = "start" if k == 0 else "end" if k == len(times) - 1 else "point"
        path = "/trajectory"
        for name, value in (fields or {}).items():
            if np.asarray(value, dtype=float).shape == r.shape and np.allclose(value, r,
                                                                                atol=1e-12):
                path = f"/trajectory/{name}"
                break
        what = {"start": "the trajectory's start", "end": "the trajectory's end",
                "point": "the trajectory's point"}[where]
        message = (f"{what} r = {_fmt(r)} at t = {t:.4g} s is outside the workspace "
                   f"({st.region}): {st.why}")
        reach = []
        for axis, name in enumerate(model.r_names):
            spans = reachable_along(model, r, axis)
            others = ", ".join(f"{model.r_names[j]} = {r[j]:.4g} m"
                               for j in range(model.n_r) if j != axis)
            at = f" at {others}" if others else ""
            text = " and ".join(f"{a:.4g} to {b:.4g} m" for a, b in spans) or "nothing"
            reach.append(f"{name} from {text}{at}" if spans else f"no {name}{at}")
        message += "; reachable: " + "; ".join(reach)
        return {"message": message, "path": path, "region": st.region, "time": float(t),
                "point": r.tolist()}
    return None


def restate(exc: FlexinvError, model: Model, trajectory, fields: dict | None = None
            ) -> FlexinvError:
    """A solver's workspace refusal with :func:`explain`'s message first (the same code,
    the solver's own message after it, its details plus ``workspace``); ``exc`` itself
    when the trajectory's checked points are all reachable."""
    if exc.code not in WORKSPACE_CODES:
        return exc
    found = explain(model, trajectory, fields)
    if found is None:
        return exc
    details = dict(exc.details or {})
    details["workspace"] = {k: found[k] for k in ("region", "time", "point")}
    return FlexinvError(exc.code, f"{found['message']} (the solver: {exc.message})",
                        found["path"], details)


def workspace_map(model: Model, n: int = 81) -> dict:
    """The regions of :data:`REGIONS` on a grid over :func:`workspace_box` (two outputs).

    Parameters
    ----------
    model : Model
        A model with two outputs.
    n : int
        Grid points per axis.

    Returns
    -------
    dict
        ``x``, ``y`` (n,) [m]; ``code`` (n, n) int, [iy, ix]: 0 reachable, k + 1 outside
        ``REGIONS[k]``; ``cond`` (n, n) cond(Delta) of the rest pose (inf: none);
        ``margins``: limit name -> (n, n) margins of the rest poses (NaN: none).
    """
    if model.n_r != 2:
        raise FlexinvError("invalid_task", f"a workspace map needs a model with two outputs; "
                           f"{model.name} has {model.n_r}")
    box = workspace_box(model)
    xs, ys = np.linspace(*box[0], n), np.linspace(*box[1], n)
    code = np.zeros((n, n), dtype=int)
    cond = np.full((n, n), np.inf)
    margins: dict[str, np.ndarray] = {}
    poses = RestPoses(model)
    for iy, y in enumerate(ys):
        order = range(n) if iy % 2 == 0 else range(n - 1, -1, -1)  # continue from the last
        for ix in order:
            st = poses.status(np.array([xs[ix], y]))
            code[iy, ix] = 0 if st.region is None else REGIONS.index(st.region) + 1
            cond[iy, ix] = st.cond
            for name, m in st.margins.items():
                margins.setdefault(name, np.full((n, n), np.nan))[iy, ix] = m
    return {"x": xs, "y": ys, "code": code, "cond": cond, "margins": margins}


def summary(model: Model, wmap: dict) -> dict:
    """A JSON-able summary of :func:`workspace_map`: the box, the reachable share and
    bounding box, and the share of the box outside each region."""
    code, xs, ys = wmap["code"], wmap["x"], wmap["y"]
    ok = code == 0
    out = {"model": model.name, "limits": model.limits,
           "box": [[float(xs[0]), float(xs[-1])], [float(ys[0]), float(ys[-1])]],
           "grid": [int(xs.size), int(ys.size)], "reachable_share": float(ok.mean()),
           "outside_share": {name: float((code == k + 1).mean())
                             for k, name in enumerate(REGIONS)}}
    if ok.any():
        iy, ix = np.nonzero(ok)
        out["reachable_box"] = [[float(xs[ix.min()]), float(xs[ix.max()])],
                                [float(ys[iy.min()]), float(ys[iy.max()])]]
    return out

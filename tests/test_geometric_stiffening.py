"""The model option ``geometric_stiffening``: the second-order axial shortening of the
flexible link's material points in the kinematics.

References: the default models' values from the code before the option
(``tests/data/linear_model_values.json``, bit for bit); the reference rig's specification
written out in numpy with the shortening s(x) = qe^2 / 2 int_0^x phi'^2 added to the
material points of link 2 (complex-step Jacobians, Gauss-Legendre mass integrals, Lagrange's
equations by central differences: the conftest's reference, not the model's symbolic
kinematics); the mechanism-document form of the same rig.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import flexinv
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.model import load_model
from flexinv.solvers.model_kind import ModelOptions
from flexinv.solvers.tasks import prepare, task_document
from flexinv.solvers.trajectories import trajectory_from_document
from flexinv.solvers.zero_dynamics import zero_dynamics

STIFF = {"geometric_stiffening": True}
LINEAR_VALUES = Path(__file__).parent / "data" / "linear_model_values.json"


def arr(x) -> np.ndarray:
    return np.array(x, dtype=float).ravel()


EPS = np.finfo(float).eps


def test_default_models_are_the_linear_form_to_the_last_bit():
    """The default models (no stiffening) give the linear form's values, recorded in
    ``tests/data``: bit for bit but for one rounding of the largest entry (4 eps of it),
    since glibc's sin and cos pick their code by the CPU's features and differ in the
    last bit between machines (seen on the two-link arm: at most 2.0e-16 relative). A
    changed formula moves the values by far more."""
    ref = json.loads(LINEAR_VALUES.read_text(encoding="utf-8"))
    assert len(ref) == 6
    for name, rows in ref.items():
        m = load_model(name)
        assert m.options == ModelOptions()
        for row in rows:
            q = np.array([float.fromhex(x) for x in row["q"]])
            qd = np.array([float.fromhex(x) for x in row["qd"]])
            T, V = m.energy(q, qd)
            got = {"M": m.M(q), "f": m.f(q, qd), "C": m.C(q), "c": m.c(q),
                   "r1": m.r(q, 1.0), "r09": m.r(q, 0.9), "H": m.H(q, 0.9), "T": T, "V": V,
                   "kappa": m.sensors(q)[1]}
            for key, value in got.items():
                want = np.array([float.fromhex(x) for x in row[key]])
                value = np.array(value, dtype=float).ravel(order="F")
                assert value.shape == want.shape, (name, key)
                scale = np.abs(want).max(initial=0.0)
                assert np.abs(value - want).max(initial=0.0) <= 4 * EPS * scale, (name, key)


@pytest.fixture(scope="module")
def stiff_reference(references):
    base = references.Robot
    gl = references.gauss_legendre

    class StiffRobotReference(base):
        """The spec's rig with link 2's material points shortened by s(x) qe^2."""

        def g(self, x: float) -> float:
            """1/2 int_0^x phi'^2 by Gauss-Legendre per piece of the spec's phi."""
            total = 0.0
            for lo, hi in ((0.0, self.lL), (self.lL, self.l2)):
                hi = min(hi, x)
                if hi > lo:
                    xs, ws = gl(lo, hi, 10)
                    total += float(np.sum(ws * self.dphi(xs) ** 2))
            return 0.5 * total

        def point2(self, q, x):
            qe, s1, _, a1, _ = q
            R = self._rot(a1 - self.dphi0 * qe)
            return np.array([s1, 0]) + R @ np.array([x - self.g(x) * qe**2, self.phi(x) * qe])

        def c(self, q):
            return self.point1(q, self.l1) - self.point2(q, self.lL)

    return StiffRobotReference(references.raw("flexible_parallel_robot"))


def test_stiffened_robot_matches_the_independent_reference(stiff_reference, robot_ref):
    model = load_model("flexible_parallel_robot", options=STIFF)
    rng = np.random.default_rng(16)
    moved = 0.0
    for _ in range(8):
        q = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.2, 1), rng.uniform(-0.2, 1),
                      rng.uniform(0.15, 1.35), rng.uniform(-1.35, -0.15)])
        qd = rng.uniform(-2, 2, 5)
        M_ref = stiff_reference.M(q)
        np.testing.assert_allclose(np.array(model.M(q)), M_ref, atol=1e-12)
        moved = max(moved, float(np.abs(M_ref - robot_ref.M(q)).max()))
        f_ref = stiff_reference.f(q, qd)
        np.testing.assert_allclose(arr(model.f(q, qd)), f_ref,
                                   atol=1e-7 * max(1.0, np.abs(f_ref).max()))
        np.testing.assert_allclose(arr(model.c(q)), stiff_reference.c(q), atol=1e-14)
        np.testing.assert_allclose(np.array(model.C(q)), stiff_reference.C(q), atol=1e-13)
        np.testing.assert_allclose(arr(model.r(q, 0.9)), stiff_reference.r(q, 0.9), atol=1e-14)
    assert moved > 1e-5  # the option changes the mass matrix where qe != 0


@pytest.mark.parametrize("builtin, document", [
    ("flexible_parallel_robot", "parallel_robot_mechanism"),
    ("cart_flexible_beam", "cart_beam_mechanism")])
def test_builtin_and_document_forms_agree_with_the_option(builtin, document):
    a = load_model(builtin, options=STIFF)
    b = load_model(document, options=STIFF)
    lin = load_model(builtin)
    rng = np.random.default_rng(3)
    moved = 0.0
    for _ in range(30):
        q = rng.normal(0.0, 0.3, a.n_q)
        q[a.elastic] *= 0.1
        qd = rng.normal(0.0, 1.0, a.n_q)
        pairs = [(a.M(q), b.M(q)), (a.f(q, qd), b.f(q, qd)), (a.c(q), b.c(q)),
                 (a.C(q), b.C(q)), (a.r(q, 0.9), b.r(q, 0.9)), (a.H(q, 0.9), b.H(q, 0.9)),
                 (a.energy(q, qd)[0], b.energy(q, qd)[0])]
        for x, y in pairs:
            np.testing.assert_allclose(np.array(x, dtype=float), np.array(y, dtype=float),
                                       rtol=0, atol=1e-12)
        moved = max(moved, float(np.abs(arr(a.f(q, qd)) - arr(lin.f(q, qd))).max()))
    assert moved > 1e-6


def test_the_option_changes_nothing_at_rest():
    lin = load_model("flexible_parallel_robot")
    stiff = load_model("flexible_parallel_robot", options=STIFF)
    q = lin.ik_guess(np.array([0.05, -0.5]))
    qd = np.zeros(lin.n_q)
    for fa, fb in ((lin.M, stiff.M), (lin.c, stiff.c), (lin.C, stiff.C)):
        np.testing.assert_allclose(np.array(fb(q)), np.array(fa(q)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(arr(stiff.f(q, qd)), arr(lin.f(q, qd)), rtol=0, atol=1e-15)
    for w in (1.0, 0.9625):
        za = zero_dynamics(InverseModel(lin, w), np.array([0.0, -0.55]))
        zb = zero_dynamics(InverseModel(stiff, w), np.array([0.0, -0.55]))
        np.testing.assert_allclose(np.sort_complex(zb.eigenvalues),
                                   np.sort_complex(za.eigenvalues), rtol=1e-10)
        assert zb.hyperbolic


def test_the_option_is_part_of_the_task_and_its_id(example_doc):
    example = example_doc
    doc = example("line_exact")
    _, rid, model = prepare(doc)
    doc_false = example("line_exact")
    doc_false["model"]["options"] = {"geometric_stiffening": False}
    task_false, rid_false, model_false = prepare(doc_false)
    assert rid_false == rid and "options" not in task_false["model"]
    assert model_false is model
    doc_true = example("line_exact")
    doc_true["model"]["options"] = STIFF
    task_true, rid_true, model_true = prepare(doc_true)
    assert rid_true != rid and task_true["model"]["options"] == STIFF
    assert model_true.options.geometric_stiffening and not model.options.geometric_stiffening
    # the Python call writes the model's options into its task
    m = flexinv.load_model("flexible_parallel_robot", options=STIFF)
    traj = trajectory_from_document(doc["trajectory"], 2)
    written = task_document(m, traj, "exact", horizon=[0.0, 2.0])
    assert written["model"]["options"] == STIFF
    assert prepare(written)[1] == rid_true


@pytest.mark.parametrize("options, path", [
    ({"stiffening": True}, "/model/options/stiffening"),
    ({"geometric_stiffening": 1}, "/model/options/geometric_stiffening")])
def test_invalid_options_are_refused_naming_the_field(example_doc, options, path):
    doc = example_doc("line_exact")
    doc["model"]["options"] = options
    with pytest.raises(FlexinvError) as exc:
        prepare(doc)
    assert exc.value.code == "invalid_task" and exc.value.path == path
    with pytest.raises(FlexinvError) as exc:
        load_model("flexible_parallel_robot", options=options)
    assert exc.value.code == "invalid_task" and exc.value.path == path


def test_exact_inversion_with_the_option_is_bounded_and_tracks_its_model(solve_example):
    st = solve_example("line_exact", {"model/options": STIFF})
    lin = solve_example("line_exact")
    res = st.result
    assert res.success and st.model.options.geometric_stiffening
    assert res.diagnostics["tracking_error_exact_max"] < 1e-9
    for end in ("start", "end"):
        assert res.diagnostics["zero_dynamics"][end]["hyperbolic"]
    # a second-order effect of the fast line: small, but far above the solver tolerance
    du = float(np.abs(res.u - lin.result.u).max())
    assert 1e-4 < du < 0.01 * float(np.abs(lin.result.u).max())


def test_the_option_changes_nothing_measurable_on_a_slow_motion(solve_example):
    """The reference line in 2 s instead of 0.5 s: the axial loads are 16 times smaller
    and the option's change of the feedforward, second order in them, lies below the
    rig's encoder resolution (1 um) in the slider positions and 1e-4 of the currents."""
    changes = {"trajectory/duration": 2.0, "horizon": "auto"}
    lin = solve_example("line_exact", changes)
    stiff = solve_example("line_exact", {**changes, "model/options": STIFF})
    a, b = lin.result, stiff.result
    assert a.success and b.success and a.t.shape == b.t.shape
    np.testing.assert_allclose(b.t, a.t, rtol=0, atol=1e-12)
    act = lin.model.actuated
    ds = float(np.abs(b.q[:, act] - a.q[:, act]).max())
    du = float(np.abs(b.u - a.u).max())
    assert 0.0 < ds < 1e-6
    assert 0.0 < du < 1e-4 * float(np.abs(a.u).max())


def test_the_option_defaults_are_stated_once_alike(solve_example):
    """The normalization's defaults, the schema's and the dataclass's agree, and a result
    of a task with the option is a valid result document that reads back."""
    import dataclasses

    from flexinv.schemas import validation
    from flexinv.solvers.result import InversionResult

    fields = {f.name: f.default for f in dataclasses.fields(ModelOptions)}
    assert validation.MODEL_OPTION_DEFAULTS == fields
    schema = validation.load_schema("task")["properties"]["model"]["properties"]["options"]
    assert {k: v["default"] for k, v in schema["properties"].items()} == fields
    st = solve_example("line_exact", {"model/options": STIFF})
    doc = st.document()
    validation.validate(doc, "result")
    back = InversionResult.from_document(doc)
    assert back.task["model"]["options"] == STIFF and back.id == st.id

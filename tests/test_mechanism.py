"""Declarative mechanisms (solvers/mechanism.py).

1. The two built-in models written as mechanism documents derive the same M, f, B, c, r,
   r_re and sensors as the hand-written models at 100 random states, and the spec's check
   values and the independent numpy references of tests/conftest.py hold for them.
2. A two-link arm nobody wrote by hand: its rigid mass matrix against the closed-form
   two-link formulas, its locked-joint bending frequency against the exact Euler-Bernoulli
   cantilever-with-tip-mass frequency (root of the transcendental frequency equation by
   brentq), and the exact inversion of a line and a circle, whose feedforward drives the
   model's own forward dynamics along the line to 1e-6 m (the rigid feedforward does not).
3. Refusals of documents above the caps or with non-physical values, naming the field.
"""

from __future__ import annotations

import copy
import json
import math
from importlib import resources

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline
from scipy.optimize import brentq

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.model import builtin_model_names, load_model, mechanism_model_names
from flexinv.solvers.zero_dynamics import zero_dynamics

ROBOT, CART = "flexible_parallel_robot", "cart_flexible_beam"
ROBOT_DOC, CART_DOC, ARM = "parallel_robot_mechanism", "cart_beam_mechanism", "two_link_arm"
SPEC_Q0 = [0.0, 0.433012701892, 0.061858957413, math.asin(0.55 / 0.7), -math.asin(0.55 / 0.7)]


def arr(x) -> np.ndarray:
    return np.array(x, dtype=float).ravel()


def document(name: str) -> dict:
    path = resources.files("flexinv.solvers").joinpath("models", f"{name}.json")
    return json.loads(path.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def robot_doc():
    return load_model(ROBOT_DOC)


@pytest.fixture(scope="module")
def cart_doc():
    return load_model(CART_DOC)


# --------------------------------------------------------------------------------------
# 1. the built-ins as documents
# --------------------------------------------------------------------------------------

def test_shipped_documents_are_listed_apart_from_the_builtins():
    assert builtin_model_names() == sorted([ROBOT, CART])
    assert {ROBOT_DOC, CART_DOC, ARM} <= set(mechanism_model_names())


def _same_functions(a, b, rng, n=100, q_scale=0.5):
    err: dict[str, float] = {}

    def note(key, x, y):
        err[key] = max(err.get(key, 0.0), float(np.abs(np.array(x) - np.array(y)).max(
            initial=0.0)))

    for _ in range(n):
        q, qd, w = rng.normal(size=a.n_q) * q_scale, rng.normal(size=a.n_q), rng.uniform()
        note("M", a.M(q), b.M(q))
        note("f", a.f(q, qd), b.f(q, qd))
        note("B", a.B(q), b.B(q))
        note("c", a.c(q), b.c(q))
        note("C", a.C(q), b.C(q))
        note("r", a.r(q, 1.0), b.r(q, 1.0))
        note("r_re", a.r(q, w), b.r(q, w))
        note("H", a.H(q, w), b.H(q, w))
        for k in range(2):
            note(f"sensors{k}", a.sensors(q)[k], b.sensors(q)[k])
            note(f"energy{k}", a.energy(q, qd)[k], b.energy(q, qd)[k])
    return err


@pytest.mark.parametrize("builtin, doc", [(ROBOT, ROBOT_DOC), (CART, CART_DOC)])
def test_document_derives_the_hand_written_model(builtin, doc):
    a, b = load_model(builtin), load_model(doc)
    assert b.structure == a.structure
    assert (b.n_c, b.n_u, b.n_r) == (a.n_c, a.n_u, a.n_r)
    np.testing.assert_array_equal(b.B_const, a.B_const)
    np.testing.assert_allclose(b.D, a.D, rtol=1e-13, atol=0)
    err = _same_functions(a, b, np.random.default_rng(11))
    assert max(err.values()) < 1e-12, err
    for key, value in a.constants.items():
        assert b.constants[key] == pytest.approx(value, rel=1e-12), key
    assert b.limits == a.limits


@pytest.mark.parametrize("builtin, doc", [(ROBOT, ROBOT_DOC), (CART, CART_DOC)])
def test_document_rigid_and_payload_variants_match(builtin, doc):
    a, b = load_model(builtin), load_model(doc)
    for x, y in ((a.rigid(), b.rigid()), (a.with_payload(0.4), b.with_payload(0.4))):
        assert x.q_names == y.q_names
        err = _same_functions(x, y, np.random.default_rng(3), n=20)
        assert max(err.values()) < 1e-12, err
    assert b.with_payload(0.4).constants["f_bend_locked"] == pytest.approx(
        a.with_payload(0.4).constants["f_bend_locked"], rel=1e-12)


@pytest.mark.parametrize("overrides", [{"EI": 24.0}, {"l2": 0.8, "lL": 0.25},
                                       {"x_gauges": [0.1, 0.2, 0.6]}, {"zeta": 0.05}])
def test_document_parameters_take_task_overrides(overrides):
    a, b = load_model(ROBOT, overrides), load_model(ROBOT_DOC, overrides)
    err = _same_functions(a, b, np.random.default_rng(5), n=20)
    assert max(err.values()) < 1e-12, err
    assert b.parameters == a.parameters


@pytest.mark.parametrize("key, value, tol", [
    ("phi_d0", -0.535714285714, 5e-13), ("gamma", 1.366071428571, 5e-13),
    ("ke", 321.428571429, 5e-10), ("m_e", 0.665846938776, 5e-13),
    ("de", 0.292589972706, 5e-13), ("int_phi2", 0.109744897959, 5e-13),
    ("f_bend_locked", 3.496835, 5e-7),
])
def test_robot_document_constants_match_spec_digits(robot_doc, key, value, tol):
    assert robot_doc.constants[key] == pytest.approx(value, abs=tol)


def test_robot_document_check_values_match_spec_and_reference(robot_doc, robot_ref):
    assert robot_doc.constants["kappa_coeff"] == pytest.approx(
        [5.357142857143, 6.696428571429], abs=5e-13)
    np.testing.assert_allclose(robot_doc.ik_guess(np.array([0.0, -0.55])), SPEC_Q0,
                               atol=5e-13)
    q = InverseModel(robot_doc, 1.0).pose(np.array([0.0, -0.55]))
    np.testing.assert_allclose(q, SPEC_Q0, atol=5e-12)
    assert arr(robot_doc.M(q))[0] == pytest.approx(1.282588010204, abs=5e-13)
    q1, qd = np.array(SPEC_Q0) + np.array([0.01, 0, 0, 0, 0]), np.array(
        [0.1, 0.2, -0.3, 0.5, -0.4])
    assert float(robot_doc.energy(q1, qd)[0]) == pytest.approx(0.323277963916, abs=5e-13)
    np.testing.assert_allclose(arr(robot_doc.f(q1, qd)), [-3.241899, -0.152383, 0.007423,
                                                          -0.000737, 0.0], atol=5e-7)
    np.testing.assert_allclose(arr(robot_doc.c(q1)), [-0.001265, 0.000991], atol=5e-7)
    np.testing.assert_allclose(arr(robot_doc.r(q1, 1.0)), [0.010927, -0.558348], atol=5e-7)
    np.testing.assert_allclose(arr(robot_doc.r(q1, 0.9625)), [0.010625, -0.558125],
                               atol=5e-7)
    # the independent numpy reference (complex-step Jacobians, Gauss-Legendre integrals)
    rng = np.random.default_rng(2)
    for _ in range(10):
        q = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.2, 1), rng.uniform(-0.2, 1),
                      rng.uniform(0.15, 1.35), rng.uniform(-1.35, -0.15)])
        qd = rng.uniform(-2, 2, 5)
        w = rng.uniform()
        np.testing.assert_allclose(np.array(robot_doc.M(q)), robot_ref.M(q), atol=1e-12)
        f_ref = robot_ref.f(q, qd)
        np.testing.assert_allclose(arr(robot_doc.f(q, qd)), f_ref,
                                   atol=1e-7 * max(1.0, np.abs(f_ref).max()))
        np.testing.assert_allclose(arr(robot_doc.c(q)), robot_ref.c(q), atol=1e-14)
        np.testing.assert_allclose(arr(robot_doc.r(q, w)), robot_ref.r(q, w), atol=1e-14)
        np.testing.assert_allclose(np.array(robot_doc.H(q, w)), robot_ref.H(q, w),
                                   atol=1e-13)


@pytest.mark.parametrize("w, want", [(1.0, [-126.664, 143.172]),
                                     (0.9625, [-18.496 - 200.740j, -18.496 + 200.740j]),
                                     (0.0, [-0.220 - 21.970j, -0.220 + 21.970j])])
def test_robot_document_zero_dynamics_match_spec(robot_doc, w, want):
    zd = zero_dynamics(InverseModel(robot_doc, w), np.array([0.0, -0.55]))
    got = np.sort_complex(zd.eigenvalues)
    want = np.sort_complex(np.array(want, dtype=complex))
    np.testing.assert_allclose(got.real, want.real, atol=5.0001e-4)
    np.testing.assert_allclose(got.imag, want.imag, atol=5.0001e-4)


def test_cart_document_check_values(cart_doc, cart_ref):
    M = np.array(cart_doc.M([0.01, 0.2]))
    np.testing.assert_allclose(M, cart_ref.M, atol=1e-14)
    assert M[0, 0] == pytest.approx(0.347142857143, abs=5e-13)
    assert M[0, 1] == pytest.approx(0.375, abs=1e-14)
    assert M[1, 1] == pytest.approx(2.0, abs=1e-14)
    assert cart_doc.constants["ke"] == pytest.approx(96.0, abs=1e-12)
    assert cart_doc.constants["de"] == pytest.approx(0.115456856506, abs=5e-13)
    zd = zero_dynamics(InverseModel(cart_doc, 1.0), np.array([0.1]))
    np.testing.assert_allclose(np.sort_complex(zd.eigenvalues),
                               cart_ref.zero_dynamics_roots(1.0), atol=1e-8)


# --------------------------------------------------------------------------------------
# 2. the two-link arm
# --------------------------------------------------------------------------------------

def _arm(n_modes: int):
    doc = document(ARM)
    doc["mechanism"]["bodies"][1]["modes"]["n"] = n_modes
    return load_model(doc)


def test_arm_rigid_mass_matrix_and_kinematics_are_the_two_link_formulas():
    model = _arm(2)
    p = model.parameters
    m2 = p["rhoA2"] * p["l2"] + p["m_tip"]
    S2 = p["rhoA2"] * p["l2"] ** 2 / 2 + p["m_tip"] * p["l2"]
    J2 = p["rhoA2"] * p["l2"] ** 3 / 3 + p["m_tip"] * p["l2"] ** 2
    J1 = p["rhoA1"] * p["l1"] ** 3 / 3 + p["m_elbow"] * p["l1"] ** 2 + p["J_hub"]
    l1 = p["l1"]
    rng = np.random.default_rng(4)
    for _ in range(20):
        a1, a2 = rng.uniform(-3, 3, 2)
        q = np.array([0.0, 0.0, a1, a2])
        M = np.array(model.M(q))[2:, 2:]
        c2 = math.cos(a2)
        want = [[J1 + m2 * l1**2 + J2 + 2 * l1 * S2 * c2, J2 + l1 * S2 * c2],
                [J2 + l1 * S2 * c2, J2]]
        np.testing.assert_allclose(M, want, atol=1e-13)
        tip = [l1 * math.cos(a1) + p["l2"] * math.cos(a1 + a2),
               l1 * math.sin(a1) + p["l2"] * math.sin(a1 + a2)]
        np.testing.assert_allclose(arr(model.r(q, 1.0)), tip, atol=1e-15)
    np.testing.assert_array_equal(model.B_const, [[0, 0], [0, 0], [p["kT1"], 0],
                                                  [0, p["kT2"]]])
    assert model.q_names == ["forearm_q1", "forearm_q2", "a1", "a2"]


def _cantilever_tip_mass_frequency(p) -> float:
    """First bending frequency [Hz] of the clamped Euler-Bernoulli beam with a tip mass."""
    ratio = p["m_tip"] / (p["rhoA2"] * p["l2"])

    def freq_eq(b):
        return 1 + math.cos(b) * math.cosh(b) + ratio * b * (
            math.cos(b) * math.sinh(b) - math.sin(b) * math.cosh(b))

    beta = brentq(freq_eq, 0.5, math.pi)  # the first root lies below that of no tip mass
    return beta**2 * math.sqrt(p["EI"] / (p["rhoA2"] * p["l2"] ** 4)) / (2 * math.pi)


def _locked_joint_frequencies(model, q) -> np.ndarray:
    """Eigenfrequencies [Hz] with the actuated joints locked: the elastic blocks of M and
    of the Hessian of V."""
    e = model.elastic
    K = np.array(ca.Function("K", [model.q_sym], [ca.hessian(model.V_expr, model.q_sym)[0]])(q))
    lam = scipy.linalg.eigh(K[np.ix_(e, e)], np.array(model.M(q))[np.ix_(e, e)],
                            eigvals_only=True)
    return np.sqrt(lam) / (2 * math.pi)


@pytest.mark.parametrize("n_modes, tol", [(1, 0.25), (2, 0.01), (3, 0.001)])
def test_arm_locked_bending_frequency_converges_to_euler_bernoulli(n_modes, tol):
    model = _arm(n_modes)
    exact = _cantilever_tip_mass_frequency(model.parameters)
    q = model.ik_guess(np.array([0.45, 0.0]))
    f1 = _locked_joint_frequencies(model, q)[0]
    # Rayleigh-Ritz: an upper bound that decreases with the number of modes
    assert exact <= f1 <= exact * (1 + tol)
    if n_modes == 1:
        assert f1 > exact * 1.01  # one polynomial mode is not enough: the test can fail
    assert model.constants["f_bend_locked"] == pytest.approx(f1, rel=1e-10)


ARM_LINE = {"kind": "line", "start": [0.45, 0.0], "end": [0.35, 0.3], "t_start": 1.0,
            "duration": 0.5, "profile": "poly7"}
ARM_CIRCLE = {"kind": "circle", "center": [0.40, 0.15], "radius": 0.08, "angle_start": 0.0,
              "t_start": 1.0, "duration": 1.0, "profile": "poly7"}


def _arm_task(trajectory: dict, method: str = "exact") -> dict:
    return {"schema": "flexinv.task/1", "model": {"name": ARM}, "trajectory": trajectory,
            "horizon": "auto", "method": method}


@pytest.fixture(scope="module")
def arm_line():
    from flexinv.solvers.tasks import solve_task

    return solve_task(_arm_task(ARM_LINE)), solve_task(_arm_task(ARM_LINE, "rigid"))


def _simulate(model, res, t_end: float | None = None) -> float:
    """Largest end-effector error of the model's forward dynamics driven by res.u (ideal
    actuators, u by a cubic spline through the samples), from the result's first state to
    ``t_end`` (default: the end of the result)."""
    from flexinv.solvers.forward_model import forward_model

    fm = forward_model(model)
    ind = list(fm.partition.independent)
    cols = [model.q_names.index(n) for n in res.names["q"]]
    q0, qd0 = np.zeros(model.n_q), np.zeros(model.n_q)
    q0[cols], qd0[cols] = res.q[0], res.qd[0]
    u = CubicSpline(res.t, res.u, axis=0)
    guess = [q0]  # the last pose: the dependent coordinates' Newton start (Fig. 7)

    def rhs(t, x):
        xd, guess[0] = fm.rhs(x, u(t), guess[0])
        return xd

    n = res.t.size if t_end is None else int(np.searchsorted(res.t, t_end, side="right"))
    sol = solve_ivp(rhs, (res.t[0], res.t[n - 1]), np.concatenate([q0[ind], qd0[ind]]),
                    method="DOP853", rtol=1e-11, atol=1e-13, t_eval=res.t[:n],
                    max_step=float(res.t[1] - res.t[0]))  # Newton stays on its branch
    assert sol.success
    q = q0
    err = 0.0
    for x, rd in zip(sol.y.T, res.r_desired[:n], strict=True):
        q = fm.pose(x[:fm.n_i], q)
        err = max(err, float(np.abs(arr(model.r(q, 1.0)) - rd).max()))
    return err


def test_arm_exact_line_is_bounded_and_noncausal(arm_line):
    solved, _ = arm_line
    res = solved.result
    assert res.success, res.message
    assert res.names["q"] == ["forearm_q1", "forearm_q2", "a1", "a2"]
    assert np.all(np.isfinite(res.u))
    # the 4-dimensional internal dynamics is a saddle (nonminimum phase)
    zd = zero_dynamics(InverseModel(solved.model, 1.0), np.array(ARM_LINE["start"]))
    assert zd.eigenvalues.size == 4 and zd.hyperbolic
    assert (zd.eigenvalues.real > 0).sum() == 2
    # noncausal: the inputs act before the end-effector moves (t < t_start), and the
    # solution starts and ends at rest
    pre = res.t < ARM_LINE["t_start"]
    assert pre.any() and np.abs(res.u[pre]).max() > 1e-3
    assert np.abs(res.u[[0, -1]]).max() < 1e-6 * np.abs(res.u).max() + 1e-9
    assert np.abs(res.qd[[0, -1]]).max() < 1e-6


def test_arm_feedforward_tracks_the_line_in_the_forward_model(arm_line):
    exact, rigid = arm_line
    assert _simulate(exact.model, exact.result) < 1e-6
    # the rigid feedforward does not: its error is largest while the arm accelerates (about
    # 0.9 mm near t = 1.13 s), so the first half of the line shows it
    half = ARM_LINE["t_start"] + 0.5 * ARM_LINE["duration"]
    assert _simulate(exact.model, rigid.result, t_end=half) > 1e-4


def test_arm_exact_circle(arm_line):
    from flexinv.solvers.tasks import solve_task

    solved = solve_task(_arm_task(ARM_CIRCLE))
    res = solved.result
    assert res.success, res.message
    np.testing.assert_allclose(res.r, res.r_desired, atol=1e-9)
    assert np.abs(res.u[[0, -1]]).max() < 1e-6 * np.abs(res.u).max() + 1e-9


FIVE_BAR = "five_bar_flexible"
FIVE_BAR_LINE = {"kind": "line", "start": [0.25, 0.55], "end": [0.32, 0.48], "t_start": 1.0,
                 "duration": 0.5, "profile": "poly7"}


def _task(model: str, trajectory: dict, method: str = "exact", parameters=None) -> dict:
    return {"schema": "flexinv.task/1", "model": {"name": model,
                                                  "parameters": parameters or {}},
            "trajectory": trajectory, "horizon": "auto", "method": method}


def test_five_bar_with_a_flexible_link_exact_line():
    """A closed loop (n_c = 2): the exact feedforward drives the forward model in minimal
    form (Newton on c = 0 at every step) along the line."""
    from flexinv.solvers.tasks import solve_task

    solved = solve_task(_task(FIVE_BAR, FIVE_BAR_LINE))
    model, res = solved.model, solved.result
    assert (model.n_c, model.q_names) == (2, ["qe", "a1", "a2", "b1", "b2"])
    assert res.success, res.message
    zd = zero_dynamics(InverseModel(model, 1.0), np.array(FIVE_BAR_LINE["start"]))
    assert zd.hyperbolic and not zd.asymptotically_stable
    assert res.diagnostics["constraint_residual_max"] < 1e-12
    assert _simulate(model, res) < 1e-6


def test_exact_inversion_of_a_minimum_phase_output():
    """With the loop joint further out the exact end-effector of the five-bar has a stable
    zero dynamics: no unstable boundary conditions (n_u = 0), which the stable inversion's
    Newton step must handle (it took all residuals as the terminal rows)."""
    from flexinv.solvers.tasks import solve_task

    params = {"l2": 0.55, "lL": 0.35}
    solved = solve_task(_task(FIVE_BAR, FIVE_BAR_LINE, parameters=params))
    zd = zero_dynamics(InverseModel(solved.model, 1.0), np.array(FIVE_BAR_LINE["start"]))
    assert zd.asymptotically_stable
    res = solved.result
    assert res.success, res.message
    np.testing.assert_allclose(res.r, res.r_desired, atol=1e-9)
    assert _simulate(solved.model, res) < 1e-6


def test_arm_task_overrides_reach_the_document():
    from flexinv.solvers.tasks import prepare

    _, rid0, m0 = prepare(_arm_task(ARM_LINE))
    task = _arm_task(ARM_LINE)
    task["model"]["parameters"] = {"m_tip": 0.3}
    _, rid1, m1 = prepare(task)
    assert rid1 != rid0
    assert m1.parameters["m_tip"] == 0.3
    assert m1.constants["f_bend_locked"] < m0.constants["f_bend_locked"]
    task["model"]["parameters"] = {"m_tip": -0.3}
    with pytest.raises(FlexinvError) as exc:
        prepare(task)
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/model/parameters/m_tip")


# --------------------------------------------------------------------------------------
# 3. refusals
# --------------------------------------------------------------------------------------

def _refused(doc) -> FlexinvError:
    with pytest.raises(FlexinvError) as exc:
        load_model(doc)
    assert exc.value.code == "invalid_task"
    return exc.value


def _edit(name, path, value):
    doc = document(name)
    *head, last = path
    node = doc
    for key in head:
        node = node[key]
    node[last] = value
    return doc


@pytest.mark.parametrize("path, value, where", [
    (("parameters", "EI"), 0.0, "/model/parameters/EI"),
    (("parameters", "rhoA2"), -0.4, "/model/parameters/rhoA2"),
    (("parameters", "m_tip"), -1.0, "/model/parameters/m_tip"),
    (("parameters", "zeta"), 1.5, "/model/parameters/zeta"),
    (("parameters", "x_gauges"), [0.05, 0.6], "/model/parameters/x_gauges/1"),
    (("mechanism", "bodies", 1, "EI"), -4.2, "/model/mechanism/bodies/1/EI"),
    (("mechanism", "bodies", 1, "length"), 0.0, "/model/mechanism/bodies/1/length"),
    (("mechanism", "bodies", 1, "joint", "parent"), "elbow",
     "/model/mechanism/bodies/1/joint/parent"),
    (("mechanism", "bodies", 1, "joint", "parent_point"), 0.5,
     "/model/mechanism/bodies/1/joint/parent_point"),
    (("mechanism", "bodies", 1, "joint", "point"), 0.1,
     "/model/mechanism/bodies/1/joint/point"),
    (("mechanism", "bodies", 1, "frame"), "chord", "/model/mechanism/bodies/1/modes/kind"),
    (("mechanism", "bodies", 1, "modes"), {"kind": "polynomial", "n": 5},
     "/mechanism/bodies/1/modes/n"),
    (("mechanism", "actuators", 1, "constant"), 0.0,
     "/model/mechanism/actuators/1/constant"),
    (("mechanism", "actuators", 1, "coordinate"), "a1",
     "/model/mechanism/actuators/1/coordinate"),
    (("mechanism", "output", "components"), ["x"], "/model/mechanism/output/components"),
    (("mechanism", "sensors", "encoders"), ["a3"], "/model/mechanism/sensors/encoders/0"),
])
def test_non_physical_arm_document_is_refused_naming_the_field(path, value, where):
    e = _refused(_edit(ARM, path, value))
    assert e.path == where, e.message


def test_robot_document_support_beyond_the_link_is_refused():
    e = _refused(_edit(ROBOT_DOC, ("parameters", "lL"), 0.7))
    assert e.path == "/model/mechanism/bodies/2/modes/supports/1"


def test_documents_above_the_caps_are_refused():
    from flexinv.solvers import mechanism

    doc = document(ARM)
    link = doc["mechanism"]["bodies"][0]
    doc["mechanism"]["bodies"] = [dict(link, name=f"b{k}") for k in range(9)]
    e = _refused(doc)
    assert e.path == "/mechanism/bodies"
    doc = document(ARM)
    doc["description"] = "x" * mechanism.MAX_DOCUMENT_BYTES
    e = _refused(doc)
    assert e.path == "" and "cap" in e.message


def test_unbalanced_mechanism_is_refused():
    doc = document(ROBOT_DOC)
    doc["mechanism"]["closures"] = []
    e = _refused(doc)
    assert e.path == "/model/mechanism/closures"
    assert "a1" in e.message and "a2" in e.message


def test_document_is_not_modified_and_copies_are_independent():
    doc = document(ARM)
    before = copy.deepcopy(doc)
    m = load_model(doc)
    doc["parameters"]["EI"] = 1.0
    assert m.parameters["EI"] == before["parameters"]["EI"]
    assert load_model(before).constants["ke"] == m.constants["ke"]


# --------------------------------------------------------------------------------------
# flexinv models check
# --------------------------------------------------------------------------------------

def _check(capsys, *argv) -> dict:
    from flexinv.client.cli import main

    assert main(["models", "check", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_models_check_robot_document_matches_the_spec(capsys):
    path = resources.files("flexinv.solvers").joinpath("models", f"{ROBOT_DOC}.json")
    rep = _check(capsys, str(path), "--at", "0", "-0.55")
    assert rep["coordinates"] == ["qe", "s1", "s2", "a1", "a2"]
    np.testing.assert_allclose(list(rep["rest_pose"]["q"].values()), SPEC_Q0, atol=5e-12)
    assert rep["locked_actuator_frequencies_hz"] == pytest.approx([3.496835], abs=5e-7)
    ev = np.sort([complex(*z) for z in rep["zero_dynamics"]["eigenvalues"]])
    np.testing.assert_allclose(ev.real, [-126.664, 143.172], atol=5.0001e-4)
    assert rep["zero_dynamics"]["hyperbolic"] and not rep["zero_dynamics"]["minimum_phase"]
    rep = _check(capsys, str(path), "--at", "0", "-0.55", "--w", "0.9625")
    assert rep["zero_dynamics"]["minimum_phase"]


def test_models_check_arm(capsys):
    path = resources.files("flexinv.solvers").joinpath("models", f"{ARM}.json")
    rep = _check(capsys, str(path), "--at", "0.45", "0.0")
    exact = _cantilever_tip_mass_frequency(document(ARM)["parameters"])
    f = rep["locked_actuator_frequencies_hz"]
    assert len(f) == 2 and exact <= f[0] <= 1.01 * exact
    assert rep["zero_dynamics"]["dimension"] == 4 and rep["zero_dynamics"]["hyperbolic"]
    q = rep["rest_pose"]["q"]
    p = document(ARM)["parameters"]
    tip = [p["l1"] * math.cos(q["a1"]) + p["l2"] * math.cos(q["a1"] + q["a2"]),
           p["l1"] * math.sin(q["a1"]) + p["l2"] * math.sin(q["a1"] + q["a2"])]
    np.testing.assert_allclose(tip, [0.45, 0.0], atol=1e-12)


def test_models_check_refuses_a_position_outside_the_workspace():
    from flexinv.client.cli import main

    path = resources.files("flexinv.solvers").joinpath("models", f"{ARM}.json")
    assert main(["models", "check", str(path), "--at", "0.9", "0.0"]) == 2
    assert main(["models", "check", str(path), "--at", "0.4"]) == 2


def test_inline_numbers_equal_parameter_references():
    """The arm with every parameter reference replaced by its number (an empty
    ``parameters``) is the same model."""
    doc = document(ARM)
    params = doc["parameters"]

    def inline(node):
        if isinstance(node, dict):
            return {k: (params[v] if isinstance(v, str) and v in params and k not in (
                "name", "parent", "body", "coordinate", "input") else inline(v))
                for k, v in node.items()}
        if isinstance(node, list):
            return [params[v] if isinstance(v, str) and v in params else inline(v)
                    for v in node]
        return node

    doc["mechanism"] = inline(doc["mechanism"])
    doc["parameters"] = {}
    assert doc["mechanism"]["bodies"][1]["EI"] == params["EI"]
    a, b = load_model(ARM), load_model(doc)
    err = _same_functions(a, b, np.random.default_rng(9), n=20)
    assert max(err.values()) < 1e-12, err


def test_a_coordinate_without_inertia_is_refused():
    """Link 1 of the robot without mass: a2 moves no mass, M is singular."""
    doc = document(ROBOT_DOC)
    doc["parameters"].update(rhoA1=0.0, m_L=0.0)
    e = _refused(doc)
    assert e.path == "/model/mechanism/bodies" and "a2" in e.message
    with pytest.raises(FlexinvError) as exc:  # the same through a task's overrides
        load_model(ROBOT_DOC, {"rhoA1": 0.0, "m_L": 0.0})
    assert "a2" in exc.value.message

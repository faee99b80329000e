"""Models (solvers/model.py) against the reference rig's specification (Sects. 1, 2, 5, 6) and
against an independent numpy implementation of the spec's kinematics (tests/conftest.py:
RobotReference, CartReference: complex-step Jacobians, Gauss-Legendre mass integrals,
Lagrange's equations by finite differences), plus an energy balance along an integrated free
motion."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import builtin_model_names, load_model

ROBOT, CART = "flexible_parallel_robot", "cart_flexible_beam"

# the specification's check values, Sect. 5 (digits as printed there; tolerance half a
# unit of the last digit)
SPEC_Q0 = [0.0, 0.433012701892, 0.061858957413, math.asin(0.55 / 0.7), -math.asin(0.55 / 0.7)]
SPEC_M_Q0 = np.array([
    [1.282588, 0.785223, 0.0, 0.67275, 0.0],
    [0.785223, 3.02, 0.0, 0.4455, 0.0],
    [0.0, 0.0, 2.4, 0.0, 0.058929],
    [0.67275, 0.4455, 0.0, 0.3626, 0.0],
    [0.0, 0.0, 0.058929, 0.0, 0.018],
])
SPEC_QD = np.array([0.1, 0.2, -0.3, 0.5, -0.4])


def arr(x) -> np.ndarray:
    return np.array(x, dtype=float).ravel()


def spec_state():
    q = np.array(SPEC_Q0) + np.array([0.01, 0, 0, 0, 0])
    return q, SPEC_QD.copy()


# hypothesis strategy: any chain-coordinate vector in the operating region (M, f, c, r are
# defined for every q; the constraints need not hold)
robot_q = st.tuples(
    st.floats(-0.05, 0.05), st.floats(-0.2, 1.0), st.floats(-0.2, 1.0),
    st.floats(0.15, 1.35), st.floats(-1.35, -0.15)).map(np.array)
robot_qd = st.tuples(*[st.floats(-2.0, 2.0)] * 5).map(np.array)


# --------------------------------------------------------------------------------------
# Sect. 5 check values
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("key, value, tol", [
    ("phi_d0", -0.535714285714, 5e-13),
    ("gamma", 1.366071428571, 5e-13),
    ("ke", 321.428571429, 5e-10),
    ("m_e", 0.665846938776, 5e-13),
    ("de", 0.292589972706, 5e-13),
    ("int_phi2", 0.109744897959, 5e-13),
    ("f_bend_locked", 3.496835, 5e-7),
])
def test_robot_constants_match_spec_digits(robot, key, value, tol):
    assert robot.constants[key] == pytest.approx(value, abs=tol)


def test_robot_kappa_coefficients_match_spec(robot):
    assert robot.constants["kappa_coeff"] == pytest.approx([5.357142857143, 6.696428571429],
                                                           abs=5e-13)


def test_robot_constants_match_independent_quadrature(robot, robot_ref):
    c = robot.constants
    assert c["phi_d0"] == pytest.approx(robot_ref.dphi0, rel=1e-10)
    assert c["gamma"] == pytest.approx(robot_ref.gamma, rel=1e-10)
    assert c["int_phi2"] == pytest.approx(robot_ref.int_phi2, rel=1e-12)
    assert c["m_e"] == pytest.approx(robot_ref.m_e, rel=1e-12)
    assert c["de"] == pytest.approx(robot_ref.de, rel=1e-12)
    assert c["kappa_coeff"] == pytest.approx(
        robot_ref.ddphi(np.array(robot.parameters["x_gauges"])), rel=1e-8)
    # the bending frequency is sqrt(ke / m_e) / 2 pi by definition
    assert c["f_bend_locked"] == pytest.approx(
        math.sqrt(robot_ref.ke / robot_ref.m_e) / (2 * math.pi), rel=1e-12)


def test_shape_function_properties(robot_ref):
    """phi(0) = phi(lL) = 0, phi(l2) = 1, C1 at lL, phi'' = 0 at both ends (spec Sect. 1)."""
    ref = robot_ref
    assert ref.phi(0.0) == 0.0 and abs(ref.phi(ref.lL)) < 1e-15
    assert ref.phi(ref.l2) == pytest.approx(1.0, abs=1e-15)
    assert ref.ddphi(ref.l2 - 1e-3) == pytest.approx(0.0, abs=3e-2)  # linear in x near l2
    # phi'' of the left piece is 3x/(a lL (lL + a)): zero at 0
    assert ref.ddphi(1e-3) == pytest.approx(3e-3 / (ref.a * ref.lL * (ref.lL + ref.a)),
                                            rel=1e-5)


@pytest.mark.parametrize("s", [0.0, 0.3, 0.7, 1.0])
def test_M_qeqe_at_zero_deformation_matches_spec(robot, robot_ref, s):
    q = robot_ref.rest_pose(np.array([0.0, -0.55]) + s * np.array([0.2, 0.2]))
    assert arr(robot.M(q))[0] == pytest.approx(1.282588010204, abs=5e-13)


def test_inverse_kinematics_q0(robot):
    from flexinv.solvers.inverse_model import InverseModel

    q_guess = robot.ik_guess(np.array([0.0, -0.55]))
    np.testing.assert_allclose(q_guess, SPEC_Q0, atol=5e-13)
    q = InverseModel(robot, 1.0).pose(np.array([0.0, -0.55]))
    np.testing.assert_allclose(q, SPEC_Q0, atol=5e-12)
    assert np.abs(arr(robot.c(q))).max() < 1e-14
    np.testing.assert_allclose(arr(robot.r(q, 1.0)), [0.0, -0.55], atol=1e-14)


def test_mass_matrix_q0_matches_spec(robot, robot_ref):
    M = np.array(robot.M(SPEC_Q0))
    np.testing.assert_allclose(M, SPEC_M_Q0, atol=5e-7)
    # the independent reference reproduces the spec too (validates the reference)
    np.testing.assert_allclose(robot_ref.M(np.array(SPEC_Q0)), SPEC_M_Q0, atol=5e-7)


def test_state_check_values_match_spec(robot):
    q, qd = spec_state()
    T, V = robot.energy(q, qd)
    assert float(T) == pytest.approx(0.323277963916, abs=5e-13)
    assert float(V) == pytest.approx(0.5 * robot.constants["ke"] * 0.01**2, rel=1e-14)
    np.testing.assert_allclose(arr(robot.f(q, qd)), [-3.241899, -0.152383, 0.007423,
                                                     -0.000737, 0.0], atol=5e-7)
    np.testing.assert_allclose(arr(robot.c(q)), [-0.001265, 0.000991], atol=5e-7)
    np.testing.assert_allclose(arr(robot.r(q, 1.0)), [0.010927, -0.558348], atol=5e-7)
    np.testing.assert_allclose(arr(robot.r(q, 0.9625)), [0.010625, -0.558125], atol=5e-7)


def test_state_check_values_match_reference(robot, robot_ref):
    q, qd = spec_state()
    assert float(robot.energy(q, qd)[0]) == pytest.approx(robot_ref.T(q, qd), rel=1e-13)
    np.testing.assert_allclose(arr(robot.f(q, qd)), robot_ref.f(q, qd), rtol=0, atol=1e-8)
    np.testing.assert_allclose(arr(robot.c(q)), robot_ref.c(q), atol=1e-15)
    np.testing.assert_allclose(arr(robot.r(q, 0.9625)), robot_ref.r(q, 0.9625), atol=1e-15)


# --------------------------------------------------------------------------------------
# random poses against the reference
# --------------------------------------------------------------------------------------

@settings(max_examples=25, deadline=None)
@given(q=robot_q)
def test_mass_matrix_symmetric_positive_definite_and_matches_reference(robot, robot_ref, q):
    M = np.array(robot.M(q))
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 1e-4
    np.testing.assert_allclose(M, robot_ref.M(q), rtol=0, atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(q=robot_q, qd=robot_qd)
def test_generalized_forces_match_lagrange_by_finite_differences(robot, robot_ref, q, qd):
    f = arr(robot.f(q, qd))
    f_ref = robot_ref.f(q, qd)
    np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-7 * max(1.0, np.abs(f_ref).max()))


@settings(max_examples=25, deadline=None)
@given(q=robot_q, w=st.floats(0.0, 1.0))
def test_constraints_outputs_and_jacobians_match_reference(robot, robot_ref, q, w):
    np.testing.assert_allclose(arr(robot.c(q)), robot_ref.c(q), atol=1e-14)
    np.testing.assert_allclose(np.array(robot.C(q)), robot_ref.C(q), atol=1e-13)
    np.testing.assert_allclose(arr(robot.r(q, w)), robot_ref.r(q, w), atol=1e-14)
    np.testing.assert_allclose(np.array(robot.H(q, w)), robot_ref.H(q, w), atol=1e-13)
    np.testing.assert_array_equal(np.array(robot.B(q)), robot_ref.B)
    enc, kap = robot.sensors(q)
    np.testing.assert_array_equal(arr(enc), q[[1, 2]])
    np.testing.assert_allclose(arr(kap), np.array(robot.constants["kappa_coeff"]) * q[0],
                               rtol=1e-14)


def _consistent_state(robot_ref, r, qe, rng):
    """A pose with deflection qe on c(q) = 0 (sliders from the rigid IK, angles by Newton on
    the reference constraints) and a random velocity in the null space of C."""
    q = robot_ref.rest_pose(r)
    q[0] = qe
    for _ in range(30):
        g = robot_ref.c(q)
        q[[3, 4]] -= np.linalg.solve(robot_ref.C(q)[:, [3, 4]], g)
    assert np.abs(robot_ref.c(q)).max() < 1e-14
    N = scipy.linalg.null_space(robot_ref.C(q))
    return q, N @ rng.normal(size=N.shape[1]) * 0.3


@pytest.mark.parametrize("zeta", [0.0, None])
def test_energy_balance_along_free_motion(robot_ref, references, zeta):
    """Free motion (u = 0) of the constrained system, integrated with a tight tolerance:
    T + V + dissipated energy stays constant. Uses the model's M, f, C, energy; the
    constraint accelerations by C q'' = -(C q')' q' - Baumgarte terms; damping constant de
    from the reference."""
    params = references.raw(ROBOT)
    model = load_model(ROBOT, None if zeta is None else {"zeta": zeta})
    ref = references.Robot({**params, **({} if zeta is None else {"zeta": zeta})})
    q_s, qd_s = ca.SX.sym("q", 5), ca.SX.sym("qd", 5)
    C = model.C(q_s)
    fun = ca.Function("free", [q_s, qd_s], [model.M(q_s), model.f(q_s, qd_s), C,
                                            model.c(q_s), ca.jtimes(C @ qd_s, q_s, qd_s)])
    alpha = 20.0

    def rhs(_t, x):
        q, qd = x[:5], x[5:10]
        M, f, Cq, c, cdd = (np.array(v) for v in fun(q, qd))
        K = np.block([[M, -Cq.T], [Cq, np.zeros((2, 2))]])
        b = np.concatenate([f.ravel(), (-cdd - 2 * alpha * Cq @ qd[:, None]
                                        - alpha**2 * c).ravel()])
        qdd = np.linalg.solve(K, b)[:5]
        return np.concatenate([qd, qdd, [ref.de * qd[0] ** 2]])

    rng = np.random.default_rng(7)
    q0, qd0 = _consistent_state(ref, np.array([0.05, -0.5]), 0.01, rng)
    sol = solve_ivp(rhs, (0, 0.25), np.concatenate([q0, qd0, [0.0]]), method="DOP853",
                    rtol=1e-11, atol=1e-13, t_eval=np.linspace(0, 0.25, 26))
    assert sol.success
    E = np.array([float(sum(model.energy(x[:5], x[5:10]))) + x[10] for x in sol.y.T])
    assert E[0] > 0.01
    assert np.abs(E - E[0]).max() < 1e-9 * E[0]
    if zeta is None:
        assert sol.y[10, -1] > 1e-6  # the bending mode was excited and dissipated energy
    c_end = arr(model.c(sol.y[:5, -1]))
    assert np.abs(c_end).max() < 1e-9


# --------------------------------------------------------------------------------------
# parameters: validation and overrides
# --------------------------------------------------------------------------------------

def _error(name, overrides) -> FlexinvError:
    with pytest.raises(FlexinvError) as exc:
        load_model(name, overrides)
    return exc.value


def test_builtin_model_names():
    assert builtin_model_names() == sorted([ROBOT, CART])


def test_unknown_parameter_is_named():
    e = _error(ROBOT, {"EJ": 12.0})
    assert e.code == "invalid_task"
    assert e.path == "/model/parameters/EJ"
    assert "EJ" in e.message


@pytest.mark.parametrize("name, key, value", [
    (ROBOT, "m_s1", 0.0), (ROBOT, "m_s2", -1.0), (ROBOT, "l1", 0.0), (ROBOT, "l2", -0.7),
    (ROBOT, "lL", 0.0), (ROBOT, "EI", 0.0), (ROBOT, "EI", -12.0), (ROBOT, "rhoA2", 0.0),
    (ROBOT, "kF1", 0.0), (ROBOT, "m_E", -0.1), (ROBOT, "zeta", -0.01),
    (CART, "m_s", 0.0), (CART, "l", -0.5), (CART, "EI", 0.0), (CART, "m_tip", -1.0),
])
def test_non_physical_parameter_is_refused_with_its_name(name, key, value):
    e = _error(name, {key: value})
    assert e.code == "invalid_task"
    assert e.path == f"/model/parameters/{key}"
    assert key in e.message and str(value) in e.message


@pytest.mark.parametrize("factor", [1.001e3, 1 / 1.001e3, 1e300, 5e-324])
def test_override_far_from_the_model_file_is_refused(references, factor):
    """A positive parameter within a factor 1000 of the file's value is a variant of the
    rig; beyond it a refusal that names the parameter and the nominal value."""
    nominal = references.raw(ROBOT)["EI"]
    e = _error(ROBOT, {"EI": nominal * factor})
    assert (e.code, e.path) == ("invalid_task", "/model/parameters/EI")
    assert e.details["nominal"] == nominal
    load_model(ROBOT, {"EI": nominal * 999.0})  # inside the range: accepted
    load_model(ROBOT, {"EI": nominal / 999.0})


@pytest.mark.parametrize("value", [math.nan, math.inf, True, "12", None])
def test_non_numeric_parameter_is_refused(value):
    e = _error(ROBOT, {"EI": value})
    assert (e.code, e.path) == ("invalid_task", "/model/parameters/EI")


@pytest.mark.parametrize("lL", [0.7, 0.8])
def test_joint_beyond_link_end_is_refused(lL):
    e = _error(ROBOT, {"lL": lL})
    assert (e.code, e.path) == ("invalid_task", "/model/parameters/lL")
    assert "lL" in e.message and "l2" in e.message


def test_gauge_outside_link_is_refused():
    e = _error(ROBOT, {"x_gauges": [0.15, 0.75]})
    assert (e.code, e.path) == ("invalid_task", "/model/parameters/x_gauges/1")


def test_unknown_model_name():
    with pytest.raises(FlexinvError) as exc:
        load_model("flexible_serial_robot")
    assert exc.value.code == "unknown_model"
    assert "flexible_serial_robot" in exc.value.message


def test_unknown_model_name_in_a_task(example_doc):
    from flexinv.solvers.tasks import prepare

    doc = example_doc("line_rigid")
    doc["model"]["name"] = "no_such_model"
    with pytest.raises(FlexinvError) as exc:
        prepare(doc)
    assert exc.value.code in ("unknown_model", "invalid_task")
    assert "model" in exc.value.path


def test_bad_parameter_in_a_task_names_its_path(example_doc):
    from flexinv.solvers.tasks import prepare

    doc = example_doc("line_rigid")
    doc["model"]["parameters"] = {"EI": -1.0}
    with pytest.raises(FlexinvError) as exc:
        prepare(doc)
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/model/parameters/EI")


OVERRIDES = [{"EI": 24.0}, {"lL": 0.35}, {"l2": 0.8, "lL": 0.25}, {"rhoA2": 0.9, "m_E": 0.2},
             {"zeta": 0.05}, {"l1": 0.32, "m_L": 0.0}]


@pytest.mark.parametrize("overrides", OVERRIDES, ids=lambda d: ",".join(d))
def test_overrides_change_model_like_reference(references, overrides):
    model = load_model(ROBOT, overrides)
    p = {**references.raw(ROBOT), **overrides}
    ref = references.Robot(p)
    a = p["l2"] - p["lL"]
    assert model.constants["ke"] == pytest.approx(3 * p["EI"] / (a**2 * (p["lL"] + a)),
                                                  rel=1e-14)
    for key in ("gamma", "int_phi2", "m_e", "de"):
        assert model.constants[key] == pytest.approx(getattr(ref, key), rel=1e-10), key
    assert model.constants["phi_d0"] == pytest.approx(-p["lL"] / (2 * a * p["l2"]), rel=1e-12)
    q = np.array([0.004, 0.45, 0.08, 0.85, -0.8])
    np.testing.assert_allclose(np.array(model.M(q)), ref.M(q), atol=1e-12)
    qd = np.array([0.2, -0.1, 0.3, 0.4, 0.1])
    np.testing.assert_allclose(arr(model.f(q, qd)), ref.f(q, qd), atol=1e-7)
    np.testing.assert_allclose(arr(model.c(q)), ref.c(q), atol=1e-14)
    np.testing.assert_allclose(arr(model.r(q, 0.9)), ref.r(q, 0.9), atol=1e-14)


def test_override_EI_scales_stiffness_only(robot):
    stiff = load_model(ROBOT, {"EI": 24.0})
    assert stiff.constants["ke"] == pytest.approx(2 * robot.constants["ke"], rel=1e-14)
    assert stiff.constants["ke"] == pytest.approx(3 * 24.0 / (0.4**2 * 0.7), rel=1e-14)
    assert stiff.constants["m_e"] == robot.constants["m_e"]
    q = np.array(SPEC_Q0)
    np.testing.assert_array_equal(np.array(stiff.M(q)), np.array(robot.M(q)))
    q1, qd = spec_state()
    df = arr(stiff.f(q1, qd)) - arr(robot.f(q1, qd))
    # -dK qe - d(de) qe' with de = 2 zeta sqrt(ke m_e)
    dde = stiff.constants["de"] - robot.constants["de"]
    assert df[0] == pytest.approx(-robot.constants["ke"] * 0.01 - dde * 0.1, rel=1e-10)
    np.testing.assert_allclose(df[1:], 0, atol=1e-15)


def test_overrides_do_not_leak_between_models(robot):
    load_model(ROBOT, {"EI": 1.0, "m_E": 2.0})
    assert robot.constants["ke"] == pytest.approx(321.428571429, abs=5e-10)
    assert load_model(ROBOT).parameters["EI"] == 12.0


# --------------------------------------------------------------------------------------
# payload (plant-only effect; the specification's Sect. 3)
# --------------------------------------------------------------------------------------

def _locked_slider_frequency(model, q) -> float:
    """Bending eigenfrequency with s1, s2 locked: the remaining coordinates (qe, a1, a2) with
    c = 0 have one DOF; its generalized mass is n^T M n with n the null vector of C restricted
    to (qe, a1, a2), normalized to n_qe = 1 (so the stiffness is ke)."""
    free = [0, 3, 4]
    C = np.array(model.C(q))[:, free]
    n = scipy.linalg.null_space(C)[:, 0]
    n = n / n[0]
    M = np.array(model.M(q))[np.ix_(free, free)]
    return math.sqrt(model.constants["ke"] / (n @ M @ n)) / (2 * math.pi)


@pytest.mark.parametrize("s", [0.0, 0.5, 1.0])
def test_locked_slider_frequency_from_mass_matrix(robot, robot_ref, s):
    q = robot_ref.rest_pose(np.array([0.0, -0.55]) + s * np.array([0.2, 0.2]))
    assert _locked_slider_frequency(robot, q) == pytest.approx(3.496835, abs=5e-7)
    heavy = robot.with_payload(0.4)
    assert _locked_slider_frequency(heavy, q) == pytest.approx(2.764, abs=5e-4)
    # the spec's definition: sqrt(ke / (m_e + payload)) in the chord frame, and -21 %
    f_def = math.sqrt(robot_ref.ke / (robot_ref.m_e + 0.4)) / (2 * math.pi)
    assert f_def == pytest.approx(2.764, abs=5e-4)
    assert _locked_slider_frequency(heavy, q) == pytest.approx(f_def, rel=1e-12)
    assert 1 - f_def / 3.496835 == pytest.approx(0.21, abs=5e-3)


def test_payload_adds_point_mass_at_the_tip_only(robot, robot_ref):
    heavy = robot.with_payload(0.4)
    q, qd = spec_state()
    dM = np.array(heavy.M(q)) - np.array(robot.M(q))
    J = robot_ref.J_tip(q)
    np.testing.assert_allclose(dM, 0.4 * J.T @ J, atol=1e-13)
    # damping stays that of the nominal m_E (spec Sect. 1); geometry is unchanged
    assert heavy.constants["de"] == robot.constants["de"]
    assert heavy.payload == 0.4 and robot.payload == 0.0
    np.testing.assert_array_equal(arr(heavy.c(q)), arr(robot.c(q)))
    np.testing.assert_array_equal(arr(heavy.r(q, 1.0)), arr(robot.r(q, 1.0)))
    ref = type(robot_ref)(robot_ref.p, payload=0.4)
    np.testing.assert_allclose(arr(heavy.f(q, qd)), ref.f(q, qd), atol=1e-8)


def test_payload_model_reports_its_own_bending_frequency(robot):
    assert robot.with_payload(0.4).constants["f_bend_locked"] == pytest.approx(2.764, abs=5e-4)


# --------------------------------------------------------------------------------------
# the equivalent rigid model
# --------------------------------------------------------------------------------------

def test_rigid_model_structure(robot):
    rigid = robot.rigid()
    assert rigid.q_names == ["s1", "s2", "a1", "a2"]
    assert (rigid.n_q, rigid.n_c, rigid.n_u, rigid.elastic) == (4, 2, 2, [])
    assert rigid.rigid() is rigid
    np.testing.assert_array_equal(rigid.B_const, robot.B_const[1:])


@settings(max_examples=20, deadline=None)
@given(q=robot_q, qd=robot_qd, w=st.floats(0.0, 1.0))
def test_rigid_model_is_the_zero_deformation_sub_block(robot, q, qd, w):
    rigid = robot.rigid()
    qr, qdr = q[1:], qd[1:]
    qf, qdf = np.concatenate([[0.0], qr]), np.concatenate([[0.0], qdr])
    keep = np.ix_(range(1, 5), range(1, 5))
    np.testing.assert_allclose(np.array(rigid.M(qr)), np.array(robot.M(qf))[keep], atol=1e-14)
    np.testing.assert_allclose(arr(rigid.f(qr, qdr)), arr(robot.f(qf, qdf))[1:], atol=1e-12)
    np.testing.assert_allclose(arr(rigid.c(qr)), arr(robot.c(qf)), atol=1e-15)
    np.testing.assert_allclose(np.array(rigid.C(qr)), np.array(robot.C(qf))[:, 1:], atol=1e-14)
    # the rigid end-effector does not depend on w and equals the flexible one at qe = 0
    np.testing.assert_allclose(arr(rigid.r(qr, w)), arr(robot.r(qf, 1.0)), atol=1e-15)
    T_r = float(rigid.energy(qr, qdr)[0])
    assert T_r == pytest.approx(float(robot.energy(qf, qdf)[0]), rel=1e-13)


# --------------------------------------------------------------------------------------
# Sect. 6: the cart
# --------------------------------------------------------------------------------------

def test_cart_check_values_match_spec(cart):
    M = np.array(cart.M([0.01, 0.2]))
    assert cart.constants["ke"] == pytest.approx(96.0, abs=1e-12)
    assert M[0, 0] == pytest.approx(0.347142857143, abs=5e-13)
    assert M[0, 1] == M[1, 0] == pytest.approx(0.375, abs=1e-14)
    assert M[1, 1] == pytest.approx(2.0, abs=1e-14)
    assert cart.constants["m_e"] == pytest.approx(M[0, 0], rel=1e-14)
    assert cart.constants["de"] == pytest.approx(0.115456856506, abs=5e-13)
    assert cart.n_c == 0 and cart.n_u == 1 and cart.q_names == ["qe", "s"]


@settings(max_examples=20, deadline=None)
@given(qe=st.floats(-0.1, 0.1), s=st.floats(-1, 1), qde=st.floats(-3, 3),
       sd=st.floats(-3, 3), w=st.floats(0, 1))
def test_cart_is_linear_with_constant_mass(cart, cart_ref, qe, s, qde, sd, w):
    q, qd = np.array([qe, s]), np.array([qde, sd])
    np.testing.assert_allclose(np.array(cart.M(q)), cart_ref.M, atol=1e-14)
    np.testing.assert_allclose(arr(cart.f(q, qd)), [-cart_ref.ke * qe - cart_ref.de * qde, 0],
                               atol=1e-13)
    assert arr(cart.r(q, w))[0] == pytest.approx(s + w * qe, abs=1e-15)
    np.testing.assert_allclose(np.array(cart.H(q, w)), [[w, 1.0]], atol=1e-15)
    np.testing.assert_array_equal(np.array(cart.B(q)), [[0.0], [cart_ref.kF]])
    T = float(cart.energy(q, qd)[0])
    assert T == pytest.approx(0.5 * qd @ cart_ref.M @ qd, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("overrides", [{"l": 0.6, "EI": 5.0}, {"m_tip": 0.0, "rhoA": 1.0},
                                       {"zeta": 0.1}])
def test_cart_overrides_like_reference(references, overrides):
    model = load_model(CART, overrides)
    ref = references.Cart({**references.raw(CART), **overrides})
    np.testing.assert_allclose(np.array(model.M([0, 0])), ref.M, atol=1e-14)
    assert model.constants["ke"] == pytest.approx(ref.ke, rel=1e-14)
    assert model.constants["de"] == pytest.approx(ref.de, rel=1e-12)


def test_cart_payload_and_rigid(cart, cart_ref):
    heavy = cart.with_payload(0.2)
    np.testing.assert_allclose(np.array(heavy.M([0, 0])) - cart_ref.M, 0.2 * np.ones((2, 2)),
                               atol=1e-14)
    rigid = cart.rigid()
    assert rigid.q_names == ["s"]
    assert float(rigid.M([0.3])) == pytest.approx(cart_ref.M_ss, rel=1e-14)
    assert arr(rigid.r([0.3], 0.5))[0] == pytest.approx(0.3)


def test_describe_lists_constants(robot):
    d = robot.describe()
    assert d["name"] == ROBOT and d["n_constraints"] == 2
    assert d["coordinates"] == ["qe", "s1", "s2", "a1", "a2"]
    assert d["constants"]["ke"] == pytest.approx(321.428571429, abs=5e-10)

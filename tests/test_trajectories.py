"""Tests of flexinv.solvers.trajectories against independent answers.

Reference values come from the analytic polynomials (written out here, not taken from the
module), from central finite differences of evaluate(), and from geometry.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.trajectories import (
    TRAJECTORY_KINDS,
    ArcTrajectory,
    CircleTrajectory,
    DesiredTrajectory,
    LineTrajectory,
    RestTrajectory,
    SampledTrajectory,
    SequenceTrajectory,
    WaypointTrajectory,
    samples_from_csv,
    trajectory_from_document,
)

LINE = {"kind": "line", "start": [0.0, -0.55], "end": [0.2, -0.35], "t_start": 1.0,
        "duration": 0.5, "profile": "poly7"}


def poly7_derivs(tau):
    """sigma and its first four tau-derivatives, written out by hand."""
    return np.array([
        35 * tau**4 - 84 * tau**5 + 70 * tau**6 - 20 * tau**7,
        140 * tau**3 - 420 * tau**4 + 420 * tau**5 - 140 * tau**6,
        420 * tau**2 - 1680 * tau**3 + 2100 * tau**4 - 840 * tau**5,
        840 * tau - 5040 * tau**2 + 8400 * tau**3 - 4200 * tau**4,
        840 - 10080 * tau + 25200 * tau**2 - 16800 * tau**3,
    ])


def fd_check(traj: DesiredTrajectory, t: np.ndarray, order: int, h: float = 1e-5) -> float:
    """Max relative mismatch between derivative k and the central difference of k - 1."""
    d = traj.evaluate(t, order)
    dp = traj.evaluate(t + h, order)
    dm = traj.evaluate(t - h, order)
    worst = 0.0
    for k in range(1, order + 1):
        fd = (dp[k - 1] - dm[k - 1]) / (2 * h)
        scale = max(1.0, np.abs(d[k]).max())
        worst = max(worst, np.abs(fd - d[k]).max() / scale)
    return worst


def cross2(a, b):
    """z-component of the planar cross product, row-wise."""
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def err(doc, n_out=2) -> FlexinvError:
    with pytest.raises(FlexinvError) as exc:
        trajectory_from_document(doc, n_out)
    assert exc.value.code == "invalid_task"
    return exc.value


# --------------------------------------------------------------------------- line


def test_reference_line_matches_analytic_poly7():
    traj = trajectory_from_document(LINE, 2)
    t = np.linspace(0.0, 2.0, 2001)
    d = traj.evaluate(t, 4)
    assert d.shape == (5, 2001, 2)
    tau = np.clip((t - 1.0) / 0.5, 0.0, 1.0)
    inside = (t >= 1.0) & (t <= 1.5)
    ref = poly7_derivs(tau)
    delta = np.array([0.2, 0.2])
    for k in range(5):
        expect = ref[k][:, None] * delta / 0.5**k
        if k > 0:
            expect[~inside] = 0.0
        if k == 0:
            expect = expect + np.array([0.0, -0.55])
        np.testing.assert_allclose(d[k], expect, atol=1e-9 * 10**k)
    assert traj.t_motion == (1.0, 1.5)
    np.testing.assert_array_equal(traj.start_pose, [0.0, -0.55])
    np.testing.assert_array_equal(traj.end_pose, [0.2, -0.35])
    # path length 0.2 sqrt(2), traversed monotonically along the direction (1, 1)/sqrt(2)
    r = d[0]
    assert np.isclose(np.linalg.norm(r[-1] - r[0]), 0.2 * math.sqrt(2), rtol=1e-12)
    along = (r - r[0]) @ np.array([1.0, 1.0]) / math.sqrt(2)
    assert np.all(np.diff(along) >= -1e-15)
    np.testing.assert_allclose(np.abs(cross2(r - r[0], [1.0, 1.0])), 0.0, atol=1e-15)


def test_poly7_boundary_derivatives_vanish_up_to_jerk():
    traj = trajectory_from_document(LINE, 2)
    d = traj.evaluate([1.0, 1.5], 3)
    np.testing.assert_allclose(d[1:], 0.0, atol=1e-9)
    # and the profile's midpoint is half way, with the peak speed 35/16 * L / T
    mid = traj.evaluate(1.25, 1)
    np.testing.assert_allclose(mid[0, 0], [0.1, -0.45], atol=1e-15)
    np.testing.assert_allclose(mid[1, 0], 35 / 16 * 0.2 / 0.5, rtol=1e-12)


def test_quintic_profile_and_finite_differences():
    doc = dict(LINE, profile="quintic")
    traj = trajectory_from_document(doc, 2)
    tau = np.linspace(0.0, 1.0, 101)
    d = traj.evaluate(1.0 + 0.5 * tau, 2)
    sigma = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    np.testing.assert_allclose(d[0, :, 0], 0.2 * sigma, atol=1e-15)
    np.testing.assert_allclose(d[1, :, 0], 0.2 * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / 0.5,
                               atol=1e-12)
    np.testing.assert_allclose(traj.evaluate([1.0, 1.5], 2)[1:], 0.0, atol=1e-12)
    t = np.linspace(1.01, 1.49, 50)
    assert fd_check(traj, t, 4) < 1e-5


def test_line_finite_differences_up_to_order_4():
    traj = trajectory_from_document(LINE, 2)
    t = np.linspace(0.9, 1.6, 71)  # crosses both ends: poly7 is C3 there
    # the snap jumps at the ends, so the difference of r'' there is off by O(h) snap
    assert fd_check(traj, t, 3, h=1e-6) < 1e-5
    assert fd_check(traj, np.linspace(1.01, 1.49, 40), 4) < 1e-5


def test_evaluate_scalar_and_rest_outside():
    traj = trajectory_from_document(LINE, 2)
    d = traj.evaluate(-5.0, 2)
    assert d.shape == (3, 1, 2)
    np.testing.assert_array_equal(d[0, 0], [0.0, -0.55])
    np.testing.assert_array_equal(d[1:], 0.0)
    d = traj.evaluate(np.array([7.0, 1e6]), 0)
    assert d.shape == (1, 2, 2)
    np.testing.assert_allclose(d[0], [[0.2, -0.35]] * 2, atol=1e-16)
    with pytest.raises(ValueError, match="order"):
        traj.evaluate(1.0, 5)
    with pytest.raises(ValueError, match="finite"):
        traj.evaluate([1.0, np.nan])


def test_one_output_line_and_roundtrip():
    doc = {"kind": "line", "start": [0.0], "end": [0.1], "t_start": 0.2, "duration": 1.0}
    traj = trajectory_from_document(doc, 1)
    assert traj.n_out == 1
    norm = traj.to_document()
    assert norm == {"kind": "line", "start": [0.0], "end": [0.1], "t_start": 0.2,
                    "duration": 1.0, "profile": "poly7"}
    again = trajectory_from_document(norm, 1)
    t = np.linspace(0, 2, 11)
    np.testing.assert_array_equal(again.evaluate(t, 3), traj.evaluate(t, 3))


@settings(max_examples=40, deadline=None)
@given(
    start=st.lists(st.floats(-1, 1), min_size=2, max_size=2),
    end=st.lists(st.floats(-1, 1), min_size=2, max_size=2),
    t_start=st.floats(-2, 2),
    duration=st.floats(0.05, 5.0),
    profile=st.sampled_from(["poly7", "quintic"]),
    frac=st.lists(st.floats(0.02, 0.98), min_size=1, max_size=8),
)
def test_property_line_consistent(start, end, t_start, duration, profile, frac):
    doc = {"kind": "line", "start": start, "end": end, "t_start": t_start,
           "duration": duration, "profile": profile}
    traj = trajectory_from_document(doc, 2)
    t = t_start + duration * np.array(frac)
    assert fd_check(traj, t, 2, h=1e-6 * duration) < 1e-4
    d = traj.evaluate([t_start - 1.0, t_start + duration + 1.0], 2)
    np.testing.assert_allclose(d[0], [start, end], atol=1e-12)
    assert np.all(d[1:] == 0.0)


# --------------------------------------------------------------------------- arc, circle

ARC = {"kind": "arc", "center": [0.1, -0.45], "radius": 0.05, "angle_start": 0.3,
       "angle_end": 2.0, "t_start": 0.5, "duration": 0.8, "profile": "poly7"}


def test_arc_radius_and_tangential_speed():
    traj = trajectory_from_document(ARC, 2)
    t = np.linspace(0.0, 2.0, 801)
    d = traj.evaluate(t, 4)
    rel = d[0] - np.array(ARC["center"])
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), 0.05, rtol=1e-13)
    tau = np.clip((t - 0.5) / 0.8, 0, 1)
    phidot = 1.7 * poly7_derivs(tau)[1] / 0.8
    phidot[(t < 0.5) | (t > 1.3)] = 0.0
    np.testing.assert_allclose(np.linalg.norm(d[1], axis=1), 0.05 * np.abs(phidot), atol=1e-13)
    # velocity tangent, counterclockwise: cross(rel, v) = R^2 phi'
    np.testing.assert_allclose(cross2(rel, d[1]), 0.05**2 * phidot, atol=1e-13)
    np.testing.assert_allclose(traj.start_pose, [0.1 + 0.05 * math.cos(0.3),
                                                 -0.45 + 0.05 * math.sin(0.3)])
    assert fd_check(traj, np.linspace(0.45, 1.35, 60), 3) < 1e-5
    assert fd_check(traj, np.linspace(0.51, 1.29, 60), 4) < 1e-5


def test_circle_full_turn_clockwise():
    doc = {"kind": "circle", "center": [0.0, -0.45], "radius": 0.05, "angle_start": 0.0,
           "t_start": 1.0, "duration": 1.0, "turns": -1}
    traj = trajectory_from_document(doc, 2)
    np.testing.assert_allclose(traj.start_pose, traj.end_pose, atol=1e-15)
    t = np.linspace(1.0, 2.0, 401)
    d = traj.evaluate(t, 1)
    rel = d[0] - np.array([0.0, -0.45])
    assert np.all(cross2(rel, d[1])[1:-1] < 0.0)  # clockwise
    angle = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    assert np.isclose(angle[-1] - angle[0], -2 * math.pi, atol=1e-12)
    norm = traj.to_document()
    assert norm["kind"] == "circle" and norm["turns"] == -1.0 and norm["profile"] == "poly7"
    assert fd_check(trajectory_from_document(norm, 2), t[1:-1], 3) < 1e-5


# --------------------------------------------------------------------------- rest, sequence


def test_rest():
    traj = trajectory_from_document({"kind": "rest", "position": [0.1, -0.4]}, 2)
    d = traj.evaluate(np.linspace(-1, 1, 5), 4)
    np.testing.assert_array_equal(d[0], [[0.1, -0.4]] * 5)
    np.testing.assert_array_equal(d[1:], 0.0)


SEQ = {
    "kind": "sequence", "start": [0.0, -0.55], "t_start": 0.5,
    "segments": [
        {"kind": "line", "end": [0.1, -0.45], "duration": 0.4, "profile": "poly7"},
        {"kind": "rest", "duration": 0.2},
        {"kind": "arc", "center": [0.1, -0.40], "angle_end": math.pi / 2, "duration": 0.6},
        {"kind": "line", "end": [0.0, -0.35], "duration": 0.3, "profile": "quintic"},
        {"kind": "circle", "center": [0.0, -0.40], "duration": 0.5},
    ],
}


def test_sequence_joints_positions_and_c2():
    traj = trajectory_from_document(SEQ, 2)
    joints = [0.5, 0.9, 1.1, 1.7, 2.0, 2.5]
    assert traj.t_motion == (0.5, 2.5)
    d = traj.evaluate(joints, 2)
    expect = [[0.0, -0.55], [0.1, -0.45], [0.1, -0.45], [0.1, -0.35], [0.0, -0.35],
              [0.0, -0.35]]
    np.testing.assert_allclose(d[0], expect, atol=1e-14)
    np.testing.assert_allclose(d[1:], 0.0, atol=1e-12)
    # C2 across the joints: the one-sided values agree and the derivatives match differences
    eps = 1e-9  # the quintic segment's jerk jumps: r'' changes by ~ 222 m/s^3 * eps
    left = traj.evaluate(np.array(joints) - eps, 2)
    right = traj.evaluate(np.array(joints) + eps, 2)
    np.testing.assert_allclose(left, right, atol=1e-6)
    t = np.sort(np.r_[np.linspace(0.4, 2.6, 300), joints])
    assert fd_check(traj, t, 2, h=1e-7) < 1e-5  # O(h) error where the quintic jerk jumps
    # the arc keeps its radius about its centre
    ta = np.linspace(1.1, 1.7, 50)
    rel = traj.evaluate(ta, 0)[0] - np.array([0.1, -0.40])
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), 0.05, rtol=1e-12)
    np.testing.assert_allclose(traj.end_pose, [0.0, -0.35], atol=1e-15)
    again = trajectory_from_document(traj.to_document(), 2)
    np.testing.assert_array_equal(again.evaluate(t, 2), traj.evaluate(t, 2))


def test_sequence_arc_inconsistent_radius_and_center():
    doc = {"kind": "sequence", "start": [0.0, 0.0], "t_start": 0.0, "segments": [
        {"kind": "arc", "center": [0.1, 0.0], "radius": 0.2, "angle_end": 1.0,
         "duration": 1.0}]}
    e = err(doc)
    assert e.path == "/trajectory/segments/0/radius" and "0.2" in e.message
    doc["segments"][0] = {"kind": "arc", "center": [0.0, 0.0], "angle_end": 1.0,
                          "duration": 1.0}
    e = err(doc)
    assert e.path == "/trajectory/segments/0/center" and "coincides" in e.message
    doc["segments"][0] = {"kind": "arc", "center": [0.1, 0.0], "angle_start": 0.0,
                          "angle_end": 1.0, "duration": 1.0}
    e = err(doc)
    assert e.path == "/trajectory/segments/0/angle_start" and "inconsistent" in e.message
    doc["segments"][0] = {"kind": "spiral", "duration": 1.0}
    e = err(doc)
    assert e.path == "/trajectory/segments/0/kind" and "spiral" in e.message
    doc["segments"][0] = {"kind": "rest", "duration": -1.0}
    e = err(doc)
    assert e.path == "/trajectory/segments/0/duration" and "-1.0" in e.message
    doc["segments"] = []
    assert err(doc).path == "/trajectory/segments"


# --------------------------------------------------------------------------- samples


def _line_samples(n_out=2, dt=1e-3):
    t = np.arange(0.0, 2.0 + dt / 2, dt)
    ref = trajectory_from_document(LINE if n_out == 2 else
                                   {"kind": "line", "start": [0.0], "end": [0.1],
                                    "t_start": 1.0, "duration": 0.5}, n_out)
    return t, ref


def test_samples_reproduce_smooth_function_and_rest_outside():
    t, ref = _line_samples()
    r = ref.evaluate(t, 0)[0]
    traj = trajectory_from_document({"kind": "samples", "t": t.tolist(), "r": r.tolist()}, 2)
    tt = np.linspace(0.0, 2.0, 3333)  # between the samples
    d, e = traj.evaluate(tt, 2), ref.evaluate(tt, 2)
    np.testing.assert_allclose(d[0], e[0], atol=1e-10)
    np.testing.assert_allclose(d[1], e[1], atol=1e-6)
    np.testing.assert_allclose(d[2], e[2], atol=1e-3 * np.abs(e[2]).max())
    out = traj.evaluate([-1.0, 0.0, 2.0, 3.0], 2)
    np.testing.assert_allclose(out[0], [r[0], r[0], r[-1], r[-1]], atol=1e-15)
    np.testing.assert_allclose(out[1:], 0.0, atol=1e-7)  # rounding at 1 ms knot spacing
    assert traj.t_motion == (0.0, t[-1])
    assert fd_check(traj, np.linspace(0.9, 1.6, 50), 2) < 1e-5


def test_samples_clamped_ends_for_nonrest_data():
    # coarse, non-rest data: the spline still starts and ends at rest, C2 at the ends
    t = np.linspace(0.0, 1.0, 8)
    r = np.sin(t)[:, None]
    traj = trajectory_from_document({"kind": "samples", "t": t.tolist(), "r": r.tolist()}, 1)
    np.testing.assert_allclose(traj.evaluate(t, 0)[0], r, atol=1e-13)
    ends = traj.evaluate([0.0, 1.0], 2)
    np.testing.assert_allclose(ends[1:], 0.0, atol=1e-9)
    assert fd_check(traj, np.array([-1e-4, 1e-4, 1 - 1e-4, 1 + 1e-4]), 2, h=1e-6) < 1e-3


def test_samples_validation():
    t = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    r = [[0.0, 0.0]] * 6
    e = err({"kind": "samples", "t": [0.0, 0.1, 0.2, 0.2, 0.4, 0.5], "r": r})
    assert e.path == "/trajectory/t/3" and "t[3] = 0.2" in e.message
    e = err({"kind": "samples", "t": t[:4], "r": r[:4]})
    assert e.path == "/trajectory/t" and "at least 6" in e.message
    bad = [row[:] for row in r]
    bad[2] = [0.0, float("nan")]
    e = err({"kind": "samples", "t": t, "r": bad})
    assert e.path == "/trajectory/r/2/1" and "nan" in e.message
    e = err({"kind": "samples", "t": t, "r": [[0.0]] * 6})
    assert e.path == "/trajectory/r/0" and "2 entries" in e.message
    e = err({"kind": "samples", "t": t, "r": r[:5]})
    assert e.path == "/trajectory/r" and "6 rows" in e.message
    e = err({"kind": "samples", "t": [0.0, float("inf"), 1, 2, 3, 4], "r": r})
    assert e.path == "/trajectory/t/1" and "inf" in e.message


def test_csv_roundtrip_text_and_file(tmp_path):
    t, ref = _line_samples(dt=1e-2)
    r = ref.evaluate(t, 0)[0]
    rows = (f"{float(a)!r},{float(b)!r},{float(c)!r}\n" for a, (b, c) in zip(t, r, strict=True))
    text = "t,x,y\n" + "".join(rows)
    doc = samples_from_csv(text, 2)
    assert doc["kind"] == "samples"
    np.testing.assert_array_equal(doc["t"], t)
    np.testing.assert_array_equal(doc["r"], r)
    f = tmp_path / "traj.csv"
    f.write_text("# recorded\n" + text + "\n")
    assert samples_from_csv(f, 2) == doc
    assert samples_from_csv(str(f), 2) == doc
    traj = trajectory_from_document(doc, 2)
    np.testing.assert_allclose(traj.evaluate(t, 0)[0], r, atol=1e-14)
    one = samples_from_csv("t,x\n" + "".join(f"{k},{k * k}\n" for k in range(6)), 1)
    assert one["r"] == [[float(k * k)] for k in range(6)]


@pytest.mark.parametrize("text, line, words", [
    ("t,x\n0,0\n", 1, "header"),
    ("t,x,y\n0,0,0\n1,0\n", 3, "expected 3 values"),
    ("t,x,y\n0,0,0\n1,abc,0\n", 3, "'abc' is not a number"),
    ("t,x,y\n0,0,0\n1,0,nan\n", 3, "not finite"),
    ("t,x,y\n0,0,0\n\n1,0,0\n0.5,0,0\n", 5, "not greater"),
])
def test_csv_errors_name_the_line(text, line, words):
    with pytest.raises(FlexinvError) as exc:
        samples_from_csv(text, 2)
    assert exc.value.code == "invalid_task"
    assert f"line {line}" in exc.value.message and words in exc.value.message
    assert exc.value.details["line"] == line


def test_csv_too_few_rows_and_missing_file(tmp_path):
    with pytest.raises(FlexinvError, match="at least 6 data lines"):
        samples_from_csv("t,x\n0,0\n1,1\n", 1)
    with pytest.raises(FlexinvError, match="does not exist"):
        samples_from_csv(str(tmp_path / "nope.csv"), 1)


# --------------------------------------------------------------------------- waypoints

WP = {"kind": "waypoints", "times": [0.0, 0.5, 1.0, 2.0],
      "positions": [[0.0, 0.0], [0.1, 0.05], [0.2, -0.05], [0.1, 0.0]]}


def test_waypoints_pass_through_and_rest():
    traj = trajectory_from_document(WP, 2)
    d = traj.evaluate(WP["times"], 2)
    np.testing.assert_allclose(d[0], WP["positions"], atol=1e-6)
    np.testing.assert_allclose(d[1:, [0, -1]], 0.0, atol=1e-9)
    out = traj.evaluate([-1.0, 3.0], 2)
    np.testing.assert_allclose(out[0], [WP["positions"][0], WP["positions"][-1]], atol=1e-15)
    assert np.all(out[1:] == 0.0)
    assert traj.t_motion == (0.0, 2.0)
    t = np.linspace(-0.05, 2.05, 400)
    assert fd_check(traj, t, 2) < 1e-4
    # the minimum-jerk curve through 2 waypoints is the quintic profile, independently known
    two = trajectory_from_document({"kind": "waypoints", "times": [0.0, 1.0],
                                    "positions": [[0.0], [1.0]]}, 1)
    tau = np.linspace(0, 1, 201)
    np.testing.assert_allclose(two.evaluate(tau, 0)[0, :, 0], 10 * tau**3 - 15 * tau**4
                               + 6 * tau**5, atol=2e-2)


def test_waypoints_respect_bounds():
    free = trajectory_from_document(WP, 2)
    t = np.linspace(0.0, 2.0, 20001)
    v_free = np.abs(free.evaluate(t, 1)[1]).max(axis=0)
    v_max = 0.8 * v_free[0]
    doc = dict(WP, v_max=[v_max, 1.0], a_max=3.0)
    traj = trajectory_from_document(doc, 2)
    d = traj.evaluate(t, 2)
    assert np.abs(d[1, :, 0]).max() <= v_max * (1 + 1e-3)
    assert np.abs(d[1, :, 0]).max() >= v_max * 0.99  # the bound binds
    assert np.abs(d[2]).max() <= 3.0 * (1 + 1e-2)
    np.testing.assert_allclose(traj.evaluate(WP["times"], 0)[0], WP["positions"], atol=1e-6)
    assert traj.to_document()["v_max"] == [v_max, 1.0]
    assert traj.to_document()["a_max"] == 3.0


def test_waypoints_infeasible_bounds():
    # passes the cheap mean-speed check but cannot be done from rest to rest
    doc = {"kind": "waypoints", "times": [0.0, 1.0], "positions": [[0.0], [1.0]],
           "v_max": 1.2, "a_max": 5.0}
    with pytest.raises(FlexinvError) as exc:
        trajectory_from_document(doc, 1)
    assert exc.value.code == "invalid_task" and exc.value.path == "/trajectory/v_max"
    assert "v_max = 1.2" in exc.value.message and "a_max = 5.0" in exc.value.message
    e = err(dict(doc, v_max=0.5, a_max=100.0), 1)
    assert e.path == "/trajectory/v_max" and "0.5" in e.message
    e = err({"kind": "waypoints", "times": [0.0, 1.0], "positions": [[0.0], [1.0]],
             "a_max": 3.0}, 1)
    assert e.path == "/trajectory/a_max" and "3.0" in e.message


def test_waypoints_validation():
    e = err(dict(WP, v_max=-1.0))
    assert e.path == "/trajectory/v_max" and "-1.0" in e.message
    e = err(dict(WP, a_max=[1.0, 0.0]))
    assert e.path == "/trajectory/a_max/1"
    e = err(dict(WP, times=[0.0, 0.5, 0.4, 2.0]))
    assert e.path == "/trajectory/times/2"
    e = err(dict(WP, positions=WP["positions"][:3]))
    assert e.path == "/trajectory/positions"


# --------------------------------------------------------------------------- validation


def test_kinds_table():
    assert set(TRAJECTORY_KINDS) == {"line", "arc", "circle", "rest", "sequence", "samples",
                                     "waypoints"}
    assert all(issubclass(c, DesiredTrajectory) for c in TRAJECTORY_KINDS.values())


@pytest.mark.parametrize("change, path, words", [
    ({"kind": "spline"}, "/trajectory/kind", "known: arc, circle, line"),
    ({"speed": 1.0}, "/trajectory/speed", "unknown key 'speed'"),
    ({"end": [0.2]}, "/trajectory/end", "2 entries"),
    ({"end": [0.2, float("nan")]}, "/trajectory/end/1", "end[1] must be finite"),
    ({"start": [float("inf"), 0.0]}, "/trajectory/start/0", "inf"),
    ({"duration": 0.0}, "/trajectory/duration", "duration must be positive, got 0.0"),
    ({"duration": -0.5}, "/trajectory/duration", "-0.5"),
    ({"duration": "1"}, "/trajectory/duration", "must be a number"),
    ({"t_start": True}, "/trajectory/t_start", "must be a number"),
    ({"profile": "cubic"}, "/trajectory/profile", "'cubic'"),
])
def test_line_validation(change, path, words):
    e = err(dict(LINE, **change))
    assert e.path == path
    assert words in e.message


def test_missing_key_and_arc_validation():
    doc = dict(LINE)
    del doc["end"]
    assert err(doc).path == "/trajectory/end"
    e = err(dict(ARC, radius=0.0))
    assert e.path == "/trajectory/radius" and "radius must be positive, got 0.0" in e.message
    e = err(dict(ARC, radius=-0.1))
    assert "-0.1" in e.message
    e = err(ARC, n_out=1)
    assert e.path == "/trajectory/kind" and "2 outputs" in e.message
    e = err({"kind": "circle", "center": [0, 0], "radius": 0.1, "angle_start": 0,
             "duration": 1, "turns": 0})
    assert e.path == "/trajectory/turns"
    e = err({"kind": "rest", "position": [0.0]})
    assert e.path == "/trajectory/position"
    with pytest.raises(FlexinvError) as exc:
        trajectory_from_document(dict(LINE, end=[1, 2, 3]), 2, path="/tasks/4/trajectory")
    assert exc.value.path == "/tasks/4/trajectory/end"


@pytest.mark.parametrize("doc, field", [
    ({"kind": "samples", "t": [0, .1, .2, .3, .4, .5, .6],
      "r": [[0], [1e300], [0], [1.7e308], [0], [0], [0]]}, "/trajectory/r"),
    ({"kind": "waypoints", "times": [0, 0.3, 0.6], "positions": [[0], [1.7e308], [0]]},
     "/trajectory/positions"),
])
def test_finite_values_that_overflow_the_spline_are_refused(doc, field):
    """Finite but absurd positions overflow inside the spline (or the QP): a refusal that
    names the field, not a numerical exception from scipy."""
    with pytest.raises(FlexinvError) as exc:
        trajectory_from_document(doc, 1)
    assert (exc.value.code, exc.value.path) == ("invalid_task", field)


# ------------------------------------------------------------------ constructors check

@pytest.mark.parametrize(("build", "path", "words"), [
    (lambda: LineTrajectory([0.0, 0.0], [1.0], 0.0, 0.5), "/trajectory/end", "2 entries"),
    (lambda: LineTrajectory([0.0], [1.0], 0.0, -0.5), "/trajectory/duration", "-0.5"),
    (lambda: LineTrajectory([0.0], [1.0], math.nan, 0.5), "/trajectory/t_start", "finite"),
    (lambda: LineTrajectory([0.0], [1.0], 0.0, 0.5, "cubic"), "/trajectory/profile", "cubic"),
    (lambda: ArcTrajectory([0.0, 0.0], 0.0, 0.0, 1.0, 0.0, 1.0), "/trajectory/radius",
     "positive"),
    (lambda: CircleTrajectory([0.0, 0.0], 0.1, 0.0, 0.0, 1.0, turns=0.0),
     "/trajectory/turns", "nonzero"),
    (lambda: RestTrajectory("here"), "/trajectory/position", "here"),
    (lambda: SampledTrajectory([0.0, 0.1, 0.2, 0.2, 0.4, 0.5], np.zeros((6, 1))),
     "/trajectory/t/3", "increasing"),
    (lambda: WaypointTrajectory([0.0, 1.0], [[0.0], [0.1]], v_max=-1.0),
     "/trajectory/v_max", "-1.0"),
    (lambda: SequenceTrajectory([0.0], []), "/trajectory/segments", "at least one"),
])
def test_constructors_check_their_arguments(build, path, words):
    with pytest.raises(FlexinvError) as exc:
        build()
    assert isinstance(exc.value, ValueError)
    assert (exc.value.code, exc.value.path) == ("invalid_task", path)
    assert words in exc.value.message


def test_from_document_and_the_constructor_build_the_same_trajectory():
    t = np.linspace(0.5, 2.0, 301)
    doc = {"kind": "waypoints", "times": [1.0, 1.4, 2.0], "positions": [[0.0], [0.05], [0.1]],
           "v_max": 0.3}
    a = trajectory_from_document(doc, 1).evaluate(t, order=3)
    b = WaypointTrajectory(doc["times"], doc["positions"], v_max=0.3).evaluate(t, order=3)
    np.testing.assert_array_equal(a, b)
    assert WaypointTrajectory(doc["times"], doc["positions"], v_max=0.3).to_document() == doc

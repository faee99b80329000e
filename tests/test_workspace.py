"""Workspace errors in the user's terms, and the reachable region of a model: which point of
the trajectory leaves which region (unreachable, singularity margin, stroke, gap, angle
window) and what is reachable; ``flexinv models workspace NAME --plot``."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.tasks import solve_task
from flexinv.solvers.workspace import REGIONS, RestPoses, workspace_map

CLI = [sys.executable, "-m", "flexinv.client.cli"]
L2 = 0.7  # link 2 of the reference rig [m]; lL = l1 = 0.3 m, so a2 = -a1 at rest


def _refusal(example_doc, start):
    doc = example_doc("line_exact")
    doc["trajectory"]["start"] = start
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    return exc.value


@pytest.mark.parametrize("start, code, region, words", [
    ([0.0, 0.0], "not_hyperbolic", "singular margin", "singular pose"),
    ([0.0, 0.1], "near_singularity", "angle window", "a1 = -0.1433 rad, outside the window"),
    ([0.0, -1.5], "outside_workspace", "unreachable", "beyond the reach"),
])
def test_a_start_outside_the_workspace_names_the_point_the_region_and_the_reach(
        example_doc, start, code, region, words):
    exc = _refusal(example_doc, start)
    assert exc.code == code  # the solver's stable code stays
    assert exc.path == "/trajectory/start"
    assert exc.details["workspace"]["region"] == region
    assert exc.message.startswith(f"the trajectory's start r = ({start[0]:g}, {start[1]:g}) "
                                  f"m at t = 1 s is outside the workspace ({region})")
    assert words in exc.message
    # at x = 0 the reachable y: a1 in [0.15, 1.35] rad, so y = -l2 sin(a1) from -l2 sin 1.35
    # to -l2 sin 0.15 (the scan's grid is 8.75 mm)
    low, high = -L2 * math.sin(1.35), -L2 * math.sin(0.15)
    text = exc.message.split("reachable: ")[1]
    y_range = text.split("y from ")[1].split(" at x = 0 m")[0]
    got = [float(v) for v in y_range.replace(" m", "").split(" to ")]
    assert got[0] == pytest.approx(low, abs=0.009) and got[1] == pytest.approx(high, abs=0.009)


def test_the_regions_of_single_poses_against_the_closed_form_kinematics(robot):
    poses = RestPoses(robot)
    inside = poses.status([0.1, -0.4])
    assert inside.region is None
    a1 = math.asin(0.4 / L2)
    np.testing.assert_allclose(inside.q[[3, 4]], [a1, -a1], atol=1e-9)
    np.testing.assert_allclose(inside.q[1], 0.1 + L2 * math.cos(a1), atol=1e-9)
    assert poses.status([1.5, -0.4]).region == "stroke"  # s1 = 2.07 m > 1.0 m
    assert poses.status([0.1, -0.08]).region == "angle window"  # a1 = 0.114 rad < 0.15
    assert poses.status([0.1, 0.0]).region == "singular margin"  # a1 = 0: links aligned
    assert poses.status([0.1, -0.71]).region == "unreachable"


def test_a_reachable_task_is_unchanged(solve_example):
    assert solve_example("line_exact").result.success


def test_workspace_map_agrees_with_the_closed_form_region(robot):
    wmap = workspace_map(robot, 25)
    xs, ys, code = wmap["x"], wmap["y"], wmap["code"]
    expected = np.zeros_like(code)
    for iy, y in enumerate(ys):
        for ix, x in enumerate(xs):
            if abs(y) >= L2:
                expected[iy, ix] = 1
                continue
            a1 = math.asin(-y / L2)
            s1 = x + L2 * math.cos(a1)
            s2 = s1 - 0.6 * math.cos(a1)
            if abs(a1) < 0.02:
                expected[iy, ix] = -1  # within the singular band or the window: either
            elif not (-0.2 <= s1 <= 1.0 and -0.2 <= s2 <= 1.0):
                expected[iy, ix] = 3
            elif not 0.15 <= a1 <= 1.35:
                expected[iy, ix] = 5
    sure = expected >= 0
    assert (code[sure] == expected[sure]).mean() > 0.98
    assert (code == 0).any() and REGIONS[code.max() - 1] in REGIONS


def test_models_workspace_plot_draws_the_region_and_the_limits(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "ws.png"
    proc = subprocess.run([*CLI, "models", "workspace", "flexible_parallel_robot", "--plot",
                           str(out), "--grid", "31"], capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr.decode()
    doc = json.loads(proc.stdout)
    (x0, x1), (y0, y1) = doc["reachable_box"]
    assert y0 == pytest.approx(-L2 * math.sin(1.35), abs=0.05)
    assert y1 == pytest.approx(-L2 * math.sin(0.15), abs=0.05)
    assert out.stat().st_size > 5000


def test_plot_workspace_has_the_limits_and_the_singularity_margin(robot):
    pytest.importorskip("matplotlib")
    from flexinv.client.plots import plot_workspace

    fig = plot_workspace(robot, workspace_map(robot, 21), None)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "reachable" in labels
    assert any(t.startswith("limit stroke") for t in labels)
    assert any(t.startswith("limit a1") for t in labels)
    assert any(t.startswith("singularity margin") for t in labels)
    assert ax.get_xlabel() == "x [mm]" and ax.get_ylabel() == "y [mm]"


def test_models_workspace_refuses_a_bad_plot_path_first():
    proc = subprocess.run([*CLI, "models", "workspace", "flexible_parallel_robot", "--plot",
                           "/nonexistent/dir/ws.png"], capture_output=True, timeout=120)
    assert proc.returncode == 2 and b"--plot" in proc.stderr

"""The command line's first-week rough edges: output paths checked before any work, error
messages that say what to do, the in-process size caps, horizons that cut the motion, and
the help texts. The command line runs as a subprocess, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import resources

import pytest

CLI = [sys.executable, "-m", "flexinv.client.cli"]


def example_path(name: str) -> str:
    return str(resources.files("flexinv.client.examples").joinpath(f"{name}.json"))


def run_cli(*args, stdin: bytes | None = None, timeout: float = 300):
    return subprocess.run([*CLI, *args], input=stdin, capture_output=True, timeout=timeout)


def error_lines(proc) -> list[str]:
    return [line for line in proc.stderr.decode().splitlines() if line.strip()]


# --------------------------------------------------------------------------------------
# 1. output paths are checked before any work
# --------------------------------------------------------------------------------------

BAD = "/nonexistent/dir"

#: (command line, option named): the input file does not exist either, so only a check
#: made before the input is read can name the output option
FAIL_FAST = [
    (["solve", "missing.json", "-o", f"{BAD}/x.json"], "--output"),
    (["solve", "missing.json", "--csv", f"{BAD}/a.csv"], "--csv"),
    (["solve", "missing.json", "--plot", f"{BAD}/x.png"], "--plot"),
    (["rig", "missing.json", "--report", f"{BAD}/r.json"], "--report"),
    (["plot", "missing.json", "-o", f"{BAD}/x.png"], "--output"),
    (["submit", "missing.json", "-o", f"{BAD}/x.json"], "--output"),
]


@pytest.mark.parametrize(("argv", "option"), FAIL_FAST, ids=lambda v: " ".join(v)
                         if isinstance(v, list) else v)
def test_bad_output_path_is_refused_before_any_work(argv, option):
    proc = run_cli(*argv)
    lines = error_lines(proc)
    assert proc.returncode == 2, proc.stderr.decode()
    assert len(lines) == 1 and "Traceback" not in proc.stderr.decode(), lines
    path = argv[argv.index(option if option != "--output" else "-o") + 1]
    assert option in lines[0] and path in lines[0], lines[0]
    assert "does not exist" in lines[0] and proc.stdout == b""


def test_output_path_that_is_a_directory_is_refused(tmp_path):
    proc = run_cli("solve", "missing.json", "-o", str(tmp_path))
    assert proc.returncode == 2
    assert "--output" in proc.stderr.decode() and "is a directory" in proc.stderr.decode()


def test_bad_csv_path_after_a_real_task_writes_nothing(tmp_path):
    """A task that would solve: nothing is written to stdout, no traceback, exit code 2."""
    proc = run_cli("solve", example_path("line_rigid"), "--csv", f"{BAD}/a.csv")
    assert proc.returncode == 2 and proc.stdout == b""
    assert "Traceback" not in proc.stderr.decode()


def test_output_directory_options_accept_a_new_directory(tmp_path):
    """rig --plot DIR and batch --out DIR are created with their parents: a path below a
    writable directory passes the check (the command then fails on its missing input)."""
    from flexinv.client import io

    class Args:
        plot = str(tmp_path / "a" / "b")
        report = str(tmp_path / "r.json")

    io.check_outputs(Args, files=("report",), dirs=("plot",))
    blocker = tmp_path / "file"
    blocker.write_text("x")
    Args.plot = str(blocker / "sub")
    with pytest.raises(io.OutputPathError, match="--plot .* is not a directory"):
        io.check_outputs(Args, dirs=("plot",))


# --------------------------------------------------------------------------------------
# 2. messages that say what failed and what to do
# --------------------------------------------------------------------------------------

def example_doc(name: str) -> dict:
    return json.loads(open(example_path(name), encoding="utf-8").read())


def test_solver_failure_says_what_failed_and_why(tmp_path):
    doc = example_doc("line_exact")
    doc["options"] = {"max_iter": 1}
    task = tmp_path / "task.json"
    task.write_text(json.dumps(doc))
    proc = run_cli("solve", str(task))
    assert proc.returncode == 3
    result = json.loads(proc.stdout)
    assert result["success"] is False
    # besides the one error line, stderr may hold only the progress line of a solve past
    # its first second and the first-use note of an empty compile cache
    lines = [line for line in error_lines(proc) if not line.startswith("flexinv: ")]
    assert len(lines) == 1, lines
    assert "solver_failed" in lines[0] and "exact" in lines[0]
    assert result["message"] in lines[0]  # the result's own message, why it failed


def test_solve_of_a_csv_names_the_command_for_samples(tmp_path):
    samples = tmp_path / "path.csv"
    samples.write_text("t,x,y\n0.0,0.0,-0.55\n1.0,0.01,-0.54\n")
    proc = run_cli("solve", str(samples))
    assert proc.returncode == 2
    err = proc.stderr.decode()
    assert f"flexinv submit {samples} --model NAME --method METHOD" in err
    assert "malformed JSON" not in err and "Traceback" not in err


def test_plot_of_a_task_says_to_solve_it(tmp_path):
    proc = run_cli("plot", example_path("line_exact"), "-o", str(tmp_path / "x.png"))
    assert proc.returncode == 2
    err = proc.stderr.decode()
    assert "is a task document, not a result" in err and "flexinv solve" in err
    assert "unknown field" not in err and not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("method", ["rigid", "exact", "optimal"])
def test_w_with_a_method_that_does_not_read_it_is_an_error(method):
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.tasks import solve_task

    doc = example_doc("line_exact")
    doc.update(method=method, w=0.5)
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/w")
    assert method in exc.value.message


def test_w_on_the_python_path_is_named_as_in_the_document():
    import flexinv
    from flexinv.schemas.errors import FlexinvError

    line = flexinv.Line([0.0, -0.55], [0.2, -0.35], t_start=1.0, duration=0.5)
    with pytest.raises(FlexinvError) as exc:
        flexinv.solve("flexible_parallel_robot", line, "exact", w=0.5)
    assert exc.value.path == "/w"


def test_weighted_methods_are_those_the_schema_requires_w_for():
    from flexinv.schemas import validation
    from flexinv.solvers.options import WEIGHTED_METHODS

    schema = validation.load_schema("task")
    (rule,) = [r for r in schema["allOf"] if r["then"] == {"required": ["w"]}]
    assert set(rule["if"]["properties"]["method"]["enum"]) == WEIGHTED_METHODS


IGNORED_OPTIONS = [
    # (method, w, options, the option named): read only under another option's value
    ("redefined", 0.5, {"rtol": 1e-8}, "/options/rtol"),
    ("redefined", 0.5, {"integrator": "rk4", "atol": 1e-9}, "/options/atol"),
    ("rigid", None, {"duration_tol": 1e-3}, "/options/duration_tol"),
    ("exact", None, {"backend": "scipy_bvp", "max_iter": 5}, "/options/max_iter"),
    ("optimal", None, {"solver": "sqp", "linear_solver": "spral"}, "/options/linear_solver"),
]


@pytest.mark.parametrize(("method", "w", "options", "path"), IGNORED_OPTIONS,
                         ids=[p for *_, p in IGNORED_OPTIONS])
def test_an_option_the_method_ignores_is_an_error_in_document_and_python(method, w, options,
                                                                        path):
    import flexinv
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.tasks import solve_task

    doc = example_doc("line_exact")
    doc.update(method=method, options=options)
    if w is not None:
        doc["w"] = w
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert (exc.value.code, exc.value.path) == ("invalid_task", path)
    line = flexinv.Line([0.0, -0.55], [0.2, -0.35], t_start=1.0, duration=0.5)
    with pytest.raises(FlexinvError) as again:
        flexinv.solve("flexible_parallel_robot", line, method, w=w, **options)
    assert again.value.path == path


def test_conditional_options_are_accepted_where_they_are_read():
    from flexinv.solvers.options import options_from_document

    assert options_from_document("redefined", {"integrator": "dop853", "rtol": 1e-8}).rtol == 1e-8
    assert options_from_document("rigid", {"duration": "minimal",
                                           "duration_tol": 1e-3}).duration_tol == 1e-3
    assert options_from_document("exact", {"max_iter": 5}).max_iter == 5


def test_limit_exceeded_names_the_ways_out_and_the_duration_one_works():
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.tasks import solve_task

    doc = example_doc("line_rigid")
    doc["trajectory"]["duration"] = 0.1
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert exc.value.code == "limit_exceeded"
    assert 'method "optimal"' in exc.value.message
    assert 'options.duration "minimal"' in exc.value.message
    doc["options"] = {"duration": "minimal"}
    res = solve_task(doc).result
    assert res.success
    assert all(m["margin"] >= 0 for m in res.diagnostics["limit_margins"].values())


# --------------------------------------------------------------------------------------
# 3. the service's size caps in-process
# --------------------------------------------------------------------------------------

def _size_error(doc):
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.tasks import solve_task

    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert exc.value.code == "too_large"
    return exc.value


def test_a_million_second_line_is_too_large_before_any_work():
    doc = example_doc("line_exact")
    doc["trajectory"]["duration"] = 1e6
    doc["horizon"] = "auto"
    e = _size_error(doc)
    assert e.path == "/trajectory" and e.details["limit"] == "horizon"
    assert e.details["value"] == pytest.approx(1e6 + 0.2)
    # 2e9 samples of 208 bytes (flexible_parallel_robot: 26 float64, t, q, q', q'' of 5,
    # u and the voltage of 2, lambda of 2, r and r_d of 2): hundreds of GB
    assert e.details["bytes"] == pytest.approx((1e6 + 0.2) / 5e-4 * 208, rel=1e-6)
    assert "GB" in e.message


def test_explicit_horizon_and_sample_count_caps():
    doc = example_doc("line_exact")
    doc["horizon"] = [0.0, 1e6]
    assert _size_error(doc).path == "/horizon"
    doc["horizon"], doc["sample_time"] = [0.0, 100.0], 1e-4  # 1e6 + 1 samples
    e = _size_error(doc)
    assert (e.path, e.details["limit"], e.details["value"]) == ("/sample_time", "samples",
                                                                1_000_001)


def test_caps_are_the_service_defaults_and_the_python_path_has_them():
    import flexinv
    from flexinv.schemas.errors import FlexinvError
    from flexinv.service.config import ServiceConfig
    from flexinv.solvers.sample_grid import MAX_HORIZON, MAX_SAMPLES, check_size

    assert (MAX_HORIZON, MAX_SAMPLES) == (ServiceConfig().max_horizon,
                                          ServiceConfig().max_samples)
    check_size((0.0, MAX_HORIZON), 0.1, (1.0, 1.5), 192)  # exactly at the cap: solved
    line = flexinv.Line([0.0, -0.55], [0.2, -0.35], t_start=1.0, duration=1e6)
    with pytest.raises(FlexinvError) as exc:
        flexinv.solve("flexible_parallel_robot", line, "exact")
    assert (exc.value.code, exc.value.path) == ("too_large", "/trajectory")


def test_bytes_per_sample_is_that_of_a_result():
    from flexinv.solvers.sample_grid import result_bytes_per_sample
    from flexinv.solvers.tasks import solve_task

    solved = solve_task(example_doc("line_rigid"))
    res, m = solved.result, solved.model
    per_sample = sum(a.nbytes for a in res.signals().values()) / res.n_samples
    assert result_bytes_per_sample(m.n_q, m.n_u, m.n_c, m.n_r) == per_sample


def test_cli_refuses_a_too_large_task_with_exit_2(tmp_path):
    doc = example_doc("line_exact")
    doc["trajectory"]["duration"] = 1e6
    doc["horizon"] = "auto"
    task = tmp_path / "task.json"
    task.write_text(json.dumps(doc))
    proc = run_cli("solve", str(task))
    assert proc.returncode == 2 and proc.stdout == b""
    assert "too_large" in proc.stderr.decode() and "GB" in proc.stderr.decode()


# --------------------------------------------------------------------------------------
# 4. a horizon that cuts the motion
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("horizon", [[1.2, 1.4], [0.0, 1.4], [1.2, 2.0]])
def test_exact_refuses_a_horizon_that_cuts_the_motion(horizon):
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.tasks import solve_task

    doc = example_doc("line_exact")  # motion 1.0 to 1.5 s
    doc["horizon"] = horizon
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    e = exc.value
    assert (e.code, e.path) == ("invalid_task", "/horizon")
    assert e.details["motion"] == [1.0, 1.5]
    assert "from at most 1 to at least 1.5 s" in e.message


def test_the_refusal_names_the_windows_of_the_auto_horizon(solve_example):
    from flexinv.schemas.errors import FlexinvError
    from flexinv.solvers.tasks import solve_task

    auto = solve_example("line_exact", {"horizon": "auto"}).result
    doc = example_doc("line_exact")
    doc["horizon"] = [1.2, 1.4]
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    d = exc.value.details
    assert d["preactuation_window"] == pytest.approx(auto.diagnostics["preactuation_window"])
    assert d["postactuation_window"] == pytest.approx(auto.diagnostics["postactuation_window"])
    assert d["auto"] == pytest.approx([auto.t[0], auto.t[-1]], abs=5e-4)  # one sample


def test_a_horizon_holding_the_motion_is_solved_and_rigid_may_cut_it(solve_example):
    assert solve_example("line_exact", {"horizon": [1.0, 1.5]}).result.success
    res = solve_example("line_rigid", {"horizon": [1.2, 1.4]}).result  # a causal window
    assert res.success and res.t[0] == pytest.approx(1.2)


# --------------------------------------------------------------------------------------
# 5. help texts and plurals
# --------------------------------------------------------------------------------------

def test_sim_clock_has_help():
    text = " ".join(run_cli("sim", "--help").stdout.decode().split())
    section = text[text.index("--clock {lockstep,realtime} "):]
    assert section.split(" ", 2)[2].startswith("lockstep:")


def test_submit_method_help_lists_every_method_of_the_table_without_casadi():
    from flexinv.solvers.inversion import METHODS

    text = " ".join(run_cli("submit", "--help").stdout.decode().split())
    listed = text[text.index("method of a CSV task ("):].split("(", 1)[1].split(")", 1)[0]
    assert sorted(m.strip() for m in listed.split(",")) == sorted(METHODS)
    probe = ("import sys; from flexinv.client.cli import build_parser; build_parser(); "
             "print('casadi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=60)
    assert out.stdout.decode().strip() == "False"


@pytest.mark.parametrize(("text", "expected"), [
    ("converged in 1 Newton iterations (residual 1e-12)",
     "converged in 1 Newton iteration (residual 1e-12)"),
    ("iteration limit 1 reached after 1 iterations", "iteration limit 1 reached after 1 "
                                                      "iteration"),
    ("converged in 11 Newton iterations", "converged in 11 Newton iterations"),
    ("after 2.1 iterations", "after 2.1 iterations"),
])
def test_plot_titles_count_one_iteration_in_the_singular(text, expected):
    from flexinv.solvers.result_plot import singular_counts

    assert singular_counts(text) == expected


def test_a_one_iteration_result_is_titled_in_the_singular(solve_example):
    pytest.importorskip("matplotlib")
    from flexinv.solvers.result_plot import plot_result

    res = solve_example("line_exact", {"options": {"max_iter": 1}}).result
    assert "after 1 iteration " in res.message and "1 iterations" not in res.message
    fig = plot_result(res, None)
    title = fig._suptitle.get_text()
    assert "after 1 iteration" in title and "1 iterations" not in title

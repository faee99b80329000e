"""The command line's first-week rough edges: output paths checked before any work, error
messages that say what to do, the in-process size caps, horizons that cut the motion, and
the help texts. The command line runs as a subprocess, as a user runs it."""

from __future__ import annotations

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

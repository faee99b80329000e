"""``make reliability``: run the reliability suite at full scale and write RELIABILITY.md.

The figures of RELIABILITY.md are recorded by the tests of ``tests/reliability/`` themselves
(the ``figures`` fixture of its conftest), so every figure is backed by the assertions of the
test that measured it. This script runs those tests once at the ``full`` scale (60 s of load,
many more fuzzing cases) and renders the records, grouped by section, with the date, the
machine and the outcome of every test.

Usage: ``python benchmarks/reliability.py [--scale ci|full] [--output FILE] [-- PYTEST_ARGS]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from _common import machine, progress

ROOT = Path(__file__).resolve().parent.parent
SECTIONS = ("Load", "Faults", "Hostile input", "Access control", "Rig client safety",
            "Cancel and progress", "Rig link")
INTRO = """\
Every figure below was recorded by a test of `tests/reliability/` while it asserted the
target beside it; the same tests, but those marked slow, run in CI (`make test`) at a
smaller scale. A failed test
is listed as such and its figures are kept, so a missed target shows here rather than
disappearing.
"""


def _cell(x: object) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x).replace("|", "\\|")


def _outcomes(junit: Path) -> dict[str, tuple[str, float]]:
    """nodeid -> (outcome, seconds) from pytest's JUnit XML."""
    out: dict[str, tuple[str, float]] = {}
    if not junit.exists():
        return out
    for case in ET.parse(junit).getroot().iter("testcase"):
        path = case.get("classname", "").replace(".", "/")
        nodeid = f"{path}.py::{case.get('name')}"
        state = "passed"
        for tag in ("failure", "error", "skipped"):
            if case.find(tag) is not None:
                state = {"failure": "FAILED", "error": "ERROR", "skipped": "skipped"}[tag]
        out[nodeid] = (state, float(case.get("time", 0.0)))
    return out


def render(rows: list[dict], outcomes: dict[str, tuple[str, float]], scale: str,
           wall: float, rc: int, host: str) -> str:
    lines = ["# Reliability", "", f"Written by `make reliability` (benchmarks/reliability.py) "
             f"at the `{scale}` scale, in one run of {wall / 60:.1f} min on: {host}.", "",
             INTRO]
    n_pass = sum(1 for s, _ in outcomes.values() if s == "passed")
    bad = sorted(k for k, (s, _) in outcomes.items() if s in ("FAILED", "ERROR"))
    lines.append(f"Tests: {len(outcomes)} run, {n_pass} passed, {len(bad)} failed "
                 f"(pytest exit status {rc}).")
    lines += [f"* failed: `{k}`" for k in bad]
    lines.append("")
    for section in SECTIONS + tuple(sorted({r["section"] for r in rows} - set(SECTIONS))):
        mine = [r for r in rows if r["section"] == section]
        lines += [f"## {section}", ""]
        if not mine:
            lines += ["No figure recorded.", ""]
            continue
        lines += ["| figure | value | unit | target | test |", "|---|---|---|---|---|"]
        for r in mine:
            test = r["test"].split("/")[-1]
            state = outcomes.get(r["test"], ("", 0.0))[0]
            mark = "" if state in ("passed", "") else f" ({state})"
            lines.append(f"| {_cell(r['name'])} | {_cell(r['value'])} | {_cell(r['unit'])} | "
                         f"{_cell(r['target'])} | `{test}`{mark} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", choices=("ci", "full"), default="full")
    p.add_argument("--output", type=Path, default=ROOT / "RELIABILITY.md")
    p.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = p.parse_args(argv)
    host = machine()
    with tempfile.TemporaryDirectory(prefix="flexinv-reliability-") as tmp:
        figs, junit = Path(tmp) / "figures.jsonl", Path(tmp) / "junit.xml"
        env = {**os.environ, "FLEXINV_RELIABILITY_SCALE": args.scale,
               "FLEXINV_FIGURES": str(figs)}
        cmd = [sys.executable, "-m", "pytest", "-q", "-m", "reliability", "-p",
               "no:cacheprovider", f"--junitxml={junit}", "tests/reliability",
               *args.pytest_args]
        progress(f"running {' '.join(cmd[2:])} at scale {args.scale}")
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
        wall = time.perf_counter() - t0
        rows = ([json.loads(line) for line in figs.read_text(encoding="utf-8").splitlines()]
                if figs.exists() else [])
        text = render(rows, _outcomes(junit), args.scale, wall, rc, host)
    args.output.write_text(text + "\n", encoding="utf-8")
    progress(f"wrote {args.output} ({len(rows)} figures, pytest exit {rc})")
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())

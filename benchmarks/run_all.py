"""``make bench``: run every benchmark script and write benchmarks/RESULTS.md.

Each script prints its section in Markdown; they run one after the other in fresh
processes (nothing else should run on the machine meanwhile: timings are wall times).
Each section is framed by a marker comment naming its script, so that
``run_all.py --only SCRIPT ...`` reruns some scripts and replaces just their sections
(the header then says which sections are newer than the rest).

Usage: ``python benchmarks/run_all.py [--only SCRIPT ...]``
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from _common import machine

HERE = Path(__file__).resolve().parent
#: extra arguments of a script in ``make bench``
ARGS = {"feedback.py": ["--experiments"], "plant.py": []}
ORDER = ["inversion.py", "stable_inversion.py", "exact_profile.py", "first_use.py",
         "service.py", "hosts.py", "plant.py", "fe_plant.py", "feedback.py", "optimal.py",
         "optimal_route.py", "optimal_fast.py", "mechanism.py", "limits.py", "ilc.py",
         "scale.py"]


def _marker(script: str) -> str:
    return f"<!-- section: {script} -->"


def _old_sections(text: str) -> dict[str, str]:
    """script -> its section in an earlier RESULTS.md (marked sections only)."""
    parts = re.split(r"^<!-- section: (\S+) -->\n", text, flags=re.MULTILINE)
    return {parts[k]: parts[k + 1].strip() + "\n" for k in range(1, len(parts) - 1, 2)}


def run(script: str) -> tuple[str, bool]:
    """The Markdown section of one script and whether it succeeded."""
    print(f"== {script}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    # OpenBLAS single-threaded, as every flexinv command runs it (client/cli.py): idle BLAS
    # threads spin on the other core and double the CPU-time columns
    env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
    proc = subprocess.run([sys.executable, str(HERE / script), *ARGS.get(script, [])],
                          capture_output=True, text=True, env=env)
    sys.stderr.write(proc.stderr[-4000:])
    print(f"   {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if proc.returncode != 0:
        return f"## {script}\n\nFAILED (exit {proc.returncode}); see the log.\n", False
    return proc.stdout.strip() + "\n", True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="SCRIPT", choices=ORDER,
                        help="rerun these scripts and keep the other sections of RESULTS.md")
    args = parser.parse_args(argv)
    path = HERE / "RESULTS.md"
    old = _old_sections(path.read_text(encoding="utf-8")) if args.only and path.exists() \
        else {}
    if args.only and not old:
        parser.error(f"{path.name} has no section markers: run the whole `make bench` first")
    todo = args.only or [s for s in ORDER if (HERE / s).exists()]
    sections, failed = [], []
    for script in ORDER:
        if script in todo:
            text, ok = run(script)
            failed += [] if ok else [script]
        elif script in old:
            text = old[script]
        else:
            continue
        sections.append(f"{_marker(script)}\n{text}")
    head = ("# Benchmark results\n\nWritten by `make bench` (benchmarks/run_all.py); every "
            f"figure was measured in one run on: {machine()}.\n\n")
    if args.only:
        head = ("# Benchmark results\n\nWritten by `make bench` (benchmarks/run_all.py); "
                f"the sections of {', '.join(args.only)} were measured anew on: "
                f"{machine()}; each other section gives its own run's date and machine "
                "where it differs.\n\n")
    text = head + "\n".join(sections)
    path.write_text(text, encoding="utf-8")
    print(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

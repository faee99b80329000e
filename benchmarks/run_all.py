"""``make bench``: run every benchmark script and write benchmarks/RESULTS.md.

Each script prints its section in Markdown; they run one after the other in fresh
processes (nothing else should run on the machine meanwhile: timings are wall times).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from _common import machine

HERE = Path(__file__).resolve().parent
#: extra arguments of a script in ``make bench``
ARGS = {"feedback.py": ["--experiments"], "plant.py": []}
ORDER = ["inversion.py", "stable_inversion.py", "first_use.py", "service.py", "hosts.py",
         "plant.py", "fe_plant.py", "feedback.py", "optimal.py", "optimal_route.py",
         "mechanism.py", "limits.py", "ilc.py"]
ORDER += ["exact_profile.py", "scale.py"]  # the exact route's profile; cost with the length


def main() -> int:
    scripts = [s for s in ORDER if (HERE / s).exists()]
    sections, failed = [], []
    for script in scripts:
        print(f"== {script}", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        args = ARGS.get(script, [])
        proc = subprocess.run([sys.executable, str(HERE / script), *args],
                              capture_output=True, text=True)
        sys.stderr.write(proc.stderr[-4000:])
        if proc.returncode != 0:
            failed.append(script)
            sections.append(f"## {script}\n\nFAILED (exit {proc.returncode}); see the log.\n")
        else:
            sections.append(proc.stdout.strip() + "\n")
        print(f"   {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    text = ("# Benchmark results\n\nWritten by `make bench` (benchmarks/run_all.py); every "
            f"figure was measured in one run on: {machine()}.\n\n" + "\n".join(sections))
    (HERE / "RESULTS.md").write_text(text, encoding="utf-8")
    print(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Every flexinv process runs OpenBLAS single-threaded unless the user says otherwise: the
CLI sets ``OPENBLAS_NUM_THREADS`` before a command loads numpy or CasADi, and the processes it
starts (the service's workers) inherit it."""

from __future__ import annotations

import os
import subprocess
import sys

#: runs one CLI command in a fresh interpreter, then loads numpy (OpenBLAS starts its
#: thread pool when it is loaded) and prints the process's thread count and the setting
PROBE = """
import os, sys
from flexinv.client.cli import main
main(sys.argv[1:])
import numpy
print(len(os.listdir("/proc/self/task")), os.environ.get("OPENBLAS_NUM_THREADS"))
"""


def _probe(env_threads: str | None) -> tuple[int, str]:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if env_threads is not None:
        env["OPENBLAS_NUM_THREADS"] = env_threads
    out = subprocess.run([sys.executable, "-c", PROBE, "models", "cart_flexible_beam"],
                         env=env, capture_output=True, text=True, timeout=120, check=True)
    threads, setting = out.stdout.strip().splitlines()[-1].split()
    return int(threads), setting


def test_the_cli_loads_openblas_single_threaded_and_keeps_a_users_setting():
    threads_default, setting_default = _probe(None)
    threads_user, setting_user = _probe("2")
    assert setting_default == "1"
    assert setting_user == "2"
    # the user's two BLAS threads are one thread more than the default's one
    assert threads_user == threads_default + 1

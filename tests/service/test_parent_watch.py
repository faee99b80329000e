"""The watchdogs that end the admission process and the workers with their parent
(``service/admission.py``, ``service/worker_process.py``): a real process tree, parent
and child, the child running the real initializer; the parent is killed with SIGKILL.

On Linux the watchdog thread blocks on a pidfd of its parent: it is not woken until the
parent exits (its context switches do not grow), and the child ends once the parent is
gone. Without ``os.pidfd_open`` it polls the parent pid, says so once, and still ends."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="reads /proc; the pidfd is Linux's")

#: the child: the real initializer with its parent's pid, then nothing but waiting
CHILD = r"""
import logging, os, sys, threading
logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
if sys.argv[2] == "no-pidfd":
    del os.pidfd_open  # a system without it
from flexinv.service import admission, worker_process
entry, name = {"admission": (admission._watch_parent, "flexinv-admission-watchdog"),
               "worker": (worker_process._die_with_parent, "flexinv-parent-watchdog")
               }[sys.argv[1]]
entry(os.getppid())
(watchdog,) = [t for t in threading.enumerate() if t.name == name]
print("watchdog", watchdog.native_id, flush=True)
threading.Event().wait()
"""
#: the parent: starts the child, says its pid, waits for it
PARENT = r"""
import subprocess, sys
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], *sys.argv[2:]])
print("child", child.pid, flush=True)
child.wait()
"""
#: how long the child may outlive its killed parent [s] (a bound on the wait, far above
#: the watchdog's own: a wake-up, or at most one poll period of 0.5 s)
OUTLIVE_BOUND = 10.0


def _ended(pid: int) -> bool:
    """Gone, or a zombie nobody reaps (an orphan's new parent need not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def _switches(pid: int, tid: int) -> int:
    """Context switches of one thread so far (voluntary and not)."""
    rows = Path(f"/proc/{pid}/task/{tid}/status").read_text().splitlines()
    return sum(int(r.split()[1]) for r in rows if r.split(":")[0] in
               ("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches"))


@contextlib.contextmanager
def _tree(kind: str, pidfd: str):
    """Parent and child (``kind``: the admission or the worker initializer); yields
    (parent process, child pid, watchdog thread id, a dict that holds the tree's stderr
    afterwards). The child never outlives it."""
    parent = subprocess.Popen([sys.executable, "-c", PARENT, CHILD, kind, pidfd],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    child, out = None, {}
    try:
        said = dict(parent.stdout.readline().split() for _ in range(2))
        child, tid = int(said["child"]), int(said["watchdog"])
        yield parent, child, tid, out
    finally:
        if parent.poll() is None:
            parent.kill()
        if child is not None and not _ended(child):
            with contextlib.suppress(OSError):
                os.kill(child, signal.SIGKILL)
        out["stderr"] = parent.communicate(timeout=30)[1]


def _kill_and_wait(parent: subprocess.Popen, child: int) -> bool:
    parent.kill()
    parent.wait(30)
    t_end = time.monotonic() + OUTLIVE_BOUND
    while not _ended(child) and time.monotonic() < t_end:
        time.sleep(0.01)
    return _ended(child)


@pytest.mark.parametrize("kind", ["admission", "worker"])
def test_the_watchdog_sleeps_until_the_parent_dies_and_then_ends_the_child(kind):
    with _tree(kind, "pidfd") as (parent, child, tid, out):
        before = _switches(child, tid)
        time.sleep(1.5)  # three poll periods of a polling watchdog
        assert _switches(child, tid) == before  # blocked, never woken
        assert _kill_and_wait(parent, child), "the child outlived its parent"
    assert "polls" not in out["stderr"], out["stderr"]


def test_without_a_pidfd_the_watchdog_polls_says_so_once_and_still_ends_the_child():
    with _tree("admission", "no-pidfd") as (parent, child, tid, out):
        before = _switches(child, tid)
        time.sleep(1.5)
        assert _switches(child, tid) > before  # it polls
        assert _kill_and_wait(parent, child), "the child outlived its parent"
    assert out["stderr"].count("its watchdog polls every 0.5 s") == 1, out["stderr"]

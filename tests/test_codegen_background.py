"""codegen.compiled on an empty cache: no call waits for the C compiler.

The first call returns the interpreted function, the library is built in the background and
later calls return it; the independent answer is the interpreted CasADi function itself
(and, for the solver, the exact inversion computed with compiling off).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flexinv.solvers import codegen
from flexinv.solvers.codegen import compiled, evaluate, pending, wait_compiled

needs_cc = pytest.mark.skipif(codegen._compiler() is None, reason="no C compiler")


def _fresh_function() -> ca.Function:
    """A function no cache holds: its constant is new in every call."""
    c = uuid.uuid4().int % 10 ** 6 / 10 ** 6 + 0.5
    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 2)
    out = ca.vertcat(ca.sin(x[1]) * p[0] * c, ca.exp(-x[2] ** 2) * p[1], x[0] * x[1] - c)
    return ca.Function("bg_step", [x, p], [out, ca.dot(x, x) * c])


@pytest.fixture()
def empty_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FLEXINV_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("FLEXINV_COMPILE", "1")
    return codegen.cache_dir()


@needs_cc
def test_first_call_is_interpreted_then_the_library_is_used(empty_cache, caplog):
    fn = _fresh_function()
    rng = np.random.default_rng(3)
    n = 301
    X, P = rng.normal(size=(3, n)), rng.normal(size=(2, n))
    want = [np.array(r) for r in fn.map(n)(X, P)]  # the interpreted CasADi call
    before = codegen.stats["compiled"]
    queued = codegen.queued()
    with caplog.at_level("INFO", logger="flexinv.solvers.codegen"):
        first = compiled(fn)
    assert first is fn  # returned at once, interpreted
    assert pending(fn)
    assert codegen.queued() == (*queued, "bg_step")
    assert "in the background; running interpreted until then" in caplog.text
    got_first = evaluate(first.map(n), X, P)
    assert wait_compiled(timeout=120)
    assert not pending(fn)
    assert codegen.stats["compiled"] == before + 1
    libs = list(empty_cache.iterdir())
    assert [p.suffix for p in libs] == [".so"]  # the library, no temporary left behind
    later = compiled(fn)
    assert later is not fn and later.is_a("External")
    assert compiled(fn) is later
    assert codegen.queued() == (*queued, "bg_step")  # queued once
    got_later = evaluate(later.map(n), X, P)
    for a, b, w in zip(got_first, got_later, want, strict=True):
        np.testing.assert_allclose(a, w, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b, w, rtol=1e-12, atol=1e-12)


@needs_cc
def test_the_next_process_loads_the_library_at_once(empty_cache):
    fn = _fresh_function()
    compiled(fn)
    assert wait_compiled(timeout=120)
    codegen._loaded.clear()  # as a new process: only the file in the cache is known
    codegen._keys.clear()
    queued = codegen.queued()
    out = compiled(fn)
    assert out is not fn and not pending(fn)
    assert codegen.queued() == queued  # loaded from the cache, nothing queued
    x, p = np.array([0.1, 0.2, -0.3]), np.array([1.5, -0.5])
    for a, b in zip(evaluate(out, x, p), evaluate(fn, x, p), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_compiling_off_returns_the_function(empty_cache, monkeypatch):
    monkeypatch.setenv("FLEXINV_COMPILE", "0")
    fn = _fresh_function()
    queued = codegen.queued()
    assert compiled(fn) is fn and not pending(fn)
    assert codegen.queued() == queued
    assert not empty_cache.exists() or not list(empty_cache.iterdir())


def test_a_failing_compiler_leaves_the_function_interpreted(empty_cache, monkeypatch,
                                                            caplog):
    monkeypatch.setenv("CC", "false")  # exits 1 without writing anything
    fn = _fresh_function()
    with caplog.at_level("INFO", logger="flexinv.solvers.codegen"):
        assert compiled(fn) is fn
        assert wait_compiled(timeout=60)
    assert "failed" in caplog.text
    assert compiled(fn) is fn and not pending(fn)


@needs_cc
@pytest.mark.skipif(os.nice(0) > 9, reason="this process runs at niceness 10 or more: a "
                    "compiler at a lower priority cannot be told apart")
def test_the_background_compiler_runs_at_a_lower_priority(empty_cache, monkeypatch,
                                                          tmp_path):
    """The compiler yields the cores to the solves running interpreted meanwhile: it runs
    ten niceness steps below this process (read by the compiler's own wrapper)."""
    seen = tmp_path / "niceness"
    wrapper = tmp_path / "cc"
    wrapper.write_text(f"#!/bin/sh\nnice > {seen}\nexec {codegen._compiler()} \"$@\"\n")
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    fn = _fresh_function()
    assert compiled(fn) is fn
    assert wait_compiled(timeout=120)
    assert compiled(fn) is not fn  # the wrapper compiled it
    assert int(seen.read_text()) == os.nice(0) + 10


_QUEUE_AND_WAIT = """
import sys, time, casadi as ca
from flexinv.solvers import codegen
x = ca.SX.sym("x", 3)
fn = ca.Function("bg_orphan", [x], [ca.sin(x) * float(sys.argv[1])])
assert codegen.compiled(fn) is fn
print(codegen.cache_dir() / f"bg_orphan_{codegen.function_key(fn)}.so", flush=True)
time.sleep(600)  # killed while its compiler runs
"""


@needs_cc
def test_a_compile_outlives_its_process_and_reaches_the_cache(empty_cache, tmp_path):
    """A process killed while its background compiler runs (a service worker stopped during
    its first use): the compiler goes on, and its library is installed in the cache for the
    next process instead of being lost in a build directory."""
    started, go = tmp_path / "started", tmp_path / "go"
    cc = tmp_path / "cc"
    cc.write_text(f"#!/bin/sh\ntouch {started}\nwhile [ ! -e {go} ]; do sleep 0.05; done\n"
                  f"exec {codegen._compiler()} \"$@\"\n")
    cc.chmod(0o755)
    c = uuid.uuid4().int % 10 ** 6 / 10 ** 6 + 0.5
    env = {**os.environ, "CC": str(cc)}
    with subprocess.Popen([sys.executable, "-c", _QUEUE_AND_WAIT, repr(c)], env=env,
                          stdout=subprocess.PIPE, text=True) as proc:
        lib = Path(proc.stdout.readline().strip())
        deadline = time.monotonic() + 60.0
        while not started.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert started.exists(), "the compiler did not start"
        proc.kill()
        proc.wait(timeout=60)
    go.touch()  # the compiler goes on only now, after its process is gone
    deadline = time.monotonic() + 120.0
    while not lib.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert lib.exists(), "the library of the killed process never reached the cache"
    assert [p.name for p in empty_cache.iterdir()] == [lib.name]  # no build directory left
    x = ca.SX.sym("x", 3)
    fn = ca.Function("bg_orphan", [x], [ca.sin(x) * c])
    out = compiled(fn)  # this process loads it at once
    assert out is not fn and not pending(fn)
    v = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(evaluate(out, v)[0], evaluate(fn, v)[0], rtol=1e-14, atol=0)


_COMPILE_AND_WAIT = """
import sys, casadi as ca
from flexinv.solvers import codegen
x = ca.SX.sym("x", 3)
fn = ca.Function("bg_shared", [x], [ca.cos(x) * float(sys.argv[1])])
assert codegen.compiled(fn) is fn
print("queued", flush=True)
assert codegen.wait_compiled(timeout=300)
assert codegen.compiled(fn) is not fn
print(codegen.stats["compiled"], codegen.stats["loaded"], flush=True)
"""


def _waiting_for_a_lock(pid: int) -> bool:
    """Whether a process of ``pid`` waits for a file lock (a ``->`` line of /proc/locks)."""
    with open("/proc/locks") as f:
        return any("->" in ln and ln.split()[5] == str(pid) for ln in f)


@needs_cc
def test_two_processes_on_an_empty_cache_compile_a_function_once(empty_cache, tmp_path):
    """Two processes (two service workers starting on an empty cache) need the same
    library: the second one waits for the first one's compile and loads its library
    instead of compiling it again; the compiler runs once."""
    calls, go = tmp_path / "calls", tmp_path / "go"
    cc = tmp_path / "cc"
    cc.write_text(f"#!/bin/sh\necho run >> {calls}\nwhile [ ! -e {go} ]; do sleep 0.05; done"
                  f"\nexec {codegen._compiler()} \"$@\"\n")
    cc.chmod(0o755)
    c = repr(uuid.uuid4().int % 10 ** 6 / 10 ** 6 + 0.5)
    env = {**os.environ, "CC": str(cc)}
    argv = [sys.executable, "-c", _COMPILE_AND_WAIT, c]
    with subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, text=True) as first:
        assert first.stdout.readline().strip() == "queued"
        deadline = time.monotonic() + 60.0
        while not calls.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert calls.exists(), "the first process's compiler did not start"
        with subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, text=True) as second:
            assert second.stdout.readline().strip() == "queued"
            # the second one's background thread: waiting for the lock, or (the defect)
            # running a compiler of its own
            deadline = time.monotonic() + 60.0
            while (not _waiting_for_a_lock(second.pid)
                   and calls.read_text().count("run") < 2 and time.monotonic() < deadline):
                time.sleep(0.05)
            go.touch()
            out_second, _ = second.communicate(timeout=300)
        out_first, _ = first.communicate(timeout=300)
    assert first.returncode == 0 and second.returncode == 0
    assert calls.read_text().count("run") == 1  # one compile for both processes
    assert out_first.split() == ["1", "1"]  # compiled and loaded it
    assert out_second.split() == ["0", "1"]  # loaded the first one's


_FIRST_USE = """
import json, sys, numpy as np
from flexinv.client.examples import example_task
from flexinv.solvers import codegen
from flexinv.solvers.model import load_model
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.stable_inversion import solve_stable_inversion
from flexinv.solvers.trajectories import trajectory_from_document
doc = example_task("line_exact")
task = InversionTask(trajectory_from_document(doc["trajectory"], 2),
                     horizon=tuple(doc["horizon"]))
model = load_model("flexible_parallel_robot")
first = solve_stable_inversion(model, task, ExactOptions())
compiling = len(codegen._pending)
done = codegen.wait_compiled(timeout=600)
second = solve_stable_inversion(model, task, ExactOptions())
np.savez(sys.argv[1], u1=first.u, q1=first.q, u2=second.u, q2=second.q)
print(json.dumps({"compiling": compiling, "done": done, "stats": codegen.stats}))
"""


@needs_cc
@pytest.mark.slow
def test_first_solve_on_an_empty_cache_equals_the_compiled_one(tmp_path):
    env = {**os.environ, "FLEXINV_CACHE_DIR": str(tmp_path / "cache"), "FLEXINV_COMPILE": "1"}
    out = subprocess.run([sys.executable, "-c", _FIRST_USE, str(tmp_path / "r.npz")],
                         env=env, capture_output=True, text=True, timeout=900, check=True)
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["compiling"] >= 1 and info["done"]
    assert info["stats"]["compiled"] >= info["compiling"]
    r = np.load(tmp_path / "r.npz")
    np.testing.assert_allclose(r["u1"], r["u2"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r["q1"], r["q2"], rtol=0, atol=1e-12)
    # and both equal the solve with compiling off in yet another process
    env["FLEXINV_COMPILE"] = "0"
    subprocess.run([sys.executable, "-c", _FIRST_USE, str(tmp_path / "i.npz")], env=env,
                   capture_output=True, text=True, timeout=900, check=True)
    i = np.load(tmp_path / "i.npz")
    np.testing.assert_allclose(r["u1"], i["u1"], rtol=0, atol=1e-12)


@needs_cc
def test_a_cached_library_is_loaded_without_a_compiler(empty_cache, monkeypatch):
    """A runtime image ships the libraries its build compiled, not the compiler."""
    fn = _fresh_function()
    assert compiled(fn) is fn
    assert wait_compiled(timeout=120)
    lib = compiled(fn)
    assert lib is not fn
    # a new process's view: nothing loaded yet, no compiler on the machine
    monkeypatch.setattr(codegen, "_loaded", {})
    monkeypatch.setattr(codegen, "_compiler", lambda: None)
    loaded = compiled(fn)
    assert loaded is not fn and not pending(fn)
    x, p = np.array([0.3, -0.2, 0.7]), np.array([1.5, -0.4])
    for got, want in zip(evaluate(loaded, x, p), fn(x, p), strict=True):
        np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-12, atol=1e-14)
    # and a function with no library stays interpreted, queued nowhere
    other = _fresh_function()
    assert compiled(other) is other and not pending(other)


@needs_cc
def test_a_library_built_from_the_common_subexpressions_gives_the_same_values(empty_cache):
    """``compiled(fn, cse=True)``: fn runs (and keys the cache) until the library, built
    from ``with_cse(fn)`` in the background, is loaded; both give fn's values."""
    c = uuid.uuid4().int % 10 ** 6 / 10 ** 6 + 0.5
    x = ca.SX.sym("x", 3)
    e = ca.sin(x[0] * x[1]) * ca.exp(x[2] * c)
    # two Jacobians of one expression repeat its forward sweep
    fn = ca.Function("bg_cse", [x], [e, ca.jacobian(e, x[:2]), ca.jacobian(e, x[1:])])
    lean = codegen.with_cse(fn)
    assert lean.n_instructions() < fn.n_instructions()
    assert codegen.function_key(fn, cse=True) != codegen.function_key(fn)
    rng = np.random.default_rng(5)
    X = rng.normal(size=(3, 64))
    want = [np.array(r) for r in fn.map(64)(X)]
    assert compiled(fn, cse=True) is fn and pending(fn)
    assert wait_compiled(timeout=120)
    lib = compiled(fn, cse=True)
    assert lib is not fn
    got = evaluate(lib.map(64), X)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-14, atol=1e-15)


@needs_cc
def test_one_function_compiled_in_both_forms_gets_two_libraries(empty_cache):
    """``compiled(fn)`` and then ``compiled(fn, cse=True)`` of the same function object:
    each form has its own key and library (the key cache holds one per form)."""
    fn = _fresh_function()
    compiled(fn)
    assert compiled(fn, cse=True) is fn and pending(fn)  # queued, not the plain library
    assert wait_compiled(timeout=120)
    plain, lean = compiled(fn), compiled(fn, cse=True)
    assert plain is not fn and lean is not fn and lean is not plain
    names = sorted(p.name for p in empty_cache.glob("bg_step_*.so"))
    assert names == sorted({f"bg_step_{codegen.function_key(fn, c)}.so" for c in (False, True)})


def test_a_compile_past_its_timeout_is_killed_with_its_children(empty_cache, tmp_path,
                                                                 monkeypatch):
    """A compiler driver that outlives the timeout is killed together with the stages it
    started (as gcc runs cc1): none is left running, and the function is not built."""
    child_pid = tmp_path / "child.pid"
    cc = tmp_path / "slow-cc"
    cc.write_text(f"#!/bin/sh\nsleep 60 &\necho $! > {child_pid}\nwait\n")
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    lib = empty_cache / "never.so"
    with pytest.raises(subprocess.TimeoutExpired):
        codegen._build(_fresh_function(), lib, timeout=1.0)
    pid = int(child_pid.read_text())
    deadline = time.monotonic() + 10.0
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(pid), "the compiler's child outlived the timeout"
    assert not lib.exists()


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie, killed and not yet reaped, is not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False

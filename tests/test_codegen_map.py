"""codegen.evaluate_map: a compiled library's own loop over the samples equals CasADi's
``map`` and ``mapaccum`` of the interpreted function (the independent answer), in every
input form; functions without that loop fall back to CasADi's map."""

from __future__ import annotations

import uuid

import casadi as ca
import numpy as np
import pytest

from flexinv.solvers import codegen
from flexinv.solvers.codegen import compiled, evaluate, evaluate_map, wait_compiled
from flexinv.solvers.stage_threads import StageThreads

pytestmark = pytest.mark.skipif(codegen._compiler() is None, reason="no C compiler")


def _plain(fn, *args):
    res = fn(*args)
    res = res if isinstance(res, (list, tuple)) else [res]
    return [np.array(r, dtype=float) for r in res]


@pytest.fixture(scope="module")
def step_lib(tmp_path_factory):
    """(interpreted step, its compiled library, its constant c): c is new in every run,
    so no cache holds the library."""
    mp = pytest.MonkeyPatch()
    mp.setenv("FLEXINV_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    mp.setenv("FLEXINV_COMPILE", "1")
    c = uuid.uuid4().int % 10 ** 6 / 10 ** 6 + 0.5
    x, p, h = ca.SX.sym("x", 3), ca.SX.sym("p", 2), ca.SX.sym("h")
    M = ca.SX.sym("M", 2, 2)  # a matrix input: one (2, 2) block per sample
    nxt = x + h * ca.vertcat(ca.sin(x[1]) * p[0] * c, x[2] * p[1] + M[0, 1], -x[0] * M[1, 0])
    fn = ca.Function("map_step", [x, p, h, M], [nxt, ca.dot(x, x) * c, M @ p])
    assert compiled(fn) is fn
    assert wait_compiled(timeout=120)
    lib = compiled(fn)
    yield fn, lib, c
    mp.undo()


def test_the_library_has_its_own_loop(step_lib):
    fn, lib, c = step_lib
    assert lib is not fn
    assert codegen._entries[id(lib)][1] is not None


def test_map_equals_casadis_map(step_lib):
    fn, lib, c = step_lib
    rng = np.random.default_rng(0)
    n = 257
    X, P, H = rng.normal(size=(n, 3)), rng.normal(size=(n, 2)), rng.uniform(0.1, 1, n)
    Ms = rng.normal(size=(2, 2 * n))
    want = _plain(fn.map(n), X.T, P.T, H[None, :], Ms)
    got = evaluate_map(lib, n, X.T, P.T, H, Ms)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_array_equal(g, w)
    assert got[0].T.flags.c_contiguous
    # the interpreted function takes CasADi's map: the same values
    for g, w in zip(evaluate_map(fn, n, X.T, P.T, H, Ms), want, strict=True):
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("threads", [2, 3])
def test_map_on_threads_equals_one_loop(step_lib, threads):
    """The library's loop on chunks of the samples in threads writes the values of one
    loop, bit for bit, broadcast inputs and given output arrays included."""
    fn, lib, c = step_lib
    rng = np.random.default_rng(5)
    n = 301  # chunks of unequal size
    X, P, H = rng.normal(size=(n, 3)), rng.normal(size=(n, 2)), rng.uniform(0.1, 1, n)
    M = rng.normal(size=(2, 2))  # one sample's block for every sample
    want = evaluate_map(lib, n, X.T, P.T, H, M)
    out = [np.full((n, 3), np.nan), None, None]
    with StageThreads(threads) as pool:
        assert len(pool.chunks(n)) == threads
        got = evaluate_map(lib, n, X.T, P.T, H, M, out=out, threads=pool)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert np.shares_memory(got[0], out[0])


def test_broadcast_inputs_and_given_output_rows(step_lib):
    fn, lib, c = step_lib
    rng = np.random.default_rng(1)
    n = 31
    X = rng.normal(size=(n, 3))
    p, M = np.array([0.4, -1.2]), np.array([[0.5, 0.25], [-0.75, 2.0]])
    want = _plain(fn.map(n), X.T, np.repeat(p[:, None], n, 1), 0.05,
                  np.tile(M, (1, n)))
    block = np.full((n + 4, 3), np.nan)
    got = evaluate_map(lib, n, X.T, p, 0.05, M, out=[block[2:n + 2]])
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(block[2:n + 2], want[0].T)  # written in place
    assert np.isnan(block[:2]).all() and np.isnan(block[n + 2:]).all()
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_array_equal(got[2], want[2])


def test_accumulate_equals_casadis_mapaccum_and_the_recursion(step_lib):
    fn, lib, c = step_lib
    rng = np.random.default_rng(2)
    n = 50
    P, H = rng.normal(size=(n, 2)), rng.uniform(0.001, 0.02, n)
    M = np.array([[0.0, 0.1], [0.3, 0.0]])
    x0 = np.array([0.1, -0.2, 0.3])
    want = _plain(fn.mapaccum("acc", n), x0, P.T, H[None, :], np.tile(M, (1, n)))
    got = evaluate_map(lib, n, x0, P.T, H, M, accumulate=True)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    x = x0.copy()  # independently: the recursion by hand
    for k in range(n):
        x = x + H[k] * np.array([np.sin(x[1]) * P[k, 0] * c, x[2] * P[k, 1] + M[0, 1],
                                 -x[0] * M[1, 0]])
    np.testing.assert_allclose(got[0][:, -1], x, rtol=1e-12, atol=1e-14)
    for g, w in zip(evaluate_map(fn, n, x0, P.T, H, M, accumulate=True), want, strict=True):
        np.testing.assert_array_equal(g, w)


def test_wrong_sizes_are_named(step_lib):
    _, lib, _ = step_lib
    with pytest.raises(TypeError, match="takes 4 inputs"):
        evaluate_map(lib, 5, np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"input 1 \(i1\)"):
        evaluate_map(lib, 5, np.zeros((3, 5)), np.zeros((2, 4)), 0.1, np.eye(2))
    with pytest.raises(ValueError, match=r"out\[0\]"):
        evaluate_map(lib, 5, np.zeros((3, 5)), np.zeros(2), 0.1, np.eye(2),
                     out=[np.zeros((3, 5))])


def test_a_library_without_the_loop_takes_casadis_map(step_lib, monkeypatch):
    """A library built before the loop existed (no entry point): CasADi's map of it."""
    fn, lib, c = step_lib
    monkeypatch.setitem(codegen._entries, id(lib), (lib, None))
    rng = np.random.default_rng(3)
    n = 20
    X, P = rng.normal(size=(3, n)), rng.normal(size=(2, n))
    want = evaluate(lib.map(n), X, P, 0.3, np.tile(np.eye(2), (1, n)))
    for g, w in zip(evaluate_map(lib, n, X, P, 0.3, np.eye(2)), want, strict=True):
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("which", ["library", "interpreted"])
def test_a_bound_map_evaluates_the_values_written_into_its_arrays(step_lib, which):
    fn, lib, _ = step_lib
    f = lib if which == "library" else fn
    n = 17
    X, P, H = np.zeros((n, 3)), np.zeros((n, 2)), np.zeros(n)
    Ms = np.zeros((n, 2, 2))  # one (2, 2) block per sample, column-major in memory
    outs = [np.zeros((n, 3)), np.zeros((n, 1)), np.zeros((n, 2))]
    run = codegen.bind_map(f, n, [X, P, H, Ms], outs)
    rng = np.random.default_rng(4)
    for _ in range(2):  # new values in the same arrays
        X[...], P[...] = rng.normal(size=(n, 3)), rng.normal(size=(n, 2))
        H[...], Ms[...] = rng.uniform(0.1, 1, n), rng.normal(size=(n, 2, 2))
        run()
        blocks = np.hstack([m.T for m in Ms])  # (2, 2n): the samples' blocks side by side
        want = _plain(fn.map(n), X.T, P.T, H[None, :], blocks)
        for o, w in zip(outs, want, strict=True):
            np.testing.assert_array_equal(o.T, w)
    with pytest.raises(ValueError, match="C-contiguous float arrays of 51 values"):
        codegen.bind_map(f, n, [X[:, :2], P, H, Ms], outs)

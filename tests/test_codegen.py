"""codegen.evaluate: numpy in, numpy out, equal to CasADi's own call in every input form."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flexinv.solvers.codegen import evaluate


def _plain(fn, *args):
    res = fn(*args)
    res = res if isinstance(res, (list, tuple)) else [res]
    return [np.array(r, dtype=float) for r in res]


@pytest.fixture(scope="module")
def step():
    x, p, h = ca.SX.sym("x", 3), ca.SX.sym("p", 2), ca.SX.sym("h")
    nxt = x + h * ca.vertcat(ca.sin(x[1]) * p[0], x[2] * p[1], -x[0])
    return ca.Function("step", [x, p, h], [nxt, ca.dot(x, x)])


def test_mapped_function_equals_the_plain_call(step):
    rng = np.random.default_rng(0)
    n = 257
    X, P = rng.normal(size=(n, 3)), rng.normal(size=(n, 2))
    H = rng.uniform(0.1, 1.0, n)
    fn = step.map(n)
    got = evaluate(fn, X.T, P.T, H)
    want = _plain(fn, X.T, P.T, H[None, :])
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_array_equal(g, w)
    # one row per sample after .T, C-contiguous (what the callers index)
    assert got[0].T.flags.c_contiguous


def test_accumulated_map_and_broadcast_inputs(step):
    n = 50
    rng = np.random.default_rng(1)
    P = rng.normal(size=(n, 2))
    fn = step.mapaccum("acc", n)
    x0 = np.array([0.1, -0.2, 0.3])
    got = evaluate(fn, x0, P.T, 0.01)  # x0: the accumulator, 0.01 broadcast to all n
    want = _plain(fn, x0, P.T, 0.01)
    np.testing.assert_array_equal(got[0], want[0])
    # independently: the same recursion by hand
    x = x0.copy()
    for k in range(n):
        x = x + 0.01 * np.array([np.sin(x[1]) * P[k, 0], x[2] * P[k, 1], -x[0]])
    np.testing.assert_allclose(got[0][:, -1], x, rtol=1e-14, atol=1e-15)


def test_non_contiguous_inputs_are_read_correctly(step):
    n = 40
    big = np.arange(n * 7, dtype=float).reshape(n, 7) / 100.0
    X, P = big[:, 1:4], big[::1, 5:7]  # strided column slices
    fn = step.map(n)
    got = evaluate(fn, X.T, P.T, 0.5)
    np.testing.assert_array_equal(got[0], _plain(fn, X.T, P.T, 0.5)[0])


def test_sparse_output_falls_back_to_the_plain_call():
    x = ca.SX.sym("x", 3)
    fn = ca.Function("diag", [x], [ca.diag(x)])  # structurally sparse 3x3
    got = evaluate(fn, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(got[0], np.diag([1.0, 2.0, 3.0]))


def test_wrong_input_size_and_count_are_named(step):
    with pytest.raises(ValueError, match="input 1 .*p"):
        evaluate(step, np.zeros(3), np.zeros(5), 0.1)
    with pytest.raises(TypeError, match="3 inputs"):
        evaluate(step, np.zeros(3))


def test_outputs_written_into_given_rows(step):
    """``out``: a block of rows of a larger array receives the samples' outputs, the rows
    around it stay untouched; a wrong shape or a non-contiguous block is refused."""
    rng = np.random.default_rng(2)
    n = 30
    X, P = rng.normal(size=(n, 3)), rng.normal(size=(n, 2))
    H = rng.uniform(0.1, 1.0, n)
    fn = step.map(n)
    want = _plain(fn, X.T, P.T, H[None, :])
    big = np.full((n + 7, 3), -1.0)
    got = evaluate(fn, X.T, P.T, H, out=[big[4:4 + n]])
    assert np.shares_memory(got[0], big)
    np.testing.assert_array_equal(big[4:4 + n], want[0].T)
    np.testing.assert_array_equal(got[1], want[1])  # not given: allocated as before
    assert (big[:4] == -1.0).all() and (big[4 + n:] == -1.0).all()
    with pytest.raises(ValueError, match="out\\[0\\]"):
        evaluate(fn, X.T, P.T, H, out=[np.empty((n, 4))])
    with pytest.raises(ValueError, match="out\\[0\\]"):
        evaluate(fn, X.T, P.T, H, out=[np.empty((3, n)).T])

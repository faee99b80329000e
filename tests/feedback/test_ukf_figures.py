"""The UKF error figures (``ukf_error_experiment``): the reported numbers are the
errors against the simulator's true state, recomputed here independently on a short run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments_feedback import (
    _plant,
    _result,
    convergence_time,
    run_closed_loop,
    ukf_error_experiment,
    ukf_markdown,
)

N = 600  # 0.3 s: the wrong start, the filter's transient and the settled part
T_EVAL = 0.1
SEED = 1
QE0 = 2e-3
EFFECTS = {"electrics": False}


@pytest.fixture(scope="module")
def experiment():
    return ukf_error_experiment(seeds=(SEED,), payloads=(0.0,), qe0=QE0, effects=EFFECTS,
                                n=N, t_eval=T_EVAL, fraction=0.1)


def _case(exp):
    (label, case), = exp["cases"].items()
    return case["per_seed"][0], exp["runs"][label][0]


def test_the_recorded_truth_is_the_plants_state(experiment):
    # the same plant, seed and feedforward through the closed-loop runner (no filter): the
    # trajectory the experiment compares with must be this one, sample for sample
    _, run = _case(experiment)
    model, result = _result("exact")
    q0 = result.q[0].copy()
    q0[model.elastic] += QE0
    ref = run_closed_loop(FeedforwardController(), model, result,
                          _plant(model, 0.0, SEED, EFFECTS), q0=q0)
    assert not ref.diverged
    np.testing.assert_array_equal(run.x_true, ref.x_true[:N])
    np.testing.assert_array_equal(run.r_true, ref.r_true[:N])
    assert run.x_true[0, run.elastic[0]] == pytest.approx(result.q[0, model.elastic[0]] + QE0)


def test_reported_errors_match_an_independent_computation(experiment):
    f, run = _case(experiment)
    model, _ = _result("exact")
    ni = run.x_true.shape[1] // 2
    iq, i1, i2 = run.names.index("qe"), run.names.index("s1"), run.names.index("s2")
    # end-effector of the estimate, one sample at a time (the experiment maps it)
    r_hat = np.array([np.array(model.r(q, 1.0)).ravel() for q in run.q_hat])
    np.testing.assert_allclose(run.r_hat, r_hat, rtol=0, atol=1e-15)
    # the chain estimate is the filter's q_i, on the constraint manifold
    ind = [model.q_names.index(n) for n in run.names]
    np.testing.assert_allclose(run.q_hat[:, ind], run.x_hat[:, :ni], rtol=0, atol=1e-15)
    assert max(np.abs(np.array(model.c(q))).max() for q in run.q_hat) < 1e-10

    sq = {"qe": 0.0, "qed": 0.0, "s": 0.0, "sd": 0.0, "ee": 0.0}
    mx = dict.fromkeys(sq, 0.0)
    count = 0
    for k in range(N):
        if k * 5e-4 < T_EVAL - 1e-12:
            continue
        count += 1
        d = [run.x_hat[k, j] - run.x_true[k, j] for j in range(2 * ni)]
        ee = math.hypot(r_hat[k, 0] - run.r_true[k, 0], r_hat[k, 1] - run.r_true[k, 1])
        vals = {"qe": [d[iq]], "qed": [d[ni + iq]], "s": [d[i1], d[i2]],
                "sd": [d[ni + i1], d[ni + i2]], "ee": [ee]}
        for key, v in vals.items():
            sq[key] += sum(x * x for x in v)
            mx[key] = max(mx[key], *(abs(x) for x in v))
    assert count == N - int(round(T_EVAL / 5e-4))
    n_of = {"qe": 1, "qed": 1, "s": 2, "sd": 2, "ee": 1}
    for key in sq:
        assert f[f"{key}_rms"] == pytest.approx(math.sqrt(sq[key] / (count * n_of[key])),
                                                rel=1e-9), key
        assert f[f"{key}_max"] == pytest.approx(mx[key], rel=1e-12), key
    # convergence: the last sample at or above 10 % of the initial error, plus one
    e0 = abs(run.x_hat[0, iq] - run.x_true[0, iq])
    assert f["qe0"] == pytest.approx(e0) and e0 == pytest.approx(QE0)
    last = max(k for k in range(N) if abs(run.x_hat[k, iq] - run.x_true[k, iq]) >= 0.1 * e0)
    assert f["t_conv"] == pytest.approx((last + 1) * 5e-4)
    # NEES: e^T P^-1 e >= e_j^2 / P_jj for every j (Cauchy-Schwarz with P > 0)
    e = run.x_hat - run.x_true
    assert np.all(run.nees >= np.max((e / run.x_std) ** 2, axis=1) * (1 - 1e-9))
    assert f["nees_mean"] == pytest.approx(float(np.mean(run.nees[run.t >= T_EVAL])))


def test_filter_converges_from_the_wrong_initial_deformation(experiment):
    f, run = _case(experiment)
    iq = run.names.index("qe")
    e = np.abs(run.x_hat[:, iq] - run.x_true[:, iq])
    assert e[0] == pytest.approx(QE0)
    assert math.isfinite(f["t_conv"]) and f["t_conv"] <= 0.05
    after = run.t >= f["t_conv"]
    assert e[after].max() < 0.1 * e[0]  # below 10 % of the initial error, and it stays
    assert f["qe_rms"] < 1e-4  # settled: below the single-gauge noise (0.1 mm as tip)
    assert f["ee_rms"] < 1e-4
    assert f["s_max"] < 3e-6  # 1 um encoders
    # the covariance shrinks from the wrong start's 5 mm and stays above the actual error
    assert run.x_std[-1, iq] < 0.1 * run.x_std[0, iq]
    assert f["nees_mean"] < 3 * f["n_state"]


def test_convergence_time_on_a_known_sequence():
    t = np.arange(6) * 0.5
    assert convergence_time(t, np.array([1.0, 0.5, 0.05, -0.2, 0.05, 0.01]), 0.1) == 2.0
    assert convergence_time(t, np.array([0.05, 0.0, 0.01, 0.0, 0.0, 0.0]), 0.1) == 0.0
    assert math.isnan(convergence_time(t, np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.3]), 0.1))


def test_markdown_and_plot(experiment, tmp_path):
    from flexinv.client.plots import plot_ukf_errors

    f, _ = _case(experiment)
    md = ukf_markdown(experiment, "ukf_error.png")
    assert f"| payload 0 kg | {SEED} | 2000 / {f['qe1'] * 1e6:.1f} |" in md
    assert f"{f['ee_rms'] * 1e6:.1f} / {f['ee_max'] * 1e6:.1f}" in md
    assert "![UKF error](ukf_error.png)" in md
    png = plot_ukf_errors(experiment["runs"], tmp_path / "ukf.png", T_EVAL)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

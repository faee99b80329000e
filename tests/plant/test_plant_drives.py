"""The drives' cascade: step responses against the documented bandwidths, the Kalman
filter, and the feedforward on the in-process plant (no Zenoh)."""

from __future__ import annotations

import math

import numpy as np
from plant_helpers import solved

from flexinv.plant_sim.drives import Bandwidths
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.plant import Plant
from flexinv.solvers.kalman import KalmanOptions, SingleDofKalman


def _rise_bandwidth(t, y, target):
    """First-order equivalent bandwidth [Hz], 1 / (2 pi tau), from the time tau at which
    the step response first reaches 63.2 % (t counts from the step)."""
    y = np.asarray(y) / target
    return 1.0 / (2 * math.pi * t[np.argmax(y >= 1 - math.exp(-1))])


def _plant(robot, **gain_changes):
    plant = Plant(robot, PlantEffects(friction=False, curvature_noise=0.0))
    q0 = robot.ik_guess(np.array([0.0, -0.55]))
    plant.reset(q0)
    if gain_changes:
        plant.gains = plant.gains.replace(**gain_changes)
        plant._in[plant.layout.inputs["gains"]] = plant.gains.vector()
    return plant, q0


def test_position_loop_step_bandwidth(robot):
    plant, q0 = _plant(robot)
    act = robot.actuated
    s0 = q0[act]
    step = np.array([1e-4, 0.0])
    y, t = [], []
    z = np.zeros(2)
    for _ in range(400):
        plant.step(s0 + step, z, z)
        y.append(plant.q[act[0]] - s0[0])
        t.append(plant.t)
    bw = _rise_bandwidth(np.array(t), y, step[0])
    target = Bandwidths().position
    assert target / 1.5 < bw < target * 1.5
    assert abs(y[-1] - step[0]) < 0.05 * step[0]


def test_velocity_loop_step_bandwidth(robot):
    plant, q0 = _plant(robot, Kpp=(0.0, 0.0))
    act = robot.actuated
    v = np.array([0.01, 0.0])
    y, t = [], []
    z = np.zeros(2)
    for _ in range(200):
        plant.step(q0[act], v, z)
        y.append(plant.qd[act[0]])
        t.append(plant.t)
    bw = _rise_bandwidth(np.array(t), y, v[0])
    target = Bandwidths().velocity
    assert target / 1.5 < bw < target * 1.5


def test_current_loop_step_bandwidth(robot):
    plant, q0 = _plant(robot, Kpp=(0.0, 0.0), Kpv=(0.0, 0.0), Kiv=(0.0, 0.0))
    act = robot.actuated
    i_ref = np.array([0.5, 0.0])
    z = np.zeros(2)
    cur = []
    for _ in range(6):
        plant.step(q0[act], z, i_ref)
        cur.append(plant.currents[0])
    # discrete first order: i_1 / i_ref = 1 - p, p = exp(-2 pi f Ts)
    p = 1 - cur[0] / i_ref[0]
    bw = -math.log(p) / (2 * math.pi * plant.effects.sample_time)
    target = Bandwidths().current
    assert target / 1.5 < bw < target * 1.5
    assert abs(cur[-1] - i_ref[0]) < 0.02 * i_ref[0]


def test_kalman_tracks_a_ramp_from_quantised_encoder():
    kf = SingleDofKalman(KalmanOptions())
    x = kf.initial_state(0.0)
    ts = kf.options.sample_time
    est = []
    for k in range(2000):
        z = np.round(0.3 * k * ts / 1e-6) * 1e-6
        x = kf.step(x, z)
        est.append(x[1])
    assert abs(np.mean(est[-500:]) - 0.3) < 1e-3
    assert 100 < kf.bandwidth() < 300


def _run(robot, method, effects):
    res = solved(method).result
    plant = Plant(robot, effects, seed=0)
    plant.reset(res.q[0])
    act = robot.actuated
    e = np.zeros(res.t.size)
    for k in range(res.t.size):
        e[k] = np.linalg.norm(plant.sample.r_true - res.r_desired[k])
        plant.step(res.q[k, act], res.qd[k, act], res.u[k])
    return e


def test_exact_feedforward_in_process_beats_rigid(robot):
    # v_max = 60 V: the reference line needs 49.3 V on motor 1 (see the next test)
    eff = PlantEffects(v_max=60.0)
    e_exact = _run(robot, "exact", eff)
    e_rigid = _run(robot, "rigid", eff)
    assert e_exact.max() < 0.5e-3
    assert e_rigid.max() > 20 * e_exact.max()


def test_default_supply_is_the_models_and_carries_the_reference_line(robot):
    from flexinv.client.rig_checks import voltage_margin

    # the revised rig: a 72 V supply and R, L from the model file's drives block
    eff = PlantEffects().for_model(robot)
    assert (eff.v_max, eff.R, eff.L) == (robot.limits["voltage"], *(robot.drives[k][0]
                                                                    for k in ("R", "L")))
    assert eff.v_max == 72.0
    res = solved("exact").result
    vm = voltage_margin(res, robot, PlantEffects().to_dict())
    # the reference line needs about 49.3 V on motor 1 (kF s1' = 48.9 V at 1.63 m/s):
    # above the old 48 V supply, well within the revised 72 V
    assert 48.0 < vm["peak_V"][0] < 51.0 and vm["margin"] > 20.0
    assert vm == voltage_margin(res, robot, eff.to_dict())

"""Forward dynamics of the plant: energy, constraint drift, friction, prescribed motion."""

from __future__ import annotations

import numpy as np
import pytest
from plant_helpers import solved

from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.plant import Plant, simulate_prescribed
from flexinv.solvers.model import load_model


def test_energy_conserved_and_no_drift_over_10s():
    model = load_model(overrides={"zeta": 0})
    plant = Plant(model, PlantEffects.ideal(), cascade=False)
    q0 = model.ik_guess(np.array([0.05, -0.5]))
    q0[0] = 2e-3
    plant.reset(q0, qd_i0=np.array([0.0, 0.02, 0.02]))
    E0 = sum(plant.energy())
    zero = np.zeros(model.n_u)
    worst_c, worst_e = 0.0, 0.0
    for k in range(20000):
        plant.step(zero, zero, zero)
        if k % 500 == 0:
            worst_c = max(worst_c, plant.constraint_residual())
            worst_e = max(worst_e, abs(sum(plant.energy()) - E0) / E0)
    worst_c = max(worst_c, plant.constraint_residual())
    worst_e = max(worst_e, abs(sum(plant.energy()) - E0) / E0)
    assert plant.t == pytest.approx(10.0)
    assert worst_e < 1e-6
    assert worst_c < 1e-9
    assert abs(plant.q[0]) > 1e-4  # it really vibrated


@pytest.mark.parametrize("current", [0.5, -0.5])
def test_friction_terminal_velocity(cart, current):
    eff = PlantEffects.ideal(friction=True)
    plant = Plant(cart, eff, cascade=False)
    plant.reset(np.zeros(cart.n_q))
    kF = float(cart.B_const[cart.actuated[0], 0])
    z = np.zeros(1)
    v = []
    for _ in range(8000):  # 4 s, time constant m / dv = 0.4 s
        plant.step(z, z, np.array([current]))
        v.append(plant.qd[cart.actuated[0]])
    v_end = np.mean(v[-2000:])  # mean over the beam's vibration
    act = plant.effects.actuators[0]  # a slider's: the reference rig's 3 N, 5 N s/m
    expected = np.sign(current) * (kF * abs(current) - act.coulomb) / act.viscous
    assert v_end == pytest.approx(expected, rel=0.02)


def test_friction_holds_below_breakaway(cart):
    plant = Plant(cart, PlantEffects.ideal(friction=True), cascade=False)
    plant.reset(np.zeros(cart.n_q))
    z = np.zeros(1)
    for _ in range(2000):
        plant.step(z, z, np.array([0.1]))  # 2 N < Fc = 3 N
    assert abs(plant.qd[cart.actuated[0]]) < 2e-3


def test_prescribed_actuator_motion_reproduces_planned_deflection(robot):
    res = solved("exact").result
    act = robot.actuated
    q = simulate_prescribed(robot, res.t, res.qdd[:, act], res.q[0], res.qd[0])
    err_s = np.abs(q[:, act] - res.q[:, act]).max()
    err_e = np.abs(q[:, 0] - res.q[:, 0]).max()
    assert np.abs(res.q[:, 0]).max() > 1e-3  # the motion really bends the link
    assert err_s < 1e-5
    assert err_e < 0.02 * np.abs(res.q[:, 0]).max()


def test_payload_lowers_the_simulated_model_only(robot):
    plant = Plant(robot, PlantEffects(payload=0.4))
    assert plant.model.payload == 0.4 and plant.nominal.payload == 0.0
    assert plant.model.constants["de"] == pytest.approx(robot.constants["de"])

"""Plant-only effects per actuator, from the model document: the defaults of each joint kind
(a slider's are the reference rig's), a document's own values, the values given for all,
and the documents' robots on the simulated rig with their default effects."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import zenoh

from flexinv.client.rig_loop import simulate
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import spawned_sim, stream
from flexinv.plant_sim.effects import ActuatorEffects, PlantEffects
from flexinv.plant_sim.plant import Plant
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import load_model, model_document
from flexinv.solvers.tasks import solve_task
from flexinv.zenoh_config import zenoh_config

ARM_LINE = {"kind": "line", "start": [0.45, 0.0], "end": [0.42, 0.06], "t_start": 0.1,
            "duration": 0.3}
FIVE_BAR_LINE = {"kind": "line", "start": [0.25, 0.55], "end": [0.32, 0.48], "t_start": 1.0,
                 "duration": 0.5, "profile": "poly7"}
#: e_max of the arm's line on the simulated rig with its default effects [m]: the elbow's
#: drive is designed on the elbow's effective inertia at rest, 2.4e-4 kg m^2 (the flexible
#: forearm clamped to it moves little mass at once), so it takes up the joint friction the
#: feedforward does not know slowly (measured 4.6 mm, 4.2 mrad at the elbow; 0.39 mm
#: without friction)
ARM_E_MAX = 1e-2
#: ... of the five-bar's line (measured 0.045 mm)
FIVE_BAR_E_MAX = 2e-4


def _task(model, trajectory):
    return {"schema": "flexinv.task/1", "model": model, "method": "exact",
            "trajectory": trajectory, "horizon": "auto", "sample_time": 0.0005}


def _arm_doc(name="my_arm"):
    doc = model_document("two_link_arm")
    doc["name"] = name
    return doc


def test_a_slider_keeps_the_reference_rigs_effects():
    for name in ("flexible_parallel_robot", "parallel_robot_mechanism", "cart_flexible_beam"):
        model = load_model(name)
        eff = PlantEffects().for_model(model)
        assert [a["joint"] for a in model.actuators] == ["prismatic"] * model.n_u
        assert eff.actuators == (ActuatorEffects(3.0, 5.0, 1e-3, 1e-6, 1e-2),) * model.n_u


def test_a_revolute_joint_takes_defaults_in_its_own_units():
    """Coulomb friction 1/60 of the peak torque (torque constant x current limit), viscous
    friction equal to it at 0.6 rad/s, a 22-bit encoder, rest below 1e-2 rad/s."""
    model = load_model("two_link_arm")
    assert [a["joint"] for a in model.actuators] == ["revolute", "revolute"]
    eff = PlantEffects().for_model(model)
    for a, k_t in zip(eff.actuators, (2.0, 1.0), strict=True):  # N m/A, 6 A limit
        assert a.coulomb == pytest.approx(k_t * 6.0 / 60.0, rel=1e-15)
        assert a.viscous == pytest.approx(a.coulomb / 0.6, rel=1e-15)
        assert a.encoder_resolution == pytest.approx(2 * math.pi / 4194304, rel=1e-15)
        assert a.rest_speed == 1e-2 and a.coulomb_velocity is None


def test_the_smoothing_velocity_is_resolved_by_the_integration():
    """Left open, the smoothing velocity of a revolute joint's Coulomb friction is the
    smallest whose stiffness Fc / (v_eps m) the RK4 step h resolves (h Fc / (v_eps m) =
    0.25), m the joint's effective inertia at the reset pose; a given one is kept."""
    model = load_model("two_link_arm")
    q0 = solve_task(_task({"name": "two_link_arm"}, ARM_LINE)).result.q[0]
    plant = Plant(model, PlantEffects(), seed=0)
    plant.reset(q0)
    # the effective inertia independently: M^-1 of the forward minimal form at rest
    from flexinv.solvers.forward_model import forward_model

    fm = forward_model(model)
    m_eff = []
    for j in range(2):
        u = np.zeros(2)
        u[j] = 1.0
        dd = (np.array(fm.dynamics(plant.q, np.zeros(fm.n_i), u, np.zeros(model.n_q))[1])
              - np.array(fm.dynamics(plant.q, np.zeros(fm.n_i), 0 * u,
                                     np.zeros(model.n_q))[1])).ravel()
        m_eff.append(float(model.B_const[model.actuated[j], j]) / dd[model.actuated[j]])
    h = 5e-4 / 3
    want = [max(1e-3, a.coulomb * h / (0.25 * m))
            for a, m in zip(plant.effects.actuators, m_eff, strict=True)]
    assert plant.coulomb_velocity == pytest.approx(want, rel=1e-9)
    assert plant.coulomb_velocity[1] > 1e-3  # the elbow's is derived, not the floor
    given = Plant(model, PlantEffects(v_eps=0.05), seed=0)
    given.reset(q0)
    assert given.coulomb_velocity.tolist() == [0.05, 0.05]


def test_the_documents_effects_per_actuator_and_the_values_given_for_all():
    doc = _arm_doc()
    doc["parameters"]["fc_elbow"] = 0.02
    acts = doc["mechanism"]["actuators"]
    acts[1]["effects"] = {"coulomb": "fc_elbow", "viscous": 0.01, "coulomb_velocity": 0.2,
                          "encoder_resolution": 1e-5, "rest_speed": 0.05}
    model = load_model(doc)
    a1, a2 = PlantEffects().for_model(model).actuators
    assert a2 == ActuatorEffects(0.02, 0.01, 0.2, 1e-5, 0.05)
    assert a1.coulomb == pytest.approx(0.2) and a1.encoder_resolution < 2e-6  # defaults
    over = load_model(doc, {"fc_elbow": 0.03})
    assert PlantEffects().for_model(over).actuators[1].coulomb == 0.03  # a parameter
    b1, b2 = PlantEffects(Fc=0.5, encoder_resolution=0.0).for_model(model).actuators
    assert (b1.coulomb, b2.coulomb, b1.encoder_resolution, b2.encoder_resolution) == \
        (0.5, 0.5, 0.0, 0.0)
    assert b2.viscous == 0.01  # what is not given for all stays the document's


def test_flexinv_models_shows_each_actuators_effects_in_its_units(capsys):
    from flexinv.client.cli import main

    assert main(["models", "check", "two_link_arm", "--at", "0.45", "0.0"]) == 0
    arm = json.loads(capsys.readouterr().out)["plant_effects"]
    assert [(a["coordinate"], a["joint"], a["units"]["force"]) for a in arm] == \
        [("a1", "revolute", "N m"), ("a2", "revolute", "N m")]
    assert arm[1]["coulomb"] == pytest.approx(0.1)
    assert main(["models", "flexible_parallel_robot"]) == 0
    robot = json.loads(capsys.readouterr().out)["plant_effects"]
    assert [(a["coulomb"], a["viscous"], a["units"]["position"]) for a in robot] == \
        [(3.0, 5.0, "m")] * 2


@pytest.mark.parametrize("effects, where", [
    ({"friction": 1.0}, "/mechanism/actuators/0/effects/friction"),  # unknown field
    ({"coulomb": -0.1}, "/model/mechanism/actuators/0/effects/coulomb"),
    ({"coulomb_velocity": 0.0}, "/model/mechanism/actuators/0/effects/coulomb_velocity"),
    ({"rest_speed": "nope"}, "/model/mechanism/actuators/0/effects/rest_speed"),
])
def test_bad_actuator_effects_are_refused_naming_the_field(effects, where):
    doc = _arm_doc()
    doc["mechanism"]["actuators"][0]["effects"] = effects
    with pytest.raises(FlexinvError) as err:
        load_model(doc)
    assert err.value.code == "invalid_task" and err.value.path == where


def test_the_arm_and_the_five_bar_run_on_the_rig_with_their_default_effects():
    """In process: with the reference rig's slider friction (3 N m) the arm's elbow ended in
    a fault; with each joint's own defaults both robots track their lines and end done."""
    arm = solve_task(_task({"name": "two_link_arm"}, ARM_LINE))
    rep = simulate(arm, seed=1)
    assert rep["complete"] and rep["rig_state"] == "done" and rep["fault"] is None
    assert rep["e_max"] < ARM_E_MAX
    five = solve_task(_task({"name": "five_bar_flexible"}, FIVE_BAR_LINE))
    rep5 = simulate(five, seed=1)
    assert rep5["complete"] and rep5["rig_state"] == "done" and rep5["fault"] is None
    assert rep5["e_max"] < FIVE_BAR_E_MAX


@pytest.mark.slow
def test_the_arm_runs_on_the_lockstep_node_and_through_the_cli_with_default_effects(tmp_path):
    """``flexinv sim`` (lockstep) builds the plant of the arm's inline document with its
    default effects; ``flexinv rig --sim lockstep --models DIR`` the same for a served
    document; the two runs equal the in-process one."""
    doc = _arm_doc()
    st = solve_task(_task({"document": doc}, ARM_LINE))
    in_process = simulate(st, seed=1)
    with spawned_sim("t_eff", "lockstep") as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            rec = stream(st.result, st.model, "t_eff", session=session, reset=True, seed=1)
    rep = report(rec, st.result, st.model)
    assert rep["complete"] and rep["rig_state"] == "done" and rep["underruns"] == 0
    assert rep["e_max"] == pytest.approx(in_process["e_max"], rel=1e-9)
    shown = rec.status["actuator_effects"]  # as the node applied them, in rad and N m
    plant = Plant(st.model, PlantEffects(), seed=1)
    plant.reset(st.result.q[0])
    assert [a["coulomb_velocity"] for a in shown] == plant.coulomb_velocity.tolist()
    assert [a["units"]["position"] for a in shown] == ["rad", "rad"]
    assert rep["e_max"] < ARM_E_MAX

    models = tmp_path / "models"
    models.mkdir()
    (models / "my_arm.json").write_text(json.dumps(doc))
    (tmp_path / "task.json").write_text(json.dumps(_task({"name": "my_arm"}, ARM_LINE)))
    cli = [sys.executable, "-m", "flexinv.client.cli", "-q"]
    res, out = tmp_path / "res.json", tmp_path / "rep.json"
    subprocess.run(cli + ["solve", str(tmp_path / "task.json"), "--models", str(models),
                          "-o", str(res)], check=True, timeout=300)
    subprocess.run(cli + ["rig", str(res), "--models", str(models), "--rig", "t_eff_cli",
                          "--sim", "lockstep", "--seed", "1", "--report", str(out)],
                   check=True, timeout=300)
    cli_rep = json.loads(out.read_text())
    assert cli_rep["complete"] and cli_rep["rig_state"] == "done"
    assert cli_rep["e_max"] == pytest.approx(in_process["e_max"], rel=1e-9)


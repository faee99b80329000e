"""The finite-element plant (``plant_sim/fe_plant.py``), printed as a Markdown section.

* locked-slider first bending frequency of the FE rig (Exudyn ANCF cable, N elements)
  against the reduced model's sqrt(ke / m_e), nominal and with the 0.4 kg payload;
* e_max / e_rms of the exact and the rigid feedforward of the reference line on the FE rig
  with the sliders prescribed exactly from the result (ideal actuators), by element count
  and axial stiffness, and the same on the reduced model (``simulate_prescribed``, the
  sliders' accelerations prescribed) for comparison;
* the FE rig with the drives (the reduced plant's effects, v_max = 60 V): e_max in
  process, and its speed as a multiple of real time: prescribed run, the step interface
  in process, and lockstep over Zenoh (``flexinv sim --plant fe``), 8 elements;
* the model option ``geometric_stiffening``: the exact feedforward of the reference line
  (and of the same line in 1 s and 2 s) with and without it, on the FE rig with the
  sliders prescribed and with its drives (the model's 72 V), the change of the
  feedforward, and the zero-dynamics eigenvalues at the rest poses.

Run: ``.venv/bin/python benchmarks/fe_plant.py [--quick]``. Timings depend on the
machine's load; nothing here is asserted (tests/plant/test_fe_plant.py asserts).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import zenoh
from _common import machine, progress, table, timed

from flexinv.client.experiments import line_task
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import spawned_sim, stream
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.fe_plant import (
    FEOptions,
    FEPlant,
    locked_slider_frequencies,
    simulate_prescribed_fe,
)
from flexinv.plant_sim.plant import Plant, simulate_prescribed
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.tasks import solve_task
from flexinv.solvers.zero_dynamics import zero_dynamics
from flexinv.zenoh_config import zenoh_config

STIFF = {"geometric_stiffening": True}


def stepped(plant, res) -> tuple[float, float]:
    """(e_max [m], speed as a multiple of real time) of the result streamed in process."""
    act = [res.names["q"].index(n) for n in res.names["actuated"]]
    plant.reset(res.q[0])
    r = np.empty((res.t.size - 1, 2))
    t0 = time.perf_counter()
    for k in range(res.t.size - 1):
        r[k] = plant.step(res.q[k, act], res.qd[k, act], res.u[k]).r_true
    wall = time.perf_counter() - t0
    e = np.linalg.norm(r - res.r_desired[1:], axis=1)
    return float(e.max()), float((res.t[-1] - res.t[0]) / wall)


def _line(duration: float, stiffening: bool):
    doc = line_task("exact")
    doc["trajectory"]["duration"] = duration
    doc["horizon"] = "auto"
    if stiffening:
        doc["model"]["options"] = STIFF
    return solve_task(doc)


def frozen_eigenvalues(model, st, k: int) -> np.ndarray:
    """Eigenvalues [1/s] of the internal dynamics linearized along the exact solution at
    sample k (frozen time: x_i' = F(x_i; r_d, r_d', r_d'') with r_d and its derivatives
    held at t_k); at a rest pose they are the zero dynamics' (the paper, Eq. 26)."""
    import casadi as ca

    from flexinv.solvers.inverse_model import assemble_coordinates
    from flexinv.solvers.trajectories import trajectory_from_document

    inv = InverseModel(model, 1.0)
    res = st.result
    ind, dep = list(inv.partition.independent), list(inv.partition.dependent)
    qi, qdep, qdi = (ca.SX.sym(n, m) for n, m in (("qi", len(ind)), ("qdep", len(dep)),
                                                   ("qdi", len(ind))))
    rd, rd1, rd2 = (ca.SX.sym(n, model.n_r) for n in ("rd", "rd1", "rd2"))
    qa = assemble_coordinates(inv.partition, qi, qdep)
    qd = inv.velocity(qa, qdi, rd1)
    F = ca.vertcat(qdi, inv.accel_minimal(qa, qd, rd2)[ind])
    g = inv.residual(qa, rd)
    xi = ca.vertcat(qi, qdi)
    jac = ca.Function("frozen", [qi, qdep, qdi, rd, rd1, rd2],
                      [ca.jacobian(F, xi), ca.jacobian(F, qdep), ca.jacobian(g, qi),
                       ca.jacobian(g, qdep)])
    traj = trajectory_from_document(st.task["trajectory"], model.n_r)
    r0, r1, r2 = traj.evaluate(float(res.t[k]), 2)[:, 0, :]
    q = res.q[k]
    Fx, Fd, gi, gd = (np.array(m) for m in jac(q[ind], q[dep], res.qd[k, ind], r0, r1, r2))
    A = Fx + Fd @ np.hstack([-np.linalg.solve(gd, gi), np.zeros((len(dep), len(ind)))])
    return np.sort_complex(np.linalg.eigvals(A))


def stiffening_section() -> str:
    """The Markdown of the geometric-stiffening figures."""
    progress("fe_plant: geometric stiffening")
    rows, fig = [], {}
    for duration in (0.5, 1.0, 2.0):
        lin, stf = _line(duration, False), _line(duration, True)
        a, b = lin.result, stf.result
        e = {}
        for label, st in (("linear", lin), ("stiff", stf)):
            run = simulate_prescribed_fe(lin.model, st.result, FEOptions(elements=8))
            e[label] = run.tracking_error(st.result.r_desired)["e_max"]
        fig[duration] = {"e": e, "ds": float(np.abs(b.q[:, 1:3] - a.q[:, 1:3]).max()),
                         "du": float(np.abs(b.u - a.u).max())}
        rows.append([f"{duration:g}", f"{np.abs(a.u).max():.4g}",
                     f"{np.abs(b.u - a.u).max():.3g}",
                     f"{np.abs(b.q[:, 1:3] - a.q[:, 1:3]).max():.3g}",
                     f"{np.abs(b.q[:, 0] - a.q[:, 0]).max():.3g}",
                     f"{e['linear'] * 1e3:.3g}", f"{e['stiff'] * 1e3:.3g}"])
    lin, stf = _line(0.5, False), _line(0.5, True)
    drive_rows = []
    for label, st in (("linear", lin), ("geometric_stiffening", stf)):
        e_fe, _ = stepped(FEPlant(st.model, PlantEffects()), st.result)
        e_red, _ = stepped(Plant(st.model, PlantEffects()), st.result)
        drive_rows.append([label, f"{e_fe * 1e3:.4f}", f"{e_red * 1e3:.4f}"])
        fig["drives", label] = e_fe
    zd_rows = []
    for w in (1.0, 0.9625):
        ev = [np.sort_complex(zero_dynamics(InverseModel(st.model, w),
                                            np.array([0.0, -0.55])).eigenvalues)
              for st in (lin, stf)]
        zd_rows.append([f"{w:g}", ", ".join(f"{z:.6g}" for z in ev[0]),
                        ", ".join(f"{z:.6g}" for z in ev[1]),
                        f"{np.abs(ev[1] - ev[0]).max():.2g}"])
    acc = np.linalg.norm(lin.result.qdd[:, lin.model.actuated], axis=1)
    frozen_rows = []
    for label, k in (("start of the horizon (rest)", 0),
                     ("peak slider acceleration", int(np.argmax(acc)))):
        ev = [frozen_eigenvalues(st.model, st, k) for st in (lin, stf)]
        frozen_rows.append([label, f"{lin.result.t[k]:.4f}",
                            ", ".join(f"{z:.6g}" for z in ev[0]),
                            ", ".join(f"{z:.6g}" for z in ev[1])])
    out = ["### Geometric stiffening (model option `geometric_stiffening`)\n",
           "The exact feedforward of the reference line (0.2 m diagonal, poly7) in the "
           "duration given, horizon auto, with the linear model and with the option; the FE "
           "rig (8 elements) with the sliders prescribed from each result.\n",
           table(["duration [s]", "max |u| [A]", "max |du| [A]", "max |ds| [m]",
                  "max |dqe| [m]", "FE e_max, linear [mm]", "FE e_max, option [mm]"], rows)
           + "\n",
           "With the drives (cascade, friction, electrics at the model's 72 V supply; the "
           "reference line in 0.5 s), e_max of the exact feedforward:\n",
           table(["model", "FE plant (8 elements) [mm]",
                  "reduced plant of the same model [mm]"], drive_rows) + "\n",
           "Zero-dynamics eigenvalues at the rest pose (0, -0.55) [1/s]: the shortening is "
           "quadratic in qe and its loads vanish at rest, so they are the linear model's.\n",
           table(["w", "linear", "option", "max difference"], zd_rows) + "\n",
           "During the motion (the reference line in 0.5 s, w = 1), the internal dynamics "
           "linearized along the exact solution with r_d and its derivatives frozen at t: "
           "its eigenvalues [1/s] with the linear model and with the option.\n",
           table(["instant", "t [s]", "linear", "option"], frozen_rows) + "\n"]
    # the sliders' encoders (each actuator's own resolution: the effects' default is None)
    slow = fig[2.0]
    res = min(a.encoder_resolution for a in PlantEffects().for_model(lin.model).actuators)

    def verdict(ok: bool) -> str:
        return "holds" if ok else "fails"

    e_pre, e_drv = fig[0.5]["e"]["stiff"], fig["drives", "geometric_stiffening"]
    out += ["Targets (the reference line in 0.5 s, 8 elements): with the option, sliders "
            f"prescribed, e_max at most 0.02 mm: {e_pre * 1e3:.4f} mm ({verdict(e_pre <= 2e-5)}"
            f"; linear {fig[0.5]['e']['linear'] * 1e3:.4f} mm); with the drives at most "
            f"0.1 mm: {e_drv * 1e3:.4f} mm ({verdict(e_drv <= 1e-4)}). On the slow line (2 s) "
            f"the option moves the sliders' feedforward by at most {slow['ds'] * 1e6:.2f} um "
            f"and the currents by {slow['du'] * 1e6:.2f} uA, "
            + ("below" if slow["ds"] < res else "not below")
            + f" the encoder resolution of {res * 1e6:g} um (nothing measurable changes: "
            f"{verdict(slow['ds'] < res)}).\n"]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer element counts")
    ap.add_argument("--stiffening-only", action="store_true",
                    help="only the geometric-stiffening section")
    args = ap.parse_args()
    if args.stiffening_only:
        print(stiffening_section())
        return
    counts = (4, 8) if args.quick else (4, 8, 16, 32)
    host = machine()  # its load average at the start

    progress("fe_plant: solving the line tasks")
    exact, rigid = solve_task(line_task("exact")), solve_task(line_task("rigid"))
    model = exact.model
    q0 = model.ik_guess(np.array([0.0, -0.55]))

    progress("fe_plant: eigenfrequencies")
    freq_rows = []
    for payload in (0.0, 0.4):
        f_red = model.with_payload(payload).constants["f_bend_locked"]
        for n in counts:
            f = locked_slider_frequencies(model, q0, FEOptions(elements=n), payload=payload)
            freq_rows.append([f"{payload:g}", n, f"{f_red:.6f}", f"{f[0]:.6f}",
                              f"{(f[0] / f_red - 1) * 100:+.4f}", f"{f[1]:.2f}"])

    progress("fe_plant: prescribed runs")
    err_rows = []
    for label, st in (("exact", exact), ("rigid", rigid)):
        res = st.result
        # the reduced model with ideal actuators (the sliders' accelerations prescribed)
        q_red = simulate_prescribed(model, res.t, res.qdd[:, model.actuated], res.q[0])
        r_red = np.array([np.array(model.r(q, 1.0)).ravel() for q in q_red])
        e_red = np.linalg.norm(r_red - res.r_desired, axis=1)
        err_rows.append([label, "reduced model, simulated", "-",
                         f"{e_red.max() * 1e3:.3g}", f"{np.sqrt(np.mean(e_red**2)) * 1e3:.3g}"])
        variants = [(n, 1e7) for n in counts] + [(8, 1e6), (8, 1e8)]
        for n, ea in variants:
            run = simulate_prescribed_fe(model, res, FEOptions(elements=n, axial_stiffness=ea))
            e = run.tracking_error(res.r_desired)
            err_rows.append([label, f"FE, {n} elements", f"{ea:.0e}",
                             f"{e['e_max'] * 1e3:.4f}" if run.success else run.message,
                             f"{e['e_rms'] * 1e3:.4f}" if run.success else "-"])
    conv = [simulate_prescribed_fe(model, exact.result, FEOptions(steps_per_sample=k))
            for k in (1, 2, 4)]
    d = [float(np.abs(a.r - b.r).max()) for a, b in zip(conv, conv[1:], strict=False)]
    closure = max(float(conv[0].closure.max()), float(conv[0].joint_A.max()))

    progress("fe_plant: speed")
    wall_pre, _ = timed(lambda: simulate_prescribed_fe(model, exact.result), repeat=3)
    horizon = float(exact.result.t[-1] - exact.result.t[0])
    effects = PlantEffects(v_max=60.0)
    e_fe_drive, speed_step = stepped(FEPlant(model, effects), exact.result)
    e_red_drive, speed_red = stepped(Plant(model, effects), exact.result)
    with spawned_sim("bench_fe", "lockstep", effects={"v_max": 60.0},
                     sim_args=("--plant", "fe", "--elements", "8")) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as s:
            rep = report(stream(exact.result, model, "bench_fe", session=s, reset=True),
                         exact.result, model)

    print("## Finite-element plant (Exudyn)\n")
    print(f"Machine: {host}. The errors and frequencies are accuracies (the load does "
          "not change them); the multiples of real time are lower bounds under that load.\n")
    print("Link 2 as ANCF cable elements (`ObjectANCFCable2D`, a node at the joint L), "
          "link 1 rigid, sliders on the rail, revolute joints; bending damping "
          "d_K = (de / ke) EI; generalized-alpha (spectral radius 0.9), index-3 "
          "constraints, one step per 0.5 ms sample unless stated.\n")
    print("### Locked-slider bending frequency\n")
    print(table(["payload [kg]", "elements", "reduced sqrt(ke/m_e) [Hz]", "FE 1st [Hz]",
                 "FE / reduced - 1 [%]", "FE 2nd [Hz]"], freq_rows) + "\n")
    print("### Reference line, sliders prescribed from the result (ideal actuators)\n")
    print(table(["feedforward", "plant", "EA [N]", "e_max [mm]", "e_rms [mm]"], err_rows)
          + "\n")
    print(f"Time-step convergence (exact line, 8 elements): max |r(h) - r(h/2)| = "
          f"{d[0]:.3g} m, |r(h/2) - r(h/4)| = {d[1]:.3g} m (ratio {d[0] / d[1]:.2f}, "
          f"second order: 4); loop-closure residual over the run {closure:.2g} m.\n")
    print("### With the drives (cascade, friction, electrics, v_max = 60 V), exact line\n")
    print(table(["figure", "value"], [
        ["FE plant (8 elements): e_max [mm]", f"{e_fe_drive * 1e3:.4f}"],
        ["reduced plant: e_max [mm]", f"{e_red_drive * 1e3:.4f}"],
        ["FE prescribed run (8 elements), multiple of real time",
         f"{horizon / wall_pre:.1f}x"],
        ["FE plant step interface in process (8 elements), multiple of real time",
         f"{speed_step:.2f}x"],
        ["reduced plant step interface in process, multiple of real time",
         f"{speed_red:.1f}x"],
        ["FE plant lockstep over Zenoh (flexinv sim --plant fe), multiple of real time",
         f"{rep['timing']['speed_vs_realtime']:.2f}x"],
        ["FE plant lockstep over Zenoh: e_max [mm]", f"{rep['e_max'] * 1e3:.4f}"],
    ]) + "\n")
    print(stiffening_section())


if __name__ == "__main__":
    main()

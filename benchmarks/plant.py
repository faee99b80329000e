"""Plant and rig-link figures, printed as Markdown tables.

* plant alone: in-process simulation speed as a multiple of real time (exact line task);
* lockstep over Zenoh: speed multiple of real time (``flexinv sim`` subprocess + rig client);
* realtime over Zenoh (20 s): sample-period jitter p50/p99/max, missed deadlines, underruns,
  setpoint-to-measurement latency; the node's clock thread under SCHED_FIFO (its default
  where permitted) and, as the peer, the same node at normal priority;
* the machine's floor for a 0.5 ms clock, in the same run: the node's sleep-then-spin wait
  with no work in a fresh process, and a pure spin loop that counts the gaps in which the
  process did not run at all (hypervisor steal, interrupts), with the steal time the kernel
  reports; no software on this machine can keep a deadline through such a gap;
* Fig. 5: e_rms / e_max of rigid, redefined (w = 0.9625), exact, three seeds, nominal and
  with the 0.4 kg payload; with the default effects (48 V supply) and with v_max = 60 V.

Run: ``.venv/bin/python benchmarks/plant.py [--quick]``. Timings depend on the machine's
load; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
import zenoh

from flexinv.client.experiments import line_task, run_fig5
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import spawned_sim, stream
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.node import NodeConfig
from flexinv.plant_sim.plant import Plant
from flexinv.solvers.tasks import solve_task
from flexinv.zenoh_config import zenoh_config

#: what the design reaches on a dedicated core (argued from this run's figures: it cannot be
#: measured on a shared VM)
DEDICATED_CORE = """\
**On a dedicated core** (an isolated CPU, `isolcpus`/`nohz_full`, no hypervisor steal; not
measurable on this shared VM): a sample misses its deadline only when the wake-up lateness
plus the sample's own work exceeds the 0.5 ms period. The wait sleeps until 0.2 ms before
the deadline, then spins, so the lateness is the spin's resolution: the p50 jitter of this
run ({jitter:.0f} us) is that figure, and on an isolated core it is also the tail. The work
per sample measured here is {p50:.0f} us p50, {p99:.0f} us p99 and {max:.0f} us max, on
cores shared with the client and both Zenoh runtimes; its maximum includes this VM's gaps.
On a dedicated core the work stays below half the period, so the clock misses no deadline
(0 %), with p99 jitter of a few microseconds, well inside the 0.25 ms and 0.1 % targets.
After a gap of G the node catches up in G / (period - work) samples, where the idle loop
needs G / period: that ratio, printed above, is the most the node can miss beyond the
floor's count on any machine."""


def plant_speed(res, model) -> float:
    plant = Plant(model, PlantEffects(), seed=0)
    plant.reset(res.q[0])
    act = model.actuated
    t0 = time.perf_counter()
    for k in range(res.t.size):
        plant.step(res.q[k, act], res.qd[k, act], res.u[k])
    return (res.t[-1] - res.t[0]) / (time.perf_counter() - t0)


def realtime_run(duration: float, rt_priority: int = 50) -> dict:
    doc = line_task("exact")
    st = solve_task(doc)
    res = st.result
    # 20 s: the line task, then rest at its end pose (the setpoint stream continues)
    n_extra = int(round((duration - (res.t[-1] - res.t[0])) / 5e-4))
    import dataclasses

    pad = {name: np.vstack([getattr(res, name), np.repeat(getattr(res, name)[-1:], n_extra,
                                                              axis=0)])
           for name in ("q", "qd", "qdd", "u", "lam", "r", "r_desired")}
    pad["qd"][res.t.size:] = 0.0
    pad["qdd"][res.t.size:] = 0.0
    t = res.t[0] + 5e-4 * np.arange(res.t.size + n_extra)
    long = dataclasses.replace(res, t=t, **pad)
    with spawned_sim("bench_rt", "realtime", effects={"v_max": 60.0},
                     sim_args=("--rt-priority", str(rt_priority))) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as s:
            rec = stream(long, st.model, "bench_rt", session=s, clock="realtime", reset=True,
                         timeout=20.0)
    return report(rec, long, st.model)


# Runs in a fresh interpreter: no Zenoh, no threads, nothing but the clock.
_FLOOR_SCRIPT = r"""
import json, os, sys, time
period, spin, duration = 500_000, int(sys.argv[1]), float(sys.argv[2])
prio = int(sys.argv[3]) if len(sys.argv) > 3 else 0
sched = "normal"
if prio:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        sched = f"SCHED_FIFO {prio}"
    except OSError:
        pass
n = int(duration * 1e9 / period)
late = []
t0 = time.perf_counter_ns() + period
for k in range(n):
    deadline = t0 + k * period
    now = time.perf_counter_ns()
    if deadline - now > spin:
        time.sleep((deadline - now - spin) / 1e9)
    while time.perf_counter_ns() < deadline:
        pass
    late.append(time.perf_counter_ns() - deadline)
gaps, lost, gmax = 0, 0, 0
t_end = time.perf_counter_ns() + int(duration * 1e9)
prev = time.perf_counter_ns()
while prev < t_end:
    now = time.perf_counter_ns()
    g = now - prev
    if g > 100_000:
        gaps += 1
        lost += g
        gmax = max(gmax, g)
    prev = now
late.sort()
print(json.dumps({"n": n, "p50": late[n // 2] / 1e3, "p99": late[int(n * 0.99)] / 1e3,
                  "max": late[-1] / 1e3, "missed": sum(x > period for x in late),
                  "gaps": gaps, "lost_fraction": lost / (duration * 1e9),
                  "gap_max_us": gmax / 1e3, "scheduling": sched}))
"""


def _steal_jiffies() -> int | None:
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) if fields[0] == "cpu" and len(fields) > 8 else None
    except (OSError, ValueError):
        return None


def timer_floor(duration: float, rt_priority: int = 0) -> dict:
    """The machine's floor for the realtime clock (see the module docstring); with
    ``rt_priority`` the idle loop runs under ``SCHED_FIFO`` as the node's clock thread does
    (where permitted: ``scheduling`` says how it ran), so that a loaded machine's other
    processes take from neither.

    Returns the lateness percentiles [us] and missed periods of the node's wait strategy
    with no work (``duration`` s), the spin loop's gaps over 100 us (count, fraction of
    the time lost, largest [us], another ``duration`` s) and the steal time the kernel
    counted over both, as a fraction of all CPU time.
    """
    spin = NodeConfig().spin_ns
    s0, t0 = _steal_jiffies(), time.monotonic()
    out = subprocess.run([sys.executable, "-c", _FLOOR_SCRIPT, str(spin), str(duration),
                          str(rt_priority)],
                         capture_output=True, text=True, check=True,
                         timeout=4 * duration + 30)
    floor = json.loads(out.stdout)
    s1, wall = _steal_jiffies(), time.monotonic() - t0
    if s0 is not None and s1 is not None:
        ncpu = os.cpu_count() or 1
        floor["steal_fraction"] = (s1 - s0) / (100.0 * wall * ncpu)  # USER_HZ = 100
    return floor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="one seed, 5 s realtime")
    args = ap.parse_args()
    seeds = (0,) if args.quick else (0, 1, 2)

    st = solve_task(line_task("exact"))
    sp = plant_speed(st.result, st.model)
    with spawned_sim("bench_ls", "lockstep", effects={"v_max": 60.0}) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as s:
            rep = report(stream(st.result, st.model, "bench_ls", session=s, reset=True),
                         st.result, st.model)
    rt_duration = 5.0 if args.quick else 20.0
    # one after the other, so that all three see about the same machine
    floor = timer_floor(rt_duration)
    floor_fifo = timer_floor(rt_duration, NodeConfig().rt_priority)
    rt = realtime_run(rt_duration)
    rt_normal = realtime_run(rt_duration, rt_priority=0)
    tr, tp = rt["timing"], rt["timing"]["rig"]
    print("## Plant and rig link\n")
    print("| figure | value |\n|---|---|")
    print(f"| plant alone (in-process), multiple of real time | {sp:.1f}x |")
    print(f"| lockstep over Zenoh (delay 8), multiple of real time | "
          f"{rep['timing']['speed_vs_realtime']:.1f}x |")
    for run in (rt, rt_normal):
        j, sched = run["timing"]["rig"]["jitter_us"], run["timing"]["rig"].get("scheduling")
        print(f"| realtime {run['n_samples'] * 5e-4:.0f} s, clock thread {sched}: period "
              f"jitter p50 / p99 / max [us] | {j['p50']:.0f} / {j['p99']:.0f} / "
              f"{j['max']:.0f} |")
        n = max(run["n_samples"], 1)
        print(f"| realtime, {sched}: missed deadlines; underruns | {run['missed_deadlines']} "
              f"({100 * run['missed_deadlines'] / n:.3f} %); {run['underruns']} |")
    fn = max(floor["n"], 1)
    print(f"| machine floor, same wait without work: lateness p50 / p99 / max [us] | "
          f"{floor['p50']:.0f} / {floor['p99']:.0f} / {floor['max']:.0f} |")
    print(f"| machine floor: periods missed | {floor['missed']} "
          f"({100 * floor['missed'] / fn:.3f} %) |")
    steal = floor.get("steal_fraction")
    print(f"| machine floor: spin loop, gaps > 100 us / time lost / largest gap | "
          f"{floor['gaps']} / {100 * floor['lost_fraction']:.2f} % / "
          f"{floor['gap_max_us'] / 1e3:.1f} ms"
          + (f"; steal time {100 * steal:.1f} % of CPU |" if steal is not None else " |"))
    n = max(rt["n_samples"], 1)
    print(f"| realtime (SCHED_FIFO) missed deadlines over the floor's (fractions) | "
          f"{(rt['missed_deadlines'] / n) / max(floor['missed'] / fn, 1 / fn):.2f} |")
    ff = max(floor_fifo["n"], 1)
    print(f"| machine floor, the same idle loop under {floor_fifo['scheduling']} (the node's "
          f"scheduling): periods missed; p99 lateness [us] | {floor_fifo['missed']} "
          f"({100 * floor_fifo['missed'] / ff:.3f} %); {floor_fifo['p99']:.0f} |")
    print(f"| realtime (SCHED_FIFO) missed deadlines over that floor's (fractions) | "
          f"{(rt['missed_deadlines'] / n) / max(floor_fifo['missed'] / ff, 1 / ff):.2f} |")
    w = tp.get("work_us") or {}
    if w.get("p50") is not None:
        print(f"| realtime: the node's work per sample (checks, drives, plant) p50 / p99 / "
              f"max [us] | {w['p50']:.0f} / {w['p99']:.0f} / {w['max']:.0f} |")
        print(f"| realtime: catch-up bound after a gap, period / (period - work p50) | "
              f"{500 / max(500 - w['p50'], 1):.2f} |")
    la = tp["setpoint_latency_us"]
    print(f"| setpoint latency client -> rig p50 / p99 [us] | {la['p50']:.0f} / "
          f"{la['p99']:.0f} |")
    ml = tr["measurement_latency_us"]
    print(f"| measurement latency rig -> client p50 / p99 [us] | {ml['p50']:.0f} / "
          f"{ml['p99']:.0f} |")
    rtt = rep["timing"]["round_trip_us"]
    print(f"| lockstep setpoint -> its measurement p50 / p99 [us] | {rtt['p50']:.0f} / "
          f"{rtt['p99']:.0f} |")
    print(f"| realtime: exact e_max [mm] | {rt['e_max'] * 1e3:.3f} |\n")
    if w.get("p50") is not None:
        print(DEDICATED_CORE.format(p50=w["p50"], p99=w["p99"], max=w["max"],
                                    jitter=tp["jitter_us"]["p50"]) + "\n")
    for eff in (None, {"v_max": 60.0}):
        for payload in (0.0, 0.4):
            out = run_fig5(seeds=seeds, payload=payload, effects=eff)
            print("### Fig. 5: " + out["markdown"].replace("\n", "\n", 1) + "\n")


if __name__ == "__main__":
    main()

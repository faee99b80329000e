"""The rig-side streaming client: the names of its parts in one place.

* ``client/rig_checks.py``: the checks before any setpoint is sent (:func:`check_result`,
  :func:`check_start_pose`, :func:`voltage_margin`);
* ``client/rig_loop.py``: the :class:`Rig` protocol, the one loop (:func:`run_loop`), the
  in-process rig (:class:`PlantRig`) and :func:`simulate`;
* ``client/rig_stream.py``: the Zenoh proxy of a rig (:class:`ZenohRig`), :func:`stream`,
  :func:`control`, :func:`spawned_sim`;
* ``client/rig_report.py``: the run's record (:class:`RunRecord`), :func:`report`,
  :func:`plot_run`.

A run the rig ended in a safe hold or a fault is reported incomplete; a rig that falls
silent mid-stream is a lost link (``unavailable``).
"""

from __future__ import annotations

from flexinv.client.rig_checks import (
    POSE_TOLERANCE,
    POSITION_JUMP_TOL,
    REST_VELOCITY_TOL,
    VELOCITY_JUMP_TOL,
    check_result,
    check_start_pose,
    hold_stop_positions,
    voltage_margin,
)
from flexinv.client.rig_loop import SETPOINT_BATCH, PlantRig, Rig, run_loop, simulate
from flexinv.client.rig_report import RunRecord, aligned, plot_run, report
from flexinv.client.rig_stream import (
    DEFAULT_DELAY,
    ZenohRig,
    control,
    free_port,
    spawned_sim,
    stream,
)

__all__ = ["DEFAULT_DELAY", "POSE_TOLERANCE", "POSITION_JUMP_TOL", "REST_VELOCITY_TOL",
           "SETPOINT_BATCH", "VELOCITY_JUMP_TOL", "PlantRig", "Rig", "RunRecord", "ZenohRig",
           "aligned", "check_result", "check_start_pose", "control", "free_port",
           "hold_stop_positions", "plot_run", "report", "run_loop", "simulate",
           "spawned_sim", "stream", "voltage_margin"]

"""The plant node's realtime clock (``flexinv sim --clock realtime``).

The clock steps the rig at absolute 0.5 ms deadlines (``time.perf_counter_ns``: sleep
until ``spin_ns`` before the deadline, then spin) and takes setpoints from the buffer by
index. It starts with setpoint 0 (the trigger; until then the rig rests at the reset pose
and does not step, so a client's first batch cannot come late; no setpoint within
``stream_timeout`` is a lost stream), or at a stamped start (``start_at_ns``, rig clock:
the first deadline is ``delay`` samples before it, so that the sample applying setpoint 0
begins at the stamped instant; a setpoint 0 missing then is an underrun). During the run
the clock thread is scheduled ``SCHED_FIFO`` (``rt_priority``, where permitted), the
cyclic garbage collector waits, and setpoints reach the clock through a Zenoh FIFO channel
that Zenoh's threads fill without the GIL. A sample without its setpoint is an underrun
(the sequencer's hold setpoint); ``max_gap`` consecutive ones are a lost stream. A sample
whose computation ends after the next deadline is a missed deadline; the period jitter
(start minus deadline) is kept for the status.
"""

from __future__ import annotations

import gc
import logging
import os
import queue
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from flexinv.schemas import samples as S

if TYPE_CHECKING:
    from flexinv.plant_sim.node import PlantNode

log = logging.getLogger(__name__)


def setpoint_channel(session, key: str, size: int):
    """Subscribe ``key`` into a Zenoh FIFO channel of ``size`` messages.

    The channel is filled by Zenoh's own threads without the GIL; a Python callback would
    take the GIL for every message, and the clock thread would wait for it.
    """
    import zenoh

    return session.declare_subscriber(key, zenoh.handlers.FifoChannel(size))


def drain_channel(channel, take: Callable[[bytes, int], None]) -> None:
    """Hand every message waiting in ``channel`` (None: nothing) to ``take(data, t_rx_ns)``."""
    if channel is None:
        return
    while (sample := channel.try_recv()) is not None:
        take(sample.payload.to_bytes(), time.perf_counter_ns())


def enter_fifo(priority: int) -> tuple[int, os.sched_param] | None:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority``; returns the policy to
    restore afterwards, or None (priority 0, or not permitted: a warning)."""
    if priority == 0 or not hasattr(os, "sched_setscheduler"):
        return None
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning("realtime clock at normal priority: SCHED_FIFO %d not permitted (%s)",
                    priority, exc)
        return None
    return old


def run(node: PlantNode) -> None:
    """One realtime run of ``node`` (from ``start`` until the run is over)."""
    cfg, rig = node.config, node.rig
    # A cyclic collection of the older generations takes milliseconds, many sample
    # periods; the loop allocates only short-lived arrays that reference counting frees,
    # so the collector waits until the run is over.
    node._pending = [] if node._batch > 1 else None
    if not _await_first_setpoint(node):
        node._flush()
        node._pending = None
        return
    policy = enter_fifo(cfg.rt_priority)
    rig.scheduling = f"SCHED_FIFO {cfg.rt_priority}" if policy is not None else "normal"
    gc.disable()
    try:
        _loop(node)
    finally:
        gc.enable()
        if policy is not None:
            os.sched_setscheduler(0, *policy)
        node._flush()
        node._pending = None


def _await_first_setpoint(node: PlantNode) -> bool:
    """Wait until setpoint 0 is in the buffer (the trigger of the run).

    The rig is at rest until then, so its state does not change; the clock's deadlines
    count from the trigger, and the client's first batch cannot arrive late. Returns
    whether the clock has samples to run: the stream, or a safe hold (a ``stop``, or
    ``stream_timeout`` without a setpoint: the stream is lost). False when a command
    ended the run otherwise.
    """
    rig = node.rig
    t_end = time.monotonic() + rig.stream_timeout
    if rig.start_at_ns is not None:  # the stamped time is the trigger, not setpoint 0
        t_end += max(rig.start_at_ns - time.time_ns(), 0) / 1e9
    while node._running and rig.state == S.STATE_RUNNING:
        node._drain_setpoints()
        if rig.start_at_ns is not None:
            if time.time_ns() >= rig.first_sample_ns - 2 * int(rig.ts * 1e9):
                return True
        elif rig.next_index in rig.buffer:
            return True
        if time.monotonic() > t_end:
            rig.underruns += 1
            rig.enter_hold("setpoint stream lost")
            return True
        # a command ends the wait at once; setpoints are looked for every period
        try:
            node._take(node._inbox.get(timeout=rig.ts))
        except queue.Empty:
            pass
    return rig.active


def _loop(node: PlantNode) -> None:
    rig = node.rig
    period = int(round(rig.ts * 1e9))
    spin = node.config.spin_ns
    t0 = time.perf_counter_ns() + period
    if rig.start_at_ns is not None:  # the first deadline at the stamped time, rig clock
        t0 = time.perf_counter_ns() + (rig.first_sample_ns - time.time_ns())
    m0 = rig.plant.k
    while node._running and rig.active:
        deadline = t0 + (rig.plant.k - m0) * period
        node._drain()
        now = time.perf_counter_ns()
        if deadline - now > spin:
            time.sleep((deadline - now - spin) / 1e9)
        while True:
            now = time.perf_counter_ns()
            if now >= deadline:
                break
        node._drain()
        if not rig.active:
            return
        rig.jitter_us.append((time.perf_counter_ns() - deadline) / 1e3)
        rig.step(deadline)

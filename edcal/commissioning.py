"""Commissioning runs (``edcal run --torque-off``): the drives are found, configured and started,
never enabled; the controller only sends SYNC, reads the encoders, computes the pose and
publishes telemetry, so a user can move the robot by hand and watch the model follow.

The life cycle is the tracking run's (:meth:`rt_controller.lifecycle.RunLifecycle.watch`), with
a pose monitor in the place of the law and hardware that never sends a command frame.
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable

import numpy as np

from dualv.description import load_description
from edcal.bus_run import BusConnection, RealtimeHost
from host.rt_process import enter_realtime, leave_realtime
from rt_controller.hardware.base import JointScaling
from rt_controller.lifecycle import LifecycleOptions, RunLifecycle
from rt_controller.monitor import PoseMonitor
from rt_controller.telemetry.record import empty_records

UNTIL_STOPPED = 10**12  # cycles: "until Ctrl-C"


def run_torque_off(
    connection: BusConnection,
    robot: str | None,
    rate_hz: float,
    duration_s: float | None,
    telemetry=None,
    report: Callable[[np.ndarray, np.ndarray], None] | None = None,
    host: RealtimeHost = RealtimeHost(),
) -> dict:
    """Watch the robot over ``connection`` for ``duration_s`` (None: until stopped);
    ``report(pose, q)`` is called once a second."""
    desc = load_description(robot)
    records = telemetry.records if telemetry is not None else empty_records(4096)
    monitor = PoseMonitor(desc, rate_hz, records)
    buses = connection.open()
    hw = connection.hardware(buses, JointScaling.from_description(desc, connection.profile), rate_hz, lockstep=False, torque_off=True)
    every = max(1, int(rate_hz))
    commit = telemetry.commit if telemetry is not None else None

    def on_cycle(due: int, ri: int) -> None:
        if commit is not None:
            commit(due, ri)
        if report is not None and due % every == 0:
            report(records[ri]["pose"].copy(), records[ri]["q"].copy())

    options = LifecycleOptions(realtime=True, max_missing_feedback=max(10, int(0.05 * rate_hz)))
    life = RunLifecycle(hw, monitor, options, on_cycle=on_cycle, rate_hz=rate_hz)
    n = UNTIL_STOPPED if duration_s is None else max(1, int(round(duration_s * rate_hz)))
    t0 = time.perf_counter()
    rt = enter_realtime(cpu=host.cpu)
    try:
        rep = life.watch(n)
    finally:
        leave_realtime(rt)
        hw.close()
        for b in buses:
            b.shutdown()
    wall = time.perf_counter() - t0
    loop = life.loop
    stats = loop.stats.summary(rate_hz, wall)
    # the last cycle that ran (skipped deadlines at the end wrote no row)
    last = records[loop.last_row] if loop.last_row is not None else None
    return {
        "mode": "torque-off",
        "interface": connection.interface,
        "channel": connection.channel,
        "robot": desc.name,
        "stop_reason": rep.stop_reason,
        "errors": rep.errors,
        "samples": monitor.samples,
        "fk_failures": monitor.fk_failures,
        "pose": last["pose"].tolist() if last is not None else None,
        "pose_mm_deg": _mm_deg(last["pose"]) if last is not None else None,
        "q": last["q"].tolist() if last is not None else None,
        "pose_range_mm_deg": [_mm_deg(monitor.pose_min), _mm_deg(monitor.pose_max)] if monitor.samples else None,
        "command_frames_sent": hw.command_frames_sent,
        "rate_hz": stats["rate_hz"],
        "target_rate_hz": rate_hz,
        "feedback_missing": stats["feedback_missing"],
        "wall_s": wall,
        "pid": os.getpid(),
    }


def _mm_deg(pose) -> list[float]:
    return [float(pose[0]) * 1e3, float(pose[1]) * 1e3, math.degrees(float(pose[2]))]

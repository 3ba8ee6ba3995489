"""Commissioning runs (``edcal run --torque-off``): the drives are found, configured and started,
never enabled; the controller only sends SYNC, reads the encoders, computes the pose and
publishes telemetry, so a user can move the robot by hand and watch the model follow."""

from __future__ import annotations

import math
import os
import signal
import time
from typing import Callable

import numpy as np

from dualv.description import load_description
from drivers.cia402.errors import DriveError
from drivers.cia402.master import open_bus
from edcal.bus_run import _default_bus_kwargs, pdo_format_of
from rt_controller.hardware.base import JointScaling
from rt_controller.hardware.can import CanHardware
from rt_controller.monitor import PoseMonitor
from rt_controller.realtime import Phase, RealtimeLoop, warm_up_loop_kernels
from rt_controller.rt_process import enter_realtime, leave_realtime
from rt_controller.telemetry.record import empty_records

UNTIL_STOPPED = 10**12  # cycles: "until Ctrl-C"


def run_torque_off(
    interface: str,
    channel: str,
    robot: str | None,
    rate_hz: float,
    duration_s: float | None,
    telemetry=None,
    report: Callable[[np.ndarray, np.ndarray], None] | None = None,
    cpu: int | None = None,
    bus_kwargs: dict | None = None,
    discover_timeout_s: float = 10.0,
) -> dict:
    desc = load_description(robot)
    records = telemetry.records if telemetry is not None else empty_records(4096)
    monitor = PoseMonitor(desc, rate_hz, records)
    kwargs = _default_bus_kwargs(interface, True)
    kwargs.update(bus_kwargs or {})
    bus = open_bus(interface, channel, **kwargs)
    hw = CanHardware(bus, JointScaling.from_description(desc), rate_hz, lockstep=False, torque_off=True, discover_timeout_s=discover_timeout_s,
                     pdo_format=pdo_format_of(kwargs))
    every = max(1, int(rate_hz))
    commit = telemetry.commit if telemetry is not None else None

    def on_cycle(due: int, ri: int) -> None:
        if commit is not None:
            commit(due, ri)
        if report is not None and due % every == 0:
            report(records[ri]["pose"].copy(), records[ri]["q"].copy())

    loop = RealtimeLoop(hw, rate_hz, max_missing_feedback=max(10, int(0.05 * rate_hz)), on_cycle=on_cycle)
    previous = {s: signal.signal(s, lambda n, f: loop.request_stop(f"stopped by {signal.Signals(n).name}")) for s in (signal.SIGINT, signal.SIGTERM)}
    n = UNTIL_STOPPED if duration_s is None else max(1, int(round(duration_s * rate_hz)))
    rt = None
    stop_reason = "completed"
    errors: list[str] = []
    t0 = time.perf_counter()
    try:
        hw.configure()
        monitor.warm_up()
        warm_up_loop_kernels()
        hw.warm_up()
        # a first sample with the slow deadline: the loop starts from a complete feedback
        q, _ = hw.read()
        monitor.start_from(q)
        hw.enter_cyclic(max(0.7 / rate_hz, 70e-6))
        rt = enter_realtime(cpu=cpu)
        result = loop.run([Phase("monitor", monitor, n)])
        stop_reason = result.stop_reason
        if result.error is not None:
            errors.append(str(result.error))
    except DriveError as exc:
        stop_reason = f"{type(exc).__name__}: {exc}"
        errors.append(stop_reason)
    finally:
        if rt is not None:
            leave_realtime(rt)
        hw.deactivate()
        hw.close()
        bus.shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    wall = time.perf_counter() - t0
    stats = loop.stats.summary(rate_hz, wall)
    last = records[(loop.due - 1) % records.shape[0]] if loop.due else None
    return {
        "mode": "torque-off",
        "interface": interface,
        "channel": channel,
        "robot": desc.name,
        "stop_reason": stop_reason,
        "errors": errors,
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

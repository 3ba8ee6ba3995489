"""A run of the controller over a CAN bus (the emulator's or a real one), in lock-step or in
real time, through the whole life cycle (rt_controller.lifecycle)."""

from __future__ import annotations

import os
import time
from typing import Callable

from drivers.cia402.master import open_bus
from edcal.runs import prepare_run, result_record
from rt_controller.hardware.base import JointScaling
from rt_controller.hardware.can import CanHardware
from rt_controller.lifecycle import LifecycleOptions, RunLifecycle
from rt_controller.rt_process import enter_realtime, leave_realtime
from rt_controller.telemetry.record import empty_records

#: Rows of the telemetry ring the loop writes into when nothing publishes them.
RING_ROWS = 4096


def _default_bus_kwargs(interface: str, realtime: bool) -> dict:
    # On the user-space bus, spin before sleeping in recv: a wake-up costs 10-76 us here,
    # the whole period is 100 us.
    if interface == "uvcan":
        return {"busy_poll_us": 200.0}
    return {}


def run_over_bus(
    interface: str,
    channel: str,
    controller: str,
    scenario: str,
    duration_s: float,
    robot: str | None = None,
    controller_config: str | None = None,
    rate_hz: float | None = None,
    lockstep: bool = True,
    progress: Callable[[int, int], None] | None = None,
    bus_kwargs: dict | None = None,
    cpu: int | None = None,
    rt_priority: int | None = None,
    options: LifecycleOptions | None = None,
    telemetry=None,
    stop_holder: list | None = None,
    sync_watchdog_ms: float | None = None,
    discover_timeout_s: float = 10.0,
) -> dict:
    """Run one scenario over the bus. ``telemetry`` (optional) has ``records`` (the ring the
    loop writes into) and ``commit(cycle, row)``; ``stop_holder`` receives the lifecycle so a
    caller can request a stop."""
    run = prepare_run(controller, scenario, duration_s, robot, controller_config, rate_hz, keep_records=False)
    records = telemetry.records if telemetry is not None else empty_records(RING_ROWS)
    run.controller.records = records
    opts = options or LifecycleOptions()
    opts.realtime = not lockstep
    kwargs = _default_bus_kwargs(interface, opts.realtime)
    kwargs.update(bus_kwargs or {})
    bus = open_bus(interface, channel, **kwargs)
    periods = 10 if sync_watchdog_ms is None else max(1, int(round(sync_watchdog_ms * 1e-3 * run.config.rate_hz)))
    hw = CanHardware(bus, JointScaling.from_description(run.desc), run.config.rate_hz, lockstep=lockstep, sync_watchdog_periods=periods, discover_timeout_s=discover_timeout_s)
    n_total = run.trajectory.n_samples
    every = max(1, int(run.config.rate_hz // 2)) if opts.realtime else 500
    commit = telemetry.commit if telemetry is not None else None

    def on_cycle(due: int, ri: int) -> None:
        if commit is not None:
            commit(due, ri)
        if progress is not None and due % every == 0:
            progress(min(due, n_total), n_total)

    life = RunLifecycle(hw, run.controller, opts, on_cycle=on_cycle)
    if stop_holder is not None:
        stop_holder.append(life)
    # lock-step has no deadlines, but pinning still keeps the two processes off each other's CPU
    rt = enter_realtime(cpu=cpu, rt_priority=rt_priority) if (opts.realtime or cpu is not None) else None
    t0 = time.perf_counter()
    try:
        report = life.run()
    finally:
        if rt is not None:
            leave_realtime(rt)
        hw.close()
        bus.shutdown()
    wall = time.perf_counter() - t0
    extra = {
        "mode": "realtime" if opts.realtime else "lockstep",
        "interface": interface,
        "channel": channel,
        "phases": report.phases,
        "approach_s": report.approach_s,
        "idle_feedback_missing": report.idle_feedback_missing,
        "errors": report.errors,
        "drives_disabled": report.deactivated,
        "sync_watchdog_periods": periods,
        "total_wall_s": wall,
        "pid": os.getpid(),
    }
    if opts.realtime:
        timing = life.loop.stats.summary(run.config.rate_hz, report.track_wall_s)
        extra.update(timing)
        extra["rt_setup"] = rt.to_dict() if rt is not None else {}
        extra["master_counters"] = hw.master.counters.to_dict()
    tracked = report.phases.get("track", 0)
    result = result_record(run, tracked, report.track_wall_s, report.stop_reason, extra)
    if opts.realtime:
        result["rate_hz"] = extra["rate_hz"]  # achieved; target in target_rate_hz
    return result

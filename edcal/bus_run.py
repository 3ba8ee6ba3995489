"""A run of the controller over a CAN bus (the emulator's or a real one)."""

from __future__ import annotations

import signal
from typing import Callable

from drivers.cia402.errors import DriveError
from drivers.cia402.master import open_bus
from edcal.runs import prepare_run, result_record
from rt_controller.hardware.base import JointScaling
from rt_controller.hardware.can import CanHardware
from rt_controller.lockstep import run_lockstep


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
) -> dict:
    if not lockstep:
        from edcal.realtime_run import run_realtime_over_bus

        return run_realtime_over_bus(interface, channel, controller, scenario, duration_s, robot, controller_config, rate_hz, progress, bus_kwargs)
    run = prepare_run(controller, scenario, duration_s, robot, controller_config, rate_hz, keep_records=False)
    bus = open_bus(interface, channel, **(bus_kwargs or {}))
    hw = CanHardware(bus, JointScaling.from_description(run.desc), run.config.rate_hz, lockstep=True)
    stop = {"reason": None}

    def on_signal(signum, _frame):
        stop["reason"] = f"stopped by {signal.Signals(signum).name}"

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    cycles, wall, reason = 0, 0.0, "completed"
    try:
        hw.configure()
        hw.activate()
        outcome = run_lockstep(
            hw,
            run.controller,
            run.trajectory.n_samples,
            record_index=lambda k: 0,
            progress=(lambda k: progress(k, run.trajectory.n_samples)) if progress else None,
            should_stop=lambda: stop["reason"],
            progress_every=500,
        )
        cycles, wall, reason = outcome.cycles, outcome.wall_s, outcome.stop_reason
    except DriveError as exc:
        reason = f"{type(exc).__name__}: {exc}"
    finally:
        hw.deactivate()
        hw.close()
        bus.shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return result_record(run, cycles, wall, reason, {"mode": "lockstep", "interface": interface, "channel": channel})

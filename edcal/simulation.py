"""The in-process closed loop: the controller and the emulator's plant stepping together with
the bus's timeline and quantization, without a bus (``edcal simulate`` / ``edcal compare``)."""

from __future__ import annotations

from typing import Callable

from edcal.inprocess import InProcessHardware
from edcal.runs import PreparedRun, prepare_run, result_record
from plant_emulator.plant import Plant
from rt_controller.hardware.base import JointScaling
from rt_controller.lockstep import run_lockstep


def simulate(
    controller: str,
    scenario: str,
    duration_s: float,
    robot: str | None = None,
    controller_config: str | None = None,
    rate_hz: float | None = None,
    keep_records: bool = True,
    progress: Callable[[int, int], None] | None = None,
    plant_substeps: int = 1,
    overrides: dict | None = None,
) -> tuple[dict, PreparedRun]:
    """Run one scenario in process. Returns (result record, the prepared run with its records).

    ``progress(done, total)`` is called every few thousand cycles."""
    run = prepare_run(controller, scenario, duration_s, robot, controller_config, rate_hz, keep_records, overrides)
    plant = Plant(run.desc, scenario=scenario, cycle_period_s=run.config.period_s, substeps=plant_substeps)
    hw = InProcessHardware(plant, JointScaling.from_description(run.desc))
    index = None if keep_records else (lambda k: 0)
    outcome = run_lockstep(
        hw,
        run.controller,
        run.trajectory.n_samples,
        record_index=index,
        progress=(lambda k: progress(k, run.trajectory.n_samples)) if progress else None,
        should_stop=lambda: "the robot left its reachable workspace" if plant.failed else None,
    )
    result = result_record(run, outcome.cycles, outcome.wall_s, outcome.stop_reason, {"mode": "in-process"})
    return result, run

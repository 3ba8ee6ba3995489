"""The lock-step cycle loop: the one code path of the in-process simulation and of a lock-step
run over the bus (only the hardware interface differs).

Cycle k: ``hw.trigger()`` (SYNC k: the drives apply the command of cycle k-1 and sample),
``hw.read()`` (the samples of SYNC k), ``controller.update``, ``hw.write()`` (acts from SYNC
k+1 on), then ``controller.post`` (FK and criteria, off the command's path).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

from rt_controller import laws


@dataclass
class LoopOutcome:
    cycles: int  # cycles completed
    wall_s: float
    stop_reason: str  # "completed" or why the loop stopped early
    bad_feedback: int = 0


def run_lockstep(
    hw,
    controller,
    n_cycles: int,
    record_index: Callable[[int], int] | None = None,
    progress: Callable[[int], None] | None = None,
    progress_every: int = 2000,
    should_stop: Callable[[], str | None] | None = None,
    diverged_joint_error_rad: float = 0.5,
) -> LoopOutcome:
    """Run ``n_cycles`` cycles as fast as the hardware answers.

    ``record_index(k)`` maps a cycle to its telemetry row (default: row k); ``progress(k)`` is
    called every ``progress_every`` cycles; ``should_stop()`` returning a reason stops the loop
    early. A joint error beyond ``diverged_joint_error_rad`` stops it as diverged.
    """
    update = controller.update
    post = controller.post
    trigger = hw.trigger
    read = hw.read
    write = hw.write
    torque = controller.torque
    metrics = controller.metrics
    index = record_index or (lambda k: k)
    bad_feedback = 0
    reason = "completed"
    t0 = time.perf_counter()
    k = 0
    for k in range(n_cycles):
        trigger()
        q, q_dot = read()
        ri = index(k)
        status = update(k, q, q_dot, ri)
        write(torque)
        post(ri)
        if status == laws.STEP_BAD_FEEDBACK:
            bad_feedback += 1
        elif status == laws.STEP_FOLLOWING_ERROR:
            reason = f"following error at cycle {k}: a joint is more than {controller.config.following_error} rad from its desired position"
            k += 1
            break
        if (k + 1) % progress_every == 0:
            if progress is not None:
                progress(k + 1)
            if metrics[9] > diverged_joint_error_rad:  # tracking.M_MAX_ABS_E
                reason = f"diverged: a joint error exceeded {diverged_joint_error_rad} rad at cycle {k + 1}"
                k += 1
                break
            if should_stop is not None:
                why = should_stop()
                if why:
                    reason = why
                    k += 1
                    break
    else:
        k = n_cycles
    if progress is not None:
        progress(k)
    return LoopOutcome(cycles=k, wall_s=time.perf_counter() - t0, stop_reason=reason, bad_feedback=bad_feedback)

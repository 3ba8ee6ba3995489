"""One control cycle, and the one policy that decides, every cycle, whether the run goes on.

A cycle, whoever keeps time (the real-time loop, a lock-step run over the bus, the in-process
simulation): feedback (``hw.read``: SYNC, the drives' samples), the law
(``controller.update``), the command (``hw.write``: it acts from the next SYNC on, one
period of delay, docs/bus-protocol.md section 3), then what is off the command's path
(``controller.post``: FK, criteria). :class:`CycleStep` runs it and applies
:class:`SafetyLimits`; each way a run can end is a :class:`StopCondition`, decided here and
only here.

Missing feedback (a lost TPDO, a late drive): for up to ``predicted_cycles`` cycles in a row
the law runs on the joints predicted from the last complete sample (q + q_dot * elapsed,
q_dot held) with the adaptation held; beyond that the step stops computing from guesses and
sends the last command decaying by ``hold_decay`` per cycle, so a long gap releases the robot
smoothly instead of driving it open loop. After ``max_missing_feedback`` cycles in a row the
run stops. Using the stale positions instead would make the error grow with the desired
trajectory and the command with it: a kick when the feedback returns.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numba import njit

from rt_controller import laws
from rt_controller.config import MAX_FOLLOWING_ERROR_RAD
from rt_controller.controller import CycleController
from rt_controller.hardware.base import FeedbackMissing, HardwareError, HardwareInterface
from rt_controller.tracking import M_MAX_ABS_E


class StopCondition(enum.Enum):
    """Why a run ended before its last cycle."""

    REQUESTED = "requested"  # a signal, the caller: the robot may still be brought to rest
    NON_FINITE_COMMAND = "non-finite command"
    FOLLOWING_ERROR = "following error"
    DIVERGED = "diverged"
    FEEDBACK_MISSING = "feedback missing"
    HARDWARE_ERROR = "hardware error"


@dataclass(frozen=True)
class Stop:
    """A run's end: the condition, the sentence for the user, and the error behind it."""

    condition: StopCondition
    message: str
    error: Exception | None = None
    cycle_ran: bool = True  # whether the cycle that stopped the run sent its command

    @property
    def controlled(self) -> bool:
        """Whether the controller can still bring the robot to rest (hold and ramp down):
        only after a stop request; every other condition disables at once."""
        return self.condition is StopCondition.REQUESTED


@dataclass(frozen=True)
class SafetyLimits:
    """The per-cycle safety policy's numbers (the following-error limit is the controller's,
    ``limits.following_error`` of its configuration)."""

    max_missing_feedback: int = 10  # cycles in a row without feedback before the run stops
    predicted_cycles: int = 3  # of those, computed from predicted joints
    hold_decay: float = 0.9  # then: the last command, times this per cycle
    diverged_joint_error_rad: float = MAX_FOLLOWING_ERROR_RAD  # any joint error beyond this ends the run

    def __post_init__(self) -> None:
        if self.max_missing_feedback < 1:
            raise ValueError("max_missing_feedback must be >= 1")
        if self.predicted_cycles < 0:
            raise ValueError("predicted_cycles must be >= 0")
        if not 0.0 <= self.hold_decay < 1.0:
            raise ValueError("hold_decay must be in [0, 1): the held command must decay")
        if not self.diverged_joint_error_rad > 0:
            raise ValueError("diverged_joint_error_rad must be > 0")


@dataclass
class Phase:
    """A stretch of the run: a controller tracking its trajectory for ``n_cycles`` (cycle k
    of the phase uses desired row k), with an optional torque scale per cycle (the
    ramp-down), accumulating its criteria into ``metrics`` (default: the controller's)."""

    name: str
    controller: CycleController
    n_cycles: int
    torque_scale: Callable[[int], float] | None = None
    metrics: np.ndarray | None = field(default=None)


@njit(cache=True)
def predict_joints(q_last, q_dot_last, elapsed_s, q_out, q_dot_out):
    """Dead reckoning of the joints over a gap in the feedback."""
    for i in range(q_last.shape[0]):
        q_out[i] = q_last[i] + q_dot_last[i] * elapsed_s
        q_dot_out[i] = q_dot_last[i]


@njit(cache=True)
def scale_torque(torque, scale):
    for i in range(torque.shape[0]):
        torque[i] *= scale


def warm_up_step_kernels() -> None:
    """The step's own kernels, once, before the first deadline."""
    scale_torque(np.zeros(4), 1.0)
    predict_joints(np.zeros(4), np.zeros(4), 0.0, np.zeros(4), np.zeros(4))


class FeedbackCounters:
    """How often the feedback was missing (read by the loop's statistics)."""

    __slots__ = ("feedback_missing", "max_consecutive_missing", "bad_feedback")

    def __init__(self):
        self.feedback_missing = 0
        self.max_consecutive_missing = 0
        self.bad_feedback = 0  # cycles whose feedback held a non-finite value (zero command)


class CycleStep:
    """Runs one cycle of a phase on ``hw`` and applies the safety policy.

    :meth:`bind` a phase, then :meth:`run` each cycle. With ``timed``, ``t_feedback``,
    ``t_computed`` and ``t_commanded`` are the clock's readings of the cycle just run (feedback
    complete, command computed, command sent), for whoever keeps time.
    """

    def __init__(self, hw: HardwareInterface, limits: SafetyLimits, clock_ns: Callable[[], int], counters: FeedbackCounters,
                 timed: bool = True):
        self.hw = hw
        self.limits = limits
        self.clock_ns = clock_ns
        self.counters = counters
        self.timed = timed
        self._consecutive_missing = 0
        # The last complete feedback: the hardware's own arrays, which keep their values when
        # a read raises FeedbackMissing (the hardware contract), so nothing is copied per cycle.
        self._q_last = self._q_dot_last = None
        self._q_pred = np.zeros(4)
        self._q_dot_pred = np.zeros(4)
        self._t_last_ns = 0
        self._sent = np.zeros(4)  # the command sent last cycle (an array not written until then)
        self._held = np.zeros(4)  # the command held while the feedback is missing
        self.t_feedback = self.t_computed = self.t_commanded = 0
        self.phase: Phase | None = None

    def bind(self, phase: Phase) -> None:
        ctrl = phase.controller
        self.phase = phase
        self._ctrl = ctrl
        self._torque = ctrl.torque
        self._records = ctrl.records
        self._metrics = ctrl.metrics if phase.metrics is None else phase.metrics
        self._scale_of = phase.torque_scale
        self._diverged_rad = self.limits.diverged_joint_error_rad
        # bound per phase: the cycle's hot path makes no attribute look-ups for them
        self._read, self._write = self.hw.read, self.hw.write
        self._update, self._post = ctrl.update, ctrl.post

    def run(self, k: int, ri: int, t_sync: int) -> Stop | None:
        """Cycle ``k`` of the bound phase, its telemetry in row ``ri``, started at ``t_sync``
        [ns of the clock]. Returns None to go on, or why the run ends."""
        ctrl = self._ctrl
        holding = False
        try:
            q, q_dot = self._read()
            if self._consecutive_missing:
                ctrl.hold_adaptation(False)
                self._consecutive_missing = 0
            self._q_last = q
            self._q_dot_last = q_dot
            self._t_last_ns = t_sync
        except FeedbackMissing:
            counters = self.counters
            counters.feedback_missing += 1
            missing = self._consecutive_missing = self._consecutive_missing + 1
            if missing > counters.max_consecutive_missing:
                counters.max_consecutive_missing = missing
            if missing >= self.limits.max_missing_feedback:
                return Stop(StopCondition.FEEDBACK_MISSING, f"feedback missing for {missing} cycles in a row", cycle_ran=False)
            if self._q_last is not None:
                predict_joints(self._q_last, self._q_dot_last, (t_sync - self._t_last_ns) * 1e-9, self._q_pred, self._q_dot_pred)
                q, q_dot = self._q_pred, self._q_dot_pred
            else:
                q, q_dot = self.hw.held()
            holding = missing > self.limits.predicted_cycles
            if missing == self.limits.predicted_cycles + 1:
                self._held[:] = self._sent  # release from the last command actually sent
            ctrl.hold_adaptation(True)
        except HardwareError as exc:
            return Stop(StopCondition.HARDWARE_ERROR, str(exc), exc, cycle_ran=False)
        timed = self.timed
        if timed:
            self.t_feedback = self.clock_ns()
        torque = self._torque
        status = self._update(k, q, q_dot, ri)
        scale_of = self._scale_of
        if scale_of is not None:
            scale_torque(torque, scale_of(k))
        if holding:
            # no feedback for a while: release the last command, do not drive on guesses
            held = self._held
            held *= self.limits.hold_decay
            torque[:] = held
            self._records[ri]["torque"] = held
            if status == laws.STEP_FOLLOWING_ERROR:
                status = laws.STEP_OK  # judged on a guess: wait for real feedback
        if timed:
            self.t_computed = self.clock_ns()
        try:
            self._write(torque)
        except HardwareError as exc:
            return Stop(StopCondition.HARDWARE_ERROR, str(exc), exc)
        self._sent = torque
        if timed:
            self.t_commanded = self.clock_ns()
        metrics = self._metrics
        self._post(ri, metrics)
        if status == laws.STEP_OK:
            pass
        elif status == laws.STEP_BAD_FEEDBACK:
            self.counters.bad_feedback += 1
        elif status == laws.STEP_BAD_COMMAND:
            return Stop(StopCondition.NON_FINITE_COMMAND, "the control law produced a non-finite torque")
        elif status == laws.STEP_FOLLOWING_ERROR:  # only a control law (with a config) says this
            e = self._records[ri]["e"]
            j = int(np.argmax(np.abs(e)))
            return Stop(StopCondition.FOLLOWING_ERROR,
                        f"following error: joint {j + 1} is {abs(e[j]):.4f} rad from its desired position "
                        f"(limit {ctrl.config.following_error} rad) at cycle {k} of the {self.phase.name} phase")
        if metrics[M_MAX_ABS_E] > self._diverged_rad:
            return Stop(StopCondition.DIVERGED,
                        f"diverged: a joint error exceeded {self.limits.diverged_joint_error_rad} rad "
                        f"at cycle {k} of the {self.phase.name} phase")
        return None

"""The periodic real-time loop: keeps the control rate against the monotonic clock, with no
drift, and accounts for every cycle.

Cycle k is due at t0 + k T (absolute deadlines: a late cycle never shifts the ones after it).
The loop waits for the deadline by spinning on the clock (a sleep here overshoots by 30-180 us,
more than the whole period: DESIGN section 5), sends SYNC and collects the feedback
(``hw.read``), runs the law, sends the command (``hw.write``), then does the work that is not
on the command's path (FK, criteria, telemetry).

Overruns, as ros2_control handles them: a cycle that ends after the next deadline is an
overrun, counted; with the ``skip`` policy (default) the loop resumes at the next deadline
still ahead and the skipped cycles are counted as missed (the trajectory index follows time,
so the robot stays on schedule); with ``catch_up`` it runs the late cycles back to back. A
warning is printed at most once a second.

Missing feedback (a lost TPDO, a late drive): for up to ``PREDICTED_CYCLES`` cycles in a row
the law runs on the joints predicted from the last complete sample (q + q_dot * elapsed, q_dot
held) with the adaptation held; beyond that the loop stops computing from guesses and sends
the last command decaying by ``HOLD_DECAY`` per cycle, so a long gap releases the robot
smoothly instead of driving it open loop. Every such cycle is counted; after
``max_missing_feedback`` in a row the loop stops (a controlled stop by the caller). Using the
stale positions instead would make the error grow with the desired trajectory and the command
with it, a kick when the feedback returns.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numba import njit

from drivers.cia402.errors import DriveError, FeedbackTimeout
from rt_controller import laws

POLICIES = ("skip", "catch_up")
PREDICTED_CYCLES = 3  # missing-feedback cycles in a row computed from predicted joints
HOLD_DECAY = 0.9  # then: the last command, times this per cycle


@njit(cache=True)
def stamp_timing(records, ri, cycle, time_s, period_us, compute_us, latency_us):
    """The loop's part of the record: the global cycle number and time (the law wrote the
    cycle of its phase), and the timing."""
    rec = records[ri]
    rec.cycle = cycle
    rec.time = time_s
    rec.period_us = period_us
    rec.compute_us = compute_us
    rec.latency_us = latency_us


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


def warm_up_loop_kernels() -> None:
    """The loop's own kernels, once, before the first deadline."""
    from rt_controller.telemetry.record import empty_records

    stamp_timing(empty_records(1), 0, 0, 0.0, 0.0, 0.0, 0.0)
    scale_torque(np.zeros(4), 1.0)
    predict_joints(np.zeros(4), np.zeros(4), 0.0, np.zeros(4), np.zeros(4))


class CycleStats:
    """Per-cycle timing in preallocated arrays (the last ``capacity`` cycles) and counters."""

    def __init__(self, capacity: int):
        self.capacity = max(int(capacity), 1)
        self.period_ns = np.zeros(self.capacity, dtype=np.int64)  # SYNC k-1 -> SYNC k
        self.compute_ns = np.zeros(self.capacity, dtype=np.int64)  # feedback complete -> command computed
        self.feedback_ns = np.zeros(self.capacity, dtype=np.int64)  # SYNC sent -> feedback complete
        self.command_ns = np.zeros(self.capacity, dtype=np.int64)  # SYNC sent -> command sent
        self.busy_ns = np.zeros(self.capacity, dtype=np.int64)  # SYNC sent -> the cycle's work done
        self.n = 0
        self.cycles_due = 0  # deadlines that passed (run + missed)
        self.missed_deadlines = 0  # cycles that could not start on time and were skipped
        self.overruns = 0  # cycles whose work ran past the next deadline
        self.late_starts = 0  # cycles started more than half a period late
        self.feedback_missing = 0
        self.max_consecutive_missing = 0

    def add(self, period_ns: int, compute_ns: int, feedback_ns: int, command_ns: int) -> int:
        i = self.n % self.capacity
        self.period_ns[i] = period_ns
        self.compute_ns[i] = compute_ns
        self.feedback_ns[i] = feedback_ns
        self.command_ns[i] = command_ns
        self.n += 1
        return i

    @staticmethod
    def _percentiles(ns: np.ndarray) -> dict:
        if ns.size == 0:
            return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
        us = ns / 1e3
        p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
        return {"p50": float(p50), "p99": float(p99), "p999": float(p999), "max": float(us.max())}

    def summary(self, rate_hz: float, wall_s: float) -> dict:
        m = min(self.n, self.capacity)
        period = self.period_ns[:m][1:] if m > 1 else self.period_ns[:0]
        due = max(self.cycles_due, 1)
        return {
            "rate_hz": self.n / wall_s if wall_s > 0 else 0.0,
            "target_rate_hz": rate_hz,
            "cycles_run": self.n,
            "cycles_due": self.cycles_due,
            "deadline_miss_pct": 100.0 * (self.missed_deadlines + self.overruns) / due,
            "missed_deadlines": self.missed_deadlines,
            "overruns": self.overruns,
            "late_starts": self.late_starts,
            "feedback_missing": self.feedback_missing,
            "max_consecutive_feedback_missing": self.max_consecutive_missing,
            "period_us": self._percentiles(period),
            "compute_us": self._percentiles(self.compute_ns[:m]),
            "feedback_latency_us": self._percentiles(self.feedback_ns[:m]),
            "latency_us": self._percentiles(self.command_ns[:m]),
            "busy_us": self._percentiles(self.busy_ns[:m]),
        }


@dataclass
class Phase:
    """A stretch of the run: a controller tracking its trajectory for ``n_cycles`` (cycle k
    of the phase uses desired row k), with an optional torque scale per cycle (the
    ramp-down), accumulating its criteria into ``metrics`` (default: the controller's)."""

    name: str
    controller: object
    n_cycles: int
    torque_scale: Callable[[int], float] | None = None
    metrics: np.ndarray | None = None


@dataclass
class LoopResult:
    cycles: int = 0
    wall_s: float = 0.0
    stop_reason: str = "completed"
    error: Exception | None = None
    phase_cycles: dict = field(default_factory=dict)


class RealtimeLoop:
    """Runs phases on a hardware interface at ``rate_hz``. Each cycle's telemetry row is
    ``controller.records[cycle % len(records)]``; ``on_cycle(cycle, row)`` is told which."""

    def __init__(
        self,
        hw,
        rate_hz: float,
        policy: str = "skip",
        max_missing_feedback: int = 10,
        stats_capacity: int = 6_000_000,
        on_cycle: Callable[[int, int], None] | None = None,
        warn: Callable[[str], None] | None = None,
        clock_ns: Callable[[], int] = time.perf_counter_ns,
    ):
        if policy not in POLICIES:
            raise ValueError(f"overrun policy {policy!r}: choose one of {', '.join(POLICIES)}")
        if max_missing_feedback < 1:
            raise ValueError("max_missing_feedback must be >= 1")
        self.hw = hw
        self.rate_hz = float(rate_hz)
        self.period_ns = int(round(1e9 / rate_hz))
        self.policy = policy
        self.max_missing = max_missing_feedback
        self.stats = CycleStats(stats_capacity)
        self.on_cycle = on_cycle
        self.warn = warn or (lambda msg: print(f"warning: {msg}", file=sys.stderr))
        self.clock_ns = clock_ns
        self.stop_request: str | None = None
        self.due = 0  # deadlines so far, over every call of run()
        self._last_warn_ns = 0
        self._suppressed = 0
        self._last_sync = 0

    def request_stop(self, reason: str) -> None:
        self.stop_request = reason

    def _throttled_warning(self, now: int, text: str) -> None:
        if now - self._last_warn_ns >= 1_000_000_000:
            extra = f" ({self._suppressed} more since the last warning)" if self._suppressed else ""
            self.warn(text + extra)
            self._last_warn_ns = now
            self._suppressed = 0
        else:
            self._suppressed += 1

    def run(self, phases: list[Phase], realtime: bool = True) -> LoopResult:
        """Run ``phases`` back to back. May be called again (e.g. for a stop ramp after an
        interruption): deadlines restart two periods after the call, well inside the drives'
        SYNC watchdog (10 periods)."""
        result = LoopResult()
        hw = self.hw
        period = self.period_ns
        clock = self.clock_ns
        stats = self.stats
        on_cycle = self.on_cycle
        read = hw.read
        write = hw.write
        t_start = clock()
        first_due = self.due
        t0 = t_start + 2 * period
        due = self.due
        consecutive_missing = 0
        name, done = "", 0
        q_last = np.zeros(4)
        q_dot_last = np.zeros(4)
        q_pred = np.zeros(4)
        q_dot_pred = np.zeros(4)
        t_last_ns = 0
        have_last = False
        held = np.zeros(4)  # the last command sent
        holding = False
        try:
            for phase in phases:
                ctrl = phase.controller
                update, post, torque = ctrl.update, ctrl.post, ctrl.torque
                # the law writes its row into its own records: the loop stamps the same row
                records = ctrl.records
                n_rec = records.shape[0]
                hold_adaptation = getattr(ctrl, "hold_adaptation", None)
                scale_of = phase.torque_scale
                metrics = ctrl.metrics if phase.metrics is None else phase.metrics
                k = 0
                name, done = phase.name, 0
                deadline = 0
                while k < phase.n_cycles:
                    if self.stop_request is not None:
                        result.stop_reason = self.stop_request
                        return result
                    if realtime:
                        deadline = t0 + (due - first_due) * period
                        while clock() < deadline:
                            pass
                        t_sync = clock()
                        # Decide lateness on the SYNC's own time stamp: a stall can fall
                        # anywhere, also between a check and the SYNC.
                        if t_sync > deadline + period and self.policy == "skip":
                            # this cycle cannot run on time: skip to the deadline now current
                            behind = (t_sync - deadline) // period
                            due += behind
                            k += behind
                            stats.missed_deadlines += behind
                            self._throttled_warning(t_sync, f"control loop {behind} cycle(s) behind: skipped them")
                            if k >= phase.n_cycles:
                                break
                            deadline = t0 + (due - first_due) * period
                    else:
                        t_sync = clock()
                    holding = False
                    try:
                        q, q_dot = read()
                        if consecutive_missing and hold_adaptation is not None:
                            hold_adaptation(False)
                        consecutive_missing = 0
                        q_last[:] = q
                        q_dot_last[:] = q_dot
                        t_last_ns = t_sync
                        have_last = True
                    except FeedbackTimeout:
                        stats.feedback_missing += 1
                        consecutive_missing += 1
                        if consecutive_missing > stats.max_consecutive_missing:
                            stats.max_consecutive_missing = consecutive_missing
                        if consecutive_missing >= self.max_missing:
                            result.stop_reason = f"feedback missing for {consecutive_missing} cycles in a row"
                            return result
                        if have_last:
                            predict_joints(q_last, q_dot_last, (t_sync - t_last_ns) * 1e-9, q_pred, q_dot_pred)
                            q, q_dot = q_pred, q_dot_pred
                        else:
                            q, q_dot = hw.held()
                        holding = consecutive_missing > PREDICTED_CYCLES
                        if hold_adaptation is not None:
                            hold_adaptation(True)
                    t_fb = clock()
                    ri = due % n_rec
                    status = update(k, q, q_dot, ri)
                    if scale_of is not None:
                        scale_torque(torque, scale_of(k))
                    if holding:
                        # no feedback for a while: release the last command, do not drive on guesses
                        held *= HOLD_DECAY
                        torque[:] = held
                        records[ri]["torque"] = held
                        if status == laws.STEP_FOLLOWING_ERROR:
                            status = laws.STEP_OK  # judged on a guess: wait for real feedback
                    else:
                        held[:] = torque
                    t_cmp = clock()
                    write(torque)
                    t_cmd = clock()
                    post(ri, metrics)
                    if status == laws.STEP_BAD_COMMAND:
                        result.stop_reason = "the control law produced a non-finite torque"
                        return result
                    if status == laws.STEP_FOLLOWING_ERROR:
                        rec = records[ri]
                        j = int(np.argmax(np.abs(rec["e"])))
                        result.stop_reason = (f"following error: joint {j + 1} is {abs(rec['e'][j]):.4f} rad from its desired position "
                                              f"(limit {ctrl.config.following_error} rad)")
                        return result
                    per = t_sync - self._last_sync if self._last_sync else 0
                    self._last_sync = t_sync
                    slot = stats.add(per, t_cmp - t_fb, t_fb - t_sync, t_cmd - t_sync)
                    stamp_timing(records, ri, due, due / self.rate_hz, per / 1e3, (t_cmp - t_fb) / 1e3, (t_cmd - t_sync) / 1e3)
                    if on_cycle is not None:
                        on_cycle(due, ri)
                    due += 1
                    k += 1
                    done += 1
                    result.cycles += 1
                    end = clock()
                    stats.busy_ns[slot] = end - t_sync
                    if realtime:
                        if end > t0 + (due - first_due) * period:
                            stats.overruns += 1
                            if end - t_sync > 2 * period:
                                self._throttled_warning(end, f"cycle took {(end - t_sync) / 1e3:.0f} us (period {period / 1e3:.0f} us)")
                        if t_sync - deadline > period // 2:
                            stats.late_starts += 1
                result.phase_cycles[name] = result.phase_cycles.get(name, 0) + done
                done = 0
        except DriveError as exc:
            result.error = exc
            result.stop_reason = f"{type(exc).__name__}: {exc}"
        finally:
            if done:
                result.phase_cycles[name] = result.phase_cycles.get(name, 0) + done
            self.due = due
            stats.cycles_due = due
            result.wall_s = (clock() - t_start) / 1e9
        return result

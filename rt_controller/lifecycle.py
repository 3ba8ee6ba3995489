"""The life cycle of a run on hardware, from start-up to safe shutdown.

A tracking run (:meth:`RunLifecycle.run`):

    configure (find the drives, configure them, start them)
    -> sample where the robot stands (one cycle, torque off) and plan the approach
    -> warm up (every kernel of the cycle once; in real time, cycles with the drives disabled,
       which must hold the rate: otherwise RateNotHeld, and nothing is enabled)
    -> activate (enable the drives, zero torque)
    -> approach: a smooth quintic from where the robot stands to the start of the trajectory
       (skipped when it is already there)
    -> track the scenario's trajectory
    -> ramp: hold the last desired position at rest (first half: full torque, the robot comes
       to rest there), then ramp the torque down to zero
    -> deactivate (zero torque, disable the drives)
    -> report

A commissioning run (:meth:`RunLifecycle.watch`) shares the start and the end, but never
activates: configure, sample, warm up, then a pose monitor records the measured joints and the
pose until stopped, and the drives stay disabled throughout.

A stop request (SIGINT/SIGTERM, or the caller) during the start-up (finding and configuring the
drives, which waits for them for seconds) ends the start-up at once: nothing was enabled, the
run reports that it was stopped. At any later moment it ends the current phase; the loop then
holds the desired position of that moment at rest while ramping the torque down, and
disables. Any other stop of the cycle step (:mod:`rt_controller.cycle`: a hardware error,
feedback missing too long, a following error, a non-finite command, divergence) skips the
ramp: zero torque and disable at once, as far as the hardware still allows. If the controller
itself dies, the drives fault themselves by their watchdogs (no RPDO for 10 SYNC periods, no
SYNC for 10 periods).
"""

from __future__ import annotations

import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from dualv import kinematics as kin
from dualv.trajectory import build_trajectory, point_to_point
from rt_controller.controller import Controller, CycleController, ZeroCommand
from rt_controller.cycle import Phase, SafetyLimits, warm_up_step_kernels
from rt_controller.hardware.base import FeedbackMissing, HardwareError, HardwareInterface
from rt_controller.loop import ControlLoop, LoopResult
from user_errors import UserError

#: Reads before the cyclic deadline whose feedback may be lost in a row (the same number as the
#: CiA 402 driver's enable sequence, ``drivers.cia402.master.STARTUP_FEEDBACK_RETRIES``; the life
#: cycle knows only the hardware interface): one lost frame costs a retry; four in a row is a bus
#: that does not carry feedback.
STARTUP_FEEDBACK_RETRIES = 3

#: The idle warm-up holds the rate when its median period is at most this many periods: jitter
#: and a few stalls do not move the median, a host that cannot run a cycle per period (each
#: skipped deadline makes a period of two or more) does.
IDLE_MEDIAN_PERIOD_TOLERANCE = 1.05
#: ... and missed at most this share of its deadlines [%] (skipped, or overrun: the cycle's work
#: ran past the next deadline). The tracking's cycles do more work than the idle ones, so a
#: warm-up above it predicts a run above it; the same bound as a run that lost the rate
#: (``edcal.host_policy.HOLD_FLOOR_PCT``).
IDLE_MAX_MISS_PCT = 15.0


class StartupInterrupted(HardwareError):
    """A stop request (SIGINT, SIGTERM) arrived while the drives were being found and configured."""


class RateNotHeld(HardwareError):
    """The idle warm-up, with the drives still disabled, did not hold the rate: the drives were
    not enabled (a run paced by the wall clock on such a host would leave the robot under stale
    commands for most of its cycles)."""


@dataclass
class LifecycleOptions:
    realtime: bool = True
    overrun_policy: str = "skip"
    max_missing_feedback: int = 10
    ramp_s: float = 0.2
    approach_tolerance_m: float = 5e-5  # start without an approach if the pose is this close
    approach_tolerance_rad: float = 1e-3
    approach_speed_m_s: float = 0.05  # pace of the approach move (and at least approach_min_s)
    approach_min_s: float = 0.5
    handle_signals: bool = True
    # Real time: cycles run with the drives still disabled (zero torque) before enabling, so
    # both processes' cyclic paths are warm (first calls, caches) when torque matters.
    idle_warmup_s: float = 0.3
    # Real time: refuse to enable the drives when the idle warm-up did not hold the rate
    # (IDLE_MEDIAN_PERIOD_TOLERANCE, IDLE_MAX_MISS_PCT). Off only where missing the rate is
    # what is measured.
    idle_gate: bool = True

    def limits(self) -> SafetyLimits:
        return SafetyLimits(max_missing_feedback=self.max_missing_feedback)


@dataclass
class LifecycleReport:
    stop_reason: str = "completed"
    phases: dict = field(default_factory=dict)  # phase -> cycles run
    phase_wall_s: dict = field(default_factory=dict)
    start_pose: list = field(default_factory=list)
    approach_s: float = 0.0
    errors: list = field(default_factory=list)
    deactivated: bool = False
    track_wall_s: float = 0.0
    loop_wall_s: float = 0.0  # every cycle the loop ran after enabling (approach, track, ramp)
    idle_feedback_missing: int = 0
    #: the idle warm-up's timing (cycles run and due, deadlines missed [%], period and busy
    #: time percentiles [us]); empty without one
    idle_timing: dict = field(default_factory=dict)
    rate_not_held: bool = False  # the idle warm-up did not hold the rate: nothing was enabled
    startup_feedback_retries: int = 0  # reads before the cyclic deadline retried after a lost feedback
    stop_requested: bool = False  # the run was ended by a stop request (SIGINT, SIGTERM, the caller)
    #: configure failed for a reason the user must fix (no drives, a wrong profile): the run
    #: never started, and a caller reports this error, not a run
    setup_error: Exception | None = None

    def add(self, result: LoopResult) -> None:
        """Count a loop result's cycles and time, and keep its error."""
        self.loop_wall_s += result.wall_s
        for name, n in result.phase_cycles.items():
            self.phases[name] = self.phases.get(name, 0) + n
        if result.error is not None:
            self.errors.append(str(result.error))


def idle_rate_held(summary: dict, rate_hz: float) -> bool:
    """Whether cycles at ``rate_hz`` held the rate, from their ``CycleStats.summary``: the
    median period within :data:`IDLE_MEDIAN_PERIOD_TOLERANCE` periods and at most
    :data:`IDLE_MAX_MISS_PCT` of the deadlines missed (a single cycle says nothing)."""
    if summary["cycles_run"] < 2:
        return True
    period_us = 1e6 / rate_hz
    return (summary["period_us"]["p50"] <= IDLE_MEDIAN_PERIOD_TOLERANCE * period_us
            and summary["deadline_miss_pct"] <= IDLE_MAX_MISS_PCT)


def ramp_scale(k: int, n: int) -> float:
    """Torque scale of cycle k of an n-cycle stop: hold with full torque for the first half
    (the robot comes to rest at the held position), then ramp linearly to zero."""
    half = n // 2
    if k < half:
        return 1.0
    return max(0.0, 1.0 - (k + 1 - half) / max(n - half, 1))


class RunLifecycle:
    """Drives ``hw`` through the life cycle with ``controller`` tracking its trajectory."""

    def __init__(self, hw: HardwareInterface, controller: CycleController, options: LifecycleOptions, on_cycle=None, warn=None,
                 rate_hz: float | None = None):
        """``rate_hz``: the loop's rate; default the controller's configured rate."""
        self.hw = hw
        self.controller = controller
        self.options = options
        self.rate_hz = float(rate_hz if rate_hz is not None else controller.config.rate_hz)
        self.loop = ControlLoop(hw, self.rate_hz, realtime=options.realtime, policy=options.overrun_policy,
                                limits=options.limits(), on_cycle=on_cycle, warn=warn)
        self.report = LifecycleReport()
        #: Cycles a tracking run counts before its ramp (idle warm-up, approach, trajectory), known
        #: once the approach is planned: the total of a progress display. None before.
        self.cycles_planned: int | None = None
        self._stop_reason: str | None = None
        self._activated = False
        self._starting = False  # a signal now interrupts the start-up (see _on_signal)

    # -- stop requests -----------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self._stop_reason = self._stop_reason or reason
        self.loop.request_stop(reason)

    def _on_signal(self, signum, _frame) -> None:
        reason = f"stopped by {signal.Signals(signum).name}"
        self.request_stop(reason)
        if self._starting:
            # the start-up waits on the drives for seconds and looks at no flag: end it here
            self._starting = False
            raise StartupInterrupted(f"{reason} during the start-up (no drive was enabled)")

    @contextmanager
    def _signals(self):
        previous = {}
        if self.options.handle_signals:
            previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    @property
    def _cyclic_deadline_s(self) -> float:
        # about a period for the feedback of a cycle, but never below what a wake-up costs
        return max(0.7 / self.rate_hz, 70e-6)

    # -- the stages both kinds of run share -------------------------------------------------
    def _slow_read(self):
        """A read before the cyclic deadline: a feedback lost on the bus is retried up to
        :data:`STARTUP_FEEDBACK_RETRIES` times (as the drivers' enable sequence does) instead of
        ending the run before it started; the cyclic path keeps the cycle step's policy."""
        for attempt in range(STARTUP_FEEDBACK_RETRIES + 1):
            try:
                return self.hw.read()
            except FeedbackMissing:
                if attempt == STARTUP_FEEDBACK_RETRIES:
                    raise
                self.report.startup_feedback_retries += 1

    def _configure(self) -> bool:
        """Configure the hardware; False when a stop was requested meanwhile."""
        t = time.perf_counter()
        self._starting = True
        try:
            self.hw.configure()
        finally:
            self._starting = False
        self.report.phase_wall_s["configure"] = time.perf_counter() - t
        if self._stop_reason:
            self.report.stop_reason = self._stop_reason
            return False
        return True

    def _warm_up(self, *controllers: CycleController) -> None:
        """Load every kernel of the cycle now: a first call costs milliseconds."""
        for c in controllers:
            c.warm_up()
        warm_up_step_kernels()
        self.hw.warm_up()

    def _deactivate(self, activated: bool) -> None:
        rep = self.report
        try:
            self.hw.deactivate()
            rep.deactivated = activated
        except Exception as exc:  # the bus may be gone; the drives' watchdogs take over
            rep.errors.append(f"deactivate: {exc}")

    # -- the approach --------------------------------------------------------------------
    def _plan_approach(self, q: np.ndarray) -> Controller | None:
        ctrl = self.controller
        desc = ctrl.desc
        geo = desc.geometry()
        start = ctrl.trajectory.pose[0]
        pose = np.empty(3)
        it = kin.forward_kinematics(geo, q, start, pose, 1e-12, 50, np.empty(4), np.empty((4, 3)), np.empty(3), np.empty(4))
        if it < 0:
            raise HardwareError(
                "the measured joint positions give no platform pose near the trajectory start "
                f"(FK code {it}): check the joint offsets/directions in the robot description, or home the robot"
            )
        self.report.start_pose = pose.tolist()
        d_lin = float(np.hypot(*(pose[:2] - start[:2])))
        d_rot = abs(float(pose[2] - start[2]))
        o = self.options
        if d_lin <= o.approach_tolerance_m and d_rot <= o.approach_tolerance_rad:
            return None
        duration = max(o.approach_min_s, 1.875 * max(d_lin, d_rot * 0.5 * desc.platform_length) / o.approach_speed_m_s)
        cfg = ctrl.config
        traj = build_trajectory(desc, cfg.rate_hz, duration, segments=point_to_point(pose, start, duration), repeat=False, what="approach move")
        pd = replace(cfg, kind="pd")  # no model, no adaptation: the estimate starts with the scenario
        self.report.approach_s = duration
        return Controller(pd, desc, traj, records=ctrl.records)

    def _idle_cycles(self) -> int | None:
        """The cycles of the idle warm-up this run has (real time only), or None without one."""
        o = self.options
        return int(round(o.idle_warmup_s * self.rate_hz)) if o.realtime and o.idle_warmup_s > 0 else None

    def _idle_warmup(self, n: int) -> None:
        """Run the cycle at the real rate with the drives disabled and a zero command.

        Its telemetry rows go out as the run's will (phase ``idle``, the cycles numbered
        before the run's), so what the gate judges carries the telemetry's load too."""
        hw = self.hw
        zero = ZeroCommand(self.controller, self.report.start_pose, self.rate_hz)
        zero.warm_up()
        hw.enter_cyclic(self._cyclic_deadline_s)
        idle = ControlLoop(hw, self.rate_hz, limits=SafetyLimits(max_missing_feedback=n + 1), on_cycle=self.loop.on_cycle,
                           warn=lambda _m: None)
        try:
            result = idle.run([Phase("idle", zero, n)])
        finally:
            # the run's cycles follow the idle ones, in the telemetry's numbering and its ring
            self.loop.due, self.loop.last_row = idle.due, idle.last_row
        rep = self.report
        rep.phases["idle"] = result.phase_cycles.get("idle", 0)
        rep.idle_feedback_missing = idle.stats.feedback_missing
        hw.leave_cyclic()
        if result.error is not None:
            raise result.error
        s = idle.stats.summary(self.rate_hz, result.wall_s)
        rep.idle_timing = {k: s[k] for k in ("cycles_run", "cycles_due", "deadline_miss_pct", "period_us", "busy_us")}
        if self.options.idle_gate and not idle_rate_held(s, self.rate_hz):
            rep.rate_not_held = True
            raise RateNotHeld(
                f"this host does not hold {self.rate_hz:g} Hz now: with the drives still disabled the cycle's median "
                f"period was {s['period_us']['p50']:.0f} us for {1e6 / self.rate_hz:.0f} us and "
                f"{s['deadline_miss_pct']:.1f} % of the deadlines were missed (at "
                f"most {IDLE_MAX_MISS_PCT:g} % holds), so the drives were not enabled; run in lock-step (--lockstep), at a lower --rate, or on a "
                f"quieter host (edcal doctor)")

    # -- a tracking run ------------------------------------------------------------------------
    def run(self) -> LifecycleReport:
        return self._guarded(self._track)

    def _track(self) -> None:
        o = self.options
        rep = self.report
        hw = self.hw
        ctrl = self.controller
        q, _ = self._slow_read()  # one cycle with the drives disabled: where does the robot stand?
        approach = self._plan_approach(q.copy())
        n_idle = self._idle_cycles()
        # the cycles the run will count before its ramp: the idle warm-up, the approach, the track
        self.cycles_planned = ((n_idle or 0) + (approach.trajectory.n_samples if approach is not None else 0)
                               + ctrl.trajectory.n_samples)
        self._warm_up(ctrl, *([approach] if approach is not None else []))
        if n_idle is not None:
            self._idle_warmup(n_idle)
        t = time.perf_counter()
        hw.activate()
        self._activated = True
        rep.phase_wall_s["activate"] = time.perf_counter() - t
        if o.realtime:
            hw.enter_cyclic(self._cyclic_deadline_s)
        phases = []
        if approach is not None:
            phases.append(Phase("approach", approach, approach.trajectory.n_samples, metrics=np.zeros_like(ctrl.metrics)))
        phases.append(Phase("track", ctrl, ctrl.trajectory.n_samples))
        t = time.perf_counter()
        result = self.loop.run(phases)
        rep.track_wall_s = time.perf_counter() - t
        rep.add(result)
        rep.stop_reason = result.stop_reason
        if result.stop is None or result.stop.controlled:
            self._ramp(result.phase_cycles.get("track", 0), "ramp" if result.stop is None else "stop")

    def _ramp(self, k_now: int, name: str = "ramp") -> None:
        """Controlled stop: hold where the desired trajectory is now, at rest, and ramp down
        (phase ``ramp`` after the trajectory, ``stop`` after a stop request)."""
        ctrl = self.controller
        ctrl.enter_hold(k_now)
        n_ramp = max(1, int(round(self.options.ramp_s * self.rate_hz)))
        self.loop.stop_request = None
        ramp = Phase(name, ctrl, n_ramp, torque_scale=lambda k, n=n_ramp: ramp_scale(k, n), metrics=np.zeros_like(ctrl.metrics))
        self.report.add(self.loop.run([ramp]))

    # -- a commissioning run ------------------------------------------------------------------
    def watch(self, n_cycles: int) -> LifecycleReport:
        """Commissioning: ``controller`` (a pose monitor, which commands nothing) runs for
        ``n_cycles`` or until stopped; the drives are never activated."""
        return self._guarded(lambda: self._monitor(n_cycles))

    def _monitor(self, n_cycles: int) -> None:
        monitor = self.controller
        self._warm_up(monitor)
        # a first sample with the slow deadline: the loop starts from a complete feedback
        q, _ = self._slow_read()
        monitor.start_from(q)
        self.hw.enter_cyclic(self._cyclic_deadline_s)
        result = self.loop.run([Phase("monitor", monitor, n_cycles)])
        self.report.add(result)
        self.report.stop_reason = result.stop_reason

    # -- what every run does around its body -------------------------------------------------
    def _guarded(self, body: Callable[[], None]) -> LifecycleReport:
        """Signals handled, the hardware configured, ``body`` run, and the hardware deactivated
        whatever happened; a hardware error ends the run with its reason."""
        rep = self.report
        self._activated = False
        configured = False
        with self._signals():
            try:
                if self._configure():
                    configured = True
                    body()
            except StartupInterrupted as exc:
                rep.stop_reason = str(exc)
            except HardwareError as exc:
                rep.errors.append(str(exc))
                rep.stop_reason = str(exc)
                if not configured and isinstance(exc, UserError):
                    rep.setup_error = exc
            finally:
                if configured:
                    self._deactivate(self._activated)
                # else no drive was enabled (that comes after the start-up), and drives that never
                # answered cannot confirm a disable: nothing to undo, no second error
        rep.stop_requested = self._stop_reason is not None
        return rep

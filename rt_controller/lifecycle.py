"""The life cycle of a run on hardware, from start-up to safe shutdown.

    configure (find the drives, configure them over SDO, start them)
    -> sample where the robot stands (one SYNC, torque off) and plan the approach
    -> activate (enable the drives, zero torque)
    -> approach: a smooth quintic from where the robot stands to the start of the trajectory
       (skipped when it is already there)
    -> track the scenario's trajectory
    -> ramp: hold the last desired position at rest (first half: full torque, the robot comes
       to rest there), then ramp the torque down to zero
    -> deactivate (zero torque, disable the drives, NMT pre-operational)
    -> report

A stop request (SIGINT/SIGTERM, or the caller) at any moment ends the current phase; the loop
then holds the desired position of that moment at rest while ramping the torque down, and
disables. A drive fault, lost heartbeat, or feedback missing for too many cycles in a row (an
emulator or drive that died) skips the ramp: zero torque and disable at once, as far as the
bus still allows. If the controller itself dies, the drives fault themselves by their
watchdogs (no RPDO for 10 SYNC periods, no SYNC for 10 periods).
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field

import numpy as np

from dualv import kinematics as kin
from dualv.trajectory import build_trajectory, point_to_point
from drivers.cia402.errors import DriveError
from rt_controller.config import ControllerConfig
from rt_controller.controller import Controller
from rt_controller.realtime import Phase, RealtimeLoop, warm_up_loop_kernels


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


class ZeroCommand:
    """A controller that commands nothing (drives disabled): the idle warm-up's law."""

    def __init__(self, like: Controller):
        self.torque = np.zeros(4)
        self.metrics = np.zeros_like(like.metrics)
        self.records = like.records

    def update(self, k, q, q_dot, ri=0) -> int:
        return 0

    def post(self, ri=0, metrics=None) -> int:
        return 0


def ramp_scale(k: int, n: int) -> float:
    """Torque scale of cycle k of an n-cycle stop: hold with full torque for the first half
    (the robot comes to rest at the held position), then ramp linearly to zero."""
    half = n // 2
    if k < half:
        return 1.0
    return max(0.0, 1.0 - (k + 1 - half) / max(n - half, 1))


class RunLifecycle:
    """Drives ``hw`` through the life cycle with ``controller`` tracking its trajectory."""

    def __init__(self, hw, controller: Controller, options: LifecycleOptions, on_cycle=None, warn=None):
        self.hw = hw
        self.controller = controller
        self.options = options
        cfg: ControllerConfig = controller.config
        self.loop = RealtimeLoop(
            hw,
            cfg.rate_hz,
            policy=options.overrun_policy,
            max_missing_feedback=options.max_missing_feedback,
            on_cycle=on_cycle,
            warn=warn,
        )
        self.report = LifecycleReport()
        self._stop_reason: str | None = None

    # -- stop requests -----------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self._stop_reason = self._stop_reason or reason
        self.loop.request_stop(reason)

    def _on_signal(self, signum, _frame) -> None:
        self.request_stop(f"stopped by {signal.Signals(signum).name}")

    # -- the approach --------------------------------------------------------------------
    def _plan_approach(self, q: np.ndarray) -> Controller | None:
        ctrl = self.controller
        desc = ctrl.desc
        geo = desc.geometry()
        start = ctrl.trajectory.pose[0]
        pose = np.empty(3)
        it = kin.forward_kinematics(geo, q, start, pose, 1e-12, 50, np.empty(4), np.empty((4, 3)), np.empty(3), np.empty(4))
        if it < 0:
            raise DriveError(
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
        from dataclasses import replace

        pd = replace(cfg, kind="pd")  # no model, no adaptation: the estimate starts with the scenario
        self.report.approach_s = duration
        return Controller(pd, desc, traj, records=ctrl.records)

    def _idle_warmup(self, cyclic_timeout: float) -> None:
        """Run the cycle at the real rate with the drives disabled and a zero command."""
        hw = self.hw
        ctrl = self.controller
        n = int(round(self.options.idle_warmup_s * ctrl.config.rate_hz))
        if hasattr(hw, "enter_cyclic"):
            hw.enter_cyclic(cyclic_timeout)
        idle = RealtimeLoop(hw, ctrl.config.rate_hz, max_missing_feedback=n + 1, warn=lambda _m: None)
        result = idle.run([Phase("idle", ZeroCommand(ctrl), n)])
        self.report.phases["idle"] = result.phase_cycles.get("idle", 0)
        self.report.idle_feedback_missing = idle.stats.feedback_missing
        if hasattr(hw, "enter_cyclic"):
            hw.enter_cyclic(getattr(hw, "slow_feedback_timeout_s", 0.5))
        if result.error is not None:
            raise result.error

    # -- the run ---------------------------------------------------------------------------
    def run(self) -> LifecycleReport:
        o = self.options
        rep = self.report
        hw = self.hw
        ctrl = self.controller
        previous = {}
        if o.handle_signals:
            previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        activated = False
        try:
            t = time.perf_counter()
            hw.configure()
            rep.phase_wall_s["configure"] = time.perf_counter() - t
            if self._stop_reason:
                rep.stop_reason = self._stop_reason
                return rep
            q, _ = hw.read()  # one SYNC with the drives disabled: where does the robot stand?
            approach = self._plan_approach(q.copy())
            # load every kernel of the cycle now: a first call costs milliseconds
            ctrl.warm_up()
            if approach is not None:
                approach.warm_up()
            warm_up_loop_kernels()
            if hasattr(hw, "warm_up"):
                hw.warm_up()
            cyclic_timeout = max(0.7 / ctrl.config.rate_hz, 70e-6)
            if o.realtime and o.idle_warmup_s > 0:
                self._idle_warmup(cyclic_timeout)
            t = time.perf_counter()
            hw.activate()
            activated = True
            rep.phase_wall_s["activate"] = time.perf_counter() - t
            if o.realtime and hasattr(hw, "enter_cyclic"):
                hw.enter_cyclic(cyclic_timeout)
            phases = []
            if approach is not None:
                phases.append(Phase("approach", approach, approach.trajectory.n_samples, metrics=np.zeros_like(ctrl.metrics)))
            phases.append(Phase("track", ctrl, ctrl.trajectory.n_samples))
            t = time.perf_counter()
            result = self.loop.run(phases, realtime=o.realtime)
            rep.track_wall_s = time.perf_counter() - t
            rep.loop_wall_s = result.wall_s
            rep.phases.update(result.phase_cycles)
            rep.stop_reason = result.stop_reason
            # a controlled stop (hold and ramp) only when the loop can still control the robot
            healthy = result.error is None and not result.stop_reason.startswith(("feedback missing", "following error")) and "non-finite" not in result.stop_reason
            if result.error is not None:
                rep.errors.append(str(result.error))
            if healthy:
                # controlled stop: hold where the desired trajectory is now, at rest, ramp down
                k_now = result.phase_cycles.get("track", 0)
                ctrl.enter_hold(k_now)
                n_ramp = max(1, int(round(o.ramp_s * ctrl.config.rate_hz)))
                self.loop.stop_request = None
                ramp = Phase("ramp", ctrl, n_ramp, torque_scale=lambda k, n=n_ramp: ramp_scale(k, n), metrics=np.zeros_like(ctrl.metrics))
                r2 = self.loop.run([ramp], realtime=o.realtime)
                rep.loop_wall_s += r2.wall_s
                rep.phases.update({k: rep.phases.get(k, 0) + v for k, v in r2.phase_cycles.items()})
                if r2.error is not None:
                    rep.errors.append(str(r2.error))
            return rep
        except DriveError as exc:
            rep.errors.append(f"{type(exc).__name__}: {exc}")
            rep.stop_reason = f"{type(exc).__name__}: {exc}"
            return rep
        finally:
            try:
                hw.deactivate()
                rep.deactivated = activated
            except Exception as exc:  # the bus may be gone; the drives' watchdogs take over
                rep.errors.append(f"deactivate: {exc}")
            for s, h in previous.items():
                signal.signal(s, h)

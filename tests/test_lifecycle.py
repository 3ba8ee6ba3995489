"""The life cycle and the real-time loop's accounting, on in-process hardware (no bus):
approach, track, ramp; stops; missing feedback; the overrun policies."""

from __future__ import annotations

import time

import numpy as np
import pytest

from fakes import FakeClock
from drivers.cia402.errors import DriveFault, FeedbackTimeout
from edcal.runs import prepare_run
from plant_emulator.plant import Plant
from rt_controller.cycle import Phase, SafetyLimits
from rt_controller.hardware.base import FeedbackMissing, HardwareError, JointScaling
from rt_controller.hardware.inprocess import InProcessHardware
from rt_controller.lifecycle import LifecycleOptions, RunLifecycle, idle_rate_held
from rt_controller.loop import ControlLoop
from rt_controller.telemetry.record import PHASE_CODES, empty_records


class Hardware(InProcessHardware):
    """In-process drives with the pieces the life cycle uses, and hooks to misbehave."""

    def __init__(self, plant, scaling):
        super().__init__(plant, scaling)
        self.enabled[:] = False
        self.calls = []
        self.fail_reads: set[int] = set()  # read numbers that time out
        self.fault_at: int | None = None
        self.reads = 0
        self.last_written = np.zeros(4)

    def configure(self):
        self.calls.append("configure")

    def activate(self):
        self.calls.append("activate")
        self.enabled[:] = True

    def deactivate(self):
        self.calls.append("deactivate")
        super().deactivate()

    def read(self):
        n = self.reads
        self.reads += 1
        if n in self.fail_reads:
            self.plant.sync(self.pending_unm, self.enabled)  # the SYNC happened; its feedback was lost
            raise FeedbackMissing(str(FeedbackTimeout([1, 2, 3, 4], n, 1e-4)))
        if self.fault_at is not None and n >= self.fault_at:
            raise HardwareError.caused_by(DriveFault(2, 0x8611, 0x81, "test fault"))
        return super().read()

    def held(self):
        return self.q, self.q_dot

    def write(self, torque_nm):
        self.last_written[:] = torque_nm
        super().write(torque_nm)


def setup(duration=0.5, initial_pose=None, controller="dcal", **opts):
    run = prepare_run(controller, "nominal", duration, keep_records=False)
    run.controller.records = empty_records(256)
    plant = Plant(run.desc, cycle_period_s=run.config.period_s, initial_pose=initial_pose)
    hw = Hardware(plant, JointScaling.from_description(run.desc))
    options = LifecycleOptions(realtime=False, handle_signals=False, ramp_s=0.01, **opts)
    return run, hw, RunLifecycle(hw, run.controller, options)


def test_a_run_goes_through_every_phase_in_order():
    run, hw, life = setup()
    rep = life.run()
    assert rep.stop_reason == "completed"
    assert hw.calls == ["configure", "activate", "deactivate"]
    assert rep.phases == {"track": 5000, "ramp": 100}
    assert rep.deactivated
    # the ramp ends at zero torque
    np.testing.assert_allclose(hw.last_written, 0.0, atol=1e-12)
    assert run.controller.results()["rmse_xy_m"] < 2e-4


def test_the_robot_is_moved_smoothly_to_the_start_when_it_stands_elsewhere():
    run, hw, life = setup(initial_pose=[0.005, -0.003, np.radians(1.0)])
    rep = life.run()
    assert rep.stop_reason == "completed"
    assert rep.start_pose == pytest.approx([0.005, -0.003, np.radians(1.0)], abs=5e-5)  # FK of quantized counts
    assert rep.approach_s >= 0.5
    assert rep.phases["approach"] == round(rep.approach_s * 10000)
    # after the approach the tracking starts where the trajectory starts: no jump
    assert run.controller.results()["max_pose_error_m"] < 1e-3
    # the approach's cycles do not count in the criteria
    assert run.controller.results()["cycles"] == 5000
    # a progress display counts them: its total is every cycle before the ramp
    assert life.cycles_planned == rep.phases["approach"] + rep.phases["track"]


def test_a_stop_request_holds_where_the_trajectory_is_and_ramps_down():
    run, hw, life = setup(duration=2.0)
    life.options.ramp_s = 0.2
    calls = {"n": 0}

    def on_cycle(due, ri):
        calls["n"] += 1
        if calls["n"] == 3000:
            life.request_stop("stopped by test")

    life.loop.on_cycle = on_cycle
    rep = life.run()
    assert rep.stop_reason == "stopped by test"
    assert rep.phases["track"] == 3000 and rep.phases["stop"] == 2000
    np.testing.assert_allclose(hw.last_written, 0.0, atol=1e-12)
    assert hw.calls[-1] == "deactivate"
    # the platform was moving at ~0.7 m/s; it came to rest where the trajectory was at the stop
    assert np.linalg.norm(hw.plant.pose_dot[:2]) < 1e-3
    held = run.controller.desired[0, 36:39]
    assert np.linalg.norm(hw.plant.pose[:2] - held[:2]) < 1e-3


def test_an_occasional_lost_feedback_is_survived_and_counted():
    run, hw, life = setup(max_missing_feedback=3)
    hw.fail_reads = {1000, 2000, 2001}  # read 0 samples before enabling; loop reads follow
    rep = life.run()
    assert rep.stop_reason == "completed"
    assert life.loop.stats.feedback_missing == 3
    assert life.loop.stats.max_consecutive_missing == 2


def test_a_longer_gap_in_the_feedback_releases_the_last_command():
    HOLD_DECAY, PREDICTED_CYCLES = SafetyLimits().hold_decay, SafetyLimits().predicted_cycles

    run, hw, life = setup(max_missing_feedback=50)
    gap = range(2000, 2020)
    hw.fail_reads = set(gap)
    sent = []
    original = hw.write

    def spy(t):
        sent.append(np.array(t))
        original(t)

    hw.write = spy
    rep = life.run()
    assert rep.stop_reason == "completed"
    first = 2000 - 1  # the loop's cycle index of read 2000 (read 0 sampled before enabling)
    before = sent[first - 1]
    # predicted cycles first, then the last command decaying geometrically
    hold_start = first + PREDICTED_CYCLES
    for j in range(1, 20 - PREDICTED_CYCLES):
        np.testing.assert_allclose(sent[hold_start + j], sent[hold_start + j - 1] * HOLD_DECAY, rtol=1e-12)
    assert np.linalg.norm(sent[first + 19]) < np.linalg.norm(before)
    assert life.loop.stats.max_consecutive_missing == 20


def test_feedback_missing_for_too_long_stops_without_a_ramp():
    run, hw, life = setup(max_missing_feedback=3)
    hw.fail_reads = {1500, 1501, 1502}
    rep = life.run()
    assert rep.stop_reason == "feedback missing for 3 cycles in a row"
    assert "ramp" not in rep.phases
    assert hw.calls[-1] == "deactivate"


def test_a_drive_fault_stops_at_once_and_disables():
    run, hw, life = setup()
    hw.fault_at = 800
    rep = life.run()
    assert rep.stop_reason.startswith("DriveFault: drive 2 fault: EMCY 0x8611")
    assert "ramp" not in rep.phases
    assert rep.errors and hw.calls[-1] == "deactivate"


def test_a_following_error_stops_at_once_without_a_ramp():
    run, hw, life = setup()
    calls = {"n": 0}

    def on_cycle(due, ri):
        calls["n"] += 1
        if calls["n"] == 1000:  # something knocks the platform 2 cm sideways
            hw.plant.state[0] += 0.02

    life.loop.on_cycle = on_cycle
    rep = life.run()
    assert rep.stop_reason.startswith("following error: joint")
    assert "limit 0.05 rad" in rep.stop_reason
    assert "ramp" not in rep.phases
    np.testing.assert_allclose(hw.last_written, 0.0)
    assert hw.calls[-1] == "deactivate"


class SlowOnce(Hardware):
    def __init__(self, plant, scaling, clock, at, stall_ns):
        super().__init__(plant, scaling)
        self.clock, self.at, self.stall_ns = clock, at, stall_ns
        self.enabled[:] = True

    def read(self):
        if self.reads == self.at:
            self.clock.t += self.stall_ns
        return super().read()


@pytest.mark.parametrize("policy, expect_missed", [("skip", 3), ("catch_up", 0)])
def test_overrun_policies(policy, expect_missed):
    run = prepare_run("pd", "nominal", 0.1, keep_records=False)
    clock = FakeClock()
    plant = Plant(run.desc)
    hw = SlowOnce(plant, JointScaling.from_description(run.desc), clock, at=100, stall_ns=450_000)
    run.controller.records = empty_records(64)
    loop = ControlLoop(hw, 10000.0, policy=policy, clock_ns=clock, warn=lambda m: None)
    res = loop.run([Phase("track", run.controller, 300)])
    s = loop.stats
    assert s.overruns >= 1  # the stalled cycle ran past the next deadline
    assert s.missed_deadlines == expect_missed
    if policy == "skip":
        # the trajectory index follows time: 300 deadlines in total, 3 of them skipped
        assert res.cycles == 297 and s.cycles_due == 300
    else:
        assert res.cycles == 300
    summary = s.summary(10000.0, res.wall_s)
    assert summary["deadline_miss_pct"] > 0
    assert summary["period_us"]["max"] >= 450.0


def test_drives_that_could_not_be_disabled_are_not_reported_disabled():
    """CanHardware.deactivate tries every step on every bus, then says what failed; the life
    cycle then reports ``deactivated`` False with the reason, never a disable that did not happen."""
    import can

    from rt_controller.hardware.can import CanHardware, DeactivateError

    class Master:
        def __init__(self, nodes, fail):
            self.node_ids, self.fail, self.stopped, self.feedback_timeout_s = nodes, fail, False, 1e-4

        def disable(self):
            if self.fail:
                raise FeedbackTimeout(list(self.node_ids), 7, self.feedback_timeout_s)

        def stop(self):
            self.stopped = True

    with can.Bus(interface="virtual", channel="deactivate-test") as bus:
        hw = CanHardware(bus, JointScaling.from_description(prepare_run("pd", "nominal", 0.1).desc), 1000.0)  # default CanOptions
        hw.masters = [Master((1, 2), True), Master((3, 4), False)]
        with pytest.raises(DeactivateError, match=r"disable nodes \[1, 2\]: FeedbackTimeout"):
            hw.deactivate()
    assert all(m.stopped for m in hw.masters)  # NMT pre-operational still sent on every bus
    assert all(m.feedback_timeout_s == hw.slow_feedback_timeout_s for m in hw.masters)

    run, inproc, life = setup(duration=0.05)

    def failing_deactivate():
        raise DeactivateError("disable nodes [1, 2]: FeedbackTimeout: test")

    inproc.deactivate = failing_deactivate
    rep = life.run()
    assert rep.stop_reason == "completed"
    assert not rep.deactivated
    assert any("disable nodes [1, 2]" in e for e in rep.errors)


class SlowWhileDisabled(Hardware):
    """Drives whose cycle takes three periods of 10 kHz while they are disabled (a host that
    cannot run the cycle at the rate), and no time once enabled."""

    def read(self):
        if not self.enabled.any():
            t_end = time.perf_counter() + 300e-6
            while time.perf_counter() < t_end:
                pass
        return super().read()


def realtime_setup(**opts):
    run = prepare_run("dcal", "nominal", 0.02, keep_records=False)
    run.controller.records = empty_records(256)
    plant = Plant(run.desc, cycle_period_s=run.config.period_s)
    hw = SlowWhileDisabled(plant, JointScaling.from_description(run.desc))
    options = LifecycleOptions(realtime=True, handle_signals=False, ramp_s=0.01, idle_warmup_s=0.05, max_missing_feedback=10**6, **opts)
    return hw, RunLifecycle(hw, run.controller, options)


def test_drives_are_not_enabled_when_the_idle_warm_up_does_not_hold_the_rate():
    hw, life = realtime_setup()
    rep = life.run()
    assert "activate" not in hw.calls and hw.calls[0] == "configure"
    assert rep.rate_not_held
    assert "does not hold 10000 Hz" in rep.stop_reason and "drives were not enabled" in rep.stop_reason
    assert rep.idle_timing["period_us"]["p50"] > 1.05 * 100.0
    assert rep.idle_timing["deadline_miss_pct"] > 50.0
    assert "track" not in rep.phases


def test_without_the_idle_gate_the_same_host_enables_the_drives():
    hw, life = realtime_setup(idle_gate=False)
    rep = life.run()
    assert "activate" in hw.calls
    assert not rep.rate_not_held
    assert rep.idle_timing["period_us"]["p50"] > 1.05 * 100.0  # measured all the same


def test_the_idle_warm_up_holds_the_rate_by_its_median_period_and_its_misses():
    def summary(p50, miss, n=3000):
        return {"cycles_run": n, "deadline_miss_pct": miss, "period_us": {"p50": p50}}

    assert idle_rate_held(summary(100.0, 3.0), 10000.0)  # an ordinary host: jitter, a few stalls
    assert idle_rate_held(summary(105.0, 15.0), 10000.0)  # at both bounds
    assert not idle_rate_held(summary(200.0, 50.0), 10000.0)  # every other deadline skipped
    assert not idle_rate_held(summary(100.0, 60.0), 10000.0)  # on time, but the work overruns the period
    assert not idle_rate_held(summary(1100.0, 0.0), 1000.0)
    assert idle_rate_held(summary(900.0, 90.0, n=1), 10000.0)  # one cycle says nothing


def test_the_idle_warm_up_publishes_its_rows_before_the_runs_and_numbers_them_first():
    """With telemetry on, the warm-up carries the telemetry's load as the run will: its rows
    (phase idle: the measured joints, no command, the start pose) go out first, and the run's
    cycles are numbered after them, so the stream's cycle numbers only grow."""
    run = prepare_run("dcal", "nominal", 0.02, keep_records=False)
    run.controller.records = empty_records(64)  # a ring shorter than the run: rows are reused
    plant = Plant(run.desc, cycle_period_s=run.config.period_s)
    hw = Hardware(plant, JointScaling.from_description(run.desc))
    seen = []

    def on_cycle(due, ri):
        row = run.controller.records[ri]
        seen.append((due, int(row["cycle"]), int(row["phase"]), row["q"].copy(), row["torque"].copy(), row["pose"].copy()))

    options = LifecycleOptions(realtime=True, handle_signals=False, ramp_s=0.01, idle_warmup_s=0.01,
                               max_missing_feedback=10**6, idle_gate=False)
    life = RunLifecycle(hw, run.controller, options, on_cycle=on_cycle)
    rep = life.run()
    n_idle = rep.phases["idle"]
    assert 0 < n_idle <= 100 and rep.phases["track"] > 0  # a late cycle of this host is skipped, not run
    assert life.cycles_planned == 100 + 200  # what a progress display counts to: warm-up and track
    dues = [s[0] for s in seen]
    assert dues == sorted(dues) and len(set(dues)) == len(dues)  # grows, never repeats
    assert all(due == cycle for due, cycle, *_ in seen)  # the row says the cycle it was published as
    idle, after = seen[:n_idle], seen[n_idle:]
    assert all(0 <= s[0] < 100 for s in idle)
    assert all(phase == PHASE_CODES["idle"] for _, _, phase, *_ in idle)
    assert all(phase != PHASE_CODES["idle"] for _, _, phase, *_ in after) and after[0][0] >= 100
    q0 = idle[0][3]
    assert np.all(np.isfinite(q0)) and np.any(q0 != 0.0)  # measured, not a zero-filled row
    for _, _, _, q, torque, pose in idle:
        assert np.all(torque == 0.0) and np.allclose(q, q0, atol=1e-3)  # disabled: the robot stands
        assert np.allclose(pose, rep.start_pose)

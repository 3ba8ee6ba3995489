"""The one cycle step and its stop policy, as every kind of run sees it: each stop condition is
decided in the step, by name, the same in lock-step and in real time, in process and over a bus."""

from __future__ import annotations

import numpy as np
import pytest

from fakes import FakeClock
from edcal.runs import prepare_run
from edcal.simulation import simulate
from plant_emulator.plant import Plant
from rt_controller import laws
from rt_controller.controller import CycleController
from rt_controller.cycle import Phase, SafetyLimits, StopCondition
from rt_controller.hardware.base import FeedbackMissing, HardwareError, HardwareInterface, HardwareSetupError, JointScaling
from rt_controller.hardware.inprocess import InProcessHardware
from rt_controller.loop import ControlLoop
from rt_controller.telemetry.record import empty_records
from rt_controller.tracking import M_MAX_ABS_E, new_metrics
from user_errors import UserError



class Scripted(CycleController):
    """A controller that returns a chosen status at a chosen cycle, or reports a joint error."""

    def __init__(self, status_at: dict[int, int] | None = None, error_at: dict[int, float] | None = None):
        self.torque = np.zeros(4)
        self.records = empty_records(8)
        self.metrics = new_metrics()
        self.status_at = status_at or {}
        self.error_at = error_at or {}
        self.k = -1

    def update(self, k, q, q_dot, ri=0):
        self.k = k
        self.torque[:] = 1.0
        return self.status_at.get(k, laws.STEP_OK)

    def post(self, ri=0, metrics=None):
        m = self.metrics if metrics is None else metrics
        if self.k in self.error_at:
            m[M_MAX_ABS_E] = max(m[M_MAX_ABS_E], self.error_at[self.k])
        return 0


class StubHardware(HardwareInterface):
    """Feedback that is always there, unless the test says otherwise."""

    def __init__(self, missing: set[int] = frozenset(), fail_read_at: int | None = None, fail_write_at: int | None = None):
        self.q = np.zeros(4)
        self.q_dot = np.zeros(4)
        self.reads = 0
        self.writes = []
        self.missing, self.fail_read_at, self.fail_write_at = set(missing), fail_read_at, fail_write_at

    def read(self):
        n = self.reads
        self.reads += 1
        if n == self.fail_read_at:
            raise HardwareError("DriveFault: drive 3 fault")
        if n in self.missing:
            raise FeedbackMissing("no feedback")
        return self.q, self.q_dot

    def held(self):
        return self.q, self.q_dot

    def write(self, torque_nm):
        if len(self.writes) == self.fail_write_at:
            raise HardwareError("BusError: the bus is gone")
        self.writes.append(np.array(torque_nm))


def loop_of(hw, realtime: bool, **limits) -> ControlLoop:
    return ControlLoop(hw, 10000.0, realtime=realtime, limits=SafetyLimits(**limits), clock_ns=FakeClock(), warn=lambda _m: None)


@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_a_non_finite_command_stops_the_run_in_every_pacing(realtime):
    loop = loop_of(StubHardware(), realtime)
    res = loop.run([Phase("track", Scripted(status_at={5: laws.STEP_BAD_COMMAND}), 20)])
    assert res.stop.condition is StopCondition.NON_FINITE_COMMAND
    assert res.stop_reason == "the control law produced a non-finite torque"
    assert res.cycles == 6  # the cycle that produced it ran (its command was zero) and is counted
    assert not res.stop.controlled


@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_a_diverging_joint_error_stops_the_run_in_every_pacing(realtime):
    loop = loop_of(StubHardware(), realtime, diverged_joint_error_rad=0.5)
    res = loop.run([Phase("track", Scripted(error_at={3: 0.4, 7: 0.6}), 20)])
    assert res.stop.condition is StopCondition.DIVERGED
    assert res.stop_reason.startswith("diverged: a joint error exceeded 0.5 rad at cycle 7")
    assert res.cycles == 8


@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_non_finite_feedback_is_counted_and_the_run_goes_on(realtime):
    loop = loop_of(StubHardware(), realtime)
    res = loop.run([Phase("track", Scripted(status_at={2: laws.STEP_BAD_FEEDBACK, 4: laws.STEP_BAD_FEEDBACK}), 10)])
    assert res.stop is None and res.stop_reason == "completed" and res.cycles == 10
    assert loop.stats.bad_feedback == 2


def test_a_hardware_error_on_read_stops_before_the_cycle_runs():
    hw = StubHardware(fail_read_at=4)
    res = loop_of(hw, False).run([Phase("track", Scripted(), 20)])
    assert res.stop.condition is StopCondition.HARDWARE_ERROR
    assert res.stop_reason == "DriveFault: drive 3 fault" and isinstance(res.error, HardwareError)
    assert res.cycles == 4 and len(hw.writes) == 4 and not res.stop.cycle_ran


def test_a_hardware_error_on_write_stops_the_run():
    hw = StubHardware(fail_write_at=2)
    res = loop_of(hw, True).run([Phase("track", Scripted(), 20)])
    assert res.stop.condition is StopCondition.HARDWARE_ERROR and res.stop_reason == "BusError: the bus is gone"


def test_feedback_missing_too_long_stops_and_the_last_cycle_does_not_run():
    hw = StubHardware(missing={3, 4, 5, 6})
    loop = loop_of(hw, False, max_missing_feedback=4)
    res = loop.run([Phase("track", Scripted(), 20)])
    assert res.stop.condition is StopCondition.FEEDBACK_MISSING
    assert res.stop_reason == "feedback missing for 4 cycles in a row"
    assert res.cycles == 6 and loop.stats.feedback_missing == 4


def test_a_stop_request_is_the_only_controlled_stop():
    loop = loop_of(StubHardware(), False)
    loop.request_stop("stopped by test")
    res = loop.run([Phase("track", Scripted(), 20)])
    assert res.stop.condition is StopCondition.REQUESTED and res.stop.controlled and res.cycles == 0


def test_the_in_process_simulation_stops_on_a_following_error_by_the_same_policy():
    result, _ = simulate("dcal", "nominal", 0.5, keep_records=False, overrides={"limits.following_error": 1e-5})
    assert result["stop_reason"].startswith("following error: joint")
    assert "(limit 1e-05 rad)" in result["stop_reason"] and "of the track phase" in result["stop_reason"]
    assert 0 < result["cycles"] < 5000 and not result["stable"]


def test_in_process_hardware_reports_a_plant_that_left_its_workspace():
    run = prepare_run("pd", "nominal", 0.1, keep_records=False)
    plant = Plant(run.desc)
    hw = InProcessHardware(plant, JointScaling.from_description(run.desc))
    hw.read()
    plant.state[0] = 10.0  # metres: far outside anything the mechanism reaches
    with pytest.raises(HardwareError, match="reachable workspace"):
        for _ in range(3):
            hw.read()


def test_a_hardware_interface_must_declare_the_cyclic_calls():
    class NoHeld(HardwareInterface):
        def read(self):
            return np.zeros(4), np.zeros(4)

        def write(self, torque_nm):
            pass

    with pytest.raises(TypeError, match="held"):
        NoHeld()


def test_a_protocol_error_the_user_can_mend_stays_a_user_error():
    class ChannelMissing(UserError):
        pass

    err = HardwareError.caused_by(ChannelMissing("no such channel: can7"))
    assert isinstance(err, HardwareSetupError) and isinstance(err, UserError)
    assert str(err) == "ChannelMissing: no such channel: can7"
    plain = HardwareError.caused_by(RuntimeError("x"))
    assert not isinstance(plain, UserError) and str(plain) == "RuntimeError: x"


@pytest.mark.parametrize("bad", [dict(max_missing_feedback=0), dict(hold_decay=1.0), dict(diverged_joint_error_rad=0.0)])
def test_safety_limits_that_switch_a_protection_off_are_refused(bad):
    with pytest.raises(ValueError):
        SafetyLimits(**bad)

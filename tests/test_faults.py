"""Fault injection: the plan's grammar, and what each injected fault does on the bus.

The bus effects are checked the way a controller meets them: with the driver
(``drivers/cia402/master.py``) against the emulator in lock-step (a thread on python-can's
in-process ``virtual`` bus, bench plant), so the SYNC at which a fault fires is exact. The
power loss needs its own process (``edcal emulate`` over uvcan), stopped by its handle.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import uuid

import can
import numpy as np
import pytest

from drivers.cia402 import DriveFault, FeedbackIntegrityError, FeedbackTimeout, HeartbeatLost
from drivers.cia402.master import Cia402Master
from drivers.cia402.statemachine import State, decode_state
from plant_emulator.drive.bench_plant import BenchPlant
from plant_emulator.emulator import Emulator
from plant_emulator.faults import POWER_LOSS_EXIT_STATUS, FaultPlan, FaultSpecError

# --------------------------------------------------------------------------- the grammar


def test_specs_parse_into_injections():
    plan = FaultPlan.parse([
        "drop:p=0.25,dir=tx,ids=tpdo2+0x701-0x702,from=1.5,until=2",
        "delay:us=300,every=2",
        "corrupt:every=100,mode=garbage,node=3",
        "freeze:joint=2,at=0.5,until=0.7",
        "fault:node=4,sync=20,code=0x7305",
        "die:at=3",
    ], seed=5)
    drop, delay, corrupt, freeze, fault, die = plan.injections
    assert (drop.fraction, drop.received, drop.sent, drop.from_s, drop.until_s) == (0.25, False, True, 1.5, 2.0)
    assert drop.ids == {0x281, 0x282, 0x283, 0x284, 0x701, 0x702}
    assert (delay.delay_s, delay.every) == (300e-6, 2)
    assert (corrupt.every, corrupt.mode, corrupt.node) == (100, "garbage", 3)
    assert (freeze.joint, freeze.at_s, freeze.until_s) == (1, 0.5, 0.7)
    assert (fault.node, fault.at_sync, fault.code) == (4, 20, 0x7305)
    assert (die.at_s, die.status) == (3.0, POWER_LOSS_EXIT_STATUS)
    assert plan.drops_received is False and plan.acts_on_sent and plan.acts_at_sync and plan.acts_between_syncs
    assert len(plan.describe()) == 6 and "EMCY 0x7305" in plan.describe()[4]


@pytest.mark.parametrize("spec,needle", [
    ("explode:at=1", "unknown kind 'explode'"),
    ("drop", "p= is required"),
    ("drop:p=1.5", "fraction from 0 to 1"),
    ("drop:p=0.1,dir=up", "dir must be rx, tx or both"),
    ("drop:p=0.1,ids=tpdo9", "neither an identifier"),
    ("drop:p=0.1,ids=0x900", "11-bit identifiers"),
    ("drop:p=0.1,from=2,until=1", "until must be later than from"),
    ("delay:us=0", "us must be > 0"),
    ("corrupt:mode=length", "needs exactly one of at=T, sync=N or every=N"),
    ("corrupt:at=1,sync=3", "needs exactly one of"),
    ("corrupt:at=1,mode=bits", "mode must be length or garbage"),
    ("freeze:at=1", "joint=J is required"),
    ("freeze:joint=5,at=1", "joint=J is required, J from 1 to 4"),
    ("freeze:joint=1,every=3", "'every' is not a parameter of freeze"),
    ("fault:at=1", "node=N is required"),
    ("fault:node=7,at=1", "one of the emulated node ids"),
    ("fault:node=1,at=1,code=0x10000", "EMCY error code"),
    ("fault:node=1,at=-1", "a time >= 0"),
    ("die:sync=0", "a whole number >= 1"),
    ("die:status=300,at=1", "status must be 1..255"),
    ("die:at=1,at=2", "given twice"),
    ("die:at=1,when=2", "'when' is not a parameter of die"),
    ("die:at", "is not key=value"),
])
def test_bad_specs_say_what_is_wrong(spec, needle):
    with pytest.raises(FaultSpecError) as e:
        FaultPlan.parse([spec])
    assert needle in str(e.value) and spec in str(e.value)


def test_drops_are_reproducible_per_identifier_whatever_else_is_on_the_bus():
    def decisions(seed, interleave):
        plan = FaultPlan.parse(["drop:p=0.5,dir=rx"], seed=seed)
        out = []
        for k in range(200):
            if interleave and k % 3 == 0:
                plan.drop_received(0x701, k, 0.0)  # a heartbeat in between
            out.append(plan.drop_received(0x201, k, 0.0))
        return out

    a = decisions(1, interleave=False)
    assert a == decisions(1, interleave=True)
    assert a != decisions(2, interleave=False)
    assert 60 < sum(a) < 140


# --------------------------------------------------------------------------- on the bus, lock-step


class Rig:
    """Driver and emulator (thread) on a virtual bus, lock-step, bench plant, with a fault plan."""

    def __init__(self, specs, *, seed=0, **master_kw):
        channel = "fi" + uuid.uuid4().hex[:8]
        self.master_bus = can.Bus(interface="virtual", channel=channel)
        self.emu_bus = can.Bus(interface="virtual", channel=channel)
        self.plant = BenchPlant()
        self.plan = FaultPlan.parse(specs, seed=seed)
        self.exits: list[int] = []
        self.emulator = Emulator(self.emu_bus, self.plant, faults=self.plan, exit=self.exits.append)
        kw = dict(feedback_timeout_s=2.0, heartbeat_timeout_factor=10.0, sdo_timeout_s=1.0)
        kw.update(master_kw)
        self.master = Cia402Master(self.master_bus, **kw)
        self.thread = threading.Thread(target=self.emulator.run, daemon=True)
        self.thread.start()

    def bring_up(self):
        m = self.master
        m.discover(2.0)
        m.configure()
        m.start()
        m.enable()
        return m

    def cycles_until_sync(self, k, torque=None):
        """Cycle until the master has sent ``k`` SYNC (the emulator's SYNC count, lock-step)."""
        while self.master.sync_count < k:
            self.master.cycle(torque)

    def close(self):
        self.emulator.request_stop()
        self.thread.join(5)
        assert not self.thread.is_alive()
        self.master_bus.shutdown()
        self.emu_bus.shutdown()


@pytest.fixture
def make_rig():
    rigs = []

    def make(specs, **kw):
        rigs.append(Rig(specs, **kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def test_dropped_feedback_frames_time_the_master_out(make_rig):
    rig = make_rig(["drop:p=1,dir=tx,ids=0x283,from_sync=20"], feedback_timeout_s=0.2)
    m = rig.bring_up()
    rig.cycles_until_sync(19)
    with pytest.raises(FeedbackTimeout) as e:
        for _ in range(5):
            m.cycle()
    assert e.value.missing_nodes == [3]
    report = rig.emulator.report()
    assert report.frames_dropped_sent >= 1 and report.injections[0]["frames"] == report.frames_dropped_sent


def test_dropped_commands_are_held_then_the_rpdo_watchdog_faults_the_drive(make_rig):
    rig = make_rig(["drop:p=1,dir=rx,ids=rpdo1,from_sync=20"])
    m = rig.bring_up()
    tau = np.array([1_000_000, 2_000_000, 0, 0], np.int64)
    rig.cycles_until_sync(19, tau)
    with pytest.raises(DriveFault) as e:
        for _ in range(30):
            m.cycle(np.zeros(4, np.int64))  # zero torque that never arrives
    assert e.value.emcy_code == 0x8250
    nodes = {n.node_id: n for n in rig.emulator.report().nodes}
    # The drives kept applying the last torque they had been given until the watchdog.
    assert all(n.traffic.rpdo_held == 10 for n in nodes.values())
    assert rig.emulator.report().frames_dropped_received >= 40


def test_a_wrong_length_frame_is_counted_by_the_master(make_rig):
    rig = make_rig(["corrupt:sync=30,mode=length,node=2"], feedback_timeout_s=0.2)
    m = rig.bring_up()
    rig.cycles_until_sync(29)
    assert m.counters.wrong_length == 0
    with pytest.raises(FeedbackTimeout) as e:
        m.cycle()
    assert e.value.missing_nodes == [2] and m.counters.wrong_length == 1
    assert rig.emulator.report().frames_corrupted == 1


def test_garbage_bytes_arrive_as_feedback(make_rig):
    rig = make_rig(["corrupt:every=40,mode=garbage,node=1"], seed=3)
    m = rig.bring_up()
    rig.cycles_until_sync(39)
    assert m.position_counts[0] == 0  # the bench plant at rest
    # random bytes are a position no velocity explains: the master names them (section 7)
    with pytest.raises(FeedbackIntegrityError, match=r"drive 1: feedback TPDO 0x281 of SYNC 40: position"):
        m.cycle()
    garbage = (int(m.position_counts[0]), int(m.velocity_counts_per_s[0]))
    assert garbage != (0, 0) and list(m.position_counts[1:]) == [0, 0, 0]
    m.cycle()
    assert m.position_counts[0] == 0  # the next SYNC is clean
    assert m.counters.position_jump == 1
    assert rig.emulator.report().injections[0]["fired"] == 1


def test_a_frozen_encoder_reports_a_constant_position(make_rig):
    rig = make_rig(["freeze:joint=1,sync=30"])
    m = rig.bring_up()
    tau = np.array([3_000_000, 3_000_000, 0, 0], np.int64)
    rig.cycles_until_sync(29, tau)
    m.cycle(tau)
    frozen = int(m.position_counts[0])
    moving = int(m.position_counts[1])
    for _ in range(20):
        m.cycle(tau)
        assert m.position_counts[0] == frozen and m.velocity_counts_per_s[0] == 0
    assert m.position_counts[1] > moving > 0
    assert rig.plant.q[0] > rig.plant.q[1] * 0.99  # the joint itself still moves


def test_an_injected_drive_fault_reaches_the_master(make_rig):
    rig = make_rig(["fault:node=2,at=0.003,code=0x5000"])  # plant time: the 30th SYNC
    m = rig.bring_up()
    with pytest.raises(DriveFault) as e:
        for _ in range(60):
            m.cycle()
    assert (e.value.node, e.value.emcy_code) == (2, 0x5000)
    report = rig.emulator.report()
    assert [f.emcy_code for f in report.nodes[1].faults] == [0x5000]
    assert not any(n.faults for i, n in enumerate(report.nodes) if i != 1)
    assert report.injections[0]["fired"] == 1 and report.injections[0]["first_s"] == pytest.approx(0.003)
    assert "fault:node=2,at=0.003,code=0x5000: fired 1 time(s)" in report.format_text()


def test_delayed_feedback_arrives_after_the_masters_deadline(make_rig):
    rig = make_rig(["delay:us=150000,from_sync=30,until_sync=31"], feedback_timeout_s=0.03)
    m = rig.bring_up()
    rig.cycles_until_sync(29)
    with pytest.raises(FeedbackTimeout):
        m.cycle()
    m.pump(0.4)  # the held frames come in now, too late for their SYNC
    assert m.counters.stale_feedback == 4
    assert rig.emulator.report().syncs_delayed == 1


def test_power_loss_calls_exit_and_silences_the_drives(make_rig):
    rig = make_rig(["die:sync=25,status=9"], feedback_timeout_s=0.2)
    m = rig.bring_up()
    with pytest.raises(FeedbackTimeout):
        for _ in range(40):
            m.cycle()
    assert rig.exits == [9]
    rig.thread.join(5)
    assert rig.emulator.report().stop_reason.startswith("power loss injected")


# --------------------------------------------------------------------------- a process that dies


def test_the_emulator_process_dies_without_a_goodbye(uvcan_channel, tmp_path):
    report = tmp_path / "report.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "edcal", "emulate", "--interface", "uvcan", "--channel", uvcan_channel,
         "--lockstep", "--plant", "bench", "--quiet", "--json", str(report), "--inject", "die:sync=40"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with can.Bus(interface="uvcan", channel=uvcan_channel) as bus:
            m = Cia402Master(bus, feedback_timeout_s=0.5, heartbeat_timeout_factor=3.0, sdo_timeout_s=2.0)
            m.discover(20.0)
            m.configure()
            m.start()
            m.enable()
            with pytest.raises((FeedbackTimeout, HeartbeatLost)):
                for _ in range(200):
                    m.cycle()
            assert m.sync_count == 40  # lock-step: it died at its 40th SYNC, before answering it
            assert all(decode_state(int(s)) is State.OPERATION_ENABLED for s in m.statusword)  # no goodbye
            out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == POWER_LOSS_EXIT_STATUS
    assert "injected power loss" in err and not report.exists() and "emulator stopped" not in out


def test_injections_are_listed_in_the_json_report(tmp_path):
    from edcal.cli import main

    out = tmp_path / "r.json"
    assert main(["emulate", "--interface", "virtual", "--channel", "fi" + uuid.uuid4().hex[:6], "--lockstep",
                 "--plant", "bench", "--duration", "0.2", "--quiet", "--json", str(out),
                 "--inject", "fault:node=1,sync=5", "--inject", "drop:p=0.5,dir=tx"]) == 0
    report = json.loads(out.read_text())
    assert [i["spec"] for i in report["injections"]] == ["fault:node=1,sync=5", "drop:p=0.5,dir=tx"]
    assert report["injections"][0]["fired"] == 0  # no SYNC on an empty bus
    assert report["injections"][1]["fired"] == report["frames_dropped_sent"] > 0  # boot-ups, heartbeats

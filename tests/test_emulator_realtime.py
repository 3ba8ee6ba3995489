"""The emulator in real time: plant time follows the clock, the robot moves between SYNCs,
late commands are held, and the drives' watchdogs run on the clock.

Most tests drive the emulator frame by frame with a fake clock (no threads, no timing): the
test moves the clock and calls ``Emulator.service`` as the receive loop does between frames,
so every assertion is about behaviour. The last test runs ``edcal emulate`` in real time in
its own process over uvcan at 1 kHz (a rate this machine holds) against the driver.
"""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from drivers.cia402 import DriveFault, sdo
from drivers.cia402.master import Cia402Master
from drivers.cia402.setup import DriveSetup
from drivers.cia402.statemachine import State, decode_state
from plant_emulator.drive.bench_plant import BenchPlant
from plant_emulator.emulator import Emulator
from plant_emulator.faults import FaultPlan

PERIOD = 1e-4
TORQUE_UNM = 20_000_000  # 20 N m: 200 rad/s^2 on the bench joints


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class RecordingBus(can.BusABC):
    """Keeps what the emulator sends; the test hands it frames through ``Emulator.handle``."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, int, bytes]] = []
        self.clock = None
        super().__init__(channel="recording")

    def send(self, msg, timeout=None) -> None:
        self.sent.append((self.clock(), msg.arbitration_id, bytes(msg.data)))

    def _recv_internal(self, timeout):
        return None, False


_BUSES: list[RecordingBus] = []


@pytest.fixture(autouse=True)
def _shut_buses():
    yield
    while _BUSES:
        _BUSES.pop().shutdown()


class Rig:
    """One emulator (real time unless ``lockstep``), a fake clock, and a master made of frames."""

    def __init__(self, plant, *, faults=None, lockstep=False, **kw):
        self.clock = FakeClock()
        self.bus = RecordingBus()
        _BUSES.append(self.bus)
        self.bus.clock = self.clock
        self.plant = plant
        self.emu = Emulator(self.bus, plant, lockstep=lockstep, clock=self.clock, cycle_period_s=PERIOD,
                            faults=faults, **kw)
        self.emu.start()
        self.emu.service(0.0)

    def frame(self, cob_id: int, data: bytes = b"") -> None:
        self.emu.handle(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False), self.clock.t)

    def wait(self, seconds: float, step: float = 2e-5) -> None:
        """Let time pass as the receive loop sees it: service() every ``step``."""
        end = self.clock.t + seconds
        while self.clock.t < end - 1e-12:
            self.clock.t = min(end, self.clock.t + step)
            self.emu.service(self.clock.t)

    def rpdos(self, controlword: int, torque_unm: int) -> None:
        for node in (1, 2, 3, 4):
            self.frame(0x200 + node, struct.pack("<Hi", controlword, torque_unm))

    def cycle(self, torque_unm: int = 0, *, rpdo: bool = True, gap: float = PERIOD) -> None:
        if rpdo:
            self.rpdos(0x0F, torque_unm)
        self.frame(0x080)
        self.wait(gap)

    def enable(self) -> None:
        for node in (1, 2, 3, 4):
            self.frame(0x600 + node, sdo.initiate_download_expedited(0x6060, 0, b"\x0a"))
        self.frame(0x000, b"\x01\x00")
        for cw in (0x06, 0x07, 0x0F):
            self.rpdos(cw, 0)
            self.frame(0x080)
            self.wait(PERIOD)
        assert all(n.state is State.OPERATION_ENABLED for n in self.emu.nodes)

    def sent(self, first_id: int, since: float = -1.0) -> list[tuple[float, int, bytes]]:
        return [f for f in self.bus.sent if first_id <= f[1] < first_id + 0x80 and f[0] >= since]


def positions(rig: Rig) -> list[int]:
    """Position actual of each drive in its last TPDO2."""
    last = {}
    for _, cob_id, data in rig.sent(0x280):
        last[cob_id] = struct.unpack("<ii", data)[0]
    return [last[0x281 + i] for i in range(4)]


def bench_plant() -> BenchPlant:
    # Strong viscous friction (time constant 0.1 s), so coasting to rest is quick to see.
    return BenchPlant(PERIOD, inertia_kg_m2=0.1, viscous_nm_s_per_rad=1.0)


# --------------------------------------------------------------------------- plant time


def test_plant_time_follows_the_clock_through_jitter_and_gaps():
    from plant_emulator.plant import build_plant

    plant = build_plant(None, "nominal", PERIOD)
    rig = Rig(plant)
    rig.enable()
    rng = np.random.default_rng(1)
    for k in range(600):
        gap = PERIOD * (1 + 0.3 * rng.standard_normal()) if k % 50 else 7.3 * PERIOD  # late SYNCs too
        rig.cycle(0, gap=max(gap, 1e-6))
    report = rig.emu.report()
    wall = rig.clock.t - rig.emu.plant_clock.first_sync
    # Integrated up to the last SYNC or between-SYNC step, minus less than one sub-step.
    assert wall - 1.5 * PERIOD - 1e-4 <= plant.time_s <= wall + 1e-9
    assert report.mode == "real time" and report.plant_advances >= 12  # the 7.3-period gaps
    assert report.wall_since_first_sync_s == pytest.approx(wall)
    assert report.timing["sync_interval"]["n"] == report.syncs - 1
    assert report.timing["sync_interval"]["max"] == pytest.approx(7.3 * PERIOD * 1e6, rel=1e-6)


def _robot_run(lockstep: bool, jitter_s: float, *, seed: int = 1, cycles: int = 400, **kw):
    """A closed loop of frames on the robot plant: SYNC at k periods (+- jitter), RPDOs 30 us
    later; returns the TPDO2 of each SYNC, the plant time just before each SYNC, the rig."""
    from plant_emulator.plant import build_plant

    plant = build_plant(None, "nominal", PERIOD, substeps=kw.pop("substeps", 1))
    rig = Rig(plant, lockstep=lockstep, **kw)
    for node in (1, 2, 3, 4):
        rig.frame(0x600 + node, sdo.initiate_download_expedited(0x6060, 0, b"\x0a"))
    rig.frame(0x000, b"\x01\x00")
    rng = np.random.default_rng(seed)
    start = rig.clock.t + 1e-3
    feedback, before = [], []
    for k in range(cycles):
        rig.wait(start + k * PERIOD + jitter_s * rng.uniform(-1.0, 1.0) - rig.clock.t, step=5e-6)
        before.append(plant.time_s)
        mark = len(rig.bus.sent)
        rig.frame(0x080)
        feedback.append([(c, d) for _, c, d in rig.bus.sent[mark:] if 0x281 <= c <= 0x284])
        rig.wait(3e-5, step=5e-6)
        tq = int(8e6 * np.sin(k / 40.0))
        for node in (1, 2, 3, 4):
            cw = (0x06, 0x07, 0x0F)[min(k, 2)]
            rig.frame(0x200 + node, struct.pack("<Hi", cw, tq if node % 2 else -tq))
    return feedback, before, rig


@pytest.mark.parametrize("jitter_s", [0.0, 8e-6])
def test_a_sub_stepped_plant_steps_between_syncs_and_a_sync_on_time_sees_the_lock_step_plant(jitter_s):
    """Real time, the plant stepped between SYNCs (advance_step_s): each step is integrated
    before the SYNC it ends at, so the SYNC only latches the encoders; SYNCs within a few
    microseconds of their time see the lock-step run exactly (one sub-step per period)."""
    lock, _, _ = _robot_run(True, 0.0)
    real, before, rig = _robot_run(False, jitter_s, advance_step_s=PERIOD)
    assert real == lock
    assert before[1:] == pytest.approx([k * PERIOD for k in range(1, len(before))], abs=1e-12)
    report = rig.emu.report()
    assert report.plant_advances >= len(before) - 2  # one step between each two SYNC


def test_with_sub_steps_a_sync_integrates_at_most_one():
    _, before, rig = _robot_run(False, 5e-6, advance_step_s=PERIOD / 4, substeps=4, cycles=200)
    h = PERIOD / 4
    for k, t in enumerate(before[1:], 1):
        assert k * PERIOD - h - 1e-12 <= t <= k * PERIOD + 1e-12, k
    assert rig.emu.report().plant_advances >= 3 * (len(before) - 2)


def test_advance_step_is_checked():
    with pytest.raises(ValueError, match="advance_step_s"):
        Rig(bench_plant(), advance_step_s=2 * PERIOD)


def test_without_sync_the_plant_integrates_on_its_own():
    plant = bench_plant()
    rig = Rig(plant)
    rig.enable()
    rig.cycle(TORQUE_UNM)
    t0, q0 = plant.time_s, plant.q.copy()
    rig.wait(5 * PERIOD)  # no SYNC, the drive watchdog (10 periods) has not fired yet
    assert plant.time_s - t0 == pytest.approx(5 * PERIOD, abs=1.6 * PERIOD)
    assert np.all(plant.q > q0)


# --------------------------------------------------------------------------- a late or silent controller


def test_a_silent_controller_meets_the_held_torque_then_the_rpdo_watchdog():
    plant = bench_plant()
    rig = Rig(plant)
    rig.enable()
    for _ in range(100):
        rig.cycle(TORQUE_UNM)
    mark = rig.clock.t
    previous = positions(rig)
    for k in range(1, 10):  # SYNC keeps coming, RPDOs do not
        rig.cycle(rpdo=False)
        now = positions(rig)
        assert all(b > a for a, b in zip(previous, now)), k  # still pushed by the held torque
        previous = now
        assert list(plant.torque) == [20.0] * 4
    assert not rig.sent(0x080, since=mark)
    rig.cycle(rpdo=False)  # the 10th SYNC without a command
    emcy = rig.sent(0x080, since=mark)
    assert sorted(c for _, c, _ in emcy) == [0x081, 0x082, 0x083, 0x084]
    assert all(int.from_bytes(d[:2], "little") == 0x8250 for _, _, d in emcy)
    assert list(plant.torque) == [0.0] * 4
    speeds = []
    for _ in range(30):  # torque off: it coasts to rest under friction, still integrated
        rig.cycle(rpdo=False, gap=10 * PERIOD)
        speeds.append(plant.qd[0])
    assert speeds[0] > 0 and all(b < a for a, b in zip(speeds, speeds[1:]))
    report = rig.emu.report()
    assert all(n.traffic.rpdo_held == 10 for n in report.nodes) and report.rpdo_held == 40


def test_a_late_command_is_applied_at_the_next_sync_and_counted():
    plant = bench_plant()
    rig = Rig(plant)
    rig.enable()
    rig.cycle(TORQUE_UNM)
    rig.rpdos(0x0F, 500_000)  # meant for the SYNC that just went, arrived after it
    rig.rpdos(0x0F, 1_000_000)  # this period's
    rig.cycle(rpdo=False)
    assert list(plant.torque) == [1.0] * 4
    report = rig.emu.report()
    assert report.rpdo_overwritten == 4 and report.rpdo_held == 0


def test_sync_loss_faults_between_syncs_and_the_robot_coasts():
    plant = bench_plant()
    rig = Rig(plant)
    rig.enable()
    for _ in range(20):
        rig.cycle(TORQUE_UNM)
    mark = rig.clock.t
    t_mark = plant.time_s
    rig.wait(9 * PERIOD)  # 0x2100:02 = 10 nominal periods of 0x1006 = 100 us
    assert not rig.sent(0x080, since=mark) and list(plant.torque) == [20.0] * 4
    rig.wait(2 * PERIOD)
    emcy = rig.sent(0x080, since=mark)
    assert sorted(c for _, c, _ in emcy) == [0x081, 0x082, 0x083, 0x084]
    assert all(int.from_bytes(d[:2], "little") == 0x8700 for _, _, d in emcy)
    assert list(plant.torque) == [0.0] * 4  # at once, not at a next SYNC
    status = [struct.unpack("<H", d)[0] for _, c, d in rig.sent(0x180, since=mark) if c == 0x181]
    assert decode_state(status[-1]) is State.FAULT
    speed = plant.qd[0]
    rig.wait(0.05, step=1e-4)
    assert 0 < plant.qd[0] < speed * 0.7  # coasting to rest: exp(-0.05 / 0.1)
    assert plant.time_s - t_mark == pytest.approx(rig.clock.t - mark, abs=2 * PERIOD)


def test_a_timed_fault_fires_between_syncs_in_real_time():
    plant = bench_plant()
    rig = Rig(plant, faults=FaultPlan.parse(["fault:node=3,at=0.5"]))
    for node in (1, 2, 3, 4):  # SYNC watchdog off: no SYNC for half a second here
        rig.frame(0x600 + node, sdo.initiate_download_expedited(0x2100, 2, b"\0\0"))
    rig.enable()
    rig.cycle(TORQUE_UNM)
    rig.wait(0.5 - rig.clock.t - 3e-4)  # wall time since start, SYNC or not
    assert not rig.emu.nodes[2].faults
    rig.wait(4e-4)
    assert [f.emcy_code for f in rig.emu.nodes[2].faults] == [0x1000]
    assert list(plant.torque) == [20.0, 20.0, 0.0, 20.0]


def test_ratings_in_the_object_dictionary_come_from_the_plant():
    plant = BenchPlant(PERIOD, peak_torque_nm=50.0, continuous_torque_nm=10.0, max_speed_rpm=300.0)
    rig = Rig(plant)
    node = rig.emu.nodes[0]
    assert (node.read(0x6072), node.read(0x6076), node.read(0x2110, 1), node.read(0x2110, 2)) == (5000, 10000, 50000, 10000)
    assert (node.read(0x6080), node.read(0x2100, 4), node.read(0x608F, 1)) == (300, 300, 1_280_000)
    assert node.od.entry(0x6071).high == 5000
    rig.frame(0x000, b"\x81\x01")  # reset node: back to the rated values, not the EDS's
    assert node.read(0x6076) == 10000 and node.boots == 2


def test_ratings_of_the_robot_description():
    from plant_emulator.plant import build_plant

    plant = build_plant(None, "nominal", PERIOD)
    node = Rig(plant).emu.nodes[3]
    d = plant.desc
    assert node.read(0x2110, 1) == round(d.peak_torque * 1e3)
    assert node.read(0x2110, 2) == node.read(0x6076) == round(d.continuous_torque * 1e3)
    assert node.read(0x2110, 3) == round(d.i2t_time * 1e3)
    assert node.read(0x6072) == round(d.peak_torque / d.continuous_torque * 1e3)
    assert node.read(0x608F, 1) == d.counts_per_rev and node.read(0x2100, 4) == round(d.max_speed_rpm)


# --------------------------------------------------------------------------- a real-time process


def test_real_time_process_at_1_khz_with_the_driver(uvcan_channel, tmp_path):
    """Behaviour only: plant time tracks wall time, a silent master meets the RPDO watchdog,
    a master that stops SYNC meets the SYNC watchdog; no timing is asserted."""
    report_path = tmp_path / "report.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "edcal", "emulate", "--interface", "uvcan", "--channel", uvcan_channel,
         "--plant", "bench", "--cycle-period-us", "1000", "--quiet", "--json", str(report_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Watchdogs generous against this machine's stalls (tens of ms): 100 SYNC, 100 periods.
    setup = DriveSetup(cycle_period_us=1000, rpdo_watchdog_syncs=100, sync_watchdog_periods=100)
    try:
        with can.Bus(interface="uvcan", channel=uvcan_channel) as bus:
            m = Cia402Master(bus, setup=setup, feedback_timeout_s=0.5, heartbeat_timeout_factor=10.0,
                             sdo_timeout_s=2.0)
            m.discover(20.0)
            m.configure()
            m.start()
            m.enable()
            tau = np.full(4, 1_000_000, np.int64)

            def paced(n, write=True):
                next_t = time.monotonic()
                for _ in range(n):
                    m.read()
                    if write:
                        m.write(tau)
                    next_t += 1e-3
                    while time.monotonic() < next_t:
                        pass

            paced(300)
            before = m.position_counts.copy()
            with pytest.raises(DriveFault) as e:
                paced(400, write=False)  # SYNC only: the held torque keeps pushing
            assert e.value.emcy_code == 0x8250
            assert np.all(m.position_counts > before)
            m.fault_reset()
            m.enable()
            paced(100)
            m.pump(0.4)  # no SYNC for 400 periods: the SYNC watchdog faults every drive
            assert {r.code for r in m.emcy_log if r.code} == {0x8250, 0x8700}
            assert all(decode_state(int(s)) in (State.FAULT, State.FAULT_REACTION_ACTIVE) for s in m.statusword)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    report = json.loads(report_path.read_text())
    assert report["mode"] == "real time"
    wall = report["wall_since_first_sync_s"]
    assert abs(report["plant_time_s"] - wall) < 0.05 * wall  # generous: plant time tracks wall time
    assert report["plant_advances"] > 0  # it integrated on its own while SYNC was away
    for n in report["nodes"]:
        assert [f["emcy_code"] for f in n["faults"]] == [0x8250, 0x8700]
        assert n["traffic"]["rpdo_held"] >= 100

"""The emulator's bus orchestration, and emulator + driver in separate processes.

The process tests run over every transport of ``can_transport`` (uvcan always,
SocketCAN vcan0 where the kernel has it); the emulator is ``edcal emulate`` in its own
process, stopped by the test through its handle.
"""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass

import can
import canopen
import numpy as np
import pytest

from drivers.cia402.master import Cia402Master
from drivers.cia402.od import default_eds_path
from drivers.cia402.statemachine import State, decode_state
from plant_emulator.emulator import Emulator

# --------------------------------------------------------------------------- in-process orchestration


@dataclass
class Feedback:
    position_counts: np.ndarray
    velocity_counts_per_s: np.ndarray
    torque_actual_nm: np.ndarray
    torque_limited: np.ndarray


class RecordingPlant:
    """Test double: records what the emulator hands it and returns a scripted feedback."""

    cycle_period_s = 1e-4

    def __init__(self):
        self.calls: list[tuple[list[int], list[bool]]] = []
        self.time_s = 0.0

    def sync(self, target_torque_unm, enabled):
        assert target_torque_unm.dtype == np.int64 and enabled.dtype == bool
        self.calls.append((list(target_torque_unm), list(enabled)))
        self.time_s += self.cycle_period_s
        k = len(self.calls)
        return Feedback(np.array([k, 10 * k, -k, 0], np.int64), np.array([1, 2, 3, 4], np.int64),
                        np.zeros(4), np.array([False, False, True, False]))


class Wire:
    """A virtual bus pair: the emulator on one end, the test on the other."""

    def __init__(self):
        channel = "eb" + uuid.uuid4().hex[:8]
        self.emu_bus = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)

    def send(self, cob_id, data=b""):
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def drain(self, emulator: Emulator) -> list[can.Message]:
        while (msg := self.emu_bus.recv(0)) is not None:
            emulator.handle(msg)
        out = []
        while (msg := self.bus.recv(0.01)) is not None:
            out.append(msg)
        return out

    def close(self):
        self.emu_bus.shutdown()
        self.bus.shutdown()


@pytest.fixture
def wire():
    w = Wire()
    yield w
    w.close()


def _sdo_write(wire, emulator, node, index, sub, payload):
    from drivers.cia402 import sdo

    wire.send(0x600 + node, sdo.initiate_download_expedited(index, sub, payload))
    replies = [m for m in wire.drain(emulator) if m.arbitration_id == 0x580 + node]
    assert replies and replies[0].data[0] == 0x60, replies


def test_sync_runs_command_plant_feedback_in_order(wire):
    plant = RecordingPlant()
    emu = Emulator(wire.emu_bus, plant)
    emu.start()
    boot = wire.drain(emu)
    assert sorted(m.arbitration_id for m in boot) == [0x701, 0x702, 0x703, 0x704]
    for node in (1, 2, 3, 4):
        _sdo_write(wire, emu, node, 0x6060, 0, b"\x0a")
    wire.send(0x000, b"\x01\x00")  # start all
    for node in (2, 3):
        for cw in (6, 7, 15):
            _sdo_write(wire, emu, node, 0x6040, 0, bytes((cw, 0)))
    wire.drain(emu)
    wire.send(0x203, (0x0F).to_bytes(2, "little") + (7_000_000).to_bytes(4, "little", signed=True))
    wire.drain(emu)
    assert plant.calls == []  # the RPDO waits for the SYNC
    wire.send(0x080)
    frames = wire.drain(emu)
    assert plant.calls == [([0, 0, 7_000_000, 0], [False, True, True, False])]
    tpdo2 = {m.arbitration_id: m.data for m in frames if 0x281 <= m.arbitration_id <= 0x284}
    assert sorted(tpdo2) == [0x281, 0x282, 0x283, 0x284]
    assert int.from_bytes(tpdo2[0x282][0:4], "little", signed=True) == 10
    assert int.from_bytes(tpdo2[0x283][0:4], "little", signed=True) == -1
    status3 = [m.data for m in frames if m.arbitration_id == 0x183]
    assert status3 and int.from_bytes(status3[-1], "little") & (1 << 11)  # internal limit active
    # Joints whose drive is not enabled get no torque, whatever their RPDO says.
    wire.send(0x201, (0x0F).to_bytes(2, "little") + (9).to_bytes(4, "little"))
    wire.send(0x080)
    wire.drain(emu)
    assert plant.calls[-1] == ([0, 0, 7_000_000, 0], [False, True, True, False])
    report = emu.report()
    assert report.syncs == 2 and report.plant_time_s == pytest.approx(2e-4)
    assert [n.syncs for n in report.nodes] == [2, 2, 2, 2]


class SplitRecordingPlant(RecordingPlant):
    """A plant offering the two halves of a SYNC; records the order of the calls."""

    def sample(self):
        self.calls.append("sample")
        self.time_s += self.cycle_period_s
        k = sum(1 for c in self.calls if c == "sample")
        self._fb = Feedback(np.array([k, 10 * k, -k, 0], np.int64), np.array([1, 2, 3, 4], np.int64),
                            np.zeros(4), np.zeros(4, bool))
        return self._fb

    def apply(self, target_torque_unm, enabled):
        assert target_torque_unm.dtype == np.int64 and enabled.dtype == bool
        self.calls.append((list(target_torque_unm), list(enabled)))
        self._fb.torque_limited[:] = [abs(t) > 5_000_000 for t in target_torque_unm]
        return self._fb.torque_limited


def test_the_feedback_goes_out_before_the_drives_bookkeeping(wire):
    """TPDO2 first; the TPDO1/EMCY this SYNC causes after them; the plant sampled before the
    commands are latched and applied."""
    plant = SplitRecordingPlant()
    emu = Emulator(wire.emu_bus, plant)
    emu.start()
    for node in (1, 2, 3, 4):
        _sdo_write(wire, emu, node, 0x6060, 0, b"\x0a")
        _sdo_write(wire, emu, node, 0x2100, 1, b"\x02\x00")  # RPDO watchdog: 2 SYNC
    wire.send(0x000, b"\x01\x00")
    for cw in (6, 7, 15):
        for node in (1, 2, 3, 4):
            wire.send(0x200 + node, cw.to_bytes(2, "little") + (0).to_bytes(4, "little"))
        wire.send(0x080)
    wire.drain(emu)
    plant.calls.clear()
    wire.send(0x203, (0x0F).to_bytes(2, "little") + (7_000_000).to_bytes(4, "little", signed=True))
    wire.send(0x080)  # node 3: the internal limit bit changes (TPDO1); the others hold
    frames = [m.arbitration_id for m in wire.drain(emu)]
    assert plant.calls == ["sample", ([0, 0, 7_000_000, 0], [True, True, True, True])]
    assert frames == [0x281, 0x282, 0x283, 0x284, 0x183]
    wire.send(0x080)  # the 2nd SYNC without RPDO for nodes 1, 2, 4: watchdog faults, after the TPDO2
    frames = [m.arbitration_id for m in wire.drain(emu)]
    assert frames[:4] == [0x281, 0x282, 0x283, 0x284]
    assert sorted(frames[4:]) == sorted([0x081, 0x181, 0x082, 0x182, 0x084, 0x184])
    assert plant.calls[-1] == ([0, 0, 7_000_000, 0], [False, False, True, False])


def test_the_fused_feedback_on_uvcan_sends_what_the_general_path_sends(uvcan_channel):
    """On uvcan the emulator packs the default TPDO2 straight into its frames; the frames are
    those of the general path (fusing off, virtual bus), through remapping, NMT and saturation."""
    from plant_emulator.drive.bench_plant import BenchPlant

    def script():
        yield [(0x600 + n, bytes((0x2F, 0x60, 0x60, 0, 10, 0, 0, 0))) for n in (1, 2, 3, 4)]
        yield [(0x000, b"\x01\x00")]
        for k in range(80):
            frames = [(0x200 + n, struct.pack("<Hi", (6, 7, 15)[min(k, 2)], 30_000_000 * (-1) ** n))
                      for n in (1, 2, 3, 4)]

            if k == 20:  # node 2: TPDO2 velocity first (not the fused case), then back at 40
                frames += _remap_frames(2, (0x606C0020, 0x60640020))
            if k == 40:
                frames += _remap_frames(2, (0x60640020, 0x606C0020))
            if k == 30:
                frames.append((0x000, b"\x02\x04"))  # node 4 stopped, started again at 35
            if k == 35:
                frames.append((0x000, b"\x01\x04"))
            yield frames + [(0x080, b"")]

    def run(emu_bus, peer_recv, fuse):
        # joint 4 crosses the i32 range of 0x6064 (the drives saturate) after about 50 SYNC
        near_limit = (2**31 - 1 - 800) / 1_280_000 * 2 * np.pi
        plant = BenchPlant(1e-4, initial_q_rad=np.array([0.0, 1.0, -2.0, near_limit]))
        emu = Emulator(emu_bus, plant)
        emu.sync.fuse = fuse  # white box: the general path on the virtual bus, for comparison
        emu.start()
        fused = []
        bookkeeping = emu.sync._bookkeeping  # white box: which SYNCs took the fused packing

        def spy(*args):
            fused.append(args[6])
            return bookkeeping(*args)
        emu.sync._bookkeeping = spy
        out = []
        for frames in script():
            for cob_id, data in frames:
                emu.handle(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
            out.append(peer_recv())
        return out, sum(fused)

    import uuid as _uuid
    virtual = "fv" + _uuid.uuid4().hex[:8]
    with can.Bus(interface="virtual", channel=virtual) as a, can.Bus(interface="virtual", channel=virtual) as b:
        expected, general_fused = run(a, lambda: [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: b.recv(0), None)],
                                      False)
    with can.Bus(interface="uvcan", channel=uvcan_channel) as a, can.Bus(interface="uvcan", channel=uvcan_channel) as b:
        got, fused = run(a, lambda: [(f[0], bytes(f[2])) for f in iter(lambda: b.recv_raw(0.01), None)], True)
    assert general_fused == 0
    assert got == expected
    assert 20 < fused < 60  # the fused packing ran, and not while node 2 or 4 could not use it
    last = {c: d for frames in got for c, d in frames if c == 0x284}
    assert struct.unpack("<ii", last[0x284])[0] == 2**31 - 1


def _remap_frames(node: int, entries: tuple[int, ...]) -> list[tuple[int, bytes]]:
    def dl(index, sub, value, size):
        return (0x600 + node, bytes(({1: 0x2F, 4: 0x23}[size], index & 0xFF, index >> 8, sub))
                + value.to_bytes(4, "little"))
    frames = [dl(0x1801, 1, 0xC0000280 + node, 4), dl(0x1A01, 0, 0, 1)]
    frames += [dl(0x1A01, k, m, 4) for k, m in enumerate(entries, 1)]
    return frames + [dl(0x1A01, 0, len(entries), 1), dl(0x1801, 1, 0x40000280 + node, 4)]


def test_nmt_routing_and_unknown_frames_are_counted(wire):
    emu = Emulator(wire.emu_bus, RecordingPlant())
    emu.start()
    wire.drain(emu)
    wire.send(0x000, b"\x01\x02")  # start node 2 only
    wire.send(0x123, b"\x00")
    wire.send(0x605, bytes(8))  # SDO to a node that is not emulated
    wire.bus.send(can.Message(arbitration_id=0x18FF0001, data=b"\0", is_extended_id=True))
    wire.drain(emu)
    assert [n.nmt_state for n in emu.nodes] == [0x7F, 0x05, 0x7F, 0x7F]
    r = emu.report()
    assert (r.unknown_id, r.extended_id) == (2, 1)
    d = r.to_dict()
    assert d["nodes"][1]["nmt_state"] == "OPERATIONAL" and d["unknown_id"] == 2
    json.dumps(d)  # the end report is JSON-ready


def test_the_synchronous_rpdo_identifiers_follow_the_transmission_type(wire):
    """The lock-step loop sends a SYNC's feedback ahead only when every frame before the SYNC
    is a synchronous RPDO (Router.sync_rpdo_ids): an RPDO made event-driven leaves that set."""
    emu = Emulator(wire.emu_bus, RecordingPlant())
    emu.start()
    wire.drain(emu)
    assert emu.router.sync_rpdo_ids == {0x201, 0x202, 0x203, 0x204}
    _sdo_write(wire, emu, 2, 0x1400, 2, bytes([255]))  # RPDO1 of node 2: event-driven
    assert emu.router.sync_rpdo_ids == {0x201, 0x203, 0x204}
    _sdo_write(wire, emu, 2, 0x1400, 2, bytes([1]))
    assert emu.router.sync_rpdo_ids == {0x201, 0x202, 0x203, 0x204}


def test_cycle_period_mismatch_is_reported(wire):
    emu = Emulator(wire.emu_bus, RecordingPlant())
    emu.start()
    for node in (1, 2, 3, 4):
        _sdo_write(wire, emu, node, 0x1006, 0, (250).to_bytes(4, "little"))
    wire.send(0x080)
    wire.drain(emu)
    assert any("250 us" in w for w in emu.report().warnings)


def test_run_stops_on_request_and_on_sync_count(wire):
    emu = Emulator(wire.emu_bus, RecordingPlant())
    for _ in range(3):
        wire.send(0x080)
    report = emu.run(max_syncs=3, duration_s=10.0)
    assert report.syncs == 3 and "3 SYNC" in report.stop_reason


def test_the_lockstep_fast_paths_on_uvcan_answer_as_the_general_path(uvcan_channel):
    """Lock-step on uvcan: the emulator takes a cycle's frames in one call, samples the next SYNC
    ahead and sends its feedback before it handles the RPDOs in front of that SYNC. A master
    that holds its RPDOs for the SYNC (as in a lock-step run) must see exactly what the general
    path (one frame at a time, sampled at the SYNC: white box) gives it, through an NMT reset
    of every node that returns the robot to its start."""
    import threading

    from drivers.cia402.nmt import NmtCommand
    from plant_emulator.plant import build_plant

    def run(general: bool):
        with can.Bus(interface="uvcan", channel=uvcan_channel) as emu_bus, \
                can.Bus(interface="uvcan", channel=uvcan_channel) as bus:
            emu = Emulator(emu_bus, build_plant(None, "nominal", 1e-4), busy_poll_s=-1.0)
            if general:
                emu._receive_many = None
                emu.sync._ahead_allowed = False
            sent_ahead = []
            send_ahead = emu.sync.send_ahead
            emu.sync.send_ahead = lambda indices: sent_ahead.append(send_ahead(indices)) or sent_ahead[-1]
            done = threading.Event()
            thread = threading.Thread(target=emu.run, kwargs={"stop": done.is_set, "duration_s": 120.0})
            thread.start()
            try:
                m = Cia402Master(bus, feedback_timeout_s=2.0, heartbeat_timeout_factor=50.0, sdo_timeout_s=2.0)
                m.cyclic.hold_commands = True
                seen = []
                for _ in range(2):
                    m.nmt(NmtCommand.RESET_NODE, 0)
                    m.discover(10.0)
                    m.configure()
                    m.start()
                    m.enable()
                    for k in range(300):
                        m.write(np.array([3_000_000, -2_000_000, 1_000_000 * (k % 7), -500_000], np.int64))
                        m.read()
                        seen.append((m.position_counts.tolist(), m.velocity_counts_per_s.tolist()))
                    m.disable()
                    m.stop()
            finally:
                done.set()
                thread.join(30)
            report = emu.report()
            ahead.append(sum(sent_ahead))
            return seen, report.robot_resets, [n.syncs for n in report.nodes], m.counters.to_dict()

    ahead = []
    fast, general = run(False), run(True)
    assert fast == general
    assert ahead[0] > 500 and ahead[1] == 0  # the fast paths ran (white box), and only there
    assert fast[1] == 2 and len({tuple(p) for p, _ in fast[0]}) > 100  # the robot moved


def test_real_time_mode_needs_a_plant_that_can_follow_the_clock(wire):
    with pytest.raises(ValueError, match="advance.*lock-step"):
        Emulator(wire.emu_bus, RecordingPlant(), lockstep=False)


# --------------------------------------------------------------------------- separate processes


@pytest.fixture
def emulator_process(can_transport, tmp_path):
    """``edcal emulate`` (bench plant) in its own process; yields (interface, channel, proc, report path)."""
    interface, channel = can_transport
    report = tmp_path / "report.json"
    started: list[subprocess.Popen] = []

    def start():
        proc = subprocess.Popen(
            [sys.executable, "-m", "edcal", "emulate", "--interface", interface, "--channel", channel,
             "--lockstep", "--plant", "bench", "--quiet", "--json", str(report)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started.append(proc)
        return proc

    yield interface, channel, start, report
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


def _stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    return out


def test_master_and_emulator_in_separate_processes(emulator_process):
    interface, channel, start, report_path = emulator_process
    with can.Bus(interface=interface, channel=channel) as bus:
        master = Cia402Master(bus, feedback_timeout_s=2.0, heartbeat_timeout_factor=10.0, sdo_timeout_s=2.0)
        proc = start()
        found = master.discover(20.0)
        assert sorted(found) == [1, 2, 3, 4]
        master.configure()
        master.start()
        master.enable()
        tau = np.array([1_000_000, -1_000_000, 250_000, 0], np.int64)
        for _ in range(200):
            master.read()
            master.write(tau)
        moved = master.position_counts.copy()
        master.disable()
        master.stop()
        syncs = master.sync_count
        out = _stop(proc)
    assert moved[0] > 0 > moved[1] and moved[3] == 0
    report = json.loads(report_path.read_text())
    assert report["stop_reason"] == "SIGTERM"
    assert report["syncs"] == syncs
    assert all(not n["faults"] for n in report["nodes"])
    assert all(n["cia402_state"] == "READY_TO_SWITCH_ON" for n in report["nodes"])
    assert "emulator stopped (SIGTERM)" in out


def test_canopen_library_and_edcal_scan_against_the_emulator_process(emulator_process):
    interface, channel, start, report_path = emulator_process
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05
    network.connect(interface=interface, channel=channel)
    try:
        nodes = {i: network.add_node(i, str(default_eds_path())) for i in (1, 2, 3, 4)}
        states: dict[int, list[int]] = {i: [] for i in nodes}
        for i, n in nodes.items():
            n.nmt.add_heartbeat_callback(lambda s, i=i: states[i].append(s))
        proc = start()
        deadline = time.monotonic() + 20
        while not all(len(s) >= 2 for s in states.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(s[:2] == [0x00, 0x7F] for s in states.values()), states
        assert nodes[2].sdo[0x1000].raw == 0x00020192
        assert nodes[2].sdo[0x1008].raw.startswith("EDCAL")
    finally:
        network.disconnect()
    scan = subprocess.run([sys.executable, "-m", "edcal", "scan", "--interface", interface, "--channel", channel,
                           "--json", "--timeout", "0.5", "--sdo-timeout", "2"],
                          capture_output=True, text=True, timeout=60)
    assert scan.returncode == 0, scan.stderr  # mode 0 until the driver configures it: reported, not failed
    result = json.loads(scan.stdout)
    assert result["all_match"] is False and result["all_ready"] is True
    assert all(n["power_up"] for n in result["nodes"])
    assert [n["node_id"] for n in result["nodes"]] == [1, 2, 3, 4]
    assert all(n["answered"] and n["device_type"] == 0x00020192 for n in result["nodes"])
    assert all(any("0x6060" in m for m in n["mismatches"]) for n in result["nodes"])
    with can.Bus(interface=interface, channel=channel) as bus:
        master = Cia402Master(bus, sdo_timeout_s=2.0)
        master.discover(5.0)
        master.configure()
    scan = subprocess.run([sys.executable, "-m", "edcal", "scan", "--interface", interface, "--channel", channel,
                           "--json", "--timeout", "0.5", "--sdo-timeout", "2"],
                          capture_output=True, text=True, timeout=60)
    assert scan.returncode == 0, scan.stdout
    assert json.loads(scan.stdout)["all_match"] is True
    _stop(proc)


def test_bad_traffic_across_processes_is_counted_in_the_end_report(emulator_process):
    interface, channel, start, report_path = emulator_process
    with can.Bus(interface=interface, channel=channel) as bus:
        master = Cia402Master(bus, feedback_timeout_s=2.0, heartbeat_timeout_factor=10.0, sdo_timeout_s=2.0)
        proc = start()
        master.discover(20.0)
        master.configure()
        master.start()
        master.enable()
        for k in range(60):
            if k % 10 == 0:
                bus.send(can.Message(arbitration_id=0x202, data=b"\x0f", is_extended_id=False))
                bus.send(can.Message(arbitration_id=0x601, data=b"\x40", is_extended_id=False))
                bus.send(can.Message(arbitration_id=0x555, data=b"", is_extended_id=False))
            master.cycle()
        assert all(decode_state(int(s)) is State.OPERATION_ENABLED for s in master.statusword)
        master.disable()
        _stop(proc)
    report = json.loads(report_path.read_text())
    nodes = {n["node_id"]: n for n in report["nodes"]}
    assert nodes[2]["traffic"]["rpdo_wrong_length"] == 6
    assert nodes[1]["traffic"]["sdo_malformed"] == 6
    assert report["unknown_id"] >= 6


def test_the_cyclic_exchange_in_can_fd_with_bit_rate_switching(emulator_process):
    """``pdo_format="fd-brs"`` (``edcal run --fd --data-bitrate``): SYNC and RPDOs go out as CAN FD
    frames with BRS, the drives answer their TPDOs in the format of the SYNC, SDO stays classic."""
    interface, channel, start, _ = emulator_process
    with can.Bus(interface=interface, channel=channel, fd=True) as bus, \
            can.Bus(interface=interface, channel=channel, fd=True) as sniffer:
        master = Cia402Master(bus, feedback_timeout_s=2.0, heartbeat_timeout_factor=10.0, sdo_timeout_s=2.0,
                              pdo_format="fd-brs")
        proc = start()
        assert sorted(master.discover(20.0)) == [1, 2, 3, 4]
        master.configure()
        master.start()
        master.enable()
        for _ in range(50):
            master.read()
            master.write(np.array([100_000, 0, 0, 0], np.int64))
        moved = master.position_counts.copy()
        master.disable()
        master.stop()
        _stop(proc)
        seen: dict[str, set] = {"sync": set(), "rpdo1": set(), "tpdo2": set(), "sdo": set()}
        while (msg := sniffer.recv(0.05)) is not None:
            kind = {0x080: "sync", 0x200: "rpdo1", 0x280: "tpdo2", 0x600: "sdo", 0x580: "sdo"}.get(
                msg.arbitration_id if msg.arbitration_id == 0x080 else msg.arbitration_id & 0x780)
            if kind:
                seen[kind].add((msg.is_fd, msg.bitrate_switch))
    assert moved[0] > 0
    assert seen["sync"] == {(True, True)} and seen["rpdo1"] == {(True, True)}
    assert seen["tpdo2"] == {(True, True)}
    assert seen["sdo"] == {(False, False)}


def test_an_unknown_pdo_format_is_refused():
    with can.Bus(interface="virtual", channel="pdo-format-" + uuid.uuid4().hex[:6]) as bus:
        with pytest.raises(ValueError, match="classic, fd, fd-brs"):
            Cia402Master(bus, pdo_format="fdbrs")

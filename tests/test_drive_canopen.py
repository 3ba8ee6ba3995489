"""The emulated drives seen by an independent CANopen master: the ``canopen`` library.

The emulator runs in a thread on python-can's in-process ``virtual`` bus; canopen has
its own bus object on the same channel, as a separate program on a real bus would.
(The same emulator in its own process over uvcan is in test_emulator_bus.py.)
"""

from __future__ import annotations

import threading
import time
import uuid

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.cia402.od import default_eds_path
from plant_emulator.drive.bench_plant import BenchPlant
from plant_emulator.emulator import Emulator

EDS = str(default_eds_path())


class Setup:
    def __init__(self):
        channel = "co" + uuid.uuid4().hex[:8]
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05  # its notifier thread stops within this on disconnect
        self.network.connect(interface="virtual", channel=channel)
        self.nodes = {i: self.network.add_node(i, EDS) for i in (1, 2, 3, 4)}
        self.heartbeats: dict[int, list[int]] = {i: [] for i in self.nodes}
        for i, n in self.nodes.items():
            n.nmt.add_heartbeat_callback(lambda state, i=i: self.heartbeats[i].append(state))
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.plant = BenchPlant()
        self.emulator = Emulator(self.bus, self.plant)
        self.thread = threading.Thread(target=self.emulator.run, daemon=True)
        self.thread.start()

    def close(self):
        self.emulator.request_stop()
        self.thread.join(5)
        assert not self.thread.is_alive()
        self.network.disconnect()
        self.bus.shutdown()


@pytest.fixture
def co():
    s = Setup()
    yield s
    s.close()


def _wait(cond, timeout=3.0):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_boot_up_and_heartbeat_of_four_nodes(co):
    assert _wait(lambda: all(len(h) >= 2 for h in co.heartbeats.values()))
    for states in co.heartbeats.values():
        assert states[0] == 0x00  # boot-up
        assert states[1] == 0x7F  # heartbeat: PRE-OPERATIONAL
    co.nodes[3].nmt.state = "OPERATIONAL"
    assert co.nodes[3].nmt.wait_for_heartbeat(1.0) == "OPERATIONAL"
    assert co.nodes[1].nmt.wait_for_heartbeat(1.0) == "PRE-OPERATIONAL"


def test_sdo_reads(co):
    for n in co.nodes.values():
        assert n.sdo[0x1000].raw == 0x00020192
    n = co.nodes[2]
    assert n.sdo[0x6041].raw == 0x0240
    assert n.sdo[0x6064].raw == 0
    assert n.sdo[0x1008].raw == "EDCAL emulated CiA 402 servo drive"  # segmented upload
    assert n.sdo[0x1018][4].raw == 0xEDCA0002


@pytest.mark.parametrize("action,code", [
    (lambda n: n.sdo.upload(0x5000, 0), 0x06020000),
    (lambda n: n.sdo.upload(0x1018, 9), 0x06090011),
    (lambda n: n.sdo.download(0x1000, 0, b"\0\0\0\0"), 0x06010002),
    (lambda n: n.sdo.upload(0x2F00, 0), 0x06010001),
    (lambda n: n.sdo.download(0x6060, 0, b"\x0b"), 0x06090031),
    (lambda n: n.sdo.download(0x6060, 0, b"\x03"), 0x06090030),
    (lambda n: n.sdo.download(0x6040, 0, b"\0\0\0\0"), 0x06070012),
    (lambda n: n.sdo.download(0x2071, 0, b"\0"), 0x06070013),
])
def test_sdo_abort_codes(co, action, code):
    with pytest.raises(SdoAbortedError) as e:
        action(co.nodes[1])
    assert e.value.code == code


def test_state_machine_by_sdo_writes_to_the_controlword(co):
    n = co.nodes[4]
    n.sdo[0x6060].raw = 10
    seen = []
    for cw in (0x06, 0x07, 0x0F):
        n.sdo[0x6040].raw = cw
        seen.append(n.sdo[0x6041].raw & 0x6F)
    assert seen == [0x21, 0x23, 0x27]
    assert n.sdo[0x6061].raw == 10
    with pytest.raises(SdoAbortedError) as e:
        n.sdo[0x6060].raw = 0  # forbidden while operation enabled
    assert e.value.code == 0x08000022
    n.sdo[0x6040].raw = 0x07
    assert n.sdo[0x6041].raw & 0x6F == 0x23
    n.sdo[0x6040].raw = 0x00
    assert n.sdo[0x6041].raw & 0x4F == 0x40


def test_pdo_remapping_by_the_canopen_pdo_api_is_honoured(co):
    n = co.nodes[1]
    n.tpdo.read()
    n.rpdo.read()
    assert [v.index for v in n.tpdo[2].map] == [0x6064, 0x606C]
    # TPDO2: statusword + position actual instead of position + velocity.
    n.tpdo[2].clear()
    n.tpdo[2].add_variable(0x6041)
    n.tpdo[2].add_variable(0x6064)
    n.tpdo[2].trans_type = 1
    n.tpdo[2].enabled = True
    # RPDO1: controlword + the standard per-mille target torque 0x6071.
    n.rpdo[1].clear()
    n.rpdo[1].add_variable(0x6040)
    n.rpdo[1].add_variable(0x6071)
    n.rpdo[1].trans_type = 1
    n.rpdo[1].enabled = True
    n.tpdo.save()
    n.rpdo.save()
    assert n.sdo[0x1A01][1].raw == 0x60410010 and n.sdo[0x1A01][2].raw == 0x60640020
    assert n.sdo[0x1600][2].raw == 0x60710010
    # A mapping of an object that is not PDO-mappable is refused with 0x06040041.
    n.sdo[0x1802][1].raw = 0xC0000381
    n.sdo[0x1A02][0].raw = 0
    with pytest.raises(SdoAbortedError) as e:
        n.sdo[0x1A02][1].raw = 0x10000020
    assert e.value.code == 0x06040041
    n.nmt.state = "OPERATIONAL"
    assert _wait(lambda: co.emulator.nodes[0].nmt_state == 0x05)
    n.rpdo[1]["Controlword"].raw = 0x06
    n.rpdo[1]["Target torque"].raw = 500
    n.rpdo[1].transmit()
    time.sleep(0.05)
    assert n.sdo[0x2071].raw == 0  # synchronous RPDO: not applied before the SYNC
    co.network.sync.transmit()
    n.tpdo[2].wait_for_reception(2.0)
    assert n.tpdo[2]["Statusword"].raw & 0x6F == 0x21  # ready to switch on, from the RPDO
    assert n.tpdo[2]["Position actual value"].raw == 0
    assert n.sdo[0x2071].raw == 500 * 22000  # per mille of 22 N m, in micro N m

"""TimedBus: a virtual bus with the timing of a physical one, for the node that plays the drives.

With a fake clock the behaviour is exact: the SYNC reaches the wrapped node 55 us after it was
sent, the TPDO2s reach the host in node order 135 us apart, a burst beyond the host's queue is
dropped and counted. Then the same over uvcan between processes' worth of nodes in this
process, with the real clock: only lower bounds (the model never delivers early)."""

from __future__ import annotations

import time

import can
import pytest

from drivers.can_frames import BitTiming
from drivers.frame import RawBus, raw_bus
from plant_emulator.bus_timing.timed_bus import TimedBus

US = 1e-6


class FakeClock:
    """Monotonic time that moves 1 us per reading (so waiting loops make progress)."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        self.t += 1 * US
        return self.t


@pytest.fixture
def virtual_pair(request):
    channel = f"timed-{request.node.name}"
    host = can.Bus(interface="virtual", channel=channel)
    clock = FakeClock()
    drives = TimedBus(can.Bus(interface="virtual", channel=channel), BitTiming(1_000_000), host_queue=10, clock=clock)
    yield host, drives, clock
    drives.shutdown()
    host.shutdown()


def test_the_timed_bus_is_a_raw_bus(virtual_pair):
    """The emulator takes it as it is (no adapter): its fast path runs through the model."""
    _, drives, _ = virtual_pair
    assert isinstance(drives, RawBus) and raw_bus(drives) is drives


def test_the_sync_arrives_after_its_wire_time_and_the_feedback_in_node_order(virtual_pair):
    host, drives, clock = virtual_pair
    host.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    t_sent = clock.t
    frame = drives.recv_raw(timeout=0.01)
    assert frame is not None and frame[0] == 0x080
    assert clock.t - t_sent >= 55 * US - 1e-9
    t_answer = clock.t
    drives.send_many([can.Message(arbitration_id=0x280 + n, data=bytes(8), is_extended_id=False) for n in (3, 1, 4, 2)])
    assert host.recv(timeout=0) is None  # nothing has crossed the wire yet
    got = []
    while len(got) < 4:
        assert drives.recv_raw(timeout=0.0) is None  # drives the clock; the host sent nothing
        msg = host.recv(timeout=0)
        if msg is not None:
            got.append((msg.arbitration_id, clock.t - t_answer))
    assert [cob_id for cob_id, _ in got] == [0x281, 0x282, 0x283, 0x284]
    for i, (_, seen_after) in enumerate(got):
        assert seen_after >= (i + 1) * 135 * US - 1e-9
    report = drives.timing_report()
    assert report["frames"] == 5
    assert report["dropped"] == {"host": 0, "nodes": 0}
    assert report["busy_s"] == pytest.approx((55 + 4 * 135) * US)


def test_a_burst_beyond_the_host_queue_is_dropped_and_counted(virtual_pair):
    host, drives, _ = virtual_pair
    for _ in range(25):
        host.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    seen = 0
    deadline = time.monotonic() + 5.0
    while seen < 10 and time.monotonic() < deadline:
        if drives.recv_raw(timeout=0.0) is not None:
            seen += 1
    for _ in range(2000):  # the rest of the wire's time: nothing more comes
        assert drives.recv_raw(timeout=0.0) is None
    assert seen == 10
    assert drives.timing_report()["dropped"]["host"] == 15


def test_recv_as_a_python_can_bus_and_error_frames_bypass_the_wire(virtual_pair):
    host, drives, _ = virtual_pair
    host.send(can.Message(arbitration_id=0x601, data=bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]), is_extended_id=False))
    host.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=True, data=bytes(8)))
    first = drives.recv(timeout=0.01)
    second = drives.recv(timeout=0.01)
    assert first.is_error_frame  # no wire time: delivered at once, ahead of the SDO on the wire
    assert second.arbitration_id == 0x601 and bytes(second.data)[:3] == bytes([0x40, 0x00, 0x10])


def test_over_uvcan_the_feedback_never_arrives_before_the_wire_could_carry_it(uvcan_channel):
    """Real clock, uvcan between two nodes: a SYNC answered at once by four TPDO2 reaches the
    host no sooner than 55 + 4 x 135 us after it was sent (a lower bound: the model's)."""
    with can.Bus(interface="uvcan", channel=uvcan_channel) as host, \
            TimedBus(can.Bus(interface="uvcan", channel=uvcan_channel), BitTiming(1_000_000)) as drives:
        tpdos = [can.Message(arbitration_id=0x280 + n, data=bytes(8), is_extended_id=False) for n in (1, 2, 3, 4)]
        for _ in range(20):
            t0 = time.monotonic()
            host.send_raw(0x080, b"")
            frame = None
            while frame is None:
                frame = drives.recv_raw(timeout=0.0)
                assert time.monotonic() - t0 < 5.0
            assert frame[0] == 0x080
            drives.send_many(tpdos)
            got = []
            while len(got) < 4:
                drives.recv_raw(timeout=0.0)
                f = host.recv_raw(timeout=0.0)
                if f is not None:
                    got.append(f[0])
                assert time.monotonic() - t0 < 5.0
            assert time.monotonic() - t0 >= 595 * US
            assert got == [0x281, 0x282, 0x283, 0x284]
        report = drives.timing_report()
        assert report["frames"] == 100
        assert report["delivery_late_us"]["n"] == 100


def test_a_blocking_receive_waits_for_the_next_frame_and_its_wire_time(request):
    """``recv(timeout=None)`` on an idle bus sleeps until a frame comes, then holds it for its
    wire time (real clock, python-can's virtual bus: the generic path)."""
    import threading

    channel = f"timed-block-{request.node.name}"
    with can.Bus(interface="virtual", channel=channel) as host, \
            TimedBus(can.Bus(interface="virtual", channel=channel), BitTiming(125_000)) as drives:
        sent_at = []

        def later():
            time.sleep(0.05)
            sent_at.append(time.monotonic())
            host.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))

        t = threading.Thread(target=later)
        t.start()
        msg = drives.recv(timeout=None)
        t.join()
        assert msg.arbitration_id == 0x080
        assert time.monotonic() - sent_at[0] >= 55 / 125_000  # 440 us at 125 kbit/s

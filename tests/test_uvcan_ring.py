"""The shared memory queue of a uvcan connection (drivers.uvcan.ring) and how a node treats
what comes through one: order across the wrap, all-or-nothing appends, counters no sender
could write, hellos of something that is no uvcan node, and a burst between two processes
whose frames must arrive whole and in order or be counted as dropped."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import can
import pytest

from drivers.uvcan import ring
from drivers.uvcan.ring import RingError, RingReader, RingWriter

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not ring.SUPPORTED, reason="shared memory queues need Linux on x86-64")


def _pair(capacity: int = ring.MIN_CAPACITY) -> tuple[RingWriter, RingReader]:
    writer = RingWriter(capacity)
    reader = RingReader(writer.fd)
    writer.close_fd()
    return writer, reader


def test_bytes_come_out_in_order_across_many_wraps():
    writer, reader = _pair()
    sent, got = bytearray(), bytearray()
    buf = bytearray(1000)
    for i in range(3000):
        chunk = bytes((i * 7 + k) & 0xFF for k in range(1 + i % 97))
        assert writer.write(chunk)
        sent += chunk
        if i % 3 == 2:
            while n := reader.read_into(buf):
                got += buf[:n]
    while n := reader.read_into(buf):
        got += buf[:n]
    assert got == sent and len(sent) > 20 * writer.capacity
    writer.close(), reader.close()


def test_an_append_that_does_not_fit_writes_nothing_until_the_reader_made_room():
    writer, reader = _pair()
    assert writer.write(bytes(4000))
    assert not writer.write(b"x" * 200)  # 96 bytes left
    assert writer.backlog() == 4000
    buf = bytearray(8192)
    assert reader.read_into(buf) == 4000 and writer.backlog() == 0
    assert writer.write(b"x" * 200)
    assert reader.read_into(buf) == 200 and buf[:200] == b"x" * 200
    assert not reader.ready() and reader.read_into(buf) == 0
    writer.close(), reader.close()


def test_a_small_buffer_takes_part_and_leaves_the_rest_waiting():
    writer, reader = _pair()
    writer.write(bytes(range(100)))
    buf = bytearray(30)
    assert reader.read_into(buf) == 30 and bytes(buf) == bytes(range(30))
    assert reader.ready()
    rest = bytearray(100)
    assert reader.read_into(rest) == 70 and rest[:70] == bytes(range(30, 100))
    writer.close(), reader.close()


def test_counters_no_sender_could_have_written_are_refused():
    writer, reader = _pair()
    writer.words[16] = 10 * writer.capacity  # a tail further ahead than the queue holds
    with pytest.raises(RingError, match="claims"):
        reader.read_into(bytearray(64))
    writer.close(), reader.close()


def test_a_mapping_of_another_layout_is_refused():
    fd = os.memfd_create("not-a-queue")
    try:
        os.ftruncate(fd, 1000)
        with pytest.raises(RingError, match="not one of this uvcan version"):
            RingReader(fd)
        os.ftruncate(fd, ring.DATA_OFFSET + ring.MIN_CAPACITY)  # right size, no magic
        with pytest.raises(RingError, match="magic"):
            RingReader(fd)
    finally:
        os.close(fd)


def test_capacity_is_a_power_of_two_at_least_the_depth_asked():
    assert ring.capacity_for(None) == ring.DEFAULT_CAPACITY
    assert ring.capacity_for(4096) == 4096 and ring.capacity_for(5000) == 8192 and ring.capacity_for(100) == 4096
    with pytest.raises(ValueError, match="power of two"):
        RingWriter(5000)


def test_the_sleep_flag_reaches_the_sender():
    writer, reader = _pair()
    assert not writer.receiver_sleeping()
    reader.set_sleeping(True)
    ring.fence()
    assert writer.receiver_sleeping()
    reader.set_sleeping(False)
    assert not writer.receiver_sleeping()
    writer.close(), reader.close()


@pytest.mark.parametrize("hello", [b"X", b"M", b""], ids=["unknown", "mapped-without-fd", "nothing"])
def test_a_connection_that_is_no_uvcan_node_is_cut_off_and_the_node_goes_on(uvcan_channel, hello):
    with can.Bus(interface="uvcan", channel=uvcan_channel, shared_memory=True) as node, \
            can.Bus(interface="uvcan", channel=uvcan_channel) as sender:
        stranger = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        stranger.connect(str(node.endpoint_path))
        if hello:
            stranger.send(hello)
        stranger.shutdown(socket.SHUT_WR)
        assert node.recv(timeout=0.2) is None
        sender.send(can.Message(arbitration_id=0x123, data=b"ok", is_extended_id=False))
        msg = node.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"ok"
        assert len(node._rx._incoming) == 1  # the stranger's connection was closed
        stranger.close()


def test_a_forged_queue_is_refused_and_the_node_goes_on(uvcan_channel):
    with can.Bus(interface="uvcan", channel=uvcan_channel, shared_memory=True) as node, \
            can.Bus(interface="uvcan", channel=uvcan_channel) as sender:
        with tempfile.TemporaryFile() as f:
            f.truncate(ring.DATA_OFFSET + ring.MIN_CAPACITY)  # the size of a queue, zeros inside
            stranger = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            stranger.connect(str(node.endpoint_path))
            socket.send_fds(stranger, [b"M"], [f.fileno()])
            assert node.recv(timeout=0.2) is None
        sender.send(can.Message(arbitration_id=0x124, is_extended_id=False))
        msg = node.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x124
        stranger.close()


BURST_SENDER = r"""
import sys, can
n = int(sys.argv[2])
with can.Bus(interface="uvcan", channel=sys.argv[1], tx_queue_bytes=4096) as bus:
    print("ready", flush=True)
    sys.stdin.readline()
    for i in range(n):
        bus.send_raw(0x180 + (i % 4), i.to_bytes(4, "little") + bytes((i * 31) & 0xFF for _ in range(4)))
    sys.stdin.readline()
    bus.send_raw(0x7FF, b"")  # into a queue the receiver emptied: it shows drops at the end too
    print(bus.stats.tx_dropped, flush=True)
    sys.stdin.readline()
"""


@pytest.mark.parametrize("busy_poll_us", [0.0, 200.0], ids=["sleeping", "spinning"])
def test_a_burst_between_processes_arrives_whole_in_order_or_counted(uvcan_channel, busy_poll_us):
    n = 30000
    with can.Bus(interface="uvcan", channel=uvcan_channel, shared_memory=True, busy_poll_us=busy_poll_us) as node:
        proc = subprocess.Popen([sys.executable, "-c", BURST_SENDER, uvcan_channel, str(n)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)))
        try:
            assert proc.stdout.readline().strip() == "ready"
            proc.stdin.write("go\n")
            proc.stdin.flush()
            last = -1
            got = 0
            asked = False
            while True:
                frame = node.recv_raw(timeout=1.0)
                if frame is None:
                    assert not asked, "the last frame did not come"
                    proc.stdin.write("last\n")  # the burst is over and its frames are read
                    proc.stdin.flush()
                    asked = True
                    continue
                arbitration_id, _flags, data = frame
                if arbitration_id == 0x7FF:
                    break
                i = int.from_bytes(data[:4], "little")
                assert i > last, "frames out of order"
                assert arbitration_id == 0x180 + (i % 4) and bytes(data[4:]) == bytes([(i * 31) & 0xFF] * 4), "a torn frame"
                last = i
                got += 1
            tx_dropped = int(proc.stdout.readline())
            assert got + node.stats.rx_dropped == n
            assert node.stats.rx_dropped == tx_dropped
            proc.stdin.write("done\n")
            proc.stdin.flush()
            assert proc.wait(timeout=20) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()

"""Behaviour of the uvcan interface: delivery, vcan semantics, membership, drops, errors.

Cross-process cases run a peer node in a subprocess (``Peer``) that takes one JSON command
per line on stdin and answers one JSON line on stdout; each test stops its peers by
handle. No test asserts on timing; waits have generous deadlines only to fail instead of
hanging.
"""

from __future__ import annotations

import asyncio
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from user_errors import UserError
from drivers.uvcan import (
    FLAG_EXTENDED,
    FLAG_FD,
    UVCanBus,
    UVCanClosedError,
    UVCanConfigError,
    UVCanFrameError,
)
from drivers.uvcan.channel_dir import ChannelDir
from drivers.uvcan.ring import SUPPORTED as RING_SUPPORTED

REPO = Path(__file__).resolve().parents[1]

# A uvcan node in another process, driven by JSON lines: {"op": "open"|"send"|"recv"|"stats"}.
PEER_SCRIPT = r"""
import json, sys
import can

def to_json(m):
    return {"id": m.arbitration_id, "ext": m.is_extended_id, "fd": m.is_fd, "brs": m.bitrate_switch,
            "esi": m.error_state_indicator, "rtr": m.is_remote_frame, "err": m.is_error_frame,
            "dlc": m.dlc, "data": bytes(m.data).hex(), "is_rx": m.is_rx, "ts": m.timestamp,
            "channel": m.channel}

def from_json(f):
    return can.Message(arbitration_id=f["id"], is_extended_id=f.get("ext", False), is_fd=f.get("fd", False),
                       bitrate_switch=f.get("brs", False), is_remote_frame=f.get("rtr", False),
                       dlc=f.get("dlc"), data=bytes.fromhex(f.get("data", "")))

def stats(bus):
    s = bus.stats
    return {"tx_frames": s.tx_frames, "rx_frames": s.rx_frames, "tx_dropped": s.tx_dropped,
            "rx_dropped": s.rx_dropped, "peers": s.peers}

bus = None
for line in sys.stdin:
    cmd = json.loads(line)
    op = cmd["op"]
    if op == "open":
        bus = can.Bus(interface="uvcan", **cmd["kwargs"])
        reply = {"ok": True, "endpoint": str(bus.endpoint_path), "pid": __import__("os").getpid()}
    elif op == "send":
        for f in cmd["frames"]:
            bus.send(from_json(f))
        reply = {"ok": True, "stats": stats(bus)}
    elif op == "recv":
        frames = []
        while len(frames) < cmd["n"]:
            m = bus.recv(timeout=cmd.get("timeout", 5.0))
            if m is None:
                break
            frames.append(to_json(m))
        reply = {"frames": frames, "stats": stats(bus)}
    elif op == "stats":
        reply = {"stats": stats(bus)}
    sys.stdout.write(json.dumps(reply) + "\n")
    sys.stdout.flush()
if bus is not None:
    bus.shutdown()
"""


class Peer:
    """A uvcan node in a subprocess; stop() ends it (closing stdin, then killing)."""

    def __init__(self, **bus_kwargs):
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PEER_SCRIPT],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        self.info = self.request({"op": "open", "kwargs": bus_kwargs})

    def request(self, cmd: dict, timeout: float = 20.0) -> dict:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        assert ready, f"peer did not answer {cmd['op']!r}"
        line = self.proc.stdout.readline()
        assert line, f"peer exited (status {self.proc.poll()}) on {cmd['op']!r}"
        return json.loads(line)

    def send(self, frames: list[dict]) -> dict:
        return self.request({"op": "send", "frames": frames})

    def recv(self, n: int, timeout: float = 5.0) -> dict:
        return self.request({"op": "recv", "n": n, "timeout": timeout})

    def stats(self) -> dict:
        return self.request({"op": "stats"})["stats"]

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=5)
            except (subprocess.TimeoutExpired, BrokenPipeError):
                self.proc.kill()
                self.proc.wait(timeout=5)
        self.proc.stdout.close()


@pytest.fixture(autouse=True, params=["shared-memory", "socket"])
def data_path(request, monkeypatch) -> str:
    """Every test runs with the frames in shared memory queues and with them on the sockets
    (the peers started in subprocesses inherit the choice)."""
    if request.param == "shared-memory" and not RING_SUPPORTED:
        pytest.skip("shared memory queues need Linux on x86-64")
    monkeypatch.setenv("UVCAN_SHARED_MEMORY", "1" if request.param == "shared-memory" else "0")
    return request.param


@pytest.fixture
def peers():
    """Start peers with ``peers(channel=...)``; all are stopped when the test ends."""
    started: list[Peer] = []

    def start(**kwargs) -> Peer:
        peer = Peer(**kwargs)
        started.append(peer)
        return peer

    yield start
    for peer in started:
        peer.stop()


def open_bus(channel: str, **kwargs) -> can.BusABC:
    return can.Bus(interface="uvcan", channel=channel, **kwargs)


def recv_all(bus: can.BusABC, n: int, timeout: float = 5.0) -> list[can.Message]:
    out = []
    while len(out) < n:
        msg = bus.recv(timeout=timeout)
        if msg is None:
            break
        out.append(msg)
    return out


# -- delivery between processes -------------------------------------------------------------


def test_frames_cross_processes_both_ways_with_all_fields(uvcan_channel, peers):
    peer = peers(channel=uvcan_channel)
    with open_bus(uvcan_channel) as bus:
        sent = [
            can.Message(arbitration_id=0x080, is_extended_id=False),
            can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(range(8))),
            can.Message(arbitration_id=0x1ABCDE0F, is_extended_id=True, data=b"\x01\x02"),
            can.Message(arbitration_id=0x281, is_extended_id=False, is_fd=True, bitrate_switch=True,
                        data=bytes(range(64))),
            can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=6),
        ]
        before = time.time()
        for msg in sent:
            bus.send(msg)
        got = peer.recv(len(sent))["frames"]
        after = time.time()
        assert [(f["id"], f["ext"], f["fd"], f["brs"], f["rtr"], f["dlc"], f["data"]) for f in got] == [
            (m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch, m.is_remote_frame, m.dlc,
             bytes(m.data).hex()) for m in sent
        ]
        assert all(f["is_rx"] and f["channel"] == uvcan_channel for f in got)
        # Receive timestamps are time.time() at reception, as the kernel's.
        assert all(before <= f["ts"] <= after for f in got)

        peer.send([{"id": 0x181, "data": "0102030405060708"}, {"id": 0x18FF50E5, "ext": True, "fd": True,
                                                              "data": "aa" * 21}])
        back = recv_all(bus, 2)
        assert [(m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data)) for m in back] == [
            (0x181, False, False, bytes.fromhex("0102030405060708")),
            # 21 bytes are not a CAN FD length: padded to 24 as a controller would.
            (0x18FF50E5, True, True, b"\xaa" * 21 + bytes(3)),
        ]
        assert all(m.is_rx and m.channel == uvcan_channel for m in back)
        assert bus.stats.tx_frames == len(sent) and bus.stats.rx_frames == 2


def test_many_nodes_each_frame_reaches_every_other_node_only(uvcan_channel, peers):
    remote = peers(channel=uvcan_channel)
    nodes = [open_bus(uvcan_channel) for _ in range(4)]
    elsewhere = open_bus(uvcan_channel + "x")
    try:
        for i, node in enumerate(nodes):
            node.send(can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=[i]))
        remote.send([{"id": 0x1FF, "data": "ff"}])
        for i, node in enumerate(nodes):
            got = sorted(m.arbitration_id for m in recv_all(node, 4))
            expected = sorted([0x100 + j for j in range(4) if j != i] + [0x1FF])
            assert got == expected
            assert node.recv(timeout=0.05) is None  # nothing else, in particular not its own
            assert node.stats.peers == 4
        assert sorted(f["id"] for f in remote.recv(4)["frames"]) == [0x100, 0x101, 0x102, 0x103]
        assert elsewhere.recv(timeout=0.05) is None
        assert elsewhere.stats.peers == 0
    finally:
        for node in nodes + [elsewhere]:
            node.shutdown()


# -- receive_own_messages ------------------------------------------------------------------


@pytest.mark.parametrize("own", [False, True])
def test_receive_own_messages(uvcan_channel, own):
    with open_bus(uvcan_channel, receive_own_messages=own) as me, open_bus(uvcan_channel) as other:
        me.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"me"))
        other.send(can.Message(arbitration_id=0x20, is_extended_id=False, data=b"you"))
        got = recv_all(me, 2 if own else 1, timeout=2.0)
        assert me.recv(timeout=0.05) is None
        by_id = {m.arbitration_id: m for m in got}
        assert by_id[0x20].is_rx is True
        if own:
            assert by_id[0x10].is_rx is False and bytes(by_id[0x10].data) == b"me"
        else:
            assert 0x10 not in by_id
        assert [m.arbitration_id for m in recv_all(other, 1)] == [0x10]
        assert other.recv(timeout=0.05) is None


# -- frame kinds -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)),
        can.Message(arbitration_id=0x000, is_extended_id=False),
        can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\x11\x22\x33"),
        can.Message(arbitration_id=0x12, is_extended_id=False, is_remote_frame=True, dlc=8),
        can.Message(arbitration_id=0x12345, is_extended_id=True, is_remote_frame=True, dlc=0),
        can.Message(arbitration_id=0x281, is_extended_id=False, is_fd=True, data=bytes(range(12))),
        can.Message(arbitration_id=0x281, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=bytes(range(48))),
        can.Message(arbitration_id=0x1234, is_extended_id=True, is_fd=True, data=b""),
        can.Message(arbitration_id=0x80, is_extended_id=True, is_error_frame=True, data=bytes(8)),
    ],
    ids=["classic-8", "classic-0", "ext-max", "remote-8", "remote-ext-0", "fd-12", "fd-brs-esi-48",
         "fd-empty", "error-frame"],
)
def test_frame_kinds_round_trip(uvcan_channel, msg):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        a.send(msg)
        got = b.recv(timeout=2.0)
        assert got is not None
        assert got.equals(msg, timestamp_delta=None, check_channel=False, check_direction=False)
        assert got.is_rx


def test_fd_payload_is_padded_to_the_next_fd_length(uvcan_channel):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        for length, padded in [(9, 12), (13, 16), (33, 48), (49, 64)]:
            a.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=b"\x5a" * length))
            got = b.recv(timeout=2.0)
            assert got.dlc == padded and bytes(got.data) == b"\x5a" * length + bytes(padded - length)


def test_classic_only_node_neither_sends_nor_sees_fd_frames(uvcan_channel):
    with open_bus(uvcan_channel, fd=False) as classic, open_bus(uvcan_channel) as fd_node:
        assert classic.protocol == can.CanProtocol.CAN_20 and fd_node.protocol == can.CanProtocol.CAN_FD
        with pytest.raises(UVCanFrameError, match="fd=False"):
            classic.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=b"x"))
        fd_node.send(can.Message(arbitration_id=2, is_extended_id=False, is_fd=True, data=b"fd"))
        fd_node.send(can.Message(arbitration_id=3, is_extended_id=False, data=b"classic"))
        assert [m.arbitration_id for m in recv_all(classic, 1)] == [3]
        assert classic.recv(timeout=0.05) is None


# -- filters -----------------------------------------------------------------------------------


def test_can_filters_select_frames(uvcan_channel):
    filters = [
        {"can_id": 0x180, "can_mask": 0x780, "extended": False},  # 0x180..0x1FF standard
        {"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True},
    ]
    with open_bus(uvcan_channel, can_filters=filters) as rx, open_bus(uvcan_channel) as tx:
        ids = [(0x181, False), (0x201, False), (0x18FF1234, True), (0x181, True), (0x1FF, False), (0x080, False)]
        for arbitration_id, ext in ids:
            tx.send(can.Message(arbitration_id=arbitration_id, is_extended_id=ext))
        got = [(m.arbitration_id, m.is_extended_id) for m in recv_all(rx, 3)]
        assert got == [(0x181, False), (0x18FF1234, True), (0x1FF, False)]
        assert rx.recv(timeout=0.05) is None

        rx.set_filters([{"can_id": 0x080, "can_mask": 0x7FF}])
        tx.send(can.Message(arbitration_id=0x181, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x080, is_extended_id=False))
        assert [m.arbitration_id for m in recv_all(rx, 1)] == [0x080]


# -- membership --------------------------------------------------------------------------------


def test_join_gets_only_frames_sent_after_its_constructor_and_leave_is_clean(uvcan_channel, uvcan_dir):
    with open_bus(uvcan_channel) as sender, open_bus(uvcan_channel) as early:
        sender.send(can.Message(arbitration_id=1, is_extended_id=False))
        late = open_bus(uvcan_channel)
        sender.send(can.Message(arbitration_id=2, is_extended_id=False))
        assert [m.arbitration_id for m in recv_all(late, 1)] == [2]
        assert late.recv(timeout=0.05) is None
        assert [m.arbitration_id for m in recv_all(early, 2)] == [1, 2]
        assert sender.stats.peers == 2

        endpoint = late.endpoint_path
        assert endpoint.exists()
        late.shutdown()
        assert not endpoint.exists()
        sender.send(can.Message(arbitration_id=3, is_extended_id=False))
        assert sender.stats.peers == 1 and sender.stats.tx_dropped == 0
        assert [m.arbitration_id for m in recv_all(early, 1)] == [3]
    assert sorted(p.name for p in (uvcan_dir / uvcan_channel).iterdir()) == ["generation"]


def test_join_of_another_process_after_ready_receives_everything(uvcan_channel, peers):
    with open_bus(uvcan_channel) as sender:
        peer = peers(channel=uvcan_channel)  # returns once the peer's constructor returned
        frames = [can.Message(arbitration_id=i, is_extended_id=False, data=[i]) for i in range(50)]
        for msg in frames:
            sender.send(msg)
        assert [f["id"] for f in peer.recv(50)["frames"]] == list(range(50))
        assert peer.stats()["rx_dropped"] == 0


def test_sigkilled_peer_does_not_break_the_channel(uvcan_channel, peers, uvcan_dir):
    victim = peers(channel=uvcan_channel)
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        a.send(can.Message(arbitration_id=1, is_extended_id=False))
        assert [f["id"] for f in victim.recv(1)["frames"]] == [1]
        stale = Path(victim.info["endpoint"])
        assert stale.exists()

        victim.proc.send_signal(signal.SIGKILL)
        victim.proc.wait(timeout=10)
        # The dead node's queue is gone: sending goes on without error, its endpoint is
        # noticed as dead (EPIPE) and its stale file removed.
        for i in range(5):
            a.send(can.Message(arbitration_id=0x10 + i, is_extended_id=False))
        assert [m.arbitration_id for m in recv_all(b, 6)] == [0x1, 0x10, 0x11, 0x12, 0x13, 0x14]
        assert a.stats.peers == 1
        assert not stale.exists()

        # A node that joins later sees a clean channel and gets frames.
        newcomer = peers(channel=uvcan_channel)
        b.send(can.Message(arbitration_id=0x42, is_extended_id=False))
        assert [f["id"] for f in newcomer.recv(1)["frames"]] == [0x42]
        assert b.stats.peers == 2


def test_stale_endpoint_of_a_killed_process_is_removed_by_the_next_join(uvcan_channel, peers, uvcan_dir):
    victim = peers(channel=uvcan_channel)
    stale = Path(victim.info["endpoint"])
    victim.proc.send_signal(signal.SIGKILL)
    victim.proc.wait(timeout=10)
    assert stale.exists()
    with open_bus(uvcan_channel) as newcomer:
        assert not stale.exists()
        assert newcomer.stats.peers == 0


# -- drops: a slow receiver never blocks a sender -------------------------------------------------


def test_receiver_that_never_reads_drops_and_does_not_block_the_sender(uvcan_channel, peers, data_path):
    sleeper = peers(channel=uvcan_channel)  # joined, but reads nothing until asked
    n = 3000
    # a shared memory queue of the default size holds all 3000: a 4 KiB one holds about 290
    depth = {"tx_queue_bytes": 4096} if data_path == "shared-memory" else {}
    with open_bus(uvcan_channel, **depth) as sender, open_bus(uvcan_channel) as reader:
        got = 0
        for i in range(n):
            sender.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=i.to_bytes(4, "little")))
            if i % 50 == 49:
                got += len(recv_all(reader, 50, timeout=2.0))
        stats = sender.stats
        assert stats.tx_frames == n
        backlog = sender.tx_backlog()
        assert backlog[Path(sleeper.info["endpoint"]).name] > 0  # the sleeper's queue is full
        assert backlog[reader.endpoint_path.name] == 0  # the reader read everything
        # The reader kept up and lost nothing; every drop is towards the sleeper.
        assert got == n and reader.stats.rx_dropped == 0
        assert stats.tx_dropped > 0
        # The sleeper now reads its queue. Its drops were at the end, so it can count them
        # only when a later frame arrives: send one.
        first = sleeper.recv(n, timeout=0.5)["frames"]
        sender.send(can.Message(arbitration_id=0x182, is_extended_id=False))
        report = sleeper.recv(1)
        frames = first + report["frames"]
        assert 0 < len(frames) < n
        assert frames[-1]["id"] == 0x182
        assert report["stats"]["rx_dropped"] == sender.stats.tx_dropped
        assert len(frames) + report["stats"]["rx_dropped"] == n + 1
        # Frames it did get are in order and intact.
        values = [int.from_bytes(bytes.fromhex(f["data"]), "little") for f in frames[:-1]]
        assert values == sorted(values) and values[0] == 0


def test_own_echo_queue_overflow_counts_as_rx_dropped(uvcan_channel):
    with open_bus(uvcan_channel, receive_own_messages=True) as bus:
        n = 2000
        for i in range(n):
            bus.send(can.Message(arbitration_id=5, is_extended_id=False, data=bytes(8)))
        echoed = len(recv_all(bus, n, timeout=0.2))
        assert 0 < echoed < n
        assert echoed + bus.stats.rx_dropped == n


# -- fast path, fileno, notifier -------------------------------------------------------------------


def test_fast_path_send_raw_recv_raw_send_many(uvcan_channel):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        assert b.recv_raw() is None
        a.send_raw(0x181, b"\x01\x02\x03")
        a.send_raw(0x1ABCDEF, bytes(10), FLAG_EXTENDED | FLAG_FD)
        a.send_many([can.Message(arbitration_id=0x200 + i, is_extended_id=False, data=[i]) for i in range(4)])
        got = [b.recv_raw(timeout=2.0) for _ in range(6)]
        assert got[0] == (0x181, 0, bytearray(b"\x01\x02\x03"))
        assert got[1] == (0x1ABCDEF, FLAG_EXTENDED | FLAG_FD, bytearray(12))
        assert [g[0] for g in got[2:]] == [0x200, 0x201, 0x202, 0x203]
        assert a.stats.tx_frames == 6 and b.stats.rx_frames == 6
        with pytest.raises(UVCanFrameError):
            a.send_raw(0x800, b"")
        with pytest.raises(UVCanFrameError):
            a.send_many([can.Message(arbitration_id=1, is_extended_id=False),
                         can.Message(arbitration_id=2, is_extended_id=False, data=bytes(9))])
        assert b.recv_raw(timeout=0.05) is None  # the bad batch sent nothing


def test_recv_raw_many_takes_what_is_ready_in_order_up_to_its_limit(uvcan_channel):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b, open_bus(uvcan_channel, fd=False) as c:
        assert list(b.recv_raw_many()) == [] and list(b.recv_raw_many(timeout=0.02)) == []
        a.send_many([can.Message(arbitration_id=0x200 + i, is_extended_id=False, data=[i]) for i in range(5)])
        a.send_raw(0x181, bytes(12), FLAG_FD)
        first = b.recv_raw_many(timeout=2.0, limit=3)
        assert first == [(0x200 + i, 0, bytearray([i])) for i in range(3)]
        rest = []
        while len(rest) < 3:
            rest += b.recv_raw_many(timeout=2.0)
        assert rest == [(0x203, 0, bytearray([3])), (0x204, 0, bytearray([4])), (0x181, FLAG_FD, bytearray(12))]
        assert b.stats.rx_frames == 6 and not b.recv_raw_many()
        # a classic-only node does not see the FD frame; a frame still waiting makes the fd readable
        got = []
        while len(got) < 5:
            got += c.recv_raw_many(timeout=2.0, limit=2)
        assert [g[0] for g in got] == [0x200, 0x201, 0x202, 0x203, 0x204]
        assert list(c.recv_raw_many(timeout=0.05)) == []
        a.send_many([can.Message(arbitration_id=i, is_extended_id=False) for i in range(2)])
        fd = b.fileno()
        assert [f[0] for f in b.recv_raw_many(timeout=2.0, limit=1)] == [0]
        assert select.select([fd], [], [], 0)[0] == [fd]
        assert [f[0] for f in b.recv_raw_many()] == [1]
        assert select.select([fd], [], [], 0)[0] == []


def test_frames_past_a_takes_limit_keep_their_order_length_and_count(uvcan_channel):
    """What one read brought beyond a take's limit waits for the next receive of any kind, as
    received: a remote frame keeps its DLC, and no sequence gap is counted."""
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        a.send_many([can.Message(arbitration_id=0x181 + i, is_extended_id=False, data=[i]) for i in range(2)]
                    + [can.Message(arbitration_id=0x281, is_extended_id=False, is_remote_frame=True, dlc=3),
                       can.Message(arbitration_id=0x381, is_extended_id=False, data=[7, 8])])
        got = []
        while not got:
            got = b.recv_raw_many(timeout=2.0, limit=1)
        assert got == [(0x181, 0, bytearray([0]))]
        assert b.recv_raw_many(limit=1) == [(0x182, 0, bytearray([1]))]
        remote = b.recv(timeout=2.0)
        assert remote.arbitration_id == 0x281 and remote.is_remote_frame and remote.dlc == 3
        assert b.recv_raw(timeout=2.0) == (0x381, 0, bytearray([7, 8]))
        a.send(can.Message(arbitration_id=0x481, is_extended_id=False))
        assert b.recv_raw_many(timeout=2.0) == [(0x481, 0, bytearray())]
        assert b.stats.rx_frames == 5 and b.stats.rx_dropped == 0


def test_fileno_is_readable_exactly_while_frames_wait(uvcan_channel):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        fd = b.fileno()
        assert select.select([fd], [], [], 0)[0] == []
        a.send_many([can.Message(arbitration_id=i, is_extended_id=False) for i in range(3)])
        for i in range(3):
            assert select.select([fd], [], [], 2.0)[0] == [fd]
            assert b.recv(timeout=0).arbitration_id == i
        assert select.select([fd], [], [], 0)[0] == []


def test_fileno_asked_while_frames_wait_in_the_queue_is_readable(uvcan_channel):
    """The eventfd is kept only once fileno() was handed out: frames already read off the
    connection (a burst, of which recv took one) must make the fd readable when it is."""
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        a.send_many([can.Message(arbitration_id=i, is_extended_id=False) for i in range(3)])
        assert b.recv_raw(timeout=2.0)[0] == 0
        fd = b.fileno()
        for i in (1, 2):
            assert select.select([fd], [], [], 0)[0] == [fd]
            assert b.recv_raw()[0] == i
        assert select.select([fd], [], [], 0)[0] == []


def test_threaded_notifier_and_asyncio_notifier(uvcan_channel):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        reader = can.BufferedReader()
        notifier = can.Notifier(b, [reader], timeout=0.1)
        try:
            for i in range(3):
                a.send(can.Message(arbitration_id=0x300 + i, is_extended_id=False))
            got = [reader.get_message(timeout=5.0) for _ in range(3)]
        finally:
            notifier.stop()
        assert [m.arbitration_id for m in got] == [0x300, 0x301, 0x302]

        async def via_asyncio():
            reader = can.AsyncBufferedReader()
            notifier = can.Notifier(b, [reader], loop=asyncio.get_running_loop())
            try:
                a.send_many([can.Message(arbitration_id=0x400 + i, is_extended_id=False) for i in range(3)])
                return [await asyncio.wait_for(reader.get_message(), 5.0) for _ in range(3)]
            finally:
                notifier.stop()

        got = asyncio.run(via_asyncio())
        assert [m.arbitration_id for m in got] == [0x400, 0x401, 0x402]


def test_recv_timeout_returns_none(uvcan_channel):
    with open_bus(uvcan_channel, busy_poll_us=50) as bus:
        assert bus.recv(timeout=0.02) is None
        assert bus.recv(timeout=0) is None
        assert bus.recv_raw(timeout=0.02) is None


def test_a_frame_the_kernel_takes_in_part_keeps_the_stream_framed(uvcan_channel):
    """The partial-write path of a socket: the rest of a frame is written before the next one."""
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel, shared_memory=False) as b:
        a.send(can.Message(arbitration_id=0x1, is_extended_id=False))  # connects
        real_send = a._out_sends[0]
        calls = {"n": 0}

        def send_in_part(data, flags):
            calls["n"] += 1
            if calls["n"] == 1:
                return real_send(bytes(data)[:7], flags)  # header cut in the middle
            return real_send(data, flags)

        a._out_sends[0] = send_in_part
        a.send(can.Message(arbitration_id=0x2, is_extended_id=False, data=b"\xaa\xbb"))
        assert b.recv(timeout=0.05).arbitration_id == 0x1  # frame 2 is still incomplete
        assert b.recv(timeout=0.05) is None
        a.send(can.Message(arbitration_id=0x3, is_extended_id=False, data=b"\xcc"))
        got = recv_all(b, 2)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x2, b"\xaa\xbb"), (0x3, b"\xcc")]
        assert a.stats.tx_dropped == 0 and b.stats.rx_dropped == 0


# -- configuration, errors, lifecycle ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["", "a/b", "..", ".hidden", "x" * 16, "has space", "vcan0\n", "é"])
def test_bad_channel_names_are_refused_clearly(uvcan_dir, name):
    with pytest.raises(UVCanConfigError, match="channel name") as info:
        open_bus(name)
    assert isinstance(info.value, can.CanInitializationError) and isinstance(info.value, UserError)
    assert repr(name) in str(info.value)
    assert list(uvcan_dir.iterdir()) == []


@pytest.mark.parametrize("channel", [None, 0, b"vcan0"])
def test_non_string_channels_are_refused_clearly(uvcan_dir, channel):
    with pytest.raises(UVCanConfigError, match="channel"):
        UVCanBus(channel=channel)


@pytest.mark.parametrize(
    "msg, match",
    [
        (can.Message(arbitration_id=1, is_extended_id=False, data=bytes(9)), "at most 8 data bytes"),
        (can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(65)), "at most 64"),
        (can.Message(arbitration_id=0x800, is_extended_id=False), "0x7FF"),
        (can.Message(arbitration_id=0x20000000, is_extended_id=True), "0x1FFFFFFF"),
        (can.Message(arbitration_id=-1, is_extended_id=False), "out of range"),
        (can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, is_remote_frame=True), "no remote"),
        (can.Message(arbitration_id=1, is_extended_id=False, bitrate_switch=True), "only in CAN FD"),
        (can.Message(arbitration_id=1, is_extended_id=False, is_remote_frame=True, dlc=9), "0..8"),
    ],
    ids=["classic-9", "fd-65", "std-id", "ext-id", "negative-id", "fd-remote", "brs-classic", "remote-dlc"],
)
def test_bad_frames_are_refused_clearly_and_send_nothing(uvcan_channel, msg, match):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        with pytest.raises(UVCanFrameError, match=match) as info:
            a.send(msg)
        assert isinstance(info.value, ValueError) and isinstance(info.value, can.CanOperationError)
        a.send(can.Message(arbitration_id=7, is_extended_id=False))
        assert [m.arbitration_id for m in recv_all(b, 1)] == [7]
        # The refused frame used no sequence number: the receiver counts no drop.
        assert a.stats.tx_frames == 1 and b.stats.rx_dropped == 0


def test_frame_fields_of_wrong_types(uvcan_channel):
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        msg = can.Message(arbitration_id=1, is_extended_id=False)
        msg.data = [1, 2, 3]  # python-can programs do this; any sequence of bytes works
        a.send(msg)
        assert bytes(b.recv(timeout=2.0).data) == b"\x01\x02\x03"
        for data in ([1, 2, 300], "abc"):
            msg.data = data
            with pytest.raises(UVCanFrameError, match="frame data must be bytes"):
                a.send(msg)
        msg.data = b""
        for bad_id in (None, "0x80", 1.5):
            msg.arbitration_id = bad_id
            with pytest.raises(UVCanFrameError, match="arbitration id must be an integer"):
                a.send(msg)
        with pytest.raises(UVCanFrameError, match="unknown uvcan flag"):
            a.send_raw(1, b"", 0x80)


def test_shutdown_wakes_a_thread_blocked_in_recv(uvcan_channel):
    bus = open_bus(uvcan_channel)
    outcome = {}

    def blocked():
        try:
            outcome["msg"] = bus.recv()  # no timeout
        except UVCanClosedError as exc:
            outcome["error"] = exc

    thread = threading.Thread(target=blocked, daemon=True)
    thread.start()
    time.sleep(0.1)
    bus.shutdown()
    thread.join(timeout=10)
    assert not thread.is_alive()
    assert "error" in outcome


def test_senders_scan_the_directory_only_when_membership_changes(uvcan_channel, monkeypatch):
    scans = []
    real = ChannelDir.endpoint_names
    monkeypatch.setattr(ChannelDir, "endpoint_names", lambda self: scans.append(1) or real(self))
    with open_bus(uvcan_channel) as a, open_bus(uvcan_channel) as b:
        a.send(can.Message(arbitration_id=1, is_extended_id=False))  # sees b's join: one scan
        before = len(scans)
        for _ in range(100):
            a.send(can.Message(arbitration_id=1, is_extended_id=False))
        assert len(scans) == before
        with open_bus(uvcan_channel):
            a.send(can.Message(arbitration_id=2, is_extended_id=False))
            assert len(scans) > before and a.stats.peers == 2
        assert len(recv_all(b, 102)) == 102


def test_channel_directory_of_another_format_is_refused(uvcan_channel, uvcan_dir):
    (uvcan_dir / uvcan_channel).mkdir()
    (uvcan_dir / uvcan_channel / "generation").write_bytes(b"something else entirely")
    with pytest.raises(UVCanConfigError, match="not written by this uvcan version"):
        open_bus(uvcan_channel)


def _frames_until_first_drop(channel: str, **kwargs) -> int:
    with open_bus(channel, **kwargs) as sender, open_bus(channel) as never_reads:
        sent = 0
        while sender.stats.tx_dropped == 0:
            sender.send(can.Message(arbitration_id=1, is_extended_id=False, data=bytes(8)))
            sent += 1
            assert sent < 1_000_000
        assert never_reads.stats.rx_frames == 0
        return sent - 1


def test_tx_queue_bytes_sets_the_depth_of_the_queue_towards_each_peer(uvcan_channel):
    default = _frames_until_first_drop(uvcan_channel)
    deeper = _frames_until_first_drop(uvcan_channel, tx_queue_bytes=1 << 20)
    assert 100 < default < deeper
    for bad in (0, 100, -1, "big", 1.5, True):
        with pytest.raises(UVCanConfigError, match="tx_queue_bytes"):
            open_bus(uvcan_channel, tx_queue_bytes=bad)


def test_busy_poll_option_is_validated(uvcan_channel):
    with pytest.raises(UVCanConfigError, match="busy_poll_us"):
        open_bus(uvcan_channel, busy_poll_us=-5)
    with pytest.raises(UVCanConfigError, match="busy_poll_us"):
        open_bus(uvcan_channel, busy_poll_us="fast")


def test_shutdown_releases_everything_and_misuse_is_clear(uvcan_channel, uvcan_dir):
    fds_before = len(os.listdir("/proc/self/fd"))
    with open_bus(uvcan_channel, receive_own_messages=True) as bus, open_bus(uvcan_channel) as other:
        bus.send(can.Message(arbitration_id=1, is_extended_id=False))
        other.send(can.Message(arbitration_id=2, is_extended_id=False))
        assert len(recv_all(bus, 2)) == 2
        assert len(recv_all(other, 1)) == 1
        endpoint = bus.endpoint_path
    assert not endpoint.exists()
    assert len(os.listdir("/proc/self/fd")) == fds_before
    with pytest.raises(UVCanClosedError, match="after shutdown"):
        bus.send(can.Message(arbitration_id=1, is_extended_id=False))
    with pytest.raises(UVCanClosedError, match="after shutdown"):
        bus.recv(timeout=0)
    with pytest.raises(UVCanClosedError):
        bus.fileno()
    bus.shutdown()  # idempotent


def test_endpoint_directory_from_kwarg_env_and_default(tmp_path, monkeypatch):
    env_dir = tmp_path / "from-env"
    kwarg_dir = tmp_path / "from-kwarg"
    runtime = tmp_path / "runtime"
    runtime.mkdir()
    monkeypatch.setenv("UVCAN_DIR", str(env_dir))
    with open_bus("envchan") as bus:
        assert bus.endpoint_path.parent == env_dir / "envchan"
    with open_bus("kwchan", uvcan_dir=str(kwarg_dir)) as bus:
        assert bus.endpoint_path.parent == kwarg_dir / "kwchan"
    monkeypatch.delenv("UVCAN_DIR")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    with open_bus("defchan") as bus:
        assert bus.endpoint_path.parent == runtime / "uvcan" / "defchan"
        assert (runtime / "uvcan").stat().st_mode & 0o777 == 0o700
        assert {"interface": "uvcan", "channel": "defchan"} in UVCanBus._detect_available_configs()


def test_unusable_endpoint_directory_is_a_clear_error(tmp_path):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    with pytest.raises(UVCanConfigError, match="not a directory|cannot create"):
        open_bus("vcan0", uvcan_dir=str(not_a_dir))


def test_long_endpoint_paths_beyond_sockaddr_un_still_work(tmp_path):
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    with open_bus("vcan0", uvcan_dir=str(deep)) as a, open_bus("vcan0", uvcan_dir=str(deep)) as b:
        assert len(str(a.endpoint_path)) > 108
        a.send(can.Message(arbitration_id=9, is_extended_id=False))
        assert b.recv(timeout=2.0).arbitration_id == 9


def test_detect_available_configs_lists_existing_channels(uvcan_dir):
    with open_bus("chan-a"), open_bus("chan-b"):
        configs = can.detect_available_configs(interfaces=["uvcan"])
    assert {"interface": "uvcan", "channel": "chan-a"} in configs
    assert {"interface": "uvcan", "channel": "chan-b"} in configs


def test_can_transport_fixture_gives_a_working_bus(can_transport):
    interface, channel = can_transport
    with can.Bus(interface=interface, channel=channel, receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x5A5, is_extended_id=False, data=b"ok"))
        got = None
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            got = bus.recv(timeout=1.0)
            if got is not None and got.arbitration_id == 0x5A5:
                break
        assert got is not None and bytes(got.data) == b"ok" and got.is_rx is False

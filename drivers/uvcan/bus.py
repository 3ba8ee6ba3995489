"""``UVCanBus``: a virtual CAN channel between processes of one machine, in user space.

Each bus instance is one node. A node owns a listening AF_UNIX SOCK_STREAM socket in the
channel directory (see :mod:`drivers.uvcan.channel_dir`) and one outgoing connection to
every other node; ``send`` writes the frame once on each connection, ``recv`` reads the
incoming connections that are ready (one epoll set, whose fd is ``fileno()``).

Why connections and not one AF_UNIX datagram socket per node: an unconnected datagram
socket queues at most ``net.unix.max_dgram_qlen`` datagrams (10 by default), so a receiver
that stalls for 100 us at 10 kHz x 9 frames per cycle would already lose frames, and
raising the limit needs root. A connection's queue is bounded by the sending socket's
buffer instead (about 270 writes with the default 208 KiB), separately for each pair of
nodes, so a dead or stopped receiver fills only its own connection: the sender gets EAGAIN
there, counts a drop and carries on to the others without waiting. The kernel tells the
survivors when a node dies (EPIPE on send, end of file on receive), even after SIGKILL.

Why a byte stream and not SOCK_SEQPACKET: one ``recv_into`` returns every frame that is
queued, so a receiver that fell behind catches up at one system call per burst instead of
one per frame, and :meth:`UVCanBus.send_many` writes a whole cycle's frames with one call
per peer. Frames are delimited by their header (:mod:`drivers.uvcan.wire`). A small write
is queued as one buffer, all or nothing; should the kernel ever accept only part of one,
the rest is kept and written before anything else to that peer, so framing never breaks.

Where the receiver asks for it (``shared_memory``, by default on Linux on x86-64,
:data:`.ring.SUPPORTED`), a connection carries one memfd instead of the frames: the sender
appends them to that shared memory queue
(:mod:`drivers.uvcan.ring`), the same byte stream, and the receiver takes them without a
system call on either side, which is most of what a frame costs between two processes. The
socket stays for the end of file when a node dies and for a byte that wakes a receiver that
sleeps in the kernel. A full queue drops the batch and counts it as a full socket does.
``shared_memory=False`` keeps the frames on the sockets.

This module is the node and its sending half: the outgoing connections, membership, and the
counters. The receiving half (listener, incoming connections, the epoll set, parsing the
stream) is :mod:`drivers.uvcan.receiver`.
"""

from __future__ import annotations

import fcntl
import os
import socket
import sys
import termios
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

from can import BusABC, CanProtocol, Message

from .. import frame
from . import wire
from .channel_dir import GENERATION_SLICE as _GEN_SLICE
from .channel_dir import ChannelDir, ensure_base_dir, list_channels, remove_stale_channels, resolve_base_dir, validate_channel
from .errors import UVCanClosedError, UVCanConfigError, UVCanFrameError
from . import ring as _ring
from .receiver import HELLO_MAPPED, HELLO_STREAM, Receiver, build_message

_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_SEQ_MASK = wire.SEQ_MASK
_HEADER_PACK_INTO = wire.HEADER.pack_into
_FLAG_FD = frame.FLAG_FD
_FENCE = _ring.fence
_PEEK_FLAGS = socket.MSG_PEEK | socket.MSG_DONTWAIT
#: How often a sender looks whether the peers behind its shared memory queues still live [s]:
#: a queue, unlike a socket, does not fail when its reader died.
_LIVENESS_CHECK_S = 0.05


#: Set to 0 to keep every node's frames on the sockets (1: shared memory, where supported).
ENV_SHARED_MEMORY = "UVCAN_SHARED_MEMORY"


def _shared_memory_default() -> bool:
    value = os.environ.get(ENV_SHARED_MEMORY, "").strip()
    if value == "":
        return _ring.SUPPORTED
    if value not in ("0", "1"):
        raise UVCanConfigError(f"${ENV_SHARED_MEMORY} must be 0 or 1, not {value!r}")
    return value == "1" and _ring.SUPPORTED


@dataclass(frozen=True)
class UVCanStats:
    """Counters of one node since it joined (a snapshot: read ``bus.stats`` again for new values).

    ``tx_dropped`` and ``rx_dropped`` are the uvcan counterparts of a vcan interface's
    counters: a full queue drops the frame, it never makes the sender wait.
    """

    #: Frames this node put on the channel (``send``, ``send_raw``, each of ``send_many``).
    tx_frames: int
    #: Frames this node read, its own echoes included, before software filters.
    rx_frames: int
    #: Copies of this node's frames that a peer's full queue refused (summed over peers).
    tx_dropped: int
    #: Frames sent to this node that it never got: gaps in each sender's sequence numbers
    #: (a gap is seen when that sender's next frame arrives), plus own echoes lost because
    #: this node's echo queue was full.
    rx_dropped: int
    #: Nodes this node sends to.
    peers: int


class UVCanBus(BusABC):
    """A user-space vcan: ``can.Bus(interface="uvcan", channel="vcan0")``.

    Every frame a node sends reaches every other node on the same channel (not nodes on
    other channels); a node receives every frame sent after its constructor returned.

    :param channel: channel name, 1 to 15 of ``A-Z a-z 0-9 _ - .`` (like an interface name).
    :param can_filters: python-can filters, applied in software by :class:`can.BusABC`.
    :param receive_own_messages: also receive this node's own frames (with ``is_rx=False``).
    :param fd: CAN FD node (default True, as a vcan interface's default MTU is CANFD_MTU).
        With ``fd=False`` the node refuses to send FD frames and does not receive them,
        like a SocketCAN socket without ``CAN_RAW_FD_FRAMES``.
    :param uvcan_dir: endpoint directory; default ``$UVCAN_DIR``, else
        ``$XDG_RUNTIME_DIR/uvcan``, else ``/tmp/uvcan-<uid>``.
    :param busy_poll_us: a receive that would block first polls without sleeping for up
        to this long (like SO_BUSY_POLL): a frame that arrives meanwhile is taken without
        the scheduler's wake-up of a sleeping process, at the price of a busy core.
        Default 0 (sleep at once).
    :param tx_queue_bytes: the depth of the queue towards each peer. On a shared memory
        queue, its size (rounded up to a power of two; default 256 KiB, about 14,000
        classic frames). On a socket, its buffer (SO_SNDBUF: the kernel doubles it and caps
        it at ``net.core.wmem_max``; default the kernel's, 208 KiB, about 270 frames, like a
        vcan socket's receive buffer; 1 MiB gives about 2,700 where wmem_max allows).
    :param shared_memory: take the frames sent to this node from shared memory queues, one
        per sender (default: where :data:`drivers.uvcan.ring.SUPPORTED`, unless
        ``$UVCAN_SHARED_MEMORY`` is ``0``). The node asks for it in its endpoint's name and
        its senders follow, so nodes of either kind share a channel. A queue is read with no
        system call, so it pays where the receiver polls or spins; a node that sleeps in the
        kernel for each frame is woken sooner by the frame on its socket (False).
    :param kwargs: other python-can options (``bitrate``, ``data_bitrate``, ...) are
        accepted and ignored: a virtual channel has no bit timing.

    ``send(msg, timeout)`` never blocks: a peer whose queue is full loses the frame and
    the loss is counted (``stats.tx_dropped`` here, ``stats.rx_dropped`` at that peer).
    Fast path for a real-time loop: :meth:`send_raw`, :meth:`send_many` and
    :meth:`recv_raw` (no :class:`can.Message` objects; ``recv_raw`` skips software filters).
    One thread may receive while others send; two threads must not receive at once.
    Not fork-safe: open buses after forking.
    """

    def __init__(
        self,
        channel: str,
        can_filters=None,
        receive_own_messages: bool = False,
        fd: bool = True,
        uvcan_dir: Optional[str | os.PathLike] = None,
        busy_poll_us: float = 0.0,
        tx_queue_bytes: Optional[int] = None,
        shared_memory: Optional[bool] = None,
        **kwargs: object,
    ):
        self.channel = validate_channel(channel)
        if tx_queue_bytes is not None and (
            not isinstance(tx_queue_bytes, int) or isinstance(tx_queue_bytes, bool) or not 4096 <= tx_queue_bytes <= 1 << 30
        ):
            raise UVCanConfigError(
                f"tx_queue_bytes must be a whole number of bytes from 4096 to 2**30, not {tx_queue_bytes!r}"
            )
        self._tx_queue_bytes = tx_queue_bytes
        if shared_memory is None:
            shared_memory = _shared_memory_default()
        elif not isinstance(shared_memory, bool):
            raise UVCanConfigError(f"shared_memory must be True or False, not {shared_memory!r}")
        elif shared_memory and not _ring.SUPPORTED:
            raise UVCanConfigError(
                "shared_memory=True needs Linux on x86-64 (the queue relies on its memory order); "
                "leave it out, or pass shared_memory=False, to send over the sockets")
        self._shared_memory = shared_memory
        self._ring_capacity = _ring.capacity_for(tx_queue_bytes)
        try:
            busy = float(busy_poll_us)
        except (TypeError, ValueError):
            busy = -1.0
        if not 0.0 <= busy <= 1e6:
            raise UVCanConfigError(
                f"busy_poll_us must be a number of microseconds from 0 to 1000000, not {busy_poll_us!r}"
            )
        busy_poll_s = busy * 1e-6
        base, is_default = resolve_base_dir(uvcan_dir)
        ensure_base_dir(base, is_default)
        # what ended (or killed) processes left: channel folders nobody uses any more
        remove_stale_channels(base, keep=self.channel)
        self.receive_own_messages = bool(receive_own_messages)
        self._fd = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if self._fd else CanProtocol.CAN_20

        self._lock = threading.Lock()
        self._seq = 0
        self._tx_frames = 0
        self._tx_dropped = 0
        # Own echoes lost: counted by senders, apart from the receiver's rx_dropped which
        # only the receiving thread updates, so no count is lost to a thread switch.
        self._echo_dropped = 0
        # Outgoing connections by peer name, and the parallel lists the hot path walks: the
        # peers reached over their socket, and those reached through a shared memory queue.
        self._out: dict[str, socket.socket] = {}
        self._rings: dict[str, _ring.RingWriter] = {}
        self._out_names: list[str] = []
        self._out_sends: list = []
        self._ring_names: list[str] = []
        self._ring_list: list = []
        self._ring_wakes: list = []
        self._next_liveness_check = 0.0
        # Unsent rest of a frame the kernel took only in part, by peer name ("" = own echo).
        self._tails: dict[str, bytes] = {}
        self._rx: Receiver | None = None
        self._loop_w: socket.socket | None = None
        self._loop_send = None
        self._dir: ChannelDir | None = None
        self._gen_map = None
        self._name = ""
        try:
            self._dir = ChannelDir(base, self.channel)
            self._gen_map = self._dir.generation_map
            self._rx = Receiver(busy_poll_s)
            # Bound once: the receive path makes no attribute lookup on the receiver.
            self._next_frame = self._rx.next_frame
            self._take = self._rx.take
            if self.receive_own_messages:
                loop_r, self._loop_w = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
                loop_r.setblocking(False)
                self._loop_w.setblocking(False)
                if tx_queue_bytes:
                    self._loop_w.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, tx_queue_bytes)
                self._loop_send = self._loop_w.send
                self._rx.add_echo(loop_r)
            self._name = self._dir.new_endpoint_name(mapped=self._shared_memory)
            self._rx.listen(self._dir.create_listener(self._name))
            # Published and listening before the bump: a sender that sees the new
            # generation finds this node and connects, so nothing sent after this
            # constructor returns is missed.
            self._dir.bump_generation()
            self._gen_seen = b""
            with self._lock:
                self._rescan()
        except BaseException:
            self._release()
            raise
        self.channel_info = f"uvcan channel {self.channel!r} ({self._dir.path})"
        self._rx.label = self.channel_info
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- membership ----------------------------------------------------------------------

    def _rescan(self) -> None:
        """Connect to nodes that joined, close connections to nodes that left (lock held)."""
        directory = self._dir
        # Read before scanning: a join during the scan changes it again and triggers
        # another scan at the next send.
        self._gen_seen = directory.read_generation()
        present = set(directory.endpoint_names())
        present.discard(self._name)
        for name in [n for n in self._out if n not in present]:
            self._close_peer(name)
        for name in present:
            if name not in self._out:
                self._connect(name)
        self._rebuild_out()

    def _connect(self, name: str) -> None:
        """Connect to peer ``name`` and say how the frames will come (the hello of
        :mod:`.receiver`: through a shared memory queue when the peer asks for one and this
        machine has them); a peer that is gone, or goes meanwhile, is skipped."""
        mapped = _ring.SUPPORTED and self._dir.wants_mapped(name)
        sock = self._dir.connect(name, None if mapped else self._tx_queue_bytes)
        if sock is None:
            return
        writer = None
        try:
            if mapped:
                writer = _ring.RingWriter(self._ring_capacity)
                socket.send_fds(sock, [HELLO_MAPPED], [writer.fd], _SEND_FLAGS)
                writer.close_fd()
            else:
                sock.send(HELLO_STREAM, _SEND_FLAGS)
        except OSError:
            sock.close()
            if writer is not None:
                writer.close()
            return
        self._out[name] = sock
        if writer is not None:
            self._rings[name] = writer

    def _close_peer(self, name: str) -> None:
        self._out.pop(name).close()
        writer = self._rings.pop(name, None)
        if writer is not None:
            writer.close()

    def _rebuild_out(self) -> None:
        self._out_names = [name for name in self._out if name not in self._rings]
        self._out_sends = [self._out[name].send for name in self._out_names]
        self._ring_names = list(self._rings)
        self._ring_list = [self._rings[name] for name in self._ring_names]
        self._ring_wakes = [self._out[name].send for name in self._ring_names]
        for name in [n for n in self._tails if n and n not in self._out]:
            del self._tails[name]

    def _drop_peers(self, names: list[str]) -> None:
        """Peers whose connection broke (they died or left): close, and clean up if stale."""
        for name in names:
            self._close_peer(name)
            self._tails.pop(name, None)
            # A refused reconnect removes the stale endpoint of a killed node; a node
            # that is still there (it only dropped this connection) gets a new one.
            self._connect(name)
        self._rebuild_out()

    def _check_ring_peers(self) -> None:
        """Drop the shared memory peers that died (lock held)."""
        self._next_liveness_check = time.monotonic() + _LIVENESS_CHECK_S
        gone = [self._ring_names[i] for i in range(len(self._ring_list)) if self._peer_gone(i)]
        if gone:
            self._drop_peers(gone)

    def _peer_gone(self, i: int) -> bool:
        """Whether the peer behind shared memory queue ``i`` closed its end (it never writes
        on that socket: a read finds nothing while it lives, the end of file once it died)."""
        try:
            return self._out[self._ring_names[i]].recv(1, _PEEK_FLAGS) == b""
        except BlockingIOError:
            return False
        except OSError:
            return True

    # -- sending ---------------------------------------------------------------------------

    def _check_open(self, what: str) -> None:
        if self._is_shutdown:
            raise UVCanClosedError(f"{what} on {self.channel_info} after shutdown()")

    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        """Put ``msg`` on the channel. Never blocks (``timeout`` is accepted and unused).

        :raises UVCanFrameError: for a frame no controller could send (see :mod:`.wire`).
        :raises UVCanClosedError: after :meth:`shutdown`.
        """
        if self._is_shutdown:
            self._check_open("send")
        if msg.is_fd and not self._fd:
            raise UVCanFrameError(
                f"{self.channel_info} was opened with fd=False; open it with fd=True to send "
                "CAN FD frames"
            )
        with self._lock:
            seq = (self._seq + 1) & _SEQ_MASK
            frame = wire.encode_message(msg, seq)
            self._seq = seq
            self._broadcast(frame, 1)

    def send_raw(self, arbitration_id: int, data: bytes, flags: int = 0) -> None:
        """Fast path: send a frame given as id, payload and ``FLAG_*`` bits.

        Same delivery, checks and counting as :meth:`send`, without a :class:`can.Message`.
        """
        if self._is_shutdown:
            self._check_open("send")
        if flags & _FLAG_FD and not self._fd:
            raise UVCanFrameError(f"{self.channel_info} was opened with fd=False")
        with self._lock:
            seq = (self._seq + 1) & _SEQ_MASK
            frame = wire.encode_raw(arbitration_id, data, flags, seq)
            self._seq = seq
            self._broadcast(frame, 1)

    def send_many(self, msgs: Iterable[Message]) -> None:
        """Send several messages in order with one write per peer (one cycle's RPDOs, say).

        All are validated before any is sent, so a bad frame sends nothing. A peer whose
        queue is full loses the whole batch (each frame is counted).
        """
        if self._is_shutdown:
            self._check_open("send")
        msgs = list(msgs)
        if not msgs:
            return
        if not self._fd and any(m.is_fd for m in msgs):
            raise UVCanFrameError(f"{self.channel_info} was opened with fd=False")
        with self._lock:
            seq = self._seq
            frames = []
            for m in msgs:
                seq = (seq + 1) & _SEQ_MASK
                frames.append(wire.encode_message(m, seq))
            self._seq = seq
            self._broadcast(b"".join(frames), len(frames))

    def frame_batch(self, frames) -> frame.FrameBatch:
        """A :class:`drivers.frame.FrameBatch` laid out in this bus's wire form (header, payload,
        header, ...): :meth:`send_batch` writes the headers in place around the payloads the
        caller packed, so a cycle's frames go out as one buffer, one write per peer, with no
        per-frame encoding (see :func:`drivers.frame.frame_batch`).

        :raises UVCanFrameError: for a frame no controller could send.
        """
        def check(arbitration_id: int, flags: int, length: int) -> bytes:
            if flags & _FLAG_FD and not self._fd:
                raise UVCanFrameError(f"{self.channel_info} was opened with fd=False")
            return wire.encode_raw(arbitration_id, bytes(length), flags, 0)[:wire.HEADER_SIZE]

        batch = frame.FrameBatch(frames, wire.HEADER_SIZE, check)
        #: (offset of the header, arbitration id, flags, length) of each frame
        batch.headers = tuple((off - wire.HEADER_SIZE, a, f, n) for off, (a, f, n) in zip(batch.offsets, batch.frames))
        return batch

    def send_batch(self, batch: frame.FrameBatch) -> None:
        """Send a batch of :meth:`frame_batch` as its buffer holds it now: the frames in
        order, with one write per peer; delivery and counting as :meth:`send_many`."""
        if self._is_shutdown:
            self._check_open("send")
        if not batch.count:
            return
        buf = batch.buffer
        pack_header = _HEADER_PACK_INTO
        with self._lock:
            seq = self._seq
            # the headers are written at every send: a payload struct's pad bytes zero them
            for off, arbitration_id, flags, length in batch.headers:
                seq = (seq + 1) & _SEQ_MASK
                pack_header(buf, off, seq, arbitration_id, flags, length)
            self._seq = seq
            self._broadcast(buf, batch.count)

    def _broadcast(self, frame: bytes, count: int) -> None:
        """Write ``count`` whole frames to every peer and the own echo queue (lock held)."""
        if self._gen_map[_GEN_SLICE] != self._gen_seen:
            self._rescan()
        broken = None
        rings = self._ring_list
        if rings:
            if time.monotonic() >= self._next_liveness_check:
                self._check_ring_peers()
                rings = self._ring_list
            i = 0
            for writer in rings:
                if not writer.write(frame):
                    if self._peer_gone(i):
                        if broken is None:
                            broken = []
                        broken.append(self._ring_names[i])
                    else:
                        self._tx_dropped += count
                i += 1
            # between publishing the frames and looking whether a receiver sleeps (ring.py)
            _FENCE()
            i = 0
            for writer in rings:
                if writer.receiver_sleeping():
                    try:
                        self._ring_wakes[i](b"\0", _SEND_FLAGS)
                    except BlockingIOError:
                        pass  # wake-up bytes it has not read yet: it will wake anyway
                    except OSError:
                        if broken is None:
                            broken = []
                        broken.append(self._ring_names[i])
                i += 1
        if self._tails:
            self._broadcast_with_tails(frame, count, broken)
            return
        size = len(frame)
        i = 0
        for send in self._out_sends:
            try:
                sent = send(frame, _SEND_FLAGS)
                if sent != size:
                    self._tails[self._out_names[i]] = frame[sent:]
            except BlockingIOError:
                self._tx_dropped += count
            except OSError:
                # EPIPE / ECONNRESET: the peer is gone.
                if broken is None:
                    broken = []
                broken.append(self._out_names[i])
            i += 1
        if self._loop_send is not None:
            self._echo(frame, count)
        self._tx_frames += count
        if broken is not None:
            self._drop_peers(broken)

    def _broadcast_with_tails(self, frame: bytes, count: int, broken: list[str] | None) -> None:
        """The slow path: some socket peer still owes the rest of a partly written frame."""
        broken = broken or []
        for i, name in enumerate(self._out_names):
            result = self._write(self._out_sends[i], name, frame)
            if result == 1:
                self._tx_dropped += count
            elif result == 2:
                broken.append(name)
        if self._loop_send is not None:
            self._echo(frame, count)
        self._tx_frames += count
        if broken:
            self._drop_peers(broken)

    def _echo(self, frame: bytes, count: int) -> None:
        result = self._write(self._loop_send, "", frame)
        if result != 0:
            self._echo_dropped += count

    def _write(self, send, name: str, frame: bytes) -> int:
        """Write after any owed tail: 0 written (maybe in part), 1 dropped, 2 peer gone."""
        tails = self._tails
        try:
            tail = tails.get(name)
            if tail is not None:
                sent = send(tail, _SEND_FLAGS)
                if sent != len(tail):
                    tails[name] = tail[sent:]
                    return 1
                del tails[name]
            sent = send(frame, _SEND_FLAGS)
            if sent != len(frame):
                tails[name] = frame[sent:]
            return 0
        except BlockingIOError:
            return 1
        except OSError:
            return 2

    # -- receiving -------------------------------------------------------------------------

    def _recv_internal(self, timeout: Optional[float]):
        if self._is_shutdown:
            self._check_open("recv")
        while True:
            frame = self._next_frame(timeout)
            if frame is None:
                return None, False
            arbitration_id, flags, length, data, is_rx, stamp = frame
            if flags & _FLAG_FD and not self._fd:
                # A classic-only node does not see FD frames; look for another one.
                if timeout is not None:
                    timeout = 0.0
                continue
            return build_message(stamp, arbitration_id, flags, length, data, self.channel, is_rx), False

    def recv_raw(self, timeout: Optional[float] = 0.0):
        """Fast path: ``(arbitration_id, flags, data)`` of the next frame, or None.

        Polls without waiting by default. ``data`` is a bytearray; ``flags`` has the
        ``FLAG_*`` bits. Skips :class:`can.Message` and software filters; counting and
        drop accounting are as for :meth:`recv`. A remote frame's ``data`` is empty.
        """
        if self._is_shutdown:
            self._check_open("recv")
        deadline = None if not timeout else time.monotonic() + timeout
        while True:
            frame = self._next_frame(timeout)
            if frame is not None:
                flags = frame[1]
                if not (flags & _FLAG_FD and not self._fd):
                    return frame[0], flags, frame[3]
            elif timeout is not None and timeout <= 0.0:
                return None
            if deadline is not None:
                timeout = deadline - time.monotonic()
                if timeout <= 0.0:
                    return None

    def recv_raw_many(self, timeout: Optional[float] = 0.0, limit: int = 1 << 30) -> list:
        """Fast path: up to ``limit`` frames in one call, oldest first, each as :meth:`recv_raw`
        returns it: the frames already read, else all that one wait of up to ``timeout`` finds
        ready (polls without waiting by default). An empty sequence when none came in time.
        Counting and drop accounting are as for :meth:`recv`; software filters are skipped.
        """
        if self._is_shutdown:
            self._check_open("recv")
        take = self._take
        deadline = None if not timeout else time.monotonic() + timeout
        while True:
            frames = take(timeout, limit)
            if frames and not self._fd:
                # a classic-only node does not see FD frames
                frames = [f for f in frames if not f[1] & _FLAG_FD]
            if frames:
                return frames
            if timeout is not None and timeout <= 0.0:
                return frames
            if deadline is not None:
                timeout = deadline - time.monotonic()
                if timeout <= 0.0:
                    return frames

    # -- python-can plumbing --------------------------------------------------------------

    def fileno(self) -> int:
        """An fd that is readable while a frame (or a joining peer) waits: the epoll set."""
        fd = self._rx.fileno() if self._rx is not None else -1
        if fd < 0:
            raise UVCanClosedError(f"fileno() on {self.channel_info} after shutdown()")
        return fd

    @property
    def stats(self) -> UVCanStats:
        """Counters of this node (see :class:`UVCanStats`)."""
        if not self._is_shutdown:
            with self._lock:
                if self._gen_map[_GEN_SLICE] != self._gen_seen:
                    self._rescan()
                self._check_ring_peers()
        return UVCanStats(
            tx_frames=self._tx_frames,
            rx_frames=self._rx.rx_frames,
            tx_dropped=self._tx_dropped,
            rx_dropped=self._rx.rx_dropped + self._echo_dropped,
            peers=len(self._out),
        )

    def tx_backlog(self) -> dict[str, int]:
        """Per peer endpoint name: bytes of frames written but not yet read (in its shared
        memory queue, or the kernel memory of its socket's).

        0 everywhere means every peer has read all this node sent; a growing value marks a
        slow or stopped peer before it starts dropping.
        """
        self._check_open("tx_backlog()")
        out = {}
        with self._lock:
            if self._gen_map[_GEN_SLICE] != self._gen_seen:
                self._rescan()
            self._check_ring_peers()
            for name, sock in self._out.items():
                writer = self._rings.get(name)
                if writer is not None:
                    out[name] = writer.backlog()
                    continue
                raw = fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")
                out[name] = int.from_bytes(raw, sys.byteorder, signed=True)
        return out

    @property
    def endpoint_path(self) -> Path:
        """The file of this node's listening socket."""
        return self._dir.path / self._name

    def shutdown(self) -> None:
        """Leave the channel and release every socket, file and mapping (idempotent)."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._release()

    def _release(self) -> None:
        with self._lock:
            if self._dir is not None and self._name:
                self._dir.unlink(self._name)
                try:
                    self._dir.bump_generation()
                except (OSError, ValueError):
                    pass
            if self._rx is not None:
                self._rx.close()
            for sock in [self._loop_w, *self._out.values()]:
                if sock is not None:
                    sock.close()
            for writer in self._rings.values():
                writer.close()
            self._rings.clear()
            self._ring_list = []
            self._ring_wakes = []
            self._ring_names = []
            self._out.clear()
            self._tails.clear()
            self._out_sends = []
            self._out_names = []
            self._loop_w = None
            self._loop_send = None
            if self._dir is not None:
                self._gen_map = None
                self._dir.close()
                self._dir = None

    @staticmethod
    def _detect_available_configs():
        """The channels that exist in the endpoint directory ($UVCAN_DIR or the default)."""
        base, _ = resolve_base_dir(None)
        return [{"interface": "uvcan", "channel": name} for name in list_channels(base)]
